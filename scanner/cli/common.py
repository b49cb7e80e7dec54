"""What every ``triscan`` command shares: exit codes, argument types, output checks, the
device options and the progress bar (a listener of a job's events)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from scanner.errors import InputError
from scanner.pipeline.job import Progress, Warned

__all__ = ["EXIT_ERROR", "EXIT_INTERRUPTED", "EXIT_USAGE", "ProgressBar", "add_device_options",
           "angles", "check_output", "number_type", "pair", "positive_int", "progress_bar",
           "resolution", "say"]

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def say(line: str) -> None:
    """Print one line for the user on stderr (stdout stays for data)."""
    import sys

    print(line, file=sys.stderr)


def check_output(out: Path, suffix: str | None = None, why: str = "") -> Path:
    """Check an ``--out`` path before any work: its folder exists, its suffix is right."""
    if suffix is not None and out.suffix.lower() != suffix:
        raise InputError(f"--out {out}: {why}; use a {suffix} name")
    if not out.parent.exists():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    return out


def resolution(text: str) -> tuple[int, int]:
    """argparse type: ``WIDTHxHEIGHT`` in pixels."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"resolution {text} out of range")
    return w, h


def number_type(kind: type, ok: Callable[[float], bool], rule: str) -> Callable[[str], Any]:
    """An argparse ``type`` reading an int or float and checking it: ``rule`` says what
    ``ok`` wants (``"must be at least 1"``), and the error adds the value given."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{rule}, got {text}")
        return value

    return parse


positive_int = number_type(int, lambda v: v >= 1, "must be at least 1")


def angles(text: str) -> tuple[float, ...]:
    """argparse type: ``START:STOP:STEP`` in degrees, as the list of angles."""
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP:STEP in degrees, got {text!r}"
                                         ) from None
    if step <= 0 or stop <= start or (stop - start) / step > 720:
        raise argparse.ArgumentTypeError(f"angles {text}: need START < STOP and 0 < STEP")
    import numpy as np

    return tuple(float(a) for a in np.arange(start, stop + step * 1e-6, step))


def pair(text: str) -> tuple[float, float]:
    """argparse type: two numbers ``A,B``."""
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}") from None
    return a, b


def add_realism_options(parser: argparse.ArgumentParser, *, material: bool = True) -> None:
    """``--sim-realism`` (and ``--sim-material``): the simulator's image formation."""
    parser.add_argument("--sim-realism", choices=("ideal", "webcam"), default="ideal",
                        help="simulator image formation: ideal (the method's floor: no "
                             "speckle, exact frames; default) or webcam (what a webcam and a "
                             "diode laser give: speckle, MJPG, vignetting, depth of field, a "
                             "semi-glossy table)")
    if material:
        parser.add_argument("--sim-material", choices=("matte", "dark", "glossy", "translucent"),
                            default="matte", help="simulator: the object's material "
                                                  "(default: matte)")


def add_device_options(parser: argparse.ArgumentParser) -> None:
    """``--port``, ``--video``, ``--profile``: the real devices, defaulting to the profile's."""
    parser.add_argument("--port", metavar="PORT",
                        help="serial port or URL of the scanner board (default: the device "
                             "profile's; e.g. /dev/ttyACM0)")
    parser.add_argument("--video", metavar="DEVICE",
                        help="camera node (default: the device profile's; e.g. /dev/video0)")
    parser.add_argument("--profile", type=Path, metavar="FILE",
                        help="device profile (default ~/.config/triscan/devices.json; "
                             "`triscan devices set` writes it)")


class ProgressBar:
    """A tqdm bar on stderr that listens to a job: it moves on each ``StepDone`` or
    ``Progress`` event and prints warnings above itself; ``disabled`` shows nothing."""

    def __init__(self, total: int, *, disabled: bool = False, desc: str = "scanning",
                 unit: str = "step", initial: int = 0) -> None:
        self._bar = None
        self._done = initial
        if not disabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True,
                             initial=initial)

    def update(self, n: int = 1) -> None:
        """Move on by ``n``."""
        self._done += n
        if self._bar is not None:
            self._bar.update(n)

    def __call__(self, event: object) -> None:
        """Job listener."""
        if isinstance(event, Progress):  # StepDone too
            if event.done > self._done:
                self.update(event.done - self._done)
        elif isinstance(event, Warned):
            self.write(f"note: {event.message}")

    def write(self, line: str) -> None:
        """A line above the bar."""
        if self._bar is not None:
            import sys

            self._bar.write(line, file=sys.stderr)
        else:
            say(line)

    def close(self) -> None:
        """Remove the bar."""
        if self._bar is not None:
            self._bar.close()


def progress_bar(total: int, *, disabled: bool, desc: str = "scanning", unit: str = "step",
                 initial: int = 0) -> ProgressBar:
    """A :class:`ProgressBar`."""
    return ProgressBar(total, disabled=disabled, desc=desc, unit=unit, initial=initial)
