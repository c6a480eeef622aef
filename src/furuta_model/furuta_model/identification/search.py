"""The global search of one start: FOGWO/GWO (:mod:`furuta_model.optimize`) or scipy's
differential evolution, over an :class:`Objective`.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..optimize import OptimizeResult, iterations_to_converge, minimize as _gwo_minimize
from .config import IdentificationConfig, ProgressFn
from .objective import Objective


def _de_minimize(fun: Callable[[NDArray[np.float64]], NDArray[np.float64]], bounds: NDArray[np.float64], *,
                 population: int, iterations: int, seed: int, callback: Any = None,
                 x0: ArrayLike | None = None) -> OptimizeResult:
    """scipy ``differential_evolution`` with the swarm's budget, reported as an :class:`OptimizeResult`."""
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    d = bounds.shape[0]
    init = qmc.scale(qmc.LatinHypercube(d=d, seed=rng).random(population), bounds[:, 0], bounds[:, 1])
    if x0 is not None:
        xs = np.atleast_2d(np.asarray(x0, dtype=np.float64))
        init[: xs.shape[0]] = np.clip(xs, bounds[:, 0], bounds[:, 1])
    hist_f: list[float] = []
    hist_x: list[NDArray[np.float64]] = []
    hist_m: list[float] = []
    nfev = [0]
    best: list[Any] = [np.inf, init[0].copy()]
    stopped = [False]

    def f(XT: NDArray[np.float64]) -> NDArray[np.float64]:
        X = np.atleast_2d(XT.T)
        c = np.asarray(fun(X), dtype=np.float64)
        c = np.where(np.isfinite(c), c, np.inf)
        nfev[0] += X.shape[0]
        i = int(np.argmin(c))
        if c[i] < best[0]:
            best[0], best[1] = float(c[i]), X[i].copy()
        fin = c[np.isfinite(c)]
        if not hist_f:  # the initial population: history index 0
            hist_f.append(best[0])
            hist_x.append(best[1].copy())
            hist_m.append(float(fin.mean()) if fin.size else float("nan"))
        else:
            hist_m[-1] = float(fin.mean()) if fin.size else float("nan")
        return np.where(np.isfinite(c), c, 1e300)

    def cb(intermediate_result: Any = None) -> bool:
        hist_f.append(best[0])
        hist_x.append(best[1].copy())
        hist_m.append(hist_m[-1] if hist_m else float("nan"))
        if callback is not None and callback(None):
            stopped[0] = True
            return True
        return False

    res = differential_evolution(f, bounds, maxiter=max(iterations, 1), init=init, rng=rng, polish=False,
                                 vectorized=True, updating="deferred", tol=0.0, atol=0.0, callback=cb)
    hf = np.array(hist_f, dtype=np.float64)
    return OptimizeResult(
        x=np.asarray(best[1], dtype=np.float64), fun=float(best[0]), nit=int(res.nit), nfev=int(nfev[0]),
        success=bool(np.isfinite(best[0]) and not stopped[0]), message=str(res.message),
        history_fun=hf, history_x=np.array(hist_x), history_mean=np.array(hist_m, dtype=np.float64),
        iterations_to_converge=iterations_to_converge(hf), method="de", seed=int(seed),
        options={"population": population, "iterations": iterations, "strategy": "best1bin",
                 "init": "latinhypercube", "updating": "deferred", "polish": False})



def _no_search(fun: Callable[[NDArray[np.float64]], NDArray[np.float64]], x: ArrayLike, seed: int) -> OptimizeResult:
    """``optimizer: none``: no global search, the start vector ``x`` and its cost (one evaluation),
    reported as an :class:`OptimizeResult` so the least-squares fit starts there."""
    x = np.asarray(x, dtype=np.float64).ravel()
    f = float(np.asarray(fun(x[None, :]), dtype=np.float64).ravel()[0])
    f = f if np.isfinite(f) else float("inf")
    return OptimizeResult(x=x.copy(), fun=f, nit=0, nfev=1, success=bool(np.isfinite(f)),
                          message="no global search (optimizer: none): the start values", history_fun=np.array([f]),
                          history_x=x[None, :].copy(), history_mean=np.array([f]), iterations_to_converge=0,
                          method="none", seed=int(seed), options={})



def _search(objective: Objective, config: IdentificationConfig, seed: int, *, workers: Any = 1,
            progress: ProgressFn | None = None, stage: str = "optimise",
            x_init: ArrayLike | None = None) -> OptimizeResult:
    total = config.iterations
    if config.optimizer == "none":  # the structure's start values (or x_init), its first-sample states measured
        x = np.atleast_2d(np.asarray(x_init, dtype=np.float64))[0] if x_init is not None else \
            objective.join(objective.structure.x_init())
        return _no_search(objective, x, seed)
    if config.optimizer == "de":
        it = [0]

        def cb_de(_: Any) -> bool:
            it[0] += 1
            if progress is not None:
                progress(stage, it[0], total, float("nan"))
            return False
        return _de_minimize(objective, objective.bounds, population=config.population,
                            iterations=config.iterations, seed=seed, callback=cb_de, x0=x_init)

    def cb(r: OptimizeResult) -> bool:
        if progress is not None:
            progress(stage, int(r.nit), total, float(r.fun))
        return False

    opts = dict(config.optimizer_options)
    # without a progress report no callback: minimize would build the result (history copies) every generation
    return _gwo_minimize(objective, objective.bounds, method=config.optimizer, population=config.population,
                         iterations=config.iterations, rng=seed, workers=workers,
                         callback=cb if progress is not None else None, x0=x_init, **opts)
