"""Where the twin's horizon figure is lost (issue 13): the batch k-step criterion
(:class:`furuta_model.protocols.HorizonPrediction`, every ``--stride``-th sample's y(t | t - H), the
streaming predictor's figure) on a model's TRAINING runs, for predictor variants and on the model's own
data.

    ./run python scripts/diagnose_twin_horizon.py --model results/qube-twin/result.json [--bags bags/qube]

Prints, mean (worst run) of theta / beta fit %:

* ``real``: the real runs, as the twin runs (window 100, the controller in the loop); the same with the
  window driven by the applied voltage (``window_drive: voltage``) and with the window's controller on
  angles quantised to the encoder's 2 pi / 2048 rad (``quantization``);
* ``self``: the model's own closed loop (``eval_twin_real.py --self-data``'s), with no quantisation, the
  controller's only, the record's only, and both (scored from the first window wholly simulated);
* ``residuals``: how much of the real runs' H-ahead errors a linear regression on the motion explains
  (omega, beta_dot, their signs, u, the feed-forward, the references' change, the angles at t - H).

``--by-second STEM ...`` instead prints, for those runs (any split: a diagnosis, not a choice), the
horizon fit, the mean beta error of y(t | t - H) and the mean arm angle in every second, and the
largest |theta| after the start.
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

Q = 2 * math.pi / 2048


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--config", default="src/furuta_identifier/config/qube-servo2.yaml")
    ap.add_argument("--bags", nargs="+", default=["bags/qube"])
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--by-second", nargs="+", default=None, metavar="STEM")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).parent))
    from eval_twin_real import _bag, _self_data
    from furuta_model.io.bags import read_experiment
    from furuta_model.io.csv_import import controller_of
    from furuta_model.io.results import load_model
    from furuta_model.metrics import fit_percent
    from furuta_model.protocols import HorizonPrediction, load_real_config, real_signals

    res = json.loads(Path(a.model).read_text())
    model = load_model(a.model)
    cl = load_real_config(a.config).structures()[2]
    exps = [read_experiment(_bag(a.bags, Path(b).name)) for b in res["config"]["train"]]

    def hp(**kw):
        return HorizonPrediction(structure=cl.structure, controller=cl.controller, start_time=cl.start_time,
                                 smoothing=cl.smoothing, w_theta=cl.w_theta, w_beta=cl.w_beta, stride=a.stride,
                                 scored="end", iterations=2, **kw)

    def score(p, runs, skip: int = 0):
        x = p.x_init(res["params"])
        ft, fb, out = [], [], []
        for e in runs:
            th, be, _, ok = p.horizon_predict(x, e)
            m = p._scored_mask(e)
            m[: p._k0(e) + skip] = False
            ft.append(fit_percent(e.theta[m], th[m], transient=0))
            fb.append(fit_percent(e.beta[m], be[m], transient=0))
            out.append((e, th, be, m))
        print(f"  theta {np.mean(ft):.2f} ({np.min(ft):.2f})  beta {np.mean(fb):.2f} ({np.min(fb):.2f})", flush=True)
        return out

    if a.by_second:
        p = hp()
        x = p.x_init(res["params"])
        for stem in a.by_second:
            e = read_experiment(_bag(a.bags, stem))
            th, be, _, ok = p.horizon_predict(x, e)
            t = np.flatnonzero(p._scored_mask(e))
            err = np.degrees(e.beta[t] - be[t])
            sec = (t * e.ts).astype(int)
            secs = range(int(sec.max()) + 1)
            allsec = (np.arange(e.n) * e.ts).astype(int)
            sse = np.array([np.sum(err[sec == k] ** 2) for k in secs])
            print(f"{stem}: horizon beta fit {fit_percent(e.beta[t], be[t], transient=0):.2f} %, largest |theta| "
                  f"{np.degrees(np.max(np.abs(e.theta[p._k0(e):]))):.0f} deg, the 3 worst seconds "
                  f"{sorted(np.argsort(sse)[-3:].tolist())} carry {100 * np.sort(sse)[-3:].sum() / sse.sum():.0f} % "
                  f"of the squared beta error")
            print("  mean beta error, deg, each second: " + " ".join(f"{np.mean(err[sec == k]):+.2f}" for k in secs))
            print("  mean theta, deg, each second:      " + " ".join(f"{np.degrees(np.mean(e.theta[allsec == k])):+.0f}"
                                                               for k in secs))
        print(f"model {a.model}; load (1 min) {os.getloadavg()[0]:.2f}")
        return 0
    print("real runs: the twin (window 100, controller in the loop)")
    base = score(hp(), exps)
    print("real runs: window driven by the applied voltage")
    score(hp(window_drive="voltage"), exps)
    print(f"real runs: the window's controller on angles quantised to {Q:.6g} rad")
    score(hp(quantization=Q), exps)
    for qc, qm, what in ((0.0, 0.0, "no quantisation"), (Q, 0.0, "the controller's only"),
                        (0.0, Q, "the record's only"), (Q, Q, "both")):
        runs = []
        for e in exps:
            s, truth = _self_data(model, e, controller_of(e), cl._k0(e), qc)
            k0 = cl._k0(e)
            q = (lambda v: np.round(v / qm) * qm) if qm > 0 else (lambda v: v)
            th = np.concatenate([s.theta[:k0], q(truth[k0:, 0])])
            be = np.concatenate([s.beta[:k0], math.pi + q(truth[k0:, 2] - math.pi)])
            runs.append(dataclasses.replace(s, theta=th, beta=be))
        print(f"the model's own closed loop, {what}")
        score(hp(), runs, skip=hp().mhe_window + hp().k_ahead)
    rows = []
    for e, th, be, m in base:
        sg = real_signals(e, cl.smoothing)
        for t in np.flatnonzero(m):
            w = slice(t - 50, t)
            rows.append((e.beta[t] - be[t], e.theta[t] - th[t], np.mean(sg.omega_v[w]), np.mean(sg.beta_dot_v[w]),
                         np.mean(e.u[w]), np.mean(np.sign(sg.omega_v[w])), np.mean(np.sign(sg.beta_dot_v[w])),
                         e.beta[t - 50] - math.pi, e.theta[t - 50], np.mean(e.extras["feedforward"][w]),
                         e.extras["target_theta"][t] - e.extras["target_theta"][t - 50]))
    R = np.array(rows)
    names = ("omega", "beta_dot", "u", "sign omega", "sign beta_dot", "alpha(t-H)", "theta(t-H)", "feedforward",
             "target change")
    F = np.column_stack([R[:, 2:], np.ones(len(R))])
    print("residuals: H-ahead errors of the real runs against the motion")
    for i, nm in ((0, "beta"), (1, "theta")):
        c, *_ = np.linalg.lstsq(F, R[:, i], rcond=None)
        corr = [np.corrcoef(R[:, i], R[:, 2 + j])[0, 1] for j in range(len(names))]
        j = int(np.argmax(np.abs(corr)))
        print(f"  {nm}: RMS {np.degrees(np.sqrt(np.mean(R[:, i] ** 2))):.3f} deg, explained by a linear regression "
              f"{100 * (1 - np.var(R[:, i] - F @ c) / np.var(R[:, i])):.1f} %, largest correlation {names[j]} "
              f"{corr[j]:+.3f}")
    print(f"model {a.model}; load (1 min) {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
