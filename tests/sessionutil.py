"""Reading a scan session's ``steps.log`` and comparing clouds, as session tests need."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from scanner.io.ply import read_ply


def session_records(folder: Path) -> int:
    """Complete records in a session's ``steps.log`` (reads only the 16-byte headers).

    Parameters
    ----------
    folder : Path
        The session directory.

    Returns
    -------
    int
        How many whole records the log holds; 0 when it is missing or unreadable (a
        session being created, or one deleted under the test).
    """
    try:
        data = (folder / "steps.log").read_bytes()
    except OSError:
        return 0
    pos = n = 0
    while len(data) - pos >= 16:
        length = struct.unpack_from("<I", data, pos + 8)[0]
        if len(data) - pos - 16 < length:
            break
        pos += 16 + length
        n += 1
    return n


def assert_same_cloud(a: Path, b: Path) -> None:
    """Two PLY clouds hold the same points and colours, bit for bit (and over 1,000 points)."""
    ca, cb = read_ply(a), read_ply(b)
    assert len(ca) > 1000
    assert len(ca) == len(cb)
    assert np.array_equal(ca.points, cb.points)
    assert np.array_equal(ca.colors, cb.colors)
