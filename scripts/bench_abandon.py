"""What the exact early abandon saves on the paper run (docs/architecture.md, "The exact early abandon").

Runs the paper configuration (FOGWO without polish, ``--seed``) and records every generation's
population and the bound the optimizer had before it (``GWO.cost_bound``). Then:

* ``--potential``: each set of each generation re-run as serial chains that record the running cost
  every 32 samples; the fraction of the samples past the bound when a set stops on its sum over the
  experiments (in whole-set units, lanes compacted), on its own lane's sum, and when a vector of four
  of ``batch_cost``'s experiment-major layout stops only with all its lanes; and the work left on the
  busier of two cores with units of whole sets (vectors of four per block, compacted);
* always: ``_kernels.batch_cost_above`` against ``batch_cost`` on the recorded generations, CPU on one
  thread and wall time on all, alternating (``--rounds``).

Usage::

    ./run python scripts/bench_abandon.py [--potential] [--rounds 3] [--seed 0]
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numba as nb
import numpy as np

from furuta_model import PAPER_PARAMS, _kernels
from furuta_model._kernels import _RESYNC, _SMALL, _chain_start, _healthy, _lane_setup, _memory_len, _step


@nb.njit(fastmath=_kernels._FM)
def _running_cost(P, p, X0, e, u, n, yth, ybe, start, ts, memory, w_theta, w_beta, out):
    # _kernels._cost_one, recording the sum at the end of every 32-sample block (inf once diverged)
    m = _memory_len(memory, n)
    ok, q, cu, c0, w0, gl, d, kc, th, bt, bd = _lane_setup(P, p, X0, e, m, ts)
    if not ok:
        out[:] = np.inf
        return
    z, nz, c_d, c_g, c_k, dl, sb, cb = _chain_start(m, ts, gl, d, kc, bt, bd)
    acc = 0.0
    for k in range(n):
        th, w, bk, bt, dl, sb, cb = _step(k, u[k], z, q, nz, cu, c0, w0, c_d, c_g, c_k, ts, th, bt, dl, sb, cb)
        if k >= start:
            acc += w_theta * (yth[k] - th) ** 2 + w_beta * (ybe[k] - bk) ** 2
        if (k & (_RESYNC - 1)) == _RESYNC - 1 or not abs(dl) < _SMALL:
            if not _healthy(th, dl, acc):
                out[k // 32:] = np.inf
                return
            sb = math.sin(bt)
            cb = math.cos(bt)
        if (k & 31) == 31:
            out[k // 32] = acc
    out[(n - 1) // 32] = acc if _healthy(th, dl, acc) else np.inf


def record(seed: int) -> list:
    """The paper run's generations: (bound, the batch_cost arguments) of every swarm evaluation."""
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import IdentificationConfig, identify
    from furuta_model.optimize import _gwo

    gens: list = []  # [bound, the batch_cost arguments of the evaluation that follows the ask]
    run, ask = _kernels.batch_cost, _gwo.GWO.ask

    def batch_cost(*a):
        if gens and gens[-1][1] is None:
            gens[-1][1] = tuple(np.array(x, copy=True) if isinstance(x, np.ndarray) else x for x in a)
        run(*a)

    def asked(self):
        gens.append([self.cost_bound, None])
        return ask(self)

    _kernels.batch_cost, _gwo.GWO.ask = batch_cost, asked
    try:
        exps = generate_paper_experiments(PAPER_PARAMS, seed=0)
        r = identify(exps[:5], exps[5:], IdentificationConfig(seed=seed, polish=False,
                                                              optimizer_options={"early_abandon": False}))
    finally:
        _kernels.batch_cost, _gwo.GWO.ask = run, ask
    out = [(b, a) for b, a in gens if a is not None]
    print(f"recorded {len(out)} generations of seed {seed} (evaluations {r.evaluations}, alpha {r.params.alpha:.7f})")
    return out


def potential(gens: list) -> None:
    tot = per_set = per_lane = vec_lane = 0.0
    work_max = work_mean = full = 0.0
    for bound, a in gens:
        P, U, lengths, X0, Yth, Ybe, start, ts, memory, wt, wb, _ = a
        n_p, n_e = P.shape[0], U.shape[0]
        nbk = (int(lengths.max()) + 31) // 32
        C = np.zeros((n_p, n_e, nbk))
        for p in range(n_p):
            for e in range(n_e):
                _running_cost(P, p, X0, e, U[e], lengths[e], Yth[e], Ybe[e], start[e], ts, memory, wt, wb, C[p, e])

        def run_len(cond):  # blocks a set or lane runs: up to and including the block where cond first holds
            return np.where(cond.any(axis=-1), cond.argmax(axis=-1) + 1, nbk)

        rs = run_len(C.sum(axis=1) * (1 - 1e-14) >= bound)  # (n_p,)
        rl = run_len(C >= bound)                            # (n_p, n_e)
        tot += n_p * n_e * nbk
        per_set += n_e * (nbk - rs).sum()
        per_lane += (nbk - rl).sum()
        q = rl.T.ravel()  # batch_cost's order: pair e * n_p + p; a vector runs as long as its longest lane
        q = np.concatenate([q, np.zeros((-q.size) % 4, dtype=q.dtype)])
        vec_lane += 4 * (nbk - q.reshape(-1, 4).max(axis=1)).sum()
        halves = (np.arange(n_p) < (n_p + 1) // 2)
        w = [sum(math.ceil(n_e * int((rs[h] > b).sum()) / 4) for b in range(nbk)) for h in (halves, ~halves)]
        work_max += max(w)
        work_mean += sum(w) / 2
        full += math.ceil(n_p * n_e / 4) / 2 * nbk
    print(f"samples past the bound: {per_set / tot:.3f} on a set's sum over its experiments; {per_lane / tot:.3f} "
          f"on a lane's own sum; {vec_lane / tot:.3f} on a lane's own sum in batch_cost's vectors of four")
    print(f"work left with 2 units of whole sets, compacted (vectors of four per block): {work_max / full:.3f} on the "
          f"busier core, {work_mean / full:.3f} on average")


def timing(gens: list, rounds: int) -> None:
    nt = nb.get_num_threads()
    res = {}
    for threads in (1, nt):
        nb.set_num_threads(threads)
        t = {"full": [0.0, 0.0], "above": [0.0, 0.0]}
        for r in range(rounds + 1):
            for bound, a in gens:
                out = np.empty_like(a[-1])
                for k in (("full", "above") if r % 2 == 0 else ("above", "full")):
                    c0, w0 = time.process_time(), time.perf_counter()
                    if k == "full":
                        _kernels.batch_cost(*a[:-1], out)
                    else:
                        _kernels.batch_cost_above(*a[:-1], bound, out)
                    if r:  # round 0: compile / warm up
                        t[k][0] += time.process_time() - c0
                        t[k][1] += time.perf_counter() - w0
        res[threads] = t
    nb.set_num_threads(nt)
    for threads, t in res.items():
        g = rounds * len(gens)
        print(f"{threads} thread(s): batch_cost_above against batch_cost over the {len(gens)} generations, {rounds} "
              f"rounds alternating: CPU {t['above'][0] / t['full'][0]:.3f} ({1e3 * t['above'][0] / g:.2f} against "
              f"{1e3 * t['full'][0] / g:.2f} ms a generation), wall {t['above'][1] / t['full'][1]:.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--potential", action="store_true", help="also the fractions of samples an abandon skips")
    args = ap.parse_args(argv)
    gens = record(args.seed)
    load0 = os.getloadavg()[0]
    if args.potential:
        potential(gens)
    timing(gens, args.rounds)
    print(f"load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
