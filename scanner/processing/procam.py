"""Projector-camera triangulation: camera rays against projector planes or rays.

Both lenses' distortion is modelled.  With columns only, each decoded column
is a surface in space (a plane bent by the projector's distortion); the point
on the camera ray is found by intersecting the plane of the column at the
projector row where the point lands, iterated to a fixed point.  With columns
and rows, the camera ray and the projector ray are triangulated by minimising
the reprojection error in both devices (Gauss-Newton from the midpoint), and a
gate drops pairs of rays that miss each other by too much: they come from
wrongly decoded pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scanner.processing.geometry import CameraModel, RigidTransform

__all__ = ["ProcamPoints", "ProjectorModel", "consistent_mask", "depth_edges",
           "points_from_maps", "triangulate_columns", "triangulate_rays"]


class ProjectorModel(Protocol):
    """What triangulation needs of a projector: a calibrated projector
    (:class:`scanner.io.calibration_file.ProjectorCalibration`) is one.

    Attributes
    ----------
    model : CameraModel
        Projector intrinsics and distortion (an inverse camera).
    camera_to_projector : RigidTransform
        Maps camera-frame points (mm) to the projector frame.
    """

    @property
    def model(self) -> CameraModel:
        """The projector as an inverse camera: intrinsics and distortion, projector pixels."""
        ...

    @property
    def camera_to_projector(self) -> RigidTransform:
        """Camera frame to projector frame, mm."""
        ...


@dataclass(frozen=True)
class ProcamPoints:
    """Triangulated points and how well their rays met.

    Attributes
    ----------
    points : (N, 3) array
        Camera frame, mm (NaN where not valid).
    gap_mm : (N,) array
        Closest distance between the camera ray and the projector ray, mm.
    error_px : (N,) array
        Larger of the camera and projector reprojection errors, pixels.
    valid : (N,) bool array
        Passed the gate.
    """

    points: np.ndarray
    gap_mm: np.ndarray
    error_px: np.ndarray
    valid: np.ndarray


def _check_pixels(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    return arr


def triangulate_columns(cam_pixels: np.ndarray, proj_x: np.ndarray, camera: CameraModel,
                        projector: ProjectorModel, *, iterations: int = 4) -> np.ndarray:
    """Camera rays against the surfaces of decoded projector columns.

    Parameters
    ----------
    cam_pixels : (N, 2) array
        Camera pixels ``(u, v)`` (distorted, as captured).
    proj_x : (N,) array
        Decoded projector column of each, projector pixels (distorted).
    camera : CameraModel
    projector : ProjectorModel
    iterations : int
        Fixed-point iterations for the projector row (distortion couples it
        with the column); 4 reaches 1e-6 px for ordinary lenses.

    Returns
    -------
    (N, 3) array
        Camera-frame points, mm; NaN where a ray misses the column's plane.
    """
    pix = _check_pixels(cam_pixels, "cam_pixels")
    px = np.asarray(proj_x, np.float64).reshape(-1)
    if len(px) != len(pix):
        raise ValueError(f"{len(pix)} camera pixels but {len(px)} projector columns")
    rays = camera.pixel_to_ray(pix)
    model = projector.model
    rot = projector.camera_to_projector.rotation
    t = projector.camera_to_projector.translation
    # Start at the projector's principal row; then use the row where the point lands.
    rows = np.full(len(px), model.matrix[1, 2])
    points = np.full((len(px), 3), np.nan)
    for _ in range(max(1, iterations)):
        xn = model.normalize(np.stack([px, rows], axis=1))[:, 0]
        # Column plane in the projector frame: x - xn z = 0, normal (1, 0, -xn).
        n_proj = np.stack([np.ones_like(xn), np.zeros_like(xn), -xn], axis=1)
        n_cam = n_proj @ rot  # R^T n for each row
        offset = -(n_proj @ t)  # n_cam . p = offset
        denom = np.einsum("ij,ij->i", n_cam, rays)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = offset / denom
        bad = ~(s > 0) | (np.abs(denom) < 1e-9)
        points = rays * s[:, None]
        points[bad] = np.nan
        uv = model.project(projector.camera_to_projector.apply(np.nan_to_num(points)))
        rows = np.where(bad, rows, uv[:, 1])
    return points


def triangulate_rays(cam_pixels: np.ndarray, proj_pixels: np.ndarray, camera: CameraModel,
                     projector: ProjectorModel, *, max_gap_mm: float = 1.0,
                     max_error_px: float = 2.0, iterations: int = 3) -> ProcamPoints:
    """Optimal triangulation of camera and projector rays, with a gate.

    Parameters
    ----------
    cam_pixels : (N, 2) array
        Camera pixels (distorted, as captured).
    proj_pixels : (N, 2) array
        Decoded projector pixels ``(x, y)`` of each (distorted).
    camera : CameraModel
    projector : ProjectorModel
    max_gap_mm : float
        Rays that pass farther apart than this are not the same point.
    max_error_px : float
        Points whose reprojection error in either device exceeds this are dropped.
    iterations : int
        Gauss-Newton steps on the reprojection error, from the midpoint.

    Returns
    -------
    ProcamPoints
    """
    cp = _check_pixels(cam_pixels, "cam_pixels")
    pp = _check_pixels(proj_pixels, "proj_pixels")
    if len(cp) != len(pp):
        raise ValueError(f"{len(cp)} camera pixels but {len(pp)} projector pixels")
    rot = projector.camera_to_projector.rotation
    t = projector.camera_to_projector.translation
    xc = camera.normalize(cp)
    xp = projector.model.normalize(pp)
    d1 = np.concatenate([xc, np.ones((len(cp), 1))], axis=1)
    d2 = np.concatenate([xp, np.ones((len(pp), 1))], axis=1) @ rot  # R^T d for each row
    o2 = -rot.T @ t
    # Midpoint of the common perpendicular.
    # Minimise |s d1 - (o2 + u d2)|^2 over s, u (normal equations, Cramer's rule).
    a, b, c = (d1 * d1).sum(1), (d1 * d2).sum(1), (d2 * d2).sum(1)
    w1, w2 = d1 @ o2, d2 @ o2
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (c * w1 - b * w2) / den
        u = (b * w1 - a * w2) / den
    p1 = d1 * s[:, None]
    p2 = o2 + d2 * u[:, None]
    gap = np.linalg.norm(p1 - p2, axis=1)
    x = 0.5 * (p1 + p2)
    fc = camera.matrix[0, 0]
    fp = projector.model.matrix[0, 0]
    for _ in range(iterations):
        x = _gauss_newton_step(x, xc, xp, rot, t, fc, fp)
    # Reprojection errors in each device's own (undistorted) pixels.
    err_c = fc * np.linalg.norm(x[:, :2] / x[:, 2:3] - xc, axis=1)
    q = x @ rot.T + t
    err_p = fp * np.linalg.norm(q[:, :2] / q[:, 2:3] - xp, axis=1)
    error = np.maximum(err_c, err_p)
    valid = (np.isfinite(x).all(axis=1) & (x[:, 2] > 0) & (q[:, 2] > 0) & (s > 0) & (u > 0)
             & (gap <= max_gap_mm) & (error <= max_error_px))
    pts = x.copy()
    pts[~valid] = np.nan
    return ProcamPoints(pts, gap, error, valid)


def _gauss_newton_step(x: np.ndarray, xc: np.ndarray, xp: np.ndarray, rot: np.ndarray,
                       t: np.ndarray, fc: float, fp: float) -> np.ndarray:
    """One Gauss-Newton step of every point on its four reprojection residuals (pixels)."""
    q = x @ rot.T + t
    jac = np.zeros((len(x), 4, 3))
    res = np.zeros((len(x), 4))
    for k, (p, obs, f, r) in enumerate(((x, xc, fc, np.eye(3)), (q, xp, fp, rot))):
        z = p[:, 2]
        res[:, 2 * k] = f * (p[:, 0] / z - obs[:, 0])
        res[:, 2 * k + 1] = f * (p[:, 1] / z - obs[:, 1])
        # d(x/z)/dp = (1/z, 0, -x/z^2), chained through the device's rotation.
        dxz = np.stack([1 / z, np.zeros_like(z), -p[:, 0] / z**2], axis=1) * f
        dyz = np.stack([np.zeros_like(z), 1 / z, -p[:, 1] / z**2], axis=1) * f
        jac[:, 2 * k] = dxz @ r
        jac[:, 2 * k + 1] = dyz @ r
    jtj = np.einsum("nki,nkj->nij", jac, jac)
    jtr = np.einsum("nki,nk->ni", jac, res)
    ok = np.abs(np.linalg.det(jtj)) > 1e-18
    step = np.zeros_like(x)
    step[ok] = np.linalg.solve(jtj[ok], jtr[ok][..., None])[..., 0]
    return x - step


def consistent_mask(proj_x: np.ndarray, proj_y: np.ndarray | None, mask: np.ndarray, *,
                    tolerance_px: float = 1.5) -> np.ndarray:
    """Drop decoded pixels that disagree with their neighbourhood.

    A wrong Gray-code bit or phase period moves a pixel's projector coordinate
    by a whole stripe; when the error lies along the epipolar line the
    triangulation gate cannot see it, but the pixel's neighbours can: a smooth
    surface gives smoothly varying coordinates.  Each map is compared with its
    5x5 median (invalid pixels count as far away, so the edges of valid regions
    lose a pixel, conservatively).

    Parameters
    ----------
    proj_x, proj_y : (H, W) float arrays
        Decoded projector coordinates, projector pixels (``proj_y`` may be None).
    mask : (H, W) bool array
        Pixels valid so far.
    tolerance_px : float
        Largest allowed difference from the local median, projector pixels.

    Returns
    -------
    (H, W) bool array
        ``mask`` without the inconsistent pixels.
    """
    import cv2

    out = np.asarray(mask, bool).copy()
    for m in (proj_x, proj_y):
        if m is None:
            continue
        filled = np.where(out, m, -1.0e4).astype(np.float32)
        med = cv2.medianBlur(filled, 5)
        out &= np.abs(filled - med) <= tolerance_px
    return out


def depth_edges(pixels: np.ndarray, points: np.ndarray, shape: tuple[int, int], *,
                max_jump_mm: float = 3.0) -> np.ndarray:
    """Which points sit on a depth discontinuity (mixed pixels at silhouettes).

    A camera pixel that straddles an object's edge and the background behind it
    decodes to a blend of the two and triangulates to a point floating between
    them, which no ray gate or neighbourhood median sees.  Such pixels are where
    the depth jumps within their 3x3 neighbourhood; they are dropped (the
    silhouette loses one pixel, the surfaces none).

    Parameters
    ----------
    pixels : (N, 2) array
        Camera pixels ``(u, v)`` of the points (integers).
    points : (N, 3) array
        Camera-frame points, mm.
    shape : (int, int)
        Image ``(height, width)``.
    max_jump_mm : float
        Largest depth range within a 3x3 neighbourhood on a surface (a surface
        at 80 degrees to the view at 300 mm spans about 2.5 mm).

    Returns
    -------
    (N,) bool array
        True for points on an edge.
    """
    import cv2

    u = pixels[:, 0].astype(int)
    v = pixels[:, 1].astype(int)
    z = points[:, 2].astype(np.float32)
    hi = np.full(shape, -1.0e6, np.float32)
    lo = np.full(shape, 1.0e6, np.float32)
    hi[v, u] = z
    lo[v, u] = z
    kernel = np.ones((3, 3), np.uint8)
    rng = cv2.dilate(hi, kernel) - cv2.erode(lo, kernel)
    # Neighbours that decoded nothing do not count: only valid ones set hi/lo.
    return rng[v, u] > max_jump_mm


def points_from_maps(proj_x: np.ndarray, proj_y: np.ndarray | None, mask: np.ndarray,
                     camera: CameraModel, projector: ProjectorModel, *,
                     max_gap_mm: float = 1.0, max_error_px: float = 2.0,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every valid pixel of decoded maps.

    Parameters
    ----------
    proj_x, proj_y : (H, W) arrays
        Decoded projector coordinates, projector pixels; ``proj_y`` None for
        columns only.
    mask : (H, W) bool array
        Pixels decoded validly.
    camera : CameraModel
    projector : ProjectorModel
    max_gap_mm, max_error_px : float
        The gate of :func:`triangulate_rays` (columns and rows only).

    Returns
    -------
    pixels : (N, 2) array
        Camera pixels ``(u, v)`` that gave a point.
    points : (N, 3) array
        Camera-frame points, mm.
    """
    v, u = np.nonzero(mask)
    pix = np.stack([u, v], axis=1).astype(np.float64)
    if proj_y is None:
        pts = triangulate_columns(pix, proj_x[v, u], camera, projector)
        keep = np.isfinite(pts).all(axis=1)
    else:
        res = triangulate_rays(pix, np.stack([proj_x[v, u], proj_y[v, u]], axis=1), camera,
                               projector, max_gap_mm=max_gap_mm, max_error_px=max_error_px)
        pts, keep = res.points, res.valid
    return pix[keep], pts[keep]
