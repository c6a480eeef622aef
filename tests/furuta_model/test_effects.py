"""Effect terms: neutral values give exactly the base model; each term does what its docstring says."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, InvalidInputError, simulate
from furuta_model.effects import (EFFECTS, N_FULL, NEUTRAL, EffectStructure, full_vector, simulate_full,
                                  simulate_with_effects)


def _u(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.002
    return 0.4 * np.sin(2 * np.pi * 0.7 * t) + 0.15 * np.sin(2 * np.pi * 2.3 * t + rng.uniform(0, 6))


@settings(max_examples=25, deadline=None)
@given(alpha=st.floats(0.75, 1.0), a=st.floats(-30, -5), b=st.floats(10, 60), gl=st.floats(10, 40),
       d=st.floats(0.1, 2), k=st.floats(0.5, 8), w0=st.floats(-1, 1), b0=st.floats(-0.3, 0.3),
       mem=st.sampled_from([1, 2, 50, None]))
def test_neutral_is_exactly_base(alpha, a, b, gl, d, k, w0, b0, mem):
    p = (alpha, a, b, gl, d, k)
    u = _u(2000)
    x0 = (0.1, w0, b0, -0.2)
    ref = simulate(dict(zip(("alpha", "a", "b", "gl", "d", "k"), p)), u, memory=mem, x0=x0)
    got = simulate_full(full_vector(np.array(p)), u, memory=mem, x0=x0)
    for f in ("theta", "omega", "beta", "beta_dot"):
        np.testing.assert_allclose(getattr(got, f), getattr(ref, f), rtol=0, atol=1e-12)


@pytest.mark.parametrize("ident", sorted(EFFECTS))
def test_each_effect_changes_something_and_neutral_does_not(ident):
    e = EFFECTS[ident]
    u = _u()
    x0 = (0.0, 0.0, 0.05, 0.0)
    ref = simulate(PAPER_PARAMS, u, x0=x0)
    off = simulate_with_effects(PAPER_PARAMS, {ident: e.neutral}, u, x0=x0)
    np.testing.assert_allclose(off.beta, ref.beta, atol=1e-12)
    val = 0.3 if ident == "voltage_saturation" else 0.3 * e.bounds[1]
    on = simulate_with_effects(PAPER_PARAMS, {ident: val}, u, x0=x0)
    assert not on.diverged
    assert np.max(np.abs(on.beta - ref.beta)) > 1e-4


def test_dead_zone_and_saturation_and_delay_semantics():
    u = _u()
    # dead zone larger than the input: nothing moves
    tr = simulate_with_effects(PAPER_PARAMS, {"input_dead_zone": 1.0}, u)
    assert np.all(tr.omega == 0.0)
    # saturation above the input: exactly the base model
    ref = simulate(PAPER_PARAMS, u)
    tr = simulate_with_effects(PAPER_PARAMS, {"voltage_saturation": 5.0}, u)
    np.testing.assert_allclose(tr.theta, ref.theta, atol=1e-12)
    # a whole-sample delay equals shifting the input (held at u[0] before the start)
    tr = simulate_with_effects(PAPER_PARAMS, {"input_delay": 0.006}, u)
    us = np.concatenate([np.full(3, u[0]), u[:-3]])
    np.testing.assert_allclose(tr.theta, simulate(PAPER_PARAMS, us).theta, atol=1e-9)
    # a half-sample delay is the average of the neighbouring whole-sample inputs
    tr = simulate_with_effects(PAPER_PARAMS, {"input_delay": 0.001}, u)
    uh = 0.5 * (u + np.concatenate([[u[0]], u[:-1]]))
    np.testing.assert_allclose(tr.theta, simulate(PAPER_PARAMS, uh).theta, atol=1e-9)


def test_sensor_offset_only_shifts_measurement():
    u = _u()
    ref = simulate(PAPER_PARAMS, u, x0=(0, 0, 0.1, 0))
    tr = simulate_with_effects(PAPER_PARAMS, {"beta_sensor_offset": 0.03}, u, x0=(0, 0, 0.13, 0))
    np.testing.assert_allclose(tr.beta, ref.beta + 0.03, atol=1e-12)
    np.testing.assert_allclose(tr.theta, ref.theta, atol=1e-12)


def test_input_offset_equals_shifted_input():
    u = _u()
    tr = simulate_with_effects(PAPER_PARAMS, {"input_offset": 0.05}, u)
    np.testing.assert_allclose(tr.theta, simulate(PAPER_PARAMS, u + 0.05).theta, atol=1e-12)


def test_arm_friction_is_stable_for_large_friction():
    u = _u()
    tr = simulate_with_effects(PAPER_PARAMS, {"arm_coulomb_friction": 1.0}, u * 3)
    assert not tr.diverged and np.all(np.isfinite(tr.omega))


def test_replace_coupling_zeroes_k():
    p = full_vector(PAPER_PARAMS, {"arm_acceleration_coupling": 1.0}, replace_coupling=True)
    assert p[5] == 0.0 and p.shape == (N_FULL,)


def _prepared(u_list, th, be, x0):
    n = max(len(u) for u in u_list)
    U = np.zeros((len(u_list), n))
    Yth = np.zeros_like(U)
    Ybe = np.zeros_like(U)
    for i, u in enumerate(u_list):
        U[i, :len(u)] = u
        Yth[i, :len(u)] = th[i]
        Ybe[i, :len(u)] = be[i]
    return SimpleNamespace(U=U, lengths=np.array([len(u) for u in u_list]), Yth=Yth, Ybe=Ybe,
                           X0=np.asarray(x0, float), start=np.full(len(u_list), 250), ts=0.002, memory=50,
                           weights=(1.0, 3.0))


def test_structure_cost_matches_simulation_and_is_zero_at_truth():
    s = EffectStructure(["arm_coulomb_friction", "input_delay"])
    x = s.initial_guess(PAPER_PARAMS.to_array(), {"arm_coulomb_friction": 0.1, "input_delay": 0.005})
    us = [_u(2000, 1), _u(1500, 2)]
    x0 = [(0, 0, 0.02, 0), (0.1, 0, 0, 0)]
    trs = [s.predict(x, SimpleNamespace(u=u, ts=0.002, x0=x0i)) for u, x0i in zip(us, x0)]
    data = _prepared(us, [t.theta for t in trs], [t.beta for t in trs], x0)
    c = s.cost(np.vstack([x, x + 0.01, x * np.nan]), data)
    assert c.shape == (3, 2)
    assert np.all(c[0] == 0.0) and np.all(c[1] > 0) and np.all(np.isinf(c[2]))
    # matches a direct simulation cost of the perturbed vector
    tr = s.predict(x + 0.01, SimpleNamespace(u=us[0], ts=0.002, x0=x0[0]))
    direct = np.sum((trs[0].theta[250:] - tr.theta[250:]) ** 2) + 3 * np.sum((trs[0].beta[250:] - tr.beta[250:]) ** 2)
    assert math.isclose(c[1, 0], direct, rel_tol=1e-9)
    assert s.base_params(x).k == PAPER_PARAMS.k
    assert set(s.to_dict(x)) == set(s.param_names)


def test_structure_bad_inputs():
    with pytest.raises(InvalidInputError, match="unknown effect"):
        EffectStructure(["no_such_effect"])
    with pytest.raises(InvalidInputError, match="twice"):
        EffectStructure(["input_delay", "input_delay"])
    s = EffectStructure(["input_delay"])
    with pytest.raises(InvalidInputError, match="entries"):
        s.expand(np.zeros(3))
    with pytest.raises(InvalidInputError, match="u_sat"):
        bad = np.r_[PAPER_PARAMS.to_array(), NEUTRAL[6:]]
        bad[10] = 0.0
        simulate_full(bad, _u())


def test_structure_replace_coupling_drops_k():
    s = EffectStructure(["arm_acceleration_coupling"], replace_coupling=True)
    assert "k" not in s.param_names and s.bounds.shape == (6, 2)


def test_effect_structure_plugs_into_identification():
    from furuta_model.discrepancy import planted_experiments
    from furuta_model.identification import IdentificationConfig, identify
    from furuta_model.structure import ModelStructure, SupportsTrajectories

    s = EffectStructure(["pendulum_coulomb_friction"])
    assert isinstance(s, ModelStructure) and isinstance(s, SupportsTrajectories)
    ex = planted_experiments(PAPER_PARAMS, {"pendulum_coulomb_friction": 0.3}, n_experiments=3, duration=6.0, seed=2)
    cfg = IdentificationConfig(seed=0, population=12, iterations=15, restarts=0)
    bounds = {n: (v * 0.9, v * 1.1) if v > 0 else (v * 1.1, v * 0.9) for n, v in PAPER_PARAMS.as_dict().items()}
    res = identify(ex[:2], ex[2:], cfg.replace(bounds=bounds), structure=s)
    assert res.named_params["c_pend"] == pytest.approx(0.3, rel=0.05)
    assert res.summary("test")["beta_fit"] > 98


def test_cost_only_loop_is_the_trajectory_loop():
    """_kernels_ext._cost_run is the trajectory loop _run with its stores compiled out (one inlined
    _loop), not a copy: the same cost bit for bit, every effect term on, M = 50 and full memory, and
    inf for a diverging run."""
    from furuta_model import _kernels_ext as kx

    x = full_vector(PAPER_PARAMS.to_array(), {"arm_coulomb_friction": 0.05, "pendulum_coulomb_friction": 0.02,
                                              "arm_acceleration_coupling": 0.01, "centrifugal_term": 0.01,
                                              "pendulum_reaction_on_arm": 0.01, "input_delay": 0.003,
                                              "input_offset": 0.02, "gravity_offset": 0.01})
    u = _u(3000, 4)
    n = u.size
    yth = np.sin(np.arange(n) * 0.01)
    ybe = np.cos(np.arange(n) * 0.013)
    bad = x.copy()
    bad[1] = 50.0  # an unstable arm pole: diverges (params_valid is not asked here)
    for p in (x, bad):
        for mem in (50, 0):
            outs = [np.empty(n) for _ in range(4)]
            full = kx._run(p, u, n, 0.002, mem, 0.0, 0.1, 0.2, 0.0, yth, ybe, 250, 1.0, 3.0, 2, *outs)
            cost = kx._cost_run(p, u, n, 0.002, mem, 0.0, 0.1, 0.2, 0.0, yth, ybe, 250, 1.0, 3.0)
            assert cost == full
            assert math.isfinite(cost) == (p is x)
