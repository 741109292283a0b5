"""Command-line parsing under the error contract (docs/replay.md, "Errors and exit codes").

:class:`Parser` reports a bad argument in one line (no usage block) and exits 2;
:func:`number` makes argparse types that refuse NaN, infinities and values outside a range,
naming the value and the range; :func:`unit_of` reads a unit string; :func:`setting_option`
makes a twin setting an option, from its one definition.
"""

from __future__ import annotations

import argparse
import math
import re
import sys

from .units import UnitError, unit_factor


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line: ``prog: error: argument --x: ...``, exit 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def number(low: float | None = None, high: float | None = None, *, integer: bool = False, unit: str = "",
           low_open: bool = False, high_open: bool = False):
    """An argparse ``type``: a finite number in [low, high] (``low_open``: excluding low,
    ``high_open``: excluding high), an integer if ``integer``; the error names the value and
    the range with its unit."""
    unit_text = f" {unit}" if unit else ""
    kind = "an integer" if integer else "a number"
    lo_text = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
    hi_text = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
    allowed = " and ".join(t for t in (lo_text, hi_text) if t)

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}: allowed {kind} {allowed}{unit_text}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite: allowed {kind} {allowed}{unit_text}")
        if ((low is not None and (value <= low if low_open else value < low))
                or (high is not None and (value >= high if high_open else value > high))):
            raise argparse.ArgumentTypeError(f"{text} is out of range: allowed {allowed}{unit_text}")
        return value

    parse.__name__ = "integer" if integer else "number"
    return parse


# tcp:// or tls://, a host name, IPv4 or [IPv6] address, and a port: what a Dask scheduler
# listens on (an address Dask cannot parse would fail later, as its traceback)
_SCHEDULER = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s/:\[\]]+):(\d{1,5})")


def scheduler_address(text: str) -> str:
    """argparse type of ``--scheduler``: tcp://HOST:PORT or tls://HOST:PORT."""
    match = _SCHEDULER.fullmatch(text)
    if match is None or not 1 <= int(match.group(3)) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a scheduler address: allowed tcp://HOST:PORT or "
                                         "tls://HOST:PORT, PORT 1-65535")
    return text


FIGURE_FORMATS = ("png", "pdf", "svg")


def figure_path(text: str):
    """argparse type of a figure's path: its suffix names the format (.png, .pdf or .svg; none,
    as /dev/stdout: PNG), checked before any work, not by matplotlib after it."""
    from pathlib import Path

    path = Path(text)
    suffix = path.suffix.lower().lstrip(".")
    if suffix and suffix not in FIGURE_FORMATS:
        raise argparse.ArgumentTypeError(f"{text!r}: a figure's format is its suffix; allowed "
                                         f"{', '.join('.' + f for f in FIGURE_FORMATS)} (none: PNG)")
    return path


def unit_of(to: str, of: str):
    """An argparse ``type``: a unit string convertible to ``to`` (``of``: the quantity's name
    in the error), read by the package's one unit parser (:func:`~gear_vibration.units.unit_factor`)."""
    def parse(text: str) -> str:
        try:
            unit_factor(text, to, "", of)
        except UnitError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text

    parse.__name__ = f"{of} unit"
    return parse


def setting_option(parser: argparse.ArgumentParser, name: str, default) -> None:
    """``--name-with-dashes``: the twin setting ``name`` as an option, with the type, range,
    choices, unit and description of :data:`~gear_vibration.twin.settings.SETTINGS` (the
    node's parameter of the same name checks the same range)."""
    from .twin.settings import SETTINGS

    setting = SETTINGS[name]
    kwargs = {"choices": setting.choices} if setting.choices else {}
    if setting.kind is not str:
        kwargs["type"] = number(setting.low, setting.high, integer=setting.kind is int, unit=setting.unit)
    unit = f", {setting.unit}" if setting.unit else ""
    # argparse %-formats a help string: a description's "5-95 % band" would break --help
    help = f"{setting.description}{unit} (default, from config/node.yaml: {default!r})".replace("%", "%%")
    parser.add_argument("--" + name.replace("_", "-"), default=default, **kwargs, help=help)
