#!/usr/bin/env python
"""One plant model, two controllers: the cross-controller table of docs/real-data.md (issue 14).

Usage (from the repository root, bags from ``furuta-import-csv --format qube``)::

    ./run furuta-import-csv --format qube ../shared/data/qube-servo2/*.csv --out bags/qube
    ./run furuta-import-csv --format qube ../shared/data/qube-servo2-controller2/*.csv --out bags/qube2
    ./run python scripts/cross_controller_real.py --config src/furuta_identifier/config/qube-servo2-both.yaml \
          --bags bags/qube bags/qube2 --out results/cross          # about 10 min on a quiet machine

The config's split lists the runs of both controllers; the runs are grouped by the controller each
carries (``controller_of``; every run is simulated in the loop with its own). Three identifications,
each on training runs only: on the first controller's training runs, on the second's, on both. Each
is scored on the held-out runs of each controller (closed loop; multiple shooting of the servo and
the pendulum beside the constant-velocity baseline on the same windows) and, for a fit on one
controller, also on every run of the other (none of which it saw). ``--rows 1 both`` runs a subset;
``--shared`` fits every parameter shared by all training runs (the config's ``closed_loop.per_run``
off); ``--set KEY=VALUE`` (repeatable, VALUE read as YAML) overrides a field of the configuration, so
the config's choices can be compared with others on the same split (for instance
``--set lead_in_estimate=[] --set "per_run=[u_off,grav_off]"``); ``accel_cutoff``, ``velocity_cutoff``,
``order`` and ``pendulum_cutoff`` set a field of its ``smoothing``. Writes ``OUT/cross_controller.md`` and ``.json`` and prints the table. Nothing is chosen here.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROW_KEYS = ("1", "2", "both")


def controller_groups(runs):
    """``{label: [runs]}`` in order of first appearance, label ``"1"``, ``"2"``, ... per controller."""
    from furuta_model.io.csv_import import controller_of

    keys: list = []
    groups: dict[str, list] = {}
    for r in runs:
        c = controller_of(r)
        k = None if c is None else tuple(sorted(c.as_dict().items()))
        if k not in keys:
            keys.append(k)
        groups.setdefault(str(keys.index(k) + 1), []).append(r)
    return groups, keys


def _mean(scores, f):
    import numpy as np

    v = [getattr(s, f) for s in scores]
    return float(np.mean(v)) if v else math.nan


def score_sets(res, sets):
    """Mean figures of a fit on named sets of runs: ``{set: {figure: value}}``."""
    out = {}
    for name, names in sets.items():
        row = {}
        for key, figs in (("closed_loop", ("theta_fit", "beta_fit")), ("servo", ("theta_fit", "theta_fit_baseline")),
                          ("pendulum", ("beta_fit", "beta_fit_baseline"))):
            if key not in res.scores:
                continue
            sc = [s for role in ("test", "train") for s in res.scores[key][role] if s.name in names]
            seen = set()
            sc = [s for s in sc if not (s.name in seen or seen.add(s.name))]
            for f in figs:
                row[f"{key}.{f}"] = _mean(sc, f)
            if key == "closed_loop":
                row["closed_loop.runs"] = {s.name: (round(s.theta_fit, 2), round(s.beta_fit, 2)) for s in sc}
        row["n"] = len(names)
        out[name] = row
    return out


def _f(v, nd=1):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def render(rows) -> str:
    lines = ["| trained on | tested on | closed loop theta / beta fit % | servo MS H=100 (baseline) | "
             "pendulum MS H=50 (baseline) | closed loop, worst run theta / beta |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        for tname, m in r["tests"].items():
            runs = m.get("closed_loop.runs", {})
            worst = (min(v[0] for v in runs.values()), min(v[1] for v in runs.values())) if runs else (math.nan,) * 2
            lines.append(f"| {r['label']} | {tname} ({m['n']} runs) | {_f(m.get('closed_loop.theta_fit'))} / "
                         f"{_f(m.get('closed_loop.beta_fit'))} | {_f(m.get('servo.theta_fit'))} "
                         f"({_f(m.get('servo.theta_fit_baseline'))}) | {_f(m.get('pendulum.beta_fit'))} "
                         f"({_f(m.get('pendulum.beta_fit_baseline'))}) | {_f(worst[0])} / {_f(worst[1])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from study_real_data import add_data_arguments, load_config, load_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.set_defaults(config=str(Path(__file__).resolve().parents[1] / "src/furuta_identifier/config/qube-servo2-both.yaml"))
    ap.add_argument("--rows", nargs="+", choices=ROW_KEYS, default=list(ROW_KEYS),
                    help="which identifications to run: on controller 1's training runs, 2's, both")
    ap.add_argument("--shared", action="store_true",
                    help="every parameter shared by all training runs (ignore the config's closed_loop.per_run)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field (VALUE as YAML), e.g. lead_in_estimate=[]")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    from furuta_model.errors import FurutaError
    from furuta_model.protocols import identify_real

    cfg = load_config(args.config, "cross_controller_real")
    if cfg is None:
        return 2
    import dataclasses

    if args.shared:
        cfg = dataclasses.replace(cfg, per_run=())
    if args.set:
        import yaml

        over, smooth = {}, {}
        smooth_fields = {f.name for f in dataclasses.fields(cfg.smoothing)}  # a field of the config's smoothing
        for t in args.set:
            k, _, v = t.partition("=")
            if k not in ({f.name for f in dataclasses.fields(cfg)} - {"train", "test", "smoothing", "controller"}
                         | smooth_fields):
                print(f"cross_controller_real: --set: unknown config field {k!r}", file=sys.stderr)
                return 2
            v = yaml.safe_load(v)
            (smooth if k in smooth_fields else over)[k] = tuple(v) if isinstance(v, list) else v
        try:
            if smooth:
                over["smoothing"] = dataclasses.replace(cfg.smoothing, **smooth)
            cfg = dataclasses.replace(cfg, **over)
        except (FurutaError, TypeError) as e:
            print(f"cross_controller_real: --set: {e}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        train = load_runs(cfg, list(cfg.train), args.bags, args.data)
        test = load_runs(cfg, list(cfg.test), args.bags, args.data)
    except FurutaError as e:
        print(f"cross_controller_real: error: {e}", file=sys.stderr)
        return 2
    gtr, keys = controller_groups(train + test)
    tr = {g: [r for r in train if any(r is q for q in v)] for g, v in gtr.items()}
    te = {g: [r for r in test if any(r is q for q in v)] for g, v in gtr.items()}
    if len(gtr) != 2 or not all(tr[g] and te[g] for g in ("1", "2")):
        print(f"cross_controller_real: the split must hold training and held-out runs of exactly two controllers, "
              f"found {len(gtr)}: {[dict(k) if k else None for k in keys]}", file=sys.stderr)
        return 2
    print(f"loaded {len(train)} training and {len(test)} held-out runs in {time.perf_counter() - t0:.1f} s; "
          + "; ".join(f"controller {g} ({', '.join(f'{k} {v:g}' for k, v in keys[int(g) - 1] if k != 'u_max')}): "
                      f"{len(tr[g])} train, {len(te[g])} held out" for g in ("1", "2")), flush=True)
    rows = []
    for rk in args.rows:
        fit_on = tr["1"] + tr["2"] if rk == "both" else tr[rk]
        other = {"1": "2", "2": "1"}.get(rk)
        sets = {f"controller 1 held out": [r.name for r in te["1"]], f"controller 2 held out": [r.name for r in te["2"]]}
        if other is not None:
            sets[f"every controller-{other} run"] = [r.name for r in tr[other] + te[other]]
        score_on = [r for r in train + test if r.name in {n for v in sets.values() for n in v}]
        label = {"1": "controller 1 training runs", "2": "controller 2 training runs",
                 "both": "both controllers' training runs"}[rk] + f" ({len(fit_on)})"
        t1 = time.perf_counter()
        print(f"[{t1 - t0:6.0f} s] fitting on {label}", flush=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            res = identify_real(fit_on, score_on, cfg)
        m = score_sets(res, sets)
        m["training fit"] = score_sets(res, {"t": [r.name for r in fit_on]})["t"]
        rows.append({"row": rk, "label": label, "trained_on": [r.name for r in fit_on], "tests": m,
                     "params": res.fits.get("closed_loop", res.fits["servo"]).params,
                     "elapsed_s": time.perf_counter() - t1})
        print(render(rows[-1:]), flush=True)
    text = render(rows)
    print()
    print(text)
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cross_controller.md").write_text(text + "\n")
        (out / "cross_controller.json").write_text(json.dumps({"config": cfg.as_dict(), "rows": rows}, indent=1,
                                                             default=float))
        print(f"wrote {out / 'cross_controller.md'} and {out / 'cross_controller.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
