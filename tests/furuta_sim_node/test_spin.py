"""The node processes' one life cycle (furuta_sim_node.spin.run_node), each case in its own process."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from furuta_sim_node import qos

NODE = textwrap.dedent("""
    import os, sys, time
    import rclpy
    from rclpy.node import Node
    from furuta_sim_node import qos
    from furuta_sim_node.spin import run_node

    case = sys.argv[1]

    def make():
        if case == "bad":
            raise ValueError("voltage_limit must be positive")
        # the profile is in place before rclpy.init, and rclpy runs without its own signal handlers
        print("profile", os.environ.get(qos.PROFILE_ENV), "ok", rclpy.ok(), flush=True)
        n = Node("spin_probe")
        n.ticks = 0
        def tick():
            n.ticks += 1
        n.create_timer(0.01, tick)
        return n

    def spin(executor, node, stop):
        if case == "interrupt":
            raise KeyboardInterrupt
        print("spinning", type(executor).__name__, flush=True)
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        print("stopped by", stop.signum, "after", node.ticks > 0, flush=True)
        return 7

    def finish(node):
        print("finish", node.get_name(), "context ok", rclpy.ok(), flush=True)

    sys.exit(run_node("probe", make, None, spin, finish=finish, interrupted=130))
""")


def _start(case: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", NODE, case], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def test_refused_start_exits_2_with_the_reason():
    p = _start("bad")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2, err
    assert "probe: invalid parameters: voltage_limit must be positive" in err and "spinning" not in out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_loop_between_callbacks_then_finish_and_shutdown(sig):
    env = {k: v for k, v in os.environ.items() if k != qos.PROFILE_ENV}
    p = _start("spin", env)
    try:
        t0 = time.monotonic()
        line = p.stdout.readline()
        while "spinning" not in line and time.monotonic() - t0 < 60:
            line = p.stdout.readline()
        assert "spinning" in line
        time.sleep(0.3)
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 7, err  # the loop's own status
    assert f"stopped by {int(sig)} after True" in out
    assert "finish spin_probe context ok True" in out  # finish runs before the context goes


def test_profile_and_executor_are_the_graphs():
    env = {k: v for k, v in os.environ.items() if k != qos.PROFILE_ENV}
    p = _start("spin", env)
    try:
        head = [p.stdout.readline(), p.stdout.readline()]
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert head[0].split() == ["profile", qos.STREAM_PROFILE, "ok", "True"]
    try:
        from rclpy.experimental import EventsExecutor  # noqa: F401
        want = "EventsExecutor"
    except ImportError:
        want = "SingleThreadedExecutor"
    assert head[1].split()[1] == want


def test_an_interrupted_loop_returns_its_status_and_still_finishes():
    p = _start("interrupt")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "finish spin_probe" in out
