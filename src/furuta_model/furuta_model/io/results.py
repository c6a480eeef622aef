"""Identification results as JSON (``result.json``): the contract read by tools and tests.

``result_to_dict(result)`` holds at least::

    {"params": {"alpha", "a", "b", "gl", "d", "k"}, "cost", "iterations", "iterations_to_converge",
     "evaluations", "seed", "elapsed_s", "config": {...}, "timing": {read, jit, optimise, polish, report},
     "experiments": [{"bag", "role": "train"|"test", "theta": {"fit", "rmse", "mae"}, "beta": {...},
                      "beta_corrected": {...}}],
     "summary": {"test": {"theta_fit", "beta_fit", "beta_corrected_fit"}}}

Fits in %, RMSE/MAE in rad (omega in rad/s), parameters as plain numbers; ``summary.test`` is the mean
over the test experiments; ``elapsed_s`` is the wall time of optimisation plus polish. Non-finite
numbers (a diverged prediction's fit of -inf) are written as ``null``: JSON has no infinities.
More keys (named parameters of extended structures, the swarm's figures "without polish", history,
warnings, provenance) follow; readers must ignore keys they do not know.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError

__all__ = ["result_to_dict", "write_result", "read_result", "RESULT_FILE"]

RESULT_FILE = "result.json"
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
        "structure": r.structure_name,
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
        "starts": [{"seed": s.seed, "fun": s.fun, "polished_fun": s.polished_fun, "evaluations": s.nfev}
                   for s in r.starts],
        "curriculum": r.curriculum,
        "x0": {k: list(v) for k, v in r.x0.items()},
        "drift": {k: list(v) for k, v in r.drift.items()},
        "warnings": list(r.warnings),
        "provenance": list(r.provenance),
    }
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


def read_result(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a ``result.json`` (a file or the directory holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULT_FILE
    try:
        d = json.loads(p.read_text())
    except OSError as exc:
        raise DataError(f"cannot read result file {str(p)!r}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"result file {str(p)!r} is not valid JSON: {exc}") from None
    for k in ("params", "cost", "experiments", "summary"):
        if k not in d:
            raise DataError(f"result file {str(p)!r} lacks key {k!r}: not a furuta identification result")
    return d  # type: ignore[no-any-return]
