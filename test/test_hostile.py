"""Issue 22, tried as a hostile new user would: every command's outputs are checked before any
work, never an input, and written whole or not at all.

Each row of CASES is one numbered case of the issue: a command, the exit code the error
contract gives it (README, "Errors and exit codes": 2 bad input, 1 an output that could not
be written, 3 a run that produced nothing), and words its one line on stderr must hold.
Every row also asserts no traceback, every input file's bytes as they were, an existing
output as it was, and no temporary file left beside the files. The fast rows run in-process
through ``cli.main``; the rows that need a cluster or a mounted file system are slow.
"""

import contextlib
import hashlib
import io
import math
import re
import subprocess
import threading

import pandas as pd
import pytest

from gear_vibration.cli import main
from gear_vibration.config import DEFAULT_CONFIG
from support.mounts import tmpfs as _mounted
from support.telemetry import write_rig_bag

FIT = "gear_pair.face_width=20:40"
PROGRESS = re.compile(r"^\w+: +\d+%\|")  # a progress bar's line (tqdm, stderr), beside the one line


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    write_rig_bag(d / "rig.mcap", lambda t: 1500.0, lambda t: 800.0, 2.0)
    pd.DataFrame({"speed_rpm": [1000.0, 2000.0], "torque_nm": [2500.0] * 2,
                  "p2p_force_n": [3e4, 4e4]}).to_csv(d / "meas.csv", index=False)
    (d / "cfg.yaml").write_text(DEFAULT_CONFIG.read_text())
    (d / "report").mkdir()
    (d / "report" / "meas.csv").write_bytes((d / "meas.csv").read_bytes())
    (d / "GOOD.mcap").write_bytes(b"an earlier replay's output, 3.1 MB in the issue")
    (d / "plain.txt").write_text("a file, not a folder\n")
    (d / "head.mcap").write_bytes((d / "rig.mcap").read_bytes()[:120])  # killed before its first message
    config = DEFAULT_CONFIG.read_text()
    (d / "relief20.yaml").write_text(config.replace("long:  {length: 6 mm,", "long:  {length: 20 mm,"))
    (d / "fast.yaml").write_text(config.replace("time_step: auto", "time_step: fast"))
    return d


def _fingerprint(folder):
    """Every file under ``folder`` (names, hidden ones too) with its bytes' digest."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# (issue case, argv with {d} for the inputs folder and {t} for a scratch folder, exit code, words of the line)
CASES = [
    # 1. inputs destroyed: an output that is an input is refused before anything is read or written
    ("1", ["calibrate", "{d}/meas.csv", "--fit", FIT, "-o", "{d}/meas.csv"], 2,
     ["-o", "meas.csv", "same file as MEASUREMENTS"]),
    ("1", ["calibrate", "{d}/meas.csv", "--fit", FIT, "--config", "{d}/cfg.yaml", "-o", "{d}/cfg.yaml"], 2,
     ["-o", "cfg.yaml", "same file as --config"]),
    ("1", ["calibrate", "{d}/meas.csv", "--fit", FIT, "--config", "{d}/cfg.yaml", "-o", "{t}/c.yaml",
           "--report", "{d}/cfg.yaml"], 2, ["--report", "cfg.yaml", "same file as --config"]),
    ("1", ["calibrate", "{d}/meas.csv", "--fit", FIT, "-o", "{t}/c.yaml", "--report", "{d}/GOOD.mcap"], 2,
     ["--report", "GOOD.mcap", "is a file: allowed a folder"]),
    ("1", ["calibrate", "{d}/report/meas.csv", "--fit", FIT, "-o", "{t}/c.yaml", "--report", "{d}/report"], 2,
     ["--report", "is a folder holding MEASUREMENTS"]),
    ("1", ["calibrate", "{d}/rig.mcap", "--bag", "{d}/rig.mcap", "--measure", "p2p_force_n=/rig/speed",
           "--extract-only"], 2, ["MEASUREMENTS", "rig.mcap", "same file as --bag"]),
    ("1", ["simulate", "--speed", "3000", "--torque", "1000", "--config", "{d}/cfg.yaml", "-o", "{d}/cfg.yaml"], 2,
     ["-o", "cfg.yaml", "same file as --config"]),
    ("1", ["bag", "recover", "{d}/rig.mcap", "-o", "{d}/./rig.mcap"], 2, ["-o", "rig.mcap", "same file as IN"]),
    # 3. a replay that predicts nothing (every speed above --max-speed) leaves the old output as it was
    # 2, for every command that writes a recording: an earlier one is not replaced without --overwrite
    ("2", ["replay", "{d}/rig.mcap", "-o", "{d}/GOOD.mcap", "-q"], 2,
     ["-o = ", "GOOD.mcap", "is an existing recording (47 bytes)", "or --overwrite to replace it"]),
    ("2", ["replay", "{d}/rig.mcap", "-o", "{t}/new.mcap", "--rrd", "{d}/GOOD.mcap", "-q"], 2,
     ["--rrd = ", "is an existing recording", "--overwrite"]),
    ("2", ["bag", "recover", "{d}/rig.mcap", "-o", "{d}/GOOD.mcap"], 2, ["-o = ", "is an existing recording"]),
    ("2", ["replay", "{d}/rig.mcap", "{d}/rig.mcap", "-o", "{d}", "-q"], 2,
     ["-o = ", "is an existing recording (a folder of", "MCAP file"]),
    ("3", ["replay", "{d}/rig.mcap", "-o", "{d}/GOOD.mcap", "-q", "--max-speed", "1000", "--overwrite"], 3,
     ["no prediction blocks", "out_of_range"]),
    # 4. a recording that gives nothing is a run that produced nothing, and writes nothing
    ("4", ["bag", "recover", "{d}/head.mcap", "-o", "{d}/GOOD.mcap", "--overwrite"], 3,
     ["no message could be recovered"]),
    # 7. outputs that cannot be written: one line, found before the work where they can be
    ("7", ["calibrate", "{d}/meas.csv", "--fit", FIT, "-o", "{d}/plain.txt/c.yaml"], 2,
     ["-o", "plain.txt/c.yaml", "cannot create its folder"]),
    ("7", ["demo", "--out", "{d}/plain.txt/demo"], 2, ["--out", "plain.txt/demo", "cannot create its folder"]),
    ("7", ["simulate", "--speed", "3000", "--torque", "1000", "-o", "/dev/full"], 1,
     ["cannot write -o /dev/full: No space left on device"]),
    ("7", ["bag", "recover", "{d}/rig.mcap", "-o", "/dev/full"], 1,
     ["cannot write -o /dev/full: No space left on device"]),
    # 8. a figure to a full device is an output that could not be written, not "figure: /dev/full"
    ("8", ["stiffness", "--samples", "200", "--plot", "/dev/full"], 1,
     ["cannot write --plot /dev/full: No space left on device"]),
    # 7. the Rerun file on a full device: one line (was "Failed to encode LogMsg" and a traceback)
    ("7", ["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--rrd", "/dev/full", "-q"], 1,
     ["cannot write --rrd /dev/full: No space left on device"]),
    # 7. the rig's refusal up front, not in rig.log and then "zero-size array"
    ("7", ["demo", "--measured", "--measured-noise", "5", "--out", "{t}/demo"], 2,
     ["--measured-noise", "5", ">= 0 and <= 1"]),
    ("7", ["demo", "--ramp", "0", "--hold", "0", "--out", "{t}/demo"], 2,
     ["--ramp 0 --hold 0", "allowed a total > 0 s"]),
    ("9", ["demo", "--fault-tooth", "0:0.6", "--out", "{t}/demo"], 2,
     ["--fault-tooth 0:0.6", "allowed only with --measured"]),
    # 9. a source given twice: the speed taken for the torque
    ("9", ["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--torque", "/rig/speed", "-q"], 2,
     ["--torque /rig/speed:data", "the same topic and field as --speed"]),
    # 9. the same relief on both tips: two 20 mm zones on a path of contact of some 30 mm
    ("9", ["simulate", "--speed", "3000", "--torque", "1000", "--config", "{d}/relief20.yaml"], 2,
     ["reliefs.long.length = 20 mm on each gear's tip", "longer than the path of contact (", " mm)"]),
    # 11. numbers in a refusal to 6 significant digits (was 5000 / 1e-300 in 300 digits)
    ("11", ["sweep", "speed", "--start", "0", "--stop", "5000", "--step", "1e-300", "-o", "{t}/s.csv",
            "--cache", "{t}/cache"], 2, ["--step 1e-300", "makes 5e+303 points", "at most 100000"]),
    # 11. a union's refusal without pydantic's validator reprs
    ("11", ["simulate", "--speed", "3000", "--torque", "1000", "--config", "{d}/fast.yaml"], 2,
     ["solver.time_step = 'fast': Input should be 'auto' or cannot read 'fast' as a quantity"]),
    # 11. a missing certificate is "not given", not "--tls-ca-file = None"
    ("11", ["sweep", "speed", "--scheduler", "tls://127.0.0.1:9", "--tls-cert", "{d}/cfg.yaml", "-o", "{t}/s.csv",
            "--cache", "{t}/cache"], 2, ["--tls-ca-file not given", "a tls:// scheduler needs the CA file"]),
]


def _check_case(argv, code, words, d, t, capsys):
    before = _fingerprint(d)
    got = main([a.format(d=d, t=t) for a in argv])
    err = capsys.readouterr().err
    assert got == code, err
    said = [line for line in err.strip().splitlines() if not PROGRESS.match(line)]
    assert len(said) == 1 and "Traceback" not in err, err
    # case 11: no 300-digit number, no validator repr, no "= None" for an option not given
    assert not re.search(r"\d{13,}", err) and "<function" not in err and "= None" not in err, err
    for w in words:
        assert w in err, (w, err)
    assert _fingerprint(d) == before  # inputs and the old output as they were, nothing left beside them
    assert not [p for p in t.rglob("*") if "partial" in p.name], list(t.rglob("*"))


@pytest.mark.parametrize("case, argv, code, words", CASES,
                         ids=[f"{c}: {' '.join(a)}".replace("{d}/", "").replace("{t}/", "") for c, a, _, _ in CASES])
def test_issue_22_case(case, argv, code, words, inputs, tmp_path, capsys):
    _check_case(argv, code, words, inputs, tmp_path, capsys)


def test_overwrite_replaces_an_earlier_recording_whole(inputs, tmp_path, capsys):
    from mcap.reader import make_reader

    old = tmp_path / "old.mcap"
    old.write_bytes(b"an earlier replay's output")
    assert main(["replay", str(inputs / "rig.mcap"), "-o", str(old), "-q", "--overwrite"]) == 0, capsys.readouterr().err
    with open(old, "rb") as f:
        topics = {channel.topic for _, channel, _ in make_reader(f).iter_messages()}
    assert "/gear_vibration/prediction" in topics
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap"]


def test_a_written_output_is_whole_and_nothing_is_left_beside_it(tmp_path, capsys):
    """The same command to a writable path: the file is there, under its name only."""
    assert main(["stiffness", "--samples", "200", "--plot", str(tmp_path / "k.png")]) == 0
    assert "figure:" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["k.png"]
    assert (tmp_path / "k.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


SWEEP = ["sweep", "speed", "--reliefs", "none", "--start", "1000", "--stop", "1100", "--step", "100", "--torque",
         "1000", "--workers", "1"]
# (issue case, argv with {m} for a mounted file system, {d} and {t} as above, its mount options (None: no
# mount: the rows that need a cluster), exit code, words)
SLOW = [
    ("7", ["calibrate", "{d}/meas.csv", "--fit", FIT, "-o", "{m}/c.yaml"], "size=64k,ro", 2,
     ["-o", "not writable (read-only file system)"]),
    ("7", ["demo", "--out", "{m}/demo"], "size=64k,ro", 2, ["--out", "read-only file system"]),
    ("7", ["simulate", "--speed", "3000", "--torque", "1000", "-o", "{m}/sim.csv"], "size=16k", 1,
     ["cannot write -o", "sim.csv", "No space left on device"]),
    ("7", ["stiffness", "--samples", "200", "--plot", "{m}/k.png"], "size=16k", 1,
     ["cannot write --plot", "k.png", "No space left on device"]),
    ("7", [*SWEEP, "--cache", "{t}/cache", "-o", "/dev/full"], None, 1,
     ["cannot write -o /dev/full: No space left on device"]),
    ("7", [*SWEEP, "--cache", "{m}", "-o", "{t}/sweep.csv"], "size=64k,ro", 2,
     ["--cache", "not writable (read-only file system)"]),
    ("8", [*SWEEP, "--cache", "{t}/cache", "-o", "{t}/sweep.csv", "--plot", "/dev/full"], None, 1,
     ["cannot write --plot /dev/full: No space left on device"]),
]


@pytest.mark.slow
@pytest.mark.parametrize("case, argv, options, code, words", SLOW,
                         ids=[f"{c}: {' '.join(a)} on {o}".replace("{d}/", "").replace("{t}/", "")
                              for c, a, o, _, _ in SLOW])
def test_issue_22_case_on_a_full_or_read_only_disk(case, argv, options, code, words, inputs, tmp_path, capsys):
    if options is None:
        _check_case(argv, code, words, inputs, tmp_path, capsys)
        return
    with _mounted(tmp_path / "m", options) as m:
        _check_case([a.replace("{m}", str(m)) for a in argv], code, words, inputs, tmp_path, capsys)
        assert not [p.name for p in m.iterdir()]  # nothing under the final name, no temporary file
    if "{t}/sweep.csv" in argv:
        assert not (tmp_path / "sweep.csv").exists()  # the table is not written when its figure fails


# 4. one flipped byte: every chunk that still passes its CRC is read, past the damage


@pytest.fixture(scope="module")
def multi_chunk_bag(tmp_path_factory):
    """Ten seconds of rig telemetry in chunks of 8 KiB: some 25 chunks, a summary and its index."""
    return write_rig_bag(tmp_path_factory.mktemp("chunks") / "multi.mcap", lambda t: 1500.0 + 50.0 * t,
                         lambda t: 800.0, 10.0, chunk_size=8 * 1024)


def _messages_in_sound_chunks(data: bytes, chunk_indexes) -> int:
    """The messages in the chunks of ``data`` that still parse at the intact file's offsets and
    pass their CRC, counted with the mcap library's own chunk records (not the project's reader)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    count = 0
    for index in chunk_indexes:
        record = data[index.chunk_start_offset: index.chunk_start_offset + index.chunk_length]
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(record[9:])))
            count += sum(isinstance(r, Message) for r in breakup_chunk(chunk, validate_crc=True))
        except Exception:  # damaged: its messages are lost
            continue
    return count


def _recover(src, dst, capsys):
    """``bag recover`` in this process, under a hang guard; (exit code, stdout, stderr)."""
    result = {}

    def run():
        try:
            result["code"] = main(["bag", "recover", str(src), "-o", str(dst)])
        except BaseException as exc:  # a traceback the user would see
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout=60.0)
    assert not thread.is_alive(), f"bag recover of {src} still running after 60 s"
    captured = capsys.readouterr()
    assert "error" not in result, result.get("error")
    return result["code"], captured.out, captured.err


def _read_all(path) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def test_a_flipped_byte_at_100_places_loses_only_the_chunk_it_hits(multi_chunk_bag, tmp_path, capsys):
    """Positions spread over the whole file (magic, header, chunks, their message indexes,
    the summary, the footer), and the two the issue names: the header's record length and the
    first chunk's. Each damaged copy is recovered: no traceback, no hang, and exactly the
    messages of the chunks that pass their CRC are in the recovered file."""
    from mcap.reader import make_reader

    data = multi_chunk_bag.read_bytes()
    with open(multi_chunk_bag, "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    assert len(indexes) >= 20
    header_length, first_chunk_length = 8 + 1, indexes[0].chunk_start_offset + 1  # after magic / opcode
    positions = sorted({k * len(data) // 100 for k in range(100)} | {header_length, first_chunk_length})
    lost_somewhere = 0
    for at in positions:
        damaged = bytearray(data)
        damaged[at] ^= 0xFF
        src, dst = tmp_path / "damaged.mcap", tmp_path / "recovered.mcap"
        src.write_bytes(bytes(damaged))
        dst.unlink(missing_ok=True)
        expected = _messages_in_sound_chunks(bytes(damaged), indexes)
        code, out, err = _recover(src, dst, capsys)
        assert code == 0, (at, err)
        assert _read_all(dst) == expected, (at, out, expected)
        lost_somewhere += expected < 4200
    assert 0 < lost_somewhere < len(positions)  # some flips hit a chunk's bytes, others only framing


def test_a_damaged_header_length_loses_nothing_to_the_replay_reader(multi_chunk_bag, tmp_path):
    """The issue's 0 of 1600: a header length flipped; every chunk is intact and indexed."""
    from gear_vibration.io.bag import open_bag

    damaged = bytearray(multi_chunk_bag.read_bytes())
    damaged[9] ^= 0xFF
    (tmp_path / "d.mcap").write_bytes(bytes(damaged))
    reader = open_bag(tmp_path / "d.mcap")
    got = sum(1 for _ in reader.messages(["/rig/speed", "/rig/torque"]))
    assert got == 2 * 2000 and "damaged near byte" in reader.damage, reader.damage


# 6. a scheduler address where something else answers: refused in one line, no hang


@contextlib.contextmanager
def _not_a_scheduler(answer: bytes):
    """A loopback port that accepts connections, sends ``answer`` and holds them open, as an
    HTTP server or another service would; yields its tcp:// address."""
    import socket

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    held = []

    def serve():
        with contextlib.suppress(OSError):
            while True:
                conn, _ = server.accept()
                held.append(conn)
                conn.sendall(answer)

    threading.Thread(target=serve, daemon=True).start()
    try:
        yield f"tcp://127.0.0.1:{server.getsockname()[1]}"
    finally:
        server.close()
        for conn in held:
            conn.close()


@pytest.mark.parametrize("answer", [b"", b"HTTP/1.0 400 Bad Request\r\nContent-Type: text/html\r\n\r\n<html>"],
                         ids=["silent", "http"])
def test_a_scheduler_address_that_is_no_scheduler_is_refused_within_its_timeout(answer):
    from gear_vibration.cluster import ClusterError, ClusterOptions, dask_client

    def connect(address, result):
        try:
            with dask_client(ClusterOptions(scheduler=address, timeout=1.0)):
                result["connected"] = True
        except ClusterError as exc:
            result["refused"] = str(exc)

    result = {}
    with _not_a_scheduler(answer) as address:
        thread = threading.Thread(target=connect, args=(address, result), daemon=True)
        thread.start()
        thread.join(timeout=60.0)  # a hang guard: the refusal comes after 1 s and a little
        assert not thread.is_alive(), f"still connecting to {address} after 60 s"
    assert "allowed the address of a running dask scheduler" in result.get("refused", ""), result
    assert result["refused"].startswith(f"scheduler {address}: ") and "\n" not in result["refused"]


# 9. nonsense accepted: ranges and option combinations that mean nothing, refused in one line
TABLES = {
    "inf.csv": "speed_rpm,torque_nm,p2p_force_n\n1000,2500,3e4\n2000,2500,inf\n",
    "negative.csv": "speed_rpm,torque_nm,p2p_force_n\n1000,2500,3e4\n2000,2500,-5\n",
    "fast.csv": "speed_rpm,torque_nm,p2p_force_n\n1000,2500,3e4\n1e9,2500,4e4\n",
}
NONSENSE = [
    (["calibrate", "{d}/meas.csv", "--fit", FIT, "--bag", "{d}/rig.mcap", "--measure", "p2p_force_n=/rig/speed",
      "--steady-tolerance", "1e300"], ["--steady-tolerance", "1e300", "< 0.5"]),
    (["calibrate", "{t}/inf.csv", "--fit", FIT, "-o", "{t}/c.yaml"], ["p2p_force_n = inf in row 2", "finite",
                                                                     "empty cell (not measured)"]),
    (["calibrate", "{t}/fast.csv", "--fit", FIT, "-o", "{t}/c.yaml"],
     ["speed_rpm = 1e+09 in row 2", "0 .. 30000 r/min"]),
    (["calibrate", "{t}/negative.csv", "--fit", FIT, "-o", "{t}/c.yaml"], ["p2p_force_n = -5 in row 2", "≥ 0"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured-gain", "2"],
     ["--measured-gain 2", "allowed only with --measured"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured-sample-period", "0.001"],
     ["--measured-sample-period 0.001", "allowed only with --measured"]),
    (["sweep", "speed", "--tls-cert", "{d}/cfg.yaml", "-o", "{t}/s.csv", "--cache", "{t}/cache"],
     ["--tls-cert", "allowed only with --scheduler tls://"]),
    (["replay", "{d}/rig.mcap", "{d}/rig.mcap", "-o", "{t}/fleet", "--scheduler", "tcp://127.0.0.1:8786",
      "--tls-key", "{d}/cfg.yaml"], ["--tls-key", "allowed only with --scheduler tls://", "tcp://127.0.0.1:8786"]),
]


@pytest.mark.parametrize("argv, words", NONSENSE, ids=[" ".join(a).replace("{d}/", "").replace("{t}/", "")
                                                       for a, _ in NONSENSE])
def test_issue_22_case_9_nonsense_is_refused(argv, words, inputs, tmp_path, capsys):
    for name, text in TABLES.items():
        (tmp_path / name).write_text(text)
    _check_case(argv, 2, words, inputs, tmp_path, capsys)
    assert not (tmp_path / "c.yaml").exists()


def test_a_time_step_that_does_not_divide_the_mesh_period_is_said(capsys):
    assert main(["simulate", "--speed", "3000", "--torque", "1000", "--dt", "100"]) == 0
    out = capsys.readouterr().out
    assert "note: --dt 100 us taken as " in out and "a whole number of steps per mesh period" in out, out
    taken = float(out.split("taken as ")[1].split()[0])
    # the longest step not above 100 us that fits a whole number of times into a mesh period
    from gear_vibration.config import load_config

    period_us = 1e6 / (3000.0 / 60.0 * load_config().gear_pair.teeth[0])
    steps = period_us / taken
    assert steps == pytest.approx(round(steps), abs=1e-3) and round(steps) == math.ceil(period_us / 100.0)


# 5. SIGTERM to a replay: test_outputs.py, test_ctrl_c_or_sigterm_during_a_replay_... (its "sigterm" case)


# 2. a recording locked by its resolved path and its inode: a symlink or hard link to a live file refused


@pytest.mark.parametrize("alias", ["symlink", "hard link"])
def test_a_second_writer_through_another_name_of_a_locked_file_is_refused(alias, tmp_path):
    import os

    from gear_vibration.errors import UserError
    from gear_vibration.io.paths import PathLock

    live = tmp_path / "live.mcap"
    live.write_bytes(b"being recorded")
    first = PathLock(live, "parameter mcap_path")
    other = tmp_path / "other.mcap"
    other.symlink_to(live) if alias == "symlink" else os.link(live, other)
    try:
        with pytest.raises(UserError, match=r"parameter mcap_path = '.*other\.mcap' is being written by another"):
            PathLock(other, "parameter mcap_path")
    finally:
        first.release()
    PathLock(other, "parameter mcap_path").release()  # free again once the first writer is done
    assert live.read_bytes() == b"being recorded"


@pytest.mark.slow
def test_a_node_that_refuses_to_start_has_opened_nothing(tmp_path):
    """The issue: a bad measured_type, refused after the node had truncated its mcap_path and
    left a .lock and a .rrd behind. Now every parameter is checked before a file is opened."""
    import sys

    from conftest import ROOT
    from rosgraph import graph_env, new_domain

    old = tmp_path / "old.mcap"
    old.write_bytes(b"an earlier recording")
    run = subprocess.run([sys.executable, "-m", "gear_vibration", "node", "--ros-args", "-p", f"mcap_path:={old}",
                          "-p", f"rrd_path:={tmp_path / 'twin.rrd'}", "-p", "measured_topic:=/rig/measured",
                          "-p", "measured_type:=nothing_msgs/msg/Nothing"], cwd=ROOT, env=graph_env(new_domain()),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "measured_type" in run.stderr and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap"]  # no .lock, no .rrd
    assert old.read_bytes() == b"an earlier recording"


# 10. bag folders: a killed recorder's (no metadata.yaml) is one recording; rosbag2's own reads whole


def test_a_killed_recorders_bag_folder_is_one_recording(inputs, tmp_path, capsys):
    """What a SIGKILLed ``ros2 bag record`` leaves: NAME/NAME_0.mcap and no metadata.yaml
    (written at close). Read as that recording, not refused as a folder of several."""
    from gear_vibration.io.bag import open_bag

    folder = tmp_path / "rosbag2_killed"
    folder.mkdir()
    (folder / "rosbag2_killed_0.mcap").write_bytes((inputs / "rig.mcap").read_bytes())
    reader = open_bag(folder)
    assert sum(1 for _ in reader.messages(["/rig/speed", "/rig/torque"])) == 2 * 400
    assert main(["replay", str(folder), "-o", str(tmp_path / "out.mcap"), "-q"]) == 0, capsys.readouterr().err
    assert "predictions: 80 blocks" in capsys.readouterr().out


def test_rosbag2s_own_bag_folder_reads_the_messages_of_its_mcap(tmp_path):
    """rosbag2's talker bag (test/fixtures/rosbag2): its metadata.yaml lists the topics in
    another order than the file's channels; read through rosbags the folder gave 0 messages
    where the .mcap alone gives 10."""
    from conftest import ROOT
    from gear_vibration.io.bag import open_bag

    fixtures = ROOT / "test" / "fixtures" / "rosbag2"
    folder = tmp_path / "talker"
    folder.mkdir()
    (folder / "talker.mcap").write_bytes((fixtures / "talker.mcap").read_bytes())
    (folder / "metadata.yaml").write_bytes((fixtures / "talker.metadata.yaml").read_bytes())

    def strings(path):
        return [msg.data for _, _, msg, _ in open_bag(path).messages(["/topic"])]

    alone = strings(folder / "talker.mcap")
    assert len(alone) == 10 and strings(folder) == alone


# 9. a residual with no measured data is not "measured matches the twin"


def test_windows_without_measured_data_are_stale_not_a_match():
    """The sensor goes silent after 1.5 s while speed and torque go on: each window after
    it says why it has no residual, and the status is STALE, "no measured data", where it
    stayed "OK, measured matches the twin"."""
    from support.residual_loop import run_loop

    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.twin.residual import NO_MEASURED_DATA, OK, STALE, build_tracker
    from gear_vibration.twin.settings import TwinSettings
    from gear_vibration.twin.truth import TruthSensor, TruthSpec
    from gear_vibration.twin.twin import build_twin
    from gear_vibration.units import RPM

    settings = TwinSettings.defaults()
    twin, timeline = build_twin(GearPair.from_config(None, settings.relief), settings)
    spec = TruthSpec.load(None, noise=0.02)
    truth = TruthSensor(spec, *spec.pairs(settings.relief), twin.block_duration)
    tracker = build_tracker(settings, twin)
    t0, silent_from = 1000.0, 1.5
    results = run_loop(twin, timeline, settings, truth, lambda t: 1200 * RPM, 2500.0, 4.0, t0=t0,
                       measured_until=silent_from, tracker=tracker)
    assert any(r.valid for r in results)  # compared while the data came
    silent = [r for r in results if r.end - settings.summary_window > t0 + silent_from + 0.05]
    assert len(silent) >= 2 and all(not r.valid and r.reason == NO_MEASURED_DATA for r in silent)
    level, message = tracker.status("/rig/measured")
    assert level == STALE and tracker.alarm.level == OK, (level, message)
    assert message == f"no measured data on /rig/measured in the last {tracker.silent} windows: nothing compared"
    assert tracker.silent >= len(silent)  # and the window across the silence's start, if it had too few samples


# 9. a segmented replay's reads of a bag with a flipped byte: no ZstdError, a warning


def test_the_ranges_a_segmented_replay_reads_skip_a_damaged_chunk(multi_chunk_bag, tmp_path):
    """A segmented replay reads the recording in time ranges (one per segment). A flipped
    byte at any of 40 places, each range read: no exception (a ZstdError or CRC error
    escaped the range reads), and the damage is said whenever messages were lost."""
    from gear_vibration.io.bag import open_bag, recorded_time_range_ns

    data = multi_chunk_bag.read_bytes()
    start, end = recorded_time_range_ns(multi_chunk_bag)
    edges = [start + (end + 1 - start) * k // 2 for k in range(3)]
    topics = ["/rig/speed", "/rig/torque"]
    whole = [sum(1 for _ in open_bag(multi_chunk_bag).messages(topics, a, b)) for a, b in zip(edges, edges[1:])]
    damaged_path = tmp_path / "damaged.mcap"
    for k in range(40):
        damaged = bytearray(data)
        damaged[k * len(data) // 40] ^= 0xFF
        damaged_path.write_bytes(bytes(damaged))
        for (a, b), n in zip(zip(edges, edges[1:]), whole):
            reader = open_bag(damaged_path)
            got = sum(1 for _ in reader.messages(topics, a, b))
            assert got <= n and (got == n or reader.warning()), (k, got, n)


# Slow: real processes. Each starts several at once (independent of each other), then reads each.


def _run_all(argvs, env=None, timeout=300):
    """``gear-vibration ARGV`` for each of ``argvs``, side by side; their CompletedProcess-like
    (returncode, stderr) in order."""
    import sys

    from conftest import ROOT

    procs = [subprocess.Popen([sys.executable, "-m", "gear_vibration", *argv], cwd=ROOT, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for argv in argvs]
    return [(p.returncode, err) for p in procs for _, err in [p.communicate(timeout=timeout)]]


@pytest.mark.slow
def test_a_node_refuses_an_existing_recording_unless_told_to_overwrite_it(tmp_path):
    """Case 2: ``mcap_path:=EXISTING`` truncated 1600 messages to 34 without a word. Now an
    existing recording is refused before any file is opened, unless ``overwrite:=true``;
    and (case 7) the measured signal on an input's topic is refused, not an RCLError."""
    from rosgraph import graph_env, new_domain, start, stop, wait_for_log

    old_mcap, old_rrd = tmp_path / "old.mcap", tmp_path / "old.rrd"
    old_mcap.write_bytes(b"an earlier recording")
    old_rrd.write_bytes(b"an earlier Rerun recording")
    before = _fingerprint(tmp_path)
    refusals = [
        (["-p", f"mcap_path:={old_mcap}"],
         f"parameter mcap_path = '{old_mcap}' is an existing recording (20 bytes): allowed a new path, or -p "
         "overwrite:=true to replace it"),
        (["-p", f"mcap_path:={tmp_path / 'new.mcap'}", "-p", f"rrd_path:={old_rrd}"],
         f"parameter rrd_path = '{old_rrd}' is an existing recording"),
        (["-p", "measured_topic:=/rig/speed"], "parameter measured_topic = '/rig/speed' is also speed_topic"),
        (["-p", "torque_topic:=/rig/speed"], "parameter torque_topic = '/rig/speed' is also speed_topic"),
        (["-p", "overwrite:=1"], "parameter overwrite = 1: allowed true or false"),
    ]
    env = graph_env(new_domain())
    for (args, words), (code, err) in zip(refusals, _run_all([["node", "--ros-args", *a] for a, _ in refusals], env)):
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1 and words in lines[0], (args, err[-2000:])
        assert "Traceback" not in err and "RCLError" not in err
    assert _fingerprint(tmp_path) == before  # nothing truncated, no new.mcap, no .lock left
    # told to: the old file is replaced by the node's recording
    domain = new_domain()
    node = start(["node", "--ros-args", "-p", f"mcap_path:={old_mcap}", "-p", "overwrite:=true"], domain,
                 tmp_path / "node.log")
    try:
        assert wait_for_log(tmp_path / "node.log", "twin of", 120, node), (tmp_path / "node.log").read_text()
    finally:
        assert stop(node) == 0, (tmp_path / "node.log").read_text()[-2000:]
    from mcap.reader import make_reader

    with open(old_mcap, "rb") as f:
        assert "/diagnostics" in {c.topic for c in make_reader(f).get_summary().channels.values()}


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_sigterm_to_demo_stops_its_node_and_rig(sig, tmp_path):
    """Case 5: SIGTERM to ``demo`` left its node and rig recording (80 s later). Now it stops
    both as on Ctrl-C: when it has exited, neither child runs, the node's files are whole and
    nothing temporary is left. SIGKILL, which the demo cannot handle, left the node recording
    too: now its children get SIGINT when it dies (Linux's parent-death signal), and stop as
    on Ctrl-C within a minute."""
    import signal
    import sys
    import time

    import psutil
    from mcap.reader import make_reader

    from conftest import ROOT

    out = tmp_path / "demo"
    demo = subprocess.Popen([sys.executable, "-m", "gear_vibration", "demo", "--ramp", "30", "--hold", "1", "--out",
                             str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    parent = psutil.Process(demo.pid)
    deadline = time.time() + 180  # a hang guard: the node compiles or loads its kernel first
    children = []
    while time.time() < deadline and demo.poll() is None:
        children = parent.children()
        if len(children) == 2 and (out / "rig.log").exists():  # the node is up, the rig started
            break
        time.sleep(0.2)
    assert len(children) == 2, demo.communicate(timeout=30)
    time.sleep(1.0)  # the rig publishing, the node recording
    demo.send_signal(getattr(signal, sig))
    _, err = demo.communicate(timeout=120)
    if sig == "SIGKILL":
        assert demo.returncode == -signal.SIGKILL
        gone, alive = psutil.wait_procs(children, timeout=60)
        assert not alive, [(c.pid, c.cmdline()[-4:]) for c in alive]
    else:
        assert demo.returncode == 130, err
        assert "interrupted" in err and "Traceback" not in err, err
    running = [c.pid for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert not running, (running, err)
    assert not [p.name for p in out.iterdir() if "partial" in p.name or p.name.endswith(".lock")], list(out.iterdir())
    with open(out / "twin.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # finalized: summary and footer


@pytest.mark.slow
def test_a_node_whose_rerun_disk_fills_goes_on_and_closes_without_a_traceback(tmp_path):
    """Case 7: Rust errors, then a traceback at close. Now the .rrd goes through a pipe this
    process writes: the full disk is one error line in the log, the twin goes on, the close
    is clean (exit 0)."""
    from rosgraph import new_domain, start, stop, wait_for_log

    domain = new_domain()
    with _mounted(tmp_path / "m", "size=64k") as m:
        node = start(["node", "--ros-args", "-p", f"rrd_path:={m / 'twin.rrd'}"], domain, tmp_path / "node.log")
        rig = None
        try:
            assert wait_for_log(tmp_path / "node.log", "twin of", 120, node), (tmp_path / "node.log").read_text()
            rig = start(["rig", "--profile", "constant", "--speed", "3000", "--duration", "8"], domain,
                        tmp_path / "rig.log")
            assert wait_for_log(tmp_path / "node.log", "No space left on device", 60, node)
            assert rig.wait(timeout=60) == 0
        finally:
            if rig is not None:
                stop(rig)
            code = stop(node, timeout=60)
    log = (tmp_path / "node.log").read_text()
    assert code == 0, log[-3000:]
    assert "Traceback" not in log and "re_sdk" not in log and "RuntimeError" not in log, log[-3000:]
    assert f"recording stopped: No space left on device (errno 28) writing {m / 'twin.rrd'}" in log, log[-3000:]
    assert "closed: published prediction=" in log


@pytest.mark.slow
def test_cluster_commands_say_their_refusal_and_warnings_in_their_own_lines(multi_chunk_bag, tmp_path):
    """Case 11: a sweep point's refusal came after Dask's "Compute Failed ... Traceback"
    block; case 7: ``--segments 2`` of a bag with a flipped byte raised a ZstdError where the
    serial replay warns; case 9: a segmented replay whose segments gave nothing exited 0."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64, String

    from gear_vibration.io.bag import QOS_BEST_EFFORT, Rosbag2McapWriter

    damaged = bytearray(multi_chunk_bag.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    (tmp_path / "damaged.mcap").write_bytes(bytes(damaged))
    # inputs for the first 2 s of a 9 s recording: the second of two segments has none
    early = Rosbag2McapWriter(tmp_path / "early.mcap")
    for topic, kind in (("/rig/speed", "std_msgs/msg/Float64"), ("/rig/torque", "std_msgs/msg/Float64"),
                        ("/chatter", "std_msgs/msg/String")):
        early.add_topic(topic, kind, QOS_BEST_EFFORT)
    t0 = 1_700_000_000 * 10**9
    for k in range(400):
        early.write("/rig/speed", serialize_message(Float64(data=1500.0)), t0 + k * 5_000_000)
        early.write("/rig/torque", serialize_message(Float64(data=800.0)), t0 + k * 5_000_000 + 1000)
    for k in range(10):
        early.write("/chatter", serialize_message(String(data="still recording")), t0 + (2 + 0.8 * k) * 10**9)
    early.close()
    # Dask's default dashboard port taken (another cluster's): no "Port 8787 is already in use"
    import socket

    taken = socket.socket()
    try:
        taken.bind(("127.0.0.1", 8787))
        taken.listen()
    except OSError:  # already taken by someone else: as good for this test
        pass
    with contextlib.closing(taken):
        runs = _run_all([
            ["sweep", "speed", "--reliefs", "none", "--start", "0", "--stop", "0.0001", "--step", "0.0001", "--torque",
             "1000", "--workers", "1", "--cache", str(tmp_path / "cache"), "-o", str(tmp_path / "slow.csv")],
            ["replay", str(tmp_path / "damaged.mcap"), "-o", str(tmp_path / "segments"), "--segments", "2", "--workers",
             "1", "-q"],
            ["replay", str(tmp_path / "early.mcap"), "-o", str(tmp_path / "early"), "--segments", "2", "--workers", "1",
             "--max-hold", "1", "-q"],
        ])
    lines = [[line for line in err.splitlines() if line.strip() and not PROGRESS.match(line.split("\r")[-1])]
             for _, err in runs]
    (sweep_code, _), (damaged_code, _), (early_code, _) = runs
    assert sweep_code == 2 and len(lines[0]) == 1 and "speed 0.0001 r/min needs" in lines[0][0], runs[0][1][-3000:]
    assert not (tmp_path / "slow.csv").exists()
    assert damaged_code == 0 and len(lines[1]) == 1 and lines[1][0].startswith("warning: ") \
        and "is damaged" in lines[1][0], runs[1][1][-3000:]
    assert early_code == 3 and lines[2] == [
        "gear-vibration replay: error: 1 of 2 segments gave no prediction block (segment 1): their inputs were all "
        f"rejected or missing; see the rejected counts in {tmp_path / 'early' / 'segments.csv'}"], runs[2][1][-3000:]
    for _, err in runs:
        assert "Traceback" not in err and "Compute Failed" not in err and "ZstdError" not in err, err[-3000:]
        assert "8787" not in err, err[-3000:]


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_sigterm_or_sighup_is_a_ctrl_c_to_a_command(sig):
    """A command's SIGTERM (kill, a service manager) or SIGHUP (its terminal closed) is raised
    as the KeyboardInterrupt a Ctrl-C is, so it finalizes its files and exits 130; SIGHUP's
    default was to die at once, leaving a demo's node recording."""
    import os
    import signal
    import time

    from gear_vibration.cli import _terminated_as_interrupted

    with pytest.raises(KeyboardInterrupt, match=sig), _terminated_as_interrupted():
        os.kill(os.getpid(), getattr(signal, sig))
        time.sleep(5.0)  # the handler raises long before
