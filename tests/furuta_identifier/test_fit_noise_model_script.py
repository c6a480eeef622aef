"""scripts/fit_noise_model.py and furuta-identify --noise-model on imported real QUBE-Servo 2 bags: one noise
model per controller in a result.json (a refit replaces its own, runs of two controllers give two), and
eval_twin_real.py runs each run with its own loop's."""
from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest

from furuta_model.io.results import load_model, model_to_dict, write_result

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"
CSV1 = sorted((DATA / "qube-servo2").glob("*.csv"))
CSV2 = sorted((DATA / "qube-servo2-controller2").glob("*.csv"))
real = pytest.mark.skipif(len(CSV1) < 16 or len(CSV2) < 8, reason=f"real QUBE-Servo 2 data not found at {DATA}")


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@real
def test_one_noise_model_per_controller(tmp_path, physical_model, capsys) -> None:
    from furuta_identifier.cli_import import main as import_main

    bags = tmp_path / "bags"
    for csv in (CSV1[0], CSV1[1], CSV2[0], CSV2[1]):
        assert import_main(["--format", "qube", str(csv), "--out", str(bags)]) == 0
    s1, s2 = [c.stem for c in CSV1[:2]], [c.stem for c in CSV2[:2]]
    d = model_to_dict(physical_model())
    d["config"] = {"train": [str(bags / s) for s in s1], "test": []}
    res = write_result(d, tmp_path / "model")
    fit = _script("fit_noise_model")
    out = tmp_path / "nm" / "result.json"
    assert fit.main(["--model", str(res), "--bags", str(bags), "--out", str(out)]) == 0
    first = json.loads(out.read_text())["noise_models"]
    assert len(first) == 1 and first[0]["runs"] == s1 and first[0]["controller"]["kp_theta"] == 6.0
    # the second controller's runs add their own; a refit of the first replaces it
    assert fit.main(["--model", str(out), "--bags", str(bags), "--runs", *s2, "--out", str(out)]) == 0
    assert fit.main(["--model", str(out), "--bags", str(bags), "--out", str(out)]) == 0
    nms = load_model(out).noise_models
    assert [m.controller["kp_theta"] for m in nms] == [2.0, 6.0]  # controller 2's kept, controller 1's refitted
    assert nms[0].runs == tuple(s2) and nms[1].runs == tuple(s1)
    mixed = tmp_path / "mixed.json"  # runs of two controllers: one noise model each
    assert fit.main(["--model", str(res), "--bags", str(bags), "--runs", s1[0], s2[0], s2[1], "--out", str(mixed)]) == 0
    assert [(m.controller["kp_theta"], m.runs) for m in load_model(mixed).noise_models] == [(6.0, (s1[0],)),
                                                                                            (2.0, (s2[0], s2[1]))]
    # each run's predictor takes its own loop's (eval_twin_real streams them as the node does)
    ev = _script("eval_twin_real")
    assert ev.main(["--model", str(out), "--bags", str(bags), "--runs", s2[0], s1[0], "--no-closed-loop",
                    "--out", str(tmp_path / "twin.json")]) == 0
    rows = json.loads((tmp_path / "twin.json").read_text())["rows"]
    assert [r["noise_model"] for r in rows] == [True, True]


@real
def test_furuta_identify_noise_model_flag(tmp_path, capsys) -> None:
    """``furuta-identify --noise-model`` on a real-data config writes the result with its noise model (the
    script's, to the last digit), and refuses the flag for the paper's structure."""
    from furuta_identifier.cli_identify import main as identify_main
    from furuta_identifier.cli_import import main as import_main

    bags = tmp_path / "bags"
    for csv in CSV1[:3]:
        assert import_main(["--format", "qube", str(csv), "--out", str(bags)]) == 0
    cfg = REPO / "src" / "furuta_identifier" / "config" / "qube-servo2.yaml"
    runs = [str(bags / c.stem) for c in CSV1[:3]]
    assert identify_main(["--config", str(cfg), "--train", *runs[:2], "--test", runs[2], "--out", str(tmp_path / "id"),
                          "--no-figures", "--quiet", "--noise-model"]) == 0
    assert "noise model H = 50" in capsys.readouterr().out
    res = tmp_path / "id" / "result.json"
    nms = load_model(res).noise_models
    assert len(nms) == 1 and nms[0].runs == tuple(c.stem for c in CSV1[:2])
    # the same as the script fitting the written model afresh
    plain = json.loads(res.read_text())
    del plain["noise_models"]
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "result.json").write_text(json.dumps(plain))
    out = tmp_path / "nm.json"
    assert _script("fit_noise_model").main(["--model", str(tmp_path / "plain" / "result.json"), "--bags", str(bags),
                                            "--out", str(out)]) == 0
    again = load_model(out).noise_models[0]
    assert (again.coef == nms[0].coef).all()
    assert identify_main(["--train", runs[0], "--out", str(tmp_path / "paper"), "--noise-model"]) == 2
