"""GL weights and the GL derivative (Eq. 3-4)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import binom

from furuta_model import InvalidInputError, gl_derivative, gl_weights


@given(alpha=st.floats(0.05, 1.95), n=st.integers(1, 80))
@settings(max_examples=60, deadline=None)
def test_weights_are_signed_binomials(alpha, n):
    g = gl_weights(alpha, n)
    j = np.arange(n)
    np.testing.assert_allclose(g, (-1.0) ** j * binom(alpha, j), rtol=1e-10, atol=1e-14)


@given(alpha=st.floats(0.05, 0.999))
@settings(max_examples=30, deadline=None)
def test_partial_sums_decrease_to_zero(alpha):
    # sum_j g_j = (1 - 1)^alpha = 0: the partial sums fall monotonically toward 0 for 0 < alpha < 1.
    s = np.cumsum(gl_weights(alpha, 2000))
    assert np.all(np.diff(s) <= 1e-15)
    assert 0 < s[-1] < s[10]


def test_alpha_one_is_backward_difference():
    x = np.array([0.0, 1.0, 4.0, 9.0, 16.0])
    np.testing.assert_allclose(gl_derivative(x, 1.0, 0.5), [0.0, 2.0, 6.0, 10.0, 14.0])


def test_short_memory_truncates():
    x = np.ones(10)
    full = gl_derivative(x, 0.5, 1.0)
    short = gl_derivative(x, 0.5, 1.0, memory=3)
    g = gl_weights(0.5, 3)
    assert short[-1] == pytest.approx(g.sum())
    assert full[-1] == pytest.approx(gl_weights(0.5, 10).sum())


@pytest.mark.parametrize("kw, name", [({"memory": 0}, "memory"), ({"memory": 2.5}, "memory")])
def test_bad_memory(kw, name):
    with pytest.raises(InvalidInputError, match=name):
        gl_derivative(np.ones(4), 0.5, 1.0, **kw)


def test_bad_ts_and_n():
    with pytest.raises(InvalidInputError, match="ts"):
        gl_derivative(np.ones(4), 0.5, 0.0)
    with pytest.raises(InvalidInputError, match="n"):
        gl_weights(0.5, 0)
    assert math.isclose(gl_weights(0.5, 1)[0], 1.0)
