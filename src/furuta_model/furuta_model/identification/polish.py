"""The least-squares polish (:func:`polish`: the one fitter, :func:`furuta_model.optimize.lsq.
least_squares_fit`, trf in normalised coordinates on the weighted residual vector with a grouped
batched Jacobian) and the finite-difference Jacobian (:func:`jacobian`).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..optimize.lsq import LsqResult, batched_differences, bound_hits, least_squares_fit
from .objective import Objective
from .results import PolishResult


def _lsq(objective: Objective, v0: NDArray[np.float64], max_nfev: int) -> LsqResult:
    """One trf fit of ``objective`` from ``v0`` in normalised coordinates, never worse than the start."""
    return least_squares_fit(None, v0, objective.bounds, batch=objective.residuals, normalise=True,
                             jac="batched", groups=_jacobian_groups(objective), fd_step=1e-7, x_scale="jac",
                             max_nfev=max_nfev, ftol=1e-8, xtol=1e-8, gtol=1e-8, interior=1e-12,
                             never_worse=True, single_thread=True)



def jacobian(objective: Objective, v: ArrayLike, h: float = 1e-6) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals at ``v`` and their Jacobian ``d r / d v`` (forward differences)."""
    b = objective.bounds
    lo, span = b[:, 0], b[:, 1] - b[:, 0]
    v = np.asarray(v, dtype=np.float64).ravel()
    z = (v - lo) / span
    r0 = objective.residuals(v[None, :])[0]
    Jz = batched_differences(objective.residuals, z, r0, lambda Z: lo + Z * span, h, _jacobian_groups(objective))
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
    """Least-squares polish of ``objective`` from ``v0`` (``least_squares_fit``: scipy's trf, bounds).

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
        v = _lsq(sub, v, max_nfev).x
        extra += sub.nsets
    res = _lsq(objective, v, max_nfev)
    x, f = res.x, res.cost
    r0 = objective.residuals(v0[None, :])[0]
    f0 = float(r0 @ r0)
    if not f <= f0:
        x, f = v0, f0
    names = objective.names
    active = tuple(names[i] for i in bound_hits(x, b, 1e-9) if i < len(names))
    return PolishResult(x=x, fun=f, x_start=v0, fun_start=f0, nfev=res.nfev, njev=res.njev,
                        evaluations=objective.nsets - n0 + extra, status=res.status,
                        message=res.message, success=res.success, active_bounds=active)
