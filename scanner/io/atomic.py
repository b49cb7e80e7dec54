"""Writing a file so that a crash leaves either the old file or the whole new one.

Every file these writers and the session writer open for writing is opened
through :func:`open_for_writing`: the one seam where a test injects the I/O
errors (EIO, EROFS) a real disk does not give on demand.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from scanner.errors import DiskFull, InputError, StorageError

__all__ = ["FULL_ERRNOS", "atomic_write", "atomic_write_with", "open_for_writing",
           "replace_file", "replace_file_with", "storage_error", "write_all"]

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""Error numbers of a full disk or an exhausted quota (:class:`~scanner.errors.DiskFull`)."""


def open_for_writing(path: str | Path, mode: str = "wb") -> BinaryIO:
    """Open ``path`` unbuffered for writing (``"wb"``) or appending (``"ab"``).

    Unbuffered, so that a failed write leaves nothing behind in a buffer that
    a later flush or close would append after the file was cut back.  Tests
    replace this function (``monkeypatch``) to make writes fail.
    """
    return open(path, mode, buffering=0)


def write_all(f: BinaryIO, data: bytes) -> None:
    """Write all of ``data`` to the unbuffered file ``f``.

    A raw write may write only part (a disk that fills up in the middle), and
    the next one then raises the ``OSError`` that says why.
    """
    view = memoryview(data)
    while view:
        n = f.write(view)
        if not n:  # a regular file never does this, but an endless loop would be worse
            raise OSError(errno.EIO, os.strerror(errno.EIO), getattr(f, "name", None))
        view = view[n:]


def storage_error(message: str, exc: OSError, path: object = None) -> StorageError:
    """The :class:`~scanner.errors.StorageError` for a failed write: a
    :class:`~scanner.errors.DiskFull` for a full disk or quota.

    Parameters
    ----------
    message : str
        The one line the user reads.
    exc : OSError
        What the operating system said.
    path : object
        What was being written.
    """
    kind = DiskFull if exc.errno in FULL_ERRNOS else StorageError
    return kind(message, path=path if path is not None else exc.filename, errno=exc.errno)


def replace_file(path: str | Path, data: bytes, *, durable: bool = False) -> Path:
    """Replace ``path`` with ``data`` through a temporary file beside it and a rename.

    Like :func:`atomic_write` but raising the ``OSError`` itself, for callers
    that say what failed in their own words (a session names its steps).

    Parameters
    ----------
    path : str or Path
    data : bytes
    durable : bool
        ``fsync`` before the rename, so the data are on disk when this returns.
    """
    return replace_file_with(path, _bytes_writer(data, durable))


def replace_file_with(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Let ``write(tmp)`` write a temporary file beside ``path``, then rename it to ``path``.

    The temporary file has ``path``'s suffix (writers choose the format by it)
    and is removed if anything fails; the ``OSError`` is raised as it came.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(suffix=path.suffix, prefix=".tmp-", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); give it the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write(path: str | Path, data: bytes, what: str, *, durable: bool = False) -> Path:
    """Write ``data`` to ``path`` through a temporary file beside it and a rename.

    Parameters
    ----------
    path : str or Path
    data : bytes
    what : str
        What the file is, for the error message (``"HTML report"``).
    durable : bool
        ``fsync`` before the rename, so the data are on disk when this returns
        (session files: a pulled plug must not lose a completed step).

    Raises
    ------
    InputError
        ``cannot write WHAT to PATH: REASON`` for a missing folder (named as
        such) or a directory at ``path``.
    StorageError
        The same line when the write itself fails: a
        :class:`~scanner.errors.DiskFull` for a full disk or quota.
    """
    return atomic_write_with(path, _bytes_writer(data, durable), what)


def _bytes_writer(data: bytes, durable: bool) -> Callable[[Path], None]:
    def write(tmp: Path) -> None:
        with open_for_writing(tmp, "wb") as f:
            write_all(f, data)
            if durable:
                os.fsync(f.fileno())

    return write


def atomic_write_with(path: str | Path, write: Callable[[Path], None], what: str) -> Path:
    """Let ``write(tmp)`` write a temporary file beside ``path``, then rename it to ``path``.

    For writers that want a file name rather than bytes (Open3D's).  The
    temporary file has ``path``'s suffix (writers choose the format by it) and
    is removed if ``write`` fails.

    Raises
    ------
    InputError
        ``cannot write WHAT to PATH: REASON`` for a missing folder or a
        directory at ``path``; an ``InputError`` from ``write`` itself passes
        through.
    StorageError
        The same line for an ``OSError`` while writing (a
        :class:`~scanner.errors.DiskFull` for a full disk or quota).
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"cannot write {what} to {path}: it is a directory")
    try:
        return replace_file_with(path, write)
    except OSError as exc:
        if not path.parent.is_dir():
            raise InputError(f"cannot write {what} to {path}: folder {path.parent} does not "
                             "exist") from exc
        raise storage_error(f"cannot write {what} to {path}: {exc.strerror or exc}", exc,
                            path) from exc
