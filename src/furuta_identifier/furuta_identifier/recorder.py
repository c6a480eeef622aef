"""ROS 2 recorder ``furuta_record``: topics into a rosbag2 bag (MCAP or SQLite3) written with ``rosbags``.

Parameters
----------
output : str
    Bag directory to create. An existing path is refused (exit status 2): a bag is never overwritten.
storage : str
    ``mcap`` (default) or ``sqlite3``.
topics : string array
    Topics to record (default ``/joint_states``, ``/furuta/voltage``, ``/furuta/applied_voltage``,
    ``/furuta/prediction``, ``/furuta/prediction_corrected``).
types : string array
    Extra ``topic=pkg/msg/Type`` pairs for topics whose type is not known statically; others are
    found by graph discovery.
idle_timeout : float
    Stop by itself (exit 0) after this many seconds without a message, once one has arrived (0: never).
duration : float
    Stop by itself after this many seconds of recording (0: never).
log_time : str
    The bag's log time: ``receive`` (default, wall-clock receive time, as ``ros2 bag record``: real
    time) or ``stamp`` (simulation time: a JointState at its header stamp, every other message 1 ns
    after the latest stamp seen; ``furuta-graph`` uses it in lockstep, so a lockstep bag's timeline is
    its samples' and matches the offline generator's, which logs each sample at its stamp).
outputs, samples_per_bag : string array, integer array
    A new bag per experiment (instead of ``output``): bag ``outputs[j]`` takes the next
    ``samples_per_bag[j]`` messages of every recorded topic, in arrival order per topic (one graph
    records several experiments, the simulator reset between them; see :class:`SplitSink`). Every
    bag is created at start; each is closed once it holds its messages of every topic, and the
    recorder stops by itself when the last one is.

Design:

* subscriptions are ``raw=True``: the CDR bytes DDS delivered are written as they are (rclpy's
  ``serialize_message`` adds junk bytes to JointState here), with the receive time in ns as the bag
  timestamp (as ``ros2 bag record`` does);
* the message types of the default topics are known statically, so their subscriptions exist from the
  start; for other topics the graph is polled every 0.1 s and the subscription is created as soon as
  the type is known. A message is never dropped for want of a bag connection: it is buffered until
  the connection exists;
* bags are written by :class:`furuta_model.io.bags.BagWriter` (the project's one bag writer);
  the writer runs in the executor thread; a 2000-deep reliable queue absorbs stalls (4 s at 500 Hz);
* crash tolerance: every ``FLUSH_PERIOD_S`` (0.25 s) the pending MCAP chunk is closed and written
  (SQLite3: committed), so a recorder killed by SIGKILL leaves a bag whose every message up to the
  last flush (and the complete records after it) ``furuta-bag repair DIR`` turns into a valid bag,
  marked ``furuta.interrupted`` in its ``custom_data``;
* SIGINT/SIGTERM set a flag that ends the spin between callbacks; what the subscriptions already
  hold is still written (until nothing has arrived for 0.2 s, at most 2 s: a message not taken is
  lost once its publisher goes away), and the bag is closed in a ``finally`` so metadata.yaml is
  written and the bag is complete and readable. Per-topic counts are logged at the end;
* each subscription logs ``matched TOPIC (N publisher(s))`` when its matched-publisher count rises
  (``Subscription.get_publisher_count``, the reader's side of the match), so a log shows when every
  recorded topic was connected.
"""
from __future__ import annotations

import importlib
import os
import struct
import sys
import time
from pathlib import Path
from typing import Any

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from furuta_sim_node import qos
from furuta_sim_node.spin import run_node

DEFAULT_TOPICS = ("/joint_states", "/furuta/voltage", "/furuta/applied_voltage",
                  "/furuta/prediction", "/furuta/prediction_corrected")

#: Types known statically, so no message of these topics waits for discovery.
KNOWN_TYPES: dict[str, str] = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/furuta/voltage": "std_msgs/msg/Float64",
    "/furuta/applied_voltage": "std_msgs/msg/Float64",
    "/furuta/prediction": "sensor_msgs/msg/JointState",
    "/furuta/prediction_corrected": "sensor_msgs/msg/JointState",
    "/furuta/identified_params": "std_msgs/msg/Float64MultiArray",
    "/clock": "rosgraph_msgs/msg/Clock",
}

STORAGES = ("mcap", "sqlite3")
#: ``log_time``: ``receive`` (wall-clock receive time, as ros2 bag record; real time) or ``stamp``
#: (simulation time: lockstep, where wall time says nothing about the samples; see _log_ns)
LOG_TIMES = ("receive", "stamp")
#: Types whose serialised message starts with a builtin_interfaces/Time (header.stamp or clock).
STAMPED_TYPES = {"sensor_msgs/msg/JointState", "rosgraph_msgs/msg/Clock"}
#: s between flushes to disk: a recorder killed by SIGKILL loses at most this much (``furuta-bag repair``)
FLUSH_PERIOD_S = 0.25

#: Reliable keep-all: the writer keeps what the recorder has not acknowledged (no overwrite, no loss).
RECORD_QOS = qos.STREAM


#: What furuta's publishers offer on the topics they own (written as offered_qos_profiles when a
#: topic's publishers are not discovered yet; furuta_sim_node.qos is the contract).
OFFERED_QOS: dict[str, Any] = {
    "/clock": qos.CLOCK_QOS,
    "/furuta/identified_params": QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                            reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL),
}


def _rosbags_qos(p: Any) -> Any:
    """An rclpy QoSProfile as a rosbags ``Qos`` (metadata.yaml's offered_qos_profiles)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def dur(d: Any) -> Any:
        ns = int(getattr(d, "nanoseconds", 0))
        if ns <= 0 or ns >= 2**63 - 1:  # rmw's default/infinite: what Jazzy's rosbag2 writes
            return QosTime(9223372036, 854775807)
        return QosTime(*divmod(ns, 1_000_000_000))

    def enum(cls: Any, v: Any, default: str) -> Any:
        name = getattr(v, "name", default)
        if name == "SYSTEM_DEFAULT":  # a contract profile, not a discovered one: what the RMW resolves it to
            name = default
        try:
            return cls[name]
        except KeyError:
            return cls[default]

    return Qos(enum(QosHistory, p.history, "KEEP_ALL"), int(p.depth),
               enum(QosReliability, p.reliability, "RELIABLE"), enum(QosDurability, p.durability, "VOLATILE"),
               dur(p.deadline), dur(p.lifespan), enum(QosLiveliness, p.liveliness, "AUTOMATIC"),
               dur(p.liveliness_lease_duration), bool(p.avoid_ros_namespace_conventions))


class RecorderError(RuntimeError):
    """A recorder setup problem (bad output path, storage, topic or type); the message says which."""


def _msg_class(type_name: str) -> Any:
    try:
        pkg, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise RecorderError(f"unknown message type {type_name!r} (expected pkg/msg/Type, importable)") from None


class BagSink:
    """The bag side of the recorder (no ROS), over :class:`furuta_model.io.bags.BagWriter`.

    Messages of a topic whose type is not registered yet are buffered, never dropped, and flushed in
    order when :meth:`add_topic` registers it.

    Parameters
    ----------
    output : path
        Bag directory to create; must not exist.
    storage : {"mcap", "sqlite3"}
    """

    def __init__(self, output: str | os.PathLike[str], storage: str = "mcap") -> None:
        from furuta_model.errors import FurutaError
        from furuta_model.io.bags import BagWriter

        if storage not in STORAGES:
            raise RecorderError(f"storage must be one of {STORAGES}, got {storage!r}")
        if not str(output):
            raise RecorderError("parameter 'output' (bag directory) is required")
        self.path = Path(output)
        try:
            self._writer = BagWriter(self.path, storage).open()
        except FurutaError as e:
            raise RecorderError(f"output: {e}") from None
        self._types: dict[str, str] = {}
        self._pending: dict[str, list[tuple[int, bytes]]] = {}
        self.closed = False

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return self._writer.counts

    def add_topic(self, topic: str, msgtype: str, offered_qos: Any = None) -> None:
        """Register ``topic`` with its type (and its publishers' QoS, rosbags ``Qos`` tuples; None: the
        furuta default, keep-all reliable) and flush anything buffered for it."""
        if topic in self._types:
            return
        try:
            self._writer.add_topic(topic, msgtype, offered_qos_profiles=offered_qos)
        except Exception as e:  # type not in the Jazzy typestore
            raise RecorderError(f"cannot record {topic} of type {msgtype}: {e}") from None
        self._types[topic] = msgtype
        for ts, data in self._pending.pop(topic, []):
            self._writer.write(topic, msgtype, ts, data)

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        """Write one serialised message (buffered while ``topic`` has no type yet)."""
        if self.closed:
            return
        ty = self._types.get(topic)
        if ty is None:
            self._pending.setdefault(topic, []).append((timestamp_ns, bytes(data)))
            return
        self._writer.write(topic, ty, timestamp_ns, data)

    def flush(self) -> None:
        """Put what was written on disk, so a killed recorder leaves a bag ``furuta-bag repair`` recovers."""
        if not self.closed:
            self._writer.flush()

    def close(self) -> None:
        """Close the bag (idempotent): writes metadata.yaml so the bag is complete."""
        if not self.closed:
            self.closed = True
            self._writer.close()


def _no_bag(topic: str) -> int:
    return 0


class SplitSink:
    """Several bags in turn, one per experiment, split by message count (no ROS).

    ``outputs[j]`` takes messages ``sum(samples[:j])`` .. ``sum(samples[:j+1]) - 1`` of each topic.
    A count, not a time, marks the boundary: the topics arrive on separate subscriptions in no fixed
    order between them, but each in order, and every experiment has one message a sample on each.
    Messages beyond the last bag's count go to the last bag (its counts then show the excess).

    Parameters
    ----------
    outputs : sequence of paths
        Bag directories to create; none may exist (all are created at once, so a clash fails first).
    samples : sequence of int
        Messages per topic in each bag (same length as ``outputs``).
    storage : {"mcap", "sqlite3"}
    on_close : callable, optional
        Called with each :class:`BagSink` once it is closed.
    """

    def __init__(self, outputs: Any, samples: Any, storage: str = "mcap", on_close: Any = None) -> None:
        outputs, samples = [str(o) for o in outputs], [int(n) for n in samples]
        if not outputs or len(outputs) != len(samples) or min(samples) < 1:
            raise RecorderError(f"outputs and samples_per_bag must be of one length, counts >= 1; got "
                                f"{len(outputs)} outputs and samples_per_bag {samples}")
        taken = [o for o in outputs if Path(o).exists()]
        if taken:
            raise RecorderError(f"outputs {taken} already exist: a bag is never overwritten")
        self._limits = samples
        self._on_close = on_close
        self.sinks: list[BagSink] = [BagSink(o, storage) for o in outputs]
        self.paths = [b.path for b in self.sinks]
        self._bag: dict[str, int] = {}  # topic -> index of the bag its next message goes to
        self._n: list[dict[str, int]] = [{} for _ in self.sinks]  # messages per topic in each bag
        self._topics: list[str] = []

    @property
    def complete(self) -> bool:
        """Every bag closed with its messages of every topic."""
        return self.sinks[-1].closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic, all bags together."""
        out: dict[str, int] = {}
        for b in self.sinks:
            for t, n in b.counts.items():
                out[t] = out.get(t, 0) + n
        return out

    def add_topic(self, topic: str, msgtype: str, offered_qos: Any = None) -> None:
        if topic not in self._bag:
            self._bag[topic] = 0
            self._topics.append(topic)
        for b in self.sinks:
            if not b.closed:
                b.add_topic(topic, msgtype, offered_qos)

    def bag_of(self, topic: str) -> int:
        """Index of the bag the next message of ``topic`` goes to."""
        return self._bag.get(topic, 0)

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        j = self._bag.get(topic, 0)
        self.sinks[j].write(topic, timestamp_ns, data)
        n = self._n[j][topic] = self._n[j].get(topic, 0) + 1
        if n == self._limits[j]:
            if j < len(self.sinks) - 1:
                self._bag[topic] = j + 1
            self._close_filled()

    def _close_filled(self) -> None:
        """Close, in order, every bag each topic has filled."""
        for j, b in enumerate(self.sinks):
            if b.closed:
                continue
            if all(self._n[j].get(t, 0) >= self._limits[j] for t in self._topics):
                b.close()
                if self._on_close is not None:
                    self._on_close(b)
            else:
                return

    def flush(self) -> None:
        for b in self.sinks:
            b.flush()

    def close(self) -> None:
        """Close every bag still open (idempotent)."""
        for b in self.sinks:
            if not b.closed:
                b.close()
                if self._on_close is not None:
                    self._on_close(b)


class RecorderNode(Node):
    """The recorder node; ``sink`` is the open :class:`BagSink` and ``stop_reason`` is set on a self-stop."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("furuta_record", **kwargs)
        output = self.declare_parameter("output", "").value
        storage = self.declare_parameter("storage", "mcap").value
        topics = list(self.declare_parameter("topics", list(DEFAULT_TOPICS)).value)
        extra = list(self.declare_parameter("types", [""]).value)
        self.idle_timeout = float(self.declare_parameter("idle_timeout", 0.0).value)
        self.duration = float(self.declare_parameter("duration", 0.0).value)
        outputs = [o for o in self.declare_parameter("outputs", [""]).value if o]
        per_bag = list(self.declare_parameter("samples_per_bag", [0]).value)
        log_time = str(self.declare_parameter("log_time", "receive").value)
        if log_time not in LOG_TIMES:
            raise RecorderError(f"log_time must be one of {LOG_TIMES}, got {log_time!r}")
        self._stamp_log = log_time == "stamp"
        self._sim_ns: dict[int, int] = {}  # latest simulation time seen, per bag (log_time stamp)
        if not output and not outputs:
            raise RecorderError("parameter 'output' (bag directory to create) is required")
        if not topics or any(not t.startswith("/") for t in topics):
            raise RecorderError(f"topics must be absolute topic names, got {topics}")
        self.types = dict(KNOWN_TYPES)
        for item in extra:
            if not item:
                continue
            if "=" not in item:
                raise RecorderError(f"types entries must be 'topic=pkg/msg/Type', got {item!r}")
            t, ty = item.split("=", 1)
            _msg_class(ty)
            self.types[t] = ty
        self.topics = topics
        if outputs:
            self.sink: Any = SplitSink(outputs, per_bag, storage, on_close=self._bag_closed)
            output = f"{len(outputs)} bags, {outputs[0]} .. {outputs[-1]}"
        else:
            self.sink = BagSink(output, storage)
        self._subs: dict[str, Any] = {}
        self._matched: dict[str, int] = {}
        self.stop_reason: str | None = None
        self._t0 = time.monotonic()
        self._t_last: float | None = None
        for t in topics:
            if t in self.types:
                self._subscribe(t, self.types[t])
        self._discover_timer = None
        if len(self._subs) < len(topics):
            self._discover_timer = self.create_timer(0.1, self._discover)
        self.create_timer(0.1, self._check_stop)
        self.create_timer(FLUSH_PERIOD_S, self.sink.flush)
        self.get_logger().info(f"recording {topics} into {output} ({storage})")

    def _subscribe(self, topic: str, type_name: str) -> None:
        cls = _msg_class(type_name)
        self.sink.add_topic(topic, type_name, self._offered_qos(topic))
        clock = self.get_clock()

        stamped = type_name in STAMPED_TYPES

        def cb(data: bytes, topic: str = topic) -> None:
            if self._stamp_log:
                self.sink.write(topic, self._log_ns(data, stamped, getattr(self.sink, "bag_of", _no_bag)(topic)),
                                data)
            else:
                self.sink.write(topic, clock.now().nanoseconds, data)
            self._t_last = time.monotonic()

        self._subs[topic] = self.create_subscription(cls, topic, cb, RECORD_QOS, raw=True)

    def _offered_qos(self, topic: str) -> list[Any]:
        """The topic's publishers' QoS (a discovered topic), else the furuta contract's profile for it."""
        contract = OFFERED_QOS.get(topic, qos.STREAM)
        profiles = []
        for i in self.get_publishers_info_by_topic(topic):
            p = i.qos_profile
            if p.history not in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
                # discovery does not carry history/depth (the RMW reports "unknown"): the contract's
                p = QoSProfile(history=contract.history, depth=contract.depth, reliability=p.reliability,
                               durability=p.durability, deadline=p.deadline, lifespan=p.lifespan,
                               liveliness=p.liveliness, liveliness_lease_duration=p.liveliness_lease_duration)
            profiles.append(p)
        if not profiles:
            profiles = [contract]
        out = []
        for p in profiles:
            key = (p.history, p.depth, p.reliability, p.durability)
            if key not in [(q.history, q.depth, q.reliability, q.durability) for q in out]:
                out.append(p)
        return [_rosbags_qos(p) for p in out]

    def _log_ns(self, data: bytes, stamped: bool, bag: int = 0) -> int:
        """Simulation-time log time: a stamped message's own stamp; any other message 1 ns after the
        latest stamp seen (it followed that sample: a command for k+1 is logged after JointState k and
        before k+1, so the reader's log-time pairing stays right), 0 before the first. Kept per bag:
        with a bag per experiment the simulator is reset between them and stamps start again at 0."""
        last = self._sim_ns.get(bag)
        if stamped and len(data) >= 12:
            sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
            t = sec * 1_000_000_000 + nsec
            self._sim_ns[bag] = t if last is None else max(last, t)
            return max(t, 0)
        return 0 if last is None else last + 1

    def _discover(self) -> None:
        missing = [t for t in self.topics if t not in self._subs]
        if not missing:
            self._discover_timer.cancel()
            return
        for name, types in self.get_topic_names_and_types():
            if name in missing and types:
                self.get_logger().info(f"discovered {name} ({types[0]})")
                self._subscribe(name, types[0])

    def _check_stop(self) -> None:
        for t, sub in self._subs.items():
            n = sub.get_publisher_count()
            if n > self._matched.get(t, 0):
                self.get_logger().info(f"matched {t} ({n} publisher(s))")
            self._matched[t] = n
        now = time.monotonic()
        if self.idle_timeout > 0 and self._t_last is not None and now - self._t_last > self.idle_timeout:
            self.stop_reason = f"no message for {self.idle_timeout:g} s (idle_timeout)"
        elif self.duration > 0 and now - self._t0 > self.duration:
            self.stop_reason = f"recorded for {self.duration:g} s (duration)"
        elif getattr(self.sink, "complete", False):
            self.stop_reason = "every bag complete"

    def summary(self, sink: Any = None) -> str:
        sink = self.sink if sink is None else sink
        if isinstance(sink, SplitSink):
            return f"{len(sink.paths)} bags {sink.paths[0]} .. {sink.paths[-1]}"
        c = sink.counts
        return f"bag {sink.path}: " + ", ".join(f"{t}={c.get(t, 0)}" for t in self.topics)

    def _bag_closed(self, sink: BagSink) -> None:
        print(f"furuta_record: closed {self.summary(sink)}", file=sys.stderr, flush=True)


def spin_until_quiet(executor: Any, node: Any, max_s: float, quiet_s: float, poll_s: float) -> None:
    """Spin ``executor`` until ``node`` has written nothing for ``quiet_s`` (at most ``max_s``): what
    already arrived after a stop is written, bounded while a publisher may still be streaming."""
    end = quiet = time.monotonic()
    end += max_s
    while rclpy.ok() and time.monotonic() < end and time.monotonic() - quiet < quiet_s:
        last = node._t_last
        executor.spin_once(timeout_sec=poll_s)
        if node._t_last != last:
            quiet = time.monotonic()


def main(args: list[str] | None = None) -> int:
    """Console entry ``furuta_record``: 0 after a clean stop (signal or self-stop), 2 on bad parameters."""
    # SIGINT/SIGTERM only set a flag (furuta_sim_node.spin.run_node): a callback is never cut half-way,
    # the bag is closed in finish

    def spin(executor: Any, node: RecorderNode, stop: qos.StopFlag) -> int:
        while rclpy.ok() and node.stop_reason is None and not stop:
            executor.spin_once(timeout_sec=0.1)
        if stop:
            spin_until_quiet(executor, node, 2.0, 0.2, 0.05)  # write what already arrived
        return 0

    def finish(node: RecorderNode) -> None:
        node.sink.close()
        msg = f"closed {node.summary()}" + (f" ({node.stop_reason})" if node.stop_reason else "")
        print(f"furuta_record: {msg}", file=sys.stderr, flush=True)

    return run_node("furuta_record", RecorderNode, args, spin, finish=finish, invalid="")


if __name__ == "__main__":
    sys.exit(main())
