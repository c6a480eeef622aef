"""What the first sample of a recording means for the model: one convention for every tool.

Two kinds of function take an initial state, and they mean two different instants:

* **a simulation of an input sequence** (:func:`~furuta_model.simulate`, ``simulate_batch``,
  :class:`~furuta_model.Stepper`, the simulator node, the generator) starts from the model's state
  *before* sample 0: ``x0 = (theta0, omega0, beta0, beta_dot0)`` where ``omega0`` is the servo's
  velocity over the history before k = 0 (held constant: the Caputo reference of the GL sum, 0 for
  a run that starts at rest). The first input ``u[0]`` then acts at sample 0 (backward Euler), so
  ``omega[0] = (Ts^-alpha omega0 + b u[0]) / (Ts^-alpha - a)``, while ``theta[0] = theta0``,
  ``beta[0] = beta0`` and ``beta_dot[0] = beta_dot0``;
* **a recording** (:class:`~furuta_model.experiment.Experiment`, the bag and CSV readers, every
  identification, discovery and prediction over data) carries its *measured first sample*
  ``x0 = (theta[0], omega[0], beta[0], beta_dot[0])``: what the sensors said at k = 0, with ``u[0]``
  already acting on ``omega[0]``.

:func:`pre_sample_state` turns the second into the first for given parameters, exactly for the
reference discretisation (a recording that starts at rest, with or without a voltage at k = 0, is
reproduced sample for sample). A recording that starts mid-motion has a history that was not
constant; its effect lasts the M samples of the GL memory, and the identification estimates the
first-sample state instead of trusting it (:func:`needs_estimate`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["pre_sample_state", "pre_sample_states", "first_sample_omega", "starts_at_rest", "needs_estimate",
           "first_rates", "rest_anchored"]

#: Samples at the start of a record that must be still (0 V, no motion) for it to count as at rest.
REST_SAMPLES = 10


def pre_sample_states(P: ArrayLike, X0: ArrayLike, u0: ArrayLike, ts: float) -> NDArray[np.float64]:
    """Model initial states (before sample 0) from measured first samples, per parameter set.

    Parameters
    ----------
    P : array_like, shape (n, >= 3)
        Parameter sets whose first three entries are ``alpha, a, b``.
    X0 : array_like, shape (n, E, 4)
        Measured first-sample states ``(theta[0], omega[0], beta[0], beta_dot[0])`` per set and experiment.
    u0 : array_like, shape (E,)
        First input of every experiment, V.
    ts : float
        Sample period, s.

    Returns
    -------
    ndarray, shape (n, E, 4)
        The same states with ``omega`` replaced by the pre-sample velocity
        ``((Ts^-alpha - a) omega[0] - b u[0]) / Ts^-alpha``; unphysical sets (alpha <= 0) keep theirs.

    References
    ----------
    Paper Eq. 8 at k = 0 (the GL sum is empty), solved for the Caputo reference.
    """
    P = np.asarray(P, dtype=np.float64)
    X = np.array(X0, dtype=np.float64, copy=True, order="C")
    u = np.asarray(u0, dtype=np.float64).reshape(1, -1)
    alpha, a, b = P[:, 0:1], P[:, 1:2], P[:, 2:3]
    with np.errstate(all="ignore"):
        h = np.where(alpha > 0, float(ts) ** (-np.where(alpha > 0, alpha, 1.0)), 1.0)
        w = ((h - a) * X[:, :, 1] - b * u) / h
    X[:, :, 1] = np.where(np.isfinite(w) & (alpha > 0), w, X[:, :, 1])
    return X


def pre_sample_state(alpha: float, a: float, b: float, x_first: Sequence[float], u0: float,
                     ts: float) -> tuple[float, float, float, float]:
    """One model initial state from one measured first sample (see :func:`pre_sample_states`)."""
    X = pre_sample_states(np.array([[alpha, a, b]]), np.asarray(x_first, dtype=np.float64).reshape(1, 1, 4),
                          [u0], ts)
    return tuple(float(v) for v in X[0, 0])  # type: ignore[return-value]


def first_sample_omega(alpha: float, a: float, b: float, omega0: float, u0: float, ts: float) -> float:
    """``omega[0]`` of a simulation from pre-sample velocity ``omega0`` and first input ``u0``."""
    h = float(ts) ** (-float(alpha))
    return (h * omega0 + b * u0) / (h - a)


def first_rates(theta: NDArray[np.float64], beta: NDArray[np.float64], ts: float,
                window: int = 11) -> tuple[float, float]:
    """Rates at sample 0 from angles alone: slope at t = 0 of a quadratic fitted to the first samples.

    A one-sample difference of a 2048-count encoder at 500 Hz is uncertain by 1.5 rad/s; the fit over
    ``window`` samples (0.02 s at 500 Hz) cuts that about tenfold. It is only a start: the
    identification estimates the first-sample state where the record does not start at rest.
    """
    n = int(min(window, theta.size))
    if n < 2:
        return 0.0, 0.0
    t = np.arange(n) * ts
    deg = 2 if n >= 4 else 1
    A = np.vander(t, deg + 1, increasing=True)
    c = np.linalg.lstsq(A, np.stack([theta[:n], beta[:n]], axis=1), rcond=None)[0]
    return float(c[1, 0]), float(c[1, 1])


def starts_at_rest(u: NDArray[np.float64], theta: NDArray[np.float64], beta: NDArray[np.float64],
                   omega: NDArray[np.float64] | None = None, beta_dot: NDArray[np.float64] | None = None,
                   *, samples: int = REST_SAMPLES, still: float = 0.01) -> bool:
    """True when a record begins with ``samples`` samples of exactly 0 V and no motion.

    No motion: the measured rates are zero (when recorded) and neither angle moves by more than
    ``still`` rad over those samples (a few encoder counts: quantisation and noise, not motion).
    Such a record's history is rest, so its first sample is the model's initial state exactly.
    """
    k = int(min(samples, u.size))
    if k < 2 or np.any(u[:k] != 0.0):
        return False
    for r in (omega, beta_dot):
        if r is not None and np.any(np.abs(r[:k]) > 1e-9):
            return False
    return bool(np.ptp(theta[:k]) <= still and np.ptp(beta[:k]) <= still)


def needs_estimate(experiments: Sequence[object]) -> bool:
    """Whether any of these recordings starts other than at rest (so its first sample is estimated)."""
    for e in experiments:
        if not starts_at_rest(e.u, e.theta, e.beta, e.omega, e.beta_dot):  # type: ignore[attr-defined]
            return True
    return False


def rest_anchored(exp: object, max_samples: int = 250) -> object:
    """A record that starts at rest, with its first-sample state the mean over its 0 V lead-in.

    At rest the state is known to be still (rates 0) and its angles are the same on every lead-in
    sample, so their mean is a better first-sample state than one noisy sample: with 2 mrad of white
    noise a single first sample biased the parameters by 10-100 standard errors, the mean over a
    50-sample lead-in by about 1/7 of that. Quantised noise-free records are unchanged (every lead-in
    sample is equal). Records that do not start at rest are returned as they are.
    """
    import dataclasses

    u = np.asarray(exp.u)  # type: ignore[attr-defined]
    if not starts_at_rest(u, exp.theta, exp.beta, exp.omega, exp.beta_dot):  # type: ignore[attr-defined]
        return exp
    nz = np.flatnonzero(u[:max_samples] != 0.0)
    n = int(nz[0]) if nz.size else int(min(max_samples, u.size))
    th, be = exp.theta[:n], exp.beta[:n]  # type: ignore[attr-defined]
    if np.ptp(th) > 0.02 or np.ptp(be) > 0.02:  # moved during the lead-in: only its still start counts
        n = REST_SAMPLES
    x0 = (float(np.mean(exp.theta[:n])), 0.0, float(np.mean(exp.beta[:n])), 0.0)  # type: ignore[attr-defined]
    if x0 == tuple(exp.x0):  # type: ignore[attr-defined]
        return exp
    return dataclasses.replace(exp, x0=x0)  # type: ignore[type-var]
