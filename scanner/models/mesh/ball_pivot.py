"""Ball-pivoting surface reconstruction: triangles through the scanned points themselves."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scanner.models.cloud import PointCloud, to_open3d
from scanner.models.mesh.core import Mesh
from scanner.models.mesh.repair import finish_mesh, oriented_input, repair_triangles
from scanner.models.o3d import open3d, quiet

__all__ = ["ball_pivot_mesh"]


def ball_pivot_mesh(cloud: PointCloud, radii_mm: Sequence[float] | None = None) -> Mesh:
    """Ball-pivoting surface reconstruction (Open3D): triangles through the points themselves.

    The mesh interpolates the points (no smoothing, no extrapolation), so it
    has holes wherever the points are sparser than the largest ball, and
    keeps the scan's noise.  The same repairs as
    :func:`~scanner.models.mesh.poisson.poisson_mesh` step 4 follow.

    Parameters
    ----------
    cloud : PointCloud
        Oriented points (normals estimated with
        :func:`~scanner.models.cloud.orient_normals` when missing).  Thin a
        dense scan first (``clean(voxel_mm=...)``): the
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
    cloud = oriented_input(cloud)
    if radii_mm is None:
        from scipy.spatial import cKDTree  # here: scipy.spatial costs the CLI's start-up 0.3 s

        d, _ = cKDTree(cloud.points).query(cloud.points, k=[5])
        s = float(np.median(d[:, 0]))
        radii_mm = [s, 2 * s, 4 * s]
    radii = sorted(float(r) for r in radii_mm)
    if not radii or radii[0] <= 0:
        raise ValueError(f"ball radii must be positive, got {radii_mm}")
    o3d = open3d()
    with quiet():
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            to_open3d(cloud), o3d.utility.DoubleVector(radii))
    attrs = {"colors": np.asarray(mesh.vertex_colors, dtype=np.float64)}
    v, t, attrs = repair_triangles(np.asarray(mesh.vertices), np.asarray(mesh.triangles), attrs,
                          1e-3 * radii[0])
    colors = np.clip(np.rint(attrs["colors"] * 255.0), 0, 255).astype(np.uint8)
    return finish_mesh(v, t, colors, cloud)
