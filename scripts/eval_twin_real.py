"""The digital twin's figures on held-out real QUBE-Servo 2 runs (issue 13), through the streaming core.

    ./run furuta-identify --config src/furuta_identifier/config/qube-servo2.yaml \\
          --train bags/qube/<10 training runs> --test bags/qube/<6 held-out runs> --out results/qube-twin
    ./run python scripts/eval_twin_real.py --model results/qube-twin/result.json [--bags bags/qube] \\
          [--horizon 50] [--out results/qube-twin/twin.json]

Every held-out run of the model's ``config.test`` (or ``--runs``) is fed sample by sample, as the
identifier node does, to

* ``horizon`` mode (:class:`furuta_model.streaming.HorizonPredictor`, H samples, the run's controller
  in the loop inside each window): fit of y(t | t - H) against y(t), beside the naive baseline
  y(t - H) held, the number of predictions per measurement, fallbacks (diverged predictions);
* ``closed_loop`` mode (:class:`furuta_model.streaming.FreeRunPredictor` with the run's controller,
  started at ``--start`` s): the largest |beta error| over the whole run and the fits.

Fits are MATLAB's ``compare`` fit from ``--start`` (default 0.5 s, as the real-data tables) plus H.
Prints a table (per run, the mean and the worst run: the targets hold on every run) and the machine
load; ``--out`` writes the figures as JSON.

Settings are chosen on the model's training runs, never on the held-out ones: ``--split train`` runs
the same evaluation over ``config.train`` (docs/ros.md has the windows, iterations, disturbance models
and lead-in zeros compared that way). ``--window`` / ``--iterations`` (horizon mode), ``--cl-window``
(the free run), ``--disturbance NAME.. --disturbance-weight W`` (both), ``--lead-in-zero T_A T_B``
(each run's pendulum zero from its own lead-in, :func:`furuta_model.protocols.lead_in_means`);
``--predictor-lead-in``: the predictors' own lead-in (a model identified with ``closed_loop.lead_in``,
as the identifier node runs it): each run is fed from its first sample, the zero is estimated causally
over the lead-in and swapped in at its end (in closed loop the free run re-anchors there); without it the
predictors run the fitted constants throughout (``lead_in_zero=False``). ``--stage N`` runs the model
of the closed loop's N-th curriculum stage (a restart fit) instead of the
result's final one.

Is the estimator or the model the limit? ``--self-data QUANT`` replaces each run's angles (from
``--start`` on) by the model's own closed loop with the run's controller and references, quantised to
QUANT rad as the encoder does (the simulated controller sees the quantised angles too), and scores the
predictors on that: data the model fits exactly but for the quantisation. ``--true-start`` adds
``y(t | t - H)`` from the TRUE simulated state at ``t - H``. Horizon mode is then scored from the first
window wholly inside the simulated part (``--start`` + window + H).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np


def stream(pred, exp, k0: int = 0) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Feed an experiment to a predictor from sample k0 (:func:`furuta_model.streaming.feed`, as the node
    does); predicted theta, beta, count, p99 latency (s)."""
    from furuta_model.streaming import feed

    th, be, lat = [], [], []
    for _, p, dt in feed(pred, exp, k0):
        lat.append(dt)
        th.append(p.theta)
        be.append(p.beta)
    return np.array(th), np.array(be), len(th), float(np.percentile(lat, 99))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="result.json of furuta-identify --config qube-servo2.yaml")
    ap.add_argument("--bags", nargs="+", default=["bags/qube"],
                    help="directories of the imported runs (furuta-import-csv); each run is read from the first "
                         "that holds it (e.g. bags/qube bags/qube2 for both controllers)")
    ap.add_argument("--runs", nargs="*", default=None, help="run stems (default: the runs of --split)")
    ap.add_argument("--split", choices=("test", "train"), default="test",
                    help="the model's held-out runs (default) or its training runs (to choose settings on)")
    ap.add_argument("--horizon", type=int, default=50, help="H, samples")
    ap.add_argument("--window", type=int, default=None, help="horizon mode's state-estimation window, samples "
                    "(default: the predictor's)")
    ap.add_argument("--cl-window", type=int, default=None, help="closed_loop mode's window, samples (default: the "
                    "predictor's)")
    ap.add_argument("--iterations", type=int, default=None,
                    help="Gauss-Newton steps per sample of horizon mode (default: the predictor's)")
    ap.add_argument("--reanchor-tol", type=float, default=None, metavar="COUNTS",
                    help="horizon mode's re-anchor guard: a window fit worse than this RMS in encoder counts is "
                         "re-estimated from the cold start (default: the predictor's, DEFAULT_REANCHOR_TOL)")
    ap.add_argument("--no-reanchor", action="store_true", help="horizon mode without the re-anchor guard")
    ap.add_argument("--no-noise-model", action="store_true",
                    help="horizon mode with the plant model alone where the result.json carries a noise model "
                         "(scripts/fit_noise_model.py)")
    ap.add_argument("--any-controller", action="store_true",
                    help="diagnostic: apply the result's noise model also to runs of another controller than the "
                         "one it was fitted under (which the predictors refuse)")
    ap.add_argument("--disturbance", nargs="*", default=[], help="disturbances estimated beside the state "
                    "(furuta_model.streaming.DISTURBANCES: grav_off, u_off)")
    ap.add_argument("--disturbance-weight", type=float, default=None,
                    help="weight of the disturbance's random-walk prior (default: the predictor's)")
    ap.add_argument("--start", type=float, default=0.5, help="s: scoring (and the closed loop) start here")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--no-horizon", action="store_true")
    ap.add_argument("--open-loop", action="store_true",
                    help="horizon mode without the controller in the window: driven by the applied voltage")
    ap.add_argument("--lead-in-zero", nargs=2, type=float, default=None, metavar=("T_A", "T_B"),
                    help="each run's pendulum zero from its own lead-in [T_A, T_B) s, as the real protocols' "
                         "closed_loop.lead_in (furuta_model.protocols.lead_in_means): grav_off moves by the run's "
                         "lead-in zero less the training runs' mean (for a model fitted without a lead-in; one "
                         "fitted with it takes the run's own); applied from the start of the run, so before T_B "
                         "it is not causal")
    ap.add_argument("--predictor-lead-in", action="store_true",
                    help="the predictors take each run's zero from its lead-in themselves, causally, as the identifier "
                         "node does (a model with a lead-in rule; the closed loop is fed from the run's first sample)")
    ap.add_argument("--stage", type=int, default=None, metavar="N",
                    help="run the model of the closed loop's curriculum stage N (0-based: the restart fit at the N-th "
                         "horizon of closed_loop.curriculum, result.json's fits.closed_loop_stages[N]) instead of the "
                         "result's final model")
    ap.add_argument("--self-data", type=float, default=None, metavar="QUANT",
                    help="diagnostic: replace each run's angles from --start on by the model's own closed loop with "
                         "the run's controller, references and feed-forward (the simulated controller sees the angles "
                         "quantised to QUANT rad, the recorded angles are quantised so; 2*pi/2048 = 0.003068 is the "
                         "QUBE's encoder) and its applied voltage by the simulated one: what the predictors score on "
                         "data the model fits exactly")
    ap.add_argument("--true-start", action="store_true",
                    help="with --self-data: also y(t | t - H) from the TRUE simulated state at t - H (the controller's "
                         "filter states from the quantised angles, as any predictor has them): the estimator's share")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)

    from furuta_model.errors import FurutaError
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.csv_import import controller_of
    from furuta_model.io.results import load_model, model_from_dict, read_result
    from furuta_model.metrics import fit_percent, rmse
    from furuta_model.streaming import DEFAULT_DISTURBANCE_WEIGHT, FreeRunPredictor, HorizonPredictor

    try:
        model = load_model(a.model) if a.stage is None else _stage_model(read_result(a.model), a.stage, a.model,
                                                                           model_from_dict)
        runs = a.runs if a.runs else [Path(b).name for b in read_result(a.model)["config"][a.split]]
        if not runs:
            raise FurutaError(f"no runs: the model has no config.{a.split}; give --runs")
        H = a.horizon
        if a.predictor_lead_in and (a.lead_in_zero or model.lead_in is None):
            raise FurutaError("--predictor-lead-in needs a model identified with a lead-in rule (closed_loop.lead_in) "
                              "and no --lead-in-zero")
        rows = []
        zero = _lead_in_zero(model, read_result(a.model), a.bags, a.lead_in_zero) if a.lead_in_zero else None
        base = model
        for stem in runs:
            exp = read_experiment(_bag(a.bags, stem))
            if zero is not None:
                model = zero(exp)
            ctrl = controller_of(exp) or (None if model.controller is None else _ctrl(model.controller))
            k0 = int(round(a.start / exp.ts))
            truth = None
            if a.self_data is not None:
                exp, truth = _self_data(model, exp, ctrl, k0, a.self_data)
            dist = {"disturbance": tuple(a.disturbance), "lead_in_zero": a.predictor_lead_in}
            if a.disturbance_weight is not None:
                dist["disturbance_weight"] = a.disturbance_weight
            # the run's largest pendulum swing from the upright (scored samples): how far out the model is taken
            row = {"run": stem, "n_measurements": exp.n,
                   "max_swing_deg": math.degrees(float(np.max(np.abs(exp.beta[k0:] - math.pi))))}
            hp = fp = None
            if not a.no_horizon:
                opt = {k: v for k, v in (("window", a.window), ("iterations", a.iterations),
                                         ("reanchor_tol", a.reanchor_tol)) if v is not None}
                if a.no_reanchor:
                    opt["reanchor_tol"] = None
                if a.no_noise_model:
                    opt["noise_model"] = None
                elif a.any_controller and model.noise_models:
                    same_h = [m for m in model.noise_models if m.horizon == H]
                    if same_h:
                        opt["noise_model"] = dataclasses.replace(same_h[0], controller=None)
                hp = HorizonPredictor(model, horizon=H, controller=None if a.open_loop else ctrl, **opt, **dist)
                # on --self-data a window reaching back before the start would fit the measured lead into the
                # simulated run (a splice no model follows): scored from the first window wholly simulated
                k_score = k0 + (hp.window if truth is not None else 0)
                row.update(_horizon_row(exp, hp, k_score, H))
            if not a.no_closed_loop and ctrl is not None:
                opt = {} if a.cl_window is None else {"window": a.cl_window}
                fp = FreeRunPredictor(model, controller=ctrl, **opt, **dist)
                k_feed = 0 if a.predictor_lead_in else k0  # the predictor's lead-in needs the run from its start
                cth, cbe, _, _ = stream(fp, exp, k_feed)
                cth, cbe = cth[k0 - k_feed:], cbe[k0 - k_feed:]
                y_th, y_be = exp.theta[k0:], exp.beta[k0:]
                row.update({"closed_loop.theta_fit": fit_percent(y_th, cth, transient=0),
                            "closed_loop.beta_fit": fit_percent(y_be, cbe, transient=0),
                            "closed_loop.max_abs_beta_err_deg": float(np.max(np.abs(y_be - cbe))) * 180 / math.pi,
                            "closed_loop.max_abs_beta_err_at_s": (k0 + int(np.argmax(np.abs(y_be - cbe)))) * exp.ts,
                            "closed_loop.resets": fp.n_resets, "closed_loop.window": fp.window})
            if truth is not None and a.true_start:
                row.update(_true_start_row(model, exp, ctrl, truth, k_score if hp is not None else k0 + 1, H))
            if a.predictor_lead_in:
                used = [pr for pr in (hp, fp) if pr is not None]
                row["grav_off_shift_deg"] = math.degrees(used[0].lead_in_values.get("grav_off", base.params["grav_off"])
                                                         - base.params["grav_off"])
                row["lead_in_swaps"] = sum(pr.n_lead_in_swaps for pr in used)
            if zero is not None:
                row["grav_off_shift_deg"] = math.degrees(model.params["grav_off"] - base.params["grav_off"])
            rows.append(row)
            print(_line(row), flush=True)
        model = base
    except (FurutaError, OSError, KeyError) as e:
        print(f"eval_twin_real: error: {e}", file=sys.stderr)
        return 1
    keys = [k for k in rows[0] if k not in ("run", "noise_model")]
    mean = {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}
    print(_line({"run": f"mean of {len(rows)}", **mean}))
    # the targets hold on every run: the worst run of each figure (lowest fit, largest error)
    larger_is_worse = ("fallbacks", "reanchors", "reanchor_checks", "closed_loop.resets", "max_swing_deg")
    worst = {k: float((np.max if ("err_deg" in k or "rmse" in k or k in larger_is_worse) else np.min)(
        [r[k] for r in rows if k in r])) for k in keys}
    print(_line({"run": "worst run", **worst}))
    load = os.getloadavg()[0]
    weight = DEFAULT_DISTURBANCE_WEIGHT if a.disturbance_weight is None else a.disturbance_weight
    print(f"horizon H = {H} samples, window {rows[0].get('window', '-')}, iterations {rows[0].get('iterations', '-')}; "
          f"closed loop window {rows[0].get('closed_loop.window', '-')}; disturbance "
          f"{'+'.join(a.disturbance) or 'none'}{f' (weight {weight:g})' if a.disturbance else ''}, "
          f"{'driven by the applied voltage' if a.open_loop else 'the run controller in the loop'}, "
          f"{'with the noise model' if rows[0].get('noise_model') else 'the plant model alone'}; "
          f"model {model.describe()}; load (1 min) {load:.2f}")
    if a.self_data is not None:
        print(f"on the model's own closed loop (--self-data {a.self_data:g} rad), not the measured angles"
              + ("; true-start fits " + " / ".join(f"{mean[k]:.2f} ({worst[k]:.2f})" for k in
                                                  ("true_start.theta_fit", "true_start.beta_fit")) if a.true_start else ""))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"rows": rows, "mean": mean, "worst": worst, "split": a.split, "horizon": H,
                                           "window": rows[0].get("window"), "iterations": rows[0].get("iterations"),
                                           "closed_loop_window": rows[0].get("closed_loop.window"),
                                           "disturbance": a.disturbance, "disturbance_weight": weight,
                                           "stage": a.stage, "lead_in_zero": a.lead_in_zero,
                                           "predictor_lead_in": a.predictor_lead_in, "start": a.start,
                                           "model": str(a.model), "self_data": a.self_data, "load_avg_1min": load}, indent=1) + "\n")
        print(f"wrote {a.out}")
    return 0


def _horizon_row(exp, hp, k0: int, H: int) -> dict:
    """Horizon mode's figures on one run: fits of y(t | t - H) from ``k0 + H`` beside the naive y(t - H)."""
    from furuta_model.metrics import fit_percent, rmse

    th, be, n_pred, p99 = stream(hp, exp)
    s = slice(k0 + H, exp.n)
    sb = slice(k0, exp.n - H)
    return {"n_predictions": n_pred, "fallbacks": hp.n_fallbacks, "reanchors": hp.n_reanchors,
            "reanchor_checks": hp.n_reanchor_checks, "window": hp.window, "iterations": hp.iterations,
            "noise_model": hp.noise_model is not None,
            "horizon.theta_fit": fit_percent(exp.theta[s], th[s], transient=0),
            "horizon.beta_fit": fit_percent(exp.beta[s], be[s], transient=0),
            "naive.theta_fit": fit_percent(exp.theta[s], exp.theta[sb], transient=0),
            "naive.beta_fit": fit_percent(exp.beta[s], exp.beta[sb], transient=0),
            "horizon.max_abs_beta_err_deg": float(np.max(np.abs(exp.beta[s] - be[s]))) * 180 / math.pi,
            "horizon.theta_rmse_deg": rmse(exp.theta[s], th[s], transient=0) * 180 / math.pi,
            "horizon.beta_rmse_deg": rmse(exp.beta[s], be[s], transient=0) * 180 / math.pi,
            "horizon.core_p99_ms": 1e3 * p99}


def _self_data(model, exp, ctrl, k0: int, quant: float):
    """The run with its angles from ``k0`` on replaced by the model's own closed loop (``--self-data``):
    the simulated controller on angles quantised to ``quant``, the recorded angles quantised, the applied
    voltage the simulated one. Returns the experiment and the true states ``(n, 4)`` (NaN before ``k0``)."""
    from furuta_model.plant import make_plant

    plant = make_plant(model, controller=ctrl)
    x = exp.extras
    tt, ta, ff = (np.ascontiguousarray(x[n], dtype=np.float64) for n in ("target_theta", "target_alpha", "feedforward"))
    run = ctrl.run(exp.theta, exp.beta - math.pi, ts=exp.ts, target_theta=tt, target_alpha=ta, feedforward=ff)
    F = (run.d_theta[k0 - 1], (exp.theta - tt)[k0 - 1], run.d_alpha[k0 - 1], (exp.beta - math.pi - ta)[k0 - 1])
    g, c = ctrl.filter_coefficients(exp.ts)
    n = exp.n
    th, be, ub = np.empty(n), np.empty(n), np.empty(n)
    d = np.gradient
    x0 = (exp.theta[k0], float(d(exp.theta, exp.ts)[k0]), exp.beta[k0], float(d(exp.beta, exp.ts)[k0]))
    ok = plant._kr.closed_loop_sim(plant.p, ff, tt, ta, np.ascontiguousarray(exp.u, dtype=np.float64), *map(float, x0),
                                   k0, ctrl.kp_theta, ctrl.kd_theta, ctrl.kp_alpha, ctrl.kd_alpha, g, c, *map(float, F),
                                   ctrl.u_max, exp.ts, th, be, ub, quant)
    if not ok:
        raise FurutaError(f"{exp.name}: the model's own closed loop diverged")
    q = (lambda v: np.round(v / quant) * quant) if quant > 0 else (lambda v: v)
    sth = np.concatenate([exp.theta[:k0], q(th[k0:])])
    sbe = np.concatenate([exp.beta[:k0], q(be[k0:]) if quant <= 0 else math.pi + q(be[k0:] - math.pi)])
    su = np.concatenate([exp.u[:k0], ub[k0:]])
    truth = np.full((n, 4), np.nan)
    truth[k0:, 0], truth[k0:, 2] = th[k0:], be[k0:]
    truth[k0 + 1:, 1] = np.diff(th[k0:]) / exp.ts  # the scheme's own: theta[k+1] = theta[k] + Ts omega[k+1]
    truth[k0 + 1:, 3] = np.diff(be[k0:]) / exp.ts
    new = dataclasses.replace(exp, u=su, theta=sth, beta=sbe, omega=None, beta_dot=None)
    return new, truth


def _true_start_row(model, exp, ctrl, truth, k0: int, H: int) -> dict:
    """``y(t | t - H)`` from the true state at ``t - H`` (``--true-start``), the filter states from the recorded
    (quantised) angles; fits from ``k0 + H`` (``k0`` > the simulation's start: the horizon rows' samples)."""
    from furuta_model.metrics import fit_percent
    from furuta_model.plant import make_plant

    plant = make_plant(model, controller=ctrl)
    x = exp.extras
    tt, ta, ff = (np.ascontiguousarray(x[n], dtype=np.float64) for n in ("target_theta", "target_alpha", "feedforward"))
    run = ctrl.run(exp.theta, exp.beta - math.pi, ts=exp.ts, target_theta=tt, target_alpha=ta, feedforward=ff)
    e_th, e_al = exp.theta - tt, exp.beta - math.pi - ta
    g, c = ctrl.filter_coefficients(exp.ts)
    u = np.ascontiguousarray(exp.u, dtype=np.float64)
    D = plant.delay_samples
    pt, pb = np.full(exp.n, np.nan), np.full(exp.n, np.nan)
    th, be, ub = np.empty(D + H + 1), np.empty(D + H + 1), np.empty(D + H + 1)
    for t in range(k0 + H, exp.n):
        s = t - H
        i0, i1 = s - D, t + 1
        plant._kr.closed_loop_sim(plant.p, ff[i0:i1], tt[i0:i1], ta[i0:i1], u[i0:i1], *map(float, truth[s]), D,
                                  ctrl.kp_theta, ctrl.kd_theta, ctrl.kp_alpha, ctrl.kd_alpha, g, c,
                                  float(run.d_theta[s - 1]), float(e_th[s - 1]), float(run.d_alpha[s - 1]),
                                  float(e_al[s - 1]), ctrl.u_max, exp.ts, th, be, ub, 0.0)
        pt[t], pb[t] = th[-1], be[-1]
    sl = slice(k0 + H, exp.n)
    return {"true_start.theta_fit": fit_percent(exp.theta[sl], pt[sl], transient=0),
            "true_start.beta_fit": fit_percent(exp.beta[sl], pb[sl], transient=0)}


def _stage_model(result: dict, n: int, source: str, model_from_dict):
    """The model of the closed loop's curriculum stage ``n`` (``--stage``): the result with the stage's
    fitted parameters in place of the final ones (the parameters it does not fit are the same)."""
    from furuta_model.errors import FurutaError

    stages = (result.get("fits") or {}).get("closed_loop_stages") or []
    if not 0 <= n < len(stages):
        raise FurutaError(f"--stage {n}: the result has {len(stages)} closed-loop curriculum stages")
    horizon = (stages[n].get("structure") or {}).get("horizon")
    return model_from_dict({**result, "params": stages[n]["params"]},
                           source=f"{source}, closed-loop stage {n} (restart horizon {horizon})")


def _lead_in_zero(model, result: dict, bags: str, window):
    """Per run, the model with its pendulum zero from the run's lead-in (``--lead-in-zero``)."""
    from furuta_model.errors import FurutaError
    from furuta_model.io.bags import read_experiment
    from furuta_model.protocols import lead_in_means

    if model.structure != "physical" or "grav_off" not in model.params:
        raise FurutaError("--lead-in-zero needs a physical model with the gravity offset (grav_off)")
    g_th = float(model.params.get("g_th", 0.0))

    def z(exp) -> float:  # the balanced pendulum's zero over the lead-in, less the base tilt's share
        mb, mt, _ = lead_in_means(exp, window)
        return mb - g_th * mt

    if result.get("protocol", {}).get("lead_in") is not None:
        ref = 0.0  # fitted with per-run lead-in zeros: grav_off is already the correction to them
    else:
        ref = float(np.mean([z(read_experiment(_bag(bags, Path(b).name))) for b in result["config"]["train"]]))

    def shifted(exp):
        v = dict(model.params)
        v["grav_off"] += z(exp) - ref
        return dataclasses.replace(model, params=v)

    return shifted


def _bag(dirs, stem: str) -> Path:
    """The run ``stem`` in the first of the bag directories ``dirs`` that holds it (else in the first)."""
    for d in dirs:
        if (Path(d) / stem).exists():
            return Path(d) / stem
    return Path(dirs[0]) / stem


def _ctrl(d):
    from furuta_model.controller import PDController

    return PDController.from_mapping(d)


def _line(r: dict) -> str:
    def g(k: str, nd: int = 2) -> str:
        v = r.get(k)
        return "-" if v is None else f"{v:.{nd}f}"

    return (f"{r['run']:<36} horizon theta {g('horizon.theta_fit')} beta {g('horizon.beta_fit')} "
            f"(RMSE {g('horizon.theta_rmse_deg', 3)} / {g('horizon.beta_rmse_deg', 3)} deg) "
            f"(naive {g('naive.theta_fit')} / {g('naive.beta_fit')}), predictions {g('n_predictions', 0)}/"
            f"{g('n_measurements', 0)}, fallbacks {g('fallbacks', 0)}, re-anchors {g('reanchors', 0)} "
            f"({g('reanchor_checks', 0)} checked) | closed loop theta {g('closed_loop.theta_fit')} "
            f"beta {g('closed_loop.beta_fit')} max |beta err| {g('closed_loop.max_abs_beta_err_deg')} deg")


if __name__ == "__main__":
    sys.exit(main())
