"""Atomic file writes (nothing half-written survives a kill) and the overwrite check.

Every output is first written to a temporary file beside its target, named
``.NAME.tmp-PID``, fsync'ed and then renamed over the target in one step
(``os.replace``). A kill during the write leaves the old file untouched and the
temporary file behind; the next write of the same target removes such leftovers
of processes that are no longer running.

Only regular files are replaced that way. A character device or a FIFO as the
target (``--gif /dev/null``, ``--json /dev/stdout`` on a terminal or a pipe) is
written through, never renamed over: even as root, ``/dev/null`` stays a device.
Every other kind of target is refused with :class:`OutputFileError` before
anything is written: a symbolic link to a regular file or a dangling one (a link
is never replaced and never followed to a file elsewhere), a block device, a
socket.
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path
from typing import Any, Callable

_TMP_MARK = ".tmp-"

#: What :func:`output_kind` calls a target: absent, a regular file, or written through.
NEW, REGULAR, WRITE_THROUGH = "new", "regular", "write-through"


class OutputFileError(ValueError):
    """An output path that must not be written: it names the path and what it is."""


def _is_write_through(mode: int) -> bool:
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def output_kind(path: str | os.PathLike, *, what: str = "output") -> str:
    """How ``path`` may be written: :data:`NEW`, :data:`REGULAR` (atomic replace) or
    :data:`WRITE_THROUGH` (a character device or a FIFO, also behind a symbolic link).

    Raises:
        IsADirectoryError: ``path`` is a folder (or a link to one).
        OutputFileError: ``path`` is a dangling symbolic link, a link to a regular file,
            a block device, a socket or another kind of file that is not a regular one.
    """
    path = Path(path)
    try:
        own = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file is named by the folder checks
        return NEW
    if stat.S_ISLNK(own.st_mode):
        link = os.readlink(path)
        try:
            mode = os.stat(path).st_mode
        except OSError:  # dangling, a loop, or a folder on its way that is missing
            raise OutputFileError(f"{what} {path} is a symbolic link to {link!r}, which does not exist; "
                                  "refusing to create a file through it (remove the link or name "
                                  "another file)") from None
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(21, f"{what} {path} is a folder, not a file")
        if _is_write_through(mode):
            return WRITE_THROUGH
        raise OutputFileError(f"{what} {path} is a symbolic link to {link!r}; refusing to replace the link "
                              "or to write through it (name the file itself)")
    mode = own.st_mode
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(21, f"{what} {path} is a folder, not a file")
    if stat.S_ISREG(mode):
        return REGULAR
    if _is_write_through(mode):
        return WRITE_THROUGH
    kind = "a block device" if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else \
        f"not a regular file (mode {stat.filemode(mode)})"
    raise OutputFileError(f"{what} {path} is {kind}; refusing to write to it")


def temporary_path(path: str | os.PathLike) -> Path:
    """The temporary file of this process for ``path``: ``.NAME.tmp-PID`` in the same folder."""
    path = Path(path)
    return path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}")


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # exists (another user's), or not a pid we can judge: leave it
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove ``.NAME.tmp-PID`` files of ``path`` left by processes that no longer run.

    Returns:
        The files removed.
    """
    path = Path(path)
    prefix = f".{path.name}{_TMP_MARK}"
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        pid_text = entry.name[len(prefix):] if entry.name.startswith(prefix) else ""
        if not pid_text.isdigit():
            continue
        pid = int(pid_text)
        if pid != os.getpid() and _pid_running(pid):
            continue
        try:
            entry.unlink()
            removed.append(entry)
        except OSError:
            pass
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Create ``path`` by ``write(tmp_path)`` into a temporary file beside it, then rename.

    Leftover temporary files of ``path`` from interrupted writes are removed first.
    The temporary file is fsync'ed and given ordinary permissions (0644) before
    ``os.replace`` makes it visible in one step; on any error it is removed and
    ``path`` is left as it was.

    A character device or a FIFO (``/dev/null``, a terminal, a pipe) is written
    through instead: the content goes to a private temporary file first, then is
    copied into the device, which stays what it was. Any other target that is not a
    regular file is refused (:func:`output_kind`).

    Args:
        path: the file to create or replace.
        write: writes the whole content to the path it is given.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        IsADirectoryError: ``path`` is a folder.
        OutputFileError: ``path`` is neither a regular file nor absent nor a character
            device or FIFO (see :func:`output_kind`).
        OSError: the write itself failed (e.g. ``ENOSPC`` from ``/dev/full``; the
            message names ``path``).
    """
    path = Path(path)
    if output_kind(path) == WRITE_THROUGH:
        return _write_through(path, write)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        write(str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        # Checked again just before the rename: what appeared at ``path`` meanwhile
        # must not be replaced either, unless it is a regular file.
        if output_kind(path) == WRITE_THROUGH:
            _copy_into(tmp, path)
        else:
            os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise
    return path


def _write_through(path: Path, write: Callable[[str], None]) -> Path:
    """``write`` into a private temporary file, then copy it into the device or FIFO ``path``."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:40]}{_TMP_MARK}", suffix=".out")
    os.close(fd)
    try:
        write(tmp)
        _copy_into(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
    return path


def _copy_into(source: str | os.PathLike, path: Path) -> None:
    """Copy ``source`` into the character device or FIFO ``path`` (never creating or replacing a file)."""
    # No O_CREAT: nothing is created if the device vanished meanwhile. O_NONBLOCK makes
    # opening a FIFO that nobody reads fail at once (ENXIO) rather than hang.
    flags = os.O_WRONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            raise OSError(exc.errno, "cannot write: it is a FIFO that no process is reading", str(path)) from None
        raise OSError(exc.errno, f"cannot open for writing: {exc.strerror}", str(path)) from None
    try:
        mode = os.fstat(fd).st_mode
        if not _is_write_through(mode):  # replaced between the check and the open
            raise OutputFileError(f"{path} changed while it was being written (now {stat.filemode(mode)}); "
                                  "nothing written")
        os.set_blocking(fd, True)  # a FIFO with a slow reader must not end in EAGAIN
        # unbuffered: a failed write (ENOSPC) is reported once, here, not again at close
        with open(source, "rb") as src:
            while chunk := src.read(1 << 20):
                view = memoryview(chunk)
                while view:
                    try:
                        view = view[os.write(fd, view):]
                    except OSError as exc:
                        raise OSError(exc.errno, f"writing failed: {exc.strerror}", str(path)) from None
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_savefig(fig: Any, path: str | os.PathLike, **kwargs: Any) -> Path:
    """``fig.savefig(path, **kwargs)``, atomically (see :func:`atomic_write`).

    The format follows ``path``'s suffix (``.png`` when it has none), since the
    temporary file's name has no meaningful suffix.
    """
    path = Path(path)
    fmt = kwargs.pop("format", None) or (path.suffix[1:].lower() or "png")
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, **kwargs))


def refuse_overwrite(path: str | os.PathLike, force: bool, *, what: str = "output") -> Path:
    """Check that ``path`` may be written as a file; refuse to replace one unless ``force``.

    Args:
        path: the output file.
        force: replace an existing file.
        what: how the file is named in the error (e.g. ``"--gif"``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        FileExistsError: ``path`` exists and ``force`` is false.
        IsADirectoryError: ``path`` is a folder.
        NotADirectoryError: a parent of ``path`` is a file.
        PermissionError: the folder that would hold ``path`` (for a device or FIFO: the
            device itself) cannot be written.
        OutputFileError: ``path`` is a kind of file that is never written (a dangling
            symbolic link, a link to a file, a block device, a socket; see :func:`output_kind`).
    """
    path = Path(path)
    kind = output_kind(path, what=what)
    if kind != NEW and not force:
        raise FileExistsError(17, f"{what} {path} exists; pass --force to overwrite it")
    if kind == WRITE_THROUGH:  # written in place: its folder need not be writable, the device must be
        if not os.access(path, os.W_OK):
            raise PermissionError(13, f"{what}: {path} is not writable")
        return path
    check_writable_folder(path.parent, what=f"{what} {path}")
    return path


def check_writable_folder(folder: str | os.PathLike, *, what: str = "output") -> Path:
    """Check that ``folder`` is (or can be created as) a folder this process can write.

    Raises:
        NotADirectoryError: ``folder`` or one of its parents is a file.
        PermissionError: the folder (or the existing parent it would be created in)
            is not writable.
    """
    folder = Path(folder)
    probe = folder
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise NotADirectoryError(20, f"{what}: {probe} is a file, not a folder")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(13, f"{what}: folder {probe} is not writable")
    return folder
