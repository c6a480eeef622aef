"""The least-squares polish (:func:`polish`, ``scipy.optimize.least_squares`` on the weighted
residual vector, bounds respected) and the finite-difference Jacobian (:func:`jacobian`).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from .objective import Objective
from .results import PolishResult


def _lsq(objective: Objective, v0: NDArray[np.float64], max_nfev: int) -> tuple[NDArray[np.float64], float, float, Any]:
    from scipy.optimize import least_squares

    b = objective.bounds
    lo, span = b[:, 0], b[:, 1] - b[:, 0]
    z0 = np.clip((np.clip(v0, b[:, 0], b[:, 1]) - lo) / span, 1e-12, 1 - 1e-12)
    cache: dict[str, Any] = {"z": None, "r": None}

    def fun(z: NDArray[np.float64]) -> NDArray[np.float64]:
        if cache["z"] is not None and np.array_equal(z, cache["z"]):
            return cache["r"]
        r = objective.residuals(lo + z * span)[0]
        cache["z"], cache["r"] = z.copy(), r
        return r

    groups = _jacobian_groups(objective)

    def jac(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return _fd_jacobian_z(objective, z, lo, span, fun(z), 1e-7, groups)

    r_start = fun(z0)
    f_start = float(r_start @ r_start)
    # The trust-region steps factor a tall (samples x parameters) Jacobian. Multi-threaded OpenBLAS
    # on a loaded 2-core machine spins instead of working (measured: a 147,500 x 20 Gram matrix 9.8 s
    # threaded at load 10, 0.01 s on one thread); the heavy work here is the compiled simulation.
    with threadpool_limits(limits=1, user_api="blas"):
        res = least_squares(fun, z0, jac=jac, bounds=(0.0, 1.0), method="trf", x_scale="jac",
                            max_nfev=max_nfev, ftol=1e-8, xtol=1e-8, gtol=1e-8)
    r = fun(res.x)
    f = float(r @ r)
    if not f <= f_start:  # never return worse than the start
        return lo + z0 * span, f_start, f_start, res
    return lo + res.x * span, f, f_start, res



def _fd_jacobian_z(objective: Objective, z: NDArray[np.float64], lo: NDArray[np.float64], span: NDArray[np.float64],
                   r0: NDArray[np.float64], h: float, groups: list[tuple[list[int], list[Any]]]) -> NDArray[np.float64]:
    """Forward-difference Jacobian in normalised coordinates ``v = lo + z span``.

    One perturbed set per group of columns that touch disjoint residuals (an experiment's initial
    state moves only that experiment's samples), all in one batched call.
    """
    steps = np.where(z + h <= 1.0, h, -h)
    Z = np.repeat(z[None, :], len(groups), axis=0)
    for g, (cols, _) in enumerate(groups):
        Z[g, cols] += steps[cols]
    R = objective.residuals(lo + Z * span) - r0[None, :]
    J = np.zeros((r0.size, z.size))
    for g, (cols, rows) in enumerate(groups):
        for c, rr in zip(cols, rows):
            J[rr, c] = R[g, rr] / steps[c]
    return J



def jacobian(objective: Objective, v: ArrayLike, h: float = 1e-6) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals at ``v`` and their Jacobian ``d r / d v`` (forward differences)."""
    b = objective.bounds
    lo, span = b[:, 0], b[:, 1] - b[:, 0]
    v = np.asarray(v, dtype=np.float64).ravel()
    z = (v - lo) / span
    r0 = objective.residuals(v[None, :])[0]
    Jz = _fd_jacobian_z(objective, z, lo, span, r0, h, _jacobian_groups(objective))
    return r0, Jz / span[None, :]



def _jacobian_groups(objective: Objective) -> list[tuple[list[int], list[Any]]]:
    """Columns of ``v`` that can be perturbed together, each with the residual rows it moves.

    A structure parameter moves every residual (its own group); the initial-state entry of one
    state moves only its experiment's residuals, so that state's entries of all experiments share a
    group (a Curtis-Powell-Reid colouring of the block-diagonal nuisance Jacobian).
    """
    every = slice(None)
    d = 0 if objective.p_fixed is not None else objective.d
    groups: list[tuple[list[int], list[Any]]] = [([j], [every]) for j in range(d)]
    q = int(objective.x0_idx.size)
    if not q:
        return groups
    m = np.asarray(objective.data.n_counted, dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(m)])
    tot = int(off[-1])
    rows = [np.concatenate([np.arange(off[e], off[e + 1]), tot + np.arange(off[e], off[e + 1])])
            for e in range(m.size)]
    for s in range(q):
        groups.append(([d + e * q + s for e in range(m.size)], rows))
    return groups



def polish(objective: Objective, v0: ArrayLike, *, max_nfev: int = 100,
           horizons: Sequence[float] = (1.5, 5.0)) -> PolishResult:
    """Least-squares polish of ``objective`` from ``v0`` (``scipy.optimize.least_squares``, trf, bounds).

    Works in normalised ``[0, 1]`` coordinates with a batched forward-difference Jacobian (all
    ``dim`` perturbed sets in one structure call). Output error over long records is very
    nonlinear far from the optimum (a wrong pendulum frequency slips whole periods), so the polish
    first fits the leading ``horizons`` seconds of every experiment (after the transient) and then
    the whole records, each stage from the previous one; the short stages are cheap.
    """
    v0 = np.asarray(v0, dtype=np.float64).ravel()
    b = objective.bounds
    v = np.clip(v0, b[:, 0], b[:, 1])
    n0 = objective.nsets
    extra = 0
    data = objective.data
    nmax = int(data.lengths.max())
    for h in horizons:
        n_h = int(data.start.max()) + int(round(h / data.ts))
        if n_h >= 0.6 * nmax:
            continue
        sub = objective.on(data.truncate(n_h))
        v, _, _, _ = _lsq(sub, v, max_nfev)
        extra += sub.nsets
    x, f, _, res = _lsq(objective, v, max_nfev)
    r0 = objective.residuals(v0[None, :])[0]
    f0 = float(r0 @ r0)
    if not f <= f0:
        x, f = v0, f0
    names = objective.names
    zz = (x - b[:, 0]) / (b[:, 1] - b[:, 0])
    active = tuple(names[i] for i in np.flatnonzero((zz <= 1e-9) | (zz >= 1 - 1e-9)) if i < len(names))
    return PolishResult(x=x, fun=f, x_start=v0, fun_start=f0, nfev=int(res.nfev), njev=int(res.njev or 0),
                        evaluations=objective.nsets - n0 + extra, status=int(res.status),
                        message=str(res.message), success=bool(res.status > 0), active_bounds=active)
