"""Every parameter a node is given must be one it knows: ``-p name:=value`` and ``--params-file FILE``
entries the node did not declare are refused, with the list of the ones it has.

rclpy silently ignores an override of a parameter the node never declares, so a mistyped key in a
YAML file, or a file meant for another tool (the identifier's ``default.yaml`` holds 25 identification
keys, the node declared 6), was dropped without a word. :func:`check_overrides` is called by each
node at the end of its ``__init__`` (public rclpy API only: the declared names come from
``Node.get_parameters_by_prefix``, the overrides from the node's command line and parameter files).
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

__all__ = ["ParameterFileError", "override_names", "check_overrides"]


class ParameterFileError(ValueError):
    """An unknown parameter, or a parameter file that is not a ROS parameter file."""


def _ros_args(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    inside = False
    for a in argv:
        if a == "--ros-args":
            inside = True
            continue
        if a == "--":
            inside = False
            continue
        if inside:
            out.append(a)
    return out


def _matches(key: str, node_name: str, namespace: str = "/") -> bool:
    k = key.strip()
    full = (namespace.rstrip("/") + "/" + node_name) if namespace not in ("", "/") else "/" + node_name
    return k in ("/**", "**", node_name, full, full.lstrip("/"))


def override_names(argv: Sequence[str], node_name: str, namespace: str = "/") -> dict[str, str]:
    """Parameter names given to ``node_name`` on the command line, mapped to where each came from."""
    args = _ros_args(argv)
    out: dict[str, str] = {}
    i = 0
    while i < len(args):
        a = args[i]
        if a in ("-p", "--param") and i + 1 < len(args):
            name = args[i + 1].split(":=", 1)[0]
            if ":" in name:  # node:name:=value form
                node, name = name.rsplit(":", 1)
                if not _matches(node, node_name, namespace):
                    i += 2
                    continue
            out[name] = f"-p {args[i + 1]}"
            i += 2
            continue
        if a == "--params-file" and i + 1 < len(args):
            f = Path(args[i + 1])
            try:
                data = yaml.safe_load(f.read_text())
            except (OSError, yaml.YAMLError) as exc:
                raise ParameterFileError(f"--params-file {f}: cannot read it ({exc})") from None
            if not isinstance(data, dict):
                raise ParameterFileError(f"--params-file {f}: not a ROS parameter file (expected "
                                         "'/**:' or a node name, then 'ros__parameters:')")
            for key, section in data.items():
                if not isinstance(section, dict) or "ros__parameters" not in section:
                    raise ParameterFileError(f"--params-file {f}: section {key!r} has no 'ros__parameters:' "
                                             "(not a ROS parameter file; a furuta-identify --config file goes "
                                             "to the identifier node as config:=FILE)")
                if _matches(str(key), node_name, namespace):
                    for name in _flatten(section["ros__parameters"] or {}):
                        out[name] = f"--params-file {f}"
            i += 2
            continue
        i += 1
    return out


def _flatten(d: dict[str, Any], prefix: str = "") -> Iterable[str]:
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


def check_overrides(node: Any, argv: Sequence[str] | None = None) -> None:
    """Raise :class:`ParameterFileError` when the node was given a parameter it did not declare."""
    declared = set(node.get_parameters_by_prefix("").keys()) | {"use_sim_time"}
    given = override_names(sys.argv if argv is None else argv, node.get_name(), node.get_namespace())
    unknown = {k: src for k, src in given.items() if k not in declared}
    if unknown:
        by_src: dict[str, list[str]] = {}
        for k, src in sorted(unknown.items()):
            by_src.setdefault(src if src.startswith("--params-file") else "-p", []).append(k)
        what = "; ".join(f"{', '.join(ks)} (from {src})" for src, ks in by_src.items())
        hint = (" (a furuta-identify configuration file is given as config:=FILE)"
                if node.get_name() == "furuta_identifier" and any(s.startswith("--params-file") for s in by_src) else "")
        raise ParameterFileError(f"node {node.get_name()} has no parameter(s) {what}{hint}; "
                                 f"its parameters: {', '.join(sorted(declared - {'start_type_description_service'}))}")
