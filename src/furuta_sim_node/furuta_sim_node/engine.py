"""Node-free logic of the simulator node: configuration checks, input conditioning, stepping, sensors.

The model: the paper's six parameters ``alpha .. k`` with ``memory`` (the defaults, Eq. 23), or any
identified model, ``model`` = a ``result.json`` (:func:`furuta_model.io.results.load_model`): the
paper's structure with its own parameters, M and Ts, the free-run structure with effects (its effects,
M and Ts), or the physical real-data structure with its
effects (open loop: the plant without the controller it was identified with, driven by the voltage).
Either way :class:`SimEngine` steps the core's plant of that model (:func:`furuta_model.plant.make_plant`,
the object the streaming predictor runs too), with what a plant in a ROS graph needs: a zero-order hold on the latest command, clamping to
``voltage_limit``, a ``command_timeout`` after which 0 V is applied, rejection of non-finite commands,
and optional sensor noise and encoder quantisation. The node only moves messages in and out.

Command handling (documented contract):

* a finite command is clamped to ``[-voltage_limit, voltage_limit]`` and held (ZOH);
* a NaN or infinite command is rejected: the last valid command stays in force, and the timeout
  clock is *not* refreshed, so a publisher that only sends garbage ends at 0 V after ``command_timeout``;
* no valid command for longer than ``command_timeout`` seconds of simulation time -> 0 V (before the
  first command, 0 V is applied);
* the applied voltage of each step is reported with the state, so a recording carries the exact input.

Sensors: ``noise_std`` (rad) adds Gaussian noise to the measured angles and ``encoder_counts`` (counts
per revolution, 0 = none) quantises them; rates are the model's. Both leave the simulated state alone.

Two ways to step, one model: :meth:`SimEngine.step` advances the plant's stepper one sample (closed
loop, real time); :meth:`SimEngine.step_block` takes a block of commands known ahead (open loop) and
computes its samples with the plant's compiled ``simulate`` on every applied voltage since the reset,
so a replayed open-loop experiment is bit for bit the offline simulation, velocities included (the
paper's Stepper's memory sum rounds differently, by about 1e-16; the physical stepper is exact). The
per-block cost is one compiled run over the history (under 1 ms for 30 s at 500 Hz).

The initial state ``theta0 .. beta_dot0`` is the model's own start: for the paper's model the state
before sample 0 (:mod:`furuta_model.initial_state`), for the physical structure the state at sample 0
(its input acts from one sample to the next; 0 V before the start). The default, all zero, is at
rest hanging down for both.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

# light at import (numpy and the parameters): the compiled plant is imported by SimEngine, so a
# supervisor checks a configuration (SimConfig without a model file) without loading numba
from furuta_model import PAPER_PARAMS, FurutaParams, InvalidInputError
from furuta_model.errors import FurutaError
from furuta_model.params import DEFAULT_MEMORY, PARAM_NAMES, check_physical, parse_memory

MODES = ("realtime", "lockstep")


@dataclass(frozen=True)
class SimConfig:
    """Every parameter of the simulator node, in SI units, validated by :meth:`validated`."""

    alpha: float = PAPER_PARAMS.alpha
    a: float = PAPER_PARAMS.a
    b: float = PAPER_PARAMS.b
    gl: float = PAPER_PARAMS.gl
    d: float = PAPER_PARAMS.d
    k: float = PAPER_PARAMS.k
    #: GL memory M in samples, or "full" / 0 (furuta_model.params.parse_memory)
    memory: int | str = DEFAULT_MEMORY
    #: a result.json (or its directory) of any identified model; "" = the paper's model alpha .. memory
    model: str = ""
    theta0: float = 0.0
    omega0: float = 0.0
    beta0: float = 0.0
    beta_dot0: float = 0.0
    voltage_limit: float = 10.0
    command_timeout: float = 0.5
    noise_std: float = 0.0
    encoder_counts: int = 0
    seed: int = 0
    rate_hz: float = 500.0
    mode: str = "realtime"

    @property
    def ts(self) -> float:
        """Sample period in s."""
        return 1.0 / self.rate_hz

    @property
    def params(self) -> FurutaParams:
        return FurutaParams(**{n: getattr(self, n) for n in PARAM_NAMES})

    @property
    def memory_samples(self) -> int | None:
        """The GL memory as the core takes it (None: full memory)."""
        return parse_memory(self.memory)

    def identified_model(self) -> Any:
        """The :class:`~furuta_model.io.results.IdentifiedModel` simulated: the ``model`` file's, or
        the paper's with ``alpha .. k``, ``memory`` and Ts = 1 / ``rate_hz``."""
        from furuta_model.io.results import IdentifiedModel, load_model

        if not self.model:
            return IdentifiedModel.paper(self.params, ts=self.ts, memory=self.memory_samples)
        try:
            return load_model(self.model)
        except FurutaError as e:
            raise InvalidInputError(f"model: {e}") from None

    @property
    def x0(self) -> tuple[float, float, float, float]:
        return (self.theta0, self.omega0, self.beta0, self.beta_dot0)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]) -> "SimConfig":
        """Build and validate from ``{name: value}`` (unknown names are an error)."""
        names = {f.name for f in fields(cls)}
        unknown = set(m) - names
        if unknown:
            raise InvalidInputError(f"unknown simulator parameters {sorted(unknown)}; known: {sorted(names)}")
        return replace(cls(), **dict(m)).validated()

    def validated(self) -> "SimConfig":
        """Return self if every value is valid, else raise :class:`InvalidInputError` naming it."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "mode":
                if v not in MODES:
                    raise InvalidInputError(f"mode must be one of {MODES}, got {v!r}")
                continue
            if f.name == "model":
                if not isinstance(v, str):
                    raise InvalidInputError(f"model must be the path of a result.json ('' for none), got {v!r}")
                continue
            if f.name == "memory":
                parse_memory(v)  # an integer >= 1, or full memory ("full", 0)
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise InvalidInputError(f"{f.name} must be a number, got {v!r}")
            if not math.isfinite(float(v)):
                raise InvalidInputError(f"{f.name} must be finite, got {v!r}")
        try:
            check_physical(self.params.to_array())
        except InvalidInputError as e:
            raise InvalidInputError(str(e).replace("params.", "parameter ")) from None
        if not self.voltage_limit > 0:
            raise InvalidInputError(f"voltage_limit must be > 0 V, got {self.voltage_limit}")
        if not self.command_timeout > 0:
            raise InvalidInputError(f"command_timeout must be > 0 s, got {self.command_timeout}")
        if not self.noise_std >= 0:
            raise InvalidInputError(f"noise_std must be >= 0 rad, got {self.noise_std}")
        if int(self.encoder_counts) != self.encoder_counts or self.encoder_counts < 0:
            raise InvalidInputError(f"encoder_counts must be an integer >= 0 (0 = no quantisation), "
                                    f"got {self.encoder_counts!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise InvalidInputError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not 1.0 <= self.rate_hz <= 20000.0:
            raise InvalidInputError(f"rate_hz must lie in [1, 20000] Hz, got {self.rate_hz}")
        if self.model:
            m = self.identified_model()
            if abs(m.ts * self.rate_hz - 1.0) > 1e-9:
                raise InvalidInputError(f"model {self.model} was identified at Ts = {m.ts:g} s ({1.0 / m.ts:g} Hz): "
                                        f"its parameters only hold at that rate; set rate_hz:={1.0 / m.ts:g} "
                                        f"(got {self.rate_hz:g})")
            from furuta_model.plant import make_plant

            try:
                make_plant(m)
            except FurutaError as e:
                raise InvalidInputError(f"model {self.model}: {e}") from None
        return self


def params_file() -> Path:
    """The simulator's parameter file ``config/sim.yaml`` (installed under ``share/furuta_sim_node``
    of a prefix on ``AMENT_PREFIX_PATH``, else the source tree's)."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        p = Path(prefix) / "share" / "furuta_sim_node" / "config" / "sim.yaml"
        if prefix and p.is_file():
            return p
    return Path(__file__).resolve().parents[1] / "config" / "sim.yaml"


def read_params_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The simulator's parameters in a ``/**: ros__parameters:`` file (or ``furuta_sim:``), checked
    by :meth:`SimConfig.from_mapping`."""
    import yaml

    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InvalidInputError(f"simulator parameter file {str(p)!r}: cannot read it ({e})") from None
    sections = [v for k, v in (d or {}).items() if k in ("/**", "**", "furuta_sim", "/furuta_sim")] if isinstance(d, dict) else []
    if not sections or not isinstance(sections[0], dict) or not isinstance(sections[0].get("ros__parameters"), dict):
        raise InvalidInputError(f"simulator parameter file {str(p)!r} is not in the '/**: ros__parameters:' form")
    params = dict(sections[0]["ros__parameters"])
    try:
        SimConfig.from_mapping(params)
    except InvalidInputError as e:
        raise InvalidInputError(f"simulator parameter file {str(p)!r}: {e}") from None
    return params


class StepOutput(NamedTuple):
    """One simulated sample: what the node publishes (a NamedTuple: a frozen dataclass cost more
    than the model step itself, at 500 samples a block)."""

    k: int
    t: float                 #: simulation time of the sample, s
    theta: float             #: measured arm angle, rad (noise/quantisation applied)
    beta: float              #: measured pendulum angle from downward, rad
    omega: float             #: arm rate, rad/s
    beta_dot: float          #: pendulum rate, rad/s
    u: float                 #: voltage actually applied at this sample, V


class SimEngine:
    """The simulated plant behind the node; see the module docstring for the command contract.

    Parameters
    ----------
    config : SimConfig
    """

    def __init__(self, config: SimConfig) -> None:
        self.config = config.validated()
        self._ts = self.config.ts
        self._set_model(self.config)
        self.reset()

    def _set_model(self, config: SimConfig) -> None:
        from furuta_model.plant import make_plant

        #: the identified model simulated and its plant (the core object the predictor runs too)
        self.model = config.identified_model()
        self.plant = make_plant(self.model)

    def reset(self) -> None:
        """Back to the initial state, simulation time 0, no command (0 V), sensor rng re-seeded."""
        c = self.config
        self._stepper = self.plant.stepper(c.x0)
        self._rng = np.random.default_rng(int(c.seed))
        self._cmd = 0.0
        self._cmd_t: float | None = None
        self._last_state = c.x0
        self.k = 0
        self.timed_out = False
        self._x0 = c.x0
        self._u_hist: list[float] = []   # applied voltages since the reset
        # blocks may use simulate: lockstep (real time never gets blocks, and would grow the history
        # without bound) and the model is still the reset's (no live change)
        self._compiled_ok = c.mode == "lockstep"
        self._stepper_synced = True      # the Stepper has consumed every sample since the reset

    @property
    def t(self) -> float:
        """Simulation time of the next sample, s."""
        return self.k * self._ts

    def reconfigure(self, config: SimConfig) -> None:
        """Apply a new configuration live.

        Model parameters or memory (the paper's model): the model restarts its fractional history
        from the current state (time and command continue). Initial-state values take effect at the
        next :meth:`reset`. With a ``model`` file the model is the file's: a change of ``model`` or of
        ``alpha .. k``, ``memory`` is refused (:class:`InvalidInputError`).
        """
        config = config.validated()
        old = self.config
        changed = [n for n in PARAM_NAMES if getattr(old, n) != getattr(config, n)]
        changed += ["memory"] if old.memory_samples != config.memory_samples else []
        if config.model != old.model:
            raise InvalidInputError("model is read-only once the simulator runs (start it with the file)")
        if old.model and changed:
            raise InvalidInputError(f"{', '.join(changed)}: the model is {old.model}'s (model:=...); the paper's "
                                    "parameters and memory are not used")
        self.config = config
        self._ts = config.ts
        if changed:
            self._sync_stepper()  # the old model's state at the current sample
            self._compiled_ok = False
            k = self._stepper.k
            # theta, omega of the last sample; the pendulum of the next, which the old model's last
            # step has computed (Eq. 10-11 with the old parameters)
            th, w = self._last_state[0], self._last_state[1]
            x = (th, w, *self._stepper.pendulum_ahead())
            from furuta_model.hybrid import Stepper

            self._set_model(config)
            self._stepper = Stepper(config.params, ts=config.ts, memory=config.memory_samples, x0=x)
            self._stepper.k = k  # theta then integrates from theta[k-1] on the next step
        if old.seed != config.seed:
            self._rng = np.random.default_rng(int(config.seed))

    def command(self, u: float) -> tuple[bool, str | None]:
        """Take a new command (V) at the current simulation time.

        Returns
        -------
        accepted : bool
            False if the command was rejected (non-finite).
        warning : str or None
            Why it was rejected or clamped (the node logs it, throttled).
        """
        try:
            u = float(u)
        except (TypeError, ValueError):
            return False, f"rejected voltage command {u!r}: not a number; keeping {self._cmd:g} V"
        if not math.isfinite(u):
            return False, f"rejected non-finite voltage command {u}; keeping {self._cmd:g} V"
        lim = self.config.voltage_limit
        warning = None
        if abs(u) > lim:
            warning = f"voltage command {u:g} V clamped to +/-{lim:g} V (voltage_limit)"
            u = math.copysign(lim, u)
        self._cmd = u
        self._cmd_t = self.t
        self.timed_out = False
        return True, warning

    def applied_voltage(self) -> tuple[float, str | None]:
        """Voltage the next step will apply, and a warning the first time the command times out."""
        c = self.config
        if self._cmd_t is None:
            return 0.0, None
        if self.t - self._cmd_t > c.command_timeout + 1e-12:
            if not self.timed_out:
                self.timed_out = True
                return 0.0, (f"no valid /furuta/voltage command for {self.t - self._cmd_t:.3f} s "
                             f"(> command_timeout {c.command_timeout:g} s): applying 0 V")
            return 0.0, None
        return self._cmd, None

    def _measure(self, th: float, be: float) -> tuple[float, float]:
        c = self.config
        if c.noise_std > 0:
            th += c.noise_std * self._rng.standard_normal()
            be += c.noise_std * self._rng.standard_normal()
        if c.encoder_counts > 0:
            q = 2.0 * math.pi / c.encoder_counts
            th = q * round(th / q)
            be = q * round(be / q)
        return th, be

    def _sync_stepper(self) -> None:
        """After blocks: replay their applied voltages into a fresh stepper, so single steps continue."""
        if self._stepper_synced:
            return
        self._stepper = self.plant.stepper(self._x0)
        for u in self._u_hist:
            self._stepper.step(u)
        self._stepper_synced = True

    def step(self) -> tuple[StepOutput, str | None]:
        """Advance one sample with the applied voltage; return the measured sample and any warning."""
        self._sync_stepper()
        u, warning = self.applied_voltage()
        t = self.k * self._ts
        th, w, be, bd = state = self._stepper.step(u)
        self._last_state = state
        if self._compiled_ok:
            self._u_hist.append(u)
        mth, mbe = self._measure(th, be)
        out = StepOutput(self.k, t, mth, mbe, w, bd, u)
        self.k += 1
        return out, warning

    def step_block(self, commands: Any) -> tuple[list[StepOutput], list[str]]:
        """Take one command per sample and step them all; return the samples and the warnings.

        The same contract as :meth:`command` then :meth:`step` for each (clamping, NaN rejection,
        timeout, sensors), with the states from the plant's compiled ``simulate`` over every applied
        voltage since the reset (see the module docstring). After a live model change the block is
        stepped by the stepper instead (the compiled run starts from the reset's state).
        """
        warnings: list[str] = []
        if not self._compiled_ok:
            outs = []
            for u in commands:
                _, w1 = self.command(u)
                out, w2 = self.step()
                outs.append(out)
                warnings += [w for w in (w1, w2) if w]
            return outs, warnings
        k0 = self.k
        applied: list[float] = []
        for u in commands:
            _, w1 = self.command(u)
            a, w2 = self.applied_voltage()
            applied.append(a)
            self.k += 1
            warnings += [w for w in (w1, w2) if w]
        self._u_hist += applied
        self._stepper_synced = False
        n = len(self._u_hist)
        tr = self.plant.simulate(np.asarray(self._u_hist, dtype=np.float64), self._x0)
        th, om, be, bd = (x[k0:n].tolist() for x in (tr.theta, tr.omega, tr.beta, tr.beta_dot))
        ts = self._ts
        outs = []
        for i, a in enumerate(applied):
            mth, mbe = self._measure(th[i], be[i])
            outs.append(StepOutput(k0 + i, (k0 + i) * ts, mth, mbe, om[i], bd[i], a))
        if applied:
            self._last_state = (th[-1], om[-1], be[-1], bd[-1])
        return outs, warnings
