"""Parameter uncertainty: the sandwich covariance against the analytic one, and the result fields."""
from __future__ import annotations

import numpy as np
import pytest

from furuta_model.generate import generate_paper_experiments
from furuta_model.identification import IdentificationConfig, identify
from furuta_model.io.results import result_to_dict
from furuta_model.uncertainty import from_jacobian, from_samples, tradeoffs


def test_linear_least_squares_gets_its_textbook_covariance() -> None:
    rng = np.random.default_rng(3)
    m, d = 4000, 3
    A = rng.normal(size=(m, d)) * np.array([1.0, 100.0, 0.01])
    x = np.array([1.0, -2.0, 3.0])
    sigma = 0.1
    y = A @ x + rng.normal(0, sigma, m)
    xh = np.linalg.lstsq(A, y, rcond=None)[0]
    r = y - A @ xh
    u = from_jacobian(-A, r, np.zeros(m, dtype=np.int64), ("p", "q", "s"), xh, d)
    s2 = float(r @ r) / (m - d)
    want = np.sqrt(np.diag(s2 * np.linalg.inv(A.T @ A)))
    np.testing.assert_allclose(u.std, want, rtol=1e-6)
    assert u.corr.shape == (3, 3) and np.allclose(u.corr, u.corr.T) and np.allclose(np.diag(u.corr), 1.0)


def test_nuisance_columns_widen_the_parameter_errors() -> None:
    rng = np.random.default_rng(4)
    m = 2000
    a = rng.normal(size=m)
    J = np.column_stack([a, a + 0.1 * rng.normal(size=m)])  # a nuisance nearly collinear with the parameter
    r = rng.normal(0, 0.1, m)
    alone = from_jacobian(J[:, :1], r, np.zeros(m, dtype=np.int64), ("p",), np.array([1.0]), 1)
    both = from_jacobian(J, r, np.zeros(m, dtype=np.int64), ("p",), np.array([1.0]), 1)
    assert both.std[0] > 5 * alone.std[0]


def test_tradeoffs_and_bootstrap_summary() -> None:
    rng = np.random.default_rng(5)
    z = rng.normal(size=200)
    S = np.column_stack([1 + 0.01 * z, 2 - 0.02 * z + 1e-4 * rng.normal(size=200), 3 + 0.01 * rng.normal(size=200)])
    u = from_samples(S, ("a", "b", "c"), np.array([1.0, 2.0, 3.0]))
    assert u.method == "bootstrap" and u.details["samples"] == 200
    t = tradeoffs(u)
    assert t and t[0][:2] == ("a", "b") and t[0][2] < -0.99


@pytest.fixture(scope="module")
def result():
    exps = generate_paper_experiments(duration=8.0, seed=3)
    return identify(exps[:5], exps[5:], IdentificationConfig(seed=2, population=15, iterations=30))


def test_result_json_carries_the_uncertainty_block(result) -> None:
    d = result_to_dict(result)["uncertainty"]
    assert d["method"] == "jacobian" and d["names"] == ["alpha", "a", "b", "gl", "d", "k"]
    assert all(np.isfinite(v) and v > 0 for v in d["std"].values()) and len(d["std"]) == 6
    C = np.array(d["corr"])
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.allclose(np.diag(C), 1.0)
    assert np.all(np.abs(C) <= 1.0)
    # the servo ridge: a and b trade off, as the paper's Table I values do
    assert C[1, 2] < -0.9


def test_report_shows_the_errors_and_the_trade_off(result) -> None:
    from furuta_identifier.report import render_markdown

    md = render_markdown(result, figures=())
    assert "± std" in md and "Correlation of the estimates" in md and "Trade-offs: a and b" in md


def test_bootstrap_over_experiments() -> None:
    exps = generate_paper_experiments(duration=6.0, seed=5)
    r = identify(exps[:5], [], IdentificationConfig(seed=1, population=12, iterations=20, uncertainty="bootstrap",
                                                     bootstrap_samples=4))
    u = r.uncertainty
    assert u.method == "bootstrap" and u.details["samples"] == 4
    assert set(u.details["jacobian_std"]) == set(u.names)
    assert np.all(np.isfinite(u.std))
