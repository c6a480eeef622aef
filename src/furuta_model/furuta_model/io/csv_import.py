"""CSV logs of real machines -> :class:`~furuta_model.experiment.Experiment` (and bags).

Two formats:

``qube``
    The QUBE-Servo 2 logs of ``../shared/data/qube-servo2`` (DECAR group, closed loop), header
    ``t, target_theta, target_alpha, theta, alpha, control_output, feedforward, plant_input,
    saturation``; 500 Hz. Conventions (checked on the data):

    * ``theta`` is the arm angle (rad), as ours;
    * ``alpha`` is the pendulum angle from the *upright*, same positive direction as ours, so
      ``beta = alpha + pi`` (from downward). Evidence: the logged controller stabilises with
      ``+kp_alpha * alpha``, and the identified arm-acceleration coupling ``k_acc`` comes out at
      +1.0, the Lagrangian value ``3 L_r / (2 L_p)`` = 0.99 of this machine; with ``beta = pi -
      alpha`` it would come out negative;
    * ``plant_input`` (V) is the applied voltage, ``clip(control_output + feedforward, +-10)``
      exactly; it is ``Experiment.u``. The commanded voltage ``control_output + feedforward`` is
      the extra ``voltage`` (written on ``/furuta/voltage`` in a bag);
    * the stamps are computed, ``t = 0.002 k``; the importer checks they are uniform;
    * extras: ``target_theta``, ``target_alpha`` (rad), ``feedforward``, ``control_output`` (V),
      ``saturation`` (-1/0/+1), ``voltage`` (commanded, V).

``generic``
    Any CSV with a header, through a column map ``{field: column}``: fields ``theta`` (rad), one of
    ``beta`` (rad from downward) or ``alpha`` (rad from upright, ``beta = alpha + pi``), ``u`` (V),
    optional ``t`` (s; else ``ts`` must be given), ``omega``, ``beta_dot`` (rad/s); every other field
    name becomes an extra signal.

Errors are :class:`~furuta_model.errors.DataError` naming the file, the column and the row.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..controller import CONTROLLER_FORMAT, PDController
from ..errors import ConfigError, DataError
from ..experiment import Experiment
from .bags import VOLTAGE_LIMIT

__all__ = ["QUBE_COLUMNS", "read_csv_table", "read_qube_csv", "read_generic_csv", "parse_column_map",
           "write_bag", "import_csv", "find_controller_file", "controller_of", "CONTROLLER_FILE",
           "check_controller", "CONTROLLER_CHECK_TOL"]

QUBE_COLUMNS: tuple[str, ...] = ("t", "target_theta", "target_alpha", "theta", "alpha", "control_output",
                                 "feedforward", "plant_input", "saturation")
#: File name of the controller description beside a data set's CSVs and inside each imported bag dir.
CONTROLLER_FILE = "controller.toml"
_CORE_FIELDS = ("t", "theta", "beta", "alpha", "u", "omega", "beta_dot")
_UNIFORM_TOL = 1e-6  # relative tolerance on the sample period
#: Largest |logged control_output - re-run controller| (V) accepted as agreement. The qube logs carry
#: 17 significant digits; the right controller reproduces them to about 1e-14 V, a gain off by 1 %
#: by millivolts and more, so 1e-6 V is far above round-off and far below any wrong controller.
CONTROLLER_CHECK_TOL = 1e-6



def read_csv_table(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """Read a numeric CSV with a header row into ``{column name: values}`` (names stripped).

    Raises
    ------
    DataError
        Unreadable file, no header, duplicate or empty column names, ragged rows, non-numeric or
        non-finite cells (the message names the row and column), fewer than 2 data rows.
    """
    p = Path(path)
    try:
        with p.open(newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise DataError(f"cannot read CSV {p}: {e}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise DataError(f"{p} is not a text CSV file: {e}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise DataError(f"{p} is empty: expected a header row and data rows")
    header = [c.strip() for c in rows[0]]
    if any(not h for h in header):
        raise DataError(f"{p}: the header has an empty column name: {rows[0]}")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise DataError(f"{p}: duplicate column names {dup} in the header")
    body = rows[1:]
    if len(body) < 2:
        raise DataError(f"{p}: need at least 2 data rows, found {len(body)}")
    data = np.empty((len(body), len(header)))
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise DataError(f"{p}: row {i + 2} has {len(r)} fields, the header has {len(header)}")
        for j, c in enumerate(r):
            try:
                v = float(c)
            except ValueError:
                raise DataError(f"{p}: row {i + 2}, column {header[j]!r}: {c.strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise DataError(f"{p}: row {i + 2}, column {header[j]!r} is not finite ({c.strip()})")
            data[i, j] = v
    return {h: np.ascontiguousarray(data[:, j]) for j, h in enumerate(header)}


def _uniform_ts(t: NDArray[np.float64], p: Path, col: str) -> float:
    dt = np.diff(t)
    ts = float(np.median(dt))
    if not ts > 0:
        raise DataError(f"{p}: time column {col!r} is not increasing (median step {ts} s)")
    bad = np.flatnonzero(np.abs(dt - ts) > _UNIFORM_TOL * ts + 1e-12)
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{p}: time column {col!r} is not uniform: step {dt[i]:.9g} s at row {i + 3} "
                        f"(median {ts:.9g} s, {bad.size} irregular steps); resample the log first")
    return ts


def read_qube_csv(path: str | Path, *, controller: PDController | None = None,
                  controller_text: str | None = None, controller_check: str = "error",
                  controller_tol: float = CONTROLLER_CHECK_TOL) -> Experiment:
    """Read one QUBE-Servo 2 log (format ``qube``, see the module docstring).

    Parameters
    ----------
    path : str or Path
        The CSV file.
    controller : PDController, optional
        The controller that ran; recorded in ``source["controller"]`` (gains) so the closed-loop
        protocol can re-run it.
    controller_text : str, optional
        The controller description in the data set's own format, kept verbatim in
        ``source["controller_text"]``.
    controller_check : {"error", "warn", "off"}
        With a ``controller``: re-run it on the logged angles and references and compare with
        ``control_output`` (:func:`check_controller`, result in ``source["controller_check"]``); a
        mismatch beyond ``controller_tol`` V is a :class:`DataError` (``"warn"``: a warning).
    controller_tol : float
        Tolerance of that check, V.

    Returns
    -------
    Experiment
        ``name`` = file stem, ``u`` = plant_input, ``beta = alpha + pi``.
    """
    p = Path(path)
    tab = read_csv_table(p)
    missing = [c for c in QUBE_COLUMNS if c not in tab]
    if missing:
        raise DataError(f"{p}: not a qube log: missing columns {missing}; found {list(tab)} "
                        f"(use --format generic with a column map for other CSVs)")
    ts = _uniform_ts(tab["t"], p, "t")
    if abs(tab["t"][0]) > 0.5 * ts:
        raise DataError(f"{p}: time column 't' must start at 0 s, starts at {tab['t'][0]} s")
    theta = tab["theta"]
    beta = tab["alpha"] + math.pi
    u = tab["plant_input"]
    commanded = tab["control_output"] + tab["feedforward"]
    extras = {"target_theta": tab["target_theta"], "target_alpha": tab["target_alpha"],
              "feedforward": tab["feedforward"], "control_output": tab["control_output"],
              "saturation": tab["saturation"], "voltage": commanded}
    source: dict[str, Any] = {
        "csv": str(p.resolve()), "format": "qube", "ts_from": "column t (uniform)",
        "conventions": "beta = alpha + pi (alpha from upright, same direction); u = plant_input (applied); "
                       "voltage = control_output + feedforward (commanded)",
    }
    if controller is not None:
        source["controller"] = {"format": CONTROLLER_FORMAT, **controller.as_dict()}
        if controller_check != "off":
            source["controller_check"] = check_controller(
                controller, tab, ts, run=str(p), tol=controller_tol, on_mismatch=controller_check)
    if controller_text is not None:
        source["controller_text"] = controller_text
    return Experiment(p.stem, ts, u, theta, beta, x0=Experiment.initial_state(theta, beta, ts),
                      source=source, extras=extras)


def check_controller(controller: PDController, tab: Mapping[str, NDArray[np.float64]], ts: float, *,
                     run: str = "run", tol: float = CONTROLLER_CHECK_TOL, on_mismatch: str = "error") -> dict[str, Any]:
    """Re-run ``controller`` on a qube log's angles and references and compare with ``control_output``.

    Parameters
    ----------
    controller : PDController
        The controller said to have run.
    tab : mapping
        The log's columns (``theta``, ``alpha``, ``target_theta``, ``target_alpha``, ``control_output``).
    ts : float
        Sample period, s.
    run : str
        Name of the run, for the message.
    tol : float
        Largest accepted ``max |control_output - re-run|`` in V (default :data:`CONTROLLER_CHECK_TOL`).
    on_mismatch : {"error", "warn"}
        A mismatch beyond ``tol`` raises :class:`DataError` naming the run and the mismatch, or
        (``"warn"``) issues a ``UserWarning`` with the same text and is recorded as failed.

    Returns
    -------
    dict
        ``{"ok", "max_abs_V", "rms_V", "row", "tol_V", "controller"}``; ``row`` is the CSV row (header
        = 1) of the largest mismatch. :func:`write_bag` stores it in the bag's metadata.
    """
    if on_mismatch not in ("error", "warn"):
        raise ConfigError(f"on_mismatch must be 'error' or 'warn', got {on_mismatch!r}")
    if not (math.isfinite(tol) and tol >= 0):
        raise ConfigError(f"controller check tolerance must be >= 0 V, got {tol!r}")
    r = controller.run(tab["theta"], tab["alpha"], ts=ts, target_theta=tab["target_theta"],
                       target_alpha=tab["target_alpha"])
    diff = np.abs(r.control_output - tab["control_output"])
    i = int(np.argmax(diff))
    out = {"ok": bool(diff[i] <= tol), "max_abs_V": float(diff[i]), "rms_V": float(np.sqrt(np.mean(diff ** 2))),
           "row": i + 2, "tol_V": float(tol), "controller": controller.as_dict()}
    if not out["ok"]:
        gains = ", ".join(f"{k} {v:g}" for k, v in controller.as_dict().items() if k != "u_max")
        msg = (f"{run}: the controller ({gains}) does not reproduce the logged control_output: max mismatch "
               f"{diff[i]:.3g} V at row {i + 2} (RMS {out['rms_V']:.3g} V, tolerance {tol:g} V); wrong "
               f"controller file? (furuta-import-csv --controller FILE, or --allow-controller-mismatch "
               f"to import anyway with a warning)")
        if on_mismatch == "error":
            raise DataError(msg)
        import warnings

        warnings.warn(msg, UserWarning, stacklevel=3)
    return out


def parse_column_map(spec: str | Mapping[str, str]) -> dict[str, str]:
    """Parse ``"t=time,theta=arm,beta=pend,u=volts"`` or a YAML file path or a mapping into a dict.

    Raises
    ------
    ConfigError
        Malformed entries, a YAML file that is not a flat mapping, a missing ``theta``/``u`` or
        neither ``beta`` nor ``alpha`` (or both).
    """
    if isinstance(spec, Mapping):
        m = {str(k): str(v) for k, v in spec.items()}
    else:
        s = str(spec).strip()
        if s.endswith((".yaml", ".yml")) or (Path(s).is_file() and "=" not in s):
            import yaml
            try:
                raw = yaml.safe_load(Path(s).read_text())
            except (OSError, yaml.YAMLError) as e:
                raise ConfigError(f"cannot read column map {s}: {e}") from None
            if not isinstance(raw, Mapping):
                raise ConfigError(f"column map {s} must be a YAML mapping field: column, got {type(raw).__name__}")
            m = {str(k): str(v) for k, v in raw.items()}
        else:
            m = {}
            for part in s.split(","):
                if not part.strip():
                    continue
                if "=" not in part:
                    raise ConfigError(f"column map entry {part!r} must look like field=column")
                k, v = (x.strip() for x in part.split("=", 1))
                if not k or not v:
                    raise ConfigError(f"column map entry {part!r} has an empty field or column")
                if k in m:
                    raise ConfigError(f"column map names field {k!r} twice")
                m[k] = v
    if "theta" not in m or "u" not in m:
        raise ConfigError(f"column map needs at least theta= and u= (and beta= or alpha=), got {m}")
    if ("beta" in m) == ("alpha" in m):
        raise ConfigError(f"column map needs exactly one of beta= (from downward) or alpha= (from upright), got {m}")
    for k in m:
        if k not in _CORE_FIELDS and (not k.replace("_", "a").isalnum() or k[0].isdigit()):
            raise ConfigError(f"extra field name {k!r} must be letters, digits and underscores")
    return m


def read_generic_csv(path: str | Path, columns: str | Mapping[str, str], *, ts: float | None = None) -> Experiment:
    """Read any CSV through a column map (see :func:`parse_column_map`).

    Parameters
    ----------
    path : str or Path
    columns : str or mapping
        ``field=column`` pairs, a YAML file of them, or a mapping.
    ts : float, optional
        Sample period in s; required when the map has no ``t`` column, checked against it otherwise.
    """
    p = Path(path)
    m = parse_column_map(columns)
    tab = read_csv_table(p)
    missing = {f: c for f, c in m.items() if c not in tab}
    if missing:
        raise DataError(f"{p}: columns {sorted(missing.values())} of the column map (fields "
                        f"{sorted(missing)}) are not in the header {list(tab)}")
    if "t" in m:
        ts_c = _uniform_ts(tab[m["t"]], p, m["t"])
        if ts is not None and abs(ts_c - ts) > 1e-6 * ts:
            raise DataError(f"{p}: column {m['t']!r} has period {ts_c} s but ts={ts} s was given")
        ts = ts_c
    elif ts is None or not ts > 0:
        raise ConfigError(f"{p}: the column map has no t= column, so a positive ts (s) must be given")
    theta = tab[m["theta"]]
    beta = tab[m["beta"]] if "beta" in m else tab[m["alpha"]] + math.pi
    om = tab[m["omega"]] if "omega" in m else None
    bd = tab[m["beta_dot"]] if "beta_dot" in m else None
    extras = {f: tab[c] for f, c in m.items() if f not in _CORE_FIELDS}
    source = {"csv": str(p.resolve()), "format": "generic", "columns": dict(m)}
    return Experiment(p.stem, float(ts), tab[m["u"]], theta, beta, om, bd,
                      Experiment.initial_state(theta, beta, float(ts), om, bd), source, extras)


def find_controller_file(csv_path: str | Path) -> Path | None:
    """The ``controller.toml`` beside a CSV, if any."""
    c = Path(csv_path).resolve().parent / CONTROLLER_FILE
    return c if c.is_file() else None


def write_bag(out_dir: str | Path, exp: Experiment, *, controller_text: str | None = None,
              storage: str = "mcap") -> Path:
    """Write ``exp`` as a bag at ``out_dir/<exp.name>/`` (and the controller beside it).

    The applied voltage ``exp.u`` goes on ``/furuta/applied_voltage``, the extra ``voltage`` (the
    commanded voltage) on ``/furuta/voltage``, every other extra on ``/furuta/<name>``. The
    controller is kept twice: verbatim in ``out_dir/<name>/controller.toml`` and in the bag's
    ``metadata.yaml`` ``custom_data`` (``controller``, ``controller_format``), which
    :func:`controller_of` reads back.
    """
    from .bags import write_experiment_bag

    d = Path(out_dir) / exp.name
    custom = {"source_csv": str(exp.source.get("csv", "")), "format": str(exp.source.get("format", "")),
              "conventions": str(exp.source.get("conventions", ""))}
    if controller_text is not None:
        custom["controller"] = controller_text
        custom["controller_format"] = CONTROLLER_FORMAT
    chk = exp.source.get("controller_check")
    if isinstance(chk, Mapping):  # the importer's re-run of the controller against control_output
        import json

        custom["controller_check"] = json.dumps({k: v for k, v in chk.items() if k != "controller"}, sort_keys=True)
    # The commanded voltage rides as the extra "voltage" on /furuta/voltage: the bag writer's own
    # voltage topic would repeat the applied voltage, so it is switched off here.
    has_cmd = "voltage" in exp.extras
    write_experiment_bag(d, exp, storage=storage, voltage_topic=None if has_cmd else "/furuta/voltage",
                         custom_data=custom)
    if controller_text is not None:
        (d / CONTROLLER_FILE).write_text(controller_text)
    return d


def import_csv(paths: Sequence[str | Path], out_dir: str | Path, *, fmt: str = "qube",
               columns: str | Mapping[str, str] | None = None, controller: str | Path | None = None,
               ts: float | None = None, storage: str = "mcap", controller_mismatch: str = "error",
               voltage_limit: float = VOLTAGE_LIMIT) -> list[Path]:
    """Convert CSV logs to bags, one per file at ``out_dir/<file stem>/`` (the CLI's work).

    Parameters
    ----------
    paths : sequence of paths
        CSV files.
    out_dir : path
        Output directory (created); an existing ``<stem>`` bag is never overwritten.
    fmt : {"qube", "generic"}
    columns : str or mapping, optional
        Column map, required for ``generic``.
    controller : path, optional
        Controller description (TOML, the data set's format). Default: ``controller.toml`` beside
        each CSV, if present (``qube``: required, since the data are closed loop).
    ts : float, optional
        Sample period for ``generic`` CSVs without a time column.
    storage : {"mcap", "sqlite3"}
    controller_mismatch : {"error", "warn"}
        ``qube``: every run's ``control_output`` is compared with the controller re-run on its logged
        angles and references (:func:`check_controller`); a mismatch is an error naming the run and
        its size before any bag is written, or (``"warn"``) a warning. The bag's metadata records
        the check (``controller_check``).
    voltage_limit : float
        |u| above this (V) is refused, naming the file and row; default 10 V, the QUBE-Servo 2's
        limit. Angles and rates an encoder read at the data's rate cannot record are refused too
        (:func:`furuta_model.io.bags.physical_range_problem`).

    Every file is read and checked before the first bag is written, and if writing one fails the
    bags this call wrote are removed: all of them or none.
    """
    if controller_mismatch not in ("error", "warn"):
        raise ConfigError(f"controller_mismatch must be 'error' or 'warn', got {controller_mismatch!r}")
    if fmt not in ("qube", "generic"):
        raise ConfigError(f"unknown CSV format {fmt!r}; use 'qube' or 'generic'")
    if fmt == "generic" and columns is None:
        raise ConfigError("format 'generic' needs a column map (--columns t=...,theta=...,beta=...,u=...)")
    if not paths:
        raise ConfigError("no CSV files given")
    stems = [Path(p).stem for p in paths]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise ConfigError(f"several CSVs share the stem(s) {dup}: bags are named by stem, import them separately")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file: give a directory (one bag per CSV is written inside it)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {str(out)!r}: {str(parent)!r} is a file, not a directory")
            break
    for s in stems:
        if (out / s).exists():
            raise DataError(f"{out / s} already exists: choose another --out or remove it (bags are never overwritten)")
    exps: list[tuple[Experiment, str | None]] = []
    for p in paths:  # read (and check) every run before writing any bag
        cfile = Path(controller) if controller is not None else find_controller_file(p)
        ctrl = text = None
        if cfile is not None:
            ctrl = PDController.from_toml(cfile)
            text = cfile.read_text()
        elif fmt == "qube":
            raise ConfigError(f"{p}: no controller.toml beside it and no --controller given; the qube runs "
                              f"are closed loop and the controller that ran must travel with them")
        if fmt == "qube":
            exp = read_qube_csv(p, controller=ctrl, controller_text=text, controller_check=controller_mismatch)
        else:
            exp = read_generic_csv(p, columns, ts=ts)  # type: ignore[arg-type]
        _check_physical(exp, Path(p), voltage_limit)
        exps.append((exp, text))
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    try:
        for exp, text in exps:
            written.append(write_bag(out, exp, controller_text=text, storage=storage))
    except BaseException:
        import shutil

        for d in written:
            shutil.rmtree(d, ignore_errors=True)
        if made:
            shutil.rmtree(out, ignore_errors=True)
        raise
    return written


def _check_physical(exp: Experiment, p: Path, voltage_limit: float) -> None:
    """Refuse a run with a non-physical value, naming the file and the CSV row (header = row 1)."""
    from .bags import physical_range_problem

    bad = physical_range_problem(exp.ts, exp.theta, exp.beta, exp.u, exp.omega, exp.beta_dot, voltage_limit)
    if bad is not None:
        i, what = bad
        raise DataError(f"{p}: row {i + 2}: {what}; nothing was imported")


def controller_of(exp: Experiment) -> PDController | None:
    """The controller recorded with an experiment, or None.

    Looked up in order: ``source["controller"]`` (gains, set by :func:`read_qube_csv`),
    ``source["custom_data"]["controller"]`` (TOML text in a bag's metadata), a ``controller.toml``
    in the bag directory ``source["bag"]``.
    """
    src = exp.source or {}
    c = src.get("controller")
    if isinstance(c, Mapping):
        return PDController.from_mapping(c, source=f"experiment {exp.name!r}")
    custom = src.get("custom_data") or {}
    if isinstance(custom, Mapping) and custom.get("controller"):
        fmt_ = custom.get("controller_format", CONTROLLER_FORMAT)
        if fmt_ != CONTROLLER_FORMAT:
            raise ConfigError(f"experiment {exp.name!r}: unknown controller format {fmt_!r} (know {CONTROLLER_FORMAT})")
        return PDController.from_toml_text(str(custom["controller"]), source=f"bag {src.get('bag', exp.name)}")
    bag = src.get("bag")
    if bag:
        f = Path(str(bag)) / CONTROLLER_FILE
        if f.is_file():
            return PDController.from_toml(f)
    return None
