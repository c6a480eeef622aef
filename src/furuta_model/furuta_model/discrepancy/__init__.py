"""The discrepancy workflow: find where model and data disagree, name the missing effect, add it.

Steps (issue 5):

1. identify the base model (the paper's six parameters; :func:`furuta_model.identification.identify`:
   FOGWO + least-squares polish), measure its held-out gap;
2. analyse the residuals (:func:`analyse_residuals`): per subsystem (servo theta, pendulum beta), in
   time segments, against states and input (binned equation errors vs omega, sign omega, |u|, beta,
   beta_dot, theta_ddot), whiteness and input cross-correlation tests with 99 % bounds (as MATLAB
   ``resid``), and a sparse (sequentially thresholded) regression of the *equation errors* of the servo
   and the pendulum on a library of candidate terms;
3. rank the candidate effects of :data:`furuta_model.effects.EFFECTS`: a first-order score
   (Lagrange-multiplier) test at the current estimate pre-ranks all of them; the ``n_refit`` best are
   refitted, each added to the model with the base parameters free (a 1-D scan of the new parameter,
   then a joint least-squares fit), and ranked by BIC on the training data;
4. the BIC-best candidate is kept only if **both** ``BIC`` improves by more than :data:`BIC_MARGIN`
   (10) **and** the held-out cost drops by more than :data:`HELDOUT_MIN_DROP` (2 %) of its value; a
   parameter fitted to noise lowers the training cost by about one noise variance and does not lower
   the held-out cost at all, so neither test alone is enough and both together keep clean data clean.
   Repeat until no candidate passes or ``max_effects`` effects are named.

Structure the library cannot explain is reported as *unexplained* (:func:`unexplained_structure`):
a channel whose final held-out residual fails the whiteness test, is dominated by slow structure
(variance ratio to the difference variance above :data:`SLOW_RATIO`) and is well above the encoder
quantisation floor.

Information criterion: ``BIC = N ln(SSE/N) + d ln N`` with ``N`` the number of counted residual
samples (theta and beta) and ``SSE`` the Eq. 13 cost. In every cost, fit and residual of this package
the initial arm angle theta0 of each experiment is estimated in closed form (theta feeds nothing back,
so the best theta0 removes the mean theta residual): a single noisy first sample would otherwise
offset theta for the whole run, and effects would be named for fixing that offset.

Modules, one idea each (this package re-exports their public names):

* :mod:`.keep_rule` -- BIC and the held-out drop, the keep rule both loops share;
* :mod:`.inputs` -- experiments or bag paths a loop is given;
* :mod:`.fit` -- free-run data (``_Data``, a ``PreparedData``), :class:`Fit`, :func:`fit_structure`
  (the Levenberg-Marquardt of the one fitter, ``optimize.lsq``);
* :mod:`.residuals` -- :func:`analyse_residuals`, :func:`equation_errors`, :func:`unexplained_structure`;
* :mod:`.candidates` -- :func:`score_candidates`, a candidate's start scan and local refit;
* :mod:`.restate` -- first-sample states of records that do not start at rest;
* :mod:`.freerun` -- the free-run loop :func:`discover` and :class:`DiscoveryResult`;
* :mod:`.planted` -- planted-truth data (:func:`planted_experiments`, :func:`draw_magnitude`);
* :mod:`.shooting_data` -- the per-subsystem multiple-shooting simulation (``_ShootData``), its terms and bounds;
* :mod:`.shooting_fit` -- :func:`fit_shooting` and :class:`ShootingFit`;
* :mod:`.closed_loop` -- closed-loop held-out figures of a multiple-shooting model;
* :mod:`.shooting` -- the multiple-shooting loop :func:`discover_shooting` and :class:`ShootingDiscoveryResult`.
"""
from __future__ import annotations

from ..effects import EFFECTS
from ..registry import PLANT_RANGES, SHOOTING_EFFECTS, SHOOTING_ONLY_EFFECTS, SIGNATURE
from .candidates import score_candidates
from .closed_loop import closed_loop_heldout
from .fit import Fit, _Data, _fits, fit_structure
from .freerun import CRITERION, DiscoveryResult, Step, discover
from .inputs import ProgressFn
from .keep_rule import BIC_MARGIN, HELDOUT_MIN_DROP
from .planted import draw_magnitude, excitation, planted_experiments
from .residuals import SLOW_RATIO, analyse_residuals, equation_errors, unexplained_structure
from .restate import RESTATE_ROUNDS, _restate
from .shooting import (SHOOTING_CRITERION, SHOOTING_MIN_FIT_GAIN, ShootingDiscoveryResult, ShootingStep,
                       discover_shooting, shooting_library)
from .shooting_data import (SHOOTING_BASE, SHOOTING_TERMS, _shoot_start, _ShootData, shooting_bounds,
                            shooting_physical_terms)
from .shooting_fit import ShootingFit, fit_shooting

# Private names re-exported for their users outside the package: _Data, _fits, _restate
# (scripts/bench_discover.py), _ShootData (furuta_identifier.cli_discover, tests), _shoot_start
# (tests/furuta_model/test_registry.py). EFFECTS is the registry's free-run view, as before.

__all__ = [
    "BIC_MARGIN", "HELDOUT_MIN_DROP", "SLOW_RATIO", "Fit", "Step", "DiscoveryResult", "discover",
    "fit_structure", "analyse_residuals", "score_candidates", "unexplained_structure", "planted_experiments",
    "PLANT_RANGES", "equation_errors", "SHOOTING_EFFECTS", "SHOOTING_ONLY_EFFECTS", "SHOOTING_BASE", "SHOOTING_CRITERION", "SHOOTING_MIN_FIT_GAIN", "ShootingFit",
    "ShootingStep", "ShootingDiscoveryResult", "discover_shooting", "fit_shooting", "shooting_bounds",
    "SHOOTING_TERMS", "shooting_physical_terms", "shooting_library", "SIGNATURE",
]
