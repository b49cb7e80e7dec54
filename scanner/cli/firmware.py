"""``triscan firmware build|flash``: compile the board's firmware, flash it with avrdude.

Split from :mod:`scanner.cli.main`; the work is :mod:`scanner.devices.firmware`, which
finds the sources whether triscan runs from a checkout or an installed wheel.
"""

from __future__ import annotations

import argparse
import sys

from scanner.devices import firmware

__all__ = ["add_parser", "cmd_firmware_build", "cmd_firmware_flash"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``firmware`` and its actions ``build`` and ``flash`` to the top-level subparsers."""
    fw = sub.add_parser("firmware", help="build or flash the board's firmware")
    fw_sub = fw.add_subparsers(dest="action", required=True, metavar="ACTION")
    build = fw_sub.add_parser("build", help="compile the firmware (make; into firmware/build "
                                            "in a checkout, else ~/.cache/triscan)")
    build.add_argument("--board", choices=firmware.BOARDS, default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    build.set_defaults(func=cmd_firmware_build)
    flash = fw_sub.add_parser("flash", help="build and flash the firmware with avrdude")
    flash.add_argument("--port", required=True, help="serial port of the Arduino Uno")
    flash.add_argument("--board", choices=firmware.BOARDS, default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    flash.set_defaults(func=cmd_firmware_flash)


def _report(result: firmware.FirmwareBuild) -> None:
    # make's own lines (compiler, avr-size) go to stderr as before; stdout gets where
    # the hex is, since outside a checkout it lands in a cache folder.
    sys.stderr.write(result.log)
    use = ""
    if result.flash_bytes is not None and result.ram_bytes is not None:
        use = f" (flash {result.flash_bytes} bytes, RAM {result.ram_bytes} bytes)"
    print(f"firmware for {result.board}: {result.hex}{use}")


def cmd_firmware_build(args: argparse.Namespace) -> int:
    """``triscan firmware build [--board B]``."""
    _report(firmware.build(args.board))
    return 0


def cmd_firmware_flash(args: argparse.Namespace) -> int:
    """``triscan firmware flash --port PORT [--board B]``: build, then avrdude (bootloader)."""
    _report(firmware.flash(args.port, args.board))
    return 0
