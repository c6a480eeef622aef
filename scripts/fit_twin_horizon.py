"""Identify for the use (issue 13): refit a physical model on the twin's own criterion, the k-step-ahead
prediction error from the horizon predictor's moving-horizon estimate
(:class:`furuta_model.protocols.HorizonPrediction`), on the model's TRAINING runs only.

    ./run python scripts/fit_twin_horizon.py --model results/qube-twin/result.json --bags bags/qube \\
          --out /tmp/twin-h/result.json [--horizon 50 --window 100 --stride 50 --scored window] \\
          [--closed-loop-weight W] [--max-nfev 20]
    ./run python scripts/eval_twin_real.py --model /tmp/twin-h/result.json --split train

Starts from the model's parameters (its closed-loop fit), fits the same free parameters with
``protocols.fit`` (trf) and writes the model's ``result.json`` with the refitted parameters (the rest of
the file, its fits and scores, is the start model's: ``horizon_refit`` records what was done).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="result.json of furuta-identify --config qube-servo2.yaml")
    ap.add_argument("--config", default="src/furuta_identifier/config/qube-servo2.yaml")
    ap.add_argument("--bags", nargs="+", default=["bags/qube"])
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--stride", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--scored", choices=("window", "end"), default="window")
    ap.add_argument("--open-loop", action="store_true", help="the plant driven by the applied voltage in the window")
    ap.add_argument("--closed-loop-weight", type=float, default=0.0)
    ap.add_argument("--max-nfev", type=int, default=20)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)

    sys.path.insert(0, str(Path(__file__).parent))
    from eval_twin_real import _bag
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.results import read_result
    from furuta_model.protocols import HorizonPrediction, fit, load_real_config

    res = read_result(a.model)
    cfg = load_real_config(a.config)
    _, _, cl = cfg.structures()
    hp = HorizonPrediction(horizon=a.horizon, window=a.window, stride=a.stride, iterations=a.iterations,
                           scored=a.scored, controller_in_loop=not a.open_loop,
                           closed_loop_weight=a.closed_loop_weight, structure=cl.structure, controller=cl.controller,
                           start_time=cl.start_time, smoothing=cl.smoothing, w_theta=cl.w_theta, w_beta=cl.w_beta)
    train = [Path(b).name for b in res["config"]["train"]]
    exps = [read_experiment(_bag(a.bags, s)) for s in train]
    x0 = hp.x_init(res["params"])
    t0 = time.time()
    c0 = float(np.sum(hp.residuals(x0, exps) ** 2))
    pf = fit(hp, exps, x0, max_nfev=a.max_nfev)
    el = time.time() - t0
    print(f"{hp.name}: cost {c0:.6g} -> {pf.fun:.6g}, nfev {pf.nfev}, {el:.0f} s, {pf.message}; "
          f"load (1 min) {os.getloadavg()[0]:.2f}")
    for n, v in zip(hp.param_names, x0):
        print(f"  {n:10s} {v:+.6g} -> {pf.params[n]:+.6g}")
    out = dict(res)
    out["params"] = {**res["params"], **pf.params}
    if isinstance(res.get("structure"), dict):  # a config with other effects (--config): the fitted structure's
        out["structure"] = {**res["structure"], "effects": list(hp.effects)}
        out["param_names"] = list(hp.param_names)
    out["horizon_refit"] = {"start_model": str(a.model), "structure": hp.describe(), "cost_start": c0,
                            "cost": pf.fun, "nfev": pf.nfev, "message": pf.message, "warnings": list(pf.warnings),
                            "elapsed_s": el, "train": train}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
