"""Messages lost by ``furuta_record`` at 500 Hz: simulator (realtime) + driver + recorder, in processes.

    ./run python scripts/bench_recorder.py [--seconds 600] [--storage mcap] [--out DIR]

The simulator holds its first step until the recorder is matched (``wait_for_subscribers``), so the
bag must hold every sample from k = 0: lost = (last k + 1) - JointStates in the bag, where
k = stamp / ts; also the applied-voltage count must equal the JointState count (one per sample) and
/furuta/voltage must hold every command the driver sent. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    ap.add_argument("--out", default=None, help="directory for the bag (default: a temp dir)")
    ap.add_argument("--domain-id", type=int, default=91)
    a = ap.parse_args()
    root = Path(a.out or tempfile.mkdtemp(prefix="bench_recorder_"))
    root.mkdir(parents=True, exist_ok=True)
    bag = root / f"rec_{int(time.time())}"
    env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain_id))
    py = sys.executable
    logs = {n: open(root / f"{bag.name}_{n}.log", "w") for n in ("record", "sim", "excite")}
    rec = subprocess.Popen([py, "-m", "furuta_identifier.recorder", "--ros-args", "-p", f"output:={bag}",
                            "-p", f"storage:={a.storage}"], env=env, stderr=logs["record"])
    sim = subprocess.Popen([py, "-m", "furuta_sim_node.sim_node", "--ros-args", "-p", "wait_for_subscribers:=1"],
                           env=env, stderr=logs["sim"])
    exc = subprocess.Popen([py, "-m", "furuta_sim_node.excite_node", "--ros-args", "-p", "kind:=multisine",
                            "-p", f"duration:={a.seconds}", "-p", "wait_for_recorder:=true",
                            "-p", "final_zero:=false"], env=env, stderr=logs["excite"])
    t0 = time.monotonic()
    try:
        exc.wait(timeout=a.seconds + 120)
    finally:
        for p in (exc, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                p.wait(timeout=20)
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    wall = time.monotonic() - t0
    from rosbags.highlevel import AnyReader

    stamps: list[int] = []
    counts: dict[str, int] = {}
    with AnyReader([bag]) as r:
        for conn, _, raw in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/joint_states":
                m = r.deserialize(raw, conn.msgtype)
                stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
    k = np.round(np.array(stamps) / 2e6).astype(np.int64)
    sent = int(round(a.seconds * 500))
    out = {
        "seconds": a.seconds, "storage": a.storage, "wall_s": round(wall, 1), "bag": str(bag),
        "joint_states": int(k.size), "first_k": int(k[0]) if k.size else None,
        "lost_joint_states": int(k[-1] + 1 - k.size) if k.size else None,
        "duplicate_or_reordered": int(np.sum(np.diff(k) <= 0)),
        "applied_voltage": counts.get("/furuta/applied_voltage", 0),
        "voltage": counts.get("/furuta/voltage", 0), "voltage_sent": sent,
        "exit_codes": {"excite": exc.returncode, "sim": sim.returncode, "record": rec.returncode},
        "load_avg_1min": os.getloadavg()[0],
    }
    print(json.dumps(out, indent=2))
    ok = out["lost_joint_states"] == 0 and out["applied_voltage"] == out["joint_states"] and out["voltage"] == sent
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
