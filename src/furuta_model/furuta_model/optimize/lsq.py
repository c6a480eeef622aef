"""The one bounded least-squares fitter (:func:`least_squares_fit`, :class:`LsqResult`).

Every local fit of the project runs through here: the identification's polish
(:func:`furuta_model.identification.polish`), the protocols' fits (:func:`furuta_model.protocols.fit`,
:func:`~furuta_model.protocols.fit_per_run`), the discovery's free-run fit
(:func:`furuta_model.discrepancy.fit_structure`) and its multiple-shooting fit
(:func:`furuta_model.discrepancy.fit_shooting`).

Two methods:

``"trf"``
    ``scipy.optimize.least_squares`` (trust-region reflective, bounds respected), in the caller's
    coordinates or, with ``normalise=True``, in ``z = (x - lo) / (hi - lo)`` on ``[0, 1]``.
``"lm"``
    Levenberg-Marquardt on the normal equations (``d x d``) in normalised coordinates, with an active
    set for parameters on a bound; a forward-difference Jacobian and three trial damping values per
    iteration, each batch of points evaluated in one ``batch`` call. Made for residuals whose cost is
    one compiled simulation per point, where evaluating ``d + 3`` points at once costs little more
    than one (the discovery's free-run fit).

Jacobians (``jac``): ``"2-point"`` (scipy's forward differences, one point a call, optionally with
``jac_sparsity``), ``"batched"`` (forward differences with step ``fd_step`` in the solver's
coordinates, all perturbed points in one ``batch`` call; with ``groups`` several columns that move
disjoint residual rows share one point, a Curtis-Powell-Reid colouring), or a callable returning the
analytic ``d r / d x`` in the caller's coordinates.

The residuals of the last point are remembered, so a Jacobian callback and the final cost do not
evaluate the same point twice.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LsqResult", "least_squares_fit", "bound_hits", "METHODS", "JACOBIANS"]

#: Methods of :func:`least_squares_fit`.
METHODS = ("trf", "lm")
#: Named Jacobian options of :func:`least_squares_fit` (besides a callable).
JACOBIANS = ("2-point", "batched")

Residuals = Callable[[NDArray[np.float64]], NDArray[np.float64]]
#: Column groups of a batched Jacobian: ``(columns, residual rows each column moves)``.
Groups = Sequence[tuple[Sequence[int], Sequence[Any]]]


@dataclass(frozen=True)
class LsqResult:
    """Result of :func:`least_squares_fit` (scipy's field names where they fit).

    Attributes
    ----------
    x : ndarray, shape (d,)
        The estimate, in the caller's coordinates.
    cost : float
        ``sum(fun**2)`` at ``x`` (not scipy's half of it).
    fun : ndarray, shape (m,)
        Residuals at ``x``.
    nfev : int
        Residual evaluations counted by the solver (``"lm"``: points evaluated, Jacobian points
        included; ``"trf"``: scipy's count, Jacobian points excluded).
    njev : int
        Jacobian evaluations.
    status : int
        Solver status (scipy's codes for ``"trf"``; ``"lm"``: 2 relative cost change below ``ftol``,
        0 iteration budget used, 1 no trial step lowers the cost any more (damping past 1e6)).
    success : bool
        ``status > 0``.
    message : str
        Why the solver stopped.
    x_start, cost_start : ndarray, float
        The start actually used (clipped into the bounds) and its cost.
    bounds : ndarray, shape (d, 2)
        The bounds of the fit.
    bound_hits : tuple of int
        Indices of estimates within ``bound_rel`` of their range from a bound.
    method : str
        ``"trf"`` or ``"lm"``.
    reverted : bool
        ``never_worse`` returned the start because the solver ended at a higher cost.
    """

    x: NDArray[np.float64]
    cost: float
    fun: NDArray[np.float64]
    nfev: int
    njev: int
    status: int
    success: bool
    message: str
    x_start: NDArray[np.float64]
    cost_start: float
    bounds: NDArray[np.float64]
    bound_hits: tuple[int, ...]
    method: str
    reverted: bool = False
    #: Jacobian in the solver's coordinates (dense or scipy sparse) and the column scale to the caller's.
    jac_solver: Any = field(default=None, repr=False)
    col_scale: NDArray[np.float64] | None = field(default=None, repr=False)

    @property
    def jac(self) -> Any:
        """The final Jacobian ``d fun / d x`` in the caller's coordinates (None if none was formed)."""
        if self.jac_solver is None or self.col_scale is None:
            return self.jac_solver
        J = self.jac_solver.toarray() if hasattr(self.jac_solver, "toarray") else self.jac_solver
        return np.asarray(J) / self.col_scale[None, :]

    @cached_property
    def std_errors(self) -> NDArray[np.float64]:
        """Gauss-Newton standard errors of ``x``: ``sqrt(diag((J'J)^+) cost / (m - d))``.

        One pooled residual variance (weight the residuals per channel before fitting where the
        channels differ); the pseudo-inverse of the column-scaled normal matrix, so a parameter the
        data do not determine gets ``inf``. NaN where no finite Jacobian exists.
        """
        J = self.jac
        if J is None:
            return np.full(self.x.size, np.nan)
        J = np.asarray(J.toarray() if hasattr(J, "toarray") else J, dtype=np.float64)
        m, p = J.shape
        if not np.all(np.isfinite(J)) or not np.isfinite(self.cost) or m <= p:
            return np.full(self.x.size, np.nan)
        scale = np.sqrt(np.sum(J ** 2, axis=0))
        scale = np.where(scale > 0, scale, 1.0)
        with _one_blas_thread(True):
            _, sv, Vt = np.linalg.svd(J / scale, full_matrices=False)
        tol = sv[0] * max(m, p) * np.finfo(float).eps if sv.size else 0.0
        inv2 = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0) ** 2, np.inf)
        var = np.sum(Vt ** 2 * inv2[:, None], axis=0) / scale ** 2
        var = np.where(np.isnan(var), np.inf, var)
        return np.sqrt(var * self.cost / max(m - p, 1))


def bound_hits(x: ArrayLike, bounds: ArrayLike, rel: float = 1e-3) -> tuple[int, ...]:
    """Indices of ``x`` within ``rel`` of the range ``hi - lo`` from a bound."""
    x = np.asarray(x, dtype=np.float64)
    b = np.asarray(bounds, dtype=np.float64)
    tol = rel * (b[:, 1] - b[:, 0])
    return tuple(int(i) for i in np.flatnonzero((x <= b[:, 0] + tol) | (x >= b[:, 1] - tol)))


@contextlib.contextmanager
def _one_blas_thread(on: bool) -> Iterator[None]:
    # The trust-region steps factor a tall (samples x parameters) Jacobian. Multi-threaded OpenBLAS
    # on a loaded 2-core machine spins instead of working (measured: a 147,500 x 20 Gram matrix 9.8 s
    # threaded at load 10, 0.01 s on one thread) when the heavy work is a compiled simulation.
    if not on:
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


class _Cached:
    """``fun`` remembering its last point (a Jacobian callback asks for the residuals at x again)."""

    def __init__(self, fun: Residuals) -> None:
        self.fun = fun
        self.z: NDArray[np.float64] | None = None
        self.r: NDArray[np.float64] | None = None

    def __call__(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.z is not None and np.array_equal(z, self.z):
            return self.r  # type: ignore[return-value]
        r = self.fun(z)
        self.z, self.r = z.copy(), r
        return r


def batched_differences(batch: Residuals, z: NDArray[np.float64], r0: NDArray[np.float64],
                        to_x: Callable[[NDArray[np.float64]], NDArray[np.float64]], h: float,
                        groups: Groups | None = None, upper: NDArray[np.float64] | float = 1.0
                        ) -> NDArray[np.float64]:
    """Forward-difference Jacobian ``d r / d z``, every perturbed point in one ``batch(to_x(Z))`` call.

    The step is ``+h``, or ``-h`` where ``z + h`` passes ``upper``. ``groups`` (default: one column
    each, moving every row) lets columns that move disjoint rows share one perturbed point.
    """
    if groups is None:
        every = slice(None)
        groups = [([j], [every]) for j in range(z.size)]
    steps = np.where(z + h <= upper, h, -h)
    Z = np.repeat(z[None, :], len(groups), axis=0)
    for g, (cols, _) in enumerate(groups):
        Z[g, list(cols)] += steps[list(cols)]
    R = batch(to_x(Z)) - r0[None, :]
    J = np.zeros((r0.size, z.size))
    for g, (cols, rows) in enumerate(groups):
        for c, rr in zip(cols, rows):
            J[rr, c] = R[g, rr] / steps[c]
    return J


def least_squares_fit(fun: Residuals | None, x0: ArrayLike, bounds: ArrayLike, *,
                      batch: Residuals | None = None, method: str = "trf", normalise: bool = False,
                      jac: str | Callable[[NDArray[np.float64]], Any] = "2-point",
                      groups: Groups | None = None, fd_step: float = 1e-7, jac_sparsity: Any = None,
                      x_scale: Any = "jac", max_nfev: int = 100, ftol: float = 1e-8, xtol: float = 1e-8,
                      gtol: float = 1e-8, interior: float = 0.0, never_worse: bool = False,
                      single_thread: bool = False, bound_rel: float = 1e-3) -> LsqResult:
    """Bounded least squares ``min sum(fun(x)**2)``, ``lo <= x <= hi``.

    Parameters
    ----------
    fun : callable or None
        ``fun(x) -> r``: residuals ``(m,)`` of one point ``(d,)`` in the caller's coordinates
        (None: ``batch(x[None])[0]``).
    x0 : array_like, shape (d,)
        Start; clipped into the bounds, ``interior`` of the range away from them.
    bounds : array_like, shape (d, 2)
        ``(lo, hi)`` per parameter, ``lo < hi``.
    batch : callable, optional
        ``batch(X) -> R``: residuals ``(n, m)`` of ``n`` points ``(n, d)`` in one call (needed by
        ``method="lm"`` and ``jac="batched"``).
    method : {"trf", "lm"}
        See the module docstring. ``"lm"`` always works in normalised coordinates; its ``max_nfev``
        counts iterations (each evaluates ``d + 3`` points), its ``ftol`` is the relative cost change
        that stops it.
    normalise : bool
        ``"trf"`` in ``z = (x - lo) / (hi - lo)`` on ``[0, 1]`` (``x_scale``, ``fd_step``, ``interior``
        and the Jacobian then refer to ``z``).
    jac : {"2-point", "batched"} or callable
        See the module docstring; a callable returns ``d r / d x`` in the caller's coordinates.
    groups : sequence of (columns, rows), optional
        Column groups of ``jac="batched"``.
    fd_step : float
        Forward-difference step of ``jac="batched"`` and ``"lm"``, in the solver's coordinates.
    jac_sparsity, x_scale, max_nfev, ftol, xtol, gtol
        ``scipy.optimize.least_squares``'s (``"trf"``).
    interior : float
        Fraction of the range the start is kept away from a bound (scipy's trf needs a strictly
        interior start: 1e-6 raw, 1e-12 normalised are the callers' choices).
    never_worse : bool
        Return the start if the solver ends at a higher cost.
    single_thread : bool
        One BLAS thread during the solve (see ``_one_blas_thread``).
    bound_rel : float
        Tolerance of :attr:`LsqResult.bound_hits`, a fraction of the range.

    Returns
    -------
    LsqResult
    """
    b = np.asarray(bounds, dtype=np.float64).reshape(-1, 2)
    lo, hi = b[:, 0], b[:, 1]
    span = hi - lo
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not np.all(span > 0):
        raise ValueError(f"every bound needs lo < hi, got {b.tolist()}")
    if fun is None:
        if batch is None:
            raise ValueError("give fun or batch")
        fun = _first_row(batch)
    if (method == "lm" or jac == "batched") and batch is None:
        raise ValueError(f"method={method!r} with jac={jac!r} needs batch (the residuals of many points)")
    x0 = np.asarray(x0, dtype=np.float64).ravel()
    if method == "lm":
        return _lm(batch, x0, b, fd_step, max_nfev, ftol, bound_rel)  # type: ignore[arg-type]
    if normalise:
        z0 = np.clip((x0 - lo) / span, interior, 1 - interior)
        cf = _Cached(lambda z: fun(lo + z * span))  # type: ignore[misc]
        to_x: Callable[[NDArray[np.float64]], NDArray[np.float64]] = lambda z: lo + z * span
        sb: tuple[Any, Any] = (0.0, 1.0)
        upper: Any = 1.0
    else:
        z0 = np.clip(x0, lo + interior * span, hi - interior * span)
        cf = _Cached(fun)
        to_x = lambda z: z  # noqa: E731
        sb = (lo, hi)
        upper = hi
    jz = _solver_jac(jac, cf, batch, to_x, fd_step, groups, upper, span if normalise else None)
    return _trf(cf, z0, sb, jz, jac_sparsity, x_scale, max_nfev, ftol, xtol, gtol, to_x, b, never_worse,
                single_thread, bound_rel, span if normalise else None)


def _first_row(batch: Residuals) -> Residuals:
    return lambda x: batch(x[None, :])[0]


def _solver_jac(jac: Any, cf: _Cached, batch: Residuals | None, to_x: Callable[..., Any], h: float,
                groups: Groups | None, upper: Any, span: NDArray[np.float64] | None) -> Any:
    if jac == "2-point":
        return "2-point"
    if jac == "batched":
        return lambda z: batched_differences(batch, z, cf(z), to_x, h, groups, upper)  # type: ignore[arg-type]
    if callable(jac):
        if span is None:
            return jac
        return lambda z: np.asarray(jac(to_x(z))) * span[None, :]
    raise ValueError(f"jac must be one of {JACOBIANS} or a callable, got {jac!r}")


def _trf(cf: _Cached, z0: NDArray[np.float64], sb: tuple[Any, Any], jz: Any, jac_sparsity: Any, x_scale: Any,
         max_nfev: int, ftol: float, xtol: float, gtol: float, to_x: Callable[..., Any], b: NDArray[np.float64],
         never_worse: bool, single_thread: bool, bound_rel: float,
         span: NDArray[np.float64] | None) -> LsqResult:
    from scipy.optimize import least_squares

    r_start = cf(z0)
    f_start = float(r_start @ r_start)
    kw: dict[str, Any] = {} if jac_sparsity is None else {"jac_sparsity": jac_sparsity}
    with _one_blas_thread(single_thread):
        res = least_squares(cf, z0, jac=jz, bounds=sb, method="trf", x_scale=x_scale, max_nfev=max_nfev,
                            ftol=ftol, xtol=xtol, gtol=gtol, **kw)
    r = cf(res.x)
    f = float(r @ r)
    x_start = to_x(z0)
    reverted = never_worse and not f <= f_start
    x = x_start if reverted else to_x(res.x)
    return LsqResult(x=x, cost=f_start if reverted else f, fun=r_start if reverted else r, nfev=int(res.nfev),
                     njev=int(res.njev or 0), status=int(res.status), success=bool(res.status > 0),
                     message=str(res.message), x_start=x_start, cost_start=f_start, bounds=b,
                     bound_hits=bound_hits(x, b, bound_rel), method="trf", reverted=bool(reverted),
                     jac_solver=res.jac, col_scale=span)


def _lm_step(H: NDArray[np.float64], g: NDArray[np.float64], dg: NDArray[np.float64], z: NDArray[np.float64],
             lm: float) -> NDArray[np.float64]:
    """One damped step from ``z``, parameters pushing against a bound held there (at most 3 rounds)."""
    d = z.size
    free = np.ones(d, dtype=bool)
    for _k in range(3):
        dz = np.zeros(d)
        A = H[np.ix_(free, free)] + lm * np.diag(dg[free])
        try:
            dz[free] = np.linalg.solve(A, -g[free])
        except np.linalg.LinAlgError:
            dz[free] = -g[free] / (dg[free] * (1 + lm))
        out = ((z <= 0.0) & (dz < 0)) | ((z >= 1.0) & (dz > 0))
        if not (out & free).any():
            break
        free &= ~out
    return np.clip(z + dz, 0.0, 1.0)


def _lm(batch: Residuals, x0: NDArray[np.float64], b: NDArray[np.float64], hz: float, max_iter: int,
        ftol: float, bound_rel: float) -> LsqResult:
    """Levenberg-Marquardt in ``[0, 1]`` coordinates (see the module docstring)."""
    lo, hi = b[:, 0], b[:, 1]
    span = hi - lo
    d = lo.size
    z = np.clip((x0 - lo) / span, 0.0, 1.0)
    r = batch((lo + z * span)[None, :])[0]
    f = float(r @ r)
    z_start, r_start, f_start = z, r, f
    lam = 1e-4
    nfev, njev, status, message = 1, 0, 0, "iteration budget used"
    J = None
    for _ in range(int(max_iter)):
        steps = np.where(z + hz <= 1.0, hz, -hz)
        Z = np.repeat(z[None, :], d, axis=0)
        Z[np.arange(d), np.arange(d)] += steps
        R = batch(lo + Z * span)
        J = ((R - r[None, :]) / steps[:, None]).T
        nfev += d
        njev += 1
        H = J.T @ J
        g = J.T @ r
        dg = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H))), 1e-300))
        lams = lam * np.array([0.1, 1.0, 10.0])
        Zt = np.array([_lm_step(H, g, dg, z, lm) for lm in lams])
        Rt = batch(lo + Zt * span)
        nfev += len(lams)
        ft = np.einsum("ij,ij->i", Rt, Rt)
        i = int(np.argmin(ft))
        if ft[i] < f:
            rel = (f - ft[i]) / f
            z, r, f = Zt[i], Rt[i], float(ft[i])
            lam = max(lams[i] / 3.0, 1e-9)
            if rel < ftol:
                status, message = 2, f"relative cost change {rel:.3g} below ftol"
                break
        else:
            lam *= 100.0
            if lam > 1e6:
                status, message = 1, "no trial step lowers the cost (damping past 1e6)"
                break
    x = lo + z * span
    return LsqResult(x=x, cost=f, fun=r, nfev=nfev, njev=njev, status=status, success=status > 0,
                     message=message, x_start=lo + z_start * span, cost_start=f_start, bounds=b,
                     bound_hits=bound_hits(x, b, bound_rel), method="lm", jac_solver=J, col_scale=span)
