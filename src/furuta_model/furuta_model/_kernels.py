"""Compiled (numba) kernels of the reference discretisation. Private: use :mod:`furuta_model.hybrid`.

The maths is exactly that of :func:`furuta_model.hybrid.simulate_reference`; two things make it fast:

* the GL memory sum is a contiguous dot product (vectorised by LLVM), against reversed weights;
* sin and cos of beta are advanced by rotation, ``beta[k+1] = beta[k] + delta`` with a short Taylor
  series of ``sin(delta)``, ``cos(delta)``, and re-synchronised with libm every 32 steps, which keeps
  them within about 1e-15 of ``math.sin(beta)`` while calling libm 32 times less often.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

_RESYNC = 32
_SMALL = 0.05  # |delta| above this: call libm instead of the series (never in practice at 500 Hz)


_I3 = 1.0 / 6.0
_I5 = 1.0 / 20.0
_I7 = 1.0 / 42.0
_I9 = 1.0 / 72.0
_I11 = 1.0 / 110.0
_I2 = 0.5
_I4 = 1.0 / 12.0
_I6 = 1.0 / 30.0
_I8 = 1.0 / 56.0
_I10 = 1.0 / 90.0


@nb.njit(cache=True, inline="always")
def _sincos_small(x):
    # Taylor series to x^11 / x^10 (Horner, multiplications only): error < 1e-19 for |x| <= 0.05.
    x2 = x * x
    s = x * (1.0 - x2 * _I3 * (1.0 - x2 * _I5 * (1.0 - x2 * _I7 * (1.0 - x2 * _I9 * (1.0 - x2 * _I11)))))
    c = 1.0 - x2 * _I2 * (1.0 - x2 * _I4 * (1.0 - x2 * _I6 * (1.0 - x2 * _I8 * (1.0 - x2 * _I10))))
    return s, c


@nb.njit(cache=True)
def gl_weights_nb(alpha, n):
    g = np.empty(n)
    g[0] = 1.0
    for j in range(n - 1):
        g[j + 1] = (1.0 - (1.0 + alpha) / (j + 1)) * g[j]
    return g


_FM = {"reassoc", "contract"}  # reorder sums only; keep inf/NaN semantics for divergence checks


@nb.njit(cache=True, fastmath=_FM)
def simulate_into(alpha, a, b, gl, d, kc, u, n, ts, memory, theta0, omega0, beta0, betad0,
                  theta, omega, beta, betad):
    """Simulate ``n`` samples into the four output arrays; return False if the run diverged.

    The servo recursion ``e[k] = c0 + cu*u[k] - sum_{j=1}^{M-1} q_j e[k-j]`` (Eq. 8 with
    ``q_j = Ts^-alpha g_j / (Ts^-alpha - a)``) runs in transposed direct form: the state ``z`` holds
    the pending memory sums, so each step is one vectorisable update instead of a serial dot product.
    Zero initial state is the rest history (e[j] = 0 for j < 0).
    """
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    g = gl_weights_nb(alpha, m)
    h = ts ** (-alpha)
    den = 1.0 / (h - a)
    nz = m - 1
    q = np.empty(nz + 1)
    for j in range(1, m):
        q[j - 1] = h * g[j] * den
    q[nz] = 0.0
    z = np.zeros(nz + 1)
    cu = b * den
    c0 = a * omega0 * den
    th = theta0
    bt = beta0
    bd = betad0
    sb = math.sin(bt)
    cb = math.cos(bt)
    ok = True
    for k in range(n):
        ek = c0 + cu * u[k] - z[0]
        # z_i <- z_{i+1} + q_i e[k]  (z_{nz} stays 0)
        for i in range(nz):
            z[i] = z[i + 1] + q[i] * ek
        w = omega0 + ek
        if k > 0:
            th = th + ts * w
        theta[k] = th
        omega[k] = w
        beta[k] = bt
        betad[k] = bd
        # pendulum: semi-implicit Euler (Eq. 9-11)
        bdd = -gl * sb - d * bd + kc * w * cb
        bd = bd + ts * bdd
        delta = ts * bd
        bt = bt + delta
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not (-_SMALL < delta < _SMALL):
            sb = math.sin(bt)
            cb = math.cos(bt)
        else:
            sd, cd = _sincos_small(delta)
            sb, cb = sb * cd + cb * sd, cb * cd - sb * sd
        if not (abs(bd) < 1e8 and abs(w) < 1e12):
            ok = False
            for j in range(k + 1, n):
                theta[j] = np.nan
                omega[j] = np.nan
                beta[j] = np.nan
                betad[j] = np.nan
            break
    return ok


@nb.njit(cache=True, parallel=True)
def batch_simulate(P, U, lengths, X0, ts, memory, theta, omega, beta, betad):
    """P: (np, 6); U: (ne, nmax); X0: (np, ne, 4); outputs (np, ne, nmax)."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        simulate_into(P[p, 0], P[p, 1], P[p, 2], P[p, 3], P[p, 4], P[p, 5], U[e], lengths[e], ts, memory,
                      X0[p, e, 0], X0[p, e, 1], X0[p, e, 2], X0[p, e, 3],
                      theta[p, e], omega[p, e], beta[p, e], betad[p, e])


@nb.njit(cache=True, parallel=True)
def batch_cost(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused simulation + Eq. 13 cost per (parameter set, experiment); inf where a run diverges.

    ``start[e]`` is the first sample that counts (transient exclusion). ``out``: (np, ne).
    """
    n_p = P.shape[0]
    n_e = U.shape[0]
    nmax = U.shape[1]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        n = lengths[e]
        alpha = P[p, 0]
        a = P[p, 1]
        if not (alpha > 0.0 and alpha <= 2.0 and a < 0.0 and P[p, 2] > 0.0 and P[p, 3] > 0.0
                and P[p, 4] >= 0.0 and math.isfinite(P[p, 5])):
            out[p, e] = np.inf
            continue
        th = np.empty(n)
        om = np.empty(n)
        be = np.empty(n)
        bd = np.empty(n)
        ok = simulate_into(alpha, a, P[p, 2], P[p, 3], P[p, 4], P[p, 5], U[e], n, ts, memory,
                           X0[p, e, 0], X0[p, e, 1], X0[p, e, 2], X0[p, e, 3], th, om, be, bd)
        if not ok:
            out[p, e] = np.inf
            continue
        s_th = 0.0
        s_be = 0.0
        for k in range(start[e], n):
            r1 = Yth[e, k] - th[k]
            r2 = Ybe[e, k] - be[k]
            s_th += r1 * r1
            s_be += r2 * r2
        c = w_theta * s_th + w_beta * s_be
        out[p, e] = c if math.isfinite(c) else np.inf
    _ = nmax
