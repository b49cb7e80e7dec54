"""Laser planes from stripes on a board of known pose.

At each table angle the board's pose is known (from the turntable model), so
every stripe pixel that falls on the printed pattern is a 3-D point: its
undistorted camera ray meets the board plane there.  The points of all angles
lie on the laser plane; a RANSAC fit finds it among stray points (stripe on the
board's edge, a reflection), then least squares on the inliers refines it.

The fit reports its own uncertainty: the covariance of the total-least-squares
plane (two tilts and the offset at the inliers' centroid, from the Jacobian of
the point-to-plane residuals; :func:`calibration.uncertainty.parameter_covariance`)
gives the normal's RMS angle (degrees) and the distance's σ (mm).  It treats
the points as independent and their board poses as exact, so it is a lower
bound: stripe points of one view share that view's pose error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.uncertainty import parameter_covariance, tangent_angle_std_deg
from scanner.processing.geometry import CameraModel, Plane, RigidTransform, intersect_rays_plane

__all__ = ["PlaneFit", "board_points", "fit_plane", "plane_std", "refine_plane",
           "uniform_background"]


@dataclass(frozen=True)
class PlaneFit:
    """Result of a robust plane fit.

    Attributes
    ----------
    plane : Plane or None
        The fitted plane (None when the fit failed; see ``reason``).
    rms_mm : float
        RMS distance of the inliers from the plane, mm (NaN on failure).
    residuals_mm : (N,) array
        Signed distance of every point from the plane, mm.
    inliers : (N,) bool array
        Points used in the final least-squares fit.
    reason : str
        Why the fit failed; empty when it succeeded.
    std_normal_deg : float
        RMS angle between the fitted and the true normal that the points'
        scatter explains, degrees (NaN on failure).
    std_distance_mm : float
        σ of the plane's distance from the camera centre
        (``normal . p = distance``), mm (NaN on failure).
    """

    plane: Plane | None
    rms_mm: float
    residuals_mm: np.ndarray
    inliers: np.ndarray
    reason: str = ""
    std_normal_deg: float = float("nan")
    std_distance_mm: float = float("nan")

    @property
    def ok(self) -> bool:
        """True when a plane was found."""
        return self.plane is not None

    @property
    def outlier_fraction(self) -> float:
        """Fraction of points left out of the final fit."""
        return float(1.0 - self.inliers.mean()) if self.inliers.size else float("nan")


def _failure(points: np.ndarray, reason: str) -> PlaneFit:
    n = len(points)
    return PlaneFit(None, float("nan"), np.full(n, np.nan), np.zeros(n, bool), reason)


def _least_squares_plane(points: np.ndarray) -> tuple[Plane, np.ndarray]:
    centre = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - centre, full_matrices=False)
    return Plane.from_point_normal(centre, vt[2]), s


def fit_plane(
    points: np.ndarray,
    *,
    threshold_mm: float = 0.5,
    iterations: int = 400,
    min_points: int = 30,
    min_extent_mm: float = 10.0,
    rng: np.random.Generator | None = None,
) -> PlaneFit:
    """Fit a plane robustly: RANSAC on point triples, then least squares on the inliers.

    Parameters
    ----------
    points : (N, 3) array
        Points, mm.
    threshold_mm : float
        RANSAC inlier distance, mm.
    iterations : int
        RANSAC samples.
    min_points : int
        Fewer points than this is a failure.
    min_extent_mm : float
        The inliers must spread at least this far in two directions (points
        along one line do not fix a plane).
    rng : numpy.random.Generator or None
        Source of the RANSAC samples (seeded default).

    Returns
    -------
    PlaneFit
        With ``reason`` set when the points do not determine a plane.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p_ok = np.all(np.isfinite(p), axis=1)
    if p_ok.sum() < min_points:
        return _failure(p, f"only {int(p_ok.sum())} points (need {min_points})")
    rng = np.random.default_rng(0) if rng is None else rng
    idx = np.flatnonzero(p_ok)
    best_count, best = -1, None
    triples = rng.integers(0, len(idx), size=(iterations, 3))
    a, b, c = p[idx[triples[:, 0]]], p[idx[triples[:, 1]]], p[idx[triples[:, 2]]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    for k in np.flatnonzero(lengths > 1e-6):
        nrm = normals[k] / lengths[k]
        count = int(np.count_nonzero(np.abs((p[idx] - a[k]) @ nrm) < threshold_mm))
        if count > best_count:
            best_count, best = count, (nrm, a[k])
    if best is None:
        return _failure(p, "all points lie on one line")
    nrm, origin = best
    inliers = p_ok & (np.abs((np.where(p_ok[:, None], p, 0.0) - origin) @ nrm) < threshold_mm)
    plane, s = _least_squares_plane(p[inliers])
    # Re-select with the refined plane and a threshold from its own scatter, twice.
    for _ in range(2):
        d = np.where(p_ok, plane.signed_distance(np.where(p_ok[:, None], p, 0.0)), np.inf)
        scale = 1.4826 * np.median(np.abs(d[inliers]))
        inliers = np.abs(d) < min(threshold_mm, max(4.0 * scale, 0.02))
        if inliers.sum() < min_points:
            return _failure(p, f"only {int(inliers.sum())} points agree on one plane")
        plane, s = _least_squares_plane(p[inliers])
    spread = s[:2] / np.sqrt(inliers.sum())  # RMS extent along the two in-plane axes
    if spread[1] * 2.0 < min_extent_mm / 2.0:
        return _failure(p, f"the points span only {4 * spread[1]:.1f} mm across one direction "
                           "(they lie near a single line)")
    residuals = np.where(p_ok, plane.signed_distance(np.where(p_ok[:, None], p, 0.0)), np.nan)
    rms = float(np.sqrt(np.mean(residuals[inliers] ** 2)))
    std_normal, std_distance = plane_std(p[inliers], plane)
    return PlaneFit(plane, rms, residuals, inliers, "", std_normal, std_distance)


def refine_plane(points: np.ndarray, near: Plane, threshold_mm: float) -> Plane | None:
    """Least-squares plane of the points within ``threshold_mm`` of where ``near`` moved to.

    For refitting a plane whose points moved a little (the same stripe under a
    slightly different camera) without a new RANSAC: the points within 0.5 mm
    (or ``threshold_mm``, if more) of ``near`` give a first plane, then those
    within ``threshold_mm`` of it the result.  Points that moved further than
    that get a full `fit_plane`.

    Parameters
    ----------
    points : (N, 3) array
        Points, mm.
    near : Plane
        The plane they were fitted to before.
    threshold_mm : float
        Inlier distance of the fit before, mm.

    Returns
    -------
    Plane or None
        With its normal on the same side as ``near``'s; None when no plane fits.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    plane: Plane | None = near
    for band in (max(threshold_mm, 0.5), threshold_mm):
        sel = np.abs(plane.signed_distance(p)) <= band
        if sel.sum() < 3:
            fit = fit_plane(p)
            plane = fit.plane
            break
        plane, _ = _least_squares_plane(p[sel])
    if plane is None:
        return None
    return plane if plane.normal @ near.normal >= 0 else Plane(-plane.normal, -plane.distance)


def plane_std(points: np.ndarray, plane: Plane) -> tuple[float, float]:
    """Uncertainty of a least-squares plane from the scatter of its points.

    Parameters
    ----------
    points : (N, 3) array
        The points the plane was fitted to, mm.
    plane : Plane
        The fitted plane (``normal . p = distance``).

    Returns
    -------
    std_normal_deg : float
        RMS angle of the normal's error, degrees.
    std_distance_mm : float
        σ of ``distance``, mm.

    Notes
    -----
    The plane is perturbed as ``n' = n + a e1 + b e2`` about the centroid
    ``c`` (``e1, e2`` in-plane axes), offset by ``o`` along ``n``; the
    residuals ``(p - c) . n' - o`` are linear in ``(a, b, o)``, so their
    covariance is exact to first order.  ``distance = n' . c + o``.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = plane.normal
    c = p.mean(axis=0)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    q = p - c
    jac = np.column_stack([q @ e1, q @ e2, -np.ones(len(p))])
    cov = parameter_covariance(jac, q @ n - (plane.distance - n @ c))
    grad = np.array([c @ e1, c @ e2, 1.0])  # d(distance)/d(a, b, o)
    return tangent_angle_std_deg(cov[:2, :2]), float(np.sqrt(max(grad @ cov @ grad, 0.0)))


def board_points(
    pixels: np.ndarray,
    camera: CameraModel,
    board_to_camera: RigidTransform,
    region_mm: tuple[float, float, float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project stripe pixels onto the board plane; keep those on the pattern.

    Parameters
    ----------
    pixels : (N, 2) array
        Stripe centres, pixels (distorted, as captured).
    camera : CameraModel
    board_to_camera : RigidTransform
        Board pose at this view.
    region_mm : (x0, y0, x1, y1)
        The printed pattern's rectangle in the board frame, mm.

    Returns
    -------
    points : (M, 3) array
        Camera-frame points on the board, mm.
    keep : (N,) bool array
        Which pixels gave them.
    """
    pix = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(pix) == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    rot, t = board_to_camera.rotation, board_to_camera.translation
    normal = rot[:, 2]
    plane = Plane(normal, float(normal @ t))
    hits = intersect_rays_plane(np.zeros(3), camera.pixel_to_ray(pix), plane)
    local = (hits - t) @ rot  # rot.T @ (hit - t) for each row
    x0, y0, x1, y1 = region_mm
    with np.errstate(invalid="ignore"):
        keep = ((local[:, 0] > x0) & (local[:, 0] < x1) & (local[:, 1] > y0)
                & (local[:, 1] < y1))
    return hits[keep], keep


def uniform_background(
    off_gray: np.ndarray, pixels: np.ndarray, half_width_px: int = 6, tolerance: float = 0.2
) -> np.ndarray:
    """Which stripe pixels lie where the surface's brightness is even across the stripe.

    A stripe that crosses an edge between a dark and a light patch has an
    asymmetric profile whose centre is pulled toward the light side; the
    laser-off frame shows where that can happen.

    Parameters
    ----------
    off_gray : (H, W) array
        Laser-off frame, one channel.
    pixels : (N, 2) array
        Stripe centres ``(u, v)``, pixels.
    half_width_px : int
        Half the width of the stripe profile window, pixels.
    tolerance : float
        Largest allowed ``(max - min) / max`` of the background over the window.

    Returns
    -------
    (N,) bool array
    """
    img = np.asarray(off_gray, np.float32)
    h, w = img.shape
    pix = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(pix) == 0:
        return np.zeros(0, bool)
    rows = np.clip(np.rint(pix[:, 1]).astype(int), 0, h - 1)
    cols = np.rint(pix[:, 0]).astype(int)
    offsets = np.arange(-half_width_px, half_width_px + 1)
    cc = cols[:, None] + offsets[None, :]
    inside = (cc.min(axis=1) >= 0) & (cc.max(axis=1) < w)
    window = img[rows[:, None], np.clip(cc, 0, w - 1)]
    hi = window.max(axis=1)
    lo = window.min(axis=1)
    return inside & (hi > 0) & ((hi - lo) <= tolerance * np.maximum(hi, 1e-6))
