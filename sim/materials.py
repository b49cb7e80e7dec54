"""Surface materials of the simulated scene: how a surface returns room light and laser light.

A :class:`Material` is a small physical description a user can reason about:

* **matte**: Lambertian (``albedo / pi`` radiance per unit irradiance);
* **dark**: the same with a low albedo (black plastic, dark wood): the laser
  stripe is a few levels above the noise;
* **glossy**: Lambertian plus a specular lobe (normalised Blinn-Phong): the
  room lamp's highlight, a bright stripe where the laser's mirror direction
  meets the camera, and -- for the turntable, which is a plane -- the laser's
  mirror image lighting the object from below (a secondary stripe);
* **translucent**: part of the light enters the material and is scattered
  back out over a few millimetres (exponential depth along the refracted
  beam), which widens the stripe and shifts its centre away from the surface.

Materials are per object (:attr:`sim.objects.SimObject.material`) or per part
(:attr:`sim.objects.SimObject.part`, a function of the surface point that
picks one of :attr:`sim.objects.SimObject.materials`); the table has its own
(:attr:`sim.rig.Rig.table_material`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanner.errors import InputError

__all__ = ["MATERIALS", "Material", "blinn_phong", "material"]


@dataclass(frozen=True)
class Material:
    """How a surface reflects light.

    Parameters
    ----------
    name : str
        Preset name, for reports.
    albedo_scale : float
        Factor on the object's (textured) diffuse albedo, in ``(0, 1]``.
    specular : float
        Specular reflectance at normal incidence (0: none; about 0.04 for
        glossy plastic, whose Fresnel reflectance that is).
    shininess : float
        Blinn-Phong exponent of the specular lobe (higher: sharper highlight).
    subsurface : float
        Fraction of the diffuse light that is scattered inside the material
        before it leaves, in ``[0, 1)`` (0: opaque).
    scatter_mm : float
        Mean depth, mm, at which subsurface light is scattered back (an
        exponential distribution along the refracted beam).
    refractive_index : float
        Bends the beam as it enters (only with ``subsurface > 0``).
    """

    name: str = "matte"
    albedo_scale: float = 1.0
    specular: float = 0.0
    shininess: float = 60.0
    subsurface: float = 0.0
    scatter_mm: float = 0.0
    refractive_index: float = 1.5

    def __post_init__(self) -> None:
        checks = (
            ("albedo_scale", 0.0 < self.albedo_scale <= 1.0, "in (0, 1]"),
            ("specular", 0.0 <= self.specular <= 1.0, "in [0, 1]"),
            ("shininess", self.shininess >= 1.0, ">= 1"),
            ("subsurface", 0.0 <= self.subsurface < 1.0, "in [0, 1)"),
            ("scatter_mm", self.scatter_mm >= 0.0, ">= 0"),
            ("refractive_index", self.refractive_index >= 1.0, ">= 1"),
        )
        for field, ok, rule in checks:
            value = getattr(self, field)
            if not (math.isfinite(value) and ok):
                raise InputError(f"material {self.name!r}: {field} = {value} must be {rule}")
        if self.subsurface > 0 and self.scatter_mm <= 0:
            raise InputError(f"material {self.name!r}: subsurface light needs scatter_mm > 0")

    @property
    def glossy(self) -> bool:
        """Whether the material has a specular lobe."""
        return self.specular > 0.0

    @property
    def translucent(self) -> bool:
        """Whether part of the light is scattered under the surface."""
        return self.subsurface > 0.0


#: The presets ``--sim-material`` names.
MATERIALS: dict[str, Material] = {
    "matte": Material("matte"),
    "dark": Material("dark", albedo_scale=0.12),
    # Polished plastic: Fresnel 4 % at normal incidence, a tight lobe.
    "glossy": Material("glossy", specular=0.04, shininess=400.0),
    # Milky PLA / wax / marble-like: most light scattered back from ~0.6 mm deep.
    "translucent": Material("translucent", subsurface=0.7, scatter_mm=0.6),
}


def material(name: str) -> Material:
    """The preset called ``name``.

    Raises
    ------
    InputError
        For an unknown name (the message lists the known ones).
    """
    try:
        return MATERIALS[name]
    except KeyError:
        raise InputError(f"unknown simulated material {name!r} (known: "
                         f"{', '.join(MATERIALS)})") from None


def blinn_phong(normals: np.ndarray, to_light: np.ndarray, to_eye: np.ndarray,
                shininess: float) -> np.ndarray:
    """Normalised Blinn-Phong lobe, per unit irradiance and specular reflectance.

    Parameters
    ----------
    normals, to_light, to_eye : (N, 3) arrays
        Unit surface normals and unit directions toward the light and the camera.
    shininess : float
        Lobe exponent.

    Returns
    -------
    (N,) float32 array
        Radiance factor ``(s + 8) / (8 pi) * max(n . h, 0) ** s`` (energy
        conserving: a diffuse surface's factor is ``1 / pi``), zero where the
        light or the camera is behind the surface.
    """
    half = to_light + to_eye
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    cos_h = np.clip(np.einsum("ij,ij->i", normals, half), 0.0, 1.0)
    facing = (np.einsum("ij,ij->i", normals, to_light) > 0) \
        & (np.einsum("ij,ij->i", normals, to_eye) > 0)
    lobe = (shininess + 8.0) / (8.0 * np.pi) * cos_h ** shininess
    return np.where(facing, lobe, 0.0).astype(np.float32)
