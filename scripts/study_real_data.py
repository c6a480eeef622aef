#!/usr/bin/env python
"""Real-data study: the QUBE-Servo 2 runs under every protocol, held-out table (docs/real-data.md).

Usage (from the repository root)::

    ./run python scripts/study_real_data.py --config src/furuta_identifier/config/qube-servo2.yaml \
        --out results/qube                         # reads the CSVs of the config's data directory
    ./run python scripts/study_real_data.py --config ... --bags bags/qube --out results/qube
                                                   # reads bags written by furuta-import-csv
    ./run python scripts/study_real_data.py --config ... --train A B --test C   # other split (stems)
    ./run python scripts/study_real_data.py --config ... --no-paper    # skip the paper's free run
    ./run python scripts/study_real_data.py --config ... --without base_tilt   # one term off
    ./run python scripts/study_real_data.py --config ... --leave-one-out    # every run held out once

Writes ``OUT/real_data.json`` (every fit, every score, the config) and ``OUT/real_data.md`` (the
table), and prints the table. The split is the config's (first 10 runs train, last 6 test); nothing
is tuned on the test runs. Timings on a shared 2-core machine are noisy.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]


def _resolve(p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else (REPO / q).resolve()


def add_data_arguments(ap) -> None:
    """The options every real-data script shares: the config and where the runs are."""
    ap.add_argument("--config", default=str(REPO / "src/furuta_identifier/config/qube-servo2.yaml"))
    ap.add_argument("--bags", nargs="+", default=None,
                    help="directories of bags written by furuta-import-csv (each run is looked up in them in turn)")
    ap.add_argument("--data", nargs="+", default=None,
                    help="directories of the CSVs (default: the config's 'data')")


def load_config(path, prog: str):
    """The config's real-data section, or None after printing ``prog: error: ...`` to stderr."""
    from furuta_model.errors import FurutaError
    from furuta_model.protocols import load_real_config

    try:
        return load_real_config(path)
    except FurutaError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return None


def _dirs(d) -> list[str]:
    return [d] if isinstance(d, (str, Path)) else list(d)


def data_dirs(cfg, data=None) -> list[Path]:
    """The CSV directories: ``data`` (one or several) or the config's ``data`` (one or several)."""
    return [_resolve(str(d)) for d in _dirs(data or cfg.data or "../shared/data/qube-servo2")]


def load_runs(cfg, stems, bags=None, data=None):
    """Runs by stem (or path) from bag directories ``bags`` or CSV directories ``data`` (one or several
    each; a stem is looked up in them in turn), each with the controller that ran it."""
    from furuta_model.controller import PDController
    from furuta_model.io.csv_import import find_controller_file, read_qube_csv

    out = []
    for s in stems:
        if bags is not None:
            from furuta_model.io.bags import read_experiment

            hits = [Path(s)] if Path(s).exists() else [Path(b) / s for b in _dirs(bags) if (Path(b) / s).exists()]
            if not hits:
                raise SystemExit(f"study_real_data: no bag {s} in {_dirs(bags)}")
            out.append(read_experiment(hits[0]))
        else:
            dirs = data_dirs(cfg, data)
            cands = [Path(s)] if str(s).endswith(".csv") else [d / f"{s}.csv" for d in dirs]
            f = next((c for c in cands if c.is_file()), None)
            if f is None:
                raise SystemExit(f"study_real_data: {s} not found (is the data set in {[str(d) for d in dirs]}?)")
            cf = find_controller_file(f)
            ctrl = PDController.from_toml(cf) if cf else None
            out.append(read_qube_csv(f, controller=ctrl))
    return out


def plot(result, cfg, test, path: Path) -> None:
    """Measured vs predicted on the first held-out run: closed loop (theta, beta) and multiple
    shooting of the pendulum beside its baseline (a 2 s zoom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sv, pe, cl = cfg.structures()
    if pe.fast_arm == "voltage":  # as identify_real: the pendulum's fast arm motion through the servo's gain
        pe = pe.with_servo(result.fits["servo"].params)
    e = test[0]
    t = e.t
    th, be, _, _ = cl.simulate(result.fits["closed_loop"].x, e)
    bms, _ = pe.predict_signal(result.fits["pendulum"].x, e)
    base = pe.baseline(e)
    deg = 180 / math.pi
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), constrained_layout=True)
    k0 = int(round(cfg.start_time / e.ts))
    ax[0].plot(t, e.theta * deg, "k", lw=0.8, label="measured")
    ax[0].plot(t[k0:], th[k0:] * deg, "C0", lw=0.8, label="closed loop (one run from 0.5 s)")
    ax[0].set_ylabel("theta (deg)")
    ax[1].plot(t, (e.beta - math.pi) * deg, "k", lw=0.8, label="measured")
    ax[1].plot(t[k0:], (be[k0:] - math.pi) * deg, "C0", lw=0.8, label="closed loop")
    ax[1].set_ylabel("beta - pi (deg)")
    z = (t >= 8.0) & (t < 10.0)
    ax[2].plot(t[z], (e.beta[z] - math.pi) * deg, "k", lw=1, label="measured")
    ax[2].plot(t[z], (bms[z] - math.pi) * deg, "C1", lw=1, label=f"multiple shooting H = {pe.horizon}")
    ax[2].plot(t[z], (base[z] - math.pi) * deg, "C7", lw=0.8, ls=":", label="constant-velocity baseline")
    ax[2].set_ylabel("beta - pi (deg)")
    ax[2].set_xlabel("t (s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"held-out run {e.name}")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _leave_one_out(cfg, runs, out_dir) -> int:
    """Every run held out once, the physical protocols fitted on all the others."""
    import warnings

    import numpy as np

    from furuta_model.protocols import identify_real

    if len(runs) < 3:
        raise SystemExit("study_real_data: --leave-one-out needs at least 3 runs")
    rows = []
    t0 = time.perf_counter()
    for i, r in enumerate(runs):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            res = identify_real([q for j, q in enumerate(runs) if j != i], [r], cfg)
        row = {"run": r.name}
        for key, sig in (("closed_loop", "theta_fit"), ("closed_loop", "beta_fit"), ("servo", "theta_fit"),
                         ("pendulum", "beta_fit")):
            if key in res.scores:
                row[f"{key}.{sig}"] = float(getattr(res.scores[key]["test"][0], sig))
        print(f"[{time.perf_counter() - t0:6.0f} s] {i + 1}/{len(runs)} {r.name} held out: "
              + ", ".join(f"{k} {v:.2f}" for k, v in row.items() if k != "run"), flush=True)
        row["fitted_on"] = list(res.train)
        rows.append(row)
    keys = [k for k in rows[0] if k not in ("run", "fitted_on")]
    lines = [f"Leave one run out over {len(runs)} runs: each run predicted by the protocols fitted on the "
             f"{len(runs) - 1} others (fit %).", "", "| held-out run | " + " | ".join(keys) + " |",
             "|---|" + "---|" * len(keys)]
    for row in rows:
        lines.append(f"| `{row['run']}` | " + " | ".join(f"{row[k]:.1f}" for k in keys) + " |")
    mean = {k: float(np.mean([row[k] for row in rows])) for k in keys}
    lines.append("| mean | " + " | ".join(f"{mean[k]:.2f}" for k in keys) + " |")
    text = "\n".join(lines)
    print(text)
    if out_dir:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "leave_one_out.json").write_text(json.dumps({"rows": rows, "mean": mean}, indent=1))
        (out / "leave_one_out.md").write_text(text + "\n")
        print(f"wrote {out / 'leave_one_out.json'} and {out / 'leave_one_out.md'}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.add_argument("--train", nargs="+", default=None, help="training run stems (default: the config's split)")
    ap.add_argument("--test", nargs="*", default=None, help="held-out run stems (default: the config's split)")
    ap.add_argument("--out", default=None, help="output directory for real_data.json / real_data.md")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper's free-run fit")
    ap.add_argument("--without", nargs="+", default=(), metavar="EFFECT",
                    help="switch these effects of the config off (e.g. --without base_tilt)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the paper's FOGWO run")
    ap.add_argument("--leave-one-out", action="store_true",
                    help="instead of the split: hold every run of train + test out once, fitted on all the others "
                         "(one identification per run; writes leave_one_out.json / .md)")
    args = ap.parse_args(argv)

    from furuta_model.errors import FurutaError
    from furuta_model.protocols import identify_real, load_real_config, paper_free_run

    from furuta_identifier.report_real import render_markdown

    try:
        cfg = load_real_config(args.config)
        if args.without:
            unknown = sorted(set(args.without) - set(cfg.effects))
            if unknown:
                raise SystemExit(f"study_real_data: --without {unknown}: not among the config's effects {list(cfg.effects)}")
            import dataclasses

            cfg = dataclasses.replace(cfg, effects=tuple(e for e in cfg.effects if e not in args.without))
        train_s = args.train or list(cfg.train)
        test_s = args.test if args.test is not None else list(cfg.test)
        if not train_s:
            raise SystemExit("study_real_data: no training runs (give --train or a config split)")
        t0 = time.perf_counter()
        train = load_runs(cfg, train_s, args.bags, args.data)
        test = load_runs(cfg, test_s, args.bags, args.data)
        print(f"loaded {len(train)} training and {len(test)} held-out runs in {time.perf_counter() - t0:.1f} s",
              flush=True)
        if args.leave_one_out:
            return _leave_one_out(cfg, train + test, args.out)
        t1 = time.perf_counter()
        res = identify_real(train, test, cfg,
                            progress=lambda st, info: print(f"[{time.perf_counter() - t1:6.1f} s] {st}: {info}",
                                                            flush=True))
        paper = None
        if not args.no_paper:
            print(f"[{time.perf_counter() - t1:6.1f} s] paper: free run of the paper's structure (FOGWO 25 x 60 + polish)",
                  flush=True)
            paper = paper_free_run(train, test, args.seed)
    except FurutaError as e:
        print(f"study_real_data: error: {e}", file=sys.stderr)
        return 2
    text = render_markdown(res, paper)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        d = res.as_dict()
        d["paper_free_run"] = paper
        (out / "real_data.json").write_text(json.dumps(d, indent=1, default=float))
        (out / "real_data.md").write_text(text + "\n")
        print(f"wrote {out / 'real_data.json'} and {out / 'real_data.md'}")
        if test and "closed_loop" in res.fits:
            plot(res, cfg, test, out / "real_data_heldout.png")
            print(f"wrote {out / 'real_data_heldout.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
