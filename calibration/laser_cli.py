"""``triscan calibrate laser``: a laser plane from photographs of the board with the
stripe on it (single frames, no laser-off frame)."""

from __future__ import annotations

import argparse

from scanner.errors import InputError

__all__ = ["add_laser_options", "cmd_calibrate_laser"]


def add_laser_options(cal: argparse.ArgumentParser) -> None:
    """Add the options of ``calibrate laser`` to the ``calibrate`` parser."""


def cmd_calibrate_laser(args: argparse.Namespace, folders: list[str]) -> int:
    """``triscan calibrate laser DIR``."""
    raise InputError("calibrate laser: not available yet")
