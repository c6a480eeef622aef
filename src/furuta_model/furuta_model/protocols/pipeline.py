"""The real-data pipeline (config -> fits -> held-out scores): :func:`identify_real` and its
:class:`RealDataResult`, and the paper's free run on the same runs for comparison (:func:`paper_free_run`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import ConfigError
from ..experiment import Experiment
from .config import RealDataConfig
from .fitting import ExperimentScore, evaluate
from .physical import _Physical
from .signals import _experiments


@dataclass(frozen=True)
class RealDataResult:
    """Fits of every protocol on the training runs and their scores on every run.

    Attributes
    ----------
    fits : dict
        ``{"servo": ProtocolFit, "pendulum": ProtocolFit, "closed_loop": ProtocolFit,
        "closed_loop_stages": [ProtocolFit, ...]}`` (those that ran).
    scores : dict
        ``{protocol key: {"train": [ExperimentScore], "test": [ExperimentScore]}}``.
    config : dict
    train, test : tuple of str
    elapsed : float
        Wall time, s.
    """

    fits: dict[str, Any]
    scores: dict[str, dict[str, list[ExperimentScore]]]
    config: dict[str, Any]
    train: tuple[str, ...]
    test: tuple[str, ...]
    elapsed: float

    def summary(self, role: str = "test") -> dict[str, dict[str, float]]:
        """Mean figures per protocol over the ``role`` runs."""
        out: dict[str, dict[str, float]] = {}
        for key, sc in self.scores.items():
            rows = sc.get(role, [])
            if not rows:
                continue
            m: dict[str, float] = {}
            for f in ("theta_fit", "theta_rmse", "beta_fit", "beta_rmse", "theta_fit_baseline", "beta_fit_baseline"):
                v = np.array([getattr(r, f) for r in rows], dtype=float)
                if not np.all(np.isnan(v)):
                    m[f] = float(np.mean(v))
            out[key] = m
        return out

    def as_dict(self) -> dict[str, Any]:
        fits: dict[str, Any] = {}
        for k, v in self.fits.items():
            fits[k] = [f.as_dict() for f in v] if isinstance(v, list) else v.as_dict()
        return {"config": self.config, "train": list(self.train), "test": list(self.test),
                "elapsed_s": self.elapsed, "fits": fits,
                "scores": {k: {r: [s.as_dict() for s in v] for r, v in sc.items()} for k, sc in self.scores.items()},
                "summary_test": self.summary("test"), "summary_train": self.summary("train")}



def _stage_config(max_nfev: int) -> Any:
    """:func:`identify`'s configuration of one stage: no global search, the bounded least-squares fit
    with ``max_nfev`` residual evaluations, no excitation checks or Jacobian uncertainty of its own
    (the fit's ``uncertainty`` is kept)."""
    from ..identification import IdentificationConfig

    return IdentificationConfig(optimizer="none", polish=True, polish_max_nfev=max_nfev, seed=0, checks=False,
                                uncertainty="none")


def identify_real(train: Sequence[Experiment], test: Sequence[Experiment], config: RealDataConfig | None = None,
                  *, progress: Any = None) -> RealDataResult:
    """Identify the physical structure on closed-loop real runs and score every protocol.

    Every stage is :func:`furuta_model.identification.identify` of its protocol object (``optimizer:
    none``, then the least-squares fit). Steps (all on ``train`` only): (1) multiple shooting of the
    servo (horizon ``servo_horizon``) and (2) of the pendulum (``pendulum_horizon``; with ``pendulum_fast_arm: voltage`` it reads the
    servo's ``b``, ``delay`` and ``r_react`` from (1)), each by bounded least squares from the
    physics-based :data:`NOMINAL` values; (3) unless ``protocol`` is ``multiple-shooting``, the
    closed-loop output error from (1)+(2) through the restart ``curriculum``, ending with one
    closed-loop run per experiment from ``start_time`` (and, with ``closed_loop.horizon_stage``, a last
    stage on the twin's own k-step-ahead criterion, :class:`HorizonPrediction`, from that fit). Then every fitted protocol is scored on
    ``train`` and ``test`` (multiple shooting beside its constant-velocity baseline).

    ``progress(stage: str, info: str)`` is called between stages (the CLI prints it).
    """
    import time

    from ..identification import identify

    t0 = time.perf_counter()
    cfg = config or RealDataConfig()
    if cfg.structure != "physical":
        raise ConfigError("identify_real fits the physical structure; the paper's structure and free run go "
                          "through furuta_model.identification.identify")
    tr = _experiments(train)
    te = tuple(test)
    say = progress or (lambda stage, info: None)
    sv, pe, cl = cfg.structures()
    fits: dict[str, Any] = {}
    scores: dict[str, dict[str, list[ExperimentScore]]] = {}

    def stage(key: str, s: _Physical, max_nfev: int = 200, scored: bool = True, **kw: Any) -> Any:
        """One stage: ``identify`` of protocol ``s`` (no global search, its least-squares fit)."""
        r = identify(tr, te if scored else (), _stage_config(max_nfev), structure=s, **kw)
        if scored:
            scores[key] = {"train": r.protocol_scores["train"], "test": r.protocol_scores["test"]}
        return r.fit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # bound warnings are kept in the fits
        say("servo", f"multiple shooting of the arm, H = {sv.horizon}")
        fits["servo"] = stage("servo", sv)
        if pe.fast_arm == "voltage":  # the pendulum's fast arm motion comes through the servo's input gain
            pe = pe.with_servo(fits["servo"].params)
        say("pendulum", f"multiple shooting of the pendulum, H = {pe.horizon}")
        fits["pendulum"] = stage("pendulum", pe)
        if cfg.protocol == "closed-loop":
            x = cl.x_init({**fits["servo"].params, **fits["pendulum"].params})
            stages = []
            start: dict[str, list[float]] | None = None
            for h in cfg.curriculum:
                s = cl.with_horizon(h)
                say("closed-loop", f"closed-loop output error, {'one run' if h is None else f'restarts every {h}'}"
                    + (f", {', '.join(cfg.per_run)} per training run" if cfg.per_run else ""))
                f = stage("closed_loop", s, cfg.max_nfev, False, x_init=x, per_run=tuple(cfg.per_run),
                          per_run_start=start)
                if cfg.per_run:
                    start = {p: [f.per_run[e.name][p] for e in tr] for p in cfg.per_run}
                stages.append(f)
                x = f.x
            if cfg.horizon_stage is not None:  # the twin's own criterion, from the closed loop's fit
                hp = cfg.horizon_protocol(cl)
                say("closed-loop", f"{hp.k_ahead}-step-ahead prediction error from the twin's estimate "
                    f"(window {hp.mhe_window}, stride {hp.stride})")
                f = stage("closed_loop", hp, int(cfg.horizon_stage.get("max_nfev", cfg.max_nfev)), False, x_init=x)
                stages.append(f)
                x = f.x
            fits["closed_loop_stages"] = stages
            fits["closed_loop"] = stages[-1]
            # scored as one closed-loop run per experiment from start_time, whatever the last restart horizon
            scores["closed_loop"] = {"train": evaluate(cl, x, tr), "test": evaluate(cl, x, te) if te else []}
    all_warn = [w for k in ("servo", "pendulum", "closed_loop") if k in fits for w in fits[k].warnings]
    for w in all_warn:
        warnings.warn(w, UserWarning, stacklevel=2)
    return RealDataResult(fits, scores, cfg.as_dict(), tuple(e.name for e in tr), tuple(e.name for e in te),
                          time.perf_counter() - t0)



def paper_free_run(train: Sequence[Experiment], test: Sequence[Experiment], seed: int = 0) -> dict[str, Any]:
    """The paper's structure and protocol (FOGWO 25 x 60 + polish, gl bound widened to 300) for comparison."""
    from ..identification import IdentificationConfig, identify

    cfg = IdentificationConfig(seed=seed, bounds={"gl": (5.0, 300.0)}, transient=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = identify(train, test, cfg)
    rows = {"train": [], "test": []}
    for m in res.experiments:
        rows[m.role].append({"name": m.name, "theta_fit": m.theta.fit, "beta_fit": m.beta.fit,
                             "theta_rmse": m.theta.rmse, "beta_rmse": m.beta.rmse})
    return {"params": res.params.as_dict(), "scores": rows, "warnings": list(res.warnings)}
