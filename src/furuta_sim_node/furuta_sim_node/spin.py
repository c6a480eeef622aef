"""The one life cycle of a node process: every console entry of the graph's nodes runs through :func:`run_node`.

``furuta_sim``, ``furuta_excite``, ``furuta_record`` and ``furuta_identifier`` each used to write it
out: the graph's Fast DDS profile and ``rclpy.init`` without rclpy's signal handlers
(:func:`~furuta_sim_node.qos.init_without_signal_handlers`), SIGINT/SIGTERM into a
:class:`~furuta_sim_node.qos.StopFlag` (a callback is never cut half-way), the node built and its
overrides checked (exit 2 with the reason on stderr), the executor of
:func:`~furuta_sim_node.qos.make_executor` (the EventsExecutor where rclpy has it, else the
SingleThreadedExecutor), the node's own loop, and the shutdown in order: the node's finish, the
executor, the node, the context. What differs between nodes is the loop (when to stop, what to do
after) and the finish (the recorder closes its bag); they are the arguments.

(``furuta_identifier.graph_host`` runs three nodes in one executor, with its own warm-up, matching
and exit without the interpreter's teardown; it uses the same ``qos`` pieces, not this function.)
"""
from __future__ import annotations

import sys
from typing import Any, Callable, Sequence

from . import param_check, qos

#: ``spin(executor, node, stop) -> exit status``: the node's loop, from its first spin to its end
Spin = Callable[[Any, Any, "qos.StopFlag"], int]


def run_node(prog: str, make_node: Callable[[], Any], args: Sequence[str] | None, spin: Spin, *,
             finish: Callable[[Any], None] | None = None, interrupted: int = 0,
             invalid: str = "invalid parameters: ") -> int:
    """Run one node in its own process: init, build, spin, shut down; return the exit status.

    Parameters
    ----------
    prog : str
        The console entry's name, the prefix of its messages on stderr.
    make_node : callable
        Builds the node (after ``rclpy.init``). An exception here or in the override check
        (:func:`~furuta_sim_node.param_check.check_overrides`) prints ``"{prog}: {invalid}{error}"``
        and returns 2; no executor is made.
    args : sequence of str or None
        The process's ROS arguments (``None``: ``sys.argv``).
    spin : callable
        ``spin(executor, node, stop)``, the node's loop; what it returns is the exit status.
        ``stop`` is true once SIGINT or SIGTERM arrived (``stop.count`` counts them).
    finish : callable, optional
        ``finish(node)``, run after the loop however it ended (before the executor and the node go).
    interrupted : int
        Exit status when the loop ends by ``KeyboardInterrupt`` or rclpy's ``ExternalShutdownException``.
    invalid : str
        Text between the prefix and the error of a refused start.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    qos.init_without_signal_handlers(args)  # the Fast DDS profile first, then rclpy.init
    stop = qos.StopFlag()
    try:
        try:
            node = make_node()
            param_check.check_overrides(node, args)  # no parameter given is silently ignored
        except Exception as e:  # invalid parameters (our checks or rclpy's type checks): say why, exit 2
            print(f"{prog}: {invalid}{e}", file=sys.stderr)
            return 2
        executor = qos.make_executor()
        executor.add_node(node)
        try:
            return spin(executor, node, stop)
        except (KeyboardInterrupt, ExternalShutdownException):
            return interrupted
        finally:
            if finish is not None:
                finish(node)
            executor.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
