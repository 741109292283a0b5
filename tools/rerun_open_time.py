"""How long Rerun's native viewer works on opening a recording, without a display.

    tools/run python tools/rerun_open_time.py REC.rrd

Starts the native viewer (`rerun` of rerun-sdk) on REC.rrd in a virtual X display (Debian's
`xvfb`), drawn by Mesa's software Vulkan driver (`mesa-vulkan-drivers`: lavapipe; Mesa's
OpenGL lacks a texture format the viewer needs), in a 1600 x 1000 window, and samples the
viewer's CPU time and memory every ``--interval`` s. The viewer (rerun-sdk 0.41) serves the
file to itself and fetches the chunks its views need; while it does, and while it redraws its
views (their loading marks turning), it works without pause, and once it has nothing to do it
falls idle (egui draws only on change). Printed: the first of three samples in a row below
10 % of a core, after the memory has grown, and the viewer's peak resident memory. That is the
time the viewer works on opening the file, not the time to read every chunk of it (``rerun
rrd verify`` times that).

The time includes the viewer's start (a few seconds) and is an upper bound by one interval.
Software rendering on a loaded machine is slower than a desktop's GPU. (The viewer's own
``--screenshot-to`` fires after a few frames, before a large file is in; the display of a
Vulkan window cannot be grabbed from Xvfb's root window.)
Needs: ``apt-get install xvfb mesa-vulkan-drivers``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil

LAVAPIPE = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"


def free_display() -> int:
    return next(n for n in range(90, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_time(rrd: Path, interval: float, timeout: float) -> int:
    xvfb, rerun = shutil.which("Xvfb"), shutil.which("rerun")
    if not xvfb or not Path(LAVAPIPE).exists():
        print("error: needs Xvfb and Mesa's lavapipe (apt-get install xvfb mesa-vulkan-drivers)", file=sys.stderr)
        return 2
    if not rerun:
        print("error: rerun (rerun-sdk) not on PATH", file=sys.stderr)
        return 2
    display = free_display()
    screen = subprocess.Popen([xvfb, f":{display}", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    viewer = None
    try:
        time.sleep(2.0)
        env = dict(os.environ, DISPLAY=f":{display}", VK_ICD_FILENAMES=LAVAPIPE, WINIT_X11_SCALE_FACTOR="1")
        started = time.monotonic()
        viewer = subprocess.Popen([rerun, "--bind", "127.0.0.1", "--port", str(free_port()), "--renderer", "vulkan",
                                   "--window-size", "1600x1000", str(rrd)], env=env, start_new_session=True,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        tree = psutil.Process(viewer.pid)
        peak, quiet, first_quiet, last_cpu = 0, 0, None, _cpu(tree)
        while time.monotonic() - started < timeout and quiet < 3:
            time.sleep(interval)
            if viewer.poll() is not None:
                print(f"error: the viewer exited ({viewer.returncode})", file=sys.stderr)
                return 3
            rss, cpu = _rss(tree), _cpu(tree)
            busy = (cpu - last_cpu) / interval  # cores
            last_cpu, peak = cpu, max(peak, rss)
            if busy < 0.1 and peak > 200e6:
                quiet += 1
                first_quiet = first_quiet if first_quiet is not None else time.monotonic() - started - interval
            else:
                quiet, first_quiet = 0, None
        size = rrd.stat().st_size / 1e6
        if quiet < 3:
            print(f"{rrd}: {size:.0f} MB, still busy after {timeout:.0f} s; peak memory {peak / 1e9:.1f} GB")
            return 3
        print(f"{rrd}: {size:.0f} MB, open (the viewer idle) after {first_quiet:.0f} s (+- {interval:.0f} s), "
              f"{last_cpu:.0f} s of CPU; viewer peak memory {peak / 1e9:.1f} GB")
        return 0
    finally:
        if viewer is not None and viewer.poll() is None:
            os.killpg(viewer.pid, signal.SIGTERM)
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(viewer.pid, signal.SIGKILL)
        screen.terminate()
        screen.wait(timeout=10)


def _tree(proc):
    try:
        return [proc, *proc.children(recursive=True)]  # the launcher starts the viewer
    except psutil.Error:
        return []


def _rss(proc) -> int:
    """Resident memory (bytes) of a process and its children."""
    return sum(_safe(lambda p: p.memory_info().rss, p) for p in _tree(proc))


def _cpu(proc) -> float:
    """CPU time (s, user + system) of a process and its children so far."""
    return sum(_safe(lambda p: sum(p.cpu_times()[:2]), p) for p in _tree(proc))


def _safe(read, proc):
    try:
        return read(proc)
    except psutil.Error:
        return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path, help="the recording (.rrd)")
    parser.add_argument("--interval", type=float, default=2.0, help="s between samples")
    parser.add_argument("--timeout", type=float, default=1800.0, help="s at most")
    args = parser.parse_args(argv)
    if args.rrd.is_file():
        return open_time(args.rrd, args.interval, args.timeout)
    print(f"rerun_open_time: recording {args.rrd} is not a file: allowed an .rrd file", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
