"""A simulated camera that reads its sibling devices' state.

At each capture it asks the virtual firmware where the table is and which
lasers are on at the moment of exposure, and the simulated projector (if any)
which pattern is on screen then, and renders that.  Fault-injection
knobs reproduce what real webcams do: latency (frames that show the world as
it was a moment ago), timestamps that lag the exposure (a driver stamping
frames on arrival), dropped frames, a disconnect after N frames.  It has the
controls a webcam has (brightness, gain, exposure, auto exposure), applied to
the rendered frame.
"""

from __future__ import annotations

import time
from typing import Protocol

import cv2
import numpy as np

from scanner.devices.camera import Camera, Control, FormatInfo
from scanner.errors import CameraFrameTimeout, CameraGone
from sim.firmware import FirmwareState
from sim.projector import SimProjector
from sim.render import Renderer

__all__ = ["BoardState", "SimCamera"]

_AUTO_EXPOSURE_MENU = {1: "Manual Mode", 3: "Aperture Priority Mode"}
# name: (kind, minimum, maximum, step, default)
_CONTROLS: dict[str, tuple[str, int, int, int, int]] = {
    "brightness": ("integer", -64, 64, 1, 0),
    "gain": ("integer", 0, 100, 1, 0),
    "auto_exposure": ("menu", 1, 3, 1, 1),
    "exposure_time_absolute": ("integer", 1, 5000, 1, 100),  # 100 µs units: 10 ms
}


class BoardState(Protocol):
    """Anything that says what the scanner board is doing at a ``time.monotonic`` time."""

    def state_at(self, t: float | None = None) -> FirmwareState: ...


class SimCamera(Camera):
    """Camera backend rendering the simulated scene.

    Parameters
    ----------
    renderer : Renderer
        Renders the scene at a table angle with lasers on or off.
    firmware : BoardState
        The board (virtual firmware, or the real one under simavr) whose table
        angle and laser outputs the frames show.
    latency_s : float
        Age of the scene a frame shows when it is delivered (a webcam's pipeline
        delay); frame timestamps are the true exposure time.
    stamp_lag_s : float
        Fault: reported frame times are this much later than the true exposure
        (what ``timestamp_lag_s``, measured by ``triscan devices latency``, corrects).
    timestamp_lag_s : float
        The correction the host applies (see :class:`scanner.devices.camera.Camera`).
    drop_every : int or None
        Every n-th frame never arrives (the capture times out with
        :class:`~scanner.errors.CameraFrameTimeout`).
    disconnect_after : int or None
        After this many frames the camera is gone (:class:`~scanner.errors.CameraGone`,
        as a V4L2 camera whose cable is pulled).
    projector : SimProjector or None
        The projector whose pattern on screen at the exposure time the frames
        show (the renderer must have its :class:`~sim.projector.ProjectorSpec`).
    """

    def __init__(
        self,
        renderer: Renderer,
        firmware: BoardState,
        *,
        latency_s: float = 0.0,
        stamp_lag_s: float = 0.0,
        timestamp_lag_s: float = 0.0,
        drop_every: int | None = None,
        disconnect_after: int | None = None,
        projector: SimProjector | None = None,
    ) -> None:
        super().__init__("sim", renderer.rig.camera.size, timestamp_lag_s=timestamp_lag_s)
        self.renderer = renderer
        self.firmware = firmware
        self.latency_s = latency_s
        self.stamp_lag_s = stamp_lag_s
        self.drop_every = drop_every
        self.disconnect_after = disconnect_after
        self.projector = projector
        self.frames_rendered = 0
        self.render_seconds = 0.0
        self._attempts = 0
        self._values = {k: v[4] for k, v in _CONTROLS.items()}

    def _check_connected(self) -> None:
        # Once gone, everything fails as on a V4L2 camera whose cable is pulled.
        if self.disconnect_after is not None and self.frames_rendered >= self.disconnect_after:
            raise CameraGone(f"camera {self.name} disconnected")

    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        self._attempts += 1
        self._check_connected()
        if self.drop_every and self._attempts % self.drop_every == 0:
            time.sleep(timeout)
            raise CameraFrameTimeout(f"camera {self.name} delivered no frame within "
                                     f"{timeout:.1f} s")
        now = time.monotonic()
        # Reported time of a frame delivered now: exposed latency_s ago, stamped stamp_lag_s late.
        offset = self.stamp_lag_s - self.latency_s
        if not_before is not None and now + offset < not_before:
            # Wait for the pipeline to catch up rather than render frames that would be dropped.
            wait = not_before - offset - now
            if wait > timeout:
                time.sleep(timeout)
                raise CameraFrameTimeout(f"camera {self.name} delivered no fresh frame within "
                                         f"{timeout:.1f} s")
            time.sleep(wait)
            now = time.monotonic()
        exposed = now - self.latency_s
        return self.render_at(exposed), exposed + self.stamp_lag_s

    def render_at(self, exposed: float) -> np.ndarray:
        """Render the scene as it is at time ``exposed`` (s, on the board's clock): table
        angle, lasers and the projector's pattern then, with the camera's controls applied."""
        state = self.firmware.state_at(exposed)
        pattern = None if self.projector is None else self.projector.pattern_at(exposed)
        t0 = time.perf_counter()
        image = self.renderer.render(state.angle_deg, state.lasers, pattern=pattern)
        image = self._apply_controls(image)
        self.render_seconds += time.perf_counter() - t0
        self.frames_rendered += 1
        return image

    def _apply_controls(self, image: np.ndarray) -> np.ndarray:
        """Exposure and gain scale the signal, brightness offsets it (on the encoded image)."""
        v = self._values
        scale = v["exposure_time_absolute"] / 100.0 * (1.0 + v["gain"] / 25.0)
        if scale == 1.0 and v["brightness"] == 0:
            return image
        return cv2.convertScaleAbs(image, alpha=scale, beta=float(v["brightness"]))

    def _controls(self) -> dict[str, Control]:
        self._check_connected()
        auto = self._values["auto_exposure"] == 3
        out = {}
        for name, (kind, lo, hi, step, default) in _CONTROLS.items():
            out[name] = Control(name, kind, lo, hi, step, default, self._values[name],
                                dict(_AUTO_EXPOSURE_MENU) if kind == "menu" else {},
                                inactive=auto and name == "exposure_time_absolute")
        return out

    def _set_control(self, name: str, value: int) -> None:
        self._check_connected()
        self._values[name] = int(value)

    def _exposure_s(self) -> float | None:
        return self._values["exposure_time_absolute"] * 1e-4

    def formats(self) -> list[FormatInfo]:
        return [FormatInfo("BGR3", "rendered BGR", [self.size])]
