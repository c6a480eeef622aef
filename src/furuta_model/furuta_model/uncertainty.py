"""Standard errors and correlations of identified parameters.

From the Jacobian (default): the weighted residual vector ``r`` of Eq. 13 and its Jacobian ``J`` at
the estimate give the sandwich covariance ``(J'J)^-1 J' S J (J'J)^-1``, with ``S`` the diagonal of
each channel's residual variance (theta and beta are weighted differently, so one pooled variance
would be wrong). With white measurement noise this is the Cramer-Rao-like linearised covariance of
output-error least squares; the residuals of a real machine are coloured (unmodelled dynamics, slow
drift), which makes the Jacobian figure *optimistic*: the bootstrap over experiments
(``method="bootstrap"``) captures run-to-run variation instead.

Initial-state nuisances estimated with the parameters are part of ``J``; only the structure
parameters are reported, their marginal (nuisance-aware) errors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from .identifiability import undetermined

__all__ = ["Uncertainty", "from_jacobian", "from_samples", "tradeoffs"]


@dataclass(frozen=True)
class Uncertainty:
    """Parameter uncertainty of one identification.

    Attributes
    ----------
    method : {"jacobian", "bootstrap"}
    names : tuple of str
        Parameter names, in the order of ``std`` and ``corr``.
    std : ndarray, shape (d,)
        Standard errors, in the parameters' units.
    corr : ndarray, shape (d, d)
        Correlation matrix (symmetric, unit diagonal).
    undetermined : tuple of str
        Parameters the data do not pin down (relative error > 50 % or a near-null Jacobian direction).
    details : dict
        Method-specific figures (singular values and condition number, residual std per channel,
        degrees of freedom; bootstrap samples and the Jacobian figure beside them).
    """

    method: str
    names: tuple[str, ...]
    std: NDArray[np.float64]
    corr: NDArray[np.float64]
    undetermined: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The ``uncertainty`` block of ``result.json``."""
        return {"method": self.method, "names": list(self.names),
                "std": {n: float(s) for n, s in zip(self.names, self.std)},
                "corr": [[float(v) for v in row] for row in self.corr],
                "undetermined": list(self.undetermined), **self.details}


def _corr(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(all="ignore"):
        c = cov / np.outer(s, s)
    c = np.where(np.isfinite(c), c, 0.0)
    c = 0.5 * (c + c.T)
    np.fill_diagonal(c, 1.0)
    return np.clip(c, -1.0, 1.0)


def from_jacobian(J: NDArray[np.float64], r: NDArray[np.float64], channel: NDArray[np.int64],
                  names: Sequence[str], values: NDArray[np.float64], d: int) -> Uncertainty:
    """Sandwich covariance from the weighted residuals and their Jacobian.

    Parameters
    ----------
    J : ndarray, shape (m, p)
        Jacobian of the weighted residuals with respect to the full vector (d parameters first).
    r : ndarray, shape (m,)
        Weighted residuals at the estimate.
    channel : ndarray of int, shape (m,)
        Which channel (0 theta, 1 beta) each residual belongs to.
    names, values : the d structure parameters.
    d : int
        How many leading columns are structure parameters (the rest are nuisances).
    """
    m, p = J.shape
    dof = max(m - p, 1)
    var = np.empty(m)
    sig = {}
    for c, label in ((0, "theta"), (1, "beta")):
        sel = channel == c
        v = float(np.sum(r[sel] ** 2)) / max(int(sel.sum()) * dof / m, 1.0)
        var[sel] = v
        sig[label] = v
    # column scaling keeps the normal matrix well conditioned (parameters differ by 1e3 in size)
    scale = np.sqrt(np.sum(J ** 2, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale
    with threadpool_limits(limits=1, user_api="blas"):  # see identification.polish._lsq
        _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
        B = Js.T @ (Js * var[:, None])
    tol = sv[0] * max(m, p) * np.finfo(float).eps if sv.size else 0.0
    inv = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0), 0.0)
    A_inv = (Vt.T * inv ** 2) @ Vt  # (Js'Js)^+
    cov_s = A_inv @ B @ A_inv
    cov = cov_s / np.outer(scale, scale)
    cov_p = cov[:d, :d]
    std = np.sqrt(np.clip(np.diag(cov_p), 0.0, None))
    std = np.where(np.diag(cov_p) >= 0, std, np.inf)
    # near-null direction restricted to the parameters, for the identifiability warning
    null = Vt[-1, :d] / scale[:d] * np.abs(values[:d]) if sv.size else None
    und = undetermined(names, values, std, sv, null)
    details = {"n_residuals": int(m), "dof": int(dof), "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
               "residual_std": {k: float(np.sqrt(v)) for k, v in sig.items()},
               "note": "linearised (Jacobian) errors assume white residuals; coloured residuals make them optimistic"}
    return Uncertainty("jacobian", tuple(names), std, _corr(cov_p), und, details)


def from_samples(samples: NDArray[np.float64], names: Sequence[str], values: NDArray[np.float64],
                 jacobian: Uncertainty | None = None) -> Uncertainty:
    """Bootstrap covariance from re-fitted parameter vectors ``(B, d)``."""
    S = np.asarray(samples, dtype=np.float64)
    S = S[np.all(np.isfinite(S), axis=1)]
    if S.shape[0] < 2:
        cov = np.full((len(names), len(names)), np.nan)
    else:
        cov = np.cov(S, rowvar=False)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    und = tuple(n for n, v, s in zip(names, values, std) if not np.isfinite(s) or s > 0.5 * max(abs(float(v)), 1e-12))
    details: dict[str, Any] = {"samples": int(S.shape[0]),
                               "note": "bootstrap over training experiments (resampled with replacement, re-fitted)"}
    if jacobian is not None:
        details["jacobian_std"] = {n: float(s) for n, s in zip(jacobian.names, jacobian.std)}
        und = tuple(dict.fromkeys(und + jacobian.undetermined))
    return Uncertainty("bootstrap", tuple(names), std, _corr(cov), und, details)


def tradeoffs(u: Uncertainty, threshold: float = 0.95) -> list[tuple[str, str, float]]:
    """Pairs of parameters whose estimates trade off (``|corr| >= threshold``), strongest first."""
    out = []
    n = len(u.names)
    for i in range(n):
        for j in range(i + 1, n):
            c = float(u.corr[i, j])
            if abs(c) >= threshold:
                out.append((u.names[i], u.names[j], c))
    return sorted(out, key=lambda t: -abs(t[2]))
