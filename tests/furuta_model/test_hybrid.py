"""The reference discretisation and its compiled fast paths (hybrid.py, _kernels.py)."""
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import (BOUNDS, PAPER_PARAMS, PARAM_NAMES, FurutaParams, InvalidInputError, Stepper,
                          batch_cost, simulate, simulate_batch, simulate_reference)
from furuta_model.fractional import gl_weights

TS = 0.002


def gentle_input(n, seed=0, amp=0.3):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    f = rng.uniform(0.2, 3.0, 4)
    ph = rng.uniform(0, 2 * np.pi, 4)
    return amp * np.sum(np.sin(2 * np.pi * f[:, None] * t + ph[:, None]), axis=0) / 2


def mittag_leffler(z, a, b, terms=400):
    """E_{a,b}(z) by its power series (fine for |z| <= ~6)."""
    s = 0.0
    for k in range(terms):
        s += math.exp(k * math.log(abs(z)) - math.lgamma(a * k + b)) * (1 if z >= 0 or k % 2 == 0 else -1) if z != 0 else (1 / math.gamma(b) if k == 0 else 0)
    return s


# --- exact definitions -------------------------------------------------------------------------

def test_alpha_one_memory_two_is_backward_euler():
    p = FurutaParams(1.0, -8.0, 20.0, 20.0, 0.5, 3.0)
    u = gentle_input(400)
    tr = simulate(p, u, memory=2)
    w = np.zeros(400)
    prev = 0.0
    for k in range(400):  # (w[k] - w[k-1]) / Ts = a w[k] + b u[k]
        w[k] = (prev / TS + p.b * u[k]) / (1 / TS - p.a)
        prev = w[k]
    np.testing.assert_allclose(tr.omega, w, rtol=1e-12, atol=1e-13)


def test_step_response_converges_to_mittag_leffler():
    """GL servo step response -> b t^alpha E_{alpha,alpha+1}(a t^alpha) as Ts -> 0 (full memory)."""
    alpha, a, b, T = 0.8, -5.0, 5.0, 0.5
    exact = b * T ** alpha * mittag_leffler(a * T ** alpha, alpha, alpha + 1)
    errs = []
    hs = [2e-3, 1e-3, 5e-4, 2.5e-4]
    for h in hs:
        n = int(round(T / h)) + 1
        tr = simulate(FurutaParams(alpha, a, b, 10.0, 0.1, 1.0), np.ones(n), ts=h, memory=None)
        errs.append(abs(tr.omega[-1] - exact))
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert errs[-1] < errs[0] / 6
    assert 0.8 < order < 1.3, f"observed order {order:.2f}, errors {errs}"
    assert errs[-1] / abs(exact) < 2e-3


def test_frictionless_pendulum_energy_bounded():
    p = FurutaParams(0.9, -15.0, 37.0, 24.83, 0.0, 0.0)
    n = 100_000
    tr = simulate(p, np.zeros(n), x0=(0.0, 0.0, 2.5, 0.0))
    e = 0.5 * tr.beta_dot ** 2 + p.gl * (1 - np.cos(tr.beta))
    e0 = e[0]
    assert np.all(np.isfinite(e))
    assert np.max(np.abs(e - e0)) / e0 < 0.02
    # no secular drift: the last tenth oscillates around the same level as the first tenth
    assert abs(e[-n // 10:].mean() - e[: n // 10].mean()) / e0 < 2e-3


def test_caputo_initial_velocity_is_steady_state():
    """With u at its steady state for omega0 the Caputo form stays put (RL form would not)."""
    p = PAPER_PARAMS
    w0 = 2.0
    u_ss = -p.a * w0 / p.b
    tr = simulate(p, np.full(300, u_ss), x0=(0.0, w0, 0.0, 0.0), memory=None)
    np.testing.assert_allclose(tr.omega, w0, rtol=1e-12)


# --- fast paths equal the reference --------------------------------------------------------------

param_strategy = st.tuples(*[st.floats(*BOUNDS[n]) for n in PARAM_NAMES])


@given(x=param_strategy, seed=st.integers(0, 10_000), memory=st.sampled_from([1, 2, 7, 50, None]),
       x0=st.tuples(st.floats(-1, 1), st.floats(-2, 2), st.floats(-0.4, 0.4), st.floats(-1, 1)))
@settings(max_examples=25, deadline=None)
def test_fast_paths_equal_reference(x, seed, memory, x0):
    p = FurutaParams(*x)
    u = gentle_input(1200, seed, amp=0.05)
    ref = simulate_reference(p, u, memory=memory, x0=x0)
    if np.max(np.abs(ref.beta)) > 1.5:  # keep to non-chaotic trajectories
        return
    fast = simulate(p, u, memory=memory, x0=x0)
    bt = simulate_batch([p], [u], memory=memory, x0=x0)
    stp = Stepper(p, memory=memory, x0=x0)
    st_states = np.array([stp.step(v) for v in u])
    for name in ("theta", "omega", "beta", "beta_dot"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-10)
        np.testing.assert_allclose(getattr(bt, name)[0, 0], getattr(ref, name), rtol=0, atol=1e-10)
    np.testing.assert_allclose(st_states, ref.state(), rtol=0, atol=1e-10)


@pytest.mark.parametrize("memory", [50, 3, None])
def test_stepper_is_simulate_to_rounding_across_resets_and_growing_memory(memory):
    """The Stepper steps simulate's compiled step: the same states to rounding (the direct GL sum it
    replaced was 2e-14 off at M = 50), also after a reset to a moving state and, with full memory,
    across the doublings of its taps (1024 -> 2048 -> 4096 samples)."""
    u = gentle_input(4500, 11, amp=0.4)
    x0 = (0.2, 0.5, 0.3, -0.4)
    stp = Stepper(PAPER_PARAMS, memory=memory)
    stp.step(1.0)
    stp.reset(x0)
    got = np.array([stp.step(v) for v in u])
    ref = simulate(PAPER_PARAMS, u, memory=memory, x0=x0)
    assert stp.k == u.size and np.max(np.abs(ref.beta)) > 0.2
    np.testing.assert_allclose(got, ref.state(), rtol=0, atol=2e-14)
    assert got[0, 3] == x0[3]  # beta_dot[0] is the initial rate itself, as simulate returns it


def test_stepper_sample_index_set_from_outside_integrates_theta():
    # the simulator node restarts a Stepper mid-run with new parameters and sets k: theta integrates
    stp = Stepper(PAPER_PARAMS, x0=(1.0, 0.0, 0.0, 0.25))
    stp.k = 7
    th, w, _, bd = stp.step(0.5)
    assert th == pytest.approx(1.0 + 0.002 * w, abs=1e-15) and w > 0 and bd == 0.25 and stp.k == 8


def test_batch_cost_matches_trajectories_and_lengths_differ():
    rng = np.random.default_rng(3)
    us = [gentle_input(n, s) for n, s in ((900, 1), (1300, 2), (700, 3))]
    truth = [simulate(PAPER_PARAMS, u, x0=(0, 0, 0.1, 0)) for u in us]
    P = PAPER_PARAMS.to_array() * (1 + 0.03 * rng.standard_normal((9, 6)))
    P[0] = PAPER_PARAMS.to_array()
    J = batch_cost(P, us, [t.theta for t in truth], [t.beta for t in truth], x0=(0, 0, 0.1, 0), start=250)
    assert J.shape == (9, 3)
    assert np.all(J[0] == 0)
    for i in range(1, 9):
        for e, u in enumerate(us):
            s = simulate(FurutaParams.from_array(P[i]), u, x0=(0, 0, 0.1, 0))
            ref = np.sum((truth[e].theta[250:] - s.theta[250:]) ** 2) + 3 * np.sum((truth[e].beta[250:] - s.beta[250:]) ** 2)
            assert J[i, e] == pytest.approx(ref, rel=1e-9, abs=1e-14)


def test_over_the_top_runs_stay_bounded():
    rng = np.random.default_rng(7)
    u = np.repeat(rng.choice([-3.0, 3.0], 300), 50)  # hard PRBS: chaotic swings over the top
    for _ in range(5):
        p = FurutaParams(*[rng.uniform(*BOUNDS[n]) for n in PARAM_NAMES])
        tr = simulate(p, u)
        assert not tr.diverged
        assert np.all(np.isfinite(tr.beta)) and np.max(np.abs(tr.beta_dot)) < 1e4


# --- bad input -----------------------------------------------------------------------------------

@pytest.mark.parametrize("u, match", [([1.0, np.nan], "u"), ([1.0, np.inf], "u"), (np.ones((3, 2)), "u"), ([], "u")])
def test_bad_u(u, match):
    with pytest.raises(InvalidInputError, match=match):
        simulate(PAPER_PARAMS, u)


@pytest.mark.parametrize("kw, match", [({"ts": 0.0}, "ts"), ({"ts": -1e-3}, "ts"), ({"ts": float("nan")}, "ts"),
                                       ({"memory": 0}, "memory"), ({"memory": -3}, "memory"),
                                       ({"x0": (0, 0, 0)}, "x0"), ({"x0": (0, 0, np.nan, 0)}, "x0")])
def test_bad_options(kw, match):
    with pytest.raises(InvalidInputError, match=match):
        simulate(PAPER_PARAMS, np.ones(10), **kw)


@pytest.mark.parametrize("field, value", [("a", 0.0), ("a", 3.0), ("alpha", 0.0), ("b", -1.0), ("gl", 0.0), ("d", -0.1)])
def test_unphysical_params_named(field, value):
    p = PAPER_PARAMS.as_dict() | {field: value}
    with pytest.raises(InvalidInputError, match=f"params.{field}"):
        simulate(p, np.ones(10))


def test_params_mapping_and_errors():
    tr = simulate(PAPER_PARAMS.as_dict(), np.ones(5))
    assert len(tr) == 5 and tr.t[-1] == pytest.approx(4 * TS)
    with pytest.raises(InvalidInputError, match="keys"):
        simulate({"alpha": 0.9}, np.ones(5))
    with pytest.raises(InvalidInputError, match="finite"):
        FurutaParams(float("nan"), -1, 1, 1, 1, 1)


def test_batch_mismatched_lengths():
    with pytest.raises(InvalidInputError, match="length"):
        batch_cost([PAPER_PARAMS.to_array()], [np.ones(10)], [np.ones(9)], [np.ones(10)])


def test_diverging_and_invalid_sets_cost_inf_not_nan():
    u = np.full(2000, 1e9)  # absurd voltage: the pendulum rate runs away
    y = np.zeros(2000)
    P = np.array([PAPER_PARAMS.to_array(), [0.9, 1.0, 1.0, 1.0, 1.0, 1.0], [np.nan] * 6])
    J = batch_cost(P, [u], [y], [y])
    assert np.all(np.isinf(J)) and not np.any(np.isnan(J))
    tr = simulate(PAPER_PARAMS, u)
    assert tr.diverged and np.isnan(tr.beta[-1])


def test_core_does_not_import_rclpy():
    code = "import sys, furuta_model, furuta_model.hybrid; print('rclpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_gl_weights_used_by_kernels_match():
    from furuta_model import _kernels
    np.testing.assert_allclose(_kernels.gl_weights_nb(0.77, 60), gl_weights(0.77, 60), rtol=1e-14)
