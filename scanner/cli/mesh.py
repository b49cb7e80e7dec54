"""``triscan mesh``: a point cloud turned into a triangle mesh (STL, OBJ, PLY).

The work is :func:`scanner.pipeline.models.mesh_cloud`, as for ``scan --mesh``;
Open3D is imported inside the command, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.model_options import add_mesh_options, check_preview, mesh_options
from scanner.pipeline.models import check_out, mesh_cloud, mesh_summary

__all__ = ["add_parser", "cmd_mesh"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``mesh`` to the top-level subparsers."""
    mesh = sub.add_parser("mesh", help="turn a point cloud into a triangle mesh (STL, OBJ, PLY)")
    mesh.add_argument("cloud", type=Path, metavar="IN.ply", help="point cloud (from triscan scan)")
    mesh.add_argument("--out", type=Path, required=True, metavar="FILE",
                      help="mesh to write: .stl (binary, no colours), .obj or .ply")
    add_mesh_options(mesh)
    mesh.add_argument("--preview", type=Path, metavar="FILE.png",
                      help="preview image (default: beside --out, .mesh.png)")
    mesh.set_defaults(func=cmd_mesh)


def cmd_mesh(args: argparse.Namespace) -> int:
    """``triscan mesh IN.ply --out FILE``: read, clean, mesh, write, preview; one summary line."""
    from scanner.io.mesh_files import MESH_SUFFIXES

    check_out(args.out, MESH_SUFFIXES, "the mesh")
    # Not OUT.png: for `scan --out v.ply` then `mesh v.ply --out v.stl` that is the scan's own.
    preview = args.preview or args.out.with_suffix(".mesh.png")
    check_preview(preview)
    t0 = time.perf_counter()
    from scanner.io.mesh_files import write_mesh
    from scanner.io.ply import read_ply
    from scanner.report.preview import render_mesh_preview

    cloud = read_ply(args.cloud)
    mesh, kept = mesh_cloud(cloud, mesh_options(args), source=str(args.cloud), say=print)
    write_mesh(mesh, args.out)
    render_mesh_preview(mesh, preview)
    print(f"{len(cloud)} points in, {len(kept)} kept; {mesh_summary(mesh)}; written to "
          f"{args.out}, preview {preview}; {time.perf_counter() - t0:.1f} s")
    return 0
