"""The simulator's Node-free engine: command contract (clamp, NaN, timeout), sensors, config checks."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, InvalidInputError, Stepper
from furuta_sim_node.engine import SimConfig, SimEngine


@settings(max_examples=50, deadline=None)
@given(cmds=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(float("nan"))),
                     min_size=1, max_size=40),
       limit=st.floats(0.1, 20.0))
def test_applied_voltage_is_clamped_last_valid_command(cmds, limit) -> None:
    eng = SimEngine(SimConfig(voltage_limit=limit, command_timeout=100.0))
    last = 0.0
    for c in cmds:
        ok, _ = eng.command(c)
        assert ok == math.isfinite(c)
        if math.isfinite(c):
            last = max(-limit, min(limit, c))
        out, _ = eng.step()
        assert out.u == last and abs(out.u) <= limit
        assert all(math.isfinite(v) for v in (out.theta, out.beta, out.omega, out.beta_dot))


def test_steps_equal_the_core_stepper_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, 300)
    eng = SimEngine(SimConfig(memory=30, beta0=0.2, theta0=0.1))
    ref = Stepper(PAPER_PARAMS, ts=0.002, memory=30, x0=(0.1, 0, 0.2, 0))
    for v in u:
        eng.command(v)
        out, _ = eng.step()
        assert (out.theta, out.omega, out.beta, out.beta_dot) == ref.step(v)


def test_timeout_warns_once_and_applies_zero() -> None:
    eng = SimEngine(SimConfig(command_timeout=0.01))  # 5 samples at 500 Hz
    eng.command(1.0)
    us, warnings = [], []
    for _ in range(12):
        out, w = eng.step()
        us.append(out.u)
        warnings.append(w)
    assert us[:6] == [1.0] * 6 and set(us[6:]) == {0.0}
    assert sum(w is not None for w in warnings) == 1 and "command_timeout" in next(w for w in warnings if w)
    eng.command(float("nan"))  # a rejected command does not refresh the timeout
    assert eng.step()[0].u == 0.0
    eng.command(0.5)
    assert eng.step()[0].u == 0.5


def test_noise_and_quantisation_touch_only_the_measurement() -> None:
    clean = SimEngine(SimConfig())
    noisy = SimEngine(SimConfig(noise_std=0.01, encoder_counts=2048, seed=3))
    again = SimEngine(SimConfig(noise_std=0.01, encoder_counts=2048, seed=3))
    q = 2 * math.pi / 2048
    for k in range(200):
        for e in (clean, noisy, again):
            e.command(0.5 * math.sin(k / 20))
        a, b, c = clean.step()[0], noisy.step()[0], again.step()[0]
        assert b == c  # same seed, same measurement
        assert b.omega == a.omega and b.beta_dot == a.beta_dot  # the state itself is untouched
        assert abs(b.theta / q - round(b.theta / q)) < 1e-9
        assert abs(b.beta - a.beta) < 0.06


def test_reset_and_live_model_change() -> None:
    eng = SimEngine(SimConfig())
    for _ in range(100):
        eng.command(0.5)
        eng.step()
    st = eng._last_state
    eng.reconfigure(SimConfig(gl=30.0))
    out, _ = eng.step()
    # the new model continues from the current state (time continues, no jump)
    assert out.k == 100 and abs(out.theta - st[0]) < 0.01 and abs(out.beta - st[2]) < 0.01
    eng.reset()
    assert eng.k == 0 and eng.step()[0].theta == 0.0


@pytest.mark.parametrize("blocks", [False, True])
def test_live_model_change_hands_over_the_old_models_next_pendulum_state_bit_for_bit(blocks) -> None:
    """The first sample after a parameter change carries beta and beta_dot as the old model computed
    them (its step of the previous sample), exactly: the stepper's own state, not a recomputation
    (Eq. 10-11 written out again with libm's sin/cos differed in about half the samples)."""
    mode = "lockstep" if blocks else "realtime"
    u = 3.0 * np.sin(np.arange(400) / 17.0)
    ref = SimEngine(SimConfig(mode=mode))
    outs = [ref.step_block([v])[0][0] if blocks else (ref.command(v), ref.step()[0])[1] for v in u]
    for k in range(300, 312):
        eng = SimEngine(SimConfig(mode=mode))
        if blocks:
            eng.step_block(u[:k])
        else:
            for v in u[:k]:
                eng.command(v)
                eng.step()
        eng.reconfigure(replace(eng.config, gl=30.0, d=0.5))
        eng.command(u[k])
        a, b = outs[k], eng.step()[0]
        assert b.k == a.k == k
        assert (b.beta, b.beta_dot) == (a.beta, a.beta_dot)
        assert b.omega != a.omega  # the servo is the new model's (its history restarts)
        eng.command(u[k + 1])
        assert eng.step()[0].beta_dot != outs[k + 1].beta_dot  # the pendulum too from the next sample on


@pytest.mark.parametrize("kw, match", [
    ({"a": 1.0}, "a must be negative"), ({"b": -1.0}, "b must be positive"), ({"memory": -1}, "memory"),
    ({"memory": 2.5}, "memory"), ({"voltage_limit": 0.0}, "voltage_limit"), ({"command_timeout": -1.0}, "command_timeout"),
    ({"noise_std": -0.1}, "noise_std"), ({"encoder_counts": -5}, "encoder_counts"), ({"rate_hz": 0.0}, "rate_hz"),
    ({"mode": "fast"}, "mode"), ({"alpha": float("nan")}, "alpha must be finite"), ({"seed": -1}, "seed"),
    ({"theta0": True}, "theta0 must be a number"), ({"memory": "long"}, "memory"), ({"model": 3}, "model"),
    ({"model": "/nonexistent/result.json"}, "model: cannot read")])
def test_invalid_config_names_the_parameter(kw, match) -> None:
    with pytest.raises(InvalidInputError, match=match):
        SimConfig.from_mapping(kw)
    with pytest.raises(InvalidInputError, match="unknown simulator parameters"):
        SimConfig.from_mapping({"speed": 1.0})


def test_step_block_is_the_compiled_simulation_bit_for_bit_and_keeps_the_command_contract() -> None:
    """Blocks (open loop) give simulate()'s samples exactly, velocities included, whatever the block
    boundaries; clamping and NaN rejection apply per sample as in step(); a reset starts over."""
    from furuta_model import simulate

    rng = np.random.default_rng(3)
    u = 0.8 * rng.standard_normal(700)
    u[100], u[101], u[400] = np.nan, 30.0, -np.inf
    cfg = SimConfig(mode="lockstep", voltage_limit=5.0, encoder_counts=2048, beta0=0.2, memory=50)
    eng = SimEngine(cfg)
    outs = []
    for a, b in ((0, 7), (7, 300), (300, 301), (301, 700)):  # a block shorter than the memory too
        got, warnings = eng.step_block(u[a:b])
        outs += got
    one = SimEngine(cfg)  # the contract, one sample at a time
    want_u = []
    for v in u:
        one.command(v)
        want_u.append(one.step()[0].u)
    applied = np.array([o.u for o in outs])
    np.testing.assert_array_equal(applied, want_u)
    assert applied[100] == applied[99] and applied[101] == 5.0 and applied[400] == applied[399]
    tr = simulate(PAPER_PARAMS, applied, ts=0.002, memory=50, x0=(0, 0, 0.2, 0))
    q = 2 * math.pi / 2048
    np.testing.assert_array_equal([o.omega for o in outs], tr.omega)
    np.testing.assert_array_equal([o.beta_dot for o in outs], tr.beta_dot)
    np.testing.assert_array_equal([o.theta for o in outs], q * np.round(tr.theta / q))
    np.testing.assert_array_equal([o.beta for o in outs], q * np.round(tr.beta / q))
    assert [o.k for o in outs] == list(range(700)) and eng.k == 700
    # a single step after blocks continues the same trajectory (the Stepper replays the history)
    eng.command(0.3)
    nxt = eng.step()[0]
    ref = simulate(PAPER_PARAMS, np.r_[applied, 0.3], ts=0.002, memory=50, x0=(0, 0, 0.2, 0))
    assert nxt.k == 700 and abs(nxt.omega - ref.omega[-1]) < 1e-12
    eng.reset()
    again, _ = eng.step_block(u[:50])
    assert [o.omega for o in again] == [o.omega for o in outs[:50]]


def test_memory_spellings_are_one_canonical_value() -> None:
    from furuta_model.params import DEFAULT_MEMORY

    assert SimConfig().memory_samples == DEFAULT_MEMORY
    for full in ("full", "FULL", 0, None):
        assert SimConfig(memory=full).validated().memory_samples is None
    assert SimConfig(memory="30").validated().memory_samples == 30


def _stream(eng, u):
    outs = []
    for v in u:
        eng.command(v)
        outs.append(eng.step()[0])
    return outs


def _blocks_then_one_step(cfg, u, tr):
    """A lockstep engine stepped in uneven blocks over ``u`` equals ``tr`` bit for bit; returns the
    output of one single step (0 V) after the blocks, which must continue the same run."""
    blk = SimEngine(replace(cfg, mode="lockstep"))
    got = []
    for a, b in ((0, 3), (3, 700), (700, 1500)):
        got += blk.step_block(u[a:b])[0]
    np.testing.assert_array_equal([o.theta for o in got], tr.theta)
    np.testing.assert_array_equal([o.beta_dot for o in got], tr.beta_dot)
    blk.command(0.0)
    return blk.step()[0]


def test_physical_model_file_steps_the_offline_simulation_sample_by_sample(physical_result, physical_model) -> None:
    """The engine given a physical result.json: every sample (one step at a time, and in blocks) is the
    core's offline open-loop simulation of the applied voltages, from the configured state at sample 0."""
    from furuta_model.plant import make_plant

    rng = np.random.default_rng(5)
    u = np.repeat(rng.uniform(-2.0, 2.0, 30), 50)
    u[200] = 40.0  # clamped to the voltage limit, as for the paper's model
    cfg = SimConfig(model=str(physical_result), beta0=0.1, voltage_limit=5.0)
    eng = SimEngine(cfg)
    assert eng.model.structure == "physical" and eng.model.effects == physical_model().effects
    outs = _stream(eng, u)
    applied = np.array([o.u for o in outs])
    assert applied[200] == 5.0
    tr = make_plant(physical_model()).simulate(applied, (0.0, 0.0, 0.1, 0.0))
    assert not tr.diverged and np.max(np.abs(tr.beta - 0.1)) > 0.05
    for o, k in zip(outs, range(u.size)):
        assert (o.k, o.theta, o.omega, o.beta, o.beta_dot) == (k, tr.theta[k], tr.omega[k], tr.beta[k], tr.beta_dot[k])
    # a single step after blocks continues the same run
    nxt = _blocks_then_one_step(cfg, u, tr)
    ref = make_plant(physical_model()).simulate(np.r_[applied, 0.0], (0.0, 0.0, 0.1, 0.0))
    assert nxt.theta == ref.theta[-1] and nxt.beta == ref.beta[-1]


def test_paper_model_file_brings_its_memory_and_ts(tmp_path) -> None:
    from furuta_model import FurutaParams, simulate
    from furuta_model.io.results import IdentifiedModel, model_to_dict, write_result

    p = FurutaParams(alpha=0.85, a=-10.0, b=30.0, gl=20.0, d=0.5, k=4.0)
    path = write_result(model_to_dict(IdentifiedModel.paper(p, ts=0.001, memory=20)), tmp_path)
    with pytest.raises(InvalidInputError, match="rate_hz:=1000"):
        SimConfig(model=str(path)).validated()
    eng = SimEngine(SimConfig(model=str(path), rate_hz=1000.0, alpha=0.5))  # alpha..k, memory: not used
    u = 0.5 * np.sin(np.arange(400) * 0.02)
    outs = _stream(eng, u)
    tr = simulate(p, u, ts=0.001, memory=20)
    np.testing.assert_allclose([o.beta for o in outs], tr.beta, rtol=0, atol=1e-12)
    assert outs[-1].t == pytest.approx(399 * 0.001)
    with pytest.raises(InvalidInputError, match="not used"):
        eng.reconfigure(replace(eng.config, gl=30.0))
    with pytest.raises(InvalidInputError, match="read-only"):
        eng.reconfigure(replace(eng.config, model=""))
    eng.reconfigure(replace(eng.config, noise_std=0.001))  # sensors may still change live


def test_effect_model_file_steps_the_offline_simulation(effect_result, effect_model) -> None:
    """The engine given a result.json of the free-run structure with effects: one step at a time the
    core's simulate_with_effects of the applied voltages to rounding (the stepper, within 1e-12 rad), in
    blocks bit for bit; a single step after blocks continues the same run."""
    from furuta_model.effects import simulate_with_effects
    from furuta_model.io.results import load_model

    rng = np.random.default_rng(5)
    u = np.repeat(rng.uniform(-2.0, 2.0, 30), 50)
    cfg = SimConfig(model=str(effect_result), beta0=0.1, voltage_limit=5.0)
    eng = SimEngine(cfg)
    assert eng.model == load_model(effect_result) and eng.model.structure == "effects"
    outs = _stream(eng, u)
    applied = np.array([o.u for o in outs])
    eff = {e: effect_model.params[p] for e, p in (("arm_coulomb_friction", "c_arm"),
                                                 ("pendulum_coulomb_friction", "c_pend"),
                                                 ("input_delay", "delay"), ("centrifugal_term", "k_cf"))}
    tr = simulate_with_effects(PAPER_PARAMS, eff, applied, memory=50, x0=(0.0, 0.0, 0.1, 0.0))
    assert not tr.diverged and np.max(np.abs(tr.beta - 0.1)) > 0.05
    np.testing.assert_allclose([o.theta for o in outs], tr.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose([o.beta for o in outs], tr.beta, rtol=0, atol=1e-12)
    nxt = _blocks_then_one_step(cfg, u, tr)
    ref = simulate_with_effects(PAPER_PARAMS, eff, np.r_[applied, 0.0], memory=50, x0=(0.0, 0.0, 0.1, 0.0))
    assert nxt.theta == pytest.approx(ref.theta[-1], abs=1e-12) and nxt.beta == pytest.approx(ref.beta[-1], abs=1e-12)
    with pytest.raises(InvalidInputError, match="not used"):
        eng.reconfigure(replace(eng.config, gl=30.0))
