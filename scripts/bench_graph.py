"""Steps per second of wall time for the lockstep graph (simulator + driver + recorder as processes),
with the machine's load, and with ``--profile`` where a step's time goes.

    ./run python scripts/bench_graph.py                          # 8 x 30 s open loop, blocks of 500, 2 graphs
    ./run python scripts/bench_graph.py --experiments 1 --jobs 1 # one 30 s experiment
    ./run python scripts/bench_graph.py --profile                # + strict and windowed handshakes, per-node costs

Each run goes through :func:`furuta_identifier.graph.run_sequences` (what ``furuta-graph paper``
runs): one graph started once per job, the simulator reset between experiments, a bag per
experiment, every bag's counts checked. Printed: steps/s over the whole run (start of the children
to the last bag closed) and over the stream alone (the driver's first voltage to its last
experiment stepped), each node's CPU per step (``/proc``, at the end of the stream), the samples whose
write waited for a full keep-all history (back-pressure from the recorder), and ``os.getloadavg()``
before and after (the machine is shared: quote the load with any figure).

``--profile`` adds the same graph with one voltage per message (``--block 1``), strictly k+1 after
JointState k (``--window 1``, the closed-loop handshake) and with 50 in flight (the old default),
and in-process costs of the pieces: the model step, serialisation, one publish, one executor
dispatch of a raw message, one bag write.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def _stream_seconds(log: Path) -> float | None:
    """The driver's own stream time: from its ``done: N samples in X s wall`` line."""
    try:
        m = re.search(r"done: \d+ samples in ([0-9.]+) s wall", log.read_text())
    except OSError:
        return None
    return float(m.group(1)) if m else None


def _waited(log: Path) -> str:
    try:
        m = re.search(r"samples published \((.*)\)", log.read_text())
    except OSError:
        return "?"
    return m.group(1) if m else "?"


def graph_run(n_exp: int, duration: float, block: int, window: int, jobs: int, tmp: Path, tag: str,
              domain: int) -> dict:
    """n_exp open-loop multisine experiments through ``jobs`` graphs; returns the figures."""
    from furuta_identifier.graph import run_sequences
    from furuta_model.excitation import make_excitation, n_samples

    n = n_samples(duration, 0.002)
    files = []
    for i in range(n_exp):
        f = tmp / f"{tag}_u{i}.npy"
        np.save(f, make_excitation("multisine", n, 0.002, 0.5, rng=i, f_min=0.1, f_max=2.0))
        files.append(f)
    shares = [list(range(n_exp))[j * n_exp // jobs:(j + 1) * n_exp // jobs] for j in range(jobs)]
    shares = [s for s in shares if s]
    results: list[dict] = [{} for _ in shares]
    load0 = _load()
    t0 = time.monotonic()

    def one(j: int) -> None:
        idx = shares[j]
        results[j] = run_sequences([tmp / f"{tag}_exp{i}" for i in idx], [files[i] for i in idx],
                                   block=block, window=window, domain_id=domain + j, label=f"{tag}{j}: ")

    threads = [threading.Thread(target=one, args=(j,)) for j in range(len(shares))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.monotonic() - t0
    steps = n * n_exp
    stream = [_stream_seconds(Path(r["log_dir"]) / "excite.log") for r in results]
    cpu: dict[str, float] = {}
    cpu_stream: dict[str, float] = {}
    stream_steps = 0
    for r in results:
        first = r["cpu_at_first_progress"]
        stream_steps += n * len(r["bags"]) - first.get("steps", 0)
        for k, v in r["cpu_s"].items():
            cpu[k] = cpu.get(k, 0.0) + (v or 0.0)
            cpu_stream[k] = cpu_stream.get(k, 0.0) + (v or 0.0) - (first.get(k) or 0.0)
    return {"steps": steps, "wall": wall, "recorded": max(r["recorded_s"] for r in results),
            "stream": max(s or float("nan") for s in stream), "cpu": cpu, "load0": load0, "load1": _load(),
            "cpu_stream": {k: v / max(stream_steps, 1) for k, v in cpu_stream.items()},
            "waited": "; ".join(_waited(Path(r["log_dir"]) / "sim.log") for r in results)}


def report(name: str, r: dict) -> None:
    us = {k: 1e6 * v / r["steps"] for k, v in r["cpu"].items()}
    print(f"{name}: {r['steps']} steps, {r['steps'] / r['wall']:.0f} steps/s of wall time over the whole run "
          f"({r['wall']:.1f} s: start, discovery, stream, last bag closed, stop), "
          f"{r['steps'] / r['stream']:.0f} steps/s while streaming ({r['stream']:.1f} s); "
          f"{r['steps'] / r['wall'] * 0.002:.1f}x real time overall")
    print("    CPU per step while streaming (from the driver's first progress line on): " + ", ".join(
        f"{k} {1e6 * v:.0f} us" for k, v in sorted(r["cpu_stream"].items()))
          + f"; wall per streamed step {1e6 * r['stream'] / r['steps']:.0f} us")
    print("    CPU per step over the whole run (start-up included): "
          + ", ".join(f"{k} {v:.0f} us" for k, v in sorted(us.items())) + f"; writes waited: {r['waited']}")
    print(f"    load (1/5/15 min) before {r['load0']}, after {r['load1']}")


def micro(n: int = 4000) -> None:
    """In-process costs of one step's pieces (the same code the nodes run)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from furuta_model import PAPER_PARAMS, Stepper
    from furuta_model.io.bags import BagWriter, _JointStateTemplate, float64_cdr
    from furuta_sim_node import qos
    from furuta_sim_node.engine import SimConfig, SimEngine

    def per(fn, reps: int = n) -> float:
        """Best of three (the machine is shared: the minimum is the cost, the rest is other load)."""
        fn(min(reps, 500))  # warm up (the compiled kernel loads from numba's cache on first use)
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            fn(reps)
            best = min(best, time.perf_counter() - t)
        return 1e6 * best / reps

    rows = []
    st = Stepper(PAPER_PARAMS)
    rows.append(("model: Stepper.step", per(lambda r: [st.step(0.3) for _ in range(r)])))
    eng = SimEngine(SimConfig(mode="lockstep", encoder_counts=2048))

    def engine_steps(r: int) -> None:
        for _ in range(r):
            eng.command(0.3)
            eng.step()
    rows.append(("model: SimEngine command + step (Stepper, sensors)", per(engine_steps)))
    eng2 = SimEngine(SimConfig(mode="lockstep", encoder_counts=2048))
    u = np.full(500, 0.3)

    def blocks(r: int) -> None:
        eng2.reset()
        for _ in range(max(r // 500, 1)):
            eng2.step_block(u)
    rows.append(("model: SimEngine.step_block, per sample (compiled, 30 s history)", per(blocks, 15000)))
    tmpl = _JointStateTemplate(qos.JOINT_NAMES)
    rows.append(("serialise: JointState CDR bytes (template)", per(lambda r: [tmpl(k, 0.1, 0.2, 0.3, 0.4) for k in range(r)])))
    rclpy.init()
    node = rclpy.create_node("bench_micro")
    pj = node.create_publisher(JointState, "/bench/js", qos.STREAM)
    pf = node.create_publisher(Float64, "/bench/f", qos.STREAM)
    js = JointState()
    js.name = list(qos.JOINT_NAMES)

    def msg_pub(r: int) -> None:
        for k in range(r):
            js.header.stamp.nanosec = k
            js.position = [0.1, 0.2]
            js.velocity = [0.3, 0.4]
            pj.publish(js)
    rows.append(("publish: JointState message object (rclpy converts + serialises)", per(msg_pub)))
    rows.append(("publish: JointState as CDR bytes", per(lambda r: [pj.publish(tmpl(k, 0.1, 0.2, 0.3, 0.4)) for k in range(r)])))
    rows.append(("publish: Float64 message object", per(lambda r: [pf.publish(Float64(data=0.3)) for _ in range(r)])))
    rows.append(("publish: Float64 as CDR bytes", per(lambda r: [pf.publish(float64_cdr(0.3)) for _ in range(r)])))
    raw = tmpl(0, 0.1, 0.2, 0.3, 0.4)
    rows.append(("deserialise: JointState bytes -> message (a reader that is not raw)",
                 per(lambda r: [deserialize_message(raw, JointState) for _ in range(r)])))
    for name, make in (("SingleThreadedExecutor", lambda: SingleThreadedExecutor()),
                       ("EventsExecutor", lambda: qos.make_executor())):
        got = []
        sub = node.create_subscription(Float64, "/bench/x", lambda d: got.append(d), qos.STREAM, raw=True)
        px = node.create_publisher(Float64, "/bench/x", qos.STREAM)
        ex = make()
        ex.add_node(node)
        end = time.monotonic() + 5
        while px.get_subscription_count() < 1 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        m = 2000
        for _ in range(m):
            px.publish(float64_cdr(0.3))
        t = time.perf_counter()
        end = time.monotonic() + 20
        while len(got) < m and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        dt = time.perf_counter() - t
        rows.append((f"take + dispatch one raw message: {name}", 1e6 * dt / max(len(got), 1)))
        ex.remove_node(node)
        ex.shutdown()
        node.destroy_subscription(sub)
        node.destroy_publisher(px)
    d = Path(tempfile.mkdtemp())
    w = BagWriter(d / "b", "mcap").open()
    w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    rows.append(("record: BagWriter.write one JointState", per(lambda r: [w.write("/joint_states", "sensor_msgs/msg/JointState", k, raw) for k in range(r)])))
    w.close()
    node.destroy_node()
    rclpy.try_shutdown()
    print("in-process costs (us each):")
    for name, v in rows:
        print(f"    {name:<72} {v:7.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--experiments", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0, help="s per experiment")
    ap.add_argument("--block", type=int, default=500)
    ap.add_argument("--window", type=int, default=2000)
    ap.add_argument("--jobs", type=int, default=2, help="graphs in parallel")
    ap.add_argument("--profile", action="store_true", help="also the strict and windowed handshakes, and "
                    "the in-process costs of a step's pieces")
    ap.add_argument("--strict-duration", type=float, default=5.0, help="s of the one-voltage-a-message runs")
    ap.add_argument("--domain-id", type=int, default=None)
    args = ap.parse_args(argv)
    dom = args.domain_id if args.domain_id is not None else 1 + os.getpid() % 90
    print(f"machine: {os.cpu_count()} CPUs, load {_load()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_graph_") as tmp:
        t = Path(tmp)
        r = graph_run(args.experiments, args.duration, args.block, args.window, args.jobs, t, "blocks", dom)
        report(f"blocks of {args.block}, window {args.window}, {args.experiments} x {args.duration:g} s, "
               f"{args.jobs} graph(s)", r)
        if args.profile:
            for window in (1, 50):
                r = graph_run(1, args.strict_duration, 1, window, 1, t, f"w{window}", dom + 5)
                report(f"one voltage a message, window {window}{' (strict: the closed-loop handshake)' if window == 1 else ''}, "
                       f"1 x {args.strict_duration:g} s", r)
            micro()
    return 0


if __name__ == "__main__":
    sys.exit(main())
