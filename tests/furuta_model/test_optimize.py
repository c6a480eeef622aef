"""Tests of furuta_model.optimize against the definitions of GWO/FOGWO and Mirjalili et al. 2014."""
from __future__ import annotations

import copy
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from furuta_model.errors import FurutaError, InvalidInputError
from furuta_model.fractional import gl_weights
from furuta_model.optimize import (
    FOGWO, GWO, METHODS, REPAIRS, OptimizeResult, iterations_to_converge, make_optimizer, minimize,
)
from furuta_model.optimize.benchmarks import (
    MIRJALILI_TABLE4, NoisyQuartic, RotatedQuadratic, ShiftedSphere, rosenbrock, sphere,
)


def run_ask_tell(opt, fun):
    while not opt.done:
        opt.tell(fun(opt.ask()))
    return opt.result()


# --------------------------------------------------------------------------------------------------
# GWO against its definition
# --------------------------------------------------------------------------------------------------
def test_leaders_are_best_so_far_not_current_population():
    n, d = 6, 2
    g = np.random.default_rng(3)
    opt = GWO([(-1.0, 1.0)] * d, population=n, iterations=5, rng=g)
    X0 = opt.ask()
    opt.tell([5.0, 1.0, 4.0, 2.0, 3.0, 6.0])
    X1 = opt.ask()
    # The whole new population is worse than the archive: the leaders must not change.
    opt.tell(np.full(n, 100.0))
    lx, lf = opt.leaders
    np.testing.assert_array_equal(lf, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(lx, X0[[1, 3, 4]])
    res = opt.result()
    assert res.fun == 1.0 and np.array_equal(res.x, X0[1])
    np.testing.assert_array_equal(res.history_fun, [1.0, 1.0])
    assert res.history_mean[1] == 100.0

    # The next proposal is Eq. 14/17 with those archived leaders and the current positions X1.
    snap = copy.deepcopy(g)
    X2 = opt.ask()
    a = 2.0 * (1.0 - 1 / 5)
    r = snap.random((3, 2, n, d))
    moves = [lx[j] - (2 * a * r[j, 0] - a) * np.abs(2 * r[j, 1] * lx[j] - X1) for j in range(3)]
    np.testing.assert_allclose(X2, np.clip(np.mean(moves, axis=0), -1, 1), rtol=0, atol=1e-15)

    # A better wolf is promoted and the old alpha is demoted to beta (not dropped).
    opt.tell([100.0, 100.0, 0.5, 100.0, 100.0, 100.0])
    lx, lf = opt.leaders
    np.testing.assert_array_equal(lf, [0.5, 1.0, 2.0])
    np.testing.assert_array_equal(lx, [X2[2], X0[1], X0[3]])


def test_leaders_stay_distinct_when_wolves_coincide():
    opt = GWO([(0.0, 1.0)] * 2, population=4, iterations=2, rng=0, x0=[[0.5, 0.5]] * 3)
    opt.ask()
    opt.tell([1.0, 1.0, 1.0, 2.0])
    lx, lf = opt.leaders
    # Only two distinct points exist; the third leader repeats the best.
    np.testing.assert_array_equal(lf, [1.0, 2.0, 1.0])
    np.testing.assert_array_equal(lx[0], [0.5, 0.5])


def test_a_decreases_linearly_from_2_to_0():
    T = 8
    opt = GWO([(-1.0, 1.0)], population=3, iterations=T, rng=0)
    seen = []
    while not opt.done:
        X = opt.ask()
        if opt.started:
            seen.append(opt.a)
        opt.tell(sphere(X))
    np.testing.assert_allclose(seen, 2.0 * (1.0 - np.arange(T) / T))
    assert opt.a_at(0) == 2.0 and math.isclose(opt.a_at(T), 0.0)


def test_reference_code_leader_rule_does_not_demote():
    opt = GWO([(0.0, 1.0)], population=3, iterations=2, rng=0, leader_rule="reference-code")
    X = opt.ask()
    opt.tell([3.0, 2.0, 1.0])  # each wolf beats the alpha in turn: nothing is demoted
    lx, lf = opt.leaders
    assert lf[0] == 1.0 and np.isinf(lf[1]) and np.isinf(lf[2])
    np.testing.assert_array_equal(lx[1:], 0.0)  # beta/delta still at the origin, as in GWO.m
    np.testing.assert_array_equal(lx[0], X[2])


# --------------------------------------------------------------------------------------------------
# FOGWO against its definition
# --------------------------------------------------------------------------------------------------
def test_fogwo_weights_are_eq22_constants_and_memory_weights():
    opt = FOGWO([(0.0, 1.0)], population=3)
    np.testing.assert_allclose(opt.w, (0.4, 0.3, 0.3))
    assert opt.method == "fogwo" and opt.normalize
    np.testing.assert_allclose(opt._cp[:3], [0.8, 0.08, 0.032])
    lit = FOGWO([(0.0, 1.0)], population=3, variant="literal")
    assert lit.method == "fogwo-literal" and not lit.normalize
    # Eq. 19's weights sum to about 0.059 at L = 6: the literal X_frac is a fractional difference.
    assert abs(lit._cp.sum() - 0.059) < 0.001


@pytest.mark.parametrize("variant", ["default", "literal"])
def test_fogwo_fractional_terms_match_the_sums(variant):
    n, d, L = 4, 3, 3
    opt = FOGWO([(0.0, 1.0)] * d, population=n, iterations=10, rng=1, memory=L, variant=variant)
    hist = []
    for _ in range(5):
        X = opt.ask()
        hist.insert(0, X)
        opt.tell(sphere(X))
        xf, vf = opt.fractional_terms()
        k = min(len(hist), L)
        g = gl_weights(0.8, L + 1)
        c = np.abs(g[1:]) if variant == "default" else g[:L]
        want_x = sum(c[j] * hist[j] for j in range(k))
        if variant == "default":
            want_x = want_x / c[:k].sum()
        want_v = sum((c[j] * (hist[j] - hist[j + 1]) for j in range(min(len(hist) - 1, L - 1))),
                     np.zeros((n, d)))
        np.testing.assert_allclose(xf, want_x, atol=1e-14)
        np.testing.assert_allclose(vf, want_v, atol=1e-14)


def test_literal_fogwo_contracts_toward_origin_default_keeps_the_optimum():
    # Every wolf (hence every leader) at p: GWO's move has mean p; the literal Eq. 15 has mean
    # 0.4 p + 0.3 p = 0.7 p (p is not a fixed point), the default reading keeps mean p.
    # The moves are taken before bound repair, which would hide the contraction.
    n, p = 40000, np.array([6.0, 8.0])
    lo, hi = 1.0, 9.0
    for variant, want in (("default", p), ("literal", 0.7 * p)):
        opt = FOGWO([(lo, hi)] * 2, population=n, iterations=10, rng=2, variant=variant,
                    x0=np.tile(p, (n, 1)))
        opt.ask()
        opt.tell(np.zeros(n))
        w1, w2, w3 = opt.w
        xg = opt._gwo_step()
        xf, vf = opt.fractional_terms()
        if variant == "default":
            X = lo + ((w1 * xg + w2 * xf) / (w1 + w2) + w3 * vf) * (hi - lo)
        else:
            X = w1 * xg + w2 * xf + w3 * vf
        np.testing.assert_allclose(X.mean(axis=0), want, rtol=0.02)


def test_default_fogwo_is_translation_equivariant_literal_is_not():
    rng = np.random.default_rng(0)
    costs = [rng.random(8) for _ in range(6)]
    s = np.array([37.0, -11.0, 5.0])
    for variant, equivariant in (("default", True), ("literal", False)):
        a = FOGWO([(-5.0, 5.0)] * 3, population=8, iterations=10, rng=4, variant=variant)
        b = FOGWO(np.array([(-5.0, 5.0)] * 3) + s[:, None], population=8, iterations=10, rng=4,
                  variant=variant)
        for f in costs:
            Xa, Xb = a.ask(), b.ask()
            a.tell(f)
            b.tell(f)
        assert np.allclose(Xb - s, Xa, atol=1e-9) == equivariant


def test_literal_fogwo_fails_away_from_origin():
    fun = ShiftedSphere((6.0, -4.0, 7.5, 3.0, -6.5, 5.0))
    b = [(-10.0, 10.0)] * 6
    lit = np.median([minimize(fun, b, method="fogwo-literal", rng=s).fun for s in range(3)])
    dflt = np.median([minimize(fun, b, method="fogwo", rng=s).fun for s in range(3)])
    assert lit > 100 * dflt


# --------------------------------------------------------------------------------------------------
# Bounds, reproducibility, callback, workers
# --------------------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    d=st.integers(1, 4),
    lo=st.floats(-1e6, 1e6),
    log_width=st.floats(-6, 6),
    method=st.sampled_from(METHODS),
    repair=st.sampled_from(REPAIRS),
    seed=st.integers(0, 2**32 - 1),
    cost_seed=st.integers(0, 1000),
)
def test_every_proposal_is_inside_the_bounds(d, lo, log_width, method, repair, seed, cost_seed):
    lower = lo + np.arange(d)
    upper = lower + 10.0**log_width
    bounds = np.column_stack([lower, upper])
    opt = make_optimizer(bounds, method=method, population=5, iterations=6, rng=seed, repair=repair)
    crng = np.random.default_rng(cost_seed)
    while not opt.done:
        X = opt.ask()
        assert X.shape == (5, d)
        assert np.all(X >= lower) and np.all(X <= upper), (X, bounds)
        # Arbitrary costs, some non-finite, drive the wolves anywhere.
        f = crng.standard_normal(5) * 10.0 ** crng.integers(-3, 6)
        f[crng.random(5) < 0.2] = np.nan
        opt.tell(f)
    h = opt.result().history_fun
    assert np.all(h[1:] <= h[:-1])  # best-so-far never gets worse, whatever the costs


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=30), st.floats(0.0, 0.5))
def test_iterations_to_converge_is_the_first_index_within_tolerance(values, rtol):
    h = np.minimum.accumulate(np.asarray(values))
    i = iterations_to_converge(h, rtol=rtol)
    tol = rtol * abs(h[-1])
    assert h[i] - h[-1] <= tol
    assert np.all(h[:i] - h[-1] > tol)


def test_repair_rules_follow_their_definitions():
    Z = np.array([[-0.5, 0.25, 1.75], [2.5, 1.0, -3.2]])
    inside = (Z >= 0) & (Z <= 1)
    clip = GWO([(0.0, 1.0)] * 3, population=3, repair="clip")._repair(Z)
    np.testing.assert_array_equal(clip, np.clip(Z, 0, 1))
    refl = GWO([(0.0, 1.0)] * 3, population=3, repair="reflect")._repair(Z)
    np.testing.assert_allclose(refl, [[0.5, 0.25, 0.25], [0.5, 1.0, 0.8]], atol=1e-12)
    rnd = GWO([(0.0, 1.0)] * 3, population=3, repair="random", rng=0)._repair(Z)
    np.testing.assert_array_equal(rnd[inside], Z[inside])  # only violating coordinates move
    assert np.all((rnd >= 0) & (rnd <= 1)) and not np.any(rnd[~inside] == np.clip(Z, 0, 1)[~inside])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("repair", REPAIRS)
def test_same_seed_same_result(method, repair):
    fun = RotatedQuadratic(center=(1.0, -2.0, 0.5), condition=100.0)
    kw = dict(method=method, population=8, iterations=15, repair=repair)
    r1 = minimize(fun, [(-3.0, 3.0)] * 3, rng=11, **kw)
    r2 = minimize(fun, [(-3.0, 3.0)] * 3, rng=np.random.default_rng(11), **kw)
    r3 = minimize(fun, [(-3.0, 3.0)] * 3, rng=12, **kw)
    np.testing.assert_array_equal(r1.history_x, r2.history_x)
    np.testing.assert_array_equal(r1.history_fun, r2.history_fun)
    assert r1.seed == 11 and r2.seed is None
    assert not np.array_equal(r1.history_x, r3.history_x)


def test_rng_none_records_a_seed_that_reproduces_the_run():
    r1 = minimize(sphere, [(-1.0, 1.0)] * 2, population=5, iterations=5)
    assert isinstance(r1.seed, int)
    r2 = minimize(sphere, [(-1.0, 1.0)] * 2, population=5, iterations=5, rng=r1.seed)
    np.testing.assert_array_equal(r1.history_x, r2.history_x)


def test_result_fields_and_history():
    res = minimize(sphere, [(-2.0, 2.0)] * 3, method="fogwo", population=7, iterations=12, rng=0)
    assert isinstance(res, OptimizeResult)
    assert res.nit == 12 and res.nfev == 7 * 13 and res.success
    assert res.history_fun.shape == (13,) and res.history_x.shape == (13, 3)
    assert res.history_mean.shape == (13,)
    assert np.all(np.diff(res.history_fun) <= 0)
    np.testing.assert_array_equal(res.history_x[-1], res.x)
    assert res.fun == res.history_fun[-1] == sphere(res.x[None])[0]
    assert res.iterations_to_converge == iterations_to_converge(res.history_fun)
    assert res.method == "fogwo" and res.options["memory"] == 6 and res.options["population"] == 7
    assert "Maximum number of iterations" in res.message
    with pytest.raises((AttributeError, TypeError)):
        res.fun = 0.0  # frozen
    with pytest.raises(ValueError):
        res.x[0] = 1.0  # read-only
    d = res.as_dict()
    assert d["nfev"] == 91 and len(d["history_fun"]) == 13


@pytest.mark.parametrize("how", ["true", "stopiteration"])
def test_callback_stops_the_run(how):
    seen = []

    def cb(r):
        seen.append((r.nit, r.fun))
        if r.nit == 4:
            if how == "true":
                return True
            raise StopIteration
        return False

    res = minimize(sphere, [(-1.0, 1.0)] * 2, population=5, iterations=50, rng=0, callback=cb)
    assert res.nit == 4 and res.nfev == 25 and not res.success
    assert "callback" in res.message and "4" in res.message
    assert [s[0] for s in seen] == [0, 1, 2, 3, 4]
    assert res.history_fun.shape == (5,)


@pytest.mark.parametrize("method", ["fogwo", "fogwo-literal", "gwo"])
def test_a_callback_that_only_reads_leaves_the_run_unchanged(method):
    # the identification passes no callback when nobody reports progress: the run must be the same,
    # bit for bit, with one that reads every intermediate result (and with equal costs, distinct
    # leaders and the fractional memory past its length, through 30 generations)
    def f(X):
        c = np.round(sphere(X), 1)  # ties: the leaders' distinctness and stable order matter
        c[X[:, 0] > 0.8] = np.inf
        return c

    runs = [minimize(f, [(-1.0, 1.0)] * 3, method=method, population=9, iterations=30, rng=5, callback=cb)
            for cb in (None, lambda r: bool(r.history_x.size < 0))]
    a, b = runs
    assert a.nfev == b.nfev == 279 and a.fun == b.fun
    for name in ("x", "history_fun", "history_x", "history_mean"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("method, fun, x, mean", [
    ("fogwo", "-0x1.00856aa716d50p-7", ["0x1.1ae92e74576ccp-1", "0x1.1d1f4d130b744p-1", "0x1.1ff527fa277b0p-1"],
     "-0x1.5f2771b326b4bp-8"),
    ("fogwo-literal", "0x1.6fd2133155050p-5", ["0x1.f70de135a3258p-2", "0x1.ad4e6cadfd085p-2", "0x1.3335d8fab0c60p-1"],
     "0x1.457dcb08bc602p-2"),
    ("gwo", "-0x1.03e0ec93e5ec0p-7", ["0x1.1bfbfaa1b238fp-1", "0x1.1d9f9a5e07a7fp-1", "0x1.1b0182ae1b800p-1"],
     "-0x1.df26d395bced9p-8"),
])
def test_the_search_is_frozen_bit_for_bit(method, fun, x, mean):
    # frozen at 0a7098c (before the generation's Python overhead was cut): rewrites of the update must
    # keep every operation, so the same seed gives the same run to the last bit (the identification's
    # golden evaluations and alpha rest on it); numpy's BLAS sums the fractional memory (np.dot)
    r = minimize(lambda X: sphere(X - 0.3) + 0.1 * np.sin(7 * X).sum(axis=1), [(-1.0, 1.0)] * 3, method=method,
                 population=9, iterations=30, rng=5)
    assert r.fun.hex() == fun and [v.hex() for v in r.x] == x and r.history_mean[-1].hex() == mean


def test_non_finite_costs_are_rejected():
    def half_nan(X):
        f = sphere(X)
        f[::2] = np.nan
        return f

    res = minimize(half_nan, [(-1.0, 1.0)] * 2, population=6, iterations=10, rng=0)
    assert np.isfinite(res.fun) and res.success
    res = minimize(lambda X: np.full(len(X), np.nan), [(-1.0, 1.0)], population=3, iterations=3,
                   rng=0)
    assert res.fun == np.inf and not res.success and "finite" in res.message


def test_ask_is_idempotent_until_tell():
    opt = FOGWO([(0.0, 1.0)] * 2, population=4, iterations=3, rng=0)
    np.testing.assert_array_equal(opt.ask(), opt.ask())
    opt.tell(np.arange(4.0))
    np.testing.assert_array_equal(opt.ask(), opt.ask())


def test_x0_seeds_the_initial_population():
    opt = GWO([(-1.0, 1.0)] * 2, population=4, iterations=2, rng=0, x0=[0.25, -0.5])
    np.testing.assert_array_equal(opt.ask()[0], [0.25, -0.5])
    res = minimize(sphere, [(-1.0, 1.0)] * 2, population=4, iterations=1, rng=0, x0=[0.0, 0.0])
    assert res.fun == 0.0 and res.history_fun[0] == 0.0


@pytest.mark.parametrize("method", ["gwo", "fogwo"])
def test_workers_give_the_same_result(method):
    kw = dict(method=method, population=9, iterations=8, rng=5)
    b = [(-4.0, 4.0)] * 3
    ref = minimize(sphere, b, **kw)
    pooled = minimize(sphere, b, workers=2, **kw)
    with ThreadPoolExecutor(max_workers=3) as ex:
        threaded = minimize(sphere, b, workers=ex, **kw)
    for r in (pooled, threaded):
        np.testing.assert_array_equal(r.history_x, ref.history_x)
        np.testing.assert_array_equal(r.history_fun, ref.history_fun)
        assert r.nfev == ref.nfev


def test_dask_executor_gives_the_same_result():
    distributed = pytest.importorskip("distributed")
    kw = dict(method="fogwo", population=6, iterations=4, rng=5)
    b = [(-4.0, 4.0)] * 2
    ref = minimize(sphere, b, **kw)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        res = minimize(sphere, b, workers=client.get_executor(), **kw)
        res2 = minimize(sphere, b, workers=client, **kw)
    np.testing.assert_array_equal(res.history_x, ref.history_x)
    np.testing.assert_array_equal(res2.history_x, ref.history_x)


def test_process_pool_needs_a_picklable_cost():
    with pytest.raises(InvalidInputError, match="picklable"):
        minimize(lambda X: sphere(X), [(-1.0, 1.0)], population=3, iterations=1, rng=0, workers=2)


# --------------------------------------------------------------------------------------------------
# iterations_to_converge
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "history, want",
    [
        ([10.0, 5.0, 1.005, 1.001, 1.0], 2),
        ([10.0, 5.0, 1.02, 1.0], 3),
        ([1.0], 0),
        ([3.0, 1e-300, 0.0, 0.0], 2),  # final 0: exact with atol 0
        ([-5.0, -9.0, -10.05, -10.1], 2),  # negative costs: within 1 % of |f*|
        ([np.inf, np.inf, 2.0, 1.0], 3),
        ([np.inf, np.nan, 1.0], 2),
        ([np.inf, np.inf], 1),  # nothing finite ever: "not before the end"
    ],
)
def test_iterations_to_converge(history, want):
    assert iterations_to_converge(history) == want


def test_iterations_to_converge_tolerances():
    assert iterations_to_converge([3.0, 1e-12, 0.0], atol=1e-9) == 1
    assert iterations_to_converge([2.0, 1.5, 1.0], rtol=0.6) == 1
    with pytest.raises(InvalidInputError):
        iterations_to_converge([])
    with pytest.raises(InvalidInputError):
        iterations_to_converge([1.0], rtol=-1)


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(bounds=[(1.0, 0.0)]), "bounds\\[0\\]"),
        (dict(bounds=[(0.0, np.inf)]), "finite"),
        (dict(bounds=[0.0, 1.0]), "shape"),
        (dict(population=2), "population"),
        (dict(iterations=0), "iterations"),
        (dict(repair="wrap"), "repair"),
        (dict(method="pso"), "method"),
        (dict(memory=6, method="gwo"), "unknown option"),
        (dict(alpha_p=1.5), "alpha_p"),
        (dict(memory=0), "memory"),
        (dict(rng="seed"), "rng"),
        (dict(x0=[5.0, 0.0]), "x0"),
        (dict(x0=[[0.0, 0.0, 0.0]]), "x0"),
        (dict(workers="many"), "workers"),
        (dict(workers=0), "workers"),
        (dict(callback=3), "callback"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, match):
    args = dict(bounds=[(-1.0, 1.0)] * 2, population=4, iterations=2, rng=0)
    args.update(kwargs)
    b = args.pop("bounds")
    with pytest.raises(InvalidInputError, match=match):
        minimize(sphere, b, **args)


def test_bad_cost_shapes_and_call_order():
    with pytest.raises(InvalidInputError, match="fun\\(X\\)"):
        minimize(lambda X: np.zeros(len(X) + 1), [(-1.0, 1.0)], population=3, iterations=2, rng=0)
    opt = GWO([(-1.0, 1.0)], population=3, iterations=1, rng=0)
    with pytest.raises(InvalidInputError, match="ask"):
        opt.tell([1.0, 2.0, 3.0])
    with pytest.raises(FurutaError):
        opt.result()
    opt.ask()
    with pytest.raises(InvalidInputError, match="costs"):
        opt.tell([1.0, 2.0])
    opt.tell([1.0, 2.0, 3.0])
    opt.tell(sphere(opt.ask()))
    assert opt.done
    with pytest.raises(InvalidInputError, match="finished"):
        opt.ask()
    with pytest.raises(InvalidInputError, match="fun must be callable"):
        minimize(None, [(-1.0, 1.0)], population=3, iterations=2, rng=0)


# --------------------------------------------------------------------------------------------------
# Mirjalili et al. 2014, Table 4 (30-D, 30 wolves, 500 iterations)
# --------------------------------------------------------------------------------------------------
def _table4_mean(name, runs, leader_rule="archive"):
    ref = MIRJALILI_TABLE4[name]
    lo, hi = ref["bounds"]
    fun = {"F1": lambda i: sphere, "F5": lambda i: rosenbrock, "F7": lambda i: NoisyQuartic(1000 + i)}
    best = [
        minimize(fun[name](i), [(lo, hi)] * 30, method="gwo", population=30, iterations=500, rng=i,
                 leader_rule=leader_rule).fun
        for i in range(runs)
    ]
    return math.log10(np.mean(best) / ref["mean"])


def _check_table4(runs):
    # F5 and F7: the definition reproduces the published means within an order of magnitude.
    assert abs(_table4_mean("F5", runs)) < 1
    assert abs(_table4_mean("F7", runs)) < 1
    # F1: the published 6.6e-28 comes from GWO.m's leader update (no demotion), which we reproduce
    # within an order of magnitude; the best-so-far archive of the definition converges faster
    # (measured ~4e-31 over 30 runs, 3 orders better), so there we only require "not worse".
    assert abs(_table4_mean("F1", runs, leader_rule="reference-code")) < 1
    assert _table4_mean("F1", runs) < -1


def test_mirjalili_table4_smoke():
    _check_table4(runs=5)


@pytest.mark.slow
def test_mirjalili_table4_full():
    _check_table4(runs=30)
