"""First-sample states of records that do not start at rest (issue 11): estimated once under the
base model, re-estimated after an effect is kept (:func:`_restate`), and the kept model identified afresh
with them (:func:`_reidentify`).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..effects import EffectStructure
from ..experiment import Experiment
from .fit import Fit, _Data, fit_structure


def _estimate_first_samples(train: Sequence[Experiment], test: Sequence[Experiment], config: Any, seed: int,
                            memory: int | None, transient: float, w_theta: float, w_beta: float,
                            structure: EffectStructure | None = None
                            ) -> tuple[list[Experiment], list[Experiment], NDArray[np.float64]]:
    """The experiments with their first-sample states estimated under the base model (or ``structure``),
    found by the identification pipeline (global search, states estimated), and its parameters."""
    from ..identification import IdentificationConfig, identify

    base = {} if config is None else (dict(config) if isinstance(config, Mapping) else config.as_dict())
    base.update(seed=seed, memory=memory, polish=True, restarts=0, estimate_x0="auto", uncertainty="none",
                transient=transient, w_theta=w_theta, w_beta=w_beta)
    res = identify(list(train), list(test), IdentificationConfig.from_mapping(base), structure=structure)

    def with_x0(e: Experiment) -> Experiment:
        x0 = res.x0.get(e.name, e.x0)
        return dataclasses.replace(e, x0=tuple(float(v) for v in x0),
                                   source={**dict(e.source), "x0_estimated": True, "x0_measured": list(e.x0)})
    x = np.asarray(res.x, dtype=np.float64)
    return [with_x0(e) for e in train], [with_x0(e) for e in test], (x if structure is not None else x[:6])



#: Rounds of (first-sample states, parameters) re-fitting after an effect is kept, on records whose
#: first samples are estimated; stops early once a round lowers the training cost by < 1 %.
RESTATE_ROUNDS = 4



def _restate(struct: EffectStructure, x: NDArray[np.float64], exps: Sequence[Experiment], memory: int | None,
             transient: float, w_theta: float, w_beta: float) -> list[Experiment]:
    """The experiments with their first-sample states re-estimated under ``struct`` at ``x`` (fixed).

    States estimated under a model that lacks an effect carry part of that effect; once the effect is
    in the model they are fitted again, else the next round's candidates soak up the stale states
    (planted Coulomb friction on records cut mid-motion: the pendulum's reaction on the arm was named
    beside it)."""
    from ..identification import STATE_NAMES, IdentificationConfig, Objective, polish
    from ..structure import PreparedData

    data = PreparedData.from_experiments(list(exps), memory=memory, transient=transient, w_theta=w_theta,
                                         w_beta=w_beta)
    obj = Objective(struct, data, x0_free=STATE_NAMES, x0_span=IdentificationConfig().state_spans,
                    p_fixed=np.asarray(x, dtype=np.float64))
    X0 = obj.split(polish(obj, obj.join(None, data.X0), horizons=()).x)[1][0]
    return [dataclasses.replace(e, x0=tuple(float(v) for v in X0[i])) for i, e in enumerate(exps)]


def _reidentify(cur: Fit, tr_e: list[Experiment], te_e: list[Experiment], tr: _Data, te: _Data,
                raw: tuple[list[Experiment], list[Experiment]], config: Any, seed: int, memory: int | None,
                transient: float, w_theta: float, w_beta: float, max_nfev: int
                ) -> tuple[Fit, list[Experiment], list[Experiment], _Data, _Data]:
    """The kept model identified afresh with its first-sample states, where that fits the training records
    better than ``cur``; else ``cur`` and its data unchanged.

    On records that do not start at rest the base model, lacking the effect, can settle in the
    memoryless alpha = 1 minimum of the (alpha, a, b) ridge; the kept model's local refit and the
    alternation of states and parameters (:data:`RESTATE_ROUNDS`) start there and stay near it (planted
    reaction of the pendulum on the arm, records cut mid-motion: alpha 1.000 for a true 0.923, training
    cost 2.9x the true model's, and the next round named ``centrifugal_term`` to make up the rest). The
    identification pipeline's own search and staged polish over the kept structure reach the true
    model's cost there. Both candidates are compared by the training cost, each on its own states.
    """
    g_tr, g_te, gx = _estimate_first_samples(raw[0], raw[1], config, seed, memory, transient, w_theta, w_beta,
                                             structure=cur.structure)
    g_trd = _Data.pack(g_tr, memory, transient, w_theta, w_beta)
    g_ted = _Data.pack(g_te, memory, transient, w_theta, w_beta)
    g = fit_structure(cur.structure, g_trd, gx, max_nfev=max_nfev, test=g_ted)
    if g.cost < cur.cost:
        return g, g_tr, g_te, g_trd, g_ted
    return cur, tr_e, te_e, tr, te
