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
import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.cli.main import number_type
from scanner.errors import InputError

if TYPE_CHECKING:
    from scanner.models.cloud import PointCloud
    from scanner.models.mesh import Mesh

__all__ = ["MeshOptions", "ModelSteps", "add_mesh_options", "add_model_options", "add_parser",
           "check_out", "cmd_merge", "cmd_mesh", "mesh_cloud", "mesh_options", "mesh_summary",
           "read_clouds", "register_and_join"]


_positive_float = number_type(float, lambda v: 0 < v < float("inf"), "must be a positive number")
_fraction = number_type(float, lambda v: 0.0 <= v < 1.0, "must lie in [0, 1)")
_depth = number_type(int, lambda v: 4 <= v <= 12, "octree depth must lie in 4..12")


@dataclass(frozen=True)
class MeshOptions:
    """How a cloud becomes a mesh (the options of ``triscan mesh``).

    Attributes
    ----------
    method : str
        ``"poisson"`` or ``"ball"``.
    depth : int
        Poisson octree depth.
    trim : float
        Poisson density trimming quantile in [0, 1).
    voxel_mm : float or None
        Thin to one point per cube of this edge first, mm.
    clean : bool
        Remove the table and outliers first.
    keep_base : bool
        With ``clean``: keep the points near z = 0 (a cloud merged from
        several poses has the object's underside there, and its table was
        removed before the merge).
    """

    method: str = "poisson"
    depth: int = 9
    trim: float = 0.02
    voxel_mm: float | None = None
    clean: bool = True
    keep_base: bool = False


def add_mesh_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Add the meshing options; ``prefix`` ``"mesh-"`` gives ``--mesh-method`` and so on
    (for ``scan`` and ``reconstruct``, where ``--voxel`` alone would be ambiguous)."""
    flag, dest = f"--{prefix}", prefix.replace("-", "_")
    d = MeshOptions()
    parser.add_argument(f"{flag}method", dest=f"{dest}method", choices=("poisson", "ball"),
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


def check_out(out: Path, suffixes: tuple[str, ...], what: str, option: str = "--out") -> None:
    """Check an output path before any work is done (suffix, folder, not a directory)."""
    if out.suffix.lower() not in suffixes:
        kinds = suffixes[0] if len(suffixes) == 1 else \
            f"{', '.join(suffixes[:-1])} or {suffixes[-1]}"
        raise InputError(f"{option} {out}: {what} is written as {kinds}; use such a name")
    if not out.parent.is_dir():
        raise InputError(f"{option} {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"{option} {out}: it is a directory")


def _check_preview(preview: Path) -> None:
    if not preview.parent.is_dir():
        raise InputError(f"--preview {preview}: folder {preview.parent} does not exist")


def mesh_cloud(cloud: PointCloud, options: MeshOptions, *, source: str,
               say: Callable[[str], None]) -> tuple[Mesh, PointCloud]:
    """Merge the lasers (saying how well they agree), clean, and mesh a cloud.

    Parameters
    ----------
    cloud : PointCloud
        Turntable frame, mm; ``cloud.laser`` tells the lasers apart.
    options : MeshOptions
    source : str
        What the cloud is, for messages (a file name).
    say : callable
        Takes each line of the report (laser agreement, clean-up counts).

    Returns
    -------
    mesh : Mesh
        At least one triangle.
    cleaned : PointCloud
        The points the mesh was made from, with outward normals.

    Raises
    ------
    InputError
        Too few points (before or after cleaning), or no triangles.
    """
    from scanner.models.mesh import (
        ball_pivot_mesh,
        clean,
        merge_lasers,
        orient_normals,
        poisson_mesh,
        voxel_down,
    )

    n_in = len(cloud)
    if n_in < 4:
        raise InputError(f"{source} has {n_in} points: too few to mesh")
    if len(set(cloud.laser.tolist())) > 1:
        cloud, agreement = merge_lasers(cloud)
        say(agreement.summary())
    if not options.clean:
        if options.voxel_mm:
            cloud = voxel_down(cloud, options.voxel_mm)
        if cloud.normals is None:
            cloud = orient_normals(cloud)
    else:
        cloud, report = clean(cloud, voxel_mm=options.voxel_mm,
                              table_mm=None if options.keep_base else 0.5)
        say(f"clean-up: {report.summary()}")
        if len(cloud) < 4:
            raise InputError(f"{source}: only {len(cloud)} of {n_in} points are left after "
                             "cleaning (all table or outliers?); try --no-clean")
    if options.method == "poisson":
        mesh = poisson_mesh(cloud, depth=options.depth, density_quantile=options.trim)
    else:
        mesh = ball_pivot_mesh(cloud)
    if len(mesh) == 0:
        raise InputError(f"{source}: meshing gave no triangles")
    return mesh, cloud


def mesh_summary(mesh: Mesh) -> str:
    """One line: triangles, vertices, watertight or how many open edges."""
    closed = "watertight" if mesh.is_watertight() else f"{mesh.boundary_edges()} open edges"
    return f"{len(mesh)} triangles, {len(mesh.vertices)} vertices, {closed}"


def read_clouds(paths: Sequence[Path]) -> list[PointCloud]:
    """Read and clean clouds for registration (the table and outliers would only confuse
    the match, and land in the air once turned); an unusable file is named."""
    from scanner.models.cloud import read_ply
    from scanner.models.mesh import clean

    cleaned = []
    for path in paths:
        cloud, _ = clean(read_ply(path))
        if len(cloud) == 0:
            raise InputError(f"{path}: no points left after cleaning")
        cleaned.append(cloud)
    return cleaned


def register_and_join(clouds: Sequence[PointCloud], names: Sequence[str], *,
                      voxel_mm: float | None = None, seed: int = 0,
                      say: Callable[[str], None]) -> PointCloud:
    """Register every cleaned cloud onto the first and join them in the first one's frame.

    Raises
    ------
    InputError
        ``NAME: registration onto FIRST failed: REASON`` for the first that fails.
    """
    from scanner.models.cloud import PointCloud
    from scanner.models.register import register, transform_cloud

    parts = [clouds[0]]
    for name, cloud in zip(names[1:], clouds[1:], strict=True):
        r = register(cloud, clouds[0], voxel_mm=voxel_mm, seed=seed)
        if not r.ok:
            raise InputError(f"{name}: registration onto {names[0]} failed: {r.reason}")
        say(f"{name}: fitness {r.fitness:.3f}, RMSE {r.inlier_rmse_mm:.3f} mm; turned "
            f"{r.rotation_deg:.2f} deg, moved {r.translation_mm:.2f} mm")
        parts.append(transform_cloud(cloud, r.transform))
    return PointCloud.concatenate(parts)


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


class ModelSteps:
    """What ``--merge-with`` and ``--mesh`` of ``scan`` and ``reconstruct`` do after the
    cloud is written; :meth:`from_args` checks the options and reads the other poses'
    clouds before any scanning, so a typo never costs a scan."""

    def __init__(self, merge_paths: list[Path], merge_clouds: list[PointCloud],
                 mesh_path: Path | None, mesh_options: MeshOptions) -> None:
        self.merge_paths, self.merge_clouds = merge_paths, merge_clouds
        self.mesh_path, self.mesh_options = mesh_path, mesh_options

    @classmethod
    def from_args(cls, args: argparse.Namespace, out: Path) -> ModelSteps:
        mesh_path = getattr(args, "mesh", None)
        if mesh_path is not None:
            from scanner.models.mesh import MESH_SUFFIXES

            mesh_path = Path(mesh_path)
            check_out(mesh_path, MESH_SUFFIXES, "the mesh", "--mesh")
        merge_paths = [Path(p) for p in (getattr(args, "merge_with", None) or [])]
        clouds = []
        if merge_paths:
            if out.resolve() in [p.resolve() for p in merge_paths]:
                raise InputError(f"--merge-with {out}: that is the cloud being written (--out)")
            clouds = read_clouds(merge_paths)
        return cls(merge_paths, clouds, mesh_path, mesh_options(args, "mesh-"))

    def run(self, cloud: PointCloud, out: Path, say: Callable[[str], None]
            ) -> tuple[Mesh | None, PointCloud]:
        """Merge and mesh; return the mesh (or None) and the cloud the model is of (the
        merged one, in the first pose's frame, or ``cloud``)."""
        written: list[Path] = []
        if self.merge_paths:
            from scanner.models.cloud import render_preview, write_ply
            from scanner.models.mesh import clean

            mine, _ = clean(cloud)
            if len(mine) == 0:
                raise InputError(f"{out}: no points left after cleaning, nothing to merge")
            cloud = register_and_join([*self.merge_clouds, mine],
                                      [*map(str, self.merge_paths), str(out)], say=say)
            merged = out.with_suffix(".merged.ply")
            write_ply(cloud, merged)
            render_preview(cloud, merged.with_suffix(".png"))
            say(f"{len(cloud)} points from {len(self.merge_paths) + 1} poses written to "
                f"{merged}, preview {merged.with_suffix('.png')}")
            written.append(merged)
        mesh = None
        if self.mesh_path is not None:
            from scanner.models.mesh import render_mesh_preview, write_mesh

            options = self.mesh_options
            if written:  # merged: the clouds lost their tables before, the underside stays
                options = dataclasses.replace(options, keep_base=True)
            mesh, kept = mesh_cloud(cloud, options, source=str(written[-1] if written else out),
                                    say=say)
            write_mesh(mesh, self.mesh_path)
            mesh_preview = self.mesh_path.with_suffix(".mesh.png")
            render_mesh_preview(mesh, mesh_preview)
            say(f"mesh of {len(kept)} points: {mesh_summary(mesh)}; written to "
                f"{self.mesh_path}, preview {mesh_preview}")
            written.append(self.mesh_path)
        return mesh, cloud


def cmd_mesh(args: argparse.Namespace) -> int:
    """``triscan mesh IN.ply --out FILE``: read, clean, mesh, write, preview; one summary line."""
    from scanner.models.mesh import MESH_SUFFIXES

    check_out(args.out, MESH_SUFFIXES, "the mesh")
    # Not OUT.png: for `scan --out v.ply` then `mesh v.ply --out v.stl` that is the scan's own.
    preview = args.preview or args.out.with_suffix(".mesh.png")
    _check_preview(preview)
    t0 = time.perf_counter()
    from scanner.models.cloud import read_ply
    from scanner.models.mesh import render_mesh_preview, write_mesh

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
    from scanner.models.cloud import render_preview, write_ply

    merged = register_and_join(read_clouds(args.clouds), [str(p) for p in args.clouds],
                               voxel_mm=args.voxel, seed=args.seed, say=print)
    write_ply(merged, args.out)
    render_preview(merged, preview)
    print(f"{len(merged)} points from {len(args.clouds)} clouds written to {args.out}, preview "
          f"{preview}; {time.perf_counter() - t0:.1f} s (mesh it with `triscan mesh {args.out} "
          "--keep-base --out FILE`: its underside lies on the table plane)")
    return 0
