"""``triscan reconstruct DIR``: a session's points again, without hardware, with another
calibration or other settings (:func:`scanner.pipeline.reprocess.reconstruct`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from scanner.cli.common import check_output, progress_bar, say
from scanner.cli.model_options import add_model_options, model_settings
from scanner.errors import InputError

__all__ = ["add_parser", "cmd_reconstruct"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``reconstruct`` to the top-level subparsers."""
    rec = sub.add_parser("reconstruct", help="re-process a scan session without hardware")
    rec.add_argument("session", type=Path, metavar="DIR", help="the session directory")
    rec.add_argument("--calibration", type=Path, metavar="FILE",
                     help="another calibration (default: the one the scan used)")
    rec.add_argument("--out", type=Path, metavar="FILE.ply",
                     help="point cloud to write (default: DIR/reconstructed.ply)")
    rec.add_argument("--preview", type=Path, metavar="FILE.png",
                     help="preview picture (default: --out with .png)")
    rec.add_argument("--lasers", help="laser scans: the lasers to use, e.g. left")
    rec.add_argument("--min-z", type=float, metavar="MM",
                     help="drop points lower than this above the table")
    rec.add_argument("--max-radius", type=float, metavar="MM",
                     help="drop points farther than this from the axis")
    rec.add_argument("--max-height", type=float, metavar="MM",
                     help="drop points higher than this above the table")
    rec.add_argument("--min-contrast", type=float, metavar="LEVELS",
                     help="laser scans: the stripe's smallest peak (needs --keep-frames)")
    rec.add_argument("--max-width", type=float, metavar="PX",
                     help="laser scans: the widest stripe kept (needs --keep-frames)")
    rec.add_argument("--translucent", action="store_true", default=None,
                     help="laser sessions with kept frames: correct the stripe centres for "
                          "light scattered under a translucent surface")
    rec.add_argument("--max-gap", type=float, metavar="MM",
                     help="structured scans: the ray gap gate")
    rec.add_argument("--max-error", type=float, metavar="PX",
                     help="structured scans: the reprojection gate")
    rec.add_argument("--stride", type=int, help="structured scans: every N-th pixel")
    add_model_options(rec)
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_reconstruct)


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """``triscan reconstruct DIR``: points from the recorded steps, with new settings."""
    from scanner.io.calibration_file import Calibration
    from scanner.io.session import read_session
    from scanner.pipeline.laser_scan import laser_names
    from scanner.pipeline.models import ModelSteps
    from scanner.pipeline.plan import Outputs
    from scanner.pipeline.reprocess import reconstruct
    from scanner.pipeline.scan_job import ScanFiles, finish_scan

    session = read_session(args.session)
    for problem in session.problems:
        say(f"note: {problem}")
    out = check_output(args.out or args.session / "reconstructed.ply", ".ply",
                  "the point cloud is written as PLY")
    preview = args.preview or out.with_suffix(".png")
    models = ModelSteps(model_settings(args), out)
    calibration = Calibration.load(args.calibration or session.calibration_path)
    changes: dict[str, Any] = {}
    for opt, name in (("min_z", "min_z_mm"), ("max_radius", "max_radius_mm"),
                      ("max_height", "max_height_mm")):
        if getattr(args, opt) is not None:
            changes[name] = getattr(args, opt)
    line = {k: getattr(args, k) for k in ("min_contrast", "max_width")
            if getattr(args, k) is not None}
    if args.translucent:
        line["subsurface"] = True
    if session.mode == "laser":
        if args.max_gap is not None or args.max_error is not None or args.stride is not None:
            raise InputError("--max-gap, --max-error and --stride are for structured sessions")
        if args.lasers:
            changes["lasers"] = laser_names(args.lasers, [las.name for las in
                                                          calibration.lasers])
        changes.update(line)
    else:
        if line or args.lasers:
            raise InputError("--lasers, --min-contrast, --max-width and --translucent are for "
                             "laser sessions")
        for opt, name in (("max_gap", "max_gap_mm"), ("max_error", "max_error_px"),
                          ("stride", "stride")):
            if getattr(args, opt) is not None:
                changes[name] = getattr(args, opt)
    t0 = time.perf_counter()
    bar = progress_bar(len(session.records), disabled=args.no_progress, desc="reconstructing")
    try:
        cloud = reconstruct(args.session, calibration=calibration,
                            progress=lambda d, n: bar.update(1), **changes)
    finally:
        bar.close()

    def written(files: ScanFiles) -> None:
        say(f"{len(files.points)} points from {len(session.records)} of {session.steps} steps "
            f"written to {files.cloud}; preview {files.preview}; "
            f"{time.perf_counter() - t0:.1f} s")

    files = finish_scan(cloud, calibration, Outputs(out, preview), models=models,
                        session_dir=args.session, say=say, written=written,
                        title=f"triscan reconstruct {args.session}",
                        report_path=out.with_suffix(".html"))
    say(f"report {files.report}")
    return 0
