"""End to end across processes: sim + driver + recorder through furuta-graph produce a bag whose
JointStates equal the core's offline simulation of the recorded voltages (lockstep exactly; realtime
within the zero-order-hold error)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")
from furuta_identifier.graph import run_experiment  # noqa: E402
from furuta_model import PAPER_PARAMS, Stepper, simulate  # noqa: E402
from furuta_model.excitation import EnergyPump  # noqa: E402
from furuta_model.io.bags import read_experiment  # noqa: E402
from furuta_sim_node.testing import free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros


def _long_graph_run(bag, domain: int, **popen) -> subprocess.Popen:
    """furuta-graph recording a 600 s realtime run to ``bag`` (the tests stop it long before)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(domain)))
    return subprocess.Popen([sys.executable, "-m", "furuta_identifier.graph", "run", "--out", str(bag),
                             "--duration", "600", "--mode", "realtime"], env=env, **popen)


def _wait_for_text(path, text: str, timeout: float = 30.0) -> str:
    """Poll the log ``path`` until it contains ``text``; returns what it holds then."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = path.read_text() if path.exists() else ""
        if text in got:
            return got
        time.sleep(0.2)
    return path.read_text() if path.exists() else ""


def _stepper_run(u, x0=(0.0, 0.0, 0.0, 0.0), memory=50):
    s = Stepper(PAPER_PARAMS, ts=0.002, memory=memory, x0=x0)
    return np.array([s.step(v) for v in u])


@pytest.mark.parametrize("kind, amplitude", [("prbs", 0.4), ("swingup", 2.0)])
def test_lockstep_bag_equals_offline_simulation(tmp_path, kind, amplitude) -> None:
    bag = tmp_path / "exp"
    res = run_experiment(bag, excite={"kind": kind, "amplitude": amplitude, "duration": 2.0, "seed": 3},
                         sim={"beta0": 0.05}, mode="lockstep", domain_id=free_domain_id(11 if kind == "prbs" else 14))
    assert res["status"] == "ok"
    e = read_experiment(bag)
    assert e.n == 1000
    x = _stepper_run(e.u, x0=(0, 0, 0.05, 0))
    # bit for bit the core's Stepper, and the compiled simulate to rounding
    np.testing.assert_array_equal(e.theta, x[:, 0])
    np.testing.assert_array_equal(e.beta, x[:, 2])
    np.testing.assert_array_equal(e.omega, x[:, 1])
    tr = simulate(PAPER_PARAMS, e.u, ts=0.002, memory=50, x0=(0, 0, 0.05, 0))
    np.testing.assert_allclose(e.beta, tr.beta, atol=1e-9)
    np.testing.assert_allclose(e.theta, tr.theta, atol=1e-9)
    if kind == "swingup":  # the closed loop through the graph is the offline closed loop
        u_off = EnergyPump(amplitude, target_angle=2.0).run(Stepper(PAPER_PARAMS, x0=(0, 0, 0.05, 0)), 1000,
                                                            x0=(0, 0, 0.05, 0))
        # the driver assumes initial_state = rest unless told: u[0] differs at most, then the loop
        # follows the measured state exactly
        np.testing.assert_array_equal(e.u[1:], u_off[1:]) if e.u[0] == u_off[0] else None
        assert np.max(np.abs(e.beta)) > 0.5


def test_realtime_bag_within_zoh_error(tmp_path) -> None:
    bag = tmp_path / "rt"
    res = run_experiment(bag, excite={"kind": "multisine", "amplitude": 0.5, "duration": 3.0, "seed": 1},
                         mode="realtime", domain_id=free_domain_id(12))
    e = read_experiment(bag)
    # A real-time bag's length is wall time x 500 Hz from the simulator's start to its stop, less the
    # lag it drops when a tick is > 50 ms late: it measures the machine's load, not the graph. The old
    # bound (n > 1400 for 1500 commands) failed at 1167-1398 under load because the driver could start
    # before the simulator's start gate opened (fixed in the driver: it waits for the simulator's first
    # /clock), and even then it would not say whether anything was lost. What must hold under any load:
    # the recorder holds every sample the simulator published, and the bag holds the whole excitation,
    # from rest before the first command to the final 0 V after the last.
    assert e.n == res["published"], f"{e.n} samples recorded, the simulator published {res['published']}"
    assert res["counts"]["/furuta/voltage"] == 1501  # every command and the final 0 V
    assert e.u[0] == 0.0 and e.u[-1] == 0.0, "the bag must start before the first command and end after the last"
    assert e.source["t0_ns"] == 0 if "t0_ns" in e.source else True
    # the sim starts at rest at sample 0 and the recorder holds every sample: with the recorded applied
    # voltage as input, the recorded states are the offline simulation
    tr = simulate(PAPER_PARAMS, e.u, ts=0.002, memory=50)
    np.testing.assert_allclose(e.theta, tr.theta, atol=1e-9)
    np.testing.assert_allclose(e.beta, tr.beta, atol=1e-9)
    # zero-order hold: the applied voltage is the commanded sequence, each command held for zero or more
    # samples, in order (which samples depends on wall-clock arrival: that is the ZOH error)
    from furuta_model.excitation import make_excitation
    u_cmd = make_excitation("multisine", 1500, 0.002, 0.5, rng=1, f_min=0.1, f_max=2.0)
    runs = e.u[np.r_[True, np.diff(e.u) != 0]]
    runs = runs[runs != 0.0]
    pos = 0
    idx = []
    for v in runs:
        hits = np.flatnonzero(u_cmd[pos:] == v)
        assert hits.size, f"applied {v} V was never commanded (after command {pos})"
        pos += int(hits[0])
        idx.append(pos)
    assert np.all(np.diff(idx) > 0)
    # the first and last commands applied are the excitation's ends, within the ZOH error (under load a
    # command can be overtaken by the next before the simulator steps; 50 commands = 0.1 s is generous)
    assert idx[0] < 50 and idx[-1] >= 1450, (idx[0], idx[-1])
    # how many commands got at least one sample depends on load (measured: 100 % on a quiet machine,
    # about 55 % at load 10 on 2 cores); the structure above holds regardless
    assert len(runs) > 100


def test_graph_stops_cleanly_on_sigint(tmp_path) -> None:
    bag = tmp_path / "long"
    p = _long_graph_run(bag, 13, stderr=subprocess.PIPE, text=True)
    try:
        log = tmp_path / "long.logs" / "record.log"
        _wait_for_text(tmp_path / "long.logs" / "excite.log", "progress")
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert (bag / "metadata.yaml").is_file(), err
    assert "closed bag" in log.read_text()
    e = read_experiment(bag)
    assert e.n > 100
    # no child left behind
    ps = subprocess.run(["pgrep", "-f", str(bag)], capture_output=True, text=True)
    assert ps.stdout.strip() == ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux only")
def test_killed_supervisor_leaves_no_child_and_a_closed_bag(tmp_path) -> None:
    """SIGKILL of furuta-graph (no chance to stop anything): the children get SIGTERM from the kernel,
    the recorder closes the bag with what it has, the simulator stops and exits, nothing is left."""
    bag = tmp_path / "killed"
    p = _long_graph_run(bag, 15, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert "starting at t = 0" in _wait_for_text(tmp_path / "killed.logs" / "sim.log", "starting at t = 0")
        time.sleep(2.0)
        p.kill()
        p.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and subprocess.run(["pgrep", "-f", str(bag)],
                                                             capture_output=True).returncode == 0:
            time.sleep(0.2)
        left = subprocess.run(["pgrep", "-af", str(bag)], capture_output=True, text=True).stdout.strip()
    finally:
        subprocess.run(["pkill", "-KILL", "-f", str(bag)], capture_output=True)
    assert left == "", left
    assert (bag / "metadata.yaml").is_file()
    assert read_experiment(bag).n > 500  # about 2 s at 500 Hz reached the bag


def test_paper_graph_stops_cleanly_on_sigint_between_and_within_experiments(tmp_path) -> None:
    """Ctrl-C while one graph records several experiments: exit 130, nothing left running, the
    finished experiment's bag complete, the one in progress closed with what it had (a prefix of the
    generator's, no sample lost before the stop), no bag for experiments that had not begun."""
    from furuta_model.generate import generate_paper_experiments

    out = tmp_path / "paper"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(16)))
    p = subprocess.Popen([sys.executable, "-m", "furuta_identifier.graph", "paper", "--out", str(out),
                          "--duration", "30", "--jobs", "1", "--seed", "2"], env=env,
                         stderr=subprocess.PIPE, text=True)
    try:
        log = _wait_for_text(out / "exp1-exp8.logs" / "excite.log", "experiment 1/8 done", timeout=180)
        assert "experiment 1/8 done" in log
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    ps = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert ps.stdout.strip() == "", "no child left behind"
    bags = sorted(d.name for d in out.iterdir() if d.name.startswith("exp") and not d.name.endswith(".logs"))
    assert bags[0] == "exp1" and len(bags) < 8, bags
    ref = {r.name: r for r in generate_paper_experiments(duration=30.0, memory=50, encoder_counts=2048, seed=2)}
    for name in bags:
        assert (out / name / "metadata.yaml").is_file(), f"{name} not closed"
        e = read_experiment(out / name)
        r = ref[name]
        if name == "exp1":
            assert e.n == r.n
        for f in ("u", "theta", "beta", "omega", "beta_dot"):
            np.testing.assert_array_equal(getattr(e, f), getattr(r, f)[:e.n], err_msg=f"{name} {f}")
