"""Can these data determine the parameters? Checks before the search, and after it from the Jacobian.

Before the search, :func:`check_excitation` looks at the raw records: a servo that is never driven
(zero input), driven by one level (constant input), driven into its limits most of the time
(saturated), or angles that barely move cannot separate the parameters, and an optimizer run on
them returns a confident-looking fit of nothing (a zero-input record reproduces "100 %" with any
parameters). Such training data are refused with what is missing and what experiment would fix it.

After the fit, :func:`undetermined` reads the sensitivity of the residuals (the Jacobian at the
estimate, see :mod:`furuta_model.uncertainty`): parameters whose standard error is as large as
their value, or that lie along a near-null direction of the Jacobian, are named in a warning.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError

__all__ = ["ExcitationReport", "excitation_report", "check_excitation", "undetermined",
           "MIN_THETA_RANGE", "MIN_BETA_RANGE", "SATURATED_FRACTION"]

#: Smallest arm travel (rad) over a record that determines the servo: about 10 counts of a
#: 2048-count encoder.
MIN_THETA_RANGE = 0.03
#: Smallest pendulum swing (rad) that determines gl, d and k: about 5 counts.
MIN_BETA_RANGE = 0.015
#: A record that holds one voltage limit without a break for more than this share of its samples
#: is saturated (switching between the limits, as a PRBS or an energy pump does, is not).
SATURATED_FRACTION = 0.5


def _longest_run(a: NDArray[np.float64]) -> int:
    """Longest run of equal nonzero entries."""
    if not a.size:
        return 0
    edges = np.flatnonzero(np.diff(a) != 0) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [a.size]])
    nz = a[starts] != 0
    return int((ends - starts)[nz].max()) if nz.any() else 0


class ExcitationError(InvalidInputError):
    """The training data cannot determine the parameters (see :func:`check_excitation`)."""


@dataclass(frozen=True)
class ExcitationReport:
    """What one record excites.

    Attributes
    ----------
    name : str
    problems : tuple of str
        Empty when the record is informative; else each missing excitation in words.
    theta_range, beta_range : float
        Peak-to-peak arm and pendulum angle, rad.
    u_range : float
        Peak-to-peak input, V.
    saturated_fraction : float
        Longest unbroken stretch at one voltage limit, as a share of the record.
    """

    name: str
    problems: tuple[str, ...]
    theta_range: float
    beta_range: float
    u_range: float
    saturated_fraction: float

    @property
    def ok(self) -> bool:
        return not self.problems


def excitation_report(exp: object) -> ExcitationReport:
    """Look at one experiment's input and angles (see the module docstring)."""
    u = np.asarray(exp.u, dtype=np.float64)  # type: ignore[attr-defined]
    th = np.asarray(exp.theta, dtype=np.float64)  # type: ignore[attr-defined]
    be = np.asarray(exp.beta, dtype=np.float64)  # type: ignore[attr-defined]
    name = str(getattr(exp, "name", "?"))
    problems: list[str] = []
    umax = float(np.max(np.abs(u))) if u.size else 0.0
    u_rng = float(np.ptp(u)) if u.size else 0.0
    sat = 0.0
    if umax == 0.0:
        problems.append("zero input (the servo is never driven: a, b and alpha are not determined)")
    elif u_rng == 0.0:
        problems.append(f"constant input ({u[0]:g} V throughout: one level cannot separate a, b and alpha)")
    else:
        # stuck at one rail: switching between the rails (PRBS, an energy pump) excites the servo,
        # sitting on one does not
        at = np.abs(u) >= 0.999 * umax
        rail = np.sign(u) * at
        sat = _longest_run(rail) / u.size
        if sat > SATURATED_FRACTION:
            problems.append(f"input saturated: {100 * sat:.0f} % of the record held at one limit ({umax:g} V), "
                            "where the servo's response says nothing about a, b or alpha")
    th_rng = float(np.ptp(th)) if th.size else 0.0
    be_rng = float(np.ptp(be)) if be.size else 0.0
    if th_rng < MIN_THETA_RANGE:
        problems.append(f"the arm barely moves ({th_rng:.3g} rad peak to peak, under {MIN_THETA_RANGE} rad)")
    if be_rng < MIN_BETA_RANGE:
        problems.append(f"the pendulum barely moves ({be_rng:.3g} rad peak to peak, under {MIN_BETA_RANGE} rad: "
                        "gl, d and k are not determined)")
    return ExcitationReport(name, tuple(problems), th_rng, be_rng, u_rng, sat)


def check_excitation(experiments: Sequence[object]) -> tuple[str, ...]:
    """Refuse training data that cannot determine the parameters; warn about weak records.

    Returns
    -------
    tuple of str
        One warning per uninformative record when at least one other record is informative.

    Raises
    ------
    ExcitationError
        When no training record is informative, with what is missing and what experiment would fix it.
    """
    reps = [excitation_report(e) for e in experiments]
    if reps and not any(r.ok for r in reps):
        lines = "; ".join(f"{r.name}: {', '.join(r.problems)}" for r in reps)
        raise ExcitationError(
            f"the training data cannot determine the parameters: {lines}. Record at least one run with a "
            "varying voltage that moves the arm by a few degrees and swings the pendulum (a multisine or PRBS "
            "of 0.3-1 V over 0.1-3 Hz, or an energy-pumping swing-up), within the voltage limit; or pass "
            "--no-checks to fit anyway")
    return tuple(f"training experiment {r.name!r} adds little: {', '.join(r.problems)}" for r in reps if not r.ok)


def undetermined(names: Sequence[str], values: NDArray[np.float64], std: NDArray[np.float64],
                 singular_values: NDArray[np.float64], null_direction: NDArray[np.float64] | None,
                 *, rel_limit: float = 0.5, cond_limit: float = 1e10) -> tuple[str, ...]:
    """Parameters the data do not determine: relative standard error above ``rel_limit``, or a
    leading part of the Jacobian's near-null direction when its condition number exceeds
    ``cond_limit``."""
    out = []
    for n, v, s in zip(names, values, std):
        if not np.isfinite(s) or s > rel_limit * max(abs(float(v)), 1e-12):
            out.append(str(n))
    sv = np.asarray(singular_values, dtype=np.float64)
    if sv.size and null_direction is not None and (sv[-1] <= 0 or sv[0] / sv[-1] > cond_limit):
        w = np.abs(np.asarray(null_direction, dtype=np.float64))
        for j in np.flatnonzero(w >= 0.3 * w.max()):
            if names[j] not in out:
                out.append(str(names[j]))
    return tuple(out)
