"""Planted-truth data: experiments generated from the augmented model with known effects
(:func:`planted_experiments`), their excitation and random effect magnitudes within
:data:`PLANT_RANGES` (the registry's planted ranges ``(lo, hi, two_sided)`` per effect; ``voltage_saturation``:
a fraction of the largest input).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from .. import _kernels_ext as _kx
from ..effects import full_vector, get_effect, simulate_full
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..params import DEFAULT_MEMORY, DEFAULT_TS, ParamsLike, as_params
from ..registry import PLANT_RANGES  # realistic (lo, hi, two_sided) per effect: FreeRun.plant_range


def draw_magnitude(identifier: str, rng: np.random.Generator, amplitude: float = 0.5) -> float:
    """A random magnitude of an effect within :data:`PLANT_RANGES` (saturation relative to ``amplitude``)."""
    lo, hi, two = PLANT_RANGES[get_effect(identifier).identifier]
    v = float(rng.uniform(lo, hi))
    if two and rng.random() < 0.5:
        v = -v
    if identifier == "voltage_saturation":
        v *= amplitude
    return v



def excitation(n: int, ts: float, amplitude: float, rng: np.random.Generator,
               lead_in: float = 0.5) -> NDArray[np.float64]:
    """Gated random-phase multisine (0.1-2 Hz), zero for the first ``lead_in`` s, peak ``amplitude`` V.

    Pauses of 0.5-1.5 s between 2-5 s bursts let the arm stop and the pendulum swing freely (friction
    and dead zones show there). ``lead_in=0``: the first burst starts at sample 0, at full height.
    """
    t = np.arange(n) * ts
    f = np.exp(rng.uniform(math.log(0.1), math.log(2.0), 8))
    ph = rng.uniform(0, 2 * math.pi, 8)
    u = np.sum(np.sin(2 * math.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)
    u /= np.max(np.abs(u)) or 1.0
    gate = np.zeros(n)
    k = int(lead_in / ts)
    on = True
    while k < n:
        L = int(rng.uniform(2.0, 5.0) / ts) if on else int(rng.uniform(0.5, 1.5) / ts)
        gate[k:k + L] = 1.0 if on else 0.0
        k += L
        on = not on
    r = max(int(0.15 / ts), 1)
    first = gate[0]
    gate = np.convolve(np.concatenate([np.full(r, first), gate]), np.ones(r) / r, mode="same")[r:]
    gate[: int(lead_in / ts)] = 0.0
    return amplitude * u * gate



def planted_experiments(base_params: ParamsLike, effects: Mapping[str, float] | None = None, *,
                        n_experiments: int = 8, duration: float = 30.0, ts: float = DEFAULT_TS,
                        memory: int | None = DEFAULT_MEMORY, seed: int = 0, encoder_counts: int = 2048,
                        noise_std: float = 0.0, amplitude: tuple[float, float] = (0.35, 0.6),
                        replace_coupling: bool = False, prefix: str = "exp",
                        max_swing: float = 0.6, start: str = "rest") -> list[Experiment]:
    """Generate experiments from the *augmented* model with planted effects (known truth).

    Parameters
    ----------
    base_params : FurutaParams or mapping
    effects : mapping, optional
        ``{identifier: value}`` (units of :mod:`furuta_model.effects`); None or empty: clean data.
    n_experiments, duration, ts, memory
        Count, length (s), sample period (s), GL memory of the true model.
    seed : int
        Seed of the excitations and noise.
    encoder_counts : int
        Counts per revolution of both encoders (angles are quantised; 0 disables).
    noise_std : float
        Extra white measurement noise, rad.
    amplitude : (lo, hi)
        Peak input voltage range, V (drawn per experiment); scaled down until the pendulum swings at
        most ``max_swing`` rad, so any physical parameters give gentle, identifiable data.
    max_swing : float
        Largest pendulum swing from its start, rad.
    replace_coupling : bool
        True model without the paper's ``k omega cos(beta)``.
    start : {"rest", "input", "moving", "mixed"}
        How each record begins, as in :mod:`furuta_model.generate`: at rest after a 0.5 s lead-in of
        0 V, with the excitation from sample 0, or cut 0.7-2 s into a run (``mixed`` cycles).

    Returns
    -------
    list of Experiment
        ``x0`` the measured first sample (rates: the true ones, which the records then carry as
        velocity fields; zero at rest); the true parameters are in ``source``.
    """
    from ..generate import PRE_ROLL, STARTS

    if start not in STARTS + ("mixed",):
        raise InvalidInputError(f"start must be one of {list(STARTS) + ['mixed']}, got {start!r}")
    rng = np.random.default_rng(seed)
    p = full_vector(as_params(base_params), effects, replace_coupling=replace_coupling)
    n = int(round(duration / ts))
    q = 2 * math.pi / encoder_counts if encoder_counts else 0.0
    out = []
    for i in range(int(n_experiments)):
        st = STARTS[i % len(STARTS)] if start == "mixed" else start
        A = float(rng.uniform(*amplitude))
        n_pre = int(round(rng.uniform(*PRE_ROLL) / ts)) if st == "moving" else 0
        u1 = excitation(n + n_pre, ts, 1.0, rng, lead_in=0.5 if st == "rest" else 0.0)
        x0 = (0.0, 0.0, float(p[_kx.I_BETA_OFF]), 0.0)
        for _ in range(8):  # keep the swing gentle (free-run output error needs it), whatever the parameters
            u = A * u1
            tr = simulate_full(p, u, ts=ts, memory=memory, x0=x0)
            sw = float(np.max(np.abs(tr.beta - x0[2]))) if not tr.diverged else math.inf
            if sw <= max_swing:
                break
            A *= 0.8 * max_swing / sw if math.isfinite(sw) else 0.3
        u = u[n_pre:].copy()
        th, be = tr.theta[n_pre:].copy(), tr.beta[n_pre:].copy()
        om, bd = tr.omega[n_pre:].copy(), tr.beta_dot[n_pre:].copy()
        if noise_std > 0:
            th += rng.normal(0, noise_std, n)
            be += rng.normal(0, noise_std, n)
        if q:
            th = np.round(th / q) * q
            be = np.round(be / q) * q
        src = {"generator": "furuta_model.discrepancy.planted_experiments", "seed": int(seed),
               "true_params": dict(zip(("alpha", "a", "b", "gl", "d", "k"), map(float, p[:6]))),
               "true_effects": {k: float(v) for k, v in (effects or {}).items()}, "diverged": bool(tr.diverged),
               "amplitude": A, "start": st, "pre_roll_s": n_pre * ts}
        if st == "rest":
            out.append(Experiment(f"{prefix}{i}", ts, u, th, be, x0=(float(th[0]), 0.0, float(be[0]), 0.0), source=src))
        else:
            out.append(Experiment(f"{prefix}{i}", ts, u, th, be, om, bd,
                                  x0=Experiment.initial_state(th, be, ts, om, bd), source=src))
    return out
