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

The effect terms in the equations are written once, in ``furuta_model._kernels.gl_step``, the one GL
step, which the paper's ``_kernels._step`` compiles with every coefficient 0 (the terms fold away);
the terms registered as expressions enter through the hook block below (``runtime_terms``: a servo
voltage and a pendulum acceleration; :mod:`furuta_model.runtime_kernels` compiles this source again
with the block generated, the parameters at ``p[N_FULL + i]``);
:func:`step_ext` is that step plus the state the terms carry (beta_dot, beta_ddot). This module holds the
extended vector's layout, the input chain (:func:`shape_input` / :func:`delayed_input`, before the
step) and the trajectory and cost loops.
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
#: The parameters this kernel has a term for -> their index in ``p`` (the registry's free-run view,
#: :data:`furuta_model.registry.EFFECTS`, takes each effect's index from here; an effect registered
#: with a parameter not listed has no term in this kernel and is refused where the kernel would run).
PARAM_INDEX: dict[str, int] = {"c_arm": I_C_ARM, "c_pend": I_C_PEND, "dead_zone": I_DEAD_ZONE, "delay": I_DELAY,
                               "u_sat": I_U_SAT, "k_acc": I_K_ACC, "k_cf": I_K_CF, "r_react": I_R_REACT,
                               "beta_off": I_BETA_OFF, "grav_off": I_GRAV_OFF, "u_off": I_U_OFF}

# the one GL step (with every term), the smoothed sign, resync period and GL weights are the core
# kernel's own, so both stay in step
from ._kernels import (_FM, pd_command, _RESYNC, _SMALL, EPS_ARM, EPS_PEND, gl_step, gl_weights_nb,  # noqa: E402,F401
                       smooth_sign)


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


@nb.njit(cache=True)
def input_chain(p, u, ts, out):
    """The effective input ``out[k]`` (V) of the augmented model for commanded ``u`` (delay, offset,
    saturation, dead zone), exactly as :func:`simulate_ext_into` applies it."""
    sdel = p[I_DELAY] / ts
    i_del = int(math.floor(sdel))
    f_del = sdel - i_del
    for k in range(u.size):
        out[k] = shape_input(delayed_input(u, k, i_del, f_del), p[I_U_OFF], p[I_U_SAT], p[I_DEAD_ZONE])


# -- the terms registered with an expression (registry.FreeRun.kernel) ---------------------------------
# furuta_model.kernel_terms compiles this module's source again with this block generated from the
# registrations (each term's expression, its parameter at p[N_FULL + i]); here there are none, so the
# loops below compile them away (N_RUNTIME is a compile-time constant).
N_RUNTIME = 0


@nb.njit(cache=True, inline="always", fastmath=_FM)
def runtime_terms(p, theta, omega, beta, beta_dot, u):
    """The registered terms at sample k: ``(servo voltage, pendulum acceleration)`` added to the
    effective input u[k] (V) and to beta_ddot (rad/s^2), from theta[k-1], omega[k-1], beta[k],
    beta_dot[k] (physical beta) and the effective input u[k]."""
    return 0.0, 0.0


@nb.njit(cache=True, inline="always")
def runtime_valid(p):
    """The registered terms' parameters are finite (and >= 0 where their bounds are)."""
    return True
# -- end of the registered terms ----------------------------------------------------------------------


@nb.njit(cache=True)
def params_valid(p):
    """Physical ranges of the extended vector (base as in the core; effects by sign)."""
    if not (p[0] > 0.0 and p[0] <= 2.0 and p[1] < 0.0 and p[2] > 0.0 and p[3] > 0.0
            and p[4] >= 0.0 and math.isfinite(p[5]) and math.isfinite(p[1]) and math.isfinite(p[2])
            and math.isfinite(p[3]) and math.isfinite(p[4])):
        return False
    if not (p[I_C_ARM] >= 0.0 and p[I_C_PEND] >= 0.0 and p[I_DEAD_ZONE] >= 0.0 and p[I_DELAY] >= 0.0
            and p[I_U_SAT] > 0.0 and math.isfinite(p[I_DELAY])):
        return False
    for i in (I_C_ARM, I_C_PEND, I_DEAD_ZONE, I_K_ACC, I_K_CF, I_R_REACT, I_BETA_OFF, I_GRAV_OFF, I_U_OFF):
        if not math.isfinite(p[i]):
            return False
    return runtime_valid(p)


@nb.njit(cache=True, inline="always", fastmath=_FM)
def step_ext(k, uk, z, q, cu, c0, w0, gl, d, kc, ts, th, bt, bd, dlp, sb, cb,
             bc, hma, den, c_pend, k_acc, k_cf, r_re, cgo, sgo, w_prev, e_prev, bdd_prev, x_acc):
    """One sample of the augmented model: ``furuta_model._kernels.gl_step`` (the one GL step, whose
    effect terms these coefficients switch on) plus the state the effect terms carry.

    ``uk`` is the effective input (after :func:`shape_input`), ``bc = b c_arm``, ``hma = h - a``,
    ``den = 1/(h - a)``, ``dlp = Ts*beta_dot[k]`` (carried, as in the core kernel), ``x_acc`` the
    registered terms' pendulum acceleration (:func:`runtime_terms`). Returns
    ``theta[k], omega[k], beta[k], beta_dot[k]`` (physical beta), the pendulum state advanced to k+1
    (beta, beta_dot, Ts*beta_dot, sin, cos), ``|delta|``, and ``e[k]``, ``beta_ddot[k]`` for the next step's
    friction and reaction terms. Every term whose coefficient is 0 is skipped, so the neutral vector
    computes exactly the base step.
    """
    t2 = ts * ts
    th, w, bk, bt, delta, sb, cb, ek = gl_step(k, uk, z, q, cu, c0, w0, 1.0 - ts * d, t2 * gl, t2 * kc, ts,
                                               th, bt, dlp, sb, cb, bd, bc, hma, den, c_pend, k_acc, k_cf,
                                               r_re, cgo, sgo, w_prev, e_prev, bdd_prev, x_acc)
    bdk = bd
    bd = delta / ts
    bdd = (bd - bdk) / ts if r_re != 0.0 else 0.0
    return th, w, bk, bdk, bt, bd, delta, sb, cb, abs(delta), ek, bdd


@nb.njit(cache=True, inline="always")
def _healthy(th, bd, w, acc):
    return abs(bd) < 1e8 and abs(th) < 1e12 and abs(w) < 1e12 and math.isfinite(acc)


@nb.njit(cache=True)
def _prepare(p, u, n, ts, memory, omega0):
    """Servo taps, effect coefficients and the shaped input of one run (shared by the two loops)."""
    alpha, a, b, gl, d, kc = p[0], p[1], p[2], p[3], p[4], p[5]
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    g = gl_weights_nb(alpha, m)
    h = ts ** (-alpha)
    den = 1.0 / (h - a)
    q = np.zeros(m)
    for j in range(1, m):
        q[j - 1] = h * g[j] * den
    cu = b * den
    c0 = a * omega0 * den
    z = np.zeros(m)
    nz = m - 1
    bc = b * p[I_C_ARM]
    hma = h - a
    c_pend = p[I_C_PEND]
    k_acc = p[I_K_ACC]
    k_cf = p[I_K_CF]
    r_re = p[I_R_REACT]
    boff = p[I_BETA_OFF]
    goff = p[I_GRAV_OFF]
    cgo = math.cos(goff)
    sgo = math.sin(goff)
    input_on = p[I_DELAY] != 0.0 or p[I_DEAD_ZONE] != 0.0 or p[I_U_OFF] != 0.0 or p[I_U_SAT] < np.inf
    if input_on:
        ue = np.empty(n)
        input_chain(p, u[:n], ts, ue)
    else:
        ue = u
    return (q, z, nz, cu, c0, gl, d, kc, bc, hma, den, c_pend, k_acc, k_cf, r_re, boff, cgo, sgo,
            ue)


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _loop(p, u, n, ts, memory, theta0, omega0, beta0, betad0, yth, ybe, start, w_theta, w_beta,
         mode, theta, omega, beta, betad):
    """The one loop over :func:`step_ext`. mode 0: cost only (returned; the output arrays are not
    touched); 1: also store theta/beta(measured); 2: all four states.

    Returns the Eq. 13 cost from ``start`` (0 when ``yth`` is not used) or inf if diverged. Inlined
    into :func:`_run` and :func:`_cost_run`: in the latter ``mode`` is the constant 0, so the compiler
    drops the stores from the loop (the cost-only variant is derived, not copied).
    """
    (q, z, nz, cu, c0, gl, d, kc, bc, hma, den, c_pend, k_acc, k_cf, r_re, boff, cgo, sgo,
     ue) = _prepare(p, u, n, ts, memory, omega0)
    th = theta0
    bt = beta0 - boff
    bd = betad0
    sb = math.sin(bt)
    cb = math.cos(bt)
    w = omega0
    w_prev = omega0
    e_prev = 0.0
    bdd_prev = 0.0
    dlp = ts * bd
    acc = 0.0
    for k in range(n):
        uk = ue[k]
        x_acc = 0.0
        if N_RUNTIME > 0:
            x_u, x_acc = runtime_terms(p, th, w_prev, bt, bd, uk)
            uk = uk + x_u
        th, w, bk, bdk, bt, bd, dlp, sb, cb, dl, e_prev, bdd_prev = step_ext(
            k, uk, z, q, cu, c0, omega0, gl, d, kc, ts, th, bt, bd, dlp, sb, cb,
            bc, hma, den, c_pend, k_acc, k_cf, r_re, cgo, sgo, w_prev, e_prev, bdd_prev, x_acc)
        w_prev = w
        if mode >= 1:
            theta[k] = th
            beta[k] = bk + boff
            if mode == 2:
                omega[k] = w
                betad[k] = bdk
        if k >= start:
            acc += w_theta * (yth[k] - th) ** 2 + w_beta * (ybe[k] - (bk + boff)) ** 2
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not dl < _SMALL:
            if not _healthy(th, bd, w, acc):
                if mode >= 1:
                    for j in range(k + 1, n):
                        theta[j] = np.nan
                        beta[j] = np.nan
                        if mode == 2:
                            omega[j] = np.nan
                            betad[j] = np.nan
                return np.inf
            sb = math.sin(bt)
            cb = math.cos(bt)
    if not _healthy(th, bd, w, acc):
        return np.inf
    return acc


@nb.njit(cache=True, fastmath=_FM)
def _run(p, u, n, ts, memory, theta0, omega0, beta0, betad0, yth, ybe, start, w_theta, w_beta,
         mode, theta, omega, beta, betad):
    """:func:`_loop` with stores (mode 1 or 2; mode 0 works too, but :func:`_cost_run` is faster)."""
    return _loop(p, u, n, ts, memory, theta0, omega0, beta0, betad0, yth, ybe, start, w_theta, w_beta,
                 mode, theta, omega, beta, betad)


@nb.njit(cache=True, fastmath=_FM)
def _cost_run(p, u, n, ts, memory, theta0, omega0, beta0, betad0, yth, ybe, start, w_theta, w_beta):
    """:func:`_loop` with mode 0: the cost only, no stores in the loop (which measured faster)."""
    return _loop(p, u, n, ts, memory, theta0, omega0, beta0, betad0, yth, ybe, start, w_theta, w_beta,
                 0, u, u, u, u)


@nb.njit(cache=True)
def simulate_ext_into(p, u, n, ts, memory, theta0, omega0, beta0, betad0, theta, omega, beta, betad):
    """Simulate ``n`` samples of the augmented model; return False if the run diverged.

    ``beta`` receives the *measured* pendulum angle (physical angle + ``beta_off``); ``beta0`` is in
    the same measured units.
    """
    c = _run(p, u, n, ts, memory, theta0, omega0, beta0, betad0, u, u, n, 0.0, 0.0, 2,
             theta, omega, beta, betad)
    return math.isfinite(c)


@nb.njit(cache=True, parallel=True)
def batch_simulate_ext(P, U, lengths, X0, ts, memory, theta, omega, beta, betad):
    """P: (np, N_FULL); U: (ne, nmax); X0: (np, ne, 4); outputs (np, ne, nmax); invalid sets stay NaN."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        if params_valid(P[p]):
            _run(P[p], U[e], lengths[e], ts, memory, X0[p, e, 0], X0[p, e, 1], X0[p, e, 2], X0[p, e, 3],
                 U[e], U[e], lengths[e], 0.0, 0.0, 2, theta[p, e], omega[p, e], beta[p, e], betad[p, e])


@nb.njit(cache=True, parallel=True)
def batch_outputs_ext(P, U, lengths, X0, ts, memory, theta, beta):
    """Predicted theta and measured beta only, ``(np, ne, nmax)``; invalid sets stay NaN (pre-fill)."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        if params_valid(P[p]):
            _run(P[p], U[e], lengths[e], ts, memory, X0[p, e, 0], X0[p, e, 1], X0[p, e, 2], X0[p, e, 3],
                 U[e], U[e], lengths[e], 0.0, 0.0, 1, theta[p, e], theta[p, e], beta[p, e], beta[p, e])


@nb.njit(cache=True, parallel=True)
def batch_cost_ext(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused augmented simulation + Eq. 13 cost per (parameter set, experiment); inf if invalid/diverged."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    for idx in nb.prange(n_p * n_e):
        p = idx // n_e
        e = idx % n_e
        if not params_valid(P[p]):
            out[p, e] = np.inf
            continue
        out[p, e] = _cost_run(P[p], U[e], lengths[e], ts, memory, X0[p, e, 0], X0[p, e, 1], X0[p, e, 2],
                              X0[p, e, 3], Yth[e], Ybe[e], start[e], w_theta, w_beta)




#: Layout of a stepper's carried state ``s`` (:func:`stepper_setup`, :func:`stepper_advance`).
_S_TH, _S_BT, _S_BD, _S_DLP, _S_SB, _S_CB, _S_WPREV, _S_EPREV, _S_BDD, _S_K = range(10)
_S_LEN = 10
_C_LEN = 16  # the constants of stepper_setup


@nb.njit(cache=True, fastmath=_FM)
def stepper_setup(p, ts, m, theta0, omega0, beta0, betad0, s, c):
    """Taps ``q`` (``m`` of them), the constants ``c`` and the carried state ``s`` of a
    one-sample-a-call run of :func:`_loop`, from its set-up (:func:`_prepare`; the pre-sample state
    ``x0`` in measured units); returns ``q``."""
    (q, z, nz, cu, c0, gl, d, kc, bc, hma, den, c_pend, k_acc, k_cf, r_re, boff, cgo, sgo,
     ue) = _prepare(p, np.zeros(m), m, ts, m, omega0)
    c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7] = cu, c0, gl, d, kc, bc, hma, den
    c[8], c[9], c[10], c[11], c[12], c[13], c[14], c[15] = c_pend, k_acc, k_cf, r_re, boff, cgo, sgo, omega0
    bt = beta0 - boff
    s[_S_TH] = theta0
    s[_S_BT] = bt
    s[_S_BD] = betad0
    s[_S_DLP] = ts * betad0
    s[_S_SB] = math.sin(bt)
    s[_S_CB] = math.cos(bt)
    s[_S_WPREV] = omega0
    s[_S_EPREV] = 0.0
    s[_S_BDD] = 0.0
    s[_S_K] = 0.0
    return q


@nb.njit(cache=True, fastmath=_FM)
def stepper_advance(p, ts, s, c, z, q, win):
    """One sample of :func:`_loop` (mode 2, without its divergence stop) from the state ``s`` and
    constants ``c`` of :func:`stepper_setup`: the effective input from the window ``win`` of the latest
    commanded inputs (``win[-1]`` is u[k]; entries before the record hold u[0], the kernel's
    convention), :func:`step_ext`, the re-synchronisation of sin and cos. Updates ``s`` and ``z`` in
    place; returns theta[k], omega[k], beta[k] (measured), beta_dot[k]."""
    k = int(s[_S_K])
    input_on = p[I_DELAY] != 0.0 or p[I_DEAD_ZONE] != 0.0 or p[I_U_OFF] != 0.0 or p[I_U_SAT] < np.inf
    if input_on:
        sdel = p[I_DELAY] / ts
        i_del = int(math.floor(sdel))
        uk = shape_input(delayed_input(win, win.size - 1, i_del, sdel - i_del), p[I_U_OFF], p[I_U_SAT],
                         p[I_DEAD_ZONE])
    else:
        uk = win[win.size - 1]
    x_acc = 0.0
    if N_RUNTIME > 0:
        x_u, x_acc = runtime_terms(p, s[_S_TH], s[_S_WPREV], s[_S_BT], s[_S_BD], uk)
        uk = uk + x_u
    th, w, bk, bdk, bt, bd, dlp, sb, cb, dl, e_prev, bdd_prev = step_ext(
        k, uk, z, q, c[0], c[1], c[15], c[2], c[3], c[4], ts, s[_S_TH], s[_S_BT], s[_S_BD],
        s[_S_DLP], s[_S_SB], s[_S_CB], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[13], c[14],
        s[_S_WPREV], s[_S_EPREV], s[_S_BDD], x_acc)
    if (k & (_RESYNC - 1)) == _RESYNC - 1 or not dl < _SMALL:
        sb = math.sin(bt)
        cb = math.cos(bt)
    s[_S_TH] = th
    s[_S_BT] = bt
    s[_S_BD] = bd
    s[_S_DLP] = dlp
    s[_S_SB] = sb
    s[_S_CB] = cb
    s[_S_WPREV] = w
    s[_S_EPREV] = e_prev
    s[_S_BDD] = bdd_prev
    s[_S_K] = k + 1.0
    return th, w, bk + c[12], bdk


@nb.njit(cache=True, fastmath=_FM)
def closed_loop_gl_sim(p, ff, tt, ta, ubuf, k0, memory, theta0, omega0, beta0, betad0,
                       kp_th, kd_th, kp_al, kd_al, g, c, y_th, e_th, y_al, e_al, u_max, ts, quant,
                       th_out, be_out):
    """The GL step (:func:`step_ext`, every term of the extended vector ``p``) with the PD controller
    in the loop, from sample ``k0 >= 1``; fills ``th_out``/``be_out``/``ubuf`` at ``k0:``, returns ok.

    The loop is :func:`_loop` started at ``k0`` (its own sample 0 there: the state ``x0`` is the
    model's pre-sample state, the GL memory empty, i.e. the servo's history before ``k0`` is rest
    at ``omega0``), except for its input: the step that gives the angles at sample ``k`` consumes
    the effective input of the commands ``ubuf[:k]`` (delay, offset, saturation, dead zone of
    :func:`delayed_input` / :func:`shape_input` at ``k - 1``), and the controller then computes
    ``ubuf[k]`` from the (measured-unit) angles at ``k`` -- the physical loop's order
    (``_kernels_real.closed_loop_sim``): a command acts from the next sample on. ``ubuf[:k0]``
    holds the logged commands before the start. The controller: errors against ``tt``/``ta``
    (the pendulum from the upright, ``beta - pi``; rounded to multiples of ``quant`` rad when
    ``quant > 0``), the derivative filters ``y = c (y + g (e - e_prev))`` from the states
    ``(y_th, e_th, y_al, e_al)`` after sample ``k0 - 1``, plus ``ff``, clipped to ``+-u_max``.
    """
    n = ff.size
    (q, z, nz, cu, c0, gl, d, kc, bc, hma, den, c_pend, k_acc, k_cf, r_re, boff, cgo, sgo,
     ue) = _prepare(p, np.zeros(1), n - k0, ts, memory, omega0)
    sdel = p[I_DELAY] / ts
    i_del = int(math.floor(sdel))
    f_del = sdel - i_del
    input_on = p[I_DELAY] != 0.0 or p[I_DEAD_ZONE] != 0.0 or p[I_U_OFF] != 0.0 or p[I_U_SAT] < np.inf
    th = theta0
    bt = beta0 - boff
    bd = betad0
    sb = math.sin(bt)
    cb = math.cos(bt)
    w = omega0
    w_prev = omega0
    e_prev = 0.0
    bdd_prev = 0.0
    dlp = ts * bd
    for k in range(k0, n):
        j = k - k0
        if input_on:
            uk = shape_input(delayed_input(ubuf, k - 1, i_del, f_del), p[I_U_OFF], p[I_U_SAT], p[I_DEAD_ZONE])
        else:
            uk = ubuf[k - 1]
        x_acc = 0.0
        if N_RUNTIME > 0:
            x_u, x_acc = runtime_terms(p, th, w_prev, bt, bd, uk)
            uk = uk + x_u
        th, w, bk, bdk, bt, bd, dlp, sb, cb, dl, e_prev, bdd_prev = step_ext(
            j, uk, z, q, cu, c0, omega0, gl, d, kc, ts, th, bt, bd, dlp, sb, cb,
            bc, hma, den, c_pend, k_acc, k_cf, r_re, cgo, sgo, w_prev, e_prev, bdd_prev, x_acc)
        w_prev = w
        bm = bk + boff
        th_out[k] = th
        be_out[k] = bm
        uc, y_th, e_th, y_al, e_al = pd_command(th, bm, tt[k], ta[k], ff[k], quant, kp_th, kd_th, kp_al, kd_al, g, c,
                                                y_th, e_th, y_al, e_al, u_max)
        ubuf[k] = uc
        if (j & (_RESYNC - 1)) == _RESYNC - 1 or not dl < _SMALL:
            if not (_healthy(th, bd, w, 0.0) and math.isfinite(uc)):
                for i in range(k + 1, n):
                    th_out[i] = np.nan
                    be_out[i] = np.nan
                    ubuf[i] = np.nan
                return False
            sb = math.sin(bt)
            cb = math.cos(bt)
    return _healthy(th, bd, w, 0.0)
