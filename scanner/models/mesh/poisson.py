"""Screened Poisson surface reconstruction: a smooth surface, closed where the scan allows."""

from __future__ import annotations

import numpy as np

from scanner.errors import InputError
from scanner.models.cloud import PointCloud, to_open3d
from scanner.models.mesh.core import Mesh, directed_edges, self_intersections
from scanner.models.mesh.repair import (
    drop_unused,
    fan_fill,
    finish_mesh,
    from_tensor_mesh,
    oriented_input,
    repair_triangles,
    to_tensor_mesh,
)
from scanner.models.o3d import open3d, quiet

__all__ = ["poisson_mesh"]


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
       (normals are estimated with :func:`~scanner.models.cloud.orient_normals` when the cloud has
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
    cloud = oriented_input(cloud)
    o3d = open3d()
    with quiet():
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
    v, t, attrs = repair_triangles(np.asarray(raw.vertices), np.asarray(raw.triangles), attrs,
                          1e-2 * cell)

    tm = to_tensor_mesh(v, t, attrs)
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
    v, t, attrs = from_tensor_mesh(tm, attrs)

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
        from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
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
            tm = to_tensor_mesh(*drop_unused(v, t, attrs))
            v, t, attrs = from_tensor_mesh(tm.fill_holes(hole_size=4.0 * cell).clone(), attrs)
    v, t, attrs = repair_triangles(v, t, attrs, 1e-2 * cell)
    if close:
        # Marching cubes at fine depths leaves the odd fold of needle triangles through its
        # neighbours, and the repairs above may open pinholes: cut the folds out, close again.
        for attempt in range(3):
            und, counts = np.unique(np.sort(directed_edges(t), axis=1), axis=0, return_counts=True)
            bad = self_intersections(v, t, und)
            if bad.size == 0 and ((attempt > 0 and trimmed) or np.all(counts == 2)):
                break  # holes left after one try are trimmed areas, open on purpose
            # With the triangles around them, so that each hole has one simple border.
            ring = np.zeros(len(v), bool)
            ring[t[bad].ravel()] = True
            keep = ~ring[t].any(axis=1)
            tm = to_tensor_mesh(*drop_unused(v, t[keep], attrs))
            # Untrimmed, every hole is a repair's (even a long sliver on a cap): close them all.
            hole = 4.0 * cell if trimmed else 1e9
            v, t, attrs = from_tensor_mesh(tm.fill_holes(hole_size=hole).clone(), attrs)
            v, t, attrs = repair_triangles(v, t, attrs, 1e-2 * cell)
        # What Open3D's filler leaves (a border that touches itself at a vertex): fans.
        t = fan_fill(v, t, 12.0 * cell if trimmed else np.inf)
        v, t, attrs = repair_triangles(v, t, attrs, 1e-2 * cell)
    colors = np.clip(np.rint(attrs["colors"] * 255.0), 0, 255).astype(np.uint8)
    return finish_mesh(v, t, colors, cloud)
