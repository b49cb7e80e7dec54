"""PLY point-cloud files: :func:`write_ply` and :func:`read_ply`.

triscan writes little-endian binary PLY with its own ``laser`` and ``step``
vertex properties besides positions, normals and colours; it reads those
files directly with numpy, and any other PLY point cloud through Open3D.
Coordinates are millimetres in the turntable frame (see
:mod:`scanner.models.cloud`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanner.errors import BadFile, InputError
from scanner.io.atomic import atomic_write
from scanner.models.cloud import PointCloud
from scanner.models.o3d import open3d, quiet

__all__ = ["read_ply", "write_ply"]

PathLike = str | os.PathLike[str]

def write_ply(cloud: PointCloud, path: PathLike) -> None:
    """Write ``cloud`` as a binary PLY file.

    Vertex properties: ``x y z`` (double, mm), ``nx ny nz`` (double, if the
    cloud has normals), ``red green blue`` (uchar), then two of triscan's own
    that other programs show as scalar fields and Open3D ignores: ``laser``
    (char, the laser index that lit the point) and ``step`` (int, the
    turntable step), so a cloud read back can still be split by laser.
    Positions and normals read back exactly.  The file is written to a
    temporary name in the same directory and then renamed, so a failed write
    never leaves a truncated file at ``path``.

    Parameters
    ----------
    cloud : PointCloud
    path : str or path-like
        Destination; its directory must exist.

    Raises
    ------
    InputError
        ``cannot write point cloud to <path>: <reason>`` when the directory
        does not exist, the path is a directory, or the file cannot be written.
    """
    atomic_write(path, _ply_bytes(cloud), "point cloud")


def _ply_fields(with_normals: bool) -> list[tuple[str, str, str]]:
    """(name, PLY type, numpy type) of the vertex properties :func:`write_ply` writes."""
    fields = [(c, "double", "<f8") for c in ("x", "y", "z")]
    if with_normals:
        fields += [(c, "double", "<f8") for c in ("nx", "ny", "nz")]
    fields += [(c, "uchar", "u1") for c in ("red", "green", "blue")]
    return [*fields, ("laser", "char", "i1"), ("step", "int", "<i4")]


def _ply_bytes(cloud: PointCloud) -> bytes:
    fields = _ply_fields(cloud.normals is not None)
    rows = np.empty(len(cloud), dtype=[(name, np_type) for name, _, np_type in fields])
    for i, axis in enumerate("xyz"):
        rows[axis] = cloud.points[:, i]
        if cloud.normals is not None:
            rows["n" + axis] = cloud.normals[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rows[channel] = cloud.colors[:, i]
    rows["laser"] = cloud.laser
    rows["step"] = cloud.step
    header = ["ply", "format binary_little_endian 1.0", "comment Created by triscan",
              "comment laser: index of the laser that lit the point; step: turntable step",
              f"element vertex {len(cloud)}"]
    header += [f"property {ply_type} {name}" for name, ply_type, _ in fields]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + rows.tobytes()


_PLY_NUMPY = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}
_PLY_SIZES = {name: np.dtype(t).itemsize for name, t in _PLY_NUMPY.items()}


@dataclass(frozen=True)
class _PlyLayout:
    vertices: int
    header_len: int
    fmt: str
    first: bool                       # the vertex element comes first
    props: tuple[tuple[str, str], ...]  # the vertex element's (type, name); type "list" for lists


def _check_ply(path: Path) -> _PlyLayout:
    """Check a PLY file's header against its size; return the vertex layout.

    Open3D returns zero-filled points for a truncated file instead of failing,
    so truncation has to be caught here.
    """
    with path.open("rb") as f:
        head = f.read(65536)
        if not head.startswith(b"ply"):
            raise BadFile(f"cannot read point cloud {path}: not a PLY file")
        end = head.find(b"end_header")
        newline = head.find(b"\n", end)
        if end < 0 or newline < 0:
            raise BadFile(f"cannot read point cloud {path}: PLY header has no end_header")
        header_len = newline + 1
        fmt = ""
        elements: list[list] = []  # [name, count, row size in bytes or None for lists, props]
        for line in head[:end].decode("ascii", errors="replace").splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "format":
                fmt = parts[1]
            elif len(parts) == 3 and parts[0] == "element":
                try:
                    elements.append([parts[1], int(parts[2]), 0, []])
                except ValueError:
                    break
            elif len(parts) >= 3 and parts[0] == "property" and elements:
                size = None if parts[1] == "list" else _PLY_SIZES.get(parts[1])
                row = elements[-1][2]
                elements[-1][2] = None if size is None or row is None else row + size
                elements[-1][3].append((parts[1], parts[-1]))
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise BadFile(f"cannot read point cloud {path}: PLY header declares no vertices")
        before = elements[: names.index("vertex") + 1]
        if fmt.startswith("binary") and all(e[2] is not None for e in before):
            need = header_len + sum(e[1] * e[2] for e in before)
            have = path.stat().st_size
        elif fmt == "ascii":
            need = sum(e[1] for e in before)
            f.seek(header_len)
            have = sum(1 for line in f if line.strip())
        else:
            need = have = 0  # list properties before the vertices: leave it to Open3D
    if have < need:
        raise BadFile(f"cannot read point cloud {path}: file is truncated")
    vertex = elements[names.index("vertex")]
    return _PlyLayout(int(vertex[1]), header_len, fmt, names[0] == "vertex", tuple(vertex[3]))


def _read_ply_numpy(path: Path, layout: _PlyLayout) -> PointCloud | None:
    """The cloud of a little-endian binary PLY with scalar x, y, z and uchar colours
    (every file triscan writes), read directly; None for any other layout."""
    types = {name: ply_type for ply_type, name in layout.props}
    if (layout.fmt != "binary_little_endian" or not layout.first
            or any(t not in _PLY_NUMPY for t in types.values())
            or len(types) != len(layout.props) or not {"x", "y", "z"} <= types.keys()
            or any(types.get(c, "uchar") not in ("uchar", "uint8")
                   for c in ("red", "green", "blue"))):
        return None
    dtype = np.dtype([(name, _PLY_NUMPY[t]) for t, name in layout.props])
    rows = np.fromfile(path, dtype=dtype, count=layout.vertices, offset=layout.header_len)
    n = len(rows)
    points = np.stack([rows[c] for c in "xyz"], axis=1).astype(np.float64)
    if {"red", "green", "blue"} <= types.keys():
        colors = np.stack([rows[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    else:
        colors = np.zeros((n, 3), np.uint8)
    normals = None
    if {"nx", "ny", "nz"} <= types.keys():
        normals = np.stack([rows[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float64)
    laser = rows["laser"].astype(np.int8) if "laser" in types else np.zeros(n, np.int8)
    step = rows["step"].astype(np.int32) if "step" in types else np.zeros(n, np.int32)
    if not np.all(np.isfinite(points)):
        raise BadFile(f"cannot read point cloud {path}: non-finite coordinates")
    return PointCloud(points=points, colors=colors, normals=normals,
                      viewpoints=np.zeros((n, 3)), laser=laser, step=step)


def read_ply(path: PathLike) -> PointCloud:
    """Read a PLY point cloud.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    PointCloud
        Points (mm), colours (zeros if the file has none), normals (None if
        the file has none), and ``laser`` and ``step`` where the file has
        them (as :func:`write_ply` writes), else zeros.  ``viewpoints`` are
        not stored and come back as zeros.

    Raises
    ------
    InputError
        If the file is missing, unreadable, not a PLY file, or its data do not
        match its header.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"cannot read point cloud {path}: no such file")
    if not path.is_file():
        raise InputError(f"cannot read point cloud {path}: not a regular file")
    try:
        layout = _check_ply(path)
        if layout.vertices == 0:
            return PointCloud.empty()
        cloud = _read_ply_numpy(path, layout)
    except OSError as exc:
        raise InputError(f"cannot read point cloud {path}: {exc.strerror or exc}") from exc
    if cloud is not None:
        return cloud
    declared = layout.vertices
    with quiet():
        pc = open3d().io.read_point_cloud(str(path), format="ply")
    points = np.asarray(pc.points, dtype=np.float64)
    if points.shape[0] != declared:
        raise BadFile(
            f"cannot read point cloud {path}: header declares {declared} vertices, "
            f"read {points.shape[0]} (file corrupt or truncated)"
        )
    n = points.shape[0]
    if pc.has_colors():
        colors = np.clip(np.rint(np.asarray(pc.colors) * 255.0), 0, 255).astype(np.uint8)
    else:
        colors = np.zeros((n, 3), np.uint8)
    normals = np.asarray(pc.normals, dtype=np.float64).copy() if pc.has_normals() else None
    return PointCloud(
        points=points.copy(), colors=colors, normals=normals,
        viewpoints=np.zeros((n, 3)), laser=np.zeros(n, np.int8), step=np.zeros(n, np.int32),
    )
