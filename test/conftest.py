"""Shared fixtures: the study's gear pair and variants of it; the fast tier's guard."""

import multiprocessing.process
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from gear_vibration.config import load_config
from gear_vibration.model.gear_pair import GearPair, with_changes

ROOT = Path(__file__).resolve().parent.parent
ROSBAG2_FIXTURES = ROOT / "test" / "fixtures" / "rosbag2"  # recordings rosbag2 itself made

# A suite started in the background by a shell without job control (`nohup ... &`, some CI
# runners) inherits SIGINT ignored, and so would every process it starts: a test's Ctrl-C
# would then reach nothing. The processes the tests start get a terminal's SIGINT.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def config():
    return load_config()


@pytest.fixture(scope="session")
def pair(config):
    return GearPair.from_config(config, "none")


@pytest.fixture(scope="session")
def linear_config(config):
    """The study pair without eccentricity or damping: a conservative system."""
    return with_changes(config, {
        "gear_pair.eccentricity": (0.0, 0.0),
        "mesh.zeta_m": 0.0,
        "supports.damping_ratio": 0.0,
    })


# The test files that take longest (minutes of a worker: colcon builds, cold compiles, ROS
# graphs, calibrations), handed out first under pytest-xdist's --dist loadfile (pytest.ini):
# one of them left to the end would keep one worker busy while the other has nothing to do.
LONGEST_FIRST = ("test_packaging.py", "test_first_run.py", "test_calibrate.py", "test_hostile.py",
                 "test_residual_ros.py", "test_band_alarm.py", "test_node.py", "test_identify.py",
                 "test_study.py", "test_outputs.py", "test_ensemble.py")


def pytest_collection_modifyitems(items):
    """The files of LONGEST_FIRST first, in that order; the others and each file's tests as collected."""
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


class StartsSomething(RuntimeError):
    """A test outside the slow tier started a process, a DDS graph or a cluster."""


@pytest.fixture(autouse=True)
def _fast_tier_starts_nothing(request, monkeypatch):
    """The fast tier (``-m "not slow"``) starts no process, DDS graph or Dask cluster: such a
    test is marked ``slow``, so the working loop stays short and a loaded machine cannot turn
    a start-up race into a failure there. A test that does so unmarked fails at once."""
    if request.node.get_closest_marker("slow"):
        yield
        return

    def refuse(what):
        def refused(*args, **kwargs):
            raise StartsSomething(f"{request.node.nodeid} starts {what}: mark it @pytest.mark.slow")
        return refused

    popen = subprocess.Popen.__init__

    def popen_git_only(self, args, *rest, **kwargs):
        if isinstance(args, (list, tuple)) and args and args[0] == "git":
            return popen(self, args, *rest, **kwargs)  # a listing of the tree: quick, starts nothing
        refuse("a process")()

    monkeypatch.setattr(subprocess.Popen, "__init__", popen_git_only)
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", refuse("a process"))
    if "rclpy" in sys.modules:
        monkeypatch.setattr(sys.modules["rclpy"], "init", refuse("a DDS graph"))
    yield
