"""Speed and torque sweeps over relief designs: one steady-state simulation per point.

Points run on a Dask cluster: a local one on all cores by default, or the scheduler at
``--scheduler tcp://host:port``. A task takes a batch of points and runs them on the
lane-batched kernel (simulation.steady_state.simulate_many: LANES points in lockstep on one
core), equal to one simulation per point to rounding. Each finished point is cached as a
small JSON file keyed by a hash of everything that determines it (configuration, relief,
speed, torque, record length), so an interrupted sweep resumes where it stopped and a
repeated one is free.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import threading
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis.measures import RIG_CHANNELS, channel_orders
from ..cluster import ClusterOptions, dask_client
from ..errors import OutputError, UserError
from ..io.paths import write_whole
from ..units import RPM

N_ORDERS = 5
# What a rig measures, besides the mesh force: column stem and SI unit of each channel.
RIG_COLUMNS = {name: (name, unit.lower()) for name, (_, unit) in RIG_CHANNELS.items() if name != "force"}
COLUMNS = (["relief", "speed_rpm", "torque_nm", "mean_force_n", "p2p_force_n", "dte_rms_m", "separation_fraction",
            "back_contact_fraction", "steady", "settle_time_s", "status"]
           + [f"order{k}_n" for k in range(1, N_ORDERS + 1)]
           + [f"{stem}_p2p_{unit}" for stem, unit in RIG_COLUMNS.values()]
           + ["ate_rms_m"]
           + [f"{stem}_order{k}_{unit}" for stem, unit in RIG_COLUMNS.values() for k in range(1, N_ORDERS + 1)])


@dataclass(frozen=True)
class Point:
    """One operating point: relief design, gear 1 speed (r/min), input torque (N m)."""

    relief: str
    speed_rpm: float
    torque_nm: float


@lru_cache(maxsize=64)  # a batch holds points of many configurations (a calibration's Jacobian, its screening)
def _pair(config_json: str, relief: str):
    from ..config import parse_config
    from ..model.gear_pair import GearPair

    return GearPair.from_config(parse_config(json.loads(config_json)), relief)


def config_json(cfg) -> str:
    """The configuration as canonical JSON (what a worker rebuilds the gear pair from)."""
    data = cfg.model_dump(mode="json")
    if not data.get("faults"):
        data.pop("faults", None)  # a healthy pair keeps the cache keys it had before faults existed
    return json.dumps(data, sort_keys=True)


def run_point(config: str, point: Point) -> dict:
    """Steady-state figures of one operating point (SI; forces in N), by the single-pair kernel."""
    from ..simulation.steady_state import simulate

    return _row(point, simulate(_pair(config, point.relief), point.speed_rpm * RPM, point.torque_nm))


def run_points(tasks: list[tuple[str, Point]], stop=None) -> list[dict]:
    """:func:`run_point` of each (configuration JSON, point), by the lane-batched kernel
    (LANES points at a time in lockstep; a pair it does not model runs alone). Runs in a worker;
    ``stop``: see simulate_many."""
    from ..simulation.steady_state import simulate_many

    return simulate_many([(_pair(config, p.relief), p.speed_rpm * RPM, p.torque_nm) for config, p in tasks],
                         finish=lambda i, result: _row(tasks[i][1], result), stop=stop)


def _row(point: Point, r) -> dict:
    """The sweep's row of the steady-state simulation ``r`` of ``point``."""
    row = {"relief": point.relief, "speed_rpm": point.speed_rpm, "torque_nm": point.torque_nm,
           "steady": bool(r.steady), "settle_time_s": r.settle_time, "status": r.status}
    if r.success:
        s = r.summary
        orders = channel_orders(r.channels(), r.time[1] - r.time[0], r.mesh_frequency, N_ORDERS)
        row.update(mean_force_n=s["mean_force"], p2p_force_n=s["p2p_force"], dte_rms_m=s["dte_rms"],
                   separation_fraction=s["separation_fraction"], back_contact_fraction=s["back_contact_fraction"],
                   ate_rms_m=s["ate_rms"],
                   **{f"order{k + 1}_n": float(a) for k, a in enumerate(orders["force"])})
        for name, (stem, unit) in RIG_COLUMNS.items():
            row[f"{stem}_p2p_{unit}"] = s[f"{name}_p2p"]
            row.update({f"{stem}_order{k + 1}_{unit}": float(a) for k, a in enumerate(orders[name])})
    else:
        row.update({c: float("nan") for c in COLUMNS if c not in row})
    return row


def _key(config: str, point: Point) -> str:
    h = hashlib.sha256((config + json.dumps(asdict(point), sort_keys=True) + "v4").encode())  # v4: settled by the state's return
    return h.hexdigest()[:24]


def speed_points(reliefs, start: float, stop: float, step: float, torque: float) -> list[Point]:
    speeds = np.round(np.arange(start, stop + 0.5 * step, step), 6)
    return [Point(r, float(n), float(torque)) for r in reliefs for n in speeds]


def torque_points(reliefs, start: float, stop: float, step: float, speed: float) -> list[Point]:
    torques = np.round(np.arange(start, stop + 0.5 * step, step), 6)
    return [Point(r, float(speed), float(t)) for r in reliefs for t in torques]


@dataclass
class _Refused:
    """What a point's task returns for a refusal of its own (a UserError: a speed whose
    window would not fit in memory), instead of raising it: a raising task makes its worker
    log "Compute Failed" with the traceback before the command's one line."""

    error: Exception


# Set when a PointRunner closes: the batches still running in its local worker's threads (which
# cannot be killed, unlike worker processes) stop within a fraction of a second (a Ctrl-C).
_STOP_THREADS = threading.Event()


def _run_points_refusing(tasks: list[tuple[str, Point]]):
    try:
        return run_points(tasks, stop=_STOP_THREADS.is_set)
    except UserError as exc:
        return _Refused(exc)


def _batches(tasks: list[tuple[str, Point]], todo: list[int], workers: int) -> list[list[int]]:
    """The points ``todo`` (indices into ``tasks``) in batches of like cost, the costliest first:
    a batch's lanes run in lockstep and a batch lasts as long as its longest point, so points
    of one speed (a window is a fixed number of mesh periods: its steps go as 1 / speed) go
    together, slowest first, standstill last. Enough batches to keep every worker busy, at most
    two lane loads each (a killed run loses at most that much of each worker's work)."""
    from ..simulation.lanes import LANES

    order = sorted(todo, key=lambda i: (tasks[i][1].speed_rpm <= 0.0, tasks[i][1].speed_rpm))
    size = max(1, min(2 * LANES, math.ceil(len(order) / max(workers, 1))))
    return [order[k:k + size] for k in range(0, len(order), size)]


class PointRunner:
    """Runs (configuration JSON, point) pairs on Dask through the per-point JSON cache.

    One cluster serves every batch until :meth:`close` (a sweep runs one batch; a
    calibration one per model evaluation). Where: ``cluster`` (gear_vibration.cluster: local,
    tcp:// or tls://) or a ``scheduler`` address; default: a local cluster, started at the
    first point not in the cache, of ``workers`` worker processes, one per core (numba's
    kernel is serial), or with ``threads`` threads of one worker in this process: for points
    of a few configurations (a sweep, the report), whose time is in the kernel, which releases
    the GIL. Not for a calibration or a relief optimisation: each evaluation builds new gear
    pairs (stiffness tables, modes), Python's work, and two threads waiting on each other's
    GIL made a calibration take twice as long. ``hits`` and
    ``computed`` count the points read from the cache and run.
    """

    def __init__(self, *, scheduler: str | None = None, cache_dir: Path | None = None, workers: int | None = None,
                 cluster: ClusterOptions | None = None, threads: bool = False):
        self.cluster = cluster or ClusterOptions(scheduler=scheduler, workers=workers)
        self.threads = threads
        self.cache = Path(cache_dir) if cache_dir else None
        if self.cache:
            self.cache.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.computed = 0
        self._client = None
        self._connection = contextlib.ExitStack()

    def _connect(self):
        if self._client is None:
            _STOP_THREADS.clear()
            self._client = self._connection.enter_context(dask_client(self.cluster, threads=self.threads))
        return self._client

    def run(self, tasks: list[tuple[str, Point]], bar=None) -> list[dict]:
        """Rows of ``tasks`` in their order; ``bar`` (tqdm) advances by one per point."""
        from dask.distributed import as_completed

        rows: dict[int, dict] = {}
        todo = []
        for i, (config, p) in enumerate(tasks):
            f = self.cache / f"{_key(config, p)}.json" if self.cache else None
            if f is not None and f.exists():
                rows[i] = json.loads(f.read_text())
            else:
                todo.append(i)
        self.hits += len(rows)
        if bar is not None and rows:
            bar.update(len(rows))
        if todo:
            client = self._connect()
            workers = sum(client.nthreads().values())
            futures = {client.submit(_run_points_refusing, [tasks[i] for i in batch], pure=False): batch
                       for batch in _batches(tasks, todo, workers)}
            for fut in as_completed(futures):
                batch = futures[fut]
                result = fut.result()
                if isinstance(result, _Refused):  # raised here, in one line, not as a worker's "Compute Failed"
                    raise result.error
                for i, row in zip(batch, result):
                    rows[i] = row
                    self._store(tasks[i], row)
                self.computed += len(batch)
                if bar is not None:
                    bar.update(len(batch))
        return [rows[i] for i in range(len(tasks))]

    def _store(self, task: tuple[str, Point], row: dict) -> None:
        if self.cache:  # whole files only, even if killed; a full disk named as the cache's
            try:
                write_whole(self.cache / f"{_key(*task)}.json", lambda path: path.write_text(json.dumps(row)))
            except OSError as exc:
                raise OutputError(f"cannot write the cache --cache {self.cache}: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self._client is not None:
            _STOP_THREADS.set()  # what still runs is not wanted (an interrupted run); nothing else runs
        self._connection.close()
        self._client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_sweep(cfg, points: list[Point], *, scheduler: str | None = None, cache_dir: Path | None = None,
              workers: int | None = None, progress: bool = True, cluster: ClusterOptions | None = None) -> pd.DataFrame:
    """Run ``points`` (cached ones are read back), return one row per point in their order.

    Where: ``cluster`` (see :mod:`gear_vibration.cluster`: local, tcp:// or tls:// with
    certificates), or just a ``scheduler`` address; default: a local cluster of ``workers``
    threads of one worker in this process, one per core (:class:`PointRunner`).
    """
    return run_tasks([(cfg, p) for p in points], scheduler=scheduler, cache_dir=cache_dir, workers=workers,
                     progress=progress, cluster=cluster)


def run_tasks(tasks: list, *, scheduler: str | None = None, cache_dir: Path | None = None,
              workers: int | None = None, progress: bool = True, desc: str = "sweep",
              cluster: ClusterOptions | None = None) -> pd.DataFrame:
    """Run (configuration, point) tasks on one Dask cluster, cached like :func:`run_sweep`:
    a sweep over several configurations (the sensitivity study) in one go."""
    from tqdm import tqdm

    configs = {}
    jobs = []
    for cfg, p in tasks:
        key = id(cfg)
        if key not in configs:
            configs[key] = config_json(cfg)
        jobs.append((configs[key], p))
    with PointRunner(scheduler=scheduler, cache_dir=cache_dir, workers=workers, cluster=cluster,
                     threads=True) as runner, tqdm(total=len(jobs), desc=desc, unit="pt", disable=not progress) as bar:
        rows = runner.run(jobs, bar)
    return pd.DataFrame(rows, columns=COLUMNS)
