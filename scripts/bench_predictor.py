"""End-to-end latency of the streaming predictor at 500 Hz: measurement published -> prediction received.

    ./run python scripts/bench_predictor.py [--seconds 20] [--mode horizon] [--horizon 50]
        [--model results/qube-twin/result.json --bag bags/qube/<run>] [--window W]

The identifier node runs in its own process (``python -m furuta_identifier.identifier_node``, as
``furuta-graph`` starts it). This process plays a run into it at 500 Hz in real time, as ``furuta-graph
replay`` does (for each sample the loop inputs where the model has a controller in the loop, the
applied voltage, then the JointState stamped k Ts), on the EventsExecutor so that the bench's own CPU
(about half the node's) leaves the node room on two cores, and records when it published each
JointState and when the prediction with that stamp reached its callback. Without ``--bag``, a
noise-free multisine run of the paper's model is replayed (``--model`` then defaults to the paper's
parameters).

Prints (JSON): the core's per-sample cost for the mode alone (CPU mean, p50/p99 wall); end to end the
latency p50/p99/max and the max of each second of the stream (a start-up burst, a stall or a spread
tail), whether every JointState got exactly one prediction and one error, how late this process
published against its own schedule (p99/max: a held-up replay sends a burst), the node's and the
bench's CPU per sample over the stream (start-up excluded), the node's exit and warm-up lines, and the
1-minute load average before the node started, when the stream started and when it ended. Target
(issue 13): p99 <= 5 ms at load <= 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def experiment(bag: str | None, seconds: float):
    """The run to replay (a bag, or the paper's model on a multisine) cut to ``seconds``."""
    from furuta_model import PAPER_PARAMS, simulate
    from furuta_model.experiment import Experiment
    from furuta_model.io.bags import read_experiment

    if bag:
        return read_experiment(bag)
    n = int(seconds / 0.002) + 1
    t = np.arange(n) * 0.002
    u = 0.4 * np.sin(2 * np.pi * 0.7 * t) + 0.2 * np.sin(2 * np.pi * 2.3 * t)
    tr = simulate(PAPER_PARAMS, u)
    zeros = np.zeros(n)
    return Experiment("multisine", 0.002, u, tr.theta, tr.beta, extras={"target_theta": zeros, "target_alpha": zeros,
                                                                         "feedforward": zeros})


def core_cost(exp, model, mode: str, horizon: int, window: int | None = None, n: int = 3000) -> dict[str, float]:
    """Per-sample cost of the core predictor of this mode alone (no ROS)."""
    from furuta_model.io.csv_import import controller_of
    from furuta_model.streaming import make_predictor

    ctrl = controller_of(exp) if model.structure == "physical" and mode != "open_loop" else None
    pr = make_predictor(model, mode, horizon=horizon, controller=ctrl, window=window or None)
    x = exp.extras
    lat = []
    cpu = []
    for k in range(min(n, exp.n)):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        pr.update(k * 0.002, exp.u[k], theta=exp.theta[k], beta=exp.beta[k], target_theta=x["target_theta"][k],
                  target_alpha=x["target_alpha"][k], feedforward=x["feedforward"][k])
        lat.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    a = np.array(lat[200:])
    return {"n": int(a.size), "cpu_ms_per_sample": round(1e3 * float(np.mean(cpu[200:])), 4),
            "p50_ms": round(1e3 * float(np.percentile(a, 50)), 4), "p99_ms": round(1e3 * float(np.percentile(a, 99)), 4)}


def end_to_end(exp, node_params: dict, seconds: float, domain_id: int, refs: bool) -> dict[str, object]:
    """The run cut to ``seconds`` played in real time into the node: for each sample the loop inputs
    (``refs``), the applied voltage, then the JointState (stamp k Ts), as ``furuta-graph replay`` plays
    it; the latency of sample k is from its JointState published to its prediction received here.

    This process spins the EventsExecutor (``furuta_sim_node.qos.make_executor``, as the node does): about
    0.5 ms of CPU a sample here for two messages out and two in (the SingleThreadedExecutor took more
    than the node itself), and on two cores the bench's load is the node's contention. The EventsExecutor cannot pass the message info, so
    "received" is the wall clock when the prediction's callback runs: the middleware's delivery plus
    this process's own dispatch, an upper bound on the delivery time.
    """
    import dataclasses
    import gc
    import tempfile

    import struct

    import rclpy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from furuta_identifier.identifier_node import PREDICTION, PREDICTION_ERROR, REFERENCE_TOPICS
    from furuta_identifier.replay import _cpu_seconds, _node_process, _publish_run, _stop_node
    from furuta_sim_node.qos import APPLIED_VOLTAGE, JOINT_STATES, STREAM, make_executor, use_stream_profile

    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    n = min(exp.n, int(round(seconds / exp.ts)))
    ts = float(exp.ts)
    cut = {f: getattr(exp, f)[:n] for f in ("u", "theta", "beta", "omega", "beta_dot") if getattr(exp, f) is not None}
    run = dataclasses.replace(exp, **cut, extras={c: v[:n] for c, v in exp.extras.items()})  # played as the replay plays it
    sent = np.zeros(n, dtype=np.int64)
    recv = np.zeros(n, dtype=np.int64)
    n_pred = np.zeros(n, dtype=np.int32)  # predictions received per JointState (exactly one expected)
    n_err = np.zeros(n, dtype=np.int32)
    log = Path(tempfile.mkdtemp(prefix="bench_predictor_")) / "identifier.log"
    loads = {"before_start": os.getloadavg()[0]}
    profile = use_stream_profile()  # this process and the node it starts, as the graph's nodes do
    proc = _node_process(node_params, log)
    rclpy.init()
    node = rclpy.create_node("bench_predictor")

    def index(data: bytes) -> int:
        """Sample index of a serialized JointState, from its stamp (raw subscriptions: only the stamp is
        read, so the bench spends as little as it can beside the node)."""
        if len(data) >= 12 and data[0] == 0 and data[1] in (0, 1, 6, 7):  # CDR / final XCDR2: stamp first
            sec, nsec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
        else:
            st = deserialize_message(data, JointState).header.stamp
            sec, nsec = st.sec, st.nanosec
        return int(round((sec + 1e-9 * nsec) / ts))

    def on_pred(data: bytes) -> None:
        now = time.time_ns()
        k = index(data)
        if 0 <= k < n:
            if not n_pred[k]:
                recv[k] = now
            n_pred[k] += 1

    def on_err(data: bytes) -> None:
        k = index(data)
        if 0 <= k < n:
            n_err[k] += 1

    pub_r = [node.create_publisher(Float64, t, STREAM) for t in REFERENCE_TOPICS] if refs else []
    pub_u = node.create_publisher(Float64, APPLIED_VOLTAGE, STREAM)
    pub_j = node.create_publisher(JointState, JOINT_STATES, STREAM)
    node.create_subscription(JointState, PREDICTION, on_pred, STREAM, raw=True)
    node.create_subscription(JointState, PREDICTION_ERROR, on_err, STREAM, raw=True)
    ex = make_executor()
    ex.add_node(node)
    node_cpu = bench_cpu = None
    try:
        deadline = time.monotonic() + 60.0
        while not (pub_j.get_subscription_count() and pub_u.get_subscription_count()
                   and node.count_publishers(PREDICTION) and node.count_publishers(PREDICTION_ERROR)
                   and all(p.get_subscription_count() for p in pub_r)):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"the identifier node did not come up (exit {proc.poll()}); see {log}")
            ex.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 1.0
        while time.monotonic() < settle:
            ex.spin_once(timeout_sec=0.05)
        gc.collect()
        gc.freeze()  # no full collection of this process's start-up objects inside the timed loop
        loads["stream_start"] = os.getloadavg()[0]
        cpu0 = (_cpu_seconds(proc.pid), time.process_time())
        t0 = time.monotonic()
        _publish_run(run, ex, pub_u, pub_r, pub_j, sent, recv, pace="realtime", timeout=30.0, log=log, t0=t0)
        wall = time.monotonic() - t0
        end = time.monotonic() + 5.0
        while time.monotonic() < end and (np.count_nonzero(n_pred) < n or np.count_nonzero(n_err) < n):
            ex.spin_once(timeout_sec=0.05)
        linger = time.monotonic() + 0.3  # a late duplicate would show here
        while time.monotonic() < linger:
            ex.spin_once(timeout_sec=0.05)
        c1 = _cpu_seconds(proc.pid)
        node_cpu = None if cpu0[0] is None or c1 is None else c1 - cpu0[0]
        bench_cpu = time.process_time() - cpu0[1]
        loads["stream_end"] = os.getloadavg()[0]
    finally:
        _stop_node(proc)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    got = recv > 0
    lat = (recv[got] - sent[got]) * 1e-6
    # how late this process published each JointState against its 500 Hz schedule: a held-up replay
    # sends the late samples back to back, and the node's queue behind such a burst is latency too
    late = (sent.astype(np.float64) - sent[0] - np.arange(n) * ts * 1e9) * 1e-6
    per_s = int(round(1.0 / ts))  # where in the stream the tail is: a start-up burst, a stall, or spread
    by_second = " ".join(f"{((recv[i:i + per_s] - sent[i:i + per_s])[got[i:i + per_s]] * 1e-6).max():.1f}"
                         if got[i:i + per_s].any() else "-" for i in range(0, n, per_s))
    exit_line = [ln for ln in log.read_text().splitlines() if "predictions for" in ln]
    warm = [ln.split("]: ", 1)[-1] for ln in log.read_text().splitlines() if "warmed up" in ln]

    def ms(q: float) -> float | None:
        return round(float(np.percentile(lat, q)), 3) if lat.size else None

    return {"joint_states_sent": n, "predictions_received": int(got.sum()),
            "exactly_one_prediction_and_error_each": bool(np.all(n_pred == 1) and np.all(n_err == 1)),
            "wall_s": round(wall, 2), "p50_ms": ms(50), "p99_ms": ms(99), "max_ms": round(float(lat.max()), 3) if lat.size else None,
            "max_ms_by_second": by_second,
            "publish_late_p99_ms": round(float(np.percentile(late, 99)), 3),
            "publish_late_max_ms": round(float(late.max()), 3),
            "node_cpu_ms_per_sample": None if node_cpu is None else round(1e3 * node_cpu / n, 3),
            "bench_cpu_ms_per_sample": None if bench_cpu is None else round(1e3 * bench_cpu / n, 3),
            "node": exit_line[-1] if exit_line else None, "node_warm_up": warm[-1] if warm else None,
            "node_log": str(log), "fastdds_profile": profile, "load_avg_1min": loads}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--mode", default="horizon", choices=["open_loop", "horizon", "closed_loop"])
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--model", default=None, help="result.json (default: the paper's parameters)")
    ap.add_argument("--bag", default=None, help="run to replay (default: a simulated multisine)")
    ap.add_argument("--on-lag", default="hold_order", choices=["catch_up", "hold_order"],
                    help="the node's on_lag (hold_order: every measurement predicted, so every latency counted)")
    ap.add_argument("--window", type=int, default=0, help="the node's state-estimation window (0: the mode's default)")
    ap.add_argument("--domain-id", type=int, default=92)
    a = ap.parse_args(argv)

    from furuta_model import PAPER_PARAMS
    from furuta_model.io.results import IdentifiedModel, load_model

    model = load_model(a.model) if a.model else IdentifiedModel.paper(PAPER_PARAMS)
    exp = experiment(a.bag, a.seconds)
    refs = model.structure == "physical" and a.mode != "open_loop"
    node_params = {"mode": a.mode, "horizon": a.horizon, "pairing": "order", "on_lag": a.on_lag, "window": a.window}
    if a.model:
        node_params["model"] = a.model
    if a.bag and refs:
        node_params["controller_file"] = os.path.join(a.bag, "controller.toml")
    out = {"mode": a.mode, "horizon": a.horizon, "model": model.describe(), "run": exp.name,
           "window": a.window or "default", "core": core_cost(exp, model, a.mode, a.horizon, a.window),
           "end_to_end": end_to_end(exp, node_params, a.seconds, a.domain_id, refs)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
