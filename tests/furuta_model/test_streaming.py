"""The streaming predictor equals the offline prediction sample for sample; gaps and resets re-initialise."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, FurutaParams, InvalidInputError, correct_offline, simulate
from furuta_model.initial_state import pre_sample_state
from furuta_model.streaming import StreamingPredictor

TS = 0.002


def _params(rng: np.random.Generator) -> FurutaParams:
    return FurutaParams(alpha=rng.uniform(0.75, 1.0), a=rng.uniform(-40, -5), b=rng.uniform(10, 80),
                        gl=rng.uniform(10, 60), d=rng.uniform(0.1, 2), k=rng.uniform(1, 10))


def _measured(p, n, rng, x0=(0.0, 0.0, 0.0, 0.0)):
    u = 0.3 * np.sin(2 * np.pi * rng.uniform(0.3, 2.0) * np.arange(n) * TS) + 0.05 * rng.standard_normal(n)
    tr = simulate(p, u, ts=TS, memory=50, x0=x0)
    drift = 0.01 * np.arange(n) * TS
    return u, tr.theta, tr.beta + drift, tr.omega, tr.beta_dot


def _stream(sp, stamps, u, th, be, w=None, bd=None):
    out = []
    for i in range(len(u)):
        out.append(sp.update(stamps[i], u[i], theta=th[i], beta=be[i],
                             omega=None if w is None else w[i], beta_dot=None if bd is None else bd[i]))
    return out


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), memory=st.sampled_from([1, 10, 50]))
def test_matches_offline_prediction_exactly(seed: int, memory: int) -> None:
    rng = np.random.default_rng(seed)
    truth, model = _params(rng), _params(rng)
    n = 400
    x0 = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-1, 1))
    u, th, be, w, bd = _measured(truth, n, rng, x0)
    sp = StreamingPredictor(model, ts=TS, memory=memory)
    out = _stream(sp, np.arange(n) * TS, u, th, be, w, bd)
    # the predictor starts from the measured first sample, i.e. the model's pre-sample state that gives it
    x0m = pre_sample_state(model.alpha, model.a, model.b, (th[0], w[0], be[0], bd[0]), u[0], TS)
    ref = simulate(model, u, ts=TS, memory=memory, x0=x0m)
    assert ref.omega[0] == pytest.approx(w[0], abs=1e-12)
    corr = correct_offline(be, ref.beta, ts=TS, mode="causal")
    np.testing.assert_allclose([o.theta for o in out], ref.theta, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose([o.beta for o in out], ref.beta, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose([o.beta_corrected for o in out], corr, rtol=1e-10, atol=1e-10)
    assert out[0].reset_reason == "start"
    assert all(o.reset_reason is None for o in out[1:])
    assert sp.n_resets == 0


@pytest.mark.parametrize("kind", ["gap", "jump_back"])
def test_gap_or_reset_reinitialises_from_measured_state(kind: str) -> None:
    rng = np.random.default_rng(3)
    n = 600
    u, th, be, w, bd = _measured(PAPER_PARAMS, n, rng)
    stamps = np.arange(n) * TS
    cut = 300
    if kind == "gap":
        stamps[cut:] += 20 * TS  # 20 lost periods
    else:
        stamps[cut:] -= stamps[cut]  # the source restarted its clock
    sp = StreamingPredictor(PAPER_PARAMS, ts=TS, gap_periods=5)
    out = _stream(sp, stamps, u, th, be, w, bd)
    reasons = [(i, o.reset_reason) for i, o in enumerate(out) if o.reset_reason]
    assert [i for i, _ in reasons] == [0, cut]
    assert ("gap" in reasons[1][1]) if kind == "gap" else ("back" in reasons[1][1])
    assert sp.n_resets == 1
    p = PAPER_PARAMS
    ref = simulate(p, u[cut:], ts=TS, x0=pre_sample_state(p.alpha, p.a, p.b, (th[cut], w[cut], be[cut], bd[cut]),
                                                         u[cut], TS))
    np.testing.assert_allclose([o.beta for o in out[cut:]], ref.beta, rtol=1e-12, atol=1e-12)
    assert out[cut].k == 0 and out[-1].k == n - cut - 1


def test_small_jitter_is_not_a_gap() -> None:
    rng = np.random.default_rng(5)
    n = 200
    u, th, be, w, bd = _measured(PAPER_PARAMS, n, rng)
    stamps = np.arange(n) * TS + rng.uniform(-0.3, 0.3, n) * TS
    out = _stream(StreamingPredictor(PAPER_PARAMS, ts=TS), np.sort(stamps), u, th, be, w, bd)
    assert sum(o.reset_reason is not None for o in out) == 1


def test_missing_rates_start_at_zero_and_explicit_reset() -> None:
    sp = StreamingPredictor(PAPER_PARAMS, ts=TS)
    p0 = sp.update(0.0, 0.0, theta=0.2, beta=0.1)
    assert p0.theta == pytest.approx(0.2) and p0.beta == pytest.approx(0.1) and p0.beta_dot == 0.0
    sp.update(TS, 0.0, theta=0.2, beta=0.1)
    sp.reset("operator")
    assert sp.update(2 * TS, 0.0, theta=0.0, beta=0.0).reset_reason == "operator"


def test_bad_samples_raise_and_leave_state_untouched() -> None:
    sp = StreamingPredictor(PAPER_PARAMS, ts=TS)
    sp.update(0.0, 0.1, theta=0.0, beta=0.0)
    for bad in ({"u": float("nan")}, {"theta": float("inf")}, {"beta": "x"}):
        kw = {"u": 0.1, "theta": 0.0, "beta": 0.0} | bad
        with pytest.raises(InvalidInputError, match=next(iter(bad))):
            sp.update(TS, kw.pop("u"), **kw)
    assert sp.update(TS, 0.1, theta=0.0, beta=0.0).reset_reason is None


@pytest.mark.parametrize("kw, match", [({"ts": 0.0}, "ts"), ({"gap_periods": 1.0}, "gap_periods"),
                                       ({"params": {"alpha": 0.9}}, "lacks")])
def test_bad_construction(kw, match) -> None:
    args = {"params": PAPER_PARAMS} | kw
    with pytest.raises(InvalidInputError, match=match):
        StreamingPredictor(**args)


def test_streaming_never_imports_rclpy() -> None:
    import subprocess
    import sys

    code = "import sys, furuta_model.streaming; assert 'rclpy' not in sys.modules, 'rclpy imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.parametrize("memory", [10, None])
def test_effect_model_streams_as_its_offline_simulation(tmp_path, memory: int | None) -> None:
    """An identified free-run model with effects (a result.json of identify over an EffectStructure):
    the predictor runs its effects, M and Ts, sample for sample the offline simulate_with_effects from
    the measured first sample's pre-sample state; a gap re-initialises from the measurement."""
    from furuta_model.effects import simulate_with_effects
    from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result

    eff = {"arm_coulomb_friction": 0.06, "input_delay": 0.004, "pendulum_coulomb_friction": 0.3}
    model = load_model(write_result(model_to_dict(IdentifiedModel.with_effects(PAPER_PARAMS, eff, memory=memory)),
                                    tmp_path))
    rng = np.random.default_rng(5)
    n = 600
    u, th, be, w, bd = _measured(FurutaParams(0.9, -12.0, 30.0, 30.0, 0.5, 4.0), n, rng, (0.1, 0.0, 0.3, 0.0))
    sp = StreamingPredictor(model, ts=TS)
    assert sp.memory == memory
    out = _stream(sp, np.arange(n) * TS, u, th, be, w, bd)
    p = PAPER_PARAMS
    x0m = pre_sample_state(p.alpha, p.a, p.b, (th[0], w[0], be[0], bd[0]), u[0], TS)
    ref = simulate_with_effects(p, eff, u, ts=TS, memory=memory, x0=x0m)
    np.testing.assert_allclose([o.theta for o in out], ref.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose([o.beta for o in out], ref.beta, rtol=0, atol=1e-12)
    assert np.max(np.abs(ref.beta - simulate(p, u, ts=TS, memory=memory, x0=x0m).beta)) > 1e-3  # effects act
    assert all(o.reset_reason is None for o in out[1:]) and sp.n_resets == 0
    with pytest.raises(InvalidInputError, match="Ts"):
        StreamingPredictor(model, ts=0.001)
