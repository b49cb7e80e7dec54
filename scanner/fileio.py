"""Writing a file so that a crash leaves either the old file or the whole new one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from scanner.errors import InputError

__all__ = ["atomic_write"]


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
    path = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(suffix=path.suffix, prefix=".tmp-", dir=path.parent)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if not path.parent.is_dir():
            reason = f"directory {path.parent} does not exist"
        raise InputError(f"cannot write {what} to {path}: {reason}") from exc
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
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
