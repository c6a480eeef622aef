"""Free-run data and fitting of the discrepancy loop: experiments packed for the compiled kernels
(:class:`_Data`, theta0 estimated in closed form), the fitted and scored structure (:class:`Fit`) and its
Levenberg-Marquardt least-squares fit (:func:`fit_structure`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..effects import EffectStructure
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..metrics import fit_percent, transient_samples
from .keep_rule import _bic


class _Data:
    """Experiments packed for the kernels (the fields of structure.PreparedData)."""

    def __init__(self, exps: Sequence[Experiment], memory: int | None, transient: float,
                 w_theta: float, w_beta: float) -> None:
        if not exps:
            raise InvalidInputError("need at least one experiment")
        self.experiments = tuple(exps)
        self.ts = float(exps[0].ts)
        for e in exps:
            if abs(e.ts - self.ts) > 1e-9 * self.ts:
                raise InvalidInputError(f"experiment {e.name!r} has ts={e.ts}, others {self.ts}: resample")
        k0 = transient_samples(self.ts, transient)
        self.lengths = np.array([e.n for e in exps], dtype=np.int64)
        for e in exps:
            if e.n <= k0 + 10:
                raise InvalidInputError(f"experiment {e.name!r} is too short ({e.n} samples) for the "
                                        f"transient exclusion of {transient} s")
        nmax = int(self.lengths.max())
        E = len(exps)
        self.U = np.zeros((E, nmax))
        self.Yth = np.zeros((E, nmax))
        self.Ybe = np.zeros((E, nmax))
        for i, e in enumerate(exps):
            self.U[i, :e.n] = e.u
            self.Yth[i, :e.n] = e.theta
            self.Ybe[i, :e.n] = e.beta
        self.X0 = np.ascontiguousarray([np.asarray(e.x0, float) for e in exps])
        self.start = np.full(E, k0, dtype=np.int64)
        self.memory = memory
        self.w_theta = float(w_theta)
        self.w_beta = float(w_beta)
        self.transient = float(transient)
        idx = np.arange(nmax)[None, :]
        self.mask = (idx >= self.start[:, None]) & (idx < self.lengths[:, None])
        self.n_res = int(2 * self.mask.sum())
        self.yth = self.Yth[self.mask]
        self.ybe = self.Ybe[self.mask]
        self.sw = np.array([math.sqrt(self.w_theta), math.sqrt(self.w_beta)])
        self.counts = self.mask.sum(axis=1).astype(np.int64)
        self.seg_start = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)

    @property
    def n_experiments(self) -> int:
        return len(self.experiments)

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
                  test: _Data | None = None) -> Fit:
    """Joint least-squares fit of every parameter of ``struct`` from ``x_start`` (bounds respected).

    Levenberg-Marquardt in normalised ``[0, 1]`` coordinates on the normal equations (``d x d``), with
    an active set for parameters on a bound; a forward-difference Jacobian and three trial damping
    values per iteration, each batch simulated in one compiled call. ``max_nfev`` bounds the
    iterations.
    """
    lo, hi = struct.bounds[:, 0], struct.bounds[:, 1]
    span = hi - lo
    d = struct.dim
    z = np.clip((np.asarray(x_start, dtype=np.float64).ravel() - lo) / span, 0.0, 1.0)
    r = train.residuals(struct, (lo + z * span)[None, :])[0]
    f = float(r @ r)
    lam = 1e-4
    nfev = 1
    hz = 1e-6
    for _ in range(int(max_nfev)):
        steps = np.where(z + hz <= 1.0, hz, -hz)
        Z = np.repeat(z[None, :], d, axis=0)
        Z[np.arange(d), np.arange(d)] += steps
        R = train.residuals(struct, lo + Z * span)
        J = ((R - r[None, :]) / steps[:, None]).T
        nfev += d
        H = J.T @ J
        g = J.T @ r
        dg = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H))), 1e-300))
        lams = lam * np.array([0.1, 1.0, 10.0])
        trials = []
        for lm in lams:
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
            trials.append(np.clip(z + dz, 0.0, 1.0))
        Zt = np.array(trials)
        Rt = train.residuals(struct, lo + Zt * span)
        nfev += len(trials)
        ft = np.einsum("ij,ij->i", Rt, Rt)
        i = int(np.argmin(ft))
        if ft[i] < f:
            rel = (f - ft[i]) / f
            z, r, f = Zt[i], Rt[i], float(ft[i])
            lam = max(lams[i] / 3.0, 1e-9)
            if rel < 1e-9:
                break
        else:
            lam *= 100.0
            if lam > 1e6:
                break
    x = lo + z * span
    cost = float(train.cost(struct, x)[0])
    return _score_fit(struct, x, cost, train, test, nfev)



def _score_fit(struct: EffectStructure, x: NDArray[np.float64], cost: float, train: _Data,
               test: _Data | None, nfev: int) -> Fit:
    tc = float(test.cost(struct, x)[0]) if test is not None else math.nan
    return Fit(struct.identifiers, struct.replace_coupling, x.copy(), struct.to_dict(x), cost,
               _bic(cost, train.n_res, struct.dim), tc, _fits(struct, x, test) if test is not None else {},
               _fits(struct, x, train), nfev)
