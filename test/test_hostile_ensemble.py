"""Today's ensemble twin, band alarm and lane-batched sweeps, tried as a hostile new user
would (the style of test_hostile.py): bad input is one line naming it, exit code 2, no
traceback; help is help."""

import pytest

from gear_vibration.cli import main


@pytest.mark.parametrize("command", [["replay"], ["sweep"], ["simulate"], ["report"], ["calibrate"]])
def test_help_of_a_command_with_the_node_settings_prints(command, capsys):
    # a setting's description holds "5-95 % band": argparse %-formats help strings
    assert main(command + ["--help"]) == 0
    out, err = capsys.readouterr()
    assert "usage: gear-vibration" in out and "Traceback" not in err
