"""GWO and FOGWO as ask/tell state machines, the result type and :func:`minimize`.

See the package docstring (:mod:`furuta_model.optimize`) for the definitions and the measurements.
"""
from __future__ import annotations

import math
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidInputError
from ..fractional import gl_weights

REPAIRS: tuple[str, ...] = ("clip", "reflect", "random")
VARIANTS: tuple[str, ...] = ("default", "literal")
METHODS: tuple[str, ...] = ("fogwo", "fogwo-literal", "gwo")
LEADER_RULES: tuple[str, ...] = ("archive", "reference-code")

RngLike = Union[None, int, np.integer, np.random.Generator, np.random.SeedSequence]


# --------------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------------
def iterations_to_converge(
    history: ArrayLike, rtol: float = 0.01, atol: float = 0.0
) -> int:
    """First iteration whose best cost is within ``rtol`` of the final best: *the* definition.

    With ``f`` the best-so-far cost per iteration (index 0 is the initial population) and
    ``f* = f[-1]``, this is the smallest ``i`` with ``f[i] - f* <= max(rtol * |f*|, atol)``.
    Using ``|f*|`` keeps the definition meaningful for negative costs (a cost of -10 is "within 1 %"
    from -10.1 down), and for ``f* = 0`` the tolerance is ``atol`` (default 0: the first iteration
    that reached the final value exactly). Non-finite entries (NaN, inf) never count as converged;
    if the final best itself is not finite (nothing finite was ever found) the answer is
    ``len(history) - 1``, i.e. "not before the end".

    Parameters
    ----------
    history : array_like, shape (n_iter + 1,)
        Best-so-far cost per iteration, e.g. :attr:`OptimizeResult.history_fun`.
    rtol : float
        Relative tolerance, default 0.01 (1 %).
    atol : float
        Absolute tolerance floor, default 0.

    Returns
    -------
    int
        An iteration index in ``0 .. len(history) - 1``.

    Examples
    --------
    >>> iterations_to_converge([10.0, 5.0, 1.005, 1.001, 1.0])
    2
    >>> iterations_to_converge([3.0, 0.0, 0.0])
    1
    """
    h = np.asarray(history, dtype=np.float64).ravel()
    if h.size == 0:
        raise InvalidInputError("history must hold at least one cost")
    if not (math.isfinite(rtol) and rtol >= 0 and math.isfinite(atol) and atol >= 0):
        raise InvalidInputError(f"rtol and atol must be finite and >= 0, got rtol={rtol}, atol={atol}")
    final = h[-1]
    if not np.isfinite(final):
        return int(h.size - 1)
    tol = max(rtol * abs(final), atol)
    ok = np.isfinite(h) & (h - final <= tol)
    return int(np.argmax(ok))


@dataclass(frozen=True, eq=False)
class OptimizeResult:
    """Outcome of a GWO/FOGWO run, with :class:`scipy.optimize.OptimizeResult`'s field names.

    Attributes
    ----------
    x : ndarray, shape (d,)
        Best position found (the alpha wolf), in the caller's coordinates and units.
    fun : float
        Its cost (``inf`` if no finite cost was ever seen).
    nit : int
        Completed iterations (position updates after the initial population).
    nfev : int
        Number of points evaluated (rows passed to ``fun``), the initial population included.
    success : bool
        True when the run used its whole budget and found a finite cost.
    message : str
        Why the run stopped.
    history_fun : ndarray, shape (nit + 1,)
        Best-so-far cost after the initial evaluation (index 0) and after each iteration.
    history_x : ndarray, shape (nit + 1, d)
        Best-so-far position at the same instants.
    history_mean : ndarray, shape (nit + 1,)
        Mean finite cost of the population evaluated at that instant (NaN if none was finite). With
        ``fun`` taking ``above`` (the early abandon of :func:`minimize`) a wolf that cannot become a
        leader counts with the lower bound ``fun`` returned for it (``>=`` the third leader's cost), so
        the mean is then a lower bound of the population's.
    iterations_to_converge : int
        :func:`iterations_to_converge` of ``history_fun`` (rtol 1 %).
    method : str
        ``"gwo"``, ``"fogwo"`` or ``"fogwo-literal"``.
    seed : int or None
        The integer seed that reproduces the run (drawn from OS entropy when ``rng=None``);
        None when a ``Generator`` was passed.
    options : dict
        The full configuration (population, iterations, repair, method-specific options).
    """

    x: NDArray[np.float64]
    fun: float
    nit: int
    nfev: int
    success: bool
    message: str
    history_fun: NDArray[np.float64]
    history_x: NDArray[np.float64]
    history_mean: NDArray[np.float64]
    iterations_to_converge: int
    method: str
    seed: Optional[int]
    options: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain-Python (JSON-ready) dictionary of every field."""
        return {
            "x": self.x.tolist(), "fun": float(self.fun), "nit": self.nit, "nfev": self.nfev,
            "success": self.success, "message": self.message,
            "history_fun": self.history_fun.tolist(), "history_x": self.history_x.tolist(),
            "history_mean": self.history_mean.tolist(),
            "iterations_to_converge": self.iterations_to_converge, "method": self.method,
            "seed": self.seed, "options": dict(self.options),
        }


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------------------------------
# Argument checking
# --------------------------------------------------------------------------------------------------
def as_bounds(bounds: ArrayLike) -> NDArray[np.float64]:
    """Validate bounds given as ``[(lo, hi), ...]`` (or a ``(d, 2)`` array); return ``(d, 2)``."""
    try:
        b = np.asarray(bounds, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"bounds must be a sequence of (lower, upper) pairs: {exc}") from None
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise InvalidInputError(f"bounds must have shape (d, 2) with d >= 1, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise InvalidInputError("bounds must be finite")
    bad = np.flatnonzero(~(b[:, 0] < b[:, 1]))
    if bad.size:
        i = int(bad[0])
        raise InvalidInputError(
            f"bounds[{i}] = ({b[i, 0]}, {b[i, 1]}): the lower bound must be below the upper bound"
        )
    return b


def _positive_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _make_rng(rng: RngLike) -> tuple[np.random.Generator, Optional[int]]:
    if rng is None:
        seed = int(np.random.SeedSequence().entropy)  # type: ignore[arg-type]
        return np.random.default_rng(seed), seed
    if isinstance(rng, (bool, np.bool_)):
        raise InvalidInputError(f"rng must be None, an int seed or a numpy Generator, got {rng!r}")
    if isinstance(rng, (int, np.integer)):
        if rng < 0:
            raise InvalidInputError(f"rng seed must be non-negative, got {rng}")
        return np.random.default_rng(int(rng)), int(rng)
    if isinstance(rng, (np.random.Generator, np.random.SeedSequence)):
        return np.random.default_rng(rng), None
    raise InvalidInputError(f"rng must be None, an int seed or a numpy Generator, got {type(rng).__name__}")


def _clean_costs(costs: ArrayLike, n: int, where: str) -> NDArray[np.float64]:
    try:
        f = np.asarray(costs, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{where} must be {n} real costs: {exc}") from None
    if f.size != n or (f.ndim > 1 and max(f.shape) != f.size):
        raise InvalidInputError(f"{where} must hold one cost per wolf, shape ({n},); got shape {f.shape}")
    f = f.reshape(n).copy()
    f[~np.isfinite(f)] = np.inf  # NaN, -inf (a broken cost) and inf all mean "reject"
    return f


# --------------------------------------------------------------------------------------------------
# GWO
# --------------------------------------------------------------------------------------------------
class GWO:
    """Classical Grey Wolf Optimizer (Mirjalili et al. 2014) as an ask/tell state machine.

    The leaders alpha, beta, delta are the three best *distinct* points evaluated so far (an
    archive across iterations, not the current population's best); ``a`` falls linearly from 2 to 0
    (``a_t = 2 (1 - t/T)`` at update ``t = 0 .. T-1``, as in the reference code); A and C are drawn
    fresh per leader, per wolf and per dimension; every wolf moves to the mean of its three
    leader-guided proposals (paper Eq. 14, 17), which is then repaired into the bounds. There is no
    greedy per-wolf acceptance.

    Parameters
    ----------
    bounds : array_like, shape (d, 2)
        Lower and upper bound of every coordinate.
    population : int
        Number of wolves ``n >= 3``. Default 25 (paper Table I).
    iterations : int
        Number of position updates ``T >= 1`` after the initial population (so ``(T + 1) n``
        evaluations). Default 60 (paper Table I).
    rng : None, int, numpy.random.Generator
        Random source, through :func:`numpy.random.default_rng`; same seed, same run.
    repair : {"clip", "reflect", "random"}
        Bound repair: clip onto the violated bound, reflect back into the box, or redraw the
        violating coordinates uniformly inside their bounds.
    x0 : array_like, shape (d,) or (m, d), optional
        Initial guesses that replace the first ``m <= n`` random wolves (must lie in the bounds).
    normalize : bool
        Run the update in ``[0, 1]^d`` coordinates (``z = (x - lo)/(hi - lo)``). Classical GWO works
        in the original coordinates (False, the default); the ``C * X_p`` term is not
        translation-invariant, so the choice matters when the box is far from the origin.
    leader_rule : {"archive", "reference-code"}
        ``"archive"`` (default, the definition): alpha, beta, delta are the three best distinct
        points seen so far. ``"reference-code"`` reproduces the leader update of Mirjalili's
        published MATLAB code, only to reproduce Table 4: wolves are scanned in order and a wolf
        better than alpha replaces alpha *without demoting the old alpha to beta* (likewise for
        beta), and beta/delta start at the origin with infinite cost. Its beta and delta are
        therefore often worse than the true second and third best, which slows convergence: on F1
        it gives the published ~1e-27, the definition ~4e-31 (see the package docstring).

    Examples
    --------
    >>> from furuta_model.optimize.benchmarks import sphere
    >>> opt = GWO([(-5, 5)] * 3, population=10, iterations=20, rng=1)
    >>> while not opt.done:
    ...     X = opt.ask()
    ...     opt.tell(sphere(X))
    >>> opt.result().fun < 1e-3
    True
    """

    method = "gwo"

    def __init__(
        self,
        bounds: ArrayLike,
        population: int = 25,
        iterations: int = 60,
        *,
        rng: RngLike = None,
        repair: str = "clip",
        x0: Optional[ArrayLike] = None,
        normalize: bool = False,
        leader_rule: str = "archive",
    ) -> None:
        if leader_rule not in LEADER_RULES:
            raise InvalidInputError(f"leader_rule must be one of {LEADER_RULES}, got {leader_rule!r}")
        self.leader_rule = leader_rule
        self._bounds = as_bounds(bounds)
        self.n = _positive_int("population", population, 3)
        self.iterations = _positive_int("iterations", iterations, 1)
        if repair not in REPAIRS:
            raise InvalidInputError(f"repair must be one of {REPAIRS}, got {repair!r}")
        self.repair = repair
        self.normalize = bool(normalize)
        self._rng, self.seed = _make_rng(rng)
        self.d = self._bounds.shape[0]
        lo, hi = self._bounds[:, 0], self._bounds[:, 1]
        self._lo, self._width = lo.copy(), hi - lo
        if self.normalize:
            self._zlo, self._zhi = np.zeros(self.d), np.ones(self.d)
        else:
            self._zlo, self._zhi = lo.copy(), hi.copy()
        self._x0 = self._check_x0(x0)

        self.nit = 0  # completed position updates
        self.nfev = 0
        self._pending: Optional[NDArray[np.float64]] = None  # internal coords, awaiting tell
        self._X: Optional[NDArray[np.float64]] = None  # last evaluated population (internal)
        self._f: Optional[NDArray[np.float64]] = None
        self._leader_z = np.empty((0, self.d))
        self._leader_f = np.empty(0)
        self._n_distinct = 0
        #: set by :func:`minimize` when it passes :attr:`cost_bound` to ``fun`` (history_mean: lower bounds)
        self.early_abandon = False
        self._hist_f: list[float] = []
        self._hist_x: list[NDArray[np.float64]] = []  # caller's coordinates
        self._hist_mean: list[float] = []

    # --- coordinates -----------------------------------------------------------------------------
    def _to_x(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self.normalize:
            return z.copy()
        # Clip so that rounding never puts a proposal outside the caller's box.
        return np.clip(self._lo + z * self._width, self._bounds[:, 0], self._bounds[:, 1])

    def _to_z(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return (x - self._lo) / self._width if self.normalize else x.copy()

    def _check_x0(self, x0: Optional[ArrayLike]) -> Optional[NDArray[np.float64]]:
        if x0 is None:
            return None
        x = np.atleast_2d(np.asarray(x0, dtype=np.float64))
        if x.ndim != 2 or x.shape[1] != self.d or x.shape[0] > self.n:
            raise InvalidInputError(
                f"x0 must have shape ({self.d},) or (m, {self.d}) with m <= population={self.n}, "
                f"got shape {np.shape(x0)}"
            )
        out = ~np.all((x >= self._bounds[:, 0]) & (x <= self._bounds[:, 1]) & np.isfinite(x), axis=1)
        if out.any():
            raise InvalidInputError(f"x0 row {int(np.flatnonzero(out)[0])} lies outside the bounds")
        return x

    # --- public state ----------------------------------------------------------------------------
    @property
    def bounds(self) -> NDArray[np.float64]:
        """The ``(d, 2)`` bounds (a copy)."""
        return self._bounds.copy()

    @property
    def started(self) -> bool:
        """Whether the initial population has been evaluated."""
        return self._X is not None

    @property
    def done(self) -> bool:
        """True once the initial population and all ``iterations`` updates are evaluated."""
        return self._pending is None and self.started and self.nit >= self.iterations

    def a_at(self, t: int) -> float:
        """``a`` used for update ``t`` (0-based): ``2 (1 - t / T)``, from 2 down to ``2 / T``."""
        return 2.0 * (1.0 - t / self.iterations)

    @property
    def a(self) -> float:
        """``a`` of the next position update."""
        return self.a_at(self.nit)

    @property
    def leaders(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(positions (3, d), costs (3,))`` of alpha, beta, delta: best-so-far, distinct."""
        return np.array([self._to_x(z) for z in self._leader_z]), self._leader_f.copy()

    @property
    def best_x(self) -> NDArray[np.float64]:
        """Best position so far (caller's coordinates)."""
        self._require_started()
        return self._to_x(self._leader_z[0])

    @property
    def best_fun(self) -> float:
        """Best cost so far."""
        self._require_started()
        return float(self._leader_f[0])

    @property
    def cost_bound(self) -> float:
        """A cost at or above which a new point cannot become a leader: the largest leader cost once three
        distinct leaders exist (``inf`` before). Costs reported at or above it, exact or not, leave the
        leaders, the best-so-far history and the run unchanged (only :attr:`OptimizeResult.history_mean`
        sees them), which is what :func:`minimize`'s early abandon uses."""
        f = self._leader_f
        if f.shape[0] < 3 or (self.leader_rule != "reference-code" and self._n_distinct < 3):
            return math.inf
        return float(np.max(f))

    def _require_started(self) -> None:
        if not self.started:
            raise InvalidInputError("no population evaluated yet: call ask() then tell(costs) first")

    # --- ask / tell ------------------------------------------------------------------------------
    def ask(self) -> NDArray[np.float64]:
        """Positions to evaluate next, shape ``(population, d)``, inside the bounds.

        The first call returns the initial population; asking again before :meth:`tell` returns the
        same positions.
        """
        if self._pending is None:
            if self.done:
                raise InvalidInputError(
                    f"the run is finished ({self.nit} iterations): read result() instead of ask()"
                )
            self._pending = self._initial() if not self.started else self._propose()
        return self._to_x(self._pending)

    def tell(self, costs: ArrayLike) -> None:
        """Report the costs of the positions from the last :meth:`ask` (non-finite means +inf)."""
        if self._pending is None:
            raise InvalidInputError("tell() without a pending ask(): call ask() first")
        f = _clean_costs(costs, self.n, "costs")
        Z = self._pending
        if self.started:
            self.nit += 1
        self._pending = None
        self._X, self._f = Z, f
        self.nfev += self.n
        self._update_leaders(Z, f)
        self._after_tell(Z)
        fin = f[np.isfinite(f)]
        self._hist_f.append(float(self._leader_f[0]))
        self._hist_x.append(self._to_x(self._leader_z[0]))
        self._hist_mean.append(float(fin.mean()) if fin.size else math.nan)

    def result(self, *, message: Optional[str] = None, success: Optional[bool] = None) -> OptimizeResult:
        """The result so far (usable mid-run for progress reports)."""
        self._require_started()
        hist_f = np.asarray(self._hist_f)
        if message is None:
            message = (
                "Maximum number of iterations reached." if self.nit >= self.iterations
                else f"Running: {self.nit} of {self.iterations} iterations done."
            )
        if success is None:
            success = self.nit >= self.iterations and math.isfinite(self._hist_f[-1])
        hx = np.array(self._hist_x)
        return OptimizeResult(
            x=_readonly(self._to_x(self._leader_z[0])), fun=float(self._leader_f[0]),
            nit=self.nit, nfev=self.nfev, success=bool(success), message=message,
            history_fun=_readonly(hist_f), history_x=_readonly(hx),
            history_mean=_readonly(np.asarray(self._hist_mean)),
            iterations_to_converge=iterations_to_converge(hist_f), method=self.method,
            seed=self.seed, options=self.options(),
        )

    def options(self) -> dict[str, Any]:
        """The configuration, JSON-ready."""
        return {
            "population": self.n, "iterations": self.iterations, "repair": self.repair,
            "normalize": self.normalize, "leader_rule": self.leader_rule,
            "bounds": self._bounds.tolist(), "early_abandon": self.early_abandon,
        }

    # --- internals -------------------------------------------------------------------------------
    def _initial(self) -> NDArray[np.float64]:
        Z = self._zlo + self._rng.random((self.n, self.d)) * (self._zhi - self._zlo)
        if self._x0 is not None:
            Z[: self._x0.shape[0]] = self._to_z(self._x0)
        return np.clip(Z, self._zlo, self._zhi)

    def _update_leaders(self, Z: NDArray[np.float64], f: NDArray[np.float64]) -> None:
        if self.leader_rule == "reference-code":
            self._update_leaders_reference(Z, f)
            return
        # Archive first and a stable sort, so that on equal cost the older point keeps its rank.
        # Walk the sorted candidates and keep the first three distinct points (a wolf re-evaluated
        # at a leader's position, or several wolves clipped onto the same corner, count once).
        cz = np.concatenate([self._leader_z, Z])
        cf = np.concatenate([self._leader_f, f])
        order = np.argsort(cf, kind="stable")
        chosen: list[int] = []
        rows: list[list[float]] = []  # the chosen points as Python floats: == is IEEE equality, as in
        for i in order:               # np.array_equal (NaN never equal, -0.0 == 0.0), without its cost
            zi = cz[i].tolist()
            if zi not in rows:
                chosen.append(int(i))
                rows.append(zi)
                if len(chosen) == 3:
                    break
        self._n_distinct = len(chosen)
        while len(chosen) < 3:  # fewer than three distinct points seen: repeat the best
            chosen.append(chosen[0])
        self._leader_z, self._leader_f = cz[chosen].copy(), cf[chosen].copy()

    def _update_leaders_reference(self, Z: NDArray[np.float64], f: NDArray[np.float64]) -> None:
        # Transcription of GWO.m (Mirjalili 2014): strict comparisons, no demotion.
        if not self._leader_z.shape[0]:
            self._leader_z, self._leader_f = np.zeros((3, self.d)), np.full(3, np.inf)
        lz, lf = self._leader_z, self._leader_f
        for z, fi in zip(Z, f):
            if fi < lf[0]:
                lf[0], lz[0] = fi, z
            if lf[0] < fi < lf[1]:
                lf[1], lz[1] = fi, z
            if fi > lf[0] and fi > lf[1] and fi < lf[2]:
                lf[2], lz[2] = fi, z

    def _after_tell(self, Z: NDArray[np.float64]) -> None:
        """Hook for subclasses (FOGWO's memory)."""

    def _gwo_step(self) -> NDArray[np.float64]:
        """Eq. 17: mean of the three leader-guided moves, before bound repair."""
        assert self._X is not None
        a = self.a
        r = self._rng.random((3, 2, self.n, self.d))
        A = 2.0 * a * r[:, 0] - a
        C = 2.0 * r[:, 1]
        L = self._leader_z[:, None, :]
        D = np.abs(C * L - self._X[None])
        M = L - A * D
        return (M[0] + M[1] + M[2]) / 3.0  # np.mean(M, axis=0): the same sum in the same order, same division

    def _propose(self) -> NDArray[np.float64]:
        return self._repair(self._gwo_step())

    def _repair(self, Z: NDArray[np.float64]) -> NDArray[np.float64]:
        lo, hi = self._zlo, self._zhi
        if self.repair == "clip":
            return np.clip(Z, lo, hi)
        if self.repair == "reflect":
            w = hi - lo
            y = np.mod(Z - lo, 2.0 * w)
            y = np.where(y > w, 2.0 * w - y, y)
            return np.clip(lo + y, lo, hi)
        # "random": redraw only the violating coordinates (draw a full matrix so that the random
        # stream does not depend on how many coordinates violated).
        U = lo + self._rng.random(Z.shape) * (hi - lo)
        bad = (Z < lo) | (Z > hi) | ~np.isfinite(Z)
        return np.clip(np.where(bad, U, Z), lo, hi)


# --------------------------------------------------------------------------------------------------
# FOGWO
# --------------------------------------------------------------------------------------------------
class FOGWO(GWO):
    """Fractional-Order Grey Wolf Optimizer (paper Eq. 15-22), ask/tell.

    Each wolf keeps its last ``memory`` = L positions ``X(t), X(t-1), ...``. Weights
    ``w1 = (2 - a_m)/3``, ``w2 = w3 = (1 + a_m)/6`` with ``a_m = (alpha_p + alpha_v)/2`` (Eq. 21-22;
    0.4, 0.3, 0.3 at the default orders: constants, despite the paper's "adaptive").

    ``variant="default"`` (translation-invariant, in ``[0, 1]^d`` coordinates)::

        c_k    = |g_{k+1}(alpha)|                     (alpha, alpha (1 - alpha)/2, ...: all > 0)
        X_frac = sum_{k<L} c_k X(t-k) / sum_k c_k     (a convex fractional moving average)
        V_frac = sum_{k<L-1} c_k (X(t-k) - X(t-k-1))  (fractional momentum)
        X(t+1) = (w1 X_GWO + w2 X_frac) / (w1 + w2) + w3 V_frac

    ``variant="literal"`` (Eq. 18-20 and 15 as printed, original coordinates)::

        X_frac = sum_{k<=min(t, L-1)} g_k(alpha_p) X(t-k)      (g = 1, -alpha, ...: sums to ~0)
        V_frac = sum_{k<=min(t-1, L-2)} g_k(alpha_v) (X(t-k) - X(t-k-1))
        X(t+1) = w1 X_GWO + w2 X_frac + w3 V_frac

    The literal form contracts every wolf toward the coordinate origin (see the package docstring
    for the measurement); it is kept to show that. Sums over the history use what exists so far
    (fewer than L positions in the first iterations), normalised by the weights actually used.

    Parameters
    ----------
    bounds, population, iterations, rng, repair, x0
        As :class:`GWO`.
    alpha_p, alpha_v : float
        Fractional orders of the position and velocity memory, in (0, 1]; default 0.8.
    memory : int
        Memory length L >= 1; default 6 (the paper gives none).
    variant : {"default", "literal"}
        See above.

    References
    ----------
    Paper Eq. 15-22; fractional-order PSO: Pires et al. 2010, Couceiro et al. 2012.
    """

    def __init__(
        self,
        bounds: ArrayLike,
        population: int = 25,
        iterations: int = 60,
        *,
        rng: RngLike = None,
        repair: str = "clip",
        x0: Optional[ArrayLike] = None,
        alpha_p: float = 0.8,
        alpha_v: float = 0.8,
        memory: int = 6,
        variant: str = "default",
    ) -> None:
        if variant not in VARIANTS:
            raise InvalidInputError(f"variant must be one of {VARIANTS}, got {variant!r}")
        for name, v in (("alpha_p", alpha_p), ("alpha_v", alpha_v)):
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and 0.0 < v <= 1.0):
                raise InvalidInputError(f"{name} must be a fractional order in (0, 1], got {v!r}")
        self.memory = _positive_int("memory", memory, 1)
        self.variant = variant
        self.alpha_p, self.alpha_v = float(alpha_p), float(alpha_v)
        super().__init__(
            bounds, population, iterations, rng=rng, repair=repair, x0=x0,
            normalize=(variant == "default"),
        )
        self.method = "fogwo" if variant == "default" else "fogwo-literal"
        am = 0.5 * (self.alpha_p + self.alpha_v)
        self.w = ((2.0 - am) / 3.0, (1.0 + am) / 6.0, (1.0 + am) / 6.0)
        L = self.memory
        if variant == "default":
            self._cp = np.abs(gl_weights(self.alpha_p, L + 1)[1:])
            self._cv = np.abs(gl_weights(self.alpha_v, L + 1)[1:])
        else:
            self._cp = gl_weights(self.alpha_p, L)
            self._cv = gl_weights(self.alpha_v, L)
        self._mem = np.zeros((L, self.n, self.d))  # newest first
        self._n_mem = 0

    def options(self) -> dict[str, Any]:
        o = super().options()
        o.update(
            alpha_p=self.alpha_p, alpha_v=self.alpha_v, memory=self.memory, variant=self.variant,
            weights=list(self.w),
        )
        return o

    def _after_tell(self, Z: NDArray[np.float64]) -> None:
        self._mem[1:] = self._mem[:-1].copy()  # shift the history one place (np.roll's result, in place)
        self._mem[0] = Z
        self._n_mem = min(self._n_mem + 1, self.memory)

    def fractional_terms(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(X_frac, V_frac)`` of the current memory, internal coordinates, shape (n, d) each."""
        k = self._n_mem
        H = self._mem[:k]
        cp = self._cp[:k]
        # np.tensordot(c, H, axes=1) is this one BLAS product of the (1, k) row and the (k, n d) history
        # (its own reshapes, without its Python overhead): the same call, so the same numbers
        shape = (self.n, self.d)
        xf = np.dot(cp.reshape(1, k), H.reshape(k, -1)).reshape(shape)
        if self.variant == "default":
            xf = xf / cp.sum()
        kv = max(k - 1, 0)
        if kv:
            vf = np.dot(self._cv[:kv].reshape(1, kv), (H[:kv] - H[1 : kv + 1]).reshape(kv, -1)).reshape(shape)
        else:
            vf = np.zeros((self.n, self.d))
        return xf, vf

    def _propose(self) -> NDArray[np.float64]:
        xg = self._gwo_step()
        xf, vf = self.fractional_terms()
        w1, w2, w3 = self.w
        if self.variant == "default":
            Z = (w1 * xg + w2 * xf) / (w1 + w2) + w3 * vf
        else:
            Z = w1 * xg + w2 * xf + w3 * vf
        return self._repair(Z)


# --------------------------------------------------------------------------------------------------
# minimize
# --------------------------------------------------------------------------------------------------
class _Evaluator:
    """Evaluates a population in-process, in a process pool, or through any ``map`` executor."""

    def __init__(self, fun: Callable[[NDArray[np.float64]], ArrayLike], workers: Any) -> None:
        if not callable(fun):
            raise InvalidInputError(f"fun must be callable, got {type(fun).__name__}")
        self.fun = fun
        self._own: Optional[ProcessPoolExecutor] = None
        self._map: Optional[Callable[..., Any]] = None
        self.n_chunks = 1
        if workers is None or (isinstance(workers, (int, np.integer)) and not isinstance(workers, bool)
                               and workers == 1):
            pass
        elif isinstance(workers, (int, np.integer)) and not isinstance(workers, bool):
            if workers < 1:
                raise InvalidInputError(f"workers must be >= 1 or an executor, got {workers}")
            try:
                pickle.dumps(fun)
            except Exception as exc:  # noqa: BLE001 - any pickling failure means the same thing
                raise InvalidInputError(
                    f"workers={workers} evaluates fun in other processes, so fun must be picklable "
                    f"(a top-level function or an instance of a top-level class): {exc}"
                ) from None
            self._own = ProcessPoolExecutor(max_workers=int(workers))
            self._map, self.n_chunks = self._own.map, int(workers)
        elif callable(getattr(workers, "get_executor", None)):  # a dask.distributed Client
            ex = workers.get_executor()
            self._map = ex.map
            info = workers.scheduler_info() if callable(getattr(workers, "scheduler_info", None)) else {}
            n_threads = sum(int(w.get("nthreads", 1)) for w in dict(info.get("workers", {})).values())
            self.n_chunks = max(1, n_threads or os.cpu_count() or 1)
        elif callable(getattr(workers, "map", None)):
            self._map = workers.map
            self.n_chunks = int(getattr(workers, "_max_workers", None) or os.cpu_count() or 1)
        else:
            raise InvalidInputError(
                "workers must be 1, an int > 1 (process pool) or an object with a map(fn, iterable) "
                f"method (concurrent.futures Executor, dask Client.get_executor()); got {workers!r}"
            )

    def __call__(self, X: NDArray[np.float64], above: float = math.inf) -> NDArray[np.float64]:
        n = X.shape[0]
        if self._map is None and above < math.inf and getattr(self.fun, "accepts_above", False):
            out = self.fun(X, above=above)
        elif self._map is None:
            out = self.fun(X)
        else:
            chunks = [c for c in np.array_split(X, min(self.n_chunks, n)) if c.shape[0]]
            parts = list(self._map(self.fun, chunks))
            out = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts])
        return _clean_costs(out, n, "fun(X)")

    def close(self) -> None:
        if self._own is not None:
            self._own.shutdown(wait=True)
            self._own = None


def make_optimizer(
    bounds: ArrayLike,
    *,
    method: str = "fogwo",
    population: int = 25,
    iterations: int = 60,
    rng: RngLike = None,
    repair: str = "clip",
    x0: Optional[ArrayLike] = None,
    **options: Any,
) -> GWO:
    """Build the ask/tell optimizer that :func:`minimize` would run (for nodes and custom loops).

    ``method`` is ``"fogwo"`` (:class:`FOGWO`, default variant), ``"fogwo-literal"`` or ``"gwo"``;
    ``options`` go to the class (``alpha_p``, ``alpha_v``, ``memory`` for FOGWO; ``normalize``,
    ``leader_rule`` for GWO). Unknown options raise :class:`~furuta_model.errors.InvalidInputError`.
    """
    if method not in METHODS:
        raise InvalidInputError(f"method must be one of {METHODS}, got {method!r}")
    allowed = {"gwo": {"normalize", "leader_rule"}, "fogwo": {"alpha_p", "alpha_v", "memory"},
               "fogwo-literal": {"alpha_p", "alpha_v", "memory"}}[method]
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise InvalidInputError(
            f"unknown option(s) {unknown} for method {method!r}; allowed: {sorted(allowed)}"
        )
    common = dict(rng=rng, repair=repair, x0=x0)
    if method == "gwo":
        return GWO(bounds, population, iterations, **common, **options)
    variant = "default" if method == "fogwo" else "literal"
    return FOGWO(bounds, population, iterations, **common, variant=variant, **options)


def minimize(
    fun: Callable[[NDArray[np.float64]], ArrayLike],
    bounds: ArrayLike,
    *,
    method: str = "fogwo",
    population: int = 25,
    iterations: int = 60,
    rng: RngLike = None,
    workers: Any = 1,
    callback: Optional[Callable[[OptimizeResult], Optional[bool]]] = None,
    repair: str = "clip",
    x0: Optional[ArrayLike] = None,
    early_abandon: bool = True,
    **options: Any,
) -> OptimizeResult:
    """Minimise a batched cost over a box with GWO or FOGWO.

    Parameters
    ----------
    fun : callable
        ``fun(X) -> costs``: ``X`` is a whole population, shape ``(m, d)``, and the result has shape
        ``(m,)``. Non-finite costs are treated as +inf. With ``workers != 1`` it must be picklable
        (a top-level function or an instance of a top-level class) and it sees chunks of the
        population (``m <= population``).
    bounds : array_like, shape (d, 2)
        ``[(lo, hi), ...]`` per coordinate.
    method : {"fogwo", "fogwo-literal", "gwo"}
        FOGWO in the translation-invariant reading (default), FOGWO as printed, or classical GWO.
    population, iterations : int
        Wolves and position updates; ``(iterations + 1) * population`` evaluations in all.
    rng : None, int or numpy.random.Generator
        Random source; the same seed gives the same result with one worker or many (for a
        deterministic ``fun``). With None a seed is drawn and recorded in ``result.seed``.
    workers : int or executor
        1 evaluates in-process; an int > 1 starts a :class:`~concurrent.futures.ProcessPoolExecutor`
        with that many processes for the run and splits each population into that many chunks; any
        object with ``map(fn, iterable)`` (a ``concurrent.futures`` executor, or
        ``dask.distributed.Client.get_executor()``) is used as is, with one chunk per worker
        (``_max_workers`` if it has one, else the CPU count); a ``dask.distributed.Client`` itself
        is used through its executor, one chunk per worker thread of the cluster.
    callback : callable, optional
        ``callback(intermediate: OptimizeResult) -> bool`` after the initial evaluation and after
        every iteration; returning True (or raising StopIteration) stops the run, and ``message``
        says so (``success`` is then False, as in scipy).
    repair : {"clip", "reflect", "random"}
        Bound repair rule (see :class:`GWO`).
    x0 : array_like, optional
        Initial guesses (shape (d,) or (m, d)) placed in the initial population.
    early_abandon : bool
        If ``fun`` has a true ``accepts_above`` attribute (e.g. the identification's ``Objective`` on the
        paper's structure) and runs in-process, call ``fun(X, above=b)`` with ``b`` the optimizer's
        :attr:`GWO.cost_bound` (the largest leader cost): ``fun`` may then stop a point whose cost is
        ``>= b`` early and return any value ``>= b`` for it. Such a point cannot become a leader, so the
        leaders, ``x``, ``fun``, ``history_fun``/``history_x``, ``nfev`` and the run are those of
        ``early_abandon=False`` to the bit; ``history_mean`` counts the returned lower bounds.
    **options
        Method options: ``alpha_p``, ``alpha_v``, ``memory`` (FOGWO); ``normalize``,
        ``leader_rule`` (GWO; see :class:`GWO`).

    Returns
    -------
    OptimizeResult

    References
    ----------
    Paper Eq. 14-22, Algorithms 1-2; Mirjalili et al. 2014.

    Examples
    --------
    >>> from furuta_model.optimize.benchmarks import sphere
    >>> res = minimize(sphere, [(-5, 5)] * 4, method="gwo", population=20, iterations=50, rng=0)
    >>> bool(res.fun < 1e-6), res.nfev
    (True, 1020)
    """
    opt = make_optimizer(
        bounds, method=method, population=population, iterations=iterations, rng=rng,
        repair=repair, x0=x0, **options,
    )
    if callback is not None and not callable(callback):
        raise InvalidInputError(f"callback must be callable or None, got {type(callback).__name__}")
    evaluate = _Evaluator(fun, workers)
    early_abandon = bool(early_abandon and evaluate._map is None and getattr(fun, "accepts_above", False))
    opt.early_abandon = early_abandon
    try:
        while not opt.done:
            X = opt.ask()
            opt.tell(evaluate(X, opt.cost_bound if early_abandon else math.inf))
            if callback is not None:
                try:
                    stop = bool(callback(opt.result()))
                except StopIteration:
                    stop = True
                if stop:
                    return opt.result(
                        message=f"Stopped by the callback after iteration {opt.nit}.", success=False
                    )
    finally:
        evaluate.close()
    if not math.isfinite(opt.best_fun):
        return opt.result(message="No finite cost found: every evaluated point was rejected.",
                          success=False)
    return opt.result()
