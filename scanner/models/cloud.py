"""Point clouds: the container, normals, thinning and the clean-up before meshing.

Coordinates are in the turntable frame (millimetres, origin at the centre of
the table top, z up).  The functions never modify their inputs.  Where else
clouds are handled:

* PLY files: :mod:`scanner.io.ply` (:func:`~scanner.io.ply.read_ply`,
  :func:`~scanner.io.ply.write_ply`);
* the preview picture: :mod:`scanner.report.preview`;
* merging the lasers of one scan: :mod:`scanner.models.lasers`;
* registering scans of several poses: :mod:`scanner.models.register`;
* surfaces from a cloud: :mod:`scanner.models.mesh`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scanner.models.o3d import open3d, quiet

if TYPE_CHECKING:
    import open3d as o3d

__all__ = [
    "CleanReport",
    "PointCloud",
    "clean",
    "estimate_normals",
    "orient_normals",
    "to_open3d",
    "voxel_down",
]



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


def to_open3d(cloud: PointCloud) -> o3d.geometry.PointCloud:
    """The cloud as an Open3D legacy point cloud (points, colours in [0, 1], normals if any)."""
    o3d = open3d()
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
    o3d = open3d()
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(cloud.points)
    with quiet():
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
    from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
    third, _ = cKDTree(cloud.points).query(cloud.points, k=[3], distance_upper_bound=radius_mm)
    lonely = ~np.isfinite(third[:, 0])
    normals[lonely] = toward[lonely]

    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    normals[flip] *= -1.0
    return PointCloud(
        points=cloud.points, colors=cloud.colors, normals=normals,
        viewpoints=cloud.viewpoints, laser=cloud.laser, step=cloud.step,
    )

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
        o3d = open3d()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cur.points))
        if statistical is not None and len(cur) > statistical[0]:
            with quiet():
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
                from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
                d, _ = cKDTree(cur.points).query(cur.points, k=[2])
                r_mm = 4.0 * float(np.percentile(d[:, 0], 95))
            # Open3D counts the point itself among the neighbours.
            with quiet():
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
      the camera that saw it (:func:`estimate_normals`).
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
    from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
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
