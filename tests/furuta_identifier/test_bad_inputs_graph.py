"""Adversarial cases for ``furuta-graph`` (issue 15): isolation, atomic --out, failed starts, Ctrl-C."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from furuta_identifier import graph_guard
from furuta_sim_node.testing import pids_with

pytestmark = pytest.mark.ros


def _graph(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "furuta_identifier.graph", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})


def test_graph_duration_zero_fails_fast_and_leaves_nothing(tmp_path) -> None:
    out = tmp_path / "b"
    t0 = time.monotonic()
    g = _graph("run", "--out", str(out), "--duration", "0")
    _, err = g.communicate(timeout=60)
    assert g.returncode == 1 and "--duration must be > 0" in err
    assert time.monotonic() - t0 < 5.0
    assert not out.exists() and not (tmp_path / "b.logs").exists()


def test_graph_bad_sim_value_gives_the_reason_and_removes_what_it_made(tmp_path) -> None:
    out = tmp_path / "b"
    g = _graph("run", "--out", str(out), "--duration", "2", "--sim", "voltage_limit=-3")
    _, err = g.communicate(timeout=120)
    assert g.returncode == 1
    assert "voltage_limit must be > 0" in err, err  # the child's reason, on the supervisor's stderr
    assert not out.exists() and not (tmp_path / "b.logs").exists(), "the corrected rerun would fail"
    assert not pids_with(str(out))


def test_graph_child_failing_at_start_gives_its_reason_and_removes_what_it_made(tmp_path) -> None:
    out = tmp_path / "b"
    # not a simulator setting the supervisor checks: the simulator node itself refuses it at start
    # a process per node (the one-process graph: test_graph_host.py)
    g = _graph("run", "--out", str(out), "--duration", "2", "--sim", "memroy=3", "--processes", "per-node")
    _, err = g.communicate(timeout=180)
    assert g.returncode == 1
    assert "sim exited with status 2" in err and "memroy" in err, err  # the child's reason, on stderr
    assert not out.exists() and not (tmp_path / "b.logs").exists()
    assert not pids_with(str(out))


def test_graph_out_is_claimed_atomically(tmp_path) -> None:
    out = tmp_path / "b"
    with graph_guard.claim_out(out):  # as a first run that has just claimed it
        g = _graph("run", "--out", str(out), "--duration", "1")
        _, err = g.communicate(timeout=60)
    assert g.returncode == 1 and "being written by another furuta-graph run" in err
    assert not out.exists()


def test_graph_refuses_a_domain_held_by_another_graph(tmp_path) -> None:
    dom, fd = graph_guard.hold_domain(None)  # a free domain, held as a live graph holds it
    try:
        g = _graph("run", "--out", str(tmp_path / "b"), "--duration", "1", "--domain-id", str(dom))
        _, err = g.communicate(timeout=60)
    finally:
        graph_guard.release_domain(fd)
    assert g.returncode == 1 and f"ROS domain {dom} is in use by another furuta graph" in err
    assert not (tmp_path / "b").exists()


def test_graph_picks_a_free_domain_and_says_which(tmp_path) -> None:
    dom, fd = graph_guard.hold_domain(None)
    try:
        g = _graph("run", "--out", str(tmp_path / "b"), "--duration", "0.5", env={"ROS_DOMAIN_ID": str(dom)})
        _, err = g.communicate(timeout=180)
    finally:
        graph_guard.release_domain(fd)
    assert f"ROS domain {dom} is in use by another furuta graph" in err and "running on domain" in err
    assert g.returncode == 0, err


@pytest.mark.parametrize("processes, log_name", [("per-node", "record.log"), ("one", "graph.log")])
def test_triple_ctrl_c_does_not_claim_children_stopped_while_they_live(tmp_path, processes, log_name) -> None:
    out = tmp_path / "b"
    g = _graph("run", "--out", str(out), "--duration", "30", "--processes", processes)
    log = tmp_path / "b.logs" / log_name
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and not (log.is_file() and "matched" in log.read_text()):
        time.sleep(0.1)
    assert log.is_file(), "the graph did not start"
    for _ in range(3):
        g.send_signal(signal.SIGINT)
        time.sleep(0.3)
    _, err = g.communicate(timeout=120)
    assert g.returncode == 130, err
    alive = pids_with(str(out))
    if "every child stopped" in err:
        assert not alive, f"said every child stopped while {alive} live: {err}"
    else:
        assert "still alive" in err
    for pid in alive:  # never leave a stray simulator behind a failed test
        os.kill(pid, signal.SIGKILL)
    assert not alive
    # the bag holds part of the experiment: it says so, and readers report it
    from furuta_model.io.bags import interrupted_note

    if (out / "metadata.yaml").is_file():
        assert interrupted_note(out) and "interrupted" in interrupted_note(out), err


CONFIG = Path(__file__).resolve().parents[2] / "src" / "furuta_identifier" / "config"


def test_node_refuses_a_parameter_it_does_not_have_listing_those_it_has(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "furuta_sim_node.sim_node", "--ros-args", "-p", "voltage_limt:=5.0"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "no parameter(s) voltage_limt" in r.stderr and "voltage_limit" in r.stderr
    assert "samples published" not in r.stderr  # it never started simulating


def test_identifier_node_params_honoured_key_by_key_and_memory_full_does_not_kill_it(tmp_path) -> None:
    node = [sys.executable, "-m", "furuta_identifier.identifier_node", "--ros-args"]
    # default.yaml is an identification config, not the node's parameter file: refused, naming both
    r = subprocess.run(node + ["--params-file", str(CONFIG / "default.yaml")], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "w_theta" in r.stderr and "config:=FILE" in r.stderr and "train_bags" in r.stderr
    # its own parameter file is accepted key by key, and memory: full keeps the node alive
    p = subprocess.Popen(node + ["--params-file", str(CONFIG / "identifier.yaml"), "-p", "memory:=full",
                                 "-p", "predict:=false"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path)
    try:
        time.sleep(8.0)
        assert p.poll() is None, p.communicate()[1]
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    assert "InvalidParameterTypeException" not in err and "invalid parameters" not in err


def test_lockstep_bag_is_logged_in_simulation_time_with_offered_qos_and_type_hashes(tmp_path) -> None:
    import numpy as np
    import yaml
    from rosbags.rosbag2 import Reader

    from furuta_model.io import bag_repair
    from furuta_model.io.bags import read_experiment

    out = tmp_path / "b"
    g = _graph("run", "--out", str(out), "--duration", "1")
    _, err = g.communicate(timeout=240)
    assert g.returncode == 0, err
    with Reader(out) as r:
        logs: dict[str, list[int]] = {}
        for conn, t, _ in r.messages():
            logs.setdefault(conn.topic, []).append(t)
    e = read_experiment(out)
    stamps = e.source["t0_ns"] + np.rint(np.arange(e.n) * e.ts * 1e9)
    # JointStates at their stamps (simulation time from 0, not 1970 against wall-clock receive times)
    np.testing.assert_array_equal(np.asarray(logs["/joint_states"]), stamps)
    # every other message 1 ns after the sample it followed, on the same timeline
    for t in [t for t in logs if t != "/joint_states"]:  # the commands may travel in blocks
        lt = np.asarray(logs[t])
        assert lt.min() >= 0 and lt.max() <= stamps[-1] + 1 and (np.diff(lt) >= 0).all(), t
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy"
    for t in info["topics_with_message_count"]:
        assert t["topic_metadata"]["offered_qos_profiles"][0]["history"] == "keep_all"
    scan = bag_repair._scan_mcap(out / "b.mcap")
    assert all(c["metadata"]["topic_type_hash"].startswith("RIHS01_") for c in scan.channels.values())
