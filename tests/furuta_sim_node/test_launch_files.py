"""Launch files (for a full ROS install; ``launch`` is not installable here): they parse, and every
executable they start is a registered console script of its package."""
from __future__ import annotations

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2] / "src"


def _console_scripts(pkg: str) -> set[str]:
    text = (ROOT / pkg / "setup.py").read_text()
    return set(re.findall(r'"([\w\-]+) = [\w.]+:\w+"', text))


def _exec_depends(pkg: str) -> set[str]:
    import xml.etree.ElementTree as ET

    root = ET.parse(ROOT / pkg / "package.xml").getroot()
    return {e.text for e in root if e.tag in ("depend", "exec_depend")}


def test_launch_files_parse_and_name_real_executables() -> None:
    files = sorted(ROOT.glob("*/launch/*.launch.py"))
    assert files
    for f in files:
        pkg = f.parents[1].name
        tree = ast.parse(f.read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
        for call in ast.walk(tree):
            if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "Node":
                kw = {k.arg: k.value.value for k in call.keywords if isinstance(k.value, ast.Constant)}
                assert kw["executable"] in _console_scripts(kw["package"]), (f.name, kw)
                # a launch file starts only its own package's executables or its dependencies'
                assert kw["package"] == pkg or kw["package"] in _exec_depends(pkg), (f.name, kw["package"])


def test_sim_config_yaml_is_ros_parameters_form_with_every_parameter() -> None:
    import yaml

    from furuta_sim_node.engine import SimConfig
    from dataclasses import fields

    from furuta_model.params import DEFAULT_MEMORY

    text = (ROOT / "furuta_sim_node" / "config" / "sim.yaml").read_text()
    params = yaml.safe_load(text)["/**"]["ros__parameters"]
    # every parameter, memory as a comment only: its default has one owner (furuta_model.params)
    assert set(params) == {f.name for f in fields(SimConfig)} - {"memory"}
    assert "# memory:" in text and "DEFAULT_MEMORY" in text
    cfg = SimConfig.from_mapping(params)
    assert cfg == SimConfig() and cfg.memory_samples == DEFAULT_MEMORY
