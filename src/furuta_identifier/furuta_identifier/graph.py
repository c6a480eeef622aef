"""``furuta-graph``: bring up the simulator + driver + recorder (+ predictor) graph with one command.

``launch``/``ros2 launch`` are not installable here, so this plain-Python supervisor starts the
console scripts as child processes (``python -m <module> --ros-args -p name:=value ...``) on one
ROS domain, shows progress, and stops them cleanly: on Ctrl-C (SIGINT) or SIGTERM every child gets
SIGINT in the order driver -> predictor -> simulator -> recorder (the recorder last so it records
everything and closes the bag; the simulator only stops stepping then, and keeps its publishers until
the recorder has closed, a second SIGINT), escalating to SIGTERM/SIGKILL after a timeout. Child output
goes to ``<bag>.logs/<node>.log``.

Start and end of a run (why no sample is lost, measured under load on 2 cores):

* start: the simulator steps only once ``/joint_states`` has every reader matched (recorder, lockstep
  driver, predictor) and ``/furuta/applied_voltage`` the recorder; the driver starts only once
  ``/furuta/voltage`` has every reader matched, its own ``/joint_states`` reader is matched, and in
  real time once the simulator is stepping (its first ``/clock``: before, the driver could start up
  to seconds before the simulator and the bag missed the start of the excitation); the predictor holds
  its predictions until both prediction topics are matched. All counts are matched endpoints
  (``Publisher.get_subscription_count`` / ``Subscription.get_publisher_count``), not the graph cache;
* end: a reader loses the messages it has not yet taken when their publisher goes away (Fast DDS
  here: the driver exiting 0.3 s after its last voltage lost the last 187 of 1500 voltages at the
  recorder in lockstep, and an order-paired predictor that lags loses its last inputs, so the last
  predictions). So no publisher of a recorded topic exits before the recorder: the driver stays alive
  after ``done`` (``linger``), a real-time simulator is told to stop stepping and keeps its
  publishers, and the recorder closes the bag itself once nothing has arrived for ``RECORD_IDLE_S``;
  then the others are stopped. The recorder's per-topic counts are then checked against what was sent
  (lockstep: every topic, predictions included; real time: the simulator's published count and every
  voltage), and an incomplete bag is an error.

Commands::

    furuta-graph run --out BAG [--mode lockstep|realtime] [--kind multisine] [--amplitude 0.5]
                     [--duration 30] [--seed 0] [--storage mcap] [--predictor] [--params FILE]
                     [--sim k=v ...] [--excite k=v ...] [--processes one|per-node] [--profile]
    furuta-graph paper --out DIR [--seed N] [--params FILE] [--duration 30] [--jobs 1]

``run`` in lockstep, open loop, without predictor (voltages in blocks) starts the simulator, the
driver and the recorder as three nodes of one process (:mod:`furuta_identifier.graph_host`,
``--processes one``, the default): one interpreter's imports instead of three, no discovery across
processes, every shared endpoint matched on both sides before the first block instead of fixed
settle times, and an exit as soon as the bag is closed (a 30 s experiment at load 9-10: 8.9-17.2 s
end to end with a process per node, 4.7-8.1 s in one; ``--profile`` prints where the time goes).
The bag is the same, byte for byte. ``--processes per-node`` (and every other run) keeps a process per node.

``paper`` produces the 8 experiments DIR/exp1..exp8 (exp1-5 train, exp6-8 test) through the graph in
lockstep, each a bag that ``furuta_model.io.bags.read_experiment`` reads, plus
``DIR/graph_manifest.json`` (roles, design, wall time). ``--design generate`` (default) takes the
voltages of :mod:`furuta_model.generate`'s plan (gentle multisine/PRBS/chirp and guarded
energy-pumping bursts; the closed-loop voltages as the offline loop chose them) and replays them
through the simulator, so each bag equals the offline generator's experiment (before its measurement
effects; the simulator quantises to ``--encoder-counts``). ``--design live`` runs
:data:`LIVE_DESIGN` with the swing-ups closed through the graph. ``--params`` is a YAML/JSON file with the model's
``alpha, a, b, gl, d, k`` (a flat mapping, a ``params`` key or the ``/**: ros__parameters:`` form).
Exit status: 0 when every run completed, 1 when a child failed, 130 on Ctrl-C.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from furuta_identifier import graph_guard


def _process_start() -> float:
    """``time.monotonic()`` at this process's start (Linux ``/proc``, 10 ms resolution; else now):
    the origin of ``--profile``'s timeline, so interpreter start and imports are in it."""
    try:
        start = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        up = float(Path("/proc/uptime").read_text().split()[0])
        return time.monotonic() - (up - start / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.monotonic()


#: monotonic time of the process start and of this module's import (``--profile``)
T_PROCESS = _process_start()
T_IMPORTED = time.monotonic()

SIM = "furuta_sim_node.sim_node"
EXCITE = "furuta_sim_node.excite_node"
RECORD = "furuta_identifier.recorder"
RECORD_IDLE_S = 4.0  # the recorder closes after this long without a message
#: s a driver or simulator keeps its publishers after its end (the supervisor stops it before that)
LINGER_S = RECORD_IDLE_S + 60.0
IDENT = "furuta_identifier.identifier_node"
#: the simulator, driver and recorder of an open-loop lockstep run as nodes of one process
HOST = "furuta_identifier.graph_host"
#: samples that may wait in the one-process graph's recorder queues (window + block) without
#: reaching Fast DDS's 5000 a keep-all reader: beyond, the run uses a process per node
HOST_MAX_IN_FLIGHT = 4000
PROCESSES = ("one", "per-node")

#: ``furuta-graph paper --design live``: 8 experiments with the swing-ups closed through the graph (the
#: driver's EnergyPump reads /joint_states): gentle open-loop inputs and two energy-pumping runs.
LIVE_DESIGN: tuple[dict[str, Any], ...] = (
    {"kind": "multisine", "amplitude": 0.5, "f_min": 0.1, "f_max": 2.0},
    {"kind": "chirp", "amplitude": 0.5, "f0": 0.1, "f1": 2.0},
    {"kind": "prbs", "amplitude": 0.3, "hold": 0.2},
    {"kind": "step", "amplitude": 0.3, "t_step": 0.5},
    {"kind": "multisine", "amplitude": 0.3, "f_min": 0.2, "f_max": 3.0},
    {"kind": "prbs", "amplitude": 0.4, "hold": 0.1},
    {"kind": "swingup", "amplitude": 2.0, "target_angle": 2.0},
    {"kind": "swingup", "amplitude": 2.5, "target_angle": 2.5},
)


class GraphError(RuntimeError):
    """A child failed or the graph could not be brought up; the message names the child and its log."""


def _ros_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_ros_value(x) if not isinstance(x, str) else json.dumps(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def ros_args(params: Mapping[str, Any]) -> list[str]:
    """``--ros-args -p name:=value ...`` for a parameter mapping."""
    out = ["--ros-args"]
    for k, v in params.items():
        out += ["-p", f"{k}:={_ros_value(v)}"]
    return out


def load_params_file(path: str | os.PathLike[str]) -> dict[str, float]:
    """The six model parameters from a YAML/JSON file (flat, ``params:`` key, result.json or ros__parameters)."""
    import yaml

    from furuta_model.params import PARAM_NAMES

    p = Path(path)
    if not p.is_file():
        raise GraphError(f"--params file {str(p)!r} does not exist")
    data = yaml.safe_load(p.read_text())
    for key in ("params", "ros__parameters"):
        if isinstance(data, Mapping) and key not in data and len(data) == 1:
            inner = next(iter(data.values()))
            if isinstance(inner, Mapping) and key in inner:
                data = inner
        if isinstance(data, Mapping) and key in data and isinstance(data[key], Mapping):
            data = data[key]
    if not isinstance(data, Mapping) or any(n not in data for n in PARAM_NAMES):
        raise GraphError(f"--params file {str(p)!r} must give {list(PARAM_NAMES)}")
    return {n: float(data[n]) for n in PARAM_NAMES}


def _kv(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    import yaml

    out: dict[str, Any] = {}
    for it in items or ():
        if "=" not in it:
            raise GraphError(f"{what} entries must be name=value, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = yaml.safe_load(v)
    return out


def _parent_death_signal() -> Any:
    """A ``preexec_fn`` that has Linux send the child SIGTERM when the supervisor dies (even by SIGKILL),
    so no simulator keeps publishing and no recorder keeps its bag open after it; None elsewhere.

    libc is resolved here, in the parent: the function the child runs between fork and exec is one
    C call (``prctl(PR_SET_PDEATHSIG, SIGTERM)``)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def set_pdeathsig() -> None:
        prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG

    return set_pdeathsig


_PREEXEC = _parent_death_signal()


@dataclass
class Child:
    """One supervised child process."""

    name: str
    module: str
    params: dict[str, Any]
    log: Path
    proc: subprocess.Popen | None = None
    on_line: Any = None
    #: the arguments after ``-m module`` (None: ``ros_args(params)``); the one-process graph is given
    #: a parameter file, and its ``params`` then only name its bags (for ``graph_guard``)
    argv: list[str] | None = None
    #: the first SIGINT only stops its work (the publishers stay for the readers); a second ends it
    lingers: bool = False
    signalled: int = 0
    #: monotonic times of the start, of each output line as it arrived, and of the end of the output
    t_start: float | None = None
    lines: list[tuple[float, str]] = field(default_factory=list, repr=False)
    t_exit: float | None = None
    _thread: threading.Thread | None = field(default=None, repr=False)

    def start(self, env: Mapping[str, str]) -> None:
        cmd = [sys.executable, "-m", self.module] + (ros_args(self.params) if self.argv is None else self.argv)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self.t_start = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(env),
                                     start_new_session=True, text=True, bufsize=1, preexec_fn=_PREEXEC)
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()
        graph_guard.register(self)

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        with open(self.log, "a") as f:
            for line in self.proc.stdout:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                f.write(line)
                f.flush()
                if self.on_line is not None:
                    self.on_line(self, line.rstrip("\n"))
        self.t_exit = time.monotonic()  # its output closed: the process has exited

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def cpu_seconds(self) -> float | None:
        """CPU time (user + system, s) the running child has used (Linux ``/proc``; None elsewhere)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (AttributeError, OSError, ValueError, IndexError):
            return None

    def signal(self, sig: int = signal.SIGINT) -> None:
        """Send ``sig`` without waiting."""
        if self.running():
            try:
                self.proc.send_signal(sig)
                self.signalled += 1
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL; return the exit status."""
        if self.proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
                self.signalled += 1
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
            except ProcessLookupError:
                break
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        return self.proc.poll()


class Graph:
    """A set of children on one ROS domain, stopped in reverse start order (recorder last)."""

    def __init__(self, log_dir: Path, domain_id: int | None = None, verbose: bool = True) -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []
        self.env = dict(os.environ)
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        # one furuta graph per ROS domain: a held domain is refused (or a free one taken and named)
        self.domain_id, self._domain_lock = graph_guard.hold_domain(domain_id, say=_say)
        self.env["ROS_DOMAIN_ID"] = str(self.domain_id)
        self.verbose = verbose

    def add(self, name: str, module: str, params: dict[str, Any], on_line: Any = None,
            lingers: bool = False, argv: list[str] | None = None) -> Child:
        c = Child(name, module, params, self.log_dir / f"{name}.log", on_line=on_line, lingers=lingers,
                  argv=argv)
        self.children.append(c)
        return c

    def start(self) -> None:
        for c in self.children:
            c.start(self.env)

    def stop(self, order: Sequence[str] = ("excite", "identifier", "sim", "record")) -> dict[str, int | None]:
        rc: dict[str, int | None] = {}
        if graph_guard.failed_child(self.children):  # a failed start: stop the rest at once
            graph_guard.kill_all(grace=3.0, children=self.children)
        ranked = sorted(self.children, key=lambda c: order.index(c.name) if c.name in order else -1)
        if not any(c.running() for c in self.children if c.name == "record"):
            # the recorder is done (or was never there): nothing waits for anyone, so every child is
            # told at once and they shut down side by side (one after the other took 5-11 s at load 10)
            for c in ranked:
                c.signal(signal.SIGINT)
        later: list[Child] = []
        for c in ranked:
            if c.name == "record" and len(ranked) > 1 and c.running():
                time.sleep(0.5)  # the last messages of the others reach the recorder before it closes
            if c.lingers and c.running():
                # stop its work now, but keep its publishers until the recorder has taken everything
                if c.signalled == 0:
                    c.signal(signal.SIGINT)
                later.append(c)
                continue
            rc[c.name] = c.stop()
        for c in later:
            rc[c.name] = c.stop()
        graph_guard.release_domain(self._domain_lock)
        self._domain_lock = None
        return {c.name: rc.get(c.name) for c in ranked}


def _check_progress(label: str, others: Sequence[Child], driver: Child, t_start: float, limit: float) -> None:
    """While the driver runs: every other child must still be alive and the run within its time limit."""
    for c in others:
        if not c.running():
            raise GraphError(f"{label}{c.name} exited early with status {c.proc.returncode}; see {c.log}")
    if time.monotonic() - t_start > limit:
        raise GraphError(f"{label}driver did not finish within {limit:.0f} s; see {driver.log}")


#: the children's log lines a ``--profile`` timeline shows (the first of each; every other line too,
#: except the driver's intermediate progress lines)
_PROFILE_SKIP = ("progress 2", "progress 3", "progress 4", "progress 5", "progress 6", "progress 7",
                 "progress 8", "progress 9")


def timeline(children: Sequence[Child], marks: Mapping[str, float]) -> list[tuple[float, str, str]]:
    """``(s since the supervisor process started, who, what)`` rows, in time order: the supervisor's
    ``marks`` (name -> monotonic time) and each child's start, its log lines as they arrived (the
    supervisor's clock, so the rows compare) and its exit."""
    rows: list[tuple[float, str, str]] = [(0.0, "supervisor", "process start"),
                                          (T_IMPORTED - T_PROCESS, "supervisor", "furuta_identifier.graph imported")]
    rows += [(t - T_PROCESS, "supervisor", what) for what, t in marks.items()]
    for c in children:
        if c.t_start is not None:
            rows.append((c.t_start - T_PROCESS, c.name, "process started"))
        for i, (t, line) in enumerate(list(c.lines)):
            text = line.split("]: ", 1)[-1]
            if i and text.startswith(_PROFILE_SKIP):
                continue
            rows.append((t - T_PROCESS, c.name, text[:110]))
        if c.t_exit is not None:
            rows.append((c.t_exit - T_PROCESS, c.name, "exited"))
    return sorted(rows, key=lambda r: r[0])


def print_timeline(rows: Sequence[tuple[float, str, str]], file: Any = None) -> None:
    """The ``--profile`` table: time since the supervisor started, the step since the row before, who, what."""
    file = sys.stderr if file is None else file
    print(f"{'t/s':>7} {'+s':>6}  {'who':<10} what", file=file)
    last = 0.0
    for t, who, what in rows:
        print(f"{t:7.3f} {t - last:6.3f}  {who:<10} {what}", file=file)
        last = t
    try:
        load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        load = "?"
    print(f"load average (1/5/15 min) at the end: {load}", file=file, flush=True)


def _say(msg: str) -> None:
    print(f"[furuta-graph] {msg}", file=sys.stderr, flush=True)


def run_experiment(out: Path, *, excite: Mapping[str, Any], sim: Mapping[str, Any] | None = None,
                   mode: str = "lockstep", storage: str = "mcap", predictor: Mapping[str, Any] | None = None,
                   domain_id: int | None = None, label: str = "", timeout: float | None = None,
                   stop_event: threading.Event | None = None, processes: str = "one") -> dict[str, Any]:
    """Run sim + excite + record (+ predictor) once; return a summary. Raises :class:`GraphError`.

    The driver waits for the simulator, the recorder and the predictor (see the module docstring);
    once it is done (real time: the simulator then stops stepping) the recorder closes the bag when
    idle, the others are stopped, and the recorded counts are checked.

    ``processes``: ``one`` (default) runs an open-loop lockstep run without predictor whose voltages
    go in blocks as the three nodes of one process (:mod:`furuta_identifier.graph_host`; the same
    bag); ``per-node``, and every other run, a process per node.
    """
    if processes not in PROCESSES:
        raise GraphError(f"processes must be one of {PROCESSES}, got {processes!r}")
    out = Path(out)
    if out.exists():
        raise GraphError(f"output bag {str(out)!r} already exists: refusing to overwrite it")
    log_dir = out.parent / f"{out.name}.logs"
    g = Graph(log_dir, domain_id)
    lockstep = mode == "lockstep"
    duration = float(excite.get("duration", 30.0))
    t_start = time.monotonic()
    marks: dict[str, float] = {"run_experiment entered": t_start}

    driver_done = threading.Event()

    def on_excite(child: Child, line: str) -> None:
        if "progress" in line or "ERROR" in line:
            _say(f"{label}{line.split(']: ', 1)[-1]}")
        if "]: done: " in line:
            driver_done.set()

    # lockstep, open loop, no predictor: voltages in blocks (/furuta/voltage_block, paced on /clock)
    blocks = (lockstep and predictor is None and excite.get("kind") != "swingup"
              and int(excite.get("block", 1)) > 1)
    rec_params, topics = _recorder_params(out, storage, excite, lockstep, blocks, predictor)
    in_flight = int(excite.get("window", 1)) + int(excite.get("block", 1))
    if processes == "one" and blocks and in_flight > HOST_MAX_IN_FLIGHT:
        _say(f"{label}--window + --block = {in_flight} samples in flight: more than one process's recorder "
             f"queues take ({HOST_MAX_IN_FLIGHT}), so a process per node")
    elif processes == "one" and blocks:
        return _run_one_process(g, out, rec_params, topics, excite=excite, sim=sim, label=label,
                                t_start=t_start, marks=marks, timeout=timeout, stop_event=stop_event)
    rec, simc, ex = _add_nodes(g, rec_params, excite, sim, mode, blocks, predictor, on_excite)
    limit = timeout if timeout is not None else 60.0 + (duration * 3.0 if lockstep else duration * 1.5)
    status, rcs = _drive(g, rec, simc, ex, driver_done, lockstep=lockstep, label=label, t_start=t_start,
                         limit=limit, marks=marks, stop_event=stop_event)
    wall = time.monotonic() - t_start
    if rcs.get("record") not in (0, None):
        raise GraphError(f"{label}recorder exited with status {rcs['record']}; see {rec.log}")
    if not (out / "metadata.yaml").is_file():
        raise GraphError(f"{label}bag {out} was not closed (no metadata.yaml); see {rec.log}")
    counts = _recorded_counts(rec.log)
    published = _published_count(simc.log)
    if status == "ok":
        _check_counts(out, rec, excite, lockstep, topics, counts, published, label)
    marks["counts checked"] = time.monotonic()
    return {"bag": str(out), "wall_s": wall, "status": status, "exit_codes": rcs, "counts": counts,
            "published": published, "timeline": timeline(g.children, marks)}


def _recorder_params(out: Path, storage: str, excite: Mapping[str, Any], lockstep: bool, blocks: bool,
                     predictor: Mapping[str, Any] | None) -> tuple[dict[str, Any], list[str]]:
    """The recorder's parameters, and in lockstep the topics it expects every sample on (else ``[]``).

    The recorder closes the bag itself once nothing has arrived for RECORD_IDLE_S while every
    publisher is still alive, so messages not yet taken are delivered (stopping the simulator or
    letting the driver exit after a fixed drain lost the tail of the bag under load). Lockstep:
    simulation time as log time (wall time says nothing about the samples); real time: receive time."""
    rec_params: dict[str, Any] = {"output": str(out), "storage": storage, "idle_timeout": RECORD_IDLE_S,
                                  "log_time": "stamp" if lockstep else "receive"}
    topics: list[str] = []
    if lockstep:  # the count is known: the recorder closes the bag as soon as it holds every sample
        want = _expected_samples(excite)
        topics = ["/joint_states", "/furuta/applied_voltage"] + ([] if blocks else ["/furuta/voltage"])
        if predictor is not None:
            topics += ["/furuta/prediction", "/furuta/prediction_corrected"]
        del rec_params["output"]
        # the idle timeout is then only the fallback for a run that lost samples; it counts from the
        # first message, and voltage 0 reaches the recorder before the simulator's start gate opens
        # (every /joint_states reader matched: an identifier node still importing under load kept it
        # shut for more than 4 s, and the recorder closed an empty bag): as long as the driver waits
        rec_params.update(outputs=[str(out)], samples_per_bag=[want], topics=topics,
                          idle_timeout=RECORD_IDLE_S + 20.0)
    return rec_params, topics


def _add_nodes(g: Graph, rec_params: Mapping[str, Any], excite: Mapping[str, Any], sim: Mapping[str, Any] | None,
               mode: str, blocks: bool, predictor: Mapping[str, Any] | None,
               on_excite: Any) -> tuple[Child, Child, Child]:
    """Add the recorder, the simulator, the predictor (when asked) and the driver, each a process."""
    lockstep = mode == "lockstep"
    rec = g.add("record", RECORD, rec_params)
    # every reader of /joint_states must be matched before sample 0: the recorder, the driver when it
    # reads the state (lockstep one voltage a message, swing-up) and the predictor (order pairing
    # needs JointState 0)
    js_readers = (1 + int((lockstep and not blocks) or excite.get("kind") == "swingup")
                  + int(predictor is not None))
    simc = g.add("sim", SIM, {**dict(sim or {}), "mode": mode, "wait_for_subscribers": 1,
                              "wait_for_joint_state_subscribers": js_readers, "linger": LINGER_S},
                 lingers=True)
    if predictor is not None:
        # lockstep: a prediction for every sample, however late (the bag is checked for all of them)
        g.add("identifier", IDENT, {"pairing": "order" if lockstep else "latest", "wait_for_subscribers": 1,
                                    **({"on_lag": "hold_order"} if lockstep else {}), **dict(predictor)})
    ex = g.add("excite", EXCITE, {**dict(excite), "lockstep": lockstep, "wait_for_recorder": True,
                                  # the predictor reads /furuta/applied_voltage unless told otherwise
                                  "min_subscribers": 1 if blocks else 2 + int(
                                      predictor is not None and predictor.get("input_topic") == "/furuta/voltage"),
                                  "linger": LINGER_S, **({"block": 1} if lockstep and not blocks else {})},
               on_line=on_excite)
    return rec, simc, ex


def _drive(g: Graph, rec: Child, simc: Child, ex: Child, driver_done: threading.Event, *, lockstep: bool,
           label: str, t_start: float, limit: float, marks: dict[str, float],
           stop_event: threading.Event | None) -> tuple[str, dict[str, Any]]:
    """Start the children, wait for the driver's end and the recorder's close, stop them all:
    (``"ok"`` or ``"interrupted"``, exit codes)."""
    status = "ok"
    try:
        marks["starting the children"] = time.monotonic()
        g.start()
        marks["children started"] = time.monotonic()
        # the driver stays alive after its end (its publisher kept for the readers): "done" is its log line
        while ex.running() and not driver_done.is_set():
            if stop_event is not None and stop_event.is_set():
                status = "interrupted"
                break
            _check_progress(label, (rec, simc), ex, t_start, limit)
            time.sleep(0.05)
        if status == "ok":
            if not driver_done.is_set() and ex.proc.returncode != 0:
                raise GraphError(f"{label}driver failed with status {ex.proc.returncode}; see {ex.log}")
            if not lockstep:
                time.sleep(0.5)  # the final 0 V is applied for a few samples
                simc.signal(signal.SIGINT)  # stop stepping; its publishers stay until the recorder is done
            # wait for the recorder to go idle and close the bag (bounded); the count check verifies
            t_drain = marks["driver done seen"] = time.monotonic()
            while rec.running() and time.monotonic() - t_drain < RECORD_IDLE_S + 60.0:
                if stop_event is not None and stop_event.is_set():
                    status = "interrupted"
                    break
                time.sleep(0.05)
            marks["recorder exit seen"] = time.monotonic()
    finally:
        rcs = g.stop()
        marks["children stopped"] = time.monotonic()
    return status, rcs


def _check_counts(out: Path, rec: Child, excite: Mapping[str, Any], lockstep: bool, topics: Sequence[str],
                  counts: Mapping[str, int], published: int | None, label: str) -> None:
    """Refuse an incomplete bag: lockstep, every sample on every topic; real time, the simulator's own
    count and every voltage (with the final 0 V)."""
    want = _expected_samples(excite)
    if lockstep:
        expected = {t: want for t in topics}
    else:
        expected = {"/joint_states": published, "/furuta/applied_voltage": published,
                    "/furuta/voltage": want + int(bool(excite.get("final_zero", True)))}
    missing = {t: (counts.get(t), n) for t, n in expected.items() if counts.get(t) != n}
    if missing:
        raise GraphError(f"{label}bag {out} is incomplete: " + ", ".join(
            f"{t} {got} recorded, {n} expected" for t, (got, n) in missing.items()) + f"; see {rec.log}")


def _run_one_process(g: Graph, out: Path, rec_params: Mapping[str, Any], topics: Sequence[str], *,
                     excite: Mapping[str, Any], sim: Mapping[str, Any] | None, label: str, t_start: float,
                     marks: dict[str, float], timeout: float | None,
                     stop_event: threading.Event | None) -> dict[str, Any]:
    """:func:`run_experiment` with the three nodes in one process (:mod:`furuta_identifier.graph_host`)."""
    import yaml

    driver_done = threading.Event()

    def on_line(child: Child, line: str) -> None:
        text = line.split("]: ", 1)[-1]
        if "[furuta_excite]" in line and ("progress" in line or "ERROR" in line):
            _say(f"{label}{text}")
        if "[furuta_excite]: done: " in line:
            driver_done.set()

    # the host checks every shared endpoint from both sides before the driver sends: no gate, no settle
    params = {"furuta_record": dict(rec_params),
              "furuta_sim": {**dict(sim or {}), "mode": "lockstep"},
              "furuta_excite": {**dict(excite), "lockstep": True, "wait_for_recorder": True,
                                "min_subscribers": 1, "settle": 0.0}}
    g.log_dir.mkdir(parents=True, exist_ok=True)
    pfile = g.log_dir / "params.yaml"
    pfile.write_text(yaml.safe_dump({n: {"ros__parameters": p} for n, p in params.items()}, sort_keys=False))
    host = g.add("graph", HOST, {"outputs": list(rec_params["outputs"])}, on_line=on_line,
                 argv=["--ros-args", "--params-file", str(pfile)])
    duration = float(excite.get("duration", 30.0))
    limit = timeout if timeout is not None else 60.0 + duration * 3.0
    status = "ok"
    try:
        marks["starting the children"] = time.monotonic()
        g.start()
        marks["children started"] = time.monotonic()
        while host.running():
            if stop_event is not None and stop_event.is_set():
                status = "interrupted"
                host.signal(signal.SIGINT)  # the driver stops, the recorder takes what was stepped
                break
            _check_progress(label, (), host, t_start, limit)
            try:
                host.proc.wait(timeout=0.05)  # returns as soon as it exits
            except subprocess.TimeoutExpired:
                pass
        marks["graph exit seen"] = time.monotonic()
    finally:
        rcs = g.stop()
        marks["children stopped"] = time.monotonic()
    wall = time.monotonic() - t_start
    rc = rcs.get("graph")
    if status == "ok" and rc != 0:
        raise GraphError(f"{label}graph exited with status {rc}; see {host.log}")
    if not (out / "metadata.yaml").is_file():
        raise GraphError(f"{label}bag {out} was not closed (no metadata.yaml); see {host.log}")
    counts = _recorded_counts(host.log)
    if status == "ok":
        want = int(rec_params["samples_per_bag"][0])
        missing = {t: counts.get(t) for t in topics if counts.get(t) != want}
        if missing:
            raise GraphError(f"{label}bag {out} is incomplete: " + ", ".join(
                f"{t} {got} recorded, {want} expected" for t, got in missing.items()) + f"; see {host.log}")
        if not driver_done.is_set():
            raise GraphError(f"{label}the driver did not say it was done; see {host.log}")
    marks["counts checked"] = time.monotonic()
    return {"bag": str(out), "wall_s": wall, "status": status, "exit_codes": rcs, "counts": counts,
            "published": _published_count(host.log), "timeline": timeline(g.children, marks)}


def _recorded_counts(log: Path) -> dict[str, int]:
    """Per-topic counts from the recorder's closing line (``closed bag ...: /t=N, ...``)."""
    try:
        lines = [ln for ln in log.read_text().splitlines() if "closed bag" in ln]
    except OSError:
        return {}
    return _recorded_counts_line(lines[-1]) if lines else {}


def _recorded_counts_line(line: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for part in line.split(": ", 2)[-1].split(" (")[0].split(", "):
        if "=" in part:
            t, n = part.rsplit("=", 1)
            try:
                out[t.strip()] = int(n)
            except ValueError:
                pass
    return out


def _closed_bags(log: Path) -> dict[str, dict[str, int]]:
    """Per-bag, per-topic counts from a recorder's ``closed bag PATH: /t=N, ...`` lines (the last per bag)."""
    try:
        lines = [ln for ln in log.read_text().splitlines() if "closed bag " in ln]
    except OSError:
        return {}
    out: dict[str, dict[str, int]] = {}
    for ln in lines:
        path = ln.split("closed bag ", 1)[1].split(": ", 1)[0]
        out[path] = _recorded_counts_line(ln)
    return out


def run_sequences(outs: Sequence[Path], signal_files: Any, *, sim: Mapping[str, Any] | None = None,
                  storage: str = "mcap", block: int = 500, window: int = 2000, domain_id: int | None = None,
                  label: str = "", stop_event: threading.Event | None = None,
                  timeout: float | None = None, lengths: Sequence[int] | None = None) -> dict[str, Any]:
    """Record several open-loop experiments through one graph, started once: bag ``outs[i]`` holds the
    voltages of ``signal_files[i]`` (a .npy) replayed in lockstep. Raises :class:`GraphError`.

    The driver sends each experiment in blocks of ``block`` voltages (``/furuta/voltage_block``; 1:
    one ``/furuta/voltage`` a sample, k+1 after JointState k when ``window`` is 1), at most ``window``
    ahead of the simulator, and resets the simulator (``~/reset``) between experiments once it has
    stepped the last one's every voltage; the recorder starts a new bag per experiment (by count:
    ``samples_per_bag``) and stops by itself after the last. Each bag then holds one JointState and
    one applied voltage per sample, from simulation time 0, as a graph started for it alone would.

    ``signal_files`` may be a function returning the files (None: stop) with ``lengths`` given: the
    recorder and the simulator then start while it runs (the design of the experiments overlaps
    their start-up), and the driver once it has returned.
    """
    import numpy as np

    from furuta_sim_node import qos

    outs = [Path(o) for o in outs]
    for o in outs:
        if o.exists():
            raise GraphError(f"output bag {str(o)!r} already exists: refusing to overwrite it")
    later = callable(signal_files)
    if lengths is None:
        lengths = [int(np.load(f, mmap_mode="r").size) for f in signal_files]
    lengths = [int(n) for n in lengths]
    log_dir = outs[0].parent / (f"{outs[0].name}.logs" if len(outs) == 1 else f"{outs[0].name}-{outs[-1].name}.logs")
    g = Graph(log_dir, domain_id)
    block = max(1, int(block))
    topics = [qos.JOINT_STATES, qos.APPLIED_VOLTAGE] + ([qos.VOLTAGE] if block == 1 else [])
    driver_done = threading.Event()
    t_start = time.monotonic()
    names = [o.name for o in outs]

    first: dict[str, Any] = {}  # CPU s of each child at the driver's first progress line (for profiles)

    def on_excite(child: Child, line: str) -> None:
        text = line.split("]: ", 1)[-1]
        if text.startswith("progress ") and not first:
            first.update({c.name: c.cpu_seconds() for c in g.children},
                         steps=int(text.split("(", 1)[1].split("/")[0]))
        if "ERROR" in line:
            _say(f"{label}{text}")
        elif text.startswith("experiment "):
            i = int(text.split()[1].split("/")[0]) - 1
            _say(f"{label}{names[i]} streamed: {text.split(': ', 1)[-1]}")
        if "]: done: " in line:
            driver_done.set()

    rec, simc, excite = _sequence_nodes(g, outs, lengths, topics, storage, sim, block, window)
    ex = None
    if not later:
        ex = g.add("excite", EXCITE, {"signal_files": [str(f) for f in signal_files], **excite}, on_line=on_excite)
    total_s = sum(lengths) / float((sim or {}).get("rate_hz", 500.0))
    limit = timeout if timeout is not None else 90.0 + 3.0 * total_s
    status, rcs, cpu, t_recorded = _stream_sequences(
        g, rec, simc, ex, excite, signal_files if later else None, lengths, on_excite, driver_done,
        label=label, t_start=t_start, limit=limit, stop_event=stop_event)
    wall = time.monotonic() - t_start
    if rcs.get("record") not in (0, None):
        raise GraphError(f"{label}recorder exited with status {rcs['record']}; see {rec.log}")
    results = _sequence_bags(outs, lengths, topics, _closed_bags(rec.log), status, rec, label)
    return {"bags": results, "wall_s": wall, "status": status, "exit_codes": rcs,
            "published": _published_count(simc.log), "log_dir": str(log_dir),
            "recorded_s": (t_recorded or time.monotonic()) - t_start, "cpu_s": cpu,
            "cpu_at_first_progress": first}


def _sequence_nodes(g: Graph, outs: Sequence[Path], lengths: Sequence[int], topics: Sequence[str], storage: str,
                    sim: Mapping[str, Any] | None, block: int,
                    window: int) -> tuple[Child, Child, dict[str, Any]]:
    """Add the recorder (a bag per experiment, by count) and the lockstep simulator; return them and
    the driver's parameters (without its signal files)."""
    rec = g.add("record", RECORD, {"outputs": [str(o) for o in outs], "samples_per_bag": list(lengths),
                                   "topics": list(topics), "storage": storage, "idle_timeout": RECORD_IDLE_S,
                                   "log_time": "stamp"})  # lockstep: simulation time as log time
    # blocks: the driver paces on /clock, so the recorder is the one /joint_states reader
    simc = g.add("sim", SIM, {**dict(sim or {}), "mode": "lockstep", "wait_for_subscribers": 1,
                              "wait_for_joint_state_subscribers": 1 + int(block == 1), "linger": LINGER_S},
                 lingers=True)
    excite = {"kind": "sequence", "lockstep": True, "block": block, "window": max(1, int(window)),
              "wait_for_recorder": True, "min_subscribers": 1 if block > 1 else 2, "step_timeout": 30.0,
              "linger": LINGER_S}
    return rec, simc, excite


def _stream_sequences(g: Graph, rec: Child, simc: Child, ex: Child | None, excite: Mapping[str, Any],
                      signal_files: Any, lengths: Sequence[int], on_excite: Any, driver_done: threading.Event, *,
                      label: str, t_start: float, limit: float, stop_event: threading.Event | None
                      ) -> tuple[str, dict[str, Any], dict[str, float | None], float | None]:
    """Start the graph (the driver once ``signal_files()`` returns, when it is a function), stream
    until the driver is done and the recorder has closed every bag, stop the children: (status, exit
    codes, CPU s of each child at the end of the stream, when the recording ended)."""
    import numpy as np

    status = "ok"
    cpu: dict[str, float | None] = {}  # CPU s of each child at the end of the stream (Linux)
    t_recorded = None
    try:
        g.start()
        if signal_files is not None:  # the recorder and the simulator are starting; the driver needs the signals
            files = signal_files()
            if files is None:
                raise GraphError(f"{label}stopped before the driver started")
            got = [int(np.load(f, mmap_mode="r").size) for f in files]
            if got != list(lengths):
                raise GraphError(f"{label}signals of {got} samples, the recorder expects {list(lengths)}")
            ex = g.add("excite", EXCITE, {"signal_files": [str(f) for f in files], **excite}, on_line=on_excite)
            ex.start(g.env)
        assert ex is not None
        while ex.running() and not driver_done.is_set():
            if stop_event is not None and stop_event.is_set():
                # Ctrl-C: no more voltages, the simulator ends the block it is in and keeps its
                # publishers; the recorder, far behind by then (keep-all queues), takes every sample
                # published and closes by itself below, so each bag holds whole samples (a second
                # Ctrl-C stops everything at once: graph_guard.finish_interrupted)
                status = "interrupted"
                ex.signal(signal.SIGINT)
                simc.signal(signal.SIGINT)
                break
            _check_progress(label, (rec, simc), ex, t_start, limit)
            time.sleep(0.05)
        if status == "ok" and not driver_done.is_set():
            raise GraphError(f"{label}driver failed with status {ex.proc.returncode}; see {ex.log}")
        # the recorder closes each bag once full and stops after the last (or after RECORD_IDLE_S
        # without a message, when something is missing: the count check then says what)
        t_drain = time.monotonic()
        cpu = {c.name: c.cpu_seconds() for c in (simc, ex)}
        while rec.running() and time.monotonic() - t_drain < RECORD_IDLE_S + 60.0:
            cpu["record"] = rec.cpu_seconds() or cpu.get("record")
            time.sleep(0.05)
        t_recorded = time.monotonic()
        if not rec.running():  # every bag closed: nothing more is needed from the others
            ex.signal(signal.SIGINT)
            simc.signal(signal.SIGINT)
    finally:
        rcs = g.stop()
    return status, rcs, cpu, t_recorded


def _sequence_bags(outs: Sequence[Path], lengths: Sequence[int], topics: Sequence[str],
                   closed: Mapping[str, Mapping[str, int]], status: str, rec: Child,
                   label: str) -> list[dict[str, Any]]:
    """Each recorded bag with its counts, checked complete; after an interruption the bags never begun
    are removed and the unclosed ones skipped."""
    results = []
    for o, n in zip(outs, lengths):
        if not (o / "metadata.yaml").is_file():
            if status != "ok":
                continue
            raise GraphError(f"{label}bag {o} was not closed (no metadata.yaml); see {rec.log}")
        counts = closed.get(str(o), {})
        if status != "ok" and counts and not any(counts.values()):
            import shutil

            shutil.rmtree(o, ignore_errors=True)  # interrupted before this experiment began: no bag
            continue
        if status == "ok":
            missing = {t: counts.get(t) for t in topics if counts.get(t) != n}
            if missing:
                raise GraphError(f"{label}bag {o} is incomplete: " + ", ".join(
                    f"{t} {got} recorded, {n} expected" for t, got in missing.items()) + f"; see {rec.log}")
        results.append({"bag": str(o), "counts": counts, "samples": n})
    return results


def _published_count(log: Path) -> int | None:
    """Samples the simulator published, from its closing line (``furuta_sim: N samples published``)."""
    try:
        lines = [ln for ln in log.read_text().splitlines() if "samples published" in ln]
    except OSError:
        return None
    try:
        return int(lines[-1].split("furuta_sim: ", 1)[1].split()[0]) if lines else None
    except (IndexError, ValueError):
        return None


def _expected_samples(excite: Mapping[str, Any]) -> int:
    if excite.get("kind") == "sequence":
        import numpy as np

        f = str(excite["signal_file"])
        return int(np.load(f).size if f.endswith(".npy") else np.loadtxt(f, ndmin=1).size)
    return _n_samples(float(excite.get("duration", 30.0)), float(excite.get("rate_hz", 500.0)))


def _n_samples(duration: float, rate_hz: float) -> int:
    """Samples in ``duration`` s, as ``furuta_model.excitation.n_samples`` counts them, without
    importing it (scipy.signal: seconds before the first node starts on a loaded machine). The
    recorder is given this count and the bag is checked against what the driver sent."""
    return max(1, int(round(duration * rate_hz)))


def _install_sigterm(stop: threading.Event) -> None:
    def handler(signum: int, frame: Any) -> None:
        stop.set()
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def parse_params(text: str) -> dict[str, float]:
    """``--params``: a YAML/JSON file, six comma-separated numbers ``alpha,a,b,gl,d,k`` (as
    ``furuta-generate``), or ``name=value`` pairs separated by commas; checked to be physical."""
    from furuta_model import FurutaParams, InvalidInputError
    from furuta_model.params import PARAM_NAMES

    if Path(text).expanduser().is_file():
        d = load_params_file(Path(text).expanduser())
    else:
        parts = [x.strip() for x in text.split(",") if x.strip()]
        try:
            if all("=" in x for x in parts):
                kv = dict(x.split("=", 1) for x in parts)
                d = {k.strip(): float(v) for k, v in kv.items()}
            else:
                vals = [float(x) for x in parts]
                if len(vals) != 6:
                    raise ValueError
                d = dict(zip(PARAM_NAMES, vals))
        except ValueError:
            raise GraphError(f"--params must be a parameter file, 6 comma-separated numbers "
                             f"{','.join(PARAM_NAMES)} or name=value pairs, got {text!r}") from None
        if set(d) != set(PARAM_NAMES):
            raise GraphError(f"--params must give exactly {list(PARAM_NAMES)}, got {sorted(d)}")
    try:
        FurutaParams(**d).validate()
    except InvalidInputError as e:
        raise GraphError(f"--params: {e}") from None
    return d


def _sim_file_params(args: argparse.Namespace) -> dict[str, Any]:
    """The simulator's parameter file (``--sim-params``, default its ``config/sim.yaml``): the values
    that differ from the simulator's defaults (so the node is given only what the file changes; the
    run sets ``mode`` itself)."""
    from dataclasses import fields

    from furuta_model import InvalidInputError
    from furuta_sim_node.engine import SimConfig, params_file, read_params_file

    path = getattr(args, "sim_params", None) or params_file()
    try:
        d = read_params_file(path)
    except InvalidInputError as e:
        raise GraphError(f"--sim-params: {e}") from None
    base = SimConfig()
    return {f.name: d[f.name] for f in fields(SimConfig) if f.name in d and f.name != "mode"
            and d[f.name] != getattr(base, f.name)}


def _model(args: argparse.Namespace) -> dict[str, Any]:
    """The simulator's parameters: its parameter file's, then --params, --memory, --noise, --sim."""
    from furuta_model.params import memory_label, parse_memory

    sim = _sim_file_params(args)
    text = args.params or getattr(args, "params_json", None)
    sim.update(parse_params(text) if text else {})
    if getattr(args, "memory", None) is not None:
        try:
            sim["memory"] = memory_label(parse_memory(args.memory))
        except ValueError as e:
            raise GraphError(f"--memory: {e}") from None
    if getattr(args, "noise", None):
        sim["noise_std"] = float(args.noise)
    sim.update(_kv(getattr(args, "sim", None), "--sim"))
    return sim


def cmd_run(args: argparse.Namespace, stop: threading.Event) -> int:
    excite = {"kind": args.kind, "amplitude": args.amplitude, "duration": args.duration, "seed": args.seed}
    excite.update(_kv(args.excite, "--excite"))
    predictor = None
    if args.predictor:
        predictor = dict(_model(args)) if args.params else {}
        predictor = {k: v for k, v in predictor.items() if k in ("alpha", "a", "b", "gl", "d", "k")}
    if args.mode == "lockstep" and args.kind != "swingup" and not args.predictor:
        excite.setdefault("block", args.block)
        excite.setdefault("window", args.window)
    res = run_experiment(Path(args.out), excite=excite, sim=_model(args), mode=args.mode, storage=args.storage,
                         predictor=predictor, domain_id=args.domain_id, stop_event=stop, processes=args.processes)
    _say(f"bag {res['bag']} closed after {res['wall_s']:.1f} s wall ({res['status']})")
    if args.profile:
        print_timeline(res["timeline"] + [(time.monotonic() - T_PROCESS, "supervisor", "cmd_run returns")])
    return 0 if res["status"] == "ok" else 130


def _paper_runs(args: argparse.Namespace, sim: Mapping[str, Any], sig_dir: Path) -> list[dict[str, Any]]:
    """The 8 runs: name, role, kind and the driver's parameters."""
    runs: list[dict[str, Any]] = []
    if args.design == "generate":
        from furuta_model import PAPER_PARAMS, FurutaParams
        from furuta_model.generate import PAPER_PLAN, generate_paper_experiments
        from furuta_model.params import DEFAULT_MEMORY, PARAM_NAMES, parse_memory

        p = FurutaParams(**{n: float(sim.get(n, getattr(PAPER_PARAMS, n))) for n in PARAM_NAMES})
        mem = parse_memory(sim.get("memory", DEFAULT_MEMORY))
        if sim.get("model"):  # the simulator's model file: the plan is designed on it
            from furuta_model.io.results import load_model

            m = load_model(str(sim["model"]))
            if m.structure != "paper":
                raise GraphError(f"--design generate plans the paper's experiments on the paper's model; "
                                 f"{sim['model']} is the {m.structure} structure: use furuta-graph run, or "
                                 f"--design live")
            p, mem = m.paper_params(), m.memory
        exps = generate_paper_experiments(p, duration=args.duration, memory=mem, encoder_counts=0,
                                          seed=args.seed)
        sig_dir.mkdir(parents=True, exist_ok=True)
        import numpy as np

        for plan, e in zip(PAPER_PLAN, exps):
            f = sig_dir / f"{e.name}.npy"
            np.save(f, e.u)
            runs.append({"name": e.name, "role": plan.role, "kind": plan.kind,
                         "excite": {"kind": "sequence", "signal_file": str(f), "window": args.window,
                                    "block": args.block}})
    else:
        for i, d in enumerate(LIVE_DESIGN):
            design = dict(d, duration=args.duration, seed=args.seed * 100 + i + 1)
            if design["kind"] == "swingup" and "gl" in sim:
                design["model_gl"] = sim["gl"]
            runs.append({"name": f"exp{i + 1}", "role": "train" if i < 5 else "test", "kind": d["kind"],
                         "excite": design})
    return runs


def cmd_paper(args: argparse.Namespace, stop: threading.Event) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    existing = [f"exp{i}" for i in range(1, 9) if (out / f"exp{i}").exists()]
    if existing:
        raise GraphError(f"{out} already holds {existing}: refusing to overwrite; choose a new --out")
    sim = _model(args)
    sim.setdefault("encoder_counts", args.encoder_counts)
    t0 = time.monotonic()
    # generate: the graphs start while the experiments are designed (names, roles and lengths are
    # known before); the drivers start once the signals are written
    overlap = args.design == "generate"
    n_each = 0
    if overlap:
        # not even furuta_model.generate is imported before the graphs start (scipy.signal: seconds);
        # names and lengths as the plan and furuta_model.excitation.n_samples give them, which the
        # design is checked against
        runs = [{"name": f"exp{i + 1}"} for i in range(8)]
        n_each = _n_samples(args.duration, float(sim.get("rate_hz", 500.0)))
    else:
        runs = _paper_runs(args, sim, out / "signals")
    t_design = time.monotonic() - t0
    # default: a base derived from the pid, so two supervisors on one machine do not share domains
    base_domain = args.domain_id if args.domain_id is not None else os.getpid() % 97
    jobs = _PaperJobs(args, out, sim, runs, n_each, base_domain, stop)
    threads, finished = jobs.start(max(1, int(args.jobs)))
    try:
        if overlap:
            try:
                for r, d in zip(runs, _paper_runs(args, sim, out / "signals"), strict=True):
                    if d["name"] != r["name"]:
                        raise GraphError(f"the plan's experiment {d['name']} where {r['name']} was started")
                    r.update(d)
                t_design = time.monotonic() - t0
            except BaseException:
                stop.set()  # the graphs stop without a driver
                raise
            finally:
                jobs.designed.set()
        while not all(f.is_set() for f in finished):
            time.sleep(0.1)
    except KeyboardInterrupt:
        stop.set()
        while not all(f.is_set() for f in finished):
            time.sleep(0.1)
        return 130
    if jobs.errors:
        raise GraphError("; ".join(jobs.errors))
    if stop.is_set():
        return 130
    manifest = {"design": args.design, "runs": [{k: v for k, v in r.items()} for r in runs], "sim": sim,
                "seed": args.seed, "duration": args.duration, "design_s": round(t_design, 2),
                "wall_s": round(time.monotonic() - t0, 2),
                "train": [str(out / r["name"]) for r in runs if r["role"] == "train"],
                "test": [str(out / r["name"]) for r in runs if r["role"] == "test"]}
    (out / "graph_manifest.json").write_text(json.dumps(manifest, indent=2))
    _say(f"{len(runs)} experiments in {out} after {manifest['wall_s']:.1f} s wall "
         f"(train: exp1-exp5, test: exp6-exp8)")
    return 0


class _PaperJobs:
    """The runs of ``furuta-graph paper`` shared among ``--jobs`` threads: ``generate`` streams each
    thread's contiguous share through one graph once ``designed`` is set; ``live`` runs one graph per
    experiment. Each run is retried once on a fresh domain; the first error stops the others."""

    def __init__(self, args: argparse.Namespace, out: Path, sim: dict[str, Any], runs: list[dict[str, Any]],
                 n_each: int, base_domain: int, stop: threading.Event) -> None:
        self.args, self.out, self.sim, self.runs, self.n_each = args, out, sim, runs, n_each
        self.base_domain, self.stop = base_domain, stop
        self.designed = threading.Event()
        self.results: list[dict[str, Any] | None] = [None] * len(runs)
        self.errors: list[str] = []

    def one(self, i: int) -> dict[str, Any]:
        """Run ``i`` through a graph of its own."""
        args, out, r, stop = self.args, self.out, self.runs[i], self.stop
        dom = (self.base_domain + i) % 100 + 1  # a fresh domain per run: no stale graph state from the last
        try:
            return run_experiment(out / r["name"], excite=r["excite"], sim=self.sim, mode="lockstep",
                                  storage=args.storage, domain_id=dom, label=f"{r['name']}: ", stop_event=stop)
        except GraphError as e:
            if stop.is_set():
                raise
            # one retry on a fresh domain (a foreign node on the domain, a discovery hiccup)
            _say(f"{e}; retrying once")
            import shutil

            shutil.rmtree(out / r["name"], ignore_errors=True)
            return run_experiment(out / r["name"], excite=r["excite"], sim=self.sim, mode="lockstep",
                                  storage=args.storage, domain_id=(dom + 50) % 100 + 1, label=f"{r['name']}: ",
                                  stop_event=stop)

    def shared(self, idx: Sequence[int], attempt: int = 0) -> dict[str, Any]:
        """Open-loop runs idx through one graph started once (blocks, ~/reset, a bag per experiment)."""
        args, out, runs, stop = self.args, self.out, self.runs, self.stop
        dom = (self.base_domain + idx[0] + 50 * attempt) % 100 + 1
        names = "+".join(runs[i]["name"] for i in idx)

        def files() -> list[Path] | None:
            while not self.designed.wait(0.1):
                if stop.is_set():
                    return None
            if stop.is_set() or any("excite" not in runs[i] for i in idx):
                return None
            return [Path(runs[i]["excite"]["signal_file"]) for i in idx]
        try:
            return run_sequences([out / runs[i]["name"] for i in idx], files, lengths=[self.n_each] * len(idx),
                                 sim=self.sim, storage=args.storage, block=args.block, window=args.window,
                                 domain_id=dom, label=f"{names}: ", stop_event=stop)
        except GraphError as e:
            if stop.is_set() or attempt:
                raise
            _say(f"{e}; retrying once")
            import shutil

            for i in idx:
                shutil.rmtree(out / runs[i]["name"], ignore_errors=True)
            return self.shared(idx, attempt + 1)

    def worker(self, idx: Sequence[int]) -> None:
        """Run one thread's share, recording results and the first error."""
        runs, stop = self.runs, self.stop
        if self.args.design == "generate":  # open loop: one graph for this share of the runs
            if not idx or stop.is_set():
                return
            try:
                res = self.shared(idx)
            except GraphError as e:
                self.errors.append(str(e))
                stop.set()
                return
            if res["status"] != "ok":
                return
            for i in idx:
                self.results[i] = {"wall_s": res["wall_s"]}
            _say(f"{', '.join(runs[i]['name'] for i in idx)} done in {res['wall_s']:.1f} s (one graph; "
                 f"logs in {res['log_dir']})")
            return
        for i in idx:
            if stop.is_set():
                return
            try:
                self.results[i] = self.one(i)
                _say(f"{runs[i]['name']}/{len(runs)} ({runs[i]['role']}, {runs[i]['kind']}) done in "
                     f"{self.results[i]['wall_s']:.1f} s")  # type: ignore[index]
            except GraphError as e:
                self.errors.append(str(e))
                stop.set()

    def start(self, jobs: int) -> tuple[list[threading.Thread], list[threading.Event]]:
        """Start a thread per share; each sets its event when done."""
        n = len(self.runs)
        if self.args.design == "generate":  # contiguous shares: exp1-4 and exp5-8 with two jobs
            shares = [list(range(n))[j * n // jobs:(j + 1) * n // jobs] for j in range(jobs)]
        else:
            shares = [list(range(j, n, jobs)) for j in range(jobs)]
        # each worker says it is done through an event: Thread.join interrupted by Ctrl-C can mark a
        # running thread as stopped (CPython 3.11), and the supervisor then exited before its graph was
        # stopped (the children were left to the parent-death signal, their last log lines lost)
        finished = [threading.Event() for _ in shares]

        def run_share(j: int) -> None:
            try:
                self.worker(shares[j])
            finally:
                finished[j].set()

        threads = [threading.Thread(target=run_share, args=(j,)) for j in range(len(shares))]
        for t in threads:
            t.start()
        return threads, finished


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="furuta-graph", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, help="bag directory (run) or output directory (paper)")
    common.add_argument("--params", help="the model: a YAML/JSON file (flat, params:, ros__parameters or a "
                        "result.json), 6 comma-separated numbers alpha,a,b,gl,d,k, or name=value pairs")
    common.add_argument("--params-json", help="same as --params with a JSON file (as furuta-generate)")
    common.add_argument("--memory", default=None, help="GL memory of the simulator, samples, or 'full' (or 0) "
                        "(default: its parameter file's, else furuta_model.params.DEFAULT_MEMORY, 50)")
    common.add_argument("--sim-params", default=None, metavar="FILE",
                        help="the simulator's parameter file (/**: ros__parameters:, default its "
                             "config/sim.yaml); the options above and --sim override it")
    common.add_argument("--noise", type=float, default=0.0, help="simulator angle noise std, rad")
    common.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    common.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID for the children")
    common.add_argument("--duration", type=float, default=30.0, help="experiment length, s")
    common.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("run", parents=[common], help="one experiment: sim + excite + record (+ predictor)")
    r.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    r.add_argument("--kind", default="multisine", choices=("multisine", "chirp", "prbs", "step", "swingup"))
    r.add_argument("--amplitude", type=float, default=0.5, help="V")
    r.add_argument("--predictor", action="store_true", help="also run the identifier node's predictor")
    r.add_argument("--block", type=int, default=500,
                   help="lockstep, open loop, no predictor: voltages a message on /furuta/voltage_block "
                        "(1: one a message on /furuta/voltage, k+1 after JointState k)")
    r.add_argument("--window", type=int, default=2000, help="with --block > 1: voltages in flight ahead "
                   "of the simulator")
    r.add_argument("--processes", default="one", choices=PROCESSES,
                   help="lockstep, open loop, no predictor, --block > 1: 'one' (default) runs simulator, driver "
                        "and recorder as nodes of one process (furuta_identifier.graph_host: no discovery "
                        "across processes, no fixed waits; the same bag), 'per-node' a process each (every "
                        "other run is per node)")
    r.add_argument("--profile", action="store_true",
                   help="print a timeline of the run on stderr: the supervisor's steps and every child's "
                        "start, log lines and exit, in s since the supervisor process started")
    r.add_argument("--sim", nargs="*", help="extra simulator parameters name=value")
    r.add_argument("--excite", nargs="*", help="extra driver parameters name=value")
    p = sub.add_parser("paper", parents=[common], help="the 8 experiments DIR/exp1..exp8 in lockstep")
    p.add_argument("--jobs", type=int, default=2,
                   help="graphs run in parallel, each on its own ROS domain (default 2); with --design "
                        "generate each records its share of the experiments, started once")
    p.add_argument("--design", default="generate", choices=("generate", "live"),
                   help="generate: furuta_model.generate's plan (its voltages replayed through the graph; "
                        "default); live: LIVE_DESIGN, swing-ups closed through the graph")
    p.add_argument("--window", type=int, default=2000,
                   help="open-loop runs: voltages in flight ahead of the simulator (1 with --block 1: "
                        "strict k+1 after JointState k)")
    p.add_argument("--block", type=int, default=500,
                   help="open-loop runs (--design generate): voltages a message on /furuta/voltage_block "
                        "(1: one a message on /furuta/voltage, paced on every JointState)")
    p.add_argument("--encoder-counts", type=int, default=2048,
                   help="simulator encoder quantisation, counts/rev (0: none; default 2048 as the generator)")
    from .replay import add_replay_parser  # a recorded run into the identifier node (furuta_identifier.replay)

    add_replay_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Console entry ``furuta-graph``."""
    args = build_parser().parse_args(argv)
    if args.command == "replay":
        from .replay import main_replay

        return main_replay(args)
    stop = threading.Event()
    # Ctrl-C must stop the graph even when SIGINT came in ignored: a shell without job control starts
    # background commands with SIGINT ignored, and Python then keeps it ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _install_sigterm(stop)
    try:
        graph_guard.check_args(args)  # before anything starts; then --out is claimed atomically
        with graph_guard.claim_out(Path(args.out), exist_ok=args.command == "paper"):
            return cmd_run(args, stop) if args.command == "run" else cmd_paper(args, stop)
    except KeyboardInterrupt:
        # the children are stopped by now; a further Ctrl-C while this reports would kill the
        # supervisor by the signal (exit -2) instead of 130, as a triple Ctrl-C did 1 run in 3
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        stop.set()
        _say(graph_guard.finish_interrupted())  # says which children or bags are not done, if any
        return 130
    except GraphError as e:
        _say(graph_guard.explain_failure(str(e), Path(args.out) if args.command == "run" else None))
        return 1


if __name__ == "__main__":
    sys.exit(main())
