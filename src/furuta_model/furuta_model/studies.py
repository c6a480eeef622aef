"""The paper's studies, reproduced on generated data with known truth (Tables II, IV, V and Sec. IV-B).

Each study returns a :class:`StudyResult`: the numbers and the settings they were measured with (no
text: :mod:`furuta_identifier.study_report` renders each as a Markdown section); ``furuta-study NAME
--out DIR`` writes ``DIR/study_NAME.md``, ``DIR/study_NAME.json`` and an index ``DIR/report.md`` of
every study in DIR.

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
    """One study's numbers: ``data`` (what ``study_NAME.json`` holds), the wall time, and ``settings``
    (the options and facts the numbers were measured with, e.g. ``duration`` s, ``seeds``: what a
    rendering of the table states beside them)."""

    name: str
    data: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0
    settings: dict[str, Any] = field(default_factory=dict)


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
    settings = {"methods": list(methods), "seeds": seeds, "duration": duration, "n_train": len(train),
                "n_test": len(test), "population": jobs[0][2].population, "iterations": jobs[0][2].iterations}
    return StudyResult("ablation", {"rows": rows, "runs": by, "paper": PAPER["table2"]}, time.perf_counter() - t0,
                       settings)


def _decimate(e: Experiment, r: int, name: str | None = None) -> Experiment:
    sl = slice(None, None, r)
    return Experiment(name or e.name, e.ts * r, e.u[sl], e.theta[sl], e.beta[sl],
                      None if e.omega is None else e.omega[sl], None if e.beta_dot is None else e.beta_dot[sl],
                      e.x0, dict(e.source, decimated_by=r), {k: np.asarray(v)[sl] for k, v in e.extras.items()})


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
    return StudyResult("ts", {"rows": rows, "paper": {str(k): v for k, v in PAPER["table4"].items()}},
                       time.perf_counter() - t0, {"seeds": seeds})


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
    return StudyResult("alpha-sensitivity", {"rows": rows, "identified": r.params.as_dict()},
                       time.perf_counter() - t0, {"rel": rel, "identified_alpha": float(x[0])})


def alpha_per_dataset(*, duration: float = 30.0, quick: bool = False, executor: Any = None,
                      progress: Any = None, seed: int = 0) -> StudyResult:
    """alpha identified from each training experiment alone (default pipeline) and its spread."""
    t0 = time.perf_counter()
    exps = _gen(PAPER_PARAMS, duration=duration, seed=0)
    train, test = exps[:5], exps[5:]
    jobs = [([e], test, IdentificationConfig(seed=seed, restarts=0, **_budget(quick)), PAPER_PARAMS) for e in train]
    res = _map(_job, jobs, executor, progress, "alpha-per-dataset")
    al = [r["params"]["alpha"] for r in res]
    std = float(np.std(al, ddof=1)) if len(al) > 1 else float("nan")
    datasets = [{"name": e.name, "excitation": e.source.get("excitation", e.source.get("kind", ""))} for e in train]
    return StudyResult("alpha-per-dataset", {"alpha": al, "std": std, "runs": res}, time.perf_counter() - t0,
                       {"datasets": datasets})


def bias_study(*, duration: float = 30.0, quick: bool = False, executor: Any = None, progress: Any = None,
               drift: float = 0.02, seeds: int = 1) -> StudyResult:
    """Table V: base vs corrected beta (zero-phase and causal), drift in the data or not, drift term or not."""
    t0 = time.perf_counter()
    rows = []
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
    return StudyResult("bias", {"rows": rows, "paper": PAPER["table5"]}, time.perf_counter() - t0,
                       {"drift": drift, "duration": duration, "seeds": seeds})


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
    return StudyResult("random-truth", {"rows": rows, "runs": res}, time.perf_counter() - t0,
                       {"seeds": seeds, "duration": duration, "starts": list(starts)})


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
    rows = {}
    for n in names:
        zz = np.array(z[n], dtype=float)
        zz = zz[np.isfinite(zz)]
        cov = float(np.mean(np.abs(zz) <= 1.96)) if zz.size else float("nan")
        sds = [r["std"][n] for r in res if r["std"]]
        rows[n] = {"coverage": cov, "z_std": float(np.std(zz)) if zz.size else float("nan"),
                   "median_std": float(np.median(sds)) if sds else float("nan"), "n": int(zz.size)}
    return StudyResult("coverage", {"rows": rows, "runs": res}, time.perf_counter() - t0,
                       {"duration": duration, "noise": noise})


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

