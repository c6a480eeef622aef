"""ROS 2 experiment driver ``furuta_excite``: publishes ``/furuta/voltage`` from an excitation, then exits 0.

Kinds (parameter ``kind``): ``multisine``, ``chirp``, ``prbs``, ``step`` (open loop, from
:func:`furuta_model.excitation.make_excitation`, the same signals the offline generator uses) and
``swingup`` (closed loop: :class:`furuta_model.excitation.EnergyPump` on the latest ``/joint_states``)
and ``sequence`` (replay the volts in ``signal_file``, ``.npy`` or one-column text; ``duration`` is
then the file's length; ``signal_files``: several such files, one experiment each, in turn, with
the simulator reset through ``reset_service`` (std_srvs/Trigger) before every one after the first,
so one graph records several experiments).

Two pacing modes:

* ``lockstep: false``: a wall-clock timer at ``rate_hz`` publishes sample i at tick i; a final 0 V is
  sent at the end (``final_zero``) so a real-time simulator does not hold the last voltage;
* ``lockstep: true`` (with the simulator in lockstep mode): voltage k+1 is sent only after JointState k
  arrived, so nothing queues or reorders and the run is deterministic and faster than real time
  (``window`` > 1, open loop only: up to ``window`` voltages in flight ahead of the JointStates, which
  the simulator still takes one step each, in order: the same run, without the round-trip wait). For
  ``swingup`` voltage k+1 is computed from JointState k; voltage 0 from ``initial_state`` (the state the
  simulator starts in), exactly as ``EnergyPump.run`` does offline. ``block`` > 1 (open loop only):
  ``block`` voltages a message on ``/furuta/voltage_block`` (std_msgs/Float64MultiArray) instead of
  one a message on ``/furuta/voltage``, paced on the simulator's ``/clock`` (one a message, after its
  steps) instead of on every JointState: the same samples for a fraction of the messages.
  Between two experiments of ``signal_files`` the driver waits until the simulator has stepped every
  voltage of the last one (its last JointState or ``/clock``: nothing else is in flight then, so no
  stale progress is read after the reset), calls the reset and waits for the answer.

Before the first sample the driver waits (up to ``wait_timeout`` s) until ``/furuta/voltage`` has a
subscriber matched (with ``wait_for_recorder``: two, the simulator and the recorder, and a subscriber
on ``/furuta/applied_voltage``; at least ``min_subscribers`` in any case), until its own
``/joint_states`` subscription (lockstep, swing-up) is matched to the simulator's publisher, and, in
real time with ``wait_for_recorder``, until a ``/clock`` message has arrived: a real-time simulator
with ``wait_for_subscribers`` steps (and publishes ``/clock``) only once its outputs are matched to
the recorder, so the excitation never starts before the recorder holds the simulator's samples (it
used to, by up to seconds when discovery was slow, and the bag then missed the start of the run).
Then ``settle`` s more for discovery to complete on the other side. In lockstep the first JointState
may take up to ``wait_timeout`` s (the simulator holds step 0 until its own start gate opens), every
later one ``step_timeout`` s.

At the end the driver waits (at most 5 s) until every matched subscription has acknowledged its
voltages, then stays alive ``linger`` s (or until SIGINT/SIGTERM) before it exits 0: a subscriber
that has not yet *taken* a message loses it when the publisher goes away (measured here with Fast
DDS: up to the last 0.4 s of a run, e.g. a recorder or an order-paired predictor that lags under
load), so a supervisor that needs every voltage sets ``linger`` long and stops the driver once the
readers are done. Exit status: 0 at the end, 1 when the graph is not there in time or the simulator
stops answering (``step_timeout`` s), 2 on invalid parameters. Progress is logged every 10 % of the
run; the end is logged as ``done: N samples ...``.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from furuta_model import InvalidInputError

from . import qos
from .spin import run_node

#: kinds of the driver's own (besides furuta_model.excitation.KINDS)
OWN_KINDS = ("swingup", "sequence")


def _excitation() -> Any:
    """``furuta_model.excitation``, imported on first use: it imports scipy.signal (seconds of start-up
    on a loaded machine), which a driver replaying sequences never needs."""
    from furuta_model import excitation

    return excitation


@dataclass(frozen=True)
class ExciteConfig:
    """Driver parameters (SI units)."""

    kind: str = "multisine"
    amplitude: float = 0.5            # V (peak)
    duration: float = 30.0            # s
    seed: int = 0
    rate_hz: float = 500.0
    lockstep: bool = False
    f_min: float = 0.1                # multisine band, Hz
    f_max: float = 2.0
    f0: float = 0.1                   # chirp start/end, Hz
    f1: float = 2.0
    hold: float = 0.1                 # prbs clock period, s
    offset: float = 0.0               # prbs mean level, V
    t_step: float = 0.5               # step time, s
    target_angle: float = 2.0         # swingup target swing, rad from downward
    gain: float = 50.0                # swingup energy gain, V s^2
    theta_gain: float = 0.0           # swingup arm pull, V/rad
    model_gl: float = 24.83           # swingup's assumed g*l, s^-2
    initial_state: tuple = (0.0, 0.0, 0.0, 0.0)
    signal_file: str = ""             # kind "sequence": a .npy (or one-column text) file of volts
    final_zero: bool = True
    wait_for_recorder: bool = False
    min_subscribers: int = 1          # matched /furuta/voltage subscriptions to wait for
    wait_timeout: float = 20.0        # s
    settle: float = 0.5               # s
    step_timeout: float = 5.0         # s
    window: int = 1                   # lockstep, open loop: voltages in flight ahead of the JointStates
    block: int = 1                    # lockstep, open loop: voltages a message (> 1: /furuta/voltage_block)
    signal_files: tuple = ()          # kind "sequence": several files, one experiment each, in turn
    reset_service: str = "/furuta_sim/reset"  # called between the experiments of signal_files
    linger: float = 0.3               # s alive after the end (publisher kept, so readers get the tail)

    @property
    def ts(self) -> float:
        return 1.0 / self.rate_hz

    def validated(self) -> "ExciteConfig":
        if self.kind not in OWN_KINDS and self.kind not in _excitation().KINDS:
            raise InvalidInputError(f"kind must be one of {tuple(_excitation().KINDS) + OWN_KINDS}, "
                                    f"got {self.kind!r}")
        for name in ("amplitude", "duration", "rate_hz", "wait_timeout", "step_timeout", "settle", "linger"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InvalidInputError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.duration <= 0 or self.rate_hz <= 0:
            raise InvalidInputError(f"duration and rate_hz must be > 0, got {self.duration!r}, {self.rate_hz!r}")
        if len(self.initial_state) != 4 or not all(math.isfinite(float(v)) for v in self.initial_state):
            raise InvalidInputError(f"initial_state must be 4 finite numbers, got {list(self.initial_state)!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise InvalidInputError(f"seed must be an integer >= 0, got {self.seed!r}")
        if int(self.window) != self.window or not 1 <= self.window <= 100_000:
            raise InvalidInputError(f"window must be an integer in [1, 100000], got {self.window!r}")
        if int(self.block) != self.block or not 1 <= self.block <= 10_000:
            raise InvalidInputError(f"block must be an integer in [1, 10000], got {self.block!r}")
        if self.kind == "sequence" and not (self.signal_file or self.signal_files):
            raise InvalidInputError("kind 'sequence' needs parameter signal_file or signal_files "
                                    "(.npy or text files of volts)")
        if self.signal_files and self.kind != "sequence":
            raise InvalidInputError(f"signal_files needs kind 'sequence', got kind {self.kind!r}")
        if len(self.signal_files) > 1 and not self.lockstep:
            raise InvalidInputError("several signal_files need lockstep (the simulator is reset between them)")
        return self

    @staticmethod
    def _load_sequence(name: str) -> np.ndarray:
        from pathlib import Path

        p = Path(name)
        if not p.is_file():
            raise InvalidInputError(f"signal_file {name!r} does not exist")
        try:
            u = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, ndmin=1)
        except (OSError, ValueError) as e:
            raise InvalidInputError(f"signal_file {name!r} unreadable: {e}") from None
        u = np.asarray(u, dtype=np.float64).ravel()
        if u.size == 0 or not np.all(np.isfinite(u)):
            raise InvalidInputError(f"signal_file {name!r} must hold finite volts, at least one")
        return u

    def signals(self) -> list[np.ndarray | None]:
        """One voltage sequence (V) per experiment: several for ``signal_files``, else one (None for
        the closed-loop swing-up)."""
        if self.kind == "sequence" and self.signal_files:
            return [self._load_sequence(f) for f in self.signal_files]
        return [self.signal()]

    def signal(self) -> np.ndarray | None:
        """The open-loop voltage sequence (V), or None for the closed-loop swing-up."""
        if self.kind == "sequence":
            return self._load_sequence(self.signal_file)
        n = _excitation().n_samples(self.duration, self.ts)
        if self.kind == "swingup":
            return None
        opts: dict[str, Any] = {
            "multisine": {"f_min": self.f_min, "f_max": self.f_max},
            "chirp": {"f0": self.f0, "f1": self.f1},
            "prbs": {"hold": self.hold, "offset": self.offset},
            "step": {"t_step": self.t_step},
        }[self.kind]
        return _excitation().make_excitation(self.kind, n, self.ts, self.amplitude, rng=int(self.seed), **opts)

    def pump(self) -> Any:
        return _excitation().EnergyPump(self.amplitude, target_angle=self.target_angle, gl=self.model_gl, gain=self.gain,
                          theta_gain=self.theta_gain)


class ExciteNode(Node):
    """The driver; ``done`` becomes True at the end, ``error`` holds why it gave up (or None)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("furuta_excite", **kwargs)
        d = ExciteConfig()
        vals: dict[str, Any] = {}
        for name in ExciteConfig.__dataclass_fields__:
            default = getattr(d, name)
            if name == "initial_state":
                default = [float(v) for v in default]
            elif name == "signal_files":
                default = [""]  # a typed empty string array
            dyn = isinstance(default, float)
            vals[name] = self.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=dyn)).value
        vals["initial_state"] = tuple(float(v) for v in vals["initial_state"])
        vals["signal_files"] = tuple(f for f in vals["signal_files"] if f)
        self.config = ExciteConfig(**vals).validated()
        c = self.config
        #: one voltage sequence per experiment (None: the closed-loop swing-up)
        self.signals = c.signals()
        self.lengths = [_excitation().n_samples(c.duration, c.ts) if u is None else int(u.size) for u in self.signals]
        self._pump = c.pump() if self.signals[0] is None else None
        # closed loop: voltage k+1 needs JointState k, so no window and no blocks
        self._block = int(c.block) if self._pump is None and c.lockstep else 1
        self._window = 1 if self._pump is not None else max(int(c.window), self._block)
        if self._block > 1:
            self._pub = self.create_publisher(Float64MultiArray, qos.VOLTAGE_BLOCK, qos.STREAM)
        else:
            self._pub = self.create_publisher(Float64, qos.VOLTAGE, qos.STREAM)
        self._state: tuple[float, float, float, float] | None = None
        self._js_sub = None
        if (c.lockstep and self._block == 1) or c.kind == "swingup":
            self._js_sub = self.create_subscription(JointState, qos.JOINT_STATES, self._on_js, qos.STREAM)
        # real time: the simulator's first /clock says it is stepping, i.e. its start gate (outputs
        # matched to the recorder) is open; not in lockstep, where it publishes nothing before voltage 0.
        # Blocks: the simulator's /clock (one per message, after its steps) is the progress
        self._clock_seen = False
        self._waiting_for = ""
        self._clock_sub = None
        if (c.wait_for_recorder and not c.lockstep) or self._block > 1:
            self._clock_sub = self.create_subscription(Clock, qos.CLOCK, self._on_clock, qos.CLOCK_QOS)
        self._reset = None
        if len(self.signals) > 1:
            from std_srvs.srv import Trigger

            self._reset = self.create_client(Trigger, c.reset_service)
        self._reset_future: Any = None
        self.exp = 0             # experiment being sent
        self.u = self.signals[0]
        self.n = self.lengths[0]
        self.sent = 0            # of this experiment
        self._n_js = 0           # samples of this experiment the simulator has stepped
        self.total_sent = 0
        self.done = False
        self.error: str | None = None
        self.applied: list[float] = []
        self._t_ready: float | None = None
        self._t_start = time.monotonic()
        self._t_exp = self._t_start
        self._t_last = time.monotonic()
        self._total = sum(self.lengths)
        self._next_report = 0.1
        self._timer = self.create_timer(0.01 if c.lockstep else c.ts, self._tick)
        what = (f"{len(self.signals)} sequences ({self._total} samples)" if len(self.signals) > 1 else
                f"amplitude={c.amplitude:g} V duration={self.n * c.ts:g} s ({self.n} samples at {c.rate_hz:g} Hz)")
        self.get_logger().info(f"{c.kind} {what}, seed={c.seed}, "
                               f"{'lockstep' if c.lockstep else 'realtime'}"
                               + (f", blocks of {self._block} on {qos.VOLTAGE_BLOCK}" if self._block > 1 else ""))

    # -- readiness ---------------------------------------------------------------------------------
    def _graph_ready(self) -> bool:
        """True once the graph is there; else ``self._waiting_for`` says what is missing."""
        c = self.config
        # blocks: the recorder does not read them (it records the applied voltages), the simulator does
        want = max(c.min_subscribers, 2 if c.wait_for_recorder and self._block == 1 else 1)
        topic = qos.VOLTAGE_BLOCK if self._block > 1 else qos.VOLTAGE
        # matched subscriptions (not the graph cache, which can still list a node that just exited)
        if self._pub.get_subscription_count() < want:
            self._waiting_for = f"{want} matched subscriber(s) on {topic}"
        elif c.wait_for_recorder and self.count_subscribers(qos.APPLIED_VOLTAGE) < 1:
            self._waiting_for = f"a subscriber on {qos.APPLIED_VOLTAGE}"
        # our own reader matched to the simulator's writer (the graph cache's count_publishers is not
        # a match: JointState 0 could be lost and the lockstep run would stall)
        elif self._js_sub is not None and self._js_sub.get_publisher_count() < 1:
            self._waiting_for = f"a matched publisher on {qos.JOINT_STATES}"
        elif self._block > 1 and self._clock_sub.get_publisher_count() < 1:
            self._waiting_for = f"a matched publisher on {qos.CLOCK}"
        elif self._reset is not None and not self._reset.service_is_ready():
            self._waiting_for = f"the service {c.reset_service}"
        elif c.wait_for_recorder and not c.lockstep and not self._clock_seen:
            self._waiting_for = f"the simulator stepping (a {qos.CLOCK} message)"
        else:
            return True
        return False

    def _on_clock(self, msg: Clock) -> None:
        self._clock_seen = True
        if self._block == 1 or self.sent == 0 or self._reset_future is not None or self.done:
            return
        # the simulator's clock is the time of the last sample it stepped: samples 0..k of this experiment
        stepped = round((msg.clock.sec + 1e-9 * msg.clock.nanosec) * self.config.rate_hz) + 1
        if stepped > self._n_js:
            self._n_js = stepped
            self._t_last = time.monotonic()
            self._progress()

    def _ready(self) -> bool:
        now = time.monotonic()
        if self._t_ready is None:
            if self._graph_ready():
                self._t_ready = now
            elif now - self._t_start > self.config.wait_timeout:
                self._fail(f"no simulator{' / recorder' if self.config.wait_for_recorder else ''} ready "
                           f"after {self.config.wait_timeout:g} s (wait_timeout): still waiting for "
                           f"{self._waiting_for}")
            return False
        return now - self._t_ready >= self.config.settle

    # -- sending -------------------------------------------------------------------------------------
    def _value(self, i: int) -> float:
        if self.u is not None:
            return float(self.u[i])
        x = self._state if self._state is not None else self.config.initial_state
        return self._pump(x)  # type: ignore[misc]

    def _send(self) -> None:
        if self._block > 1:
            vals = self.u[self.sent:self.sent + self._block].tolist()  # type: ignore[index]
            self._pub.publish(Float64MultiArray(data=vals))
            self.applied.extend(vals)
            self.sent += len(vals)
            self.total_sent += len(vals)
        else:
            v = self._value(self.sent)
            self._pub.publish(Float64(data=v))
            self.applied.append(v)
            self.sent += 1
            self.total_sent += 1
        self._t_last = time.monotonic()
        if self.total_sent >= self._next_report * self._total:
            self.get_logger().info(f"progress {100.0 * self.total_sent / self._total:.0f} % "
                                   f"({self.total_sent}/{self._total})")
            while self._next_report * self._total <= self.total_sent:
                self._next_report += 0.1

    def _fill(self) -> None:
        """Lockstep: keep ``window`` voltages ahead of what the simulator stepped (1: strictly k+1 after k)."""
        while self.sent < self.n and self.sent - self._n_js < self._window:
            self._send()

    def _progress(self) -> None:
        """Lockstep: the simulator stepped ``self._n_js`` samples of this experiment."""
        if self._n_js >= self.n:
            self._end_experiment()
        else:
            self._fill()

    def _on_js(self, msg: JointState) -> None:
        try:
            self._state = (msg.position[0], msg.velocity[0], msg.position[1], msg.velocity[1])
        except IndexError:
            self.get_logger().warning("JointState without two positions and velocities ignored",
                                      throttle_duration_sec=1.0)
            return
        if not self.config.lockstep or self.done or self.sent == 0 or self._reset_future is not None:
            return
        self._n_js += 1
        self._progress()

    def _end_experiment(self) -> None:
        """Every voltage of this experiment stepped: the end, or reset the simulator for the next."""
        if len(self.signals) > 1:
            now = time.monotonic()
            self.get_logger().info(f"experiment {self.exp + 1}/{len(self.signals)} done: {self.n} samples "
                                   f"in {now - self._t_exp:.2f} s wall")
            self._t_exp = now
        if self.exp + 1 >= len(self.signals):
            self._finish()
            return
        from std_srvs.srv import Trigger

        self._reset_future = self._reset.call_async(Trigger.Request())  # type: ignore[union-attr]
        self._t_last = time.monotonic()

    def _next_experiment(self) -> None:
        fut, self._reset_future = self._reset_future, None
        res = fut.result()
        if res is None or not res.success:
            self._fail(f"simulator reset failed: {getattr(res, 'message', 'no answer')}")
            return
        self.exp += 1
        self.u, self.n = self.signals[self.exp], self.lengths[self.exp]
        self.sent = self._n_js = 0
        self._state = None
        self._fill()

    def _tick(self) -> None:
        if self.done:
            return
        if self._reset_future is not None:
            if self._reset_future.done():
                self._next_experiment()
            elif time.monotonic() - self._t_last > self.config.step_timeout:
                self._fail(f"no answer from {self.config.reset_service} within {self.config.step_timeout:g} s")
            return
        if self.sent == 0 and self.exp == 0:
            if self._ready():
                if self.config.lockstep:
                    self._fill()
                else:
                    self._send()
            return
        if self.config.lockstep:
            # JointState 0 waits for the simulator's start gate (its outputs matched), which can take
            # a late discovery round after we started: wait_timeout for it, step_timeout for the rest
            limit = self.config.step_timeout if (self._n_js or self.exp) else max(self.config.step_timeout,
                                                                                  self.config.wait_timeout)
            if time.monotonic() - self._t_last > limit:
                self._fail(f"no JointState {self._n_js} within {self.config.step_timeout:g} s "
                           f"(step_timeout): is the simulator running in lockstep mode?")
            return
        if self.sent < self.n:
            self._send()
        else:
            if self.config.final_zero:
                self._pub.publish(Float64(data=0.0))
            self._finish()

    def _finish(self) -> None:
        self.done = True
        dt = time.monotonic() - (self._t_ready or self._t_start)
        self.get_logger().info(f"done: {self.total_sent} samples in {dt:.2f} s wall")

    def _fail(self, why: str) -> None:
        self.error = why
        self.done = True
        self.get_logger().error(why)


def main(args: list[str] | None = None) -> int:
    """Console entry ``furuta_excite``: 0 at the end of the excitation, 1 on a graph failure, 2 on bad
    params, 130 when stopped by a signal (life cycle: :func:`furuta_sim_node.spin.run_node`)."""

    def spin(executor: Any, node: ExciteNode, stop: qos.StopFlag) -> int:
        while not node.done and rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.1)
        if stop:
            return 130
        if node.error is None:
            # every matched reader has the voltages (acknowledged; blocks: the simulator, their only
            # reader, stepped them all) ...
            if node._block == 1 and not node._pub.wait_for_all_acked(Duration(seconds=5.0)):
                node.get_logger().warning("not every subscriber acknowledged the last voltages within 5 s")
            # ... and the publisher stays until they have taken them (a reader loses what it has
            # not taken when the publisher goes away); a signal ends the wait, the run is complete
            end = time.monotonic() + node.config.linger
            while time.monotonic() < end and rclpy.ok() and not stop:
                executor.spin_once(timeout_sec=0.05)
        return 1 if node.error else 0

    return run_node("furuta_excite", ExciteNode, args, spin, interrupted=130)


if __name__ == "__main__":
    sys.exit(main())
