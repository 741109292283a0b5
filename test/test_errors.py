"""The error contract, tried as a careless or hostile user would (docs/replay.md, "Errors and exit codes").

Every subcommand gets bad arguments, values, files and config edits. Each case asserts what
the contract promises: exit code 2, no traceback, one line on stderr, and that line names
the culprit (the option, parameter, file or key) and what is allowed. Most cases run
in-process through ``cli.main`` (fast); a representative few run as real processes, where
a traceback, a hang or a wrong exit code would show as they would to a user.
"""

import hashlib
import os
import subprocess
import sys
import time

import pytest

from conftest import ROOT
from gear_vibration.cli import main
from gear_vibration.config import DEFAULT_CONFIG
from support.telemetry import write_rig_bag


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    bag = write_rig_bag(d / "rig.mcap", lambda t: 1500.0, lambda t: 800.0, 1.0)
    (d / "empty.mcap").write_bytes(b"")
    (d / "text.mcap").write_text("this is not a recording\n")
    (d / "folder").mkdir()
    (d / "folder" / "x.txt").write_text("x")
    (d / "junk.yaml").write_text("gear_pair: [unclosed\n")
    cut = bag.read_bytes()
    (d / "cut.mcap").write_bytes(cut[: len(cut) // 2])
    config = DEFAULT_CONFIG.read_text()
    edits = {
        "dup.yaml": config.replace("  module: 6 mm\n", "  module: 6 mm\n  module: 7 mm\n"),
        "undercut.yaml": config.replace("teeth: [35, 45]", "teeth: [15, 45]"),
        "relief.yaml": config.replace("long:  {length: 6 mm", "long:  {length: 60 mm"),
        "deep_relief.yaml": config.replace("long:  {length: 6 mm", "long:  {length: 40 mm"),
        "units.yaml": config.replace("module: 6 mm", "module: 6 kg"),
        "list.yaml": "- just\n- a list\n",
        "plain.yaml": config,
        "config.png": config,  # a configuration under a figure's name: --plot on it is the same-file case
    }
    for name, text in edits.items():
        (d / name).write_text(text)
    return d


def _run(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# (argv with {d} for the inputs folder and {t} for a scratch folder, words the message must hold)
BAD = [
    # replay: files
    (["replay", "{d}/rig.mcap", "-o", "{d}/rig.mcap"], ["-o", "rig.mcap", "same file as the input"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--rrd", "{t}/o.mcap"], ["--rrd", "o.mcap", "same file"]),
    (["replay", "{d}/nope.mcap", "-o", "{t}/o.mcap"], ["nope.mcap", "does not exist", "allowed"]),
    (["replay", "{d}/empty.mcap", "-o", "{t}/o.mcap"], ["empty.mcap", "empty", "allowed"]),
    (["replay", "{d}/text.mcap", "-o", "{t}/o.mcap"], ["text.mcap", "not an MCAP file", "allowed"]),
    # a folder is a bag folder (metadata.yaml) or a folder of recordings (replayed at fleet scale)
    (["replay", "{d}/folder", "-o", "{t}/o.mcap"], ["folder", "holds no .mcap file and no bag folder"]),
    (["replay", "{d}/rig.mcap", "-o", "{d}/folder"], ["-o", "folder", "already exists and is not empty"]),
    (["replay", "{d}/rig.mcap", "-o", "/proc/none/o.mcap"], ["-o", "/proc/none/o.mcap", "cannot create"]),
    # replay: values
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--block-rate", "0"], ["--block-rate", "0", ">= 5", "200"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--block-rate", "-40"], ["--block-rate", "-40", ">= 5"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--block-rate", "nan"], ["--block-rate", "nan", "finite"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--output-rate", "1e9"], ["--output-rate", "1e9", "200000"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--max-gap", "-1"], ["--max-gap", "-1"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--max-hold", "0"], ["--max-hold", "0"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--max-speed", "inf"], ["--max-speed", "inf"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--max-torque", "ten"], ["--max-torque", "ten", "not a number"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--gap", "wait"], ["--gap", "wait", "hold", "restart"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--speed-unit", "rps"], ["--speed-unit", "rps", "rpm"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--torque-unit", "kg"],
     ["--torque-unit", "'kg' is not a unit of torque", "kN*m"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured-sample-period", "2"],
     ["--measured-sample-period", "2", "<= 1 s"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured-gain", "inf"], ["--measured-gain", "inf", "finite"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured-output", "speed"],
     ["--measured-output", "speed", "mesh_force"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--measured", "/rig/temperature", "--measured-output", "mesh_force",
      "--measured-unit", "um"], ["measured unit 'um' is not a unit of mesh_force", "allowed N, kN"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--relief", "medium"], ["relief", "medium", "none, short, long"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--speed", "/rig/speed:data[0]"],
     ["'data'", "not an array", "[0]"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--speed", "/rig/speed:speed"], ["no field 'speed'", "data"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--speed", "/nope"], ["has no topic /nope", "/rig/speed"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--speed", "/chatter"], ["'data' is str, not a number"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--config", "{d}/junk.yaml"], ["junk.yaml", "not valid YAML"]),
    # replay at scale: refused in the client, before any worker
    (["replay", "{d}/rig*.mcap", "-o", "{t}/segs", "--segments", "2"],
     ["--segments 2", "splits one recording", "rig*.mcap", "1 recording", "allowed"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--warmup", "0.1"], ["--warmup 0.1", "only with --segments"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--segments", "2"], ["-o", "o.mcap", "allowed a folder path"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/o.mcap", "--torque", "/rig/torque:data.x"],
     ["data.x", "float before 'x' has no fields"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/segs", "--segments", "2", "--speed", "/rig/speed:speed"],
     ["rig.mcap", "--speed /rig/speed:speed", "no field 'speed'", "allowed: data"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/segs", "--segments", "2", "--scheduler", "tcp://127.0.0.1"],
     ["--scheduler", "'tcp://127.0.0.1' is not a scheduler address", "tcp://HOST:PORT"]),
    (["sweep", "speed", "--scheduler", "http://127.0.0.1:8786"], ["'http://127.0.0.1:8786'", "tls://HOST:PORT"]),
    (["replay", "{d}/rig.mcap", "-o", "{t}/segs", "--segments", "100"],  # 1 s: 39 blocks of 25 ms
     ["--segments 100", "rig.mcap", "blocks of 25.0 ms", "allowed at most 39 segments"]),
    # bag recover
    (["bag", "recover", "{d}/rig.mcap", "-o", "{d}/rig.mcap"], ["-o", "same file as IN"]),
    (["bag", "recover", "{d}/text.mcap", "-o", "{t}/r.mcap"], ["text.mcap", "not an MCAP file"]),
    (["bag", "recover", "{d}/folder", "-o", "{t}/r.mcap"], ["folder", "without metadata.yaml"]),
    (["bag"], ["bag_command", "required"]),
    # simulate / modes / stiffness
    (["simulate", "--speed", "inf", "--torque", "100"], ["--speed", "inf", "finite", "r/min"]),
    (["simulate", "--speed", "-100", "--torque", "100"], ["--speed", "-100", ">= 0"]),
    (["simulate", "--speed", "0.05", "--torque", "100"], ["speed 0.05 r/min", "GiB", "hunting period", "allowed"]),
    (["simulate", "--speed", "1000", "--torque", "nan"], ["--torque", "nan"]),
    (["simulate", "--speed", "1000", "--torque", "100", "--dt", "0"], ["--dt", "0", "us"]),
    (["simulate", "--speed", "1000", "--torque", "100", "-o", "{d}/folder"], ["-o", "is a folder"]),
    (["simulate", "--speed", "1000"], ["--torque", "required"]),
    (["simulate", "--speed", "1000", "--torque", "100", "-o", "{d}/rig.mcap"],
     ["-o", "rig.mcap", "is an MCAP recording", "allowed a path that holds no recording"]),
    # the table extracted from --bag is named as the user named it, not by its temporary file
    (["calibrate", "{t}/m.csv", "--bag", "{d}/rig.mcap", "--measure", "mean_force_n=/rig/speed", "--fit",
      "mesh.zeta_m=0.01:0.2", "-o", "{t}/c.yaml", "--settle", "0.1"], ["measurements", "/m.csv:", "need more values than parameters"]),
    (["calibrate", "{t}/meas.csv", "--bag", "{d}/rig.mcap", "--measure", "p2p_force_n=/rig/speed", "--extract-only",
      "-o", "{t}/c.yaml"], ["-o with --extract-only", "meas.csv", "allowed -o without it"]),
    (["modes", "--speed", "nan"], ["--speed", "nan", "finite"]),
    (["modes", "--relief", "medium"], ["relief design 'medium'", "none, short, long"]),
    (["stiffness", "--samples", "0"], ["--samples", "0", ">= 16"]),
    (["stiffness", "--samples", "2.5"], ["--samples", "2.5", "integer"]),
    (["stiffness", "--load", "-5"], ["--load", "-5", "> 0"]),
    # sweep / report
    (["sweep", "speed", "--step", "0"], ["--step", "0", "> 0"]),
    (["sweep", "speed", "--stop", "90000"], ["--stop", "90000", "speed sweep", "30000"]),
    (["sweep", "speed", "--start", "3000", "--stop", "1000"], ["--stop", "below --start"]),
    (["sweep", "speed", "--step", "0.0001"], ["--step", "points", "100000"]),
    (["sweep", "speed", "--workers", "0"], ["--workers", "0", ">= 1"]),
    (["sweep", "speed", "--reliefs", "medium"], ["relief design 'medium'"]),
    (["sweep", "sideways"], ["sideways", "speed", "torque"]),
    (["report", "--speed-step", "0"], ["--speed-step", "0", ">= 1"]),
    (["report", "-o", "{d}/rig.mcap"], ["-o", "rig.mcap", "is a file", "folder"]),
    (["sweep", "torque", "-o", "/proc/none/t.csv"], ["-o", "/proc/none/t.csv", "cannot create"]),
    (["simulate", "--speed", "1000", "--torque", "100", "--config", "{d}/plain.yaml", "-o", "{d}/plain.yaml"],
     ["-o", "plain.yaml", "same file as --config"]),
    (["replay", "{d}/rig.mcap", "-o", "{d}/plain.yaml", "--config", "{d}/plain.yaml"], ["-o", "same file as --config"]),
    (["stiffness", "--config", "{d}/config.png", "--plot", "{d}/config.png"], ["--plot", "same file as --config"]),
    (["report", "--torque-step", "-1"], ["--torque-step", "-1"]),
    # config files and edits
    (["modes", "--config", "{d}/nope.yaml"], ["nope.yaml", "does not exist"]),
    (["modes", "--config", "{d}/folder"], ["folder", "is a folder"]),
    (["modes", "--config", "{d}/junk.yaml"], ["junk.yaml", "not valid YAML", "line"]),
    (["modes", "--config", "{d}/list.yaml"], ["list.yaml", "mapping"]),
    (["modes", "--config", "{d}/dup.yaml"], ["dup.yaml", "duplicate key 'module' at line 10, first given at line 9"]),
    (["modes", "--config", "{d}/undercut.yaml"], ["15 teeth is undercut", "at least 18"]),
    (["modes", "--config", "{d}/relief.yaml"], ["reliefs.long.length", "60 mm", "0.05"]),
    (["modes", "--config", "{d}/deep_relief.yaml"], ["reliefs.long.length", "40 mm", "path of contact"]),
    (["modes", "--config", "{d}/units.yaml"], ["gear_pair.module", "6 kg", "[mass]"]),
    # the ROS programs' own options (refused before anything starts)
    (["demo", "--relief", "medium"], ["relief design 'medium'", "none, short, long"]),
    (["demo", "--ramp", "-5"], ["--ramp", "-5", ">= 0"]),
    (["demo", "--speed", "0"], ["--speed", "0", "> 0"]),
    (["demo", "--out", "{d}/rig.mcap"], ["--out", "rig.mcap", "a folder"]),
    (["demo", "--ensemble", "8"], ["--ensemble 8", "no uncertainty: section", "--ensemble 1"]),
    (["demo", "--ensemble", "1.5"], ["--ensemble", "1.5", "an integer"]),
    (["rig", "--rate", "0"], ["--rate", "0", ">= 0.1"]),
    (["rig", "--duration", "inf"], ["--duration", "inf"]),
    (["rig", "--profile", "zigzag"], ["--profile", "zigzag", "runup"]),
    (["frobnicate"], ["frobnicate", "choose from"]),
    # a report's folder holding its own configuration (its findings.json or page went over it)
    (["report", "--config", "{d}/plain.yaml", "-o", "{d}"], ["-o", "is a folder holding --config", "plain.yaml"]),
    (["detection-study", "--config", "{d}/plain.yaml", "-o", "{d}"], ["-o/--output", "is a folder holding --config"]),
    # a figure's format is its suffix: refused before any work, not by matplotlib after it
    (["stiffness", "--plot", "{t}/st.txt"], ["--plot", "st.txt", "allowed .png, .pdf, .svg"]),
    (["sweep", "speed", "--plot", "{t}/p.xyz"], ["--plot", "p.xyz", "allowed .png, .pdf, .svg"]),
    (["demo", "--measured", "--figure", "{t}/f.yaml"], ["--figure", "f.yaml", "allowed .png"]),
    (["demo", "--measured", "--config", "{d}/config.png", "--figure", "{d}/config.png", "--out", "{t}/demo"],
     ["--figure", "config.png", "same file as --config"]),
]


@pytest.mark.parametrize("argv, words", BAD, ids=[" ".join(a).replace("{d}/", "").replace("{t}/", "") for a, _ in BAD])
def test_bad_input_is_one_line_naming_the_culprit_and_exit_2(argv, words, files, tmp_path, capsys):
    argv = [a.format(d=files, t=tmp_path) for a in argv]
    code, out, err = _run(capsys, argv)
    assert code == 2, (code, out, err)
    assert "Traceback" not in err + out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_the_refused_input_is_left_as_it_was(files, capsys):
    bag = files / "rig.mcap"
    before = hashlib.sha256(bag.read_bytes()).hexdigest()
    link = files / "link.mcap"
    link.unlink(missing_ok=True)
    link.symlink_to(bag)
    hard = files / "hard.mcap"
    hard.unlink(missing_ok=True)
    os.link(bag, hard)
    for out in (bag, link, hard, files / "." / "rig.mcap"):
        code, _, err = _run(capsys, ["replay", str(bag), "-o", str(out), "-q"])
        assert code == 2 and "same file as the input" in err, err
    assert hashlib.sha256(bag.read_bytes()).hexdigest() == before
    # nothing was left beside it either
    assert sorted(p.name for p in files.glob(".*partial")) == []


def test_two_outputs_may_share_dev_null_but_not_a_file(files, tmp_path, capsys):
    """-o and --rrd both /dev/null (a dry run): a character device loses nothing to a second
    writer, so the replay runs; the same regular file for both is still refused."""
    code, out, err = _run(capsys, ["replay", str(files / "rig.mcap"), "-o", "/dev/null", "--rrd", "/dev/null", "-q"])
    assert code == 0 and "Traceback" not in err, (code, err)
    code, _, err = _run(capsys, ["replay", str(files / "rig.mcap"), "-o", str(tmp_path / "o.mcap"),
                                 "--rrd", str(tmp_path / "o.mcap"), "-q"])
    assert code == 2 and "are the same file" in err, err


def test_a_table_or_a_figure_is_not_written_over_a_recording(files, capsys):
    """simulate -o (a CSV) and stiffness --plot (a figure) pointed at an MCAP recording, whatever
    its name, are refused and the recording is left as it was."""
    bag = files / "rig.mcap"
    as_table, as_figure = files / "rig-copy.csv", files / "rig-copy.png"
    for copy in (as_table, as_figure):
        copy.write_bytes(bag.read_bytes())
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (bag, as_table, as_figure)}
    for argv in (["simulate", "--speed", "1000", "--torque", "100", "-o", str(as_table)],
                 ["stiffness", "--plot", str(as_figure)]):
        code, _, err = _run(capsys, argv)
        assert code == 2 and "is an MCAP recording" in err, (argv, err)
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in before} == before


def test_a_replay_that_predicts_nothing_exits_3_with_the_reasons(files, tmp_path, capsys):
    """All inputs rejected (speeds above max_speed): the command says why there is nothing."""
    code, out, err = _run(capsys, ["replay", str(files / "rig.mcap"), "-o", str(tmp_path / "o.mcap"), "-q",
                                   "--max-speed", "1000"])
    assert code == 3, err
    assert "no prediction blocks" in err and "200 speed" in err and "out_of_range 200" in err, err
    # the wrong unit: 800 "kN m" is above max_torque, every torque is rejected
    code, _, err = _run(capsys, ["replay", str(files / "rig.mcap"), "-o", str(tmp_path / "o.mcap"), "-q",
                                 "--torque-unit", "kN*m"])
    assert code == 3 and "200 torque" in err and "out_of_range 200" in err, err


def test_config_numbers_in_yaml_1_2_spelling_are_accepted(files, tmp_path, capsys):
    path = tmp_path / "plain.yaml"
    path.write_text(DEFAULT_CONFIG.read_text().replace("module: 6 mm", "module: 6e-3"))
    code, out, err = _run(capsys, ["modes", "--config", str(path)])
    assert code == 0, err
    assert "lowest torsional mode" in out


def _cli(args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "gear_vibration", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


def _cli_all(commands, timeout=120, **kw):
    """_cli for several independent commands, run side by side; CompletedProcess of each, in order."""
    procs = [subprocess.Popen([sys.executable, "-m", "gear_vibration", *args], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, **kw) for args in commands]
    try:
        done = []
        for args, proc in zip(commands, procs):
            out, err = proc.communicate(timeout=timeout)
            done.append(subprocess.CompletedProcess(args, proc.returncode, out, err))
        return done
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


@pytest.mark.slow
def test_as_processes_bad_input_exits_2_without_traceback(files, tmp_path):
    cases = [
        (["replay", str(files / "cut.mcap"), "-o", str(files / "cut.mcap")], "same file as the input"),
        (["modes", "--speed", "nan"], "--speed"),
        (["stiffness", "--samples", "0"], "--samples"),
        (["simulate", "--speed", "0.05", "--torque", "100"], "hunting period"),
    ]
    for (args, words), run in zip(cases, _cli_all([args for args, _ in cases])):
        assert run.returncode == 2, (args, run.stderr)
        assert "Traceback" not in run.stderr and words in run.stderr, run.stderr
        assert len(run.stderr.strip().splitlines()) == 1, run.stderr


@pytest.mark.slow
def test_demo_with_an_unknown_relief_fails_fast(tmp_path):
    t0 = time.monotonic()
    run = _cli(["demo", "--relief", "medium", "--out", str(tmp_path / "demo")])
    assert run.returncode == 2 and "relief design 'medium' is not defined" in run.stderr, run.stderr
    assert time.monotonic() - t0 < 30  # not the two minutes of waiting for a node that refused
    assert not (tmp_path / "demo" / "node.log").exists()  # no node was started


@pytest.mark.slow
def test_node_refuses_bad_parameters_in_one_line(tmp_path):
    from rosgraph import graph_env, new_domain

    env = graph_env(new_domain())
    (tmp_path / "ro").mkdir()
    os.chmod(tmp_path / "ro", 0o500)
    cases = [
        ("block_rate:=-40", "parameter block_rate = -40.0: allowed 5.0 .. 200.0"),
        ("block_rate:=fast", "parameter block_rate = 'fast': allowed a number"),
        ("joint_index:=1.5", "parameter joint_index = 1.5: allowed a whole number"),
        ("gap:=wait", "parameter gap = 'wait': allowed hold or restart"),
        ("blok_rate:=10", "parameter blok_rate is not a parameter of the node (did you mean block_rate?)"),
        ("relief:=medium", "relief design 'medium' is not defined"),
        # a folder is a bag folder's name: refused when it holds anything (rosbag2 refuses it too)
        (f"mcap_path:={tmp_path}", f"parameter mcap_path = '{tmp_path}': bag folder {tmp_path} already exists and is not empty"),
        ("mcap_path:=/proc/none/twin.mcap", "parameter mcap_path = '/proc/none/twin.mcap': cannot create its folder"),
        (f"rrd_path:={DEFAULT_CONFIG}", "rrd_path"),
    ]
    if os.geteuid() != 0:  # root writes anywhere: the permission case only means something for a user
        cases.append((f"mcap_path:={tmp_path / 'ro' / 'twin.mcap'}", "not writable"))
    cases = [(["-p", arg], words) for arg, words in cases] + [
        (["--params-file", str(tmp_path / "none.yaml")], "Couldn't parse params file"),
        (["-p", "block_rate"], "Couldn't parse parameter override rule: '-p block_rate'"),
    ]
    # each refusal is a node process of its own, independent of the others: start them all,
    # then read each, so that ten interpreter start-ups share both cores
    for (arg, words), run in zip(cases, _cli_all([["node", "--ros-args", *arg] for arg, _ in cases], env=env)):
        assert run.returncode == 2, (arg, run.stderr[-2000:])
        assert "Traceback" not in run.stderr, run.stderr
        refusal = [line for line in run.stderr.splitlines() if "refusing to start" in line]
        assert len(refusal) == 1 and words in refusal[0], (arg, run.stderr[-2000:])


@pytest.mark.slow
def test_output_cut_off_by_head_is_no_traceback():
    """``gear-vibration modes | head -1``: the reader goes away; no BrokenPipe traceback."""
    cmd = f"{sys.executable} -m gear_vibration modes | head -c 10"
    run = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr, run.stderr
    assert run.stdout.startswith("linearized")


def test_the_python_api_checks_the_node_parameters_ranges():
    """replay(..., block_rate=-40) and the node's parameters share one set of limits."""
    from gear_vibration.config import ConfigError
    from gear_vibration.twin.settings import TwinSettings, check_parameter

    assert check_parameter("block_rate", 100) == 100.0 and isinstance(check_parameter("block_rate", 100), float)
    assert check_parameter("mesh_orders", 5.0) == 5 and isinstance(check_parameter("mesh_orders", 5.0), int)
    for name, value, words in [("block_rate", -40.0, "allowed 5.0 .. 200.0"), ("block_rate", True, "a number"),
                               ("max_hold", float("nan"), "finite"), ("gap", "wait", "hold or restart"),
                               ("relief", 3, "a string")]:
        with pytest.raises(ConfigError, match=f"parameter {name} = .*{words}"):
            check_parameter(name, value)
    with pytest.raises(ConfigError, match="parameter block_rate = -40.0"):
        TwinSettings.defaults(block_rate=-40.0)
    with pytest.raises(ConfigError, match="parameter max_speed = 60000.0"):
        TwinSettings.defaults(max_speed=60000.0 * 3.141592653589793 / 30)


@pytest.mark.slow
def test_demo_refuses_an_ensemble_the_node_would_refuse_before_starting_it(tmp_path):
    """An uncertainty: section whose estimate is not the configuration's value: one line from
    the demo, and no output folder, no node started (before: the node refused after it started,
    with ROS's warnings on the terminal)."""
    config = tmp_path / "uncertain.yaml"
    config.write_text((ROOT / "config" / "gear_pair.yaml").read_text() + "\nuncertainty:\n  parameters:\n"
                      "    - {name: mesh.zeta_m, estimate: 0.05, lower: 0.01, upper: 0.2}\n  spread: [0.2]\n")
    run = _cli(["demo", "--ensemble", "4", "--config", str(config), "--out", str(tmp_path / "demo")])
    assert run.returncode == 2 and "estimate 0.05" in run.stderr and "within 1 %" in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr, run.stderr
    assert not (tmp_path / "demo").exists()
