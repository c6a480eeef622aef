"""What keeps ``furuta-graph`` runs apart and honest (used by :mod:`furuta_identifier.graph`).

* **Domain isolation**: a run holds an exclusive lock on its ROS domain id (``flock`` on a file in
  :data:`LOCK_DIR`, released by the kernel when the supervisor dies, even by SIGKILL). With
  ``--domain-id N`` a domain held by another furuta graph is refused, naming its holder; without it
  the first free domain from ``ROS_DOMAIN_ID`` (default 0) on is taken and the run says which. Two
  graphs on one domain recorded each other's simulators (8,288 and 1,770 JointStates where 2,500
  were expected).
* **Atomic ``--out`` claim**: before anything starts, the run takes an exclusive lock on
  ``.<name>.furuta-claim`` beside ``--out`` and only then checks that ``--out`` does not exist, so of
  two runs given one ``--out`` exactly one proceeds and the other is refused at once.
* **Failed start**: parameters a run cannot start with are refused before any child starts
  (:func:`check_run_args`); a child that exits before the first sample gets the others killed at
  once (no polite 10 s per child), its reason (the last lines of its log) is printed on stderr, and
  what the run created (an empty bag, the log folder) is removed, so the corrected rerun works.
* **Ctrl-C accounting**: every child is registered when it starts; after an interrupt (also a
  second or third Ctrl-C during the stop) :func:`finish_interrupted` stops what is still alive
  (SIGINT, then SIGTERM, then SIGKILL) and reports the truth: "every child stopped" only when none
  is alive, each closed bag and each bag left unclosed (with the ``furuta-bag repair`` command).
"""
from __future__ import annotations

import fcntl
import math
import os
import shutil
import signal
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

#: Where the per-domain lock files live (machine-wide, like DDS discovery on localhost).
LOCK_DIR = Path(tempfile.gettempdir()) / "furuta-ros-domains"
#: Domain ids a run may pick (ROS 2 domain ids are 0-232).
DOMAINS = range(0, 233)

_children: list[Any] = []


def GuardError(msg: str) -> Exception:  # noqa: N802 - builds the supervisor's own error type
    """A run that must not start (domain taken, --out claimed or present, bad parameters): a
    :class:`furuta_identifier.graph.GraphError`, so the supervisor's retry and exit paths apply."""
    from furuta_identifier.graph import GraphError

    return GraphError(msg)


def _lock(path: Path) -> int | None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _holder(path: Path) -> str:
    try:
        return path.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


def _release(fd: int, path: Path | None = None) -> None:
    try:
        if path is not None:
            path.unlink(missing_ok=True)
    finally:
        os.close(fd)


def hold_domain(domain_id: int | None, *, say: Any = None) -> tuple[int, int]:
    """Lock a ROS domain for one graph; returns ``(domain id, lock fd)`` (see the module docstring).

    ``domain_id`` given: that domain or an error naming its holder; None: the first free one from
    ``ROS_DOMAIN_ID`` (default 0) on, said through ``say`` when it is not that one."""
    explicit = domain_id is not None
    start = int(domain_id) if explicit else int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    order = [start] if explicit else [*range(start, DOMAINS.stop), *range(0, start)]
    for d in order:
        path = LOCK_DIR / f"domain-{d}.lock"
        fd = _lock(path)
        if fd is None:
            if explicit:
                raise GuardError(f"ROS domain {d} is in use by another furuta graph ({_holder(path)}): two graphs "
                                 f"on one domain record each other's topics; choose another --domain-id or omit "
                                 f"it to get a free one")
            continue
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}".encode())
        if d != start and say is not None:
            say(f"ROS domain {start} is in use by another furuta graph ({_holder(LOCK_DIR / f'domain-{start}.lock')}); "
                f"running on domain {d}")
        return d, fd
    raise GuardError(f"no free ROS domain in {DOMAINS.start}-{DOMAINS.stop - 1}: every one is held by a furuta graph")


def release_domain(fd: int | None) -> None:
    """Give a domain back (idempotent per fd; the lock file stays: unlinking it would race)."""
    if fd is not None:
        try:
            os.close(fd)
        except OSError:
            pass


@contextmanager
def claim_out(out: Path, *, exist_ok: bool = False) -> Iterator[Path]:
    """Claim ``out`` for this run: refused when another run holds it, or (unless ``exist_ok``) when it
    exists (see the module docstring)."""
    out = Path(out)
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise GuardError(f"--out {str(out)!r}: {str(parent)!r} is a file, not a directory")
            break
    out.parent.mkdir(parents=True, exist_ok=True)
    claim = out.parent / f".{out.name}.furuta-claim"
    fd = _lock(claim)
    if fd is None:
        raise GuardError(f"--out {str(out)!r} is being written by another furuta-graph run ({_holder(claim)}); "
                         "choose another --out")
    try:
        if out.exists() and not (exist_ok and out.is_dir()):
            raise GuardError(f"output {str(out)!r} already exists: refusing to overwrite it (choose a new --out)")
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}".encode())
        yield out
    finally:
        _release(fd, claim)


def check_args(args: Any) -> None:
    """``furuta-graph`` arguments no run can start with, refused before any child starts."""
    sim: dict[str, Any] = {}
    for item in getattr(args, "sim", None) or ():
        k, _, v = str(item).partition("=")
        sim[k] = v if v.strip() else None
    check_run_args({"duration": args.duration, "amplitude": getattr(args, "amplitude", 0.5)}, sim)
    # the simulator's own checks, here and at once (the node would report them only after its start-up)
    import yaml
    from dataclasses import fields

    vals: dict[str, Any] = {k: yaml.safe_load(v) for k, v in sim.items() if v is not None}
    if getattr(args, "memory", None) is not None:
        vals["memory"] = args.memory
    if getattr(args, "noise", None):
        vals["noise_std"] = args.noise
    if not vals:
        return  # the simulator's defaults: nothing to check (its engine imports numba: 0.5 s before any child)
    from furuta_sim_node.engine import SimConfig
    known = {f.name for f in fields(SimConfig)}
    try:
        SimConfig.from_mapping({k: v for k, v in vals.items() if k in known})
    except Exception as exc:  # noqa: BLE001 - InvalidInputError, or a value of the wrong type
        raise GuardError(f"--sim/--memory/--noise: {exc}") from None


def check_run_args(excite: Mapping[str, Any], sim: Mapping[str, Any]) -> None:
    """Refuse what no run can start with, before any child starts (each child checks the rest)."""
    d = excite.get("duration", 30.0)
    try:
        d = float(d)
    except (TypeError, ValueError):
        raise GuardError(f"--duration must be a number of seconds, got {d!r}") from None
    if not (math.isfinite(d) and d > 0):
        raise GuardError(f"--duration must be > 0 s, got {d:g}")
    a = excite.get("amplitude", 0.5)
    if not isinstance(a, (int, float)) or not math.isfinite(float(a)):  # noqa: PLR2004
        raise GuardError(f"--amplitude must be a finite number of volts, got {a!r}")
    for k, v in sim.items():
        if v is None or (isinstance(v, str) and v.strip() == ""):
            raise GuardError(f"--sim {k}= has no value")
        if isinstance(v, float) and not math.isfinite(v):
            raise GuardError(f"--sim {k}={v} is not finite")


def register(child: Any) -> None:
    """Record a started child (for :func:`finish_interrupted`)."""
    _children.append(child)


def live_children() -> list[Any]:
    return [c for c in _children if c.proc is not None and c.proc.poll() is None]


def kill_all(grace: float = 2.0, children: Any = None) -> list[Any]:
    """SIGTERM every live child (of ``children``, default all), SIGKILL what is left after ``grace`` s;
    returns those still alive. The recorder closes its bag on SIGTERM."""
    def alive() -> list[Any]:
        pool = _children if children is None else list(children)
        return [c for c in pool if c.proc is not None and c.proc.poll() is None]

    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 2.0)):
        for c in alive():
            try:
                c.proc.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + wait
        while alive() and time.monotonic() < end:
            time.sleep(0.05)
    return alive()


def finish_interrupted(bags: list[Path] | None = None) -> str:
    """After Ctrl-C: stop what is still alive and say what is true about children and bags."""
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a further Ctrl-C must not cut this short
    try:
        alive = live_children()
        for c in alive:  # the recorder closes its bag on SIGINT
            try:
                c.proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
        end = time.monotonic() + 8.0
        while live_children() and time.monotonic() < end:
            time.sleep(0.05)
        left = kill_all(grace=3.0)
        for c in _children:  # their log pumps hold the last lines
            if getattr(c, "_thread", None) is not None:
                c._thread.join(timeout=1.0)
    finally:
        signal.signal(signal.SIGINT, old)
    if bags is None:
        bags = []
        for c in _children:
            params = getattr(c, "params", {}) or {}
            for key in ("output", "outputs"):
                v = params.get(key)
                if isinstance(v, str) and v:
                    bags.append(Path(v))
                elif isinstance(v, (list, tuple)):
                    bags += [Path(x) for x in v if x]
    closed = [b for b in bags if (b / "metadata.yaml").is_file()]
    unclosed = [b for b in bags if b.is_dir() and not (b / "metadata.yaml").is_file()]
    # a single-bag run cut short holds only part of its experiment: say so in the bag itself, so no
    # reader takes it for a whole run (a multi-bag recorder's finished bags are whole: left alone)
    single: set[Path] = set()
    for c in _children:
        params = getattr(c, "params", {}) or {}
        outs = params.get("outputs") if params.get("outputs") else [params.get("output")]
        if isinstance(outs, (list, tuple)) and len(outs) == 1 and outs[0]:
            single.add(Path(outs[0]))
    unmarked: list[str] = []
    for b in closed:
        if b in single:
            try:
                from furuta_model.io.bags import mark_interrupted

                mark_interrupted(b, f"the run was interrupted (Ctrl-C/SIGTERM to furuta-graph) at "
                                    f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}: the bag holds the "
                                    "samples recorded until then, not the whole experiment")
            except Exception as exc:  # noqa: BLE001 - an unreadable metadata.yaml is reported by the readers
                unmarked.append(f"{b} ({type(exc).__name__}: {exc})")
    parts = []
    if left:
        parts.append("children still alive: " + ", ".join(f"{c.name} (pid {c.proc.pid})" for c in left))
    else:
        parts.append("every child stopped")
    if closed:
        parts.append("bags closed: " + ", ".join(map(str, closed)))
    if unmarked:
        parts.append("could not mark as interrupted: " + ", ".join(unmarked))
    if unclosed:
        parts.append("bags NOT closed (repair with 'furuta-bag repair DIR'): " + ", ".join(map(str, unclosed)))
    return "interrupted: " + "; ".join(parts)


def failure_reasons(lines: int = 4) -> str:
    """The last log lines of every child that exited with an error (the reason a start failed)."""
    out = []
    for c in _children:
        rc = None if c.proc is None else c.proc.poll()
        if rc not in (None, 0):
            tail = log_tail(c.log, lines)
            out.append(f"{c.name} exited with status {rc}" + (":\n    " + tail.replace("\n", "\n    ") if tail else ""))
    return "\n".join(out)


def failed_child(children: Any) -> bool:
    """True when a child of this graph exited with an error (the graph is then stopped fast)."""
    return any(c.proc is not None and c.proc.poll() not in (None, 0) for c in children)


def log_tail(log: Path, lines: int = 5) -> str:
    try:
        text = [ln for ln in log.read_text().splitlines() if ln.strip()]
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def explain_failure(msg: str, out: Path | None) -> str:
    """The supervisor's error line: the message, the failed children's reasons, what was removed."""
    text = f"error: {msg}"
    why = failure_reasons()
    if why:
        text += "\n" + why
    if out is not None:
        removed = failed_start_cleanup(out, Path(out).parent / f"{Path(out).name}.logs")
        if removed:
            text += "\nnothing was recorded; removed " + ", ".join(removed) + " (rerun with the same --out)"
    return text


def failed_start_cleanup(out: Path, log_dir: Path | None = None) -> list[str]:
    """Remove what a run that failed before recording anything created: a bag without messages, and
    its log folder. A bag holding messages is never removed. Returns what was removed."""
    removed: list[str] = []
    out = Path(out)
    if out.is_dir():
        from furuta_model.errors import DataError
        from furuta_model.io.bag_repair import bag_info

        try:
            info = bag_info(out)
        except DataError:
            info = {"state": "broken"}
        counts = info.get("counts") if info["state"] == "complete" else info.get("recoverable_counts")
        if info["state"] in ("complete", "unclosed") and not any((counts or {}).values()):
            shutil.rmtree(out, ignore_errors=True)
            removed.append(str(out))
    # its logs too (their reason is on stderr), also when no bag was made at all (the one-process graph
    # builds its recorder last, so a node refusing its parameters leaves no bag)
    if log_dir is not None and Path(log_dir).is_dir() and (removed or not out.exists()):
        shutil.rmtree(log_dir, ignore_errors=True)
        removed.append(str(log_dir))
    return removed
