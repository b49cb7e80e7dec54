"""Running ``triscan`` as a user does, in a subprocess, and checking its one-line errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def triscan(*args: str, cwd: Path, timeout: float = 300,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m scanner ARGS`` in ``cwd``; stdout and stderr captured as text.

    The device profile's folder is ``cwd`` (``XDG_CONFIG_HOME``), so a developer's
    own ``~/.config/triscan/devices.json`` never changes a test.
    """
    full = {**os.environ, "XDG_CONFIG_HOME": str(cwd / ".config"), **(env or {})}
    return subprocess.run([sys.executable, "-m", "scanner", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=full)


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """A non-zero exit, no traceback, exactly one ``triscan: error:`` line holding ``needles``."""
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("triscan: error:")]
    assert len(errors) == 1, proc.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]
