"""Streaming prediction beside live measurements (Node-free; the ROS identifier node is a thin adapter).

A :class:`StreamingPredictor` runs the identified model forward one sample at a time, in step with the
measurements: for every measured sample k it consumes the input ``u[k]`` (V) that drove that sample and
the measured state, and returns the model's predicted ``theta[k], beta[k]`` plus the causally
bias-corrected ``beta[k]`` (Eq. 24–25, updated from the measured beta as it arrives).

Over an uninterrupted stream the output equals the offline computation exactly::

    tr = simulate(params, u, ts=ts, memory=memory, x0=x_meas[0])
    beta_corr = correct_offline(beta_meas, tr.beta, ts=ts, mode="causal")

The predictor (re-)initialises from the measured state on the first sample, and again whenever the
stream is interrupted: a stamp that does not advance (jump back: the source was reset or a bag restarted)
or a gap longer than ``gap_periods`` sample periods (lost messages, a paused source), or a prediction
that diverged. Each such event is reported in :attr:`Prediction.reset_reason` so the caller can log it.

A physical model identified with a lead-in rule (``IdentifiedModel.lead_in``, ``closed_loop.lead_in`` of
its configuration) runs as identified in :class:`HorizonPredictor` and :class:`FreeRunPredictor`: each
run's constants (its pendulum zero) come from its own lead-in, ``t_a .. t_b`` s after the run's first
measurement, by the identification's functions (:func:`furuta_model.protocols.lead_in_means`), and are
swapped in once at ``t_b`` (``lead_in_zero=False``: the fitted values throughout).

Rates: a measured state may lack velocities; they are then estimated from the previous measured sample
(a backward difference), and taken as 0 on the very first sample.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from .bias import DEFAULT_CUTOFF, CausalBiasCorrector
from .errors import FurutaError, InvalidInputError
from .experiment import Experiment
from .initial_state import first_rates, pre_sample_state
from .hybrid import DEFAULT_MEMORY, DEFAULT_TS, Stepper
from .params import FurutaParams, ParamsLike, as_params, check_physical
from .plant import PhysicalPlant, make_plant
from .protocols.lead_in import lead_in_applied, lead_in_means, lead_in_unquiet
from .state_fit import FD_STEP, fd_jacobian, gauss_newton_step, normal_matrix

__all__ = ["Prediction", "StreamingPredictor", "DEFAULT_GAP_PERIODS", "HorizonPredictor", "FreeRunPredictor",
           "make_plant", "make_predictor", "MODES", "DEFAULT_HORIZON", "DEFAULT_WINDOW", "DEFAULT_FREE_RUN_WINDOW",
           "DISTURBANCES", "DEFAULT_DISTURBANCE_WEIGHT", "warm_up", "feed", "DEFAULT_REANCHOR_TOL",
           "ENCODER_QUANTIZATION"]

#: A stamp step longer than this many sample periods counts as a gap (the predictor re-initialises).
DEFAULT_GAP_PERIODS = 5.0


@dataclass(frozen=True)
class Prediction:
    """The predictor's output for one measured sample.

    Attributes
    ----------
    k : int
        Sample index since the last (re-)initialisation (0 on the sample that initialised).
    stamp : float
        Measurement stamp in s (as given).
    theta, omega, beta, beta_dot : float
        Predicted state at this sample (rad, rad/s).
    beta_corrected : float
        Predicted beta plus the causal slow-drift bias estimate (rad), Eq. 24–25.
    bias : float
        The bias estimate added, rad.
    reset_reason : str or None
        Why the predictor re-initialised on this sample from the measured state (``"start"``, a gap, a
        stamp jump back, divergence, an explicit reset), or None when it simply stepped.
    horizon : int
        Samples between the state the prediction started from and this sample (k-step-ahead mode:
        H once the stream is H samples long; 0 in the other modes).
    error_theta, error_beta : float
        Measured minus predicted angle, rad (the residual; NaN in open-loop mode).
    noise_theta, noise_beta : float
        The noise model's correction included in ``theta`` / ``beta`` (horizon mode with a noise model,
        :mod:`furuta_model.noise_model`), rad: the plant model's own prediction is ``theta - noise_theta``;
        0 otherwise.
    """

    k: int
    stamp: float
    theta: float
    omega: float
    beta: float
    beta_dot: float
    beta_corrected: float
    bias: float
    reset_reason: Optional[str] = None
    horizon: int = 0
    error_theta: float = math.nan
    error_beta: float = math.nan
    noise_theta: float = 0.0
    noise_beta: float = 0.0


def _finite(name: str, v: float) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise InvalidInputError(f"{name} must be finite, got {f}")
    return f


class StreamingPredictor:
    """Run the hybrid model forward in step with a measurement stream; detect gaps and resets.

    Parameters
    ----------
    params : FurutaParams, mapping or IdentifiedModel
        Model parameters (typically the identified ones): the paper's six, or an identified model of
        the free-run family (structure ``paper`` or ``effects``, :func:`furuta_model.io.results.load_model`;
        its effects run by :class:`furuta_model.plant.EffectStepper`, its own M).
    ts : float
        Nominal sample period of the stream in s.
    memory : int or None
        GL memory length (None: full memory, growing with time); an IdentifiedModel brings its own.
    gap_periods : float
        A stamp advance larger than ``gap_periods * ts`` is a gap: re-initialise (must be > 1).
    cutoff : float
        Bias low-pass cut-off in Hz (Eq. 24, 0.1 Hz in the paper).

    Examples
    --------
    >>> from furuta_model import PAPER_PARAMS
    >>> sp = StreamingPredictor(PAPER_PARAMS)
    >>> sp.update(0.0, 0.5, theta=0.0, beta=0.0).reset_reason
    'start'
    >>> sp.update(0.002, 0.5, theta=0.0, beta=0.0).reset_reason is None
    True
    """

    def __init__(self, params: ParamsLike, ts: float = DEFAULT_TS, memory: int | None = DEFAULT_MEMORY,
                 gap_periods: float = DEFAULT_GAP_PERIODS, cutoff: float = DEFAULT_CUTOFF) -> None:
        self.ts = _finite("ts", ts)
        if self.ts <= 0:
            raise InvalidInputError(f"ts must be a positive sample period in s, got {ts}")
        self.memory = memory
        gp = _finite("gap_periods", gap_periods)
        if gp <= 1.0:
            raise InvalidInputError(f"gap_periods must be > 1 sample period, got {gap_periods}")
        self.gap_periods = gp
        self.params, self._stepper = self._model(params)
        self._bias = CausalBiasCorrector(ts=self.ts, cutoff=cutoff)
        self._last_stamp: float | None = None
        self._last_meas: tuple[float, float] | None = None
        self._pending_reason: str | None = "start"
        self.n_resets = 0
        self.n_fallbacks = 0

    @property
    def initialised(self) -> bool:
        """True once a sample has initialised the model."""
        return self._last_stamp is not None

    def reset(self, reason: str = "reset requested", new_run: bool = True) -> None:
        """Forget the stream: the next sample re-initialises from its measured state (``new_run``: as
        the other predictors take it; the paper's model has no lead-in constants)."""
        self._last_stamp = None
        self._last_meas = None
        self._pending_reason = reason

    def set_params(self, params: ParamsLike, reason: str = "new parameters") -> None:
        """Swap the model (e.g. freshly identified parameters); re-initialises on the next sample."""
        self.params, self._stepper = self._model(params)
        self.reset(reason)

    def _model(self, params: Any) -> tuple[FurutaParams, Any]:
        """The base six (their alpha, a, b set the pre-sample state) and the stepper of ``params``."""
        from .io.results import IdentifiedModel

        if isinstance(params, IdentifiedModel):
            if params.structure == "physical":
                raise InvalidInputError("the physical structure runs in FreeRunPredictor / HorizonPredictor "
                                        "(make_predictor), not in StreamingPredictor")
            if params.structure == "effects":
                if abs(params.ts - self.ts) > 1e-9 * params.ts:
                    raise InvalidInputError(f"model {params.source} was identified at Ts = {params.ts:g} s; the "
                                            f"stream's ts is {self.ts:g} s")
                self.memory = params.memory
                plant = make_plant(params)
                six = {k: float(params.params[k]) for k in ("alpha", "a", "b", "gl", "d", "k")}
                return FurutaParams(**six), plant.stepper()
            self.memory = params.memory
            params = params.paper_params()
        p = as_params(params)
        check_physical(p.to_array())
        return p, Stepper(p, ts=self.ts, memory=self.memory)

    def _interrupt(self, stamp: float) -> str | None:
        if self._last_stamp is None:
            return self._pending_reason or "start"
        dt = stamp - self._last_stamp
        if dt <= 0.0:
            return f"stamp jumped back or repeated ({self._last_stamp:.6f} s -> {stamp:.6f} s)"
        if dt > self.gap_periods * self.ts:
            return f"gap of {dt:.6f} s (> {self.gap_periods:g} periods of {self.ts:g} s)"
        return None

    def update(self, stamp: float, u: float, *, theta: float, beta: float,
               omega: float | None = None, beta_dot: float | None = None, target_theta: float = 0.0,
               target_alpha: float = 0.0, feedforward: float = 0.0) -> Prediction:
        """Consume one measured sample and the input that drove it; return the prediction.

        (``target_theta``, ``target_alpha``, ``feedforward``: the other modes' loop inputs, unused here.)

        Parameters
        ----------
        stamp : float
            Measurement time in s (sensor or simulation time).
        u : float
            Input voltage applied at this sample, V.
        theta, beta : float
            Measured arm and pendulum angles, rad (beta from downward).
        omega, beta_dot : float, optional
            Measured rates in rad/s; estimated by a backward difference when absent.

        Raises
        ------
        InvalidInputError
            If any value is not finite (the caller drops the sample; the predictor is unchanged).
        """
        stamp = _finite("stamp", stamp)
        u = _finite("u", u)
        th = _finite("theta", theta)
        be = _finite("beta", beta)
        w = None if omega is None else _finite("omega", omega)
        bd = None if beta_dot is None else _finite("beta_dot", beta_dot)
        reason = self._interrupt(stamp)
        if reason is not None:
            if w is None:
                w = 0.0
            if bd is None:
                bd = 0.0
            self._start(reason, (th, w, be, bd), u)
        x = self._stepper.step(u)
        if not all(math.isfinite(v) for v in x) or abs(x[2]) > 1e6 or abs(x[0]) > 1e9:
            # The model blew up (unstable parameters for this input): restart from the measurement.
            if w is None:
                w = (th - self._last_meas[0]) / (stamp - self._last_stamp) if self._last_meas else 0.0
            if bd is None:
                bd = (be - self._last_meas[1]) / (stamp - self._last_stamp) if self._last_meas else 0.0
            reason = "prediction diverged"
            self._start(reason, (th, w, be, bd), u)
            x = self._stepper.step(u)
        corrected = self._bias.update(be, x[2])
        self._last_stamp = stamp
        self._last_meas = (th, be)
        return Prediction(k=self._stepper.k - 1, stamp=stamp, theta=x[0], omega=x[1], beta=x[2],
                          beta_dot=x[3], beta_corrected=corrected, bias=corrected - x[2], reset_reason=reason)

    def _start(self, reason: str, x0: tuple[float, float, float, float], u: float) -> None:
        # x0 is this sample's measurement, with u already acting on omega; the stepper starts from the
        # state before the sample (furuta_model.initial_state)
        p = self.params
        self._stepper.reset(pre_sample_state(p.alpha, p.a, p.b, x0, u, self.ts))
        self._bias.reset()
        self._pending_reason = None
        if reason != "start":
            self.n_resets += 1


# ================================================================================================
# Prediction modes beside the open-loop run: k-step-ahead ("horizon") and model + controller
# ("closed_loop"), over the paper's model or the physical structure of an identified result: the
# windows run on the plant of furuta_model.plant (make_plant), the object the simulator node steps.
MODES: tuple[str, ...] = ("open_loop", "horizon", "closed_loop")
#: Default horizon H (samples) and state-estimation window W (samples) of the k-step-ahead predictor,
#: and the window the closed-loop free run's initial state is estimated over. Chosen on the training runs
#: of the real QUBE-Servo 2 configuration only (``scripts/eval_twin_real.py --split train``, docs/ros.md):
#: horizon-mode beta fit 92.97 / 94.02 / 94.41 / 93.87 % (mean of the 10) at W = 25 / 50 / 100 / 200; the
#: free run's largest beta error over the whole run falls with a longer window (DEFAULT_FREE_RUN_WINDOW).
DEFAULT_HORIZON = 50
DEFAULT_WINDOW = 100
DEFAULT_FREE_RUN_WINDOW = 250
#: The QUBE-Servo 2's encoders: 2048 counts a revolution (rad a count), the measurement's resolution.
ENCODER_QUANTIZATION = 2 * math.pi / 2048
#: The re-anchor guard of :class:`HorizonPredictor`: a window's fit is poor when its RMS residual over the
#: window's measured angles exceeds this many encoder counts (the quantisation noise alone is 1/sqrt(12)
#: of a count RMS, 0.29). The shipped model's window fits on its 16 real runs: at most 2.5 counts from 0.6 s
#: on, up to 13.4 in a run's first 0.4 s (windows reaching back to the stream's first samples); a warm
#: start lost to another basin missed by 10-37 counts at the sample it was caught (docs/ros.md).
DEFAULT_REANCHOR_TOL = 10.0
_QUANT_RMS_COUNTS = 1.0 / math.sqrt(12.0)  # a uniform quantisation error's RMS, counts
#: Slowly varying disturbances the moving-horizon estimate can carry beside the state (the disturbance
#: model of MPC/MHE), each a constant over a window added to a parameter of the physical structure:
#: ``grav_off`` (rad), a pendulum-zero offset (the QUBE's encoder zero differs per power-up; in the
#: loop it is also the controller's upright), ``u_off`` (V), an input (torque) disturbance on the arm.
#: Value: (unit the prior weight is expressed in, finite-difference step).
DISTURBANCES: dict[str, tuple[float, float]] = {"grav_off": (1e-3, 1e-4), "u_off": (1e-2, 1e-3)}
#: Default weight of the disturbance's random-walk prior: on the real training runs (docs/ros.md) u_off at
#: 0.03 left the fits as they were (beta 94.37 against 94.41 %), grav_off + u_off at 0.01 followed the
#: noise (training run T150709, window 50: 92.11 against 93.04 %), 1 all but freezes the estimate; on
#: exact data with planted offsets (the tests) 0.03 moves the u_off estimate by 0.056 V in 1.8 s, 1 by 0.0001 V.
DEFAULT_DISTURBANCE_WEIGHT = 0.03


def _interrupt_reason(last: float | None, stamp: float, ts: float, gap_periods: float,
                      pending: str | None) -> str | None:
    """Why a stream must re-initialise at ``stamp`` (None: it continues)."""
    if last is None:
        return pending or "start"
    dt = stamp - last
    if dt <= 0.0:
        return f"stamp jumped back or repeated ({last:.6f} s -> {stamp:.6f} s)"
    if dt > gap_periods * ts:
        return f"gap of {dt:.6f} s (> {gap_periods:g} periods of {ts:g} s)"
    return None


class _History:
    """The last samples of a stream in contiguous arrays (the window the kernels run over).

    Channels: ``theta, beta, u`` and, for a controller in the loop, ``target_theta, target_alpha,
    feedforward`` and the controller's derivative-filter states after each sample.
    """

    CHANNELS = ("theta", "beta", "u", "tt", "ta", "ff", "y_th", "e_th", "y_al", "e_al", "u_sim")

    def __init__(self, keep: int) -> None:
        self.keep = int(keep)
        self.cap = max(4 * self.keep, 1024)
        self.a = {c: np.zeros(self.cap) for c in self.CHANNELS}
        self.n = 0  # samples held (the newest at n - 1)
        self.total = 0  # samples since the last reset

    def clear(self) -> None:
        self.n = 0
        self.total = 0

    def append(self, **values: float) -> None:
        if self.n == self.cap:  # keep the last `keep` samples, move them to the front
            for v in self.a.values():
                v[: self.keep] = v[self.n - self.keep: self.n]
            self.n = self.keep
        for c, v in values.items():
            self.a[c][self.n] = v
        self.n += 1
        self.total += 1

    def window(self, c: str, i0: int, i1: int) -> NDArray[np.float64]:
        """Samples ``i0 .. i1 - 1`` (indices into the held ones); before the first held sample, 0 V for
        the inputs (as the kernels take the time before a record) and the first value otherwise."""
        if i0 >= 0:
            return self.a[c][i0:i1]
        arr = self.a[c]
        pad = 0.0 if c in ("u", "u_sim", "ff") else arr[0]
        return np.concatenate([np.full(-i0, pad), arr[0:i1]])


def _checked_sample(stamp: float, u: float, theta: float, beta: float, omega: float | None,
                    beta_dot: float | None, target_theta: float, target_alpha: float, feedforward: float
                    ) -> tuple[float, list[float], float | None, float | None]:
    """One measured sample checked finite: stamp, [u, theta, beta, references...], omega, beta_dot."""
    vals = [_finite(n, v) for n, v in (("u", u), ("theta", theta), ("beta", beta), ("target_theta", target_theta),
                                        ("target_alpha", target_alpha), ("feedforward", feedforward))]
    return (_finite("stamp", stamp), vals, None if omega is None else _finite("omega", omega),
            None if beta_dot is None else _finite("beta_dot", beta_dot))


def _pd_filter(g: float, c: float, y: float, e_prev: float, e: float) -> float:
    """One step of the controller's derivative filter ``y[k] = c (y[k-1] + g (e[k] - e[k-1]))``
    (:meth:`furuta_model.controller.PDController.run` is the reference; a test pins the two together)."""
    return c * (y + g * (e - e_prev))


class _LeadIn:
    """A run's lead-in as it streams in: samples from the run's start ``t0`` until ``t0 + t_b``, then
    the :class:`~furuta_model.experiment.Experiment` they make (sample k = the k-th since ``t0``), which
    the identification's own functions read (:func:`~furuta_model.protocols.lead_in_means`)."""

    def __init__(self, t0: float, ts: float, window: tuple[float, float]) -> None:
        self.t0, self.ts = t0, ts
        self.b = int(round(float(window[1]) / ts))
        self.rows: list[tuple[float, ...]] = []

    def add(self, stamp: float, vals: dict[str, float]) -> bool:
        """Take the sample at ``stamp``; True once the lead-in is complete (this sample is past it)."""
        if int(round((stamp - self.t0) / self.ts)) >= self.b:
            return True
        self.rows.append((vals["u"], vals["theta"], vals["beta"], vals["tt"], vals["ta"], vals["ff"]))
        return False

    def experiment(self) -> Experiment:
        r = np.array(self.rows, dtype=np.float64).reshape(-1, 6)
        return Experiment("stream lead-in", self.ts, r[:, 0].copy(), r[:, 1].copy(), r[:, 2].copy(),
                          extras={"target_theta": r[:, 3].copy(), "target_alpha": r[:, 4].copy(),
                                  "feedforward": r[:, 5].copy()})


class _Stream:
    """What the k-step-ahead and the closed-loop predictors share: the input checks, the interruption
    rule, the held history (with the controller's filter states on the measured angles), the
    moving-horizon state estimate."""

    def __init__(self, plant: Any, ts: float, window: int, keep: int, gap_periods: float, iterations: int,
                 disturbance: Sequence[str] = (), disturbance_weight: float = DEFAULT_DISTURBANCE_WEIGHT,
                 model: Any = None, lead_in_zero: bool = True) -> None:
        self.plant = plant
        self.ts = _finite("ts", ts)
        if self.ts <= 0:
            raise InvalidInputError(f"ts must be a positive sample period in s, got {ts}")
        self.window = _check_samples(window, "window", 2)
        self.iterations = _check_samples(iterations, "iterations", 0)
        gp = _finite("gap_periods", gap_periods)
        if gp <= 1.0:
            raise InvalidInputError(f"gap_periods must be > 1 sample period, got {gap_periods}")
        self.gap_periods = gp
        self.h = _History(keep + plant.delay_samples + 2)
        self._last_stamp: float | None = None
        self._pending: str | None = "start"
        self._guess: NDArray[np.float64] | None = None  # state estimate at the next window's start
        self.n_resets = 0
        self.n_fallbacks = 0
        self.jacobian_every = 10
        self._J: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._J_age = 0
        c = getattr(plant, "controller", None)
        self._gc = None if c is None else c.filter_coefficients(self.ts)
        self._init_disturbance(disturbance, disturbance_weight)
        self._init_lead_in(model, lead_in_zero)

    def _init_lead_in(self, model: Any, enabled: bool) -> None:
        """The model's lead-in rule (:attr:`IdentifiedModel.lead_in`), applied when ``enabled``."""
        rule = getattr(model, "lead_in", None) if isinstance(self.plant, PhysicalPlant) else None
        #: The lead-in rule in use, ``(t_a, t_b)`` s after the stream's start, and what it estimates; None: the
        #: fitted constants hold for the whole stream (a model without a rule, or ``lead_in_zero=False``).
        self.lead_in: tuple[float, float] | None = None if (rule is None or not enabled) else tuple(rule)
        est = tuple(getattr(model, "lead_in_estimate", ()) or ())
        self.lead_in_estimate: tuple[str, ...] = est if self.lead_in else ()
        self._fitted_plant = self.plant
        self._li: _LeadIn | None = None
        self.n_lead_in_swaps = 0
        #: The constants in use from this run's lead-in, by name (the value the model runs with, e.g. the
        #: run's ``grav_off`` in rad); empty before ``t_b`` or when the lead-in was refused.
        self.lead_in_values: dict[str, float] = {}
        self.notes: list[tuple[str, str]] = []
        self._li_new_run = False

    def pop_notes(self) -> list[tuple[str, str]]:
        """Events since the last call, ``(level, message)`` with level ``"info"`` or ``"warning"`` (the
        lead-in's model swap and the zero it estimated, or why it kept the fitted one), for the caller to log."""
        out, self.notes = self.notes, []
        return out

    def _lead_in_restart(self, stamp: float) -> None:
        """A new run: the fitted constants again, the lead-in collected afresh from ``stamp``."""
        self.plant = self._fitted_plant  # the stream re-initialises from this sample anyway
        self._J = None
        self.lead_in_values = {}
        self._li = _LeadIn(stamp, self.ts, self.lead_in) if self.lead_in is not None else None  # type: ignore[arg-type]

    def _lead_in_sample(self, stamp: float, vals: dict[str, float]) -> None:
        """Collect one sample of the lead-in; at ``t0 + t_b`` estimate the run's constants and swap once."""
        li = self._li
        if li is None or not li.add(stamp, vals):
            return
        self._li = None
        exp = li.experiment()
        why = lead_in_unquiet(exp, self.lead_in)  # type: ignore[arg-type]
        if why is not None:
            self.notes.append(("warning", f"lead-in zero not applied, the fitted constants kept: {why}"))
            return
        try:
            means = lead_in_means(exp, self.lead_in)  # type: ignore[arg-type]
            p = self._fitted_plant.p
            from ._kernels_real import PHYS_NAMES
            q, shifted = lead_in_applied(p, PHYS_NAMES, self.lead_in_estimate, means)
            new = PhysicalPlant(q, self._fitted_plant.ts, self._fitted_plant.controller, self._fitted_plant.terms)
        except FurutaError as e:
            self.notes.append(("warning", f"lead-in zero not applied, the fitted constants kept: {e}"))
            return
        self.plant = new  # the one swap: every window from here on runs the run's own constants
        self._J = None
        self.n_lead_in_swaps += 1
        self.lead_in_values = {n: float(q[PHYS_NAMES.index(n)]) for n in shifted}
        self._on_model_swap()
        told = ", ".join(f"{n} {v:+.6f}" + (f" rad ({math.degrees(v):+.4f} deg)" if n == "grav_off" else " V")
                         + f", fitted {float(p[PHYS_NAMES.index(n)]):+.6f}" for n, v in self.lead_in_values.items())
        ta, tb = self.lead_in  # type: ignore[misc]
        self.notes.append(("info", f"lead-in {ta:g}-{tb:g} s: the run's {told}; predicting with it from {stamp:.3f} s"))

    def _on_model_swap(self) -> None:
        """What a predictor does when the lead-in swaps its model mid-stream (nothing here)."""

    def _init_disturbance(self, names: Sequence[str], weight: float) -> None:
        names = tuple(str(n) for n in (names or ()))
        bad = [n for n in names if n not in DISTURBANCES]
        if bad or len(set(names)) != len(names):
            raise InvalidInputError(f"disturbance: unknown or repeated {list(names)}; known {list(DISTURBANCES)}")
        if names and not isinstance(self.plant, PhysicalPlant):
            raise InvalidInputError("a disturbance estimate shifts parameters of the physical structure; the paper's "
                                    "model has none of them")
        w = _finite("disturbance_weight", weight)
        if w < 0:
            raise InvalidInputError(f"disturbance_weight must be >= 0, got {weight}")
        self.disturbance = names
        self.disturbance_weight = w
        if names:
            from ._kernels_real import PHYS_NAMES
            self._d_idx = np.array([PHYS_NAMES.index(n) for n in names])
        unit = np.array([DISTURBANCES[n][0] for n in names])
        self._d_fd = np.array([DISTURBANCES[n][1] for n in names])
        # the prior (a random walk: the estimate moves from the previous sample's only as far as the
        # window asks for more than this weight), on the state it is 0 (the warm start is no prior)
        self._prior = np.concatenate([np.zeros(4), (w / unit) ** 2 if names else np.zeros(0)])
        self._d = np.zeros(len(names))
        self._d_before = self._d  # the estimate before the current window's fit

    @property
    def disturbance_estimate(self) -> dict[str, float]:
        """The current disturbance estimate (:data:`DISTURBANCES`, in rad or V), by name."""
        return {n: float(v) for n, v in zip(self.disturbance, self._d)}

    def _params(self, d: NDArray[np.float64] | None = None) -> NDArray[np.float64] | None:
        """The plant's parameter vector with disturbance ``d`` (default the current estimate) added; None
        without a disturbance model (the plant's own)."""
        if not self.disturbance:
            return None
        p = self.plant.p.copy()
        p[self._d_idx] += self._d if d is None else d
        return p

    def reset(self, reason: str = "reset requested", new_run: bool = True) -> None:
        """Forget the stream: the next sample starts afresh from its measured state.

        ``new_run``: the next sample starts a new run, so a lead-in rule (:attr:`lead_in`) takes its
        constants afresh from it; False (e.g. a node catching up after dropped measurements): the run's
        constants stay."""
        self._last_stamp = None
        self._pending = reason
        if new_run:
            self._li_new_run = True

    def _ingest(self, stamp: float, u: float, th: float, be: float, refs: tuple[float, float, float]) -> str | None:
        reason = _interrupt_reason(self._last_stamp, stamp, self.ts, self.gap_periods, self._pending)
        if reason is not None:
            # a new run (the start, a reset, a stamp going back) takes its lead-in afresh; a gap does not
            if self.lead_in is not None and (reason == "start" or self._li_new_run
                                             or reason.startswith("stamp jumped back")):
                self._lead_in_restart(stamp)
            self._li_new_run = False
            self.h.clear()
            self._guess = None
            self._J = None
            self._d = np.zeros(len(self.disturbance))
            self._pending = None
            if reason != "start":
                self.n_resets += 1
        tt, ta, ff = refs
        vals = dict(theta=th, beta=be, u=u, tt=tt, ta=ta, ff=ff)
        if self._gc is not None:  # filter states after this sample, from the measured angles (the real loop's)
            g, c = self._gc
            e_th, e_al = th - tt, (be - math.pi) - ta
            h, n = self.h, self.h.n
            y_th0, e_th0, y_al0, e_al0 = ((h.a["y_th"][n - 1], h.a["e_th"][n - 1], h.a["y_al"][n - 1], h.a["e_al"][n - 1])
                                          if n else (0.0, 0.0, 0.0, 0.0))
            vals.update(y_th=_pd_filter(g, c, y_th0, e_th0, e_th), e_th=e_th, y_al=_pd_filter(g, c, y_al0, e_al0, e_al),
                        e_al=e_al)
        self.h.append(**vals)
        self._last_stamp = stamp
        if self._li is not None:
            self._lead_in_sample(stamp, vals)
        return reason

    def _first_guess(self, i: int, omega: float | None, beta_dot: float | None) -> NDArray[np.float64]:
        a = self.h.a
        return np.array([a["theta"][i], omega or 0.0, a["beta"][i], beta_dot or 0.0])

    def estimate(self, a: int, s: int, x: NDArray[np.float64], *, fresh: bool = False) -> NDArray[np.float64]:
        """Moving-horizon estimate of the state at sample ``a``: Gauss-Newton on the initial state so
        that the model over ``a .. s`` follows the measured angles (``iterations`` steps from ``x``).

        With a ``disturbance`` model the same steps estimate the disturbance too (augmented state,
        constant over the window), under a random-walk prior at the previous sample's estimate
        (``disturbance_weight``: the cost adds ``(weight (d - d_prev) / unit)^2``, unit 1 mrad or 0.01 V,
        :data:`DISTURBANCES`); the new estimate is kept in :attr:`disturbance_estimate`.

        The sensitivity (Jacobian, by forward differences) is refreshed every ``jacobian_every``
        samples and reused in between (the window moves by one sample, the sensitivity hardly): the
        steps stay Gauss-Newton-like, warm-started from the previous sample's estimate. ``fresh``
        (the re-anchor guard's cold start, :class:`HorizonPredictor`): a Jacobian of its own at every
        step, the cached one left as it is, and the disturbance's prior at the estimate before this
        sample's first fit."""
        if s - a < 2:
            return x
        yth = self.h.a["theta"][a: s + 1]
        ybe = self.h.a["beta"][a: s + 1]
        steps = s - a
        nd = len(self.disturbance)
        if fresh:
            d_prev = self._d_before
        else:
            d_prev = self._d_before = self._d
        z = np.concatenate([x, d_prev])
        nz = z.size
        for _ in range(self.iterations):
            p = self._params(z[4:])
            th, be, ok = self.plant.run(self.h, a, z[:4], steps, p=p) if nd else self.plant.run(self.h, a, z, steps)
            if not ok:
                break
            r = np.concatenate([yth - th, ybe - be])
            if fresh or self._J is None or self._J[0].shape[0] != r.size or self._J_age >= self.jacobian_every:
                J = self._jacobian(a, z, steps, th, be)
                if J is None:
                    break
                A = normal_matrix(J, self._prior)
                if not fresh:
                    try:
                        self._J = (J, np.linalg.inv(A + 1e-12 * np.eye(nz)))
                    except np.linalg.LinAlgError:
                        break
                    self._J_age = 0
            if not fresh:
                J, Ainv = self._J
            g = J.T @ r
            if nd:
                g[4:] -= self._prior[4:] * (z[4:] - d_prev)
            dz = gauss_newton_step(A, g) if fresh else Ainv @ g
            if dz is None or not np.all(np.isfinite(dz)):
                break
            z = z + dz
        if not fresh:
            self._J_age += 1
        if nd:
            self._d = z[4:].copy()
        return z[:4]

    def _jacobian(self, a: int, z: NDArray[np.float64], steps: int, th: NDArray[np.float64],
                  be: NDArray[np.float64]) -> NDArray[np.float64] | None:
        nd = len(self.disturbance)

        def run(zj: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
            if nd:
                th2, be2, ok2 = self.plant.run(self.h, a, zj[:4], steps, p=self._params(zj[4:]))
            else:
                th2, be2, ok2 = self.plant.run(self.h, a, zj, steps)
            return (th2, be2) if ok2 else None

        return fd_jacobian(run, z, th, be, np.concatenate([FD_STEP, self._d_fd]) if nd else FD_STEP)

    def _run(self, a: int, x: NDArray[np.float64], steps: int, **kw: Any
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """The plant over held samples from ``a`` with the current disturbance estimate."""
        p = self._params()
        if p is None:
            return self.plant.run(self.h, a, x, steps, **kw)
        return self.plant.run(self.h, a, x, steps, p=p, **kw)


def _check_samples(v: Any, name: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
        raise InvalidInputError(f"{name} must be an integer >= {lo} (samples), got {v!r}")
    return int(v)


class HorizonPredictor(_Stream):
    """k-step-ahead prediction ``y(t | t - H)`` in step with a measurement stream (MATLAB's
    ``predict(sys, data, H)`` for a nonlinear model).

    At each measured sample t: the state at ``s = t - H`` is estimated from the measured angles of the
    ``window`` samples up to s (a moving-horizon fit of the initial state at ``s - window``, the model
    driven by the inputs applied then), and the model, started there and driven by the inputs applied
    since, gives the prediction at t. Only measurements up to ``t - H`` enter the prediction of
    ``y(t)``; the residual ``y(t) - y(t | t - H)`` is what a user watches for a model going stale.
    Until ``H + window`` samples have arrived the horizon and the window are as long as the data allow
    (``Prediction.horizon`` says which). A prediction that does not stay finite is replaced by the
    naive one, ``y(t - H)`` held (counted in :attr:`n_fallbacks`, noted in ``reset_reason``).

    Parameters
    ----------
    model : IdentifiedModel, FurutaParams or mapping
        The paper's model or the free-run structure with effects (driven by the voltage), or a
        physical structure (a ``result.json``).
    horizon : int
        H, samples (50 = 0.1 s at 500 Hz).
    controller : PDController, optional
        The run's controller in the loop inside the window (physical structure): the inputs are then
        the references and the feed-forward of :meth:`update`, the voltage only fills the delay line.
        Without it the model is driven by the applied voltage (open loop).
    window : int
        Samples of measurement the state estimate at each window start is fitted to.
    iterations : int
        Gauss-Newton steps of that estimate per sample (warm-started from the previous sample's; on the
        real training runs 1 to 4 steps give the same fits to 0.01 %, on exact data 2 converge faster).
    disturbance : sequence of str
        Disturbances (:data:`DISTURBANCES`, physical structure) estimated beside the state over each
        window and held over the horizon (the disturbance model of MPC/MHE); default none.
    disturbance_weight : float
        Weight of the disturbance's random-walk prior (:meth:`estimate`); 0: each window alone.
    reanchor_tol : float or None
        The re-anchor guard (the warm start can fall into another basin and, carried sample to sample,
        never come back): a window whose fitted state misses the window's measured angles by more than
        this RMS, in encoder counts (``quantization``), is fitted again from the cold start (the measured
        angles at the window's start, their rates from a quadratic over its first 11 samples, Gauss-Newton
        with a fresh Jacobian each step); the cold fit replaces the warm one when its RMS is lower by more
        than the quantisation noise's (1/sqrt(12) count), counted in :attr:`n_reanchors`
        (:attr:`n_reanchor_checks`: the windows re-fitted). Below the tolerance nothing changes, bit for
        bit; a check costs about 3 updates' work. None: no guard. Default :data:`DEFAULT_REANCHOR_TOL`.
    quantization : float
        The measurement's resolution, rad (default the QUBE's encoders, 2 pi / 2048): the guard's unit.
    noise_model : NoiseModel, "model" or None
        The noise model of the H-ahead errors (:mod:`furuta_model.noise_model`): the prediction adds what
        the plant model's own errors of samples up to t - H say about the error at t (still ``y(t | t - H)``;
        ``Prediction.noise_theta`` / ``noise_beta`` carry the correction). ``"model"`` (default): the first a
        ``result.json`` carries (:attr:`~furuta_model.io.results.IdentifiedModel.noise_models`) that was
        fitted for this horizon, sample period and controller (:attr:`noise_model_note` says why none was
        otherwise); None: the plant model alone. The predictor's state fit and the plant model's
        prediction are the same with and without it.

    Examples
    --------
    >>> import numpy as np
    >>> from furuta_model import PAPER_PARAMS, simulate
    >>> u = 0.3 * np.sin(np.arange(300) * 0.01)
    >>> tr = simulate(PAPER_PARAMS, u, memory=1)  # memory 1: the state is the four numbers, so exact
    >>> hp = HorizonPredictor(PAPER_PARAMS, horizon=20, window=10, memory=1)
    >>> out = [hp.update(0.002 * k, u[k], theta=tr.theta[k], beta=tr.beta[k]) for k in range(300)]
    >>> out[-1].horizon, bool(abs(out[-1].beta - tr.beta[-1]) < 1e-9)
    (20, True)
    """

    def __init__(self, model: Any, *, horizon: int = DEFAULT_HORIZON, ts: float | None = None,
                 memory: int | None = DEFAULT_MEMORY, controller: Any = None, window: int = DEFAULT_WINDOW,
                 iterations: int = 2, gap_periods: float = DEFAULT_GAP_PERIODS, disturbance: Sequence[str] = (),
                 disturbance_weight: float = DEFAULT_DISTURBANCE_WEIGHT, lead_in_zero: bool = True,
                 reanchor_tol: float | None = DEFAULT_REANCHOR_TOL,
                 quantization: float = ENCODER_QUANTIZATION, noise_model: Any = "model") -> None:
        plant = make_plant(model, ts=ts, controller=controller, memory=memory)
        self.horizon = _check_samples(horizon, "horizon", 1)
        super().__init__(plant, plant.ts, window, self.horizon + window + 2, gap_periods, iterations, disturbance,
                         disturbance_weight, model=model, lead_in_zero=lead_in_zero)
        q = _finite("quantization", quantization)
        tol = None if reanchor_tol is None else _finite("reanchor_tol", reanchor_tol)
        if q <= 0 or (tol is not None and tol < 0):
            raise InvalidInputError(f"quantization must be > 0 rad and reanchor_tol >= 0 (counts) or None, got "
                                    f"{quantization}, {reanchor_tol}")
        self.quantization = q
        self.reanchor_tol = tol
        #: Windows whose warm-started fit was poor and re-estimated from the cold start (the better fit kept).
        self.n_reanchor_checks = 0
        #: Of those, the windows where the cold start fitted better and replaced the warm start's estimate.
        self.n_reanchors = 0
        #: The last window's RMS residual of the fitted state against the measured angles, encoder counts.
        self.window_rms_counts = 0.0
        self._set_noise_model(model, noise_model, plant.ts)

    def update(self, stamp: float, u: float, *, theta: float, beta: float, omega: float | None = None,
               beta_dot: float | None = None, target_theta: float = 0.0, target_alpha: float = 0.0,
               feedforward: float = 0.0) -> Prediction:
        """Consume measured sample t (and the input applied at it); return ``y(t | t - H)``.

        The physical structure's step from t - 1 to t uses the input of t - 1 (and earlier, with the
        delay), so ``u`` may be the voltage the controller computes from this very sample; the paper's
        model uses ``u[t]`` (its servo is backward Euler), as the simulator publishes it.
        """
        stamp, vals, w, bd = _checked_sample(stamp, u, theta, beta, omega, beta_dot, target_theta, target_alpha,
                                             feedforward)
        reason = self._ingest(stamp, vals[0], vals[1], vals[2], (vals[3], vals[4], vals[5]))
        h = self.h
        t = h.n - 1
        k = h.total - 1
        s = t - min(self.horizon, k)
        a = s - min(self.window, s - (t - k))
        if self._guess is None or reason is not None:
            self._guess = self._first_guess(a, w, bd)
        x = self.estimate(a, s, self._guess)
        th, be, ok = self._run(a, x, t - a)
        if ok and math.isfinite(th[-1]) and math.isfinite(be[-1]) and s - a >= 2:
            th, be, x = self._guard(a, s, t, x, th, be)
        if ok and math.isfinite(th[-1]) and math.isfinite(be[-1]):
            # warm start of the next sample's window (one sample later): the state there, by the scheme's
            # own differences (theta[k+1] = theta[k] + Ts omega[k+1], the same for beta)
            if t - a >= 1 and a + 1 <= s:
                self._guess = np.array([th[1], (th[1] - th[0]) / self.ts, be[1], (be[1] - be[0]) / self.ts])
            else:
                self._guess = x
            pt, pb = float(th[-1]), float(be[-1])
            pw = float((th[-1] - th[-2]) / self.ts) if th.size > 1 else x[1]
            pbd = float((be[-1] - be[-2]) / self.ts) if be.size > 1 else x[3]
            diverged = False
        else:
            self.n_fallbacks += 1
            self._guess = None
            pt, pb, pw, pbd = float(h.a["theta"][s]), float(h.a["beta"][s]), 0.0, 0.0
            reason = (reason + "; " if reason else "") + "prediction diverged: y(t - H) held"
            diverged = True
        ct = cb = 0.0
        if self._noise is not None:
            if reason is not None:  # a re-initialised stream (or a held fallback) starts its noise state afresh
                self._noise.reset()
            if not diverged:
                ct, cb = self._noise.update(vals[1] - pt, vals[2] - pb)
                pt, pb = pt + ct, pb + cb
        return Prediction(k=k, stamp=stamp, theta=pt, omega=pw, beta=pb, beta_dot=pbd, beta_corrected=pb, bias=0.0,
                          reset_reason=reason, horizon=t - s, error_theta=vals[1] - pt, error_beta=vals[2] - pb,
                          noise_theta=ct, noise_beta=cb)

    def _set_noise_model(self, model: Any, noise_model: Any, ts: float) -> None:
        from .io.results import IdentifiedModel
        from .noise_model import NoiseModel, same_controller

        #: Why none of the model's noise models is used (None: one is, or none was asked for or carried).
        self.noise_model_note: str | None = None
        nm = noise_model
        if isinstance(nm, str) and nm != "model":
            raise InvalidInputError(f"noise_model must be a NoiseModel, 'model' or None, got {nm!r}")
        if nm is not None and not isinstance(nm, (str, NoiseModel)):
            raise InvalidInputError(f"noise_model must be a NoiseModel, 'model' or None, got {type(nm).__name__}")
        ctrl = getattr(self.plant, "controller", None)

        def why_not(m: Any) -> str | None:
            if m.horizon != self.horizon or not math.isclose(m.ts, ts, rel_tol=1e-9):
                return f"fitted for H = {m.horizon} at Ts = {m.ts:g} s, not H = {self.horizon} at Ts = {ts:g} s"
            if not same_controller(m, ctrl):
                return (f"fitted under the controller {dict(m.controller or {})}, not "
                        f"{None if ctrl is None else ctrl.as_dict()} (the errors' model is the loop's)")
            return None

        if isinstance(nm, str):  # the model's own: the first that fits this predictor
            carried = tuple(model.noise_models) if isinstance(model, IdentifiedModel) else ()
            reasons = [why_not(m) for m in carried]
            nm = next((m for m, r in zip(carried, reasons) if r is None), None)
            if nm is None and carried:
                self.noise_model_note = ("the model's noise models do not fit this predictor (" + "; ".join(
                    f"{i}: {r}" for i, r in enumerate(reasons)) + "): the plant model alone predicts")
        elif nm is not None and why_not(nm) is not None:
            raise InvalidInputError(f"the noise model was {why_not(nm)}")
        #: The noise model in use (:mod:`furuta_model.noise_model`), or None.
        self.noise_model = nm
        self._noise = None if nm is None else nm.tracker()

    def _window_sse(self, a: int, s: int, th: NDArray[np.float64], be: NDArray[np.float64]) -> float:
        """Sum of squared residuals of a run from ``a`` against the measured angles over the window ``a .. s``."""
        n = s - a + 1
        rt = self.h.a["theta"][a: s + 1] - th[:n]
        rb = self.h.a["beta"][a: s + 1] - be[:n]
        return float(rt @ rt + rb @ rb)

    def _guard(self, a: int, s: int, t: int, x: NDArray[np.float64], th: NDArray[np.float64],
               be: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The re-anchor guard: a window whose warm-started fit misses the measured angles by more than
        ``reanchor_tol`` encoder counts RMS is estimated afresh from the cold start (the measured angles at
        ``a``, their rates from a quadratic over the window's first samples), Gauss-Newton with a fresh
        Jacobian each step; the estimate that fits the window better is kept. Nothing changes where the
        warm fit is good (its residual is the run already made for the prediction)."""
        sse = self._window_sse(a, s, th, be)
        self.window_rms_counts = math.sqrt(sse / (2 * (s - a + 1))) / self.quantization
        if self.reanchor_tol is None or not self.window_rms_counts > self.reanchor_tol:
            return th, be, x
        self.n_reanchor_checks += 1
        d_warm = self._d
        hist = self.h.a
        w0, bd0 = first_rates(hist["theta"][a: s + 1], hist["beta"][a: s + 1], self.ts)
        xc = self.estimate(a, s, np.array([hist["theta"][a], w0, hist["beta"][a], bd0]), fresh=True)
        thc, bec, okc = self._run(a, xc, t - a)
        if okc and math.isfinite(thc[-1]) and math.isfinite(bec[-1]):
            rms_c = math.sqrt(self._window_sse(a, s, thc, bec) / (2 * (s - a + 1))) / self.quantization
            # better: by more than the quantisation noise's RMS (1/sqrt(12) count); two fits of one basin
            # differ by less (the same poor fit of a window the model cannot follow, e.g. a stream's start)
            if rms_c < self.window_rms_counts - _QUANT_RMS_COUNTS:
                self.n_reanchors += 1
                self._J = None  # the warm start's sensitivity belongs to the other basin
                self.window_rms_counts = rms_c
                return thc, bec, xc
        self._d = d_warm
        return th, be, x


class FreeRunPredictor(_Stream):
    """The physical structure run alongside the stream from one estimated state (a free run): with the
    run's ``controller`` in the loop (mode ``closed_loop``: what model and controller together do,
    driven by the references and the feed-forward) or driven by the applied voltage (open loop).

    The first ``window`` samples fit the initial state (moving-horizon estimate, as
    :class:`HorizonPredictor`); meanwhile the prediction is the model from that estimate. From then
    on the model advances one sample per measurement and never sees a measurement again, unless it
    diverges or the stream is interrupted (re-initialised, ``reset_reason`` says why).
    :meth:`forecast` runs the loop ahead over references that are known in advance.

    Parameters
    ----------
    model : IdentifiedModel
        A physical structure (``result.json`` of a real-data configuration).
    controller : PDController or None
        The controller of the run (``furuta_model.io.csv_import.controller_of``, a controller file).
    disturbance, disturbance_weight
        As :class:`HorizonPredictor`: estimated over the first ``window`` samples, then held.
    """

    def __init__(self, model: Any, *, controller: Any = None, ts: float | None = None,
                 window: int = DEFAULT_FREE_RUN_WINDOW, iterations: int = 3,
                 gap_periods: float = DEFAULT_GAP_PERIODS, disturbance: Sequence[str] = (),
                 disturbance_weight: float = DEFAULT_DISTURBANCE_WEIGHT, lead_in_zero: bool = True) -> None:
        plant = make_plant(model, ts=ts, controller=controller)
        if not isinstance(plant, PhysicalPlant):
            raise InvalidInputError("the free-run predictor steps the physical structure; for the paper's model "
                                    "use StreamingPredictor (open loop)")
        super().__init__(plant, plant.ts, window, window + 4, gap_periods, iterations, disturbance, disturbance_weight,
                         model=model, lead_in_zero=lead_in_zero)
        self.jacobian_every = 1
        self._x: NDArray[np.float64] | None = None  # simulated state at the newest sample
        self._filt: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # after the sample before it
        self._a0 = 0  # the sample (count since the stream started) the initial state is estimated at

    def update(self, stamp: float, u: float, *, theta: float, beta: float, omega: float | None = None,
               beta_dot: float | None = None, target_theta: float = 0.0, target_alpha: float = 0.0,
               feedforward: float = 0.0) -> Prediction:
        """Consume one measured sample; return the free-run prediction at it."""
        stamp, vals, w, bd = _checked_sample(stamp, u, theta, beta, omega, beta_dot, target_theta, target_alpha,
                                             feedforward)
        reason = self._ingest(stamp, vals[0], vals[1], vals[2], (vals[3], vals[4], vals[5]))
        h = self.h
        t = h.n - 1
        h.a["u_sim"][t] = vals[0]  # until the loop is anchored, the delay line holds the applied inputs
        if reason is not None:
            self._x = None
            self._a0 = h.total - 1
            self._guess = self._first_guess(t, w, bd)
        if self._x is None:
            pt, pw, pb, pbd, reason = self._warm(t, reason)
        else:
            pt, pw, pb, pbd, why = self._advance(t)
            if why:
                self.n_resets += 1
                reason = (reason + "; " if reason else "") + why
        return Prediction(k=h.total - 1, stamp=stamp, theta=pt, omega=pw, beta=pb, beta_dot=pbd, beta_corrected=pb,
                          bias=0.0, reset_reason=reason, horizon=h.total - 1 if self._x is not None else 0,
                          error_theta=vals[1] - pt, error_beta=vals[2] - pb)

    def _on_model_swap(self) -> None:
        """The lead-in's swap re-anchors the free run: its state is estimated afresh over the next ``window``
        samples (the model from that estimate meanwhile), as the identification starts the loop at the
        lead-in's end; the history and the controller's filter states stay."""
        h = self.h
        self._x = None
        self._a0 = h.total - 1
        self._guess = self._first_guess(h.n - 1, None, None)

    def _warm(self, t: int, reason: str | None) -> tuple[float, float, float, float, str | None]:
        """Estimate the initial state from the first ``window`` samples (the model from the estimate)."""
        h = self.h
        a = max(self._a0 - (h.total - h.n), 0)  # its index among the held samples
        x = self.estimate(a, t, self._guess)
        self._guess = x
        th, be, ok = self._run(a, x, t - a)
        if not ok:
            return float(h.a["theta"][t]), 0.0, float(h.a["beta"][t]), 0.0, reason
        pw = (th[-1] - th[-2]) / self.ts if t > a else x[1]
        pbd = (be[-1] - be[-2]) / self.ts if t > a else x[3]
        if t - a >= self.window:  # anchored: from here on the model runs free
            self._x = np.array([th[-1], pw, be[-1], pbd])
            self._filt = self._sim_filter(t - 1) if t >= 1 else (0.0, 0.0, 0.0, 0.0)
        return float(th[-1]), float(pw), float(be[-1]), float(pbd), reason

    def _sim_filter(self, j: int) -> tuple[float, float, float, float]:
        """Filter states after sample ``j`` from the measured record (the loop's state when it is anchored)."""
        a = self.h.a
        return (a["y_th"][j], a["e_th"][j], a["y_al"][j], a["e_al"][j])

    def _advance(self, t: int) -> tuple[float, float, float, float, str | None]:
        """One sample of the free run, from the simulated state at t - 1 to t."""
        h = self.h
        x = self._x
        uo = np.empty(2)
        th, be, ok = self._run(t - 1, x, 1, filt=self._filt, u_channel="u_sim", u_out=uo)
        if not ok or not (math.isfinite(th[-1]) and math.isfinite(be[-1])):
            self._x = None
            self._a0 = h.total - 1
            self._guess = self._first_guess(t, None, None)
            self._J = None
            return float(h.a["theta"][t]), 0.0, float(h.a["beta"][t]), 0.0, "prediction diverged: re-initialising"
        h.a["u_sim"][t - 1] = uo[0]
        h.a["u_sim"][t] = uo[1]
        if self._gc is not None:  # the simulated loop's own filter states after t - 1
            g, c = self._gc
            y_th, e_th, y_al, e_al = self._filt
            et, ea = x[0] - h.a["tt"][t - 1], (x[2] - math.pi) - h.a["ta"][t - 1]
            self._filt = (_pd_filter(g, c, y_th, e_th, et), et, _pd_filter(g, c, y_al, e_al, ea), ea)
        self._x = np.array([th[1], (th[1] - th[0]) / self.ts, be[1], (be[1] - be[0]) / self.ts])
        return float(th[1]), float(self._x[1]), float(be[1]), float(self._x[3]), None

    def forecast(self, target_theta: Any, target_alpha: Any, feedforward: Any
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The loop run ahead from the newest simulated sample t over references known in advance.

        ``target_theta``, ``target_alpha``, ``feedforward``: the references of samples t + 1 .. t + H
        (rad, rad, V; a replayed run knows them). Returns the predicted theta, beta at t + 1 .. t + H,
        or None before the free run is anchored or without a controller. The free run itself is
        unchanged.
        """
        if self._x is None or not self.plant.controlled:
            return None
        fut = [np.asarray(v, dtype=np.float64).ravel() for v in (target_theta, target_alpha, feedforward)]
        H = fut[0].size
        if H < 1 or any(f.size != H for f in fut) or not all(np.all(np.isfinite(f)) for f in fut):
            raise InvalidInputError("forecast: the three reference arrays must be finite and of one length >= 1")
        h = self.h
        t = h.n - 1
        D = self.plant.delay_samples
        past = {c: h.window(c, t - D, t + 1) for c in ("u_sim", "tt", "ta", "ff")}
        u = np.ascontiguousarray(np.concatenate([past["u_sim"], np.zeros(H)]))
        tt, ta, ff = (np.ascontiguousarray(np.concatenate([past[c], f])) for c, f in zip(("tt", "ta", "ff"), fut))
        n = u.size
        th, be, ub = np.empty(n), np.empty(n), np.empty(n)
        if not self.plant.call(u, ff, tt, ta, self._x, self._filt, th, be, ub, self._params()):
            return None
        return th[D + 1:], be[D + 1:]


def make_predictor(model: Any, mode: str = "open_loop", *, horizon: int = DEFAULT_HORIZON, controller: Any = None,
                   ts: float | None = None, memory: int | None = DEFAULT_MEMORY,
                   gap_periods: float = DEFAULT_GAP_PERIODS, cutoff: float = DEFAULT_CUTOFF,
                   window: int | None = None, disturbance: Sequence[str] = (),
                   disturbance_weight: float = DEFAULT_DISTURBANCE_WEIGHT, lead_in_zero: bool = True,
                   reanchor_tol: float | None = DEFAULT_REANCHOR_TOL, noise_model: Any = "model") -> Any:
    """The predictor of ``mode`` (:data:`MODES`) for a model (IdentifiedModel, FurutaParams or mapping).

    * ``open_loop``: the model from the first measured state, driven by the voltage
      (:class:`StreamingPredictor` for the paper's model, :class:`FreeRunPredictor` without a
      controller for the physical structure);
    * ``horizon``: :class:`HorizonPredictor` (``controller`` in the loop inside each window, if given);
    * ``closed_loop``: :class:`FreeRunPredictor` with ``controller`` (required; physical structure).

    ``window``: the state-estimation window, samples (None: the mode's default, :data:`DEFAULT_WINDOW`
    in ``horizon``, :data:`DEFAULT_FREE_RUN_WINDOW` for a free run). ``disturbance`` (and its
    ``disturbance_weight``): estimated beside the state in the modes that estimate one (``horizon``,
    ``closed_loop``, ``open_loop`` of a physical structure). ``lead_in_zero``: a physical model identified
    with a lead-in rule (:attr:`~furuta_model.io.results.IdentifiedModel.lead_in`) takes the run's own
    constants from its lead-in, ``t_a .. t_b`` s after the stream's start or a reset, and predicts with them
    from ``t_b`` on (one model swap; the fitted values before); False: the fitted values throughout. A model
    without a rule is unaffected. ``reanchor_tol``: ``horizon``'s re-anchor guard
    (:class:`HorizonPredictor`; encoder counts RMS, None: off); the other modes have none.
    ``noise_model``: ``horizon``'s noise model (:class:`HorizonPredictor`: ``"model"``, the result's own for
    this horizon and controller; None: off; a :class:`~furuta_model.noise_model.NoiseModel`); the other modes
    have none.
    """
    from .io.results import IdentifiedModel

    if mode not in MODES:
        raise InvalidInputError(f"mode must be one of {list(MODES)}, got {mode!r}")
    physical = isinstance(model, IdentifiedModel) and model.structure == "physical"
    if mode == "horizon":
        return HorizonPredictor(model, horizon=horizon, ts=ts, memory=memory, controller=controller,
                                window=DEFAULT_WINDOW if window is None else window,
                                gap_periods=gap_periods, disturbance=disturbance, disturbance_weight=disturbance_weight,
                                lead_in_zero=lead_in_zero, reanchor_tol=reanchor_tol, noise_model=noise_model)
    if mode == "closed_loop":
        if controller is None:
            raise InvalidInputError("closed_loop mode needs the run's controller (a controller file, as "
                                    "furuta-import-csv takes)")
        return FreeRunPredictor(model, controller=controller, ts=ts,
                                window=DEFAULT_FREE_RUN_WINDOW if window is None else window, gap_periods=gap_periods,
                                disturbance=disturbance, disturbance_weight=disturbance_weight,
                                lead_in_zero=lead_in_zero)
    if physical:
        return FreeRunPredictor(model, ts=ts, window=DEFAULT_FREE_RUN_WINDOW if window is None else window,
                                gap_periods=gap_periods, disturbance=disturbance,
                                disturbance_weight=disturbance_weight, lead_in_zero=lead_in_zero)
    if disturbance:
        raise InvalidInputError("a disturbance estimate needs the physical structure (a result.json of it)")
    params = model.paper_params() if isinstance(model, IdentifiedModel) and model.structure == "paper" else model
    mem = model.memory if isinstance(model, IdentifiedModel) else memory
    tsv = ts if ts is not None else (model.ts if isinstance(model, IdentifiedModel) else DEFAULT_TS)
    return StreamingPredictor(params, ts=tsv, memory=mem, gap_periods=gap_periods, cutoff=cutoff)


def feed(pred: Any, exp: Any, k0: int = 0) -> Iterator[tuple[int, Prediction, float]]:
    """Feed an experiment to a predictor from sample ``k0``, as the node does (the loop inputs, the applied
    voltage, the measured angles; a loop input the record lacks is 0); yields ``(k, prediction, seconds the
    update took)``."""
    x = exp.extras
    zeros = np.zeros(exp.n)
    tt, ta, ff = (x.get(n, zeros) for n in ("target_theta", "target_alpha", "feedforward"))
    for k in range(k0, exp.n):
        t0 = time.perf_counter()
        p = pred.update(k * exp.ts, exp.u[k], theta=exp.theta[k], beta=exp.beta[k], target_theta=tt[k],
                        target_alpha=ta[k], feedforward=ff[k])
        yield k, p, time.perf_counter() - t0


def warm_up(make: Callable[[], Any], samples: int | None = None, ts: float | None = None) -> int:
    """Run a throwaway predictor, ``make()``, over a short stream at rest so that every compiled kernel
    it calls is loaded before the first real measurement.

    Numba loads each kernel from its cache on the first call (0.2-0.4 s of CPU for the paper's horizon
    predictor); in a node that first call is a measurement's, and at 500 Hz it leaves a queue of 100-200
    samples behind it. The predictor ``make`` returns is discarded (kernels are shared, state is not): build
    the one to use with the same factory afterwards.

    Parameters
    ----------
    make : callable
        Builds the predictor (as :func:`make_predictor` would for the stream).
    samples : int, optional
        Samples to run; default: enough for every path of the predictor (the horizon and the estimation
        window filled, a free run anchored and stepped, a forecast of a closed loop), ``window + horizon + 5``.
    ts : float, optional
        Sample period of the stamps (default the predictor's own).

    Returns
    -------
    int
        The samples run.

    Examples
    --------
    >>> from furuta_model import PAPER_PARAMS
    >>> warm_up(lambda: make_predictor(PAPER_PARAMS, "horizon", horizon=5, window=5))
    15
    """
    pr = make()
    plant = getattr(pr, "plant", None)
    controlled = bool(getattr(plant, "controlled", False))
    if samples is None:
        samples = int(getattr(pr, "window", 0)) + int(getattr(pr, "horizon", 0)) + 5
    step = float(ts if ts is not None else getattr(pr, "ts", DEFAULT_TS))
    beta = math.pi if controlled else 0.0  # at rest: hanging, or balanced upright by the loop
    for k in range(int(samples)):
        pr.update(k * step, 0.0, theta=0.0, beta=beta)
    if controlled and hasattr(pr, "forecast"):
        pr.forecast(np.zeros(2), np.zeros(2), np.zeros(2))
    return int(samples)
