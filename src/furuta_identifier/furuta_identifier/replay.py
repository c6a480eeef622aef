"""``furuta-graph replay``: play a recorded run into the identifier node and record its predictions.

::

    furuta-graph replay --bag B --model result.json [--mode horizon --horizon 50] --out DIR
                        [--pace realtime|lockstep] [--controller controller.toml] [--domain-id N]

For users with a bag and no robot. The identifier node runs as a child process (``mode``,
``horizon``, ``model``, the bag's controller); this process publishes the run sample by sample as the
machine would (the loop's references and feed-forward where the bag has them, the applied voltage,
then the JointState with the recorded stamp), in real time at the bag's rate (``realtime``, the node
catching up if it falls behind) or in ``lockstep`` (the next sample only once the node has answered the
last, every measurement predicted, as fast as the node goes). It records each prediction and its
error beside the measurement:

* ``DIR/replay.csv``: ``t, theta, beta, theta_hat, beta_hat, theta_err, beta_err, latency_ms``
  (NaN where a measurement got no prediction); in ``closed_loop`` mode the node also gets the bag as
  its ``references`` (the run's future references are known), and the forecasts it publishes on
  ``/furuta/forecast`` are scored in the summary;
* ``DIR/summary.json``: fits of the prediction (and of the naive ``y(t - H)`` held, horizon mode),
  predictions per measurement, end-to-end latency (JointState published -> prediction delivered) and
  the load;
* ``DIR/replay.png``: measured against predicted angles and the residual.

:func:`replay_stream` is the loop itself (``scripts/bench_predictor.py`` measures with it).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["add_replay_parser", "main_replay", "replay_stream"]

LOOP_EXTRAS = ("target_theta", "target_alpha", "feedforward")


def add_replay_parser(sub: Any) -> None:
    """The ``replay`` subcommand of ``furuta-graph``."""
    r = sub.add_parser("replay", help="play a recorded run into the identifier node, record its predictions")
    r.add_argument("--bag", required=True, help="the run (a rosbag2 directory, e.g. from furuta-import-csv)")
    r.add_argument("--model", required=True, help="an identified model: result.json (paper or physical)")
    r.add_argument("--mode", default="horizon", choices=("open_loop", "horizon", "closed_loop"))
    r.add_argument("--horizon", type=int, default=50, help="samples (horizon mode)")
    r.add_argument("--pace", default="realtime", choices=("realtime", "lockstep"))
    r.add_argument("--controller", default=None, help="controller.toml (default: the bag's own)")
    r.add_argument("--out", required=True, help="output directory (must not exist)")
    r.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: a free one)")
    r.add_argument("--no-figure", action="store_true")


def _node_process(params: dict[str, Any], log: Path) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "furuta_identifier.identifier_node", "--ros-args"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    fh = log.open("w")
    return subprocess.Popen(args, env=dict(os.environ), stdout=fh, stderr=subprocess.STDOUT, text=True)


def replay_stream(exp: Any, node_params: dict[str, Any], *, pace: str = "realtime", refs: bool = True,
                  log: Path | None = None, timeout: float = 30.0) -> dict[str, Any]:
    """Publish ``exp`` into an identifier node started with ``node_params``; collect what it predicts.

    Returns ``sent_ns`` (when each JointState was published, ns), ``recv_ns`` (when its prediction's
    callback ran here: the middleware's delivery plus this process's dispatch, an upper bound on the
    delivery time; the EventsExecutor passes no message info), ``pred`` and ``err`` (``(n, 2)`` theta/beta, NaN where
    none came), ``load`` (1-minute load before and after), ``node_log``. ROS_DOMAIN_ID must be set.
    """
    import numpy as np  # here, not at import: furuta-graph run/paper build this parser and need no numpy
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from furuta_identifier.identifier_node import FORECAST, PREDICTION, PREDICTION_ERROR, REFERENCE_TOPICS
    from furuta_sim_node.qos import APPLIED_VOLTAGE, JOINT_STATES, STREAM, make_executor, use_stream_profile

    use_stream_profile()  # this process and the node it starts
    log = log or Path(os.devnull)
    proc = _node_process(node_params, log)
    n = exp.n
    got = _Received(n, float(exp.ts))
    sent = np.zeros(n, dtype=np.int64)
    rclpy.init()
    node = rclpy.create_node("furuta_replay")
    pub_u = node.create_publisher(Float64, APPLIED_VOLTAGE, STREAM)
    pub_r = [node.create_publisher(Float64, t, STREAM) for t in REFERENCE_TOPICS] if refs else []
    pub_j = node.create_publisher(JointState, JOINT_STATES, STREAM)
    node.create_subscription(JointState, PREDICTION, got.on_pred, STREAM)
    node.create_subscription(JointState, PREDICTION_ERROR, got.on_err, STREAM)
    node.create_subscription(JointState, FORECAST, got.on_forecast, STREAM)
    # the EventsExecutor where rclpy has it (as the nodes): the SingleThreadedExecutor cost this process
    # more CPU a sample than the node itself, and on two cores the replay's load is the node's contention
    ex = make_executor()
    ex.add_node(node)
    loads = [os.getloadavg()[0]]
    try:
        end = time.monotonic() + timeout
        while not (pub_j.get_subscription_count() and pub_u.get_subscription_count()
                   and node.count_publishers(PREDICTION) and node.count_publishers(PREDICTION_ERROR)
                   and all(p.get_subscription_count() for p in pub_r)):
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError(f"the identifier node did not come up (exit {proc.poll()}); see {log}")
            ex.spin_once(timeout_sec=0.05)
        _spin_for(ex, 1.0)
        loads.append(os.getloadavg()[0])
        t0 = time.monotonic()
        _publish_run(exp, ex, pub_u, pub_r, pub_j, sent, got.recv, pace=pace, timeout=timeout, log=log, t0=t0)
        end = time.monotonic() + 3.0
        while time.monotonic() < end and np.count_nonzero(got.recv) < n:
            ex.spin_once(timeout_sec=0.05)
        _spin_for(ex, 0.3)
        loads.append(os.getloadavg()[0])
        wall = time.monotonic() - t0
    finally:
        node_cpu = _cpu_seconds(proc.pid)
        _stop_node(proc)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return {"sent_ns": sent, "recv_ns": got.recv, "pred": got.pred, "err": got.err, "forecast": got.fc,
            "load": loads, "wall_s": wall, "node_log": str(log), "node_cpu_s": node_cpu}


class _Received:
    """What the identifier node published, by sample index (from the JointState stamp): prediction,
    its error and the closed loop's forecast (``(n, 2)`` theta/beta, NaN where none came), and when each
    prediction's callback ran (ns, wall clock; 0: none)."""

    def __init__(self, n: int, ts: float) -> None:
        import numpy as np

        self.n, self.ts = n, ts
        self.pred = np.full((n, 2), np.nan)
        self.err = np.full((n, 2), np.nan)
        self.fc = np.full((n, 2), np.nan)  # the closed loop's forecast for each sample (closed_loop with references)
        self.recv = np.zeros(n, dtype=np.int64)

    def index(self, msg: Any) -> int:
        return int(round((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec) / self.ts))

    def on_pred(self, msg: Any) -> None:
        now = time.time_ns()
        k = self.index(msg)
        if 0 <= k < self.n:
            self.pred[k] = msg.position[:2]
            self.recv[k] = now

    def on_err(self, msg: Any) -> None:
        k = self.index(msg)
        if 0 <= k < self.n:
            self.err[k] = msg.position[:2]

    def on_forecast(self, msg: Any) -> None:
        k = self.index(msg)
        if 0 <= k < self.n:
            self.fc[k] = msg.position[:2]


def _spin_for(ex: Any, seconds: float) -> None:
    """Serve the subscriptions for ``seconds``."""
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        ex.spin_once(timeout_sec=0.05)


def _publish_run(exp: Any, ex: Any, pub_u: Any, pub_r: Sequence[Any], pub_j: Any, sent: Any, recv: Any, *,
                 pace: str, timeout: float, log: Path, t0: float) -> None:
    """Publish every sample as the machine would (references, applied voltage, then the JointState
    with the recorded stamp): at the bag's rate from ``t0`` (realtime) or each once the last was
    predicted (lockstep), recording when each JointState went out in ``sent``."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    ts, x = float(exp.ts), exp.extras
    js = JointState(name=["arm_joint", "pendulum_joint"])
    fu, fr = Float64(), [Float64() for _ in pub_r]  # reused: one message object per topic
    u, th, be = (list(map(float, v)) for v in (exp.u, exp.theta, exp.beta))
    refs = [list(map(float, x[name])) if name in x else [0.0] * exp.n for name in LOOP_EXTRAS[:len(pub_r)]]
    for k in range(exp.n):
        for p, m, v in zip(pub_r, fr, refs):
            m.data = v[k]
            p.publish(m)
        fu.data = u[k]
        pub_u.publish(fu)
        js.position = [th[k], be[k]]
        st = k * ts
        js.header.stamp.sec, js.header.stamp.nanosec = int(st), int(round((st - int(st)) * 1e9))
        pub_j.publish(js)
        sent[k] = time.time_ns()
        if pace == "lockstep":
            deadline = time.monotonic() + timeout
            while recv[k] == 0 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            if recv[k] == 0:
                raise RuntimeError(f"no prediction for sample {k} within {timeout:g} s; see {log}")
            continue
        while True:  # serve the subscriptions until the next sample is due
            left = t0 + (k + 1) * ts - time.monotonic()
            if left <= 0:
                break
            ex.spin_once(timeout_sec=left)


def _stop_node(proc: subprocess.Popen[str]) -> None:
    """Stop the node process of :func:`_node_process` as Ctrl-C would (SIGINT), killed after 20 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (Linux /proc), None elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def summarise(exp: Any, out: dict[str, Any], *, mode: str, horizon: int, start: float = 0.5) -> dict[str, Any]:
    """Fits, counts and latency of a replay (fits from ``start`` s, + H in horizon mode)."""
    import numpy as np  # here, not at import: furuta-graph run/paper build this parser and need no numpy
    from furuta_model.metrics import fit_percent

    pred = out["pred"]
    got = np.isfinite(pred[:, 1])
    k0 = int(round(start / exp.ts)) + (horizon if mode == "horizon" else 0)
    s = slice(k0, exp.n)
    ok = got[s]
    res: dict[str, Any] = {"mode": mode, "horizon": horizon if mode == "horizon" else None, "run": exp.name,
                           "measurements": int(exp.n), "predictions": int(got.sum()),
                           "scored_from_sample": k0, "scored_samples": int(ok.sum())}
    for i, sig in enumerate(("theta", "beta")):
        y = getattr(exp, sig)[s][ok]
        res[f"{sig}_fit"] = fit_percent(y, pred[s, i][ok], transient=0) if ok.any() else None
        if mode == "horizon" and ok.any():
            naive = getattr(exp, sig)[k0 - horizon: exp.n - horizon][ok]
            res[f"naive_{sig}_fit"] = fit_percent(y, naive, transient=0)
        res[f"max_abs_{sig}_err_deg"] = float(np.max(np.abs(y - pred[s, i][ok]))) * 180 / math.pi if ok.any() else None
    fc = out.get("forecast")
    if fc is not None and np.isfinite(fc[:, 1]).any():  # the loop's forecast H samples ahead, against y
        f_ok = np.isfinite(fc[:, 1])
        res["forecasts"] = int(f_ok.sum())
        res["forecast_beta_fit"] = fit_percent(exp.beta[f_ok], fc[f_ok, 1], transient=0)
        res["forecast_max_abs_beta_err_deg"] = float(np.max(np.abs(exp.beta[f_ok] - fc[f_ok, 1]))) * 180 / math.pi
    lat = (out["recv_ns"][got] - out["sent_ns"][got]) * 1e-6
    res.update({"latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                               "p99": float(np.percentile(lat, 99)) if lat.size else None,
                               "max": float(lat.max()) if lat.size else None},
                "load_avg_1min": out["load"], "wall_s": out["wall_s"], "node_cpu_s": out.get("node_cpu_s")})
    return res


def _figure(exp: Any, out: dict[str, Any], path: Path, title: str) -> None:
    import numpy as np  # here, not at import: furuta-graph run/paper build this parser and need no numpy
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(exp.n) * exp.ts
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    deg = 180 / math.pi
    for i, sig in enumerate(("theta", "beta")):
        ax[i].plot(t, getattr(exp, sig) * deg, lw=0.8, label="measured")
        ax[i].plot(t, out["pred"][:, i] * deg, lw=0.8, label="predicted")
        ax[i].set_ylabel(f"{sig} (deg)")
        ax[i].legend(loc="upper right")
    ax[2].plot(t, out["err"][:, 0] * deg, lw=0.6, label="theta")
    ax[2].plot(t, out["err"][:, 1] * deg, lw=0.6, label="beta")
    ax[2].set_ylabel("measured - predicted (deg)")
    ax[2].set_xlabel("t (s)")
    ax[2].legend(loc="upper right")
    ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_replay(args: argparse.Namespace) -> int:
    """``furuta-graph replay``: exit 0, 1 on bad data or a node that fails, 2 on bad usage."""
    import numpy as np  # here, not at import: furuta-graph run/paper build this parser and need no numpy
    from furuta_model.errors import FurutaError
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.results import load_model

    from furuta_identifier import graph_guard

    out_dir = Path(args.out)
    if out_dir.exists():
        print(f"furuta-graph replay: --out {out_dir} exists; choose a new directory", file=sys.stderr)
        return 2
    fd = None
    try:
        model = load_model(args.model)
        exp = read_experiment(args.bag)
        ctrl = args.controller or (str(Path(args.bag) / "controller.toml")
                                   if (Path(args.bag) / "controller.toml").is_file() else "")
        loop = model.structure == "physical" and args.mode != "open_loop" and bool(ctrl or model.controller)
        params: dict[str, Any] = {"mode": args.mode, "horizon": int(args.horizon), "model": str(args.model),
                                  "pairing": "order", "wait_for_subscribers": 1,
                                  "on_lag": "hold_order" if args.pace == "lockstep" else "catch_up",
                                  "ts": float(exp.ts)}
        if ctrl and loop:
            params["controller_file"] = ctrl
        if args.mode == "closed_loop" and all(n in exp.extras for n in LOOP_EXTRAS):
            params["references"] = str(args.bag)  # a replay knows the references ahead: /furuta/forecast
        domain, fd = graph_guard.hold_domain(args.domain_id, say=lambda m: print(m, file=sys.stderr))
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        out_dir.mkdir(parents=True)
        print(f"replaying {exp.name} ({exp.n} samples, {exp.n * exp.ts:.1f} s, {args.pace}) into the identifier "
              f"node: {model.describe()}, mode {args.mode}", file=sys.stderr, flush=True)
        res = replay_stream(exp, params, pace=args.pace, refs=loop, log=out_dir / "identifier.log")
    except (FurutaError, OSError, RuntimeError) as e:
        print(f"furuta-graph replay: error: {e}", file=sys.stderr)
        return 1
    finally:
        graph_guard.release_domain(fd)
    summary = summarise(exp, res, mode=args.mode, horizon=int(args.horizon))
    summary.update({"bag": str(args.bag), "model": str(args.model), "pace": args.pace, "node_parameters": params})
    lat_ms = (res["recv_ns"] - res["sent_ns"]) * 1e-6
    lat_ms[res["recv_ns"] == 0] = np.nan
    table = np.column_stack([np.arange(exp.n) * exp.ts, exp.theta, exp.beta, res["pred"], res["err"], lat_ms])
    np.savetxt(out_dir / "replay.csv", table, delimiter=",", fmt="%.17g",
               header="t,theta,beta,theta_hat,beta_hat,theta_err,beta_err,latency_ms", comments="")
    from furuta_model.io.results import _clean

    (out_dir / "summary.json").write_text(json.dumps(_clean(summary), indent=1) + "\n")
    if not args.no_figure:
        _figure(exp, res, out_dir / "replay.png", f"{exp.name}: {args.mode}"
                + (f", H = {args.horizon}" if args.mode == "horizon" else ""))
    _print_summary(summary, out_dir)
    return 0


def _print_summary(s: dict[str, Any], out_dir: Path) -> None:
    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.2f}"

    print(f"{s['predictions']} predictions for {s['measurements']} measurements; fit theta {f(s['theta_fit'])} %, "
          f"beta {f(s['beta_fit'])} %" + (f" (naive y(t-H): {f(s.get('naive_theta_fit'))} / "
                                          f"{f(s.get('naive_beta_fit'))} %)" if s["mode"] == "horizon" else ""))
    lat = s["latency_ms"]
    print(f"latency published -> prediction received: p50 {f(lat['p50'])} ms, p99 {f(lat['p99'])} ms "
          f"(load {s['load_avg_1min'][0]:.2f} .. {s['load_avg_1min'][-1]:.2f})")
    for name in ("replay.csv", "summary.json", "replay.png"):
        if (out_dir / name).exists():
            print(f"wrote {out_dir / name}")


def main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - furuta-graph replay is the entry
    ap = argparse.ArgumentParser(prog="furuta-graph")
    add_replay_parser(ap.add_subparsers(dest="command", required=True))
    return main_replay(ap.parse_args(argv))
