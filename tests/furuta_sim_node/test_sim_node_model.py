"""Any identified model runs in the graph: ``furuta-graph run --sim model=result.json`` records a bag whose
joint states are the core's own open-loop simulation of the recorded voltages, for a physical-structure
result (written from code, tests/conftest.py) and for a paper-structure one with its own M and Ts."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")
from furuta_identifier.graph import run_experiment  # noqa: E402
from furuta_model import FurutaParams  # noqa: E402
from furuta_model.io.bags import read_experiment  # noqa: E402
from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result  # noqa: E402
from furuta_model.plant import make_plant  # noqa: E402
from furuta_sim_node.testing import free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros


def _check_bag_is_the_core_simulation(bag, model_file, n: int, exact: bool) -> None:
    e = read_experiment(bag)
    assert e.n == n
    tr = make_plant(load_model(model_file)).simulate(e.u)  # from rest hanging down, as the simulator
    assert not tr.diverged and np.max(np.abs(e.beta)) > 0.01 and np.max(np.abs(e.theta)) > 0.01  # it moved
    np.testing.assert_allclose(e.theta, tr.theta, rtol=0, atol=1e-6)
    np.testing.assert_allclose(e.beta, tr.beta, rtol=0, atol=1e-6)
    if exact:  # blocks and the physical stepper: bit for bit, velocities too (the paper's Stepper rounds
        np.testing.assert_array_equal(e.theta, tr.theta)  # its memory sum differently, by ~1e-16)
        np.testing.assert_array_equal(e.omega, tr.omega)


def test_graph_run_with_a_physical_result_records_its_simulation(tmp_path, physical_result) -> None:
    """Through the command line (its simulator parameter file config/sim.yaml read, checked before the
    start), voltages in blocks as furuta-graph run sends them by default."""
    bag = tmp_path / "phys"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(71)))
    r = subprocess.run([sys.executable, "-m", "furuta_identifier.graph", "run", "--out", str(bag), "--kind", "prbs",
                        "--amplitude", "1.0", "--duration", "2", "--seed", "4", "--domain-id",
                        str(free_domain_id(71)), "--sim", f"model={physical_result}"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    # the simulator's log line, whichever process ran it (sim.log per node, graph.log for one process)
    log = "".join(p.read_text() for p in sorted((tmp_path / "phys.logs").glob("*.log")))
    assert "physical model (12 effects" in log, log[-2000:]
    _check_bag_is_the_core_simulation(bag, physical_result, 1000, exact=True)


def test_graph_run_with_a_paper_result_records_its_simulation(tmp_path) -> None:
    """A paper-structure result.json: the simulator takes its parameters and its memory M (not the
    defaults), one voltage a message (the strict lockstep handshake)."""
    p = FurutaParams(alpha=0.86, a=-12.0, b=33.0, gl=26.0, d=0.6, k=4.5)
    path = write_result(model_to_dict(IdentifiedModel.paper(p, memory=20)), tmp_path / "paper")
    bag = tmp_path / "paper_bag"
    res = run_experiment(bag, excite={"kind": "prbs", "amplitude": 0.4, "duration": 1.0, "seed": 3},
                         sim={"model": str(path)}, mode="lockstep", domain_id=free_domain_id(72))
    assert res["status"] == "ok"
    _check_bag_is_the_core_simulation(bag, path, 500, exact=False)


def test_graph_run_with_an_effect_result_records_its_simulation(tmp_path, effect_result) -> None:
    """A result.json of the free-run structure with effects (identify over an EffectStructure): the
    simulator runs its effects, M and Ts; voltages in blocks (furuta-graph run's default), so the bag is
    the core's simulation of the recorded voltages bit for bit."""
    bag = tmp_path / "eff_bag"
    res = run_experiment(bag, excite={"kind": "prbs", "amplitude": 1.0, "duration": 2.0, "seed": 4},
                         sim={"model": str(effect_result)}, domain_id=free_domain_id(73))
    assert res["status"] == "ok"
    log = "".join(p.read_text() for p in sorted((tmp_path / "eff_bag.logs").glob("*.log")))
    assert "free-run model with 4 effects" in log, log[-2000:]
    _check_bag_is_the_core_simulation(bag, effect_result, 1000, exact=True)
