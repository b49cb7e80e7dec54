"""The steps every surface reconstruction method shares: input, repairs, holes, orientation.

A method (:mod:`scanner.models.mesh.poisson`, :mod:`scanner.models.mesh.ball_pivot`)
checks and orients its input with :func:`oriented_input`, cleans the raw
triangles of its reconstruction with :func:`repair_triangles`, may close
small holes with :func:`fan_fill` (or Open3D's hole filler, through
:func:`to_tensor_mesh` and :func:`from_tensor_mesh`), and ends with
:func:`finish_mesh`.  The arrays: vertices ``v`` (V, 3) float64 mm, triangles
``t`` (T, 3) integer vertex indices, and ``attrs``, per-vertex float arrays
(V, ...) by name (colours in [0, 1], Poisson densities) kept aligned with
``v`` through every step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from scanner.errors import InputError
from scanner.models.cloud import PointCloud, orient_normals
from scanner.models.mesh.core import Mesh, directed_edges
from scanner.models.o3d import open3d, quiet

if TYPE_CHECKING:
    import open3d as o3d

__all__ = [
    "drop_unused",
    "fan_fill",
    "finish_mesh",
    "from_tensor_mesh",
    "oriented_input",
    "repair_triangles",
    "to_tensor_mesh",
]

def oriented_input(cloud: PointCloud) -> PointCloud:
    """The cloud a reconstruction method starts from: at least 4 points, with outward normals.

    Parameters
    ----------
    cloud : PointCloud
        (N, 3) points, mm; its normals are used when it has them.

    Returns
    -------
    PointCloud
        ``cloud`` itself, or a copy with normals from
        :func:`~scanner.models.cloud.orient_normals`.

    Raises
    ------
    InputError
        ``cannot mesh <N> points: need at least 4``.
    """
    if len(cloud) < 4:
        raise InputError(f"cannot mesh {len(cloud)} points: need at least 4")
    return cloud if cloud.normals is not None else orient_normals(cloud)


def fan_fill(v: np.ndarray, t: np.ndarray, max_perimeter: float) -> np.ndarray:
    """Close each hole whose border is at most ``max_perimeter`` mm with a fan of triangles.

    The border is walked along boundary edges whatever their direction (the
    triangles around a repaired spot may disagree; :func:`finish_mesh` orients
    everything afterwards); a vertex where the border touches itself splits it
    into simple loops.  The apex of each fan is a border vertex whose chords
    are not edges of the mesh already.

    Parameters
    ----------
    v : (V, 3) float64 array
        Vertices, mm.
    t : (T, 3) integer array
        Triangles.
    max_perimeter : float
        Longest border closed, mm (``inf``: every hole).

    Returns
    -------
    (T + K, 3) array
        ``t`` followed by the K new triangles (same dtype); ``t`` itself when
        no hole was closed.
    """
    if len(t) == 0:
        return t
    directed = directed_edges(t)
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


def to_tensor_mesh(v: np.ndarray, t: np.ndarray,
                   attrs: dict[str, np.ndarray]) -> o3d.t.geometry.TriangleMesh:
    """The arrays as an Open3D tensor mesh, for its clipping and hole filling.

    Parameters
    ----------
    v : (V, 3) float array
        Vertices, mm.
    t : (T, 3) integer array
        Triangles.
    attrs : dict of str to (V, ...) float arrays
        Per-vertex attributes, stored as float64 vertex attributes of the same names.

    Returns
    -------
    open3d.t.geometry.TriangleMesh
        float64 positions, int64 indices.
    """
    o3d = open3d()
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float64))
    tm.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(t, dtype=np.int64))
    for name, a in attrs.items():
        a = np.asarray(a, dtype=np.float64)
        tm.vertex[name] = o3d.core.Tensor(np.ascontiguousarray(a.reshape(len(v), -1)))
    return tm


def from_tensor_mesh(tm: o3d.t.geometry.TriangleMesh, like: dict[str, np.ndarray]
                     ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The arrays of an Open3D tensor mesh made by :func:`to_tensor_mesh` (and then changed).

    Parameters
    ----------
    tm : open3d.t.geometry.TriangleMesh
    like : dict of str to (V0, ...) arrays
        The attributes given to :func:`to_tensor_mesh`: which to read back,
        and their trailing shapes.

    Returns
    -------
    v : (V, 3) float64 array
    t : (T, 3) int64 array
    attrs : dict of str to (V, ...) float64 arrays
    """
    v = tm.vertex.positions.numpy().astype(np.float64)
    t = tm.triangle.indices.numpy().astype(np.int64)
    attrs = {}
    for name, a in like.items():
        got = tm.vertex[name].numpy().astype(np.float64)
        attrs[name] = got.reshape((len(v), *np.asarray(a).shape[1:]))
    return v, t, attrs


def drop_unused(v: np.ndarray, t: np.ndarray, attrs: dict[str, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Drop the vertices no triangle uses, renumbering the triangles.

    Parameters
    ----------
    v : (V, 3) array
        Vertices, mm.
    t : (T, 3) integer array
        Triangles.
    attrs : dict of str to (V, ...) arrays
        Per-vertex attributes, dropped with their vertices.

    Returns
    -------
    v : (U, 3) array
        The used vertices, in their original order.
    t : (T, 3) int64 array
    attrs : dict of str to (U, ...) arrays
    """
    used, inv = np.unique(t.ravel(), return_inverse=True)
    return v[used], inv.reshape(-1, 3), {k: a[used] for k, a in attrs.items()}


def repair_triangles(v: np.ndarray, t: np.ndarray, attrs: dict[str, np.ndarray], eps: float
                     ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Merge vertices within ``eps`` mm; drop degenerate, duplicated and non-manifold triangles.

    Done in numpy rather than with Open3D's in-place methods, so per-vertex
    ``attrs`` stay aligned (and Open3D's ``remove_vertices_by_mask`` has been
    seen to leave garbage coordinates).  Every triangle on an edge shared by
    three or more triangles is dropped; unused vertices go too.

    Parameters
    ----------
    v : (V, 3) float array
        Vertices, mm.
    t : (T, 3) integer array
        Triangles.
    attrs : dict of str to (V, ...) arrays
        Per-vertex attributes; a merged group keeps its first vertex's.
    eps : float
        Merge distance, mm; 0 merges nothing.

    Returns
    -------
    v : (U, 3) float64 array
    t : (S, 3) int64 array
    attrs : dict of str to (U, ...) arrays
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(v, dtype=np.float64)
    t = np.asarray(t, dtype=np.int64).reshape(-1, 3)
    if eps > 0 and len(v):
        from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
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
        _, inv, counts = np.unique(np.sort(directed_edges(t), axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
        # An edge of three or more triangles: drop them all (a pinhole, closed later or reported).
        crowded = (counts[inv.ravel()] > 2).reshape(3, -1).any(axis=0)
        t = t[~crowded]
    return drop_unused(v, t, attrs)


def finish_mesh(v: np.ndarray, t: np.ndarray, colors: np.ndarray | None,
                reference: PointCloud, min_piece: float = 0.01) -> Mesh:
    """Drop small pieces, orient each piece consistently and outward; add vertex normals.

    Parameters
    ----------
    v : (V, 3) float array
        Vertices, mm.
    t : (T, 3) integer array
        Triangles, in any orientation.
    colors : (V, 3) uint8 array or None
        Vertex colours.
    reference : PointCloud
        The points meshed: each connected piece is turned so that its vertex
        normals agree, on the whole, with the normals of the nearest points
        (when the cloud has normals).
    min_piece : float
        Pieces with fewer triangles than this fraction of the largest are dropped.

    Returns
    -------
    Mesh
        With area-weighted unit vertex normals; empty when ``t`` is.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    o3d = open3d()
    attrs = {} if colors is None else {"colors": colors}
    if len(t) == 0:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    e = directed_edges(t)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, label = connected_components(graph, directed=False)
    piece = label[t[:, 0]]
    sizes = np.bincount(piece)
    t = t[sizes[piece] >= min_piece * sizes.max()]
    v, t, attrs = drop_unused(v, t, attrs)
    with quiet():
        legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                           o3d.utility.Vector3iVector(t.astype(np.int32)))
        legacy.orient_triangles()  # consistent within each piece (where orientable)
    t = np.asarray(legacy.triangles, dtype=np.int64).copy()
    # Outward: each piece's vertex normals should agree with the nearest points' normals.
    normals = _vertex_normals(v, t)
    if reference.normals is not None and len(reference):
        from scipy.spatial import cKDTree  # not at the top: it costs the CLI 0.3 s
        _, near = cKDTree(reference.points).query(v)
        agree = np.einsum("ij,ij->i", normals, reference.normals[near])
        e = directed_edges(t)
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
