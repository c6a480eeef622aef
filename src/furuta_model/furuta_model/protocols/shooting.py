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
from .parameters import PEND_NAMES, SERVO_NAMES, _BAD_RESIDUAL
from .physical import PhysicalStructure, _Physical
from .signals import Smoothing, _check_int, _data_start, _experiments, _lowpass


#: Window start rates of multiple shooting: the smoothed central derivative (rate at the sample) or
#: the rate the semi-implicit Euler step carries (the backward difference, ``Ts/2`` earlier).
START_RATES: tuple[str, ...] = ("central", "integrator")

#: The arm's motion above the pendulum drive's cut-off, added to the pendulum's multiple-shooting
#: prediction as ``k_acc cos(beta)`` times it (:class:`ShootingPendulum`'s ``fast_arm``): ``none``;
#: ``measured``, the encoder angle less its smoothed copy; ``voltage``, the arm's fast motion from
#: the logged applied voltage through the servo's input gain (``b``, ``delay``, ``r_react`` as the
#: structure holds them, :meth:`ShootingPendulum.with_servo`).
FAST_ARM: tuple[str, ...] = ("none", "measured", "voltage")



class _Shooting(_Physical):
    subsystem = ""
    fast_arm = "none"

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None, effects: Sequence[str] | None,
                 fixed: Mapping[str, float] | None, delay: float | None,
                 smoothing: Smoothing | Mapping[str, Any] | None, start_time: float, horizon: int,
                 initial_angle: str = "measured", lead_in: Sequence[float] | None = None,
                 lead_in_estimate: Sequence[str] = (), start_rate: str = "central",
                 structure: PhysicalStructure | None = None) -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, lead_in, lead_in_estimate, structure)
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
        Q = self._expand(X, self._full)
        out = np.empty((Q.shape[0], len(exps)))
        for e, exp in enumerate(exps):
            k = _data_start(data, e, self._k0(exp))
            one = np.empty((Q.shape[0], 1))
            self._kernel_cost(Q, exp, one)
            if k != self._k0(exp) or self.fast_arm != "none":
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
    measured arm motion (see the module docstring). Parameters: the pendulum's (:data:`PEND_NAMES`) of
    its ``structure`` (a :class:`PhysicalStructure`, or one built from ``bounds``, ``effects``, ``fixed``
    and ``delay``) that are switched on.

    Examples
    --------
    >>> ShootingPendulum(horizon=50).param_names[:6]
    ('gl', 'd', 'c_pend', 'k_acc', 'k_cf', 'grav_off')
    """

    subsystem = "pendulum"
    _full = PEND_NAMES
    _part = "pend_names"
    predicts = ("beta",)  # theta is the measurement that drives it

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, horizon: int = 50,
                 effects: Sequence[str] | None = None, fixed: Mapping[str, float] | None = None,
                 start_time: float = DEFAULT_TRANSIENT, smoothing: Smoothing | Mapping[str, Any] | None = None,
                 delay: float | None = None, initial_angle: str = "smoothed", lead_in: Sequence[float] | None = None,
                 lead_in_estimate: Sequence[str] = (), start_rate: str = "central", fast_arm: str = "none",
                 structure: PhysicalStructure | None = None) -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, horizon, initial_angle, lead_in,
                         lead_in_estimate, start_rate, structure)
        if fast_arm not in FAST_ARM:
            raise InvalidInputError(f"fast_arm must be one of {list(FAST_ARM)}, got {fast_arm!r}")
        self.fast_arm = fast_arm
        self.smoothing = self.smoothing.for_pendulum()  # its own cut-off (smoothing.pendulum_cutoff), if set

    def with_servo(self, values: Mapping[str, float]) -> "ShootingPendulum":
        """A copy whose servo values (``b``, ``delay``, ``r_react``, read by ``fast_arm="voltage"``) are
        ``values``' (a servo fit's ``params``); the pendulum's own parameters are unchanged."""
        import copy

        new = copy.copy(self)
        new._use(self.structure.with_values({k: values[k] for k in ("b", "delay", "r_react") if k in values}))
        new.param_names, new.bounds = self.param_names, self.bounds
        new._cache = {}
        return new

    def _hp(self, x: NDArray[np.float64], ts: float) -> NDArray[np.float64]:
        return x - _lowpass(x, self.smoothing.accel_cutoff, ts, self.smoothing.order)

    def _fast(self, exp: Experiment) -> NDArray[np.float64]:
        """The arm's motion above the drive's cut-off, without the ``k_acc`` factor (see :data:`FAST_ARM`).

        ``measured``: ``theta - lowpass(theta)``. ``voltage``: the part above the cut-off of the double
        integral of ``b u(t - delay)`` (:func:`_fast_double_integral`); :meth:`predict_signal` divides
        it by ``1 - r_react k_acc``. Above the cut-off the arm's damping, spring and friction act on the
        slow motion only, so its fast acceleration is the input's, shared with the pendulum's reaction
        (the joint solve's ``1 - r_react k_acc cos^2 beta``, cos^2 beta ~ 1 near the upright).
        """
        key = ("fast", id(exp))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        ts = float(exp.ts)
        if self.fast_arm == "measured":
            v = self._hp(exp.theta, ts)
        else:
            ud = np.empty(exp.n)
            _kr.delayed_input(np.ascontiguousarray(exp.u, dtype=np.float64), float(self._vals["delay"]), ts, ud)
            v = self._vals["b"] * _fast_double_integral(ud, ts, self.smoothing.accel_cutoff, self.smoothing.order)
        self._cache[key] = (exp, v)  # type: ignore[index]
        return v

    def _beta0(self, exp: Experiment) -> NDArray[np.float64]:
        return self._signals(exp).beta_a if self.initial_angle == "smoothed" else exp.beta

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["initial_state"] = (f"every window from the measurement: beta as measured, beta_dot from a zero-phase "
                              f"{self.smoothing.accel_cutoff:g} Hz smoothed derivative; driven by measured arm "
                              f"velocity and acceleration ({self.smoothing.accel_cutoff:g} Hz)")
        d["fast_arm"] = self.fast_arm
        if self.fast_arm == "measured":
            d["fast_arm_term"] = (f"k_acc cos(beta) (theta - lowpass(theta, {self.smoothing.accel_cutoff:g} Hz)) added "
                                  f"to the predicted beta: the pendulum's response to the arm motion above the "
                                  f"drive's cut-off")
        elif self.fast_arm == "voltage":
            d["fast_arm_term"] = (f"k_acc cos(beta) / (1 - r_react k_acc) times the double integral of b u(t - delay) "
                                  f"above {self.smoothing.accel_cutoff:g} Hz added to the predicted beta: the "
                                  f"pendulum's response to the arm's fast motion, from the logged voltage")
            d["fast_arm_servo"] = {k: float(self._vals[k]) for k in ("b", "delay", "r_react")}
        return d

    def _measured(self, exp: Experiment) -> NDArray[np.float64]:
        return exp.beta

    def _q(self, x: ArrayLike) -> NDArray[np.float64]:
        f = dict(zip(self.structure.names, self.full_vector(x)))
        return np.array([f[n] for n in self._full])

    def predict_signal(self, x: ArrayLike, exp: Experiment) -> tuple[NDArray[np.float64], bool]:
        """Predicted beta (measured before the start sample) and whether the run stayed finite."""
        q = self.run_params(self._q(x)[None], exp, self._full)[0]
        s = self._signals(exp)
        out = np.empty(exp.n)
        ok = q[0] > 0 and q[6] > 0 and bool(self._kr.ms_pendulum(q, s.theta_dd, s.omega, s.theta_v, self._beta0(exp),
                                                            self._rate0(exp, s.beta_dot), self._k0(exp),
                                                self.horizon, float(exp.ts), out))
        k0 = self._k0(exp)
        out[:k0] = exp.beta[:k0]
        if self.fast_arm != "none" and ok:
            # Above the drive's cut-off (12 Hz = 75 rad/s, against sqrt(gl) ~ 11 rad/s) gravity and
            # friction hardly act within a cycle: beta_dd = k_acc cos(beta) theta_dd there, so beta
            # follows k_acc cos(beta) times the arm's fast motion, which the smoothed drive left out.
            g = q[3]
            if self.fast_arm == "voltage":
                den = 1.0 - self._vals["r_react"] * q[3]
                g = q[3] / den if den > 0.05 else 0.0
            out[k0:] += g * np.cos(out[k0:]) * self._fast(exp)[k0:]
        return out, ok

    def _kernel_cost(self, Q: NDArray[np.float64], exp: Experiment, out: NDArray[np.float64]) -> None:
        s = self._signals(exp)
        self._kr.ms_pendulum_cost(self.run_params(Q, exp, self._full), s.theta_dd[None], s.omega[None], s.theta_v[None], self._beta0(exp)[None],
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
    applied voltage (delayed by ``delay``) and the measured pendulum's reaction. Parameters: the arm's
    (:data:`SERVO_NAMES`) of its ``structure`` (as :class:`ShootingPendulum`'s) that are switched on.

    Examples
    --------
    >>> ShootingServo(horizon=100).param_names[:5]
    ('a', 'b', 'c_arm', 'r_react', 'u_off')
    """

    subsystem = "servo"
    _full = SERVO_NAMES
    _part = "servo_names"
    predicts = ("theta",)  # beta is the measurement that drives it

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, horizon: int = 100,
                 effects: Sequence[str] | None = None, fixed: Mapping[str, float] | None = None,
                 delay: float | None = None, start_time: float = DEFAULT_TRANSIENT,
                 smoothing: Smoothing | Mapping[str, Any] | None = None, initial_angle: str = "smoothed",
                 lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = (),
                 start_rate: str = "central", structure: PhysicalStructure | None = None) -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, horizon, initial_angle, lead_in,
                         lead_in_estimate, start_rate, structure)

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
        f = dict(zip(self.structure.names, self.full_vector(x)))
        return np.array([f[n] for n in self._full])

    def predict_signal(self, x: ArrayLike, exp: Experiment) -> tuple[NDArray[np.float64], bool]:
        """Predicted theta (measured before the start sample) and whether the run stayed finite."""
        q = self.run_params(self._q(x)[None], exp, self._full)[0]
        s = self._signals(exp)
        out = np.empty(exp.n)
        ok = bool(self._kr.servo_valid(q, float(exp.ts))) and bool(self._kr.ms_servo(q, exp.u, exp.beta, s.beta_dot, s.beta_dd,
                                                          self._theta0(exp), self._rate0(exp, s.omega_v), self._k0(exp), self.horizon,
                                                          float(exp.ts), out))
        k0 = self._k0(exp)
        out[:k0] = exp.theta[:k0]
        return out, ok

    def _kernel_cost(self, Q: NDArray[np.float64], exp: Experiment, out: NDArray[np.float64]) -> None:
        s = self._signals(exp)
        self._kr.ms_servo_cost(self.run_params(Q, exp, self._full), exp.u[None], exp.beta[None], s.beta_dot[None], s.beta_dd[None],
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



def _fast_double_integral(acc: NDArray[np.float64], ts: float, cutoff: float, order: int) -> NDArray[np.float64]:
    """The part above ``cutoff`` of the double integral of ``acc`` as the semi-implicit Euler step
    integrates it (``x[k+1] - 2 x[k] + x[k-1] = ts^2 acc[k]``), high-passed exactly as ``x -
    lowpass(x)`` (:func:`_lowpass`: the zero-phase Butterworth, ``|H|^2`` of the digital filter). In
    the frequency domain, over the record mirrored at both ends (no jump at its edges), so the double
    integral's drift, which lies below the cut-off, never forms.
    """
    n = acc.size
    if cutoff * ts >= 0.5:  # _lowpass passes everything: nothing lies above the cut-off
        return np.zeros(n)
    x = np.concatenate([acc[::-1], acc, acc[::-1]])
    x = x - x.mean()
    w = 2.0 * np.pi * np.fft.rfftfreq(x.size)[1:]      # rad / sample; the mean (w = 0) is dropped
    wc = 2.0 * np.pi * cutoff * ts
    # 1 - |H_lowpass|^2 of the forward-backward Butterworth (bilinear: tan(w/2) / tan(wc/2))
    hp = 1.0 / (1.0 + (np.tan(wc / 2.0) / np.tan(np.minimum(w, np.pi - 1e-9) / 2.0)) ** (2 * order))
    g = np.zeros(w.size + 1)
    g[1:] = -ts * ts * hp / (4.0 * np.sin(w / 2.0) ** 2)
    return np.fft.irfft(np.fft.rfft(x) * g, x.size)[n:2 * n].copy()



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
