"""The starts :func:`identify` runs: the JIT warm-up, the curriculum's first start on the gentlest
records, the main starts and the safety-net starts.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from ..experiment import Experiment
from ..structure import ModelStructure, PreparedData, batch_outputs
from .config import IdentificationConfig, ProgressFn
from .objective import Objective
from .prepare import _Setup, _executor, _reference_cost
from .starts import _StartOut, _run_start, _staged_polish, _start_job


def _weighted_fit(j: float, j_ref: float) -> float:
    """``100 (1 - sqrt(J / J_ref))``, the Eq. 13-weighted analogue of the fit in %."""
    if not np.isfinite(j) or j_ref <= 0:
        return float("-inf")
    return 100.0 * (1.0 - math.sqrt(j / j_ref))



def _warm_up(s: _Setup) -> float:
    """Compile the kernels (JIT) outside the timed optimisation; the seconds it took."""
    t0 = time.perf_counter()
    mid = s.bounds.mean(axis=1)
    warm = s.data.subset([0])
    s.struct.cost(mid[None, :], warm)
    batch_outputs(s.struct, mid[None, :], warm)
    return time.perf_counter() - t0



def _curriculum_start(s: _Setup, seed: int, progress: ProgressFn | None
                      ) -> tuple[Optional[NDArray[np.float64]], Optional[dict[str, Any]], Optional[_StartOut]]:
    """With ``config.curriculum``: identify the gentlest records first; the full search starts from
    there. Returns (the start vector, the curriculum record, the stage's start), all None without."""
    config, data, train_e = s.config, s.data, s.train_e
    if not (config.curriculum and data.n_experiments > 1):
        return None, None, None
    gentle, maxb = _gentlest(train_e, config.curriculum_gentle)
    gobj = Objective(s.struct, data.subset(gentle), **s.kw)  # type: ignore[arg-type]
    st1 = _run_start(gobj, config, seed, 1, progress, "curriculum (gentle)")
    v1 = st1.pol.x if st1.pol is not None else st1.opt.x
    p1, x01 = gobj.split(v1)
    X0full = data.X0.copy()
    if x01 is not None:
        X0full[gentle] = x01[0]
    x_init = s.obj.join(p1[0], X0full)
    info = {"gentle": [train_e[i].name for i in gentle], "max_abs_beta": maxb.tolist(),
            "stage1_params": s.base.to_dict(p1[0]), "stage1_cost": float(
                st1.pol.fun if st1.pol is not None else st1.opt.fun)}
    return x_init, info, st1



def _main_starts(s: _Setup, seeds: Sequence[int], x_init: Optional[NDArray[np.float64]],
                 progress: ProgressFn | None) -> tuple[list[_StartOut], float, float]:
    """Run one start per seed: (the starts, search and polish seconds not in the starts' own times).

    Processes (or a dask cluster) run independent starts. A single run is not split across
    processes: its batched evaluation is already parallel in the compiled kernels, and shipping the
    data to other processes every generation costs more than it saves."""
    config, obj, pobj, hu = s.config, s.obj, s.pobj, s.history_unknown
    t_opt = t_pol = 0.0
    use_pool = config.starts > 1 and (config.workers > 1 or bool(config.scheduler))
    executor, close = _executor(config) if use_pool else (None, lambda: None)
    try:
        if config.starts == 1:
            outs = [_run_start(obj, config, seeds[0], 1, progress, "optimise", x_init, pobj, hu)]
        elif executor is not None:
            jobs = [(obj, config, q, x_init, pobj, hu) for q in seeds]
            t_s = time.perf_counter()
            outs = []
            for i, o in enumerate(executor.map(_start_job, jobs)):
                outs.append(o)
                if progress is not None:
                    progress("starts", i + 1, len(seeds), float(o.pol.fun if o.pol else o.opt.fun))
            wall = time.perf_counter() - t_s
            # wall time of the parallel starts: split it between search and polish by their sums
            so, sp = sum(o.t_opt for o in outs), sum(o.t_pol for o in outs)
            frac = so / max(so + sp, 1e-12)
            outs = [dataclasses.replace(o, t_opt=0.0, t_pol=0.0) for o in outs]
            t_opt += wall * frac
            t_pol += wall * (1 - frac)
        else:
            outs = [_run_start(obj, config, q, 1, progress, f"start {i + 1}/{len(seeds)}", x_init, pobj, hu)
                    for i, q in enumerate(seeds)]
    finally:
        close()
    return outs, t_opt, t_pol



def _final_fun(o: _StartOut) -> float:
    """A start's final cost: the polish's when it ran, else the search's."""
    return float(o.pol.fun) if o.pol is not None else float(o.opt.fun)



def _further_starts(s: _Setup, outs: list[_StartOut], progress: ProgressFn | None) -> None:
    """Append the safety-net starts to ``outs``: restarts after a poor fit, a search from estimated
    states when the measured ones misled it, the gentle records first on records that may start
    mid-motion."""
    config, seed, obj, pobj, data = s.config, s.seed, s.obj, s.pobj, s.data
    # Safety net: a start whose weighted training fit is poor (the swarm missed the basin) is
    # followed by fresh starts, up to config.restarts of them.
    j_ref = _reference_cost(data)
    n_restarts = 0
    while (config.optimizer != "none" and config.restarts > n_restarts and  # no search: a restart repeats it
           _weighted_fit(min(_final_fun(o) for o in outs), j_ref) < config.restart_below_fit):
        n_restarts += 1
        rs = int(np.random.SeedSequence([seed, 7919, n_restarts]).generate_state(1)[0])
        outs.append(_run_start(obj, config, rs, 1, progress, f"restart {n_restarts}", None, pobj,
                               s.history_unknown))
    # A record that starts mid-motion misleads a search run on its measured first samples (their
    # unknown history shifts the equivalent initial state far outside the noise). Search once more
    # from the states the first polish estimated, then polish again; keep the better. Only when the
    # estimated states cut the cost more than 3-fold below the measured ones', i.e. the search was misled.
    if pobj is not None:
        b1 = min(outs, key=_final_fun)
        misled = b1.pol is not None and np.isfinite(_final_fun(b1)) and b1.pol.fun_measured_x0 > 3.0 * b1.pol.fun
        if misled:
            _, X0e = pobj.split(b1.pol.x)  # type: ignore[union-attr]
            obj2 = Objective(s.struct, dataclasses.replace(data, X0=np.ascontiguousarray(X0e[0])), **s.kw)  # type: ignore[arg-type]
            rs = int(np.random.SeedSequence([seed, 7907]).generate_state(1)[0])
            outs.append(_run_start(obj2, config, rs, 1, progress, "optimise (estimated x0)", None, pobj))
    if s.history_unknown and config.polish and data.n_experiments > 1:
        g_out = _gentle_first(s.struct, data, s.train_e, config, seed, s.kw, s.x0_free, obj, pobj,  # type: ignore[arg-type]
                              progress)
        if g_out is not None:
            outs.append(g_out)



def _gentlest(exps: Sequence[Experiment], n: int | None = None) -> tuple[list[int], NDArray[np.float64]]:
    """Indices of the ``n`` records with the smallest largest |beta| (default: half, rounded up), and
    every record's largest |beta|."""
    maxb = np.array([float(np.max(np.abs(e.beta))) for e in exps])
    n_g = min(max(n or int(math.ceil(len(exps) / 2)), 1), len(exps))
    return [int(i) for i in np.argsort(maxb, kind="stable")[:n_g]], maxb



def _gentle_first(struct: ModelStructure, data: PreparedData, train_e: Sequence[Experiment],
                  config: IdentificationConfig, seed: int, kw: Mapping[str, Any], x0_free: Sequence[str],
                  obj: Objective, pobj: Objective, progress: ProgressFn | None) -> _StartOut | None:
    """One more start for records that may begin mid-motion: the gentlest half alone, then all from there.

    A swing-up cut mid-motion misleads the search most (its pendulum's path hangs on the unknown
    history); the gentle records, identified alone with their states estimated, give parameters near
    the truth, and a states-first polish of every record from them keeps them there. Random truths cut
    0.7-2 s into the run: the three of 20 the main start missed (costs 3-80000x the floor) were all
    within the targets this way. ``opt`` of the returned start is the gentle subset's search.
    """
    gentle, _ = _gentlest(train_e)
    sub = data.subset(gentle)
    gobj = Objective(struct, sub, **kw)  # type: ignore[arg-type]
    gpobj = Objective(struct, sub, **{**kw, "x0_free": tuple(x0_free)})  # type: ignore[arg-type]
    rs = int(np.random.SeedSequence([seed, 7901]).generate_state(1)[0])
    st = _run_start(gobj, config, rs, 1, progress, "gentle records first", None, gpobj, True)
    if st.pol is None or not np.isfinite(st.pol.fun):
        return None
    p_g = gpobj.split(st.pol.x)[0][0]
    t0 = time.perf_counter()
    obj.nsets = pobj.nsets = 0
    pol = _staged_polish(obj, pobj, obj.join(p_g), config.polish_max_nfev, states_first=True)
    return _StartOut(rs, st.opt, pol, st.nsets + pol.evaluations, st.t_opt, st.t_pol + time.perf_counter() - t0,
                     "gentle records first")
