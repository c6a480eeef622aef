"""The closed loop over a GL-scheme structure (protocols.closed_loop_gl.GLClosedLoop): the structure's
own free run when the controller does nothing, the one PD implementation inside the loop, and a
planted paper parameter set recovered by identify / protocols.fit."""
from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest
from scipy import signal

from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.effects import EffectStructure
from furuta_model.errors import InvalidInputError
from furuta_model.experiment import Experiment
from furuta_model.params import PAPER_PARAMS
from furuta_model.structure import ModelStructure, PaperStructure

TS = 0.002
#: balances the paper's model at PAPER_PARAMS upright (a coarse gain scan of this test's author; the
#: QUBE's own gains do not: the paper's model couples the arm velocity, not its acceleration)
CTRL = PDController(6.0, -0.5, 20.0, 3.0, 50.0)
ZERO = PDController(0.0, 0.0, 0.0, 0.0, 50.0)
EFFS = ["arm_coulomb_friction", "input_delay", "pendulum_coulomb_friction", "input_offset", "beta_sensor_offset"]


def _signals(seed: int, n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])
    return {"target_theta": np.cumsum(slopes) * TS, "target_alpha": np.zeros(n), "feedforward": ff}


def _record(seed: int, ctrl: PDController, n: int = 3000, extras: dict | None = None,
            u: np.ndarray | None = None) -> Experiment:
    """A 'measured' record to start from: the pendulum near upright, swaying slowly (not at rest)."""
    t = np.arange(n) * TS
    rng = np.random.default_rng(seed)
    th = 0.05 * np.sin(2.0 * t + rng.uniform(0, 6))
    be = math.pi + 0.02 * np.cos(3.0 * t)
    return Experiment(f"r{seed}", TS, np.zeros(n) if u is None else u, th, be, source={"controller": ctrl.as_dict()},
                      extras=_signals(seed, n) if extras is None else extras)


def _effect_structure() -> tuple[EffectStructure, np.ndarray]:
    s = EffectStructure(EFFS)
    x = s.initial_guess(PAPER_PARAMS.to_array(), {"arm_coulomb_friction": 0.05, "input_delay": 0.003,
                                                   "pendulum_coulomb_friction": 0.2, "input_offset": 0.02,
                                                   "beta_sensor_offset": 0.01})
    return s, x


@pytest.mark.parametrize("which", ["paper", "effects"])
def test_with_every_gain_zero_the_loop_is_the_structures_free_run(which) -> None:
    """(a) gains 0, no feedforward, no logged voltage: the structure's own free run of the record cut
    at the start sample (zero input, the measured start state, empty memory)."""
    s, x = (PaperStructure(), PAPER_PARAMS.to_array()) if which == "paper" else _effect_structure()
    n = 2000
    exp = _record(3, ZERO, n, extras={"target_theta": np.zeros(n), "target_alpha": np.zeros(n),
                                       "feedforward": np.zeros(n)})
    cl = P.ClosedLoop(structure=s, start_time=0.3)
    assert isinstance(cl, P.GLClosedLoop) and isinstance(cl, ModelStructure)
    th, be, ub, ok = cl.simulate(x, exp)
    k0 = cl._k0(exp)
    assert ok and k0 == 150 and np.all(ub == 0.0)
    assert np.array_equal(th[:k0], exp.theta[:k0]) and np.array_equal(be[:k0], exp.beta[:k0])
    cut = Experiment("cut", TS, np.zeros(n - k0), exp.theta[k0:], exp.beta[k0:])
    free = s.predict(x, cut, x0=cl._setup(exp)["x0"], memory=cl.memory)
    assert not free.diverged and np.ptp(free.beta) > 0.5  # the pendulum falls: a real comparison
    np.testing.assert_allclose(th[k0:], free.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(be[k0:], free.beta, rtol=0, atol=1e-12)


def test_with_gains_zero_the_feedforward_drives_the_next_sample() -> None:
    """Gains 0 with a feedforward: the commands are clip(ff) and the GL step of sample k consumes the
    command of k - 1 (the physical loop's order): the free run of [u[k0-1], clip(ff[k0:n-1])]."""
    n = 1500
    exp = _record(4, ZERO.with_(u_max=0.3), n, u=np.linspace(-0.2, 0.2, n))
    s = PaperStructure()
    x = PAPER_PARAMS.to_array()
    cl = P.ClosedLoop(structure=s, start_time=0.2, memory=None)
    th, be, ub, ok = cl.simulate(x, exp)
    k0 = cl._k0(exp)
    ff = exp.extras["feedforward"]
    assert ok and np.array_equal(ub[k0:], np.clip(ff[k0:], -0.3, 0.3)) and np.array_equal(ub[:k0], exp.u[:k0])
    assert np.any(np.abs(ff[k0:]) > 0.3)  # the clip acts
    u_cut = np.r_[exp.u[k0 - 1], ub[k0:n - 1]]
    free = s.predict(x, Experiment("cut", TS, u_cut, exp.theta[k0:], exp.beta[k0:]), x0=cl._setup(exp)["x0"],
                     memory=None)
    np.testing.assert_allclose(th[k0:], free.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(be[k0:], free.beta, rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", ["paper", "effects"])
def test_the_loops_voltage_is_pdcontroller_run_on_its_own_angles(which) -> None:
    """(c) the one PD implementation: the loop's commands are PDController.run over the loop's angles
    (measured before the start, simulated after), references and feedforward."""
    s, x = (PaperStructure(), PAPER_PARAMS.to_array()) if which == "paper" else _effect_structure()
    exp = _record(5, CTRL)
    cl = P.ClosedLoop(structure=s, start_time=0.4)
    th, be, ub, ok = cl.simulate(x, exp)
    k0 = cl._k0(exp)
    assert ok and np.max(np.abs(be[k0:] - math.pi)) < 0.3  # balanced
    r = CTRL.run(th, be - math.pi, ts=TS, target_theta=exp.extras["target_theta"],
                 target_alpha=exp.extras["target_alpha"], feedforward=exp.extras["feedforward"])
    np.testing.assert_allclose(ub[k0:], r.plant_input[k0:], rtol=0, atol=1e-11)
    assert np.std(ub[k0:]) > 0.05
    tj = cl.predict(x, exp)
    assert np.array_equal(tj.u, ub) and np.array_equal(tj.theta, th)


def _planted_paper() -> tuple[np.ndarray, list[Experiment]]:
    truth = PAPER_PARAMS.to_array() * np.array([1.02, 0.97, 1.04, 0.98, 1.03, 0.96])
    gen = P.ClosedLoop(structure=PaperStructure(), start_time=0.3)
    data = []
    for seed in (11, 12):
        e = _record(seed, CTRL, 3000)
        x0 = None
        # the protocol's start state is the smoothed measurement at the start sample, which depends on the
        # simulated record after it: iterate to the fixed point, so the data is the loop from that state
        for _ in range(40):  # a contraction: about halves the change each round
            th, be, ub, ok = gen.simulate(truth, e, x0)
            assert ok and np.max(np.abs(be[150:] - math.pi)) < 0.3
            d = Experiment(f"gl{seed}", TS, ub, th, be, source=e.source, extras=e.extras)
            x0 = gen._setup(d)["x0"]
        th2, be2, _, _ = gen.simulate(truth, d)
        assert np.max(np.abs(th2 - th)) < 1e-9 and np.max(np.abs(be2 - be)) < 1e-9
        data.append(d)
    return truth, data


def test_identify_and_fit_recover_a_planted_paper_parameter_set() -> None:
    """(b) data of the GL closed loop at a planted paper parameter set: identify(ClosedLoop(structure=
    PaperStructure()), optimizer="none") is protocols.fit and recovers it (within 0.1 %)."""
    from furuta_model.identification import IdentificationConfig, identify

    truth, data = _planted_paper()
    cl = P.ClosedLoop(structure=PaperStructure(), start_time=0.3)
    start = cl.x_init(dict(zip(cl.param_names, truth * np.array([0.97, 1.06, 0.95, 1.04, 0.94, 1.05]))))
    cfg = IdentificationConfig(optimizer="none", polish_max_nfev=60, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(data[:1], data[1:], cfg, structure=cl, x_init=start)
        f = P.fit(cl, data[:1], start, max_nfev=60)
    assert np.array_equal(r.x, f.x) and r.fit.fun == f.fun
    assert r.protocol == "closed-loop" and r.structure_name == "paper+closed-loop" and r.x0 == {}
    for k, v in zip(cl.param_names, truth):
        assert r.named_params[k] == pytest.approx(v, rel=1e-3), k  # the data is the loop itself: near exact
    sc = P.evaluate(cl, r.x, data[1:])
    assert sc[0].theta_fit > 95.0 and sc[0].beta_fit > 90.0
    assert float(cl.cost(truth[None], data).sum()) < 1e-3 * float(cl.cost(start[None], data).sum())


def test_horizon_restarts_pickling_and_refused_options() -> None:
    s = PaperStructure()
    x = PAPER_PARAMS.to_array()
    exp = _record(6, CTRL)
    cl = P.ClosedLoop(structure=s, start_time=0.4)
    h = cl.with_horizon(200)
    th, be, _, ok = h.simulate(x, exp)
    one, _, _, _ = cl.simulate(x, exp)
    k0 = cl._k0(exp)
    assert ok and np.array_equal(th[k0:k0 + 200], one[k0:k0 + 200]) and not np.array_equal(th, one)
    c2 = pickle.loads(pickle.dumps(cl))
    assert type(c2) is P.GLClosedLoop and np.array_equal(c2.cost(x[None], [exp]), cl.cost(x[None], [exp]))
    with pytest.raises(InvalidInputError, match="not options"):
        P.ClosedLoop(structure=s, effects=["input_delay"])
    with pytest.raises(InvalidInputError, match="start_time"):
        P.ClosedLoop(structure=s, start_time=0.0)


def test_the_global_search_takes_the_gl_closed_loop() -> None:
    """protocols.search over the GL closed loop: seeded, and better than its start."""
    truth, data = _planted_paper()
    cl = P.ClosedLoop(structure=PaperStructure(), start_time=0.3)
    start = cl.x_init(dict(zip(cl.param_names, truth * np.array([0.97, 1.06, 0.95, 1.04, 0.94, 1.05]))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = P.search(cl, data[:1], optimizer="de", population=8, iterations=3, seed=1, x_init=start[None])
        r2 = P.search(cl, data[:1], optimizer="de", population=8, iterations=3, seed=1, x_init=start[None])
    assert np.array_equal(r.x, r2.x) and r.fun == float(cl.cost(r.x[None], data[:1]).sum())
    # the start is among the wolves (it comes back through the search's unit coordinates: last bits)
    assert r.fun <= float(cl.cost(start[None], data[:1]).sum()) * (1 + 1e-12)
    assert r.fun < float(cl.cost(cl.x_init()[None], data[:1]).sum())


def test_a_term_registered_as_an_expression_acts_in_the_gl_closed_loop() -> None:
    """The loop steps the structure's own kernels (runtime_kernels, compiled with the registered
    terms): the pendulum friction registered again as an expression gives the built-in one's loop."""
    from furuta_model import registry as R

    spec = R.register(R.EffectSpec("toy_cl_pend_friction", "toy", "pendulum", "c_tq", "rad/s^2", 0.0, (0.0, 5.0),
                                   "beta_ddot - c_tq*sg(beta_dot)",
                                   free_run=R.FreeRun(0.05, "beta_dot", kernel="-c_tq*sg(beta_dot, 0.05)")))
    try:
        exp = _record(7, CTRL)
        x = np.r_[PAPER_PARAMS.to_array(), 0.4]
        a = P.ClosedLoop(structure=EffectStructure(["toy_cl_pend_friction"]), start_time=0.4).simulate(x, exp)
        b = P.ClosedLoop(structure=EffectStructure(["pendulum_coulomb_friction"]), start_time=0.4).simulate(x, exp)
        c = P.ClosedLoop(structure=PaperStructure(), start_time=0.4).simulate(x[:6], exp)
        assert a[3] and b[3] and c[3]
        for i in range(3):
            np.testing.assert_allclose(a[i], b[i], rtol=0, atol=1e-12)
        assert np.max(np.abs(a[1] - c[1])) > 1e-3  # the friction acts
    finally:
        R.unregister(spec.identifier)
