"""scripts/fit_noise_model.py on imported real QUBE-Servo 2 bags: it adds one noise model per controller to a
result.json (a refit replaces its own), refuses runs of two controllers, and eval_twin_real.py runs with it."""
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
    capsys.readouterr()
    assert fit.main(["--model", str(out), "--bags", str(bags), "--runs", s1[0], s2[0], "--out",
                     str(tmp_path / "mixed.json")]) == 1
    assert "more than one controller" in capsys.readouterr().err
    # each run's predictor takes its own loop's (eval_twin_real streams them as the node does)
    ev = _script("eval_twin_real")
    assert ev.main(["--model", str(out), "--bags", str(bags), "--runs", s2[0], s1[0], "--no-closed-loop",
                    "--out", str(tmp_path / "twin.json")]) == 0
    rows = json.loads((tmp_path / "twin.json").read_text())["rows"]
    assert [r["noise_model"] for r in rows] == [True, True]
