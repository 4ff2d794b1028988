"""Atomic file writes (nothing half-written survives a kill) and the overwrite check.

Every output is first written to a temporary file beside its target, named
``.NAME.tmp-PID``, fsync'ed and then renamed over the target in one step
(``os.replace``). A kill during the write leaves the old file untouched and the
temporary file behind; the next write of the same target removes such leftovers
of processes that are no longer running.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

_TMP_MARK = ".tmp-"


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

    Args:
        path: the file to create or replace.
        write: writes the whole content to the path it is given.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(21, f"{path} is a folder, not a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        write(str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise
    return path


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
        PermissionError: the folder that would hold ``path`` cannot be written.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(21, f"{what} {path} is a folder, not a file")
    if path.exists() and not force:
        raise FileExistsError(17, f"{what} {path} exists; pass --force to overwrite it")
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
