"""The compiler of the processing kernels: numba's ``njit``, or None where it cannot be used.

``TRISCAN_JIT=0`` in the environment keeps the kernels off (their fallbacks give the
same results): for machines where compiling costs more than it saves, e.g. an emulated
qemu guest.  Each kernel module says ``AVAILABLE = njit is not None``.
"""

from __future__ import annotations

import os

try:
    if os.environ.get("TRISCAN_JIT", "1") == "0":
        raise ImportError("compiled kernels switched off by TRISCAN_JIT=0")
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; this keeps a fallback
    njit = None

__all__ = ["njit"]
