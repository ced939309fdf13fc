"""elirl_ros.core must stay numpy/scipy only: no rclpy or any other ROS module."""

import ast
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
CORE = ROOT / "elirl_ros" / "core"
ROS_PREFIXES = ("rclpy", "rosbag2", "rosbags", "rosidl", "rmw", "rcl", "ament",
                "launch", "elirl_msgs", "std_msgs", "builtin_interfaces", "mcap_ros2",
                "elirl_ros.node", "elirl_ros.bag")


def _core_modules():
    return sorted(p for p in CORE.glob("*.py"))


def _is_ros(name: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in ROS_PREFIXES)


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_core_has_modules():
    names = {p.stem for p in _core_modules()}
    assert {"mdp", "maxent", "base"} <= names


@pytest.mark.parametrize("path", _core_modules(), ids=lambda p: p.name)
def test_core_source_imports_no_ros(path):
    bad = [name for name in _imports(path) if _is_ros(name)]
    assert not bad, f"{path.name} imports ROS modules: {bad}"
    assert "rclpy" not in path.read_text(), f"{path.name} mentions rclpy"


def test_importing_core_loads_no_ros_module():
    modules = [f"elirl_ros.core.{p.stem}" for p in _core_modules() if p.stem != "__init__"]
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert "elirl_ros.core.maxent" in loaded
    bad = [m for m in loaded if _is_ros(m)]
    assert not bad, f"importing elirl_ros.core loaded ROS modules: {bad}"


def test_ros_detector_can_fail():
    assert _is_ros("rclpy.node") and _is_ros("elirl_msgs.msg") and not _is_ros("rclpyx")
    assert list(_imports_from_text("import rclpy\nfrom rclpy.node import Node\n")) == \
        ["rclpy", "rclpy.node"]


def _imports_from_text(text):
    import tempfile
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(text)
    try:
        yield from _imports(pathlib.Path(f.name))
    finally:
        pathlib.Path(f.name).unlink()
