#!/usr/bin/env python
"""Real-data study: the QUBE-Servo 2 runs under every protocol, held-out table (docs/real-data.md).

Usage (from the repository root)::

    ./run python scripts/study_real_data.py --config src/furuta_identifier/config/qube-servo2.yaml \
        --out results/qube                         # reads the CSVs of the config's data directory
    ./run python scripts/study_real_data.py --config ... --bags bags/qube --out results/qube
                                                   # reads bags written by furuta-import-csv
    ./run python scripts/study_real_data.py --config ... --train A B --test C   # other split (stems)
    ./run python scripts/study_real_data.py --config ... --no-paper    # skip the paper's free run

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
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _resolve(p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else (REPO / q).resolve()


def load_runs(cfg, stems, bags: str | None, data: str | None):
    from furuta_model.controller import PDController
    from furuta_model.io.csv_import import find_controller_file, read_qube_csv

    out = []
    for s in stems:
        if bags is not None:
            from furuta_model.io.bags import read_experiment

            p = Path(s) if Path(s).exists() else Path(bags) / s
            out.append(read_experiment(p))
        else:
            d = _resolve(data or cfg.data or "../shared/data/qube-servo2")
            f = Path(s) if str(s).endswith(".csv") else d / f"{s}.csv"
            if not f.is_file():
                raise SystemExit(f"study_real_data: {f} not found (is the data set at {d}?)")
            cf = find_controller_file(f)
            ctrl = PDController.from_toml(cf) if cf else None
            out.append(read_qube_csv(f, controller=ctrl))
    return out


def paper_free_run(train, test, seed: int):
    """The paper's structure and protocol (FOGWO 25 x 60 + polish), gl bound widened to 300."""
    from furuta_model.identification import IdentificationConfig, identify

    cfg = IdentificationConfig(seed=seed, bounds={"gl": (5.0, 300.0)}, transient=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = identify(train, test, cfg)
    rows = {"train": [], "test": []}
    for m in res.experiments:
        rows[m.role].append({"name": m.name, "theta_fit": m.theta.fit, "beta_fit": m.beta.fit,
                             "theta_rmse": m.theta.rmse, "beta_rmse": m.beta.rmse})
    return {"params": res.params.as_dict(), "scores": rows, "warnings": list(res.warnings)}


def _f(v: float, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "diverged"
    return f"{v:.{nd}f}"


def table(result, paper=None) -> str:
    s = result.summary("test")
    st = result.summary("train")
    lines = ["| protocol (held-out runs: mean of {n}) | theta fit % | theta RMSE (deg) | beta fit % | "
             "beta RMSE (deg) | baseline theta fit % | baseline beta fit % | held-out median theta / beta fit % | "
             "train theta / beta fit % |".format(n=len(result.test)),
             "|---|---|---|---|---|---|---|---|---|"]
    names = {"closed_loop": "closed loop (PD controller in the loop, one run from 0.5 s)",
             "servo": f"multiple shooting, servo (H = {result.config['servo_horizon']})",
             "pendulum": f"multiple shooting, pendulum (H = {result.config['pendulum_horizon']})"}
    deg = 180.0 / math.pi
    for k in ("closed_loop", "servo", "pendulum"):
        if k not in s:
            continue
        m, t = s[k], st.get(k, {})
        rows = result.scores[k]["test"]
        med = {f: float(np.median([getattr(r, f) for r in rows])) for f in ("theta_fit", "beta_fit")}
        lines.append(f"| {names[k]} | {_f(m.get('theta_fit', math.nan))} | "
                     f"{_f(m.get('theta_rmse', math.nan) * deg, 2)} | {_f(m.get('beta_fit', math.nan))} | "
                     f"{_f(m.get('beta_rmse', math.nan) * deg, 2)} | {_f(m.get('theta_fit_baseline', math.nan))} | "
                     f"{_f(m.get('beta_fit_baseline', math.nan))} | {_f(med['theta_fit'])} / {_f(med['beta_fit'])} | "
                     f"{_f(t.get('theta_fit', math.nan))} / "
                     f"{_f(t.get('beta_fit', math.nan))} |")
    if paper is not None:
        te = paper["scores"]["test"]
        mt = lambda f: float(np.mean([r[f] for r in te])) if te else math.nan  # noqa: E731
        tr = paper["scores"]["train"]
        mtr = lambda f: float(np.mean([r[f] for r in tr])) if tr else math.nan  # noqa: E731
        lines.append(f"| free run, paper's structure (FOGWO + polish) | {_f(mt('theta_fit'))} | "
                     f"{_f(mt('theta_rmse') * deg, 2)} | {_f(mt('beta_fit'))} | {_f(mt('beta_rmse') * deg, 2)} | - | - | "
                     f"{_f(float(np.median([r['theta_fit'] for r in te])))} / "
                     f"{_f(float(np.median([r['beta_fit'] for r in te])))} | "
                     f"{_f(mtr('theta_fit'))} / {_f(mtr('beta_fit'))} |")
    return "\n".join(lines)


def per_run_table(result) -> str:
    lines = ["| run | role | CL theta % | CL beta % | MS servo theta % (baseline) | MS pendulum beta % (baseline) |",
             "|---|---|---|---|---|---|"]
    for role, names in (("train", result.train), ("test", result.test)):
        for i, n in enumerate(names):
            def g(k, f):
                sc = result.scores.get(k, {}).get(role, [])
                return getattr(sc[i], f) if i < len(sc) else math.nan
            lines.append(f"| {n} | {role} | {_f(g('closed_loop', 'theta_fit'))} | {_f(g('closed_loop', 'beta_fit'))} | "
                         f"{_f(g('servo', 'theta_fit'))} ({_f(g('servo', 'theta_fit_baseline'))}) | "
                         f"{_f(g('pendulum', 'beta_fit'))} ({_f(g('pendulum', 'beta_fit_baseline'))}) |")
    return "\n".join(lines)


def params_table(result) -> str:
    lines = ["| parameter | servo MS | pendulum MS | closed loop | bounds |", "|---|---|---|---|---|"]
    from furuta_model.protocols import DEFAULT_BOUNDS, PHYS_NAMES

    b = dict(DEFAULT_BOUNDS)
    b.update({k: tuple(v) for k, v in result.config["bounds"].items()})
    for n in PHYS_NAMES:
        vals = [result.fits[k].params.get(n, math.nan) if k in result.fits else math.nan
                for k in ("servo", "pendulum", "closed_loop")]
        lines.append(f"| {n} | " + " | ".join(_f(v, 4) for v in vals) + f" | [{b[n][0]:g}, {b[n][1]:g}] |")
    return "\n".join(lines)


def plot(result, cfg, test, path: Path) -> None:
    """Measured vs predicted on the first held-out run: closed loop (theta, beta) and multiple
    shooting of the pendulum beside its baseline (a 2 s zoom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sv, pe, cl = cfg.structures()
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(REPO / "src/furuta_identifier/config/qube-servo2.yaml"))
    ap.add_argument("--bags", default=None, help="directory of bags written by furuta-import-csv")
    ap.add_argument("--data", default=None, help="directory of the CSVs (default: the config's 'data')")
    ap.add_argument("--train", nargs="+", default=None, help="training run stems (default: the config's split)")
    ap.add_argument("--test", nargs="*", default=None, help="held-out run stems (default: the config's split)")
    ap.add_argument("--out", default=None, help="output directory for real_data.json / real_data.md")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper's free-run fit")
    ap.add_argument("--seed", type=int, default=0, help="seed of the paper's FOGWO run")
    args = ap.parse_args(argv)

    from furuta_model.errors import FurutaError
    from furuta_model.protocols import identify_real, load_real_config

    try:
        cfg = load_real_config(args.config)
        train_s = args.train or list(cfg.train)
        test_s = args.test if args.test is not None else list(cfg.test)
        if not train_s:
            raise SystemExit("study_real_data: no training runs (give --train or a config split)")
        t0 = time.perf_counter()
        train = load_runs(cfg, train_s, args.bags, args.data)
        test = load_runs(cfg, test_s, args.bags, args.data)
        print(f"loaded {len(train)} training and {len(test)} held-out runs in {time.perf_counter() - t0:.1f} s",
              flush=True)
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
    md = ["## Held-out figures", "", table(res, paper), "", "## Per run", "", per_run_table(res), "",
          "## Parameters (fitted on the training runs)", "", params_table(res), ""]
    warn = [w for k in ("servo", "pendulum", "closed_loop") if k in res.fits for w in res.fits[k].warnings]
    if warn:
        md += ["## Warnings", ""] + [f"- {w}" for w in warn] + [""]
    md.append(f"Elapsed {res.elapsed:.0f} s for the physical protocols (shared 2-core machine: noisy).")
    text = "\n".join(md)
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
