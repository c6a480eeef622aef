"""One experiment: time-major measured arrays at a uniform sample period, and where they came from."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError


@dataclass(frozen=True)
class Experiment:
    """A measured (or generated) run of the pendulum, sampled uniformly at ``ts``.

    Attributes
    ----------
    name : str
        Short label (bag directory name, CSV stem).
    ts : float
        Sample period in s.
    u : ndarray, shape (N,)
        Input voltage applied at each sample, V.
    theta, beta : ndarray, shape (N,)
        Measured arm angle and pendulum angle from downward, rad.
    omega, beta_dot : ndarray or None
        Measured rates in rad/s when the source has them.
    x0 : tuple of 4 floats
        The measured first sample ``(theta[0], omega[0], beta[0], beta_dot[0])`` (rates from the
        velocity fields, else fitted to the first angles); see :meth:`initial_state` and
        :mod:`furuta_model.initial_state` for how the model's pre-sample state follows from it.
    source : dict
        Provenance: bag path, topics, time range (ns), content hash, storage, ...
    extras : dict of str to ndarray
        Other per-sample signals (closed-loop references, feedforward, ...), each of shape (N,).
    """

    name: str
    ts: float
    u: NDArray[np.float64]
    theta: NDArray[np.float64]
    beta: NDArray[np.float64]
    omega: NDArray[np.float64] | None = None
    beta_dot: NDArray[np.float64] | None = None
    x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    source: Mapping[str, Any] = field(default_factory=dict)
    extras: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = np.asarray(self.u).size
        for nm in ("u", "theta", "beta", "omega", "beta_dot"):
            v = getattr(self, nm)
            if v is None:
                continue
            arr = np.ascontiguousarray(v, dtype=np.float64)
            if arr.ndim != 1 or arr.size != n:
                raise InvalidInputError(f"experiment {self.name!r}: {nm} must be 1-D with {n} samples, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InvalidInputError(f"experiment {self.name!r}: {nm} has non-finite samples")
            object.__setattr__(self, nm, arr)
        for k, v in self.extras.items():
            if np.asarray(v).shape != (n,):
                raise InvalidInputError(f"experiment {self.name!r}: extra {k!r} must have {n} samples")
        if not self.ts > 0:
            raise InvalidInputError(f"experiment {self.name!r}: ts must be > 0, got {self.ts}")

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.u.size)

    @property
    def t(self) -> NDArray[np.float64]:
        """Sample times from 0, s."""
        return np.arange(self.n) * self.ts

    @staticmethod
    def initial_state(theta: NDArray[np.float64], beta: NDArray[np.float64], ts: float,
                      omega: NDArray[np.float64] | None = None,
                      beta_dot: NDArray[np.float64] | None = None) -> tuple[float, float, float, float]:
        """The measured first sample ``(theta[0], omega[0], beta[0], beta_dot[0])``.

        Rates come from the velocity fields when recorded, else from the slope at t = 0 of a
        quadratic over the first samples (:func:`furuta_model.initial_state.first_rates`). This is
        what a recording's ``x0`` means everywhere; the model's state before sample 0 is derived
        from it (:mod:`furuta_model.initial_state`).
        """
        from .initial_state import first_rates

        if omega is None or beta_dot is None:
            w_fit, bd_fit = first_rates(np.asarray(theta, dtype=np.float64), np.asarray(beta, dtype=np.float64), ts)
        w0 = float(omega[0]) if omega is not None else w_fit
        bd0 = float(beta_dot[0]) if beta_dot is not None else bd_fit
        return (float(theta[0]), w0, float(beta[0]), bd0)
