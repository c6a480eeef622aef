"""What every furuta console script shares: ``--version``, the ``--out`` result folder, sane sizes.

Result folders behave as bags do: an ``--out`` that exists and holds anything (marker files
``.furuta-*`` aside) is refused before any work, unless ``--overwrite``; ``--overwrite`` removes only
the files the same tool listed in the folder's :data:`MANIFEST` on its previous run (so the previous
run's figures do not linger beside the new report) and leaves anything else alone. A ``--out`` that
names a file is refused at once. The old files are removed only once the new results are ready, so a
run that fails keeps the previous results; a folder the run created and left empty is removed.

This module never imports rclpy.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Callable, Iterable

from furuta_model.errors import ConfigError

__all__ = ["MANIFEST", "MAX_POPULATION", "OutputDir", "add_version", "check_population", "memory_arg",
           "memory_help", "version_string"]

#: The list of files a tool wrote into its result folder (read by the next ``--overwrite``).
MANIFEST = ".furuta-output.json"
#: Wolves per generation refused above this: the whole population is simulated in one batched call,
#: and 100,000 sets already take minutes per generation (25 is the paper's).
MAX_POPULATION = 100_000


def version_string(prog: str) -> str:
    from furuta_model.cli import version_string as v

    return v(prog)


def memory_arg(text: str, flag: str = "--memory") -> int | None:
    """A ``--memory`` value in its canonical form (:func:`furuta_model.params.parse_memory`: M >= 1,
    None for full memory), refused with the flag's name."""
    from furuta_model.params import parse_memory

    try:
        return parse_memory(text)
    except ValueError as exc:
        raise ConfigError(f"{flag}: {exc}") from None


def memory_help(default: str | None = None) -> str:
    """The help text of a ``--memory`` option, its default from the one owner."""
    from furuta_model.params import DEFAULT_MEMORY

    return (f"GL memory M in samples, or full memory: 'full' (or 0) (default: "
            f"{default or DEFAULT_MEMORY})")


def add_version(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--version`` (prints the furuta version and exits 0)."""
    parser.add_argument("--version", action="version", version=version_string(parser.prog))
    return parser


def check_population(n: int | None, name: str = "--population") -> None:
    """Refuse a population that cannot be meant (below 2 or above :data:`MAX_POPULATION`)."""
    if n is None:
        return
    if n < 2 or n > MAX_POPULATION:
        raise ConfigError(f"{name} must be between 2 and {MAX_POPULATION:,} wolves, got {n:,} (the paper uses 25; "
                          "each generation simulates the whole population at once)")


class OutputDir:
    """The ``--out`` result folder of ``tool``, checked at construction (before any work).

    Parameters
    ----------
    path : str or Path
    tool : str
        The console script's name, recorded in the manifest.
    overwrite : bool
        Allow an existing, non-empty folder; the files the manifest lists are removed by :meth:`prepare`.

    Raises
    ------
    ConfigError
        ``path`` is a file, its parent is a file, or it holds files and ``overwrite`` is False.
    """

    def __init__(self, path: str | os.PathLike[str], tool: str, overwrite: bool = False) -> None:
        self.path = Path(path).expanduser()
        self.tool = tool
        self.overwrite = overwrite
        self._created = False
        self._t0 = time.time_ns()
        p = self.path
        if p.exists() and not p.is_dir():
            raise ConfigError(f"--out {str(p)!r} is a file, not a directory: give a directory for the results")
        for parent in p.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise ConfigError(f"--out {str(p)!r}: {str(parent)!r} is a file, not a directory")
                break
        content = self._content()
        if content and not overwrite:
            shown = ", ".join(content[:6]) + (", ..." if len(content) > 6 else "")
            raise ConfigError(f"--out {str(p)!r} already holds {len(content)} file(s) ({shown}): refusing to "
                              f"replace them; choose a new directory, or pass --overwrite (removes only what "
                              f"{tool} wrote there before)")
        self.previous = self._manifest_files()

    def _content(self) -> list[str]:
        if not self.path.is_dir():
            return []
        return sorted(x.name for x in self.path.iterdir() if not x.name.startswith(".furuta-"))

    def _manifest_files(self) -> list[str]:
        m = self.path / MANIFEST
        try:
            d = json.loads(m.read_text())
        except (OSError, ValueError):
            return []
        if not isinstance(d, dict) or d.get("tool") != self.tool:
            return []
        return [str(f) for f in d.get("files", []) if isinstance(f, str) and "/" not in f and f not in ("", ".", "..")]

    def prepare(self) -> Path:
        """Create the folder and remove the previous run's files of this tool (``--overwrite``)."""
        if not self.path.is_dir():
            self.path.mkdir(parents=True)
            self._created = True
        for name in self.previous:
            (self.path / name).unlink(missing_ok=True)
        self._t0 = time.time_ns()
        return self.path

    def done(self, files: Iterable[str | os.PathLike[str]] | None = None) -> None:
        """Record the files this run wrote for the next ``--overwrite``: ``files`` (names inside the
        folder), or every file written since :meth:`prepare`."""
        if files is None:
            files = [x.name for x in self.path.iterdir() if x.is_file() and not x.name.startswith(".furuta-")
                     and x.stat().st_mtime_ns >= self._t0 - 1_000_000]
        names = sorted({Path(f).name for f in files})
        tmp = self.path / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps({"tool": self.tool, "files": names}, indent=1) + "\n")
        tmp.replace(self.path / MANIFEST)

    def abandon(self) -> None:
        """After a failure: remove the folder if this run created it and it is still empty."""
        if self._created:
            try:
                self.path.rmdir()
            except OSError:
                pass

    def finish(self, ok: bool) -> None:
        """:meth:`done` after a successful run, :meth:`abandon` after a failed one."""
        if ok and self.path.is_dir():
            self.done()
        elif not ok:
            self.abandon()


def joint_names(text: str | None) -> dict[str, str]:
    """``--joints ARM,PENDULUM`` as the ``arm_joint``/``pendulum_joint`` options of the bag reader
    (empty: the defaults ``arm_joint``, ``pendulum_joint``)."""
    if text is None:
        return {}
    parts = [x.strip() for x in str(text).split(",")]
    if len(parts) != 2 or not all(parts) or parts[0] == parts[1]:
        raise ConfigError(f"--joints must be two different JointState names ARM,PENDULUM (theta, beta), got {text!r}")
    return {"arm_joint": parts[0], "pendulum_joint": parts[1]}


def warn_interrupted(bags: Iterable[str | os.PathLike[str]], prog: str) -> list[str]:
    """Warn on stderr for every bag that is an interrupted (repaired) recording; return the bags."""
    import sys

    from furuta_model.io.bags import interrupted_note

    hit = []
    for b in bags:
        note = interrupted_note(b)
        if note is not None:
            hit.append(str(b))
            print(f"{prog}: warning: bag {b} is an interrupted recording, not a complete run: {note}",
                  file=sys.stderr)
    return hit


# console-script entry points adding --version (nodes also a --help that does not start ROS)
def run_in_output_dir(args: argparse.Namespace, prog: str, run: Callable[[], int],
                      checks: Iterable[Callable[[], object]] = ()) -> int:
    """Refuse a bad ``--out`` (and whatever ``checks`` refuse) before any work, then ``run()`` there.

    Exit 2 with the reason for a refusal; warns about interrupted input bags; on failure the output
    folder is left as :class:`OutputDir` leaves it (nothing half-written claimed as a result).
    """
    import sys

    from furuta_model.errors import FurutaError

    try:
        outdir = OutputDir(args.out, prog, args.overwrite)
        for check in checks:
            check()
    except FurutaError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    warn_interrupted(list(args.train) + list(args.test), prog)
    outdir.prepare()
    rc = 1
    try:
        rc = run()
    finally:
        outdir.finish(rc == 0)
    return rc


def furuta_record() -> int:
    from furuta_model.cli import run_versioned

    return run_versioned("furuta_record", "furuta_identifier.recorder", node=True)


def furuta_identifier_node() -> int:
    from furuta_model.cli import run_versioned

    return run_versioned("furuta_identifier", "furuta_identifier.identifier_node", node=True)


def furuta_graph() -> int:
    from furuta_model.cli import run_versioned

    return run_versioned("furuta-graph", "furuta_identifier.graph")


def furuta_demo() -> int:
    from furuta_model.cli import run_versioned

    return run_versioned("furuta-demo", "furuta_identifier.demo")


def furuta_study() -> int:
    from furuta_model.cli import run_versioned

    return run_versioned("furuta-study", "furuta_identifier.cli_study")
