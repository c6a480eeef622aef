"""Console-script entry points that add ``--version`` (and, for ROS nodes, a ``--help`` that does not
start the node) in front of a tool's own ``main``; ``setup.py`` points the scripts here.

A ROS node's arguments are ``[--help | --version] [--ros-args -p name:=value ...]``: ``--help`` and
``--version`` count only before ``--ros-args``, and print without initialising ROS (``furuta_sim
--help`` used to start a 500 Hz simulation). Never imports rclpy itself.
"""
from __future__ import annotations

import importlib
import sys
from typing import Sequence

__all__ = ["version_string", "early_exit", "run_versioned", "furuta_generate"]


def version_string(prog: str) -> str:
    from furuta_model import __version__

    return f"{prog} {__version__} (furuta)"


def early_exit(prog: str, module: str, argv: Sequence[str] | None = None, *, node: bool = True) -> bool:
    """Handle ``--help``/``--version`` before ``--ros-args``; True when the caller should exit 0."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in args:
        args = args[:args.index("--ros-args")]
    if "--version" in args:
        print(version_string(prog))
        return True
    if node and ("-h" in args or "--help" in args):
        doc = (importlib.import_module(module).__doc__ or "").strip()
        print(f"usage: {prog} [--help] [--version] [--ros-args -p NAME:=VALUE ... | --params-file FILE]\n")
        print(doc)
        return True
    return False


def run_versioned(prog: str, module: str, func: str = "main", *, node: bool = False) -> int:
    """``--version`` (and for a node ``--help``) here, everything else to ``module.func()``."""
    if early_exit(prog, module, node=node):
        return 0
    rc = getattr(importlib.import_module(module), func)()
    return int(rc or 0)


def furuta_generate() -> int:
    return run_versioned("furuta-generate", "furuta_model.generate")
