"""The lockstep open-loop graph in one process: simulator, driver and recorder as three nodes of one
executor (``furuta-graph run``'s default for an open-loop lockstep run, ``--processes one``).

    python -m furuta_identifier.graph_host --ros-args --params-file FILE

``FILE`` is a ROS parameter file with a section per node (``furuta_sim``, ``furuta_excite``,
``furuta_record``); every node refuses a parameter it does not declare, as it does alone. The nodes are
the same classes as the processes of the per-node graph (:class:`~furuta_sim_node.sim_node.SimNode`,
:class:`~furuta_sim_node.excite_node.ExciteNode`, :class:`~furuta_identifier.recorder.RecorderNode`), on
one ROS context and one DDS participant, so their topics go through the middleware's intra-process
delivery and are visible to ``ros2 topic`` on the domain like any others; the recorder still writes the
CDR bytes the middleware delivered (``raw=True``), and the bag is the same bit for bit.

Why (measured, ``furuta-graph run --profile``): three processes each imported rclpy, numpy and numba
and waited for discovery across processes, then each fixed wait for the other side to match (the
driver's 0.5 s ``settle``, the simulator's 0.2 s gate) ran one after the other, and at the end each
child had to be told to stop and waited on. Here:

* **matching on both sides, no fixed waits**: every publisher and subscription the three nodes share
  is checked from both ends (``Publisher.get_subscription_count`` and
  ``Subscription.get_publisher_count``; in one process both are observable; discovery runs in the
  middleware's threads, so this is polled before anything is spun) and only then are the nodes
  spun, so the driver's first block cannot meet a reader that has not matched yet; the simulator's
  start gate and the driver's ``settle`` are therefore not needed (the simulator keeps its default,
  no gate; the supervisor sets ``settle`` to 0);
* **the compiled model is loaded while discovery runs** (one block of 0 V through a throwaway
  engine of the same configuration, so numba's cache load, 0.6-2 s with its import of
  scipy.linalg, is not on the stream);
* **no back-pressure deadlock**: the single thread takes turns between the nodes' callbacks; the
  simulator's block of ``block`` samples goes into the recorder's keep-all queues (Fast DDS holds 5000
  a reader), and at most ``window`` + ``block`` samples are ever waiting there (the driver keeps
  ``window`` in flight), which the supervisor keeps below 5000;
* **the end**: the loop stops as soon as every bag holds its samples (``SplitSink.complete``) and
  the driver has seen its last block stepped, the bags are closed at once and the process exits
  without the interpreter's teardown (``os._exit`` after the nodes, the executor and the context are
  shut down and the output flushed: the teardown took 0.6 s); no publisher goes away before the
  recorder took everything, because the recorder is in the same loop.

The loop is ``spin_once`` with a 10 ms timer deciding the end: the EventsExecutor's
``spin_until_future_complete`` hung in 1 run of 3 here with no callback running, and a timer created
on a node the EventsExecutor already spun did not fire here. ``kill -USR1 PID`` prints every thread's
Python stack (``faulthandler``).

Stopping: SIGINT/SIGTERM stop the driver (no more blocks) and the simulator (it has ended the block it
was in: a block is stepped in one callback); what the recorder has not taken yet is then taken (until
0.2 s pass without a message, 2 s at most; further signals do not cut this short, the queue is
bounded by the window) and the bags are closed, each holding whole samples. The log lines the
supervisor reads are the nodes' own (``furuta_record: closed bag ...``, ``furuta_sim: N samples
published``, the driver's ``done: ...``). Exit status: 0 when every bag is complete, 130 after a
signal, 1 when the driver failed, 2 on invalid parameters (the failing node's reason on stderr, no bag
created: the recorder is built last).
"""
from __future__ import annotations

import os
import sys
import time
from typing import Any, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.task import Future

from furuta_sim_node import param_check, qos

#: topics the nodes of this process share (publisher in one node, subscription in another)
SHARED_TOPICS = (qos.VOLTAGE_BLOCK, qos.VOLTAGE, qos.JOINT_STATES, qos.APPLIED_VOLTAGE, qos.CLOCK)
#: s to wait for the nodes' endpoints to match (both sides) before giving up
MATCH_TIMEOUT_S = 20.0
#: after a stop signal: take what arrives until this long passes without a message (bounded by DRAIN_MAX_S)
DRAIN_QUIET_S = 0.2
DRAIN_MAX_S = 2.0


def unmatched(nodes: Sequence[Any], topics: Sequence[str] = SHARED_TOPICS) -> list[str]:
    """The shared endpoints not yet matched from both sides (empty: all are), as readable strings.

    A topic counts when one of ``nodes`` publishes it and another subscribes: every such publisher
    must have at least the number of those subscriptions matched, and every such subscription the
    number of those publishers (public rclpy API: ``get_subscription_count``/``get_publisher_count``).
    """
    pubs = {t: [(n, p) for n in nodes for p in n.publishers if p.topic_name == t] for t in topics}
    subs = {t: [(n, s) for n in nodes for s in n.subscriptions if s.topic_name == t] for t in topics}
    missing = []
    for t in topics:
        if not pubs[t] or not subs[t]:
            continue
        for n, p in pubs[t]:
            if p.get_subscription_count() < len(subs[t]):
                missing.append(f"{n.get_name()}'s publisher on {t}: {p.get_subscription_count()}/{len(subs[t])} "
                               f"subscriptions matched")
        for n, s in subs[t]:
            if s.get_publisher_count() < len(pubs[t]):
                missing.append(f"{n.get_name()}'s subscription on {t}: {s.get_publisher_count()}/{len(pubs[t])} "
                               f"publishers matched")
    return missing


def _warm_up(sim: Any) -> None:
    """Load the compiled model (numba's cache) before the stream: one 0 V block through a throwaway
    engine of the simulator's configuration (the simulator's own engine is untouched)."""
    from furuta_sim_node.engine import SimEngine

    try:
        SimEngine(sim.engine.config).step_block([0.0])
    except Exception:  # noqa: BLE001 - only a warm-up: the real engine reports its own errors
        pass


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def main(args: list[str] | None = None) -> int:
    """Console entry (``python -m furuta_identifier.graph_host``); returns the exit status."""
    argv = sys.argv if args is None else args
    import faulthandler
    import signal

    faulthandler.register(signal.SIGUSR1)  # kill -USR1 PID: every thread's Python stack on stderr
    qos.init_without_signal_handlers(args)
    stop = qos.StopFlag()
    nodes: list[Any] = []
    executor = None
    try:
        built = _make_nodes(argv, nodes)
        if isinstance(built, int):
            return built
        sim, ex, rec = built
        _warm_up(sim)
        rc = _wait_matched(nodes, rec, stop)
        if rc is not None:
            return rc
        finished = _end_timer(ex, rec, stop)
        # every node joins before the first spin (the driver sends from its first tick on); spin_once,
        # not spin_until_future_complete, which hung now and then (1 run in 3) with no callback running
        executor = qos.make_executor()
        for n in nodes:
            executor.add_node(n)
        _spin(executor, finished, sim, ex, rec, stop)
        if ex.error is not None:
            return 1
        return 130 if stop else 0
    finally:
        if executor is not None:
            executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()


def _make_nodes(argv: Sequence[str], nodes: list[Any]) -> tuple[Any, Any, Any] | int:
    """The simulator, the driver and the recorder (appended to ``nodes`` as they are made), or exit
    status 2 with the failing node's reason on stderr. The recorder last: a node refusing its
    parameters leaves no bag behind."""
    from furuta_sim_node.sim_node import SimNode

    try:
        sim = SimNode()
        nodes.append(sim)
        param_check.check_overrides(sim, argv)
    except Exception as e:  # noqa: BLE001 - invalid parameters: say why, exit 2
        _say(f"furuta_sim: invalid parameters: {e}")
        return 2
    from furuta_sim_node.excite_node import ExciteNode

    try:
        ex = ExciteNode()
        nodes.append(ex)
        param_check.check_overrides(ex, argv)
    except Exception as e:  # noqa: BLE001
        _say(f"furuta_excite: invalid parameters: {e}")
        return 2
    from furuta_identifier.recorder import RecorderNode

    try:
        rec = RecorderNode()
        nodes.append(rec)
        param_check.check_overrides(rec, argv)
    except Exception as e:  # noqa: BLE001
        if len(nodes) == 3:
            nodes[-1].sink.close()  # its bags were created: closed empty, the supervisor removes them
        _say(f"furuta_record: {e}")
        return 2
    return sim, ex, rec


def _wait_matched(nodes: Sequence[Any], rec: Any, stop: Any) -> int | None:
    """Poll until every shared endpoint is matched on both sides (discovery runs in the middleware's
    threads: nothing is spun yet); None to go on, else the exit status (the bags closed empty)."""
    t0 = time.monotonic()
    while (missing := unmatched(nodes)) and not stop:
        if time.monotonic() - t0 > MATCH_TIMEOUT_S:
            _say(f"furuta_graph_host: not matched after {MATCH_TIMEOUT_S:g} s: {'; '.join(missing)}")
            rec.sink.close()
            return 1
        time.sleep(0.005)
    if stop:  # before the first voltage: an empty bag, closed
        rec.sink.close()
        _say(f"furuta_record: closed {rec.summary()} (signal {stop.signum} before the start)")
        return 130
    _say(f"furuta_graph_host: every shared endpoint matched on both sides after {time.monotonic() - t0:.3f} s")
    return None


def _end_timer(ex: Any, rec: Any, stop: Any) -> Future:
    """A 10 ms timer on the driver that completes the returned future when the run is over (a stop
    signal, the driver's failure, or every bag complete and the driver done; False when the driver is
    not done ``DRAIN_MAX_S`` after the last bag)."""
    finished = Future()
    t_complete: list[float] = []

    def check() -> None:
        if finished.done():
            return
        if stop or ex.error is not None or (rec.sink.complete and ex.done):
            finished.set_result(True)
        elif rec.sink.complete:  # the driver's last /clock is queued: it is done next
            t_complete.append(time.monotonic())
            if t_complete[-1] - t_complete[0] > DRAIN_MAX_S:
                _say(f"furuta_graph_host: the driver was not done {DRAIN_MAX_S:g} s after the last bag")
                finished.set_result(False)

    ex.create_timer(0.01, check)
    return finished


def _spin(executor: Any, finished: Future, sim: Any, ex: Any, rec: Any, stop: Any) -> None:
    """Spin until the run is over; after a stop or a failure let the recorder take what is queued;
    close the bags and print the closing lines the supervisor reads."""
    from furuta_identifier.recorder import spin_until_quiet

    try:
        while not finished.done():
            executor.spin_once(timeout_sec=0.1)
        if stop or ex.error is not None:
            # no more blocks; the simulator ended the block it was in (one callback); the recorder
            # takes what it has not taken yet, then the bags are closed
            ex.done = True
            sim.stop_stepping = True
            spin_until_quiet(executor, rec, DRAIN_MAX_S, DRAIN_QUIET_S, 0.02)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        why = (f"signal {stop.signum}" if stop else f"driver failed: {ex.error}" if ex.error is not None
               else "every bag complete" if rec.sink.complete else "stopped")
        rec.sink.close()
        _say(f"furuta_record: closed {rec.summary()} ({why})")
        _say(f"furuta_sim: {sim.n_published} samples published ({sim.n_waited} waited "
             f"{sim.t_waited:.2f} s for a full writer history)")


if __name__ == "__main__":
    rc = main()
    # the bags are closed and the nodes, the executor and the context shut down: exit without the
    # interpreter's teardown (0.6 s of module and thread finalisation at load 3, after the work is done)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
