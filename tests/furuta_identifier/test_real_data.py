"""The real QUBE-Servo 2 runs end to end: CSV -> bags (CLI) -> protocol fits -> held-out figures."""
from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
import warnings

import numpy as np
import pytest

from furuta_identifier.cli_import import main as import_main
from furuta_identifier.report_real import render_markdown
from furuta_model import protocols as P
from furuta_model.io.bags import read_experiment

REPO = pathlib.Path(__file__).resolve().parents[2]
QUBE = REPO.parent / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))
pytestmark = pytest.mark.skipif(len(CSVS) < 16, reason=f"real QUBE-Servo 2 data (16 CSVs) not found at {QUBE}")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list:
    out = tmp_path_factory.mktemp("qube")
    # two training runs and one held-out run, as in the config's split (train first, test last)
    files = [CSVS[0], CSVS[1], CSVS[-1]]
    assert import_main(["--format", "qube", *map(str, files), "--out", str(out)]) == 0
    return [read_experiment(out / f.stem) for f in files]


def test_cli_writes_one_bag_per_csv_with_the_controller(bags, capsys) -> None:
    for e in bags:
        assert e.n == 10000 and set(e.extras) >= {"target_theta", "target_alpha", "feedforward", "saturation"}
        assert (pathlib.Path(e.source["bag"]) / "controller.toml").is_file()


def test_cli_errors_are_reported(tmp_path, capsys) -> None:
    assert import_main(["--format", "qube", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.csv" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n3,4\n")
    (tmp_path / "controller.toml").write_text((QUBE / "controller.toml").read_text())
    assert import_main(["--format", "qube", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "missing columns" in capsys.readouterr().err


def test_fast_fits_beat_the_baseline_on_a_held_out_run(bags) -> None:
    train, test = bags[:2], bags[2:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pe, sv = P.ShootingPendulum(horizon=50), P.ShootingServo(horizon=100)
        fp, fs = P.fit(pe, train), P.fit(sv, train)
        (p,) = P.evaluate(pe, fp.x, test)
        (s,) = P.evaluate(sv, fs.x, test)
        # well below the targets (96.5 / 96 with 10 training runs), far above the naive baseline
        assert p.beta_fit > 93 and p.beta_fit > p.beta_fit_baseline + 40
        assert s.theta_fit > 93 and s.theta_fit > s.theta_fit_baseline + 20
        assert 90 < fp.params["gl"] < 160 and fp.params["k_acc"] > 0.5  # gl far above the paper's bound of 80
        # the pipeline of the shipped config, with a shorter curriculum
        cfg = P.load_real_config(REPO / "src/furuta_identifier/config/qube-servo2.yaml")
        res = P.identify_real(train, test, dataclasses.replace(cfg, curriculum=(250, None), max_nfev=15))
        (c,) = res.scores["closed_loop"]["test"]
    assert c.theta_fit > 85 and c.beta_fit > 80
    assert "Held-out figures" in render_markdown(res)


@pytest.mark.slow
def test_full_study_reaches_the_held_out_figures(tmp_path) -> None:
    spec = importlib.util.spec_from_file_location("study_real_data", REPO / "scripts" / "study_real_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--out", str(tmp_path), "--no-paper"]) == 0
    import json

    r = json.loads((tmp_path / "real_data.json").read_text())
    s = r["summary_test"]
    assert len(r["test"]) == 6 and not set(r["train"]) & set(r["test"])
    assert s["pendulum"]["beta_fit"] > 96.0 and s["pendulum"]["beta_fit_baseline"] < 50
    assert s["servo"]["theta_fit"] > 96.5 and s["servo"]["theta_fit_baseline"] < 60
    # with the arm spring, friction build-up speed and base tilt (95.9 / 91.3 measured)
    assert s["closed_loop"]["theta_fit"] > 94.5 and s["closed_loop"]["beta_fit"] > 90
    assert np.isfinite(s["closed_loop"]["beta_rmse"])


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("candidate, message", [
    ("w_gamma=3", "unknown config field 'w_gamma'"),
    ("arm_warp", "unknown effects ['arm_warp']"),
    ("max_nfev=0", "max_nfev"),
])
def test_cv_script_rejects_bad_candidates_before_reading_data(candidate, message, tmp_path, capsys) -> None:
    # no data is read: a bad candidate fails in the argument check, not after minutes of fitting
    rc = _script("cv_real_structure").main(["--data", str(tmp_path / "none"), "--candidate", candidate])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_cv_script_rejects_an_unknown_term_to_register(tmp_path, capsys) -> None:
    rc = _script("cv_real_structure").main(["--data", str(tmp_path / "none"), "--register", "arm_warp"])
    assert rc == 2
    assert "unknown terms ['arm_warp']" in capsys.readouterr().err


def test_the_candidate_terms_are_valid_registrations_outside_the_library() -> None:
    """scripts/candidate_terms.py's terms pass the registry's checks and become switchable by name;
    without the registration the library does not know them (the rejected ones stay out of it)."""
    from furuta_model import registry as R

    mod = _script("candidate_terms")
    for name, s in mod.TERMS.items():
        assert name not in P.EFFECT_PARAMS and s.physical.kernel is not None
        assert mod.register([name]) == []
        try:
            assert P.EFFECT_PARAMS[name] == s.param and name not in P.ALL_EFFECTS
            st = P.PhysicalStructure(effects=["input_delay", name])
            assert st.names[-1] == s.param
        finally:
            R.unregister(name)
        assert name not in P.EFFECT_PARAMS


def test_heldout_variation_reads_the_day_and_cuts_a_run(bags) -> None:
    mod = _script("heldout_variation_real")
    assert mod.day_of("qube_20230915T151946_676_881_536") == "20230915" and mod.day_of("run7") == "run7"
    e = bags[0]
    c = mod.truncated(e, 4.0)
    assert c.n == int(round(4.0 / e.ts)) and c.name == e.name and c.source == e.source
    np.testing.assert_array_equal(c.beta, e.beta[:c.n])
    assert all(len(v) == c.n for v in c.extras.values()) and set(c.extras) == set(e.extras)


def test_diagnosis_script_needs_a_split(tmp_path, capsys) -> None:
    cfg = tmp_path / "nosplit.yaml"
    cfg.write_text("real_data:\n  protocol: closed-loop\n  effects: [input_delay]\n")
    assert _script("diagnose_real_beta").main(["--config", str(cfg)]) == 2
    assert "needs a split" in capsys.readouterr().err


def test_leave_one_out_holds_every_run_out_once(tmp_path) -> None:
    import json

    import yaml

    doc = yaml.safe_load((REPO / "src/furuta_identifier/config/qube-servo2.yaml").read_text())
    doc["real_data"]["closed_loop"].update(curriculum=[250, None], max_nfev=10)  # a short pipeline
    cfg = tmp_path / "short.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    stems = [CSVS[0].stem, CSVS[1].stem, CSVS[-1].stem]
    rc = _script("study_real_data").main(["--config", str(cfg), "--data", str(QUBE), "--train", *stems[:2],
                                          "--test", stems[2], "--leave-one-out", "--out", str(tmp_path)])
    assert rc == 0
    r = json.loads((tmp_path / "leave_one_out.json").read_text())
    assert [row["run"] for row in r["rows"]] == stems
    for row in r["rows"]:  # each run predicted by a fit on the two others
        assert sorted(row["fitted_on"]) == sorted(set(stems) - {row["run"]})
        assert row["closed_loop.theta_fit"] > 80 and row["pendulum.beta_fit"] > 90
    assert r["mean"]["servo.theta_fit"] == pytest.approx(np.mean([row["servo.theta_fit"] for row in r["rows"]]))


def test_cross_controller_script_needs_runs_of_two_controllers(tmp_path, capsys) -> None:
    import yaml

    doc = yaml.safe_load((REPO / "src/furuta_identifier/config/qube-servo2-both.yaml").read_text())
    doc["real_data"]["split"] = {"train": [CSVS[0].stem], "test": [CSVS[1].stem]}  # controller 1 only
    doc["real_data"]["data"] = str(QUBE)
    cfg = tmp_path / "one.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    assert _script("cross_controller_real").main(["--config", str(cfg)]) == 2
    assert "exactly two controllers, found 1" in capsys.readouterr().err
