"""One result schema: ``furuta-identify --config qube-servo2.yaml`` writes ``result.json`` that
:func:`furuta_model.io.results.load_model` (and so the predictor and the nodes) can load."""
from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import yaml

from furuta_identifier.cli_identify import main as identify_main
from furuta_identifier.cli_import import main as import_main
from furuta_model.io.results import load_model

REPO = pathlib.Path(__file__).resolve().parents[2]
QUBE = REPO.parent / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))
pytestmark = pytest.mark.skipif(len(CSVS) < 16, reason=f"real QUBE-Servo 2 data (16 CSVs) not found at {QUBE}")


def short_config(tmp: pathlib.Path) -> pathlib.Path:
    """The shipped configuration with a short closed-loop curriculum (the test's budget)."""
    doc = yaml.safe_load((REPO / "src/furuta_identifier/config/qube-servo2.yaml").read_text())
    doc["real_data"]["closed_loop"].update(curriculum=[250, None], max_nfev=8)
    p = tmp / "short.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("real_result")
    files = [CSVS[0], CSVS[1], CSVS[-1]]
    assert import_main(["--format", "qube", *map(str, files), "--out", str(tmp / "bags")]) == 0
    bags = [str(tmp / "bags" / f.stem) for f in files]
    cfg = short_config(tmp)
    rc = identify_main(["--config", str(cfg), "--train", *bags[:2], "--test", bags[2], "--out", str(tmp / "out"),
                        "--quiet"])
    assert rc == 0
    return tmp / "out", bags


def test_real_config_writes_the_common_result_schema(identified) -> None:
    out, bags = identified
    d = json.loads((out / "result.json").read_text())
    for k in ("params", "cost", "iterations", "evaluations", "seed", "elapsed_s", "timing", "config", "experiments",
              "summary", "structure", "protocol"):
        assert k in d, k
    assert d["structure"]["name"] == "physical" and "input_delay" in d["structure"]["effects"]
    assert d["protocol"]["name"] == "closed-loop"
    assert d["config"]["train"] == bags[:2] and d["config"]["test"] == bags[2:]  # the bags used, not the split
    assert len(d["config"]["split"]["train"]) == 10
    assert set(d["timing"]) >= {"read", "optimise", "report"}
    (te,) = [e for e in d["experiments"] if e["role"] == "test"]
    st = d["summary"]["test"]
    assert st["theta_fit"] == st["closed_loop"]["theta_fit"] == te["closed_loop"]["theta"]["fit"]
    assert st["beta_fit"] == st["closed_loop"]["beta_fit"] == te["beta"]["fit"]
    assert st["servo"]["theta_fit"] == te["servo"]["theta"]["fit"] and "theta_fit_baseline" in st["servo"]
    assert st["pendulum"]["beta_fit"] == te["pendulum"]["beta"]["fit"]
    assert st["closed_loop"]["beta_fit"] > 80  # short pipeline, two training runs
    assert te["controller"]["kp_alpha"] == 30.0
    assert (out / "real_data.json").is_file() and (out / "report.md").is_file()


def test_load_model_reads_the_physical_result(identified) -> None:
    out, _ = identified
    d = json.loads((out / "result.json").read_text())
    m = load_model(out)
    assert m.structure == "physical" and m.memory is None and m.ts == 0.002
    assert tuple(m.effects) == tuple(d["structure"]["effects"])
    for k, v in d["params"].items():
        assert m.params[k] == v
    v = m.vector()
    assert v.shape == (22,) and np.all(np.isfinite(v))
    with pytest.raises(Exception, match="not the paper"):
        m.paper_params()


def test_real_result_reports_the_parameter_uncertainty(identified) -> None:
    """The real-data pipeline reports the same uncertainty block as the paper's path (issue 11)."""
    out, _ = identified
    d = json.loads((out / "result.json").read_text())
    u = d["uncertainty"]
    assert u["method"] == "jacobian" and set(u["names"]) >= set(d["params"])
    assert all(u["std"][n] is not None and u["std"][n] > 0 for n in d["params"])
    C = np.array(u["corr"])
    assert C.shape == (len(u["names"]),) * 2 and np.allclose(C, C.T) and np.allclose(np.diag(C), 1.0)
