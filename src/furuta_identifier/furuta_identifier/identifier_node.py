"""ROS 2 identifier node ``furuta_identifier``: FOGWO on bags behind a service, and streaming prediction.

Bag mode
--------
Parameters ``train_bags``, ``test_bags`` (bag directories), ``optimizer`` (fogwo), ``population`` (25),
``iterations`` (60), ``memory`` (50), ``seed`` (0; -1 draws one), ``polish`` (true), ``out_dir``
(``furuta_identified``). ``~/identify`` (std_srvs/Trigger) checks the bags, then runs
:func:`furuta_model.identification.identify` in a worker thread and answers at once
(``success=True``, "started"); the node stays responsive. A call while one runs, with no training bag
set, or with a bag path that does not exist answers ``success=False`` with the reason. Progress is
published on ``~/progress`` (std_msgs/String, one JSON object a message: ``stage``, ``done``,
``total``, ``best_cost``; finally ``stage`` ``"done"`` with ``params`` and ``result``, or ``"error"``
with ``message``). On success the node writes ``out_dir/result.json``
(:func:`furuta_model.io.results.write_result`, as the offline tool), publishes
``/furuta/identified_params`` (std_msgs/Float64MultiArray, ``layout.dim[0].label`` =
``"alpha,a,b,gl,d,k"``, reliable + transient-local so a late subscriber gets them) and sets its own
``alpha`` .. ``k`` parameters, which the predictor then uses.

Streaming prediction (``predict``, default true)
-----------------------------------------------
Subscribes ``input_topic`` (default ``/furuta/voltage``, std_msgs/Float64) and ``/joint_states``; for
every JointState it steps :class:`furuta_model.streaming.StreamingPredictor` (model ``alpha`` .. ``k``,
``memory``, ``ts``) and publishes ``/furuta/prediction`` (JointState, both joints: predicted theta,
beta and their rates; stamp = the measurement's) and ``/furuta/prediction_corrected`` (JointState,
``pendulum_joint``: beta with the causal bias correction of Eq. 24–25 from the measured beta).
``pairing``: ``latest`` (default; the input in force when the JointState arrives, a zero-order hold)
or ``order`` (the k-th input message drives the k-th JointState: exact with a lockstep simulator).
A gap or reset of the stamps re-initialises the predictor from the measured state and is logged.
Per-sample latency (JointState in -> both predictions published) is kept; ``latency_stats()``.
``wait_for_subscribers`` (default 0): hold the predictions back, in order, until both prediction
topics have that many matched subscribers (plus 0.2 s for discovery to settle), then publish them and
carry on; the graph uses 1, so a recorder whose subscriptions are matched late (a separate discovery
event from the simulator's and the driver's, which the run does not wait for) still records the
prediction of every sample. After ``wait_timeout`` s (20) of holding the node warns and publishes
anyway. Held predictions are not in the latency statistics.
"""
from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

from furuta_model import PAPER_PARAMS, FurutaError, FurutaParams
from furuta_model.params import PARAM_NAMES
from furuta_model.streaming import StreamingPredictor
from furuta_sim_node import qos

JOINT_STATES = qos.JOINT_STATES
PREDICTION = "/furuta/prediction"
PREDICTION_CORRECTED = "/furuta/prediction_corrected"
IDENTIFIED = "/furuta/identified_params"
LABEL = ",".join(PARAM_NAMES)

STREAM = qos.STREAM
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def params_message(p: FurutaParams) -> Float64MultiArray:
    """``/furuta/identified_params`` for ``p``: data in :data:`PARAM_NAMES` order, one labelled dim."""
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=LABEL, size=6, stride=6)]
    m.data = [float(v) for v in p.to_array()]
    return m


def check_bags(paths: list[str], role: str) -> list[str]:
    """Clean the list (empty strings dropped) and refuse a path that is not a bag directory."""
    out = [p for p in paths if p]
    for p in out:
        path = Path(p).expanduser()
        if not path.exists():
            raise FurutaError(f"{role} bag {p!r} does not exist")
        if not (path / "metadata.yaml").is_file():
            raise FurutaError(f"{role} bag {p!r} is not a rosbag2 bag directory (no metadata.yaml)")
    return out


class IdentifierNode(Node):
    """Bag-mode identification service plus the streaming predictor (a thin adapter over the core)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("furuta_identifier", **kwargs)
        dyn = ParameterDescriptor(dynamic_typing=True)
        decl = self.declare_parameter
        self._train = decl("train_bags", [""]).value
        self._test = decl("test_bags", [""]).value
        decl("optimizer", "fogwo")
        decl("population", 25)
        decl("iterations", 60)
        decl("memory", 50)
        decl("seed", 0)
        decl("polish", True)
        decl("out_dir", "furuta_identified")
        for n in PARAM_NAMES:
            decl(n, float(getattr(PAPER_PARAMS, n)), dyn)
        self._ts = float(decl("ts", 0.002, dyn).value)
        self._predict = bool(decl("predict", True).value)
        self._pairing = decl("pairing", "latest").value
        gap = float(decl("gap_periods", 5.0, dyn).value)
        cutoff = float(decl("bias_cutoff", 0.1, dyn).value)
        input_topic = decl("input_topic", qos.VOLTAGE).value
        self._wait_subs = int(decl("wait_for_subscribers", 0).value)
        self._wait_timeout = float(decl("wait_timeout", 20.0, dyn).value)
        if self._pairing not in ("latest", "order"):
            raise FurutaError(f"pairing must be 'latest' or 'order', got {self._pairing!r}")
        self.predictor = StreamingPredictor(self._model(), ts=self._ts, memory=self._memory(),
                                            gap_periods=gap, cutoff=cutoff)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._pub_params = self.create_publisher(Float64MultiArray, IDENTIFIED, LATCHED)
        self._pub_progress = self.create_publisher(String, "~/progress", 10)
        self.create_service(Trigger, "~/identify", self._on_identify)
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._finished: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.last_result: Any = None
        self.last_error: str | None = None
        self.create_timer(0.05, self._poll_worker)

        self._u = 0.0
        self._have_u = False
        self._u_queue: deque[float] = deque()
        self._js_queue: deque[JointState] = deque()
        self.latencies: deque[float] = deque(maxlen=100_000)
        self.n_predictions = 0
        # predictions held until the outputs are matched (wait_for_subscribers)
        self._held: deque[tuple[JointState, JointState]] = deque()
        self._outputs_open = self._wait_subs <= 0
        self._t_matched: float | None = None
        self._t_first_held: float | None = None
        if self._predict:
            self._pub_pred = self.create_publisher(JointState, PREDICTION, STREAM)
            self._pub_corr = self.create_publisher(JointState, PREDICTION_CORRECTED, STREAM)
            self.create_subscription(Float64, input_topic, self._on_input, STREAM)
            self.create_subscription(JointState, JOINT_STATES, self._on_js, STREAM)
            self._msg_pred = JointState()
            self._msg_pred.name = ["arm_joint", "pendulum_joint"]
            self._msg_corr = JointState()
            self._msg_corr.name = ["pendulum_joint"]
            self._release_timer = None if self._outputs_open else self.create_timer(0.05, self._release)
        self.get_logger().info(f"model {self._model()}; predictor {'on (' + self._pairing + ')' if self._predict else 'off'}")

    # -- parameters ------------------------------------------------------------------------------
    def _model(self) -> FurutaParams:
        return FurutaParams(**{n: float(self.get_parameter(n).value) for n in PARAM_NAMES})

    def _memory(self) -> int | None:
        m = int(self.get_parameter("memory").value)
        return None if m <= 0 else m

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changed = {p.name: p.value for p in params}
        model_changes = {k: v for k, v in changed.items() if k in PARAM_NAMES}
        if not model_changes:
            return SetParametersResult(successful=True)
        try:
            cur = self._model().as_dict()
            cur.update({k: float(v) for k, v in model_changes.items()})
            p = FurutaParams(**cur).validate()
        except (FurutaError, TypeError, ValueError) as e:
            return SetParametersResult(successful=False, reason=str(e))
        self.predictor.set_params(p, reason=f"model parameters changed to {p}")
        self.get_logger().info(f"predictor model now {p}; re-initialising on the next measurement")
        return SetParametersResult(successful=True)

    # -- identification ----------------------------------------------------------------------------
    def _on_identify(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            if self._worker is not None and self._worker.is_alive():
                response.success = False
                response.message = "an identification is already running; wait for ~/progress 'done' and call again"
                return response
            try:
                train = check_bags(list(self.get_parameter("train_bags").value), "train")
                test = check_bags(list(self.get_parameter("test_bags").value), "test")
                if not train:
                    raise FurutaError("no training bags: set parameter train_bags to a list of bag directories")
                config = self._config()
            except FurutaError as e:
                response.success = False
                response.message = str(e)
                self.get_logger().error(f"~/identify refused: {e}")
                return response
            out_dir = str(self.get_parameter("out_dir").value)
            self._worker = threading.Thread(target=self._work, args=(train, test, config, out_dir), daemon=True,
                                            name="identify")
            self._worker.start()
        response.success = True
        response.message = (f"identification started on {len(train)} training and {len(test)} test bag(s); "
                            f"progress on {self.get_name()}/progress")
        self.get_logger().info(response.message)
        return response

    def _config(self) -> Any:
        from furuta_model.identification import IdentificationConfig

        seed = int(self.get_parameter("seed").value)
        mem = int(self.get_parameter("memory").value)
        try:
            return IdentificationConfig(
                optimizer=str(self.get_parameter("optimizer").value),
                population=int(self.get_parameter("population").value),
                iterations=int(self.get_parameter("iterations").value),
                memory=None if mem <= 0 else mem, seed=None if seed < 0 else seed,
                polish=bool(self.get_parameter("polish").value))
        except (FurutaError, ValueError, TypeError) as e:
            raise FurutaError(f"invalid optimizer settings: {e}") from None

    def _progress(self, payload: dict[str, Any]) -> None:
        self._pub_progress.publish(String(data=json.dumps(payload)))

    def _work(self, train: list[str], test: list[str], config: Any, out_dir: str) -> None:
        from furuta_model.identification import identify
        from furuta_model.io.bags import read_experiment
        from furuta_model.io.results import write_result

        try:
            self._progress({"stage": "read", "done": 0, "total": len(train) + len(test)})
            tr = [read_experiment(p) for p in train]
            te = [read_experiment(p) for p in test]
            last = [0.0]

            def progress(stage: str, done: int, total: int, best: float) -> None:
                now = time.monotonic()
                if now - last[0] > 0.2 or done >= total:
                    last[0] = now
                    self._progress({"stage": stage, "done": int(done), "total": int(total),
                                    "best_cost": float(best) if math.isfinite(best) else None})

            result = identify(tr, te, config, progress=progress)
            path = write_result(result, out_dir)
            self._finished.put(("ok", (result, path)))
        except Exception as e:  # a bad bag, a config error, anything: report it, the node lives on
            self._finished.put(("error", f"{type(e).__name__}: {e}"))

    def _poll_worker(self) -> None:
        try:
            kind, payload = self._finished.get_nowait()
        except queue.Empty:
            return
        if kind == "error":
            self.last_error = payload
            self.get_logger().error(f"identification failed: {payload}")
            self._progress({"stage": "error", "message": payload})
            return
        result, path = payload
        self.last_result = result
        self.last_error = None
        p: FurutaParams = result.params
        self._pub_params.publish(params_message(p))
        self.set_parameters([Parameter(n, value=float(getattr(p, n))) for n in PARAM_NAMES])
        self.get_logger().info(f"identified {p}; wrote {path}")
        self._progress({"stage": "done", "params": p.as_dict(), "result": str(path)})

    # -- streaming prediction --------------------------------------------------------------------
    def _on_input(self, msg: Float64) -> None:
        v = float(msg.data)
        if not math.isfinite(v):
            self.get_logger().warning(f"ignored non-finite input {v}", throttle_duration_sec=1.0)
            return
        if self._pairing == "order":
            self._u_queue.append(v)
            self._drain()
        else:
            self._u = v
            self._have_u = True

    def _on_js(self, msg: JointState) -> None:
        if self._pairing == "order":
            self._js_queue.append(msg)
            self._drain()
        else:
            self._predict_one(msg, self._u)

    def _drain(self) -> None:
        while self._u_queue and self._js_queue:
            self._predict_one(self._js_queue.popleft(), self._u_queue.popleft())

    def _predict_one(self, msg: JointState, u: float) -> None:
        t0 = time.perf_counter()
        try:
            names = list(msg.name)
            ia = names.index("arm_joint") if "arm_joint" in names else 0
            ip = names.index("pendulum_joint") if "pendulum_joint" in names else 1
            vel = msg.velocity
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            pr = self.predictor.update(stamp, u, theta=msg.position[ia], beta=msg.position[ip],
                                       omega=vel[ia] if len(vel) > max(ia, ip) else None,
                                       beta_dot=vel[ip] if len(vel) > max(ia, ip) else None)
        except (FurutaError, IndexError, ValueError) as e:
            self.get_logger().warning(f"skipped a JointState: {e}", throttle_duration_sec=1.0)
            return
        if pr.reset_reason is not None and pr.reset_reason != "start":
            self.get_logger().warning(f"predictor re-initialised from the measured state: {pr.reset_reason}")
        held = not self._outputs_open and not self._release()
        # held messages are kept, so they cannot be the reused ones
        mp = JointState(name=list(self._msg_pred.name)) if held else self._msg_pred
        mp.header.stamp = msg.header.stamp
        mp.position = [pr.theta, pr.beta]
        mp.velocity = [pr.omega, pr.beta_dot]
        mc = JointState(name=list(self._msg_corr.name)) if held else self._msg_corr
        mc.header.stamp = msg.header.stamp
        mc.position = [pr.beta_corrected]
        self.n_predictions += 1
        if held:
            if self._t_first_held is None:
                self._t_first_held = time.monotonic()
            self._held.append((mp, mc))
            return
        self._pub_pred.publish(mp)
        self._pub_corr.publish(mc)
        self.latencies.append(time.perf_counter() - t0)

    def _release(self) -> bool:
        """Open the outputs once both have ``wait_for_subscribers`` matched subscribers (+0.2 s) or after
        ``wait_timeout`` s of holding; publish what was held, in order. True when open."""
        if self._outputs_open:
            return True
        now = time.monotonic()
        if self._t_matched is None and (self._pub_pred.get_subscription_count() >= self._wait_subs
                                        and self._pub_corr.get_subscription_count() >= self._wait_subs):
            self._t_matched = now
        if self._t_matched is not None and now - self._t_matched >= 0.2:
            why = f"{self._wait_subs} subscriber(s) matched on {PREDICTION} and {PREDICTION_CORRECTED}"
        elif self._t_first_held is not None and now - self._t_first_held > self._wait_timeout:
            why = f"no {self._wait_subs} matched subscriber(s) after {self._wait_timeout:g} s (wait_timeout)"
            self.get_logger().warning(f"{why}: publishing the predictions anyway")
        else:
            return False
        self._outputs_open = True
        if self._release_timer is not None:
            self._release_timer.cancel()
        n = len(self._held)
        while self._held:
            mp, mc = self._held.popleft()
            self._pub_pred.publish(mp)
            self._pub_corr.publish(mc)
        self.get_logger().info(f"{why}: publishing ({n} held prediction(s) released)")
        return True

    def latency_stats(self) -> dict[str, float]:
        """Per-sample latency (s) over the kept window: n, p50, p99, max."""
        if not self.latencies:
            return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan}
        a = np.asarray(self.latencies)
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    def busy(self) -> bool:
        """True while an identification runs."""
        return self._worker is not None and self._worker.is_alive()


def main(args: list[str] | None = None) -> int:
    """Console entry ``furuta_identifier``: 0 on a clean stop, 2 on invalid start parameters."""
    qos.init_without_signal_handlers(args)
    stop = qos.StopFlag()
    try:
        try:
            node = IdentifierNode()
        except Exception as e:
            print(f"furuta_identifier: invalid parameters: {e}", file=sys.stderr)
            return 2
        executor = qos.make_executor()
        executor.add_node(node)
        try:
            while rclpy.ok() and not stop:
                executor.spin_once(timeout_sec=0.1)
            end = time.monotonic() + 0.3  # let the last predictions leave
            while time.monotonic() < end and rclpy.ok():
                executor.spin_once(timeout_sec=0.05)
            s = node.latency_stats()
            if s["n"]:
                print(f"furuta_identifier: {node.n_predictions} predictions, latency p50 {1e3 * s['p50']:.3f} ms, "
                      f"p99 {1e3 * s['p99']:.3f} ms", file=sys.stderr, flush=True)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
            node.destroy_node()
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
