"""Configuration of the identification pipeline (:class:`IdentificationConfig`, :func:`load_config`)
and the option lists it checks against (:data:`OPTIMIZERS`, :data:`PROTOCOLS`, :data:`STATE_NAMES`, ...).
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np

from ..errors import ConfigError, InvalidInputError
from ..params import DEFAULT_MEMORY, parse_memory


OPTIMIZERS: tuple[str, ...] = ("fogwo", "fogwo-literal", "gwo", "de", "none")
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
ProgressFn = Callable[[str, int, int, float], None]



def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)



@dataclass(frozen=True)
class IdentificationConfig:
    """Everything that determines an identification run; recorded in full in every result.

    Attributes
    ----------
    optimizer : {"fogwo", "fogwo-literal", "gwo", "de", "none"}
        Global search: FOGWO (translation-invariant reading, default), FOGWO as printed, classical
        GWO, scipy's ``differential_evolution`` (same population and iterations), or none (the
        least-squares fit from the structure's start values, or ``identify``'s ``x_init``).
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
