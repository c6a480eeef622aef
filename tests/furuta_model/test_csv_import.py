"""CSV import: qube and generic formats, bag round trips with the controller, every bad-CSV error."""
from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest

from furuta_model.controller import PDController
from furuta_model.errors import ConfigError, DataError
from furuta_model.io.bags import read_experiment
from furuta_model.io.csv_import import (CONTROLLER_CHECK_TOL, QUBE_COLUMNS, controller_of, import_csv,
                                        parse_column_map, read_generic_csv, read_qube_csv)

QUBE = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))
QUBE2 = QUBE.parent / "qube-servo2-controller2"
CSVS2 = sorted(QUBE2.glob("*.csv"))
CTRL = "kp_theta = 6.0\nkd_theta = 1.8\nkp_alpha = 30.0\nkd_alpha = 2.5\ntau = 50.0\n"


def _qube_csv(path: pathlib.Path, n: int = 50, seed: int = 0, ctrl: str = CTRL) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    c = PDController.from_toml_text(ctrl)
    cols = {"t": 0.002 * np.arange(n), "target_theta": np.zeros(n), "target_alpha": np.zeros(n),
            "theta": np.round(rng.normal(0, 0.05, n) / 0.003) * 0.003,
            "alpha": np.round(rng.normal(0, 0.02, n) / 0.003) * 0.003, "feedforward": rng.uniform(-0.5, 0.5, n)}
    r = c.run(cols["theta"], cols["alpha"], ts=0.002, feedforward=cols["feedforward"])
    cols.update(control_output=r.control_output, plant_input=r.plant_input, saturation=r.saturation)
    lines = [", ".join(QUBE_COLUMNS)] + [", ".join(f"{cols[k][i]:.17e}" for k in QUBE_COLUMNS) for i in range(n)]
    path.write_text("\n".join(lines) + "\n")
    return cols


def test_qube_conventions(tmp_path: pathlib.Path) -> None:
    cols = _qube_csv(tmp_path / "run1.csv")
    e = read_qube_csv(tmp_path / "run1.csv")
    assert e.name == "run1" and e.ts == pytest.approx(0.002) and e.n == 50
    np.testing.assert_array_equal(e.beta, cols["alpha"] + math.pi)
    np.testing.assert_array_equal(e.u, cols["plant_input"])
    np.testing.assert_array_equal(e.extras["voltage"], cols["control_output"] + cols["feedforward"])
    assert set(e.extras) == {"target_theta", "target_alpha", "feedforward", "control_output", "saturation", "voltage"}


def test_import_round_trip_with_controller(tmp_path: pathlib.Path) -> None:
    d = tmp_path / "data"
    d.mkdir()
    (d / "controller.toml").write_text(CTRL)
    for i in range(2):
        _qube_csv(d / f"run{i}.csv", seed=i)
    bags = import_csv(sorted(d.glob("*.csv")), tmp_path / "out")
    assert [b.name for b in bags] == ["run0", "run1"]
    for b in bags:
        assert (b / "controller.toml").read_text() == CTRL
        e = read_experiment(b)
        e0 = read_qube_csv(d / f"{b.name}.csv")
        for f in ("u", "theta", "beta"):
            np.testing.assert_array_equal(getattr(e, f), getattr(e0, f))
        assert set(e.extras) == set(e0.extras) - {"voltage"}  # commanded voltage lives on /furuta/voltage
        for k in e.extras:
            np.testing.assert_array_equal(e.extras[k], e0.extras[k])
        assert e.source["input_topic"] == "/furuta/applied_voltage"
        assert "/furuta/voltage" in e.source["message_counts"]
        assert controller_of(e) == PDController.from_toml_text(CTRL)
        # the controller also travels without the metadata copy (file beside the bag)
        assert e.source["custom_data"]["controller_format"] == "qube-pd-v1"
    with pytest.raises(DataError, match="already exists"):
        import_csv([d / "run0.csv"], tmp_path / "out")


def test_different_controllers_travel_with_their_runs(tmp_path: pathlib.Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ctrl_b = CTRL.replace("kp_alpha = 30.0", "kp_alpha = 40.0")
    _qube_csv(tmp_path / "a" / "ra.csv")
    _qube_csv(tmp_path / "b" / "rb.csv", ctrl=ctrl_b)
    (tmp_path / "a" / "controller.toml").write_text(CTRL)
    (tmp_path / "b" / "controller.toml").write_text(ctrl_b)
    out = tmp_path / "bags"
    import_csv([tmp_path / "a" / "ra.csv", tmp_path / "b" / "rb.csv"], out)
    assert controller_of(read_experiment(out / "ra")).kp_alpha == 30.0
    assert controller_of(read_experiment(out / "rb")).kp_alpha == 40.0
    # --controller overrides the file beside the CSVs
    import_csv([tmp_path / "b" / "rb.csv"], tmp_path / "bags2", controller=tmp_path / "b" / "controller.toml")
    assert controller_of(read_experiment(tmp_path / "bags2" / "rb")).kp_alpha == 40.0


def test_importer_checks_the_controller_against_control_output(tmp_path: pathlib.Path) -> None:
    _qube_csv(tmp_path / "ra.csv")
    (tmp_path / "controller.toml").write_text(CTRL)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(CTRL.replace("kp_theta = 6.0", "kp_theta = 6.06"))  # 1 % off in one gain
    # the right controller: agreement to round-off, recorded in the bag
    (b,) = import_csv([tmp_path / "ra.csv"], tmp_path / "ok")
    chk = json.loads(read_experiment(b).source["custom_data"]["controller_check"])
    assert chk["ok"] is True and chk["max_abs_V"] < 1e-12 and chk["tol_V"] == CONTROLLER_CHECK_TOL
    # a wrong one: an error naming the run and the size of the mismatch, and no bag written
    with pytest.warns(UserWarning, match="max mismatch"):
        e = read_qube_csv(tmp_path / "ra.csv", controller=PDController.from_toml(wrong), controller_check="warn")
    size = e.source["controller_check"]["max_abs_V"]
    assert 1e-4 < size < 1.0
    with pytest.raises(DataError, match=rf"ra\.csv: the controller .* max mismatch {size:.3g} V at row \d+"):
        import_csv([tmp_path / "ra.csv"], tmp_path / "bad", controller=wrong)
    assert not (tmp_path / "bad").exists()
    # the flag downgrades it to a warning; the bag records the failed check
    with pytest.warns(UserWarning, match=rf"ra\.csv: .* max mismatch {size:.3g} V"):
        (b,) = import_csv([tmp_path / "ra.csv"], tmp_path / "warned", controller=wrong, controller_mismatch="warn")
    chk = json.loads(read_experiment(b).source["custom_data"]["controller_check"])
    assert chk["ok"] is False and chk["max_abs_V"] == pytest.approx(size)
    with pytest.raises(ConfigError, match="controller_mismatch"):
        import_csv([tmp_path / "ra.csv"], tmp_path / "x", controller_mismatch="ignore")


def test_cli_controller_mismatch_flag(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    from furuta_identifier.cli_import import main

    _qube_csv(tmp_path / "ra.csv")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(CTRL.replace("kd_alpha = 2.5", "kd_alpha = 3.0"))
    assert main([str(tmp_path / "ra.csv"), "--controller", str(wrong), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "ra.csv" in err and "max mismatch" in err
    assert main([str(tmp_path / "ra.csv"), "--controller", str(wrong), "--out", str(tmp_path / "o"),
                 "--allow-controller-mismatch"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "max mismatch" in err
    assert (tmp_path / "o" / "ra" / "metadata.yaml").is_file()


def test_qube_needs_a_controller(tmp_path: pathlib.Path) -> None:
    _qube_csv(tmp_path / "r.csv")
    with pytest.raises(ConfigError, match="no controller.toml"):
        import_csv([tmp_path / "r.csv"], tmp_path / "out")


def test_generic_column_map(tmp_path: pathlib.Path) -> None:
    n = 20
    p = tmp_path / "g.csv"
    t = 0.01 * np.arange(n)
    p.write_text("time,arm,pend,volts,ref\n" + "\n".join(f"{t[i]},{0.1 * i},{0.2 * i},{i % 3},{-i}" for i in range(n)))
    e = read_generic_csv(p, "t=time,theta=arm,alpha=pend,u=volts,ref=ref")
    assert e.ts == pytest.approx(0.01)
    np.testing.assert_allclose(e.beta, 0.2 * np.arange(n) + math.pi)
    np.testing.assert_array_equal(e.extras["ref"], -np.arange(n))
    yml = tmp_path / "map.yaml"
    yml.write_text("theta: arm\nbeta: pend\nu: volts\n")
    e2 = read_generic_csv(p, str(yml), ts=0.01)
    np.testing.assert_allclose(e2.beta, 0.2 * np.arange(n))
    bags = import_csv([p], tmp_path / "out", fmt="generic", columns="t=time,theta=arm,beta=pend,u=volts")
    np.testing.assert_allclose(read_experiment(bags[0]).theta, 0.1 * np.arange(n))
    with pytest.raises(ConfigError, match="positive ts"):
        read_generic_csv(p, str(yml))
    with pytest.raises(DataError, match=r"columns \['nope'\]"):
        read_generic_csv(p, "t=time,theta=nope,beta=pend,u=volts")
    with pytest.raises(ConfigError, match="needs a column map"):
        import_csv([p], tmp_path / "o2", fmt="generic")


@pytest.mark.parametrize("spec, msg", [
    ("theta=a,u=b", "exactly one of beta"),
    ("theta=a,beta=b,alpha=c,u=d", "exactly one of beta"),
    ("beta=b,u=d", "at least theta"),
    ("theta=a,beta=b,u=d,junk", "field=column"),
    ("theta=a,theta=b,beta=c,u=d", "twice"),
])
def test_bad_column_maps(spec: str, msg: str) -> None:
    with pytest.raises(ConfigError, match=msg):
        parse_column_map(spec)


@pytest.mark.parametrize("body, msg", [
    ("", "is empty"),
    (", ".join(QUBE_COLUMNS) + "\n" + ", ".join(["0"] * 9), "at least 2 data rows"),
    (", ".join(QUBE_COLUMNS[:-1]) + "\n" + "\n".join(", ".join([str(0.002 * i)] + ["0"] * 7) for i in range(3)),
     r"missing columns \['saturation'\]"),
    (", ".join(QUBE_COLUMNS) + "\n" + "0, " + ", ".join(["0"] * 8) + "\n0.002, x" + ", 0" * 7 + "\n",
     r"row 3, column 'target_theta': 'x' is not a number"),
    (", ".join(QUBE_COLUMNS) + "\n" + "0" + ", 0" * 8 + "\n0.002, 0\n", "row 3 has 2 fields"),
    (", ".join(QUBE_COLUMNS) + "\n" + "\n".join(", ".join([str(t)] + ["0"] * 8) for t in (0, 0.002, 0.005, 0.007)),
     "not uniform"),
    (", ".join(QUBE_COLUMNS) + "\n" + "\n".join(", ".join([str(0.002 * i)] + ["nan"] * 8) for i in range(3)),
     "not finite"),
    ("t, t, x\n0, 0, 0\n1, 1, 1\n", "duplicate column"),
])
def test_bad_csvs_name_file_row_and_column(tmp_path: pathlib.Path, body: str, msg: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(DataError, match=msg):
        read_qube_csv(p)


def test_missing_file(tmp_path: pathlib.Path) -> None:
    with pytest.raises(DataError, match="cannot read CSV"):
        read_qube_csv(tmp_path / "nope.csv")


@pytest.mark.skipif(not CSVS, reason=f"real QUBE-Servo 2 data not found at {QUBE}")
def test_real_run_round_trip(tmp_path: pathlib.Path) -> None:
    (b,) = import_csv(CSVS[:1], tmp_path)
    e, e0 = read_experiment(b), read_qube_csv(CSVS[0])
    assert e.n == 10000 and e.ts == pytest.approx(0.002)
    for f in ("u", "theta", "beta"):
        np.testing.assert_array_equal(getattr(e, f), getattr(e0, f))
    # the logged plant input is the clipped commanded voltage, exactly
    np.testing.assert_array_equal(e.u, np.clip(e0.extras["voltage"], -10, 10))
    assert controller_of(e) == PDController.from_toml(QUBE / "controller.toml")


@pytest.mark.skipif(not (CSVS and CSVS2), reason=f"real QUBE-Servo 2 data not found at {QUBE} and {QUBE2}")
def test_real_runs_reject_the_other_controllers_file(tmp_path: pathlib.Path) -> None:
    # each data set's own controller.toml reproduces its control_output; the other's is an error
    for csvs, own, other in ((CSVS, QUBE, QUBE2), (CSVS2, QUBE2, QUBE)):
        e = read_qube_csv(csvs[0], controller=PDController.from_toml(own / "controller.toml"))
        assert e.source["controller_check"]["max_abs_V"] < 1e-12
        with pytest.raises(DataError, match=rf"{csvs[0].stem}\.csv: .* max mismatch \d"):
            import_csv(csvs[:1], tmp_path / own.name, controller=other / "controller.toml")
