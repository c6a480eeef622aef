"""The recorder: raw bytes into a readable bag, never overwrite, buffering, discovery, clean stop on signals."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, String  # noqa: E402

from furuta_identifier.recorder import BagSink, RecorderError, RecorderNode  # noqa: E402
from furuta_model.io.bags import float64_cdr, read_experiment  # noqa: E402
from furuta_sim_node import qos  # noqa: E402
from furuta_sim_node.testing import RosHarness, free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros


def _read_all(path):
    out: dict[str, list] = {}
    with AnyReader([path]) as r:
        for conn, _, raw in r.messages():
            out.setdefault(conn.topic, []).append(r.deserialize(raw, conn.msgtype))
    return out


def test_bag_sink_buffers_until_type_known_and_refuses_overwrite(tmp_path) -> None:
    bag = tmp_path / "b"
    sink = BagSink(bag, "sqlite3")
    sink.write("/furuta/voltage", 1, float64_cdr(0.5))  # before the topic's type is known
    sink.write("/furuta/voltage", 2, float64_cdr(0.7))
    assert sink.counts.get("/furuta/voltage", 0) == 0
    sink.add_topic("/furuta/voltage", "std_msgs/msg/Float64")
    sink.write("/furuta/voltage", 3, float64_cdr(0.9))
    sink.close()
    msgs = _read_all(bag)
    assert [m.data for m in msgs["/furuta/voltage"]] == [0.5, 0.7, 0.9]
    with pytest.raises(RecorderError, match="already exists"):
        BagSink(bag)
    with pytest.raises(RecorderError, match="storage"):
        BagSink(tmp_path / "c", "zip")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_records_static_and_discovered_topics(tmp_path, storage) -> None:
    bag = tmp_path / "rec"
    with RosHarness(free_domain_id(31 if storage == "mcap" else 32)) as h:
        rec = h.add(RecorderNode(context=h.context, parameter_overrides=[
            Parameter("output", value=str(bag)), Parameter("storage", value=storage),
            Parameter("topics", value=["/joint_states", "/furuta/applied_voltage", "/chatter"])]))
        pub = h.node("pub")
        pj = pub.create_publisher(JointState, qos.JOINT_STATES, qos.STREAM)
        pu = pub.create_publisher(Float64, qos.APPLIED_VOLTAGE, qos.STREAM)
        pc = pub.create_publisher(String, "/chatter", 10)
        assert h.spin_until(lambda: pj.get_subscription_count() > 0 and pu.get_subscription_count() > 0, 10.0)
        assert h.spin_until(lambda: pc.get_subscription_count() > 0, 10.0), "discovery of /chatter's type"
        h.spin_for(0.2)
        n = 300
        for k in range(n):
            m = JointState()
            m.header.stamp.nanosec = k * 2_000_000
            m.name = ["arm_joint", "pendulum_joint"]
            m.position = [0.01 * k, -0.02 * k]
            m.velocity = [1.0, -2.0]
            pj.publish(m)
            pu.publish(Float64(data=0.01 * k))  # within the 10 V the reader accepts
            if k % 30 == 0:
                pc.publish(String(data=f"hello {k}"))
            if k % 20 == 0:
                h.spin_for(0.005)
        assert h.spin_until(lambda: rec.sink.counts.get("/joint_states", 0) == n
                            and rec.sink.counts.get("/furuta/applied_voltage", 0) == n, 10.0), rec.summary()
        h.spin_until(lambda: rec.sink.counts.get("/chatter", 0) == 10, 5.0)
        rec.sink.close()
    e = read_experiment(bag)
    np.testing.assert_allclose(e.theta, 0.01 * np.arange(n))
    np.testing.assert_allclose(e.beta, -0.02 * np.arange(n))
    np.testing.assert_allclose(e.u, 0.01 * np.arange(n))
    msgs = _read_all(bag)
    assert msgs["/chatter"][0].data == "hello 0" and len(msgs["/chatter"]) == 10


def test_refuses_existing_output_with_a_clear_error(tmp_path) -> None:
    (tmp_path / "exists").mkdir()
    p = subprocess.run([sys.executable, "-m", "furuta_identifier.recorder", "--ros-args", "-p",
                        f"output:={tmp_path / 'exists'}"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "refusing to overwrite" in p.stderr
    p = subprocess.run([sys.executable, "-m", "furuta_identifier.recorder"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "'output'" in p.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_closes_a_complete_bag(tmp_path, sig) -> None:
    bag = tmp_path / "sig"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(33 + int(sig))))
    rec = subprocess.Popen([sys.executable, "-m", "furuta_identifier.recorder", "--ros-args", "-p",
                            f"output:={bag}"], env=env, stderr=subprocess.PIPE, text=True)
    sim_log = tmp_path / "sim.log"
    with open(sim_log, "w") as f:
        sim = subprocess.Popen([sys.executable, "-m", "furuta_sim_node.sim_node", "--ros-args",
                                "-p", "wait_for_subscribers:=1"], env=env, stderr=f)
    try:
        deadline = time.monotonic() + 30
        while "matched" not in sim_log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=20)
        time.sleep(0.5)
        rec.send_signal(sig)
        _, err = rec.communicate(timeout=30)
    finally:
        for p in (sim, rec):
            if p.poll() is None:
                p.kill()
    assert rec.returncode == 0, err
    assert "closed bag" in err
    e = read_experiment(bag)
    assert e.n > 50
    np.testing.assert_allclose(np.diff(e.t), 0.002)
    assert e.u.shape == e.theta.shape
