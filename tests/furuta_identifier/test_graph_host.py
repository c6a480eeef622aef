"""The lockstep open-loop graph in one process (furuta_identifier.graph_host, ``furuta-graph run``'s
default for such runs): the same bag as the graph of one process per node and as the offline
simulation, a two-sided match before the first voltage, a clean stop on SIGINT, a failed start that
names the node and leaves nothing."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
from furuta_identifier import graph  # noqa: E402
from furuta_identifier.graph_host import unmatched  # noqa: E402
from furuta_model import PAPER_PARAMS, simulate  # noqa: E402
from furuta_model.io.bags import read_experiment  # noqa: E402
from furuta_sim_node import qos  # noqa: E402
from furuta_sim_node.testing import RosHarness, free_domain_id, pids_with  # noqa: E402

pytestmark = pytest.mark.ros


def _messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(bag) as r:
        for conn, t, data in r.messages():
            out.setdefault(conn.topic, []).append((t, bytes(data)))
    return out


def test_unmatched_names_each_side_until_both_have_matched() -> None:
    from std_msgs.msg import Float64

    with RosHarness(free_domain_id(41)) as h:
        a, b = h.node("host_a"), h.node("host_b")
        assert unmatched([a, b]) == []  # nothing shared: nothing to wait for
        a.create_publisher(Float64, qos.APPLIED_VOLTAGE, qos.STREAM)
        b.create_subscription(Float64, qos.APPLIED_VOLTAGE, lambda m: None, qos.STREAM)
        b.create_subscription(Float64, qos.APPLIED_VOLTAGE, lambda m: None, qos.STREAM)
        first = unmatched([a, b])
        assert h.spin_until(lambda: not unmatched([a, b]), timeout=20.0), unmatched([a, b])
        # a topic with a publisher and no subscription here (or the reverse) is not waited for
        b.create_subscription(Float64, qos.VOLTAGE, lambda m: None, qos.STREAM)
        assert unmatched([a, b]) == []
    # before the match (if discovery had not already finished) both sides are listed with their counts
    assert all("matched" in m for m in first)


def test_one_process_bag_is_the_per_node_graphs_bag_and_the_offline_simulation(tmp_path) -> None:
    """prbs (scipy.signal, imported only on use now), quantised encoders: the same CDR bytes at the
    same log times in both bags, and bit for bit the compiled simulation of the recorded voltages."""
    bags = {}
    for i, processes in enumerate(("one", "per-node")):
        bag = tmp_path / processes
        args = ["run", "--out", str(bag), "--kind", "prbs", "--amplitude", "0.4", "--duration", "3", "--seed", "5",
                "--sim", "encoder_counts=2048", "beta0=0.05", "--processes", processes,
                "--domain-id", str(free_domain_id(42 + i))]
        assert graph.main(args) == 0
        bags[processes] = bag
    assert (tmp_path / "one.logs" / "graph.log").is_file() and not (tmp_path / "one.logs" / "sim.log").exists()
    one, per = _messages(bags["one"]), _messages(bags["per-node"])
    assert sorted(one) == sorted(per) == ["/furuta/applied_voltage", "/joint_states"]
    for t in one:
        assert len(one[t]) == 1500
        assert [d for _, d in one[t]] == [d for _, d in per[t]], t  # the same CDR bytes
    # JointStates at their stamps in both (an applied voltage is logged 1 ns after the latest stamp
    # its recorder had seen, which across processes depends on which topic it took first)
    assert [t for t, _ in one["/joint_states"]] == [t for t, _ in per["/joint_states"]]
    e = read_experiment(bags["one"])
    tr = simulate(PAPER_PARAMS, e.u, ts=0.002, memory=50, x0=(0.0, 0.0, 0.05, 0.0))
    q = 2 * np.pi / 2048
    np.testing.assert_array_equal(e.theta, q * np.round(tr.theta / q))
    np.testing.assert_array_equal(e.beta, q * np.round(tr.beta / q))
    np.testing.assert_array_equal(e.omega, tr.omega)
    np.testing.assert_array_equal(e.beta_dot, tr.beta_dot)
    from furuta_model.excitation import make_excitation

    np.testing.assert_array_equal(e.u, make_excitation("prbs", 1500, 0.002, 0.4, rng=5, hold=0.1, offset=0.0))


def test_one_process_run_stops_cleanly_on_sigint_with_whole_samples(tmp_path) -> None:
    bag = tmp_path / "long"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(44)))
    p = subprocess.Popen([sys.executable, "-m", "furuta_identifier.graph", "run", "--out", str(bag),
                          "--duration", "120"], env=env, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "long.logs" / "graph.log"
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and not (log.is_file() and "progress" in log.read_text()):
            time.sleep(0.05)
        assert log.is_file() and "progress" in log.read_text(), "the graph did not start streaming"
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    left = pids_with(str(bag))
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert not left, "no process left behind"
    assert (bag / "metadata.yaml").is_file(), err
    e = read_experiment(bag)  # one applied voltage per JointState, stamps from 0 without a gap
    assert 0 < e.n < 60000
    msgs = _messages(bag)
    assert len(msgs["/joint_states"]) == len(msgs["/furuta/applied_voltage"]) == e.n
    tr = simulate(PAPER_PARAMS, e.u, ts=0.002, memory=50)
    np.testing.assert_array_equal(e.beta, tr.beta)
    from furuta_model.io.bags import interrupted_note

    assert "interrupted" in (interrupted_note(bag) or "")


def test_one_process_failed_start_names_the_node_and_leaves_nothing(tmp_path) -> None:
    out = tmp_path / "b"
    g = subprocess.run([sys.executable, "-m", "furuta_identifier.graph", "run", "--out", str(out), "--duration", "2",
                        "--sim", "memroy=3"], capture_output=True, text=True, timeout=180,
                       env=dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(45))))
    assert g.returncode == 1
    assert "graph exited with status 2" in g.stderr and "furuta_sim" in g.stderr and "memroy" in g.stderr, g.stderr
    assert not out.exists() and not (tmp_path / "b.logs").exists()
    assert not pids_with(str(out))
