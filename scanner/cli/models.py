"""``triscan mesh`` and ``triscan merge``: surfaces from clouds, and scans joined.

Split from :mod:`scanner.cli.main`; :func:`add_parser` adds both commands to the
top-level subparsers, and :func:`add_mesh_options`, :func:`mesh_cloud` and
:func:`register_and_join` serve ``triscan scan --mesh/--merge-with`` and
``triscan reconstruct --mesh`` as well, so every way to a model is the same.
Each command returns an exit status and raises
:class:`~scanner.errors.TriscanError` subclasses for user mistakes, which the
CLI prints as one line.  The heavy modules (Open3D) are imported inside the
commands, so ``--help`` and argument errors stay instant.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.common import number_type
from scanner.errors import InputError
from scanner.pipeline.models import (
    MeshOptions,
    ModelSettings,
    check_out,
    mesh_cloud,
    mesh_summary,
    read_clouds,
    register_and_join,
)

__all__ = ["add_mesh_options", "add_model_options", "add_parser", "cmd_merge", "cmd_mesh",
           "mesh_options", "model_settings"]


_positive_float = number_type(float, lambda v: 0 < v < float("inf"), "must be a positive number")
_fraction = number_type(float, lambda v: 0.0 <= v < 1.0, "must lie in [0, 1)")
_depth = number_type(int, lambda v: 4 <= v <= 12, "octree depth must lie in 4..12")


def add_mesh_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Add the meshing options; ``prefix`` ``"mesh-"`` gives ``--mesh-method`` and so on
    (for ``scan`` and ``reconstruct``, where ``--voxel`` alone would be ambiguous)."""
    flag, dest = f"--{prefix}", prefix.replace("-", "_")
    d = MeshOptions()
    from scanner.models.mesh import MESH_METHODS

    parser.add_argument(f"{flag}method", dest=f"{dest}method", choices=tuple(MESH_METHODS),
                        default=d.method,
                        help="poisson: smooth surface, closed where the scan allows (default); "
                             "ball: ball pivoting through the points themselves")
    parser.add_argument(f"{flag}depth", dest=f"{dest}depth", type=_depth, default=d.depth,
                        metavar="N",
                        help="Poisson octree depth: finest cell = 1.1 x size / 2^N (default 9; "
                             "8 for a noisy or sparse scan)")
    parser.add_argument(f"{flag}trim", dest=f"{dest}trim", type=_fraction, default=d.trim,
                        metavar="Q",
                        help="Poisson: remove the least supported fraction Q of the surface "
                             "where no point is near (default 0.02; 0 keeps a closed mesh)")
    parser.add_argument(f"{flag}voxel", dest=f"{dest}voxel", type=_positive_float,
                        metavar="MM", help="thin the cloud to one point per MM cube first")
    parser.add_argument(f"{flag}no-clean", dest=f"{dest}no_clean", action="store_true",
                        help="keep the table and outliers (only normals are estimated)")
    parser.add_argument(f"{flag}keep-base", dest=f"{dest}keep_base", action="store_true",
                        help="clean, but keep the points near the table top (for a cloud from "
                             "`triscan merge`: the underside lies there)")


def mesh_options(args: argparse.Namespace, prefix: str = "") -> MeshOptions:
    """The :class:`MeshOptions` of parsed arguments (see :func:`add_mesh_options`)."""
    dest = prefix.replace("-", "_")
    d = MeshOptions()
    return MeshOptions(method=getattr(args, f"{dest}method", d.method),
                       depth=getattr(args, f"{dest}depth", d.depth),
                       trim=getattr(args, f"{dest}trim", d.trim),
                       voxel_mm=getattr(args, f"{dest}voxel", d.voxel_mm),
                       clean=not getattr(args, f"{dest}no_clean", False),
                       keep_base=getattr(args, f"{dest}keep_base", False))


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``mesh`` and ``merge`` to the top-level subparsers."""
    mesh = sub.add_parser("mesh", help="turn a point cloud into a triangle mesh (STL, OBJ, PLY)")
    mesh.add_argument("cloud", type=Path, metavar="IN.ply", help="point cloud (from triscan scan)")
    mesh.add_argument("--out", type=Path, required=True, metavar="FILE",
                      help="mesh to write: .stl (binary, no colours), .obj or .ply")
    add_mesh_options(mesh)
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


def _check_preview(preview: Path) -> None:
    if not preview.parent.is_dir():
        raise InputError(f"--preview {preview}: folder {preview.parent} does not exist")


def add_model_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--merge-with``, ``--mesh`` and the ``--mesh-*`` options (``scan``, ``reconstruct``)."""
    parser.add_argument("--merge-with", type=Path, action="append", metavar="FILE.ply",
                        help="a scan of the same object in another pose (repeatable): this "
                             "cloud is registered onto the first and all are joined into "
                             "OUT.merged.ply (the files are read first)")
    parser.add_argument("--mesh", type=Path, metavar="FILE",
                        help="also make a mesh (.stl, .obj or .ply) of the cloud (of the "
                             "merged one with --merge-with), like `triscan mesh`")
    add_mesh_options(parser, "mesh-")


def model_settings(args: argparse.Namespace) -> ModelSettings:
    """The :class:`~scanner.pipeline.models.ModelSettings` of ``--merge-with``, ``--mesh``
    and ``--mesh-*`` (see :func:`add_model_options`)."""
    mesh = getattr(args, "mesh", None)
    return ModelSettings(merge_with=tuple(Path(p) for p in getattr(args, "merge_with", None)
                                          or ()),
                         mesh=None if mesh is None else Path(mesh),
                         mesh_options=mesh_options(args, "mesh-"))


def cmd_mesh(args: argparse.Namespace) -> int:
    """``triscan mesh IN.ply --out FILE``: read, clean, mesh, write, preview; one summary line."""
    from scanner.io.mesh_files import MESH_SUFFIXES

    check_out(args.out, MESH_SUFFIXES, "the mesh")
    # Not OUT.png: for `scan --out v.ply` then `mesh v.ply --out v.stl` that is the scan's own.
    preview = args.preview or args.out.with_suffix(".mesh.png")
    _check_preview(preview)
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
