"""Another git revision of the package, exported for a benchmark to run beside this checkout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def checked_revision(rev: str) -> str:
    """``rev`` if it names a commit of this repository; else one line and exit code 2 (before any work)."""
    found = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"],
                           capture_output=True, text=True)
    if found.returncode:
        print(f"error: --baseline {rev!r} is not a commit of {ROOT} (allowed: a revision git rev-parse knows, "
              f"e.g. a hash, a branch or HEAD~3)", file=sys.stderr)
        raise SystemExit(2)
    return rev


def export(rev: str, into: Path) -> Path:
    """The package files of revision ``rev`` (``gear_vibration``, ``config``, ``package.xml``,
    ``setup.py``) in the folder ``into``, exported by git archive: no build products, no numba cache."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "gear_vibration", "config", "package.xml",
                              "setup.py"], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def at_least_one(name: str, value: int) -> int:
    """``value`` of option ``name`` if it is 1 or more; else one line and exit code 2."""
    if value < 1:
        print(f"error: {name} {value} is not allowed (allowed: a whole number, 1 or more)", file=sys.stderr)
        raise SystemExit(2)
    return value
