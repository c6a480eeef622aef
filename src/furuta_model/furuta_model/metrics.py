"""Goodness-of-fit measures (MATLAB ``compare`` fit %, RMSE, MAE) with a transient exclusion."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InvalidInputError
from .params import DEFAULT_TS

DEFAULT_TRANSIENT = 0.5  # s


@dataclass(frozen=True)
class Scores:
    """Fit in %, RMSE and MAE in the signal's unit (rad for angles)."""

    fit: float
    rmse: float
    mae: float

    def as_dict(self) -> dict[str, float]:
        return {"fit": self.fit, "rmse": self.rmse, "mae": self.mae}


def _pair(y: ArrayLike, yhat: ArrayLike, ts: float, transient: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.asarray(y, dtype=np.float64)
    b = np.asarray(yhat, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise InvalidInputError(f"y and yhat must be 1-D of equal length, got {a.shape} and {b.shape}")
    if ts <= 0 or transient < 0:
        raise InvalidInputError(f"ts must be > 0 and transient >= 0, got ts={ts}, transient={transient}")
    k0 = transient_samples(ts, transient)
    if k0 >= a.size:
        raise InvalidInputError(f"transient exclusion of {transient} s leaves no samples of {a.size}")
    return a[k0:], b[k0:]


def transient_samples(ts: float, transient: float = DEFAULT_TRANSIENT) -> int:
    """Number of leading samples with ``t_k < transient`` (``k < transient/ts``, robust to round-off)."""
    return int(np.ceil(transient / ts - 1e-9))


def fit_percent(y: ArrayLike, yhat: ArrayLike, *, ts: float = DEFAULT_TS, transient: float = DEFAULT_TRANSIENT) -> float:
    """Normalised fit ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``, as MATLAB's ``compare``.

    Returns ``-inf`` if the prediction is not finite.
    """
    a, b = _pair(y, yhat, ts, transient)
    if not np.all(np.isfinite(b)):
        return float("-inf")
    den = np.linalg.norm(a - a.mean())
    num = np.linalg.norm(a - b)
    if den == 0:
        return 100.0 if num == 0 else float("-inf")
    return float(100.0 * (1.0 - num / den))


def rmse(y: ArrayLike, yhat: ArrayLike, *, ts: float = DEFAULT_TS, transient: float = DEFAULT_TRANSIENT) -> float:
    """Root-mean-square error after the transient exclusion."""
    a, b = _pair(y, yhat, ts, transient)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def mae(y: ArrayLike, yhat: ArrayLike, *, ts: float = DEFAULT_TS, transient: float = DEFAULT_TRANSIENT) -> float:
    """Mean absolute error after the transient exclusion."""
    a, b = _pair(y, yhat, ts, transient)
    return float(np.mean(np.abs(a - b)))


def scores(y: ArrayLike, yhat: ArrayLike, *, ts: float = DEFAULT_TS, transient: float = DEFAULT_TRANSIENT) -> Scores:
    """All three measures at once."""
    return Scores(fit_percent(y, yhat, ts=ts, transient=transient), rmse(y, yhat, ts=ts, transient=transient),
                  mae(y, yhat, ts=ts, transient=transient))
