"""Command-line parsing under the error contract (README: errors and exit codes).

:class:`Parser` reports a bad argument in one line (no usage block) and exits 2;
:func:`number` makes argparse types that refuse NaN, infinities and values outside a range,
naming the value and the range.
"""

from __future__ import annotations

import argparse
import math
import re
import sys


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line: ``prog: error: argument --x: ...``, exit 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def number(low: float | None = None, high: float | None = None, *, integer: bool = False, unit: str = "",
           low_open: bool = False):
    """An argparse ``type``: a finite number in [low, high] (``low_open``: (low, high]), an
    integer if ``integer``; the error names the value and the range with its unit."""
    unit_text = f" {unit}" if unit else ""
    kind = "an integer" if integer else "a number"
    lo_text = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
    hi_text = "" if high is None else f"<= {high:g}"
    allowed = " and ".join(t for t in (lo_text, hi_text) if t)

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}: allowed {kind} {allowed}{unit_text}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite: allowed {kind} {allowed}{unit_text}")
        if (low is not None and (value <= low if low_open else value < low)) or (high is not None and value > high):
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


def parameter(name: str, unit: str = ""):
    """An argparse ``type`` for an option that sets the node parameter ``name``: the range of
    :data:`~gear_vibration.twin.settings.PARAMETERS` (one source of limits for node and CLI)."""
    from .twin.settings import PARAMETERS

    low, high = PARAMETERS[name].limits
    return number(low, high, integer=isinstance(low, int), unit=unit)
