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

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from . import _kernels_ext as _kx
from . import registry as _registry
from .effects import EFFECTS, Effect, EffectStructure, full_vector, get_effect, kernel_effect, simulate_full
from .errors import InvalidInputError
from .experiment import Experiment
from .identifiability import check_excitation
from .initial_state import needs_estimate, pre_sample_state, rest_anchored
from .metrics import DEFAULT_TRANSIENT, fit_percent, transient_samples
from .params import DEFAULT_MEMORY, DEFAULT_TS, ParamsLike, as_params
from .registry import PLANT_RANGES, SHOOTING_EFFECTS, SHOOTING_ONLY_EFFECTS, SIGNATURE

__all__ = [
    "BIC_MARGIN", "HELDOUT_MIN_DROP", "SLOW_RATIO", "Fit", "Step", "DiscoveryResult", "discover",
    "fit_structure", "analyse_residuals", "score_candidates", "unexplained_structure", "planted_experiments",
    "PLANT_RANGES", "equation_errors", "SHOOTING_EFFECTS", "SHOOTING_ONLY_EFFECTS", "SHOOTING_BASE", "SHOOTING_CRITERION", "SHOOTING_MIN_FIT_GAIN", "ShootingFit",
    "ShootingStep", "ShootingDiscoveryResult", "discover_shooting", "fit_shooting", "shooting_bounds",
    "SHOOTING_TERMS", "shooting_library", "SIGNATURE",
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
    memory: Optional[int] = DEFAULT_MEMORY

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
            "effect_library": {k: e.as_dict() for k, e in EFFECTS.items()},  # the registry's free-run view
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


def _estimate_first_samples(train: Sequence[Experiment], test: Sequence[Experiment], config: Any, seed: int,
                            memory: int | None, transient: float, w_theta: float, w_beta: float,
                            structure: EffectStructure | None = None
                            ) -> tuple[list[Experiment], list[Experiment], NDArray[np.float64]]:
    """The experiments with their first-sample states estimated under the base model (or ``structure``),
    found by the identification pipeline (global search, states estimated), and its parameters."""
    from .identification import IdentificationConfig, identify

    base = {} if config is None else (dict(config) if isinstance(config, Mapping) else config.as_dict())
    base.update(seed=seed, memory=memory, polish=True, restarts=0, estimate_x0="auto", uncertainty="none",
                transient=transient, w_theta=w_theta, w_beta=w_beta)
    res = identify(list(train), list(test), IdentificationConfig.from_mapping(base), structure=structure)

    def with_x0(e: Experiment) -> Experiment:
        x0 = res.x0.get(e.name, e.x0)
        return dataclasses.replace(e, x0=tuple(float(v) for v in x0),
                                   source={**dict(e.source), "x0_estimated": True, "x0_measured": list(e.x0)})
    x = np.asarray(res.x, dtype=np.float64)
    return [with_x0(e) for e in train], [with_x0(e) for e in test], (x if structure is not None else x[:6])


#: Rounds of (first-sample states, parameters) re-fitting after an effect is kept, on records whose
#: first samples are estimated; stops early once a round lowers the training cost by < 1 %.
RESTATE_ROUNDS = 4


def _restate(struct: EffectStructure, x: NDArray[np.float64], exps: Sequence[Experiment], memory: int | None,
             transient: float, w_theta: float, w_beta: float) -> list[Experiment]:
    """The experiments with their first-sample states re-estimated under ``struct`` at ``x`` (fixed).

    States estimated under a model that lacks an effect carry part of that effect; once the effect is
    in the model they are fitted again, else the next round's candidates soak up the stale states
    (planted Coulomb friction on records cut mid-motion: the pendulum's reaction on the arm was named
    beside it)."""
    from .identification import STATE_NAMES, IdentificationConfig, Objective, polish
    from .structure import PreparedData

    data = PreparedData.from_experiments(list(exps), memory=memory, transient=transient, w_theta=w_theta,
                                         w_beta=w_beta)
    obj = Objective(struct, data, x0_free=STATE_NAMES, x0_span=IdentificationConfig().state_spans,
                    p_fixed=np.asarray(x, dtype=np.float64))
    X0 = obj.split(polish(obj, obj.join(None, data.X0), horizons=()).x)[1][0]
    return [dataclasses.replace(e, x0=tuple(float(v) for v in X0[i])) for i, e in enumerate(exps)]


def _reidentify(cur: Fit, tr_e: list[Experiment], te_e: list[Experiment], tr: _Data, te: _Data,
                raw: tuple[list[Experiment], list[Experiment]], config: Any, seed: int, memory: int | None,
                transient: float, w_theta: float, w_beta: float, max_nfev: int
                ) -> tuple[Fit, list[Experiment], list[Experiment], _Data, _Data]:
    """The kept model identified afresh with its first-sample states, where that fits the training records
    better than ``cur``; else ``cur`` and its data unchanged.

    On records that do not start at rest the base model, lacking the effect, can settle in the
    memoryless alpha = 1 minimum of the (alpha, a, b) ridge; the kept model's local refit and the
    alternation of states and parameters (:data:`RESTATE_ROUNDS`) start there and stay near it (planted
    reaction of the pendulum on the arm, records cut mid-motion: alpha 1.000 for a true 0.923, training
    cost 2.9x the true model's, and the next round named ``centrifugal_term`` to make up the rest). The
    identification pipeline's own search and staged polish over the kept structure reach the true
    model's cost there. Both candidates are compared by the training cost, each on its own states.
    """
    g_tr, g_te, gx = _estimate_first_samples(raw[0], raw[1], config, seed, memory, transient, w_theta, w_beta,
                                             structure=cur.structure)
    if gx.shape != cur.x.shape:  # pragma: no cover - the pipeline returns the structure's own vector
        return cur, tr_e, te_e, tr, te
    g_trd = _Data(g_tr, memory, transient, w_theta, w_beta)
    g_ted = _Data(g_te, memory, transient, w_theta, w_beta)
    g = fit_structure(cur.structure, g_trd, gx, max_nfev=max_nfev, test=g_ted)
    if g.cost < cur.cost:
        return g, g_tr, g_te, g_trd, g_ted
    return cur, tr_e, te_e, tr, te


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
    memory: int | None = DEFAULT_MEMORY,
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
    lp, cands = _FreeRunLoop.start(train, test, candidates, config, seed, memory, transient, w_theta, w_beta,
                                   max_nfev, say)
    if base_x is None and lp.est_x is not None:
        bx = lp.est_x
    elif base_x is None:
        say("identifying the base model (paper's six parameters)")
        bx = _identify_base(lp.tr_e, config, seed, memory, progress)
    else:
        bx = np.asarray(base_x, dtype=np.float64).ravel()[:6]
    t_base = time.perf_counter() - t0
    base = fit_structure(EffectStructure([]), lp.tr, bx, max_nfev=max_nfev * 3, test=lp.te)
    say(f"base model: held-out theta fit {base.test['theta_fit']:.2f} %, beta fit {base.test['beta_fit']:.2f} %")
    analysis = analyse_residuals(base, lp.tr_e, lp.te_e, memory=memory, transient=transient)
    analysis_base = analysis
    cur = base
    steps: list[Step] = []
    for rnd in range(int(max_effects)):
        remaining = [c for c in cands if c not in cur.effects]
        if not remaining:
            break
        cur, scores, fits = lp.refit_round(rnd, cur, remaining, n_refit)
        kept = lp.decide(cur, fits, scores, analysis, steps)
        if kept is None:
            break
        cur = kept
        analysis = analyse_residuals(cur, lp.tr_e, lp.te_e, memory=memory, transient=transient)
    final_analysis = analysis  # computed on ``cur`` (recomputed after every kept effect)
    unexplained = unexplained_structure(cur, final_analysis)
    named = tuple(s.effect for s in steps if s.kept)
    return DiscoveryResult(base, cur, tuple(steps), named, tuple(unexplained), analysis_base, final_analysis,
                           CRITERION, {"base_identification_s": t_base, "total_s": time.perf_counter() - t0},
                           int(seed), memory)


class _FreeRunLoop:
    """The data and settings of one :func:`discover` run, and its two steps per round.

    Holds the training and held-out experiments (their first-sample states re-estimated after a kept
    effect when they were estimated at all, ``est_x`` not None) and their packed :class:`_Data`.
    """

    def __init__(self, tr_e: list[Experiment], te_e: list[Experiment], est_x: Optional[NDArray[np.float64]],
                 raw: Optional[tuple[list[Experiment], list[Experiment]]], config: Any, seed: int,
                 memory: int | None, transient: float, w_theta: float, w_beta: float, max_nfev: int,
                 say: ProgressFn) -> None:
        self.memory, self.transient, self.w_theta, self.w_beta = memory, transient, w_theta, w_beta
        self.max_nfev, self.say, self.est_x = max_nfev, say, est_x
        self.raw, self.config, self.seed = raw, config, seed  # the records before their states were estimated
        self._set(tr_e, te_e)

    def _set(self, tr_e: list[Experiment], te_e: list[Experiment]) -> None:
        self.tr_e, self.te_e = tr_e, te_e
        self.tr = _Data(tr_e, self.memory, self.transient, self.w_theta, self.w_beta)
        self.te = _Data(te_e, self.memory, self.transient, self.w_theta, self.w_beta)

    @classmethod
    def start(cls, train: Sequence[Any], test: Sequence[Any], candidates: Sequence[str] | None, config: Any,
              seed: int, memory: int | None, transient: float, w_theta: float, w_beta: float, max_nfev: int,
              say: ProgressFn) -> tuple["_FreeRunLoop", list[str]]:
        """Read and check the experiments and the candidates; estimate first samples where needed."""
        tr_e, te_e = _exps(train, "train"), _exps(test, "test")
        cands = list(candidates) if candidates is not None else _registry.candidates("free-run")
        for c in cands:
            kernel_effect(c)  # unknown, or registered without a term in the compiled kernel: refused here
        tr_e = [rest_anchored(e) for e in tr_e]  # type: ignore[misc]  # at rest: the lead-in's mean state
        te_e = [rest_anchored(e) for e in te_e]  # type: ignore[misc]
        check_excitation(tr_e)  # refuses data that cannot determine even the base model
        est_x = raw = None
        if needs_estimate(tr_e + te_e):
            # a record that does not start at rest: its first-sample state is estimated once, with the
            # base model, and every structure compared afterwards starts from the same estimate (else
            # the candidate terms soak up the initial-state error and get named)
            say("estimating the first-sample states (records that do not start at rest)")
            raw = (tr_e, te_e)
            tr_e, te_e, est_x = _estimate_first_samples(tr_e, te_e, config, seed, memory, transient, w_theta, w_beta)
        return cls(tr_e, te_e, est_x, raw, config, seed, memory, transient, w_theta, w_beta, max_nfev, say), cands

    def refit_round(self, rnd: int, cur: Fit, remaining: Sequence[str], n_refit: int
                    ) -> tuple[Fit, dict[str, float], list[tuple[Fit, Effect, str]]]:
        """Score every remaining candidate, refit the ``n_refit`` best; fits sorted by BIC (best first)."""
        tr, te, max_nfev, say = self.tr, self.te, self.max_nfev, self.say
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
        return cur, scores, fits

    def decide(self, cur: Fit, fits: Sequence[tuple[Fit, Effect, str]], scores: Mapping[str, float],
               analysis: Mapping[str, Any], steps: list[Step]) -> Optional[Fit]:
        """Apply the keep rule to the two BIC-best refits (appending a :class:`Step` for each one looked
        at); the polished model with the kept effect, or None if none is kept."""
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
            self.say(f"  {'KEPT' if kept else 'rejected'} {e.identifier}: dBIC {dbic:.1f}, held-out cost drop "
                     f"{100 * drop:.2f} %")
            if kept:
                return self.polish_kept(f, e)
            if dbic >= -BIC_MARGIN:
                break
        return None

    def polish_kept(self, f: Fit, e: Effect) -> Fit:
        """The kept model polished to convergence before the next round compares against it."""
        f2 = fit_structure(f.structure, self.tr, f.x, max_nfev=self.max_nfev * 4, test=self.te)
        cur = f2 if f2.cost < f.cost else f
        # first-sample states fitted again under the model that now has it, alternating with
        # its parameters until the cost settles (each refit starts at cur.x on the new states:
        # never worse there, and every figure on the same states)
        for _ in range(RESTATE_ROUNDS if self.est_x is not None else 0):
            args = (self.memory, self.transient, self.w_theta, self.w_beta)
            self._set(_restate(cur.structure, cur.x, self.tr_e, *args),
                      _restate(cur.structure, cur.x, self.te_e, *args))
            before = cur.cost
            cur = fit_structure(cur.structure, self.tr, cur.x, max_nfev=self.max_nfev * 2, test=self.te)
            if cur.cost > 0.99 * before:
                break
        if self.est_x is not None:
            assert self.raw is not None
            self.say(f"  identifying the model with {e.identifier} afresh (first-sample states estimated)")
            cur, self.tr_e, self.te_e, self.tr, self.te = _reidentify(
                cur, self.tr_e, self.te_e, self.tr, self.te, self.raw, self.config, self.seed, self.memory,
                self.transient, self.w_theta, self.w_beta, self.max_nfev)
        return cur


# ------------------------------------------------------------------------------------------------
# planted-truth data
# ------------------------------------------------------------------------------------------------

#: Realistic magnitude ranges (lo, hi, two_sided) for planting effects in generated data
#: (``voltage_saturation``: a fraction of the largest input): the registry's
#: (:attr:`furuta_model.registry.FreeRun.plant_range`), imported above.


def draw_magnitude(identifier: str, rng: np.random.Generator, amplitude: float = 0.5) -> float:
    """A random magnitude of an effect within :data:`PLANT_RANGES` (saturation relative to ``amplitude``)."""
    lo, hi, two = PLANT_RANGES[get_effect(identifier).identifier]
    v = float(rng.uniform(lo, hi))
    if two and rng.random() < 0.5:
        v = -v
    if identifier == "voltage_saturation":
        v *= amplitude
    return v


def excitation(n: int, ts: float, amplitude: float, rng: np.random.Generator,
               lead_in: float = 0.5) -> NDArray[np.float64]:
    """Gated random-phase multisine (0.1-2 Hz), zero for the first ``lead_in`` s, peak ``amplitude`` V.

    Pauses of 0.5-1.5 s between 2-5 s bursts let the arm stop and the pendulum swing freely (friction
    and dead zones show there). ``lead_in=0``: the first burst starts at sample 0, at full height.
    """
    t = np.arange(n) * ts
    f = np.exp(rng.uniform(math.log(0.1), math.log(2.0), 8))
    ph = rng.uniform(0, 2 * math.pi, 8)
    u = np.sum(np.sin(2 * math.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)
    u /= np.max(np.abs(u)) or 1.0
    gate = np.zeros(n)
    k = int(lead_in / ts)
    on = True
    while k < n:
        L = int(rng.uniform(2.0, 5.0) / ts) if on else int(rng.uniform(0.5, 1.5) / ts)
        gate[k:k + L] = 1.0 if on else 0.0
        k += L
        on = not on
    r = max(int(0.15 / ts), 1)
    first = gate[0]
    gate = np.convolve(np.concatenate([np.full(r, first), gate]), np.ones(r) / r, mode="same")[r:]
    gate[: int(lead_in / ts)] = 0.0
    return amplitude * u * gate


def planted_experiments(base_params: ParamsLike, effects: Mapping[str, float] | None = None, *,
                        n_experiments: int = 8, duration: float = 30.0, ts: float = DEFAULT_TS,
                        memory: int | None = DEFAULT_MEMORY, seed: int = 0, encoder_counts: int = 2048,
                        noise_std: float = 0.0, amplitude: tuple[float, float] = (0.35, 0.6),
                        replace_coupling: bool = False, prefix: str = "exp",
                        max_swing: float = 0.6, start: str = "rest") -> list[Experiment]:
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
    start : {"rest", "input", "moving", "mixed"}
        How each record begins, as in :mod:`furuta_model.generate`: at rest after a 0.5 s lead-in of
        0 V, with the excitation from sample 0, or cut 0.7-2 s into a run (``mixed`` cycles).

    Returns
    -------
    list of Experiment
        ``x0`` the measured first sample (rates: the true ones, which the records then carry as
        velocity fields; zero at rest); the true parameters are in ``source``.
    """
    from .generate import PRE_ROLL, STARTS

    if start not in STARTS + ("mixed",):
        raise InvalidInputError(f"start must be one of {list(STARTS) + ['mixed']}, got {start!r}")
    rng = np.random.default_rng(seed)
    p = full_vector(as_params(base_params), effects, replace_coupling=replace_coupling)
    n = int(round(duration / ts))
    q = 2 * math.pi / encoder_counts if encoder_counts else 0.0
    out = []
    for i in range(int(n_experiments)):
        st = STARTS[i % len(STARTS)] if start == "mixed" else start
        A = float(rng.uniform(*amplitude))
        n_pre = int(round(rng.uniform(*PRE_ROLL) / ts)) if st == "moving" else 0
        u1 = excitation(n + n_pre, ts, 1.0, rng, lead_in=0.5 if st == "rest" else 0.0)
        x0 = (0.0, 0.0, float(p[_kx.I_BETA_OFF]), 0.0)
        for _ in range(8):  # keep the swing gentle (free-run output error needs it), whatever the parameters
            u = A * u1
            tr = simulate_full(p, u, ts=ts, memory=memory, x0=x0)
            sw = float(np.max(np.abs(tr.beta - x0[2]))) if not tr.diverged else math.inf
            if sw <= max_swing:
                break
            A *= 0.8 * max_swing / sw if math.isfinite(sw) else 0.3
        u = u[n_pre:].copy()
        th, be = tr.theta[n_pre:].copy(), tr.beta[n_pre:].copy()
        om, bd = tr.omega[n_pre:].copy(), tr.beta_dot[n_pre:].copy()
        if noise_std > 0:
            th += rng.normal(0, noise_std, n)
            be += rng.normal(0, noise_std, n)
        if q:
            th = np.round(th / q) * q
            be = np.round(be / q) * q
        src = {"generator": "furuta_model.discrepancy.planted_experiments", "seed": int(seed),
               "true_params": dict(zip(("alpha", "a", "b", "gl", "d", "k"), map(float, p[:6]))),
               "true_effects": {k: float(v) for k, v in (effects or {}).items()}, "diverged": bool(tr.diverged),
               "amplitude": A, "start": st, "pre_roll_s": n_pre * ts}
        if st == "rest":
            out.append(Experiment(f"{prefix}{i}", ts, u, th, be, x0=(float(th[0]), 0.0, float(be[0]), 0.0), source=src))
        else:
            out.append(Experiment(f"{prefix}{i}", ts, u, th, be, om, bd,
                                  x0=Experiment.initial_state(th, be, ts, om, bd), source=src))
    return out


# ------------------------------------------------------------------------------------------------
# multiple-shooting protocol (closed-loop data, issue 6)
# ------------------------------------------------------------------------------------------------
#
# On data balanced at the upright by a controller the free-run base model fits nothing, so the loop
# above has no baseline to improve on. Under multiple shooting each subsystem is identified on its
# own, re-initialised from the measurement every H samples and driven by the measured signals of the
# other subsystem (furuta_model.protocols: same signals, windows and start states as
# ShootingPendulum / ShootingServo):
#
# * pendulum, base = the paper's Eq. 10: beta_dd = -gl sin(beta) - d beta_dot + k omega cos(beta),
#   omega the measured (smoothed) arm rate; candidates add k_acc cos(beta) theta_dd (beside or
#   replacing k omega cos(beta)), k_cf omega^2 sin(beta) cos(beta), -c_pend sg(beta_dot),
#   -gl sin(beta - grav_off), -gl sin(beta - grav_off - g_th theta) (base_tilt, from the physical structure);
# * servo, base = the paper's servo at alpha = 1 (integer order: the Caputo memory cannot be restarted
#   from a measured state at every window): theta_dd = a omega + b u; candidates add -b c_arm sg(omega),
#   r_react (cos(beta) beta_dd - sin(beta) beta_dot^2) (measured pendulum), u(t - delay), u + u_off,
#   the dead zone sign(u) max(|u| - dz, 0), in the effect library's input-chain order, the
#   position-dependent torque -b k_th theta (arm_spring, from the physical structure) and the arm's
#   low-speed friction of the physical structure (issue 14): the build-up speed v_arm of the dry
#   friction, -b c_arm tanh(omega / v_arm) (arm_friction_transition), and the breakaway excess
#   -b c_s exp(-(omega / 0.1)^2) tanh(omega / v_arm) (arm_stiction).
#
# sg(v) = tanh(v / 0.05) as in furuta_model._kernels_real. Each subsystem is a separate Gaussian
# regression with its own noise variance, so the joint BIC is the sum of the per-subsystem BICs and a
# candidate's Delta BIC is that of its subsystem: candidates of both subsystems are ranked together.

# SHOOTING_EFFECTS ({subsystem: {effect: parameter}}) and SHOOTING_ONLY_EFFECTS (candidates the free-run
# library does not hold) are the registry's multiple-shooting views (furuta_model.registry), imported above.
#: Parameters :meth:`_ShootData.predict` has a term for, per subsystem (a registered effect whose
#: parameter is not here is refused by the shooting loop: its term must be written in ``predict``).
SHOOTING_TERMS: dict[str, frozenset[str]] = {
    "pendulum": frozenset({"k_acc", "k_cf", "c_pend", "grav_off", "g_th"}),
    "servo": frozenset({"c_arm", "r_react", "u_off", "delay", "dead_zone", "k_th", "v_arm", "c_s"}),
}
#: Base parameters of each subsystem (the paper's; alpha = 1 under servo multiple shooting).
SHOOTING_BASE: dict[str, tuple[str, ...]] = {"pendulum": ("gl", "d", "k"), "servo": ("a", "b")}
_SHOOT_SGN_EPS = 0.05
_SHOOT_V_STRIBECK = 0.1  # rad/s, furuta_model._kernels_real.V_STRIBECK
#: Default third keep condition of the multiple-shooting loop (held-out fit points of the subsystem).
SHOOTING_MIN_FIT_GAIN = 0.05
_SHOOT_BAD = 10.0  # rad: residual of a diverged window


def shooting_bounds(overrides: Mapping[str, Sequence[float]] | None = None) -> dict[str, tuple[float, float]]:
    """Search bounds of the multiple-shooting loop: the real-data bounds of
    :data:`furuta_model.protocols.DEFAULT_BOUNDS` (gl up to 300: the paper's 80 excludes real machines),
    the paper's bound for ``k`` (``params.BOUNDS``), a candidate's own bounds where the physical structure
    lacks it (:mod:`furuta_model.registry`); then ``overrides``."""
    from .params import BOUNDS
    from .protocols import DEFAULT_BOUNDS

    b = {k: (float(v[0]), float(v[1])) for k, v in DEFAULT_BOUNDS.items()}
    b["k"] = (float(BOUNDS["k"][0]), float(BOUNDS["k"][1]))
    for m in SHOOTING_EFFECTS.values():  # a shooting candidate the physical structure lacks: its own bounds
        for pname in m.values():
            if pname not in b:
                sp = _registry.spec(pname)
                b[pname] = (float(sp.bounds[0]), float(sp.bounds[1]))
    for k, v in (overrides or {}).items():
        if k not in b:
            continue  # parameters of other structures (alpha, ...)
        v = tuple(float(t) for t in v)
        if len(v) != 2 or not v[0] < v[1]:
            raise InvalidInputError(f"bounds.{k} must be [lower, upper] with lower < upper, got {list(v)}")
        b[k] = v  # type: ignore[assignment]
    return b


#: Start values of the subsystems' base parameters (the paper's); an effect starts at its neutral value.
_SHOOT_BASE_START: dict[str, float] = {"gl": 24.83, "d": 0.832, "k": 5.42, "a": -15.0, "b": 37.1}


def _shoot_start(name: str) -> float:
    """Start value of a shooting parameter when none is given: the paper's, else its effect's neutral."""
    if name in _SHOOT_BASE_START:
        return _SHOOT_BASE_START[name]
    return float(_registry.spec(name).neutral)


def _check_shooting_term(effect: str) -> None:
    """Refuse a shooting candidate whose parameter :meth:`_ShootData.predict` has no term for."""
    sp = _registry.spec(effect)
    sub = sp.shooting.subsystem if sp.shooting is not None else None
    if sub is None or sp.param not in SHOOTING_TERMS[sub]:
        raise InvalidInputError(
            f"effect {sp.identifier!r} is registered for {sub} multiple shooting but the shooting loop has no term "
            f"for its parameter {sp.param!r}: add the term to _ShootData.predict in furuta_model/discrepancy.py "
            f"and the parameter to SHOOTING_TERMS there (docs/architecture.md, 'How to add an effect')")



class _ShootData:
    """Windows of one subsystem over a set of experiments, packed for vectorised simulation."""

    def __init__(self, exps: Sequence[Experiment], subsystem: str, horizon: int, smoothing: Any,
                 start_time: float) -> None:
        from .protocols import Smoothing, constant_velocity_baseline, real_signals

        if subsystem not in SHOOTING_BASE:
            raise InvalidInputError(f"subsystem must be 'pendulum' or 'servo', got {subsystem!r}")
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 2:
            raise InvalidInputError(f"horizon must be an integer >= 2 samples, got {horizon!r}")
        self.subsystem = subsystem
        self.horizon = H = int(horizon)
        self.experiments = tuple(exps)
        self.ts = float(exps[0].ts)
        self.start_time = float(start_time)
        sm = smoothing if isinstance(smoothing, Smoothing) else Smoothing.from_mapping(smoothing)
        self.smoothing = sm
        idx, mask, rows, y0, yd0, meas = [], [], [], [], [], []
        self.sig: list[dict[str, NDArray[np.float64]]] = []
        self.windows: list[list[tuple[int, int]]] = []
        self.baseline_fit: list[float] = []
        for i, e in enumerate(exps):
            if abs(e.ts - self.ts) > 1e-9 * self.ts:
                raise InvalidInputError(f"experiment {e.name!r} has ts={e.ts}, others {self.ts}: resample")
            k0 = transient_samples(e.ts, start_time)
            if k0 >= e.n - H:
                raise InvalidInputError(f"experiment {e.name!r} ({e.n} samples) is too short for start_time "
                                        f"{start_time} s and horizon {H}")
            s = real_signals(e, sm)
            if subsystem == "pendulum":
                d = {"thdd": s.theta_dd, "om": s.omega, "th": s.theta_v, "x0": s.beta_a, "xd0": s.beta_dot,
                     "y": e.beta}
            else:
                d = {"u": e.u, "be": e.beta, "bd": s.beta_dot, "bdd": s.beta_dd, "x0": s.theta_v,
                     "xd0": s.omega_v, "y": e.theta}
            self.sig.append(d)
            wins = [(st, min(st + H, e.n)) for st in range(k0, e.n, H)]
            self.windows.append(wins)
            base = constant_velocity_baseline(d["x0"], d["xd0"], wins, e.ts)
            self.baseline_fit.append(float(fit_percent(d["y"], base, ts=e.ts, transient=start_time)))
            for st, en in wins:
                j = st + np.arange(H)
                mask.append(j < en)
                idx.append(np.minimum(j, e.n - 1))
                rows.append(i)
                y0.append(d["x0"][st])
                yd0.append(d["xd0"][st])
        self.idx = np.array(idx)
        self.mask = np.array(mask)
        self.rows = np.array(rows)
        self.y0 = np.array(y0)
        self.yd0 = np.array(yd0)
        self.Y = self._gather("y")
        self.n_res = int(self.mask.sum())
        self._g: dict[str, NDArray[np.float64]] = {}

    def _gather(self, key: str) -> NDArray[np.float64]:
        out = np.empty(self.idx.shape)
        for i, d in enumerate(self.sig):
            r = self.rows == i
            out[r] = d[key][self.idx[r]]
        return out

    def g(self, key: str) -> NDArray[np.float64]:
        if key not in self._g:
            self._g[key] = self._gather(key)
        return self._g[key]

    def _servo_input(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        delay = p.get("delay", 0.0)
        if delay == 0.0:
            U = self.g("u").copy()
        else:
            dl = delay / self.ts
            m = int(math.floor(dl))
            f = dl - m
            U = np.empty(self.idx.shape)
            for i, d in enumerate(self.sig):
                u = d["u"]
                k = np.arange(u.size)
                u0 = np.where(k - m >= 0, u[np.clip(k - m, 0, None)], 0.0)
                u1 = np.where(k - m - 1 >= 0, u[np.clip(k - m - 1, 0, None)], 0.0)
                ud = (1.0 - f) * u0 + f * u1
                r = self.rows == i
                U[r] = ud[self.idx[r]]
        U = U + p.get("u_off", 0.0)
        dz = p.get("dead_zone", 0.0)
        if dz > 0.0:
            U = np.sign(U) * np.maximum(np.abs(U) - dz, 0.0)
        return U

    def predict(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """Predicted angle in every window ``(W, H)`` (NaN where a window diverged)."""
        W, H = self.idx.shape
        ts = self.ts
        x = self.y0.copy()
        v = self.yd0.copy()
        out = np.empty((W, H))
        eps = _SHOOT_SGN_EPS
        if self.subsystem == "pendulum":
            TDD, OM = self.g("thdd"), self.g("om")
            gl, d, k = p["gl"], p["d"], p.get("k", 0.0)
            kacc, kcf, cp, go = p.get("k_acc", 0.0), p.get("k_cf", 0.0), p.get("c_pend", 0.0), p.get("grav_off", 0.0)
            gth = p.get("g_th", 0.0)
            TH = self.g("th") if gth else None
            for j in range(H):
                out[:, j] = x
                if j == H - 1:
                    break
                cb = np.cos(x)
                acc = -gl * np.sin(x - go - gth * TH[:, j] if gth else x - go) - d * v + k * OM[:, j] * cb
                if kacc:
                    acc += kacc * cb * TDD[:, j]
                if kcf:
                    acc += kcf * OM[:, j] ** 2 * np.sin(x) * cb
                if cp:
                    acc -= cp * np.tanh(v / eps)
                v = v + ts * acc
                x = x + ts * v
        else:
            U = self._servo_input(p)
            a, b = p["a"], p["b"]
            ca, rc, kth = p.get("c_arm", 0.0), p.get("r_react", 0.0), p.get("k_th", 0.0)
            va, cs = p.get("v_arm", eps), p.get("c_s", 0.0)  # as furuta_model._kernels_real._arm_drive
            if rc:
                BE, BD, BDD = self.g("be"), self.g("bd"), self.g("bdd")
                REACT = rc * (np.cos(BE) * BDD - np.sin(BE) * BD ** 2)
            for j in range(H):
                out[:, j] = x
                if j == H - 1:
                    break
                acc = a * v + b * U[:, j]
                if ca or cs:
                    fr = ca + cs * np.exp(-(v / _SHOOT_V_STRIBECK) ** 2) if cs else ca
                    acc -= b * fr * np.tanh(v / va)
                if kth:
                    acc -= b * kth * x
                if rc:
                    acc += REACT[:, j]
                v = v + ts * acc
                x = x + ts * v
        out[~np.isfinite(out) | (np.abs(out) > 1e6)] = np.nan
        return out

    def residuals(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        r = (self.predict(p) - self.Y)[self.mask]
        r[~np.isfinite(r)] = _SHOOT_BAD
        return r

    def series(self, p: Mapping[str, float]) -> list[NDArray[np.float64]]:
        """Per experiment the predicted signal on the whole record (measured outside the windows)."""
        P = self.predict(p)
        out = []
        for i, d in enumerate(self.sig):
            y = np.array(d["y"], dtype=np.float64)
            r = np.flatnonzero(self.rows == i)
            y[self.idx[r][self.mask[r]]] = P[r][self.mask[r]]
            out.append(y)
        return out

    def fits(self, p: Mapping[str, float]) -> dict[str, Any]:
        f = [float(fit_percent(d["y"], s, ts=self.ts, transient=self.start_time))
             for d, s in zip(self.sig, self.series(p))]
        return {"fit": float(np.mean(f)), "fits": f, "baseline_fit": float(np.mean(self.baseline_fit)),
                "baseline_fits": list(self.baseline_fit)}


@dataclass(frozen=True)
class ShootingFit:
    """One subsystem's structure fitted under multiple shooting (training) and scored (held-out).

    ``cost``/``test_cost`` are sums of squared window errors (rad^2); ``bic`` on the training windows;
    ``train``/``test``: mean fit % of the angle, per-experiment fits and the constant-velocity baseline.
    """

    subsystem: str
    effects: tuple[str, ...]
    replace_coupling: bool
    params: dict[str, float]
    cost: float
    bic: float
    test_cost: float
    train: dict[str, Any]
    test: dict[str, Any]
    warnings: tuple[str, ...] = ()

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(self.params)


def _shoot_names(subsystem: str, effects: Sequence[str], replace: bool) -> tuple[str, ...]:
    base = tuple(n for n in SHOOTING_BASE[subsystem] if not (replace and n == "k"))
    for e in effects:
        _check_shooting_term(e)
    return base + tuple(SHOOTING_EFFECTS[subsystem][e] for e in effects)


def fit_shooting(subsystem: str, effects: Sequence[str], train: _ShootData, test: _ShootData | None,
                 start: Mapping[str, float], bounds: Mapping[str, tuple[float, float]], *,
                 replace_coupling: bool = False, max_nfev: int = 100) -> ShootingFit:
    """Bounded least-squares fit (scipy ``least_squares``) of a subsystem structure under multiple
    shooting, from ``start`` (missing names: the paper's values / the effect's neutral value)."""
    from scipy.optimize import least_squares

    from .protocols import bound_warnings

    names = _shoot_names(subsystem, effects, replace_coupling)
    B = np.array([bounds[n] for n in names], dtype=np.float64)
    lo, hi = B[:, 0], B[:, 1]
    span = hi - lo
    x0 = np.array([start.get(n, _shoot_start(n)) for n in names], dtype=np.float64)
    x0 = np.clip(x0, lo + 1e-6 * span, hi - 1e-6 * span)
    fixed = {"k": 0.0} if replace_coupling else {}

    def P(x: NDArray[np.float64]) -> dict[str, float]:
        return {**fixed, **dict(zip(names, map(float, x)))}

    sol = least_squares(lambda x: train.residuals(P(x)), x0, bounds=(lo, hi), x_scale="jac",
                        max_nfev=max_nfev, ftol=1e-10, xtol=1e-10)
    p = P(sol.x)
    r = train.residuals(p)
    cost = float(r @ r)
    tc = math.nan
    tf: dict[str, Any] = {}
    if test is not None:
        rt = test.residuals(p)
        tc = float(rt @ rt)
        tf = test.fits(p)
    return ShootingFit(subsystem, tuple(effects), bool(replace_coupling), p, cost,
                       _bic(cost, train.n_res, len(names)), tc, train.fits(p), tf,
                       bound_warnings(names, sol.x, B))


def _shoot_scan(pname: str, bounds: Mapping[str, tuple[float, float]]) -> NDArray[np.float64]:
    lo, hi = bounds[pname]
    if lo >= 0:
        return np.concatenate([[lo], lo + (hi - lo) * np.geomspace(1e-3, 0.6, 12)])
    g = max(abs(lo), abs(hi)) * np.geomspace(1e-3, 0.6, 8)
    return np.clip(np.concatenate([-g[::-1], [0.0], g]), lo, hi)


def _shoot_refit(cur: ShootingFit, effect: str, train: _ShootData, test: _ShootData,
                 bounds: Mapping[str, tuple[float, float]], replace: bool, max_nfev: int) -> ShootingFit:
    """Add ``effect`` to ``cur``: a 1-D scan of its parameter with the others fixed, then the joint fit."""
    pname = SHOOTING_EFFECTS[cur.subsystem][effect]
    start = dict(cur.params)
    if replace:
        start["k"] = 0.0
    best, bv = math.inf, 0.0
    for v in _shoot_scan(pname, bounds):
        r = train.residuals({**start, pname: float(v)})
        c = float(r @ r)
        if c < best:
            best, bv = c, float(v)
    start[pname] = bv
    return fit_shooting(cur.subsystem, list(cur.effects) + [effect], train, test, start, bounds,
                        replace_coupling=replace or cur.replace_coupling, max_nfev=max_nfev)


def _shoot_base(subsystem: str, train: _ShootData, test: _ShootData,
                bounds: Mapping[str, tuple[float, float]], max_nfev: int) -> ShootingFit:
    """The paper's subsystem from a few starts (the paper's values, and a grid over the gravity term or
    the input gain: least squares alone can stall far from the machine's values); the lowest cost wins."""
    starts: list[dict[str, float]] = [{}]
    key = "gl" if subsystem == "pendulum" else "b"
    lo, hi = bounds[key]
    starts += [{key: float(v)} for v in np.geomspace(lo, hi, 6)[1:-1]]
    fits = [fit_shooting(subsystem, [], train, test, s, bounds, max_nfev=max_nfev) for s in starts]
    return min(fits, key=lambda f: f.cost)


@dataclass(frozen=True)
class ShootingStep:
    """One candidate considered under multiple shooting (kept or not)."""

    effect: str
    subsystem: str
    variant: str
    evidence: dict[str, Any]
    score: float
    added_params: dict[str, float]
    test_before: dict[str, float]
    test_after: dict[str, float]
    kept: bool
    closed_loop_after: Optional[dict[str, Any]] = None

    def as_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "subsystem": self.subsystem, "variant": self.variant,
                "evidence": self.evidence, "score": self.score, "added_params": self.added_params,
                "test_before": self.test_before, "test_after": self.test_after, "kept": self.kept,
                "closed_loop_after": self.closed_loop_after}


SHOOTING_CRITERION = (f"per round every library effect the subsystems can host is refitted under multiple "
                      f"shooting; candidates are ranked by Delta BIC of their subsystem on the training windows "
                      f"(the joint BIC of two independent Gaussian regressions is the sum of theirs); keep an "
                      f"effect only if its BIC improves by more than {BIC_MARGIN:g} AND its subsystem's held-out "
                      f"multiple-shooting cost drops by more than {100 * HELDOUT_MIN_DROP:g} %")


@dataclass(frozen=True)
class ShootingDiscoveryResult:
    """What the multiple-shooting discrepancy loop found (``as_dict`` is ``discovery.json``)."""

    base: dict[str, ShootingFit]
    final: dict[str, ShootingFit]
    steps: tuple[ShootingStep, ...]
    named_effects: tuple[str, ...]
    unexplained: tuple[dict[str, Any], ...]
    protocol: dict[str, Any]
    criterion: str = SHOOTING_CRITERION
    timing: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    closed_loop: Optional[dict[str, Any]] = None

    @staticmethod
    def _tf(fits: Mapping[str, ShootingFit], role: str) -> dict[str, Any]:
        s, p = fits["servo"], fits["pendulum"]
        ds, dp = (s.test, p.test) if role == "test" else (s.train, p.train)
        return {"theta_fit": ds.get("fit"), "beta_fit": dp.get("fit"),
                "theta_fits": ds.get("fits"), "beta_fits": dp.get("fits"),
                "baseline": {"theta_fit": ds.get("baseline_fit"), "beta_fit": dp.get("baseline_fit")}}

    def as_dict(self) -> dict[str, Any]:
        def sub(f: ShootingFit) -> dict[str, Any]:
            return {"effects": list(f.effects), "replace_coupling": f.replace_coupling, "params": f.params,
                    "cost": f.cost, "test_cost": f.test_cost, "bic": f.bic, "warnings": list(f.warnings)}

        fp: dict[str, float] = {}
        for k in ("servo", "pendulum"):
            fp.update(self.final[k].params)
        bp: dict[str, float] = {}
        for k in ("servo", "pendulum"):
            bp.update(self.base[k].params)
        return {
            "protocol": self.protocol,
            "base": {"test": self._tf(self.base, "test"), "train": self._tf(self.base, "train"), "params": bp,
                     "subsystems": {k: sub(v) for k, v in self.base.items()}},
            "steps": [s.as_dict() for s in self.steps],
            "named_effects": list(self.named_effects),
            "unexplained": list(self.unexplained),
            "final_params": fp,
            "final": {"test": self._tf(self.final, "test"), "train": self._tf(self.final, "train"),
                      "effects": [e for k in ("pendulum", "servo") for e in self.final[k].effects],
                      "replace_coupling": self.final["pendulum"].replace_coupling,
                      "subsystems": {k: sub(v) for k, v in self.final.items()}},
            "criterion": self.criterion,
            "effect_library": shooting_library(),
            "seed": self.seed, "timing": self.timing,
            "closed_loop": self.closed_loop,
        }


def shooting_library() -> dict[str, dict[str, Any]]:
    """``discovery.json``'s ``effect_library`` under multiple shooting: every candidate's registration,
    in candidate order (the free-run library's entry where it holds the effect)."""
    return {k: (EFFECTS[k].as_dict() if k in EFFECTS else dict(SHOOTING_ONLY_EFFECTS[k]))
            for m in SHOOTING_EFFECTS.values() for k in m}


def closed_loop_heldout(params: Mapping[str, float], experiments: Sequence[Experiment], *,
                        start_time: float = DEFAULT_TRANSIENT, smoothing: Any = None) -> Optional[dict[str, Any]]:
    """Closed-loop figures of a multiple-shooting model on held-out runs, or None if a run lacks its
    controller or references.

    The two subsystems' parameters (names of :data:`SHOOTING_EFFECTS`; the paper's ``k omega cos(beta)``
    is the physical structure's ``k_w``) are put together in :class:`furuta_model.protocols.ClosedLoop`
    (every other term at its neutral value) and each run is simulated from ``start_time`` with its own
    controller in the loop, as in ``docs/real-data.md``. Returns ``theta_fit``/``beta_fit`` (mean %),
    ``theta_gap``/``beta_gap`` (100 - fit, None if a run diverged), per-run fits (None: diverged)
    and ``diverged`` (how many runs).
    """
    from . import _kernels_real as _kr
    from .errors import FurutaError
    from .io.csv_import import controller_of
    from .protocols import ALL_EFFECTS, ClosedLoop

    try:
        if not experiments or any(controller_of(e) is None for e in experiments) or any(
                k not in e.extras for e in experiments for k in ("target_theta", "target_alpha", "feedforward")):
            return None
    except FurutaError:
        return None
    cl = ClosedLoop(effects=ALL_EFFECTS, start_time=start_time, smoothing=smoothing)
    vals = {n: float(_kr.NEUTRAL.get(n, 0.0)) for n in cl.param_names}
    vals.update({("k_w" if k == "k" else k): float(v) for k, v in params.items()})
    x = np.array([vals[n] for n in cl.param_names])
    th_f: list[Optional[float]] = []
    be_f: list[Optional[float]] = []
    for e in experiments:
        th, be, _, ok = cl.simulate(x, e)
        th_f.append(float(fit_percent(e.theta, th, ts=e.ts, transient=start_time)) if ok else None)
        be_f.append(float(fit_percent(e.beta, be, ts=e.ts, transient=start_time)) if ok else None)
    div = sum(v is None for v in th_f)
    mt = None if div else float(np.mean(th_f))  # type: ignore[arg-type]
    mb = None if div else float(np.mean(be_f))  # type: ignore[arg-type]
    return {"theta_fit": mt, "beta_fit": mb, "theta_gap": None if mt is None else 100.0 - mt,
            "beta_gap": None if mb is None else 100.0 - mb, "theta_fits": th_f, "beta_fits": be_f,
            "diverged": div, "runs": [e.name for e in experiments]}


def discover_shooting(
    train: Sequence[Experiment | str],
    test: Sequence[Experiment | str],
    *,
    max_effects: int = 3,
    horizon: int = 50,
    servo_horizon: int = 100,
    smoothing: Any = None,
    start_time: float = DEFAULT_TRANSIENT,
    bounds: Mapping[str, Sequence[float]] | None = None,
    candidates: Sequence[str] | None = None,
    max_nfev: int = 100,
    min_fit_gain: float = SHOOTING_MIN_FIT_GAIN,
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> ShootingDiscoveryResult:
    """The discrepancy loop under multiple shooting per subsystem (for closed-loop data).

    Base: the paper's pendulum (``gl, d, k``, coupling ``k omega cos(beta)`` with the measured arm rate)
    under pendulum multiple shooting with horizon ``horizon``, and the paper's servo at ``alpha = 1``
    (``a, b``) under servo multiple shooting with horizon ``servo_horizon``; signals, windows and start
    states those of :class:`furuta_model.protocols.ShootingPendulum` / ``ShootingServo``. Each round
    refits every remaining candidate of :data:`SHOOTING_EFFECTS` (``arm_acceleration_coupling`` both
    beside and replacing ``k omega cos(beta)``, the lower BIC wins) and keeps the best by the rule of
    :data:`SHOOTING_CRITERION` (the same thresholds as :func:`discover`).

    Parameters
    ----------
    train, test : sequence of Experiment or bag paths
    max_effects : int
        At most this many effects are named (over both subsystems).
    horizon, servo_horizon : int
        Pendulum and servo shooting horizons, samples.
    smoothing : protocols.Smoothing or mapping, optional
        Cut-offs of the smoothed drive signals and start states (default ``Smoothing()``: 12 / 30 Hz).
    start_time : float
        First counted sample, s.
    bounds : mapping, optional
        Overrides of :func:`shooting_bounds`.
    candidates : sequence of str, optional
        Effect identifiers to consider (default every one in :data:`SHOOTING_EFFECTS`).
    max_nfev : int
        Least-squares budget of each fit.
    min_fit_gain : float
        Third condition (fit points, default :data:`SHOOTING_MIN_FIT_GAIN` = 0.05; 0 gives the
        free-run loop's rule): the subsystem's held-out fit must also rise by more than this. Under
        multiple shooting the error floor is the smoothing of the start states and drive signals, so a
        2 % drop of a tiny cost can be a physically negligible term: on noise-free planted data the
        false names fall from 3 of 8 sets to 1 of 8 with 0.05 (docs/discrepancy.md).
    seed : int
        Recorded only: the loop is deterministic.
    progress : callable, optional

    Returns
    -------
    ShootingDiscoveryResult
        ``test`` fits are means over the held-out experiments (%), each beside the constant-velocity
        baseline on the same windows.
    """
    if isinstance(max_effects, bool) or int(max_effects) != max_effects or max_effects < 0:
        raise InvalidInputError(f"max_effects must be an integer >= 0, got {max_effects!r}")
    if not (isinstance(min_fit_gain, (int, float)) and math.isfinite(min_fit_gain) and min_fit_gain >= 0):
        raise InvalidInputError(f"min_fit_gain must be >= 0 fit points, got {min_fit_gain!r}")
    t0 = time.perf_counter()
    say = progress or (lambda m: None)
    tr_e, te_e = _exps(train, "train"), _exps(test, "test")
    hosted, skipped = _shooting_candidates(candidates)
    bnd = shooting_bounds(bounds)
    lp = _ShootLoop(tr_e, te_e, {"pendulum": horizon, "servo": servo_horizon}, smoothing, start_time, bnd,
                    max_nfev, min_fit_gain, say)
    base = {s: _shoot_base(s, lp.trd[s], lp.ted[s], bnd, max_nfev) for s in lp.trd}
    say(f"base (paper's structure, multiple shooting): held-out theta {base['servo'].test['fit']:.2f} % "
        f"(baseline {base['servo'].test['baseline_fit']:.2f} %), beta {base['pendulum'].test['fit']:.2f} % "
        f"(baseline {base['pendulum'].test['baseline_fit']:.2f} %)")
    cur = dict(base)
    steps: list[ShootingStep] = []
    cl_base = lp.cl_fig(cur)
    lp.closed_loop = cl_base is not None
    if cl_base is not None:
        say(f"base, closed loop on the held-out runs (each with its own controller): theta {_pct(cl_base['theta_fit'])}, "
            f"beta {_pct(cl_base['beta_fit'])}")
    for rnd in range(int(max_effects)):
        fits = lp.refit_round(rnd, cur, hosted)
        if not fits:
            break
        after = lp.decide(cur, fits, steps)
        if after is None:
            break
        cur = after
    unexplained = _shooting_unexplained(lp.ted, cur, start_time)
    named = tuple(st.effect for st in steps if st.kept)
    crit = SHOOTING_CRITERION + (f" AND its subsystem's held-out fit rises by more than {min_fit_gain:g} points"
                                 if min_fit_gain > 0 else "")
    proto = {"name": "multiple-shooting", "min_fit_gain": float(min_fit_gain), "pendulum_horizon": int(horizon),
             "servo_horizon": int(servo_horizon), "start_time": float(start_time),
             "smoothing": dict(vars(lp.trd["pendulum"].smoothing)), "servo_alpha": 1.0,
             "bounds": {k: list(v) for k, v in bnd.items()}, "candidates": hosted,
             "not_hostable_under_multiple_shooting": skipped, **_SHOOT_PROTOCOL_TEXT}
    return ShootingDiscoveryResult(base, cur, tuple(steps), named, tuple(unexplained), proto, crit,
                                   {"total_s": time.perf_counter() - t0}, int(seed),
                                   _shooting_closed_loop(cl_base, steps, start_time))


_SHOOT_PROTOCOL_TEXT = {
    "baseline": "constant velocity from the same window start state: x[s] + (k - s) Ts xdot[s]",
    "initial_state": "every window from the smoothed measurement (as protocols.ShootingPendulum/Servo)"}


def _shooting_closed_loop(cl_base: Optional[dict[str, Any]], steps: Sequence[ShootingStep],
                          start_time: float) -> Optional[dict[str, Any]]:
    """``discovery.json``'s ``closed_loop``: the base's and the final model's held-out closed-loop figures."""
    if cl_base is None:
        return None
    kept_steps = [st for st in steps if st.kept]
    return {"base": cl_base, "final": kept_steps[-1].closed_loop_after if kept_steps else cl_base,
            "protocol": "closed loop: the final servo and pendulum parameters together in "
                        "protocols.ClosedLoop, each held-out run simulated with its own controller from "
                        f"{start_time:g} s (chosen by nothing: reported only)"}


def _shooting_candidates(candidates: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """The candidates the shooting loop hosts and those it skips; unknown ones (and registered ones the
    shooting simulation has no term for) refused."""
    known = {e for m in SHOOTING_EFFECTS.values() for e in m}
    cands = _registry.candidates("multiple-shooting") if candidates is None else list(candidates)
    for c in cands:
        if c not in SHOOTING_ONLY_EFFECTS:
            get_effect(c)
        if c in known:
            _check_shooting_term(c)  # registered without a term in the shooting simulation: refused here
    return [c for c in cands if c in known], [c for c in cands if c not in known]


class _ShootLoop:
    """The windows, bounds and settings of one :func:`discover_shooting` run, and its steps per round."""

    def __init__(self, tr_e: Sequence[Experiment], te_e: Sequence[Experiment], horizons: Mapping[str, int],
                 smoothing: Any, start_time: float, bounds: Mapping[str, tuple[float, float]], max_nfev: int,
                 min_fit_gain: float, say: ProgressFn) -> None:
        self.trd = {s: _ShootData(tr_e, s, h, smoothing, start_time) for s, h in horizons.items()}
        self.ted = {s: _ShootData(te_e, s, h, smoothing, start_time) for s, h in horizons.items()}
        self.known = {e: s for s, m in SHOOTING_EFFECTS.items() for e in m}
        self.te_e, self.start_time, self.bnd = te_e, start_time, bounds
        self.max_nfev, self.min_fit_gain, self.say = max_nfev, min_fit_gain, say
        self.closed_loop = False  # closed-loop figures after each step (when the base had them)
        # a refit depends only on its subsystem's current fit and the candidate: refits of the subsystem that
        # did not change in the last round are reused (the loop is deterministic, the figures are the same)
        self._memo: dict[tuple[str, str, bool], tuple[ShootingFit, ShootingFit]] = {}

    def cl_fig(self, f: Mapping[str, ShootingFit]) -> Optional[dict[str, Any]]:
        return closed_loop_heldout({**f["servo"].params, **f["pendulum"].params}, self.te_e,
                                   start_time=self.start_time, smoothing=self.trd["pendulum"].smoothing)

    @staticmethod
    def fig(f: Mapping[str, ShootingFit]) -> dict[str, float]:
        return {"theta_fit": f["servo"].test["fit"], "beta_fit": f["pendulum"].test["fit"],
                "theta_baseline": f["servo"].test["baseline_fit"], "beta_baseline": f["pendulum"].test["baseline_fit"]}

    def refit(self, cur: Mapping[str, ShootingFit], s: str, c: str, replace: bool) -> ShootingFit:
        hit = self._memo.get((s, c, replace))
        if hit is not None and hit[0] is cur[s]:
            return hit[1]
        f = _shoot_refit(cur[s], c, self.trd[s], self.ted[s], self.bnd, replace, self.max_nfev)
        self._memo[(s, c, replace)] = (cur[s], f)
        return f

    def refit_round(self, rnd: int, cur: Mapping[str, ShootingFit], hosted: Sequence[str]
                    ) -> list[tuple[ShootingFit, str, str]]:
        """Refit every candidate not yet in its subsystem; sorted by its subsystem's Delta BIC."""
        fits: list[tuple[ShootingFit, str, str]] = []
        for c in hosted:
            s = self.known[c]
            if c in cur[s].effects:
                continue
            f = self.refit(cur, s, c, False)
            variant = ""
            if c == "arm_acceleration_coupling" and not cur[s].replace_coupling:
                variant = "beside k*omega*cos(beta)"
                fr = self.refit(cur, s, c, True)
                if fr.bic < f.bic:
                    f, variant = fr, "replacing k*omega*cos(beta)"
            fits.append((f, c, variant))
            self.say(f"round {rnd + 1}: refit +{c}{' (' + variant + ')' if variant else ''}: "
                     f"dBIC {f.bic - cur[s].bic:.1f}, held-out cost {cur[s].test_cost:.4g} -> {f.test_cost:.4g}")
        fits.sort(key=lambda t: t[0].bic - cur[t[0].subsystem].bic)
        return fits

    def decide(self, cur: Mapping[str, ShootingFit], fits: Sequence[tuple[ShootingFit, str, str]],
               steps: list[ShootingStep]) -> Optional[dict[str, ShootingFit]]:
        """Apply the keep rule to the two best refits (a :class:`ShootingStep` each one looked at); the
        subsystems' fits with the kept effect, or None if none is kept."""
        for f, c, variant in fits[:2]:
            s = f.subsystem
            dbic = f.bic - cur[s].bic
            drop = _rel_drop(cur[s].test_cost, f.test_cost)
            gain = float(f.test["fit"] - cur[s].test["fit"])
            kept = bool(dbic < -BIC_MARGIN and drop > HELDOUT_MIN_DROP
                        and (self.min_fit_gain == 0 or gain > self.min_fit_gain))
            pname = SHOOTING_EFFECTS[s][c]
            added = {pname: f.params[pname]}
            if variant.startswith("replacing"):
                added["k"] = 0.0
            after = dict(cur)
            after[s] = f
            ev = {"subsystem": s, "delta_bic": dbic, "heldout_cost_drop": drop, "heldout_fit_gain": gain,
                  "train_cost_before": cur[s].cost,
                  "train_cost_after": f.cost, "test_cost_before": cur[s].test_cost, "test_cost_after": f.test_cost,
                  "train_fit_before": cur[s].train["fit"], "train_fit_after": f.train["fit"],
                  "n_train_residuals": self.trd[s].n_res, "params_after": f.params, "bound_warnings": list(f.warnings),
                  "ranking": [{"effect": cc, "subsystem": ff.subsystem, "variant": vv,
                               "delta_bic": ff.bic - cur[ff.subsystem].bic} for ff, cc, vv in fits]}
            cla = self.cl_fig(after) if self.closed_loop else None
            steps.append(ShootingStep(c, s, variant, ev, float(-dbic), added, self.fig(cur), self.fig(after), kept,
                                      cla))
            self.say(f"  {'KEPT' if kept else 'rejected'} {c} ({s}): dBIC {dbic:.1f}, held-out cost drop "
                     f"{100 * drop:.2f} %"
                     + (f"; closed loop theta {_pct(cla['theta_fit'])}, beta {_pct(cla['beta_fit'])}" if cla else ""))
            if kept:
                return after
            if dbic >= -BIC_MARGIN:
                break
        return None


def _shooting_unexplained(ted: Mapping[str, _ShootData], cur: Mapping[str, ShootingFit],
                          start_time: float) -> list[dict[str, Any]]:
    """Channels whose held-out multiple-shooting residual stays above three quantisation standard
    deviations after the last kept effect."""
    unexplained = []
    for s, ch in (("servo", "servo (theta)"), ("pendulum", "pendulum (beta)")):
        d = ted[s]
        res = [y - m for y, m in zip(d.series(cur[s].params), (dd["y"] for dd in d.sig))]
        k0 = transient_samples(d.ts, start_time)
        rms = float(np.sqrt(np.mean(np.concatenate([r[k0:] for r in res]) ** 2)))
        q = min(_quant_step(dd["y"]) for dd in d.sig)
        floor = 3.0 * q / math.sqrt(12.0)
        if rms > floor:
            unexplained.append({"channel": ch, "rms": rms, "noise_floor": floor, "fit": cur[s].test["fit"],
                                "evidence": (f"held-out multiple-shooting residual RMS {rms:.3g} rad is above three "
                                             f"quantisation standard deviations ({floor:.3g} rad, encoder step "
                                             f"{q:.3g} rad) after the last kept effect")})
    return unexplained


def _pct(v: Optional[float]) -> str:
    return "diverged" if v is None else f"{v:.2f} %"
