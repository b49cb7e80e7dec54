"""Writing a file so that a crash leaves either the old file or the whole new one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from scanner.errors import InputError

__all__ = ["atomic_write", "atomic_write_with"]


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
        ``cannot write WHAT to PATH: REASON`` (a missing folder named as such).
    """
    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())

    return atomic_write_with(path, write, what)


def atomic_write_with(path: str | Path, write: Callable[[Path], None], what: str) -> Path:
    """Let ``write(tmp)`` write a temporary file beside ``path``, then rename it to ``path``.

    For writers that want a file name rather than bytes (Open3D's).  The
    temporary file has ``path``'s suffix (writers choose the format by it) and
    is removed if ``write`` fails.

    Raises
    ------
    InputError
        ``cannot write WHAT to PATH: REASON`` for a missing folder, a directory
        at ``path`` or an ``OSError`` while writing; an ``InputError`` from
        ``write`` itself passes through.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"cannot write {what} to {path}: it is a directory")
    try:
        fd, tmp_name = tempfile.mkstemp(suffix=path.suffix, prefix=".tmp-", dir=path.parent)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if not path.parent.is_dir():
            reason = f"folder {path.parent} does not exist"
        raise InputError(f"cannot write {what} to {path}: {reason}") from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); give it the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"cannot write {what} to {path}: {exc.strerror or exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    return path
