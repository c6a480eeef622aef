"""The keep rule both discrepancy loops share: the BIC margin, the held-out drop, and how each is measured.

``BIC = N ln(SSE/N) + d ln N`` with ``N`` the number of counted residual samples and ``SSE`` the cost;
an effect is kept only if its BIC improves by more than :data:`BIC_MARGIN` **and** the held-out cost
drops by more than :data:`HELDOUT_MIN_DROP` of its value.
"""
from __future__ import annotations

import math

import numpy as np


#: BIC must improve by more than this (training data).
BIC_MARGIN = 10.0
#: The held-out cost must drop by more than this fraction of its value.
HELDOUT_MIN_DROP = 0.02



def _bic(cost: float, n: int, d: int) -> float:
    if not (np.isfinite(cost) and cost > 0):
        return math.inf if not np.isfinite(cost) else -math.inf
    return float(n * math.log(cost / n) + d * math.log(n))



def _rel_drop(before: float, after: float) -> float:
    """Relative drop of the held-out cost; a diverged (inf) model replaced by a finite one counts 1."""
    if not math.isfinite(after):
        return -math.inf if math.isfinite(before) else 0.0
    if not math.isfinite(before):
        return 1.0
    return (before - after) / before if before > 0 else 0.0
