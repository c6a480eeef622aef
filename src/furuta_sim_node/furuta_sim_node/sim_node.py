"""ROS 2 simulator node ``furuta_sim``: an identified model in place of the real pendulum.

The model: the paper's hybrid model with the parameters ``alpha .. k`` and ``memory`` (default the
paper's Eq. 23, M = 50), or ``model:=path/to/result.json`` (read-only): any identified model as
:func:`furuta_model.io.results.load_model` reads it, the paper's structure with its own parameters, M
and Ts, the free-run structure with effects (its effects, M and Ts), or the physical real-data structure with its effects, simulated open loop (the plant without
its controller, driven by the voltage, from the initial state ``theta0 .. beta_dot0``: at rest
hanging down by default). ``rate_hz`` must then be the model's 1/Ts; ``alpha .. k`` and ``memory`` are
not used. The engine steps the core's plant of the model (:func:`furuta_model.plant.make_plant`),
the object the identifier node's predictor runs for the same file.

Subscribes ``/furuta/voltage`` (std_msgs/Float64, V, zero-order hold); publishes ``/joint_states``
(sensor_msgs/JointState: ``arm_joint``, ``pendulum_joint``; position theta, beta from downward in rad;
velocity omega, beta_dot in rad/s; ``header.stamp`` = simulation time), with each JointState exactly one
``/furuta/applied_voltage`` (std_msgs/Float64, the voltage applied at that sample after clamping and
timeout; published just before its JointState, reliable QoS), and ``/clock`` (rosgraph_msgs/Clock).

Modes (parameter ``mode``, read-only once running):

* ``realtime``: a wall-clock timer at ``rate_hz`` steps the model on the latest command; a late tick
  takes the steps it missed (up to 25), so simulation time keeps to wall time on a loaded machine;
* ``lockstep``: exactly one step per received voltage (message k of ``/furuta/voltage`` drives sample
  k), nothing is published before the first voltage, stamps start at 0 s. An open-loop driver may
  instead send blocks on ``/furuta/voltage_block`` (std_msgs/Float64MultiArray, one step per element,
  in order; do not mix the two topics in one run): the samples go out exactly as if sent one by one,
  only the per-message costs are paid once a block. ``/clock`` goes out once per voltage message,
  after its steps (per sample with single voltages), so a driver can pace itself on it.

The command contract (clamping, NaN rejection, timeout) is in :mod:`furuta_sim_node.engine`.
``wait_for_subscribers`` (default 0): do not step until ``/joint_states`` and
``/furuta/applied_voltage`` each have that many matched subscribers (plus 0.2 s for discovery to
settle), so a recorder started first holds both topics from sample 0 (the bag pairs them by order).
``wait_for_joint_state_subscribers`` (default 0: the same number) raises the count for
``/joint_states`` alone: it usually has more readers than the recorder (a lockstep driver, a
predictor), and a count of 1 was met by whichever matched first, so the recorder (or an order-paired
predictor) could miss the first JointStates. In lockstep the voltages that arrive before are queued,
never dropped, and then drive samples 0, 1, ...
Invalid parameters: at start the node exits with status 2 and the reason; a live change is refused
(``set_parameters`` returns ``successful=False`` with the reason). ``~/reset`` (std_srvs/Trigger)
restarts from the initial state at simulation time 0.

Stopping: the first SIGINT/SIGTERM stops the stepping between callbacks (a step's applied voltage and
its JointState are always both published); the publishers then stay alive ``linger`` s (default 0.3)
or until a second signal, so readers still take the last samples (a reader loses what it has not
taken when the publisher goes away: a supervisor that needs the tail sets ``linger`` long and signals
again once the recorder is done). The number of samples published is printed at exit
(``furuta_sim: N samples published``), so a recording can be checked against it.
"""
from __future__ import annotations

import os
import sys
import time
from collections import deque
from dataclasses import fields, replace
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from furuta_model import InvalidInputError
from furuta_model.io.bags import _JointStateTemplate, float64_cdr

from . import qos
from .spin import run_node
from .engine import SimConfig, SimEngine, StepOutput

_READ_ONLY = {"mode", "rate_hz", "model"}
#: Realtime: most steps one timer tick may take to catch up with wall time (25 = 50 ms at 500 Hz).
MAX_CATCH_UP = 25
_DESCRIPTIONS = {
    "alpha": "servo fractional order (-)", "a": "servo pole coefficient (s^-alpha, < 0)",
    "b": "servo gain (rad s^-(1+alpha) V^-1)", "gl": "g*l (s^-2)", "d": "pendulum damping (s^-1)",
    "k": "coupling (s^-1)", "memory": "GL memory length (samples; 'full' or 0: full memory)",
    "model": "result.json of an identified model (paper or physical structure) simulated instead of "
             "alpha..k, memory; read-only",
    "theta0": "initial arm angle (rad)",
    "omega0": "initial arm rate (rad/s)", "beta0": "initial pendulum angle from downward (rad)",
    "beta_dot0": "initial pendulum rate (rad/s)", "voltage_limit": "command clamp (V)",
    "command_timeout": "no command for this long -> 0 V (s)", "noise_std": "angle noise std (rad)",
    "encoder_counts": "counts per revolution (0 = no quantisation)", "seed": "sensor-noise seed",
    "rate_hz": "sample rate (Hz), read-only", "mode": "realtime | lockstep, read-only",
}


def _stamp(t: float) -> Time:
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class SimNode(Node):
    """The simulator node; all arithmetic is in :class:`~furuta_sim_node.engine.SimEngine`.

    Raises
    ------
    InvalidInputError
        If the start parameters are invalid (``main`` turns it into exit status 2).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("furuta_sim", **kwargs)
        defaults = SimConfig()
        values = {}
        for f in fields(SimConfig):
            desc = ParameterDescriptor(description=_DESCRIPTIONS.get(f.name, ""), read_only=f.name in _READ_ONLY,
                                       dynamic_typing=f.name != "mode")
            values[f.name] = self.declare_parameter(f.name, getattr(defaults, f.name), desc).value
        self.engine = SimEngine(SimConfig.from_mapping(values))
        cfg = self.engine.config
        self._pub_js = self.create_publisher(JointState, qos.JOINT_STATES, qos.STREAM)
        self._pub_u = self.create_publisher(Float64, qos.APPLIED_VOLTAGE, qos.STREAM)
        self._pub_clock = self.create_publisher(Clock, qos.CLOCK, qos.CLOCK_QOS)
        self.create_subscription(Float64, qos.VOLTAGE, self._on_voltage, qos.STREAM)
        if cfg.mode == "lockstep":
            self.create_subscription(Float64MultiArray, qos.VOLTAGE_BLOCK, self._on_voltage_block, qos.STREAM)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._wait_subs = int(self.declare_parameter(
            "wait_for_subscribers", 0,
            ParameterDescriptor(description="realtime: start stepping only once /joint_states and "
                                "/furuta/applied_voltage each have this many matched subscribers",
                                read_only=True)).value)
        self._wait_js = int(self.declare_parameter(
            "wait_for_joint_state_subscribers", 0,
            ParameterDescriptor(description="matched /joint_states subscribers to wait for (0: "
                                "wait_for_subscribers); the recorder plus a lockstep driver and a predictor",
                                read_only=True)).value) or self._wait_subs
        self._linger = float(self.declare_parameter(
            "linger", 0.3, ParameterDescriptor(description="s the publishers stay after a stop signal",
                                               read_only=True, dynamic_typing=True)).value)
        self.n_published = 0
        self.n_waited, self.t_waited = 0, 0.0  # samples whose write waited for a full history, and how long
        self._t_last: float | None = None  # simulation time of the last sample published
        self._gate_open = self._wait_subs <= 0 and self._wait_js <= 0
        self.stop_stepping = False
        self._gate_t: float | None = None
        self._t_origin: float | None = None
        #: lockstep: the voltages of each message not yet stepped (held until the start gate opens)
        self._backlog: deque[Any] = deque()
        self._timer = self.create_timer(cfg.ts if cfg.mode == "realtime" else 0.01, self._tick)
        # serialised here (CDR, as furuta_model.io.bags writes bags) and published as bytes: building
        # a JointState message and letting rclpy convert it cost 2.5x more than the model step
        self._js_cdr = _JointStateTemplate(qos.JOINT_NAMES)
        self.get_logger().info(
            f"simulating the {self.engine.model.describe()} at {cfg.rate_hz:g} Hz, mode={cfg.mode}, "
            f"voltage_limit={cfg.voltage_limit:g} V, command_timeout={cfg.command_timeout:g} s")

    # -- callbacks -------------------------------------------------------------------------------
    def _on_voltage(self, msg: Float64) -> None:
        if self.stop_stepping:
            return
        if self.engine.config.mode == "lockstep":
            # one step per message, in order; held back (never dropped) until the start gate opens
            self._backlog.append((False, (msg.data,)))
            if self._gate():
                self._drain()
            return
        self._command(msg.data)

    def _on_voltage_block(self, msg: Float64MultiArray) -> None:
        if self.stop_stepping:
            return
        self._backlog.append((True, msg.data))  # array('d'): one step per element, in order
        if self._gate():
            self._drain()

    def _command(self, u: float) -> None:
        ok, warning = self.engine.command(u)
        if warning:
            self.get_logger().warning(warning, throttle_duration_sec=1.0)

    def _drain(self) -> None:
        while self._backlog:
            block, values = self._backlog.popleft()
            if block:  # known ahead: the engine computes the block at once (compiled, as offline)
                outs, warnings = self.engine.step_block(values)
                for w in dict.fromkeys(warnings):
                    self.get_logger().warning(w, throttle_duration_sec=1.0)
                for out in outs:
                    self._publish(out)
            else:
                for u in values:
                    self._command(u)
                    self._step()
            self._publish_clock()

    def _gate(self) -> bool:
        """Start gate: every wanted subscriber matched on both output topics (then 0.2 s to settle)."""
        if self._gate_open:
            return True
        now = time.monotonic()
        if self._gate_t is None:
            if (self._pub_js.get_subscription_count() < self._wait_js
                    or self._pub_u.get_subscription_count() < self._wait_subs):
                return False
            self._gate_t = now
        if now - self._gate_t < 0.2:
            return False
        self._gate_open = True
        self.get_logger().info(f"{self._wait_js} subscriber(s) matched on {qos.JOINT_STATES} and "
                               f"{self._wait_subs} on {qos.APPLIED_VOLTAGE}: starting at t = 0")
        return True

    def _tick(self) -> None:
        if self.stop_stepping:
            return
        if self.engine.config.mode == "lockstep":  # the gate timer: drain what waited for the gate
            if self._backlog and self._gate():
                self._drain()
            return
        # realtime: a recorder must catch both topics from the same (first) sample, since the bag
        # pairs JointState and applied voltage by order
        if not self._gate():
            return
        now = time.monotonic()
        if self._t_origin is None:
            self._t_origin = now - self.engine.t
        # catch up when a tick came late (a loaded machine), so simulation time keeps to wall time;
        # at most MAX_CATCH_UP steps a tick, beyond which the lag is accepted and logged
        due = int((now - self._t_origin) / self.engine.config.ts) + 1 - self.engine.k
        if due > MAX_CATCH_UP:
            self._t_origin += (due - MAX_CATCH_UP) * self.engine.config.ts
            self.get_logger().warning(f"realtime: {due} samples behind wall time; dropping "
                                      f"{due - MAX_CATCH_UP} periods of lag", throttle_duration_sec=5.0)
            due = MAX_CATCH_UP
        for _ in range(max(due, 0)):
            self._step()
            self._publish_clock()

    def _step(self) -> None:
        out, warning = self.engine.step()
        if warning:
            self.get_logger().warning(warning)
        self._publish(out)

    def _publish(self, out: StepOutput) -> None:
        # a full keep-all history is back-pressure from a slow reader: wait, never drop (qos)
        w = qos.publish_reliably(self._pub_u, float64_cdr(out.u))
        w += qos.publish_reliably(self._pub_js, self._js_cdr(int(round(out.t * 1e9)), out.theta, out.beta,
                                                             out.omega, out.beta_dot))
        if w:
            self.n_waited += 1
            self.t_waited += w
        self.n_published += 1
        self._t_last = out.t

    def _publish_clock(self) -> None:
        if self._t_last is not None:
            self._pub_clock.publish(Clock(clock=_stamp(self._t_last)))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.engine.reset()
        self._t_origin = None
        response.success = True
        response.message = "simulator reset to its initial state at simulation time 0"
        self.get_logger().info(response.message)
        return response

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        known = {f.name for f in fields(SimConfig)}
        changes = {p.name: p.value for p in params if p.name in known}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            self.engine.reconfigure(replace(self.engine.config, **changes))
        except (InvalidInputError, TypeError) as e:
            self.get_logger().warning(f"refused parameter change {changes}: {e}")
            return SetParametersResult(successful=False, reason=str(e))
        self.get_logger().info(f"applied parameter change {changes}")
        return SetParametersResult(successful=True)


def main(args: list[str] | None = None) -> int:
    """Console entry ``furuta_sim``; returns the exit status (2 on invalid parameters).

    SIGINT/SIGTERM stop the spin between callbacks (:class:`~furuta_sim_node.qos.StopFlag`), so the
    last step's applied voltage and JointState are both published; then ``linger`` (see the module
    docstring). The process's life cycle is :func:`furuta_sim_node.spin.run_node`'s.
    """
    parent = os.getppid()

    def spin(executor: Any, node: SimNode, stop: qos.StopFlag) -> int:
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        # keep the publishers alive so readers take the last samples; a second signal ends it, and
        # so does the death of the process that started us (nobody is left to send that signal)
        node.stop_stepping = True
        end = time.monotonic() + node._linger
        while time.monotonic() < end and rclpy.ok() and stop.count < 2 and os.getppid() == parent:
            executor.spin_once(timeout_sec=0.05)
        print(f"furuta_sim: {node.n_published} samples published ({node.n_waited} waited "
              f"{node.t_waited:.2f} s for a full writer history)", file=sys.stderr, flush=True)
        return 0

    return run_node("furuta_sim", SimNode, args, spin)


if __name__ == "__main__":
    sys.exit(main())
