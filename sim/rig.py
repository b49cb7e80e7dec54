"""The simulated scanner's geometry and optics: the ground truth of every sim scan.

The default rig is a Ciclop-like laser turntable: a 1280x960 camera about
300 mm from the axis, two red line lasers 30 degrees either side of it,
slightly misaligned (not exactly through the axis, slightly tilted), as a
real build is.  A rig may also carry a projector (structured light), by
default 130 mm to the camera's right (:func:`sim.projector.default_projector`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from scanner.io.calibration_file import Calibration, LaserCalibration
from scanner.processing.geometry import CameraModel, Plane, RigidTransform
from sim.materials import Material
from sim.projector import ProjectorSpec, default_projector

__all__ = ["CameraOptics", "LaserSpec", "Rig", "default_rig"]


@dataclass(frozen=True)
class CameraOptics:
    """Image formation of the simulated camera.

    Parameters
    ----------
    exposure : float
        Scale from scene radiance to full-well fraction.
    full_well : float
        Electrons at saturation (8-bit 255).
    read_noise : float
        Read noise, electrons RMS.
    gamma : float
        Output encoding gamma (values are ``linear ** (1 / gamma)``).
    blur_sigma_px : float
        Optical blur, Gaussian sigma in pixels (0 disables).
    ambient : float
        Uniform ambient illumination.
    room_light : float
        Directional light from above, times the cosine factor.
    noise : bool
        Shot and read noise on or off.
    focal_length_mm, f_number : float
        The lens (a webcam's: about 3.7 mm at f/2).  They set the speckle grain
        and the depth of field.
    pixel_pitch_um : float
        Sensor pixel pitch, micrometres (``focal_length_mm / fx`` for a
        consistent rig: :func:`sim.realism.apply_realism` sets it so).
    focus_mm : float
        Distance along the optical axis at which the fixed-focus lens is sharp, mm.
    speckle : bool
        Laser light forms speckle (:mod:`sim.speckle`); off: an ideal stripe.
    defocus : bool
        Blur grows away from ``focus_mm`` (thin-lens depth of field).
    vignetting : bool
        Natural ``cos^4`` fall-off toward the corners.
    encoding : str
        Pixel format delivered to the host: ``"raw"`` (exact), ``"yuyv"`` (4:2:2)
        or ``"mjpg"`` (JPEG 4:2:2 at ``jpeg_quality``), see :mod:`sim.webcam`.
    jpeg_quality : int
        MJPG quality, 1-100.

    ``blur_sigma_px`` is the rest of the lens's blur (aberrations, pixel
    crosstalk); with ``speckle`` the laser light's diffraction comes from the
    pupil itself.
    """

    exposure: float = 1.0
    full_well: float = 8000.0
    read_noise: float = 4.0
    gamma: float = 2.2
    blur_sigma_px: float = 0.6
    ambient: float = 0.18
    room_light: float = 0.22
    noise: bool = True
    focal_length_mm: float = 3.7
    f_number: float = 2.0
    pixel_pitch_um: float = 2.74
    focus_mm: float = 300.0
    speckle: bool = False
    defocus: bool = False
    vignetting: bool = False
    encoding: str = "raw"
    jpeg_quality: int = 85


@dataclass(frozen=True)
class LaserSpec:
    """A line laser: a fan of light in a plane from an origin.

    Parameters
    ----------
    name : str
        ``"left"`` or ``"right"``.
    output : int
        Firmware laser output that powers it.
    origin : (3,) array
        Emitter position, turntable frame, mm.
    plane : Plane
        The plane of the fan, turntable frame.
    sigma_mm : float
        Gaussian beam half-thickness (sigma) across the plane, mm.
    power : float
        Irradiance scale at 300 mm.
    color : (3,) array
        Linear RGB of the laser light.
    wavelength_nm : float
        Wavelength (650 nm: a red diode), sets the speckle grain.
    speckle_contrast : float
        Contrast of the speckle the source can form, ``[0, 1]``: 1 for a single-mode
        diode, less for a multimode or wavelength-scrambled one.
    """

    name: str
    output: int
    origin: np.ndarray
    plane: Plane
    sigma_mm: float = 0.3
    power: float = 2.2
    color: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.03, 0.02]))
    wavelength_nm: float = 650.0
    speckle_contrast: float = 1.0


@dataclass(frozen=True)
class Rig:
    """Camera, lasers and turntable of a simulated scanner (the ground truth).

    Parameters
    ----------
    camera : CameraModel
        Exact intrinsics and distortion.
    table_to_camera : RigidTransform
        Exact pose of the turntable frame in the camera frame.
    lasers : tuple of LaserSpec
        The lasers, turntable frame.
    optics : CameraOptics
        Image formation.
    table_radius_mm, table_thickness_mm : float
        The turntable disc (top at z = 0).
    projector : ProjectorSpec or None
        A projector lighting the scene (structured light), or none.
    table_material : Material
        The turntable's surface (glossy: the lasers' mirror images light the object).
    """

    camera: CameraModel
    table_to_camera: RigidTransform
    lasers: tuple[LaserSpec, ...]
    optics: CameraOptics = CameraOptics()
    table_radius_mm: float = 100.0
    table_thickness_mm: float = 8.0
    projector: ProjectorSpec | None = None
    table_material: Material = field(default_factory=lambda: Material("table"))

    @property
    def camera_center(self) -> np.ndarray:
        """Camera centre (3,) in the turntable frame, mm."""
        return self.table_to_camera.inverse().translation

    def laser(self, name: str) -> LaserSpec:
        """The laser called ``name`` (KeyError if absent)."""
        for las in self.lasers:
            if las.name == name:
                return las
        raise KeyError(name)

    def calibration(self) -> Calibration:
        """The exact calibration of this rig (laser planes in the camera frame)."""
        lasers = tuple(
            LaserCalibration(las.name, las.output, las.plane.transformed(self.table_to_camera), 0.0)
            for las in self.lasers
        )
        return Calibration(
            camera=self.camera,
            table_to_camera=self.table_to_camera,
            lasers=lasers,
            source="simulator ground truth",
            device={"firmware": "triscan-virtual", "camera": "sim"},
            quality={"reprojection_rms_px": 0.0, "axis_residual_mm": 0.0},
        )

    def projector_truth(self) -> tuple[CameraModel, RigidTransform]:
        """The exact projector calibration.

        Returns
        -------
        model : CameraModel
            Projector intrinsics and distortion (pattern pixels).
        camera_to_projector : RigidTransform
            ``p_proj = R @ p_cam + t``, mm.

        Raises
        ------
        ValueError
            If the rig has no projector.
        """
        if self.projector is None:
            raise ValueError("this simulated rig has no projector")
        table_to_projector = self.projector.pose.inverse()
        return self.projector.model, table_to_projector @ self.table_to_camera.inverse()

    def with_optics(self, **changes: object) -> Rig:
        """A copy with some :class:`CameraOptics` fields changed."""
        return replace(self, optics=replace(self.optics, **changes))


def _laser(
    name: str, output: int, origin: np.ndarray, aim: np.ndarray, tilt_deg: float
) -> LaserSpec:
    """A laser at ``origin`` whose fan contains the line to ``aim``, tilted about it."""
    origin = np.asarray(origin, dtype=np.float64)
    forward = np.asarray(aim, dtype=np.float64) - origin
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    up = up - forward * (up @ forward)
    up /= np.linalg.norm(up)
    t = np.deg2rad(tilt_deg)
    side = np.cross(forward, up)
    up_tilted = np.cos(t) * up + np.sin(t) * side
    normal = np.cross(forward, up_tilted)
    return LaserSpec(name, output, origin, Plane.from_point_normal(origin, normal))


def default_rig(*, width: int = 1280, height: int = 960, noise: bool = True,
                projector: bool = False) -> Rig:
    """The default simulated scanner (Ciclop-like), see the module docstring.

    Parameters
    ----------
    width, height : int
        Image size in pixels; intrinsics scale with the width.
    noise : bool
        Camera shot and read noise.
    projector : bool
        Add :func:`sim.projector.default_projector` beside the camera.
    """
    s = width / 1280.0
    matrix = np.array(
        [[1350.0 * s, 0.0, 0.5 * width + 6.5 * s], [0.0, 1350.0 * s, 0.5 * height - 4.0 * s],
         [0.0, 0.0, 1.0]]
    )
    distortion = np.array([-0.09, 0.14, 0.0006, -0.0004, -0.05])
    camera = CameraModel(matrix, distortion, (width, height))
    # Camera 300 mm from the axis, 110 mm up, looking slightly down at the object's middle.
    eye = np.array([0.0, -300.0, 110.0])
    pose = RigidTransform.look_at(eye, np.array([0.0, 0.0, 48.0]), np.array([0.0, 0.0, 1.0]))
    lasers = (
        _laser("left", 0, np.array([-165.0, -285.0, 112.0]), np.array([1.2, 0.8, 0.0]), 0.6),
        _laser("right", 1, np.array([165.0, -285.0, 108.0]), np.array([-0.9, 1.1, 0.0]), -0.4),
    )
    return Rig(camera, pose, lasers, CameraOptics(noise=noise),
               projector=default_projector(pose) if projector else None)
