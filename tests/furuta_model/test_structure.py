"""ModelStructure protocol, PreparedData packing, PaperStructure and multiple shooting."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, Experiment, batch_cost, simulate
from furuta_model.errors import InvalidInputError
from furuta_model.structure import (
    ModelStructure, MultipleShooting, PaperStructure, PreparedData, SupportsTrajectories, batch_outputs,
    measured_rates, multiple_shooting,
)

TS = 0.002


def make_exp(name: str, n: int = 3000, amp: float = 0.5, f: float = 0.7, params=PAPER_PARAMS,
             x0=(0.0, 0.0, 0.0, 0.0), q: float = 0.0) -> Experiment:
    t = np.arange(n) * TS
    u = amp * np.sin(2 * np.pi * f * t) + 0.3 * amp * np.sin(2 * np.pi * 2.3 * f * t)
    tr = simulate(params, u, ts=TS, x0=x0)
    th, be = tr.theta, tr.beta
    if q:
        th, be = np.round(th / q) * q, np.round(be / q) * q
    return Experiment(name, TS, u, th, be, tr.omega, tr.beta_dot, x0)


class PredictOnly:
    """A structure with only the required protocol methods (no trajectories fast path)."""

    name = "predict-only"
    param_names = PaperStructure.param_names

    def __init__(self) -> None:
        self._p = PaperStructure()
        self.bounds = self._p.bounds

    def cost(self, X, data, x0=None):
        return self._p.cost(X, data, x0)

    def predict(self, x, exp, x0=None, *, memory=50):
        return self._p.predict(x, exp, x0, memory=memory)

    def to_dict(self, x):
        return self._p.to_dict(x)

    def base_params(self, x):
        return self._p.base_params(x)


@pytest.fixture(scope="module")
def data() -> PreparedData:
    exps = [make_exp("a", 3000, 0.5, 0.7), make_exp("b", 2500, 0.4, 1.1), make_exp("c", 2000, 0.3, 0.4)]
    return PreparedData.from_experiments(exps)


def test_prepared_data_packs_experiments(data: PreparedData) -> None:
    assert data.U.shape == (3, 3000) and data.Yth.shape == (3, 3000)
    assert data.lengths.tolist() == [3000, 2500, 2000]
    assert data.start.tolist() == [250, 250, 250]
    assert data.names == ("a", "b", "c")
    assert np.all(data.U[1, 2500:] == 0)
    assert data.n_counted.tolist() == [2750, 2250, 1750]
    sub = data.subset([2, 0])
    assert sub.names == ("c", "a") and sub.lengths.tolist() == [2000, 3000]
    tr = data.truncate(1000)
    assert tr.lengths.tolist() == [1000, 1000, 1000] and tr.experiments[0].n == 1000


def test_prepared_data_errors() -> None:
    e = make_exp("a", 1000)
    with pytest.raises(InvalidInputError, match="empty"):
        PreparedData.from_experiments([])
    other = Experiment("b", 0.001, e.u, e.theta, e.beta)
    with pytest.raises(InvalidInputError, match="sample period"):
        PreparedData.from_experiments([e, other])
    with pytest.raises(InvalidInputError, match="transient"):
        PreparedData.from_experiments([make_exp("short", 200)])
    with pytest.raises(InvalidInputError, match="w_theta"):
        PreparedData.from_experiments([e], w_theta=-1)


def test_paper_structure_is_a_structure(data: PreparedData) -> None:
    s = PaperStructure()
    assert isinstance(s, ModelStructure) and isinstance(s, SupportsTrajectories)
    assert isinstance(PredictOnly(), ModelStructure)
    assert s.to_dict(PAPER_PARAMS.to_array()) == PAPER_PARAMS.as_dict()
    assert s.base_params(PAPER_PARAMS.to_array()) == PAPER_PARAMS
    pickle.loads(pickle.dumps(s))


def test_cost_matches_public_batch_cost(data: PreparedData) -> None:
    rng = np.random.default_rng(0)
    X = PAPER_PARAMS.to_array() * (1 + 0.02 * rng.standard_normal((7, 6)))
    X[0] = PAPER_PARAMS.to_array()
    c = PaperStructure().cost(X, data)
    ref = batch_cost(X, [e.u for e in data.experiments], [e.theta for e in data.experiments],
                     [e.beta for e in data.experiments], start=250)
    np.testing.assert_allclose(c, ref, rtol=1e-12, atol=1e-300)
    assert c.shape == (7, 3) and np.all(c[0] < 1e-20)


def test_cost_inf_for_unphysical(data: PreparedData) -> None:
    X = np.tile(PAPER_PARAMS.to_array(), (2, 1))
    X[1, 1] = 1.0  # a > 0: unstable servo
    c = PaperStructure().cost(X, data)
    assert np.all(np.isfinite(c[0])) and np.all(np.isinf(c[1]))
    th, be = PaperStructure().trajectories(X, data)
    assert np.all(np.isnan(th[1])) and np.all(np.isfinite(th[0, 0]))


def test_trajectories_agree_with_predict_and_cost(data: PreparedData) -> None:
    s = PaperStructure()
    x = PAPER_PARAMS.to_array() * 1.01
    th, be = batch_outputs(s, x[None], data)
    th2, be2 = batch_outputs(PredictOnly(), x[None], data)  # fallback through predict
    np.testing.assert_allclose(th, th2, equal_nan=True)
    np.testing.assert_allclose(be, be2, equal_nan=True)
    cost = 0.0
    for e in range(3):
        n = int(data.lengths[e])
        assert np.all(np.isnan(th[0, e, n:]))
        cost = np.sum((data.Yth[e, 250:n] - th[0, e, 250:n]) ** 2) + 3 * np.sum((data.Ybe[e, 250:n] - be[0, e, 250:n]) ** 2)
        np.testing.assert_allclose(cost, s.cost(x[None], data)[0, e], rtol=1e-9)


def test_x0_per_set(data: PreparedData) -> None:
    s = PaperStructure()
    x = PAPER_PARAMS.to_array()
    X0 = np.zeros((2, 3, 4))
    X0[1, :, 2] = 0.01
    c = s.cost(np.tile(x, (2, 1)), data, X0)
    assert np.all(c[0] < 1e-20) and np.all(c[1] > 1e-3)
    with pytest.raises(InvalidInputError, match="x0"):
        s.cost(np.tile(x, (2, 1)), data, np.zeros((3, 3, 4)))


@settings(max_examples=15, deadline=None)
@given(h=st.integers(2, 1200), rel=st.floats(-0.05, 0.05))
def test_multiple_shooting_is_exact_at_truth_and_consistent(h: int, rel: float) -> None:
    """Noise-free data: zero cost at the truth for any horizon; predict == trajectories == cost."""
    e = make_exp("a", 1500, 0.6, 0.9)
    d = PreparedData.from_experiments([e])
    s = PaperStructure(horizon=h)
    x = PAPER_PARAMS.to_array()
    assert s.cost(x[None], d)[0, 0] < 1e-20
    y = x * (1 + rel)
    tr = s.predict(y, e, memory=50)
    th, be = s.trajectories(y[None], d)
    np.testing.assert_allclose(tr.beta, be[0, 0], rtol=0, atol=1e-12)
    c = np.sum((e.theta[250:] - tr.theta[250:]) ** 2) + 3 * np.sum((e.beta[250:] - tr.beta[250:]) ** 2)
    np.testing.assert_allclose(s.cost(y[None], d)[0, 0], c, rtol=1e-9, atol=1e-15)


def test_multiple_shooting_resets_the_pendulum() -> None:
    """A wrong initial beta spoils the whole free run but only the first segment under multiple shooting."""
    e = make_exp("a", 3000, 0.3, 0.6)
    wrong = Experiment(e.name, e.ts, e.u, e.theta, e.beta, e.omega, e.beta_dot, (0.0, 0.0, 0.05, 0.0))
    free = PaperStructure().predict(PAPER_PARAMS.to_array(), wrong)
    ms = PaperStructure(horizon=500).predict(PAPER_PARAMS.to_array(), wrong)
    assert np.max(np.abs(free.beta[2000:] - e.beta[2000:])) > 1e-3
    np.testing.assert_allclose(ms.beta[500:], e.beta[500:], atol=1e-12)
    assert multiple_shooting(PaperStructure(), 300).name.endswith("(H=300)")
    with pytest.raises(InvalidInputError, match="horizon"):
        PaperStructure(horizon=1)


def test_generic_multiple_shooting_wrapper() -> None:
    e = make_exp("a", 2100, 0.6, 0.9)
    d = PreparedData.from_experiments([e])
    w = multiple_shooting(PredictOnly(), 500)
    assert isinstance(w, MultipleShooting) and isinstance(w, ModelStructure)
    x = PAPER_PARAMS.to_array() * 1.02
    c = w.cost(x[None], d)
    tr = w.predict(x, e)
    th, be = w.trajectories(x[None], d)
    assert tr.beta.shape == (2100,)
    np.testing.assert_allclose(tr.beta, be[0, 0], atol=1e-12)
    ref = np.sum((e.theta[250:] - tr.theta[250:]) ** 2) + 3 * np.sum((e.beta[250:] - tr.beta[250:]) ** 2)
    np.testing.assert_allclose(c[0, 0], ref, rtol=1e-9)
    pickle.loads(pickle.dumps(w))


def test_measured_rates_smooth_quantised_angles() -> None:
    q = 2 * np.pi / 2048
    e = make_exp("a", 2000, 0.5, 0.7, q=q)
    bare = Experiment(e.name, e.ts, e.u, e.theta, e.beta)
    om, bd = measured_rates(bare)
    assert np.median(np.abs(bd[20:-20] - e.beta_dot[20:-20])) < 0.1
    om2, bd2 = measured_rates(e)
    assert om2 is e.omega and bd2 is e.beta_dot


@pytest.mark.parametrize("memory", [50, None])
def test_paper_structure_is_the_effect_family_with_every_effect_neutral(memory) -> None:
    """One structure family: PaperStructure is EffectStructure([]) (every effect neutral, the paper's
    k omega cos beta), run by the paper's kernels; those give the augmented kernel's neutral run bit for
    bit (theta, omega, beta; beta_dot to rounding), so the fast path is a speed choice only. Noisy
    measurements, a start away from rest, M = 50 and full memory; an unphysical set stays inf / NaN."""
    from furuta_model import _kernels_ext as kx
    from furuta_model.effects import EffectStructure, full_vector, simulate_full

    rng = np.random.default_rng(7)
    exps = []
    for i, n in enumerate((2600, 1900)):
        u = np.clip(np.cumsum(rng.standard_normal(n)) * 0.15, -4, 4)
        x0 = (0.05 * i, 0.0, 0.4 - 0.3 * i, 0.5)
        tr = simulate(PAPER_PARAMS, u, ts=TS, x0=x0)
        exps.append(Experiment(f"r{i}", TS, u, tr.theta + 0.002 * rng.standard_normal(n),
                               tr.beta + 0.002 * rng.standard_normal(n), None, None, x0))
    d = PreparedData.from_experiments(exps, memory=memory)
    X = PAPER_PARAMS.to_array() * (1 + 0.03 * rng.standard_normal((9, 6)))
    X[4, 1] = 2.0  # unphysical: an unstable arm pole
    paper, family = PaperStructure(), EffectStructure([])
    assert isinstance(paper, EffectStructure) and paper.is_paper and family.is_paper and paper.effects == ()
    assert not EffectStructure(["input_delay"]).is_paper and not EffectStructure([], replace_coupling=True).is_paper
    assert family.name == paper.name == "paper" and family.param_names == paper.param_names
    # the augmented kernels on the neutral extended vectors: what EffectStructure([]) ran before
    P = np.ascontiguousarray(family.expand(X))
    from furuta_model.initial_state import pre_sample_states

    X0 = pre_sample_states(P, d.x0_batch(len(X)), d.U[:, 0], d.ts)
    m = 0 if memory is None else memory
    c_ext = np.empty((len(X), 2))
    kx.batch_cost_ext(P, d.U, d.lengths, X0, d.Yth, d.Ybe, d.start, d.ts, m, 1.0, 3.0, c_ext)
    th_ext, be_ext = (np.full((len(X), 2, d.U.shape[1]), np.nan) for _ in range(2))
    kx.batch_outputs_ext(P, d.U, d.lengths, X0, d.ts, m, th_ext, be_ext)
    for s in (paper, family):
        c = s.cost(X, d)
        np.testing.assert_array_equal(c, c_ext)
        assert np.isinf(c[4]).all() and np.isfinite(np.delete(c, 4, axis=0)).all()
        th, be = s.trajectories(X, d)
        np.testing.assert_array_equal(th, th_ext)
        np.testing.assert_array_equal(be, be_ext)
        assert np.isnan(th[4]).all()
        tr = s.predict(X[0], exps[0], memory=memory)
        ref = simulate_full(full_vector(X[0]), exps[0].u, ts=TS, memory=memory,
                            x0=pre_sample_states(X[:1], np.array([[exps[0].x0]]), exps[0].u[:1], TS)[0, 0])
        for f in ("theta", "omega", "beta"):
            np.testing.assert_array_equal(getattr(tr, f), getattr(ref, f))
        np.testing.assert_allclose(tr.beta_dot, ref.beta_dot, rtol=1e-14, atol=1e-14)
    # an effect switched on leaves the paper's kernels: the structure then differs from the paper's
    on = EffectStructure(["pendulum_coulomb_friction"])
    assert not np.array_equal(on.cost(np.c_[X, np.full(len(X), 0.2)], d)[0], c_ext[0])
