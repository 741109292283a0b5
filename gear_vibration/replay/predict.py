"""The replay's kernel loop: planned blocks computed by the twin and taken to the recorder.

Blocks are computed a chunk (about a second of simulated time) at a time. Each block that ends
after the segment's start goes, after the source messages recorded up to its end, to the
:class:`~gear_vibration.io.recorder.Recorder` that the node uses too, stamped with the block's
end as its log time: so the replay writes the node's messages. Writing runs on a thread of its
own while the kernel (GIL released) computes the next chunk, or in the caller's thread.

The MCAP (and .rrd) are written beside their targets and renamed at the end, so a failed run
leaves nothing under the final names; a failing writer (disk full) stops the loop within a
second; Ctrl-C finalizes what was written and re-raises KeyboardInterrupt.
"""

from __future__ import annotations

import contextlib
import math
import queue
import signal
import sys
import threading
from pathlib import Path

from ..errors import OutputError
from ..io.bag import Rosbag2McapWriter
from ..io.paths import AtomicOutput, PathLock, is_regular_target
from ..io.recorder import Recorder
from ..ros.messages import twin_messages
from ..twin.residual import build_tracker
from ..twin.settings import TwinSettings
from ..twin.twin import Coast
from .report import ReplayReport


class _Outputs:
    """The replay's files: locked against a node recording to them, written beside their
    targets through one recorder, then committed (renamed) or discarded."""

    def __init__(self, output_path, rrd_path, pair, settings: TwinSettings, topics: dict, residuals: bool):
        self.locks, self.targets = [], []
        try:
            # A node recording to the same file holds its lock: refused, not overwritten.
            for name, p in (("-o", output_path), ("--rrd", rrd_path)):
                if p and is_regular_target(Path(p)):
                    self.locks.append(PathLock(p, name))
            self.targets = [AtomicOutput(output_path)] + ([AtomicOutput(rrd_path)] if rrd_path else [])
            # an earlier recording under a target's name (--overwrite): replaced only by a whole run
            self.replaces = any(t.path != t.target and t.target.exists() for t in self.targets)
            try:
                bag = Rosbag2McapWriter(self.targets[0].path, name=Path(output_path).name)
            except OSError as exc:
                raise OutputError(f"cannot write -o {output_path}: {exc.strerror or exc}") from None
            rerun = None
            if rrd_path:
                from ..io.rerun_log import RerunLog

                rerun = RerunLog("gear_vibration_replay", self.targets[1].path, pair=pair,
                                 n_orders=settings.mesh_orders, full_rate_span=settings.rerun_full_rate_span,
                                 measured=settings.measured_output if residuals else None,
                                 residual_levels=(settings.residual_warn, settings.residual_error))
            frame = f"{pair.geometry.z1}x{pair.geometry.z2}/{settings.relief}"
            self.recorder = Recorder(twin_messages(), frame, bag=bag, rerun=rerun, residuals=residuals,
                                     bands=settings.ensemble > 1)
            for t, rt in topics.items():  # the source topics, copied as recorded
                bag.add_topic(t, rt.type_name, rt.qos, definition=rt.definition,
                              hash_string=rt.hash_string or "unknown")
        except BaseException:
            self.discard()
            self.release()
            raise

    def which(self, exc: OSError, output_path, rrd_path) -> str:
        """The option and path an OSError of a writer concerns: the .rrd's names its file
        (io.rerun_log), the MCAP writer's none."""
        if rrd_path and exc.filename is not None and Path(exc.filename) == self.targets[-1].path:
            return f"--rrd {rrd_path}"
        return f"-o {output_path}"

    def commit(self) -> None:
        self.recorder.close()
        for target in self.targets:
            target.commit()

    def discard(self) -> None:
        recorder = getattr(self, "recorder", None)
        if recorder is not None:
            with contextlib.suppress(Exception):  # a failed writer fails again on its footer
                recorder.close()
        for target in self.targets:
            target.discard()

    def release(self) -> None:
        for lock in self.locks:
            lock.release()


class _Writer:
    """Hands the computed items to the recorder: through a bounded queue to a thread of its own
    (``threaded``), or at once in the caller's thread. Items: ("raw", [(topic, log ns, CDR)]) or
    ("block", (plan, block, summary, residual, the twin's counters))."""

    def __init__(self, recorder: Recorder, threaded: bool):
        self.recorder, self.threaded = recorder, threaded
        self.queue: queue.Queue = queue.Queue(maxsize=256)
        self.failure: list[BaseException] = []  # the writer's exception, if it failed
        self.thread = threading.Thread(target=self._run, name="replay_writer", daemon=True)
        if threaded:
            self.thread.start()

    def _write(self, item) -> None:
        kind, item = item
        if kind == "raw":
            for topic, t_ns, data in item:
                self.recorder.write(topic, data, t_ns)
            return
        plan, block, summary, residual, counters = item
        self.recorder.record(plan, block, summary, residual, log_ns=int(round(plan.end * 1e9)), **counters)

    def _run(self) -> None:
        try:
            while (item := self.queue.get()) is not None:
                self._write(item)
        except BaseException as exc:  # disk full, I/O error: the main loop stops within a second
            self.failure.append(exc)
            while self.queue.get() is not None:  # keep the queue moving until the main loop has seen it
                pass

    def check(self) -> None:
        """Raise the writer's failure, if it failed."""
        if self.failure:
            raise self.failure[0]

    def put(self, item) -> None:
        """Queue an item for the writer; never blocks for good on a writer that has failed."""
        if not self.threaded:
            if item is not None:
                self._write(item)
            return
        while True:
            self.check()
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def finish(self) -> None:
        """Write what is queued, then raise the writer's failure if it had one."""
        self.put(None)
        if self.threaded:
            self.thread.join()
        self.check()

    def abandon(self) -> None:
        """After an internal error in the main loop: let the writer end."""
        if self.thread.is_alive():
            with contextlib.suppress(queue.Full):
                self.queue.put(None, timeout=1.0)
            self.thread.join(timeout=1.0)


@contextlib.contextmanager
def _second_ctrl_c_ignored():
    """A second Ctrl-C must not cut the finalization short (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _quick_gil_handover(threaded: bool):
    """The kernel releases the GIL; hand it back and forth quickly between the kernel and the
    writer thread, so that neither waits out the default 5 ms switch interval."""
    switch = sys.getswitchinterval()
    if threaded:
        sys.setswitchinterval(1e-4)
    try:
        yield
    finally:
        sys.setswitchinterval(switch)


def _compute(chunks, twin, tracker, raw: list, writer: _Writer, report: ReplayReport, *, t0: float,
             resume: Coast | None, bar, stop_requested) -> None:
    """Compute the ``chunks`` and queue, per block ending after ``t0``, the ``raw`` source
    messages recorded up to its end, then the block with its summary and residual."""
    raw_i = 0
    for plans in chunks:
        writer.check()
        if stop_requested is not None and stop_requested():
            raise KeyboardInterrupt
        if resume is not None:
            twin.resume(resume)
            resume = None
        for plan, (block, summary) in zip(plans, twin.run(plans)):
            first = raw_i
            while raw_i < len(raw) and raw[raw_i][1] * 1e-9 <= plan.end:
                raw_i += 1
            if plan.end <= t0:  # warm-up: computed, not written
                continue
            if raw_i > first:
                writer.put(("raw", raw[first:raw_i]))
            residual = tracker.add(plan, block, summary) if tracker is not None else None
            counters = dict(real_time_factor=twin.real_time_factor, overruns=0, blowups=twin.blowups)
            writer.put(("block", (plan, block, summary, residual, counters)))
            report.blocks += 1
            report.simulated += twin.block_duration
            report.add_block(block, plan.end)
            bar.update(twin.block_duration)


def predict(chunks, twin, settings: TwinSettings, raw: list, topics: dict, output_path, rrd_path,
            report: ReplayReport, *, t0: float = -math.inf, resume: Coast | None = None,
            measured_period: float | None = None, progress: bool = True, progress_total: float = 0.0,
            writer_thread: bool = True, stop_requested=None, keep_empty: bool = True) -> None:
    """Compute the planned ``chunks`` (lists of BlockPlan) and write the blocks that end after
    ``t0`` (s), with the ``raw`` source messages recorded up to each, into ``output_path`` (and
    a Rerun recording). ``resume``: start the twin there before the first block (a segment).
    Counts go into ``report``.

    ``writer_thread``: serialize and write on a thread of its own while the kernel computes the
    next chunk (a command alone on a machine: the writing costs no wall time where a core is
    free). False: write in this thread, between chunks (a Dask task, which has one core; a
    second thread would take it from the other tasks, see :func:`.fleet.replay_segments`).
    ``stop_requested``: see :func:`.replay.replay`. ``keep_empty``: False: a run that wrote
    no prediction block writes nothing (a command that exits 3 leaves an old output as it was).
    """
    from tqdm import tqdm

    tracker = build_tracker(settings, twin, measured_period) if measured_period is not None else None
    if tracker is not None:  # the condition indicators over the run (a segment's continue its report's)
        if report.indicators is None:
            report.indicators = tracker.indicators
        else:
            tracker.indicators = report.indicators
    outputs = _Outputs(output_path, rrd_path, twin.pair, settings, topics, residuals=tracker is not None)
    interrupted = finished = kept = False
    with _quick_gil_handover(writer_thread):
        writer = _Writer(outputs.recorder, writer_thread)
        try:
            try:
                bar = tqdm(total=progress_total, unit="s", desc="replay", disable=not progress,
                           bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
                _compute(chunks, twin, tracker, raw, writer, report, t0=t0, resume=resume, bar=bar,
                         stop_requested=stop_requested)
                bar.close()
            except KeyboardInterrupt:
                interrupted = True  # finalize what was written, then re-raise
            with _second_ctrl_c_ignored():
                writer.finish()
                kept = bool(report.blocks or keep_empty) and not (interrupted and outputs.replaces)
                if kept:
                    outputs.commit()
                else:
                    outputs.discard()
                finished = True
        except OSError as exc:
            raise OutputError(f"cannot write {outputs.which(exc, output_path, rrd_path)}: "
                              f"{exc.strerror or exc}") from None
        finally:
            if not finished:
                writer.abandon()
                outputs.discard()
            outputs.release()
            report.summaries = outputs.recorder.counts["summary"]
            report.residuals = outputs.recorder.counts.get("residual", 0)
    report.blowups = twin.blowups
    if hasattr(twin, "describe"):  # an ensemble: say what was asked for was run, and on which kernel
        report.ensemble = twin.describe()
    if interrupted and outputs.replaces:
        raise KeyboardInterrupt(f"replay interrupted after {report.blocks} blocks; the earlier {output_path} is kept "
                                "(a replay replaces it only when it runs to the end)")
    if interrupted and not kept:
        raise KeyboardInterrupt(f"replay interrupted before its first block; nothing was written to {output_path}")
    if interrupted:
        raise KeyboardInterrupt(f"replay interrupted after {report.blocks} blocks; {output_path} is finalized")
