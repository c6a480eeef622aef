"""Free-run data and fitting of the discrepancy loop: experiments packed for the compiled kernels
(:class:`_Data`, theta0 estimated in closed form), the fitted and scored structure (:class:`Fit`) and its
least-squares fit (:func:`fit_structure`: the one fitter's Levenberg-Marquardt).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..effects import EffectStructure
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..metrics import fit_percent, transient_samples
from ..optimize.lsq import least_squares_fit
from ..structure import PreparedData
from .keep_rule import _bic


@dataclass(frozen=True, eq=False)
class _Data(PreparedData):
    """Experiments packed for the kernels: the identification's :class:`~furuta_model.structure.PreparedData`
    with the free-run discovery's residual layout (counted-sample mask, measured samples flattened,
    per-experiment segments for the closed-form theta0) and its residuals and costs.

    Build it with :meth:`pack`. What stays different from ``PreparedData``: the residuals here estimate
    theta0 per experiment in closed form (variable projection), which the identification's
    :class:`~furuta_model.identification.Objective` does as a nuisance parameter instead, and a record
    needs 10 counted samples beyond the transient.
    """

    @classmethod
    def pack(cls, exps: Sequence[Experiment], memory: int | None, transient: float, w_theta: float,
             w_beta: float) -> "_Data":
        """Pack ``exps`` (:meth:`PreparedData.from_experiments`, plus the 10-sample rule)."""
        if not exps:
            raise InvalidInputError("need at least one experiment")
        k0 = transient_samples(float(exps[0].ts), transient)
        for e in exps:
            if e.n <= k0 + 10:
                raise InvalidInputError(f"experiment {e.name!r} is too short ({e.n} samples) for the "
                                        f"transient exclusion of {transient} s")
        return cls.from_experiments(exps, memory=memory, transient=transient, w_theta=w_theta, w_beta=w_beta)

    @cached_property
    def mask(self) -> NDArray[np.bool_]:
        """``(E, Nmax)``: the samples that count (past the transient, inside the record)."""
        idx = np.arange(self.U.shape[1])[None, :]
        return (idx >= self.start[:, None]) & (idx < self.lengths[:, None])

    @cached_property
    def n_res(self) -> int:
        return int(2 * self.mask.sum())

    @cached_property
    def yth(self) -> NDArray[np.float64]:
        return self.Yth[self.mask]

    @cached_property
    def ybe(self) -> NDArray[np.float64]:
        return self.Ybe[self.mask]

    @cached_property
    def sw(self) -> NDArray[np.float64]:
        return np.array([math.sqrt(self.w_theta), math.sqrt(self.w_beta)])

    @cached_property
    def counts(self) -> NDArray[np.int64]:
        return self.mask.sum(axis=1).astype(np.int64)

    @cached_property
    def seg_start(self) -> NDArray[np.int64]:
        return np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)

    def residuals(self, struct: EffectStructure, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Weighted residual vectors ``(n, n_res)`` (theta block then beta block); 10 rad where NaN.

        theta0 of every experiment is estimated in closed form (variable projection): theta enters
        nothing else in the model, so the best initial arm angle removes the mean theta residual of
        the experiment. One noisy first sample would otherwise offset theta for the whole run.
        """
        th, be = struct.trajectories(np.atleast_2d(X), self)
        rt = self.yth[None, :] - th[:, self.mask]
        rt -= np.repeat(np.add.reduceat(rt, self.seg_start, axis=1) / self.counts, self.counts, axis=1)
        R = np.concatenate([self.sw[0] * rt, self.sw[1] * (self.ybe[None, :] - be[:, self.mask])], axis=1)
        R[~np.isfinite(R)] = 10.0
        return R

    def theta_offsets(self, struct: EffectStructure, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The estimated theta0 correction of each experiment, rad (see :meth:`residuals`)."""
        th, _ = struct.trajectories(np.atleast_2d(x), self)
        rt = self.yth - th[0][self.mask]
        return np.add.reduceat(rt, self.seg_start) / self.counts

    def cost(self, struct: EffectStructure, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. 13 with theta0 estimated (see :meth:`residuals`), per parameter set; inf if invalid."""
        X = np.atleast_2d(X)
        out = np.empty(X.shape[0])
        for i in range(0, X.shape[0], 16):
            R = self.residuals(struct, X[i:i + 16])
            out[i:i + 16] = np.einsum("ij,ij->i", R, R)
        bad = ~np.isfinite(struct.cost(X, self)).all(axis=1)
        out[bad] = np.inf
        return out



@dataclass(frozen=True)
class Fit:
    """A structure fitted to the training data and scored on the held-out data.

    Attributes
    ----------
    effects : tuple of str
        Effect identifiers in the structure.
    replace_coupling : bool
        Whether the paper's ``k omega cos(beta)`` was removed.
    x : ndarray
        Reduced parameter vector (``params`` names it).
    params : dict
        ``{parameter name: value}``.
    cost : float
        Eq. 13 on the training data, rad^2.
    bic : float
        ``N ln(cost/N) + d ln N`` on the training data.
    test_cost : float
        Eq. 13 on the held-out data, rad^2 (nan without test data).
    test : dict
        Mean held-out ``theta_fit``, ``beta_fit`` in % (and per-experiment lists).
    train : dict
        The same on the training data.
    nfev : int
        Residual evaluations of the local fit.
    """

    effects: tuple[str, ...]
    replace_coupling: bool
    x: NDArray[np.float64]
    params: dict[str, float]
    cost: float
    bic: float
    test_cost: float
    test: dict[str, Any]
    train: dict[str, Any]
    nfev: int = 0

    @property
    def structure(self) -> EffectStructure:
        return EffectStructure(self.effects, replace_coupling=self.replace_coupling)



def _fits(struct: EffectStructure, x: NDArray[np.float64], data: _Data) -> dict[str, Any]:
    th, be = struct.trajectories(x[None, :], data)
    off = data.theta_offsets(struct, x)
    tf, bf = [], []
    for i, e in enumerate(data.experiments):
        tf.append(fit_percent(e.theta, th[0, i, :e.n] + off[i], ts=e.ts, transient=data.transient))
        bf.append(fit_percent(e.beta, be[0, i, :e.n], ts=e.ts, transient=data.transient))
    return {"theta_fit": float(np.mean(tf)), "beta_fit": float(np.mean(bf)),
            "theta_fits": [float(v) for v in tf], "beta_fits": [float(v) for v in bf]}



def _fd_steps(struct: EffectStructure, x: NDArray[np.float64]) -> NDArray[np.float64]:
    lo, hi = struct.bounds[:, 0], struct.bounds[:, 1]
    h = np.maximum(1e-7 * np.abs(x), 1e-6 * (hi - lo))
    return np.where(x + h <= hi, h, -h)



def _jacobian(data: _Data, struct: EffectStructure, x: NDArray[np.float64],
              r0: NDArray[np.float64]) -> NDArray[np.float64]:
    h = _fd_steps(struct, x)
    X = np.repeat(x[None, :], x.size, axis=0)
    X[np.arange(x.size), np.arange(x.size)] += h
    R = data.residuals(struct, X)
    return ((R - r0[None, :]) / h[:, None]).T



def fit_structure(struct: EffectStructure, train: _Data, x_start: ArrayLike, *, max_nfev: int = 40,
                  test: _Data | None = None, method: str = "lm") -> Fit:
    """Joint least-squares fit of every parameter of ``struct`` from ``x_start`` (bounds respected).

    The one fitter (:func:`furuta_model.optimize.lsq.least_squares_fit`) in normalised ``[0, 1]``
    coordinates. ``method="lm"`` (the default): Levenberg-Marquardt on the normal equations
    (``d x d``) with an active set for parameters on a bound, a forward-difference Jacobian and three
    trial damping values per iteration, each batch simulated in one compiled call; ``max_nfev``
    bounds the iterations. ``method="trf"``: scipy's trust-region reflective with the same batched
    Jacobian, ``max_nfev`` residual evaluations (the alternative; docs/discrepancy.md compares the two).
    """
    def batch(X: NDArray[np.float64]) -> NDArray[np.float64]:
        return train.residuals(struct, X)

    if method == "lm":
        sol = least_squares_fit(None, x_start, struct.bounds, batch=batch, method="lm", fd_step=1e-6,
                                max_nfev=max_nfev, ftol=1e-9)
    elif method == "trf":
        sol = least_squares_fit(None, x_start, struct.bounds, batch=batch, normalise=True, jac="batched",
                                fd_step=1e-6, x_scale="jac", max_nfev=max_nfev, ftol=1e-9, xtol=1e-9,
                                gtol=1e-9, interior=1e-12, never_worse=True, single_thread=True)
    else:
        raise InvalidInputError(f"fit_structure: method must be 'lm' or 'trf', got {method!r}")
    x = sol.x
    cost = float(train.cost(struct, x)[0])
    return _score_fit(struct, x, cost, train, test, sol.nfev)



def _score_fit(struct: EffectStructure, x: NDArray[np.float64], cost: float, train: _Data,
               test: _Data | None, nfev: int) -> Fit:
    tc = float(test.cost(struct, x)[0]) if test is not None else math.nan
    return Fit(struct.identifiers, struct.replace_coupling, x.copy(), struct.to_dict(x), cost,
               _bic(cost, train.n_res, struct.dim), tc, _fits(struct, x, test) if test is not None else {},
               _fits(struct, x, train), nfev)
