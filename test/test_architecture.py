"""The rooms of the package keep to their imports: the data flows one way.

Only ``ros/`` imports rclpy (and ROS message packages), only ``io/`` imports mcap and rerun,
the compiled kernel imports nothing but numba and math, and the twin can be imported without
any of them (the node and the replay are adapters around it).
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "gear_vibration"
ROS_MODULES = {"rclpy", "std_msgs", "sensor_msgs", "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces",
               "rcl_interfaces", "gear_vibration_msgs"}


def _imports(path: Path) -> set[str]:
    """Top-level names of every module a file imports (absolute imports; relative ones are ours)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _files(room: str | None = None):
    root = PACKAGE / room if room else PACKAGE
    return sorted(root.rglob("*.py"))


@pytest.mark.parametrize("names, room", [(ROS_MODULES, "ros"), ({"mcap", "mcap_ros2", "rerun", "rosbags"}, "io")])
def test_only_its_room_imports_a_library(names, room):
    offenders = {str(f.relative_to(PACKAGE)): sorted(_imports(f) & names)
                 for f in _files() if f.relative_to(PACKAGE).parts[0] != room and _imports(f) & names}
    assert not offenders, offenders


def test_kernel_imports_nothing_but_numba_and_math():
    for f in _files("core"):
        assert _imports(f) <= {"numba", "math"}, (f.name, _imports(f))


@pytest.mark.slow
def test_twin_imports_without_ros_mcap_or_rerun():
    code = ("import gear_vibration.twin.timeline, gear_vibration.twin.twin, gear_vibration.twin.settings, sys; "
            "loaded = {m.split('.')[0] for m in sys.modules}; "
            "assert not {'rclpy', 'mcap', 'rerun'} & loaded, {'rclpy', 'mcap', 'rerun'} & loaded")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


def test_node_holds_no_timeline_rule():
    """The node's module reads no lag, gap, stale, start or summary rule of its own: every
    setting it takes of those goes to the timeline, whose names it never compares."""
    source = (PACKAGE / "ros" / "node.py").read_text()
    for rule in ("max_lag", "stale_after", "max_gap", "summary_rate", "inject_blowup_after", "_pending"):
        assert rule not in source.replace(f'"{rule}"', ""), rule
