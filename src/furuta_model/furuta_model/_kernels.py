"""Compiled (numba) kernels of the reference discretisation. Private: use :mod:`furuta_model.hybrid`.

The maths is exactly that of :func:`furuta_model.hybrid.simulate_reference`; two things make it fast:

* the GL memory sum is a contiguous dot product (vectorised by LLVM), against reversed weights;
* sin and cos of beta are advanced by rotation, ``beta[k+1] = beta[k] + delta`` with a short Taylor
  series of ``sin(delta)``, ``cos(delta)``, and re-synchronised with libm every 32 steps, which keeps
  them within about 1e-15 of ``math.sin(beta)`` while calling libm 32 times less often.

:func:`batch_cost` (the optimizer's hot call) lays the batch out across parameter sets instead: one
unit of work is one experiment and up to :data:`LANES` sets ("lanes"), the set index innermost, so LLVM
vectorises the pendulum across sets. Per block of :data:`BLOCK` samples it first runs the servo of each
lane (linear, independent of the pendulum: ``T_SERVO`` samples per pass over the memory taps, a chain
of FMAs in the order of the one-sample update), then the pendulum and the cost of all lanes sample by
sample. The serial chain of one (set, experiment) pair is latency-bound; 16 lanes side by side are not.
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


#: parameter sets per unit of work of :func:`batch_cost` (rounded to a multiple of 4: AVX2 lanes)
LANES = 16
#: samples per block: the servo of every lane runs a block ahead of the pendulum
BLOCK = 64
#: servo samples per pass over the memory taps (the taps are loaded once for T_SERVO samples)
T_SERVO = 4

# rows of the lane-state array S[field, lane] of _batch_unit
_F_TH, _F_BT, _F_DL, _F_SB, _F_CB, _F_ACC, _F_W0, _F_CD, _F_CG, _F_CK, _F_OK = range(11)
_NF = 11


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _servo_lead(Z, Q, l, c0, cu, u0, u1, u2, u3):
    # e[k..k+3] of lane l from its pending sums: a small triangular solve on the leading taps
    q0, q1, q2 = Q[l, 0], Q[l, 1], Q[l, 2]
    e0 = c0 + cu * u0 - Z[l, 0]
    e1 = c0 + cu * u1 - (Z[l, 1] + q0 * e0)
    e2 = c0 + cu * u2 - ((Z[l, 2] + q1 * e0) + q0 * e1)
    e3 = c0 + cu * u3 - (((Z[l, 3] + q2 * e0) + q1 * e1) + q0 * e2)
    return e0, e1, e2, e3


@nb.njit(cache=True, fastmath=_FM)
def _servo_block(Z, Q, nz, CU, C0, u, k0, k1, E, L):
    """Servo of every lane over samples [k0, k1): ``E[k - k0, l] = e[k]``; ``Z[l]`` holds the pending
    memory sums of lane l (the transposed direct form of :func:`simulate_into`).

    Four samples per pass over the taps: ``z_i <- z_{i+4} + q_{i+3} e0 + q_{i+2} e1 + q_{i+1} e2 + q_i e3``,
    summed in this order, which is the order of four one-sample updates ``z_i <- z_{i+1} + q_i e``
    (rows of ``Z`` and ``Q`` are zero past ``nz``, so ``z_{nz}`` stays 0). The tap loop is the
    vectorised one; four lanes go through it together, so that their serial chains (e0 -> e1 -> e2
    -> e3 -> the leading taps) overlap. Lanes that are not live have zero taps and gains: they give 0.
    """
    for l in range(0, L, 4):
        la, lb, lc, ld = l, l + 1, l + 2, l + 3
        k = k0
        while k + T_SERVO <= k1:
            u0, u1, u2, u3 = u[k], u[k + 1], u[k + 2], u[k + 3]
            a0, a1, a2, a3 = _servo_lead(Z, Q, la, C0[la], CU[la], u0, u1, u2, u3)
            b0, b1, b2, b3 = _servo_lead(Z, Q, lb, C0[lb], CU[lb], u0, u1, u2, u3)
            c0, c1, c2, c3 = _servo_lead(Z, Q, lc, C0[lc], CU[lc], u0, u1, u2, u3)
            d0, d1, d2, d3 = _servo_lead(Z, Q, ld, C0[ld], CU[ld], u0, u1, u2, u3)
            for i in range(nz):
                Z[la, i] = (((Z[la, i + 4] + Q[la, i + 3] * a0) + Q[la, i + 2] * a1) + Q[la, i + 1] * a2) + Q[la, i] * a3
                Z[lb, i] = (((Z[lb, i + 4] + Q[lb, i + 3] * b0) + Q[lb, i + 2] * b1) + Q[lb, i + 1] * b2) + Q[lb, i] * b3
                Z[lc, i] = (((Z[lc, i + 4] + Q[lc, i + 3] * c0) + Q[lc, i + 2] * c1) + Q[lc, i + 1] * c2) + Q[lc, i] * c3
                Z[ld, i] = (((Z[ld, i + 4] + Q[ld, i + 3] * d0) + Q[ld, i + 2] * d1) + Q[ld, i + 1] * d2) + Q[ld, i] * d3
            j = k - k0
            E[j, la], E[j + 1, la], E[j + 2, la], E[j + 3, la] = a0, a1, a2, a3
            E[j, lb], E[j + 1, lb], E[j + 2, lb], E[j + 3, lb] = b0, b1, b2, b3
            E[j, lc], E[j + 1, lc], E[j + 2, lc], E[j + 3, lc] = c0, c1, c2, c3
            E[j, ld], E[j + 1, ld], E[j + 2, ld], E[j + 3, ld] = d0, d1, d2, d3
            k += T_SERVO
        for ll in range(l, l + 4):
            cu = CU[ll]
            c0 = C0[ll]
            for kk in range(k, k1):
                ek = c0 + cu * u[kk] - Z[ll, 0]
                for i in range(nz):
                    Z[ll, i] = Z[ll, i + 1] + Q[ll, i] * ek
                E[kk - k0, ll] = ek


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _pendulum_lane(S, E, j, l, k, ts):
    # the pendulum half of _step for lane l at sample k (its e[k] in E[j, l]); returns theta, beta, dl
    w = S[_F_W0, l] + E[j, l]
    th = S[_F_TH, l]
    if k > 0:
        th = th + ts * w
    S[_F_TH, l] = th
    bk = S[_F_BT, l]
    sb = S[_F_SB, l]
    cb = S[_F_CB, l]
    dl = S[_F_CD, l] * S[_F_DL, l] + (S[_F_CK, l] * w) * cb - S[_F_CG, l] * sb
    S[_F_BT, l] = bk + dl
    S[_F_DL, l] = dl
    sd, cd = _sincos_small(dl)
    S[_F_SB, l] = sb * cd + cb * sd
    S[_F_CB, l] = cb * cd - sb * sd
    return th, bk, dl


@nb.njit(cache=True, inline="always")
def _check_lanes(S, E, Z, Q, CU, C0, L, sync):
    """After a sample: stop diverged lanes (neutral state and servo, reported inf), resync sin/cos of the others
    (every lane at the resync sample, else those with ``|Ts beta_dot| >= _SMALL``), as _cost_one does."""
    for l in range(L):
        dl = S[_F_DL, l]
        if S[_F_OK, l] != 0.0 and (sync or not abs(dl) < _SMALL):
            if _healthy(S[_F_TH, l], dl, S[_F_ACC, l]):
                S[_F_SB, l] = math.sin(S[_F_BT, l])
                S[_F_CB, l] = math.cos(S[_F_BT, l])
            else:
                for f in range(_NF):
                    S[f, l] = 0.0
                S[_F_CB, l] = 1.0
                S[_F_CD, l] = 1.0
                for j in range(E.shape[0]):
                    E[j, l] = 0.0
                for i in range(Z.shape[1]):
                    Z[l, i] = 0.0
                    Q[l, i] = 0.0
                CU[l] = 0.0
                C0[l] = 0.0


@nb.njit(cache=True, fastmath=_FM)
def _pendulum_block(S, E, Z, Q, CU, C0, L, k0, k1, ts, yth, ybe, start, w_theta, w_beta):
    """Pendulum and cost of all L lanes over samples [k0, k1) (``E[k - k0, l]`` = e[k] of lane l).

    After the resync sample, or a sample where a lane has ``|Ts beta_dot| >= _SMALL``, the lanes are
    looked at (:func:`_check_lanes`), as :func:`_cost_one` does. The lane loops (the vectorised ones)
    have no branch on the lane: the cost term is its own loop, not a conditional store (AVX2 would
    mask it, slowly).
    """
    for k in range(k0, k1):
        j = k - k0
        yt = yth[k]
        yb = ybe[k]
        nbig = 0
        if k >= start:
            for l in range(L):
                th, bk, dl = _pendulum_lane(S, E, j, l, k, ts)
                S[_F_ACC, l] += w_theta * (yt - th) ** 2 + w_beta * (yb - bk) ** 2
                nbig += 0 if abs(dl) < _SMALL else 1
        else:
            for l in range(L):
                th, bk, dl = _pendulum_lane(S, E, j, l, k, ts)
                nbig += 0 if abs(dl) < _SMALL else 1
        sync = (k & (_RESYNC - 1)) == _RESYNC - 1
        if nbig > 0 or sync:
            _check_lanes(S, E, Z, Q, CU, C0, L, sync)


@nb.njit(cache=True)
def _lanes_setup(P, p0, n_real, X0, e, m, ts, L, Z, Q, CU, C0, S):
    """Taps, servo constants and initial states of sets p0.. p0+n_real-1 on experiment e.

    Invalid sets and padding lanes get neutral values (zero input gain, taps and state): they
    compute harmless zeros, and ``S[_F_OK]`` = 0 reports them as inf.
    """
    for l in range(L):
        for f in range(_NF):
            S[f, l] = 0.0
        S[_F_CB, l] = 1.0
        S[_F_CD, l] = 1.0
        if l < n_real and _valid(P, p0 + l):
            ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, p0 + l, X0, e, m, ts)
            for i in range(m - 1):
                Q[l, i] = q[i]
            CU[l] = cu
            C0[l] = c0
            S[_F_W0, l] = w0
            S[_F_CD, l] = 1.0 - ts * d
            S[_F_CG, l] = ts * ts * gl
            S[_F_CK, l] = ts * ts * kc
            S[_F_TH, l] = th
            S[_F_BT, l] = bt
            S[_F_DL, l] = ts * bd
            S[_F_SB, l] = math.sin(bt)
            S[_F_CB, l] = math.cos(bt)
            S[_F_OK, l] = 1.0


@nb.njit(cache=True, fastmath=_FM)
def _batch_unit(P, p0, n_real, X0, e, u, n, yth, ybe, start, ts, m, w_theta, w_beta, L, res):
    """Eq. 13 cost of sets p0 .. p0+n_real-1 on experiment e into ``res``; the arithmetic of
    :func:`_cost_one` lane by lane (sums in the same order up to FMA contraction), inf where invalid
    or diverged."""
    nz = m - 1
    Z = np.zeros((L, nz + T_SERVO + 1))
    Q = np.zeros((L, nz + T_SERVO + 1))
    CU = np.zeros(L)
    C0 = np.zeros(L)
    S = np.empty((_NF, L))
    E = np.zeros((BLOCK, L))
    _lanes_setup(P, p0, n_real, X0, e, m, ts, L, Z, Q, CU, C0, S)
    for k0 in range(0, n, BLOCK):
        k1 = min(k0 + BLOCK, n)
        _servo_block(Z, Q, nz, CU, C0, u, k0, k1, E, L)
        _pendulum_block(S, E, Z, Q, CU, C0, L, k0, k1, ts, yth, ybe, start, w_theta, w_beta)
    for l in range(n_real):
        if S[_F_OK, l] != 0.0 and _healthy(S[_F_TH, l], S[_F_DL, l], S[_F_ACC, l]):
            res[l] = S[_F_ACC, l]
        else:
            res[l] = np.inf


@nb.njit(cache=True, parallel=True)
def batch_cost(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused simulation + Eq. 13 cost per (parameter set, experiment); inf where invalid or diverged.

    ``start[e]`` is the first sample that counts (transient exclusion). ``out``: (np, ne).
    Units of work are (experiment, up to :data:`LANES` sets), vectorised across the sets
    (:func:`_batch_unit`), in parallel; the sets are split evenly over the units of an experiment.
    Each entry equals :func:`_cost_one` of its pair to rounding (FMA contraction may differ).
    """
    n_p = P.shape[0]
    n_e = U.shape[0]
    if n_p == 0:
        return
    n_c = (n_p + LANES - 1) // LANES
    per = (n_p + n_c - 1) // n_c
    L = (per + 3) // 4 * 4
    for idx in nb.prange(n_e * n_c):
        e = idx // n_c
        p0 = (idx % n_c) * per
        nr = min(per, n_p - p0)
        n = lengths[e]
        m = min(memory, n) if memory > 0 else n
        if m < 1:
            m = 1
        res = np.empty(nr)
        _batch_unit(P, p0, nr, X0, e, U[e], n, Yth[e], Ybe[e], start[e], ts, m, w_theta, w_beta, L, res)
        for l in range(nr):
            out[p0 + l, e] = res[l]


@nb.njit(cache=True, parallel=True)
def batch_cost_serial(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """The reference for :func:`batch_cost`: one serial :func:`_cost_one` per (set, experiment) pair,
    pairs in parallel (the layout before the lanes; kept for tests and the benchmark)."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        out[p, e] = _cost_one(P, p, X0, e, U[e], lengths[e], Yth[e], Ybe[e], start[e], ts, memory,
                              w_theta, w_beta)
