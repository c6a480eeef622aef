"""The six parameters of the paper's hybrid model, p = [alpha, a, b, gl, d, k] (Eq. 12).

Units (SI, time in seconds):

========  ==================================================  ===========================
name      meaning                                              unit
========  ==================================================  ===========================
alpha     Caputo order of the servo, D^alpha omega = a omega + b u     -
a         servo pole coefficient (must be < 0 for stability)   s^-alpha
b         servo input gain                                     rad s^-(1+alpha) V^-1
gl        gravitational term g*l of the pendulum               s^-2
d         pendulum viscous damping                             s^-1
k         servo-to-pendulum coupling, k*omega*cos(beta)        s^-1
========  ==================================================  ===========================

The search bounds are those of the paper's Table I for alpha, a, b and gl. The paper gives no bounds
for d and k; we use d in [0.01, 5] and k in [0.1, 20], which contain every value the paper's
experiments and our simulations imply (d = 0.83 gives zeta = 0.08 at sqrt(gl) = 5 rad/s; k = 5.4).
Real machines may need wider bounds (the QUBE-Servo 2 has gl close to 114): bounds are an option of
every identification entry point.

The discretisation's two numbers are owned here too: :data:`DEFAULT_TS` (0.002 s, 500 Hz) and
:data:`DEFAULT_MEMORY` (GL memory M = 50 samples), the default of every function, CLI, node and
configuration file that takes them (a and b only mean something together with M and Ts, so every
result records both). Full memory (all past samples) has one canonical value, ``None``; the spellings a
user may write (``"full"``, or ``0`` where only integers fit, as in ROS parameters and
``furuta-generate --memory``) are read by :func:`parse_memory`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Mapping, Union

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError

PARAM_NAMES: tuple[str, ...] = ("alpha", "a", "b", "gl", "d", "k")

#: Sample period in s (500 Hz): the default of every simulation, node and identification.
DEFAULT_TS: float = 0.002
#: GL memory M in samples: the default of every simulation, node and identification.
DEFAULT_MEMORY: int = 50
#: The spellings of full memory :func:`parse_memory` accepts besides ``None`` (strings, any case).
FULL_MEMORY_WORDS: tuple[str, ...] = ("full", "none", "null")


def parse_memory(value: object) -> int | None:
    """A GL memory as a user writes it, in its canonical form: an integer M >= 1, or None (full).

    Parameters
    ----------
    value : int, str, float or None
        ``None``, ``"full"`` (also ``"none"``/``"null"``, any case) or ``0`` for full memory (0 where
        only an integer fits: ROS parameters, ``furuta-generate --memory``); otherwise a whole number
        of samples >= 1, as a number or a string (``50``, ``"50"``, ``50.0``).

    Raises
    ------
    InvalidInputError
        For anything else (negative numbers, fractions, booleans, other words), naming the spellings.

    Examples
    --------
    >>> parse_memory(50), parse_memory("full"), parse_memory(0), parse_memory(None), parse_memory("20")
    (50, None, None, None, 20)
    """
    bad = InvalidInputError(f"memory must be a whole number of samples >= 1, or full memory ('full', 0 or "
                            f"null), got {value!r}")
    if value is None:
        return None
    if isinstance(value, bool):
        raise bad
    if isinstance(value, str):
        text = value.strip().lower()
        if text in FULL_MEMORY_WORDS:
            return None
        try:
            value = float(text)
        except ValueError:
            raise bad from None
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise bad from None
    if not math.isfinite(f) or f != int(f) or f < 0:
        raise bad
    return None if f == 0 else int(f)


def memory_label(memory: int | None) -> str:
    """How a canonical memory is written back (YAML, ROS parameters, reports): ``"full"`` or the number."""
    return "full" if memory is None else str(int(memory))

#: Search bounds (lower, upper) per parameter: Table I of the paper, plus our bounds on d and k.
BOUNDS: dict[str, tuple[float, float]] = {
    "alpha": (0.70, 1.05),
    "a": (-60.0, -0.5),
    "b": (1.0, 200.0),
    "gl": (5.0, 80.0),
    "d": (0.01, 5.0),
    "k": (0.1, 20.0),
}

UNITS: dict[str, str] = {
    "alpha": "-",
    "a": "s^-alpha",
    "b": "rad s^-(1+alpha) V^-1",
    "gl": "s^-2",
    "d": "s^-1",
    "k": "s^-1",
}


@dataclass(frozen=True)
class FurutaParams:
    """Parameters of the hybrid fractional-order Furuta model (Eq. 5, 9, 12).

    Parameters
    ----------
    alpha : float
        Fractional (Caputo) order of the servo, dimensionless.
    a : float
        Servo pole coefficient in s^-alpha; must be negative.
    b : float
        Servo input gain in rad s^-(1+alpha) V^-1; must be positive.
    gl : float
        Gravity term g*l in s^-2; must be positive.
    d : float
        Pendulum viscous damping in s^-1; must be non-negative.
    k : float
        Coupling coefficient in s^-1 (pendulum driven by k*omega*cos(beta)).

    Examples
    --------
    >>> p = FurutaParams(alpha=0.9111, a=-15.0, b=37.1, gl=24.83, d=0.832, k=5.42)
    >>> p.to_array().shape
    (6,)
    """

    alpha: float
    a: float
    b: float
    gl: float
    d: float
    k: float

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
                raise InvalidInputError(f"params.{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    def validate(self) -> "FurutaParams":
        """Raise :class:`InvalidInputError` unless the parameters describe a physical, stable model."""
        check_physical(self.to_array())
        return self

    def to_array(self) -> NDArray[np.float64]:
        """Return ``[alpha, a, b, gl, d, k]`` as a float64 array."""
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        """Return the parameters as a plain ``{name: value}`` dict (JSON friendly)."""
        return asdict(self)

    @classmethod
    def from_array(cls, x: "NDArray[np.float64] | list[float] | tuple[float, ...]") -> "FurutaParams":
        """Build from ``[alpha, a, b, gl, d, k]``."""
        x = np.asarray(x, dtype=np.float64).ravel()
        if x.shape != (6,):
            raise InvalidInputError(f"params array must have 6 entries {PARAM_NAMES}, got shape {x.shape}")
        return cls(*map(float, x))

    @classmethod
    def from_mapping(cls, m: Mapping[str, float]) -> "FurutaParams":
        """Build from a mapping with exactly the keys ``alpha, a, b, gl, d, k``."""
        missing = [n for n in PARAM_NAMES if n not in m]
        if missing:
            raise InvalidInputError(f"params mapping lacks keys {missing}; need {list(PARAM_NAMES)}")
        return cls(**{n: float(m[n]) for n in PARAM_NAMES})


#: The values identified in the paper (Eq. 23).
PAPER_PARAMS = FurutaParams(alpha=0.9111, a=-15.0, b=37.1, gl=24.83, d=0.832, k=5.42)

ParamsLike = Union[FurutaParams, Mapping[str, float]]


def as_params(params: ParamsLike) -> FurutaParams:
    """Accept a :class:`FurutaParams` or a mapping with the six keys; return :class:`FurutaParams`."""
    if isinstance(params, FurutaParams):
        return params
    if isinstance(params, Mapping):
        return FurutaParams.from_mapping(params)
    raise InvalidInputError(
        f"params must be a FurutaParams or a mapping with keys {list(PARAM_NAMES)}, got {type(params).__name__}"
    )


def check_physical(x: NDArray[np.float64]) -> None:
    """Raise :class:`InvalidInputError` naming the first parameter outside its physical range.

    Physical ranges (wider than the search bounds): 0 < alpha <= 2, a < 0 (a >= 0 makes the servo
    unstable), b > 0, gl > 0, d >= 0, k finite.
    """
    alpha, a, b, gl, d, k = (float(v) for v in x)
    if not all(math.isfinite(v) for v in (alpha, a, b, gl, d, k)):
        raise InvalidInputError(f"params must be finite, got {list(x)}")
    if not 0.0 < alpha <= 2.0:
        raise InvalidInputError(f"params.alpha must lie in (0, 2], got {alpha}")
    if not a < 0.0:
        raise InvalidInputError(f"params.a must be negative (a >= 0 makes the servo unstable), got {a}")
    if not b > 0.0:
        raise InvalidInputError(f"params.b must be positive, got {b}")
    if not gl > 0.0:
        raise InvalidInputError(f"params.gl must be positive, got {gl}")
    if not d >= 0.0:
        raise InvalidInputError(f"params.d must be non-negative, got {d}")


def bounds_array(bounds: Mapping[str, tuple[float, float]] | None = None) -> NDArray[np.float64]:
    """Return the bounds as a ``(6, 2)`` array in :data:`PARAM_NAMES` order."""
    b = dict(BOUNDS)
    if bounds:
        unknown = set(bounds) - set(PARAM_NAMES)
        if unknown:
            raise InvalidInputError(f"unknown parameter names in bounds: {sorted(unknown)}")
        b.update(bounds)
    arr = np.array([b[n] for n in PARAM_NAMES], dtype=np.float64)
    if np.any(arr[:, 0] >= arr[:, 1]):
        raise InvalidInputError(f"every lower bound must be below its upper bound, got {b}")
    return arr
