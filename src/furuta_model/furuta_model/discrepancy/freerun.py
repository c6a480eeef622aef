"""The free-run discrepancy loop (:func:`discover`, issue 5 steps 1-4) and its result
(:class:`DiscoveryResult`, ``as_dict`` is ``discovery.json``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import registry as _registry
from ..effects import EFFECTS, Effect, EffectStructure, get_effect, kernel_effect
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..identifiability import check_excitation
from ..initial_state import needs_estimate, rest_anchored
from ..metrics import DEFAULT_TRANSIENT
from ..params import DEFAULT_MEMORY
from .candidates import _evidence, _refit, score_candidates
from .fit import Fit, _Data, fit_structure
from .inputs import ProgressFn, _exps
from .keep_rule import BIC_MARGIN, HELDOUT_MIN_DROP, _rel_drop
from .residuals import analyse_residuals, unexplained_structure
from .restate import RESTATE_ROUNDS, _estimate_first_samples, _reidentify, _restate


@dataclass(frozen=True)
class Step:
    """One candidate considered for addition (kept or not), with its evidence."""

    effect: str
    variant: str
    evidence: dict[str, Any]
    score: float
    added_params: dict[str, float]
    test_before: dict[str, float]
    test_after: dict[str, float]
    kept: bool
    fit: Fit = field(repr=False, compare=False)

    def as_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "variant": self.variant, "evidence": self.evidence, "score": self.score,
                "added_params": self.added_params, "test_before": self.test_before,
                "test_after": self.test_after, "kept": self.kept}



@dataclass(frozen=True)
class DiscoveryResult:
    """Everything the discrepancy workflow found (``as_dict`` is ``discovery.json``)."""

    base: Fit
    final: Fit
    steps: tuple[Step, ...]
    named_effects: tuple[str, ...]
    unexplained: tuple[dict[str, Any], ...]
    analysis_base: dict[str, Any] = field(repr=False)
    analysis_final: dict[str, Any] = field(repr=False)
    criterion: str = ""
    timing: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    memory: Optional[int] = DEFAULT_MEMORY

    def as_dict(self) -> dict[str, Any]:
        def tf(f: Fit, role: str) -> dict[str, Any]:
            d = f.test if role == "test" else f.train
            return {k: d[k] for k in ("theta_fit", "beta_fit", "theta_fits", "beta_fits") if k in d}

        def clean(a: Mapping[str, Any]) -> dict[str, Any]:
            return {k: v for k, v in a.items() if not k.startswith("_")}

        return {
            "base": {"test": tf(self.base, "test"), "train": tf(self.base, "train"), "params": self.base.params,
                     "cost": self.base.cost, "test_cost": self.base.test_cost, "bic": self.base.bic},
            "steps": [s.as_dict() for s in self.steps],
            "named_effects": list(self.named_effects),
            "unexplained": list(self.unexplained),
            "final_params": self.final.params,
            "final": {"test": tf(self.final, "test"), "train": tf(self.final, "train"),
                      "effects": list(self.final.effects), "replace_coupling": self.final.replace_coupling,
                      "cost": self.final.cost, "test_cost": self.final.test_cost, "bic": self.final.bic},
            "criterion": self.criterion,
            "analysis": {"base": clean(self.analysis_base), "final": clean(self.analysis_final)},
            "effect_library": {k: e.as_dict() for k, e in EFFECTS.items()},  # the registry's free-run view
            # the final model's effects registered at runtime, whole, so load_model can run it anywhere
            **({"registrations": regs} if (regs := _registry.runtime_registrations(self.final.effects)) else {}),
            "memory": self.memory, "seed": self.seed, "timing": self.timing,
        }



CRITERION = (f"keep an effect only if BIC on the training data improves by more than {BIC_MARGIN:g} "
             f"AND the held-out Eq. 13 cost drops by more than {100 * HELDOUT_MIN_DROP:g} %")



def _identify_base(train: Sequence[Experiment], config: Any, seed: int, memory: int | None,
                   progress: ProgressFn | None) -> NDArray[np.float64]:
    from ..identification import IdentificationConfig, identify

    if config is None:
        # the least-squares polish is this module's (fit_structure), the same for every structure compared
        # (no restarts either: a poor base fit is what a missing effect looks like, not a missed basin)
        config = IdentificationConfig(seed=seed, memory=memory, polish=False, restarts=0)
    elif isinstance(config, Mapping):
        config = IdentificationConfig.from_mapping({**dict(config), "seed": seed, "memory": memory})
    else:
        config = config.replace(seed=seed, memory=memory)

    def prog(stage: str, done: int, total: int, best: float) -> None:
        if progress is not None and (done == total or done % 20 == 0):
            progress(f"base identification: {stage} {done}/{total}, best cost {best:.4g}")

    res = identify(list(train), [], config, progress=prog)  # PaperStructure: the base model
    return np.asarray(res.x, dtype=np.float64)[:6]



def discover(
    train: Sequence[Experiment | str],
    test: Sequence[Experiment | str],
    *,
    max_effects: int = 3,
    seed: int = 0,
    memory: int | None = DEFAULT_MEMORY,
    transient: float = DEFAULT_TRANSIENT,
    w_theta: float = 1.0,
    w_beta: float = 3.0,
    candidates: Sequence[str] | None = None,
    n_refit: int = 4,
    max_nfev: int = 30,
    config: Any = None,
    base_x: ArrayLike | None = None,
    progress: ProgressFn | None = None,
) -> DiscoveryResult:
    """Run the discrepancy workflow (issue 5, steps 1-4) on training and held-out experiments.

    Parameters
    ----------
    train, test : sequence of Experiment or bag paths
        Identification and held-out data.
    max_effects : int
        At most this many effects are named.
    seed : int
        Seed of the base identification (FOGWO); everything after it is deterministic.
    memory : int or None
        GL memory length M.
    transient, w_theta, w_beta
        Cost settings (Eq. 13), as in identification.
    candidates : sequence of str, optional
        Effect identifiers to consider (default: the whole library).
    n_refit : int
        Candidates refitted per round (the best by the score test).
    max_nfev : int
        Budget of each local least-squares refit.
    config : IdentificationConfig or mapping, optional
        Settings of the base identification (optimizer, population, iterations, ...).
    base_x : array_like of 6, optional
        Skip the global base identification and start the base polish here.
    progress : callable, optional
        ``progress(message)``.

    Returns
    -------
    DiscoveryResult
    """
    if isinstance(max_effects, bool) or int(max_effects) != max_effects or max_effects < 0:
        raise InvalidInputError(f"max_effects must be an integer >= 0, got {max_effects!r}")
    t0 = time.perf_counter()
    say = progress or (lambda m: None)
    lp, cands = _FreeRunLoop.start(train, test, candidates, config, seed, memory, transient, w_theta, w_beta,
                                   max_nfev, say)
    if base_x is None and lp.est_x is not None:
        bx = lp.est_x
    elif base_x is None:
        say("identifying the base model (paper's six parameters)")
        bx = _identify_base(lp.tr_e, config, seed, memory, progress)
    else:
        bx = np.asarray(base_x, dtype=np.float64).ravel()[:6]
    t_base = time.perf_counter() - t0
    base = fit_structure(EffectStructure([]), lp.tr, bx, max_nfev=max_nfev * 3, test=lp.te)
    say(f"base model: held-out theta fit {base.test['theta_fit']:.2f} %, beta fit {base.test['beta_fit']:.2f} %")
    analysis = analyse_residuals(base, lp.tr_e, lp.te_e, memory=memory, transient=transient)
    analysis_base = analysis
    cur = base
    steps: list[Step] = []
    for rnd in range(int(max_effects)):
        remaining = [c for c in cands if c not in cur.effects]
        if not remaining:
            break
        cur, scores, fits = lp.refit_round(rnd, cur, remaining, n_refit)
        kept = lp.decide(cur, fits, scores, analysis, steps)
        if kept is None:
            break
        cur = kept
        analysis = analyse_residuals(cur, lp.tr_e, lp.te_e, memory=memory, transient=transient)
    final_analysis = analysis  # computed on ``cur`` (recomputed after every kept effect)
    unexplained = unexplained_structure(cur, final_analysis)
    named = tuple(s.effect for s in steps if s.kept)
    return DiscoveryResult(base, cur, tuple(steps), named, tuple(unexplained), analysis_base, final_analysis,
                           CRITERION, {"base_identification_s": t_base, "total_s": time.perf_counter() - t0},
                           int(seed), memory)



class _FreeRunLoop:
    """The data and settings of one :func:`discover` run, and its two steps per round.

    Holds the training and held-out experiments (their first-sample states re-estimated after a kept
    effect when they were estimated at all, ``est_x`` not None) and their packed :class:`_Data`.
    """

    def __init__(self, tr_e: list[Experiment], te_e: list[Experiment], est_x: Optional[NDArray[np.float64]],
                 raw: Optional[tuple[list[Experiment], list[Experiment]]], config: Any, seed: int,
                 memory: int | None, transient: float, w_theta: float, w_beta: float, max_nfev: int,
                 say: ProgressFn) -> None:
        self.memory, self.transient, self.w_theta, self.w_beta = memory, transient, w_theta, w_beta
        self.max_nfev, self.say, self.est_x = max_nfev, say, est_x
        self.raw, self.config, self.seed = raw, config, seed  # the records before their states were estimated
        self._set(tr_e, te_e)

    def _set(self, tr_e: list[Experiment], te_e: list[Experiment]) -> None:
        self.tr_e, self.te_e = tr_e, te_e
        self.tr = _Data.pack(tr_e, self.memory, self.transient, self.w_theta, self.w_beta)
        self.te = _Data.pack(te_e, self.memory, self.transient, self.w_theta, self.w_beta)

    @classmethod
    def start(cls, train: Sequence[Any], test: Sequence[Any], candidates: Sequence[str] | None, config: Any,
              seed: int, memory: int | None, transient: float, w_theta: float, w_beta: float, max_nfev: int,
              say: ProgressFn) -> tuple["_FreeRunLoop", list[str]]:
        """Read and check the experiments and the candidates; estimate first samples where needed."""
        tr_e, te_e = _exps(train, "train"), _exps(test, "test")
        cands = list(candidates) if candidates is not None else _registry.candidates("free-run")
        for c in cands:
            kernel_effect(c)  # unknown, or registered without a term in the compiled kernel: refused here
        tr_e = [rest_anchored(e) for e in tr_e]  # type: ignore[misc]  # at rest: the lead-in's mean state
        te_e = [rest_anchored(e) for e in te_e]  # type: ignore[misc]
        check_excitation(tr_e)  # refuses data that cannot determine even the base model
        est_x = raw = None
        if needs_estimate(tr_e + te_e):
            # a record that does not start at rest: its first-sample state is estimated once, with the
            # base model, and every structure compared afterwards starts from the same estimate (else
            # the candidate terms soak up the initial-state error and get named)
            say("estimating the first-sample states (records that do not start at rest)")
            raw = (tr_e, te_e)
            tr_e, te_e, est_x = _estimate_first_samples(tr_e, te_e, config, seed, memory, transient, w_theta, w_beta)
        return cls(tr_e, te_e, est_x, raw, config, seed, memory, transient, w_theta, w_beta, max_nfev, say), cands

    def refit_round(self, rnd: int, cur: Fit, remaining: Sequence[str], n_refit: int
                    ) -> tuple[Fit, dict[str, float], list[tuple[Fit, Effect, str]]]:
        """Score every remaining candidate, refit the ``n_refit`` best; fits sorted by BIC (best first)."""
        tr, te, max_nfev, say = self.tr, self.te, self.max_nfev, self.say
        # null refit: the current structure alone gets the same extra iterations a candidate gets, so
        # progress of the local fit along the servo's alpha-a-b ridge is never credited to an effect
        null = fit_structure(cur.structure, tr, cur.x, max_nfev=max_nfev * 2, test=te)
        if null.cost < cur.cost:
            cur = null
        scores = score_candidates(tr, cur, remaining)
        top = sorted(remaining, key=lambda c: -scores[c])[:max(int(n_refit), 1)]
        say(f"round {rnd + 1}: score test ranks " + ", ".join(f"{c} ({scores[c]:.3g})" for c in top))
        fits: list[tuple[Fit, Effect, str]] = []
        for c in top:
            e = get_effect(c)
            f = _refit(cur, e, tr, te, False, max_nfev)
            variant = "beside k*omega*cos(beta)" if c == "arm_acceleration_coupling" else ""
            if c == "arm_acceleration_coupling" and not cur.replace_coupling:
                fr = _refit(cur, e, tr, te, True, max_nfev)
                if fr.bic < f.bic:
                    f, variant = fr, "replacing k*omega*cos(beta)"
            fits.append((f, e, variant))
            say(f"  refit +{c}{' (' + variant + ')' if variant else ''}: dBIC {f.bic - cur.bic:.1f}, "
                f"held-out cost {cur.test_cost:.4g} -> {f.test_cost:.4g}")
        fits.sort(key=lambda t: t[0].bic)
        return cur, scores, fits

    def decide(self, cur: Fit, fits: Sequence[tuple[Fit, Effect, str]], scores: Mapping[str, float],
               analysis: Mapping[str, Any], steps: list[Step]) -> Optional[Fit]:
        """Apply the keep rule to the two BIC-best refits (appending a :class:`Step` for each one looked
        at); the polished model with the kept effect, or None if none is kept."""
        for f, e, variant in fits[:2]:
            dbic = f.bic - cur.bic
            drop = _rel_drop(cur.test_cost, f.test_cost)
            kept = bool(dbic < -BIC_MARGIN and drop > HELDOUT_MIN_DROP)
            ev = _evidence(e, scores[e.identifier], analysis)
            ev.update({"delta_bic": dbic, "heldout_cost_drop": drop, "train_cost_before": cur.cost,
                       "train_cost_after": f.cost})
            added = {e.param: f.params[e.param]}
            if variant.startswith("replacing"):
                added["k"] = 0.0
            steps.append(Step(e.identifier, variant, ev, float(-dbic), added,
                              {"theta_fit": cur.test["theta_fit"], "beta_fit": cur.test["beta_fit"]},
                              {"theta_fit": f.test["theta_fit"], "beta_fit": f.test["beta_fit"]}, kept, f))
            self.say(f"  {'KEPT' if kept else 'rejected'} {e.identifier}: dBIC {dbic:.1f}, held-out cost drop "
                     f"{100 * drop:.2f} %")
            if kept:
                return self.polish_kept(f, e)
            if dbic >= -BIC_MARGIN:
                break
        return None

    def polish_kept(self, f: Fit, e: Effect) -> Fit:
        """The kept model polished to convergence before the next round compares against it."""
        f2 = fit_structure(f.structure, self.tr, f.x, max_nfev=self.max_nfev * 4, test=self.te)
        cur = f2 if f2.cost < f.cost else f
        # first-sample states fitted again under the model that now has it, alternating with
        # its parameters until the cost settles (each refit starts at cur.x on the new states:
        # never worse there, and every figure on the same states)
        for _ in range(RESTATE_ROUNDS if self.est_x is not None else 0):
            args = (self.memory, self.transient, self.w_theta, self.w_beta)
            self._set(_restate(cur.structure, cur.x, self.tr_e, *args),
                      _restate(cur.structure, cur.x, self.te_e, *args))
            before = cur.cost
            cur = fit_structure(cur.structure, self.tr, cur.x, max_nfev=self.max_nfev * 2, test=self.te)
            if cur.cost > 0.99 * before:
                break
        if self.est_x is not None:
            assert self.raw is not None
            self.say(f"  identifying the model with {e.identifier} afresh (first-sample states estimated)")
            cur, self.tr_e, self.te_e, self.tr, self.te = _reidentify(
                cur, self.tr_e, self.te_e, self.tr, self.te, self.raw, self.config, self.seed, self.memory,
                self.transient, self.w_theta, self.w_beta, self.max_nfev)
        return cur
