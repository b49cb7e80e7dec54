"""Geometry shared by every triangulation mode.

Conventions
-----------
* Camera frame: OpenCV's (x right, y down, z forward), millimetres.
* Pixels: OpenCV's, with pixel centres at integer coordinates ``(u, v)``.
* Lens: OpenCV's pinhole model with distortion ``(k1, k2, p1, p2, k3)``.
* Turntable frame: origin at the centre of the table's top surface, z up along
  the rotation axis, x and y in the table plane, millimetres.  The table angle
  ``theta`` (degrees) turns the table counterclockwise seen from above, so a
  point fixed to the object at ``p`` (its position at angle 0) is at
  ``rotation_z(theta) @ p`` when the table is at ``theta``.
* Rigid transforms map column vectors: ``p_dst = R @ p_src + t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CameraModel",
    "Plane",
    "RigidTransform",
    "distort_normalized",
    "intersect_rays_plane",
    "rotation_z",
    "table_rotation",
    "undistort_normalized",
]


def _as_points(a: np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {np.shape(a)}")
    return arr


def distort_normalized(xy: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Apply lens distortion to ideal normalised image coordinates.

    Parameters
    ----------
    xy : (N, 2) array
        Undistorted normalised coordinates ``(X/Z, Y/Z)``.
    distortion : (5,) array
        ``(k1, k2, p1, p2, k3)``.

    Returns
    -------
    (N, 2) array
        Distorted normalised coordinates.
    """
    xy = _as_points(xy, 2, "xy")
    k1, k2, p1, p2, k3 = np.asarray(distortion, dtype=np.float64)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort_normalized(
    xy_distorted: np.ndarray,
    distortion: np.ndarray,
    *,
    iterations: int = 50,
    tolerance: float = 1e-12,
) -> np.ndarray:
    """Invert :func:`distort_normalized` by Gauss-Newton iteration.

    OpenCV's ``undistortPoints`` runs a fixed 5 fixed-point iterations, which
    leaves errors of a tenth of a pixel near the corners of a strongly
    distorted lens; this solves to ``tolerance`` instead.

    Parameters
    ----------
    xy_distorted : (N, 2) array
        Distorted normalised coordinates.
    distortion : (5,) array
        ``(k1, k2, p1, p2, k3)``.
    iterations : int
        Upper bound on Newton steps.
    tolerance : float
        Stop when every residual is below this (normalised units).

    Returns
    -------
    (N, 2) array
        Undistorted normalised coordinates.
    """
    target = _as_points(xy_distorted, 2, "xy_distorted")
    d = np.asarray(distortion, dtype=np.float64)
    if d.shape != (5,):
        raise ValueError(f"distortion must have 5 coefficients, got shape {d.shape}")
    if not np.any(d):
        return target.copy()
    k1, k2, p1, p2, k3 = d
    xy = target.copy()
    for _ in range(iterations):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d(radial)/d(r2)
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[:, 0]
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[:, 1]
        if max(np.abs(fx).max(initial=0.0), np.abs(fy).max(initial=0.0)) < tolerance:
            break
        # Jacobian of the distortion map.
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j21
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        xy[:, 0] -= (j22 * fx - j12 * fy) / det
        xy[:, 1] -= (-j21 * fx + j11 * fy) / det
    return xy


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: OpenCV pinhole model with distortion.

    Parameters
    ----------
    matrix : (3, 3) array
        Intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels.
    distortion : (5,) array
        ``(k1, k2, p1, p2, k3)``.
    size : (int, int)
        Image ``(width, height)`` in pixels.
    """

    matrix: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int]

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, dtype=np.float64)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if m.shape != (3, 3):
            raise ValueError(f"camera matrix must be 3x3, got shape {m.shape}")
        if d.shape != (5,):
            raise ValueError(f"distortion must have 5 coefficients (k1 k2 p1 p2 k3), got {d.size}")
        if m[0, 0] <= 0 or m[1, 1] <= 0:
            raise ValueError("focal lengths must be positive")
        w, h = (int(s) for s in self.size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image size must be positive, got {self.size}")
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "size", (w, h))

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.size[0]

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.size[1]

    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates of pixels.

        Parameters
        ----------
        pixels : (N, 2) array
            ``(u, v)`` in pixels.

        Returns
        -------
        (N, 2) array
            ``(X/Z, Y/Z)`` of the rays through those pixels.
        """
        uv = _as_points(pixels, 2, "pixels")
        fx, fy = self.matrix[0, 0], self.matrix[1, 1]
        cx, cy, skew = self.matrix[0, 2], self.matrix[1, 2], self.matrix[0, 1]
        yd = (uv[:, 1] - cy) / fy
        xd = (uv[:, 0] - cx - skew * yd) / fx
        return undistort_normalized(np.stack([xd, yd], axis=1), self.distortion)

    def pixel_to_ray(self, pixels: np.ndarray) -> np.ndarray:
        """Unit direction, in the camera frame, of the ray through each pixel.

        Parameters
        ----------
        pixels : (N, 2) array
            ``(u, v)`` in pixels (distorted, as captured).

        Returns
        -------
        (N, 3) array
            Unit vectors; the rays start at the camera centre (the origin).
        """
        xy = self.normalize(pixels)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project camera-frame points to (distorted) pixels.

        Parameters
        ----------
        points : (N, 3) array
            Points in the camera frame, millimetres.

        Returns
        -------
        (N, 2) array
            ``(u, v)`` in pixels; NaN for points not in front of the camera.
        """
        p = _as_points(points, 3, "points")
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        xy[~(z > 0)] = np.nan
        xyd = distort_normalized(xy, self.distortion)
        u = self.matrix[0, 0] * xyd[:, 0] + self.matrix[0, 1] * xyd[:, 1] + self.matrix[0, 2]
        v = self.matrix[1, 1] * xyd[:, 1] + self.matrix[1, 2]
        return np.stack([u, v], axis=1)


@dataclass(frozen=True)
class Plane:
    """A plane ``{x : normal . x = distance}``.

    Parameters
    ----------
    normal : (3,) array
        Normal vector; normalised on construction.
    distance : float
        Signed distance of the plane from the origin along ``normal``, millimetres.
    """

    normal: np.ndarray
    distance: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=np.float64).reshape(-1)
        if n.shape != (3,):
            raise ValueError(f"plane normal must have 3 components, got {n.size}")
        norm = float(np.linalg.norm(n))
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError("plane normal must be a finite non-zero vector")
        object.__setattr__(self, "normal", n / norm)
        object.__setattr__(self, "distance", float(self.distance) / norm)

    @classmethod
    def from_point_normal(cls, point: np.ndarray, normal: np.ndarray) -> Plane:
        """The plane through ``point`` (3,) mm with normal ``normal`` (3,)."""
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        return cls(n, float(n @ np.asarray(point, dtype=np.float64)))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distances (N,) in millimetres of points (N, 3) from the plane."""
        return _as_points(points, 3, "points") @ self.normal - self.distance

    def transformed(self, transform: RigidTransform) -> Plane:
        """The same plane expressed in the destination frame of ``transform``."""
        n = transform.rotation @ self.normal
        point = transform.apply(self.normal * self.distance)[0]
        return Plane.from_point_normal(point, n)


def intersect_rays_plane(
    origins: np.ndarray, directions: np.ndarray, plane: Plane, *, min_cos: float = 1e-6
) -> np.ndarray:
    """Intersect rays with a plane.

    Parameters
    ----------
    origins : (N, 3) or (3,) array
        Ray origins, millimetres (one origin broadcasts to every ray).
    directions : (N, 3) array
        Ray directions (need not be unit).
    plane : Plane
        The plane, in the same frame.
    min_cos : float
        Rays more nearly parallel to the plane than this are treated as misses.

    Returns
    -------
    (N, 3) array
        Intersection points; NaN rows where the ray is parallel to the plane or
        the plane lies behind the origin.
    """
    d = _as_points(directions, 3, "directions")
    o = _as_points(origins, 3, "origins")
    if o.shape[0] not in (1, d.shape[0]):
        raise ValueError(f"origins must be (3,) or ({d.shape[0]}, 3), got {np.shape(origins)}")
    denom = d @ plane.normal
    unit = np.linalg.norm(d, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane.distance - o @ plane.normal) / denom
    bad = (np.abs(denom) < min_cos * unit) | ~(s > 0)
    with np.errstate(invalid="ignore"):
        out = o + s[:, None] * d
    out[bad] = np.nan
    return out


def rotation_z(angle_deg: float) -> np.ndarray:
    """Rotation matrix (3, 3) of ``angle_deg`` degrees about +z (counterclockwise from above)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RigidTransform:
    """A rotation and translation mapping ``p_dst = rotation @ p_src + translation``.

    Parameters
    ----------
    rotation : (3, 3) array
        Proper rotation matrix (checked to 1e-6).
    translation : (3,) array
        Millimetres.
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"rotation must be 3x3 and translation 3, got {r.shape}, {t.shape}")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("rotation must be a proper orthonormal matrix")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> RigidTransform:
        """From a (4, 4) homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"homogeneous matrix must be 4x4, got {m.shape}")
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def look_at(cls, eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> RigidTransform:
        """World-to-camera transform of an OpenCV camera at ``eye`` looking at ``target``.

        Parameters
        ----------
        eye, target : (3,) arrays
            Camera centre and a point on the optical axis, world frame, mm.
        up : (3,) array
            World direction that should appear up in the image (image -y).
        """
        eye = np.asarray(eye, dtype=np.float64)
        z = np.asarray(target, dtype=np.float64) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r = np.stack([x, y, z])  # rows: camera axes in world coordinates
        return cls(r, -r @ eye)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (N, 3) or (3,), returning (N, 3)."""
        p = _as_points(points, 3, "points")
        return p @ self.rotation.T + self.translation

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (N, 3) or (3,) without translating them."""
        return _as_points(vectors, 3, "vectors") @ self.rotation.T

    def inverse(self) -> RigidTransform:
        """The transform mapping destination back to source."""
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation)

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        """Composition: ``(a @ b).apply(p) == a.apply(b.apply(p))``."""
        return RigidTransform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )


def table_rotation(angle_deg: float) -> RigidTransform:
    """The transform taking object coordinates (table at 0) to the world at table angle."""
    return RigidTransform(rotation_z(angle_deg), np.zeros(3))
