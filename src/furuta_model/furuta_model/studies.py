"""The paper's studies, reproduced on generated data with known truth (Tables II, IV, V and Sec. IV-B).

Each study returns a :class:`StudyResult` (a markdown section with its table, and the raw numbers);
``furuta-study NAME --out DIR`` writes ``DIR/study_NAME.md``, ``DIR/study_NAME.json`` and an index
``DIR/report.md`` of every study in DIR.

* ``ablation`` (Table II): GWO, FOGWO as printed, FOGWO (default reading) and scipy's
  differential evolution, each with and without the least-squares polish, over >= 10 seeds.
* ``ts`` (Table IV): Ts = 0.001 / 0.002 / 0.005 s at fixed M = 50, data regenerated at each Ts, both
  from the discrete model itself and from a finely simulated fractional plant (1 s memory).
* ``alpha-sensitivity``: +-5 % on alpha, the other parameters fixed, and re-fitted.
* ``alpha-per-dataset``: alpha identified from each training experiment alone; its spread.
* ``bias`` (Table V): base vs bias-corrected beta (zero-phase and causal), data with and without
  drift, identification with and without the drift term.

Where our numbers differ from the paper's the section says why (see ``docs/paper-notes.md``).
All studies use ``restarts=0`` so that each method is measured on its own.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import bias as _bias
from .errors import FurutaError, InvalidInputError
from .experiment import Experiment
from .identification import IdentificationConfig, IdentificationResult, Objective, identify, polish
from .metrics import scores
from .params import PAPER_PARAMS, FurutaParams
from .structure import PaperStructure, PreparedData

__all__ = ["STUDIES", "StudyResult", "run_study", "ablation", "ts_study", "alpha_sensitivity",
           "alpha_per_dataset", "bias_study"]

PAPER = {
    "table2": {"gwo": (96.4, 91.2, 58), "fogwo": (98.9, 94.2, 43)},
    "table4": {0.001: (0.020, 0.0108, 0.9109), 0.002: (0.021, 0.0105, 0.9111), 0.005: (0.024, 0.0121, 0.9118)},
    "table5": {"base": (98.3, 0.0289), "corrected": (98.5, 0.0262)},
    "alpha_std": 0.004,
    "alpha_5pct_servo_drop": 1.8,
}


@dataclass(frozen=True)
class StudyResult:
    """One study: its markdown section and the numbers behind it."""

    name: str
    markdown: str
    data: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0


def _gen(params: FurutaParams = PAPER_PARAMS, **kw: Any) -> list[Experiment]:
    from .generate import generate_paper_experiments

    return generate_paper_experiments(params, **kw)


def _compact(r: IdentificationResult, truth: FurutaParams | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {
        "params": r.params.as_dict(), "unpolished_params": r.unpolished_params.as_dict(),
        "cost": r.cost, "unpolished_cost": r.unpolished_cost, "cost_per_sample": r.cost_per_sample,
        "test": r.summary("test"), "test_unpolished": r.summary("test", polished=False),
        "train": r.summary("train"), "train_unpolished": r.summary("train", polished=False),
        "iterations_to_converge": r.iterations_to_converge, "elapsed_s": r.elapsed_s,
        "optimise_s": r.timing["optimise"], "polish_s": r.timing["polish"], "evaluations": r.evaluations,
        "seed": r.seed, "warnings": list(r.warnings), "estimated_x0": list(r.estimated_x0),
        "std": None if r.uncertainty is None else dict(zip(r.uncertainty.names, map(float, r.uncertainty.std))),
    }
    if truth is not None:
        for key, p in (("error", r.params), ("unpolished_error", r.unpolished_params)):
            d[key] = {k: (v - getattr(truth, k)) if k == "alpha" else (v / getattr(truth, k) - 1)
                      for k, v in p.as_dict().items()}
    return d


def _job(args: tuple[Sequence[Experiment], Sequence[Experiment], IdentificationConfig, FurutaParams | None]
         ) -> dict[str, Any]:
    train, test, cfg, truth = args
    return _compact(identify(train, test, cfg), truth)


def _map(fn: Callable[[Any], Any], jobs: list[Any], executor: Any, progress: Callable[[str, int, int, float], None] | None,
         stage: str) -> list[Any]:
    out = []
    it = executor.map(fn, jobs) if executor is not None else map(fn, jobs)
    for i, o in enumerate(it):
        out.append(o)
        if progress is not None:
            progress(stage, i + 1, len(jobs), float("nan"))
    return out


def _ms(vals: Sequence[float], nd: int = 2) -> str:
    v = np.array([x for x in vals if x is not None], dtype=float)
    if v.size == 0 or not np.all(np.isfinite(v)):
        bad = int(np.sum(~np.isfinite(v))) if v.size else len(vals)
        fin = v[np.isfinite(v)] if v.size else v
        if fin.size == 0:
            return "diverged"
        return f"{fin.mean():.{nd}f} ± {fin.std():.{nd}f} [{fin.min():.{nd}f}, {fin.max():.{nd}f}] ({bad} diverged)"
    return f"{v.mean():.{nd}f} ± {v.std():.{nd}f} [{v.min():.{nd}f}, {v.max():.{nd}f}]"


def _mg(vals: Sequence[float]) -> str:
    v = np.array(vals, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "n/a"
    return f"{np.median(v):.4g} (median) [{v.min():.3g}, {v.max():.3g}]"


def _within(err: Mapping[str, float]) -> bool:
    return abs(err["alpha"]) <= 0.005 and all(abs(v) <= 0.02 for k, v in err.items() if k != "alpha")


def _budget(quick: bool) -> dict[str, Any]:
    return {"population": 10, "iterations": 8, "polish_max_nfev": 20} if quick else {}


# --------------------------------------------------------------------------------------------------

def ablation(*, seeds: int = 10, data_seed: int = 0, duration: float = 30.0, quick: bool = False,
             executor: Any = None, progress: Any = None) -> StudyResult:
    """Table II: every optimizer with and without the polish, over ``seeds`` seeds."""
    t0 = time.perf_counter()
    exps = _gen(PAPER_PARAMS, seed=data_seed, duration=duration)
    train, test = exps[:5], exps[5:]
    methods = ("gwo", "fogwo-literal", "fogwo", "de")
    jobs = [(train, test, IdentificationConfig(optimizer=m, seed=s, restarts=0, **_budget(quick)), PAPER_PARAMS)
            for m in methods for s in range(seeds)]
    res = _map(_job, jobs, executor, progress, "ablation")
    by: dict[str, list[dict[str, Any]]] = {m: res[i * seeds:(i + 1) * seeds] for i, m in enumerate(methods)}
    L = ["## Ablation: GWO vs FOGWO (literal, default) vs differential evolution (Table II)", "",
         f"Paper parameters, {len(train)} train + {len(test)} test experiments of {duration:g} s (generated, "
         f"2048-count quantisation), budget {jobs[0][2].population} x {jobs[0][2].iterations}, {seeds} seeds "
         "each. Fits on the test experiments, mean ± std [min, max]. 'within targets': |alpha error| <= 0.005 "
         "and the others within 2 %. Iterations to converge: the first iteration within 1 % of the run's "
         "final best (the swarm; the polish does not change it).", "",
         "| method | polish | test theta fit % | test beta fit % | train J | iterations to converge | "
         "within targets |", "|---|---|---|---|---|---|---:|"]
    rows = {}
    for m in methods:
        rs = by[m]
        for pol in (False, True):
            key = "test" if pol else "test_unpolished"
            err = "error" if pol else "unpolished_error"
            th = [r[key]["theta_fit"] for r in rs]
            be = [r[key]["beta_fit"] for r in rs]
            J = [r["cost"] if pol else r["unpolished_cost"] for r in rs]
            it = [r["iterations_to_converge"] for r in rs]
            ok = sum(_within(r[err]) for r in rs)
            rows[f"{m}/{'polish' if pol else 'no-polish'}"] = {"theta_fit": th, "beta_fit": be, "cost": J,
                                                                "iterations_to_converge": it, "within": ok}
            L.append(f"| {m} | {'yes' if pol else 'no'} | {_ms(th)} | {_ms(be)} | {_mg(J)} | {_ms(it, 1)} | "
                     f"{ok}/{len(rs)} |")
    g, f = PAPER["table2"]["gwo"], PAPER["table2"]["fogwo"]
    med = {m: float(np.median(rows[f"{m}/no-polish"]["cost"])) for m in methods}
    order = sorted(methods, key=lambda m: med[m])
    it_g = float(np.mean(rows["gwo/no-polish"]["iterations_to_converge"]))
    it_f = float(np.mean(rows["fogwo/no-polish"]["iterations_to_converge"]))
    L += ["", "Measured here: median training J of the swarm alone, best first: "
          + ", ".join(f"{m} {med[m]:.4g}" for m in order)
          + f"; mean iterations to converge GWO {it_g:.1f}, FOGWO {it_f:.1f} "
          + (f"({100 * (1 - it_f / it_g):.0f} % fewer)" if it_f < it_g else "(not fewer)")
          + f"; with the polish {sum(rows[f'{m}/polish']['within'] for m in methods)}/{len(methods) * seeds} "
          "runs reach the targets.", ""]
    L += ["", f"The paper (Table II, one run each, 'iterations to converge' undefined): GWO {g[0]} % / {g[1]} % / "
          f"{g[2]} iterations, FOGWO {f[0]} % / {f[1]} % / {f[2]} iterations (26 % fewer; 30 % elsewhere in the "
          "paper).", "",
          "Why ours differ: at this budget neither swarm converges (the best cost still falls near the last "
          "iteration; the servo parameters lie on a ridge, corr(a, b) ~ -0.9997), so the swarm-only figures "
          "depend on the seed and 'iterations to converge' sits near the end of the run; literal FOGWO "
          "(Eq. 18-19 as printed) contracts every wolf toward the coordinate origin and stalls; the "
          "least-squares polish from the best wolf reaches the noise floor from any of them whose best wolf "
          "lies in the right basin. The paper's fits are not reproducible as a property of the optimizer alone.", ""]
    return StudyResult("ablation", "\n".join(L), {"rows": rows, "runs": by, "paper": PAPER["table2"]},
                       time.perf_counter() - t0)


def _decimate(e: Experiment, r: int, name: str | None = None) -> Experiment:
    sl = slice(None, None, r)
    return Experiment(name or e.name, e.ts * r, e.u[sl], e.theta[sl], e.beta[sl],
                      None if e.omega is None else e.omega[sl], None if e.beta_dot is None else e.beta_dot[sl],
                      e.x0, dict(e.source, decimated_by=r), {k: np.asarray(v)[sl] for k, v in e.extras.items()})


def _ts_reading(rows: list[dict[str, Any]]) -> str:
    def rng_of(src: str, f: Callable[[dict[str, Any]], float]) -> tuple[float, float]:
        v = [f(r) for r in rows if r["data"].startswith(src)]
        return min(v), max(v)

    da = rng_of("discrete", lambda r: r["params"]["alpha"])
    pa = rng_of("fractional", lambda r: r["params"]["alpha"])
    pg = rng_of("fractional", lambda r: r["params"]["b"] / -r["params"]["a"])
    return (f"Measured here: from the discrete model itself alpha comes back as {da[0]:.4f}-{da[1]:.4f} across Ts "
            f"(true {PAPER_PARAMS.alpha}), which says nothing about Ts; from the fractional plant alpha moves over "
            f"{pa[0]:.4f}-{pa[1]:.4f} (the bounds are 0.70-1.05) and the DC gain b/(-a) over {pg[0]:.3f}-{pg[1]:.3f}: "
            "with M fixed in samples the memory in seconds changes with Ts, and alpha, a, b describe the "
            "truncated model, not the plant. The "
            "paper's near-constant alpha (0.9109-0.9118) is not what a fractional plant gives at fixed M; a "
            "physical reading of alpha needs M of about 1 s / Ts.")


def ts_study(*, seeds: int = 2, duration: float = 30.0, quick: bool = False, executor: Any = None,
             progress: Any = None, ts_values: Sequence[float] = (0.001, 0.002, 0.005)) -> StudyResult:
    """Table IV: identification at several Ts with M = 50, data regenerated at each Ts."""
    t0 = time.perf_counter()
    fine = 0.0005
    jobs, keys = [], []
    for ts in ts_values:
        disc = _gen(PAPER_PARAMS, ts=ts, duration=duration, memory=50, seed=0)
        r = int(round(ts / fine))
        plant = [_decimate(e, r) for e in _gen(PAPER_PARAMS, ts=fine, duration=duration,
                                                memory=int(round(1.0 / fine)), seed=0)]
        for src, exps in (("discrete model, M = 50 at this Ts", disc), ("fractional plant (0.5 ms, 1 s memory)", plant)):
            for s in range(seeds):
                jobs.append((exps[:5], exps[5:], IdentificationConfig(seed=s, memory=50, restarts=0, **_budget(quick)),
                             PAPER_PARAMS))
                keys.append((src, ts))
    res = _map(_job, jobs, executor, progress, "ts")
    L = ["## Sensitivity to the sample period Ts at fixed M = 50 (Table IV)", "",
         f"Default pipeline (FOGWO + polish), {seeds} seed(s) per row, test RMSE in rad. Two data sources: the "
         "discrete model itself at each Ts (its truth is the paper's parameters with M = 50 samples, i.e. a "
         "different memory in seconds at each Ts), and a fractional plant simulated at 0.5 ms with 1 s of "
         "memory and sampled at Ts.", "",
         "| data | Ts (s) | M·Ts (s) | alpha | a | b | b/(-a) | gl | d | k | test theta RMSE | test beta RMSE | "
         "test theta fit % | test beta fit % |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    rows = []
    for key in dict.fromkeys(keys):
        rs = [r for r, k in zip(res, keys) if k == key]
        P = {n: float(np.mean([r["params"][n] for r in rs])) for n in PAPER_PARAMS.as_dict()}
        th_r = float(np.mean([r["test"]["theta_rmse"] for r in rs]))
        be_r = float(np.mean([r["test"]["beta_rmse"] for r in rs]))
        th_f = float(np.mean([r["test"]["theta_fit"] for r in rs]))
        be_f = float(np.mean([r["test"]["beta_fit"] for r in rs]))
        rows.append({"data": key[0], "ts": key[1], "params": P, "theta_rmse": th_r, "beta_rmse": be_r,
                     "theta_fit": th_f, "beta_fit": be_f, "alpha_all": [r["params"]["alpha"] for r in rs]})
        L.append(f"| {key[0]} | {key[1]:g} | {50 * key[1]:g} | {P['alpha']:.4f} | {P['a']:.3f} | {P['b']:.3f} | "
                 f"{P['b'] / -P['a']:.4f} | {P['gl']:.3f} | {P['d']:.4f} | {P['k']:.4f} | {th_r:.5f} | {be_r:.5f} | "
                 f"{th_f:.2f} | {be_f:.2f} |")
    L += ["", "The paper (Table IV): " + "; ".join(f"Ts {k:g} s: servo RMSE {v[0]}, pendulum RMSE {v[1]}, alpha {v[2]}"
                                                 for k, v in PAPER["table4"].items()) + ".", "",
          _ts_reading(rows), ""]
    return StudyResult("ts", "\n".join(L), {"rows": rows, "paper": {str(k): v for k, v in PAPER["table4"].items()}},
                       time.perf_counter() - t0)


def alpha_sensitivity(*, duration: float = 30.0, quick: bool = False, executor: Any = None,
                      progress: Any = None, rel: float = 0.05) -> StudyResult:
    """+-5 % on alpha: the servo fit drop with the other parameters fixed, and with them re-fitted."""
    t0 = time.perf_counter()
    exps = _gen(PAPER_PARAMS, duration=duration, seed=0)
    train, test = exps[:5], exps[5:]
    r = identify(train, test, IdentificationConfig(seed=0, restarts=0, **_budget(quick)))
    x = r.x.copy()
    struct = PaperStructure()
    data = PreparedData.from_experiments(train)
    L = ["## Sensitivity to ±5 % in alpha", "",
         f"From the identified parameters (alpha = {x[0]:.4f}), alpha scaled by 1 - {rel:g}, 1, 1 + {rel:g}: "
         "test fits with the other five parameters fixed, and with them re-fitted by least squares on the "
         "training data (alpha pinned).", "",
         "| alpha | others | test theta fit % | test omega fit % | test beta fit % | servo (theta) fit drop, points |",
         "|---:|---|---:|---:|---:|---:|"]
    rows = []
    base_th = None
    for fac in (1.0, 1 - rel, 1 + rel):
        for mode in (("fixed",) if fac == 1.0 else ("fixed", "re-fitted")):
            y = x.copy()
            y[0] = x[0] * fac
            if mode == "re-fitted":
                b = struct.bounds.copy()
                b[0] = (y[0] - 1e-9, y[0] + 1e-9)
                obj = Objective(PaperStructure(b), data, bounds=b)
                y = polish(obj, np.clip(y, b[:, 0], b[:, 1]), max_nfev=50).x
            th, om, be = [], [], []
            for e in test:
                tr = struct.predict(y, e, memory=r.memory)
                th.append(scores(e.theta, tr.theta, ts=e.ts).fit)
                be.append(scores(e.beta, tr.beta, ts=e.ts).fit)
                if e.omega is not None:
                    om.append(scores(e.omega, tr.omega, ts=e.ts).fit)
            tf, of, bf = float(np.mean(th)), float(np.mean(om)) if om else float("nan"), float(np.mean(be))
            if base_th is None:
                base_th = tf
            rows.append({"alpha": float(y[0]), "factor": fac, "others": mode, "params": y.tolist(),
                         "theta_fit": tf, "omega_fit": of, "beta_fit": bf, "theta_drop": base_th - tf})
            L.append(f"| {y[0]:.4f} | {mode} | {tf:.2f} | {of:.2f} | {bf:.2f} | {base_th - tf:.2f} |")
    fx = [r_["theta_drop"] for r_ in rows if r_["others"] == "fixed" and r_["factor"] != 1.0]
    rf = [r_["theta_drop"] for r_ in rows if r_["others"] == "re-fitted"]
    L += ["", f"The paper: ±5 % in alpha degrades the servo fit by about {PAPER['alpha_5pct_servo_drop']} %. Measured "
          f"here: {min(fx):.2f}-{max(fx):.2f} points with the other parameters fixed, "
          f"{min(rf):.2f}-{max(rf):.2f} points once they are re-fitted.", "",
          "Reading: the fixed-parameter drop depends on the excitation and on M (under truncated memory the "
          "servo's DC gain moves with alpha), so it agrees with the paper only for similar data; re-fitting "
          "recovers almost all of it along the (alpha, a, b) ridge, so the drop is not a measure of alpha's "
          "physical significance: alpha is well determined by the data (see alpha-per-dataset), not by this "
          "sensitivity.", ""]
    return StudyResult("alpha-sensitivity", "\n".join(L), {"rows": rows, "identified": r.params.as_dict()},
                       time.perf_counter() - t0)


def alpha_per_dataset(*, duration: float = 30.0, quick: bool = False, executor: Any = None,
                      progress: Any = None, seed: int = 0) -> StudyResult:
    """alpha identified from each training experiment alone (default pipeline) and its spread."""
    t0 = time.perf_counter()
    exps = _gen(PAPER_PARAMS, duration=duration, seed=0)
    train, test = exps[:5], exps[5:]
    jobs = [([e], test, IdentificationConfig(seed=seed, restarts=0, **_budget(quick)), PAPER_PARAMS) for e in train]
    res = _map(_job, jobs, executor, progress, "alpha-per-dataset")
    L = ["## alpha identified per training dataset", "",
         "Default pipeline on each training experiment alone; test fits on the 3 test experiments.", "",
         "| dataset | excitation | alpha | a | b | gl | d | k | test theta fit % | test beta fit % |",
         "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    al = []
    for e, r in zip(train, res):
        P = r["params"]
        al.append(P["alpha"])
        kind = e.source.get("excitation", e.source.get("kind", ""))
        L.append(f"| {e.name} | {kind} | {P['alpha']:.4f} | {P['a']:.3f} | {P['b']:.3f} | {P['gl']:.3f} | "
                 f"{P['d']:.4f} | {P['k']:.4f} | {r['test']['theta_fit']:.2f} | {r['test']['beta_fit']:.2f} |")
    std = float(np.std(al, ddof=1)) if len(al) > 1 else float("nan")
    L += ["", f"alpha mean {np.mean(al):.4f}, standard deviation {std:.4f} (true {PAPER_PARAMS.alpha}); the paper: "
          f"σ_alpha = {PAPER['alpha_std']}.", "",
          "Why ours may differ: one 30 s experiment determines alpha only as well as its excitation spans the "
          "servo's bandwidth; gentle runs leave the (alpha, a, b) ridge flat, swings pin it. The spread is a "
          "property of the experiments, reported here per dataset rather than as one number.", ""]
    return StudyResult("alpha-per-dataset", "\n".join(L), {"alpha": al, "std": std, "runs": res},
                       time.perf_counter() - t0)


def bias_study(*, duration: float = 30.0, quick: bool = False, executor: Any = None, progress: Any = None,
               drift: float = 0.02, seeds: int = 1) -> StudyResult:
    """Table V: base vs corrected beta (zero-phase and causal), drift in the data or not, drift term or not."""
    t0 = time.perf_counter()
    rows = []
    L = ["## Bias correction (Table V)", "",
         f"Default pipeline; data with no drift and with a slow {drift:g} rad drift on the measured beta (train "
         "and test; the generator's drift is a sine of 20-60 s period); identification without and with a "
         "per-experiment polynomial drift term (order 1 and 3). Test beta fit % and "
         "RMSE (rad): the model's own prediction, then corrected by Eq. 24-25 (0.1 Hz Butterworth) zero-phase "
         "and causal. The corrected figures use the measurement.", "",
         "| drift in data (rad) | drift term | alpha error | base fit % | base RMSE | zero-phase fit % | "
         "zero-phase RMSE | causal fit % | causal RMSE |", "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for dr in (0.0, drift):
        exps = _gen(PAPER_PARAMS, duration=duration, seed=0, drift=dr)
        train, test = exps[:5], exps[5:]
        for order in (-1, 1, 3):
            stats = []
            for s in range(seeds):
                r = identify(train, test, IdentificationConfig(seed=s, drift_order=order, restarts=0, **_budget(quick)))
                per = []
                for e in test:
                    tr = r.predict(e)
                    base = scores(e.beta, tr.beta, ts=e.ts)
                    zp = scores(e.beta, _bias.correct_offline(e.beta, tr.beta, ts=e.ts, mode="zero-phase"), ts=e.ts)
                    ca = scores(e.beta, _bias.correct_offline(e.beta, tr.beta, ts=e.ts, mode="causal"), ts=e.ts)
                    per.append((base.fit, base.rmse, zp.fit, zp.rmse, ca.fit, ca.rmse))
                stats.append((r.params.alpha - PAPER_PARAMS.alpha,) + tuple(np.mean(per, axis=0)))
                if progress is not None:
                    progress("bias", len(rows) * seeds + s + 1, 6 * seeds, float("nan"))
            m = np.mean(stats, axis=0)
            rows.append({"drift": dr, "drift_order": order, "alpha_error": m[0], "base_fit": m[1], "base_rmse": m[2],
                         "zero_phase_fit": m[3], "zero_phase_rmse": m[4], "causal_fit": m[5], "causal_rmse": m[6]})
            L.append(f"| {dr:g} | {f'order {order}' if order >= 0 else 'off'} | {m[0]:+.4f} | {m[1]:.2f} | {m[2]:.5f} | "
                     f"{m[3]:.2f} | {m[4]:.5f} | {m[5]:.2f} | {m[6]:.5f} |")
    pb, pc = PAPER["table5"]["base"], PAPER["table5"]["corrected"]

    def row(dr: float, order: int) -> dict[str, Any]:
        return next(r_ for r_ in rows if r_["drift"] == dr and r_["drift_order"] == order)

    r0, r1 = row(0.0, -1), row(drift, -1)
    best_order = min((1, 3), key=lambda o: abs(row(drift, o)["alpha_error"]))
    rb = row(drift, best_order)
    L += ["", f"The paper (Table V): base {pb[0]} % / {pb[1]} rad, corrected {pc[0]} % / {pc[1]} rad (+0.2 points).", "",
          f"Measured here: without drift the correction changes the fit by {r0['zero_phase_fit'] - r0['base_fit']:+.2f} "
          f"points (zero-phase) and {r0['causal_fit'] - r0['base_fit']:+.2f} (causal): quantisation only leaves no slow "
          f"bias to remove. With {drift:g} rad of drift it gains {r1['zero_phase_fit'] - r1['base_fit']:+.2f} points "
          f"zero-phase and {r1['causal_fit'] - r1['base_fit']:+.2f} causal (the causal filter lags). The drift biases "
          f"alpha by {r1['alpha_error'] - r0['alpha_error']:+.4f} against the drift-free data; the drift term of order "
          f"{best_order} leaves {rb['alpha_error'] - r0['alpha_error']:+.4f} (a polynomial only captures the slow part "
          f"of a sine drift over {duration:g} s, and the test experiments' drift is never estimated, so their base fit "
          "does not improve).", "",
          "Why ours differ from the paper: its 0.0289 rad RMSE at 98.3 % implies std(beta) of about 1.7 rad "
          "(swing-up data), not the data of its Table III, and its +0.2 points come from a slow error of "
          "unknown origin; here the gain is a function of the drift planted in the data.", ""]
    return StudyResult("bias", "\n".join(L), {"rows": rows, "paper": PAPER["table5"]}, time.perf_counter() - t0)


def _draw_truth(rng: np.random.Generator) -> FurutaParams:
    """True parameters uniform inside the bounds (Table I and ours on d, k)."""
    from .params import BOUNDS

    lo = np.array([BOUNDS[k][0] for k in BOUNDS])
    hi = np.array([BOUNDS[k][1] for k in BOUNDS])
    return FurutaParams.from_array(lo + (hi - lo) * rng.random(6))


def _truth_job(args: tuple[int, str, float, float, int, bool]) -> dict[str, Any]:
    i, start, duration, noise, data_seed, quick = args
    truth = _draw_truth(np.random.default_rng([data_seed, i]))
    try:
        exps = _gen(truth, seed=data_seed * 1000 + i, duration=duration, start=start, noise_std=noise)
    except FurutaError as exc:  # a truth the generator cannot excite within its limits
        return {"i": i, "start": start, "truth": truth.as_dict(), "skipped": str(exc)}
    cfg = IdentificationConfig(seed=i, **_budget(quick))
    d = _compact(identify(exps[:5], exps[5:], cfg), truth)
    d.update(i=i, start=start, truth=truth.as_dict())
    return d


def random_truth(*, seeds: int = 20, duration: float = 30.0, quick: bool = False, executor: Any = None,
                 progress: Any = None, starts: Sequence[str] = ("rest", "input", "moving"),
                 data_seed: int = 11) -> StudyResult:
    """Recovery of random true parameters from recordings that start at rest, with a voltage at k = 0,
    or mid-motion (the default command line, which is not told which)."""
    t0 = time.perf_counter()
    jobs = [(i, st, duration, 0.0, data_seed, quick) for st in starts for i in range(seeds)]
    res = _map(_truth_job, jobs, executor, progress, "random truth")
    L = ["## Random truths, every start condition", "",
         f"{seeds} true parameter sets drawn uniformly inside the bounds (Table I, and ours on d and k); for each, "
         f"the paper's 8 experiments of {duration:g} s generated with 2048-count quantisation (no other noise) "
         "and every recording starting the same way: at rest after a 0 V lead-in (`rest`), at rest with the "
         "excitation from sample 0 (`input`, u[0] != 0), or cut 0.7-2 s into the run (`moving`: the history "
         "before the first sample unknown). The default pipeline on exp1-5, scored on exp6-8; it estimates the "
         "first-sample states of records that do not start at rest on its own. Targets: |alpha error| <= "
         "0.005, the other five within 2 %, held-out fit theta >= 99 %, beta >= 97 %.", "",
         "| start | draws | within parameter targets | held-out theta fit % | held-out beta fit % | worst alpha error "
         "| worst other error % | x0 estimated | identify s |", "|---|---:|---:|---|---|---:|---:|---:|---|"]
    rows: dict[str, Any] = {}
    for st in starts:
        rs = [r for r in res if r["start"] == st and "skipped" not in r]
        sk = sum(1 for r in res if r["start"] == st and "skipped" in r)
        ok = sum(_within(r["error"]) for r in rs)
        fits_ok = sum(r["test"]["theta_fit"] >= 99.0 and r["test"]["beta_fit"] >= 97.0 for r in rs)
        wa = max((abs(r["error"]["alpha"]) for r in rs), default=float("nan"))
        wo = max((100 * max(abs(v) for k, v in r["error"].items() if k != "alpha") for r in rs), default=float("nan"))
        est = sum(bool(r["estimated_x0"]) for r in rs)
        rows[st] = {"n": len(rs), "skipped": sk, "within": ok, "fits_ok": fits_ok, "worst_alpha": wa,
                    "worst_other_pct": wo, "x0_estimated": est}
        L.append(f"| {st} | {len(rs)}{f' (+{sk} skipped)' if sk else ''} | {ok}/{len(rs)} | "
                 f"{_ms([r['test']['theta_fit'] for r in rs])} | {_ms([r['test']['beta_fit'] for r in rs])} | "
                 f"{wa:.5f} | {wo:.3f} | {est}/{len(rs)} | {_ms([r['elapsed_s'] for r in rs], 1)} |")
    L += ["", "Held-out fits on both targets: " + ", ".join(f"{st} {rows[st]['fits_ok']}/{rows[st]['n']}" for st in starts)
          + ". Before the initial-state convention (issue 11), a record with u[0] != 0 gave alpha 0.987 for a "
          "true 0.908 and a 28 % off: the first sample's measured velocity was taken as the history's.", ""]
    return StudyResult("random-truth", "\n".join(L), {"rows": rows, "runs": res}, time.perf_counter() - t0)


def _coverage_job(args: tuple[int, float, float, int, bool]) -> dict[str, Any]:
    i, duration, noise, data_seed, quick = args
    truth = _draw_truth(np.random.default_rng([data_seed, i]))
    try:
        exps = _gen(truth, seed=data_seed * 1000 + i, duration=duration, noise_std=noise, encoder_counts=0)
    except FurutaError as exc:
        return {"i": i, "truth": truth.as_dict(), "skipped": str(exc)}
    d = _compact(identify(exps[:5], exps[5:], IdentificationConfig(seed=i, **_budget(quick))), truth)
    d.update(i=i, truth=truth.as_dict())
    return d


def coverage(*, seeds: int = 50, duration: float = 10.0, quick: bool = False, executor: Any = None,
             progress: Any = None, noise: float = 0.002, data_seed: int = 7) -> StudyResult:
    """Do the Jacobian standard errors mean what they say? 95 % intervals against the truth."""
    t0 = time.perf_counter()
    jobs = [(i, duration, noise, data_seed, quick) for i in range(seeds)]
    res = [r for r in _map(_coverage_job, jobs, executor, progress, "coverage") if "skipped" not in r]
    names = list(PAPER_PARAMS.as_dict())
    z = {n: [] for n in names}
    for r in res:
        for n in names:
            err = r["params"][n] - r["truth"][n]
            sd = (r["std"] or {}).get(n, float("nan"))
            z[n].append(err / sd if sd and np.isfinite(sd) and sd > 0 else float("nan"))
    L = ["## Do the standard errors cover the truth?", "",
         f"{len(res)} true parameter sets drawn uniformly inside the bounds; the paper's 8 experiments of {duration:g} s "
         f"with white measurement noise of {noise:g} rad on theta and beta (no quantisation), identified by the default "
         "command line (FOGWO + polish, Jacobian standard errors). For each parameter: how often the 95 % interval "
         "estimate +- 1.96 std holds the truth (ideal 95 %), and the spread of (estimate - truth) / std (ideal 1).", "",
         "| parameter | 95 % interval covers the truth | std of (error / standard error) | median standard error |",
         "|---|---:|---:|---:|"]
    rows = {}
    for n in names:
        zz = np.array(z[n], dtype=float)
        zz = zz[np.isfinite(zz)]
        cov = float(np.mean(np.abs(zz) <= 1.96)) if zz.size else float("nan")
        sds = [r["std"][n] for r in res if r["std"]]
        rows[n] = {"coverage": cov, "z_std": float(np.std(zz)) if zz.size else float("nan"),
                   "median_std": float(np.median(sds)) if sds else float("nan"), "n": int(zz.size)}
        L.append(f"| {n} | {100 * cov:.0f} % ({int(np.sum(np.abs(zz) <= 1.96))}/{zz.size}) | {rows[n]['z_std']:.2f} | "
                 f"{rows[n]['median_std']:.3g} |")
    L += ["", "With white noise the residuals are white and the linearised covariance is the right one; on a real "
          "machine the residuals are coloured (unmodelled dynamics, drift) and the same figure is optimistic: use "
          "`--uncertainty bootstrap` (re-fits over training experiments resampled with replacement) there.", ""]
    return StudyResult("coverage", "\n".join(L), {"rows": rows, "runs": res}, time.perf_counter() - t0)


STUDIES: dict[str, Callable[..., StudyResult]] = {
    "random-truth": random_truth,
    "coverage": coverage,
    "ablation": ablation,
    "ts": ts_study,
    "alpha-sensitivity": alpha_sensitivity,
    "alpha-per-dataset": alpha_per_dataset,
    "bias": bias_study,
}


def run_study(name: str, **kw: Any) -> StudyResult:
    """Run a study by name (see :data:`STUDIES`); keyword options are the study function's."""
    if name not in STUDIES:
        raise InvalidInputError(f"unknown study {name!r}; choose from {sorted(STUDIES)}")
    fn = STUDIES[name]
    import inspect

    allowed = set(inspect.signature(fn).parameters)
    return fn(**{k: v for k, v in kw.items() if k in allowed and v is not None})

