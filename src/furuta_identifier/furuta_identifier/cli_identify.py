"""``furuta-identify``: identify the Furuta model from rosbag2 bags, offline (no ROS needed).

::

    furuta-identify --train BAG... --test BAG... --out DIR [--optimizer fogwo|gwo] [--population 25]
                    [--iterations 60] [--memory 50] [--seed N] [--config FILE] [--no-polish]
                    [--workers N] [--scheduler ADDRESS]

Writes ``result.json``, ``report.md`` and PNG figures into DIR and prints where they are. A
``--config`` file with a ``real_data:`` section (``config/qube-servo2.yaml``) runs the physical
structure's protocols (:func:`furuta_model.protocols.identify_real`) instead and writes the same
``result.json`` schema (:func:`furuta_model.io.results.real_result_to_dict`: the main protocol's
parameters, ``structure``, ``protocol``, ``summary.test`` with the closed-loop, servo and pendulum
figures, ``config`` with the bags used), plus ``real_data.json`` (every fit) and ``report.md``. Exit status
0 on success, 1 on bad data or configuration (the reason on stderr, no traceback), 2 on bad usage.
This module never imports rclpy.
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Sequence, TextIO

from furuta_identifier.cli_common import (add_version, check_population, joint_names, memory_arg, memory_help,
                                          run_in_output_dir)
from furuta_model.params import memory_label

__all__ = ["main", "build_parser", "ProgressBar"]


class ProgressBar:
    """Plain-text progress bar on a stream (stderr): ``stage [#####.....] 30/60 best J=1.23``."""

    def __init__(self, stream: TextIO | None = None, width: int = 30) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self._stage: str | None = None
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = -1

    def __call__(self, stage: str, done: int, total: int, best: float) -> None:
        if stage != self._stage:
            if self._stage is not None and self._tty:
                self.stream.write("\n")
            self._stage = stage
            self._last = -1
        total = max(int(total), 1)
        frac = min(max(done / total, 0.0), 1.0)
        step = int(frac * 20)
        if not self._tty and step == self._last and done != total:
            return  # in a log file: one line per 5 %
        self._last = step
        n = int(round(frac * self.width))
        bar = "#" * n + "." * (self.width - n)
        best_s = f" best J={best:.6g}" if best == best and best != float("inf") else ""
        line = f"{stage:>18} [{bar}] {done}/{total}{best_s}"
        self.stream.write(("\r" + line) if self._tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self._stage is not None and self._tty:
            self.stream.write("\n")
            self.stream.flush()
        self._stage = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="furuta-identify",
        description="Identify the hybrid fractional-order Furuta model (FOGWO + least-squares polish) "
                    "from rosbag2 bags; write result.json, report.md and figures.")
    p.add_argument("--train", nargs="+", required=True, metavar="BAG", help="training bags (the paper: 5)")
    p.add_argument("--test", nargs="+", default=[], metavar="BAG", help="held-out bags (the paper: 3)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--optimizer", choices=["fogwo", "fogwo-literal", "gwo", "de", "none"], default=None,
                   help="global search (default fogwo; none: the least-squares polish from the start values)")
    p.add_argument("--population", type=int, default=None, help="wolves (default 25)")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default 60)")
    p.add_argument("--memory", default=None, help=memory_help())
    p.add_argument("--seed", type=int, default=None, help="random seed (default: drawn and recorded)")
    p.add_argument("--config", default=None, metavar="FILE", help="YAML configuration (see config/default.yaml)")
    p.add_argument("--no-polish", action="store_true", help="no least-squares polish: the paper's protocol")
    p.add_argument("--protocol", choices=["free-run", "multiple-shooting"], default=None,
                   help="prediction protocol (default free-run)")
    p.add_argument("--horizon", type=int, default=None, help="multiple-shooting segment length, samples")
    x0 = p.add_mutually_exclusive_group()
    x0.add_argument("--estimate-x0", action="store_true",
                    help="estimate every record's first-sample state in the search and the polish (default: "
                         "automatic, only for records that do not start at rest, in the polish)")
    x0.add_argument("--measured-x0", action="store_true",
                    help="take every record's first sample as measured, never estimate it")
    p.add_argument("--uncertainty", choices=["jacobian", "bootstrap", "none"], default=None,
                   help="parameter standard errors and correlations: from the Jacobian (default), a bootstrap "
                        "over training experiments, or none")
    p.add_argument("--no-checks", action="store_true",
                   help="fit even training data that cannot determine the parameters (zero, constant or "
                        "saturated input, angles that barely move)")
    p.add_argument("--curriculum", action="store_true", help="gentle experiments first, then all")
    p.add_argument("--drift-order", type=int, default=None, help="beta drift per experiment: -1 off, 0, 1")
    p.add_argument("--starts", type=int, default=None, help="independent optimizer starts (multi-start)")
    p.add_argument("--workers", type=int, default=None, help="processes running the --starts in parallel")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="dask.distributed scheduler running the --starts")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--noise-model", nargs="?", type=int, const=50, default=None, metavar="H",
                   help="real-data configs: also fit the twin's noise model of horizon mode's H-ahead errors (H "
                        "samples, default 50) on the training runs, one per controller among them "
                        "(furuta_model.noise_model; horizon mode adds it to the plant model's prediction)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true",
                   help="reuse a non-empty --out: removes what furuta-identify wrote there before (and only that)")
    p.add_argument("--joints", default=None, metavar="ARM,PENDULUM",
                   help="JointState names of theta and beta (default arm_joint,pendulum_joint)")
    add_version(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # refused before any work: --out a file or someone else's results, an absurd population
    return run_in_output_dir(args, "furuta-identify", lambda: _run(args, argv),
                             (lambda: check_population(args.population), lambda: joint_names(args.joints)))


def _run(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    from furuta_model.errors import FurutaError

    if args.config is not None:
        from furuta_model.protocols import is_real_data_config

        if is_real_data_config(args.config):
            return _main_real(args)
    if args.noise_model is not None:
        print("furuta-identify: error: --noise-model needs a real-data config (the physical structure, runs with "
              "their controller): horizon mode's noise model is of the closed loop's errors", file=sys.stderr)
        return 2
    bar = None if args.quiet else ProgressBar()
    try:
        from furuta_model.identification import identify, load_config
        from furuta_model.io.bags import read_experiments
        from furuta_model.io.results import write_result
        from furuta_identifier.report import make_figures, render_markdown

        overrides = dict(optimizer=args.optimizer, population=args.population, iterations=args.iterations,
                         seed=args.seed, workers=args.workers, scheduler=args.scheduler, protocol=args.protocol,
                         horizon=args.horizon, drift_order=args.drift_order, starts=args.starts,
                         polish=False if args.no_polish else None,
                         estimate_x0=True if args.estimate_x0 else (False if args.measured_x0 else None),
                         uncertainty=args.uncertainty, checks=False if args.no_checks else None,
                         curriculum=True if args.curriculum else None)
        if args.memory is not None:  # as a word or a number: an override of None would mean "unchanged"
            overrides["memory"] = memory_label(memory_arg(args.memory))
        cfg = load_config(args.config, **overrides)
        t0 = time.perf_counter()
        train = read_experiments(args.train, **joint_names(args.joints))
        test = read_experiments(args.test, **joint_names(args.joints)) if args.test else []
        t_read = time.perf_counter() - t0
        result = identify(train, test, cfg, progress=bar)
        if bar is not None:
            bar.close()
        out = Path(args.out)
        t1 = time.perf_counter()
        cmd = "furuta-identify " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
        import dataclasses

        result = dataclasses.replace(result, timing={**result.timing, "read": t_read})
        out.mkdir(parents=True, exist_ok=True)
        figs = [] if args.no_figures else [f.name for f in make_figures(result, out)]
        result = dataclasses.replace(result, timing={**result.timing, "report": time.perf_counter() - t1})
        rep = out / "report.md"
        rep.write_text(render_markdown(result, command=cmd, figures=figs))
        res_path = write_result(result, out)
    except FurutaError as exc:
        if bar is not None:
            bar.close()
        print(f"furuta-identify: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        if bar is not None:
            bar.close()
        print(f"furuta-identify: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("furuta-identify: interrupted", file=sys.stderr)
        return 130
    st = result.summary("test")
    p = result.params
    print(f"params: alpha={p.alpha:.5f} a={p.a:.4f} b={p.b:.4f} gl={p.gl:.4f} d={p.d:.4f} k={p.k:.4f}")
    print(f"cost J={result.cost:.6g} ({result.cost_per_sample:.3g} per sample), "
          f"optimise+polish {result.elapsed_s:.2f} s (JIT {result.timing['jit']:.2f} s)")
    if st:
        print(f"test fit: theta {st['theta_fit']:.2f} %, beta {st['beta_fit']:.2f} %, "
              f"beta corrected {st['beta_corrected_fit']:.2f} %")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {res_path}")
    print(f"wrote {rep}")
    return 0


def _with_noise_models(result: dict, train: list, horizon: int, say, source: str) -> dict:
    """The result with the noise models of horizon mode's errors on the training runs, one per controller."""
    from furuta_model.io.results import model_from_dict
    from furuta_model.noise_model import describe, fit_noise_models, merge

    t0 = time.perf_counter()
    model = model_from_dict(result, source)
    nms, _ = fit_noise_models(model, train, horizon=horizon, progress=lambda m: say("noise model", m))
    for nm in nms:
        print(f"{describe(nm)} ({time.perf_counter() - t0:.1f} s)")
    return {**result, "noise_models": merge((), nms)}


def _main_real(args: argparse.Namespace) -> int:
    """A config with a ``real_data:`` section: the physical structure and protocols of
    :func:`furuta_model.protocols.identify_real` (closed loop, multiple shooting) on the given bags.

    Writes ``result.json`` (the common schema), ``real_data.json`` (every fit and score) and
    ``report.md`` (the held-out tables) into ``--out``.
    """
    import json

    from furuta_model.errors import FurutaError
    from furuta_model.io.bags import read_experiments
    from furuta_model.io.results import _clean, real_result_to_dict, write_result
    from furuta_model.protocols import identify_real, load_real_config

    from furuta_identifier.report_real import render_markdown

    t0 = time.perf_counter()
    try:
        cfg = load_real_config(args.config)
        train = read_experiments(args.train, **joint_names(args.joints))
        test = read_experiments(args.test, **joint_names(args.joints)) if args.test else []
        t_read = time.perf_counter() - t0
        say = (lambda st, info: None) if args.quiet else (
            lambda st, info: print(f"[{time.perf_counter() - t0:7.1f} s] {st}: {info}", file=sys.stderr, flush=True))
        res = identify_real(train, test, cfg, progress=say)
        t1 = time.perf_counter()
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        d = dict(res.as_dict())
        d["kind"] = "real-data"
        d["bags"] = {"train": list(args.train), "test": list(args.test)}
        jpath = out / "real_data.json"
        jpath.write_text(json.dumps(_clean(d), indent=1, allow_nan=False) + "\n")
        rep = out / "report.md"
        rep.write_text("# Real-data identification report\n\n" + render_markdown(res) + "\n")
        result = real_result_to_dict(res, train=train, test=test, config_file=args.config,
                                     timing={"read": t_read, "report": time.perf_counter() - t1})
        if args.noise_model is not None:
            result = _with_noise_models(result, train, args.noise_model, say, args.config)
        res_path = write_result(result, out)
    except (FurutaError, OSError) as exc:
        print(f"furuta-identify: error: {exc}", file=sys.stderr)
        return 1
    st = result["summary"]["test"]
    print("params: " + " ".join(f"{k}={v:.5g}" for k, v in result["params"].items()))
    if st.get("n"):
        def pc(v: object) -> str:
            return "-" if v is None else f"{v:.2f} %"
        print(f"test fit ({result['protocol']['name']}): theta {pc(st['theta_fit'])}, beta {pc(st['beta_fit'])}")
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {res_path}")
    print(f"wrote {jpath}")
    print(f"wrote {rep}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
