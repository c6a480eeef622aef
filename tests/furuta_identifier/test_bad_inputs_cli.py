"""Adversarial cases for the offline command lines (issue 15): nothing lost, overwritten or crossed."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, Experiment, simulate
from furuta_model.io.bags import INTERRUPTED_KEY, write_experiment_bag
from furuta_identifier import cli_discover, cli_identify, cli_import

TS = 0.002
Q = 2 * np.pi / 2048
TINY = ["--population", "5", "--iterations", "1", "--no-polish", "--quiet", "--seed", "1"]


def _exp(name: str, n: int = 1500) -> Experiment:
    t = np.arange(n) * TS
    u = 0.4 * np.sin(2 * np.pi * 0.7 * t)
    tr = simulate(PAPER_PARAMS, u, ts=TS)
    return Experiment(name, TS, u, np.round(tr.theta / Q) * Q, np.round(tr.beta / Q) * Q, tr.omega, tr.beta_dot)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    return [str(write_experiment_bag(d / f"run{i}", _exp(f"run{i}"))) for i in range(2)]


@pytest.fixture(scope="module")
def bag(bags):
    return bags[0]


def test_identify_out_naming_a_file_fails_before_any_work(tmp_path, capsys) -> None:
    f = tmp_path / "a_file"
    f.write_text("mine")
    # the training bag does not even exist: the --out check comes first, before any reading
    rc = cli_identify.main(["--train", str(tmp_path / "nope"), "--out", str(f), *TINY])
    err = capsys.readouterr().err
    assert rc == 2 and "is a file" in err and "Traceback" not in err
    assert f.read_text() == "mine"


def test_identify_refuses_existing_results_and_overwrite_clears_only_its_own(bags, tmp_path, capsys) -> None:
    bag = bags[0]
    out = tmp_path / "res"
    assert cli_identify.main(["--train", bag, "--test", bags[1], "--out", str(out), *TINY]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs
    (out / "notes.txt").write_text("the user's own file")
    before = (out / "result.json").read_text()
    capsys.readouterr()
    # no silent replacement
    assert cli_identify.main(["--train", bag, "--out", str(out), *TINY]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "result.json").read_text() == before
    # --overwrite clears what furuta-identify wrote before (the old PNGs too), nothing else
    assert cli_identify.main(["--train", bag, "--out", str(out), "--overwrite", "--no-figures", *TINY]) == 0
    assert not list(out.glob("*.png")), "stale figures of the previous run left beside the new report"
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert json.loads((out / "result.json").read_text())["experiments"][0]["bag"] == bag


def test_discover_refuses_existing_results(tmp_path, bag, capsys) -> None:
    out = tmp_path / "disc"
    out.mkdir()
    (out / "discovery.json").write_text("{}")
    rc = cli_discover.main(["--train", bag, "--test", bag + "x", "--out", str(out), "--quiet"])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "discovery.json").read_text() == "{}"


def test_discover_out_naming_a_file_fails_before_any_work(tmp_path, capsys) -> None:
    f = tmp_path / "f"
    f.write_text("x")
    rc = cli_discover.main(["--train", str(tmp_path / "nope"), "--test", str(tmp_path / "nope"), "--out", str(f)])
    assert rc == 2 and "is a file" in capsys.readouterr().err


def test_absurd_population_is_refused_cleanly(bag, tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "furuta_identifier.cli_identify", "--train", bag, "--out",
                        str(tmp_path / "o"), "--population", "2000000000"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "--population must be between" in r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_identify_warns_about_an_interrupted_bag(tmp_path, capsys) -> None:
    b = write_experiment_bag(tmp_path / "cut", _exp("cut"), custom_data={INTERRUPTED_KEY: "killed at 3 s"})
    assert cli_identify.main(["--train", str(b), "--out", str(tmp_path / "o"), "--no-figures", *TINY]) == 0
    err = capsys.readouterr().err
    assert "interrupted recording" in err and "killed at 3 s" in err


def test_joint_names_can_be_mapped(tmp_path, capsys) -> None:
    b = write_experiment_bag(tmp_path / "other", _exp("other"), arm_joint="base_yaw", pendulum_joint="pole")
    assert cli_identify.main(["--train", str(b), "--out", str(tmp_path / "o1"), "--no-figures", *TINY]) == 1
    assert "--joints" in capsys.readouterr().err
    rc = cli_identify.main(["--train", str(b), "--out", str(tmp_path / "o2"), "--no-figures",
                            "--joints", "base_yaw,pole", *TINY])
    assert rc == 0, capsys.readouterr().err
    assert not (tmp_path / "o1").exists()  # the failed run removed the folder it created


def _csv(path, theta=None, u=None, n=200):
    theta = np.zeros(n) if theta is None else theta
    u = np.zeros(n) if u is None else u
    rows = ["t,theta,beta,u"] + [f"{k * TS:.6f},{float(theta[k])!r},0.0,{float(u[k])!r}" for k in range(n)]
    path.write_text("\n".join(rows) + "\n")
    return str(path)


GENERIC = ["--format", "generic", "--columns", "t=t,theta=theta,beta=beta,u=u"]


def test_import_validates_every_csv_before_writing_any(tmp_path, capsys) -> None:
    good = _csv(tmp_path / "good.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,theta,beta,u\n0,0,0,0\n0.002,zero,0,0\n0.004,0,0,0\n")
    out = tmp_path / "bags"
    assert cli_import.main([good, str(bad), "--out", str(out), *GENERIC]) == 2
    assert not (out / "good").exists(), "the good bag was written before the bad CSV failed"
    # the fixed rerun works
    bad.write_text("t,theta,beta,u\n0,0,0,0\n0.002,0,0,0\n0.004,0,0,0\n")
    assert cli_import.main([good, str(bad), "--out", str(out), *GENERIC]) == 0


def test_import_out_naming_a_file_fails_cleanly(tmp_path, capsys) -> None:
    f = tmp_path / "f"
    f.write_text("x")
    assert cli_import.main([_csv(tmp_path / "a.csv"), "--out", str(f), *GENERIC]) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err


@pytest.mark.parametrize("column,value,what", [("theta", 1e300, "beyond any encoder"),
                                               ("u", 1e300, "beyond the data's limit"),
                                               ("u", 10.5, "beyond the data's limit"),
                                               ("theta", 4.0, "more than half a turn")])
def test_import_refuses_non_physical_values_naming_the_row(tmp_path, capsys, column, value, what) -> None:
    x = np.zeros(200)
    x[57:] = value
    kw = {column: x}
    out = tmp_path / "bags"
    assert cli_import.main([_csv(tmp_path / "r.csv", **kw), "--out", str(out), *GENERIC]) == 2
    err = capsys.readouterr().err
    assert "row 59" in err and what in err
    assert not (out / "r").exists()


def _console_scripts() -> list[str]:
    import re

    root = Path(__file__).resolve().parents[2] / "src"
    return sorted(n for f in root.glob("*/setup.py") for n in re.findall(r'"([\w\-]+) = [\w.]+:\w+"', f.read_text()))


def test_every_console_script_has_help_and_version_without_starting_anything() -> None:
    bindir = Path(sys.executable).parent
    scripts = _console_scripts()
    assert "furuta_sim" in scripts and "furuta-bag" in scripts and len(scripts) >= 12
    for name in scripts:
        exe = bindir / name
        assert exe.exists(), f"{name} is not installed in {bindir}"
        for flag in ("--help", "--version"):
            t0 = time.monotonic()
            r = subprocess.run([str(exe), flag], capture_output=True, text=True, timeout=60)
            assert r.returncode == 0 and r.stdout.strip(), (name, flag, r.stderr[-500:])
            if flag == "--version":
                assert "furuta" in r.stdout and "0." in r.stdout, (name, r.stdout)
            # furuta_sim --help used to start a 500 Hz simulation (and never return)
            assert "simulating" not in r.stdout + r.stderr and time.monotonic() - t0 < 60
