"""Prediction modes of the streaming core (no ROS): k-step-ahead over the paper's model and the physical
structure (open loop and with the controller in the loop), the closed-loop free run, the model loader;
the disturbance model of the moving-horizon estimate (DISTURBANCES): a model whose pendulum zero and arm
input offset are off (as another power-up of the machine makes them) is corrected by estimating both
beside the state, the random-walk prior holds the estimate, an interruption forgets it."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from furuta_model import PAPER_PARAMS, InvalidInputError, simulate
from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.experiment import Experiment
from furuta_model.io.results import IdentifiedModel, load_model, model_from_dict
from furuta_model import _kernels_real as kr
from furuta_model.plant import PaperPlant, make_plant
from furuta_model.streaming import (DEFAULT_FREE_RUN_WINDOW, DEFAULT_WINDOW, DISTURBANCES, FreeRunPredictor,
                                    HorizonPredictor, StreamingPredictor, _History, _pd_filter, make_predictor,
                                    warm_up)

TS = 0.002
CTRL = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
TRUTH = {"a": -3.0, "b": 24.0, "c_arm": 0.035, "r_react": 0.24, "u_off": -0.03, "delay": 0.003, "gl": 128.0,
         "d": 0.27, "c_pend": 0.13, "k_acc": 1.02, "k_cf": 1.26, "grav_off": 0.003}


def physical_model() -> IdentifiedModel:
    s = P.ClosedLoop(start_time=0.0)
    full = s.full_vector(s.x_init(TRUTH))
    return IdentifiedModel("physical", dict(zip(P.PHYS_NAMES, map(float, full))), tuple(P.ALL_EFFECTS), TS, None)


def closed_loop_run(n: int = 3000, seed: int = 1) -> Experiment:
    """A noise-free closed-loop run of the physical model with the QUBE controller (the kernel's own)."""
    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    tt = np.cumsum(slopes) * TS
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])
    extras = {"target_theta": tt, "target_alpha": np.zeros(n), "feedforward": ff}
    src = {"controller": CTRL.as_dict()}
    dummy = Experiment("dummy", TS, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0)
    th, be, ub, ok = sim.simulate(sim.x_init(TRUTH), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment("planted", TS, ub, th, be, source=src, extras=extras)


def stream(pred, exp: Experiment, k0: int = 0) -> list:
    x = exp.extras
    return [pred.update(k * TS, exp.u[k], theta=exp.theta[k], beta=exp.beta[k], target_theta=x["target_theta"][k],
                        target_alpha=x["target_alpha"][k], feedforward=x["feedforward"][k]) for k in range(k0, exp.n)]


def test_paper_horizon_is_the_model_started_h_samples_earlier() -> None:
    """Memory 1: the state is the four numbers, so the moving-horizon estimate is exact and
    y(t | t - H) of the true model is the measurement."""
    rng = np.random.default_rng(0)
    n, H = 400, 30
    u = 0.3 * np.sin(2 * np.pi * 0.8 * np.arange(n) * TS) + 0.05 * rng.standard_normal(n)
    tr = simulate(PAPER_PARAMS, u, memory=1, x0=(0.1, 0.0, 0.2, 0.0))
    hp = HorizonPredictor(PAPER_PARAMS, horizon=H, window=20, memory=1)
    out = [hp.update(k * TS, u[k], theta=tr.theta[k], beta=tr.beta[k]) for k in range(n)]
    assert len(out) == n and [o.k for o in out] == list(range(n))
    assert [o.horizon for o in out[H:]] == [H] * (n - H) and out[5].horizon == 5  # shorter until H samples
    # an exact model: y(t | t - H) is the measurement itself, whatever the state estimate started from
    np.testing.assert_allclose([o.beta for o in out[60:]], tr.beta[60:], rtol=0, atol=1e-9)
    np.testing.assert_allclose([o.theta for o in out[60:]], tr.theta[60:], rtol=0, atol=1e-9)
    # the same predictor with the wrong input sequence is off: the inputs since t - H do enter
    hp2 = HorizonPredictor(PAPER_PARAMS, horizon=H, window=20, memory=1)
    out2 = [hp2.update(k * TS, u[k] if k % 50 < 40 else 0.0, theta=tr.theta[k], beta=tr.beta[k]) for k in range(n)]
    assert np.max(np.abs([o.beta - b for o, b in zip(out2[60:], tr.beta[60:])])) > 1e-4
    errs = np.array([o.error_beta for o in out[60:]])
    assert np.max(np.abs(errs)) < 1e-6 and hp.n_fallbacks == 0


def test_paper_plant_window_run_is_simulate_bit_for_bit() -> None:
    """PaperPlant.run calls the compiled kernel directly (the predictors' hot path): the same samples
    as hybrid.simulate over the same held inputs, with memory M and full memory, inside the history
    and reaching before it (0 V padded); bad parameters and a non-finite start still raise."""
    rng = np.random.default_rng(3)
    h = _History(300)
    for k in range(200):
        h.append(theta=0.0, beta=0.0, u=float(rng.uniform(-1, 1)))
    x0 = np.array([0.1, -0.3, 0.2, 0.5])
    for memory in (50, None):
        plant = make_plant(PAPER_PARAMS, ts=TS, memory=memory)
        for a, steps in ((120, 60), (0, 199), (-5, 30)):
            th, be, ok = plant.run(h, a, x0, steps)
            tr = simulate(PAPER_PARAMS, h.window("u", a, a + steps + 1), ts=TS, memory=memory, x0=tuple(x0))
            assert ok and th.size == steps + 1
            assert np.array_equal(th, tr.theta) and np.array_equal(be, tr.beta)
    with pytest.raises(InvalidInputError, match="x0"):
        plant.run(h, 10, np.array([0.0, math.nan, 0.0, 0.0]), 20)
    bad = PaperPlant(dataclasses.replace(PAPER_PARAMS, a=1.0), TS, 50)  # make_plant would refuse it
    for _ in range(2):  # every call, not only the first
        with pytest.raises(InvalidInputError, match="params.a"):
            bad.run(h, 10, x0, 20)


@pytest.mark.parametrize("mode", ["horizon", "closed_loop", "open_loop"])
def test_warm_up_runs_every_path_of_a_throwaway_predictor(mode: str) -> None:
    """warm_up fills the horizon and the window (a free run anchors and steps, a closed loop forecasts)
    on a predictor of its own: one built afterwards predicts exactly as one built without it."""
    exp = closed_loop_run(n=400)
    m = physical_model()
    ctrl = CTRL if mode != "open_loop" else None
    ref = stream(make_predictor(m, mode, horizon=20, window=30, controller=ctrl), exp)
    built, calls = [], []

    def make():
        pr = make_predictor(m, mode, horizon=20, window=30, controller=ctrl)
        if hasattr(pr, "forecast"):
            orig = pr.forecast
            pr.forecast = lambda *a: (calls.append(a), orig(*a))[1]
        built.append(pr)
        return pr

    n = warm_up(make)
    assert len(built) == 1 and n == 30 + (20 if mode == "horizon" else 0) + 5 and built[0].h.total == n
    if mode == "closed_loop":
        assert len(calls) == 1 and built[0]._x is not None  # anchored, then forecast
    after = stream(make_predictor(m, mode, horizon=20, window=30, controller=ctrl), exp)
    assert [(o.theta, o.beta) for o in after] == [(o.theta, o.beta) for o in ref]
    assert warm_up(lambda: make_predictor(PAPER_PARAMS, "horizon", horizon=5, window=5), samples=3) == 3


@pytest.mark.parametrize("loop", ["open", "controller"])
def test_physical_horizon_is_exact_on_noise_free_data(loop: str) -> None:
    exp = closed_loop_run()
    hp = HorizonPredictor(physical_model(), horizon=50, controller=CTRL if loop == "controller" else None)
    out = stream(hp, exp)
    assert len(out) == exp.n and hp.n_fallbacks == 0
    e = np.array([[o.error_theta, o.error_beta] for o in out[200:]])
    assert np.max(np.abs(e)) < 1e-5  # the estimate and the kernel agree with the data's kernel
    # far better than the naive prediction y(t - H) held
    naive = np.abs(exp.beta[250:] - exp.beta[200:-50]).max()
    assert naive > 100 * np.abs(e[50:, 1]).max()


def test_closed_loop_free_run_follows_the_planted_loop() -> None:
    exp = closed_loop_run()
    fp = FreeRunPredictor(physical_model(), controller=CTRL, window=40)
    out = stream(fp, exp)
    assert [o.horizon for o in out[:40]] == [0] * 40 and out[-1].horizon > 2000  # anchored after the window
    be = np.array([o.beta for o in out])
    assert np.max(np.abs(be[40:] - exp.beta[40:])) < 1e-9 and fp.n_resets == 0


def test_open_loop_physical_is_a_free_run_driven_by_the_voltage() -> None:
    exp = closed_loop_run(n=600)
    pr = make_predictor(physical_model(), "open_loop")
    assert isinstance(pr, FreeRunPredictor) and pr.plant.controlled is False
    out = stream(pr, exp)
    assert abs(out[100].beta - exp.beta[100]) < 1e-5  # before the unstable open loop parts from the data


def test_derivative_filter_is_the_controllers() -> None:
    rng = np.random.default_rng(2)
    e = rng.standard_normal(200)
    run = CTRL.run(e, np.zeros(200), ts=TS)
    g, c = CTRL.filter_coefficients(TS)
    y, ep, ys = 0.0, 0.0, []
    for v in e:
        y = _pd_filter(g, c, y, ep, v)
        ep = v
        ys.append(y)
    np.testing.assert_allclose(ys, run.d_theta, rtol=0, atol=1e-12)


def test_divergence_falls_back_to_the_held_measurement() -> None:
    exp = closed_loop_run(n=400)
    m = physical_model()
    wild = IdentifiedModel("physical", {**m.params, "b": 1e9}, m.effects, TS, None)  # |theta| > 1e6 rad in 0.1 s
    hp = HorizonPredictor(wild, horizon=50, iterations=0)
    out = stream(hp, exp)
    assert len(out) == exp.n and all(math.isfinite(o.beta) for o in out)
    assert hp.n_fallbacks > 0
    fb = [i for i, o in enumerate(out) if o.reset_reason and "held" in o.reset_reason]
    assert fb and out[fb[-1]].beta == exp.beta[fb[-1] - 50]


def test_gap_restarts_the_horizon() -> None:
    exp = closed_loop_run(n=400)
    hp = HorizonPredictor(physical_model(), horizon=50)
    x = exp.extras
    out = []
    for k in range(exp.n):
        stamp = k * TS + (1.0 if k >= 200 else 0.0)
        out.append(hp.update(stamp, exp.u[k], theta=exp.theta[k], beta=exp.beta[k],
                             target_theta=x["target_theta"][k], feedforward=x["feedforward"][k]))
    assert "gap" in out[200].reset_reason and out[200].horizon == 0 and out[250].horizon == 50
    assert hp.n_resets == 1


def test_make_predictor_modes_and_errors() -> None:
    paper = IdentifiedModel.paper(PAPER_PARAMS)
    assert isinstance(make_predictor(paper, "open_loop"), StreamingPredictor)
    assert isinstance(make_predictor(paper, "horizon", horizon=10), HorizonPredictor)
    with pytest.raises(InvalidInputError, match="controller"):
        make_predictor(paper, "closed_loop", controller=CTRL)
    with pytest.raises(InvalidInputError, match="controller"):
        make_predictor(physical_model(), "closed_loop")
    with pytest.raises(InvalidInputError, match="mode"):
        make_predictor(paper, "sideways")
    with pytest.raises(InvalidInputError, match="horizon"):
        HorizonPredictor(paper, horizon=0)
    # the window: each mode's own default, or the one given
    phys = physical_model()
    assert make_predictor(phys, "horizon", controller=CTRL).window == DEFAULT_WINDOW
    assert make_predictor(phys, "closed_loop", controller=CTRL).window == DEFAULT_FREE_RUN_WINDOW
    assert make_predictor(phys, "open_loop").window == DEFAULT_FREE_RUN_WINDOW
    assert make_predictor(phys, "closed_loop", controller=CTRL, window=30).window == 30
    assert make_predictor(phys, "horizon", window=30).window == 30


def test_model_from_dict_paper_and_bad() -> None:
    m = model_from_dict({"params": PAPER_PARAMS.as_dict(), "memory": 50, "ts": 0.002})
    assert m.structure == "paper" and m.paper_params() == PAPER_PARAMS
    with pytest.raises(Exception, match="params lack"):
        model_from_dict({"params": {"a": 1.0}})
    with pytest.raises(Exception, match="unknown physical"):
        model_from_dict({"params": {}, "structure": {"name": "physical", "values": {"zz": 1.0}}})


def test_load_model_of_a_missing_file(tmp_path) -> None:
    with pytest.raises(Exception, match="cannot read"):
        load_model(tmp_path / "nope.json")


def test_forecast_runs_the_loop_ahead_over_known_references() -> None:
    exp = closed_loop_run(n=800)
    fp = FreeRunPredictor(physical_model(), controller=CTRL, window=40)
    assert fp.forecast([0.0], [0.0], [0.0]) is None  # not anchored yet
    x = exp.extras
    t, H = 500, 60
    stream(fp, type(exp)(exp.name, TS, exp.u[: t + 1], exp.theta[: t + 1], exp.beta[: t + 1], source=exp.source,
                         extras={k: v[: t + 1] for k, v in x.items()}))
    th, be = fp.forecast(x["target_theta"][t + 1: t + 1 + H], x["target_alpha"][t + 1: t + 1 + H],
                         x["feedforward"][t + 1: t + 1 + H])
    # the model is the data's: the forecast is the run's own next H samples
    np.testing.assert_allclose(be, exp.beta[t + 1: t + 1 + H], atol=1e-9)
    np.testing.assert_allclose(th, exp.theta[t + 1: t + 1 + H], atol=1e-9)
    with pytest.raises(InvalidInputError):
        fp.forecast([0.0, 1.0], [0.0], [0.0])


# ---- the disturbance model ------------------------------------------------------------------------
OFFSET_BETA = math.radians(0.5)  # rad: the model's pendulum zero 0.5 deg off the data's
OFFSET_U = 0.05  # V


def shifted_model() -> IdentifiedModel:
    m = physical_model()
    v = dict(m.params)
    v["grav_off"] += OFFSET_BETA
    v["u_off"] += OFFSET_U
    return IdentifiedModel("physical", v, m.effects, m.ts, None)


@pytest.fixture(scope="module")
def run():
    return closed_loop_run(n=2500, seed=3)


def test_horizon_estimates_the_planted_offsets(run) -> None:
    wrong = shifted_model()
    plain = HorizonPredictor(wrong, horizon=50, controller=CTRL)
    e0 = np.array([[o.error_theta, o.error_beta] for o in stream(plain, run)[600:]])
    assert np.sqrt(np.mean(e0[:, 1] ** 2)) > math.radians(0.1)  # the offsets do show without the estimate
    hp = HorizonPredictor(wrong, horizon=50, controller=CTRL, disturbance=("grav_off", "u_off"),
                          disturbance_weight=0.0)
    out = stream(hp, run)
    e = np.array([[o.error_theta, o.error_beta] for o in out[600:]])
    assert np.max(np.abs(e)) < 1e-6 and hp.n_fallbacks == 0
    d = hp.disturbance_estimate
    assert d["grav_off"] == pytest.approx(-OFFSET_BETA, abs=1e-7)
    assert d["u_off"] == pytest.approx(-OFFSET_U, abs=1e-6)


def test_the_prior_holds_the_estimate_and_a_gap_forgets_it(run) -> None:
    wrong = shifted_model()
    n = 900
    part = type(run)(run.name, TS, run.u[:n], run.theta[:n], run.beta[:n], source=run.source,
                     extras={k: v[:n] for k, v in run.extras.items()})
    got = []
    for w in (100.0, 0.3, 0.03):
        hp = HorizonPredictor(wrong, horizon=50, controller=CTRL, disturbance=("u_off",), disturbance_weight=w)
        stream(hp, part)
        got.append(hp.disturbance_estimate["u_off"])
    # the weaker the random-walk prior, the further the estimate moves from 0 in 900 samples
    assert abs(got[0]) < 1e-6 and 5 * abs(got[0]) < abs(got[1]) and 5 * abs(got[1]) < abs(got[2])
    assert got[2] < -0.02  # towards the planted offset (-0.05 V; here it also stands in for the pendulum zero's)
    x = part.extras
    hp.update(n * TS + 1.0, part.u[-1], theta=part.theta[-1], beta=part.beta[-1],
              target_theta=x["target_theta"][-1], feedforward=x["feedforward"][-1])
    assert hp.disturbance_estimate == {"u_off": 0.0}  # the gap re-initialised the estimate with the state


def test_closed_loop_free_run_carries_the_estimate(run) -> None:
    wrong = shifted_model()
    plain = FreeRunPredictor(wrong, controller=CTRL, window=100)
    be0 = np.array([o.beta for o in stream(plain, run)])
    fp = FreeRunPredictor(wrong, controller=CTRL, window=100, disturbance=("grav_off", "u_off"),
                          disturbance_weight=0.0)
    be = np.array([o.beta for o in stream(fp, run)])
    err0 = np.max(np.abs(be0[100:] - run.beta[100:]))
    err = np.max(np.abs(be[100:] - run.beta[100:]))
    assert err0 > math.radians(0.2) and err < 1e-6
    assert fp.disturbance_estimate["grav_off"] == pytest.approx(-OFFSET_BETA, abs=1e-6)


def test_plant_parameter_override_is_the_shifted_models_plant(run) -> None:
    base, wrong = make_plant(physical_model(), controller=CTRL), make_plant(shifted_model(), controller=CTRL)
    h = _History(run.n + 8)
    for k in range(run.n):
        h.append(theta=run.theta[k], beta=run.beta[k], u=run.u[k], tt=run.extras["target_theta"][k],
                 ta=0.0, ff=run.extras["feedforward"][k])
    x0 = np.array([run.theta[300], 0.0, run.beta[300], 0.0])
    p = base.p.copy()
    p[kr.PHYS_NAMES.index("grav_off")] += OFFSET_BETA
    p[kr.PHYS_NAMES.index("u_off")] += OFFSET_U
    th1, be1, ok1 = base.run(h, 300, x0, 200, p=p)
    th2, be2, ok2 = wrong.run(h, 300, x0, 200)
    th0, be0, _ = base.run(h, 300, x0, 200)
    assert ok1 and ok2
    np.testing.assert_array_equal(be1, be2)
    np.testing.assert_array_equal(th1, th2)
    assert np.max(np.abs(be0 - be1)) > 1e-4  # and the override does change the run


def test_bad_disturbances_are_refused() -> None:
    with pytest.raises(InvalidInputError, match="unknown"):
        HorizonPredictor(physical_model(), disturbance=("beta_zero",))
    with pytest.raises(InvalidInputError, match="unknown or repeated"):
        HorizonPredictor(physical_model(), disturbance=("u_off", "u_off"))
    with pytest.raises(InvalidInputError, match=">= 0"):
        HorizonPredictor(physical_model(), disturbance=("u_off",), disturbance_weight=-1.0)
    with pytest.raises(InvalidInputError, match="physical"):
        HorizonPredictor(PAPER_PARAMS, disturbance=("grav_off",))
    with pytest.raises(InvalidInputError, match="physical"):
        make_predictor(IdentifiedModel.paper(PAPER_PARAMS), "open_loop", disturbance=("u_off",))
    assert set(DISTURBANCES) == {"grav_off", "u_off"}


def test_effect_plant_window_run_is_its_simulation_over_the_held_inputs() -> None:
    """EffectPlant.run (the horizon predictor's window): simulate_full over the held inputs of the
    window, the input delay reading the held ones before it (bit for bit the whole run's samples from
    the state the whole run has there is beyond a window's reach, so the check is the input chain: the
    window run equals simulate_full of the window with the delayed, shaped inputs computed from the
    longer history)."""
    from furuta_model import _kernels_ext as kx
    from furuta_model.effects import full_vector, simulate_full
    from furuta_model.plant import EffectPlant

    rng = np.random.default_rng(4)
    h = _History(300)
    for k in range(200):
        h.append(theta=0.0, beta=0.0, u=float(rng.uniform(-1, 1)))
    x0 = np.array([0.1, -0.3, 0.2, 0.5])
    eff = {"input_delay": 0.0051, "input_dead_zone": 0.05, "arm_coulomb_friction": 0.05}
    p = full_vector(PAPER_PARAMS, eff)
    for memory in (50, None):
        plant = make_plant(IdentifiedModel.with_effects(PAPER_PARAMS, eff, memory=memory))
        assert isinstance(plant, EffectPlant) and plant.delay_samples == 4
        for a, steps in ((120, 60), (2, 150), (-5, 30)):
            th, be, ok = plant.run(h, a, x0, steps)
            i0 = a - 4 if a >= 4 else min(a, 0)
            ue = np.empty(a + steps + 1 - i0)
            kx.input_chain(p, np.ascontiguousarray(h.window("u", i0, a + steps + 1)), TS, ue)
            q = p.copy()
            q[[kx.I_DELAY, kx.I_DEAD_ZONE]] = 0.0
            tr = simulate_full(q, ue[a - i0:], ts=TS, memory=memory, x0=tuple(x0))
            assert ok and th.size == steps + 1
            assert np.array_equal(th, tr.theta) and np.array_equal(be, tr.beta)
        # without a delay the window is the plain run of the held inputs
        plain = make_plant(IdentifiedModel.with_effects(PAPER_PARAMS, {"arm_coulomb_friction": 0.05}, memory=memory))
        th, be, ok = plain.run(h, 120, x0, 60)
        tr = simulate_full(full_vector(PAPER_PARAMS, {"arm_coulomb_friction": 0.05}), h.window("u", 120, 181),
                           ts=TS, memory=memory, x0=tuple(x0))
        assert np.array_equal(th, tr.theta) and np.array_equal(be, tr.beta)


def test_effect_model_horizon_is_the_model_started_h_samples_earlier() -> None:
    """Memory 1 and smooth effects that carry no state beyond the four numbers (the arm friction's
    linearisation and the reaction carry the previous sample's; a Coulomb friction's steep smoothed sign
    leaves the two Gauss-Newton steps ~1e-8 short): an exact effect model's
    y(t | t - H) is the measurement; make_predictor routes an effect model's open loop to
    StreamingPredictor."""
    from furuta_model.effects import simulate_with_effects

    eff = {"centrifugal_term": 0.8, "gravity_offset": 0.05, "arm_acceleration_coupling": 0.5}
    model = IdentifiedModel.with_effects(PAPER_PARAMS, eff, memory=1)
    rng = np.random.default_rng(0)
    n, H = 400, 30
    u = 0.3 * np.sin(2 * np.pi * 0.8 * np.arange(n) * TS) + 0.05 * rng.standard_normal(n)
    tr = simulate_with_effects(PAPER_PARAMS, eff, u, memory=1, x0=(0.1, 0.0, 0.2, 0.0))
    hp = make_predictor(model, "horizon", horizon=H, window=20)
    out = [hp.update(k * TS, u[k], theta=tr.theta[k], beta=tr.beta[k]) for k in range(n)]
    np.testing.assert_allclose([o.beta for o in out[60:]], tr.beta[60:], rtol=0, atol=1e-8)
    np.testing.assert_allclose([o.theta for o in out[60:]], tr.theta[60:], rtol=0, atol=1e-8)
    assert hp.n_fallbacks == 0
    assert isinstance(make_predictor(model, "open_loop"), StreamingPredictor)
