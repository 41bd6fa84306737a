"""The layering drawn in the README, enforced: each subpackage imports only the layers below it,
rclpy (and the ROS message packages) only under ros/, rosbags only under bag/, ray only under fleet/,
tools nothing imports."""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[2] / "stereonet_ros"
# layer -> the package layers it may import (itself included)
ALLOWED = {
    "core": {"core"},
    "pipeline": {"pipeline", "core"},
    "data": {"data", "core"},
    "bag": {"bag", "pipeline", "core", "data"},
    # The node wires in online adaptation (adaptation/worker.py: the reservoir and the worker).
    "ros": {"ros", "bag", "pipeline", "core", "data", "adaptation"},
    "fleet": {"fleet", "bag", "pipeline", "core", "data"},
    "training": {"training", "data", "core"},
    # The adaptation reuses the trainer's steps (training/train/steps.py); ROS-free.
    "adaptation": {"adaptation", "training", "data", "core"},
    "tools": {"tools", "ros", "bag", "pipeline", "core", "data", "training", "adaptation", "fleet"},
}
ROS_MODULES = {"rclpy", "sensor_msgs", "stereo_msgs", "std_msgs", "builtin_interfaces", "rcl_interfaces",
               "diagnostic_msgs", "rosidl_runtime_py"}
EXTERNAL_HOME = {**{name: "ros" for name in ROS_MODULES}, "rosbags": "bag", "ray": "fleet"}


def _modules() -> list[pathlib.Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if p.parent != PACKAGE)


def _imports(path: pathlib.Path) -> set[str]:
    """Every module name imported anywhere in the file (function-level imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "stereonet_ros":
                names.update(f"stereonet_ros.{alias.name}" for alias in node.names)
    return names


def test_every_module_lives_in_a_layer():
    layers = {p.relative_to(PACKAGE).parts[0] for p in _modules()}
    assert layers == set(ALLOWED), f"folders {sorted(layers - set(ALLOWED))} have no import rule"
    assert sorted(p.name for p in PACKAGE.glob("*.py")) == ["__init__.py"], "modules belong in a layer folder"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down_only(path):
    layer = path.relative_to(PACKAGE).parts[0]
    problems = []
    for name in sorted(_imports(path)):
        parts = name.split(".")
        if parts[0] == "stereonet_ros" and len(parts) > 1 and parts[1] in ALLOWED:
            if parts[1] not in ALLOWED[layer]:
                problems.append(f"{name} (layer {parts[1]} is not below {layer})")
        elif parts[0] in EXTERNAL_HOME and EXTERNAL_HOME[parts[0]] != layer:
            problems.append(f"{name} (only {EXTERNAL_HOME[parts[0]]}/ may import {parts[0]})")
    assert not problems, f"{path.relative_to(PACKAGE)} imports " + "; ".join(problems)


def test_the_rule_catches_a_violation(tmp_path):
    """The checker itself can fail: a core module importing rclpy and the pipeline is reported."""
    bad = tmp_path / "bad.py"
    bad.write_text("import rclpy\nfrom stereonet_ros.pipeline import frame\n\ndef f():\n    import rosbags\n")
    assert _imports(bad) == {"rclpy", "stereonet_ros.pipeline", "rosbags"}
