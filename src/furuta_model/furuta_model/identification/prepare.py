"""What :func:`identify` fixes before the search: the experiments read and checked, the structure
with its bounds and protocol, the prepared data, the first-sample states to estimate and the
objectives (``_Setup``).
"""
from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment
from ..identifiability import check_excitation
from ..initial_state import REST_SAMPLES, needs_estimate, rest_anchored
from ..structure import ModelStructure, PaperStructure, PreparedData, multiple_shooting
from .config import IdentificationConfig
from .objective import Objective


def _as_experiments(items: Sequence[Any], role: str) -> tuple[list[Experiment], float]:
    exps: list[Experiment] = []
    t0 = time.perf_counter()
    paths = [it for it in items if not isinstance(it, Experiment)]
    if paths:
        from ..io.bags import read_experiment  # engineer C's reader
    for it in items:
        if isinstance(it, Experiment):
            exps.append(it)
        elif isinstance(it, (str, os.PathLike)):
            exps.append(read_experiment(it))
        else:
            raise InvalidInputError(f"{role} items must be Experiments or bag paths, got {type(it).__name__}")
    return exps, time.perf_counter() - t0



def _resolve_bounds(structure: ModelStructure, overrides: Mapping[str, tuple[float, float]]) -> NDArray[np.float64]:
    b = np.array(structure.bounds, dtype=np.float64, copy=True)
    names = list(structure.param_names)
    for k, (lo, hi) in overrides.items():
        if k not in names:
            raise ConfigError(f"config key 'bounds.{k}': {k!r} is not a parameter of structure "
                              f"{structure.name!r} (parameters: {names})")
        b[names.index(k)] = (lo, hi)
    return b



def _executor(config: IdentificationConfig) -> tuple[Any, Callable[[], None]]:
    if config.scheduler:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover
            raise ConfigError("scheduler given but dask.distributed is not installed") from None
        try:
            client = Client(config.scheduler, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot connect to the dask scheduler at {config.scheduler!r}: {exc}") from None
        return client.get_executor(), client.close
    if config.workers > 1:
        # spawn, not fork: the numba kernels run on an OpenMP thread pool, which cannot survive fork()
        ex = ProcessPoolExecutor(max_workers=config.workers, mp_context=multiprocessing.get_context("spawn"))
        return ex, lambda: ex.shutdown(wait=True)
    return None, lambda: None



def _reference_cost(data: PreparedData) -> float:
    """Eq. 13 of the mean-only model: the denominator of a weighted fit."""
    j = 0.0
    for e in range(data.n_experiments):
        k0, n = int(data.start[e]), int(data.lengths[e])
        th, be = data.Yth[e, k0:n], data.Ybe[e, k0:n]
        j += data.w_theta * float(np.sum((th - th.mean()) ** 2)) + data.w_beta * float(np.sum((be - be.mean()) ** 2))
    return j



@dataclass(frozen=True)
class _Setup:
    """What :func:`identify` fixes before the search: the experiments (``t_read`` s to read them), the
    seed, the structure with its bounds and protocol, the prepared training data, the first-sample
    states estimated on the training and test records, and the objectives (``obj``: the search's;
    ``pobj``: the polish's when it estimates more states, else None; ``kw``: their shared options)."""

    config: IdentificationConfig
    train_e: list[Experiment]
    test_e: list[Experiment]
    t_read: float
    seed: int
    base: ModelStructure
    struct: ModelStructure
    bounds: NDArray[np.float64]
    protocol: str
    data: PreparedData
    x0_free: tuple[str, ...]
    x0_free_test: tuple[str, ...]
    kw: dict[str, Any]
    obj: Objective
    pobj: Optional[Objective]
    history_unknown: bool



def _read_inputs(train: Sequence[Any], test: Sequence[Any], anchor: bool = True
                 ) -> tuple[list[Experiment], list[Experiment], float]:
    """The training and test experiments (bags read), anchored at rest (``anchor``: for a protocol
    that starts from a record's first-sample state), with unique names and the training data's
    sample period; and the seconds spent reading."""
    train_e, t_read_a = _as_experiments(list(train), "train")
    test_e, t_read_b = _as_experiments(list(test), "test")
    if not train_e:
        raise InvalidInputError("train is empty: need at least one training experiment")
    if anchor:  # a record at rest: its first-sample state is the mean over its 0 V lead-in, not one noisy sample
        train_e = [rest_anchored(e) for e in train_e]  # type: ignore[misc]
        test_e = [rest_anchored(e) for e in test_e]  # type: ignore[misc]
    names = [e.name for e in train_e + test_e]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InvalidInputError(f"experiment names must be unique across train and test, repeated: {dup}")
    for e in test_e:
        if abs(e.ts - train_e[0].ts) > 1e-9 * train_e[0].ts:
            raise InvalidInputError(f"test experiment {e.name!r} has ts={e.ts} s but the training data {train_e[0].ts} s: "
                                    "identified parameters belong to one sample period (resample it)")
    return train_e, test_e, t_read_a + t_read_b



def _structure_for(structure: ModelStructure | None,
                   config: IdentificationConfig) -> tuple[ModelStructure, ModelStructure, NDArray[np.float64], str]:
    """(base structure with the config's bounds, the structure under the config's protocol, bounds,
    protocol label)."""
    base = structure if structure is not None else PaperStructure()
    bounds = _resolve_bounds(base, config.bounds)
    if not np.array_equal(bounds, np.asarray(base.bounds)):
        if isinstance(base, PaperStructure):
            base = PaperStructure(bounds, horizon=base.horizon)
        else:
            base.bounds = bounds  # type: ignore[misc]
    struct = multiple_shooting(base, config.horizon) if config.protocol == "multiple-shooting" else base
    protocol = getattr(struct, "protocol", "free-run" if config.protocol == "free-run" else
                       f"multiple-shooting (H={config.horizon} samples)")
    return base, struct, bounds, protocol



def _setup(train: Sequence[Any], test: Sequence[Any], config: IdentificationConfig,
           structure: ModelStructure | None) -> _Setup:
    """Read and check the inputs, choose the structure, prepare the data and build the objectives."""
    train_e, test_e, t_read = _read_inputs(train, test)
    seed = config.seed if config.seed is not None else int(np.random.SeedSequence().entropy % (2**32))
    base, struct, bounds, protocol = _structure_for(structure, config)
    data = PreparedData.from_experiments(train_e, memory=config.memory, transient=config.transient,
                                         w_theta=config.w_theta, w_beta=config.w_beta)
    if config.checks:
        check_excitation(train_e)  # raises when nothing in the training data determines the parameters
    # Initial states: estimated where the records do not start at rest (auto), in the polish only
    # (auto estimates in the polish: without one, as in the paper's protocol, the first samples stand)
    est = config.estimate_x0
    auto = est == "auto" and config.polish
    x0_free = _auto_states(config, train_e, auto)
    x0_free_test = _auto_states(config, test_e, auto)
    search_free = x0_free if est is True else ()
    kw = dict(x0_free=search_free, x0_span=config.state_spans, drift_order=config.drift_order, bounds=bounds)
    obj = Objective(struct, data, **kw)  # type: ignore[arg-type]
    pobj = Objective(struct, data, **{**kw, "x0_free": x0_free}) if x0_free != search_free else None  # type: ignore[arg-type]
    # all four first-sample states estimated (a record that may start mid-motion): polish both ways
    history_unknown = pobj is not None and "omega" in x0_free
    return _Setup(config, train_e, test_e, t_read, seed, base, struct, bounds, protocol, data, x0_free,
                  x0_free_test, kw, obj, pobj, history_unknown)



def _auto_states(config: IdentificationConfig, exps: Sequence[Experiment], auto: bool) -> tuple[str, ...]:
    """The first-sample states to estimate: all (``estimate_x0: true``, or auto with a record that
    does not start at rest), the angles alone (auto, every record at rest but a noisy lead-in: its mean
    angles are known to ``sigma / sqrt(n)``, and a fixed one biased the estimates by several standard
    errors), or none (auto on still, noise-free lead-ins: their angles are exact)."""
    if config.estimate_x0 is True or (auto and needs_estimate(exps)):
        return config.free_states
    if auto and any(np.ptp(e.theta[:REST_SAMPLES]) > 0 or np.ptp(e.beta[:REST_SAMPLES]) > 0 for e in exps):
        return tuple(s for s in ("theta", "beta") if s in config.free_states)
    return ()
