"""The plant of any identified model: one object that the simulator node steps, the offline checks
simulate and the streaming predictors run over their windows.

:func:`make_plant` turns an :class:`~furuta_model.io.results.IdentifiedModel` (any ``result.json``,
:func:`~furuta_model.io.results.load_model`), a :class:`~furuta_model.params.FurutaParams` or a mapping
of the paper's six into

* :class:`PaperPlant`, the paper's fractional servo and pendulum (:mod:`furuta_model.hybrid`: the
  compiled :func:`~furuta_model.hybrid.simulate` and the :class:`~furuta_model.hybrid.Stepper`), with
  the model's GL memory M and sample period Ts;
* :class:`EffectPlant`, the free-run structure with effects (:class:`furuta_model.effects.EffectStructure`,
  the result of ``identify`` over it or of ``furuta-discover``: the augmented kernels of
  :mod:`furuta_model._kernels_ext`, with its memory M and Ts);
* :class:`PhysicalPlant`, the physical real-data structure (its effects, integer-order servo, input
  delay; :func:`furuta_model._kernels_real.open_loop_sim` and, with a controller in the loop,
  :func:`~furuta_model._kernels_real.closed_loop_sim`: one step function behind both).

Every plant has the same three views of one model:

* ``simulate(u, x0)``: the open-loop run over a whole input sequence (a :class:`~furuta_model.hybrid.Trajectory`);
* ``stepper(x0)``: the same run one sample at a time, ``step(u[k])`` returning the state at sample k,
  bit for bit the samples of ``simulate``;
* ``run(history, a, x0, steps)``: a window of a measured stream (the predictors, :mod:`furuta_model.streaming`).

Time conventions differ with the structure, as the models were identified: the paper's servo is
backward Euler, so ``u[k]`` already acts at sample k and ``x0`` is the state *before* sample 0
(:mod:`furuta_model.initial_state`); the physical structure's input acts from sample k to k + 1
(through its delay; 0 V before the record), so ``x0`` is the state *at* sample 0 and ``u[k]`` shows
from sample k + 1 on. Either way N inputs give N samples and ``step(u[k])`` returns sample k.
"""
from __future__ import annotations

import math
from typing import Any, Protocol, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InvalidInputError
from . import _kernels
from .hybrid import (DEFAULT_MEMORY, DEFAULT_TS, State, Stepper, Trajectory, _check_ts, _check_u, _check_x0,
                     _memory_int)
from .params import FurutaParams, as_params, check_physical

__all__ = ["Plant", "PaperPlant", "EffectPlant", "EffectStepper", "PhysicalPlant", "PhysicalStepper", "make_plant"]

_MAX_DELAY_PAD = 2  # samples of input history kept before a window beyond the model's delay
_REST: State = (0.0, 0.0, 0.0, 0.0)


class Plant(Protocol):
    """What every plant offers (see the module docstring)."""

    ts: float
    structure: str

    def simulate(self, u: ArrayLike, x0: Sequence[float] = _REST) -> Trajectory: ...

    def stepper(self, x0: Sequence[float] = _REST) -> Any: ...


class PaperPlant:
    """The paper's six-parameter model (:mod:`furuta_model.hybrid`) with its memory M and period Ts."""

    structure = "paper"
    delay_samples = 0
    controlled = False

    def __init__(self, params: FurutaParams, ts: float, memory: int | None) -> None:
        self.params, self.ts, self.memory = params, _check_ts(ts), memory
        self._m = _memory_int(memory)  # as the kernel takes it (0: full memory)
        self._kernel_args: tuple[float, ...] | None = None  # the six, once checked (run)

    def simulate(self, u: ArrayLike, x0: Sequence[float] = _REST) -> Trajectory:
        """The compiled :func:`~furuta_model.hybrid.simulate` of ``u`` from the pre-sample state ``x0``.

        A run shorter than M is padded with (causally irrelevant) zeros to M samples and cut back, so
        its samples are bit for bit those of any longer run with the same start (the compiled filter's
        order follows the run's length)."""
        from .hybrid import simulate

        uu = _check_u(u)
        n = uu.size
        m = self.memory or 0
        if n < m:
            uu = np.concatenate([uu, np.zeros(m - n)])
        tr = simulate(self.params, uu, ts=self.ts, memory=self.memory, x0=x0)
        if n < m:
            tr = Trajectory(tr.t[:n], tr.u[:n], tr.theta[:n], tr.omega[:n], tr.beta[:n], tr.beta_dot[:n], tr.ts,
                            tr.memory, bool(tr.diverged and not np.all(np.isfinite(tr.theta[:n]))))
        return tr

    def stepper(self, x0: Sequence[float] = _REST) -> Stepper:
        """A :class:`~furuta_model.hybrid.Stepper` from the pre-sample state ``x0``."""
        return Stepper(self.params, ts=self.ts, memory=self.memory, x0=x0)

    def run(self, h: Any, a: int, x0: NDArray[np.float64], steps: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Angles at samples ``a .. a + steps`` from state ``x0`` at ``a``, driven by the held inputs.

        The compiled kernel of :func:`~furuta_model.hybrid.simulate` called directly, bit for bit its
        samples: the parameters are checked once (on the first run, raising as ``simulate`` would), the
        held inputs were checked finite as they arrived, and a predictor calls this three times a sample
        (``simulate``'s own checks and its Trajectory cost 0.1 ms a call beside the kernel's 0.01 ms)."""
        args = self._kernel_args
        if args is None:
            p = self.params
            check_physical(p.to_array())
            args = self._kernel_args = (p.alpha, p.a, p.b, p.gl, p.d, p.k)
        th0, w0, b0, bd0 = x0.tolist() if isinstance(x0, np.ndarray) else (float(v) for v in x0)
        if not (math.isfinite(th0) and math.isfinite(w0) and math.isfinite(b0) and math.isfinite(bd0)):
            raise InvalidInputError(f"x0 must be 4 finite numbers (theta0, omega0, beta0, beta_dot0), got {x0!r}")
        u = h.window("u", a, a + steps + 1)
        n = u.size
        theta, omega, beta, betad = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        ok = _kernels.simulate_into(*args, u, n, self.ts, self._m, th0, w0, b0, bd0, theta, omega, beta, betad)
        return theta, beta, bool(ok)

    def describe(self) -> str:
        return f"paper model {self.params} (M = {self.memory if self.memory is not None else 'full'}, Ts = {self.ts:g} s)"


class EffectStepper:
    """:class:`EffectPlant`'s run one sample at a time: ``step(u[k])`` consumes the commanded input of
    sample k and returns the state at sample k, from :func:`furuta_model._kernels_ext.stepper_advance`
    (the augmented free run's step, set up and re-synchronised as its whole-run loop does), so the
    samples are :meth:`EffectPlant.simulate`'s to rounding (the compiler orders the servo's sums in
    the loop otherwise than in one call a sample: within 1e-12 rad, ``tests/furuta_model/test_plant.py``).
    The input delay reads the latest commanded inputs (u[0] before the record, as the whole run does).
    Full memory (``memory`` None): the taps double when the samples since the reset reach them and the
    run is replayed, as :class:`~furuta_model.hybrid.Stepper` does."""

    _FULL_TAPS = 1024

    def __init__(self, p: NDArray[np.float64], ts: float, memory: int | None,
                 x0: Sequence[float] = _REST, kernels: Any = None) -> None:
        from . import _kernels_ext

        kx = self._kx = _kernels_ext if kernels is None else kernels  # runtime_kernels' for registered terms
        self.p, self.ts, self.memory = p, ts, memory
        self._nwin = int(math.floor(p[kx.I_DELAY] / ts)) + 2  # u[k - i_del - 1 .. k]
        self.reset(x0)

    def reset(self, x0: Sequence[float] = _REST) -> None:
        """Back to the pre-sample state ``x0`` (measured units), rest history, sample index 0."""
        self._x0 = _check_x0(x0)
        self.k = 0
        self._u: list[float] | None = None if self.memory is not None else []
        self._setup(max(self.memory, 1) if self.memory is not None else self._FULL_TAPS)

    def _setup(self, m: int) -> None:
        kx = self._kx
        self._s = np.empty(kx._S_LEN)
        self._c = np.empty(kx._C_LEN)
        self._q = kx.stepper_setup(self.p, self.ts, m, *self._x0, self._s, self._c)
        self._z = np.zeros(m)
        self._win: NDArray[np.float64] | None = None

    def _advance(self, u: float) -> State:
        win = self._win
        if win is None:  # the inputs before the record are u[0]
            win = self._win = np.full(self._nwin, u)
        else:
            win[:-1] = win[1:]
            win[-1] = u
        return self._kx.stepper_advance(self.p, self.ts, self._s, self._c, self._z, self._q, win)  # type: ignore[no-any-return]

    def step(self, u: float) -> State:
        """Consume ``u[k]`` (V); return the state at sample k (beta in measured units)."""
        u = float(u)
        if not math.isfinite(u):
            raise InvalidInputError(f"u must be finite, got {u}")
        if self._u is not None:
            if len(self._u) >= self._z.size:  # full memory: double the taps, replay the run since the reset
                self._setup(2 * self._z.size)
                for v in self._u:
                    self._advance(v)
            self._u.append(u)
        out = self._advance(u)
        self.k += 1
        return out


class EffectPlant:
    """The free-run structure with effects (:class:`furuta_model.effects.EffectStructure`): the
    paper's GL servo and pendulum plus effect terms, from one extended parameter vector
    (:func:`furuta_model.effects.full_vector`), with the model's memory M and period Ts.

    ``simulate`` is :func:`furuta_model.effects.simulate_full` (bit for bit
    :func:`~furuta_model.effects.simulate_with_effects` of the same model); time conventions as the
    paper's model (backward Euler: ``x0`` is the state before sample 0, its beta in measured units,
    ``beta_sensor_offset`` included)."""

    structure = "effects"
    controlled = False

    def __init__(self, p: NDArray[np.float64], ts: float, memory: int | None, effects: Sequence[str] = ()) -> None:
        from . import _kernels_ext as kx
        from .effects import N_FULL, _kernels_of, check_effect_params, width

        self.p = np.ascontiguousarray(p, dtype=np.float64)
        if self.p.shape not in ((N_FULL,), (width(),)):
            raise InvalidInputError(f"an effect model's extended vector has {width()} entries, got {self.p.shape}")
        self._kx = _kernels_of(self.p)  # _kernels_ext, or runtime_kernels' with the registered terms
        check_effect_params(self.p)
        self.ts, self.memory, self.effects = _check_ts(ts), memory, tuple(effects)
        self._m = _memory_int(memory)
        #: the input chain (delay, offset, saturation, dead zone) on: a window's input is shaped from the
        #: held inputs before it (the delay's history), then run with the chain off
        self._input_on = bool(self.p[kx.I_DELAY] != 0.0 or self.p[kx.I_DEAD_ZONE] != 0.0
                              or self.p[kx.I_U_OFF] != 0.0 or self.p[kx.I_U_SAT] < np.inf)
        self.delay_samples = int(math.floor(self.p[kx.I_DELAY] / self.ts)) + 2 if self.p[kx.I_DELAY] > 0 else 0
        self._p_shaped = self.p.copy()
        self._p_shaped[[kx.I_DELAY, kx.I_DEAD_ZONE, kx.I_U_OFF]] = 0.0
        self._p_shaped[kx.I_U_SAT] = np.inf

    def simulate(self, u: ArrayLike, x0: Sequence[float] = _REST) -> Trajectory:
        """:func:`~furuta_model.effects.simulate_full` of ``u`` from the pre-sample state ``x0``; a run
        shorter than M padded and cut back as :meth:`PaperPlant.simulate` does."""
        from .effects import simulate_full

        uu = _check_u(u)
        n = uu.size
        m = self.memory or 0
        if n < m:
            uu = np.concatenate([uu, np.zeros(m - n)])
        tr = simulate_full(self.p, uu, ts=self.ts, memory=self.memory, x0=x0)
        if n < m:
            tr = Trajectory(tr.t[:n], tr.u[:n], tr.theta[:n], tr.omega[:n], tr.beta[:n], tr.beta_dot[:n], tr.ts,
                            tr.memory, bool(tr.diverged and not np.all(np.isfinite(tr.theta[:n]))))
        return tr

    def stepper(self, x0: Sequence[float] = _REST) -> EffectStepper:
        """:class:`EffectStepper` from the pre-sample state ``x0``."""
        return EffectStepper(self.p, self.ts, self.memory, x0, self._kx)

    def run(self, h: Any, a: int, x0: NDArray[np.float64], steps: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Angles at samples ``a .. a + steps`` (beta measured) from state ``x0`` at ``a``, driven by the
        held inputs (a delay reads the held ones before ``a``; before the first held one, u of the
        first, the kernel's convention)."""
        th0, w0, b0, bd0 = x0.tolist() if isinstance(x0, np.ndarray) else (float(v) for v in x0)
        if not (math.isfinite(th0) and math.isfinite(w0) and math.isfinite(b0) and math.isfinite(bd0)):
            raise InvalidInputError(f"x0 must be 4 finite numbers (theta0, omega0, beta0, beta_dot0), got {x0!r}")
        p = self.p
        if self._input_on:
            # the delay's history: held inputs before a, from the first held one (the kernel's convention
            # before a record); a window reaching before the history keeps the 0 V the paper's plant pads
            i0 = a - self.delay_samples if a - self.delay_samples >= 0 else min(a, 0)
            raw = np.ascontiguousarray(h.window("u", i0, a + steps + 1))
            shaped = np.empty(raw.size)
            self._kx.input_chain(p, raw, self.ts, shaped)
            u, p = shaped[a - i0:], self._p_shaped
        else:
            u = np.ascontiguousarray(h.window("u", a, a + steps + 1))
        n = u.size
        theta, omega, beta, betad = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        ok = self._kx.simulate_ext_into(p, u, n, self.ts, self._m, th0, w0, b0, bd0, theta, omega, beta, betad)
        return theta, beta, bool(ok)

    def describe(self) -> str:
        return (f"free-run model with {len(self.effects)} effects ({', '.join(self.effects) or 'none'}; "
                f"M = {self.memory if self.memory is not None else 'full'}, Ts = {self.ts:g} s)")


class PhysicalStepper:
    """:class:`PhysicalPlant`'s open loop one sample at a time: ``step(u[k])`` returns the state at
    sample k and takes ``u[k]`` into the delay line, so the next call returns sample k + 1. The same
    compiled step as :meth:`PhysicalPlant.simulate`, over the delay line only: bit for bit its samples."""

    def __init__(self, p: NDArray[np.float64], ts: float, x0: Sequence[float] = _REST, kernels: Any = None) -> None:
        from . import _kernels_real as kr

        self._sim = (kr if kernels is None else kernels).open_loop_sim
        self.p, self.ts = p, ts
        dl = p[kr.I_DELAY] / ts
        self._m = int(math.floor(dl))
        # u[k - m - 1 .. k] (0 V before the record) and one unread slot: the kernel steps sample m + 1
        # (that is k) to m + 2 and stops
        self._n = self._m + 3
        self._out = [np.empty(self._n) for _ in range(4)]
        self.reset(x0)

    def reset(self, x0: Sequence[float] = _REST) -> None:
        """Back to state ``x0`` at sample 0, 0 V in the delay line."""
        self._x: State = _check_x0(x0)
        self._u = np.zeros(self._n)
        self.k = 0

    def step(self, u: float) -> State:
        """Consume ``u[k]`` (V); return the state at sample k (which ``u[k]`` does not touch yet)."""
        u = float(u)
        if not math.isfinite(u):
            raise InvalidInputError(f"u must be finite, got {u}")
        out = self._x
        buf = self._u
        buf[:-2] = buf[1:-1]
        buf[-2] = u
        th, om, be, bd = self._out
        k0 = self._n - 2
        self._sim(self.p, buf, out[0], out[1], out[2], out[3], k0, self.ts, th, om, be, bd)
        self._x = (float(th[-1]), float(om[-1]), float(be[-1]), float(bd[-1]))
        self.k += 1
        return out


class PhysicalPlant:
    """The physical structure: :func:`furuta_model._kernels_real.open_loop_sim` driven by the voltage,
    or, over a predictor's window with the run's ``controller`` in the loop,
    :func:`~furuta_model._kernels_real.closed_loop_sim` (the same step function)."""

    structure = "physical"

    def __init__(self, vector: NDArray[np.float64], ts: float, controller: Any = None, terms: Sequence[Any] = ()
                 ) -> None:
        from . import _kernels_real as kr

        if terms:  # registrations with a Physical.kernel, their parameters after PHYS_NAMES (IdentifiedModel.vector)
            from . import runtime_kernels

            kr = runtime_kernels.physical_kernels(tuple(terms))
        self._kr = kr
        #: The registrations whose terms it steps (their parameters after ``PHYS_NAMES`` in :attr:`p`).
        self.terms: tuple[Any, ...] = tuple(terms)
        self.p = np.ascontiguousarray(vector, dtype=np.float64)
        names = kr.PHYS_NAMES + tuple(s.param for s in terms)
        if self.p.shape != (len(names),) or not np.all(np.isfinite(self.p)):
            raise InvalidInputError(f"physical parameters must be {len(names)} finite numbers "
                                    f"({', '.join(names)})")
        ts = _check_ts(ts)
        if not kr.valid(self.p, ts):
            raise InvalidInputError("physical parameters are not simulable (a < 0, b > 0, gl > 0, delay within "
                                    f"{kr.MAX_DELAY_SAMPLES} samples, 1 - r_react k_acc > 0.05 needed)")
        self.ts = ts
        self.memory = None
        self.controller = controller
        self.controlled = controller is not None
        self.delay_samples = int(math.floor(self.p[kr.I_DELAY] / ts)) + _MAX_DELAY_PAD
        if self.controlled:
            g, c = controller.filter_coefficients(ts)
            self._gains = (controller.kp_theta, controller.kd_theta, controller.kp_alpha, controller.kd_alpha, g, c,
                           controller.u_max)
        else:
            self._gains = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1e300)

    def simulate(self, u: ArrayLike, x0: Sequence[float] = _REST) -> Trajectory:
        """The open-loop run of ``u`` from the state ``x0`` at sample 0 (``u[k]`` acts from k to k + 1)."""
        uu = _check_u(u)
        th0, w0, b0, bd0 = _check_x0(x0)
        n = uu.size
        th, om, be, bd = (np.empty(n) for _ in range(4))
        ok = self._kr.open_loop_sim(self.p, uu, th0, w0, b0, bd0, 0, self.ts, th, om, be, bd)
        return Trajectory(np.arange(n) * self.ts, uu, th, om, be, bd, self.ts, None, not ok)

    def stepper(self, x0: Sequence[float] = _REST) -> PhysicalStepper:
        """:class:`PhysicalStepper` from the state ``x0`` at sample 0."""
        return PhysicalStepper(self.p, self.ts, x0, self._kr)

    def run(self, h: Any, a: int, x0: NDArray[np.float64], steps: int,
            filt: tuple[float, float, float, float] | None = None, u_channel: str = "u",
            u_out: NDArray[np.float64] | None = None, p: NDArray[np.float64] | None = None
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Angles at samples ``a .. a + steps`` from ``x0`` at ``a``; inputs before ``a`` (the delay line)
        from the held channel ``u_channel``; ``u_out`` receives the plant inputs of ``a .. a + steps``;
        ``p``: a parameter vector to run instead of the model's own (a disturbance estimate added to it,
        :mod:`furuta_model.streaming`)."""
        D = self.delay_samples
        i0, i1 = a - D, a + steps + 1
        u = np.ascontiguousarray(h.window(u_channel, i0, i1))
        n = i1 - i0
        th, be, ub = np.empty(n), np.empty(n), np.empty(n)
        if self.controlled:
            ff = np.ascontiguousarray(h.window("ff", i0, i1))
            tt = np.ascontiguousarray(h.window("tt", i0, i1))
            ta = np.ascontiguousarray(h.window("ta", i0, i1))
            if filt is None:  # the filter states after sample a - 1, from the measured record
                j = max(a - 1, 0)
                filt = (h.a["y_th"][j], h.a["e_th"][j], h.a["y_al"][j], h.a["e_al"][j]) if a > 0 else (0.0,) * 4
        else:
            ff, tt, ta = u, u, u  # zero gains: the controller's output is the feed-forward, the applied voltage
            filt = (0.0, 0.0, 0.0, 0.0)
        ok = self.call(u, ff, tt, ta, x0, filt, th, be, ub, p)
        if u_out is not None:
            u_out[:] = ub[D:]
        return th[D:], be[D:], ok

    def call(self, u: NDArray[np.float64], ff: NDArray[np.float64], tt: NDArray[np.float64],
             ta: NDArray[np.float64], x0: Any, filt: Any, th: NDArray[np.float64], be: NDArray[np.float64],
             ub: NDArray[np.float64], p: NDArray[np.float64] | None = None) -> bool:
        """The kernel over arrays starting ``delay_samples`` before the start sample (the delay line),
        with the model's parameters or ``p`` (same layout, :data:`~furuta_model._kernels_real.PHYS_NAMES`)."""
        G = self._gains
        return bool(self._kr.closed_loop_sim(self.p if p is None else p, ff, tt, ta, u, float(x0[0]), float(x0[1]),
                                             float(x0[2]),
                                             float(x0[3]), self.delay_samples, G[0], G[1], G[2], G[3], G[4], G[5],
                                             float(filt[0]), float(filt[1]), float(filt[2]), float(filt[3]), G[6],
                                             self.ts, th, be, ub, 0.0))

    def describe(self) -> str:
        return f"physical model (Ts = {self.ts:g} s)"


def make_plant(model: Any, *, ts: float | None = None, controller: Any = None,
               memory: int | None = DEFAULT_MEMORY) -> PaperPlant | EffectPlant | PhysicalPlant:
    """The plant of an :class:`~furuta_model.io.results.IdentifiedModel`, a FurutaParams or a mapping
    of the paper's six.

    Parameters
    ----------
    model : IdentifiedModel, FurutaParams or mapping
        An identified model brings its own Ts and (paper) memory M.
    ts : float, optional
        Sample period in s; default the model's (an IdentifiedModel) or the project's default.
    controller : PDController, optional
        Closes the loop over a predictor's window (physical structure only).
    memory : int or None
        GL memory of a FurutaParams or mapping (an IdentifiedModel's own is used otherwise).

    Examples
    --------
    >>> from furuta_model import PAPER_PARAMS
    >>> plant = make_plant(PAPER_PARAMS)
    >>> s = plant.stepper()
    >>> bool(s.step(1.0) == tuple(float(v[0]) for v in plant.simulate([1.0]).state().T))
    True
    """
    from .io.results import IdentifiedModel

    if isinstance(model, IdentifiedModel):
        tsv = float(ts if ts is not None else model.ts)
        if model.structure == "physical":
            return PhysicalPlant(model.vector(), tsv, controller, model.physical_terms())
        if controller is not None:
            raise InvalidInputError(f"a controller in the loop needs the physical structure; the {model.structure} "
                                    "model is driven by the voltage")
        if model.structure == "effects":
            return EffectPlant(model.effect_vector(), tsv, model.memory, model.effects)
        return PaperPlant(model.paper_params(), tsv, model.memory)
    if controller is not None:
        raise InvalidInputError("a controller in the loop needs the physical structure (a result.json of it)")
    p = as_params(model)
    check_physical(p.to_array())
    return PaperPlant(p, float(ts if ts is not None else DEFAULT_TS), memory)
