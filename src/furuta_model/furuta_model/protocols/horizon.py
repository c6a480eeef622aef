"""The twin's own criterion (:class:`HorizonPrediction`): the k-step-ahead prediction error of the
streaming horizon predictor, ``y(t) - y(t | t - H)``, each prediction started from the moving-horizon
estimate the predictor itself computes (the prediction-error method with k = H, "identified for the use").

Why not ``MultipleShooting(FreeRun(PhysicalStructure(...)))`` with H = 50: that restarts every segment
from a *centred* Savitzky-Golay derivative of the angles (partly from the future, which the twin never
has), drives the plant by the applied voltage where the twin (on the QUBE runs, with the run's
controller) closes the loop inside its window, cuts the delay line at every segment start, and scores
the whole segment from its measured start. Here every window is the twin's: the state at ``a = t - H -
window`` is fitted (Gauss-Newton on the four states, the predictor's damping and finite-difference
steps) so that the model follows the measured angles over ``a .. t - H``, and the model run on from
there to ``t`` gives the prediction; the controller's filter states and the delay line come from the
measured record before ``a``, as :meth:`furuta_model.plant.PhysicalPlant.run` takes them.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidInputError
from ..experiment import Experiment
from ..hybrid import Trajectory
from ..state_fit import FD_STEP, fd_jacobian, gauss_newton_step, normal_matrix
from .closed_loop import ClosedLoop
from .parameters import _BAD_RESIDUAL
from .signals import _check_int, _experiments

#: How a window's prediction is scored: every sample of ``(t - H, t]`` (horizons 1..H), or ``t`` alone.
SCORED = ("window", "end")
#: What drives the model over the estimation window: the prediction's own drive (``"controller"``: the
#: run's controller in the loop when ``controller_in_loop``), or the applied voltage (``"voltage"``: the
#: inputs the machine got, known for the past; the prediction from the window's end on is then the
#: controller's, from the state estimated at ``t - H``).
WINDOW_DRIVES = ("controller", "voltage")


def _voltage_drive(exp: Experiment) -> dict[str, Any]:
    """The closed-loop kernel's inputs that drive the plant by the applied voltage: every gain 0, so the
    controller's output is its feed-forward, the voltage (as :class:`~furuta_model.plant.PhysicalPlant`
    runs a plant without a controller)."""
    u = np.ascontiguousarray(exp.u, dtype=np.float64)
    return {"ff": u, "tt": u, "ta": u, "G": (0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1e300), "filt": None}


class HorizonPrediction(ClosedLoop):
    """k-step-ahead prediction error from the twin's own start states (physical structure).

    For window ends ``t = k0 + H, k0 + H + stride, ...`` (``k0`` = ``start_time``): the state at
    ``a = t - H - window`` is estimated by ``iterations`` Gauss-Newton steps on the four states (from the
    smoothed measured state at ``a``, a fresh finite-difference Jacobian each step, the predictor's
    Levenberg damping) so that the model over ``a .. t - H`` follows the measured angles (unweighted, as
    the predictor); the model run on from that estimate gives ``y(j | t - H)`` for ``j`` in
    ``(t - H, t]``. The residuals are those predictions' errors, weighted ``sqrt(w_theta)``,
    ``sqrt(w_beta)`` (``scored="window"``: every sample; ``"end"``: ``t`` alone, exactly the twin's
    figure), plus, with ``closed_loop_weight`` w > 0, ``sqrt(w)`` times the closed loop's residuals
    over the whole run (:class:`ClosedLoop`: a joint cost of both uses).

    Parameters
    ----------
    horizon : int
        H, samples (the node's ``horizon``; 50 = 0.1 s).
    window : int
        Samples the start state is fitted to (the node's horizon-mode ``window``, 100).
    stride : int
        Samples between window ends (default H: with ``scored="window"`` every sample from
        ``k0 + 1`` on is predicted once).
    iterations : int
        Gauss-Newton steps of each estimate.
    controller_in_loop : bool
        The run's controller closes the loop inside the window (the twin with a controller); False: the
        plant driven by the applied voltage (the twin without one).
    scored : {"window", "end"}
    closed_loop_weight : float
        Weight of the whole-run closed loop's residuals beside the horizon's (0: none).
    window_drive : {"controller", "voltage"}
        :data:`WINDOW_DRIVES`: the estimation window under the prediction's own drive (the twin's), or
        driven by the applied voltage (then the prediction runs from the window's end state).
    **kwargs
        :class:`ClosedLoop`'s (``structure``, ``controller``, ``start_time``, ``smoothing``,
        ``w_theta``, ``w_beta``, ``quantization`` -- the window's controller on angles rounded to it,
        0 the twin's exact angles --, ...; ``horizon`` there is a restart, not available here).

    Examples
    --------
    >>> s = HorizonPrediction(horizon=50, window=100)
    >>> s.name
    'physical+horizon(H=50, window 100, controller in the loop)'
    """

    protocol = "horizon"

    def __init__(self, *, horizon: int = 50, window: int = 100, stride: int | None = None, iterations: int = 3,
                 controller_in_loop: bool = True, scored: str = "window", closed_loop_weight: float = 0.0,
                 window_drive: str = "controller", **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.k_ahead = _check_int(horizon, "horizon (samples)", 1)
        self.mhe_window = _check_int(window, "window (samples)", 2)
        self.stride = self.k_ahead if stride is None else _check_int(stride, "stride (samples)", 1)
        self.iterations = _check_int(iterations, "iterations", 0)
        if scored not in SCORED:
            raise InvalidInputError(f"scored must be one of {SCORED}, got {scored!r}")
        if scored == "window" and self.stride < self.k_ahead:
            raise InvalidInputError(f"scored='window' needs stride >= horizon ({self.k_ahead}): overlapping windows "
                                    f"would score a sample twice; use scored='end'")
        self.scored = scored
        w = float(closed_loop_weight)
        if not (math.isfinite(w) and w >= 0):
            raise InvalidInputError(f"closed_loop_weight must be >= 0, got {closed_loop_weight}")
        self.closed_loop_weight = w
        self.controller_in_loop = bool(controller_in_loop)
        if window_drive not in WINDOW_DRIVES:
            raise InvalidInputError(f"window_drive must be one of {WINDOW_DRIVES}, got {window_drive!r}")
        self.window_drive = window_drive
        loop = "controller in the loop" if self.controller_in_loop else "driven by the applied voltage"
        self.name = f"physical+horizon(H={self.k_ahead}, window {self.mhe_window}, {loop})"
        if w:
            self.name += f"+closed-loop(weight {w:g})"
        self.protocol = (f"horizon: {self.k_ahead}-step-ahead prediction from the moving-horizon estimate over "
                         f"{self.mhe_window} samples, {loop}")

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d.update({"horizon": None, "k_ahead": self.k_ahead, "window": self.mhe_window, "stride": self.stride,
                  "iterations": self.iterations, "controller_in_loop": self.controller_in_loop,
                  "scored": self.scored, "closed_loop_weight": self.closed_loop_weight,
                  "window_drive": self.window_drive,
                  "initial_state": (f"per window: Gauss-Newton ({self.iterations} steps from the smoothed measured "
                                    f"state) of the state {self.k_ahead + self.mhe_window} samples before the "
                                    f"predicted sample, fitted to the measured angles over {self.mhe_window} samples "
                                    f"(the streaming horizon predictor's estimate)")})
        return d

    def ends(self, exp: Experiment) -> range:
        """The window ends ``t`` (the samples predicted H ahead) of an experiment."""
        k0 = self._k0(exp)
        first = max(k0 + self.k_ahead, self.k_ahead + self.mhe_window + 1)
        return range(first, exp.n, self.stride)

    def _kernel_args(self, exp: Experiment) -> dict[str, Any]:
        st = self._setup(exp)
        if self.controller_in_loop:
            return {"ff": st["ff"], "tt": st["tt"], "ta": st["ta"], "G": tuple(float(g) for g in st["gains"]),
                    "filt": st["filt_all"]}
        return _voltage_drive(exp)

    def horizon_predict(self, x: ArrayLike, exp: Experiment
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], bool]:
        """``(theta, beta, x_start, ok)``: over every window ``(t - H, t]`` the prediction ``y(j | t - H)``
        (with ``stride`` < H, where windows overlap, only ``y(t | t - H)`` at each end ``t``; NaN
        elsewhere), and the estimated start state of each window (rows in :meth:`ends` order)."""
        p = np.ascontiguousarray(self.run_params(self.full_vector(x)[None], exp)[0])
        n = exp.n
        th_p = np.full(n, np.nan)
        be_p = np.full(n, np.nan)
        ends = self.ends(exp)
        xs = np.full((len(ends), 4), np.nan)
        ts = float(exp.ts)
        if not self._kr.valid(p, ts):
            return th_p, be_p, xs, False
        st = self._setup(exp)
        ka = self._kernel_args(exp)
        u = np.ascontiguousarray(exp.u, dtype=np.float64)
        # the drive over the estimation window: the prediction's own, or the applied voltage
        kw = _voltage_drive(exp) if self.window_drive == "voltage" else ka
        D = int(math.floor(p[self._kr.I_DELAY] / ts)) + 2  # the delay line before a window (PhysicalPlant's)
        H, W = self.k_ahead, self.mhe_window
        L = D + H + W + 1
        th, be, ub = np.empty(L), np.empty(L), np.empty(L)
        kr = self._kr

        def run(a: int, z: NDArray[np.float64], steps: int, k: dict[str, Any]) -> bool:
            i0, i1 = a - D, a + steps + 1
            G, filt = k["G"], k["filt"]
            F = (0.0, 0.0, 0.0, 0.0) if filt is None else filt[a]
            return bool(kr.closed_loop_sim(p, k["ff"][i0:i1], k["tt"][i0:i1], k["ta"][i0:i1], u[i0:i1], float(z[0]),
                                           float(z[1]), float(z[2]), float(z[3]), D, G[0], G[1], G[2], G[3], G[4],
                                           G[5], float(F[0]), float(F[1]), float(F[2]), float(F[3]), G[6], ts,
                                           th[: i1 - i0], be[: i1 - i0], ub[: i1 - i0], self.quantization))

        def window(z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
            return (th[D: D + W + 1], be[D: D + W + 1]) if run(a, z, W, kw) else None

        ok = True
        whole = self.stride >= H
        for w, t in enumerate(ends):
            s = t - H
            a = s - W
            if a - D < 0:
                raise InvalidInputError(f"window at {t} starts before the record's delay line")
            yth = exp.theta[a: s + 1]
            ybe = exp.beta[a: s + 1]
            z = np.array(st["x0_all"][a], dtype=np.float64)
            good = True
            for _ in range(self.iterations):  # the predictor's fresh-Jacobian steps (furuta_model.state_fit)
                r0 = window(z)
                r0 = None if r0 is None else (r0[0].copy(), r0[1].copy())  # the buffer is run again below
                J = None if r0 is None else fd_jacobian(window, z, r0[0], r0[1], FD_STEP)
                if J is None:
                    good = False
                    break
                dz = gauss_newton_step(normal_matrix(J), J.T @ np.concatenate([yth - r0[0], ybe - r0[1]]))
                if dz is None:
                    break
                z = z + dz
            if not good:
                ok = False
                break
            xs[w] = z
            if kw is ka:  # one run from a: the window and the prediction under the same drive
                if not run(a, z, W + H, ka):
                    ok = False
                    break
                pth, pbe = th[D + W + 1: D + W + H + 1], be[D + W + 1: D + W + H + 1]
            else:  # the state at s from the window (the scheme's own rates), then the prediction's drive
                if not run(a, z, W, kw):
                    ok = False
                    break
                zs = np.array([th[D + W], (th[D + W] - th[D + W - 1]) / ts, be[D + W], (be[D + W] - be[D + W - 1]) / ts])
                if not run(s, zs, H, ka):
                    ok = False
                    break
                pth, pbe = th[D + 1: D + H + 1], be[D + 1: D + H + 1]
            if whole:
                th_p[s + 1: t + 1] = pth
                be_p[s + 1: t + 1] = pbe
            else:  # windows overlap: keep y(t | t - H) alone, the twin's figure
                th_p[t] = pth[-1]
                be_p[t] = pbe[-1]
        return th_p, be_p, xs, ok

    def _scored_mask(self, exp: Experiment) -> NDArray[np.bool_]:
        m = np.zeros(exp.n, dtype=bool)
        for t in self.ends(exp):
            if self.scored == "end":
                m[t] = True
            else:
                m[t - self.k_ahead + 1: t + 1] = True
        return m

    def _residual_one(self, x: NDArray[np.float64], exp: Experiment, e: int, data: Any) -> NDArray[np.float64]:
        m = self._scored_mask(exp)
        wt, wb = self._weights(data)
        th, be, _, ok = self.horizon_predict(x, exp)
        if ok:
            r = np.concatenate([math.sqrt(wt) * (th[m] - exp.theta[m]), math.sqrt(wb) * (be[m] - exp.beta[m])])
            ok = bool(np.all(np.isfinite(r)))
        if not ok:
            r = np.full(2 * int(m.sum()), _BAD_RESIDUAL)
        if self.closed_loop_weight:
            r = np.concatenate([r, math.sqrt(self.closed_loop_weight) * super()._residual_one(x, exp, e, data)])
        return r

    def cost(self, X: NDArray[np.float64], data: Any, x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Sum of squared residuals per parameter set and experiment, ``(n, E)`` (``x0`` is not used:
        every window estimates its own start)."""
        exps = _experiments(data)
        Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
        out = np.empty((Xa.shape[0], len(exps)))
        for i in range(Xa.shape[0]):
            for e, exp in enumerate(exps):
                out[i, e] = float(np.sum(self._residual_one(Xa[i], exp, e, data) ** 2))
        return out

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """The k-step-ahead predictions as a Trajectory (measured angles where no window predicts;
        ``x0`` and ``memory`` are ignored)."""
        th, be, _, ok = self.horizon_predict(x, exp)
        th = np.where(np.isnan(th), exp.theta, th) if ok else th
        be = np.where(np.isnan(be), exp.beta, be) if ok else be
        return Trajectory(exp.t, np.asarray(exp.u, dtype=np.float64).copy(), th, np.gradient(th, exp.ts), be,
                          np.gradient(be, exp.ts), float(exp.ts), None, not ok)
