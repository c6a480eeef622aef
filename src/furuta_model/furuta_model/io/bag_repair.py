"""Inspect, verify and repair rosbag2 bags whose writer was killed (``furuta-bag info|verify|repair``).

A :class:`~furuta_model.io.bags.BagWriter` (the recorder's and the importers' writer) flushes on
request (the recorder: every 0.25 s), so a writer killed by ``kill -9`` leaves

* MCAP: a file without its summary and footer, and no ``metadata.yaml``; every closed chunk is on
  disk, and so are the complete records of the chunk being written when it died (chunks are not
  compressed, so their records are read as they are);
* SQLite3: a database holding every committed message, and no ``metadata.yaml``;

plus :data:`~furuta_model.io.bags.RECORDING_MARK`, which holds the storage and the bag's
``custom_data``. :func:`repair` reads every complete message, writes a new, valid bag (format 9,
the same topics, types, message definitions, QoS and log times) in place of the old storage, moves
the old file aside as ``<file>.broken`` and marks the bag in ``custom_data`` under
:data:`~furuta_model.io.bags.INTERRUPTED_KEY` (what was recovered, up to which log time), so no reader
takes it as a complete run. :func:`verify` opens a bag with rosbags, reads every message and checks
the counts against ``metadata.yaml``.

Exit status of ``furuta-bag``: 0 done / complete, 1 the bag is broken (``verify``) or cannot be
repaired, 2 usage, 3 (``verify``) readable but interrupted (a repaired bag).
"""
from __future__ import annotations

import argparse
import io
import shutil
import sqlite3
import struct
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import yaml

from ..errors import DataError
from .bags import INTERRUPTED_KEY, RECORDING_MARK

__all__ = ["bag_info", "verify", "repair", "main"]

_MAGIC = b"\x89MCAP0\r\n"


def _u16(b: bytes, o: int) -> tuple[int, int]:
    return struct.unpack_from("<H", b, o)[0], o + 2


def _u32(b: bytes, o: int) -> tuple[int, int]:
    return struct.unpack_from("<I", b, o)[0], o + 4


def _u64(b: bytes, o: int) -> tuple[int, int]:
    return struct.unpack_from("<Q", b, o)[0], o + 8


def _str(b: bytes, o: int) -> tuple[str, int]:
    n, o = _u32(b, o)
    if o + n > len(b):
        raise ValueError("string past the end of its record")
    return b[o:o + n].decode(), o + n


def _records(buf: bytes, start: int) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of every complete record from ``start``; stops at the first incomplete one."""
    o = start
    while o + 9 <= len(buf):
        op = buf[o]
        (n,) = struct.unpack_from("<Q", buf, o + 1)
        if o + 9 + n > len(buf):
            return
        yield op, buf[o + 9:o + 9 + n]
        o += 9 + n


class _Scan:
    """What a truncated MCAP file still holds: schemas, channels and messages, in file order."""

    def __init__(self) -> None:
        self.schemas: dict[int, tuple[str, str, str]] = {}  # id -> (name, encoding, data)
        self.channels: dict[int, dict[str, Any]] = {}
        self.messages: list[tuple[int, int, bytes]] = []  # (channel id, log time ns, data)
        self.complete_chunks = 0
        self.partial_chunk_messages = 0
        self.footer = False

    def feed(self, op: int, body: bytes, *, partial: bool = False) -> None:
        if op == 0x03:
            sid, o = _u16(body, 0)
            name, o = _str(body, o)
            enc, o = _str(body, o)
            n, o = _u32(body, o)
            self.schemas[sid] = (name, enc, body[o:o + n].decode())
        elif op == 0x04:
            cid, o = _u16(body, 0)
            sid, o = _u16(body, o)
            topic, o = _str(body, o)
            enc, o = _str(body, o)
            n, o = _u32(body, o)
            meta: dict[str, str] = {}
            end = o + n
            while o < end:
                k, o = _str(body, o)
                v, o = _str(body, o)
                meta[k] = v
            self.channels[cid] = {"schema": sid, "topic": topic, "encoding": enc, "metadata": meta}
        elif op == 0x05:
            cid, o = _u16(body, 0)
            _seq, o = _u32(body, o)
            log_time, o = _u64(body, o)
            _pub, o = _u64(body, o)
            self.messages.append((cid, log_time, bytes(body[o:])))
            if partial:
                self.partial_chunk_messages += 1
        elif op == 0x06:
            o = 16
            _usize, o = _u64(body, o)
            _crc, o = _u32(body, o)
            comp, o = _str(body, o)
            csize, o = _u64(body, o)
            data = body[o:o + csize]
            if comp == "zstd":
                from rosbags.rosbag2.storage_mcap import decompress

                data = decompress(data, comp, _usize, 0)
            elif comp == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(data)
            elif comp:
                raise DataError(f"chunk compression {comp!r} is not supported")
            for op2, b2 in _records(data, 0):
                self.feed(op2, b2)
            self.complete_chunks += 1
        elif op == 0x02:
            self.footer = True


def _scan_mcap(path: Path) -> _Scan:
    buf = path.read_bytes()
    if len(buf) < len(_MAGIC) and _MAGIC.startswith(buf):
        return _Scan()  # killed before anything reached the disk
    if not buf.startswith(_MAGIC):
        raise DataError(f"{path}: not an MCAP file (no magic bytes)")
    scan = _Scan()
    o = len(_MAGIC)
    while o + 9 <= len(buf):
        op = buf[o]
        (n,) = struct.unpack_from("<Q", buf, o + 1)
        if o + 9 + n <= len(buf):
            scan.feed(op, buf[o + 9:o + 9 + n])
            if op in (0x0F, 0x02):  # DataEnd / Footer: the data section is complete
                break
            o += 9 + n
            continue
        if op == 0x06:
            # the chunk being written when the writer died: its uncompressed records up to the cut
            body = buf[o + 9:]
            try:
                oo = 16
                _usize, oo = _u64(body, oo)
                _crc, oo = _u32(body, oo)
                comp, oo = _str(body, oo)
                _csize, oo = _u64(body, oo)
            except (ValueError, struct.error):
                break
            if comp == "":
                for op2, b2 in _records(body, oo):
                    scan.feed(op2, b2, partial=True)
        break
    return scan


def _scan_sqlite(path: Path) -> _Scan:
    scan = _Scan()
    con = sqlite3.connect(f"file:{path}", uri=True)  # a hot journal is rolled back here
    try:
        defs = {r[0]: (r[1], r[2]) for r in con.execute(
            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")}
        sid_of: dict[str, int] = {}
        for i, (ty, (enc, data)) in enumerate(defs.items(), 1):
            scan.schemas[i] = (ty, enc, data)
            sid_of[ty] = i
        for tid, name, ty, fmt, qos, digest in con.execute(
                "SELECT id, name, type, serialization_format, offered_qos_profiles, type_description_hash "
                "FROM topics"):
            if ty not in sid_of:
                sid_of[ty] = len(scan.schemas) + 1
                scan.schemas[sid_of[ty]] = (ty, "", "")
            scan.channels[tid] = {"schema": sid_of[ty], "topic": name, "encoding": fmt,
                                  "metadata": {"offered_qos_profiles": qos, "topic_type_hash": digest}}
        scan.messages = [(int(t), int(ts), bytes(d)) for t, ts, d in con.execute(
            "SELECT topic_id, timestamp, data FROM messages ORDER BY id")]
    finally:
        con.close()
    return scan


def _storage_files(p: Path) -> list[Path]:
    return sorted([*p.glob("*.mcap"), *p.glob("*.db3")])


def _read_mark(p: Path) -> dict[str, Any]:
    f = p / RECORDING_MARK
    if not f.is_file():
        return {}
    try:
        d = yaml.safe_load(f.read_text())
        return d if isinstance(d, dict) else {}
    except yaml.YAMLError:
        return {}


def _open_counts(p: Path) -> dict[str, Any]:
    """Open a bag with rosbags and read every message; raise DataError when that fails."""
    from rosbags.rosbag2 import Reader

    try:
        r = Reader(p)
        r.open()
    except Exception as exc:  # noqa: BLE001
        raise DataError(f"bag {p}: rosbags cannot open it ({type(exc).__name__}: {exc})") from None
    try:
        meta = {t: int(i.msgcount) for t, i in r.topics.items()}
        got = {t: 0 for t in meta}
        t0 = t1 = None
        try:
            for conn, t, _ in r.messages():
                got[conn.topic] += 1
                t0 = t if t0 is None else min(t0, t)
                t1 = t if t1 is None else max(t1, t)
        except Exception as exc:  # noqa: BLE001
            raise DataError(f"bag {p}: storage corrupt while reading ({type(exc).__name__}: {exc})") from None
        try:
            storage = yaml.safe_load((p / "metadata.yaml").read_text())["rosbag2_bagfile_information"].get(
                "storage_identifier")
        except Exception:  # noqa: BLE001 - rosbags read it already; this is only for the report
            storage = None
        return {"metadata_counts": meta, "counts": got, "log_t0_ns": t0, "log_t1_ns": t1,
                "custom_data": dict(r.storage.metadata.custom or {}), "ros_distro": r.ros_distro,
                "storage": storage}
    finally:
        r.close()


def bag_info(path: str | Path) -> dict[str, Any]:
    """State of a bag directory: ``complete``, ``interrupted`` (repaired), ``unclosed`` (its writer was
    killed: repair it) or ``broken``, with per-topic counts and the log-time range."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise DataError(f"bag {p}: not a directory")
    out: dict[str, Any] = {"bag": str(p), "files": [f.name for f in _storage_files(p)]}
    if (p / "metadata.yaml").is_file():
        try:
            got = _open_counts(p)
        except DataError as e:
            return {**out, "state": "broken", "problem": str(e)}
        out.update(got)
        out["state"] = "interrupted" if INTERRUPTED_KEY in got["custom_data"] else "complete"
        if got["counts"] != got["metadata_counts"]:
            out["state"] = "broken"
            out["problem"] = f"metadata.yaml lists {got['metadata_counts']}, the storage holds {got['counts']}"
        return out
    files = _storage_files(p)
    if not files:
        return {**out, "state": "broken", "problem": "no metadata.yaml and no .mcap/.db3 file"}
    scan = _scan_mcap(files[0]) if files[0].suffix == ".mcap" else _scan_sqlite(files[0])
    counts: dict[str, int] = {}
    for cid, _, _ in scan.messages:
        t = scan.channels.get(cid, {}).get("topic", f"channel {cid}")
        counts[t] = counts.get(t, 0) + 1
    logs = [t for _, t, _ in scan.messages]
    return {**out, "state": "unclosed", "recoverable_counts": counts,
            "log_t0_ns": min(logs) if logs else None, "log_t1_ns": max(logs) if logs else None,
            "mark": _read_mark(p), "complete_chunks": scan.complete_chunks,
            "partial_chunk_messages": scan.partial_chunk_messages}


def verify(path: str | Path) -> dict[str, Any]:
    """:func:`bag_info` plus ``ok`` (complete and readable) and ``problems``."""
    info = bag_info(path)
    problems: list[str] = []
    if info["state"] == "unclosed":
        problems.append("the bag was not closed (no metadata.yaml; its writer was killed?): "
                        f"run 'furuta-bag repair {info['bag']}'")
    elif info["state"] == "broken":
        problems.append(info.get("problem", "broken"))
    elif info["state"] == "interrupted":
        problems.append(f"interrupted recording, repaired: {info['custom_data'][INTERRUPTED_KEY]}")
    return {**info, "ok": not problems, "problems": problems}


def repair(path: str | Path) -> dict[str, Any]:
    """Turn an unclosed bag into a valid one holding every complete message (see the module docstring).

    Returns the :func:`bag_info` of the repaired bag plus ``recovered`` (per-topic counts). A complete
    bag is left alone (``state`` complete, ``recovered`` None). Raises :class:`DataError` when nothing
    can be recovered."""
    from rosbags.rosbag2 import Writer

    from .bags import ROS_DISTRO, _install_storage_hooks, _storage_plugin, typestore

    p = Path(path).expanduser()
    info = bag_info(p)
    if info["state"] in ("complete", "interrupted"):
        return {**info, "recovered": None}
    if info["state"] == "broken" and (p / "metadata.yaml").is_file():
        raise DataError(f"bag {p}: has metadata.yaml but cannot be read ({info.get('problem')}); "
                        "not a killed writer's bag, refusing to touch it")
    files = _storage_files(p)
    if not files:
        raise DataError(f"bag {p}: no .mcap or .db3 file to repair")
    src = files[0]
    storage = "mcap" if src.suffix == ".mcap" else "sqlite3"
    scan = _scan_mcap(src) if storage == "mcap" else _scan_sqlite(src)
    mark = _read_mark(p)
    if not scan.messages:
        raise DataError(f"bag {p}: no complete message in {src.name}; nothing to recover")

    from rosbags.rosbag2.metadata import parse_qos

    tmp_root = p.parent / f".{p.name}.repair-{int(time.time() * 1e3)}"
    tmp = tmp_root / p.name
    tmp_root.mkdir()
    counts: dict[str, int] = {}
    try:
        w = Writer(tmp, version=9, storage_plugin=_storage_plugin(storage))
        custom = {str(k): str(v) for k, v in (mark.get("custom_data") or {}).items()}
        logs = [t for _, t, _ in scan.messages]
        note = (f"writer stopped without closing the bag (killed?); repaired by furuta-bag repair on "
                f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}: {len(scan.messages)} messages "
                f"recovered, log time {min(logs)}..{max(logs)} ns; anything after was lost")
        custom[INTERRUPTED_KEY] = note
        for k, v in custom.items():
            w.set_custom_data(k, v)
        w.open()
        _install_storage_hooks(w.storage)
        ts = typestore()
        conns: dict[int, Any] = {}
        for cid, ch in scan.channels.items():
            name, _enc, msgdef = scan.schemas.get(ch["schema"], ("", "", ""))
            digest = ch["metadata"].get("topic_type_hash") or ""
            qos_text = ch["metadata"].get("offered_qos_profiles", "")
            try:
                qos = parse_qos(qos_text) if qos_text else []
            except Exception:  # noqa: BLE001 - an unreadable QoS string is not worth losing data over
                qos = []
            if name in ts.types:
                conns[cid] = w.add_connection(ch["topic"], name, typestore=ts, offered_qos_profiles=qos)
            else:
                conns[cid] = w.add_connection(ch["topic"], name, msgdef=msgdef, rihs01=digest or "RIHS01_",
                                              offered_qos_profiles=qos)
        for cid, t, data in scan.messages:
            c = conns.get(cid)
            if c is None:
                continue
            w.write(c, t, data)
            counts[c.topic] = counts.get(c.topic, 0) + 1
        w.close()
        meta = tmp / "metadata.yaml"
        meta.write_text(meta.read_text().replace("ros_distro: rosbags", f"ros_distro: {ROS_DISTRO}"))
        new = tmp / f"{p.name}{'.mcap' if storage == 'mcap' else '.db3'}"
        # the old storage moves aside first, then the repaired one comes in and metadata.yaml last:
        # an interruption leaves either the old state plus .broken, or a complete bag
        src.replace(src.with_name(src.name + ".broken"))
        for side in ("-journal", "-wal", "-shm"):  # SQLite's: they belong to the old file, not the new
            f = src.with_name(src.name + side)
            if f.exists():
                f.replace(src.with_name(src.name + ".broken" + side))
        new.replace(p / new.name)
        meta.replace(p / "metadata.yaml")
        (p / RECORDING_MARK).unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return {**bag_info(p), "recovered": counts, "partial_chunk_messages": scan.partial_chunk_messages}


def _fmt_counts(c: dict[str, int] | None) -> str:
    return ", ".join(f"{t}={n}" for t, n in sorted((c or {}).items())) or "none"


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry ``furuta-bag``."""
    from .. import __version__

    ap = argparse.ArgumentParser(prog="furuta-bag", description="Inspect, verify and repair rosbag2 bags "
                                 "(a killed recorder's bag becomes a valid, marked bag).")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for name, hlp in (("info", "state, topics, counts and log-time range"),
                      ("verify", "exit 0 only for a complete, readable bag (3: interrupted, 1: broken)"),
                      ("repair", "make an unclosed bag valid, keeping every complete message")):
        s = sub.add_parser(name, help=hlp)
        s.add_argument("bags", nargs="+", metavar="DIR")
    args = ap.parse_args(argv)
    rc = 0
    for b in args.bags:
        try:
            if args.command == "info":
                i = bag_info(b)
                print(f"{b}: {i['state']}")
                if i["state"] == "unclosed":
                    print(f"  recoverable: {_fmt_counts(i['recoverable_counts'])}")
                    print(f"  run 'furuta-bag repair {b}'")
                else:
                    print(f"  storage: {i.get('storage')}, ros_distro: {i.get('ros_distro')}")
                    print(f"  messages: {_fmt_counts(i.get('counts'))}")
                    for k, v in sorted((i.get("custom_data") or {}).items()):
                        print(f"  custom_data {k}: {v if len(str(v)) < 200 else str(v)[:200] + '...'}")
                if i.get("log_t0_ns") is not None:
                    print(f"  log time: {i['log_t0_ns']} .. {i['log_t1_ns']} ns")
                if i.get("problem"):
                    print(f"  problem: {i['problem']}")
                    rc = max(rc, 1)
            elif args.command == "verify":
                v = verify(b)
                if v["ok"]:
                    print(f"{b}: ok, complete ({_fmt_counts(v.get('counts'))})")
                else:
                    for pr in v["problems"]:
                        print(f"{b}: {pr}", file=sys.stderr)
                    rc = max(rc, 3 if v["state"] == "interrupted" else 1)
            else:
                r = repair(b)
                if r["recovered"] is None:
                    print(f"{b}: {r['state']}, nothing to repair")
                else:
                    print(f"{b}: repaired, {_fmt_counts(r['recovered'])} recovered "
                          f"({r['partial_chunk_messages']} from the last, unfinished chunk); "
                          f"marked {INTERRUPTED_KEY} in custom_data; the old storage file is kept as .broken")
        except DataError as e:
            print(f"furuta-bag: error: {e}", file=sys.stderr)
            rc = max(rc, 1)
    return rc


if __name__ == "__main__":
    sys.exit(main())
