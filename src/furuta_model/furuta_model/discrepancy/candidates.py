"""Candidate effects of the free-run loop (issue 5, step 3): the first-order score test that
pre-ranks them (:func:`score_candidates`), the 1-D scan that starts a candidate's parameter and the
joint local refit with it (:func:`_refit`), and the evidence a step records.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..effects import EFFECTS, Effect, EffectStructure, kernel_effect
from ..registry import SIGNATURE
from .fit import Fit, _Data, _jacobian, fit_structure


def score_candidates(train: _Data, fit: Fit, candidates: Sequence[str]) -> dict[str, float]:
    """First-order score (Lagrange-multiplier) statistic of adding each candidate at its neutral value.

    ``LM = (j_perp . r)^2 / (sigma^2 |j_perp|^2)`` with ``j`` the finite-difference sensitivity of the
    residuals to the effect's parameter (a step of ``probe``; for saturation the step from off to 80 %
    of the largest input), projected orthogonally to the current parameters' sensitivities. For
    one-sided parameters, a score pointing out of the feasible side counts 0. Chi-square(1) under the
    null of no effect when the residuals are white.
    """
    s = fit.structure
    r0 = train.residuals(s, fit.x[None, :])[0]
    J = _jacobian(train, s, fit.x, r0)
    sig2 = float(r0 @ r0) / r0.size
    full = s.expand(fit.x)
    cands = [kernel_effect(c) for c in candidates]
    P = np.repeat(full[None, :], len(cands), axis=0)
    steps = np.empty(len(cands))
    for i, e in enumerate(cands):
        if e.identifier == "voltage_saturation":
            P[i, e.index] = 0.8 * float(np.max(np.abs(train.U)))
            steps[i] = 1.0
        else:
            P[i, e.index] = e.neutral + e.probe
            steps[i] = e.probe
    full_struct = EffectStructure([e.identifier for e in EFFECTS.values() if e.index is not None],
                                  replace_coupling=False)
    Xf = np.array([full_struct.reduce(q) for q in P])
    if s.replace_coupling:
        Xf[:, 5] = 0.0
    R = train.residuals(full_struct, Xf)
    Q, _ = np.linalg.qr(J)
    out: dict[str, float] = {}
    for i, e in enumerate(cands):
        j = (R[i] - r0) / steps[i]
        jp = j - Q @ (Q.T @ j)
        nn = float(jp @ jp)
        if nn <= 0 or sig2 <= 0:
            out[e.identifier] = 0.0
            continue
        g = float(jp @ r0)
        one_sided = e.bounds[0] >= e.neutral or e.identifier == "voltage_saturation"
        if one_sided and g > 0:  # best step -g/nn would be negative: infeasible
            out[e.identifier] = 0.0
            continue
        out[e.identifier] = g * g / (sig2 * nn)
    return out



def _scan_values(e: Effect, data: _Data) -> NDArray[np.float64]:
    lo, hi = e.bounds
    if e.identifier == "voltage_saturation":
        umax = float(np.max(np.abs(data.U)))
        return np.clip(umax * np.linspace(0.3, 1.0, 15), lo, hi)
    if lo >= 0:
        return np.concatenate([[lo], lo + (hi - lo) * np.geomspace(1e-3, 0.6, 15)])
    g = (hi - lo) / 2 * np.geomspace(1e-3, 0.5, 8)
    return np.concatenate([-g[::-1], [0.0], g])



def _start_with(struct: EffectStructure, base_x: NDArray[np.float64], base_struct: EffectStructure,
                new: Effect, data: _Data) -> NDArray[np.float64]:
    """Start vector for ``struct`` = ``base_struct`` + ``new``: scan the new parameter with the rest fixed."""
    p = base_struct.expand(base_x)
    if struct.replace_coupling and not base_struct.replace_coupling:
        p = p.copy()
        p[5] = 0.0
    x = struct.reduce(p)
    j = struct.param_names.index(new.param)
    vals = _scan_values(new, data)
    X = np.repeat(x[None, :], vals.size, axis=0)
    X[:, j] = vals
    c = data.cost(struct, X)
    x[j] = vals[int(np.argmin(c))]
    return x



def _refit(cur: Fit, e: Effect, train: _Data, test: _Data, replace: bool, max_nfev: int) -> Fit:
    base_struct = cur.structure
    s = EffectStructure(list(cur.effects) + [e.identifier], replace_coupling=replace or cur.replace_coupling)
    x0 = _start_with(s, cur.x, base_struct, e, train)
    return fit_structure(s, train, x0, max_nfev=max_nfev, test=test)



def _evidence(e: Effect, score: float, analysis: Mapping[str, Any]) -> dict[str, Any]:
    reg = analysis.get("regression", {})
    sub = "servo" if e.subsystem in ("servo", "input") else "pendulum"
    term = reg.get(sub, {}).get("terms", {}).get(e.identifier)
    if e.identifier == "beta_sensor_offset":
        term = reg.get("pendulum", {}).get("terms", {}).get("gravity_offset")
    state = SIGNATURE.get(e.identifier, "omega")
    binned = analysis.get("vs_state", {}).get(sub, {}).get(state, {})
    subs = analysis.get("subsystems", {})
    return {"subsystem": e.subsystem, "score_test": score,
            "regression_t": None if term is None else term["t"],
            "regression_coef": None if term is None else term["coef"],
            "signature_state": state, "binned_structure": binned.get("structure"),
            "theta_fit_before": subs.get("servo (theta)", {}).get("fit"),
            "beta_fit_before": subs.get("pendulum (beta)", {}).get("fit")}
