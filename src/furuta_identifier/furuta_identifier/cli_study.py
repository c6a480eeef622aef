"""``furuta-study NAME --out DIR``: the paper's studies on generated data (tables into a report).

::

    furuta-study ablation --out results/studies [--seeds 10] [--workers N | --scheduler ADDRESS]
    furuta-study ts | alpha-sensitivity | alpha-per-dataset | bias | all --out DIR [--quick]

Each study writes ``DIR/study_NAME.md`` (rendered by :mod:`furuta_identifier.study_report` from the
numbers the core returns) and ``DIR/study_NAME.json``; ``DIR/report.md`` indexes every study present in DIR. ``--quick`` uses a tiny budget (for smoke tests; its numbers mean nothing).
This module never imports rclpy.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["main"]


def _executor(workers: int | None, scheduler: str | None) -> tuple[Any, Any]:
    from furuta_model.errors import ConfigError

    if scheduler:
        try:
            from distributed import Client

            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot connect to the dask scheduler at {scheduler!r}: {exc}") from None
        return client.get_executor(), client.close
    if workers and workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ex = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        return ex, lambda: ex.shutdown(wait=True)
    return None, lambda: None


def write_index(out: Path) -> Path:
    """(Re)write ``report.md`` from every ``study_*.md`` in ``out``."""
    parts = ["# Studies: the paper's tables reproduced on generated data", "",
             "Each section was written by `furuta-study NAME --out DIR`; the JSON beside it holds the numbers.", ""]
    for p in sorted(out.glob("study_*.md")):
        parts += [p.read_text().rstrip(), ""]
    rep = out / "report.md"
    rep.write_text("\n".join(parts) + "\n")
    return rep


def main(argv: Sequence[str] | None = None) -> int:
    from furuta_model.studies import STUDIES

    ap = argparse.ArgumentParser(prog="furuta-study", description="Run one of the paper's studies on generated data.")
    ap.add_argument("name", choices=sorted(STUDIES) + ["all"])
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per configuration (ablation: default 10)")
    ap.add_argument("--duration", type=float, default=None, help="experiment length, s (default 30)")
    ap.add_argument("--quick", action="store_true", help="tiny budget for smoke tests (numbers mean nothing)")
    ap.add_argument("--workers", type=int, default=None, help="processes for the runs of a study")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS", help="dask.distributed scheduler address")
    ap.add_argument("--starts", default=None, metavar="LIST",
                    help="random-truth: comma-separated start conditions (rest,input,moving; default all three)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    starts = None
    if args.starts is not None:
        from furuta_model.generate import STARTS

        starts = tuple(s.strip() for s in args.starts.split(",") if s.strip())
        bad = [s for s in starts if s not in STARTS or s == "mixed"]
        if bad or not starts:
            ap.error(f"--starts: choose from rest, input, moving (got {args.starts!r})")
    from furuta_identifier.cli_identify import ProgressBar
    from furuta_model.errors import FurutaError
    from furuta_model.io.results import _clean
    from furuta_model.studies import run_study

    from furuta_identifier.study_report import render_study

    names = sorted(STUDIES) if args.name == "all" else [args.name]
    out = Path(args.out)
    bar = None if args.quiet else ProgressBar()
    try:
        out.mkdir(parents=True, exist_ok=True)
        ex, close = _executor(args.workers, args.scheduler)
        try:
            for n in names:
                t0 = time.perf_counter()
                r = run_study(n, seeds=args.seeds, duration=args.duration, quick=args.quick, executor=ex,
                              progress=bar, starts=starts)
                if bar is not None:
                    bar.close()
                note = f"\n*{n}: {time.perf_counter() - t0:.1f} s wall" + (" (--quick: a smoke-test budget, the numbers mean nothing)" if args.quick else "") + ".*\n"
                (out / f"study_{n}.md").write_text(render_study(r) + note)
                (out / f"study_{n}.json").write_text(json.dumps(_clean({"name": n, "quick": args.quick, "data": r.data,
                                                                        "elapsed_s": r.elapsed_s}), indent=1))
                print(f"wrote {out / f'study_{n}.md'}")
        finally:
            close()
        print(f"wrote {write_index(out)}")
    except (FurutaError, OSError) as exc:
        print(f"furuta-study: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
