"""Fitting any protocol object: the global search (:func:`search`: FOGWO, GWO, DE), bounded least
squares (:func:`fit`, :func:`fit_per_run`), bound warnings, and the per-run scores of a fitted
protocol (:func:`evaluate`).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment
from ..metrics import DEFAULT_TRANSIENT, fit_percent, rmse
from ..optimize.lsq import LsqResult, bound_hits, least_squares_fit
from .physical import _Physical
from .signals import _experiments


@dataclass(frozen=True)
class ProtocolFit:
    """Least-squares fit of a protocol structure.

    Attributes
    ----------
    x : ndarray
        Free parameters in ``param_names`` order.
    params : dict
        The same, named.
    fun : float
        Final cost ``sum(residuals^2)``.
    nfev : int
        Residual evaluations.
    success : bool
    message : str
    warnings : tuple of str
        One per estimate that ended on (within 0.1 % of the range) a bound.
    structure : dict
        ``structure.describe()``.
    """

    x: NDArray[np.float64]
    params: dict[str, float]
    fun: float
    nfev: int
    success: bool
    message: str
    warnings: tuple[str, ...] = ()
    structure: dict[str, Any] = field(default_factory=dict)
    per_run: dict[str, dict[str, float]] = field(default_factory=dict)
    #: Standard errors and correlations from the final Jacobian (``Uncertainty.as_dict()``; empty if none).
    uncertainty: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"params": self.params, "fun": self.fun, "nfev": self.nfev, "success": self.success,
                "message": self.message, "warnings": list(self.warnings), "structure": self.structure,
                "per_run": self.per_run, "uncertainty": self.uncertainty}



def _fit_uncertainty(sol: LsqResult, names: Sequence[str], d: int) -> dict[str, Any]:
    """Jacobian standard errors of a least-squares solution (one pooled residual variance: the
    protocols' residuals are already weighted per channel). The first ``d`` columns are reported."""
    from ..uncertainty import from_jacobian

    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac, dtype=np.float64)
    r = np.asarray(sol.fun, dtype=np.float64)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(r))) or J.shape[0] <= J.shape[1]:
        return {}
    u = from_jacobian(J, r, np.zeros(r.size, dtype=np.int64), tuple(names), np.asarray(sol.x[:d]), d)
    return u.as_dict()



def bound_warnings(names: Sequence[str], x: ArrayLike, bounds: ArrayLike, rel: float = 1e-3) -> tuple[str, ...]:
    """Messages for estimates within ``rel`` of the range from a bound (a bound that may be wrong)."""
    k = len(names)
    x = np.asarray(x, dtype=np.float64)[:k]
    b = np.asarray(bounds, dtype=np.float64)[:k]
    out = []
    for i in bound_hits(x, b, rel):  # the fitter's rule: within rel of the range from a bound
        n, v, (lo, hi) = names[i], x[i], b[i]
        side, at = ("lower", lo) if v <= lo + rel * (hi - lo) else ("upper", hi)
        out.append(f"{n} = {v:.6g} ended on its {side} bound {at:g}: widen the bound or switch the effect off")
    return tuple(out)



def fit(structure: Any, data: Any, x_init: ArrayLike | None = None, *, max_nfev: int = 200,
        ftol: float = 1e-10) -> ProtocolFit:
    """Fit a protocol object by bounded least squares (the one fitter, ``least_squares_fit``: trf).

    Parameters
    ----------
    structure : protocol object
        Any protocol over a structure of the family that gives ``residuals(x, data)``, ``x_init()``
        and ``describe()``: :class:`ClosedLoop`, :class:`ShootingPendulum`, :class:`ShootingServo`,
        :class:`FreeRun` (either scheme), :class:`~furuta_model.structure.MultipleShooting` over one.
    data : sequence of Experiment or PreparedData
        Training experiments.
    x_init : array_like, optional
        Start (default ``structure.x_init()``: the structure's start values, physics-based for the
        physical structure, the paper's for the GL family).
    max_nfev : int
        Residual evaluation budget.

    Returns
    -------
    ProtocolFit
        With a warning per estimate that ended on a bound (also issued as a ``UserWarning``).
    """
    x0 = structure.x_init() if x_init is None else np.asarray(x_init, dtype=np.float64).ravel()
    # trf needs a strictly interior start: interior=1e-6 of the range
    sol = least_squares_fit(lambda x: structure.residuals(x, data), x0, structure.bounds, x_scale="jac",
                            max_nfev=max_nfev, ftol=ftol, xtol=1e-10, gtol=1e-8, interior=1e-6)
    warns = bound_warnings(structure.param_names, sol.x, structure.bounds)
    for w in warns:
        warnings.warn(f"{structure.name}: {w}", UserWarning, stacklevel=2)
    return ProtocolFit(sol.x, structure.to_dict(sol.x), sol.cost, sol.nfev, sol.success,
                       sol.message, warns, structure.describe(),
                       uncertainty=_fit_uncertainty(sol, structure.param_names, len(structure.param_names)))



class _SummedCost:
    """``protocol.cost(X, data)`` summed over the experiments, inf where not finite (top-level, so a
    process pool can evaluate it)."""

    def __init__(self, protocol: Any, data: Any) -> None:
        self.protocol, self.data = protocol, data

    def __call__(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        c = np.asarray(self.protocol.cost(np.atleast_2d(X), self.data), dtype=np.float64).sum(axis=1)
        return np.where(np.isfinite(c), c, np.inf)


def search(structure: Any, data: Any, *, optimizer: str = "fogwo", population: int = 25, iterations: int = 60,
           seed: int = 0, x_init: ArrayLike | None = None, workers: Any = 1, **options: Any) -> Any:
    """Global search of any protocol object's cost within its bounds: FOGWO, GWO or scipy's DE.

    The swarm of :func:`furuta_model.identification.identify` (its ``optimizer`` choices and budget)
    on ``structure.cost(X, data)`` summed over the experiments, for every protocol (closed loop,
    multiple shooting, free run, over either scheme); :func:`fit` polishes its result
    (``fit(structure, data, result.x)``).

    Parameters
    ----------
    structure : protocol object
        Anything with ``cost(X, data) -> (n, E)`` and ``bounds``.
    data : sequence of Experiment or PreparedData
    optimizer : {"fogwo", "fogwo-literal", "gwo", "de"}
    population, iterations : int
    seed : int
        The same seed gives the same result.
    x_init : array_like, optional
        Wolves (rows) placed in the initial population.
    workers : int or executor
        As in :func:`furuta_model.optimize.minimize` (FOGWO/GWO).

    Returns
    -------
    furuta_model.optimize.OptimizeResult
    """
    fun = _SummedCost(structure, data)
    bounds = np.asarray(structure.bounds, dtype=np.float64)
    if optimizer == "de":
        from ..identification.search import _de_minimize

        return _de_minimize(fun, bounds, population=population, iterations=iterations, seed=seed, x0=x_init)
    from ..optimize import minimize

    return minimize(fun, bounds, method=optimizer, population=population, iterations=iterations, rng=seed,
                    workers=workers, x0=x_init, **options)


def fit_per_run(structure: _Physical, data: Sequence[Experiment], per_run: Sequence[str],
                x_init: ArrayLike | None = None, start: Mapping[str, Sequence[float]] | None = None, *,
                max_nfev: int = 200, ftol: float = 1e-10) -> ProtocolFit:
    """:func:`fit` with some parameters free per training run (nuisance values, one per run).

    Parameters ``per_run`` (of ``structure.param_names``) take one value per experiment in the fit;
    the others are shared. The returned ``x``/``params`` hold the shared values and, for the
    per-run ones, their mean over the training runs: the value a run not seen in the fit is
    predicted with. ``per_run`` of the result maps each run to its own values. Used where a
    quantity differs from run to run (the pendulum encoder's zero, the arm's offset) and would
    otherwise pull the shared parameters towards whatever absorbs it.

    ``start`` gives per-run start values ``{name: [value per run]}`` (default: ``x_init``'s).
    """
    exps = _experiments(data)
    names = structure.param_names
    unknown = [p for p in per_run if p not in names]
    if unknown:
        raise ConfigError(f"per_run: {unknown} are not free parameters of {structure.name} ({list(names)})")
    pr = [names.index(p) for p in per_run]
    sh = [j for j in range(len(names)) if j not in pr]
    E, m = len(exps), len(pr)
    x0 = structure.x_init() if x_init is None else np.asarray(x_init, dtype=np.float64).ravel()
    P0 = np.tile(x0[pr], (E, 1))
    for i, p in enumerate(per_run):
        if start and p in start and len(start[p]) == E:
            P0[:, i] = np.asarray(start[p], dtype=np.float64)
    lo = np.r_[structure.bounds[sh, 0], np.tile(structure.bounds[pr, 0], E)]
    hi = np.r_[structure.bounds[sh, 1], np.tile(structure.bounds[pr, 1], E)]
    span = hi - lo
    z0 = np.clip(np.r_[x0[sh], P0.ravel()], lo + 1e-6 * span, hi - 1e-6 * span)

    def x_of(z: NDArray[np.float64], e: int) -> NDArray[np.float64]:
        x = np.empty(len(names))
        x[sh] = z[:len(sh)]
        x[pr] = z[len(sh) + e * m:len(sh) + (e + 1) * m]
        return x

    def res(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([structure._residual_one(x_of(z, e), exp, e, data) for e, exp in enumerate(exps)])

    # experiment e's residuals depend on the shared values and its own: a sparse Jacobian, so finite
    # differences perturb every run's nuisance values at once
    sizes = [structure._residual_one(x_of(z0, e), exp, e, data).size for e, exp in enumerate(exps)]
    from scipy.sparse import lil_matrix

    J = lil_matrix((sum(sizes), z0.size), dtype=int)
    r0 = 0
    for e, n in enumerate(sizes):
        J[r0:r0 + n, :len(sh)] = 1
        J[r0:r0 + n, len(sh) + e * m:len(sh) + (e + 1) * m] = 1
        r0 += n
    sol = least_squares_fit(res, z0, np.c_[lo, hi], x_scale="jac", jac_sparsity=J, max_nfev=max_nfev, ftol=ftol,
                            xtol=1e-10, gtol=1e-8, interior=1e-6)
    Pr = sol.x[len(sh):].reshape(E, m)
    x = np.empty(len(names))
    x[sh] = sol.x[:len(sh)]
    x[pr] = Pr.mean(axis=0)
    warns = bound_warnings([names[j] for j in sh], sol.x[:len(sh)], structure.bounds[sh])
    for w in warns:
        warnings.warn(f"{structure.name}: {w}", UserWarning, stacklevel=2)
    desc = structure.describe()
    desc["per_run"] = {"names": list(per_run), "unseen_runs": "mean over the training runs"}
    return ProtocolFit(x, structure.to_dict(x), sol.cost, sol.nfev, sol.success,
                       sol.message, warns, desc,
                       {exp.name: {p: float(Pr[e, i]) for i, p in enumerate(per_run)} for e, exp in enumerate(exps)},
                       uncertainty=_fit_uncertainty(sol, [names[j] for j in sh], len(sh)))



@dataclass(frozen=True)
class ExperimentScore:
    """Held-out (or training) scores of one experiment under one protocol.

    ``theta_fit``/``beta_fit`` in %, ``theta_rmse``/``beta_rmse`` in rad, NaN where the protocol does
    not predict that signal; ``*_baseline`` the constant-velocity baseline (multiple shooting only).
    """

    name: str
    protocol: str
    theta_fit: float
    theta_rmse: float
    beta_fit: float
    beta_rmse: float
    theta_fit_baseline: float = math.nan
    beta_fit_baseline: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))



def evaluate(structure: Any, x: ArrayLike, experiments: Sequence[Experiment], *,
             transient: float | None = None) -> list[ExperimentScore]:
    """Fit % and RMSE per experiment of any protocol object, read from its own flags.

    The protocol's ``predict(x, exp)`` (from the record's first-sample state where its
    ``first_sample_state`` is True, from its own measured start states otherwise) is scored on the
    outputs it predicts (``predicts``, default both angles; NaN for the others) from ``transient``
    (default the protocol's ``start_time``, else :data:`~furuta_model.metrics.DEFAULT_TRANSIENT`); a
    diverged prediction scores ``-inf`` % and ``inf`` rad. Where the protocol has a ``baseline(exp)``
    (the per-subsystem multiple shooting's constant-velocity baseline) its fit is scored beside it.
    """
    tr = getattr(structure, "start_time", DEFAULT_TRANSIENT) if transient is None else transient
    if not hasattr(structure, "predict"):
        raise InvalidInputError(f"evaluate: unsupported structure {type(structure).__name__} (no predict)")
    predicts = tuple(getattr(structure, "predicts", ("theta", "beta")))
    protocol = getattr(structure, "protocol", structure.name)
    baseline = getattr(structure, "baseline", None)
    x = np.asarray(x, dtype=np.float64)
    out = []
    for exp in _experiments(experiments):
        tj = structure.predict(x, exp)
        ok = not tj.diverged
        base = baseline(exp) if baseline is not None else None
        f: dict[str, float] = {}
        for sig in ("theta", "beta"):
            y = getattr(exp, sig)
            if sig not in predicts:
                f[sig + "_fit"], f[sig + "_rmse"] = math.nan, math.nan
                continue
            yh = getattr(tj, sig)
            f[sig + "_fit"] = fit_percent(y, yh, ts=exp.ts, transient=tr) if ok else -math.inf
            f[sig + "_rmse"] = rmse(y, yh, ts=exp.ts, transient=tr) if ok else math.inf
            if base is not None:
                f[sig + "_fit_baseline"] = fit_percent(y, base, ts=exp.ts, transient=tr)
        out.append(ExperimentScore(exp.name, protocol, **f))
    return out
