"""Reading a Rerun recording back with rerun's own reader and CLI (tests only)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def read_series(path: str | Path) -> dict:
    """Rows per entity path of a recording, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def temporal_chunks(path: str | Path) -> Counter:
    """Chunks on a timeline (not static) per entity path."""
    from rerun.chunk import RrdReader

    return Counter(c.entity_path for c in RrdReader(str(path)).stream() if c.timeline_names)


def read_component(path: str | Path, entity: str, component: str, timeline: str = "time"):
    """(stamps in ns, values) of ``component`` (e.g. ``Scalars:scalars``) of ``entity`` in time order;
    static rows (no timeline) have stamp -1."""
    from rerun.chunk import RrdReader

    stamps, values = [], []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        column = batch.column(component).to_pylist()
        if timeline in batch.schema.names:
            t = batch.column(timeline).cast("int64").to_numpy()
        else:
            t = np.full(len(column), -1, dtype=np.int64)
        stamps.append(t)
        values.extend(column)
    if not stamps:
        return np.zeros(0, np.int64), []
    t = np.concatenate(stamps)
    order = np.argsort(t, kind="stable")
    return t[order], [values[i] for i in order]


def rerun_cli() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")


def verify(path: str | Path, check_footers: bool = True) -> subprocess.CompletedProcess:
    """``rerun rrd verify`` of a file (returncode 0: it loads and, with footers, is complete)."""
    return subprocess.run([rerun_cli(), "rrd", "verify", f"--check-footers={str(check_footers).lower()}", str(path)],
                          capture_output=True, text=True, timeout=120)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def grpc_server(save_to: Path):
    """A real Rerun gRPC server (``rerun --save``) on 127.0.0.1 that writes what it receives
    to ``save_to``; yields its URL. The file is complete once the block exits."""
    port = free_port()
    proc = subprocess.Popen([rerun_cli(), "--save", str(save_to), "--port", str(port), "--bind", "127.0.0.1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if time.time() > deadline or proc.poll() is not None:
                    raise RuntimeError("rerun gRPC server did not start")
                time.sleep(0.1)
        yield f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        time.sleep(1.0)  # let it write out what arrived
        os.killpg(proc.pid, signal.SIGINT)  # the launcher and the server it started
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
