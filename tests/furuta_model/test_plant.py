"""The plant of any identified model (furuta_model.plant): stepper and whole-run simulation agree sample
by sample for both structures, the physical open loop is the closed-loop kernel without a controller,
the delay and the arm's steady state are what the equations say, and a result.json written from code
gives the plant of the model it holds (its effects, M and Ts). The physical model: tests/conftest.py's
``physical_model`` (near the QUBE-Servo 2's identified structure, 12 effects)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, InvalidInputError, simulate
from furuta_model import _kernels_real as kr
from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, read_result, write_result
from furuta_model.plant import PaperPlant, PhysicalPlant, make_plant

TS = 0.002


def excitation(n: int, seed: int = 0) -> np.ndarray:
    """Held random steps plus a sine, 1-3 V: swings the pendulum by tens of degrees from rest."""
    rng = np.random.default_rng(seed)
    steps = np.repeat(rng.uniform(-1.5, 1.5, n // 100 + 1), 100)[:n]
    return steps + np.sin(2 * np.pi * 1.3 * np.arange(n) * TS)


def test_physical_stepper_is_the_whole_run_sample_by_sample(physical_model) -> None:
    plant = make_plant(physical_model())
    assert isinstance(plant, PhysicalPlant)
    u = excitation(3000)
    x0 = (0.05, 0.0, 0.1, 0.0)
    tr = plant.simulate(u, x0)
    assert not tr.diverged and np.max(np.abs(tr.beta)) > 0.2  # it moves
    s = plant.stepper(x0)
    got = np.array([s.step(v) for v in u])
    np.testing.assert_array_equal(got, tr.state())  # bit for bit, rates included
    assert s.k == u.size


def test_physical_open_loop_is_the_closed_loop_kernel_without_controller(physical_model) -> None:
    """One step function: closed_loop_sim with zero gains and the voltage as feed-forward gives the
    open loop's angles bit for bit."""
    p = make_plant(physical_model()).p
    u = excitation(2000, seed=3)
    n = u.size
    th, om, be, bd = (np.empty(n) for _ in range(4))
    assert kr.open_loop_sim(p, u, 0.0, 0.0, 0.2, 0.0, 0, TS, th, om, be, bd)
    th2, be2, ub = np.empty(n), np.empty(n), np.empty(n)
    assert kr.closed_loop_sim(p, u, u, u, u, 0.0, 0.0, 0.2, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                              0.0, 0.0, 0.0, 0.0, 1e300, TS, th2, be2, ub, 0.0)
    np.testing.assert_array_equal(th, th2)
    np.testing.assert_array_equal(be, be2)
    np.testing.assert_array_equal(ub, u)


def test_physical_delay_and_arm_steady_state_follow_the_equations(physical_model) -> None:
    """Arm alone (no friction, coupling or spring): omega[k+1] = omega[k] + Ts (a omega[k] + b u(t_k -
    delay)); a delay of 1.5 samples gives u[k-1]/2 + u[k-2]/2, 0 V before the record."""
    a, b = -2.0, 10.0
    m = physical_model({"a": a, "b": b, "gl": 50.0, "d": 0.5, "delay": 1.5 * TS})
    tr = make_plant(m).simulate(np.ones(4000))
    assert tr.omega[0] == 0.0 and tr.omega[1] == 0.0  # u[0] reaches the arm half way through step 1
    assert tr.omega[2] == pytest.approx(TS * b * 0.5, rel=1e-12)
    assert tr.omega[3] == pytest.approx(tr.omega[2] + TS * (a * tr.omega[2] + b), rel=1e-12)
    assert tr.omega[-1] == pytest.approx(-b / a, rel=1e-6)  # the scheme's fixed point: -b u / a
    np.testing.assert_allclose(np.diff(tr.theta), TS * tr.omega[1:], rtol=0, atol=1e-12)
    assert np.all(tr.beta == 0.0)  # no coupling, at rest hanging down: the pendulum stays


def test_paper_plant_is_the_core_simulation_and_its_stepper() -> None:
    plant = make_plant(PAPER_PARAMS, memory=30)
    assert isinstance(plant, PaperPlant)
    u = excitation(1500)
    x0 = (0.0, 0.0, 0.1, 0.0)
    tr = plant.simulate(u, x0)
    ref = simulate(PAPER_PARAMS, u, ts=TS, memory=30, x0=x0)
    np.testing.assert_array_equal(tr.state(), ref.state())
    s = plant.stepper(x0)
    got = np.array([s.step(v) for v in u])
    np.testing.assert_allclose(got, ref.state(), rtol=0, atol=1e-9)
    # a short run (shorter than M) is the prefix of the long one, bit for bit
    np.testing.assert_array_equal(plant.simulate(u[:10], x0).state(), ref.state()[:10])


@pytest.mark.parametrize("structure", ["paper", "physical"])
def test_result_json_written_from_code_gives_its_plant(tmp_path, structure, physical_model) -> None:
    if structure == "paper":
        m = IdentifiedModel.paper(PAPER_PARAMS, ts=0.001, memory=None)
    else:
        m = physical_model(ts=0.001)
    path = write_result(model_to_dict(m), tmp_path)
    back = load_model(path)
    assert (back.structure, dict(back.params), back.effects, back.ts, back.memory) == \
        (m.structure, dict(m.params), m.effects, m.ts, m.memory)
    plant = make_plant(back)
    assert plant.ts == 0.001 and plant.memory is None
    u = excitation(800)
    np.testing.assert_array_equal(plant.simulate(u).state(), make_plant(m).simulate(u).state())


def test_invalid_physical_parameters_are_refused(physical_model) -> None:
    with pytest.raises(InvalidInputError, match="not simulable"):
        make_plant(physical_model({"a": 0.5, "b": 17.0, "gl": 120.0}))
    with pytest.raises(InvalidInputError, match="finite"):
        PhysicalPlant(np.full(len(kr.PHYS_NAMES), math.nan), TS)
    with pytest.raises(InvalidInputError, match="finite"):
        make_plant(physical_model()).stepper().step(math.inf)


# -- the free-run structure with effects (EffectStructure): a result.json of identify over it, or a
# free-run discovery.json, runs as the EffectPlant --------------------------------------------------
EFFECT_SETS = {
    "friction+delay": {"arm_coulomb_friction": 0.08, "input_delay": 0.005, "pendulum_coulomb_friction": 0.2},
    "eight": {"input_dead_zone": 0.1, "centrifugal_term": 0.5, "pendulum_reaction_on_arm": 0.3,
              "beta_sensor_offset": 0.01, "gravity_offset": 0.02, "input_offset": 0.02,
              "arm_acceleration_coupling": 0.1, "voltage_saturation": 2.0},
}


@pytest.mark.parametrize("memory", [50, None])
@pytest.mark.parametrize("effects", list(EFFECT_SETS))
def test_effect_plant_is_simulate_with_effects_and_its_stepper(effects, memory) -> None:
    from furuta_model.effects import simulate_with_effects
    from furuta_model.plant import EffectPlant

    eff = EFFECT_SETS[effects]
    plant = make_plant(IdentifiedModel.with_effects(PAPER_PARAMS, eff, memory=memory))
    assert isinstance(plant, EffectPlant) and plant.memory == memory and plant.effects == tuple(eff)
    u = excitation(3000)
    x0 = (0.0, 0.0, 0.1, 0.0)
    tr = plant.simulate(u, x0)
    ref = simulate_with_effects(PAPER_PARAMS, eff, u, memory=memory, x0=x0)
    assert not ref.diverged and np.max(np.abs(ref.beta)) > 0.3  # it swings
    np.testing.assert_array_equal(tr.state(), ref.state())
    s = plant.stepper(x0)
    got = np.array([s.step(v) for v in u])
    np.testing.assert_allclose(got, ref.state(), rtol=0, atol=1e-12)
    assert s.k == u.size
    s.reset(x0)  # the same run again from the start
    np.testing.assert_array_equal(np.array([s.step(v) for v in u[:100]]), got[:100])
    # a short run (shorter than M) is the prefix of the long one, bit for bit
    np.testing.assert_array_equal(plant.simulate(u[:10], x0).state(), ref.state()[:10])
    # the effects act: the paper's model alone runs elsewhere
    assert np.max(np.abs(simulate(PAPER_PARAMS, u, ts=TS, memory=memory, x0=x0).beta - ref.beta)) > 1e-3


def _tiny_effect_result(tiny_experiment, effects, replace_coupling=False, protocol="free-run"):
    from furuta_model.effects import EffectStructure
    from furuta_model.identification import IdentificationConfig, identify

    cfg = IdentificationConfig(seed=0, population=8, iterations=3, polish=False, restarts=0, protocol=protocol,
                               memory=30)
    return identify([tiny_experiment("tr1", 0.4, 0.7, 600)], [tiny_experiment("te1", 0.35, 0.5, 600)], cfg,
                    structure=EffectStructure(effects, replace_coupling=replace_coupling))


@pytest.mark.parametrize("case", ["effects", "no k", "multiple shooting"])
def test_identified_effect_result_json_is_its_effect_plant(tmp_path, tiny_experiment, case) -> None:
    """identify over an EffectStructure writes result.json (structure 'paper+<effects>', the effects'
    parameters in named_params); load_model gives the effects, their values, M and Ts, and the plant is
    simulate_with_effects of them bit for bit."""
    from furuta_model.effects import simulate_with_effects

    effects = ["arm_coulomb_friction", "input_delay"]
    r = _tiny_effect_result(tiny_experiment, effects, replace_coupling=case == "no k",
                            protocol="multiple-shooting" if case == "multiple shooting" else "free-run")
    path = write_result(r, tmp_path)
    st = read_result(path)["structure"]  # one shape on every path: name, switched-on effects, scheme
    assert st == {"name": r.structure_name, "effects": effects, "scheme": "gl"}
    m = load_model(tmp_path)
    assert (m.structure, m.effects, m.ts, m.memory) == ("effects", tuple(effects), TS, 30)
    d = read_result(path)
    d["structure"] = r.structure_name  # a file of an earlier version: structure as the bare name
    assert load_model(write_result(d, tmp_path / "old")).params == m.params
    named = dict(r.named_params)
    assert {k: m.params[k] for k in named} == named and m.params["k"] == r.params.k
    if case == "no k":
        assert "k" not in named and m.params["k"] == 0.0
    eff = {"arm_coulomb_friction": named["c_arm"], "input_delay": named["delay"]}
    u = excitation(1200)
    ref = simulate_with_effects(r.params, eff, u, ts=TS, memory=30)
    np.testing.assert_array_equal(make_plant(load_model(path)).simulate(u).state(), ref.state())
    assert "2 effects" in m.describe() and "M = 30" in m.describe()


def _discovery(ts=TS):
    """The keys of a free-run discovery.json that load_model reads (DiscoveryResult.as_dict, plus the
    CLI's ts; the whole file of a real run: tests/furuta_identifier/test_cli_discover.py)."""
    d = {"final": {"effects": ["pendulum_coulomb_friction"], "replace_coupling": True, "test": {"theta_fit": 90.0}},
         "final_params": {"alpha": 0.9, "a": -15.0, "b": 37.0, "gl": 24.8, "d": 0.83, "c_pend": 0.4},
         "named_effects": ["pendulum_coulomb_friction"], "memory": None, "effect_library": {}}
    if ts is not None:
        d["ts"] = ts
    return d


def test_discovery_json_final_model_is_its_effect_plant(tmp_path) -> None:
    import json

    from furuta_model.effects import simulate_with_effects

    (tmp_path / "discovery.json").write_text(json.dumps(_discovery(0.001)))
    m = load_model(tmp_path)  # the directory: discovery.json where there is no result.json
    assert (m.structure, m.effects, m.ts, m.memory, m.params["k"]) == \
        ("effects", ("pendulum_coulomb_friction",), 0.001, None, 0.0)
    u = excitation(900)
    base = {"alpha": 0.9, "a": -15.0, "b": 37.0, "gl": 24.8, "d": 0.83, "k": 0.0}
    ref = simulate_with_effects(base, {"c_pend": 0.4}, u, ts=0.001, memory=None)
    np.testing.assert_array_equal(make_plant(m).simulate(u).state(), ref.state())


def test_effect_models_that_cannot_run_are_refused(tmp_path) -> None:
    from furuta_model.errors import DataError
    from furuta_model.io.results import model_from_dict

    six = dict(PAPER_PARAMS.as_dict())
    with pytest.raises(DataError, match="not_an_effect"):
        model_from_dict({"params": six, "named_params": {**six, "not_an_effect": 1.0}, "ts": TS})
    with pytest.raises(DataError, match="c_arm"):  # out of its range (>= 0)
        model_from_dict({"params": six, "named_params": {**six, "c_arm": -0.1}, "ts": TS})
    with pytest.raises(DataError, match="finite"):
        model_from_dict({"params": six, "named_params": {**six, "c_arm": None}, "ts": TS})
    with pytest.raises(DataError, match="'ts'"):
        model_from_dict(_discovery(ts=None))
    shooting = {"final": {"servo": {}, "pendulum": {}}, "final_params": {}, "protocol": {"horizon": 50}}
    with pytest.raises(DataError, match="multiple-shooting"):
        model_from_dict(shooting)
    with pytest.raises(InvalidInputError, match="controller"):
        make_plant(IdentifiedModel.with_effects(PAPER_PARAMS, {"input_delay": 0.004}), controller=object())
