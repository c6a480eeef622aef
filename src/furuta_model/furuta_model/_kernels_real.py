"""Compiled kernels of the physical Furuta structure used on real data (closed loop, multiple shooting).

Parameter vector ``p`` (order of :data:`PHYS_NAMES`), SI units, time in s:

=========  ===============================================================  ==============
a          arm velocity pole: ``theta_dd = a omega + ...`` (``a < 0``)       s^-1
b          arm input gain                                                    rad s^-2 V^-1
c_arm      arm Coulomb friction, as a voltage: ``u - c_arm sgn(omega)``      V
r_react    pendulum reaction on the arm ``r (cos b beta_dd - sin b beta_d^2)``  -
u_off      amplifier offset, ``u -> u + u_off``                              V
delay      input delay ``u(t - delay)``, linear interpolation between samples s
gl         gravity term ``g l`` (``- gl sin(beta - grav_off)``)              s^-2
d          pendulum viscous damping                                          s^-1
c_pend     pendulum Coulomb friction, ``- c_pend sgn(beta_dot)``             rad s^-2
k_acc      coupling through arm acceleration, ``k_acc cos(beta) theta_dd``   -
k_cf       centrifugal term, ``k_cf omega^2 sin(beta) cos(beta)``            -
grav_off   gravity offset (true upright vs the encoder's)                    rad
k_th       position-dependent torque on the arm, ``- k_th theta`` (as a       V rad^-1
           voltage): a cable or a tilted base pulling the arm to theta = 0
v_arm      speed over which the arm's Coulomb friction builds up,             rad s^-1
           ``c_arm tanh(omega / v_arm)`` (neutral: 0.05, the fixed smoothing)
dead_zone  amplifier dead zone ``u -> sign(u) max(|u| - dead_zone, 0)``       V
c_s        arm stiction: extra breakaway friction                             V
           ``c_s exp(-(omega / 0.1)^2) tanh(omega / v_arm)``
mu         the pendulum's inertia about the arm axis, ``J_p sin^2(beta)``,    -
           relative to the arm's: ``(1 + mu sin^2 b) theta_dd + 2 mu sin b cos b omega beta_dot``
c_q        quadratic (air) drag of the arm, ``- c_q omega |omega|``           rad^-1
v_pend     the same build-up speed for the pendulum's Coulomb friction        rad s^-1
           (neutral 0.05)
d_q        quadratic drag of the pendulum, ``- d_q beta_dot |beta_dot|``      rad^-1
g_th       base tilt: the upright moves with the arm angle,                   rad rad^-1
           ``- gl sin(beta - grav_off - g_th theta)``
k_w        the paper's coupling through arm velocity, ``+ k_w omega cos(beta)``  s^-1
=========  ===============================================================  ==============

Every parameter from ``k_th`` on is switched off at its neutral value (:data:`NEUTRAL`, else 0), at
which the kernels reproduce the 12-parameter structure exactly.

The names, units and terms are those of :mod:`furuta_model.effects` (``arm_coulomb_friction``,
``pendulum_reaction_on_arm``, ``input_offset``, ``pendulum_coulomb_friction``,
``arm_acceleration_coupling``, ``centrifugal_term``, ``gravity_offset``, ``input_delay``,
``input_dead_zone``), on an integer-order servo; the paper's ``k omega cos(beta)`` is the optional
``k_w`` (``arm_velocity_coupling``).

Continuous model (beta from downward, upright at pi)::

    A = a omega + b (dz(u(t - delay) + u_off) - k_th theta - F(omega)) - c_q omega |omega|
        - 2 mu sin(beta) cos(beta) omega beta_dot
    F(omega) = (c_arm + c_s exp(-(omega / 0.1)^2)) tanh(omega / v_arm)
    B = -gl sin(beta - grav_off - g_th theta) - d beta_dot - c_pend tanh(beta_dot / v_pend)
        - d_q beta_dot |beta_dot| + k_cf omega^2 sin(beta) cos(beta) + k_w omega cos(beta)
    (1 + mu sin^2 beta) theta_dd = A + r_react (cos(beta) beta_dd - sin(beta) beta_dot^2)
    beta_dd  = B + k_acc cos(beta) theta_dd            (solved jointly, a 2x2 linear system)

``tanh(v / 0.05)`` (:data:`SGN_EPS`, the neutral ``v_arm``/``v_pend``) keeps the cost smooth. Discretisation as the
project's reference (semi-implicit Euler): ``omega[k+1] = omega[k] + Ts theta_dd[k]``,
``theta[k+1] = theta[k] + Ts omega[k+1]``, the same for the pendulum. Step k is driven by
``u(t_k - delay)``: with ``delay = (m + f) Ts`` (integer m, 0 <= f < 1),
``(1 - f) u[k - m] + f u[k - m - 1]`` (0 V before the record). With ``alpha = 1`` the servo is the
integer-order limit of the paper's Eq. 5 (on this machine the fitted order is 1.000 once the delay
is modelled).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from furuta_model._kernels import pd_command  # absolute: runtime_kernels loads this source as a module of its own

SERVO_NAMES: tuple[str, ...] = ("a", "b", "c_arm", "r_react", "u_off", "delay",
                                "k_th", "v_arm", "dead_zone", "c_s", "mu", "c_q")
PEND_NAMES: tuple[str, ...] = ("gl", "d", "c_pend", "k_acc", "k_cf", "grav_off", "v_pend", "d_q", "g_th", "k_w")
#: Order of the full vector ``p``: the 12 parameters of the first structure, then the extensions.
PHYS_NAMES: tuple[str, ...] = SERVO_NAMES[:6] + PEND_NAMES[:6] + SERVO_NAMES[6:] + PEND_NAMES[6:]
I_R, I_DELAY, I_GL, I_KACC = 3, 5, 6, 9
MAX_DELAY_SAMPLES = 50
SGN_EPS = 0.05
V_STRIBECK = 0.1  # rad/s: speed below which the stiction excess c_s acts
#: Values that switch a parameter off where that is not 0 (friction build-up speeds).
NEUTRAL: dict[str, float] = {"v_arm": SGN_EPS, "v_pend": SGN_EPS}
I_VARM, I_MU, I_VPEND = PHYS_NAMES.index("v_arm"), PHYS_NAMES.index("mu"), PHYS_NAMES.index("v_pend")
_BIG = 1e6  # |state| above this counts as diverged
N_PHYS = len(PHYS_NAMES)
N_SERVO = len(SERVO_NAMES)
N_PEND = len(PEND_NAMES)


# -- the terms registered with an expression (furuta_model.registry.Physical.kernel; none in this file)
# furuta_model.runtime_kernels compiles this module's source once more with this block generated from
# the registrations: the servo terms' parameters follow the fixed vector (p[N_PHYS + i], q[N_SERVO + i] of a
# SERVO_NAMES vector), then the pendulum terms' (p[N_PHYS + N_RT_SERVO + j], q[N_PEND + j]). With none
# (this file) every use is behind ``if N_RT_* > 0``, which the compiler removes.
N_RT_SERVO = 0
N_RT_PEND = 0


@njit(cache=True, inline="always")
def runtime_arm(q, off, u, th, om, be, bd):
    """The registered arm terms: a voltage added to the arm's drive (none here)."""
    return 0.0


@njit(cache=True, inline="always")
def runtime_pend(q, off, th, om, be, bd):
    """The registered pendulum terms: an acceleration added to ``B`` (none here)."""
    return 0.0


@njit(cache=True, inline="always")
def runtime_valid(q, off_servo, off_pend):
    """Whether the registered terms' parameters are simulable (none here)."""
    return True
# -- end of the registered terms


@njit(cache=True, inline="always")
def _dead_zone(u: float, dz: float) -> float:
    if dz <= 0.0:
        return u
    if u > dz:
        return u - dz
    if u < -dz:
        return u + dz
    return 0.0


@njit(cache=True, inline="always")
def _arm_drive(a, b, ca, uo, kth, va, dz, cs, cq, u, th, om):
    """Arm acceleration from the motor, friction, drag and the position-dependent torque."""
    fr = (ca + cs * math.exp(-(om / V_STRIBECK) ** 2)) * math.tanh(om / va) if cs != 0.0 else ca * math.tanh(om / va)
    return a * om + b * (_dead_zone(u + uo, dz) - kth * th - fr) - cq * om * abs(om)


@njit(cache=True, inline="always")
def _arm_acc(a, b, ca, uo, kth, va, dz, cs, mu, cq, u, th, om, sb, cb, bd, q, off, be):
    """``A`` of the continuous model: the arm's acceleration less the pendulum's reaction (which
    :func:`_plant_step` solves jointly and :func:`ms_servo` takes from the measured pendulum), plus
    ``b`` times the registered arm terms' voltage (``q[off:]``, :func:`runtime_arm`)."""
    acc = _arm_drive(a, b, ca, uo, kth, va, dz, cs, cq, u, th, om) - 2.0 * mu * sb * cb * om * bd
    if N_RT_SERVO > 0:
        acc = acc + b * runtime_arm(q, off, u, th, om, be, bd)
    return acc


@njit(cache=True, inline="always")
def _pend_acc(gl, d, fcp, kcf, boff, vp, dq, gth, kw, th, om, be, bd, sb, cb, acc_coupling, q, off):
    """``B`` of the continuous model plus ``acc_coupling`` (the ``k_acc cos(beta) theta_dd`` term, added
    before ``k_w``'s): 0 in :func:`_plant_step`, which solves that term jointly, the measured arm
    acceleration's term in :func:`ms_pendulum`; plus the registered pendulum terms (``q[off:]``,
    :func:`runtime_pend`). The one copy of the pendulum's equation in this module."""
    acc = (-gl * math.sin(be - boff - gth * th) - d * bd - fcp * math.tanh(bd / vp) - dq * bd * abs(bd)
           + kcf * om * om * sb * cb + acc_coupling + kw * om * cb)
    if N_RT_PEND > 0:
        acc = acc + runtime_pend(q, off, th, om, be, bd)
    return acc


@njit(cache=True)
def valid(p, ts):
    """Whether a full parameter vector is simulable (stable arm pole, positive gravity and build-up
    speeds, an invertible joint solve, a delay inside the buffer)."""
    ok = (p[0] < 0.0 and p[1] > 0.0 and p[I_GL] > 0.0 and 1.0 - p[I_R] * p[I_KACC] > 0.05
          and 0.0 <= p[I_DELAY] <= MAX_DELAY_SAMPLES * ts and p[I_VARM] > 0.0 and p[I_VPEND] > 0.0
          and p[I_MU] >= 0.0)
    if N_RT_SERVO + N_RT_PEND > 0:
        ok = ok and runtime_valid(p, N_PHYS, N_PHYS + N_RT_SERVO)
    return ok


@njit(cache=True)
def servo_valid(q, ts):
    """:func:`valid` for a :data:`SERVO_NAMES` vector."""
    ok = q[0] < 0.0 and q[1] > 0.0 and 0.0 <= q[5] <= MAX_DELAY_SAMPLES * ts and q[7] > 0.0 and q[10] >= 0.0
    if N_RT_SERVO > 0:
        ok = ok and runtime_valid(q, N_SERVO, -1)
    return ok


@njit(cache=True, inline="always")
def _delayed(ubuf, k, m, f):
    j = k - m
    u0 = ubuf[j] if j >= 0 else 0.0
    u1 = ubuf[j - 1] if j >= 1 else 0.0
    return (1.0 - f) * u0 + f * u1


@njit(cache=True, inline="always")
def _plant_step(p, u, th, om, be, bd, ts):
    """One step of the plant (the continuous model above, semi-implicit Euler) driven by the
    (delayed) input ``u``: the state at k + 1 from the state at k, the one step the closed loop and the
    open loop (:func:`closed_loop_sim`, :func:`open_loop_sim`) take. Its accelerations are
    :func:`_arm_acc` and :func:`_pend_acc`, which the multiple-shooting steps share."""
    a, b, ca, rc, uo = p[0], p[1], p[2], p[3], p[4]
    gl, d, fcp, kc, kcf, boff = p[6], p[7], p[8], p[9], p[10], p[11]
    kth, va, dz, cs, mu, cq, vp, dq, gth, kw = p[12], p[13], p[14], p[15], p[16], p[17], p[18], p[19], p[20], p[21]
    cb = math.cos(be)
    sb = math.sin(be)
    A = _arm_acc(a, b, ca, uo, kth, va, dz, cs, mu, cq, u, th, om, sb, cb, bd, p, N_PHYS, be)
    B = _pend_acc(gl, d, fcp, kcf, boff, vp, dq, gth, kw, th, om, be, bd, sb, cb, 0.0, p, N_PHYS + N_RT_SERVO)
    den = 1.0 + mu * sb * sb - rc * kc * cb * cb
    thdd = (A - rc * bd * bd * sb + rc * cb * B) / den
    bdd = B + kc * cb * thdd
    om = om + ts * thdd
    th = th + ts * om
    bd = bd + ts * bdd
    be = be + ts * bd
    return th, om, be, bd


@njit(cache=True, inline="always")
def _bounded(th, om, be, bd):
    return abs(th) < _BIG and abs(be) < _BIG and abs(om) < _BIG and abs(bd) < _BIG


@njit(cache=True)
def open_loop_sim(p, u, theta0, omega0, beta0, betad0, k0, ts, th_out, om_out, be_out, bd_out):
    """The plant alone, driven by the input ``u`` (V, one a sample), from state ``x0`` at sample k0.

    Fills ``*_out[k0:]`` with the state at each sample (``u[k]`` acts from sample k to k + 1, through
    the delay; ``u`` before k0 is the delay line, 0 V before the record); returns False on divergence
    (NaN from there on). The same step as :func:`closed_loop_sim` with its controller's gains at 0
    and the input as its feed-forward, bit for bit, with the rates as outputs too.
    """
    dl = p[5] / ts
    m = int(math.floor(dl))
    f = dl - m
    n = u.size
    th, om, be, bd = theta0, omega0, beta0, betad0
    for k in range(k0, n):
        th_out[k] = th
        om_out[k] = om
        be_out[k] = be
        bd_out[k] = bd
        if k == n - 1:
            break
        th, om, be, bd = _plant_step(p, _delayed(u, k, m, f), th, om, be, bd, ts)
        if not _bounded(th, om, be, bd):
            for i in range(k + 1, n):
                th_out[i] = np.nan
                om_out[i] = np.nan
                be_out[i] = np.nan
                bd_out[i] = np.nan
            return False
    return True


@njit(cache=True)
def closed_loop_sim(p, ff, tt, ta, u_log, theta0, omega0, beta0, betad0, k0,
                    kp_th, kd_th, kp_al, kd_al, g, c, y_th, e_th, y_al, e_al, u_max, ts,
                    th_out, be_out, ubuf, quant):
    """Simulate plant + logged PD controller from sample k0; fills th_out/be_out/ubuf[k0:], returns ok.

    ``u_log`` supplies the plant inputs issued before k0 (the delay line); from k0 on the
    controller computes them from the simulated angles, the references and the feedforward.
    ``(y_th, e_th, y_al, e_al)`` are the derivative-filter states after sample k0 - 1. ``quant`` > 0
    rounds the angles the controller sees to multiples of ``quant`` rad (the encoder resolution; the
    outputs stay unquantised), 0 feeds it the exact simulated angles.
    """
    dl = p[5] / ts
    m = int(math.floor(dl))
    f = dl - m
    n = ff.size
    th, om, be, bd = theta0, omega0, beta0, betad0
    for k in range(k0):
        ubuf[k] = u_log[k]
    for k in range(k0, n):
        th_out[k] = th
        be_out[k] = be
        # controller on the simulated measurement
        uc, y_th, e_th, y_al, e_al = pd_command(th, be, tt[k], ta[k], ff[k], quant, kp_th, kd_th, kp_al, kd_al, g, c,
                                                y_th, e_th, y_al, e_al, u_max)
        ubuf[k] = uc
        if k == n - 1:
            break
        th, om, be, bd = _plant_step(p, _delayed(ubuf, k, m, f), th, om, be, bd, ts)
        if not _bounded(th, om, be, bd):
            for i in range(k + 1, n):
                th_out[i] = np.nan
                be_out[i] = np.nan
                ubuf[i] = np.nan
            return False
    return True


@njit(cache=True)
def closed_loop_cost(P, FF, TT, TA, ULOG, Y_TH, Y_BE, lengths, X0, FILT, K0, GAINS, ts,
                     w_theta, w_beta, out, quant):
    """Eq.13-style cost of the closed-loop simulation for every parameter set and experiment.

    ``P (n, 12)``; signals ``(E, Nmax)``; ``X0 (E, 4)``; ``FILT (E, 4)`` = (y_th, e_th, y_al, e_al);
    ``GAINS (E, 7)`` = (kp_th, kd_th, kp_al, kd_al, g, c, u_max); ``K0 (E,)``. Fills ``out (n, E)``
    with the sum over k >= k0 of ``w_theta (theta_hat - theta)^2 + w_beta (beta_hat - beta)^2``.
    """
    n = P.shape[0]
    E = FF.shape[0]
    for e in range(E):
        N = lengths[e]
        th = np.empty(N)
        be = np.empty(N)
        ub = np.empty(N)
        for i in range(n):
            if not valid(P[i], ts):
                out[i, e] = np.inf
                continue
            ok = closed_loop_sim(P[i], FF[e, :N], TT[e, :N], TA[e, :N], ULOG[e, :N],
                                 X0[e, 0], X0[e, 1], X0[e, 2], X0[e, 3], K0[e],
                                 GAINS[e, 0], GAINS[e, 1], GAINS[e, 2], GAINS[e, 3], GAINS[e, 4], GAINS[e, 5],
                                 FILT[e, 0], FILT[e, 1], FILT[e, 2], FILT[e, 3], GAINS[e, 6], ts, th, be, ub, quant)
            if not ok:
                out[i, e] = np.inf
                continue
            s = 0.0
            for k in range(K0[e], N):
                dt = th[k] - Y_TH[e, k]
                db = be[k] - Y_BE[e, k]
                s += w_theta * dt * dt + w_beta * db * db
            out[i, e] = s if math.isfinite(s) else np.inf


@njit(cache=True, inline="always")
def _pend_shoot_step(gl, d, fcp, kc, kcf, boff, vp, dq, gth, kw, th, om, thdd, be, bd, ts, q):
    """One step of the pendulum alone, driven by the measured arm angle, rate and acceleration: the
    state at k + 1 (semi-implicit Euler). The one step :func:`ms_pendulum` and
    :func:`ms_pendulum_windows` take."""
    cb = math.cos(be)
    sb = math.sin(be)
    bdd = _pend_acc(gl, d, fcp, kcf, boff, vp, dq, gth, kw, th, om, be, bd, sb, cb, kc * cb * thdd, q, N_PEND)
    bd = bd + ts * bdd
    return be + ts * bd, bd


@njit(cache=True, inline="always")
def _servo_shoot_step(a, b, ca, rc, uo, kth, va, dz, cs, mu, cq, uk, th, w, be, bd, bdd, ts, q):
    """One step of the arm alone, driven by the (delayed) voltage ``uk`` and the measured pendulum
    ``be, bd, bdd`` (its reaction): the state at k + 1. The one step :func:`ms_servo` and
    :func:`ms_servo_windows` take."""
    cb = math.cos(be)
    sb = math.sin(be)
    thdd = ((_arm_acc(a, b, ca, uo, kth, va, dz, cs, mu, cq, uk, th, w, sb, cb, bd, q, N_SERVO, be)
             + rc * (cb * bdd - sb * bd * bd)) / (1.0 + mu * sb * sb))
    w = w + ts * thdd
    return th + ts * w, w


@njit(cache=True)
def ms_pendulum(q, thdd, om, theta, beta, betad, start, H, ts, out):
    """Multiple shooting of the pendulum alone, re-initialised every H samples from ``beta``, ``betad``.

    ``q`` = the :data:`PEND_NAMES` values; driven by the measured (smoothed) arm acceleration
    ``thdd`` and velocity ``om``; windows start at ``start, start + H, ...``; ``out[k]`` for
    k >= start holds the prediction (NaN before). Returns False on divergence.
    """
    gl, d, fcp, kc, kcf, boff, vp, dq, gth, kw = q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9]
    n = beta.size
    for k in range(start):
        out[k] = np.nan
    s = start
    while s < n:
        be = beta[s]
        bd = betad[s]
        e = min(s + H, n)
        for k in range(s, e):
            out[k] = be
            if k == e - 1:
                break
            be, bd = _pend_shoot_step(gl, d, fcp, kc, kcf, boff, vp, dq, gth, kw, theta[k], om[k], thdd[k], be, bd, ts, q)
            if not (abs(be) < _BIG and abs(bd) < _BIG):
                return False
        s = e
    return True


@njit(cache=True)
def ms_servo(q, u, beta, betad, betadd, theta, om, start, H, ts, out):
    """Multiple shooting of the arm alone (horizon H), driven by the measured voltage ``u``.

    ``q`` = the :data:`SERVO_NAMES` values; the pendulum's reaction uses the measured (smoothed) pendulum
    signals. Returns False on divergence.
    """
    a, b, ca, rc, uo = q[0], q[1], q[2], q[3], q[4]
    kth, va, dz, cs, mu, cq = q[6], q[7], q[8], q[9], q[10], q[11]
    dl = q[5] / ts
    m = int(math.floor(dl))
    f = dl - m
    n = theta.size
    for k in range(start):
        out[k] = np.nan
    s = start
    while s < n:
        th = theta[s]
        w = om[s]
        e = min(s + H, n)
        for k in range(s, e):
            out[k] = th
            if k == e - 1:
                break
            th, w = _servo_shoot_step(a, b, ca, rc, uo, kth, va, dz, cs, mu, cq, _delayed(u, k, m, f), th, w,
                                      beta[k], betad[k], betadd[k], ts, q)
            if not (abs(th) < _BIG and abs(w) < _BIG):
                return False
        s = e
    return True


@njit(cache=True)
def ms_pendulum_cost(Q, THDD, OM, THETA, BETA0, BETAD, BETA, lengths, start, H, ts, out):
    """Sum of squared multiple-shooting errors of beta, ``out (n, E)``; windows start from ``BETA0``."""
    n = Q.shape[0]
    E = BETA.shape[0]
    for e in range(E):
        N = lengths[e]
        pred = np.empty(N)
        for i in range(n):
            if Q[i, 0] <= 0.0 or Q[i, 6] <= 0.0:
                out[i, e] = np.inf
                continue
            if N_RT_PEND > 0 and not runtime_valid(Q[i], -1, N_PEND):
                out[i, e] = np.inf
                continue
            ok = ms_pendulum(Q[i], THDD[e, :N], OM[e, :N], THETA[e, :N], BETA0[e, :N], BETAD[e, :N], start, H, ts, pred)
            if not ok:
                out[i, e] = np.inf
                continue
            s = 0.0
            for k in range(start, N):
                r = pred[k] - BETA[e, k]
                s += r * r
            out[i, e] = s if math.isfinite(s) else np.inf


@njit(cache=True)
def ms_servo_cost(Q, U, BETA, BETAD, BETADD, THETA0, OM, THETA, lengths, start, H, ts, out):
    """Sum of squared multiple-shooting errors of theta, ``out (n, E)``; windows start from ``THETA0``."""
    n = Q.shape[0]
    E = THETA.shape[0]
    for e in range(E):
        N = lengths[e]
        pred = np.empty(N)
        for i in range(n):
            if not servo_valid(Q[i], ts):
                out[i, e] = np.inf
                continue
            ok = ms_servo(Q[i], U[e, :N], BETA[e, :N], BETAD[e, :N], BETADD[e, :N], THETA0[e, :N],
                          OM[e, :N], start, H, ts, pred)
            if not ok:
                out[i, e] = np.inf
                continue
            s = 0.0
            for k in range(start, N):
                r = pred[k] - THETA[e, k]
                s += r * r
            out[i, e] = s if math.isfinite(s) else np.inf


@njit(cache=True)
def delayed_input(u, delay, ts, out):
    """``out[k] = u(t_k - delay)`` as the kernels read it (linear interpolation, 0 V before the record)."""
    dl = delay / ts
    m = int(math.floor(dl))
    f = dl - m
    for k in range(u.size):
        out[k] = _delayed(u, k, m, f)


@njit(cache=True)
def ms_pendulum_windows(q, X0, XD0, THDD, OM, TH, ts, out):
    """:func:`ms_pendulum`'s step over packed windows: row w starts from ``X0[w], XD0[w]`` and is
    driven by the rows of ``THDD, OM, TH`` (``(W, H)``, gathered per window); ``out (W, H)`` gets the
    predicted angle. A diverged window runs on (inf/NaN), for the caller to mask."""
    gl, d, fcp, kc, kcf, boff, vp, dq, gth, kw = q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9]
    W, H = out.shape
    for r in range(W):
        be = X0[r]
        bd = XD0[r]
        for j in range(H):
            out[r, j] = be
            if j == H - 1:
                break
            be, bd = _pend_shoot_step(gl, d, fcp, kc, kcf, boff, vp, dq, gth, kw, TH[r, j], OM[r, j], THDD[r, j],
                                      be, bd, ts, q)


@njit(cache=True)
def ms_servo_windows(q, X0, XD0, U, BE, BD, BDD, ts, out):
    """:func:`ms_servo`'s step over packed windows: ``U (W, H)`` is the delayed voltage (the delay
    is applied by the caller, :func:`delayed_input`; ``q[5]`` is not read), ``BE, BD, BDD`` the measured
    pendulum; ``out (W, H)`` gets the predicted arm angle. A diverged window runs on (inf/NaN)."""
    a, b, ca, rc, uo = q[0], q[1], q[2], q[3], q[4]
    kth, va, dz, cs, mu, cq = q[6], q[7], q[8], q[9], q[10], q[11]
    W, H = out.shape
    for r in range(W):
        th = X0[r]
        w = XD0[r]
        for j in range(H):
            out[r, j] = th
            if j == H - 1:
                break
            th, w = _servo_shoot_step(a, b, ca, rc, uo, kth, va, dz, cs, mu, cq, U[r, j], th, w,
                                      BE[r, j], BD[r, j], BDD[r, j], ts, q)
