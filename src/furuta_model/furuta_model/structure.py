"""Model structures: the one interface through which identification talks to a model.

A *structure* maps a parameter vector ``x`` of length ``d`` (named by ``param_names``, searched within
``bounds``) to predictions of measured experiments, and scores them with the output-error cost of
Eq. 13. The identification pipeline (optimizers, least-squares polish, initial-state estimation,
curriculum, drift terms, metrics, report) only ever uses the :class:`ModelStructure` protocol, so the
paper's six-parameter model (:class:`PaperStructure`), structures with extra effect parameters (the
discrepancy workflow) and other prediction protocols (closed loop, multiple shooting) all plug in.

Data are packed once into a :class:`PreparedData` (time-padded arrays ready for the compiled
kernels), so a cost call does no repacking.

Conventions: x0 is the state ``(theta0, omega0, beta0, beta_dot0)`` in rad and rad/s; costs are
``(n_sets, n_experiments)`` arrays, ``inf`` for invalid parameters or diverged runs (never NaN, never
an exception); batched trajectories are ``(n_sets, n_experiments, n_max)`` NaN-padded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from . import _kernels
from .effects import EffectStructure, paper_outputs
from .errors import InvalidInputError
from .experiment import Experiment
from .fractional import _check_memory
from .initial_state import pre_sample_state, pre_sample_states
from .hybrid import DEFAULT_MEMORY, Trajectory
from .metrics import DEFAULT_TRANSIENT, transient_samples
from .params import PARAM_NAMES, FurutaParams, bounds_array, check_physical

__all__ = [
    "PreparedData", "ModelStructure", "SupportsTrajectories", "PaperStructure", "MultipleShooting",
    "batch_outputs", "output_residuals", "measured_rates", "multiple_shooting",
]


def _memory_int(memory: int | None) -> int:
    return 0 if memory is None else _check_memory(memory)


@dataclass(frozen=True, eq=False)
class PreparedData:
    """Experiments packed for batched evaluation (one sample period, NaN-free, zero-padded).

    Attributes
    ----------
    experiments : tuple of Experiment
        The experiments themselves (for structures that need extras, rates, provenance).
    names : tuple of str
        Experiment names, in order.
    U : ndarray, shape (E, Nmax)
        Input voltages in V, zero-padded past each length.
    lengths : ndarray of int64, shape (E,)
        Samples per experiment.
    Yth, Ybe : ndarray, shape (E, Nmax)
        Measured theta and beta in rad, zero-padded.
    X0 : ndarray, shape (E, 4)
        Initial states from the experiments (``Experiment.x0``).
    start : ndarray of int64, shape (E,)
        First sample that counts in the cost (transient exclusion).
    ts : float
        Sample period in s (the same for all experiments).
    memory : int or None
        GL memory length M (None: full memory).
    w_theta, w_beta : float
        Weights of Eq. 13.
    transient : float
        Transient exclusion in s that ``start`` came from.
    """

    experiments: tuple[Experiment, ...]
    names: tuple[str, ...]
    U: NDArray[np.float64]
    lengths: NDArray[np.int64]
    Yth: NDArray[np.float64]
    Ybe: NDArray[np.float64]
    X0: NDArray[np.float64]
    start: NDArray[np.int64]
    ts: float
    memory: int | None
    w_theta: float
    w_beta: float
    transient: float = DEFAULT_TRANSIENT

    @classmethod
    def from_experiments(
        cls,
        exps: Sequence[Experiment],
        *,
        memory: int | None = DEFAULT_MEMORY,
        transient: float = DEFAULT_TRANSIENT,
        w_theta: float = 1.0,
        w_beta: float = 3.0,
    ) -> "PreparedData":
        """Pack experiments for the kernels.

        Parameters
        ----------
        exps : sequence of Experiment
            At least one; all with the same ``ts`` (within 1e-9 relative).
        memory : int or None
            GL memory length M.
        transient : float
            Leading time excluded from the cost, s.
        w_theta, w_beta : float
            Non-negative weights of Eq. 13 (not both zero).

        Raises
        ------
        InvalidInputError
            Empty list, mixed sample periods, experiments too short for the transient exclusion,
            bad weights.
        """
        exps = tuple(exps)
        if not exps:
            raise InvalidInputError("experiments is empty: need at least one experiment")
        for i, e in enumerate(exps):
            if not isinstance(e, Experiment):
                raise InvalidInputError(f"experiments[{i}] must be an Experiment, got {type(e).__name__}")
        ts = float(exps[0].ts)
        for e in exps[1:]:
            if abs(e.ts - ts) > 1e-9 * ts:
                raise InvalidInputError(
                    f"experiments must share one sample period: {exps[0].name!r} has ts={ts} s, "
                    f"{e.name!r} has ts={e.ts} s (resample one of them)")
        if not (np.isfinite(w_theta) and np.isfinite(w_beta) and w_theta >= 0 and w_beta >= 0
                and w_theta + w_beta > 0):
            raise InvalidInputError(f"w_theta and w_beta must be >= 0 and not both 0, got {w_theta}, {w_beta}")
        if not (np.isfinite(transient) and transient >= 0):
            raise InvalidInputError(f"transient must be >= 0 s, got {transient}")
        memory = None if memory is None else _check_memory(memory)
        k0 = transient_samples(ts, transient)
        lengths = np.array([e.n for e in exps], dtype=np.int64)
        for e in exps:
            if e.n <= k0:
                raise InvalidInputError(
                    f"experiment {e.name!r} has {e.n} samples, not more than the transient exclusion of "
                    f"{transient} s ({k0} samples)")
        nmax = int(lengths.max())
        U = np.zeros((len(exps), nmax))
        Yth = np.zeros((len(exps), nmax))
        Ybe = np.zeros((len(exps), nmax))
        for i, e in enumerate(exps):
            U[i, : e.n] = e.u
            Yth[i, : e.n] = e.theta
            Ybe[i, : e.n] = e.beta
        X0 = np.array([np.asarray(e.x0, dtype=np.float64).reshape(4) for e in exps])
        if not np.all(np.isfinite(X0)):
            bad = [e.name for e, x in zip(exps, X0) if not np.all(np.isfinite(x))]
            raise InvalidInputError(f"experiments {bad} have a non-finite initial state x0")
        start = np.full(len(exps), k0, dtype=np.int64)
        return cls(exps, tuple(e.name for e in exps), U, lengths, Yth, Ybe, np.ascontiguousarray(X0),
                   start, ts, memory, float(w_theta), float(w_beta), float(transient))

    @cached_property
    def rates(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Measured arm and pendulum rates ``(E, Nmax)`` in rad/s, zero-padded (:func:`measured_rates`)."""
        OM = np.zeros_like(self.U)
        BD = np.zeros_like(self.U)
        for i, e in enumerate(self.experiments):
            om, bd = measured_rates(e)
            OM[i, : e.n] = om
            BD[i, : e.n] = bd
        return OM, BD

    @property
    def n_experiments(self) -> int:
        """Number of experiments E."""
        return int(self.lengths.size)

    @property
    def n_counted(self) -> NDArray[np.int64]:
        """Samples that count in the cost, per experiment (length minus transient exclusion)."""
        return np.maximum(self.lengths - self.start, 0)

    def subset(self, indices: Sequence[int]) -> "PreparedData":
        """The same data restricted to experiments ``indices`` (in that order)."""
        idx = [int(i) for i in indices]
        if not idx:
            raise InvalidInputError("subset needs at least one experiment index")
        for i in idx:
            if not 0 <= i < self.n_experiments:
                raise InvalidInputError(f"experiment index {i} out of range 0..{self.n_experiments - 1}")
        lengths = self.lengths[idx]
        nmax = int(lengths.max())
        return PreparedData(
            tuple(self.experiments[i] for i in idx), tuple(self.names[i] for i in idx),
            np.ascontiguousarray(self.U[idx, :nmax]), np.ascontiguousarray(lengths),
            np.ascontiguousarray(self.Yth[idx, :nmax]), np.ascontiguousarray(self.Ybe[idx, :nmax]),
            np.ascontiguousarray(self.X0[idx]), np.ascontiguousarray(self.start[idx]),
            self.ts, self.memory, self.w_theta, self.w_beta, self.transient)

    def truncate(self, n: int) -> "PreparedData":
        """The first ``n`` samples of every experiment (at least one counted sample each is kept)."""
        if int(n) != n or n < 2:
            raise InvalidInputError(f"truncate needs n >= 2 samples, got {n!r}")
        lengths = np.minimum(self.lengths, np.maximum(int(n), self.start + 1))
        nmax = int(lengths.max())
        exps = tuple(e if e.n <= L else Experiment(
            e.name, e.ts, e.u[:L], e.theta[:L], e.beta[:L], None if e.omega is None else e.omega[:L],
            None if e.beta_dot is None else e.beta_dot[:L], e.x0, e.source,
            {k: np.asarray(v)[:L] for k, v in e.extras.items()}) for e, L in zip(self.experiments, lengths))
        return PreparedData(exps, self.names, np.ascontiguousarray(self.U[:, :nmax]), lengths.astype(np.int64),
                            np.ascontiguousarray(self.Yth[:, :nmax]), np.ascontiguousarray(self.Ybe[:, :nmax]),
                            self.X0, self.start, self.ts, self.memory, self.w_theta, self.w_beta, self.transient)

    def with_memory(self, memory: int | None) -> "PreparedData":
        """The same data evaluated with another GL memory length."""
        memory = None if memory is None else _check_memory(memory)
        return PreparedData(self.experiments, self.names, self.U, self.lengths, self.Yth, self.Ybe,
                            self.X0, self.start, self.ts, memory, self.w_theta, self.w_beta, self.transient)

    def x0_batch(self, n: int, x0: ArrayLike | None = None) -> NDArray[np.float64]:
        """Initial states as a C-contiguous ``(n, E, 4)`` array (``x0=None``: the data's own)."""
        E = self.n_experiments
        X = self.X0 if x0 is None else np.asarray(x0, dtype=np.float64)
        if X.shape == (E, 4):
            X = np.broadcast_to(X[None], (n, E, 4))
        elif X.shape == (4,):
            X = np.broadcast_to(X, (n, E, 4))
        elif X.shape != (n, E, 4):
            raise InvalidInputError(f"x0 must have shape ({n}, {E}, 4), ({E}, 4) or (4,), got {X.shape}")
        return np.ascontiguousarray(X, dtype=np.float64)


@runtime_checkable
class ModelStructure(Protocol):
    """What identification needs from a model.

    Attributes
    ----------
    name : str
        Short label, recorded in results (e.g. ``"paper"``).
    param_names : tuple of str
        Names of the ``d`` entries of a parameter vector; the first six of structures that extend the
        paper's model should be :data:`~furuta_model.params.PARAM_NAMES`.
    bounds : ndarray, shape (d, 2)
        Search bounds (lower, upper) per parameter.
    """

    name: str
    param_names: tuple[str, ...]
    bounds: NDArray[np.float64]

    def cost(self, X: NDArray[np.float64], data: PreparedData,
             x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Eq. 13 per (parameter set, experiment): ``X`` (n, d) -> (n, E); ``inf`` when invalid/diverged.

        ``x0`` is ``(n, E, 4)`` (per set and experiment initial states) or None for ``data.X0``.
        The cost counts samples ``k >= data.start[e]`` with weights ``data.w_theta``, ``data.w_beta``
        and uses ``data.memory``.
        """
        ...

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = DEFAULT_MEMORY) -> Trajectory:
        """Prediction of one experiment (free run, or the structure's protocol) with parameters ``x``.

        Must agree with :meth:`cost`: the cost of ``exp`` is Eq. 13 on this prediction.
        """
        ...

    def to_dict(self, x: NDArray[np.float64]) -> dict[str, float]:
        """Named parameter values ``{param_names[i]: x[i]}`` (plain floats)."""
        ...

    def base_params(self, x: NDArray[np.float64]) -> FurutaParams:
        """The paper's six parameters contained in ``x`` (for the nodes and the report)."""
        ...


@runtime_checkable
class SupportsTrajectories(Protocol):
    """Optional fast path: batched predicted outputs, as :meth:`ModelStructure.predict` computes them.

    Structures without it still work everywhere; the pipeline then loops :meth:`ModelStructure.predict`
    (slower polish and drift estimation).
    """

    def trajectories(self, X: NDArray[np.float64], data: PreparedData,
                     x0: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predicted ``(theta, beta)``, each ``(n, E, Nmax)``; NaN past each length and where diverged."""
        ...


def batch_outputs(structure: ModelStructure, X: ArrayLike, data: PreparedData,
                  x0: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Predicted theta and beta ``(n, E, Nmax)`` for any structure (fast path when it has one).

    Invalid parameter sets (the structure's ``predict`` raises) give NaN rows.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if isinstance(structure, SupportsTrajectories):
        return structure.trajectories(X, data, None if x0 is None else data.x0_batch(X.shape[0], x0))
    n, E, nmax = X.shape[0], data.n_experiments, int(data.lengths.max())
    X0 = data.x0_batch(n, x0)
    th = np.full((n, E, nmax), np.nan)
    be = np.full((n, E, nmax), np.nan)
    for p in range(n):
        for e, exp in enumerate(data.experiments):
            try:
                tr = structure.predict(X[p], exp, X0[p, e], memory=data.memory)
            except InvalidInputError:
                continue
            if not tr.diverged:
                th[p, e, : exp.n] = tr.theta
                be[p, e, : exp.n] = tr.beta
    return th, be


#: rad: the residual of a sample where a prediction diverged or its parameters are invalid
BAD_RESIDUAL: float = 10.0


def output_residuals(structure: ModelStructure, x: ArrayLike, data: PreparedData) -> NDArray[np.float64]:
    """The weighted residual vector of Eq. 13 for one parameter vector, any structure or protocol.

    ``sqrt(w_theta) (theta_hat - theta)`` over every experiment's counted samples (``k >=
    data.start[e]``), then ``sqrt(w_beta) (beta_hat - beta)`` likewise; a sample whose prediction is
    not finite counts :data:`BAD_RESIDUAL`. Its sum of squares is the structure's cost summed over the
    experiments. For least squares (:func:`furuta_model.protocols.fit`).
    """
    th, be = batch_outputs(structure, np.asarray(x, dtype=np.float64).ravel()[None, :], data)
    rt, rb = [], []
    for e in range(data.n_experiments):
        k, n = int(data.start[e]), int(data.lengths[e])
        rt.append(th[0, e, k:n] - data.Yth[e, k:n])
        rb.append(be[0, e, k:n] - data.Ybe[e, k:n])
    r = np.concatenate([math.sqrt(data.w_theta) * np.concatenate(rt), math.sqrt(data.w_beta) * np.concatenate(rb)])
    r[~np.isfinite(r)] = BAD_RESIDUAL
    return r


class PaperStructure(EffectStructure):
    """The paper's six-parameter hybrid model ``[alpha, a, b, gl, d, k]`` (Eq. 5, 9, 12): the member of
    the effect family :class:`~furuta_model.effects.EffectStructure` with every effect neutral
    (``EffectStructure([])``), plus the paper's own multiple shooting.

    Free run: the family's costs and trajectories, from the paper's kernels (``_kernels.batch_cost``,
    ``batch_simulate``, :func:`~furuta_model.simulate`). With a horizon: the paper's multiple shooting
    (the same compiled step, the pendulum re-set from the measurement).

    Parameters
    ----------
    bounds : mapping name -> (lo, hi), or array (6, 2), optional
        Overrides of :data:`~furuta_model.params.BOUNDS`.
    horizon : int, optional
        None (default): free-run output error, the paper's protocol. An integer H >= 2: multiple
        shooting, the pendulum state (beta, beta_dot) re-initialised from the measurement every H
        samples (rates from the velocity field or a smoothed derivative, :func:`measured_rates`); the
        servo and theta run free, since in this model they do not depend on the pendulum.

    Examples
    --------
    >>> s = PaperStructure()
    >>> s.param_names
    ('alpha', 'a', 'b', 'gl', 'd', 'k')
    >>> s.bounds.shape
    (6, 2)
    >>> s.is_paper, s.effects
    (True, ())
    """

    param_names: tuple[str, ...] = PARAM_NAMES

    def __init__(self, bounds: Mapping[str, tuple[float, float]] | ArrayLike | None = None, *,
                 horizon: int | None = None) -> None:
        super().__init__(())
        if bounds is None or isinstance(bounds, Mapping):
            self.bounds = bounds_array(bounds)  # type: ignore[arg-type]
        else:
            b = np.array(bounds, dtype=np.float64)
            if b.shape != (6, 2) or not np.all(np.isfinite(b)) or np.any(b[:, 0] >= b[:, 1]):
                raise InvalidInputError(f"bounds must be a (6, 2) array of finite (lo < hi) pairs, got {b!r}")
            self.bounds = b
        if horizon is not None and (isinstance(horizon, bool) or int(horizon) != horizon or horizon < 2):
            raise InvalidInputError(f"horizon must be None (free run) or an integer >= 2 samples, got {horizon!r}")
        self.horizon = None if horizon is None else int(horizon)
        if self.horizon is None:
            self.name = "paper"
            self.protocol = "free-run"
        else:
            self.name = f"paper+multiple-shooting(H={self.horizon})"
            self.protocol = f"multiple-shooting (pendulum re-initialised from the measurement every {self.horizon} samples)"

    def __repr__(self) -> str:
        return f"PaperStructure(bounds={self.bounds.tolist()}, horizon={self.horizon})"

    def with_horizon(self, horizon: int | None) -> "PaperStructure":
        """The same structure under multiple shooting with horizon H (None: free run)."""
        return PaperStructure(self.bounds, horizon=horizon)

    def _check_X(self, X: ArrayLike) -> NDArray[np.float64]:
        X = np.ascontiguousarray(np.atleast_2d(np.asarray(X, dtype=np.float64)))
        if X.ndim != 2 or X.shape[1] != 6:
            raise InvalidInputError(f"X must have shape (n, 6) in order {PARAM_NAMES}, got {X.shape}")
        return X

    def cost(self, X: NDArray[np.float64], data: PreparedData,  # type: ignore[override]
             x0: NDArray[np.float64] | None = None, *, above: float = np.inf) -> NDArray[np.float64]:
        """Eq. 13 per (set, experiment), fused with the simulation (see :meth:`ModelStructure.cost`;
        ``above``: the free run's early abandon, :meth:`EffectStructure.cost`)."""
        X = self._check_X(X)
        if self.horizon is None:
            return super().cost(X, data, x0, above=above)
        out = np.empty((X.shape[0], data.n_experiments))
        X0 = pre_sample_states(X, data.x0_batch(X.shape[0], x0), data.U[:, 0], data.ts)
        _, BD = data.rates
        _ms_cost(X, data.U, data.lengths, X0, data.Yth, data.Ybe, data.Ybe, BD, data.start, self.horizon,
                 data.ts, _memory_int(data.memory), data.w_theta, data.w_beta, out)
        return out

    def trajectories(self, X: NDArray[np.float64], data: PreparedData,  # type: ignore[override]
                     x0: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predicted theta and beta ``(n, E, Nmax)``, NaN-padded; NaN rows for unphysical sets."""
        X = self._check_X(X)
        if self.horizon is None:
            return super().trajectories(X, data, x0)
        X0 = pre_sample_states(X, data.x0_batch(X.shape[0], x0), data.U[:, 0], data.ts)
        m, H = _memory_int(data.memory), self.horizon

        def run(Xo: NDArray[np.float64], X0o: NDArray[np.float64], *out: NDArray[np.float64]) -> None:
            _ms_simulate(Xo, data.U, data.lengths, X0o, data.Ybe, data.rates[1], H, data.ts, m, *out)

        return paper_outputs(X, X0, (X.shape[0], data.n_experiments, data.U.shape[1]), run)

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = DEFAULT_MEMORY) -> Trajectory:
        """Simulation of ``exp.u`` from ``x0`` (default ``exp.x0``), free run or multiple shooting.

        ``x0`` is a measured first sample, as every initial state over recorded data is
        (:mod:`furuta_model.initial_state`).
        """
        p = self.base_params(x)
        x0t = exp.x0 if x0 is None else tuple(np.asarray(x0, dtype=float).ravel())
        if self.horizon is None:
            return super().predict(p.to_array(), exp, x0t, memory=memory)
        x0t = pre_sample_state(p.alpha, p.a, p.b, x0t, float(exp.u[0]) if exp.n else 0.0, exp.ts)
        check_physical(p.to_array())
        n = exp.n
        th, om, be, bd = (np.empty(n) for _ in range(4))
        ok = _simulate_ms_into(p.alpha, p.a, p.b, p.gl, p.d, p.k, exp.u, n, float(exp.ts), _memory_int(memory),
                               np.asarray(x0t, dtype=np.float64), exp.beta, measured_rates(exp)[1],
                               self.horizon, th, om, be, bd)
        return Trajectory(exp.t, exp.u.copy(), th, om, be, bd, float(exp.ts), memory, not ok)

    def to_dict(self, x: NDArray[np.float64]) -> dict[str, float]:  # type: ignore[override]
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.size != 6:
            raise InvalidInputError(f"x must have 6 entries {PARAM_NAMES}, got {x.size}")
        return {n: float(v) for n, v in zip(PARAM_NAMES, x)}

    def base_params(self, x: NDArray[np.float64]) -> FurutaParams:  # type: ignore[override]
        return FurutaParams.from_array(np.asarray(x, dtype=np.float64).ravel()[:6])


def multiple_shooting(structure: ModelStructure, horizon: int, skip: int = 0) -> ModelStructure:
    """``structure`` under multiple shooting with horizon H: its own form if it has ``with_horizon``,
    else the generic :class:`MultipleShooting` wrapper (which restarts every state from measurement)."""
    if hasattr(structure, "with_horizon"):
        return structure.with_horizon(horizon)  # type: ignore[no-any-return]
    return MultipleShooting(structure, horizon, skip)


@nb.njit(cache=True, fastmath=_kernels._FM)
def _simulate_ms_into(alpha, a, b, gl, d, kc, u, n, ts, memory, x0, bref, bdref, horizon,
                      theta, omega, beta, betad):
    """The free run's compiled step (``_kernels._step``, set up, re-synchronised and checked as
    ``_kernels.simulate_into`` does), with (beta, beta_dot) re-set to ``bref, bdref`` at k = H, 2H, ...

    The servo and theta run free (they do not depend on the pendulum in the paper's model), so only
    the pendulum is re-initialised. horizon <= 0: plain free run (``simulate_into`` bit for bit).
    Returns False if the run diverged (NaN from there on).
    """
    m = _kernels._memory_len(memory, n)
    # the taps and gains of _kernels._lane_setup (the callers have checked the parameters)
    g = _kernels.gl_weights_nb(alpha, m)
    h = ts ** (-alpha)
    den = 1.0 / (h - a)
    q = np.zeros(m)
    for j in range(1, m):
        q[j - 1] = h * g[j] * den
    cu = b * den
    w0 = x0[1]
    c0 = a * w0 * den
    th, bt, bd = x0[0], x0[2], x0[3]
    z, nz, c_d, c_g, c_k, dl, sb, cb = _kernels._chain_start(m, ts, gl, d, kc, bt, bd)
    inv_ts = 1.0 / ts
    for k in range(n):
        if k > 0 and horizon > 0 and k % horizon == 0:
            bt = bref[k]
            bd_k = bdref[k]
            dl = ts * bd_k
            sb = math.sin(bt)
            cb = math.cos(bt)
        else:
            bd_k = dl * inv_ts if k > 0 else bd
        th, w, bk, bt, dl, sb, cb = _kernels._step(k, u[k], z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl,
                                                   sb, cb)
        theta[k] = th
        omega[k] = w
        beta[k] = bk
        betad[k] = bd_k
        if (k & (_kernels._RESYNC - 1)) == _kernels._RESYNC - 1 or not abs(dl) < _kernels._SMALL:
            if not (abs(dl) < 1e4 and abs(th) < 1e12 and abs(w) < 1e12):
                for j in range(k + 1, n):
                    theta[j] = np.nan
                    omega[j] = np.nan
                    beta[j] = np.nan
                    betad[j] = np.nan
                return False
            sb = math.sin(bt)
            cb = math.cos(bt)
    return abs(dl) < 1e4 and abs(th) < 1e12


@nb.njit(cache=True, parallel=True)
def _ms_cost(P, U, lengths, X0, Yth, Ybe, Bref, BDref, start, horizon, ts, memory, w_theta, w_beta, out):
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        n = lengths[e]
        if not (P[p, 0] > 0.0 and P[p, 0] <= 2.0 and P[p, 1] < 0.0 and P[p, 2] > 0.0 and P[p, 3] > 0.0
                and P[p, 4] >= 0.0 and math.isfinite(P[p, 5])):
            out[p, e] = np.inf
            continue
        th = np.empty(n)
        om = np.empty(n)
        be = np.empty(n)
        bd = np.empty(n)
        ok = _simulate_ms_into(P[p, 0], P[p, 1], P[p, 2], P[p, 3], P[p, 4], P[p, 5], U[e], n, ts, memory,
                               X0[p, e], Bref[e], BDref[e], horizon, th, om, be, bd)
        if not ok:
            out[p, e] = np.inf
            continue
        s_th = 0.0
        s_be = 0.0
        for k in range(start[e], n):
            r1 = Yth[e, k] - th[k]
            r2 = Ybe[e, k] - be[k]
            s_th += r1 * r1
            s_be += r2 * r2
        c = w_theta * s_th + w_beta * s_be
        out[p, e] = c if math.isfinite(c) else np.inf


@nb.njit(cache=True, parallel=True)
def _ms_simulate(P, U, lengths, X0, Bref, BDref, horizon, ts, memory, theta, omega, beta, betad):
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        _simulate_ms_into(P[p, 0], P[p, 1], P[p, 2], P[p, 3], P[p, 4], P[p, 5], U[e], lengths[e], ts, memory,
                          X0[p, e], Bref[e], BDref[e], horizon, theta[p, e], omega[p, e], beta[p, e], betad[p, e])


def measured_rates(exp: Experiment, window: int = 11) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Arm and pendulum rates (rad/s) of an experiment: its velocity fields, else a smoothed derivative.

    A plain finite difference of quantised angles is useless as an initial rate (one 2048-count step
    over 2 ms is 1.5 rad/s), so missing rates come from a Savitzky–Golay derivative (quadratic,
    ``window`` samples).
    """
    def deriv(y: NDArray[np.float64]) -> NDArray[np.float64]:
        w = min(window, y.size - (1 - y.size % 2))
        if w < 3:
            return np.gradient(y, exp.ts) if y.size > 1 else np.zeros_like(y)
        return signal.savgol_filter(y, w, 2, deriv=1, delta=exp.ts)

    om = exp.omega if exp.omega is not None else deriv(exp.theta)
    bd = exp.beta_dot if exp.beta_dot is not None else deriv(exp.beta)
    return om, bd


class MultipleShooting:
    """Multiple-shooting protocol around any structure: restart from the measured state every H samples.

    Each experiment is cut into segments of ``horizon`` samples; each segment is predicted by the
    wrapped structure from the measured state at its first sample (rates from the velocity fields or a
    smoothed derivative, see :func:`measured_rates`; the first segment starts from ``exp.x0``), so a
    small error cannot grow into a different swing over the whole record. This is what makes data near
    the unstable upright (balancing, closed loop) identifiable. The cost of an experiment is the sum of
    its segments' costs over the same counted samples as free run; ``skip`` more samples at the start
    of every later segment can be excluded (the servo's fractional memory restarts from rest there).

    Parameters
    ----------
    base : ModelStructure
        The structure to wrap (its parameters, bounds and names are used unchanged).
    horizon : int
        Segment length H in samples (>= 2).
    skip : int
        Samples excluded at the start of every segment but the first, default 0.
    """

    def __init__(self, base: ModelStructure, horizon: int, skip: int = 0) -> None:
        if int(horizon) != horizon or horizon < 2:
            raise InvalidInputError(f"horizon must be an integer >= 2 samples, got {horizon!r}")
        if int(skip) != skip or not 0 <= skip < horizon:
            raise InvalidInputError(f"skip must be an integer in [0, horizon), got {skip!r}")
        self.base = base
        self.horizon = int(horizon)
        self.skip = int(skip)
        self.name = f"{base.name}+multiple-shooting(H={self.horizon})"
        self.param_names = tuple(base.param_names)
        self.bounds = np.asarray(base.bounds, dtype=np.float64)
        self._cache: dict[int, tuple[PreparedData, PreparedData, NDArray[np.int64], NDArray[np.int64]]] = {}

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_cache"] = {}
        return d

    def _segments_of(self, exp: Experiment, k0: int) -> tuple[list[Experiment], list[int], list[int]]:
        om, bd = measured_rates(exp)
        segs, starts, offs = [], [], []
        H = self.horizon
        bounds = list(range(0, exp.n, H)) + [exp.n]
        if len(bounds) > 2 and bounds[-1] - bounds[-2] < 2:
            del bounds[-2]  # a one-sample tail joins the previous segment
        for s, e in zip(bounds[:-1], bounds[1:]):
            x0 = exp.x0 if s == 0 else (float(exp.theta[s]), float(om[s]), float(exp.beta[s]), float(bd[s]))
            extras = {k: np.asarray(v)[s:e] for k, v in exp.extras.items()}
            src = dict(exp.source)
            src["segment"] = (s, e)
            segs.append(Experiment(
                f"{exp.name}[{s}:{e}]", exp.ts, exp.u[s:e], exp.theta[s:e], exp.beta[s:e],
                None if exp.omega is None else exp.omega[s:e],
                None if exp.beta_dot is None else exp.beta_dot[s:e], x0, src, extras))
            starts.append(min(max(k0 - s, 0 if s == 0 else self.skip), e - s))
            offs.append(s)
        return segs, starts, offs

    def segmented(self, data: PreparedData) -> tuple[PreparedData, NDArray[np.int64], NDArray[np.int64]]:
        """The segments of ``data`` as one PreparedData, the owning experiment and offset of each."""
        key = id(data)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is data:
            return hit[1], hit[2], hit[3]
        segs: list[Experiment] = []
        starts: list[int] = []
        owner: list[int] = []
        offs: list[int] = []
        for i, exp in enumerate(data.experiments):
            s, st, of = self._segments_of(exp, int(data.start[i]))
            segs += s
            starts += st
            offs += of
            owner += [i] * len(s)
        seg = PreparedData.from_experiments(segs, memory=data.memory, transient=0.0,
                                            w_theta=data.w_theta, w_beta=data.w_beta)
        seg = PreparedData(seg.experiments, seg.names, seg.U, seg.lengths, seg.Yth, seg.Ybe, seg.X0,
                           np.array(starts, dtype=np.int64), seg.ts, seg.memory, seg.w_theta, seg.w_beta,
                           data.transient)
        own = np.array(owner, dtype=np.int64)
        off = np.array(offs, dtype=np.int64)
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[key] = (data, seg, own, off)
        return seg, own, off

    def _seg_x0(self, x0: ArrayLike | None, data: PreparedData, seg: PreparedData,
                own: NDArray[np.int64], off: NDArray[np.int64], n: int) -> NDArray[np.float64] | None:
        if x0 is None:
            return None
        X0 = data.x0_batch(n, x0)
        S = seg.x0_batch(n)
        first = off == 0
        S[:, first] = X0[:, own[first]]  # estimated initial states replace the first segment's
        return S

    def cost(self, X: NDArray[np.float64], data: PreparedData,
             x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        seg, own, off = self.segmented(data)
        c = self.base.cost(X, seg, self._seg_x0(x0, data, seg, own, off, X.shape[0]))
        out = np.zeros((X.shape[0], data.n_experiments))
        np.add.at(out.T, own, c.T)
        return out

    def trajectories(self, X: NDArray[np.float64], data: PreparedData,
                     x0: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        seg, own, off = self.segmented(data)
        sth, sbe = batch_outputs(self.base, X, seg, self._seg_x0(x0, data, seg, own, off, X.shape[0]))
        shape = (X.shape[0], data.n_experiments, data.U.shape[1])
        th = np.full(shape, np.nan)
        be = np.full(shape, np.nan)
        for j in range(seg.n_experiments):
            L = int(seg.lengths[j])
            th[:, own[j], off[j]: off[j] + L] = sth[:, j, :L]
            be[:, own[j], off[j]: off[j] + L] = sbe[:, j, :L]
        return th, be

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = DEFAULT_MEMORY) -> Trajectory:
        """Concatenated segment predictions (``x0`` replaces the first segment's initial state)."""
        segs, _, _ = self._segments_of(exp, 0)
        parts = [self.base.predict(x, s, (x0 if (x0 is not None and i == 0) else None), memory=memory)
                 for i, s in enumerate(segs)]
        cat = lambda f: np.concatenate([getattr(p, f) for p in parts])  # noqa: E731
        n = sum(len(p) for p in parts)
        return Trajectory(np.arange(n) * exp.ts, exp.u[:n].copy(), cat("theta"), cat("omega"), cat("beta"),
                          cat("beta_dot"), exp.ts, memory, any(p.diverged for p in parts))

    def to_dict(self, x: NDArray[np.float64]) -> dict[str, float]:
        return self.base.to_dict(x)

    def base_params(self, x: NDArray[np.float64]) -> FurutaParams:
        return self.base.base_params(x)

    @property
    def protocol(self) -> str:
        """The protocol label recorded in results."""
        return f"multiple-shooting (H={self.horizon} samples)"

    @property
    def structure(self) -> Any:
        """The family member the wrapped protocol works on (:func:`furuta_model.family.structure_of`)."""
        from .family import structure_of

        return structure_of(self.base)

    def x_init(self, values: Mapping[str, float] | None = None) -> NDArray[np.float64]:
        """The wrapped structure's start vector (its ``x_init``), within these bounds."""
        return np.clip(self.base.x_init(values), self.bounds[:, 0], self.bounds[:, 1])  # type: ignore[attr-defined]

    def describe(self) -> dict[str, Any]:
        """What a result records about the protocol and the structure it wraps."""
        inner = self.base.describe() if hasattr(self.base, "describe") else {"name": self.base.name}
        return {"name": self.name, "protocol": self.protocol, "horizon": self.horizon, "skip": self.skip,
                "base": inner}

    def residuals(self, x: ArrayLike, data: PreparedData) -> NDArray[np.float64]:
        """Weighted prediction errors over the counted samples (:func:`output_residuals`)."""
        if not isinstance(data, PreparedData):
            data = self.base.prepared(data) if hasattr(self.base, "prepared") else PreparedData.from_experiments(data)
        return output_residuals(self, x, data)
