"""Identification pipeline: global search (FOGWO, GWO, DE), least-squares polish, metrics.

``identify(train, test, config)`` fits a model structure (default: the paper's six parameters,
:class:`~furuta_model.structure.PaperStructure`) to training experiments by minimising Eq. 13, then
scores the fit on every experiment. It only talks to the model through the
:class:`~furuta_model.structure.ModelStructure` protocol, so structures with extra effects or other
prediction protocols plug in unchanged.

The default pipeline is FOGWO (25 wolves x 60 iterations, the paper's budget) followed by a
least-squares polish from the best wolf (``scipy.optimize.least_squares`` on the weighted residual
vector of Eq. 13, bounds respected). At the paper's budget neither GWO nor FOGWO converges on this
problem (the servo parameters lie on a ridge, corr(a, b) ~ -0.9997) while the problem is locally very
well posed, so the polish reaches the truth where the swarm alone does not. ``polish=False`` is the
paper's protocol; every result carries both figures ("without polish" is the swarm's best).

Options beyond the paper, for data the paper's protocol cannot fit:

* ``protocol="multiple-shooting"``: the pendulum re-initialised from the measurement every ``horizon``
  samples (data near the unstable upright; closed loop).
* ``estimate_x0``: each experiment's initial state (default beta0 and beta_dot0) as nuisance
  parameters within a small box around the measured one (a sub-count beta0 error near the top raises
  the cost 20-fold).
* ``curriculum``: fit the gentlest experiments (smallest max |beta|) first, then all from there.
* ``drift_order`` 0 or 1: a per-experiment polynomial drift on the measured beta, estimated with the
  parameters by variable projection (eliminated in closed form at every evaluation), instead of only
  correcting after the fact (0.02 rad of drift biases alpha by about -0.007).

Costs are raw Eq. 13 sums (rad^2) and also per counted sample.
"""
from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from . import bias as _bias
from .errors import ConfigError, InvalidInputError
from .experiment import Experiment
from .hybrid import Trajectory
from . import uncertainty as _unc
from .identifiability import check_excitation
from .initial_state import REST_SAMPLES, needs_estimate, rest_anchored
from .uncertainty import Uncertainty
from .metrics import Scores, scores
from .optimize import OptimizeResult, iterations_to_converge
from .optimize import minimize as _gwo_minimize
from .params import DEFAULT_MEMORY, FurutaParams, parse_memory
from .structure import ModelStructure, PaperStructure, PreparedData, batch_outputs, multiple_shooting

__all__ = [
    "IdentificationConfig", "IdentificationResult", "ExperimentMetrics", "PolishResult", "Objective",
    "identify", "load_config", "OPTIMIZERS", "PROTOCOLS", "STATE_NAMES",
]

OPTIMIZERS: tuple[str, ...] = ("fogwo", "fogwo-literal", "gwo", "de")
PROTOCOLS: tuple[str, ...] = ("free-run", "multiple-shooting")
STATE_NAMES: tuple[str, ...] = ("theta", "omega", "beta", "beta_dot")
BIAS_MODES: tuple[str, ...] = ("zero-phase", "causal")
UNCERTAINTY_METHODS: tuple[str, ...] = ("jacobian", "bootstrap", "none")
_DEFAULT_X0_SPAN = {"theta": 0.005, "omega": 0.5, "beta": 0.005, "beta_dot": 0.5}
#: Boxes of the automatic first-sample estimate: wide enough for a record that starts mid-motion,
#: whose unknown servo history (the GL memory before sample 0) shifts the equivalent first sample by
#: up to 0.5 rad and 10 rad/s (measured on energy-pumping records cut 0.7-2 s after their start, with a
#: slow servo); the boxes only bound the estimate, which starts at the measured first sample.
_AUTO_X0_SPAN = {"theta": 3.0, "omega": 40.0, "beta": 1.0, "beta_dot": 20.0}
_NAN_PENALTY = 10.0  # rad: residual that replaces a diverged/invalid prediction sample in the polish

ProgressFn = Callable[[str, int, int, float], None]


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------

def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


@dataclass(frozen=True)
class IdentificationConfig:
    """Everything that determines an identification run; recorded in full in every result.

    Attributes
    ----------
    optimizer : {"fogwo", "fogwo-literal", "gwo", "de"}
        Global search: FOGWO (translation-invariant reading, default), FOGWO as printed, classical
        GWO, or scipy's ``differential_evolution`` (same population and iterations).
    population, iterations : int
        Swarm size and iterations (the paper: 25 x 60).
    memory : int or None
        GL memory length M in samples (default :data:`~furuta_model.params.DEFAULT_MEMORY`; None:
        full memory, also spelt ``"full"`` or 0, :func:`~furuta_model.params.parse_memory`).
        Identified a, b, alpha only mean something together with M and ts.
    seed : int or None
        Random seed; None draws one (recorded in the result).
    polish : bool
        Least-squares polish from the best wolf (default True); False is the paper's protocol.
    polish_max_nfev : int
        Budget of residual evaluations of the polish.
    w_theta, w_beta : float
        Weights of Eq. 13.
    transient : float
        Leading time excluded from costs and metrics, s.
    protocol : {"free-run", "multiple-shooting"}
        Prediction protocol; ``horizon`` is the multiple-shooting segment length in samples.
    estimate_x0 : bool or "auto"
        Estimate the first-sample states ``x0_free`` of every experiment as nuisance parameters,
        within ``x0_span`` (rad, rad/s half-widths) of the measured ones; test experiments' with the
        parameters fixed. ``True``: in the search and the polish; ``"auto"`` (default): only for
        records that do not start at rest (:func:`furuta_model.initial_state.needs_estimate`: a
        voltage at k = 0, motion, a late start), and only in the polish, so a record from rest costs
        nothing extra. ``x0_free`` defaults to beta, beta_dot with ``True`` and to all four states
        with ``"auto"``.
    checks : bool
        Refuse data that cannot determine the parameters (zero, constant or saturated input, angles
        that barely move) before the search (:func:`check_excitation`).
    uncertainty : {"jacobian", "bootstrap", "none"}
        Standard errors and correlations of the estimates: from the polish's Jacobian scaled by the
        residual variance, or from ``bootstrap_samples`` re-fits on training sets resampled by
        experiment (the Jacobian figure on top).
    curriculum : bool
        Fit the ``curriculum_gentle`` gentlest training experiments first (default: half, rounded
        up), then all of them from there.
    drift_order : int
        -1: off; 0: a constant; 1: offset + slope, per training experiment, on beta.
    bounds : mapping name -> (lo, hi)
        Overrides of the structure's bounds, by parameter name.
    workers : int
        Processes for multi-start runs (``starts > 1``); a single run uses the kernels' threads.
    starts : int
        Independent optimizer runs (seeds spawned from ``seed``); the best polished one is kept.
    restarts, restart_below_fit : int, float
        Safety net: while the best weighted training fit ``100 (1 - sqrt(J / J_mean))`` is below
        ``restart_below_fit`` % (the swarm missed the basin), run up to ``restarts`` fresh starts.
    scheduler : str or None
        Address of a dask.distributed scheduler to run the starts on instead of local processes.
    bias_mode : {"zero-phase", "causal"}
        Offline form of the bias correction (Eq. 24-25) for the corrected beta figures.
    bias_cutoff : float
        Cut-off of the bias low-pass, Hz.
    optimizer_options : mapping
        Passed to the optimizer (e.g. ``memory`` L of FOGWO, ``repair``).
    """

    optimizer: str = "fogwo"
    population: int = 25
    iterations: int = 60
    memory: Optional[int] = DEFAULT_MEMORY
    seed: Optional[int] = None
    polish: bool = True
    polish_max_nfev: int = 100
    w_theta: float = 1.0
    w_beta: float = 3.0
    transient: float = 0.5
    protocol: str = "free-run"
    horizon: int = 500
    estimate_x0: Any = "auto"
    x0_free: Optional[tuple[str, ...]] = None
    x0_span: Optional[Mapping[str, float]] = None
    curriculum: bool = False
    curriculum_gentle: Optional[int] = None
    drift_order: int = -1
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    workers: int = 1
    starts: int = 1
    restarts: int = 2
    restart_below_fit: float = 90.0
    scheduler: Optional[str] = None
    bias_mode: str = "zero-phase"
    bias_cutoff: float = 0.1
    optimizer_options: Mapping[str, Any] = field(default_factory=dict)
    checks: bool = True
    uncertainty: str = "jacobian"
    bootstrap_samples: int = 20

    @property
    def free_states(self) -> tuple[str, ...]:
        """The state names estimated when estimation is on (``x0_free`` or its mode's default)."""
        if self.x0_free is not None:
            return tuple(self.x0_free)
        return ("beta", "beta_dot") if self.estimate_x0 is True else STATE_NAMES

    @property
    def state_spans(self) -> dict[str, float]:
        """Half-widths of the first-sample boxes: ``x0_span`` over its mode's defaults."""
        base = _DEFAULT_X0_SPAN if self.estimate_x0 is True else _AUTO_X0_SPAN
        return {**base, **(self.x0_span or {})}

    def __post_init__(self) -> None:
        def bad(key: str, want: str) -> ConfigError:
            return ConfigError(f"config key {key!r} must be {want}, got {getattr(self, key)!r}")

        if self.optimizer not in OPTIMIZERS:
            raise bad("optimizer", f"one of {list(OPTIMIZERS)}")
        for key, lo in (("population", 5), ("iterations", 0), ("polish_max_nfev", 1), ("horizon", 2),
                        ("workers", 1), ("starts", 1), ("restarts", 0)):
            v = getattr(self, key)
            if not _is_int(v) or v < lo:
                raise bad(key, f"an integer >= {lo}")
            object.__setattr__(self, key, int(v))
        try:  # one canonical full memory (None), whichever spelling the file or caller used
            object.__setattr__(self, "memory", parse_memory(self.memory))
        except InvalidInputError:
            raise bad("memory", "an integer >= 1, or full memory: 'full', 0 or null") from None
        if self.seed is not None:
            if not _is_int(self.seed) or self.seed < 0:
                raise bad("seed", "a non-negative integer or null")
            object.__setattr__(self, "seed", int(self.seed))
        for key in ("polish", "curriculum", "checks"):
            if not isinstance(getattr(self, key), bool):
                raise bad(key, "true or false")
        if not (isinstance(self.estimate_x0, bool) or self.estimate_x0 == "auto"):
            raise bad("estimate_x0", "true, false or \"auto\"")
        if self.uncertainty not in UNCERTAINTY_METHODS:
            raise bad("uncertainty", f"one of {list(UNCERTAINTY_METHODS)}")
        if not _is_int(self.bootstrap_samples) or self.bootstrap_samples < 2:
            raise bad("bootstrap_samples", "an integer >= 2")
        if isinstance(self.restart_below_fit, bool) or not isinstance(self.restart_below_fit, (int, float)) \
                or not self.restart_below_fit <= 100:
            raise bad("restart_below_fit", "a fit in % (<= 100)")
        object.__setattr__(self, "restart_below_fit", float(self.restart_below_fit))
        for key in ("w_theta", "w_beta", "transient", "bias_cutoff"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise bad(key, "a finite number >= 0")
            object.__setattr__(self, key, float(v))
        if self.w_theta + self.w_beta <= 0:
            raise ConfigError("config keys 'w_theta' and 'w_beta' must not both be 0")
        if self.bias_cutoff <= 0:
            raise bad("bias_cutoff", "a cut-off frequency > 0 Hz")
        if self.protocol not in PROTOCOLS:
            raise bad("protocol", f"one of {list(PROTOCOLS)}")
        if self.x0_free is not None:
            xf = tuple(self.x0_free) if not isinstance(self.x0_free, str) else (self.x0_free,)
            if not xf or any(s not in STATE_NAMES for s in xf) or len(set(xf)) != len(xf):
                raise bad("x0_free", f"a non-empty list of distinct names from {list(STATE_NAMES)}")
            object.__setattr__(self, "x0_free", tuple(s for s in STATE_NAMES if s in xf))
        if self.x0_span is not None and not isinstance(self.x0_span, Mapping):
            raise bad("x0_span", f"a mapping from {list(STATE_NAMES)} to half-widths")
        span: dict[str, float] = {}
        for k, v in (self.x0_span or {}).items():
            if k not in STATE_NAMES:
                raise ConfigError(f"config key 'x0_span.{k}' is unknown; state names are {list(STATE_NAMES)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"config key 'x0_span.{k}' must be a positive number, got {v!r}")
            span[k] = float(v)
        object.__setattr__(self, "x0_span", span if self.x0_span is not None else None)
        if self.curriculum_gentle is not None and (not _is_int(self.curriculum_gentle) or self.curriculum_gentle < 1):
            raise bad("curriculum_gentle", "a positive integer or null")
        if not _is_int(self.drift_order) or not -1 <= self.drift_order <= 3:
            raise bad("drift_order", "-1 (off), 0 (offset), 1 (offset + slope), up to 3")
        if not isinstance(self.bounds, Mapping):
            raise bad("bounds", "a mapping name -> [lo, hi]")
        bd: dict[str, tuple[float, float]] = {}
        for k, v in self.bounds.items():
            try:
                lo, hi = (float(t) for t in v)
            except (TypeError, ValueError):
                raise ConfigError(f"config key 'bounds.{k}' must be a pair [lo, hi], got {v!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"config key 'bounds.{k}' must have finite lo < hi, got {v!r}")
            bd[str(k)] = (lo, hi)
        object.__setattr__(self, "bounds", bd)
        if self.scheduler is not None and not isinstance(self.scheduler, str):
            raise bad("scheduler", "a scheduler address string or null")
        if self.bias_mode not in BIAS_MODES:
            raise bad("bias_mode", f"one of {list(BIAS_MODES)}")
        if not isinstance(self.optimizer_options, Mapping):
            raise bad("optimizer_options", "a mapping")
        object.__setattr__(self, "optimizer_options", dict(self.optimizer_options))

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]) -> "IdentificationConfig":
        """Build from a plain mapping; an unknown key raises :class:`ConfigError` naming it.

        A ROS-style file (``/**: ros__parameters: {...}`` or ``node: ros__parameters: {...}``) is
        unwrapped, and its dotted keys (``bounds.gl: [5, 150]``) are nested.
        """
        if not isinstance(m, Mapping):
            raise ConfigError(f"configuration must be a mapping of keys, got {type(m).__name__}")
        m = dict(m)
        if len(m) == 1:
            (only,) = m.values()
            if isinstance(only, Mapping) and "ros__parameters" in only:
                m = dict(only["ros__parameters"] or {})
        if "identification" in m and isinstance(m["identification"], Mapping) and len(m) == 1:
            m = dict(m["identification"])
        nested: dict[str, Any] = {}
        for k, v in m.items():
            k = str(k)
            if "." in k:
                head, tail = k.split(".", 1)
                nested.setdefault(head, {})
                if not isinstance(nested[head], dict):
                    raise ConfigError(f"config key {head!r} given both as a value and as {k!r}")
                nested[head][tail] = v
            else:
                if k in nested and isinstance(nested[k], dict) and isinstance(v, Mapping):
                    nested[k].update(v)
                else:
                    nested[k] = v
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(nested) - names)
        if unknown:
            raise ConfigError(f"unknown config key {unknown[0]!r} (known keys: {sorted(names)})")
        if "x0_free" in nested and isinstance(nested["x0_free"], (list, tuple)):
            nested["x0_free"] = tuple(nested["x0_free"])
        try:
            return cls(**nested)
        except TypeError as exc:  # pragma: no cover - dataclass arity errors
            raise ConfigError(str(exc)) from None

    def replace(self, **changes: Any) -> "IdentificationConfig":
        """A copy with some fields changed (validated again); None values are ignored."""
        ch = {k: v for k, v in changes.items() if v is not None}
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(ch) - names)
        if unknown:
            raise ConfigError(f"unknown config key {unknown[0]!r}")
        return dataclasses.replace(self, **ch)

    def as_dict(self) -> dict[str, Any]:
        """Plain (JSON/YAML-ready) dict of every field."""
        d: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, Mapping):
                v = {k: (list(t) if isinstance(t, tuple) else t) for k, t in v.items()}
            d[f.name] = v
        return d


def load_config(path: str | os.PathLike[str] | None = None, **overrides: Any) -> IdentificationConfig:
    """Read a YAML configuration file (flat or ROS ``ros__parameters`` form) and apply overrides.

    Raises
    ------
    ConfigError
        Unreadable or malformed file (named), unknown or invalid keys.
    """
    base: dict[str, Any] = {}
    if path is not None:
        import yaml

        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {str(p)!r}: {exc.strerror or exc}") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {str(p)!r} is not valid YAML: {exc}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, Mapping):
            raise ConfigError(f"config file {str(p)!r} must hold a mapping of keys, got {type(loaded).__name__}")
        try:
            cfg = IdentificationConfig.from_mapping(loaded)
        except ConfigError as exc:
            raise ConfigError(f"config file {str(p)!r}: {exc}") from None
        base = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    base.update({k: v for k, v in overrides.items() if v is not None})
    return IdentificationConfig.from_mapping(base)


# --------------------------------------------------------------------------------------------------
# The objective: structure parameters + nuisance initial states, drift by variable projection
# --------------------------------------------------------------------------------------------------

class Objective:
    """Eq. 13 over prepared data as a function of one vector ``v = [p | x0 nuisances]``.

    Picklable (a top-level class), so process pools and dask can evaluate it. ``v`` holds the
    structure's ``d`` parameters (unless ``p_fixed`` is given) followed by, if ``x0_free`` is
    non-empty, ``len(x0_free)`` initial-state entries per experiment (experiment-major). With
    ``drift_order >= 0`` a polynomial of that order in t is removed from every experiment's beta
    residual by least squares (variable projection), so the drift costs no search dimensions.

    Parameters
    ----------
    structure : ModelStructure
    data : PreparedData
    x0_free : sequence of state names
        Initial-state entries estimated per experiment ("theta", "omega", "beta", "beta_dot").
    x0_span : mapping name -> half-width
        Box around the measured initial state (rad, rad/s).
    drift_order : int
        -1 off; else the polynomial order of the beta drift.
    p_fixed : array, optional
        Structure parameters held fixed (then ``v`` is only the nuisances).
    bounds : array (d, 2), optional
        Structure parameter bounds (default ``structure.bounds``).
    """

    def __init__(self, structure: ModelStructure, data: PreparedData, *, x0_free: Sequence[str] = (),
                 x0_span: Mapping[str, float] | None = None, drift_order: int = -1,
                 p_fixed: ArrayLike | None = None, bounds: ArrayLike | None = None) -> None:
        self.structure = structure
        self.data = data
        self.x0_idx = np.array([STATE_NAMES.index(s) for s in x0_free], dtype=np.int64)
        span = dict(_DEFAULT_X0_SPAN)
        span.update(x0_span or {})
        self.x0_span = np.array([span[STATE_NAMES[i]] for i in self.x0_idx])
        self.drift_order = int(drift_order)
        self.p_fixed = None if p_fixed is None else np.asarray(p_fixed, dtype=np.float64).ravel()
        pb = np.asarray(structure.bounds if bounds is None else bounds, dtype=np.float64)
        self.d = len(structure.param_names)
        E = data.n_experiments
        nb = [] if self.p_fixed is not None else [pb]
        if self.x0_idx.size:
            centre = data.X0[:, self.x0_idx]  # (E, q)
            lo = centre - self.x0_span
            hi = centre + self.x0_span
            nb.append(np.stack([lo.ravel(), hi.ravel()], axis=1))
        self.bounds = np.concatenate(nb, axis=0) if nb else np.zeros((0, 2))
        self.nsets = 0  # parameter sets simulated (every experiment of one set counts once)
        self._Q: list[NDArray[np.float64]] | None = None
        self._mask_cache: NDArray[np.bool_] | None = None
        self._m = int(data.n_counted.sum())
        self.names = (() if self.p_fixed is not None else tuple(structure.param_names)) + tuple(
            f"{STATE_NAMES[i]}0[{data.names[e]}]" for e in range(E) for i in self.x0_idx)
        _ = E

    def __getstate__(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def on(self, data: PreparedData) -> "Objective":
        """The same objective (structure, nuisances, drift, bounds) on other data of the same experiments."""
        o = Objective.__new__(Objective)
        o.__dict__.update(self.__dict__)
        o.data = data
        o.nsets = 0
        o._Q = None
        o._mask_cache = None
        o._m = int(data.n_counted.sum())
        return o

    @property
    def dim(self) -> int:
        """Length of ``v``."""
        return int(self.bounds.shape[0])

    @property
    def n_residuals(self) -> int:
        """Length of the weighted residual vector (2 per counted sample)."""
        return 2 * self._m

    def split(self, V: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Structure parameters ``(n, d)`` and initial states ``(n, E, 4)`` (None: the measured)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        n = V.shape[0]
        if self.p_fixed is not None:
            P = np.broadcast_to(self.p_fixed, (n, self.p_fixed.size)).copy()
            rest = V
        else:
            P = np.ascontiguousarray(V[:, : self.d])
            rest = V[:, self.d:]
        if not self.x0_idx.size:
            return P, None
        X0 = self.data.x0_batch(n).copy()
        X0[:, :, self.x0_idx] = rest.reshape(n, self.data.n_experiments, self.x0_idx.size)
        return P, X0

    def join(self, p: ArrayLike | None, x0: ArrayLike | None = None) -> NDArray[np.float64]:
        """Inverse of :meth:`split` for one vector (x0 None: the measured states)."""
        parts = [] if self.p_fixed is not None else [np.asarray(p, dtype=np.float64).ravel()]
        if self.x0_idx.size:
            X0 = self.data.X0 if x0 is None else np.asarray(x0, dtype=np.float64).reshape(self.data.n_experiments, 4)
            parts.append(X0[:, self.x0_idx].ravel())
        return np.concatenate(parts) if parts else np.zeros(0)

    # -- drift ---------------------------------------------------------------------------------
    def _basis(self) -> list[NDArray[np.float64]]:
        if self._Q is None:
            Q = []
            for e in range(self.data.n_experiments):
                k0, n = int(self.data.start[e]), int(self.data.lengths[e])
                t = np.arange(k0, n) * self.data.ts
                tn = 2.0 * (t - t[0]) / max(t[-1] - t[0], 1e-12) - 1.0
                Q.append(np.linalg.qr(np.polynomial.legendre.legvander(tn, self.drift_order))[0])
            self._Q = Q
        return self._Q

    def drift(self, v: ArrayLike) -> NDArray[np.float64]:
        """Drift coefficients per experiment ``(E, order + 1)``: beta_meas - beta_hat ~ sum c_j t^j.

        ``c_0`` in rad, ``c_1`` in rad/s, ... (t from the experiment's first sample, in s).
        """
        if self.drift_order < 0:
            return np.zeros((self.data.n_experiments, 0))
        P, X0 = self.split(v)
        _, be = batch_outputs(self.structure, P, self.data, X0)
        self.nsets += 1
        out = np.zeros((self.data.n_experiments, self.drift_order + 1))
        for e in range(self.data.n_experiments):
            k0, n = int(self.data.start[e]), int(self.data.lengths[e])
            r = self.data.Ybe[e, k0:n] - be[0, e, k0:n]
            t = np.arange(k0, n) * self.data.ts
            A = np.vander(t, self.drift_order + 1, increasing=True)
            if np.all(np.isfinite(r)):
                out[e] = np.linalg.lstsq(A, r, rcond=None)[0]
            else:
                out[e] = np.nan
        return out

    # -- evaluation ----------------------------------------------------------------------------
    def per_experiment(self, V: ArrayLike) -> NDArray[np.float64]:
        """Cost ``(n, E)`` (inf for invalid or diverged)."""
        P, X0 = self.split(V)
        self.nsets += P.shape[0]
        if self.drift_order < 0:
            c = np.asarray(self.structure.cost(P, self.data, X0), dtype=np.float64)
            return np.where(np.isfinite(c), c, np.inf)
        R = self._residual_blocks(P, X0)
        out = np.empty((P.shape[0], self.data.n_experiments))
        for e, (rt, rb) in enumerate(R):
            out[:, e] = (rt ** 2).sum(axis=1) + (rb ** 2).sum(axis=1)
        return np.where(np.isfinite(out), out, np.inf)

    def __call__(self, V: ArrayLike) -> NDArray[np.float64]:
        """Total cost ``(n,)`` for a population ``V`` of shape ``(n, dim)``."""
        c = self.per_experiment(V).sum(axis=1)
        return np.where(np.isfinite(c), c, np.inf)

    def _mask(self) -> NDArray[np.bool_]:
        if self._mask_cache is None:
            k = np.arange(self.data.U.shape[1])[None, :]
            self._mask_cache = (k >= self.data.start[:, None]) & (k < self.data.lengths[:, None])
        return self._mask_cache

    def _residual_pair(self, P: NDArray[np.float64], X0: NDArray[np.float64] | None
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Weighted theta and beta residuals ``(n, m)`` over the counted samples (experiment-major)."""
        th, be = batch_outputs(self.structure, P, self.data, X0)
        d = self.data
        mask = self._mask()
        rt = math.sqrt(d.w_theta) * (d.Yth[None] - th)[:, mask]
        rb = (d.Ybe[None] - be)[:, mask]
        if self.drift_order >= 0:
            Q = self._basis()
            off = 0
            for e in range(d.n_experiments):
                q = Q[e]
                sl = slice(off, off + q.shape[0])
                off += q.shape[0]
                blk = rb[:, sl]
                good = np.all(np.isfinite(blk), axis=1)
                if good.any():
                    g = blk[good]
                    blk[good] = g - (g @ q) @ q.T
        return rt, math.sqrt(d.w_beta) * rb

    def _residual_blocks(self, P: NDArray[np.float64], X0: NDArray[np.float64] | None
                         ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        rt, rb = self._residual_pair(P, X0)
        out = []
        off = 0
        for m in self.data.n_counted:
            out.append((rt[:, off: off + m], rb[:, off: off + m]))
            off += int(m)
        return out

    def residuals(self, V: ArrayLike) -> NDArray[np.float64]:
        """Weighted residual vectors ``(n, n_residuals)``; NaN samples replaced by a large penalty."""
        P, X0 = self.split(V)
        self.nsets += P.shape[0]
        rt, rb = self._residual_pair(P, X0)
        r = np.concatenate([rt, rb], axis=1)
        r[~np.isfinite(r)] = _NAN_PENALTY
        return r


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PolishResult:
    """Outcome of the least-squares polish (``scipy.optimize.least_squares``, trf, bounds)."""

    x: NDArray[np.float64]
    fun: float
    x_start: NDArray[np.float64]
    fun_start: float
    nfev: int
    njev: int
    evaluations: int
    status: int
    message: str
    success: bool
    active_bounds: tuple[str, ...]
    #: With first-sample states estimated: the cost after polishing the parameters alone from the
    #: measured first samples (NaN otherwise). Far above ``fun``, the measured samples misled the fit.
    fun_measured_x0: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {"x": self.x.tolist(), "fun": float(self.fun), "x_start": self.x_start.tolist(),
                "fun_start": float(self.fun_start), "nfev": self.nfev, "njev": self.njev,
                "evaluations": self.evaluations, "status": self.status, "message": self.message,
                "success": self.success, "active_bounds": list(self.active_bounds),
                "fun_measured_x0": float(self.fun_measured_x0)}


@dataclass(frozen=True)
class ExperimentMetrics:
    """Scores of one experiment under one parameter set (fit %, RMSE and MAE in rad or rad/s)."""

    name: str
    bag: str
    role: str
    protocol: str
    n_samples: int
    cost: float
    theta: Scores
    omega: Optional[Scores]
    beta: Scores
    beta_corrected: Scores
    x0: tuple[float, float, float, float]
    x0_estimated: bool
    drift: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"bag": self.bag, "name": self.name, "role": self.role, "protocol": self.protocol,
                "n_samples": self.n_samples, "cost": self.cost,
                "theta": self.theta.as_dict(), "omega": None if self.omega is None else self.omega.as_dict(),
                "beta": self.beta.as_dict(), "beta_corrected": self.beta_corrected.as_dict(),
                "x0": list(self.x0), "x0_estimated": self.x0_estimated, "drift": list(self.drift)}


@dataclass(frozen=True)
class StartRecord:
    """One optimizer start of a multi-start run."""

    seed: int
    fun: float
    polished_fun: Optional[float]
    nfev: int
    #: what the start was: "optimise", "start i/n", "restart i", "optimise (estimated x0)", "gentle records first"
    stage: str = "optimise"


@dataclass(frozen=True)
class IdentificationResult:
    """Everything an identification run produced (serialise with :mod:`furuta_model.io.results`).

    Attributes
    ----------
    params : FurutaParams
        The paper's six parameters of the final estimate (polished unless ``config.polish`` is off).
    named_params : dict
        Every parameter of the structure by name.
    x : ndarray
        The structure's parameter vector.
    cost, cost_per_sample : float
        Eq. 13 on the training data (rad^2) and divided by the counted samples.
    n_cost_samples : int
        Counted samples per output (sum over training experiments).
    optimizer : OptimizeResult
        The (best) global search, with its history.
    polish : PolishResult or None
    evaluations : int
        Parameter sets simulated over all training experiments, polish and curriculum included
        (the JIT warm-up excluded).
    iterations, iterations_to_converge : int
        Of the global search (the final stage of a curriculum).
    experiments : tuple of ExperimentMetrics
        Per experiment (train then test), final estimate.
    experiments_unpolished : tuple of ExperimentMetrics
        The same under the swarm's best, i.e. the paper's protocol (equal to ``experiments`` without
        polish).
    unpolished_params, unpolished_named, unpolished_cost
        The swarm's best.
    timing : dict
        Wall times in s: read, jit, optimise, polish, report (report filled by the caller).
    elapsed_s : float
        optimise + polish.
    seed : int
    config : IdentificationConfig
    provenance : tuple of dict
        Per experiment: name, role, source (bag path, topics, hash, ...).
    structure_name, protocol : str
    bounds : ndarray (d, 2)
    param_names : tuple of str
    x0 : dict name -> 4-tuple
        Initial states used per experiment (estimated or measured).
    drift : dict name -> tuple
        Drift coefficients per training experiment (rad, rad/s, ...); empty when off.
    warnings : tuple of str
        Estimates on a bound, short memory, diverged predictions, failed polish...
    starts : tuple of StartRecord
    curriculum : dict or None
        Gentle experiments and the stage-1 estimate, when a curriculum ran.
    memory, ts : GL memory and sample period the parameters belong to.
    uncertainty : Uncertainty or None
        Standard errors and correlations of the estimates (``config.uncertainty``; None when off).
    estimated_x0 : tuple of str
        The first-sample states estimated per experiment (empty: the measured first samples).
    """

    params: FurutaParams
    named_params: dict[str, float]
    x: NDArray[np.float64]
    cost: float
    cost_per_sample: float
    n_cost_samples: int
    optimizer: OptimizeResult
    polish: Optional[PolishResult]
    evaluations: int
    iterations: int
    iterations_to_converge: int
    experiments: tuple[ExperimentMetrics, ...]
    experiments_unpolished: tuple[ExperimentMetrics, ...]
    unpolished_params: FurutaParams
    unpolished_named: dict[str, float]
    unpolished_cost: float
    timing: dict[str, float]
    elapsed_s: float
    seed: int
    config: IdentificationConfig
    provenance: tuple[dict[str, Any], ...]
    structure_name: str
    protocol: str
    bounds: NDArray[np.float64]
    param_names: tuple[str, ...]
    x0: dict[str, tuple[float, float, float, float]]
    drift: dict[str, tuple[float, ...]]
    warnings: tuple[str, ...]
    starts: tuple[StartRecord, ...]
    curriculum: Optional[dict[str, Any]]
    memory: Optional[int]
    ts: float
    structure: Any = field(default=None, repr=False, compare=False)
    train: tuple[Experiment, ...] = field(default=(), repr=False, compare=False)
    test: tuple[Experiment, ...] = field(default=(), repr=False, compare=False)
    uncertainty: Optional[Uncertainty] = None
    estimated_x0: tuple[str, ...] = ()

    def summary(self, role: str = "test", polished: bool = True) -> dict[str, float]:
        """Mean fits over the experiments of ``role`` (``theta_fit``, ``beta_fit``, ``beta_corrected_fit``)."""
        ms = [m for m in (self.experiments if polished else self.experiments_unpolished) if m.role == role]
        if not ms:
            return {}
        return {"theta_fit": float(np.mean([m.theta.fit for m in ms])),
                "beta_fit": float(np.mean([m.beta.fit for m in ms])),
                "beta_corrected_fit": float(np.mean([m.beta_corrected.fit for m in ms])),
                "theta_rmse": float(np.mean([m.theta.rmse for m in ms])),
                "beta_rmse": float(np.mean([m.beta.rmse for m in ms])),
                "n": len(ms)}

    def predict(self, exp: Experiment, *, polished: bool = True) -> Trajectory:
        """Prediction of an experiment with the final (or the swarm's) estimate, as the metrics used."""
        if self.structure is None:
            raise InvalidInputError("this result carries no structure (deserialised?): cannot predict")
        x = self.x if polished else np.array([self.unpolished_named[n] for n in self.param_names])
        x0 = self.x0.get(exp.name) if polished else None
        return self.structure.predict(x, exp, x0, memory=self.memory)


# --------------------------------------------------------------------------------------------------
# Global search
# --------------------------------------------------------------------------------------------------

def _de_minimize(fun: Callable[[NDArray[np.float64]], NDArray[np.float64]], bounds: NDArray[np.float64], *,
                 population: int, iterations: int, seed: int, callback: Any = None,
                 x0: ArrayLike | None = None) -> OptimizeResult:
    """scipy ``differential_evolution`` with the swarm's budget, reported as an :class:`OptimizeResult`."""
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    d = bounds.shape[0]
    init = qmc.scale(qmc.LatinHypercube(d=d, seed=rng).random(population), bounds[:, 0], bounds[:, 1])
    if x0 is not None:
        xs = np.atleast_2d(np.asarray(x0, dtype=np.float64))
        init[: xs.shape[0]] = np.clip(xs, bounds[:, 0], bounds[:, 1])
    hist_f: list[float] = []
    hist_x: list[NDArray[np.float64]] = []
    hist_m: list[float] = []
    nfev = [0]
    best: list[Any] = [np.inf, init[0].copy()]
    stopped = [False]

    def f(XT: NDArray[np.float64]) -> NDArray[np.float64]:
        X = np.atleast_2d(XT.T)
        c = np.asarray(fun(X), dtype=np.float64)
        c = np.where(np.isfinite(c), c, np.inf)
        nfev[0] += X.shape[0]
        i = int(np.argmin(c))
        if c[i] < best[0]:
            best[0], best[1] = float(c[i]), X[i].copy()
        fin = c[np.isfinite(c)]
        if not hist_f:  # the initial population: history index 0
            hist_f.append(best[0])
            hist_x.append(best[1].copy())
            hist_m.append(float(fin.mean()) if fin.size else float("nan"))
        else:
            hist_m[-1] = float(fin.mean()) if fin.size else float("nan")
        return np.where(np.isfinite(c), c, 1e300)

    def cb(intermediate_result: Any = None) -> bool:
        hist_f.append(best[0])
        hist_x.append(best[1].copy())
        hist_m.append(hist_m[-1] if hist_m else float("nan"))
        if callback is not None and callback(None):
            stopped[0] = True
            return True
        return False

    res = differential_evolution(f, bounds, maxiter=max(iterations, 1), init=init, rng=rng, polish=False,
                                 vectorized=True, updating="deferred", tol=0.0, atol=0.0, callback=cb)
    hf = np.array(hist_f, dtype=np.float64)
    return OptimizeResult(
        x=np.asarray(best[1], dtype=np.float64), fun=float(best[0]), nit=int(res.nit), nfev=int(nfev[0]),
        success=bool(np.isfinite(best[0]) and not stopped[0]), message=str(res.message),
        history_fun=hf, history_x=np.array(hist_x), history_mean=np.array(hist_m, dtype=np.float64),
        iterations_to_converge=iterations_to_converge(hf), method="de", seed=int(seed),
        options={"population": population, "iterations": iterations, "strategy": "best1bin",
                 "init": "latinhypercube", "updating": "deferred", "polish": False})


def _search(objective: Objective, config: IdentificationConfig, seed: int, *, workers: Any = 1,
            progress: ProgressFn | None = None, stage: str = "optimise",
            x_init: ArrayLike | None = None) -> OptimizeResult:
    total = config.iterations
    if config.optimizer == "de":
        it = [0]

        def cb_de(_: Any) -> bool:
            it[0] += 1
            if progress is not None:
                progress(stage, it[0], total, float("nan"))
            return False
        return _de_minimize(objective, objective.bounds, population=config.population,
                            iterations=config.iterations, seed=seed, callback=cb_de, x0=x_init)

    def cb(r: OptimizeResult) -> bool:
        if progress is not None:
            progress(stage, int(r.nit), total, float(r.fun))
        return False

    opts = dict(config.optimizer_options)
    return _gwo_minimize(objective, objective.bounds, method=config.optimizer, population=config.population,
                         iterations=config.iterations, rng=seed, workers=workers, callback=cb, x0=x_init,
                         **opts)


# --------------------------------------------------------------------------------------------------
# Polish
# --------------------------------------------------------------------------------------------------

def _lsq(objective: Objective, v0: NDArray[np.float64], max_nfev: int) -> tuple[NDArray[np.float64], float, float, Any]:
    from scipy.optimize import least_squares

    b = objective.bounds
    lo, span = b[:, 0], b[:, 1] - b[:, 0]
    z0 = np.clip((np.clip(v0, b[:, 0], b[:, 1]) - lo) / span, 1e-12, 1 - 1e-12)
    cache: dict[str, Any] = {"z": None, "r": None}

    def fun(z: NDArray[np.float64]) -> NDArray[np.float64]:
        if cache["z"] is not None and np.array_equal(z, cache["z"]):
            return cache["r"]
        r = objective.residuals(lo + z * span)[0]
        cache["z"], cache["r"] = z.copy(), r
        return r

    groups = _jacobian_groups(objective)

    def jac(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return _fd_jacobian_z(objective, z, lo, span, fun(z), 1e-7, groups)

    r_start = fun(z0)
    f_start = float(r_start @ r_start)
    # The trust-region steps factor a tall (samples x parameters) Jacobian. Multi-threaded OpenBLAS
    # on a loaded 2-core machine spins instead of working (measured: a 147,500 x 20 Gram matrix 9.8 s
    # threaded at load 10, 0.01 s on one thread); the heavy work here is the compiled simulation.
    with threadpool_limits(limits=1, user_api="blas"):
        res = least_squares(fun, z0, jac=jac, bounds=(0.0, 1.0), method="trf", x_scale="jac",
                            max_nfev=max_nfev, ftol=1e-8, xtol=1e-8, gtol=1e-8)
    r = fun(res.x)
    f = float(r @ r)
    if not f <= f_start:  # never return worse than the start
        return lo + z0 * span, f_start, f_start, res
    return lo + res.x * span, f, f_start, res


def _fd_jacobian_z(objective: Objective, z: NDArray[np.float64], lo: NDArray[np.float64], span: NDArray[np.float64],
                   r0: NDArray[np.float64], h: float, groups: list[tuple[list[int], list[Any]]]) -> NDArray[np.float64]:
    """Forward-difference Jacobian in normalised coordinates ``v = lo + z span``.

    One perturbed set per group of columns that touch disjoint residuals (an experiment's initial
    state moves only that experiment's samples), all in one batched call.
    """
    steps = np.where(z + h <= 1.0, h, -h)
    Z = np.repeat(z[None, :], len(groups), axis=0)
    for g, (cols, _) in enumerate(groups):
        Z[g, cols] += steps[cols]
    R = objective.residuals(lo + Z * span) - r0[None, :]
    J = np.zeros((r0.size, z.size))
    for g, (cols, rows) in enumerate(groups):
        for c, rr in zip(cols, rows):
            J[rr, c] = R[g, rr] / steps[c]
    return J


def jacobian(objective: Objective, v: ArrayLike, h: float = 1e-6) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals at ``v`` and their Jacobian ``d r / d v`` (forward differences)."""
    b = objective.bounds
    lo, span = b[:, 0], b[:, 1] - b[:, 0]
    v = np.asarray(v, dtype=np.float64).ravel()
    z = (v - lo) / span
    r0 = objective.residuals(v[None, :])[0]
    Jz = _fd_jacobian_z(objective, z, lo, span, r0, h, _jacobian_groups(objective))
    return r0, Jz / span[None, :]


def _jacobian_groups(objective: Objective) -> list[tuple[list[int], list[Any]]]:
    """Columns of ``v`` that can be perturbed together, each with the residual rows it moves.

    A structure parameter moves every residual (its own group); the initial-state entry of one
    state moves only its experiment's residuals, so that state's entries of all experiments share a
    group (a Curtis-Powell-Reid colouring of the block-diagonal nuisance Jacobian).
    """
    every = slice(None)
    d = 0 if objective.p_fixed is not None else objective.d
    groups: list[tuple[list[int], list[Any]]] = [([j], [every]) for j in range(d)]
    q = int(objective.x0_idx.size)
    if not q:
        return groups
    m = np.asarray(objective.data.n_counted, dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(m)])
    tot = int(off[-1])
    rows = [np.concatenate([np.arange(off[e], off[e + 1]), tot + np.arange(off[e], off[e + 1])])
            for e in range(m.size)]
    for s in range(q):
        groups.append(([d + e * q + s for e in range(m.size)], rows))
    return groups


def polish(objective: Objective, v0: ArrayLike, *, max_nfev: int = 100,
           horizons: Sequence[float] = (1.5, 5.0)) -> PolishResult:
    """Least-squares polish of ``objective`` from ``v0`` (``scipy.optimize.least_squares``, trf, bounds).

    Works in normalised ``[0, 1]`` coordinates with a batched forward-difference Jacobian (all
    ``dim`` perturbed sets in one structure call). Output error over long records is very
    nonlinear far from the optimum (a wrong pendulum frequency slips whole periods), so the polish
    first fits the leading ``horizons`` seconds of every experiment (after the transient) and then
    the whole records, each stage from the previous one; the short stages are cheap.
    """
    v0 = np.asarray(v0, dtype=np.float64).ravel()
    b = objective.bounds
    v = np.clip(v0, b[:, 0], b[:, 1])
    n0 = objective.nsets
    extra = 0
    data = objective.data
    nmax = int(data.lengths.max())
    for h in horizons:
        n_h = int(data.start.max()) + int(round(h / data.ts))
        if n_h >= 0.6 * nmax:
            continue
        sub = objective.on(data.truncate(n_h))
        v, _, _, _ = _lsq(sub, v, max_nfev)
        extra += sub.nsets
    x, f, _, res = _lsq(objective, v, max_nfev)
    r0 = objective.residuals(v0[None, :])[0]
    f0 = float(r0 @ r0)
    if not f <= f0:
        x, f = v0, f0
    names = objective.names
    zz = (x - b[:, 0]) / (b[:, 1] - b[:, 0])
    active = tuple(names[i] for i in np.flatnonzero((zz <= 1e-9) | (zz >= 1 - 1e-9)) if i < len(names))
    return PolishResult(x=x, fun=f, x_start=v0, fun_start=f0, nfev=int(res.nfev), njev=int(res.njev or 0),
                        evaluations=objective.nsets - n0 + extra, status=int(res.status),
                        message=str(res.message), success=bool(res.status > 0), active_bounds=active)


# --------------------------------------------------------------------------------------------------
# One start (top-level for process pools / dask)
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _StartOut:
    seed: int
    opt: OptimizeResult
    pol: Optional[PolishResult]
    nsets: int
    t_opt: float
    t_pol: float
    stage: str = "optimise"


def _run_start(objective: Objective, config: IdentificationConfig, seed: int, workers: Any = 1,
               progress: ProgressFn | None = None, stage: str = "optimise",
               x_init: ArrayLike | None = None, polish_objective: Objective | None = None,
               states_first: bool = False) -> _StartOut:
    """Search with ``objective``, then polish (with ``polish_objective``'s nuisances where given;
    ``states_first``: the staged polish in both orders, the better kept, see :func:`_staged_polish`)."""
    objective.nsets = 0
    t0 = time.perf_counter()
    opt = _search(objective, config, seed, workers=workers, progress=progress, stage=stage, x_init=x_init)
    t1 = time.perf_counter()
    n_opt = max(objective.nsets, int(opt.nfev))  # with process workers the count lives in the children
    objective.nsets = 0
    pol = None
    if config.polish and np.isfinite(opt.fun):
        if progress is not None:
            progress("polish", 0, 1, float(opt.fun))
        if polish_objective is None:
            pol = polish(objective, opt.x, max_nfev=config.polish_max_nfev)
        else:
            pol = _staged_polish(objective, polish_objective, opt.x, config.polish_max_nfev)
            if states_first:  # the other order too; keep the better (see _staged_polish)
                pol_b = _staged_polish(objective, polish_objective, opt.x, config.polish_max_nfev, True)
                n_ab = dict(nfev=pol.nfev + pol_b.nfev, evaluations=pol.evaluations + pol_b.evaluations)
                best_ab = pol_b if pol_b.fun < pol.fun else pol
                pol = dataclasses.replace(best_ab, fun_measured_x0=pol.fun_measured_x0, **n_ab)
        if progress is not None:
            progress("polish", 1, 1, float(pol.fun))
    t2 = time.perf_counter()
    return _StartOut(seed, opt, pol, n_opt + (pol.evaluations if pol is not None else 0), t1 - t0, t2 - t1, stage)


def _staged_polish(objective: Objective, pobj: Objective, v_search: NDArray[np.float64], max_nfev: int,
                   states_first: bool = False) -> PolishResult:
    """Polish the parameters, then the first-sample states alone, then both together.

    One joint polish of parameters and 4 states per experiment from the swarm's best walks the
    (alpha, a, b) ridge and the wide state boxes together and ran out of its budget 13x above the
    floor on data whose measured first samples were exact; in stages each problem is well posed (the
    states alone are one small independent fit per experiment) and the joint one starts near its
    optimum. ``x_start``/``fun_start`` are the first stage's, so a large fall from ``fun_start`` to
    ``fun`` means the measured first samples had misled the search.

    ``states_first`` skips the first stage. On records that start mid-motion the measured first
    samples are not the model's state (the history before them is unknown), and parameters polished
    against them slide along the (alpha, a, b) ridge into a memoryless alpha = 1 minimum that the
    joint polish does not leave (random truths cut 0.7-2 s into the run: 10 of 20 landed there, up
    to 27 % off in a and b); the states fitted at the search's parameters first lead to the truth.
    """
    p_opt, x0_opt = objective.split(v_search)
    x0_start = objective.data.X0 if x0_opt is None else x0_opt[0]  # measured, or a previous estimate
    if x0_opt is None and not states_first:
        pol1: PolishResult | None = polish(objective, v_search, max_nfev=max_nfev)
        p1 = objective.split(pol1.x)[0][0]  # type: ignore[union-attr]
    else:
        pol1, p1 = None, p_opt[0]
    names = tuple(STATE_NAMES[i] for i in pobj.x0_idx)
    span = {n: float(w) for n, w in zip(names, pobj.x0_span)}
    nobj = Objective(pobj.structure, pobj.data, x0_free=names, x0_span=span, drift_order=pobj.drift_order, p_fixed=p1)
    pol2 = polish(nobj, nobj.join(None, x0_start), max_nfev=max_nfev, horizons=())
    pol3 = polish(pobj, pobj.join(p1, nobj.split(pol2.x)[1][0]), max_nfev=max_nfev, horizons=())
    first = pol1 if pol1 is not None else pol2
    return dataclasses.replace(pol3, x_start=pobj.join(p_opt[0], x0_start), fun_start=first.fun_start,
                               fun_measured_x0=float("nan") if states_first and x0_opt is None else first.fun,
                               nfev=pol3.nfev + pol2.nfev + (pol1.nfev if pol1 is not None else 0),
                               evaluations=pol3.evaluations + pol2.evaluations
                               + (pol1.evaluations if pol1 is not None else 0))


def _start_job(args: tuple[Objective, IdentificationConfig, int, Any, Optional[Objective], bool]) -> _StartOut:
    objective, config, seed, x_init, pobj, states_first = args
    return _run_start(objective, config, seed, 1, None, "optimise", x_init, pobj, states_first)


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------

def _bag_of(exp: Experiment) -> str:
    src = exp.source or {}
    for k in ("bag", "path", "file"):
        if k in src and src[k]:
            return str(src[k])
    return exp.name


def _exp_metrics(structure: ModelStructure, x: NDArray[np.float64], exp: Experiment, role: str,
                 config: IdentificationConfig, protocol: str, x0: Sequence[float] | None, estimated: bool,
                 drift: Sequence[float] = ()) -> ExperimentMetrics:
    ts, tr_s = exp.ts, config.transient
    try:
        tr = structure.predict(x, exp, x0, memory=config.memory)
        th, be, om = tr.theta, tr.beta, tr.omega
    except InvalidInputError:
        th = be = om = np.full(exp.n, np.nan)
    nanS = Scores(float("-inf"), float("nan"), float("nan"))

    def sc(y: NDArray[np.float64], yh: NDArray[np.float64]) -> Scores:
        if not np.all(np.isfinite(yh)):
            return nanS
        return scores(y, yh, ts=ts, transient=tr_s)

    s_th = sc(exp.theta, th)
    s_be = sc(exp.beta, be)
    s_om = sc(exp.omega, om) if exp.omega is not None else None
    if np.all(np.isfinite(be)):
        corr = _bias.correct_offline(exp.beta, be, ts=ts, cutoff=config.bias_cutoff, mode=config.bias_mode)  # type: ignore[arg-type]
        s_bc = sc(exp.beta, corr)
    else:
        s_bc = nanS
    k0 = int(np.ceil(tr_s / ts - 1e-9))
    cost = float(config.w_theta * np.sum((exp.theta[k0:] - th[k0:]) ** 2)
                 + config.w_beta * np.sum((exp.beta[k0:] - be[k0:]) ** 2))
    x0u = tuple(float(v) for v in (exp.x0 if x0 is None else np.asarray(x0).ravel()))
    return ExperimentMetrics(exp.name, _bag_of(exp), role, protocol, exp.n, cost if np.isfinite(cost) else float("inf"),
                             s_th, s_om, s_be, s_bc, x0u, estimated, tuple(float(c) for c in drift))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------------------------------

def _as_experiments(items: Sequence[Any], role: str) -> tuple[list[Experiment], float]:
    exps: list[Experiment] = []
    t0 = time.perf_counter()
    paths = [it for it in items if not isinstance(it, Experiment)]
    if paths:
        from .io.bags import read_experiment  # engineer C's reader
    for it in items:
        if isinstance(it, Experiment):
            exps.append(it)
        elif isinstance(it, (str, os.PathLike)):
            exps.append(read_experiment(it))
        else:
            raise InvalidInputError(f"{role} items must be Experiments or bag paths, got {type(it).__name__}")
    return exps, time.perf_counter() - t0


def _resolve_bounds(structure: ModelStructure, overrides: Mapping[str, tuple[float, float]]) -> NDArray[np.float64]:
    b = np.array(structure.bounds, dtype=np.float64, copy=True)
    names = list(structure.param_names)
    for k, (lo, hi) in overrides.items():
        if k not in names:
            raise ConfigError(f"config key 'bounds.{k}': {k!r} is not a parameter of structure "
                              f"{structure.name!r} (parameters: {names})")
        b[names.index(k)] = (lo, hi)
    return b


def _executor(config: IdentificationConfig) -> tuple[Any, Callable[[], None]]:
    if config.scheduler:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover
            raise ConfigError("scheduler given but dask.distributed is not installed") from None
        try:
            client = Client(config.scheduler, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot connect to the dask scheduler at {config.scheduler!r}: {exc}") from None
        return client.get_executor(), client.close
    if config.workers > 1:
        # spawn, not fork: the numba kernels run on an OpenMP thread pool, which cannot survive fork()
        ex = ProcessPoolExecutor(max_workers=config.workers, mp_context=multiprocessing.get_context("spawn"))
        return ex, lambda: ex.shutdown(wait=True)
    return None, lambda: None


def _reference_cost(data: PreparedData) -> float:
    """Eq. 13 of the mean-only model: the denominator of a weighted fit."""
    j = 0.0
    for e in range(data.n_experiments):
        k0, n = int(data.start[e]), int(data.lengths[e])
        th, be = data.Yth[e, k0:n], data.Ybe[e, k0:n]
        j += data.w_theta * float(np.sum((th - th.mean()) ** 2)) + data.w_beta * float(np.sum((be - be.mean()) ** 2))
    return j


def _weighted_fit(j: float, j_ref: float) -> float:
    """``100 (1 - sqrt(J / J_ref))``, the Eq. 13-weighted analogue of the fit in %."""
    if not np.isfinite(j) or j_ref <= 0:
        return float("-inf")
    return 100.0 * (1.0 - math.sqrt(j / j_ref))


def identify(
    train: Sequence[Experiment | str | os.PathLike[str]],
    test: Sequence[Experiment | str | os.PathLike[str]] = (),
    config: IdentificationConfig | None = None,
    *,
    structure: ModelStructure | None = None,
    progress: ProgressFn | None = None,
) -> IdentificationResult:
    """Identify a model structure from training experiments and score it on all experiments.

    Parameters
    ----------
    train : sequence of Experiment or bag paths
        Training experiments (the paper: 5).
    test : sequence of Experiment or bag paths
        Held-out experiments (the paper: 3); may be empty.
    config : IdentificationConfig, optional
        Defaults: FOGWO 25 x 60, M = 50, polish on.
    structure : ModelStructure, optional
        Default :class:`PaperStructure` with ``config.bounds``.
    progress : callable, optional
        ``progress(stage, done, total, best_cost)`` during the search and polish.

    Returns
    -------
    IdentificationResult

    References
    ----------
    Paper Eq. 13 (cost), Algorithm 2 (FOGWO identification), Eq. 24-25 (bias correction).
    """
    config = config or IdentificationConfig()
    s = _setup(train, test, config, structure)
    t_jit = _warm_up(s)
    seeds = [s.seed] if config.starts == 1 else [
        int(q.generate_state(1)[0]) for q in np.random.SeedSequence(s.seed).spawn(config.starts)]
    total_sets = 0
    t_opt = t_pol = 0.0
    x_init, curriculum_info, st1 = _curriculum_start(s, seeds[0], progress)
    if st1 is not None:
        total_sets += st1.nsets
        t_opt += st1.t_opt
        t_pol += st1.t_pol
    outs, w_opt, w_pol = _main_starts(s, seeds, x_init, progress)
    t_opt += w_opt
    t_pol += w_pol
    _further_starts(s, outs, progress)
    for o in outs:
        total_sets += o.nsets
        t_opt += o.t_opt
        t_pol += o.t_pol

    best = min(outs, key=_final_fun)
    fin = _evaluate_best(s, best)
    total_sets += 2 + (1 if config.drift_order >= 0 else 0)  # the final and the swarm's cost, the drift fit
    x0_map, x0_map_un, n_test_sets = _x0_maps(s, fin)
    total_sets += n_test_sets
    exp_fin = _all_metrics(s, fin.p_fin, x0_map, fin.drift)
    exp_un = _all_metrics(s, fin.p_un, x0_map_un, None) if best.pol is not None else exp_fin
    unc: Optional[Uncertainty] = None
    if config.uncertainty != "none" and np.isfinite(fin.cost_fin):
        t_u = time.perf_counter()
        unc = _uncertainty(fin.fobj, fin.v_fin, s.struct, s.data, config, s.seed, fin.x0_fin, fin.p_fin, s.kw,
                           s.x0_free)
        total_sets += fin.fobj.nsets
        timing_unc = time.perf_counter() - t_u
    else:
        timing_unc = 0.0
    warnings_ = _result_warnings(s, best, fin.p_fin, exp_fin, unc)

    struct, train_e, test_e, drift, p_fin, p_un = s.struct, s.train_e, s.test_e, fin.drift, fin.p_fin, fin.p_un
    prov = tuple({"name": e.name, "role": r, "bag": _bag_of(e), "n_samples": e.n, "ts": e.ts,
                  "source": dict(e.source)} for r, es in (("train", train_e), ("test", test_e)) for e in es)
    timing = {"read": s.t_read, "jit": t_jit, "optimise": t_opt, "polish": t_pol,
              "uncertainty": timing_unc, "report": 0.0}
    starts = tuple(StartRecord(o.seed, float(o.opt.fun), None if o.pol is None else float(o.pol.fun), int(o.nsets),
                               o.stage) for o in outs)
    n_counted = int(s.data.n_counted.sum())
    return IdentificationResult(
        params=struct.base_params(p_fin), named_params=struct.to_dict(p_fin), x=np.asarray(p_fin),
        cost=fin.cost_fin, cost_per_sample=fin.cost_fin / max(n_counted, 1), n_cost_samples=n_counted,
        optimizer=best.opt, polish=best.pol, evaluations=int(total_sets), iterations=int(best.opt.nit),
        iterations_to_converge=int(best.opt.iterations_to_converge), experiments=exp_fin,
        experiments_unpolished=exp_un, unpolished_params=struct.base_params(p_un),
        unpolished_named=struct.to_dict(p_un), unpolished_cost=fin.cost_un,
        timing=timing, elapsed_s=t_opt + t_pol, seed=int(s.seed), config=config, provenance=prov,
        structure_name=struct.name, protocol=s.protocol, bounds=s.bounds, param_names=tuple(struct.param_names),
        x0=x0_map, drift={train_e[i].name: tuple(float(c) for c in drift[i]) for i in range(drift.shape[0])
                          } if drift.size else {},
        warnings=tuple(warnings_), starts=starts, curriculum=curriculum_info, memory=config.memory, ts=s.data.ts,
        structure=struct, train=tuple(train_e), test=tuple(test_e), uncertainty=unc,
        estimated_x0=tuple(s.x0_free))


@dataclass(frozen=True)
class _Setup:
    """What :func:`identify` fixes before the search: the experiments (``t_read`` s to read them), the
    seed, the structure with its bounds and protocol, the prepared training data, the first-sample
    states estimated on the training and test records, and the objectives (``obj``: the search's;
    ``pobj``: the polish's when it estimates more states, else None; ``kw``: their shared options)."""

    config: IdentificationConfig
    train_e: list[Experiment]
    test_e: list[Experiment]
    t_read: float
    seed: int
    base: ModelStructure
    struct: ModelStructure
    bounds: NDArray[np.float64]
    protocol: str
    data: PreparedData
    x0_free: tuple[str, ...]
    x0_free_test: tuple[str, ...]
    kw: dict[str, Any]
    obj: Objective
    pobj: Optional[Objective]
    history_unknown: bool


def _read_inputs(train: Sequence[Any], test: Sequence[Any]) -> tuple[list[Experiment], list[Experiment], float]:
    """The training and test experiments (bags read), anchored at rest, with unique names and the
    training data's sample period; and the seconds spent reading."""
    train_e, t_read_a = _as_experiments(list(train), "train")
    test_e, t_read_b = _as_experiments(list(test), "test")
    if not train_e:
        raise InvalidInputError("train is empty: need at least one training experiment")
    # a record at rest: its first-sample state is the mean over its 0 V lead-in, not one noisy sample
    train_e = [rest_anchored(e) for e in train_e]  # type: ignore[misc]
    test_e = [rest_anchored(e) for e in test_e]  # type: ignore[misc]
    names = [e.name for e in train_e + test_e]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InvalidInputError(f"experiment names must be unique across train and test, repeated: {dup}")
    for e in test_e:
        if abs(e.ts - train_e[0].ts) > 1e-9 * train_e[0].ts:
            raise InvalidInputError(f"test experiment {e.name!r} has ts={e.ts} s but the training data {train_e[0].ts} s: "
                                    "identified parameters belong to one sample period (resample it)")
    return train_e, test_e, t_read_a + t_read_b


def _structure_for(structure: ModelStructure | None,
                   config: IdentificationConfig) -> tuple[ModelStructure, ModelStructure, NDArray[np.float64], str]:
    """(base structure with the config's bounds, the structure under the config's protocol, bounds,
    protocol label)."""
    base = structure if structure is not None else PaperStructure()
    bounds = _resolve_bounds(base, config.bounds)
    if not np.array_equal(bounds, np.asarray(base.bounds)):
        if isinstance(base, PaperStructure):
            base = PaperStructure(bounds, horizon=base.horizon)
        else:
            base.bounds = bounds  # type: ignore[misc]
    struct = multiple_shooting(base, config.horizon) if config.protocol == "multiple-shooting" else base
    protocol = getattr(struct, "protocol", "free-run" if config.protocol == "free-run" else
                       f"multiple-shooting (H={config.horizon} samples)")
    return base, struct, bounds, protocol


def _setup(train: Sequence[Any], test: Sequence[Any], config: IdentificationConfig,
           structure: ModelStructure | None) -> _Setup:
    """Read and check the inputs, choose the structure, prepare the data and build the objectives."""
    train_e, test_e, t_read = _read_inputs(train, test)
    seed = config.seed if config.seed is not None else int(np.random.SeedSequence().entropy % (2**32))
    base, struct, bounds, protocol = _structure_for(structure, config)
    data = PreparedData.from_experiments(train_e, memory=config.memory, transient=config.transient,
                                         w_theta=config.w_theta, w_beta=config.w_beta)
    if config.checks:
        check_excitation(train_e)  # raises when nothing in the training data determines the parameters
    # Initial states: estimated where the records do not start at rest (auto), in the polish only
    # (auto estimates in the polish: without one, as in the paper's protocol, the first samples stand)
    est = config.estimate_x0
    auto = est == "auto" and config.polish
    x0_free = _auto_states(config, train_e, auto)
    x0_free_test = _auto_states(config, test_e, auto)
    search_free = x0_free if est is True else ()
    kw = dict(x0_free=search_free, x0_span=config.state_spans, drift_order=config.drift_order, bounds=bounds)
    obj = Objective(struct, data, **kw)  # type: ignore[arg-type]
    pobj = Objective(struct, data, **{**kw, "x0_free": x0_free}) if x0_free != search_free else None  # type: ignore[arg-type]
    # all four first-sample states estimated (a record that may start mid-motion): polish both ways
    history_unknown = pobj is not None and "omega" in x0_free
    return _Setup(config, train_e, test_e, t_read, seed, base, struct, bounds, protocol, data, x0_free,
                  x0_free_test, kw, obj, pobj, history_unknown)


def _warm_up(s: _Setup) -> float:
    """Compile the kernels (JIT) outside the timed optimisation; the seconds it took."""
    t0 = time.perf_counter()
    mid = s.bounds.mean(axis=1)
    warm = s.data.subset([0])
    s.struct.cost(mid[None, :], warm)
    batch_outputs(s.struct, mid[None, :], warm)
    return time.perf_counter() - t0


def _curriculum_start(s: _Setup, seed: int, progress: ProgressFn | None
                      ) -> tuple[Optional[NDArray[np.float64]], Optional[dict[str, Any]], Optional[_StartOut]]:
    """With ``config.curriculum``: identify the gentlest records first; the full search starts from
    there. Returns (the start vector, the curriculum record, the stage's start), all None without."""
    config, data, train_e = s.config, s.data, s.train_e
    if not (config.curriculum and data.n_experiments > 1):
        return None, None, None
    gentle, maxb = _gentlest(train_e, config.curriculum_gentle)
    gobj = Objective(s.struct, data.subset(gentle), **s.kw)  # type: ignore[arg-type]
    st1 = _run_start(gobj, config, seed, 1, progress, "curriculum (gentle)")
    v1 = st1.pol.x if st1.pol is not None else st1.opt.x
    p1, x01 = gobj.split(v1)
    X0full = data.X0.copy()
    if x01 is not None:
        X0full[gentle] = x01[0]
    x_init = s.obj.join(p1[0], X0full)
    info = {"gentle": [train_e[i].name for i in gentle], "max_abs_beta": maxb.tolist(),
            "stage1_params": s.base.to_dict(p1[0]), "stage1_cost": float(
                st1.pol.fun if st1.pol is not None else st1.opt.fun)}
    return x_init, info, st1


def _main_starts(s: _Setup, seeds: Sequence[int], x_init: Optional[NDArray[np.float64]],
                 progress: ProgressFn | None) -> tuple[list[_StartOut], float, float]:
    """Run one start per seed: (the starts, search and polish seconds not in the starts' own times).

    Processes (or a dask cluster) run independent starts. A single run is not split across
    processes: its batched evaluation is already parallel in the compiled kernels, and shipping the
    data to other processes every generation costs more than it saves."""
    config, obj, pobj, hu = s.config, s.obj, s.pobj, s.history_unknown
    t_opt = t_pol = 0.0
    use_pool = config.starts > 1 and (config.workers > 1 or bool(config.scheduler))
    executor, close = _executor(config) if use_pool else (None, lambda: None)
    try:
        if config.starts == 1:
            outs = [_run_start(obj, config, seeds[0], 1, progress, "optimise", x_init, pobj, hu)]
        elif executor is not None:
            jobs = [(obj, config, q, x_init, pobj, hu) for q in seeds]
            t_s = time.perf_counter()
            outs = []
            for i, o in enumerate(executor.map(_start_job, jobs)):
                outs.append(o)
                if progress is not None:
                    progress("starts", i + 1, len(seeds), float(o.pol.fun if o.pol else o.opt.fun))
            wall = time.perf_counter() - t_s
            # wall time of the parallel starts: split it between search and polish by their sums
            so, sp = sum(o.t_opt for o in outs), sum(o.t_pol for o in outs)
            frac = so / max(so + sp, 1e-12)
            outs = [dataclasses.replace(o, t_opt=0.0, t_pol=0.0) for o in outs]
            t_opt += wall * frac
            t_pol += wall * (1 - frac)
        else:
            outs = [_run_start(obj, config, q, 1, progress, f"start {i + 1}/{len(seeds)}", x_init, pobj, hu)
                    for i, q in enumerate(seeds)]
    finally:
        close()
    return outs, t_opt, t_pol


def _final_fun(o: _StartOut) -> float:
    """A start's final cost: the polish's when it ran, else the search's."""
    return float(o.pol.fun) if o.pol is not None else float(o.opt.fun)


def _further_starts(s: _Setup, outs: list[_StartOut], progress: ProgressFn | None) -> None:
    """Append the safety-net starts to ``outs``: restarts after a poor fit, a search from estimated
    states when the measured ones misled it, the gentle records first on records that may start
    mid-motion."""
    config, seed, obj, pobj, data = s.config, s.seed, s.obj, s.pobj, s.data
    # Safety net: a start whose weighted training fit is poor (the swarm missed the basin) is
    # followed by fresh starts, up to config.restarts of them.
    j_ref = _reference_cost(data)
    n_restarts = 0
    while (config.restarts > n_restarts and
           _weighted_fit(min(_final_fun(o) for o in outs), j_ref) < config.restart_below_fit):
        n_restarts += 1
        rs = int(np.random.SeedSequence([seed, 7919, n_restarts]).generate_state(1)[0])
        outs.append(_run_start(obj, config, rs, 1, progress, f"restart {n_restarts}", None, pobj,
                               s.history_unknown))
    # A record that starts mid-motion misleads a search run on its measured first samples (their
    # unknown history shifts the equivalent initial state far outside the noise). Search once more
    # from the states the first polish estimated, then polish again; keep the better. Only when the
    # estimated states cut the cost more than 3-fold below the measured ones', i.e. the search was misled.
    if pobj is not None:
        b1 = min(outs, key=_final_fun)
        misled = b1.pol is not None and np.isfinite(_final_fun(b1)) and b1.pol.fun_measured_x0 > 3.0 * b1.pol.fun
        if misled:
            _, X0e = pobj.split(b1.pol.x)  # type: ignore[union-attr]
            obj2 = Objective(s.struct, dataclasses.replace(data, X0=np.ascontiguousarray(X0e[0])), **s.kw)  # type: ignore[arg-type]
            rs = int(np.random.SeedSequence([seed, 7907]).generate_state(1)[0])
            outs.append(_run_start(obj2, config, rs, 1, progress, "optimise (estimated x0)", None, pobj))
    if s.history_unknown and config.polish and data.n_experiments > 1:
        g_out = _gentle_first(s.struct, data, s.train_e, config, seed, s.kw, s.x0_free, obj, pobj,  # type: ignore[arg-type]
                              progress)
        if g_out is not None:
            outs.append(g_out)


@dataclass(frozen=True)
class _Final:
    """The best start evaluated: final (polished) and unpolished parameters and first-sample states,
    their costs, the drift fit and the objective of the final vector."""

    fobj: Objective
    v_fin: NDArray[np.float64]
    p_fin: NDArray[np.float64]
    x0_fin: Optional[NDArray[np.float64]]
    p_un: NDArray[np.float64]
    x0_un: Optional[NDArray[np.float64]]
    cost_fin: float
    cost_un: float
    drift: NDArray[np.float64]


def _evaluate_best(s: _Setup, best: _StartOut) -> _Final:
    """Split the best start's vectors and evaluate their costs and the drift."""
    obj = s.obj
    v_un = np.asarray(best.opt.x, dtype=np.float64)
    if best.pol is not None:
        fobj = s.pobj if s.pobj is not None else obj  # the objective of the final (polished) vector
        v_fin = best.pol.x
    else:
        fobj = obj
        v_fin = v_un
    p_un, x0_un = obj.split(v_un)
    p_fin, x0_fin = fobj.split(v_fin)
    cost_fin = float(fobj(v_fin[None, :])[0])
    cost_un = float(obj(v_un[None, :])[0])
    drift = fobj.drift(v_fin) if s.config.drift_order >= 0 else np.zeros((s.data.n_experiments, 0))
    return _Final(fobj, v_fin, p_fin[0], x0_fin, p_un[0], x0_un, cost_fin, cost_un, drift)


def _x0_maps(s: _Setup, fin: _Final) -> tuple[dict[str, Any], dict[str, Any], int]:
    """First-sample state per experiment name, for the final and the unpolished parameters: the
    training records' as fitted (or measured), the test records' estimated with the parameters fixed
    when asked (else measured). Also the parameter sets the test estimation evaluated."""
    config, data, train_e, test_e = s.config, s.data, s.train_e, s.test_e
    x0_map: dict[str, tuple[float, float, float, float]] = {}
    for i, e in enumerate(train_e):
        x0_map[e.name] = tuple(float(v) for v in (fin.x0_fin[0, i] if fin.x0_fin is not None else data.X0[i]))  # type: ignore[assignment]
    x0_map_un: dict[str, tuple[float, float, float, float]] = {}
    for i, e in enumerate(train_e):
        x0_map_un[e.name] = tuple(float(v) for v in (fin.x0_un[0, i] if fin.x0_un is not None else data.X0[i]))  # type: ignore[assignment]
    n_sets = 0
    test_data = None
    if test_e:
        test_data = PreparedData.from_experiments(test_e, memory=config.memory, transient=config.transient,
                                                  w_theta=config.w_theta, w_beta=config.w_beta)
    for pv, xm in ((fin.p_fin, x0_map), (fin.p_un, x0_map_un)):
        if test_data is not None and s.x0_free_test:
            tobj = Objective(s.struct, test_data, x0_free=s.x0_free_test, x0_span=config.state_spans, p_fixed=pv)
            pr = polish(tobj, tobj.join(None), max_nfev=config.polish_max_nfev)
            n_sets += tobj.nsets
            _, X0t = tobj.split(pr.x)
            for i, e in enumerate(test_e):
                xm[e.name] = tuple(float(v) for v in X0t[0, i])  # type: ignore[assignment]
        elif test_data is not None:
            for i, e in enumerate(test_e):
                xm[e.name] = tuple(float(v) for v in test_data.X0[i])  # type: ignore[assignment]
    return x0_map, x0_map_un, n_sets


def _all_metrics(s: _Setup, pv: NDArray[np.float64], xm: Mapping[str, Any],
                 drift: Optional[NDArray[np.float64]]) -> tuple[ExperimentMetrics, ...]:
    """Metrics of every training then test experiment under parameters ``pv`` (the training records
    with their drift terms when ``drift`` is given)."""
    config, struct, protocol = s.config, s.struct, s.protocol
    ms = []
    for i, e in enumerate(s.train_e):
        dr = drift[i] if (drift is not None and drift.size) else ()
        ms.append(_exp_metrics(struct, pv, e, "train", config, protocol, xm[e.name], bool(s.x0_free), dr))
    for e in s.test_e:
        ms.append(_exp_metrics(struct, pv, e, "test", config, protocol, xm[e.name], bool(s.x0_free_test)))
    return tuple(ms)


def _result_warnings(s: _Setup, best: _StartOut, p_fin: NDArray[np.float64],
                     exp_fin: Sequence[ExperimentMetrics], unc: Optional[Uncertainty]) -> list[str]:
    """What the user should know about the result: no finite cost, estimates on a bound, short memory,
    diverged predictions, unused workers, an unconverged polish, undetermined parameters, poor
    excitation, free run near the upright."""
    config, struct, bounds, data, train_e = s.config, s.struct, s.bounds, s.data, s.train_e
    warnings_: list[str] = []
    if not np.isfinite(_final_fun(best)):
        warnings_.append("no finite cost was found: every parameter set the search tried diverged or was unphysical")
    b_lo, b_hi = bounds[:, 0], bounds[:, 1]
    tol = 1e-6 * (b_hi - b_lo)
    for j, nm in enumerate(struct.param_names):
        if p_fin[j] <= b_lo[j] + tol[j] or p_fin[j] >= b_hi[j] - tol[j]:
            side = "lower" if p_fin[j] <= b_lo[j] + tol[j] else "upper"
            warnings_.append(f"estimate of {nm} = {p_fin[j]:.6g} ends on its {side} bound "
                             f"[{b_lo[j]:.6g}, {b_hi[j]:.6g}]: widen the bound or question the structure")
    if best.pol is not None and best.pol.active_bounds:
        nuis = [n for n in best.pol.active_bounds if n not in struct.param_names]
        if nuis:
            warnings_.append(f"initial-state estimates on the edge of their box: {nuis} (raise x0_span)")
    mem_s = (config.memory if config.memory is not None else max(e.n for e in train_e)) * data.ts
    if mem_s < 0.99:
        warnings_.append(f"GL memory M*Ts = {config.memory} x {data.ts:g} s = {mem_s:.3g} s is short (< 1 s): alpha, a "
                         f"and b describe the truncated model, not the physical fractional servo")
    for m in exp_fin:
        if not np.isfinite(m.theta.fit) or not np.isfinite(m.beta.fit):
            warnings_.append(f"prediction of {m.role} experiment {m.name!r} diverged or is not finite")
    if config.starts == 1 and (config.workers > 1 or config.scheduler):
        warnings_.append("workers/scheduler only run independent starts: set starts > 1 to use them "
                         "(a single run is already parallel in the compiled kernels)")
    if best.pol is not None and not best.pol.success:
        warnings_.append(f"least-squares polish did not converge: {best.pol.message}")
    if unc is not None and unc.undetermined:
        warnings_.append(f"the data do not determine {', '.join(unc.undetermined)} (standard error above half the "
                         f"value or a near-null direction of the Jacobian): add experiments that excite them")
    if config.checks:
        warnings_.extend(check_excitation(train_e))
    if config.protocol == "free-run" and not s.x0_free:
        hot = [e.name for e in train_e if float(np.max(np.abs(e.beta))) > 2.6]
        if hot:
            warnings_.append(f"training experiments {hot} pass near the upright (|beta| > 2.6 rad): free-run output "
                             f"error is extremely sensitive there; consider estimate_x0, curriculum or multiple-shooting")
    return warnings_


def _gentlest(exps: Sequence[Experiment], n: int | None = None) -> tuple[list[int], NDArray[np.float64]]:
    """Indices of the ``n`` records with the smallest largest |beta| (default: half, rounded up), and
    every record's largest |beta|."""
    maxb = np.array([float(np.max(np.abs(e.beta))) for e in exps])
    n_g = min(max(n or int(math.ceil(len(exps) / 2)), 1), len(exps))
    return [int(i) for i in np.argsort(maxb, kind="stable")[:n_g]], maxb


def _gentle_first(struct: ModelStructure, data: PreparedData, train_e: Sequence[Experiment],
                  config: IdentificationConfig, seed: int, kw: Mapping[str, Any], x0_free: Sequence[str],
                  obj: Objective, pobj: Objective, progress: ProgressFn | None) -> _StartOut | None:
    """One more start for records that may begin mid-motion: the gentlest half alone, then all from there.

    A swing-up cut mid-motion misleads the search most (its pendulum's path hangs on the unknown
    history); the gentle records, identified alone with their states estimated, give parameters near
    the truth, and a states-first polish of every record from them keeps them there. Random truths cut
    0.7-2 s into the run: the three of 20 the main start missed (costs 3-80000x the floor) were all
    within the targets this way. ``opt`` of the returned start is the gentle subset's search.
    """
    gentle, _ = _gentlest(train_e)
    sub = data.subset(gentle)
    gobj = Objective(struct, sub, **kw)  # type: ignore[arg-type]
    gpobj = Objective(struct, sub, **{**kw, "x0_free": tuple(x0_free)})  # type: ignore[arg-type]
    rs = int(np.random.SeedSequence([seed, 7901]).generate_state(1)[0])
    st = _run_start(gobj, config, rs, 1, progress, "gentle records first", None, gpobj, True)
    if st.pol is None or not np.isfinite(st.pol.fun):
        return None
    p_g = gpobj.split(st.pol.x)[0][0]
    t0 = time.perf_counter()
    obj.nsets = pobj.nsets = 0
    pol = _staged_polish(obj, pobj, obj.join(p_g), config.polish_max_nfev, states_first=True)
    return _StartOut(rs, st.opt, pol, st.nsets + pol.evaluations, st.t_opt, st.t_pol + time.perf_counter() - t0,
                     "gentle records first")


def _auto_states(config: IdentificationConfig, exps: Sequence[Experiment], auto: bool) -> tuple[str, ...]:
    """The first-sample states to estimate: all (``estimate_x0: true``, or auto with a record that
    does not start at rest), the angles alone (auto, every record at rest but a noisy lead-in: its mean
    angles are known to ``sigma / sqrt(n)``, and a fixed one biased the estimates by several standard
    errors), or none (auto on still, noise-free lead-ins: their angles are exact)."""
    if config.estimate_x0 is True or (auto and needs_estimate(exps)):
        return config.free_states
    if auto and any(np.ptp(e.theta[:REST_SAMPLES]) > 0 or np.ptp(e.beta[:REST_SAMPLES]) > 0 for e in exps):
        return tuple(s for s in ("theta", "beta") if s in config.free_states)
    return ()


def _uncertainty(fobj: Objective, v_fin: NDArray[np.float64], struct: ModelStructure, data: PreparedData,
                 config: IdentificationConfig, seed: int, x0_fin: NDArray[np.float64] | None,
                 p_fin: NDArray[np.float64], kw: Mapping[str, Any], x0_free: Sequence[str]) -> Uncertainty:
    """Jacobian (and, when asked, bootstrap) uncertainty of the final estimate."""
    fobj.nsets = 0
    r, J = jacobian(fobj, v_fin)
    m = r.size // 2
    channel = np.repeat(np.array([0, 1], dtype=np.int64), m)
    names = tuple(struct.param_names)
    d = 0 if fobj.p_fixed is not None else fobj.d
    unc = _unc.from_jacobian(J, r, channel, names, np.asarray(p_fin), d)
    if config.uncertainty != "bootstrap":
        return unc
    rng = np.random.default_rng(np.random.SeedSequence([seed, 104729]))
    E = data.n_experiments
    samples = []
    for _ in range(config.bootstrap_samples):
        idx = [int(i) for i in rng.integers(0, E, E)]
        bobj = Objective(struct, data.subset(idx), **{**kw, "x0_free": tuple(x0_free)})  # type: ignore[arg-type]
        v0 = bobj.join(p_fin, None if x0_fin is None else x0_fin[0][idx])
        pr = polish(bobj, v0, max_nfev=max(20, config.polish_max_nfev // 3), horizons=())
        samples.append(bobj.split(pr.x)[0][0])
        fobj.nsets += bobj.nsets
    return _unc.from_samples(np.array(samples), names, np.asarray(p_fin), unc)
