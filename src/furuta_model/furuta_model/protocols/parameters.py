"""The physical structure's parameters: names (:data:`PHYS_NAMES`, :data:`SERVO_NAMES`,
:data:`PEND_NAMES`), start values (:data:`NOMINAL`), switched-off values (:data:`NEUTRAL`) and search bounds
(:data:`DEFAULT_BOUNDS`) for real machines, and the effects it knows (:data:`EFFECT_PARAMS`,
:data:`ALL_EFFECTS`); every effect's entry is derived from :mod:`furuta_model.registry`.
"""
from __future__ import annotations

from .. import _kernels_real as _kr
from .. import registry as _registry


PHYS_NAMES = _kr.PHYS_NAMES
SERVO_NAMES = _kr.SERVO_NAMES
PEND_NAMES = _kr.PEND_NAMES
BASE_NAMES: tuple[str, ...] = ("a", "b", "gl", "d")
#: Starting values from physics, not from a fit: a QUBE-Servo 2 arm with a 12.9 cm uniform pendulum
#: rod on an 8.5 cm arm gives gl = 3 g / (2 Lp) = 114 s^-2, k_acc = 3 Lr / (2 Lp) = 0.99,
#: k_cf = 0.75 (Quanser's textbook model; the exact slender rod, whose own inertia also turns with the
#: arm, gives 1); the arm's DC gain is of order 20 rad/s/V with a slow pole.
#: The extensions (``k_th`` on) start from their neutral value or a small one; mu = J_p / J_arm is
#: about 0.3 for the same geometry. Each effect's value is its registration's
#: (:class:`furuta_model.registry.Physical`); the base parameters' are here.
BASE_NOMINAL: dict[str, float] = {"a": -1.0, "b": 18.0, "gl": 114.0, "d": 0.1}
#: Search bounds of the base parameters on real machines (gl well above the paper's 80).
BASE_BOUNDS: dict[str, tuple[float, float]] = {"a": (-30.0, -0.01), "b": (1.0, 100.0), "gl": (20.0, 300.0),
                                               "d": (0.0, 5.0)}
#: Start values of every parameter, in :data:`PHYS_NAMES` order, then those of the effects registered
#: with a term expression (``registry.Physical.kernel``), in registration order (derived from the registry).
NOMINAL: dict[str, float] = {}
#: Values at which a parameter is switched off (0 unless listed; the registry's neutral values).
NEUTRAL: dict[str, float] = {}
#: Search bounds for real machines, in :data:`NOMINAL`'s order: the base's, then each effect's
#: physical bounds (its registration's override where real machines need one, e.g. ``delay``).
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {}
#: Effect identifiers -> the parameter they add here (the registry's physical view, same dict object).
EFFECT_PARAMS: dict[str, str] = _registry.EFFECT_PARAMS


def _refresh() -> None:
    """Rebuild :data:`NOMINAL`, :data:`NEUTRAL`, :data:`DEFAULT_BOUNDS` in place from the registry."""
    specs = {s.param: s for s in _registry.specs() if s.physical is not None}
    names = PHYS_NAMES + tuple(s.param for s in _registry.physical_terms())
    NOMINAL.clear()
    NOMINAL.update({n: (BASE_NOMINAL[n] if n in BASE_NOMINAL else specs[n].physical.nominal)  # type: ignore[union-attr]
                    for n in names})
    NEUTRAL.clear()
    NEUTRAL.update({n: s.neutral for n, s in specs.items() if s.neutral != 0.0})
    DEFAULT_BOUNDS.clear()
    DEFAULT_BOUNDS.update({n: (BASE_BOUNDS[n] if n in BASE_BOUNDS else specs[n].physical_bounds) for n in names})


_refresh()
_registry._LISTENERS.append(_refresh)
#: The built-in effects of the physical structure (its default set; an effect registered at runtime
#: with ``registry.Physical(kernel=...)`` is in :data:`EFFECT_PARAMS` and switched on by name).
ALL_EFFECTS: tuple[str, ...] = tuple(e for e in EFFECT_PARAMS
                                 if _registry.spec(e).physical.kernel is None)  # type: ignore[union-attr]
_BAD_RESIDUAL = 10.0  # rad, per sample, for diverged or invalid parameter sets in least squares
