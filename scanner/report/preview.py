"""Headless preview pictures of point clouds and meshes: several views in one PNG.

Nothing here needs a GPU, an OpenGL context or a display: a cloud is
splatted with numpy and OpenCV (:func:`render_preview`), a mesh is ray-cast on
the CPU with Open3D's ``RaycastingScene`` (:func:`render_mesh_preview`).  Both
lay out the same orthographic views (:data:`PREVIEW_VIEWS`) with the same
labels, axis triad and scale bar.  Coordinates are millimetres in the
turntable frame (see :mod:`scanner.models.cloud`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from scanner.errors import InputError
from scanner.models.o3d import open3d

if TYPE_CHECKING:
    import open3d as o3d

    from scanner.models.cloud import PointCloud
    from scanner.models.mesh import Mesh

__all__ = [
    "PREVIEW_BACKGROUND_RGB",
    "PREVIEW_VIEWS",
    "check_preview_args",
    "render_mesh_preview",
    "render_preview",
]

PathLike = str | os.PathLike[str]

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


def _canvas(width: int, height: int) -> np.ndarray:
    """An empty (height, width, 3) uint8 RGB picture in the background colour."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = PREVIEW_BACKGROUND_RGB
    return img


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
    img = _canvas(w, h)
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


def _font_scale(width: int, height: int) -> float:
    """Text size for a picture of ``width`` x ``height`` px (0.6 at the default 1200 x 900)."""
    return max(0.35, 0.6 * min(width / 1200, height / 900))


def _write_message(path: Path, width: int, height: int, text: str) -> None:
    """A picture with only ``text`` in its middle (for an empty cloud or mesh)."""
    img = _canvas(width, height)
    fs = 2.0 * _font_scale(width, height)
    (tw, th), _ = cv2.getTextSize(text, _FONT, fs, 2)
    cv2.putText(img, text, ((width - tw) // 2, (height + th) // 2), _FONT, fs, _TEXT_RGB, 2,
                cv2.LINE_AA)
    _write_png(img, path)


def _write_views(path: Path, width: int, height: int, views: Sequence[str],
                 panel: Callable[[np.ndarray, int, int, float], np.ndarray], footer: str) -> None:
    """Lay the views out row by row in a near-square grid, label them, add the footer line.

    ``panel(basis, w, h, font_scale)`` renders one view as an (h, w, 3) uint8 RGB image.
    """
    font_scale = _font_scale(width, height)
    img = _canvas(width, height)
    footer_px = int(34 * font_scale / 0.6)
    cols = math.ceil(math.sqrt(len(views)))
    rows = math.ceil(len(views) / cols)
    pw, ph = width // cols, (height - footer_px) // rows
    for i, name in enumerate(views):
        r, c = divmod(i, cols)
        picture = panel(_view_basis(PREVIEW_VIEWS[name]), pw, ph, font_scale)
        cv2.putText(picture, name, (8, int(20 * font_scale / 0.6)), _FONT, font_scale,
                    _TEXT_RGB, 1, cv2.LINE_AA)
        img[r * ph:(r + 1) * ph, c * pw:(c + 1) * pw] = picture
    # Thin separators between panels.
    for c in range(1, cols):
        cv2.line(img, (c * pw, 0), (c * pw, rows * ph - 1), (70, 70, 70), 1)
    for r in range(1, rows + 1):
        cv2.line(img, (0, r * ph), (width - 1, r * ph), (70, 70, 70), 1)
    cv2.putText(img, footer, (8, height - int(11 * font_scale / 0.6)), _FONT, font_scale,
                _TEXT_RGB, 1, cv2.LINE_AA)
    _write_png(img, path)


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
    if len(cloud) == 0:
        _write_message(path, width, height, "no points")
        return
    colors = cloud.colors.astype(np.float32) / 255.0
    if cloud.colors.max() < 16:
        colors[:] = _GREY_POINT
    span = cloud.points.max(axis=0) - cloud.points.min(axis=0)
    footer = (f"{len(cloud):,} points   bounding box "
              f"{span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm (x y z)   "
              f"normals: {'yes' if cloud.normals is not None else 'no'}")
    _write_views(path, width, height, views,
                 lambda basis, w, h, fs: _render_panel(cloud.points, colors, cloud.normals,
                                                       basis, w, h, fs),
                 footer)


# --------------------------------------------------------------------------- meshes

_BACK_TINT = np.array([0.95, 0.45, 0.4])  # inside of an open mesh seen through a hole


def _render_mesh_panel(scene: o3d.t.geometry.RaycastingScene, mesh: Mesh,
                       colors: np.ndarray, basis: np.ndarray, w: int, h: int,
                       font_scale: float) -> np.ndarray:
    """One orthographic ray-cast view; an (h, w, 3) uint8 RGB image."""
    o3d = open3d()
    img = _canvas(w, h)
    band = int(28 * font_scale / 0.6)
    ch = h - band
    if ch < 8 or w < 8:
        return img
    cam = mesh.vertices @ basis.T
    lo, hi = cam.min(axis=0), cam.max(axis=0)
    centre = (lo[:2] + hi[:2]) / 2.0
    extent = np.maximum(hi[:2] - lo[:2], 1e-3)
    scale = 0.84 * min(w / extent[0], ch / extent[1])
    px, py = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(band, h, dtype=np.float64))
    sx = (px - (w - 1) / 2.0) / scale + centre[0]
    sy = (band + (ch - 1) / 2.0 - py) / scale + centre[1]
    start = hi[2] + 1.0 + 0.01 * float(np.max(hi - lo))  # in front of everything
    origins = (sx[..., None] * basis[0] + sy[..., None] * basis[1] + start * basis[2])
    dirs = np.broadcast_to(-basis[2], origins.shape)
    rays = np.concatenate([origins, dirs], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = prim != scene.INVALID_ID
    if ok.any():
        uv = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        normal = hit["primitive_normals"].numpy()[ok].astype(np.float64)
        tri = mesh.triangles[prim[ok]]
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        rgb = np.einsum("nk,nkc->nc", bary, colors[tri])
        light = basis.T @ _LIGHT_CAM
        rgb = rgb * (0.35 + 0.65 * np.abs(normal @ light))[:, None]
        back = normal @ basis[2] < 0
        rgb[back] *= _BACK_TINT
        panel = img[band:].reshape(-1, 3)
        panel[ok] = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    _draw_axes(img, basis, font_scale)
    _draw_scale_bar(img, scale, font_scale)
    return img


def render_mesh_preview(
    mesh: Mesh,
    path: PathLike,
    *,
    size: tuple[int, int] = (1200, 900),
    views: Sequence[str] = ("front", "side", "top", "iso"),
) -> None:
    """Write a PNG of the mesh from several directions, ray-cast on the CPU.

    Laid out and labelled like :func:`render_preview`: one
    orthographic panel per view with its name, an axis triad and a scale bar,
    and a footer with the vertex and triangle counts, the bounding box and
    the number of boundary (open) edges.  Each pixel is a ray cast with
    Open3D's ``RaycastingScene`` (no OpenGL context); the colour (vertex
    colours interpolated, or light grey) is shaded by ``0.35 + 0.65·|n·light|``
    with the triangle's normal, and the back of a triangle (the inside of the
    surface, seen through a hole) is tinted red.

    Parameters
    ----------
    mesh : Mesh
        May be empty: the PNG then says "no triangles".
    path : str or path-like
        PNG file to write.
    size : (int, int)
        Image ``(width, height)`` in pixels.
    views : sequence of str
        Panels, from :data:`PREVIEW_VIEWS`.

    Raises
    ------
    InputError
        For an unknown view, a size under 64 x 64 px or no views, or
        ``cannot write preview to <path>: <reason>``.
    """
    path, width, height, views = check_preview_args(path, size, views)
    if len(mesh) == 0:
        _write_message(path, width, height, "no triangles")
        return
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    if mesh.vertex_colors is not None and mesh.vertex_colors.max() >= 16:
        colors = mesh.vertex_colors.astype(np.float64) / 255.0
    else:
        colors = np.full((len(mesh.vertices), 3), 0.8)
    span = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    open_edges = mesh.boundary_edges()
    footer = (f"{len(mesh.vertices):,} vertices, {len(mesh):,} triangles   bounding box "
              f"{span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm   "
              + ("closed" if open_edges == 0 else f"{open_edges:,} open edges"))
    _write_views(path, width, height, views,
                 lambda basis, w, h, fs: _render_mesh_panel(scene, mesh, colors, basis, w, h, fs),
                 footer)
