"""The ``triscan`` command line: one module per command under :mod:`scanner.cli`.

Every user mistake and device failure ends in one line on stderr,
``triscan: error: ...``, and a non-zero exit status; never a traceback.
Commands from other packages (``triscan calibrate``, from :mod:`calibration`)
plug in through the ``triscan.commands`` entry point: each names a function
``add_parser(subparsers)``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import Any

from scanner.cli import (
    batch,
    cloud,
    decode,
    devices,
    doctor,
    firmware,
    laser_cloud,
    merge,
    mesh,
    reconstruct,
    resume,
    scan,
    ui,
)
from scanner.cli.common import EXIT_ERROR, EXIT_INTERRUPTED
from scanner.errors import TriscanError

__all__ = ["build_parser", "main"]

#: The commands of :mod:`scanner` itself, in the order ``--help`` lists them.
COMMANDS = (scan, resume, reconstruct, batch, mesh, merge, devices, doctor, decode, cloud,
            laser_cloud, firmware, ui)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (ours and the plugged-in ones)."""
    parser = argparse.ArgumentParser(
        prog="triscan",
        description="Drive a laser-turntable 3D scanner (or its simulator) and write point clouds.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for serial traffic)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    COMMANDS[0].add_parser(sub)
    for ep in sorted(entry_points(group="triscan.commands"), key=lambda e: e.name):
        ep.load()(sub)
    for module in COMMANDS[1:]:
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``triscan`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    previous = _stop_on_sigterm()
    try:
        return int(args.func(args))
    except TriscanError as exc:
        print(f"triscan: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("triscan: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _stop_on_sigterm() -> Any:
    """SIGTERM (``kill``, a service manager, a closed terminal session) ends a command as
    Ctrl-C does: lasers off, projector blank, steps kept, one line; the previous handler,
    or None where handlers cannot be set (not the main thread)."""

    def terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt("SIGTERM")

    try:
        return signal.signal(signal.SIGTERM, terminate)
    except ValueError:  # not the main thread: leave signals to the program that runs us
        return None


if __name__ == "__main__":
    sys.exit(main())
