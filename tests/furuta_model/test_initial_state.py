"""The initial-state convention: a recording's x0 is its first sample, the model's the state before it."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, Experiment, simulate
from furuta_model.effects import EffectStructure
from furuta_model.generate import generate_paper_experiments
from furuta_model.initial_state import (first_rates, first_sample_omega, needs_estimate, pre_sample_state,
                                        pre_sample_states, starts_at_rest)
from furuta_model.structure import PaperStructure, PreparedData

TS = 0.002


@settings(max_examples=60, deadline=None)
@given(alpha=st.floats(0.7, 1.05), a=st.floats(-60, -0.5), b=st.floats(1, 200),
       w0=st.floats(-20, 20), u0=st.floats(-10, 10))
def test_pre_sample_state_inverts_the_first_step(alpha, a, b, w0, u0) -> None:
    w_first = first_sample_omega(alpha, a, b, w0, u0, TS)
    back = pre_sample_state(alpha, a, b, (0.1, w_first, 0.2, 0.3), u0, TS)
    assert back[1] == pytest.approx(w0, abs=1e-9 * (1 + abs(w0)))
    assert back[0] == 0.1 and back[2] == 0.2 and back[3] == 0.3


def test_first_sample_omega_is_what_simulate_returns() -> None:
    u = np.full(10, 1.7)
    for w0 in (0.0, 2.5):
        tr = simulate(PAPER_PARAMS, u, ts=TS, x0=(0.0, w0, 0.0, 0.0))
        p = PAPER_PARAMS
        assert tr.omega[0] == pytest.approx(first_sample_omega(p.alpha, p.a, p.b, w0, 1.7, TS), rel=1e-12)


def _record(u, x0=(0.3, 0.0, 0.1, 0.0)):
    tr = simulate(PAPER_PARAMS, u, ts=TS, x0=x0)
    e = Experiment("r", TS, u, tr.theta, tr.beta, tr.omega, tr.beta_dot,
                   Experiment.initial_state(tr.theta, tr.beta, TS, tr.omega, tr.beta_dot))
    return e, tr


@pytest.mark.parametrize("structure", [PaperStructure(), EffectStructure([])], ids=["paper", "effects"])
def test_a_record_with_a_voltage_at_k0_is_reproduced_exactly(structure) -> None:
    """u[0] != 0 from rest: the recording's first sample already holds omega[0] != 0."""
    t = np.arange(3000) * TS
    u = 0.8 * np.cos(2 * np.pi * 0.7 * t)  # 0.8 V at sample 0
    e, tr = _record(u)
    assert e.x0[1] == pytest.approx(tr.omega[0]) and e.x0[1] != 0.0
    x = structure.initial_guess(PAPER_PARAMS.to_array()) if isinstance(structure, EffectStructure) else PAPER_PARAMS.to_array()
    pr = structure.predict(x, e)
    np.testing.assert_allclose(pr.theta, tr.theta, atol=1e-11)
    np.testing.assert_allclose(pr.beta, tr.beta, atol=1e-11)
    data = PreparedData.from_experiments([e], transient=0.0)
    assert float(structure.cost(x[None, :], data)[0, 0]) < 1e-16


def test_batched_conversion_matches_the_scalar_one() -> None:
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(0.7, 1.05, 5), rng.uniform(-60, -0.5, 5), rng.uniform(1, 200, 5)])
    X0 = rng.normal(size=(5, 3, 4))
    u0 = rng.normal(size=3)
    Y = pre_sample_states(P, X0, u0, TS)
    for i in range(5):
        for e in range(3):
            assert tuple(Y[i, e]) == pytest.approx(pre_sample_state(*P[i], X0[i, e], u0[e], TS), rel=1e-12)
    assert np.array_equal(Y[:, :, [0, 2, 3]], X0[:, :, [0, 2, 3]])


def test_unphysical_sets_keep_their_state() -> None:
    X0 = np.ones((1, 1, 4))
    assert np.array_equal(pre_sample_states(np.array([[-1.0, -1.0, 1.0]]), X0, [1.0], TS), X0)


def test_first_rates_from_angles_beat_a_one_sample_difference() -> None:
    t = np.arange(20) * TS
    th = 0.5 + 2.0 * t + 3.0 * t ** 2
    q = 2 * np.pi / 2048
    w, bd = first_rates(np.round(th / q) * q, np.zeros(20), TS)
    assert abs(w - 2.0) < 0.3 and bd == 0.0
    assert abs((np.round(th[1] / q) - np.round(th[0] / q)) * q / TS - 2.0) > abs(w - 2.0)


@pytest.mark.parametrize("start,at_rest", [("rest", True), ("input", False), ("moving", False)])
def test_generated_start_conditions(start, at_rest) -> None:
    exps = generate_paper_experiments(duration=3.0, start=start, seed=2)
    for e in exps:
        assert e.source["start"] == start
        assert e.x0 == Experiment.initial_state(e.theta, e.beta, e.ts, e.omega, e.beta_dot)
    assert needs_estimate(exps) is (not at_rest)
    if start == "input":
        # the multisine and PRBS runs are driven at sample 0, and the record is still exactly simulate()'s
        assert any(e.u[0] != 0.0 for e in exps)
        for e in exps:
            tr = simulate(PAPER_PARAMS, e.u, ts=e.ts)
            np.testing.assert_array_equal(e.omega, tr.omega)
    if start == "moving":
        assert all(e.source["pre_roll_s"] >= 0.7 for e in exps)
        assert sum(abs(e.x0[1]) > 1e-3 or abs(e.x0[3]) > 1e-3 for e in exps) >= 6
    if start == "rest":
        assert all(starts_at_rest(e.u, e.theta, e.beta, e.omega, e.beta_dot) for e in exps)


def test_rest_records_are_unchanged_by_the_start_option() -> None:
    a = generate_paper_experiments(duration=2.0, seed=4)
    b = generate_paper_experiments(duration=2.0, seed=4, start="rest")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.u, y.u)
        np.testing.assert_array_equal(x.theta, y.theta)


def test_mixed_and_bad_start() -> None:
    exps = generate_paper_experiments(duration=1.0, start="mixed", seed=1)
    assert [e.source["start"] for e in exps[:3]] == ["rest", "input", "moving"]
    with pytest.raises(Exception, match="start"):
        generate_paper_experiments(duration=1.0, start="sideways")


def test_a_noisy_record_at_rest_takes_the_lead_in_mean() -> None:
    from furuta_model.initial_state import rest_anchored

    exps = generate_paper_experiments(duration=2.0, seed=6, noise_std=0.002, encoder_counts=0)
    clean = generate_paper_experiments(duration=2.0, seed=6)
    moved = 0
    for e, c in zip(exps, clean):
        r = rest_anchored(e)
        assert r.x0[1] == 0.0 and r.x0[3] == 0.0
        # the lead-in mean (50 samples) is about 7x closer to the true rest angle (0) than one sample
        assert abs(r.x0[2]) < 0.0025
        moved += r.x0 != e.x0
        assert rest_anchored(c) is c  # quantised, noise-free: every lead-in sample is equal, nothing changes
    assert moved == len(exps)
    late = generate_paper_experiments(duration=2.0, seed=6, start="moving")
    assert all(rest_anchored(e) is e for e in late)
