"""``triscan merge``: scans of one object in different poses registered onto the first and
joined (the work is :func:`scanner.pipeline.models.register_and_join`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.model_options import positive_float
from scanner.errors import InputError
from scanner.pipeline.models import check_out, read_clouds, register_and_join

__all__ = ["add_parser", "cmd_merge"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``merge`` to the top-level subparsers."""
    merge = sub.add_parser("merge", help="register scans of one object in different poses "
                                         "onto the first and join them")
    merge.add_argument("clouds", type=Path, nargs="+", metavar="CLOUD.ply",
                       help="two or more point clouds; the first gives the frame")
    merge.add_argument("--out", type=Path, required=True, metavar="FILE.ply",
                       help="merged point cloud to write (PLY); a preview beside it")
    merge.add_argument("--voxel", type=positive_float, metavar="MM",
                       help="voxel of the global registration (default: size / 50)")
    merge.add_argument("--seed", type=int, default=0, help="seed of the global search")
    merge.set_defaults(func=cmd_merge)


def cmd_merge(args: argparse.Namespace) -> int:
    """``triscan merge A.ply B.ply ... --out FILE.ply``: register onto A, join, write, preview."""
    if len(args.clouds) < 2:
        raise InputError("merge needs at least two clouds (the first gives the frame)")
    check_out(args.out, (".ply",), "the merged cloud")
    preview = args.out.with_suffix(".png")
    t0 = time.perf_counter()
    from scanner.io.ply import write_ply
    from scanner.report.preview import render_preview

    merged = register_and_join(read_clouds(args.clouds), [str(p) for p in args.clouds],
                               voxel_mm=args.voxel, seed=args.seed, say=print)
    write_ply(merged, args.out)
    render_preview(merged, preview)
    print(f"{len(merged)} points from {len(args.clouds)} clouds written to {args.out}, preview "
          f"{preview}; {time.perf_counter() - t0:.1f} s (mesh it with `triscan mesh {args.out} "
          "--keep-base --out FILE`: its underside lies on the table plane)")
    return 0
