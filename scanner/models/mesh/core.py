"""The :class:`Mesh` type, its topology checks and decimation.

A mesh is in the turntable frame (millimetres, origin at the centre of the
table top, z up), like the clouds it is made from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scanner.models.o3d import open3d, quiet

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["Mesh", "directed_edges", "self_intersections", "simplify"]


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
        o3d = open3d()
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))
        if self.vertex_colors is not None:
            mesh.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors / 255.0)
        if self.normals is not None:
            mesh.vertex_normals = o3d.utility.Vector3dVector(self.normals)
        return mesh

    def boundary_edges(self) -> int:
        """Edges used by exactly one triangle (0 for a closed surface)."""
        und = np.sort(directed_edges(self.triangles), axis=1)
        _, counts = np.unique(und, axis=0, return_counts=True)
        return int(np.count_nonzero(counts == 1))

    def is_edge_manifold(self) -> bool:
        """True if no edge is shared by more than two triangles (Open3D's test)."""
        if len(self) == 0:
            return True
        with quiet():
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
        directed = directed_edges(self.triangles)
        und = np.sort(directed, axis=1)
        uniq, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
        if np.any(counts != 2):
            return False
        forward = directed[:, 0] < directed[:, 1]
        if np.any(np.bincount(inv.ravel(), forward, len(uniq)) != 1):
            return False  # an edge used twice in the same direction: orientation flips there
        with quiet():
            if not self.to_open3d().is_vertex_manifold():
                return False
        return self_intersections(self.vertices, self.triangles, uniq).size == 0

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


def directed_edges(triangles: np.ndarray) -> np.ndarray:
    """The three directed edges of every triangle.

    Parameters
    ----------
    triangles : (T, 3) integer array

    Returns
    -------
    (3T, 2) int64 array
        Edges ``(a, b)``: first every triangle's edge 0-1, then every 1-2,
        then every 2-0, so row ``k * T + i`` belongs to triangle ``i``.
    """
    t = np.asarray(triangles, dtype=np.int64)
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


def self_intersections(vertices: np.ndarray, triangles: np.ndarray, edges: np.ndarray
                       ) -> np.ndarray:
    """The triangles where the surface passes through itself.

    An edge crosses a triangle when its ray (Open3D ``RaycastingScene``) hits
    the triangle well inside the edge's length, the triangle shares neither
    of the edge's vertices, and a float64 check confirms the crossing (edges
    lying in a triangle's plane do not count).

    Parameters
    ----------
    vertices : (V, 3) float64 array
        mm.
    triangles : (T, 3) integer array
    edges : (E, 2) integer array
        The edges to test, e.g. the unique undirected edges of ``triangles``.

    Returns
    -------
    (K,) int64 array
        Sorted unique indices into ``triangles``: both the crossed triangles
        and the triangles of each crossing edge; empty for a surface free of
        self-intersections.
    """
    o3d = open3d()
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
        tri_edges = np.sort(directed_edges(t), axis=1)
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
    with quiet():
        small = mesh.to_open3d().simplify_quadric_decimation(int(max_triangles))
        small.remove_unreferenced_vertices()
        small.compute_vertex_normals()
    return Mesh.from_open3d(small)
