"""Per-sample latency of the streaming predictor at 500 Hz.

    ./run python scripts/bench_predictor.py [--seconds 20]

Two figures: (1) the core's :class:`furuta_model.streaming.StreamingPredictor.update` alone, timed
over 20,000 samples; (2) the identifier node in this process, fed by ``furuta_sim`` (realtime, 500 Hz,
its own process, driven by a multisine): time from the JointState callback's entry to both
predictions published, p50/p99/max, and predictions vs JointStates received. Target: p99 < 1 ms.
Figures depend on load (quoted in the output).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def core_latency(n: int = 20000) -> dict[str, float]:
    from furuta_model import PAPER_PARAMS, simulate
    from furuta_model.streaming import StreamingPredictor

    u = 0.4 * np.sin(2 * np.pi * 0.7 * np.arange(n) * 0.002)
    tr = simulate(PAPER_PARAMS, u)
    sp = StreamingPredictor(PAPER_PARAMS)
    lat = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        sp.update(k * 0.002, u[k], theta=tr.theta[k], beta=tr.beta[k], omega=tr.omega[k], beta_dot=tr.beta_dot[k])
        lat[k] = time.perf_counter() - t0
    return {"n": n, "p50_ms": round(1e3 * float(np.percentile(lat, 50)), 4),
            "p99_ms": round(1e3 * float(np.percentile(lat, 99)), 4), "max_ms": round(1e3 * float(lat.max()), 4)}


def node_latency(seconds: float, domain_id: int) -> dict[str, float]:
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from furuta_identifier.identifier_node import IdentifierNode

    env = dict(os.environ)
    py = sys.executable
    sim = subprocess.Popen([py, "-m", "furuta_sim_node.sim_node", "--ros-args", "-p", "command_timeout:=1000.0"],
                           env=env, stderr=subprocess.DEVNULL)
    exc = subprocess.Popen([py, "-m", "furuta_sim_node.excite_node", "--ros-args", "-p", f"duration:={seconds + 5}"],
                           env=env, stderr=subprocess.DEVNULL)
    rclpy.init()
    node = IdentifierNode()
    n_js = [0]
    from sensor_msgs.msg import JointState

    node.create_subscription(JointState, "/joint_states", lambda m: n_js.__setitem__(0, n_js[0] + 1), 1000)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        end = time.monotonic() + 30
        while node.n_predictions == 0 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        node.latencies.clear()
        n0, j0 = node.n_predictions, n_js[0]
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        s = node.latency_stats()
        out = {"predictions": node.n_predictions - n0, "joint_states": n_js[0] - j0,
               "p50_ms": round(1e3 * s["p50"], 4), "p99_ms": round(1e3 * s["p99"], 4),
               "max_ms": round(1e3 * s["max"], 4), "resets": node.predictor.n_resets}
    finally:
        for p in (exc, sim):
            p.send_signal(2)
            p.wait(timeout=20)
        node.destroy_node()
        rclpy.try_shutdown()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--domain-id", type=int, default=92)
    a = ap.parse_args()
    out = {"core": core_latency(), "node": node_latency(a.seconds, a.domain_id), "load_avg_1min": os.getloadavg()[0]}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
