#!/usr/bin/env python
"""What the second controller's runs show that no plant model predicts (docs/real-data.md, issue 14).

Usage (from the repository root, bags from ``furuta-import-csv --format qube``)::

    ./run python scripts/diagnose_real_controller2.py --bags bags/qube bags/qube2 [--out results/c2-diagnosis]

Three parts, each on every run of both data sets (about 1 min):

1. **Holding voltage against arm angle** in the quiet phases (1-4 s and 16.5-20 s, no excitation): the
   mean applied voltage and the mean arm angle of each phase, regressed across phases per data set.
   Static balance of the arm says ``u = k_th theta - u_off`` within the dry-friction band, whatever
   the controller: the slope is the arm's position-dependent torque.
2. **The closed-loop beta error is a constant per run**: every run simulated in the loop with its own
   controller at the closed-loop estimate of ``--fit`` (a ``real_data.json`` or
   ``cross_controller.json``; default: fitted here on the config's controller-1 training runs);
   per run the mean beta error and the fit with that mean removed.
3. **The protocols' own floor at each controller's signal level**: noise-free runs made by that
   model in closed loop with each data set's controller and references (encoder-quantised), then
   multiple shooting fitted on 3 and scored on 3 of them. The structure is exact there, so what is
   missing to 100 % is the protocol's (smoothed start states and drive signals).
"""
from __future__ import annotations

import argparse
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


def beta_offsets(cl, x, groups):
    from furuta_model.metrics import fit_percent

    rows = []
    for g, runs in groups.items():
        for e in runs:
            th, be, _, ok = cl.simulate(x, e)
            k = int(round(cl.start_time / e.ts))
            err = be[k:] - e.beta[k:]
            rows.append({"controller": g, "run": e.name, "beta_fit": float(fit_percent(e.beta, be, ts=e.ts,
                                                                                   transient=cl.start_time)),
                         "mean_beta_error_mrad": float(1e3 * np.mean(err)),
                         "beta_fit_without_mean": float(fit_percent(e.beta, be - np.mean(err), ts=e.ts,
                                                                    transient=cl.start_time)),
                         "beta_std_mrad": float(1e3 * np.std(e.beta[k:]))})
    return rows


def protocol_floor(cfg, cl, x, groups):
    from furuta_model.experiment import Experiment
    from furuta_model.protocols import evaluate, fit

    sv, pe, _ = cfg.structures()
    q = 2 * math.pi / 2048
    out = {}
    for g, runs in groups.items():
        syn = []
        for e in runs[:6]:
            th, be, ub, ok = cl.simulate(x, e)
            k = int(round(cl.start_time / e.ts))
            th[:k], be[:k], ub[:k] = e.theta[:k], e.beta[:k], e.u[:k]
            syn.append(Experiment(e.name, e.ts, ub, q * np.round(th / q), q * np.round(be / q), source=e.source,
                                  extras=e.extras))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            fp, fs = fit(pe, syn[:3]), fit(sv, syn[:3])
        vp, vs = evaluate(pe, fp.x, syn[3:]), evaluate(sv, fs.x, syn[3:])
        out[g] = {"pendulum_ms": float(np.mean([s.beta_fit for s in vp])),
                  "pendulum_baseline": float(np.mean([s.beta_fit_baseline for s in vp])),
                  "servo_ms": float(np.mean([s.theta_fit for s in vs])),
                  "servo_baseline": float(np.mean([s.theta_fit_baseline for s in vs])),
                  "beta_std_mrad": float(1e3 * np.mean([np.std(s.beta[250:]) for s in syn]))}
    return out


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
    bo = beta_offsets(cl, x, groups)
    pf = protocol_floor(cfg, cl, x, groups)
    L = ["## 1. Holding voltage against arm angle (quiet phases, every run)", "",
         "| controller | phases | mean u = offset + slope theta: offset (V) | slope (V/rad) | scatter (V) |",
         "|---|---|---|---|---|"]
    for g, h in hv.items():
        L.append(f"| {g} | {h['phases']} | {h['offset_V']:+.3f} | {h['slope_V_per_rad']:.3f} | {h['residual_V']:.3f} |")
    L += ["", f"## 2. Closed-loop beta error per run (estimate: {src})", "",
          "| controller | run | beta fit % | mean beta error (mrad) | beta fit % without that mean | beta std (mrad) |",
          "|---|---|---|---|---|---|"]
    for r in bo:
        L.append(f"| {r['controller']} | `{r['run']}` | {r['beta_fit']:.1f} | {r['mean_beta_error_mrad']:+.2f} | "
                 f"{r['beta_fit_without_mean']:.1f} | {r['beta_std_mrad']:.1f} |")
    for g in groups:
        rr = [r for r in bo if r["controller"] == g]
        L.append(f"| {g} | mean | {np.mean([r['beta_fit'] for r in rr]):.1f} | "
                 f"RMS {np.sqrt(np.mean([r['mean_beta_error_mrad'] ** 2 for r in rr])):.2f} | "
                 f"{np.mean([r['beta_fit_without_mean'] for r in rr]):.1f} | "
                 f"{np.mean([r['beta_std_mrad'] for r in rr]):.1f} |")
    L += ["", "## 3. The protocols' floor: noise-free runs of the model itself (quantised), fitted on 3, scored on 3",
          "", "| controller | pendulum MS H=50 % (baseline) | servo MS H=100 % (baseline) | beta std (mrad) |",
          "|---|---|---|---|"]
    for g, f in pf.items():
        L.append(f"| {g} | {f['pendulum_ms']:.2f} ({f['pendulum_baseline']:.1f}) | {f['servo_ms']:.2f} "
                 f"({f['servo_baseline']:.1f}) | {f['beta_std_mrad']:.1f} |")
    L.append("")
    L.append(f"{time.perf_counter() - t0:.0f} s")
    text = "\n".join(L)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "diagnosis.md").write_text(text + "\n")
        (out / "diagnosis.json").write_text(json.dumps({"holding_voltage": hv, "beta_offsets": bo,
                                                        "protocol_floor": pf, "estimate": params}, indent=1))
        print(f"wrote {out / 'diagnosis.md'} and {out / 'diagnosis.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
