"""Output files that never destroy inputs: same-file checks, write-then-rename, exclusive locks.

* :func:`check_distinct` refuses an output that is the same file as an input or as another
  output: by device and inode for files that exist (hard links, symlinks, ``./a`` vs ``a``),
  by resolved path for those that do not exist yet.
* :class:`AtomicOutput` writes to a temporary file beside the target and renames it over the
  target only when the run has finished, so a failed run never leaves a broken file under the
  final name (a device or FIFO such as ``/dev/full`` is written in place: it cannot be renamed).
* :class:`PathLock` takes an exclusive ``flock`` on ``<path>.lock`` (holding the owner's pid)
  before anything truncates ``path``, so a second writer refuses, naming the holder.
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import stat
from pathlib import Path

from ..errors import UserError


def _identity(path: Path):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def same_file(a, b) -> bool:
    """Whether ``a`` and ``b`` name the same file (existing: same inode; else same resolved path)."""
    ia, ib = _identity(Path(a)), _identity(Path(b))
    if ia is not None and ib is not None:
        return ia == ib
    return Path(a).resolve() == Path(b).resolve()


def check_distinct(inputs: dict, outputs: dict) -> None:
    """Refuse (UserError) an output that is the same file as an input or another output.

    ``inputs`` and ``outputs`` map a name the user knows (``input``, ``-o``, ``--rrd``) to a
    path; None values are ignored. An input that is a folder (a rosbag2 bag) also refuses an
    output inside it.
    """
    inputs = {k: Path(v) for k, v in inputs.items() if v is not None}
    outputs = {k: Path(v) for k, v in outputs.items() if v is not None}
    names = list(outputs)
    for i, name in enumerate(names):
        out = outputs[name]
        for in_name, src in inputs.items():
            inside = src.is_dir() and out.resolve().is_relative_to(src.resolve())
            if same_file(out, src) or inside:
                where = "is inside the bag folder of" if inside else "is the same file as"
                raise UserError(f"{name} {out} {where} {in_name} {src}: an output must not overwrite an input; "
                                "choose another file")
        for other in names[i + 1:]:
            if same_file(out, outputs[other]):
                raise UserError(f"{name} {out} and {other} {outputs[other]} are the same file: "
                                "each output needs its own file")


def check_writable(path, what: str, bag: bool = False) -> Path:
    """Refuse (UserError, naming ``what``) a path that cannot be written: a folder (for a
    ``bag`` output: a folder that is not empty, see io.bag.bag_layout), a folder that cannot be
    created, or one without write permission. Creates the parent folder."""
    path = Path(path)
    if bag and path.suffix == ".mcap" and path.is_dir():
        raise UserError(f"{what} = {str(path)!r} is a folder: allowed an MCAP file path (*.mcap) or a new bag folder")
    if bag:
        from .bag import bag_layout

        try:
            bag_layout(path)  # a bag folder that exists and is not empty is refused there
        except UserError as exc:
            raise UserError(f"{what} = {str(path)!r}: {exc}") from None
    elif path.is_dir():
        raise UserError(f"{what} = {str(path)!r} is a folder: allowed a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what} = {str(path)!r}: cannot create its folder ({exc.strerror})") from None
    if not os.access(path.parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        read_only = bool(os.statvfs(path.parent).f_flag & os.ST_RDONLY)
        raise UserError(f"{what} = {str(path)!r}: not writable "
                        f"({'read-only file system' if read_only else 'permission denied'})")
    return path


def is_regular_target(path: Path) -> bool:
    """A path that is (or will be) a regular file; False for devices, FIFOs and sockets."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError:
        return True


class AtomicOutput:
    """A temporary file beside ``target``; :meth:`commit` renames it over the target,
    :meth:`discard` removes it. ``path`` is where to write."""

    def __init__(self, target):
        self.target = Path(target)
        if is_regular_target(self.target):
            # the same suffix: a writer that picks its form by the name (.mcap: a file, none:
            # a bag folder) picks the target's
            self.path = self.target.with_name(f".{self.target.stem}.{os.getpid()}.partial{self.target.suffix}")
        else:
            self.path = self.target  # /dev/full, a FIFO: written in place
        self.done = False

    def commit(self) -> Path:
        if self.path != self.target and not self.done:
            os.replace(self.path, self.target)
        self.done = True
        return self.target

    def discard(self) -> None:
        if self.path != self.target and not self.done:
            if self.path.is_dir():
                shutil.rmtree(self.path, ignore_errors=True)
            else:
                try:
                    self.path.unlink()
                except FileNotFoundError:
                    pass
        self.done = True


class PathLock:
    """An exclusive lock on ``path`` for this process: ``flock`` on ``<path>.lock``.

    Raises UserError naming ``what``, the path and the holder's pid when another process
    holds it. Released by :meth:`release` or when the process ends (even by SIGKILL).
    """

    def __init__(self, path, what: str):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._fd = None
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UserError(f"{what} = {str(self.path)!r}: cannot create the lock file {self.lock_path} "
                            f"({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise UserError(f"{what} = {str(self.path)!r} is being written by another process (pid {holder}); "
                            "choose another path or stop that process") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:  # a full disk: the lock file is ours (flock held), remove it
            self.lock_path.unlink(missing_ok=True)
            os.close(fd)
            raise UserError(f"{what} = {str(self.path)!r}: cannot write the lock file {self.lock_path} "
                            f"({exc.strerror})") from None
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.lock_path.unlink()
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None
