"""The noise model of the twin's H-ahead errors (furuta_model.noise_model): the streaming tracker is the
batch arithmetic, it uses nothing after t - H, the fit reaches the innovation's floor of a planted error
process, and in horizon mode a noise model fitted on one run of a planted disturbance shrinks the error of
another run while the plant model's own prediction stays bit for bit."""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from furuta_model import InvalidInputError
from furuta_model.errors import DataError
from furuta_model.io.results import model_from_dict
from furuta_model.noise_model import NoiseModel, corrections, fit_noise_model, horizon_errors
from furuta_model.streaming import HorizonPredictor

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from test_streaming_modes import CTRL, TS, closed_loop_run, physical_model, stream  # noqa: E402


def _model(horizon: int, lags: tuple[int, ...], rng: np.random.Generator, start: int) -> NoiseModel:
    return NoiseModel(horizon, lags, rng.normal(scale=0.3, size=(2, 2 * len(lags))), TS, start=start)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.lists(st.integers(0, 40), min_size=1, max_size=4,
                                                                  unique=True), st.integers(0, 120))
def test_the_tracker_is_the_batch_arithmetic(seed: int, horizon: int, lags: list[int], start: int) -> None:
    rng = np.random.default_rng(seed)
    nm = _model(horizon, tuple(sorted(lags)), rng, start)
    e = rng.normal(scale=1e-3, size=(2, 600)) + 2e-3
    tr = nm.tracker()
    streamed = np.array([tr.update(e[0, k], e[1, k]) for k in range(e.shape[1])]).T
    np.testing.assert_allclose(streamed, corrections(nm, e[0], e[1]), rtol=0, atol=1e-15)
    assert np.all(streamed[:, :start + horizon] == 0.0)  # nothing before the first usable error


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.integers(0, 500))
def test_a_correction_uses_nothing_after_t_minus_h(seed: int, horizon: int, m: int) -> None:
    """Changing the error of sample m changes no correction before m + H: c(t) is still y(t | t - H)."""
    rng = np.random.default_rng(seed)
    nm = _model(horizon, (0, 5, 17), rng, 20)
    e = rng.normal(scale=1e-3, size=(2, 600))
    c0 = corrections(nm, e[0], e[1])
    e[:, m] += 0.5
    c1 = corrections(nm, e[0], e[1])
    np.testing.assert_array_equal(c0[:, :m + horizon], c1[:, :m + horizon])
    if m + horizon < 600 and m >= 20:
        assert np.any(c0[:, m + horizon:] != c1[:, m + horizon:])


def _planted_errors(rng: np.random.Generator, n: int, H: int, a: np.ndarray, offset: float):
    """Errors of a known form: e(t) = offset + a . e(t - H - lags) + white, per angle (theta's lag-0 and
    lag-10 terms drive beta too)."""
    e = np.zeros((2, n))
    w = rng.normal(scale=1e-3, size=(2, n))
    for t in range(n):
        past = [e[:, t - H - L] if t - H - L >= 0 else np.zeros(2) for L in (0, 10)]
        e[0, t] = a[0] * past[0][0] + a[1] * past[1][0] + w[0, t]
        e[1, t] = a[2] * past[0][0] + a[3] * past[1][1] + w[1, t]
    e[1] += offset
    return e, w


def test_the_fit_reaches_the_innovation_floor_of_a_planted_error_process() -> None:
    rng = np.random.default_rng(3)
    H, a = 20, np.array([-0.5, 0.3, 0.8, -0.4])
    # a bias as large as the innovation's spread (the real runs' is smaller): the bias filter settles on it
    # from rest, which with much larger ones would leak into the fitted coefficients (1.3 x the floor at 4x)
    runs = [_planted_errors(rng, 4000, H, a, 0.001) for _ in range(3)]
    nm = fit_noise_model([(e[0], e[1]) for e, _ in runs[:2]], horizon=H, ts=TS, lags=(0.0, 0.5), start=0)
    assert nm.lags == (0, 10) and nm.n_samples == 2 * (4000 - H - 10)
    e, w = runs[2]  # a run the fit did not see
    c = corrections(nm, e[0], e[1])
    k = slice(2500, None)  # once the slow bias filter (0.1 Hz) has settled on the planted offset
    before = np.sqrt(np.mean((e[:, k] - e[:, k].mean(axis=1, keepdims=True)) ** 2, axis=1))
    after = np.sqrt(np.mean((e - c)[:, k] ** 2, axis=1))
    floor = np.sqrt(np.mean(w[:, k] ** 2, axis=1))
    assert np.all(after < 1.05 * floor) and np.all(after < 0.9 * before)
    assert abs(np.mean((e - c)[1, k])) < 1e-4  # the offset (1 mrad) is the bias's


def test_round_trip_and_refusals() -> None:
    rng = np.random.default_rng(0)
    nm = _model(50, (0, 10, 50), rng, 250)
    back = NoiseModel.from_dict(json.loads(json.dumps(nm.to_dict())))
    assert back.lags == nm.lags and back.horizon == 50 and np.array_equal(back.coef, nm.coef)
    with pytest.raises(DataError, match="not a noise model"):
        NoiseModel.from_dict({**nm.to_dict(), "kind": "arx"})
    with pytest.raises(DataError, match="not a noise model"):
        NoiseModel.from_dict({**nm.to_dict(), "coef": {"theta": [0.0], "beta": [0.0]}})
    with pytest.raises(InvalidInputError):
        NoiseModel(0, (0,), np.zeros((2, 2)), TS)
    with pytest.raises(InvalidInputError):
        NoiseModel(5, (0,), np.full((2, 2), np.nan), TS)
    with pytest.raises(InvalidInputError, match="too few"):
        fit_noise_model([(np.zeros(300), np.zeros(300))], horizon=50, ts=TS, start=250)
    with pytest.raises(InvalidInputError, match="finite"):
        fit_noise_model([(np.full(3000, np.nan), np.zeros(3000))], horizon=50, ts=TS)


def _result_dict(model, nm: NoiseModel | None) -> dict:
    """A result.json dict of the physical model with a noise model (``model_to_dict`` writes it)."""
    from furuta_model.io.results import model_to_dict

    return model_to_dict(dataclasses.replace(model, noise_models=() if nm is None else (nm,)))


def _disturbed(seed: int):
    """The model's own closed loop, its measured angles carrying a slow output disturbance (a 0.5 Hz narrow-band
    AR(2) on the arm, half of it and a 3 mrad offset on the pendulum): an error the plant model cannot know."""
    exp = closed_loop_run(n=4000, seed=seed)
    rng = np.random.default_rng(100 + seed)
    r, w0 = 0.998, 2 * math.pi * 0.5 * TS
    d = signal.lfilter([1.0], [1.0, -2 * r * math.cos(w0), r * r], rng.normal(scale=4e-5, size=exp.n))
    return dataclasses.replace(exp, theta=exp.theta + d, beta=exp.beta + 0.5 * d + 0.003)


@pytest.fixture(scope="module")
def fitted():
    model = physical_model()
    train = [_disturbed(1), _disturbed(2)]
    errs = horizon_errors(model, train, [CTRL, CTRL], horizon=50)
    return model, fit_noise_model(errs, horizon=50, ts=TS)


def test_horizon_mode_with_a_noise_model_fitted_on_other_runs(fitted) -> None:
    model, nm = fitted
    exp = _disturbed(3)
    alone = stream(HorizonPredictor(model, horizon=50, controller=CTRL), exp)
    with_nm = stream(HorizonPredictor(model, horizon=50, controller=CTRL, noise_model=nm), exp)
    # the plant model's own prediction is untouched: the correction is added to it, bit for bit
    for p, q in zip(alone, with_nm):
        assert q.theta == p.theta + q.noise_theta and q.beta == p.beta + q.noise_beta
        assert q.omega == p.omega and q.horizon == p.horizon
    e0 = np.array([[p.error_theta, p.error_beta] for p in alone])[1500:]
    e1 = np.array([[p.error_theta, p.error_beta] for p in with_nm])[1500:]
    rms0, rms1 = np.sqrt(np.mean(e0 ** 2, axis=0)), np.sqrt(np.mean(e1 ** 2, axis=0))
    assert np.all(rms1 < 0.6 * rms0), (rms0, rms1)
    assert np.all([p.noise_theta == 0.0 and p.noise_beta == 0.0 for p in with_nm[:nm.start + 50]])


def test_the_result_json_carries_it_to_the_predictor(fitted) -> None:
    model, nm = fitted
    im = model_from_dict(_result_dict(model, nm), "test")
    assert len(im.noise_models) == 1 and im.noise_models[0].lags == nm.lags
    hp = HorizonPredictor(im, horizon=50, controller=CTRL)
    assert hp.noise_model is not None and hp.noise_model_note is None
    other = HorizonPredictor(im, horizon=30, controller=CTRL)  # fitted for H = 50: not used, and said why
    assert other.noise_model is None and "H = 50" in other.noise_model_note
    assert HorizonPredictor(im, horizon=50, controller=CTRL, noise_model=None).noise_model is None
    with pytest.raises(InvalidInputError, match="H = 50"):
        HorizonPredictor(model, horizon=30, controller=CTRL, noise_model=nm)
    with pytest.raises(DataError, match="Ts"):
        model_from_dict({**_result_dict(model, nm), "noise_models": [{**nm.to_dict(), "ts": 0.001}]}, "test")
    with pytest.raises(DataError, match="list of mappings"):
        model_from_dict({**_result_dict(model, nm), "noise_models": nm.to_dict()}, "test")
    assert model_from_dict(_result_dict(model, None), "test").noise_models == ()


def test_a_reset_starts_the_noise_state_afresh(fitted) -> None:
    model, nm = fitted
    exp = _disturbed(3)
    hp = HorizonPredictor(model, horizon=50, controller=CTRL, noise_model=nm)
    first = stream(hp, exp)
    hp.reset()
    again = stream(hp, exp)
    assert [(p.theta, p.beta) for p in again] == [(p.theta, p.beta) for p in first]


def test_a_noise_model_holds_for_the_loop_it_was_fitted_in(fitted) -> None:
    """The errors are a closed loop's: a noise model recorded under one controller is not used under another
    (the carried one is dropped, with the reason; an explicit one is refused)."""
    from furuta_model.controller import PDController
    from furuta_model.noise_model import same_controller

    model, nm = fitted
    keyed = dataclasses.replace(nm, controller=CTRL.as_dict())
    other = PDController(2.0, 1.8, 30.0, 2.5, 50.0)
    assert same_controller(keyed, CTRL) and not same_controller(keyed, other) and not same_controller(keyed, None)
    assert same_controller(nm, other)  # none recorded: any loop
    im = model_from_dict(_result_dict(model, keyed), "test")
    assert im.noise_models[0].controller == CTRL.as_dict()
    assert HorizonPredictor(im, horizon=50, controller=CTRL).noise_model is not None
    hp = HorizonPredictor(im, horizon=50, controller=other)
    assert hp.noise_model is None and "controller" in hp.noise_model_note
    # one result.json, one noise model per controller: each predictor takes its own loop's
    second = dataclasses.replace(nm, coef=-nm.coef, controller=other.as_dict())
    both = model_from_dict({**_result_dict(model, keyed), "noise_models": [keyed.to_dict(), second.to_dict()]}, "t")
    assert HorizonPredictor(both, horizon=50, controller=CTRL).noise_model == both.noise_models[0]
    assert HorizonPredictor(both, horizon=50, controller=other).noise_model == both.noise_models[1]
    with pytest.raises(InvalidInputError, match="controller"):
        HorizonPredictor(model, horizon=50, controller=other, noise_model=keyed)


QUBE = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))
real = pytest.mark.skipif(len(CSVS) < 16, reason=f"real QUBE-Servo 2 data (16 CSVs) not found at {QUBE}")


@real
def test_on_real_runs_a_noise_model_of_two_shrinks_a_third_runs_errors(physical_model) -> None:
    """The real QUBE-Servo 2: fitted on the H-ahead errors of two runs (a model near the identified one), the
    noise model shrinks both angles' errors on a run it did not see."""
    from furuta_model.controller import PDController
    from furuta_model.io.csv_import import controller_of, read_qube_csv

    qube = PDController.from_toml(QUBE / "controller.toml")
    exps = [read_qube_csv(CSVS[i], controller=qube) for i in (0, 3, 9)]
    ctrls = [controller_of(e) for e in exps]
    model = physical_model()
    nm = fit_noise_model(horizon_errors(model, exps[:2], ctrls[:2], horizon=50), horizon=50, ts=model.ts,
                         controller=ctrls[0])
    assert nm.controller == ctrls[2].as_dict()
    (et, eb), = horizon_errors(model, exps[2:], ctrls[2:], horizon=50)
    c = corrections(nm, et, eb)
    k = slice(300, None)
    before = np.sqrt([np.mean(et[k] ** 2), np.mean(eb[k] ** 2)])
    after = np.sqrt([np.mean((et - c[0])[k] ** 2), np.mean((eb - c[1])[k] ** 2)])
    assert after[0] < 0.8 * before[0] and after[1] < 0.92 * before[1]  # measured 0.67 x, 0.87 x
