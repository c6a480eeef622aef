"""The re-anchor guard of the horizon predictor (issue 13): a window whose warm-started state fit misses
the measured angles by more than ``reanchor_tol`` encoder counts RMS is estimated afresh from the cold
start, and the better fit is kept (counted in ``n_reanchors``). On the model's own (quantised) data the
guard never fires and the predictions are those of the unguarded predictor bit for bit; a warm start
planted in the wrong basin is caught at the very sample it enters, where the unguarded predictor is
degrees off for tens of samples."""
from __future__ import annotations

import dataclasses
import math
import pathlib
import sys

import numpy as np
import pytest

from furuta_model import InvalidInputError
from furuta_model.streaming import DEFAULT_REANCHOR_TOL, ENCODER_QUANTIZATION, HorizonPredictor

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from test_streaming_modes import CTRL, TS, closed_loop_run, physical_model  # noqa: E402

K_BAD = 1500  # the sample whose window starts from the planted warm start


@pytest.fixture(scope="module")
def quantised():
    """The model's own closed loop, its angles quantised as the QUBE's encoders quantise them."""
    exp = closed_loop_run()
    q = ENCODER_QUANTIZATION
    return dataclasses.replace(exp, theta=np.round(exp.theta / q) * q,
                               beta=math.pi + np.round((exp.beta - math.pi) / q) * q)


def _stream(hp, exp, bad=None):
    x, out = exp.extras, []
    for k in range(exp.n):
        if k == K_BAD and bad is not None:  # the warm start the next window is fitted from, moved
            hp._guess = hp._guess + np.asarray(bad, dtype=float)
        out.append(hp.update(k * TS, exp.u[k], theta=exp.theta[k], beta=exp.beta[k],
                             target_theta=x["target_theta"][k], target_alpha=x["target_alpha"][k],
                             feedforward=x["feedforward"][k]))
    return out, np.array([[o.error_theta, o.error_beta] for o in out])


def test_clean_data_never_fires_and_is_bit_for_bit(quantised) -> None:
    guarded = HorizonPredictor(physical_model(), horizon=50, controller=CTRL)
    off = HorizonPredictor(physical_model(), horizon=50, controller=CTRL, reanchor_tol=None)
    out_g, _ = _stream(guarded, quantised)
    out_o, _ = _stream(off, quantised)
    assert guarded.reanchor_tol == DEFAULT_REANCHOR_TOL
    assert guarded.n_reanchor_checks == 0 and guarded.n_reanchors == 0
    assert [(o.theta, o.beta, o.omega, o.beta_dot) for o in out_g] == [(o.theta, o.beta, o.omega, o.beta_dot)
                                                                         for o in out_o]
    assert len(out_g) == quantised.n
    # the fits of the model's own data: within the quantisation (1/sqrt(12) count RMS and the model's spread)
    assert 0.0 < guarded.window_rms_counts < 1.0


@pytest.mark.parametrize("bad", [(0.0, 0.0, math.pi, 30.0), (0.0, 0.0, 2 * math.pi, 0.0), (3.0, 0.0, 0.0, 0.0)],
                         ids=["pendulum-down-spinning", "pendulum-a-turn-off", "arm-3-rad-off"])
def test_a_warm_start_in_the_wrong_basin_is_re_anchored_at_once(quantised, bad) -> None:
    _, e_clean = _stream(HorizonPredictor(physical_model(), horizon=50, controller=CTRL), quantised)
    off = HorizonPredictor(physical_model(), horizon=50, controller=CTRL, reanchor_tol=None)
    _, e_off = _stream(off, quantised, bad)
    guarded = HorizonPredictor(physical_model(), horizon=50, controller=CTRL)
    out, e = _stream(guarded, quantised, bad)
    clean = np.abs(e_clean[200:]).max()  # the quantisation's share, 1.9 mrad
    assert clean < 3 * ENCODER_QUANTIZATION
    # without the guard the planted start is followed: the predictions are far off for several samples
    assert np.abs(e_off[K_BAD]).max() > 100 * clean and off.n_reanchors == 0
    assert np.sum(np.abs(e_off[K_BAD:]).max(axis=1) > 10 * clean) >= 5
    # with it, the window's fit is seen to be poor and the cold start's kept, at that very sample
    assert guarded.n_reanchors == 1 and guarded.n_reanchor_checks == 1
    assert np.abs(e[K_BAD:]).max() < 1.5 * clean and np.abs(e).max() == pytest.approx(np.abs(e_clean).max(), rel=0.5)
    assert len(out) == quantised.n and guarded.n_fallbacks == 0


def test_a_poor_fit_the_cold_start_does_not_beat_keeps_the_warm_one(quantised) -> None:
    """tol 0 checks every window; on the model's own data the cold start never fits better by more than
    the quantisation noise, so every check keeps the warm start: the predictions stay bit for bit."""
    every = HorizonPredictor(physical_model(), horizon=50, controller=CTRL, reanchor_tol=0.0)
    off = HorizonPredictor(physical_model(), horizon=50, controller=CTRL, reanchor_tol=None)
    n = 800
    short = dataclasses.replace(quantised, u=quantised.u[:n], theta=quantised.theta[:n], beta=quantised.beta[:n],
                                extras={k: v[:n] for k, v in quantised.extras.items()})
    out_e, _ = _stream(every, short)
    out_o, _ = _stream(off, short)
    assert every.n_reanchor_checks > 700 and every.n_reanchors == 0
    assert [(o.theta, o.beta) for o in out_e] == [(o.theta, o.beta) for o in out_o]


def test_bad_guard_settings_are_refused() -> None:
    for kw in ({"reanchor_tol": -1.0}, {"quantization": 0.0}, {"reanchor_tol": math.nan}):
        with pytest.raises(InvalidInputError):
            HorizonPredictor(physical_model(), horizon=50, **kw)


def test_the_guard_with_a_disturbance_estimate_keeps_it(quantised) -> None:
    """With a disturbance estimated beside the state the cold fit starts the disturbance from the estimate
    before the window (the warm fit's own is restored if the warm start is kept)."""
    kw = dict(horizon=50, controller=CTRL, disturbance=("grav_off", "u_off"))
    _, e_clean = _stream(HorizonPredictor(physical_model(), **kw), quantised)
    guarded = HorizonPredictor(physical_model(), **kw)
    _, e = _stream(guarded, quantised, (0.0, 0.0, 2 * math.pi, 0.0))
    assert guarded.n_reanchors == 1
    assert np.abs(e[K_BAD:]).max() < 1.5 * np.abs(e_clean[200:]).max()
    assert all(abs(v) < 1e-3 for v in guarded.disturbance_estimate.values())  # the data have none
