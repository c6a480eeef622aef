"""End-to-end latency of the streaming predictor at 500 Hz: measurement published -> prediction received.

    ./run python scripts/bench_predictor.py [--seconds 20] [--mode horizon] [--horizon 50]
        [--model results/qube-twin/result.json --bag bags/qube/<run>] [--window W]

The identifier node runs in its own process (``python -m furuta_identifier.identifier_node``, as
``furuta-graph`` starts it). This process replays a run at 500 Hz in real time through
:func:`furuta_identifier.replay.replay_stream` (what ``furuta-graph replay`` does): for each sample the
loop inputs (references, feed-forward), the applied voltage, then the JointState; it records when it
published each JointState and when the middleware delivered the prediction with that stamp
(``received_timestamp`` of the message info). Without ``--bag``, a noise-free multisine run of the
paper's model is replayed (``--model`` then defaults to the paper's parameters).

Prints (JSON): the core's per-sample cost for the mode alone, the end-to-end latency p50/p99/max, how
late the replay published against its own schedule (p99/max: a held-up replay sends a burst),
predictions received per JointState sent, the node's own counts (from its exit line) and the 1-minute
load average before and after. Target (issue 13): p99 <= 5 ms at load <= 2.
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
    for k in range(min(n, exp.n)):
        t0 = time.perf_counter()
        pr.update(k * 0.002, exp.u[k], theta=exp.theta[k], beta=exp.beta[k], target_theta=x["target_theta"][k],
                  target_alpha=x["target_alpha"][k], feedforward=x["feedforward"][k])
        lat.append(time.perf_counter() - t0)
    a = np.array(lat[200:])
    return {"n": int(a.size), "p50_ms": round(1e3 * float(np.percentile(a, 50)), 4),
            "p99_ms": round(1e3 * float(np.percentile(a, 99)), 4)}


def end_to_end(exp, node_params: dict, seconds: float, domain_id: int, refs: bool) -> dict[str, object]:
    """The run cut to ``seconds`` replayed in real time into the node (furuta_identifier.replay)."""
    import dataclasses
    import tempfile

    from furuta_identifier.replay import replay_stream

    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    n = min(exp.n, int(seconds / exp.ts))
    cut = dataclasses.replace(exp, u=exp.u[:n], theta=exp.theta[:n], beta=exp.beta[:n], omega=None, beta_dot=None,
                              extras={k: v[:n] for k, v in exp.extras.items()})
    log = Path(tempfile.mkdtemp(prefix="bench_predictor_")) / "identifier.log"
    r = replay_stream(cut, node_params, pace="realtime", refs=refs, log=log)
    got = r["recv_ns"] > 0
    lat = (r["recv_ns"][got] - r["sent_ns"][got]) * 1e-6
    # how late the replay itself published each JointState against its 500 Hz schedule: a replay that was
    # held up sends the late samples back to back, and the node's queue behind such a burst is latency too
    sent = r["sent_ns"].astype(np.float64)
    late = (sent - sent[0] - np.arange(n) * exp.ts * 1e9) * 1e-6
    exit_line = [ln for ln in log.read_text().splitlines() if "predictions for" in ln]
    return {"joint_states_sent": n, "predictions_received": int(got.sum()), "wall_s": round(r["wall_s"], 2),
            "p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            "p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
            "max_ms": round(float(lat.max()), 3) if lat.size else None,
            "publish_late_p99_ms": round(float(np.percentile(late, 99)), 3),
            "publish_late_max_ms": round(float(late.max()), 3),
            "node": exit_line[-1] if exit_line else None, "node_cpu_s": r["node_cpu_s"], "load_avg_1min": r["load"]}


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
