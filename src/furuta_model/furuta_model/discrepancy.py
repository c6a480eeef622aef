"""The discrepancy workflow: find where model and data disagree, name the missing effect, add it.

Steps (issue 5):

1. identify the base model (the paper's six parameters; :func:`furuta_model.identification.identify`:
   FOGWO + least-squares polish), measure its held-out gap;
2. analyse the residuals (:func:`analyse_residuals`): per subsystem (servo theta, pendulum beta), in
   time segments, against states and input (binned equation errors vs omega, sign omega, |u|, beta,
   beta_dot, theta_ddot), whiteness and input cross-correlation tests with 99 % bounds (as MATLAB
   ``resid``), and a sparse (sequentially thresholded) regression of the *equation errors* of the servo
   and the pendulum on a library of candidate terms;
3. rank the candidate effects of :data:`furuta_model.effects.EFFECTS`: a first-order score
   (Lagrange-multiplier) test at the current estimate pre-ranks all of them; the ``n_refit`` best are
   refitted, each added to the model with the base parameters free (a 1-D scan of the new parameter,
   then a joint least-squares fit), and ranked by BIC on the training data;
4. the BIC-best candidate is kept only if **both** ``BIC`` improves by more than :data:`BIC_MARGIN`
   (10) **and** the held-out cost drops by more than :data:`HELDOUT_MIN_DROP` (2 %) of its value; a
   parameter fitted to noise lowers the training cost by about one noise variance and does not lower
   the held-out cost at all, so neither test alone is enough and both together keep clean data clean.
   Repeat until no candidate passes or ``max_effects`` effects are named.

Structure the library cannot explain is reported as *unexplained* (:func:`unexplained_structure`):
a channel whose final held-out residual fails the whiteness test, is dominated by slow structure
(variance ratio to the difference variance above :data:`SLOW_RATIO`) and is well above the encoder
quantisation floor.

Information criterion: ``BIC = N ln(SSE/N) + d ln N`` with ``N`` the number of counted residual
samples (theta and beta) and ``SSE`` the Eq. 13 cost. In every cost, fit and residual of this module
the initial arm angle theta0 of each experiment is estimated in closed form (theta feeds nothing back,
so the best theta0 removes the mean theta residual): a single noisy first sample would otherwise
offset theta for the whole run, and effects would be named for fixing that offset.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from . import _kernels_ext as _kx
from .effects import EFFECTS, Effect, EffectStructure, full_vector, get_effect, simulate_full
from .errors import InvalidInputError
from .experiment import Experiment
from .metrics import DEFAULT_TRANSIENT, fit_percent, transient_samples
from .params import ParamsLike, as_params

__all__ = [
    "BIC_MARGIN", "HELDOUT_MIN_DROP", "SLOW_RATIO", "Fit", "Step", "DiscoveryResult", "discover",
    "fit_structure", "analyse_residuals", "score_candidates", "unexplained_structure", "planted_experiments",
    "PLANT_RANGES", "equation_errors",
]

#: BIC must improve by more than this (training data).
BIC_MARGIN = 10.0
#: The held-out cost must drop by more than this fraction of its value.
HELDOUT_MIN_DROP = 0.02
#: Residual variance over half the variance of its first difference above which it is "slow structure".
SLOW_RATIO = 20.0

ProgressFn = Callable[[str], None]


# ------------------------------------------------------------------------------------------------
# data and fitting
# ------------------------------------------------------------------------------------------------

class _Data:
    """Experiments packed for the kernels (the fields of structure.PreparedData)."""

    def __init__(self, exps: Sequence[Experiment], memory: int | None, transient: float,
                 w_theta: float, w_beta: float) -> None:
        if not exps:
            raise InvalidInputError("need at least one experiment")
        self.experiments = tuple(exps)
        self.ts = float(exps[0].ts)
        for e in exps:
            if abs(e.ts - self.ts) > 1e-9 * self.ts:
                raise InvalidInputError(f"experiment {e.name!r} has ts={e.ts}, others {self.ts}: resample")
        k0 = transient_samples(self.ts, transient)
        self.lengths = np.array([e.n for e in exps], dtype=np.int64)
        for e in exps:
            if e.n <= k0 + 10:
                raise InvalidInputError(f"experiment {e.name!r} is too short ({e.n} samples) for the "
                                        f"transient exclusion of {transient} s")
        nmax = int(self.lengths.max())
        E = len(exps)
        self.U = np.zeros((E, nmax))
        self.Yth = np.zeros((E, nmax))
        self.Ybe = np.zeros((E, nmax))
        for i, e in enumerate(exps):
            self.U[i, :e.n] = e.u
            self.Yth[i, :e.n] = e.theta
            self.Ybe[i, :e.n] = e.beta
        self.X0 = np.ascontiguousarray([np.asarray(e.x0, float) for e in exps])
        self.start = np.full(E, k0, dtype=np.int64)
        self.memory = memory
        self.w_theta = float(w_theta)
        self.w_beta = float(w_beta)
        self.transient = float(transient)
        idx = np.arange(nmax)[None, :]
        self.mask = (idx >= self.start[:, None]) & (idx < self.lengths[:, None])
        self.n_res = int(2 * self.mask.sum())
        self.yth = self.Yth[self.mask]
        self.ybe = self.Ybe[self.mask]
        self.sw = np.array([math.sqrt(self.w_theta), math.sqrt(self.w_beta)])
        self.counts = self.mask.sum(axis=1).astype(np.int64)
        self.seg_start = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)

    @property
    def n_experiments(self) -> int:
        return len(self.experiments)

    def residuals(self, struct: EffectStructure, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Weighted residual vectors ``(n, n_res)`` (theta block then beta block); 10 rad where NaN.

        theta0 of every experiment is estimated in closed form (variable projection): theta enters
        nothing else in the model, so the best initial arm angle removes the mean theta residual of
        the experiment. One noisy first sample would otherwise offset theta for the whole run.
        """
        th, be = struct.trajectories(np.atleast_2d(X), self)
        rt = self.yth[None, :] - th[:, self.mask]
        rt -= np.repeat(np.add.reduceat(rt, self.seg_start, axis=1) / self.counts, self.counts, axis=1)
        R = np.concatenate([self.sw[0] * rt, self.sw[1] * (self.ybe[None, :] - be[:, self.mask])], axis=1)
        R[~np.isfinite(R)] = 10.0
        return R

    def theta_offsets(self, struct: EffectStructure, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The estimated theta0 correction of each experiment, rad (see :meth:`residuals`)."""
        th, _ = struct.trajectories(np.atleast_2d(x), self)
        rt = self.yth - th[0][self.mask]
        return np.add.reduceat(rt, self.seg_start) / self.counts

    def cost(self, struct: EffectStructure, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. 13 with theta0 estimated (see :meth:`residuals`), per parameter set; inf if invalid."""
        X = np.atleast_2d(X)
        out = np.empty(X.shape[0])
        for i in range(0, X.shape[0], 16):
            R = self.residuals(struct, X[i:i + 16])
            out[i:i + 16] = np.einsum("ij,ij->i", R, R)
        bad = ~np.isfinite(struct.cost(X, self)).all(axis=1)
        out[bad] = np.inf
        return out


@dataclass(frozen=True)
class Fit:
    """A structure fitted to the training data and scored on the held-out data.

    Attributes
    ----------
    effects : tuple of str
        Effect identifiers in the structure.
    replace_coupling : bool
        Whether the paper's ``k omega cos(beta)`` was removed.
    x : ndarray
        Reduced parameter vector (``params`` names it).
    params : dict
        ``{parameter name: value}``.
    cost : float
        Eq. 13 on the training data, rad^2.
    bic : float
        ``N ln(cost/N) + d ln N`` on the training data.
    test_cost : float
        Eq. 13 on the held-out data, rad^2 (nan without test data).
    test : dict
        Mean held-out ``theta_fit``, ``beta_fit`` in % (and per-experiment lists).
    train : dict
        The same on the training data.
    nfev : int
        Residual evaluations of the local fit.
    """

    effects: tuple[str, ...]
    replace_coupling: bool
    x: NDArray[np.float64]
    params: dict[str, float]
    cost: float
    bic: float
    test_cost: float
    test: dict[str, Any]
    train: dict[str, Any]
    nfev: int = 0

    @property
    def structure(self) -> EffectStructure:
        return EffectStructure(self.effects, replace_coupling=self.replace_coupling)


def _bic(cost: float, n: int, d: int) -> float:
    if not (np.isfinite(cost) and cost > 0):
        return math.inf if not np.isfinite(cost) else -math.inf
    return float(n * math.log(cost / n) + d * math.log(n))


def _fits(struct: EffectStructure, x: NDArray[np.float64], data: _Data) -> dict[str, Any]:
    th, be = struct.trajectories(x[None, :], data)
    off = data.theta_offsets(struct, x)
    tf, bf = [], []
    for i, e in enumerate(data.experiments):
        tf.append(fit_percent(e.theta, th[0, i, :e.n] + off[i], ts=e.ts, transient=data.transient))
        bf.append(fit_percent(e.beta, be[0, i, :e.n], ts=e.ts, transient=data.transient))
    return {"theta_fit": float(np.mean(tf)), "beta_fit": float(np.mean(bf)),
            "theta_fits": [float(v) for v in tf], "beta_fits": [float(v) for v in bf]}


def _fd_steps(struct: EffectStructure, x: NDArray[np.float64]) -> NDArray[np.float64]:
    lo, hi = struct.bounds[:, 0], struct.bounds[:, 1]
    h = np.maximum(1e-7 * np.abs(x), 1e-6 * (hi - lo))
    return np.where(x + h <= hi, h, -h)


def _jacobian(data: _Data, struct: EffectStructure, x: NDArray[np.float64],
              r0: NDArray[np.float64]) -> NDArray[np.float64]:
    h = _fd_steps(struct, x)
    X = np.repeat(x[None, :], x.size, axis=0)
    X[np.arange(x.size), np.arange(x.size)] += h
    R = data.residuals(struct, X)
    return ((R - r0[None, :]) / h[:, None]).T


def fit_structure(struct: EffectStructure, train: _Data, x_start: ArrayLike, *, max_nfev: int = 40,
                  test: _Data | None = None) -> Fit:
    """Joint least-squares fit of every parameter of ``struct`` from ``x_start`` (bounds respected).

    Levenberg-Marquardt in normalised ``[0, 1]`` coordinates on the normal equations (``d x d``), with
    an active set for parameters on a bound; a forward-difference Jacobian and three trial damping
    values per iteration, each batch simulated in one compiled call. ``max_nfev`` bounds the
    iterations.
    """
    lo, hi = struct.bounds[:, 0], struct.bounds[:, 1]
    span = hi - lo
    d = struct.dim
    z = np.clip((np.asarray(x_start, dtype=np.float64).ravel() - lo) / span, 0.0, 1.0)
    r = train.residuals(struct, (lo + z * span)[None, :])[0]
    f = float(r @ r)
    lam = 1e-4
    nfev = 1
    hz = 1e-6
    for _ in range(int(max_nfev)):
        steps = np.where(z + hz <= 1.0, hz, -hz)
        Z = np.repeat(z[None, :], d, axis=0)
        Z[np.arange(d), np.arange(d)] += steps
        R = train.residuals(struct, lo + Z * span)
        J = ((R - r[None, :]) / steps[:, None]).T
        nfev += d
        H = J.T @ J
        g = J.T @ r
        dg = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H))), 1e-300))
        lams = lam * np.array([0.1, 1.0, 10.0])
        trials = []
        for lm in lams:
            free = np.ones(d, dtype=bool)
            for _k in range(3):
                dz = np.zeros(d)
                A = H[np.ix_(free, free)] + lm * np.diag(dg[free])
                try:
                    dz[free] = np.linalg.solve(A, -g[free])
                except np.linalg.LinAlgError:
                    dz[free] = -g[free] / (dg[free] * (1 + lm))
                out = ((z <= 0.0) & (dz < 0)) | ((z >= 1.0) & (dz > 0))
                if not (out & free).any():
                    break
                free &= ~out
            trials.append(np.clip(z + dz, 0.0, 1.0))
        Zt = np.array(trials)
        Rt = train.residuals(struct, lo + Zt * span)
        nfev += len(trials)
        ft = np.einsum("ij,ij->i", Rt, Rt)
        i = int(np.argmin(ft))
        if ft[i] < f:
            rel = (f - ft[i]) / f
            z, r, f = Zt[i], Rt[i], float(ft[i])
            lam = max(lams[i] / 3.0, 1e-9)
            if rel < 1e-9:
                break
        else:
            lam *= 100.0
            if lam > 1e6:
                break
    x = lo + z * span
    cost = float(train.cost(struct, x)[0])
    return _score_fit(struct, x, cost, train, test, nfev)


def _score_fit(struct: EffectStructure, x: NDArray[np.float64], cost: float, train: _Data,
               test: _Data | None, nfev: int) -> Fit:
    tc = float(test.cost(struct, x)[0]) if test is not None else math.nan
    return Fit(struct.identifiers, struct.replace_coupling, x.copy(), struct.to_dict(x), cost,
               _bic(cost, train.n_res, struct.dim), tc, _fits(struct, x, test) if test is not None else {},
               _fits(struct, x, train), nfev)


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


# ------------------------------------------------------------------------------------------------
# residual analysis
# ------------------------------------------------------------------------------------------------

def _savgol(y: NDArray[np.float64], ts: float, deriv: int) -> NDArray[np.float64]:
    w = min(31, (y.size // 2) * 2 - 1)
    return signal.savgol_filter(y, w, 3, deriv=deriv, delta=ts, mode="interp")



def _sg(x: NDArray[np.float64], eps: float) -> NDArray[np.float64]:
    return x / np.sqrt(x * x + eps * eps)


def equation_errors(p: ArrayLike, exp: Experiment, *, memory: int | None = 50) -> dict[str, NDArray[np.float64]]:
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
    w0 = float(exp.x0[1])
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
                      memory: int | None = 50, transient: float = DEFAULT_TRANSIENT,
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
    cands = [get_effect(c) for c in candidates]
    P = np.repeat(full[None, :], len(cands), axis=0)
    steps = np.empty(len(cands))
    for i, e in enumerate(cands):
        if e.identifier == "voltage_saturation":
            P[i, e.index] = 0.8 * float(np.max(np.abs(train.U)))
            steps[i] = 1.0
        else:
            P[i, e.index] = e.neutral + e.probe
            steps[i] = e.probe
    full_struct = EffectStructure([e.identifier for e in EFFECTS.values()], replace_coupling=False)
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


# ------------------------------------------------------------------------------------------------
# the loop
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Step:
    """One candidate considered for addition (kept or not), with its evidence."""

    effect: str
    variant: str
    evidence: dict[str, Any]
    score: float
    added_params: dict[str, float]
    test_before: dict[str, float]
    test_after: dict[str, float]
    kept: bool
    fit: Fit = field(repr=False, compare=False)

    def as_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "variant": self.variant, "evidence": self.evidence, "score": self.score,
                "added_params": self.added_params, "test_before": self.test_before,
                "test_after": self.test_after, "kept": self.kept}


@dataclass(frozen=True)
class DiscoveryResult:
    """Everything the discrepancy workflow found (``as_dict`` is ``discovery.json``)."""

    base: Fit
    final: Fit
    steps: tuple[Step, ...]
    named_effects: tuple[str, ...]
    unexplained: tuple[dict[str, Any], ...]
    analysis_base: dict[str, Any] = field(repr=False)
    analysis_final: dict[str, Any] = field(repr=False)
    criterion: str = ""
    timing: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    memory: Optional[int] = 50

    def as_dict(self) -> dict[str, Any]:
        def tf(f: Fit, role: str) -> dict[str, Any]:
            d = f.test if role == "test" else f.train
            return {k: d[k] for k in ("theta_fit", "beta_fit", "theta_fits", "beta_fits") if k in d}

        def clean(a: Mapping[str, Any]) -> dict[str, Any]:
            return {k: v for k, v in a.items() if not k.startswith("_")}

        return {
            "base": {"test": tf(self.base, "test"), "train": tf(self.base, "train"), "params": self.base.params,
                     "cost": self.base.cost, "test_cost": self.base.test_cost, "bic": self.base.bic},
            "steps": [s.as_dict() for s in self.steps],
            "named_effects": list(self.named_effects),
            "unexplained": list(self.unexplained),
            "final_params": self.final.params,
            "final": {"test": tf(self.final, "test"), "train": tf(self.final, "train"),
                      "effects": list(self.final.effects), "replace_coupling": self.final.replace_coupling,
                      "cost": self.final.cost, "test_cost": self.final.test_cost, "bic": self.final.bic},
            "criterion": self.criterion,
            "analysis": {"base": clean(self.analysis_base), "final": clean(self.analysis_final)},
            "effect_library": {k: e.as_dict() for k, e in EFFECTS.items()},
            "memory": self.memory, "seed": self.seed, "timing": self.timing,
        }


CRITERION = (f"keep an effect only if BIC on the training data improves by more than {BIC_MARGIN:g} "
             f"AND the held-out Eq. 13 cost drops by more than {100 * HELDOUT_MIN_DROP:g} %")


def _identify_base(train: Sequence[Experiment], config: Any, seed: int, memory: int | None,
                   progress: ProgressFn | None) -> NDArray[np.float64]:
    from .identification import IdentificationConfig, identify

    if config is None:
        # the least-squares polish is this module's (fit_structure), the same for every structure compared
        # (no restarts either: a poor base fit is what a missing effect looks like, not a missed basin)
        config = IdentificationConfig(seed=seed, memory=memory, polish=False, restarts=0)
    elif isinstance(config, Mapping):
        config = IdentificationConfig.from_mapping({**dict(config), "seed": seed, "memory": memory})
    else:
        config = config.replace(seed=seed, memory=memory)

    def prog(stage: str, done: int, total: int, best: float) -> None:
        if progress is not None and (done == total or done % 20 == 0):
            progress(f"base identification: {stage} {done}/{total}, best cost {best:.4g}")

    res = identify(list(train), [], config, progress=prog)  # PaperStructure: the base model
    return np.asarray(res.x, dtype=np.float64)[:6]


def _refit(cur: Fit, e: Effect, train: _Data, test: _Data, replace: bool, max_nfev: int) -> Fit:
    base_struct = cur.structure
    s = EffectStructure(list(cur.effects) + [e.identifier], replace_coupling=replace or cur.replace_coupling)
    x0 = _start_with(s, cur.x, base_struct, e, train)
    return fit_structure(s, train, x0, max_nfev=max_nfev, test=test)


def _rel_drop(before: float, after: float) -> float:
    """Relative drop of the held-out cost; a diverged (inf) model replaced by a finite one counts 1."""
    if not math.isfinite(after):
        return -math.inf if math.isfinite(before) else 0.0
    if not math.isfinite(before):
        return 1.0
    return (before - after) / before if before > 0 else 0.0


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


#: State against which each effect's equation error shows most clearly (for figures and evidence).
SIGNATURE: dict[str, str] = {
    "arm_coulomb_friction": "omega", "pendulum_coulomb_friction": "beta_dot", "input_dead_zone": "u",
    "input_delay": "u", "voltage_saturation": "u", "arm_acceleration_coupling": "theta_ddot",
    "centrifugal_term": "omega", "pendulum_reaction_on_arm": "beta", "beta_sensor_offset": "beta",
    "gravity_offset": "beta", "input_offset": "u",
}


def _exps(items: Sequence[Any], role: str) -> list[Experiment]:
    out = []
    for it in items:
        if isinstance(it, Experiment):
            out.append(it)
        else:
            from .io.bags import read_experiments

            out.extend(read_experiments([it]))
    if not out:
        raise InvalidInputError(f"{role} is empty: need at least one {role} experiment")
    return out


def discover(
    train: Sequence[Experiment | str],
    test: Sequence[Experiment | str],
    *,
    max_effects: int = 3,
    seed: int = 0,
    memory: int | None = 50,
    transient: float = DEFAULT_TRANSIENT,
    w_theta: float = 1.0,
    w_beta: float = 3.0,
    candidates: Sequence[str] | None = None,
    n_refit: int = 4,
    max_nfev: int = 30,
    config: Any = None,
    base_x: ArrayLike | None = None,
    progress: ProgressFn | None = None,
) -> DiscoveryResult:
    """Run the discrepancy workflow (issue 5, steps 1-4) on training and held-out experiments.

    Parameters
    ----------
    train, test : sequence of Experiment or bag paths
        Identification and held-out data.
    max_effects : int
        At most this many effects are named.
    seed : int
        Seed of the base identification (FOGWO); everything after it is deterministic.
    memory : int or None
        GL memory length M.
    transient, w_theta, w_beta
        Cost settings (Eq. 13), as in identification.
    candidates : sequence of str, optional
        Effect identifiers to consider (default: the whole library).
    n_refit : int
        Candidates refitted per round (the best by the score test).
    max_nfev : int
        Budget of each local least-squares refit.
    config : IdentificationConfig or mapping, optional
        Settings of the base identification (optimizer, population, iterations, ...).
    base_x : array_like of 6, optional
        Skip the global base identification and start the base polish here.
    progress : callable, optional
        ``progress(message)``.

    Returns
    -------
    DiscoveryResult
    """
    if isinstance(max_effects, bool) or int(max_effects) != max_effects or max_effects < 0:
        raise InvalidInputError(f"max_effects must be an integer >= 0, got {max_effects!r}")
    t0 = time.perf_counter()
    say = progress or (lambda m: None)
    tr_e, te_e = _exps(train, "train"), _exps(test, "test")
    cands = list(candidates) if candidates is not None else list(EFFECTS)
    for c in cands:
        get_effect(c)
    tr = _Data(tr_e, memory, transient, w_theta, w_beta)
    te = _Data(te_e, memory, transient, w_theta, w_beta)
    s0 = EffectStructure([])
    if base_x is None:
        say("identifying the base model (paper's six parameters)")
        bx = _identify_base(tr_e, config, seed, memory, progress)
    else:
        bx = np.asarray(base_x, dtype=np.float64).ravel()[:6]
    t_base = time.perf_counter() - t0
    base = fit_structure(s0, tr, bx, max_nfev=max_nfev * 3, test=te)
    say(f"base model: held-out theta fit {base.test['theta_fit']:.2f} %, beta fit {base.test['beta_fit']:.2f} %")
    analysis = analyse_residuals(base, tr_e, te_e, memory=memory, transient=transient)
    analysis_base = analysis
    cur = base
    steps: list[Step] = []
    for rnd in range(int(max_effects)):
        remaining = [c for c in cands if c not in cur.effects]
        if not remaining:
            break
        # null refit: the current structure alone gets the same extra iterations a candidate gets, so
        # progress of the local fit along the servo's alpha-a-b ridge is never credited to an effect
        null = fit_structure(cur.structure, tr, cur.x, max_nfev=max_nfev * 2, test=te)
        if null.cost < cur.cost:
            cur = null
        scores = score_candidates(tr, cur, remaining)
        top = sorted(remaining, key=lambda c: -scores[c])[:max(int(n_refit), 1)]
        say(f"round {rnd + 1}: score test ranks " + ", ".join(f"{c} ({scores[c]:.3g})" for c in top))
        fits: list[tuple[Fit, Effect, str]] = []
        for c in top:
            e = get_effect(c)
            f = _refit(cur, e, tr, te, False, max_nfev)
            variant = "beside k*omega*cos(beta)" if c == "arm_acceleration_coupling" else ""
            if c == "arm_acceleration_coupling" and not cur.replace_coupling:
                fr = _refit(cur, e, tr, te, True, max_nfev)
                if fr.bic < f.bic:
                    f, variant = fr, "replacing k*omega*cos(beta)"
            fits.append((f, e, variant))
            say(f"  refit +{c}{' (' + variant + ')' if variant else ''}: dBIC {f.bic - cur.bic:.1f}, "
                f"held-out cost {cur.test_cost:.4g} -> {f.test_cost:.4g}")
        fits.sort(key=lambda t: t[0].bic)
        kept_any = False
        for f, e, variant in fits[:2]:
            dbic = f.bic - cur.bic
            drop = _rel_drop(cur.test_cost, f.test_cost)
            kept = bool(dbic < -BIC_MARGIN and drop > HELDOUT_MIN_DROP)
            ev = _evidence(e, scores[e.identifier], analysis)
            ev.update({"delta_bic": dbic, "heldout_cost_drop": drop, "train_cost_before": cur.cost,
                       "train_cost_after": f.cost})
            added = {e.param: f.params[e.param]}
            if variant.startswith("replacing"):
                added["k"] = 0.0
            steps.append(Step(e.identifier, variant, ev, float(-dbic), added,
                              {"theta_fit": cur.test["theta_fit"], "beta_fit": cur.test["beta_fit"]},
                              {"theta_fit": f.test["theta_fit"], "beta_fit": f.test["beta_fit"]}, kept, f))
            say(f"  {'KEPT' if kept else 'rejected'} {e.identifier}: dBIC {dbic:.1f}, held-out cost drop "
                f"{100 * drop:.2f} %")
            if kept:
                # polish the kept model to convergence before the next round compares against it
                f2 = fit_structure(f.structure, tr, f.x, max_nfev=max_nfev * 4, test=te)
                cur = f2 if f2.cost < f.cost else f
                kept_any = True
                break
            if dbic >= -BIC_MARGIN:
                break
        if not kept_any:
            break
        analysis = analyse_residuals(cur, tr_e, te_e, memory=memory, transient=transient)
    final_analysis = analysis  # computed on ``cur`` (recomputed after every kept effect)
    unexplained = unexplained_structure(cur, final_analysis)
    named = tuple(s.effect for s in steps if s.kept)
    return DiscoveryResult(base, cur, tuple(steps), named, tuple(unexplained), analysis_base, final_analysis,
                           CRITERION, {"base_identification_s": t_base, "total_s": time.perf_counter() - t0},
                           int(seed), memory)


# ------------------------------------------------------------------------------------------------
# planted-truth data
# ------------------------------------------------------------------------------------------------

#: Realistic magnitude ranges (lo, hi, two_sided) for planting effects in generated data.
PLANT_RANGES: dict[str, tuple[float, float, bool]] = {
    "arm_coulomb_friction": (0.03, 0.12, False),
    "pendulum_coulomb_friction": (0.15, 0.5, False),
    "input_dead_zone": (0.03, 0.12, False),
    "input_delay": (0.006, 0.02, False),
    "voltage_saturation": (0.55, 0.8, False),  # fraction of the largest input
    "arm_acceleration_coupling": (0.05, 0.2, True),
    "centrifugal_term": (0.5, 1.0, True),
    "pendulum_reaction_on_arm": (0.3, 0.8, True),
    "beta_sensor_offset": (0.005, 0.02, True),
    "gravity_offset": (0.01, 0.03, True),
    "input_offset": (0.01, 0.04, True),
}


def draw_magnitude(identifier: str, rng: np.random.Generator, amplitude: float = 0.5) -> float:
    """A random magnitude of an effect within :data:`PLANT_RANGES` (saturation relative to ``amplitude``)."""
    lo, hi, two = PLANT_RANGES[get_effect(identifier).identifier]
    v = float(rng.uniform(lo, hi))
    if two and rng.random() < 0.5:
        v = -v
    if identifier == "voltage_saturation":
        v *= amplitude
    return v


def excitation(n: int, ts: float, amplitude: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """Gated random-phase multisine (0.1-2 Hz), zero for the first 0.5 s, peak ``amplitude`` V.

    Pauses of 0.5-1.5 s between 2-5 s bursts let the arm stop and the pendulum swing freely (friction
    and dead zones show there).
    """
    t = np.arange(n) * ts
    f = np.exp(rng.uniform(math.log(0.1), math.log(2.0), 8))
    ph = rng.uniform(0, 2 * math.pi, 8)
    u = np.sum(np.sin(2 * math.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)
    u /= np.max(np.abs(u)) or 1.0
    gate = np.zeros(n)
    k = int(0.5 / ts)
    on = True
    while k < n:
        L = int(rng.uniform(2.0, 5.0) / ts) if on else int(rng.uniform(0.5, 1.5) / ts)
        gate[k:k + L] = 1.0 if on else 0.0
        k += L
        on = not on
    r = max(int(0.15 / ts), 1)
    gate = np.convolve(gate, np.ones(r) / r, mode="same")
    gate[: int(0.5 / ts)] = 0.0
    return amplitude * u * gate


def planted_experiments(base_params: ParamsLike, effects: Mapping[str, float] | None = None, *,
                        n_experiments: int = 8, duration: float = 30.0, ts: float = 0.002,
                        memory: int | None = 50, seed: int = 0, encoder_counts: int = 2048,
                        noise_std: float = 0.0, amplitude: tuple[float, float] = (0.35, 0.6),
                        replace_coupling: bool = False, prefix: str = "exp",
                        max_swing: float = 0.6) -> list[Experiment]:
    """Generate experiments from the *augmented* model with planted effects (known truth).

    Parameters
    ----------
    base_params : FurutaParams or mapping
    effects : mapping, optional
        ``{identifier: value}`` (units of :mod:`furuta_model.effects`); None or empty: clean data.
    n_experiments, duration, ts, memory
        Count, length (s), sample period (s), GL memory of the true model.
    seed : int
        Seed of the excitations and noise.
    encoder_counts : int
        Counts per revolution of both encoders (angles are quantised; 0 disables).
    noise_std : float
        Extra white measurement noise, rad.
    amplitude : (lo, hi)
        Peak input voltage range, V (drawn per experiment); scaled down until the pendulum swings at
        most ``max_swing`` rad, so any physical parameters give gentle, identifiable data.
    max_swing : float
        Largest pendulum swing from its start, rad.
    replace_coupling : bool
        True model without the paper's ``k omega cos(beta)``.

    Returns
    -------
    list of Experiment
        Starting at rest; ``x0`` from the measured first sample with zero rates; the true parameters
        are in ``source``.
    """
    rng = np.random.default_rng(seed)
    p = full_vector(as_params(base_params), effects, replace_coupling=replace_coupling)
    n = int(round(duration / ts))
    q = 2 * math.pi / encoder_counts if encoder_counts else 0.0
    out = []
    for i in range(int(n_experiments)):
        A = float(rng.uniform(*amplitude))
        u1 = excitation(n, ts, 1.0, rng)
        x0 = (0.0, 0.0, float(p[_kx.I_BETA_OFF]), 0.0)
        for _ in range(8):  # keep the swing gentle (free-run output error needs it), whatever the parameters
            u = A * u1
            tr = simulate_full(p, u, ts=ts, memory=memory, x0=x0)
            sw = float(np.max(np.abs(tr.beta - x0[2]))) if not tr.diverged else math.inf
            if sw <= max_swing:
                break
            A *= 0.8 * max_swing / sw if math.isfinite(sw) else 0.3
        th, be = tr.theta.copy(), tr.beta.copy()
        if noise_std > 0:
            th += rng.normal(0, noise_std, n)
            be += rng.normal(0, noise_std, n)
        if q:
            th = np.round(th / q) * q
            be = np.round(be / q) * q
        src = {"generator": "furuta_model.discrepancy.planted_experiments", "seed": int(seed),
               "true_params": dict(zip(("alpha", "a", "b", "gl", "d", "k"), map(float, p[:6]))),
               "true_effects": {k: float(v) for k, v in (effects or {}).items()}, "diverged": bool(tr.diverged),
               "amplitude": A}
        out.append(Experiment(f"{prefix}{i}", ts, u, th, be, x0=(float(th[0]), 0.0, float(be[0]), 0.0), source=src))
    return out
