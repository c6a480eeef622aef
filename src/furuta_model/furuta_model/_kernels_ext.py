"""Compiled (numba) kernel of the *augmented* model: the reference discretisation plus effect terms.

Private: use :mod:`furuta_model.effects`. The extended parameter vector ``p`` (length :data:`N_FULL`)
has a fixed layout; an effect whose parameter holds its neutral value is switched off and the kernel
then computes exactly the arithmetic of :func:`furuta_model._kernels.simulate_into`:

=====  =======================  ==============================================================  =======
index  name                     term                                                            neutral
=====  =======================  ==============================================================  =======
0-5    alpha, a, b, gl, d, k    the paper's model (see :mod:`furuta_model.params`)              --
6      c_arm        [V]         servo: ``D^alpha w = a w + b (u - c_arm tanh(w / EPS_ARM))``    0
7      c_pend       [rad/s^2]   pendulum: ``- c_pend tanh(beta_dot / EPS_PEND)``                0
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

Input chain (order): delay -> offset -> saturation -> dead zone. ``u[j]`` for ``j < 0`` is ``u[0]``.

Time discretisation of the effect terms (explicit where the base model is explicit):

* arm Coulomb friction is linearly implicit in ``omega[k]`` (tanh linearised at ``omega[k-1]``), which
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

    With arm Coulomb friction ``-b c_arm tanh(w / EPS_ARM)`` the tanh is linearised at ``w_prev``
    (linearly implicit Euler). ``den = 1 / (h - a)``.
    """
    if c_arm == 0.0:
        return rhs * den
    tq = math.tanh(w_prev / EPS_ARM)
    sl = (1.0 - tq * tq) / EPS_ARM
    bc = b * c_arm
    return (rhs - bc * tq + bc * sl * e_prev) / (h - a + bc * sl)


@nb.njit(cache=True, inline="always")
def pendulum_accel(sb, cb, bd, w, wdot, gl, d, kc, c_pend, k_acc, k_cf, cgo, sgo):
    """beta_ddot of the augmented pendulum; ``cgo, sgo = cos, sin(grav_off)``."""
    sg = sb * cgo - cb * sgo
    bdd = -gl * sg - d * bd + kc * w * cb
    if c_pend != 0.0:
        bdd = bdd - c_pend * math.tanh(bd / EPS_PEND)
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
