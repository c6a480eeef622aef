"""Multiple shooting of one subsystem of the physical structure (:class:`ShootingPendulum`,
:class:`ShootingServo`) and the constant-velocity baseline its figures are read beside.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _kernels_real as _kr
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..hybrid import Trajectory
from ..metrics import DEFAULT_TRANSIENT
from .parameters import PEND_NAMES, PHYS_NAMES, SERVO_NAMES, _BAD_RESIDUAL
from .physical import _Physical
from .signals import Smoothing, _check_int, _data_start, _experiments


#: Window start rates of multiple shooting: the smoothed central derivative (rate at the sample) or
#: the rate the semi-implicit Euler step carries (the backward difference, ``Ts/2`` earlier).
START_RATES: tuple[str, ...] = ("central", "integrator")



class _Shooting(_Physical):
    subsystem = ""

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None, effects: Sequence[str] | None,
                 fixed: Mapping[str, float] | None, delay: float, smoothing: Smoothing | Mapping[str, Any] | None,
                 start_time: float, horizon: int, initial_angle: str = "measured",
                 lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = (),
                 start_rate: str = "central") -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, lead_in, lead_in_estimate)
        self.horizon = _check_int(horizon, "horizon (samples)", 2)
        if start_rate not in START_RATES:
            raise InvalidInputError(f"start_rate must be one of {list(START_RATES)}, got {start_rate!r}")
        self.start_rate = start_rate
        if initial_angle not in ("measured", "smoothed"):
            raise InvalidInputError(f"initial_angle must be 'measured' or 'smoothed', got {initial_angle!r}")
        self.initial_angle = initial_angle
        self.name = f"physical+multiple-shooting({self.subsystem}, H={self.horizon})"
        self.protocol = f"multiple-shooting ({self.subsystem}, H = {self.horizon} samples)"

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["subsystem"] = self.subsystem
        d["horizon"] = self.horizon
        d["initial_angle"] = self.initial_angle
        d["start_rate"] = self.start_rate
        return d

    def _rate0(self, exp: Experiment, rate: NDArray[np.float64]) -> NDArray[np.float64]:
        """Window start rates: the smoothed central derivative ``rate``, or (``start_rate="integrator"``)
        the rate the semi-implicit Euler step carries, ``rate - Ts/2 d(rate)/dt``."""
        if self.start_rate == "central":
            return rate
        key = ("rate0", id(exp), id(rate))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        v = np.ascontiguousarray(rate - 0.5 * exp.ts * np.gradient(rate, exp.ts))
        self._cache[key] = (exp, v)  # type: ignore[index]
        return v

    def windows(self, exp: Experiment) -> list[tuple[int, int]]:
        """The shooting windows ``[s, e)`` of an experiment."""
        k0 = self._k0(exp)
        return [(s, min(s + self.horizon, exp.n)) for s in range(k0, exp.n, self.horizon)]

    def predict_signal(self, x: ArrayLike, exp: Experiment) -> tuple[NDArray[np.float64], bool]:
        raise NotImplementedError

    def _measured(self, exp: Experiment) -> NDArray[np.float64]:
        raise NotImplementedError

    def _residual_one(self, x: NDArray[np.float64], exp: Experiment, e: int, data: Any) -> NDArray[np.float64]:
        pred, ok = self.predict_signal(x, exp)
        k = _data_start(data, e, self._k0(exp))
        if not ok:
            return np.full(exp.n - k, _BAD_RESIDUAL)
        return pred[k:] - self._measured(exp)[k:]

    def cost(self, X: NDArray[np.float64], data: Any, x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Sum of squared multiple-shooting errors per (set, experiment); ``x0`` is not used (every
        window starts from the measurement)."""
        exps = _experiments(data)
        names = PEND_NAMES if self.subsystem == "pendulum" else SERVO_NAMES
        Q = self._expand(X, names)
        out = np.empty((Q.shape[0], len(exps)))
        for e, exp in enumerate(exps):
            k = _data_start(data, e, self._k0(exp))
            one = np.empty((Q.shape[0], 1))
            self._kernel_cost(Q, exp, one)
            if k != self._k0(exp):
                for i in range(Q.shape[0]):
                    if np.isfinite(one[i, 0]):
                        pred, _ = self.predict_signal(np.asarray(X)[i], exp)
                        one[i, 0] = np.sum((pred[k:] - self._measured(exp)[k:]) ** 2)
            out[:, e] = one[:, 0]
        return out

    def _kernel_cost(self, Q: NDArray[np.float64], exp: Experiment, out: NDArray[np.float64]) -> None:
        raise NotImplementedError



class ShootingPendulum(_Shooting):
    """Multiple shooting of the pendulum: re-initialised every ``horizon`` samples, driven by the
    measured arm motion (see the module docstring). Parameters :data:`PEND_NAMES` (those switched on).

    Examples
    --------
    >>> ShootingPendulum(horizon=50).param_names[:6]
    ('gl', 'd', 'c_pend', 'k_acc', 'k_cf', 'grav_off')
    """

    subsystem = "pendulum"
    _full = PEND_NAMES

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, horizon: int = 50,
                 effects: Sequence[str] | None = None, fixed: Mapping[str, float] | None = None,
                 start_time: float = DEFAULT_TRANSIENT, smoothing: Smoothing | Mapping[str, Any] | None = None,
                 delay: float = 0.004, initial_angle: str = "smoothed", lead_in: Sequence[float] | None = None,
                 lead_in_estimate: Sequence[str] = (), start_rate: str = "central") -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, horizon, initial_angle, lead_in,
                         lead_in_estimate, start_rate)

    def _beta0(self, exp: Experiment) -> NDArray[np.float64]:
        return self._signals(exp).beta_a if self.initial_angle == "smoothed" else exp.beta

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["initial_state"] = (f"every window from the measurement: beta as measured, beta_dot from a zero-phase "
                              f"{self.smoothing.accel_cutoff:g} Hz smoothed derivative; driven by measured arm "
                              f"velocity and acceleration ({self.smoothing.accel_cutoff:g} Hz)")
        return d

    def _measured(self, exp: Experiment) -> NDArray[np.float64]:
        return exp.beta

    def _q(self, x: ArrayLike) -> NDArray[np.float64]:
        f = dict(zip(PHYS_NAMES, self.full_vector(x)))
        return np.array([f[n] for n in PEND_NAMES])

    def predict_signal(self, x: ArrayLike, exp: Experiment) -> tuple[NDArray[np.float64], bool]:
        """Predicted beta (measured before the start sample) and whether the run stayed finite."""
        q = self.run_params(self._q(x)[None], exp, PEND_NAMES)[0]
        s = self._signals(exp)
        out = np.empty(exp.n)
        ok = q[0] > 0 and q[6] > 0 and bool(_kr.ms_pendulum(q, s.theta_dd, s.omega, s.theta_v, self._beta0(exp),
                                                            self._rate0(exp, s.beta_dot), self._k0(exp),
                                                self.horizon, float(exp.ts), out))
        k0 = self._k0(exp)
        out[:k0] = exp.beta[:k0]
        return out, ok

    def _kernel_cost(self, Q: NDArray[np.float64], exp: Experiment, out: NDArray[np.float64]) -> None:
        s = self._signals(exp)
        _kr.ms_pendulum_cost(self.run_params(Q, exp, PEND_NAMES), s.theta_dd[None], s.omega[None], s.theta_v[None], self._beta0(exp)[None],
                             self._rate0(exp, s.beta_dot)[None],
                             exp.beta[None], np.array([exp.n], dtype=np.int64), self._k0(exp), self.horizon, float(exp.ts), out)

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """Trajectory with the measured theta/omega and the multiple-shooting beta."""
        be, ok = self.predict_signal(x, exp)
        s = self._signals(exp)
        return Trajectory(exp.t, exp.u.copy(), exp.theta.copy(), s.omega.copy(), be, np.gradient(be, exp.ts),
                          float(exp.ts), None, not ok)

    def baseline(self, exp: Experiment) -> NDArray[np.float64]:
        """The constant-velocity baseline on the same windows."""
        return constant_velocity_baseline(self._beta0(exp), self._signals(exp).beta_dot, self.windows(exp), exp.ts)



class ShootingServo(_Shooting):
    """Multiple shooting of the arm: re-initialised every ``horizon`` samples, driven by the logged
    applied voltage (delayed by ``delay``) and the measured pendulum's reaction.

    Examples
    --------
    >>> ShootingServo(horizon=100).param_names[:5]
    ('a', 'b', 'c_arm', 'r_react', 'u_off')
    """

    subsystem = "servo"
    _full = SERVO_NAMES

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, horizon: int = 100,
                 effects: Sequence[str] | None = None, fixed: Mapping[str, float] | None = None, delay: float = 0.004,
                 start_time: float = DEFAULT_TRANSIENT, smoothing: Smoothing | Mapping[str, Any] | None = None,
                 initial_angle: str = "smoothed", lead_in: Sequence[float] | None = None,
                 lead_in_estimate: Sequence[str] = (), start_rate: str = "central") -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, horizon, initial_angle, lead_in,
                         lead_in_estimate, start_rate)

    def _theta0(self, exp: Experiment) -> NDArray[np.float64]:
        return self._signals(exp).theta_v if self.initial_angle == "smoothed" else exp.theta

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["initial_state"] = (f"every window from the measurement: theta as measured, omega from a zero-phase "
                              f"{self.smoothing.velocity_cutoff:g} Hz smoothed derivative; driven by the logged "
                              f"applied voltage")
        return d

    def _measured(self, exp: Experiment) -> NDArray[np.float64]:
        return exp.theta

    def _q(self, x: ArrayLike) -> NDArray[np.float64]:
        f = dict(zip(PHYS_NAMES, self.full_vector(x)))
        return np.array([f[n] for n in SERVO_NAMES])

    def predict_signal(self, x: ArrayLike, exp: Experiment) -> tuple[NDArray[np.float64], bool]:
        """Predicted theta (measured before the start sample) and whether the run stayed finite."""
        q = self.run_params(self._q(x)[None], exp, SERVO_NAMES)[0]
        s = self._signals(exp)
        out = np.empty(exp.n)
        ok = bool(_kr.servo_valid(q, float(exp.ts))) and bool(_kr.ms_servo(q, exp.u, exp.beta, s.beta_dot, s.beta_dd,
                                                          self._theta0(exp), self._rate0(exp, s.omega_v), self._k0(exp), self.horizon,
                                                          float(exp.ts), out))
        k0 = self._k0(exp)
        out[:k0] = exp.theta[:k0]
        return out, ok

    def _kernel_cost(self, Q: NDArray[np.float64], exp: Experiment, out: NDArray[np.float64]) -> None:
        s = self._signals(exp)
        _kr.ms_servo_cost(self.run_params(Q, exp, SERVO_NAMES), exp.u[None], exp.beta[None], s.beta_dot[None], s.beta_dd[None],
                          self._theta0(exp)[None], self._rate0(exp, s.omega_v)[None], exp.theta[None], np.array([exp.n], dtype=np.int64), self._k0(exp),
                          self.horizon, float(exp.ts), out)

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """Trajectory with the multiple-shooting theta and the measured beta."""
        th, ok = self.predict_signal(x, exp)
        s = self._signals(exp)
        return Trajectory(exp.t, exp.u.copy(), th, np.gradient(th, exp.ts), exp.beta.copy(), s.beta_dot.copy(),
                          float(exp.ts), None, not ok)

    def baseline(self, exp: Experiment) -> NDArray[np.float64]:
        """The constant-velocity baseline on the same windows."""
        return constant_velocity_baseline(self._theta0(exp), self._signals(exp).omega_v, self.windows(exp), exp.ts)



def constant_velocity_baseline(y: ArrayLike, ydot: ArrayLike, windows: Sequence[tuple[int, int]],
                               ts: float) -> NDArray[np.float64]:
    """Naive multiple-shooting baseline: in each window ``[s, e)``, ``y[s] + (k - s) ts ydot[s]``.

    Samples outside every window keep the measurement.

    Examples
    --------
    >>> constant_velocity_baseline([0., 1., 5., 9.], [10., 0., 0., 0.], [(0, 2), (2, 4)], 0.1).tolist()
    [0.0, 1.0, 5.0, 5.0]
    """
    y = np.asarray(y, dtype=np.float64)
    yd = np.asarray(ydot, dtype=np.float64)
    out = y.copy()
    for s, e in windows:
        out[s:e] = y[s] + ts * np.arange(e - s) * yd[s]
    return out
