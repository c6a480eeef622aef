"""One start of the pipeline (global search, then the staged polish), top-level so process
pools and dask can run it.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..optimize import OptimizeResult
from .config import IdentificationConfig, ProgressFn, STATE_NAMES
from .objective import Objective
from .polish import polish
from .results import PolishResult
from .search import _search

#: Leading windows (s) the first-sample states alone are fitted on before the whole records, when the
#: rates are among them (a record that may start mid-motion); see :func:`_staged_polish`.
STATE_HORIZONS: tuple[float, ...] = (0.5, 1.5, 5.0)


@dataclass(frozen=True)
class _StartOut:
    seed: int
    opt: OptimizeResult
    pol: Optional[PolishResult]
    nsets: int
    t_opt: float
    t_pol: float
    stage: str = "optimise"



def _run_start(objective: Objective, config: IdentificationConfig, seed: int, workers: Any = 1,
               progress: ProgressFn | None = None, stage: str = "optimise",
               x_init: ArrayLike | None = None, polish_objective: Objective | None = None,
               states_first: bool = False) -> _StartOut:
    """Search with ``objective``, then polish (with ``polish_objective``'s nuisances where given;
    ``states_first``: the staged polish in both orders, the better kept, see :func:`_staged_polish`)."""
    objective.nsets = 0
    t0 = time.perf_counter()
    opt = _search(objective, config, seed, workers=workers, progress=progress, stage=stage, x_init=x_init)
    t1 = time.perf_counter()
    n_opt = max(objective.nsets, int(opt.nfev))  # with process workers the count lives in the children
    objective.nsets = 0
    pol = None
    if config.polish and np.isfinite(opt.fun):
        if progress is not None:
            progress("polish", 0, 1, float(opt.fun))
        if polish_objective is None:
            pol = polish(objective, opt.x, max_nfev=config.polish_max_nfev)
        else:
            pol = _staged_polish(objective, polish_objective, opt.x, config.polish_max_nfev)
            if states_first:  # the other order too; keep the better (see _staged_polish)
                pol_b = _staged_polish(objective, polish_objective, opt.x, config.polish_max_nfev, True)
                n_ab = dict(nfev=pol.nfev + pol_b.nfev, evaluations=pol.evaluations + pol_b.evaluations)
                best_ab = pol_b if pol_b.fun < pol.fun else pol
                pol = dataclasses.replace(best_ab, fun_measured_x0=pol.fun_measured_x0, **n_ab)
        if progress is not None:
            progress("polish", 1, 1, float(pol.fun))
    t2 = time.perf_counter()
    return _StartOut(seed, opt, pol, n_opt + (pol.evaluations if pol is not None else 0), t1 - t0, t2 - t1, stage)



def _staged_polish(objective: Objective, pobj: Objective, v_search: NDArray[np.float64], max_nfev: int,
                   states_first: bool = False) -> PolishResult:
    """Polish the parameters, then the first-sample states alone, then both together.

    One joint polish of parameters and 4 states per experiment from the swarm's best walks the
    (alpha, a, b) ridge and the wide state boxes together and ran out of its budget 13x above the
    floor on data whose measured first samples were exact; in stages each problem is well posed (the
    states alone are one small independent fit per experiment) and the joint one starts near its
    optimum. ``x_start``/``fun_start`` are the first stage's, so a large fall from ``fun_start`` to
    ``fun`` means the measured first samples had misled the search.

    ``states_first`` skips the first stage. On records that start mid-motion the measured first
    samples are not the model's state (the history before them is unknown), and parameters polished
    against them slide along the (alpha, a, b) ridge into a memoryless alpha = 1 minimum that the
    joint polish does not leave (random truths cut 0.7-2 s into the run: 10 of 20 landed there, up
    to 27 % off in a and b); the states fitted at the search's parameters first lead to the truth.

    When the rates are among the states (the history may be unknown), the states alone are fitted
    on the leading :data:`STATE_HORIZONS` seconds first, then on the whole records (as :func:`polish`
    does for the parameters): a swing's rate at the first sample sets its phase for the whole record,
    and fitted on 30 s at once from the measured first samples it stopped in a wrong phase (one record
    at 6.6e6 against 0.05 at the true parameters), so the search's parameters were polished against
    states that no parameters near the truth explain and the polish left for the memoryless alpha = 1
    minimum.
    """
    p_opt, x0_opt = objective.split(v_search)
    x0_start = objective.data.X0 if x0_opt is None else x0_opt[0]  # measured, or a previous estimate
    if x0_opt is None and not states_first:
        pol1: PolishResult | None = polish(objective, v_search, max_nfev=max_nfev)
        p1 = objective.split(pol1.x)[0][0]  # type: ignore[union-attr]
    else:
        pol1, p1 = None, p_opt[0]
    names = tuple(STATE_NAMES[i] for i in pobj.x0_idx)
    span = {n: float(w) for n, w in zip(names, pobj.x0_span)}
    nobj = Objective(pobj.structure, pobj.data, x0_free=names, x0_span=span, drift_order=pobj.drift_order, p_fixed=p1)
    rates = bool({"omega", "beta_dot"} & set(names))
    pol2 = polish(nobj, nobj.join(None, x0_start), max_nfev=max_nfev, horizons=STATE_HORIZONS if rates else ())
    pol3 = polish(pobj, pobj.join(p1, nobj.split(pol2.x)[1][0]), max_nfev=max_nfev, horizons=())
    first = pol1 if pol1 is not None else pol2
    return dataclasses.replace(pol3, x_start=pobj.join(p_opt[0], x0_start), fun_start=first.fun_start,
                               fun_measured_x0=float("nan") if states_first and x0_opt is None else first.fun,
                               nfev=pol3.nfev + pol2.nfev + (pol1.nfev if pol1 is not None else 0),
                               evaluations=pol3.evaluations + pol2.evaluations
                               + (pol1.evaluations if pol1 is not None else 0))



def _start_job(args: tuple[Objective, IdentificationConfig, int, Any, Optional[Objective], bool]) -> _StartOut:
    objective, config, seed, x_init, pobj, states_first = args
    return _run_start(objective, config, seed, 1, None, "optimise", x_init, pobj, states_first)
