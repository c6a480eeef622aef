"""The window's state fit: Gauss-Newton on a run's start state, by finite differences.

The moving-horizon estimates of the streaming predictors (:mod:`furuta_model.streaming`) and the
twin's identification criterion (:class:`furuta_model.protocols.HorizonPrediction`) fit the start
state of a window so that the model over the window follows the measured angles. Both take their
sensitivities and their steps from here, so the criterion the twin is identified on is the estimate
the twin runs. The module needs only numpy: :mod:`furuta_model.streaming` imports the protocols package,
so the protocols cannot import it.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = ["FD_STEP", "fd_jacobian", "normal_matrix", "gauss_newton_step"]

#: Forward-difference steps of the state ``(theta, omega, beta, beta_dot)``, rad and rad/s.
FD_STEP: NDArray[np.float64] = np.array([1e-4, 1e-2, 1e-4, 1e-2])

Run = Callable[[NDArray[np.float64]], Optional[tuple[NDArray[np.float64], NDArray[np.float64]]]]


def fd_jacobian(run: Run, z: NDArray[np.float64], th: NDArray[np.float64], be: NDArray[np.float64],
                steps: Sequence[float]) -> NDArray[np.float64] | None:
    """Forward-difference Jacobian of the window's angles with respect to ``z``.

    Parameters
    ----------
    run : callable
        ``run(z)`` -> ``(theta, beta)`` over the window from start vector ``z``, or None where the run
        does not stay finite.
    z : ndarray
        The vector the sensitivities are taken at (the state, then any disturbances).
    th, be : ndarray
        ``run(z)``'s angles.
    steps : sequence of float
        One step per entry of ``z`` (:data:`FD_STEP` for the state).

    Returns
    -------
    ndarray of shape (2 * len(th), len(z)) or None
        Rows: theta's samples, then beta's. None when a perturbed run fails.
    """
    n = th.shape[0]
    J = np.empty((2 * n, z.size))
    for j in range(z.size):
        zj = z.copy()
        zj[j] += steps[j]
        out = run(zj)
        if out is None:
            return None
        J[:n, j] = (out[0] - th) / steps[j]
        J[n:, j] = (out[1] - be) / steps[j]
    return J


def normal_matrix(J: NDArray[np.float64], prior: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """``J^T J`` with Levenberg's relative damping (1e-6: a flat direction stays put) and a prior's
    diagonal weights added (None: none)."""
    A = J.T @ J
    d = np.diag_indices(A.shape[0])
    A[d] *= 1.0 + 1e-6
    if prior is not None:
        A[d] += prior
    return A


def gauss_newton_step(A: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The step ``(A + 1e-12 I)^-1 g``; None where it is singular or not finite."""
    try:
        dz = np.linalg.solve(A + 1e-12 * np.eye(A.shape[0]), g)
    except np.linalg.LinAlgError:
        return None
    return dz if np.all(np.isfinite(dz)) else None
