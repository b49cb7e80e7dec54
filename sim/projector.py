"""The simulated projector: its optics (the ground truth) and the device that shows patterns.

:class:`ProjectorSpec` is a projector as the renderer sees it: an inverse camera
(OpenCV pinhole model with distortion, the lens shifted so the image is thrown
upward as a real projector's is), its pose, and how a pattern value becomes light.
:class:`SimProjector` is the :class:`scanner.devices.projector.Projector` backend: it
keeps the time-stamped history of shown patterns so a :class:`sim.camera.SimCamera`
renders the one on screen at each exposure.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from scanner.devices.clock import MONOTONIC, Clock
from scanner.devices.projector import Projector
from scanner.errors import ProjectorGone
from scanner.processing.geometry import CameraModel, RigidTransform

__all__ = ["ProjectorSpec", "SimProjector", "default_projector"]


def _default_model() -> CameraModel:
    matrix = np.array([[1500.0, 0.0, 512.0], [0.0, 1500.0, 690.0], [0.0, 0.0, 1.0]])
    return CameraModel(matrix, np.array([0.03, -0.05, 0.0, 0.0, 0.0]), (1024, 768))


@dataclass(frozen=True)
class ProjectorSpec:
    """A projector's optics and pose (the ground truth of projector calibration).

    Parameters
    ----------
    model : CameraModel
        Intrinsics and distortion of the projector as an inverse camera: the
        pattern pixel ``(u, v)`` lights the ray a camera with this model would
        see at that pixel.  ``size`` is the pattern ``(width, height)``, pixels.
    pose : RigidTransform
        Projector frame -> turntable frame, mm.  The projector frame is OpenCV's
        camera frame: z forward, x right and y down in the pattern.
    gamma : float
        Display gamma: a pattern value ``v`` (0..255) emits ``(v / 255) ** gamma``
        of white (before the black level).
    black_level : float
        Fraction of white emitted for black; a value emits
        ``black_level + (1 - black_level) * (v / 255) ** gamma``.
    defocus_px : float
        Defocus blur of the pattern, Gaussian sigma in projector pixels (0: sharp).
    brightness : float
        Irradiance of white at 300 mm from the projector centre, at normal
        incidence; falls off as ``1 / r**2`` and with the cosine of incidence.
        0.75: white on a 0.8-albedo surface there adds 0.6 of full well to the
        camera (about 200/255 after its gamma, like the lasers' lines).
    """

    model: CameraModel = field(default_factory=_default_model)
    pose: RigidTransform = field(default_factory=RigidTransform)
    gamma: float = 2.2
    black_level: float = 0.01
    defocus_px: float = 0.7
    brightness: float = 0.75

    def __post_init__(self) -> None:
        if not self.gamma > 0:
            raise ValueError(f"projector gamma must be > 0, got {self.gamma}")
        if not 0.0 <= self.black_level < 1.0:
            raise ValueError(f"projector black level must be in [0, 1), got {self.black_level}")
        if not self.defocus_px >= 0:
            raise ValueError(f"projector defocus must be >= 0 px, got {self.defocus_px}")
        if not self.brightness >= 0:
            raise ValueError(f"projector brightness must be >= 0, got {self.brightness}")

    @property
    def size(self) -> tuple[int, int]:
        """Pattern ``(width, height)``, pixels."""
        return self.model.size

    @property
    def center(self) -> np.ndarray:
        """Projector centre (3,) in the turntable frame, mm."""
        return self.pose.translation.copy()

    def emission_lut(self) -> np.ndarray:
        """Emitted fraction of white (256,) float32 for each pattern value 0..255."""
        v = np.arange(256, dtype=np.float64) / 255.0
        return (self.black_level + (1.0 - self.black_level) * v ** self.gamma).astype(np.float32)


def default_projector(
    table_to_camera: RigidTransform,
    *,
    baseline_mm: float = 130.0,
    aim: tuple[float, float, float] = (0.0, 0.0, 40.0),
    model: CameraModel | None = None,
    defocus_px: float = 0.7,
) -> ProjectorSpec:
    """A projector mounted beside the camera, throwing its image onto the table.

    Parameters
    ----------
    table_to_camera : RigidTransform
        The camera's pose (turntable -> camera frame); the projector stands
        ``baseline_mm`` along the camera's x axis (to its right in the image).
    baseline_mm : float
        Camera centre to projector centre, mm.
    aim : (float, float, float)
        Turntable point, mm, that the middle of the pattern lands on.
    model : CameraModel or None
        Projector optics (default 1024x768, f = 1500 px, lens shift cy = 690 px).
    defocus_px : float
        Defocus sigma, projector pixels.

    Returns
    -------
    ProjectorSpec
        The projector, converged on ``aim`` with its x axis level.
    """
    model = model or _default_model()
    cam_to_table = table_to_camera.inverse()
    eye = cam_to_table.translation + baseline_mm * cam_to_table.rotation[:, 0]
    # A frame whose z looks at the aim point, x level ...
    look = RigidTransform.look_at(eye, np.asarray(aim, dtype=np.float64), np.array([0.0, 0, 1]))
    # ... and the projector turned about its x axis so the pattern's middle row (not the
    # shifted optical axis) is the one that goes there.
    dy = ((model.height - 1) / 2.0 - model.matrix[1, 2]) / model.matrix[1, 1]
    a = np.arctan(dy)
    c, s = np.cos(a), np.sin(a)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # projector -> look frame
    pose = RigidTransform(look.rotation.T @ rot_x, eye)
    return ProjectorSpec(model=model, pose=pose, defocus_px=defocus_px)


class SimProjector(Projector):
    """The simulated projector: remembers what is on screen when.

    A pattern shown at ``t`` is on screen from ``t + latency_s`` (with a refresh
    rate: from the first refresh after that) until the next one is;
    :meth:`pattern_at` answers for any recent time, so a camera with its own
    latency renders the pattern that was there at its exposure.

    Parameters
    ----------
    spec : ProjectorSpec
        Optics and pose (the pattern size is ``spec.model.size``).
    latency_s : float
        Fault knob: seconds from :meth:`show` until the pattern is really on
        screen (the physical delay).  The host's own estimate,
        ``Projector.latency_s``, starts at the same value unless
        ``host_latency_s`` is given; :func:`scanner.devices.projector_pygame.measure_latency`
        finds the physical one whatever the host believes.
    host_latency_s : float or None
        What the host is told the latency is (None: ``latency_s``).
    name : str
        Name in messages.
    history_s : float
        Patterns replaced longer ago than this are forgotten.
    clock : Clock or None
        The clock patterns are timed on (the timed simulator's); None: real time.
        :meth:`show` returns a time on it.
    refresh_hz : float or None
        Refresh rate, Hz: a pattern goes on screen at the first refresh (the
        multiples of ``1 / refresh_hz`` on the clock) after ``latency_s``; None:
        at once.
    """

    def __init__(self, spec: ProjectorSpec, *, latency_s: float = 0.0,
                 host_latency_s: float | None = None, name: str = "sim",
                 history_s: float = 10.0, clock: Clock | None = None,
                 refresh_hz: float | None = None) -> None:
        super().__init__(name, spec.size, latency_s if host_latency_s is None else host_latency_s)
        if refresh_hz is not None and not (math.isfinite(refresh_hz) and refresh_hz > 0):
            raise ValueError(f"projector refresh rate must be > 0 Hz, got {refresh_hz}")
        self.clock = MONOTONIC if clock is None else clock
        self.refresh_hz = refresh_hz
        self.physical_latency_s = float(latency_s)
        self.spec = spec
        self.history_s = float(history_s)
        self._lock = threading.Lock()
        self._history: list[tuple[float, np.ndarray]] = []  # (on-screen time, pattern)
        self._gone = False

    def disconnect(self) -> None:
        """Fault: the display goes away (cable pulled); later patterns raise ProjectorGone."""
        self._gone = True

    def _show(self, image: np.ndarray) -> None:
        if self._gone:  # as a real display whose cable is pulled: the error, not a dark screen
            raise ProjectorGone(f"projector {self.name}: the display is gone")
        # Stamped before show() reads the clock, so its returned time is never earlier.
        now = self.clock.now()
        on = self.on_screen_from(now)
        pattern = np.array(image, dtype=np.uint8, copy=True)  # the caller may reuse its buffer
        pattern.flags.writeable = False
        with self._lock:
            self._history.append((on, pattern))
            # Keep the pattern on screen at now - history_s and everything after it.
            horizon = now - self.history_s
            first = 0
            while first + 1 < len(self._history) and self._history[first + 1][0] <= horizon:
                first += 1
            del self._history[:first]

    def on_screen_from(self, t: float) -> float:
        """When a pattern shown at ``t`` (s, on :attr:`clock`) is on screen: after the
        latency, at the next refresh (strictly later: one submitted on a refresh misses it)."""
        on = t + self.physical_latency_s
        if self.refresh_hz is None:
            return on
        return (math.floor(on * self.refresh_hz) + 1) / self.refresh_hz

    def show(self, image: np.ndarray) -> float:
        """Put ``image`` on screen (see :meth:`scanner.devices.projector.Projector.show`).

        Returns
        -------
        float
            Time on :attr:`clock` from which the host may take the pattern to be on
            screen: now plus the host's ``latency_s``.
        """
        return super().show(image)  # on self.clock, like every projector

    def pattern_at(self, t: float | None = None) -> np.ndarray | None:
        """The pattern on screen at a time.

        Parameters
        ----------
        t : float or None
            Time on :attr:`clock`, seconds (None: now).

        Returns
        -------
        (H, W) or (H, W, 3) uint8 array or None
            The pattern as shown (grey, or BGR), read-only; None before the first
            pattern is on screen.
        """
        t = self.clock.now() if t is None else t
        with self._lock:
            for on, pattern in reversed(self._history):
                if on <= t:
                    return pattern
        return None

    def _close(self) -> None:
        with self._lock:
            self._history.clear()
