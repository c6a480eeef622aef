"""The discrepancy loop under multiple shooting (closed-loop data): agreement with the protocols'
shooting kernels, planted closed-loop truth, the real QUBE-Servo 2 runs, the CLI route, bad input."""
from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest
from scipy import signal

from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.discrepancy import _ShootData, discover_shooting, shooting_bounds
from furuta_model.errors import InvalidInputError
from furuta_model.experiment import Experiment

REPO = pathlib.Path(__file__).resolve().parents[2]
QUBE = REPO.parent / "shared" / "data" / "qube-servo2"
CONFIG = REPO / "src/furuta_identifier/config/qube-servo2.yaml"
CTRL = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
TS = 0.002


def _planted(seed: int, truth: dict[str, float], effects: list[str], n: int = 5000) -> Experiment:
    """A closed-loop run of the physical model (QUBE controller), effects not listed switched off."""
    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    tt = np.cumsum(slopes) * TS
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.6, 0.6, n // 10 + 1), 10)[:n])
    extras = {"target_theta": tt, "target_alpha": np.zeros(n), "feedforward": ff}
    src = {"controller": CTRL.as_dict()}
    dummy = Experiment("dummy", TS, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0, effects=effects)
    th, be, ub, ok = sim.simulate(sim.x_init(truth), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment(f"planted{seed}", TS, ub, th, be, source=src, extras=extras)


@pytest.fixture(scope="module")
def coupled() -> tuple[list[Experiment], float]:
    """Closed-loop data whose pendulum is driven through arm acceleration (random magnitude)."""
    k_acc = float(np.random.default_rng(7).uniform(0.8, 1.2))
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": k_acc}
    return [_planted(s, truth, ["arm_acceleration_coupling"]) for s in (11, 12, 13)], k_acc


def test_shooting_loop_runs_the_protocol_objects(coupled) -> None:
    from furuta_model import _kernels_real as kr

    exps, _ = coupled
    pe = P.ShootingPendulum(horizon=50, effects=[*P.ALL_EFFECTS[:8], "base_tilt"])
    xp = pe.x_init({"k_cf": 0.7, "c_pend": 0.2, "grav_off": 0.01, "g_th": -0.01})
    dp = _ShootData(exps, "pendulum", 50, None, 0.5)
    sv = P.ShootingServo(horizon=100, effects=[*P.ALL_EFFECTS[:8], "arm_spring", "arm_friction_transition",
                                               "arm_stiction"])
    xs = sv.x_init({"delay": 0.0031, "c_arm": 0.08, "r_react": 0.4, "u_off": 0.02, "k_th": 0.2, "v_arm": 0.3,
                    "c_s": 0.05})
    ds = _ShootData(exps, "servo", 100, None, 0.5)
    assert isinstance(dp.protocol, P.ShootingPendulum) and isinstance(ds.protocol, P.ShootingServo)
    assert isinstance(dp.protocol.structure, P.PhysicalStructure)
    pp, ps = {**pe.to_dict(xp), "k": 0.0}, sv.to_dict(xs)
    # the loop's residuals are the protocol's (the same windows, start states and drive signals), bit for bit
    np.testing.assert_array_equal(dp.residuals(pp), pe.residuals(xp, exps))
    np.testing.assert_array_equal(ds.residuals(ps), sv.residuals(xs, exps))
    for i, e in enumerate(exps):
        np.testing.assert_array_equal(dp.series(pp)[i], pe.predict_signal(xp, e)[0])
        np.testing.assert_array_equal(ds.series(ps)[i], sv.predict_signal(xs, e)[0])
    assert dp.n_res == pe.residuals(xp, exps).size
    # and the same numbers as the packed-window kernels the loop stepped before (e3251e2's route)
    out = np.empty(dp.idx.shape)
    kr.ms_pendulum_windows(dp.x(pp), dp.g("x0")[:, 0], dp.g("xd0")[:, 0], dp.g("thdd"),
                           dp.g("om"), dp.g("th"), dp.ts, out)
    np.testing.assert_array_equal(out[dp.mask], dp.predict(pp)[dp.mask])
    U = np.empty(ds.idx.shape)
    for i, e in enumerate(exps):
        ud = np.empty(e.n)
        kr.delayed_input(np.ascontiguousarray(e.u), ps["delay"], e.ts, ud)
        U[ds.rows == i] = ud[ds.idx[ds.rows == i]]
    out = np.empty(ds.idx.shape)
    kr.ms_servo_windows(ds.x(ps), ds.g("x0")[:, 0], ds.g("xd0")[:, 0], U, ds.g("be"), ds.g("bd"), ds.g("bdd"),
                        ds.ts, out)
    np.testing.assert_array_equal(out[ds.mask], ds.predict(ps)[ds.mask])
    # a diverged run: the protocol's rule, 10 rad on each of its counted samples, NaN in its series
    bad = {**pp, "d": -400.0}
    assert np.all(dp.residuals(bad) == 10.0) and np.isnan(dp.series(bad)[0][300:]).all()
    assert dp.fits(bad)["fits"][0] == -math.inf


def test_fit_shooting_is_protocols_fit_of_the_loops_protocol(coupled) -> None:
    import warnings

    from furuta_model.discrepancy import fit_shooting

    exps, k_acc = coupled
    d = _ShootData(exps[:2], "pendulum", 50, None, 0.5)
    b = shooting_bounds()
    names = ("gl", "d", "k_acc")  # the coupling replaced: k held at 0
    pr = d.fit_protocol(names, np.array([b[n] for n in names]), {"k": 0.0})
    assert isinstance(pr, P.ShootingPendulum) and pr.param_names == names and pr.structure.values["k_w"] == 0.0
    x = np.array([110.0, 0.4, 0.9])
    np.testing.assert_array_equal(pr.residuals(x, d.experiments), d.residuals({"k": 0.0, **dict(zip(names, x))}))
    f = fit_shooting("pendulum", ["arm_acceleration_coupling"], d, None, dict(zip(names, x)), b,
                     replace_coupling=True, max_nfev=30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = P.fit(pr, d.experiments, x, max_nfev=30)
    assert f.params == {"k": 0.0, **ref.params} and f.cost == ref.fun
    assert abs(f.params["k_acc"] - k_acc) < 0.05 * k_acc and d.protocol.param_names == P.PEND_NAMES


def test_planted_arm_acceleration_coupling_is_named_and_recovered(coupled) -> None:
    exps, k_acc = coupled
    res = discover_shooting(exps[:2], exps[2:], max_effects=1)
    assert res.named_effects == ("arm_acceleration_coupling",)
    assert abs(res.final["pendulum"].params["k_acc"] - k_acc) < 0.05 * k_acc
    b, f = res.base["pendulum"].test, res.final["pendulum"].test
    assert f["fit"] > 96.0 and f["fit"] > b["fit"] + 5 and f["fit"] > f["baseline_fit"] + 30
    d = res.as_dict()
    assert set(d["steps"][0]) >= {"effect", "evidence", "score", "added_params", "test_before", "test_after", "kept"}
    assert d["final"]["test"]["baseline"]["beta_fit"] < d["final"]["test"]["beta_fit"]
    json.dumps(d)


@pytest.mark.parametrize("effect, param, lo, hi, seeds, tol", [
    ("arm_coulomb_friction", "c_arm", 0.05, 0.12, (21, 22, 23), 0.3),
    # a position-dependent torque on the arm: from the physical structure, not the free-run library
    ("arm_spring", "k_th", 0.15, 0.3, (31, 32, 33), 0.2),
])
def test_planted_servo_term_is_named_after_the_coupling(effect, param, lo, hi, seeds, tol) -> None:
    """A servo term of random magnitude hidden in closed-loop data beside the coupling."""
    value = float(np.random.default_rng(seeds[0]).uniform(lo, hi))
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0, param: value}
    exps = [_planted(s, truth, ["arm_acceleration_coupling", effect]) for s in seeds]
    res = discover_shooting(exps[:2], exps[2:], max_effects=2)
    assert res.named_effects == ("arm_acceleration_coupling", effect)
    assert abs(res.final["servo"].params[param] - value) < tol * value
    assert res.final["servo"].test["fit"] > res.base["servo"].test["fit"]
    assert res.as_dict()["effect_library"][effect]["param"] == param


@pytest.mark.parametrize("effect, param, lo, hi, seeds, c_arm, tol", [
    # small forces on the arm at low speed (issue 14), beside the arm's dry friction
    ("arm_friction_transition", "v_arm", 0.3, 0.8, (41, 42, 43), 0.1, 0.5),
    ("arm_stiction", "c_s", 0.1, 0.2, (51, 52, 53), 0.05, 0.2),
])
def test_planted_low_speed_arm_friction_is_named(effect, param, lo, hi, seeds, c_arm, tol) -> None:
    """A low-speed friction term of random magnitude on top of Coulomb friction is named after it, and
    the held-out closed loop of the final model (each run with its own controller) beats the base's."""
    value = float(np.random.default_rng(seeds[0]).uniform(lo, hi))
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0, "c_arm": c_arm, param: value}
    exps = [_planted(s, truth, ["arm_acceleration_coupling", "arm_coulomb_friction", effect]) for s in seeds]
    res = discover_shooting(exps[:2], exps[2:], max_effects=4)
    assert res.named_effects == ("arm_acceleration_coupling", "arm_coulomb_friction", effect)
    assert abs(res.final["servo"].params[param] - value) < tol * value
    cl = res.closed_loop
    assert cl["final"]["theta_fit"] > 90.0 and cl["final"]["theta_fit"] > cl["base"]["theta_fit"]
    d = res.as_dict()
    assert d["effect_library"][effect]["param"] == param
    assert [st["closed_loop_after"] is not None for st in d["steps"]] == [True] * len(d["steps"])
    json.dumps(d)


def test_bad_inputs(coupled) -> None:
    exps, _ = coupled
    with pytest.raises(InvalidInputError, match="horizon"):
        discover_shooting(exps[:1], exps[1:2], horizon=1)
    with pytest.raises(InvalidInputError, match="max_effects"):
        discover_shooting(exps[:1], exps[1:2], max_effects=-1)
    with pytest.raises(InvalidInputError, match="test is empty"):
        discover_shooting(exps[:1], [])
    with pytest.raises(InvalidInputError, match="min_fit_gain"):
        discover_shooting(exps[:1], exps[1:2], min_fit_gain=-1.0)
    with pytest.raises(InvalidInputError, match="bounds.gl"):
        shooting_bounds({"gl": (5.0, 1.0)})
    with pytest.raises(InvalidInputError, match="magic"):
        discover_shooting(exps[:1], exps[1:2], candidates=["magic"])


CSVS = sorted(QUBE.glob("*.csv"))
real = pytest.mark.skipif(len(CSVS) < 16, reason=f"real QUBE-Servo 2 data (16 CSVs) not found at {QUBE}")


@real
def test_real_data_names_arm_acceleration_coupling_first() -> None:
    from furuta_model.io.csv_import import read_qube_csv

    cfg = P.load_real_config(CONFIG)
    train = [read_qube_csv(QUBE / f"{s}.csv") for s in cfg.train[:3]]
    test = [read_qube_csv(QUBE / f"{s}.csv") for s in cfg.test[:2]]
    res = discover_shooting(train, test, max_effects=2, horizon=cfg.pendulum_horizon,
                            servo_horizon=cfg.servo_horizon, smoothing=cfg.smoothing, bounds=dict(cfg.bounds))
    assert res.named_effects[0] == "arm_acceleration_coupling"
    b, f = res.base["pendulum"].test, res.final["pendulum"].test
    assert f["fit"] > b["fit"] + 30 and f["fit"] > 95 and f["fit"] > f["baseline_fit"] + 40
    assert 0.8 < res.final["pendulum"].params["k_acc"] < 1.3  # Lagrangian value 3 Lr / (2 Lp) = 0.99


@real
def test_cli_multiple_shooting_on_real_bags(tmp_path, capsys) -> None:
    from furuta_identifier.cli_discover import main as discover_main
    from furuta_identifier.cli_import import main as import_main

    cfg = P.load_real_config(CONFIG)
    stems = [cfg.train[0], cfg.train[1], cfg.test[0]]
    assert import_main(["--format", "qube", *(str(QUBE / f"{s}.csv") for s in stems), "--out", str(tmp_path)]) == 0
    out = tmp_path / "disc"
    rc = discover_main(["--config", str(CONFIG), "--train", str(tmp_path / stems[0]), str(tmp_path / stems[1]),
                        "--test", str(tmp_path / stems[2]), "--out", str(out), "--max-effects", "1", "--quiet"])
    assert rc == 0
    d = json.loads((out / "discovery.json").read_text())
    assert d["named_effects"] == ["arm_acceleration_coupling"]
    assert d["protocol"]["pendulum_horizon"] == 50 and d["protocol"]["servo_horizon"] == 100
    assert d["final"]["test"]["beta_fit"] > d["base"]["test"]["beta_fit"]
    assert set(d) >= {"base", "steps", "named_effects", "unexplained", "final_params", "final"}
    assert (out / "report.md").read_text().count("baseline") >= 1 and (out / "model_vs_data.png").is_file()
    # the bags carry their controllers: the held-out closed loop of the base and the final model is reported
    cl = d["closed_loop"]
    assert cl["final"]["beta_fit"] is not None and cl["final"]["runs"] == [stems[2]]
    assert "Closed loop on the held-out runs" in (out / "report.md").read_text()
    # --horizon needs the multiple-shooting protocol; the free-run route refuses a real_data: config
    assert discover_main(["--train", "x", "--test", "y", "--out", str(tmp_path / "disc2"), "--horizon", "50"]) == 1
    assert "--horizon" in capsys.readouterr().err
    assert discover_main(["--protocol", "free-run", "--config", str(CONFIG), "--train", "x", "--test", "y",
                          "--out", str(tmp_path / "disc3")]) == 1
    assert "real_data" in capsys.readouterr().err


def test_no_function_of_the_shooting_loop_is_over_100_lines() -> None:
    import ast

    import furuta_model.discrepancy.shooting as mod

    tree = ast.parse(pathlib.Path(mod.__file__).read_text())
    long = {n.name: n.end_lineno - n.lineno + 1 for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 100}
    assert not long, long


def test_discovery_json_records_the_smoothing_the_loop_applied(coupled) -> None:
    """A config's ``pendulum_cutoff`` (the pendulum protocol's own cut-off in identify_real) is not
    applied by the shooting loop, so ``discovery.json`` must not record it as applied."""
    from types import SimpleNamespace

    from furuta_model.discrepancy.shooting import _shooting_protocol

    exps, _ = coupled
    sm = P.Smoothing(pendulum_cutoff=8.0)
    d = _ShootData(exps, "pendulum", 50, sm, 0.5)
    assert d.protocol.smoothing.pendulum_cutoff is None  # the loop's drive: accel_cutoff
    lp = SimpleNamespace(trd={"pendulum": d}, bnd={})
    rec = _shooting_protocol(lp, 1.0, 50, 100, 0.5, [], [])["smoothing"]
    assert rec["pendulum_cutoff"] is None and rec["accel_cutoff"] == sm.accel_cutoff
