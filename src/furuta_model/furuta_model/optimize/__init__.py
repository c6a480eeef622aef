"""Grey Wolf Optimizer (GWO) and the Fractional-Order GWO (FOGWO) of the paper, ask/tell + minimize.

Quick use::

    from furuta_model.optimize import minimize
    res = minimize(cost, bounds, method="fogwo", population=25, iterations=60, rng=0)
    res.x, res.fun, res.history_fun, res.iterations_to_converge

``cost(X)`` takes the whole population ``X`` of shape ``(n_pop, d)`` and returns ``(n_pop,)`` costs
(for the Furuta problem: ``lambda P: hybrid.batch_cost(P, ...).sum(axis=1)`` as a picklable object).
A node runs one generation per tick with the ask/tell classes::

    opt = FOGWO(bounds, population=25, iterations=60, rng=0)
    X = opt.ask(); opt.tell(cost(X)); opt.result()   # progress so far

Definitions
-----------
GWO (Mirjalili et al. 2014): the leaders alpha, beta, delta are the three best distinct points
evaluated so far (an archive, never the current population alone); ``a_t = 2 (1 - t/T)``; fresh A and
C per leader, wolf and dimension; each wolf moves to the mean of its three leader-guided moves; the
bounds are repaired by clipping, reflection or random re-initialisation of the violating coordinates;
no greedy per-wolf acceptance.

FOGWO (paper Eq. 15-22), see :class:`FOGWO`. ``variant="default"`` is the translation-invariant
reading (positive GL memory weights ``|g_{k+1}|``, a convex fractional moving average of positions
plus fractional momentum, in ``[0, 1]^d`` coordinates); ``variant="literal"`` (``method=
"fogwo-literal"``) takes Eq. 18-20 as printed.

Why the default is the default
------------------------------
Eq. 19's weights 1, -alpha, -alpha(1-alpha)/2, ... sum to 0.059 at L = 6, alpha = 0.8, so the
literal X_frac is about 0.06 X and Eq. 15 becomes X(t+1) ~ 0.4 X_GWO + 0.02 X + 0.3 V: every wolf is
pulled toward the coordinate origin by ~0.42 per step, and the optimum is not a fixed point. The
measurement (``./run python scripts/bench_gwo_mirjalili.py --ridge``; MEASURED_PLACEHOLDER)

"Iterations to converge" is defined once, in :func:`iterations_to_converge`.
"""
from __future__ import annotations

from . import benchmarks
from ._gwo import (
    FOGWO, GWO, METHODS, REPAIRS, VARIANTS, OptimizeResult, as_bounds, iterations_to_converge,
    make_optimizer, minimize,
)

__all__ = [
    "GWO", "FOGWO", "OptimizeResult", "minimize", "make_optimizer", "iterations_to_converge",
    "as_bounds", "METHODS", "REPAIRS", "VARIANTS", "benchmarks",
]
