"""The closed loop over a structure of the GL scheme (:class:`GLClosedLoop`): the paper's model or an
:class:`~furuta_model.effects.EffectStructure` stepped with the logged PD controller in the loop.

``ClosedLoop(structure=s)`` returns one when ``s.scheme == "gl"``. Each sample the controller
(:class:`~furuta_model.controller.PDController`'s law and derivative filters, the arithmetic of
``_kernels_real.closed_loop_sim``) computes the voltage from the simulated angles, the references
``target_theta`` / ``target_alpha`` and the ``feedforward`` of the experiment's extras, clipped to
its ``u_max``; that voltage drives the GL step (``_kernels_ext.closed_loop_gl_sim`` over
:func:`~furuta_model._kernels_ext.step_ext` and the structure's whole extended vector, so every
effect and registered term acts) from the next sample on, as in the physical loop.

Start at ``start_time`` (sample ``k0``, and at every restart of ``horizon``): the angles as
measured, the rates the zero-phase smoothed derivatives (``Smoothing``), mapped to the model's
pre-sample state the free run's way (:func:`~furuta_model.initial_state.pre_sample_state`, with the
logged command ``u[k0 - 1]``); the controller's filter states from re-running it over the measured
record (as the physical loop). **The GL servo's memory starts empty at** ``k0``: the history before
the start is rest at the start velocity -- the free run's own convention for a record that begins
at ``k0`` (a record's first sample has no earlier voltages either), so with every gain 0 the closed
loop is the structure's free run of the record cut at ``k0``. The commands logged before ``k0``
enter only through the input chain (an input delay reaches back to them), not through the memory.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..controller import PDController
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..family import Structure
from ..hybrid import Trajectory, _memory_int
from ..initial_state import pre_sample_state
from ..metrics import DEFAULT_TRANSIENT
from ..params import DEFAULT_MEMORY
from .closed_loop import ClosedLoop
from .free_run import _OverStructure
from .physical import _Physical
from .signals import Smoothing, _check_int, _data_start, _experiments


class GLClosedLoop(_OverStructure):
    """Closed-loop output error of a GL-scheme structure (see the module docstring).

    Parameters
    ----------
    structure : Structure
        A member of the family with ``scheme == "gl"`` (:class:`~furuta_model.structure.PaperStructure`,
        :class:`~furuta_model.effects.EffectStructure`); its parameters are the protocol's.
    controller : PDController, optional
        For experiments that do not carry their own (as :class:`ClosedLoop`).
    start_time : float
        Time (s) the loop starts from the measured state; at least one sample after the record's start.
    memory : int or None
        GL memory M of the servo (default :data:`~furuta_model.params.DEFAULT_MEMORY`; None: full).
    smoothing, w_theta, w_beta, horizon, quantization
        As :class:`ClosedLoop`.

    Examples
    --------
    >>> from furuta_model.structure import PaperStructure
    >>> s = ClosedLoop(structure=PaperStructure())
    >>> type(s).__name__, s.param_names
    ('GLClosedLoop', ('alpha', 'a', 'b', 'gl', 'd', 'k'))
    """

    protocol = "closed-loop"
    first_sample_state: bool = False
    predicts: tuple[str, ...] = ("theta", "beta")

    def __init__(self, bounds: Mapping[str, Sequence[float]] | None = None, *, structure: Structure,
                 controller: PDController | None = None, start_time: float = DEFAULT_TRANSIENT,
                 memory: int | None = DEFAULT_MEMORY, smoothing: Smoothing | Mapping[str, Any] | None = None,
                 w_theta: float | None = None, w_beta: float | None = None, horizon: int | None = None,
                 quantization: float = 0.0, effects: Sequence[str] | None = None,
                 fixed: Mapping[str, float] | None = None, delay: float | None = None,
                 lead_in: Sequence[float] | None = None, lead_in_estimate: Sequence[str] = ()) -> None:
        if not isinstance(structure, Structure) or structure.scheme != "gl":
            raise InvalidInputError(f"GLClosedLoop takes a structure of the GL scheme, got {type(structure).__name__}")
        given = [k for k, v in (("bounds", bounds), ("effects", effects), ("fixed", fixed), ("delay", delay),
                                ("lead_in", lead_in)) if v is not None] + (["lead_in_estimate"] if lead_in_estimate else [])
        if given:
            raise InvalidInputError(f"ClosedLoop over a GL structure: {given} are not options here (the structure "
                                    f"holds its parameters and bounds; the lead-in estimates are the physical vector's)")
        if not (math.isfinite(start_time) and start_time > 0):
            raise InvalidInputError(f"start_time must be > 0 s (the loop needs a logged command before it), got {start_time}")
        if not (math.isfinite(quantization) and quantization >= 0):
            raise InvalidInputError(f"quantization must be >= 0 rad (0: off), got {quantization}")
        self.structure = structure
        self.param_names: tuple[str, ...] = tuple(structure.param_names)
        self.bounds: NDArray[np.float64] = np.array(structure.bounds, dtype=np.float64)
        self.controller = controller
        self.start_time = float(start_time)
        self.memory = memory
        self._m = _memory_int(memory)
        self.smoothing = smoothing if isinstance(smoothing, Smoothing) else Smoothing.from_mapping(smoothing)
        self.w_theta, self.w_beta = w_theta, w_beta
        self.quantization = float(quantization)
        self.horizon = None if horizon is None else _check_int(horizon, "horizon (samples)", 2)
        self.lead_in, self.lead_in_estimate = None, ()
        self.name = f"{structure.name}+closed-loop"
        if self.horizon is not None:
            self.name += f"(restart every {self.horizon})"
            self.protocol = f"closed-loop, restarted from the measurement every {self.horizon} samples"
        self._cache: dict[Any, Any] = {}

    # what the physical closed loop does the same way (they read only the attributes set above)
    windows = ClosedLoop.windows
    controller_for = ClosedLoop.controller_for
    _setup = ClosedLoop._setup
    _weights = ClosedLoop._weights
    _residual_one = ClosedLoop._residual_one
    _k0 = _Physical._k0
    _signals = _Physical._signals
    residuals = _Physical.residuals

    def with_horizon(self, horizon: int | None) -> "GLClosedLoop":
        """The same protocol with another restart horizon (None: one run from the start sample)."""
        c = GLClosedLoop(structure=self.structure, controller=self.controller, start_time=self.start_time,
                         memory=self.memory, smoothing=self.smoothing, w_theta=self.w_theta, w_beta=self.w_beta,
                         horizon=horizon, quantization=self.quantization)
        c.bounds = self.bounds.copy()
        c._cache = self._cache
        return c

    # -- the ModelStructure interface (to_dict, base_params, x_init: _OverStructure)
    def describe(self) -> dict[str, Any]:
        """What a result records about the structure and protocol."""
        return {"name": self.name, "protocol": self.protocol, "structure": self.structure.describe_structure(),
                "param_names": list(self.param_names),
                "bounds": {n: list(map(float, b)) for n, b in zip(self.param_names, self.bounds)},
                "memory": self.memory, "memory_start": "empty at the start sample (rest history at the start velocity)",
                "start_time": self.start_time, "horizon": self.horizon, "quantization": self.quantization,
                "smoothing": vars(self.smoothing) | {},
                "controller": None if self.controller is None else self.controller.as_dict(),
                "controller_source": "each experiment's own (source/bag), else the config's"}

    def simulate(self, x: ArrayLike, exp: Experiment, x0: ArrayLike | None = None
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], bool]:
        """Closed-loop ``(theta, beta, command, ok)``; measured values (and logged commands) before the
        start sample. ``x0`` replaces the measured state ``(theta, omega, beta, beta_dot)`` there."""
        st = self._setup(exp)
        p = np.ascontiguousarray(self.structure.expand(np.asarray(x, dtype=np.float64).ravel()))  # type: ignore[attr-defined]
        kx = self.structure._kx  # type: ignore[attr-defined]
        k0, n, ts = st["k0"], exp.n, float(exp.ts)
        th, be, ub = np.empty(n), np.empty(n), np.empty(n)
        th[:k0], be[:k0] = exp.theta[:k0], exp.beta[:k0]
        ub[:k0] = exp.u[:k0]
        if not kx.params_valid(p):
            th[k0:] = be[k0:] = ub[k0:] = np.nan
            return th, be, ub, False
        G = st["gains"]
        ok = True
        for s, e in self.windows(exp):
            F = st["filt_all"][s]
            if s != k0:
                xs = st["x0_all"][s]
            else:
                xs = st["x0"] if x0 is None else np.asarray(x0, dtype=np.float64).ravel()
            xm = pre_sample_state(p[0], p[1], p[2], xs, float(exp.u[s - 1]), ts)
            ub[:s] = exp.u[:s]  # the commands before a (re)start are the logged ones
            seg = np.ascontiguousarray(ub[:e])
            ok = bool(kx.closed_loop_gl_sim(p, st["ff"][:e], st["tt"][:e], st["ta"][:e], seg, s, self._m,
                                            xm[0], xm[1], xm[2], xm[3], G[0], G[1], G[2], G[3], G[4], G[5],
                                            F[0], F[1], F[2], F[3], G[6], ts, self.quantization, th[:e], be[:e]))
            ub[s:e] = seg[s:e]
            if not ok:
                th[s:] = be[s:] = ub[s:] = np.nan
                break
        ub[:k0] = exp.u[:k0]
        return th, be, ub, ok

    def cost(self, X: ArrayLike, data: Any, x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Weighted squared errors of theta and beta from the start sample on, ``(n, E)``; inf if invalid."""
        exps = _experiments(data)
        Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if Xa.ndim != 2 or Xa.shape[1] != len(self.param_names):
            raise InvalidInputError(f"X must have shape (n, {len(self.param_names)}) in order {self.param_names}, "
                                    f"got {Xa.shape}")
        X0 = None if x0 is None else np.asarray(x0, dtype=np.float64)
        wt, wb = self._weights(data)
        out = np.empty((Xa.shape[0], len(exps)))
        for e, exp in enumerate(exps):
            k = _data_start(data, e, self._k0(exp))
            for i in range(Xa.shape[0]):
                th, be, _, ok = self.simulate(Xa[i], exp, None if X0 is None else X0[i, e])
                c = wt * np.sum((th[k:] - exp.theta[k:]) ** 2) + wb * np.sum((be[k:] - exp.beta[k:]) ** 2)
                out[i, e] = c if ok and math.isfinite(c) else np.inf
        return out

    def predict(self, x: NDArray[np.float64], exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = None) -> Trajectory:
        """Closed-loop prediction as a Trajectory (``u`` = the commands: logged before the start, the
        controller's from it on; rates by central differences of the predicted angles). ``memory`` is
        ignored (the protocol's own)."""
        th, be, ub, ok = self.simulate(x, exp, x0)
        return Trajectory(exp.t, ub, th, np.gradient(th, exp.ts), be, np.gradient(be, exp.ts), float(exp.ts),
                          None, not ok)

