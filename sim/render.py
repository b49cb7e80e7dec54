"""Ray-cast rendering of the simulated scanner (Open3D ``RaycastingScene``, CPU).

The table and object stay fixed in the object frame; a table angle is applied
by rotating the camera rays and the lasers the other way, so the scene is
built once.  Geometry (one ray per pixel centre) is cached per angle, so the
laser-off frame and each laser frame at one step share a single cast.

A projector (:class:`sim.projector.ProjectorSpec`) lights the scene with a
pattern: each hit point is projected into the pattern (distortion included),
shadow-tested toward the projector centre, and gets the defocused pattern's
light there.  Everything but the pattern lookup is cached per angle too, so a
whole structured-light sequence at one angle casts its shadow rays once.  The
pattern is point-sampled at each pixel's centre ray (as the lasers' Gaussian
is), then blurred with the camera's optics like every other light.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import cv2
import numpy as np
import open3d as o3d

from scanner.processing.geometry import rotation_z
from sim import webcam
from sim.laser_light import LaserLight
from sim.materials import Material, blinn_phong
from sim.objects import SimObject
from sim.projector import ProjectorSpec
from sim.rig import Rig
from sim.view import ProjectorLight, ViewGeometry

__all__ = ["Renderer"]

_REMAP_COLS = 1024  # cv2.remap maps must be < 32767 on each side: K points as rows of this


class Renderer(LaserLight):
    """Renders the camera's view of the rig at a table angle, lasers on or off, a pattern shown.

    Parameters
    ----------
    rig : Rig
        Camera, lasers, optics, table.
    obj : SimObject
        The object on the table (turntable frame at angle 0).
    seed : int
        Seed of the camera noise.  The noise of a :meth:`render` frame is a pure
        function of the seed and what is in view (scene, angle, lasers, pattern),
        not of how many frames came before, so a scan resumed after a crash sees
        the same frames as one that ran through.
    projector : ProjectorSpec or None
        The projector whose patterns :meth:`render` shows (default ``rig.projector``).
    """

    def __init__(self, rig: Rig, obj: SimObject, *, seed: int = 0,
                 projector: ProjectorSpec | None = None) -> None:
        self.rig = rig
        self.projector = projector if projector is not None else rig.projector
        self._field: tuple[ProjectorSpec, tuple[float, float, float, float]] | None = None
        self._rng = np.random.default_rng(seed)
        self._seed = int(seed)
        self._scene_version = 0
        w, h = rig.camera.size
        self._shape = (h, w)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_cam = rig.camera.pixel_to_ray(np.stack([u.ravel(), v.ravel()], axis=1))
        # Distance along the optical axis per unit ray length (defocus needs depth).
        self._axial = (rays_cam[:, 2] / np.linalg.norm(rays_cam, axis=1)).astype(np.float32)
        self._vignette = (webcam.vignetting(rays_cam, (h, w)) if rig.optics.vignetting
                          else None)
        cam_to_table = rig.table_to_camera.inverse()
        self._dirs = cam_to_table.apply_vectors(rays_cam).astype(np.float32)
        self._eye = cam_to_table.translation.astype(np.float32)
        table = o3d.geometry.TriangleMesh.create_cylinder(
            radius=rig.table_radius_mm, height=rig.table_thickness_mm, resolution=240, split=1
        )
        table.translate((0.0, 0.0, -rig.table_thickness_mm / 2))
        self._table_mesh = o3d.t.geometry.TriangleMesh.from_legacy(table)
        self.rays_cast = 0
        self.shadow_rays_cast = 0  # the projector's (counted to check its per-angle cache)
        self._init_table(self._table_mesh)
        self._table_shown = self._table
        self._table_hidden = ViewGeometry(float("nan"), np.full(self._dirs.shape, 1e6, np.float32),
                                       np.zeros(self._dirs.shape, np.float32),
                                       np.zeros(self._dirs.shape, np.float32),
                                       np.full(self._dirs.shape, 0.01, np.float32),
                                       np.zeros(len(self._dirs), np.int8),
                                       np.full(len(self._dirs), np.inf, np.float32))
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
        #: Index 0 is the table (and the backdrop), 1.. the object's materials.
        self.materials: tuple[Material, ...] = (self.rig.table_material, *obj.materials)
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
        self._geom: ViewGeometry | None = None
        self._scene_version = getattr(self, "_scene_version", 0) + 1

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
        table_mat = self.rig.table_material
        alb *= np.float32(table_mat.albedo_scale)
        base = self._shade(alb, normals, dirs=self._dirs if table_mat.glossy else None,
                           material=table_mat)
        base[~hit] = 0.01  # a dim backdrop
        depth = np.where(hit, t * self._axial, np.inf).astype(np.float32)
        self._table = ViewGeometry(float("nan"), points, normals, alb, base,
                                np.zeros(len(points), np.int8), depth)

    def _shade(self, alb: np.ndarray, normals: np.ndarray, *, dirs: np.ndarray | None = None,
               material: Material | None = None, index: np.ndarray | None = None) -> np.ndarray:
        """Radiance (N, 3) of albedo (N, 3) under ambient and room light, world normals (N, 3).

        With ``dirs`` (N, 3) (the camera rays) and a glossy ``material`` -- or
        per-point ``index`` into :attr:`materials` -- the lamp's highlight is added.
        """
        optics = self.rig.optics
        light = np.array([0.35, -0.45, 0.82], np.float32)
        light /= np.linalg.norm(light)
        shade = optics.ambient + optics.room_light * np.clip(normals @ light, 0.0, None)
        out = (alb * shade[:, None]).astype(np.float32)
        if dirs is None:
            return out
        ks, shin = self._gloss(len(alb), material, index)
        glossy = np.flatnonzero(ks > 0)
        if glossy.size:
            to_eye = -dirs[glossy] / np.linalg.norm(dirs[glossy], axis=1, keepdims=True)
            lobe = np.zeros(glossy.size, np.float32)
            for sh in np.unique(shin[glossy]):
                k = shin[glossy] == sh
                lobe[k] = blinn_phong(normals[glossy][k], np.broadcast_to(light, (k.sum(), 3)),
                                      to_eye[k], float(sh))
            # Diffuse radiance here is albedo * irradiance (1/pi folded in): lobe * pi likewise.
            spec = ks[glossy] * np.pi * lobe * optics.room_light \
                * np.clip(normals[glossy] @ light, 0.0, None)
            out[glossy] += spec[:, None].astype(np.float32)
        return out

    def _gloss(self, n: int, material: Material | None,
               index: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Specular reflectance and shininess (n,) of one material or per-point indices."""
        if index is None:
            mat = material if material is not None else Material()
            return np.full(n, mat.specular, np.float32), np.full(n, mat.shininess, np.float32)
        ks = np.array([m.specular for m in self.materials], np.float32)[index]
        sh = np.array([m.shininess for m in self.materials], np.float32)[index]
        return ks, sh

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

    def geometry(self, angle_deg: float) -> ViewGeometry:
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
        mat = self._table.material.copy()
        depth = self._table.depth.copy()
        m_obj = (self.obj.material_index(p_obj @ rot) + 1).astype(np.int8)
        if any(m.albedo_scale != 1.0 for m in self.obj.materials):
            scale = np.array([m.albedo_scale for m in self.materials], np.float32)[m_obj]
            a_obj = a_obj * scale[:, None]
        glossy = any(m.glossy for m in self.obj.materials)
        points[pix] = p_obj
        normals[pix] = n_obj
        alb[pix] = a_obj
        base[pix] = self._shade(a_obj, n_obj, dirs=self._dirs[pix] if glossy else None,
                                index=m_obj)
        mat[pix] = m_obj
        depth[pix] = t_obj[in_front] * self._axial[pix]
        self._geom = ViewGeometry(angle_deg, points, normals, alb, base, mat, depth)
        return self._geom

    # -- images -------------------------------------------------------------------------------

    def _shadowed(self, angle_deg: float, p: np.ndarray, n: np.ndarray, to_light: np.ndarray,
                  r: np.ndarray) -> np.ndarray:
        """Which points (K, 3) world frame, normals (K, 3), see something on their way to a light.

        ``to_light`` (K, 3) are unit directions and ``r`` (K,) the distances, mm, to the light.
        Returns a (K,) bool array.
        """
        # Shadow rays, in the object frame where the scene lives.
        rot = rotation_z(angle_deg).astype(np.float32)
        rays = np.concatenate([(p + n * 0.02) @ rot, to_light @ rot], axis=1).astype(np.float32)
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
        return hidden

    def projector_light(self, geom: ViewGeometry) -> ProjectorLight:
        """Where the projector's light falls at one angle and how strong white is there.

        Computed once per angle (cached on ``geom``): projection of every hit point
        into the pattern, the shadow test toward the projector centre, and the
        Lambertian ``cos / r**2`` irradiance of a white pattern.

        Raises
        ------
        ValueError
            If the renderer has no projector.
        """
        spec = self.projector
        if geom.projector is not None and geom.projector.spec is spec:
            return geom.projector
        if spec is None:
            raise ValueError("this renderer has no projector (Rig.projector is None)")
        model = spec.model
        pw, ph = model.size
        centre = spec.pose.translation
        # Pixels that see nothing carry far points (1e6 mm) and zero normals: no light there.
        pts = geom.points
        # A cheap float32 pass first: in front of the projector and inside the lens's field
        # (the distortion polynomial folds points far outside it back into the image).
        to_frame = spec.pose.inverse().matrix[:3].astype(np.float32)  # world -> projector
        p_proj = cv2.transform(pts.reshape(-1, 1, 3), to_frame).reshape(-1, 3)
        z = p_proj[:, 2]
        x0, x1, y0, y1 = self._projector_field()
        with np.errstate(divide="ignore", invalid="ignore"):
            xn, yn = p_proj[:, 0] / z, p_proj[:, 1] / z
        idx = np.flatnonzero((z > 0) & (pts[:, 2] < 1e5) & (xn > x0) & (xn < x1)
                             & (yn > y0) & (yn < y1))
        p64 = pts[idx].astype(np.float64)
        to_proj = centre - p64
        r = np.linalg.norm(to_proj, axis=1)
        to_proj /= r[:, None]
        cos_i = np.einsum("ij,ij->i", geom.normals[idx].astype(np.float64), to_proj)
        # Exact projection in float64 (the ground truth the tests and decoders compare with).
        uv = model.project((p64 - centre) @ spec.pose.rotation)
        # Pattern pixels are unit squares centred on integers: the image spans -0.5 .. W - 0.5.
        ok = ((cos_i > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= pw - 0.5)
              & (uv[:, 1] >= -0.5) & (uv[:, 1] <= ph - 0.5))
        idx, uv, to_proj, r, cos_i = idx[ok], uv[ok], to_proj[ok], r[ok], cos_i[ok]
        self.shadow_rays_cast += idx.size
        lit = ~self._shadowed(geom.angle, pts[idx], geom.normals[idx],
                              to_proj.astype(np.float32), r)
        idx, uv, r, cos_i = idx[lit], uv[lit], r[lit], cos_i[lit]
        irr = spec.brightness * (300.0 / r) ** 2 * cos_i
        weight = (geom.albedo[idx][:, ::-1] * irr[:, None]).astype(np.float32)  # RGB -> BGR
        rows = -(-idx.size // _REMAP_COLS)
        maps = np.full((rows * _REMAP_COLS, 2), -1.0, np.float32)
        maps[:idx.size] = uv
        geom.projector = ProjectorLight(spec, idx, uv, maps.reshape(rows, _REMAP_COLS, 2),
                                         weight)
        return geom.projector

    def _projector_field(self) -> tuple[float, float, float, float]:
        """Bounds ``(x0, x1, y0, y1)`` of the projector's undistorted normalised field, padded."""
        if self._field is not None and self._field[0] is self.projector:
            return self._field[1]
        model = self.projector.model
        w, h = model.size
        t = np.linspace(0.0, 1.0, 65)
        one = np.ones_like(t)
        u, v = t * w - 0.5, t * h - 0.5  # along the image's outer edges
        border = np.concatenate([
            np.stack([-0.5 * one, v], 1), np.stack([(w - 0.5) * one, v], 1),
            np.stack([u, -0.5 * one], 1), np.stack([u, (h - 0.5) * one], 1)])
        xy = model.normalize(border)
        (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
        mx, my = 0.1 * (x1 - x0), 0.1 * (y1 - y0)
        box = (float(x0 - mx), float(x1 + mx), float(y0 - my), float(y1 + my))
        self._field = (self.projector, box)
        return box

    def projector_coordinates(self, angle_deg: float) -> np.ndarray:
        """Ground truth of structured light: the pattern pixel that lights each camera pixel.

        Parameters
        ----------
        angle_deg : float
            Table angle, degrees.

        Returns
        -------
        (H, W, 2) float64 array
            Projector ``(u, v)`` in pattern pixels (distortion included) of the
            surface point each camera pixel's centre ray meets; NaN where the
            projector does not light it (outside the pattern, facing away, shadowed).
        """
        geom = self.geometry(angle_deg)
        light = self.projector_light(geom)
        h, w = self._shape
        out = np.full((h * w, 2), np.nan)
        out[light.sel] = light.uv
        return out.reshape(h, w, 2)

    def pattern_emission(self, pattern: np.ndarray) -> np.ndarray:
        """The light a pattern sends out, as a fraction of white, before it meets the scene.

        Parameters
        ----------
        pattern : (Hp, Wp) or (Hp, Wp, 3) uint8 array
            Grey or BGR pattern, the projector's size.

        Returns
        -------
        (Hp, Wp) or (Hp, Wp, 3) float32 array
            ``black + (1 - black) * (v / 255) ** gamma``, defocused (Gaussian in
            pattern pixels; no light comes from outside the panel).
        """
        spec = self.projector
        if spec is None:
            raise ValueError("this renderer has no projector (Rig.projector is None)")
        img = np.asarray(pattern)
        pw, ph = spec.size
        if img.dtype != np.uint8 or img.shape[:2] != (ph, pw) or img.ndim not in (2, 3) \
                or (img.ndim == 3 and img.shape[2] != 3):
            raise ValueError(f"projector patterns are {pw}x{ph} uint8 (grey or BGR), "
                             f"got {img.shape} {img.dtype}")
        emitted = spec.emission_lut()[img]  # the panel's gamma acts per pixel, before defocus
        if spec.defocus_px > 0:
            emitted = cv2.GaussianBlur(emitted, (0, 0), spec.defocus_px,
                                       borderType=cv2.BORDER_CONSTANT)
        return emitted

    def render(self, angle_deg: float, lasers_on: Sequence[bool] = (),
               pattern: np.ndarray | None = None) -> np.ndarray:
        """A camera frame.

        Parameters
        ----------
        angle_deg : float
            Table angle, degrees.
        lasers_on : sequence of bool
            Power state indexed by firmware laser output; outputs without a
            simulated laser are ignored.
        pattern : (Hp, Wp) or (Hp, Wp, 3) uint8 array or None
            The projector's pattern (grey or BGR), or None for the projector off.

        Returns
        -------
        (H, W, 3) uint8 array
            BGR image, gamma-encoded, with blur and noise.

        Raises
        ------
        ValueError
            For a pattern without a projector, or of the wrong size or type.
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
            img = self._finish_optics(img, geom, (0, h, 0, w))
            geom.electrons = cv2.multiply(img, gain)
            geom.noise_sd = cv2.sqrt(cv2.add(cv2.max(geom.electrons, 0.0),
                                             optics.read_noise ** 2))
        electrons = geom.electrons
        noise_sd = geom.noise_sd
        if pattern is not None:
            electrons = self._add_pattern(geom, pattern, electrons)
            noise_sd = cv2.sqrt(cv2.add(cv2.max(electrons, 0.0), optics.read_noise ** 2))
        lit = [i for i, las in enumerate(self.rig.lasers)
               if las.output < len(lasers_on) and lasers_on[las.output]]
        if lit:
            electrons, noise_sd = self._add_lasers(geom, lit, electrons, noise_sd,
                                                   fresh=pattern is not None)
        key = zlib.crc32(np.array([angle_deg], np.float64).tobytes()
                         + bytes(bool(x) for x in lasers_on)
                         + (b"" if pattern is None else np.ascontiguousarray(pattern).tobytes()))
        return self._encode(electrons, noise_sd, key=(self._scene_version, key))

    def _add_pattern(self, geom: ViewGeometry, pattern: np.ndarray,
                     electrons: np.ndarray) -> np.ndarray:
        """``electrons`` (H, W, 3) plus the projector's light for ``pattern``, as a new array."""
        emitted = self.pattern_emission(pattern)
        light = self.projector_light(geom)
        h, w = self._shape
        optics = self.rig.optics
        k = light.sel.size
        radiance = np.zeros((h * w, 3), np.float32)
        if k:
            # Bilinear lookup at each hit point's pattern pixel (edge pixels reach their edge).
            sampled = cv2.remap(emitted, light.maps, None, cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
            sampled = sampled.reshape(-1, 1 if emitted.ndim == 2 else 3)[:k]
            radiance[light.sel] = light.weight * sampled
        img = radiance.reshape(h, w, 3)
        if optics.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), optics.blur_sigma_px)
        img = self._finish_optics(img, geom, (0, h, 0, w))
        return cv2.scaleAdd(img, optics.exposure * optics.full_well, electrons)

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """Turn linear radiance (H, W, 3) RGB into an 8-bit BGR frame (blur, noise, gamma)."""
        optics = self.rig.optics
        img = cv2.cvtColor(radiance, cv2.COLOR_RGB2BGR)
        if optics.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), optics.blur_sigma_px)
        electrons = cv2.multiply(img, optics.exposure * optics.full_well)
        sd = cv2.sqrt(cv2.add(cv2.max(electrons, 0.0), optics.read_noise ** 2))
        return self._encode(electrons, sd)

    def _encode(self, electrons: np.ndarray, noise_sd: np.ndarray,
                key: tuple[int, int] | None = None) -> np.ndarray:
        """Add noise to a BGR signal (H, W, 3) in electrons, saturate, gamma-encode to uint8.

        ``key`` (scene version, view hash) makes the noise a function of the view;
        without it the noise follows the renderer's own random sequence.
        """
        optics = self.rig.optics
        if optics.noise:
            # Shot noise (variance = signal) and read noise, as one Gaussian.
            n = electrons.size
            rng = self._rng if key is None else np.random.default_rng([self._seed, *key])
            start = int(rng.integers(0, self._noise_bank.size - n))
            noise = self._noise_bank[start:start + n].reshape(electrons.shape)
            electrons = cv2.add(electrons, cv2.multiply(noise_sd, noise))
        level = cv2.max(cv2.multiply(electrons, 1.0 / optics.full_well), 0.0)
        encoded = cv2.pow(level, 1.0 / optics.gamma)
        # Saturates at 255 like a sensor at full well; rounds to the nearest level.
        frame = cv2.convertScaleAbs(encoded, alpha=255.0)
        if optics.encoding != "raw":
            frame = webcam.encode(frame, optics.encoding, optics.jpeg_quality)
        return frame
