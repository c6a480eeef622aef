"""The PD (state-feedback) controller with a filtered derivative that ran on the QUBE-Servo 2 data.

Measured on every run of ``../shared/data/qube-servo2`` (re-running it on the logged measured
angles reproduces ``control_output`` to about 1e-14 V and ``plant_input`` exactly):

* errors ``e_theta = theta - target_theta`` and ``e_alpha = alpha - target_alpha`` (rad), where
  ``alpha`` is the pendulum angle from the *upright* (``alpha = beta - pi``);
* a derivative filter ``D(s) = tau s / (s + tau)`` (``tau`` in rad/s) discretised by backward Euler,
  ``y[k] = (y[k-1] + tau (e[k] - e[k-1])) / (1 + tau Ts)``, started from zero (``e[-1] = y[-1] = 0``:
  the first samples see a step, which is the -10 V kick at the start of every run);
* ``control_output = kp_theta e_theta + kd_theta D(e_theta) + kp_alpha e_alpha + kd_alpha D(e_alpha)``;
* ``plant_input = clip(control_output + feedforward, -u_max, u_max)``, ``saturation = sign`` of the
  clipping (-1, 0, +1).

The gains come from the data set's ``controller.toml`` (``kp_theta, kd_theta, kp_alpha, kd_alpha,
tau``), see :meth:`PDController.from_toml`.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigError, InvalidInputError

#: Name of the controller description format (the data set's own ``controller.toml`` keys).
CONTROLLER_FORMAT = "qube-pd-v1"
GAIN_NAMES: tuple[str, ...] = ("kp_theta", "kd_theta", "kp_alpha", "kd_alpha", "tau")


@dataclass(frozen=True)
class ControllerRun:
    """Signals produced by re-running the controller over a record.

    Attributes
    ----------
    control_output : ndarray, shape (N,)
        PD output before feedforward and clipping, V.
    plant_input : ndarray, shape (N,)
        ``clip(control_output + feedforward, +-u_max)``, V.
    saturation : ndarray, shape (N,)
        -1, 0 or +1 where the command was clipped low, not at all, or high.
    d_theta, d_alpha : ndarray, shape (N,)
        Filtered derivatives of the two errors, rad/s (the filter outputs ``y[k]``).
    """

    control_output: NDArray[np.float64]
    plant_input: NDArray[np.float64]
    saturation: NDArray[np.float64]
    d_theta: NDArray[np.float64]
    d_alpha: NDArray[np.float64]


@dataclass(frozen=True)
class PDController:
    """PD controller on arm and pendulum angle with a first-order filtered derivative.

    Parameters
    ----------
    kp_theta, kd_theta : float
        Arm gains, V/rad and V s/rad.
    kp_alpha, kd_alpha : float
        Pendulum gains (pendulum angle from upright), V/rad and V s/rad.
    tau : float
        Derivative filter bandwidth in rad/s (``D(s) = tau s / (s + tau)``).
    u_max : float
        Voltage limit in V (the plant input is clipped to +-u_max).

    Examples
    --------
    >>> c = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
    >>> r = c.run([0.0, 0.0], [0.1, 0.1], ts=0.002)
    >>> round(float(r.control_output[0]), 4)  # the derivative step at k = 0
    14.3636
    """

    kp_theta: float
    kd_theta: float
    kp_alpha: float
    kd_alpha: float
    tau: float
    u_max: float = 10.0

    def __post_init__(self) -> None:
        for name in GAIN_NAMES + ("u_max",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(v)):
                raise InvalidInputError(f"controller.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.tau <= 0:
            raise InvalidInputError(f"controller.tau must be a positive bandwidth in rad/s, got {self.tau}")
        if self.u_max <= 0:
            raise InvalidInputError(f"controller.u_max must be positive (V), got {self.u_max}")

    # -- construction / serialisation -------------------------------------------------------------
    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], *, source: str = "controller") -> "PDController":
        """Build from a mapping with the keys of :data:`GAIN_NAMES` (and optionally ``u_max``)."""
        missing = [k for k in GAIN_NAMES if k not in m]
        if missing:
            raise ConfigError(f"{source}: controller lacks keys {missing}; need {list(GAIN_NAMES)}")
        unknown = sorted(set(m) - set(GAIN_NAMES) - {"u_max", "format"})
        if unknown:
            raise ConfigError(f"{source}: unknown controller keys {unknown}; known {list(GAIN_NAMES) + ['u_max']}")
        try:
            return cls(**{k: m[k] for k in GAIN_NAMES}, u_max=m.get("u_max", 10.0))
        except InvalidInputError as e:
            raise ConfigError(f"{source}: {e}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "PDController":
        """Read the data set's ``controller.toml`` (``kp_theta = 6.0`` ... ``tau = 50.0``)."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(f"cannot read controller file {p}: {e}") from None
        return cls.from_toml_text(text, source=str(p))

    @classmethod
    def from_toml_text(cls, text: str, *, source: str = "controller.toml") -> "PDController":
        """Parse the TOML text of a controller description."""
        try:
            m = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML: {e}") from None
        return cls.from_mapping(m, source=source)

    def as_dict(self) -> dict[str, float]:
        """Gains as a plain dict (JSON/YAML friendly)."""
        return asdict(self)

    def to_toml(self) -> str:
        """TOML text in the data set's own format (``u_max`` only when not the default 10 V)."""
        lines = [f"{k} = {float(getattr(self, k))!r}" for k in GAIN_NAMES]
        if self.u_max != 10.0:
            lines.append(f"u_max = {self.u_max!r}")
        return "\n".join(lines) + "\n"

    def with_(self, **changes: float) -> "PDController":
        """A copy with some gains changed."""
        return replace(self, **changes)

    # -- running ----------------------------------------------------------------------------------
    def filter_coefficients(self, ts: float) -> tuple[float, float]:
        """``(g, c)`` with ``y[k] = c (y[k-1] + g (e[k] - e[k-1]))``: ``g = tau``, ``c = 1/(1 + tau ts)``."""
        if not ts > 0:
            raise InvalidInputError(f"ts must be positive (s), got {ts}")
        return self.tau, 1.0 / (1.0 + self.tau * ts)

    def run(self, theta: ArrayLike, alpha: ArrayLike, *, ts: float,
            target_theta: ArrayLike | None = None, target_alpha: ArrayLike | None = None,
            feedforward: ArrayLike | None = None) -> ControllerRun:
        """Re-run the controller over measured angles, from zero filter state.

        Parameters
        ----------
        theta : array_like, shape (N,)
            Arm angle, rad.
        alpha : array_like, shape (N,)
            Pendulum angle from the upright, rad (``alpha = beta - pi``).
        ts : float
            Sample period, s.
        target_theta, target_alpha, feedforward : array_like, shape (N,), optional
            References (rad) and feedforward voltage (V); zero when omitted.

        Returns
        -------
        ControllerRun
        """
        th = _vec(theta, "theta")
        n = th.size
        al = _vec(alpha, "alpha", n)
        tt = np.zeros(n) if target_theta is None else _vec(target_theta, "target_theta", n)
        ta = np.zeros(n) if target_alpha is None else _vec(target_alpha, "target_alpha", n)
        ff = np.zeros(n) if feedforward is None else _vec(feedforward, "feedforward", n)
        g, c = self.filter_coefficients(ts)
        e_th = th - tt
        e_al = al - ta
        # The recursion is a first-order IIR filter; scipy.signal.lfilter would do, but a plain loop
        # keeps the arithmetic order of the logged controller (agreement to 1e-14 V).
        dth = _deriv(e_th, g, c)
        dal = _deriv(e_al, g, c)
        co = self.kp_theta * e_th + self.kd_theta * dth + self.kp_alpha * e_al + self.kd_alpha * dal
        pi_ = np.clip(co + ff, -self.u_max, self.u_max)
        sat = np.where(co + ff > self.u_max, 1.0, np.where(co + ff < -self.u_max, -1.0, 0.0))
        return ControllerRun(co, pi_, sat, dth, dal)


def _deriv(e: NDArray[np.float64], g: float, c: float) -> NDArray[np.float64]:
    y = np.empty_like(e)
    yp = 0.0
    ep = 0.0
    for k in range(e.size):
        yp = c * (yp + g * (e[k] - ep))
        ep = e[k]
        y[k] = yp
    return y


def _vec(x: ArrayLike, name: str, n: int | None = None) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise InvalidInputError(f"{name} must be a non-empty 1-D array, got shape {a.shape}")
    if n is not None and a.size != n:
        raise InvalidInputError(f"{name} must have {n} samples like theta, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} has non-finite samples")
    return a
