"""Speed and torque sweeps over relief designs: one steady-state simulation per point.

Points run on a Dask cluster: a local one on all cores by default, or the scheduler at
``--scheduler tcp://host:port``. Each finished point is cached as a small JSON file keyed by
a hash of everything that determines it (configuration, relief, speed, torque, record
length), so an interrupted sweep resumes where it stopped and a repeated one is free.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis.spectrum import mesh_order_amplitudes
from ..units import RPM

N_ORDERS = 5
COLUMNS = (["relief", "speed_rpm", "torque_nm", "mean_force_n", "p2p_force_n", "dte_rms_m", "separation_fraction",
            "back_contact_fraction", "steady", "settle_time_s", "status"]
           + [f"order{k}_n" for k in range(1, N_ORDERS + 1)])


@dataclass(frozen=True)
class Point:
    """One operating point: relief design, gear 1 speed (r/min), input torque (N m)."""

    relief: str
    speed_rpm: float
    torque_nm: float


@lru_cache(maxsize=8)
def _pair(config_json: str, relief: str):
    from ..config import parse_config
    from ..model.gear_pair import GearPair

    return GearPair.from_config(parse_config(json.loads(config_json)), relief)


def config_json(cfg) -> str:
    """The configuration as canonical JSON (what a worker rebuilds the gear pair from)."""
    return json.dumps(cfg.model_dump(mode="json"), sort_keys=True)


def run_point(config: str, point: Point) -> dict:
    """Steady-state figures of one operating point (SI; forces in N). Runs in a worker."""
    from ..simulation.steady_state import simulate

    pair = _pair(config, point.relief)
    r = simulate(pair, point.speed_rpm * RPM, point.torque_nm)
    row = {"relief": point.relief, "speed_rpm": point.speed_rpm, "torque_nm": point.torque_nm,
           "steady": bool(r.steady), "settle_time_s": r.settle_time, "status": r.status}
    if r.success:
        s = r.summary
        orders = mesh_order_amplitudes(r.force, r.time[1] - r.time[0], r.mesh_frequency, N_ORDERS)
        row.update(mean_force_n=s["mean_force"], p2p_force_n=s["p2p_force"], dte_rms_m=s["dte_rms"],
                   separation_fraction=s["separation_fraction"], back_contact_fraction=s["back_contact_fraction"],
                   **{f"order{k + 1}_n": float(a) for k, a in enumerate(orders)})
    else:
        row.update({c: float("nan") for c in COLUMNS if c not in row})
    return row


def _key(config: str, point: Point) -> str:
    h = hashlib.sha256((config + json.dumps(asdict(point), sort_keys=True) + "v1").encode())
    return h.hexdigest()[:24]


def speed_points(reliefs, start: float, stop: float, step: float, torque: float) -> list[Point]:
    speeds = np.round(np.arange(start, stop + 0.5 * step, step), 6)
    return [Point(r, float(n), float(torque)) for r in reliefs for n in speeds]


def torque_points(reliefs, start: float, stop: float, step: float, speed: float) -> list[Point]:
    torques = np.round(np.arange(start, stop + 0.5 * step, step), 6)
    return [Point(r, float(speed), float(t)) for r in reliefs for t in torques]


class PointRunner:
    """Runs (configuration JSON, point) pairs on Dask through the per-point JSON cache.

    One cluster serves every batch until :meth:`close` (a sweep runs one batch; a
    calibration one per model evaluation). ``scheduler``: address of a Dask scheduler;
    default: a local cluster, started at the first point not in the cache, with one
    single-threaded worker process per core (numba's kernel is serial). ``hits`` and
    ``computed`` count the points read from the cache and run.
    """

    def __init__(self, *, scheduler: str | None = None, cache_dir: Path | None = None, workers: int | None = None):
        self.scheduler = scheduler
        self.workers = workers
        self.cache = Path(cache_dir) if cache_dir else None
        if self.cache:
            self.cache.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.computed = 0
        self._client = None
        self._cluster = None

    def _connect(self):
        from dask.distributed import Client, LocalCluster

        if self._client is None:
            if self.scheduler:
                self._client = Client(self.scheduler)
            else:
                self._cluster = LocalCluster(n_workers=self.workers or os.cpu_count() or 1, threads_per_worker=1,
                                             processes=True, dashboard_address=None)
                self._client = Client(self._cluster)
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
            futures = {client.submit(run_point, *tasks[i], pure=False): i for i in todo}
            for fut in as_completed(futures):
                i = futures[fut]
                rows[i] = row = fut.result()
                if self.cache:
                    # write then rename: a killed run leaves whole files only
                    f = self.cache / f"{_key(*tasks[i])}.json"
                    tmp = f.with_suffix(".tmp")
                    tmp.write_text(json.dumps(row))
                    os.replace(tmp, f)
                self.computed += 1
                if bar is not None:
                    bar.update(1)
        return [rows[i] for i in range(len(tasks))]

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_sweep(cfg, points: list[Point], *, scheduler: str | None = None, cache_dir: Path | None = None,
              workers: int | None = None, progress: bool = True) -> pd.DataFrame:
    """Run ``points`` (cached ones are read back), return one row per point in their order.

    ``scheduler``: address of a Dask scheduler; default: a local cluster with one
    single-threaded worker process per core (numba's kernel is serial).
    """
    from tqdm import tqdm

    config = config_json(cfg)
    with PointRunner(scheduler=scheduler, cache_dir=cache_dir, workers=workers) as runner, \
            tqdm(total=len(points), desc="sweep", unit="pt", disable=not progress) as bar:
        rows = runner.run([(config, p) for p in points], bar)
    return pd.DataFrame(rows, columns=COLUMNS)
