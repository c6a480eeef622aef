"""Composable effect terms: physics the paper's model leaves out, switchable one by one.

Every effect adds exactly one parameter to the paper's six and has a *neutral* value at which it is
switched off; with every effect neutral the augmented model is exactly the paper's model (the
reference discretisation of :mod:`furuta_model.hybrid`; :class:`EffectStructure` with no effect on is
the paper's structure and runs the paper's own kernels). One compiled kernel
(:mod:`furuta_model._kernels_ext`, over the one GL step ``_kernels.gl_step``) simulates the base model
plus any subset of effects from one extended parameter vector of fixed layout (length :data:`N_FULL`): indices 0-5 are
``alpha, a, b, gl, d, k`` (:data:`furuta_model.params.PARAM_NAMES`), then one entry per effect the
kernel has a term for (``_kernels_ext.PARAM_INDEX``; its module docstring tables index, unit, term
and neutral value).

The effects themselves (name, parameter, unit, bounds, neutral value, term) are registered once, in
:mod:`furuta_model.registry`; :data:`EFFECTS` is that registry's free-run view (layout order). An
effect registered with a kernel expression (``FreeRun.kernel``) adds an entry after :data:`N_FULL`
(:func:`width`, :func:`neutral_vector`) and runs in kernels compiled from the registrations
(:mod:`furuta_model.runtime_kernels`); one registered without is listed here but refused by
:func:`full_vector` and :class:`EffectStructure` with a clear error.

The smoothed sign is ``sg(x) = x / sqrt(x^2 + eps^2)`` with fixed (not identified) ``eps = EPS_ARM =
EPS_PEND = 0.05 rad/s``. The input chain runs delay, offset, saturation, dead zone, in that order.
``arm_acceleration_coupling`` sits beside the paper's ``k omega cos(beta)`` by default;
``EffectStructure(..., replace_coupling=True)`` removes ``k`` (fixed at 0), the Lagrangian form.
Initial states are in measured units (``beta0`` includes ``beta_off``).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels
from . import _kernels_ext as _kx
from . import registry as _registry
from .errors import InvalidInputError
from .family import Structure
from .initial_state import pre_sample_state, pre_sample_states
from .hybrid import DEFAULT_MEMORY, DEFAULT_TS, Trajectory, _check_ts, _check_u, _check_x0, _memory_int, simulate
from .params import BOUNDS, PAPER_PARAMS, PARAM_NAMES, FurutaParams, ParamsLike, as_params, check_physical
from .registry import Effect

N_FULL: int = _kx.N_FULL
EPS_ARM: float = _kx.EPS_ARM
EPS_PEND: float = _kx.EPS_PEND


#: The effect library by identifier (in layout order): the free-run view of :mod:`furuta_model.registry`
#: (the same dict object, updated in place by :func:`furuta_model.registry.register`).
EFFECTS: dict[str, Effect] = _registry.EFFECTS

#: Names of all extended-vector entries, in layout order.
FULL_NAMES: tuple[str, ...] = tuple(PARAM_NAMES) + tuple(sorted(_kx.PARAM_INDEX, key=_kx.PARAM_INDEX.__getitem__))

#: Neutral extended vector's effect part (index 6..N_FULL-1); base part is filled by the caller.
NEUTRAL: NDArray[np.float64] = np.zeros(N_FULL)
for _e in EFFECTS.values():
    if _e.index is not None and _e.index < N_FULL:  # the registered expressions' follow (neutral_vector)
        NEUTRAL[_e.index] = _e.neutral
del _e


def width() -> int:
    """Length of the extended vector now: :data:`N_FULL` plus one entry per effect registered with a
    kernel expression (:func:`furuta_model.registry.runtime_terms`)."""
    return N_FULL + len(_registry.runtime_terms())


def neutral_vector() -> NDArray[np.float64]:
    """The neutral extended vector of :func:`width` entries (the base part 0, filled by the caller)."""
    p = np.zeros(width())
    p[:N_FULL] = NEUTRAL
    for s, i in zip(_registry.runtime_terms(), range(N_FULL, p.size)):
        p[i] = s.neutral
    return p


def _kernels_of(p: NDArray[np.float64]) -> Any:
    """The augmented kernels that run the extended vector ``p``: ``_kernels_ext`` unless a term registered
    with an expression is switched on in it (:mod:`furuta_model.runtime_kernels`)."""
    if p.size == N_FULL:
        return _kx
    from . import runtime_kernels

    if p.size != width():
        raise InvalidInputError(f"extended parameter vector has {p.size} entries; the registry's layout now has "
                                f"{width()} (built before a registration changed it?)")
    terms = _registry.runtime_terms()
    if all(p[N_FULL + i] == s.neutral for i, s in enumerate(terms)):
        return _kx
    return runtime_kernels.kernels(terms)


def get_effect(identifier: str) -> Effect:
    """Look up an effect by identifier (or by its parameter name); clear error if unknown."""
    if identifier in EFFECTS:
        return EFFECTS[identifier]
    for e in EFFECTS.values():
        if e.param == identifier:
            return e
    raise InvalidInputError(f"unknown effect {identifier!r}; known: {sorted(EFFECTS)}")


def kernel_effect(identifier: str) -> Effect:
    """:func:`get_effect`, refusing an effect the compiled free-run kernel has no term for.

    Raises
    ------
    InvalidInputError
        Unknown effect, or one registered at runtime without a term in ``_kernels_ext`` (the message
        says where the term goes).
    """
    e = get_effect(identifier)
    if e.index is None:
        raise InvalidInputError(
            f"effect {e.identifier!r} is registered for the free run but without a term the compiled kernel can "
            f"compute for its parameter {e.param!r}: register it with FreeRun(..., kernel='<expression>') "
            f"(furuta_model.runtime_kernels; docs/architecture.md, 'How to add an effect')")
    return e


def full_vector(base_params: ParamsLike | ArrayLike, effect_params: Mapping[str, float] | None = None,
                *, replace_coupling: bool = False) -> NDArray[np.float64]:
    """Build the extended parameter vector.

    Parameters
    ----------
    base_params : FurutaParams, mapping or array of 6
        ``alpha, a, b, gl, d, k``.
    effect_params : mapping, optional
        ``{effect identifier or parameter name: value}``; effects not given stay neutral (off).
    replace_coupling : bool
        Set the paper's ``k`` to 0 (the coupling is then only ``k_acc theta_ddot cos(beta)``).

    Returns
    -------
    ndarray, shape (width(),)
        :data:`N_FULL` entries, plus one per effect registered with a kernel expression.
    """
    if isinstance(base_params, (FurutaParams, Mapping)):
        b = as_params(base_params).to_array()  # type: ignore[arg-type]
    else:
        b = np.asarray(base_params, dtype=np.float64).ravel()
        if b.shape != (6,):
            raise InvalidInputError(f"base_params must have 6 entries {PARAM_NAMES}, got shape {b.shape}")
    p = neutral_vector()
    p[:6] = b
    if replace_coupling:
        p[5] = 0.0
    for key, v in (effect_params or {}).items():
        e = kernel_effect(key)
        v = float(v)
        if math.isnan(v):
            raise InvalidInputError(f"effect parameter {key!r} is NaN")
        p[e.index] = v
    return p


def check_effect_params(p: NDArray[np.float64]) -> None:
    """Raise :class:`InvalidInputError` naming the first entry of an extended vector out of range."""
    check_physical(p[:6])
    for e in EFFECTS.values():
        if e.index is None or e.index >= p.size:
            continue
        v = p[e.index]
        if e.identifier == "voltage_saturation":
            if not v > 0:
                raise InvalidInputError(f"{e.param} ({e.identifier}) must be > 0 V (inf = off), got {v}")
            continue
        if not math.isfinite(v):
            raise InvalidInputError(f"{e.param} ({e.identifier}) must be finite, got {v}")
        if e.bounds[0] >= 0 and v < 0:
            raise InvalidInputError(f"{e.param} ({e.identifier}) must be >= 0 {e.unit}, got {v}")


def simulate_full(p: ArrayLike, u: ArrayLike, *, ts: float = DEFAULT_TS, memory: int | None = DEFAULT_MEMORY,
                  x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> Trajectory:
    """Simulate the augmented model from an extended vector ``p`` (shape ``(N_FULL,)`` or ``(width(),)``)."""
    pp = np.ascontiguousarray(p, dtype=np.float64)
    if pp.ndim != 1 or pp.size not in (N_FULL, width()):
        raise InvalidInputError(f"extended parameter vector must have {N_FULL} entries {FULL_NAMES} (plus one per "
                                f"effect registered with a kernel expression: {width()}), got {pp.shape}")
    kx = _kernels_of(pp)
    check_effect_params(pp)
    uu = _check_u(u)
    ts = _check_ts(ts)
    m = _memory_int(memory)
    th0, w0, b0, bd0 = _check_x0(x0)
    n = uu.size
    theta, omega, beta, betad = (np.empty(n) for _ in range(4))
    ok = kx.simulate_ext_into(pp, uu, n, ts, m, th0, w0, b0, bd0, theta, omega, beta, betad)
    return Trajectory(np.arange(n) * ts, uu, theta, omega, beta, betad, ts, memory, not ok)


def simulate_with_effects(base_params: ParamsLike, effect_params: Mapping[str, float] | None, u: ArrayLike, *,
                          ts: float = DEFAULT_TS, memory: int | None = DEFAULT_MEMORY,
                          x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                          replace_coupling: bool = False) -> Trajectory:
    """Simulate the paper's model plus effects (for the simulator node and for planted-truth data).

    Parameters
    ----------
    base_params : FurutaParams or mapping
        The six base parameters.
    effect_params : mapping or None
        ``{identifier or parameter name: value}``, e.g. ``{"arm_coulomb_friction": 0.1}`` (V);
        missing effects are off. Units as in the module table.
    u : array_like, shape (N,)
        Commanded voltage, V.
    ts, memory, x0
        As in :func:`furuta_model.simulate`; ``x0[2]`` is the *measured* pendulum angle.
    replace_coupling : bool
        Drop the paper's ``k omega cos(beta)``.

    Returns
    -------
    Trajectory
        ``beta`` is the measured angle (includes ``beta_sensor_offset``).

    Examples
    --------
    >>> from furuta_model import PAPER_PARAMS
    >>> tr = simulate_with_effects(PAPER_PARAMS, {"input_dead_zone": 0.2}, [0.1] * 100)
    >>> float(abs(tr.omega).max())
    0.0
    """
    return simulate_full(full_vector(base_params, effect_params, replace_coupling=replace_coupling), u,
                         ts=ts, memory=memory, x0=x0)


def _data_field(data: Any, *names: str) -> Any:
    for n in names:
        if hasattr(data, n):
            return getattr(data, n)
    raise InvalidInputError(f"prepared data lacks field {names[0]!r} (got {type(data).__name__})")


class EffectStructure(Structure):
    """The paper's model plus a set of effects, as a model structure for identification: the member
    of the structure family (:class:`furuta_model.family.Structure`) stepped by the GL scheme.

    Implements the ``ModelStructure`` protocol of :mod:`furuta_model.structure`: ``name``,
    ``param_names``, ``bounds`` ``(d, 2)``, ``cost(X, data, x0=None) -> (n, E)`` (inf for invalid or
    diverged), ``predict(x, exp, x0=None) -> Trajectory``, ``to_dict(x)``, ``base_params(x)``.

    The reduced vector ``x`` is ``[alpha, a, b, gl, d, (k), <one parameter per effect, in the order
    given>]``; ``k`` is absent when ``replace_coupling`` is True.

    With no effect switched on and the paper's coupling (:attr:`is_paper`) the structure is the paper's
    model (:class:`furuta_model.structure.PaperStructure` is that member, with the paper's own
    multiple shooting): its costs and trajectories then come from the paper's kernels
    (``_kernels.batch_cost``, ``batch_simulate``, :func:`furuta_model.simulate`), which step the same
    GL step with every effect term compiled away; otherwise from the augmented kernels
    (``_kernels_ext``). Both step ``_kernels.gl_step``, and the neutral augmented run computes the
    same arithmetic, so the choice only changes the speed.

    Parameters
    ----------
    effects : sequence of str
        Effect identifiers (see :data:`EFFECTS`).
    replace_coupling : bool
        Remove the paper's ``k omega cos(beta)`` (k fixed at 0); sensible with
        ``arm_acceleration_coupling``.
    bounds : mapping, optional
        Overrides ``{parameter name: (lo, hi)}`` for base or effect parameters.

    Examples
    --------
    >>> s = EffectStructure(["arm_coulomb_friction"])
    >>> s.param_names
    ('alpha', 'a', 'b', 'gl', 'd', 'k', 'c_arm')
    """

    scheme = "gl"

    def __init__(self, effects: Sequence[str] = (), replace_coupling: bool = False,
                 bounds: Mapping[str, tuple[float, float]] | None = None) -> None:
        effs = [kernel_effect(e) for e in effects]
        ids = [e.identifier for e in effs]
        if len(set(ids)) != len(ids):
            raise InvalidInputError(f"effects listed twice: {ids}")
        self.effects: tuple[Effect, ...] = tuple(effs)
        self.replace_coupling = bool(replace_coupling)
        base_names = [n for n in PARAM_NAMES if not (self.replace_coupling and n == "k")]
        self.param_names: tuple[str, ...] = tuple(base_names) + tuple(e.param for e in effs)
        b = {n: BOUNDS[n] for n in base_names}
        b.update({e.param: e.bounds for e in effs})
        if bounds:
            for key, v in bounds.items():
                name = key if key in b else (get_effect(key).param if key in EFFECTS else key)
                if name not in b:
                    continue  # bounds of parameters this structure does not have are ignored
                lo, hi = float(v[0]), float(v[1])
                if not lo < hi:
                    raise InvalidInputError(f"bounds[{key!r}]: lower {lo} must be below upper {hi}")
                b[name] = (lo, hi)
        self.bounds: NDArray[np.float64] = np.array([b[n] for n in self.param_names], dtype=np.float64)
        #: the layout and kernels it runs: the registry's now (effects registered with a kernel expression
        #: add entries after N_FULL and run in kernels compiled from the registrations, runtime_kernels)
        self._neutral = neutral_vector()
        # the registered expressions it runs, kept with it: a process pool's spawned worker compiles the
        # same kernels from them without the registration (runtime_kernels.kernels)
        self._terms = _registry.runtime_terms() if any(e.index >= N_FULL for e in effs) else ()  # type: ignore[operator]
        self._idx = np.array([PARAM_NAMES.index(n) for n in base_names] + [e.index for e in effs], dtype=np.int64)
        tag = "+".join(ids) if ids else "paper"
        self.name: str = ("paper" if not ids else "paper+" + tag) + ("[no k]" if self.replace_coupling else "")
        #: every effect neutral and the paper's coupling: the paper's model, run by its own kernels
        self.is_paper: bool = not effs and not self.replace_coupling

    @property
    def _kx(self) -> Any:
        """The augmented kernels it runs (a property: a structure is pickled for process pools)."""
        if not self._terms:
            return _kx
        from . import runtime_kernels

        return runtime_kernels.kernels(self._terms)

    def __repr__(self) -> str:
        return (f"EffectStructure({[e.identifier for e in self.effects]!r}, "
                f"replace_coupling={self.replace_coupling})")

    @property
    def identifiers(self) -> tuple[str, ...]:
        return tuple(e.identifier for e in self.effects)

    @property
    def dim(self) -> int:
        return len(self.param_names)

    def expand(self, X: ArrayLike) -> NDArray[np.float64]:
        """Map reduced vectors ``(n, d)`` (or ``(d,)``) to extended vectors ``(n, width())``."""
        Xa = np.asarray(X, dtype=np.float64)
        one = Xa.ndim == 1
        Xa = np.atleast_2d(Xa)
        if Xa.shape[1] != self.dim:
            raise InvalidInputError(f"{self.name}: parameter vectors must have {self.dim} entries "
                                    f"{self.param_names}, got shape {Xa.shape}")
        P = np.empty((Xa.shape[0], self._neutral.size))
        P[:] = self._neutral
        P[:, :6] = 0.0
        P[:, self._idx] = Xa
        return P[0] if one else P

    def reduce(self, p: ArrayLike) -> NDArray[np.float64]:
        """Inverse of :meth:`expand` for one extended vector."""
        return np.asarray(p, dtype=np.float64)[self._idx].copy()

    def initial_guess(self, base_x: ArrayLike, effect_values: Mapping[str, float] | None = None) -> NDArray[np.float64]:
        """Reduced vector from 6 base parameters, effects at ``effect_values`` or a start inside bounds."""
        p = full_vector(np.asarray(base_x, dtype=np.float64)[:6], None, replace_coupling=self.replace_coupling)
        for e in self.effects:
            v = (effect_values or {}).get(e.identifier, (effect_values or {}).get(e.param, e.neutral))
            lo, hi = e.bounds
            if not math.isfinite(v):
                v = hi
            p[e.index] = min(max(v, lo), hi)
        return self.reduce(p)

    def start_values(self) -> dict[str, float]:
        """The paper's identified parameters (:data:`~furuta_model.params.PAPER_PARAMS`), every effect
        at its neutral value (a limit off at infinity: its upper bound): :meth:`initial_guess` of them."""
        return self.to_dict(self.initial_guess(PAPER_PARAMS.to_array()))

    def to_dict(self, x: ArrayLike) -> dict[str, float]:
        """``{parameter name: value}`` of a reduced vector (JSON friendly)."""
        xa = np.asarray(x, dtype=np.float64).ravel()
        return {n: float(v) for n, v in zip(self.param_names, xa)}

    def effect_params(self, x: ArrayLike) -> dict[str, float]:
        """``{effect identifier: value}`` of a reduced vector."""
        d = self.to_dict(x)
        return {e.identifier: d[e.param] for e in self.effects}

    def base_params(self, x: ArrayLike) -> FurutaParams:
        """The six base parameters of a reduced vector (k = 0 when the coupling is replaced)."""
        return FurutaParams.from_array(self.expand(x)[:6])

    def _kernel_sets(self, X: ArrayLike) -> NDArray[np.float64]:
        """The parameter sets as the kernels take them: ``(n, 6)`` for the paper's kernels (:attr:`is_paper`,
        where the reduced vector is the base vector), else the extended ``(n, N_FULL)``; C-contiguous."""
        if not self.is_paper:
            return np.ascontiguousarray(self.expand(np.atleast_2d(X)))
        Xa = np.ascontiguousarray(np.atleast_2d(np.asarray(X, dtype=np.float64)))
        if Xa.ndim != 2 or Xa.shape[1] != 6:
            raise InvalidInputError(f"{self.name}: parameter vectors must have 6 entries {self.param_names}, "
                                    f"got shape {Xa.shape}")
        return Xa

    @property
    def accepts_above(self) -> bool:
        """Whether :meth:`cost`'s ``above`` can stop a set early: the paper's kernels only (with an
        effect switched on it is ignored, and the costs are exact)."""
        return self.is_paper and getattr(self, "horizon", None) is None

    def cost(self, X: ArrayLike, data: Any, x0: ArrayLike | None = None, *,
             above: float = np.inf) -> NDArray[np.float64]:
        """Eq. 13 cost per (parameter set, experiment) on prepared data; inf for invalid/diverged.

        ``above`` < inf (paper's structure only, :func:`furuta_model._kernels.batch_cost_above`): a set
        whose cost summed over the experiments is ``>= above`` may stop early and return partial
        costs instead, whose sum is ``>= above`` (a lower bound of its cost); the other rows are the
        same to the bit.

        ``data`` is a :class:`furuta_model.structure.PreparedData` (fields ``U, lengths, Yth, Ybe, X0,
        start, ts, memory`` and the weights); ``x0`` overrides its initial states: ``(E, 4)`` or
        ``(n, E, 4)``.
        """
        P = self._kernel_sets(X)
        U = np.ascontiguousarray(_data_field(data, "U"), dtype=np.float64)
        lengths = np.ascontiguousarray(_data_field(data, "lengths"), dtype=np.int64)
        n_e = U.shape[0]
        X0 = pre_sample_states(P, _pack_x0_any(_data_field(data, "X0") if x0 is None else x0, P.shape[0], n_e),
                               U[:, 0], float(_data_field(data, "ts")))
        w_t, w_b = _weights(data)
        start = np.asarray(_data_field(data, "start"), dtype=np.int64)
        if start.shape != (n_e,) or not start.flags.c_contiguous:
            start = np.broadcast_to(start, (n_e,)).copy()
        out = np.empty((P.shape[0], n_e))
        Yth = np.ascontiguousarray(_data_field(data, "Yth"), dtype=np.float64)
        Ybe = np.ascontiguousarray(_data_field(data, "Ybe"), dtype=np.float64)
        ts, m = float(_data_field(data, "ts")), _memory_int(_data_field(data, "memory"))
        if self.is_paper and above < np.inf:
            _kernels.batch_cost_above(P, U, lengths, X0, Yth, Ybe, start, ts, m, w_t, w_b, float(above), out)
        elif self.is_paper:
            _kernels.batch_cost(P, U, lengths, X0, Yth, Ybe, start, ts, m, w_t, w_b, out)
        else:
            self._kx.batch_cost_ext(P, U, lengths, X0, Yth, Ybe, start, ts, m, w_t, w_b, out)
        return out

    def simulate_batch(self, X: ArrayLike, U: NDArray[np.float64], lengths: NDArray[np.int64],
                       X0: ArrayLike | None, ts: float, memory: int | None) -> tuple[NDArray[np.float64], ...]:
        """Trajectories ``(theta, omega, beta, beta_dot)`` each ``(n, E, Nmax)``, NaN where invalid."""
        P = self._kernel_sets(X)
        n_e = U.shape[0]
        X0a = _pack_x0_any(X0, P.shape[0], n_e)
        shape = (P.shape[0], n_e, U.shape[1])
        out = [np.full(shape, np.nan) for _ in range(4)]
        run = _kernels.batch_simulate if self.is_paper else self._kx.batch_simulate_ext
        run(P, np.ascontiguousarray(U, dtype=np.float64),
            np.ascontiguousarray(lengths, dtype=np.int64), X0a, float(ts), _memory_int(memory), *out)
        return tuple(out)

    def trajectories(self, X: ArrayLike, data: Any,
                     x0: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predicted (measured-unit) theta and beta ``(n, E, Nmax)`` on prepared data, NaN-padded.

        The fast path of :class:`furuta_model.structure.SupportsTrajectories`.
        """
        P = self._kernel_sets(X)
        U = np.ascontiguousarray(_data_field(data, "U"), dtype=np.float64)
        lengths = np.ascontiguousarray(_data_field(data, "lengths"), dtype=np.int64)
        n_e = U.shape[0]
        X0a = pre_sample_states(P, _pack_x0_any(_data_field(data, "X0") if x0 is None else x0, P.shape[0], n_e),
                                U[:, 0], float(_data_field(data, "ts")))
        shape = (P.shape[0], n_e, U.shape[1])
        ts, m = float(_data_field(data, "ts")), _memory_int(_data_field(data, "memory"))
        if self.is_paper:
            def run(Xo: NDArray[np.float64], X0o: NDArray[np.float64], *out: NDArray[np.float64]) -> None:
                _kernels.batch_simulate(Xo, U, lengths, X0o, ts, m, *out)

            return paper_outputs(P, X0a, shape, run)
        th = np.full(shape, np.nan)
        be = np.full(shape, np.nan)
        self._kx.batch_outputs_ext(P, U, lengths, X0a, ts, m, th, be)
        return th, be

    def predict(self, x: ArrayLike, exp: Any, x0: Sequence[float] | None = None, *,
                memory: int | None = DEFAULT_MEMORY) -> Trajectory:
        """Free-run simulation of one experiment (``exp.u``, ``exp.ts``, ``exp.x0``) at ``x``.

        ``x0`` (default ``exp.x0``) is the measured first sample (:mod:`furuta_model.initial_state`).
        """
        p = self.expand(np.asarray(x, dtype=np.float64).ravel())
        x0m = pre_sample_state(p[0], p[1], p[2], exp.x0 if x0 is None else x0,
                               float(exp.u[0]) if len(exp.u) else 0.0, exp.ts)
        if self.is_paper:
            return simulate(FurutaParams.from_array(p[:6]), exp.u, ts=exp.ts, memory=memory, x0=x0m)
        return simulate_full(p, exp.u, ts=exp.ts, memory=memory, x0=x0m)


def _physical_rows(X: NDArray[np.float64]) -> NDArray[np.bool_]:
    a = X[:, :6]
    return (np.all(np.isfinite(a), axis=1) & (a[:, 0] > 0) & (a[:, 0] <= 2) & (a[:, 1] < 0) & (a[:, 2] > 0)
            & (a[:, 3] > 0) & (a[:, 4] >= 0))


def paper_outputs(X: NDArray[np.float64], X0: NDArray[np.float64], shape: tuple[int, int, int],
                  run: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Predicted theta and beta ``shape`` of the paper's model, NaN rows for unphysical sets.

    ``run(X, X0, theta, omega, beta, beta_dot)`` fills the four ``(n, E, Nmax)`` arrays of the physical
    rows (the free run's ``_kernels.batch_simulate`` or the paper's multiple shooting); only those rows
    are passed to it.
    """
    ok = _physical_rows(X)
    if ok.all():
        out = tuple(np.full(shape, np.nan) for _ in range(4))
        run(X, X0, *out)
        return out[0], out[2]
    th = np.full(shape, np.nan)
    be = np.full(shape, np.nan)
    if ok.any():
        sub = tuple(np.full((int(ok.sum()),) + shape[1:], np.nan) for _ in range(4))
        run(np.ascontiguousarray(X[ok]), np.ascontiguousarray(X0[ok]), *sub)
        th[ok], be[ok] = sub[0], sub[2]
    return th, be


def _weights(data: Any) -> tuple[float, float]:
    if hasattr(data, "w_theta") and hasattr(data, "w_beta"):
        return float(data.w_theta), float(data.w_beta)
    w = getattr(data, "weights", None)
    if w is not None:
        if isinstance(w, Mapping):
            return float(w.get("theta", w.get("w_theta", 1.0))), float(w.get("beta", w.get("w_beta", 3.0)))
        return float(w[0]), float(w[1])
    return float(getattr(data, "w_theta", 1.0)), float(getattr(data, "w_beta", 3.0))


def _pack_x0_any(x0: ArrayLike | None, n_p: int, n_e: int) -> NDArray[np.float64]:
    if x0 is None:
        return np.zeros((n_p, n_e, 4))
    X = np.asarray(x0, dtype=np.float64)
    if X.shape == (4,):
        X = np.broadcast_to(X, (n_p, n_e, 4))
    elif X.shape == (n_e, 4):
        X = np.broadcast_to(X[None], (n_p, n_e, 4))
    elif X.shape == (1, n_e, 4):
        X = np.broadcast_to(X, (n_p, n_e, 4))
    elif X.shape != (n_p, n_e, 4):
        raise InvalidInputError(f"x0 must have shape (4,), (n_experiments, 4) or (n_sets, n_experiments, 4), "
                                f"got {X.shape}")
    return np.ascontiguousarray(X)
