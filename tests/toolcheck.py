"""Which of the test suite's outside tools this machine lacks (a helper module, not a
conftest: a test imports it by name, whichever conftest pytest loaded first)."""

from __future__ import annotations

import shutil
from pathlib import Path

SIMAVR_HEADERS = Path("/usr/include/simavr")


def simavr_missing() -> str | None:
    """Why the simavr backend cannot run here, or None if its toolchain is installed."""
    if shutil.which("avr-gcc") is None:
        return "avr-gcc is not installed (apt install gcc-avr avr-libc; ./install.sh does)"
    if not SIMAVR_HEADERS.is_dir():
        return f"{SIMAVR_HEADERS} is missing (apt install libsimavr-dev; ./install.sh does)"
    return None
