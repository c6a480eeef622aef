#!/usr/bin/env python3
"""Speed of the core model (issue: the workspace and the core model). Prints the figures the README quotes.

* one batched evaluation of 25 parameter sets x 5 experiments x 15,000 samples (M = 50), cost included,
  beside the serial layout it replaced (one chain per (set, experiment) pair) in the same process;
* a single 15,000-sample simulation;
* JIT: compile time in a fresh process with an empty cache, then in a second process (on-disk cache).

With ``--against OLD/_kernels.py`` it instead compares that kernel file (e.g. of a worktree of an older
commit) with the tree's, interleaved in one process so that both see the same load: the batched call
(wall), one unit on one thread at M = 50 and M = 1 (CPU per lane and sample), three units that mix
experiments as the batch's do; medians, 10th percentiles, the median of the new/old ratios, and
whether the costs are equal. The VM's speed drifts within the hour: this is the figure to compare.

With ``--parts`` it instead splits one evaluation's CPU time (one thread, the batch's four units, min of
15) into its parts, on the benchmark's records and on the identification's own (the paper's five
generated experiments, a mid-run population): the input fill, the servo passes, the pendulum passes
alone, the resync/divergence checks alone, and all of it.

Run: ./run bench [--against /tmp/old/src/furuta_model/furuta_model/_kernels.py [--rounds 30]] [--parts]
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def _timeit(fn, repeat: int) -> tuple[float, float]:
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts = np.array(ts) * 1e3
    return float(np.median(ts)), float(np.percentile(ts, 10))


def run_unit(K, P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, q0, n_real, n_p, L, res):
    """``K._batch_unit`` on pairs q0 .. q0+n_real-1 (experiment-major, as ``batch_cost`` lays them out),
    for a kernel module of either signature (since the early abandon: the pairs' order and a bound)."""
    if hasattr(K, "batch_cost_above"):
        order = np.arange(P.shape[0] * U.shape[0], dtype=np.int64)
        K._batch_unit(P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, order, q0, n_real, n_p, L,
                      np.inf, res)
    else:
        K._batch_unit(P, X0, U, lengths, Yth, Ybe, start, ts, memory, w_theta, w_beta, q0, n_real, n_p, L, res)


def _per_lane_figures(_kernels, P, U, Yth, Ybe) -> None:
    """What bounds the lane kernel: CPU time of one unit of work (32 lanes, the batch's unit; here all
    of one experiment; one thread) per set and sample at M = 50 and M = 1 (servo memory off), at 16
    and 64 lanes too, and the clock an FMA chain sees."""
    import numba as nb

    @nb.njit(fastmath={"contract"})
    def chain(n, a, b):  # n dependent FMAs: 4 cycles each on this core
        x = 1.0
        for _ in range(n):
            x = x * a + b
        return x

    chain(10, 0.5, 0.25)
    n = U.shape[1]
    rng = np.random.default_rng(1)
    Pb = P[:1] * (1 + 0.05 * rng.standard_normal((64, 6)))
    X0 = np.zeros((64, 1, 4))
    res = np.empty(64)
    lengths = np.array([n])
    start = np.array([250])

    def cpu_min(fn, repeat):
        best = np.inf
        for _ in range(repeat):
            c0 = time.process_time()
            fn()
            best = min(best, time.process_time() - c0)
        return best

    ghz = 4e7 / cpu_min(lambda: chain(10_000_000, 0.999999, 1e-7), 10) / 1e9
    figs = []
    for lanes, m in ((32, 50), (32, 1), (16, 50), (64, 50)):
        def unit():
            run_unit(_kernels, Pb, X0, U[:1], lengths, Yth[:1], Ybe[:1], start, 0.002, m, 1.0, 3.0, 0, lanes, lanes,
                     lanes, res)
        unit()
        figs.append(f"{lanes} sets M={m} {cpu_min(unit, 15) * 1e9 / (lanes * n):.1f}")
    print(f"  one unit (one thread), CPU ns per set and sample: {'; '.join(figs)}; "
          f"clock from a dependent FMA chain {ghz:.2f} GHz")


def load_kernels(path: str):
    """Another tree's kernel module (its ``_kernels.py``), loaded beside the tree's.

    Loaded from a copy named after its content hash, as a module of that name: numba's on-disk cache
    keys entries by file path and pickles the module name, so the copy's entries never meet the
    entries of the original file (compiled as ``furuta_model._kernels`` by its own tree)."""
    import hashlib
    import importlib.util
    import shutil

    with open(path, "rb") as fh:
        name = "furuta_against_" + hashlib.sha256(fh.read()).hexdigest()[:12]
    copy = os.path.join(tempfile.gettempdir(), name, "_kernels.py")
    if not os.path.exists(copy):
        os.makedirs(os.path.dirname(copy), exist_ok=True)
        shutil.copy2(path, copy)
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, copy)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def bench_inputs():
    """The benchmark's batch: 25 parameter sets 5 % around the paper's on 5 two-tone 30 s records.

    Returns the generator (for later draws), n, n_exp, n_set, the inputs, the sets and the packed
    arrays the kernel takes (U, lengths, Yth, Ybe, X0, start).
    """
    from furuta_model import PAPER_PARAMS, simulate
    from furuta_model.hybrid import _pack_inputs, _pack_x0

    rng = np.random.default_rng(0)
    n, n_exp, n_set = 15_000, 5, 25
    t = np.arange(n) * 0.002
    us = [0.4 * np.sin(2 * np.pi * rng.uniform(0.3, 2) * t) + 0.2 * np.sin(2 * np.pi * rng.uniform(2, 5) * t) for _ in range(n_exp)]
    truth = [simulate(PAPER_PARAMS, u) for u in us]
    P = PAPER_PARAMS.to_array() * (1 + 0.05 * rng.standard_normal((n_set, 6)))
    U, lengths = _pack_inputs(us)
    Yth = np.stack([tr.theta for tr in truth])
    Ybe = np.stack([tr.beta for tr in truth])
    X0 = _pack_x0(None, n_set, n_exp)
    start = np.full(n_exp, 250, dtype=np.int64)
    return rng, n, n_exp, n_set, us, P, U, lengths, Yth, Ybe, X0, start


def against(path: str, rounds: int) -> int:
    """Old kernel file against the tree's, interleaved in one process (see the module docstring)."""
    from furuta_model import _kernels as new

    old = load_kernels(path)
    rng, n, n_exp, n_set, us, P, U, lengths, Yth, Ybe, X0, start = bench_inputs()
    Pb = P[:1] * (1 + 0.05 * rng.standard_normal((32, 6)))
    X0b = np.zeros((32, 1, 4))
    res = np.empty(32)
    outs = {}

    def batched(K):
        out = np.empty((n_set, n_exp))
        K.batch_cost(P, U, lengths, X0, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, out)
        outs[K is new] = out

    def unit(K, m):  # 32 sets on experiment 0
        run_unit(K, Pb, X0b, U[:1], lengths[:1], Yth[:1], Ybe[:1], start[:1], 0.002, m, 1.0, 3.0, 0, 32, 32, 32, res)

    def mixed(K):  # the batch's first three units, each over two experiments
        for c in range(3):
            run_unit(K, P, X0, U, lengths, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, 32 * c, 32, n_set, 32, res)

    cases = (("batched call, wall ms", lambda K: batched(K), time.perf_counter, 1e3),
             ("one unit M=50, CPU ns a lane and sample", lambda K: unit(K, 50), time.process_time, 1e9 / (32 * n)),
             ("one unit M=1, CPU ns a lane and sample", lambda K: unit(K, 1), time.process_time, 1e9 / (32 * n)),
             ("mixed units M=50, CPU ns a lane and sample", mixed, time.process_time, 1e9 / (3 * 32 * n)))
    for K in (old, new):
        for _, fn, _, _ in cases:
            fn(K)
    rec = {(c[0], K is new): [] for c in cases for K in (old, new)}
    load0 = os.getloadavg()[0]
    for r in range(rounds):
        for K in ((old, new) if r % 2 == 0 else (new, old)):
            for label, fn, clock, scale in cases:
                t0 = clock()
                fn(K)
                rec[(label, K is new)].append(scale * (clock() - t0))
    print(f"{path} (old) against the tree's kernels (new), {rounds} rounds interleaved, load {load0:.2f} -> "
          f"{os.getloadavg()[0]:.2f}; same batched costs: {np.array_equal(outs[True], outs[False])}")
    for label, *_ in cases:
        a, b = np.array(rec[(label, False)]), np.array(rec[(label, True)])
        print(f"  {label}: old median {np.median(a):.2f} (p10 {np.percentile(a, 10):.2f}), new median {np.median(b):.2f} "
              f"(p10 {np.percentile(b, 10):.2f}); new/old, median of the rounds' ratios {np.median(b / a):.3f}")
    return 0


def parts() -> int:
    """CPU time of one evaluation's parts, one thread (see the module docstring)."""
    import numba as nb

    from furuta_model import PAPER_PARAMS
    from furuta_model import _kernels as K
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.initial_state import pre_sample_states
    from furuta_model.structure import PaperStructure, PreparedData

    @nb.njit(fastmath=K._FM)
    def run(P, X0, U, lengths, Yth, Ybe, start, ts, memory, q0, n_real, n_p, L, what):
        # _batch_unit's block loop with its parts switched on by the bits of `what`
        order = np.arange(n_p * U.shape[0])
        nz, kmax = K._unit_memory(lengths, memory, order, q0, n_real, n_p)
        Z, Q = np.zeros((nz + K.T_SERVO + 1, L)), np.zeros((nz + K.T_SERVO + 1, L))
        CU, C0, S = np.zeros(L), np.zeros(L), np.empty((K._NF, L))
        E, UB = np.zeros((3 * K.BLOCK + 2, L)), np.zeros((K.BLOCK, L))
        LE, NL, SL = np.empty(L, dtype=np.int64), np.empty(L, dtype=np.int64), np.empty(L, dtype=np.int64)
        K._lanes_setup(P, X0, lengths, start, ts, memory, order, q0, n_real, n_p, L, LE, NL, SL, Z, Q, CU, C0, S)
        k0 = 0
        while k0 < kmax:
            nb_ = min(k0 + K.BLOCK, kmax) - k0
            if what & 1:
                K._fill_block(U, Yth, Ybe, lengths, start, LE, 0, L, k0, nb_, UB, E)
            if what & 2:
                K._servo_block(Z, Q, nz, CU, C0, UB, nb_, E, 0, L)
            if what & 4:
                K._pendulum_block(S, E, Z, Q, CU, C0, 0, L, k0, nb_, ts)
            for j in range(nb_ if what & 24 else 0):
                if what & 8:
                    l = 0
                    while l + 8 <= L:
                        K._pendulum_pass8(S, E, l, j, k0 + j > 0, ts)
                        l += 8
                if what & 16 and ((k0 + j) & (K._RESYNC - 1)) == K._RESYNC - 1:
                    K._check_lanes(S, E, Z, Q, CU, C0, 0, L, True)
            k0 += nb_
        return S[K._F_ACC, 0]

    _, n, n_exp, n_set, _, P, U, lengths, Yth, Ybe, X0, start = bench_inputs()
    exps = generate_paper_experiments(PAPER_PARAMS, seed=0)
    d = PreparedData.from_experiments(exps[:5])
    b = PaperStructure().bounds
    Pi = PAPER_PARAMS.to_array() + 0.05 * (b[:, 1] - b[:, 0]) * np.random.default_rng(3).standard_normal((25, 6))
    Pi = np.clip(Pi, b[:, 0], b[:, 1])
    X0i = pre_sample_states(Pi, d.x0_batch(25), d.U[:, 0], d.ts)
    records = {"benchmark's records": (P, X0, U, lengths, Yth, Ybe, start),
               "the identification's records": (Pi, X0i, d.U, d.lengths, d.Yth, d.Ybe, d.start)}
    load0 = os.getloadavg()[0]
    for name, (Pr, X0r, Ur, lr, Ytr, Ybr, sr) in records.items():
        n_q = Pr.shape[0] * Ur.shape[0]
        figs = []
        for what, label in ((1, "fill"), (3, "fill+servo"), (5, "fill+pendulum blocks"), (8, "pendulum passes alone"),
                            (16, "checks alone"), (7, "all")):
            def f():
                for q0 in range(0, n_q, K.LANES):
                    nr = min(K.LANES, n_q - q0)
                    run(Pr, X0r, Ur, lr, Ytr, Ybr, sr, 0.002, 50, q0, nr, Pr.shape[0], (nr + 3) // 4 * 4, what)
            f()
            best = np.inf
            for _ in range(15):
                c0 = time.process_time()
                f()
                best = min(best, time.process_time() - c0)
            figs.append(f"{label} {best * 1e3:.2f}")
        print(f"{name}: CPU ms of one evaluation on one thread: {'; '.join(figs)}")
    print(f"load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", metavar="KERNELS_PY", default=None,
                    help="compare this _kernels.py (another tree's) with the tree's, interleaved in one process")
    ap.add_argument("--rounds", type=int, default=30, help="interleaved rounds of --against")
    ap.add_argument("--parts", action="store_true", help="split one evaluation's CPU time into its parts")
    args = ap.parse_args(argv)
    if args.against:
        return against(args.against, args.rounds)
    if args.parts:
        return parts()
    from furuta_model import PAPER_PARAMS, batch_cost, simulate
    from furuta_model import _kernels

    # the optimizer's hot call: pre-packed arrays straight into the fused kernel
    rng, n, n_exp, n_set, us, P, U, lengths, Yth, Ybe, X0, start = bench_inputs()
    out = np.empty((n_set, n_exp))

    def batched() -> None:
        _kernels.batch_cost(P, U, lengths, X0, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, out)

    out_serial = np.empty_like(out)

    def serial() -> None:
        _kernels.batch_cost_serial(P, U, lengths, X0, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, out_serial)

    batched()
    serial()
    load0 = os.getloadavg()[0]
    # interleaved, so that both see the same load
    t_new, t_old, c_new, c_old = [], [], [], []
    for _ in range(40):
        for fn, tw, tc in ((batched, t_new, c_new), (serial, t_old, c_old)):
            c0 = time.process_time()
            tw.append(_timeit(fn, 1)[0])
            tc.append(1e3 * (time.process_time() - c0))
    med, p10 = float(np.median(t_new)), float(np.percentile(t_new, 10))
    print(f"batched cost, {n_set} sets x {n_exp} experiments x {n} samples, M=50: median {med:.1f} ms (p10 {p10:.1f} ms)  "
          f"[target <= 6 ms]  load {load0:.2f}")
    print(f"  CPU time of one evaluation, all threads: median {np.median(c_new):.1f} ms (p10 {np.percentile(c_new, 10):.1f} ms); "
          f"on {os.cpu_count()} idle cores the wall time would be about {np.percentile(c_new, 10) / (os.cpu_count() or 1):.1f} ms")
    print(f"  the serial layout (one chain per pair, batch_cost_serial) in the same run: median {np.median(t_old):.1f} ms "
          f"(p10 {np.percentile(t_old, 10):.1f} ms, CPU {np.median(c_old):.1f} ms), {np.median(t_old) / med:.1f}x slower; "
          f"same costs to {np.max(np.abs(out / out_serial - 1)):.0e} relative")
    _per_lane_figures(_kernels, P, U, Yth, Ybe)
    med_w, _ = _timeit(lambda: batch_cost(P, us, list(Yth), list(Ybe)), 10)
    print(f"  same through the public batch_cost() with argument checks and packing: median {med_w:.1f} ms")
    u = us[0]
    simulate(PAPER_PARAMS, u)
    med, p10 = _timeit(lambda: simulate(PAPER_PARAMS, u), 200)
    print(f"single simulate(), {n} samples, M=50: median {med:.3f} ms (p10 {p10:.3f} ms)  [target <= 0.5 ms]")

    code = ("import time; t=time.perf_counter(); import numpy as np; from furuta_model import simulate, PAPER_PARAMS, batch_cost; "
            "u=np.ones(100); simulate(PAPER_PARAMS,u); batch_cost([PAPER_PARAMS.to_array()],[u],[u],[u],start=0); "
            "print(time.perf_counter()-t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        first = float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout)
        second = float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout)
    print(f"JIT: import + first calls with an empty cache {first:.2f} s; second process (on-disk cache) {second:.2f} s")
    print(f"machine: {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} (figures are noisy when the machine is busy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
