"""The streaming predictors' own lead-in (furuta_model.streaming): a physical model identified with a
lead-in rule takes each run's pendulum zero from the run's own lead-in, as the identification does."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.experiment import Experiment
from furuta_model.io.results import IdentifiedModel, model_from_dict, model_to_dict
from furuta_model.streaming import FreeRunPredictor, HorizonPredictor, make_predictor

TS = 0.002
CTRL = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
#: the physical structure as fitted (grav_off: the shared correction, here 0), base tilt and arm spring on
FIT = {"a": -3.0, "b": 24.0, "c_arm": 0.035, "r_react": 0.24, "u_off": -0.03, "delay": 0.003, "gl": 128.0,
       "d": 0.27, "c_pend": 0.13, "k_acc": 1.02, "k_cf": 1.26, "grav_off": 0.0, "k_th": 0.3, "g_th": 0.02}
ZERO = 0.006  # rad: the planted run's own pendulum zero (about 4 encoder counts of the QUBE)
RULE = (1.0, 4.0)
T_B = int(round(RULE[1] / TS))


def _vector(values: dict) -> dict:
    s = P.ClosedLoop(start_time=0.0)
    return dict(zip(P.PHYS_NAMES, map(float, s.full_vector(s.x_init(values)))))


def model(rule: tuple[float, float] | None = RULE) -> IdentifiedModel:
    return IdentifiedModel("physical", _vector(FIT), tuple(P.ALL_EFFECTS), TS, None,
                           lead_in=rule, lead_in_estimate=("grav_off",) if rule else ())


def lead_in_run(n: int = 3500, seed: int = 5, zero: float = ZERO, quiet: bool = True) -> Experiment:
    """A noise-free closed-loop run of the physical model whose pendulum zero is ``zero``: it only balances
    until 4 s (references at rest: the lead-in), then follows arm ramps and a feed-forward."""
    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.25], n // 400 + 1), 400)[:n]
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])
    if quiet:
        slopes[:T_B] = 0.0
        ff[:T_B] = 0.0
    tt = np.cumsum(slopes) * TS
    extras = {"target_theta": tt, "target_alpha": np.zeros(n), "feedforward": ff}
    src = {"controller": CTRL.as_dict()}
    dummy = Experiment("dummy", TS, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0)
    th, be, ub, ok = sim.simulate(sim.x_init({**FIT, "grav_off": zero}), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment("planted zero", TS, ub, th, be, source=src, extras=extras)


def stream(pred, exp: Experiment, k0: int = 0, t0: float = 0.0) -> list:
    x = exp.extras
    return [pred.update(t0 + k * TS, exp.u[k], theta=exp.theta[k], beta=exp.beta[k],
                        target_theta=x["target_theta"][k], target_alpha=x["target_alpha"][k],
                        feedforward=x["feedforward"][k]) for k in range(k0, exp.n)]


@pytest.fixture(scope="module")
def run() -> Experiment:
    return lead_in_run()


def _identification_zero(exp: Experiment) -> float:
    """The run's zero as the identification computes it (ClosedLoop.run_params with the same rule)."""
    cl = P.ClosedLoop(start_time=RULE[1], lead_in=RULE, lead_in_estimate=("grav_off",))
    v = np.array([[model().params[n] for n in P.PHYS_NAMES]])
    return float(cl.run_params(v, exp)[0, P.PHYS_NAMES.index("grav_off")])


def test_the_rule_round_trips_through_result_json() -> None:
    m = model()
    back = model_from_dict(model_to_dict(m))
    assert back.lead_in == RULE and back.lead_in_estimate == ("grav_off",)
    assert model_from_dict(model_to_dict(model(None))).lead_in is None
    assert "lead-in 1-4 s" in m.describe()


def test_horizon_recovers_the_planted_zero_and_matches_the_offline_run(run) -> None:
    hp = HorizonPredictor(model(), horizon=50, controller=CTRL)
    out = stream(hp, run)
    assert hp.n_lead_in_swaps == 1
    z = hp.lead_in_values["grav_off"]
    # the same number the identification takes for this run (bit for bit), and the planted zero to the
    # precision of a lead-in mean (the loop still settles from its start: 0.19 mrad off here, the bias the
    # fitted grav_off corrects on real data)
    assert z == _identification_zero(run)
    assert z == pytest.approx(ZERO, abs=3e-4) and abs(z - ZERO) < 0.1 * ZERO
    notes = hp.pop_notes()
    assert len(notes) == 1 and notes[0][0] == "info" and f"grav_off {z:+.6f} rad" in notes[0][1] and hp.pop_notes() == []
    # before t_b: the fitted zero, bit for bit
    fitted = stream(HorizonPredictor(model(), horizon=50, controller=CTRL, lead_in_zero=False), run)
    assert [o.beta for o in out[:T_B]] == [o.beta for o in fitted[:T_B]]
    # from t_b on: the offline run with the run's zero from the start (warm starts converge within a window)
    v = dict(model(None).params)
    v["grav_off"] = z
    off = stream(HorizonPredictor(dataclasses.replace(model(None), params=v), horizon=50, controller=CTRL), run)
    k = T_B + 150
    np.testing.assert_allclose([o.beta for o in out[k:]], [o.beta for o in off[k:]], rtol=0, atol=1e-9)
    np.testing.assert_allclose([o.theta for o in out[k:]], [o.theta for o in off[k:]], rtol=0, atol=1e-9)
    # and it helps: the fitted zero's residual after t_b is larger than the run's zero's
    e_fit = np.sqrt(np.mean([o.error_beta ** 2 for o in fitted[k:]]))
    e_run = np.sqrt(np.mean([o.error_beta ** 2 for o in out[k:]]))
    assert e_run < 0.2 * e_fit


def test_closed_loop_re_anchors_with_the_run_zero(run) -> None:
    fp = FreeRunPredictor(model(), controller=CTRL)
    out = stream(fp, run)
    assert fp.n_lead_in_swaps == 1 and fp.n_resets == 0
    assert fp.lead_in_values["grav_off"] == _identification_zero(run)
    fitted = FreeRunPredictor(model(), controller=CTRL, lead_in_zero=False)
    ref = stream(fitted, run)
    k = T_B + fp.window + 50
    e_run = np.max(np.abs([o.error_beta for o in out[k:]]))
    e_fit = np.max(np.abs([o.error_beta for o in ref[k:]]))
    assert e_run < 0.5 * e_fit and e_run < math.radians(0.05)
    # the offline run anchored at t_b with the run's zero (fed from t_b on): the same free run, up to what
    # the offline one lacks at its start (the inputs before t_b in the delay line, the controller's filter
    # states), which the loop forgets
    v = dict(model(None).params)
    v["grav_off"] = fp.lead_in_values["grav_off"]
    off = stream(FreeRunPredictor(dataclasses.replace(model(None), params=v), controller=CTRL), run, k0=T_B)
    d = np.abs(np.array([o.beta for o in out[T_B:]]) - [o.beta for o in off])
    assert d[k - T_B:].max() < math.radians(0.05) and d[1000:].max() < 1e-5


def test_a_model_without_a_rule_is_unchanged(run) -> None:
    for mode in ("horizon", "closed_loop"):
        plain = make_predictor(model(None), mode, controller=CTRL)
        off = make_predictor(model(), mode, controller=CTRL, lead_in_zero=False)
        a, b = stream(plain, run), stream(off, run)
        assert plain.lead_in is None and off.lead_in is None and plain.n_lead_in_swaps == off.n_lead_in_swaps == 0
        assert [(o.theta, o.beta) for o in a] == [(o.theta, o.beta) for o in b]  # bit for bit
        assert plain.pop_notes() == []


def test_reset_restarts_the_lead_in_and_catching_up_keeps_it(run) -> None:
    hp = HorizonPredictor(model(), horizon=20, window=20, controller=CTRL)
    stream(hp, run)
    z = hp.lead_in_values["grav_off"]
    hp.reset("reset requested", new_run=False)  # a node catching up: same run, same zero
    hp.update(run.n * TS + 0.01, 0.0, theta=0.0, beta=math.pi)
    assert hp.lead_in_values["grav_off"] == z and hp.n_lead_in_swaps == 1
    other = lead_in_run(zero=-0.004, seed=6)
    hp.reset()  # a new run: the fitted zero until its own lead-in ends
    part = stream(hp, other, t0=100.0)
    assert hp.n_lead_in_swaps == 2 and hp.lead_in_values["grav_off"] == pytest.approx(-0.004, abs=3e-4)
    fresh = stream(HorizonPredictor(model(), horizon=20, window=20, controller=CTRL), other)
    assert [o.beta for o in part] == [o.beta for o in fresh]  # as a predictor started on that run
    # a stamp going back is a new run too (a bag played again)
    stream(hp, other)
    assert hp.n_lead_in_swaps == 3


def test_references_moving_in_the_lead_in_keep_the_fitted_zero() -> None:
    busy = lead_in_run(quiet=False, n=2200)
    hp = HorizonPredictor(model(), horizon=20, window=20, controller=CTRL)
    out = stream(hp, busy)
    assert hp.n_lead_in_swaps == 0 and hp.lead_in_values == {}
    (level, text), = hp.pop_notes()
    assert level == "warning" and "varies within the lead-in" in text and "fitted" in text
    ref = stream(HorizonPredictor(model(), horizon=20, window=20, controller=CTRL, lead_in_zero=False), busy)
    assert [o.beta for o in out] == [o.beta for o in ref]
