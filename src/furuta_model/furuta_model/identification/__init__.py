"""Identification pipeline: global search (FOGWO, GWO, DE), least-squares polish, metrics.

``identify(train, test, config)`` fits a model structure (default: the paper's six parameters,
:class:`~furuta_model.structure.PaperStructure`) to training experiments by minimising Eq. 13, then
scores the fit on every experiment. It only talks to the model through the
:class:`~furuta_model.structure.ModelStructure` protocol, so structures with extra effects or other
prediction protocols plug in unchanged: every protocol object, the closed loop and the per-subsystem
multiple shooting of :mod:`furuta_model.protocols` included (each says by its ``first_sample_state``
whether it starts from a record's first-sample state or from measured states of its own).

The default pipeline is FOGWO (25 wolves x 60 iterations, the paper's budget) followed by a
least-squares polish from the best wolf (scipy's trf through the one fitter,
:func:`furuta_model.optimize.lsq.least_squares_fit`, on the weighted residual vector of Eq. 13,
bounds respected). At the paper's budget neither GWO nor FOGWO converges on this
problem (the servo parameters lie on a ridge, corr(a, b) ~ -0.9997) while the problem is locally very
well posed, so the polish reaches the truth where the swarm alone does not. ``polish=False`` is the
paper's protocol; every result carries both figures ("without polish" is the swarm's best).

Options beyond the paper, for data the paper's protocol cannot fit:

* ``protocol="multiple-shooting"``: the pendulum re-initialised from the measurement every ``horizon``
  samples (data near the unstable upright; closed loop).
* ``estimate_x0``: each experiment's initial state (default beta0 and beta_dot0) as nuisance
  parameters within a small box around the measured one (a sub-count beta0 error near the top raises
  the cost 20-fold).
* ``curriculum``: fit the gentlest experiments (smallest max |beta|) first, then all from there.
* ``drift_order`` 0 or 1: a per-experiment polynomial drift on the measured beta, estimated with the
  parameters by variable projection (eliminated in closed form at every evaluation), instead of only
  correcting after the fact (0.02 rad of drift biases alpha by about -0.007).

Costs are raw Eq. 13 sums (rad^2) and also per counted sample.

Modules, one idea each (this package re-exports their public names):

* :mod:`.config` -- :class:`IdentificationConfig`, :func:`load_config`, the option lists;
* :mod:`.objective` -- :class:`Objective`: structure parameters, nuisance initial states, drift by
  variable projection;
* :mod:`.results` -- :class:`IdentificationResult`, :class:`ExperimentMetrics`, :class:`PolishResult`;
* :mod:`.search` -- the global search (FOGWO, GWO, DE);
* :mod:`.polish` -- the least-squares polish (:func:`polish`, :func:`jacobian`);
* :mod:`.starts` -- one start (search + staged polish), top-level for process pools;
* :mod:`.scoring` -- per-experiment metrics of a fitted structure;
* :mod:`.prepare` -- what :func:`identify` fixes before the search (inputs, structure, bounds,
  data, states, objectives);
* :mod:`.stages` -- the starts :func:`identify` runs (JIT warm-up, curriculum, main and further starts);
* :mod:`.finish` -- the final evaluation, initial states, metrics, warnings and uncertainty;
* :mod:`.pipeline` -- :func:`identify`, the stages in order;
* :mod:`.measured` -- :func:`identify` of a protocol that starts from measured states of its own
  (``first_sample_state`` False: the closed loop, the per-subsystem multiple shooting of
  :mod:`furuta_model.protocols`): its search and least-squares fit, scored from its ``start_time``.
"""
from __future__ import annotations

from .config import (BIAS_MODES, OPTIMIZERS, PROTOCOLS, STATE_NAMES, UNCERTAINTY_METHODS, IdentificationConfig,
                     ProgressFn, load_config)
from .objective import Objective
from .pipeline import identify
from .polish import jacobian, polish
from .prepare import _auto_states
from .results import ExperimentMetrics, IdentificationResult, PolishResult, StartRecord
from .starts import _staged_polish

# _auto_states and _staged_polish are re-exported for tests/furuta_model/test_identification.py.

__all__ = [
    "IdentificationConfig", "IdentificationResult", "ExperimentMetrics", "PolishResult", "Objective",
    "identify", "load_config", "OPTIMIZERS", "PROTOCOLS", "STATE_NAMES",
]
