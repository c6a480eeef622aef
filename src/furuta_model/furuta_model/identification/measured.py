""":func:`identify` over a protocol that starts from measured states of its own (``first_sample_state``
False: the closed loop from the measured state at its start sample, the per-subsystem multiple
shooting from the measurement at every window): no first-sample nuisance states, the global search
(``config.optimizer``, or none) over the protocol's summed cost, then its bounded least-squares fit
(``config.polish``: :func:`furuta_model.protocols.fit`, or :func:`~furuta_model.protocols.fit_per_run`
with ``per_run`` parameters), scored by the protocol's own predictions from ``start_time``.
"""
from __future__ import annotations

import copy
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment
from ..metrics import Scores, scores, transient_samples
from .config import IdentificationConfig, ProgressFn
from .prepare import _read_inputs, _resolve_bounds
from .results import ExperimentMetrics, IdentificationResult, StartRecord
from .scoring import _bag_of
from .search import _no_search

_NAN = Scores(float("nan"), float("nan"), float("nan"))


def starts_from_first_sample(structure: Any) -> bool:
    """Whether ``structure``'s predictions start from a record's first-sample state (``x0``), which
    :func:`identify` may estimate (the free run, multiple shooting of the GL family), or from measured
    states the protocol reads itself (its ``first_sample_state`` is False)."""
    return bool(getattr(structure, "first_sample_state", True))


def _protocol_for(structure: Any, config: IdentificationConfig) -> tuple[Any, NDArray[np.float64]]:
    """The protocol with ``config.bounds`` applied (a copy when they change it) and its bounds."""
    if config.protocol != "free-run":
        raise ConfigError(f"config key 'protocol': {structure.name!r} is its own protocol ({structure.protocol!r}); "
                          f"'multiple-shooting' wraps a protocol that starts from a record's first sample")
    # options of the first-sample path that have no meaning here: refused, not silently dropped
    unused = [k for k, on in (("estimate_x0", config.estimate_x0 is True), ("curriculum", config.curriculum),
                              ("drift_order", config.drift_order >= 0), ("starts", config.starts > 1),
                              ("uncertainty", config.uncertainty == "bootstrap")) if on]
    if unused:
        raise ConfigError(f"config keys {unused}: {structure.name!r} starts from the measured state at its start "
                          f"sample (no first-sample states, drift terms or curriculum; one start; the fit's Jacobian "
                          f"uncertainty only)")
    bounds = _resolve_bounds(structure, config.bounds)
    if not np.array_equal(bounds, np.asarray(structure.bounds)):
        structure = copy.copy(structure)
        structure.bounds = bounds
    return structure, bounds


def _metrics(structure: Any, x: NDArray[np.float64], exp: Experiment, role: str, protocol: str) -> ExperimentMetrics:
    """Fit %, RMSE and MAE of the outputs the protocol predicts (``predicts``; NaN for the others and
    for the slow-drift correction, a free-run figure), from its ``start_time``; its cost on the record."""
    tr = float(getattr(structure, "start_time", 0.0))
    traj = structure.predict(x, exp)
    out = {}
    for sig in ("theta", "beta"):
        yh = getattr(traj, sig)
        if sig not in getattr(structure, "predicts", ("theta", "beta")):
            out[sig] = _NAN
        elif traj.diverged or not np.all(np.isfinite(yh)):
            out[sig] = Scores(float("-inf"), float("nan"), float("nan"))
        else:
            out[sig] = scores(getattr(exp, sig), yh, ts=exp.ts, transient=tr)
    cost = float(np.asarray(structure.cost(x[None, :], [exp]), dtype=np.float64).sum())
    return ExperimentMetrics(exp.name, _bag_of(exp), role, protocol, exp.n, cost if np.isfinite(cost) else float("inf"),
                             out["theta"], None, out["beta"], _NAN, tuple(float(v) for v in exp.x0), False)


def _search_or_start(structure: Any, train: Sequence[Experiment], config: IdentificationConfig, seed: int,
                     x_init: ArrayLike | None) -> Any:
    """The global search of ``config.optimizer`` (``x_init`` among its wolves when given), or none:
    the start vector (``x_init``, default the protocol's ``x_init()``) and its summed cost."""
    from ..protocols import search
    from ..protocols.fitting import _SummedCost

    if config.optimizer == "none":
        x = structure.x_init() if x_init is None else np.asarray(x_init, dtype=np.float64).ravel()
        return _no_search(_SummedCost(structure, train), x, seed)
    x0 = None if x_init is None else np.atleast_2d(np.asarray(x_init, dtype=np.float64))
    return search(structure, train, optimizer=config.optimizer, population=config.population,
                  iterations=config.iterations, seed=seed, x_init=x0, **dict(config.optimizer_options))


def identify_measured_start(train: Sequence[Any], test: Sequence[Any], config: IdentificationConfig, structure: Any,
                            *, x_init: ArrayLike | None = None, per_run: Sequence[str] = (),
                            per_run_start: Mapping[str, Sequence[float]] | None = None,
                            progress: ProgressFn | None = None) -> IdentificationResult:
    """:func:`identify` for a protocol whose ``first_sample_state`` is False (see the module docstring).

    ``x_init`` starts the search (one wolf) or, with ``optimizer: none``, the fit (default the
    protocol's ``x_init()``); ``per_run`` / ``per_run_start`` as in :func:`~furuta_model.protocols.fit_per_run`
    (the result's ``x`` holds their mean over the training runs, the value an unseen run is predicted
    with). ``fit`` of the result is the least-squares fit, ``protocol_scores`` the protocol's own
    per-run scores (:func:`~furuta_model.protocols.evaluate`) on ``train`` and ``test``.
    """
    from ..protocols import evaluate, fit, fit_per_run

    train_e, test_e, t_read = _read_inputs(train, test, anchor=False)  # no first-sample state to anchor
    seed = config.seed if config.seed is not None else int(np.random.SeedSequence().entropy % (2**32))
    struct, bounds = _protocol_for(structure, config)
    if x_init is not None and np.asarray(x_init).size != len(struct.param_names):
        raise InvalidInputError(f"x_init must have {len(struct.param_names)} entries {tuple(struct.param_names)}, "
                                f"got {np.asarray(x_init).size}")
    t0 = time.perf_counter()
    if progress is not None:
        progress("optimise", 0, config.iterations, float("nan"))
    opt = _search_or_start(struct, train_e, config, seed, x_init)
    t1 = time.perf_counter()
    pf = None
    if config.polish:
        if progress is not None:
            progress("polish", 0, 1, float(opt.fun))
        if per_run:
            pf = fit_per_run(struct, train_e, tuple(per_run), opt.x, per_run_start, max_nfev=config.polish_max_nfev)
        else:
            pf = fit(struct, train_e, opt.x, max_nfev=config.polish_max_nfev)
    t2 = time.perf_counter()
    x = np.asarray(pf.x if pf is not None else opt.x, dtype=np.float64)
    return _result(struct, bounds, config, seed, train_e, test_e, opt, pf, x,
                   {"read": t_read, "jit": 0.0, "optimise": t1 - t0, "polish": t2 - t1, "uncertainty": 0.0,
                    "report": 0.0},
                   {"train": evaluate(struct, x, train_e), "test": evaluate(struct, x, test_e) if test_e else []})


def _result(struct: Any, bounds: NDArray[np.float64], config: IdentificationConfig, seed: int,
            train_e: Sequence[Experiment], test_e: Sequence[Experiment], opt: Any, pf: Optional[Any],
            x: NDArray[np.float64], timing: dict[str, float], protocol_scores: dict[str, list[Any]]
            ) -> IdentificationResult:
    """The :class:`IdentificationResult` of a measured-start identification."""
    protocol = str(struct.protocol)
    exps = tuple(_metrics(struct, x, e, r, protocol) for r, es in (("train", train_e), ("test", test_e)) for e in es)
    x_un = np.asarray(opt.x, dtype=np.float64)
    exps_un = exps if pf is None else tuple(
        _metrics(struct, x_un, e, r, protocol) for r, es in (("train", train_e), ("test", test_e)) for e in es)
    cost = float(pf.fun) if pf is not None else float(opt.fun)
    n_counted = sum(e.n - transient_samples(e.ts, float(getattr(struct, "start_time", 0.0))) for e in train_e)
    warns = list(pf.warnings) if pf is not None else []
    warns += [f"prediction of {m.role} experiment {m.name!r} diverged or is not finite" for m in exps
              if m.theta.fit == float("-inf") or m.beta.fit == float("-inf")]
    if pf is not None and not pf.success:
        warns.append(f"least-squares fit did not converge: {pf.message}")
    prov = tuple({"name": e.name, "role": r, "bag": _bag_of(e), "n_samples": e.n, "ts": e.ts,
                  "source": dict(e.source)} for r, es in (("train", train_e), ("test", test_e)) for e in es)
    evals = int(opt.nfev) + (int(pf.nfev) if pf is not None else 0)
    return IdentificationResult(
        params=struct.base_params(x), named_params=struct.to_dict(x), x=x, cost=cost,
        cost_per_sample=cost / max(n_counted, 1), n_cost_samples=int(n_counted), optimizer=opt, polish=None,
        evaluations=evals, iterations=int(opt.nit), iterations_to_converge=int(opt.iterations_to_converge),
        experiments=exps, experiments_unpolished=exps_un, unpolished_params=struct.base_params(x_un),
        unpolished_named=struct.to_dict(x_un), unpolished_cost=float(opt.fun), timing=timing,
        elapsed_s=timing["optimise"] + timing["polish"], seed=int(seed), config=config, provenance=prov,
        structure_name=str(struct.name), protocol=protocol, bounds=bounds, param_names=tuple(struct.param_names),
        x0={}, drift={}, warnings=tuple(warns),
        starts=(StartRecord(int(seed), float(opt.fun), None if pf is None else float(pf.fun), evals, "optimise"),),
        curriculum=None, memory=None, ts=float(train_e[0].ts), structure=struct, train=tuple(train_e),
        test=tuple(test_e), uncertainty=None, estimated_x0=(), fit=pf, protocol_scores=protocol_scores)
