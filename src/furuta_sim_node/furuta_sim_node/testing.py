"""A small in-process ROS harness for tests: an isolated rclpy Context, one executor, bounded waits.

Each :class:`RosHarness` has its own :class:`rclpy.context.Context` and domain id, so tests do not see
each other's graphs (nor anyone else's on the machine).
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from furuta_sim_node import qos


def pids_with(needle: str) -> list[int]:
    """Pids of the other live processes whose command line contains ``needle`` (a test's leftovers)."""
    from pathlib import Path

    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if needle.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def free_domain_id(offset: int = 0) -> int:
    """A domain id derived from the process id (0..101 are valid with LOCALHOST discovery; use 1..100)."""
    return 1 + (os.getpid() * 7 + offset) % 100


class RosHarness:
    """Own context + executor; ``spin_until(pred, timeout)`` spins until ``pred()`` is true.

    Parameters
    ----------
    domain_id : int, optional
        ROS domain id for this context (default: derived from the pid).
    """

    def __init__(self, domain_id: int | None = None) -> None:
        self.domain_id = free_domain_id() if domain_id is None else domain_id
        self.context = Context()
        qos.use_stream_profile()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Node] = []

    def add(self, node: Node) -> Node:
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def node(self, name: str, **kwargs: Any) -> Node:
        """Create a plain helper node in this context."""
        return self.add(Node(name, context=self.context, **kwargs))

    def spin_until(self, pred: Callable[[], bool], timeout: float = 10.0) -> bool:
        """Spin until ``pred()``; return False on timeout (never blocks longer than ``timeout`` s)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return bool(pred())

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        for n in self.nodes:
            self.executor.remove_node(n)
            n.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> "RosHarness":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
