"""What both discrepancy loops take in: experiments or bag paths, and a progress callback.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from ..errors import InvalidInputError
from ..experiment import Experiment


ProgressFn = Callable[[str], None]



def _exps(items: Sequence[Any], role: str) -> list[Experiment]:
    out = []
    for it in items:
        if isinstance(it, Experiment):
            out.append(it)
        else:
            from ..io.bags import read_experiments

            out.extend(read_experiments([it]))
    if not out:
        raise InvalidInputError(f"{role} is empty: need at least one {role} experiment")
    return out
