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
    # Taylor series to x^7 / x^8 (Horner, multiplications only): relative error < 2e-16 for
    # |x| <= 0.05, i.e. |beta_dot| <= 25 rad/s at 500 Hz; faster rates fall back to libm.
    x2 = x * x
    s = x * (1.0 - x2 * _I3 * (1.0 - x2 * _I5 * (1.0 - x2 * _I7)))
    c = 1.0 - x2 * _I2 * (1.0 - x2 * _I4 * (1.0 - x2 * _I6 * (1.0 - x2 * _I8)))
    return s, c


@nb.njit(cache=True)
def gl_weights_nb(alpha, n):
    g = np.empty(n)
    g[0] = 1.0
    for j in range(n - 1):
        g[j + 1] = (1.0 - (1.0 + alpha) / (j + 1)) * g[j]
    return g


_FM = {"reassoc", "contract"}  # reorder sums only; keep inf/NaN semantics for divergence checks


@nb.njit(cache=True, inline="always")
def _valid(P, p):
    return (P[p, 0] > 0.0 and P[p, 0] <= 2.0 and P[p, 1] < 0.0 and P[p, 2] > 0.0 and P[p, 3] > 0.0
            and P[p, 4] >= 0.0 and math.isfinite(P[p, 5]) and math.isfinite(P[p, 1])
            and math.isfinite(P[p, 2]) and math.isfinite(P[p, 3]) and math.isfinite(P[p, 4]))


@nb.njit(cache=True)
def _lane_setup(P, p, X0, e, m, ts):
    """Servo filter taps and initial state of parameter set p on experiment e; ok=False if unphysical."""
    ok = _valid(P, p)
    if ok:
        alpha, a, b, gl, d, kc = P[p, 0], P[p, 1], P[p, 2], P[p, 3], P[p, 4], P[p, 5]
    else:
        alpha, a, b, gl, d, kc = 1.0, -1.0, 1.0, 1.0, 0.0, 0.0
    g = gl_weights_nb(alpha, m)
    h = ts ** (-alpha)
    den = 1.0 / (h - a)
    q = np.zeros(m)
    for j in range(1, m):
        q[j - 1] = h * g[j] * den
    w0 = X0[p, e, 1]
    return ok, q, b * den, a * w0 * den, w0, gl, d, kc, X0[p, e, 0], X0[p, e, 2], X0[p, e, 3]


@nb.njit(cache=True, fastmath=_FM)
def _z_update(z, q, nz, ek):
    # transposed direct form: z_i <- z_{i+1} + q_i e[k] (z_{nz} stays 0). Kept out of numba's IR
    # inlining so that LLVM sees a plain loop and vectorises it (inlined, it stayed scalar: 3x slower).
    for i in range(nz):
        z[i] = z[i + 1] + q[i] * ek


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _step(k, uk, z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb):
    """One sample of the reference discretisation.

    Consumes u[k]; returns theta[k], omega[k], beta[k], then the pendulum state advanced to k+1:
    beta, ``dl = Ts*beta_dot`` (carried scaled, so no division sits on the serial chain), sin, cos.
    ``z`` is updated in place. Eq. 10-11 rearranged, with ``c_d = 1 - Ts d``, ``c_g = Ts^2 gl``,
    ``c_k = Ts^2 k``: ``Ts*betad[k+1] = c_d Ts*betad[k] + c_k omega[k] cos(beta[k]) - c_g sin(beta[k])``.
    """
    ek = c0 + cu * uk - z[0]
    _z_update(z, q, nz, ek)
    w = w0 + ek
    if k > 0:
        th = th + ts * w
    bk = bt
    dl = c_d * dl + (c_k * w) * cb - c_g * sb
    bt = bt + dl
    sd, cd = _sincos_small(dl)
    sb, cb = sb * cd + cb * sd, cb * cd - sb * sd
    return th, w, bk, bt, dl, sb, cb


@nb.njit(cache=True, inline="always")
def _healthy(th, dl, acc):
    # dl = Ts*beta_dot: |beta_dot| < 1e8 rad/s at any Ts below 1e4 s
    return abs(dl) < 1e4 and abs(th) < 1e12 and math.isfinite(acc)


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
    P = np.array([[alpha, a, b, gl, d, kc]])
    X0 = np.array([[[theta0, omega0, beta0, betad0]]])
    ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, 0, X0, 0, m, ts)
    z = np.zeros(m)
    nz = m - 1
    c_d, c_g, c_k = 1.0 - ts * d, ts * ts * gl, ts * ts * kc
    inv_ts = 1.0 / ts
    dl = ts * bd
    sb = math.sin(bt)
    cb = math.cos(bt)
    for k in range(n):
        bd_k = dl * inv_ts if k > 0 else bd
        th, w, bk, bt, dl, sb, cb = _step(k, u[k], z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb)
        theta[k] = th
        omega[k] = w
        beta[k] = bk
        betad[k] = bd_k
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not abs(dl) < _SMALL:
            if not (abs(dl) < 1e4 and abs(th) < 1e12 and abs(w) < 1e12):
                ok = False
                for j in range(k + 1, n):
                    theta[j] = np.nan
                    omega[j] = np.nan
                    beta[j] = np.nan
                    betad[j] = np.nan
                break
            sb = math.sin(bt)
            cb = math.cos(bt)
    if ok and not (abs(dl) < 1e4 and abs(th) < 1e12):
        ok = False
    return ok


@nb.njit(cache=True, fastmath=_FM)
def _cost_one(P, p, X0, e, u, n, yth, ybe, start, ts, memory, w_theta, w_beta):
    """Eq. 13 cost of parameter set p on experiment e without storing the trajectory; inf if invalid."""
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, p, X0, e, m, ts)
    if not ok:
        return np.inf
    z = np.zeros(m)
    nz = m - 1
    c_d, c_g, c_k = 1.0 - ts * d, ts * ts * gl, ts * ts * kc
    dl = ts * bd
    sb = math.sin(bt)
    cb = math.cos(bt)
    acc = 0.0
    for k in range(n):
        th, w, bk, bt, dl, sb, cb = _step(k, u[k], z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb)
        if k >= start:
            acc += w_theta * (yth[k] - th) ** 2 + w_beta * (ybe[k] - bk) ** 2
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not abs(dl) < _SMALL:
            if not _healthy(th, dl, acc):
                return np.inf
            sb = math.sin(bt)
            cb = math.cos(bt)
    if not _healthy(th, dl, acc):
        return np.inf
    return acc


@nb.njit(cache=True, parallel=True)
def batch_simulate(P, U, lengths, X0, ts, memory, theta, omega, beta, betad):
    """P: (np, 6); U: (ne, nmax); X0: (np, ne, 4); outputs (np, ne, nmax); unphysical sets stay NaN."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        if _valid(P, p):
            simulate_into(P[p, 0], P[p, 1], P[p, 2], P[p, 3], P[p, 4], P[p, 5], U[e], lengths[e], ts, memory,
                          X0[p, e, 0], X0[p, e, 1], X0[p, e, 2], X0[p, e, 3],
                          theta[p, e], omega[p, e], beta[p, e], betad[p, e])


@nb.njit(cache=True, parallel=True)
def batch_cost(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused simulation + Eq. 13 cost per (parameter set, experiment); inf where invalid or diverged.

    ``start[e]`` is the first sample that counts (transient exclusion). ``out``: (np, ne).
    One serial simulation per (set, experiment) unit, units in parallel: the recursion is
    latency-bound, so two threads on the two cores overlap best this way (measured: interleaving
    four sets per unit was slower).
    """
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        out[p, e] = _cost_one(P, p, X0, e, U[e], lengths[e], Yth[e], Ybe[e], start[e], ts, memory,
                              w_theta, w_beta)
