#!/usr/bin/env python
"""What limits the held-out figures of one plant model for both controllers: a diagnosis, it chooses nothing.

Usage (from the repository root, bags from ``furuta-import-csv --format qube``)::

    ./run python scripts/heldout_variation_real.py --config src/furuta_identifier/config/qube-servo2-both.yaml \\
          --bags bags/qube bags/qube2 --out results/heldout-variation      # about 80 s at a load of 2-3

The config's model is identified on its training runs of both controllers (``identify_real``, as
``scripts/cross_controller_real.py``'s last row), or of one with ``--train-on 1`` / ``2``; ``--fits
FILE`` reuses the ``fits.json`` of an earlier run of this script (with the same ``--train-on``). Then every held-out run is scored (closed loop theta / beta, servo
multiple shooting H = servo_horizon, pendulum H = pendulum_horizon) under

- **as fitted**: the fitted model as it is (the shipped model, fitted on both);
- **(i) own delay**: the input delay replaced by the run's own loop delay, measured without a model
  from the phase of the voltage-to-arm cross-spectrum over its excitation (4-16 s, 5-40 Hz;
  ``diagnose_real_controller2.loop_delay``): in the servo, in the closed loop and in the pendulum's
  fast-arm term (which reads the servo's delay);
- **(ii) day's spring**: the arm spring ``k_th`` refitted alone (everything else as fitted) on the
  config's training runs of the run's recording day (the date in its name), per protocol (closed
  loop, servo; the pendulum has no ``k_th``); with ``--train-on 1`` the second day's come from runs
  the fit did not see (what knowing that day's spring would give);
- **(iii) both**;
- **(iv) oracle**: every parameter refitted on the held-out run itself, from the fitted model (servo
  multiple shooting; the pendulum's parameters, its fast-arm term reading the servo's values as
  fitted; the closed loop through the config's curriculum). An upper bound of what a plant model of
  this structure could reach on that run, never a choice.

(i) and (iv) read the held-out run; they say what the figure would be if a new run's own values
were known, not what a model fitted on other runs can do. A second table refits one closed-loop
parameter at a time on the held-out run (``delay``, ``k_th``, ``u_off``, ``grav_off``; oracles too):
which one carries the gap. Last, whether a run tells its delay before it is scored, per run of both
controllers: (a) the same cross-spectrum over the lead-in (1-4 s) beside the excitation's; (b) two
model-based fits, the delay of least cost on a 0.5 ms grid (0-10 ms) with every other parameter as fitted, on
the run cut at the window's end: the closed loop restarted from the measured state every 0.1 s (the
pendulum zero from the run's lead-in) and the servo's multiple shooting driven by the logged
voltage, each over the lead-in and, as the estimator's check, over the excitation (4-16 s), where
(a) sees the late runs' longer delay, and the closed-loop fit per 2 s of the excitation (a delay that
changes within the run?); (c) the 5-8 Hz power of the pendulum angle and of the voltage
over the lead-in, where a longer loop delay rings (part 4 of the diagnosis). Writes
``OUT/heldout_variation.md`` and ``.json`` and ``OUT/fits.json``.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS = ("as fitted", "own delay", "day's spring", "both", "oracle")
LEAD_H = 50          # samples: restart horizon of the model-based delay fit (0.1 s)
SINGLE = ("delay", "k_th", "u_off", "grav_off")
DELAY_GRID = np.round(np.arange(0.0, 0.01001, 0.0005), 6)


def day_of(name: str) -> str:
    """The recording day in a run's name (``qube_20230915T...`` -> ``20230915``), else the name."""
    m = re.search(r"(\d{8})T", name)
    return m.group(1) if m else name


def truncated(e, t_end: float):
    """The run cut at ``t_end`` (a closed-loop fit over its beginning only)."""
    from furuta_model.experiment import Experiment

    n = min(e.n, int(round(t_end / e.ts)))
    cut = lambda v: None if v is None else v[:n]  # noqa: E731
    return Experiment(e.name, e.ts, e.u[:n], e.theta[:n], e.beta[:n], cut(e.omega), cut(e.beta_dot), e.x0,
                      source=e.source, extras={k: np.asarray(v)[:n] for k, v in e.extras.items()})


def fit_subset(proto, x, names, data, max_nfev=60):
    """``x`` with only ``names`` refitted by bounded least squares on ``data`` (the rest held; the
    project's one fitter, ``optimize.lsq.least_squares_fit``)."""
    from furuta_model.optimize.lsq import least_squares_fit

    idx = [proto.param_names.index(n) for n in names]
    base = np.array(x, dtype=float)

    def res(z):
        xx = base.copy()
        xx[idx] = z
        r = proto.residuals(xx, data)
        return np.where(np.isfinite(r), r, 1e3)

    sol = least_squares_fit(res, base[idx], proto.bounds[idx], x_scale="jac", max_nfev=max_nfev, interior=1e-9)
    out = base.copy()
    out[idx] = sol.x
    return out


def with_value(proto, x, **vals):
    x = np.array(x, dtype=float)
    for k, v in vals.items():
        if k in proto.param_names:
            x[proto.param_names.index(k)] = v
    return x


def score(sv, pe, cl, xs, xp, xc, run, servo_drive=True):
    """Closed loop theta / beta, servo theta, pendulum beta fit % of one run (pendulum with the servo's values)."""
    from furuta_model.protocols import evaluate

    c = evaluate(cl, xc, [run])[0]
    s = evaluate(sv, xs, [run])[0]
    p = evaluate(pe.with_servo(sv.to_dict(xs)) if servo_drive else pe, xp, [run])[0]
    return {"cl_theta": c.theta_fit, "cl_beta": c.beta_fit, "servo": s.theta_fit, "pendulum": p.beta_fit}


def oracle(cfg, sv, pe, cl, xs, xp, xc, run):
    """Every parameter refitted on ``run`` itself, from the fitted model (an upper bound, not a choice)."""
    from furuta_model.protocols import fit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fs = fit(sv, [run], x_init=xs)
        fp = fit(pe, [run], x_init=xp)  # its drive's servo values (the fast-arm term) as fitted, held
        x = xc
        for h in cfg.curriculum:
            x = fit(cl.with_horizon(h), [run], x_init=x, max_nfev=cfg.max_nfev).x
    return fs.x, fp.x, x


def lead_in_delay(cl, sv, xc, xs, run, window, kind):
    """The delay of least cost over ``window`` (the run truncated at its end, every other parameter as
    fitted), by ``kind``: ``"closed_loop"`` restarted from the measured state every LEAD_H samples, the
    pendulum zero from the run's lead-in; ``"servo"`` the arm's multiple shooting (H = sv.horizon)
    driven by the logged voltage."""
    from furuta_model.protocols import lead_in_means

    a, b = window
    e = truncated(run, b)
    if kind == "servo":
        proto = _window_protocol(sv, a, kind)
        x = np.array(xs, dtype=float)
    else:
        proto = _window_protocol(cl, a, kind)
        mb, mt, _ = lead_in_means(run, cl.lead_in)
        x = np.array(xc, dtype=float)
        i = proto.param_names.index("grav_off")
        x[i] = xc[cl.param_names.index("grav_off")] + mb - xc[cl.param_names.index("g_th")] * mt
    X = np.tile(x, (len(DELAY_GRID), 1))
    X[:, proto.param_names.index("delay")] = DELAY_GRID
    cost = proto.cost(X, [e]).sum(axis=1)
    j = int(np.argmin(cost))
    return float(DELAY_GRID[j]), cost


_PROTO_CACHE: dict = {}


def _window_protocol(p, start, kind):
    """``p`` (closed loop or servo shooting) from ``start`` s, no lead-in estimate; the closed loop
    restarted every LEAD_H samples."""
    from furuta_model.protocols import ClosedLoop, ShootingServo

    key = (id(p), start, kind)
    if key not in _PROTO_CACHE:
        if kind == "servo":
            _PROTO_CACHE[key] = ShootingServo(structure=p.structure, horizon=p.horizon, smoothing=p.smoothing,
                                              initial_angle=p.initial_angle, start_rate=p.start_rate, start_time=start)
        else:
            _PROTO_CACHE[key] = ClosedLoop(structure=p.structure, controller=p.controller, w_theta=p.w_theta,
                                           w_beta=p.w_beta, smoothing=p.smoothing, start_time=start
                                           ).with_horizon(LEAD_H)
    return _PROTO_CACHE[key]


def band_power(y, ts, band=(5.0, 8.0)):
    from scipy import signal

    f, P = signal.welch(y - np.mean(y), fs=1.0 / ts, nperseg=512)
    m = (f >= band[0]) & (f < band[1])
    return float(np.sum(P[m]) * (f[1] - f[0]))


def main(argv=None) -> int:
    from cross_controller_real import controller_groups
    from diagnose_real_controller2 import loop_delay
    from study_real_data import add_data_arguments, load_config, load_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.set_defaults(config=str(Path(__file__).resolve().parents[1] / "src/furuta_identifier/config/qube-servo2-both.yaml"))
    ap.add_argument("--fits", default=None, help="fits.json of an earlier run of this script (skip the identification)")
    ap.add_argument("--train-on", choices=("both", "1", "2"), default="both",
                    help="fit on the training runs of both controllers (the shipped model) or of one")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from furuta_model.protocols import identify_real

    cfg = load_config(args.config, "heldout_variation_real")
    if cfg is None:
        return 2
    t0 = time.perf_counter()
    train = load_runs(cfg, list(cfg.train), args.bags, args.data)
    test = load_runs(cfg, list(cfg.test), args.bags, args.data)
    groups, _ = controller_groups(train + test)
    ctl = {r.name: g for g, rs in groups.items() for r in rs}
    fit_on = train if args.train_on == "both" else [r for r in train if ctl[r.name] == args.train_on]
    sv, pe, cl = cfg.structures()
    if args.fits:
        fits = json.loads(Path(args.fits).read_text())
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            res = identify_real(fit_on, [], cfg)
        fits = {k: res.fits[k].params for k in ("servo", "pendulum", "closed_loop")}
    print(f"[{time.perf_counter() - t0:5.0f} s] model fitted on {len(fit_on)} training runs", flush=True)
    xs, xc = sv.x_init(fits["servo"]), cl.x_init(fits["closed_loop"])
    pe = pe.with_servo(fits["servo"])
    xp = pe.x_init(fits["pendulum"])
    # (i) each run's own delay, no model: the cross-spectrum phase over its excitation (and its lead-in)
    ld = {r["run"]: r for r in loop_delay({"all": train + test})}
    # (ii) the arm spring of each recording day, refitted alone on that day's training runs (the
    # config's: for a fit on one controller, the other day's come from runs the fit did not see)
    days = sorted({day_of(r.name) for r in train + test})
    kth = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for d in days:
            tr_d = [r for r in train if day_of(r.name) == d]
            kth[d] = {"closed_loop": float(fit_subset(cl, xc, ["k_th"], tr_d)[cl.param_names.index("k_th")]),
                      "servo": float(fit_subset(sv, xs, ["k_th"], tr_d)[sv.param_names.index("k_th")]),
                      "runs": len(tr_d)}
    print(f"[{time.perf_counter() - t0:5.0f} s] day's k_th: {kth}", flush=True)
    rows = []
    for run in test:
        d_run = ld[run.name]["4-16 s"]["delay_ms"] * 1e-3
        k = kth[day_of(run.name)]
        sets = {"as fitted": (xs, xp, xc),
                "own delay": (with_value(sv, xs, delay=d_run), xp, with_value(cl, xc, delay=d_run)),
                "day's spring": (with_value(sv, xs, k_th=k["servo"]), xp, with_value(cl, xc, k_th=k["closed_loop"])),
                "both": (with_value(sv, xs, delay=d_run, k_th=k["servo"]), xp,
                         with_value(cl, xc, delay=d_run, k_th=k["closed_loop"]))}
        sets["oracle"] = oracle(cfg, sv, pe, cl, xs, xp, xc, run)
        row = {"run": run.name, "controller": ctl[run.name], "day": day_of(run.name), "delay_ms": 1e3 * d_run,
               "oracle_delay_ms": 1e3 * float(sets["oracle"][2][cl.param_names.index("delay")]),
               "oracle_k_th": float(sets["oracle"][2][cl.param_names.index("k_th")])}
        for v, (a, b, c) in sets.items():
            row[v] = score(sv, pe, cl, a, b, c, run, servo_drive=v != "oracle")
        # which single parameter carries the closed-loop gap: each refitted alone on the run (oracles too)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            row["single"] = {}
            for n in SINGLE:
                from furuta_model.protocols import evaluate

                x1 = fit_subset(cl, xc, [n], [run])
                c1 = evaluate(cl, x1, [run])[0]
                row["single"][n] = {"value": float(x1[cl.param_names.index(n)]), "cl_theta": c1.theta_fit,
                                    "cl_beta": c1.beta_fit}
        rows.append(row)
        print(f"[{time.perf_counter() - t0:5.0f} s] {run.name}: " + "; ".join(
            f"{v} " + "/".join(f"{row[v][f]:.1f}" for f in ("cl_theta", "cl_beta", "servo", "pendulum"))
            for v in VARIANTS), flush=True)
    # does a run tell its delay before it is scored?
    lead = []
    for run in train + test:
        exc = (cl.lead_in[1], 16.0)
        dl, dx = (lead_in_delay(cl, sv, xc, xs, run, w, "closed_loop")[0] for w in (cl.lead_in, exc))
        sl, sx = (lead_in_delay(cl, sv, xc, xs, run, w, "servo")[0] for w in (cl.lead_in, exc))
        # the closed-loop fit per 2 s of the excitation: a delay that changes within the run?
        dw = [1e3 * lead_in_delay(cl, sv, xc, xs, run, (t, t + 2.0), "closed_loop")[0]
              for t in np.arange(exc[0], exc[1] - 1.0, 2.0)]
        k1, k2 = (int(round(t / run.ts)) for t in cl.lead_in)
        lead.append({"run": run.name, "controller": ctl[run.name], "role": "train" if run in fit_on else (
                     "train, not fitted" if run in train else "test"),
                     "spectral_lead_in_ms": ld[run.name]["1-4 s"]["delay_ms"],
                     "spectral_excitation_ms": ld[run.name]["4-16 s"]["delay_ms"],
                     "model_lead_in_ms": 1e3 * dl, "model_excitation_ms": 1e3 * dx,
                     "servo_lead_in_ms": 1e3 * sl, "servo_excitation_ms": 1e3 * sx, "model_2s_windows_ms": dw,
                     "lead_in_beta_5_8Hz_urad2": 1e6 * band_power(run.beta[k1:k2], run.ts),
                     "lead_in_u_5_8Hz_mV2": 1e6 * band_power(run.u[k1:k2], run.ts)})
    text = render(rows, lead, kth, fits, cfg, [r.name for r in fit_on])
    text += f"\n\n{time.perf_counter() - t0:.0f} s"
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "heldout_variation.md").write_text(text + "\n")
        (out / "heldout_variation.json").write_text(json.dumps({"trained_on": [r.name for r in fit_on],
                                                                 "rows": rows, "lead_in": lead, "k_th_by_day": kth,
                                                                 "fits": fits}, indent=1, default=float))
        (out / "fits.json").write_text(json.dumps(fits, indent=1))
        print(f"wrote {out / 'heldout_variation.md'}, .json and fits.json")
    return 0


def _cell(r):
    return f"{r['cl_theta']:.1f} / {r['cl_beta']:.1f} / {r['servo']:.1f} / {r['pendulum']:.2f}"


def render(rows, lead, kth, fits, cfg, fit_names=()) -> str:
    L = [f"Fitted on {len(fit_names)} of the config's training runs: delay {1e3 * fits['closed_loop']['delay']:.2f} ms (closed loop), "
         f"{1e3 * fits['servo']['delay']:.2f} ms (servo); k_th {fits['closed_loop']['k_th']:.3f} (closed loop), "
         f"{fits['servo']['k_th']:.3f} V/rad (servo). Each day's k_th refitted alone on its training runs: "
         + "; ".join(f"{d} ({k['runs']} runs) {k['closed_loop']:.3f} / {k['servo']:.3f}" for d, k in kth.items()), "",
         "Per held-out run: closed loop theta / beta / servo MS H=%d / pendulum MS H=%d fit %%" % (
             cfg.servo_horizon, cfg.pendulum_horizon), "",
         "| controller | run | own delay (ms) | " + " | ".join(VARIANTS) + " |",
         "|---|---|---|" + "---|" * len(VARIANTS)]
    for r in rows:
        L.append(f"| {r['controller']} | `{r['run']}` | {r['delay_ms']:.2f} | " + " | ".join(_cell(r[v]) for v in VARIANTS)
                 + " |")
    for g in sorted({r["controller"] for r in rows}):
        rr = [r for r in rows if r["controller"] == g]
        m = {v: {f: float(np.mean([r[v][f] for r in rr])) for f in rr[0][v]} for v in VARIANTS}
        L.append(f"| {g} | mean of {len(rr)} | | " + " | ".join(_cell(m[v]) for v in VARIANTS) + " |")
    L += ["", "Closed loop theta / beta fit % with one parameter refitted alone on the held-out run (an oracle "
          "each; its value in brackets)", "",
          "| controller | run | " + " | ".join(SINGLE) + " |", "|---|---|" + "---|" * len(SINGLE)]
    for r in rows:
        L.append(f"| {r['controller']} | `{r['run']}` | " + " | ".join(
            f"{r['single'][n]['cl_theta']:.1f} / {r['single'][n]['cl_beta']:.1f} ({r['single'][n]['value']:.4g})"
            for n in SINGLE) + " |")
    for g in sorted({r["controller"] for r in rows}):
        rr = [r for r in rows if r["controller"] == g]
        L.append(f"| {g} | mean of {len(rr)} | " + " | ".join(
            f"{np.mean([r['single'][n]['cl_theta'] for r in rr]):.1f} / "
            f"{np.mean([r['single'][n]['cl_beta'] for r in rr]):.1f}" for n in SINGLE) + " |")
    L += ["", "Does a run tell its delay before it is scored? (ms; model-based: closed loop restarted every "
          f"{LEAD_H} samples, delay of least cost on a {1e3 * DELAY_GRID[1]:g} ms grid, other parameters as fitted)", "",
          "| controller | role | run | cross-spectrum lead-in / excitation | closed loop lead-in / excitation | "
          "servo MS lead-in / excitation | closed loop per 2 s of the excitation | "
          "lead-in 5-8 Hz power: beta (urad^2) / u (mV^2) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in lead:
        L.append(f"| {r['controller']} | {r['role']} | `{r['run']}` | {r['spectral_lead_in_ms']:.2f} / "
                 f"{r['spectral_excitation_ms']:.2f} | {r['model_lead_in_ms']:.1f} / {r['model_excitation_ms']:.1f} | "
                 f"{r['servo_lead_in_ms']:.1f} / {r['servo_excitation_ms']:.1f} | "
                 + " ".join(f"{v:.1f}" for v in r["model_2s_windows_ms"]) + " | "
                 f"{r['lead_in_beta_5_8Hz_urad2']:.1f} / {r['lead_in_u_5_8Hz_mV2']:.1f} |")
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
