"""Offline replay: the node's predictions from recorded telemetry (rosbag2 MCAP), faster than real time.

The recorded timeline is the messages' log (receive) time, as the live node sees it. The
replay does what the node does, block by block: before block k (ending at t0 + (k+1) B) it
takes every input recorded up to that time through the same input gate, then advances the
same twin with the latest accepted speed and torque. Inputs are decoded from the bag's own
ros2msg schemas, so no message package is needed for them.

Recording defects, as ``--help`` states:

* out-of-order stamps (a log time earlier than the previous one on its topic) are put in
  time order and counted;
* duplicates (a second sample on a topic at the same log time) replace the first, counted;
* gaps (no input for longer than ``max_gap``) are bridged by holding the last values
  (``gap=hold``, what the node does) or end the segment (``gap=restart``): the twin restarts
  from static equilibrium at the next input; either way counted. A hold never outlasts
  ``max_hold``: beyond it the twin restarts at the next input (a day's gap costs nothing).

After the last input the node went on holding it until it was stopped; the replay does too,
up to the end of the recording (:func:`.recording.recording_end`: a node's own bag ends with
its last prediction block), so that a node's recording replays into as many blocks and
summaries as the node recorded.

Files: the input may be an MCAP file (a damaged or cut-off one is read as far as its bytes
and its chunk index allow, with a warning), a rosbag2 bag folder or a .db3 file. No output may be the input or another
output; the MCAP (and .rrd) are written beside their targets and renamed at the end, so a
failed run leaves nothing under the final names. A failing writer (disk full) stops the
replay within a second; Ctrl-C finalizes what was written and re-raises KeyboardInterrupt.
"""

from __future__ import annotations

from ..twin.twin import build_twin
from .predict import predict
from .recording import (Source, check_outputs, gear_pair, planned_in_chunks, read_recording, recording_end,
                        replay_options)
from .report import ReplayReport
from .segments import plan_segments, replay_segment


def replay(input_path, output_path, *, speed: Source, torque: Source, speed_unit: str = "rpm",
           torque_unit: str = "N*m", rrd_path=None, config_path=None, progress: bool = True,
           window: tuple[float, float] | None = None, warmup: float | None = None,
           measured: Source | None = None, measured_period_field: str | None = None,
           measured_sample_period: float | None = None, measured_unit: str | None = None,
           measured_gain: float | None = None, writer_thread: bool = True, stop_requested=None,
           **settings) -> ReplayReport:
    """Replay ``input_path`` (rosbag2 .mcap, bag folder or .db3) into ``output_path``
    (``*.mcap``: one file; any other path: a new bag folder, see io.bag.bag_layout); returns
    the counts.

    ``window`` (t0, t1), log times in s: replay only the blocks that end in (t0, t1], a segment
    of a long recording (:func:`plan_segments`, :func:`replay_segment`). The timeline still
    runs from the recording's start (without the kernel, so the blocks and the mesh phase are
    the serial replay's); the kernel starts ``warmup`` s before t0 (default
    :func:`.segments.default_warmup`) from static equilibrium, and the blocks of the warm-up are not
    written.

    ``measured``: the measured vibration signal's topic and field, compared with the twin as
    the node does (residuals on /gear_vibration/residual); ``measured_*`` default, like the
    settings, from ``config/node.yaml``.

    ``writer_thread``: write on a thread of its own, and an ensemble's members compute on one
    (False in a Dask task: see :func:`.predict.predict`).
    ``stop_requested``: called between chunks; True stops the replay as a Ctrl-C does (what was
    written is finalized, then KeyboardInterrupt): how a Dask task hears of the user's Ctrl-C.

    ``settings``: any field of :class:`~gear_vibration.twin.settings.TwinSettings` in SI
    (``relief``, ``block_rate``, ``gap``, ``max_gap``, ``max_speed`` in rad/s, ...); the rest
    default from ``config/node.yaml``, as for the node.
    """
    import time as _time

    wall0 = _time.perf_counter()
    reading = dict(speed=speed, torque=torque, speed_unit=speed_unit, torque_unit=torque_unit,
                   config_path=config_path, measured=measured, measured_period_field=measured_period_field,
                   measured_sample_period=measured_sample_period, measured_unit=measured_unit,
                   measured_gain=measured_gain, **settings)
    if window is not None:
        check_outputs(input_path, config_path, output_path, rrd_path)
        segment = next(plan_segments(input_path, [window], warmup=warmup, **reading))
        report, _ = replay_segment(segment, output_path, rrd_path=rrd_path, progress=progress,
                                   writer_thread=writer_thread, stop_requested=stop_requested)
        report.wall = _time.perf_counter() - wall0
        return report
    settings, measured_reader = replay_options(settings, measured, measured_period_field, measured_sample_period,
                                               measured_unit, measured_gain)
    report = ReplayReport(output=str(output_path))
    check_outputs(input_path, config_path, output_path, rrd_path)
    recording = read_recording(input_path, speed, torque, speed_unit, torque_unit, measured, measured_reader, report)
    pair = gear_pair(config_path, settings.relief)
    twin, timeline = build_twin(pair, settings, threaded=writer_thread)
    chunk = max(1, int(round(1.0 / twin.block_duration)))  # about 1 s of simulated time per kernel call
    # after the last input, the node's hold up to where the recording ends (recording_end)
    hold_until = recording_end(input_path, look_back=settings.max_hold + 1.0)
    first, last = recording.times[0] * 1e-9, recording.times[-1] * 1e-9
    span = float(max(last, min(hold_until, last + settings.max_hold)) - first) + twin.block_duration
    predict(planned_in_chunks(timeline, [recording], chunk, report, hold_until), twin, settings, recording.raw,
            recording.topics, output_path, rrd_path, report,
            measured_period=measured_reader.sample_period if measured_reader else None,
            progress=progress, progress_total=span, writer_thread=writer_thread, stop_requested=stop_requested,
            keep_empty=False)
    report.rejected = dict(timeline.gate.rejected)
    report.gaps, report.restarts = timeline.counters.gaps, timeline.counters.restarts
    report.hold_limits = timeline.counters.hold_limits
    report.wall = _time.perf_counter() - wall0
    return report
