"""Closed-loop output error (:class:`ClosedLoop`): the plant and the logged controller simulated
together from the logged references and feedforward.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..controller import PDController
from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment
from ..family import Structure
from ..hybrid import Trajectory
from ..metrics import DEFAULT_TRANSIENT
from .parameters import _BAD_RESIDUAL
from .physical import PhysicalStructure, _Physical
from .signals import Smoothing, _check_int, _data_start, _experiments


class ClosedLoop(_Physical):
    """Closed-loop output error: plant and the logged controller simulated together.

    Parameters
    ----------
    bounds : mapping name -> (lo, hi), optional
        Overrides of :data:`DEFAULT_BOUNDS`.
    effects : sequence of str, optional
        Effects of :data:`ALL_EFFECTS` switched on (default all); the others are fixed at 0.
    fixed : mapping, optional
        Values for parameters that are not searched.
    structure : PhysicalStructure or a structure of the GL scheme, optional
        The structure to simulate, instead of ``bounds``, ``effects``, ``fixed`` and ``delay`` (which
        build one: ``PhysicalStructure(bounds, effects=..., fixed=..., delay=...)``). A GL-scheme
        structure (:class:`~furuta_model.structure.PaperStructure`,
        :class:`~furuta_model.effects.EffectStructure`) gives a
        :class:`~furuta_model.protocols.closed_loop_gl.GLClosedLoop` instead (its GL step with the same
        controller in the loop; options ``memory``, no ``bounds``/``effects``/``fixed``/``delay``/lead-in).
    controller : PDController, optional
        Used for experiments that do not carry their own (``controller_of``); experiments recorded
        under different controllers are each simulated with their own.
    delay : float, optional
        Start value of the input delay in s (default 0.004; the ``input_delay`` effect; fitted like the others).
    start_time : float
        Time (s) the simulation starts from the measured state (default 0.5 s).
    smoothing : Smoothing or mapping
    w_theta, w_beta : float, optional
        Cost weights; default those of the data (``PreparedData.w_theta/w_beta``) else 1 and 10.
    lead_in : (float, float), optional
        A window ``[t_a, t_b]`` (s, ``t_b <= start_time``) in which every run only balances (no
        excitation). Each run's own means over it (:func:`lead_in_means`) give the per-run constants
        named in ``lead_in_estimate``; the window is before the simulation starts, so it is never scored.
    lead_in_estimate : sequence of str
        Of :data:`LEAD_IN_ESTIMATES`: ``grav_off`` -- the pendulum's zero, ``grav_off + mean(beta - pi)
        - g_th mean(theta)``: the balanced pendulum sits at its upright on average, so the run's zero is
        the mean measured angle there (the QUBE's encoder zeroes at power-up, so it differs per run);
        ``u_off`` -- the arm's holding offset, ``u_off + k_th mean(theta) - mean(u)``: at rest on average
        the applied voltage balances the arm's offset and spring. The fitted ``grav_off`` / ``u_off``
        are then a shared correction to that estimate.

    Examples
    --------
    >>> s = ClosedLoop()
    >>> s.param_names[:4]
    ('a', 'b', 'c_arm', 'r_react')
    """

    protocol = "closed-loop"

    def __new__(cls, *args: Any, structure: Structure | None = None, **kwargs: Any) -> Any:
        """A structure of the GL scheme gets its own closed loop (:class:`~.closed_loop_gl.GLClosedLoop`)."""
        if structure is not None and getattr(structure, "scheme", None) == "gl":
            from .closed_loop_gl import GLClosedLoop

            return GLClosedLoop(*args, structure=structure, **kwargs)
        return super().__new__(cls)

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, effects: Sequence[str] | None = None,
                 fixed: Mapping[str, float] | None = None, controller: PDController | None = None,
                 delay: float | None = None, start_time: float = DEFAULT_TRANSIENT,
                 smoothing: Smoothing | Mapping[str, Any] | None = None, w_theta: float | None = None,
                 w_beta: float | None = None, horizon: int | None = None, quantization: float = 0.0,
                 lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = (),
                 structure: PhysicalStructure | None = None) -> None:
        super().__init__(bounds, effects, fixed, delay, smoothing, start_time, lead_in, lead_in_estimate, structure)
        if not (math.isfinite(quantization) and quantization >= 0):
            raise InvalidInputError(f"quantization must be >= 0 rad (0: off), got {quantization}")
        self.quantization = float(quantization)
        self.controller = controller
        self.w_theta = w_theta
        self.w_beta = w_beta
        self.horizon = None if horizon is None else _check_int(horizon, "horizon (samples)", 2)
        if self.horizon is None:
            self.name = "physical+closed-loop"
        else:
            self.name = f"physical+closed-loop(restart every {self.horizon})"
            self.protocol = f"closed-loop, restarted from the measurement every {self.horizon} samples"

    def with_horizon(self, horizon: int | None) -> "ClosedLoop":
        """The same structure with another restart horizon (None: one run from the start sample)."""
        c = ClosedLoop(controller=self.controller, start_time=self.start_time, smoothing=self.smoothing,
                       w_theta=self.w_theta, w_beta=self.w_beta, horizon=horizon, quantization=self.quantization,
                       lead_in=self.lead_in, lead_in_estimate=self.lead_in_estimate, structure=self.structure)
        c.param_names = self.param_names
        c.bounds = self.bounds.copy()
        c._cache = self._cache
        return c

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["horizon"] = self.horizon
        d["quantization"] = self.quantization
        d["controller"] = None if self.controller is None else self.controller.as_dict()
        d["controller_source"] = "each experiment's own (source/bag), else the config's"
        d["initial_state"] = (f"measured at t = {self.start_time} s: angles as measured, rates from a "
                              f"zero-phase {self.smoothing.velocity_cutoff:g} Hz smoothed derivative; controller "
                              f"filter states from re-running it over the measured record")
        return d

    def _weights(self, data: Any) -> tuple[float, float]:
        wt = self.w_theta if self.w_theta is not None else float(getattr(data, "w_theta", 1.0))
        wb = self.w_beta if self.w_beta is not None else float(getattr(data, "w_beta", 10.0))
        return wt, wb

    def windows(self, exp: Experiment) -> list[tuple[int, int]]:
        """Simulation windows ``[s, e)``: one from the start sample, or restarts every ``horizon``."""
        k0 = self._k0(exp)
        if self.horizon is None:
            return [(k0, exp.n)]
        return [(s, min(s + self.horizon, exp.n)) for s in range(k0, exp.n, self.horizon)]

    def controller_for(self, exp: Experiment) -> PDController:
        """The experiment's own controller, else the structure's; ConfigError if neither."""
        from ..io.csv_import import controller_of

        c = controller_of(exp)
        if c is None:
            c = self.controller
        if c is None:
            raise ConfigError(f"experiment {exp.name!r} carries no controller and none is configured: "
                              f"give the closed-loop protocol a controller (config 'controller:')")
        return c

    def _setup(self, exp: Experiment) -> dict[str, Any]:
        key = ("cl", id(exp))
        hit = self._cache.get(key)  # type: ignore[call-overload]
        if hit is not None and hit[0] is exp:
            return hit[1]
        for nm in ("target_theta", "target_alpha", "feedforward"):
            if nm not in exp.extras:
                raise ConfigError(f"experiment {exp.name!r} lacks the extra signal {nm!r} that the closed-loop "
                                  f"protocol needs (import the CSV with furuta-import-csv --format qube)")
        c = self.controller_for(exp)
        k0 = self._k0(exp)
        s = self._signals(exp)
        tt = np.ascontiguousarray(exp.extras["target_theta"], dtype=np.float64)
        ta = np.ascontiguousarray(exp.extras["target_alpha"], dtype=np.float64)
        ff = np.ascontiguousarray(exp.extras["feedforward"], dtype=np.float64)
        run = c.run(exp.theta, exp.beta - math.pi, ts=exp.ts, target_theta=tt, target_alpha=ta, feedforward=ff)
        g, cc = c.filter_coefficients(exp.ts)
        # filter states after sample k - 1, for a (re)start at any sample k >= 1
        filt_all = np.column_stack([np.r_[0.0, run.d_theta[:-1]], np.r_[0.0, (exp.theta - tt)[:-1]],
                                    np.r_[0.0, run.d_alpha[:-1]], np.r_[0.0, (exp.beta - math.pi - ta)[:-1]]])
        x0_all = np.column_stack([exp.theta, s.omega_v, exp.beta, s.beta_dot_v])
        gains = np.array([c.kp_theta, c.kd_theta, c.kp_alpha, c.kd_alpha, g, cc, c.u_max])
        out = {"k0": k0, "tt": tt, "ta": ta, "ff": ff, "filt": np.ascontiguousarray(filt_all[k0]), "gains": gains,
               "x0": np.ascontiguousarray(x0_all[k0]), "filt_all": filt_all, "x0_all": x0_all}
        self._cache[key] = (exp, out)  # type: ignore[index]
        return out

    def simulate(self, x: ArrayLike, exp: Experiment, x0: ArrayLike | None = None
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], bool]:
        """Closed-loop ``(theta, beta, plant_input, ok)``; measured values before the start sample.

        ``x0`` replaces the state ``(theta, omega, beta, beta_dot)`` at the start sample.
        """
        st = self._setup(exp)
        p = self.run_params(self.full_vector(x)[None], exp)[0]
        k0 = st["k0"]
        x0v = st["x0"] if x0 is None else np.asarray(x0, dtype=np.float64).ravel()
        n = exp.n
        th = np.empty(n)
        be = np.empty(n)
        ub = np.empty(n)
        th[:k0] = exp.theta[:k0]
        be[:k0] = exp.beta[:k0]
        ok = False
        if self._kr.valid(p, float(exp.ts)):
            G = st["gains"]
            ok = True
            for s, e in self.windows(exp):
                F = st["filt_all"][s]
                xs = x0v if s == k0 else st["x0_all"][s]
                ok &= bool(self._kr.closed_loop_sim(p, st["ff"][:e], st["tt"][:e], st["ta"][:e], exp.u[:e], float(xs[0]),
                                               float(xs[1]), float(xs[2]), float(xs[3]), s, G[0], G[1],
                                               G[2], G[3], G[4], G[5], F[0], F[1], F[2], F[3], G[6], float(exp.ts),
                                               th[:e], be[:e], ub[:e], self.quantization))
                if not ok:
                    th[s:] = be[s:] = ub[s:] = np.nan
                    break
        else:
            th[k0:] = be[k0:] = np.nan
            ub[:] = np.nan
        return th, be, ub, ok

    def cost(self, X: NDArray[np.float64], data: Any, x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Weighted squared errors of theta and beta from the start sample on, ``(n, E)``; inf if invalid."""
        exps = _experiments(data)
        P = self._expand(X, self.structure.names)
        wt, wb = self._weights(data)
        out = np.empty((P.shape[0], len(exps)))
        if x0 is not None or self.horizon is not None:
            X0 = None if x0 is None else np.asarray(x0, dtype=np.float64)
            Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
            for i in range(P.shape[0]):
                for e, exp in enumerate(exps):
                    th, be, _, ok = self.simulate(Xa[i], exp, None if X0 is None else X0[i, e])
                    k = _data_start(data, e, self._k0(exp))
                    out[i, e] = (wt * np.sum((th[k:] - exp.theta[k:]) ** 2) + wb * np.sum((be[k:] - exp.beta[k:]) ** 2)
                                 if ok else np.inf)
            return out
        for e, exp in enumerate(exps):
            st = self._setup(exp)
            n = exp.n
            k = _data_start(data, e, st["k0"])
            G, F = st["gains"], st["filt"]
            one = np.empty((P.shape[0], 1))
            self._kr.closed_loop_cost(self.run_params(P, exp), st["ff"][None], st["tt"][None], st["ta"][None], exp.u[None],
                                 exp.theta[None], exp.beta[None], np.array([n], dtype=np.int64), st["x0"][None],
                                 F[None], np.array([k], dtype=np.int64), G[None], float(exp.ts), wt, wb,
                                 one, self.quantization)
            if k != st["k0"]:  # counted samples start later than the simulation: recompute exactly
                for i in range(P.shape[0]):
                    if np.isfinite(one[i, 0]):
                        th, be, _, ok = self.simulate(np.asarray(X)[i], exp)
                        one[i, 0] = wt * np.sum((th[k:] - exp.theta[k:]) ** 2) + wb * np.sum((be[k:] - exp.beta[k:]) ** 2)
            out[:, e] = one[:, 0]
        return out

    def _residual_one(self, x: NDArray[np.float64], exp: Experiment, e: int, data: Any) -> NDArray[np.float64]:
        th, be, _, ok = self.simulate(x, exp)
        k = _data_start(data, e, self._k0(exp))
        wt, wb = self._weights(data)
        if not ok:
            return np.full(2 * (exp.n - k), _BAD_RESIDUAL)
        return np.concatenate([math.sqrt(wt) * (th[k:] - exp.theta[k:]), math.sqrt(wb) * (be[k:] - exp.beta[k:])])

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """Closed-loop prediction as a Trajectory (``u`` = the simulated plant input; rates by central
        differences of the predicted angles). ``memory`` is ignored (integer-order servo)."""
        th, be, ub, ok = self.simulate(x, exp, x0)
        k0 = self._k0(exp)
        ub[:k0] = exp.u[:k0]
        return Trajectory(exp.t, ub, th, np.gradient(th, exp.ts), be, np.gradient(be, exp.ts), float(exp.ts),
                          None, not ok)
