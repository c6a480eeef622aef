"""``furuta-import-csv``: CSV logs of real machines -> one rosbag2 bag per file.

Examples
--------
Import the QUBE-Servo 2 runs (controller.toml beside the CSVs is picked up)::

    furuta-import-csv --format qube ../shared/data/qube-servo2/*.csv --out bags/qube

Any other CSV, through a column map::

    furuta-import-csv --format generic log.csv --columns t=time,theta=arm,beta=pend,u=volts --out bags/x
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from furuta_model.errors import FurutaError


def _version() -> str:
    from furuta_identifier.cli_common import version_string

    return version_string("furuta-import-csv")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="furuta-import-csv",
        description="Convert CSV logs to rosbag2 bags (one per file at OUT/<file stem>/), carrying "
                    "voltages, joint states, references, feedforward and the controller that ran.")
    p.add_argument("csv", nargs="+", help="CSV files")
    p.add_argument("--format", dest="fmt", choices=("qube", "generic"), default="qube",
                   help="qube: QUBE-Servo 2 logs (t, target_theta, target_alpha, theta, alpha, control_output, "
                        "feedforward, plant_input, saturation); generic: any CSV through --columns")
    p.add_argument("--out", required=True, help="output directory (one bag per CSV at OUT/<stem>/)")
    p.add_argument("--controller", default=None,
                   help="controller description (TOML: kp_theta, kd_theta, kp_alpha, kd_alpha, tau); "
                        "default: controller.toml beside each CSV")
    p.add_argument("--columns", default=None,
                   help="generic format: field=column pairs (t, theta, beta or alpha, u, omega, beta_dot; "
                        "other fields become extras) or a YAML file of them")
    p.add_argument("--ts", type=float, default=None, help="sample period in s when the CSV has no time column")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    p.add_argument("--voltage-limit", type=float, default=10.0, metavar="V",
                   help="refuse a run whose applied voltage exceeds +/-V (default 10 V, the QUBE-Servo 2's limit)")
    p.add_argument("--version", action="version", version=_version())
    p.add_argument("--allow-controller-mismatch", action="store_true",
                   help="qube: import even if re-running the controller on the logged angles and references "
                        "does not reproduce control_output (a warning instead of an error; the bag records "
                        "the check)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(argv)
    from furuta_model.io.csv_import import import_csv

    import warnings

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            bags = import_csv(args.csv, args.out, fmt=args.fmt, columns=args.columns, controller=args.controller,
                              ts=args.ts, storage=args.storage,
                              controller_mismatch="warn" if args.allow_controller_mismatch else "error",
                              voltage_limit=args.voltage_limit)
    except (FurutaError, OSError) as e:
        print(f"furuta-import-csv: error: {e}", file=sys.stderr)
        return 2
    for w in caught:
        print(f"furuta-import-csv: warning: {w.message}", file=sys.stderr)
    for b in bags:
        print(f"wrote {b}")
    print(f"{len(bags)} bag(s) in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
