"""The error contract's exceptions (docs/replay.md, "Errors and exit codes").

* :class:`UserError`: bad input from the user (an argument, a parameter, a file's content).
  Its message is one line naming the input, the value and what is allowed; the command prints
  it and exits 2, without a traceback.
* :class:`OutputError`: an output could not be written (disk full, I/O error): one line, exit 1.
* :class:`NothingProduced`: the run finished but produced none of what it was asked for
  (e.g. zero prediction blocks): one line with the reasons counted, exit 3.

Anything else is an internal error and keeps its traceback.
"""

from __future__ import annotations

EXIT_OUTPUT = 1
EXIT_USER = 2
EXIT_NOTHING = 3
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports a reader that went away


class UserError(ValueError):
    """Bad input from the user; the message names the input, the value and what is allowed."""


class OutputError(RuntimeError):
    """An output that could not be written (disk full, I/O error); the message names it."""


class NothingProduced(RuntimeError):
    """A run that produced nothing it was asked for; the message counts the reasons."""
