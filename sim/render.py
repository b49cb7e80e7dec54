"""Ray-cast rendering of the simulated scanner (Open3D ``RaycastingScene``, CPU).

The table and object stay fixed in the object frame; a table angle is applied
by rotating the camera rays and the lasers the other way, so the scene is
built once.  Geometry (one ray per pixel centre) is cached per angle, so the
laser-off frame and each laser frame at one step share a single cast.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from scanner.geometry import rotation_z
from sim.objects import SimObject
from sim.rig import Rig

__all__ = ["Renderer"]



@dataclass
class _Geometry:
    """The view at one angle, one row per pixel (flat index ``v * width + u``)."""

    angle: float
    points: np.ndarray  # (H*W, 3) hit points, turntable (world) frame at this angle, mm
    normals: np.ndarray  # (H*W, 3) unit normals facing the camera, world frame
    albedo: np.ndarray  # (H*W, 3) linear RGB
    base: np.ndarray  # (H*W, 3) linear radiance under ambient and room light
    electrons: np.ndarray | None = None  # (H, W, 3) BGR blurred signal of ``base``, electrons
    noise_sd: np.ndarray | None = None  # (H, W, 3) its shot + read noise sigma, electrons


class Renderer:
    """Renders the camera's view of the rig at a table angle with lasers on or off.

    Parameters
    ----------
    rig : Rig
        Camera, lasers, optics, table.
    obj : SimObject
        The object on the table (turntable frame at angle 0).
    seed : int
        Seed of the camera noise.
    """

    def __init__(self, rig: Rig, obj: SimObject, *, seed: int = 0) -> None:
        self.rig = rig
        self._rng = np.random.default_rng(seed)
        w, h = rig.camera.size
        self._shape = (h, w)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_cam = rig.camera.pixel_to_ray(np.stack([u.ravel(), v.ravel()], axis=1))
        cam_to_table = rig.table_to_camera.inverse()
        self._dirs = cam_to_table.apply_vectors(rays_cam).astype(np.float32)
        self._eye = cam_to_table.translation.astype(np.float32)
        table = o3d.geometry.TriangleMesh.create_cylinder(
            radius=rig.table_radius_mm, height=rig.table_thickness_mm, resolution=240, split=1
        )
        table.translate((0.0, 0.0, -rig.table_thickness_mm / 2))
        self._table_mesh = o3d.t.geometry.TriangleMesh.from_legacy(table)
        self.rays_cast = 0
        self._init_table(self._table_mesh)
        self._table_shown = self._table
        self._table_hidden = _Geometry(float("nan"), np.full(self._dirs.shape, 1e6, np.float32),
                                       np.zeros(self._dirs.shape, np.float32),
                                       np.zeros(self._dirs.shape, np.float32),
                                       np.full(self._dirs.shape, 0.01, np.float32))
        self._table_t_shown = self._table_t
        self.set_object(obj)
        # A bank of standard normals read at random offsets: as good as fresh noise for a
        # camera model and 10x cheaper than drawing 3.7 million numbers per frame.
        n = h * w * 3
        self._noise_bank = self._rng.standard_normal(2 * n + 1, dtype=np.float32)

    def set_object(self, obj: SimObject, *, table: bool = True) -> None:
        """Put ``obj`` in the scene in place of the current object.

        Parameters
        ----------
        obj : SimObject
            The new object, in the object frame (turntable frame at angle 0); it
            may be anywhere, not only on the table (a board held up to the camera).
        table : bool
            Whether the turntable is in view (hidden: a dim backdrop instead).
        """
        self.obj = obj
        self._table = self._table_shown if table else self._table_hidden
        self._table_t = (self._table_t_shown if table
                         else np.full_like(self._table_t_shown, np.inf))
        # Shadow rays need the whole scene; the object alone is cast per angle.
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(obj.tensor_mesh())
        if table:
            self.scene.add_triangles(self._table_mesh)
        self._object_scene = o3d.t.geometry.RaycastingScene()
        self._object_scene.add_triangles(obj.tensor_mesh())
        self._init_object_region()
        self._geom: _Geometry | None = None

    def _cast(self, scene: o3d.t.geometry.RaycastingScene, eye: np.ndarray, dirs: np.ndarray):
        rays = np.empty((dirs.shape[0], 6), np.float32)
        rays[:, :3] = eye
        rays[:, 3:] = dirs
        self.rays_cast += rays.shape[0]
        return scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)

    def _init_table(self, table_t: o3d.t.geometry.TriangleMesh) -> None:
        # The disc is symmetric about the axis (rings depend on radius only), so its view
        # does not change with the angle: cast it once.
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(table_t)
        ans = self._cast(scene, self._eye, self._dirs)
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        self._table_t = np.where(hit, t, np.inf).astype(np.float32)
        normals = ans["primitive_normals"].numpy()
        flip = np.einsum("ij,ij->i", normals, self._dirs) > 0
        normals[flip] *= -1
        normals[~hit] = 0.0
        # Pixels that see nothing get a point far away, so no laser plane comes near them.
        points = np.full(self._dirs.shape, 1e6, np.float32)
        points[hit] = self._eye + self._dirs[hit] * t[hit, None]
        ring = 0.22 + 0.04 * np.cos(np.hypot(points[:, 0], points[:, 1]) * (2 * np.pi / 12.0))
        # The table: dark grey with faint rings, so it reads as a turntable in a picture.
        alb = np.where(hit, ring, 0.0).astype(np.float32)[:, None].repeat(3, axis=1)
        base = self._shade(alb, normals)
        base[~hit] = 0.01  # a dim backdrop
        self._table = _Geometry(float("nan"), points, normals, alb, base)

    def _shade(self, alb: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Radiance (N, 3) of albedo (N, 3) under ambient and room light, world normals (N, 3)."""
        optics = self.rig.optics
        light = np.array([0.35, -0.45, 0.82], np.float32)
        light /= np.linalg.norm(light)
        shade = optics.ambient + optics.room_light * np.clip(normals @ light, 0.0, None)
        return (alb * shade[:, None]).astype(np.float32)

    def _init_object_region(self) -> None:
        # Pixels whose rays can meet the object at some angle: those that cross the
        # cylinder swept by the object's bounding box.
        v = self.obj.vertices
        radius = float(np.hypot(v[:, 0], v[:, 1]).max()) + 1.0
        top = float(v[:, 2].max()) + 1.0
        bottom = min(float(v[:, 2].min()) - 1.0, -1.0)
        eye = self._eye.astype(np.float64)
        if np.hypot(eye[0], eye[1]) < radius + 1.0 and bottom - 1.0 < eye[2] < top + 1.0:
            # The camera is inside the swept cylinder (an object held up to it): cast all.
            self._object_pixels = np.arange(self._dirs.shape[0])
            return
        cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=top - bottom + 2.0,
                                                        resolution=180, split=1)
        cyl.translate((0.0, 0.0, (top + bottom) / 2.0))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(cyl))
        t = self._cast(scene, self._eye, self._dirs)["t_hit"].numpy()
        self._object_pixels = np.flatnonzero(np.isfinite(t))

    # -- geometry -----------------------------------------------------------------------------

    def geometry(self, angle_deg: float) -> _Geometry:
        """Ray-cast the view at ``angle_deg`` (cached for the last angle)."""
        if self._geom is not None and self._geom.angle == angle_deg:
            return self._geom
        rot = rotation_z(angle_deg).astype(np.float32)  # object frame -> world
        cand = self._object_pixels
        dirs_obj = self._dirs[cand] @ rot  # = rot.T @ d for each row
        ans = self._cast(self._object_scene, rot.T @ self._eye, dirs_obj)
        t_obj = ans["t_hit"].numpy()
        in_front = np.isfinite(t_obj) & (t_obj < self._table_t[cand])
        pix = cand[in_front]
        points = self._table.points.copy()
        normals = self._table.normals.copy()
        alb = self._table.albedo.copy()
        base = self._table.base.copy()
        p_obj = self._eye + self._dirs[pix] * t_obj[in_front, None]
        n_obj = ans["primitive_normals"].numpy()[in_front] @ rot.T
        flip = np.einsum("ij,ij->i", n_obj, self._dirs[pix]) > 0
        n_obj[flip] *= -1  # face the camera whatever the mesh's winding
        # The pixel's footprint on the surface, mm: lets a texture filter instead of alias.
        cos_view = np.abs(np.einsum("ij,ij->i", n_obj, self._dirs[pix]))
        footprint = t_obj[in_front] / (self.rig.camera.matrix[0, 0] * np.maximum(cos_view, 0.05))
        a_obj = self.obj.colour(p_obj @ rot, footprint)  # the texture is fixed to the object
        points[pix] = p_obj
        normals[pix] = n_obj
        alb[pix] = a_obj
        base[pix] = self._shade(a_obj, n_obj)
        self._geom = _Geometry(angle_deg, points, normals, alb, base)
        return self._geom

    # -- images -------------------------------------------------------------------------------

    def laser_irradiance(self, geom: _Geometry, laser_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance of one laser on the hit points, with the shadow test.

        Returns
        -------
        sel : (K,) int array
            Flat pixel indices of the points the laser reaches.
        irradiance : (K,) float32 array
            Linear irradiance at those points.
        """
        las = self.rig.lasers[laser_index]
        normal = las.plane.normal.astype(np.float32)
        origin = las.origin.astype(np.float32)
        dist = geom.points @ normal - np.float32(las.plane.distance)
        sigma = las.sigma_mm
        sel = np.flatnonzero(np.abs(dist) < 5.0 * sigma)
        if sel.size == 0:
            return sel, np.zeros(0, np.float32)
        p = geom.points[sel]
        n = geom.normals[sel]
        to_laser = origin - p
        r = np.linalg.norm(to_laser, axis=1)
        to_laser /= r[:, None]
        cos_i = np.einsum("ij,ij->i", n, to_laser)
        front = cos_i > 0
        sel, p, n, to_laser, r, cos_i = sel[front], p[front], n[front], to_laser[front], r[front], \
            cos_i[front]
        if sel.size == 0:
            return sel, np.zeros(0, np.float32)
        # Shadow rays, in the object frame where the scene lives.
        rot = rotation_z(geom.angle).astype(np.float32)
        rays = np.concatenate([(p + n * 0.02) @ rot, to_laser @ rot], axis=1).astype(np.float32)
        hidden = self.scene.test_occlusions(
            o3d.core.Tensor(rays), tnear=0.0, tfar=float("inf"), nthreads=0
        ).numpy()
        # test_occlusions has one tfar for all rays: compare against each ray's own length.
        if hidden.any():
            ans = self.scene.cast_rays(o3d.core.Tensor(rays[hidden]), nthreads=0)
            hit_t = ans["t_hit"].numpy()
            still = hit_t < (r[hidden] - 0.05)
            hidden_idx = np.flatnonzero(hidden)
            hidden[:] = False
            hidden[hidden_idx[still]] = True
        lit = ~hidden
        d = dist[sel[lit]]
        irr = (las.power * (300.0 / r[lit]) ** 2 * cos_i[lit]
               * np.exp(-0.5 * (d / sigma) ** 2)).astype(np.float32)
        return sel[lit], irr

    def render(self, angle_deg: float, lasers_on: Sequence[bool] = ()) -> np.ndarray:
        """A camera frame.

        Parameters
        ----------
        angle_deg : float
            Table angle, degrees.
        lasers_on : sequence of bool
            Power state indexed by firmware laser output; outputs without a
            simulated laser are ignored.

        Returns
        -------
        (H, W, 3) uint8 array
            BGR image, gamma-encoded, with blur and noise.
        """
        geom = self.geometry(angle_deg)
        h, w = self._shape
        optics = self.rig.optics
        gain = optics.exposure * optics.full_well
        if geom.electrons is None:
            # The ambient image is shared by every frame at this angle; blur is linear, so
            # the lasers' light is blurred and added separately, only where it falls.
            img = cv2.cvtColor(geom.base.reshape(h, w, 3), cv2.COLOR_RGB2BGR)
            if optics.blur_sigma_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), optics.blur_sigma_px)
            geom.electrons = cv2.multiply(img, gain)
            geom.noise_sd = cv2.sqrt(cv2.add(cv2.max(geom.electrons, 0.0),
                                             optics.read_noise ** 2))
        electrons = geom.electrons
        noise_sd = geom.noise_sd
        sels, lights = [], []
        for i, las in enumerate(self.rig.lasers):
            if las.output < len(lasers_on) and lasers_on[las.output]:
                sel, irr = self.laser_irradiance(geom, i)
                sels.append(sel)
                lights.append(geom.albedo[sel] * irr[:, None] * las.color.astype(np.float32))
        if sels and sum(len(x) for x in sels):
            sel = np.concatenate(sels)
            light = np.concatenate(lights)
            pad = int(np.ceil(4 * optics.blur_sigma_px)) + 1
            v, u = np.divmod(sel, w)
            v0, v1 = max(v.min() - pad, 0), min(v.max() + pad + 1, h)
            u0, u1 = max(u.min() - pad, 0), min(u.max() + pad + 1, w)
            patch = np.zeros((v1 - v0, u1 - u0, 3), np.float32)
            np.add.at(patch, (v - v0, u - u0), light[:, ::-1])  # RGB -> BGR
            if optics.blur_sigma_px > 0:
                patch = cv2.GaussianBlur(patch, (0, 0), optics.blur_sigma_px)
            electrons = electrons.copy()
            noise_sd = noise_sd.copy()
            roi = electrons[v0:v1, u0:u1]
            roi += patch * np.float32(gain)
            noise_sd[v0:v1, u0:u1] = cv2.sqrt(cv2.add(cv2.max(roi, 0.0),
                                                      optics.read_noise ** 2))
        return self._encode(electrons, noise_sd)

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """Turn linear radiance (H, W, 3) RGB into an 8-bit BGR frame (blur, noise, gamma)."""
        optics = self.rig.optics
        img = cv2.cvtColor(radiance, cv2.COLOR_RGB2BGR)
        if optics.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), optics.blur_sigma_px)
        electrons = cv2.multiply(img, optics.exposure * optics.full_well)
        sd = cv2.sqrt(cv2.add(cv2.max(electrons, 0.0), optics.read_noise ** 2))
        return self._encode(electrons, sd)

    def _encode(self, electrons: np.ndarray, noise_sd: np.ndarray) -> np.ndarray:
        """Add noise to a BGR signal (H, W, 3) in electrons, saturate, gamma-encode to uint8."""
        optics = self.rig.optics
        if optics.noise:
            # Shot noise (variance = signal) and read noise, as one Gaussian.
            n = electrons.size
            start = int(self._rng.integers(0, self._noise_bank.size - n))
            noise = self._noise_bank[start:start + n].reshape(electrons.shape)
            electrons = cv2.add(electrons, cv2.multiply(noise_sd, noise))
        level = cv2.max(cv2.multiply(electrons, 1.0 / optics.full_well), 0.0)
        encoded = cv2.pow(level, 1.0 / optics.gamma)
        # Saturates at 255 like a sensor at full well; rounds to the nearest level.
        return cv2.convertScaleAbs(encoded, alpha=255.0)
