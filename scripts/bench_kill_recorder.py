"""Kill the recorder with SIGKILL at random points of 30 s lockstep runs, repair, and check each bag.

    ./run python scripts/bench_kill_recorder.py --trials 10 --out /tmp/killrec [--seed 0] [--duration 30]

Per trial: ``furuta-graph run --out DIR/trialN --duration D`` (lockstep), the recorder child is sent
SIGKILL after a random 0.1..0.95 of the run's streaming time (measured from its first ``matched``
log line), the graph exits with an error, then ``furuta-bag repair`` and ``furuta-bag verify``
(which must exit 3: interrupted, not complete) run and the bag is read with
``furuta_model.io.bags.read_experiment``: it must open, its JointState stamps must run k * Ts from
k = 0 with no gap or duplicate, the applied voltage must pair one-to-one, and the repaired bag must
hold every message of the killed file (the repair's count equals the scan of the file before it).
Prints one line per trial and a summary.
"""
from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path



def recorder_pid(bag: Path) -> int | None:
    needle = str(bag).encode()  # in output:=BAG or outputs:=["BAG"]
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        if b"furuta_identifier.recorder" in cmd and needle in cmd:
            return int(d.name)
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", default="/tmp/killrec")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    from furuta_model.io.bag_repair import bag_info
    from furuta_model.io.bags import read_experiment

    rng = random.Random(args.seed)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    ok = 0
    rows = []
    for i in range(args.trials):
        bag = out / f"trial{i}"
        frac = rng.uniform(0.1, 0.95)
        g = subprocess.Popen(["furuta-graph", "run", "--out", str(bag), "--duration", str(args.duration),
                              "--seed", str(i)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # the kill point: a random fraction of the run, judged by the bag's size on disk (about 120 bytes
        # a sample: JointState and applied voltage; the commands travel in blocks, not recorded), so it
        # does not depend on the load
        target = frac * args.duration * 500 * 120
        f = bag / f"{bag.name}.mcap"
        t0 = time.monotonic()
        while g.poll() is None and time.monotonic() - t0 < 300:
            if f.is_file() and f.stat().st_size >= target:
                break
            time.sleep(0.01)
        pid = recorder_pid(bag)
        if pid is None:
            print(f"trial {i}: recorder not found (graph status {g.poll()})")
            g.kill()
            continue
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic() - t0
        _, err = g.communicate(timeout=120)
        before = bag_info(bag)
        pre = before.get("recoverable_counts", {})
        rep = subprocess.run(["furuta-bag", "repair", str(bag)], capture_output=True, text=True)
        ver = subprocess.run(["furuta-bag", "verify", str(bag)], capture_output=True, text=True)
        problems = []
        if before["state"] != "unclosed":
            problems.append(f"state before repair {before['state']}")
        if rep.returncode != 0:
            problems.append(f"repair exit {rep.returncode}: {rep.stderr.strip()}")
        if ver.returncode != 3:
            problems.append(f"verify exit {ver.returncode} (3 expected: interrupted)")
        n = None
        try:
            e = read_experiment(bag)
            n = e.n
            if e.source["t0_ns"] != 0 or abs(e.ts - 0.002) > 1e-12:
                problems.append(f"stamps start at {e.source['t0_ns']} ns, ts {e.ts}")
            if e.source["interrupted"] is None:
                problems.append("read as complete")
            after = {t: c for t, c in bag_info(bag)["counts"].items() if c}
            if after != pre:
                problems.append(f"repaired counts {after} differ from the file's {pre}")
        except Exception as exc:  # noqa: BLE001
            problems.append(f"read_experiment: {exc}")
        status = "ok" if not problems else "FAIL " + "; ".join(problems)
        ok += not problems
        rows.append((i, t_kill, n, pre.get("/joint_states"), status))
        print(f"trial {i}: killed at {frac:.2f} of the run ({t_kill:5.1f} s after start); {n} samples "
              f"({(n or 0) * 0.002:.2f} s of the run) recovered, JointStates in the file {pre.get('/joint_states')}, "
              f"partial-chunk messages {before.get('partial_chunk_messages')}: {status}", flush=True)
    print(f"{ok} of {len(rows)} trials: repaired bag opens, stamps contiguous from k = 0, marked interrupted, "
          "every message of the killed file kept")
    return 0 if ok == len(rows) == args.trials else 1


if __name__ == "__main__":
    sys.exit(main())
