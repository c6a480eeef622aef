"""Experiments from and to rosbag2 bags (mcap or sqlite3 storage, format version 9) via ``rosbags``.

Topics (all names are options):

* ``/joint_states`` (``sensor_msgs/msg/JointState``): joint ``arm_joint`` is theta, ``pendulum_joint``
  is beta from downward; position in rad, velocity in rad/s; the sample times are ``header.stamp``,
  which must be uniform.
* the input: ``/furuta/applied_voltage`` (``std_msgs/msg/Float64``, V) when the bag has it, exactly
  one message per JointState in the same order (paired by order); otherwise ``/furuta/voltage``
  (``std_msgs/msg/Float64``, V) aligned on the bag's log time: ``u[k]`` is the last voltage logged at
  or before JointState k was logged (0 V before the first one, which ``source`` reports).
* extras: every other ``std_msgs/msg/Float64`` topic under ``/furuta/`` (not the voltage topics, not
  ``/furuta/prediction*``) becomes ``Experiment.extras[<last name>]``, paired by order when it has one
  message per JointState, otherwise zero-order held on log time.

Bag time stays integer nanoseconds here; the :class:`~furuta_model.experiment.Experiment` has float
seconds from its first sample, and ``source`` records the original ``t0_ns``/``t1_ns``.

Bad data raises :class:`~furuta_model.errors.DataError` naming the bag, the topic and the time (s from
the first JointState), and nothing is returned half-done. An importer (CSV logs of real machines) only
has to write a bag with :func:`write_experiment_bag` or :class:`BagWriter`.

Examples
--------
>>> import tempfile, pathlib, numpy as np
>>> from furuta_model.experiment import Experiment
>>> e = Experiment("demo", 0.002, np.zeros(5), np.arange(5.0), np.zeros(5))
>>> d = pathlib.Path(tempfile.mkdtemp()) / "demo"
>>> _ = write_experiment_bag(d, e)
>>> read_experiment(d).theta.tolist()
[0.0, 1.0, 2.0, 3.0, 4.0]
"""
from __future__ import annotations

import functools
import math
import io
import hashlib
import os
import shutil
import struct
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import yaml
from numpy.typing import NDArray

from ..errors import DataError, InvalidInputError
from ..experiment import Experiment

__all__ = [
    "JOINT_STATE", "FLOAT64", "DEFAULT_JOINT_TOPIC", "DEFAULT_VOLTAGE_TOPIC", "DEFAULT_APPLIED_TOPIC",
    "read_experiment", "read_experiments", "write_experiment_bag", "BagWriter", "bag_writer",
    "joint_state_cdr", "float64_cdr", "typestore", "interrupted_note", "physical_range_problem",
    "RECORDING_MARK", "INTERRUPTED_KEY", "VOLTAGE_LIMIT", "MAX_ANGLE", "stream_qos", "mark_interrupted",
]

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64 = "std_msgs/msg/Float64"
DEFAULT_JOINT_TOPIC = "/joint_states"
DEFAULT_VOLTAGE_TOPIC = "/furuta/voltage"
DEFAULT_APPLIED_TOPIC = "/furuta/applied_voltage"
#: Topics under this prefix are never read as extras (the identifier's own output).
PREDICTION_PREFIX = "/furuta/prediction"
#: Refuse a gap: a stamp period longer than this many median periods.
GAP_FACTOR = 1.5
#: Refuse (or resample) a rate whose period standard deviation exceeds this fraction of the median.
JITTER_TOLERANCE = 0.01

_STORAGES = ("mcap", "sqlite3")
#: File a :class:`BagWriter` keeps in the bag directory while it is open (removed by ``close``): a bag
#: that still has it was not closed, and ``furuta-bag repair`` takes its storage and custom_data from it.
RECORDING_MARK = "furuta-recording.yaml"
#: ``custom_data`` key a repaired (interrupted) bag carries: what was recovered and what was lost.
INTERRUPTED_KEY = "furuta.interrupted"
#: ``ros_distro`` in metadata.yaml: the message definitions and type hashes are Jazzy's.
ROS_DISTRO = "jazzy"
_CDR_LE = b"\x00\x01\x00\x00"


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy typestore of ``rosbags`` (cached)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


# --------------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------------


class _Bag:
    """Error context: everything a message needs to name the bag, topic and time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.t0: int | None = None  # first JointState stamp, ns

    def at(self, stamp_ns: int | None) -> str:
        if stamp_ns is None or self.t0 is None:
            return ""
        return f" at t={(int(stamp_ns) - self.t0) * 1e-9:.6f} s"

    def error(self, msg: str, topic: str | None = None, stamp_ns: int | None = None) -> DataError:
        where = f", topic {topic}" if topic else ""
        return DataError(f"bag {self.path}{where}{self.at(stamp_ns)}: {msg}")


def _read_metadata(bag: _Bag) -> dict[str, Any]:
    p = bag.path
    if not p.exists():
        raise bag.error("does not exist (give the bag directory, the one holding metadata.yaml)")
    if not p.is_dir():
        raise bag.error("is not a rosbag2 bag directory (expected a directory holding metadata.yaml "
                        "and its .mcap/.db3 files)")
    meta = p / "metadata.yaml"
    if not meta.is_file():
        killed = (p / RECORDING_MARK).is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))
        raise bag.error("metadata.yaml is missing: " + (
            f"the bag was not closed (its writer was killed?); 'furuta-bag repair {p}' makes it a valid "
            "bag holding every message that reached the disk, marked as interrupted" if killed else
            "not a rosbag2 directory"))
    try:
        dct = yaml.safe_load(meta.read_text())
        info = dct["rosbag2_bagfile_information"]
        files = [p / Path(x).name for x in info["relative_file_paths"]]
        storage = str(info["storage_identifier"])
    except Exception as exc:  # noqa: BLE001 - any malformed metadata is a corrupt bag
        raise bag.error(f"metadata.yaml is corrupt ({type(exc).__name__}: {exc})") from None
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise bag.error(f"data files listed in metadata.yaml are missing: {missing}")
    return {"info": info, "files": files, "storage": storage}


def _sha256_16(files: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(files, key=lambda x: x.name):
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def _float64_values(raws: Sequence[bytes], topic: str, bag: _Bag, logs: NDArray[np.int64]) -> NDArray[np.float64]:
    """Decode std_msgs/Float64 CDR payloads (4-byte encapsulation header + one float64)."""
    out = np.empty(len(raws))
    for i, r in enumerate(raws):
        if len(r) < 12:
            raise bag.error(f"message {i} is not a valid Float64 ({len(r)} bytes)", topic, int(logs[i]))
        out[i] = struct.unpack_from("<d" if r[1] == 1 else ">d", r, 4)[0]
    return out


class _JointStateMsg:
    __slots__ = ("stamp_ns", "name", "position", "velocity")

    def __init__(self, stamp_ns: int, name: tuple[str, ...], position: Sequence[float],
                 velocity: Sequence[float]) -> None:
        self.stamp_ns, self.name, self.position, self.velocity = stamp_ns, name, position, velocity


class _JointStateDecoder:
    """Decode JointState CDR: a struct fast path for little-endian messages whose frame_id and names
    repeat (cached by their bytes), the typestore for anything else. Equivalence is tested."""

    def __init__(self) -> None:
        self._layouts: dict[bytes, tuple[tuple[str, ...], int]] = {}

    @staticmethod
    def _layout(r: bytes) -> tuple[tuple[str, ...], int]:
        # offsets are absolute in r; CDR alignment is relative to the byte after the 4-byte header
        o = 12
        (ln,) = struct.unpack_from("<I", r, o)
        o += 4 + ln
        o += -(o - 4) % 4
        (cnt,) = struct.unpack_from("<I", r, o)
        o += 4
        names = []
        for _ in range(cnt):
            o += -(o - 4) % 4
            (ln,) = struct.unpack_from("<I", r, o)
            if ln < 1 or o + 4 + ln > len(r):
                raise ValueError("bad string length")
            names.append(r[o + 4: o + 3 + ln].decode())
            o += 4 + ln
        o += -(o - 4) % 4
        return tuple(names), o

    @staticmethod
    def _f64seq(r: bytes, o: int) -> tuple[tuple[float, ...], int]:
        o += -(o - 4) % 4
        (cnt,) = struct.unpack_from("<I", r, o)
        o += 4
        if not cnt:
            return (), o
        o += -(o - 4) % 8
        vals = struct.unpack_from(f"<{cnt}d", r, o)
        return vals, o + 8 * cnt

    def __call__(self, r: bytes) -> _JointStateMsg:
        if len(r) < 16 or r[:2] != b"\x00\x01":
            m = typestore().deserialize_cdr(r, JOINT_STATE)
            return _JointStateMsg(int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec),
                                  tuple(m.name), m.position, m.velocity)
        sec, nsec = struct.unpack_from("<iI", r, 4)
        # the key spans frame_id and the names; its end is found by parsing once per distinct layout
        hit = None
        for key, lay in self._layouts.items():
            if r.startswith(key, 12):
                hit = lay
                break
        if hit is None:
            hit = self._layout(r)
            self._layouts[r[12:hit[1]]] = hit
            if len(self._layouts) > 64:
                self._layouts.pop(next(iter(self._layouts)))
        names, o = hit
        pos, o = self._f64seq(r, o)
        vel, o = self._f64seq(r, o)
        _eff, o = self._f64seq(r, o)
        if o > len(r):
            raise ValueError("message shorter than its fields")
        return _JointStateMsg(sec * 1_000_000_000 + nsec, names, pos, vel)


def _check_finite(x: NDArray[np.float64], what: str, topic: str, bag: _Bag, stamps: NDArray[np.int64]) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise bag.error(f"{what} is {x[i]} (non-finite) in message {i} ({int(bad.sum())} bad samples)",
                        topic, int(stamps[i]))


#: Default limit on the applied voltage, V: the QUBE-Servo 2's amplifier and the simulator's
#: ``voltage_limit``; a bag may state its own in ``custom_data["furuta.voltage_limit"]``.
VOLTAGE_LIMIT = 10.0
#: No encoder counter reaches this angle (rad; 160,000 turns): anything beyond is not a measurement.
MAX_ANGLE = 1.0e6


def physical_range_problem(ts: float, theta: NDArray[np.float64], beta: NDArray[np.float64],
                           u: NDArray[np.float64] | None = None, omega: NDArray[np.float64] | None = None,
                           beta_dot: NDArray[np.float64] | None = None,
                           voltage_limit: float | None = VOLTAGE_LIMIT) -> tuple[int, str] | None:
    """The first non-physical sample, as ``(index, what)``, or None.

    Non-physical: ``|u|`` above ``voltage_limit`` (V; None: not checked), an angle beyond
    :data:`MAX_ANGLE`, an angle step between two samples of more than half a turn (pi rad: an
    encoder read every ``ts`` cannot tell a larger step from its opposite, so no encoder at 500 Hz
    records it) and a rate beyond pi/ts (1571 rad/s at 500 Hz) in the velocity fields.
    """
    checks: list[tuple[int, str]] = []

    def first(mask: NDArray[np.bool_], what: Any) -> None:
        if mask.any():
            i = int(np.flatnonzero(mask)[0])
            checks.append((i, what(i)))

    rate_max = math.pi / ts
    for name, x in (("theta", theta), ("beta", beta)):
        x = np.asarray(x, dtype=np.float64)
        first(np.abs(x) > MAX_ANGLE, lambda i, x=x, name=name: f"{name} = {x[i]:g} rad is beyond any encoder's "
              f"range (|angle| <= {MAX_ANGLE:g} rad)")
        if x.size > 1:
            with np.errstate(invalid="ignore", over="ignore"):
                step = np.abs(np.diff(x))
            first(np.concatenate([[False], step > math.pi]), lambda i, x=x, name=name: (
                f"{name} moves {x[i] - x[i - 1]:g} rad in one sample of {ts:g} s: more than half a turn, "
                f"which an encoder read every {ts:g} s cannot record"))
    for name, x in (("omega", omega), ("beta_dot", beta_dot)):
        if x is not None:
            x = np.asarray(x, dtype=np.float64)
            first(np.abs(x) > rate_max, lambda i, x=x, name=name: (
                f"{name} = {x[i]:g} rad/s is beyond what an encoder read every {ts:g} s records "
                f"(|rate| <= pi/ts = {rate_max:.0f} rad/s)"))
    if u is not None and voltage_limit is not None:
        uu = np.asarray(u, dtype=np.float64)
        first(np.abs(uu) > voltage_limit * (1 + 1e-9), lambda i: (
            f"voltage {uu[i]:g} V is beyond the data's limit of +/-{voltage_limit:g} V"))
    return min(checks) if checks else None


def _zoh(log_src: NDArray[np.int64], values: NDArray[np.float64],
         log_at: NDArray[np.int64]) -> tuple[NDArray[np.float64], int]:
    """Last value logged at or before each ``log_at``; 0 before the first. Returns (values, n_before)."""
    order = np.argsort(log_src, kind="stable")
    ls, vs = log_src[order], values[order]
    idx = np.searchsorted(ls, log_at, side="right") - 1
    out = np.where(idx >= 0, vs[np.clip(idx, 0, None)], 0.0)
    return out.astype(np.float64), int(np.count_nonzero(idx < 0))


def read_experiment(
    path: str | Path,
    *,
    joint_topic: str = DEFAULT_JOINT_TOPIC,
    voltage_topic: str | None = None,
    applied_topic: str | None = DEFAULT_APPLIED_TOPIC,
    arm_joint: str = "arm_joint",
    pendulum_joint: str = "pendulum_joint",
    resample: bool = False,
    extra_topics: Sequence[str] | Mapping[str, str] | None = None,
    voltage_limit: float | None = None,
) -> Experiment:
    """Read one experiment from a rosbag2 bag directory.

    Parameters
    ----------
    path : str or Path
        Bag directory (holding ``metadata.yaml``).
    joint_topic : str
        ``sensor_msgs/msg/JointState`` topic; its ``header.stamp`` gives the sample times.
    voltage_topic : str, optional
        Commanded-voltage topic (``std_msgs/msg/Float64``, V), used when the bag has no
        ``applied_topic``; aligned on log time. Default ``/furuta/voltage``.
    applied_topic : str or None
        Applied-voltage topic, one message per JointState, paired by order; preferred when present.
        None: always use ``voltage_topic``.
    arm_joint, pendulum_joint : str
        Joint names of theta and beta in the JointState messages.
    resample : bool
        When the stamps are not uniform (period std > 1 % of the median), False refuses the bag and
        True resamples every channel onto the uniform grid of the median period by linear
        interpolation (``source["resampled"]`` says which). Gaps are refused either way.
    extra_topics : sequence of topics, mapping name -> topic, or None
        None: every other Float64 topic under ``/furuta/`` (see module docstring); a sequence or
        mapping: exactly these (each must exist and be ``std_msgs/msg/Float64``); ``()``: none.
    voltage_limit : float, optional
        |u| above this (V) is refused; default the bag's ``custom_data["furuta.voltage_limit"]``, else
        :data:`VOLTAGE_LIMIT` (10 V). Angles and rates beyond what an encoder read at the bag's rate
        records are refused too (:func:`physical_range_problem`).

    Returns
    -------
    Experiment
        Named after the bag directory; ``ts`` is the mean stamp period (s); ``x0`` the first sample
        (rates from the velocity fields when present, else a forward difference); ``source`` the
        provenance (bag, storage, topics and pairing, ``t0_ns``/``t1_ns``, message counts, ``sha256``
        of the data files (16 hex), ``resampled``, ``custom_data``, ``interrupted``: the repair note
        of a bag whose writer was killed and that ``furuta-bag repair`` made valid, else None).

    Raises
    ------
    DataError
        Missing path, metadata or topic, wrong message type, missing joint, NaN, non-monotonic or
        duplicated stamps, gaps, non-uniform rate (unless ``resample``), truncated or corrupt storage.
        The message names the bag, the topic and the time from the first sample.
    """
    p = Path(path).expanduser()
    bag = _Bag(p)
    meta = _read_metadata(bag)
    vtopic = voltage_topic if voltage_topic is not None else DEFAULT_VOLTAGE_TOPIC
    raw = _read_raw(bag, joint_topic, applied_topic, vtopic, extra_topics)
    js = _decode_joint_states(bag, raw, joint_topic, arm_joint, pendulum_joint)
    notes: list[str] = []
    velocity_src = _velocity_source(bag, js, joint_topic, arm_joint, pendulum_joint, notes)
    med, jitter, uniform = _check_stamps(bag, js.stamps, joint_topic, resample)
    custom = {str(k): str(v) for k, v in dict(meta["info"].get("custom_data") or {}).items()}
    interrupted = custom.get(INTERRUPTED_KEY)
    u, n_before = _read_input(bag, raw, js, joint_topic, interrupted, notes)
    extras, extras_src = _read_extras(bag, raw, js)

    theta, beta = js.pos[:, 0].copy(), js.pos[:, 1].copy()
    omega = js.vel[:, 0].copy() if velocity_src == "field" else None
    beta_dot = js.vel[:, 1].copy() if velocity_src == "field" else None
    _refuse_non_physical(bag, raw.in_topic, joint_topic, js.stamps, float(med) * 1e-9, theta, beta, u, omega,
                         beta_dot, voltage_limit, custom)

    resample_info: dict[str, Any] | None = None
    if uniform:
        ts = (int(js.stamps[-1]) - int(js.stamps[0])) / (js.n - 1) * 1e-9
    else:
        (theta, beta, u, omega, beta_dot), extras, ts, resample_info = _resample_uniform(
            js.stamps, med, jitter, (theta, beta, u, omega, beta_dot), extras, notes)

    if velocity_src == "field" and u[0] != 0.0:
        notes.append(f"u[0] = {u[0]:g} V: omega[0] already responds to it; x0 is the measured first sample "
                     "and the model's state before it follows for each parameter set "
                     "(furuta_model.initial_state), the identification estimating it when the record does "
                     "not start at rest")
    source = _source(p, meta, joint_topic, (arm_joint, pendulum_joint), velocity_src, raw, js, n_before,
                     extras_src, uniform, resample_info, jitter, custom, interrupted, notes)
    x0 = Experiment.initial_state(theta, beta, ts, omega, beta_dot)
    try:
        return Experiment(name=p.name, ts=ts, u=u, theta=theta, beta=beta, omega=omega, beta_dot=beta_dot,
                          x0=x0, source=source, extras=extras)
    except InvalidInputError as exc:
        raise bag.error(str(exc)) from None


def _source(p: Path, meta: dict[str, Any], joint_topic: str, joints: tuple[str, str], velocity_src: str, raw: _Raw,
            js: _Joints, n_before: int, extras_src: dict[str, dict[str, Any]], uniform: bool,
            resample_info: dict[str, Any] | None, jitter: float, custom: dict[str, str], interrupted: str | None,
            notes: list[str]) -> dict[str, Any]:
    """The provenance of an experiment read from a bag (``Experiment.source``)."""
    return {
        "bag": str(p),
        "storage": meta["storage"],
        "rosbag2_version": meta["info"].get("version"),
        "ros_distro": meta["info"].get("ros_distro"),
        "joint_topic": joint_topic,
        "joints": {"theta": joints[0], "beta": joints[1]},
        "velocity": velocity_src,
        "input_topic": raw.in_topic,
        "input_pairing": raw.pairing,
        "samples_before_first_input": n_before,
        "extras": extras_src,
        "ignored_topics": raw.ignored,
        "t0_ns": int(js.stamps[0]),
        "t1_ns": int(js.stamps[-1]),
        "log_t0_ns": int(js.js_log[0]),
        "log_t1_ns": int(js.js_log[-1]),
        "message_counts": raw.counts,
        "sha256": _sha256_16(meta["files"]),
        "resampled": not uniform,
        "resample": resample_info,
        "period_std_rel": jitter,
        "custom_data": custom,
        "interrupted": interrupted,
        "notes": notes,
    }


class _Raw:
    """The wanted topics of one bag as read: raw CDR payloads and log times per topic, plus the choice
    of input topic (and its pairing), the extras map and the ignored topics."""

    def __init__(self, counts: dict[str, int], in_topic: str, pairing: str, extras_map: dict[str, str],
                 ignored: list[str], raws: dict[str, list[bytes]], logs: dict[str, list[int]]) -> None:
        self.counts, self.in_topic, self.pairing = counts, in_topic, pairing
        self.extras_map, self.ignored, self.raws, self.logs = extras_map, ignored, raws, logs


_Topics = dict[str, tuple[str, int, Any]]  # topic -> (msgtype, message count, connections)


def _need(bag: _Bag, topics: _Topics, topic: str, msgtype: str, role: str) -> None:
    """Refuse a missing topic or one of the wrong type."""
    if topic not in topics:
        raise bag.error(f"{role} topic is missing; the bag has {sorted(topics)}", topic)
    if topics[topic][0] != msgtype:
        raise bag.error(f"{role} topic has type {topics[topic][0]}, expected {msgtype}", topic)


def _choose_input(bag: _Bag, topics: _Topics, applied_topic: str | None, vtopic: str) -> tuple[str, str]:
    """The input topic and its pairing: the applied voltage by order when present, else the commanded
    voltage on log time."""
    if applied_topic is not None and applied_topic in topics:
        in_topic, pairing = applied_topic, "order"
    elif vtopic in topics:
        in_topic, pairing = vtopic, "log_time"
    else:
        tried = [t for t in (applied_topic, vtopic) if t is not None]
        raise bag.error(f"no input topic: none of {tried} is in the bag (it has {sorted(topics)})", tried[-1])
    _need(bag, topics, in_topic, FLOAT64, "input")
    return in_topic, pairing


def _extras_map(bag: _Bag, topics: _Topics, extra_topics: Sequence[str] | Mapping[str, str] | None,
                vtopic: str, applied_topic: str | None) -> tuple[dict[str, str], list[str]]:
    """Extra name -> topic (every other Float64 topic under /furuta/ when ``extra_topics`` is None),
    and the /furuta/ topics ignored for not being Float64."""
    voltage_like = {vtopic, DEFAULT_VOLTAGE_TOPIC, DEFAULT_APPLIED_TOPIC} | ({applied_topic} - {None})
    ignored: list[str] = []
    extras_map: dict[str, str] = {}
    if extra_topics is None:
        found = []
        for t, (mt, _, _) in sorted(topics.items()):
            if not t.startswith("/furuta/") or t in voltage_like or t.startswith(PREDICTION_PREFIX):
                continue
            if mt != FLOAT64:
                ignored.append(t)
                continue
            found.append(t)
        last = [t.rsplit("/", 1)[-1] for t in found]
        for t, nm in zip(found, last):
            # two topics with one last name (/furuta/a/x, /furuta/b/x): name both by their path
            extras_map[nm if last.count(nm) == 1 else t[len("/furuta/"):].replace("/", "_")] = t
    else:
        items = extra_topics.items() if isinstance(extra_topics, Mapping) else \
            ((t.rsplit("/", 1)[-1], t) for t in extra_topics)
        for name, t in items:
            _need(bag, topics, t, FLOAT64, f"extra {name!r}")
            if name in extras_map:
                raise InvalidInputError(f"extra_topics: two topics map to the extra name {name!r}")
            extras_map[name] = t
    return extras_map, ignored


def _read_raw(bag: _Bag, joint_topic: str, applied_topic: str | None, vtopic: str,
              extra_topics: Sequence[str] | Mapping[str, str] | None) -> _Raw:
    """Open the bag, choose its topics and read their messages (all of them, or a DataError)."""
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(bag.path)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a corrupt bag
        raise bag.error(f"cannot open the bag, it is corrupt or truncated ({type(exc).__name__}: {exc}); "
                        "'furuta-bag verify' tells more; re-record it") from None
    try:
        topics = {t: (info.msgtype, int(info.msgcount), info.connections) for t, info in reader.topics.items()}
        counts = {t: c for t, (_, c, _) in topics.items()}
        _need(bag, topics, joint_topic, JOINT_STATE, "joint-state")
        in_topic, pairing = _choose_input(bag, topics, applied_topic, vtopic)
        extras_map, ignored = _extras_map(bag, topics, extra_topics, vtopic, applied_topic)
        wanted = [joint_topic, in_topic, *extras_map.values()]
        raws, logs = _read_messages(bag, reader, [c for t in wanted for c in topics[t][2]], wanted)
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass

    for t in wanted:
        if len(raws[t]) != counts[t]:
            raise bag.error(f"truncated or corrupt bag: metadata.yaml lists {counts[t]} messages, "
                            f"the storage holds {len(raws[t])}", t)
    return _Raw(counts, in_topic, pairing, extras_map, ignored, raws, logs)


def _read_messages(bag: _Bag, reader: Any, conns: list[Any],
                   wanted: list[str]) -> tuple[dict[str, list[bytes]], dict[str, list[int]]]:
    """Raw payloads and log times of the given connections, per topic."""
    raws: dict[str, list[bytes]] = {t: [] for t in wanted}
    logs: dict[str, list[int]] = {t: [] for t in wanted}
    last = (None, None)
    try:
        for conn, logt, data in reader.messages(connections=conns):
            raws[conn.topic].append(bytes(data))
            logs[conn.topic].append(int(logt))
            last = (conn.topic, int(logt))
    except Exception as exc:  # noqa: BLE001 - corrupt or truncated storage
        where = f" after the message on {last[0]} logged at {last[1]} ns" if last[0] else ""
        raise bag.error(f"the bag's storage is corrupt or truncated{where} "
                        f"({type(exc).__name__}: {exc})") from None
    return raws, logs


class _Joints:
    """Decoded JointStates: stamps and log times (ns), positions and velocities (n, 2) of theta and beta,
    and which messages had velocities."""

    def __init__(self, stamps: NDArray[np.int64], js_log: NDArray[np.int64], pos: NDArray[np.float64],
                 vel: NDArray[np.float64], has_vel: NDArray[np.bool_]) -> None:
        self.stamps, self.js_log, self.pos, self.vel, self.has_vel = stamps, js_log, pos, vel, has_vel

    @property
    def n(self) -> int:
        return len(self.stamps)

    def truncate(self, m: int) -> None:
        """Keep the first ``m`` samples."""
        self.stamps, self.pos, self.vel, self.js_log = self.stamps[:m], self.pos[:m], self.vel[:m], self.js_log[:m]


def _decode_joint_states(bag: _Bag, raw: _Raw, joint_topic: str, arm_joint: str, pendulum_joint: str) -> _Joints:
    """Decode every JointState, picking theta and beta by joint name (sets ``bag.t0``)."""
    n = len(raw.raws[joint_topic])
    if n < 2:
        raise bag.error(f"need at least 2 JointState messages, found {n}", joint_topic)
    js_log = np.asarray(raw.logs[joint_topic], dtype=np.int64)
    stamps = np.empty(n, dtype=np.int64)
    pos = np.empty((n, 2))
    vel = np.full((n, 2), np.nan)
    has_vel = np.zeros(n, dtype=bool)
    decoder = _JointStateDecoder()
    index_cache: dict[tuple[str, ...], tuple[int, int]] = {}
    for i, r in enumerate(raw.raws[joint_topic]):
        try:
            m = decoder(r)
        except Exception as exc:  # noqa: BLE001
            raise bag.error(f"message {i} cannot be decoded as JointState ({type(exc).__name__}: {exc})",
                            joint_topic, int(js_log[i])) from None
        stamps[i] = m.stamp_ns
        if i == 0:
            bag.t0 = int(stamps[0])
        names = m.name
        ij = index_cache.get(names)
        if ij is None:
            for jn in (arm_joint, pendulum_joint):
                if jn not in names:
                    raise bag.error(f"joint {jn!r} is missing from message {i} (names {list(names)}); "
                                    "map them with arm_joint/pendulum_joint (furuta-identify/furuta-discover "
                                    "--joints ARM,PENDULUM)", joint_topic, int(stamps[i]))
            ij = index_cache[names] = (names.index(arm_joint), names.index(pendulum_joint))
        if len(m.position) != len(names):
            raise bag.error(f"message {i} has {len(m.position)} positions for {len(names)} joints",
                            joint_topic, int(stamps[i]))
        pos[i, 0], pos[i, 1] = m.position[ij[0]], m.position[ij[1]]
        if len(m.velocity) == len(names):
            vel[i, 0], vel[i, 1] = m.velocity[ij[0]], m.velocity[ij[1]]
            has_vel[i] = True
        elif len(m.velocity):
            raise bag.error(f"message {i} has {len(m.velocity)} velocities for {len(names)} joints",
                            joint_topic, int(stamps[i]))
    return _Joints(stamps, js_log, pos, vel, has_vel)


def _velocity_source(bag: _Bag, js: _Joints, joint_topic: str, arm_joint: str, pendulum_joint: str,
                     notes: list[str]) -> str:
    """Refuse non-finite positions and partial velocities; ``"field"`` when the rates are usable, else
    ``"none"``. A velocity field that is absent (or all NaN, ROS's "unknown") means no rates."""
    stamps, vel, has_vel = js.stamps, js.vel, js.has_vel
    _check_finite(js.pos[:, 0], f"position of {arm_joint!r}", joint_topic, bag, stamps)
    _check_finite(js.pos[:, 1], f"position of {pendulum_joint!r}", joint_topic, bag, stamps)
    if has_vel.all() and not np.isnan(vel).all():
        _check_finite(vel[:, 0], f"velocity of {arm_joint!r}", joint_topic, bag, stamps)
        _check_finite(vel[:, 1], f"velocity of {pendulum_joint!r}", joint_topic, bag, stamps)
        return "field"
    if has_vel.any() and not np.isnan(vel[has_vel]).all():
        i = int(np.flatnonzero(~has_vel)[0])
        raise bag.error(f"message {i} has no velocity while others have", joint_topic, int(stamps[i]))
    if has_vel.any():
        notes.append("velocity fields are all NaN: rates not used")
    return "none"


def _check_stamps(bag: _Bag, stamps: NDArray[np.int64], joint_topic: str,
                  resample: bool) -> tuple[float, float, bool]:
    """Stamps strictly increasing, no gaps, uniform (or ``resample``): (median period ns, relative
    period std, uniform)."""
    d = np.diff(stamps)
    if (d <= 0).any():
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        kind = "duplicated stamp (same as the previous message)" if d[i - 1] == 0 else \
            f"non-monotonic stamp ({-d[i - 1] * 1e-9:.6f} s before the previous message)"
        raise bag.error(f"{kind} in message {i}", joint_topic, int(stamps[i]))
    med = float(np.median(d))
    big = d > GAP_FACTOR * med
    if big.any():
        i = int(np.flatnonzero(big)[0])
        raise bag.error(f"gap of {d[i] * 1e-9:.6f} s between messages {i} and {i + 1} (median period "
                        f"{med * 1e-9:.6f} s; {int(big.sum())} gaps); split the bag or re-record",
                        joint_topic, int(stamps[i]))
    jitter = float(np.std(d)) / med
    uniform = jitter <= JITTER_TOLERANCE
    if not uniform and not resample:
        raise bag.error(f"non-uniform sample rate: period std is {100 * jitter:.2f} % of the median "
                        f"{med * 1e-9:.6f} s (tolerance {100 * JITTER_TOLERANCE:g} %); pass resample=True "
                        "to resample onto a uniform grid by linear interpolation", joint_topic, int(stamps[0]))
    return med, jitter, uniform


def _read_input(bag: _Bag, raw: _Raw, js: _Joints, joint_topic: str, interrupted: str | None,
                notes: list[str]) -> tuple[NDArray[np.float64], int]:
    """The input u per sample and the number of samples before the first logged voltage. On an
    interrupted recording paired by order, both streams are cut to their common prefix (``js`` too)."""
    in_topic, n = raw.in_topic, js.n
    in_log = np.asarray(raw.logs[in_topic], dtype=np.int64)
    uvals = _float64_values(raw.raws[in_topic], in_topic, bag, in_log)
    if interrupted is not None:
        notes.append(f"interrupted recording (custom_data {INTERRUPTED_KEY}): {interrupted}")
        if raw.pairing == "order" and uvals.size != n and min(uvals.size, n) >= 2:
            # the writer died with messages of one topic still queued: both streams are prefixes from
            # sample 0, so the common prefix pairs; the rest of the longer one has no partner
            m = min(uvals.size, n)
            notes.append(f"interrupted: {n} JointStates and {uvals.size} applied voltages recorded; the first "
                         f"{m} of each are paired, the rest dropped")
            n = m
            uvals, in_log = uvals[:m], in_log[:m]
            js.truncate(m)
    if raw.pairing == "order":
        if uvals.size != n:
            raise bag.error(f"has {uvals.size} messages but {joint_topic} has {n}: the applied voltage must be "
                            "one message per JointState (pass applied_topic=None to align the commanded "
                            "voltage on log time instead)", in_topic)
        _check_finite(uvals, "voltage", in_topic, bag, js.stamps)
        return uvals, 0
    if uvals.size == 0:
        raise bag.error("has no messages", in_topic)
    bad = ~np.isfinite(uvals)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        k = int(np.searchsorted(js.js_log, in_log[i], side="left"))
        raise bag.error(f"voltage is {uvals[i]} (non-finite) in message {i}, logged "
                        f"{(in_log[i] - js.js_log[0]) * 1e-9:.6f} s after the first JointState",
                        in_topic, int(js.stamps[min(k, n - 1)]))
    u, n_before = _zoh(in_log, uvals, js.js_log)
    if n_before:
        notes.append(f"u = 0 V for the first {n_before} samples: no voltage was logged at or before them")
    return u, n_before


def _read_extras(bag: _Bag, raw: _Raw,
                 js: _Joints) -> tuple[dict[str, NDArray[np.float64]], dict[str, dict[str, Any]]]:
    """Each extra signal per sample (paired by order when it has one message per JointState, else
    zero-order held on log time) and its provenance."""
    n, stamps, js_log = js.n, js.stamps, js.js_log
    extras: dict[str, NDArray[np.float64]] = {}
    extras_src: dict[str, dict[str, Any]] = {}
    for name, t in raw.extras_map.items():
        lg = np.asarray(raw.logs[t], dtype=np.int64)
        vals = _float64_values(raw.raws[t], t, bag, lg)
        if vals.size == 0:
            raise bag.error("extra topic has no messages", t)
        if vals.size == n:
            _check_finite(vals, "value", t, bag, stamps)
            extras[name], nb, how = vals, 0, "order"
        else:
            bad = ~np.isfinite(vals)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise bag.error(f"value is {vals[i]} (non-finite) in message {i}", t,
                                int(stamps[min(int(np.searchsorted(js_log, lg[i])), n - 1)]))
            extras[name], nb = _zoh(lg, vals, js_log)
            how = "log_time"
        extras_src[name] = {"topic": t, "pairing": how, "samples_before_first": nb}
    return extras, extras_src


def _refuse_non_physical(bag: _Bag, in_topic: str, joint_topic: str, stamps: NDArray[np.int64], ts: float,
                         theta: NDArray[np.float64], beta: NDArray[np.float64], u: NDArray[np.float64],
                         omega: NDArray[np.float64] | None, beta_dot: NDArray[np.float64] | None,
                         voltage_limit: float | None, custom: Mapping[str, str]) -> None:
    """Refuse non-physical values here, at the boundary, naming the message; the voltage limit defaults
    to the bag's ``custom_data["furuta.voltage_limit"]``, else :data:`VOLTAGE_LIMIT`."""
    if voltage_limit is None:
        try:
            voltage_limit = float(custom.get("furuta.voltage_limit", VOLTAGE_LIMIT))
        except ValueError:
            voltage_limit = VOLTAGE_LIMIT
    bad_range = physical_range_problem(ts, theta, beta, u, omega, beta_dot, voltage_limit)
    if bad_range is not None:
        i, what = bad_range
        topic = in_topic if what.startswith("voltage") else joint_topic
        raise bag.error(f"non-physical value in message {i}: {what}", topic, int(stamps[i]))


def _resample_uniform(stamps: NDArray[np.int64], med: float, jitter: float,
                      channels: tuple[NDArray[np.float64] | None, ...], extras: dict[str, NDArray[np.float64]],
                      notes: list[str]) -> tuple[tuple[Any, ...], dict[str, NDArray[np.float64]], float,
                                                 dict[str, Any]]:
    """Every channel (None stays None) and extra linearly interpolated onto the uniform grid of the
    median period: (channels, extras, ts s, resample provenance)."""
    n = len(stamps)
    period = int(round(med))
    m = (int(stamps[-1]) - int(stamps[0])) // period + 1
    grid = stamps[0] + np.arange(m, dtype=np.int64) * period
    tg, tsrc = (grid - stamps[0]).astype(np.float64), (stamps - stamps[0]).astype(np.float64)

    def interp(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.interp(tg, tsrc, x)

    out = tuple(None if x is None else interp(x) for x in channels)
    extras = {k: interp(v) for k, v in extras.items()}
    ts = period * 1e-9
    info = {"method": "linear", "period_ns": period, "n_original": n, "n": int(m), "period_std_rel": jitter}
    notes.append(f"resampled {n} samples with period std {100 * jitter:.2f} % of the median onto "
                 f"{m} uniform samples at {ts:g} s (linear interpolation)")
    return out, extras, ts, info


def mark_interrupted(path: str | Path, note: str) -> None:
    """Mark a closed bag as an interrupted recording: ``custom_data[INTERRUPTED_KEY] = note`` in its
    ``metadata.yaml`` (rewritten atomically; the storage file is not touched). For a run cut short
    by its supervisor (Ctrl-C): the bag is valid, but not the whole experiment."""
    meta = Path(path).expanduser() / "metadata.yaml"
    d = yaml.safe_load(meta.read_text())
    info = d["rosbag2_bagfile_information"]
    custom = dict(info.get("custom_data") or {})
    custom.setdefault(INTERRUPTED_KEY, str(note))
    info["custom_data"] = custom
    tmp = meta.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(d, sort_keys=True, default_flow_style=False))
    tmp.replace(meta)


def interrupted_note(path: str | Path) -> str | None:
    """The ``custom_data`` note of an interrupted recording (a bag ``furuta-bag repair`` made valid),
    from ``metadata.yaml`` alone; None for a complete bag or one that cannot be read (the reader says why)."""
    try:
        info = yaml.safe_load((Path(path).expanduser() / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        note = (info.get("custom_data") or {}).get(INTERRUPTED_KEY)
    except Exception:  # noqa: BLE001 - read_experiment reports unreadable bags properly
        return None
    return None if note is None else str(note)


def read_experiments(paths: Iterable[str | Path], **kw: Any) -> list[Experiment]:
    """Read several bags with the same options as :func:`read_experiment` (all or nothing)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise InvalidInputError("paths is empty: give at least one bag directory")
    return [read_experiment(p, **kw) for p in paths]


# --------------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------------


def float64_cdr(value: float) -> bytes:
    """CDR (little-endian) bytes of a ``std_msgs/msg/Float64`` holding ``value`` (V or any unit)."""
    return _CDR_LE + struct.pack("<d", float(value))


def joint_state_cdr(stamp_ns: int, names: Sequence[str], position: Sequence[float],
                    velocity: Sequence[float] = (), effort: Sequence[float] = (),
                    frame_id: str = "") -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/JointState`` (positions rad, velocities rad/s, stamp in ns)."""
    ts = typestore()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = ts.types[JOINT_STATE](
        header=ts.types["std_msgs/msg/Header"](
            stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id),
        name=list(names),
        position=np.asarray(position, dtype=np.float64),
        velocity=np.asarray(velocity, dtype=np.float64),
        effort=np.asarray(effort, dtype=np.float64),
    )
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    if storage not in _STORAGES:
        raise InvalidInputError(f"storage must be one of {_STORAGES}, got {storage!r}")
    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


def stream_qos() -> Any:
    """The offered QoS of every furuta publisher as a rosbags ``Qos``: reliable, keep-all, volatile
    (``furuta_sim_node.qos.STREAM``), written to each topic's ``offered_qos_profiles`` so a player
    re-offers keep-all instead of its default."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    # rmw's "infinite" duration, as Jazzy's rosbag2 writes the default deadline/lifespan/lease
    inf = QosTime(9223372036, 854775807)
    return Qos(QosHistory.KEEP_ALL, 0, QosReliability.RELIABLE, QosDurability.VOLATILE, inf, inf,
               QosLiveliness.AUTOMATIC, inf, False)


def _install_storage_hooks(storage: Any) -> None:
    """Make rosbags' storage writer write what Jazzy's rosbag2 writes (rosbags 0.11 leaves it out):
    the type hash beside the QoS in each MCAP channel's metadata (``topic_type_hash``, as
    rosbag2_storage_mcap does), and ``ros_distro: jazzy`` in the metadata stored inside the file."""
    if hasattr(storage, "channels") and hasattr(storage, "channel_stats"):  # McapWriter
        from rosbags.rosbag2 import storage_mcap as sm

        def add_connection(connection: Any, offered_qos_profiles: str) -> None:
            md = io.BytesIO()
            sm.write_string(md, "offered_qos_profiles")
            sm.write_string(md, offered_qos_profiles)
            sm.write_string(md, "topic_type_hash")
            sm.write_string(md, str(connection.digest))
            storage.channels.append(sm.Channel(connection.id, connection.msgtype, connection.topic,
                                               connection.ext.serialization_format, md.getvalue()))
            storage.channel_stats[connection.id] = 0
            sm.write_channel(storage.chunk.bio, storage.channels[-1], storage.schemas)

        storage.add_connection = add_connection
    close = storage.close

    def close_jazzy(version: int, metadata: str) -> None:
        if hasattr(storage, "cursor"):  # Sqlite3Writer: its schema table names the distro too
            storage.cursor.execute("UPDATE schema SET ros_distro = ?", (ROS_DISTRO,))
        close(version, metadata.replace("ros_distro: rosbags", f"ros_distro: {ROS_DISTRO}"))

    storage.close = close_jazzy


class BagWriter:
    """Write a rosbag2 bag (format version 9) from raw CDR bytes; connections are registered lazily.

    For recorders and importers: ``write(topic, msgtype, log_time_ns, data)`` registers the topic on
    its first message (any type the Jazzy typestore knows), then appends. Thread-safe. Use it as a
    context manager; :meth:`close` finalises ``metadata.yaml`` so the bag is complete and readable,
    also when leaving the ``with`` block through an exception or a signal handler calling ``close``.

    Parameters
    ----------
    path : str or Path
        Bag directory to create; it must not exist (never overwritten: :class:`DataError`).
    storage : {"mcap", "sqlite3"}
    custom_data : mapping of str to str, optional
        Stored in ``metadata.yaml``'s ``custom_data`` (read back as ``source["custom_data"]``).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp()) / "b"
    >>> with bag_writer(d) as w:
    ...     w.write("/furuta/voltage", FLOAT64, 0, float64_cdr(0.5))
    >>> sorted(x.name for x in d.iterdir())
    ['b.mcap', 'metadata.yaml']
    """

    def __init__(self, path: str | Path, storage: str = "mcap", *,
                 custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path).expanduser()
        self.storage = storage
        self._plugin = _storage_plugin(storage)
        self._custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._conns: dict[str, tuple[str, Any]] = {}
        self._counts: dict[str, int] = {}
        self._writer: Any = None
        self._lock = threading.Lock()
        self.closed = False

    def open(self) -> "BagWriter":
        """Create the bag directory and open the storage.

        The directory also gets :data:`RECORDING_MARK` (storage, ``custom_data``, start time) until
        :meth:`close`: a bag whose writer was killed keeps it, and :func:`furuta_model.io.bag_repair.repair`
        reads it back."""
        from rosbags.rosbag2 import Writer

        if self.path.exists():
            raise DataError(f"bag {self.path}: already exists; refusing to overwrite it (choose a new path)")
        if not self.path.parent.is_dir():
            raise DataError(f"bag {self.path}: parent directory {self.path.parent} does not exist")
        self._writer = Writer(self.path, version=9, storage_plugin=self._plugin)
        for k, v in self._custom.items():
            self._writer.set_custom_data(k, v)
        self._writer.open()
        _install_storage_hooks(self._writer.storage)
        self._started_ns = time.time_ns()
        self._write_mark()
        return self

    def _write_mark(self) -> None:
        mark = {"storage": self.storage, "writer": "furuta_model.io.bags.BagWriter",
                "started_wall_ns": self._started_ns, "pid": os.getpid(), "custom_data": dict(self._custom)}
        tmp = self.path / (RECORDING_MARK + ".tmp")
        tmp.write_text(yaml.safe_dump(mark, sort_keys=True))
        tmp.replace(self.path / RECORDING_MARK)

    def flush(self) -> None:
        """Put every message written so far on disk (the OS's, not only this process's buffers).

        MCAP: the pending chunk is closed and the file flushed, so a killed writer leaves complete
        chunks; SQLite3: the transaction is committed. Cheap enough to call a few times a second."""
        with self._lock:
            st = None if self._writer is None or self.closed else self._writer.storage
            if st is None:
                return
            if hasattr(st, "close_chunk"):  # rosbags McapWriter
                if st.chunk.bio.tell():
                    st.close_chunk()
                st.bio.flush()
            elif hasattr(st, "conn"):  # rosbags Sqlite3Writer
                st.conn.commit()

    def set_custom_data(self, key: str, value: str) -> None:
        """Store ``key: value`` (both str) in the bag's metadata."""
        with self._lock:
            self._custom[str(key)] = str(value)
            if self._writer is not None:
                self._writer.set_custom_data(str(key), str(value))
                if not self.closed:
                    self._write_mark()

    def add_topic(self, topic: str, msgtype: str, *, offered_qos_profiles: Sequence[Any] | None = None) -> None:
        """Register ``topic`` with ``msgtype`` before its first message (optional; :meth:`write` does it).

        ``offered_qos_profiles``: rosbags ``Qos`` tuples of the topic's publishers (what a player
        re-offers); None: :data:`STREAM_QOS`, the keep-all reliable profile every furuta publisher uses."""
        with self._lock:
            self._connection(topic, msgtype, offered_qos_profiles)

    def _connection(self, topic: str, msgtype: str, qos: Sequence[Any] | None = None) -> Any:
        if self._writer is None:
            raise DataError(f"bag {self.path}: writer is not open (use it as a context manager)")
        got = self._conns.get(topic)
        if got is not None:
            if got[0] != msgtype:
                raise DataError(f"bag {self.path}, topic {topic}: registered as {got[0]}, cannot write {msgtype}")
            return got[1]
        ts = typestore()
        if msgtype not in ts.types:
            raise DataError(f"bag {self.path}, topic {topic}: unknown message type {msgtype!r}")
        if qos is None:
            qos = [stream_qos()]
        conn = self._writer.add_connection(topic, msgtype, typestore=ts, offered_qos_profiles=list(qos))
        self._conns[topic] = (msgtype, conn)
        self._counts[topic] = 0
        return conn

    def write(self, topic: str, msgtype: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Append one message: raw CDR ``data`` (with its 4-byte header) logged at ``log_time_ns``."""
        with self._lock:
            conn = self._connection(topic, msgtype)
            self._writer.write(conn, int(log_time_ns), bytes(data))
            self._counts[topic] += 1

    def write_msg(self, topic: str, msgtype: str, log_time_ns: int, msg: Any) -> None:
        """Serialise a rosbags message object with the Jazzy typestore and append it."""
        self.write(topic, msgtype, log_time_ns, typestore().serialize_cdr(msg, msgtype))

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        return dict(self._counts)

    def close(self) -> None:
        """Finalise the storage and write ``metadata.yaml`` (idempotent)."""
        with self._lock:
            if self._writer is None or self.closed:
                return
            self._writer.close()
            self.closed = True
            meta = self.path / "metadata.yaml"
            # rosbags writes 'ros_distro: rosbags'; the bag's types are Jazzy's (the typestore used)
            meta.write_text(meta.read_text().replace("ros_distro: rosbags", f"ros_distro: {ROS_DISTRO}"))
            (self.path / RECORDING_MARK).unlink(missing_ok=True)

    def abort(self) -> None:
        """Stop without finalising and delete the bag directory (nothing half-done is left)."""
        with self._lock:
            if self._writer is not None and not self.closed:
                try:
                    self._writer.abort()
                except Exception:  # noqa: BLE001
                    pass
            self.closed = True
            shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> "BagWriter":
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # A recorder interrupted by an exception keeps what it recorded: close, do not abort.
        self.close()


def bag_writer(path: str | Path, storage: str = "mcap", *,
               custom_data: Mapping[str, str] | None = None) -> BagWriter:
    """A :class:`BagWriter` for ``with bag_writer(path) as w: w.write(topic, type, t_ns, cdr)``."""
    return BagWriter(path, storage, custom_data=custom_data)


def write_experiment_bag(
    path: str | Path,
    exp: Experiment,
    *,
    storage: str = "mcap",
    joint_topic: str = DEFAULT_JOINT_TOPIC,
    voltage_topic: str | None = DEFAULT_VOLTAGE_TOPIC,
    applied_topic: str | None = DEFAULT_APPLIED_TOPIC,
    arm_joint: str = "arm_joint",
    pendulum_joint: str = "pendulum_joint",
    stamp0_ns: int = 0,
    extras: bool = True,
    custom_data: Mapping[str, str] | None = None,
) -> Path:
    """Write an experiment as a bag that :func:`read_experiment` reads back to the same arrays.

    Per sample k, logged at (and stamped with) ``t_k = stamp0_ns + round(k * ts * 1e9)`` ns: a
    JointState (``arm_joint`` theta, ``pendulum_joint`` beta; velocities omega, beta_dot when the
    experiment has both), the applied voltage ``u[k]``, the commanded voltage ``u[k]``, and each extra
    signal on ``/furuta/<name>``, all as ``std_msgs/msg/Float64``.

    Parameters
    ----------
    path : str or Path
        New bag directory (an existing path is never overwritten: :class:`DataError`).
    exp : Experiment
    storage : {"mcap", "sqlite3"}
    joint_topic, voltage_topic, applied_topic : str
        Topic names; ``voltage_topic``/``applied_topic`` None skips that topic.
    stamp0_ns : int
        Stamp of the first sample, ns.
    extras : bool
        Write ``exp.extras`` (names must be valid ROS names: letters, digits, underscores).
    custom_data : mapping of str to str, optional
        Stored in metadata.yaml (e.g. generator settings, a controller description).

    Returns
    -------
    Path
        The bag directory. On any error the partial directory is removed.
    """
    if not isinstance(exp, Experiment):
        raise InvalidInputError(f"exp must be an Experiment, got {type(exp).__name__}")
    if applied_topic is None and voltage_topic is None:
        raise InvalidInputError("need voltage_topic or applied_topic (or both) to record the input")
    p = Path(path).expanduser()
    n = exp.n
    stamps = int(stamp0_ns) + np.rint(np.arange(n) * (exp.ts * 1e9)).astype(np.int64)
    if stamps[0] < 0 or stamps[-1] >= 2**31 * 1_000_000_000:
        raise InvalidInputError(f"stamp0_ns={stamp0_ns}: stamps must lie in [0, 2**31) s (ROS Time.sec is int32)")
    if n > 1 and (np.diff(stamps) <= 0).any():
        raise InvalidInputError(f"ts={exp.ts} s is below 1 ns resolution: stamps would repeat")
    names = (arm_joint, pendulum_joint)
    with_vel = exp.omega is not None and exp.beta_dot is not None
    extra_items = _extra_items(exp, (voltage_topic, applied_topic, joint_topic)) if extras else []
    w = BagWriter(p, storage, custom_data=custom_data)
    w.open()
    try:
        w.add_topic(joint_topic, JOINT_STATE)
        if applied_topic is not None:
            w.add_topic(applied_topic, FLOAT64)
        if voltage_topic is not None:
            w.add_topic(voltage_topic, FLOAT64)
        for topic, _ in extra_items:
            w.add_topic(topic, FLOAT64)
        _write_samples(w, exp, stamps, names, with_vel, joint_topic, voltage_topic, applied_topic, extra_items)
        for topic in w._counts:
            w._counts[topic] += n
        w.close()
    except BaseException:
        w.abort()
        raise
    return p


def _extra_items(exp: Experiment, reserved: Sequence[str | None]) -> list[tuple[str, NDArray[np.float64]]]:
    """(topic, values) of each extra signal, refusing names that are no ROS name part or land on a
    reserved topic (the joint-state and voltage topics, the identifier's predictions)."""
    items: list[tuple[str, NDArray[np.float64]]] = []
    for k, v in exp.extras.items():
        if not k or not all(c.isalnum() or c == "_" for c in k) or k[0].isdigit():
            raise InvalidInputError(f"extra name {k!r} is not a valid ROS topic name part")
        topic = f"/furuta/{k}"
        if topic in reserved or topic.startswith(PREDICTION_PREFIX):
            raise InvalidInputError(f"extra {k!r} would be written on reserved topic {topic}")
        items.append((topic, np.asarray(v, dtype=np.float64)))
    return items


def _f64_rows(x: NDArray[np.float64]) -> list[bytes]:
    """Float64 CDR payloads (little-endian) of every value of ``x``, encoded in one numpy pass."""
    n = len(x)
    buf = np.empty((n, 12), dtype=np.uint8)
    buf[:, :4] = np.frombuffer(_CDR_LE, dtype=np.uint8)
    buf[:, 4:] = np.ascontiguousarray(x, dtype="<f8").view(np.uint8).reshape(n, 8)
    return [r.tobytes() for r in buf]


def _write_samples(w: BagWriter, exp: Experiment, stamps: NDArray[np.int64], names: tuple[str, str],
                   with_vel: bool, joint_topic: str, voltage_topic: str | None, applied_topic: str | None,
                   extra_items: list[tuple[str, NDArray[np.float64]]]) -> None:
    """Write every sample's messages, one pass per sample in the order a recorder sees them
    (connections resolved once; the writer's counts are left to the caller)."""
    n = exp.n
    js_tmpl = _JointStateTemplate(names)
    th, be = exp.theta.tolist(), exp.beta.tolist()
    om = exp.omega.tolist() if with_vel else None  # type: ignore[union-attr]
    bd = exp.beta_dot.tolist() if with_vel else None  # type: ignore[union-attr]
    streams: list[tuple[Any, list[bytes]]] = []
    if voltage_topic is not None:
        streams.append((w._connection(voltage_topic, FLOAT64), _f64_rows(exp.u)))
    if applied_topic is not None:
        streams.append((w._connection(applied_topic, FLOAT64), _f64_rows(exp.u)))
    for topic, v in extra_items:
        streams.append((w._connection(topic, FLOAT64), _f64_rows(v)))
    js_conn = w._connection(joint_topic, JOINT_STATE)
    raw_write = w._writer.write
    st_list = stamps.tolist()
    for k in range(n):
        t = st_list[k]
        for conn, rows in streams:
            raw_write(conn, t, rows[k])
        raw_write(js_conn, t, js_tmpl(t, th[k], be[k], om[k] if om is not None else None,
                                      bd[k] if bd is not None else None))


class _JointStateTemplate:
    """Fast CDR encoder for two-joint JointStates (checked against the typestore in the tests)."""

    def __init__(self, names: Sequence[str]) -> None:
        def cdr_string(s: str) -> bytes:
            b = s.encode() + b"\x00"
            return struct.pack("<I", len(b)) + b

        self.names = list(names)
        # header.stamp (8 bytes) is written per message; frame_id "" follows.
        body = cdr_string("")  # offset 8 .. 13
        body += b"\x00" * (-(8 + len(body)) % 4)
        body += struct.pack("<I", len(names))
        for s in names:
            body += cdr_string(s)
            body += b"\x00" * (-(8 + len(body)) % 4)
        self._mid = body  # after the 8-byte stamp
        self._off = 8 + len(body)  # CDR offset (from after the encapsulation header) of position's length

    def _seq(self, off: int, vals: Sequence[float] | None) -> tuple[bytes, int]:
        if vals is None:
            b = struct.pack("<I", 0)
            return b, off + 4
        b = struct.pack("<I", len(vals))
        off += 4
        pad = -off % 8
        b += b"\x00" * pad + struct.pack(f"<{len(vals)}d", *vals)
        return b, off + pad + 8 * len(vals)

    def __call__(self, stamp_ns: int, theta: float, beta: float, omega: float | None,
                 beta_dot: float | None) -> bytes:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        out = [_CDR_LE, struct.pack("<iI", sec, nsec), self._mid]
        off = self._off
        b, off = self._seq(off, (theta, beta))
        out.append(b)
        b, off = self._seq(off, None if omega is None else (omega, beta_dot))
        out.append(b)
        b, off = self._seq(off, None)  # effort
        out.append(b)
        return b"".join(out)

