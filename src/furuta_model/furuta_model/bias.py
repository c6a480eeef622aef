"""Slow-drift bias correction of the predicted beta (Eq. 24–25).

``bias = LPF_0.1Hz(beta_ref - beta_hat)``, ``beta_corrected = beta_hat + bias``, with a 2nd-order
Butterworth low-pass. Offline, :func:`correct_offline` filters zero-phase (``sosfiltfilt``) or
causally; online, :class:`CausalBiasCorrector` filters sample by sample with its own state, exactly
as the causal offline form. The filter starts in steady state at the first error sample, so a
constant offset is removed from the start instead of ringing in.
A corrected fit uses the measurement: never report it as the model's own fit.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from .errors import InvalidInputError
from .params import DEFAULT_TS

DEFAULT_CUTOFF = 0.1  # Hz
DEFAULT_ORDER = 2


def design(ts: float, cutoff: float = DEFAULT_CUTOFF, order: int = DEFAULT_ORDER) -> NDArray[np.float64]:
    """Second-order-sections Butterworth low-pass at ``cutoff`` Hz for sample period ``ts`` s."""
    if not ts > 0:
        raise InvalidInputError(f"ts must be > 0, got {ts}")
    if not 0 < cutoff < 0.5 / ts:
        raise InvalidInputError(f"cutoff must lie in (0, Nyquist={0.5 / ts} Hz), got {cutoff}")
    return signal.butter(order, cutoff, btype="low", fs=1.0 / ts, output="sos")


def correct_offline(
    beta_ref: ArrayLike,
    beta_hat: ArrayLike,
    *,
    ts: float = DEFAULT_TS,
    cutoff: float = DEFAULT_CUTOFF,
    mode: Literal["zero-phase", "causal"] = "zero-phase",
) -> NDArray[np.float64]:
    """Return the bias-corrected prediction ``beta_hat + LPF(beta_ref - beta_hat)``.

    Parameters
    ----------
    beta_ref, beta_hat : array_like, shape (N,)
        Measured and predicted beta in rad.
    mode : {"zero-phase", "causal"}
        ``sosfiltfilt`` over the whole record, or the causal filter the streaming form uses.
    """
    r = np.asarray(beta_ref, dtype=np.float64)
    h = np.asarray(beta_hat, dtype=np.float64)
    if r.shape != h.shape or r.ndim != 1:
        raise InvalidInputError(f"beta_ref and beta_hat must be 1-D of equal length, got {r.shape}, {h.shape}")
    sos = design(ts, cutoff)
    err = r - h
    if mode == "zero-phase":
        bias = signal.sosfiltfilt(sos, err)
    elif mode == "causal":
        zi = signal.sosfilt_zi(sos) * err[0]
        bias, _ = signal.sosfilt(sos, err, zi=zi)
    else:
        raise InvalidInputError(f"mode must be 'zero-phase' or 'causal', got {mode!r}")
    return h + bias


class CausalBiasCorrector:
    """Streaming form of the correction: feed ``(beta_ref, beta_hat)`` pairs, get corrected beta.

    Examples
    --------
    >>> c = CausalBiasCorrector(ts=0.002)
    >>> round(c.update(0.1, 0.0), 6)   # starts in steady state: a constant offset is removed at once
    0.1
    """

    def __init__(self, ts: float = DEFAULT_TS, cutoff: float = DEFAULT_CUTOFF) -> None:
        self.sos = design(ts, cutoff)
        self._zi0 = signal.sosfilt_zi(self.sos)
        self._z: NDArray[np.float64] | None = None

    def reset(self) -> None:
        """Forget the filter state (the next sample re-initialises it)."""
        self._z = None

    @property
    def bias(self) -> float:
        """Current bias estimate in rad (0 before the first sample)."""
        return 0.0 if self._z is None else float(self._last)

    def update(self, beta_ref: float, beta_hat: float) -> float:
        """Consume one measured/predicted pair; return the corrected prediction."""
        err = float(beta_ref) - float(beta_hat)
        if self._z is None:
            self._z = self._zi0 * err
        y, self._z = signal.sosfilt(self.sos, [err], zi=self._z)
        self._last = float(y[0])
        return float(beta_hat) + self._last

    def predict_bias(self) -> float:
        """Bias to add when no measurement is available for this sample (hold the last estimate)."""
        return self.bias
