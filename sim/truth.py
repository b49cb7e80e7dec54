"""Accuracy of a scan against what the simulator knows exactly.

* Error: distance of every scan point from the true mesh (Open3D's exact
  point-to-triangle distance).
* Coverage: sample the true surface; a sample is *scannable* by a laser if,
  at the table angle where the laser plane passes through it, it faces both
  the camera and the laser, neither line of sight is blocked, and it projects
  into the image.  Coverage is the fraction of scannable samples that have a
  scan point within a radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from scanner.models.cloud import PointCloud, estimate_normals
from scanner.processing.geometry import rotation_z
from sim.objects import SimObject
from sim.render import Renderer
from sim.rig import Rig

__all__ = [
    "Accuracy",
    "evaluate",
    "outer_surface_samples",
    "scannable_samples",
    "stripe_coverage",
    "stripe_truth",
    "surface_distances",
]


@dataclass(frozen=True)
class Accuracy:
    """Figures of one scan against ground truth (millimetres)."""

    points: int
    rms_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    coverage: float
    coverage_radius_mm: float
    scannable_samples: int

    def summary(self) -> str:
        """One line of the figures."""
        return (
            f"{self.points} points: RMS {self.rms_mm:.4f} mm, median {self.median_mm:.4f} mm, "
            f"p95 {self.p95_mm:.4f} mm, max {self.max_mm:.3f} mm; coverage "
            f"{100 * self.coverage:.1f} % of {self.scannable_samples} scannable samples "
            f"within {self.coverage_radius_mm} mm"
        )


def _scene(obj: SimObject) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(obj.tensor_mesh())
    return scene


def surface_distances(obj: SimObject, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) in mm from each point (N, 3) to the true object surface."""
    if len(points) == 0:
        return np.zeros(0)
    scene = _scene(obj)
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32)), nthreads=0)
    return d.numpy().astype(np.float64)


def outer_surface_samples(obj: SimObject, count: int, rng: np.random.Generator
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Points spread by area over the object's outer surface only.

    A mesh made of closed parts that overlap (the ``block``: a box, a cylinder
    and a sphere) has faces inside other parts, which no scanner can see and
    no reconstruction should have; a sample is kept when a point 0.05 mm out
    along its normal is outside the solid (an even number of surface
    crossings, Open3D's occupancy).  For a single closed part this keeps all.

    Returns
    -------
    points : (M, 3) array
        Millimetres, ``M <= count`` (about ``count`` unless most of the surface is inside).
    normals : (M, 3) array
        Unit outward normals.
    """
    pts, normals = obj.sample_surface(2 * count, rng)
    probe = o3d.core.Tensor((pts + 0.05 * normals).astype(np.float32))
    outside = _scene(obj).compute_occupancy(probe).numpy() < 0.5
    return pts[outside][:count], normals[outside][:count]


def _unblocked(scene, start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """True where the segment start->target (object frame) meets no surface."""
    vec = target - start
    length = np.linalg.norm(vec, axis=1)
    rays = np.concatenate([start, vec / length[:, None]], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)["t_hit"].numpy()
    return ~(t < length - 0.05)


def scannable_samples(
    rig: Rig,
    obj: SimObject,
    lasers: tuple[str, ...] = ("left", "right"),
    *,
    count: int = 20000,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Surface samples (object frame, mm) that at least one chosen laser can scan.

    Parameters
    ----------
    rig : Rig
        Camera, lasers.
    obj : SimObject
        The true object.
    lasers : tuple of str
        Names of the lasers used.
    count : int
        Surface samples drawn before the visibility test.
    rng : numpy Generator or None
        Source of the samples.

    Returns
    -------
    (K, 3) array
    """
    rng = np.random.default_rng(0) if rng is None else rng
    pts, nrm = obj.sample_surface(count, rng)
    # The table itself is not part of the object; its bottom face is never seen.
    keep = pts[:, 2] > 0.6
    pts, nrm = pts[keep], nrm[keep]
    scene = _scene(obj)
    cam = rig.camera_center
    ok = np.zeros(len(pts), bool)
    for name in lasers:
        las = rig.laser(name)
        n, d = las.plane.normal, las.plane.distance
        # Angles theta with n . Rz(theta) p = d: A cos + B sin = C.
        a = n[0] * pts[:, 0] + n[1] * pts[:, 1]
        b = n[1] * pts[:, 0] - n[0] * pts[:, 1]
        c = d - n[2] * pts[:, 2]
        r = np.hypot(a, b)
        reach = np.abs(c) <= r
        phi = np.arctan2(b, a)
        base = np.arccos(np.clip(c / np.maximum(r, 1e-12), -1.0, 1.0))
        for sign in (1.0, -1.0):
            theta = phi + sign * base
            idx = np.flatnonzero(reach & ~ok)
            if idx.size == 0:
                continue
            th = theta[idx]
            cos, sin = np.cos(th), np.sin(th)
            # Camera and laser positions seen from the object at that angle (object frame).
            cam_o = np.stack([cos * cam[0] + sin * cam[1], -sin * cam[0] + cos * cam[1],
                              np.full_like(th, cam[2])], axis=1)
            o = las.origin
            las_o = np.stack([cos * o[0] + sin * o[1], -sin * o[0] + cos * o[1],
                              np.full_like(th, o[2])], axis=1)
            p, q = pts[idx], nrm[idx]
            facing = (np.einsum("ij,ij->i", q, cam_o - p) > 0) & (
                np.einsum("ij,ij->i", q, las_o - p) > 0)
            lift = p + q * 0.02
            vis = facing.copy()
            if vis.any():
                sub = np.flatnonzero(vis)
                vis[sub] &= _unblocked(scene, lift[sub], cam_o[sub])
                vis[sub] &= _unblocked(scene, lift[sub], las_o[sub])
            if vis.any():
                sub = np.flatnonzero(vis)
                # Where the sample is at that angle (turntable frame), projected into the image.
                c_, s_ = np.cos(th[sub]), np.sin(th[sub])
                ps = p[sub]
                w = np.stack([c_ * ps[:, 0] - s_ * ps[:, 1], s_ * ps[:, 0] + c_ * ps[:, 1],
                              ps[:, 2]], axis=1)
                uv = rig.camera.project(rig.table_to_camera.apply(w))
                inside = ((uv[:, 0] >= 2) & (uv[:, 0] <= rig.camera.width - 3)
                          & (uv[:, 1] >= 2) & (uv[:, 1] <= rig.camera.height - 3))
                vis[sub] &= inside
            ok[idx[vis]] = True
    return pts[ok]


def evaluate(
    rig: Rig,
    obj: SimObject,
    points: np.ndarray,
    lasers: tuple[str, ...] = ("left", "right"),
    *,
    coverage_radius_mm: float = 0.5,
    samples: int = 20000,
    seed: int = 0,
) -> Accuracy:
    """Error and coverage of scan points (N, 3), object frame, mm.

    Parameters
    ----------
    rig, obj : the ground truth.
    points : (N, 3) array
        The scan.
    lasers : lasers used in the scan.
    coverage_radius_mm : a scannable sample counts as covered with a point this close.
    samples : surface samples for coverage.
    seed : seed of the surface samples.
    """
    err = surface_distances(obj, points)
    scannable = scannable_samples(rig, obj, lasers, count=samples,
                                  rng=np.random.default_rng(seed))
    if len(points) and len(scannable):
        dist, _ = cKDTree(points).query(scannable, k=1, distance_upper_bound=coverage_radius_mm)
        coverage = float(np.mean(np.isfinite(dist)))
    else:
        coverage = 0.0
    if len(err) == 0:
        err = np.array([np.inf])
    return Accuracy(
        points=len(points),
        rms_mm=float(np.sqrt(np.mean(err ** 2))),
        median_mm=float(np.median(err)),
        p95_mm=float(np.percentile(err, 95)),
        max_mm=float(np.max(err)),
        coverage=coverage,
        coverage_radius_mm=coverage_radius_mm,
        scannable_samples=len(scannable),
    )


def stripe_truth(renderer: Renderer, angle_deg: float, laser: str, *,
                 tolerance_mm: float = 0.05) -> np.ndarray:
    """True stripe points of one laser at one angle: object points (K, 3), object frame, mm.

    These are surface points at pixel centres that the camera sees, that the
    laser lights (shadow test included) and that lie within ``tolerance_mm`` of
    the laser plane: what a perfect scanner reports at that step.
    """
    index = [las.name for las in renderer.rig.lasers].index(laser)
    geom = renderer.geometry(angle_deg)
    sel, _ = renderer.laser_irradiance(geom, index)
    las = renderer.rig.lasers[index]
    pts = geom.points[sel].astype(np.float64)
    near = np.abs(las.plane.signed_distance(pts)) < tolerance_mm
    # World (table at angle) to object frame: Rz(-angle) p.
    obj = pts[near] @ rotation_z(-angle_deg).T
    return obj[obj[:, 2] > 0.6]


def stripe_coverage(truth: np.ndarray, points: np.ndarray, radius_mm: float = 0.5) -> float:
    """Fraction of true stripe points (K, 3) with a scan point (N, 3) within ``radius_mm``."""
    if len(truth) == 0:
        return 1.0
    if len(points) == 0:
        return 0.0
    dist, _ = cKDTree(points).query(truth, k=1, distance_upper_bound=radius_mm)
    return float(np.mean(np.isfinite(dist)))


def laser_agreement(
    cloud: PointCloud, first: int = 0, second: int = 1, *, max_gap_mm: float = 1.0
) -> tuple[float, float]:
    """How well two lasers' points of one scan agree where they overlap.

    For each point of laser ``first``, the nearest point of laser ``second``
    within ``max_gap_mm`` is found, and their separation is measured along that
    point's surface normal (estimated from laser ``second``'s points alone), so
    the stripe spacing along the surface does not count as disagreement.

    Parameters
    ----------
    cloud : PointCloud
        A scan with both lasers' points (``cloud.laser`` holds firmware outputs).
    first, second : int
        Firmware laser outputs to compare.
    max_gap_mm : float
        Points farther than this from the other cloud are outside the overlap.

    Returns
    -------
    rms_mm : float
        RMS normal separation over the overlap, mm (NaN without overlap).
    overlap : float
        Fraction of ``first``'s points in the overlap.
    """
    a = cloud.select(cloud.laser == first)
    b = estimate_normals(cloud.select(cloud.laser == second), radius_mm=2.5, max_nn=40)
    if len(a) == 0 or len(b) == 0:
        return float("nan"), 0.0
    dist, idx = cKDTree(b.points).query(a.points, k=1, distance_upper_bound=max_gap_mm)
    ok = np.isfinite(dist)
    if not ok.any():
        return float("nan"), 0.0
    sep = np.einsum("ij,ij->i", a.points[ok] - b.points[idx[ok]], b.normals[idx[ok]])
    return float(np.sqrt(np.mean(sep ** 2))), float(ok.mean())
