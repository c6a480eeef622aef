"""Compiled (numba) kernels of the reference discretisation. Private: use :mod:`furuta_model.hybrid`.

The maths is exactly that of :func:`furuta_model.hybrid.simulate_reference`; two things make it fast:

* the GL memory sum is a contiguous dot product (vectorised by LLVM), against reversed weights;
* sin and cos of beta are advanced by rotation, ``beta[k+1] = beta[k] + delta`` with a short Taylor
  series of ``sin(delta)``, ``cos(delta)``, and re-synchronised with libm every 32 steps, which keeps
  them within about 1e-15 of ``math.sin(beta)`` while calling libm 32 times less often.

The step itself is written once, :func:`gl_step`, with every free-run effect term of
:mod:`furuta_model._kernels_ext`; :func:`_step`, which every kernel here but :func:`batch_cost` steps, is
it with every effect coefficient the literal 0, so the terms compile away.

:func:`batch_cost` (the optimizer's hot call) lays the batch out across (parameter set, experiment)
pairs instead: one unit of work is up to :data:`LANES` pairs ("lanes", experiment-major, so 25 sets x 5
experiments fill 4 units of 32 lanes, 3 of 128 idle), with one column per lane in every array (the lane
index innermost), so the lane loops vectorise. Per block of :data:`BLOCK` samples, over the vectors
between the first and the last lane still running (:func:`_live_lanes`), it gathers each lane's
input and measurements (:func:`_fill_block`), runs the servo of every lane (linear, independent of the
pendulum: :func:`_make_servo_pass`, an LLVM-IR loop that moves four samples per pass over the memory
taps with the taps' window in registers, two loads per four FMAs), then the pendulum and the cost of all
lanes sample by sample (:func:`_make_pendulum_pass`, an LLVM-IR pass over eight lanes on vectors of
four). The serial chain of one (set, experiment) pair is latency-bound; 32 lanes side by side are not.
Each cost equals :func:`_cost_one` of its pair bit for bit: the IR passes issue the operations and
fused multiply-adds LLVM gives the scalar chain, in its order.
"""
from __future__ import annotations

import math

import llvmlite.ir as ir
import numba as nb
import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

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


_FM = {"reassoc", "contract"}  # reorder sums only; keep inf/NaN semantics for divergence checks


# Explicit flags: called from Python (structure.py, discrepancy/residuals.py) and from fastmath kernels
# (_lane_setup, _kernels_ext._prepare); without its own flags numba compiles it under those of the first
# caller and caches that version (the hazard test_golden's compile-order test guards, see _lane_setup).
@nb.njit(cache=True, fastmath=_FM)
def gl_weights_nb(alpha, n):
    """Grünwald-Letnikov weights g[0..n-1] of order ``alpha`` (g[j] = g[j-1] (1 - (1 + alpha)/j))."""
    g = np.empty(n)
    g[0] = 1.0
    for j in range(n - 1):
        g[j + 1] = (1.0 - (1.0 + alpha) / (j + 1)) * g[j]
    return g


@nb.njit(cache=True, inline="always")
def _memory_len(memory, n):
    """Samples of GL memory a run of ``n`` samples uses (``memory`` <= 0: full), at least 1."""
    m = min(memory, n) if memory > 0 else n
    if m < 1:
        m = 1
    return m


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _chain_start(m, ts, gl, d, kc, bt, bd):
    """The serial chain's state before sample 0, as :func:`_step` takes it: the memory ``z`` (rest
    history) and its last index, the pendulum gains ``c_d, c_g, c_k``, ``dl = Ts*beta_dot`` and sin, cos
    of beta. Every loop over :func:`_step` starts from here."""
    z = np.zeros(m)
    c_d, c_g, c_k = 1.0 - ts * d, ts * ts * gl, ts * ts * kc
    return z, m - 1, c_d, c_g, c_k, ts * bd, math.sin(bt), math.cos(bt)


@nb.njit(cache=True, inline="always")
def _valid(P, p):
    return (P[p, 0] > 0.0 and P[p, 0] <= 2.0 and P[p, 1] < 0.0 and P[p, 2] > 0.0 and P[p, 3] > 0.0
            and P[p, 4] >= 0.0 and math.isfinite(P[p, 5]) and math.isfinite(P[p, 1])
            and math.isfinite(P[p, 2]) and math.isfinite(P[p, 3]) and math.isfinite(P[p, 4]))


# fastmath as its callers have it: numba compiles a non-inline callee with the flags of the first context
# that needs it and caches that one version, so without it the taps (and every cost) depend on whether a
# process first built a Stepper (from Python) or a cost kernel (tests/furuta_model/test_golden.py)
@nb.njit(cache=True, fastmath=_FM)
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


#: Smoothing of sign(omega) in the arm's Coulomb friction, rad/s (fixed: not identified).
EPS_ARM = 0.05
#: Smoothing of sign(beta_dot) in the pendulum's Coulomb friction, rad/s (fixed: not identified).
EPS_PEND = 0.05


@nb.njit(cache=True, inline="always")
def smooth_sign(x, eps):
    """Smoothed sign ``x / sqrt(x^2 + eps^2)`` and its derivative (cheap, vectorisable)."""
    r = 1.0 / math.sqrt(x * x + eps * eps)
    s = x * r
    return s, eps * eps * r * r * r


@nb.njit(cache=True, inline="always", fastmath=_FM)
def gl_step(k, uk, z, q, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb,
            bd, bc, hma, den, c_pend, k_acc, k_cf, r_re, cgo, sgo, w_prev, e_prev, bdd_prev, x_acc):
    """One sample of the GL servo (backward Euler) and the pendulum, with every free-run effect term.

    The one step of this integration scheme: :func:`_step` (the paper's model) is this step with every
    effect coefficient the literal 0, so its terms fold away when it is compiled (inlined, the
    branches on constants vanish); ``furuta_model._kernels_ext.step_ext`` passes the run's
    coefficients. Consumes the effective input u[k]; returns theta[k], omega[k], beta[k], the pendulum
    state advanced to k+1 (beta, ``dl = Ts*beta_dot``, sin, cos) and ``e[k]``; ``z`` is updated in place.

    Eq. 8 and 10-11 rearranged, with ``c_d = 1 - Ts d``, ``c_g = Ts^2 gl``, ``c_k = Ts^2 k``:
    ``Ts*betad[k+1] = c_d Ts*betad[k] + c_k omega[k] cos(beta[k]) - c_g sin(beta[k])``. The effect
    terms (coefficients as ``furuta_model._kernels_ext`` documents them; ``bd = beta_dot[k]``,
    ``bc = b c_arm``, ``hma = h - a``, ``den = 1/(h - a)``, ``cgo, sgo = cos, sin(grav_off)``; the arm
    friction linearly implicit, its smoothed sign linearised at ``w_prev = omega[k-1]``, ``e_prev =
    e[k-1]``; the reaction with ``bdd_prev = beta_ddot[k-1]``): a zero coefficient skips its term.
    ``x_acc``: the pendulum acceleration (rad/s^2) of the terms registered with an expression
    (``registry.FreeRun.kernel``; ``_kernels_ext.runtime_terms`` computes it, 0: none). The memory's
    last index is ``z.size - 1`` (30 arguments at most: Python passes more through a tuple, which numba
    cannot inline).
    """
    ek = c0 + cu * uk - z[0]
    if r_re != 0.0:
        ek = ek + r_re * (bdd_prev * cb - bd * bd * sb) * den
    if bc != 0.0:
        tq, sl = smooth_sign(w_prev, EPS_ARM)
        ek = (ek * hma + bc * (sl * e_prev - tq)) / (hma + bc * sl)
    _z_update(z, q, z.size - 1, ek)
    w = w0 + ek
    if k > 0:
        th = th + ts * w
    bk = bt
    if sgo != 0.0:
        sgr = sb * cgo - cb * sgo
    else:
        sgr = sb
    dl = c_d * dl + (c_k * w) * cb - c_g * sgr
    t2 = ts * ts
    if c_pend != 0.0:
        dl = dl - t2 * c_pend * smooth_sign(bd, EPS_PEND)[0]
    if k_acc != 0.0:
        dl = dl + t2 * k_acc * ((w - w_prev) / ts) * cb
    if k_cf != 0.0:
        dl = dl + t2 * k_cf * w * w * sb * cb
    if x_acc != 0.0:
        dl = dl + t2 * x_acc
    bt = bt + dl
    sd, cd = _sincos_small(dl)
    sb, cb = sb * cd + cb * sd, cb * cd - sb * sd
    return th, w, bk, bt, dl, sb, cb, ek


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _step(k, uk, z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb):
    """One sample of the reference discretisation: :func:`gl_step` with every effect off.

    Consumes u[k]; returns theta[k], omega[k], beta[k], then the pendulum state advanced to k+1:
    beta, ``dl = Ts*beta_dot`` (carried scaled, so no division sits on the serial chain), sin, cos.
    ``z`` is updated in place; ``nz`` is its last index, ``z.size - 1`` (which :func:`gl_step` reads from
    ``z``). The effect coefficients are literal zeros, so the compiled step is the paper's arithmetic alone.
    """
    th, w, bk, bt, dl, sb, cb, _ = gl_step(k, uk, z, q, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb,
                                           0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return th, w, bk, bt, dl, sb, cb


@nb.njit(cache=True, inline="always")
def _healthy(th, dl, acc):
    # dl = Ts*beta_dot: |beta_dot| < 1e8 rad/s at any Ts below 1e4 s
    return abs(dl) < 1e4 and abs(th) < 1e12 and math.isfinite(acc)


@nb.njit(cache=True, inline="always")
def pd_command(th, be, tt_k, ta_k, ff_k, quant, kp_th, kd_th, kp_al, kd_al, g, c, y_th, e_th, y_al, e_al, u_max):
    """The PD controller of :class:`furuta_model.controller.PDController` for one sample, compiled: the
    arm and pendulum errors (pendulum from the upright, ``be - pi``; ``quant`` > 0 rounds the angles it
    sees to the encoder's steps), their filtered derivatives ``y = c (y + g (e - e_prev))``, the command
    ``kp_th e_th + kd_th y_th + kp_al e_al + kd_al y_al + ff`` clipped to ``+-u_max``. Returns
    ``(u, y_th, e_th, y_al, e_al)``. Written once for every compiled closed loop (the physical
    structure's ``_kernels_real.closed_loop_sim``, the GL structure's ``_kernels_ext.closed_loop_gl_sim``);
    inlined, so each compiles it under its own flags, as when the lines were written in each."""
    if quant > 0.0:
        et = quant * math.floor(th / quant + 0.5) - tt_k
        ea = quant * math.floor((be - math.pi) / quant + 0.5) - ta_k
    else:
        et = th - tt_k
        ea = (be - math.pi) - ta_k
    y_th = c * (y_th + g * (et - e_th))
    y_al = c * (y_al + g * (ea - e_al))
    uc = kp_th * et + kd_th * y_th + kp_al * ea + kd_al * y_al + ff_k
    if uc > u_max:
        uc = u_max
    elif uc < -u_max:
        uc = -u_max
    return uc, y_th, et, y_al, ea


@nb.njit(cache=True, fastmath=_FM)
def simulate_into(alpha, a, b, gl, d, kc, u, n, ts, memory, theta0, omega0, beta0, betad0,
                  theta, omega, beta, betad):
    """Simulate ``n`` samples into the four output arrays; return False if the run diverged.

    The servo recursion ``e[k] = c0 + cu*u[k] - sum_{j=1}^{M-1} q_j e[k-j]`` (Eq. 8 with
    ``q_j = Ts^-alpha g_j / (Ts^-alpha - a)``) runs in transposed direct form: the state ``z`` holds
    the pending memory sums, so each step is one vectorisable update instead of a serial dot product.
    Zero initial state is the rest history (e[j] = 0 for j < 0).
    """
    m = _memory_len(memory, n)
    P = np.array([[alpha, a, b, gl, d, kc]])
    X0 = np.array([[[theta0, omega0, beta0, betad0]]])
    ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, 0, X0, 0, m, ts)
    z, nz, c_d, c_g, c_k, dl, sb, cb = _chain_start(m, ts, gl, d, kc, bt, bd)
    inv_ts = 1.0 / ts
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
    m = _memory_len(memory, n)
    ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, p, X0, e, m, ts)
    if not ok:
        return np.inf
    z, nz, c_d, c_g, c_k, dl, sb, cb = _chain_start(m, ts, gl, d, kc, bt, bd)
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


#: (parameter set, experiment) pairs per unit of work of :func:`batch_cost`. A multiple of 8 (two AVX2
#: vectors of four lanes go through the memory taps and the pendulum together); 25 sets x 5 experiments
#: make 4 units, two per core
LANES = 32
#: samples per block: the servo of every lane runs a block ahead of the pendulum
BLOCK = 32
#: servo samples per pass over the memory taps (the taps are loaded once for T_SERVO samples)
T_SERVO = 4

# rows of the lane-state array S[field, lane] of _batch_unit
_F_TH, _F_BT, _F_DL, _F_SB, _F_CB, _F_ACC, _F_W0, _F_CD, _F_CG, _F_CK, _F_OK = range(11)
_NF = 11

_V4 = ir.VectorType(ir.DoubleType(), 4)


class _Lanes:
    """IR emission over ``nv`` vectors of four lanes ``l .. l+4nv-1`` (the LLVM-IR passes below): the
    integer and vector constants, element pointers ``A[r, l + 4v]`` of a C-contiguous array with row
    stride ``stride``, vector loads and stores, the explicit fused multiply-add, and ``each`` (one
    operation for every vector before the next one, so the ``nv`` chains interleave)."""

    def __init__(self, builder, l_, nv):
        self.b = builder
        self.l = l_
        self.V = range(nv)
        self.i64 = ir.IntType(64)
        self._vp = _V4.as_pointer()
        self._fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V4, [_V4] * 3), "llvm.fma.v4f64")

    def c(self, v):
        return ir.Constant(self.i64, v)

    def cv(self, x):
        return ir.Constant(_V4, [float(x)] * 4)

    def splat(self, x):
        v = self.b.insert_element(ir.Constant(_V4, None), x, ir.Constant(ir.IntType(32), 0))
        return self.b.shuffle_vector(v, v, ir.Constant(ir.VectorType(ir.IntType(32), 4), None))

    def at(self, r, stride, v):
        """The flat index of ``A[r, l + 4v]``."""
        return self.b.add(self.b.mul(r, stride), self.b.add(self.l, self.c(4 * v)))

    def ptr(self, base, idx):
        return self.b.bitcast(self.b.gep(base, [idx]), self._vp)

    def vload(self, base, idx):
        return self.b.load(self.ptr(base, idx), align=8)

    def ld(self, A, stride, r, v):
        return self.vload(A.data, self.at(r, stride, v))

    def st(self, x, A, stride, r, v):
        self.b.store(x, self.ptr(A.data, self.at(r, stride, v)), align=8)

    def f(self, a, b, acc):
        return self.b.call(self._fma, [a, b, acc])

    def each(self, fn, *xs):
        return [fn(*(x[v] if isinstance(x, list) else x for x in xs)) for v in self.V]


def _make_servo_pass(nv):
    """Four servo samples of the ``4 * nv`` lanes ``l .. l+4nv-1``, as an LLVM intrinsic.

    First e[k..k+3] from the pending sums (a small triangular solve on the leading taps, as in
    :func:`_step`: ``e0 = c0 + cu u0 - z0``, ``e1 = c0 + cu u1 - (z1 + q0 e0)``, ...), stored in
    ``E[j .. j+3, lanes]``; then every tap moves four samples on:
    ``Z[i] <- (((Z[i+4] + Q[i+3] e0) + Q[i+2] e1) + Q[i+1] e2) + Q[i] e3`` for ``i < nz``, which is
    four one-sample updates ``z_i <- z_{i+1} + q_i e`` in their order, each a fused multiply-add.
    Inputs ``UB[j .. j+3, lanes]``; ``Z``, ``Q``, ``E``, ``UB`` are C-contiguous with one column per lane.

    Written in IR because LLVM, given the scalar loops, vectorises the tap loop along the taps (with
    runtime alias checks and shifted unaligned loads of Q: 1.25 loads per FMA) and guards the lane
    loops with runtime checks that cost more than the loop at 16-32 lanes. Here each vector of four
    lanes keeps the window Q[i..i+2] in registers, so a tap costs two loads (Z[i+4], Q[i+3]) for four
    FMAs, and ``nv`` = 2 vectors give two independent FMA chains.
    """

    @intrinsic
    def servo_pass(typingctx, Z, Q, nz, l, E, j, UB, CU, C0):
        sig = types.void(Z, Q, nz, l, E, j, UB, CU, C0)

        def codegen(context, builder, signature, args):
            za, qa, nz_, l_, ea, j_, ua, cua, c0a = args
            arr = [context.make_array(signature.args[k])(context, builder, args[k]) for k in (0, 1, 4, 6, 7, 8)]
            Zs, Qs, Es, Us, CUs, C0s = arr
            lanes = _Lanes(builder, l_, nv)
            i64, c, at, ptr, vload, f = lanes.i64, lanes.c, lanes.at, lanes.ptr, lanes.vload, lanes.f
            L = builder.extract_value(Zs.shape, 1)
            LE = builder.extract_value(Es.shape, 1)
            LU = builder.extract_value(Us.shape, 1)
            e, w0 = [], []
            for v in range(nv):
                lv = builder.add(l_, c(4 * v))
                cu = builder.load(ptr(CUs.data, lv), align=8)
                c0 = builder.load(ptr(C0s.data, lv), align=8)
                q = [vload(Qs.data, at(c(t), L, v)) for t in range(3)]
                z = [vload(Zs.data, at(c(t), L, v)) for t in range(4)]
                u = [vload(Us.data, at(builder.add(j_, c(s)), LU, v)) for s in range(4)]
                e0 = builder.fsub(f(cu, u[0], c0), z[0])
                e1 = builder.fsub(f(cu, u[1], c0), f(q[0], e0, z[1]))
                e2 = builder.fsub(f(cu, u[2], c0), f(q[0], e1, f(q[1], e0, z[2])))
                e3 = builder.fsub(f(cu, u[3], c0), f(q[0], e2, f(q[1], e1, f(q[2], e0, z[3]))))
                e.append((e0, e1, e2, e3))
                for s in range(4):
                    builder.store(e[v][s], ptr(Es.data, at(builder.add(j_, c(s)), LE, v)), align=8)
                w0.append(q)
            pre = builder.block
            head = builder.append_basic_block("taps.head")
            body = builder.append_basic_block("taps.body")
            done = builder.append_basic_block("taps.done")
            builder.branch(head)
            builder.position_at_end(head)
            i = builder.phi(i64)
            i.add_incoming(c(0), pre)
            W = []
            for v in range(nv):
                W.append([builder.phi(_V4) for _ in range(3)])
                for t in range(3):
                    W[v][t].add_incoming(w0[v][t], pre)
            builder.cbranch(builder.icmp_signed("<", i, nz_), body, done)
            builder.position_at_end(body)
            for v in range(nv):
                z = vload(Zs.data, at(builder.add(i, c(4)), L, v))
                qn = vload(Qs.data, at(builder.add(i, c(3)), L, v))
                win = W[v] + [qn]  # Q[i], Q[i+1], Q[i+2], Q[i+3]
                r = f(win[3], e[v][0], z)
                r = f(win[2], e[v][1], r)
                r = f(win[1], e[v][2], r)
                r = f(win[0], e[v][3], r)
                builder.store(r, ptr(Zs.data, at(i, L, v)), align=8)
                for t in range(3):
                    W[v][t].add_incoming(win[t + 1], body)
            i.add_incoming(builder.add(i, c(1)), body)
            builder.branch(head)
            builder.position_at_end(done)
            return context.get_dummy_value()

        return sig, codegen

    return servo_pass


_servo_pass4 = _make_servo_pass(1)
_servo_pass8 = _make_servo_pass(2)


@intrinsic
def _splat4(typingctx, A, r, l, x):
    """``A[r, l:l+4] = x`` as one vector store (A C-contiguous)."""
    sig = types.void(A, r, l, x)

    def codegen(context, builder, signature, args):
        aa, r_, l_, x_ = args
        As = context.make_array(signature.args[0])(context, builder, aa)
        idx = builder.add(builder.mul(r_, builder.extract_value(As.shape, 1)), l_)
        v = builder.insert_element(ir.Constant(_V4, None), x_, ir.Constant(ir.IntType(32), 0))
        v = builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(ir.IntType(32), 4), None))
        builder.store(v, builder.bitcast(builder.gep(As.data, [idx]), _V4.as_pointer()), align=8)
        return context.get_dummy_value()

    return sig, codegen


@nb.njit(cache=True, fastmath=_FM)
def _servo_block(Z, Q, nz, CU, C0, UB, nb_, E, lb, le):
    """Servo of lanes ``lb .. le-1`` (multiples of 4; the others are over, :func:`_live_lanes`) over the
    ``nb_`` samples of a block: ``E[j, l] = e[k0 + j]`` from the inputs
    ``UB[j, l]``; ``Z[:, l]`` holds the pending memory sums of lane l (the transposed direct form of
    :func:`simulate_into`; rows of ``Z`` and ``Q`` past ``nz`` are zero, so ``z_{nz}`` stays 0).
    Four samples per pass (:func:`_make_servo_pass`); lanes that are not live have zero taps and
    gains: they give 0.
    """
    j = 0
    while j + T_SERVO <= nb_:
        l = lb
        while l + 8 <= le:
            _servo_pass8(Z, Q, nz, l, E, j, UB, CU, C0)
            l += 8
        if l < le:
            _servo_pass4(Z, Q, nz, l, E, j, UB, CU, C0)
        j += T_SERVO
    for jj in range(j, nb_):
        for l in range(lb, le):
            E[jj, l] = C0[l] + CU[l] * UB[jj, l] - Z[0, l]
        for i in range(nz):
            for l in range(lb, le):
                Z[i, l] = Z[i + 1, l] + Q[i, l] * E[jj, l]


def _pendulum_sample_ir(lanes, Ss, Es, j_, kpos_, ts_):
    """The IR of :func:`_make_pendulum_pass`'s sample (its docstring says which operations, in which
    order); returns the mask of the lanes that want a look."""
    builder = lanes.b
    c, cv, f, each, V = lanes.c, lanes.cv, lanes.f, lanes.each, lanes.V
    LS = builder.extract_value(Ss.shape, 1)
    LE = builder.extract_value(Es.shape, 1)
    fabs = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V4, [_V4]), "llvm.fabs.v4f64")
    mul, add, sub, neg = builder.fmul, builder.fadd, builder.fsub, builder.fneg
    tsv = lanes.splat(ts_)
    one = cv(1.0)
    jt = builder.add(j_, c(BLOCK))
    jb = builder.add(j_, c(2 * BLOCK))

    def srow(fld):
        return [lanes.ld(Ss, LS, c(fld), v) for v in V]

    def sput(xs, fld):
        for v in V:
            lanes.st(xs[v], Ss, LS, c(fld), v)

    def erow(r):
        return [lanes.ld(Es, LE, r, v) for v in V]

    w = each(add, srow(_F_W0), erow(j_))
    th0 = srow(_F_TH)
    th = each(lambda a, b: builder.select(kpos_, a, b), each(f, tsv, w, th0), th0)
    sput(th, _F_TH)
    bk, sb, cb = srow(_F_BT), srow(_F_SB), srow(_F_CB)
    dl = each(mul, w, srow(_F_CK))
    dl = each(mul, cb, dl)
    dl = each(f, srow(_F_CD), srow(_F_DL), dl)
    dl = each(f, each(neg, sb), srow(_F_CG), dl)
    sput(each(add, bk, dl), _F_BT)
    sput(dl, _F_DL)
    x2 = each(mul, dl, dl)

    def series(last, consts):
        t = each(f, x2, cv(-last), one)
        for k in consts:
            t = each(f, each(neg, each(mul, x2, cv(k))), t, one)
        return t

    sd = each(mul, series(_I7, (_I5, _I3)), dl)
    cd = series(_I8, (_I6, _I4, _I2))
    sput(each(f, cb, sd, each(mul, sb, cd)), _F_SB)
    sput(each(f, cb, cd, each(neg, each(mul, sb, sd))), _F_CB)
    d1 = each(sub, erow(jt), th)
    d2 = each(sub, erow(jb), bk)
    acc = each(f, erow(c(3 * BLOCK + 1)), each(mul, d2, d2), srow(_F_ACC))
    acc = each(f, erow(c(3 * BLOCK)), each(mul, d1, d1), acc)
    sput(acc, _F_ACC)
    mask = c(0)
    for v in V:
        big = builder.fcmp_unordered(">=", builder.call(fabs, [dl[v]]), cv(_SMALL))
        bits = builder.zext(builder.bitcast(big, ir.IntType(4)), lanes.i64)
        mask = builder.or_(mask, builder.shl(bits, c(4 * v)))
    return mask


def _make_pendulum_pass(nv):
    """One sample of the pendulum and the cost of the ``4 * nv`` lanes ``l .. l+4nv-1``, as an LLVM
    intrinsic: the pendulum half of :func:`_step` and the cost term of :func:`_cost_one` on vectors of
    four lanes, with the same operations in the same order and the same fused multiply-adds as LLVM
    gives that scalar code under :data:`_FM`, so each lane's cost equals its serial chain's bit for bit
    (tests/furuta_model/test_kernels.py). The fusions are explicit ``llvm.fma`` calls; the plain
    multiplies and adds carry no fast-math flags, so the backend cannot contract them otherwise.
    Negations are exact, so ``fma(-a, b, c)`` is ``c - a b`` rounded once. Fixed by hand where LLVM
    had a choice: ``Ts*beta_dot = fma(-sb, c_g, fma(c_d, dl, cb (c_k w)))``, the sin/cos series as
    nested ``1 - (x2 I) t`` fusions, ``sb' = fma(cb, sd, sb cd)``, ``cb' = fma(cb, cd, -(sb sd))``,
    the cost ``fma(w_theta, d1 d1, fma(w_beta, d2 d2, acc))``.

    State in ``S[field, lane]``; ``E[j, lane]`` holds e[k], ``E[BLOCK + j]``, ``E[2 BLOCK + j]`` the
    measurements, ``E[3 BLOCK]``, ``E[3 BLOCK + 1]`` the weights. ``kpos`` is ``k > 0`` (theta
    integrates from the second sample on). Each operation is issued for every vector before the next
    one, so the ``nv`` chains interleave. Returns a bit mask of the lanes with
    ``|Ts beta_dot| >= _SMALL`` (NaN included), which want a look.

    Written in IR because LLVM, given the scalar lane loop, vectorised it behind runtime alias checks,
    re-materialised every constant of the series in every pass (an absolute address and a broadcast
    each) and reloaded row pointers: about 75 instructions for four lanes.
    """

    @intrinsic
    def pendulum_pass(typingctx, S, E, l, j, kpos, ts):
        sig = types.int64(S, E, l, j, kpos, ts)

        def codegen(context, builder, signature, args):
            sa, ea, l_, j_, kpos_, ts_ = args
            Ss = context.make_array(signature.args[0])(context, builder, sa)
            Es = context.make_array(signature.args[1])(context, builder, ea)
            return _pendulum_sample_ir(_Lanes(builder, l_, nv), Ss, Es, j_, kpos_, ts_)

        return sig, codegen

    return pendulum_pass


_pendulum_pass4 = _make_pendulum_pass(1)
_pendulum_pass8 = _make_pendulum_pass(2)


@nb.njit(cache=True, inline="always")
def _neutral_lane(S, E, Z, Q, CU, C0, l):
    # a lane that is over (diverged, or past its experiment's end): zero state, taps and gains, so it
    # computes harmless zeros and is never looked at again (S[_F_OK] = 0)
    for f in range(_NF):
        S[f, l] = 0.0
    S[_F_CB, l] = 1.0
    S[_F_CD, l] = 1.0
    for j in range(E.shape[0]):
        E[j, l] = 0.0
    for i in range(Z.shape[0]):
        Z[i, l] = 0.0
        Q[i, l] = 0.0
    CU[l] = 0.0
    C0[l] = 0.0


@nb.njit(cache=True, inline="always")
def _check_lanes(S, E, Z, Q, CU, C0, lb, le, sync):
    """After a sample: stop diverged lanes of ``lb .. le-1`` (neutral, reported inf), resync sin/cos of the
    others (every lane at the resync sample, else those with ``|Ts beta_dot| >= _SMALL``), as _cost_one
    does."""
    for l in range(lb, le):
        dl = S[_F_DL, l]
        if S[_F_OK, l] != 0.0 and (sync or not abs(dl) < _SMALL):
            if _healthy(S[_F_TH, l], dl, S[_F_ACC, l]):
                S[_F_SB, l] = math.sin(S[_F_BT, l])
                S[_F_CB, l] = math.cos(S[_F_BT, l])
            else:
                _neutral_lane(S, E, Z, Q, CU, C0, l)


@nb.njit(cache=True, fastmath=_FM)
def _pendulum_block(S, E, Z, Q, CU, C0, lb, le, k0, nb_, ts):
    """Pendulum and cost of lanes ``lb .. le-1`` (multiples of 4; the others are over, :func:`_live_lanes`)
    over samples [k0, k0 + nb_) (``E[j, l]`` =
    e[k0 + j] of lane l, ``E[BLOCK + j, l]``, ``E[2 BLOCK + j, l]`` its theta and beta measurements,
    ``E[3 BLOCK, l]``, ``E[3 BLOCK + 1, l]`` its weights: 0 in a block before the lane's first counted
    sample, which adds an exact 0 to its sum), eight lanes per pass (:func:`_make_pendulum_pass`).

    After the resync sample, or a sample where a lane has ``|Ts beta_dot| >= _SMALL``, the lanes are
    looked at (:func:`_check_lanes`), as :func:`_cost_one` does. A term that is not finite makes the
    sum NaN, which the next check reports as divergence, as the serial chain does: it can only come
    from a theta or beta that fails the same check (excluded measurements are 0).
    """
    for j in range(nb_):
        k = k0 + j
        nbig = 0
        l = lb
        while l + 8 <= le:
            nbig |= _pendulum_pass8(S, E, l, j, k > 0, ts)
            l += 8
        if l < le:
            nbig |= _pendulum_pass4(S, E, l, j, k > 0, ts)
        sync = (k & (_RESYNC - 1)) == _RESYNC - 1
        if nbig > 0 or sync:
            _check_lanes(S, E, Z, Q, CU, C0, lb, le, sync)


@nb.njit(cache=True)
def _fill_block(U, Yth, Ybe, lengths, start, LE, lb, le, k0, nb_, UB, E):
    """Inputs ``UB[j, l]`` and measurements (``E[BLOCK + j, l]``, ``E[2 BLOCK + j, l]``) of lanes ``lb .. le-1`` for
    samples [k0, k0 + nb_), lane-innermost; 0 past the end of a lane's experiment, and 0 for the
    measurements of a block before its first counted sample (blocks never straddle it), so that a
    NaN in an excluded transient cannot reach the sum. Lanes come in runs of one experiment (the
    pairs are experiment-major): for a run of whole vectors of one experiment each array is read once
    per sample and broadcast into every vector of the run; a vector that straddles two experiments is
    filled lane by lane."""
    jt, jb = BLOCK, 2 * BLOCK
    l4 = lb
    while l4 < le:
        e = LE[l4]
        g1 = l4  # lanes l4 .. g1-1: whole vectors of experiment e
        while g1 < le and LE[g1] == e and LE[g1 + 3] == e:
            g1 += 4
        if g1 > l4:
            # one load per array and sample for the run of vectors, a broadcast store per vector
            jn = min(nb_, max(lengths[e] - k0, 0))
            ue = U[e, k0:k0 + jn]
            counted = k0 >= start[e]
            for j in range(jn):
                u = ue[j]
                for g in range(l4, g1, 4):
                    _splat4(UB, j, g, u)
            if counted:
                yt = Yth[e, k0:k0 + jn]
                yb = Ybe[e, k0:k0 + jn]
                for j in range(jn):
                    a = yt[j]
                    b = yb[j]
                    for g in range(l4, g1, 4):
                        _splat4(E, jt + j, g, a)
                        _splat4(E, jb + j, g, b)
            else:
                for j in range(jn):
                    for g in range(l4, g1, 4):
                        _splat4(E, jt + j, g, 0.0)
                        _splat4(E, jb + j, g, 0.0)
            for j in range(jn, nb_):
                for g in range(l4, g1, 4):
                    _splat4(UB, j, g, 0.0)
                    _splat4(E, jt + j, g, 0.0)
                    _splat4(E, jb + j, g, 0.0)
            l4 = g1
        else:
            for l in range(l4, l4 + 4):
                e = LE[l]
                n = lengths[e]
                counted = k0 >= start[e]
                for j in range(nb_):
                    k = k0 + j
                    live = k < n
                    UB[j, l] = U[e, k] if live else 0.0
                    E[jt + j, l] = Yth[e, k] if live and counted else 0.0
                    E[jb + j, l] = Ybe[e, k] if live and counted else 0.0
            l4 += 4


@nb.njit(cache=True)
def _lanes_setup(P, X0, lengths, start, ts, memory, order, q0, n_real, n_p, L, LE, NL, SL, Z, Q, CU, C0, S):
    """Taps, servo constants and initial states of pairs ``order[q0 .. q0+n_real-1]`` (pair q: set
    ``q % n_p`` on experiment ``q // n_p``). Invalid sets and padding lanes get neutral values (zero input
    gain, taps and state): they compute harmless zeros, and ``S[_F_OK]`` = 0 reports them as inf."""
    for l in range(L):
        q = order[q0 + min(l, n_real - 1)]
        e = q // n_p
        p = q % n_p
        LE[l] = e
        NL[l] = lengths[e] if l < n_real else 0
        SL[l] = start[e]
        for f in range(_NF):
            S[f, l] = 0.0
        S[_F_CB, l] = 1.0
        S[_F_CD, l] = 1.0
        if l < n_real and _valid(P, p):
            n = lengths[e]
            m = min(memory, n) if memory > 0 else n
            if m < 1:
                m = 1
            ok, qs, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, p, X0, e, m, ts)
            for i in range(m - 1):
                Q[i, l] = qs[i]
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


# not inlined: inlined into _batch_unit it made the unit 2-6 % slower (CPU, interleaved against 0a7098c);
# explicit flags (its caller's), so that no compile order picks them (see _lane_setup)
@nb.njit(cache=True, fastmath=_FM)
def _live_lanes(S, L):
    """The lanes still running, as a range of whole vectors ``lb .. le-1`` (empty: ``lb >= le``): a lane is
    over once ``S[_F_OK]`` is 0 (invalid, diverged, past its record's end, padding; its cost is settled and
    its state never read again), so the passes skip the vectors before the first live lane and after the
    last one: the lanes of short records once those end (the pairs are experiment-major), whole units
    of diverged sets. The live lanes compute exactly what they computed beside the others."""
    lb, le = L, 0
    for l in range(L):
        if S[_F_OK, l] != 0.0:
            lb = min(lb, l)
            le = l + 1
    return lb // 4 * 4, (le + 3) // 4 * 4


@nb.njit(cache=True)
def _unit_memory(lengths, memory, order, q0, n_real, n_p):
    # the longest memory among the unit's lanes, and the last sample any of them needs
    nz, kmax = 0, 0
    for i in range(q0, q0 + n_real):
        n = lengths[order[i] // n_p]
        m = min(memory, n) if memory > 0 else n
        nz = max(nz, m - 1)
        kmax = max(kmax, n)
    return nz, kmax


# explicit flags (its caller's), so that no compile order picks them (see _lane_setup)
@nb.njit(cache=True, fastmath=_FM)
def _compact_lanes(S, E, Z, Q, CU, C0, LE, ID, POS, lb, le):
    """Move the live lanes of ``lb .. le-1`` to ``lb ..`` in their order (their state, taps, memory and
    experiment, column by column: a lane computes the same wherever it sits; ``ID[position]`` is the
    unit's lane, ``POS[lane]`` its position, -1 once over) and make the rest neutral and over; returns
    the new end. Called when it saves a vector of four."""
    dst = lb
    for l in range(lb, le):
        if S[_F_OK, l] != 0.0:
            if dst != l:
                for f in range(_NF):
                    S[f, dst] = S[f, l]
                for r in range(Z.shape[0]):
                    Z[r, dst] = Z[r, l]
                    Q[r, dst] = Q[r, l]
                CU[dst] = CU[l]
                C0[dst] = C0[l]
                LE[dst] = LE[l]
                ID[dst] = ID[l]
                POS[ID[l]] = dst
            dst += 1
        elif ID[l] >= 0:
            POS[ID[l]] = -1
    for l in range(dst, le):
        # the last live lane's experiment: LE stays sorted, as _fill_block's runs of one experiment need
        _neutral_lane(S, E, Z, Q, CU, C0, l)
        LE[l] = LE[max(dst - 1, lb)]
        ID[l] = -1
    return dst


@nb.njit(cache=True, fastmath=_FM)
def _abandon_sets(S, E, Z, Q, CU, C0, ID, order, q0, n_real, n_p, res, cur, tot, thr):
    """Stop the running lanes of every set whose partial cost, summed over the unit's lanes of that set
    (running lanes: the sum so far; finished ones: their cost, inf if diverged or invalid), is at least
    ``thr`` (which :func:`batch_cost_above` raises by a margin that covers any order of the sum over the
    experiments): each
    term is a non-negative square times a non-negative weight and IEEE sums are monotone, so such a
    set's full cost is ``>= thr`` too. Its stopped lanes report their partial sums (``res``), which are
    not the costs. Lanes of the set in other units only add to the cost, so the rule holds for any
    layout."""
    for i in range(n_real):
        cur[i] = res[i]
        tot[order[q0 + i] % n_p] = 0.0
    for l in range(ID.shape[0]):
        if ID[l] >= 0 and S[_F_OK, l] != 0.0:
            cur[ID[l]] = S[_F_ACC, l]
    for i in range(n_real):
        tot[order[q0 + i] % n_p] += cur[i]
    for l in range(ID.shape[0]):
        if ID[l] >= 0 and S[_F_OK, l] != 0.0 and tot[order[q0 + ID[l]] % n_p] >= thr:
            res[ID[l]] = S[_F_ACC, l]
            _neutral_lane(S, E, Z, Q, CU, C0, l)


@nb.njit(cache=True, fastmath=_FM)
def _batch_unit(P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, order, q0, n_real, n_p, L,
                thr, res):
    """Eq. 13 cost of pairs ``order[q0 .. q0+n_real-1]`` (pair q: set ``q % n_p``, experiment ``q // n_p``)
    into ``res``; the arithmetic of :func:`_cost_one` lane by lane (sums in the same order up to FMA
    contraction), inf where invalid or diverged. Lanes may belong to different experiments (own input,
    measurements, length, start and memory); a lane is finished at its experiment's last sample. When
    the lanes that are over leave a whole vector of four free, the live ones are moved together
    (:func:`_compact_lanes`). ``thr`` < inf: after each block, the lanes of sets whose partial cost has
    reached ``thr`` stop (:func:`_abandon_sets`; their ``res`` are partial sums, ``>= thr`` summed
    over the set's experiments)."""
    nz, kmax = _unit_memory(lengths, memory, order, q0, n_real, n_p)
    rows = nz + T_SERVO + 1
    Z = np.zeros((rows, L))
    Q = np.zeros((rows, L))
    CU = np.zeros(L)
    C0 = np.zeros(L)
    S = np.empty((_NF, L))
    E = np.zeros((3 * BLOCK + 2, L))
    UB = np.empty((BLOCK, L))
    LE = np.empty(L, dtype=np.int64)
    NL = np.empty(L, dtype=np.int64)
    SL = np.empty(L, dtype=np.int64)
    ID = np.empty(L, dtype=np.int64)
    POS = np.empty(L, dtype=np.int64)
    cur = np.empty(max(n_real, 1))
    tot = np.zeros(n_p)
    _lanes_setup(P, X0, lengths, start, ts, memory, order, q0, n_real, n_p, L, LE, NL, SL, Z, Q, CU, C0, S)
    for l in range(L):
        ID[l] = l if l < n_real else -1
        POS[l] = l
        res[l] = np.inf
        if l < n_real and NL[l] <= 0 and S[_F_OK, l] != 0.0 and _healthy(S[_F_TH, l], S[_F_DL, l], S[_F_ACC, l]):
            res[l] = 0.0  # an empty record: nothing to sum, as _cost_one
    k0 = 0
    jw = 3 * BLOCK
    n_live = L  # lanes 0 .. n_live-1 may be live (the compacted range)
    while k0 < kmax:
        lb, le = _live_lanes(S, n_live)
        if lb >= le:
            break  # every lane is over: every cost is settled
        n_on = 0
        for l in range(lb, le):
            if S[_F_OK, l] != 0.0:
                n_on += 1
        if (n_on + 3) // 4 * 4 < le - lb:
            n_live = _compact_lanes(S, E, Z, Q, CU, C0, LE, ID, POS, lb, le)
            lb, le = _live_lanes(S, n_live)
        # blocks end at every lane's end and first counted sample: a lane counts all of a block or none
        k1 = min(k0 + BLOCK, kmax)
        for l in range(n_real):  # NL, SL: by the unit's lane (ID, POS: where it sits)
            if NL[l] > k0:
                k1 = min(k1, NL[l])
            if SL[l] > k0:
                k1 = min(k1, SL[l])
        for l in range(L):
            sl = SL[ID[l]] if ID[l] >= 0 else SL[l]
            E[jw, l] = w_theta if k0 >= sl else 0.0
            E[jw + 1, l] = w_beta if k0 >= sl else 0.0
        nb_ = k1 - k0
        _fill_block(U, Yth, Ybe, lengths, start, LE, lb, le, k0, nb_, UB, E)
        _servo_block(Z, Q, nz, CU, C0, UB, nb_, E, lb, le)
        _pendulum_block(S, E, Z, Q, CU, C0, lb, le, k0, nb_, ts)
        for i in range(n_real):
            l = POS[i]
            if NL[i] == k1 and l >= 0:
                if S[_F_OK, l] != 0.0 and _healthy(S[_F_TH, l], S[_F_DL, l], S[_F_ACC, l]):
                    res[i] = S[_F_ACC, l]
                _neutral_lane(S, E, Z, Q, CU, C0, l)
        if thr < np.inf:
            _abandon_sets(S, E, Z, Q, CU, C0, ID, order, q0, n_real, n_p, res, cur, tot, thr)
        k0 = k1


@nb.njit(cache=True)
def _pair_order(n_q):
    # the pairs in their own order (batch_cost's experiment-major layout); not in the parallel function,
    # where np.arange would become a parallel loop of its own (one more fork and join a call)
    order = np.empty(n_q, dtype=np.int64)
    for q in range(n_q):
        order[q] = q
    return order


@nb.njit(cache=True, parallel=True)
def batch_cost(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, out):
    """Fused simulation + Eq. 13 cost per (parameter set, experiment); inf where invalid or diverged.

    ``start[e]`` is the first sample that counts (transient exclusion). ``out``: (np, ne). ``U``,
    ``Yth``, ``Ybe``: (ne, nmax), read only before each experiment's length. The (set, experiment)
    pairs, experiment-major, are cut into units of at most :data:`LANES` lanes, as evenly as possible
    (:func:`_batch_unit`: vectorised across the lanes), in parallel. Each entry equals
    :func:`_cost_one` of its pair to rounding (FMA contraction may differ).
    """
    n_p = P.shape[0]
    n_e = U.shape[0]
    n_q = n_p * n_e
    if n_q == 0:
        return
    n_c = (n_q + LANES - 1) // LANES
    per = (n_q + n_c - 1) // n_c
    L = (per + 3) // 4 * 4
    order = _pair_order(n_q)
    for c in nb.prange(n_c):
        q0 = c * per
        nr = min(per, n_q - q0)
        res = np.empty(L)
        _batch_unit(P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, order, q0, nr, n_p, L,
                    np.inf, res)
        for l in range(nr):
            q = q0 + l
            out[q % n_p, q // n_p] = res[l]


#: parameter sets per unit of work of :func:`batch_cost_above` (whole sets, so that a unit sees a set's
#: whole partial cost): 25 sets make 2 units of 13 and 12 sets (65 and 60 lanes of 5 experiments), one
#: per core. Larger than batch_cost's units because they shrink: once most sets have stopped, the few
#: vectors left of a small unit leave the pendulum pass latency-bound (on the 61 generations of the
#: paper's run, CPU against batch_cost's on one thread: 0.52 with units of 7 sets, 0.47 with 13)
SETS_PER_UNIT = 13


@nb.njit(cache=True)
def _set_major_order(n_p, n_e, n_c):
    # pairs (q = e n_p + p) by units of whole sets (n_p // n_c sets, one more in the first n_p % n_c
    # units), experiment-major inside a unit; unit c is order[first[c] .. first[c + 1] - 1]
    sp, extra = n_p // n_c, n_p % n_c
    order = np.empty(n_p * n_e, dtype=np.int64)
    first = np.empty(n_c + 1, dtype=np.int64)
    i = 0
    for c in range(n_c):
        a = c * sp + min(c, extra)
        z = a + sp + (1 if c < extra else 0)
        first[c] = i
        for e in range(n_e):
            for p in range(a, z):
                order[i] = e * n_p + p
                i += 1
    first[n_c] = i
    return order, first


@nb.njit(cache=True, parallel=True)
def batch_cost_above(P, U, lengths, X0, Yth, Ybe, start, ts, memory, w_theta, w_beta, above, out):
    """:func:`batch_cost` with an exact early abandon: a set whose cost summed over the experiments is
    ``>= above`` may stop early; its ``out`` row then holds partial sums, whose total over the
    experiments is ``>= above`` (and ``<=`` its cost); every other row is :func:`batch_cost`'s, bit for
    bit (the same lane arithmetic). The pairs are laid out by whole sets (:data:`SETS_PER_UNIT` a
    unit, experiment-major inside it), the lanes of stopped sets are compacted away at block
    boundaries. For an optimizer that only needs the costs below a bound (GWO/FOGWO's leaders:
    ``above`` = the third leader's cost)."""
    n_p = P.shape[0]
    n_e = U.shape[0]
    n_q = n_p * n_e
    if n_q == 0:
        return
    n_c = (n_p + SETS_PER_UNIT - 1) // SETS_PER_UNIT
    sp = n_p // n_c  # sets per unit: sp + 1 for the first n_p % n_c units
    L = ((sp + 1) * n_e + 3) // 4 * 4
    order, first = _set_major_order(n_p, n_e, n_c)
    # the sums of n_e non-negative terms, here and the caller's, in any order, differ by less than
    # 2 (n_e - 1) 1.1e-16 relative: so a partial sum of at least thr is one whose total is >= above.
    # Negative or NaN weights would break the monotone sums: no abandon then.
    thr = above * (1.0 + 1e-15 * (n_e + 10))
    if not (w_theta >= 0.0 and w_beta >= 0.0):
        thr = np.inf
    for c in nb.prange(n_c):
        q0 = first[c]
        nr = first[c + 1] - q0
        res = np.empty(L)
        _batch_unit(P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, order, q0, nr, n_p, L,
                    thr, res)
        for l in range(nr):
            q = order[q0 + l]
            out[q % n_p, q // n_p] = res[l]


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
