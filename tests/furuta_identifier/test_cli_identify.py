"""furuta-identify end to end on generated bags: files, exit codes, no rclpy."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, Experiment, simulate
from furuta_model.io.bags import write_experiment_bag
from furuta_identifier.cli_identify import ProgressBar, main

TS = 0.002
Q = 2 * np.pi / 2048


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    paths = []
    for i, (amp, f) in enumerate([(0.4, 0.7), (0.3, 1.2), (0.35, 0.5)]):
        n = 2500
        t = np.arange(n) * TS
        u = amp * np.sin(2 * np.pi * f * t) + 0.15 * np.sin(2 * np.pi * 2.1 * t)
        tr = simulate(PAPER_PARAMS, u, ts=TS)
        e = Experiment(f"run{i}", TS, u, np.round(tr.theta / Q) * Q, np.round(tr.beta / Q) * Q, tr.omega, tr.beta_dot)
        p = d / f"run{i}"
        write_experiment_bag(p, e)
        paths.append(str(p))
    return paths


def test_cli_writes_result_report_and_figures(bags, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("polish_max_nfev: 20\nrestarts: 0\n")
    rc = main(["--train", bags[0], bags[1], "--test", bags[2], "--out", str(out), "--population", "10",
               "--iterations", "8", "--seed", "3", "--config", str(cfg)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "result.json" in cap.out and "report.md" in cap.out
    assert "optimise" in cap.err  # the progress bar
    d = json.loads((out / "result.json").read_text())
    assert d["seed"] == 3 and d["config"]["population"] == 10 and d["config"]["polish_max_nfev"] == 20
    assert [e["bag"] for e in d["experiments"]] == bags
    assert d["timing"]["read"] > 0 and d["timing"]["report"] > 0
    for f in ("report.md", "fig3_servo.png", "fig4_pendulum.png", "fig5_bias.png", "convergence.png"):
        assert (out / f).exists(), f


def test_cli_no_polish_is_the_paper_protocol(bags, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    rc = main(["--train", bags[0], "--test", bags[2], "--out", str(out), "--population", "8", "--iterations",
               "3", "--seed", "1", "--no-polish", "--no-figures", "--quiet"])
    assert rc == 0
    d = json.loads((out / "result.json").read_text())
    assert d["polish"] is None and d["config"]["polish"] is False
    assert d["params"] == d["without_polish"]["params"]


def test_cli_errors_exit_nonzero_without_traceback(bags, tmp_path, capsys) -> None:
    rc = main(["--train", str(tmp_path / "nope"), "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "error" in err and "Traceback" not in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("wolves: 3\n")
    rc = main(["--train", bags[0], "--out", str(tmp_path / "x"), "--config", str(bad), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "wolves" in err
    with pytest.raises(SystemExit) as ei:
        main(["--out", "x"])
    assert ei.value.code == 2


def test_progress_bar_plain_text() -> None:
    import io

    s = io.StringIO()
    bar = ProgressBar(s)
    for i in range(0, 61):
        bar("optimise", i, 60, 1.0 / (i + 1))
    bar("polish", 1, 1, 0.1)
    lines = s.getvalue().splitlines()
    assert 15 <= len(lines) <= 30 and lines[-1].strip().startswith("polish")
    assert "[" in lines[0] and "60/60" in lines[-2]


def test_cli_module_does_not_import_rclpy() -> None:
    code = ("import sys, furuta_identifier.cli_identify, furuta_model.identification, furuta_identifier.report; "
            "print('rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli_installed_entry_point(bags, tmp_path) -> None:
    import shutil

    exe = shutil.which("furuta-identify")
    if exe is None:
        pytest.skip("furuta-identify not installed on PATH (run through ./run)")
    out = subprocess.run([exe, "--train", bags[0], "--out", str(tmp_path / "e"), "--population", "6",
                          "--iterations", "2", "--no-polish", "--no-figures", "--quiet", "--seed", "0"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "e" / "result.json").exists()


@pytest.mark.slow
def test_furuta_study_quick_writes_tables(tmp_path, capsys) -> None:
    from furuta_identifier.cli_study import main as study_main

    rc = study_main(["ablation", "--out", str(tmp_path), "--quick", "--duration", "3", "--seeds", "1", "--quiet"])
    assert rc == 0
    md = (tmp_path / "study_ablation.md").read_text()
    for m in ("gwo", "fogwo-literal", "fogwo", "de"):
        assert f"| {m} | yes |" in md and f"| {m} | no |" in md
    d = json.loads((tmp_path / "study_ablation.json").read_text())
    assert set(d["data"]["rows"]) >= {"gwo/polish", "fogwo/no-polish"}
    assert "Ablation" in (tmp_path / "report.md").read_text()
    with pytest.raises(SystemExit):
        study_main(["nope", "--out", str(tmp_path)])


@pytest.mark.slow
def test_furuta_study_random_truth_takes_the_start_conditions(tmp_path) -> None:
    from furuta_identifier.cli_study import main as study_main

    rc = study_main(["random-truth", "--out", str(tmp_path), "--quick", "--duration", "3", "--seeds", "1",
                     "--starts", "moving", "--quiet"])
    assert rc == 0
    d = json.loads((tmp_path / "study_random-truth.json").read_text())
    assert {r["start"] for r in d["data"]["runs"]} == {"moving"}
    assert "| moving |" in (tmp_path / "study_random-truth.md").read_text()
    with pytest.raises(SystemExit):
        study_main(["random-truth", "--out", str(tmp_path), "--starts", "rest,sideways"])


def test_real_data_config_routes_to_the_physical_protocols(bags, tmp_path, monkeypatch, capsys) -> None:
    """A config with a real_data: section goes to furuta_model.protocols.identify_real (stubbed here)."""
    import furuta_model.protocols as P

    seen = {}

    class Res:
        def as_dict(self):
            return {"fits": {}, "summary_test": {"closed_loop": {"theta_fit": 93.0}}}

    def fake_identify_real(train, test, config, *, progress=None):
        seen["n"] = (len(train), len(test))
        progress("servo", "stub")
        return Res()

    monkeypatch.setattr(P, "identify_real", fake_identify_real)
    monkeypatch.setattr("furuta_identifier.report_real.render_markdown",
                        lambda res, paper=None: "## Held-out figures\n")
    import furuta_model.io.results as R  # result.json of the stub: only its routing is checked here

    monkeypatch.setattr(R, "real_result_to_dict", lambda res, **kw: {
        "params": {"a": -1.0}, "protocol": {"name": "closed-loop"}, "warnings": [], "cost": 0.0, "experiments": [],
        "summary": {"test": {"n": 1, "theta_fit": 93.0, "beta_fit": None}}})
    cfg = tmp_path / "real.yaml"
    cfg.write_text("real_data:\n  protocol: closed-loop\n")
    rc = main(["--train", bags[0], "--test", bags[1], "--out", str(tmp_path / "r"), "--config", str(cfg)])
    assert rc == 0 and seen["n"] == (1, 1)
    d = json.loads((tmp_path / "r" / "real_data.json").read_text())
    assert d["kind"] == "real-data" and d["bags"]["train"] == [bags[0]]
    assert "Held-out" in (tmp_path / "r" / "report.md").read_text()


def test_zero_input_bag_is_refused_with_what_is_missing(tmp_path, capsys) -> None:
    """Before: 'theta 100 %, beta 100 %', gl = 76 for a true 24.8, exit 0."""
    n = 2500
    u = np.zeros(n)
    tr = simulate(PAPER_PARAMS, u, ts=TS)
    e = Experiment("idle", TS, u, tr.theta, tr.beta, tr.omega, tr.beta_dot)
    p = tmp_path / "idle"
    write_experiment_bag(p, e)
    rc = main(["--train", str(p), "--out", str(tmp_path / "out"), "--population", "6", "--iterations", "2"])
    err = capsys.readouterr().err
    assert rc != 0
    assert "zero input" in err and "Record at least one run" in err
    assert not (tmp_path / "out" / "result.json").exists()


def test_result_json_has_uncertainty_and_the_estimated_states(bags, tmp_path) -> None:
    out = tmp_path / "out"
    rc = main(["--train", bags[0], bags[1], "--test", bags[2], "--out", str(out), "--population", "10",
               "--iterations", "8", "--seed", "3", "--quiet", "--no-figures"])
    assert rc == 0
    d = json.loads((out / "result.json").read_text())
    u = d["uncertainty"]
    assert u["method"] == "jacobian" and set(u["std"]) == {"alpha", "a", "b", "gl", "d", "k"}
    assert all(v is not None and v > 0 for v in u["std"].values())
    C = np.array(u["corr"])
    assert np.allclose(C, C.T) and np.allclose(np.diag(C), 1.0)
    # these bags are driven from their first samples (no 0 V lead-in): their first samples were estimated
    assert d["estimated_x0"] == ["theta", "omega", "beta", "beta_dot"]
    assert "± std" in (out / "report.md").read_text()
