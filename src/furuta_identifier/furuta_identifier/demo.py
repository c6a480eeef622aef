"""``furuta-demo``: the main job end to end on the embedded default (what ``./run demo`` runs).

1. simulate the paper's 8 experiments (30 s at 500 Hz, 5 train + 3 test) through the ROS 2 graph:
   simulator node + experiment driver + recorder, in lockstep, one rosbag2 bag each;
2. identify the six parameters with FOGWO + least-squares polish on the 5 training bags;
3. score the model on the 3 held-out bags and write ``result.json``, ``report.md`` and figures.

The true parameters are the paper's identified values (Eq. 23), so the demo also prints how close
the identification came. ``--offline`` generates the same experiments without ROS (core only).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

MARKER = ".furuta-demo"


def _say(msg: str) -> None:
    print(f"[furuta-demo] {msg}", flush=True)


def _preload() -> None:
    try:
        import matplotlib.pyplot  # noqa: F401  (the report's figures)

        from furuta_identifier import cli_identify  # noqa: F401
        from furuta_model import identification  # noqa: F401
    except Exception:  # noqa: BLE001 - step 2 imports them again and reports any error itself
        pass


def _fresh_dir(path: Path) -> None:
    """Remove a previous demo output (only one this command made: it carries a marker file)."""
    if path.exists():
        if not (path / MARKER).exists():
            raise SystemExit(f"[furuta-demo] {path} exists and was not made by furuta-demo: choose another --bags/--out")
        shutil.rmtree(path)
    path.mkdir(parents=True)
    (path / MARKER).write_text("made by furuta-demo; removed by the next run\n")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="furuta-demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bags", default="bags/demo", help="where the 8 bags go (default bags/demo)")
    ap.add_argument("--out", default="results/demo", help="report directory (default results/demo)")
    ap.add_argument("--seed", type=int, default=1, help="seed for excitations and the optimizer")
    ap.add_argument("--jobs", type=int, default=2, help="experiments simulated in parallel (own ROS domains)")
    ap.add_argument("--offline", action="store_true", help="generate the experiments without ROS (core only)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bags, out = Path(args.bags), Path(args.out)
    t0 = time.monotonic()
    _fresh_dir(bags)
    _fresh_dir(out)
    if args.offline:
        from furuta_model.generate import write_paper_bags

        _say("[1/2] generating the paper's 8 experiments offline (core model, no ROS)")
        write_paper_bags(bags, seed=args.seed, overwrite=True)
    else:
        _say("[1/2] simulating the paper's 8 experiments through the ROS 2 graph (sim + driver + recorder, lockstep)")
        cmd = [sys.executable, "-m", "furuta_identifier.graph", "paper", "--out", str(bags),
               "--seed", str(args.seed), "--jobs", str(args.jobs)]
        # while the graph runs (another process), import what step 2 needs (scipy, numba, matplotlib:
        # seconds on a loaded machine), so the identification starts at once
        threading.Thread(target=_preload, daemon=True).start()
        rc = subprocess.call(cmd)
        if rc != 0:
            _say(f"the ROS graph failed (exit {rc}); see the messages above. `furuta-demo --offline` runs without ROS.")
            return rc
    t1 = time.monotonic()
    exps = sorted((p for p in bags.iterdir() if (p / "metadata.yaml").exists()), key=lambda p: int(p.name[3:]))
    if len(exps) != 8:
        _say(f"expected 8 bags in {bags}, found {len(exps)}")
        return 1
    _say(f"      8 bags in {bags} ({t1 - t0:.0f} s)")
    _say("[2/2] identifying with FOGWO + least-squares polish: train exp1-5, test exp6-8")
    from furuta_identifier import cli_identify

    rc = cli_identify.main(["--train", *map(str, exps[:5]), "--test", *map(str, exps[5:]),
                            "--out", str(out), "--seed", str(args.seed)])
    if rc != 0:
        return rc
    res = json.loads((out / "result.json").read_text())
    from furuta_model import PAPER_PARAMS, PARAM_NAMES

    truth = PAPER_PARAMS.as_dict()
    print()
    print(f"{'param':>6} {'true':>10} {'identified':>12} {'error':>9}")
    for n in PARAM_NAMES:
        v = res["params"][n]
        print(f"{n:>6} {truth[n]:>10.5g} {v:>12.6g} {100 * (v - truth[n]) / abs(truth[n]):>+8.3f}%")
    s = res["summary"]["test"]
    print(f"\nheld-out fit: theta {s['theta_fit']:.2f} %, beta {s['beta_fit']:.2f} %, "
          f"beta bias-corrected {s['beta_corrected_fit']:.2f} %")
    print(f"optimisation + polish {res['elapsed_s']:.2f} s, {res['evaluations']} parameter sets simulated")
    print(f"\nreport: {out / 'report.md'}\nresult: {out / 'result.json'}\nfigures: {out}/*.png\nbags: {bags}/exp1..exp8")
    _say(f"done in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
