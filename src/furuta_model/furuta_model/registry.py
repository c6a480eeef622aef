"""The effect registry: every physical effect the models know, declared once.

An effect is one parameter added to a model structure, with a *neutral* value at which it is
switched off. Each is registered once (:class:`EffectSpec`): identifier, physical name, where it
acts, its parameter, unit, bounds, neutral value and its term (text), and which structures host it:

* :class:`FreeRun` -- the free-run library (the paper's GL servo + pendulum with effect terms,
  :mod:`furuta_model.effects`, compiled in :mod:`furuta_model._kernels_ext`): its score-test probe,
  the state its equation error shows against, and the magnitudes planted in generated data;
* :class:`Physical` -- the physical real-data structure (:mod:`furuta_model.protocols`, compiled in
  :mod:`furuta_model._kernels_real`): its physics-based start value, where real machines need them
  its own bounds (an explicit override, not a second table), and for a parameter outside the kernel's
  fixed vector its term as an expression;
* :class:`Shooting` -- the multiple-shooting discrepancy loop
  (:func:`furuta_model.discrepancy.discover_shooting`): the subsystem it belongs to and its place
  among that subsystem's candidates.

Every other table is a view derived from the registrations (kept under their public names):
:data:`EFFECTS` (``furuta_model.effects.EFFECTS``), :data:`EFFECT_PARAMS` and the bounds/start values
of ``furuta_model.protocols``, :data:`SHOOTING_EFFECTS` / :data:`SHOOTING_ONLY_EFFECTS`,
:data:`PLANT_RANGES` and :data:`SIGNATURE` of ``furuta_model.discrepancy``. The view dicts are updated
in place by :func:`register` / :func:`unregister`, so a module that imported them sees a runtime
registration.

A term comes with its registration. ``FreeRun(..., kernel="<expression>")`` (a pendulum acceleration
or a servo voltage in the parameter and the state, :mod:`furuta_model.runtime_kernels`) is compiled
into the free-run kernels (the parameter at ``N_FULL + i`` of the extended vector,
:func:`runtime_terms`), so the effect is simulated, identified, discovered and run by the plants with
no kernel edit; the built-in free-run effects keep the terms ``_kernels.gl_step`` writes
(``_kernels_ext.PARAM_INDEX``). ``Physical(..., kernel="<expression>")`` (an arm voltage or a pendulum
acceleration, :func:`furuta_model.runtime_kernels.physical_kernels`) is compiled into the physical
kernels; its parameter is appended to the vector of a ``protocols.PhysicalStructure`` that switches it
on (:func:`physical_terms`), whose closed loop, per-subsystem shooting and free run step it, so
``protocols.fit`` and ``identify`` fit it with no kernel edit; the built-in physical effects keep the
terms ``_kernels_real`` writes (``PHYS_NAMES``). What a registration cannot do: a free-run registration
with neither is listed and refused where a kernel would compute it; a physical registration whose
parameter is not in ``PHYS_NAMES`` and has no expression is refused by :func:`register`;
``furuta-discover``'s multiple-shooting loop runs the shooting protocols, so it takes a runtime
physical term registered with ``Shooting`` of its own subsystem and refuses any other parameter
``discrepancy._ShootData.predict`` has no term for; a real-data configuration
(``protocols.RealDataConfig``) takes the runtime physical terms by identifier. A ``result.json`` whose
model uses a runtime registration carries it (:func:`registration`, under ``structure.registrations``),
and ``io.results.load_model`` makes it where it is missing (:func:`ensure_registered`), so the model
runs in ``plant.PhysicalPlant`` / ``EffectPlant`` of any process.
``docs/architecture.md`` says what each host needs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

from . import _kernels_ext as _kx
from . import _kernels_real as _kr
from .errors import InvalidInputError
from .params import PARAM_NAMES

__all__ = [
    "FreeRun", "Physical", "Shooting", "EffectSpec", "Effect", "register", "unregister", "spec", "specs",
    "candidates", "runtime_terms", "physical_terms", "physical_layout", "registration", "from_registration",
    "runtime_registrations", "ensure_registered", "EFFECTS", "EFFECT_PARAMS", "SHOOTING_EFFECTS", "SHOOTING_ONLY_EFFECTS", "PLANT_RANGES",
    "SIGNATURE", "SUBSYSTEMS",
]

#: Where a term acts (``EffectSpec.subsystem``).
SUBSYSTEMS: tuple[str, ...] = ("servo", "pendulum", "input", "sensor")
_BASE_NAMES = frozenset(PARAM_NAMES) | {"alpha"}


@dataclass(frozen=True)
class FreeRun:
    """Hosted by the free-run library (:mod:`furuta_model.effects`).

    Attributes
    ----------
    probe : float
        Small, physically meaningful step of the parameter for the first-order (score) screening
        (NaN where the screening chooses its own step: ``voltage_saturation``).
    signature : str
        State against which the effect's equation error shows most clearly (evidence, figures):
        ``omega``, ``beta``, ``beta_dot``, ``theta_ddot`` or ``u``.
    plant_range : (lo, hi, two_sided) or None
        Magnitudes planted in generated data (``discrepancy.PLANT_RANGES``); None: never planted.
    kernel : str or None
        The term as an expression for the compiled free run (:mod:`furuta_model.runtime_kernels`: its
        parameter, ``theta, omega, beta, beta_dot, u``, ``+ - * / **`` and a few functions; a pendulum
        effect's is an acceleration in rad/s^2 added to beta_ddot, a servo effect's a voltage added to
        the servo's input). None: the term is one of the kernel's own (``_kernels_ext.PARAM_INDEX``).
    """

    probe: float
    signature: str = "omega"
    plant_range: Optional[tuple[float, float, bool]] = None
    kernel: Optional[str] = None


@dataclass(frozen=True)
class Physical:
    """Hosted by the physical real-data structure (:mod:`furuta_model.protocols`).

    Attributes
    ----------
    nominal : float
        Start value from physics (``protocols.NOMINAL``), used when the effect is switched on.
    bounds : (lo, hi) or None
        Search bounds on real machines where they differ from the effect's own (``input_delay``:
        at most 20 ms there, 50 ms in the free-run library); None: the effect's bounds.
    kernel : str or None
        The term as an expression for the physical kernels (:func:`furuta_model.runtime_kernels.physical_kernels`:
        its parameter, ``theta, omega, beta, beta_dot`` of the current sample, for ``subsystem="servo"``
        also ``u``, the delayed input voltage; the functions of ``runtime_kernels.FUNCTIONS``): for
        ``"servo"`` a voltage added to the arm's drive (multiplied by ``b`` with the motor's input), for
        ``"pendulum"`` an acceleration in rad/s^2 added to beta_ddot. Its parameter is appended to the
        vector of a structure that switches it on. None: a term of ``_kernels_real`` itself
        (:data:`~furuta_model._kernels_real.PHYS_NAMES`).
    """

    nominal: float
    bounds: Optional[tuple[float, float]] = None
    kernel: Optional[str] = None


@dataclass(frozen=True)
class Shooting:
    """Hosted by the multiple-shooting loop (:func:`furuta_model.discrepancy.discover_shooting`).

    Attributes
    ----------
    subsystem : str
        ``"servo"`` or ``"pendulum"``: the subsystem fitted with the term.
    rank : int
        Place among the subsystem's candidates (the loop refits them in this order and records it in
        ``discovery.json``); ties keep the registration order.
    """

    subsystem: str
    rank: int = 100


@dataclass(frozen=True)
class EffectSpec:
    """One registration: an effect, its parameter and the structures that host it.

    Attributes
    ----------
    identifier : str
        Stable name used in every output (``discovery.json``, ``result.json``, configs).
    name : str
        Physical name for people.
    subsystem : str
        Where the term acts: ``"servo"``, ``"pendulum"``, ``"input"`` or ``"sensor"``.
    param : str
        Name of the one parameter it adds (unique over all effects).
    unit : str
        Unit of that parameter.
    neutral : float
        Value that switches the effect off exactly (``inf`` for a limit switched off at infinity).
    bounds : (lo, hi)
        Search bounds (the physical structure may override them, :class:`Physical`).
    term : str
        The term, as added to the model (text, for people and ``discovery.json``).
    free_run, physical, shooting : host or None
        The structures hosting it (at least one).
    """

    identifier: str
    name: str
    subsystem: str
    param: str
    unit: str
    neutral: float
    bounds: tuple[float, float]
    term: str
    free_run: Optional[FreeRun] = None
    physical: Optional[Physical] = None
    shooting: Optional[Shooting] = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON form (``discovery.json``'s ``effect_library`` entries)."""
        return {"identifier": self.identifier, "name": self.name, "subsystem": self.subsystem,
                "param": self.param, "unit": self.unit, "neutral": self.neutral,
                "bounds": list(self.bounds), "term": self.term}

    @property
    def physical_bounds(self) -> tuple[float, float]:
        """Bounds in the physical structure (its override, else the effect's)."""
        if self.physical is not None and self.physical.bounds is not None:
            return self.physical.bounds
        return self.bounds


@dataclass(frozen=True)
class Effect:
    """One candidate term of the free-run library (the view :data:`EFFECTS` of an :class:`EffectSpec`).

    Attributes
    ----------
    identifier, name, subsystem, param, unit, neutral, bounds, term
        As in :class:`EffectSpec`.
    index : int or None
        Position of the parameter in the extended vector of :mod:`furuta_model._kernels_ext`: its own
        terms' (``PARAM_INDEX``), then those registered with an expression (``N_FULL`` on, in registration
        order, :func:`runtime_terms`); None for a registration with neither (listed, not simulable).
    probe : float
        A small, physically meaningful value used for first-order (score) screening.
    """

    identifier: str
    name: str
    subsystem: str
    param: str
    unit: str
    index: Optional[int]
    neutral: float
    bounds: tuple[float, float]
    term: str
    probe: float

    def as_dict(self) -> dict[str, Any]:
        return {"identifier": self.identifier, "name": self.name, "subsystem": self.subsystem,
                "param": self.param, "unit": self.unit, "neutral": self.neutral,
                "bounds": list(self.bounds), "term": self.term}


_INF = math.inf
_NAN = math.nan
# Registration order is the physical structure's effect order (``protocols.ALL_EFFECTS``, written in
# real-data configs); the free-run view is in kernel layout order, the shooting view by rank.
_BUILTIN: tuple[EffectSpec, ...] = (
    EffectSpec("arm_coulomb_friction", "Coulomb (dry) friction of the arm", "servo", "c_arm", "V", 0.0, (0.0, 1.0),
               "servo input - c_arm*omega/sqrt(omega^2 + 0.05^2)",
               FreeRun(0.02, "omega", (0.03, 0.12, False)), Physical(0.05), Shooting("servo", 0)),
    EffectSpec("pendulum_reaction_on_arm", "Reaction torque of the pendulum on the arm", "servo", "r_react",
               "s^(1-alpha)", 0.0, (-2.0, 2.0),
               "D^alpha omega + r_react*(beta_ddot*cos(beta) - beta_dot^2*sin(beta))",
               FreeRun(0.02, "beta", (0.3, 0.8, True)), Physical(0.3), Shooting("servo", 1)),
    EffectSpec("input_offset", "Voltage offset of the amplifier", "input", "u_off", "V", 0.0, (-0.5, 0.5),
               "u -> u + u_off", FreeRun(0.005, "u", (0.01, 0.04, True)), Physical(0.0), Shooting("servo", 2)),
    EffectSpec("pendulum_coulomb_friction", "Coulomb (dry) friction of the pendulum bearing", "pendulum", "c_pend",
               "rad/s^2", 0.0, (0.0, 5.0), "beta_ddot - c_pend*beta_dot/sqrt(beta_dot^2 + 0.05^2)",
               FreeRun(0.05, "beta_dot", (0.15, 0.5, False)), Physical(0.1), Shooting("pendulum", 2)),
    EffectSpec("arm_acceleration_coupling", "Pendulum driven by arm acceleration (Lagrangian coupling)", "pendulum",
               "k_acc", "-", 0.0, (-5.0, 5.0), "beta_ddot + k_acc*theta_ddot*cos(beta)",
               FreeRun(0.02, "theta_ddot", (0.05, 0.2, True)), Physical(1.0), Shooting("pendulum", 0)),
    EffectSpec("centrifugal_term", "Centrifugal force of the arm rotation on the pendulum", "pendulum", "k_cf", "-",
               0.0, (-5.0, 5.0), "beta_ddot + k_cf*omega^2*sin(beta)*cos(beta)",
               FreeRun(0.05, "omega", (0.5, 1.0, True)), Physical(0.75), Shooting("pendulum", 1)),
    EffectSpec("gravity_offset", "Pendulum equilibrium offset (asymmetric mass)", "pendulum", "grav_off", "rad",
               0.0, (-0.2, 0.2), "-gl*sin(beta - grav_off)",
               FreeRun(0.002, "beta", (0.01, 0.03, True)), Physical(0.0), Shooting("pendulum", 3)),
    EffectSpec("input_delay", "Input (transport) delay", "input", "delay", "s", 0.0, (0.0, 0.05),
               "u(t - delay), linear interpolation between samples",
               FreeRun(0.002, "u", (0.006, 0.02, False)), Physical(0.004, bounds=(0.0, 0.02)), Shooting("servo", 3)),
    # found on the QUBE-Servo 2 runs by the equation-error analysis of docs/real-data.md
    EffectSpec("arm_spring", "position-dependent torque on the arm (a cable, a tilted base)", "servo", "k_th",
               "V/rad", 0.0, (-2.0, 2.0), "servo input - k_th*theta",
               physical=Physical(0.0), shooting=Shooting("servo", 5)),
    EffectSpec("arm_friction_transition", "speed over which the arm's dry friction builds up", "servo", "v_arm",
               "rad/s", _kr.SGN_EPS, (0.01, 3.0),
               "servo input - (c_arm + ...)*tanh(omega/v_arm) instead of tanh(omega/0.05)",
               physical=Physical(0.1), shooting=Shooting("servo", 6)),
    EffectSpec("input_dead_zone", "Dead zone of the motor input (stiction / amplifier)", "input", "dead_zone", "V",
               0.0, (0.0, 1.0), "u -> sign(u)*max(|u| - dead_zone, 0)",
               FreeRun(0.02, "u", (0.03, 0.12, False)), Physical(0.02), Shooting("servo", 4)),
    EffectSpec("arm_stiction", "breakaway (static) friction of the arm above its dry friction", "servo", "c_s", "V",
               0.0, (0.0, 1.0), "servo input - c_s*exp(-(omega/0.1)^2)*tanh(omega/v_arm)",
               physical=Physical(0.02), shooting=Shooting("servo", 7)),
    # further candidates of the physical structure (not offered by the shooting loop)
    EffectSpec("arm_inertia_variation", "the pendulum's inertia about the arm axis, relative to the arm's",
               "servo", "mu", "-", 0.0, (0.0, 2.0),
               "(1 + mu*sin(beta)^2)*theta_ddot + 2*mu*sin(beta)*cos(beta)*omega*beta_dot",
               physical=Physical(0.3)),
    EffectSpec("arm_quadratic_drag", "quadratic (air) drag of the arm", "servo", "c_q", "rad^-1", 0.0, (0.0, 5.0),
               "theta_ddot - c_q*omega*|omega|", physical=Physical(0.01)),
    EffectSpec("pendulum_friction_transition", "speed over which the pendulum's dry friction builds up", "pendulum",
               "v_pend", "rad/s", _kr.SGN_EPS, (0.01, 3.0),
               "beta_ddot - c_pend*tanh(beta_dot/v_pend) instead of tanh(beta_dot/0.05)",
               physical=Physical(0.1)),
    EffectSpec("pendulum_quadratic_drag", "quadratic (air) drag of the pendulum", "pendulum", "d_q", "rad^-1", 0.0,
               (0.0, 5.0), "beta_ddot - d_q*beta_dot*|beta_dot|", physical=Physical(0.01)),
    EffectSpec("base_tilt", "tilted base: the pendulum's upright moves with the arm angle", "pendulum", "g_th",
               "rad/rad", 0.0, (-0.2, 0.2), "-gl*sin(beta - grav_off - g_th*theta)",
               physical=Physical(0.0), shooting=Shooting("pendulum", 4)),
    EffectSpec("arm_velocity_coupling", "the paper's coupling through arm velocity (physical structure)",
               "pendulum", "k_w", "s^-1", 0.0, (-5.0, 5.0), "beta_ddot + k_w*omega*cos(beta)",
               physical=Physical(0.0)),
    # free-run library only
    EffectSpec("voltage_saturation", "Saturation of the drive voltage", "input", "u_sat", "V", _INF, (0.05, 15.0),
               "u -> clip(u, -u_sat, u_sat)", FreeRun(_NAN, "u", (0.55, 0.8, False))),  # range: fraction of max |u|
    EffectSpec("beta_sensor_offset", "Offset of the pendulum encoder zero", "sensor", "beta_off", "rad", 0.0,
               (-0.2, 0.2), "beta_measured = beta + beta_off", FreeRun(0.002, "beta", (0.005, 0.02, True))),
)

_SPECS: dict[str, EffectSpec] = {}
_RUNTIME: set[str] = set()
_TERMS: list[EffectSpec] = []  # free-run registrations with a kernel expression, in layout order
_LISTENERS: list[Any] = []  # called after every change of the registrations (views kept elsewhere)

#: Free-run library view: ``{identifier: Effect}`` in the kernel's layout order (then effects without a
#: kernel term, in registration order).
EFFECTS: dict[str, Effect] = {}
#: Physical-structure view: ``{identifier: parameter}`` in registration order.
EFFECT_PARAMS: dict[str, str] = {}
#: Multiple-shooting view: ``{subsystem: {identifier: parameter}}`` (pendulum, then servo), by rank.
SHOOTING_EFFECTS: dict[str, dict[str, str]] = {}
#: Shooting candidates the free-run library does not hold: ``{identifier: EffectSpec.as_dict()}``.
SHOOTING_ONLY_EFFECTS: dict[str, dict[str, Any]] = {}
#: Planted magnitudes of the free-run effects: ``{identifier: (lo, hi, two_sided)}``.
PLANT_RANGES: dict[str, tuple[float, float, bool]] = {}
#: State against which each free-run effect's equation error shows most clearly.
SIGNATURE: dict[str, str] = {}


def _check(s: EffectSpec) -> None:
    where = f"effect {s.identifier!r}"
    if not s.identifier or not s.identifier.isidentifier():
        raise InvalidInputError(f"{where}: the identifier must be a Python-style name")
    if s.identifier in _SPECS:
        raise InvalidInputError(f"{where} is registered already")
    if s.param in _BASE_NAMES or any(o.param == s.param for o in _SPECS.values()):
        raise InvalidInputError(f"{where}: parameter {s.param!r} is taken (base parameters "
                                f"{sorted(_BASE_NAMES)} and every effect's parameter are unique)")
    if s.subsystem not in SUBSYSTEMS:
        raise InvalidInputError(f"{where}: subsystem must be one of {SUBSYSTEMS}, got {s.subsystem!r}")
    lo, hi = (float(v) for v in s.bounds)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InvalidInputError(f"{where}: bounds must be finite with lower < upper, got {s.bounds}")
    if not (math.isinf(s.neutral) or lo <= s.neutral <= hi):
        raise InvalidInputError(f"{where}: neutral value {s.neutral} lies outside its bounds {s.bounds}")
    if s.free_run is None and s.physical is None and s.shooting is None:
        raise InvalidInputError(f"{where}: no structure hosts it (give free_run, physical and/or shooting)")
    if s.shooting is not None and s.shooting.subsystem not in ("servo", "pendulum"):
        raise InvalidInputError(f"{where}: shooting subsystem must be 'servo' or 'pendulum', "
                                f"got {s.shooting.subsystem!r}")
    if s.free_run is not None and s.free_run.kernel is not None:
        if s.param in _kx.PARAM_INDEX:
            raise InvalidInputError(f"{where}: the free-run kernel has its own term for {s.param!r}; give no "
                                    f"FreeRun.kernel expression for it")
        if s.subsystem not in ("servo", "pendulum"):
            raise InvalidInputError(f"{where}: a kernel expression is a servo voltage or a pendulum acceleration "
                                    f"(subsystem 'servo' or 'pendulum'), got subsystem {s.subsystem!r}")
        from .runtime_kernels import evaluate_term

        for st in ((0.0, 0.0, 0.0, 0.0, 0.0), (0.3, -2.0, 1.1, 3.0, 1.5), (-1.0, 5.0, -2.5, -0.7, -4.0)):
            v = evaluate_term(s.free_run.kernel, s.param, s.neutral, dict(zip(("theta", "omega", "beta", "beta_dot",
                                                                                 "u"), st)))
            if v != 0.0:
                raise InvalidInputError(f"{where}: its kernel term {s.free_run.kernel!r} is {v} at the neutral "
                                        f"value {s.neutral} (state {st}); it must vanish there (switched off)")
    if s.physical is not None and s.physical.kernel is not None:
        _check_physical_term(s, where)
    elif s.physical is not None:
        if s.param not in _kr.PHYS_NAMES:
            raise InvalidInputError(
                f"{where}: the physical structure has no parameter {s.param!r} (its compiled vector is "
                f"furuta_model._kernels_real.PHYS_NAMES); give its term as Physical(kernel=\"<expression>\") "
                f"(docs/architecture.md, 'How to add an effect')")
        if float(_kr.NEUTRAL.get(s.param, 0.0)) != s.neutral:
            raise InvalidInputError(f"{where}: neutral {s.neutral} is not the physical kernel's switched-off "
                                    f"value {_kr.NEUTRAL.get(s.param, 0.0)}")
        pb = s.physical_bounds
        if not float(pb[0]) < float(pb[1]):
            raise InvalidInputError(f"{where}: physical bounds must have lower < upper, got {pb}")


def _check_physical_term(s: EffectSpec, where: str) -> None:
    """A physical term given as an expression: a new parameter, servo or pendulum, the allowed language,
    0 at its neutral value (finite) on a few states."""
    assert s.physical is not None and s.physical.kernel is not None
    if s.param in _kr.PHYS_NAMES:
        raise InvalidInputError(f"{where}: the physical kernel has its own term for {s.param!r}; give no "
                                f"Physical.kernel expression for it")
    if s.subsystem not in ("servo", "pendulum"):
        raise InvalidInputError(f"{where}: a physical kernel expression is an arm voltage or a pendulum "
                                f"acceleration (subsystem 'servo' or 'pendulum'), got subsystem {s.subsystem!r}")
    if not math.isfinite(s.neutral):
        raise InvalidInputError(f"{where}: a physical kernel expression needs a finite neutral value, got {s.neutral}")
    from .runtime_kernels import PHYSICAL_STATE_NAMES, evaluate_term

    names = PHYSICAL_STATE_NAMES[s.subsystem]
    for st in ((0.0, 0.0, 0.0, 0.0, 0.0), (0.3, -2.0, 1.1, 3.0, 1.5), (-1.0, 5.0, -2.5, -0.7, -4.0)):
        v = evaluate_term(s.physical.kernel, s.param, s.neutral, dict(zip(("theta", "omega", "beta", "beta_dot", "u"),
                                                                         st)), names)
        if v != 0.0:
            raise InvalidInputError(f"{where}: its physical kernel term {s.physical.kernel!r} is {v} at the neutral "
                                    f"value {s.neutral} (state {st}); it must vanish there (switched off)")
    lo, hi = (float(v) for v in s.physical_bounds)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InvalidInputError(f"{where}: physical bounds must be finite with lower < upper, got {s.physical_bounds}")
    if not lo <= float(s.physical.nominal) <= hi:
        raise InvalidInputError(f"{where}: physical nominal {s.physical.nominal} lies outside its bounds {(lo, hi)}")


def _refresh() -> None:
    """Rebuild every view in place from the registrations."""
    order = list(_SPECS.values())
    fr = [s for s in order if s.free_run is not None]
    fr.sort(key=lambda s: _kx.PARAM_INDEX.get(s.param, _kx.N_FULL))  # stable: runtime ones keep their order
    terms = [s for s in fr if s.free_run.kernel is not None]  # type: ignore[union-attr]
    _TERMS[:] = terms
    index = dict(_kx.PARAM_INDEX)
    index.update({s.param: _kx.N_FULL + i for i, s in enumerate(terms)})
    EFFECTS.clear()
    for s in fr:
        assert s.free_run is not None
        EFFECTS[s.identifier] = Effect(s.identifier, s.name, s.subsystem, s.param, s.unit,
                                       index.get(s.param), s.neutral, tuple(s.bounds),  # type: ignore[arg-type]
                                       s.term, s.free_run.probe)
    EFFECT_PARAMS.clear()
    EFFECT_PARAMS.update({s.identifier: s.param for s in order if s.physical is not None})
    SHOOTING_EFFECTS.clear()
    for sub in ("pendulum", "servo"):
        sh = sorted((s for s in order if s.shooting is not None and s.shooting.subsystem == sub),
                    key=lambda s: s.shooting.rank)  # type: ignore[union-attr]
        SHOOTING_EFFECTS[sub] = {s.identifier: s.param for s in sh}
    SHOOTING_ONLY_EFFECTS.clear()
    SHOOTING_ONLY_EFFECTS.update({s.identifier: s.as_dict() for s in order
                                  if s.shooting is not None and s.free_run is None})
    PLANT_RANGES.clear()
    PLANT_RANGES.update({k: _SPECS[k].free_run.plant_range for k in EFFECTS  # type: ignore[union-attr,misc]
                         if _SPECS[k].free_run.plant_range is not None})  # type: ignore[union-attr]
    SIGNATURE.clear()
    SIGNATURE.update({k: _SPECS[k].free_run.signature for k in EFFECTS})  # type: ignore[union-attr]
    for f in _LISTENERS:
        f()


def register(s: EffectSpec) -> EffectSpec:
    """Register an effect at runtime; every view of its hosts lists it from then on.

    Parameters
    ----------
    s : EffectSpec
        The registration. Its parameter must be new. A physical host needs its term as an expression
        (``Physical(kernel=...)``, checked here like the free run's; its parameter is appended to the
        physical vector of a structure that switches it on). A free-run host with a ``kernel``
        expression (checked here: the allowed language, its parameter used, 0 at the neutral value)
        runs in every free-run kernel; one without is listed, and refused with a clear
        :class:`~furuta_model.errors.InvalidInputError` where a kernel would compute it, as is a
        shooting host whose parameter the shooting loop's simulation has no term for.

    Returns
    -------
    EffectSpec
        ``s``, for chaining.

    Raises
    ------
    InvalidInputError
        A malformed or clashing registration (the message names the field).
    """
    if not isinstance(s, EffectSpec):
        raise InvalidInputError(f"register() takes an EffectSpec, got {type(s).__name__}")
    _check(s)
    _SPECS[s.identifier] = s
    _RUNTIME.add(s.identifier)
    _refresh()
    return s


def unregister(identifier: str) -> None:
    """Remove an effect registered with :func:`register` (the built-in registrations stay)."""
    if identifier not in _RUNTIME:
        raise InvalidInputError(f"effect {identifier!r} was not registered at runtime "
                                f"(runtime: {sorted(_RUNTIME)}); built-in effects cannot be removed")
    del _SPECS[identifier]
    _RUNTIME.discard(identifier)
    _refresh()


def runtime_terms() -> tuple[EffectSpec, ...]:
    """The free-run registrations whose term is an expression (``FreeRun.kernel``), in layout order:
    the i-th has its parameter at ``N_FULL + i`` of the extended vector
    (:mod:`furuta_model.runtime_kernels` compiles them into the augmented kernels)."""
    return tuple(_TERMS)


def physical_terms() -> tuple[EffectSpec, ...]:
    """The physical registrations whose term is an expression (``Physical.kernel``), in registration
    order (a structure that switches some on appends their parameters to its vector, arm terms first:
    :func:`furuta_model.runtime_kernels.physical_layout`)."""
    return tuple(s for s in _SPECS.values() if s.physical is not None and s.physical.kernel is not None)


def physical_layout(effects: Any) -> tuple[EffectSpec, ...]:
    """The registrations with a ``Physical.kernel`` among ``effects`` (identifiers), in the order their
    parameters follow the physical kernel's fixed vector: the arm terms, then the pendulum terms, each
    in registration order (:mod:`furuta_model._kernels_real`'s hook block)."""
    on = set(effects)
    terms = [s for s in physical_terms() if s.identifier in on]
    return tuple(s for s in terms if s.subsystem == "servo") + tuple(s for s in terms if s.subsystem != "servo")


def spec(identifier: str) -> EffectSpec:
    """The registration of an effect (by identifier or parameter name); clear error if unknown."""
    if identifier in _SPECS:
        return _SPECS[identifier]
    for s in _SPECS.values():
        if s.param == identifier:
            return s
    raise InvalidInputError(f"unknown effect {identifier!r}; known: {sorted(_SPECS)}")


def specs() -> tuple[EffectSpec, ...]:
    """Every registration, in registration order."""
    return tuple(_SPECS.values())


def _num(x: float) -> float | str:
    """A float as JSON holds it: a finite number, or its text (``"inf"``, ``"nan"``: float() reads it back)."""
    return float(x) if math.isfinite(float(x)) else str(float(x))


def registration(s: EffectSpec) -> dict[str, Any]:
    """The whole registration as JSON: :meth:`EffectSpec.as_dict` plus its hosts (a term given as an
    expression included), so another process can make the same registration (:func:`from_registration`).

    ``result.json`` carries it for every runtime registration its model uses
    (:func:`runtime_registrations`), and :func:`furuta_model.io.results.load_model` registers it where
    it is missing: a model with a new effect runs in a simulator or predictor of its own process.
    """
    d: dict[str, Any] = {**s.as_dict(), "neutral": _num(s.neutral)}
    fr, ph, sh = s.free_run, s.physical, s.shooting
    d["free_run"] = None if fr is None else {
        "probe": _num(fr.probe), "signature": fr.signature, "kernel": fr.kernel,
        "plant_range": None if fr.plant_range is None else [float(fr.plant_range[0]), float(fr.plant_range[1]),
                                                            bool(fr.plant_range[2])]}
    d["physical"] = None if ph is None else {"nominal": float(ph.nominal), "kernel": ph.kernel,
                                             "bounds": None if ph.bounds is None else [float(v) for v in ph.bounds]}
    d["shooting"] = None if sh is None else {"subsystem": sh.subsystem, "rank": int(sh.rank)}
    return d


def from_registration(d: Any) -> EffectSpec:
    """The :class:`EffectSpec` of a :func:`registration` dict (not registered: :func:`ensure_registered`).

    Raises
    ------
    InvalidInputError
        A missing or malformed field (the message names it).
    """
    try:
        fr, ph, sh = d.get("free_run"), d.get("physical"), d.get("shooting")
        pr = None if fr is None or fr.get("plant_range") is None else fr["plant_range"]
        return EffectSpec(
            str(d["identifier"]), str(d["name"]), str(d["subsystem"]), str(d["param"]), str(d["unit"]),
            float(d["neutral"]), (float(d["bounds"][0]), float(d["bounds"][1])), str(d["term"]),
            free_run=None if fr is None else FreeRun(
                float(fr["probe"]), str(fr["signature"]),
                None if pr is None else (float(pr[0]), float(pr[1]), bool(pr[2])),
                None if fr.get("kernel") is None else str(fr["kernel"])),
            physical=None if ph is None else Physical(
                float(ph["nominal"]), None if ph.get("bounds") is None else (float(ph["bounds"][0]),
                                                                             float(ph["bounds"][1])),
                None if ph.get("kernel") is None else str(ph["kernel"])),
            shooting=None if sh is None else Shooting(str(sh["subsystem"]), int(sh["rank"])))
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise InvalidInputError(f"malformed effect registration {d!r}: {type(exc).__name__} {exc}") from None


def runtime_registrations(effects: Any) -> list[dict[str, Any]]:
    """:func:`registration` of each of ``effects`` (identifiers) registered at runtime (the built-in
    ones are in every process), in the order given."""
    return [registration(_SPECS[e]) for e in effects if e in _RUNTIME]


def ensure_registered(records: Any) -> tuple[str, ...]:
    """Make the registrations of ``records`` (:func:`registration` dicts) where they are missing.

    An effect registered already must be registered the same way (the same term, parameter, bounds,
    hosts), or the model would run another effect under its name.

    Returns
    -------
    tuple of str
        The identifiers registered by this call.

    Raises
    ------
    InvalidInputError
        A malformed record (and the checks of :func:`register`), or one that differs from the
        registration of the same identifier here.
    """
    made = []
    for rec in records or ():
        s = from_registration(rec)
        if s.identifier in _SPECS:
            if registration(_SPECS[s.identifier]) != registration(s):
                raise InvalidInputError(f"effect {s.identifier!r} is registered here differently from the record "
                                        f"(here: {registration(_SPECS[s.identifier])}; record: {registration(s)})")
            continue
        register(s)
        made.append(s.identifier)
    return tuple(made)


def candidates(protocol: str) -> list[str]:
    """Effect identifiers a discrepancy loop offers by default.

    Parameters
    ----------
    protocol : str
        ``"free-run"`` (:func:`furuta_model.discrepancy.discover`: the free-run library, layout order)
        or ``"multiple-shooting"`` (:func:`furuta_model.discrepancy.discover_shooting`: pendulum then
        servo candidates, by rank).
    """
    if protocol == "free-run":
        return list(EFFECTS)
    if protocol == "multiple-shooting":
        return [e for m in SHOOTING_EFFECTS.values() for e in m]
    raise InvalidInputError(f"protocol must be 'free-run' or 'multiple-shooting', got {protocol!r}")


for _s in _BUILTIN:
    _check(_s)
    _SPECS[_s.identifier] = _s
del _s
_refresh()
if set(_kx.PARAM_INDEX) != {e.param for e in EFFECTS.values()}:  # pragma: no cover - a kernel/registry mismatch
    raise ImportError(f"furuta_model.registry: the free-run kernel's terms {sorted(_kx.PARAM_INDEX)} and the "
                      f"registered free-run effects {sorted(e.param for e in EFFECTS.values())} differ")
# (a built-in physical term given as an expression, Physical.kernel, is not in the kernel's fixed vector)
if set(_kr.PHYS_NAMES) - {"a", "b", "gl", "d"} != {EFFECT_PARAMS[s.identifier] for s in _BUILTIN
                                                     if s.physical is not None
                                                     and s.physical.kernel is None}:  # pragma: no cover
    raise ImportError("furuta_model.registry: the physical kernel's parameters and the registered physical "
                      "effects differ")
