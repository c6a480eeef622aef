"""Simulation of the hybrid fractional-order servo / integer-order pendulum model (Eq. 5–11).

The reference discretisation (every part of the project keeps to it):

* rest before k = 0; the Caputo form applies GL to ``e = omega - omega0``:
  ``e[k] = (a*omega0 + b*u[k] - Ts^-alpha * sum_{j=1}^{min(k, M-1)} g_j e[k-j]) / (Ts^-alpha - a)``,
  ``omega[k] = omega0 + e[k]`` (Eq. 8; with ``omega0 = 0`` exactly the paper's form);
* ``theta[0] = theta0``, ``theta[k] = theta[k-1] + Ts*omega[k]`` for k >= 1;
* ``beta[0] = beta0``, ``betad[0] = betad0``; for k = 0..N-2:
  ``betadd[k] = -gl*sin(beta[k]) - d*betad[k] + k*omega[k]*cos(beta[k])``,
  ``betad[k+1] = betad[k] + Ts*betadd[k]``, ``beta[k+1] = beta[k] + Ts*betad[k+1]`` (Eq. 9–11).

``memory=None`` means full memory (all k past samples).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels
from .errors import InvalidInputError
from .fractional import _check_memory, gl_weights
from .params import DEFAULT_MEMORY, DEFAULT_TS, PARAM_NAMES, FurutaParams, ParamsLike, as_params, check_physical

State = tuple[float, float, float, float]


@dataclass(frozen=True)
class Trajectory:
    """One simulated (or measured) run; every array has length N.

    Attributes
    ----------
    t : ndarray
        Sample times ``t_k = k * ts`` in s.
    u : ndarray
        Input voltage in V.
    theta, omega : ndarray
        Arm angle (rad) and velocity (rad/s).
    beta, beta_dot : ndarray
        Pendulum angle from the downward position (rad) and its rate (rad/s).
    ts : float
        Sample period in s.
    memory : int or None
        GL memory length used (None: full memory).
    diverged : bool
        True if the simulation blew up; the arrays hold NaN from that sample on.
    """

    t: NDArray[np.float64]
    u: NDArray[np.float64]
    theta: NDArray[np.float64]
    omega: NDArray[np.float64]
    beta: NDArray[np.float64]
    beta_dot: NDArray[np.float64]
    ts: float
    memory: int | None
    diverged: bool = False

    def __len__(self) -> int:
        return int(self.t.size)

    def state(self) -> NDArray[np.float64]:
        """Return the state history as an ``(N, 4)`` array ``[theta, omega, beta, beta_dot]``."""
        return np.column_stack([self.theta, self.omega, self.beta, self.beta_dot])


def _check_ts(ts: float) -> float:
    if isinstance(ts, bool) or not isinstance(ts, (int, float, np.floating)) or not math.isfinite(ts) or ts <= 0:
        raise InvalidInputError(f"ts must be a positive, finite sample period in seconds, got {ts!r}")
    return float(ts)


def _check_u(u: ArrayLike, name: str = "u") -> NDArray[np.float64]:
    arr = np.asarray(u, dtype=np.float64)
    if arr.ndim != 1:
        raise InvalidInputError(f"{name} must be a 1-D array of volts, got shape {arr.shape}")
    if arr.size == 0:
        raise InvalidInputError(f"{name} is empty: need at least one sample")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InvalidInputError(f"{name} must be finite: {name}[{i}] = {arr[i]} ({int(bad.sum())} bad samples)")
    return np.ascontiguousarray(arr)


def _check_x0(x0: Sequence[float]) -> State:
    arr = np.asarray(x0, dtype=np.float64).ravel()
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"x0 must be 4 finite numbers (theta0, omega0, beta0, beta_dot0), got {x0!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def _memory_int(memory: int | None) -> int:
    """Memory as the kernels take it: 0 means full memory."""
    return 0 if memory is None else _check_memory(memory)


def simulate(
    params: ParamsLike,
    u: ArrayLike,
    *,
    ts: float = DEFAULT_TS,
    memory: int | None = DEFAULT_MEMORY,
    x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
) -> Trajectory:
    """Simulate the hybrid model on an input voltage sequence (compiled fast path).

    Parameters
    ----------
    params : FurutaParams or mapping
        The six parameters ``alpha, a, b, gl, d, k``.
    u : array_like, shape (N,)
        Input voltage in V at ``t_k = k * ts``.
    ts : float
        Sample period in s.
    memory : int or None
        GL memory length M (>= 1); None for full memory.
    x0 : sequence of 4 floats
        Initial state ``(theta0, omega0, beta0, beta_dot0)`` in rad and rad/s.

    Returns
    -------
    Trajectory

    References
    ----------
    Paper Eq. 8–11, made unambiguous as in the module docstring.

    Examples
    --------
    >>> from furuta_model import simulate, PAPER_PARAMS
    >>> tr = simulate(PAPER_PARAMS, [1.0] * 500)
    >>> round(float(tr.omega[-1]), 3)
    2.352
    """
    p = as_params(params)
    check_physical(p.to_array())
    uu = _check_u(u)
    ts = _check_ts(ts)
    m = _memory_int(memory)
    th0, w0, b0, bd0 = _check_x0(x0)
    n = uu.size
    theta, omega, beta, betad = (np.empty(n) for _ in range(4))
    ok = _kernels.simulate_into(p.alpha, p.a, p.b, p.gl, p.d, p.k, uu, n, ts, m, th0, w0, b0, bd0,
                                theta, omega, beta, betad)
    return Trajectory(np.arange(n) * ts, uu, theta, omega, beta, betad, ts, memory, not ok)


def simulate_reference(
    params: ParamsLike,
    u: ArrayLike,
    *,
    ts: float = DEFAULT_TS,
    memory: int | None = DEFAULT_MEMORY,
    x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
) -> Trajectory:
    """Plain-Python implementation of the reference discretisation, line by line (slow; for tests)."""
    p = as_params(params)
    check_physical(p.to_array())
    uu = _check_u(u)
    ts = _check_ts(ts)
    th0, w0, b0, bd0 = _check_x0(x0)
    n = uu.size
    m = n if memory is None else min(_check_memory(memory), n)
    g = gl_weights(p.alpha, max(m, 1))
    h = ts ** (-p.alpha)
    e = np.zeros(n)
    theta, omega, beta, betad = (np.zeros(n) for _ in range(4))
    beta[0], betad[0] = b0, bd0
    for k in range(n):
        acc = 0.0
        for j in range(1, min(k, m - 1) + 1):
            acc += g[j] * e[k - j]
        e[k] = (p.a * w0 + p.b * uu[k] - h * acc) / (h - p.a)
        omega[k] = w0 + e[k]
        theta[k] = th0 if k == 0 else theta[k - 1] + ts * omega[k]
        if k < n - 1:
            bdd = -p.gl * math.sin(beta[k]) - p.d * betad[k] + p.k * omega[k] * math.cos(beta[k])
            betad[k + 1] = betad[k] + ts * bdd
            beta[k + 1] = beta[k] + ts * betad[k + 1]
    return Trajectory(np.arange(n) * ts, uu, theta, omega, beta, betad, ts, memory, False)


@dataclass(frozen=True)
class BatchTrajectory:
    """Trajectories of many parameter sets over many experiments.

    Arrays have shape ``(n_sets, n_experiments, n_max)``; samples past an experiment's length are NaN.
    """

    theta: NDArray[np.float64]
    omega: NDArray[np.float64]
    beta: NDArray[np.float64]
    beta_dot: NDArray[np.float64]
    lengths: NDArray[np.int64]
    ts: float
    memory: int | None


def _pack_inputs(inputs: Sequence[ArrayLike]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    if isinstance(inputs, np.ndarray) and inputs.ndim == 1:
        inputs = [inputs]
    us = [_check_u(u, f"inputs[{i}]") for i, u in enumerate(inputs)]
    if not us:
        raise InvalidInputError("inputs is empty: need at least one experiment")
    lengths = np.array([u.size for u in us], dtype=np.int64)
    U = np.zeros((len(us), int(lengths.max())))
    for i, u in enumerate(us):
        U[i, : u.size] = u
    return U, lengths


def _pack_params(params: ArrayLike | ParamsLike | Sequence[ParamsLike]) -> NDArray[np.float64]:
    if isinstance(params, FurutaParams) or hasattr(params, "keys"):
        P = as_params(params).to_array()[None, :]  # type: ignore[arg-type]
    elif isinstance(params, (list, tuple)) and params and isinstance(params[0], (FurutaParams, dict)):
        P = np.array([as_params(q).to_array() for q in params])  # type: ignore[arg-type]
    else:
        P = np.asarray(params, dtype=np.float64)
        if P.ndim == 1:
            P = P[None, :]
    if P.ndim != 2 or P.shape[1] != len(PARAM_NAMES):
        raise InvalidInputError(f"params must have shape (n_sets, 6) in order {PARAM_NAMES}, got {P.shape}")
    return np.ascontiguousarray(P)


def _pack_x0(x0s: ArrayLike | None, n_p: int, n_e: int) -> NDArray[np.float64]:
    if x0s is None:
        return np.zeros((n_p, n_e, 4))
    X = np.asarray(x0s, dtype=np.float64)
    if X.shape == (4,):
        X = np.broadcast_to(X, (n_p, n_e, 4))
    elif X.shape == (n_e, 4):
        X = np.broadcast_to(X[None], (n_p, n_e, 4))
    elif X.shape != (n_p, n_e, 4):
        raise InvalidInputError(f"x0 must have shape (4,), (n_experiments, 4) or (n_sets, n_experiments, 4), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InvalidInputError("x0 must be finite")
    return np.ascontiguousarray(X)


def simulate_batch(
    params: ArrayLike | Sequence[ParamsLike],
    inputs: Sequence[ArrayLike],
    *,
    ts: float = DEFAULT_TS,
    memory: int | None = DEFAULT_MEMORY,
    x0: ArrayLike | None = None,
) -> BatchTrajectory:
    """Simulate many parameter sets over many experiments in one compiled, parallel call.

    Parameters
    ----------
    params : array_like, shape (n_sets, 6), or a sequence of FurutaParams
    inputs : sequence of 1-D arrays
        One voltage sequence per experiment (lengths may differ).
    ts, memory
        As in :func:`simulate`.
    x0 : array_like, optional
        Initial states: ``(4,)``, ``(n_experiments, 4)`` or ``(n_sets, n_experiments, 4)``.

    Returns
    -------
    BatchTrajectory
        Parameter sets outside the physical ranges, or runs that diverge, give NaN trajectories.
    """
    P = _pack_params(params)
    U, lengths = _pack_inputs(inputs)
    ts = _check_ts(ts)
    m = _memory_int(memory)
    X0 = _pack_x0(x0, P.shape[0], U.shape[0])
    shape = (P.shape[0], U.shape[0], U.shape[1])
    theta, omega, beta, betad = (np.full(shape, np.nan) for _ in range(4))
    _kernels.batch_simulate(P, U, lengths, X0, ts, m, theta, omega, beta, betad)
    return BatchTrajectory(theta, omega, beta, betad, lengths, ts, memory)


@nb.njit(cache=True, fastmath=_kernels._FM)
def _stepper_advance(s, z, q, uk, k):  # pragma: no cover - compiled
    """One sample of :class:`Stepper`: :func:`_kernels._step` with ``simulate_into``'s bookkeeping.

    ``s`` holds the carried state ``[theta, beta, Ts*beta_dot, sin beta, cos beta, beta_dot0, cu, c0,
    omega0, c_d, c_g, c_k, ts, samples since the reset]`` (updated in place), ``z``/``q`` the servo's
    transposed-direct-form state and taps. Returns theta, omega, beta, beta_dot of sample ``k``.
    """
    th, bt, dl, sb, cb = s[0], s[1], s[2], s[3], s[4]
    ts = s[12]
    bd_k = dl * (1.0 / ts) if s[13] > 0.0 else s[5]
    th, w, bk, bt, dl, sb, cb = _kernels._step(k, uk, z, q, z.size - 1, s[6], s[7], s[8], s[9], s[10], s[11],
                                               ts, th, bt, dl, sb, cb)
    if (k & (_kernels._RESYNC - 1)) == _kernels._RESYNC - 1 or not abs(dl) < _kernels._SMALL:
        sb = math.sin(bt)
        cb = math.cos(bt)
    s[0], s[1], s[2], s[3], s[4] = th, bt, dl, sb, cb
    s[13] += 1.0
    return th, w, bk, bd_k


class Stepper:
    """Advance the reference discretisation one sample at a time (for nodes and streaming predictors).

    ``step(u_k)`` consumes the input of sample k and returns the state at sample k,
    ``(theta[k], omega[k], beta[k], beta_dot[k])``, as :func:`simulate` computes it: both step the
    one compiled step of the discretisation (``_kernels._step``, with the same taps, set-up and
    re-synchronisation of sin and cos). Not bit for bit: the compiler rounds the servo's sums in
    ``simulate``'s loop in another order than in one call a sample (within 1e-15 rad over 15,000
    samples at M = 50 with the paper's parameters). A run that :func:`simulate` stops as diverged
    (NaN from there) keeps going here; its values grow without bound or become inf/NaN.

    Parameters
    ----------
    params : FurutaParams or mapping
    ts : float
    memory : int or None
        GL memory; None keeps the whole history (memory then grows with time: the servo's taps double
        when the samples since the reset reach them, and the run since the reset is replayed).
    x0 : initial state ``(theta0, omega0, beta0, beta_dot0)``.

    Examples
    --------
    >>> from furuta_model import PAPER_PARAMS
    >>> s = Stepper(PAPER_PARAMS)
    >>> s.step(1.0)[1] > 0
    True
    """

    #: taps a full-memory stepper starts with (doubled as the history grows)
    _FULL_TAPS = 1024

    def __init__(self, params: ParamsLike, ts: float = DEFAULT_TS, memory: int | None = DEFAULT_MEMORY,
                 x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> None:
        self.params = as_params(params)
        check_physical(self.params.to_array())
        self.ts = _check_ts(ts)
        self.memory = memory if memory is None else _check_memory(memory)
        self.reset(x0)

    def reset(self, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> None:
        """Restart from rest history at state ``x0`` (sample index back to 0)."""
        self._x0 = _check_x0(x0)
        self.k = 0
        self._u: list[float] | None = None if self.memory is not None else []
        self._setup(max(self.memory, 1) if self.memory is not None else self._FULL_TAPS)

    def _setup(self, m: int) -> None:
        # the taps and carried state exactly as _kernels.simulate_into sets them up
        p = self.params
        th0, w0, b0, bd0 = self._x0
        ok, q, cu, c0, w0_, gl, d, kc, th, bt, bd = _kernels._lane_setup(
            np.array([[p.alpha, p.a, p.b, p.gl, p.d, p.k]]), 0, np.array([[[th0, w0, b0, bd0]]]), 0, m, self.ts)
        assert ok  # check_physical admitted the parameters
        ts = self.ts
        self._q = q
        self._z = np.zeros(m)
        self._s = np.array([th, bt, ts * bd, math.sin(bt), math.cos(bt), bd, cu, c0, w0_, 1.0 - ts * d,
                            ts * ts * gl, ts * ts * kc, ts, 0.0])

    def _grow(self) -> None:
        """Full memory: double the taps and replay the run since the reset into them."""
        assert self._u is not None
        k, u = self.k, self._u
        self._setup(2 * self._z.size)
        for i, ui in enumerate(u):
            _stepper_advance(self._s, self._z, self._q, ui, k - len(u) + i)

    def pendulum_ahead(self) -> tuple[float, float]:
        """The pendulum's state ``(beta[k], beta_dot[k])`` of the next sample k, which the step of
        sample k-1 has already computed (Eq. 10-11); the start state before the first step.

        Exactly what the next :meth:`step` returns for them (the simulator node hands it to a new model
        on a live parameter change).
        """
        s = self._s
        bd = s[2] * (1.0 / s[12]) if s[13] > 0.0 else s[5]
        return float(s[1]), float(bd)

    def step(self, u: float) -> State:
        """Consume ``u[k]`` (V); return the state at sample k."""
        u = float(u)
        if not math.isfinite(u):
            raise InvalidInputError(f"u must be finite, got {u}")
        if self._u is not None:
            if len(self._u) >= self._z.size:
                self._grow()
            self._u.append(u)
        out = _stepper_advance(self._s, self._z, self._q, u, self.k)
        self.k += 1
        return out


def batch_cost(
    params: ArrayLike,
    inputs: Sequence[ArrayLike],
    theta_meas: Sequence[ArrayLike],
    beta_meas: Sequence[ArrayLike],
    *,
    ts: float = DEFAULT_TS,
    memory: int | None = DEFAULT_MEMORY,
    x0: ArrayLike | None = None,
    start: int | Sequence[int] = 250,
    w_theta: float = 1.0,
    w_beta: float = 3.0,
) -> NDArray[np.float64]:
    """Output-error cost of Eq. 13 per (parameter set, experiment), fused with the simulation.

    ``J[p, e] = w_theta * sum_{k >= start_e} (theta_e[k] - theta_hat[k])^2 + w_beta * (same for beta)``.
    Parameter sets outside the physical ranges and diverging runs cost ``inf`` (never NaN, never an
    exception), so an optimizer can evaluate any proposal.

    Returns
    -------
    ndarray, shape (n_sets, n_experiments)
    """
    P = _pack_params(params)
    U, lengths = _pack_inputs(inputs)
    n_e = U.shape[0]
    if len(theta_meas) != n_e or len(beta_meas) != n_e:
        raise InvalidInputError(f"need one theta and one beta record per experiment ({n_e})")
    Yth = np.zeros_like(U)
    Ybe = np.zeros_like(U)
    for i in range(n_e):
        a = np.asarray(theta_meas[i], dtype=np.float64)
        b = np.asarray(beta_meas[i], dtype=np.float64)
        if a.shape != (lengths[i],) or b.shape != (lengths[i],):
            raise InvalidInputError(f"experiment {i}: theta/beta must have the input's length {lengths[i]}")
        Yth[i, : a.size] = a
        Ybe[i, : b.size] = b
    st = np.broadcast_to(np.asarray(start, dtype=np.int64), (n_e,)).copy()
    X0 = _pack_x0(x0, P.shape[0], n_e)
    out = np.empty((P.shape[0], n_e))
    _kernels.batch_cost(P, U, lengths, X0, Yth, Ybe, st, _check_ts(ts), _memory_int(memory),
                        float(w_theta), float(w_beta), out)
    return out
