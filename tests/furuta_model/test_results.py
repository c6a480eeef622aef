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
