"""The physical real-data structure (:class:`PhysicalStructure`, a member of the structure family
:class:`furuta_model.family.Structure`, stepped by the explicit scheme of :mod:`furuta_model._kernels_real`)
and what every protocol over it shares (``_Physical``): the free names of the protocol's subsystem,
bounds, smoothing, start time and lead-in.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import registry as _registry
from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment
from ..family import Structure
from ..metrics import transient_samples
from ..params import FurutaParams
from .lead_in import _LEAD_IN_TERMS, _check_lead_in, lead_in_applied, lead_in_means, lead_in_unquiet
from .parameters import (ALL_EFFECTS, BASE_NAMES, DEFAULT_BOUNDS, EFFECT_PARAMS, NEUTRAL, NOMINAL, PEND_NAMES,
                         PHYS_NAMES, SERVO_NAMES)
from .signals import RealSignals, Smoothing, _experiments, real_signals

#: Start value of the input delay, s (two samples at 500 Hz), when the ``input_delay`` effect is on.
DEFAULT_DELAY: float = 0.004


class PhysicalStructure(Structure):
    """The physical structure: the vector :data:`PHYS_NAMES` with the effects ``effects`` switched on.

    Its free parameters are the base ``a, b, gl, d`` and the parameter of every switched-on effect
    (in :data:`PHYS_NAMES` order); every other entry stays at its value (the effect's neutral value,
    or ``fixed``). Start values: :data:`NOMINAL` (physics, not a fit), ``fixed`` where given, the
    input delay at ``delay``. Stepped by the explicit scheme (``scheme = "explicit"``).

    Parameters
    ----------
    bounds : mapping name -> (lo, hi), optional
        Overrides of :data:`DEFAULT_BOUNDS` (``alpha`` and ``k``, the paper's, are ignored).
    effects : sequence of str, optional
        Effects of :data:`EFFECT_PARAMS` switched on (default :data:`ALL_EFFECTS`, the built-in ones),
        in the order results list them. One registered with its term as an expression
        (``registry.Physical(kernel=...)``) appends its parameter to the vector (:attr:`names`) and runs
        in the kernels compiled with its term (:attr:`kernels`).
    fixed : mapping, optional
        Values of parameters: the start value of a free one, the held value of one switched off.
    delay : float, optional
        Start value of the input delay in s (default :data:`DEFAULT_DELAY`; the ``input_delay`` effect).

    Examples
    --------
    >>> s = PhysicalStructure(effects=["input_delay"])
    >>> s.param_names, s.scheme
    (('a', 'b', 'delay', 'gl', 'd'), 'explicit')
    """

    scheme = "explicit"

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, effects: Sequence[str] | None = None,
                 fixed: Mapping[str, float] | None = None, delay: float | None = None) -> None:
        delay = DEFAULT_DELAY if delay is None else delay
        effects = ALL_EFFECTS if effects is None else tuple(effects)
        unknown = [e for e in effects if e not in EFFECT_PARAMS]
        if unknown:
            raise ConfigError(f"unknown effects {unknown} for the physical structure; known {list(EFFECT_PARAMS)}")
        self._effects: tuple[str, ...] = effects
        # registrations with a term expression that are switched on: kept (a spawned worker compiles the
        # same kernels without the registration), arm terms first (runtime_kernels.physical_layout)
        self._terms: tuple[Any, ...] = _registry.physical_layout(effects)
        #: The kernels' whole vector: :data:`PHYS_NAMES`, then the switched-on expression terms' parameters.
        self.names: tuple[str, ...] = PHYS_NAMES + tuple(s.param for s in self._terms)
        #: The arm's and the pendulum's vectors of the per-subsystem shooting (the same appended terms).
        self.servo_names: tuple[str, ...] = SERVO_NAMES + tuple(s.param for s in self._terms if s.subsystem == "servo")
        self.pend_names: tuple[str, ...] = PEND_NAMES + tuple(s.param for s in self._terms if s.subsystem != "servo")
        on = set(BASE_NAMES) | {EFFECT_PARAMS[e] for e in effects if e in EFFECT_PARAMS}
        self._on = frozenset(on)
        names = self.names
        nominal = dict(NOMINAL)
        nominal.update({s.param: float(s.physical.nominal) for s in self._terms})
        vals = {n: (nominal[n] if n in on else NEUTRAL.get(n, 0.0)) for n in names}
        for k, v in (fixed or {}).items():
            if k not in names:
                raise ConfigError(f"fixed: unknown parameter {k!r}; known {list(names)}")
            vals[k] = float(v)
        self.param_names: tuple[str, ...] = tuple(n for n in names if n in on)
        b = {k: tuple(map(float, v)) for k, v in DEFAULT_BOUNDS.items() if k in PHYS_NAMES}
        b.update({s.param: tuple(map(float, s.physical_bounds)) for s in self._terms})
        for k, v in (bounds or {}).items():
            if k not in names:
                if k in ("alpha", "k"):
                    continue  # paper-only parameters: not part of this structure
                raise ConfigError(f"bounds: unknown parameter {k!r}; known {list(names)}")
            v = tuple(float(t) for t in v)
            if len(v) != 2 or not v[0] < v[1]:
                raise ConfigError(f"bounds.{k} must be [lower, upper] with lower < upper, got {list(v)}")
            b[k] = v  # type: ignore[assignment]
        self._bounds_of: dict[str, tuple[float, float]] = b  # type: ignore[assignment]
        self.bounds: NDArray[np.float64] = self.bounds_for(self.param_names)
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not 0 <= delay <= 0.1:
            raise InvalidInputError(f"delay must be a start value in s within [0, 0.1], got {delay!r}")
        if "input_delay" in effects and "delay" not in (fixed or {}):
            vals["delay"] = float(delay)
        #: Every entry of :data:`PHYS_NAMES` (in that order): start values of the free ones, the held
        #: values of the others.
        self.values: dict[str, float] = vals
        self.name: str = "physical"

    def __repr__(self) -> str:
        return f"PhysicalStructure(effects={list(self._effects)!r})"

    @property
    def identifiers(self) -> tuple[str, ...]:
        return self._effects

    @property
    def kernels(self) -> Any:
        """The compiled kernels of this structure: :mod:`furuta_model._kernels_real`, or its source
        compiled with the switched-on expression terms (:func:`furuta_model.runtime_kernels.physical_kernels`)."""
        if not self._terms:
            from .. import _kernels_real

            return _kernels_real
        from .. import runtime_kernels

        return runtime_kernels.physical_kernels(self._terms)

    def is_free(self, name: str) -> bool:
        """Whether parameter ``name`` is searched (a base parameter or a switched-on effect's)."""
        return name in self._on

    def bounds_for(self, names: Sequence[str]) -> NDArray[np.float64]:
        """Search bounds ``(len(names), 2)`` of parameters ``names`` (any of :data:`PHYS_NAMES`)."""
        return np.array([self._bounds_of[n] for n in names], dtype=np.float64)

    def start_values(self) -> dict[str, float]:
        return dict(self.values)

    def with_values(self, values: Mapping[str, float]) -> "PhysicalStructure":
        """A copy whose entries ``values`` (of :data:`PHYS_NAMES`) are replaced (free or held)."""
        import copy

        bad = [k for k in values if k not in self.names]
        if bad:
            raise InvalidInputError(f"with_values: unknown parameters {bad}; known {list(self.names)}")
        new = copy.copy(self)
        new.values = dict(self.values)
        for k, v in values.items():
            new.values[k] = float(v)
        return new

    def full_vector(self, x: ArrayLike, names: Sequence[str] | None = None) -> NDArray[np.float64]:
        """The whole :data:`PHYS_NAMES` vector for the values ``x`` of parameters ``names`` (default
        :attr:`param_names`)."""
        names = self.param_names if names is None else tuple(names)
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.size != len(names):
            raise InvalidInputError(f"x must have {len(names)} entries {names}, got {x.size}")
        v = dict(self.values)
        v.update(zip(names, map(float, x)))
        return np.array([v[n] for n in self.names])

    def base_params(self, x: ArrayLike, names: Sequence[str] | None = None) -> FurutaParams:
        """The paper's six: alpha = 1 (integer order), a, b, gl, d, and k = 0 (the coupling is k_acc)."""
        f = dict(zip(self.names, self.full_vector(x, names)))
        return FurutaParams(alpha=1.0, a=min(f["a"], -1e-9), b=max(f["b"], 1e-9), gl=max(f["gl"], 1e-9),
                            d=max(f["d"], 0.0), k=0.0)


class _Physical:
    """What every protocol over a :class:`PhysicalStructure` shares: the free names of its subsystem
    (``_full``: the structure's parameters in that vector, in its order), bounds, smoothing, start
    time and lead-in. ``structure`` holds the parameters; the protocol reads them from it."""

    _full: tuple[str, ...] = PHYS_NAMES
    #: Which vector of the structure the protocol's kernels take: ``"names"`` (the whole),
    #: ``"servo_names"`` or ``"pend_names"`` (the per-subsystem shooting).
    _part: str = "names"
    protocol: str = ""
    #: How the protocol's start state is obtained: not a record's first-sample state (``x0`` of
    #: :meth:`cost` / ``predict``, which :func:`furuta_model.identification.identify` estimates for the
    #: free run and multiple shooting), but the measured state at its start sample (closed loop) or at
    #: every window (multiple shooting); ``identify`` then fits it without nuisance states and scores
    #: it from :attr:`start_time` (:mod:`furuta_model.identification.measured`).
    first_sample_state: bool = False
    #: The outputs its predictions are scored on (the per-subsystem shooting predicts one, driven by
    #: the measured other).
    predicts: tuple[str, ...] = ("theta", "beta")

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None, effects: Sequence[str] | None,
                 fixed: Mapping[str, float] | None, delay: float | None, smoothing: Smoothing | Mapping[str, Any] | None,
                 start_time: float, lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = (),
                 structure: PhysicalStructure | None = None) -> None:
        if structure is None:
            structure = PhysicalStructure(bounds, effects=effects, fixed=fixed, delay=delay)
        elif not isinstance(structure, PhysicalStructure):
            raise InvalidInputError(
                f"{type(self).__name__} steps the explicit scheme of the physical structure; got "
                f"{type(structure).__name__} (scheme {getattr(structure, 'scheme', '?')!r}): give a PhysicalStructure")
        elif bounds is not None or effects is not None or fixed is not None or delay is not None:
            raise InvalidInputError(f"{type(self).__name__}: give either structure or bounds/effects/fixed/delay "
                                    f"(the structure holds them)")
        self._use(structure)
        self.smoothing = smoothing if isinstance(smoothing, Smoothing) else Smoothing.from_mapping(smoothing)
        if not (math.isfinite(start_time) and start_time >= 0):
            raise InvalidInputError(f"start_time must be >= 0 s, got {start_time}")
        self.start_time = float(start_time)
        self.lead_in, self.lead_in_estimate = _check_lead_in(lead_in, lead_in_estimate, self.start_time)
        self._cache: dict[int, Any] = {}

    def _use(self, structure: PhysicalStructure) -> None:
        """Work on ``structure``: its effects, and its free parameters that lie in ``_full``."""
        self.structure = structure
        self._full = getattr(structure, self._part)
        self.effects = structure.identifiers
        self.param_names: tuple[str, ...] = tuple(n for n in self._full if structure.is_free(n))
        self.bounds = structure.bounds_for(self.param_names)

    @property
    def _kr(self) -> Any:
        """The structure's compiled kernels (:attr:`PhysicalStructure.kernels`)."""
        return self.structure.kernels

    @property
    def _vals(self) -> dict[str, float]:
        """Every entry of :data:`PHYS_NAMES`: the structure's values (read only: change the structure)."""
        return self.structure.values

    # -- parameters
    def full_vector(self, x: ArrayLike) -> NDArray[np.float64]:
        """The whole :data:`PHYS_NAMES` vector for a free-parameter vector ``x``."""
        return self.structure.full_vector(x, self.param_names)

    def _expand(self, X: ArrayLike, names: tuple[str, ...]) -> NDArray[np.float64]:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.ndim != 2 or X.shape[1] != len(self.param_names):
            raise InvalidInputError(f"X must have shape (n, {len(self.param_names)}) in order {self.param_names}, "
                                    f"got {X.shape}")
        base = np.array([self._vals[n] for n in names])
        P = np.tile(base, (X.shape[0], 1))
        for j, n in enumerate(self.param_names):
            P[:, names.index(n)] = X[:, j]
        return np.ascontiguousarray(P)

    def x_init(self, values: Mapping[str, float] | None = None) -> NDArray[np.float64]:
        """A start vector: ``values`` where given, else the nominal values, clipped into the bounds."""
        v = dict(self._vals)
        v.update(values or {})
        x = np.array([v[n] for n in self.param_names])
        return np.clip(x, self.bounds[:, 0], self.bounds[:, 1])

    def to_dict(self, x: NDArray[np.float64]) -> dict[str, float]:
        """Named free-parameter values."""
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.size != len(self.param_names):
            raise InvalidInputError(f"x must have {len(self.param_names)} entries {self.param_names}, got {x.size}")
        return {n: float(v) for n, v in zip(self.param_names, x)}

    def base_params(self, x: NDArray[np.float64]) -> FurutaParams:
        """The paper's six: alpha = 1 (integer order), a, b, gl, d, and k = 0 (the coupling is k_acc)."""
        return self.structure.base_params(x, self.param_names)

    def describe(self) -> dict[str, Any]:
        """What a result records about the structure and protocol."""
        return {"name": self.name, "protocol": self.protocol, "param_names": list(self.param_names),
                "effects": list(self.effects),
                "fixed": {n: v for n, v in self._vals.items() if n not in self.param_names},
                "bounds": {n: list(map(float, b)) for n, b in zip(self.param_names, self.bounds)},
                "smoothing": vars(self.smoothing) | {}, "start_time": self.start_time,
                "lead_in": None if self.lead_in is None else list(self.lead_in),
                "lead_in_estimate": list(self.lead_in_estimate),
                **({"per_run_from_lead_in": (
                    f"each run's own means over {self.lead_in[0]:g}-{self.lead_in[1]:g} s, before the "  # type: ignore[index]
                    f"scored window: " + "; ".join(_LEAD_IN_TERMS[n] for n in self.lead_in_estimate))}
                   if self.lead_in_estimate else {})}

    def lead_in_values(self, exp: Experiment) -> tuple[float, float, float]:
        """The run's lead-in means (:func:`lead_in_means`), cached."""
        key = ("lead", id(exp))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        bad = lead_in_unquiet(exp, self.lead_in)  # type: ignore[arg-type]
        if bad is not None:
            raise InvalidInputError(bad)
        v = lead_in_means(exp, self.lead_in)  # type: ignore[arg-type]
        self._cache[key] = (exp, v)  # type: ignore[index]
        return v

    def run_params(self, P: NDArray[np.float64], exp: Experiment, names: tuple[str, ...] | None = None
                   ) -> NDArray[np.float64]:
        """Parameter vectors ``(n, len(names))`` for one run (``names``: default the structure's whole
        vector): ``P`` with the run's lead-in estimates added (``lead_in_estimate``); ``P`` itself when
        there are none."""
        if not self.lead_in_estimate:
            return P
        names = self.structure.names if names is None else names
        Q, _ = lead_in_applied(P, names, self.lead_in_estimate, self.lead_in_values(exp))
        return np.ascontiguousarray(Q)

    def _signals(self, exp: Experiment) -> RealSignals:
        key = id(exp)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is exp:
            return hit[1]
        s = real_signals(exp, self.smoothing)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = (exp, s)
        return s

    def _k0(self, exp: Experiment) -> int:
        k0 = transient_samples(exp.ts, self.start_time)
        if k0 >= exp.n - 2:
            raise InvalidInputError(f"experiment {exp.name!r} ({exp.n} samples) is shorter than start_time "
                                    f"{self.start_time} s")
        return k0

    def residuals(self, x: ArrayLike, data: Any) -> NDArray[np.float64]:
        """Weighted prediction errors over the counted samples of every experiment (for least squares)."""
        parts = []
        for e, exp in enumerate(_experiments(data)):
            parts.append(self._residual_one(np.asarray(x, dtype=np.float64), exp, e, data))
        return np.concatenate(parts)
