"""Surfaces from point clouds: laser agreement, cleaning, meshing, mesh files, a preview.

Everything works in the turntable frame of :mod:`scanner.models.cloud` (millimetres,
origin at the centre of the table top, z up).  The functions take and return
plain containers (:class:`~scanner.models.cloud.PointCloud`, :class:`Mesh`) and never
modify their inputs.  Open3D is imported on first use, inside the functions,
because importing it takes seconds; nothing here needs a GPU or a display.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.spatial import cKDTree

from scanner.errors import InputError
from scanner.models.cloud import (
    _FONT,
    _LIGHT_CAM,
    _TEXT_RGB,
    PREVIEW_BACKGROUND_RGB,
    PREVIEW_VIEWS,
    PointCloud,
    _draw_axes,
    _draw_scale_bar,
    _open3d,
    _quiet,
    _view_basis,
    _write_png,
    check_preview_args,
    estimate_normals,
    to_open3d,
)

if TYPE_CHECKING:
    import open3d as o3d

__all__ = [
    "MESH_SUFFIXES",
    "CleanReport",
    "LaserAgreement",
    "LaserPair",
    "Mesh",
    "ball_pivot_mesh",
    "clean",
    "merge_lasers",
    "orient_normals",
    "poisson_mesh",
    "read_mesh",
    "render_mesh_preview",
    "simplify",
    "voxel_down",
    "write_mesh",
]

PathLike = str | os.PathLike[str]

MESH_SUFFIXES: tuple[str, ...] = (".ply", ".stl", ".obj")
"""File types :func:`write_mesh` and :func:`read_mesh` handle."""


# --------------------------------------------------------------------------- lasers


@dataclass(frozen=True)
class LaserPair:
    """How two lasers' surfaces agree where both saw the object.

    Attributes
    ----------
    first, second : int
        Laser indices (``PointCloud.laser`` values), ``first < second``.
    patches : int
        Neighbourhoods examined (centred on points of either laser).
    overlap : float
        Fraction of ``patches`` in which both lasers have enough points,
        spread over an area, to fit a surface: where they overlap.
    rms_mm : float
        RMS separation of the two lasers' local surfaces over the overlap, mm.
    p95_mm : float
        95th percentile of the absolute separation, mm.
    mean_mm : float
        Mean signed separation, mm: how far ``second``'s surface lies outside
        ``first``'s (along the outward normal); a calibration error between
        the laser planes shows here as a bias.
    noise_mm : float
        RMS scatter of single points about the fitted local surfaces, mm (the
        scan's noise, for comparison).
    """

    first: int
    second: int
    patches: int
    overlap: float
    rms_mm: float
    p95_mm: float
    mean_mm: float
    noise_mm: float


@dataclass(frozen=True)
class LaserAgreement:
    """Disagreement between the lasers of one scan, pooled over every pair.

    Attributes
    ----------
    lasers : tuple of int
        Laser indices present in the cloud, ascending.
    points : tuple of int
        Points of each laser, in the order of ``lasers``.
    pairs : tuple of LaserPair
        One entry per pair of lasers.
    rms_mm, p95_mm : float
        RMS and 95th percentile of the absolute separation of the lasers'
        local surfaces, mm, over all pairs' overlaps; NaN without overlap.
    overlap : float
        Fraction of examined neighbourhoods where two lasers overlap (0 with
        fewer than two lasers).
    radius_mm : float
        Neighbourhood radius used, mm.
    note : str
        Empty when the figures are defined, else why they are NaN (one line).
    """

    lasers: tuple[int, ...]
    points: tuple[int, ...]
    pairs: tuple[LaserPair, ...]
    rms_mm: float
    p95_mm: float
    overlap: float
    radius_mm: float
    note: str = ""

    def summary(self) -> str:
        """One line: the figures, or why there are none."""
        if self.note:
            return f"laser agreement: {self.note}"
        mean = ", ".join(f"{p.first}->{p.second} {p.mean_mm:+.3f}" for p in self.pairs)
        return (f"laser agreement over {100 * self.overlap:.0f} % overlap: RMS "
                f"{self.rms_mm:.3f} mm, p95 {self.p95_mm:.3f} mm (mean offset {mean} mm)")


def merge_lasers(
    cloud: PointCloud,
    *,
    radius_mm: float = 2.0,
    min_points: int = 8,
    max_patches: int = 20000,
    seed: int = 0,
) -> tuple[PointCloud, LaserAgreement]:
    """Merge the points of every laser and measure how well the lasers agree.

    Each laser of a turntable scan sees the object along its own stripes, so
    the points of two lasers are never at the same places; the nearest
    neighbour distance between them would mostly measure the stripe spacing
    and the noise.  Instead, around sampled points, the points of both lasers
    within ``radius_mm`` are fitted together with one plane plus an offset
    between the lasers (least squares, in the frame of the neighbourhood's
    principal axes); the offset is the separation of the two lasers' local
    surfaces, with the noise of single points averaged out.  A neighbourhood
    counts only where each laser has ``min_points`` points spread over an area
    (not one stripe): its smaller principal spread must be at least 0.15
    ``radius_mm``.

    Parameters
    ----------
    cloud : PointCloud
        One scan; ``cloud.laser`` says which laser produced each point.
    radius_mm : float
        Neighbourhood radius, mm.  It must be larger than the spacing of one
        laser's stripes (about ``2 pi r / steps`` at radius ``r``) and small
        against the surface's radius of curvature.
    min_points : int
        Fewest points of each laser in a neighbourhood.
    max_patches : int
        Most neighbourhoods examined per pair (chosen at random, reproducibly).
    seed : int
        Seed of that choice.

    Returns
    -------
    merged : PointCloud
        Every point of ``cloud``, the lasers' points in order of laser index
        (within a laser, in their original order).
    agreement : LaserAgreement
        With NaN figures and a ``note`` when the cloud has fewer than two
        lasers or they do not overlap.
    """
    if radius_mm <= 0 or min_points < 3 or max_patches < 1:
        raise ValueError("need radius_mm > 0, min_points >= 3 and max_patches >= 1")
    ids = np.unique(cloud.laser)
    merged = cloud.select(np.argsort(cloud.laser, kind="stable"))
    counts = tuple(int(np.count_nonzero(cloud.laser == i)) for i in ids)
    lasers = tuple(int(i) for i in ids)
    nan = float("nan")
    if len(ids) < 2:
        what = "no points" if len(ids) == 0 else f"only laser {lasers[0]}"
        return merged, LaserAgreement(lasers, counts, (), nan, nan, 0.0, radius_mm,
                                      note=f"{what}: nothing to compare")

    rng = np.random.default_rng(seed)
    outward = _outward_reference(cloud)
    pairs = []
    offsets: list[np.ndarray] = []
    total = valid = 0
    for i, a in enumerate(lasers):
        for b in lasers[i + 1:]:
            pair, delta = _laser_pair(cloud, a, b, radius_mm, min_points, max_patches, rng,
                                      outward)
            pairs.append(pair)
            offsets.append(delta)
            total += pair.patches
            valid += delta.size
    delta = np.concatenate(offsets)
    if delta.size == 0:
        return merged, LaserAgreement(
            lasers, counts, tuple(pairs), nan, nan, 0.0, radius_mm,
            note=f"the lasers' points do not overlap within {radius_mm:g} mm")
    return merged, LaserAgreement(
        lasers, counts, tuple(pairs),
        rms_mm=float(np.sqrt(np.mean(delta ** 2))),
        p95_mm=float(np.percentile(np.abs(delta), 95)),
        overlap=valid / max(total, 1), radius_mm=radius_mm)


def _outward_reference(cloud: PointCloud) -> np.ndarray:
    """Per-point positions that outward normals point toward: viewpoints, else away from centre."""
    if len(cloud) and np.any(cloud.viewpoints):
        return cloud.viewpoints
    centre = cloud.points.mean(axis=0) if len(cloud) else np.zeros(3)
    return cloud.points + (cloud.points - centre)


def _laser_pair(
    cloud: PointCloud, a: int, b: int, radius: float, min_points: int, max_patches: int,
    rng: np.random.Generator, outward: np.ndarray,
) -> tuple[LaserPair, np.ndarray]:
    ia = np.flatnonzero(cloud.laser == a)
    ib = np.flatnonzero(cloud.laser == b)
    both = np.concatenate([ia, ib])
    centres = both if both.size <= max_patches else rng.choice(both, max_patches, replace=False)
    pa, pb = cloud.points[ia], cloud.points[ib]
    q = cloud.points[centres]
    near_a = cKDTree(pa).query_ball_point(q, radius)
    near_b = cKDTree(pb).query_ball_point(q, radius)
    # Cap each laser's share of a neighbourhood: the fit needs tens, not thousands.
    cap = 48
    m = len(centres)
    xa = np.zeros((m, cap, 3))
    xb = np.zeros((m, cap, 3))
    ma = np.zeros((m, cap), bool)
    mb = np.zeros((m, cap), bool)
    enough = np.zeros(m, bool)
    for k in range(m):
        la, lb = near_a[k], near_b[k]
        if len(la) < min_points or len(lb) < min_points:
            continue
        enough[k] = True
        for idx, pts, x, mask in ((la, pa, xa, ma), (lb, pb, xb, mb)):
            if len(idx) > cap:
                idx = rng.choice(idx, cap, replace=False)
            x[k, :len(idx)] = pts[idx]
            mask[k, :len(idx)] = True
    sel = np.flatnonzero(enough)
    delta, noise = _offset_fit(xa[sel], ma[sel], xb[sel], mb[sel], q[sel],
                               outward[centres[sel]] - q[sel], radius)
    ok = np.isfinite(delta)
    delta = delta[ok]
    nan = float("nan")
    pair = LaserPair(
        first=a, second=b, patches=m, overlap=delta.size / max(m, 1),
        rms_mm=float(np.sqrt(np.mean(delta ** 2))) if delta.size else nan,
        p95_mm=float(np.percentile(np.abs(delta), 95)) if delta.size else nan,
        mean_mm=float(np.mean(delta)) if delta.size else nan,
        noise_mm=float(np.sqrt(np.mean(noise[ok] ** 2))) if delta.size else nan)
    return pair, delta


def _offset_fit(
    xa: np.ndarray, ma: np.ndarray, xb: np.ndarray, mb: np.ndarray, centre: np.ndarray,
    toward_out: np.ndarray, radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit ``h = c0 + c1 x + c2 y + delta [point is b's]`` in each neighbourhood.

    ``xa``/``xb`` (M, K, 3) padded points with masks ``ma``/``mb`` (M, K);
    returns ``delta`` (M,) mm (NaN where a laser's points do not span an area)
    and the RMS residual (M,) mm.
    """
    m = xa.shape[0]
    if m == 0:
        return np.zeros(0), np.zeros(0)
    x = np.concatenate([xa, xb], axis=1) - centre[:, None, :]
    w = np.concatenate([ma, mb], axis=1).astype(np.float64)
    isb = np.concatenate([np.zeros_like(ma), mb], axis=1).astype(np.float64)
    n = w.sum(axis=1)
    mean = np.einsum("mk,mkj->mj", w, x) / n[:, None]
    d = (x - mean[:, None, :]) * w[..., None]
    cov = np.einsum("mki,mkj->mij", d, d) / n[:, None, None]
    _, vecs = np.linalg.eigh(cov)  # ascending: the first axis is the normal
    normal = vecs[:, :, 0]
    flip = np.einsum("mj,mj->m", normal, toward_out) < 0
    normal[flip] *= -1.0
    e1, e2 = vecs[:, :, 2], vecs[:, :, 1]
    u = np.einsum("mkj,mj->mk", x, e1) / radius
    v = np.einsum("mkj,mj->mk", x, e2) / radius
    h = np.einsum("mkj,mj->mk", x, normal)

    def spread(mask: np.ndarray) -> np.ndarray:
        # Smaller principal spread of one laser's points in the tangent plane (units of radius).
        wm = mask.astype(np.float64)
        cnt = wm.sum(axis=1)
        mu_u = (wm * u).sum(1) / cnt
        mu_v = (wm * v).sum(1) / cnt
        suu = (wm * (u - mu_u[:, None]) ** 2).sum(1) / cnt
        svv = (wm * (v - mu_v[:, None]) ** 2).sum(1) / cnt
        suv = (wm * (u - mu_u[:, None]) * (v - mu_v[:, None])).sum(1) / cnt
        tr, det = suu + svv, suu * svv - suv ** 2
        small = tr / 2 - np.sqrt(np.maximum(tr ** 2 / 4 - det, 0.0))
        return np.sqrt(np.maximum(small, 0.0))

    k = xa.shape[1]
    ok = (spread(np.concatenate([ma, np.zeros_like(mb)], 1)) >= 0.15) & (
        spread(np.concatenate([np.zeros((m, k), bool), mb], 1)) >= 0.15)
    design = np.stack([w, u * w, v * w, isb], axis=-1)  # (M, 2K, 4), padded rows are zero
    ata = np.einsum("mki,mkj->mij", design, design) + 1e-9 * np.eye(4)
    atb = np.einsum("mki,mk->mi", design, h * w)
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    resid = (h - np.einsum("mki,mi->mk", design, coef)) * w
    rms = np.sqrt((resid ** 2).sum(1) / np.maximum(n - 4, 1))
    delta = np.where(ok, coef[:, 3], np.nan)
    return delta, rms


# --------------------------------------------------------------------------- cleaning


@dataclass(frozen=True)
class CleanReport:
    """What each stage of :func:`clean` removed (point counts).

    Attributes
    ----------
    input : int
        Points in.
    table : int
        Points below the table threshold.
    statistical : int
        Statistical outliers.
    radius : int
        Points with too few neighbours within the radius.
    voxel : int
        Points merged away by voxel downsampling.
    kept : int
        Points out.
    seconds : float
        Wall time.
    """

    input: int
    table: int
    statistical: int
    radius: int
    voxel: int
    kept: int
    seconds: float = 0.0

    def summary(self) -> str:
        """One line of the counts."""
        return (f"{self.input} points in, {self.kept} kept: removed {self.table} table, "
                f"{self.statistical} statistical and {self.radius} radius outliers, "
                f"{self.voxel} merged by voxels")


def clean(
    cloud: PointCloud,
    *,
    table_mm: float | None = 0.5,
    statistical: tuple[int, float] | None = (20, 3.0),
    radius: tuple[float | None, int] | None = (None, 2),
    voxel_mm: float | None = None,
    normals_radius_mm: float | None = None,
) -> tuple[PointCloud, CleanReport]:
    """Remove the table and outliers, optionally thin, and give outward normals.

    Stages, in order (each may be switched off with None):

    1. the turntable's surface: points with ``z < table_mm``;
    2. statistical outliers (Open3D): points whose mean distance to their
       ``nb_neighbors`` nearest neighbours is more than ``std_ratio`` standard
       deviations above the average of that mean;
    3. radius outliers (Open3D): points with fewer than ``min_points`` other
       points within ``radius_mm`` (by default four times the 95th
       percentile of the distance from a point to its nearest neighbour, so
       the test scales with the cloud's own spacing, sparse parts included);
    4. voxel downsampling: one point per cube of ``voxel_mm``, at the mean
       position of the points in it, with their mean colour; ``viewpoints``,
       ``laser`` and ``step`` (which cannot be averaged) are those of the
       point nearest that mean;
    5. normals: estimated with :func:`orient_normals`, outward.

    Parameters
    ----------
    cloud : PointCloud
        Input, turntable frame (mm, z up from the table top); not modified.
    table_mm : float or None
        Height above the table top below which points are the table, mm.
    statistical : (int, float) or None
        ``(nb_neighbors, std_ratio)``.
    radius : (float or None, int) or None
        ``(radius_mm, min_points)``; ``radius_mm`` None: from the spacing, as
        above.
    voxel_mm : float or None
        Voxel edge, mm; None keeps every point.
    normals_radius_mm : float or None
        Neighbourhood for the normals, mm; default ``max(2, 2.5 voxel_mm)``.

    Returns
    -------
    cleaned : PointCloud
        With ``normals`` (N, 3) set.
    report : CleanReport
        Counts removed by each stage.

    Raises
    ------
    ValueError
        For a non-positive radius, voxel or neighbour count.
    """
    t0 = time.perf_counter()
    if statistical is not None and (statistical[0] < 2 or statistical[1] <= 0):
        raise ValueError(f"statistical needs nb_neighbors >= 2 and std_ratio > 0: {statistical}")
    if radius is not None and ((radius[0] is not None and radius[0] <= 0) or radius[1] < 1):
        raise ValueError(f"radius needs radius_mm > 0 and min_points >= 1: {radius}")
    if voxel_mm is not None and voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm}")
    n_in = len(cloud)
    cur = cloud
    if table_mm is not None:
        cur = cur.select(cur.points[:, 2] >= table_mm)
    n_table = n_in - len(cur)

    n_stat = n_rad = 0
    if len(cur) and (statistical is not None or radius is not None):
        o3d = _open3d()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cur.points))
        if statistical is not None and len(cur) > statistical[0]:
            with _quiet():
                _, keep = pc.remove_statistical_outlier(int(statistical[0]), float(statistical[1]))
            keep = np.asarray(keep, dtype=np.int64)
            n_stat = len(cur) - keep.size
            cur = cur.select(np.sort(keep))
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cur.points))
        if radius is not None and len(cur) > 2:
            r_mm = radius[0]
            if r_mm is None:
                # Scale-free: a scan's spacing varies a lot (surfaces seen at a grazing angle
                # are sparse), so judge against nearly the sparsest real points.
                d, _ = cKDTree(cur.points).query(cur.points, k=[2])
                r_mm = 4.0 * float(np.percentile(d[:, 0], 95))
            # Open3D counts the point itself among the neighbours.
            with _quiet():
                _, keep = pc.remove_radius_outlier(int(radius[1]) + 1, float(r_mm))
            keep = np.asarray(keep, dtype=np.int64)
            n_rad = len(cur) - keep.size
            cur = cur.select(np.sort(keep))

    n_before_voxel = len(cur)
    if voxel_mm is not None and len(cur):
        cur = voxel_down(cur, voxel_mm)
    n_voxel = n_before_voxel - len(cur)

    if normals_radius_mm is None:
        normals_radius_mm = max(2.0, 2.5 * voxel_mm) if voxel_mm else 2.0
    cur = orient_normals(cur, radius_mm=normals_radius_mm)
    report = CleanReport(n_in, n_table, n_stat, n_rad, n_voxel, len(cur),
                         time.perf_counter() - t0)
    return cur, report


def voxel_down(cloud: PointCloud, voxel_mm: float) -> PointCloud:
    """Thin a cloud to one point per occupied cube of ``voxel_mm``.

    Parameters
    ----------
    cloud : PointCloud
        Not modified.
    voxel_mm : float
        Cube edge, mm (cubes aligned to the cloud's lowest corner).

    Returns
    -------
    PointCloud
        One point per cube, in cube order: the mean position (M, 3) and mean
        colour of its points; ``normals``, ``viewpoints``, ``laser`` and
        ``step`` (which cannot be averaged) of the point nearest that mean.
    """
    if not voxel_mm > 0:
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm}")
    if len(cloud) == 0:
        return cloud.select(np.zeros(0, np.intp))
    key = np.floor((cloud.points - cloud.points.min(axis=0)) / voxel_mm).astype(np.int64)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    nv = counts.size
    mean = np.stack([np.bincount(inv, cloud.points[:, j], nv) for j in range(3)], 1)
    mean /= counts[:, None]
    col = np.stack([np.bincount(inv, cloud.colors[:, j].astype(np.float64), nv)
                    for j in range(3)], 1) / counts[:, None]
    d2 = np.sum((cloud.points - mean[inv]) ** 2, axis=1)
    order = np.lexsort((d2, inv))  # by voxel, nearest first
    first = np.ones(order.size, bool)
    first[1:] = inv[order[1:]] != inv[order[:-1]]
    rep = np.empty(nv, np.int64)
    rep[inv[order[first]]] = order[first]
    return PointCloud(
        points=mean,
        colors=np.clip(np.rint(col), 0, 255).astype(np.uint8),
        normals=None if cloud.normals is None else cloud.normals[rep],
        viewpoints=cloud.viewpoints[rep], laser=cloud.laser[rep], step=cloud.step[rep])


def orient_normals(cloud: PointCloud, *, radius_mm: float = 2.0, max_nn: int = 30) -> PointCloud:
    """Estimate normals and orient them outward, with whatever the cloud knows.

    * Where a point has a viewpoint (non-zero), its normal is turned toward
      the camera that saw it (:func:`scanner.models.cloud.estimate_normals`).
    * Elsewhere, if the cloud has normals (e.g. read from a PLY file written
      by ``triscan scan``, which keeps no viewpoints), each new normal is
      turned to agree with the old one.
    * Else the orientation is propagated over the surface (along a minimum
      spanning tree of the 10-nearest-neighbour graph weighted by how much
      neighbouring normals differ, Hoppe et al. 1992), starting in each
      connected piece from the point farthest from the centroid, whose
      normal is turned away from it: right for a closed object, not for
      every open shape.  (Viewpoints are then ignored: a cloud with neither
      for some points is not something triscan writes.)

    Parameters
    ----------
    cloud : PointCloud
        Not modified.
    radius_mm : float
        Neighbourhood radius, mm.
    max_nn : int
        Most neighbours per point.

    Returns
    -------
    PointCloud
        A copy with unit ``normals`` (N, 3).
    """
    seen = np.any(cloud.viewpoints != 0.0, axis=1)
    if len(cloud) == 0 or seen.all():
        return estimate_normals(cloud, radius_mm=radius_mm, max_nn=max_nn)
    # Toward the viewpoint where there is one, else toward the origin (to be fixed below).
    est = estimate_normals(cloud, radius_mm=radius_mm, max_nn=max_nn)
    normals = est.normals.copy()
    if cloud.normals is not None:
        # A scan joined with one read from PLY (no viewpoints there): trust the old normals
        # only where no viewpoint says better.
        flip = ~seen & (np.einsum("ij,ij->i", normals, cloud.normals) < 0)
        normals[flip] *= -1.0
    elif len(cloud) >= 2:
        normals = _propagate_orientation(cloud.points, normals)
    return PointCloud(points=cloud.points, colors=cloud.colors, normals=normals,
                      viewpoints=cloud.viewpoints, laser=cloud.laser, step=cloud.step)


def _propagate_orientation(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Flip unoriented normals (N, 3) consistently along a minimum spanning tree."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import (
        breadth_first_order,
        connected_components,
        minimum_spanning_tree,
    )

    n = len(points)
    k = min(11, n)
    _, nb = cKDTree(points).query(points, k=k)
    i = np.repeat(np.arange(n), k - 1)
    j = nb[:, 1:].ravel()
    # Small weight where neighbours' normals are parallel: propagate across flat parts first.
    w = 1.0 - np.abs(np.einsum("ij,ij->i", normals[i], normals[j])) + 1e-6
    graph = coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph.maximum(graph.T))
    tree = tree.maximum(tree.T)
    pieces, label = connected_components(tree, directed=False)
    out = normals.copy()
    centre = points.mean(axis=0)
    far = np.linalg.norm(points - centre, axis=1)
    for piece in range(pieces):
        members = np.flatnonzero(label == piece)
        seed = members[np.argmax(far[members])]
        if out[seed] @ (points[seed] - centre) < 0:
            out[seed] *= -1.0
        order, pred = breadth_first_order(tree, seed, directed=False)
        for node in order[1:]:  # parents come before their children
            if out[node] @ out[pred[node]] < 0:
                out[node] *= -1.0
    return out


# --------------------------------------------------------------------------- meshes


@dataclass
class Mesh:
    """A triangle mesh in the turntable frame.

    Attributes
    ----------
    vertices : (V, 3) float64 array
        Positions, millimetres.
    triangles : (T, 3) int32 array
        Vertex indices, counterclockwise seen from outside.
    vertex_colors : (V, 3) uint8 array or None
        RGB colour of each vertex.
    normals : (V, 3) float64 array or None
        Unit vertex normals (outward).

    Raises
    ------
    ValueError
        From ``__post_init__`` for a wrong shape, a non-finite vertex or a
        triangle index out of range.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_colors: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("vertices contain NaN or infinite values")
        t = np.asarray(self.triangles)
        if t.size == 0:
            t = t.reshape(0, 3)
        if t.ndim != 2 or t.shape[1] != 3 or t.dtype.kind not in "iu":
            raise ValueError(f"triangles must be an integer (T, 3) array, got {t.dtype} {t.shape}")
        if t.size and (t.min() < 0 or t.max() >= len(v)):
            raise ValueError(f"triangle indices must lie in [0, {len(v) - 1}]")
        self.vertices, self.triangles = v, t.astype(np.int32, copy=False)
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.shape != v.shape or c.dtype.kind not in "iu":
                raise ValueError(f"vertex_colors must be an integer {v.shape} array")
            self.vertex_colors = np.clip(c, 0, 255).astype(np.uint8, copy=False)
        if self.normals is not None:
            nrm = np.asarray(self.normals, dtype=np.float64)
            if nrm.shape != v.shape:
                raise ValueError(f"normals must have shape {v.shape}, got {nrm.shape}")
            self.normals = nrm

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    @classmethod
    def from_open3d(cls, mesh: o3d.geometry.TriangleMesh) -> Mesh:
        """Copy an Open3D legacy mesh (colours in [0, 1] become uint8)."""
        colors = None
        if mesh.has_vertex_colors():
            colors = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255)
            colors = colors.astype(np.uint8)
        normals = np.asarray(mesh.vertex_normals).copy() if mesh.has_vertex_normals() else None
        return cls(np.asarray(mesh.vertices, dtype=np.float64).copy(),
                   np.asarray(mesh.triangles, dtype=np.int32).copy(), colors, normals)

    def to_open3d(self) -> o3d.geometry.TriangleMesh:
        """The mesh as an Open3D legacy ``TriangleMesh`` (a copy)."""
        o3d = _open3d()
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))
        if self.vertex_colors is not None:
            mesh.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors / 255.0)
        if self.normals is not None:
            mesh.vertex_normals = o3d.utility.Vector3dVector(self.normals)
        return mesh

    def boundary_edges(self) -> int:
        """Edges used by exactly one triangle (0 for a closed surface)."""
        und = np.sort(_edges(self.triangles), axis=1)
        _, counts = np.unique(und, axis=0, return_counts=True)
        return int(np.count_nonzero(counts == 1))

    def is_edge_manifold(self) -> bool:
        """True if no edge is shared by more than two triangles (Open3D's test)."""
        if len(self) == 0:
            return True
        with _quiet():
            return bool(self.to_open3d().is_edge_manifold(allow_boundary_edges=True))

    def is_watertight(self) -> bool:
        """True for a closed, manifold, consistently oriented, self-intersection-free surface.

        Open3D's definition (edge- and vertex-manifold without boundary, not
        self-intersecting).  The manifold tests are Open3D's; Open3D's own
        self-intersection test compares triangle pairs and takes minutes above
        about 10^5 triangles, so the same property is checked here by casting
        every edge as a ray (Open3D ``RaycastingScene``) for the triangles it
        may pass through between its ends, each candidate then confirmed in
        float64 (edges lying in a triangle's plane do not count).  Each
        undirected edge must also be used once in each direction (consistent
        orientation).  About 3 s for 10^6 triangles.
        """
        if len(self) == 0:
            return False
        directed = _edges(self.triangles)
        und = np.sort(directed, axis=1)
        uniq, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
        if np.any(counts != 2):
            return False
        forward = directed[:, 0] < directed[:, 1]
        if np.any(np.bincount(inv.ravel(), forward, len(uniq)) != 1):
            return False  # an edge used twice in the same direction: orientation flips there
        with _quiet():
            if not self.to_open3d().is_vertex_manifold():
                return False
        return _self_intersections(self.vertices, self.triangles, uniq).size == 0

    @property
    def area_mm2(self) -> float:
        """Surface area, mm²."""
        t = self.vertices[self.triangles]
        return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]),
                                          axis=1).sum())

    @property
    def volume_mm3(self) -> float:
        """Enclosed volume, mm³ (divergence theorem); NaN unless :meth:`is_watertight`."""
        if not self.is_watertight():
            return float("nan")
        t = self.vertices[self.triangles]
        return float(abs(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()) / 6.0)


def _edges(triangles: np.ndarray) -> np.ndarray:
    """Directed edges (3T, 2) of the triangles."""
    t = np.asarray(triangles, dtype=np.int64)
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


def _self_intersections(vertices: np.ndarray, triangles: np.ndarray, edges: np.ndarray
                        ) -> np.ndarray:
    """Triangles in a crossing: (K,) indices of both the crossed triangles and the triangles
    of each crossing edge.

    An edge crosses a triangle when its ray (Open3D ``RaycastingScene``) hits
    the triangle well inside the edge's length, and the triangle shares
    neither of the edge's vertices.
    """
    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(triangles.astype(np.uint32)))
    p0 = vertices[edges[:, 0]]
    d = vertices[edges[:, 1]] - p0
    length = np.linalg.norm(d, axis=1)
    good = length > 0
    edges, p0, d, length = edges[good], p0[good], d[good], length[good]
    rays = np.concatenate([p0, d / length[:, None]], axis=1).astype(np.float32)
    crossing_edges, crossed = [], []
    chunk = 1 << 20
    for s in range(0, len(rays), chunk):
        res = scene.list_intersections(o3d.core.Tensor(rays[s:s + chunk]), nthreads=0)
        ray = res["ray_ids"].numpy().astype(np.int64) + s
        tri = res["primitive_ids"].numpy().astype(np.int64)
        t = res["t_hit"].numpy().astype(np.float64)
        # Well inside the edge (float32 scene), and not a triangle around either end.
        eps = 1e-3 * length[ray] + 1e-5
        inside = (t > eps) & (t < length[ray] - eps)
        ray, tri = ray[inside], tri[inside]
        tv = triangles[tri]
        shares = (tv == edges[ray, :1]).any(1) | (tv == edges[ray, 1:]).any(1)
        ray, tri = ray[~shares], tri[~shares]
        real = _edge_crosses(vertices, edges[ray], triangles[tri])
        crossing_edges.append(edges[ray[real]])
        crossed.append(tri[real])
    bad_edges = np.concatenate(crossing_edges) if crossing_edges else np.zeros((0, 2), np.int64)
    bad = np.concatenate(crossed) if crossed else np.zeros(0, np.int64)
    if len(bad_edges):
        t = np.asarray(triangles, dtype=np.int64)
        key = np.sort(bad_edges, axis=1)
        tri_edges = np.sort(_edges(t), axis=1)
        hit = (tri_edges[:, None, :] == key[None, :, :]).all(-1).any(1) if len(key) < 64 else \
            _rows_in(tri_edges, key)
        owners = np.flatnonzero(hit.reshape(3, -1).any(axis=0))
        bad = np.concatenate([bad, owners])
    return np.unique(bad)


def _edge_crosses(vertices: np.ndarray, edges: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Exact (float64) check of ray-cast candidates: edge k (K, 2) passes through triangle k.

    The ray caster works in float32 and reports spurious hits for an edge lying in the plane
    of a triangle (a flat face); an edge must have its ends strictly on opposite sides of the
    triangle's plane and meet the plane inside the triangle.
    """
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    p0, p1, p2 = vertices[tris[:, 0]], vertices[tris[:, 1]], vertices[tris[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    size = np.linalg.norm(n, axis=1)
    ok = size > 0
    n = n / np.where(ok, size, 1.0)[:, None]
    da = np.einsum("ij,ij->i", a - p0, n)
    db = np.einsum("ij,ij->i", b - p0, n)
    tol = 1e-9 * np.maximum(np.linalg.norm(b - a, axis=1), 1e-12)
    ok &= ((da > tol) & (db < -tol)) | ((da < -tol) & (db > tol))
    x = a + (da / np.where(ok, da - db, 1.0))[:, None] * (b - a)
    # Inside: x is on the inner side of each of the triangle's three edges.
    for q0, q1 in ((p0, p1), (p1, p2), (p2, p0)):
        ok &= np.einsum("ij,ij->i", np.cross(q1 - q0, x - q0), n) > 0
    return ok


def _rows_in(rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Boolean (N,): which rows of ``rows`` (N, 2) occur in ``keys`` (K, 2) (non-negative ints)."""
    big = int(max(rows.max(initial=0), keys.max(initial=0))) + 1
    return np.isin(rows[:, 0] * big + rows[:, 1], keys[:, 0] * big + keys[:, 1])


def _with_normals(cloud: PointCloud) -> PointCloud:
    if len(cloud) < 4:
        raise InputError(f"cannot mesh {len(cloud)} points: need at least 4")
    return cloud if cloud.normals is not None else orient_normals(cloud)


def poisson_mesh(
    cloud: PointCloud,
    *,
    depth: int = 9,
    density_quantile: float = 0.02,
    floor_mm: float | None = 0.0,
    close: bool = True,
    scale: float = 1.1,
    samples_per_node: float = 1.5,
) -> Mesh:
    """Screened Poisson surface reconstruction (Open3D), cropped and trimmed.

    1. Poisson reconstruction of the oriented points at octree ``depth``
       (normals are estimated with :func:`orient_normals` when the cloud has
       none); single-threaded, so the same cloud always gives the same mesh.
       It is a closed surface, extrapolated smoothly where the scan saw
       nothing (e.g. the underside of an object on the table).
    2. The solid is cut exactly on the faces of the cloud's bounding box,
       extended down to ``floor_mm`` (the table top: an object standing on
       it has its base there, just under the lowest scanned points, which lie
       above the table threshold).  With ``close`` the cuts are capped with
       flat faces, so the solid intersected with the box stays closed.
    3. Vertices whose Poisson density (how many points support them) is
       below the ``density_quantile`` quantile of all of Poisson's vertices,
       and that are farther from every point than 3 octree cells or twice
       the median distance from a point to its 8th neighbour (measured
       horizontally below the lowest point: the object goes on down to the
       table), are removed with their triangles: surface that was
       extrapolated rather than seen.  Vertices on the box faces (the caps)
       are kept.  With ``close``, holes this leaves that are at most about 4
       octree cells across (scattered weak vertices in a well-scanned
       surface) are closed again; larger trimmed areas stay open.
    4. Repairs: vertices closer than 0.01 cell merged (marching cubes makes
       needle triangles there, which can fold through their neighbours),
       degenerate, duplicated and non-manifold-edge triangles removed,
       pieces smaller than 1 % of the largest dropped, triangles oriented
       consistently and outward (agreeing with the cloud's normals).  With
       ``close``, triangles folding through others are cut out and the spot
       closed again; when nothing was trimmed, every hole the repairs left is
       closed, so the mesh is watertight.

    Parameters
    ----------
    cloud : PointCloud
        Points (N, 3) mm; normals used when present.
    depth : int
        Octree depth: the finest cell is ``scale * extent / 2**depth`` mm.
        The cell should not be much smaller than the spacing of the points
        (depth 8 suits a full-resolution scan of a 100 mm object; noise is
        reconstructed as bumps at higher depths).
    density_quantile : float
        Fraction in [0, 1) of Poisson's least supported vertices to remove.
    floor_mm : float or None
        Height of the table top, mm; None crops at the lowest point instead.
    close : bool
        Cap the box cuts and close pinholes.
    scale : float
        Ratio of Poisson's cubic domain to the cloud's largest extent.
    samples_per_node : float
        Fewest points per octree node (Poisson's own smoothing of noise).

    Returns
    -------
    Mesh
        With vertex colours (interpolated by Poisson) and vertex normals.

    Raises
    ------
    InputError
        If the cloud has fewer than 4 points or Poisson returns no surface.
    """
    if not 0.0 <= density_quantile < 1.0:
        raise ValueError(f"density_quantile must lie in [0, 1), got {density_quantile}")
    if not 1 <= depth <= 14:
        raise ValueError(f"depth must lie in 1..14, got {depth}")
    cloud = _with_normals(cloud)
    o3d = _open3d()
    with _quiet():
        raw, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            to_open3d(cloud), depth=depth, scale=scale, linear_fit=False, n_threads=1,
            samples_per_node=samples_per_node)
    if len(raw.triangles) == 0:
        raise InputError("Poisson reconstruction gave no surface (too few or unoriented points)")
    dens = np.asarray(dens, dtype=np.float64)
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    if floor_mm is not None:
        lo[2] = min(lo[2], floor_mm)
    cell = scale * float(np.max(hi - lo)) / 2 ** depth
    attrs = {"colors": np.asarray(raw.vertex_colors, dtype=np.float64), "density": dens}
    v, t, attrs = _repair(np.asarray(raw.vertices), np.asarray(raw.triangles), attrs,
                          1e-2 * cell)

    tm = _tensor_mesh(v, t, attrs)
    # Cut where the surface leaves the box, exactly on each face's plane.
    for axis in range(3):
        for bound, sign in ((lo[axis], 1.0), (hi[axis], -1.0)):
            if tm.triangle.indices.shape[0] == 0:
                break
            normal = np.zeros(3)
            normal[axis] = sign
            point = np.zeros(3)
            point[axis] = bound
            # clone(): in Open3D 0.18-0.20 the result of clip_plane / fill_holes can share
            # memory with its input, which is freed when ``tm`` is rebound (garbage vertices).
            tm = tm.clip_plane(point=o3d.core.Tensor(point),
                               normal=o3d.core.Tensor(normal)).clone()
    if tm.triangle.indices.shape[0] == 0:
        raise InputError("Poisson reconstruction left no surface inside the cloud's bounding box")
    if close:
        tm = tm.fill_holes(hole_size=1e9).clone()
    v, t, attrs = _arrays(tm, attrs)

    trimmed = False
    if density_quantile > 0:
        threshold = np.quantile(dens, density_quantile)
        tol = 1e-6 * max(cell, 1e-9)
        on_box = ((np.abs(v - lo) < tol) | (np.abs(v - hi) < tol)).any(axis=1)
        # Low density alone also marks well-scanned surface at the edge of the data (the
        # base, just above the table): only vertices away from every point are extrapolated.
        # Between the floor and the lowest points the object must go on down to the table:
        # measure there as if at the height of the lowest points.
        probe = v.copy()
        probe[:, 2] = np.maximum(probe[:, 2], cloud.points[:, 2].min())
        tree = cKDTree(cloud.points)
        # "Near": within 3 cells, or twice the points' own spacing (the gaps between a scan's
        # stripes can be wider than a fine cell).
        k = min(9, len(cloud))
        spacing = float(np.median(tree.query(cloud.points, k=[k])[0][:, 0]))
        near, _ = tree.query(probe, distance_upper_bound=max(3.0 * cell, 2.0 * spacing))
        drop = (attrs["density"] < threshold) & ~on_box & ~np.isfinite(near)
        t = t[~drop[t].any(axis=1)]
        trimmed = bool(drop.any())
        if close and trimmed:
            tm = _tensor_mesh(*_compact(v, t, attrs))
            v, t, attrs = _arrays(tm.fill_holes(hole_size=4.0 * cell).clone(), attrs)
    v, t, attrs = _repair(v, t, attrs, 1e-2 * cell)
    if close:
        # Marching cubes at fine depths leaves the odd fold of needle triangles through its
        # neighbours, and the repairs above may open pinholes: cut the folds out, close again.
        for attempt in range(3):
            und, counts = np.unique(np.sort(_edges(t), axis=1), axis=0, return_counts=True)
            bad = _self_intersections(v, t, und)
            if bad.size == 0 and ((attempt > 0 and trimmed) or np.all(counts == 2)):
                break  # holes left after one try are trimmed areas, open on purpose
            # With the triangles around them, so that each hole has one simple border.
            ring = np.zeros(len(v), bool)
            ring[t[bad].ravel()] = True
            keep = ~ring[t].any(axis=1)
            tm = _tensor_mesh(*_compact(v, t[keep], attrs))
            # Untrimmed, every hole is a repair's (even a long sliver on a cap): close them all.
            hole = 4.0 * cell if trimmed else 1e9
            v, t, attrs = _arrays(tm.fill_holes(hole_size=hole).clone(), attrs)
            v, t, attrs = _repair(v, t, attrs, 1e-2 * cell)
        # What Open3D's filler leaves (a border that touches itself at a vertex): fans.
        t = _fan_fill(v, t, 12.0 * cell if trimmed else np.inf)
        v, t, attrs = _repair(v, t, attrs, 1e-2 * cell)
    colors = np.clip(np.rint(attrs["colors"] * 255.0), 0, 255).astype(np.uint8)
    return _finish(v, t, colors, cloud)


def _fan_fill(v: np.ndarray, t: np.ndarray, max_perimeter: float) -> np.ndarray:
    """Close each hole whose border is at most ``max_perimeter`` mm with a fan of triangles.

    The border is walked along boundary edges whatever their direction (the
    triangles around a repaired spot may disagree; :func:`_finish` orients
    everything afterwards); a vertex where the border touches itself splits it
    into simple loops.
    """
    if len(t) == 0:
        return t
    directed = _edges(t)
    _, inv, counts = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True,
                               return_counts=True)
    border = directed[counts[inv.ravel()] == 1]
    if len(border) == 0:
        return t
    big = int(t.max()) + 1

    def _key(a: int, b: int) -> int:
        return min(a, b) * big + max(a, b)

    edges = set((np.sort(directed, axis=1) @ np.array([big, 1])).tolist())
    around: dict[int, set[int]] = {}
    for a, b in border.tolist():
        around.setdefault(a, set()).add(b)
        around.setdefault(b, set()).add(a)
    new = []
    for start in list(around):
        while around[start]:
            loop, here = [start], around[start].pop()
            around[here].discard(start)
            while here != start and around[here]:
                loop.append(here)
                nxt = around[here].pop()
                around[nxt].discard(here)
                here = nxt
            if here != start or len(loop) < 3:
                continue  # an open chain (a non-manifold border): leave it
            ring = v[loop]
            if np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum() > max_perimeter:
                continue
            # The fan's apex: one whose chords are not edges already (a third triangle on an
            # edge would be cut out again by the repairs).
            n = len(loop)
            for r in range(n):
                fan = loop[r:] + loop[:r]
                if not any(_key(fan[0], fan[i]) in edges for i in range(2, n - 1)):
                    new += [(fan[0], fan[i], fan[i + 1]) for i in range(1, n - 1)]
                    edges.update(_key(fan[0], fan[i]) for i in range(2, n - 1))
                    break
    if not new:
        return t
    return np.concatenate([t, np.asarray(new, dtype=t.dtype)])


def _tensor_mesh(v: np.ndarray, t: np.ndarray,
                 attrs: dict[str, np.ndarray]) -> o3d.t.geometry.TriangleMesh:
    o3d = _open3d()
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float64))
    tm.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(t, dtype=np.int64))
    for name, a in attrs.items():
        a = np.asarray(a, dtype=np.float64)
        tm.vertex[name] = o3d.core.Tensor(np.ascontiguousarray(a.reshape(len(v), -1)))
    return tm


def _arrays(tm: o3d.t.geometry.TriangleMesh, like: dict[str, np.ndarray]
            ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    v = tm.vertex.positions.numpy().astype(np.float64)
    t = tm.triangle.indices.numpy().astype(np.int64)
    attrs = {}
    for name, a in like.items():
        got = tm.vertex[name].numpy().astype(np.float64)
        attrs[name] = got.reshape((len(v), *np.asarray(a).shape[1:]))
    return v, t, attrs


def _compact(v: np.ndarray, t: np.ndarray, attrs: dict[str, np.ndarray]
             ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Drop vertices no triangle uses."""
    used, inv = np.unique(t.ravel(), return_inverse=True)
    return v[used], inv.reshape(-1, 3), {k: a[used] for k, a in attrs.items()}


def _repair(v: np.ndarray, t: np.ndarray, attrs: dict[str, np.ndarray], eps: float
            ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Merge vertices within ``eps`` mm; drop degenerate, duplicated and non-manifold triangles.

    Done in numpy rather than with Open3D's in-place methods, so per-vertex
    ``attrs`` stay aligned (and Open3D's ``remove_vertices_by_mask`` has been
    seen to leave garbage coordinates).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(v, dtype=np.float64)
    t = np.asarray(t, dtype=np.int64).reshape(-1, 3)
    if eps > 0 and len(v):
        pairs = cKDTree(v).query_pairs(eps, output_type="ndarray")
        if len(pairs):
            graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                               shape=(len(v), len(v)))
            _, label = connected_components(graph, directed=False)
            _, first = np.unique(label, return_index=True)
            t = label[t]
            v, attrs = v[first], {k: a[first] for k, a in attrs.items()}
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]
    _, keep = np.unique(np.sort(t, axis=1), axis=0, return_index=True)
    t = t[np.sort(keep)]
    if len(t):
        _, inv, counts = np.unique(np.sort(_edges(t), axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
        # An edge of three or more triangles: drop them all (a pinhole, closed later or reported).
        crowded = (counts[inv.ravel()] > 2).reshape(3, -1).any(axis=0)
        t = t[~crowded]
    return _compact(v, t, attrs)


def _finish(v: np.ndarray, t: np.ndarray, colors: np.ndarray | None,
            reference: PointCloud, min_piece: float = 0.01) -> Mesh:
    """Drop small pieces, orient each piece consistently and outward; add vertex normals."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    o3d = _open3d()
    attrs = {} if colors is None else {"colors": colors}
    if len(t) == 0:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    e = _edges(t)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, label = connected_components(graph, directed=False)
    piece = label[t[:, 0]]
    sizes = np.bincount(piece)
    t = t[sizes[piece] >= min_piece * sizes.max()]
    v, t, attrs = _compact(v, t, attrs)
    with _quiet():
        legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                           o3d.utility.Vector3iVector(t.astype(np.int32)))
        legacy.orient_triangles()  # consistent within each piece (where orientable)
    t = np.asarray(legacy.triangles, dtype=np.int64).copy()
    # Outward: each piece's vertex normals should agree with the nearest points' normals.
    normals = _vertex_normals(v, t)
    if reference.normals is not None and len(reference):
        _, near = cKDTree(reference.points).query(v)
        agree = np.einsum("ij,ij->i", normals, reference.normals[near])
        e = _edges(t)
        graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
        _, label = connected_components(graph, directed=False)
        vote = np.bincount(label, agree, label.max() + 1)
        flip = vote[label[t[:, 0]]] < 0
        t[flip] = t[flip][:, ::-1]
        normals = _vertex_normals(v, t)
    return Mesh(v, t.astype(np.int32), attrs.get("colors"), normals)


def _vertex_normals(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); zero for an unused vertex."""
    tri = v[t]
    face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, t[:, k], face)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(length > 0, out / np.maximum(length, 1e-300), 0.0)


def ball_pivot_mesh(cloud: PointCloud, radii_mm: Sequence[float] | None = None) -> Mesh:
    """Ball-pivoting surface reconstruction (Open3D): triangles through the points themselves.

    The mesh interpolates the points (no smoothing, no extrapolation), so it
    has holes wherever the points are sparser than the largest ball, and
    keeps the scan's noise.  The same repairs as :func:`poisson_mesh` step 4
    follow.

    Parameters
    ----------
    cloud : PointCloud
        Oriented points (normals estimated with :func:`orient_normals` when
        missing).  Thin a dense scan first (``clean(voxel_mm=...)``): the
        cost grows quickly with the point count.
    radii_mm : sequence of float or None
        Ball radii, mm, tried in increasing order.  Default: 1, 2 and 4 times
        the median distance from a point to its 4th nearest neighbour, which
        bridges the gap between neighbouring stripes of a scan.

    Returns
    -------
    Mesh
        Vertices are the points (unused ones dropped), with their colours.
    """
    cloud = _with_normals(cloud)
    if radii_mm is None:
        d, _ = cKDTree(cloud.points).query(cloud.points, k=[5])
        s = float(np.median(d[:, 0]))
        radii_mm = [s, 2 * s, 4 * s]
    radii = sorted(float(r) for r in radii_mm)
    if not radii or radii[0] <= 0:
        raise ValueError(f"ball radii must be positive, got {radii_mm}")
    o3d = _open3d()
    with _quiet():
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            to_open3d(cloud), o3d.utility.DoubleVector(radii))
    attrs = {"colors": np.asarray(mesh.vertex_colors, dtype=np.float64)}
    v, t, attrs = _repair(np.asarray(mesh.vertices), np.asarray(mesh.triangles), attrs,
                          1e-3 * radii[0])
    colors = np.clip(np.rint(attrs["colors"] * 255.0), 0, 255).astype(np.uint8)
    return _finish(v, t, colors, cloud)


# --------------------------------------------------------------------------- files


def simplify(mesh: Mesh, max_triangles: int) -> Mesh:
    """The mesh with at most ``max_triangles`` triangles (quadric decimation, Open3D).

    For display (the HTML report's viewer), not for printing: decimation may
    open small holes.  A mesh already small enough is returned as it is.

    Parameters
    ----------
    mesh : Mesh
    max_triangles : int
        At least 4.

    Returns
    -------
    Mesh
        Vertex colours kept (interpolated), normals recomputed.
    """
    if max_triangles < 4:
        raise ValueError(f"max_triangles must be at least 4, got {max_triangles}")
    if len(mesh) <= max_triangles:
        return mesh
    with _quiet():
        small = mesh.to_open3d().simplify_quadric_decimation(int(max_triangles))
        small.remove_unreferenced_vertices()
        small.compute_vertex_normals()
    return Mesh.from_open3d(small)


def _mesh_suffix(path: Path, verb: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"cannot {verb} mesh {path}: unknown file type {path.suffix or '(none)'!r}"
                         f" (use {', '.join(MESH_SUFFIXES)})")
    return suffix


def write_mesh(mesh: Mesh, path: PathLike) -> None:
    """Write a mesh as binary PLY, binary STL or OBJ, chosen by the suffix.

    * ``.ply``: binary, double positions and normals, uchar colours (Open3D).
    * ``.stl``: binary, float32, one facet normal per triangle; STL has no
      colours or vertex normals, and shares no vertices between facets.
    * ``.obj``: text, ``v x y z [r g b]`` (colours as 0-1 floats), ``vn`` and
      one-based ``f``, nine significant digits.

    The file is written to a temporary name in the same folder and renamed,
    so a failed write never leaves a truncated file at ``path``.

    Parameters
    ----------
    mesh : Mesh
    path : str or path-like
        Destination; its folder must exist.

    Raises
    ------
    InputError
        ``cannot write mesh <path>: unknown file type ...`` for an unknown suffix, and
        ``cannot write mesh to <path>: <reason>`` for a
        missing folder, a directory at ``path`` or a failed write.
    """
    from scanner.io.atomic import atomic_write_with

    path = Path(path)
    suffix = _mesh_suffix(path, "write")

    def write(tmp: Path) -> None:
        if suffix == ".stl":
            _write_stl(mesh, tmp)
        elif suffix == ".obj":
            _write_obj(mesh, tmp)
        else:
            with _quiet():
                ok = _open3d().io.write_triangle_mesh(str(tmp), mesh.to_open3d(),
                                                      write_ascii=False, compressed=False)
            if not ok:
                raise InputError(f"cannot write mesh to {path}: Open3D failed to write it")

    atomic_write_with(path, write, "mesh")


def _write_stl(mesh: Mesh, path: Path) -> None:
    tri = mesh.vertices[mesh.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = n
    rec["v"] = tri
    header = b"binary STL written by triscan (millimetres)".ljust(80, b" ")
    with path.open("wb") as f:
        f.write(header)
        f.write(np.uint32(len(tri)).tobytes())
        f.write(rec.tobytes())


def _write_obj(mesh: Mesh, path: Path) -> None:
    with path.open("w", encoding="ascii") as f:
        f.write(f"# written by triscan (millimetres): {len(mesh.vertices)} vertices, "
                f"{len(mesh.triangles)} triangles\n")
        if mesh.vertex_colors is not None:
            cols = np.hstack([mesh.vertices, mesh.vertex_colors / 255.0])
            np.savetxt(f, cols, fmt="v %.9g %.9g %.9g %.6g %.6g %.6g")
        else:
            np.savetxt(f, mesh.vertices, fmt="v %.9g %.9g %.9g")
        if mesh.normals is not None:
            np.savetxt(f, mesh.normals, fmt="vn %.7g %.7g %.7g")
            t = mesh.triangles.astype(np.int64) + 1
            np.savetxt(f, np.repeat(t, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(f, mesh.triangles.astype(np.int64) + 1, fmt="f %d %d %d")


def read_mesh(path: PathLike) -> Mesh:
    """Read a PLY, STL or OBJ mesh (millimetres).

    STL facets are joined at their shared (bit-identical) corners; STL gives
    no colours and no normals.  PLY and OBJ give colours and vertex normals
    when the file has them.

    Raises
    ------
    InputError
        ``cannot read mesh <path>: <reason>`` for a missing file, an unknown
        suffix, or a file with no triangles (not a mesh, or unreadable).
    """
    path = Path(path)
    suffix = _mesh_suffix(path, "read")
    if not path.is_file():
        raise InputError(f"cannot read mesh {path}: no such file")
    o3d = _open3d()
    with _quiet():
        mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"cannot read mesh {path}: no triangles (not a mesh, or unreadable)")
    if suffix == ".stl":
        with _quiet():
            mesh.remove_duplicated_vertices()
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))
    out = Mesh.from_open3d(mesh)
    if not np.isfinite(out.vertices).all():
        raise InputError(f"cannot read mesh {path}: non-finite vertex coordinates")
    return out


# --------------------------------------------------------------------------- preview

_BACK_TINT = np.array([0.95, 0.45, 0.4])  # inside of an open mesh seen through a hole


def _render_mesh_panel(scene: o3d.t.geometry.RaycastingScene, mesh: Mesh,
                       colors: np.ndarray, basis: np.ndarray, w: int, h: int,
                       font_scale: float) -> np.ndarray:
    """One orthographic ray-cast view; an (h, w, 3) uint8 RGB image."""
    o3d = _open3d()
    img = np.empty((h, w, 3), np.uint8)
    img[:] = PREVIEW_BACKGROUND_RGB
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

    Laid out and labelled like :func:`scanner.models.cloud.render_preview`: one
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
        Panels, from :data:`scanner.models.cloud.PREVIEW_VIEWS`.

    Raises
    ------
    InputError
        For an unknown view, a size under 64 x 64 px or no views, or
        ``cannot write preview to <path>: <reason>``.
    """
    path, width, height, views = check_preview_args(path, size, views)

    font_scale = max(0.35, 0.6 * min(width / 1200, height / 900))
    img = np.empty((height, width, 3), np.uint8)
    img[:] = PREVIEW_BACKGROUND_RGB
    footer = int(34 * font_scale / 0.6)
    if len(mesh) == 0:
        text = "no triangles"
        fs = 2.0 * font_scale
        (tw, th), _ = cv2.getTextSize(text, _FONT, fs, 2)
        cv2.putText(img, text, ((width - tw) // 2, (height + th) // 2), _FONT, fs, _TEXT_RGB, 2,
                    cv2.LINE_AA)
        _write_png(img, path)
        return

    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    if mesh.vertex_colors is not None and mesh.vertex_colors.max() >= 16:
        colors = mesh.vertex_colors.astype(np.float64) / 255.0
    else:
        colors = np.full((len(mesh.vertices), 3), 0.8)
    cols = math.ceil(math.sqrt(len(views)))
    rows = math.ceil(len(views) / cols)
    pw, ph = width // cols, (height - footer) // rows
    for i, name in enumerate(views):
        r, c = divmod(i, cols)
        panel = _render_mesh_panel(scene, mesh, colors, _view_basis(PREVIEW_VIEWS[name]),
                                   pw, ph, font_scale)
        cv2.putText(panel, name, (8, int(20 * font_scale / 0.6)), _FONT, font_scale, _TEXT_RGB,
                    1, cv2.LINE_AA)
        img[r * ph:(r + 1) * ph, c * pw:(c + 1) * pw] = panel
    for c in range(1, cols):
        cv2.line(img, (c * pw, 0), (c * pw, rows * ph - 1), (70, 70, 70), 1)
    for r in range(1, rows + 1):
        cv2.line(img, (0, r * ph), (width - 1, r * ph), (70, 70, 70), 1)
    span = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    open_edges = mesh.boundary_edges()
    text = (f"{len(mesh.vertices):,} vertices, {len(mesh):,} triangles   bounding box "
            f"{span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} mm   "
            + ("closed" if open_edges == 0 else f"{open_edges:,} open edges"))
    cv2.putText(img, text, (8, height - int(11 * font_scale / 0.6)), _FONT, font_scale,
                _TEXT_RGB, 1, cv2.LINE_AA)
    _write_png(img, path)
