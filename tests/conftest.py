"""Shared fixtures. ROS tests get their own domain id per session to stay off other graphs."""
from __future__ import annotations

import os
import pathlib

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("MPLBACKEND", "Agg")
_logdir = pathlib.Path(__file__).resolve().parent.parent / ".ros_log"
_logdir.mkdir(exist_ok=True)
os.environ.setdefault("ROS_LOG_DIR", str(_logdir))
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

REPO = pathlib.Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
QUBE_DATA = SHARED / "data" / "qube-servo2"


# ------------------------------------------------------------------------------------------------
# an identified physical model written from code (no committed result.json): near the QUBE-Servo 2's
# identified structure, with a delay of a non-integer number of samples and 12 effects switched on
PHYSICAL_VALUES = {"a": -0.77, "b": 17.2, "c_arm": 0.062, "r_react": 0.44, "u_off": -0.031, "delay": 0.00146,
                   "gl": 121.0, "d": 0.05, "c_pend": 0.14, "k_acc": 1.033, "k_cf": 0.9, "grav_off": 0.0035,
                   "k_th": 0.032, "v_arm": 0.166, "g_th": -0.0066, "c_s": 0.02}
PHYSICAL_EFFECTS = ("arm_acceleration_coupling", "centrifugal_term", "pendulum_reaction_on_arm",
                    "arm_coulomb_friction", "pendulum_coulomb_friction", "gravity_offset", "input_offset",
                    "input_delay", "arm_spring", "arm_friction_transition", "base_tilt", "arm_stiction")


def _physical_model(values=None, ts: float = 0.002):
    from furuta_model import _kernels_real as kr
    from furuta_model.io.results import IdentifiedModel

    vals = {n: float(kr.NEUTRAL.get(n, 0.0)) for n in kr.PHYS_NAMES}
    vals.update(PHYSICAL_VALUES if values is None else values)
    return IdentifiedModel("physical", vals, PHYSICAL_EFFECTS, ts, None)


import pytest  # noqa: E402


@pytest.fixture
def physical_model():
    """``physical_model(values=None, ts=0.002)``: an IdentifiedModel of the physical structure
    (:data:`PHYSICAL_VALUES` by default, every other parameter neutral)."""
    return _physical_model


@pytest.fixture
def physical_result(tmp_path) -> pathlib.Path:
    """A ``result.json`` of the physical model, written from code into ``tmp_path/physical``."""
    from furuta_model.io.results import model_to_dict, write_result

    return write_result(model_to_dict(_physical_model()), tmp_path / "physical")


# an identified free-run model with effects (EffectStructure), written from code as identify writes one
EFFECT_VALUES = {"arm_coulomb_friction": 0.05, "pendulum_coulomb_friction": 0.2, "input_delay": 0.0043,
                 "centrifugal_term": 0.5}


@pytest.fixture
def effect_model():
    """An IdentifiedModel of the free-run structure with :data:`EFFECT_VALUES` (the paper's six, M = 50)."""
    from furuta_model import PAPER_PARAMS
    from furuta_model.io.results import IdentifiedModel

    return IdentifiedModel.with_effects(PAPER_PARAMS, EFFECT_VALUES, memory=50)


@pytest.fixture
def effect_result(tmp_path, effect_model) -> pathlib.Path:
    """A ``result.json`` of the effect model (structure 'paper+<effects>', named_params), in ``tmp_path/effects``."""
    from furuta_model.io.results import model_to_dict, write_result

    return write_result(model_to_dict(effect_model), tmp_path / "effects")


# ------------------------------------------------------------------------------------------------
# a tiny identification (three short quantised records of the paper's model, a 10 x 6 search): what
# the result.json and report tests read
def _tiny_experiment(name: str, amp: float, f: float, n: int = 2000):
    import numpy as np

    from furuta_model import PAPER_PARAMS, Experiment, simulate

    ts, q = 0.002, 2 * np.pi / 2048
    t = np.arange(n) * ts
    u = amp * np.sin(2 * np.pi * f * t) + 0.2 * np.sin(2 * np.pi * 1.7 * t)
    tr = simulate(PAPER_PARAMS, u, ts=ts)
    return Experiment(name, ts, u, np.round(tr.theta / q) * q, np.round(tr.beta / q) * q, tr.omega, None,
                      (0.0, 0.0, 0.0, 0.0), {"bag": f"/bags/{name}"})


@pytest.fixture(scope="session")
def tiny_experiment():
    """``tiny_experiment(name, amp, f, n=2000)``: a quantised multisine record of the paper's model."""
    return _tiny_experiment


@pytest.fixture(scope="session")
def tiny_result():
    """An IdentificationResult of 2 training and 1 held-out tiny record (seed 0, 10 x 6, short polish)."""
    from furuta_model.identification import IdentificationConfig, identify

    cfg = IdentificationConfig(seed=0, population=10, iterations=6, polish_max_nfev=10, restarts=0)
    return identify([_tiny_experiment("tr1", 0.4, 0.7), _tiny_experiment("tr2", 0.3, 1.1)],
                    [_tiny_experiment("te1", 0.35, 0.5)], cfg)
