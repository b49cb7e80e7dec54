"""Laser light in the rendered frame: stripes, their speckle, and what materials do to them.

A mixin of :class:`sim.render.Renderer` (it reads the renderer's rig, scene
and per-angle geometry).  Two paths:

* the plain one (``ideal`` realism, matte surfaces): each laser's irradiance
  point-sampled at the pixel centres and blurred by the optics, as the
  simulator always did;
* the physical one (speckle on, or a glossy or translucent surface): direct,
  specular and -- off a glossy table -- mirrored light at the pixel centres,
  subsurface light splatted where the camera sees it leave the body, then a
  coherent image of it all through the lens pupil (:mod:`sim.speckle`), the
  lens's remaining blur, defocus and vignetting.
"""

from __future__ import annotations

import cv2
import numpy as np

from scanner.processing.geometry import Plane
from sim import speckle as speckle_model
from sim import webcam
from sim.materials import blinn_phong
from sim.view import ViewGeometry

__all__ = ["LaserLight"]

_MIRROR = np.array([1.0, 1.0, -1.0])  # through the table top, the plane z = 0


class LaserLight:
    """The laser part of :class:`sim.render.Renderer` (see the module docstring)."""

    def laser_irradiance(self, geom: ViewGeometry,
                         laser_index: int) -> tuple[np.ndarray, np.ndarray]:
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
        lit = ~self._shadowed(geom.angle, p, n, to_laser, r)
        d = dist[sel[lit]]
        irr = (las.power * (300.0 / r[lit]) ** 2 * cos_i[lit]
               * np.exp(-0.5 * (d / sigma) ** 2)).astype(np.float32)
        return sel[lit], irr

    def _physical_lasers(self) -> bool:
        """Whether laser light needs more than point samples and a blur (speckle, materials)."""
        return (self.rig.optics.speckle or self.rig.table_material.glossy
                or any(m.glossy or m.translucent for m in self.materials))

    def _add_lasers(self, geom: ViewGeometry, lit: list[int], electrons: np.ndarray,
                    noise_sd: np.ndarray, *, fresh: bool) -> tuple[np.ndarray, np.ndarray]:
        """``electrons`` and ``noise_sd`` (H, W, 3) with the light of lasers ``lit`` added.

        ``fresh``: the arrays are this frame's own (else they are the cached
        ambient image, copied before they change).
        """
        h, w = self._shape
        optics = self.rig.optics
        gain = np.float32(optics.exposure * optics.full_well)
        if self._physical_lasers():
            patch, (v0, v1, u0, u1) = self._physical_laser_patch(geom, lit)
            if patch is None:
                return electrons, noise_sd
        else:
            sels, lights = [], []
            for i in lit:
                las = self.rig.lasers[i]
                sel, irr = self.laser_irradiance(geom, i)
                sels.append(sel)
                lights.append(geom.albedo[sel] * irr[:, None] * las.color.astype(np.float32))
            if not sum(len(x) for x in sels):
                return electrons, noise_sd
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
            patch = self._finish_optics(patch, geom, (v0, v1, u0, u1))
        if not fresh:
            electrons = electrons.copy()
            noise_sd = noise_sd.copy()
        roi = electrons[v0:v1, u0:u1]
        roi += patch * gain
        noise_sd[v0:v1, u0:u1] = cv2.sqrt(cv2.add(cv2.max(roi, 0.0), optics.read_noise ** 2))
        return electrons, noise_sd

    def _finish_optics(self, img: np.ndarray, geom: ViewGeometry,
                       box: tuple[int, int, int, int]) -> np.ndarray:
        """Defocus and vignetting of a linear BGR image covering ``box`` = (v0, v1, u0, u1)."""
        optics = self.rig.optics
        v0, v1, u0, u1 = box
        w = self._shape[1]
        if optics.defocus and geom.depth is not None:
            depth = geom.depth.reshape(-1, w)[v0:v1, u0:u1]
            sigma = webcam.defocus_sigma_px(depth, focal_length_mm=optics.focal_length_mm,
                                            f_number=optics.f_number, focus_mm=optics.focus_mm,
                                            pixel_pitch_um=optics.pixel_pitch_um)
            # The backdrop (no depth) takes the blur of its neighbours' typical depth.
            img = webcam.defocus(img, sigma)
        if self._vignette is not None:
            img = img * self._vignette[v0:v1, u0:u1, None]
        return img.astype(np.float32, copy=False)

    def _laser_terms(self, geom: ViewGeometry, sel: np.ndarray, irr: np.ndarray,
                     origin: np.ndarray, colour: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface light (K, 3) RGB, subsurface light (K, 3) RGB and mean scatter depth (K,) mm.

        Diffuse ``albedo * irradiance`` split by the material between the surface
        and the volume below it, plus the specular lobe toward the camera.
        """
        mats = geom.material[sel] if geom.material is not None else np.zeros(len(sel), np.int8)
        sub = np.array([m.subsurface for m in self.materials], np.float32)[mats]
        depth = np.array([m.scatter_mm for m in self.materials], np.float32)[mats]
        diffuse = geom.albedo[sel] * irr[:, None] * colour
        surface = diffuse * (1.0 - sub)[:, None]
        ks, shin = self._gloss(len(sel), None, mats)
        glossy = np.flatnonzero(ks > 0)
        if glossy.size:
            p = geom.points[sel[glossy]]
            n = geom.normals[sel[glossy]]
            to_light = origin.astype(np.float32) - p
            to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
            to_eye = self._eye - p
            to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True)
            lobe = np.zeros(glossy.size, np.float32)
            for sh in np.unique(shin[glossy]):
                k = shin[glossy] == sh
                lobe[k] = blinn_phong(n[k], to_light[k], to_eye[k], float(sh))
            surface[glossy] += (ks[glossy] * np.pi * lobe * irr[glossy])[:, None] * colour
        return surface.astype(np.float32), (diffuse * sub[:, None]).astype(np.float32), depth

    def mirror_irradiance(self, geom: ViewGeometry, laser_index: int
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Light of a laser's mirror image in a glossy table, on the object (a secondary stripe).

        The table top is the plane z = 0, so light reflected by it comes from the
        laser mirrored through that plane.  A point receives it when its ray to
        the mirrored emitter meets the table inside the disc, nothing blocks the
        way, and the laser lights that table point.

        Returns
        -------
        sel : (K,) int array
            Flat pixel indices of the object points that receive it.
        irradiance : (K,) float32 array
            Their irradiance (times the table's specular reflectance).
        """
        ks = self.rig.table_material.specular
        las = self.rig.lasers[laser_index]
        if ks <= 0 or geom.material is None:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        origin = las.origin * _MIRROR
        plane = Plane.from_point_normal(origin, las.plane.normal * _MIRROR)
        normal = plane.normal.astype(np.float32)
        dist = geom.points @ normal - np.float32(plane.distance)
        sigma = las.sigma_mm
        sel = np.flatnonzero((np.abs(dist) < 5.0 * sigma) & (geom.material > 0)
                             & (geom.points[:, 2] > 0.05))
        if sel.size == 0:
            return sel, np.zeros(0, np.float32)
        p = geom.points[sel].astype(np.float64)
        n = geom.normals[sel].astype(np.float64)
        to_img = origin - p
        r = np.linalg.norm(to_img, axis=1)
        to_img /= r[:, None]
        cos_i = np.einsum("ij,ij->i", n, to_img)
        q = p + (origin - p) * (p[:, 2] / (p[:, 2] - origin[2]))[:, None]
        ok = (cos_i > 0) & (np.hypot(q[:, 0], q[:, 1]) < self.rig.table_radius_mm)
        sel, p, n, to_img, r, cos_i, q = (a[ok] for a in (sel, p, n, to_img, r, cos_i, q))
        if sel.size == 0:
            return sel, np.zeros(0, np.float32)
        seg = np.linalg.norm(q - p, axis=1)
        blocked = self._shadowed(geom.angle, p.astype(np.float32), n.astype(np.float32),
                                 to_img.astype(np.float32), seg)
        to_laser = las.origin - q
        rq = np.linalg.norm(to_laser, axis=1)
        to_laser /= rq[:, None]
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0], np.float32), q.shape)
        dark = self._shadowed(geom.angle, q.astype(np.float32), up, to_laser.astype(np.float32),
                              rq)
        keep = ~(blocked | dark)
        d = dist[sel[keep]]
        irr = (ks * las.power * (300.0 / r[keep]) ** 2 * cos_i[keep]
               * np.exp(-0.5 * (d / sigma) ** 2)).astype(np.float32)
        return sel[keep], irr

    def _physical_laser_patch(self, geom: ViewGeometry, lit: list[int]
                              ) -> tuple[np.ndarray | None, tuple[int, int, int, int]]:
        """Laser light (h, w, 3) BGR, linear, over a box of the frame, with speckle and materials.

        Per laser: surface light at the pixel centres (direct and, off a glossy
        table, mirrored), subsurface light splatted where the camera sees its
        scattering depth, then -- with speckle -- a coherent image of all of it
        on a finer grid (:func:`sim.speckle.coherent_image`); colour follows the
        channels' share at each pixel.  Then the lens's remaining blur, defocus
        and vignetting.
        """
        h, w = self._shape
        optics = self.rig.optics
        parts = []
        for i in lit:
            las = self.rig.lasers[i]
            colour = las.color.astype(np.float32)
            sources = [(*self.laser_irradiance(geom, i), las.origin)]
            if self.rig.table_material.glossy:
                sources.append((*self.mirror_irradiance(geom, i), las.origin * _MIRROR))
            for sel, irr, origin in sources:
                if sel.size:
                    surface, under, depth = self._laser_terms(geom, sel, irr, origin, colour)
                    parts.append((i, sel, surface, under, depth, origin))
        if not parts:
            return None, (0, 0, 0, 0)
        sel_all = np.concatenate([p[1] for p in parts])
        reach = max(float(p[4].max()) for p in parts)  # subsurface light lands this far off
        fx = float(self.rig.camera.matrix[0, 0])
        z_min = float(np.nanmin(geom.depth[sel_all])) if geom.depth is not None else 300.0
        spread_px = 4.0 * reach / max(z_min, 1.0) * fx
        pad = int(np.ceil(4 * max(optics.blur_sigma_px, 0.5) + spread_px)) + 4
        v, u = np.divmod(sel_all, w)
        v0, v1 = max(v.min() - pad, 0), min(v.max() + pad + 1, h)
        u0, u1 = max(u.min() - pad, 0), min(u.max() + pad + 1, w)
        ph, pw = v1 - v0, u1 - u0
        out = np.zeros((ph, pw, 3), np.float32)
        by_laser: dict[int, list] = {}
        for part in parts:
            by_laser.setdefault(part[0], []).append(part)
        for i, group in by_laser.items():
            las = self.rig.lasers[i]
            os_ = (speckle_model.oversampling(las.wavelength_nm, optics.f_number,
                                              optics.pixel_pitch_um) if optics.speckle else 1)
            surf = np.zeros((ph, pw, 3), np.float32)  # light at the pixel centres' surface
            rgb = np.zeros((ph, pw, 3), np.float32)  # all of it per pixel: the colour share
            fine = np.zeros((ph * os_, pw * os_), np.float32) if optics.speckle else None
            for _, sel, surface, under, depth, origin in group:
                sv, su = np.divmod(sel, w)
                np.add.at(surf, (sv - v0, su - u0), surface)
                if under.any():
                    # The volume's light goes to ``rgb`` per pixel and, with speckle, to the
                    # fine grid directly (not through ``surf``: it would count twice).
                    self._splat_subsurface(geom, sel, under, depth, origin, rgb, fine,
                                           (v0, u0), os_)
            rgb += surf
            if fine is not None:
                # The geometric image on the fine grid: the surface's pixel-centre samples
                # interpolated (the stripe is a few pixels wide), plus the volume's light.
                fine += cv2.resize(surf.sum(axis=2), (pw * os_, ph * os_),
                                   interpolation=cv2.INTER_LINEAR)
                cutoff = speckle_model.pupil_cutoff(las.wavelength_nm, optics.f_number,
                                                    optics.pixel_pitch_um, os_)
                key = speckle_model.view_key([self._scene_version, self._seed, geom.angle, i])
                total = speckle_model.coherent_image(fine, oversample=os_, cutoff=cutoff,
                                                     contrast=las.speckle_contrast, key=key,
                                                     origin=(v0 * os_, u0 * os_))
                share = rgb.sum(axis=2)
                default = colour / max(float(colour.sum()), 1e-6)
                with np.errstate(invalid="ignore", divide="ignore"):
                    frac = np.where(share[..., None] > 1e-9, rgb / share[..., None], default)
                out += (total[..., None] * frac)[..., ::-1]  # RGB -> BGR
            else:
                out += rgb[..., ::-1]
        if optics.blur_sigma_px > 0:
            out = cv2.GaussianBlur(out, (0, 0), optics.blur_sigma_px)
        return self._finish_optics(out, geom, (v0, v1, u0, u1)), (v0, v1, u0, u1)

    def _splat_subsurface(self, geom: ViewGeometry, sel: np.ndarray, under: np.ndarray,
                          depth: np.ndarray, origin: np.ndarray, rgb: np.ndarray,
                          fine: np.ndarray | None, corner: tuple[int, int], os_: int) -> None:
        """Add light scattered under the surface where the camera sees it come out.

        The beam refracts into the material and is scattered back at exponentially
        distributed path lengths (mean ``depth``); each scattering point is seen
        at its own position (the volume glows beneath the stripe, toward where the
        beam goes), and the light spreads sideways by about the same length.
        """
        v0, u0 = corner
        keep = under.sum(axis=1) > 0
        sel, under, depth = sel[keep], under[keep], depth[keep]
        p = geom.points[sel].astype(np.float64)
        n = geom.normals[sel].astype(np.float64)
        inc = p - origin  # incident direction
        inc /= np.linalg.norm(inc, axis=1, keepdims=True)
        eta = 1.0 / np.array([m.refractive_index for m in self.materials])[geom.material[sel]]
        cos_i = np.clip(-np.einsum("ij,ij->i", n, inc), 0.0, 1.0)
        k = np.sqrt(np.clip(1.0 - eta ** 2 * (1.0 - cos_i ** 2), 0.0, 1.0))
        t = eta[:, None] * inc + (eta * cos_i - k)[:, None] * n  # refracted, into the body
        samples = 6
        quant = -np.log(1.0 - (np.arange(samples) + 0.5) / samples)  # exponential quantiles
        to_cam = self.rig.table_to_camera
        scale = 1.0 / samples
        # Sideways spread inside the body, about the scattering length (in pixels there).
        mm_per_px = float(np.median(geom.depth[sel])) / float(self.rig.camera.matrix[0, 0])
        sigma_px = float(np.median(depth)) / max(mm_per_px, 1e-6)
        # Where the camera sees each scattering depth: projected once, splatted to each grid.
        seen = []
        for qk in quant:
            uv = self.rig.camera.project(to_cam.apply(p + t * (depth * qk)[:, None]))
            ok = np.isfinite(uv).all(axis=1)
            seen.append((uv[ok], under[ok]))
        for target, factor in ((rgb, 1), (fine, os_)):
            if target is None:
                continue
            volume = np.zeros_like(target)
            for uv, light in seen:
                # Bilinear splat; fine-grid samples sit at (u + 0.5) * os - 0.5.
                x = (uv[:, 0] - u0 + 0.5) * factor - 0.5
                y = (uv[:, 1] - v0 + 0.5) * factor - 0.5
                weight = light * (scale * factor * factor)
                if volume.ndim == 2:
                    weight = weight.sum(axis=1)
                x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
                ax, ay = x - x0, y - y0
                for dy, dx, wgt in ((0, 0, (1 - ax) * (1 - ay)), (0, 1, ax * (1 - ay)),
                                    (1, 0, (1 - ax) * ay), (1, 1, ax * ay)):
                    yy, xx = y0 + dy, x0 + dx
                    inside = (yy >= 0) & (yy < volume.shape[0]) & (xx >= 0) \
                        & (xx < volume.shape[1])
                    wv = weight[inside] * (wgt[inside] if weight.ndim == 1
                                           else wgt[inside][:, None])
                    np.add.at(volume, (yy[inside], xx[inside]), wv.astype(np.float32))
            if sigma_px * factor > 0.3:
                volume = cv2.GaussianBlur(volume, (0, 0), sigma_px * factor)
            target += volume
