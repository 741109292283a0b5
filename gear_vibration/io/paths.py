"""Output files that never destroy inputs: same-file checks, write-then-rename, exclusive locks.

* :func:`check_distinct` refuses an output that is the same file as an input or as another
  output: by device and inode for files that exist (hard links, symlinks, ``./a`` vs ``a``),
  by resolved path for those that do not exist yet.
* :class:`AtomicOutput` writes to a temporary file beside the target and renames it over the
  target only when the run has finished, so a failed run never leaves a broken file under the
  final name (a device or FIFO such as ``/dev/full`` is written in place: it cannot be renamed).
* :class:`PathLock` takes an exclusive ``flock`` on ``<path>.lock`` (holding the owner's pid)
  before anything truncates ``path``, so a second writer refuses, naming the holder.
* :func:`output_files` puts them together for a command's files: checked before any work,
  written under temporary names, renamed over the targets only when the whole run
  succeeded (a failed or interrupted run leaves an old output as it was).
* :func:`write_whole` writes one file that way; :func:`staged_files` does the same for the
  files of a folder that stays where it is (a report beside its resumable cache): written into
  a hidden folder inside it, moved in whole.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import stat
import sys
import tempfile
from pathlib import Path

from ..errors import OutputError, UserError


def _identity(path: Path):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _is_character_device(path: Path) -> bool:
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except OSError:
        return False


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
    output inside it, and an output folder (a report) an input inside it.
    """
    inputs = {k: Path(v) for k, v in inputs.items() if v is not None}
    outputs = {k: Path(v) for k, v in outputs.items() if v is not None}
    names = list(outputs)
    for i, name in enumerate(names):
        out = outputs[name]
        for in_name, src in inputs.items():
            inside = src.is_dir() and out.resolve().is_relative_to(src.resolve())
            holds = out.is_dir() and src.resolve().is_relative_to(out.resolve())  # a folder output is replaced whole
            if same_file(out, src) or inside or holds:
                where = ("is inside the bag folder of" if inside else "is a folder holding" if holds
                         else "is the same file as")
                raise UserError(f"{name} {out} {where} {in_name} {src}: an output must not overwrite an input; "
                                "choose another file")
        for other in names[i + 1:]:
            # a character device (/dev/null) takes any number of writers, none of them losing
            # what another wrote (a terminal interleaves them, as it would two commands)
            if same_file(out, outputs[other]) and not _is_character_device(out):
                raise UserError(f"{name} {out} and {other} {outputs[other]} are the same file: "
                                "each output needs its own file")


def check_writable(path, what: str, bag: bool = False, folder: bool = False) -> Path:
    """Refuse (UserError, naming ``what``) a path that cannot be written: a folder (for a
    ``bag`` output: a folder that is not empty, see io.bag.bag_layout; for a ``folder``
    output: a file), a folder that cannot be created, or one without write permission.
    Creates the parent folder."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise UserError(f"{what} = {str(path)!r} is a file: allowed a folder")
    if bag and path.suffix == ".mcap" and path.is_dir():
        raise UserError(f"{what} = {str(path)!r} is a folder: allowed an MCAP file path (*.mcap) or a new bag folder")
    if bag:
        from .bag import bag_layout

        try:
            bag_layout(path)  # a bag folder that exists and is not empty is refused there
        except UserError as exc:
            raise UserError(f"{what} = {str(path)!r}: {exc}") from None
    elif path.is_dir() and not folder:
        raise UserError(f"{what} = {str(path)!r} is a folder: allowed a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what} = {str(path)!r}: cannot create its folder ({exc.strerror})") from None
    if not os.access(path.parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        read_only = bool(os.statvfs(path if path.exists() else path.parent).f_flag & os.ST_RDONLY)
        raise UserError(f"{what} = {str(path)!r}: not writable "
                        f"({'read-only file system' if read_only else 'permission denied'})")
    return path


def _descriptor_of(path) -> int | None:
    """The file descriptor of this process that ``path`` names through its links (/dev/stdout,
    /dev/fd/1, /proc/self/fd/1: 1), or None."""
    p = Path(path)
    for _ in range(40):  # a chain of links; a loop of them ends here too
        if p.name.isdigit() and p.parent.name == "fd" and str(p.parent.parent) in ("/dev", "/proc/self",
                                                                                  f"/proc/{os.getpid()}"):
            return int(p.name)
        if not p.is_symlink():
            return None
        p = p.parent / os.readlink(p)
    return None


def is_regular_target(path: Path) -> bool:
    """A path that is (or will be) a regular file or a folder, which a temporary one beside it
    can replace; False for devices, FIFOs and sockets, which are written in place, and for
    one of this process's descriptors (``-o /dev/stdout``, whatever stdout is: a temporary file
    renamed over /dev/stdout would replace the link itself)."""
    if _descriptor_of(path) is not None:
        return False
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return True
    return stat.S_ISREG(mode) or stat.S_ISDIR(mode)


def refuse_existing_recording(path, what: str, overwrite: str) -> None:
    """An earlier recording at ``path`` (a non-empty file, or a folder holding MCAP files) is
    not replaced unless the user says so with ``overwrite`` (the option that does: a device
    such as /dev/null, an empty file or folder hold nothing to lose)."""
    p = Path(path)
    # not the hidden temporary files a killed run leaves beside its outputs (.NAME.PID.partial.mcap)
    recordings = [f for f in p.rglob("*.mcap") if not f.name.startswith(".")] if p.is_dir() else []
    if p.is_file() and p.stat().st_size > 0:  # a device or a FIFO is neither a file nor a folder
        held = f"{p.stat().st_size} bytes"
    elif recordings:
        n = len(recordings)
        held = f"a folder of {n} MCAP file{'s' if n != 1 else ''}"
    else:
        return
    raise UserError(f"{what} = {str(path)!r} is an existing recording ({held}): allowed a new path, or "
                    f"{overwrite} to replace it")


def refuse_replacing_recording(path, what: str) -> None:
    """An output that is not a recording (a table, a YAML, a figure) is not written over an MCAP
    recording: ``simulate -o run.mcap`` where a CSV was meant would lose the recording."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a folder, a device; a FIFO's open would wait
            return
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:  # nothing there, unreadable: nothing of a recording to lose
        return
    if not head.startswith(b"\x89"):  # no MCAP file (io.bag, which imports mcap and rosbags, not loaded)
        return
    from .bag import MCAP_MAGIC

    if head.startswith(MCAP_MAGIC):
        raise UserError(f"{what} = {str(path)!r} is an MCAP recording, which this output would replace: allowed "
                        f"a path that holds no recording")


class AtomicOutput:
    """A temporary file beside ``target``; :meth:`commit` renames it over the target,
    :meth:`discard` removes it. ``path`` is where to write."""

    def __init__(self, target):
        # through a symlink to what it names: the rename replaces that file and the link stays
        self.target = Path(os.path.realpath(target)) if Path(target).is_symlink() and is_regular_target(target) \
            else Path(target)
        if is_regular_target(self.target):
            # the same suffix, or none: a writer that picks its form by the name (.mcap: a
            # file, none: a bag folder; a figure's format) picks the target's
            stem, suffix = self.target.stem, self.target.suffix
            name = f".{stem}.{os.getpid()}.partial{suffix}" if suffix else f".{stem}-{os.getpid()}-partial"
            self.path = self.target.with_name(name)
        else:
            self.path = self.target  # /dev/full, a FIFO: written in place
        self.done = False

    def commit(self) -> Path:
        if self.path != self.target and not self.done:
            if self.path.is_dir() and self.target.is_dir():  # a folder: the old one moved aside, then removed
                old = self.target.with_name(f".{self.target.name}.{os.getpid()}.old")
                os.replace(self.target, old)
                os.replace(self.path, self.target)
                shutil.rmtree(old, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):  # an earlier file's permissions stay (a new one: the umask's)
                    shutil.copymode(self.target, self.path)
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


@contextlib.contextmanager
def output_files(outputs: dict, inputs: dict | None = None, folders=(), stream_suffix: str = "", recordings=()):
    """A command's output files, for the whole run: yields ``{name: temporary path}``.

    On entry, before any work, every output is checked (:func:`check_distinct` against the
    ``inputs`` and each other, :func:`check_writable`); each is then written under a
    temporary name beside its target and renamed over it when the block ends without an
    exception. An exception (a failed writer, a run
    that produced nothing, Ctrl-C or SIGTERM raised as KeyboardInterrupt) removes every
    temporary file and leaves the targets as they were; an OSError becomes an OutputError
    naming the output (exit 1).

    ``outputs`` and ``inputs`` map a name the user knows (``-o``, ``--plot``) to a path; None
    values are no output. The outputs named in ``folders`` are folders (a report), written
    whole beside the target and swapped in. A device or FIFO target (``/dev/full``) is
    written from a private temporary file when the run is done, so its write errors surface however the writer
    buffers, and the writer never names a file beside the device; that file ends in
    ``stream_suffix`` where the device's name has no suffix (a writer that picks its form by
    the name: ``.mcap``, one MCAP stream, not a bag folder). An output not named in
    ``recordings`` is refused over an MCAP recording (:func:`refuse_replacing_recording`).
    """
    outputs = {name: Path(p) for name, p in outputs.items() if p is not None}
    check_distinct(inputs or {}, outputs)
    for name, path in outputs.items():
        check_writable(path, name, folder=name in folders)
        if name not in recordings and name not in folders:
            refuse_replacing_recording(path, name)
    scratch = None
    staged = {}
    for name, path in outputs.items():
        if is_regular_target(path):
            staged[name] = AtomicOutput(path)
        else:
            scratch = scratch or Path(tempfile.mkdtemp(prefix="gear_vibration-"))
            staged[name] = _DeviceOutput(path, scratch / (path.name + ("" if path.suffix else stream_suffix)))
    try:
        yield {name: target.path for name, target in staged.items()}
        for name, target in staged.items():
            try:
                target.commit()
            except OSError as exc:
                raise OutputError(f"cannot write {name} {outputs[name]}: {exc.strerror or exc}") from None
    except OSError as exc:
        raise OutputError(f"cannot write {_failed_output(exc, staged)}: {exc.strerror or exc}") from None
    finally:
        for target in staged.values():
            target.discard()
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def write_whole(path, write) -> Path:
    """``write(temporary path)``, then the file renamed to ``path``: a file under its final
    name is always whole (a killed or failed writer leaves the old one, or none)."""
    target = AtomicOutput(path)
    try:
        write(target.path)
        return target.commit()
    finally:
        target.discard()


STAGE_PREFIX = ".staged-"


@contextlib.contextmanager
def staged_files(folder):
    """A hidden folder inside ``folder`` to write files into, for the whole run: when the
    block ends without an exception each file in it is renamed into ``folder`` (over an old
    one of the same name) and the hidden folder removed; an exception removes it and leaves
    ``folder``'s files as they were. A run killed outright (SIGKILL) leaves its hidden folder,
    never a half-written file under a final name; the next run removes the ones whose process
    is gone. Yields the hidden folder's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob(STAGE_PREFIX + "*"):
        pid = old.name[len(STAGE_PREFIX):]
        if old.is_dir() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    stage = folder / f"{STAGE_PREFIX}{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
        for path in sorted(stage.iterdir()):
            os.replace(path, folder / path.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _failed_output(exc: OSError, staged: dict) -> str:
    """The outputs an OSError of a writer concerns: the one whose temporary file it names, or all."""
    for name, target in staged.items():
        if exc.filename is not None and Path(exc.filename) == target.path:
            return f"{name} {target.target}"
    return " or ".join(f"{name} {target.target}" for name, target in staged.items())


class _DeviceOutput:
    """An output to a device or FIFO: written to ``path`` (a private temporary file), copied
    to the target by :meth:`commit`, where a write error of the device raises."""

    def __init__(self, target: Path, path: Path):
        self.target, self.path = target, path

    def commit(self) -> Path:
        fd = _descriptor_of(self.target)
        if fd is not None:  # through the descriptor itself, after what was printed to it
            sys.stdout.flush()
            sys.stderr.flush()
        with open(self.path, "rb") as src, \
                (os.fdopen(os.dup(fd), "wb") if fd is not None else open(self.target, "wb")) as dst:
            shutil.copyfileobj(src, dst)
            dst.flush()
        return self.target

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


class PathLock:
    """An exclusive lock on ``path`` for this process: ``flock`` on ``<path>.lock`` beside the
    resolved path (a symlink to a file locks the file's own), and on the file itself where it
    exists (a hard link: the same inode, another name); :meth:`hold_inode` takes the latter
    once a writer has created the file.

    Raises UserError naming ``what``, the path and the holder's pid when another process
    holds it. Released by :meth:`release` or when the process ends (even by SIGKILL).
    """

    def __init__(self, path, what: str):
        self.path, self.what = Path(path), what
        resolved = self.path.resolve()
        self.lock_path = resolved.with_name(resolved.name + ".lock")
        self._fd = self._inode_fd = None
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
        try:
            self.hold_inode()
        except UserError:
            self.release()
            raise

    def hold_inode(self) -> None:
        """``flock`` the file at ``path`` itself, if it exists (not a device: /dev/full is no one's)."""
        if self._inode_fd is not None or not self.path.is_file():
            return
        fd = os.open(self.path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise UserError(f"{self.what} = {str(self.path)!r} is being written by another process (the same file "
                            "under another name); choose another path or stop that process") from None
        self._inode_fd = fd

    def release(self) -> None:
        if self._inode_fd is not None:
            os.close(self._inode_fd)
            self._inode_fd = None
        if self._fd is None:
            return
        try:
            self.lock_path.unlink()
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None
