"""Laser triangulation: camera rays against calibrated laser planes, into the object frame."""

from __future__ import annotations

import numpy as np

from scanner.processing.geometry import (
    CameraModel,
    Plane,
    RigidTransform,
    intersect_rays_plane,
    rotation_z,
)

__all__ = ["camera_to_object", "sample_bilinear", "triangulate_laser"]


def triangulate_laser(pixels: np.ndarray, camera: CameraModel, plane: Plane) -> np.ndarray:
    """Intersect the undistorted camera rays through ``pixels`` with a laser plane.

    Parameters
    ----------
    pixels : (N, 2) array
        Stripe centres ``(u, v)`` in pixels, as captured (distorted).
    camera : CameraModel
        Intrinsics and distortion.
    plane : Plane
        The laser plane in the camera frame, millimetres.

    Returns
    -------
    (N, 3) array
        Points in the camera frame, millimetres; NaN rows where a ray is
        parallel to the plane or meets it behind the camera.
    """
    rays = camera.pixel_to_ray(pixels)
    return intersect_rays_plane(np.zeros(3), rays, plane)


def camera_to_object(
    points_cam: np.ndarray, table_to_camera: RigidTransform, angle_deg: float
) -> np.ndarray:
    """Camera-frame points into the object frame (turntable frame at table angle 0).

    Parameters
    ----------
    points_cam : (N, 3) array
        Millimetres, camera frame.
    table_to_camera : RigidTransform
        Pose of the turntable frame in the camera frame.
    angle_deg : float
        Table angle at which the points were seen, degrees.

    Returns
    -------
    (N, 3) array
        Millimetres, in the object's own frame, so every view lands on the same object.
    """
    table = table_to_camera.inverse().apply(points_cam)
    return table @ rotation_z(-angle_deg).T


def sample_bilinear(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear samples of an image at subpixel positions.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    pixels : (N, 2) array
        ``(u, v)`` in pixels; clamped to the image.

    Returns
    -------
    (N,) or (N, C) float32 array
    """
    h, w = image.shape[:2]
    u = np.clip(np.asarray(pixels[:, 0], np.float64), 0, w - 1.000001)
    v = np.clip(np.asarray(pixels[:, 1], np.float64), 0, h - 1.000001)
    u0 = np.floor(u).astype(np.intp)
    v0 = np.floor(v).astype(np.intp)
    fu = (u - u0).astype(np.float32)
    fv = (v - v0).astype(np.float32)
    img = image.astype(np.float32, copy=False)
    if img.ndim == 3:
        fu, fv = fu[:, None], fv[:, None]
    top = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    bottom = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv
