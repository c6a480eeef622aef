"""The exact early abandon: _kernels.batch_cost_above (a set whose cost reaches a bound may stop early)
and minimize's use of it (GWO/FOGWO only need the costs that can enter the leaders)."""
import functools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from furuta_model import BOUNDS, PAPER_PARAMS, PARAM_NAMES, FurutaParams, simulate
from furuta_model import _kernels
from furuta_model.generate import generate_paper_experiments
from furuta_model.hybrid import _pack_inputs
from furuta_model.identification import IdentificationConfig, identify
from furuta_model.optimize import GWO, minimize
from furuta_model.optimize.benchmarks import sphere

TS = 0.002
LO = np.array([BOUNDS[n][0] for n in PARAM_NAMES])
HI = np.array([BOUNDS[n][1] for n in PARAM_NAMES])


def _problem(n_sets, lengths, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(max(lengths)) * TS
    us = [(0.5 * np.sin(2 * np.pi * rng.uniform(0.3, 3) * t + rng.uniform(0, 6)) + 0.3)[:n] for n in lengths]
    U, lens = _pack_inputs(us)
    Yth, Ybe = np.zeros_like(U), np.zeros_like(U)
    for i, u in enumerate(us):
        tr = simulate(PAPER_PARAMS, u)
        Yth[i, : u.size] = tr.theta + 1e-3 * rng.standard_normal(u.size)
        Ybe[i, : u.size] = tr.beta + 1e-3 * rng.standard_normal(u.size)
    P = LO + (HI - LO) * rng.random((n_sets, 6))
    P[rng.random(n_sets) < 0.3] = np.array(PAPER_PARAMS.to_array()) * (1 + 0.05 * rng.standard_normal(6))
    X0 = np.zeros((n_sets, len(lengths), 4))
    X0[:, :, 1:] = 0.3 * rng.standard_normal((n_sets, len(lengths), 3))
    return P, U, lens, X0, Yth, Ybe


def _costs(P, U, lens, X0, Yth, Ybe, start, memory, above):
    full = np.empty((P.shape[0], U.shape[0]))
    cut = np.empty_like(full)
    _kernels.batch_cost(P, U, lens, X0, Yth, Ybe, start, TS, memory, 1.0, 3.0, full)
    _kernels.batch_cost_above(P, U, lens, X0, Yth, Ybe, start, TS, memory, 1.0, 3.0, above, cut)
    return full, cut


def test_without_a_bound_it_is_batch_cost_bit_for_bit():
    """above = inf: the set-wise layout and the compaction of lanes that are over (uneven records, an
    invalid set, diverging sets) give batch_cost's costs to the bit."""
    P, U, lens, X0, Yth, Ybe = _problem(23, [1500, 300, 1111], seed=1)
    P[3, 1] = 4.0      # invalid
    P[5:9, 2] = 1e13   # diverge early
    full, cut = _costs(P, U, lens, X0, Yth, Ybe, np.array([100, 0, 37]), 50, np.inf)
    np.testing.assert_array_equal(cut, full)
    assert np.all(np.isinf(full[3])) and np.all(np.isinf(full[5:9])) and np.isfinite(full).sum() > 40


def test_negative_weights_turn_the_abandon_off():
    """The bound holds because the sums only grow: with a negative weight they need not, so no set stops."""
    P, U, lens, X0, Yth, Ybe = _problem(9, [800, 500], seed=2)
    start = np.array([0, 10])
    full = np.empty((9, 2))
    cut = np.empty_like(full)
    _kernels.batch_cost(P, U, lens, X0, Yth, Ybe, start, TS, 50, 1.0, -3.0, full)
    _kernels.batch_cost_above(P, U, lens, X0, Yth, Ybe, start, TS, 50, 1.0, -3.0, 0.0, cut)
    np.testing.assert_array_equal(cut, full)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_sets=st.integers(1, 31), q=st.floats(0.0, 1.0),
       memory=st.sampled_from([1, 7, 50]))
def test_an_abandoned_set_costs_at_least_the_bound(seed, n_sets, q, memory):
    """Rows whose cost is below the bound are batch_cost's bit for bit; a row that stopped early sums
    to at least the bound, its true cost too, and each entry is at most the true one (a partial sum)."""
    rng = np.random.default_rng(seed)
    lengths = [int(n) for n in rng.integers(40, 900, size=int(rng.integers(1, 5)))]
    P, U, lens, X0, Yth, Ybe = _problem(n_sets, lengths, seed)
    start = np.array([int(rng.integers(0, n)) for n in lengths])
    tot0 = np.empty((n_sets, len(lengths)))
    _kernels.batch_cost(P, U, lens, X0, Yth, Ybe, start, TS, memory, 1.0, 3.0, tot0)
    tot = tot0.sum(axis=1)
    fin = tot[np.isfinite(tot)]
    above = float(np.quantile(fin, q)) if fin.size else 1.0
    full, cut = _costs(P, U, lens, X0, Yth, Ybe, start, memory, above)
    np.testing.assert_array_equal(full, tot0)
    changed = np.any(cut != full, axis=1)
    assert not np.any(changed & (tot < above))
    assert np.all(cut[changed].sum(axis=1) >= above)
    assert np.all(tot[changed] >= above)
    assert np.all(cut[changed] <= full[changed])


def _exact_bound_fun(f):
    """A cost that returns exactly the bound (the worst lower bound allowed) for every point at or above it."""
    class Fun:
        accepts_above = True

        def __init__(self):
            self.cut = 0

        def __call__(self, X, above=np.inf):
            c = f(X)
            hit = c >= above
            self.cut += int(hit.sum())
            return np.where(hit, above, c)
    return Fun()


@pytest.mark.parametrize("method,options", [("fogwo", {}), ("gwo", {}), ("gwo", {"leader_rule": "reference-code"}),
                                            ("fogwo-literal", {})])
def test_minimize_with_the_abandon_is_the_same_run(method, options):
    def run(early):
        fun = _exact_bound_fun(sphere)
        r = minimize(fun, [(-5, 5)] * 4, method=method, population=12, iterations=30, rng=3,
                     early_abandon=early, **options)
        return r, fun.cut
    (a, cut), (b, none) = run(True), run(False)
    assert cut > 50 and none == 0
    for name in ("x", "history_fun", "history_x"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert (a.fun, a.nfev, a.nit, a.message) == (b.fun, b.nfev, b.nit, b.message)


def test_no_bound_before_three_distinct_leaders():
    x0 = np.array([[0.0, 0.0], [0.0, 0.0], [0.5, 0.5]])
    opt = GWO([(-1, 1)] * 2, population=3, iterations=5, rng=0, x0=x0)
    opt.tell(sphere(opt.ask()))  # two distinct points seen: a third may still become delta
    assert opt.cost_bound == np.inf
    while opt.cost_bound == np.inf and not opt.done:
        opt.tell(sphere(opt.ask()))
    assert opt.cost_bound == max(opt.leaders[1]) < np.inf


def _same_identification(train, test, seed, iterations, polish):
    def run(early):
        cfg = IdentificationConfig(seed=seed, iterations=iterations, polish=polish,
                                   optimizer_options={} if early else {"early_abandon": False})
        return identify(train, test, cfg)
    a, b = run(True), run(False)
    oa, ob = a.optimizer, b.optimizer
    for name in ("x", "history_fun", "history_x"):
        assert getattr(oa, name).tobytes() == getattr(ob, name).tobytes()
    assert (oa.fun, oa.nfev, a.evaluations) == (ob.fun, ob.nfev, b.evaluations)
    assert a.params.to_array().tobytes() == b.params.to_array().tobytes()
    return a, b


def test_identification_is_the_same_with_and_without_the_abandon():
    """The paper configuration's data, FOGWO without polish (a shorter search), and random true
    parameters inside the bounds (the check of bench_identify.py --random-truth) with the polish."""
    exps = generate_paper_experiments(PAPER_PARAMS, seed=0)
    _same_identification(exps[:5], exps[5:], 0, 12, False)
    rng = np.random.default_rng(5)
    x = LO + (HI - LO) * rng.random(6)
    exps = generate_paper_experiments(FurutaParams.from_array(x), seed=0)
    _same_identification(exps[:5], exps[5:], 1, 8, True)
