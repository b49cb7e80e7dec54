"""After the cloud: lasers merged, clean-up, meshes, and other poses joined.

What ``triscan mesh``, ``triscan merge`` and the ``--mesh``/``--merge-with``
options of ``scan``, ``resume`` and ``reconstruct`` do, as functions a script
or the web UI calls too: :func:`mesh_cloud`, :func:`register_and_join`, and
:class:`ModelSteps` (a :class:`ModelSettings` checked and its other poses read
before any scanning, so that a typo never costs a scan).  Open3D is imported
on first use.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scanner.errors import InputError

if TYPE_CHECKING:
    from scanner.models.cloud import PointCloud
    from scanner.models.mesh import Mesh

__all__ = ["MeshOptions", "ModelSettings", "ModelSteps", "check_out", "mesh_cloud",
           "mesh_summary", "read_clouds", "register_and_join"]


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


@dataclass(frozen=True)
class ModelSettings:
    """What to make of a finished scan's cloud.

    Attributes
    ----------
    merge_with : tuple of Path
        Clouds (PLY) of the same object in other poses: this scan is registered
        onto the first and all are joined into ``OUT.merged.ply``.
    mesh : Path or None
        Mesh file to write (``.stl``, ``.obj``, ``.ply``) of the cloud, or of the
        merged cloud with ``merge_with``.
    mesh_options : MeshOptions
        How the mesh is made.
    """

    merge_with: tuple[Path, ...] = ()
    mesh: Path | None = None
    mesh_options: MeshOptions = field(default_factory=MeshOptions)

    @property
    def any(self) -> bool:
        """True when a merge or a mesh is asked for."""
        return bool(self.merge_with) or self.mesh is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (absolute paths, so a resume from another folder finds them)."""
        return {"merge_with": [str(Path(p).resolve()) for p in self.merge_with],
                "mesh": None if self.mesh is None else str(Path(self.mesh).resolve()),
                "mesh_options": dataclasses.asdict(self.mesh_options)}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ModelSettings:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        InputError
            For an unknown mesh option.
        """
        opts = dict(doc.get("mesh_options") or {})
        names = {f.name for f in dataclasses.fields(MeshOptions)}
        for key in opts:
            if key not in names:
                raise InputError(f"models: unknown mesh option {key!r}")
        mesh = doc.get("mesh")
        return cls(merge_with=tuple(Path(p) for p in doc.get("merge_with") or ()),
                   mesh=None if mesh is None else Path(mesh),
                   mesh_options=MeshOptions(**opts))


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


def mesh_cloud(cloud: PointCloud, options: MeshOptions | None = None, *, source: str = "cloud",
               say: Callable[[str], None] = lambda line: None) -> tuple[Mesh, PointCloud]:
    """Merge the lasers (saying how well they agree), clean, and mesh a cloud.

    Parameters
    ----------
    cloud : PointCloud
        Turntable frame, mm; ``cloud.laser`` tells the lasers apart.
    options : MeshOptions or None
        How to mesh (default :class:`MeshOptions`).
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
    from scanner.models.cloud import clean, orient_normals, voxel_down
    from scanner.models.lasers import merge_lasers
    from scanner.models.mesh import MESH_METHODS

    options = options or MeshOptions()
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
    method = MESH_METHODS.get(options.method)
    if method is None:
        raise InputError(f"unknown mesh method {options.method!r} (known: "
                         f"{', '.join(MESH_METHODS)})")
    # Each method takes the options it has; Poisson's depth and trim are its own.
    kwargs = {"depth": options.depth, "density_quantile": options.trim} \
        if options.method == "poisson" else {}
    mesh = method(cloud, **kwargs)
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
    from scanner.io.ply import read_ply
    from scanner.models.cloud import clean

    cleaned = []
    for path in paths:
        cloud, _ = clean(read_ply(path))
        if len(cloud) == 0:
            raise InputError(f"{path}: no points left after cleaning")
        cleaned.append(cloud)
    return cleaned


def register_and_join(clouds: Sequence[PointCloud], names: Sequence[str], *,
                      voxel_mm: float | None = None, seed: int = 0,
                      say: Callable[[str], None] = lambda line: None) -> PointCloud:
    """Register every cleaned cloud onto the first and join them in the first one's frame.

    Parameters
    ----------
    clouds : sequence of PointCloud
        Cleaned clouds of one object in different poses (:func:`read_clouds`), mm.
    names : sequence of str
        What each cloud is, for messages (file names).
    voxel_mm : float or None
        Voxel of the global registration (default: the object's size / 50), mm.
    seed : int
        Seed of the global (RANSAC) search.
    say : callable
        Takes one line per registered cloud (fitness, RMSE, turn and move).

    Returns
    -------
    PointCloud
        All points in the first cloud's frame, mm.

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


class ModelSteps:
    """What ``--merge-with`` and ``--mesh`` of ``scan`` and ``reconstruct`` do after the
    cloud is written.  Making one checks the settings and reads the other poses' clouds
    (before any scanning, so a typo never costs a scan).

    Parameters
    ----------
    settings : ModelSettings
    out : Path
        The cloud the scan writes (a ``merge_with`` path may not be it).

    Raises
    ------
    InputError
        For a bad mesh name, or another pose's cloud that cannot be used.
    """

    def __init__(self, settings: ModelSettings, out: Path) -> None:
        self.settings = settings
        self.mesh_path = None if settings.mesh is None else Path(settings.mesh)
        self.mesh_options = settings.mesh_options
        if self.mesh_path is not None:
            from scanner.io.mesh_files import MESH_SUFFIXES

            check_out(self.mesh_path, MESH_SUFFIXES, "the mesh", "--mesh")
        self.merge_paths = [Path(p) for p in settings.merge_with]
        self.merge_clouds: list[PointCloud] = []
        if self.merge_paths:
            if Path(out).resolve() in [p.resolve() for p in self.merge_paths]:
                raise InputError(f"--merge-with {out}: that is the cloud being written (--out)")
            self.merge_clouds = read_clouds(self.merge_paths)

    def run(self, cloud: PointCloud, out: Path, say: Callable[[str], None]
            ) -> tuple[Mesh | None, PointCloud]:
        """Merge and mesh; return the mesh (or None) and the cloud the model is of (the
        merged one, in the first pose's frame, or ``cloud``)."""
        written: list[Path] = []
        if self.merge_paths:
            from scanner.io.ply import write_ply
            from scanner.models.cloud import clean
            from scanner.report.preview import render_preview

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
            from scanner.io.mesh_files import write_mesh
            from scanner.report.preview import render_mesh_preview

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


