"""Markdown report of a real-data identification (:class:`furuta_model.protocols.RealDataResult`): the
held-out table, the per-run table, the parameters and the warnings.

Rendering lives here, beside the CLIs that print or write it (``furuta-identify --config`` with a
``real_data:`` section, ``scripts/study_real_data.py``), not in the pure core: :mod:`furuta_model.protocols`
returns numbers (issue 12, item 6).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from furuta_model.protocols import DEFAULT_BOUNDS, PHYS_NAMES, RealDataResult

__all__ = ["render_markdown"]


def _f(v: float, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "diverged"
    return f"{v:.{nd}f}"


def _table(result, paper=None) -> str:
    s = result.summary("test")
    st = result.summary("train")
    lines = ["| protocol (held-out runs: mean of {n}) | theta fit % | theta RMSE (deg) | beta fit % | "
             "beta RMSE (deg) | baseline theta fit % | baseline beta fit % | held-out median theta / beta fit % | "
             "train theta / beta fit % |".format(n=len(result.test)),
             "|---|---|---|---|---|---|---|---|---|"]
    names = {"closed_loop": "closed loop (PD controller in the loop, one run from 0.5 s)",
             "servo": f"multiple shooting, servo (H = {result.config['servo_horizon']})",
             "pendulum": f"multiple shooting, pendulum (H = {result.config['pendulum_horizon']})"}
    deg = 180.0 / math.pi
    for k in ("closed_loop", "servo", "pendulum"):
        if k not in s:
            continue
        m, t = s[k], st.get(k, {})
        rows = result.scores[k]["test"]
        med = {f: float(np.median([getattr(r, f) for r in rows])) for f in ("theta_fit", "beta_fit")}
        lines.append(f"| {names[k]} | {_f(m.get('theta_fit', math.nan))} | "
                     f"{_f(m.get('theta_rmse', math.nan) * deg, 2)} | {_f(m.get('beta_fit', math.nan))} | "
                     f"{_f(m.get('beta_rmse', math.nan) * deg, 2)} | {_f(m.get('theta_fit_baseline', math.nan))} | "
                     f"{_f(m.get('beta_fit_baseline', math.nan))} | {_f(med['theta_fit'])} / {_f(med['beta_fit'])} | "
                     f"{_f(t.get('theta_fit', math.nan))} / "
                     f"{_f(t.get('beta_fit', math.nan))} |")
    if paper is not None:
        te = paper["scores"]["test"]
        mt = lambda f: float(np.mean([r[f] for r in te])) if te else math.nan  # noqa: E731
        tr = paper["scores"]["train"]
        mtr = lambda f: float(np.mean([r[f] for r in tr])) if tr else math.nan  # noqa: E731
        lines.append(f"| free run, paper's structure (FOGWO + polish) | {_f(mt('theta_fit'))} | "
                     f"{_f(mt('theta_rmse') * deg, 2)} | {_f(mt('beta_fit'))} | {_f(mt('beta_rmse') * deg, 2)} | - | - | "
                     f"{_f(float(np.median([r['theta_fit'] for r in te])))} / "
                     f"{_f(float(np.median([r['beta_fit'] for r in te])))} | "
                     f"{_f(mtr('theta_fit'))} / {_f(mtr('beta_fit'))} |")
    return "\n".join(lines)


def _per_run_table(result) -> str:
    lines = ["| run | role | CL theta % | CL beta % | MS servo theta % (baseline) | MS pendulum beta % (baseline) |",
             "|---|---|---|---|---|---|"]
    for role, names in (("train", result.train), ("test", result.test)):
        for i, n in enumerate(names):
            def g(k, f):
                sc = result.scores.get(k, {}).get(role, [])
                return getattr(sc[i], f) if i < len(sc) else math.nan
            lines.append(f"| {n} | {role} | {_f(g('closed_loop', 'theta_fit'))} | {_f(g('closed_loop', 'beta_fit'))} | "
                         f"{_f(g('servo', 'theta_fit'))} ({_f(g('servo', 'theta_fit_baseline'))}) | "
                         f"{_f(g('pendulum', 'beta_fit'))} ({_f(g('pendulum', 'beta_fit_baseline'))}) |")
    return "\n".join(lines)


def _params_table(result) -> str:
    lines = ["| parameter | servo MS | pendulum MS | closed loop | bounds |", "|---|---|---|---|---|"]
    b = dict(DEFAULT_BOUNDS)
    b.update({k: tuple(v) for k, v in result.config["bounds"].items()})
    for n in PHYS_NAMES:
        vals = [result.fits[k].params.get(n, math.nan) if k in result.fits else math.nan
                for k in ("servo", "pendulum", "closed_loop")]
        if all(math.isnan(v) for v in vals):
            continue  # switched off in every protocol
        lines.append(f"| {n} | " + " | ".join(_f(v, 4) for v in vals) + f" | [{b[n][0]:g}, {b[n][1]:g}] |")
    return "\n".join(lines)


def render_markdown(result: RealDataResult, paper: Mapping[str, Any] | None = None) -> str:
    """The held-out table, the per-run table, the parameters and the warnings, as Markdown text.

    ``paper`` is :func:`furuta_model.protocols.paper_free_run`'s output (the paper's structure under free
    run), or None.
    """
    md = ["## Held-out figures", "", _table(result, paper), "", "## Per run", "", _per_run_table(result), "",
          "## Parameters (fitted on the training runs)", "", _params_table(result), ""]
    warn = [w for k in ("servo", "pendulum", "closed_loop") if k in result.fits for w in result.fits[k].warnings]
    if warn:
        md += ["## Warnings", ""] + [f"- {w}" for w in warn] + [""]
    md.append(f"Elapsed {result.elapsed:.0f} s for the physical protocols (timings on a shared machine are noisy).")
    return "\n".join(md)
