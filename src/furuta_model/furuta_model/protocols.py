"""Identification protocols for real, closed-loop data, with the physical Furuta structure.

The paper's free-run output error cannot fit a pendulum balanced at its unstable upright by a
controller: replaying the logged voltage open loop diverges for any model error. Three protocols
make such data identifiable; each is a :class:`~furuta_model.structure.ModelStructure` (``name``,
``param_names``, ``bounds``, ``cost``, ``predict``, ``to_dict``, ``base_params``), so the
identification pipeline can use them, and each also has ``residuals`` for a least-squares fit
(:func:`fit`):

* :class:`ClosedLoop` -- *closed-loop output error*: the controller that ran (read from the
  experiment, see :func:`furuta_model.io.csv_import.controller_of`, or given) is simulated in the
  loop from the logged references and feedforward; the simulation starts at ``start_time``
  (default 0.5 s, after the saturated start) from the measured state (angles as measured, rates from
  a zero-phase smoothed derivative, :class:`Smoothing`) and the controller's derivative-filter
  states obtained by running it over the measured record up to that sample; the delay line holds
  the logged plant inputs. Predicts theta and beta; parameters: all of :data:`PHYS_NAMES`.
  With ``lead_in`` (a quiet window before ``start_time``), constants of each run (the pendulum
  encoder's zero, the arm's holding offset: :data:`LEAD_IN_ESTIMATES`) are estimated from that run's
  own lead-in, the same way for every run, like its initial state (:func:`lead_in_means`).
* :class:`ShootingPendulum` -- *multiple shooting of the pendulum*: re-initialised from the measured
  ``(beta, beta_dot)`` every ``horizon`` samples (default 50) and driven by the measured arm
  velocity and acceleration (zero-phase low-pass ``accel_cutoff``, default 12 Hz). The initial
  angle is by default the smoothed one (``initial_angle="smoothed"``: half an encoder count of
  error in a raw initial angle grows over a window near the unstable upright; measured on the
  training runs, 96.9 % against 96.3 % with the raw angle).
  Parameters: :data:`PEND_NAMES`.
* :class:`ShootingServo` -- *multiple shooting of the arm*: re-initialised from the measured
  ``(theta, omega)`` every ``horizon`` samples (default 100), driven by the logged applied voltage
  (delayed) and the pendulum's measured reaction. Parameters: :data:`SERVO_NAMES`.

The free run (the paper's protocol) is :class:`furuta_model.structure.PaperStructure`.

Multiple-shooting figures are always to be read beside :func:`constant_velocity_baseline` (the
same windows predicted by ``x[s] + (k - s) Ts xdot[s]``): at short horizons that looks good too.

Model and units: :mod:`furuta_model._kernels_real`. ``alpha`` is fixed at 1 (integer-order servo):
on the QUBE-Servo 2 the fitted order is 1.000 once the input delay (about 2 samples) is modelled.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal
from scipy.optimize import least_squares

from . import _kernels_real as _kr
from . import registry as _registry
from .controller import PDController
from .errors import ConfigError, InvalidInputError
from .experiment import Experiment
from .hybrid import Trajectory
from .metrics import DEFAULT_TRANSIENT, fit_percent, rmse, transient_samples
from .params import FurutaParams

__all__ = [
    "PHYS_NAMES", "SERVO_NAMES", "PEND_NAMES", "NOMINAL", "NEUTRAL", "DEFAULT_BOUNDS", "EFFECT_PARAMS", "ALL_EFFECTS",
    "Smoothing", "RealSignals", "real_signals", "ClosedLoop", "ShootingPendulum", "ShootingServo",
    "constant_velocity_baseline", "ProtocolFit", "fit", "fit_per_run", "bound_warnings", "evaluate", "ExperimentScore",
    "RealDataConfig", "RealDataResult", "load_real_config", "identify_real", "PROTOCOL_NAMES",
    "render_markdown", "paper_free_run", "is_real_data_config", "LEAD_IN_ESTIMATES", "lead_in_means", "START_RATES",
]

PHYS_NAMES = _kr.PHYS_NAMES
SERVO_NAMES = _kr.SERVO_NAMES
PEND_NAMES = _kr.PEND_NAMES
BASE_NAMES: tuple[str, ...] = ("a", "b", "gl", "d")

#: Starting values from physics, not from a fit: a QUBE-Servo 2 arm with a 12.9 cm uniform pendulum
#: rod on an 8.5 cm arm gives gl = 3 g / (2 Lp) = 114 s^-2, k_acc = 3 Lr / (2 Lp) = 0.99,
#: k_cf = 0.75 (Quanser's textbook model; the exact slender rod, whose own inertia also turns with the
#: arm, gives 1); the arm's DC gain is of order 20 rad/s/V with a slow pole.
#: The extensions (``k_th`` on) start from their neutral value or a small one; mu = J_p / J_arm is
#: about 0.3 for the same geometry. Each effect's value is its registration's
#: (:class:`furuta_model.registry.Physical`); the base parameters' are here.
BASE_NOMINAL: dict[str, float] = {"a": -1.0, "b": 18.0, "gl": 114.0, "d": 0.1}
#: Search bounds of the base parameters on real machines (gl well above the paper's 80).
BASE_BOUNDS: dict[str, tuple[float, float]] = {"a": (-30.0, -0.01), "b": (1.0, 100.0), "gl": (20.0, 300.0),
                                               "d": (0.0, 5.0)}
_PHYS_SPECS = {s.param: s for s in _registry.specs() if s.physical is not None}
#: Start values of every parameter, in :data:`PHYS_NAMES` order (derived from the registry).
NOMINAL: dict[str, float] = {n: (BASE_NOMINAL[n] if n in BASE_NOMINAL
                                 else _PHYS_SPECS[n].physical.nominal)  # type: ignore[union-attr]
                             for n in PHYS_NAMES}
#: Values at which a parameter is switched off (0 unless listed; the registry's neutral values).
NEUTRAL: dict[str, float] = {n: s.neutral for n, s in _PHYS_SPECS.items() if s.neutral != 0.0}
#: Search bounds for real machines, in :data:`PHYS_NAMES` order: the base's, then each effect's
#: physical bounds (its registration's override where real machines need one, e.g. ``delay``).
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    n: (BASE_BOUNDS[n] if n in BASE_BOUNDS else _PHYS_SPECS[n].physical_bounds) for n in PHYS_NAMES}
#: Effect identifiers -> the parameter they add here (the registry's physical view, same dict object).
EFFECT_PARAMS: dict[str, str] = _registry.EFFECT_PARAMS
#: Every effect the physical structure knows (fixed: its compiled parameter vector is).
ALL_EFFECTS: tuple[str, ...] = tuple(EFFECT_PARAMS)
_BAD_RESIDUAL = 10.0  # rad, per sample, for diverged or invalid parameter sets in least squares


# ------------------------------------------------------------------------------------------------
# measured signals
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
    """

    accel_cutoff: float = 12.0
    velocity_cutoff: float = 30.0
    order: int = 4

    def __post_init__(self) -> None:
        for nm in ("accel_cutoff", "velocity_cutoff"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInputError(f"smoothing.{nm} must be a positive frequency in Hz, got {v!r}")
        if not (isinstance(self.order, int) and 1 <= self.order <= 8):
            raise InvalidInputError(f"smoothing.order must be an integer 1..8, got {self.order!r}")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | None) -> "Smoothing":
        m = dict(m or {})
        unknown = set(m) - {"accel_cutoff", "velocity_cutoff", "order"}
        if unknown:
            raise ConfigError(f"smoothing: unknown keys {sorted(unknown)} (accel_cutoff, velocity_cutoff, order)")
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


# ------------------------------------------------------------------------------------------------
# structures
class _Physical:
    """Shared parameter handling: a full vector over ``_full`` names, free names chosen by effects."""

    _full: tuple[str, ...] = PHYS_NAMES
    protocol: str = ""

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None, effects: Sequence[str] | None,
                 fixed: Mapping[str, float] | None, delay: float, smoothing: Smoothing | Mapping[str, Any] | None,
                 start_time: float, lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = ()
                 ) -> None:
        effects = ALL_EFFECTS if effects is None else tuple(effects)
        unknown = [e for e in effects if e not in ALL_EFFECTS]
        if unknown:
            raise ConfigError(f"unknown effects {unknown} for the physical structure; known {list(ALL_EFFECTS)}")
        self.effects = effects
        on = set(BASE_NAMES) | {EFFECT_PARAMS[e] for e in effects if e in EFFECT_PARAMS}
        self._vals = {n: (NOMINAL[n] if n in on else NEUTRAL.get(n, 0.0)) for n in PHYS_NAMES}
        for k, v in (fixed or {}).items():
            if k not in PHYS_NAMES:
                raise ConfigError(f"fixed: unknown parameter {k!r}; known {list(PHYS_NAMES)}")
            self._vals[k] = float(v)
        self.param_names: tuple[str, ...] = tuple(n for n in self._full if n in on)
        b = {k: tuple(map(float, v)) for k, v in DEFAULT_BOUNDS.items()}
        for k, v in (bounds or {}).items():
            if k not in PHYS_NAMES:
                if k in ("alpha", "k"):
                    continue  # paper-only parameters: not part of this structure
                raise ConfigError(f"bounds: unknown parameter {k!r}; known {list(PHYS_NAMES)}")
            v = tuple(float(t) for t in v)
            if len(v) != 2 or not v[0] < v[1]:
                raise ConfigError(f"bounds.{k} must be [lower, upper] with lower < upper, got {list(v)}")
            b[k] = v  # type: ignore[assignment]
        self.bounds = np.array([b[n] for n in self.param_names], dtype=np.float64)
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not 0 <= delay <= 0.1:
            raise InvalidInputError(f"delay must be a start value in s within [0, 0.1], got {delay!r}")
        if "input_delay" in effects and "delay" not in (fixed or {}):
            self._vals["delay"] = float(delay)
        self.smoothing = smoothing if isinstance(smoothing, Smoothing) else Smoothing.from_mapping(smoothing)
        if not (math.isfinite(start_time) and start_time >= 0):
            raise InvalidInputError(f"start_time must be >= 0 s, got {start_time}")
        self.start_time = float(start_time)
        self.lead_in, self.lead_in_estimate = _check_lead_in(lead_in, lead_in_estimate, self.start_time)
        self._cache: dict[int, Any] = {}

    # -- parameters
    def full_vector(self, x: ArrayLike) -> NDArray[np.float64]:
        """The whole :data:`PHYS_NAMES` vector for a free-parameter vector ``x``."""
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.size != len(self.param_names):
            raise InvalidInputError(f"x must have {len(self.param_names)} entries {self.param_names}, got {x.size}")
        v = dict(self._vals)
        v.update(zip(self.param_names, map(float, x)))
        return np.array([v[n] for n in PHYS_NAMES])

    def _expand(self, X: ArrayLike, names: tuple[str, ...]) -> NDArray[np.float64]:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.ndim != 2 or X.shape[1] != len(self.param_names):
            raise InvalidInputError(f"X must have shape (n, {len(self.param_names)}) in order {self.param_names}, "
                                    f"got {X.shape}")
        base = np.array([self._vals[n] for n in names])
        P = np.tile(base, (X.shape[0], 1))
        for j, n in enumerate(self.param_names):
            P[:, names.index(n)] = X[:, j]
        return np.ascontiguousarray(P)

    def x_init(self, values: Mapping[str, float] | None = None) -> NDArray[np.float64]:
        """A start vector: ``values`` where given, else the nominal values, clipped into the bounds."""
        v = dict(self._vals)
        v.update(values or {})
        x = np.array([v[n] for n in self.param_names])
        return np.clip(x, self.bounds[:, 0], self.bounds[:, 1])

    def to_dict(self, x: NDArray[np.float64]) -> dict[str, float]:
        """Named free-parameter values."""
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.size != len(self.param_names):
            raise InvalidInputError(f"x must have {len(self.param_names)} entries {self.param_names}, got {x.size}")
        return {n: float(v) for n, v in zip(self.param_names, x)}

    def base_params(self, x: NDArray[np.float64]) -> FurutaParams:
        """The paper's six: alpha = 1 (integer order), a, b, gl, d, and k = 0 (the coupling is k_acc)."""
        f = dict(zip(PHYS_NAMES, self.full_vector(x)))
        return FurutaParams(alpha=1.0, a=min(f["a"], -1e-9), b=max(f["b"], 1e-9), gl=max(f["gl"], 1e-9),
                            d=max(f["d"], 0.0), k=0.0)

    def describe(self) -> dict[str, Any]:
        """What a result records about the structure and protocol."""
        return {"name": self.name, "protocol": self.protocol, "param_names": list(self.param_names),
                "effects": list(self.effects),
                "fixed": {n: v for n, v in self._vals.items() if n not in self.param_names},
                "bounds": {n: list(map(float, b)) for n, b in zip(self.param_names, self.bounds)},
                "smoothing": vars(self.smoothing) | {}, "start_time": self.start_time,
                "lead_in": None if self.lead_in is None else list(self.lead_in),
                "lead_in_estimate": list(self.lead_in_estimate),
                **({"per_run_from_lead_in": (
                    f"each run's own means over {self.lead_in[0]:g}-{self.lead_in[1]:g} s, before the "  # type: ignore[index]
                    f"scored window: " + "; ".join(_LEAD_IN_TERMS[n] for n in self.lead_in_estimate))}
                   if self.lead_in_estimate else {})}

    def lead_in_values(self, exp: Experiment) -> tuple[float, float, float]:
        """The run's lead-in means (:func:`lead_in_means`), cached."""
        key = ("lead", id(exp))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        v = lead_in_means(exp, self.lead_in)  # type: ignore[arg-type]
        a, b = (int(round(t / exp.ts)) for t in self.lead_in)  # type: ignore[union-attr]
        for nm in ("feedforward", "target_theta", "target_alpha"):  # the estimate assumes a run at rest there
            x = exp.extras.get(nm)
            if x is not None and np.ptp(np.asarray(x)[a:min(b, exp.n)]) > 1e-9:
                raise InvalidInputError(
                    f"experiment {exp.name!r}: {nm} varies within the lead-in {self.lead_in[0]:g}-{self.lead_in[1]:g} s "  # type: ignore[index]
                    f"(by {np.ptp(np.asarray(x)[a:min(b, exp.n)]):.3g}): per-run constants are estimated where the run "
                    f"only balances; give a quiet lead_in or switch lead_in_estimate off")
        self._cache[key] = (exp, v)  # type: ignore[index]
        return v

    def run_params(self, P: NDArray[np.float64], exp: Experiment, names: tuple[str, ...] = PHYS_NAMES
                   ) -> NDArray[np.float64]:
        """Parameter vectors ``(n, len(names))`` for one run: ``P`` with the run's lead-in estimates
        added (``lead_in_estimate``); ``P`` itself when there are none."""
        if not self.lead_in_estimate:
            return P
        mb, mt, mu = self.lead_in_values(exp)
        Q = np.array(P, dtype=np.float64, copy=True)
        if "grav_off" in self.lead_in_estimate and "grav_off" in names:
            Q[:, names.index("grav_off")] += mb - P[:, names.index("g_th")] * mt
        if "u_off" in self.lead_in_estimate and "u_off" in names:
            Q[:, names.index("u_off")] += P[:, names.index("k_th")] * mt - mu
        return np.ascontiguousarray(Q)

    def _signals(self, exp: Experiment) -> RealSignals:
        key = id(exp)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is exp:
            return hit[1]
        s = real_signals(exp, self.smoothing)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = (exp, s)
        return s

    def _k0(self, exp: Experiment) -> int:
        k0 = transient_samples(exp.ts, self.start_time)
        if k0 >= exp.n - 2:
            raise InvalidInputError(f"experiment {exp.name!r} ({exp.n} samples) is shorter than start_time "
                                    f"{self.start_time} s")
        return k0

    def residuals(self, x: ArrayLike, data: Any) -> NDArray[np.float64]:
        """Weighted prediction errors over the counted samples of every experiment (for least squares)."""
        parts = []
        for e, exp in enumerate(_experiments(data)):
            parts.append(self._residual_one(np.asarray(x, dtype=np.float64), exp, e, data))
        return np.concatenate(parts)


#: Per-run constants a closed-loop run can take from its own lead-in (:class:`ClosedLoop`).
LEAD_IN_ESTIMATES: tuple[str, ...] = ("grav_off", "u_off")
#: Window start rates of multiple shooting: the smoothed central derivative (rate at the sample) or
#: the rate the semi-implicit Euler step carries (the backward difference, ``Ts/2`` earlier).
START_RATES: tuple[str, ...] = ("central", "integrator")
_LEAD_IN_TERMS = {"grav_off": "pendulum zero grav_off + mean(beta - pi) - g_th mean(theta)",
                  "u_off": "arm offset u_off + k_th mean(theta) - mean(u)"}


def lead_in_means(exp: Experiment, window: Sequence[float]) -> tuple[float, float, float]:
    """Means of ``beta - pi``, ``theta`` (rad) and the applied voltage ``u`` (V) over ``[t_a, t_b)`` s.

    Examples
    --------
    >>> import numpy as np
    >>> from furuta_model.experiment import Experiment
    >>> e = Experiment("run", 0.1, np.ones(10), np.zeros(10), np.full(10, np.pi + 0.01))
    >>> [round(v, 6) for v in lead_in_means(e, (0.2, 0.6))]
    [0.01, 0.0, 1.0]
    """
    a, b = (int(round(float(v) / exp.ts)) for v in window)
    b = min(b, exp.n)
    if b - a < 2:
        raise InvalidInputError(f"experiment {exp.name!r}: the lead-in {list(window)} s holds fewer than 2 samples")
    return (float(np.mean(exp.beta[a:b]) - math.pi), float(np.mean(exp.theta[a:b])), float(np.mean(exp.u[a:b])))


def _check_lead_in(lead_in: Sequence[float] | None, estimate: Sequence[str], start_time: float
                   ) -> tuple[tuple[float, float] | None, tuple[str, ...]]:
    est = tuple(str(e) for e in (estimate or ()))
    bad = [e for e in est if e not in LEAD_IN_ESTIMATES]
    if bad:
        raise ConfigError(f"lead_in_estimate: unknown {bad}; known {list(LEAD_IN_ESTIMATES)}")
    if lead_in is None:
        if est:
            raise ConfigError(f"lead_in_estimate {list(est)} needs a lead_in window [t_a, t_b] (s)")
        return None, est
    w = tuple(float(v) for v in lead_in)
    if len(w) != 2 or not (0 <= w[0] < w[1] <= start_time + 1e-12):
        raise ConfigError(f"lead_in must be [t_a, t_b] with 0 <= t_a < t_b <= start_time ({start_time:g} s): the "
                          f"window it is estimated on is never scored; got {list(lead_in)}")
    return (w[0], w[1]), est


class ClosedLoop(_Physical):
    """Closed-loop output error: plant and the logged controller simulated together.

    Parameters
    ----------
    bounds : mapping name -> (lo, hi), optional
        Overrides of :data:`DEFAULT_BOUNDS`.
    effects : sequence of str, optional
        Effects of :data:`ALL_EFFECTS` switched on (default all); the others are fixed at 0.
    fixed : mapping, optional
        Values for parameters that are not searched.
    controller : PDController, optional
        Used for experiments that do not carry their own (``controller_of``); experiments recorded
        under different controllers are each simulated with their own.
    delay : float
        Start value of the input delay in s (the ``input_delay`` effect; fitted like the others).
    start_time : float
        Time (s) the simulation starts from the measured state (default 0.5 s).
    smoothing : Smoothing or mapping
    w_theta, w_beta : float, optional
        Cost weights; default those of the data (``PreparedData.w_theta/w_beta``) else 1 and 10.
    lead_in : (float, float), optional
        A window ``[t_a, t_b]`` (s, ``t_b <= start_time``) in which every run only balances (no
        excitation). Each run's own means over it (:func:`lead_in_means`) give the per-run constants
        named in ``lead_in_estimate``; the window is before the simulation starts, so it is never scored.
    lead_in_estimate : sequence of str
        Of :data:`LEAD_IN_ESTIMATES`: ``grav_off`` -- the pendulum's zero, ``grav_off + mean(beta - pi)
        - g_th mean(theta)``: the balanced pendulum sits at its upright on average, so the run's zero is
        the mean measured angle there (the QUBE's encoder zeroes at power-up, so it differs per run);
        ``u_off`` -- the arm's holding offset, ``u_off + k_th mean(theta) - mean(u)``: at rest on average
        the applied voltage balances the arm's offset and spring. The fitted ``grav_off`` / ``u_off``
        are then a shared correction to that estimate.

    Examples
    --------
    >>> s = ClosedLoop()
    >>> s.param_names[:4]
    ('a', 'b', 'c_arm', 'r_react')
    """

    protocol = "closed-loop"

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, effects: Sequence[str] | None = None,
                 fixed: Mapping[str, float] | None = None, controller: PDController | None = None, delay: float = 0.004,
                 start_time: float = DEFAULT_TRANSIENT, smoothing: Smoothing | Mapping[str, Any] | None = None,
                 w_theta: float | None = None, w_beta: float | None = None, horizon: int | None = None,
                 quantization: float = 0.0, lead_in: Sequence[float] | None = None,
                 lead_in_estimate: Sequence[str] = ()) -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, lead_in, lead_in_estimate)
        if not (math.isfinite(quantization) and quantization >= 0):
            raise InvalidInputError(f"quantization must be >= 0 rad (0: off), got {quantization}")
        self.quantization = float(quantization)
        self.controller = controller
        self.w_theta = w_theta
        self.w_beta = w_beta
        self.horizon = None if horizon is None else _check_int(horizon, "horizon (samples)", 2)
        if self.horizon is None:
            self.name = "physical+closed-loop"
        else:
            self.name = f"physical+closed-loop(restart every {self.horizon})"
            self.protocol = f"closed-loop, restarted from the measurement every {self.horizon} samples"

    def with_horizon(self, horizon: int | None) -> "ClosedLoop":
        """The same structure with another restart horizon (None: one run from the start sample)."""
        c = ClosedLoop(None, effects=self.effects, controller=self.controller,
                       start_time=self.start_time, smoothing=self.smoothing, w_theta=self.w_theta,
                       w_beta=self.w_beta, horizon=horizon, quantization=self.quantization,
                       lead_in=self.lead_in, lead_in_estimate=self.lead_in_estimate)
        c._vals = dict(self._vals)
        c.param_names = self.param_names
        c.bounds = self.bounds.copy()
        c._cache = self._cache
        return c

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["horizon"] = self.horizon
        d["quantization"] = self.quantization
        d["controller"] = None if self.controller is None else self.controller.as_dict()
        d["controller_source"] = "each experiment's own (source/bag), else the config's"
        d["initial_state"] = (f"measured at t = {self.start_time} s: angles as measured, rates from a "
                              f"zero-phase {self.smoothing.velocity_cutoff:g} Hz smoothed derivative; controller "
                              f"filter states from re-running it over the measured record")
        return d

    def _weights(self, data: Any) -> tuple[float, float]:
        wt = self.w_theta if self.w_theta is not None else float(getattr(data, "w_theta", 1.0))
        wb = self.w_beta if self.w_beta is not None else float(getattr(data, "w_beta", 10.0))
        return wt, wb

    def windows(self, exp: Experiment) -> list[tuple[int, int]]:
        """Simulation windows ``[s, e)``: one from the start sample, or restarts every ``horizon``."""
        k0 = self._k0(exp)
        if self.horizon is None:
            return [(k0, exp.n)]
        return [(s, min(s + self.horizon, exp.n)) for s in range(k0, exp.n, self.horizon)]

    def controller_for(self, exp: Experiment) -> PDController:
        """The experiment's own controller, else the structure's; ConfigError if neither."""
        from .io.csv_import import controller_of

        c = controller_of(exp)
        if c is None:
            c = self.controller
        if c is None:
            raise ConfigError(f"experiment {exp.name!r} carries no controller and none is configured: "
                              f"give the closed-loop protocol a controller (config 'controller:')")
        return c

    def _setup(self, exp: Experiment) -> dict[str, Any]:
        key = ("cl", id(exp))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        for nm in ("target_theta", "target_alpha", "feedforward"):
            if nm not in exp.extras:
                raise ConfigError(f"experiment {exp.name!r} lacks the extra signal {nm!r} that the closed-loop "
                                  f"protocol needs (import the CSV with furuta-import-csv --format qube)")
        c = self.controller_for(exp)
        k0 = self._k0(exp)
        s = self._signals(exp)
        tt = np.ascontiguousarray(exp.extras["target_theta"], dtype=np.float64)
        ta = np.ascontiguousarray(exp.extras["target_alpha"], dtype=np.float64)
        ff = np.ascontiguousarray(exp.extras["feedforward"], dtype=np.float64)
        run = c.run(exp.theta, exp.beta - math.pi, ts=exp.ts, target_theta=tt, target_alpha=ta, feedforward=ff)
        g, cc = c.filter_coefficients(exp.ts)
        # filter states after sample k - 1, for a (re)start at any sample k >= 1
        filt_all = np.column_stack([np.r_[0.0, run.d_theta[:-1]], np.r_[0.0, (exp.theta - tt)[:-1]],
                                    np.r_[0.0, run.d_alpha[:-1]], np.r_[0.0, (exp.beta - math.pi - ta)[:-1]]])
        x0_all = np.column_stack([exp.theta, s.omega_v, exp.beta, s.beta_dot_v])
        gains = np.array([c.kp_theta, c.kd_theta, c.kp_alpha, c.kd_alpha, g, cc, c.u_max])
        out = {"k0": k0, "tt": tt, "ta": ta, "ff": ff, "filt": np.ascontiguousarray(filt_all[k0]), "gains": gains,
               "x0": np.ascontiguousarray(x0_all[k0]), "filt_all": filt_all, "x0_all": x0_all}
        self._cache[key] = (exp, out)  # type: ignore[index]
        return out

    def simulate(self, x: ArrayLike, exp: Experiment, x0: ArrayLike | None = None
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], bool]:
        """Closed-loop ``(theta, beta, plant_input, ok)``; measured values before the start sample.

        ``x0`` replaces the state ``(theta, omega, beta, beta_dot)`` at the start sample.
        """
        st = self._setup(exp)
        p = self.run_params(self.full_vector(x)[None], exp)[0]
        k0 = st["k0"]
        x0v = st["x0"] if x0 is None else np.asarray(x0, dtype=np.float64).ravel()
        n = exp.n
        th = np.empty(n)
        be = np.empty(n)
        ub = np.empty(n)
        th[:k0] = exp.theta[:k0]
        be[:k0] = exp.beta[:k0]
        ok = False
        if _kr.valid(p, float(exp.ts)):
            G = st["gains"]
            ok = True
            for s, e in self.windows(exp):
                F = st["filt_all"][s]
                xs = x0v if s == k0 else st["x0_all"][s]
                ok &= bool(_kr.closed_loop_sim(p, st["ff"][:e], st["tt"][:e], st["ta"][:e], exp.u[:e], float(xs[0]),
                                               float(xs[1]), float(xs[2]), float(xs[3]), s, G[0], G[1],
                                               G[2], G[3], G[4], G[5], F[0], F[1], F[2], F[3], G[6], float(exp.ts),
                                               th[:e], be[:e], ub[:e], self.quantization))
                if not ok:
                    th[s:] = be[s:] = ub[s:] = np.nan
                    break
        else:
            th[k0:] = be[k0:] = np.nan
            ub[:] = np.nan
        return th, be, ub, ok

    def cost(self, X: NDArray[np.float64], data: Any, x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Weighted squared errors of theta and beta from the start sample on, ``(n, E)``; inf if invalid."""
        exps = _experiments(data)
        P = self._expand(X, PHYS_NAMES)
        wt, wb = self._weights(data)
        out = np.empty((P.shape[0], len(exps)))
        if x0 is not None or self.horizon is not None:
            X0 = None if x0 is None else np.asarray(x0, dtype=np.float64)
            Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
            for i in range(P.shape[0]):
                for e, exp in enumerate(exps):
                    th, be, _, ok = self.simulate(Xa[i], exp, None if X0 is None else X0[i, e])
                    k = _data_start(data, e, self._k0(exp))
                    out[i, e] = (wt * np.sum((th[k:] - exp.theta[k:]) ** 2) + wb * np.sum((be[k:] - exp.beta[k:]) ** 2)
                                 if ok else np.inf)
            return out
        for e, exp in enumerate(exps):
            st = self._setup(exp)
            n = exp.n
            k = _data_start(data, e, st["k0"])
            G, F = st["gains"], st["filt"]
            one = np.empty((P.shape[0], 1))
            _kr.closed_loop_cost(self.run_params(P, exp), st["ff"][None], st["tt"][None], st["ta"][None], exp.u[None],
                                 exp.theta[None], exp.beta[None], np.array([n], dtype=np.int64), st["x0"][None],
                                 F[None], np.array([k], dtype=np.int64), G[None], float(exp.ts), wt, wb,
                                 one, self.quantization)
            if k != st["k0"]:  # counted samples start later than the simulation: recompute exactly
                for i in range(P.shape[0]):
                    if np.isfinite(one[i, 0]):
                        th, be, _, ok = self.simulate(np.asarray(X)[i], exp)
                        one[i, 0] = wt * np.sum((th[k:] - exp.theta[k:]) ** 2) + wb * np.sum((be[k:] - exp.beta[k:]) ** 2)
            out[:, e] = one[:, 0]
        return out

    def _residual_one(self, x: NDArray[np.float64], exp: Experiment, e: int, data: Any) -> NDArray[np.float64]:
        th, be, _, ok = self.simulate(x, exp)
        k = _data_start(data, e, self._k0(exp))
        wt, wb = self._weights(data)
        if not ok:
            return np.full(2 * (exp.n - k), _BAD_RESIDUAL)
        return np.concatenate([math.sqrt(wt) * (th[k:] - exp.theta[k:]), math.sqrt(wb) * (be[k:] - exp.beta[k:])])

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """Closed-loop prediction as a Trajectory (``u`` = the simulated plant input; rates by central
        differences of the predicted angles). ``memory`` is ignored (integer-order servo)."""
        th, be, ub, ok = self.simulate(x, exp, x0)
        k0 = self._k0(exp)
        ub[:k0] = exp.u[:k0]
        return Trajectory(exp.t, ub, th, np.gradient(th, exp.ts), be, np.gradient(be, exp.ts), float(exp.ts),
                          None, not ok)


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


# ------------------------------------------------------------------------------------------------
# fitting and scoring
@dataclass(frozen=True)
class ProtocolFit:
    """Least-squares fit of a protocol structure.

    Attributes
    ----------
    x : ndarray
        Free parameters in ``param_names`` order.
    params : dict
        The same, named.
    fun : float
        Final cost ``sum(residuals^2)``.
    nfev : int
        Residual evaluations.
    success : bool
    message : str
    warnings : tuple of str
        One per estimate that ended on (within 0.1 % of the range) a bound.
    structure : dict
        ``structure.describe()``.
    """

    x: NDArray[np.float64]
    params: dict[str, float]
    fun: float
    nfev: int
    success: bool
    message: str
    warnings: tuple[str, ...] = ()
    structure: dict[str, Any] = field(default_factory=dict)
    per_run: dict[str, dict[str, float]] = field(default_factory=dict)
    #: Standard errors and correlations from the final Jacobian (``Uncertainty.as_dict()``; empty if none).
    uncertainty: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"params": self.params, "fun": self.fun, "nfev": self.nfev, "success": self.success,
                "message": self.message, "warnings": list(self.warnings), "structure": self.structure,
                "per_run": self.per_run, "uncertainty": self.uncertainty}


def _fit_uncertainty(sol: Any, names: Sequence[str], d: int) -> dict[str, Any]:
    """Jacobian standard errors of a ``least_squares`` solution (one pooled residual variance: the
    protocols' residuals are already weighted per channel). The first ``d`` columns are reported."""
    from .uncertainty import from_jacobian

    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac, dtype=np.float64)
    r = np.asarray(sol.fun, dtype=np.float64)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(r))) or J.shape[0] <= J.shape[1]:
        return {}
    u = from_jacobian(J, r, np.zeros(r.size, dtype=np.int64), tuple(names), np.asarray(sol.x[:d]), d)
    return u.as_dict()


def bound_warnings(names: Sequence[str], x: ArrayLike, bounds: ArrayLike, rel: float = 1e-3) -> tuple[str, ...]:
    """Messages for estimates within ``rel`` of the range from a bound (a bound that may be wrong)."""
    x = np.asarray(x, dtype=np.float64)
    b = np.asarray(bounds, dtype=np.float64)
    out = []
    for n, v, (lo, hi) in zip(names, x, b):
        tol = rel * (hi - lo)
        if v <= lo + tol:
            out.append(f"{n} = {v:.6g} ended on its lower bound {lo:g}: widen the bound or switch the effect off")
        elif v >= hi - tol:
            out.append(f"{n} = {v:.6g} ended on its upper bound {hi:g}: widen the bound or switch the effect off")
    return tuple(out)


def fit(structure: _Physical, data: Any, x_init: ArrayLike | None = None, *, max_nfev: int = 200,
        ftol: float = 1e-10) -> ProtocolFit:
    """Fit a protocol structure by bounded least squares (scipy ``least_squares``, trust region).

    Parameters
    ----------
    structure : ClosedLoop, ShootingPendulum or ShootingServo
    data : sequence of Experiment or PreparedData
        Training experiments.
    x_init : array_like, optional
        Start (default ``structure.x_init()``: physics-based nominal values).
    max_nfev : int
        Residual evaluation budget.

    Returns
    -------
    ProtocolFit
        With a warning per estimate that ended on a bound (also issued as a ``UserWarning``).
    """
    x0 = structure.x_init() if x_init is None else np.asarray(x_init, dtype=np.float64).ravel()
    lo, hi = structure.bounds[:, 0], structure.bounds[:, 1]
    # least_squares needs a strictly interior start
    span = hi - lo
    x0 = np.clip(x0, lo + 1e-6 * span, hi - 1e-6 * span)
    sol = least_squares(structure.residuals, x0, args=(data,), bounds=(lo, hi), x_scale="jac",
                        max_nfev=max_nfev, ftol=ftol, xtol=1e-10)
    warns = bound_warnings(structure.param_names, sol.x, structure.bounds)
    for w in warns:
        warnings.warn(f"{structure.name}: {w}", UserWarning, stacklevel=2)
    return ProtocolFit(sol.x, structure.to_dict(sol.x), float(2 * sol.cost), int(sol.nfev), bool(sol.success),
                       str(sol.message), warns, structure.describe(),
                       uncertainty=_fit_uncertainty(sol, structure.param_names, len(structure.param_names)))


def fit_per_run(structure: _Physical, data: Sequence[Experiment], per_run: Sequence[str],
                x_init: ArrayLike | None = None, start: Mapping[str, Sequence[float]] | None = None, *,
                max_nfev: int = 200, ftol: float = 1e-10) -> ProtocolFit:
    """:func:`fit` with some parameters free per training run (nuisance values, one per run).

    Parameters ``per_run`` (of ``structure.param_names``) take one value per experiment in the fit;
    the others are shared. The returned ``x``/``params`` hold the shared values and, for the
    per-run ones, their mean over the training runs: the value a run not seen in the fit is
    predicted with. ``per_run`` of the result maps each run to its own values. Used where a
    quantity differs from run to run (the pendulum encoder's zero, the arm's offset) and would
    otherwise pull the shared parameters towards whatever absorbs it.

    ``start`` gives per-run start values ``{name: [value per run]}`` (default: ``x_init``'s).
    """
    exps = _experiments(data)
    names = structure.param_names
    unknown = [p for p in per_run if p not in names]
    if unknown:
        raise ConfigError(f"per_run: {unknown} are not free parameters of {structure.name} ({list(names)})")
    pr = [names.index(p) for p in per_run]
    sh = [j for j in range(len(names)) if j not in pr]
    E, m = len(exps), len(pr)
    x0 = structure.x_init() if x_init is None else np.asarray(x_init, dtype=np.float64).ravel()
    P0 = np.tile(x0[pr], (E, 1))
    for i, p in enumerate(per_run):
        if start and p in start and len(start[p]) == E:
            P0[:, i] = np.asarray(start[p], dtype=np.float64)
    lo = np.r_[structure.bounds[sh, 0], np.tile(structure.bounds[pr, 0], E)]
    hi = np.r_[structure.bounds[sh, 1], np.tile(structure.bounds[pr, 1], E)]
    z0 = np.r_[x0[sh], P0.ravel()]
    span = hi - lo
    z0 = np.clip(z0, lo + 1e-6 * span, hi - 1e-6 * span)

    def x_of(z: NDArray[np.float64], e: int) -> NDArray[np.float64]:
        x = np.empty(len(names))
        x[sh] = z[:len(sh)]
        x[pr] = z[len(sh) + e * m:len(sh) + (e + 1) * m]
        return x

    def res(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([structure._residual_one(x_of(z, e), exp, e, data) for e, exp in enumerate(exps)])

    # experiment e's residuals depend on the shared values and its own: a sparse Jacobian, so finite
    # differences perturb every run's nuisance values at once
    sizes = [structure._residual_one(x_of(z0, e), exp, e, data).size for e, exp in enumerate(exps)]
    from scipy.sparse import lil_matrix

    J = lil_matrix((sum(sizes), z0.size), dtype=int)
    r0 = 0
    for e, n in enumerate(sizes):
        J[r0:r0 + n, :len(sh)] = 1
        J[r0:r0 + n, len(sh) + e * m:len(sh) + (e + 1) * m] = 1
        r0 += n
    sol = least_squares(res, z0, bounds=(lo, hi), x_scale="jac", jac_sparsity=J, max_nfev=max_nfev, ftol=ftol,
                        xtol=1e-10)
    Pr = sol.x[len(sh):].reshape(E, m)
    x = np.empty(len(names))
    x[sh] = sol.x[:len(sh)]
    x[pr] = Pr.mean(axis=0)
    warns = bound_warnings([names[j] for j in sh], sol.x[:len(sh)], structure.bounds[sh])
    for w in warns:
        warnings.warn(f"{structure.name}: {w}", UserWarning, stacklevel=2)
    desc = structure.describe()
    desc["per_run"] = {"names": list(per_run), "unseen_runs": "mean over the training runs"}
    return ProtocolFit(x, structure.to_dict(x), float(2 * sol.cost), int(sol.nfev), bool(sol.success),
                       str(sol.message), warns, desc,
                       {exp.name: {p: float(Pr[e, i]) for i, p in enumerate(per_run)} for e, exp in enumerate(exps)},
                       uncertainty=_fit_uncertainty(sol, [names[j] for j in sh], len(sh)))


@dataclass(frozen=True)
class ExperimentScore:
    """Held-out (or training) scores of one experiment under one protocol.

    ``theta_fit``/``beta_fit`` in %, ``theta_rmse``/``beta_rmse`` in rad, NaN where the protocol does
    not predict that signal; ``*_baseline`` the constant-velocity baseline (multiple shooting only).
    """

    name: str
    protocol: str
    theta_fit: float
    theta_rmse: float
    beta_fit: float
    beta_rmse: float
    theta_fit_baseline: float = math.nan
    beta_fit_baseline: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def evaluate(structure: _Physical, x: ArrayLike, experiments: Sequence[Experiment], *,
             transient: float | None = None) -> list[ExperimentScore]:
    """Fit % and RMSE per experiment (samples from ``transient``, default the structure's start time)."""
    tr = structure.start_time if transient is None else transient
    out = []
    nan = math.nan
    for exp in _experiments(experiments):
        ts = exp.ts
        if isinstance(structure, ClosedLoop):
            th, be, _, ok = structure.simulate(x, exp)
            out.append(ExperimentScore(exp.name, structure.protocol,
                                       fit_percent(exp.theta, th, ts=ts, transient=tr) if ok else -math.inf,
                                       rmse(exp.theta, th, ts=ts, transient=tr) if ok else math.inf,
                                       fit_percent(exp.beta, be, ts=ts, transient=tr) if ok else -math.inf,
                                       rmse(exp.beta, be, ts=ts, transient=tr) if ok else math.inf))
        elif isinstance(structure, ShootingPendulum):
            be, ok = structure.predict_signal(x, exp)
            base = structure.baseline(exp)
            out.append(ExperimentScore(exp.name, structure.protocol, nan, nan,
                                       fit_percent(exp.beta, be, ts=ts, transient=tr) if ok else -math.inf,
                                       rmse(exp.beta, be, ts=ts, transient=tr) if ok else math.inf,
                                       beta_fit_baseline=fit_percent(exp.beta, base, ts=ts, transient=tr)))
        elif isinstance(structure, ShootingServo):
            th, ok = structure.predict_signal(x, exp)
            base = structure.baseline(exp)
            out.append(ExperimentScore(exp.name, structure.protocol,
                                       fit_percent(exp.theta, th, ts=ts, transient=tr) if ok else -math.inf,
                                       rmse(exp.theta, th, ts=ts, transient=tr) if ok else math.inf, nan, nan,
                                       theta_fit_baseline=fit_percent(exp.theta, base, ts=ts, transient=tr)))
        else:
            raise InvalidInputError(f"evaluate: unsupported structure {type(structure).__name__}")
    return out


# ------------------------------------------------------------------------------------------------
# the real-data pipeline (config file -> fits -> held-out table)
PROTOCOL_NAMES: tuple[str, ...] = ("free-run", "multiple-shooting", "closed-loop")
_REAL_KEYS = {"protocol", "structure", "effects", "delay", "controller", "start_time", "smoothing",
              "multiple_shooting", "closed_loop", "bounds", "split", "data", "fixed"}


@dataclass(frozen=True)
class RealDataConfig:
    """Configuration of real-data identification (``src/furuta_identifier/config/qube-servo2.yaml``).

    Attributes
    ----------
    protocol : {"closed-loop", "multiple-shooting", "free-run"}
        The protocol whose parameters are the result. ``closed-loop`` runs the multiple-shooting
        fits first (they initialise it); ``multiple-shooting`` stops there; ``free-run`` is the
        paper's structure and protocol (reported for comparison, it fails on closed-loop data).
    structure : {"physical", "paper"}
    effects : tuple of str
        Effects of :data:`ALL_EFFECTS` switched on.
    delay : float
        Start value of the input delay, s (fitted with the ``input_delay`` effect).
    controller : PDController or None
        For experiments that carry none (each imported bag carries its own).
    start_time : float
        Start of every prediction and of the scores, s.
    smoothing : Smoothing
    pendulum_horizon, servo_horizon : int
        Multiple-shooting horizons, samples.
    pendulum_start_rate : str
        The pendulum's multiple-shooting window start rate (:data:`START_RATES`): ``central``, the
        smoothed central derivative; ``integrator``, that rate moved to the one the semi-implicit Euler
        step carries (``rate - Ts/2 d(rate)/dt``; the integrator's rate state is the backward
        difference). The servo's windows keep the central rate.
    curriculum : tuple of (int or None)
        Closed-loop restart horizons fitted in turn (None: one run from ``start_time``, the reported
        closed-loop protocol).
    max_nfev : int
        Least-squares budget per stage.
    per_run : tuple of str
        Closed-loop parameters fitted with one value per training run (:func:`fit_per_run`); a run
        not in the fit is predicted with their mean. Empty: every parameter shared.
    lead_in : (float, float) or None
        A quiet window ``[t_a, t_b]`` (s) in which every run only balances; with it, every protocol
        starts (and is scored) from ``max(start_time, t_b)`` and the constants ``lead_in_estimate``
        (of :data:`LEAD_IN_ESTIMATES`) are estimated per run from that run's own lead-in, train and
        held-out runs alike (:class:`ClosedLoop`). The fitted ``grav_off``/``u_off`` are then a
        shared correction to those estimates.
    lead_in_estimate : tuple of str
    w_theta, w_beta : float
        Closed-loop cost weights.
    bounds : dict
        Overrides of :data:`DEFAULT_BOUNDS`.
    fixed : dict
        Values of parameters not searched.
    train, test : tuple of str
        Default split (file stems), used when the caller gives none.
    data : str, tuple of str or None
        Default data directory, or several (runs of several controllers; each run is looked up in
        them in turn). Relative paths are relative to the repository root.
    """

    protocol: str = "closed-loop"
    structure: str = "physical"
    effects: tuple[str, ...] = ALL_EFFECTS
    delay: float = 0.004
    controller: PDController | None = None
    start_time: float = DEFAULT_TRANSIENT
    smoothing: Smoothing = Smoothing()
    pendulum_horizon: int = 50
    servo_horizon: int = 100
    initial_angle: str = "smoothed"
    pendulum_start_rate: str = "central"
    curriculum: tuple[int | None, ...] = (250, 1000, 3000, None)
    max_nfev: int = 40
    per_run: tuple[str, ...] = ()
    lead_in: tuple[float, float] | None = None
    lead_in_estimate: tuple[str, ...] = ()
    w_theta: float = 1.0
    w_beta: float = 10.0
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    fixed: Mapping[str, float] = field(default_factory=dict)
    train: tuple[str, ...] = ()
    test: tuple[str, ...] = ()
    data: str | tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOL_NAMES:
            raise ConfigError(f"config key 'protocol' must be one of {list(PROTOCOL_NAMES)}, got {self.protocol!r}")
        if self.structure not in ("physical", "paper"):
            raise ConfigError(f"config key 'structure' must be 'physical' or 'paper', got {self.structure!r}")
        bad = [e for e in self.effects if e not in ALL_EFFECTS]
        if bad:
            raise ConfigError(f"config key 'effects': unknown {bad}; known {list(ALL_EFFECTS)}")
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, float)) or not 0 <= self.delay <= 0.1:
            raise ConfigError(f"config key 'delay' must be a start value in s within [0, 0.1], got {self.delay!r}")
        for k, lo in (("pendulum_horizon", 2), ("servo_horizon", 2), ("max_nfev", 1)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"config key {k!r} must be an integer >= {lo}, got {v!r}")
        for h in self.curriculum:
            if h is not None and (isinstance(h, bool) or not isinstance(h, int) or h < 2):
                raise ConfigError(f"config key 'closed_loop.curriculum' entries must be integers >= 2 or null, got {h!r}")
        if self.initial_angle not in ("measured", "smoothed"):
            raise ConfigError(f"config key 'multiple_shooting.initial_angle' must be 'measured' or 'smoothed', "
                              f"got {self.initial_angle!r}")
        if self.pendulum_start_rate not in START_RATES:
            raise ConfigError(f"config key 'multiple_shooting.pendulum_start_rate' must be one of "
                              f"{list(START_RATES)}, got {self.pendulum_start_rate!r}")
        if not self.curriculum or self.curriculum[-1] is not None:
            raise ConfigError("config key 'closed_loop.curriculum' must end with null (the full closed-loop run)")
        on = set(BASE_NAMES) | {EFFECT_PARAMS[e] for e in self.effects}
        try:
            _check_lead_in(self.lead_in, self.lead_in_estimate, max(self.start_time, (self.lead_in or (0, 0))[1]))
        except ConfigError as e:
            raise ConfigError(f"config key 'closed_loop': {e}") from None
        need = {"grav_off": "gravity_offset", "u_off": "input_offset"}
        bad = [need[p] for p in self.lead_in_estimate if p not in on]
        if bad:
            raise ConfigError(f"config key 'closed_loop.lead_in_estimate' needs the effects {bad} switched on")
        bad = [p for p in self.per_run if p not in on or p in self.fixed]
        if bad:
            raise ConfigError(f"config key 'closed_loop.per_run': {bad} are not fitted parameters of the configured "
                              f"structure (switched-on effects' parameters and {list(BASE_NAMES)})")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], *, source: str = "config") -> "RealDataConfig":
        """Build from the YAML mapping (unknown keys raise, naming the key)."""
        if not isinstance(m, Mapping):
            raise ConfigError(f"{source}: must be a mapping, got {type(m).__name__}")
        unknown = sorted(set(m) - _REAL_KEYS)
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {sorted(_REAL_KEYS)})")
        kw: dict[str, Any] = {}
        for k in ("protocol", "structure", "delay", "start_time", "data"):
            if k in m:
                kw[k] = m[k]
        if isinstance(kw.get("data"), (list, tuple)):  # runs of several data sets (one per controller)
            kw["data"] = tuple(str(d) for d in kw["data"])
        if "effects" in m:
            kw["effects"] = tuple(m["effects"] or ())
        if m.get("controller") is not None:
            c = m["controller"]
            if not isinstance(c, Mapping):
                raise ConfigError(f"{source}: 'controller' must be a mapping of gains (kp_theta, kd_theta, "
                                  f"kp_alpha, kd_alpha, tau)")
            kw["controller"] = PDController.from_mapping(c, source=f"{source}: controller")
        try:
            kw["smoothing"] = Smoothing.from_mapping(m.get("smoothing"))
        except (InvalidInputError, TypeError) as e:
            raise ConfigError(f"{source}: smoothing: {e}") from None
        ms = dict(m.get("multiple_shooting") or {})
        for k in ms:
            if k not in ("pendulum_horizon", "servo_horizon", "initial_angle", "pendulum_start_rate"):
                raise ConfigError(f"{source}: unknown key 'multiple_shooting.{k}' (pendulum_horizon, servo_horizon, "
                                  f"initial_angle, pendulum_start_rate)")
        kw.update(ms)
        cl = dict(m.get("closed_loop") or {})
        for k in cl:
            if k not in ("curriculum", "max_nfev", "w_theta", "w_beta", "per_run", "lead_in", "lead_in_estimate"):
                raise ConfigError(f"{source}: unknown key 'closed_loop.{k}' (curriculum, max_nfev, w_theta, w_beta, "
                                  f"per_run, lead_in, lead_in_estimate)")
        if "curriculum" in cl:
            cl["curriculum"] = tuple(cl["curriculum"])
        if "per_run" in cl:
            cl["per_run"] = tuple(str(v) for v in (cl["per_run"] or ()))
        if cl.get("lead_in") is not None:
            try:
                cl["lead_in"] = tuple(float(v) for v in cl["lead_in"])
            except (TypeError, ValueError):
                raise ConfigError(f"{source}: 'closed_loop.lead_in' must be [t_a, t_b] in s") from None
        if "lead_in_estimate" in cl:
            cl["lead_in_estimate"] = tuple(str(v) for v in (cl["lead_in_estimate"] or ()))
        kw.update(cl)
        b = m.get("bounds") or {}
        try:
            kw["bounds"] = {str(k): (float(v[0]), float(v[1])) for k, v in b.items()}
        except (TypeError, ValueError, IndexError, AttributeError):
            raise ConfigError(f"{source}: 'bounds' must map parameter names to [lower, upper]") from None
        kw["fixed"] = {str(k): float(v) for k, v in (m.get("fixed") or {}).items()}
        sp = m.get("split") or {}
        kw["train"] = tuple(str(s) for s in sp.get("train", ()))
        kw["test"] = tuple(str(s) for s in sp.get("test", ()))
        try:
            return cls(**kw)
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None

    def structures(self) -> tuple[ShootingServo, ShootingPendulum, ClosedLoop]:
        """The three physical structures this configuration describes."""
        start = self.start_time if self.lead_in is None else max(self.start_time, self.lead_in[1])
        common = dict(effects=self.effects, fixed=self.fixed, start_time=start, smoothing=self.smoothing,
                      lead_in=self.lead_in, lead_in_estimate=self.lead_in_estimate)
        try:
            sv = ShootingServo(self.bounds, horizon=self.servo_horizon, delay=self.delay,
                               initial_angle=self.initial_angle, **common)  # type: ignore[arg-type]
            pe = ShootingPendulum(self.bounds, horizon=self.pendulum_horizon, delay=self.delay,
                                  initial_angle=self.initial_angle, start_rate=self.pendulum_start_rate,
                                  **common)  # type: ignore[arg-type]
            cl = ClosedLoop(self.bounds, controller=self.controller, delay=self.delay, w_theta=self.w_theta,
                            w_beta=self.w_beta, **common)  # type: ignore[arg-type]
        except InvalidInputError as e:
            raise ConfigError(str(e)) from None
        return sv, pe, cl

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("protocol", "structure", "delay", "start_time", "pendulum_horizon",
                                          "servo_horizon", "initial_angle", "pendulum_start_rate", "max_nfev", "w_theta", "w_beta", "data")}
        d["per_run"] = list(self.per_run)
        d["lead_in"] = None if self.lead_in is None else list(self.lead_in)
        d["lead_in_estimate"] = list(self.lead_in_estimate)
        d["effects"] = list(self.effects)
        d["controller"] = None if self.controller is None else self.controller.as_dict()
        d["smoothing"] = dict(vars(self.smoothing))
        d["curriculum"] = list(self.curriculum)
        d["bounds"] = {k: list(v) for k, v in self.bounds.items()}
        d["fixed"] = dict(self.fixed)
        d["train"], d["test"] = list(self.train), list(self.test)
        return d


def load_real_config(path: str | Any) -> RealDataConfig:
    """Read a real-data configuration YAML (a top-level ``real_data:`` section, or the whole file)."""
    import yaml
    from pathlib import Path

    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
    if isinstance(raw, Mapping) and "real_data" in raw:
        raw = raw["real_data"]
    return RealDataConfig.from_mapping(raw or {}, source=f"config file {p}")


@dataclass(frozen=True)
class RealDataResult:
    """Fits of every protocol on the training runs and their scores on every run.

    Attributes
    ----------
    fits : dict
        ``{"servo": ProtocolFit, "pendulum": ProtocolFit, "closed_loop": ProtocolFit,
        "closed_loop_stages": [ProtocolFit, ...]}`` (those that ran).
    scores : dict
        ``{protocol key: {"train": [ExperimentScore], "test": [ExperimentScore]}}``.
    config : dict
    train, test : tuple of str
    elapsed : float
        Wall time, s.
    """

    fits: dict[str, Any]
    scores: dict[str, dict[str, list[ExperimentScore]]]
    config: dict[str, Any]
    train: tuple[str, ...]
    test: tuple[str, ...]
    elapsed: float

    def summary(self, role: str = "test") -> dict[str, dict[str, float]]:
        """Mean figures per protocol over the ``role`` runs."""
        out: dict[str, dict[str, float]] = {}
        for key, sc in self.scores.items():
            rows = sc.get(role, [])
            if not rows:
                continue
            m: dict[str, float] = {}
            for f in ("theta_fit", "theta_rmse", "beta_fit", "beta_rmse", "theta_fit_baseline", "beta_fit_baseline"):
                v = np.array([getattr(r, f) for r in rows], dtype=float)
                if not np.all(np.isnan(v)):
                    m[f] = float(np.mean(v))
            out[key] = m
        return out

    def as_dict(self) -> dict[str, Any]:
        fits: dict[str, Any] = {}
        for k, v in self.fits.items():
            fits[k] = [f.as_dict() for f in v] if isinstance(v, list) else v.as_dict()
        return {"config": self.config, "train": list(self.train), "test": list(self.test),
                "elapsed_s": self.elapsed, "fits": fits,
                "scores": {k: {r: [s.as_dict() for s in v] for r, v in sc.items()} for k, sc in self.scores.items()},
                "summary_test": self.summary("test"), "summary_train": self.summary("train")}


def identify_real(train: Sequence[Experiment], test: Sequence[Experiment], config: RealDataConfig | None = None,
                  *, progress: Any = None) -> RealDataResult:
    """Identify the physical structure on closed-loop real runs and score every protocol.

    Steps (all on ``train`` only): (1) multiple shooting of the servo (horizon ``servo_horizon``)
    and (2) of the pendulum (``pendulum_horizon``), each by bounded least squares from the
    physics-based :data:`NOMINAL` values; (3) unless ``protocol`` is ``multiple-shooting``, the
    closed-loop output error from (1)+(2) through the restart ``curriculum``, ending with one
    closed-loop run per experiment from ``start_time``. Then every fitted protocol is scored on
    ``train`` and ``test`` (multiple shooting beside its constant-velocity baseline).

    ``progress(stage: str, info: str)`` is called between stages (the CLI prints it).
    """
    import time

    t0 = time.perf_counter()
    cfg = config or RealDataConfig()
    if cfg.structure != "physical":
        raise ConfigError("identify_real fits the physical structure; the paper's structure and free run go "
                          "through furuta_model.identification.identify")
    tr = _experiments(train)
    te = tuple(test)
    say = progress or (lambda stage, info: None)
    sv, pe, cl = cfg.structures()
    fits: dict[str, Any] = {}
    scores: dict[str, dict[str, list[ExperimentScore]]] = {}

    def score(key: str, s: _Physical, x: NDArray[np.float64]) -> None:
        scores[key] = {"train": evaluate(s, x, tr), "test": evaluate(s, x, te) if te else []}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # bound warnings are kept in the fits
        say("servo", f"multiple shooting of the arm, H = {sv.horizon}")
        fits["servo"] = fit(sv, tr)
        score("servo", sv, fits["servo"].x)
        say("pendulum", f"multiple shooting of the pendulum, H = {pe.horizon}")
        fits["pendulum"] = fit(pe, tr)
        score("pendulum", pe, fits["pendulum"].x)
        if cfg.protocol == "closed-loop":
            x = cl.x_init({**fits["servo"].params, **fits["pendulum"].params})
            stages = []
            start: dict[str, list[float]] | None = None
            for h in cfg.curriculum:
                s = cl.with_horizon(h)
                say("closed-loop", f"closed-loop output error, {'one run' if h is None else f'restarts every {h}'}"
                    + (f", {', '.join(cfg.per_run)} per training run" if cfg.per_run else ""))
                if cfg.per_run:
                    f = fit_per_run(s, tr, cfg.per_run, x, start, max_nfev=cfg.max_nfev)
                    start = {p: [f.per_run[e.name][p] for e in tr] for p in cfg.per_run}
                else:
                    f = fit(s, tr, x, max_nfev=cfg.max_nfev)
                stages.append(f)
                x = f.x
            fits["closed_loop_stages"] = stages
            fits["closed_loop"] = stages[-1]
            score("closed_loop", cl, x)
    all_warn = [w for k in ("servo", "pendulum", "closed_loop") if k in fits for w in fits[k].warnings]
    for w in all_warn:
        warnings.warn(w, UserWarning, stacklevel=2)
    return RealDataResult(fits, scores, cfg.as_dict(), tuple(e.name for e in tr), tuple(e.name for e in te),
                          time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------------
# the held-out table as text (the CLIs print or write it)
def paper_free_run(train: Sequence[Experiment], test: Sequence[Experiment], seed: int = 0) -> dict[str, Any]:
    """The paper's structure and protocol (FOGWO 25 x 60 + polish, gl bound widened to 300) for comparison."""
    from .identification import IdentificationConfig, identify

    cfg = IdentificationConfig(seed=seed, bounds={"gl": (5.0, 300.0)}, transient=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = identify(train, test, cfg)
    rows = {"train": [], "test": []}
    for m in res.experiments:
        rows[m.role].append({"name": m.name, "theta_fit": m.theta.fit, "beta_fit": m.beta.fit,
                             "theta_rmse": m.theta.rmse, "beta_rmse": m.beta.rmse})
    return {"params": res.params.as_dict(), "scores": rows, "warnings": list(res.warnings)}


def _f(v: float, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "diverged"
    return f"{v:.{nd}f}"


def _table(result, paper=None) -> str:
    s = result.summary("test")
    st = result.summary("train")
    lines = ["| protocol (held-out runs: mean of {n}) | theta fit % | theta RMSE (deg) | beta fit % | "
             "beta RMSE (deg) | baseline theta fit % | baseline beta fit % | held-out median theta / beta fit % | "
             "train theta / beta fit % |".format(n=len(result.test)),
             "|---|---|---|---|---|---|---|---|---|"]
    names = {"closed_loop": "closed loop (PD controller in the loop, one run from 0.5 s)",
             "servo": f"multiple shooting, servo (H = {result.config['servo_horizon']})",
             "pendulum": f"multiple shooting, pendulum (H = {result.config['pendulum_horizon']})"}
    deg = 180.0 / math.pi
    for k in ("closed_loop", "servo", "pendulum"):
        if k not in s:
            continue
        m, t = s[k], st.get(k, {})
        rows = result.scores[k]["test"]
        med = {f: float(np.median([getattr(r, f) for r in rows])) for f in ("theta_fit", "beta_fit")}
        lines.append(f"| {names[k]} | {_f(m.get('theta_fit', math.nan))} | "
                     f"{_f(m.get('theta_rmse', math.nan) * deg, 2)} | {_f(m.get('beta_fit', math.nan))} | "
                     f"{_f(m.get('beta_rmse', math.nan) * deg, 2)} | {_f(m.get('theta_fit_baseline', math.nan))} | "
                     f"{_f(m.get('beta_fit_baseline', math.nan))} | {_f(med['theta_fit'])} / {_f(med['beta_fit'])} | "
                     f"{_f(t.get('theta_fit', math.nan))} / "
                     f"{_f(t.get('beta_fit', math.nan))} |")
    if paper is not None:
        te = paper["scores"]["test"]
        mt = lambda f: float(np.mean([r[f] for r in te])) if te else math.nan  # noqa: E731
        tr = paper["scores"]["train"]
        mtr = lambda f: float(np.mean([r[f] for r in tr])) if tr else math.nan  # noqa: E731
        lines.append(f"| free run, paper's structure (FOGWO + polish) | {_f(mt('theta_fit'))} | "
                     f"{_f(mt('theta_rmse') * deg, 2)} | {_f(mt('beta_fit'))} | {_f(mt('beta_rmse') * deg, 2)} | - | - | "
                     f"{_f(float(np.median([r['theta_fit'] for r in te])))} / "
                     f"{_f(float(np.median([r['beta_fit'] for r in te])))} | "
                     f"{_f(mtr('theta_fit'))} / {_f(mtr('beta_fit'))} |")
    return "\n".join(lines)


def _per_run_table(result) -> str:
    lines = ["| run | role | CL theta % | CL beta % | MS servo theta % (baseline) | MS pendulum beta % (baseline) |",
             "|---|---|---|---|---|---|"]
    for role, names in (("train", result.train), ("test", result.test)):
        for i, n in enumerate(names):
            def g(k, f):
                sc = result.scores.get(k, {}).get(role, [])
                return getattr(sc[i], f) if i < len(sc) else math.nan
            lines.append(f"| {n} | {role} | {_f(g('closed_loop', 'theta_fit'))} | {_f(g('closed_loop', 'beta_fit'))} | "
                         f"{_f(g('servo', 'theta_fit'))} ({_f(g('servo', 'theta_fit_baseline'))}) | "
                         f"{_f(g('pendulum', 'beta_fit'))} ({_f(g('pendulum', 'beta_fit_baseline'))}) |")
    return "\n".join(lines)


def _params_table(result) -> str:
    lines = ["| parameter | servo MS | pendulum MS | closed loop | bounds |", "|---|---|---|---|---|"]
    b = dict(DEFAULT_BOUNDS)
    b.update({k: tuple(v) for k, v in result.config["bounds"].items()})
    for n in PHYS_NAMES:
        vals = [result.fits[k].params.get(n, math.nan) if k in result.fits else math.nan
                for k in ("servo", "pendulum", "closed_loop")]
        if all(math.isnan(v) for v in vals):
            continue  # switched off in every protocol
        lines.append(f"| {n} | " + " | ".join(_f(v, 4) for v in vals) + f" | [{b[n][0]:g}, {b[n][1]:g}] |")
    return "\n".join(lines)



def render_markdown(result: RealDataResult, paper: Mapping[str, Any] | None = None) -> str:
    """The held-out table, the per-run table, the parameters and the warnings, as Markdown text.

    ``paper`` is :func:`paper_free_run`'s output (the paper's structure under free run), or None.
    """
    md = ["## Held-out figures", "", _table(result, paper), "", "## Per run", "", _per_run_table(result), "",
          "## Parameters (fitted on the training runs)", "", _params_table(result), ""]
    warn = [w for k in ("servo", "pendulum", "closed_loop") if k in result.fits for w in result.fits[k].warnings]
    if warn:
        md += ["## Warnings", ""] + [f"- {w}" for w in warn] + [""]
    md.append(f"Elapsed {result.elapsed:.0f} s for the physical protocols (timings on a shared machine are noisy).")
    return "\n".join(md)


def is_real_data_config(path: str | Any) -> bool:
    """True if a YAML file holds a ``real_data:`` section (for ``furuta-identify --config``)."""
    import yaml
    from pathlib import Path

    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(raw, Mapping) and "real_data" in raw
