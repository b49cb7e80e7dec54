"""Realism presets of the simulator, and the radiometry that ties them to datasheets.

``ideal``
    Today's image formation: shot and read noise, a 0.6 px Gaussian blur,
    gamma 2.2, exact 8-bit BGR frames, matte surfaces, no speckle.  It
    describes the *method's* floor; the tests that check the method use it.
``webcam``
    What a Ciclop-class rig gives: a webcam lens (3.7 mm, f/2, focused at
    300 mm) on a small-pixel sensor (pitch ``3.7 mm / fx``, 6000 e- full well,
    5 e- read noise), natural vignetting, depth of field, MJPG 4:2:2 at
    quality 85, a 650 nm single-mode diode line laser forming fully developed
    speckle, a semi-glossy turntable whose mirror image of the laser lights
    the object from below.  The benchmarks default to it.

:func:`laser_power_scale` converts a laser's datasheet (mW, fan angle, line
width) and the camera's exposure into :attr:`sim.rig.LaserSpec.power`, the
renderer's irradiance scale; :func:`dorsch_limit_mm` is the speckle limit of
laser triangulation for a rig.
"""

from __future__ import annotations

import math
from dataclasses import replace

from scanner.errors import InputError
from sim.materials import Material
from sim.rig import Rig

__all__ = ["REALISMS", "apply_realism", "dorsch_limit_mm", "laser_power_scale"]

#: The presets ``--sim-realism`` names.
REALISMS = ("ideal", "webcam")

_PLANCK = 6.62607015e-34  # J s
_LIGHT = 2.99792458e8  # m / s


def laser_power_scale(*, power_mw: float, fan_deg: float, line_width_mm: float,
                      exposure_ms: float, f_number: float, pixel_pitch_um: float,
                      wavelength_nm: float, quantum_efficiency: float, full_well: float,
                      distance_mm: float = 300.0) -> float:
    """Peak electrons of a white Lambertian surface in the stripe, as a fraction of full well.

    The line's peak irradiance at ``distance_mm`` is ``P / (L * sqrt(2 pi) sigma)``
    (fan length ``L = 2 d tan(fan / 2)``, Gaussian ``sigma = width / 4`` for a
    1/e^2 full width); a white Lambertian surface returns radiance ``E / pi``; the
    lens puts ``L pi / (4 N^2)`` on the sensor; a pixel collects that over its
    area and the exposure, converting photons (``h c / lambda`` each) with the
    quantum efficiency.  This is what :attr:`sim.rig.LaserSpec.power` means
    (times ``CameraOptics.exposure``).

    Parameters
    ----------
    power_mw : float
        Optical output of the laser, mW.
    fan_deg : float
        Full fan angle of the line generator, degrees.
    line_width_mm : float
        1/e^2 full width of the line at ``distance_mm``, mm.
    exposure_ms : float
        Exposure time, ms.
    f_number, pixel_pitch_um, wavelength_nm, quantum_efficiency, full_well : float
        Lens, sensor (micrometres, electrons) and light.
    distance_mm : float
        Laser-to-surface distance the scale refers to, mm.

    Returns
    -------
    float
        Electrons per unit albedo over ``full_well``.
    """
    length_m = 2.0 * distance_mm * 1e-3 * math.tan(math.radians(fan_deg) / 2.0)
    sigma_m = line_width_mm * 1e-3 / 4.0
    irradiance = power_mw * 1e-3 / (length_m * math.sqrt(2.0 * math.pi) * sigma_m)  # W/m^2
    radiance = irradiance / math.pi
    sensor = radiance * math.pi / (4.0 * f_number ** 2)
    energy = sensor * (pixel_pitch_um * 1e-6) ** 2 * exposure_ms * 1e-3  # J per pixel
    photons = energy / (_PLANCK * _LIGHT / (wavelength_nm * 1e-9))
    return photons * quantum_efficiency / full_well


def dorsch_limit_mm(*, wavelength_nm: float, f_number: float, focal_length_mm: float,
                    distance_mm: float, triangulation_deg: float,
                    contrast: float = 1.0) -> float:
    """Speckle limit of laser triangulation: ``C lambda / (2 pi sin u_obs sin theta)``, mm.

    Dorsch, Haeusler and Herrmann, Appl. Opt. 33(7), 1994.  ``sin u_obs`` is the
    observation aperture seen from the object: the pupil radius ``f / (2 N)``
    over ``distance_mm``.

    Parameters
    ----------
    wavelength_nm, f_number, focal_length_mm : float
        The laser and the lens.
    distance_mm : float
        Camera-to-object distance, mm.
    triangulation_deg : float
        Angle between the camera's line of sight and the laser's, degrees.
    contrast : float
        Speckle contrast ``C`` of the source (1: fully developed).
    """
    sin_u = (focal_length_mm / (2.0 * f_number)) / distance_mm
    sin_t = math.sin(math.radians(triangulation_deg))
    return contrast * wavelength_nm * 1e-6 / (2.0 * math.pi * sin_u * sin_t)


def apply_realism(rig: Rig, name: str) -> Rig:
    """The rig with the image formation of preset ``name`` (one of :data:`REALISMS`).

    Raises
    ------
    InputError
        For an unknown preset.
    """
    if name == "ideal":
        return rig
    if name != "webcam":
        raise InputError(f"unknown simulator realism {name!r} (known: {', '.join(REALISMS)})")
    focal = 3.7
    pitch = focal * 1e3 / float(rig.camera.matrix[0, 0])  # the rig's fx at this focal length
    optics = replace(rig.optics, full_well=6000.0, read_noise=5.0, blur_sigma_px=0.5,
                     focal_length_mm=focal, f_number=2.0, pixel_pitch_um=pitch,
                     focus_mm=300.0, speckle=True, defocus=True, vignetting=True,
                     encoding="mjpg", jpeg_quality=85)
    # A 5 mW, 60 degree, 1.2 mm (1/e^2) red line at 1 ms exposure; the renderer's power
    # is the peak per unit albedo at 300 mm as a fraction of full well (over ``exposure``).
    lasers = []
    for las in rig.lasers:
        scale = laser_power_scale(power_mw=5.0, fan_deg=60.0, line_width_mm=4.0 * las.sigma_mm,
                                  exposure_ms=1.0, f_number=optics.f_number,
                                  pixel_pitch_um=pitch, wavelength_nm=650.0,
                                  quantum_efficiency=0.5, full_well=optics.full_well)
        lasers.append(replace(las, power=scale / optics.exposure, wavelength_nm=650.0,
                              speckle_contrast=1.0))
    table = Material("semi-glossy table", specular=0.04, shininess=300.0)
    return replace(rig, optics=optics, lasers=tuple(lasers), table_material=table)
