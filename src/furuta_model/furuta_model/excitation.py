"""Input signals for identification experiments: open-loop voltage sequences and a closed-loop swing-up.

Open-loop excitations are pure functions of the number of samples ``n``, the sample period ``ts`` (s),
the amplitude (V) and, where random, a seed or :class:`numpy.random.Generator` (same seed, same array).
They all return a float64 array of shape ``(n,)`` in volts whose peak magnitude is ``amplitude``
(the step reaches it; the multisine is scaled to it). :func:`make_excitation` selects one by name, so a
ROS driver (``furuta_excite``) and the offline generator produce the same signals.

The closed-loop :class:`EnergyPump` is called sample by sample with the measured state and returns the
voltage to apply, so the applied input is whatever the loop produced (record it).

Amplitudes: with the paper's parameters, +-10 V is far too strong. A 0.5 V multisine gives about 14 deg
of pendulum swing, a 1.5 V PRBS throws the pendulum over the top, and energy pumping at 2-3 V reaches
90-160 deg within 10 s (see ``docs/paper-notes.md``, "What the parameters imply for experiments").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError

__all__ = ["KINDS", "make_excitation", "multisine", "chirp", "prbs", "step", "EnergyPump", "n_samples",
           "burst_mask"]

#: Names accepted by :func:`make_excitation` (open loop). ``"energy"`` is closed loop: :class:`EnergyPump`.
KINDS: tuple[str, ...] = ("multisine", "chirp", "prbs", "step")

def _check_n_ts(n: int, ts: float) -> tuple[int, float]:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInputError(f"n must be a positive integer number of samples, got {n!r}")
    if isinstance(ts, bool) or not isinstance(ts, (int, float, np.floating)) or not math.isfinite(ts) or ts <= 0:
        raise InvalidInputError(f"ts must be a positive, finite sample period in s, got {ts!r}")
    return int(n), float(ts)


def _check_amp(amplitude: float) -> float:
    if isinstance(amplitude, bool) or not isinstance(amplitude, (int, float, np.floating, np.integer)) \
            or not math.isfinite(amplitude) or amplitude < 0:
        raise InvalidInputError(f"amplitude must be a finite, non-negative voltage in V, got {amplitude!r}")
    return float(amplitude)


def _check_band(f_min: float, f_max: float, ts: float) -> tuple[float, float]:
    nyq = 0.5 / ts
    if not (math.isfinite(f_min) and math.isfinite(f_max)) or not 0 <= f_min < f_max or f_max >= nyq:
        raise InvalidInputError(
            f"need 0 <= f_min < f_max < Nyquist ({nyq:g} Hz), got f_min={f_min!r}, f_max={f_max!r}")
    return float(f_min), float(f_max)


def n_samples(duration: float, ts: float) -> int:
    """Number of samples in ``duration`` seconds at period ``ts`` (rounded to the nearest sample).

    >>> n_samples(30.0, 0.002)
    15000
    """
    if not math.isfinite(duration) or duration <= 0:
        raise InvalidInputError(f"duration must be a positive, finite time in s, got {duration!r}")
    _check_n_ts(1, ts)
    return max(1, int(round(duration / ts)))


def multisine(n: int, ts: float, amplitude: float, *, rng: Any = None, f_min: float = 0.1,
              f_max: float = 2.0, n_freqs: int | None = None) -> NDArray[np.float64]:
    """Random-phase multisine scaled to a peak of ``amplitude`` V.

    Parameters
    ----------
    n : int
        Number of samples.
    ts : float
        Sample period, s.
    amplitude : float
        Peak |u| in V.
    rng : int, numpy.random.Generator or None
        Seed or generator for the phases (and the frequency subset when ``n_freqs`` is given).
    f_min, f_max : float
        Band in Hz. Frequencies are the record's harmonics ``j / (n * ts)`` inside the band (at least
        one; if the record is too short for any, the nearest harmonic above ``f_min`` is used).
    n_freqs : int, optional
        Use a random subset of this many harmonics of the band (default: all of them, up to 200
        log-spaced picks so long records stay cheap).

    Returns
    -------
    ndarray, shape (n,)
        Voltage in V, equal-amplitude components with uniform random phases.

    Examples
    --------
    >>> u = multisine(15000, 0.002, 0.5, rng=1)
    >>> round(float(abs(u).max()), 6)
    0.5
    """
    n, ts = _check_n_ts(n, ts)
    amplitude = _check_amp(amplitude)
    f_min, f_max = _check_band(f_min, f_max, ts)
    g = np.random.default_rng(rng)
    df = 1.0 / (n * ts)
    j = np.arange(max(1, math.ceil(f_min / df)), math.floor(f_max / df) + 1)
    if j.size == 0:
        j = np.array([max(1, math.ceil(f_min / df))])
    if n_freqs is not None:
        if n_freqs < 1:
            raise InvalidInputError(f"n_freqs must be >= 1, got {n_freqs!r}")
        j = np.sort(g.choice(j, size=min(int(n_freqs), j.size), replace=False))
    elif j.size > 200:
        j = np.unique(np.round(np.geomspace(j[0], j[-1], 200)).astype(np.int64))
    phases = g.uniform(0.0, 2 * np.pi, size=j.size)
    t = np.arange(n) * ts
    u = np.zeros(n)
    for jj, ph in zip(j, phases):
        u += np.sin(2 * np.pi * jj * df * t + ph)
    peak = float(np.max(np.abs(u)))
    return u * (amplitude / peak) if peak > 0 else u


def chirp(n: int, ts: float, amplitude: float, *, f0: float = 0.1, f1: float = 2.0,
          method: str = "logarithmic", phase_deg: float = -90.0) -> NDArray[np.float64]:
    """Swept sine from ``f0`` to ``f1`` Hz over the record (:func:`scipy.signal.chirp`).

    The default phase of -90 deg starts the sweep at 0 V (a sine), so the system starts at rest.

    Parameters
    ----------
    n, ts, amplitude
        Samples, period in s, amplitude in V.
    f0, f1 : float
        Start and end frequency in Hz (below Nyquist).
    method : {"logarithmic", "linear", "quadratic", "hyperbolic"}

    Returns
    -------
    ndarray, shape (n,)
    """
    n, ts = _check_n_ts(n, ts)
    amplitude = _check_amp(amplitude)
    lo, hi = sorted((f0, f1))
    _check_band(lo, hi, ts)
    if method in ("logarithmic", "hyperbolic") and lo <= 0:
        raise InvalidInputError(f"a {method} chirp needs f0, f1 > 0, got f0={f0!r}, f1={f1!r}")
    if method not in ("logarithmic", "linear", "quadratic", "hyperbolic"):
        raise InvalidInputError(f"method must be logarithmic, linear, quadratic or hyperbolic, got {method!r}")
    from scipy import signal  # here, not at import: scipy.signal takes 1.5 s to import, multisine needs none

    t = np.arange(n) * ts
    t1 = max(t[-1], ts)
    return amplitude * signal.chirp(t, f0=f0, t1=t1, f1=f1, method=method, phi=phase_deg)


def prbs(n: int, ts: float, amplitude: float, *, rng: Any = None, hold: float = 0.1,
         offset: float = 0.0) -> NDArray[np.float64]:
    """Pseudo-random binary sequence: ``offset +- amplitude`` V, each level held ``hold`` seconds.

    A maximum-length sequence (:func:`scipy.signal.max_len_seq`) with a random non-zero initial
    register from ``rng``, long enough that it does not repeat within the record.

    Parameters
    ----------
    n, ts, amplitude
        Samples, period in s, amplitude in V.
    rng : int, numpy.random.Generator or None
        Seed or generator for the register's initial state.
    hold : float
        Clock period of the sequence in s (rounded to whole samples, at least one sample).
    offset : float
        Mean level in V.

    Returns
    -------
    ndarray, shape (n,)
    """
    n, ts = _check_n_ts(n, ts)
    amplitude = _check_amp(amplitude)
    if not math.isfinite(hold) or hold <= 0:
        raise InvalidInputError(f"hold must be a positive time in s, got {hold!r}")
    h = max(1, int(round(hold / ts)))
    n_bits_needed = -(-n // h)
    nbits = max(3, min(24, math.ceil(math.log2(n_bits_needed + 1))))
    g = np.random.default_rng(rng)
    state = g.integers(0, 2, size=nbits)
    if not state.any():
        state[g.integers(0, nbits)] = 1
    from scipy import signal  # on first use (see chirp)

    seq, _ = signal.max_len_seq(nbits, state=state, length=n_bits_needed)
    levels = offset + amplitude * (2.0 * seq.astype(np.float64) - 1.0)
    return np.repeat(levels, h)[:n]


def step(n: int, ts: float, amplitude: float, *, t_step: float = 0.5,
         t_end: float | None = None) -> NDArray[np.float64]:
    """Step of ``amplitude`` V switched on at ``t_step`` s (and off again at ``t_end`` s, if given)."""
    n, ts = _check_n_ts(n, ts)
    amplitude = float(amplitude) if math.isfinite(amplitude) else _check_amp(amplitude)
    t = np.arange(n) * ts
    on = t >= t_step - 0.5 * ts
    if t_end is not None:
        on &= t < t_end - 0.5 * ts
    return np.where(on, amplitude, 0.0)


def burst_mask(n: int, ts: float, bursts: Sequence[tuple[float, float]]) -> NDArray[np.bool_]:
    """Samples inside any ``(start, stop)`` window (s, stop exclusive): where a closed-loop pump runs.

    Energy pumping in short bursts (2.5-3 s, free decays at 0 V between) keeps large swings without
    making the record hypersensitive to the parameters (see :mod:`furuta_model.generate`).

    >>> burst_mask(10, 0.1, [(0.2, 0.5)]).nonzero()[0].tolist()
    [2, 3, 4]
    """
    n, ts = _check_n_ts(n, ts)
    t = np.arange(n) * ts
    on = np.zeros(n, dtype=bool)
    for w in bursts:
        a, b = (float(v) for v in w)
        if not (math.isfinite(a) and math.isfinite(b) and b > a):
            raise InvalidInputError(f"each burst must be (start, stop) seconds with stop > start, got {w!r}")
        on |= (t >= a - 0.5 * ts) & (t < b - 0.5 * ts)
    return on


_FUNCS = {"multisine": multisine, "chirp": chirp, "prbs": prbs, "step": step}


def make_excitation(kind: str, n: int, ts: float, amplitude: float, rng: Any = None,
                    **kw: Any) -> NDArray[np.float64]:
    """Open-loop excitation by name: one of :data:`KINDS`.

    Parameters
    ----------
    kind : {"multisine", "chirp", "prbs", "step"}
    n, ts, amplitude
        Samples, period in s, amplitude in V.
    rng : int, Generator or None
        Passed to the random kinds (multisine, prbs); ignored by chirp and step.
    **kw
        The kind's own options (``f_min``/``f_max``, ``f0``/``f1``, ``hold``, ``t_step``, ...).

    Returns
    -------
    ndarray, shape (n,)
        Voltage in V.

    Examples
    --------
    >>> make_excitation("prbs", 1000, 0.002, 0.3, rng=0, hold=0.1).shape
    (1000,)
    """
    if kind in ("energy", "energy_pump", "swingup"):
        raise InvalidInputError(f"excitation {kind!r} is closed loop: use EnergyPump(...)(state) sample by sample")
    try:
        f = _FUNCS[kind]
    except KeyError:
        raise InvalidInputError(f"unknown excitation kind {kind!r}; choose one of {list(KINDS)} or EnergyPump") from None
    if f in (multisine, prbs):
        kw["rng"] = rng
    try:
        return f(n, ts, amplitude, **kw)
    except TypeError as exc:
        raise InvalidInputError(f"bad option for excitation {kind!r}: {exc}") from None


@dataclass
class EnergyPump:
    """Closed-loop energy-pumping swing-up (Astrom and Furuta 2000), used sample by sample.

    With the pendulum energy per unit inertia ``E = beta_dot**2 / 2 + gl * (1 - cos(beta))`` (zero at
    rest hanging down), the control is

    ``u = sat_U( gain * (E_target - E) * sign(beta_dot * cos(beta)) ) - theta_gain * theta``

    so energy is injected (the coupling ``k * omega * cos(beta)`` works in phase with ``beta_dot``)
    until the pendulum swings up to ``target_angle`` and removed when it swings higher. At rest
    (``beta_dot * cos(beta) == 0`` and ``E < E_target``) it pushes with ``+kick`` V to start the swing.

    Parameters
    ----------
    amplitude : float
        Saturation U in V (2-3 V reaches 90-160 deg in about 10 s with the paper's parameters).
    target_angle : float, optional
        Swing amplitude to settle at, rad from downward (0 < angle < pi). Default 2.0 rad (115 deg).
    target_energy : float, optional
        Target E in s^-2 instead of ``target_angle`` (E = 2 gl is the upright).
    gl : float
        The g*l the controller assumes, s^-2 (default the paper's 24.83).
    gain : float
        Energy gain in V s^2 before saturation (large: nearly bang-bang).
    theta_gain : float
        Optional proportional pull of the arm toward 0 rad, V/rad (0: none).
    kick : float, optional
        Voltage used to start from rest, V (default ``amplitude``).

    Examples
    --------
    >>> pump = EnergyPump(2.0, target_angle=2.0)
    >>> pump((0.0, 0.0, 0.0, 0.0))
    2.0
    """

    amplitude: float
    target_angle: float | None = None
    target_energy: float | None = None
    gl: float = 24.83
    gain: float = 50.0
    theta_gain: float = 0.0
    kick: float | None = None

    def __post_init__(self) -> None:
        self.amplitude = _check_amp(self.amplitude)
        if not (math.isfinite(self.gl) and self.gl > 0):
            raise InvalidInputError(f"gl must be positive, got {self.gl!r}")
        if self.target_angle is not None and self.target_energy is not None:
            raise InvalidInputError("give target_angle or target_energy, not both")
        if self.target_energy is None:
            ang = 2.0 if self.target_angle is None else float(self.target_angle)
            if not 0 < ang < math.pi:
                raise InvalidInputError(f"target_angle must lie in (0, pi) rad, got {self.target_angle!r}")
            self.target_angle = ang
            self.target_energy = self.gl * (1.0 - math.cos(ang))
        elif not (math.isfinite(self.target_energy) and self.target_energy > 0):
            raise InvalidInputError(f"target_energy must be positive, got {self.target_energy!r}")
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise InvalidInputError(f"gain must be positive, got {self.gain!r}")
        if not math.isfinite(self.theta_gain):
            raise InvalidInputError(f"theta_gain must be finite, got {self.theta_gain!r}")
        self.kick = self.amplitude if self.kick is None else float(self.kick)

    def energy(self, beta: float, beta_dot: float) -> float:
        """Pendulum energy per unit inertia, s^-2 (0 hanging at rest, 2 gl upright at rest)."""
        return 0.5 * beta_dot * beta_dot + self.gl * (1.0 - math.cos(beta))

    def __call__(self, state: Sequence[float]) -> float:
        """Voltage (V) for the measured state ``(theta, omega, beta, beta_dot)``."""
        theta, _omega, beta, beta_dot = (float(v) for v in state[:4])
        if not all(math.isfinite(v) for v in (theta, beta, beta_dot)):
            raise InvalidInputError(f"EnergyPump needs a finite state, got {tuple(state)!r}")
        err = float(self.target_energy) - self.energy(beta, beta_dot)  # type: ignore[arg-type]
        s = beta_dot * math.cos(beta)
        if s == 0.0:
            u = float(self.kick) if err > 0 else 0.0  # type: ignore[arg-type]
        else:
            u = self.gain * err * math.copysign(1.0, s)
        u -= self.theta_gain * theta
        return float(min(self.amplitude, max(-self.amplitude, u)))

    def run(self, stepper: Any, n: int,
            x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> NDArray[np.float64]:
        """Drive a freshly reset :class:`furuta_model.Stepper` for ``n`` samples; return the voltages (V).

        The controller sees the state of the previous sample (a one-sample computation delay, as in
        the ROS lockstep loop where voltage k+1 is sent after JointState k): ``u[0]`` comes from
        ``x0``, which must be the stepper's initial state.
        """
        n, _ = _check_n_ts(n, 1.0)
        if getattr(stepper, "k", 0) != 0:
            raise InvalidInputError("EnergyPump.run needs a freshly reset Stepper (stepper.k == 0)")
        u = np.empty(n)
        x: Sequence[float] = tuple(float(v) for v in x0)
        for i in range(n):
            u[i] = self(x)
            x = stepper.step(u[i])
        return u
