"""Study tables rendered beside the CLI (``furuta_identifier.study_report``) from the numbers the core's
studies return, and ``furuta-study`` writing them."""
from __future__ import annotations

import dataclasses
import json

import pytest

from furuta_identifier.cli_study import main as study_main
from furuta_identifier.study_report import RENDERERS, render_study
from furuta_model.studies import STUDIES, StudyResult


def test_every_study_has_a_renderer_and_results_carry_no_text() -> None:
    assert set(RENDERERS) == set(STUDIES)
    assert "markdown" not in {f.name for f in dataclasses.fields(StudyResult)}


def test_coverage_table_from_numbers() -> None:
    rows = {"alpha": {"coverage": 0.75, "z_std": 1.234, "median_std": 0.00123, "n": 4},
            "a": {"coverage": float("nan"), "z_std": float("nan"), "median_std": float("nan"), "n": 0}}
    r = StudyResult("coverage", {"rows": rows, "runs": [{}, {}, {}, {}]}, 1.0, {"duration": 10.0, "noise": 0.002})
    md = render_study(r)
    assert md.startswith("## Do the standard errors cover the truth?")
    assert "4 true parameter sets" in md and "of 10 s" in md and "noise of 0.002 rad" in md
    assert "| alpha | 75 % (3/4) | 1.23 | 0.00123 |" in md.split("\n")
    assert "| a | nan % (0/0) | nan | nan |" in md.split("\n")


def test_bias_table_and_reading_from_numbers() -> None:
    def row(dr: float, order: int, ae: float, base: float, zp: float) -> dict[str, float]:
        return {"drift": dr, "drift_order": order, "alpha_error": ae, "base_fit": base, "base_rmse": 0.01,
                "zero_phase_fit": zp, "zero_phase_rmse": 0.009, "causal_fit": base, "causal_rmse": 0.011}

    rows = [row(0.0, -1, 0.001, 98.0, 98.0), row(0.0, 1, 0.001, 98.0, 98.0), row(0.0, 3, 0.001, 98.0, 98.0),
            row(0.02, -1, 0.011, 95.0, 97.5), row(0.02, 1, 0.004, 95.0, 97.0), row(0.02, 3, 0.002, 95.0, 97.0)]
    md = render_study(StudyResult("bias", {"rows": rows}, 1.0, {"drift": 0.02, "duration": 30.0, "seeds": 1}))
    assert "| 0.02 | order 3 | +0.0020 | 95.00 | 0.01000 | 97.00 | 0.00900 | 95.00 | 0.01100 |" in md.split("\n")
    # the reading names the drift term that best removes the alpha bias, and by how much
    assert "the drift term of order 3 leaves +0.0010" in md and "alpha by +0.0100" in md


@pytest.mark.slow
def test_cli_writes_the_rendered_section_and_the_numbers(tmp_path) -> None:
    out = tmp_path / "st"
    assert study_main(["alpha-per-dataset", "--quick", "--duration", "4", "--out", str(out), "--quiet"]) == 0
    md = (out / "study_alpha-per-dataset.md").read_text()
    d = json.loads((out / "study_alpha-per-dataset.json").read_text())
    assert md.startswith("## alpha identified per training dataset") and "--quick: a smoke-test budget" in md
    assert set(d) == {"name", "quick", "data", "elapsed_s"} and set(d["data"]) == {"alpha", "std", "runs"}
    lines = [ln for ln in md.split("\n") if ln.startswith("| exp")]
    assert len(lines) == len(d["data"]["alpha"]) == 5
    assert f"| {d['data']['alpha'][0]:.4f} |" in lines[0]
    assert (out / "report.md").read_text().count("## alpha identified per training dataset") == 1
