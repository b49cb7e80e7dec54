"""``triscan doctor``: the set-up checked, each problem with its fix."""

from __future__ import annotations

import argparse
from pathlib import Path

from scanner.cli.common import EXIT_ERROR

__all__ = ["add_parser", "cmd_doctor"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``doctor`` to the top-level subparsers."""
    doc = sub.add_parser("doctor", help="check the set-up: permissions, udev, camera, board, "
                                        "firmware")
    doc.add_argument("--profile", type=Path, metavar="FILE",
                     help="device profile (default ~/.config/triscan/devices.json)")
    doc.set_defaults(func=cmd_doctor)



def cmd_doctor(args: argparse.Namespace) -> int:
    """``triscan doctor``: exit 0 when nothing needs fixing, 1 otherwise."""
    from scanner.devices.doctor import run_checks

    findings = run_checks(args.profile)
    for f in findings:
        print(f"{'ok ' if f.ok else 'FIX'}  {f.check}: {f.message}")
        if f.fix:
            print(f"     -> {f.fix}")
    bad = sum(not f.ok for f in findings)
    print(f"{bad} problem{'s' if bad != 1 else ''} found" if bad else "all checks passed")
    return EXIT_ERROR if bad else 0
