"""The logged QUBE PD controller: exact reproduction on every real run, filter maths, bad input."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model.controller import PDController
from furuta_model.errors import ConfigError, InvalidInputError

QUBE = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))
needs_data = pytest.mark.skipif(not CSVS, reason=f"real QUBE-Servo 2 data not found at {QUBE}")

C = PDController(6.0, 1.8, 30.0, 2.5, 50.0)


@needs_data
@pytest.mark.parametrize("path", CSVS, ids=[p.stem[-11:] for p in CSVS])
def test_reproduces_every_logged_run(path: pathlib.Path) -> None:
    d = np.genfromtxt(path, delimiter=",", names=True)
    c = PDController.from_toml(QUBE / "controller.toml")
    r = c.run(d["theta"], d["alpha"], ts=0.002, target_theta=d["target_theta"], target_alpha=d["target_alpha"],
              feedforward=d["feedforward"])
    assert np.max(np.abs(r.control_output - d["control_output"])) < 1e-9
    # the logged plant input is exactly the clipped command
    assert np.array_equal(d["plant_input"], np.clip(d["control_output"] + d["feedforward"], -10.0, 10.0))
    assert np.max(np.abs(r.plant_input - d["plant_input"])) < 1e-9
    assert np.array_equal(r.saturation, d["saturation"])


def test_first_sample_is_the_filter_step() -> None:
    # e[-1] = y[-1] = 0: the derivative sees a step, y[0] = tau e0 / (1 + tau ts)
    r = C.run([0.0, 0.0], [0.1, 0.1], ts=0.002)
    y0 = 50.0 * 0.1 / (1 + 50.0 * 0.002)
    assert r.d_alpha[0] == pytest.approx(y0, rel=1e-14)
    assert r.control_output[0] == pytest.approx(30.0 * 0.1 + 2.5 * y0, rel=1e-14)
    assert r.plant_input[0] == 10.0 and r.saturation[0] == 1.0


@settings(max_examples=30, deadline=None)
@given(slope=st.floats(-5, 5), tau=st.floats(5, 200))
def test_filtered_derivative_of_a_ramp_tends_to_its_slope(slope: float, tau: float) -> None:
    ts = 0.002
    n = int(20 / (tau * ts)) + 50  # many filter time constants
    e = slope * ts * np.arange(n)
    r = PDController(0, 1, 0, 0, tau).run(e, np.zeros(n), ts=ts)
    assert r.d_theta[-1] == pytest.approx(slope, abs=1e-6 * (1 + abs(slope)))


@settings(max_examples=30, deadline=None)
@given(k=st.floats(-3, 3), seed=st.integers(0, 2**16))
def test_control_output_is_linear_in_the_errors(k: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    th, al = rng.normal(0, 0.1, 200), rng.normal(0, 0.05, 200)
    a = C.run(th, al, ts=0.002).control_output
    b = C.run(k * th, k * al, ts=0.002).control_output
    np.testing.assert_allclose(b, k * a, atol=1e-10)


def test_toml_round_trip_and_errors(tmp_path: pathlib.Path) -> None:
    c = PDController.from_toml_text(C.to_toml())
    assert c == C
    with pytest.raises(ConfigError, match="lacks keys.*tau"):
        PDController.from_toml_text("kp_theta = 1\nkd_theta = 1\nkp_alpha = 1\nkd_alpha = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        PDController.from_toml_text("kp_theta = = 1")
    with pytest.raises(ConfigError, match="unknown controller keys.*ki"):
        PDController.from_toml_text(C.to_toml() + "ki = 3\n")
    with pytest.raises(ConfigError, match="tau"):
        PDController.from_toml_text(C.to_toml().replace("tau = 50.0", "tau = -1.0"))
    with pytest.raises(ConfigError, match="cannot read"):
        PDController.from_toml(tmp_path / "missing.toml")


def test_bad_arguments() -> None:
    with pytest.raises(InvalidInputError, match="kp_theta"):
        PDController(math.nan, 1, 1, 1, 50)
    with pytest.raises(InvalidInputError, match="alpha must have 3"):
        C.run([0.0, 0.0, 0.0], [0.0], ts=0.002)
    with pytest.raises(InvalidInputError, match="ts"):
        C.run([0.0], [0.0], ts=0.0)
    with pytest.raises(InvalidInputError, match="feedforward has non-finite"):
        C.run([0.0, 0.0], [0.0, 0.0], ts=0.002, feedforward=[0.0, math.inf])
