"""Registration of scans of one object taken in different poses.

An object scanned once standing and once on its side gives two clouds in two
turntable frames.  :func:`register` finds the rigid transform that carries one
onto the other: a global search that needs no initial guess (FPFH features
matched with RANSAC, Open3D's pipelines) and then point-to-plane ICP.  It
returns a failure that says why, instead of a transform, when the clouds are
too small or do not match well enough.  :func:`merge_poses` registers several
scans onto the first and joins them.

Units are millimetres; transforms are 4 x 4 homogeneous matrices acting on
column vectors, ``p_target = T @ [p_source, 1]``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from scanner.errors import InputError
from scanner.models.cloud import PointCloud, orient_normals, voxel_down
from scanner.models.o3d import open3d, quiet

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["Registration", "merge_poses", "register", "rotation_angle_deg", "transform_cloud"]


@dataclass(frozen=True)
class Registration:
    """The result of :func:`register`, successful or not.

    Attributes
    ----------
    ok : bool
        True when the transform can be trusted (the checks below passed).
    reason : str
        Empty when ``ok``; else one line saying why it failed.
    transform : (4, 4) float64 array
        Maps source coordinates to target coordinates (identity on failure).
    fitness : float
        Fraction of the (thinned) source points with a target point within
        ``max_distance_mm`` after refinement: the overlap.
    inlier_rmse_mm : float
        RMS distance of those source points from the target's tangent plane
        at their nearest target point, mm (point-to-plane, so the two scans'
        different sampling does not count; about the scans' noise when the
        match is right).
    max_distance_mm : float
        Distance within which a pair counts for ``fitness``, mm (one voxel).
    rotation_deg : float
        Angle of the rotation part, degrees (how far the source was turned
        from its initial pose, the identity).
    translation_mm : float
        Length of the translation part, mm.
    global_fitness : float
        Fitness of the chosen global (RANSAC) result, at its coarser distance.
    voxel_mm : float
        Voxel size of the global stage, mm.
    source_points, target_points : int
        Points in the clouds given.
    seconds : float
        Wall time.
    """

    ok: bool
    reason: str
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    fitness: float = 0.0
    inlier_rmse_mm: float = float("nan")
    max_distance_mm: float = float("nan")
    rotation_deg: float = 0.0
    translation_mm: float = 0.0
    global_fitness: float = 0.0
    voxel_mm: float = float("nan")
    source_points: int = 0
    target_points: int = 0
    seconds: float = 0.0

    def summary(self) -> str:
        """One line: the figures, or why it failed."""
        if not self.ok:
            return f"registration failed: {self.reason}"
        return (f"fitness {self.fitness:.3f}, RMSE {self.inlier_rmse_mm:.3f} mm within "
                f"{self.max_distance_mm:.2f} mm; turned {self.rotation_deg:.2f} deg, moved "
                f"{self.translation_mm:.2f} mm ({self.seconds:.1f} s)")


def rotation_angle_deg(transform: np.ndarray) -> float:
    """Angle (degrees) of the rotation part of a (4, 4) or (3, 3) transform."""
    r = np.asarray(transform, dtype=np.float64)[:3, :3]
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def transform_cloud(cloud: PointCloud, transform: np.ndarray) -> PointCloud:
    """Apply a rigid (4, 4) transform to points, normals and viewpoints (a new cloud)."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"transform must be (4, 4), got {t.shape}")
    r, x = t[:3, :3], t[:3, 3]
    return PointCloud(
        points=cloud.points @ r.T + x, colors=cloud.colors.copy(),
        normals=None if cloud.normals is None else cloud.normals @ r.T,
        viewpoints=cloud.viewpoints @ r.T + x if np.any(cloud.viewpoints) else
        cloud.viewpoints.copy(),
        laser=cloud.laser.copy(), step=cloud.step.copy())


def _o3d_cloud(cloud: PointCloud) -> o3d.geometry.PointCloud:
    o3d = open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    return pc


def _prepare(cloud: PointCloud, voxel: float, normals_mm: float) -> PointCloud:
    return orient_normals(voxel_down(cloud, voxel), radius_mm=normals_mm, max_nn=30)


def _match_figures(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                   transform: np.ndarray, distance: float) -> tuple[float, float]:
    """Overlap fraction within ``distance`` and RMS point-to-plane distance of those pairs."""
    from scipy.spatial import cKDTree

    p = np.asarray(source.points) @ transform[:3, :3].T + transform[:3, 3]
    q = np.asarray(target.points)
    n = np.asarray(target.normals)
    d, j = cKDTree(q).query(p, distance_upper_bound=distance)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, float("nan")
    plane = np.einsum("ij,ij->i", p[ok] - q[j[ok]], n[j[ok]])
    return float(ok.mean()), float(np.sqrt(np.mean(plane ** 2)))


def register(
    source: PointCloud,
    target: PointCloud,
    *,
    voxel_mm: float | None = None,
    seed: int = 0,
    min_fitness: float = 0.4,
    max_rmse_mm: float | None = None,
    min_points: int = 50,
    ransac_iterations: int = 100_000,
    tries: int = 4,
) -> Registration:
    """Find the rigid transform carrying ``source`` onto ``target``.

    1. Both clouds are thinned to one point per ``voxel_mm`` cube, given
       outward normals (:func:`scanner.models.cloud.orient_normals`) and FPFH
       features (radius 5 voxels).
    2. Global registration: RANSAC over mutual feature matches (3 points a
       sample, edge-length and distance checks, 1.5 voxel inlier distance),
       ``tries`` times with seeds derived from ``seed`` (set through
       ``open3d.utility.random.seed``); each result is refined and the one
       with the best final fitness kept, since a single run can stop at a
       plausible wrong pose (e.g. a block's flat faces matched unturned).
    3. Refinement: point-to-plane ICP on clouds thinned to ``voxel_mm / 8``,
       with correspondence distances of 1.5 and then 0.5 ``voxel_mm`` and a
       Tukey robust loss (half that distance), so points outside the overlap
       (each pose sees parts the other does not) do not pull the result.
    4. Checks: the fitness (fraction of the source points with a target
       point within one ``voxel_mm``) and the RMS distance of those points
       from the target's tangent planes.  A wrong match between different
       shapes typically leaves a fitness well under 0.5 or an RMS distance
       near half the voxel; a right one, noise-sized distances.

    Parameters
    ----------
    source, target : PointCloud
        Points (N, 3) mm in their own frames; normals are re-estimated.
    voxel_mm : float or None
        Size of the global stage's voxels, mm.  Default: the target's
        bounding-box diagonal / 50, at least 0.5 mm.
    seed : int
        Seed of RANSAC's sampling.
    min_fitness : float
        Least final fitness (overlap fraction) accepted.
    max_rmse_mm : float or None
        Largest accepted RMS point-to-plane distance of the matched points,
        mm; default a quarter of ``voxel_mm`` (the scan's noise must be well
        below the voxel).
    min_points : int
        Fewest points each cloud must have, after the global stage's thinning
        too.
    ransac_iterations : int
        Most RANSAC iterations per run.
    tries : int
        Independent RANSAC runs (at least 1).

    Returns
    -------
    Registration
        ``ok`` False, with a ``reason``, when a cloud has too few points, the
        global stage finds no consistent match, the final fitness is below
        ``min_fitness`` or the matched points lie too far from the target's
        surface.
    """
    t0 = time.perf_counter()
    ns, nt = len(source), len(target)
    base = {"source_points": ns, "target_points": nt}

    def fail(reason: str, **kw) -> Registration:
        return Registration(False, reason, seconds=time.perf_counter() - t0, **base, **kw)

    for name, n in (("source", ns), ("target", nt)):
        if n < min_points:
            return fail(f"too few points: the {name} cloud has {n} (need {min_points})")
    if voxel_mm is None:
        diag = float(np.linalg.norm(target.points.max(axis=0) - target.points.min(axis=0)))
        voxel_mm = max(diag / 50.0, 0.5)
    if not voxel_mm > 0 or tries < 1:
        raise ValueError(f"need voxel_mm > 0 and tries >= 1, got {voxel_mm}, {tries}")
    voxel = float(voxel_mm)
    o3d = open3d()
    reg = o3d.pipelines.registration

    src, tgt = _prepare(source, voxel, 2.0 * voxel), _prepare(target, voxel, 2.0 * voxel)
    for name, c in (("source", src), ("target", tgt)):
        if len(c) < min_points:
            return fail(f"too few points: the {name} cloud has {len(c)} voxels of {voxel:.2g} mm "
                        f"(need {min_points}; use a smaller voxel)", voxel_mm=voxel)
    ps, pt = _o3d_cloud(src), _o3d_cloud(tgt)
    feature = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    with quiet():
        fs = reg.compute_fpfh_feature(ps, feature)
        ft = reg.compute_fpfh_feature(pt, feature)
    # Several independent RANSAC runs: one can settle on a plausible wrong pose (flat faces of
    # a block matched without the turn); the best after refinement wins.
    candidates = []
    for run_seed in np.random.SeedSequence(seed).generate_state(tries):
        with quiet():
            o3d.utility.random.seed(int(run_seed) & 0x7FFFFFFF)
            coarse = reg.registration_ransac_based_on_feature_matching(
                ps, pt, fs, ft, True, 1.5 * voxel,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                reg.RANSACConvergenceCriteria(int(ransac_iterations), 0.9999))
        if coarse.fitness > 0 and len(coarse.correspondence_set) >= 3:
            candidates.append(coarse)
    if not candidates:
        return fail("the global search found no consistent match between the clouds' features",
                    voxel_mm=voxel)

    # Refine on denser clouds; the final distance (half a voxel) still bridges the spacing of
    # two different samplings of the surface plus their noise.
    fine = voxel / 8.0
    # Normals over a whole voxel: smaller neighbourhoods hold a single stripe and are noisy.
    ps = _o3d_cloud(_prepare(source, fine, voxel))
    pt = _o3d_cloud(_prepare(target, fine, voxel))
    best = None
    for coarse in candidates:
        transform = np.asarray(coarse.transformation, dtype=np.float64).copy()
        with quiet():
            for dist in (1.5 * voxel, 0.5 * voxel):
                result = reg.registration_icp(
                    ps, pt, dist, transform,
                    reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=0.5 * dist)),
                    reg.ICPConvergenceCriteria(relative_fitness=1e-8, relative_rmse=1e-8,
                                               max_iteration=100))
                transform = np.asarray(result.transformation, dtype=np.float64).copy()
        fitness, rmse = _match_figures(ps, pt, transform, voxel)
        if best is None or (fitness, -rmse) > (best[0], -best[1]):
            best = (fitness, rmse, transform, float(coarse.fitness))
    fitness, rmse, transform, global_fitness = best
    figures = {
        "transform": transform, "fitness": fitness,
        "inlier_rmse_mm": rmse, "max_distance_mm": voxel,
        "rotation_deg": rotation_angle_deg(transform),
        "translation_mm": float(np.linalg.norm(transform[:3, 3])),
        "global_fitness": global_fitness, "voxel_mm": voxel,
    }
    rest = {k: v for k, v in figures.items() if k != "transform"}
    if fitness < min_fitness:
        return fail(f"low fitness {fitness:.2f} (need {min_fitness:.2f}): the clouds overlap too "
                    "little or are not of the same object", **rest)
    limit = max_rmse_mm if max_rmse_mm is not None else 0.25 * voxel
    if not rmse <= limit:
        return fail(f"matched points lie {rmse:.2f} mm RMS off the target surface (limit "
                    f"{limit:.2f} mm): the shapes do not fit", **rest)
    return Registration(True, "", seconds=time.perf_counter() - t0, **base, **figures)


def merge_poses(
    clouds: Sequence[PointCloud],
    *,
    strict: bool = True,
    **options: Any,
) -> tuple[PointCloud, list[Registration]]:
    """Register every cloud onto the first and join them, in the first cloud's frame.

    Parameters
    ----------
    clouds : sequence of PointCloud
        At least one; the first is the reference.
    strict : bool
        Raise when a registration fails; with False, a cloud that fails is
        left out of the merge (its failed Registration is still returned).
    **options
        Passed to :func:`register` (``voxel_mm``, ``seed``, ``min_fitness``, ...).

    Returns
    -------
    merged : PointCloud
        All (registered) points, transformed with their normals and
        viewpoints; normals are kept only if every cloud has them.
    registrations : list of Registration
        One per cloud after the first, in order.

    Raises
    ------
    InputError
        With no clouds, or (``strict``) ``cloud <i>: registration failed:
        <reason>`` for the first one that fails (``i`` counts from 0).
    """
    clouds = list(clouds)
    if not clouds:
        raise InputError("nothing to merge: no clouds given")
    out = [clouds[0]]
    regs: list[Registration] = []
    for i, cloud in enumerate(clouds[1:], start=1):
        r = register(cloud, clouds[0], **options)
        regs.append(r)
        if r.ok:
            out.append(transform_cloud(cloud, r.transform))
        elif strict:
            raise InputError(f"cloud {i}: registration failed: {r.reason}")
    return PointCloud.concatenate(out), regs
