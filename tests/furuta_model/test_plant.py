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
from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result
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
