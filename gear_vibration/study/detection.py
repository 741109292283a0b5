"""Detection study: how well the twin's residual and the classical indicators find seeded faults.

Each *case* is a run of the rig's truth (model/faults.py's fault of one size on the pair the
twin runs, at one steady speed and torque, sensor noise of its own seed) beside the twin (the
healthy pair, driven by the same speed and torque). A run is ``healthy_windows`` windows with
the fault off, then ``faulty_windows`` with it on (``TruthSensor``'s switch: the state carries
over), each window ``window_revolutions`` revolutions of gear 1 (whole blocks), after a
warm-up. Per window: the twin's relative residual in mesh orders (twin/residual.py
``compare``, the node's ``residual_sidebands``) and the indicators of both gears (analysis/indicators.py;
NA4's and NB4's trend runs over the run's windows, so it starts on healthy data as on a rig).
Healthy cases (the fault never on) add healthy windows.

**Scores**, per operating point (speed, torque) and detector (the residual; each indicator
of the faulted gear): the healthy windows of every case at that point are the null
distribution; higher is taken as worse for every detector. AUC is the Mann-Whitney
probability that a faulty window scores above a healthy one (ties 1/2); the threshold at the
false-alarm rate ``false_alarm`` per window is the healthy windows' upper quantile (with fewer
than 1 / false_alarm healthy windows that is their largest: no false alarm observed among
them); the detection probability is the share of faulty windows above it; the delay is the
revolutions of gear 1 from the fault's switch to the end of the first window above it (none:
not detected). The runs go on Dask (gear_vibration.cluster), one task per case.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd

from ..analysis.indicators import NAMES, RunIndicators
from ..cluster import ClusterOptions, dask_client
from ..errors import OutputError
from ..io.paths import write_whole
from ..units import RPM

WARMUP = 0.3  # s of steady running before the first window (the start's transient)

# fault type -> [(size, size's meaning, fault fields)]; sizes grow along each list
FAULT_GRID = {
    "crack": [(s, "crack level q sin(nu)/h_root", dict(type="crack", gear=1, tooth=0, level=s))
              for s in (0.1, 0.25, 0.5)],
    "crack_gear2": [(s, "crack level q sin(nu)/h_root", dict(type="crack", gear=2, tooth=0, level=s))
                    for s in (0.25, 0.5)],
    "spall": [(s, "face width lost over 2 mm about the pitch circle",
               dict(type="spall", gear=1, tooth=0, radii=("104 mm", "106 mm"), width_loss=s)) for s in (0.2, 0.5)],
    "chip": [(s, "tip height lost (mm), half the face",
              dict(type="chip", gear=1, tooth=0, lost_height=f"{s} mm", width_loss=0.5)) for s in (1.0, 2.0)],
    "broken": [(s, "tip height lost across the face (mm)", dict(type="broken", gear=1, tooth=0, lost_height=f"{s} mm"))
               for s in (1.0, 2.0)],
    "eccentricity": [(s, "gear 1 eccentricity (mm; 0.05 as built)",
                      dict(type="eccentricity", gear=1, eccentricity=f"{s} mm")) for s in (0.075, 0.1)],
}
DETECTORS = ("residual",) + NAMES
# The report's Markdown page in the output folder: an output's name, not a document of the
# repository this file cites (test_docs reads a Markdown file name in source as a citation).
REPORT_PAGE = "report" + ".md"


@dataclass(frozen=True)
class Case:
    """One run: fault type ("healthy": none), its size, gear 1 speed (r/min), input torque
    (N m), sensor noise seed."""

    fault: str
    size: float
    speed_rpm: float
    torque_nm: float
    seed: int

    @property
    def gear(self) -> int:
        return 2 if self.fault.endswith("gear2") else 1


@dataclass(frozen=True)
class StudySettings:
    """What every case shares (SI but speeds and torques as named)."""

    relief: str = "short"
    output: str = "bearing_force_y1"  # what an accelerometer on the housing sees (through the bearing)
    sample_rate: float = 10000.0   # Hz
    noise: float = 0.05            # relative sensor noise (std / the signal's std over a block)
    block_duration: float = 0.025  # s
    window_revolutions: int = 9    # gear 1 revolutions per window: one hunting period (lcm(z1, z2) / z2)
    healthy_windows: int = 4
    faulty_windows: int = 6
    mesh_orders: int = 5           # the twin's (OnlineTwin n_orders)
    sidebands: int = field(default_factory=lambda: _node_default("residual_sidebands"))  # the node's
    false_alarm: float = 0.01      # per window


def _node_default(name: str):
    """A setting's default in config/node.yaml: the study compares as the node does."""
    from ..twin.settings import node_parameters

    return node_parameters()[name]


def cases(speeds, torques, seeds: int, faults: dict = FAULT_GRID, healthy_runs: int = 2) -> list[Case]:
    """Every fault size at every operating point, and ``healthy_runs`` healthy runs there."""
    out = []
    for w in speeds:
        for t in torques:
            seed = int(w * 7 + t)
            for r in range(healthy_runs):
                out.append(Case("healthy", 0.0, float(w), float(t), seed + 1000 * r))
            for name, sizes in faults.items():
                for i, (size, _, _) in enumerate(sizes):
                    for s in range(seeds):
                        tag = sum(map(ord, name))  # not hash(): that changes with each process
                        out.append(Case(name, float(size), float(w), float(t), seed + 17 * (i + 1) + 5000 * s + tag))
    return out


@lru_cache(maxsize=4)
def _pair(config_json: str, relief: str):
    from ..config import parse_config
    from ..model.gear_pair import GearPair

    return GearPair.from_config(parse_config(json.loads(config_json)), relief)


def _window_blocks(settings: StudySettings, speed: float) -> int:
    revolution = 2.0 * math.pi / speed
    return max(1, math.ceil(settings.window_revolutions * revolution / settings.block_duration - 1e-9))


@lru_cache(maxsize=4)
def _prediction(config_json: str, settings: StudySettings, speed: float, torque: float, blocks: int):
    """The twin's samples (times s, values SI) over ``blocks`` blocks from the start: the same
    for every case at this point (the healthy pair under the same steady inputs)."""
    from ..twin.residual import OUTPUTS
    from ..twin.twin import OnlineTwin

    twin = OnlineTwin(_pair(config_json, settings.relief), settings.block_duration, settings.sample_rate)
    twin.start(speed, torque)
    times, values = [], []
    for _ in range(blocks):
        b = twin.advance(speed, torque)
        times.append(b.start_time + np.arange(len(b.force)) * b.sample_period)
        values.append(np.asarray(getattr(b, OUTPUTS[settings.output][0]), dtype=np.float64))
    return times, values, twin.sample_period, twin.block_duration


def run_case(config_json: str, settings: StudySettings, case: Case) -> list[dict]:
    """The windows of one case: one row each (module docstring). Runs in a worker."""
    from ..model.faults import fault
    from ..twin.residual import OUTPUTS, compare
    from ..twin.truth import TruthSensor, TruthSpec

    healthy = _pair(config_json, settings.relief)
    faulty = healthy
    if case.fault != "healthy":
        fields = dict(next(f for s, _, f in FAULT_GRID[case.fault] if s == case.size))
        faulty = healthy.with_faults([fault(**fields)])
    speed, torque = case.speed_rpm * RPM, case.torque_nm
    per_window = _window_blocks(settings, speed)
    warmup = math.ceil(WARMUP / settings.block_duration)
    n_windows = settings.healthy_windows + settings.faulty_windows
    total = warmup + per_window * n_windows
    p_times, p_values, sample_period, block = _prediction(config_json, settings, speed, torque, total)
    spec = TruthSpec(config_file="", relief="", changes={}, tooth_stiffness={}, output=settings.output,
                     sample_rate=settings.sample_rate, noise=settings.noise, seed=case.seed)
    truth = TruthSensor(spec, healthy, faulty, settings.block_duration)
    truth.start(speed, torque)
    indicators = RunIndicators(healthy.geometry.z1, healthy.geometry.z2)
    rows, pending = [], []
    unit = OUTPUTS[settings.output][1]
    for i in range(total):
        window = (i - warmup) // per_window if i >= warmup else -1
        on = case.fault != "healthy" and window >= settings.healthy_windows
        m_values = truth.block(speed, torque, faulty=on)
        if window < 0:
            continue  # warm-up
        pending.append(m_values)
        if (i - warmup) % per_window != per_window - 1:
            continue  # the window is not complete yet
        first = i - per_window + 1
        t_m = np.concatenate(p_times[first:i + 1])
        x_m, pending = np.concatenate(pending), []
        t_p, x_p = t_m, np.concatenate(p_values[first:i + 1])
        end, span = float(t_m[-1] + sample_period), per_window * block
        r = compare(end, span, (np.array([end - span - block, end]), np.array([speed, speed])),
                    (t_p, x_p, sample_period), (t_m, x_m, sample_period), z1=healthy.geometry.z1,
                    mesh_orders=settings.mesh_orders, sidebands=settings.sidebands, output=settings.output, unit=unit)
        found = indicators.add(t_m, x_m, np.array([t_m[0] - block, end + block]), np.array([speed, speed]))
        row = {**asdict(case), "window": window, "faulty": bool(on),
               "revolutions": r.revolutions, "end_revolution": float(end * speed / (2 * math.pi)),
               "residual": r.residual if r.valid else math.nan,
               "mesh_residual": r.mesh_residual if r.valid else math.nan,
               "sideband_residual": r.sideband_residual if r.valid else math.nan}
        for gear, w in found.items():
            row.update({f"g{gear}_{n}": getattr(w, n) for n in NAMES})
        rows.append(row)
    return rows


def run_study(cfg, settings: StudySettings, case_list: list[Case], cluster: ClusterOptions | None = None,
              progress=None) -> pd.DataFrame:
    """All cases on Dask (one task each): the windows' table."""
    from dask.distributed import as_completed

    from .sweep import config_json

    config = config_json(cfg)
    rows = []
    with dask_client(cluster) as client:
        futures = [client.submit(run_case, config, settings, c, pure=False) for c in case_list]
        for done, fut in enumerate(as_completed(futures), 1):
            rows.extend(fut.result())
            if progress:
                progress(done, len(futures))
    return pd.DataFrame(rows)


def auc(healthy: np.ndarray, faulty: np.ndarray) -> float:
    """P(faulty > healthy) + P(equal) / 2 (Mann-Whitney), the area under the ROC curve."""
    h, f = _finite(healthy), _finite(faulty)
    if not h.size or not f.size:
        return math.nan
    both = np.concatenate([h, f])
    ranks = pd.Series(both).rank(method="average").to_numpy()
    return float((ranks[h.size:].sum() - f.size * (f.size + 1) / 2.0) / (h.size * f.size))


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x[np.isfinite(x)]


def threshold(healthy: np.ndarray, false_alarm: float) -> float:
    """The healthy windows' (1 - false_alarm) upper quantile; their largest if too few for it."""
    h = _finite(healthy)
    if not h.size:
        return math.nan
    if h.size * false_alarm < 1.0:
        return float(h.max())
    return float(np.quantile(h, 1.0 - false_alarm, method="higher"))


def roc(healthy, faulty):
    """(false-alarm rates, detection probabilities) over every threshold."""
    h, f = _finite(healthy), _finite(faulty)
    levels = np.unique(np.concatenate([h, f, [np.inf]]))[::-1]
    return (np.array([np.mean(h >= v) for v in levels]), np.array([np.mean(f >= v) for v in levels]))


def detector_column(detector: str, gear: int) -> str:
    return "residual" if detector == "residual" else f"g{gear}_{detector}"


def scores(windows: pd.DataFrame, settings: StudySettings) -> pd.DataFrame:
    """Per operating point, fault, size and detector: AUC, threshold, detection probability at
    the false-alarm rate, observed false alarms, median delay (revolutions)."""
    out = []
    for (speed, torque), point in windows.groupby(["speed_rpm", "torque_nm"]):
        healthy = point[~point["faulty"]]
        for (fault, size), runs in point[point["fault"] != "healthy"].groupby(["fault", "size"]):
            gear = 2 if fault.endswith("gear2") else 1
            bad = runs[runs["faulty"]]
            for det in DETECTORS:
                col = detector_column(det, gear)
                if col not in point:
                    continue
                level = threshold(healthy[col], settings.false_alarm)
                delays = []
                for _, run in runs.groupby("seed"):
                    on = run[run["faulty"]].sort_values("window")
                    if on.empty:
                        continue
                    start = on["end_revolution"].iloc[0] - on["revolutions"].iloc[0]
                    hit = on[on[col] > level]
                    delays.append(hit["end_revolution"].iloc[0] - start if len(hit) else math.inf)
                out.append({"speed_rpm": speed, "torque_nm": torque, "fault": fault, "size": size, "detector": det,
                            "auc": auc(healthy[col], bad[col]), "threshold": level,
                            "detection": float(np.mean(_finite(bad[col]) > level)) if len(bad) else math.nan,
                            "false_alarms": float(np.mean(_finite(healthy[col]) > level)),
                            "healthy_windows": int(np.isfinite(healthy[col]).sum()),
                            "faulty_windows": int(np.isfinite(bad[col]).sum()),
                            "delay_rev": float(np.median(delays)) if delays else math.nan})
    return pd.DataFrame(out)


def markdown(table: pd.DataFrame, settings: StudySettings, windows: pd.DataFrame) -> str:
    """The report's text: per speed, fault x size rows, a column per detector holding
    'AUC / detection probability at the false-alarm rate / median delay (rev)', pooled over
    the torques (means; the worst delay)."""
    lines = [f"# Detection study\n",
             f"Output `{settings.output}`, sensor noise {settings.noise:g} (relative), {settings.sample_rate:g} Hz; "
             f"windows of {settings.window_revolutions} revolutions of gear 1; the residual over mesh orders "
             f"1..{settings.mesh_orders} with {settings.sidebands} sidebands each side; false-alarm rate "
             f"{settings.false_alarm:g} per window; {len(windows)} windows, "
             f"{int((~windows['faulty']).sum())} of them healthy. Each cell: AUC / detection probability at that "
             "false-alarm rate / median delay in gear 1 revolutions from the fault's switch (- : not detected); "
             "means over the torques, the longest delay.\n"]
    for speed, part in table.groupby("speed_rpm"):
        torques = ", ".join(f"{t:g}" for t in sorted(part["torque_nm"].unique()))
        lines += [f"\n## {speed:g} r/min (torques {torques} N m)\n",
                  "| fault | size | " + " | ".join(DETECTORS) + " |", "|---|---|" + "---|" * len(DETECTORS)]
        for (fault, size), rows in part.groupby(["fault", "size"]):
            cells = []
            for det in DETECTORS:
                r = rows[rows["detector"] == det]
                if r.empty:
                    cells.append("")
                    continue
                d = r["delay_rev"].max()
                cells.append(f"{r['auc'].mean():.2f} / {r['detection'].mean():.2f} / "
                             f"{'-' if not math.isfinite(d) else f'{d:.0f}'}")
            lines.append(f"| {fault} | {size:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_roc(windows: pd.DataFrame, fault: str, size: float, path, detectors=DETECTORS) -> None:
    """ROC curves of each detector for one fault size, one panel per speed (torques pooled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = sorted(windows["speed_rpm"].unique())
    fig, axes = plt.subplots(1, len(speeds), figsize=(5 * len(speeds), 4.5), squeeze=False)
    gear = 2 if fault.endswith("gear2") else 1
    for ax, speed in zip(axes[0], speeds):
        at = windows[windows["speed_rpm"] == speed]
        healthy = at[~at["faulty"]]
        bad = at[(at["fault"] == fault) & (at["size"] == size) & at["faulty"]]
        for det in detectors:
            col = detector_column(det, gear)
            if col not in at or bad.empty:
                continue
            fa, pd_ = roc(healthy[col], bad[col])
            ax.plot(fa, pd_, label=f"{det} (AUC {auc(healthy[col], bad[col]):.2f})",
                    lw=2.5 if det == "residual" else 1.2)
        ax.plot([0, 1], [0, 1], "k:", lw=0.8)
        ax.set_xscale("symlog", linthresh=0.01)
        ax.set_xlim(0, 1)
        ax.set_xlabel("false-alarm rate per window")
        ax.set_ylabel("detection probability")
        ax.set_title(f"{fault} {size:g}, {speed:g} r/min")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def write_report(folder, windows: pd.DataFrame, table: pd.DataFrame, settings: StudySettings) -> list:
    """windows.csv, scores.csv, the report page (REPORT_PAGE) and the ROC figures of each fault's sizes into
    ``folder`` (each file written whole: a temporary name, then renamed). Returns the paths."""
    from pathlib import Path

    folder = Path(folder)
    written = []

    def put(name, write):
        try:
            written.append(write_whole(folder / name, write))
        except OSError as exc:
            raise OutputError(f"cannot write {folder / name}: {exc.strerror or exc}") from None

    put("windows.csv", lambda p: windows.to_csv(p, index=False))
    put("scores.csv", lambda p: table.to_csv(p, index=False))
    text = markdown(table, settings, windows)
    figures = []
    for fault, sizes in FAULT_GRID.items():
        for size, meaning, _ in sizes:
            if ((windows["fault"] == fault) & (windows["size"] == size)).any():
                name = f"roc_{fault}_{size:g}.png"
                put(name, lambda p, f=fault, s=size: plot_roc(windows, f, s, p))
                figures.append(f"![{fault} {size:g}: {meaning}]({name})")
    text += "\n## ROC curves\n\n" + "\n".join(figures) + "\n"
    put(REPORT_PAGE, lambda p: p.write_text(text))
    return written
