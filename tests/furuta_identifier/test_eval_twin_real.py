"""scripts/eval_twin_real.py's diagnostic (--self-data, --true-start): the model's own closed loop in
place of a run's angles, and y(t | t - H) from its true state, on a planted physical run."""
from __future__ import annotations

import importlib.util
import math
import pathlib
import sys

import numpy as np

from furuta_model import protocols as P
from furuta_model.io.results import IdentifiedModel
from furuta_model.metrics import fit_percent
from furuta_model.streaming import HorizonPredictor

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "furuta_model"))
from test_protocols_horizon import CTRL, EFFECTS, TRUTH, _planted, _structure  # noqa: E402


def _script():
    spec = importlib.util.spec_from_file_location("eval_twin_real", REPO / "scripts" / "eval_twin_real.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _model(truth: dict) -> IdentifiedModel:
    s = P.ClosedLoop(structure=_structure())
    full = s.full_vector(s.x_init(truth))
    return IdentifiedModel("physical", dict(zip(P.PHYS_NAMES, map(float, full))), tuple(EFFECTS), 0.002, None)


def test_self_data_is_the_models_closed_loop_and_the_true_start_predicts_it_exactly() -> None:
    ev = _script()
    exp = _planted(8, 1500, dict(TRUTH, gl=110.0))  # the "machine": another model
    model = _model(TRUTH)
    k0 = 250
    s, truth = ev._self_data(model, exp, CTRL, k0, 0.0)
    assert np.array_equal(s.theta[:k0], exp.theta[:k0]) and np.isnan(truth[:k0]).all()
    assert np.max(np.abs(s.beta[k0:] - exp.beta[k0:])) > 1e-3  # replaced: a real comparison
    row = ev._true_start_row(model, s, CTRL, truth, k0 + 1, 50)
    assert row["true_start.theta_fit"] > 100 - 1e-6 and row["true_start.beta_fit"] > 100 - 1e-6
    hp = HorizonPredictor(model, horizon=50, window=100, controller=CTRL)
    th, be, n, _ = ev.stream(hp, s)
    sl = slice(k0 + 150, s.n)  # windows wholly inside the simulated part
    assert n == s.n and fit_percent(s.beta[sl], be[sl], transient=0) > 99.99


def test_quantised_self_data_sits_on_the_encoder_grid() -> None:
    ev = _script()
    q = 2 * math.pi / 2048
    s, truth = ev._self_data(_model(TRUTH), _planted(9, 1000), CTRL, 250, q)
    np.testing.assert_allclose(np.round(s.theta[250:] / q) * q, s.theta[250:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.round((s.beta[250:] - math.pi) / q) * q, s.beta[250:] - math.pi, rtol=0, atol=1e-12)
    assert np.max(np.abs(s.beta[250:] - truth[250:, 2])) <= q / 2 + 1e-12
