"""Configuration of real-data identification (:class:`RealDataConfig`, the ``real_data:`` section of
``src/furuta_identifier/config/qube-servo2.yaml``) and reading it (:func:`load_real_config`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from ..controller import PDController
from ..errors import ConfigError, InvalidInputError
from ..metrics import DEFAULT_TRANSIENT
from .closed_loop import ClosedLoop
from .horizon import HorizonPrediction
from .lead_in import _check_lead_in
from .parameters import ALL_EFFECTS, BASE_NAMES, EFFECT_PARAMS
from .physical import PhysicalStructure
from .shooting import FAST_ARM, START_RATES, ShootingPendulum, ShootingServo
from .signals import Smoothing


PROTOCOL_NAMES: tuple[str, ...] = ("free-run", "multiple-shooting", "closed-loop")
#: The options of ``closed_loop.horizon_stage`` (:class:`HorizonPrediction`'s, and the stage's budget).
HORIZON_STAGE_KEYS = ("horizon", "window", "stride", "iterations", "scored", "closed_loop_weight", "window_drive",
                      "max_nfev")
_REAL_KEYS = {"protocol", "structure", "effects", "delay", "controller", "start_time", "smoothing",
              "multiple_shooting", "closed_loop", "bounds", "split", "data", "fixed"}



@dataclass(frozen=True)
class RealDataConfig:
    """Configuration of real-data identification (``src/furuta_identifier/config/qube-servo2.yaml``).

    Attributes
    ----------
    protocol : {"closed-loop", "multiple-shooting", "free-run"}
        The protocol whose parameters are the result. ``closed-loop`` runs the multiple-shooting
        fits first (they initialise it); ``multiple-shooting`` stops there; ``free-run`` is the
        paper's structure and protocol (reported for comparison, it fails on closed-loop data).
    structure : {"physical", "paper"}
    effects : tuple of str
        Effects switched on: of :data:`ALL_EFFECTS`, or physical terms registered with
        ``registry.Physical(kernel=...)`` (their parameters follow ``PHYS_NAMES`` in ``result.json``).
    delay : float
        Start value of the input delay, s (fitted with the ``input_delay`` effect).
    controller : PDController or None
        For experiments that carry none (each imported bag carries its own).
    start_time : float
        Start of every prediction and of the scores, s.
    smoothing : Smoothing
    pendulum_horizon, servo_horizon : int
        Multiple-shooting horizons, samples.
    pendulum_start_rate : str
        The pendulum's multiple-shooting window start rate (:data:`START_RATES`): ``central``, the
        smoothed central derivative; ``integrator``, that rate moved to the one the semi-implicit Euler
        step carries (``rate - Ts/2 d(rate)/dt``; the integrator's rate state is the backward
        difference). The servo's windows keep the central rate.
    pendulum_fast_arm : str
        :data:`FAST_ARM`: add to the pendulum's multiple-shooting prediction its response to the arm's
        motion above the drive's cut-off, ``k_acc cos(beta)`` times that motion, taken from the encoder
        (``measured``) or from the logged voltage through the servo fit's input gain (``voltage``;
        :func:`identify_real` hands the servo estimate to the pendulum); ``none``: the prediction of the
        smoothed drive alone.
    curriculum : tuple of (int or None)
        Closed-loop restart horizons fitted in turn (None: one run from ``start_time``, the reported
        closed-loop protocol).
    max_nfev : int
        Least-squares budget per stage.
    per_run : tuple of str
        Closed-loop parameters fitted with one value per training run (:func:`fit_per_run`); a run
        not in the fit is predicted with their mean. Empty: every parameter shared.
    lead_in : (float, float) or None
        A quiet window ``[t_a, t_b]`` (s) in which every run only balances; with it, every protocol
        starts (and is scored) from ``max(start_time, t_b)`` and the constants ``lead_in_estimate``
        (of :data:`LEAD_IN_ESTIMATES`) are estimated per run from that run's own lead-in, train and
        held-out runs alike (:class:`ClosedLoop`). The fitted ``grav_off``/``u_off`` are then a
        shared correction to those estimates.
    lead_in_estimate : tuple of str
    w_theta, w_beta : float
        Closed-loop cost weights.
    horizon_stage : mapping or None
        ``closed_loop.horizon_stage``: a last stage after the curriculum, the twin's own criterion
        (:class:`HorizonPrediction`: the k-step-ahead prediction error from the horizon predictor's
        moving-horizon estimate), its options (:data:`HORIZON_STAGE_KEYS`: ``horizon``, ``window``,
        ``stride``, ``iterations``, ``scored``, ``closed_loop_weight``, ``window_drive``) and its
        ``max_nfev``; its fit is then the closed-loop result. None (default): no such stage.
    bounds : dict
        Overrides of :data:`DEFAULT_BOUNDS`.
    fixed : dict
        Values of parameters not searched.
    train, test : tuple of str
        Default split (file stems), used when the caller gives none.
    data : str, tuple of str or None
        Default data directory, or several (runs of several controllers; each run is looked up in
        them in turn). Relative paths are relative to the repository root.
    """

    protocol: str = "closed-loop"
    structure: str = "physical"
    effects: tuple[str, ...] = ALL_EFFECTS
    delay: float = 0.004
    controller: PDController | None = None
    start_time: float = DEFAULT_TRANSIENT
    smoothing: Smoothing = Smoothing()
    pendulum_horizon: int = 50
    servo_horizon: int = 100
    initial_angle: str = "smoothed"
    pendulum_start_rate: str = "central"
    pendulum_fast_arm: str = "none"
    curriculum: tuple[int | None, ...] = (250, 1000, 3000, None)
    max_nfev: int = 40
    per_run: tuple[str, ...] = ()
    lead_in: tuple[float, float] | None = None
    lead_in_estimate: tuple[str, ...] = ()
    w_theta: float = 1.0
    w_beta: float = 10.0
    horizon_stage: Mapping[str, Any] | None = None
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    fixed: Mapping[str, float] = field(default_factory=dict)
    train: tuple[str, ...] = ()
    test: tuple[str, ...] = ()
    data: str | tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOL_NAMES:
            raise ConfigError(f"config key 'protocol' must be one of {list(PROTOCOL_NAMES)}, got {self.protocol!r}")
        if self.structure not in ("physical", "paper"):
            raise ConfigError(f"config key 'structure' must be 'physical' or 'paper', got {self.structure!r}")
        bad = [e for e in self.effects if e not in EFFECT_PARAMS]  # built-in, or registered with Physical(kernel=)
        if bad:
            raise ConfigError(f"config key 'effects': unknown {bad}; known {list(ALL_EFFECTS)} and the physical terms "
                              f"registered with registry.Physical(kernel=...)")
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, float)) or not 0 <= self.delay <= 0.1:
            raise ConfigError(f"config key 'delay' must be a start value in s within [0, 0.1], got {self.delay!r}")
        for k, lo in (("pendulum_horizon", 2), ("servo_horizon", 2), ("max_nfev", 1)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"config key {k!r} must be an integer >= {lo}, got {v!r}")
        for h in self.curriculum:
            if h is not None and (isinstance(h, bool) or not isinstance(h, int) or h < 2):
                raise ConfigError(f"config key 'closed_loop.curriculum' entries must be integers >= 2 or null, got {h!r}")
        if self.initial_angle not in ("measured", "smoothed"):
            raise ConfigError(f"config key 'multiple_shooting.initial_angle' must be 'measured' or 'smoothed', "
                              f"got {self.initial_angle!r}")
        if self.pendulum_start_rate not in START_RATES:
            raise ConfigError(f"config key 'multiple_shooting.pendulum_start_rate' must be one of "
                              f"{list(START_RATES)}, got {self.pendulum_start_rate!r}")
        if self.pendulum_fast_arm not in FAST_ARM:
            raise ConfigError(f"config key 'multiple_shooting.pendulum_fast_arm' must be one of {list(FAST_ARM)}, "
                              f"got {self.pendulum_fast_arm!r}")
        if not self.curriculum or self.curriculum[-1] is not None:
            raise ConfigError("config key 'closed_loop.curriculum' must end with null (the full closed-loop run)")
        on = set(BASE_NAMES) | {EFFECT_PARAMS[e] for e in self.effects}
        try:
            _check_lead_in(self.lead_in, self.lead_in_estimate, max(self.start_time, (self.lead_in or (0, 0))[1]))
        except ConfigError as e:
            raise ConfigError(f"config key 'closed_loop': {e}") from None
        need = {"grav_off": "gravity_offset", "u_off": "input_offset"}
        bad = [need[p] for p in self.lead_in_estimate if p not in on]
        if bad:
            raise ConfigError(f"config key 'closed_loop.lead_in_estimate' needs the effects {bad} switched on")
        if self.horizon_stage is not None:
            hs = self.horizon_stage
            if not isinstance(hs, Mapping) or set(hs) - set(HORIZON_STAGE_KEYS):
                raise ConfigError(f"config key 'closed_loop.horizon_stage' must be a mapping of "
                                  f"{list(HORIZON_STAGE_KEYS)}, got {hs!r}")
            if self.per_run:
                raise ConfigError("config key 'closed_loop.horizon_stage' fits shared parameters only: drop "
                                  "'closed_loop.per_run'")
            v = hs.get("max_nfev", self.max_nfev)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"config key 'closed_loop.horizon_stage.max_nfev' must be an integer >= 1, got {v!r}")
            try:
                HorizonPrediction(**{k: w for k, w in hs.items() if k != "max_nfev"})
            except (InvalidInputError, TypeError) as e:
                raise ConfigError(f"config key 'closed_loop.horizon_stage': {e}") from None
        bad = [p for p in self.per_run if p not in on or p in self.fixed]
        if bad:
            raise ConfigError(f"config key 'closed_loop.per_run': {bad} are not fitted parameters of the configured "
                              f"structure (switched-on effects' parameters and {list(BASE_NAMES)})")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], *, source: str = "config") -> "RealDataConfig":
        """Build from the YAML mapping (unknown keys raise, naming the key)."""
        if not isinstance(m, Mapping):
            raise ConfigError(f"{source}: must be a mapping, got {type(m).__name__}")
        unknown = sorted(set(m) - _REAL_KEYS)
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {sorted(_REAL_KEYS)})")
        kw: dict[str, Any] = {}
        for k in ("protocol", "structure", "delay", "start_time", "data"):
            if k in m:
                kw[k] = m[k]
        if isinstance(kw.get("data"), (list, tuple)):  # runs of several data sets (one per controller)
            kw["data"] = tuple(str(d) for d in kw["data"])
        if "effects" in m:
            kw["effects"] = tuple(m["effects"] or ())
        if m.get("controller") is not None:
            c = m["controller"]
            if not isinstance(c, Mapping):
                raise ConfigError(f"{source}: 'controller' must be a mapping of gains (kp_theta, kd_theta, "
                                  f"kp_alpha, kd_alpha, tau)")
            kw["controller"] = PDController.from_mapping(c, source=f"{source}: controller")
        try:
            kw["smoothing"] = Smoothing.from_mapping(m.get("smoothing"))
        except (InvalidInputError, TypeError) as e:
            raise ConfigError(f"{source}: smoothing: {e}") from None
        ms = dict(m.get("multiple_shooting") or {})
        for k in ms:
            if k not in ("pendulum_horizon", "servo_horizon", "initial_angle", "pendulum_start_rate",
                         "pendulum_fast_arm"):
                raise ConfigError(f"{source}: unknown key 'multiple_shooting.{k}' (pendulum_horizon, servo_horizon, "
                                  f"initial_angle, pendulum_start_rate, pendulum_fast_arm)")
        kw.update(ms)
        cl = dict(m.get("closed_loop") or {})
        for k in cl:
            if k not in ("curriculum", "max_nfev", "w_theta", "w_beta", "per_run", "lead_in", "lead_in_estimate",
                         "horizon_stage"):
                raise ConfigError(f"{source}: unknown key 'closed_loop.{k}' (curriculum, max_nfev, w_theta, w_beta, "
                                  f"per_run, lead_in, lead_in_estimate, horizon_stage)")
        if "curriculum" in cl:
            cl["curriculum"] = tuple(cl["curriculum"])
        if "per_run" in cl:
            cl["per_run"] = tuple(str(v) for v in (cl["per_run"] or ()))
        if cl.get("lead_in") is not None:
            try:
                cl["lead_in"] = tuple(float(v) for v in cl["lead_in"])
            except (TypeError, ValueError):
                raise ConfigError(f"{source}: 'closed_loop.lead_in' must be [t_a, t_b] in s") from None
        if "lead_in_estimate" in cl:
            cl["lead_in_estimate"] = tuple(str(v) for v in (cl["lead_in_estimate"] or ()))
        kw.update(cl)
        b = m.get("bounds") or {}
        try:
            kw["bounds"] = {str(k): (float(v[0]), float(v[1])) for k, v in b.items()}
        except (TypeError, ValueError, IndexError, AttributeError):
            raise ConfigError(f"{source}: 'bounds' must map parameter names to [lower, upper]") from None
        kw["fixed"] = {str(k): float(v) for k, v in (m.get("fixed") or {}).items()}
        sp = m.get("split") or {}
        kw["train"] = tuple(str(s) for s in sp.get("train", ()))
        kw["test"] = tuple(str(s) for s in sp.get("test", ()))
        try:
            return cls(**kw)
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None

    def physical_structure(self) -> PhysicalStructure:
        """The physical structure this configuration describes (effects, bounds, fixed values, delay)."""
        try:
            return PhysicalStructure(self.bounds, effects=self.effects, fixed=self.fixed, delay=self.delay)
        except InvalidInputError as e:
            raise ConfigError(str(e)) from None

    def structures(self) -> tuple[ShootingServo, ShootingPendulum, ClosedLoop]:
        """The three protocols this configuration describes, over its one :meth:`physical_structure`."""
        start = self.start_time if self.lead_in is None else max(self.start_time, self.lead_in[1])
        common = dict(structure=self.physical_structure(), start_time=start, smoothing=self.smoothing,
                      lead_in=self.lead_in, lead_in_estimate=self.lead_in_estimate)
        try:
            sv = ShootingServo(horizon=self.servo_horizon, initial_angle=self.initial_angle,
                               **common)  # type: ignore[arg-type]
            pe = ShootingPendulum(horizon=self.pendulum_horizon, initial_angle=self.initial_angle,
                                  start_rate=self.pendulum_start_rate, fast_arm=self.pendulum_fast_arm,
                                  **common)  # type: ignore[arg-type]
            cl = ClosedLoop(controller=self.controller, w_theta=self.w_theta, w_beta=self.w_beta,
                            **common)  # type: ignore[arg-type]
        except InvalidInputError as e:
            raise ConfigError(str(e)) from None
        return sv, pe, cl

    def horizon_protocol(self, cl: ClosedLoop) -> HorizonPrediction:
        """``closed_loop.horizon_stage``'s protocol over the closed loop ``cl``'s structure, controller,
        start, smoothing and weights (:meth:`structures`); ConfigError without the key."""
        if self.horizon_stage is None:
            raise ConfigError("the configuration has no 'closed_loop.horizon_stage'")
        opts = {k: v for k, v in self.horizon_stage.items() if k != "max_nfev"}
        try:
            return HorizonPrediction(structure=cl.structure, controller=cl.controller, start_time=cl.start_time,
                                     smoothing=cl.smoothing, w_theta=cl.w_theta, w_beta=cl.w_beta, lead_in=cl.lead_in,
                                     lead_in_estimate=cl.lead_in_estimate, **opts)
        except InvalidInputError as e:
            raise ConfigError(f"config key 'closed_loop.horizon_stage': {e}") from None

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("protocol", "structure", "delay", "start_time", "pendulum_horizon",
                                          "servo_horizon", "initial_angle", "pendulum_start_rate", "pendulum_fast_arm", "max_nfev", "w_theta", "w_beta", "data")}
        d["per_run"] = list(self.per_run)
        d["lead_in"] = None if self.lead_in is None else list(self.lead_in)
        d["lead_in_estimate"] = list(self.lead_in_estimate)
        d["effects"] = list(self.effects)
        d["controller"] = None if self.controller is None else self.controller.as_dict()
        d["smoothing"] = dict(vars(self.smoothing))
        d["curriculum"] = list(self.curriculum)
        d["bounds"] = {k: list(v) for k, v in self.bounds.items()}
        d["fixed"] = dict(self.fixed)
        d["train"], d["test"] = list(self.train), list(self.test)
        if self.horizon_stage is not None:  # only when set: a config without it records what it always did
            d["horizon_stage"] = dict(self.horizon_stage)
        return d



def load_real_config(path: str | Any) -> RealDataConfig:
    """Read a real-data configuration YAML (a top-level ``real_data:`` section, or the whole file)."""
    import yaml
    from pathlib import Path

    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
    if isinstance(raw, Mapping) and "real_data" in raw:
        raw = raw["real_data"]
    return RealDataConfig.from_mapping(raw or {}, source=f"config file {p}")



def is_real_data_config(path: str | Any) -> bool:
    """True if a YAML file holds a ``real_data:`` section (for ``furuta-identify --config``)."""
    import yaml
    from pathlib import Path

    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(raw, Mapping) and "real_data" in raw
