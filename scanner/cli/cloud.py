"""``triscan cloud``: a calibrated structured-light capture folder turned into a point cloud."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.common import check_output, positive_int, resolution, say

__all__ = ["add_parser", "cmd_cloud"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``cloud`` to the top-level subparsers."""
    cmd = sub.add_parser(
        "cloud", help="triangulate a structured-light capture folder into a point cloud",
        description="Decode a capture folder of any pattern sequence and triangulate it with "
                    "a calibrated projector (triscan calibrate projector). The points are in "
                    "the camera frame, in the calibration's units.")
    cmd.add_argument("folder", type=Path, metavar="CAPTURE_DIR",
                     help="the frames, in name order (numbers compared as numbers)")
    cmd.add_argument("--sequence", required=True, metavar="NAME|FILE.json",
                     help="what each frame shows: a preset (opencv-graycode, slstudio-gray, "
                          "slstudio-2x3, slstudio-calibration, kamino410) or a pattern-sequence "
                          "file")
    cmd.add_argument("--calibration", required=True, type=Path, metavar="FILE.json",
                     help="calibration with a projector, of the rig that took the frames")
    cmd.add_argument("--projector-size", type=resolution, metavar="WxH",
                     help="with a preset: the projector's resolution if not the preset's")
    cmd.add_argument("--frames", default="*", metavar="GLOB",
                     help="only the files matching this, e.g. 'pat*.png' (default: every image)")
    cmd.add_argument("--stride", type=positive_int, default=1, metavar="N",
                     help="keep every N-th pixel in each direction (default 1: all)")
    cmd.add_argument("--max-error", type=float, default=2.0, metavar="PX",
                     help="largest reprojection error of a point in camera or projector, "
                          "pixels (default 2)")
    cmd.add_argument("--out", type=Path, default=Path("cloud.ply"), metavar="FILE.ply",
                     help="point cloud to write (default: cloud.ply)")
    cmd.set_defaults(func=cmd_cloud)


def cmd_cloud(args: argparse.Namespace) -> int:
    """``triscan cloud CAPTURE_DIR --sequence NAME --calibration FILE``."""
    from scanner.errors import InputError
    from scanner.io.calibration_file import Calibration
    from scanner.io.capture import read_capture
    from scanner.io.ply import write_ply
    from scanner.pipeline.capture_cloud import capture_cloud
    from scanner.processing.structured.sequence import PRESETS, load_sequence

    out = check_output(args.out, ".ply", "the cloud is written as .ply")
    if args.projector_size is not None and args.sequence not in PRESETS:
        raise InputError("--projector-size goes with a preset; a sequence file gives its "
                         "projector size")
    if not args.max_error > 0:
        raise InputError(f"--max-error must be positive, got {args.max_error}")
    calibration = Calibration.load(args.calibration)
    if args.projector_size is None and args.sequence in PRESETS and calibration.projector:
        # A preset's projector is its own rig's; the calibration knows this one's.
        model = calibration.projector.model
        size: tuple[int, int] | None = (model.width, model.height)
    else:
        size = args.projector_size
    sequence = load_sequence(args.sequence, size)
    t0 = time.perf_counter()
    images = read_capture(args.folder, sequence, pattern=args.frames)
    result = capture_cloud(images, sequence, calibration, stride=args.stride,
                           max_error_px=args.max_error)
    if not len(result.cloud.points):
        raise InputError(f"{args.folder}: no point triangulated ({result.summary()})")
    write_ply(result.cloud, out)
    say(f"{args.folder}: {result.summary()}; written to {out}; "
        f"{time.perf_counter() - t0:.1f} s")
    return 0
