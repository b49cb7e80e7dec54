"""Objects to scan: built-in shapes and user meshes, placed on the turntable.

Every object is returned in the turntable frame (millimetres, z up) at table
angle 0: its bounding-box centre (x, y) on the rotation axis and its lowest
point on the table top (z = 0), unrotated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from scanner.errors import InputError
from sim.materials import Material

__all__ = ["BUILTIN_OBJECTS", "SimObject", "albedo", "load_object", "parse_pose", "turn_object"]


@dataclass(frozen=True)
class SimObject:
    """A placed object mesh.

    Parameters
    ----------
    name : str
        Built-in name or file path.
    vertices : (V, 3) float64 array
        Millimetres, turntable frame at angle 0.
    triangles : (T, 3) int32 array
        Vertex indices, counterclockwise seen from outside.
    texture : callable or None
        Surface colour ``texture(points, footprint_mm) -> (N, 3)`` linear RGB, for
        points (N, 3) in this frame and the size (N,) in mm of the patch of
        surface one pixel sees there (so a texture can be filtered, not aliased);
        ``None`` for the procedural :func:`albedo`.
    materials : tuple of Material
        The object's materials (:mod:`sim.materials`); one for the whole object
        unless ``part`` says which surface point has which.
    part : callable or None
        ``part(points) -> (N,) int``: index into ``materials`` of each surface
        point (N, 3) in this frame; ``None``: ``materials[0]`` everywhere.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    texture: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    materials: tuple[Material, ...] = (Material(),)
    part: Callable[[np.ndarray], np.ndarray] | None = None

    def material_index(self, points: np.ndarray) -> np.ndarray:
        """Index (N,) int8 into :attr:`materials` of surface points (N, 3) in this frame."""
        if self.part is None or len(self.materials) == 1:
            return np.zeros(len(points), np.int8)
        idx = np.asarray(self.part(points))
        if idx.shape != (len(points),) or idx.min(initial=0) < 0 \
                or idx.max(initial=0) >= len(self.materials):
            raise ValueError(f"object {self.name!r}: part() must give one index in "
                             f"0..{len(self.materials) - 1} per point")
        return idx.astype(np.int8)

    def colour(self, points: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        """Linear RGB albedo (N, 3) at surface points (N, 3) seen with pixel footprints (N,) mm."""
        if self.texture is None:
            return albedo(points)
        return self.texture(points, footprint_mm)

    def legacy_mesh(self) -> o3d.geometry.TriangleMesh:
        """The mesh as an Open3D legacy ``TriangleMesh`` (with vertex normals)."""
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles)
        )
        mesh.compute_vertex_normals()
        return mesh

    def tensor_mesh(self) -> o3d.t.geometry.TriangleMesh:
        """The mesh as an Open3D tensor mesh (float32), for ray casting."""
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
        return mesh

    def sample_surface(self, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Points spread uniformly by area over the surface.

        Returns
        -------
        points : (count, 3) array
            Millimetres.
        normals : (count, 3) array
            Unit outward face normals.
        """
        tri = self.vertices[self.triangles]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        face = rng.choice(len(tri), size=count, p=area / area.sum())
        r1 = np.sqrt(rng.random(count))
        r2 = rng.random(count)
        t = tri[face]
        pts = (
            (1 - r1)[:, None] * t[:, 0]
            + (r1 * (1 - r2))[:, None] * t[:, 1]
            + (r1 * r2)[:, None] * t[:, 2]
        )
        length = np.linalg.norm(cross[face], axis=1, keepdims=True)
        normals = cross[face] / np.maximum(length, 1e-12)
        return pts, normals

    @property
    def extent(self) -> np.ndarray:
        """Bounding-box size (3,) in millimetres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)


def place_on_table(vertices: np.ndarray) -> np.ndarray:
    """Shift vertices so the bbox centre (x, y) is on the axis and the lowest point at z = 0."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return vertices + shift


def _grid_surface(rings: np.ndarray, closed_bottom: bool = True, closed_top: bool = True):
    """Triangulate stacked closed rings (L, K, 3) into a watertight mesh with fan caps."""
    n_levels, k, _ = rings.shape
    verts = [rings.reshape(-1, 3)]
    tris = []
    idx = np.arange(n_levels * k).reshape(n_levels, k)
    a = idx[:-1, :]
    b = np.roll(idx[:-1, :], -1, axis=1)
    c = idx[1:, :]
    d = np.roll(idx[1:, :], -1, axis=1)
    tris.append(np.stack([a, b, d], axis=-1).reshape(-1, 3))
    tris.append(np.stack([a, d, c], axis=-1).reshape(-1, 3))
    next_index = n_levels * k
    if closed_bottom:
        centre = rings[0].mean(axis=0)
        verts.append(centre[None])
        ring = idx[0]
        tris.append(np.stack([np.full(k, next_index), np.roll(ring, -1), ring], axis=1))
        next_index += 1
    if closed_top:
        centre = rings[-1].mean(axis=0)
        verts.append(centre[None])
        ring = idx[-1]
        tris.append(np.stack([np.full(k, next_index), ring, np.roll(ring, -1)], axis=1))
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def _lathe(radius: Callable[[np.ndarray, np.ndarray], np.ndarray], height: float,
           n_z: int = 160, n_phi: int = 360):
    z = np.linspace(0.0, height, n_z)
    phi = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = radius(zz, pp)
    rings = np.stack([r * np.cos(pp), r * np.sin(pp), zz], axis=-1)
    return _grid_surface(rings)


def _vase():
    """A fluted vase: round belly, concave neck, flared lip, eight flutes, sharp rim and base."""
    def radius(z: np.ndarray, phi: np.ndarray) -> np.ndarray:
        s = z / 110.0
        profile = 30.0 + 16.0 * np.sin(np.pi * (0.15 + 1.1 * s)) - 10.0 * s + 12.0 * s**8
        return profile + 2.0 * np.cos(8.0 * phi)
    return _lathe(radius, 110.0)


def _star():
    """A twisted six-point star prism: deep concave notches and sharp vertical edges."""
    points = 6
    n_levels = 80
    height = 80.0
    angles = np.arange(2 * points) * np.pi / points
    radii = np.where(np.arange(2 * points) % 2 == 0, 50.0, 24.0)
    rings = []
    for z in np.linspace(0.0, height, n_levels):
        twist = np.deg2rad(40.0) * z / height
        rings.append(np.stack([radii * np.cos(angles + twist), radii * np.sin(angles + twist),
                               np.full_like(radii, z)], axis=1))
    # Subdivide each ring edge so the side faces are not huge slivers.
    rings_arr = np.stack(rings)
    fine = []
    for j in range(rings_arr.shape[1]):
        p0 = rings_arr[:, j]
        p1 = rings_arr[:, (j + 1) % rings_arr.shape[1]]
        for t in np.linspace(0.0, 1.0, 12, endpoint=False):
            fine.append(p0 + t * (p1 - p0))
    return _grid_surface(np.stack(fine, axis=1))


def _sphere():
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=45.0, resolution=80)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _cube():
    mesh = o3d.geometry.TriangleMesh.create_box(70.0, 70.0, 70.0)
    mesh = mesh.subdivide_midpoint(4)
    # Turned 30 degrees so no face starts square to the camera.
    mesh.rotate(mesh.get_rotation_matrix_from_xyz((0.0, 0.0, np.deg2rad(30.0))), center=(0, 0, 0))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _cylinder():
    return _lathe(lambda z, phi: np.full_like(z, 40.0), 90.0, n_z=40)


def _cone():
    """A truncated cone: a cylinder that scans as a cone is a classic calibration error."""
    return _lathe(lambda z, phi: 45.0 - 0.3 * z, 90.0, n_z=40)


def _block():
    """A 60 x 40 x 30 mm block with a boss on top and a knob on one side: no symmetry at all,
    so two poses of it register to one answer (the vase and the star turn into themselves)."""
    block = o3d.geometry.TriangleMesh.create_box(60.0, 40.0, 30.0).subdivide_midpoint(3)
    block.translate((-30.0, -20.0, 0.0))
    boss = o3d.geometry.TriangleMesh.create_cylinder(radius=8.0, height=20.0, resolution=48,
                                                     split=4)
    boss.translate((14.0, 7.0, 38.0))
    knob = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=30)
    knob.translate((-30.0, -6.0, 15.0))
    mesh = block + boss + knob
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


BUILTIN_OBJECTS: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
    "vase": _vase,
    "star": _star,
    "cube": _cube,
    "sphere": _sphere,
    "cylinder": _cylinder,
    "cone": _cone,
    "block": _block,
}


def parse_pose(text: str) -> np.ndarray:
    """The rotation of ``--sim-pose``: turns about the table's axes, applied left to right.

    Parameters
    ----------
    text : str
        Comma-separated turns ``AXIS DEGREES``, e.g. ``"x90"`` (laid on its
        side) or ``"x90,z30"``; AXIS is x, y or z.

    Returns
    -------
    (3, 3) array
        The rotation matrix.

    Raises
    ------
    InputError
        Naming the part that is not a turn.
    """
    rot = np.eye(3)
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        axis, deg = part[:1].lower(), part[1:]
        try:
            angle = np.deg2rad(float(deg))
        except ValueError:
            angle = float("nan")
        if axis not in ("x", "y", "z") or not np.isfinite(angle):
            raise InputError(f"object pose {text!r}: {part!r} is not a turn such as x90 "
                             "(axis x, y or z, then degrees)")
        c, s = np.cos(angle), np.sin(angle)
        i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
        step = np.eye(3)
        step[i, i] = step[j, j] = c
        step[i, j], step[j, i] = -s, s
        rot = step @ rot
    return rot


def turn_object(obj: SimObject, rotation: np.ndarray) -> tuple[SimObject, np.ndarray]:
    """The object turned and placed on the table again (a second pose of the same object).

    Parameters
    ----------
    obj : SimObject
        As placed by :func:`load_object`.
    rotation : (3, 3) array
        Rotation about the origin, e.g. from :func:`parse_pose`.

    Returns
    -------
    turned : SimObject
        Its vertices rotated, then re-centred on the axis with the lowest point at z = 0;
        its colours turn with it.
    transform : (4, 4) array
        ``p_turned = transform @ p_obj`` (homogeneous): the true pose of the
        second scan relative to the first, for registration.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9):
        raise ValueError(f"rotation must be a (3, 3) rotation matrix, got {rotation.shape}")
    rotated = obj.vertices @ rotation.T
    placed = place_on_table(rotated)
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = placed[0] - rotated[0]
    shift = transform[:3, 3]

    def texture(points: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        # The paint stays on the body: look the colour up where the point was before the turn.
        return obj.colour((points - shift) @ rotation, footprint_mm)

    def part(points: np.ndarray) -> np.ndarray:
        return obj.material_index((points - shift) @ rotation)

    return SimObject(obj.name, placed, obj.triangles, texture, obj.materials,
                     None if obj.part is None else part), transform


def load_object(name_or_path: str) -> SimObject:
    """A built-in object by name, or a mesh file (STL, OBJ, PLY) in millimetres.

    Raises
    ------
    InputError
        For an unknown name, a missing or unreadable file, or a mesh without triangles.
    """
    if name_or_path in BUILTIN_OBJECTS:
        verts, tris = BUILTIN_OBJECTS[name_or_path]()
        return SimObject(name_or_path, place_on_table(np.asarray(verts, np.float64)),
                         np.asarray(tris, np.int32))
    path = Path(name_or_path)
    known = ", ".join(BUILTIN_OBJECTS)
    if path.suffix.lower() not in (".stl", ".obj", ".ply", ".off", ".gltf", ".glb"):
        raise InputError(
            f"object {name_or_path!r} is neither a built-in ({known}) nor a mesh file "
            "(.stl, .obj, .ply)"
        )
    if not path.is_file():
        raise InputError(f"object file {path} does not exist")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"object file {path} holds no triangles (not a mesh, or unreadable)")
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(verts)):
        raise InputError(f"object file {path} has non-finite vertex coordinates")
    size = verts.max(axis=0) - verts.min(axis=0)
    if size.max() > 400.0 or size.max() < 1.0:
        raise InputError(
            f"object file {path} is {size.max():.3g} units across; expected millimetres "
            "(1 to 400 mm fits the turntable)"
        )
    return SimObject(str(path), place_on_table(verts), np.asarray(mesh.triangles, np.int32))


def albedo(points: np.ndarray) -> np.ndarray:
    """Procedural surface colour of an object, linear RGB in [0.2, 0.9].

    Smooth bands (about 25 mm period) in position, so colour capture can be
    checked and the texture gradient across a laser stripe stays small.

    Parameters
    ----------
    points : (N, 3) array
        Surface points in the object frame, millimetres.

    Returns
    -------
    (N, 3) float32 array
        Linear RGB albedo.
    """
    p = np.asarray(points, dtype=np.float32)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ang = np.arctan2(y, x)
    r = 0.55 + 0.3 * np.sin(z * (2 * np.pi / 25.0))
    g = 0.55 + 0.3 * np.sin(ang * 3.0 + z * 0.05)
    b = 0.5 + 0.25 * np.cos(z * (2 * np.pi / 40.0) + ang)
    return np.stack([r, g, b], axis=1).astype(np.float32)
