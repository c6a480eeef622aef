"""The one least-squares fitter (furuta_model.optimize.lsq): exact linear solutions, bounds, coordinates."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model.optimize.lsq import LsqResult, batched_differences, bound_hits, least_squares_fit


def _linear(seed: int, m: int = 40, d: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, d)) * np.geomspace(1.0, 100.0, d)[None, :]  # badly scaled columns
    x_true = rng.normal(size=d)
    y = A @ x_true + 0.01 * rng.normal(size=m)
    return A, y, np.linalg.lstsq(A, y, rcond=None)[0]


def _wide_bounds(x: np.ndarray) -> np.ndarray:
    return np.c_[x - 10.0 - np.abs(x), x + 7.0 + np.abs(x)]


# Every way of calling the fitter, on the same linear problem.
VARIANTS = {
    "trf raw 2-point": dict(),
    "trf normalised 2-point": dict(normalise=True),
    "trf normalised batched": dict(normalise=True, jac="batched"),
    "trf raw batched": dict(jac="batched"),
    "trf raw analytic": dict(jac="analytic"),
    "trf normalised analytic": dict(normalise=True, jac="analytic"),
    "lm": dict(method="lm"),
}


def _call(A: np.ndarray, y: np.ndarray, x0: np.ndarray, B: np.ndarray, **kw) -> LsqResult:
    if kw.get("jac") == "analytic":
        kw["jac"] = lambda x: A
    return least_squares_fit(lambda x: A @ x - y, x0, B, batch=lambda X: X @ A.T - y[None, :],
                             max_nfev=200, ftol=1e-12, xtol=1e-12, gtol=1e-12, fd_step=1e-7, **kw)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), variant=st.sampled_from(sorted(VARIANTS)))
def test_linear_problem_recovers_the_exact_solution(seed: int, variant: str) -> None:
    A, y, x_ls = _linear(seed)
    B = _wide_bounds(x_ls)
    x0 = B[:, 0] + 0.3 * (B[:, 1] - B[:, 0])
    res = _call(A, y, x0, B, **VARIANTS[variant])
    assert np.allclose(res.x, x_ls, rtol=1e-5, atol=1e-6 * np.abs(B).max()), (variant, res.x, x_ls, res.message)
    r = A @ res.x - y
    assert res.cost == pytest.approx(float(r @ r), rel=1e-12)
    assert res.cost <= res.cost_start
    assert res.bound_hits == ()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), variant=st.sampled_from(sorted(VARIANTS)))
def test_bounds_are_respected_and_reported(seed: int, variant: str) -> None:
    """Bounds that cut off the unconstrained minimum: the estimate stays inside, the cut ones are hits."""
    A, y, x_ls = _linear(seed)
    B = _wide_bounds(x_ls)
    B[0] = [x_ls[0] + 0.5, x_ls[0] + 3.0]  # the minimum lies below this box: x[0] ends on its lower bound
    x0 = B.mean(axis=1)
    res = _call(A, y, x0, B, **VARIANTS[variant])
    assert np.all(res.x >= B[:, 0]) and np.all(res.x <= B[:, 1])
    assert 0 in res.bound_hits
    assert res.x[0] == pytest.approx(B[0, 0], abs=1e-3 * (B[0, 1] - B[0, 0]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_normalised_and_raw_coordinates_agree(seed: int) -> None:
    """A nonlinear problem (exponential decay fit) gives the same estimate in both coordinates."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 4.0, 60)
    p_true = np.array([2.0, 0.7, 0.3])
    y = p_true[0] * np.exp(-p_true[1] * t) + p_true[2] + 1e-3 * rng.normal(size=t.size)

    def fun(p: np.ndarray) -> np.ndarray:
        return p[0] * np.exp(-p[1] * t) + p[2] - y

    B = np.array([[0.1, 10.0], [0.01, 5.0], [-2.0, 2.0]])
    x0 = np.array([1.0, 2.0, 0.0])
    kw = dict(max_nfev=500, ftol=1e-14, xtol=1e-14, gtol=1e-14)
    raw = least_squares_fit(fun, x0, B, **kw)
    nrm = least_squares_fit(fun, x0, B, normalise=True, **kw)
    assert raw.success and nrm.success
    assert np.allclose(raw.x, nrm.x, rtol=1e-6, atol=1e-8)
    assert raw.cost == pytest.approx(nrm.cost, rel=1e-8)
    assert np.allclose(raw.x, p_true, atol=0.02)
    # standard errors in the caller's coordinates, whichever coordinates the solver used
    assert np.allclose(raw.std_errors, nrm.std_errors, rtol=1e-3)
    assert np.all(np.isfinite(raw.std_errors)) and np.all(raw.std_errors > 0)


def test_std_errors_match_the_linear_formula() -> None:
    A, y, x_ls = _linear(3)
    res = _call(A, y, np.zeros(A.shape[1]), _wide_bounds(x_ls), jac="analytic")
    r = A @ x_ls - y
    s2 = float(r @ r) / (A.shape[0] - A.shape[1])
    se = np.sqrt(np.diag(np.linalg.inv(A.T @ A)) * s2)
    assert np.allclose(res.std_errors, se, rtol=1e-6)


def test_never_worse_returns_the_start() -> None:
    """A solver given no budget to improve (max_nfev=1) on a start at the optimum cannot end above it."""
    A, y, x_ls = _linear(4)
    res = least_squares_fit(lambda x: A @ x - y, x_ls, _wide_bounds(x_ls), max_nfev=1, never_worse=True)
    assert res.cost <= res.cost_start


def test_grouped_jacobian_equals_the_dense_one() -> None:
    """Columns that move disjoint rows share a perturbed point and give the same Jacobian."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 4))
    A[:3, 3] = 0.0  # column 3 moves rows 3-5 only
    A[3:, 2] = 0.0  # column 2 moves rows 0-2 only

    def batch(X: np.ndarray) -> np.ndarray:
        return np.sin(X @ A.T)

    z = rng.random(4)
    r0 = batch(z[None])[0]
    dense = batched_differences(batch, z, r0, lambda Z: Z, 1e-7)
    groups = [([0], [slice(None)]), ([1], [slice(None)]), ([2, 3], [np.arange(3), np.arange(3, 6)])]
    n = {"calls": 0}

    def counted(X: np.ndarray) -> np.ndarray:
        n["calls"] += X.shape[0]
        return batch(X)

    grouped = batched_differences(counted, z, r0, lambda Z: Z, 1e-7, groups)
    assert n["calls"] == 3
    # the same perturbed values; only the matrix product's rounding (amplified by 1/h) may differ
    assert np.allclose(dense, grouped, rtol=1e-7, atol=1e-7)
    assert np.all(grouped[3:, 2] == 0.0) and np.all(grouped[:3, 3] == 0.0)


def test_bound_hits_and_argument_errors() -> None:
    B = np.array([[0.0, 1.0], [0.0, 10.0], [-1.0, 1.0]])
    assert bound_hits([0.0005, 5.0, 0.9995], B) == (0, 2)
    assert bound_hits([0.5, 5.0, 0.0], B) == ()
    with pytest.raises(ValueError, match="method"):
        least_squares_fit(lambda x: x, [0.5], [[0.0, 1.0]], method="nelder-mead")
    with pytest.raises(ValueError, match="needs batch"):
        least_squares_fit(lambda x: x, [0.5], [[0.0, 1.0]], method="lm")
    with pytest.raises(ValueError, match="lo < hi"):
        least_squares_fit(lambda x: x, [0.5], [[1.0, 1.0]])


def test_trf_is_scipys_least_squares_bit_for_bit() -> None:
    """The callers' numbers stayed the same when they moved here: raw coordinates are scipy's own call."""
    from scipy.optimize import least_squares

    t = np.linspace(0.0, 3.0, 50)
    y = 1.5 * np.exp(-0.8 * t) + 0.2 * np.sin(3.0 * t)

    def fun(p: np.ndarray) -> np.ndarray:
        return p[0] * np.exp(-p[1] * t) + p[2] * np.sin(3.0 * t) - y

    B = np.array([[0.0, 5.0], [0.0, 3.0], [-1.0, 1.0]])
    x0 = np.array([1.0, 0.3, 0.0])
    want = least_squares(fun, x0, bounds=(B[:, 0], B[:, 1]), x_scale="jac", max_nfev=50, ftol=1e-10, xtol=1e-10)
    got = least_squares_fit(fun, x0, B, x_scale="jac", max_nfev=50, ftol=1e-10, xtol=1e-10, gtol=1e-8,
                            interior=1e-6)
    assert np.array_equal(got.x, want.x)
    assert got.cost == 2 * want.cost
    assert got.nfev == want.nfev and got.status == want.status
