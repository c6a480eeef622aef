"""After the search: the best start evaluated, the initial states of every record, the metrics,
the warnings and the parameter uncertainty.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from .. import uncertainty as _unc
from ..identifiability import check_excitation
from ..structure import ModelStructure, PreparedData
from ..uncertainty import Uncertainty
from .config import IdentificationConfig
from .objective import Objective
from .polish import jacobian, polish
from .prepare import _Setup
from .results import ExperimentMetrics
from .scoring import _exp_metrics
from .stages import _final_fun
from .starts import _StartOut


@dataclass(frozen=True)
class _Final:
    """The best start evaluated: final (polished) and unpolished parameters and first-sample states,
    their costs, the drift fit and the objective of the final vector."""

    fobj: Objective
    v_fin: NDArray[np.float64]
    p_fin: NDArray[np.float64]
    x0_fin: Optional[NDArray[np.float64]]
    p_un: NDArray[np.float64]
    x0_un: Optional[NDArray[np.float64]]
    cost_fin: float
    cost_un: float
    drift: NDArray[np.float64]



def _evaluate_best(s: _Setup, best: _StartOut) -> _Final:
    """Split the best start's vectors and evaluate their costs and the drift."""
    obj = s.obj
    v_un = np.asarray(best.opt.x, dtype=np.float64)
    if best.pol is not None:
        fobj = s.pobj if s.pobj is not None else obj  # the objective of the final (polished) vector
        v_fin = best.pol.x
    else:
        fobj = obj
        v_fin = v_un
    p_un, x0_un = obj.split(v_un)
    p_fin, x0_fin = fobj.split(v_fin)
    cost_fin = float(fobj(v_fin[None, :])[0])
    cost_un = float(obj(v_un[None, :])[0])
    drift = fobj.drift(v_fin) if s.config.drift_order >= 0 else np.zeros((s.data.n_experiments, 0))
    return _Final(fobj, v_fin, p_fin[0], x0_fin, p_un[0], x0_un, cost_fin, cost_un, drift)



def _x0_maps(s: _Setup, fin: _Final) -> tuple[dict[str, Any], dict[str, Any], int]:
    """First-sample state per experiment name, for the final and the unpolished parameters: the
    training records' as fitted (or measured), the test records' estimated with the parameters fixed
    when asked (else measured). Also the parameter sets the test estimation evaluated."""
    config, data, train_e, test_e = s.config, s.data, s.train_e, s.test_e
    x0_map: dict[str, tuple[float, float, float, float]] = {}
    for i, e in enumerate(train_e):
        x0_map[e.name] = tuple(float(v) for v in (fin.x0_fin[0, i] if fin.x0_fin is not None else data.X0[i]))  # type: ignore[assignment]
    x0_map_un: dict[str, tuple[float, float, float, float]] = {}
    for i, e in enumerate(train_e):
        x0_map_un[e.name] = tuple(float(v) for v in (fin.x0_un[0, i] if fin.x0_un is not None else data.X0[i]))  # type: ignore[assignment]
    n_sets = 0
    test_data = None
    if test_e:
        test_data = PreparedData.from_experiments(test_e, memory=config.memory, transient=config.transient,
                                                  w_theta=config.w_theta, w_beta=config.w_beta)
    for pv, xm in ((fin.p_fin, x0_map), (fin.p_un, x0_map_un)):
        if test_data is not None and s.x0_free_test:
            tobj = Objective(s.struct, test_data, x0_free=s.x0_free_test, x0_span=config.state_spans, p_fixed=pv)
            pr = polish(tobj, tobj.join(None), max_nfev=config.polish_max_nfev)
            n_sets += tobj.nsets
            _, X0t = tobj.split(pr.x)
            for i, e in enumerate(test_e):
                xm[e.name] = tuple(float(v) for v in X0t[0, i])  # type: ignore[assignment]
        elif test_data is not None:
            for i, e in enumerate(test_e):
                xm[e.name] = tuple(float(v) for v in test_data.X0[i])  # type: ignore[assignment]
    return x0_map, x0_map_un, n_sets



def _all_metrics(s: _Setup, pv: NDArray[np.float64], xm: Mapping[str, Any],
                 drift: Optional[NDArray[np.float64]]) -> tuple[ExperimentMetrics, ...]:
    """Metrics of every training then test experiment under parameters ``pv`` (the training records
    with their drift terms when ``drift`` is given)."""
    config, struct, protocol = s.config, s.struct, s.protocol
    ms = []
    for i, e in enumerate(s.train_e):
        dr = drift[i] if (drift is not None and drift.size) else ()
        ms.append(_exp_metrics(struct, pv, e, "train", config, protocol, xm[e.name], bool(s.x0_free), dr))
    for e in s.test_e:
        ms.append(_exp_metrics(struct, pv, e, "test", config, protocol, xm[e.name], bool(s.x0_free_test)))
    return tuple(ms)



def _result_warnings(s: _Setup, best: _StartOut, p_fin: NDArray[np.float64],
                     exp_fin: Sequence[ExperimentMetrics], unc: Optional[Uncertainty]) -> list[str]:
    """What the user should know about the result: no finite cost, estimates on a bound, short memory,
    diverged predictions, unused workers, an unconverged polish, undetermined parameters, poor
    excitation, free run near the upright."""
    config, struct, bounds, data, train_e = s.config, s.struct, s.bounds, s.data, s.train_e
    warnings_: list[str] = []
    if not np.isfinite(_final_fun(best)):
        warnings_.append("no finite cost was found: every parameter set the search tried diverged or was unphysical")
    b_lo, b_hi = bounds[:, 0], bounds[:, 1]
    tol = 1e-6 * (b_hi - b_lo)
    for j, nm in enumerate(struct.param_names):
        if p_fin[j] <= b_lo[j] + tol[j] or p_fin[j] >= b_hi[j] - tol[j]:
            side = "lower" if p_fin[j] <= b_lo[j] + tol[j] else "upper"
            warnings_.append(f"estimate of {nm} = {p_fin[j]:.6g} ends on its {side} bound "
                             f"[{b_lo[j]:.6g}, {b_hi[j]:.6g}]: widen the bound or question the structure")
    if best.pol is not None and best.pol.active_bounds:
        nuis = [n for n in best.pol.active_bounds if n not in struct.param_names]
        if nuis:
            warnings_.append(f"initial-state estimates on the edge of their box: {nuis} (raise x0_span)")
    mem_s = (config.memory if config.memory is not None else max(e.n for e in train_e)) * data.ts
    if mem_s < 0.99:
        warnings_.append(f"GL memory M*Ts = {config.memory} x {data.ts:g} s = {mem_s:.3g} s is short (< 1 s): alpha, a "
                         f"and b describe the truncated model, not the physical fractional servo")
    for m in exp_fin:
        if not np.isfinite(m.theta.fit) or not np.isfinite(m.beta.fit):
            warnings_.append(f"prediction of {m.role} experiment {m.name!r} diverged or is not finite")
    if config.starts == 1 and (config.workers > 1 or config.scheduler):
        warnings_.append("workers/scheduler only run independent starts: set starts > 1 to use them "
                         "(a single run is already parallel in the compiled kernels)")
    if best.pol is not None and not best.pol.success:
        warnings_.append(f"least-squares polish did not converge: {best.pol.message}")
    if unc is not None and unc.undetermined:
        warnings_.append(f"the data do not determine {', '.join(unc.undetermined)} (standard error above half the "
                         f"value or a near-null direction of the Jacobian): add experiments that excite them")
    if config.checks:
        warnings_.extend(check_excitation(train_e))
    if config.protocol == "free-run" and not s.x0_free:
        hot = [e.name for e in train_e if float(np.max(np.abs(e.beta))) > 2.6]
        if hot:
            warnings_.append(f"training experiments {hot} pass near the upright (|beta| > 2.6 rad): free-run output "
                             f"error is extremely sensitive there; consider estimate_x0, curriculum or multiple-shooting")
    return warnings_



def _uncertainty(fobj: Objective, v_fin: NDArray[np.float64], struct: ModelStructure, data: PreparedData,
                 config: IdentificationConfig, seed: int, x0_fin: NDArray[np.float64] | None,
                 p_fin: NDArray[np.float64], kw: Mapping[str, Any], x0_free: Sequence[str]) -> Uncertainty:
    """Jacobian (and, when asked, bootstrap) uncertainty of the final estimate."""
    fobj.nsets = 0
    r, J = jacobian(fobj, v_fin)
    m = r.size // 2
    channel = np.repeat(np.array([0, 1], dtype=np.int64), m)
    names = tuple(struct.param_names)
    d = 0 if fobj.p_fixed is not None else fobj.d
    unc = _unc.from_jacobian(J, r, channel, names, np.asarray(p_fin), d)
    if config.uncertainty != "bootstrap":
        return unc
    rng = np.random.default_rng(np.random.SeedSequence([seed, 104729]))
    E = data.n_experiments
    samples = []
    for _ in range(config.bootstrap_samples):
        idx = [int(i) for i in rng.integers(0, E, E)]
        bobj = Objective(struct, data.subset(idx), **{**kw, "x0_free": tuple(x0_free)})  # type: ignore[arg-type]
        v0 = bobj.join(p_fin, None if x0_fin is None else x0_fin[0][idx])
        pr = polish(bobj, v0, max_nfev=max(20, config.polish_max_nfev // 3), horizons=())
        samples.append(bobj.split(pr.x)[0][0])
        fobj.nsets += bobj.nsets
    return _unc.from_samples(np.array(samples), names, np.asarray(p_fin), unc)
