"""Vectorised test functions for the optimizers (Mirjalili et al. 2014, Table 1; and a ridge).

Every function takes a population ``X`` of shape ``(n, d)`` and returns ``(n,)`` costs, so it can be
passed to :func:`furuta_model.optimize.minimize` as is. They are top-level functions or small frozen
classes, hence picklable, so they also run in a process pool or on a Dask cluster.

References
----------
S. Mirjalili, S. M. Mirjalili, A. Lewis, "Grey Wolf Optimizer", Advances in Engineering Software 69
(2014) 46-61, Table 1 (F1 sphere, F5 Rosenbrock, F7 noisy quartic) and Table 4 (GWO results).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidInputError

__all__ = [
    "sphere", "rosenbrock", "quartic", "NoisyQuartic", "ShiftedSphere", "RotatedQuadratic",
    "MIRJALILI_TABLE4",
]

#: Mirjalili et al. 2014, Table 4, GWO column: (mean, std) over 30 runs; 30-D, 30 wolves, 500
#: iterations; and the search bounds of Table 1.
MIRJALILI_TABLE4: dict[str, dict[str, object]] = {
    "F1": {"mean": 6.59e-28, "std": 6.34e-5, "bounds": (-100.0, 100.0)},
    "F5": {"mean": 26.81258, "std": 69.90499, "bounds": (-30.0, 30.0)},
    "F7": {"mean": 0.002213, "std": 0.100286, "bounds": (-1.28, 1.28)},
}


def _as_population(X: ArrayLike) -> NDArray[np.float64]:
    x = np.asarray(X, dtype=np.float64)
    if x.ndim != 2:
        raise InvalidInputError(f"X must be a population of shape (n, d), got shape {x.shape}")
    return x


def sphere(X: ArrayLike) -> NDArray[np.float64]:
    """F1: ``sum_i x_i^2``; minimum 0 at the origin. Bounds [-100, 100]^d."""
    x = _as_population(X)
    return np.sum(x * x, axis=1)


def rosenbrock(X: ArrayLike) -> NDArray[np.float64]:
    """F5: ``sum_i 100 (x_{i+1} - x_i^2)^2 + (x_i - 1)^2``; minimum 0 at ones. Bounds [-30, 30]^d."""
    x = _as_population(X)
    return np.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (x[:, :-1] - 1.0) ** 2, axis=1)


def quartic(X: ArrayLike) -> NDArray[np.float64]:
    """F7 without its noise: ``sum_i i x_i^4`` with ``i = 1..d``."""
    x = _as_population(X)
    i = np.arange(1, x.shape[1] + 1, dtype=np.float64)
    return np.sum(i * x**4, axis=1)


@dataclass
class NoisyQuartic:
    """F7: ``sum_i i x_i^4 + U[0, 1)``, one uniform draw per evaluation; bounds [-1.28, 1.28]^d.

    The noise comes from the instance's own generator (seeded by ``seed``), so a run is repeatable.
    It is stateful, so the noise differs between in-process and pooled evaluation.
    """

    seed: int | None = None
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, X: ArrayLike) -> NDArray[np.float64]:
        x = _as_population(X)
        return quartic(x) + self._rng.random(x.shape[0])


@dataclass(frozen=True)
class ShiftedSphere:
    """``sum_i (x_i - s_i)^2``: the sphere moved to ``shift`` (tests translation invariance)."""

    shift: tuple[float, ...]

    def __call__(self, X: ArrayLike) -> NDArray[np.float64]:
        x = _as_population(X)
        s = np.asarray(self.shift, dtype=np.float64)
        return np.sum((x - s) ** 2, axis=1)


@dataclass(frozen=True)
class RotatedQuadratic:
    """A rotated ill-conditioned quadratic ``(x - c)^T R^T diag(h) R (x - c)``: a narrow ridge.

    Parameters
    ----------
    center : tuple of float
        The minimiser ``c`` (put it away from the origin to expose origin-dependent updates).
    condition : float
        Ratio of the largest to the smallest curvature; curvatures are log-spaced in ``[1, condition]``.
    seed : int
        Seed of the random rotation ``R`` (QR of a Gaussian matrix).
    """

    center: tuple[float, ...]
    condition: float = 1e4
    seed: int = 0

    def matrix(self) -> NDArray[np.float64]:
        """The Hessian / 2, ``R^T diag(h) R``, shape ``(d, d)``."""
        d = len(self.center)
        q, r = np.linalg.qr(np.random.default_rng(self.seed).standard_normal((d, d)))
        q = q * np.sign(np.diag(r))
        h = np.logspace(0.0, np.log10(self.condition), d)
        return (q.T * h) @ q

    def __call__(self, X: ArrayLike) -> NDArray[np.float64]:
        x = _as_population(X) - np.asarray(self.center, dtype=np.float64)
        return np.einsum("ni,ij,nj->n", x, self.matrix(), x)
