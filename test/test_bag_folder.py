"""rosbag2 bag folders (metadata.yaml beside <name>_0.mcap) and single MCAP files, as the
replay and the node write them, read whole by `rosbags` (an independent rosbag2 reader)
with message types built from each bag's own ros2msg definitions."""

import re
import subprocess
import sys

import numpy as np
import pytest
import yaml

from conftest import ROOT, ROSBAG2_FIXTURES
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.replay.recording import Source
from gear_vibration.replay.replay import replay
from rosgraph import new_domain, new_domains, start, stop, wait_for_log
from support.telemetry import write_rig_bag

TORQUE, SPEED = 2500.0, 2000.0


def read_with_rosbags(path):
    """(metadata, {topic: [message]}) of a bag folder or .mcap file, every message deserialized
    by rosbags with a typestore made from the definitions the bag itself carries."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)  # nothing known beforehand: all from the bag
    with Reader(path) as reader:
        types = {}
        for c in reader.connections:
            assert c.msgdef.data, f"{c.topic} carries no message definition"
            types.update(get_types_from_msg(c.msgdef.data, c.msgtype))
        store.register(types)
        messages = {}
        for connection, stamp, raw in reader.messages():
            messages.setdefault(connection.topic, []).append((stamp, store.deserialize_cdr(raw, connection.msgtype)))
        counts = {c.topic: c.msgcount for c in reader.connections}
        meta = dict(count=reader.message_count, start=reader.start_time, end=reader.end_time, counts=counts)
    return meta, messages


def _check_folder(folder, messages):
    """The layout and metadata.yaml of ``ros2 bag record -s mcap -o folder`` (Jazzy)."""
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", f"{folder.name}_0.mcap"]
    info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    fixture = yaml.safe_load((ROSBAG2_FIXTURES / "talker.metadata.yaml").read_text())
    fixture = fixture["rosbag2_bagfile_information"]
    # rosbag2's keys (the fixture is version 4) plus those versions 5-8 added
    assert set(info) == set(fixture) | {"files", "custom_data", "ros_distro"}
    assert info["version"] == 8 and info["ros_distro"] == "jazzy" and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == [f"{folder.name}_0.mcap"]
    for topic in info["topics_with_message_count"]:
        assert set(topic["topic_metadata"]) == set(fixture["topics_with_message_count"][0]["topic_metadata"]) | {
            "type_description_hash"}
        assert topic["message_count"] == len(messages[topic["topic_metadata"]["name"]])
        yaml.safe_load(topic["topic_metadata"]["offered_qos_profiles"])
    stamps = [t for msgs in messages.values() for t, _ in msgs]
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(stamps)
    assert info["duration"]["nanoseconds"] == max(stamps) - min(stamps)
    assert info["message_count"] == info["files"][0]["message_count"] == len(stamps)


def test_replay_writes_file_and_folder_that_rosbags_reads_whole(tmp_path):
    rig = write_rig_bag(tmp_path / "rig.mcap", lambda t: SPEED, lambda t: TORQUE, 3.0)
    kw = dict(speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"), progress=False)
    as_file = replay(rig, tmp_path / "out.mcap", **kw)
    as_folder = replay(rig, tmp_path / "out_bag", **kw)
    file_meta, file_msgs = read_with_rosbags(tmp_path / "out.mcap")
    folder_meta, folder_msgs = read_with_rosbags(tmp_path / "out_bag")
    _check_folder(tmp_path / "out_bag", folder_msgs)
    for meta, msgs, report in ((file_meta, file_msgs, as_file), (folder_meta, folder_msgs, as_folder)):
        assert meta["count"] == sum(len(m) for m in msgs.values())  # whole: every message, decoded
        assert len(msgs["/gear_vibration/prediction"]) == report.blocks > 100
        assert len(msgs["/gear_vibration/summary"]) == report.summaries
        assert len(msgs["/rig/speed"]) == len(msgs["/rig/torque"]) == 600  # the inputs it used, all
        assert {t: len(m) for t, m in msgs.items()} == meta["counts"]
    # the same predictions in both forms, and physically right: mean force = T / rb1
    for (_, a), (_, b) in zip(file_msgs["/gear_vibration/prediction"], folder_msgs["/gear_vibration/prediction"]):
        np.testing.assert_array_equal(a.mesh_force, b.mesh_force)
    rb1 = GearPair.from_config(relief="short").geometry.rb1
    last = np.concatenate([m.mesh_force for _, m in folder_msgs["/gear_vibration/prediction"][-40:]])
    assert last.mean() == pytest.approx(TORQUE / rb1, rel=0.01)
    assert folder_msgs["/gear_vibration/summary"][-1][1].input_speed == pytest.approx(SPEED * np.pi / 30)


def test_replay_reads_a_bag_folder_as_it_reads_the_file(tmp_path):
    """A recording as a folder (what ``ros2 bag record`` makes) replays to the same predictions."""
    kw = dict(speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"), progress=False)
    speed = lambda t: 1500.0 + 400.0 * t  # noqa: E731 (a run-up)
    write_rig_bag(tmp_path / "rig_bag", speed, lambda t: TORQUE, 2.0)
    write_rig_bag(tmp_path / "rig.mcap", speed, lambda t: TORQUE, 2.0)
    replay(tmp_path / "rig_bag", tmp_path / "a.mcap", **kw)
    replay(tmp_path / "rig.mcap", tmp_path / "b.mcap", **kw)
    _, a = read_with_rosbags(tmp_path / "a.mcap")
    _, b = read_with_rosbags(tmp_path / "b.mcap")
    assert len(a["/gear_vibration/prediction"]) == len(b["/gear_vibration/prediction"]) > 50
    for (ta, ma), (tb, mb) in zip(a["/gear_vibration/prediction"], b["/gear_vibration/prediction"]):
        assert ta == tb and list(ma.mesh_force) == list(mb.mesh_force)


@pytest.mark.slow
def test_an_existing_bag_folder_is_refused_in_one_line(tmp_path):
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "metadata.yaml").write_text("something recorded before\n")
    rig = write_rig_bag(tmp_path / "rig.mcap", lambda t: SPEED, lambda t: TORQUE, 0.5)
    run = subprocess.run([sys.executable, "-m", "gear_vibration", "replay", str(rig), "-o", str(taken), "-q"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().count("\n") == 0 and f"bag folder {taken} already exists" in run.stderr
    assert (taken / "metadata.yaml").read_text() == "something recorded before\n"  # untouched
    node = start(["node", "--ros-args", "-p", f"mcap_path:={taken}"], new_domain(), tmp_path / "node.log")
    assert node.wait(timeout=60) == 2
    assert "already exists" in (tmp_path / "node.log").read_text()


@pytest.mark.slow
def test_node_writes_folder_and_file_that_rosbags_reads_whole(tmp_path):
    outputs = (tmp_path / "twin_bag", tmp_path / "twin.mcap")
    # The two recordings are independent graphs (a node and a rig each, on domains of their
    # own): they run side by side, and each is then read and checked on its own.
    domains = new_domains(len(outputs))
    logs = [tmp_path / f"{output.name}.log" for output in outputs]
    nodes = [start(["node", "--ros-args", "-p", f"mcap_path:={output}"], domain, log)
             for output, domain, log in zip(outputs, domains, logs)]
    try:
        for log in logs:
            assert wait_for_log(log, "twin of", 60), log.read_text()
        rigs = [start(["rig", "--profile", "constant", "--speed", str(SPEED), "--torque", str(TORQUE),
                       "--duration", "3"], domain, tmp_path / f"rig{k}.log") for k, domain in enumerate(domains)]
        for rig in rigs:
            assert rig.wait(timeout=30) == 0
    finally:
        codes = [stop(node) for node in nodes]
    assert codes == [0, 0], [log.read_text()[-2000:] for log in logs]
    for output, log in zip(outputs, logs):
        published = {k: int(v) for k, v in re.findall(r"(prediction|summary)=(\d+)", log.read_text())}
        meta, msgs = read_with_rosbags(output)
        if output.suffix != ".mcap":
            _check_folder(output, msgs)
        assert meta["count"] == sum(len(m) for m in msgs.values())
        assert len(msgs["/gear_vibration/prediction"]) == published["prediction"] > 40
        assert len(msgs["/gear_vibration/summary"]) == published["summary"]
        assert len(msgs["/rig/speed"]) > 300 and len(msgs["/diagnostics"]) >= 2
        steady = [m for _, m in msgs["/gear_vibration/prediction"] if m.input_speed == pytest.approx(SPEED * np.pi / 30)]
        rb1 = GearPair.from_config(relief="none").geometry.rb1
        assert np.concatenate([m.mesh_force for m in steady[-40:]]).mean() == pytest.approx(TORQUE / rb1, rel=0.01)
