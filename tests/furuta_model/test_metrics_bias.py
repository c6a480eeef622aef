"""Fit %, RMSE, MAE and the slow-drift bias correction (Eq. 24-25)."""
import numpy as np
import pytest
from scipy import signal

from furuta_model import CausalBiasCorrector, InvalidInputError, correct_offline, fit_percent, mae, rmse, scores
from furuta_model.metrics import transient_samples


def test_fit_definition_and_transient():
    rng = np.random.default_rng(0)
    y = np.sin(np.linspace(0, 20, 2000))
    yh = y + 0.1 * rng.standard_normal(2000)
    k0 = transient_samples(0.002, 0.5)
    assert k0 == 250
    ref = 100 * (1 - np.linalg.norm(y[k0:] - yh[k0:]) / np.linalg.norm(y[k0:] - y[k0:].mean()))
    assert fit_percent(y, yh) == pytest.approx(ref)
    assert rmse(y, yh) == pytest.approx(np.sqrt(np.mean((y[k0:] - yh[k0:]) ** 2)))
    assert mae(y, yh) == pytest.approx(np.mean(np.abs(y[k0:] - yh[k0:])))
    yh2 = yh.copy()
    yh2[:250] = 1e6  # the transient does not count
    assert fit_percent(y, yh2) == pytest.approx(ref)
    assert fit_percent(y, y) == 100.0
    assert scores(y, yh).as_dict()["fit"] == pytest.approx(ref)


def test_fit_of_nonfinite_prediction_is_minus_inf():
    y = np.arange(1000.0)
    assert fit_percent(y, np.full(1000, np.nan)) == float("-inf")


def test_metrics_bad_input():
    with pytest.raises(InvalidInputError):
        fit_percent(np.ones(10), np.ones(9))
    with pytest.raises(InvalidInputError, match="transient"):
        rmse(np.ones(100), np.ones(100))  # 0.5 s leaves nothing of 0.2 s


def test_offline_correction_removes_slow_drift():
    ts = 0.002
    t = np.arange(15000) * ts
    truth = 0.3 * np.sin(2 * np.pi * 0.8 * t)
    drift = 0.05 * np.sin(2 * np.pi * 0.02 * t) + 0.02
    measured = truth + drift
    zp = correct_offline(measured, truth, ts=ts, mode="zero-phase")
    ca = correct_offline(measured, truth, ts=ts, mode="causal")
    base = fit_percent(measured, truth)
    assert fit_percent(measured, zp) > base + 5
    assert fit_percent(measured, ca) > base + 3
    with pytest.raises(InvalidInputError, match="mode"):
        correct_offline(measured, truth, mode="wrong")


def test_streaming_equals_causal_offline():
    rng = np.random.default_rng(1)
    ref = rng.standard_normal(3000).cumsum() * 1e-3
    hat = np.zeros(3000)
    c = CausalBiasCorrector(ts=0.002)
    online = np.array([c.update(r, h) for r, h in zip(ref, hat)])
    np.testing.assert_allclose(online, correct_offline(ref, hat, ts=0.002, mode="causal"), atol=1e-12)


def test_filter_is_second_order_butterworth_at_cutoff():
    c = CausalBiasCorrector(ts=0.002)
    w, h = signal.sosfreqz(c.sos, worN=[0.1], fs=500.0)
    assert abs(h[0]) == pytest.approx(1 / np.sqrt(2), rel=1e-3)
    assert c.sos.shape == (1, 6)
