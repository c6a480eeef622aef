"""Benchmark of the paper configuration: 25 wolves x 60 iterations, 5 x 15,000 samples, M = 50.

Prints, after JIT warm-up:

* one batched evaluation of 25 parameter sets x 5 experiments x 15,000 samples (the swarm's unit of work);
* the identification without polish (the paper's protocol) and with the default polish, wall time of
  optimise and polish from the result's own timing (median over ``--repeat`` runs);
* the targets (<= 1 s without polish, <= 2 s with) and whether they are met.

Timings are wall-clock and noisy on a shared machine: run it on a quiet one.

Usage::

    ./run python scripts/bench_identify.py [--repeat 3] [--seed 0] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the figures as JSON here")
    args = ap.parse_args(argv)

    from furuta_model import PAPER_PARAMS
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import IdentificationConfig, identify
    from furuta_model.structure import PaperStructure, PreparedData

    exps = generate_paper_experiments(PAPER_PARAMS, seed=args.seed)
    train, test = exps[:5], exps[5:]
    data = PreparedData.from_experiments(train)
    s = PaperStructure()
    rng = np.random.default_rng(0)
    b = s.bounds
    X = b[:, 0] + (b[:, 1] - b[:, 0]) * rng.random((25, 6))
    t0 = time.perf_counter()
    s.cost(X, data)
    jit = time.perf_counter() - t0
    ev = []
    for _ in range(20):
        t0 = time.perf_counter()
        s.cost(X, data)
        ev.append(time.perf_counter() - t0)
    ev_ms = 1e3 * statistics.median(ev)

    rows = {}
    for label, polish in (("without polish (paper protocol)", False), ("with polish (default)", True)):
        runs = []
        for rep in range(args.repeat):
            r = identify(train, test, IdentificationConfig(seed=args.seed + rep, polish=polish))
            runs.append(r)
        opt = statistics.median(r.timing["optimise"] for r in runs)
        pol = statistics.median(r.timing["polish"] for r in runs)
        tot = statistics.median(r.elapsed_s for r in runs)
        fits = [r.summary("test") for r in runs]
        rows[label] = {
            "optimise_s": opt, "polish_s": pol, "elapsed_s": tot,
            "elapsed_all_s": [r.elapsed_s for r in runs],
            "jit_s": statistics.median(r.timing["jit"] for r in runs),
            "evaluations": [r.evaluations for r in runs],
            "test_theta_fit": [f["theta_fit"] for f in fits], "test_beta_fit": [f["beta_fit"] for f in fits],
            "alpha": [r.params.alpha for r in runs],
        }
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.2f} (timings are noisy when loaded)")
    print(f"first cost call (JIT compile or cache load): {jit:.3f} s")
    print(f"batched evaluation 25 x 5 x 15000 samples, M=50: {ev_ms:.1f} ms (median of 20)")
    target = {"without polish (paper protocol)": 1.0, "with polish (default)": 2.0}
    for label, v in rows.items():
        ok = "meets" if v["elapsed_s"] <= target[label] else "MISSES"
        print(f"{label}: optimise {v['optimise_s']:.3f} s + polish {v['polish_s']:.3f} s = {v['elapsed_s']:.3f} s "
              f"(median of {args.repeat}; target <= {target[label]:.0f} s: {ok}); "
              f"test fit theta {np.mean(v['test_theta_fit']):.2f} %, beta {np.mean(v['test_beta_fit']):.2f} %; "
              f"evaluations {v['evaluations']}")
    print("the paper: about 15 minutes for the same budget")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"batched_eval_ms": ev_ms, "jit_s": jit, "load": load, "runs": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
