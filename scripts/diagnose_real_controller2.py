#!/usr/bin/env python
"""What the second controller's runs show that no plant model predicts (docs/real-data.md, issue 14).

Usage (from the repository root, bags from ``furuta-import-csv --format qube``)::

    ./run python scripts/diagnose_real_controller2.py --bags bags/qube bags/qube2 [--out results/c2-diagnosis]

Five parts, on the runs of both data sets (about 1 min):

1. **Holding voltage against arm angle** in the quiet phases (1-4 s and 16.5-20 s, no excitation): the
   mean applied voltage and the mean arm angle of each phase, regressed across phases per data set.
   Static balance of the arm says ``u = k_th theta - u_off`` within the dry-friction band, whatever
   the controller: the slope is the arm's position-dependent torque.
2. **The closed-loop beta error is a constant per run**: every run simulated in the loop with its own
   controller at the closed-loop estimate of ``--fit`` (a ``real_data.json`` or
   ``cross_controller.json``; default: fitted here on the config's controller-1 training runs);
   per run the mean beta error and the fit with that mean removed.
3. **The protocols' own floor at each controller's signal level**: noise-free runs made by that
   model in closed loop with each data set's controller and references, exact and encoder-quantised,
   then multiple shooting of the pendulum scored at the true parameters and fitted on 3 and scored on
   3 of them, with each window start rate (``central``, the smoothed derivative; ``integrator``, the
   rate the semi-implicit Euler step carries) and, with the integrator's rate, each fast-arm term
   (``pendulum_fast_arm``: the arm's motion above the drive's cut-off, from the encoder or from the
   voltage), beside the servo's. The structure is exact there, so
   what is missing to 100 % is the protocol's (start states, smoothed drive) and, quantised, the
   encoder's: the last column is the fit of the exact model angle against its quantised copy, the
   ceiling no prediction scored against encoder counts can pass.
4. **Ringing**: per run, during the excitation (4-16 s), the 5-8 Hz power of the measured and of the
   simulated beta and plant input (Welch), and where the closed-loop beta error's power lies (share
   above 6 Hz). A run whose real loop rings where the model does not shows measured above simulated.
   The last column simulates the same run with the input delay set to 2, 4 and 6 ms (the other
   parameters as estimated): how much loop delay the measured ringing corresponds to.
5. **Loop delay from the data alone**: per run of both controllers, the delay from the applied voltage
   to the arm angle, from the phase of their cross-spectrum at 5-40 Hz (where the arm is a double
   integrator), over the lead-in (1-4 s) and over the excitation (4-16 s), with the mean coherence.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

QUIET = ((1.0, 4.0), (16.5, 20.0))


def holding_voltage(groups):
    from furuta_model.io.csv_import import controller_of

    out = {}
    for g, runs in groups.items():
        pts = []
        for e in runs:
            for a, b in QUIET:
                k = slice(int(a / e.ts), min(int(b / e.ts), e.n))
                pts.append((float(np.mean(e.theta[k])), float(np.mean(e.u[k]))))
        P = np.array(pts)
        A = np.column_stack([np.ones(len(P)), P[:, 0]])
        c, *_ = np.linalg.lstsq(A, P[:, 1], rcond=None)
        out[g] = {"controller": controller_of(runs[0]).as_dict(), "phases": len(P), "offset_V": float(c[0]),
                  "slope_V_per_rad": float(c[1]), "residual_V": float(np.std(P[:, 1] - A @ c))}
    return out


def beta_offsets(cl, x, groups, lead_in):
    from furuta_model.metrics import fit_percent
    from furuta_model.protocols import lead_in_means

    i_g, i_t = cl.param_names.index("grav_off"), cl.param_names.index("g_th")
    rows = []
    for g, runs in groups.items():
        for e in runs:
            th, be, _, ok = cl.simulate(x, e)
            k = int(round(cl.start_time / e.ts))
            err = be[k:] - e.beta[k:]
            # the same run with its own zero from its lead-in (no fit), scored after the lead-in
            mb, mt, _ = lead_in_means(e, lead_in)
            x2 = np.array(x, dtype=float)
            x2[i_g] = mb - x2[i_t] * mt
            _, be2, _, _ = cl.simulate(x2, e)
            rows.append({"controller": g, "run": e.name, "beta_fit": float(fit_percent(e.beta, be, ts=e.ts,
                                                                                   transient=cl.start_time)),
                         "mean_beta_error_mrad": float(1e3 * np.mean(err)),
                         "beta_fit_without_mean": float(fit_percent(e.beta, be - np.mean(err), ts=e.ts,
                                                                    transient=cl.start_time)),
                         "beta_std_mrad": float(1e3 * np.std(e.beta[k:])),
                         "lead_in_zero_mrad": float(1e3 * x2[i_g]),
                         "beta_fit_after_lead_in": float(fit_percent(e.beta, be, ts=e.ts, transient=lead_in[1])),
                         "beta_fit_own_zero": float(fit_percent(e.beta, be2, ts=e.ts, transient=lead_in[1]))})
    return rows


def protocol_floor(cfg, cl, x, groups):
    from furuta_model.experiment import Experiment
    from furuta_model.protocols import evaluate, fit

    from furuta_model.metrics import fit_percent
    from furuta_model.protocols import FAST_ARM, START_RATES

    sv, _, _ = cfg.structures()
    # every start rate without the fast-arm term, then the integrator's with each fast-arm term, all at
    # the drive's cut-off (accel_cutoff); last, the config's own pendulum protocol (its pendulum_cutoff)
    c12 = dataclasses.replace(cfg, smoothing=dataclasses.replace(cfg.smoothing, pendulum_cutoff=None))
    pes = {sr: dataclasses.replace(c12, pendulum_start_rate=sr, pendulum_fast_arm="none").structures()[1]
           for sr in START_RATES}
    for fa in FAST_ARM[1:]:
        pes[f"integrator_{fa}"] = dataclasses.replace(c12, pendulum_start_rate="integrator",
                                                      pendulum_fast_arm=fa).structures()[1]
    pes["config"] = cfg.structures()[1]
    q = 2 * math.pi / 2048
    out = {}
    for g, runs in groups.items():
        for quant in (False, True):
            syn, exact = [], []
            for e in runs[:6]:
                th, be, ub, ok = cl.simulate(x, e)
                k = int(round(cl.start_time / e.ts))
                th[:k], be[:k], ub[:k] = e.theta[:k], e.beta[:k], e.u[:k]
                exact.append(be.copy())
                if quant:
                    th, be = q * np.round(th / q), q * np.round(be / q)
                syn.append(Experiment(e.name, e.ts, ub, th, be, source=e.source, extras=e.extras))
            row = {"beta_std_mrad": float(1e3 * np.mean([np.std(s.beta[int(round(sv.start_time / s.ts)):])
                                                          for s in syn])),
                   "ceiling": float(np.mean([fit_percent(s.beta, b, ts=s.ts, transient=sv.start_time)
                                             for s, b in zip(syn, exact)]))}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                fs = fit(sv, syn[:3])
                vs = evaluate(sv, fs.x, syn[3:])
                truth = dict(zip(cl.param_names, x))
                for sr, pe in pes.items():
                    # the voltage term reads the servo's gain: the truth's, and the servo fit's (as identify_real)
                    pt = pe.with_servo(truth)
                    row[f"pendulum_truth_{sr}"] = float(np.mean([s.beta_fit for s in evaluate(pt, pt.x_init(truth),
                                                                                                syn)]))
                    pf_ = pe.with_servo(fs.params)
                    vp = evaluate(pf_, fit(pf_, syn[:3]).x, syn[3:])
                    row[f"pendulum_ms_{sr}"] = float(np.mean([s.beta_fit for s in vp]))
                    if sr == "integrator":  # the baseline from the accel_cutoff start states
                        row["pendulum_baseline"] = float(np.mean([s.beta_fit_baseline for s in vp]))
            row["servo_ms"] = float(np.mean([s.theta_fit for s in vs]))
            row["servo_baseline"] = float(np.mean([s.theta_fit_baseline for s in vs]))
            out[f"{g}{' quantised' if quant else ' exact'}"] = row
    return out


def loop_delay(groups, windows=((1.0, 4.0), (4.0, 16.0)), band=(5.0, 40.0), nperseg=256):
    """Per run, the delay from the applied voltage to the arm angle, read off the phase of their
    cross-spectrum: above a few Hz the arm is a double integrator (its pole a ~ -1 s^-1), so
    theta / u = b e^(-s delay) / s^2 has the phase -pi - w delay. A coherence-weighted least-squares
    slope over ``band``, per window (the lead-in and the excitation), with the mean coherence there.
    No model, no fit: the data's own measure of the loop's actuation delay."""
    from scipy import signal

    rows = []
    for g, runs in groups.items():
        for e in runs:
            fs = 1.0 / e.ts
            row = {"controller": g, "run": e.name}
            for a, b in windows:
                k = slice(int(round(a * fs)), min(int(round(b * fs)), e.n))
                u, th = signal.detrend(e.u[k]), signal.detrend(e.theta[k])
                f, pxy = signal.csd(u, th, fs=fs, nperseg=nperseg)
                _, pxx = signal.welch(u, fs=fs, nperseg=nperseg)
                _, pyy = signal.welch(th, fs=fs, nperseg=nperseg)
                m = (f >= band[0]) & (f <= band[1])
                coh = np.abs(pxy[m]) ** 2 / (pxx[m] * pyy[m])
                w = 2.0 * np.pi * f[m]
                lag = np.mod(-(np.angle(pxy[m]) + np.pi) + np.pi, 2.0 * np.pi) - np.pi  # w delay, wrapped
                row[f"{a:g}-{b:g} s"] = {"delay_ms": float(1e3 * np.sum(coh * lag * w) / np.sum(coh * w * w)),
                                         "coherence": float(np.mean(coh))}
            rows.append(row)
    return rows


def ringing(cl, x, groups, band=(5.0, 8.0), window=(4.0, 16.0), delays=(0.002, 0.004, 0.006)):
    from scipy import signal as sg

    i_d = cl.param_names.index("delay")
    rows = []
    for g, runs in groups.items():
        for e in runs:
            th, be, ub, ok = cl.simulate(x, e)
            k = slice(int(round(window[0] / e.ts)), int(round(window[1] / e.ts)))
            fs = 1.0 / e.ts

            def power(y):
                f, P = sg.welch(y - np.mean(y), fs=fs, nperseg=1024)
                return f, P

            f, Pm = power(e.beta[k])
            _, Ps = power(be[k])
            _, Um = power(e.u[k])
            _, Us = power(ub[k])
            _, Pe = power(be[k] - e.beta[k])
            m = (f >= band[0]) & (f < band[1])
            by_delay = []
            for dl in delays:
                xd = np.array(x, dtype=float)
                xd[i_d] = dl
                _, bd, _, _ = cl.simulate(xd, e)
                by_delay.append(float(np.sum(power(bd[k])[1][m])))
            rows.append({"beta_band_simulated_by_delay": dict(zip([f"{1e3 * v:g} ms" for v in delays], by_delay)),"controller": g, "run": e.name, "beta_band_measured": float(np.sum(Pm[m])),
                         "beta_band_simulated": float(np.sum(Ps[m])), "u_band_measured": float(np.sum(Um[m])),
                         "u_band_simulated": float(np.sum(Us[m])),
                         "error_share_above_6Hz": float(np.sum(Pe[f >= 6.0]) / np.sum(Pe)),
                         "error_peak_Hz": float(f[np.argmax(Pe)])})
    return rows


def main(argv=None) -> int:
    from cross_controller_real import controller_groups
    from study_real_data import add_data_arguments, load_config, load_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.set_defaults(config=str(Path(__file__).resolve().parents[1] / "src/furuta_identifier/config/qube-servo2-both.yaml"))
    ap.add_argument("--fit", default=None, help="real_data.json or cross_controller.json (first row) to take the "
                                                "closed-loop estimate from; default: fit on controller 1's training runs")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from furuta_model.protocols import identify_real

    cfg = load_config(args.config, "diagnose_real_controller2")
    if cfg is None:
        return 2
    t0 = time.perf_counter()
    runs = load_runs(cfg, list(cfg.train) + list(cfg.test), args.bags, args.data)
    groups, _ = controller_groups(runs)
    # read the runs as one shared pendulum zero would (the config's lead-in estimates off, scored from
    # start_time); the lead-in columns show what each run's own zero from its lead-in changes
    lead_in = cfg.lead_in or (1.0, 4.0)
    cfg = dataclasses.replace(cfg, lead_in=None, lead_in_estimate=())
    _, _, cl = cfg.structures()
    if args.fit:
        d = json.loads(Path(args.fit).read_text())
        params = d["rows"][0]["params"] if "rows" in d else d["fits"]["closed_loop"]["params"]
        src = args.fit
    else:
        g1 = {r.name for r in groups["1"]}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            res = identify_real([r for r in runs if r.name in g1 and r.name in cfg.train], [], cfg)
        params, src = res.fits["closed_loop"].params, "fitted here on controller 1's training runs"
    x = cl.x_init(params)
    hv = holding_voltage(groups)
    bo = beta_offsets(cl, x, groups, lead_in)
    pf = protocol_floor(cfg, cl, x, groups)
    rg = ringing(cl, x, {g: r for g, r in groups.items() if g != "1"})
    ld = loop_delay(groups)
    L = ["## 1. Holding voltage against arm angle (quiet phases, every run)", "",
         "| controller | phases | mean u = offset + slope theta: offset (V) | slope (V/rad) | scatter (V) |",
         "|---|---|---|---|---|"]
    for g, h in hv.items():
        L.append(f"| {g} | {h['phases']} | {h['offset_V']:+.3f} | {h['slope_V_per_rad']:.3f} | {h['residual_V']:.3f} |")
    L += ["", f"## 2. Closed-loop beta error per run (estimate: {src})", "",
          "| controller | run | beta fit % | mean beta error (mrad) | beta fit % without that mean | beta std (mrad) | "
          f"zero from the lead-in {lead_in[0]:g}-{lead_in[1]:g} s (mrad) | beta fit % from {lead_in[1]:g} s: shared zero "
          "/ the run's lead-in zero |",
          "|---|---|---|---|---|---|---|---|"]
    for r in bo:
        L.append(f"| {r['controller']} | `{r['run']}` | {r['beta_fit']:.1f} | {r['mean_beta_error_mrad']:+.2f} | "
                 f"{r['beta_fit_without_mean']:.1f} | {r['beta_std_mrad']:.1f} | {r['lead_in_zero_mrad']:+.2f} | "
                 f"{r['beta_fit_after_lead_in']:.1f} / {r['beta_fit_own_zero']:.1f} |")
    for g in groups:
        rr = [r for r in bo if r["controller"] == g]
        L.append(f"| {g} | mean | {np.mean([r['beta_fit'] for r in rr]):.1f} | "
                 f"RMS {np.sqrt(np.mean([r['mean_beta_error_mrad'] ** 2 for r in rr])):.2f} | "
                 f"{np.mean([r['beta_fit_without_mean'] for r in rr]):.1f} | "
                 f"{np.mean([r['beta_std_mrad'] for r in rr]):.1f} | "
                 f"{min(r['lead_in_zero_mrad'] for r in rr):.1f} to {max(r['lead_in_zero_mrad'] for r in rr):.1f} | "
                 f"{np.mean([r['beta_fit_after_lead_in'] for r in rr]):.1f} / "
                 f"{np.mean([r['beta_fit_own_zero'] for r in rr]):.1f} |")
    L += ["", "## 3. The protocols' floor: noise-free runs of the model itself (exact or quantised angles)", "",
          "Pendulum MS H=50 % at the true parameters and fitted on 3 / scored on 3, per window start rate "
          "(no fast-arm term), then the integrator's with the fast-arm term from the encoder and from the voltage, and the config's own; "
          "servo MS H=100 % fitted on 3 / scored on 3; ceiling = the exact angle scored against the data.", "",
          f"| controller, angles | pendulum at truth: central / integrator / + fast arm measured / voltage "
          f"({cfg.smoothing.accel_cutoff:g} Hz) / the config's ({cfg.smoothing.for_pendulum().accel_cutoff:g} Hz) | "
          "pendulum fitted: the same five (baseline) | servo fitted (baseline) | ceiling | beta std (mrad) |",
          "|---|---|---|---|---|---|"]
    cols = ("central", "integrator", "integrator_measured", "integrator_voltage", "config")
    for g, f in pf.items():
        truth_s = " / ".join("%.2f" % f["pendulum_truth_" + c] for c in cols)
        fitted_s = " / ".join("%.2f" % f["pendulum_ms_" + c] for c in cols)
        L.append(f"| {g} | {truth_s} | {fitted_s} ({f['pendulum_baseline']:.1f}) | "
                 f"{f['servo_ms']:.2f} ({f['servo_baseline']:.1f}) | {f['ceiling']:.2f} | {f['beta_std_mrad']:.1f} |")
    L += ["", "## 4. Ringing during the excitation (4-16 s): 5-8 Hz power, measured / simulated", "",
          "| controller | run | beta (1e-6 rad^2) | plant input (V^2) | beta error: share above 6 Hz, peak (Hz) | "
          "simulated beta at delay 2 / 4 / 6 ms |",
          "|---|---|---|---|---|---|"]
    for r in rg:
        L.append(f"| {r['controller']} | `{r['run']}` | {1e6 * r['beta_band_measured']:.0f} / "
                 f"{1e6 * r['beta_band_simulated']:.0f} | {r['u_band_measured']:.2f} / {r['u_band_simulated']:.2f} | "
                 f"{r['error_share_above_6Hz']:.2f}, {r['error_peak_Hz']:.1f} | "
                 + " / ".join(f"{1e6 * v:.0f}" for v in r["beta_band_simulated_by_delay"].values()) + " |")
    wins = [k for k in ld[0] if k not in ("controller", "run")]
    L += ["", "## 5. Loop delay from the voltage -> arm cross-spectrum (5-40 Hz, theta / u = b e^(-s delay) / s^2)", "",
          "| controller | run | " + " | ".join(f"delay over {w} (ms), coherence" for w in wins) + " |",
          "|---|---|" + "---|" * len(wins)]
    for r in ld:
        L.append(f"| {r['controller']} | `{r['run']}` | "
                 + " | ".join(f"{r[w]['delay_ms']:.2f}, {r[w]['coherence']:.2f}" for w in wins) + " |")
    L.append("")
    L.append(f"{time.perf_counter() - t0:.0f} s")
    text = "\n".join(L)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "diagnosis.md").write_text(text + "\n")
        (out / "diagnosis.json").write_text(json.dumps({"holding_voltage": hv, "beta_offsets": bo,
                                                        "protocol_floor": pf, "ringing": rg, "loop_delay": ld,
                                                        "estimate": params}, indent=1))
        print(f"wrote {out / 'diagnosis.md'} and {out / 'diagnosis.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
