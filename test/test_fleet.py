"""Replay at scale: time segments of one recording in parallel, many recordings on Dask."""

import numpy as np
import pandas as pd
import pytest
from rclpy.serialization import deserialize_message

from gear_vibration.cluster import ClusterOptions
from gear_vibration.io.bag import iter_raw, recorded_time_range_ns
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.replay.fleet import expand_inputs, replay_many, replay_segments, segment_windows
from gear_vibration.replay.recording import Source, read_range
from gear_vibration.replay.replay import replay
from gear_vibration.replay.segments import default_warmup, plan_segments, replay_segment
from support.telemetry import write_rig_bag

SOURCES = dict(speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"))


def _blocks(path) -> dict:
    from gear_vibration_msgs.msg import MeshPredictionBlock

    out = {}
    for _, _, data in iter_raw(path, ["/gear_vibration/prediction"]):
        msg = deserialize_message(data, MeshPredictionBlock)
        out[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = np.asarray(msg.mesh_force)
    return out


def _runup(tmp_path, name="runup.mcap", duration=3.0, start_ns=1_700_000_000 * 10**9):
    # a run-up through resonances with a torque step: the hardest case for a cold start
    return write_rig_bag(tmp_path / name, lambda t: 1500.0 + 1000.0 * t, lambda t: 2000.0 if t < 1.7 else 2600.0,
                         duration, start_ns=start_ns)


def test_warmup_follows_from_the_slowest_damped_mode():
    pair = GearPair.from_config(relief="short")
    from gear_vibration.model.modal import modal_analysis

    sigma = np.sort(-modal_analysis(pair).eigenvalues.real)
    slowest = sigma[sigma > 1.0][0]  # the torsional rigid-body pair sits at ~0
    assert default_warmup(pair) == pytest.approx(np.log(1e3) / slowest, rel=1e-12)
    assert 0.01 < default_warmup(pair) < 0.5  # tens of milliseconds: a few blocks, not seconds


def test_segments_equal_the_serial_replay_after_their_warm_up(tmp_path):
    """Each segment starts cold (static equilibrium) a warm-up before its window; after it,
    every block's mean and peak-to-peak force match the serial replay within 0.5 %."""
    bag = _runup(tmp_path)
    serial = _blocks(replay(bag, tmp_path / "serial.mcap", progress=False, **SOURCES).output)
    windows = segment_windows(bag, 3)
    seen = {}
    for k, window in enumerate(windows):
        report = replay(bag, tmp_path / f"seg{k}.mcap", window=window, progress=False, **SOURCES)
        seen.update(_blocks(report.output))
    assert seen.keys() == serial.keys()  # the same blocks, on the same timeline, none twice or missing
    worst_mean = worst_p2p = 0.0
    for stamp, force in seen.items():
        ref = serial[stamp]
        worst_mean = max(worst_mean, abs(force.mean() / ref.mean() - 1))
        worst_p2p = max(worst_p2p, abs(np.ptp(force) / np.ptp(ref) - 1))
    assert worst_mean < 0.005 and worst_p2p < 0.005, (worst_mean, worst_p2p)
    # and the warm-up matters: without it a segment's first blocks are off by more than that
    cold = _blocks(replay(bag, tmp_path / "cold.mcap", window=windows[1], warmup=0.0, progress=False,
                          **SOURCES).output)
    first = min(cold)
    assert abs(np.ptp(cold[first]) / np.ptp(serial[first]) - 1) > 0.005


def test_planned_segments_need_no_recording_compute_the_windowed_replay_and_copy_every_input_once(tmp_path):
    """The client plans from inputs read in time ranges; a worker replays its segment from the
    plan alone (the recording is gone by then) and computes what the windowed replay
    computes, to the last bit; the segments' outputs together hold each recorded input once,
    as the serial output does."""
    bag = _runup(tmp_path, duration=2.0)
    serial = replay(bag, tmp_path / "serial.mcap", progress=False, **SOURCES)
    windows = segment_windows(bag, 3)
    windowed = _blocks(replay(bag, tmp_path / "w1.mcap", window=windows[1], progress=False, **SOURCES).output)
    start, end = recorded_time_range_ns(bag)
    edges = [start, start + (end - start) // 3, start + 2 * (end - start) // 3, end + 1]
    parts = (read_range(bag, a, b, **SOURCES) for a, b in zip(edges[:-1], edges[1:]))
    planned = list(plan_segments(bag, windows, parts=parts, **SOURCES))
    bag.rename(tmp_path / "elsewhere.mcap")
    reports = [replay_segment(seg, tmp_path / f"p{seg.index}.mcap")[0] for seg in planned]
    alone = _blocks(tmp_path / "p1.mcap")
    assert alone.keys() == windowed.keys() and all(np.array_equal(alone[k], windowed[k]) for k in alone)
    assert sum(r.blocks for r in reports) == serial.blocks
    assert sum(r.inputs["speed"] for r in reports) == serial.inputs["speed"]
    for topic in ("/rig/speed", "/rig/torque"):
        copied = sorted(t for r in reports for _, t, _ in iter_raw(r.output, [topic]))
        assert copied == sorted(t for _, t, _ in iter_raw(serial.output, [topic]))


@pytest.mark.parametrize("form", ["finished", "cut off"])
def test_inputs_read_in_time_ranges_join_to_the_inputs_read_whole(tmp_path, form):
    """A finished MCAP is read range by range through its chunk index; one cut off by a
    killed writer (no index) by a scan up to the damage: either way the ranges join to the
    very samples a whole read gives, each once."""
    bag = write_rig_bag(tmp_path / "rig.mcap", lambda t: 3000.0 + 200.0 * t, lambda t: 1500.0, 3.0)
    if form == "cut off":
        data = bag.read_bytes()
        bag.write_bytes(data[: len(data) * 2 // 3])
    whole = read_range(bag, None, None, **SOURCES)[0]
    start, end = (int(whole.times[0]), int(whole.times[-1]))
    edges = [start] + [start + (end - start) * k // 5 + 1 for k in range(1, 5)] + [end + 1]
    parts = [read_range(bag, a, b, **SOURCES) for a, b in zip(edges[:-1], edges[1:])]
    assert len(whole.times) > 500 and sum(counts["duplicates"] for _, counts in parts) == 0
    for name in ("times", "kinds", "values", "stamps"):
        joined = np.concatenate([getattr(part, name) for part, _ in parts])
        assert np.array_equal(joined, getattr(whole, name), equal_nan=name == "stamps"), name
    assert [r[1] for part, _ in parts for r in part.raw] == [r[1] for r in whole.raw]  # each message once


@pytest.mark.slow
def test_segments_and_many_recordings_on_a_dask_scheduler_equal_local_replays(tmp_path):
    from dask.distributed import LocalCluster

    (tmp_path / "in").mkdir()
    bags = [_runup(tmp_path / "in", f"rig{k}.mcap", duration=1.5, start_ns=(1_700_000_000 + 10 * k) * 10**9)
            for k in range(3)]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
        options = ClusterOptions(scheduler=cluster.scheduler_address)
        table = replay_many([tmp_path / "in"], tmp_path / "fleet", cluster=options, progress=False, **SOURCES)
        segs = replay_segments(bags[0], tmp_path / "segs", 2, cluster=options, progress=False, **SOURCES)
    assert len(table) == 3 and (tmp_path / "fleet" / "fleet.csv").exists()
    assert pd.read_csv(tmp_path / "fleet" / "fleet.csv")["blocks"].tolist() == table["blocks"].tolist()
    for bag in bags:  # a replay on the scheduler is the local replay, to the last bit
        local = _blocks(replay(bag, tmp_path / f"local-{bag.stem}.mcap", progress=False, **SOURCES).output)
        remote = _blocks(tmp_path / "fleet" / f"{bag.stem}.mcap")
        assert local.keys() == remote.keys()
        assert all(np.array_equal(local[k], remote[k]) for k in local)
    assert segs["blocks"].sum() == len(_blocks(tmp_path / "fleet" / "rig0.mcap"))


def test_inputs_expand_from_folders_and_globs_and_refuse_clashes(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for name in ("a/x.mcap", "a/y.mcap", "b/x.mcap"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in expand_inputs([tmp_path / "a"])] == ["x.mcap", "y.mcap"]
    assert len(expand_inputs([str(tmp_path / "a" / "*.mcap"), tmp_path / "a" / "x.mcap"])) == 2  # each once
    with pytest.raises(ValueError) as clash:
        expand_inputs([tmp_path / "a", tmp_path / "b"])
    assert f"{tmp_path / 'a' / 'x.mcap'} and {tmp_path / 'b' / 'x.mcap'} would both write x.mcap" in str(clash.value)
    with pytest.raises(ValueError, match="matches no file"):
        expand_inputs([str(tmp_path / "none*.mcap")])


def test_a_recording_without_a_source_topic_is_refused_before_any_cluster(tmp_path):
    """One line from the client, not a worker's traceback: the scheduler named here does not
    exist, so reaching it first would fail differently."""
    from gear_vibration.io.bag import BagError

    bag = _runup(tmp_path, duration=0.3)
    nowhere = ClusterOptions(scheduler="tcp://127.0.0.1:9", timeout=2.0)
    sources = dict(speed=Source.parse("/rig/nope"), torque=SOURCES["torque"])
    with pytest.raises(BagError, match="has no topic /rig/nope; it holds: .*/rig/speed"):
        replay_segments(bag, tmp_path / "segs", 2, cluster=nowhere, progress=False, **sources)
    with pytest.raises(BagError, match="has no topic /rig/nope"):
        replay_many([bag], tmp_path / "fleet", cluster=nowhere, progress=False, **sources)
    # outputs: a folder where a segment's file goes; segments of an earlier run this one would
    # not replace (a glob over the folder would count them twice)
    from gear_vibration.errors import UserError

    (tmp_path / "segs" / "runup.seg01.mcap").mkdir(parents=True)
    with pytest.raises(UserError, match="runup.seg01.mcap' is a folder: allowed an MCAP file path"):
        replay_segments(bag, tmp_path / "segs", 2, cluster=nowhere, progress=False, **SOURCES)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "runup.seg02.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="holds segments of an earlier replay of runup.mcap .*runup.seg02.mcap"):
        replay_segments(bag, tmp_path / "old", 2, cluster=nowhere, progress=False, **SOURCES)
    # a refusal leaves no output folder behind, here the scheduler's: refused after the checks
    # made the folder (a folder that was there before stays)
    from gear_vibration.cluster import ClusterError

    with pytest.raises(ClusterError, match="cannot connect"):
        replay_segments(bag, tmp_path / "new", 2, cluster=nowhere, progress=False, **SOURCES)
    assert not (tmp_path / "new").exists()
    with pytest.raises(ClusterError, match="cannot connect"):
        replay_many([bag], tmp_path / "new", cluster=nowhere, progress=False, **SOURCES)
    assert not (tmp_path / "new").exists()
    assert (tmp_path / "old").is_dir()


def test_windows_inside_a_block_or_a_gap_write_each_block_and_input_once(tmp_path):
    """More windows than blocks, and windows inside an hour's silence: every block and every
    recorded input lands in exactly one segment, as in the serial replay."""
    first = write_rig_bag(tmp_path / "a.mcap", lambda t: 3000.0, lambda t: 1500.0, 0.3)
    serial = replay(first, tmp_path / "serial.mcap", progress=False, **SOURCES)
    windows = segment_windows(first, 40)  # 7.5 ms each: several inside one 25 ms block
    reports = [replay_segment(seg, tmp_path / f"s{seg.index}.mcap")[0]
               for seg in plan_segments(first, windows, **SOURCES)]
    assert sum(r.blocks for r in reports) == serial.blocks
    copied = sorted(t for r in reports for _, t, _ in iter_raw(r.output, ["/rig/speed"]))
    assert copied == sorted(t for _, t, _ in iter_raw(serial.output, ["/rig/speed"]))
    # an hour's gap: windows in the silence hold no block (the timeline restarts after it)
    from mcap.reader import make_reader

    from gear_vibration.io.bag import QOS_RELIABLE, Rosbag2McapWriter

    gap = Rosbag2McapWriter(tmp_path / "gap.mcap", name="gap.mcap")
    with open(first, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            gap.add_topic(ch.topic, summary.schemas[ch.schema_id].name, QOS_RELIABLE,
                          definition=summary.schemas[ch.schema_id].data.decode())
        messages = [(ch.topic, m.data, m.log_time) for _, ch, m in reader.iter_messages()]
    for shift in (0, 3600 * 10**9):
        for topic, data, t in messages:
            gap.write(topic, data, t + shift)
    gap.close()
    serial = replay(tmp_path / "gap.mcap", tmp_path / "gap_serial.mcap", progress=False, **SOURCES)
    reports = [replay_segment(seg, tmp_path / f"g{seg.index}.mcap")[0]
               for seg in plan_segments(tmp_path / "gap.mcap", segment_windows(tmp_path / "gap.mcap", 8), **SOURCES)]
    assert serial.restarts >= 1 and sum(r.blocks for r in reports) == serial.blocks
    assert sum(r.inputs["speed"] for r in reports) == serial.inputs["speed"]


@pytest.mark.slow
def test_a_segment_settled_on_the_other_of_two_responses_is_replayed_from_its_predecessor(tmp_path):
    """At 2000 r/min and 2000 N m the pair has two stable responses (one with much more
    contact loss); a cold start a warm-up before a segment can settle on the other one,
    20 % off in peak-to-peak force for the whole segment, whatever the warm-up. Each segment
    is checked against its predecessor's continuation past the boundary and, where it
    disagrees, replayed from the predecessor's state: then every block matches the serial
    replay within 0.5 %."""
    from dask.distributed import LocalCluster

    bag = write_rig_bag(tmp_path / "c2000.mcap", lambda t: 2000.0, lambda t: 2000.0, 8.0)
    serial = _blocks(replay(bag, tmp_path / "serial.mcap", progress=False, **SOURCES).output)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
        table = replay_segments(bag, tmp_path / "segs", 4, cluster=ClusterOptions(scheduler=cluster.scheduler_address),
                                progress=False, **SOURCES)
    assert table["repaired"].any(), "no segment settled elsewhere: the case no longer tests the check"
    assert not table["repaired"].iloc[0]
    seen = {}
    for out in table["output"]:
        seen.update(_blocks(out))
    assert seen.keys() == serial.keys()
    worst = max(max(abs(f.mean() / serial[k].mean() - 1), abs(np.ptp(f) / np.ptp(serial[k]) - 1))
                for k, f in seen.items())
    assert worst < 0.005, worst


@pytest.mark.slow
def test_a_fleet_with_a_recording_that_gave_nothing_says_which_and_exits_3(tmp_path, capsys):
    from gear_vibration.cli import main

    folder = tmp_path / "fleet"
    folder.mkdir()
    write_rig_bag(folder / "good.mcap", lambda t: 2000.0, lambda t: 1500.0, 0.5)
    write_rig_bag(folder / "dead.mcap", lambda t: float("nan"), lambda t: 1500.0, 0.5)  # every speed rejected
    code = main(["replay", str(folder), "-o", str(tmp_path / "out"), "--workers", "1", "-q"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "1 of 2 recordings gave no prediction block (dead.mcap)" in err and "fleet.csv" in err, err
    table = pd.read_csv(tmp_path / "out" / "fleet.csv").set_index("input")
    assert table.loc[str((folder / "good.mcap").resolve()), "blocks"] == 20  # the good one is written whole: 0.5 s at 40/s
    assert table.loc[str((folder / "dead.mcap").resolve()), "blocks"] == 0


def test_a_summary_table_in_the_output_folder_is_replaced_only_with_overwrite(tmp_path, capsys):
    """fleet.csv (several recordings) and segments.csv (--segments) in the -o folder, with no
    recording beside them (the user's own table, or what is left of an earlier run), are refused
    before any cluster starts, and left as they were."""
    from gear_vibration.cli import main

    bag = write_rig_bag(tmp_path / "a.mcap", lambda t: 2000.0, lambda t: 1500.0, 0.2)
    out = tmp_path / "out"
    out.mkdir()
    for table, argv in (("fleet.csv", ["replay", str(bag), str(bag), "-o", str(out)]),
                        ("segments.csv", ["replay", str(bag), "--segments", "2", "-o", str(out)])):
        (out / table).write_text("mine\n")
        code = main(argv + ["--workers", "1", "-q"])
        err = capsys.readouterr().err
        assert code == 2 and f"holds {table} already" in err and "--overwrite" in err, err
        assert (out / table).read_text() == "mine\n"
        # not even with --overwrite: a recording under the table's name, or a folder there
        (out / table).write_bytes(bag.read_bytes())
        code = main(argv + ["--workers", "1", "-q", "--overwrite"])
        assert code == 2 and "is an MCAP recording" in capsys.readouterr().err
        assert (out / table).read_bytes() == bag.read_bytes()
        (out / table).unlink()
        (out / table).mkdir()
        code = main(argv + ["--workers", "1", "-q", "--overwrite"])
        assert code == 2 and f"holds a folder named {table}" in capsys.readouterr().err
        (out / table).rmdir()
