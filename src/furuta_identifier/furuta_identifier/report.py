"""Human report of an identification: ``report.md`` and PNG figures (matplotlib, Agg backend).

Rendering lives here, beside the CLIs (``furuta-identify``, ``furuta-demo``), not in the pure core:
:mod:`furuta_model` returns numbers and never imports matplotlib.

Figures (analogues of the paper's):

* ``fig3_servo.png`` (Fig. 3): input u, arm angle theta data vs model, arm rate omega, per test experiment;
* ``fig4_pendulum.png`` (Fig. 4): pendulum angle beta data vs model, with and without the polish;
* ``fig5_bias.png`` (Fig. 5): total beta error and its slow bias (Eq. 24), and the corrected beta;
* ``convergence.png``: best and mean cost per iteration of the global search, and the polished cost.

Every figure title names the prediction protocol that produced it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from furuta_model import bias as _bias
from furuta_model.errors import DataError
from furuta_model.experiment import Experiment
from furuta_model.params import UNITS

__all__ = ["write_report", "make_figures", "render_markdown", "FIGURES"]

FIGURES = ("fig3_servo.png", "fig4_pendulum.png", "fig5_bias.png", "convergence.png")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "n/a"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not np.isfinite(f):
        return "diverged" if f == float("-inf") else "n/a"
    return f"{f:.{nd}f}"


def _g(v: float, nd: int = 6) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{nd}g}"


def _shown(result: Any, max_n: int = 3) -> list[tuple[Experiment, str]]:
    exps = [(e, "test") for e in result.test] or [(e, "train") for e in result.train]
    return exps[:max_n]


def make_figures(result: Any, out_dir: str | os.PathLike[str], *, stride: int = 2) -> list[Path]:
    """Draw the four figures into ``out_dir``; return their paths.

    Needs ``result.structure`` and the experiments (an in-memory result of ``identify``).
    """
    plt = _plt()
    out = Path(out_dir)
    shown = _shown(result)
    preds = _predictions(result, shown)
    s = slice(None, None, max(int(stride), 1))
    draw = (lambda: _fig_servo(plt, result, shown, preds, s), lambda: _fig_pendulum(plt, result, shown, preds, s),
            lambda: _fig_bias(plt, result, shown, preds, s), lambda: _fig_convergence(plt, result))
    return [_save(plt, fig(), out / name) for fig, name in zip(draw, FIGURES)]  # one figure open at a time


def _save(plt: Any, fig: Any, path: Path) -> Path:
    """Lay out, write (90 dpi) and close one figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


_Preds = list[tuple[Any, Any]]


def _predictions(result: Any, shown: Sequence[tuple[Experiment, str]]) -> _Preds:
    """(final, unpolished) prediction per shown experiment; None where it fails or diverges (a
    diverging or invalid prediction still gets a figure) or without a polish."""
    preds = []
    for e, _ in shown:
        try:
            fin = result.predict(e, polished=True)
        except Exception:  # a diverging or invalid prediction still gets a figure
            fin = None
        un = None
        if result.polish is not None:
            try:
                un = result.predict(e, polished=False)
            except Exception:
                un = None
        preds.append((fin, un))
    return preds


def _fig_servo(plt: Any, result: Any, shown: Sequence[tuple[Experiment, str]], preds: _Preds, s: slice) -> Any:
    """Fig. 3 analogue: input u, theta data vs model, omega, one column per experiment."""
    trans = result.config.transient
    fig, axes = plt.subplots(3, len(shown), figsize=(5.2 * len(shown), 7.5), squeeze=False, sharex="col")
    for j, ((e, role), (fin, _)) in enumerate(zip(shown, preds)):
        t = e.t[s]
        axes[0, j].plot(t, e.u[s], "k", lw=0.7)
        axes[0, j].set_ylabel("u [V]")
        axes[0, j].set_title(f"{e.name} ({role})")
        axes[1, j].plot(t, e.theta[s], "k", lw=1.2, label="data")
        if fin is not None:
            axes[1, j].plot(t, fin.theta[s], "C1--", lw=1.0, label="model")
        axes[1, j].set_ylabel("theta [rad]")
        axes[1, j].legend(loc="best", fontsize=8)
        if e.omega is not None:
            axes[2, j].plot(t, e.omega[s], "k", lw=0.8, label="data")
        if fin is not None:
            axes[2, j].plot(t, fin.omega[s], "C1--", lw=0.8, label="model")
        axes[2, j].set_ylabel("omega [rad/s]")
        axes[2, j].set_xlabel("t [s]")
        axes[2, j].legend(loc="best", fontsize=8)
        for a in axes[:, j]:
            a.axvspan(0, trans, color="0.9", lw=0)
    fig.suptitle(f"Servo subsystem (Fig. 3 analogue), protocol: {result.protocol}", fontsize=10)
    return fig


def _fig_pendulum(plt: Any, result: Any, shown: Sequence[tuple[Experiment, str]], preds: _Preds, s: slice) -> Any:
    """Fig. 4 analogue: beta data vs model, with and without the polish, one row per experiment."""
    trans = result.config.transient
    polished = result.polish is not None
    fig, axes = plt.subplots(len(shown), 1, figsize=(10, 2.8 * len(shown)), squeeze=False)
    for i, ((e, role), (fin, un)) in enumerate(zip(shown, preds)):
        a = axes[i, 0]
        t = e.t[s]
        a.plot(t, e.beta[s], "k", lw=1.2, label="data")
        if un is not None:
            a.plot(t, un.beta[s], "C0:", lw=0.9, label="model, swarm only (no polish)")
        if fin is not None:
            a.plot(t, fin.beta[s], "C1--", lw=1.0, label="model" + (" (polished)" if polished else ""))
        a.axvspan(0, trans, color="0.9", lw=0)
        a.set_ylabel("beta [rad]")
        a.set_title(f"{e.name} ({role})", fontsize=9)
        a.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"Pendulum subsystem (Fig. 4 analogue), protocol: {result.protocol}", fontsize=10)
    return fig


def _fig_bias(plt: Any, result: Any, shown: Sequence[tuple[Experiment, str]], preds: _Preds, s: slice) -> Any:
    """Fig. 5 analogue: total beta error and its slow bias (Eq. 24), and the corrected beta."""
    fig, axes = plt.subplots(2, len(shown), figsize=(5.2 * len(shown), 5.5), squeeze=False, sharex="col")
    mode, cut = result.config.bias_mode, result.config.bias_cutoff
    for j, ((e, role), (fin, _)) in enumerate(zip(shown, preds)):
        t = e.t[s]
        if fin is None or not np.all(np.isfinite(fin.beta)):
            axes[0, j].set_title(f"{e.name}: prediction diverged")
            continue
        corr = _bias.correct_offline(e.beta, fin.beta, ts=e.ts, cutoff=cut, mode=mode)  # type: ignore[arg-type]
        err = e.beta - fin.beta
        axes[0, j].plot(t, err[s], "0.5", lw=0.6, label="total error beta - beta_hat")
        axes[0, j].plot(t, (corr - fin.beta)[s], "C3", lw=1.4, label=f"slow bias (LPF {cut:g} Hz, {mode})")
        axes[0, j].set_ylabel("error [rad]")
        axes[0, j].set_title(f"{e.name} ({role})")
        axes[0, j].legend(loc="best", fontsize=7)
        axes[1, j].plot(t, e.beta[s], "k", lw=1.2, label="data")
        axes[1, j].plot(t, corr[s], "C2--", lw=1.0, label="corrected model")
        axes[1, j].set_ylabel("beta [rad]")
        axes[1, j].set_xlabel("t [s]")
        axes[1, j].legend(loc="best", fontsize=7)
    fig.suptitle(f"Bias correction (Fig. 5 analogue; uses the measurement), protocol: {result.protocol}", fontsize=10)
    return fig


def _fig_convergence(plt: Any, result: Any) -> Any:
    """Best and mean cost per iteration of the global search, and the polished cost."""
    opt = result.optimizer
    fig, ax = plt.subplots(figsize=(7, 4))
    hf = np.asarray(opt.history_fun, dtype=float)
    hm = np.asarray(opt.history_mean, dtype=float)
    it = np.arange(hf.size)
    ax.semilogy(it, hf, "C0", lw=1.5, label=f"best so far ({opt.method})")
    if hm.size == hf.size and np.any(np.isfinite(hm)):
        ab = bool(getattr(opt, "options", {}).get("early_abandon", False))
        ax.semilogy(it, hm, "C0:", lw=1.0, label="population mean" + (" (a lower bound: early abandon)" if ab else ""))
    ax.axvline(result.iterations_to_converge, color="0.5", ls="--", lw=0.8,
               label=f"iterations to converge ({result.iterations_to_converge})")
    if result.polish is not None:
        ax.axhline(result.polish.fun, color="C1", lw=1.2, label=f"after polish (J = {result.polish.fun:.4g})")
    ax.set_xlabel("iteration")
    ax.set_ylabel("J (Eq. 13) [rad^2]")
    ax.set_title(f"Convergence, protocol: {result.protocol}", fontsize=10)
    ax.legend(fontsize=8)
    return fig


def _exp_table(ms: Sequence[Any]) -> list[str]:
    rows = ["| experiment | role | theta fit % | theta RMSE | theta MAE | omega fit % | beta fit % | beta RMSE "
            "| beta MAE | beta corr. fit % | beta corr. RMSE |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in ms:
        om = _fmt(m.omega.fit) if m.omega is not None else "n/a"
        rows.append(f"| {m.name} | {m.role} | {_fmt(m.theta.fit)} | {_fmt(m.theta.rmse, 5)} | {_fmt(m.theta.mae, 5)} "
                    f"| {om} | {_fmt(m.beta.fit)} | {_fmt(m.beta.rmse, 5)} | {_fmt(m.beta.mae, 5)} "
                    f"| {_fmt(m.beta_corrected.fit)} | {_fmt(m.beta_corrected.rmse, 5)} |")
    return rows


def _starts_lines(r: Any) -> list[str]:
    """The starts actually run, when the pipeline added any (restarts, a second search, the gentle records)."""
    st = list(getattr(r, "starts", ()) or ())
    if len(st) <= max(int(r.config.starts), 1):
        return []
    best = min(range(len(st)), key=lambda i: st[i].polished_fun if st[i].polished_fun is not None else st[i].fun)
    parts = [f"{s.stage}: cost {s.polished_fun if s.polished_fun is not None else s.fun:.4g}"
             + (" (kept)" if i == best else "") for i, s in enumerate(st)]
    return [f"- Starts run ({len(st)}; the best kept): " + "; ".join(parts) + "."]


def _x0_line(r: Any) -> str:
    est = tuple(getattr(r, "estimated_x0", ()))
    if est:
        return (f"first-sample states estimated per experiment ({', '.join(est)}), because "
                + ("the configuration asks for it" if r.config.estimate_x0 is True else
                   "some records do not start at rest (a voltage at k = 0, motion, or a late start)"))
    return "the measured first samples (every record starts at rest)" if r.config.estimate_x0 == "auto" else \
        "the measured first samples"


def _uncertainty_lines(unc: Any) -> list[str]:
    from furuta_model.uncertainty import tradeoffs

    how = ("the Jacobian at the estimate, scaled by each channel's residual variance (linearised; coloured "
           "residuals make it optimistic)" if unc.method == "jacobian" else
           f"{unc.details.get('samples', '?')} re-fits on training sets resampled by experiment (bootstrap)")
    L = ["", f"± std: standard errors from {how}.", "", "Correlation of the estimates:", "",
         "| | " + " | ".join(unc.names) + " |", "|---|" + "---:|" * len(unc.names)]
    for i, n in enumerate(unc.names):
        L.append(f"| {n} | " + " | ".join(f"{unc.corr[i, j]:+.3f}" for j in range(len(unc.names))) + " |")
    tr = tradeoffs(unc)
    if tr:
        L += ["", "Trade-offs: " + "; ".join(f"{a} and {b} (corr {c:+.4f})" for a, b, c in tr) +
              ": the data pin down a combination of these better than each alone, so read them together "
              "(with the same M and Ts)."]
    if unc.undetermined:
        L += ["", f"Not determined by these data: {', '.join(unc.undetermined)}."]
    return L


def render_markdown(result: Any, *, command: str | None = None, figures: Sequence[str] = FIGURES) -> str:
    """The text of ``report.md``."""
    r = result
    c = r.config
    L: list[str] = ["# Furuta pendulum identification report", ""]
    if command:
        L += ["Reproduce with:", "", "```", command, "```", ""]
    L += ["## Setup", "",
          f"- Structure: `{r.structure_name}`; prediction protocol: **{r.protocol}** (every figure and table below).",
          f"- Sample period Ts = {r.ts:g} s; GL memory M = {r.memory if r.memory is not None else 'full'}"
          + (f" ({r.memory * r.ts:g} s)" if r.memory is not None else "") + ".",
          f"- Optimizer: {c.optimizer}, {c.population} x {c.iterations} (seed {r.seed}, {c.starts} start(s)); "
          f"polish: {'least squares from the best wolf' if c.polish else 'off (the paper protocol)'}.",
          *_starts_lines(r),
          f"- Cost: Eq. 13, w_theta = {c.w_theta:g}, w_beta = {c.w_beta:g}, first {c.transient:g} s excluded.",
          f"- Initial states: {_x0_line(r)}; "
          f"drift term: {'order ' + str(c.drift_order) if c.drift_order >= 0 else 'off'}; "
          f"curriculum: {'on' if c.curriculum else 'off'}.",
          f"- Training: {', '.join(e.name for e in r.train)}; test: {', '.join(e.name for e in r.test) or 'none'}.",
          ""]
    if r.warnings:
        L += ["## Warnings", ""] + [f"- {w}" for w in r.warnings] + [""]
    unc = getattr(r, "uncertainty", None)
    sd = dict(zip(unc.names, unc.std)) if unc is not None else {}
    L += ["## Parameters", "",
          "| parameter | estimate | ± std | unit | lower bound | upper bound | without polish |",
          "|---|---:|---:|---|---:|---:|---:|"]
    for j, n in enumerate(r.param_names):
        lo, hi = np.asarray(r.bounds)[j]
        flag = " (on bound)" if any(n in w and "bound" in w for w in r.warnings) else ""
        pm = _g(sd[n], 2) if n in sd else "n/a"
        L.append(f"| {n} | {_g(r.named_params[n], 7)}{flag} | {pm} | {UNITS.get(n, '')} | {_g(lo)} | {_g(hi)} "
                 f"| {_g(r.unpolished_named[n], 7)} |")
    if unc is not None:
        L += _uncertainty_lines(unc)
    L += ["", f"J (training, raw Eq. 13) = {_g(r.cost)} rad^2 over {r.n_cost_samples} samples per output, "
          f"{_g(r.cost_per_sample, 4)} rad^2 per sample; without polish J = {_g(r.unpolished_cost)}.",
          f"Iterations: {r.iterations}; iterations to converge (first within 1 % of the final best): "
          f"{r.iterations_to_converge}; parameter sets simulated (polish included): {r.evaluations}.", ""]
    if r.drift:
        L += ["Drift on beta estimated per training experiment (c0 rad, c1 rad/s, ...):", ""]
        L += [f"- {k}: " + ", ".join(f"{v:.3g}" for v in vs) for k, vs in r.drift.items()] + [""]
    if r.curriculum:
        L += [f"Curriculum: stage 1 on {', '.join(r.curriculum['gentle'])} "
              f"(J = {_g(r.curriculum['stage1_cost'])}), then all training experiments.", ""]
    L += [f"## Fit per experiment (protocol: {r.protocol})", "",
          "Fit is MATLAB's `compare` fit in % after the transient; RMSE and MAE in rad (omega: fit only, rad/s). "
          "The corrected beta uses the measurement (Eq. 24-25, "
          f"{c.bias_mode}, {c.bias_cutoff:g} Hz): it is not the model's own fit.", "",
          "### With polish" if r.polish is not None else "### Swarm only (the paper protocol)", ""]
    L += _exp_table(r.experiments)
    if r.polish is not None:
        L += ["", "### Without polish (the paper's protocol: the swarm's best)", ""]
        L += _exp_table(r.experiments_unpolished)
    st = r.summary("test")
    if st:
        L += ["", f"Test mean: theta fit {_fmt(st['theta_fit'])} %, beta fit {_fmt(st['beta_fit'])} %, "
              f"bias-corrected beta fit {_fmt(st['beta_corrected_fit'])} %."]
        if r.polish is not None:
            su = r.summary("test", polished=False)
            L += [f"Without polish: theta fit {_fmt(su['theta_fit'])} %, beta fit {_fmt(su['beta_fit'])} %, "
                  f"corrected {_fmt(su['beta_corrected_fit'])} %."]
    tm = r.timing
    L += ["", "## Timing (wall, s; noisy on a shared machine)", "",
          "| read | JIT warm-up | optimise | polish | report | optimise + polish |", "|---:|---:|---:|---:|---:|---:|",
          f"| {tm.get('read', 0):.3f} | {tm.get('jit', 0):.3f} | {tm.get('optimise', 0):.3f} | {tm.get('polish', 0):.3f} "
          f"| {tm.get('report', 0):.3f} | {r.elapsed_s:.3f} |", ""]
    if figures:
        L += ["## Figures", "", f"All figures: protocol {r.protocol}; shaded: the excluded transient.", ""]
        cap = {"fig3_servo.png": "Servo: input, theta data vs model, omega (Fig. 3 analogue)",
               "fig4_pendulum.png": "Pendulum: beta data vs model, with and without polish (Fig. 4 analogue)",
               "fig5_bias.png": "Bias correction: total error, slow bias, corrected beta (Fig. 5 analogue)",
               "convergence.png": "Convergence of the global search and the polished cost"}
        for f in figures:
            L += [f"![{cap.get(f, f)}]({f})", "", f"*{cap.get(f, f)}.*", ""]
    return "\n".join(L) + "\n"


def write_report(result: Any, out_dir: str | os.PathLike[str], *, command: str | None = None,
                 figures: bool = True) -> Path:
    """Write ``report.md`` (and the figures unless ``figures=False``) into ``out_dir``; return its path."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create output directory {str(out)!r}: {exc.strerror or exc}") from None
    names: Sequence[str] = ()
    if figures:
        names = [p.name for p in make_figures(result, out)]
    p = out / "report.md"
    p.write_text(render_markdown(result, command=command, figures=names))
    return p
