"""Closed-loop held-out figures of a multiple-shooting model: both subsystems together in
:class:`furuta_model.protocols.ClosedLoop`, each held-out run with its own controller (reported only).
"""
from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import numpy as np

from ..experiment import Experiment
from ..metrics import DEFAULT_TRANSIENT, fit_percent


def closed_loop_heldout(params: Mapping[str, float], experiments: Sequence[Experiment], *,
                        start_time: float = DEFAULT_TRANSIENT, smoothing: Any = None) -> Optional[dict[str, Any]]:
    """Closed-loop figures of a multiple-shooting model on held-out runs, or None if a run lacks its
    controller or references.

    The two subsystems' parameters (names of :data:`SHOOTING_EFFECTS`; the paper's ``k omega cos(beta)``
    is the physical structure's ``k_w``; a registered physical expression's parameter switches it on)
    are put together in :class:`furuta_model.protocols.ClosedLoop`
    (every other term at its neutral value) and each run is simulated from ``start_time`` with its own
    controller in the loop, as in ``docs/real-data.md``. Returns ``theta_fit``/``beta_fit`` (mean %),
    ``theta_gap``/``beta_gap`` (100 - fit, None if a run diverged), per-run fits (None: diverged)
    and ``diverged`` (how many runs).
    """
    from .. import registry as _registry
    from ..errors import FurutaError
    from ..io.csv_import import controller_of
    from ..protocols import ALL_EFFECTS, ClosedLoop

    try:
        if not experiments or any(controller_of(e) is None for e in experiments) or any(
                k not in e.extras for e in experiments for k in ("target_theta", "target_alpha", "feedforward")):
            return None
    except FurutaError:
        return None
    from .shooting_data import _neutral, shooting_physical_terms

    extra = tuple(e for e in shooting_physical_terms() if _registry.spec(e).param in params)
    cl = ClosedLoop(effects=ALL_EFFECTS + extra, start_time=start_time, smoothing=smoothing)
    vals = {n: _neutral(n) for n in cl.param_names}
    vals.update({("k_w" if k == "k" else k): float(v) for k, v in params.items()})
    x = np.array([vals[n] for n in cl.param_names])
    th_f: list[Optional[float]] = []
    be_f: list[Optional[float]] = []
    for e in experiments:
        th, be, _, ok = cl.simulate(x, e)
        th_f.append(float(fit_percent(e.theta, th, ts=e.ts, transient=start_time)) if ok else None)
        be_f.append(float(fit_percent(e.beta, be, ts=e.ts, transient=start_time)) if ok else None)
    div = sum(v is None for v in th_f)
    mt = None if div else float(np.mean(th_f))  # type: ignore[arg-type]
    mb = None if div else float(np.mean(be_f))  # type: ignore[arg-type]
    return {"theta_fit": mt, "beta_fit": mb, "theta_gap": None if mt is None else 100.0 - mt,
            "beta_gap": None if mb is None else 100.0 - mb, "theta_fits": th_f, "beta_fits": be_f,
            "diverged": div, "runs": [e.name for e in experiments]}
