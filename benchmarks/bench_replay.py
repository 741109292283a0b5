"""Replay throughput: simulated seconds per wall second (default 4000 r/min), serial and on Dask.

Run: ``tools/run python benchmarks/bench_replay.py [--seconds 60] [--fleet 10]``. Writes a
synthetic rig bag (Float64 speed and torque at 200 Hz, plus unrelated topics), replays it with
the node's settings (40 blocks/s, 10 kHz output, relief short) into MCAP, and prints, from
this one run: the throughput of the replay (kernel and stiffness tables already loaded, as in
a worker that has replayed before) and of it less a replay's fixed start-up (config, twin,
opening the files: a 0.2 s replay's wall time); the twin alone; the same
bag in ``--segments`` time segments on one local Dask worker and on two (their ratio); and a
folder of ``--fleet`` bags on two local workers.

``--steps-per-mesh-period N`` replays with a copy of config/gear_pair.yaml whose
``solver.steps_per_mesh_period`` is N (default 64): the step, hence the kernel's cost per
simulated second, is the mesh period at max_speed over N (docs/model.md §5.2,
for what a coarser step costs in accuracy).
"""

import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # the test-only bag writer

from gear_vibration.arguments import Parser, number  # noqa: E402
from gear_vibration.replay.recording import Source  # noqa: E402
from gear_vibration.replay.replay import replay  # noqa: E402
from support.telemetry import write_rig_bag  # noqa: E402


def main() -> None:
    ap = Parser(prog="bench_replay.py")
    # at least 10 s: the figures are rates after a start-up of about a second
    ap.add_argument("--seconds", type=number(10, 86400, unit="s"), default=60.0, help="length of the long bag (s)")
    ap.add_argument("--fleet", type=number(1, 1000, integer=True), default=10,
                    help="bags in the fleet folder (each --seconds / 5 long)")
    ap.add_argument("--segments", type=number(1, 1024, integer=True), default=4,
                    help="time segments of the long bag on the Dask workers")
    ap.add_argument("--rpm", type=number(100, 10000, unit="r/min"), default=4000.0,
                    help="constant speed of the bags (r/min); the step and the kernel's cost do not depend on it, but "
                    "whether cold-started segments need replaying again does")
    ap.add_argument("--torque", type=number(0, 20000, unit="N m", low_open=True), default=2500.0,
                    help="constant input torque of the bags (N m)")
    ap.add_argument("--steps-per-mesh-period", type=number(16, 10000, integer=True), default=None,
                    help="solver.steps_per_mesh_period of the replayed configuration (default: config/gear_pair.yaml's)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    try:
        run(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(args, tmp: Path) -> None:
    bag, short, pair, src = _serial_figures(args, tmp)
    _dask_figures(args, tmp, bag, short, pair, src)


def _serial_figures(args, tmp: Path):
    """The serial replay against the twin alone, in one run; the bags, pair and options used."""
    config_path = None
    if args.steps_per_mesh_period is not None:
        import yaml

        from gear_vibration.config import DEFAULT_CONFIG

        data = yaml.safe_load(DEFAULT_CONFIG.read_text())
        data["solver"]["steps_per_mesh_period"] = args.steps_per_mesh_period
        config_path = tmp / "gear_pair.yaml"
        config_path.write_text(yaml.safe_dump(data))
    rpm, torque = args.rpm, args.torque
    bag = write_rig_bag(tmp / "rig.mcap", lambda t: rpm, lambda t: torque, args.seconds)
    short = write_rig_bag(tmp / "short.mcap", lambda t: rpm, lambda t: torque, 0.2)
    src = dict(speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"), progress=False,
               config_path=config_path)
    replay(short, tmp / "short_cold.mcap", **src)  # numba's cache and the pair's tables loaded, once
    t0 = time.perf_counter()
    replay(short, tmp / "short_out.mcap", **src)  # a replay's own start-up (config, reading, twin) and 0.2 s
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = replay(bag, tmp / "out.mcap", **src)
    wall = time.perf_counter() - t0
    # the twin alone (no MCAP, no decoding), the same blocks, in the same run: the ceiling
    import numpy as np

    from gear_vibration.config import load_config
    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.twin.twin import OnlineTwin

    pair = GearPair.from_config(load_config(config_path), relief="short")
    twin = OnlineTwin(pair, 1 / 40, 10000.0)
    t0 = time.perf_counter()
    for _ in range(report.blocks):
        twin.advance(rpm * np.pi / 30, torque)
    alone = twin.time / (time.perf_counter() - t0)
    mesh_step = 2.0 * np.pi / (pair.config.solver.max_speed * pair.geometry.z1) / pair.config.solver.steps_per_mesh_period
    limit = " (the modal limit: finer than the mesh period's share)" if pair.dt < 0.999 * mesh_step else ""
    print(f"replay of {report.simulated:.1f} s at {rpm:g} r/min, {torque:g} N m (relief short), {report.blocks} blocks "
          f"-> MCAP; RK4 step {pair.dt * 1e6:.2f} us{limit}")
    print(f"  replay        : {wall:.2f} s wall, {report.simulated / wall:.1f} simulated s per wall s")
    print(f"  less start-up : {report.simulated / max(wall - startup, 1e-9):.1f} simulated s per wall s "
          f"(start-up {startup:.2f} s)")
    print(f"  twin alone    : {alone:.1f} simulated s per wall s (same blocks, no files): the loop runs at "
          f"{report.simulated / max(wall - startup, 1e-9) / alone:.2f} of it")
    return bag, short, pair, src


def _cpu_seconds() -> float:
    """CPU time (s) of this process and every process below it (scheduler, nannies, workers)."""
    import psutil

    total = 0.0
    for proc in [psutil.Process()] + psutil.Process().children(recursive=True):
        try:
            times = proc.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += times.user + times.system
    return total


def _dask_figures(args, tmp: Path, bag: Path, short: Path, pair, src: dict) -> None:
    """Segmented replays on one and two local workers, and a fleet of bags on two."""
    from dask.distributed import LocalCluster

    from gear_vibration.cluster import ClusterOptions
    from gear_vibration.replay.fleet import replay_many, replay_segments

    src = {k: v for k, v in src.items() if k != "progress"}
    rpm, torque = args.rpm, args.torque
    folder = tmp / "fleet"
    folder.mkdir()
    for k in range(args.fleet):
        write_rig_bag(folder / f"rig{k:02d}.mcap", lambda t: rpm, lambda t: torque, args.seconds / 5,
                      start_ns=(1_700_000_000 + 1000 * k) * 10**9)
    from gear_vibration.replay.segments import default_warmup

    print(f"  segments start {default_warmup(pair):.3f} s early (warm-up from the damped "
          "modes), so each computes that much more than its share")
    rates = {}
    for workers in (1, 2):
        # A cluster started and warmed first (workers up, kernel loaded from numba's cache by a
        # short replay), so that the figures are the replay's throughput; the start-up is
        # printed on its own (a fleet replay pays it once).
        t0 = time.perf_counter()
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as lc:
            options = ClusterOptions(scheduler=lc.scheduler_address)
            replay_segments(short, tmp / f"warm{workers}", workers, cluster=options, progress=False, **src)
            started = time.perf_counter() - t0
            t0, cpu0 = time.perf_counter(), _cpu_seconds()
            segs = replay_segments(bag, tmp / f"segments{workers}", args.segments, cluster=options, progress=False,
                                   **src)
            wall_s, cpu_s = time.perf_counter() - t0, _cpu_seconds() - cpu0
            rates[workers] = segs["simulated_s"].sum() / wall_s
            if segs["repaired"].any():
                print(f"  ({int(segs['repaired'].sum())} of {args.segments} segments settled on another response than "
                      "the recording's and were replayed again from their predecessor's state, in turn)")
            # cores busy: CPU seconds of all the processes per wall second. One worker's kernel
            # keeps one core busy; its writer thread, the client's reading and planning and the
            # scheduler run on the other core for free, which two workers must share with kernels.
            print(f"  {args.segments} segments on {workers} local worker{'s' if workers > 1 else ''}: "
                  f"{rates[workers]:.1f} simulated s per wall s ({wall_s:.2f} s wall, {cpu_s / wall_s:.2f} cores busy, "
                  f"{cpu_s / segs['simulated_s'].sum():.3f} CPU s per simulated s; cluster start-up {started:.1f} s "
                  "apart)")
            if workers == 2:
                print(f"  two workers / one: {rates[2] / rates[1]:.2f} x")
                t0 = time.perf_counter()
                table = replay_many([folder], tmp / "fleet_out", cluster=options, progress=False, **src)
                wall3 = time.perf_counter() - t0
                print(f"  {args.fleet} bags ({table['simulated_s'].sum():.0f} s of telemetry) on two local workers: "
                      f"{wall3:.1f} s wall, {table['simulated_s'].sum() / wall3:.1f} simulated s per wall s")


if __name__ == "__main__":
    main()
