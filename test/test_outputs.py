"""Outputs never destroy inputs, writer failures surface, interrupted and killed runs leave
readable files. Real processes, real DDS, real files read back by ``mcap``'s default reader
(``make_reader(f).iter_messages()``, log time order) and by ``rosbags``.
"""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from mcap.reader import NonSeekingReader, make_reader

from conftest import ROOT
from gear_vibration.cli import main
from rosgraph import graph_env, kill_while_recording, listener, new_domain, start, stop, wait_for_log
from support.mcap_doctor import doctor_problems
from support.mounts import tmpfs as _tmpfs
from support.telemetry import write_rig_bag


def _default_read(path):
    """Every message as mcap's default reader gives it (seeking, summary and index, log time order)."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]


def _stream_read(path):
    """Every message a linear scan finds (log_time_order=False), up to a cut-off tail."""
    from mcap.exceptions import EndOfFile

    out = []
    with open(path, "rb") as f:
        try:
            for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((c.topic, m.log_time, m.data))
        except EndOfFile:
            pass
    return out


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    """Two minutes of rig telemetry: far more than a replay does in a few seconds."""
    return write_rig_bag(tmp_path_factory.mktemp("long") / "long.mcap", lambda t: 2000.0 + 10.0 * t,
                         lambda t: 1500.0, 120.0)


@pytest.mark.slow
def test_replay_to_a_full_disk_stops_at_the_first_failed_write(long_bag, tmp_path, capsys):
    """The replay stops when the disk refuses, not at the end of the recording: it spends a
    small part of the processor time the whole two minutes would cost (measured as processor
    time of this process, which a busy machine does not inflate as it does wall time)."""
    sample = write_rig_bag(tmp_path / "sample.mcap", lambda t: 2000.0 + 10.0 * t, lambda t: 1500.0, 10.0)
    main(["replay", str(sample), "-o", str(tmp_path / "warm.mcap"), "-q"])  # imports, kernel, pair
    cpu = time.process_time()
    assert main(["replay", str(sample), "-o", str(tmp_path / "sample-out.mcap"), "-q"]) == 0
    per_recorded_second = (time.process_time() - cpu) / 10.0
    capsys.readouterr()
    result = {}
    run = threading.Thread(target=lambda: result.update(code=main(["replay", str(long_bag), "-o", "/dev/full", "-q"])),
                           daemon=True)
    cpu = time.process_time()
    run.start()
    run.join(timeout=300.0)  # a hang guard only
    assert not run.is_alive(), "replay to /dev/full still running after 300 s"
    spent = time.process_time() - cpu
    assert spent < 0.25 * 120.0 * per_recorded_second, (spent, per_recorded_second)
    err = capsys.readouterr().err
    assert result["code"] == 1 and "cannot write -o /dev/full: No space left on device" in err, err
    assert "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("sig, earlier", [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["ctrl-c", "sigterm", "ctrl-c with --overwrite"])
def test_ctrl_c_or_sigterm_during_a_replay_leaves_a_file_the_default_reader_reads_whole(sig, earlier, long_bag,
                                                                                        tmp_path):
    """SIGTERM (a service manager, kill) does what Ctrl-C does (issue 22, case 5: it used to
    leave the hidden .partial file and the lock). With --overwrite over an earlier recording,
    an interrupted replay keeps the earlier one as it was (it put its part over it)."""
    out = tmp_path / "interrupted.mcap"
    old = b"an earlier recording (its bytes stand for one)"
    if earlier:
        out.write_bytes(old)
    proc = subprocess.Popen([sys.executable, "-m", "gear_vibration", "replay", str(long_bag), "-o", str(out), "-q"]
                            + ["--overwrite"] * earlier, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 60
    partial = []
    while time.time() < deadline and not partial:  # the replay is writing (beside the target)
        partial = [p for p in tmp_path.glob(".interrupted.*.partial.mcap") if p.stat().st_size > 100_000]
        time.sleep(0.1)
    assert partial, proc.stderr.read() if proc.poll() is not None else "no output after 60 s"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert not list(tmp_path.glob(".*partial")) and not (tmp_path / "interrupted.mcap.lock").exists()
    if earlier:
        assert out.read_bytes() == old and "the earlier" in err and "is kept" in err, err
        return
    whole = _default_read(out)
    assert whole and sorted(whole, key=lambda m: m[1]) == sorted(_stream_read(out), key=lambda m: m[1])
    assert sum(t == "/gear_vibration/prediction" for t, _, _ in whole) > 10


def test_a_replay_stopped_before_its_first_block_says_that_nothing_was_written(tmp_path):
    """A stop (a Ctrl-C) before the first block: a replay that wrote no prediction writes no
    file, and says so rather than calling a file that is not there finalized (a hostile
    user's find: an ensemble of 64 takes seconds for its first block)."""
    from gear_vibration.replay.recording import Source
    from gear_vibration.replay.replay import replay

    bag = write_rig_bag(tmp_path / "rig.mcap", lambda t: 2000.0, lambda t: 1000.0, 1.0)
    out = tmp_path / "never.mcap"
    with pytest.raises(KeyboardInterrupt, match="before its first block; nothing was written"):
        replay(bag, out, speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"), progress=False,
               stop_requested=lambda: True)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["rig.mcap"]


def _node(domain, path, log, *extra):
    return start(["node", "--ros-args", "-p", f"mcap_path:={path}", *extra], domain, log)


@pytest.mark.slow
def test_a_second_node_on_the_same_mcap_path_refuses_and_the_first_reads_back_whole(tmp_path):
    domain = new_domain()
    mcap = tmp_path / "twin.mcap"
    # block_rate given as an integer: accepted for the real-valued parameter
    first = _node(domain, mcap, tmp_path / "first.log", "-p", "block_rate:=100")
    rig = None
    try:
        assert wait_for_log(tmp_path / "first.log", "twin of", 60), (tmp_path / "first.log").read_text()
        assert "blocks of 9.97 ms" in (tmp_path / "first.log").read_text()  # 100 Hz
        rig = start(["rig", "--profile", "constant", "--speed", "3000", "--duration", "8"], domain,
                    tmp_path / "rig.log")
        second = subprocess.run([sys.executable, "-m", "gear_vibration", "node", "--ros-args", "-p",
                                 f"mcap_path:={mcap}"], cwd=ROOT, env=graph_env(domain), capture_output=True,
                                text=True, timeout=120)
        assert second.returncode == 2, second.stderr[-2000:]
        assert f"parameter mcap_path = '{mcap}' is being written by another process (pid {first.pid})" in second.stderr
        assert rig.wait(timeout=60) == 0
    finally:
        if rig is not None:
            stop(rig)
        assert stop(first) == 0
    whole = _default_read(mcap)
    assert sorted(whole, key=lambda m: (m[1], m[0])) == sorted(_stream_read(mcap), key=lambda m: (m[1], m[0]))
    predictions = [m for m in whole if m[0] == "/gear_vibration/prediction"]
    assert len(predictions) > 300  # ~8 s at 100 blocks per second
    assert not (tmp_path / "twin.mcap.lock").exists()


@pytest.fixture
def small_disk(tmp_path):
    """A 384 KiB tmpfs: a recording fills it within seconds."""
    with _tmpfs(tmp_path / "small", "size=384k") as mount:
        yield mount


@pytest.mark.slow
def test_ctrl_c_during_a_segmented_replay_finalizes_every_segment_file(long_bag, tmp_path):
    """A terminal's Ctrl-C reaches the whole process group. The workers ignore it; the client
    tells the running tasks to stop, and each finalizes what it wrote, as a serial replay does:
    no temporary file or lock is left, every segment file reads whole, nothing but one line."""
    out = tmp_path / "segments"
    proc = subprocess.Popen([sys.executable, "-m", "gear_vibration", "replay", str(long_bag), "-o", str(out),
                             "--segments", "4", "--workers", "2", "-q"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 90
    partial = []
    while time.time() < deadline and not partial:  # segments are being written
        partial = [p for p in out.glob(".*.partial.mcap") if p.stat().st_size > 100_000] if out.exists() else []
        time.sleep(0.1)
    assert partial, proc.stderr.read() if proc.poll() is not None else "no segment output after 90 s"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["gear-vibration replay: interrupted"], err  # no worker's log or traceback
    names = sorted(p.name for p in out.iterdir())
    assert names and all(n.endswith(".mcap") and not n.startswith(".") for n in names), names  # no partial, lock, csv
    for name in names:
        whole, scanned = _default_read(out / name), _stream_read(out / name)
        assert sorted(whole, key=lambda m: (m[1], m[0])) == sorted(scanned, key=lambda m: (m[1], m[0]))  # whole


@pytest.mark.slow
def test_an_output_on_a_read_only_file_system_is_refused_as_such(long_bag, tmp_path, capsys):
    with _tmpfs(tmp_path / "ro", "size=64k,ro") as mount:
        # root may write where the mode bits say no, but not on a read-only file system
        assert main(["replay", str(long_bag), "-o", str(mount / "out.mcap"), "-q"]) == 2
        err = capsys.readouterr().err
        assert f"-o = '{mount / 'out.mcap'}': not writable (read-only file system)" in err, err


def _recording_status(diag):
    for status in diag.status:
        if status.name == "gear_vibration: recording":
            return status
    return None


@pytest.mark.slow
def test_a_node_whose_disk_fills_keeps_predicting_and_says_so(small_disk, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus

    domain = new_domain()
    mcap = small_disk / "twin.mcap"
    with listener(domain) as ls:
        node = _node(domain, mcap, tmp_path / "node.log")
        rig = start(["rig", "--profile", "constant", "--speed", "3000", "--duration", "40"], domain,
                    tmp_path / "rig.log")
        try:
            assert wait_for_log(tmp_path / "node.log", "twin of", 60)

            def failed():
                return any((s := _recording_status(d)) is not None and s.level == DiagnosticStatus.ERROR
                           for d in ls.diagnostics)

            assert ls.wait_for(failed, 60), (tmp_path / "node.log").read_text()[-3000:]
            n_at_failure = len(ls.blocks)
            time.sleep(3.0)
            after = len(ls.blocks) - n_at_failure
            diag = ls.diagnostics[-1]
            assert node.poll() is None  # the node is alive
        finally:
            stop(rig)
            code = stop(node)
    log = (tmp_path / "node.log").read_text()
    assert after >= 3.0 * 40 * 0.5, (after, log[-2000:])  # still predicting at about its 40 blocks per second
    status = _recording_status(diag)
    assert status.level == DiagnosticStatus.ERROR and "No space left on device" in status.message, status
    twin = next(s for s in diag.status if s.name == "gear_vibration: twin")
    assert twin.message == "running", twin  # the twin runs on (its level may be WARN for overruns on a busy machine)
    assert "recording stopped: No space left on device" in log and "Traceback" not in log
    assert code == 0
    # What was written before the disk filled is still readable, up to the failed chunk. The disk
    # (384 KiB) holds every completed chunk plus the one that failed; that one holds at most one
    # chunk's worth of messages (its data barely compresses), and the header, schemas and the
    # chunk's records and one message past the limit take well under 32 KiB. So the completed
    # chunks hold at least 384 - 256 - 32 = 96 KiB of message data, however the chunks fell.
    from gear_vibration.io.bag import Rosbag2McapWriter

    readable = sum(len(data) for _, _, data in _stream_read(mcap))
    assert readable >= 384 * 1024 - Rosbag2McapWriter.chunk_size - 32 * 1024, readable


@pytest.mark.slow
def test_bag_recover_makes_a_killed_nodes_recording_read_whole(tmp_path):
    from rosbags.highlevel import AnyReader

    mcap, _ = kill_while_recording(tmp_path, 400_000)
    linear = _stream_read(mcap)
    assert len(linear) > 200
    out = tmp_path / "recovered.mcap"
    run = subprocess.run([sys.executable, "-m", "gear_vibration", "bag", "recover", str(mcap), "-o", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert f"{len(linear)} messages" in run.stdout, run.stdout
    recovered = _default_read(out)
    assert sorted(recovered, key=lambda m: (m[1], m[0])) == sorted(linear, key=lambda m: (m[1], m[0]))
    # an independent reader agrees (rosbags, with the rosbag2 metadata the recovery wrote)
    with AnyReader([out]) as reader:
        assert sum(1 for _ in reader.messages()) == len(linear)
    # and the MCAP specification's checker (pymcap-cli's doctor) finds nothing wrong
    assert doctor_problems(out) == []
    # the killed node's lock died with it: its path may be recorded to again
    from gear_vibration.io.paths import PathLock

    assert os.path.exists(str(mcap) + ".lock")  # a stale lock file, but no lock
    PathLock(mcap, "mcap_path").release()


@pytest.mark.slow
def test_a_replay_that_fails_leaves_nothing_under_the_final_name(long_bag, small_disk, capsys):
    """Disk full on a real file system (a 384 KiB tmpfs): exit 1, and neither the target nor
    the temporary file beside it is left behind."""
    target = small_disk / "replayed.mcap"
    code = main(["replay", str(long_bag), "-o", str(target), "-q"])
    err = capsys.readouterr().err
    assert code == 1 and f"cannot write -o {target}: No space left on device" in err, err
    assert sorted(p.name for p in small_disk.iterdir()) == []


@pytest.mark.slow
def test_a_fleet_replay_whose_disk_fills_says_so_in_one_line(long_bag, small_disk):
    """On Dask a task writes in its own thread (no writer thread): the full disk still ends
    the command, with the error once (not a worker's traceback), and nothing left behind."""
    out = small_disk / "fleet"
    run = subprocess.run([sys.executable, "-m", "gear_vibration", "replay", str(long_bag.parent / "long*.mcap"), "-o",
                          str(out), "--workers", "1", "-q"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 1, run.stderr[-3000:]
    assert run.stderr.strip().splitlines() == [
        f"gear-vibration replay: error: cannot write -o {out / 'long.mcap'}: No space left on device"], run.stderr
    assert not out.exists()  # no partial file, no fleet.csv: the folder it made is gone again


_HALF_WRITTEN_REPORT = """
import sys, time
from gear_vibration.io.paths import staged_files
with staged_files(sys.argv[1]) as stage:
    with open(stage / "speed_sweep.csv", "w") as f:
        f.write("relief,speed_rpm\\nnone,")  # a table half written
        f.flush()
    print("writing", flush=True)
    time.sleep(60)
"""


@pytest.mark.slow
def test_a_report_folder_killed_while_writing_keeps_its_old_files_whole(tmp_path):
    """staged_files (the report's pages and tables): SIGKILL in the middle of writing leaves the
    old table as it was, no half-written file under a final name; the next run clears the
    dead run's hidden folder and moves its own files in."""
    from gear_vibration.io.paths import STAGE_PREFIX, staged_files

    old = "relief,speed_rpm\nnone,1000\n"
    (tmp_path / "speed_sweep.csv").write_text(old)
    child = subprocess.Popen([sys.executable, "-c", _HALF_WRITTEN_REPORT, str(tmp_path)], stdout=subprocess.PIPE,
                             text=True, cwd=ROOT)
    try:
        assert child.stdout.readline().strip() == "writing"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert (tmp_path / "speed_sweep.csv").read_text() == old
    assert [p.name for p in tmp_path.glob(STAGE_PREFIX + "*")] == [f"{STAGE_PREFIX}{child.pid}"]

    with staged_files(tmp_path) as stage:
        (stage / "speed_sweep.csv").write_text("relief,speed_rpm\nnone,2000\n")
        (stage / "index.html").write_text("<html></html>")
    assert (tmp_path / "speed_sweep.csv").read_text().endswith("2000\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.html", "speed_sweep.csv"]


def test_a_report_that_fails_while_writing_leaves_the_folder_as_it_was(tmp_path):
    from gear_vibration.io.paths import staged_files

    (tmp_path / "index.html").write_text("old")
    with pytest.raises(RuntimeError), staged_files(tmp_path) as stage:
        (stage / "index.html").write_text("new, but the run fails before the end")
        raise RuntimeError("a figure failed")
    assert [p.name for p in tmp_path.iterdir()] == ["index.html"]
    assert (tmp_path / "index.html").read_text() == "old"


def test_a_report_folder_that_exists_is_replaced_whole_or_kept_whole(tmp_path):
    """output_files with a folder output (calibrate's and optimize-relief's --report, the
    identification's tables) that an earlier run left: the run writes a new folder beside it and
    swaps it in, so the folder holds the new files only; a run that fails keeps the old one."""
    from gear_vibration.io.paths import output_files

    report = tmp_path / "cal_report"
    report.mkdir()
    (report / "old.png").write_bytes(b"old figure")
    with pytest.raises(RuntimeError), output_files({"--report": report}, folders=("--report",)) as files:
        files["--report"].mkdir()
        (files["--report"] / "index.html").write_text("new, but the fit fails")
        raise RuntimeError("the fit failed")
    assert [p.name for p in report.iterdir()] == ["old.png"]
    with output_files({"--report": report, "-o": tmp_path / "cal.yaml"}, folders=("--report",)) as files:
        files["--report"].mkdir()
        (files["--report"] / "index.html").write_text("new")
        files["-o"].write_text("mesh: {}\n")
    assert [p.name for p in report.iterdir()] == ["index.html"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.yaml", "cal_report"]


@pytest.mark.slow
def test_a_sweep_whose_cache_disk_is_full_names_the_cache_and_leaves_no_partial_file(small_disk, tmp_path, capsys):
    """The cache on a full disk (a tmpfs filled to the last block): one line naming --cache, not
    -o (whose disk has room) or a traceback; no temporary file in the cache, no table."""
    cache, table = small_disk / "cache", tmp_path / "sweep.csv"
    cache.mkdir()
    with contextlib.suppress(OSError), open(small_disk / "filler", "wb") as f:
        while True:
            f.write(b"\0" * 4096)
            f.flush()
    code = main(["sweep", "speed", "--start", "3000", "--stop", "3000", "--step", "1000", "--reliefs", "none",
                 "--workers", "1", "--cache", str(cache), "-o", str(table)])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "Traceback" not in err, err
    assert err.splitlines()[-1].endswith(f"cannot write the cache --cache {cache}: No space left on device"), err
    assert not list(cache.iterdir()) and not table.exists()


@pytest.mark.slow
def test_ctrl_c_stops_a_sweep_s_worker_threads_and_keeps_its_cache_whole(tmp_path):
    """The sweep's local workers are threads of the command's process, which a Ctrl-C cannot
    kill: the running batches look at a stop flag between runs of their lanes (simulate_many's
    stop, tested in test_lanes.py) and end with an exception nobody waits for. The command
    ends with exit 130 and one line (no traceback of the stopped batches), writes no table,
    and every cached point reads whole."""
    import json

    cache, table = tmp_path / "cache", tmp_path / "sweep.csv"
    proc = subprocess.Popen([sys.executable, "-m", "gear_vibration", "sweep", "speed", "--cache", str(cache), "-o",
                             str(table)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the first batch done (16 s quiet; past 90 s beside two busy loops and the suite's other
    # worker, when the interrupt came before any point was cached)
    deadline = time.time() + 600
    while time.time() < deadline and not (cache.exists() and list(cache.glob("*.json"))):
        time.sleep(0.1)  # the fast batches have finished, the slowest is running
    assert proc.poll() is None, proc.communicate()
    assert list(cache.glob("*.json")), "no point cached in 600 s"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)  # a hang guard: it ends in about a second
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.replace("\r", "\n").strip().splitlines()[-1] == "gear-vibration sweep: interrupted", err
    assert not table.exists()
    points = list(cache.glob("*.json"))
    assert points and all(json.loads(p.read_text())["relief"] for p in points)
    assert not [p.name for p in cache.iterdir() if p.name.startswith(".")]


def test_a_fifo_as_an_output_is_not_opened_to_look_for_a_recording(tmp_path):
    """output_files looks at an existing output for an MCAP recording before replacing it; a FIFO
    (``-o /tmp/pipe`` read by another program) is not opened for that: opening one for reading
    waits for a writer, and the command would hang before writing anything."""
    from gear_vibration.io.paths import output_files

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    entered, failed = threading.Event(), []

    def enter():
        try:
            with output_files({"-o": fifo}):
                entered.set()  # then leaves without writing: the FIFO is never opened
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            pass
        except Exception as exc:  # noqa: BLE001 - reported by the assertion below
            failed.append(exc)

    threading.Thread(target=enter, daemon=True).start()
    assert entered.wait(10) or failed, "output_files hung on a FIFO"
    assert not failed, failed


@pytest.mark.slow
def test_an_output_through_a_link_writes_what_it_names_and_keeps_the_link(tmp_path):
    """-o through a symlink: the file it names is replaced (its permissions kept) and the link
    stays a link. -o through a link to the process's stdout (as /dev/stdout is) goes through
    the descriptor, after the summary printed to it: a temporary file renamed over the link
    had replaced /dev/stdout itself with a 38 MB CSV."""
    real, link, to_stdout, printed = tmp_path / "real.csv", tmp_path / "link.csv", tmp_path / "out", tmp_path / "f.txt"
    real.write_text("old\n")
    real.chmod(0o600)
    link.symlink_to(real.name)
    to_stdout.symlink_to("/proc/self/fd/1")
    simulate = [sys.executable, "-m", "gear_vibration", "simulate", "--speed", "1000", "--torque", "100", "-o"]
    subprocess.run(simulate + [str(link)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    assert link.is_symlink() and os.readlink(link) == real.name
    assert real.read_text().startswith("time_s,mesh_force_N") and (real.stat().st_mode & 0o777) == 0o600
    with open(printed, "wb") as out:
        subprocess.run(simulate + [str(to_stdout)], cwd=ROOT, check=True, stdout=out, timeout=120)
    assert to_stdout.is_symlink() and os.readlink(to_stdout) == "/proc/self/fd/1"
    lines = printed.read_text().splitlines()
    header = lines.index(next(line for line in lines if line.startswith("time_s,")))
    assert lines[0].startswith("operating point: 1000 r/min") and header > 3
    assert len(lines) - header > 100_000 and lines[-1].startswith("time histories:")
