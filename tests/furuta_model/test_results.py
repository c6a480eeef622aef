"""result.json contract (keys checked from outside); the markdown/figure report is
tests/furuta_identifier/test_report.py."""
from __future__ import annotations

import json
import math

import pytest

from furuta_model.errors import DataError
from furuta_model.io.results import read_result, result_to_dict, write_result


@pytest.fixture(scope="module")
def result(tiny_result):
    """The tiny identification of tests/conftest.py."""
    return tiny_result


def test_result_dict_has_the_contract_keys(result) -> None:
    d = result_to_dict(result)
    for k in ("params", "cost", "iterations", "iterations_to_converge", "evaluations", "seed", "elapsed_s",
              "config", "experiments", "summary", "timing"):
        assert k in d, k
    assert set(d["params"]) == {"alpha", "a", "b", "gl", "d", "k"}
    assert all(isinstance(v, float) for v in d["params"].values())
    assert set(d["timing"]) >= {"read", "jit", "optimise", "polish", "report"}
    assert math.isclose(d["elapsed_s"], d["timing"]["optimise"] + d["timing"]["polish"])
    assert d["config"]["population"] == 10 and d["config"]["optimizer"] == "fogwo"
    assert [e["role"] for e in d["experiments"]] == ["train", "train", "test"]
    for e in d["experiments"]:
        assert e["bag"].startswith("/bags/")
        for sub in ("theta", "beta", "beta_corrected"):
            assert set(e[sub]) >= {"fit", "rmse", "mae"}
    st = d["summary"]["test"]
    assert set(st) >= {"theta_fit", "beta_fit", "beta_corrected_fit"}
    assert st["theta_fit"] == pytest.approx(d["experiments"][2]["theta"]["fit"])
    assert isinstance(d["iterations"], int) and isinstance(d["evaluations"], int) and isinstance(d["seed"], int)
    assert "without_polish" in d and set(d["without_polish"]["params"]) == set(d["params"])
    # the paper's model: the same shape of structure as every other path (name, effects, scheme)
    assert d["structure"] == {"name": "paper", "effects": [], "scheme": "gl"}


def test_write_and_read_round_trip(result, tmp_path) -> None:
    p = write_result(result, tmp_path / "out")
    assert p.name == "result.json"
    d = json.loads(p.read_text())  # strict JSON (no NaN/Infinity)
    assert d == read_result(tmp_path / "out")
    assert d["params"] == pytest.approx(result.params.as_dict())
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataError, match="not valid JSON"):
        read_result(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(DataError, match="lacks key"):
        read_result(tmp_path / "other.json")


def test_non_finite_numbers_become_null(result) -> None:
    import dataclasses

    m = result.experiments[0]
    bad = dataclasses.replace(m, beta=dataclasses.replace(m.beta, fit=float("-inf"), rmse=float("nan")))
    r = dataclasses.replace(result, experiments=(bad,) + result.experiments[1:])
    d = result_to_dict(r)
    assert d["experiments"][0]["beta"]["fit"] is None
    json.dumps(d, allow_nan=False)


# ------------------------------------------------------------------------------------------------
# real-data results: the configuration they record comes back whole
REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def _real_result(cfg):
    """A RealDataResult of ``cfg`` as identify_real returns it, with made-up fits (no identification:
    only what result.json records of the configuration is checked here)."""
    import numpy as np

    from furuta_model.experiment import Experiment
    from furuta_model.protocols import ProtocolFit, RealDataResult

    cl = cfg.structures()[2]
    x = cl.x_init({})
    fit = ProtocolFit(x=x, params=dict(zip(cl.param_names, map(float, x))), fun=1.0, nfev=3, success=True,
                      message="made up")
    z = np.zeros(50)
    ctrl = {"kp_theta": 6.0, "kd_theta": 1.8, "kp_alpha": 30.0, "kd_alpha": 2.5, "tau": 50.0, "u_max": 10.0}
    train = [Experiment(f"r{i}", 0.002, z, z, z + math.pi, source={"bag": f"bags/qube/{s}", "controller": ctrl})
             for i, s in enumerate(cfg.train[:2])]
    test = [Experiment("t0", 0.002, z, z, z + math.pi, source={"bag": f"bags/qube/{cfg.test[0]}", "controller": ctrl})]
    res = RealDataResult(fits={"servo": fit, "pendulum": fit, "closed_loop": fit}, scores={}, config=cfg.as_dict(),
                         train=tuple(e.name for e in train), test=tuple(e.name for e in test), elapsed=1.0)
    return res, train, test


def test_real_result_carries_every_setting_of_its_config(tmp_path) -> None:
    """result.json of qube-servo2-both.yaml's settings (fast-arm term, pendulum cut-off, integrator
    start rate, lead-in, two data sets) rebuilds that configuration exactly, through JSON; with a
    per-run parameter and a controller too, so every field of RealDataConfig is off its default."""
    import dataclasses

    from furuta_model.controller import PDController
    from furuta_model.io.results import real_config_from_result, real_result_to_dict
    from furuta_model.protocols import RealDataConfig, load_real_config

    both = load_real_config(REPO / "src/furuta_identifier/config/qube-servo2-both.yaml")
    assert (both.pendulum_fast_arm, both.pendulum_start_rate, both.smoothing.pendulum_cutoff, both.lead_in) == (
        "voltage", "integrator", 8.0, (1.0, 4.0))
    every = dataclasses.replace(both, per_run=("u_off",), protocol="multiple-shooting", fixed={"k_cf": 0.5},
                                delay=0.006, start_time=0.6, pendulum_horizon=40, servo_horizon=80,
                                initial_angle="measured", curriculum=(500, None), max_nfev=20, w_theta=2.0, w_beta=5.0,
                                controller=PDController.from_mapping({"kp_theta": 5.0, "kd_theta": 1.5, "kp_alpha": 28.0,
                                                                      "kd_alpha": 2.0, "tau": 40.0, "u_max": 9.0}))
    # the twin's horizon stage fits shared parameters only (no per_run): its own configuration
    staged = dataclasses.replace(both, horizon_stage={"horizon": 40, "window": 120, "closed_loop_weight": 0.1,
                                                      "max_nfev": 5})
    default = RealDataConfig()
    off = [f.name for f in dataclasses.fields(RealDataConfig) if getattr(every, f.name) == getattr(default, f.name)
           and getattr(staged, f.name) == getattr(default, f.name)
           and f.name != "structure"]  # identify_real fits the physical structure only
    assert off == [], f"fields left at their default, not checked by the round trip: {off}"
    for cfg in (both, every, staged):
        res, train, test = _real_result(cfg)
        write_result(real_result_to_dict(res, train=train, test=test, config_file="both.yaml"), tmp_path / cfg.protocol)
        d = read_result(tmp_path / cfg.protocol)
        assert d["config"]["train"] == [f"bags/qube/{s}" for s in cfg.train[:2]]  # the bags used, not the split
        assert real_config_from_result(d) == cfg
        assert real_config_from_result(d["config"]) == cfg
    # a setting the reader does not know is refused, never dropped
    d["config"]["pendulum_future_term"] = "on"
    with pytest.raises(DataError, match="pendulum_future_term"):
        real_config_from_result(d)
    with pytest.raises(DataError, match="not a real-data"):
        real_config_from_result({"kind": "paper", "config": {}})
