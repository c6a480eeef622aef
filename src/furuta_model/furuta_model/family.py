"""The one structure family: what every model structure of the project is.

A *structure* is the machine's equations with a set of effects switched on: its name, the effects
(identifiers of :mod:`furuta_model.registry`), the names of its parameters, their search bounds, the
values at which its effects are switched off (the registry's neutral values), start values, and the
integration scheme that steps it (:data:`SCHEMES`). :class:`Structure` is the common base of every
member:

* :class:`furuta_model.effects.EffectStructure`, scheme ``"gl"``: the paper's model plus free-run
  effects; :class:`furuta_model.structure.PaperStructure` is its member with every effect neutral
  (alpha free, the paper's ``k omega cos(beta)``);
* :class:`furuta_model.protocols.PhysicalStructure`, scheme ``"explicit"``: the physical real-data
  structure (integer-order servo, the vector :data:`furuta_model._kernels_real.PHYS_NAMES`) with the
  effects of its registrations switched on.

A *protocol* turns a structure into predictions of data (free run, multiple shooting with horizon
H, closed loop with a controller of :mod:`furuta_model.controller`); the protocol objects take a
structure (``protocols.FreeRun``, ``structure.MultipleShooting``, ``protocols.ClosedLoop``,
``protocols.ShootingPendulum`` / ``ShootingServo``) and are what the global search
(:func:`furuta_model.identification.identify`: FOGWO, GWO, DE) and the least-squares fit
(:func:`furuta_model.protocols.fit`) take.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import registry as _registry
from .errors import InvalidInputError

__all__ = ["SCHEMES", "Structure", "structure_of"]

#: The integration schemes a structure can be stepped by (``Structure.scheme``): each is compiled once.
SCHEMES: dict[str, str] = {
    "gl": ("the paper's fractional servo, Grunwald-Letnikov with memory M and backward Euler, the pendulum "
           "advanced by Ts*beta_dot (furuta_model._kernels.gl_step; the effects' terms in the same step)"),
    "explicit": ("integer-order servo and pendulum, semi-implicit Euler, the 2x2 coupling solved per step "
                 "(furuta_model._kernels_real: _arm_drive, _arm_acc, _pend_acc)"),
}


class Structure:
    """Base of every model structure (see the module docstring).

    Attributes
    ----------
    name : str
        Short label recorded in results.
    param_names : tuple of str
        The free parameters, in the order of a parameter vector ``x``.
    bounds : ndarray, shape (d, 2)
        Search bounds (lower, upper) per parameter.
    scheme : str
        Key of :data:`SCHEMES`: the integration scheme that steps the structure.
    """

    name: str
    param_names: tuple[str, ...]
    bounds: NDArray[np.float64]
    scheme: str = ""

    @property
    def identifiers(self) -> tuple[str, ...]:
        """The switched-on effects (registry identifiers), in the structure's order."""
        raise NotImplementedError

    def start_values(self) -> dict[str, float]:
        """``{parameter: start value}`` for every parameter (free or not) the structure holds."""
        raise NotImplementedError

    def neutral_values(self) -> dict[str, float]:
        """``{parameter: value}`` at which each switched-on effect is off (the registry's neutral values)."""
        out: dict[str, float] = {}
        for ident in self.identifiers:
            s = _registry.spec(ident)
            out[s.param] = float(s.neutral)
        return out

    def x_init(self, values: Mapping[str, float] | None = None) -> NDArray[np.float64]:
        """A start vector: ``values`` where given, else :meth:`start_values`, clipped into the bounds."""
        v = self.start_values()
        v.update(values or {})
        x = np.array([v[n] for n in self.param_names], dtype=np.float64)
        return np.clip(x, self.bounds[:, 0], self.bounds[:, 1])

    def to_dict(self, x: ArrayLike) -> dict[str, float]:
        """``{parameter name: value}`` of a parameter vector (plain floats)."""
        xa = np.asarray(x, dtype=np.float64).ravel()
        if xa.size != len(self.param_names):
            raise InvalidInputError(f"x must have {len(self.param_names)} entries {self.param_names}, got {xa.size}")
        return {n: float(v) for n, v in zip(self.param_names, xa)}

    def describe_structure(self) -> dict[str, Any]:
        """The structure as a JSON-friendly record: name, scheme, effects, parameters, bounds,
        neutral and start values."""
        start = self.start_values()
        return {"name": self.name, "scheme": self.scheme, "effects": list(self.identifiers),
                "param_names": list(self.param_names),
                "bounds": {n: [float(lo), float(hi)] for n, (lo, hi) in zip(self.param_names, self.bounds)},
                "neutral": self.neutral_values(), "start": {n: float(start[n]) for n in self.param_names}}


def structure_of(obj: Any) -> Structure:
    """The family member a protocol object (or a structure) works on.

    A structure is its own; a protocol object holds it as ``structure`` (multiple shooting: of the
    structure it wraps, ``base``).

    Raises
    ------
    InvalidInputError
        ``obj`` is neither a structure nor a protocol over one.
    """
    seen = 0
    while not isinstance(obj, Structure):
        nxt = getattr(obj, "structure", None)
        if nxt is None:
            nxt = getattr(obj, "base", None)
        if nxt is None or seen > 8:
            raise InvalidInputError(f"{type(obj).__name__} is neither a model structure nor a protocol over one")
        obj, seen = nxt, seen + 1
    return obj
