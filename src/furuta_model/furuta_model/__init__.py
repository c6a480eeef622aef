"""furuta_model: the pure-Python core of furuta (never imports rclpy).

Conventions, written once:

* SI units: angles in rad, rates in rad/s, voltage in V, time in s (float). Bag time stays int
  nanoseconds until :mod:`furuta_model.io` converts it.
* theta is the arm angle, counter-clockwise positive; beta the pendulum angle from the *downward*
  position, counter-clockwise positive (beta = pi is upright).
* The state order is the paper's: ``x = (theta, omega, beta, beta_dot)``.
* Arrays are time-major: a signal is ``(n_samples,)``, several are ``(n_samples, n_channels)``;
  batches of simulations are ``(n_sets, n_experiments, n_samples)``.
* Default sample period 0.002 s (500 Hz) and GL memory M = 50.

Quick use::

    from furuta_model import simulate, PAPER_PARAMS
    tr = simulate(PAPER_PARAMS, u, ts=0.002, memory=50)
"""
from .bias import CausalBiasCorrector, correct_offline
from .errors import ConfigError, DataError, FurutaError, InvalidInputError
from .fractional import gl_derivative, gl_weights
from .hybrid import BatchTrajectory, Stepper, Trajectory, simulate, simulate_batch, simulate_reference
from .metrics import Scores, fit_percent, mae, rmse, scores
from .params import BOUNDS, PAPER_PARAMS, PARAM_NAMES, UNITS, FurutaParams

__all__ = [
    "BOUNDS", "PAPER_PARAMS", "PARAM_NAMES", "UNITS", "FurutaParams",
    "Trajectory", "BatchTrajectory", "Stepper", "simulate", "simulate_batch", "simulate_reference",
    "gl_weights", "gl_derivative",
    "Scores", "fit_percent", "rmse", "mae", "scores",
    "CausalBiasCorrector", "correct_offline",
    "FurutaError", "InvalidInputError", "DataError", "ConfigError",
]
__version__ = "0.1.0"
from .experiment import Experiment  # noqa: E402
from .hybrid import batch_cost  # noqa: E402

__all__ += ["Experiment", "batch_cost"]
from .excitation import EnergyPump, make_excitation  # noqa: E402
from .generate import generate_paper_experiments, write_paper_bags  # noqa: E402
from .io.bags import read_experiment, read_experiments, write_experiment_bag  # noqa: E402
from .optimize import FOGWO, GWO, OptimizeResult, iterations_to_converge  # noqa: E402

__all__ += [
    "EnergyPump", "make_excitation", "generate_paper_experiments", "write_paper_bags",
    "read_experiment", "read_experiments", "write_experiment_bag",
    "GWO", "FOGWO", "OptimizeResult", "iterations_to_converge",
]
from . import protocols  # noqa: E402
from .controller import PDController  # noqa: E402
from .discrepancy import DiscoveryResult, discover, planted_experiments  # noqa: E402
from .effects import EFFECTS, Effect, EffectStructure, simulate_with_effects  # noqa: E402

__all__ += ["protocols", "PDController", "DiscoveryResult", "discover", "planted_experiments",
            "EFFECTS", "Effect", "EffectStructure", "simulate_with_effects"]
from .identification import IdentificationConfig, IdentificationResult, identify, load_config  # noqa: E402
from .structure import ModelStructure, MultipleShooting, PaperStructure, PreparedData  # noqa: E402

__all__ += ["IdentificationConfig", "IdentificationResult", "identify", "load_config",
            "ModelStructure", "MultipleShooting", "PaperStructure", "PreparedData"]
from .streaming import Prediction, StreamingPredictor  # noqa: E402

__all__ += ["Prediction", "StreamingPredictor"]
from .discrepancy import ShootingDiscoveryResult, discover_shooting  # noqa: E402

__all__ += ["ShootingDiscoveryResult", "discover_shooting"]
