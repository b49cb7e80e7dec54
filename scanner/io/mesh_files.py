"""Mesh files: binary PLY, binary STL and OBJ, chosen by the file's suffix.

Coordinates are millimetres in the turntable frame, as in :class:`~scanner.models.mesh.Mesh`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanner.errors import BadFile, InputError
from scanner.io.atomic import atomic_write_with
from scanner.io.ply import MAX_COORDINATE_MM, vertex_arrays
from scanner.io.ply_format import read_elements
from scanner.models.mesh import Mesh
from scanner.models.o3d import open3d, quiet

__all__ = ["MESH_SUFFIXES", "read_mesh", "write_mesh"]

PathLike = str | os.PathLike[str]

MESH_SUFFIXES: tuple[str, ...] = (".ply", ".stl", ".obj")
"""File types :func:`write_mesh` and :func:`read_mesh` handle."""


def _mesh_suffix(path: Path, verb: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"cannot {verb} mesh {path}: unknown file type {path.suffix or '(none)'!r}"
                         f" (use {', '.join(MESH_SUFFIXES)})")
    return suffix


def write_mesh(mesh: Mesh, path: PathLike) -> None:
    """Write a mesh as binary PLY, binary STL or OBJ, chosen by the suffix.

    * ``.ply``: binary, double positions and normals, uchar colours (Open3D).
    * ``.stl``: binary, float32, one facet normal per triangle; STL has no
      colours or vertex normals, and shares no vertices between facets.
    * ``.obj``: text, ``v x y z [r g b]`` (colours as 0-1 floats), ``vn`` and
      one-based ``f``, nine significant digits.

    The file is written to a temporary name in the same folder and renamed,
    so a failed write never leaves a truncated file at ``path``.

    Parameters
    ----------
    mesh : Mesh
    path : str or path-like
        Destination; its folder must exist.

    Raises
    ------
    InputError
        ``cannot write mesh <path>: unknown file type ...`` for an unknown suffix, and
        ``cannot write mesh to <path>: <reason>`` for a
        missing folder, a directory at ``path`` or a failed write.
    """
    path = Path(path)
    suffix = _mesh_suffix(path, "write")

    def write(tmp: Path) -> None:
        if suffix == ".stl":
            _write_stl(mesh, tmp)
        elif suffix == ".obj":
            _write_obj(mesh, tmp)
        else:
            with quiet():
                ok = open3d().io.write_triangle_mesh(str(tmp), mesh.to_open3d(),
                                                      write_ascii=False, compressed=False)
            if not ok:
                raise InputError(f"cannot write mesh to {path}: Open3D failed to write it")

    atomic_write_with(path, write, "mesh")


def _write_stl(mesh: Mesh, path: Path) -> None:
    tri = mesh.vertices[mesh.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = n
    rec["v"] = tri
    header = b"binary STL written by triscan (millimetres)".ljust(80, b" ")
    with path.open("wb") as f:
        f.write(header)
        f.write(np.uint32(len(tri)).tobytes())
        f.write(rec.tobytes())


def _write_obj(mesh: Mesh, path: Path) -> None:
    with path.open("w", encoding="ascii") as f:
        f.write(f"# written by triscan (millimetres): {len(mesh.vertices)} vertices, "
                f"{len(mesh.triangles)} triangles\n")
        if mesh.vertex_colors is not None:
            cols = np.hstack([mesh.vertices, mesh.vertex_colors / 255.0])
            np.savetxt(f, cols, fmt="v %.9g %.9g %.9g %.6g %.6g %.6g")
        else:
            np.savetxt(f, mesh.vertices, fmt="v %.9g %.9g %.9g")
        if mesh.normals is not None:
            np.savetxt(f, mesh.normals, fmt="vn %.7g %.7g %.7g")
            t = mesh.triangles.astype(np.int64) + 1
            np.savetxt(f, np.repeat(t, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(f, mesh.triangles.astype(np.int64) + 1, fmt="f %d %d %d")


def read_mesh(path: PathLike) -> Mesh:
    """Read a PLY, STL or OBJ mesh (millimetres).

    STL facets are joined at their shared (bit-identical) corners; STL gives
    no colours and no normals.  PLY and OBJ give colours and vertex normals
    when the file has them.

    Parameters
    ----------
    path : str or Path
        ``.ply``, ``.stl`` or ``.obj``.

    Returns
    -------
    Mesh
        Vertices (V, 3) float64 in mm, triangles (T, 3) int vertex indices, and
        vertex colours and normals where the file has them.

    Raises
    ------
    InputError
        ``cannot read mesh <path>: <reason>`` for a missing file or an unknown
        suffix; :class:`~scanner.errors.BadFile` for a file with no triangles
        (not a mesh, or unreadable) or non-finite coordinates.
    """
    path = Path(path)
    suffix = _mesh_suffix(path, "read")
    if not path.is_file():
        raise InputError(f"cannot read mesh {path}: no such file")
    if suffix == ".ply":
        return _read_ply_mesh(path)
    o3d = open3d()
    with quiet():
        mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise BadFile(f"cannot read mesh {path}: no triangles (not a mesh, or unreadable)")
    if suffix == ".stl":
        with quiet():
            mesh.remove_duplicated_vertices()
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    # Open3D takes faces whose indices point past the vertices, and any coordinates.
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise BadFile(f"cannot read mesh {path}: triangles refer to vertices beyond the "
                      f"{len(vertices)} it has (corrupt or truncated)")
    if not np.isfinite(vertices).all():
        raise BadFile(f"cannot read mesh {path}: non-finite vertex coordinates")
    if np.abs(vertices).max() > MAX_COORDINATE_MM:
        raise BadFile(f"cannot read mesh {path}: coordinates beyond {MAX_COORDINATE_MM:g} mm "
                      "(corrupt data)")
    try:
        return Mesh.from_open3d(mesh)
    except ValueError as exc:  # colours or normals that do not fit the vertices
        raise BadFile(f"cannot read mesh {path}: {exc}") from None


def _read_ply_mesh(path: Path) -> Mesh:
    """A PLY mesh through triscan's own parser (Open3D's crashes on some damaged files);
    polygons are split into triangle fans."""
    try:
        elements = read_elements(path)
    except OSError as exc:
        raise InputError(f"cannot read mesh {path}: {exc.strerror or exc}") from exc
    except BadFile as exc:
        raise BadFile(f"cannot read mesh {str(exc).removeprefix('cannot read ')}") from None
    vertex, face = elements.get("vertex"), elements.get("face")
    faces = None if face is None else \
        face.data.get("vertex_indices", face.data.get("vertex_index"))
    if vertex is None or faces is None or face.count == 0:
        raise BadFile(f"cannot read mesh {path}: no triangles (not a mesh, or unreadable)")
    points, colors, normals = vertex_arrays(path, vertex, "mesh")
    if isinstance(faces, np.ndarray):  # every face with one vertex count
        rows = [faces]
    else:
        rows = [np.asarray(f)[None, :] for f in faces]
    tris = [np.stack([r[:, 0], r[:, k], r[:, k + 1]], axis=1)
            for r in rows if r.shape[1] >= 3 for k in range(1, r.shape[1] - 1)]
    if not tris:
        raise BadFile(f"cannot read mesh {path}: no face has 3 vertices")
    triangles = np.concatenate(tris).astype(np.int64)
    if triangles.min() < 0 or triangles.max() >= len(points):
        raise BadFile(f"cannot read mesh {path}: triangles refer to vertices beyond the "
                      f"{len(points)} it has (corrupt or truncated)")
    return Mesh(vertices=points, triangles=triangles, vertex_colors=colors, normals=normals)

