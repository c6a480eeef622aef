#!/usr/bin/env python
"""Where the closed-loop beta error on the QUBE-Servo 2 runs comes from (docs/real-data.md).

The closed loop meets its theta target on the held-out runs and misses beta (91.3 % against 92 %).
This script measures why, in two parts that are kept apart:

1. **Training runs only** (what may guide the structure): the fit on the config's training runs,
   its beta error split into the quiet balancing phases (before and after the excitation) and the
   excited phase; and a 2-fold test over the training runs of whether *any* linear filter of the
   references, the feedforward and the simulated angles (two-sided, +-0.6 s) predicts the error of
   validation runs. If it does not, the error is not a linear, deterministic function of what the
   simulation knows. And jackknife standard errors of the closed-loop estimates (leave one training
   run out, refit from the full estimate): how closely the training runs pin each parameter.
2. **Diagnosis with the held-out runs** (never used to choose anything; printed so that a reader
   can see how far the target is from the estimate): the held-out fit of a pooled fit over all 16
   runs (what the structure can do when the held-out runs are in the fit set), and, for the
   held-out run with the lowest beta fit, how far each single parameter has to move from the
   training estimate to bring it back.

Usage (from the repository root, bags from ``furuta-import-csv --format qube``)::

    ./run python scripts/diagnose_real_beta.py --bags bags/qube --out results/qube-diagnosis

1.5-3 minutes on the 2-core machine (97 s quiet, 165 s beside another fit).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

#: The qube runs excite between these times (s); before and after, the controller only balances.
EXCITATION = (4.0, 16.0)


def _closed_loop_estimate(cfg, runs) -> np.ndarray:
    """The config's pipeline on ``runs``: the final closed-loop estimate (bound warnings silenced)."""
    from furuta_model.protocols import identify_real

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return identify_real(runs, [], cfg).fits["closed_loop"].x


def _phase_table(cl, x, runs) -> list[str]:
    """RMS beta error (mrad) per phase, pooled over runs, and the share of the error power."""
    acc = {"quiet (balancing only)": [0.0, 0], "excited": [0.0, 0]}
    amp = {"quiet (balancing only)": [0.0, 0], "excited": [0.0, 0]}
    for r in runs:
        _, be, _, _ = cl.simulate(x, r)
        k0 = cl._k0(r)
        t = r.t[k0:]
        e = (r.beta - be)[k0:]
        y = r.beta[k0:] - math.pi
        exc = (t >= EXCITATION[0]) & (t < EXCITATION[1])
        for name, m in (("quiet (balancing only)", ~exc), ("excited", exc)):
            acc[name][0] += float(np.sum(e[m] ** 2))
            acc[name][1] += int(m.sum())
            amp[name][0] += float(np.sum((y[m] - y[m].mean()) ** 2))
            amp[name][1] += int(m.sum())
    total = sum(v[0] for v in acc.values())
    lines = ["| phase | share of samples | beta error RMS (mrad) | beta signal RMS (mrad) | share of the error power |",
             "|---|---|---|---|---|"]
    n_all = sum(v[1] for v in acc.values())
    for name, (s, n) in acc.items():
        lines.append(f"| {name} | {100 * n / n_all:.0f} % | {1e3 * math.sqrt(s / n):.2f} | "
                     f"{1e3 * math.sqrt(amp[name][0] / amp[name][1]):.1f} | {100 * s / total:.0f} % |")
    return lines


def _lagged(sig: np.ndarray, lags: int, dec: int) -> np.ndarray:
    s = sig[::dec]
    return np.array([np.roll(s, j) for j in range(-lags, lags + 1)]).T


def _linear_correction(cfg, runs, lags: int = 60, dec: int = 5) -> list[str]:
    """2-fold over the training runs: does a linear filter of the known signals predict the error?"""
    sv, pe, cl = cfg.structures()
    lines = ["| fold | validation beta error RMS (mrad) | after the best linear correction (mrad) |", "|---|---|---|"]
    for g in range(2):
        tr = [r for i, r in enumerate(runs) if i % 2 != g]
        va = [r for i, r in enumerate(runs) if i % 2 == g]
        x = _closed_loop_estimate(cfg, tr)

        def feats(r):
            th, be, _, _ = cl.simulate(x, r)
            k0 = cl._k0(r)
            sig = [r.extras["target_theta"], r.extras["target_alpha"], r.extras["feedforward"], be - math.pi, th]
            X = np.hstack([_lagged(s[k0:], lags, dec) for s in sig])
            e = (r.beta - be)[k0:][::dec]
            keep = slice(lags, e.size - lags)  # np.roll wraps: drop the ends
            return X[keep], e[keep]

        Ftr = [feats(r) for r in tr]
        Fva = [feats(r) for r in va]
        X = np.vstack([a for a, _ in Ftr])
        y = np.concatenate([b for _, b in Ftr])
        lam = 1e-3 * np.trace(X.T @ X) / X.shape[1]
        w = np.linalg.solve(X.T @ X + lam * np.eye(X.shape[1]), X.T @ y)
        Xv = np.vstack([a for a, _ in Fva])
        yv = np.concatenate([b for _, b in Fva])
        lines.append(f"| {g + 1} | {1e3 * np.sqrt(np.mean(yv ** 2)):.2f} | {1e3 * np.sqrt(np.mean((yv - Xv @ w) ** 2)):.2f} |")
    return lines


def _jackknife(cl, x, runs, max_nfev: int) -> list[str]:
    """Leave-one-run-out refits of the closed loop from ``x``; jackknife standard errors."""
    from furuta_model.protocols import fit

    X = []
    for i in range(len(runs)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            X.append(fit(cl, [r for j, r in enumerate(runs) if j != i], x, max_nfev=max_nfev).x)
    X = np.array(X)
    n = len(runs)
    se = np.sqrt((n - 1) / n * np.sum((X - X.mean(axis=0)) ** 2, axis=0))
    lines = ["| parameter | estimate | jackknife standard error | relative |", "|---|---|---|---|"]
    for name, v, e in zip(cl.param_names, x, se):
        rel = e / abs(v) if v != 0 else math.inf
        lines.append(f"| {name} | {v:.4g} | {e:.2g} | {100 * rel:.1f} % |")
    return lines


def _sensitivity(cl, x, run) -> list[str]:
    """Refit one parameter at a time on ``run`` from the training estimate ``x``."""
    from scipy.optimize import least_squares

    from furuta_model.protocols import evaluate

    b0 = evaluate(cl, x, [run])[0]
    lines = [f"Run `{run.name}` with the training estimate: beta {b0.beta_fit:.1f} %, theta {b0.theta_fit:.1f} %.", "",
             "| parameter refitted alone on this run | training estimate | refitted | change | beta fit % | theta fit % |",
             "|---|---|---|---|---|---|"]
    rows = []
    for j, name in enumerate(cl.param_names):
        lo, hi = cl.bounds[j]
        start = float(np.clip(x[j], lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo)))

        def res(v, j=j):
            xx = x.copy()
            xx[j] = v[0]
            return cl.residuals(xx, [run])

        s = least_squares(res, [start], bounds=(lo, hi))
        xx = x.copy()
        xx[j] = s.x[0]
        b = evaluate(cl, xx, [run])[0]
        rel = (s.x[0] - x[j]) / abs(x[j]) if x[j] != 0 else math.inf
        rows.append((b.beta_fit, name, x[j], s.x[0], rel, b.theta_fit))
    for bf, name, v0, v1, rel, tf in sorted(rows, reverse=True):
        lines.append(f"| {name} | {v0:.4g} | {v1:.4g} | {100 * rel:+.1f} % | {bf:.1f} | {tf:.1f} |")
    return lines


def main(argv=None) -> int:
    from study_real_data import add_data_arguments, load_config, load_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.add_argument("--out", default=None, help="directory for diagnosis.md")
    args = ap.parse_args(argv)

    from furuta_model.protocols import evaluate

    cfg = load_config(args.config, "diagnose_real_beta")
    if cfg is None:
        return 2
    if not cfg.train or not cfg.test:
        print("diagnose_real_beta: the config needs a split (split.train and split.test)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:5.0f} s] {msg}", flush=True)

    train = load_runs(cfg, list(cfg.train), args.bags, args.data)
    test = load_runs(cfg, list(cfg.test), args.bags, args.data)
    sv, pe, cl = cfg.structures()
    say(f"fitting the {len(train)} training runs")
    x = _closed_loop_estimate(cfg, train)
    md = ["# Closed-loop beta error on the real runs (`scripts/diagnose_real_beta.py`)", "",
          f"## 1. Training runs only ({len(train)} runs)", "",
          f"Beta error of the closed loop fitted on the training runs, by phase (excitation "
          f"{EXCITATION[0]:g}-{EXCITATION[1]:g} s; scores from {cfg.start_time:g} s):", ""]
    md += _phase_table(cl, x, train)
    say("2-fold linear-correction test over the training runs")
    md += ["", "Best linear correction of the beta error from the references, the feedforward and the simulated "
           "angles (two-sided filters over +-0.6 s, ridge least squares, fitted on one half of the training "
           "runs, applied to the other):", ""]
    md += _linear_correction(cfg, train)
    say(f"jackknife over the {len(train)} training runs")
    md += ["", f"Jackknife standard errors of the closed-loop estimate (each training run left out in turn, "
           f"refitted from the full estimate, at most {cfg.max_nfev} evaluations):", ""]
    md += _jackknife(cl, x, train, cfg.max_nfev)
    say("pooled fit over all runs (diagnosis only)")
    scores_tr = evaluate(cl, x, test)
    full = _closed_loop_estimate(cfg, train + test)
    scores_all = evaluate(cl, full, test)
    md += ["", "## 2. Diagnosis with the held-out runs (nothing here chose anything)", "",
           "| held-out run | beta fit %, trained on the training runs | beta fit %, fitted on all runs |",
           "|---|---|---|"]
    for a, b in zip(scores_tr, scores_all):
        md.append(f"| `{a.name}` | {a.beta_fit:.1f} | {b.beta_fit:.1f} |")
    md.append(f"| mean | {np.mean([a.beta_fit for a in scores_tr]):.1f} | {np.mean([b.beta_fit for b in scores_all]):.1f} |")
    worst = min(zip(scores_tr, test), key=lambda p: p[0].beta_fit)[1]
    say(f"single-parameter refits on {worst.name} (diagnosis only)")
    md += ["", *_sensitivity(cl, x, worst)]
    text = "\n".join(md) + "\n"
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "diagnosis.md").write_text(text)
        print(f"wrote {out / 'diagnosis.md'}")
    say("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
