"""furuta_model: the pure-Python core of furuta (never imports rclpy).

Conventions, written once:

* SI units: angles in rad, rates in rad/s, voltage in V, time in s (float). Bag time stays int
  nanoseconds until :mod:`furuta_model.io` converts it.
* theta is the arm angle, counter-clockwise positive; beta the pendulum angle from the *downward*
  position, counter-clockwise positive (beta = pi is upright).
* The state order is the paper's: ``x = (theta, omega, beta, beta_dot)``.
* Arrays are time-major: a signal is ``(n_samples,)``, several are ``(n_samples, n_channels)``;
  batches of simulations are ``(n_sets, n_experiments, n_samples)``.
* Default sample period 0.002 s (500 Hz) and GL memory M = 50: ``params.DEFAULT_TS`` and
  ``params.DEFAULT_MEMORY``, the one owner of both; full memory is ``None`` (``params.parse_memory``
  reads ``"full"`` and ``0``).

Quick use::

    from furuta_model import simulate, PAPER_PARAMS
    tr = simulate(PAPER_PARAMS, u, ts=0.002, memory=50)
"""
from .errors import ConfigError, DataError, FurutaError, InvalidInputError
from .params import BOUNDS, DEFAULT_MEMORY, DEFAULT_TS, PAPER_PARAMS, PARAM_NAMES, UNITS, FurutaParams, parse_memory

__version__ = "0.1.0"

#: Everything else loads on first use (PEP 562), so ``import furuta_model.io.bags`` or a node that
#: needs the Stepper does not pay for scipy.signal/stats, the identification and discovery stack
#: (measured: 8-10 s of wall time per ROS node process on the loaded 2-core machine, 2.5 s of CPU).
#: Add a new export here as ``name: submodule``.
_LAZY: dict[str, str] = {
    "CausalBiasCorrector": "bias", "correct_offline": "bias",
    "gl_derivative": "fractional", "gl_weights": "fractional",
    "BatchTrajectory": "hybrid", "Stepper": "hybrid", "Trajectory": "hybrid", "simulate": "hybrid",
    "simulate_batch": "hybrid", "simulate_reference": "hybrid", "batch_cost": "hybrid",
    "Scores": "metrics", "fit_percent": "metrics", "mae": "metrics", "rmse": "metrics", "scores": "metrics",
    "Experiment": "experiment",
    "EnergyPump": "excitation", "make_excitation": "excitation",
    "generate_paper_experiments": "generate", "write_paper_bags": "generate",
    "read_experiment": "io.bags", "read_experiments": "io.bags", "write_experiment_bag": "io.bags",
    "FOGWO": "optimize", "GWO": "optimize", "OptimizeResult": "optimize", "iterations_to_converge": "optimize",
    "PDController": "controller",
    "DiscoveryResult": "discrepancy", "discover": "discrepancy", "planted_experiments": "discrepancy",
    "ShootingDiscoveryResult": "discrepancy", "discover_shooting": "discrepancy",
    "EFFECTS": "effects", "Effect": "effects", "EffectStructure": "effects", "simulate_with_effects": "effects",
    "IdentificationConfig": "identification", "IdentificationResult": "identification",
    "identify": "identification", "load_config": "identification",
    "ModelStructure": "structure", "MultipleShooting": "structure", "PaperStructure": "structure",
    "PreparedData": "structure",
    "Prediction": "streaming", "StreamingPredictor": "streaming",
    "make_plant": "plant",
    "Structure": "family",
}
_SUBMODULES = ("protocols",)

__all__ = [
    "BOUNDS", "PAPER_PARAMS", "PARAM_NAMES", "UNITS", "FurutaParams", "DEFAULT_MEMORY", "DEFAULT_TS", "parse_memory",
    "FurutaError", "InvalidInputError", "DataError", "ConfigError",
    *_LAZY, *_SUBMODULES,
]


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
