"""The lane layout of _kernels.batch_cost (sets side by side, vectorised) against the serial reference
(one chain per (set, experiment) pair, _kernels.batch_cost_serial)."""
import numpy as np
import pytest

from furuta_model import BOUNDS, PAPER_PARAMS, PARAM_NAMES, simulate
from furuta_model import _kernels
from furuta_model.hybrid import _pack_inputs

TS = 0.002


def _problem(n_sets, lengths, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(max(lengths)) * TS
    us = [(0.5 * np.sin(2 * np.pi * rng.uniform(0.3, 3) * t + rng.uniform(0, 6)) + 0.3)[:n] for n in lengths]
    truth = [simulate(PAPER_PARAMS, u) for u in us]
    U, lens = _pack_inputs(us)
    Yth = np.zeros_like(U)
    Ybe = np.zeros_like(U)
    for i, tr in enumerate(truth):
        Yth[i, : tr.theta.size] = tr.theta + 1e-3 * rng.standard_normal(tr.theta.size)
        Ybe[i, : tr.beta.size] = tr.beta + 1e-3 * rng.standard_normal(tr.beta.size)
    lo = np.array([BOUNDS[n][0] for n in PARAM_NAMES])
    hi = np.array([BOUNDS[n][1] for n in PARAM_NAMES])
    P = lo + (hi - lo) * rng.random((n_sets, 6))
    X0 = np.zeros((n_sets, len(lengths), 4))
    X0[:, :, 1:] = 0.3 * rng.standard_normal((n_sets, len(lengths), 3))
    return P, U, lens, X0, Yth, Ybe


def _both(P, U, lens, X0, Yth, Ybe, start, memory, w=(1.0, 3.0)):
    a = np.empty((P.shape[0], U.shape[0]))
    b = np.empty_like(a)
    _kernels.batch_cost_serial(P, U, lens, X0, Yth, Ybe, start, TS, memory, w[0], w[1], a)
    _kernels.batch_cost(P, U, lens, X0, Yth, Ybe, start, TS, memory, w[0], w[1], b)
    return a, b


@pytest.mark.parametrize("n_sets", [1, 3, 4, 5, 17, 25, 33, 40])
def test_lanes_equal_the_serial_chains_for_any_number_of_sets(n_sets):
    P, U, lens, X0, Yth, Ybe = _problem(n_sets, [700, 1301, 64, 3], seed=n_sets)
    a, b = _both(P, U, lens, X0, Yth, Ybe, np.array([0, 100, 5, 0]), 50)
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


@pytest.mark.parametrize("memory", [0, 1, 2, 3, 4, 5, 9, 50, 2000])
def test_lanes_equal_the_serial_chains_for_any_memory(memory):
    P, U, lens, X0, Yth, Ybe = _problem(9, [1000, 777], seed=memory)
    a, b = _both(P, U, lens, X0, Yth, Ybe, np.array([250, 0]), memory, w=(2.0, 0.5))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


def test_invalid_and_diverging_lanes_are_inf_and_leave_the_others_alone():
    P, U, lens, X0, Yth, Ybe = _problem(12, [2000, 1500], seed=3)
    P[2, 1] = 4.0          # a > 0: invalid
    P[5, 0] = 2.5          # alpha > 2: invalid
    P[7, 5] = np.nan       # k not finite: invalid
    P[8, 2] = 1e13         # huge gain: theta runs away (diverges)
    P[10] = [0.95, -5.0, 100.0, 1500.0, 0.05, 400.0]  # stiff and driven hard: the libm path
    a, b = _both(P, U, lens, X0, Yth, Ybe, np.array([0, 10]), 50)
    for row in (2, 5, 7, 8):
        assert np.all(np.isinf(a[row])) and np.all(np.isinf(b[row])), row
    fin = np.isfinite(a)
    assert np.array_equal(fin, np.isfinite(b))
    assert fin.sum() == 16
    np.testing.assert_allclose(b[fin], a[fin], rtol=1e-12, atol=0)
    # the same sets alone give the same costs: a lane never leaks into its neighbours
    keep = [0, 1, 3, 4, 6, 9, 10, 11]
    c = np.empty((len(keep), 2))
    _kernels.batch_cost(np.ascontiguousarray(P[keep]), U, lens, np.ascontiguousarray(X0[keep]), Yth, Ybe,
                        np.array([0, 10]), TS, 50, 1.0, 3.0, c)
    np.testing.assert_array_equal(c, b[keep])


def test_no_parameter_sets_is_no_work():
    _, U, lens, _, Yth, Ybe = _problem(1, [100], seed=0)
    out = np.empty((0, 1))
    _kernels.batch_cost(np.empty((0, 6)), U, lens, np.empty((0, 1, 4)), Yth, Ybe, np.array([0]), TS, 50, 1.0, 3.0, out)
    assert out.shape == (0, 1)


def test_multiple_shooting_steps_the_free_run_kernel():
    """structure._simulate_ms_into is the free run's step with the pendulum re-set every H samples, not
    a copy: without a horizon it is _kernels.simulate_into bit for bit, and with one the pendulum starts
    each window at the reference it is given, the servo and theta untouched."""
    from furuta_model.structure import _simulate_ms_into

    rng = np.random.default_rng(5)
    n, ts = 1500, 0.002
    u = rng.uniform(-1.0, 1.0, n)
    p = PAPER_PARAMS
    x0 = np.array([0.01, 0.2, 0.3, -0.5])
    bref = 0.2 * np.sin(np.arange(n) * ts * 3.0)
    bdref = 0.6 * np.cos(np.arange(n) * ts * 3.0)
    for memory in (50, 0):
        free = [np.empty(n) for _ in range(4)]
        assert _kernels.simulate_into(p.alpha, p.a, p.b, p.gl, p.d, p.k, u, n, ts, memory, *x0, *free)
        ms0 = [np.empty(n) for _ in range(4)]
        assert _simulate_ms_into(p.alpha, p.a, p.b, p.gl, p.d, p.k, u, n, ts, memory, x0, bref, bdref, 0, *ms0)
        for a, b in zip(free, ms0):
            np.testing.assert_array_equal(a, b)
        ms = [np.empty(n) for _ in range(4)]
        assert _simulate_ms_into(p.alpha, p.a, p.b, p.gl, p.d, p.k, u, n, ts, memory, x0, bref, bdref, 100, *ms)
        np.testing.assert_array_equal(ms[0], free[0])  # theta and omega run free
        np.testing.assert_array_equal(ms[1], free[1])
        k = np.arange(100, n, 100)
        np.testing.assert_array_equal(ms[2][k], bref[k])
        np.testing.assert_array_equal(ms[3][k], bdref[k])
        np.testing.assert_array_equal(ms[2][:100], free[2][:100])
        assert not np.array_equal(ms[2][100:], free[2][100:])


def test_a_unit_mixes_experiments_without_mixing_their_results():
    """Pairs are packed experiment-major into units of up to LANES lanes, so one unit holds lanes of
    several experiments (own input, length, start, memory): each pair's cost is the one it has with its
    experiment alone, bit for bit, and the serial chain's to rounding."""
    P, U, lens, X0, Yth, Ybe = _problem(25, [1500, 640, 1501, 97, 1200], seed=11)
    start = np.array([250, 0, 31, 5, 1199])
    for memory in (50, 700):
        a, b = _both(P, U, lens, X0, Yth, Ybe, start, memory)
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)
        for e in range(U.shape[0]):
            n = lens[e]
            c = np.empty((P.shape[0], 1))
            one = [np.ascontiguousarray(a) for a in (U[e:e + 1, :n], X0[:, e:e + 1], Yth[e:e + 1, :n], Ybe[e:e + 1, :n])]
            _kernels.batch_cost(P, one[0], lens[e:e + 1], one[1], one[2], one[3], start[e:e + 1], TS, memory, 1.0, 3.0, c)
            np.testing.assert_array_equal(c[:, 0], b[:, e])


def test_a_nan_in_the_excluded_transient_does_not_reach_the_cost():
    # samples before start[e] do not count: a NaN there (a dropout in the transient) leaves the cost
    # finite and equal to the serial chain's, which never reads them
    P, U, lens, X0, Yth, Ybe = _problem(7, [900, 650], seed=4)
    start = np.array([250, 40])
    Yth[0, 100] = np.nan
    Ybe[1, :40] = np.nan
    a, b = _both(P, U, lens, X0, Yth, Ybe, start, 50)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


@pytest.mark.parametrize("n_sets", range(1, 41))
def test_vector_passes_equal_the_serial_chains_bit_for_bit(n_sets):
    """The pendulum's vector passes (_make_pendulum_pass: 4 and 8 lanes, the same fused operations as the
    scalar code) and the run-wise input fill, on every lane count 1-40 (units of one or several
    experiments, vectors that straddle two, a padded last vector), with an invalid set, a diverging one
    and one on the libm path: every cost equals the serial chain's exactly, not to rounding."""
    P, U, lens, X0, Yth, Ybe = _problem(n_sets, [900, 1301, 64, 3, 777], seed=100 + n_sets)
    if n_sets >= 4:
        P[1, 0] = 2.5                                       # alpha > 2: invalid
        P[2, 2] = 1e13                                      # theta runs away: diverges
        P[3] = [0.95, -5.0, 100.0, 1500.0, 0.05, 400.0]     # |Ts beta_dot| >= _SMALL: resyncs off the grid
    start = np.array([0, 100, 5, 0, 250])
    for memory in (50, 1):
        a, b = _both(P, U, lens, X0, Yth, Ybe, start, memory)
        np.testing.assert_array_equal(b, a)
        if n_sets >= 4:
            assert np.all(np.isinf(a[1])) and np.all(np.isinf(a[2, :2]))
        assert np.isfinite(a).sum() >= 3 * (n_sets - 3)


@pytest.mark.parametrize("memory", [50, 1])
def test_lanes_that_are_over_are_skipped_without_changing_the_others(memory):
    """The passes run only the vectors between the first and the last lane still running
    (_kernels._live_lanes): lanes of short records after those end, runs of diverged sets, whole units
    that are over (the block loop stops). Uneven records and ten diverging sets move both ends of the
    range in every unit; every cost equals the serial chain's bit for bit, the diverged ones inf."""
    P, U, lens, X0, Yth, Ybe = _problem(20, [3000, 200, 1700], seed=7)
    P[:10, 2] = 1e13                                        # sets 0-9 run away: diverge early
    start = np.array([250, 0, 100])
    a, b = _both(P, U, lens, X0, Yth, Ybe, start, memory)
    np.testing.assert_array_equal(b, a)
    assert np.all(np.isinf(b[:10])) and np.all(np.isfinite(b[10:]))
    P[10:, 2] = 1e13                                        # every set diverges: units stop early
    a, b = _both(P, U, lens, X0, Yth, Ybe, start, memory)
    assert np.all(np.isinf(a)) and np.all(np.isinf(b))
