"""Benchmark of the paper configuration: 25 wolves x 60 iterations, 5 x 15,000 samples, M = 50.

Prints, after JIT warm-up:

* one batched evaluation of 25 parameter sets x 5 experiments x 15,000 samples (the swarm's unit of work);
* the identification without polish (the paper's protocol) and with the default polish, wall time of
  optimise and polish from the result's own timing (median over ``--repeat`` runs);
* the targets (<= 0.4 s without polish, issue 12; <= 2 s with) and whether they are met.

Timings are wall-clock and noisy on a shared machine: run it on a quiet one.

With ``--random-truth N`` it instead checks recovery: N true parameter sets drawn uniformly inside the
bounds (``--seed`` seeds the draw), the paper's 8 experiments generated from each, the default pipeline
on 5 train + 3 test; it prints the errors (alpha absolute, the others in %) and the held-out fits.

Usage::

    ./run python scripts/bench_identify.py [--repeat 3] [--seed 0] [--json out.json] [--serial-too]
    ./run python scripts/bench_identify.py --against /tmp/old/src/furuta_model/furuta_model/_kernels.py --repeat 6
    ./run python scripts/bench_identify.py --abandon-off-too --repeat 6

``--against`` runs the identification without polish on that kernel file's ``batch_cost`` (another tree's)
and on the tree's, alternating in one process, so that both see the same load. ``--against-tree`` compares
the whole core instead (optimizer, objective and kernels: another work tree's ``src/furuta_model``, e.g.
``git worktree add /tmp/old 0a7098c``): fresh processes of the two trees take turns, each timing
``--repeat`` runs after its warm-up (the other tree runs on this venv, with its own numba cache).

    ./run python scripts/bench_identify.py --against-tree /tmp/old --repeat 3 --pairs 6

``--profile`` splits a generation of the run without polish into its layers (wall time per generation,
median over ``--repeat`` runs): the compiled evaluation, the structure's packing around it, the
objective's, the optimizer's ask and tell, and the rest of the loop.

    ./run python scripts/bench_identify.py --profile --repeat 5
    ./run python scripts/bench_identify.py --random-truth 6 --seed 5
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
    ap.add_argument("--serial-too", action="store_true",
                    help="also time the run without polish on the serial cost kernel (one chain per pair), "
                         "interleaved with the default one, for a same-load comparison")
    ap.add_argument("--abandon-off-too", action="store_true",
                    help="also time the run without polish with minimize's exact early abandon off "
                         "(optimizer_options early_abandon: false) and on, alternating, --repeat pairs; "
                         "checks that both give the same run to the bit")
    ap.add_argument("--against", metavar="KERNELS_PY", default=None,
                    help="also time the run without polish on this _kernels.py's batch_cost (another tree's), "
                         "alternating with the tree's, --repeat pairs")
    ap.add_argument("--against-tree", metavar="TREE", default=None,
                    help="time the run without polish on another work tree's whole core against this tree's, "
                         "in alternating fresh processes (--pairs turns of --repeat runs each), and stop")
    ap.add_argument("--pairs", type=int, default=6, help="alternating turns of --against-tree")
    ap.add_argument("--profile", action="store_true", help="split a generation into its layers, and stop")
    ap.add_argument("--random-truth", type=int, default=0, metavar="N",
                    help="check recovery on N random true parameter sets instead of timing")
    args = ap.parse_args(argv)
    if args.random_truth:
        return random_truth(args.random_truth, args.seed)
    if args.against_tree:
        return against_tree(args.against_tree, args.pairs, args.repeat, args.seed)
    if args.profile:
        return profile(args.repeat, args.seed)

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
    target = {"without polish (paper protocol)": 0.4, "with polish (default)": 2.0}
    for label, v in rows.items():
        ok = "meets" if v["elapsed_s"] <= target[label] else "MISSES"
        print(f"{label}: optimise {v['optimise_s']:.3f} s + polish {v['polish_s']:.3f} s = {v['elapsed_s']:.3f} s "
              f"(median of {args.repeat}; target <= {target[label]:g} s: {ok}); "
              f"test fit theta {np.mean(v['test_theta_fit']):.2f} %, beta {np.mean(v['test_beta_fit']):.2f} %; "
              f"evaluations {v['evaluations']}")
    if args.against:
        _against(args.against, args.repeat, args.seed, train, test)
    if args.abandon_off_too:
        _abandon_off(args.repeat, args.seed, train, test)
    if args.serial_too:
        from furuta_model import _kernels

        lanes, serial = _kernels.batch_cost, _kernels.batch_cost_serial
        t = {"lanes": [], "serial": []}
        try:
            for rep in range(args.repeat):
                for name, fn in (("lanes", lanes), ("serial", serial)):
                    _kernels.batch_cost = fn
                    r = identify(train, test, IdentificationConfig(seed=args.seed + rep, polish=False))
                    t[name].append((r.timing["optimise"], r.evaluations, r.params.alpha))
        finally:
            _kernels.batch_cost = lanes
        same = all(a[1:] == b[1:] for a, b in zip(t["lanes"], t["serial"]))
        print(f"without polish, optimise s, interleaved at load {os.getloadavg()[0]:.2f}: "
              f"lanes {[round(x[0], 3) for x in t['lanes']]}, serial {[round(x[0], 3) for x in t['serial']]}; "
              f"same evaluations and alpha: {same}")
    print("the paper: about 15 minutes for the same budget")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"batched_eval_ms": ev_ms, "jit_s": jit, "load": load, "runs": rows}, fh, indent=2)
    return 0


def _abandon_off(pairs: int, seed: int, train, test) -> None:
    """FOGWO without polish with the early abandon on and off, alternating (same load, same seeds)."""
    from furuta_model.identification import IdentificationConfig, identify

    t: dict[str, list] = {"on": [], "off": []}
    load0 = os.getloadavg()[0]
    for rep in range(pairs):
        for k in (("off", "on") if rep % 2 == 0 else ("on", "off")):
            opts = {} if k == "on" else {"early_abandon": False}
            r = identify(train, test, IdentificationConfig(seed=seed + rep % 3, polish=False, optimizer_options=opts))
            o = r.optimizer
            t[k].append((r.elapsed_s, (r.evaluations, o.nfev, o.fun, o.x.tobytes(), o.history_fun.tobytes(),
                                       o.history_x.tobytes(), r.params.to_array().tobytes())))
    a = np.array([x[0] for x in t["off"]])
    b = np.array([x[0] for x in t["on"]])
    same = all(x[1] == y[1] for x, y in zip(t["off"], t["on"]))
    print(f"without polish, elapsed s, early abandon off against on, {pairs} pairs alternating, load "
          f"{load0:.2f} -> {os.getloadavg()[0]:.2f}: off median {np.median(a):.3f} (min {a.min():.3f}), on median "
          f"{np.median(b):.3f} (min {b.min():.3f}); on/off, median of the pairs' ratios {np.median(b / a):.3f}; "
          f"same leaders, history, evaluations and parameters to the bit: {same}")


def _against(path: str, pairs: int, seed: int, train, test) -> None:
    """FOGWO without polish on another tree's batch_cost and on the tree's, alternating (same load)."""
    from benchmark import load_kernels  # scripts/benchmark.py, beside this script

    from furuta_model import _kernels
    from furuta_model.identification import IdentificationConfig, identify

    old = load_kernels(path)
    fns = {"old": old.batch_cost, "new": _kernels.batch_cost}
    t = {"old": [], "new": []}
    load0 = os.getloadavg()[0]
    try:
        for k in ("old", "new"):  # compile or load the cache outside the timing
            _kernels.batch_cost = fns[k]
            identify(train, test, IdentificationConfig(seed=seed, polish=False))
        for rep in range(pairs):
            for k in (("old", "new") if rep % 2 == 0 else ("new", "old")):
                _kernels.batch_cost = fns[k]
                r = identify(train, test, IdentificationConfig(seed=seed + rep % 3, polish=False))
                t[k].append((r.timing["optimise"], r.evaluations, r.params.alpha))
    finally:
        _kernels.batch_cost = fns["new"]
    a = np.array([x[0] for x in t["old"]])
    b = np.array([x[0] for x in t["new"]])
    same = all(x[1:] == y[1:] for x, y in zip(t["old"], t["new"]))
    print(f"without polish, optimise s, {path} (old) against the tree (new), {pairs} pairs alternating, load "
          f"{load0:.2f} -> {os.getloadavg()[0]:.2f}: old median {np.median(a):.3f} (min {a.min():.3f}), new median "
          f"{np.median(b):.3f} (min {b.min():.3f}); new/old, median of the pairs' ratios {np.median(b / a):.3f}; "
          f"same evaluations and alpha: {same}")


def profile(repeat: int, seed: int) -> int:
    """Where a generation of FOGWO without polish goes: wrapped layers, wall time (see the docstring)."""
    from furuta_model import PAPER_PARAMS, _kernels, effects
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import IdentificationConfig, identify
    from furuta_model.identification.objective import Objective
    from furuta_model.optimize._gwo import GWO

    exps = generate_paper_experiments(PAPER_PARAMS, seed=seed)
    config = IdentificationConfig(seed=seed, polish=False)
    gens = config.iterations + 1  # the initial population and every update: one evaluation each
    acc: dict[str, float] = {}

    def timed(owner, name, key, arg):
        f = getattr(owner, name)

        def g(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:  # only the swarm's calls (a whole population), not the warm-up's or the report's
                if arg is None or np.shape(a[arg])[0] == config.population:
                    acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0
        setattr(owner, name, g)
        return f

    keep = [(o, n, timed(o, n, k, i)) for o, n, k, i in ((_kernels, "batch_cost", "kernel", 0),
                                                         (effects.EffectStructure, "cost", "structure", 1),
                                                         (Objective, "__call__", "objective", 1),
                                                         (GWO, "ask", "ask", None), (GWO, "tell", "tell", None))]
    rows = []
    try:
        identify(exps[:5], exps[5:], config)
        load0 = os.getloadavg()[0]
        for rep in range(repeat):
            acc.clear()
            r = identify(exps[:5], exps[5:], IdentificationConfig(seed=seed + rep % 3, polish=False))
            k, st, ob, at = (acc[x] / gens for x in ("kernel", "structure", "objective", "ask"))
            at += acc["tell"] / gens
            g = r.timing["optimise"] / gens
            rows.append([1e3 * x for x in (g, k, st - k, ob - st, at, g - ob - at)])
    finally:
        for o, n, f in keep:
            setattr(o, n, f)
    m = np.median(np.array(rows), axis=0)
    print(f"one generation of FOGWO without polish (25 wolves, the paper's 5 x 15000 samples; wall ms, median of "
          f"{repeat} runs, load {load0:.2f} -> {os.getloadavg()[0]:.2f}): {m[0]:.2f} = the compiled evaluation "
          f"{m[1]:.2f} + the structure's packing {m[2]:.3f} + the objective's {m[3]:.3f} + the optimizer's ask and "
          f"tell {m[4]:.3f} + the rest {m[5]:.3f}")
    return 0


# one turn of --against-tree: warm up, then time `repeat` runs without polish; prints JSON
_TURN = """
import json, sys
import furuta_model
from furuta_model import PAPER_PARAMS
from furuta_model.generate import generate_paper_experiments
from furuta_model.identification import IdentificationConfig, identify
seed, repeat = int(sys.argv[1]), int(sys.argv[2])
exps = generate_paper_experiments(PAPER_PARAMS, seed=seed)
identify(exps[:5], exps[5:], IdentificationConfig(seed=seed, polish=False))
runs = [identify(exps[:5], exps[5:], IdentificationConfig(seed=seed + r % 3, polish=False)) for r in range(repeat)]
print(json.dumps({"file": furuta_model.__file__, "t": [r.timing["optimise"] for r in runs],
                  "evaluations": [r.evaluations for r in runs], "alpha": [r.params.alpha for r in runs]}))
"""


def against_tree(tree: str, pairs: int, repeat: int, seed: int) -> int:
    """FOGWO without polish: another work tree's core against this one's, in alternating fresh processes."""
    import subprocess

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"old": os.path.abspath(tree), "new": here}
    t: dict[str, list[float]] = {"old": [], "new": []}
    same = True
    ref: dict[str, object] = {}
    load0 = os.getloadavg()[0]
    for rep in range(pairs):
        for k in (("old", "new") if rep % 2 == 0 else ("new", "old")):
            root = trees[k]
            env = dict(os.environ, PYTHONPATH=os.path.join(root, "src", "furuta_model"),
                       NUMBA_CACHE_DIR=os.path.join(root, ".numba_cache"), OPENBLAS_NUM_THREADS="1")
            r = json.loads(subprocess.run([sys.executable, "-c", _TURN, str(seed), str(repeat)], env=env, check=True,
                                          capture_output=True, text=True).stdout.strip().splitlines()[-1])
            if not r["file"].startswith(root):
                raise SystemExit(f"{k} tree {root}: imported {r['file']} instead")
            t[k] += r["t"]
            key = (tuple(r["evaluations"]), tuple(r["alpha"]))
            same = same and ref.setdefault("key", key) == key
    a, b = np.array(t["old"]), np.array(t["new"])
    print(f"without polish, optimise s, {trees['old']} (old) against {trees['new']} (new), {pairs} alternating "
          f"processes of {repeat} runs, load {load0:.2f} -> {os.getloadavg()[0]:.2f}: old median {np.median(a):.3f} "
          f"(min {a.min():.3f}), new median {np.median(b):.3f} (min {b.min():.3f}); new/old {np.median(b) / np.median(a):.3f}; "
          f"same evaluations and alpha: {same}")
    return 0


def random_truth(n: int, seed: int) -> int:
    from furuta_model import BOUNDS, FurutaParams
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import IdentificationConfig, identify

    rng = np.random.default_rng(seed)
    lo = np.array([BOUNDS[k][0] for k in BOUNDS])
    hi = np.array([BOUNDS[k][1] for k in BOUNDS])
    worst_a, worst_o, ok = 0.0, 0.0, 0
    for i in range(n):
        x = lo + (hi - lo) * rng.random(6)
        p = FurutaParams.from_array(x)
        exps = generate_paper_experiments(p, seed=i)
        r = identify(exps[:5], exps[5:], IdentificationConfig(seed=i))
        err = {k: 100 * (v / getattr(p, k) - 1) for k, v in r.params.as_dict().items()}
        err["alpha"] = r.params.alpha - p.alpha
        st = r.summary("test")
        oth = max(abs(v) for k, v in err.items() if k != "alpha")
        worst_a, worst_o = max(worst_a, abs(err["alpha"])), max(worst_o, oth)
        ok += abs(err["alpha"]) <= 0.005 and oth <= 2.0
        print(f"truth {np.round(x, 3).tolist()}: alpha error {err['alpha']:+.5f}, others max {oth:.3f} %, "
              f"test fit theta {st['theta_fit']:.2f} %, beta {st['beta_fit']:.2f} %, {r.elapsed_s:.1f} s", flush=True)
    print(f"{ok}/{n} within targets (alpha +-0.005, others 2 %); worst alpha error {worst_a:.5f}, "
          f"worst other {worst_o:.3f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
