"""Markdown sections of the paper's studies (``furuta-study``), rendered from the numbers the core's
:mod:`furuta_model.studies` returns: each study's table, the paper's figures beside ours, and why they
differ. Rendering lives here, beside the CLI; the core returns numbers only."""
from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from furuta_model.params import PAPER_PARAMS
from furuta_model.studies import PAPER, StudyResult

__all__ = ["render_study", "RENDERERS"]


def _ms(vals: Sequence[float], nd: int = 2) -> str:
    """Mean ± std [min, max] of the finite values (and how many diverged)."""
    v = np.array([x for x in vals if x is not None], dtype=float)
    if v.size == 0 or not np.all(np.isfinite(v)):
        bad = int(np.sum(~np.isfinite(v))) if v.size else len(vals)
        fin = v[np.isfinite(v)] if v.size else v
        if fin.size == 0:
            return "diverged"
        return f"{fin.mean():.{nd}f} ± {fin.std():.{nd}f} [{fin.min():.{nd}f}, {fin.max():.{nd}f}] ({bad} diverged)"
    return f"{v.mean():.{nd}f} ± {v.std():.{nd}f} [{v.min():.{nd}f}, {v.max():.{nd}f}]"


def _mg(vals: Sequence[float]) -> str:
    """Median [min, max] of the finite values (costs spanning decades)."""
    v = np.array(vals, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "n/a"
    return f"{np.median(v):.4g} (median) [{v.min():.3g}, {v.max():.3g}]"


def render_ablation(r: StudyResult) -> str:
    """Table II: every optimizer with and without the polish."""
    st, rows, by = r.settings, r.data["rows"], r.data["runs"]
    methods, seeds = st["methods"], st["seeds"]
    L = ["## Ablation: GWO vs FOGWO (literal, default) vs differential evolution (Table II)", "",
         f"Paper parameters, {st['n_train']} train + {st['n_test']} test experiments of {st['duration']:g} s (generated, "
         f"2048-count quantisation), budget {st['population']} x {st['iterations']}, {seeds} seeds "
         "each. Fits on the test experiments, mean ± std [min, max]. 'within targets': |alpha error| <= 0.005 "
         "and the others within 2 %. Iterations to converge: the first iteration within 1 % of the run's "
         "final best (the swarm; the polish does not change it).", "",
         "| method | polish | test theta fit % | test beta fit % | train J | iterations to converge | "
         "within targets |", "|---|---|---|---|---|---|---:|"]
    for m in methods:
        for pol in (False, True):
            row = rows[f"{m}/{'polish' if pol else 'no-polish'}"]
            L.append(f"| {m} | {'yes' if pol else 'no'} | {_ms(row['theta_fit'])} | {_ms(row['beta_fit'])} | "
                     f"{_mg(row['cost'])} | {_ms(row['iterations_to_converge'], 1)} | {row['within']}/{len(by[m])} |")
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
    return "\n".join(L)


def _ts_reading(rows: list[dict[str, Any]]) -> str:
    """What the Ts rows say about alpha and the DC gain, discrete model vs fractional plant."""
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


def render_ts(r: StudyResult) -> str:
    """Table IV: identification at several Ts with M = 50."""
    rows = r.data["rows"]
    L = ["## Sensitivity to the sample period Ts at fixed M = 50 (Table IV)", "",
         f"Default pipeline (FOGWO + polish), {r.settings['seeds']} seed(s) per row, test RMSE in rad. Two data sources: the "
         "discrete model itself at each Ts (its truth is the paper's parameters with M = 50 samples, i.e. a "
         "different memory in seconds at each Ts), and a fractional plant simulated at 0.5 ms with 1 s of "
         "memory and sampled at Ts.", "",
         "| data | Ts (s) | M·Ts (s) | alpha | a | b | b/(-a) | gl | d | k | test theta RMSE | test beta RMSE | "
         "test theta fit % | test beta fit % |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        P, ts = row["params"], row["ts"]
        L.append(f"| {row['data']} | {ts:g} | {50 * ts:g} | {P['alpha']:.4f} | {P['a']:.3f} | {P['b']:.3f} | "
                 f"{P['b'] / -P['a']:.4f} | {P['gl']:.3f} | {P['d']:.4f} | {P['k']:.4f} | {row['theta_rmse']:.5f} | "
                 f"{row['beta_rmse']:.5f} | {row['theta_fit']:.2f} | {row['beta_fit']:.2f} |")
    L += ["", "The paper (Table IV): " + "; ".join(f"Ts {k:g} s: servo RMSE {v[0]}, pendulum RMSE {v[1]}, alpha {v[2]}"
                                                 for k, v in PAPER["table4"].items()) + ".", "",
          _ts_reading(rows), ""]
    return "\n".join(L)


def render_alpha_sensitivity(r: StudyResult) -> str:
    """+-5 % on alpha: the servo fit drop with the other parameters fixed and re-fitted."""
    rel, rows = r.settings["rel"], r.data["rows"]
    L = ["## Sensitivity to ±5 % in alpha", "",
         f"From the identified parameters (alpha = {r.settings['identified_alpha']:.4f}), alpha scaled by 1 - {rel:g}, "
         f"1, 1 + {rel:g}: "
         "test fits with the other five parameters fixed, and with them re-fitted by least squares on the "
         "training data (alpha pinned).", "",
         "| alpha | others | test theta fit % | test omega fit % | test beta fit % | servo (theta) fit drop, points |",
         "|---:|---|---:|---:|---:|---:|"]
    for row in rows:
        L.append(f"| {row['alpha']:.4f} | {row['others']} | {row['theta_fit']:.2f} | {row['omega_fit']:.2f} | "
                 f"{row['beta_fit']:.2f} | {row['theta_drop']:.2f} |")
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
    return "\n".join(L)


def render_alpha_per_dataset(r: StudyResult) -> str:
    """alpha identified from each training experiment alone, and its spread."""
    L = ["## alpha identified per training dataset", "",
         "Default pipeline on each training experiment alone; test fits on the 3 test experiments.", "",
         "| dataset | excitation | alpha | a | b | gl | d | k | test theta fit % | test beta fit % |",
         "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for ds, run in zip(r.settings["datasets"], r.data["runs"]):
        P = run["params"]
        L.append(f"| {ds['name']} | {ds['excitation']} | {P['alpha']:.4f} | {P['a']:.3f} | {P['b']:.3f} | "
                 f"{P['gl']:.3f} | {P['d']:.4f} | {P['k']:.4f} | {run['test']['theta_fit']:.2f} | "
                 f"{run['test']['beta_fit']:.2f} |")
    al, std = r.data["alpha"], r.data["std"]
    L += ["", f"alpha mean {np.mean(al):.4f}, standard deviation {std:.4f} (true {PAPER_PARAMS.alpha}); the paper: "
          f"σ_alpha = {PAPER['alpha_std']}.", "",
          "Why ours may differ: one 30 s experiment determines alpha only as well as its excitation spans the "
          "servo's bandwidth; gentle runs leave the (alpha, a, b) ridge flat, swings pin it. The spread is a "
          "property of the experiments, reported here per dataset rather than as one number.", ""]
    return "\n".join(L)


def render_bias(r: StudyResult) -> str:
    """Table V: base vs corrected beta, drift in the data or not, drift term or not."""
    drift, duration, rows = r.settings["drift"], r.settings["duration"], r.data["rows"]
    L = ["## Bias correction (Table V)", "",
         f"Default pipeline; data with no drift and with a slow {drift:g} rad drift on the measured beta (train "
         "and test; the generator's drift is a sine of 20-60 s period); identification without and with a "
         "per-experiment polynomial drift term (order 1 and 3). Test beta fit % and "
         "RMSE (rad): the model's own prediction, then corrected by Eq. 24-25 (0.1 Hz Butterworth) zero-phase "
         "and causal. The corrected figures use the measurement.", "",
         "| drift in data (rad) | drift term | alpha error | base fit % | base RMSE | zero-phase fit % | "
         "zero-phase RMSE | causal fit % | causal RMSE |", "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in rows:
        order = m["drift_order"]
        L.append(f"| {m['drift']:g} | {f'order {order}' if order >= 0 else 'off'} | {m['alpha_error']:+.4f} | "
                 f"{m['base_fit']:.2f} | {m['base_rmse']:.5f} | {m['zero_phase_fit']:.2f} | {m['zero_phase_rmse']:.5f} | "
                 f"{m['causal_fit']:.2f} | {m['causal_rmse']:.5f} |")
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
    return "\n".join(L)


def render_random_truth(r: StudyResult) -> str:
    """Recovery of random true parameters for every start condition."""
    st_, rows, res = r.settings, r.data["rows"], r.data["runs"]
    starts = st_["starts"]
    L = ["## Random truths, every start condition", "",
         f"{st_['seeds']} true parameter sets drawn uniformly inside the bounds (Table I, and ours on d and k); for each, "
         f"the paper's 8 experiments of {st_['duration']:g} s generated with 2048-count quantisation (no other noise) "
         "and every recording starting the same way: at rest after a 0 V lead-in (`rest`), at rest with the "
         "excitation from sample 0 (`input`, u[0] != 0), or cut 0.7-2 s into the run (`moving`: the history "
         "before the first sample unknown). The default pipeline on exp1-5, scored on exp6-8; it estimates the "
         "first-sample states of records that do not start at rest on its own. Targets: |alpha error| <= "
         "0.005, the other five within 2 %, held-out fit theta >= 99 %, beta >= 97 %.", "",
         "| start | draws | within parameter targets | held-out theta fit % | held-out beta fit % | worst alpha error "
         "| worst other error % | x0 estimated | identify s |", "|---|---:|---:|---|---|---:|---:|---:|---|"]
    for st in starts:
        rs = [x for x in res if x["start"] == st and "skipped" not in x]
        w, sk = rows[st], rows[st]["skipped"]
        L.append(f"| {st} | {len(rs)}{f' (+{sk} skipped)' if sk else ''} | {w['within']}/{len(rs)} | "
                 f"{_ms([x['test']['theta_fit'] for x in rs])} | {_ms([x['test']['beta_fit'] for x in rs])} | "
                 f"{w['worst_alpha']:.5f} | {w['worst_other_pct']:.3f} | {w['x0_estimated']}/{len(rs)} | "
                 f"{_ms([x['elapsed_s'] for x in rs], 1)} |")
    L += ["", "Held-out fits on both targets: " + ", ".join(f"{st} {rows[st]['fits_ok']}/{rows[st]['n']}" for st in starts)
          + ". Before the initial-state convention (issue 11), a record with u[0] != 0 gave alpha 0.987 for a "
          "true 0.908 and a 28 % off: the first sample's measured velocity was taken as the history's.", ""]
    return "\n".join(L)


def render_coverage(r: StudyResult) -> str:
    """How often the 95 % intervals of the Jacobian standard errors hold the truth."""
    rows = r.data["rows"]
    L = ["## Do the standard errors cover the truth?", "",
         f"{len(r.data['runs'])} true parameter sets drawn uniformly inside the bounds; the paper's 8 experiments of "
         f"{r.settings['duration']:g} s "
         f"with white measurement noise of {r.settings['noise']:g} rad on theta and beta (no quantisation), identified by the default "
         "command line (FOGWO + polish, Jacobian standard errors). For each parameter: how often the 95 % interval "
         "estimate +- 1.96 std holds the truth (ideal 95 %), and the spread of (estimate - truth) / std (ideal 1).", "",
         "| parameter | 95 % interval covers the truth | std of (error / standard error) | median standard error |",
         "|---|---:|---:|---:|"]
    for n, row in rows.items():
        cov, k = row["coverage"], row["n"]
        covered = int(round(cov * k)) if k else 0  # coverage is covered / k
        L.append(f"| {n} | {100 * cov:.0f} % ({covered}/{k}) | {row['z_std']:.2f} | {row['median_std']:.3g} |")
    L += ["", "With white noise the residuals are white and the linearised covariance is the right one; on a real "
          "machine the residuals are coloured (unmodelled dynamics, drift) and the same figure is optimistic: use "
          "`--uncertainty bootstrap` (re-fits over training experiments resampled with replacement) there.", ""]
    return "\n".join(L)


#: Study name -> its renderer (every study of :data:`furuta_model.studies.STUDIES`).
RENDERERS: dict[str, Callable[[StudyResult], str]] = {
    "ablation": render_ablation,
    "ts": render_ts,
    "alpha-sensitivity": render_alpha_sensitivity,
    "alpha-per-dataset": render_alpha_per_dataset,
    "bias": render_bias,
    "random-truth": render_random_truth,
    "coverage": render_coverage,
}


def render_study(result: StudyResult) -> str:
    """The Markdown section of one study (``study_NAME.md`` without its wall-time note)."""
    return RENDERERS[result.name](result)
