"""``furuta-discover``: the discrepancy workflow from bags: which effect is missing, with evidence.

::

    furuta-discover --train BAG... --test BAG... --out DIR [--seed N] [--max-effects K] [--config FILE]
                    [--memory M] [--candidates ID,ID,...] [--no-figures] [--quiet]
                    [--protocol free-run|multiple-shooting] [--horizon H] [--servo-horizon H]
                    [--min-fit-gain POINTS]

``--protocol free-run`` (the default) is the paper's free-run output error; ``multiple-shooting``
runs the loop per subsystem under multiple shooting (``furuta_model.discrepancy.discover_shooting``),
for closed-loop data such as the QUBE-Servo 2 runs. A ``--config`` file with a ``real_data:`` section
(``src/furuta_identifier/config/qube-servo2.yaml``) selects multiple shooting and supplies its
horizons, smoothing, start time and bounds (its ``effects:`` list is not used: the loop starts from
the paper's structure); explicit flags win.

Writes ``discovery.json``, ``report.md`` and PNG figures into DIR. Progress goes to stderr. Exit
status 0 on success, 1 on bad data or configuration (reason on stderr), 2 on bad usage. This module
never imports rclpy.
"""
from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from furuta_identifier.cli_common import memory_arg, memory_help
from furuta_model.params import DEFAULT_MEMORY

__all__ = ["main", "build_parser", "render_report", "make_figures", "render_report_shooting", "make_figures_shooting"]


def _version() -> str:
    from furuta_identifier.cli_common import version_string

    return version_string("furuta-discover")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="furuta-discover",
        description="Find where the paper's model and the data disagree, name the missing effect(s) from "
                    "a library, add them and show the held-out gap shrink; write discovery.json, report.md "
                    "and figures.")
    p.add_argument("--train", nargs="+", required=True, metavar="BAG", help="training bags")
    p.add_argument("--test", nargs="+", required=True, metavar="BAG", help="held-out bags")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the base identification (default 0)")
    p.add_argument("--max-effects", type=int, default=3, help="name at most K effects (default 3)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="YAML identification configuration, as furuta-identify's (base identification)")
    p.add_argument("--memory", default=None, help=memory_help(f"the config's, else {DEFAULT_MEMORY}"))
    p.add_argument("--candidates", default=None, help="comma-separated effect identifiers (default: all)")
    p.add_argument("--protocol", choices=("free-run", "multiple-shooting"), default=None,
                   help="free-run (paper, default) or multiple-shooting per subsystem (closed-loop data; default "
                        "when --config has a real_data: section)")
    p.add_argument("--horizon", type=int, default=None, metavar="H",
                   help="pendulum multiple-shooting horizon in samples (default 50, or the config's)")
    p.add_argument("--servo-horizon", type=int, default=None, metavar="H",
                   help="servo multiple-shooting horizon in samples (default 100, or the config's)")
    p.add_argument("--min-fit-gain", type=float, default=None, metavar="POINTS",
                   help="multiple shooting only: also require the subsystem's held-out fit to rise by more than "
                        "this many points (default 0.05; 0 gives the free-run loop's rule)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--overwrite", action="store_true",
                   help="reuse a non-empty --out: removes what furuta-discover wrote there before (and only that)")
    p.add_argument("--joints", default=None, metavar="ARM,PENDULUM",
                   help="JointState names of theta and beta (default arm_joint,pendulum_joint)")
    p.add_argument("--version", action="version", version=_version())
    return p


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{nd}f}" if abs(v) >= 10 ** (-nd) or v == 0 else f"{v:.3g}"
    return str(v)


def render_report(d: dict[str, Any], *, command: str = "", figures: Sequence[str] = ()) -> str:
    """Markdown report from ``discovery.json``'s content (readable in two minutes)."""
    from furuta_model.effects import EFFECTS

    L: list[str] = ["# Discrepancy report", ""]
    b, f = d["base"]["test"], d["final"]["test"]
    named = d["named_effects"]
    if named:
        L.append(f"**Missing physics found: {', '.join('`' + n + '`' for n in named)}.** "
                 f"Held-out fit went from θ {b['theta_fit']:.2f} % / β {b['beta_fit']:.2f} % (paper's model) "
                 f"to θ {f['theta_fit']:.2f} % / β {f['beta_fit']:.2f} % with "
                 f"{'it' if len(named) == 1 else 'them'} added.")
    else:
        L.append(f"**No effect from the library is supported by the data.** The paper's model fits the held-out "
                 f"data at θ {b['theta_fit']:.2f} % / β {b['beta_fit']:.2f} %.")
    if min(b["theta_fit"], b["beta_fit"]) < 50 and not named:
        L += ["", "The paper's model in free run does not describe this data at all (held-out fit below 50 %), "
                  "so there is no baseline to improve on: free-run output error needs gentle open-loop experiments. "
                  "Data balanced at the upright by a controller need the closed-loop or multiple-shooting "
                  "protocols (`furuta_model.protocols`, docs/real-data.md): run "
                  "`furuta-discover --protocol multiple-shooting` (or `--config` with a `real_data:` section)."]
    if d["unexplained"]:
        L += ["", "**Unexplained structure remains** (the library does not account for it):"]
        for u in d["unexplained"]:
            L.append(f"- {u['channel']}: {u['evidence']}")
    else:
        L += ["", "No structured residual beyond the noise floor remains (whiteness/slow-structure check)."]
    L += ["", f"Decision rule: {d['criterion']}.", ""]
    L += ["## What was tried", "",
          "| effect | where | score test | ΔBIC | held-out cost drop | θ fit before → after | β fit before → after | kept |",
          "|---|---|---|---|---|---|---|---|"]
    for s in d["steps"]:
        ev = s["evidence"]
        L.append(f"| `{s['effect']}`{' (' + s['variant'] + ')' if s.get('variant') else ''} | {ev.get('subsystem')} | "
                 f"{_fmt(ev.get('score_test'), 1)} | {_fmt(ev.get('delta_bic'), 1)} | "
                 f"{100 * ev.get('heldout_cost_drop', 0):.2f} % | "
                 f"{s['test_before']['theta_fit']:.2f} → {s['test_after']['theta_fit']:.2f} | "
                 f"{s['test_before']['beta_fit']:.2f} → {s['test_after']['beta_fit']:.2f} | "
                 f"{'**yes**' if s['kept'] else 'no'} |")
    if not d["steps"]:
        L.append("| (none: max-effects 0) | | | | | | | |")
    L += ["", "## Evidence", ""]
    for s in d["steps"]:
        if not s["kept"]:
            continue
        e = EFFECTS[s["effect"]]
        ev = s["evidence"]
        added = ", ".join(f"{k} = {v:.4g}" for k, v in s["added_params"].items())
        L.append(f"- **`{s['effect']}`** ({e.name}; term `{e.term}`; {added} {e.unit}). It acts in the "
                 f"{e.subsystem}. First-order score statistic {_fmt(ev.get('score_test'), 1)} (χ²(1) under no "
                 f"effect); equation-error regression t = {_fmt(ev.get('regression_t'), 1)}; binned equation "
                 f"error against {ev.get('signature_state')} has structure {_fmt(ev.get('binned_structure'), 3)} "
                 f"(std of bin means / std). Training BIC improved by {-ev['delta_bic']:.1f}; held-out Eq. 13 cost "
                 f"fell by {100 * ev['heldout_cost_drop']:.1f} %.")
    an = d["analysis"]["base"]
    L += ["", "## Where the paper's model disagreed (held-out residuals, base model)", "",
          "| channel | fit % | RMS (rad) | autocorr. outside 99 % | input cross-corr. outside 99 % | slow ratio |",
          "|---|---|---|---|---|---|"]
    for ch, st in an.get("subsystems", {}).items():
        L.append(f"| {ch} | {_fmt(st.get('fit'))} | {st['rms']:.3g} | {100 * st['autocorr_outside']:.0f} % | "
                 f"{100 * st['crosscorr_outside']:.0f} % | {st['slow_ratio']:.3g} |")
    segs = an.get("segments", [])
    if segs:
        L += ["", "Worst time segments: " + "; ".join(
            f"{s['experiment']} {s['t0']:.1f}–{s['t1']:.1f} s (θ RMS {s['theta_rms']:.3g}, β RMS {s['beta_rms']:.3g} rad)"
            for s in segs) + "."]
    reg = an.get("regression", {})
    for sub, r in reg.items():
        terms = ", ".join(f"`{k}` (t = {v['t']:.0f})" for k, v in sorted(r.get("terms", {}).items(),
                                                                         key=lambda kv: -abs(kv[1]["t"])))
        L.append(f"- Sparse regression of the {sub} equation error (RMS {r['rms']:.3g} {r['unit']}): "
                 f"{terms or 'no term survives'}; R² = {r['r2']:.2f}.")
    L += ["", "## Parameters", "", "| parameter | paper's model | final model |", "|---|---|---|"]
    bp, fp = d["base"]["params"], d["final_params"]
    for k in fp:
        L.append(f"| {k} | {_fmt(bp.get(k), 5) if k in bp else '-'} | {_fmt(fp[k], 5)} |")
    if d["final"].get("replace_coupling"):
        L.append("\nThe paper's k·ω·cos β was replaced by the arm-acceleration coupling (k fixed at 0).")
    if figures:
        L += ["", "## Figures", ""] + [f"![{fg}]({fg})" for fg in figures]
    L += ["", "## Effect library (parametrisation)", "", "| identifier | parameter | unit | off at | term |",
          "|---|---|---|---|---|"]
    for k, e in EFFECTS.items():
        L.append(f"| `{k}` | {e.param} | {e.unit} | {e.neutral} | `{e.term}` |")
    L += ["", f"Run time {d['timing'].get('total_s', float('nan')):.1f} s (base identification "
              f"{d['timing'].get('base_identification_s', float('nan')):.1f} s); seed {d['seed']}, memory M = {d['memory']}."]
    if command:
        L += ["", f"Command: `{command}`"]
    return "\n".join(L) + "\n"


def make_figures(res: Any, test: Sequence[Any], out: Path) -> list[Path]:
    """Residual against the state that gave the effect away, and model vs data before/after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from furuta_model.discrepancy import SIGNATURE
    from furuta_model.effects import EFFECTS

    paths: list[Path] = []
    steps = [s for s in res.steps if s.kept] or list(res.steps[:1])
    Pb = res.analysis_base.get("_plot")
    Pf = res.analysis_final.get("_plot")
    for s in steps:
        e = EFFECTS[s.effect]
        sub = "servo" if e.subsystem in ("servo", "input") else "pendulum"
        state = SIGNATURE.get(s.effect, "omega")
        fig, ax = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        for a_, P, lab in ((ax[0], Pb, "paper's model"), (ax[1], Pf, "with " + ", ".join(res.named_effects or ("-",)))):
            if P is None:
                continue
            x, y = P[state], P[sub]
            k = np.linspace(0, x.size - 1, min(4000, x.size)).astype(int)
            a_.plot(x[k], y[k], ".", ms=1.5, alpha=0.3, color="0.5")
            q = np.quantile(x, np.linspace(0, 1, 41))
            idx = np.clip(np.searchsorted(q, x, side="right") - 1, 0, q.size - 2)
            cnt = np.bincount(idx, minlength=q.size - 1)
            m = np.bincount(idx, weights=y, minlength=q.size - 1) / np.maximum(cnt, 1)
            c = np.bincount(idx, weights=x, minlength=q.size - 1) / np.maximum(cnt, 1)
            a_.plot(c[cnt > 0], m[cnt > 0], "r-", lw=2, label="binned mean")
            a_.axhline(0, color="k", lw=0.5)
            a_.set_title(lab)
            a_.set_xlabel(state)
            lo, hi = np.percentile(y, [1, 99])
            a_.set_ylim(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))
        ax[0].set_ylabel(f"{sub} equation error ({'V' if sub == 'servo' else 'rad/s²'})")
        ax[0].legend(loc="best")
        fig.suptitle(f"{s.effect}: {sub} equation error against {state} (training data)")
        fig.tight_layout()
        p = out / f"residual_{s.effect}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    exp = test[0]
    sb, sf = res.base.structure, res.final.structure
    tb = sb.predict(res.base.x, exp, memory=res.memory)
    tf = sf.predict(res.final.x, exp, memory=res.memory)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    t = exp.t
    k0 = int(np.ceil(0.5 / exp.ts))
    thb = tb.theta + np.mean((exp.theta - tb.theta)[k0:])  # theta0 estimated, as in the fits
    thf = tf.theta + np.mean((exp.theta - tf.theta)[k0:])
    for a_, y, yb, yf, nm in ((ax[0], exp.theta, thb, thf, "θ (rad)"),
                              (ax[1], exp.beta, tb.beta, tf.beta, "β (rad)")):
        a_.plot(t, y, "k-", lw=1.2, label="measured")
        a_.plot(t, yb, "C1--", lw=1, label=f"paper's model")
        a_.plot(t, yf, "C0-", lw=1, label="final model")
        a_.set_ylabel(nm)
    ax[0].legend(loc="best")
    ax[1].set_xlabel("t (s)")
    fig.suptitle(f"Held-out experiment {exp.name}: model vs data before and after")
    fig.tight_layout()
    p = out / "model_vs_data.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def render_report_shooting(d: dict[str, Any], *, command: str = "", figures: Sequence[str] = ()) -> str:
    """Markdown report of a multiple-shooting discovery (``discovery.json`` content)."""
    from furuta_model.effects import EFFECTS

    pr = d["protocol"]
    b, f = d["base"]["test"], d["final"]["test"]
    named = d["named_effects"]
    L: list[str] = ["# Discrepancy report (multiple shooting)", "",
                    f"Protocol: each subsystem identified on its own under multiple shooting, re-initialised from the "
                    f"measurement every {pr['pendulum_horizon']} samples (pendulum, driven by the measured arm motion) "
                    f"and {pr['servo_horizon']} samples (servo, driven by the logged voltage); base = the paper's "
                    f"pendulum (gl, d, k·ω·cos β) and the paper's servo at α = 1. Every fit is read beside the naive "
                    f"baseline ({pr['baseline']}).", ""]
    if named:
        L.append(f"**Missing physics found, in order: {', '.join('`' + n + '`' for n in named)}.** Held-out "
                 f"multiple-shooting fit went from θ {b['theta_fit']:.2f} % / β {b['beta_fit']:.2f} % (paper's "
                 f"structure) to θ {f['theta_fit']:.2f} % / β {f['beta_fit']:.2f} %; the constant-velocity "
                 f"baseline gives θ {b['baseline']['theta_fit']:.2f} % / β {b['baseline']['beta_fit']:.2f} %.")
    else:
        L.append(f"**No effect from the library is supported by the data.** The paper's structure fits the held-out "
                 f"windows at θ {b['theta_fit']:.2f} % / β {b['beta_fit']:.2f} % (baseline θ "
                 f"{b['baseline']['theta_fit']:.2f} % / β {b['baseline']['beta_fit']:.2f} %).")
    cl = d.get("closed_loop")
    if cl:
        def _g(m: dict[str, Any], k: str) -> str:
            return "diverged" if m.get(k) is None else f"{m[k]:.2f} %"

        L += ["", f"Closed loop on the held-out runs (the same parameters with each run's own controller in the "
                  f"loop, from {pr['start_time']:g} s; reported, not used to choose): θ fit {_g(cl['base'], 'theta_fit')} → "
                  f"{_g(cl['final'], 'theta_fit')}, β fit {_g(cl['base'], 'beta_fit')} → {_g(cl['final'], 'beta_fit')} "
                  f"(gap to 100 %: θ {_g(cl['base'], 'theta_gap')} → {_g(cl['final'], 'theta_gap')}, β "
                  f"{_g(cl['base'], 'beta_gap')} → {_g(cl['final'], 'beta_gap')})."]
    if d["unexplained"]:
        L += ["", "**Residual above the encoder floor remains** (the library does not account for it):"]
        for u in d["unexplained"]:
            L.append(f"- {u['channel']}: {u['evidence']}")
    if pr.get("not_hostable_under_multiple_shooting"):
        L += ["", "Not tried (no term under this protocol): "
              + ", ".join(f"`{c}`" for c in pr["not_hostable_under_multiple_shooting"]) + "."]
    L += ["", f"Decision rule: {d['criterion']}.", "",
          "## Step by step (held-out multiple-shooting fit %, baseline in brackets)", "",
          "| step | effect | subsystem | ΔBIC (train) | held-out cost drop | θ fit before → after | β fit before → after | kept |"
          + (" held-out closed loop θ / β after |" if cl else ""),
          "|---|---|---|---|---|---|---|---|" + ("---|" if cl else "")]
    for i, st in enumerate(d["steps"], 1):
        ev, tb, ta = st["evidence"], st["test_before"], st["test_after"]
        ca = st.get("closed_loop_after")
        L.append(f"| {i} | `{st['effect']}`{' (' + st['variant'] + ')' if st.get('variant') else ''} | {st['subsystem']} | "
                 f"{ev['delta_bic']:.1f} | {100 * ev['heldout_cost_drop']:.2f} % | "
                 f"{tb['theta_fit']:.2f} → {ta['theta_fit']:.2f} [{ta['theta_baseline']:.2f}] | "
                 f"{tb['beta_fit']:.2f} → {ta['beta_fit']:.2f} [{ta['beta_baseline']:.2f}] | "
                 f"{'**yes**' if st['kept'] else 'no'} |"
                 + (f" {_g(ca, 'theta_fit')} / {_g(ca, 'beta_fit')} |" if cl and ca else (" - |" if cl else "")))
    if not d["steps"]:
        L.append("| - | (none tried: max-effects 0) | | | | | | |")
    L += ["", "## Evidence", ""]
    for st in d["steps"]:
        if not st["kept"]:
            continue
        lib = d.get("effect_library", {}).get(st["effect"])
        ename = lib["name"] if lib else EFFECTS[st["effect"]].name
        ev = st["evidence"]
        added = ", ".join(f"{k} = {v:.4g}" for k, v in st["added_params"].items())
        rk = ", ".join(f"`{r['effect']}` {r['delta_bic']:.0f}" for r in ev.get("ranking", [])[:4])
        L.append(f"- **`{st['effect']}`** ({ename}; {added}), {st['subsystem']}: training windows' squared error "
                 f"{ev['train_cost_before']:.4g} → {ev['train_cost_after']:.4g} rad² (ΔBIC {ev['delta_bic']:.1f}; "
                 f"ranking that round, ΔBIC: {rk}); held-out {ev['test_cost_before']:.4g} → "
                 f"{ev['test_cost_after']:.4g} rad² ({100 * ev['heldout_cost_drop']:.1f} % lower).")
    L += ["", "## Parameters", "", "| parameter | paper's structure (MS fit) | final |", "|---|---|---|"]
    bp, fp = d["base"]["params"], d["final_params"]
    for k in dict.fromkeys(list(bp) + list(fp)):
        L.append(f"| {k} | {_fmt(bp.get(k), 4)} | {_fmt(fp.get(k), 4)} |")
    warns = [w for sub in d["final"]["subsystems"].values() for w in sub.get("warnings", [])]
    if warns:
        L += ["", "Bound warnings: " + "; ".join(warns) + "."]
    if figures:
        L += ["", "## Figures", ""] + [f"![{fg}]({fg})" for fg in figures]
    L += ["", f"Run time {d['timing'].get('total_s', float('nan')):.1f} s."]
    if command:
        L += ["", f"Command: `{command}`"]
    return "\n".join(L) + "\n"


def make_figures_shooting(res: Any, train: Sequence[Any], test: Sequence[Any], out: Path) -> list[Path]:
    """Held-out run: measured vs the paper's and the final structure under multiple shooting, and the
    pendulum residual against the measured arm acceleration before/after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from furuta_model.discrepancy import _ShootData

    pr = res.protocol
    paths: list[Path] = []
    H = {"pendulum": pr["pendulum_horizon"], "servo": pr["servo_horizon"]}
    D = {s: _ShootData(test[:1], s, H[s], pr["smoothing"], pr["start_time"]) for s in H}
    exp = test[0]
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for a_, s, nm in ((ax[0], "servo", "θ (rad)"), (ax[1], "pendulum", "β (rad)")):
        y = D[s].sig[0]["y"]
        a_.plot(exp.t, y, "k-", lw=1.2, label="measured")
        a_.plot(exp.t, D[s].series(res.base[s].params)[0], "C1--", lw=1, label="paper's structure")
        a_.plot(exp.t, D[s].series(res.final[s].params)[0], "C0-", lw=1, label="final")
        a_.set_ylabel(nm)
    ax[0].legend(loc="best")
    ax[1].set_xlabel("t (s)")
    fig.suptitle(f"Held-out {exp.name}: multiple shooting (H = {H['pendulum']} pendulum, {H['servo']} servo)")
    fig.tight_layout()
    p = out / "model_vs_data.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    Dt = _ShootData(train, "pendulum", H["pendulum"], pr["smoothing"], pr["start_time"])
    x = Dt.g("thdd")[Dt.mask]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for a_, prm, lab in ((ax[0], res.base["pendulum"].params, "paper's structure"),
                         (ax[1], res.final["pendulum"].params, "final")):
        r = (Dt.Y - Dt.predict(prm))[Dt.mask]
        k = np.linspace(0, x.size - 1, min(5000, x.size)).astype(int)
        a_.plot(x[k], r[k], ".", ms=1.5, alpha=0.3, color="0.5")
        a_.axhline(0, color="k", lw=0.5)
        a_.set_title(lab)
        a_.set_xlabel("measured arm acceleration θ̈ (rad/s², smoothed)")
    ax[0].set_ylabel("β window error, measured − model (rad)")
    fig.suptitle("Pendulum multiple-shooting error against arm acceleration (training windows)")
    fig.tight_layout()
    p = out / "residual_pendulum_vs_theta_ddot.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _jsonable(o: Any) -> Any:
    import numpy as np

    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from furuta_identifier.cli_common import joint_names, run_in_output_dir

    def read_kw() -> None:
        args.read_kw = joint_names(args.joints)

    # refused before any work: --out a file or a folder of earlier results (without --overwrite)
    return run_in_output_dir(args, "furuta-discover", lambda: _run(args, argv), (read_kw,))


def _run(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    from furuta_model.errors import ConfigError, FurutaError

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"[furuta-discover] {msg}", file=sys.stderr, flush=True)

    try:
        from furuta_model.discrepancy import discover
        from furuta_model.identification import load_config
        from furuta_model.io.bags import read_experiments

        if args.max_effects < 0:
            raise ConfigError(f"--max-effects must be >= 0, got {args.max_effects}")
        for nm in ("horizon", "servo_horizon"):
            v = getattr(args, nm)
            if v is not None and v < 2:
                raise ConfigError(f"--{nm.replace('_', '-')} must be an integer >= 2 samples, got {v}")
        real = None
        if args.config:
            from furuta_model.protocols import is_real_data_config, load_real_config

            if is_real_data_config(args.config):
                real = load_real_config(args.config)
        protocol = args.protocol or ("multiple-shooting" if real is not None else "free-run")
        if protocol == "multiple-shooting":
            return _main_shooting(args, argv, real, progress)
        if real is not None:
            raise ConfigError(f"--config {args.config} is a real_data: configuration; with --protocol free-run give "
                              f"an identification configuration (or none)")
        if args.horizon is not None or args.servo_horizon is not None or args.min_fit_gain is not None:
            raise ConfigError("--horizon/--servo-horizon/--min-fit-gain need --protocol multiple-shooting")
        cfg = load_config(args.config) if args.config else None
        memory: Any = DEFAULT_MEMORY if cfg is None else cfg.memory
        if args.memory is not None:
            memory = memory_arg(args.memory)
        cands = [c.strip() for c in args.candidates.split(",") if c.strip()] if args.candidates else None
        t0 = time.perf_counter()
        progress(f"reading {len(args.train)} training and {len(args.test)} held-out bags")
        train = read_experiments(args.train, **args.read_kw)
        test = read_experiments(args.test, **args.read_kw)
        progress(f"read in {time.perf_counter() - t0:.1f} s")
        res = discover(train, test, max_effects=args.max_effects, seed=args.seed, memory=memory,
                       candidates=cands, config=cfg, progress=progress,
                       **({} if cfg is None else {"transient": cfg.transient, "w_theta": cfg.w_theta,
                                                  "w_beta": cfg.w_beta}))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        raw = res.as_dict()
        d = _jsonable(raw)
        d["train"] = [{"name": e.name, "source": _jsonable(dict(e.source))} for e in train]
        d["test_experiments"] = [{"name": e.name, "source": _jsonable(dict(e.source))} for e in test]
        d["ts"] = float(train[0].ts)  # the final model's sample period (load_model runs it)
        figs = [] if args.no_figures else [p.name for p in make_figures(res, test, out)]
        cmd = "furuta-discover " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
        (out / "discovery.json").write_text(json.dumps(d, indent=1, allow_nan=False))
        raw["seed"], raw["timing"] = d["seed"], d["timing"]
        (out / "report.md").write_text(render_report(raw, command=cmd, figures=figs))
    except (FurutaError, OSError) as exc:
        print(f"furuta-discover: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("furuta-discover: interrupted", file=sys.stderr)
        return 130
    b, f = res.base.test, res.final.test
    print(f"named effects: {', '.join(res.named_effects) or 'none'}")
    print(f"held-out fit: theta {b['theta_fit']:.2f} -> {f['theta_fit']:.2f} %, "
          f"beta {b['beta_fit']:.2f} -> {f['beta_fit']:.2f} %")
    if res.unexplained:
        print(f"unexplained: {', '.join(u['channel'] for u in res.unexplained)}")
    print(f"wrote {out / 'discovery.json'}")
    print(f"wrote {out / 'report.md'}")
    return 0


def _main_shooting(args: argparse.Namespace, argv: Sequence[str] | None, real: Any, progress: Any) -> int:
    """``--protocol multiple-shooting``: the loop per subsystem (FurutaError propagates to main)."""
    from furuta_model.discrepancy import discover_shooting
    from furuta_model.io.bags import read_experiments

    if args.memory is not None:
        from furuta_model.errors import ConfigError

        raise ConfigError("--memory has no meaning under --protocol multiple-shooting (integer-order servo)")
    kw: dict[str, Any] = {}
    if real is not None:
        kw = dict(horizon=real.pendulum_horizon, servo_horizon=real.servo_horizon, smoothing=real.smoothing,
                  start_time=real.start_time, bounds=dict(real.bounds))
    if args.horizon is not None:
        kw["horizon"] = args.horizon
    if args.servo_horizon is not None:
        kw["servo_horizon"] = args.servo_horizon
    if args.min_fit_gain is not None:
        kw["min_fit_gain"] = args.min_fit_gain
    cands = [c.strip() for c in args.candidates.split(",") if c.strip()] if args.candidates else None
    t0 = time.perf_counter()
    progress(f"reading {len(args.train)} training and {len(args.test)} held-out bags")
    train = read_experiments(args.train, **args.read_kw)
    test = read_experiments(args.test, **args.read_kw)
    progress(f"read in {time.perf_counter() - t0:.1f} s")
    res = discover_shooting(train, test, max_effects=args.max_effects, seed=args.seed, candidates=cands,
                            progress=progress, **kw)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    d = _jsonable(res.as_dict())
    d["train"] = [{"name": e.name, "source": _jsonable(dict(e.source))} for e in train]
    d["test_experiments"] = [{"name": e.name, "source": _jsonable(dict(e.source))} for e in test]
    figs = [] if args.no_figures else [p.name for p in make_figures_shooting(res, train, test, out)]
    cmd = "furuta-discover " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    (out / "discovery.json").write_text(json.dumps(d, indent=1, allow_nan=False))
    (out / "report.md").write_text(render_report_shooting(d, command=cmd, figures=figs))
    b, f = d["base"]["test"], d["final"]["test"]
    print(f"named effects: {', '.join(res.named_effects) or 'none'}")
    if d.get("closed_loop"):
        cb, cf = d["closed_loop"]["base"], d["closed_loop"]["final"]
        g = lambda m, k: "diverged" if m.get(k) is None else f"{m[k]:.2f} %"  # noqa: E731
        print(f"held-out closed loop (each run with its own controller): theta {g(cb, 'theta_fit')} -> "
              f"{g(cf, 'theta_fit')}, beta {g(cb, 'beta_fit')} -> {g(cf, 'beta_fit')}")
    print(f"held-out multiple-shooting fit: theta {b['theta_fit']:.2f} -> {f['theta_fit']:.2f} % "
          f"(baseline {b['baseline']['theta_fit']:.2f} %), beta {b['beta_fit']:.2f} -> {f['beta_fit']:.2f} % "
          f"(baseline {b['baseline']['beta_fit']:.2f} %)")
    if res.unexplained:
        print(f"unexplained: {', '.join(u['channel'] for u in res.unexplained)}")
    print(f"wrote {out / 'discovery.json'}")
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
