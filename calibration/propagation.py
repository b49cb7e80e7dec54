"""The camera's uncertainty carried into the turntable axis and the laser planes.

The axis and plane fits hold the camera fixed, so the σ each reports from its
own residuals (:mod:`calibration.turntable`, :mod:`calibration.laser_plane`)
leaves out the error of the intrinsics, which on a good set-up dominates: an
error of 0.07 px in the principal point turns every ray, and so the axis and
the planes, by 0.003°.  Here the intrinsics are moved one standard deviation
along each principal axis of their covariance, the axis and planes refitted,
and the changes summed (first-order propagation, ``G Σ Gᵀ``), then added to
the fits' own variances.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from calibration.laser_plane import PlaneFit, refine_plane
from calibration.turntable import TurntableFit
from calibration.uncertainty import tangent_angle_std_deg
from scanner.processing.geometry import CameraModel, Plane

__all__ = ["fit_std_quality", "perturbed_camera"]

Refit = Callable[[CameraModel], tuple[TurntableFit, Mapping[str, np.ndarray]]]
"""Refits the axis under another camera and gives each laser's stripe points on the board
under it: ``refit(camera) -> (fit, {name: (N, 3) points, mm})``."""


def perturbed_camera(camera: CameraModel, delta: np.ndarray) -> CameraModel:
    """``camera`` with ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` moved by ``delta`` (9,)."""
    d = np.asarray(delta, np.float64)
    m = camera.matrix.copy()
    m[0, 0] += d[0]
    m[1, 1] += d[1]
    m[0, 2] += d[2]
    m[1, 2] += d[3]
    return CameraModel(m, camera.distortion + d[4:9], camera.size)


def _vector(fit: TurntableFit, planes: Mapping[str, Plane], like: Mapping[str, Plane],
            ) -> np.ndarray:
    parts = [fit.axis_direction, fit.axis_point]
    for name, ref in like.items():
        p = planes[name]
        sign = 1.0 if p.normal @ ref.normal >= 0 else -1.0  # the same sign as the reference
        parts += [sign * p.normal, [sign * p.distance]]
    return np.concatenate(parts)


def fit_std_quality(fit: TurntableFit, planes: Mapping[str, PlaneFit], *,
                    camera: CameraModel | None = None,
                    camera_covariance: np.ndarray | None = None,
                    refit: Refit | None = None) -> dict[str, float]:
    """Standard deviations of the axis and the planes, with the camera's share.

    Parameters
    ----------
    fit : TurntableFit
        The axis fit (its own σ: corner noise given the camera).
    planes : mapping of str to PlaneFit
        The plane fits, per laser name (their own σ: stripe scatter given the poses).
    camera : CameraModel or None
        The camera the fits used.
    camera_covariance : (9, 9) array or None
        Covariance of ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)``
        (:attr:`calibration.intrinsics.IntrinsicsResult.covariance`); None when
        the camera is taken as exact (it came from an earlier calibration).
    refit : callable or None
        ``refit(camera) -> (TurntableFit, {name: (N, 3) stripe points, mm})``
        under another camera; needed with ``camera_covariance``.  Each plane
        is refitted by least squares to the points near its fit (no RANSAC).

    Returns
    -------
    dict of str to float
        ``std_axis_direction_deg`` (RMS angle), ``std_axis_point_mm`` (RMS
        across the axis) and per laser ``std_laser_NAME_normal_deg``,
        ``std_laser_NAME_distance_mm``; inf where the camera is undetermined.
    """
    var_dir = np.radians(fit.std_axis_direction_deg) ** 2
    var_point = fit.std_axis_point_mm ** 2
    var_plane = {n: (np.radians(pf.std_normal_deg) ** 2, pf.std_distance_mm ** 2)
                 for n, pf in planes.items()}
    if camera_covariance is not None and camera is not None and refit is not None:
        cov = np.asarray(camera_covariance, np.float64)
        like = {n: pf.plane for n, pf in planes.items() if pf.plane is not None}
        if not np.all(np.isfinite(cov)):
            var_dir = var_point = np.inf
            var_plane = {n: (np.inf, np.inf) for n in var_plane}
        else:
            band = {n: float(np.abs(planes[n].residuals_mm[planes[n].inliers]).max())
                    for n in like}

            def refitted(cam: CameraModel) -> np.ndarray | None:
                new_fit, points = refit(cam)
                new_planes = {n: refine_plane(points[n], like[n], band[n]) for n in like}
                if any(p is None for p in new_planes.values()):  # no plane under that camera
                    return None
                return _vector(new_fit, new_planes, like)

            # The base refitted the same way, so that only the camera's move differs.
            base = refitted(camera)
            w, v = np.linalg.eigh(0.5 * (cov + cov.T))
            carried = np.zeros((6 + 4 * len(like),) * 2)
            for k in np.flatnonzero(w > 1e-12 * max(w.max(), 1e-300)):
                # One σ along a principal axis: its change is one column of G Σ^(1/2).
                moved = refitted(perturbed_camera(camera, np.sqrt(w[k]) * v[:, k]))
                if base is None or moved is None:
                    carried[:] = np.inf
                    break
                carried += np.outer(moved - base, moved - base)
            z = fit.axis_direction
            across = np.eye(3) - np.outer(z, z)
            if not np.all(np.isfinite(carried)):
                var_dir = var_point = np.inf
                var_plane = {n: (np.inf, np.inf) for n in var_plane}
            else:
                var_dir += np.trace(across @ carried[:3, :3] @ across)
                var_point += np.trace(across @ carried[3:6, 3:6] @ across)
                for i, name in enumerate(like):
                    at = 6 + 4 * i
                    nv, dv = var_plane[name]
                    var_plane[name] = (nv + np.trace(carried[at:at + 3, at:at + 3]),
                                       dv + carried[at + 3, at + 3])
    out = {"std_axis_direction_deg": tangent_angle_std_deg(np.atleast_2d(var_dir)),
           "std_axis_point_mm": float(np.sqrt(var_point))}
    for name, (nv, dv) in var_plane.items():
        out[f"std_laser_{name}_normal_deg"] = tangent_angle_std_deg(np.atleast_2d(nv))
        out[f"std_laser_{name}_distance_mm"] = float(np.sqrt(dv))
    return out
