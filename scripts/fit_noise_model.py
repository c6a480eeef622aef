"""Fit the twin's noise model (furuta_model.noise_model) to a model's own H-ahead errors on its training runs.

Runs each training run through horizon mode (furuta_model.streaming.HorizonPredictor, the run's
controller in the loop, the plant model alone), fits the regression of the errors at t on the slow bias
and the errors of samples up to t - H, and writes a copy of the result.json with the fit in its
``noise_models``: one per controller among the runs (the errors are a closed loop's, so their model is
that loop's), each replacing an entry of the same controller and horizon, the others kept. The
identifier node and ``eval_twin_real.py`` then use it in horizon mode, for that horizon and controller.
``furuta-identify --noise-model`` does the same as the identification's last step.

  ./run python scripts/fit_noise_model.py --model results/qube-twin/result.json \
        --out results/qube-twin-nm/result.json                        # about 25 s for 10 runs
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="result.json of furuta-identify (a physical structure)")
    ap.add_argument("--out", required=True, help="where the result.json with its noise model is written")
    ap.add_argument("--bags", nargs="+", default=["bags/qube"],
                    help="directories of the imported runs; each run is read from the first that holds it")
    ap.add_argument("--runs", nargs="*", default=None,
                    help="run stems to fit on (default: the model's training runs, config.train)")
    ap.add_argument("--horizon", type=int, default=50, help="H, samples (the noise model holds for this H only)")
    ap.add_argument("--lags", type=float, nargs="+", default=None,
                    help="the regressors' lags as fractions of H (default: 0 0.2 0.4 0.6 0.8 1)")
    ap.add_argument("--start", type=float, default=0.5, help="s from each run's start before its errors are used")
    a = ap.parse_args(argv)

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from eval_twin_real import _bag

    from furuta_model.errors import FurutaError
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.results import load_model, model_from_dict, read_result
    from furuta_model.noise_model import describe, fit_noise_models, merge

    try:
        t0 = time.perf_counter()
        result = read_result(a.model)
        model = load_model(a.model)
        runs = a.runs if a.runs else [Path(b).name for b in result["config"]["train"]]
        if not runs:
            raise FurutaError("no runs: the model has no config.train; give --runs")
        exps = [read_experiment(_bag(a.bags, s)) for s in runs]
        start = int(round(a.start / model.ts))
        nms, errs = fit_noise_models(model, exps, horizon=a.horizon, lags=a.lags, start=start,
                                     progress=lambda m: print(f"[{time.perf_counter() - t0:6.1f} s] {m}", flush=True))
        out = dict(result)
        out["noise_models"] = merge(result.get("noise_models") or (), nms)
        model_from_dict(out, a.out)  # it loads
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    except (FurutaError, OSError, KeyError) as e:
        print(f"fit_noise_model: error: {e}", file=sys.stderr)
        return 1
    print(f"{len(nms)} noise model(s) from {len(runs)} runs, {time.perf_counter() - t0:.1f} s")
    for nm in nms:
        print(describe(nm))
        rms = nm.fit
        print(f"  RMS error theta {math.degrees(rms['theta_rms_before']):.3f} -> "
              f"{math.degrees(rms['theta_rms_after']):.3f} deg, beta {math.degrees(rms['beta_rms_before']):.3f} -> "
              f"{math.degrees(rms['beta_rms_after']):.3f} deg ({nm.n_samples} samples)")
        idx = [i for i, e in enumerate(exps) if e.name in nm.runs]
        print("  why: coherence of the runs' theta and beta errors (and of the beta error with the applied voltage), "
              "mean over the runs, by band:")
        for band, (c_tb, c_bu, share) in _coherence([exps[i] for i in idx], [errs[i] for i in idx], start,
                                                    model.ts).items():
            print(f"  {band:>11} Hz: theta-beta {c_tb:.2f}, beta-voltage {c_bu:.2f}; {100 * share:4.1f} % of the "
                  f"beta error's power")
    print(f"wrote {a.out}")
    return 0


BANDS = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 8.0), (8.0, 30.0), (30.0, 250.0))


def _coherence(exps, errs, start: int, ts: float) -> dict[str, tuple[float, float, float]]:
    """Per band: the mean over the runs of the coherence of the theta and beta errors, of the beta error
    and the applied voltage, and the band's share of the beta error's power (scored samples only)."""
    from scipy import signal

    acc: dict[str, list[tuple[float, float, float]]] = {}
    for exp, (et, eb) in zip(exps, errs):
        k = slice(start, exp.n)
        n = min(1024, exp.n - start)
        f, c_tb = signal.coherence(et[k], eb[k], fs=1.0 / ts, nperseg=n)
        _, c_bu = signal.coherence(eb[k], exp.u[k], fs=1.0 / ts, nperseg=n)
        _, p = signal.welch(eb[k], fs=1.0 / ts, nperseg=n)
        for lo, hi in BANDS:
            m = (f >= lo) & (f < hi)
            if m.any():
                acc.setdefault(f"{lo:g}-{hi:g}", []).append((float(c_tb[m].mean()), float(c_bu[m].mean()),
                                                             float(p[m].sum() / p.sum())))
    return {b: tuple(float(np.mean([r[i] for r in v])) for i in range(3)) for b, v in acc.items()}


if __name__ == "__main__":
    sys.exit(main())
