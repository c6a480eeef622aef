"""The simulator node in-process: lockstep equals the core exactly, bad commands, timeout, parameters."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from furuta_model import PAPER_PARAMS, Stepper, simulate  # noqa: E402
from furuta_sim_node import qos  # noqa: E402
from furuta_sim_node.sim_node import SimNode  # noqa: E402
from furuta_sim_node.testing import RosHarness  # noqa: E402

pytestmark = pytest.mark.ros


class Probe:
    """Helper node: publishes voltages, records joint states, applied voltages and clock."""

    def __init__(self, h: RosHarness) -> None:
        self.node = h.node("probe")
        self.pub = self.node.create_publisher(Float64, qos.VOLTAGE, qos.STREAM)
        self.js: list[JointState] = []
        self.u: list[float] = []
        self.clock: list[Clock] = []
        self.node.create_subscription(JointState, qos.JOINT_STATES, self.js.append, qos.STREAM)
        self.node.create_subscription(Float64, qos.APPLIED_VOLTAGE, lambda m: self.u.append(m.data), qos.STREAM)
        self.node.create_subscription(Clock, qos.CLOCK, self.clock.append, qos.CLOCK_QOS)

    def connected(self) -> bool:
        return (self.pub.get_subscription_count() > 0
                and self.node.count_publishers(qos.JOINT_STATES) > 0)


def _sim(h: RosHarness, **overrides) -> SimNode:
    return h.add(SimNode(context=h.context,
                         parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))


def _drive_lockstep(h: RosHarness, probe: Probe, u) -> None:
    for i, v in enumerate(u):
        probe.pub.publish(Float64(data=float(v)))
        assert h.spin_until(lambda: len(probe.js) > i and len(probe.u) > i, 5.0), f"no JointState {i}"


def _stamp(m: JointState) -> float:
    return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec


def test_lockstep_equals_core_exactly_and_reset() -> None:
    with RosHarness() as h:
        sim = _sim(h, mode="lockstep", beta0=0.3, memory=20)
        probe = Probe(h)
        assert h.spin_until(probe.connected, 10.0)
        h.spin_for(0.3)
        assert probe.js == [], "lockstep must not publish before the first voltage"
        rng = np.random.default_rng(0)
        u = 0.8 * rng.standard_normal(200)
        _drive_lockstep(h, probe, u)
        pos = np.array([m.position for m in probe.js])
        vel = np.array([m.velocity for m in probe.js])
        st = Stepper(PAPER_PARAMS, ts=0.002, memory=20, x0=(0, 0, 0.3, 0))
        x = np.array([st.step(v) for v in u])  # the core's stepper, bit for bit
        np.testing.assert_array_equal(pos, x[:, [0, 2]])
        np.testing.assert_array_equal(vel, x[:, [1, 3]])
        ref = simulate(PAPER_PARAMS, u, ts=0.002, memory=20, x0=(0, 0, 0.3, 0))  # compiled: to rounding
        np.testing.assert_allclose(pos[:, 0], ref.theta, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(pos[:, 1], ref.beta, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(vel[:, 0], ref.omega, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(vel[:, 1], ref.beta_dot, rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(probe.u, u)
        assert list(probe.js[0].name) == ["arm_joint", "pendulum_joint"]
        np.testing.assert_allclose([_stamp(m) for m in probe.js], np.arange(200) * 0.002, atol=1e-9)
        assert h.spin_until(lambda: len(probe.clock) >= 200, 5.0)
        # ~/reset: back to the initial state at t = 0
        cli = probe.node.create_client(Trigger, "/furuta_sim/reset")
        assert cli.wait_for_service(timeout_sec=5.0)
        fut = cli.call_async(Trigger.Request())
        assert h.spin_until(fut.done, 5.0) and fut.result().success
        probe.js.clear()
        probe.u.clear()
        _drive_lockstep(h, probe, u[:10])
        np.testing.assert_array_equal([m.position[1] for m in probe.js], x[:10, 2])
        assert _stamp(probe.js[0]) == 0.0
        assert sim.engine.k == 10


def test_nan_and_absurd_commands_are_clamped_or_rejected() -> None:
    with RosHarness() as h:
        _sim(h, mode="lockstep", voltage_limit=5.0)
        probe = Probe(h)
        assert h.spin_until(probe.connected, 10.0)
        cmds = [1.0, 1e9, float("nan"), -float("inf"), -30.0, 2.0]
        _drive_lockstep(h, probe, cmds)
        # NaN/inf: rejected, the last valid (clamped) command stays; absurd: clamped to the limit
        assert probe.u == [1.0, 5.0, 5.0, 5.0, -5.0, 2.0]
        assert all(math.isfinite(x) for m in probe.js for x in m.position)


def test_realtime_timeout_applies_zero_volts() -> None:
    with RosHarness() as h:
        _sim(h, mode="realtime", command_timeout=0.1)
        probe = Probe(h)
        assert h.spin_until(lambda: len(probe.u) > 20, 10.0), "realtime mode must publish on its own"
        assert set(probe.u) == {0.0}, "no publisher: 0 V"
        probe.pub.publish(Float64(data=2.0))
        assert h.spin_until(lambda: 2.0 in probe.u, 5.0)
        i = probe.u.index(2.0)
        # one command, then silence: after command_timeout (0.1 s = 50 samples) back to 0 V
        assert h.spin_until(lambda: len(probe.u) > i + 80, 10.0)
        tail = probe.u[i:]
        n_on = next(j for j, v in enumerate(tail) if v == 0.0)
        assert 45 <= n_on <= 52 and set(tail[n_on:]) == {0.0}
        stamps = np.array([_stamp(m) for m in probe.js])
        np.testing.assert_allclose(np.diff(stamps), 0.002, atol=1e-9)


def test_live_parameter_changes_refused_or_applied() -> None:
    with RosHarness() as h:
        sim = _sim(h, mode="lockstep")
        probe = Probe(h)
        cli = probe.node.create_client(SetParameters, "/furuta_sim/set_parameters")
        assert cli.wait_for_service(timeout_sec=5.0)

        def set_(**kw):
            req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in kw.items()])
            fut = cli.call_async(req)
            assert h.spin_until(fut.done, 5.0)
            return fut.result().results[0]

        r = set_(a=1.0)
        assert not r.successful and "a must be negative" in r.reason
        r = set_(voltage_limit=-1.0)
        assert not r.successful and "voltage_limit" in r.reason
        r = set_(mode="realtime")
        assert not r.successful and "read-only" in r.reason.lower()
        assert sim.engine.config.a == -15.0 and sim.engine.config.mode == "lockstep"
        r = set_(voltage_limit=3.0)
        assert r.successful and sim.engine.config.voltage_limit == 3.0


@pytest.mark.parametrize("arg, msg", [("a:=2.0", "a must be negative"), ("mode:=fast", "mode must be one of"),
                                      ("memory:=-1", "memory"),  # (0 and full: full memory)
                                      ("model:=/nonexistent/result.json", "cannot read result file")])
def test_invalid_start_parameters_exit_nonzero_with_reason(arg: str, msg: str) -> None:
    p = subprocess.run([sys.executable, "-m", "furuta_sim_node.sim_node", "--ros-args", "-p", arg],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert msg in p.stderr
