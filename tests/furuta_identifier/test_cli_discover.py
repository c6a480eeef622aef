"""furuta-discover end to end on bags written in tmp_path (planted truth), plus bad usage."""
from __future__ import annotations

import json

import pytest

from furuta_identifier.cli_discover import main
from furuta_model import PAPER_PARAMS
from furuta_model.discrepancy import planted_experiments
from furuta_model.io.bags import write_experiment_bag


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    ex = planted_experiments(PAPER_PARAMS, {"arm_coulomb_friction": 0.07}, n_experiments=5, duration=10.0, seed=4)
    paths = [str(write_experiment_bag(d / e.name, e)) for e in ex]
    return paths[:3], paths[3:]


def test_discover_cli_names_the_planted_effect(bags, tmp_path, capsys):
    train, test = bags
    out = tmp_path / "out"
    rc = main(["--train", *train, "--test", *test, "--out", str(out), "--seed", "3", "--max-effects", "2"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "[furuta-discover]" in cap.err  # progress on stderr
    d = json.loads((out / "discovery.json").read_text())
    assert d["named_effects"] == ["arm_coulomb_friction"]
    assert {"theta_fit", "beta_fit"} <= set(d["base"]["test"])
    assert {"theta_fit", "beta_fit"} <= set(d["final"]["test"])
    assert d["final"]["test"]["theta_fit"] > d["base"]["test"]["theta_fit"]
    step = d["steps"][0]
    assert set(step) >= {"effect", "evidence", "score", "added_params", "test_before", "test_after", "kept"}
    assert step["kept"] is True and "c_arm" in step["added_params"]
    assert "c_arm" in d["final_params"] and isinstance(d["unexplained"], list)
    rep = (out / "report.md").read_text()
    assert "arm_coulomb_friction" in rep and "held-out" in rep.lower()
    assert (out / "model_vs_data.png").stat().st_size > 1000
    assert (out / "residual_arm_coulomb_friction.png").stat().st_size > 1000
    assert "named effects: arm_coulomb_friction" in cap.out
    # the final model runs anywhere (load_model: the simulator node, the predictors): its effects, M, Ts
    import numpy as np

    from furuta_model.effects import simulate_with_effects
    from furuta_model.io.results import load_model
    from furuta_model.plant import make_plant

    m = load_model(out)
    assert (m.structure, m.effects, m.ts, m.memory) == ("effects", tuple(d["final"]["effects"]), 0.002, d["memory"])
    fp = d["final_params"]
    u = np.sin(np.arange(800) * 0.01)
    base = {k: fp.get(k, 0.0) for k in ("alpha", "a", "b", "gl", "d", "k")}
    ref = simulate_with_effects(base, {"c_arm": fp["c_arm"]}, u, memory=d["memory"])
    np.testing.assert_array_equal(make_plant(m).simulate(u).state(), ref.state())


def test_discover_cli_missing_bag_fails_with_reason(tmp_path, capsys):
    rc = main(["--train", str(tmp_path / "nope"), "--test", str(tmp_path / "nope2"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "furuta-discover: error" in err and "nope" in err


def test_discover_cli_bad_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--train", "x"])
    assert e.value.code == 2


def test_discover_cli_bad_config(bags, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("no_such_key: 3\n")
    train, test = bags
    rc = main(["--train", *train, "--test", *test, "--out", str(tmp_path / "o"), "--config", str(cfg)])
    assert rc == 1
    assert "no_such_key" in capsys.readouterr().err
