"""``furuta-graph replay``: a recorded run through the identifier node, predictions recorded beside it."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")
from furuta_identifier.graph import main as graph_main  # noqa: E402
from furuta_model.io.bags import read_experiment  # noqa: E402
from furuta_model.io.csv_import import write_bag  # noqa: E402
from furuta_model.io.results import load_model  # noqa: E402
from furuta_model.streaming import DEFAULT_FREE_RUN_WINDOW, HorizonPredictor  # noqa: E402
from furuta_sim_node.testing import free_domain_id  # noqa: E402



def _modes():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parent / "test_identifier_node_modes.py"
    spec = importlib.util.spec_from_file_location("node_modes", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MODES = _modes()
CORE, _physical_result = MODES.CORE, MODES._physical_result

pytestmark = pytest.mark.ros


def test_lockstep_replay_records_one_prediction_per_measurement_as_the_core_predicts(tmp_path) -> None:
    exp = CORE.closed_loop_run(n=400)
    (tmp_path / "bags").mkdir()
    bag = write_bag(tmp_path / "bags", exp, controller_text=CORE.CTRL.to_toml())
    res = _physical_result(tmp_path)
    out = tmp_path / "replay"
    rc = graph_main(["replay", "--bag", str(bag), "--model", str(res), "--mode", "horizon", "--horizon", "50",
                     "--pace", "lockstep", "--out", str(out), "--domain-id", str(free_domain_id(51))])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["predictions"] == s["measurements"] == 400
    assert s["node_parameters"]["controller_file"].endswith("controller.toml")  # the bag's own controller
    assert s["beta_fit"] > 99.9 and s["naive_beta_fit"] < s["beta_fit"]  # exact model, noise-free run
    tab = np.loadtxt(out / "replay.csv", delimiter=",", skiprows=1)
    assert tab.shape == (400, 8) and np.all(np.isfinite(tab[:, 3:7]))
    e = read_experiment(bag)
    ref = CORE.stream(HorizonPredictor(load_model(res), horizon=50, controller=CORE.CTRL), e)
    np.testing.assert_allclose(tab[:, 4], [r.beta for r in ref], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tab[:, 6], e.beta - tab[:, 4], atol=1e-12)
    assert (out / "replay.png").is_file()
    assert graph_main(["replay", "--bag", str(bag), "--model", str(res), "--out", str(out)]) == 2  # never overwrites


def test_closed_loop_replay_forecasts_with_the_bags_references(tmp_path) -> None:
    exp = CORE.closed_loop_run(n=400)
    (tmp_path / "bags").mkdir()
    bag = write_bag(tmp_path / "bags", exp, controller_text=CORE.CTRL.to_toml())
    out = tmp_path / "replay"
    rc = graph_main(["replay", "--bag", str(bag), "--model", str(_physical_result(tmp_path)), "--mode", "closed_loop",
                     "--horizon", "30", "--pace", "lockstep", "--out", str(out), "--domain-id", str(free_domain_id(52))])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["predictions"] == 400 and s["node_parameters"]["references"] == str(bag)
    # anchored after the free run's window, then one forecast per measurement while t + 30 is in the run
    assert s["forecasts"] == 400 - DEFAULT_FREE_RUN_WINDOW - 30
    assert s["forecast_max_abs_beta_err_deg"] < 1e-6 and s["max_abs_beta_err_deg"] < 1e-6  # exact model
