"""Replay at fleet scale: many recordings, or one long recording in time segments, on Dask.

* :func:`replay_many`: one task per recording (files, rosbag2 bag folders, globs), each
  writing its own outputs into one folder, and a table summarising all of them.
* :func:`replay_segments`: one long recording cut into time segments replayed in parallel.
  The client reads the recording and follows its timeline once, without the kernel
  (:func:`~gear_vibration.replay.segments.plan_segments`: so every segment's blocks, inputs and
  mesh phase are those of the serial replay), and hands each worker its segment's blocks as
  soon as the timeline has passed them; the worker starts the kernel a warm-up before the
  segment (:func:`~gear_vibration.replay.segments.default_warmup`, from the damped modes) and
  writes the segment's blocks only. No worker reads the recording, so a segment costs its
  own length, not the recording's.

Tasks run on the cluster of :mod:`gear_vibration.cluster` (local worker processes by default,
``--scheduler tcp://`` or ``tls://`` to scale out); each worker needs the package and its
messages, as for the sweeps.
"""

from __future__ import annotations

import functools
import glob
import math
import signal
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ..cluster import ClusterOptions, dask_client
from ..errors import OutputError, UserError
from ..io.bag import BagError, is_bag_folder, recorded_time_range, recorded_time_range_ns
from ..io.paths import write_whole
from ..twin.settings import TwinSettings

# Segments must equal the serial replay within this, on every block's mean and peak-to-peak
# mesh force after the warm-up (issue 14).
SEGMENT_TOLERANCE = 0.005

# A running task looks at the client's stop event at most this often (s; one round trip to the
# scheduler each), and the client waits this long (s) for its tasks to stop before it closes
# the cluster anyway.
STOP_POLL = 0.5
STOP_WAIT = 60.0


def expand_inputs(specs) -> list[Path]:
    """Recordings named by ``specs``: files, bag folders (metadata.yaml inside), folders of
    recordings and glob patterns; sorted, each once."""
    found = []
    for spec in map(str, specs):
        matches = sorted(glob.glob(spec)) if glob.has_magic(spec) else [spec]
        if not matches:
            raise BagError(f"input {spec}: matches no file")
        for m in map(Path, matches):
            if m.is_dir() and not is_bag_folder(m):
                inner = sorted(p for p in m.iterdir() if p.suffix == ".mcap" or (p / "metadata.yaml").exists())
                if not inner:
                    raise BagError(f"input folder {m}: holds no .mcap file and no bag folder (allowed: a rosbag2 "
                                   "bag folder with metadata.yaml, or a folder of recordings)")
                found += inner
            elif m.exists():
                found.append(m)
            else:
                raise BagError(f"input {m}: no such file or folder")
    unique = list(dict.fromkeys(p.resolve() for p in found))
    by_name = {}
    for p in unique:
        by_name.setdefault(p.stem, []).append(p)
    for name, same in by_name.items():
        if len(same) > 1:
            raise BagError(f"inputs: {same[0]} and {same[1]} would both write {name}.mcap: allowed recordings of "
                           "different names (rename one, or replay them apart)")
    return unique


@dataclass
class _Refused:
    """What a task returns for an error of its own (a full disk, an input refused), instead of
    raising it: a raising task makes its worker log the traceback; this way the client alone
    reports it, in one line (:func:`_result`)."""

    error: Exception


def _reporting(task):
    """The task, returning :class:`_Refused` for the errors a command reports in one line, and
    for a stop the client asked for (KeyboardInterrupt, see :func:`_stopping_tasks`)."""

    @functools.wraps(task)
    def run(*args, **kwargs):
        try:
            return task(*args, **kwargs)
        except (UserError, OutputError, KeyboardInterrupt) as exc:
            return _Refused(exc)

    return run


def _stop_requested(name: str):
    """In a task: a callable, True once the client has set the stop event ``name``."""
    from distributed import Event

    event = Event(name)
    last = -math.inf

    def requested() -> bool:
        nonlocal last
        now = time.monotonic()
        if now - last < STOP_POLL:
            return False
        last = now
        return event.is_set()

    return requested


@contextmanager
def _output_folder(out_dir: Path):
    """The block's output folder: created by it if need be, and removed again if the block
    fails and leaves it empty (a refused replay leaves nothing behind)."""
    existed = out_dir.exists()
    try:
        yield out_dir
    except BaseException:
        if not existed and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise


@contextmanager
def _stopping_tasks(client):
    """Yields (stop event name, list for the futures submitted). When the block raises (a
    Ctrl-C, a task's refusal), the event is set and the listed tasks are waited for: a running
    replay finalizes what it wrote within a chunk (as a serial replay does on Ctrl-C), one not
    yet started returns at once. So no task is cut off by the cluster's closing, half-written,
    and no worker logs a cancelled task."""
    from distributed import Event, wait

    name = f"gear-vibration-stop-{uuid.uuid4().hex}"
    event = Event(name, client=client)
    futures = []
    try:
        yield name, futures
    except BaseException:
        # a second Ctrl-C must not cut the tasks' finalization short (main thread only)
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            event.set()
            wait(futures, timeout=STOP_WAIT)
        except Exception:  # noqa: BLE001 - a cluster already failing: close it anyway
            pass
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
        raise


def _result(future):
    """A task's value; its refusal raised here, in the client."""
    value = future.result()
    if isinstance(value, _Refused):
        raise value.error
    return value


# A task writes in the thread it runs in: a worker runs one task per core
# (threads_per_worker=1), and a writer thread of its own would take a core from another
# worker's task. One worker then keeps one core busy (benchmarks/bench_replay.py).


@_reporting
def _replay_one(path: str, output: str, kwargs: dict, stop: str) -> dict:
    """One task: a replay into ``output`` (runs on a worker) unless the stop event ``stop`` is set."""
    from .replay import replay

    stop_requested = _stop_requested(stop)
    if stop_requested():
        raise KeyboardInterrupt
    report = replay(path, output, progress=False, writer_thread=False, stop_requested=stop_requested, **kwargs)
    return {"input": path, **report.as_row()}


@_reporting
def _read_range(path: str, start_ns: int, stop_ns: int, kwargs: dict):
    """One task: the inputs recorded in [start_ns, stop_ns) (runs on a worker)."""
    from .recording import read_range

    return read_range(path, start_ns, stop_ns, **kwargs)


@_reporting
def _replay_planned(segment, output: str, stop: str, start=None):
    """One task: a planned segment replayed into ``output`` (runs on a worker) unless the stop
    event ``stop`` is set; its table row, its first blocks' forces and its
    :class:`~gear_vibration.replay.segments.SegmentEnd`."""
    from .segments import replay_segment

    stop_requested = _stop_requested(stop)
    if stop_requested():
        raise KeyboardInterrupt
    report, end = replay_segment(segment, output, start=start, writer_thread=False, stop_requested=stop_requested)
    return {"input": segment.source, **report.as_row()}, report.first_blocks, end


def _disagreement(blocks: dict, reference: dict) -> tuple[float, float | None]:
    """The largest relative difference of mean or peak-to-peak mesh force over the blocks both
    hold (block end s -> (mean, p2p) N), and the end of that block (None: none in common)."""
    worst, at = 0.0, None
    for end in blocks.keys() & reference.keys():
        for value, ref in zip(blocks[end], reference[end]):
            d = abs(value - ref) / max(abs(ref), 1e-9)
            if d > worst:
                worst, at = d, end
    return worst, at


def replay_many(inputs, out_dir, *, cluster: ClusterOptions | None = None, progress: bool = True,
                **replay_kwargs) -> pd.DataFrame:
    """Replay every recording of ``inputs`` into ``out_dir/<name>.mcap``, one Dask task each;
    returns (and writes as ``out_dir/fleet.csv``) one row per recording."""
    paths = expand_inputs(inputs)
    with _output_folder(Path(out_dir)) as out_dir:
        return _replay_many(paths, out_dir, cluster, progress, replay_kwargs)


def _replay_many(paths, out_dir: Path, cluster, progress: bool, replay_kwargs: dict) -> pd.DataFrame:
    from dask.distributed import as_completed
    from tqdm import tqdm

    from .recording import check_outputs, check_recording

    for p in paths:  # here, in one line, not as a worker's traceback
        check_recording(p, **replay_kwargs)
        check_outputs(p, replay_kwargs.get("config_path"), out_dir / f"{p.stem}.mcap")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    with dask_client(cluster) as client, _stopping_tasks(client) as (stop, futures):
        futures += [client.submit(_replay_one, str(p), str(out_dir / f"{p.stem}.mcap"), replay_kwargs, stop,
                                  pure=False) for p in paths]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="replay", unit="bag", disable=not progress):
            rows.append(_result(fut))
    table = pd.DataFrame(rows).sort_values("input").reset_index(drop=True)
    write_whole(out_dir / "fleet.csv", lambda path: table.to_csv(path, index=False))
    return table


def segment_windows(path, segments: int) -> list[tuple[float, float]]:
    """``segments`` windows (t0, t1] of equal length (log time, s) covering the recording."""
    start, stop = recorded_time_range(path)
    # the serial replay ends one block after the last input: the last window is open-ended
    edges = [start + (stop - start) * k / segments for k in range(segments + 1)]
    windows = list(zip(edges[:-1], edges[1:]))
    windows[0] = (float("-inf"), windows[0][1])
    windows[-1] = (windows[-1][0], float("inf"))
    return windows


def replay_segments(path, out_dir, segments: int, *, warmup: float | None = None,
                    cluster: ClusterOptions | None = None, progress: bool = True, **replay_kwargs) -> pd.DataFrame:
    """Replay one recording in ``segments`` time segments in parallel, into
    ``out_dir/<name>.segNN.mcap``; returns (and writes as ``out_dir/segments.csv``) a row each."""
    with _output_folder(Path(out_dir)) as out_dir:
        return _replay_segments(Path(path), out_dir, segments, warmup, cluster, progress, replay_kwargs)


def _replay_segments(path: Path, out_dir: Path, segments: int, warmup: float | None, cluster, progress: bool,
                     replay_kwargs: dict) -> pd.DataFrame:
    from dask.distributed import as_completed
    from tqdm import tqdm

    from .recording import check_outputs, check_recording
    from .segments import plan_segments

    width = max(2, len(str(segments - 1)))  # names sort in time order
    outputs = [out_dir / f"{path.stem}.seg{k:0{width}d}.mcap" for k in range(segments)]
    check_recording(path, **replay_kwargs)  # here, in one line, not as a worker's traceback
    for out in outputs:
        check_outputs(path, replay_kwargs.get("config_path"), out)
    stale = sorted(p.name for p in out_dir.glob(f"{glob.escape(path.stem)}.seg*.mcap") if p not in outputs)
    if stale:
        raise BagError(f"-o {out_dir} holds segments of an earlier replay of {path.name} that this one would not "
                       f"replace ({', '.join(stale[:3])}{', ...' if len(stale) > 3 else ''}): allowed a folder "
                       "without them (remove them, or choose another folder)")
    start_ns, end_ns = recorded_time_range_ns(path)
    rate = replay_kwargs.get("block_rate") or TwinSettings.defaults().block_rate  # blocks per s
    most = max(1, int((end_ns - start_ns) * 1e-9 * rate))  # segments that each end a block
    if segments > most:
        raise BagError(f"--segments {segments}: {path.name} spans {(end_ns - start_ns) * 1e-9:.3f} s, {most} blocks of "
                       f"{1e3 / rate:.1f} ms; allowed at most {most} segments (a segment without a block writes "
                       "nothing and still costs a task)")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    with dask_client(cluster) as client, _stopping_tasks(client) as (stop, submitted):
        # the inputs, read in as many ranges as there are segments, in parallel; then one
        # timeline over all of them here, handing each segment out as soon as it is planned
        edges = [start_ns + (end_ns + 1 - start_ns) * k // segments for k in range(segments + 1)]
        reads = client.map(_read_range, [str(path)] * segments, edges[:-1], edges[1:], kwargs=replay_kwargs,
                           pure=False)
        submitted += reads
        parts = (_result(read) for read in reads)  # in time order, each as it is needed
        futures, planned = {}, {}
        for segment in plan_segments(path, segment_windows(path, segments), warmup=warmup, parts=parts,
                                     **replay_kwargs):
            out = outputs[segment.index]
            # scattered, not inlined in the task: a segment of a long recording is megabytes
            planned[segment.index] = (client.scatter(segment, direct=False), str(out), segment.window)
            task = client.submit(_replay_planned, planned[segment.index][0], str(out), stop, pure=False)
            submitted.append(task)
            futures[task] = segment.index
        done = {}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="segments", unit="seg", disable=not progress):
            done[futures[fut]] = _result(fut)
        # Each segment started cold; check it against its predecessor's continuation past the
        # boundary (which started from the recording's start, or was checked itself). A pair
        # with two stable responses at one speed can settle on the other: then the segment is
        # replayed again, from its predecessor's state, in turn.
        previous = None  # SegmentEnd of the last segment with blocks
        for k in sorted(done):
            row, first, end = done[k]
            row["repaired"] = False
            if previous is not None and first:
                worst, at = _disagreement(first, previous.check)
                if worst > SEGMENT_TOLERANCE:
                    print(f"segment {k}: its cold start settled on another response than the recording's (block "
                          f"ending at {at:.3f} s: {worst:.1%} off the previous segment's continuation); replaying it "
                          "from the previous segment's state", file=sys.stderr)
                    segment, out, _ = planned[k]
                    repair = client.submit(_replay_planned, segment, out, stop, previous.handover, pure=False)
                    submitted.append(repair)
                    row, first, end = _result(repair)
                    row["repaired"] = True
            if end.handover is not None:
                previous = end
            t0, t1 = planned[k][2]
            rows.append({"segment": k, "from_s": t0, "to_s": t1, **row})
    table = pd.DataFrame(rows).sort_values("segment").reset_index(drop=True)
    write_whole(out_dir / "segments.csv", lambda path: table.to_csv(path, index=False))
    return table
