"""The meshing and model options shared by ``triscan mesh``, ``scan`` and ``reconstruct``
(``--mesh-*``, ``--merge-with``, ``--mesh``), turned into the settings of
:mod:`scanner.pipeline.models`."""

from __future__ import annotations

import argparse
from pathlib import Path

from scanner.cli.common import number_type
from scanner.errors import InputError
from scanner.pipeline.models import MeshOptions, ModelSettings

__all__ = ["add_mesh_options", "add_model_options", "check_preview", "mesh_options",
           "model_settings", "positive_float"]


positive_float = number_type(float, lambda v: 0 < v < float("inf"), "must be a positive number")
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
    parser.add_argument(f"{flag}voxel", dest=f"{dest}voxel", type=positive_float,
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


def check_preview(preview: Path) -> None:
    """Check a ``--preview`` path before any work: its folder exists."""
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
