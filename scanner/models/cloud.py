"""Point clouds: the container, normals, PLY files and a software preview.

Coordinates are in the turntable frame (millimetres, origin at the centre of
the table top, z up).  Nothing here needs a GPU or an OpenGL context: the
preview is rendered with numpy and OpenCV only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    import open3d as o3d
from scipy.spatial import cKDTree

from scanner.errors import InputError

__all__ = [
    "PREVIEW_BACKGROUND_RGB",
    "PREVIEW_VIEWS",
    "PointCloud",
    "estimate_normals",
    "read_ply",
    "render_preview",
    "to_open3d",
    "write_ply",
]

PathLike = str | os.PathLike[str]


def _float_field(name: str, value: object, n: int | None) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    expected = f"(N, 3) = ({n}, 3)" if n is not None else "(N, 3)"
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _int_field(name: str, value: object, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "biu":
        # A float colour array is most likely 0..1 and would silently become 0/1.
        raise ValueError(f"{name} must be an integer array ({np.dtype(dtype)}), got {arr.dtype}")
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape} to match points, got {arr.shape}")
    info = np.iinfo(dtype)
    if arr.size and (arr.min() < info.min or arr.max() > info.max):
        raise ValueError(f"{name} values must lie in [{info.min}, {info.max}]")
    return arr.astype(dtype, copy=False)


@dataclass
class PointCloud:
    """Coloured 3D points in the turntable frame, with where each was seen from.

    Attributes
    ----------
    points : (N, 3) float64 array
        Positions, millimetres.
    colors : (N, 3) uint8 array
        RGB colour of each point.
    normals : (N, 3) float64 array or None
        Unit surface normals (oriented outward, toward the viewpoint), or None
        when not estimated yet.
    viewpoints : (N, 3) float64 array
        Camera centre, millimetres, from which each point was seen; used to
        orient normals.
    laser : (N,) int8 array
        Index of the laser line that produced each point.
    step : (N,) int32 array
        Turntable step index at which each point was captured.

    Raises
    ------
    ValueError
        From ``__post_init__`` when a field has the wrong shape or dtype kind
        (the message names the field and both shapes), when an integer field
        is out of range for its dtype, or when positions are not finite.
        Fields are converted to the dtypes above (without copying when they
        already have them).
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None
    viewpoints: np.ndarray
    laser: np.ndarray
    step: np.ndarray

    def __post_init__(self) -> None:
        self.points = _float_field("points", self.points, None)
        n = self.points.shape[0]
        self.colors = _int_field("colors", self.colors, (n, 3), np.uint8)
        if self.normals is not None:
            self.normals = _float_field("normals", self.normals, n)
        self.viewpoints = _float_field("viewpoints", self.viewpoints, n)
        self.laser = _int_field("laser", self.laser, (n,), np.int8)
        self.step = _int_field("step", self.step, (n,), np.int32)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def empty(cls, *, with_normals: bool = False) -> PointCloud:
        """Return a cloud of zero points (normals ``(0, 3)`` if ``with_normals``)."""
        return cls(
            points=np.zeros((0, 3)),
            colors=np.zeros((0, 3), np.uint8),
            normals=np.zeros((0, 3)) if with_normals else None,
            viewpoints=np.zeros((0, 3)),
            laser=np.zeros(0, np.int8),
            step=np.zeros(0, np.int32),
        )

    @classmethod
    def concatenate(cls, clouds: Iterable[PointCloud]) -> PointCloud:
        """Join clouds end to end, keeping their order.

        Parameters
        ----------
        clouds : iterable of PointCloud
            May be empty (gives an empty cloud).

        Returns
        -------
        PointCloud
            Normals are kept only if every non-empty input has them; otherwise
            the result has ``normals=None`` (empty inputs do not count, so an
            empty cloud without normals can be joined to ones with normals).
        """
        clouds = list(clouds)
        if not clouds:
            return cls.empty()
        filled = [c for c in clouds if len(c)]
        keep_normals = all(c.normals is not None for c in filled) and (
            bool(filled) or all(c.normals is not None for c in clouds)
        )
        normals = None
        if keep_normals:
            normals = np.concatenate(
                [c.normals if c.normals is not None else np.zeros((0, 3)) for c in clouds]
            )
        return cls(
            points=np.concatenate([c.points for c in clouds]),
            colors=np.concatenate([c.colors for c in clouds]),
            normals=normals,
            viewpoints=np.concatenate([c.viewpoints for c in clouds]),
            laser=np.concatenate([c.laser for c in clouds]),
            step=np.concatenate([c.step for c in clouds]),
        )

    def select(self, mask: np.ndarray) -> PointCloud:
        """Return the points picked by ``mask`` as a new cloud (arrays copied).

        Parameters
        ----------
        mask : (N,) bool array, or (M,) integer index array

        Raises
        ------
        ValueError
            If a boolean mask does not have shape ``(N,)``.
        """
        mask = np.asarray(mask)
        if mask.size == 0 and mask.dtype != bool:
            mask = mask.astype(np.intp)  # np.asarray([]) is float64
        if mask.dtype == bool and mask.shape != (len(self),):
            raise ValueError(f"mask must have shape ({len(self)},), got {mask.shape}")
        if mask.dtype != bool and mask.dtype.kind not in "iu":
            raise ValueError(f"mask must be boolean or integer indices, got dtype {mask.dtype}")
        return PointCloud(
            points=self.points[mask],
            colors=self.colors[mask],
            normals=None if self.normals is None else self.normals[mask],
            viewpoints=self.viewpoints[mask],
            laser=self.laser[mask],
            step=self.step[mask],
        )


def _open3d():
    """Open3D, imported on first use: it takes seconds to load and most commands never need it."""
    import open3d

    return open3d


def _quiet() -> o3d.utility.VerbosityContextManager:
    # Open3D prints its own warnings for failures we report as InputError.
    o3d = _open3d()
    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def to_open3d(cloud: PointCloud) -> o3d.geometry.PointCloud:
    """The cloud as an Open3D legacy point cloud (points, colours in [0, 1], normals if any)."""
    o3d = _open3d()
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(cloud.points)
    pc.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)
    if cloud.normals is not None:
        pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    return pc


def estimate_normals(
    cloud: PointCloud, *, radius_mm: float = 2.0, max_nn: int = 30
) -> PointCloud:
    """Estimate unit normals and orient each toward the camera that saw its point.

    Parameters
    ----------
    cloud : PointCloud
        Input; not modified.
    radius_mm : float
        Neighbourhood radius, millimetres (Open3D's hybrid KD-tree search).
    max_nn : int
        Most neighbours used per point.

    Returns
    -------
    PointCloud
        A copy of ``cloud`` with ``normals`` (N, 3) set.  A normal is flipped
        where ``dot(n, viewpoint - p) < 0``.  A point with fewer than 3
        points (itself included) within ``radius_mm`` has no defined plane, so
        its normal is the unit direction toward its viewpoint instead
        (``+z`` if the viewpoint coincides with the point).
    """
    if radius_mm <= 0 or max_nn < 3:
        raise ValueError(f"need radius_mm > 0 and max_nn >= 3, got {radius_mm}, {max_nn}")
    n = len(cloud)
    if n == 0:
        return PointCloud(
            points=cloud.points, colors=cloud.colors, normals=np.zeros((0, 3)),
            viewpoints=cloud.viewpoints, laser=cloud.laser, step=cloud.step,
        )
    o3d = _open3d()
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(cloud.points)
    with _quiet():
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=max_nn))
    normals = np.asarray(pc.normals, dtype=np.float64).copy()

    to_view = cloud.viewpoints - cloud.points
    dist = np.linalg.norm(to_view, axis=1)
    toward = np.zeros_like(to_view)
    toward[:, 2] = 1.0
    ok = dist > 1e-12
    toward[ok] = to_view[ok] / dist[ok, None]

    # Open3D returns an arbitrary (0, 0, 1) when a point has too few neighbours.
    # Third-nearest (self included) beyond the radius means fewer than 3 points in it.
    third, _ = cKDTree(cloud.points).query(cloud.points, k=[3], distance_upper_bound=radius_mm)
    lonely = ~np.isfinite(third[:, 0])
    normals[lonely] = toward[lonely]

    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return PointCloud(
        points=cloud.points, colors=cloud.colors, normals=normals,
        viewpoints=cloud.viewpoints, laser=cloud.laser, step=cloud.step,
    )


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
    from scanner.io.atomic import atomic_write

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
            raise InputError(f"cannot read point cloud {path}: not a PLY file")
        end = head.find(b"end_header")
        newline = head.find(b"\n", end)
        if end < 0 or newline < 0:
            raise InputError(f"cannot read point cloud {path}: PLY header has no end_header")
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
            raise InputError(f"cannot read point cloud {path}: PLY header declares no vertices")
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
        raise InputError(f"cannot read point cloud {path}: file is truncated")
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
        raise InputError(f"cannot read point cloud {path}: non-finite coordinates")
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
    with _quiet():
        pc = _open3d().io.read_point_cloud(str(path), format="ply")
    points = np.asarray(pc.points, dtype=np.float64)
    if points.shape[0] != declared:
        raise InputError(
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


# --------------------------------------------------------------------------- preview

PREVIEW_BACKGROUND_RGB: tuple[int, int, int] = (40, 40, 40)
"""Background colour of every preview panel."""

# Direction from the object toward the (orthographic) camera of each view.
PREVIEW_VIEWS: dict[str, tuple[float, float, float]] = {
    "front": (0.0, -1.0, 0.0),
    "back": (0.0, 1.0, 0.0),
    "side": (1.0, 0.0, 0.0),
    "right": (1.0, 0.0, 0.0),
    "left": (-1.0, 0.0, 0.0),
    "top": (0.0, 0.0, 1.0),
    "bottom": (0.0, 0.0, -1.0),
    "iso": (1.0, -1.0, 1.0),
}

_TEXT_RGB = (225, 225, 225)
_DIM_RGB = (150, 150, 150)
_GREY_POINT = np.array([0.8, 0.8, 0.8])
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_LIGHT_CAM = np.array([-0.35, 0.45, 1.0]) / np.linalg.norm([-0.35, 0.45, 1.0])  # upper left
_PERCENTILES = (0.5, 99.5)  # framing ignores the outermost 0.5 % on each side


def _view_basis(toward: Sequence[float]) -> np.ndarray:
    """Rows: screen right, screen up, toward the viewer (world coordinates)."""
    back = np.asarray(toward, dtype=np.float64)
    back /= np.linalg.norm(back)
    forward = -back
    up_hint = np.array([0.0, 0.0, 1.0])
    if abs(forward @ up_hint) > 0.99:
        up_hint = np.array([0.0, 1.0, 0.0])  # top/bottom views: +y up on screen
    right = np.cross(forward, up_hint)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.stack([right, up, back])


def _disc_offsets(radius: int) -> list[tuple[int, int]]:
    r2 = (radius + 0.5) ** 2
    offs = [
        (dy, dx)
        for dy in range(-radius, radius + 1)
        for dx in range(-radius, radius + 1)
        if (dy or dx) and dy * dy + dx * dx <= r2
    ]
    return offs


def _shift(d: int, n: int) -> tuple[slice, slice]:
    """Target and source slices that move an axis of length ``n`` by ``d``."""
    if d >= 0:
        return slice(d, n), slice(0, n - d)
    return slice(0, n + d), slice(-d, n)


def _splat_radius(px: np.ndarray, py: np.ndarray, w: int) -> int:
    """Pick a disc radius (1-3 px) that closes the gaps between neighbouring points."""
    cell = 4
    cells = np.unique((py // cell) * (w // cell + 1) + px // cell).size
    area = cells * cell * cell
    # Roughly half the points of a closed surface face away and are hidden.
    front_density = max(px.size / 2.0, 1.0) / area
    spacing = 1.0 / math.sqrt(front_density)
    # Randomly scattered points need a disc radius of about one spacing to leave few holes.
    return int(np.clip(round(spacing), 1, 3))


def _nice_length(target: float) -> float:
    if target <= 0:
        return 1.0
    base = 10.0 ** math.floor(math.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * base <= target:
            return m * base
    return base


def _render_panel(
    points: np.ndarray,
    colors: np.ndarray,
    normals: np.ndarray | None,
    basis: np.ndarray,
    w: int,
    h: int,
    font_scale: float,
) -> np.ndarray:
    """Render one orthographic view; returns an (h, w, 3) uint8 RGB image."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = PREVIEW_BACKGROUND_RGB
    band = int(28 * font_scale / 0.6)  # keep the label clear of the object
    ch = h - band
    if ch < 8 or w < 8:
        return img

    cam = points @ basis.T
    lo, hi = np.percentile(cam, _PERCENTILES, axis=0)
    centre = (lo[:2] + hi[:2]) / 2.0
    extent = np.maximum(hi[:2] - lo[:2], 1e-3)
    scale = 0.84 * min(w / extent[0], ch / extent[1])  # pixels per mm, 8 % margin
    if not np.isfinite(scale) or scale <= 0:
        scale = 1.0
    pxf = (cam[:, 0] - centre[0]) * scale + (w - 1) / 2.0
    pyf = band + (ch - 1) / 2.0 - (cam[:, 1] - centre[1]) * scale
    px = np.rint(pxf).astype(np.int64)
    py = np.rint(pyf).astype(np.int64)
    inside = (px >= 0) & (px < w) & (py >= band) & (py < h)
    idx = np.flatnonzero(inside)

    if idx.size:
        px, py, depth = px[idx], py[idx], -cam[idx, 2]  # depth: smaller is nearer
        radius = _splat_radius(px, py - band, w)
        # Nearest point per pixel: stable sort by depth, first occurrence per pixel.
        order = np.argsort(depth, kind="stable")
        lin = py[order] * w + px[order]
        _, first = np.unique(lin, return_index=True)
        win = order[first]
        src = idx[win]

        if normals is not None:
            light = basis.T @ _LIGHT_CAM
            shade = 0.35 + 0.65 * np.abs(normals[src] @ light)
            rgb = np.clip(colors[src] * shade[:, None], 0.0, 1.0)
        else:
            rgb = colors[src]

        zbuf = np.full((h, w), np.inf, np.float32)
        cbuf = np.zeros((h, w, 3), np.float32)
        zbuf[py[win], px[win]] = depth[win]
        cbuf[py[win], px[win]] = rgb
        # Splat discs by shifting the one-point-per-pixel buffers: cost is per
        # pixel and offset, not per point.
        zout, cout = zbuf.copy(), cbuf.copy()
        for dy, dx in _disc_offsets(radius):
            ty, sy = _shift(dy, h)
            tx, sx = _shift(dx, w)
            nearer = zbuf[sy, sx] < zout[ty, tx]
            np.copyto(zout[ty, tx], zbuf[sy, sx], where=nearer)
            np.copyto(cout[ty, tx], cbuf[sy, sx], where=nearer[..., None])
        hit = np.isfinite(zout)
        hit[:band] = False
        if normals is None:
            cout *= _depth_shade(zout, hit, scale)[..., None]
        img[hit] = np.rint(cout[hit] * 255.0).astype(np.uint8)

    _draw_axes(img, basis, font_scale)
    _draw_scale_bar(img, scale, font_scale)
    return img


def _depth_shade(zbuf: np.ndarray, hit: np.ndarray, px_per_mm: float) -> np.ndarray:
    """Shade factor (h, w) from normals of the rendered depth map (no point normals).

    ``zbuf`` is distance from the viewer in mm (inf where empty).  The depth is
    smoothed first, with empty pixels left out, so scan noise does not speckle.
    """
    weight = hit.astype(np.float32)
    z = np.where(hit, zbuf, 0.0).astype(np.float32)
    norm = cv2.blur(weight, (5, 5))
    z = np.where(hit, cv2.blur(z * weight, (5, 5)) / np.maximum(norm, 1e-6), 0.0)
    # Central differences; a missing neighbour is replaced by the pixel itself.
    grads = []
    for axis in (1, 0):
        ahead = np.roll(z, -1, axis)
        behind = np.roll(z, 1, axis)
        ahead = np.where(np.roll(hit, -1, axis), ahead, z)
        behind = np.where(np.roll(hit, 1, axis), behind, z)
        grads.append(np.clip((ahead - behind) * 0.5 * px_per_mm, -4.0, 4.0))
    dz_dx, dz_drow = grads
    # Camera frame: x right, y up, z toward the viewer; the distance grows away from it.
    n = np.stack([dz_dx, -dz_drow, np.ones_like(z)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return (0.35 + 0.65 * np.abs(n @ _LIGHT_CAM)).astype(np.float32)


def _draw_axes(img: np.ndarray, basis: np.ndarray, font_scale: float) -> None:
    h = img.shape[0]
    length = 22.0 * font_scale / 0.6
    ox, oy = int(12 + length), int(h - 12 - length)
    for axis, name, rgb in ((0, "x", (230, 70, 70)), (1, "y", (70, 200, 70)),
                            (2, "z", (90, 130, 255))):
        sx, sy = float(basis[0, axis]), float(basis[1, axis])
        if math.hypot(sx, sy) < 0.2:
            continue  # axis points at the viewer; an arrow would be a dot
        end = (round(ox + sx * length), round(oy - sy * length))
        cv2.line(img, (ox, oy), end, rgb, 1, cv2.LINE_AA)
        cv2.putText(img, name, (end[0] + 2, end[1] + 4), _FONT, 0.7 * font_scale, rgb, 1,
                    cv2.LINE_AA)


def _draw_scale_bar(img: np.ndarray, px_per_mm: float, font_scale: float) -> None:
    h, w = img.shape[:2]
    mm = _nice_length(0.2 * w / px_per_mm)
    length = round(mm * float(px_per_mm))
    if length < 4:
        return
    x1, y = w - 14, h - 14
    x0 = x1 - length
    cv2.line(img, (x0, y), (x1, y), _DIM_RGB, 1, cv2.LINE_AA)
    for x in (x0, x1):
        cv2.line(img, (x, y - 4), (x, y + 4), _DIM_RGB, 1, cv2.LINE_AA)
    label = f"{mm:g} mm"
    (tw, _), _ = cv2.getTextSize(label, _FONT, 0.7 * font_scale, 1)
    cv2.putText(img, label, ((x0 + x1 - tw) // 2, y - 7), _FONT, 0.7 * font_scale, _DIM_RGB, 1,
                cv2.LINE_AA)


def _write_png(img_rgb: np.ndarray, path: Path) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"cannot write preview to {path}: PNG encoding failed")
    try:
        path.write_bytes(buf.tobytes())
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if not path.parent.is_dir():
            reason = f"directory {path.parent} does not exist"
        raise InputError(f"cannot write preview to {path}: {reason}") from exc


def check_preview_args(path: str | Path, size: Sequence[int],
                       views: Iterable[str]) -> tuple[Path, int, int, list[str]]:
    """Check a preview's path, size and views before any rendering (the common mistakes).

    Returns ``(path, width, height, views)``; InputError for a size under
    64 x 64 px, no or unknown views, or a path that cannot be written.
    """
    path = Path(path)
    width, height = (int(v) for v in size)
    if width < 64 or height < 64:
        raise InputError(f"preview size must be at least 64 x 64 px, got {width} x {height}")
    views = list(views)
    if not views:
        raise InputError("preview needs at least one view")
    unknown = [v for v in views if v not in PREVIEW_VIEWS]
    if unknown:
        raise InputError(
            f"unknown preview view {unknown[0]!r} (choose from {', '.join(PREVIEW_VIEWS)})"
        )
    if not path.parent.is_dir():
        raise InputError(f"cannot write preview to {path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise InputError(f"cannot write preview to {path}: it is a directory")
    return path, width, height, views


def render_preview(
    cloud: PointCloud,
    path: PathLike,
    *,
    size: tuple[int, int] = (1200, 900),
    views: Sequence[str] = ("front", "side", "top", "iso"),
) -> None:
    """Write a PNG showing the cloud from several directions, without a GPU.

    Each panel is an orthographic projection with a z-buffer (the nearest
    point wins each pixel); points are splatted as discs of 1-3 px radius,
    chosen from the point density so surfaces look closed.  The colour is
    shaded by ``0.35 + 0.65·|n·light|``, with the cloud's normals or, when it
    has none, normals taken from the rendered depth map.  Each panel is framed
    on the 0.5-99.5 percentile range of the projected points (so a few
    outliers do not shrink the object) and carries its view name, an axis
    triad and a scale bar; a footer gives the point
    count and the bounding-box size in millimetres.

    Views (camera direction): ``front`` looks along +y, ``side``/``right``
    along -x, ``top`` down -z (+y up on screen), ``iso`` from (+x, -y, +z);
    also ``back``, ``left`` and ``bottom``.

    Parameters
    ----------
    cloud : PointCloud
        May be empty: the PNG then says "no points".  A cloud whose colours
        are all near black (e.g. read from a PLY without colours) is drawn in
        light grey so it shows against the dark background.
    path : str or path-like
        PNG file to write (always PNG-encoded, whatever the suffix).
    size : (int, int)
        Image ``(width, height)`` in pixels; the PNG is ``height`` x ``width``.
    views : sequence of str
        Panels, laid out row by row in a near-square grid (2 x 2 for 4).

    Raises
    ------
    InputError
        For an unknown view, a size smaller than 64 x 64 px or no views, or
        ``cannot write preview to <path>: <reason>`` when the file cannot be
        written.
    """
    path, width, height, views = check_preview_args(path, size, views)

    font_scale = max(0.35, 0.6 * min(width / 1200, height / 900))
    img = np.empty((height, width, 3), np.uint8)
    img[:] = PREVIEW_BACKGROUND_RGB
    footer = int(34 * font_scale / 0.6)
    n = len(cloud)

    if n == 0:
        text = "no points"
        fs = 2.0 * font_scale
        (tw, th), _ = cv2.getTextSize(text, _FONT, fs, 2)
        cv2.putText(img, text, ((width - tw) // 2, (height + th) // 2), _FONT, fs, _TEXT_RGB, 2,
                    cv2.LINE_AA)
        _write_png(img, path)
        return

    colors = cloud.colors.astype(np.float32) / 255.0
    if cloud.colors.max() < 16:
        colors[:] = _GREY_POINT
    cols = math.ceil(math.sqrt(len(views)))
    rows = math.ceil(len(views) / cols)
    pw, ph = width // cols, (height - footer) // rows
    for i, name in enumerate(views):
        r, c = divmod(i, cols)
        panel = _render_panel(cloud.points, colors, cloud.normals,
                              _view_basis(PREVIEW_VIEWS[name]), pw, ph, font_scale)
        cv2.putText(panel, name, (8, int(20 * font_scale / 0.6)), _FONT, font_scale, _TEXT_RGB,
                    1, cv2.LINE_AA)
        img[r * ph:(r + 1) * ph, c * pw:(c + 1) * pw] = panel
    # Thin separators between panels.
    for c in range(1, cols):
        cv2.line(img, (c * pw, 0), (c * pw, rows * ph - 1), (70, 70, 70), 1)
    for r in range(1, rows + 1):
        cv2.line(img, (0, r * ph), (width - 1, r * ph), (70, 70, 70), 1)

    span = cloud.points.max(axis=0) - cloud.points.min(axis=0)
    text = (f"{n:,} points   bounding box {span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm"
            f" (x y z)   normals: {'yes' if cloud.normals is not None else 'no'}")
    cv2.putText(img, text, (8, height - int(11 * font_scale / 0.6)), _FONT, font_scale,
                _TEXT_RGB, 1, cv2.LINE_AA)
    _write_png(img, path)
