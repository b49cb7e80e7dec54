"""The ``triscan`` command line.

Every user mistake and device failure ends in one line on stderr,
``triscan: error: ...``, and a non-zero exit status; never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from scanner.errors import InputError, TriscanError

log = logging.getLogger("triscan")

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"resolution {text} out of range")
    return w, h


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="triscan",
        description="Drive a laser-turntable 3D scanner (or its simulator) and write point clouds.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for serial traffic)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    scan = sub.add_parser("scan", help="scan an object on the turntable")
    scan.add_argument("--sim", action="store_true",
                      help="use the rendered simulator instead of hardware")
    scan.add_argument("--object", default="vase", metavar="NAME|FILE",
                      help="simulator: built-in object or STL/OBJ/PLY in mm (default: vase)")
    scan.add_argument("--steps", type=_positive_int, default=200,
                      help="table positions over a full turn (default: 200)")
    scan.add_argument("--lasers", default="left,right",
                      help="lasers to use, comma-separated (default: left,right)")
    scan.add_argument("--seed", type=int, default=0, help="simulator random seed")
    scan.add_argument("--calibration", type=Path, metavar="FILE",
                      help="calibration file (with --sim and no file given, the simulator's "
                           "exact calibration is written next to --out and used)")
    scan.add_argument("--out", type=Path, default=Path("scan.ply"), metavar="FILE.ply",
                      help="point cloud to write (default: scan.ply)")
    scan.add_argument("--preview", type=Path, metavar="FILE.png",
                      help="preview picture (default: --out with .png)")
    scan.add_argument("--port", metavar="PORT",
                      help="serial port or URL of the scanner board (e.g. /dev/ttyACM0, sim://)")
    scan.add_argument("--resolution", type=_resolution, default=(1280, 960), metavar="WxH",
                      help="simulator camera resolution (default: 1280x960)")
    scan.add_argument("--no-noise", action="store_true", help="simulator: noise-free camera")
    scan.add_argument("--firmware", choices=("virtual", "simavr"), default="virtual",
                      help="simulator: the Python virtual firmware, or the real C firmware "
                           "running in simavr (needs ./install.sh's AVR tools)")
    scan.add_argument("--sim-faults", default="", metavar="K=V,...",
                      help="simulator fault injection: drop=P (lost replies), garbage=P "
                           "(corrupt bytes), stall_after=N (board hangs), latency=S (camera)")
    scan.add_argument("--timeout", type=float, default=2.0,
                      help="seconds to wait for each reply from the board (default: 2)")
    scan.add_argument("--no-progress", action="store_true", help="no progress bar")
    scan.set_defaults(func=cmd_scan)

    fw = sub.add_parser("firmware", help="build or flash the board's firmware")
    fw_sub = fw.add_subparsers(dest="action", required=True, metavar="ACTION")
    build = fw_sub.add_parser("build", help="compile firmware/ (make -C firmware)")
    build.add_argument("--board", choices=("cnc_shield", "zum"), default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    build.set_defaults(func=cmd_firmware_build)
    flash = fw_sub.add_parser("flash", help="build and flash the firmware with avrdude")
    flash.add_argument("--port", required=True, help="serial port of the Arduino Uno")
    flash.add_argument("--board", choices=("cnc_shield", "zum"), default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    flash.set_defaults(func=cmd_firmware_flash)
    return parser


def cmd_scan(args: argparse.Namespace) -> int:
    """``triscan scan``."""
    # Heavy imports here, so that --help and argument errors are instant.
    from calibration.file import Calibration
    from scanner.cloud import estimate_normals, render_preview, write_ply
    from scanner.controller import Controller
    from scanner.plugins import load_backend, register_serial_url_handlers
    from scanner.scan import ScanSettings, laser_names, run_scan

    out: Path = args.out
    if out.suffix.lower() != ".ply":
        raise InputError(f"--out {out}: the point cloud is written as PLY; use a .ply name")
    if not out.parent.exists():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    preview = args.preview or out.with_suffix(".png")
    register_serial_url_handlers()
    if not args.sim:
        if not args.port:
            raise InputError("give --port PORT for a real scanner, or --sim for the simulator")
        with Controller(args.port, timeout=args.timeout) as controller:
            info = controller.identify()
            log.info("firmware %s %s on %s", info.name, info.version, args.port)
        raise InputError(
            "scanning real hardware needs a camera backend, which this version does not have "
            "yet; use --sim for the simulator"
        )
    if args.port:
        raise InputError("--port cannot be combined with --sim (the simulator has its own board)")
    rig = load_backend("sim")(
        object=args.object, seed=args.seed, width=args.resolution[0],
        height=args.resolution[1], noise=not args.no_noise, firmware=args.firmware,
        **_sim_faults(args.sim_faults),
    )
    try:
        print(rig.describe(), file=sys.stderr)
        cal_path: Path = args.calibration or out.with_suffix(".calibration.json")
        if args.calibration is None:
            rig.ground_truth.save(cal_path)
            print(f"simulator's exact calibration written to {cal_path}", file=sys.stderr)
        calibration = Calibration.load(cal_path)
        settings = ScanSettings(
            steps=args.steps,
            lasers=laser_names(args.lasers, [las.name for las in calibration.lasers]),
        )
        with Controller(rig.port, timeout=args.timeout) as controller:
            info = controller.identify()
            log.info("firmware %s %s, protocol %s", info.name, info.version, info.protocol)
            bar = _progress_bar(settings.steps, disabled=args.no_progress)
            t0 = time.perf_counter()
            try:
                result = run_scan(controller, rig.camera, calibration, settings,
                                  progress=lambda done, total: bar.update(1))
            finally:
                bar.close()
            elapsed = time.perf_counter() - t0
        cloud = estimate_normals(result.cloud)
        target = out if result.complete else out.with_suffix(".partial.ply")
        write_ply(cloud, target)
        render_preview(cloud, preview)
        render_s = rig.camera.render_seconds
        print(
            f"{len(cloud)} points from {result.steps_done} of {result.steps_total} steps written "
            f"to {target}; preview {preview}; {elapsed:.1f} s "
            f"(rendering {render_s:.1f} s, triscan {elapsed - render_s:.1f} s)",
            file=sys.stderr,
        )
        if result.stopped_by:
            print(f"triscan: error: scan stopped: {result.stopped_by}", file=sys.stderr)
            return EXIT_INTERRUPTED if "interrupted" in result.stopped_by else EXIT_ERROR
        return 0
    finally:
        rig.close()


def _firmware_make(board: str, *targets: str) -> None:
    """Run ``make -C firmware BOARD=board targets...``; InputError with make's last line."""
    import shutil
    import subprocess

    folder = Path(__file__).resolve().parent.parent / "firmware"
    if not (folder / "Makefile").is_file():
        raise InputError(f"no firmware sources at {folder} (run triscan from a source checkout)")
    for tool, package in (("make", "make"), ("avr-gcc", "gcc-avr avr-libc")):
        if shutil.which(tool) is None:
            raise InputError(f"{tool} is not installed: apt install {package}")
    proc = subprocess.run(["make", "-C", str(folder), f"BOARD={board}", *targets],
                          capture_output=True, text=True)
    sys.stderr.write(proc.stdout)
    if proc.returncode != 0:
        lines = (proc.stderr.strip() or proc.stdout.strip() or "failed").splitlines()
        raise InputError(f"make {' '.join(targets) or 'all'} in {folder} failed: {lines[-1]}")


def cmd_firmware_build(args: argparse.Namespace) -> int:
    """``triscan firmware build``."""
    _firmware_make(args.board, "all")
    return 0


def cmd_firmware_flash(args: argparse.Namespace) -> int:
    """``triscan firmware flash --port PORT``: build, then avrdude over the bootloader."""
    import shutil

    if shutil.which("avrdude") is None:
        raise InputError("avrdude is not installed: apt install avrdude")
    if not Path(args.port).exists():
        raise InputError(f"serial port {args.port} does not exist (is the board plugged in?)")
    _firmware_make(args.board, "all", "flash", f"PORT={args.port}")
    return 0


_FAULTS = {"drop": ("drop_reply", float), "garbage": ("garbage", float),
           "stall_after": ("stall_after", int), "latency": ("latency_s", float)}


def _sim_faults(text: str) -> dict[str, float | int]:
    """Parse ``--sim-faults drop=0.1,stall_after=20`` into simulator keyword arguments."""
    out: dict[str, float | int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, value = item.partition("=")
        if key not in _FAULTS:
            raise InputError(f"--sim-faults: unknown fault {key!r} (known: {', '.join(_FAULTS)})")
        name, kind = _FAULTS[key]
        try:
            out[name] = kind(value)
        except ValueError:
            raise InputError(
                f"--sim-faults: {key} needs a {kind.__name__}, got {value!r}"
            ) from None
    return out


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, *, disabled: bool):
    if disabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="step", desc="scanning", dynamic_ncols=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``triscan`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except TriscanError as exc:
        print(f"triscan: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("triscan: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
