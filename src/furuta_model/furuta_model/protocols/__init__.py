"""The physical real-data structure and the protocols as objects over a structure.

:class:`PhysicalStructure` is the structure family's (:class:`furuta_model.family.Structure`)
member stepped by the explicit scheme of :mod:`furuta_model._kernels_real`: the vector
:data:`PHYS_NAMES` with the effects of its registrations switched on (an effect registered with its
term as an expression, ``registry.Physical(kernel=...)``, appends its parameter and runs in
``_kernels_real``'s source compiled with that term, :attr:`PhysicalStructure.kernels`). A protocol turns a structure
into predictions of data and takes the structure it works on (``structure=``):

* :class:`FreeRun` -- the paper's protocol over any structure of the family (a GL structure's own
  kernels; the physical structure's plant alone); :class:`furuta_model.structure.MultipleShooting`
  wraps it (or any protocol) for restarts every H samples.

The paper's free-run output error cannot fit a pendulum balanced at its unstable upright by a
controller: replaying the logged voltage open loop diverges for any model error. Three protocols
of the physical structure make such data identifiable; each is a
:class:`~furuta_model.structure.ModelStructure` (``name``, ``param_names``, ``bounds``, ``cost``,
``predict``, ``to_dict``, ``base_params``), and each, like :class:`FreeRun`, also has ``residuals``,
``x_init`` and ``describe``, so the global search (:func:`search`: FOGWO, GWO, DE) and the least
squares (:func:`fit`) take any of them:

* :class:`ClosedLoop` -- *closed-loop output error*: the controller that ran (read from the
  experiment, see :func:`furuta_model.io.csv_import.controller_of`, or given) is simulated in the
  loop from the logged references and feedforward; the simulation starts at ``start_time``
  (default 0.5 s, after the saturated start) from the measured state (angles as measured, rates from
  a zero-phase smoothed derivative, :class:`Smoothing`) and the controller's derivative-filter
  states obtained by running it over the measured record up to that sample; the delay line holds
  the logged plant inputs. Predicts theta and beta; parameters: all of :data:`PHYS_NAMES`.
  With ``lead_in`` (a quiet window before ``start_time``), constants of each run (the pendulum
  encoder's zero, the arm's holding offset: :data:`LEAD_IN_ESTIMATES`) are estimated from that run's
  own lead-in, the same way for every run, like its initial state (:func:`lead_in_means`).
* :class:`ShootingPendulum` -- *multiple shooting of the pendulum*: re-initialised from the measured
  ``(beta, beta_dot)`` every ``horizon`` samples (default 50) and driven by the measured arm
  velocity and acceleration (zero-phase low-pass ``accel_cutoff``, default 12 Hz). The initial
  angle is by default the smoothed one (``initial_angle="smoothed"``: half an encoder count of
  error in a raw initial angle grows over a window near the unstable upright; measured on the
  training runs, 96.9 % against 96.3 % with the raw angle).
  Parameters: :data:`PEND_NAMES`.
* :class:`ShootingServo` -- *multiple shooting of the arm*: re-initialised from the measured
  ``(theta, omega)`` every ``horizon`` samples (default 100), driven by the logged applied voltage
  (delayed) and the pendulum's measured reaction. Parameters: :data:`SERVO_NAMES`.

The paper's structure with its free run is :class:`furuta_model.structure.PaperStructure`
(``FreeRun(PaperStructure())`` is the same cost, as a protocol object).

Multiple-shooting figures are always to be read beside :func:`constant_velocity_baseline` (the
same windows predicted by ``x[s] + (k - s) Ts xdot[s]``): at short horizons that looks good too.

Model and units: :mod:`furuta_model._kernels_real`. ``alpha`` is fixed at 1 (integer-order servo):
on the QUBE-Servo 2 the fitted order is 1.000 once the input delay (about 2 samples) is modelled.

Modules, one idea each (this package re-exports their public names):

* :mod:`.parameters` -- the physical structure's parameter names, start values, neutral values and
  bounds (derived from :mod:`furuta_model.registry`);
* :mod:`.signals` -- the measured signals and their zero-phase smoothing (:class:`Smoothing`,
  :func:`real_signals`), the experiments a protocol is given;
* :mod:`.lead_in` -- per-run constants estimated from a run's own lead-in (:func:`lead_in_means`);
* :mod:`.physical` -- :class:`PhysicalStructure`, and what every protocol over it shares (``_Physical``);
* :mod:`.free_run` -- :class:`FreeRun`, the free run over any structure;
* :mod:`.closed_loop` -- :class:`ClosedLoop`, the controller in the loop;
* :mod:`.horizon` -- :class:`HorizonPrediction`, the twin's k-step-ahead criterion (from its own estimate);
* :mod:`.closed_loop_gl` -- :class:`GLClosedLoop`, the same loop over a GL-scheme structure (``ClosedLoop(structure=...)``);
* :mod:`.shooting` -- :class:`ShootingPendulum`, :class:`ShootingServo`, :func:`constant_velocity_baseline`;
* :mod:`.fitting` -- :func:`search`, :func:`fit`, :func:`fit_per_run`, :func:`evaluate` and their results;
* :mod:`.config` -- :class:`RealDataConfig`, :func:`load_real_config`, :func:`is_real_data_config`;
* :mod:`.pipeline` -- :func:`identify_real` (the real-data config's recipe: every stage one
  :func:`furuta_model.identification.identify` of its protocol), :class:`RealDataResult`,
  :func:`paper_free_run`.

The Markdown report of a :class:`RealDataResult` is rendered beside the CLIs
(``furuta_identifier.report_real.render_markdown``), not here.
"""
from __future__ import annotations

from .closed_loop import ClosedLoop
from .closed_loop_gl import GLClosedLoop
from .config import PROTOCOL_NAMES, RealDataConfig, is_real_data_config, load_real_config
from .free_run import FreeRun
from .horizon import HorizonPrediction
from .fitting import ExperimentScore, ProtocolFit, bound_warnings, evaluate, fit, fit_per_run, search
from .lead_in import LEAD_IN_ESTIMATES, lead_in_applied, lead_in_means, lead_in_shift, lead_in_unquiet
from .parameters import (ALL_EFFECTS, BASE_BOUNDS, BASE_NAMES, BASE_NOMINAL, DEFAULT_BOUNDS, EFFECT_PARAMS, NEUTRAL,
                         NOMINAL, PEND_NAMES, PHYS_NAMES, SERVO_NAMES)
from .physical import DEFAULT_DELAY, PhysicalStructure, _Physical  # _Physical: the base every protocol shares
from .pipeline import RealDataResult, identify_real, paper_free_run
from .shooting import FAST_ARM, START_RATES, ShootingPendulum, ShootingServo, constant_velocity_baseline
from .signals import RealSignals, Smoothing, real_signals

__all__ = [
    "PhysicalStructure", "DEFAULT_DELAY", "FreeRun", "search", "PHYS_NAMES", "SERVO_NAMES", "PEND_NAMES", "NOMINAL", "NEUTRAL", "DEFAULT_BOUNDS", "EFFECT_PARAMS", "ALL_EFFECTS",
    "Smoothing", "RealSignals", "real_signals", "ClosedLoop", "HorizonPrediction", "GLClosedLoop", "ShootingPendulum", "ShootingServo",
    "constant_velocity_baseline", "ProtocolFit", "fit", "fit_per_run", "bound_warnings", "evaluate", "ExperimentScore",
    "RealDataConfig", "RealDataResult", "load_real_config", "identify_real", "PROTOCOL_NAMES",
    "paper_free_run", "is_real_data_config", "LEAD_IN_ESTIMATES", "lead_in_applied", "lead_in_means", "lead_in_shift",
    "lead_in_unquiet", "START_RATES", "FAST_ARM",
]
