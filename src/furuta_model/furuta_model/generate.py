"""The paper's 8 experiments (5 train + 3 test, 30 s at 500 Hz each), generated from known parameters.

Each experiment is simulated with the reference discretisation (:func:`furuta_model.simulate`; the
closed-loop runs choose their voltages in a loop of simulate's compiled step with
:class:`~furuta_model.excitation.EnergyPump`'s law, whose controller therefore sees exactly the states
``simulate`` computes, and are then re-simulated from their recorded input with :func:`simulate`, so
every experiment is exactly ``simulate(params, exp.u, ts, memory)`` before measurement effects). The mix (see :data:`PAPER_PLAN`):

* large swings: closed-loop energy pumping (:class:`~furuta_model.excitation.EnergyPump`) toward
  100-140 deg in short bursts (2.5-3 s), each followed by 2 s of braking toward 5 deg and a free
  decay at 0 V; the recorded ``u`` is what the loop applied. Longer pumping at large amplitude makes
  the record hypersensitive to the parameters (a replayed swing's phase drifts), which no free-run
  output-error fit survives, so a guard shortens the bursts until a 0.1 % change of any one parameter
  still leaves a beta fit of ``min_fit`` (97 %);
* small oscillations: multisine, PRBS and chirp at gentle amplitudes.

Bounded by construction, for any physical parameter set: an open-loop excitation is rescaled (it is
linear in its amplitude) until its pendulum swing lies within ``[0.25, 1] * small_swing`` (aiming at
0.7, voltage at most ``voltage_limit``); an energy-pumping run whose swing exceeds ``max_angle`` is
re-run with a lower energy target. So nothing goes chaotic over the top unless asked
(``max_angle=None``).

How a recording starts (``start``, the three cases a real recording can begin with):

* ``"rest"`` (default): at rest hanging down with a 0 V lead-in of :data:`LEAD_IN` s, so the first
  sample *is* the true initial state and the history before it is rest;
* ``"input"``: at rest, but the excitation starts at sample 0 (``u[0] != 0``, as a multisine or PRBS
  started at t = 0 does), so ``omega[0]`` already responds to ``u[0]``;
* ``"moving"``: the run started earlier and the recording late: the first :data:`PRE_ROLL` s (drawn
  per experiment) are simulated and cut off, so the record begins mid-motion (``omega``, ``beta_dot``
  and ``beta`` away from rest, ``theta`` wherever the arm was) with an unknown history.

In every case ``Experiment.x0`` is the measured first sample (see :mod:`furuta_model.initial_state`).

Measurement (applied to the *measured* theta and beta only; the simulation is exact):
``y = Q(x + drift + noise)`` with ``Q`` rounding to the encoder step ``2*pi/encoder_counts`` (0: no
quantisation), white Gaussian noise of std ``noise_std`` rad, and on beta only a slow drift of
amplitude ``drift`` rad (a sinusoid with random period 20-60 s and phase, or a scaled random walk).
The velocity fields are the model's true rates omega and beta_dot (a real rig's tachometer-free rates
would be filtered differences; identification uses the angles only).

Same ``seed``, same arrays: each experiment draws from its own child of ``SeedSequence(seed)``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numba as nb
import numpy as np
from numpy.typing import NDArray

from . import _kernels
from . import excitation as ex
from .errors import DataError, FurutaError, InvalidInputError
from .experiment import Experiment
from .hybrid import Trajectory, simulate, simulate_batch
from .params import (DEFAULT_MEMORY, DEFAULT_TS, PAPER_PARAMS, PARAM_NAMES, FurutaParams, ParamsLike, as_params,
                     check_physical, parse_memory)

__all__ = ["ExperimentPlan", "PAPER_PLAN", "STARTS", "generate_experiment", "generate_paper_experiments",
           "write_paper_bags", "write_generated_bags", "quantize", "sensitivity", "main"]

#: Seconds of 0 V before any excitation, so every run starts exactly at rest (``start="rest"``).
LEAD_IN = 0.1
#: Range of the cut-off pre-roll of a ``start="moving"`` record, s (drawn per experiment).
PRE_ROLL = (0.7, 2.0)
#: How a generated recording starts: see the module docstring.
STARTS: tuple[str, ...] = ("rest", "input", "moving")


@dataclass(frozen=True)
class ExperimentPlan:
    """What one generated experiment does.

    Attributes
    ----------
    name : str
    role : {"train", "test"}
    kind : {"energy", "multisine", "chirp", "prbs", "step"}
    amplitude : float
        Nominal voltage (V): the pump's saturation, or the open-loop amplitude before rescaling.
    target_angle : float
        Energy-pumping target swing, rad (ignored by open-loop kinds).
    brake : float
        After each burst the pump runs this many seconds toward ``brake_angle`` (removing energy),
        so the swing does not linger at a large amplitude when the pendulum is lightly damped.
    brake_angle : float
        Swing the brake settles toward, rad (small: a lightly damped pendulum left swinging keeps
        accumulating phase error).
    bursts : tuple of (start, stop) pairs
        Energy pumping runs during these windows, s from the start (clipped to the record); 0 V and a
        free decay in between. Short bursts keep the record informative but not hypersensitive:
        measured with the paper's parameters, pumping toward 140 deg for 8 s or more makes a 0.01 %
        parameter change cost 4-65 fit points of beta, 2.5-3 s bursts about 0.2 (see
        ``docs/generated-data.md``).
    options : mapping
        The excitation's own options (band, hold time, ...).
    """

    name: str
    role: str
    kind: str
    amplitude: float
    target_angle: float = 2.0
    bursts: tuple[tuple[float, float], ...] = ((0.1, 3.0),)
    brake: float = 2.0
    brake_angle: float = math.radians(5)
    options: Mapping[str, Any] = field(default_factory=dict)


_D = math.radians
#: The default 8 experiments: exp1..exp5 train, exp6..exp8 test.
PAPER_PLAN: tuple[ExperimentPlan, ...] = (
    ExperimentPlan("exp1", "train", "energy", 2.0, target_angle=_D(100),
                   bursts=((0.1, 2.5), (8.0, 10.5), (16.0, 18.5), (24.0, 26.5))),
    ExperimentPlan("exp2", "train", "multisine", 0.4, options={"f_min": 0.1, "f_max": 2.0}),
    ExperimentPlan("exp3", "train", "prbs", 0.3, options={"hold": 0.15}),
    ExperimentPlan("exp4", "train", "energy", 2.5, target_angle=_D(140),
                   bursts=((0.1, 3.0), (10.0, 13.0), (20.0, 23.0))),
    ExperimentPlan("exp5", "train", "chirp", 0.4, options={"f0": 0.1, "f1": 3.0}),
    ExperimentPlan("exp6", "test", "energy", 2.0, target_angle=_D(120), bursts=((0.1, 2.5), (12.0, 14.5))),
    ExperimentPlan("exp7", "test", "multisine", 0.45, options={"f_min": 0.1, "f_max": 3.0}),
    ExperimentPlan("exp8", "test", "prbs", 0.25, options={"hold": 0.3}),
)


def quantize(x: NDArray[np.float64], counts: int) -> NDArray[np.float64]:
    """Round angles (rad) to the encoder step ``2*pi/counts``; ``counts == 0`` returns ``x`` unchanged.

    >>> float(quantize(np.array([0.004]), 2048)[0] / (2 * np.pi / 2048))
    1.0
    """
    if counts == 0:
        return np.asarray(x, dtype=np.float64).copy()
    q = 2.0 * math.pi / counts
    return np.rint(np.asarray(x, dtype=np.float64) / q) * q


def _drift(n: int, ts: float, amplitude: float, kind: str, rng: np.random.Generator) -> NDArray[np.float64]:
    if amplitude == 0:
        return np.zeros(n)
    t = np.arange(n) * ts
    if kind == "sine":
        period = rng.uniform(20.0, 60.0)
        phase = rng.uniform(0.0, 2 * math.pi)
        return amplitude * np.sin(2 * math.pi * t / period + phase)
    if kind == "walk":
        w = np.cumsum(rng.standard_normal(n))
        w -= w[0]
        peak = float(np.max(np.abs(w)))
        return amplitude * w / peak if peak > 0 else w
    raise InvalidInputError(f"drift_kind must be 'sine' or 'walk', got {kind!r}")


def _peak(tr: Trajectory) -> float:
    b = tr.beta
    return float(np.max(np.abs(b))) if np.all(np.isfinite(b)) else math.inf


def _open_loop(plan: ExperimentPlan, p: FurutaParams, n: int, n_lead: int, ts: float, memory: int | None,
               small_swing: float, voltage_limit: float, rng: np.random.Generator
               ) -> tuple[NDArray[np.float64], Trajectory, dict[str, Any]]:
    shape = np.zeros(n)
    shape[n_lead:] = ex.make_excitation(plan.kind, n - n_lead, ts, 1.0, rng, **dict(plan.options))
    amp = float(plan.amplitude)
    lo, hi = 0.25 * small_swing, small_swing
    tries = 0
    while True:
        u = amp * shape
        tr = simulate(p, u, ts=ts, memory=memory)
        pk = _peak(tr)
        tries += 1
        if lo <= pk <= hi or tries >= 12:
            break
        if pk > hi:
            amp *= 0.7 * small_swing / pk if math.isfinite(pk) else 0.25
        else:
            if amp >= voltage_limit:
                break
            amp = min(voltage_limit, amp * (0.7 * small_swing / max(pk, 1e-9)))
    if pk > hi:
        raise DataError(f"{plan.name}: cannot keep the {plan.kind} swing below {math.degrees(hi):.0f} deg "
                        f"with these parameters (reached {math.degrees(pk):.0f} deg)")
    return u, tr, {"amplitude": amp, "rescaled": tries > 1}


@nb.njit(cache=True)
def _pump_law(beta: float, beta_dot: float, target: float, amp: float, gl_ctrl: float, gain: float,
              kick: float) -> float:  # pragma: no cover - compiled
    """:class:`~furuta_model.excitation.EnergyPump`'s law without its theta term (compiled apart from
    the plant, so the plant's reordering of sums does not touch it)."""
    err = target - (0.5 * beta_dot * beta_dot + gl_ctrl * (1.0 - math.cos(beta)))
    sgn = beta_dot * math.cos(beta)
    if sgn == 0.0:
        ui = kick if err > 0 else 0.0
    else:
        ui = gain * err * (1.0 if sgn > 0 else -1.0)
    return min(amp, max(-amp, ui))


@nb.njit(cache=True, fastmath=_kernels._FM)
def _pump_loop(alpha: float, a: float, b: float, gl: float, d: float, k: float, ts: float, memory: int,
               on: NDArray[np.bool_], brake: NDArray[np.bool_], amp: float, e_on: float, e_brake: float,
               gl_ctrl: float, gain: float, kick: float, u: NDArray[np.float64]) -> None:  # pragma: no cover
    """Closed-loop run from rest with EnergyPump's law (no theta term), stepped by the compiled step.

    u[i] is computed from the state of sample i-1 (sample 0 from rest), as :meth:`EnergyPump.run`
    does. The plant is :func:`furuta_model._kernels._step` set up and re-synchronised exactly as
    :func:`furuta_model._kernels.simulate_into` does (``memory`` as the kernels take it, 0: full), so
    the controller sees bit for bit the states :func:`simulate` computes from the recorded ``u``; a
    diverging run gets 0 V from there on (the generator then refuses it).
    """
    n = u.size
    m = _kernels._memory_len(memory, n)
    P = np.array([[alpha, a, b, gl, d, k]])
    X0 = np.zeros((1, 1, 4))
    ok, q, cu, c0, w0, gl_, d_, kc, th, bt, bd = _kernels._lane_setup(P, 0, X0, 0, m, ts)
    z, nz, c_d, c_g, c_k, dl, sb, cb = _kernels._chain_start(m, ts, gl_, d_, kc, bt, bd)
    inv_ts = 1.0 / ts
    xb = 0.0  # beta, beta_dot of the previous sample: what the controller has seen (rest before 0)
    xbd = 0.0
    for i in range(n):
        ui = 0.0
        if on[i] or brake[i]:
            ui = _pump_law(xb, xbd, e_on if on[i] else e_brake, amp, gl_ctrl, gain, kick)
        u[i] = ui
        bd_i = dl * inv_ts if i > 0 else bd
        th, w, bk, bt, dl, sb, cb = _kernels._step(i, ui, z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl,
                                                   sb, cb)
        xb = bk
        xbd = bd_i
        if (i & (_kernels._RESYNC - 1)) == _kernels._RESYNC - 1 or not abs(dl) < _kernels._SMALL:
            if not (abs(dl) < 1e4 and abs(th) < 1e12 and abs(w) < 1e12):
                for r in range(i + 1, n):
                    u[r] = 0.0
                return
            sb = math.sin(bt)
            cb = math.cos(bt)


def _worst_fit(p: FurutaParams, u: NDArray[np.float64], beta: NDArray[np.float64], ts: float,
               memory: int | None, rel: float) -> float:
    """Lowest beta fit (%) of the exact trajectory when one parameter is off by +-rel."""
    from .metrics import fit_percent

    x = p.to_array()
    P = np.repeat(x[None, :], 2 * x.size, axis=0)
    for j in range(x.size):
        P[2 * j, j] *= 1.0 + rel
        P[2 * j + 1, j] *= 1.0 - rel
    B = simulate_batch(P, [u], ts=ts, memory=memory).beta[:, 0, :]
    worst = 100.0
    for b in B:
        worst = min(worst, float(fit_percent(beta, b, ts=ts)) if np.all(np.isfinite(b)) else -math.inf)
    return worst


def _closed_loop(plan: ExperimentPlan, p: FurutaParams, n: int, n_lead: int, ts: float, memory: int | None,
                 max_angle: float | None, voltage_limit: float, min_fit: float
                 ) -> tuple[NDArray[np.float64], Trajectory, dict[str, Any]]:
    limit = math.pi * 0.97 if max_angle is None else min(float(max_angle), math.pi * 0.97)
    target = min(float(plan.target_angle), 0.95 * limit) if max_angle is not None else float(plan.target_angle)
    amp = float(plan.amplitude)
    scale = 1.0
    shortest = min(b - a for a, b in plan.bursts)
    min_burst = min(shortest, max(0.5, 2 * math.pi / math.sqrt(p.gl)))
    best: tuple[float, NDArray[np.float64], Trajectory, dict[str, Any]] | None = None
    for _ in range(40):
        bursts = [(a, a + (b - a) * scale) for a, b in plan.bursts]
        on = ex.burst_mask(n, ts, bursts)
        brake = ex.burst_mask(n, ts, [(b, b + plan.brake) for _, b in bursts]) & ~on \
            if plan.brake > 0 else np.zeros(n, dtype=bool)
        on[:n_lead] = brake[:n_lead] = False
        pump = ex.EnergyPump(amp, target_angle=target, gl=p.gl)
        stop = ex.EnergyPump(amp, target_angle=plan.brake_angle, gl=p.gl)
        u = np.zeros(n)
        _pump_loop(p.alpha, p.a, p.b, p.gl, p.d, p.k, ts, 0 if memory is None else int(memory), on, brake, amp,
                   float(pump.target_energy), float(stop.target_energy), pump.gl, pump.gain, float(pump.kick), u)
        tr = simulate(p, u, ts=ts, memory=memory)
        pk = _peak(tr)
        if max_angle is not None and pk > limit:
            target *= 0.9 * limit / pk
            continue
        # Too weak a coupling for this voltage to reach the target: pump harder (bounded by the limit).
        if pk < 0.6 * target and amp < voltage_limit:
            amp = min(voltage_limit, 2.0 * amp)
            continue
        fit = _worst_fit(p, u, tr.beta, ts, memory, 1e-3) if min_fit > -math.inf else math.nan
        info = {"amplitude": amp, "target_angle": target, "bursts": [list(w) for w in bursts],
                "brake_s": plan.brake, "worst_beta_fit_at_0.1pct": fit,
                "sensitivity_guard_met": bool(not fit < min_fit)}
        if best is None or fit > best[0]:
            best = (fit, u, tr, info)
        if not fit < min_fit:
            break
        # Hypersensitive (a replayed large swing drifts in phase): shorter bursts (down to a pendulum
        # period or 0.5 s), then lower targets (down to 45 deg).
        if scale * shortest * 0.7 >= min_burst:
            scale *= 0.7
            target *= 0.95
        elif target * 0.9 >= math.radians(45):
            target *= 0.9
        else:
            break
    if best is None:
        raise DataError(f"{plan.name}: energy pumping overshoots max_angle={math.degrees(limit):.0f} deg "
                        f"with these parameters even at a {math.degrees(target):.0f} deg target")
    return best[1], best[2], best[3]


def generate_experiment(
    plan: ExperimentPlan,
    params: ParamsLike = PAPER_PARAMS,
    *,
    ts: float = DEFAULT_TS,
    duration: float = 30.0,
    memory: int | None = DEFAULT_MEMORY,
    encoder_counts: int = 2048,
    noise_std: float = 0.0,
    drift: float = 0.0,
    drift_kind: str = "sine",
    max_angle: float | None = math.radians(150),
    small_swing: float = math.radians(30),
    voltage_limit: float = 10.0,
    min_fit: float = 97.0,
    rng: Any = None,
    start: str = "rest",
) -> tuple[Experiment, Trajectory]:
    """Generate one experiment; return it with the exact (unmeasured) simulated trajectory.

    Parameters are those of :func:`generate_paper_experiments`; ``rng`` seeds the excitation, noise
    and drift of this experiment; ``small_swing`` (rad) bounds the open-loop runs' swing and
    ``voltage_limit`` (V) their amplitude and the pump's; ``start`` is how the recording begins
    (``"rest"``, ``"input"`` or ``"moving"``, see the module docstring). With ``"moving"`` the returned
    trajectory is the recorded part of a longer simulation (its history is not ``simulate``'s rest).
    """
    p = as_params(params)
    check_physical(p.to_array())
    if start not in STARTS:
        raise InvalidInputError(f"start must be one of {list(STARTS)}, got {start!r}")
    n_rec = ex.n_samples(duration, ts)
    g = np.random.default_rng(rng)
    g_exc, g_noise, g_drift = g.spawn(3)
    n_pre = 0
    if start == "moving":
        # drawn from its own stream so that "rest" and "input" runs keep their exact arrays
        g_pre = np.random.default_rng(g.spawn(1)[0])
        n_pre = int(round(g_pre.uniform(*PRE_ROLL) / ts))
    n = n_rec + n_pre
    n_lead = min(n - 1, int(round(LEAD_IN / ts))) if start == "rest" else 0
    if start == "input" and plan.bursts:
        # the pump's first burst begins at sample 0, as the open-loop kinds do without a lead-in
        t_first = min(a for a, _ in plan.bursts)
        plan = dataclasses.replace(plan, bursts=tuple((a - t_first, b - t_first) for a, b in plan.bursts))
    if isinstance(encoder_counts, bool) or not isinstance(encoder_counts, (int, np.integer)) or encoder_counts < 0:
        raise InvalidInputError(f"encoder_counts must be a non-negative integer, got {encoder_counts!r}")
    for nm, v in (("noise_std", noise_std), ("drift", drift)):
        if not (math.isfinite(v) and v >= 0):
            raise InvalidInputError(f"{nm} must be a finite, non-negative angle in rad, got {v!r}")
    if max_angle is not None and not 0 < max_angle:
        raise InvalidInputError(f"max_angle must be positive (rad) or None, got {max_angle!r}")
    if plan.kind == "energy":
        u, tr, info = _closed_loop(plan, p, n, n_lead, ts, memory, max_angle, voltage_limit, min_fit)
    elif plan.kind in ex.KINDS:
        u, tr, info = _open_loop(plan, p, n, n_lead, ts, memory, small_swing, voltage_limit, g_exc)
    else:
        raise InvalidInputError(f"plan {plan.name}: unknown kind {plan.kind!r}")
    if tr.diverged or not np.all(np.isfinite(tr.theta)) or not np.all(np.isfinite(tr.beta)):
        raise DataError(f"{plan.name}: the simulation diverged with these parameters")
    if n_pre:
        cut = slice(n_pre, None)
        u = u[cut].copy()
        tr = Trajectory(tr.t[:n_rec].copy(), u, tr.theta[cut].copy(), tr.omega[cut].copy(), tr.beta[cut].copy(),
                        tr.beta_dot[cut].copy(), tr.ts, tr.memory, tr.diverged)
        n = n_rec
    d = _drift(n, ts, drift, drift_kind, g_drift)
    nz = (lambda: g_noise.normal(0.0, noise_std, n)) if noise_std > 0 else (lambda: np.zeros(n))
    theta_m = quantize(tr.theta + nz(), encoder_counts)
    beta_m = quantize(tr.beta + d + nz(), encoder_counts)
    source = {
        "generator": "furuta_model.generate",
        "role": plan.role,
        "kind": plan.kind,
        "params": p.as_dict(),
        "ts": ts,
        "memory": memory,
        "encoder_counts": int(encoder_counts),
        "noise_std": float(noise_std),
        "drift": float(drift),
        "drift_kind": drift_kind,
        "lead_in_s": n_lead * ts,
        "start": start,
        "pre_roll_s": n_pre * ts,
        "max_beta_deg": math.degrees(_peak(tr)),
        "velocity": "true rates",
        **{k: v for k, v in info.items()},
        "options": dict(plan.options),
    }
    exp = Experiment(name=plan.name, ts=ts, u=u, theta=theta_m, beta=beta_m, omega=tr.omega.copy(),
                     beta_dot=tr.beta_dot.copy(),
                     x0=Experiment.initial_state(theta_m, beta_m, ts, tr.omega, tr.beta_dot),
                     source=source)
    return exp, tr


def generate_paper_experiments(
    params: ParamsLike = PAPER_PARAMS,
    *,
    ts: float = DEFAULT_TS,
    duration: float = 30.0,
    memory: int | None = DEFAULT_MEMORY,
    encoder_counts: int = 2048,
    noise_std: float = 0.0,
    drift: float = 0.0,
    seed: int = 0,
    max_angle: float | None = math.radians(150),
    drift_kind: str = "sine",
    plan: Sequence[ExperimentPlan] = PAPER_PLAN,
    min_fit: float = 97.0,
    start: str | Sequence[str] = "rest",
) -> list[Experiment]:
    """Generate the paper's 8 experiments (first 5 train, last 3 test; names exp1..exp8).

    Parameters
    ----------
    params : FurutaParams or mapping
        True parameters (default the paper's Eq. 23 values).
    ts : float
        Sample period, s.
    duration : float
        Length of each experiment, s.
    memory : int or None
        GL memory of the true model (None: full memory).
    encoder_counts : int
        Encoder counts per revolution for the measured angles (0: no quantisation).
    noise_std : float
        White measurement noise on theta and beta, rad (std).
    drift : float
        Amplitude of a slow drift added to the measured beta, rad.
    seed : int
        Seed of everything random (phases, PRBS registers, noise, drift).
    max_angle : float or None
        Largest pendulum swing allowed in a closed-loop run, rad (None: no limit; may go over the top).
    drift_kind : {"sine", "walk"}
    plan : sequence of ExperimentPlan
        What each experiment does (default :data:`PAPER_PLAN`).
    min_fit : float
        Hypersensitivity guard for the closed-loop runs, %: their bursts are shortened (and the target
        lowered a little) until every one-parameter change of 0.1 % still leaves a beta fit of at least
        ``min_fit`` against the exact trajectory (``-inf``: no guard). The fit reached is in ``source``.
    start : str or sequence of str
        How each recording begins: ``"rest"``, ``"input"``, ``"moving"`` (module docstring), one for
        all or one per experiment; ``"mixed"`` cycles through the three.

    Returns
    -------
    list of Experiment
        ``source`` holds the role ("train"/"test"), the generator settings and the true parameters.

    Examples
    --------
    >>> exps = generate_paper_experiments(duration=2.0)
    >>> [e.name for e in exps][:3], exps[0].n
    (['exp1', 'exp2', 'exp3'], 1000)
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidInputError(f"seed must be a non-negative integer, got {seed!r}")
    seqs = np.random.SeedSequence(int(seed)).spawn(len(plan))
    if isinstance(start, str):
        starts = [STARTS[i % len(STARTS)] for i in range(len(plan))] if start == "mixed" else [start] * len(plan)
    else:
        starts = list(start)
        if len(starts) != len(plan):
            raise InvalidInputError(f"start needs one entry per experiment ({len(plan)}), got {len(starts)}")
    out = []
    for pl, ss, st in zip(plan, seqs, starts):
        e, _ = generate_experiment(pl, params, ts=ts, duration=duration, memory=memory,
                                   encoder_counts=encoder_counts, noise_std=noise_std, drift=drift,
                                   drift_kind=drift_kind, max_angle=max_angle, min_fit=min_fit,
                                   rng=np.random.default_rng(ss), start=st)
        src = dict(e.source)
        src["seed"] = int(seed)
        out.append(Experiment(e.name, e.ts, e.u, e.theta, e.beta, e.omega, e.beta_dot, e.x0, src, e.extras))
    return out


def sensitivity(exp: Experiment, params: ParamsLike = PAPER_PARAMS, *, rel: float = 1e-3,
                memory: int | None = DEFAULT_MEMORY) -> dict[str, float]:
    """How hard an experiment is to fit by free-run output error: the worst beta error when any one
    parameter is off by ``+-rel`` (relative), replaying the recorded input.

    Returns
    -------
    dict
        ``rmse_beta`` (rad): the largest RMSE of beta (against the measured beta) over the 12
        perturbed runs; ``fit_beta`` (%): the lowest beta fit among them; ``rmse_truth`` and
        ``fit_truth``: the same at the unperturbed parameters (the quantisation/noise floor).
    """
    from .metrics import fit_percent

    p = as_params(params)
    x = p.to_array()
    tr = simulate(p, exp.u, ts=exp.ts, memory=memory)
    out = {"rmse_truth": float(np.sqrt(np.mean((tr.beta - exp.beta) ** 2))),
           "fit_truth": float(fit_percent(exp.beta, tr.beta, ts=exp.ts)), "rmse_beta": 0.0, "fit_beta": 100.0}
    for j in range(x.size):
        for sg in (1.0, -1.0):
            y = x.copy()
            y[j] *= 1.0 + sg * rel
            b = simulate(FurutaParams.from_array(y), exp.u, ts=exp.ts, memory=memory, x0=exp.x0).beta
            if not np.all(np.isfinite(b)):
                out["rmse_beta"], out["fit_beta"] = math.inf, -math.inf
                continue
            out["rmse_beta"] = max(out["rmse_beta"], float(np.sqrt(np.mean((b - exp.beta) ** 2))))
            out["fit_beta"] = min(out["fit_beta"], float(fit_percent(exp.beta, b, ts=exp.ts)))
    return out


def write_paper_bags(out_dir: str | Path, params: ParamsLike = PAPER_PARAMS, *, storage: str = "mcap",
                     overwrite: bool = False, **kw: Any) -> list[Path]:
    """Generate the 8 experiments and write them as bags ``out_dir/exp1`` ... ``out_dir/exp8``.

    Keyword arguments go to :func:`generate_paper_experiments`. Existing experiment bags are refused
    (:class:`DataError`, nothing written) unless ``overwrite=True``, which replaces only those
    directories. The generator settings and true parameters go into each bag's metadata
    (``custom_data["furuta.generator"]``, JSON).

    Returns
    -------
    list of Path
        The bag directories, train first.
    """
    return write_generated_bags(generate_paper_experiments(params, **kw), out_dir, storage=storage,
                                overwrite=overwrite)


def write_generated_bags(exps: Sequence[Experiment], out_dir: str | Path, *, storage: str = "mcap",
                         overwrite: bool = False) -> list[Path]:
    """Write experiments as bags ``out_dir/<name>``, their ``source`` as ``custom_data["furuta.generator"]``.

    Existing bags are refused (:class:`DataError`, nothing written) unless ``overwrite=True``, which
    replaces only those directories.
    """
    from .io.bags import write_experiment_bag

    out = Path(out_dir).expanduser()
    targets = [out / e.name for e in exps]
    if len(set(targets)) != len(targets):
        raise InvalidInputError("experiment names must be unique to become bag directories")
    existing = [t for t in targets if t.exists()]
    if existing and not overwrite:
        raise DataError(f"{len(existing)} bags already exist ({', '.join(str(t) for t in existing[:3])}"
                        f"{', ...' if len(existing) > 3 else ''}); "
                        "refusing to overwrite them (pass overwrite=True / --overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    for t in existing:
        shutil.rmtree(t) if t.is_dir() else t.unlink()
    for e, t in zip(exps, targets):
        meta = json.dumps(dict(e.source), sort_keys=True)
        write_experiment_bag(t, e, storage=storage, custom_data={"furuta.generator": meta})
    return targets


def _parse_params(args: argparse.Namespace) -> FurutaParams:
    if args.params and args.params_json:
        raise InvalidInputError("give --params or --params-json, not both")
    if args.params_json:
        try:
            d = json.loads(Path(args.params_json).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InvalidInputError(f"--params-json {args.params_json}: {exc}") from None
        if isinstance(d, dict) and "params" in d and isinstance(d["params"], dict):
            d = d["params"]  # a result.json
        return as_params(d).validate()
    if args.params:
        try:
            vals = [float(v) for v in args.params.split(",")]
            if len(vals) != len(PARAM_NAMES):
                raise ValueError
        except ValueError:
            raise InvalidInputError(f"--params must be 6 comma-separated numbers {','.join(PARAM_NAMES)}, "
                                    f"got {args.params!r}") from None
        try:
            return FurutaParams.from_array(vals).validate()
        except InvalidInputError as exc:
            raise InvalidInputError(f"--params {args.params}: {exc}") from None
    return PAPER_PARAMS


def main(argv: Sequence[str] | None = None) -> int:
    """``furuta-generate``: write the paper's 8 experiments as bags (exit 0 on success)."""
    ap = argparse.ArgumentParser(prog="furuta-generate", description=(
        "Generate the paper's 8 experiments (exp1-exp5 train, exp6-exp8 test; 30 s at 500 Hz) from known "
        "parameters as rosbag2 bags: energy-pumping swings and gentle multisine/PRBS/chirp runs, "
        "with encoder quantisation and optional noise and drift."))
    ap.add_argument("--out", default="bags/paper", help="output directory (default: bags/paper)")
    ap.add_argument("--params", help="true parameters alpha,a,b,gl,d,k (default: the paper's values)")
    ap.add_argument("--params-json", help="JSON file with the six parameters (or a result.json)")
    ap.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")
    ap.add_argument("--noise", type=float, default=0.0, help="white noise std on theta and beta, rad")
    ap.add_argument("--drift", type=float, default=0.0, help="slow drift amplitude on beta, rad")
    ap.add_argument("--drift-kind", choices=("sine", "walk"), default="sine")
    ap.add_argument("--encoder-counts", type=int, default=2048, help="counts per revolution (0: none)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per experiment (default 30)")
    ap.add_argument("--ts", type=float, default=DEFAULT_TS, help=f"sample period, s (default {DEFAULT_TS:g})")
    ap.add_argument("--memory", type=_memory, default=DEFAULT_MEMORY,
                    help=f"GL memory of the true model, samples, or 'full' (or 0) (default {DEFAULT_MEMORY})")
    ap.add_argument("--max-angle", type=float, default=150.0,
                    help="largest swing of the energy-pumping runs, deg (0: no limit)")
    ap.add_argument("--start", choices=STARTS + ("mixed",), default="rest",
                    help="how each recording begins: rest (0 V lead-in, default), input (excitation from "
                         "sample 0), moving (recording started late, mid-motion), mixed (the three in turn)")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ap.add_argument("--overwrite", action="store_true", help="replace existing exp1..exp8 bags")
    ap.add_argument("--sensitivity", type=float, metavar="REL", default=None,
                    help="also report each experiment's worst beta RMSE/fit when one parameter is off by "
                         "REL (relative, e.g. 0.001): how hard it is to fit by free-run output error")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except BrokenPipeError:  # output piped into head & co.
        return 0


def _memory(text: str) -> int | None:
    """``--memory``: :func:`~furuta_model.params.parse_memory` (argparse reports a ValueError as invalid)."""
    return parse_memory(text)


def _run(args: argparse.Namespace) -> int:
    try:
        p = _parse_params(args)
        t0 = time.perf_counter()
        exps = generate_paper_experiments(
            p, ts=args.ts, duration=args.duration, memory=args.memory,
            encoder_counts=args.encoder_counts, noise_std=args.noise, drift=args.drift,
            drift_kind=args.drift_kind, seed=args.seed, start=args.start,
            max_angle=None if args.max_angle == 0 else math.radians(args.max_angle))
        t1 = time.perf_counter()
        paths = write_generated_bags(exps, args.out, storage=args.storage, overwrite=args.overwrite)
        t2 = time.perf_counter()
    except FurutaError as exc:
        print(f"furuta-generate: error: {exc}", file=sys.stderr)
        return 1
    print(f"generated {len(exps)} experiments in {t1 - t0:.1f} s, wrote {len(paths)} {args.storage} bags "
          f"in {t2 - t1:.1f} s; true params {p.as_dict()}")
    w = max(len(str(x)) for x in paths) + 2
    head = f"{'bag':<{w}} {'role':<6} {'kind':<10} {'u max V':>8} {'max |beta| deg':>15}"
    if args.sensitivity:
        head += f" {'beta fit %':>10} {'fit % at +-' + format(args.sensitivity, 'g'):>14} {'rmse rad':>9}"
    print(head)
    for path, e in zip(paths, exps):
        src = e.source
        line = (f"{str(path):<{w}} {src['role']:<6} {src['kind']:<10} {np.max(np.abs(e.u)):8.2f} "
                f"{src['max_beta_deg']:15.1f}")
        if args.sensitivity:
            sv = sensitivity(e, p, rel=args.sensitivity, memory=args.memory)
            line += f" {sv['fit_truth']:10.2f} {sv['fit_beta']:14.2f} {sv['rmse_beta']:9.4f}"
        print(line)
    train = " ".join(str(x) for x, e in zip(paths, exps) if e.source["role"] == "train")
    test = " ".join(str(x) for x, e in zip(paths, exps) if e.source["role"] == "test")
    print(f"identify with: furuta-identify --train {train} --test {test} --out results")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
