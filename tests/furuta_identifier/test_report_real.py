"""The real-data report (furuta_identifier.report_real) renders known numbers; the core renders none."""
from __future__ import annotations

import math

import numpy as np

import furuta_model.protocols as P
from furuta_identifier.report_real import render_markdown


def _result() -> P.RealDataResult:
    def fit(params: dict[str, float], warnings: tuple[str, ...] = ()) -> P.ProtocolFit:
        return P.ProtocolFit(np.array(list(params.values())), params, 1.0, 10, True, "ok", warnings)

    def sc(name: str, key: str, tf: float, bf: float, base: float = math.nan) -> P.ExperimentScore:
        return P.ExperimentScore(name, key, tf, math.radians(1.0), bf, math.radians(2.0), base, base)

    fits = {"servo": fit({"a": -1.5, "b": 20.0}), "pendulum": fit({"gl": 110.0, "d": 0.2}),
            "closed_loop": fit({"a": -1.25, "b": 19.0, "gl": 111.0, "d": 0.25}, ("b ended on a bound",))}
    scores = {"closed_loop": {"train": [sc("r0", "cl", 95.0, 90.0)], "test": [sc("r1", "cl", 93.0, 88.0)]},
              "servo": {"train": [sc("r0", "ms", 99.0, math.nan, 80.0)],
                        "test": [sc("r1", "ms", 98.0, math.nan, 70.0)]},
              "pendulum": {"train": [sc("r0", "ms", math.nan, 97.0, 60.0)],
                           "test": [sc("r1", "ms", math.nan, 96.0, 50.0)]}}
    cfg = {"servo_horizon": 100, "pendulum_horizon": 50, "bounds": {"b": [5.0, 19.0]}}
    return P.RealDataResult(fits, scores, cfg, ("r0",), ("r1",), 12.0)


def test_tables_hold_the_numbers() -> None:
    md = render_markdown(_result())
    lines = md.splitlines()
    cl = next(ln for ln in lines if ln.startswith("| closed loop"))
    # theta fit, theta RMSE in degrees, beta fit, beta RMSE, no baseline, median, training fits
    assert cl.split(" | ")[1:5] == ["93.0", "1.00", "88.0", "2.00"]
    assert "93.0 / 88.0 | 95.0 / 90.0 |" in cl
    servo = next(ln for ln in lines if ln.startswith("| multiple shooting, servo (H = 100)"))
    assert "| 98.0 | 1.00 | - | 2.00 | 70.0 |" in servo
    assert "| r1 | test | 93.0 | 88.0 | 98.0 (70.0) | 96.0 (50.0) |" in lines
    # parameters: one row per parameter some protocol has, the config's bounds over the defaults
    b = next(ln for ln in lines if ln.startswith("| b |"))
    assert b == "| b | 20.0000 | - | 19.0000 | [5, 19] |"
    assert not any(ln.startswith("| k_acc |") for ln in lines)  # switched off everywhere
    assert "- b ended on a bound" in lines and lines[-1].startswith("Elapsed 12 s")


def test_paper_free_run_row() -> None:
    paper = {"scores": {"train": [{"theta_fit": 50.0, "beta_fit": 10.0, "theta_rmse": 0.1, "beta_rmse": 0.2}],
                        "test": [{"theta_fit": 40.0, "beta_fit": -20.0, "theta_rmse": 0.1, "beta_rmse": 0.2}]}}
    row = next(ln for ln in render_markdown(_result(), paper).splitlines() if ln.startswith("| free run"))
    assert "| 40.0 | 5.73 | -20.0 | 11.46 | - | - | 40.0 / -20.0 | 50.0 / 10.0 |" in row


def test_the_core_renders_no_markdown() -> None:
    assert not hasattr(P, "render_markdown") and "render_markdown" not in P.__all__
