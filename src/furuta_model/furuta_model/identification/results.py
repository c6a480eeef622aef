"""Results of an identification: :class:`IdentificationResult`, its per-experiment
:class:`ExperimentMetrics`, the :class:`PolishResult` and the record of every start.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from ..experiment import Experiment
from ..hybrid import Trajectory
from ..metrics import Scores
from ..optimize import OptimizeResult
from ..params import FurutaParams
from ..uncertainty import Uncertainty
from .config import IdentificationConfig


@dataclass(frozen=True)
class PolishResult:
    """Outcome of the least-squares polish (the one fitter, ``optimize.lsq.least_squares_fit``: trf, bounds)."""

    x: NDArray[np.float64]
    fun: float
    x_start: NDArray[np.float64]
    fun_start: float
    nfev: int
    njev: int
    evaluations: int
    status: int
    message: str
    success: bool
    active_bounds: tuple[str, ...]
    #: With first-sample states estimated: the cost after polishing the parameters alone from the
    #: measured first samples (NaN otherwise). Far above ``fun``, the measured samples misled the fit.
    fun_measured_x0: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {"x": self.x.tolist(), "fun": float(self.fun), "x_start": self.x_start.tolist(),
                "fun_start": float(self.fun_start), "nfev": self.nfev, "njev": self.njev,
                "evaluations": self.evaluations, "status": self.status, "message": self.message,
                "success": self.success, "active_bounds": list(self.active_bounds),
                "fun_measured_x0": float(self.fun_measured_x0)}



@dataclass(frozen=True)
class ExperimentMetrics:
    """Scores of one experiment under one parameter set (fit %, RMSE and MAE in rad or rad/s)."""

    name: str
    bag: str
    role: str
    protocol: str
    n_samples: int
    cost: float
    theta: Scores
    omega: Optional[Scores]
    beta: Scores
    beta_corrected: Scores
    x0: tuple[float, float, float, float]
    x0_estimated: bool
    drift: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"bag": self.bag, "name": self.name, "role": self.role, "protocol": self.protocol,
                "n_samples": self.n_samples, "cost": self.cost,
                "theta": self.theta.as_dict(), "omega": None if self.omega is None else self.omega.as_dict(),
                "beta": self.beta.as_dict(), "beta_corrected": self.beta_corrected.as_dict(),
                "x0": list(self.x0), "x0_estimated": self.x0_estimated, "drift": list(self.drift)}



@dataclass(frozen=True)
class StartRecord:
    """One optimizer start of a multi-start run."""

    seed: int
    fun: float
    polished_fun: Optional[float]
    nfev: int
    #: what the start was: "optimise", "start i/n", "restart i", "optimise (estimated x0)", "gentle records first"
    stage: str = "optimise"



@dataclass(frozen=True)
class IdentificationResult:
    """Everything an identification run produced (serialise with :mod:`furuta_model.io.results`).

    Attributes
    ----------
    params : FurutaParams
        The paper's six parameters of the final estimate (polished unless ``config.polish`` is off).
    named_params : dict
        Every parameter of the structure by name.
    x : ndarray
        The structure's parameter vector.
    cost, cost_per_sample : float
        Eq. 13 on the training data (rad^2) and divided by the counted samples.
    n_cost_samples : int
        Counted samples per output (sum over training experiments).
    optimizer : OptimizeResult
        The (best) global search, with its history.
    polish : PolishResult or None
    evaluations : int
        Parameter sets simulated over all training experiments, polish and curriculum included
        (the JIT warm-up excluded).
    iterations, iterations_to_converge : int
        Of the global search (the final stage of a curriculum).
    experiments : tuple of ExperimentMetrics
        Per experiment (train then test), final estimate.
    experiments_unpolished : tuple of ExperimentMetrics
        The same under the swarm's best, i.e. the paper's protocol (equal to ``experiments`` without
        polish).
    unpolished_params, unpolished_named, unpolished_cost
        The swarm's best.
    timing : dict
        Wall times in s: read, jit, optimise, polish, report (report filled by the caller).
    elapsed_s : float
        optimise + polish.
    seed : int
    config : IdentificationConfig
    provenance : tuple of dict
        Per experiment: name, role, source (bag path, topics, hash, ...).
    structure_name, protocol : str
    bounds : ndarray (d, 2)
    param_names : tuple of str
    x0 : dict name -> 4-tuple
        Initial states used per experiment (estimated or measured).
    drift : dict name -> tuple
        Drift coefficients per training experiment (rad, rad/s, ...); empty when off.
    warnings : tuple of str
        Estimates on a bound, short memory, diverged predictions, failed polish...
    starts : tuple of StartRecord
    curriculum : dict or None
        Gentle experiments and the stage-1 estimate, when a curriculum ran.
    memory, ts : GL memory and sample period the parameters belong to.
    uncertainty : Uncertainty or None
        Standard errors and correlations of the estimates (``config.uncertainty``; None when off).
    estimated_x0 : tuple of str
        The first-sample states estimated per experiment (empty: the measured first samples).
    fit, protocol_scores
        A measured-start protocol's least-squares fit and per-run scores (see the fields).
    """

    params: FurutaParams
    named_params: dict[str, float]
    x: NDArray[np.float64]
    cost: float
    cost_per_sample: float
    n_cost_samples: int
    optimizer: OptimizeResult
    polish: Optional[PolishResult]
    evaluations: int
    iterations: int
    iterations_to_converge: int
    experiments: tuple[ExperimentMetrics, ...]
    experiments_unpolished: tuple[ExperimentMetrics, ...]
    unpolished_params: FurutaParams
    unpolished_named: dict[str, float]
    unpolished_cost: float
    timing: dict[str, float]
    elapsed_s: float
    seed: int
    config: IdentificationConfig
    provenance: tuple[dict[str, Any], ...]
    structure_name: str
    protocol: str
    bounds: NDArray[np.float64]
    param_names: tuple[str, ...]
    x0: dict[str, tuple[float, float, float, float]]
    drift: dict[str, tuple[float, ...]]
    warnings: tuple[str, ...]
    starts: tuple[StartRecord, ...]
    curriculum: Optional[dict[str, Any]]
    memory: Optional[int]
    ts: float
    structure: Any = field(default=None, repr=False, compare=False)
    train: tuple[Experiment, ...] = field(default=(), repr=False, compare=False)
    test: tuple[Experiment, ...] = field(default=(), repr=False, compare=False)
    uncertainty: Optional[Uncertainty] = None
    estimated_x0: tuple[str, ...] = ()
    #: A protocol that starts from measured states of its own (closed loop, per-subsystem shooting):
    #: its least-squares fit (:class:`~furuta_model.protocols.ProtocolFit`, None without one) and its
    #: per-run scores ``{"train": [ExperimentScore], "test": [...]}`` (empty on the first-sample path).
    fit: Any = field(default=None, repr=False, compare=False)
    protocol_scores: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def summary(self, role: str = "test", polished: bool = True) -> dict[str, float]:
        """Mean fits over the experiments of ``role`` (``theta_fit``, ``beta_fit``, ``beta_corrected_fit``)."""
        ms = [m for m in (self.experiments if polished else self.experiments_unpolished) if m.role == role]
        if not ms:
            return {}
        return {"theta_fit": float(np.mean([m.theta.fit for m in ms])),
                "beta_fit": float(np.mean([m.beta.fit for m in ms])),
                "beta_corrected_fit": float(np.mean([m.beta_corrected.fit for m in ms])),
                "theta_rmse": float(np.mean([m.theta.rmse for m in ms])),
                "beta_rmse": float(np.mean([m.beta.rmse for m in ms])),
                "n": len(ms)}

    def predict(self, exp: Experiment, *, polished: bool = True) -> Trajectory:
        """Prediction of an experiment with the final (or the swarm's) estimate, as the metrics used."""
        if self.structure is None:
            raise InvalidInputError("this result carries no structure (deserialised?): cannot predict")
        x = self.x if polished else np.array([self.unpolished_named[n] for n in self.param_names])
        x0 = self.x0.get(exp.name) if polished else None
        return self.structure.predict(x, exp, x0, memory=self.memory)
