"""The identification pipeline :func:`identify`: the stages of :mod:`.prepare`, :mod:`.stages` and
:mod:`.finish` in order, and the :class:`IdentificationResult` they make.
"""
from __future__ import annotations

import os
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..errors import ConfigError
from ..experiment import Experiment
from ..structure import ModelStructure
from ..uncertainty import Uncertainty
from .config import IdentificationConfig, ProgressFn
from .measured import identify_measured_start, starts_from_first_sample
from .finish import _all_metrics, _evaluate_best, _result_warnings, _uncertainty, _x0_maps
from .prepare import _setup
from .results import IdentificationResult, StartRecord
from .scoring import _bag_of
from .stages import _curriculum_start, _final_fun, _further_starts, _main_starts, _warm_up


def _run_starts(s: Any, config: IdentificationConfig, x_init: ArrayLike | None,
                progress: ProgressFn | None) -> tuple[list[Any], Any, int, float, float]:
    """The curriculum's first stage (if any), the main starts and the further ones: the starts' outcomes,
    the curriculum record, parameter sets evaluated, search and polish seconds."""
    seeds = [s.seed] if config.starts == 1 else [
        int(q.generate_state(1)[0]) for q in np.random.SeedSequence(s.seed).spawn(config.starts)]
    total_sets = 0
    t_opt = t_pol = 0.0
    x_start, curriculum_info, st1 = _curriculum_start(s, seeds[0], progress)
    if x_init is not None and x_start is None:  # the parameters given, the first-sample states measured
        x_start = s.obj.join(np.asarray(x_init, dtype=np.float64).ravel())
    if st1 is not None:
        total_sets += st1.nsets
        t_opt += st1.t_opt
        t_pol += st1.t_pol
    outs, w_opt, w_pol = _main_starts(s, seeds, x_start, progress)
    t_opt += w_opt
    t_pol += w_pol
    _further_starts(s, outs, progress)
    for o in outs:
        total_sets += o.nsets
        t_opt += o.t_opt
        t_pol += o.t_pol
    return outs, curriculum_info, total_sets, t_opt, t_pol


def _final_uncertainty(s: Any, fin: Any, config: IdentificationConfig) -> tuple[Optional[Uncertainty], int, float]:
    """The final parameters' uncertainty (``config.uncertainty``), the parameter sets it evaluated and
    its seconds; None, 0, 0.0 when off or the final cost is not finite."""
    if config.uncertainty == "none" or not np.isfinite(fin.cost_fin):
        return None, 0, 0.0
    t_u = time.perf_counter()
    unc = _uncertainty(fin.fobj, fin.v_fin, s.struct, s.data, config, s.seed, fin.x0_fin, fin.p_fin, s.kw,
                       s.x0_free)
    return unc, int(fin.fobj.nsets), time.perf_counter() - t_u


def identify(
    train: Sequence[Experiment | str | os.PathLike[str]],
    test: Sequence[Experiment | str | os.PathLike[str]] = (),
    config: IdentificationConfig | None = None,
    *,
    structure: ModelStructure | None = None,
    progress: ProgressFn | None = None,
    x_init: ArrayLike | None = None,
    per_run: Sequence[str] = (),
    per_run_start: Mapping[str, Sequence[float]] | None = None,
) -> IdentificationResult:
    """Identify a model structure from training experiments and score it on all experiments.

    Parameters
    ----------
    train : sequence of Experiment or bag paths
        Training experiments (the paper: 5).
    test : sequence of Experiment or bag paths
        Held-out experiments (the paper: 3); may be empty.
    config : IdentificationConfig, optional
        Defaults: FOGWO 25 x 60, M = 50, polish on.
    structure : ModelStructure, optional
        Any protocol object (default :class:`PaperStructure`), with ``config.bounds``. How its start
        state is obtained and scored is the protocol's own (``first_sample_state``): the free run and
        multiple shooting of either scheme start from a record's first-sample state, which is
        measured or estimated (``estimate_x0``) and scored from ``config.transient``; the closed
        loop and the per-subsystem shooting (``ClosedLoop``, ``ShootingPendulum``, ``ShootingServo``)
        start from the measured state at their start sample and are scored from their
        ``start_time``, searched on their summed cost and fitted by bounded least squares
        (:mod:`.measured`; the result's ``fit`` and ``protocol_scores``).
    progress : callable, optional
        ``progress(stage, done, total, best_cost)`` during the search and polish.
    x_init : array_like, optional
        Start parameter vector: a wolf of the search, or with ``optimizer: none`` the start of the
        least-squares fit (default the structure's ``x_init()``).
    per_run, per_run_start : optional
        Measured-start protocols only: parameters fitted once per training run, and their start
        values per run (:func:`furuta_model.protocols.fit_per_run`).

    Returns
    -------
    IdentificationResult

    References
    ----------
    Paper Eq. 13 (cost), Algorithm 2 (FOGWO identification), Eq. 24-25 (bias correction).
    """
    config = config or IdentificationConfig()
    if structure is not None and not starts_from_first_sample(structure):
        return identify_measured_start(train, test, config, structure, x_init=x_init, per_run=per_run,
                                       per_run_start=per_run_start, progress=progress)
    if per_run:
        raise ConfigError("per_run: parameters per training run are a measured-start protocol's option (closed "
                          "loop, per-subsystem shooting); this protocol estimates first-sample states instead")
    s = _setup(train, test, config, structure)
    t_jit = _warm_up(s)
    outs, curriculum_info, total_sets, t_opt, t_pol = _run_starts(s, config, x_init, progress)
    best = min(outs, key=_final_fun)
    fin = _evaluate_best(s, best)
    total_sets += 2 + (1 if config.drift_order >= 0 else 0)  # the final and the swarm's cost, the drift fit
    x0_map, x0_map_un, n_test_sets = _x0_maps(s, fin)
    total_sets += n_test_sets
    exp_fin = _all_metrics(s, fin.p_fin, x0_map, fin.drift)
    exp_un = _all_metrics(s, fin.p_un, x0_map_un, None) if best.pol is not None else exp_fin
    unc, unc_sets, timing_unc = _final_uncertainty(s, fin, config)
    total_sets += unc_sets
    warnings_ = _result_warnings(s, best, fin.p_fin, exp_fin, unc)

    struct, train_e, test_e, drift, p_fin, p_un = s.struct, s.train_e, s.test_e, fin.drift, fin.p_fin, fin.p_un
    prov = tuple({"name": e.name, "role": r, "bag": _bag_of(e), "n_samples": e.n, "ts": e.ts,
                  "source": dict(e.source)} for r, es in (("train", train_e), ("test", test_e)) for e in es)
    timing = {"read": s.t_read, "jit": t_jit, "optimise": t_opt, "polish": t_pol,
              "uncertainty": timing_unc, "report": 0.0}
    starts = tuple(StartRecord(o.seed, float(o.opt.fun), None if o.pol is None else float(o.pol.fun), int(o.nsets),
                               o.stage) for o in outs)
    n_counted = int(s.data.n_counted.sum())
    return IdentificationResult(
        params=struct.base_params(p_fin), named_params=struct.to_dict(p_fin), x=np.asarray(p_fin),
        cost=fin.cost_fin, cost_per_sample=fin.cost_fin / max(n_counted, 1), n_cost_samples=n_counted,
        optimizer=best.opt, polish=best.pol, evaluations=int(total_sets), iterations=int(best.opt.nit),
        iterations_to_converge=int(best.opt.iterations_to_converge), experiments=exp_fin,
        experiments_unpolished=exp_un, unpolished_params=struct.base_params(p_un),
        unpolished_named=struct.to_dict(p_un), unpolished_cost=fin.cost_un,
        timing=timing, elapsed_s=t_opt + t_pol, seed=int(s.seed), config=config, provenance=prov,
        structure_name=struct.name, protocol=s.protocol, bounds=s.bounds, param_names=tuple(struct.param_names),
        x0=x0_map, drift={train_e[i].name: tuple(float(c) for c in drift[i]) for i in range(drift.shape[0])
                          } if drift.size else {},
        warnings=tuple(warnings_), starts=starts, curriculum=curriculum_info, memory=config.memory, ts=s.data.ts,
        structure=struct, train=tuple(train_e), test=tuple(test_e), uncertainty=unc,
        estimated_x0=tuple(s.x0_free))
