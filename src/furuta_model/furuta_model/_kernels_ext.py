"""Compiled (numba) kernel of the *augmented* model: the reference discretisation plus effect terms.

Private: use :mod:`furuta_model.effects`. The extended parameter vector ``p`` (length :data:`N_FULL`)
has a fixed layout; an effect whose parameter holds its neutral value is switched off and the kernel
then computes exactly the arithmetic of :func:`furuta_model._kernels.simulate_into`:

=====  =======================  ==============================================================  =======
index  name                     term                                                            neutral
=====  =======================  ==============================================================  =======
0-5    alpha, a, b, gl, d, k    the paper's model (see :mod:`furuta_model.params`)              --
6      c_arm        [V]         servo: ``D^alpha w = a w + b (u - c_arm sg(w, EPS_ARM))``         0
7      c_pend       [rad/s^2]   pendulum: ``- c_pend sg(beta_dot, EPS_PEND)``                    0
8      dead_zone    [V]         ``u -> sign(u) max(|u| - dz, 0)``                              0
9      delay        [s]         ``u(t - tau)``, linear interpolation between samples            0
10     u_sat        [V]         ``u -> clip(u, -u_sat, u_sat)``                                  +inf
11     k_acc        [-]         pendulum: ``+ k_acc theta_ddot cos(beta)``                       0
12     k_cf         [-]         pendulum: ``+ k_cf omega^2 sin(beta) cos(beta)``                 0
13     r_react      [s^(1-alpha)] servo: ``+ r (beta_ddot cos(beta) - beta_dot^2 sin(beta))``    0
14     beta_off     [rad]       measured ``beta_m = beta + beta_off`` (x0 is in measured units)  0
15     grav_off     [rad]       pendulum: ``-gl sin(beta - grav_off)``                           0
16     u_off        [V]         ``u -> u + u_off`` (amplifier bias)                               0
=====  =======================  ==============================================================  =======

Smoothed sign: ``sg(x, eps) = x / sqrt(x^2 + eps^2)`` (algebraic sigmoid; vectorises, unlike tanh).

Input chain (order): delay -> offset -> saturation -> dead zone. ``u[j]`` for ``j < 0`` is ``u[0]``.

Time discretisation of the effect terms (explicit where the base model is explicit):

* arm Coulomb friction is linearly implicit in ``omega[k]`` (sg linearised at ``omega[k-1]``), which
  keeps the step stable for any ``c_arm`` with the sharp ``EPS_ARM``;
* ``theta_ddot[k] = (omega[k] - omega[k-1]) / Ts`` with ``omega[-1] = omega0``;
* the reaction on the arm at sample k uses ``beta_ddot[k-1]`` (0 at k = 0) and ``beta[k], beta_dot[k]``.

The small ``inline="always"`` functions (:func:`shape_input`, :func:`delayed_input`,
:func:`servo_step`, :func:`pendulum_accel`) are the effect terms; another kernel (closed loop,
multiple shooting) can call them sample by sample.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

N_BASE = 6
I_C_ARM = 6
I_C_PEND = 7
I_DEAD_ZONE = 8
I_DELAY = 9
I_U_SAT = 10
I_K_ACC = 11
I_K_CF = 12
I_R_REACT = 13
I_BETA_OFF = 14
I_GRAV_OFF = 15
I_U_OFF = 16
N_FULL = 17

#: Smoothing of sign(omega) in the arm friction, rad/s (fixed: not identified).
EPS_ARM = 0.05
#: Smoothing of sign(beta_dot) in the pendulum friction, rad/s (fixed: not identified).
EPS_PEND = 0.05

NEUTRAL = np.zeros(N_FULL)
NEUTRAL[I_U_SAT] = np.inf

_RESYNC = 32
_SMALL = 0.05
_FM = {"reassoc", "contract"}


@nb.njit(cache=True, inline="always")
def _sincos_small(x):
    x2 = x * x
    s = x * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0 * (1.0 - x2 / 110.0)))))
    c = 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0 * (1.0 - x2 / 56.0 * (1.0 - x2 / 90.0))))
    return s, c


@nb.njit(cache=True)
def gl_weights_nb(alpha, n):
    g = np.empty(n)
    g[0] = 1.0
    for j in range(n - 1):
        g[j + 1] = (1.0 - (1.0 + alpha) / (j + 1)) * g[j]
    return g


@nb.njit(cache=True, inline="always")
def smooth_sign(x, eps):
    """Smoothed sign ``x / sqrt(x^2 + eps^2)`` and its derivative (cheap, vectorisable)."""
    r = 1.0 / math.sqrt(x * x + eps * eps)
    s = x * r
    return s, eps * eps * r * r * r


@nb.njit(cache=True, inline="always")
def shape_input(v, u_off, u_sat, dz):
    """Static input chain after the delay: offset, saturation, dead zone (V -> V)."""
    v = v + u_off
    if v > u_sat:
        v = u_sat
    elif v < -u_sat:
        v = -u_sat
    if dz > 0.0:
        if v > dz:
            v = v - dz
        elif v < -dz:
            v = v + dz
        else:
            v = 0.0
    return v


@nb.njit(cache=True, inline="always")
def delayed_input(u, k, i_del, f_del):
    """``u(t_k - tau)`` with ``tau = (i_del + f_del) Ts``, linear interpolation, ``u[j<0] = u[0]``."""
    j0 = k - i_del
    a0 = u[j0] if j0 >= 0 else u[0]
    if f_del == 0.0:
        return a0
    j1 = j0 - 1
    a1 = u[j1] if j1 >= 0 else u[0]
    return (1.0 - f_del) * a0 + f_del * a1


@nb.njit(cache=True, inline="always")
def servo_step(rhs, den, h, a, b, c_arm, w_prev, e_prev):
    """Solve the GL step for ``e[k]`` given ``rhs = a w0 + b u_eff + reaction - h acc``.

    With arm Coulomb friction ``-b c_arm sg(w, EPS_ARM)`` the smoothed sign is linearised at ``w_prev``
    (linearly implicit Euler). ``den = 1 / (h - a)``.
    """
    if c_arm == 0.0:
        return rhs * den
    tq, sl = smooth_sign(w_prev, EPS_ARM)
    bc = b * c_arm
    return (rhs - bc * tq + bc * sl * e_prev) / (h - a + bc * sl)


@nb.njit(cache=True, inline="always")
def pendulum_accel(sb, cb, bd, w, wdot, gl, d, kc, c_pend, k_acc, k_cf, cgo, sgo):
    """beta_ddot of the augmented pendulum; ``cgo, sgo = cos, sin(grav_off)``."""
    sg = sb * cgo - cb * sgo
    bdd = -gl * sg - d * bd + kc * w * cb
    if c_pend != 0.0:
        bdd = bdd - c_pend * smooth_sign(bd, EPS_PEND)[0]
    if k_acc != 0.0:
        bdd = bdd + k_acc * wdot * cb
    if k_cf != 0.0:
        bdd = bdd + k_cf * w * w * sb * cb
    return bdd


@nb.njit(cache=True)
def params_valid(p):
    """Physical ranges of the extended vector (base as in the core; effects by sign)."""
    if not (p[0] > 0.0 and p[0] <= 2.0 and p[1] < 0.0 and p[2] > 0.0 and p[3] > 0.0
            and p[4] >= 0.0 and math.isfinite(p[5])):
        return False
    if not (p[I_C_ARM] >= 0.0 and p[I_C_PEND] >= 0.0 and p[I_DEAD_ZONE] >= 0.0 and p[I_DELAY] >= 0.0
            and p[I_U_SAT] > 0.0 and math.isfinite(p[I_DELAY])):
        return False
    for i in (I_C_ARM, I_C_PEND, I_DEAD_ZONE, I_K_ACC, I_K_CF, I_R_REACT, I_BETA_OFF, I_GRAV_OFF, I_U_OFF):
        if not math.isfinite(p[i]):
            return False
    return True


@nb.njit(cache=True, fastmath=_FM)
def simulate_ext_into(p, u, n, ts, memory, theta0, omega0, beta0, betad0, theta, omega, beta, betad):
    """Simulate ``n`` samples of the augmented model; return False if the run diverged.

    ``beta`` receives the *measured* pendulum angle (physical angle + ``beta_off``); ``beta0`` is in
    the same measured units.
    """
    alpha = p[0]
    a = p[1]
    b = p[2]
    gl = p[3]
    d = p[4]
    kc = p[5]
    c_arm = p[I_C_ARM]
    c_pend = p[I_C_PEND]
    dz = p[I_DEAD_ZONE]
    tau = p[I_DELAY]
    u_sat = p[I_U_SAT]
    k_acc = p[I_K_ACC]
    k_cf = p[I_K_CF]
    r_re = p[I_R_REACT]
    boff = p[I_BETA_OFF]
    goff = p[I_GRAV_OFF]
    u_off = p[I_U_OFF]
    cgo = math.cos(goff)
    sgo = math.sin(goff)
    # input chain, once per run (fast path: untouched when every input effect is off)
    input_on = tau != 0.0 or dz != 0.0 or u_off != 0.0 or u_sat < np.inf
    if input_on:
        sdel = tau / ts
        i_del = int(math.floor(sdel))
        f_del = sdel - i_del
        ue = np.empty(n)
        for k in range(n):
            ue[k] = shape_input(delayed_input(u, k, i_del, f_del), u_off, u_sat, dz)
    else:
        ue = u
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    g = gl_weights_nb(alpha, m)
    gr = np.empty(max(m - 1, 1))
    for j in range(1, m):
        gr[m - 1 - j] = g[j]
    h = ts ** (-alpha)
    den = 1.0 / (h - a)
    e = np.empty(n)
    th = theta0
    bt = beta0 - boff
    bd = betad0
    sb = math.sin(bt)
    cb = math.cos(bt)
    w_prev = omega0
    e_prev = 0.0
    bdd_prev = 0.0
    ok = True
    for k in range(n):
        kk = k if k < m - 1 else m - 1
        acc = 0.0
        base = m - 1 - kk
        for i in range(kk):
            acc += gr[base + i] * e[k - kk + i]
        if r_re != 0.0:
            rhs = a * omega0 + b * ue[k] + r_re * (bdd_prev * cb - bd * bd * sb) - h * acc
        else:
            rhs = a * omega0 + b * ue[k] - h * acc
        ek = servo_step(rhs, den, h, a, b, c_arm, w_prev, e_prev)
        e[k] = ek
        w = omega0 + ek
        if k > 0:
            th = th + ts * w
        theta[k] = th
        omega[k] = w
        beta[k] = bt + boff
        betad[k] = bd
        wdot = (w - w_prev) / ts
        bdd = pendulum_accel(sb, cb, bd, w, wdot, gl, d, kc, c_pend, k_acc, k_cf, cgo, sgo)
        bdd_prev = bdd
        w_prev = w
        e_prev = ek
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
def batch_simulate_ext(P, U, lengths, X0, ts, memory, theta, omega, beta, betad):
    """P: (np, N_FULL); U: (ne, nmax); X0: (np, ne, 4); outputs (np, ne, nmax), NaN if invalid."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        if not params_valid(P[p]):
            continue
        simulate_ext_into(P[p], U[e], lengths[e], ts, memory, X0[p, e, 0], X0[p, e, 1], X0[p, e, 2],
                          X0[p, e, 3], theta[p, e], omega[p, e], beta[p, e], betad[p, e])


@nb.njit(cache=True, parallel=True)
def batch_cost_ext(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused augmented simulation + Eq. 13 cost per (parameter set, experiment); inf if invalid/diverged."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        n = lengths[e]
        if not params_valid(P[p]):
            out[p, e] = np.inf
            continue
        th = np.empty(n)
        om = np.empty(n)
        be = np.empty(n)
        bd = np.empty(n)
        ok = simulate_ext_into(P[p], U[e], n, ts, memory, X0[p, e, 0], X0[p, e, 1], X0[p, e, 2],
                               X0[p, e, 3], th, om, be, bd)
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


_L = 8  # parameter sets simulated side by side in SIMD lanes (as in furuta_model._kernels)


@nb.njit(cache=True, fastmath=_FM)
def _lanes_cost_ext(P, p0, X0, e, u, n, yth, ybe, start, ts, memory, w_theta, w_beta, out, store, TH, BE):
    """Cost of extended parameter sets p0 .. p0+_L-1 on experiment e, side by side.

    Same maths as :func:`simulate_ext_into`. An effect is computed only if some lane of the group has
    it switched on (group-level fast path), so a group of base-model vectors costs what the base
    kernel costs. With ``store`` the predicted theta and (measured) beta go to ``TH[p, e, k]``,
    ``BE[p, e, k]`` (NaN for invalid or diverged sets).
    """
    n_p = P.shape[0]
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    nz = m - 1
    Q = np.zeros((nz + 1, _L))
    Z = np.zeros((nz + 1, _L))
    cu = np.empty(_L)
    c0 = np.empty(_L)
    dn = np.empty(_L)
    dd_ = np.empty(_L)
    w0 = np.empty(_L)
    gl = np.empty(_L)
    dd = np.empty(_L)
    kc = np.empty(_L)
    bc = np.zeros(_L)
    cp = np.zeros(_L)
    ka = np.zeros(_L)
    kf = np.zeros(_L)
    rr = np.zeros(_L)
    bo = np.zeros(_L)
    cg = np.ones(_L)
    sg = np.zeros(_L)
    th = np.empty(_L)
    bt = np.empty(_L)
    bd = np.empty(_L)
    sb = np.empty(_L)
    cb = np.empty(_L)
    ek = np.empty(_L)
    wp = np.empty(_L)
    ep = np.zeros(_L)
    bp = np.zeros(_L)
    sth = np.zeros(_L)
    sbe = np.zeros(_L)
    ww = np.empty(_L)
    sgr = np.empty(_L)
    bdv = np.empty(_L)
    bad = np.zeros(_L, dtype=np.bool_)
    f_arm = False
    f_pend = False
    f_acc = False
    f_cf = False
    f_re = False
    f_go = False
    f_in = False
    for l in range(_L):
        p = p0 + l
        if p >= n_p:
            p = n_p - 1
        if not params_valid(P[p]):
            bad[l] = True
        pl = P[p]
        if bad[l]:
            alpha, a, b, g_l, d_, k_ = 1.0, -1.0, 1.0, 1.0, 0.0, 0.0
        else:
            alpha, a, b, g_l, d_, k_ = pl[0], pl[1], pl[2], pl[3], pl[4], pl[5]
            bc[l] = b * pl[I_C_ARM]
            cp[l] = pl[I_C_PEND]
            ka[l] = pl[I_K_ACC]
            kf[l] = pl[I_K_CF]
            rr[l] = pl[I_R_REACT]
            bo[l] = pl[I_BETA_OFF]
            cg[l] = math.cos(pl[I_GRAV_OFF])
            sg[l] = math.sin(pl[I_GRAV_OFF])
            f_arm = f_arm or bc[l] != 0.0
            f_pend = f_pend or cp[l] != 0.0
            f_acc = f_acc or ka[l] != 0.0
            f_cf = f_cf or kf[l] != 0.0
            f_re = f_re or rr[l] != 0.0
            f_go = f_go or pl[I_GRAV_OFF] != 0.0
            f_in = f_in or (pl[I_DELAY] != 0.0 or pl[I_DEAD_ZONE] != 0.0 or pl[I_U_OFF] != 0.0
                            or pl[I_U_SAT] < np.inf)
        g = gl_weights_nb(alpha, m)
        h = ts ** (-alpha)
        den = 1.0 / (h - a)
        for j in range(1, m):
            Q[j - 1, l] = h * g[j] * den
        cu[l] = b * den
        dn[l] = den
        dd_[l] = h - a
        w0[l] = X0[p, e, 1]
        wp[l] = w0[l]
        c0[l] = a * w0[l] * den
        gl[l] = g_l
        dd[l] = d_
        kc[l] = k_
        th[l] = X0[p, e, 0]
        bt[l] = X0[p, e, 2] - bo[l]
        bd[l] = X0[p, e, 3]
        sb[l] = math.sin(bt[l])
        cb[l] = math.cos(bt[l])
    if f_in:
        UE = np.empty((n, _L))
        for l in range(_L):
            p = p0 + l
            if p >= n_p:
                p = n_p - 1
            pl = P[p]
            if bad[l]:
                for k in range(n):
                    UE[k, l] = 0.0
                continue
            sdel = pl[I_DELAY] / ts
            i_del = int(math.floor(sdel))
            f_del = sdel - i_del
            for k in range(n):
                UE[k, l] = shape_input(delayed_input(u, k, i_del, f_del), pl[I_U_OFF], pl[I_U_SAT],
                                       pl[I_DEAD_ZONE])
    else:
        UE = np.empty((1, _L))
    for k in range(n):
        if f_in:
            for l in range(_L):
                ek[l] = c0[l] + cu[l] * UE[k, l] - Z[0, l]
        else:
            uk = u[k]
            for l in range(_L):
                ek[l] = c0[l] + cu[l] * uk - Z[0, l]
        if f_re:
            for l in range(_L):
                ek[l] = ek[l] + rr[l] * (bp[l] * cb[l] - bd[l] * bd[l] * sb[l]) * dn[l]
        if f_arm:
            for l in range(_L):
                tq, sl = smooth_sign(wp[l], EPS_ARM)
                ek[l] = (ek[l] * dd_[l] + bc[l] * (sl * ep[l] - tq)) / (dd_[l] + bc[l] * sl)
        for i in range(nz):
            for l in range(_L):
                Z[i, l] = Z[i + 1, l] + Q[i, l] * ek[l]
        count = k >= start
        yt = yth[k]
        yb = ybe[k]
        for l in range(_L):
            w = w0[l] + ek[l]
            ww[l] = w
            if k > 0:
                th[l] = th[l] + ts * w
        if store:
            for l in range(_L):
                p = p0 + l
                if p < n_p:
                    TH[p, e, k] = th[l]
                    BE[p, e, k] = bt[l] + bo[l]
        for l in range(_L):
            if count:
                r1 = yt - th[l]
                r2 = yb - (bt[l] + bo[l])
                sth[l] += r1 * r1
                sbe[l] += r2 * r2
        if f_go:
            for l in range(_L):
                sgr[l] = sb[l] * cg[l] - cb[l] * sg[l]
        else:
            for l in range(_L):
                sgr[l] = sb[l]
        for l in range(_L):
            bdv[l] = -gl[l] * sgr[l] - dd[l] * bd[l] + kc[l] * ww[l] * cb[l]
        if f_pend:
            for l in range(_L):
                bdv[l] = bdv[l] - cp[l] * smooth_sign(bd[l], EPS_PEND)[0]
        if f_acc:
            for l in range(_L):
                bdv[l] = bdv[l] + ka[l] * ((ww[l] - wp[l]) / ts) * cb[l]
        if f_cf:
            for l in range(_L):
                bdv[l] = bdv[l] + kf[l] * ww[l] * ww[l] * sb[l] * cb[l]
        big = 0.0
        for l in range(_L):
            bdd = bdv[l]
            bp[l] = bdd
            wp[l] = ww[l]
            ep[l] = ek[l]
            bd[l] = bd[l] + ts * bdd
            delta = ts * bd[l]
            bt[l] = bt[l] + delta
            sd, cd = _sincos_small(delta)
            s_, c_ = sb[l], cb[l]
            sb[l] = s_ * cd + c_ * sd
            cb[l] = c_ * cd - s_ * sd
            big = max(big, abs(delta))
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not big < _SMALL:
            alldead = True
            for l in range(_L):
                if not (abs(bd[l]) < 1e8 and abs(th[l]) < 1e12 and abs(wp[l]) < 1e12
                        and math.isfinite(sth[l] + sbe[l])):
                    bad[l] = True
                    bd[l] = 0.0
                    bt[l] = 0.0
                    th[l] = 0.0
                    wp[l] = 0.0
                    bp[l] = 0.0
                    ep[l] = 0.0
                    for i in range(nz + 1):
                        Z[i, l] = 0.0
                alldead = alldead and bad[l]
                sb[l] = math.sin(bt[l])
                cb[l] = math.cos(bt[l])
            if alldead:
                break
    for l in range(_L):
        p = p0 + l
        if p < n_p:
            c = w_theta * sth[l] + w_beta * sbe[l]
            out[p, e] = c if (not bad[l] and math.isfinite(c)) else np.inf
            if store and not (not bad[l] and math.isfinite(c)):
                for k in range(n):
                    TH[p, e, k] = np.nan
                    BE[p, e, k] = np.nan


@nb.njit(cache=True, parallel=True)
def batch_cost_lanes(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """As :func:`batch_cost_ext`, parameter sets in groups of _L SIMD lanes (the fast path)."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    n_c = (n_p + _L - 1) // _L
    d3 = np.zeros((1, 1, 1))
    for idx in nb.prange(n_c * n_e):
        c = idx // n_e
        e = idx % n_e
        _lanes_cost_ext(P, c * _L, X0, e, U[e], lengths[e], Yth[e], Ybe[e], start[e], ts, memory,
                        w_theta, w_beta, out, False, d3, d3)


@nb.njit(cache=True, parallel=True)
def batch_simulate_lanes(P, U, lengths, X0, ts, memory, TH, BE):
    """Predicted theta and measured beta ``(np, ne, nmax)`` in SIMD lanes; NaN rows where invalid.

    Samples past each length are left untouched (pre-fill with NaN).
    """
    n_p = P.shape[0]
    n_e = U.shape[0]
    n_c = (n_p + _L - 1) // _L
    out = np.empty((n_p, n_e))
    st = np.zeros(n_e, dtype=np.int64)
    for idx in nb.prange(n_c * n_e):
        c = idx // n_e
        e = idx % n_e
        _lanes_cost_ext(P, c * _L, X0, e, U[e], lengths[e], U[e], U[e], st[e], ts, memory,
                        1.0, 1.0, out, True, TH, BE)


@nb.njit(cache=True)
def input_chain(p, u, ts, out):
    """The effective input ``out[k]`` (V) of the augmented model for commanded ``u`` (delay, offset,
    saturation, dead zone), exactly as :func:`simulate_ext_into` applies it."""
    sdel = p[I_DELAY] / ts
    i_del = int(math.floor(sdel))
    f_del = sdel - i_del
    for k in range(u.size):
        out[k] = shape_input(delayed_input(u, k, i_del, f_del), p[I_U_OFF], p[I_U_SAT], p[I_DEAD_ZONE])
