"""The identification report (``furuta_identifier.report``): report.md and the four figures, rendered
beside the CLIs; the core never imports matplotlib."""
from __future__ import annotations

import subprocess
import sys

import pytest

from furuta_identifier.report import FIGURES, make_figures, render_markdown, write_report
from furuta_model.identification import IdentificationConfig, identify


@pytest.fixture(scope="module")
def result(tiny_result):
    """The tiny identification of tests/conftest.py."""
    return tiny_result


def test_report_markdown_and_figures(result, tmp_path) -> None:
    p = write_report(result, tmp_path, command="furuta-identify --train a --test b --out x")
    text = p.read_text()
    for f in FIGURES:
        assert (tmp_path / f).stat().st_size > 5000
        assert f"]({f})" in text
    assert "free-run" in text and "Without polish" in text and "furuta-identify --train" in text
    assert "| alpha |" in text and "s^-alpha" in text
    assert "M*Ts" in text  # the short-memory warning


def test_report_warns_on_bounds(tiny_experiment, tmp_path) -> None:
    cfg = IdentificationConfig(seed=0, population=8, iterations=4, polish_max_nfev=5, restarts=0,
                               bounds={"gl": (5.0, 20.0)})
    r = identify([tiny_experiment("tr1", 0.4, 0.7)], [], cfg)
    text = render_markdown(r, figures=())
    assert "gl" in text and "upper bound" in text


def test_figures_without_polish_or_test_data(tiny_experiment, tmp_path) -> None:
    """The swarm-only protocol on training data alone: every figure drawn, in FIGURES order, and the
    report says which experiments it shows."""
    cfg = IdentificationConfig(seed=1, population=8, iterations=3, polish=False, restarts=0)
    r = identify([tiny_experiment("tr1", 0.4, 0.7)], [], cfg)
    paths = make_figures(r, tmp_path)
    assert [p.name for p in paths] == list(FIGURES)
    assert all(p.stat().st_size > 5000 for p in paths)
    text = render_markdown(r, figures=[p.name for p in paths])
    assert "Swarm only (the paper protocol)" in text and "Without polish (the paper's" not in text


def test_the_core_imports_no_matplotlib() -> None:
    """Rendering lives beside the CLIs: importing every core module loads no matplotlib."""
    code = ("import pkgutil, importlib, sys, furuta_model\n"
            "for m in pkgutil.walk_packages(furuta_model.__path__, 'furuta_model.'):\n"
            "    importlib.import_module(m.name)\n"
            "print('matplotlib' in sys.modules, 'furuta_model.report' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
