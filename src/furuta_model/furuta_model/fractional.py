"""Grünwald–Letnikov weights and operators (Eq. 3–4), shared by the servo model and FOGWO's memory."""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InvalidInputError


def gl_weights(alpha: float, n: int) -> NDArray[np.float64]:
    """Return the first ``n`` Grünwald–Letnikov weights ``g_j = (-1)^j binom(alpha, j)``.

    Computed by the recursion of Eq. 4: ``g_0 = 1``, ``g_{j+1} = (1 - (1 + alpha)/(j + 1)) g_j``.

    Parameters
    ----------
    alpha : float
        Order of the derivative (any real number).
    n : int
        Number of weights, ``n >= 1``.

    Returns
    -------
    ndarray, shape (n,)

    References
    ----------
    Paper Eq. 4.

    Examples
    --------
    >>> gl_weights(1.0, 3)
    array([ 1., -1.,  0.])
    """
    if not math.isfinite(alpha):
        raise InvalidInputError(f"alpha must be finite, got {alpha}")
    if int(n) != n or n < 1:
        raise InvalidInputError(f"n must be a positive integer, got {n}")
    n = int(n)
    g = np.empty(n, dtype=np.float64)
    g[0] = 1.0
    for j in range(n - 1):
        g[j + 1] = (1.0 - (1.0 + alpha) / (j + 1)) * g[j]
    return g


def gl_derivative(
    f: ArrayLike, alpha: float, ts: float, memory: int | None = None
) -> NDArray[np.float64]:
    """Grünwald–Letnikov fractional derivative of a sampled signal (Eq. 3).

    ``D^alpha f[k] = ts^-alpha * sum_{j=0}^{min(k, M-1)} g_j f[k-j]``, with ``f[j] = 0`` for ``j < 0``.

    Parameters
    ----------
    f : array_like, shape (N,)
        Samples of the signal at ``t_k = k * ts``.
    alpha : float
        Order.
    ts : float
        Sample period in seconds, ``ts > 0``.
    memory : int or None
        Memory length ``M >= 1`` (short-memory principle); ``None`` uses every past sample.

    Returns
    -------
    ndarray, shape (N,)

    Examples
    --------
    >>> gl_derivative([0.0, 1.0, 2.0, 3.0], 1.0, 1.0)
    array([0., 1., 1., 1.])
    """
    x = np.asarray(f, dtype=np.float64)
    if x.ndim != 1:
        raise InvalidInputError(f"f must be 1-D, got shape {x.shape}")
    if not (math.isfinite(ts) and ts > 0):
        raise InvalidInputError(f"ts must be a positive finite number of seconds, got {ts}")
    n = x.size
    m = n if memory is None else _check_memory(memory)
    m = max(1, min(m, n)) if n else 1
    g = gl_weights(alpha, m)
    # Causal FIR filter: y[k] = sum_{j < M} g_j x[k-j].
    y = np.convolve(x, g)[:n]
    return y * ts ** (-alpha)


def _check_memory(memory: int | None) -> int:
    if memory is None:
        raise InvalidInputError("memory must be an integer here")
    if isinstance(memory, bool) or int(memory) != memory or memory < 1:
        raise InvalidInputError(f"memory must be an integer >= 1 or None (full memory), got {memory!r}")
    return int(memory)
