"""The window's state fit (furuta_model.state_fit): sensitivities and steps on runs whose answer is known."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model.state_fit import FD_STEP, fd_jacobian, gauss_newton_step, normal_matrix


def _linear(M: np.ndarray, n: int):
    """A run whose angles are linear in the start vector: theta = M[:n] z, beta = M[n:] z."""
    return lambda z: (M[:n] @ z, M[n:] @ z)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 12))
def test_one_step_solves_a_linear_window(seed: int, n: int) -> None:
    """On a run linear in the start state, the forward differences are the matrix and one damped
    Gauss-Newton step lands on the least-squares start (the damping 1e-6 is all that is left)."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(2 * n, 4))
    run = _linear(M, n)
    z_true = rng.normal(size=4)
    y = M @ z_true
    z0 = z_true + rng.normal(scale=0.1, size=4)
    th, be = run(z0)
    J = fd_jacobian(run, z0, th, be, FD_STEP)
    np.testing.assert_allclose(J, M, rtol=1e-7, atol=1e-7)
    dz = gauss_newton_step(normal_matrix(J), J.T @ (y - np.concatenate([th, be])))
    np.testing.assert_allclose(z0 + dz, z_true, atol=1e-5)


def test_prior_weights_pull_the_step_and_failures_say_none() -> None:
    """A prior's weight on the diagonal shrinks its entry's step; a failed run or a singular or
    non-finite system gives None (the callers stop there)."""
    n = 5
    M = np.vstack([np.eye(4)[:, :], np.zeros((2 * n - 4, 4))])
    J = fd_jacobian(_linear(M, n), np.zeros(4), *_linear(M, n)(np.zeros(4)), FD_STEP)
    g = J.T @ np.r_[np.ones(4), np.zeros(2 * n - 4)]
    free = gauss_newton_step(normal_matrix(J), g)
    held = gauss_newton_step(normal_matrix(J, np.array([0.0, 0.0, 0.0, 1e6])), g)
    assert abs(free[3] - 1.0) < 1e-5 and abs(held[3]) < 1e-5 and np.allclose(held[:3], free[:3])
    assert fd_jacobian(lambda z: None, np.zeros(4), np.zeros(n), np.zeros(n), FD_STEP) is None
    assert gauss_newton_step(np.full((4, 4), np.nan), np.ones(4)) is None
