"""Identification results as JSON (``result.json``): the contract read by tools and tests.

``result_to_dict(result)`` holds at least::

    {"params": {"alpha", "a", "b", "gl", "d", "k"}, "cost", "iterations", "iterations_to_converge",
     "evaluations", "seed", "elapsed_s", "config": {...}, "timing": {read, jit, optimise, polish, report},
     "experiments": [{"bag", "role": "train"|"test", "theta": {"fit", "rmse", "mae"}, "beta": {...},
                      "beta_corrected": {...}}],
     "summary": {"test": {"theta_fit", "beta_fit", "beta_corrected_fit"}},
     "structure": {"name", "effects": [switched-on effects], "scheme": "gl" | "explicit"}}

Fits in %, RMSE/MAE in rad (omega in rad/s), parameters as plain numbers; ``summary.test`` is the mean
over the test experiments; ``elapsed_s`` is the wall time of optimisation plus polish. Non-finite
numbers (a diverged prediction's fit of -inf) are written as ``null``: JSON has no infinities.
More keys (named parameters of extended structures, the swarm's figures "without polish", history,
warnings, provenance) follow; readers must ignore keys they do not know.

A real-data configuration (``furuta-identify --config qube-servo2.yaml``) writes the same schema through
:func:`real_result_to_dict`: ``params`` are the main protocol's fitted parameters (the physical
structure's names), ``structure`` is ``{"name": "physical", "effects": [...], "scheme": "explicit",
"values": {every parameter of the structure}}`` (the same shape plus its values), ``protocol`` names the main protocol and its horizons, ``config``
records the bags actually used (``train``/``test``) beside the configuration's own split (``split``),
each experiment carries its scores under every protocol (``closed_loop``, ``servo``, ``pendulum``) plus
the main protocol's as ``theta``/``beta``, and ``summary.test`` has the main protocol's headline
``theta_fit``/``beta_fit`` plus ``summary.test.closed_loop``, ``.servo`` and ``.pendulum``.

:func:`load_model` reads any ``result.json`` (paper or physical) into an :class:`IdentifiedModel`, which
the streaming predictor, the identifier node and the simulator take; :func:`real_config_from_result`
rebuilds the real-data configuration a result records (every setting, or it refuses).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import DataError, FurutaError, InvalidInputError
from ..params import DEFAULT_MEMORY, DEFAULT_TS, parse_memory

__all__ = ["result_to_dict", "write_result", "read_result", "RESULT_FILE", "real_result_to_dict", "IdentifiedModel",
           "load_model", "model_from_dict", "model_to_dict", "STRUCTURES", "real_config_from_result"]

RESULT_FILE = "result.json"
DISCOVERY_FILE = "discovery.json"  # furuta-discover's; load_model reads its final model
SCHEMA = "furuta.identification/1"


def _clean(v: Any) -> Any:
    """JSON-ready copy: numpy to Python, non-finite floats to None, tuples to lists."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    return str(v)


def _summary(exps: list[dict[str, Any]], role: str) -> dict[str, Any]:
    ms = [e for e in exps if e["role"] == role]
    if not ms:
        return {"theta_fit": None, "beta_fit": None, "beta_corrected_fit": None, "n": 0}

    def mean(key: str, sub: str) -> float | None:
        vals = [e[key][sub] for e in ms]
        if any(v is None or not math.isfinite(v) for v in vals):
            return None
        return float(np.mean(vals))

    return {"theta_fit": mean("theta", "fit"), "beta_fit": mean("beta", "fit"),
            "beta_corrected_fit": mean("beta_corrected", "fit"),
            "theta_rmse": mean("theta", "rmse"), "beta_rmse": mean("beta", "rmse"),
            "beta_corrected_rmse": mean("beta_corrected", "rmse"), "n": len(ms)}


def structure_record(result: Any) -> dict[str, Any]:
    """``result.json``'s ``structure`` of an identification: its name and switched-on effects (registry
    identifiers) and its integration scheme, the same shape as a real-data config's (which adds its
    ``values``). ``"paper"`` with no effects is the paper's model.

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> from furuta_model.effects import EffectStructure
    >>> structure_record(SimpleNamespace(structure_name="paper+input_delay",
    ...                                  structure=EffectStructure(["input_delay"])))
    {'name': 'paper+input_delay', 'effects': ['input_delay'], 'scheme': 'gl'}
    """
    from ..family import structure_of

    try:  # the family member under a protocol object (multiple shooting wraps its structure)
        st: Any = structure_of(getattr(result, "structure", None))
    except InvalidInputError:
        st = None  # a result built without its structure object: the name alone
    effects = [str(e) for e in (getattr(st, "identifiers", None) or ())]
    return _with_registrations({"name": str(result.structure_name), "effects": effects,
                                "scheme": str(getattr(st, "scheme", "gl"))})


def _with_registrations(st: dict[str, Any]) -> dict[str, Any]:
    """``st`` with ``registrations``: the whole registration of each of its effects registered at runtime
    (``registry.registration``), so a process without it can load the model (:func:`model_from_dict`);
    no key when every effect is built in."""
    from .. import registry

    regs = registry.runtime_registrations(st["effects"])
    return {**st, "registrations": regs} if regs else st


def _register_recorded(st: Any, source: str) -> None:
    """Make the runtime registrations a ``result.json``'s ``structure`` carries where they are missing."""
    from .. import registry

    if not isinstance(st, Mapping) or not st.get("registrations"):
        return
    try:
        registry.ensure_registered(st["registrations"])
    except InvalidInputError as e:
        raise DataError(f"{source}: {e}") from None


def result_to_dict(result: Any) -> dict[str, Any]:
    """Plain, JSON-ready dict of an :class:`~furuta_model.identification.IdentificationResult`."""
    r = result
    exps = [m.as_dict() for m in r.experiments]
    exps_un = [m.as_dict() for m in r.experiments_unpolished]
    opt = r.optimizer
    d: dict[str, Any] = {
        "schema": SCHEMA,
        "params": r.params.as_dict(),
        "named_params": dict(r.named_params),
        "param_names": list(r.param_names),
        "bounds": {n: list(b) for n, b in zip(r.param_names, np.asarray(r.bounds).tolist())},
        "structure": structure_record(r),
        "protocol": r.protocol,
        "memory": r.memory,
        "ts": r.ts,
        "cost": r.cost,
        "cost_per_sample": r.cost_per_sample,
        "n_cost_samples": r.n_cost_samples,
        "iterations": r.iterations,
        "iterations_to_converge": r.iterations_to_converge,
        "evaluations": r.evaluations,
        "seed": r.seed,
        "elapsed_s": r.elapsed_s,
        "timing": dict(r.timing),
        "config": r.config.as_dict(),
        "experiments": exps,
        "summary": {"test": _summary(exps, "test"), "train": _summary(exps, "train")},
        "without_polish": {
            "params": r.unpolished_params.as_dict(), "named_params": dict(r.unpolished_named),
            "cost": r.unpolished_cost, "experiments": exps_un,
            "summary": {"test": _summary(exps_un, "test"), "train": _summary(exps_un, "train")},
        },
        "optimizer": {
            "method": opt.method, "fun": opt.fun, "nit": opt.nit, "nfev": opt.nfev, "success": opt.success,
            "message": opt.message, "seed": opt.seed, "iterations_to_converge": opt.iterations_to_converge,
            "history_fun": np.asarray(opt.history_fun).tolist(),
            "history_mean": np.asarray(opt.history_mean).tolist(), "options": dict(opt.options),
        },
        "polish": None if r.polish is None else r.polish.as_dict(),
        "starts": [{"seed": s.seed, "fun": s.fun, "polished_fun": s.polished_fun, "evaluations": s.nfev,
                    "stage": s.stage} for s in r.starts],
        "curriculum": r.curriculum,
        "x0": {k: list(v) for k, v in r.x0.items()},
        "drift": {k: list(v) for k, v in r.drift.items()},
        "warnings": list(r.warnings),
        "provenance": list(r.provenance),
        "estimated_x0": list(getattr(r, "estimated_x0", ())),
    }
    unc = getattr(r, "uncertainty", None)
    if unc is not None:
        d["uncertainty"] = unc.as_dict()
    fit = getattr(r, "fit", None)  # a measured-start protocol (closed loop, per-subsystem shooting)
    if fit is not None:
        d["fit"] = fit.as_dict()
        if fit.uncertainty and "uncertainty" not in d:
            d["uncertainty"] = dict(fit.uncertainty)
    if getattr(r, "protocol_scores", None):
        d["protocol_scores"] = {k: [sc.as_dict() for sc in v] for k, v in r.protocol_scores.items()}
    return _clean(d)  # type: ignore[no-any-return]


def write_result(result: Any, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``result.json`` into ``out_dir`` (created if needed); return its path."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create output directory {str(out)!r}: {exc.strerror or exc}") from None
    path = out / RESULT_FILE
    d = result if isinstance(result, dict) else result_to_dict(result)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(d, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


def _read_json(p: Path) -> Any:
    try:
        return json.loads(p.read_text())
    except OSError as exc:
        raise DataError(f"cannot read result file {str(p)!r}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"result file {str(p)!r} is not valid JSON: {exc}") from None


def _is_discovery(d: Any) -> bool:
    return isinstance(d, Mapping) and isinstance(d.get("final"), Mapping) and "final_params" in d


def read_result(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a ``result.json`` (a file or the directory holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULT_FILE
    d = _read_json(p)
    for k in ("params", "cost", "experiments", "summary"):
        if k not in d:
            raise DataError(f"result file {str(p)!r} lacks key {k!r}: not a furuta identification result")
    return d  # type: ignore[no-any-return]


# ------------------------------------------------------------------------------------------------
# real-data results (the physical structure's protocols) in the same schema
#: protocol key of RealDataResult -> the config's protocol name it is the result of
_MAIN_KEY = {"closed-loop": "closed_loop", "multiple-shooting": "pendulum"}
_PROTOCOL_KEYS = ("closed_loop", "servo", "pendulum")


def _score(s: Any) -> dict[str, Any]:
    """One ExperimentScore as ``{"theta": {"fit", "rmse", "fit_baseline"}, "beta": {...}}`` (None: not predicted)."""
    out: dict[str, Any] = {}
    for sig in ("theta", "beta"):
        fit = getattr(s, f"{sig}_fit")
        if isinstance(fit, float) and math.isnan(fit):
            out[sig] = None
            continue
        out[sig] = {"fit": fit, "rmse": getattr(s, f"{sig}_rmse"), "fit_baseline": getattr(s, f"{sig}_fit_baseline")}
    return out


def _mean_of(rows: list[dict[str, Any]], key: str, sig: str, sub: str) -> float | None:
    vals = [r[key][sig][sub] for r in rows if r.get(key) and r[key].get(sig)]
    vals = [v for v in vals if v is not None]
    if not vals or any(not math.isfinite(v) for v in vals):
        return None
    return float(np.mean(vals))


def _real_summary(exps: list[dict[str, Any]], role: str, main: str) -> dict[str, Any]:
    rows = [e for e in exps if e["role"] == role]
    out: dict[str, Any] = {"n": len(rows), "protocol": main}
    for key in _PROTOCOL_KEYS:
        if not any(key in r for r in rows):
            continue
        m: dict[str, Any] = {}
        for sig in ("theta", "beta"):
            for sub in ("fit", "rmse", "fit_baseline"):
                v = _mean_of(rows, key, sig, sub)
                if v is not None:
                    m[f"{sig}_{sub}"] = v
        out[key] = m
    head = out.get(main, {})
    out["theta_fit"] = head.get("theta_fit")
    out["beta_fit"] = head.get("beta_fit")
    out["theta_rmse"] = head.get("theta_rmse")
    out["beta_rmse"] = head.get("beta_rmse")
    return out


def real_result_to_dict(result: Any, *, train: Sequence[Any], test: Sequence[Any],
                        config_file: str | os.PathLike[str] | None = None,
                        timing: Mapping[str, float] | None = None) -> dict[str, Any]:
    """``result.json`` of a real-data identification (:func:`furuta_model.protocols.identify_real`).

    Parameters
    ----------
    result : RealDataResult
    train, test : sequence of Experiment
        The experiments it was fitted and scored on, in order (their ``source["bag"]`` is recorded
        as the bag actually used, and each one's own controller).
    config_file : path, optional
        The YAML it came from.
    timing : mapping, optional
        Extra wall times in s (``read``, ``report``); ``optimise`` is the pipeline's own.
    """
    from ..protocols import RealDataConfig

    cfg = dict(result.config)
    main_proto = str(cfg.get("protocol", "closed-loop"))
    main = _MAIN_KEY.get(main_proto)
    if main is None or main not in result.fits:
        raise DataError(f"real-data result has no fit of its main protocol {main_proto!r}")
    rc = RealDataConfig(**_config_kwargs(cfg))
    sv, pe, cl = rc.structures()
    names, full, cost = _real_main_fit(result, main, cl)
    values = dict(zip(cl.structure.names, map(float, full)))  # PHYS_NAMES, then registered terms' parameters
    params = {n: values[n] for n in names}
    stages = [result.fits[k] for k in ("servo", "pendulum") if k in result.fits]
    stages += list(result.fits.get("closed_loop_stages", []))
    evaluations = int(sum(f.nfev for f in stages))
    exps = _real_experiments(result, train, test, main)
    tm = {"read": 0.0, "optimise": float(result.elapsed), "report": 0.0, **dict(timing or {})}
    split = {"train": list(cfg.get("train", [])), "test": list(cfg.get("test", []))}
    config = {**cfg, "file": None if config_file is None else os.fspath(config_file), "split": split,
              "train": [_bag_name(e) for e in train], "test": [_bag_name(e) for e in test]}
    warns = [w for k in ("servo", "pendulum", "closed_loop") if k in result.fits for w in result.fits[k].warnings]
    fits: dict[str, Any] = {}
    for k, v in result.fits.items():
        fits[k] = [f.as_dict() for f in v] if isinstance(v, list) else v.as_dict()
    d: dict[str, Any] = {
        "schema": SCHEMA,
        "kind": "real-data",
        "params": params,
        "param_names": list(names),
        "bounds": {n: list(map(float, b)) for n, b in zip(cl.param_names, cl.bounds) if n in names},
        "structure": _with_registrations({"name": "physical", "effects": list(rc.effects), "scheme": "explicit",
                                          "values": values, "param_names": list(cl.structure.names),
                                          "integer_order": True}),
        "protocol": _real_protocol(main_proto, main, rc, cl),
        "controller": None if rc.controller is None else rc.controller.as_dict(),
        "memory": None,
        "ts": float(train[0].ts) if len(train) else None,
        "cost": cost,
        "iterations": len(stages),
        "evaluations": evaluations,
        "seed": None,
        "deterministic": True,
        "elapsed_s": float(result.elapsed),
        "timing": tm,
        "config": config,
        "experiments": exps,
        "summary": {"test": _real_summary(exps, "test", main), "train": _real_summary(exps, "train", main)},
        "fits": fits,
        "warnings": warns,
        "provenance": [{"bag": _bag_name(e), "role": r} for r, g in (("train", train), ("test", test)) for e in g],
    }
    unc = _real_uncertainty(result, main)
    if unc is not None:
        d["uncertainty"] = unc
    return _clean(d)  # type: ignore[no-any-return]


def _bag_name(e: Any) -> str:
    """The bag an experiment was read from (its name when it came from no bag)."""
    return str((e.source or {}).get("bag", e.name))


def _real_main_fit(result: Any, main: str, cl: Any) -> tuple[tuple[str, ...], NDArray[np.float64], float]:
    """The main protocol's fitted parameter names, the full physical vector and the cost (the closed
    loop's fit, or the servo's and the pendulum's multiple-shooting fits together)."""
    if main == "closed_loop":
        fit_main = result.fits["closed_loop"]
        x = np.asarray(fit_main.x, dtype=np.float64)
        return tuple(cl.param_names), cl.full_vector(x), float(fit_main.fun)
    merged = {**result.fits["servo"].params, **result.fits["pendulum"].params}
    names = tuple(n for n in cl.param_names if n in merged)
    full = cl.full_vector(cl.x_init(merged))
    return names, full, float(result.fits["servo"].fun + result.fits["pendulum"].fun)


def _real_experiments(result: Any, train: Sequence[Any], test: Sequence[Any], main: str) -> list[dict[str, Any]]:
    """One row per experiment: its bag, role, controller and every protocol's scores, the main
    protocol's as the headline ``theta``/``beta``."""
    from ..io.csv_import import controller_of

    exps: list[dict[str, Any]] = []
    for role, group in (("train", list(train)), ("test", list(test))):
        for i, e in enumerate(group):
            c = controller_of(e)
            row: dict[str, Any] = {"name": e.name, "bag": _bag_name(e), "role": role, "n_samples": e.n, "ts": e.ts,
                                   "controller": None if c is None else c.as_dict()}
            for key in _PROTOCOL_KEYS:
                sc = result.scores.get(key, {}).get(role, [])
                if i < len(sc):
                    row[key] = _score(sc[i])
            head = row.get(main) or {}
            row["theta"] = head.get("theta")
            row["beta"] = head.get("beta")
            row["beta_corrected"] = None  # the slow-drift correction is a free-run (paper) figure
            exps.append(row)
    return exps


def _real_protocol(main_proto: str, main: str, rc: Any, cl: Any) -> dict[str, Any]:
    """``result.json``'s ``protocol`` of a real-data result."""
    return {"name": main_proto, "key": main, "start_time": cl.start_time,  # after the lead-in if there is one
            "pendulum_horizon": rc.pendulum_horizon, "servo_horizon": rc.servo_horizon,
            "curriculum": list(rc.curriculum),
            # per-run constants from each run's own lead-in: the fitted grav_off / u_off are a
            # correction to that estimate, not the value a run is simulated with
            **({"lead_in": list(rc.lead_in), "lead_in_estimate": list(rc.lead_in_estimate),
                "per_run_from_lead_in": cl.describe().get("per_run_from_lead_in")}
               if rc.lead_in is not None else {})}


def _real_uncertainty(result: Any, main: str) -> dict[str, Any] | None:
    """The main protocol's parameter uncertainty, as furuta-identify reports it on every path (None
    when the fits have none)."""
    unc = [result.fits[k].uncertainty for k in (("closed_loop",) if main == "closed_loop" else ("servo", "pendulum"))
           if k in result.fits and getattr(result.fits[k], "uncertainty", None)]
    if len(unc) == 1:
        return unc[0]  # type: ignore[no-any-return]
    if len(unc) == 2:  # two subsystem fits: their parameters are disjoint, estimated independently
        names = unc[0]["names"] + unc[1]["names"]
        C = np.zeros((len(names), len(names)))
        n0 = len(unc[0]["names"])
        C[:n0, :n0] = unc[0]["corr"]
        C[n0:, n0:] = unc[1]["corr"]
        return {"method": "jacobian", "names": names, "std": {**unc[0]["std"], **unc[1]["std"]},
                "corr": C.tolist(), "undetermined": unc[0]["undetermined"] + unc[1]["undetermined"],
                "note": "servo and pendulum fitted separately: no correlation between them is estimated"}
    return None


#: Keys of a real-data result's ``config`` that are records, not settings: the YAML it came from and the
#: configuration's own split beside the bags actually used (:func:`real_result_to_dict`).
_RECORD_KEYS = frozenset({"file", "split"})


def _config_kwargs(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """RealDataConfig keyword arguments back from its ``as_dict()`` (or a result's ``config``).

    Every field of :class:`~furuta_model.protocols.RealDataConfig` is carried; a key that is none of
    them (a setting this reader does not know) raises :class:`DataError` rather than being dropped,
    so a rebuilt configuration never silently differs from the one that ran.
    """
    import dataclasses

    from ..controller import PDController
    from ..protocols import RealDataConfig, Smoothing

    fields = {f.name for f in dataclasses.fields(RealDataConfig)}
    unknown = sorted(k for k in cfg if k not in fields and k not in _RECORD_KEYS)
    if unknown:
        raise DataError(f"real-data config records {unknown}, which are not settings of RealDataConfig "
                        f"({sorted(fields)}): refusing to rebuild a configuration without them")
    kw = {k: cfg[k] for k in ("protocol", "structure", "delay", "start_time", "pendulum_horizon", "servo_horizon",
                              "initial_angle", "pendulum_start_rate", "pendulum_fast_arm", "max_nfev", "w_theta",
                              "w_beta") if k in cfg}
    if "data" in cfg:  # one directory, or several (a list once it went through JSON)
        kw["data"] = tuple(str(v) for v in cfg["data"]) if isinstance(cfg["data"], (list, tuple)) else cfg["data"]
    if "effects" in cfg:
        kw["effects"] = tuple(cfg["effects"])
    if cfg.get("controller"):
        kw["controller"] = PDController.from_mapping(cfg["controller"])
    if cfg.get("smoothing"):  # pendulum_cutoff included
        kw["smoothing"] = Smoothing.from_mapping(cfg["smoothing"])
    if "curriculum" in cfg:
        kw["curriculum"] = tuple(cfg["curriculum"])
    kw["per_run"] = tuple(cfg.get("per_run") or ())
    kw["bounds"] = {k: tuple(v) for k, v in (cfg.get("bounds") or {}).items()}
    kw["fixed"] = dict(cfg.get("fixed") or {})
    if cfg.get("lead_in") is not None:  # per-run constants from each run's own lead-in (protocols.ClosedLoop)
        kw["lead_in"] = tuple(cfg["lead_in"])
    kw["lead_in_estimate"] = tuple(cfg.get("lead_in_estimate") or ())
    if cfg.get("horizon_stage") is not None:  # the twin's k-step criterion as a last stage
        kw["horizon_stage"] = dict(cfg["horizon_stage"])
    # a result's config: train/test are the bags actually used, split the configuration's own
    split = cfg["split"] if isinstance(cfg.get("split"), Mapping) else cfg
    kw["train"] = tuple(str(v) for v in (split.get("train") or ()))
    kw["test"] = tuple(str(v) for v in (split.get("test") or ()))
    return kw


def real_config_from_result(d: Mapping[str, Any]) -> Any:
    """The :class:`~furuta_model.protocols.RealDataConfig` a real-data ``result.json`` was identified with.

    Parameters
    ----------
    d : mapping
        A real-data result (:func:`read_result` of ``furuta-identify --config qube-servo2.yaml``'s
        output), or its ``config``.

    Returns
    -------
    RealDataConfig
        Every setting the result records (the split is the configuration's own, ``config.split``).

    Raises
    ------
    DataError
        Not a real-data result, or it records a setting this reader cannot carry.
    """
    from ..errors import ConfigError

    if d.get("kind") is not None and d.get("kind") != "real-data":
        raise DataError(f"result of kind {d.get('kind')!r} is not a real-data identification")
    cfg = d.get("config") if "config" in d else d
    if not isinstance(cfg, Mapping):
        raise DataError("real-data result has no config mapping")
    from ..protocols import RealDataConfig

    try:
        return RealDataConfig(**_config_kwargs(cfg))
    except ConfigError as e:
        raise DataError(f"real-data result's config: {e}") from None


# ------------------------------------------------------------------------------------------------
# any identified model, from its result.json
#: Structures a result can hold.
STRUCTURES: tuple[str, ...] = ("paper", "effects", "physical")


@dataclass(frozen=True)
class IdentifiedModel:
    """An identified model as the predictor, the nodes and the simulator take it.

    Attributes
    ----------
    structure : {"paper", "effects", "physical"}
        ``paper``: the six-parameter fractional model (:class:`~furuta_model.hybrid.Stepper`);
        ``effects``: the same free-run family with effects switched on
        (:class:`~furuta_model.effects.EffectStructure`, run by :mod:`furuta_model._kernels_ext`: a
        ``result.json`` of ``identify`` over it, or a free-run ``discovery.json``);
        ``physical``: the real-data structure of :mod:`furuta_model._kernels_real` (integer order).
    params : dict
        Every parameter the structure uses, by name (paper: ``alpha .. k``; effects: those six, ``k`` 0
        where the coupling was replaced, then each effect's parameter; physical: all of
        :data:`~furuta_model._kernels_real.PHYS_NAMES`, switched-off effects at their neutral value).
    effects : tuple of str
        Effects switched on (effects, physical; registry identifiers), empty for the paper's model.
    ts : float
        Sample period the parameters belong to, s.
    memory : int or None
        GL memory (paper; None = full memory), None for the integer-order physical servo.
    controller : dict or None
        The configuration's controller gains (for closed-loop prediction of runs that carry none).
    source : str
        Where it came from (a path, or ``"parameters"``).
    summary : dict
        The result's held-out summary, as recorded.
    lead_in : (float, float) or None
        The lead-in rule the model was identified with (physical structure, ``closed_loop.lead_in``):
        every run takes the constants ``lead_in_estimate`` from its own samples ``[t_a, t_b)`` s after its
        start (:func:`furuta_model.protocols.lead_in_means`), and the fitted ``grav_off`` / ``u_off`` are
        the shared correction to them; None: the fitted values hold for every run.
    lead_in_estimate : tuple of str
        The constants taken from the lead-in (:data:`furuta_model.protocols.LEAD_IN_ESTIMATES`).
    noise_models : tuple of NoiseModel
        The noise models of the twin's H-ahead errors fitted with it (``result.json``'s ``noise_models``,
        :mod:`furuta_model.noise_model`), one per controller (and horizon) they were fitted under; horizon
        mode adds the one that fits its own to the plant model's prediction. Empty: none was fitted.
    """

    structure: str
    params: Mapping[str, float]
    effects: tuple[str, ...] = ()
    ts: float = DEFAULT_TS
    memory: int | None = DEFAULT_MEMORY
    controller: Mapping[str, float] | None = None
    source: str = "parameters"
    summary: Mapping[str, Any] = field(default_factory=dict)
    lead_in: tuple[float, float] | None = None
    lead_in_estimate: tuple[str, ...] = ()
    noise_models: tuple[Any, ...] = ()

    def __post_init__(self) -> None:
        if self.structure not in STRUCTURES:
            raise DataError(f"model structure must be one of {list(STRUCTURES)}, got {self.structure!r}")
        if not (isinstance(self.ts, (int, float)) and math.isfinite(self.ts) and self.ts > 0):
            raise DataError(f"model ts must be a positive sample period in s, got {self.ts!r}")

    @classmethod
    def paper(cls, params: Any, *, ts: float = DEFAULT_TS, memory: int | None = DEFAULT_MEMORY,
              source: str = "parameters") -> "IdentifiedModel":
        """The paper's model with ``params`` (a FurutaParams or a mapping of the six)."""
        from ..params import as_params

        p = as_params(params)
        return cls("paper", p.as_dict(), (), float(ts), memory, None, source)

    @classmethod
    def with_effects(cls, base: Any, effect_values: Mapping[str, float], *, ts: float = DEFAULT_TS,
                     memory: int | None = DEFAULT_MEMORY, source: str = "parameters") -> "IdentifiedModel":
        """The free-run structure with effects: ``base`` (a FurutaParams or a mapping of the six) and
        ``{effect identifier or parameter name: value}`` (:func:`furuta_model.effects.full_vector`).

        Raises
        ------
        DataError
            An effect the free-run kernels cannot run, or values they refuse (the message says which).
        """
        from ..effects import check_effect_params, full_vector, kernel_effect
        from ..params import as_params

        try:
            p = as_params(base)
            effs = [kernel_effect(k) for k in effect_values]
            vals = {e.param: float(v) for e, v in zip(effs, effect_values.values())}
            check_effect_params(full_vector(p, vals))
        except FurutaError as e:
            raise DataError(f"{source}: {e}") from None
        if len({e.identifier for e in effs}) != len(effs):
            raise DataError(f"{source}: an effect is listed twice in {list(effect_values)}")
        if not effs:
            return cls.paper(p, ts=ts, memory=memory, source=source)
        return cls("effects", {**p.as_dict(), **vals}, tuple(e.identifier for e in effs), float(ts), memory, None,
                   source)

    def effect_vector(self) -> NDArray[np.float64]:
        """The extended parameter vector of :mod:`furuta_model.effects` (structure ``effects`` or ``paper``)."""
        from ..effects import full_vector, get_effect

        if self.structure == "physical":
            raise DataError(f"model from {self.source} is the physical structure, not the free-run family")
        six = {k: float(self.params[k]) for k in ("alpha", "a", "b", "gl", "d", "k")}
        return full_vector(six, {e: float(self.params[get_effect(e).param]) for e in self.effects})

    def paper_params(self) -> Any:
        """The six as :class:`~furuta_model.params.FurutaParams` (paper structure only)."""
        from ..params import FurutaParams

        if self.structure != "paper":
            raise DataError(f"model from {self.source} is the {self.structure} structure, not the paper's six")
        return FurutaParams(**{k: float(self.params[k]) for k in ("alpha", "a", "b", "gl", "d", "k")})

    def physical_terms(self) -> tuple[Any, ...]:
        """The registrations with a term expression (``registry.Physical.kernel``) among the effects, in
        the order their parameters follow ``PHYS_NAMES`` in :meth:`vector` (``registry.physical_layout``)."""
        from .. import registry

        return registry.physical_layout(self.effects)

    def vector(self) -> NDArray[np.float64]:
        """The physical structure's full parameter vector: ``PHYS_NAMES`` order, then the parameters of
        its effects registered with a term expression (:meth:`physical_terms`)."""
        from .._kernels_real import NEUTRAL, PHYS_NAMES

        if self.structure != "physical":
            raise DataError(f"model from {self.source} is the paper's structure, not the physical one")
        terms = self.physical_terms()
        return np.array([float(self.params.get(n, NEUTRAL.get(n, 0.0))) for n in PHYS_NAMES]
                        + [float(self.params.get(s.param, s.neutral)) for s in terms])

    def describe(self) -> str:
        """One line for logs."""
        if self.structure == "paper":
            return f"paper model {self.paper_params()} (M = {self.memory}, Ts = {self.ts:g} s) from {self.source}"
        if self.structure == "effects":
            from ..effects import get_effect

            vals = ", ".join(f"{e} {self.params[get_effect(e).param]:.6g}" for e in self.effects)
            return (f"free-run model with {len(self.effects)} effects ({vals}; M = {self.memory}, Ts = {self.ts:g} s) "
                    f"from {self.source}")
        on = ", ".join(self.effects) or "no effects"
        rule = "" if self.lead_in is None else (f"; {'+'.join(self.lead_in_estimate)} from each run's lead-in "
                                                f"{self.lead_in[0]:g}-{self.lead_in[1]:g} s")
        return f"physical model ({len(self.effects)} effects: {on}; Ts = {self.ts:g} s{rule}) from {self.source}"



_SIX = ("alpha", "a", "b", "gl", "d", "k")


def _memory_of(d: Mapping[str, Any], source: str) -> int | None:
    try:
        return parse_memory(d.get("memory", DEFAULT_MEMORY))
    except InvalidInputError as e:
        raise DataError(f"{source}: {e}") from None


def _effects_model(six: Mapping[str, Any], values: Mapping[str, Any], ts: float, memory: int | None,
                   source: str, summary: Mapping[str, Any]) -> IdentifiedModel:
    """The free-run model of ``six`` and ``values`` ``{effect parameter: value}`` (the names a
    ``result.json``'s ``named_params`` or a ``discovery.json``'s ``final_params`` use)."""
    from ..effects import EFFECTS

    by_param = {e.param: e for e in EFFECTS.values()}
    unknown = sorted(set(values) - set(by_param))
    if unknown:
        raise DataError(f"{source}: parameters {unknown} are neither the paper's six nor a free-run effect's "
                        f"(registered: {sorted(by_param)}); this model cannot run")
    bad = [k for k, v in {**six, **values}.items() if not isinstance(v, (int, float)) or not math.isfinite(float(v))]
    if bad:
        raise DataError(f"{source}: parameters {bad} are not finite numbers")
    m = IdentifiedModel.with_effects({k: float(six[k]) for k in _SIX},
                                     {by_param[k].identifier: float(v) for k, v in values.items()},
                                     ts=ts, memory=memory, source=source)
    return replace(m, summary=dict(summary))


def _discovery_model(d: Mapping[str, Any], source: str) -> IdentifiedModel:
    """The final model of a free-run ``discovery.json`` (``final.effects``, ``final_params``, ``memory``,
    ``ts``)."""
    final = d["final"]
    if "effects" not in final:  # multiple shooting: per-subsystem fits of the physical structure
        raise DataError(f"{source}: a multiple-shooting discovery holds per-subsystem fits of the physical "
                        f"structure, not a model to run; identify the physical structure with its named effects "
                        f"(furuta-identify --config with a real_data: section) and load that result.json")
    _register_recorded(d, source)  # its final model's effects registered at runtime, if any
    if d.get("ts") is None:
        raise DataError(f"{source}: the discovery records no sample period 'ts' (written before the key "
                        f"existed); its parameters only hold at the rate it was fitted at: rerun furuta-discover")
    fp = dict(d.get("final_params") or {})
    six = {k: fp.get(k, 0.0 if (k == "k" and final.get("replace_coupling")) else None) for k in _SIX}
    missing = [k for k, v in six.items() if v is None]
    if missing:
        raise DataError(f"{source}: final_params lack {missing}")
    values = {k: v for k, v in fp.items() if k not in _SIX}
    summary = (final.get("test") or {})
    return _effects_model(six, values, _ts_of(d, source), _memory_of(d, source), source, summary)


def _ts_of(d: Mapping[str, Any], source: str) -> float:
    ts = d.get("ts")
    if ts is None:
        return float(DEFAULT_TS)
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not (math.isfinite(ts) and ts > 0):
        raise DataError(f"{source}: ts must be a positive sample period in s, got {ts!r}")
    return float(ts)


def model_from_dict(d: Mapping[str, Any], source: str = "result") -> IdentifiedModel:
    """An :class:`IdentifiedModel` from a ``result.json`` dict (any structure) or a free-run
    ``discovery.json`` dict (its final model).

    A ``result.json`` of ``identify`` over an :class:`~furuta_model.effects.EffectStructure` names its
    effects' parameters in ``named_params`` (beside the six of ``params``, ``k`` 0 where the coupling
    was replaced): that is the ``effects`` structure. A ``noise_models`` list (the twin's,
    :func:`furuta_model.noise_model.fit_noise_model`, ``scripts/fit_noise_model.py``) becomes
    :attr:`IdentifiedModel.noise_models`. Anything that cannot run raises
    :class:`~furuta_model.errors.DataError` naming it.
    """
    model = _model_from_dict(d, source)
    nms = d.get("noise_models")
    if not nms:
        return model
    from ..noise_model import NoiseModel

    if not isinstance(nms, (list, tuple)) or not all(isinstance(v, Mapping) for v in nms):
        raise DataError(f"{source}: noise_models must be a list of mappings, got {type(nms).__name__}")
    parsed = tuple(NoiseModel.from_dict(v, f"{source}: noise_models[{i}]") for i, v in enumerate(nms))
    for i, nm in enumerate(parsed):
        if not math.isclose(nm.ts, model.ts, rel_tol=1e-9):
            raise DataError(f"{source}: noise_models[{i}] was fitted at Ts = {nm.ts:g} s, the model's is "
                            f"{model.ts:g} s")
    return replace(model, noise_models=parsed)


def _model_from_dict(d: Mapping[str, Any], source: str) -> IdentifiedModel:
    from .._kernels_real import PHYS_NAMES

    if _is_discovery(d):
        return _discovery_model(d, source)
    st = d.get("structure")
    _register_recorded(st, source)  # a model with an effect registered at runtime where it was made
    ts = _ts_of(d, source)
    summary = (d.get("summary") or {}).get("test") or {}
    if isinstance(st, Mapping) and st.get("name") == "physical":
        vals = dict(st.get("values") or {})
        vals.update({k: float(v) for k, v in (d.get("params") or {}).items()})
        from .. import registry

        known = PHYS_NAMES + tuple(s.param for s in registry.physical_layout(st.get("effects") or ()))
        unknown = sorted(set(vals) - set(known))
        if unknown:
            raise DataError(f"{source}: unknown physical parameters {unknown}; known {list(known)} (an effect "
                            f"registered at runtime loads where the file carries its registration, "
                            f"structure.registrations, or the same registration was made)")
        bad = [k for k, v in vals.items() if v is None or not math.isfinite(float(v))]
        if bad:
            raise DataError(f"{source}: parameters {bad} are not finite numbers")
        # the lead-in rule it was identified with (protocols.ClosedLoop): per-run constants from each run's lead-in
        proto: Mapping[str, Any] = d["protocol"] if isinstance(d.get("protocol"), Mapping) else {}
        rule = proto.get("lead_in")
        est = tuple(str(v) for v in (proto.get("lead_in_estimate") or ())) if rule is not None else ()
        window = (float(rule[0]), float(rule[1])) if rule is not None and est else None
        return IdentifiedModel("physical", {k: float(v) for k, v in vals.items()}, tuple(st.get("effects") or ()),
                               ts, None, d.get("controller"), source, summary, window, est)
    p = d.get("params") or {}
    missing = [k for k in ("alpha", "a", "b", "gl", "d", "k") if k not in p]
    if missing:
        raise DataError(f"{source}: params lack {missing}: neither the paper's six nor a physical structure")
    mem = _memory_of(d, source)
    named = d.get("named_params") or {}
    extra = {k: v for k, v in named.items() if k not in _SIX}
    if extra:  # the free-run structure with effects (identify over an EffectStructure)
        return _effects_model(p, extra, ts, mem, source, summary)
    try:
        return IdentifiedModel.paper({k: float(p[k]) for k in ("alpha", "a", "b", "gl", "d", "k")}, ts=ts,
                                     memory=mem, source=source)
    except Exception as e:  # FurutaError from the parameter checks
        raise DataError(f"{source}: {e}") from None


def model_to_dict(model: IdentifiedModel) -> dict[str, Any]:
    """The smallest ``result.json`` dict that :func:`model_from_dict` reads back as ``model`` (a model
    written from code: a test fixture, a hand-made plant for the simulator); :func:`write_result`
    writes it. Real results carry much more (:func:`result_to_dict`, :func:`real_result_to_dict`).

    Examples
    --------
    >>> m = IdentifiedModel.paper({"alpha": 0.9, "a": -15, "b": 37, "gl": 24.8, "d": 0.83, "k": 5.4}, memory=None)
    >>> model_from_dict(model_to_dict(m)).memory is None
    True
    """
    d: dict[str, Any] = {"schema": SCHEMA, "params": dict(model.params), "cost": None, "experiments": [],
                         "summary": {"test": dict(model.summary)}, "ts": model.ts, "memory": model.memory,
                         "source": model.source}
    if model.structure == "effects":  # as identify writes it: the six, every parameter by name, the name
        d["params"] = {k: model.params[k] for k in _SIX}
        d["named_params"] = dict(model.params)
        d["structure"] = _with_registrations({"name": "paper+" + "+".join(model.effects),
                                              "effects": list(model.effects), "scheme": "gl"})
    elif model.structure == "physical":
        d["structure"] = _with_registrations({"name": "physical", "effects": list(model.effects),
                                              "scheme": "explicit", "values": dict(model.params)})
        d["controller"] = None if model.controller is None else dict(model.controller)
        if model.lead_in is not None:
            d["protocol"] = {"lead_in": list(model.lead_in), "lead_in_estimate": list(model.lead_in_estimate)}
    else:
        d["structure"] = {"name": "paper", "effects": [], "scheme": "gl"}
    if model.noise_models:
        d["noise_models"] = [nm.to_dict() for nm in model.noise_models]
    return _clean(d)  # type: ignore[no-any-return]


def load_model(path: str | os.PathLike[str]) -> IdentifiedModel:
    """Read any identified model (paper, effects or physical) from a ``result.json``, a free-run
    ``discovery.json`` (its final model) or their directory (``result.json`` first).

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "result.json").write_text(json.dumps({"params": {"alpha": 0.9, "a": -15, "b": 37, "gl": 24.8,
    ...     "d": 0.83, "k": 5.4}, "cost": 0, "experiments": [], "summary": {}, "memory": 50, "ts": 0.002}))
    >>> load_model(d).structure
    'paper'
    """
    p = Path(path)
    if p.is_dir() and not (p / RESULT_FILE).is_file() and (p / DISCOVERY_FILE).is_file():
        p = p / DISCOVERY_FILE
    if p.is_file() and _is_discovery(d := _read_json(p)):
        return model_from_dict(d, source=str(p))
    d = read_result(p)
    return model_from_dict(d, source=str(p / RESULT_FILE if p.is_dir() else p))
