"""The rooms of the package keep to their imports: the data flows one way.

Only ``ros/`` imports rclpy (and ROS message packages), and everything in it does; only ``io/``
imports mcap, rerun and foxglove; the compiled kernel imports nothing but numba and math; the twin can
be imported without any of them (the node and the replay are adapters around it). No module
imports one of a room above its own (:data:`ROOMS`), and no module imports itself round a
circle.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "gear_vibration"
ROS_MODULES = {"rclpy", "std_msgs", "sensor_msgs", "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces",
               "rcl_interfaces", "gear_vibration_msgs"}


# The rooms from the bottom up: a module may import its own room and the rooms below it, never
# one above. The order is the one the imports show (lazy imports inside functions count: they
# are dependencies too):
#   gear_vibration             the package's __init__ (it imports nothing)
#   errors, units, resources,  leaf modules every room may use
#   numba_inline
#   core                       the kernel (numba and math only)
#   config < model             YAML -> validated settings -> GearPair (model reads config)
#   analysis < simulation      spectra and measures; the drivers of the kernel use them
#   twin                       timeline, OnlineTwin, residuals, settings (simulation, model)
#   arguments < cluster        one-line argparse ranges (from twin.settings); the Dask clients
#   io                         MCAP, bags, Rerun, the recorder, the measured signal's fields (twin)
#   study                      sweeps, reports, calibration (io for measurements)
#   ros                        node, rig, messages (io's recorder, twin)
#   replay                     the offline replay, its segments and fleets (ros for the messages)
#   demo                       the launcher of node and rig processes
#   cli, __main__              the commands
ROOMS = ["gear_vibration", "errors", "units", "resources", "numba_inline", "core", "config", "model", "analysis", "simulation", "twin", "arguments",
         "cluster", "io", "study", "ros", "replay", "demo", "cli", "__main__"]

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


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from .x import name`` of a submodule
    ``name`` counts as importing that submodule; anywhere in the file, lazy imports too)."""
    modules = {_module(f): f for f in _files()}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                for alias in node.names:
                    targets.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def _room(module: str) -> str:
    return module.split(".")[1] if "." in module else module


def _upward_imports(graph) -> list[tuple[str, str]]:
    return sorted((m, t) for m, targets in graph.items() for t in targets
                  if ROOMS.index(_room(t)) > ROOMS.index(_room(m)))


def _cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                on_stack.discard(w)
                component.append(w)
            on_stack.discard(v)
            if component:
                found.append(sorted(component + [v]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_module_belongs_to_a_room():
    assert {_room(m) for m in _import_graph()} <= set(ROOMS)


def test_no_module_imports_a_room_above_it():
    upward = _upward_imports(_import_graph())
    assert not upward, upward


def test_no_import_cycle():
    cycles = _cycles(_import_graph())
    assert not cycles, cycles


def test_every_module_in_ros_talks_ros():
    """ros/ holds only code that talks ROS: each module imports rclpy or a ROS message package
    (the package's __init__ holds no code)."""
    silent = [f.name for f in _files("ros") if f.name != "__init__.py" and not _imports(f) & ROS_MODULES]
    assert not silent, silent


@pytest.mark.parametrize("names, room", [(ROS_MODULES, "ros"), ({"mcap", "mcap_ros2", "rerun", "rosbags", "foxglove"}, "io")])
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
