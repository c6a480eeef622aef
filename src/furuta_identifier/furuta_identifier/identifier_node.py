"""ROS 2 identifier node ``furuta_identifier``: FOGWO on bags behind a service, and streaming prediction.

Bag mode
--------
Parameters ``train_bags``, ``test_bags`` (bag directories), ``optimizer`` (fogwo), ``population`` (25),
``iterations`` (60), ``memory`` (50, :data:`furuta_model.params.DEFAULT_MEMORY`; ``full`` or 0: full memory), ``seed`` (0; -1 draws one), ``polish`` (true), ``out_dir``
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

Any identified model
--------------------
``model`` (a ``result.json``, paper or physical, :func:`furuta_model.io.results.load_model`) replaces
``alpha`` .. ``k``. ``config`` (a YAML as ``furuta-identify --config`` takes): with a ``real_data:``
section, ``~/identify`` runs the real-data pipeline (:func:`furuta_model.protocols.identify_real`,
the physical structure with the controller in the loop), writes the common ``result.json`` and swaps
the predictor to the physical model; otherwise it configures the paper's pipeline. Bound hits are
logged as warnings; a failed identification (an error, a non-finite cost, or a training fit below
``min_train_fit`` %, default 0) is logged as an error and does not replace the model in use. Every
model change (an identification, ``model``, or any number of ``alpha`` .. ``k`` changes before the
next measurement) is one atomic swap: one re-initialisation. ``~/reset`` (std_srvs/Trigger) restarts
the predictor from the next measurement.

Streaming prediction (``predict``, default true)
-----------------------------------------------
``mode``: ``open_loop`` (the model from the first measured state, driven by the input: a simulator, a
stable system), ``horizon`` (k-step-ahead: for each measurement y(t), the model started from the
estimated state ``horizon`` samples earlier and driven by the inputs since gives y(t | t - H),
:class:`furuta_model.streaming.HorizonPredictor`; with a controller known, physical structure, the
controller closes the loop inside the window) or ``closed_loop`` (model and the run's controller run
free beside the machine, :class:`furuta_model.streaming.FreeRunPredictor`). Each JointState on
``/joint_states`` gives exactly one ``/furuta/prediction`` (JointState, both joints: predicted theta,
beta and rates; stamp = the measurement's) and one ``/furuta/prediction_error`` (JointState, position
= measured - predicted), unless it is dropped to catch up (below); ``open_loop`` with the paper's
model also publishes ``/furuta/prediction_corrected`` (JointState, ``pendulum_joint``: beta with the
causal bias correction of Eq. 24-25); ``horizon`` with a noise model also publishes
``/furuta/prediction_model`` (JointState, both joints: the plant model's own y(t | t - H), without the
noise model's correction: the residual against it is the one that shows a model going stale).
Inputs: ``input_topic`` (default ``/furuta/applied_voltage``, the voltage the plant got, as identification uses) and, with a controller in the loop,
``/furuta/target_theta``, ``/furuta/target_alpha``, ``/furuta/feedforward`` (std_msgs/Float64; a
topic nobody publishes counts as 0). ``controller_file`` (a ``controller.toml`` as the importer
takes) names the controller; else the model's configuration's. In ``closed_loop`` mode with the
references known in advance (``references``: a bag of the run, as a replay has), each measurement
also gives ``/furuta/forecast`` (JointState, both joints: the loop's angles ``horizon`` samples ahead;
stamp = the time forecast). ``window`` (samples; 0, the default: the mode's,
:data:`furuta_model.streaming.DEFAULT_WINDOW` in ``horizon``, ``DEFAULT_FREE_RUN_WINDOW`` for a free
run) is the moving-horizon state estimate's; with a physical
model, ``disturbance`` (comma-separated, of ``grav_off``, ``u_off``: a pendulum-zero offset, an arm
input offset) adds slowly varying disturbances to it (``disturbance_weight``: their random-walk prior),
:data:`furuta_model.streaming.DISTURBANCES`; default none.

``lead_in_zero`` (default true): a physical model identified with a lead-in rule (``closed_loop.lead_in``
with ``lead_in_estimate``, recorded in its ``result.json``) runs as identified: every run (the stream's
first measurement, or the first after ``~/reset`` or a stamp going back, is its start t0) takes its
pendulum zero from its own measurements t0 + t_a .. t0 + t_b (the identification's
:func:`furuta_model.protocols.lead_in_means`), the fitted value before, and from t0 + t_b on predicts with
it (one model swap, logged with the zero; in ``closed_loop`` the free run re-anchors there). A run whose
references move inside the lead-in keeps the fitted value, with a warning. False: the fitted value for
every run. A model without a rule is unaffected.

``pairing``: ``order`` (default: the k-th message of each input with the k-th JointState; std_msgs/
Float64 carries no stamp, and every publisher here sends one input per JointState in order, so this
is pairing by sample and a lagging node never pairs the wrong voltage) or ``latest`` (the input in
force when the JointState is processed, for inputs at another rate).

Timing: the latency of a prediction is measured from the measurement's arrival at the node to its
prediction published, queueing in the node included; ``latency_stats()``. The arrival is the
middleware's receive time where the executor passes the message info (in-process, a
SingleThreadedExecutor), else, in ``main`` (the EventsExecutor), the measurement's stamp plus the
smallest delay seen since the stream started. When a measurement is processed more than ``lag_budget`` s (0.05) after it
arrived, the node says so (a warning, throttled) and, with ``on_lag: catch_up``, drops
measurements until it is within budget, then re-initialises from the latest one (counted in
``n_dropped``, logged). In ``horizon`` mode the predictor's re-anchor guard (a window's warm-started
fit that lost the measurement, re-estimated from the cold start; its threshold the parameter
``reanchor_tol``, encoder counts RMS, negative: off) is counted in ``n_reanchors`` and
logged (a warning, throttled), and the noise model a ``model`` result.json carries
(:mod:`furuta_model.noise_model`, fitted for that horizon and controller) is added to the plant model's
prediction (``noise_model``, default true; false: the plant model alone); ``on_lag: hold_order``
(default: a lockstep graph and its recorder expect every prediction) predicts every measurement in order however late. Nothing slow runs inside the stream: a
model of a new kind is warmed up where it is accepted (a throwaway predictor over a short stream at rest
loads the compiled kernels, :func:`furuta_model.streaming.warm_up`), ``main`` freezes start-up's objects
out of the garbage collector, and the Float64 inputs are read raw from their CDR bytes
(:func:`float64_value`).
``wait_for_subscribers`` (default 0): hold each prediction topic's messages back, in order, until that
topic has that many matched subscribers (plus 0.2 s for discovery to settle), then publish them and
carry on; the graph uses 1. Each topic opens on its own, so an unread topic never holds the others
back; after ``wait_timeout`` s (20) of holding a topic opens anyway, with a warning.
"""
from __future__ import annotations

import gc
import json
import math
import queue
import struct
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

from furuta_model import PAPER_PARAMS, FurutaError, FurutaParams
from furuta_model.io.results import IdentifiedModel, load_model, model_from_dict
from furuta_model.params import DEFAULT_MEMORY, DEFAULT_TS, PARAM_NAMES, memory_label, parse_memory
from furuta_model.streaming import (DEFAULT_DISTURBANCE_WEIGHT, DEFAULT_HORIZON, DEFAULT_REANCHOR_TOL, MODES,
                                    make_predictor, warm_up)
from furuta_sim_node import qos
from furuta_sim_node.spin import run_node

JOINT_STATES = qos.JOINT_STATES
PREDICTION = "/furuta/prediction"
PREDICTION_CORRECTED = "/furuta/prediction_corrected"
PREDICTION_ERROR = "/furuta/prediction_error"
PREDICTION_MODEL = "/furuta/prediction_model"
FORECAST = "/furuta/forecast"
#: The loop's other inputs (std_msgs/Float64, one a sample), as furuta-import-csv writes them.
REFERENCE_TOPICS = ("/furuta/target_theta", "/furuta/target_alpha", "/furuta/feedforward")
_CHANNELS = ("u", "tt", "ta", "ff")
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


class _Outlet:
    """One prediction topic with its own hold-back gate (``wait_for_subscribers``)."""

    def __init__(self, node: Node, topic: str, wait_subs: int, wait_timeout: float) -> None:
        self.topic = topic
        self.pub = node.create_publisher(JointState, topic, STREAM)
        self.wait_subs = wait_subs
        self.wait_timeout = wait_timeout
        self.open = wait_subs <= 0
        self.held: deque[JointState] = deque()
        self._t_matched: float | None = None
        self._t_first_held: float | None = None
        self._log = node.get_logger()

    def publish(self, msg: JointState) -> bool:
        """Publish, or hold (a copy is kept: the message objects are reused). True if published."""
        if not self.open and not self.release():
            if self._t_first_held is None:
                self._t_first_held = time.monotonic()
            held = JointState(name=list(msg.name), position=list(msg.position), velocity=list(msg.velocity))
            held.header.stamp = msg.header.stamp
            self.held.append(held)
            return False
        self.pub.publish(msg)
        return True

    def release(self) -> bool:
        """Open once ``wait_subs`` subscribers are matched (+0.2 s) or after ``wait_timeout`` s of holding."""
        if self.open:
            return True
        now = time.monotonic()
        if self._t_matched is None and self.pub.get_subscription_count() >= self.wait_subs:
            self._t_matched = now
        if self._t_matched is not None and now - self._t_matched >= 0.2:
            why = f"{self.wait_subs} subscriber(s) matched on {self.topic}"
        elif self._t_first_held is not None and now - self._t_first_held > self.wait_timeout:
            why = f"no {self.wait_subs} matched subscriber(s) on {self.topic} after {self.wait_timeout:g} s"
            self._log.warning(f"{why} (wait_timeout): publishing anyway")
        else:
            return False
        self.open = True
        n = len(self.held)
        while self.held:
            self.pub.publish(self.held.popleft())
        self._log.info(f"{why}: publishing ({n} held prediction(s) released)")
        return True


_F64 = {0: struct.Struct(">d"), 1: struct.Struct("<d")}


def float64_value(data: bytes) -> float:
    """The value of a serialized std_msgs/Float64 (what a raw subscription delivers).

    The inputs arrive one a sample each, up to four of them; rclpy's conversion to a message object costs
    20-35 us of CPU a message here (measured, a raw subscription against a plain one), on a budget of
    2 ms a sample. The payload is the 4-byte encapsulation header and the double at offset 4 in plain
    CDR and in final XCDR2, big- or little-endian by the header; any other encapsulation goes through
    :func:`rclpy.serialization.deserialize_message`.
    """
    if len(data) >= 12 and data[0] == 0 and data[1] in (0, 1, 6, 7):
        return _F64[data[1] & 1].unpack_from(data, 4)[0]
    from rclpy.serialization import deserialize_message

    return float(deserialize_message(data, Float64).data)


def _stamp_s(msg: JointState) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _received_ns(info: Any) -> int:
    """The middleware's receive time (ns, system clock) of a message, else now."""
    try:
        v = int(info["received_timestamp"])
        if v > 0:
            return v
    except (TypeError, KeyError, ValueError):
        pass
    return time.time_ns()


class IdentifierNode(Node):
    """Identification behind a service plus the streaming predictor (a thin adapter over the core)."""

    def __init__(self, *, message_info: bool = True, **kwargs: Any) -> None:
        """``message_info``: take each JointState with its message info (the middleware's receive time:
        exact arrival, SingleThreadedExecutor); False for the EventsExecutor, which cannot pass it: the
        arrival is then the measurement's stamp plus the smallest delay seen since the stream started
        (a realtime source's stamps advance with the wall clock, so time spent queued still counts)."""
        super().__init__("furuta_identifier", **kwargs)
        self._message_info = bool(message_info)
        self._offset_ns: int | None = None  # smallest (receive time - stamp) seen, message_info=False
        self._last_js_stamp = -math.inf
        self._declare_identification_parameters()
        input_topic, controller_file, wait_subs, wait_timeout = self._declare_stream_parameters()
        if self._pairing not in ("latest", "order"):
            raise FurutaError(f"pairing must be 'latest' or 'order', got {self._pairing!r}")
        if self._mode not in MODES:
            raise FurutaError(f"mode must be one of {list(MODES)}, got {self._mode!r}")
        if self._on_lag not in ("catch_up", "hold_order"):
            raise FurutaError(f"on_lag must be 'catch_up' or 'hold_order', got {self._on_lag!r}")
        self._controller = self._load_controller(controller_file)
        self.model: IdentifiedModel = self._initial_model()
        self.predictor = self._make_predictor(self.model)
        self._warmed: set[tuple[str, bool]] = set()  # (structure, controller in the loop) warmed up
        self._warm(self.model)
        self._pending: tuple[IdentifiedModel, str] | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._pub_params = self.create_publisher(Float64MultiArray, IDENTIFIED, LATCHED)
        self._pub_progress = self.create_publisher(String, "~/progress", 10)
        self.create_service(Trigger, "~/identify", self._on_identify)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._finished: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.last_result: Any = None
        self.last_error: str | None = None
        self.create_timer(0.05, self._poll_worker)

        self._latest = {c: 0.0 for c in _CHANNELS}
        self._queues: dict[str, deque[float]] = {c: deque() for c in _CHANNELS}
        self._js_queue: deque[tuple[JointState, int]] = deque()
        self._ref_live = {c: False for c in _CHANNELS[1:]}
        self._ref_checked = -1e9
        self.latencies: deque[float] = deque(maxlen=100_000)
        self.n_predictions = 0
        self.n_measurements = 0
        self.n_dropped = 0
        #: Horizon windows re-anchored by the predictor's guard (a warm-started fit that had lost the
        #: measurement, replaced by the cold start's), summed over the predictors this node has run.
        self.n_reanchors = 0
        self._reanchors_seen = 0
        self._lagging = False
        self._dropped_run = 0
        if self._predict:
            self._start_stream(input_topic, wait_subs, wait_timeout)
        self.get_logger().info(f"model: {self.model.describe()}; predictor "
                               f"{'off' if not self._predict else self._mode + ' (' + self._pairing + ')'}")

    def _declare_identification_parameters(self) -> None:
        """The identification's parameters (``~/identify``) and the model's (``model``, ``config``, the six)."""
        dyn = ParameterDescriptor(dynamic_typing=True)
        decl = self.declare_parameter
        decl("train_bags", [""])
        decl("test_bags", [""])
        decl("optimizer", "fogwo")
        decl("population", 25)
        decl("iterations", 60)
        decl("memory", DEFAULT_MEMORY, dyn)  # samples, or "full" / 0 (furuta_model.params.parse_memory)
        decl("seed", 0)
        decl("polish", True)
        decl("out_dir", "furuta_identified")
        decl("config", "")
        decl("model", "")
        decl("min_train_fit", 0.0, dyn)
        for n in PARAM_NAMES:
            decl(n, float(getattr(PAPER_PARAMS, n)), dyn)

    def _declare_stream_parameters(self) -> tuple[str, str, int, float]:
        """The predictor's parameters; returns those only the start needs (input topic, controller file,
        ``wait_for_subscribers``, ``wait_timeout``)."""
        dyn = ParameterDescriptor(dynamic_typing=True)
        decl = self.declare_parameter
        self._ts = float(decl("ts", DEFAULT_TS, dyn).value)
        self._predict = bool(decl("predict", True).value)
        self._mode = str(decl("mode", "open_loop").value)
        self._horizon = int(decl("horizon", DEFAULT_HORIZON).value)
        self._window = int(decl("window", 0).value)  # 0: the mode's default (furuta_model.streaming)
        # the moving-horizon estimate's disturbance model (furuta_model.streaming.DISTURBANCES), comma-separated
        self._disturbance = tuple(n.strip() for n in str(decl("disturbance", "").value).split(",") if n.strip())
        self._disturbance_weight = float(decl("disturbance_weight", DEFAULT_DISTURBANCE_WEIGHT, dyn).value)
        # a model identified with a lead-in rule takes each run's zero from its own lead-in (streaming._Stream)
        self._lead_in_zero = bool(decl("lead_in_zero", True).value)
        # horizon mode's re-anchor guard: a window fit above this many encoder counts RMS is fitted again
        # from a cold start (furuta_model.streaming.HorizonPredictor); a negative value switches it off
        tol = float(decl("reanchor_tol", DEFAULT_REANCHOR_TOL, dyn).value)
        self._reanchor_tol = None if tol < 0 else tol
        # horizon mode adds the noise model a result.json carries (furuta_model.noise_model); false: the plant alone
        self._noise_model = bool(decl("noise_model", True).value)
        self._pairing = decl("pairing", "order").value
        self._gap = float(decl("gap_periods", 5.0, dyn).value)
        self._cutoff = float(decl("bias_cutoff", 0.1, dyn).value)
        input_topic = decl("input_topic", qos.APPLIED_VOLTAGE).value
        controller_file = str(decl("controller_file", "").value)
        self._future = self._load_references(str(decl("references", "").value))
        self._lag_budget = float(decl("lag_budget", 0.05, dyn).value)
        self._on_lag = str(decl("on_lag", "hold_order").value)
        wait_subs = int(decl("wait_for_subscribers", 0).value)
        wait_timeout = float(decl("wait_timeout", 20.0, dyn).value)
        return str(input_topic), controller_file, wait_subs, wait_timeout

    def _start_stream(self, input_topic: str, wait_subs: int, wait_timeout: float) -> None:
        """The predictor's outlets and subscriptions (``predict`` true)."""
        self._out_pred = _Outlet(self, PREDICTION, wait_subs, wait_timeout)
        self._out_err = _Outlet(self, PREDICTION_ERROR, wait_subs, wait_timeout)
        self._out_corr = _Outlet(self, PREDICTION_CORRECTED, wait_subs, wait_timeout)
        self._out_model = _Outlet(self, PREDICTION_MODEL, wait_subs, wait_timeout)
        self.create_subscription(Float64, input_topic, lambda m: self._on_input("u", float64_value(m)), STREAM,
                                 raw=True)
        self._ref_subs: list[Any] = []
        self._ensure_ref_subscriptions()
        self.create_subscription(JointState, JOINT_STATES, self._on_js if self._message_info else self._on_js_only,
                                 STREAM)
        self._msg_pred = JointState(name=["arm_joint", "pendulum_joint"])
        self._msg_err = JointState(name=["arm_joint", "pendulum_joint"])
        self._msg_corr = JointState(name=["pendulum_joint"])
        self._msg_model = JointState(name=["arm_joint", "pendulum_joint"])
        self._outlets = (self._out_pred, self._out_err, self._out_corr, self._out_model)
        self._pub_forecast = self.create_publisher(JointState, FORECAST, STREAM)
        self._msg_fc = JointState(name=["arm_joint", "pendulum_joint"])
        if wait_subs > 0:
            self._release_timer = self.create_timer(0.05, self._release)

    # -- models ----------------------------------------------------------------------------------
    def _load_controller(self, path: str) -> Any:
        if not path:
            return None
        from furuta_model.controller import PDController

        return PDController.from_toml(Path(path).expanduser())

    def _load_references(self, path: str) -> Any:
        """The run's references known in advance (a bag with /furuta/target_theta, target_alpha,
        feedforward), for the closed-loop forecast; None without one."""
        if not path:
            return None
        from furuta_model.io.bags import read_experiment

        e = read_experiment(Path(path).expanduser())
        missing = [n for n in ("target_theta", "target_alpha", "feedforward") if n not in e.extras]
        if missing:
            raise FurutaError(f"references bag {path!r} lacks {missing} (import the run with furuta-import-csv)")
        return {n: np.asarray(e.extras[n], dtype=np.float64) for n in ("target_theta", "target_alpha", "feedforward")}

    def _forecast(self, stamp: Any) -> None:
        """closed_loop with the references known ahead: the loop's state ``horizon`` samples on, on
        /furuta/forecast (stamp = the time forecast)."""
        k = int(round((stamp.sec + 1e-9 * stamp.nanosec) / self._ts))
        H = self._horizon
        f = self._future
        if k + H >= f["feedforward"].size:
            return
        out = self.predictor.forecast(*(f[n][k + 1: k + 1 + H] for n in ("target_theta", "target_alpha", "feedforward")))
        if out is None:
            return
        m = self._msg_fc
        t = (k + H) * self._ts
        m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t - int(t)) * 1e9))
        m.position = [float(out[0][-1]), float(out[1][-1])]
        self._pub_forecast.publish(m)

    def _initial_model(self) -> IdentifiedModel:
        path = str(self.get_parameter("model").value)
        if path:
            return load_model(Path(path).expanduser())
        return IdentifiedModel.paper(self._paper_params(), ts=self._ts, memory=self._memory())

    def _paper_params(self) -> FurutaParams:
        return FurutaParams(**{n: float(self.get_parameter(n).value) for n in PARAM_NAMES})

    def _memory(self) -> int | None:
        return parse_memory(self.get_parameter("memory").value)

    def _controller_for(self, model: IdentifiedModel) -> Any:
        if model.structure != "physical" or self._mode == "open_loop":
            return None
        if self._controller is not None:
            return self._controller
        if model.controller:
            from furuta_model.controller import PDController

            return PDController.from_mapping(model.controller)
        if self._mode == "closed_loop":
            raise FurutaError("closed_loop mode needs the run's controller: set controller_file (a controller.toml "
                              "as furuta-import-csv takes) or use a model whose configuration has one")
        return None

    def _make_predictor(self, model: IdentifiedModel) -> Any:
        if model.lead_in is not None:
            self.get_logger().info(
                f"model identified with a lead-in rule ({'+'.join(model.lead_in_estimate)} from each run's "
                f"{model.lead_in[0]:g}-{model.lead_in[1]:g} s): "
                + ("the predictor takes each run's own from its lead-in" if self._lead_in_zero and model.structure ==
                   "physical" else "lead_in_zero false: the fitted values for every run"))
        if self._disturbance and model.structure != "physical":
            self.get_logger().warning(f"disturbance {list(self._disturbance)} ignored: the disturbance model shifts "
                                      f"parameters of the physical structure, and the model is {model.describe()}")
        pred = self._predictor_factory(model)()
        nm = getattr(pred, "noise_model", None)
        if nm is not None:
            self.get_logger().info(f"horizon mode with the model's noise model (H = {nm.horizon}, fitted on "
                                   f"{len(nm.runs)} runs): y(t | t - H) adds what the model's own errors up to "
                                   f"t - H say (noise_model false: the plant model alone)")
        elif getattr(pred, "noise_model_note", None):
            self.get_logger().warning(pred.noise_model_note)
        return pred

    def _predictor_factory(self, model: IdentifiedModel) -> Any:
        controller = self._controller_for(model)

        def make() -> Any:
            return make_predictor(model, self._mode, horizon=self._horizon, controller=controller,
                                  ts=self._ts if model.structure == "paper" else model.ts, memory=model.memory,
                                  gap_periods=self._gap, cutoff=self._cutoff, window=self._window or None,
                                  disturbance=self._disturbance if model.structure == "physical" else (),
                                  disturbance_weight=self._disturbance_weight, lead_in_zero=self._lead_in_zero,
                                  reanchor_tol=self._reanchor_tol, noise_model="model" if self._noise_model else None)
        return make

    def _warm(self, model: IdentifiedModel) -> None:
        """Run a throwaway predictor of ``model`` over a short stream at rest
        (:func:`furuta_model.streaming.warm_up`) unless a model of that kind already ran here: the
        compiled kernels load now (0.2-0.4 s) and not in the first measurement's callback, where they
        left a queue of 100-200 samples at 500 Hz. Called where a model is accepted (start, ``model``,
        the six parameters, an identification), never in a measurement's callback; a failed warm-up
        is logged and refuses nothing."""
        if not self._predict:
            return
        try:
            kind = (model.structure, self._controller_for(model) is not None)
            if kind in self._warmed:
                return
            t0 = time.perf_counter()
            n = warm_up(self._predictor_factory(model))
        except (FurutaError, ValueError, ArithmeticError) as e:
            self.get_logger().warning(f"predictor warm-up failed ({e}); the first measurement loads the kernels")
            return
        self._warmed.add(kind)
        self.get_logger().info(f"predictor warmed up ({n} samples at rest, {time.perf_counter() - t0:.2f} s)")

    def _ensure_ref_subscriptions(self) -> None:
        """Subscribe the loop's references once a predictor needs them (three callbacks a sample saved else)."""
        if self._needs_refs() and not self._ref_subs:
            self._ref_subs = [self.create_subscription(Float64, topic, lambda m, c=c: self._on_input(c, float64_value(m)),
                                                       STREAM, raw=True)
                              for c, topic in zip(_CHANNELS[1:], REFERENCE_TOPICS)]

    def _swap(self, model: IdentifiedModel, why: str) -> None:
        """Replace model and predictor at once (one re-initialisation, from the next measurement)."""
        self.predictor = self._make_predictor(model)
        self._reanchors_seen = 0  # the new predictor counts its re-anchors from 0
        self.model = model
        if self._predict:
            self._ensure_ref_subscriptions()
        self.get_logger().info(f"predictor model now {model.describe()} ({why}); re-initialising on the next "
                               f"measurement")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changed = {p.name: p.value for p in params}
        try:
            if "model" in changed:
                path = str(changed["model"])
                m = (load_model(Path(path).expanduser()) if path else
                     IdentifiedModel.paper(self._paper_params(), ts=self._ts, memory=self._memory()))
                self._make_predictor(m)  # refuse what cannot run before accepting it
                self._warm(m)
                self._pending = (m, f"model parameter set to {path or 'the paper parameters'}")
                return SetParametersResult(successful=True)
            model_changes = {k: v for k, v in changed.items() if k in PARAM_NAMES}
            if not model_changes:
                return SetParametersResult(successful=True)
            base = self._pending[0] if self._pending is not None else self.model
            cur = base.params if base.structure == "paper" else self._paper_params().as_dict()
            cur = {k: float(cur[k]) for k in PARAM_NAMES}
            cur.update({k: float(v) for k, v in model_changes.items()})
            p = FurutaParams(**cur).validate()
            m = IdentifiedModel.paper(p, ts=self._ts, memory=self._memory())
        except (FurutaError, TypeError, ValueError) as e:
            return SetParametersResult(successful=False, reason=str(e))
        # applied at the next measurement: changes made one by one become one swap
        self._pending = (m, f"parameters {', '.join(sorted(model_changes))} changed")
        self._warm(m)
        return SetParametersResult(successful=True)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.predictor.reset("reset requested (~/reset)")
        for q in self._queues.values():
            q.clear()
        self._js_queue.clear()
        response.success = True
        response.message = "predictor re-initialises from the next measurement"
        self.get_logger().info(response.message)
        return response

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
        kind = "real-data pipeline" if isinstance(config, tuple) else "paper pipeline"
        response.success = True
        response.message = (f"identification ({kind}) started on {len(train)} training and {len(test)} test bag(s); "
                            f"progress on {self.get_name()}/progress")
        self.get_logger().info(response.message)
        return response

    def _config(self) -> Any:
        """The paper's IdentificationConfig, or ``("real", RealDataConfig, path)`` for a real-data YAML."""
        from furuta_model.identification import IdentificationConfig, load_config
        from furuta_model.protocols import is_real_data_config, load_real_config

        path = str(self.get_parameter("config").value)
        if path:
            p = Path(path).expanduser()
            if not p.is_file():
                raise FurutaError(f"config file {path!r} does not exist")
            if is_real_data_config(p):
                return ("real", load_real_config(p), str(p))
        seed = int(self.get_parameter("seed").value)
        mem = parse_memory(self.get_parameter("memory").value)
        kw = dict(optimizer=str(self.get_parameter("optimizer").value),
                  population=int(self.get_parameter("population").value),
                  iterations=int(self.get_parameter("iterations").value),
                  memory=mem, seed=None if seed < 0 else seed,
                  polish=bool(self.get_parameter("polish").value))
        try:
            if path:
                return load_config(path, **{**kw, "memory": memory_label(kw["memory"])})
            return IdentificationConfig(**kw)
        except (FurutaError, ValueError, TypeError) as e:
            raise FurutaError(f"invalid optimizer settings: {e}") from None

    def _progress(self, payload: dict[str, Any]) -> None:
        self._pub_progress.publish(String(data=json.dumps(payload)))

    def _work(self, train: list[str], test: list[str], config: Any, out_dir: str) -> None:
        from furuta_model.io.bags import read_experiment

        try:
            self._progress({"stage": "read", "done": 0, "total": len(train) + len(test)})
            tr = [read_experiment(p) for p in train]
            te = [read_experiment(p) for p in test]
            if isinstance(config, tuple):
                d, path = self._work_real(tr, te, config[1], config[2], out_dir)
            else:
                d, path = self._work_paper(tr, te, config, out_dir)
            self._finished.put(("ok", (d, path)))
        except Exception as e:  # a bad bag, a config error, anything: report it, the node lives on
            self._finished.put(("error", f"{type(e).__name__}: {e}"))

    def _work_paper(self, tr: list[Any], te: list[Any], config: Any, out_dir: str) -> tuple[dict[str, Any], Path]:
        from furuta_model.identification import identify
        from furuta_model.io.results import result_to_dict, write_result

        last = [0.0]

        def progress(stage: str, done: int, total: int, best: float) -> None:
            now = time.monotonic()
            if now - last[0] > 0.2 or done >= total:
                last[0] = now
                self._progress({"stage": stage, "done": int(done), "total": int(total),
                                "best_cost": float(best) if math.isfinite(best) else None})

        result = identify(tr, te, config, progress=progress)
        self.last_result = result
        d = result_to_dict(result)
        return d, write_result(d, out_dir)

    def _work_real(self, tr: list[Any], te: list[Any], cfg: Any, cfg_path: str,
                   out_dir: str) -> tuple[dict[str, Any], Path]:
        import warnings

        from furuta_model.io.results import real_result_to_dict, write_result
        from furuta_model.protocols import identify_real

        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # bound hits are in the result; the node logs them
            res = identify_real(tr, te, cfg, progress=lambda st, info: self._progress({"stage": st, "info": info}))
        d = real_result_to_dict(res, train=tr, test=te, config_file=cfg_path,
                                timing={"read": 0.0, "report": 0.0, "node_total": time.perf_counter() - t0})
        self.last_result = res
        return d, write_result(d, out_dir)

    def _poll_worker(self) -> None:
        try:
            kind, payload = self._finished.get_nowait()
        except queue.Empty:
            return
        if kind == "error":
            self._fail(payload)
            return
        d, path = payload
        for w in d.get("warnings", []):
            self.get_logger().warning(f"identification: {w}")
        why = _failed_fit(d, float(self.get_parameter("min_train_fit").value))
        if why is not None:
            self._fail(f"{why}; wrote {path} for inspection, model in use unchanged")
            return
        try:
            model = model_from_dict(d, source=str(path))
            if self._predict:
                self._pending = None
                self._warm(model)
                self._swap(model, f"identified, {path}")
            else:
                self.model = model
        except FurutaError as e:
            self._fail(f"the identified model cannot run: {e}")
            return
        self.last_error = None
        if model.structure == "paper":
            p = model.paper_params()
            self._pub_params.publish(params_message(p))
            # one atomic parameter change: the callback sees all six at once (and the model is already in)
            self.set_parameters_atomically([Parameter(n, value=float(getattr(p, n))) for n in PARAM_NAMES])
            self._pending = None
        else:
            self._pub_params.publish(physical_params_message(model))
        self.get_logger().info(f"identified {model.describe()}; wrote {path}")
        self._progress({"stage": "done", "params": d["params"], "result": str(path)})

    def _fail(self, message: str) -> None:
        self.last_error = message
        self.get_logger().error(f"identification failed: {message}")
        self._progress({"stage": "error", "message": message})

    # -- streaming prediction --------------------------------------------------------------------
    def _on_input(self, channel: str, v: float) -> None:
        if not math.isfinite(v):
            self.get_logger().warning(f"ignored non-finite {channel} input {v}", throttle_duration_sec=1.0)
            return
        if channel != "u":
            self._ref_live[channel] = True
        if self._pairing == "order":
            self._queues[channel].append(v)
            self._drain()
        else:
            self._latest[channel] = v

    def _on_js_only(self, msg: JointState) -> None:
        """JointState without message info: arrival estimated from the stream's stamps (see __init__)."""
        now = time.time_ns()
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp_ns < self._last_js_stamp or self._offset_ns is None:  # a new stream: a new offset
            self._offset_ns = now - stamp_ns
        self._last_js_stamp = stamp_ns
        self._offset_ns = min(self._offset_ns, now - stamp_ns)
        self._on_js(msg, {"received_timestamp": stamp_ns + self._offset_ns})

    def _on_js(self, msg: JointState, info: Any) -> None:
        self.n_measurements += 1
        arrived = _received_ns(info)
        if self._pairing == "order":
            self._js_queue.append((msg, arrived))
            self._drain()
        else:
            self._process(msg, arrived, dict(self._latest))

    def _needs_refs(self) -> bool:
        return bool(getattr(getattr(self.predictor, "plant", None), "controlled", False))

    def _ref_channels(self) -> list[str]:
        """Reference channels paired by order: those somebody publishes (checked once a second)."""
        if not self._needs_refs():
            return []
        now = time.monotonic()
        if now - self._ref_checked > 1.0:
            self._ref_checked = now
            for c, topic in zip(_CHANNELS[1:], REFERENCE_TOPICS):
                self._ref_live[c] = self._ref_live[c] or self.count_publishers(topic) > 0
        return [c for c in _CHANNELS[1:] if self._ref_live[c]]

    def _drain(self) -> None:
        refs = self._ref_channels()
        q = self._queues
        while self._js_queue and q["u"] and all(q[c] for c in refs):
            msg, arrived = self._js_queue.popleft()
            vals = {"u": q["u"].popleft(), "tt": 0.0, "ta": 0.0, "ff": 0.0}
            for c in refs:
                vals[c] = q[c].popleft()
            self._process(msg, arrived, vals)

    def _process(self, msg: JointState, arrived_ns: int, vals: dict[str, float]) -> None:
        lag = 1e-9 * (time.time_ns() - arrived_ns)
        if lag > self._lag_budget:
            if not self._lagging:
                self._lagging = True
                self.get_logger().warning(f"{lag * 1e3:.1f} ms behind the measurements (lag_budget "
                                          f"{self._lag_budget * 1e3:.0f} ms): "
                                          + ("dropping to catch up" if self._on_lag == "catch_up" else
                                             "holding the order (on_lag: hold_order)"), throttle_duration_sec=1.0)
            if self._on_lag == "catch_up":
                self.n_dropped += 1
                self._dropped_run += 1
                return
        elif self._lagging:
            self._lagging = False
            if self._dropped_run:
                self.predictor.reset(f"caught up: {self._dropped_run} measurement(s) dropped", new_run=False)
                self.get_logger().warning(f"caught up after dropping {self._dropped_run} measurement(s) "
                                          f"({self.n_dropped} in all); re-initialising from the latest",
                                          throttle_duration_sec=1.0)
                self._dropped_run = 0
            else:
                self.get_logger().info("back within the lag budget")
        if self._pending is not None:
            model, why = self._pending
            self._pending = None
            self._swap(model, why)
        self._predict_one(msg, vals)
        self.latencies.append(1e-9 * (time.time_ns() - arrived_ns))

    def _predict_one(self, msg: JointState, vals: dict[str, float]) -> None:
        try:
            names = list(msg.name)
            ia = names.index("arm_joint") if "arm_joint" in names else 0
            ip = names.index("pendulum_joint") if "pendulum_joint" in names else 1
            vel = msg.velocity
            pr = self.predictor.update(_stamp_s(msg), vals["u"], theta=msg.position[ia], beta=msg.position[ip],
                                       omega=vel[ia] if len(vel) > max(ia, ip) else None,
                                       beta_dot=vel[ip] if len(vel) > max(ia, ip) else None,
                                       target_theta=vals["tt"], target_alpha=vals["ta"], feedforward=vals["ff"])
        except (FurutaError, IndexError, ValueError) as e:
            self.get_logger().warning(f"skipped a JointState: {e}", throttle_duration_sec=1.0)
            return
        if pr.reset_reason is not None and pr.reset_reason != "start":
            self.get_logger().warning(f"predictor re-initialised: {pr.reset_reason}", throttle_duration_sec=1.0)
        n_re = getattr(self.predictor, "n_reanchors", 0)
        if n_re > self._reanchors_seen:  # the horizon guard re-anchored
            self.n_reanchors += n_re - self._reanchors_seen
            self._reanchors_seen = n_re
            self.get_logger().warning(f"horizon: a window's warm-started fit had lost the measurement; re-anchored "
                                      f"from the cold start (window fit {self.predictor.window_rms_counts:.2f} "
                                      f"counts RMS; {self.n_reanchors} in all)", throttle_duration_sec=1.0)
        notes = getattr(self.predictor, "notes", None)
        if notes:  # the lead-in's swap and the zero it estimated (or why it kept the fitted one)
            for level, text in self.predictor.pop_notes():
                (self.get_logger().warning if level == "warning" else self.get_logger().info)(text)
        mp, me = self._msg_pred, self._msg_err
        mp.header.stamp = me.header.stamp = msg.header.stamp
        mp.position = [pr.theta, pr.beta]
        mp.velocity = [pr.omega, pr.beta_dot]
        me.position = [msg.position[ia] - pr.theta, msg.position[ip] - pr.beta]
        self.n_predictions += 1
        self._out_pred.publish(mp)
        self._out_err.publish(me)
        if self._future is not None and self._mode == "closed_loop":
            self._forecast(msg.header.stamp)
        if getattr(self.predictor, "noise_model", None) is not None:  # horizon mode with a noise model
            mm = self._msg_model
            mm.header.stamp = msg.header.stamp
            mm.position = [pr.theta - pr.noise_theta, pr.beta - pr.noise_beta]
            self._out_model.publish(mm)
        if self._mode == "open_loop" and self.model.structure == "paper":
            mc = self._msg_corr
            mc.header.stamp = msg.header.stamp
            mc.position = [pr.beta_corrected]
            self._out_corr.publish(mc)

    def _release(self) -> None:
        if all(o.release() for o in self._outlets):
            self._release_timer.cancel()

    def latency_stats(self) -> dict[str, float]:
        """Latency (s) from each measurement's arrival to its prediction published: n, p50, p99, max."""
        if not self.latencies:
            return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan}
        a = np.asarray(self.latencies)
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    def busy(self) -> bool:
        """True while an identification runs."""
        return self._worker is not None and self._worker.is_alive()


def _failed_fit(d: dict[str, Any], min_fit: float) -> str | None:
    """Why a result must not replace the model in use (None: it may)."""
    cost = d.get("cost")
    if cost is None or not math.isfinite(float(cost)):
        return "the identification ended with a non-finite cost"
    tr = (d.get("summary") or {}).get("train") or {}
    for k in ("theta_fit", "beta_fit"):
        v = tr.get(k)
        if v is None or not math.isfinite(float(v)) or float(v) < min_fit:
            return (f"training {k.split('_')[0]} fit {v if v is None else round(float(v), 2)} % is below "
                    f"min_train_fit {min_fit:g} %: a failed fit")
    return None


def physical_params_message(model: IdentifiedModel) -> Float64MultiArray:
    """``/furuta/identified_params`` for a physical model: every parameter, labels in the dim."""
    names = sorted(model.params)
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=",".join(names), size=len(names), stride=len(names))]
    m.data = [float(model.params[n]) for n in names]
    return m


def main(args: list[str] | None = None) -> int:
    """Console entry ``furuta_identifier``: 0 on a clean stop, 2 on invalid start parameters.

    Life cycle: :func:`furuta_sim_node.spin.run_node`, whose executor (``qos.make_executor``) is the
    EventsExecutor: 12 us of CPU a message here against 342 us for the SingleThreadedExecutor
    (measured), which cannot keep five messages a sample at 500 Hz; it fails on callbacks that take
    the message info, so the node estimates arrival from the stamps (``message_info=False``).
    """

    def spin(executor: Any, node: IdentifierNode, stop: qos.StopFlag) -> int:
        # everything start-up made (modules, the node, the warmed kernels: 150 000 objects) leaves the
        # collector's view: a full collection over them took 70-110 ms in a measurement's callback
        # (measured), a queue of 35-55 samples at 500 Hz; collections now see only what the stream makes
        gc.collect()
        gc.freeze()
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.1)
        end = time.monotonic() + 0.3  # let the last predictions leave
        while time.monotonic() < end and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
        s = node.latency_stats()
        if s["n"]:
            print(f"furuta_identifier: {node.n_predictions} predictions for {node.n_measurements} measurements "
                  f"({node.n_dropped} dropped to catch up, {node.n_reanchors} horizon re-anchors), "
                  f"latency from arrival p50 {1e3 * s['p50']:.3f} ms, "
                  f"p99 {1e3 * s['p99']:.3f} ms", file=sys.stderr, flush=True)
        return 0

    return run_node("furuta_identifier", lambda: IdentifierNode(message_info=False), args, spin)


if __name__ == "__main__":
    sys.exit(main())
