"""Real ROS 2 graphs for the tests: node and rig processes, and an in-process listener.

Each graph gets its own DDS domain and stays on the loopback interface.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from gear_vibration.demo import wait_for_log  # noqa: F401 (re-exported for the tests)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def graph_env(domain: int) -> dict:
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy (rcl warns): the range says it
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    return env


def _own_domains() -> range:
    """The DDS domains this test process may use: 1..200, shared out among pytest-xdist's
    workers (PYTEST_XDIST_WORKER gw0, gw1, ...), so that graphs of two tests that run at
    the same time never meet in one domain."""
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:])
    width = 200 // count
    return range(1 + worker * width, 1 + (worker + 1) * width)


def new_domain() -> int:
    return random.choice(_own_domains())


def new_domains(count: int) -> list[int]:
    """``count`` different domains, for graphs that run side by side."""
    return random.sample(_own_domains(), count)


def start(args: list[str], domain: int, log_path, env: dict | None = None) -> subprocess.Popen:
    """``gear-vibration ARGS`` in DDS domain ``domain`` (``env``: extra variables), output to ``log_path``."""
    log = open(log_path, "w")
    return subprocess.Popen([sys.executable, "-m", "gear_vibration", *args], cwd=ROOT,
                            env={**graph_env(domain), **(env or {})},
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


class Listener:
    """An rclpy node in this process that records what arrives on the twin's topics."""

    def __init__(self, domain: int):
        from diagnostic_msgs.msg import DiagnosticArray
        from gear_vibration_msgs.msg import MeshPredictionBlock, VibrationSummary

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("test_listener", context=self.context)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.blocks, self.summaries, self.diagnostics = [], [], []
        self.received_at = []
        self.node.create_subscription(MeshPredictionBlock, "/gear_vibration/prediction", self._on_block, reliable)
        self.node.create_subscription(VibrationSummary, "/gear_vibration/summary", self.summaries.append, reliable)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 100)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._run = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on_block(self, msg):
        self.blocks.append(msg)
        self.received_at.append(time.time())

    def _spin(self):
        while self._run and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def publisher(self, msg_type, topic, qos=None):
        from rclpy.qos import qos_profile_sensor_data

        return self.node.create_publisher(msg_type, topic, qos or qos_profile_sensor_data)

    def wait_for(self, predicate, timeout: float) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            if predicate():
                return True
            time.sleep(0.05)
        return predicate()

    def last_diagnostic(self) -> dict:
        if not self.diagnostics:
            return {}
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}

    def close(self):
        self._run = False
        self.thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@contextmanager
def listener(domain: int):
    ls = Listener(domain)
    try:
        yield ls
    finally:
        ls.close()


def kill_while_recording(tmp_path, min_bytes: int, timeout: float = 120.0):
    """A node recording a rig's steady run, SIGKILLed once its MCAP holds ``min_bytes``.

    Returns the recording's path and the time of the kill (s since the epoch)."""
    domain = new_domain()
    mcap = tmp_path / "killed.mcap"
    node = start(["node", "--ros-args", "-p", f"mcap_path:={mcap}"], domain, tmp_path / "node.log")
    rig = start(["rig", "--profile", "constant", "--speed", "3000", "--duration", str(timeout)], domain,
                tmp_path / "rig.log")
    try:
        deadline = time.time() + timeout
        while time.time() < deadline and (not mcap.exists() or mcap.stat().st_size < min_bytes):
            time.sleep(0.2)
        assert mcap.exists() and mcap.stat().st_size >= min_bytes, (tmp_path / "node.log").read_text()
        killed_at = time.time()
        stop(node, sig=signal.SIGKILL)
    finally:
        stop(rig)
    return mcap, killed_at

