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
pulled toward the coordinate origin by a factor of about 0.7 per step even when it and all leaders
sit on the optimum (tested), so the optimum is not a fixed point and the result depends on where
zero is. The default reading uses positive weights (a convex moving average plus momentum) and works
in [0, 1]^d, so shifting the problem and its box together gives the same run (tested; the literal
form fails that test).

Measured with ``./run python scripts/bench_gwo_mirjalili.py --ridge --furuta`` (median final best
cost over seeds 0-9 at 25 wolves x 60 iterations; the Furuta row over seeds 0-4; the F1 row over
30 runs at 30 x 500):

=====================================  ==========  ===========  ========  ==============
problem                                GWO         GWO [0,1]    FOGWO     FOGWO literal
=====================================  ==========  ===========  ========  ==============
6-D rotated ridge (cond 1e4), shifted  335         458          104       3039
same ridge, minimiser at the origin    11.9        306          88.5      2.4e-6
6-D sphere, shifted                    2.7e-3      7.4e-2       1.1e-2    47
Furuta Eq. 13, 5 generated exps [#]_   7.9e3       1.1e3        473       3.6e4
30-D F1 sphere, 30 x 500 (30 runs)     1.5e-31     2.3          1.2       1.3e-105
=====================================  ==========  ===========  ========  ==============

.. [#] Eq. 13 on the 5 training experiments of :func:`furuta_model.generate.generate_paper_experiments`
   (seed 0, quantised encoder, paper parameters, M = 50; J(truth) = 0.22), no polish; generator as
   of commit 3451a12 (an earlier generator with long energy pumping gave 1.9e4 / 2.1e4 / 1.8e4 /
   8.0e4: the same order, less separated).

So the literal form is excellent exactly when the optimum is at the origin (F1; the centred ridge)
and useless elsewhere (30x-4000x worse than the default on the shifted problems, 76x on the Furuta
cost, where its best cost stops improving after 1-5 iterations); the default is the one that
optimises where the optimum actually is. Against classical GWO the default is 3x better on the
shifted ridge and 17x better on the Furuta cost at the paper's budget, but neither converges there
(J(truth) = 0.22): a least-squares polish from the best wolf is what reaches the truth (see
:mod:`furuta_model.identification`). The coordinate frame matters
through GWO's ``C X_p`` term, which pulls toward the origin: that helps on F1/F5/F7 and the centred
ridge (their optimum is the origin) and hurts on the Furuta box (7.9e3 in the caller's coordinates,
where ``a`` lies in [-60, -0.5], against 1.1e3 in [0, 1]). In the same [0, 1] frame ("GWO [0,1]")
FOGWO beats GWO on every problem above (also on F5 and F7: medians 203 vs 4260, 0.021 vs 0.031), so
the fractional memory itself helps. Five or ten seeds only: read these as orders of magnitude.

Mirjalili et al. 2014, Table 4 (30-D, 30 wolves, 500 iterations, 30 runs; mean of the final best):
F5 27.06 (paper 26.81) and F7 2.29e-3 (paper 2.21e-3) match. F1 gives 3.9e-31 against the paper's
6.59e-28: the published figure comes from the reference MATLAB code's leader update, which never
demotes an old alpha to beta (beta/delta are then often worse than the true 2nd/3rd best, which
slows convergence); ``GWO(leader_rule="reference-code")`` reproduces 1.4e-27. The definition
(best-so-far archive) is the default; the test suite checks both.

"Iterations to converge" is defined once, in :func:`iterations_to_converge`.

Every local (least-squares) fit of the project is :func:`lsq.least_squares_fit` (see :mod:`.lsq`).
"""
from __future__ import annotations

from . import benchmarks, lsq
from ._gwo import (
    FOGWO, GWO, METHODS, REPAIRS, VARIANTS, OptimizeResult, as_bounds, iterations_to_converge,
    make_optimizer, minimize,
)
from .lsq import LsqResult, least_squares_fit

__all__ = [
    "GWO", "FOGWO", "OptimizeResult", "minimize", "make_optimizer", "iterations_to_converge",
    "as_bounds", "METHODS", "REPAIRS", "VARIANTS", "benchmarks", "lsq", "least_squares_fit", "LsqResult",
]
