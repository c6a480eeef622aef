"""One subsystem fitted under multiple shooting (:func:`fit_shooting`, bounded least squares),
its base fit from a few starts, and the refit with one more effect.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..registry import SHOOTING_EFFECTS
from .keep_rule import _bic
from .shooting_data import SHOOTING_BASE, _ShootData, _check_shooting_term, _shoot_start


@dataclass(frozen=True)
class ShootingFit:
    """One subsystem's structure fitted under multiple shooting (training) and scored (held-out).

    ``cost``/``test_cost`` are sums of squared window errors (rad^2); ``bic`` on the training windows;
    ``train``/``test``: mean fit % of the angle, per-experiment fits and the constant-velocity baseline.
    """

    subsystem: str
    effects: tuple[str, ...]
    replace_coupling: bool
    params: dict[str, float]
    cost: float
    bic: float
    test_cost: float
    train: dict[str, Any]
    test: dict[str, Any]
    warnings: tuple[str, ...] = ()

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(self.params)



def _shoot_names(subsystem: str, effects: Sequence[str], replace: bool) -> tuple[str, ...]:
    base = tuple(n for n in SHOOTING_BASE[subsystem] if not (replace and n == "k"))
    for e in effects:
        _check_shooting_term(e)
    return base + tuple(SHOOTING_EFFECTS[subsystem][e] for e in effects)



def fit_shooting(subsystem: str, effects: Sequence[str], train: _ShootData, test: _ShootData | None,
                 start: Mapping[str, float], bounds: Mapping[str, tuple[float, float]], *,
                 replace_coupling: bool = False, max_nfev: int = 100) -> ShootingFit:
    """Bounded least-squares fit of a subsystem structure under multiple shooting, from ``start``
    (missing names: the paper's values / the effect's neutral value): :func:`furuta_model.protocols.fit`
    (the one fitter's trf) of the subsystem's shooting protocol with these parameters free
    (:meth:`_ShootData.fit_protocol`); bound warnings by the loop's names."""
    from ..protocols import bound_warnings, fit

    names = _shoot_names(subsystem, effects, replace_coupling)
    B = np.array([bounds[n] for n in names], dtype=np.float64)
    x0 = np.array([start.get(n, _shoot_start(n)) for n in names], dtype=np.float64)
    fixed = {"k": 0.0} if replace_coupling else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # its bound warnings: recorded below, by the loop's names
        sol = fit(train.fit_protocol(names, B, fixed), train.experiments, x0, max_nfev=max_nfev)
    p = {**fixed, **dict(zip(names, map(float, sol.x)))}
    cost = sol.fun
    tc = math.nan
    tf: dict[str, Any] = {}
    if test is not None:
        rt = test.residuals(p)
        tc = float(rt @ rt)
        tf = test.fits(p)
    return ShootingFit(subsystem, tuple(effects), bool(replace_coupling), p, cost,
                       _bic(cost, train.n_res, len(names)), tc, train.fits(p), tf,
                       bound_warnings(names, sol.x, B))



def _shoot_scan(pname: str, bounds: Mapping[str, tuple[float, float]]) -> NDArray[np.float64]:
    lo, hi = bounds[pname]
    if lo >= 0:
        return np.concatenate([[lo], lo + (hi - lo) * np.geomspace(1e-3, 0.6, 12)])
    g = max(abs(lo), abs(hi)) * np.geomspace(1e-3, 0.6, 8)
    return np.clip(np.concatenate([-g[::-1], [0.0], g]), lo, hi)



def _shoot_refit(cur: ShootingFit, effect: str, train: _ShootData, test: _ShootData,
                 bounds: Mapping[str, tuple[float, float]], replace: bool, max_nfev: int) -> ShootingFit:
    """Add ``effect`` to ``cur``: a 1-D scan of its parameter with the others fixed, then the joint fit."""
    pname = SHOOTING_EFFECTS[cur.subsystem][effect]
    start = dict(cur.params)
    if replace:
        start["k"] = 0.0
    best, bv = math.inf, 0.0
    for v in _shoot_scan(pname, bounds):
        r = train.residuals({**start, pname: float(v)})
        c = float(r @ r)
        if c < best:
            best, bv = c, float(v)
    start[pname] = bv
    return fit_shooting(cur.subsystem, list(cur.effects) + [effect], train, test, start, bounds,
                        replace_coupling=replace or cur.replace_coupling, max_nfev=max_nfev)



def _shoot_base(subsystem: str, train: _ShootData, test: _ShootData,
                bounds: Mapping[str, tuple[float, float]], max_nfev: int) -> ShootingFit:
    """The paper's subsystem from a few starts (the paper's values, and a grid over the gravity term or
    the input gain: least squares alone can stall far from the machine's values); the lowest cost wins."""
    starts: list[dict[str, float]] = [{}]
    key = "gl" if subsystem == "pendulum" else "b"
    lo, hi = bounds[key]
    starts += [{key: float(v)} for v in np.geomspace(lo, hi, 6)[1:-1]]
    fits = [fit_shooting(subsystem, [], train, test, s, bounds, max_nfev=max_nfev) for s in starts]
    return min(fits, key=lambda f: f.cost)
