"""``triscan reconstruct DIR``: a session's points again, without hardware, with another
calibration or other settings (:func:`scanner.pipeline.reprocess.reconstruct`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.cli.common import ProgressBar, check_output, progress_bar, say
from scanner.cli.model_options import add_model_options, model_settings

if TYPE_CHECKING:
    from scanner.pipeline.reprocess import ReconstructOptions

__all__ = ["add_parser", "add_reconstruct_options", "cmd_reconstruct", "reconstruct_options"]


def add_reconstruct_options(parser: argparse.ArgumentParser) -> None:
    """Add the settings a re-processing may change (``reconstruct``, ``batch reconstruct``):
    ``--calibration``, the working volume and the laser or structured-light options."""
    parser.add_argument("--calibration", type=Path, metavar="FILE",
                        help="another calibration (default: the one the scan used)")
    parser.add_argument("--lasers", help="laser scans: the lasers to use, e.g. left")
    parser.add_argument("--min-z", type=float, metavar="MM",
                        help="drop points lower than this above the table")
    parser.add_argument("--max-radius", type=float, metavar="MM",
                        help="drop points farther than this from the axis")
    parser.add_argument("--max-height", type=float, metavar="MM",
                        help="drop points higher than this above the table")
    parser.add_argument("--min-contrast", type=float, metavar="LEVELS",
                        help="laser scans: the stripe's smallest peak (needs --keep-frames)")
    parser.add_argument("--max-width", type=float, metavar="PX",
                        help="laser scans: the widest stripe kept (needs --keep-frames)")
    parser.add_argument("--translucent", action="store_true", default=None,
                        help="laser sessions with kept frames: correct the stripe centres for "
                             "light scattered under a translucent surface")
    parser.add_argument("--max-gap", type=float, metavar="MM",
                        help="structured scans: the ray gap gate")
    parser.add_argument("--max-error", type=float, metavar="PX",
                        help="structured scans: the reprojection gate")
    parser.add_argument("--stride", type=int, help="structured scans: every N-th pixel")


def reconstruct_options(args: argparse.Namespace) -> ReconstructOptions:
    """The :class:`~scanner.pipeline.reprocess.ReconstructOptions` of parsed arguments (see
    :func:`add_reconstruct_options`)."""
    from scanner.pipeline.reprocess import ReconstructOptions

    return ReconstructOptions(lasers=args.lasers, min_z_mm=args.min_z,
                              max_radius_mm=args.max_radius, max_height_mm=args.max_height,
                              min_contrast=args.min_contrast, max_width=args.max_width,
                              translucent=bool(args.translucent), max_gap_mm=args.max_gap,
                              max_error_px=args.max_error, stride=args.stride)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``reconstruct`` to the top-level subparsers."""
    rec = sub.add_parser("reconstruct", help="re-process a scan session without hardware")
    rec.add_argument("session", type=Path, metavar="DIR", help="the session directory")
    rec.add_argument("--out", type=Path, metavar="FILE.ply",
                     help="point cloud to write (default: DIR/reconstructed.ply)")
    rec.add_argument("--preview", type=Path, metavar="FILE.png",
                     help="preview picture (default: --out with .png)")
    add_reconstruct_options(rec)
    add_model_options(rec)
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_reconstruct)


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """``triscan reconstruct DIR``: points from the recorded steps, with new settings."""
    from scanner.io.session import read_session
    from scanner.pipeline.models import ModelSteps
    from scanner.pipeline.plan import Outputs
    from scanner.pipeline.scan_job import ScanFiles, reconstruct_files

    options = reconstruct_options(args)
    planned = read_session(args.session, steps=False).steps  # a wrong folder: before any work
    out = check_output(args.out or args.session / "reconstructed.ply", ".ply",
                       "the point cloud is written as PLY")
    preview = args.preview or out.with_suffix(".png")
    models = ModelSteps(model_settings(args), out)
    t0 = time.perf_counter()
    bars: list[ProgressBar] = []  # made at the first step, when the recorded steps are known
    recorded = [0]

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total, disabled=args.no_progress, desc="reconstructing"))
        recorded[0] = total
        bars[0].update(1)

    def written(files: ScanFiles) -> None:
        for bar in bars:
            bar.close()
        say(f"{len(files.points)} points from {recorded[0]} of {planned} steps written to "
            f"{files.cloud}; preview {files.preview}; {time.perf_counter() - t0:.1f} s")

    try:
        files = reconstruct_files(args.session, Outputs(out, preview), options=options,
                                  calibration=args.calibration, models=models, say=say,
                                  progress=progress, written=written)
    finally:
        for bar in bars:
            bar.close()
    say(f"report {files.report}")
    return 0
