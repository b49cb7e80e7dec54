"""Opening a real scanner: the board, the camera and the projector named by the device profile.

Command-line options override the profile; whatever is missing from both is
a one-line error that says how to name it.  Everything opened is closed again
(lasers off, projector blanked) if a later device fails to open, so a wrong
camera path never leaves a laser on.
"""

from __future__ import annotations

import logging
from pathlib import Path

from scanner.devices.camera import Camera
from scanner.devices.controller import Controller
from scanner.devices.profile import DeviceProfile, default_profile_path
from scanner.devices.projector import Projector
from scanner.devices.rig import HardwareOptions, Rig
from scanner.errors import DeviceError, InputError

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_CAMERA_LAG_S", "Hardware", "load_profile", "open_hardware"]

#: Frame-time lag assumed until ``triscan devices latency`` has measured it, seconds:
#: about three frames at 30 fps, more than the 0.03-0.1 s USB webcams usually show.
DEFAULT_CAMERA_LAG_S = 0.1


def load_profile(path: str | Path | None) -> tuple[DeviceProfile, Path]:
    """The profile at ``path`` (or the default path); an empty one if the default is absent.

    Raises
    ------
    InputError
        For a named profile that does not exist, or any broken profile.
    """
    if path is not None:
        return DeviceProfile.load(path), Path(path)
    default = default_profile_path()
    if default.exists():
        return DeviceProfile.load(default), default
    return DeviceProfile(), default


class Hardware(Rig):
    """The open devices of a real scanner; close (or use as a context manager) to release.

    Attributes
    ----------
    profile : DeviceProfile
    profile_path : Path
    notes_list : list of str
        Things the user should know (an unmeasured latency, another camera on the node).
    """

    def __init__(self, controller: Controller | None, camera: Camera,
                 projector: Projector | None, profile: DeviceProfile, profile_path: Path,
                 notes: list[str] | None = None,
                 options: HardwareOptions | None = None) -> None:
        self._controller = controller
        self._camera = camera
        self._projector = projector
        self.profile = profile
        self.profile_path = profile_path
        self.profile_file = profile_path
        self.notes_list = list(notes or [])
        self.options = options or HardwareOptions(profile=profile_path)

    @property
    def camera(self) -> Camera:
        """The camera (V4L2)."""
        return self._camera

    @property
    def controller(self) -> Controller:
        """The board, identified."""
        if self._controller is None:
            raise DeviceError("this rig was opened without a board (no turntable or lasers)")
        return self._controller

    @property
    def has_board(self) -> bool:
        """True when the board was opened."""
        return self._controller is not None

    @property
    def projector(self) -> Projector | None:
        """The projector window, or None."""
        return self._projector

    def describe(self) -> str:
        """One line: the board's port, the camera and the projector."""
        parts = []
        if self._controller is not None:
            parts.append(f"board on {self._controller.port}")
        parts.append(f"camera {self._camera.name} {self._camera.size[0]}x{self._camera.size[1]}")
        if self._projector is not None:
            parts.append(f"projector {self._projector.name}")
        return ", ".join(parts)

    def notes(self) -> list[str]:
        """Things the user should know (an unmeasured latency, another camera on the node)."""
        return list(self.notes_list)

    def camera_controls(self) -> tuple[dict, dict]:
        """The profile's camera controls for laser frames and for the colour frame, when the
        profile's camera is the one open (else none)."""
        cp = self.profile.camera
        if cp is not None and cp.path == self._camera.name:
            return dict(cp.controls), dict(cp.texture_controls)
        return {}, {}

    def release(self) -> None:
        """Everything released; never raises for a lost device."""
        try:
            if self._controller is not None:
                self._controller.close()
        finally:
            try:
                if self._projector is not None:
                    self._projector.close()
            finally:
                self._camera.close()


def open_hardware(profile_path: str | Path | None = None, *, port: str | None = None,
                  video: str | None = None, display: int | None = None,
                  board: bool = True, projector: bool = False,
                  timeout_s: float = 2.0) -> Hardware:
    """Open the scanner's devices.

    Parameters
    ----------
    profile_path : str, Path or None
        Device profile (default ``~/.config/triscan/devices.json`` if present).
    port : str or None
        Serial port of the board; overrides the profile's.
    video : str or None
        Camera node (``/dev/video0``); overrides the profile's camera path
        (the profile's format, size and controls still apply if it is the same node).
    display : int or None
        The projector's display; overrides the profile's.
    board : bool
        Open the board (a projector-only rig has none).
    projector : bool
        Open the projector window.
    timeout_s : float
        Deadline of each reply from the board.

    Returns
    -------
    Hardware

    Raises
    ------
    InputError
        When no port or camera is named anywhere.
    DeviceError
        When a device cannot be opened or identified (the message names it).
    """
    from scanner.devices.v4l2 import V4L2Camera

    profile, path = load_profile(profile_path)
    notes: list[str] = []
    controller = cam = proj = None
    try:
        if board:
            port = port or (profile.serial.port if profile.serial else None)
            if not port:
                raise InputError(f"no scanner board named: give --port PORT, or save one in the "
                                 f"device profile {path} with `triscan devices set --port PORT`")
            baud = profile.serial.baudrate if profile.serial and profile.serial.port == port \
                else 115200
            controller = Controller(port, baudrate=baud, timeout=timeout_s)
            info = controller.identify()
            log.info("firmware %s %s on %s", info.name, info.version, port)
        if projector:
            from scanner.devices.projector_pygame import PygameProjector

            pp = profile.projector
            disp = display if display is not None else (pp.display if pp else 1)
            plat = pp.latency_s if pp and pp.display == disp and pp.latency_s is not None \
                else None
            if plat is None:
                notes.append(f"projector on display {disp}: latency not measured, assuming "
                             "0.2 s (run `triscan devices latency --projector`)")
                plat = 0.2
            proj = PygameProjector(display=disp, latency_s=plat)
        cp = profile.camera
        node = video or (cp.path if cp else None)
        if not node:
            raise InputError(f"no camera named: give --video /dev/videoN, or save one in the "
                             f"device profile {path} with `triscan devices set --video DEVICE`")
        same = cp is not None and cp.path == node
        lag = cp.latency_s if same and cp.latency_s is not None else None
        if lag is None:
            lag = DEFAULT_CAMERA_LAG_S
            notes.append(f"camera {node}: frame-time lag not measured, assuming "
                         f"{DEFAULT_CAMERA_LAG_S:.2f} s (run `triscan devices latency`)")
        if same:
            cam = V4L2Camera(node, pixel_format=cp.pixel_format, size=cp.size,
                             buffers=cp.buffers, controls=cp.controls, timestamp_lag_s=lag)
            if cp.card and cam.card != cp.card:
                notes.append(f"camera {node} is now {cam.card!r}, the profile was made with "
                             f"{cp.card!r}: check the calibration still fits")
        else:
            cam = V4L2Camera(node, timestamp_lag_s=lag)
        options = HardwareOptions(profile=None if profile_path is None else Path(profile_path),
                                  port=port, video=video, display=display,
                                  projector=projector, board=board, timeout_s=timeout_s)
        return Hardware(controller, cam, proj, profile, path, notes, options)
    except BaseException:
        if controller is not None:
            try:
                controller.lasers_off(quiet=True)
            finally:
                controller.close()
        if cam is not None:
            cam.close()
        if proj is not None:
            proj.close()
        raise
