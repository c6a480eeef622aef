"""The discrepancy workflow on the real QUBE-Servo 2 runs (issue 6), through ``furuta-discover``.

::

    ./run python scripts/discover_real_data.py [--config src/furuta_identifier/config/qube-servo2.yaml]
           [--bags bags/qube] [--out results/qube-discover] [--max-effects 10]

Uses the config's fixed split (10 training runs, 6 held out) and its ``real_data:`` settings
(multiple-shooting horizons, smoothing, bounds). Without ``--bags`` the CSVs of the config's ``data:``
directory are imported first (``furuta-import-csv --format qube``) into a temporary directory. Then
runs ``furuta-discover --config CONFIG --train ... --test ... --out OUT --max-effects K`` and prints
its step table (``OUT/report.md``); the figures in docs/discrepancy.md are this script's.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO / "src/furuta_identifier/config/qube-servo2.yaml"))
    ap.add_argument("--bags", default=None, help="directory of imported bags (DIR/<stem>/); default: import the CSVs")
    ap.add_argument("--out", default="results/qube-discover")
    ap.add_argument("--max-effects", type=int, default=10)
    ap.add_argument("--no-figures", action="store_true")
    a = ap.parse_args(argv)

    from furuta_identifier.cli_discover import main as discover_main
    from furuta_identifier.cli_import import main as import_main
    from furuta_model.protocols import load_real_config

    cfg = load_real_config(a.config)
    if not cfg.train or not cfg.test:
        print(f"{a.config}: the real_data: section needs a split (train/test stems)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="qube-bags-") as tmp:
        bags = Path(a.bags) if a.bags else Path(tmp)
        if a.bags is None:
            data = Path(cfg.data or "../shared/data/qube-servo2")
            data = data if data.is_absolute() else (REPO / data).resolve()
            csvs = [str(data / f"{s}.csv") for s in (*cfg.train, *cfg.test)]
            if import_main(["--format", "qube", *csvs, "--out", str(bags)]) != 0:
                return 1
        args = ["--config", a.config, "--train", *(str(bags / s) for s in cfg.train),
                "--test", *(str(bags / s) for s in cfg.test), "--out", a.out, "--max-effects", str(a.max_effects)]
        if a.no_figures:
            args.append("--no-figures")
        rc = discover_main(args)
    if rc == 0:
        print((Path(a.out) / "report.md").read_text())
    return rc


if __name__ == "__main__":
    sys.exit(main())
