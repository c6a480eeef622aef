"""Per-experiment metrics of a fitted structure (fit %, RMSE, bias-corrected beta) and the bag
an experiment came from.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from .. import bias as _bias
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..metrics import Scores, scores
from ..structure import ModelStructure
from .config import IdentificationConfig
from .results import ExperimentMetrics


def _bag_of(exp: Experiment) -> str:
    src = exp.source or {}
    for k in ("bag", "path", "file"):
        if k in src and src[k]:
            return str(src[k])
    return exp.name



def _exp_metrics(structure: ModelStructure, x: NDArray[np.float64], exp: Experiment, role: str,
                 config: IdentificationConfig, protocol: str, x0: Sequence[float] | None, estimated: bool,
                 drift: Sequence[float] = ()) -> ExperimentMetrics:
    ts, tr_s = exp.ts, config.transient
    try:
        tr = structure.predict(x, exp, x0, memory=config.memory)
        th, be, om = tr.theta, tr.beta, tr.omega
    except InvalidInputError:
        th = be = om = np.full(exp.n, np.nan)
    nanS = Scores(float("-inf"), float("nan"), float("nan"))

    def sc(y: NDArray[np.float64], yh: NDArray[np.float64]) -> Scores:
        if not np.all(np.isfinite(yh)):
            return nanS
        return scores(y, yh, ts=ts, transient=tr_s)

    s_th = sc(exp.theta, th)
    s_be = sc(exp.beta, be)
    s_om = sc(exp.omega, om) if exp.omega is not None else None
    if np.all(np.isfinite(be)):
        corr = _bias.correct_offline(exp.beta, be, ts=ts, cutoff=config.bias_cutoff, mode=config.bias_mode)  # type: ignore[arg-type]
        s_bc = sc(exp.beta, corr)
    else:
        s_bc = nanS
    k0 = int(np.ceil(tr_s / ts - 1e-9))
    cost = float(config.w_theta * np.sum((exp.theta[k0:] - th[k0:]) ** 2)
                 + config.w_beta * np.sum((exp.beta[k0:] - be[k0:]) ** 2))
    x0u = tuple(float(v) for v in (exp.x0 if x0 is None else np.asarray(x0).ravel()))
    return ExperimentMetrics(exp.name, _bag_of(exp), role, protocol, exp.n, cost if np.isfinite(cost) else float("inf"),
                             s_th, s_om, s_be, s_bc, x0u, estimated, tuple(float(c) for c in drift))  # type: ignore[arg-type]
