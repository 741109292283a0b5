"""Rerun recordings of the twin: inputs, predictions, mesh orders and the gear pair in 2D.

What an engineer inspecting a run looks for, on one timeline (``time``, the node's clock):

* ``inputs/*``: shaft speed (r/min) and input torque (N m), one row per block;
* ``mesh/*``: mesh force (kN), DTE (um) and stiffness (N/um) at the output rate, drawn as
  min/max envelopes when zoomed out (a 10 kHz stiffness swinging every mesh period must not
  average into a flat band);
* ``contact/*``: the contact case per sample (0 separated, 1..5 drive side, -1..-5 back side,
  docs/model.md §4) and, per summary, the fractions of the window separated and in back contact;
* ``orders/*``: per summary, each mesh order's force amplitude over time, the latest window
  as bars, and a waterfall (order against time, colour = log amplitude) for run-ups;
* ``gear/*`` (with a gear pair): base, pitch and tip circles, the line of action with its
  active path, both gears' teeth turned to the twin's nominal angle at each block end, and
  the tooth pairs in contact with their share of the load.

Samples are buffered here and sent with ``send_columns`` once they span about a second of
recording time (``flush_span``), so the file holds about one chunk per series per second
(what the viewer's compaction aims for) and memory stays flat: nothing is kept once sent.
Sending runs on a thread of its own, so the caller's loop only appends to buffers.
A clean :meth:`RerunLog.close` writes the RRD footer (``rerun rrd verify`` checks it); a
killed process leaves the chunks written so far, readable without the footer.

The SDK's file sink does not write the file itself: it writes into a pipe, and this process
copies the pipe into the file (:class:`_PipedFile`). Rerun's own file writer, on a full disk
or /dev/full, logs Rust errors to the terminal, raises a RuntimeError on the next flush and
then hangs the recording stream for good; here a failed write is an OSError like any other
(:attr:`RerunLog.error`), and the pipe is drained on, so the SDK never sees it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import queue
import threading
import warnings
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..model.contact import contact_pairs, gear_outlines, line_of_action
from ..units import RPM

TIMELINE = "time"  # the node's clock, as a timestamp (ns since the epoch)

# entity path: (label, colour, aggregation when zoomed out)
SERIES = {
    "inputs/speed_rpm": ("input speed (r/min)", [31, 119, 180], "Average"),
    "inputs/torque_nm": ("input torque (N m)", [255, 127, 14], "Average"),
    "mesh/force_kN": ("mesh force (kN)", [214, 39, 40], "MinMax"),
    "mesh/dte_um": ("DTE (um)", [44, 160, 44], "MinMax"),
    "mesh/stiffness_N_per_um": ("mesh stiffness (N/um)", [148, 103, 189], "MinMax"),
    "contact/case": ("contact case (0 separated, <0 back side)", [90, 90, 90], "MinMax"),
    "contact/separated_pct": ("separated, % of the summary window", [214, 39, 40], "Average"),
    "contact/back_contact_pct": ("back-side contact, % of the window", [23, 190, 207], "Average"),
    # what a rig measures (analysis/measures.py): encoders, the mesh deflection, load cells
    "rig/ate_um": ("transmission error, encoders (um along the line of action)", [44, 160, 44], "MinMax"),
    "rig/deflection_um": ("elastic mesh deflection (um)", [127, 127, 127], "MinMax"),
    "rig/bearing1_x_kN": ("bearing force gear 1, x (kN)", [31, 119, 180], "MinMax"),
    "rig/bearing1_y_kN": ("bearing force gear 1, y (kN)", [174, 199, 232], "MinMax"),
    "rig/bearing2_x_kN": ("bearing force gear 2, x (kN)", [255, 127, 14], "MinMax"),
    "rig/bearing2_y_kN": ("bearing force gear 2, y (kN)", [255, 187, 120], "MinMax"),
}
# Block fields of the rig channels, with their factor from SI to the series' unit
RIG_SERIES = {"rig/ate_um": ("ate", 1e6), "rig/deflection_um": ("deflection", 1e6),
              "rig/bearing1_x_kN": ("bearing_x1", 1e-3), "rig/bearing1_y_kN": ("bearing_y1", 1e-3),
              "rig/bearing2_x_kN": ("bearing_x2", 1e-3), "rig/bearing2_y_kN": ("bearing_y2", 1e-3)}
ORDER_COLOURS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                 [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]
# the waterfall's colour scale: log10 of the amplitude in N, dark violet (100 N) to yellow (10 kN)
WATERFALL_LOG10_RANGE = (2.0, 4.0)
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
WATERFALL_ORDER_HEIGHT = 2.0  # drawn height of one mesh order, in seconds of the time axis


def blueprint(pair=None) -> rrb.Blueprint:
    """Time series on the left; the gear pair (whole and its mesh zone), the mesh orders and
    their waterfall on the right."""
    gear_views = [rrb.Spatial2DView(origin="/gear", name="Gear pair at the time cursor (mm)",
                                    overrides={"gear/contacts": rr.Points2D.from_fields(show_labels=False)})]
    if pair is not None:
        g = pair.geometry
        x, half = g.r1 * 1e3, 2.5 * g.module * 1e3  # around the pitch point
        gear_views.append(rrb.Spatial2DView(
            origin="/gear", name="Mesh zone: pairs in contact, share of the load",
            visual_bounds=rrb.VisualBounds2D(x_range=[x - half, x + half], y_range=[-half, half])))
    everything = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.cursor_relative())
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/inputs", name="Inputs: speed (r/min) and torque (N m)"),
                rrb.TimeSeriesView(origin="/mesh/force_kN", name="Mesh force (kN), min/max envelope"),
                rrb.TimeSeriesView(origin="/mesh/dte_um", name="Dynamic transmission error (um)"),
                rrb.TimeSeriesView(origin="/mesh/stiffness_N_per_um", name="Mesh stiffness (N/um)"),
                rrb.TimeSeriesView(origin="/contact", name="Contact: case, separated and back-side %",
                                   plot_legend=rrb.PlotLegend(corner="RightTop")),
                rrb.TimeSeriesView(origin="/rig", name="What a rig measures: encoders (um), bearing forces (kN)"),
                rrb.TimeSeriesView(origin="/residual", name="Measured vs predicted: mesh orders and residual"),
            ),
            rrb.Vertical(
                rrb.Horizontal(*gear_views),
                rrb.Horizontal(
                    rrb.BarChartView(origin="/orders/latest", name="Orders, latest window (kN)",
                                     plot_legend=rrb.PlotLegend(visible=False)),
                    rrb.TimeSeriesView(origin="/orders/amplitude_kN", name="Mesh order amplitudes (kN)"),
                ),
                rrb.Spatial2DView(origin="/orders/waterfall", time_ranges=[everything],
                                  name="Waterfall: order (up) against time (s), colour log amplitude"),
                row_shares=[5, 3, 3],
            ),
            column_shares=[3, 2],
        ),
        # panels folded away; the time cursor follows the data, so a finished file opens at its end
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following"),
    )


def _mm(xy) -> np.ndarray:
    """Model coordinates (m; x along the centre line, y = z cross x) to the 2D view's (mm,
    y pointing down on screen): gear 1 turns counter-clockwise on screen as in the model."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.column_stack([xy[..., 0] * 1e3, -xy[..., 1] * 1e3]) if xy.ndim > 1 else np.array([xy[0] * 1e3, -xy[1] * 1e3])


def _circle(centre, radius: float, n: int = 181) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def _viridis(u) -> np.ndarray:
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(u.astype(int), len(_VIRIDIS) - 2)
    w = (u - i)[..., None]
    return (_VIRIDIS[i] * (1 - w) + _VIRIDIS[i + 1] * w).astype(np.uint8)


class _Buffer:
    """Rows of one entity waiting to be sent: stamps (ns) and per-row component values."""

    def __init__(self):
        self.stamps: list[np.ndarray] = []
        self.rows: dict[str, list] = {}

    def add(self, stamps_ns, **components) -> None:
        self.stamps.append(np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64)))
        for name, value in components.items():
            self.rows.setdefault(name, []).append(value)

    def take(self):
        stamps, rows = np.concatenate(self.stamps), self.rows
        self.stamps, self.rows = [], {}
        return stamps, rows


class _PipedFile:
    """The file at ``path``, fed from a pipe whose write end the SDK's FileSink opens (as
    ``/dev/fd/N``): a thread copies what arrives. The first failed write (disk full) is kept
    in :attr:`error`; what arrives after it is read and dropped, so the SDK never blocks.

    The copy must keep up with the SDK's writer, which runs without the GIL: the pipe holds
    a megabyte, and each turn of the thread moves as much of it as is there with
    ``os.splice`` (in the kernel, one system call with the GIL released); a target splice
    does not take (a device) gets read and write."""

    PIPE_BYTES = 1 << 20

    def __init__(self, path: Path):
        self.path = path
        self.error: OSError | None = None
        # unbuffered: what came through the pipe is in the file at once (a killed process loses none of it)
        self.file = open(path, "wb", buffering=0)  # its own errors (permissions, a folder) raise here
        read_end, self.write_end = os.pipe()
        with contextlib.suppress(OSError, AttributeError):  # above the system's pipe-max-size: 64 KiB it is
            fcntl.fcntl(read_end, fcntl.F_SETPIPE_SZ, self.PIPE_BYTES)
        self._thread = threading.Thread(target=self._copy, args=(read_end,), name="rerun_file", daemon=True)
        self._thread.start()

    @property
    def sink_path(self) -> str:
        return f"/dev/fd/{self.write_end}"

    def sink_opened(self) -> None:
        """The SDK has opened the pipe itself (set_sinks does, before it returns): our write
        end is closed, so that the copy ends when the SDK closes its own."""
        if self.write_end is not None:
            os.close(self.write_end)
            self.write_end = None

    def _copy(self, read_end: int) -> None:
        splice = getattr(os, "splice", None)
        try:
            while True:
                if self.error is None and splice is not None:
                    try:
                        if splice(read_end, self.file.fileno(), self.PIPE_BYTES) == 0:
                            break  # the SDK closed the pipe
                        continue
                    except OSError as exc:
                        if exc.errno not in (errno.EINVAL, errno.ENOSYS):
                            self.error = exc
                            continue
                        splice = None  # a target splice does not write to: read and write
                data = os.read(read_end, self.PIPE_BYTES)
                if not data:
                    break
                if self.error is None:
                    try:
                        self.file.write(data)
                    except OSError as exc:
                        self.error = exc
        finally:
            os.close(read_end)
            try:
                self.file.close()
            except OSError as exc:
                self.error = self.error or exc

    def close(self, timeout: float = 30.0) -> None:
        """Wait for the copy to end (the SDK has closed the pipe); raise the write error, if any."""
        self.sink_opened()
        self._thread.join(timeout)
        if self.error is not None:
            raise OSError(self.error.errno, self.error.strerror, str(self.path))


class RerunLog:
    """One recording, saved to ``path`` (.rrd) and/or streamed to a viewer at ``connect``
    (gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy).

    Parameters
    ----------
    application_id : Rerun application id.
    path, connect : where the recording goes (either or both).
    pair : the GearPair, for the 2D drawing of the mesh (None: no drawing).
    n_orders : mesh orders in the summaries.
    flush_span : s of recording time buffered before the rows are sent, one chunk per entity.
    """

    def __init__(self, application_id: str, path: str | Path | None = None, connect: str | None = None,
                 pair=None, n_orders: int = 5, flush_span: float = 1.0):
        self.rec = rr.RecordingStream(application_id)
        self.pair = pair
        if pair is not None:  # compile the contact drawing now, not on the node's first block
            contact_pairs(pair, 0.0, 1.0)
        self.flush_span_ns = int(flush_span * 1e9)
        self._buffers: dict[str, _Buffer] = {}
        self._first_buffered = None
        self._waterfall_t0 = None
        self._last_summary_ns = None
        self._waterfall_ticks = 0
        self._styled: set[str] = set()  # series whose style was logged (residuals, made on demand)
        self.closed = False
        self._outbox: queue.Queue = queue.Queue(maxsize=4)  # a faster producer (the replay) waits
        self._sender = threading.Thread(target=self._send_loop, name="rerun_sender", daemon=True)
        self._sender.start()
        sinks = []
        self._file = None
        self.path = Path(path) if path is not None else None
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._file = _PipedFile(Path(path))
            sinks.append(rr.FileSink(self._file.sink_path))  # with the footer on close: an index of the chunks
        if connect:
            sinks.append(rr.GrpcSink(connect))
        # A file alone: the sender waits until each batch is written, so that a producer
        # faster than the disk (a replay, a busy machine) waits in the bounded outbox instead
        # of piling encoded chunks up in the SDK. A viewer may be away: never waited for.
        self._wait_for_file = path is not None and not connect
        try:
            if sinks:
                self.rec.set_sinks(*sinks, default_blueprint=blueprint(pair))
        finally:
            if self._file is not None:
                self._file.sink_opened()
        for entity, (label, colour, aggregation) in SERIES.items():
            self.rec.log(entity, rr.SeriesLines(names=label, colors=[colour], aggregation_policy=aggregation),
                         static=True)
        for k in range(1, n_orders + 1):
            self.rec.log(f"orders/amplitude_kN/{k}", rr.SeriesLines(names=f"order {k}",
                         colors=[ORDER_COLOURS[(k - 1) % len(ORDER_COLOURS)]]), static=True)
        self.rec.log("orders/waterfall/orders", rr.Points2D(
            [[-1.5, -k * WATERFALL_ORDER_HEIGHT] for k in range(1, n_orders + 1)], radii=0.05,
            labels=[f"order {k}" for k in range(1, n_orders + 1)]), static=True)
        if pair is not None:
            self._log_gear_pair()

    # -- what the twin produces ---------------------------------------------------------------
    def log_block(self, block, start_ns: int) -> None:
        """One twin Block (twin.twin.Block: SI arrays); ``start_ns`` is the clock time (ns since
        the epoch) of the twin's t = 0, so sample i is at start_ns + (start_time + i dt) s."""
        n = len(block.force)
        first = start_ns + int(round(block.start_time * 1e9))
        stamps = first + np.round(np.arange(n) * block.sample_period * 1e9).astype(np.int64)
        end = stamps[-1]
        self._add("mesh/force_kN", stamps, scalars=np.asarray(block.force) / 1e3)
        self._add("mesh/dte_um", stamps, scalars=np.asarray(block.dte) * 1e6)
        self._add("mesh/stiffness_N_per_um", stamps, scalars=np.asarray(block.stiffness) / 1e6)
        self._add("contact/case", stamps, scalars=np.asarray(block.case, dtype=np.float64))
        for entity, (name, factor) in RIG_SERIES.items():
            values = getattr(block, name, None)
            if values is not None and len(values) == n:
                self._add(entity, stamps, scalars=np.asarray(values) * factor)
        self._add("inputs/speed_rpm", end, scalars=np.array([block.speed / RPM]))
        self._add("inputs/torque_nm", end, scalars=np.array([block.torque]))
        if self.pair is not None:
            self._add_gear_state(end, block.angle, float(block.force[-1]))
        self._maybe_flush(end)

    def log_summary(self, summary: dict, stamp_ns: int) -> None:
        """One twin summary (OnlineTwin.summary(): SI) at clock time ``stamp_ns`` (ns)."""
        if not summary:
            return
        stamp_ns = int(stamp_ns)
        amplitudes = np.asarray(summary["orders"], dtype=np.float64)
        for k, a in enumerate(amplitudes, start=1):
            self._add(f"orders/amplitude_kN/{k}", stamp_ns, scalars=np.array([a / 1e3]))
        self._add("orders/latest", stamp_ns, values=amplitudes / 1e3)
        self._add("contact/separated_pct", stamp_ns, scalars=np.array([100.0 * summary["separation_fraction"]]))
        self._add("contact/back_contact_pct", stamp_ns, scalars=np.array([100.0 * summary["back_contact_fraction"]]))
        # waterfall: one column of boxes per summary, as wide as the time since the last one
        if self._waterfall_t0 is None:
            self._waterfall_t0 = stamp_ns - int(summary["window"] * 1e9)
        previous = self._last_summary_ns if self._last_summary_ns is not None else stamp_ns - int(summary["window"] * 1e9)
        self._last_summary_ns = stamp_ns
        x0, x1 = (previous - self._waterfall_t0) * 1e-9, (stamp_ns - self._waterfall_t0) * 1e-9
        orders = np.arange(1, len(amplitudes) + 1)
        lo, hi = WATERFALL_LOG10_RANGE
        level = (np.log10(np.maximum(amplitudes, 1e-12)) - lo) / (hi - lo)
        # one cell per order; Boxes2D draws outlines, so a box shrunk by the outline's radius r
        # with r at least half its smaller side draws as the filled cell
        # (a fifth of the smaller side larger than the cell, so that the outlines' rounded
        # corners close the grid)
        hx, hy = 0.5 * (x1 - x0), 0.5 * WATERFALL_ORDER_HEIGHT
        r = 0.65 * min(hx, hy)
        centres = np.column_stack([np.full(len(orders), 0.5 * (x0 + x1)), -orders * WATERFALL_ORDER_HEIGHT])
        half = np.tile([max(hx - 0.7 * r, 0.0), max(hy - 0.7 * r, 0.0)], (len(orders), 1))
        self._add("orders/waterfall/cells", stamp_ns, centers=centres, half_sizes=half, colors=_viridis(level),
                  radii=np.full(len(orders), r))
        tick = 5.0  # s: a time label under the waterfall every 5 s
        if math.floor(x1 / tick) > math.floor(x0 / tick) or self._waterfall_ticks == 0:
            at = math.floor(x1 / tick) * tick
            self._add("orders/waterfall/time", stamp_ns, positions=np.array([[at, 0.1 * WATERFALL_ORDER_HEIGHT]]),
                      labels=[f"{at:.0f} s"], radii=np.array([0.15]))
            self._waterfall_ticks += 1
        self._maybe_flush(stamp_ns)

    @property
    def error(self) -> OSError | None:
        """Why the .rrd file could not be written (disk full), or None."""
        return self._file.error if self._file is not None else None

    def close(self) -> None:
        """Send what is buffered, then flush and close the sinks (the file gets its footer).
        Raises OSError naming the file when it could not be written."""
        if self.closed:
            return
        self.closed = True
        self.flush()
        self._outbox.put(None)
        self._sender.join()
        self.rec.flush()
        self.rec.disconnect()
        if self._file is not None:
            self._file.close()

    # -- buffering ------------------------------------------------------------------------------
    def _add(self, entity: str, stamps_ns, **components) -> None:
        """Buffer rows at ``stamps_ns`` (ns, ascending) of ``entity``."""
        buf = self._buffers.get(entity)
        if buf is None:
            buf = self._buffers[entity] = _Buffer()
        buf.add(stamps_ns, **components)
        if self._first_buffered is None:
            self._first_buffered = int(np.ravel(stamps_ns)[0])

    def _maybe_flush(self, newest_ns: int) -> None:
        if self._first_buffered is not None and newest_ns - self._first_buffered >= self.flush_span_ns:
            self.flush()

    def flush(self) -> None:
        """Hand every buffered row to the sender thread: one chunk per entity.

        The caller (the node's twin thread) only swaps the buffers; converting and sending
        (some 20 ms a second) happen on the sender, in order."""
        batch = [(entity, *buf.take()) for entity, buf in self._buffers.items() if buf.stamps]
        self._first_buffered = None
        if batch:
            self._outbox.put(batch)

    def _send_loop(self) -> None:
        while True:
            batch = self._outbox.get()
            if batch is None:
                return
            try:
                self._send(batch)
                if self._wait_for_file:
                    self.rec.flush(timeout_sec=60.0)
            except Exception as exc:  # a recording must never stop the twin
                warnings.warn(f"Rerun: could not send {len(batch)} series: {exc}", RuntimeWarning)

    def _send(self, batch) -> None:
        for entity, stamps, rows in batch:
            if "values" in rows:
                # bar charts (a tensor per row) have no column form: logged row by row at once,
                # the SDK's batcher puts them in one chunk
                for t, values in zip(stamps, rows["values"]):
                    self.rec.set_time(TIMELINE, timestamp=np.datetime64(int(t), "ns"))
                    self.rec.log(entity, rr.BarChart(values, abscissa=np.arange(1, len(values) + 1)))
                self.rec.reset_time()
                continue
            index = [rr.TimeColumn(TIMELINE, timestamp=stamps.astype("datetime64[ns]"))]
            self.rec.send_columns(entity, indexes=index, columns=self._columns(entity, rows))

    @staticmethod
    def _columns(entity: str, rows: dict):
        if "scalars" in rows:
            return rr.Scalars.columns(scalars=np.concatenate(rows["scalars"]))
        if "centers" in rows:
            lengths = [len(c) for c in rows["centers"]]
            return rr.Boxes2D.columns(centers=np.concatenate(rows["centers"]),
                                      half_sizes=np.concatenate(rows["half_sizes"]),
                                      colors=np.concatenate(rows["colors"]),
                                      radii=np.concatenate(rows["radii"])).partition(lengths)
        if "rotation" in rows:
            return rr.Transform3D.columns(rotation_axis_angle=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=a)
                                                               for a in rows["rotation"]])
        if "positions" in rows:
            lengths = [len(p) for p in rows["positions"]]
            cols = dict(positions=np.concatenate(rows["positions"]).reshape(-1, 2),
                        labels=sum(rows["labels"], []))
            if "vectors" in rows:
                return rr.Arrows2D.columns(origins=cols["positions"],
                                           vectors=np.concatenate(rows["vectors"]).reshape(-1, 2),
                                           labels=cols["labels"]).partition(lengths)
            return rr.Points2D.columns(positions=cols["positions"], labels=cols["labels"],
                                       radii=np.concatenate(rows["radii"])).partition(lengths)
        raise KeyError(entity)

    # -- the gear pair ------------------------------------------------------------------------
    def _log_gear_pair(self) -> None:
        """The static drawing: circles, line of action, active path and zones, tooth outlines."""
        g = self.pair.geometry
        o1, o2 = np.array([0.0, 0.0]), np.array([g.nominal_center_distance, 0.0])
        self._t1, self._u = line_of_action(g)  # T1 and the direction T1 -> T2
        t2 = self._t1 + g.line_of_action * self._u
        grey, light = [150, 150, 150], [200, 200, 200]
        circles = [(o1, g.rb1, grey), (o1, g.r1, light), (o1, g.ra1, light), (o2, g.rb2, grey), (o2, g.r2, light),
                   (o2, g.ra2, light)]
        self.rec.log("gear/circles", rr.LineStrips2D([_mm(_circle(c, r)) for c, r, _ in circles],
                                                    colors=[col for *_, col in circles], radii=0.08), static=True)
        at = lambda s: self._t1 + s * self._u  # noqa: E731 (a point s m from T1)
        start, end = g.start_of_action, g.end_of_action
        single = [start + z for z in g.single_contact_zone]
        self.rec.log("gear/line_of_action", rr.LineStrips2D(
            [_mm([self._t1, t2]), _mm([at(start), at(end)]), _mm([at(single[0]), at(single[1])])],
            colors=[light, [120, 120, 120], [60, 60, 60]], radii=[0.1, 0.35, 0.6]), static=True)
        self.rec.log("gear/centres", rr.Points2D(_mm(np.array([o1, o2, self._t1, t2])), radii=0.6,
                                                 labels=["O1", "O2", "T1", "T2"], colors=grey), static=True)
        # tooth outlines in each gear's frame; each frame turns with the nominal angle
        self.rec.log("gear/pinion", rr.Transform3D(translation=[0.0, 0.0, 0.0]), static=True)
        self.rec.log("gear/wheel", rr.Transform3D(translation=[*_mm(o2), 0.0]), static=True)
        pinion, wheel = gear_outlines(g)
        for name, outline, rf, col in (("pinion", pinion, g.rf1, [31, 119, 180]),
                                       ("wheel", wheel, g.rf2, [255, 127, 14])):
            # gear/<name> places the gear (static), gear/<name>/turn turns it (per block)
            self.rec.log(f"gear/{name}/turn/teeth", rr.LineStrips2D([_mm(outline)], colors=[col], radii=0.12),
                         static=True)
            self.rec.log(f"gear/{name}/turn/mark", rr.LineStrips2D([_mm([[0.0, 0.0], [rf * 0.9, 0.0]])],
                                                                   colors=[col], radii=0.4), static=True)

    def _add_gear_state(self, stamp_ns: int, angle: float, force: float) -> None:
        """The gears turned to ``angle`` (gear 1, rad) and the pairs in contact under ``force`` (N)."""
        g = self.pair.geometry
        # the view's y points down, so a counter-clockwise model rotation is negative there
        self._add("gear/pinion/turn", stamp_ns, rotation=-angle)
        self._add("gear/wheel/turn", stamp_ns, rotation=angle * g.z1 / g.z2)
        contact = contact_pairs(self.pair, angle, force)
        positions, shares = contact.positions, contact.shares
        points = _mm(np.array([self._t1 + s * self._u for s in positions]).reshape(-1, 2))
        if force > 0:
            labels = [f"{100 * sh:.0f} % of {force / 1e3:.1f} kN" for sh in shares]
        else:
            state = "separated" if force == 0 else f"back-side contact, {force / 1e3:.1f} kN"
            labels = [state] * len(positions)
        # the load on gear 2's tooth, along the line of action, 10 mm for the whole mesh force
        vectors = np.array([_mm(self._u * 0.010 * sh) for sh in shares]).reshape(-1, 2)
        self._add("gear/contacts", stamp_ns, positions=points, labels=labels, radii=0.3 + 1.2 * shares)
        self._add("gear/loads", stamp_ns, positions=points, vectors=vectors, labels=[""] * len(points))

    # -- measured vs predicted (twin/residual.py): one series per mesh order and signal ----------
    def log_residual(self, stamp_ns: int, orders, measured, predicted, residual: float, unit: str) -> None:
        """One window's mesh-order amplitudes (``unit``), measured beside predicted, and the
        relative residual; sidebands are in the message and the MCAP, not plotted."""
        stamp_ns = int(stamp_ns)
        for order, m, p in zip(orders, measured, predicted):
            if abs(order - round(order)) > 1e-9:
                continue
            k = int(round(order))
            for kind, value, colour in (("measured", m, [214, 39, 40]), ("predicted", p, [31, 119, 180])):
                entity = f"residual/order_{k}/{kind}"
                self._style_once(entity, f"mesh order {k} {kind} ({unit})", colour)
                self._add(entity, stamp_ns, scalars=np.array([value]))
        self._style_once("residual/relative", "relative residual", [0, 0, 0])
        self._add("residual/relative", stamp_ns, scalars=np.array([residual]))
        self._maybe_flush(stamp_ns)

    def _style_once(self, entity: str, name: str, colour) -> None:
        if entity not in self._styled:
            self.rec.log(entity, rr.SeriesLines(names=name, colors=[colour]), static=True)
            self._styled.add(entity)
