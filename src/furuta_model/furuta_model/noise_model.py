"""The noise model of the k-step-ahead predictor: what the model's own H-ahead errors say about the next.

The twin's horizon predictor (:class:`furuta_model.streaming.HorizonPredictor`) runs the plant model
from the state estimated H samples back. On the real QUBE-Servo 2 its errors are not white: the arm's
and the pendulum's are one mode (coherence 0.93-0.97 over 0.5-5 Hz, where 75 % of the pendulum's error
power lies; docs/ros.md) and they carry a slow bias. System identification's k-step
predictor (MATLAB's ``predict(sys, data, k)`` of a model with a disturbance model, the Box-Jenkins
form y = G u + H e) predicts that part of the output error from its past. Here, with ``e(s)`` the plant
model's own error of sample s (``y(s) - y_model(s | s - H)``, both angles), the prediction of sample t
adds::

    c(t) = b(t - H) + sum_j C_j o(t - H - lag_j),    o = e - b,

where ``b`` is the slow bias, the project's bias filter (:func:`furuta_model.bias.design`: 2nd-order
Butterworth at 0.1 Hz) over the errors, and ``C_j`` (2 x 2 per lag) are fitted by least squares on
training runs (:func:`fit_noise_model`). Every error it uses is of a sample at or before t - H, whose
prediction was made from data before it: ``c(t)`` uses nothing after t - H, so the corrected
prediction is still ``y(t | t - H)``.

:class:`NoiseModel` is the fitted model (frozen; ``to_dict`` / ``from_dict`` for the entries of
``result.json``'s ``noise_models``), :class:`NoiseTracker` applies it sample by sample, and
:func:`corrections` applies it to whole records (the same arithmetic; what the fit and its tests use).
:func:`fit_noise_models` fits one per controller among a model's runs.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import bias
from .errors import DataError, InvalidInputError

__all__ = ["NoiseModel", "NoiseTracker", "corrections", "describe", "fit_figures", "fit_noise_model",
           "fit_noise_models", "horizon_errors", "merge", "same_controller", "DEFAULT_LAGS", "DEFAULT_START"]

#: Lags of the regression (samples before t - H) as fractions of H: 0, H/5, ..., H, one horizon back evenly.
DEFAULT_LAGS: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: Samples from a stream's start before its errors are used (0.5 s at 500 Hz: the real runs' saturated
#: start, the real-data configuration's ``start_time``).
DEFAULT_START = 250


def _lags_for(horizon: int, lags: Sequence[float] | None) -> tuple[int, ...]:
    fr = DEFAULT_LAGS if lags is None else tuple(lags)
    return tuple(sorted({int(round(f * horizon)) for f in fr}))


@dataclass(frozen=True, eq=False)  # coef is an array: equal is the same object
class NoiseModel:
    """A fitted noise model of the H-ahead errors.

    Attributes
    ----------
    horizon : int
        H, samples: the predictor's horizon it was fitted for (it holds for no other).
    lags : tuple of int
        Samples before t - H of the regressors ``o(t - H - lag)``.
    coef : ndarray, shape (2, 2 * len(lags))
        Rows: theta's, beta's correction; columns: theta's ``o`` at each lag, then beta's.
    ts : float
        Sample period, s.
    cutoff : float
        The bias filter's cut-off, Hz (2nd-order Butterworth, :func:`furuta_model.bias.design`).
    start : int
        Samples from a stream's start before its errors are used.
    runs : tuple of str
        The runs it was fitted on.
    n_samples : int
        Samples in the fit.
    fit : dict
        Figures of the fit on its own runs: RMS errors before and after, rad; horizon fit % before and
        after (:func:`fit_figures`, where :func:`fit_noise_models` adds them).
    controller : dict or None
        The gains of the controller its runs were recorded under (:meth:`PDController.as_dict
        <furuta_model.controller.PDController.as_dict>`). The errors are those of a closed loop, so their
        model is that loop's: on the QUBE's runs of another controller (and day) one fitted under the first
        costs 3.7 points of beta fit on average (docs/ros.md). A predictor with another controller does not
        use it (:func:`same_controller`). None: not recorded, taken to hold for any loop.
    """

    horizon: int
    lags: tuple[int, ...]
    coef: NDArray[np.float64]
    ts: float
    cutoff: float = bias.DEFAULT_CUTOFF
    start: int = DEFAULT_START
    runs: tuple[str, ...] = ()
    n_samples: int = 0
    fit: Mapping[str, float] = field(default_factory=dict)
    controller: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.coef, dtype=np.float64)
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise InvalidInputError(f"noise model horizon must be an integer >= 1, got {self.horizon!r}")
        if not self.lags or any((not isinstance(v, int)) or v < 0 for v in self.lags):
            raise InvalidInputError(f"noise model lags must be integers >= 0, got {self.lags!r}")
        if c.shape != (2, 2 * len(self.lags)) or not np.all(np.isfinite(c)):
            raise InvalidInputError(f"noise model coef must be 2 x {2 * len(self.lags)} finite numbers, got shape "
                                    f"{c.shape}")
        if not (math.isfinite(self.ts) and self.ts > 0):
            raise InvalidInputError(f"noise model ts must be > 0, got {self.ts!r}")
        bias.design(self.ts, self.cutoff)  # raises on a cut-off outside (0, Nyquist)
        if not (isinstance(self.start, int) and self.start >= 0):
            raise InvalidInputError(f"noise model start must be an integer >= 0, got {self.start!r}")
        c.setflags(write=False)
        object.__setattr__(self, "coef", c)

    def to_dict(self) -> dict[str, Any]:
        """One entry of a ``result.json``'s ``noise_models``."""
        return {"kind": "horizon_error_regression", "horizon": self.horizon, "lags": list(self.lags),
                "coef": {"theta": [float(v) for v in self.coef[0]], "beta": [float(v) for v in self.coef[1]]},
                "ts": self.ts, "cutoff_hz": self.cutoff, "start": self.start, "runs": list(self.runs),
                "n_samples": self.n_samples, "fit": dict(self.fit),
                "controller": None if self.controller is None else dict(self.controller)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "noise_model") -> "NoiseModel":
        """Parse :meth:`to_dict`'s form; a malformed one raises :class:`DataError` naming it."""
        try:
            if d.get("kind") != "horizon_error_regression":
                raise ValueError(f"kind {d.get('kind')!r}, expected 'horizon_error_regression'")
            coef = np.array([d["coef"]["theta"], d["coef"]["beta"]], dtype=np.float64)
            return cls(int(d["horizon"]), tuple(int(v) for v in d["lags"]), coef, float(d["ts"]),
                       float(d.get("cutoff_hz", bias.DEFAULT_CUTOFF)), int(d.get("start", DEFAULT_START)),
                       tuple(str(v) for v in d.get("runs") or ()), int(d.get("n_samples", 0)),
                       {str(k): float(v) for k, v in (d.get("fit") or {}).items()},
                       None if d.get("controller") is None else {str(k): float(v) for k, v in d["controller"].items()})
        except (KeyError, TypeError, ValueError, InvalidInputError) as e:
            raise DataError(f"{source}: not a noise model ({e})") from None

    def tracker(self) -> "NoiseTracker":
        """A fresh streaming state (:class:`NoiseTracker`)."""
        return NoiseTracker(self)


class NoiseTracker:
    """The noise model applied sample by sample, as :class:`~furuta_model.streaming.HorizonPredictor`
    does: feed each sample's model error with :meth:`update`, which returns the correction of that
    sample's prediction (from errors of samples at or before t - H only).

    Examples
    --------
    >>> nm = NoiseModel(2, (0,), np.zeros((2, 2)), 0.002, start=0)
    >>> tr = nm.tracker()
    >>> [tr.update(0.1, 0.1) for _ in range(3)][-1]   # the bias filter starts at rest
    (0.0, 0.0)
    """

    def __init__(self, model: NoiseModel) -> None:
        self.model = model
        sos = bias.design(model.ts, model.cutoff)
        self._sos = [tuple(float(v) for v in row) for row in sos]
        self._maxlag = max(model.lags)
        self._ct = [float(v) for v in model.coef[0]]
        self._cb = [float(v) for v in model.coef[1]]
        self.reset()

    def reset(self) -> None:
        """Forget every error (a new run, an interruption): the next corrections start from rest."""
        H = self.model.horizon
        self._n = 0  # samples fed since the reset
        self._e = [(0.0, 0.0)] * (H + 1)  # the newest H + 1 errors, a ring (index n mod H + 1)
        self._o = [(0.0, 0.0)] * (self._maxlag + 1)  # o(t - H - j), a ring
        self._z = [[[0.0, 0.0] for _ in self._sos] for _ in range(2)]  # bias filter states (theta, beta)
        self._b = (0.0, 0.0)

    def _filter(self, i: int, x: float) -> float:
        z = self._z[i]
        for s, (b0, b1, b2, _, a1, a2) in enumerate(self._sos):  # direct form II transposed, as sosfilt
            zs = z[s]
            y = b0 * x + zs[0]
            zs[0] = b1 * x - a1 * y + zs[1]
            zs[1] = b2 * x - a2 * y
            x = y
        return x

    def update(self, e_theta: float, e_beta: float) -> tuple[float, float]:
        """Consume the model's error of this sample (measured minus the model's own ``y(t | t - H)``, in rad);
        return the correction ``(c_theta, c_beta)`` of this sample's prediction."""
        m = self.model
        H = m.horizon
        n = self._n
        valid = n >= m.start
        self._e[n % (H + 1)] = (e_theta, e_beta) if valid else (0.0, 0.0)
        self._n = n + 1
        s = n - H  # the newest sample the correction may use
        if s < m.start:
            return 0.0, 0.0
        et, eb = self._e[s % (H + 1)]
        bt, bb = self._filter(0, et), self._filter(1, eb)
        self._b = (bt, bb)
        L = self._maxlag + 1
        self._o[s % L] = (et - bt, eb - bb)
        ct, cb = bt, bb
        nl = len(m.lags)
        for j, lag in enumerate(m.lags):
            if s - lag < m.start:
                continue
            ot, ob = self._o[(s - lag) % L]
            ct += self._ct[j] * ot + self._ct[nl + j] * ob
            cb += self._cb[j] * ot + self._cb[nl + j] * ob
        return ct, cb

    @property
    def bias(self) -> tuple[float, float]:
        """The slow bias ``b(t - H)`` of the newest correction, rad (theta, beta)."""
        return self._b


def same_controller(nm: NoiseModel, controller: Any) -> bool:
    """Whether a noise model holds for a predictor with ``controller`` (a PDController or None): the gains it
    was fitted under equal (to 1e-9 relative), or it recorded none."""
    if nm.controller is None:
        return True
    if controller is None:
        return False
    mine = controller.as_dict()
    return set(mine) == set(nm.controller) and all(
        math.isclose(float(mine[k]), float(nm.controller[k]), rel_tol=1e-9, abs_tol=1e-12) for k in mine)


def _regressors(lags: Sequence[int], e_theta: NDArray[np.float64], e_beta: NDArray[np.float64], horizon: int,
                cutoff: float, ts: float, start: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per sample t: the delayed bias b(t - H) (2, N) and the regressors o(t - H - lag) (2 L, N)."""
    from scipy import signal

    n = e_theta.size
    sos = bias.design(ts, cutoff)
    e = np.vstack([e_theta, e_beta]).astype(np.float64)
    e[:, :start] = 0.0
    b = np.zeros_like(e)
    if n > start:
        b[:, start:] = signal.sosfilt(sos, e[:, start:], axis=1)
    o = e - b
    bd = np.zeros_like(e)
    bd[:, horizon:] = b[:, :n - horizon]
    X = np.zeros((2 * len(lags), n))
    for j, lag in enumerate(lags):
        d = horizon + lag
        if d < n:
            X[j, d:] = o[0, :n - d]
            X[len(lags) + j, d:] = o[1, :n - d]
    # before start + H + lag a regressor holds no error (zeros), as in the tracker
    t = np.arange(n)
    for j, lag in enumerate(lags):
        X[[j, len(lags) + j], :] *= (t - horizon - lag >= start)
    bd *= (t - horizon >= start)
    return bd, X


def corrections(model: NoiseModel, e_theta: ArrayLike, e_beta: ArrayLike) -> NDArray[np.float64]:
    """The corrections ``c(t)`` (2, N) of a whole run's predictions from its model errors ``e`` (N,) each,
    sample 0 being the stream's first: :class:`NoiseTracker`'s, to rounding."""
    et = np.asarray(e_theta, dtype=np.float64)
    eb = np.asarray(e_beta, dtype=np.float64)
    if et.shape != eb.shape or et.ndim != 1:
        raise InvalidInputError(f"e_theta and e_beta must be 1-D of equal length, got {et.shape}, {eb.shape}")
    bd, X = _regressors(model.lags, et, eb, model.horizon, model.cutoff, model.ts, model.start)
    return bd + model.coef @ X


def horizon_errors(model: Any, experiments: Sequence[Any], controllers: Sequence[Any], *, horizon: int,
                   progress: Callable[[str], None] | None = None, **predictor: Any
                   ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """The plant model's own H-ahead errors (theta, beta) of each run, as the twin streams it
    (:class:`~furuta_model.streaming.HorizonPredictor` without a noise model, the run's controller in
    the loop); ``predictor``: its other options (window, iterations, ...)."""
    from .streaming import HorizonPredictor, feed

    out = []
    for exp, ctrl in zip(experiments, controllers):
        hp = HorizonPredictor(model, horizon=horizon, controller=ctrl, noise_model=None, **predictor)
        et, eb = np.empty(exp.n), np.empty(exp.n)
        for k, p, _ in feed(hp, exp):
            et[k], eb[k] = p.error_theta, p.error_beta
        if progress is not None:
            progress(f"H-ahead errors of {getattr(exp, 'name', 'a run')}: {exp.n} samples")
        out.append((et, eb))
    return out


def fit_noise_model(errors: Sequence[tuple[ArrayLike, ArrayLike]], *, horizon: int, ts: float,
                    lags: Sequence[float] | None = None, cutoff: float = bias.DEFAULT_CUTOFF,
                    start: int = DEFAULT_START, runs: Sequence[str] = (), controller: Any = None) -> NoiseModel:
    """Fit the noise model to the model's own H-ahead errors of training runs (:func:`horizon_errors`).

    Parameters
    ----------
    errors : sequence of (e_theta, e_beta)
        Per run, the model's errors of every sample from the stream's start, rad.
    horizon : int
        H, samples.
    ts : float
        Sample period, s.
    lags : sequence of float, optional
        The regressors' lags as fractions of H (default :data:`DEFAULT_LAGS`: 0, H/5, ..., H).
    cutoff : float
        The bias filter's cut-off, Hz (the project's bias correction's, 0.1).
    start : int
        Samples from each run's start before its errors are used.
    runs : sequence of str
        Names recorded with it.
    controller : PDController, optional
        The controller every run was recorded under (recorded: a predictor with another does not use it).

    Returns
    -------
    NoiseModel
        Least squares of ``e(t) - b(t - H)`` on the regressors, per angle, over the samples whose every
        regressor holds an error; ``fit`` records both angles' fit % on these runs before and after.
    """
    if not (isinstance(horizon, int) and horizon >= 1):
        raise InvalidInputError(f"horizon must be an integer >= 1, got {horizon!r}")
    lg = _lags_for(horizon, lags)
    Xs, Rs, Ys = [], [], []
    for et, eb in errors:
        et = np.asarray(et, dtype=np.float64)
        eb = np.asarray(eb, dtype=np.float64)
        if et.shape != eb.shape or et.ndim != 1:
            raise InvalidInputError("each run's errors must be two 1-D arrays of equal length")
        if not (np.all(np.isfinite(et)) and np.all(np.isfinite(eb))):
            raise InvalidInputError("the errors must be finite (a run whose prediction diverged?)")
        bd, X = _regressors(lg, et, eb, horizon, cutoff, ts, start)
        k = np.arange(et.size) >= start + horizon + max(lg)
        Xs.append(X[:, k])
        Rs.append(np.vstack([et, eb])[:, k] - bd[:, k])
        Ys.append(np.vstack([et, eb])[:, k])
    X = np.hstack(Xs) if Xs else np.zeros((2 * len(lg), 0))
    if X.shape[1] < 10 * X.shape[0]:
        raise InvalidInputError(f"{X.shape[1]} samples are too few to fit {X.shape[0]} coefficients per angle "
                                f"(runs longer than {start + horizon + max(lg)} samples are needed)")
    R = np.hstack(Rs)
    coef = np.vstack([np.linalg.lstsq(X.T, R[i], rcond=None)[0] for i in range(2)])
    res = R - coef @ X
    E = np.hstack(Ys)
    fit = {f"{n}_rms_before": float(np.sqrt(np.mean(E[i] ** 2))) for i, n in enumerate(("theta", "beta"))}
    fit.update({f"{n}_rms_after": float(np.sqrt(np.mean(res[i] ** 2))) for i, n in enumerate(("theta", "beta"))})
    return NoiseModel(horizon, lg, coef, float(ts), float(cutoff), int(start), tuple(runs), int(X.shape[1]), fit,
                      None if controller is None else {k: float(v) for k, v in controller.as_dict().items()})


def fit_noise_models(model: Any, experiments: Sequence[Any], *, horizon: int = 50,
                     lags: Sequence[float] | None = None, start: int = DEFAULT_START,
                     progress: Callable[[str], None] | None = None
                     ) -> tuple[tuple[NoiseModel, ...], list[tuple[NDArray[np.float64], NDArray[np.float64]]]]:
    """One noise model per controller among ``experiments`` (each run's own, ``controller_of``, else the
    model's configuration's), each fitted on the H-ahead errors of that controller's runs.

    Returns the noise models (in the order their controllers first appear) and every run's errors (in
    the order of ``experiments``, for figures). A run with no controller at all is refused: horizon mode
    runs the loop.
    """
    from .controller import PDController
    from .io.csv_import import controller_of

    ctrls = []
    for exp in experiments:
        c = controller_of(exp)
        if c is None and getattr(model, "controller", None) is not None:
            c = PDController.from_mapping(model.controller)
        if c is None:
            raise InvalidInputError(f"run {getattr(exp, 'name', '?')!r} carries no controller and the model has "
                                    f"none: horizon mode runs the loop")
        ctrls.append(c)
    errs = horizon_errors(model, experiments, ctrls, horizon=horizon, progress=progress)
    groups: dict[tuple[tuple[str, float], ...], list[int]] = {}
    for i, c in enumerate(ctrls):
        groups.setdefault(tuple(sorted(c.as_dict().items())), []).append(i)
    out = []
    for idx in groups.values():
        nm = fit_noise_model([errs[i] for i in idx], horizon=horizon, ts=model.ts, lags=lags, start=start,
                             runs=[getattr(experiments[i], "name", str(i)) for i in idx], controller=ctrls[idx[0]])
        fig = fit_figures(nm, [experiments[i] for i in idx], [errs[i] for i in idx])
        out.append(replace(nm, fit={**nm.fit, **fig}))
    return tuple(out), errs


def fit_figures(nm: NoiseModel, experiments: Sequence[Any], errors: Sequence[tuple[ArrayLike, ArrayLike]]
                ) -> dict[str, float]:
    """Horizon mode's fit % on runs, the plant model alone (``before``) and with ``nm`` (``after``), scored
    from ``start + H`` as ``scripts/eval_twin_real.py`` scores: ``{before,after}.{theta,beta}_fit_{mean,worst}``."""
    from .metrics import fit_percent

    rows: dict[str, list[tuple[float, float]]] = {"before": [], "after": []}
    k0 = nm.start + nm.horizon
    for exp, (et, eb) in zip(experiments, errors):
        et, eb = np.asarray(et, dtype=np.float64), np.asarray(eb, dtype=np.float64)
        c = corrections(nm, et, eb)
        s = slice(k0, exp.n)
        pt, pb = exp.theta - et, exp.beta - eb
        rows["before"].append((fit_percent(exp.theta[s], pt[s], transient=0), fit_percent(exp.beta[s], pb[s],
                                                                                           transient=0)))
        rows["after"].append((fit_percent(exp.theta[s], pt[s] + c[0, s], transient=0),
                              fit_percent(exp.beta[s], pb[s] + c[1, s], transient=0)))
    fig = {}
    for k, v in rows.items():
        arr = np.array(v)
        for j, n in enumerate(("theta", "beta")):
            fig[f"{k}.{n}_fit_mean"] = float(arr[:, j].mean())
            fig[f"{k}.{n}_fit_worst"] = float(arr[:, j].min())
    return fig


def describe(nm: NoiseModel) -> str:
    """One line: the noise model, its runs and controller, and its fit on them (where recorded)."""
    f = nm.fit
    ctrl = "any controller" if nm.controller is None else "controller " + ", ".join(
        f"{k} {v:g}" for k, v in nm.controller.items())
    line = f"noise model H = {nm.horizon}, lags {list(nm.lags)}, {nm.cutoff:g} Hz bias, {len(nm.runs)} runs of {ctrl}"
    if "before.theta_fit_mean" in f:
        line += ("; on them, mean (worst): theta {:.2f} ({:.2f}) -> {:.2f} ({:.2f}), beta {:.2f} ({:.2f}) -> {:.2f} "
                 "({:.2f})").format(*(f[f"{w}.{n}_fit_{m}"] for n in ("theta", "beta") for w in ("before", "after")
                                      for m in ("mean", "worst")))
    return line


def merge(existing: Sequence[Mapping[str, Any]], new: Sequence[NoiseModel]) -> list[dict[str, Any]]:
    """``result.json``'s ``noise_models`` after fitting ``new``: each replaces an existing entry of the same
    horizon and controller, the others are kept (one per controller and horizon)."""
    keys = {(m.horizon, tuple(sorted((m.controller or {}).items()))) for m in new}
    kept = [dict(d) for d in existing
            if (int(d.get("horizon", -1)), tuple(sorted((d.get("controller") or {}).items()))) not in keys]
    return kept + [m.to_dict() for m in new]
