"""The horizon predictor's re-anchor guard on real runs (issue 13): each run streamed through
:class:`furuta_model.streaming.HorizonPredictor` with the guard (``--reanchor-tol``, default the
predictor's) and without it (``reanchor_tol=None``), sample by sample as the node does.

    ./run python scripts/check_twin_reanchor.py --model results/qube-twin/result.json [--bags bags/qube] \\
          [--runs STEM ...]

Prints per run: whether the predictions are the unguarded ones bit for bit (and from which sample they
differ), the windows re-fitted (``n_reanchor_checks``) and re-anchored (``n_reanchors``), the largest
window-fit RMS (encoder counts) overall and from ``--settled`` s on (of the unguarded run), and the
update's time where the guard re-fitted against elsewhere (median), with the machine load.
Default runs: every run in the first bag directory.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np


def _stream(hp, exp):
    from furuta_model.streaming import feed

    out, rms, lat, chk = np.empty((exp.n, 4)), np.empty(exp.n), np.empty(exp.n), np.zeros(exp.n, bool)
    checks = hp.n_reanchor_checks
    for k, p, dt in feed(hp, exp):
        lat[k] = dt
        out[k] = (p.theta, p.omega, p.beta, p.beta_dot)
        rms[k], chk[k] = hp.window_rms_counts, hp.n_reanchor_checks != checks
        checks = hp.n_reanchor_checks
    return out, rms, lat, chk


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--bags", nargs="+", default=["bags/qube"])
    ap.add_argument("--runs", nargs="*", default=None)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--reanchor-tol", type=float, default=None, help="counts (default: the predictor's)")
    ap.add_argument("--settled", type=float, default=0.6, help="s: the window RMS from here on is printed too")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent))
    from eval_twin_real import _bag, _ctrl
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.csv_import import controller_of
    from furuta_model.io.results import load_model
    from furuta_model.streaming import HorizonPredictor

    model = load_model(a.model)
    runs = a.runs or sorted(p.name for p in Path(a.bags[0]).iterdir() if p.is_dir())
    tol = {} if a.reanchor_tol is None else {"reanchor_tol": a.reanchor_tol}
    n_same = checks = reanchors = 0
    t_chk, t_else = [], []
    for stem in runs:
        exp = read_experiment(_bag(a.bags, stem))
        ctrl = controller_of(exp) or (None if model.controller is None else _ctrl(model.controller))
        on = HorizonPredictor(model, horizon=a.horizon, controller=ctrl, **tol)
        off = HorizonPredictor(model, horizon=a.horizon, controller=ctrl, reanchor_tol=None)
        y_on, _, lat, chk = _stream(on, exp)
        y_off, rms, _, _ = _stream(off, exp)
        diff = np.flatnonzero(np.any(y_on != y_off, axis=1))
        n_same += diff.size == 0
        checks += on.n_reanchor_checks
        reanchors += on.n_reanchors
        t_chk += list(lat[chk])
        t_else += list(lat[~chk])
        k_set = int(round(a.settled / exp.ts))
        print(f"{stem:<36} {'bit for bit' if diff.size == 0 else f'differs from sample {diff[0]} ({diff.size})':<30} "
              f"re-fitted {on.n_reanchor_checks:4d} re-anchored {on.n_reanchors:3d}  window RMS max {rms.max():8.2f} "
              f"counts, from {a.settled:g} s {rms[k_set:].max():8.2f}", flush=True)
    load = os.getloadavg()[0]
    print(f"{n_same}/{len(runs)} runs bit for bit; {checks} windows re-fitted, {reanchors} re-anchored; update "
          f"median {1e6 * np.median(t_else):.0f} us, where re-fitted "
          + (f"median {1e6 * np.median(t_chk):.0f} us (max {1e6 * np.max(t_chk):.0f})" if t_chk else "-")
          + f"; tol {on.reanchor_tol} counts; load (1 min) {load:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
