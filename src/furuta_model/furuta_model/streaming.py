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

Rates: a measured state may lack velocities; they are then estimated from the previous measured sample
(a backward difference), and taken as 0 on the very first sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from .bias import DEFAULT_CUTOFF, CausalBiasCorrector
from .errors import InvalidInputError
from .hybrid import DEFAULT_MEMORY, DEFAULT_TS, Stepper
from .params import FurutaParams, ParamsLike, as_params, check_physical

__all__ = ["Prediction", "StreamingPredictor", "DEFAULT_GAP_PERIODS"]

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
    params : FurutaParams or mapping
        Model parameters (typically the identified ones).
    ts : float
        Nominal sample period of the stream in s.
    memory : int or None
        GL memory length (None: full memory, growing with time).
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
        self.params: FurutaParams = as_params(params)
        check_physical(self.params.to_array())
        self.ts = _finite("ts", ts)
        if self.ts <= 0:
            raise InvalidInputError(f"ts must be a positive sample period in s, got {ts}")
        self.memory = memory
        gp = _finite("gap_periods", gap_periods)
        if gp <= 1.0:
            raise InvalidInputError(f"gap_periods must be > 1 sample period, got {gap_periods}")
        self.gap_periods = gp
        self._stepper = Stepper(self.params, ts=self.ts, memory=memory)
        self._bias = CausalBiasCorrector(ts=self.ts, cutoff=cutoff)
        self._last_stamp: float | None = None
        self._last_meas: tuple[float, float] | None = None
        self._pending_reason: str | None = "start"
        self.n_resets = 0

    @property
    def initialised(self) -> bool:
        """True once a sample has initialised the model."""
        return self._last_stamp is not None

    def reset(self, reason: str = "reset requested") -> None:
        """Forget the stream: the next sample re-initialises from its measured state."""
        self._last_stamp = None
        self._last_meas = None
        self._pending_reason = reason

    def set_params(self, params: ParamsLike, reason: str = "new parameters") -> None:
        """Swap the model (e.g. freshly identified parameters); re-initialises on the next sample."""
        p = as_params(params)
        check_physical(p.to_array())
        self.params = p
        self._stepper = Stepper(p, ts=self.ts, memory=self.memory)
        self.reset(reason)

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
               omega: float | None = None, beta_dot: float | None = None) -> Prediction:
        """Consume one measured sample and the input that drove it; return the prediction.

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
            self._start(reason, (th, w, be, bd))
        x = self._stepper.step(u)
        if not all(math.isfinite(v) for v in x) or abs(x[2]) > 1e6 or abs(x[0]) > 1e9:
            # The model blew up (unstable parameters for this input): restart from the measurement.
            if w is None:
                w = (th - self._last_meas[0]) / (stamp - self._last_stamp) if self._last_meas else 0.0
            if bd is None:
                bd = (be - self._last_meas[1]) / (stamp - self._last_stamp) if self._last_meas else 0.0
            reason = "prediction diverged"
            self._start(reason, (th, w, be, bd))
            x = self._stepper.step(u)
        corrected = self._bias.update(be, x[2])
        self._last_stamp = stamp
        self._last_meas = (th, be)
        return Prediction(k=self._stepper.k - 1, stamp=stamp, theta=x[0], omega=x[1], beta=x[2],
                          beta_dot=x[3], beta_corrected=corrected, bias=corrected - x[2], reset_reason=reason)

    def _start(self, reason: str, x0: tuple[float, float, float, float]) -> None:
        self._stepper.reset(x0)
        self._bias.reset()
        self._pending_reason = None
        if reason != "start":
            self.n_resets += 1
