"""The discrepancy loop under multiple shooting per subsystem (:func:`discover_shooting`) and its
result (:class:`ShootingDiscoveryResult`, ``as_dict`` is ``discovery.json``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from .. import registry as _registry
from ..effects import EFFECTS, get_effect
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..metrics import DEFAULT_TRANSIENT, transient_samples
from ..registry import SHOOTING_EFFECTS, SHOOTING_ONLY_EFFECTS
from .closed_loop import closed_loop_heldout
from .inputs import ProgressFn, _exps
from .keep_rule import BIC_MARGIN, HELDOUT_MIN_DROP, _rel_drop
from .residuals import _quant_step
from .shooting_data import _ShootData, _check_shooting_term, shooting_bounds
from .shooting_fit import ShootingFit, _shoot_base, _shoot_refit


#: Default third keep condition of the multiple-shooting loop (held-out fit points of the subsystem).
SHOOTING_MIN_FIT_GAIN = 0.05



@dataclass(frozen=True)
class ShootingStep:
    """One candidate considered under multiple shooting (kept or not)."""

    effect: str
    subsystem: str
    variant: str
    evidence: dict[str, Any]
    score: float
    added_params: dict[str, float]
    test_before: dict[str, float]
    test_after: dict[str, float]
    kept: bool
    closed_loop_after: Optional[dict[str, Any]] = None

    def as_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "subsystem": self.subsystem, "variant": self.variant,
                "evidence": self.evidence, "score": self.score, "added_params": self.added_params,
                "test_before": self.test_before, "test_after": self.test_after, "kept": self.kept,
                "closed_loop_after": self.closed_loop_after}



SHOOTING_CRITERION = (f"per round every library effect the subsystems can host is refitted under multiple "
                      f"shooting; candidates are ranked by Delta BIC of their subsystem on the training windows "
                      f"(the joint BIC of two independent Gaussian regressions is the sum of theirs); keep an "
                      f"effect only if its BIC improves by more than {BIC_MARGIN:g} AND its subsystem's held-out "
                      f"multiple-shooting cost drops by more than {100 * HELDOUT_MIN_DROP:g} %")



@dataclass(frozen=True)
class ShootingDiscoveryResult:
    """What the multiple-shooting discrepancy loop found (``as_dict`` is ``discovery.json``)."""

    base: dict[str, ShootingFit]
    final: dict[str, ShootingFit]
    steps: tuple[ShootingStep, ...]
    named_effects: tuple[str, ...]
    unexplained: tuple[dict[str, Any], ...]
    protocol: dict[str, Any]
    criterion: str = SHOOTING_CRITERION
    timing: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    closed_loop: Optional[dict[str, Any]] = None

    @staticmethod
    def _tf(fits: Mapping[str, ShootingFit], role: str) -> dict[str, Any]:
        s, p = fits["servo"], fits["pendulum"]
        ds, dp = (s.test, p.test) if role == "test" else (s.train, p.train)
        return {"theta_fit": ds.get("fit"), "beta_fit": dp.get("fit"),
                "theta_fits": ds.get("fits"), "beta_fits": dp.get("fits"),
                "baseline": {"theta_fit": ds.get("baseline_fit"), "beta_fit": dp.get("baseline_fit")}}

    def as_dict(self) -> dict[str, Any]:
        def sub(f: ShootingFit) -> dict[str, Any]:
            return {"effects": list(f.effects), "replace_coupling": f.replace_coupling, "params": f.params,
                    "cost": f.cost, "test_cost": f.test_cost, "bic": f.bic, "warnings": list(f.warnings)}

        fp: dict[str, float] = {}
        for k in ("servo", "pendulum"):
            fp.update(self.final[k].params)
        bp: dict[str, float] = {}
        for k in ("servo", "pendulum"):
            bp.update(self.base[k].params)
        return {
            "protocol": self.protocol,
            "base": {"test": self._tf(self.base, "test"), "train": self._tf(self.base, "train"), "params": bp,
                     "subsystems": {k: sub(v) for k, v in self.base.items()}},
            "steps": [s.as_dict() for s in self.steps],
            "named_effects": list(self.named_effects),
            "unexplained": list(self.unexplained),
            "final_params": fp,
            "final": {"test": self._tf(self.final, "test"), "train": self._tf(self.final, "train"),
                      "effects": [e for k in ("pendulum", "servo") for e in self.final[k].effects],
                      "replace_coupling": self.final["pendulum"].replace_coupling,
                      "subsystems": {k: sub(v) for k, v in self.final.items()}},
            "criterion": self.criterion,
            "effect_library": shooting_library(),
            "seed": self.seed, "timing": self.timing,
            "closed_loop": self.closed_loop,
        }



def shooting_library() -> dict[str, dict[str, Any]]:
    """``discovery.json``'s ``effect_library`` under multiple shooting: every candidate's registration,
    in candidate order (the free-run library's entry where it holds the effect)."""
    return {k: (EFFECTS[k].as_dict() if k in EFFECTS else dict(SHOOTING_ONLY_EFFECTS[k]))
            for m in SHOOTING_EFFECTS.values() for k in m}



def discover_shooting(
    train: Sequence[Experiment | str],
    test: Sequence[Experiment | str],
    *,
    max_effects: int = 3,
    horizon: int = 50,
    servo_horizon: int = 100,
    smoothing: Any = None,
    start_time: float = DEFAULT_TRANSIENT,
    bounds: Mapping[str, Sequence[float]] | None = None,
    candidates: Sequence[str] | None = None,
    max_nfev: int = 100,
    min_fit_gain: float = SHOOTING_MIN_FIT_GAIN,
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> ShootingDiscoveryResult:
    """The discrepancy loop under multiple shooting per subsystem (for closed-loop data).

    Base: the paper's pendulum (``gl, d, k``, coupling ``k omega cos(beta)`` with the measured arm rate)
    under pendulum multiple shooting with horizon ``horizon``, and the paper's servo at ``alpha = 1``
    (``a, b``) under servo multiple shooting with horizon ``servo_horizon``; signals, windows and start
    states those of :class:`furuta_model.protocols.ShootingPendulum` / ``ShootingServo``. Each round
    refits every remaining candidate of :data:`SHOOTING_EFFECTS` (``arm_acceleration_coupling`` both
    beside and replacing ``k omega cos(beta)``, the lower BIC wins) and keeps the best by the rule of
    :data:`SHOOTING_CRITERION` (the same thresholds as :func:`discover`).

    Parameters
    ----------
    train, test : sequence of Experiment or bag paths
    max_effects : int
        At most this many effects are named (over both subsystems).
    horizon, servo_horizon : int
        Pendulum and servo shooting horizons, samples.
    smoothing : protocols.Smoothing or mapping, optional
        Cut-offs of the smoothed drive signals and start states (default ``Smoothing()``: 12 / 30 Hz).
    start_time : float
        First counted sample, s.
    bounds : mapping, optional
        Overrides of :func:`shooting_bounds`.
    candidates : sequence of str, optional
        Effect identifiers to consider (default every one in :data:`SHOOTING_EFFECTS`).
    max_nfev : int
        Least-squares budget of each fit.
    min_fit_gain : float
        Third condition (fit points, default :data:`SHOOTING_MIN_FIT_GAIN` = 0.05; 0 gives the
        free-run loop's rule): the subsystem's held-out fit must also rise by more than this. Under
        multiple shooting the error floor is the smoothing of the start states and drive signals, so a
        2 % drop of a tiny cost can be a physically negligible term: on noise-free planted data the
        false names fall from 3 of 8 sets to 1 of 8 with 0.05 (docs/discrepancy.md).
    seed : int
        Recorded only: the loop is deterministic.
    progress : callable, optional

    Returns
    -------
    ShootingDiscoveryResult
        ``test`` fits are means over the held-out experiments (%), each beside the constant-velocity
        baseline on the same windows.
    """
    _check_loop_args(max_effects, min_fit_gain)
    t0 = time.perf_counter()
    say = progress or (lambda m: None)
    tr_e, te_e = _exps(train, "train"), _exps(test, "test")
    hosted, skipped = _shooting_candidates(candidates)
    bnd = shooting_bounds(bounds)
    lp = _ShootLoop(tr_e, te_e, {"pendulum": horizon, "servo": servo_horizon}, smoothing, start_time, bnd,
                    max_nfev, min_fit_gain, say)
    base, cl_base = lp.base()
    cur, steps = lp.run(base, hosted, int(max_effects))
    unexplained = _shooting_unexplained(lp.ted, cur, start_time)
    named = tuple(st.effect for st in steps if st.kept)
    crit = SHOOTING_CRITERION + (f" AND its subsystem's held-out fit rises by more than {min_fit_gain:g} points"
                                 if min_fit_gain > 0 else "")
    proto = _shooting_protocol(lp, min_fit_gain, horizon, servo_horizon, start_time, hosted, skipped)
    return ShootingDiscoveryResult(base, cur, tuple(steps), named, tuple(unexplained), proto, crit,
                                   {"total_s": time.perf_counter() - t0}, int(seed),
                                   _shooting_closed_loop(cl_base, steps, start_time))



def _check_loop_args(max_effects: Any, min_fit_gain: Any) -> None:
    """Refuse a ``max_effects`` that is not an integer >= 0 and a ``min_fit_gain`` below 0."""
    if isinstance(max_effects, bool) or int(max_effects) != max_effects or max_effects < 0:
        raise InvalidInputError(f"max_effects must be an integer >= 0, got {max_effects!r}")
    if not (isinstance(min_fit_gain, (int, float)) and math.isfinite(min_fit_gain) and min_fit_gain >= 0):
        raise InvalidInputError(f"min_fit_gain must be >= 0 fit points, got {min_fit_gain!r}")



def _shooting_protocol(lp: "_ShootLoop", min_fit_gain: float, horizon: int, servo_horizon: int, start_time: float,
                       hosted: Sequence[str], skipped: Sequence[str]) -> dict[str, Any]:
    """``discovery.json``'s ``protocol``: the loop's settings, windows and candidates."""
    return {"name": "multiple-shooting", "min_fit_gain": float(min_fit_gain), "pendulum_horizon": int(horizon),
            "servo_horizon": int(servo_horizon), "start_time": float(start_time),
            # the smoothing the loop applied (its protocols': a config's pendulum_cutoff is not used here)
            "smoothing": dict(vars(lp.trd["pendulum"].protocol.smoothing)), "servo_alpha": 1.0,
            "bounds": {k: list(v) for k, v in lp.bnd.items()}, "candidates": hosted,
            "not_hostable_under_multiple_shooting": skipped, **_SHOOT_PROTOCOL_TEXT}



_SHOOT_PROTOCOL_TEXT = {
    "baseline": "constant velocity from the same window start state: x[s] + (k - s) Ts xdot[s]",
    "initial_state": "every window from the smoothed measurement (as protocols.ShootingPendulum/Servo)"}



def _shooting_closed_loop(cl_base: Optional[dict[str, Any]], steps: Sequence[ShootingStep],
                          start_time: float) -> Optional[dict[str, Any]]:
    """``discovery.json``'s ``closed_loop``: the base's and the final model's held-out closed-loop figures."""
    if cl_base is None:
        return None
    kept_steps = [st for st in steps if st.kept]
    return {"base": cl_base, "final": kept_steps[-1].closed_loop_after if kept_steps else cl_base,
            "protocol": "closed loop: the final servo and pendulum parameters together in "
                        "protocols.ClosedLoop, each held-out run simulated with its own controller from "
                        f"{start_time:g} s (chosen by nothing: reported only)"}



def _shooting_candidates(candidates: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """The candidates the shooting loop hosts and those it skips; unknown ones (and registered ones the
    shooting simulation has no term for) refused."""
    known = {e for m in SHOOTING_EFFECTS.values() for e in m}
    cands = _registry.candidates("multiple-shooting") if candidates is None else list(candidates)
    for c in cands:
        if c not in SHOOTING_ONLY_EFFECTS:
            get_effect(c)
        if c in known:
            _check_shooting_term(c)  # registered without a term in the shooting simulation: refused here
    return [c for c in cands if c in known], [c for c in cands if c not in known]



class _ShootLoop:
    """The windows, bounds and settings of one :func:`discover_shooting` run, and its steps per round."""

    def __init__(self, tr_e: Sequence[Experiment], te_e: Sequence[Experiment], horizons: Mapping[str, int],
                 smoothing: Any, start_time: float, bounds: Mapping[str, tuple[float, float]], max_nfev: int,
                 min_fit_gain: float, say: ProgressFn) -> None:
        self.trd = {s: _ShootData(tr_e, s, h, smoothing, start_time) for s, h in horizons.items()}
        self.ted = {s: _ShootData(te_e, s, h, smoothing, start_time) for s, h in horizons.items()}
        self.known = {e: s for s, m in SHOOTING_EFFECTS.items() for e in m}
        self.te_e, self.start_time, self.bnd = te_e, start_time, bounds
        self.max_nfev, self.min_fit_gain, self.say = max_nfev, min_fit_gain, say
        self.closed_loop = False  # closed-loop figures after each step (when the base had them)
        # a refit depends only on its subsystem's current fit and the candidate: refits of the subsystem that
        # did not change in the last round are reused (the loop is deterministic, the figures are the same)
        self._memo: dict[tuple[str, str, bool], tuple[ShootingFit, ShootingFit]] = {}

    def base(self) -> tuple[dict[str, ShootingFit], Optional[dict[str, Any]]]:
        """The paper's subsystems fitted (:func:`_shoot_base`) and their held-out closed-loop figures
        (None when the held-out runs have no controller); reported through ``say``."""
        base = {s: _shoot_base(s, self.trd[s], self.ted[s], self.bnd, self.max_nfev) for s in self.trd}
        self.say(f"base (paper's structure, multiple shooting): held-out theta {base['servo'].test['fit']:.2f} % "
                 f"(baseline {base['servo'].test['baseline_fit']:.2f} %), beta {base['pendulum'].test['fit']:.2f} % "
                 f"(baseline {base['pendulum'].test['baseline_fit']:.2f} %)")
        cl_base = self.cl_fig(base)
        self.closed_loop = cl_base is not None
        if cl_base is not None:
            self.say(f"base, closed loop on the held-out runs (each with its own controller): theta "
                     f"{_pct(cl_base['theta_fit'])}, beta {_pct(cl_base['beta_fit'])}")
        return base, cl_base

    def run(self, base: Mapping[str, ShootingFit], hosted: Sequence[str], max_effects: int
            ) -> tuple[dict[str, ShootingFit], list[ShootingStep]]:
        """Up to ``max_effects`` rounds from ``base``: the final fits and every step looked at."""
        cur = dict(base)
        steps: list[ShootingStep] = []
        for rnd in range(max_effects):
            fits = self.refit_round(rnd, cur, hosted)
            if not fits:
                break
            after = self.decide(cur, fits, steps)
            if after is None:
                break
            cur = after
        return cur, steps

    def cl_fig(self, f: Mapping[str, ShootingFit]) -> Optional[dict[str, Any]]:
        return closed_loop_heldout({**f["servo"].params, **f["pendulum"].params}, self.te_e,
                                   start_time=self.start_time, smoothing=self.trd["pendulum"].smoothing)

    @staticmethod
    def fig(f: Mapping[str, ShootingFit]) -> dict[str, float]:
        return {"theta_fit": f["servo"].test["fit"], "beta_fit": f["pendulum"].test["fit"],
                "theta_baseline": f["servo"].test["baseline_fit"], "beta_baseline": f["pendulum"].test["baseline_fit"]}

    def refit(self, cur: Mapping[str, ShootingFit], s: str, c: str, replace: bool) -> ShootingFit:
        hit = self._memo.get((s, c, replace))
        if hit is not None and hit[0] is cur[s]:
            return hit[1]
        f = _shoot_refit(cur[s], c, self.trd[s], self.ted[s], self.bnd, replace, self.max_nfev)
        self._memo[(s, c, replace)] = (cur[s], f)
        return f

    def refit_round(self, rnd: int, cur: Mapping[str, ShootingFit], hosted: Sequence[str]
                    ) -> list[tuple[ShootingFit, str, str]]:
        """Refit every candidate not yet in its subsystem; sorted by its subsystem's Delta BIC."""
        fits: list[tuple[ShootingFit, str, str]] = []
        for c in hosted:
            s = self.known[c]
            if c in cur[s].effects:
                continue
            f = self.refit(cur, s, c, False)
            variant = ""
            if c == "arm_acceleration_coupling" and not cur[s].replace_coupling:
                variant = "beside k*omega*cos(beta)"
                fr = self.refit(cur, s, c, True)
                if fr.bic < f.bic:
                    f, variant = fr, "replacing k*omega*cos(beta)"
            fits.append((f, c, variant))
            self.say(f"round {rnd + 1}: refit +{c}{' (' + variant + ')' if variant else ''}: "
                     f"dBIC {f.bic - cur[s].bic:.1f}, held-out cost {cur[s].test_cost:.4g} -> {f.test_cost:.4g}")
        fits.sort(key=lambda t: t[0].bic - cur[t[0].subsystem].bic)
        return fits

    def decide(self, cur: Mapping[str, ShootingFit], fits: Sequence[tuple[ShootingFit, str, str]],
               steps: list[ShootingStep]) -> Optional[dict[str, ShootingFit]]:
        """Apply the keep rule to the two best refits (a :class:`ShootingStep` each one looked at); the
        subsystems' fits with the kept effect, or None if none is kept."""
        for f, c, variant in fits[:2]:
            s = f.subsystem
            dbic = f.bic - cur[s].bic
            drop = _rel_drop(cur[s].test_cost, f.test_cost)
            gain = float(f.test["fit"] - cur[s].test["fit"])
            kept = bool(dbic < -BIC_MARGIN and drop > HELDOUT_MIN_DROP
                        and (self.min_fit_gain == 0 or gain > self.min_fit_gain))
            pname = SHOOTING_EFFECTS[s][c]
            added = {pname: f.params[pname]}
            if variant.startswith("replacing"):
                added["k"] = 0.0
            after = dict(cur)
            after[s] = f
            ev = {"subsystem": s, "delta_bic": dbic, "heldout_cost_drop": drop, "heldout_fit_gain": gain,
                  "train_cost_before": cur[s].cost,
                  "train_cost_after": f.cost, "test_cost_before": cur[s].test_cost, "test_cost_after": f.test_cost,
                  "train_fit_before": cur[s].train["fit"], "train_fit_after": f.train["fit"],
                  "n_train_residuals": self.trd[s].n_res, "params_after": f.params, "bound_warnings": list(f.warnings),
                  "ranking": [{"effect": cc, "subsystem": ff.subsystem, "variant": vv,
                               "delta_bic": ff.bic - cur[ff.subsystem].bic} for ff, cc, vv in fits]}
            cla = self.cl_fig(after) if self.closed_loop else None
            steps.append(ShootingStep(c, s, variant, ev, float(-dbic), added, self.fig(cur), self.fig(after), kept,
                                      cla))
            self.say(f"  {'KEPT' if kept else 'rejected'} {c} ({s}): dBIC {dbic:.1f}, held-out cost drop "
                     f"{100 * drop:.2f} %"
                     + (f"; closed loop theta {_pct(cla['theta_fit'])}, beta {_pct(cla['beta_fit'])}" if cla else ""))
            if kept:
                return after
            if dbic >= -BIC_MARGIN:
                break
        return None



def _shooting_unexplained(ted: Mapping[str, _ShootData], cur: Mapping[str, ShootingFit],
                          start_time: float) -> list[dict[str, Any]]:
    """Channels whose held-out multiple-shooting residual stays above three quantisation standard
    deviations after the last kept effect."""
    unexplained = []
    for s, ch in (("servo", "servo (theta)"), ("pendulum", "pendulum (beta)")):
        d = ted[s]
        res = [y - m for y, m in zip(d.series(cur[s].params), (dd["y"] for dd in d.sig))]
        k0 = transient_samples(d.ts, start_time)
        rms = float(np.sqrt(np.mean(np.concatenate([r[k0:] for r in res]) ** 2)))
        q = min(_quant_step(dd["y"]) for dd in d.sig)
        floor = 3.0 * q / math.sqrt(12.0)
        if rms > floor:
            unexplained.append({"channel": ch, "rms": rms, "noise_floor": floor, "fit": cur[s].test["fit"],
                                "evidence": (f"held-out multiple-shooting residual RMS {rms:.3g} rad is above three "
                                             f"quantisation standard deviations ({floor:.3g} rad, encoder step "
                                             f"{q:.3g} rad) after the last kept effect")})
    return unexplained



def _pct(v: Optional[float]) -> str:
    return "diverged" if v is None else f"{v:.2f} %"
