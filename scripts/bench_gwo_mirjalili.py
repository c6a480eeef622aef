#!/usr/bin/env python3
"""GWO and FOGWO against Mirjalili et al. 2014, Table 4 (30-D, 30 wolves, 500 iterations, 30 runs).

Prints mean and std of the final best cost over the runs for F1 (sphere), F5 (Rosenbrock) and F7
(noisy quartic), next to the published GWO figures, and the log10 ratio to them. ``--ridge`` adds
the 6-D ridge study: a rotated ill-conditioned quadratic shifted away from the origin, at the
paper's budget (25 wolves x 60 iterations) over 10 seeds, for GWO, FOGWO (default) and FOGWO
(literal).

Usage::

    ./run python scripts/bench_gwo_mirjalili.py [--runs 30] [--iterations 500] [--ridge] [--furuta]
        [--no-table4] [--methods gwo fogwo ...]

Seeds are 0 .. runs-1 (run i uses rng=i and, for F7, noise seed 1000 + i), so the output is
reproducible; the timings are not (shared machine).
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from furuta_model.optimize import minimize
from furuta_model.optimize.benchmarks import (
    MIRJALILI_TABLE4, NoisyQuartic, RotatedQuadratic, ShiftedSphere, rosenbrock, sphere,
)

#: label -> (method, options). "gwo-refcode" uses the leader update of Mirjalili's MATLAB code
#: (no demotion), only to show where Table 4's F1 figure comes from; "gwo-normalized" runs GWO in
#: the same [0, 1] coordinates as default FOGWO, to separate the memory from the coordinate frame.
VARIANTS: dict[str, tuple[str, dict]] = {
    "gwo": ("gwo", {}),
    "gwo-refcode": ("gwo", {"leader_rule": "reference-code"}),
    "gwo-normalized": ("gwo", {"normalize": True}),
    "fogwo": ("fogwo", {}),
    "fogwo-literal": ("fogwo-literal", {}),
}
METHODS = tuple(VARIANTS)


def run(label: str, fun, bounds, population: int, iterations: int, seed: int):
    method, opts = VARIANTS[label]
    return minimize(fun, bounds, method=method, population=population, iterations=iterations,
                    rng=seed, **opts)


def table4(runs: int, iterations: int, population: int, dim: int, methods: tuple[str, ...]) -> None:
    print(f"Mirjalili et al. 2014 Table 4: {dim}-D, {population} wolves, {iterations} iterations, "
          f"{runs} runs (final best cost)")
    print(f"{'fn':<4}{'method':<15}{'mean':>12}{'std':>12}{'median':>12}{'paper mean':>12}"
          f"{'log10 ratio':>13}{'s/run':>8}")
    funs = {"F1": lambda i: sphere, "F5": lambda i: rosenbrock, "F7": lambda i: NoisyQuartic(1000 + i)}
    for name, make in funs.items():
        ref = MIRJALILI_TABLE4[name]
        lo, hi = ref["bounds"]  # type: ignore[misc]
        for m in methods:
            t0 = time.perf_counter()
            best = np.array([
                run(m, make(i), [(lo, hi)] * dim, population, iterations, i).fun
                for i in range(runs)
            ])
            dt = (time.perf_counter() - t0) / runs
            ratio = math.log10(best.mean() / float(ref["mean"])) if best.mean() > 0 else -math.inf
            print(f"{name:<4}{m:<15}{best.mean():>12.3e}{best.std():>12.3e}{np.median(best):>12.3e}"
                  f"{float(ref['mean']):>12.3e}{ratio:>13.2f}{dt:>8.3f}")


def ridge(seeds: int, population: int, iterations: int, methods: tuple[str, ...]) -> None:
    d = 6
    bounds = [(-10.0, 10.0)] * d
    # Minimiser away from the origin and off the box centre, curvature ratio 1e4 (a narrow ridge).
    center = (6.0, -4.0, 7.5, 3.0, -6.5, 5.0)
    fun = RotatedQuadratic(center=center, condition=1e4, seed=0)
    print(f"\n6-D ridge: rotated quadratic, condition 1e4, minimiser {center}, bounds [-10, 10]^6, "
          f"{population} wolves x {iterations} iterations, {seeds} seeds (final best cost; "
          "iterations to converge = first within 1 % of the final best)")
    print(f"{'method':<15}{'median':>12}{'mean':>12}{'min':>12}{'max':>12}{'|x-c| med':>11}"
          f"{'it-to-conv':>12}")
    for m in methods:
        rs = [run(m, fun, bounds, population, iterations, s) for s in range(seeds)]
        f = np.array([r.fun for r in rs])
        err = np.array([np.linalg.norm(r.x - np.asarray(center)) for r in rs])
        itc = np.array([r.iterations_to_converge for r in rs])
        print(f"{m:<15}{np.median(f):>12.3e}{f.mean():>12.3e}{f.min():>12.3e}{f.max():>12.3e}"
              f"{np.median(err):>11.3f}{np.median(itc):>8.0f} ±{itc.std():>3.0f}")
    # The same with the minimiser at the origin: literal FOGWO only looks good there.
    fun0 = RotatedQuadratic(center=(0.0,) * d, condition=1e4, seed=0)
    print("same ridge with the minimiser at the origin (where the literal form's contraction points):")
    for m in methods:
        f = np.array([run(m, fun0, bounds, population, iterations, s).fun for s in range(seeds)])
        print(f"{m:<15}{np.median(f):>12.3e}{f.mean():>12.3e}{f.min():>12.3e}{f.max():>12.3e}")
    shifted = ShiftedSphere(center)
    print("shifted sphere (minimiser as above), same budget:")
    for m in methods:
        f = np.array([run(m, shifted, bounds, population, iterations, s).fun for s in range(seeds)])
        print(f"{m:<15}{np.median(f):>12.3e}{f.mean():>12.3e}{f.min():>12.3e}{f.max():>12.3e}")


class FurutaCost:
    """Eq. 13 summed over the training experiments (picklable; one batched kernel call)."""

    def __init__(self, exps, memory: int = 50) -> None:
        self.u = [e.u for e in exps]
        self.th = [e.theta for e in exps]
        self.be = [e.beta for e in exps]
        self.x0 = np.array([e.x0 for e in exps])
        self.ts = exps[0].ts
        self.memory = memory

    def __call__(self, P):
        from furuta_model import batch_cost

        return batch_cost(P, self.u, self.th, self.be, ts=self.ts, memory=self.memory, x0=self.x0,
                          start=250).sum(axis=1)


def furuta(seeds: int, population: int, iterations: int, methods: tuple[str, ...]) -> None:
    from furuta_model import PAPER_PARAMS
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.params import bounds_array

    exps = generate_paper_experiments(PAPER_PARAMS, seed=0)[:5]
    fun = FurutaCost(exps)
    bounds = bounds_array(None)
    truth = PAPER_PARAMS.to_array()
    fun(truth[None])  # JIT warm-up
    j_true = float(fun(truth[None])[0])
    print(f"\nFuruta cost (Eq. 13, 5 generated training experiments x {exps[0].n} samples, M = 50, "
          f"quantised, paper parameters; J(truth) = {j_true:.4g}), {population} wolves x "
          f"{iterations} iterations, {seeds} seeds, no polish")
    print(f"{'method':<15}{'median J':>12}{'min J':>12}{'max J':>12}{'max|rel err| med':>18}"
          f"{'it-to-conv':>12}{'s/run':>8}")
    for m in methods:
        t0 = time.perf_counter()
        rs = [run(m, fun, bounds, population, iterations, s) for s in range(seeds)]
        dt = (time.perf_counter() - t0) / seeds
        f = np.array([r.fun for r in rs])
        rel = np.array([np.max(np.abs(r.x / truth - 1.0)) for r in rs])
        itc = np.array([r.iterations_to_converge for r in rs])
        print(f"{m:<15}{np.median(f):>12.4g}{f.min():>12.4g}{f.max():>12.4g}{np.median(rel):>18.3f}"
              f"{np.median(itc):>8.0f} ±{itc.std():>3.0f}{dt:>8.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--iterations", type=int, default=500)
    p.add_argument("--population", type=int, default=30)
    p.add_argument("--dim", type=int, default=30)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--ridge", action="store_true", help="also run the 6-D ridge study")
    p.add_argument("--ridge-seeds", type=int, default=10)
    p.add_argument("--furuta", action="store_true",
                   help="also run the Furuta identification cost at the paper's budget")
    p.add_argument("--furuta-seeds", type=int, default=5)
    p.add_argument("--no-table4", action="store_true", help="skip the Table 4 comparison")
    a = p.parse_args(argv)
    if not a.no_table4:
        table4(a.runs, a.iterations, a.population, a.dim, tuple(a.methods))
    if a.ridge:
        ridge(a.ridge_seeds, 25, 60, tuple(a.methods))
    if a.furuta:
        furuta(a.furuta_seeds, 25, 60, tuple(a.methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
