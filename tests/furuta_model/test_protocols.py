"""Closed-loop and multiple-shooting protocols: planted-truth recovery, cost/residual agreement,
baseline maths, configuration, bad input."""
from __future__ import annotations

import math
import pathlib
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.errors import ConfigError, InvalidInputError
from furuta_model.experiment import Experiment
from furuta_model.structure import ModelStructure

CTRL = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
REPO = pathlib.Path(__file__).resolve().parents[2]
TS = 0.002


def _truth(seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    # near what the QUBE-Servo 2 gives (the loop must stay balanced), each entry drawn +-5 %
    base = {"a": -3.0, "b": 24.0, "c_arm": 0.035, "r_react": 0.24, "u_off": -0.03, "delay": 0.003, "gl": 128.0, "d": 0.27,
            "c_pend": 0.13, "k_acc": 1.02, "k_cf": 1.26, "grav_off": 0.003}
    return {k: v * rng.uniform(0.95, 1.05) for k, v in base.items()}


def _planted(seed: int, n: int = 4000, truth: dict[str, float] | None = None,
             effects: list[str] | None = None) -> tuple[Experiment, dict[str, float]]:
    """A closed-loop run of the physical model with the QUBE controller and known parameters
    (default :func:`_truth` with every effect; else ``truth`` with only ``effects`` on)."""
    rng = np.random.default_rng(seed)
    truth = _truth(seed) if truth is None else truth
    # like the logged runs: slow target ramps (0.25 rad/s) and a smoothed random feedforward
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    tt = np.cumsum(slopes) * TS
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])
    extras = {"target_theta": tt, "target_alpha": np.zeros(n), "feedforward": ff}
    src = {"controller": CTRL.as_dict()}
    dummy = Experiment("dummy", TS, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0, effects=effects)
    x = sim.x_init(truth)
    th, be, ub, ok = sim.simulate(x, dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    exp = Experiment(f"planted{seed}", TS, ub, th, be, source=src, extras=extras)
    return exp, truth


@pytest.fixture(scope="module")
def planted() -> list[tuple[Experiment, dict[str, float]]]:
    return [_planted(s) for s in (1, 2)]


def test_structures_satisfy_the_protocol() -> None:
    for s in (P.ClosedLoop(), P.ShootingPendulum(), P.ShootingServo()):
        assert isinstance(s, ModelStructure)
        assert s.bounds.shape == (len(s.param_names), 2)
        assert s.protocol


def test_closed_loop_recovers_planted_parameters(planted) -> None:
    exps = [e for e, _ in planted]
    # the same truth for both runs: refit the second with the first's truth
    truth = planted[0][1]
    s0 = P.ClosedLoop(start_time=0.0)
    e2 = planted[1][0]
    th, be, ub, _ = s0.simulate(s0.x_init(truth), e2, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    exps = [exps[0], Experiment("b", TS, ub, th, be, source=e2.source, extras=e2.extras)]
    s = P.ClosedLoop()
    rng = np.random.default_rng(7)
    start = s.x_init({k: v * rng.uniform(0.9, 1.1) for k, v in truth.items()})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = P.fit(s, exps, start, max_nfev=60)
    for k in ("a", "b", "gl", "k_acc", "r_react", "delay"):
        assert f.params[k] == pytest.approx(truth[k], rel=0.03), k
    assert f.params["d"] == pytest.approx(truth["d"], rel=0.15)  # weakly determined around the upright
    sc = P.evaluate(s, f.x, exps)
    assert min(x.theta_fit for x in sc) > 99 and min(x.beta_fit for x in sc) > 99


def test_multiple_shooting_recovers_planted_pendulum_and_servo(planted) -> None:
    exp, truth = planted[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fp = P.fit(P.ShootingPendulum(horizon=50), [exp])
        fs = P.fit(P.ShootingServo(horizon=100), [exp])
    # smoothing the drive (12 Hz) and the initial rates biases the estimates a little
    assert fp.params["gl"] == pytest.approx(truth["gl"], rel=0.05)
    assert fp.params["k_acc"] == pytest.approx(truth["k_acc"], rel=0.05)
    assert fs.params["b"] == pytest.approx(truth["b"], rel=0.05)
    pe = P.evaluate(P.ShootingPendulum(horizon=50), fp.x, [exp])[0]
    sv = P.evaluate(P.ShootingServo(horizon=100), fs.x, [exp])[0]
    # noise-free data, yet about 97 %: the zero-phase smoothing of the drive and of the initial rates
    # limits multiple shooting (the real runs give 96.4 %)
    assert pe.beta_fit > 95 and pe.beta_fit > pe.beta_fit_baseline + 50
    assert sv.theta_fit > 95 and sv.theta_fit > sv.theta_fit_baseline


class _Wrapped:
    """A protocol object of no known class: every attribute its inner protocol's (evaluate reads its
    flags, not its type); ``predicts`` and the baseline can be overridden."""

    def __init__(self, inner, predicts=None, baseline=True) -> None:
        self._inner = inner
        if predicts is not None:
            self.predicts = predicts
        if not baseline:
            self.baseline = None

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_evaluate_reads_the_protocols_flags_not_their_type(planted) -> None:
    exp, truth = planted[0]
    for s in (P.ClosedLoop(start_time=0.7), P.ShootingPendulum(horizon=50), P.ShootingServo(horizon=100)):
        x = s.x_init(truth)
        ref = P.evaluate(s, x, [exp])[0].as_dict()
        assert P.evaluate(_Wrapped(s), x, [exp])[0].as_dict() == ref  # the same numbers, any class
        # scored on what it predicts (NaN for the measured other angle), from its start_time
        nan = [k for k in ("theta_fit", "beta_fit") if math.isnan(ref[k])]
        assert nan == [f"{o}_fit" for o in ("theta", "beta") if o not in s.predicts]
        later = P.evaluate(s, x, [exp], transient=1.5)[0]
        assert later.as_dict() != ref
    # its own flags: a protocol that says it predicts theta only is not scored on beta
    cl = P.ClosedLoop(start_time=0.7)
    only = P.evaluate(_Wrapped(cl, predicts=("theta",)), cl.x_init(truth), [exp])[0]
    full = P.evaluate(cl, cl.x_init(truth), [exp])[0]
    assert only.theta_fit == full.theta_fit and math.isnan(only.beta_fit) and math.isnan(only.beta_rmse)
    # the baseline is scored where the protocol has one
    sp = P.ShootingPendulum(horizon=50)
    assert math.isnan(P.evaluate(_Wrapped(sp, baseline=False), sp.x_init(truth), [exp])[0].beta_fit_baseline)
    assert math.isnan(full.theta_fit_baseline) and math.isnan(full.beta_fit_baseline)


@pytest.mark.parametrize("make", [lambda: P.ClosedLoop(), lambda: P.ClosedLoop(horizon=700),
                                  lambda: P.ShootingPendulum(horizon=40), lambda: P.ShootingServo(horizon=90)])
def test_cost_is_the_sum_of_squared_residuals(planted, make) -> None:
    s = make()
    exps = [e for e, _ in planted]
    X = np.array([s.x_init(planted[0][1]), s.x_init()])
    c = s.cost(X, exps)
    assert c.shape == (2, 2)
    for i in range(2):
        r = np.concatenate([s._residual_one(X[i], e, j, exps) for j, e in enumerate(exps)])
        if np.all(np.isfinite(c[i])):
            assert c[i].sum() == pytest.approx(np.sum(r ** 2), rel=1e-9)


def test_cost_is_inf_for_invalid_parameters(planted) -> None:
    exps = [planted[0][0]]
    for s in (P.ClosedLoop(), P.ShootingServo()):
        x = s.x_init()
        x[s.param_names.index("a")] = 0.5  # unstable arm
        assert np.isinf(s.cost(x[None], exps)).all()
    s = P.ShootingPendulum()
    x = s.x_init()
    x[s.param_names.index("gl")] = -1.0
    assert np.isinf(s.cost(x[None], exps)).all()


def test_closed_loop_starts_from_the_logged_controller(planted) -> None:
    exp, truth = planted[0]
    s = P.ClosedLoop()
    th, be, ub, ok = s.simulate(s.x_init(truth), exp)
    k0 = 250
    # the first simulated command uses the measured state and the re-run filter: the logged one
    assert ub[k0] == pytest.approx(exp.u[k0], abs=1e-12)
    assert np.array_equal(th[:k0], exp.theta[:k0])
    # quantising what the controller sees changes nothing at a measured (already quantised) start
    q = 2 * math.pi / 2048
    e2 = Experiment("q", TS, exp.u, np.round(exp.theta / q) * q, np.round((exp.beta - math.pi) / q) * q + math.pi,
                    source=exp.source, extras=exp.extras)
    _, _, uq, _ = P.ClosedLoop(quantization=q).simulate(s.x_init(truth), e2)
    _, _, u0, _ = P.ClosedLoop().simulate(s.x_init(truth), e2)
    assert uq[k0] == pytest.approx(u0[k0], abs=1e-9)


def test_effects_switch_parameters_off() -> None:
    s = P.ClosedLoop(effects=["arm_acceleration_coupling", "input_delay"])
    assert s.param_names == ("a", "b", "delay", "gl", "d", "k_acc")
    full = dict(zip(P.PHYS_NAMES, s.full_vector(s.x_init())))
    assert full["r_react"] == 0.0 and full["c_arm"] == 0.0 and full["k_cf"] == 0.0 and full["delay"] == 0.004
    off = P.ShootingServo(effects=[])
    assert off.param_names == ("a", "b") and dict(zip(P.PHYS_NAMES, off.full_vector(off.x_init())))["delay"] == 0
    assert s.base_params(s.x_init()).alpha == 1.0


_BASE = ["arm_acceleration_coupling", "centrifugal_term", "pendulum_reaction_on_arm", "arm_coulomb_friction",
         "pendulum_coulomb_friction", "gravity_offset", "input_offset", "input_delay"]
_EXTENSIONS = {"arm_spring": 0.2, "arm_friction_transition": 0.3, "input_dead_zone": 0.05, "arm_stiction": 0.05,
               "arm_inertia_variation": 0.3, "arm_quadratic_drag": 0.05, "pendulum_friction_transition": 0.3,
               "pendulum_quadratic_drag": 0.05, "base_tilt": -0.01}


@pytest.mark.parametrize("effect", sorted(_EXTENSIONS))
def test_extension_terms_are_exact_at_neutral_and_act_away_from_it(planted, effect) -> None:
    exp, truth = planted[0]
    name = P.EFFECT_PARAMS[effect]
    on = P.ClosedLoop(effects=_BASE + [effect])
    off = P.ClosedLoop(effects=_BASE)
    neutral = P.NEUTRAL.get(name, 0.0)
    th0, be0, u0, ok0 = off.simulate(off.x_init(truth), exp)
    th1, be1, u1, ok1 = on.simulate(on.x_init({**truth, name: neutral}), exp)
    assert ok0 and ok1
    assert np.array_equal(th0, th1) and np.array_equal(be0, be1) and np.array_equal(u0, u1)
    th2, be2, _, ok2 = on.simulate(on.x_init({**truth, name: neutral + _EXTENSIONS[effect]}), exp)
    assert ok2 and max(np.max(np.abs(th2 - th0)), np.max(np.abs(be2 - be0))) > 1e-6
    # the same term in the subsystem that hosts it (multiple shooting)
    sub = P.ShootingServo if name in P.SERVO_NAMES else P.ShootingPendulum
    s_on, s_off = sub(effects=_BASE + [effect]), sub(effects=_BASE)
    r0, _ = s_off.predict_signal(s_off.x_init(truth), exp)
    r1, _ = s_on.predict_signal(s_on.x_init({**truth, name: neutral}), exp)
    r2, _ = s_on.predict_signal(s_on.x_init({**truth, name: neutral + _EXTENSIONS[effect]}), exp)
    assert np.array_equal(r0, r1) and np.max(np.abs(r2 - r0)) > 1e-7


def test_closed_loop_recovers_a_planted_spring_and_tilt() -> None:
    """Data whose arm is pulled towards theta = 0 and whose upright moves with the arm angle (random
    magnitudes): the closed-loop fit with both terms switched on recovers them."""
    rng = np.random.default_rng(11)
    k_th, g_th = float(rng.uniform(0.1, 0.3)), float(rng.uniform(-0.012, -0.004))
    truth = {**_truth(3), "k_th": k_th, "g_th": g_th}
    eff = _BASE + ["arm_spring", "base_tilt"]
    sim = P.ClosedLoop(start_time=0.0, effects=eff)
    exps = []
    for seed in (5, 6):
        e, _ = _planted(seed)
        th, be, ub, ok = sim.simulate(sim.x_init(truth), e, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
        assert ok
        exps.append(Experiment(f"s{seed}", TS, ub, th, be, source=e.source, extras=e.extras))
    s = P.ClosedLoop(effects=eff)
    start = s.x_init({**{k: v * rng.uniform(0.95, 1.05) for k, v in truth.items()}, "k_th": 0.0, "g_th": 0.0})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = P.fit(s, exps, start, max_nfev=60)
    assert f.params["k_th"] == pytest.approx(k_th, rel=0.1)
    assert f.params["g_th"] == pytest.approx(g_th, rel=0.15)
    assert min(x.theta_fit for x in P.evaluate(s, f.x, exps)) > 99


@settings(max_examples=40, deadline=None)
@given(y0=st.floats(-3, 3), v=st.floats(-5, 5), h=st.integers(2, 60))
def test_baseline_is_exact_on_constant_velocity(y0: float, v: float, h: int) -> None:
    n = 300
    y = y0 + v * TS * np.arange(n)
    w = [(s, min(s + h, n)) for s in range(0, n, h)]
    np.testing.assert_allclose(P.constant_velocity_baseline(y, np.full(n, v), w, TS), y, atol=1e-12)


def test_bound_warnings() -> None:
    w = P.bound_warnings(("gl", "d"), [80.0, 1.0], [[5.0, 80.0], [0.0, 5.0]])
    assert len(w) == 1 and "gl" in w[0] and "upper bound 80" in w[0]


def test_shipped_config_loads() -> None:
    path = REPO / "src/furuta_identifier/config/qube-servo2.yaml"
    assert P.is_real_data_config(path) and not P.is_real_data_config(REPO / "nope.yaml")
    cfg = P.load_real_config(path)
    assert cfg.protocol == "closed-loop" and cfg.delay == pytest.approx(0.004)
    assert cfg.bounds["gl"][1] > 80
    assert len(cfg.train) == 10 and len(cfg.test) == 6 and not set(cfg.train) & set(cfg.test)
    sv, pe, cl = cfg.structures()
    assert (sv.horizon, pe.horizon) == (100, 50) and cl.controller == CTRL


def test_two_controller_configs_load() -> None:
    both = P.load_real_config(REPO / "src/furuta_identifier/config/qube-servo2-both.yaml")
    c2 = P.load_real_config(REPO / "src/furuta_identifier/config/qube-servo2-controller2.yaml")
    assert both.controller is None  # each run must carry its own
    assert c2.controller == PDController(2.0, 2.0, 35.0, 3.0, 50.0)
    assert isinstance(both.data, tuple) and len(both.data) == 2 and isinstance(c2.data, str)
    assert len(both.train) == 15 and len(both.test) == 9 and not set(both.train) & set(both.test)
    assert set(c2.train) <= set(both.train) and set(c2.test) <= set(both.test)
    ship = P.load_real_config(REPO / "src/furuta_identifier/config/qube-servo2.yaml")
    assert set(ship.train) <= set(both.train) and set(ship.test) <= set(both.test)
    assert both.as_dict()["per_run"] == list(both.per_run)
    # each run's pendulum zero from its own 1-4 s lead-in; every protocol starts after it
    assert both.lead_in == (1.0, 4.0) and both.lead_in_estimate == ("grav_off",)
    assert all(s.start_time == 4.0 for s in both.structures()) and both.structures()[1].start_rate == "integrator"
    assert ship.lead_in is None and ship.pendulum_start_rate == "central"  # the shipped figures unchanged
    assert both.structures()[1].fast_arm == "voltage" and ship.pendulum_fast_arm == "none"
    assert both.structures()[1].smoothing.accel_cutoff == 8.0 and both.structures()[0].smoothing.accel_cutoff == 12.0
    assert ship.smoothing.pendulum_cutoff is None


def test_per_run_nuisance_values_are_recovered() -> None:
    """Offsets that differ from run to run (planted) come back per run; the shared parameters too,
    and a run not in the fit is predicted with the mean."""
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0}
    eff = ["arm_acceleration_coupling", "gravity_offset", "input_offset"]
    offs = [(-0.01, 0.05), (0.004, -0.03), (0.012, 0.0)]
    exps = [_planted(seed, 3000, {**truth, "grav_off": g, "u_off": u}, eff)[0]
            for seed, (g, u) in zip((61, 62, 63), offs)]
    cl = P.ClosedLoop(effects=eff, start_time=0.2)
    f = P.fit_per_run(cl.with_horizon(500), exps, ["grav_off", "u_off"], cl.x_init({**truth, "gl": 110, "b": 20}),
                      max_nfev=40)
    f = P.fit_per_run(cl, exps, ["grav_off", "u_off"], f.x,
                      {p: [f.per_run[e.name][p] for e in exps] for p in ("grav_off", "u_off")}, max_nfev=40)
    for e, (g, u) in zip(exps, offs):
        assert f.per_run[e.name]["grav_off"] == pytest.approx(g, abs=2e-4)
        assert f.per_run[e.name]["u_off"] == pytest.approx(u, abs=5e-3)
    assert f.params["gl"] == pytest.approx(120.0, rel=0.01) and f.params["b"] == pytest.approx(22.0, rel=0.02)
    assert f.params["grav_off"] == pytest.approx(np.mean([g for g, _ in offs]), abs=2e-4)
    # through the pipeline: the curriculum carries the per-run values, the result records them
    cfg = P.RealDataConfig(effects=tuple(eff), start_time=0.2, curriculum=(500, None), max_nfev=20,
                           per_run=("grav_off", "u_off"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = P.identify_real(exps[:2], exps[2:], cfg)
    d = res.as_dict()
    assert set(d["fits"]["closed_loop"]["per_run"]) == {"planted61", "planted62"} and d["config"]["per_run"] == list(cfg.per_run)
    assert res.fits["closed_loop"].params["grav_off"] == pytest.approx(np.mean([g for g, _ in offs[:2]]), abs=1e-3)
    import json

    json.dumps(d, default=float)
    with pytest.raises(ConfigError, match="per_run"):
        P.fit_per_run(cl, exps, ["k_th"])
    with pytest.raises(ConfigError, match="per_run"):
        P.RealDataConfig.from_mapping({"effects": ["gravity_offset"], "closed_loop": {"per_run": ["u_off"]}})


def _planted_quiet(seed: int, truth: dict[str, float], effects: list[str], n: int = 4000,
                   quiet: int = 1500) -> Experiment:
    """A planted closed-loop run that only balances for its first ``quiet`` samples (the lead-in)."""
    e, _ = _planted(seed, n, truth, effects)
    ex = {k: v.copy() for k, v in e.extras.items()}
    for k in ("target_theta", "feedforward"):
        ex[k][:quiet] = 0.0
        if k == "target_theta":
            ex[k][quiet:] -= ex[k][quiet]
    dummy = Experiment("dummy", TS, e.u, e.theta, e.beta, source=e.source, extras=ex)
    sim = P.ClosedLoop(start_time=0.0, effects=effects)
    th, be, ub, ok = sim.simulate(sim.x_init(truth), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment(f"quiet{seed}", TS, ub, th, be, source=e.source, extras=ex)


def test_lead_in_estimates_each_runs_pendulum_zero() -> None:
    """A pendulum zero planted differently in every run is taken from each run's own lead-in: the
    same procedure for a run in the fit and a run not in it, which a per-run fit cannot predict."""
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0, "u_off": 0.02}
    eff = ["arm_acceleration_coupling", "gravity_offset", "input_offset"]
    zeros = (-0.012, 0.004, 0.015)
    exps = [_planted_quiet(s, {**truth, "grav_off": g}, eff) for s, g in zip((71, 72, 73), zeros)]
    lead = P.ClosedLoop(effects=eff, start_time=3.0, lead_in=(1.2, 3.0), lead_in_estimate=["grav_off"])
    for e, g in zip(exps, zeros):  # the balanced pendulum sits at its own upright on average
        assert lead.lead_in_values(e)[0] == pytest.approx(g, abs=3e-4)  # a tenth of an encoder count
    # at the truth (the shared correction 0) every run is predicted; one shared zero cannot do that
    shared = P.ClosedLoop(effects=eff, start_time=3.0)
    xs = shared.x_init({**truth, "grav_off": float(np.mean(zeros))})
    for e in exps:
        assert P.evaluate(lead, lead.x_init({**truth, "grav_off": 0.0}), [e])[0].beta_fit > 99
    assert min(s.beta_fit for s in P.evaluate(shared, xs, exps)) < 95
    # through the pipeline: fitted on two runs, the third (not in the fit) carries its own zero
    cfg = P.RealDataConfig.from_mapping({"effects": eff, "start_time": 0.5,
                                         "closed_loop": {"curriculum": [500, None], "max_nfev": 30, "lead_in": [1.2, 3.0],
                                                         "lead_in_estimate": ["grav_off"]}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = P.identify_real(exps[:2], exps[2:], cfg)
    assert res.fits["closed_loop"].params["grav_off"] == pytest.approx(0.0, abs=3e-4)
    assert res.fits["closed_loop"].structure["start_time"] == 3.0  # the lead-in is never scored
    assert "1.2-3 s" in res.fits["closed_loop"].structure["per_run_from_lead_in"]
    assert res.summary("test")["closed_loop"]["beta_fit"] > 98
    assert res.as_dict()["config"]["lead_in_estimate"] == ["grav_off"]
    from furuta_model.io.results import real_result_to_dict

    rj = real_result_to_dict(res, train=exps[:2], test=exps[2:])
    assert rj["protocol"]["lead_in"] == [1.2, 3.0] and "grav_off" in rj["protocol"]["per_run_from_lead_in"]
    assert rj["protocol"]["start_time"] == 3.0  # where the protocols start, after the lead-in
    with pytest.raises(ConfigError, match="lead_in"):
        P.ClosedLoop(effects=eff, start_time=1.0, lead_in=(1.2, 3.0), lead_in_estimate=["grav_off"])
    with pytest.raises(InvalidInputError, match="varies within the lead-in"):  # excited from the start
        lead.lead_in_values(_planted(74, 2000, truth, eff)[0])
    with pytest.raises(ConfigError, match="needs a lead_in"):
        P.ClosedLoop(effects=eff, lead_in_estimate=["grav_off"])
    with pytest.raises(ConfigError, match="unknown"):
        P.ClosedLoop(effects=eff, start_time=3.0, lead_in=(1.2, 3.0), lead_in_estimate=["gl"])
    with pytest.raises(ConfigError, match="gravity_offset"):
        P.RealDataConfig.from_mapping({"effects": ["input_offset"],
                                       "closed_loop": {"lead_in": [1, 2], "lead_in_estimate": ["grav_off"]}})


def test_integrator_start_rate_fits_noise_free_model_data(planted) -> None:
    """The semi-implicit Euler step carries the backward-difference rate; started from the central
    derivative, multiple shooting of the pendulum misfits its own model's noise-free data."""
    exp, truth = planted[0]
    fits = {}
    for sr in P.START_RATES:
        s = P.ShootingPendulum(horizon=50, start_rate=sr)
        fits[sr] = P.evaluate(s, s.x_init(truth), [exp])[0].beta_fit
    assert fits["integrator"] > fits["central"] + 1.0 and fits["integrator"] > 98
    cfg = P.RealDataConfig.from_mapping({"multiple_shooting": {"pendulum_start_rate": "integrator"}})
    sv, pe, _ = cfg.structures()
    assert pe.start_rate == "integrator" and sv.start_rate == "central"
    with pytest.raises(ConfigError, match="pendulum_start_rate"):
        P.RealDataConfig.from_mapping({"multiple_shooting": {"pendulum_start_rate": "forward"}})


@pytest.mark.parametrize("m, msg", [
    ({"protocol": "open-loop"}, "protocol"),
    ({"effects": ["telepathy"]}, "unknown"),
    ({"nonsense": 1}, "unknown key 'nonsense'"),
    ({"closed_loop": {"curriculum": [250]}}, "must end with null"),
    ({"multiple_shooting": {"horizon": 5}}, "multiple_shooting.horizon"),
    ({"controller": {"kp_theta": 1}}, "lacks keys"),
    ({"bounds": {"gl": 3}}, "bounds"),
])
def test_bad_configs(m, msg) -> None:
    with pytest.raises(ConfigError, match=msg):
        P.RealDataConfig.from_mapping(m)


def test_bad_inputs(planted) -> None:
    exp = planted[0][0]
    with pytest.raises(InvalidInputError, match="horizon"):
        P.ShootingPendulum(horizon=1)
    with pytest.raises(ConfigError, match="unknown effects"):
        P.ClosedLoop(effects=["magic"])
    with pytest.raises(ConfigError, match="bounds.gl"):
        P.ClosedLoop(bounds={"gl": (5.0, 1.0)})
    bare = Experiment("bare", TS, exp.u, exp.theta, exp.beta)
    with pytest.raises(ConfigError, match="lacks the extra signal 'target_theta'"):
        P.ClosedLoop().cost(P.ClosedLoop().x_init()[None], [bare])
    noctl = Experiment("noctl", TS, exp.u, exp.theta, exp.beta, extras=exp.extras)
    with pytest.raises(ConfigError, match="carries no controller"):
        P.ClosedLoop().cost(P.ClosedLoop().x_init()[None], [noctl])
    # a configured controller serves runs that carry none
    assert np.isfinite(P.ClosedLoop(controller=CTRL).cost(P.ClosedLoop().x_init(planted[0][1])[None], [noctl])).all()
    with pytest.raises(InvalidInputError, match="X must have shape"):
        P.ShootingServo().cost(np.zeros((1, 3)), [exp])


def test_fast_arm_term_completes_the_smoothed_pendulum_prediction(planted) -> None:
    """Driven and started from 12 Hz smoothed signals, multiple shooting of the pendulum predicts
    the smoothed beta; ``fast_arm`` adds k_acc cos(beta) times the arm's motion above the cut-off,
    from the encoder or from the voltage through the servo's gain (noise-free model data at the truth)."""
    for exp, truth in planted:
        fits, costs = {}, {}
        for fa in P.FAST_ARM:
            s = P.ShootingPendulum(horizon=50, start_rate="integrator", fast_arm=fa).with_servo(truth)
            x = s.x_init(truth)
            fits[fa] = P.evaluate(s, x, [exp])[0].beta_fit
            costs[fa] = float(s.cost(x[None], [exp])[0, 0])
            # the cost is the sum of the squared residuals the least squares sees
            assert costs[fa] == pytest.approx(float(np.sum(s._residual_one(x, exp, 0, [exp]) ** 2)), rel=1e-12)
        for fa in ("measured", "voltage"):
            assert fits[fa] > fits["none"] + 0.5 and fits[fa] > 99.0, (fa, fits)
            assert costs[fa] < 0.3 * costs["none"], (fa, costs)
        # the voltage term reads the servo values the structure holds: a wrong gain spoils it
        wrong = P.ShootingPendulum(horizon=50, start_rate="integrator", fast_arm="voltage").with_servo(
            {**truth, "b": 2.0 * truth["b"]})
        assert P.evaluate(wrong, wrong.x_init(truth), [exp])[0].beta_fit < fits["voltage"] - 0.5
        # k_acc switched off: no coupling, so no fast term
        off = [e for e in P.ALL_EFFECTS if e != "arm_acceleration_coupling"]
        s0, s1 = (P.ShootingPendulum(horizon=50, effects=off, fast_arm=fa) for fa in ("none", "voltage"))
        assert np.array_equal(s0.predict_signal(s0.x_init(truth), exp)[0], s1.predict_signal(s1.x_init(truth), exp)[0])
    cfg = P.RealDataConfig.from_mapping({"multiple_shooting": {"pendulum_fast_arm": "voltage"}})
    sv, pe, _ = cfg.structures()
    assert pe.fast_arm == "voltage" and sv.fast_arm == "none"
    assert pe.describe()["fast_arm"] == "voltage" and set(pe.describe()["fast_arm_servo"]) == {"b", "delay", "r_react"}
    with pytest.raises(ConfigError, match="pendulum_fast_arm"):
        P.RealDataConfig.from_mapping({"multiple_shooting": {"pendulum_fast_arm": True}})
    with pytest.raises(InvalidInputError, match="fast_arm"):
        P.ShootingPendulum(fast_arm="encoder")


def test_fast_double_integral_is_the_high_passed_euler_double_integral() -> None:
    """The voltage fast-arm term's integral: the semi-implicit Euler double integral of a signal,
    less its zero-phase low-pass (what the encoder term takes of a measured angle), away from the
    record's ends; with a cut-off at or above Nyquist nothing is above it."""
    from furuta_model.protocols.shooting import _fast_double_integral
    from furuta_model.protocols.signals import _lowpass

    rng = np.random.default_rng(3)
    acc = signal.lfilter([1.0], [1.0, -0.5], rng.normal(size=6000)) * 50.0
    om = np.cumsum(acc) * TS
    th = np.concatenate([[0.0], np.cumsum(om[:-1]) * TS])  # x[k+1] - 2 x[k] + x[k-1] = TS^2 acc[k]
    for fc, order in ((12.0, 4), (30.0, 2)):
        ref = th - _lowpass(th, fc, TS, order)
        got = _fast_double_integral(acc, TS, fc, order)
        k = slice(500, acc.size - 500)
        assert np.std(got[k] - ref[k]) < 1e-6 * np.std(ref[k])
        assert np.std(np.roll(got, 1)[k] - ref[k]) > 0.05 * np.std(ref[k])  # a sample off shows
    assert not np.any(_fast_double_integral(acc, TS, 0.5 / TS, 4))


def test_pendulum_cutoff_applies_to_the_pendulum_only(planted) -> None:
    """``smoothing.pendulum_cutoff`` is the pendulum's multiple-shooting cut-off (drive, start states,
    the fast-arm split); the servo and the closed loop keep ``accel_cutoff``."""
    exp, truth = planted[0]
    sm = P.Smoothing(accel_cutoff=12.0, pendulum_cutoff=8.0)
    assert sm.for_pendulum() == P.Smoothing(accel_cutoff=8.0) and P.Smoothing().for_pendulum() == P.Smoothing()
    cfg = P.RealDataConfig.from_mapping({"smoothing": {"pendulum_cutoff": 8.0},
                                         "multiple_shooting": {"pendulum_fast_arm": "voltage"}})
    sv, pe, cl = cfg.structures()
    assert pe.smoothing.accel_cutoff == 8.0 and sv.smoothing.accel_cutoff == 12.0 and cl.smoothing.accel_cutoff == 12.0
    assert cfg.as_dict()["smoothing"]["pendulum_cutoff"] == 8.0
    same = P.ShootingPendulum(smoothing=P.Smoothing(accel_cutoff=8.0), fast_arm="voltage").with_servo(truth)
    pe = pe.with_servo(truth)
    x = pe.x_init(truth)
    assert np.array_equal(pe.predict_signal(x, exp)[0], same.predict_signal(x, exp)[0])
    assert not np.array_equal(pe.predict_signal(x, exp)[0], P.ShootingPendulum(fast_arm="voltage").with_servo(
        truth).predict_signal(x, exp)[0])
    for bad in (0.0, -1.0, True, float("nan")):
        with pytest.raises(InvalidInputError, match="pendulum_cutoff"):
            P.Smoothing(pendulum_cutoff=bad)
    with pytest.raises(ConfigError, match="unknown keys"):
        P.Smoothing.from_mapping({"pendulum_cut": 8.0})


# -- protocols as objects over any structure of the family (issue 12, item 2)

def _gen(n: int = 2):
    from furuta_model.generate import generate_paper_experiments

    return generate_paper_experiments(seed=3)[:n]


def test_free_run_of_a_gl_structure_is_its_own_cost_and_least_squares_fits_it() -> None:
    from furuta_model.params import PAPER_PARAMS
    from furuta_model.structure import PaperStructure, PreparedData

    gen = _gen()
    data = PreparedData.from_experiments(gen)
    ps = PaperStructure()
    fr = P.FreeRun(ps)
    X = np.vstack([PAPER_PARAMS.to_array(), ps.bounds.mean(axis=1)])
    assert isinstance(fr, ModelStructure) and fr.structure is ps and fr.name == "paper"
    assert np.array_equal(fr.cost(X, data), ps.cost(X, data))
    r = fr.residuals(X[1], data)
    assert r @ r == pytest.approx(float(ps.cost(X[1:], data).sum()), rel=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = P.fit(fr, gen, X[0] * 1.05, max_nfev=30)  # the generator's truth is the paper's values
    for k, v in PAPER_PARAMS.as_dict().items():
        assert f.params[k] == pytest.approx(v, rel=2e-3), k
    assert f.structure["structure"]["scheme"] == "gl"
    (sc,) = P.evaluate(fr, f.x, gen[:1])
    assert sc.theta_fit > 99 and sc.beta_fit > 99


def _physical_free_run_data(s: "P.PhysicalStructure", truth: np.ndarray, rates: bool = False):
    fr = P.FreeRun(s)
    out = []
    for g in _gen():
        tr = fr.predict(truth, g)
        assert not tr.diverged
        out.append(Experiment(g.name, g.ts, g.u, tr.theta, tr.beta, tr.omega if rates else None,
                              tr.beta_dot if rates else None, x0=g.x0))
    return out


@pytest.mark.parametrize("optimizer", ["fogwo", "de"])
def test_global_search_identifies_the_physical_free_run(optimizer) -> None:
    from furuta_model.identification import IdentificationConfig, identify

    s = P.PhysicalStructure(effects=["arm_acceleration_coupling"])
    truth = s.x_init()
    exps = _physical_free_run_data(s, truth)
    cfg = IdentificationConfig(seed=1, population=12, iterations=10, optimizer=optimizer, uncertainty="none",
                               estimate_x0=False, checks=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(exps, [], cfg, structure=P.FreeRun(s))
    assert r.structure_name == "physical+free-run" and r.protocol == "free-run"
    for k, v in s.to_dict(truth).items():
        assert r.named_params[k] == pytest.approx(v, rel=1e-3, abs=1e-4), k


def test_multiple_shooting_wraps_the_physical_free_run() -> None:
    from furuta_model.structure import MultipleShooting

    s = P.PhysicalStructure(effects=["arm_acceleration_coupling"])
    truth = s.x_init()
    exps = _physical_free_run_data(s, truth, rates=True)
    ms = MultipleShooting(P.FreeRun(s), 200)
    assert ms.structure is s and ms.describe()["base"]["protocol"] == "free-run"
    # the model's own states, rates included: every restart continues the record, at the truth only
    c_true = float(ms.cost(truth[None], P.FreeRun(s).prepared(exps)).sum())
    c_off = float(ms.cost((truth * [1.0, 1.0, 1.1, 1.0, 1.0])[None], P.FreeRun(s).prepared(exps)).sum())
    assert c_true < 1e-9 * c_off
    r = ms.residuals(truth, exps)
    assert r @ r == pytest.approx(c_true, rel=1e-9)


def _cl_truth(truth):
    """A closed loop with five free parameters (a, b, gl, d and the two effects' k_acc, delay; the rest
    fixed at the truth) over the planted structure, and the true vector."""
    s = P.PhysicalStructure(effects=["arm_acceleration_coupling", "input_delay"],
                            fixed={k: v for k, v in truth.items() if k not in ("a", "b", "gl", "d", "k_acc", "delay")},
                            bounds={"gl": (100.0, 160.0), "b": (15.0, 35.0), "a": (-10.0, -0.5), "d": (0.0, 1.0)})
    cl = P.ClosedLoop(structure=s, start_time=0.5)
    return cl, np.array([truth[n] for n in s.param_names])


@pytest.mark.parametrize("optimizer", ["fogwo", "de"])
def test_global_search_then_least_squares_over_the_closed_loop(planted, optimizer) -> None:
    exp, truth = planted[0]
    cl, x_true = _cl_truth(truth)
    th, be, _, ok = cl.simulate(x_true, exp)
    assert ok
    data = [Experiment(exp.name, exp.ts, exp.u, th, be, source=exp.source, extras=exp.extras)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = P.search(cl, data, optimizer=optimizer, population=12, iterations=8, seed=2)
        r2 = P.search(cl, data, optimizer=optimizer, population=12, iterations=8, seed=2)
        f = P.fit(cl, data, r.x, max_nfev=40)
    assert np.array_equal(r.x, r2.x) and r.fun < float(cl.cost(cl.x_init()[None], data).sum())
    # the start state at 0.5 s comes from smoothed rates, so the optimum sits near (not at) the truth
    assert f.fun <= float(cl.cost(x_true[None], data).sum())
    for k, v in zip(cl.param_names, x_true):
        assert f.params[k] == pytest.approx(v, rel=2e-2, abs=2e-4), k


def _cl_planted_data(planted):
    """The search test's closed loop (five free parameters) and its data simulated at the truth."""
    exp, truth = planted[0]
    cl, x_true = _cl_truth(truth)
    data = []
    for i, (e, _) in enumerate(planted):
        th, be, _, ok = cl.simulate(x_true, e)
        assert ok
        data.append(Experiment(f"cl{i}", e.ts, e.u, th, be, source=e.source, extras=e.extras))
    return cl, x_true, data


def test_identify_runs_the_closed_loop_with_the_least_squares_fit(planted) -> None:
    """identify() takes the closed loop: no first-sample nuisances (the protocol starts from the
    measured state at its start sample), the fit is protocols.fit's bit for bit, scored from
    start_time, and result.json has the common schema."""
    from furuta_model.identification import IdentificationConfig, identify
    from furuta_model.io.results import result_to_dict

    cl, x_true, data = _cl_planted_data(planted)
    start = cl.x_init({n: v * f for n, v, f in zip(cl.param_names, x_true, (1.08, 0.93, 1.05, 0.9, 1.04))})
    cfg = IdentificationConfig(optimizer="none", polish_max_nfev=40, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(data[:1], data[1:], cfg, structure=cl, x_init=start)
        f = P.fit(cl, data[:1], start, max_nfev=40)
    assert np.array_equal(r.x, f.x) and r.fit.fun == f.fun and r.cost == f.fun
    for k, v in zip(cl.param_names, x_true):
        assert r.named_params[k] == pytest.approx(v, rel=2e-2, abs=2e-4), k
    assert r.protocol == "closed-loop" and r.structure_name == cl.name == "physical+closed-loop" and r.x0 == {}
    assert r.evaluations == 1 + f.nfev and r.optimizer.method == "none" and r.unpolished_cost > 10 * r.cost
    sc = P.evaluate(cl, r.x, data[1:])
    assert r.protocol_scores["test"][0].theta_fit == sc[0].theta_fit
    test = [m for m in r.experiments if m.role == "test"]
    assert test[0].theta.fit == sc[0].theta_fit and test[0].beta.fit == sc[0].beta_fit > 95.0
    d = result_to_dict(r)
    assert d["summary"]["test"]["theta_fit"] == pytest.approx(sc[0].theta_fit)
    assert d["summary"]["test"]["beta_fit"] == pytest.approx(sc[0].beta_fit)
    assert {"params", "cost", "iterations", "evaluations", "seed", "elapsed_s", "timing", "config",
            "experiments", "fit", "protocol_scores"} <= set(d)
    assert d["fit"]["params"] == f.params and d["protocol"] == "closed-loop"


@pytest.mark.parametrize("optimizer", ["fogwo", "de"])
def test_identify_searches_any_protocol(planted, optimizer) -> None:
    """identify's search over the closed loop is protocols.search, then protocols.fit from its best."""
    from furuta_model.identification import IdentificationConfig, identify

    cl, x_true, data = _cl_planted_data(planted)
    data = data[:1]
    cfg = IdentificationConfig(optimizer=optimizer, population=12, iterations=8, seed=2, polish_max_nfev=40)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(data, [], cfg, structure=cl)
        s = P.search(cl, data, optimizer=optimizer, population=12, iterations=8, seed=2)
        f = P.fit(cl, data, s.x, max_nfev=40)
    assert np.array_equal(r.optimizer.x, s.x) and np.array_equal(r.x, f.x)
    assert r.evaluations == s.nfev + f.nfev and r.iterations == s.nit


def test_identify_scores_a_shooting_protocol_on_the_output_it_predicts(planted) -> None:
    from furuta_model.identification import IdentificationConfig, identify

    exps = [e for e, _ in planted]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(exps[:1], exps[1:], IdentificationConfig(optimizer="none", polish_max_nfev=30, seed=0),
                     structure=P.ShootingPendulum())
    m = r.experiments[-1]
    assert m.role == "test" and math.isnan(m.theta.fit) and m.beta.fit > 90.0
    assert r.protocol_scores["test"][0].beta_fit == m.beta.fit
    with pytest.raises(ConfigError, match="multiple-shooting"):
        identify(exps[:1], [], IdentificationConfig(protocol="multiple-shooting"), structure=P.ShootingPendulum())
    with pytest.raises(ConfigError, match="curriculum"):  # a first-sample option is refused, not dropped
        identify(exps[:1], [], IdentificationConfig(curriculum=True), structure=P.ClosedLoop())
    with pytest.raises(InvalidInputError, match="x_init must have"):
        identify(exps[:1], [], structure=P.ClosedLoop(), x_init=[1.0, 2.0])


def test_shooting_refuses_a_gl_structure_and_identify_per_run_needs_a_measured_start(planted) -> None:
    from furuta_model.identification import identify
    from furuta_model.structure import PaperStructure

    with pytest.raises(ConfigError, match="per_run"):
        identify([planted[0][0]], [], structure=PaperStructure(), per_run=("a",))
    with pytest.raises(InvalidInputError, match="explicit scheme"):
        P.ShootingServo(structure=PaperStructure())  # type: ignore[arg-type]
    # the closed loop runs over a GL structure (test_closed_loop_gl.py)
    assert isinstance(P.ClosedLoop(structure=PaperStructure()), P.GLClosedLoop)
    with pytest.raises(InvalidInputError, match="takes a structure"):
        P.FreeRun(P.ClosedLoop())  # type: ignore[arg-type]
