"""Benchmark of the discrepancy workflow on planted-truth data (issue 5's Proof and targets).

::

    ./run python scripts/bench_discover.py [--experiments 6] [--duration 15] [--clean-seeds 10]
                                           [--seed 0] [--skip-speed] [--only ID,ID]
                                           [--start rest|input|moving|mixed] [--clean-only]
                                           [--fit-method lm|trf]

Prints, for every effect of the library planted alone at a random magnitude (seeded) on random true
base parameters, which effects the workflow named, the held-out fit of the base model, of the final
model and of the true model; then the same for clean data over several seeds (false names); then
two-effect cases; then the speed targets: augmented vs base identification cost and one full run on
8 experiments of 30 s. Numbers depend on the machine's load. ``--start`` chooses how every record
begins (``discrepancy.planted_experiments``: at rest after a 0 V lead-in, a voltage at k = 0,
cut mid-motion, or a mix); the workflow is not told which. ``--fit-method trf`` runs the workflow's
free-run fit (``discrepancy.fit_structure``) with the one fitter's trf instead of its default
Levenberg-Marquardt (the comparison in docs/discrepancy.md); the run's user CPU time is printed last.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from furuta_model import PAPER_PARAMS, FurutaParams
from furuta_model.discrepancy import (EFFECTS, PLANT_RANGES, _Data, _fits, _restate, discover,
                                      draw_magnitude, planted_experiments)
from furuta_model.initial_state import needs_estimate
from furuta_model.effects import EffectStructure


SPREAD = 0.15
NOISE = 0.0
START = "rest"


def random_params(rng: np.random.Generator) -> FurutaParams:
    """Random true base parameters around the paper's (+-SPREAD, alpha in [0.85, 0.97])."""
    p = PAPER_PARAMS.to_array() * rng.uniform(1 - SPREAD, 1 + SPREAD, 6)
    p[0] = rng.uniform(0.85, 0.97)
    return FurutaParams.from_array(p)


def true_fit(base: FurutaParams, effects: dict[str, float], test, memory: int = 50) -> dict[str, float]:
    """Held-out fit of the true model; records that do not start at rest get their first-sample states
    estimated under it (as the workflow does under its own models), else the gap would be the states'."""
    s = EffectStructure(list(effects))
    x = s.initial_guess(base.to_array(), effects)
    if needs_estimate(test):
        test = _restate(s, x, test, memory, 0.5, 1.0, 3.0)
    return _fits(s, x, _Data.pack(test, memory, 0.5, 1.0, 3.0))


def one(base: FurutaParams, effects: dict[str, float], n: int, dur: float, seed: int, n_test: int = 2):
    ex = planted_experiments(base, effects, n_experiments=n, duration=dur, seed=seed, noise_std=NOISE,
                             start=START)
    tr, te = ex[:-n_test], ex[-n_test:]
    t = time.perf_counter()
    r = discover(tr, te, seed=seed)
    el = time.perf_counter() - t
    tf = true_fit(base, effects, te)
    return r, tf, el


def row(label: str, planted: str, r, tf, el: float) -> str:
    b, f = r.base.test, r.final.test
    gap = (tf["theta_fit"] - b["theta_fit"]) + (tf["beta_fit"] - b["beta_fit"])
    named = ",".join(r.named_effects) or "-"
    right = set(r.named_effects) == set(planted.split(",") if planted != "-" else [])
    # the target covers effects that move the held-out fit by >= 0.5 points (true vs base model)
    ok = "OK " if right else ("n/a" if planted != "-" and gap < 0.5 and not r.named_effects else "BAD")
    return (f"{ok} {label:<28} named={named:<44} base θ/β {b['theta_fit']:6.2f}/{b['beta_fit']:6.2f}  "
            f"final {f['theta_fit']:6.2f}/{f['beta_fit']:6.2f}  true {tf['theta_fit']:6.2f}/{tf['beta_fit']:6.2f}  "
            f"gap(true-base, θ+β) {gap:6.2f}  unexplained={len(r.unexplained)}  {el:5.1f} s")


def _timed(f) -> float:
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def _use_fit_method(method: str) -> None:
    """Every ``fit_structure`` call of the discovery loop with ``method`` (a benchmark switch: the
    workflow itself always uses the default)."""
    from furuta_model.discrepancy import candidates, fit, freerun, restate

    plain = fit.fit_structure

    def with_method(*args, **kw):
        return plain(*args, **{"method": method, **kw})

    for mod in (freerun, candidates, restate):
        mod.fit_structure = with_method


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--experiments", type=int, default=6)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--clean-seeds", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--only", default=None, help="comma-separated effects to plant (default: all)")
    ap.add_argument("--spread", type=float, default=0.15, help="relative spread of the true base parameters")
    ap.add_argument("--noise", type=float, default=0.0, help="extra white measurement noise, rad")
    ap.add_argument("--speed-only", action="store_true", help="only the speed targets")
    ap.add_argument("--start", default="rest", choices=("rest", "input", "moving", "mixed"),
                    help="how every record begins (default: at rest after a 0 V lead-in)")
    ap.add_argument("--clean-only", action="store_true", help="only the clean-data seeds (false names)")
    ap.add_argument("--fit-method", default="lm", choices=("lm", "trf"),
                    help="the free-run fit's method (fit_structure's; default lm, the workflow's own)")
    a = ap.parse_args(argv)
    if a.fit_method != "lm":
        _use_fit_method(a.fit_method)
    global SPREAD, NOISE, START
    SPREAD, NOISE, START = a.spread, a.noise, a.start
    rng = np.random.default_rng(a.seed)
    n, dur = a.experiments, a.duration
    print(f"# planted single effects ({n - 2} train + 2 test experiments of {dur:g} s; magnitudes random "
          f"within PLANT_RANGES; base parameters +-{100 * SPREAD:g} %; extra noise {NOISE:g} rad; seed {a.seed}; start {START})",
          flush=True)
    n_ok = n_all = n_small = 0
    only = a.only.split(",") if a.only else list(EFFECTS)
    if a.speed_only:
        only, a.clean_seeds = [], 0
    if a.clean_only:
        only, a.skip_speed = [], True
    for i, ident in enumerate(only):
        base = random_params(rng)
        v = draw_magnitude(ident, rng, amplitude=0.35)
        r, tf, el = one(base, {ident: v}, n, dur, a.seed + 100 + i)
        print(row(f"{ident}={v:.4g}", ident, r, tf, el), flush=True)
        tf_gap = (tf["theta_fit"] - r.base.test["theta_fit"]) + (tf["beta_fit"] - r.base.test["beta_fit"])
        n_all += 1
        n_ok += set(r.named_effects) == {ident}
        n_small += tf_gap < 0.5 and set(r.named_effects) != {ident}
    print(f"single effects named right: {n_ok}/{n_all} ({n_small} missed below the 0.5-point target)", flush=True)
    print(f"\n# clean data, {a.clean_seeds} seeds", flush=True)
    false = 0
    for s in range(a.clean_seeds):
        base = random_params(rng)
        r, tf, el = one(base, {}, n, dur, a.seed + 1000 + s)
        print(row(f"clean seed {s}", "-", r, tf, el), flush=True)
        false += bool(r.named_effects)
    print(f"clean runs with a false name: {false}/{a.clean_seeds}", flush=True)
    print("\n# easy-to-confuse and two-effect cases", flush=True)
    cases = [
        ({"input_dead_zone": 0.08}, "dead zone (not Coulomb friction)"),
        ({"arm_coulomb_friction": 0.08}, "Coulomb friction (not dead zone)"),
        ({"input_delay": 0.012}, "delay (not a slower servo)"),
        ({"arm_coulomb_friction": 0.06, "input_delay": 0.01}, "friction + delay"),
        ({"pendulum_coulomb_friction": 0.3, "beta_sensor_offset": 0.01}, "pendulum friction + offset"),
    ]
    for j, (eff, lab) in enumerate([] if a.speed_only or a.clean_only else cases):
        base = random_params(rng)
        r, tf, el = one(base, eff, n, dur, a.seed + 2000 + j)
        print(row(lab, ",".join(eff), r, tf, el), flush=True)
    if not a.skip_speed:
        print("\n# speed (noisy: shared machine)", flush=True)
        from furuta_model.identification import IdentificationConfig, identify

        ex = planted_experiments(PAPER_PARAMS, {}, n_experiments=6, duration=30.0, seed=7)
        cfg = IdentificationConfig(seed=1, polish=False, restarts=0)
        for lab, st in (("base (paper)", None), ("base + arm_coulomb_friction", EffectStructure(["arm_coulomb_friction"])),
                        ("base + input_delay", EffectStructure(["input_delay"])),
                        ("base + 3 effects", EffectStructure(["arm_coulomb_friction", "input_delay", "centrifugal_term"]))):
            identify(ex[:1], [], cfg.replace(iterations=2, population=5), structure=st)  # JIT warm-up
            t = time.perf_counter()
            identify(ex[:6], [], cfg, structure=st)
            print(f"FOGWO 25 x 60 on 6 x 30 s (clean data), {lab:<30}: {time.perf_counter() - t:6.2f} s", flush=True)
        from furuta_model.structure import PaperStructure, PreparedData

        data = PreparedData.from_experiments(ex)
        X = np.repeat(PAPER_PARAMS.to_array()[None, :], 25, axis=0) * np.random.default_rng(0).uniform(0.98, 1.02, (25, 6))
        for lab, st in (("paper", PaperStructure()), ("+arm_coulomb_friction", EffectStructure(["arm_coulomb_friction"])),
                        ("+input_delay", EffectStructure(["input_delay"])),
                        ("+arm_acceleration_coupling", EffectStructure(["arm_acceleration_coupling"]))):
            Xs = X if lab == "paper" else np.column_stack([X, np.full(25, 0.01)])
            st.cost(Xs[:1], data)
            best = min(_timed(lambda: st.cost(Xs, data)) for _ in range(5))
            print(f"cost of 25 sets x 6 x 30 s, {lab:<28}: {1e3 * best:7.1f} ms", flush=True)
        ex = planted_experiments(PAPER_PARAMS, {"arm_coulomb_friction": 0.06}, n_experiments=8, duration=30.0,
                                 seed=7)
        t = time.perf_counter()
        r = discover(ex[:6], ex[6:], seed=1)
        print(f"full discovery run on 8 experiments of 30 s (6 train + 2 test): {time.perf_counter() - t:.1f} s, "
              f"named {list(r.named_effects)}", flush=True)
    import resource

    print(f"\n# fit method {a.fit_method}: {resource.getrusage(resource.RUSAGE_SELF).ru_utime:.1f} s user CPU, "
          f"load {open('/proc/loadavg').read().split()[:3]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
