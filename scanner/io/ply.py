"""PLY point-cloud files: :func:`write_ply` and :func:`read_ply`.

triscan writes little-endian binary PLY with its own ``laser`` and ``step``
vertex properties besides positions, normals and colours; it reads any PLY
point cloud (ASCII, binary of either byte order) with its own parser
(:mod:`scanner.io.ply_format`; Open3D's crashes on some damaged files).
Non-finite or absurdly large coordinates (beyond :data:`MAX_COORDINATE_MM`)
and non-finite normals are refused: what a header whose byte order does not
match the data gives.
Coordinates are millimetres in the turntable frame (see
:mod:`scanner.models.cloud`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanner.errors import BadFile, InputError
from scanner.io.atomic import atomic_write
from scanner.io.ply_format import PlyElement, read_elements
from scanner.models.cloud import PointCloud

__all__ = ["MAX_COORDINATE_MM", "cloud_of_vertices", "read_ply", "vertex_arrays", "write_ply"]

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


#: Largest plausible coordinate, mm (1000 km): beyond it the data are not what the header
#: says (most often the wrong byte order, whose values spread over all exponents).
MAX_COORDINATE_MM = 1e9


def _check_finite(path: Path, points: np.ndarray, normals: np.ndarray | None,
                  what: str) -> None:
    """Points or normals that are NaN, infinite or absurdly large: the data do not
    match the header (``what``: the kind of file, for the message)."""
    bad = None
    if not np.isfinite(points).all():
        bad = "non-finite coordinates"
    elif points.size and np.abs(points).max() > MAX_COORDINATE_MM:
        bad = f"coordinates beyond {MAX_COORDINATE_MM:g} mm"
    elif normals is not None and not np.isfinite(normals).all():
        bad = "non-finite normals"
    if bad is not None:
        raise BadFile(f"cannot read {what} {path}: {bad} (corrupt data, or the header's "
                      "format does not match them)")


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
        elements = read_elements(path)
    except OSError as exc:
        raise InputError(f"cannot read point cloud {path}: {exc.strerror or exc}") from exc
    except BadFile as exc:
        raise BadFile(f"cannot read point cloud {str(exc).removeprefix('cannot read ')}") \
            from None
    vertex = elements.get("vertex")
    if vertex is None:
        raise BadFile(f"cannot read point cloud {path}: PLY header declares no vertices")
    return cloud_of_vertices(path, vertex, "point cloud")


def vertex_arrays(path: Path, vertex: PlyElement, what: str
                  ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Points (N, 3) float64 mm, colours (N, 3) uint8 or None and normals (N, 3) or None
    of a PLY vertex element, checked (``what``: the kind of file, for the message)."""
    d, n = vertex.data, vertex.count
    missing = [c for c in "xyz" if c not in d or isinstance(d[c], list) or d[c].ndim != 1]
    if missing:
        raise BadFile(f"cannot read {what} {path}: vertices have no scalar "
                      f"{', '.join(missing)}")
    with np.errstate(invalid="ignore", over="ignore"):  # damaged values are checked below
        points = np.stack([d[c] for c in "xyz"], axis=1).astype(np.float64)
        normals = None
        if all(c in d and not isinstance(d[c], list) and d[c].ndim == 1
               for c in ("nx", "ny", "nz")):
            normals = np.stack([d[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float64)
        colors = None
        if all(c in d and not isinstance(d[c], list) and d[c].ndim == 1
               for c in ("red", "green", "blue")):
            rgb = np.stack([d[c] for c in ("red", "green", "blue")], axis=1)
            if rgb.dtype.kind == "f":  # colours as 0-1 floats
                rgb = np.nan_to_num(rgb) * 255.0
            colors = np.clip(np.rint(rgb.astype(np.float64)), 0, 255).astype(np.uint8)
    _check_finite(path, points, normals, what)
    assert points.shape == (n, 3)
    return points, colors, normals


def cloud_of_vertices(path: Path, vertex: PlyElement, what: str) -> PointCloud:
    """The :class:`PointCloud` of a PLY vertex element (see :func:`read_ply`)."""
    points, colors, normals = vertex_arrays(path, vertex, what)
    n = len(points)
    d = vertex.data

    def ints(name: str, dtype: type, low: int, high: int) -> np.ndarray:
        v = d.get(name)
        if v is None or isinstance(v, list) or v.ndim != 1:
            return np.zeros(n, dtype)
        with np.errstate(invalid="ignore"):
            return np.clip(np.nan_to_num(v.astype(np.float64)), low, high).astype(dtype)

    return PointCloud(points=points, colors=np.zeros((n, 3), np.uint8) if colors is None
                      else colors, normals=normals, viewpoints=np.zeros((n, 3)),
                      laser=ints("laser", np.int8, -128, 127),
                      step=ints("step", np.int32, -2**31, 2**31 - 1))
