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
import os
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

__all__ = ["build_parser", "console", "main"]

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
    """Run one ``triscan`` command; returns the exit status (the console script is
    :func:`console`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    signals = _StopSignals()
    try:
        return int(args.func(args))
    except TriscanError as exc:
        print(f"triscan: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("triscan: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:
        if signals.received:
            # Ctrl-C or SIGTERM inside a compiled module turns into its own error (Open3D's
            # import gives "ImportError: initialization failed"): it is still the interrupt.
            print("triscan: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        raise
    finally:
        signals.restore()


def console() -> None:
    """The ``triscan`` console script (and ``python -m scanner``): :func:`main`, then exit.

    Once the command has returned, its files are written and closed.  The process then
    ends without Python's module teardown (Open3D's alone takes up to a second, during
    which a SIGTERM could only kill it): threads are joined, exit handlers run and the
    streams flushed, with a SIGTERM meanwhile ending it at once with the same status.
    """
    import atexit
    import threading

    status = main()
    try:
        signal.signal(signal.SIGTERM, lambda signum, frame: os._exit(status))
    except ValueError:  # not the main thread: a normal exit
        sys.exit(status)
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(status)


class _StopSignals:
    """SIGTERM (``kill``, a service manager, a closed terminal session) ends a command as
    Ctrl-C does: lasers off, projector blank, steps kept, one line.  Both are noted in
    ``received``; :meth:`restore` puts the previous handlers back.  Nothing is set
    outside the main thread (signals belong to the program that runs us)."""

    def __init__(self) -> None:
        self.received = False
        self._previous: dict[int, Any] = {}

        def stop(signum: int, frame: object) -> None:
            self.received = True
            raise KeyboardInterrupt("SIGTERM" if signum == signal.SIGTERM else "")

        for sig in (signal.SIGTERM, signal.SIGINT):
            if sig == signal.SIGINT and signal.getsignal(sig) is not signal.default_int_handler:
                continue  # Ctrl-C handled by whoever runs us (or ignored): leave it
            try:
                self._previous[sig] = signal.signal(sig, stop)
            except ValueError:
                return

    def restore(self) -> None:
        """Put the previous handlers back."""
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()


if __name__ == "__main__":
    console()
