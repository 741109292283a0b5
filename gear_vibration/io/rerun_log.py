"""Rerun recordings of inputs and predictions, batched per block, with a default layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "time"  # the node's clock, as a timestamp (ns since the epoch)

SERIES = {
    # entity path: (label, colour)
    "inputs/speed_rpm": ("input speed (r/min)", [31, 119, 180]),
    "inputs/torque_nm": ("input torque (N m)", [255, 127, 14]),
    "mesh/force_kN": ("mesh force (kN)", [214, 39, 40]),
    "mesh/dte_um": ("DTE (um)", [44, 160, 44]),
    "mesh/stiffness_N_per_um": ("mesh stiffness (N/um)", [148, 103, 189]),
}


def blueprint() -> rrb.Blueprint:
    """Inputs on top, then mesh force, DTE and stiffness, one time series view each."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/inputs", name="Inputs: speed and torque"),
            rrb.TimeSeriesView(origin="/mesh/force_kN", name="Mesh force"),
            rrb.TimeSeriesView(origin="/mesh/dte_um", name="Dynamic transmission error"),
            rrb.TimeSeriesView(origin="/mesh/stiffness_N_per_um", name="Mesh stiffness"),
            rrb.TimeSeriesView(origin="/residual", name="Measured vs predicted, mesh orders"),
        ),
        collapse_panels=True,
    )


class RerunLog:
    """One recording, saved to ``path`` (.rrd) or streamed to a viewer at ``connect`` (gRPC URL)."""

    def __init__(self, application_id: str, path: str | Path | None = None, connect: str | None = None):
        self.rec = rr.RecordingStream(application_id)
        if connect:
            self.rec.connect_grpc(connect, default_blueprint=blueprint())
        elif path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            # no footer: memory stays flat on long runs and a killed run stays readable
            self.rec.save(path, default_blueprint=blueprint(), write_footer=False)
        for entity, (label, colour) in SERIES.items():
            self.rec.log(entity, rr.SeriesLines(names=label, colors=[colour]), static=True)

    def _send(self, entity: str, stamps_ns: np.ndarray, values: np.ndarray) -> None:
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, timestamp=np.asarray(stamps_ns, dtype="datetime64[ns]"))],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
        )

    def log_block(self, start_ns: int, sample_period: float, force, dte, stiffness) -> None:
        """One prediction block: arrays in N, m, N/m starting at ``start_ns``."""
        stamps = start_ns + np.round(np.arange(len(force)) * sample_period * 1e9).astype(np.int64)
        self._send("mesh/force_kN", stamps, np.asarray(force) / 1e3)
        self._send("mesh/dte_um", stamps, np.asarray(dte) * 1e6)
        self._send("mesh/stiffness_N_per_um", stamps, np.asarray(stiffness) / 1e6)

    def log_inputs(self, stamps_ns, speed_rad_s, torque_nm) -> None:
        self._send("inputs/speed_rpm", stamps_ns, np.asarray(speed_rad_s) * 30.0 / np.pi)
        self._send("inputs/torque_nm", stamps_ns, torque_nm)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    # -- measured vs predicted (twin/residual.py): one series per mesh order and signal ----------
    def log_residual(self, stamp_ns: int, orders, measured, predicted, residual: float, unit: str) -> None:
        """One window's mesh-order amplitudes (``unit``), measured beside predicted, and the
        relative residual; sidebands are in the message and the MCAP, not plotted."""
        if not getattr(self, "_residual_series", None):
            self._residual_series = set()
        stamps = np.asarray([stamp_ns], dtype=np.int64)
        for order, m, p in zip(orders, measured, predicted):
            if abs(order - round(order)) > 1e-9:
                continue
            k = int(round(order))
            for kind, value, colour in (("measured", m, [214, 39, 40]), ("predicted", p, [31, 119, 180])):
                entity = f"residual/order_{k}/{kind}"
                if entity not in self._residual_series:
                    self.rec.log(entity, rr.SeriesLines(names=f"mesh order {k} {kind} ({unit})", colors=[colour]),
                                 static=True)
                    self._residual_series.add(entity)
                self._send(entity, stamps, [value])
        if "residual/relative" not in self._residual_series:
            self.rec.log("residual/relative", rr.SeriesLines(names="relative residual", colors=[0, 0, 0]),
                         static=True)
            self._residual_series.add("residual/relative")
        self._send("residual/relative", stamps, [residual])
