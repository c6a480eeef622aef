"""Publish rate and jitter of the simulator node in realtime mode (``furuta_sim`` in its own process).

    ./run python scripts/bench_sim_node.py [--seconds 20] [--rate 500]

A subscriber in this process records the receive time of every /joint_states message and its
header stamp. Reported: messages per wall second, the receive-period p50/p99/max (it includes this
subscriber's own scheduling jitter, so it is an upper bound on the node's), lost stamps (gaps in
k = stamp / ts), and how far simulation time fell behind wall time (timer overruns are not caught up:
the simulator steps once per timer tick). Figures depend on machine load: quote them with the load.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--domain-id", type=int, default=90)
    a = ap.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from furuta_sim_node import qos

    env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain_id))
    os.environ["ROS_DOMAIN_ID"] = str(a.domain_id)
    sim = subprocess.Popen([sys.executable, "-m", "furuta_sim_node.sim_node", "--ros-args", "-p",
                            f"rate_hz:={a.rate}", "-p", "wait_for_subscribers:=1", "-p", "command_timeout:=1000.0"],
                           env=env, stderr=subprocess.DEVNULL)
    rclpy.init()
    node = Node("bench_sim")
    recv: list[float] = []
    stamps: list[int] = []

    def cb(m: JointState) -> None:
        recv.append(time.perf_counter())
        stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)

    node.create_subscription(JointState, qos.JOINT_STATES, cb, qos.STREAM)
    from std_msgs.msg import Float64
    node.create_subscription(Float64, qos.APPLIED_VOLTAGE, lambda m: None, qos.STREAM)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        end = time.monotonic() + 30
        while not recv and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        t_end = time.perf_counter() + a.seconds
        while time.perf_counter() < t_end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        sim.send_signal(2)
        sim.wait(timeout=20)
        node.destroy_node()
        rclpy.try_shutdown()
    r = np.array(recv)
    k = np.round(np.array(stamps) / (1e9 / a.rate)).astype(np.int64)
    per = np.diff(r)
    wall = r[-1] - r[0]
    out = {
        "messages": int(r.size), "wall_s": round(wall, 3), "rate_hz": round((r.size - 1) / wall, 2),
        "period_ms_p50": round(1e3 * float(np.percentile(per, 50)), 4),
        "period_ms_p99": round(1e3 * float(np.percentile(per, 99)), 4),
        "period_ms_max": round(1e3 * float(per.max()), 4),
        "lost_stamps": int((k[-1] - k[0] + 1) - k.size),
        "sim_time_behind_wall_s": round(wall - (k[-1] - k[0]) / a.rate, 4),
        "load_avg_1min": os.getloadavg()[0],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
