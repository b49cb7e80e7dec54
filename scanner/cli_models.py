"""``triscan mesh`` and ``triscan merge``: surfaces from clouds, and scans joined.

Split from :mod:`scanner.cli`; :func:`add_parser` adds both commands to the
top-level subparsers.  Each command returns an exit status and raises
:class:`~scanner.errors.TriscanError` subclasses for user mistakes, which the
CLI prints as one line.  The heavy modules (Open3D) are imported inside the
commands, so ``--help`` and argument errors stay instant.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.errors import InputError

__all__ = ["add_parser", "cmd_merge", "cmd_mesh"]


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1), got {text}")
    return value


def _depth(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 4 <= value <= 12:
        raise argparse.ArgumentTypeError(f"octree depth must lie in 4..12, got {value}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``mesh`` and ``merge`` to the top-level subparsers."""
    mesh = sub.add_parser("mesh", help="turn a point cloud into a triangle mesh (STL, OBJ, PLY)")
    mesh.add_argument("cloud", type=Path, metavar="IN.ply", help="point cloud (from triscan scan)")
    mesh.add_argument("--out", type=Path, required=True, metavar="FILE",
                      help="mesh to write: .stl (binary, no colours), .obj or .ply")
    mesh.add_argument("--method", choices=("poisson", "ball"), default="poisson",
                      help="poisson: smooth surface, closed where the scan allows (default); "
                           "ball: ball pivoting through the points themselves")
    mesh.add_argument("--depth", type=_depth, default=9, metavar="N",
                      help="Poisson octree depth: finest cell = 1.1 x size / 2^N (default 9; 8 "
                           "for a noisy or sparse scan)")
    mesh.add_argument("--trim", type=_fraction, default=0.02, metavar="Q",
                      help="Poisson: remove the least supported fraction Q of the surface where "
                           "no point is near (default 0.02; 0 keeps a closed mesh)")
    mesh.add_argument("--voxel", type=_positive_float, metavar="MM",
                      help="thin the cloud to one point per MM cube first")
    mesh.add_argument("--no-clean", action="store_true",
                      help="keep the table and outliers (only normals are estimated)")
    mesh.add_argument("--preview", type=Path, metavar="FILE.png",
                      help="preview image (default: beside --out, .mesh.png)")
    mesh.set_defaults(func=cmd_mesh)

    merge = sub.add_parser("merge", help="register scans of one object in different poses "
                                         "onto the first and join them")
    merge.add_argument("clouds", type=Path, nargs="+", metavar="CLOUD.ply",
                       help="two or more point clouds; the first gives the frame")
    merge.add_argument("--out", type=Path, required=True, metavar="FILE.ply",
                       help="merged point cloud to write (PLY); a preview beside it")
    merge.add_argument("--voxel", type=_positive_float, metavar="MM",
                       help="voxel of the global registration (default: size / 50)")
    merge.add_argument("--seed", type=int, default=0, help="seed of the global search")
    merge.set_defaults(func=cmd_merge)


def _check_out(out: Path, suffixes: tuple[str, ...], what: str) -> None:
    """Check an ``--out`` path before any work is done."""
    if out.suffix.lower() not in suffixes:
        kinds = suffixes[0] if len(suffixes) == 1 else \
            f"{', '.join(suffixes[:-1])} or {suffixes[-1]}"
        raise InputError(f"--out {out}: {what} is written as {kinds}; use such a name")
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"--out {out}: it is a directory")


def _check_preview(preview: Path) -> None:
    if not preview.parent.is_dir():
        raise InputError(f"--preview {preview}: folder {preview.parent} does not exist")


def cmd_mesh(args: argparse.Namespace) -> int:
    """``triscan mesh IN.ply --out FILE``: read, clean, mesh, write, preview; one summary line."""
    from scanner.mesh import MESH_SUFFIXES

    _check_out(args.out, MESH_SUFFIXES, "the mesh")
    # Not OUT.png: for `scan --out v.ply` then `mesh v.ply --out v.stl` that is the scan's own.
    preview = args.preview or args.out.with_suffix(".mesh.png")
    _check_preview(preview)
    t0 = time.perf_counter()
    from scanner.cloud import read_ply
    from scanner.mesh import (
        ball_pivot_mesh,
        clean,
        orient_normals,
        poisson_mesh,
        render_mesh_preview,
        voxel_down,
        write_mesh,
    )

    cloud = read_ply(args.cloud)
    n_in = len(cloud)
    if n_in < 4:
        raise InputError(f"{args.cloud} has {n_in} points: too few to mesh")
    if args.no_clean:
        if args.voxel:
            cloud = voxel_down(cloud, args.voxel)
        if cloud.normals is None:
            cloud = orient_normals(cloud)
    else:
        cloud, _ = clean(cloud, voxel_mm=args.voxel)
        if len(cloud) < 4:
            raise InputError(f"{args.cloud}: only {len(cloud)} of {n_in} points are left after "
                             "cleaning (all table or outliers?); try --no-clean")
    if args.method == "poisson":
        mesh = poisson_mesh(cloud, depth=args.depth, density_quantile=args.trim)
    else:
        mesh = ball_pivot_mesh(cloud)
    if len(mesh) == 0:
        raise InputError(f"{args.cloud}: meshing gave no triangles")
    write_mesh(mesh, args.out)
    render_mesh_preview(mesh, preview)
    watertight = "yes" if mesh.is_watertight() else "no"
    print(f"{n_in} points in, {len(cloud)} kept; {len(mesh)} triangles, {len(mesh.vertices)} "
          f"vertices, watertight {watertight}; written to {args.out}, preview {preview}; "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    """``triscan merge A.ply B.ply ... --out FILE.ply``: register onto A, join, write, preview."""
    if len(args.clouds) < 2:
        raise InputError("merge needs at least two clouds (the first gives the frame)")
    _check_out(args.out, (".ply",), "the merged cloud")
    preview = args.out.with_suffix(".png")
    t0 = time.perf_counter()
    from scanner.cloud import PointCloud, read_ply, render_preview, write_ply
    from scanner.mesh import clean
    from scanner.register import register, transform_cloud

    # Table and outliers would only confuse the match (and land in the air once turned).
    cleaned = []
    for path in args.clouds:
        cloud, _ = clean(read_ply(path))
        if len(cloud) == 0:
            raise InputError(f"{path}: no points left after cleaning")
        cleaned.append(cloud)
    parts = [cleaned[0]]
    for path, cloud in zip(args.clouds[1:], cleaned[1:], strict=True):
        r = register(cloud, cleaned[0], voxel_mm=args.voxel, seed=args.seed)
        if not r.ok:
            raise InputError(f"{path}: registration onto {args.clouds[0]} failed: {r.reason}")
        print(f"{path}: fitness {r.fitness:.3f}, RMSE {r.inlier_rmse_mm:.3f} mm; turned "
              f"{r.rotation_deg:.2f} deg, moved {r.translation_mm:.2f} mm")
        parts.append(transform_cloud(cloud, r.transform))
    merged = PointCloud.concatenate(parts)
    write_ply(merged, args.out)
    render_preview(merged, preview)
    print(f"{len(merged)} points from {len(parts)} clouds written to {args.out}, preview "
          f"{preview}; {time.perf_counter() - t0:.1f} s")
    return 0
