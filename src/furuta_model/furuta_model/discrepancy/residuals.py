"""Residual analysis (issue 5, step 2): where model and data disagree.

Output residuals on held-out data per subsystem and time segment, whiteness and input
cross-correlation tests with 99 % bounds, equation errors binned against the states, a sparse
regression of the equation errors on the candidate terms (:func:`analyse_residuals`), and the channels
no library effect explains (:func:`unexplained_structure`).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from .. import _kernels_ext as _kx
from ..experiment import Experiment
from ..initial_state import pre_sample_state
from ..metrics import DEFAULT_TRANSIENT, transient_samples
from ..params import DEFAULT_MEMORY
from .fit import Fit


#: Residual variance over half the variance of its first difference above which it is "slow structure".
SLOW_RATIO = 20.0



def _savgol(y: NDArray[np.float64], ts: float, deriv: int) -> NDArray[np.float64]:
    w = min(31, (y.size // 2) * 2 - 1)
    return signal.savgol_filter(y, w, 3, deriv=deriv, delta=ts, mode="interp")



def _sg(x: NDArray[np.float64], eps: float) -> NDArray[np.float64]:
    return x / np.sqrt(x * x + eps * eps)



def equation_errors(p: ArrayLike, exp: Experiment, *, memory: int | None = DEFAULT_MEMORY) -> dict[str, NDArray[np.float64]]:
    """Equation errors of the servo and the pendulum on measured data, for an extended vector ``p``.

    Rates and accelerations are Savitzky-Golay derivatives (31 samples, cubic) of the measured angles.

    Returns
    -------
    dict
        ``omega, omega_dot, beta, beta_dot, beta_ddot, u_eff`` (measured states, effective input) and
        ``servo`` (V: the input the servo *lacked*, ``[D^alpha omega - a omega - reaction]/b
        + c_arm sg(omega) - u_eff``) and ``pendulum`` (rad/s^2: measured minus model beta_ddot).
    """
    p = np.asarray(p, dtype=np.float64)
    ts = exp.ts
    om = _savgol(exp.theta, ts, 1)
    omd = _savgol(exp.theta, ts, 2)
    bm = exp.beta - p[_kx.I_BETA_OFF]
    bd = _savgol(exp.beta, ts, 1)
    bdd = _savgol(exp.beta, ts, 2)
    ue = np.empty(exp.n)
    _kx.input_chain(np.ascontiguousarray(p), np.ascontiguousarray(exp.u), ts, ue)
    alpha, a, b, gl, d, k = p[:6]
    M = exp.n if memory is None else min(int(memory), exp.n)
    g = _kx.gl_weights_nb(alpha, M)
    w0 = pre_sample_state(alpha, a, b, exp.x0, float(exp.u[0]), ts)[1]  # the Caputo reference before sample 0
    dal = ts ** (-alpha) * signal.lfilter(g, [1.0], om - w0)
    cb, sb = np.cos(bm), np.sin(bm)
    react = p[_kx.I_R_REACT] * (bdd * cb - bd * bd * sb)
    servo = (dal - a * om - react) / b + p[_kx.I_C_ARM] * _sg(om, _kx.EPS_ARM) - ue
    go = p[_kx.I_GRAV_OFF]
    model = (-gl * (sb * math.cos(go) - cb * math.sin(go)) - d * bd + k * om * cb
             - p[_kx.I_C_PEND] * _sg(bd, _kx.EPS_PEND) + p[_kx.I_K_ACC] * omd * cb
             + p[_kx.I_K_CF] * om * om * sb * cb)
    return {"omega": om, "omega_dot": omd, "beta": bm, "beta_dot": bd, "beta_ddot": bdd, "u_eff": ue,
            "u": np.asarray(exp.u, float), "servo": servo, "pendulum": bdd - model}



def _library(ee: dict[str, NDArray[np.float64]], p: NDArray[np.float64]) -> dict[str, tuple[str, NDArray[np.float64]]]:
    """Candidate columns of the equation-error regression: {effect: (subsystem, column)}."""
    ue, om, bm, bd = ee["u_eff"], ee["omega"], ee["beta"], ee["beta_dot"]
    umax = float(np.max(np.abs(ue))) or 1.0
    cb, sb = np.cos(bm), np.sin(bm)
    dt_u = np.gradient(ue)
    return {
        "arm_coulomb_friction": ("servo", -_sg(om, _kx.EPS_ARM)),
        "input_dead_zone": ("servo", -np.sign(ue)),
        "input_delay": ("servo", -dt_u),
        "voltage_saturation": ("servo", np.clip(ue, -0.8 * umax, 0.8 * umax) - ue),
        "input_offset": ("servo", np.ones_like(ue)),
        "pendulum_reaction_on_arm": ("servo", (ee["beta_ddot"] * cb - bd * bd * sb) / p[2]),
        "pendulum_coulomb_friction": ("pendulum", -_sg(bd, _kx.EPS_PEND)),
        "arm_acceleration_coupling": ("pendulum", ee["omega_dot"] * cb),
        "centrifugal_term": ("pendulum", om * om * sb * cb),
        "gravity_offset": ("pendulum", p[3] * cb),
        "beta_sensor_offset": ("pendulum", p[3] * cb),
    }



def _stlsq(y: NDArray[np.float64], A: NDArray[np.float64], names: list[str], t_min: float = 10.0) -> dict[str, Any]:
    """Sequentially thresholded least squares on standardised columns; t statistics of the survivors."""
    sd = A.std(axis=0)
    sd[sd == 0] = 1.0
    keep = list(range(A.shape[1]))
    out: dict[str, Any] = {"terms": {}, "r2": 0.0}
    vy = float(np.var(y)) or 1.0
    for _ in range(A.shape[1]):
        if not keep:
            break
        As = A[:, keep] / sd[keep]
        coef, *_ = np.linalg.lstsq(As, y, rcond=None)
        res = y - As @ coef
        s2 = float(res @ res) / max(y.size - len(keep), 1)
        try:
            cov = s2 * np.linalg.pinv(As.T @ As)
        except np.linalg.LinAlgError:
            break
        t = coef / np.sqrt(np.maximum(np.diag(cov), 1e-300))
        weak = [keep[i] for i in range(len(keep)) if abs(t[i]) < t_min]
        if not weak:
            out["terms"] = {names[keep[i]]: {"coef": float(coef[i] / sd[keep[i]]), "t": float(t[i])}
                            for i in range(len(keep))}
            out["r2"] = float(1 - np.var(res) / vy)
            return out
        worst = min(weak, key=lambda j: abs(t[keep.index(j)]))
        keep.remove(worst)
    out["r2"] = 0.0
    return out



def _whiteness(eps: NDArray[np.float64], u: NDArray[np.float64], lags: int = 25) -> dict[str, float]:
    """Residual autocorrelation and input cross-correlation tests with 99 % bounds (as ``resid``)."""
    e = eps - eps.mean()
    n = e.size
    bound = 2.576 / math.sqrt(n)
    den = float(e @ e) or 1.0
    ac = np.array([float(e[:-k] @ e[k:]) / den for k in range(1, lags + 1)])
    uu = u - u.mean()
    du = math.sqrt(float(uu @ uu) * den) or 1.0
    cc = np.array([float(uu[:n - k] @ e[k:]) / du for k in range(0, lags + 1)])
    ratio = float(np.var(e) / (0.5 * np.var(np.diff(e)) + 1e-300))
    return {"autocorr_outside": float(np.mean(np.abs(ac) > bound)), "autocorr_max": float(np.max(np.abs(ac))),
            "crosscorr_outside": float(np.mean(np.abs(cc) > bound)), "crosscorr_max": float(np.max(np.abs(cc))),
            "bound99": bound, "slow_ratio": ratio, "rms": float(np.sqrt(np.mean(e * e)))}



def _quant_step(y: NDArray[np.float64]) -> float:
    d = np.abs(np.diff(y))
    d = d[d > 1e-12]
    return float(np.percentile(d, 5)) if d.size else 0.0



def _binned(x: NDArray[np.float64], y: NDArray[np.float64], bins: int = 12) -> dict[str, Any]:
    q = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    if q.size < 3:
        return {"centers": [], "means": [], "structure": 0.0}
    idx = np.clip(np.searchsorted(q, x, side="right") - 1, 0, q.size - 2)
    cnt = np.bincount(idx, minlength=q.size - 1)
    m = np.bincount(idx, weights=y, minlength=q.size - 1) / np.maximum(cnt, 1)
    c = np.bincount(idx, weights=x, minlength=q.size - 1) / np.maximum(cnt, 1)
    sd = float(np.std(y)) or 1.0
    return {"centers": c.tolist(), "means": m.tolist(), "structure": float(np.std(m[cnt > 0]) / sd)}



def analyse_residuals(fit: Fit, train: Sequence[Experiment], test: Sequence[Experiment], *,
                      memory: int | None = DEFAULT_MEMORY, transient: float = DEFAULT_TRANSIENT,
                      segment: float = 2.0) -> dict[str, Any]:
    """Where model and data disagree (issue 5, step 2), as a JSON-friendly dict.

    ``subsystems``: held-out fit loss and residual tests of theta (servo) and beta (pendulum);
    ``segments``: the worst time segments (held-out); ``vs_state``: binned equation errors of the servo
    and the pendulum against omega, sign(omega), |u|, beta, beta_dot, theta_ddot (training data);
    ``regression``: sparse regression of the equation errors on the candidate library (training).
    """
    s = fit.structure
    p = s.expand(fit.x)
    out: dict[str, Any] = {"subsystems": {}, "segments": [], "vs_state": {}, "regression": {}}
    # output residuals on held-out data
    res_th, res_be, us = [], [], []
    segs = []
    for e in test:
        tr = s.predict(fit.x, e, memory=memory)
        k0 = transient_samples(e.ts, transient)
        rt = (e.theta - tr.theta)[k0:]
        rt = rt - rt.mean()  # theta0 estimated, as in the fits
        rb = (e.beta - tr.beta)[k0:]
        res_th.append(rt)
        res_be.append(rb)
        us.append(e.u[k0:])
        L = max(int(round(segment / e.ts)), 1)
        for j in range(0, rt.size, L):
            segs.append({"experiment": e.name, "t0": (k0 + j) * e.ts, "t1": (k0 + min(j + L, rt.size)) * e.ts,
                         "theta_rms": float(np.sqrt(np.mean(rt[j:j + L] ** 2))),
                         "beta_rms": float(np.sqrt(np.mean(rb[j:j + L] ** 2)))})
    if test:
        rt, rb, uu = np.concatenate(res_th), np.concatenate(res_be), np.concatenate(us)
        qt = np.median([_quant_step(e.theta) for e in test])
        qb = np.median([_quant_step(e.beta) for e in test])
        out["subsystems"] = {
            "servo (theta)": dict(_whiteness(rt, uu), fit=fit.test.get("theta_fit", math.nan), quant_step=float(qt)),
            "pendulum (beta)": dict(_whiteness(rb, uu), fit=fit.test.get("beta_fit", math.nan), quant_step=float(qb)),
        }
        tot = np.array([sg["theta_rms"] + 3 * sg["beta_rms"] for sg in segs])
        out["segments"] = [segs[i] for i in np.argsort(-tot)[:3]]
    # equation errors on training data
    cols: dict[str, list[NDArray[np.float64]]] = {}
    parts: dict[str, list[NDArray[np.float64]]] = {k: [] for k in ("servo", "pendulum", "omega", "sign_omega",
                                                                    "abs_u", "beta", "beta_dot", "theta_ddot", "u")}
    for e in train:
        ee = equation_errors(p, e, memory=memory)
        k0 = max(transient_samples(e.ts, transient), 16)
        sl = slice(k0, e.n - 16)
        for nm, (_, c) in _library(ee, p).items():
            cols.setdefault(nm, []).append(c[sl])
        parts["servo"].append(ee["servo"][sl])
        parts["pendulum"].append(ee["pendulum"][sl])
        parts["omega"].append(ee["omega"][sl])
        parts["sign_omega"].append(np.sign(ee["omega"][sl]))
        parts["abs_u"].append(np.abs(ee["u"][sl]))
        parts["u"].append(ee["u"][sl])
        parts["beta"].append(ee["beta"][sl])
        parts["beta_dot"].append(ee["beta_dot"][sl])
        parts["theta_ddot"].append(ee["omega_dot"][sl])
    P = {k: np.concatenate(v) for k, v in parts.items()}
    for sub in ("servo", "pendulum"):
        out["vs_state"][sub] = {st: _binned(P[st], P[sub]) for st in ("omega", "sign_omega", "abs_u", "u", "beta",
                                                                     "beta_dot", "theta_ddot")}
    lib = _library({"u_eff": np.zeros(3), "omega": np.zeros(3), "beta": np.zeros(3), "beta_dot": np.zeros(3),
                    "beta_ddot": np.zeros(3), "omega_dot": np.zeros(3)}, p)
    for sub in ("servo", "pendulum"):
        names = [n for n, (ss, _) in lib.items() if ss == sub and n not in fit.effects and n != "beta_sensor_offset"]
        if not names:
            continue
        A = np.column_stack([np.concatenate(cols[n]) for n in names])
        reg = _stlsq(P[sub], A, names)
        reg["rms"] = float(np.sqrt(np.mean(P[sub] ** 2)))
        reg["unit"] = "V" if sub == "servo" else "rad/s^2"
        out["regression"][sub] = reg
    out["_plot"] = P
    return out



def unexplained_structure(fit: Fit, analysis: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Channels whose held-out residual is structured beyond the noise floor after the last effect.

    A channel is flagged when its residual autocorrelation leaves the 99 % bounds at more than half
    the lags 1-25, its variance exceeds :data:`SLOW_RATIO` times half its difference variance (slow
    structure, not noise), and its RMS exceeds three quantisation standard deviations
    (``3 q / sqrt(12)``, ``q`` the encoder step read from the data).
    """
    out = []
    for ch, st in analysis.get("subsystems", {}).items():
        floor = 3.0 * st.get("quant_step", 0.0) / math.sqrt(12.0)
        if st["autocorr_outside"] > 0.5 and st["slow_ratio"] > SLOW_RATIO and st["rms"] > max(floor, 1e-12):
            segs = [f"{s_['experiment']} {s_['t0']:.1f}-{s_['t1']:.1f} s" for s_ in analysis.get("segments", [])]
            out.append({"channel": ch, "rms": st["rms"], "noise_floor": floor, "fit": st.get("fit"),
                        "evidence": (f"held-out residual still structured after the last kept effect: "
                                     f"autocorrelation outside the 99 % bounds at {100 * st['autocorr_outside']:.0f} % "
                                     f"of lags, RMS {st['rms']:.4g} rad vs noise floor {floor:.3g} rad; "
                                     f"worst segments: {', '.join(segs)}")})
    return out
