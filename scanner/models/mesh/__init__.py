"""Surfaces from point clouds: the :class:`Mesh` type and the reconstruction methods.

Everything works in the turntable frame of :mod:`scanner.models.cloud`
(millimetres, origin at the centre of the table top, z up).  The functions
take and return plain containers (:class:`~scanner.models.cloud.PointCloud`,
:class:`Mesh`) and never modify their inputs.  Open3D is imported on first use
(:mod:`scanner.models.o3d`); nothing here needs a GPU or a display.

Where things are
----------------
``core``
    :class:`Mesh` (area, volume, watertightness), :func:`simplify`, and the
    topology helpers (:func:`~scanner.models.mesh.core.directed_edges`,
    :func:`~scanner.models.mesh.core.self_intersections`).
``repair``
    What every method shares: checking and orienting the input, merging
    vertices and dropping bad triangles, closing holes, turning the pieces
    outward (:mod:`scanner.models.mesh.repair`).
``poisson``, ``ball_pivot``
    One module per reconstruction method, each a function
    ``(cloud, **options) -> Mesh``.

A new reconstruction method goes in a module of its own here, built from the
steps in ``repair``, and is added to :data:`MESH_METHODS`.  Cleaning a cloud
before meshing is :func:`scanner.models.cloud.clean`; mesh files are
:mod:`scanner.io.mesh_files`; the mesh preview is
:func:`scanner.report.preview.render_mesh_preview`.
"""

from __future__ import annotations

from collections.abc import Callable

from scanner.models.mesh.ball_pivot import ball_pivot_mesh
from scanner.models.mesh.core import Mesh, simplify
from scanner.models.mesh.poisson import poisson_mesh

__all__ = ["MESH_METHODS", "Mesh", "ball_pivot_mesh", "poisson_mesh", "simplify"]

MESH_METHODS: dict[str, Callable[..., Mesh]] = {
    "poisson": poisson_mesh,
    "ball": ball_pivot_mesh,
}
"""Reconstruction methods by the name ``--method`` takes: each ``f(cloud, **options) -> Mesh``."""
