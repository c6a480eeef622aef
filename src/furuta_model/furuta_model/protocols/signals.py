"""Measured signals of a real run and their zero-phase smoothing (:class:`Smoothing`,
:func:`real_signals`: rates, accelerations and initial states), and the experiments a protocol is given.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment


@dataclass(frozen=True)
class Smoothing:
    """Zero-phase smoothing of the measured angles used for rates, accelerations and initial states.

    Attributes
    ----------
    accel_cutoff : float
        Butterworth cut-off (Hz) for the arm acceleration/velocity that drive the pendulum, the
        pendulum rate/acceleration used for its initial states and the reaction on the arm.
    velocity_cutoff : float
        Cut-off (Hz) for the arm rate used as initial state (servo windows, closed-loop start).
    order : int
        Filter order (applied forward and backward).
    pendulum_cutoff : float or None
        The pendulum's multiple shooting only: its own ``accel_cutoff`` (drive, start states and the
        fast-arm term's split, :class:`ShootingPendulum`); None: ``accel_cutoff``. The servo's
        reaction signals keep ``accel_cutoff``.
    """

    accel_cutoff: float = 12.0
    velocity_cutoff: float = 30.0
    order: int = 4
    pendulum_cutoff: float | None = None

    def __post_init__(self) -> None:
        for nm in ("accel_cutoff", "velocity_cutoff", "pendulum_cutoff"):
            v = getattr(self, nm)
            if nm == "pendulum_cutoff" and v is None:
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInputError(f"smoothing.{nm} must be a positive frequency in Hz, got {v!r}")
        if not (isinstance(self.order, int) and 1 <= self.order <= 8):
            raise InvalidInputError(f"smoothing.order must be an integer 1..8, got {self.order!r}")

    def for_pendulum(self) -> "Smoothing":
        """The smoothing the pendulum's multiple shooting uses: ``accel_cutoff`` replaced by
        ``pendulum_cutoff`` when that is set, else this one."""
        if self.pendulum_cutoff is None:
            return self
        return dataclasses.replace(self, accel_cutoff=float(self.pendulum_cutoff), pendulum_cutoff=None)

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | None) -> "Smoothing":
        m = dict(m or {})
        unknown = set(m) - {"accel_cutoff", "velocity_cutoff", "order", "pendulum_cutoff"}
        if unknown:
            raise ConfigError(f"smoothing: unknown keys {sorted(unknown)} (accel_cutoff, velocity_cutoff, order, "
                              f"pendulum_cutoff)")
        return cls(**m)



@dataclass(frozen=True)
class RealSignals:
    """Measured signals of one experiment and their smoothed derivatives (rad, rad/s, rad/s^2)."""

    theta: NDArray[np.float64]
    beta: NDArray[np.float64]
    u: NDArray[np.float64]
    omega_v: NDArray[np.float64]
    omega: NDArray[np.float64]
    theta_dd: NDArray[np.float64]
    beta_dot: NDArray[np.float64]
    beta_dd: NDArray[np.float64]
    beta_dot_v: NDArray[np.float64]
    theta_v: NDArray[np.float64]
    beta_a: NDArray[np.float64]



def _lowpass(x: NDArray[np.float64], fc: float, ts: float, order: int) -> NDArray[np.float64]:
    nyq = 0.5 / ts
    if fc >= nyq:
        return x.copy()
    sos = signal.butter(order, fc / nyq, output="sos")
    return signal.sosfiltfilt(sos, x)



def real_signals(exp: Experiment, smoothing: Smoothing = Smoothing()) -> RealSignals:
    """Smoothed rates and accelerations of an experiment (zero-phase Butterworth, then central
    differences); see :class:`Smoothing`."""
    if exp.n < 30:
        raise InvalidInputError(f"experiment {exp.name!r} has {exp.n} samples: too short to smooth (need >= 30)")
    ts = exp.ts
    o = smoothing.order
    tha = _lowpass(exp.theta, smoothing.accel_cutoff, ts, o)
    thv = _lowpass(exp.theta, smoothing.velocity_cutoff, ts, o)
    bea = _lowpass(exp.beta, smoothing.accel_cutoff, ts, o)
    bev = _lowpass(exp.beta, smoothing.velocity_cutoff, ts, o)
    om = np.gradient(tha, ts)
    bd = np.gradient(bea, ts)
    return RealSignals(exp.theta, exp.beta, exp.u, np.gradient(thv, ts), om, np.gradient(om, ts), bd,
                       np.gradient(bd, ts), np.gradient(bev, ts), thv, bea)



def _experiments(data: Any) -> tuple[Experiment, ...]:
    exps = getattr(data, "experiments", data)
    if isinstance(exps, Experiment):
        exps = (exps,)
    exps = tuple(exps)
    if not exps:
        raise InvalidInputError("data holds no experiments")
    for i, e in enumerate(exps):
        if not isinstance(e, Experiment):
            raise InvalidInputError(f"data[{i}] must be an Experiment, got {type(e).__name__}")
    return exps



def _data_start(data: Any, e: int, k0: int) -> int:
    st = getattr(data, "start", None)
    return max(k0, int(st[e])) if st is not None else k0



def _check_int(v: Any, name: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
        raise InvalidInputError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)
