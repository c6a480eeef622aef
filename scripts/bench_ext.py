"""Old against new, interleaved in one process: the serial kernels over the one GL step (the paper's
``_kernels.batch_cost_serial`` and ``simulate_into``) and the augmented kernels of an effect structure
(``_kernels_ext.batch_cost_ext``, ``simulate_ext_into``), which ``scripts/benchmark.py --against`` (the
batched layout only) does not time.

Run: ./run python scripts/bench_ext.py --against /tmp/old/src/furuta_model/furuta_model [--rounds 20]

The old tree's ``_kernels.py`` and ``_kernels_ext.py`` are loaded from copies named by their content
hash (as ``scripts/benchmark.py`` does), the latter importing the former, so numba's cache keeps them
apart from the tree's. Prints the load average before and after, medians and the median of the rounds'
new/old ratios, and whether old and new give the same numbers.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from benchmark import bench_inputs, load_kernels  # noqa: E402

EFFECTS = {"arm_coulomb_friction": 0.05, "pendulum_coulomb_friction": 0.2, "input_delay": 0.0043,
           "pendulum_reaction_on_arm": 0.3, "centrifugal_term": 0.5}


def load_ext(old_dir: str):
    """The old tree's ``_kernels_ext.py``, importing the old ``_kernels.py`` (both from hashed copies)."""
    k = load_kernels(os.path.join(old_dir, "_kernels.py"))
    src = open(os.path.join(old_dir, "_kernels_ext.py")).read().replace("from ._kernels import",
                                                                       f"from {k.__name__} import")
    name = "furuta_against_ext_" + hashlib.sha256(src.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), name, "_kernels_ext.py")
    if not os.path.exists(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as fh:
            fh.write(src)
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return k, sys.modules[name]


def main(argv: list[str] | None = None) -> int:
    from furuta_model import _kernels as new_k
    from furuta_model import _kernels_ext as new_x
    from furuta_model.effects import EffectStructure

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, metavar="OLD_PACKAGE_DIR")
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args(argv)
    old_k, old_x = load_ext(args.against)
    rng, n, n_exp, n_set, us, P, U, lengths, Yth, Ybe, X0, start = bench_inputs()
    s = EffectStructure(list(EFFECTS))
    Pe = np.ascontiguousarray(s.expand(np.c_[P, np.tile(list(EFFECTS.values()), (n_set, 1))]))
    outs: dict[tuple[str, bool], np.ndarray] = {}

    def serial(K, X):
        out = np.empty((n_set, n_exp))
        K.batch_cost_serial(P, U, lengths, X0, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, out)
        outs[("serial", K is new_k)] = out

    def sim(K, X):
        th, om, be, bd = (np.empty(n) for _ in range(4))
        K.simulate_into(*P[0], us[0], n, 0.002, 50, 0.0, 0.0, 0.0, 0.0, th, om, be, bd)
        outs[("simulate", K is new_k)] = th

    def ext(K, X):
        out = np.empty((n_set, n_exp))
        X.batch_cost_ext(Pe, U, lengths, X0, Yth, Ybe, start, 0.002, 50, 1.0, 3.0, out)
        outs[("ext", K is new_k)] = out

    def ext_sim(K, X):
        th, om, be, bd = (np.empty(n) for _ in range(4))
        X.simulate_ext_into(Pe[0], us[0], n, 0.002, 50, 0.0, 0.0, 0.0, 0.0, th, om, be, bd)
        outs[("ext_sim", K is new_k)] = th

    cases = (("paper serial batch_cost_serial (25 x 5 x 15000), wall ms", serial, time.perf_counter, 1e3),
             ("paper simulate_into (15000 samples), CPU ms", sim, time.process_time, 1e3),
             (f"effect structure batch_cost_ext ({len(EFFECTS)} effects, 25 x 5), wall ms", ext, time.perf_counter, 1e3),
             ("effect structure simulate_ext_into (15000), CPU ms", ext_sim, time.process_time, 1e3))
    pairs = ((old_k, old_x), (new_k, new_x))
    for K, X in pairs:
        for _, fn, _, _ in cases:
            fn(K, X)
    rec: dict[tuple[str, bool], list[float]] = {(c[0], new): [] for c in cases for new in (False, True)}
    load0 = os.getloadavg()[0]
    for r in range(args.rounds):
        for K, X in (pairs if r % 2 == 0 else pairs[::-1]):
            for label, fn, clock, scale in cases:
                t0 = clock()
                fn(K, X)
                rec[(label, K is new_k)].append(scale * (clock() - t0))
    same = {k: bool(np.array_equal(outs[(k, False)], outs[(k, True)])) for k in ("serial", "simulate", "ext", "ext_sim")}
    print(f"{args.against} (old) against the tree (new), {args.rounds} rounds interleaved, load {load0:.2f} -> "
          f"{os.getloadavg()[0]:.2f}; same numbers: {same}")
    for label, *_ in cases:
        a, b = np.array(rec[(label, False)]), np.array(rec[(label, True)])
        print(f"  {label}: old median {np.median(a):.3f}, new median {np.median(b):.3f}; new/old, median of the "
              f"rounds' ratios {np.median(b / a):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
