#!/usr/bin/env python
"""Choose the real-data structure by cross-validation over the *training* runs only.

Each candidate is the config's effect list plus some extra effects of
:data:`furuta_model.protocols.ALL_EFFECTS`. The training runs are split into ``--folds`` groups
(run i goes to group i mod K); every candidate is identified (:func:`identify_real`, the config's
protocol) on K - 1 groups and scored closed loop on the group left out. The held-out runs of the
config's split are never read. The table gives the mean validation fit of theta and beta per
candidate: a term earns its place when validation improves, not when the training fit does.

Usage (from the repository root)::

    ./run python scripts/cv_real_structure.py --config src/furuta_identifier/config/qube-servo2.yaml \\
        --base-effects arm_acceleration_coupling centrifugal_term pendulum_reaction_on_arm \\
            arm_coulomb_friction pendulum_coulomb_friction gravity_offset input_offset input_delay \\
        --candidate "" --candidate arm_spring --candidate "arm_spring arm_friction_transition" \\
        --candidate "arm_spring arm_friction_transition base_tilt" --out results/cv

``--base-effects`` replaces the config's effect list (default: keep it); each ``--candidate`` is a
space-separated list of effects added to it ("" = the base alone). A token ``KEY=VALUE`` in a
candidate overrides a field of the configuration instead (a fitting choice such as ``w_beta=30`` or
``max_nfev=120``; VALUE is read as YAML), so fitting choices are chosen by the same rule as terms;
``accel_cutoff=``, ``velocity_cutoff=`` and ``order=`` set a field of the config's ``smoothing``.
About 30-50 s per fit on this 2-core machine, so K x candidates fits in all.

``--register NAME`` registers a physical term of ``scripts/candidate_terms.py`` (one
``registry.Physical(kernel=...)`` registration each, not in the library) before the candidates are
read, so a candidate can switch it on by name.

``--multiple-shooting`` fits and validates the multiple-shooting protocols only (servo and pendulum,
a few seconds a fold), for choices that concern them (``pendulum_start_rate=integrator``). The
closed-loop runs report the multiple-shooting validation figures too.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))


def main(argv=None) -> int:
    from study_real_data import add_data_arguments, load_config, load_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(ap)
    ap.add_argument("--folds", type=int, default=2)
    ap.add_argument("--base-effects", nargs="*", default=None)
    ap.add_argument("--candidate", action="append", default=None,
                    help="extra effects, space separated (repeat; '' = the base alone)")
    ap.add_argument("--multiple-shooting", action="store_true",
                    help="fit and validate the multiple-shooting protocols only (no closed loop)")
    ap.add_argument("--register", action="append", default=[], metavar="NAME",
                    help="register a physical term of scripts/candidate_terms.py first (repeat), so a "
                         "candidate can name it")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from candidate_terms import TERMS, register

    unknown = register(args.register)
    if unknown:
        print(f"cv_real_structure: --register: unknown terms {unknown}; known {sorted(TERMS)}", file=sys.stderr)
        return 2

    from furuta_model.errors import FurutaError
    from furuta_model.protocols import EFFECT_PARAMS, identify_real

    cfg = load_config(args.config, "cv_real_structure")
    if cfg is None:
        return 2
    base = tuple(args.base_effects) if args.base_effects is not None else tuple(cfg.effects)
    cands = args.candidate if args.candidate else [""]
    import yaml

    # scalar and mapping fields only (smoothing and controller are typed objects, not YAML values)
    fields = {f.name for f in dataclasses.fields(cfg)} - {"effects", "train", "test", "data", "protocol",
                                                           "smoothing", "controller", "structure"}
    smooth_fields = {f.name for f in dataclasses.fields(cfg.smoothing)}  # accel_cutoff, velocity_cutoff, order
    sets = []
    for c in cands:
        toks = c.split()
        extra = tuple(t for t in toks if "=" not in t)
        over = {}
        smooth = {}
        for t in toks:
            if "=" in t:
                k, v = t.split("=", 1)
                if k not in fields | smooth_fields:
                    print(f"cv_real_structure: unknown config field {k!r}; known {sorted(fields | smooth_fields)}",
                          file=sys.stderr)
                    return 2
                v = yaml.safe_load(v)
                (smooth if k in smooth_fields else over)[k] = tuple(v) if isinstance(v, list) else v
        if smooth:
            over["smoothing"] = dataclasses.replace(cfg.smoothing, **smooth)
        bad = [e for e in base + extra if e not in EFFECT_PARAMS]  # built in, or a registered term's
        if bad:
            print(f"cv_real_structure: unknown effects {bad}; known {list(EFFECT_PARAMS)}", file=sys.stderr)
            return 2
        try:
            c_cfg = dataclasses.replace(cfg, effects=base + tuple(e for e in extra if e not in base),
                                        protocol="multiple-shooting" if args.multiple_shooting else "closed-loop",
                                        **over)
        except (FurutaError, TypeError) as e:
            print(f"cv_real_structure: candidate {c!r}: {e}", file=sys.stderr)
            return 2
        sets.append((toks, c_cfg))
    if args.folds < 2 or args.folds > len(cfg.train):
        print(f"cv_real_structure: --folds must be in [2, {len(cfg.train)}]", file=sys.stderr)
        return 2
    runs = load_runs(cfg, list(cfg.train), args.bags, args.data)
    groups = [[r for i, r in enumerate(runs) if i % args.folds == g] for g in range(args.folds)]
    from cross_controller_real import controller_groups

    by_ctrl, _ = controller_groups(runs)  # runs of several controllers: validation per controller too
    ctrl_of = {r.name: g for g, rs in by_ctrl.items() for r in rs}
    rows = []
    t0 = time.perf_counter()
    main = "servo" if args.multiple_shooting else "closed_loop"  # theta from it; beta from the pendulum's
    for extra, c in sets:
        th, be, th_tr, be_tr, names = [], [], [], [], []
        for g in range(args.folds):
            tr = [r for h in range(args.folds) if h != g for r in groups[h]]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = identify_real(tr, groups[g], c)
            bkey = "pendulum" if args.multiple_shooting else "closed_loop"
            th += [s.theta_fit for s in res.scores[main]["test"]]
            be += [s.beta_fit for s in res.scores[bkey]["test"]]
            names += [s.name for s in res.scores[main]["test"]]
            th_tr.append(res.summary("train")[main]["theta_fit"])
            be_tr.append(res.summary("train")[bkey]["beta_fit"])
            print(f"[{time.perf_counter() - t0:6.0f} s] +{' +'.join(extra) or ' (base)'} fold {g + 1}/{args.folds}: "
                  f"validation theta/beta {np.mean(th[-len(groups[g]):]):.2f} / {np.mean(be[-len(groups[g]):]):.2f} %",
                  flush=True)
        rows.append({"extra": list(extra), "val_theta": float(np.mean(th)), "val_beta": float(np.mean(be)),
                     "val_theta_median": float(np.median(th)), "val_beta_median": float(np.median(be)),
                     "train_theta": float(np.mean(th_tr)), "train_beta": float(np.mean(be_tr)),
                     "val_by_controller": {g: [float(np.mean([v for v, n in zip(x, names) if ctrl_of[n] == g]))
                                               for x in (th, be)] for g in by_ctrl}})
    what = ("multiple shooting: theta = servo H = {}, beta = pendulum H = {}".format(cfg.servo_horizon, cfg.pendulum_horizon)
            if args.multiple_shooting else "closed loop, one run")
    start = max(cfg.start_time, cfg.lead_in[1]) if cfg.lead_in else cfg.start_time
    lines = [f"Cross-validation over the {len(runs)} training runs ({args.folds} folds, run i in fold i mod "
             f"{args.folds}); {what}, from {start:g} s (the config's; a candidate may change it); base effects: "
             f"{', '.join(base)}.", "",
             "| added to the base | validation theta fit % | validation beta fit % | fit-set theta / beta fit % |"
             + "".join(f" validation theta / beta, controller {g} |" for g in by_ctrl if len(by_ctrl) > 1),
             "|---|---|---|---|" + "---|" * (len(by_ctrl) if len(by_ctrl) > 1 else 0)]
    for r in rows:
        lines.append(f"| {' + '.join(r['extra']) or '(base)'} | {r['val_theta']:.2f} | {r['val_beta']:.2f} | "
                     f"{r['train_theta']:.2f} / {r['train_beta']:.2f} |"
                     + "".join(f" {v[0]:.2f} / {v[1]:.2f} |" for v in r["val_by_controller"].values()
                               if len(by_ctrl) > 1))
    text = "\n".join(lines)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cv.json").write_text(json.dumps({"base": list(base), "folds": args.folds, "rows": rows}, indent=1))
        (out / "cv.md").write_text(text + "\n")
        print(f"wrote {out / 'cv.json'} and {out / 'cv.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
