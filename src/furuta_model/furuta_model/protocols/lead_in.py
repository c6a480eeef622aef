"""Per-run constants a closed-loop run takes from its own lead-in, a quiet window before the
first scored sample (:data:`LEAD_IN_ESTIMATES`, :func:`lead_in_means`).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..errors import ConfigError, InvalidInputError
from ..experiment import Experiment


#: Per-run constants a closed-loop run can take from its own lead-in (:class:`ClosedLoop`).
LEAD_IN_ESTIMATES: tuple[str, ...] = ("grav_off", "u_off")
_LEAD_IN_TERMS = {"grav_off": "pendulum zero grav_off + mean(beta - pi) - g_th mean(theta)",
                  "u_off": "arm offset u_off + k_th mean(theta) - mean(u)"}



def lead_in_means(exp: Experiment, window: Sequence[float]) -> tuple[float, float, float]:
    """Means of ``beta - pi``, ``theta`` (rad) and the applied voltage ``u`` (V) over ``[t_a, t_b)`` s.

    Examples
    --------
    >>> import numpy as np
    >>> from furuta_model.experiment import Experiment
    >>> e = Experiment("run", 0.1, np.ones(10), np.zeros(10), np.full(10, np.pi + 0.01))
    >>> [round(v, 6) for v in lead_in_means(e, (0.2, 0.6))]
    [0.01, 0.0, 1.0]
    """
    a, b = (int(round(float(v) / exp.ts)) for v in window)
    b = min(b, exp.n)
    if b - a < 2:
        raise InvalidInputError(f"experiment {exp.name!r}: the lead-in {list(window)} s holds fewer than 2 samples")
    return (float(np.mean(exp.beta[a:b]) - math.pi), float(np.mean(exp.theta[a:b])), float(np.mean(exp.u[a:b])))



def lead_in_unquiet(exp: Experiment, window: Sequence[float]) -> str | None:
    """Why the lead-in ``[t_a, t_b)`` s of ``exp`` is no place to estimate per-run constants: a reference
    (``feedforward``, ``target_theta``, ``target_alpha`` in ``exp.extras``) that moves there; None when
    the run only balances there (the check identification makes before :func:`lead_in_means`).

    Examples
    --------
    >>> import numpy as np
    >>> from furuta_model.experiment import Experiment
    >>> tt = np.r_[np.zeros(5), np.full(5, 0.2)]
    >>> e = Experiment("run", 0.1, np.ones(10), np.zeros(10), np.full(10, np.pi), extras={"target_theta": tt})
    >>> lead_in_unquiet(e, (0.0, 0.4)) is None, lead_in_unquiet(e, (0.2, 0.8))[:35]
    (True, "experiment 'run': target_theta vari")
    """
    a, b = (int(round(float(t) / exp.ts)) for t in window)
    for nm in ("feedforward", "target_theta", "target_alpha"):  # the estimate assumes a run at rest there
        x = exp.extras.get(nm)
        if x is not None and np.ptp(np.asarray(x)[a:min(b, exp.n)]) > 1e-9:
            return (f"experiment {exp.name!r}: {nm} varies within the lead-in {window[0]:g}-{window[1]:g} s "
                    f"(by {np.ptp(np.asarray(x)[a:min(b, exp.n)]):.3g}): per-run constants are estimated where the run "
                    f"only balances; give a quiet lead_in or switch lead_in_estimate off")
    return None


def lead_in_shift(estimate: Sequence[str], means: tuple[float, float, float], g_th: Any, k_th: Any
                  ) -> dict[str, Any]:
    """What a run's lead-in adds to the fitted constants ``estimate`` (:data:`LEAD_IN_ESTIMATES`).

    ``means``: the run's :func:`lead_in_means` (``beta - pi``, ``theta``, ``u``); ``g_th``, ``k_th``: the
    base tilt and the arm spring (floats, or arrays of candidate parameter sets). ``grav_off`` moves by
    ``mean(beta - pi) - g_th mean(theta)`` (the balanced pendulum's zero less the tilt's share), ``u_off``
    by ``k_th mean(theta) - mean(u)``.

    Examples
    --------
    >>> {k: round(v, 9) for k, v in lead_in_shift(("grav_off",), (0.01, 0.1, 0.0), 0.05, 0.0).items()}
    {'grav_off': 0.005}
    """
    mb, mt, mu = means
    out: dict[str, Any] = {}
    if "grav_off" in estimate:
        out["grav_off"] = mb - g_th * mt
    if "u_off" in estimate:
        out["u_off"] = k_th * mt - mu
    return out


def lead_in_applied(P: Any, names: Sequence[str], estimate: Sequence[str],
                    means: tuple[float, float, float]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Parameter vectors ``P`` (``(len(names),)`` or ``(n, len(names))``) with a run's lead-in shift
    (:func:`lead_in_shift` of its :func:`lead_in_means`) added to the constants of ``estimate`` that
    ``names`` has; a new array, and the names it shifted. The identification's per-run vectors and the
    streaming predictor's swapped model both come from here.

    Examples
    --------
    >>> Q, moved = lead_in_applied(np.array([0.05, 0.0, 0.0]), ("g_th", "k_th", "grav_off"), ("grav_off",),
    ...                            (0.01, 0.1, 0.0))
    >>> moved, round(float(Q[2]), 9)
    (('grav_off',), 0.005)
    """
    names = tuple(names)
    P = np.asarray(P, dtype=np.float64)
    Q = np.array(P, dtype=np.float64, copy=True)
    est = tuple(n for n in estimate if n in names)
    shift = lead_in_shift(est, means, P[..., names.index("g_th")] if "grav_off" in est else 0.0,
                          P[..., names.index("k_th")] if "u_off" in est else 0.0)
    for n, dv in shift.items():
        Q[..., names.index(n)] += dv
    return Q, tuple(shift)


def _check_lead_in(lead_in: Sequence[float] | None, estimate: Sequence[str], start_time: float
                   ) -> tuple[tuple[float, float] | None, tuple[str, ...]]:
    est = tuple(str(e) for e in (estimate or ()))
    bad = [e for e in est if e not in LEAD_IN_ESTIMATES]
    if bad:
        raise ConfigError(f"lead_in_estimate: unknown {bad}; known {list(LEAD_IN_ESTIMATES)}")
    if lead_in is None:
        if est:
            raise ConfigError(f"lead_in_estimate {list(est)} needs a lead_in window [t_a, t_b] (s)")
        return None, est
    w = tuple(float(v) for v in lead_in)
    if len(w) != 2 or not (0 <= w[0] < w[1] <= start_time + 1e-12):
        raise ConfigError(f"lead_in must be [t_a, t_b] with 0 <= t_a < t_b <= start_time ({start_time:g} s): the "
                          f"window it is estimated on is never scored; got {list(lead_in)}")
    return (w[0], w[1]), est
