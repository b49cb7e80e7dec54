"""A simulated camera that reads its sibling devices' state.

At each capture it asks the virtual firmware where the table is and which
lasers are on at the moment of exposure, and the simulated projector (if any)
which pattern is on screen then, and renders that.  Fault-injection
knobs reproduce what real webcams do: latency (frames that show the world as
it was a moment ago), dropped frames, a disconnect after N frames.
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from scanner.camera import Camera
from scanner.errors import CameraError
from sim.firmware import FirmwareState
from sim.projector import SimProjector
from sim.render import Renderer

__all__ = ["BoardState", "SimCamera"]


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
    drop_every : int or None
        Every n-th frame never arrives (the capture times out).
    disconnect_after : int or None
        After this many frames the camera is gone (``CameraError``).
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
        drop_every: int | None = None,
        disconnect_after: int | None = None,
        projector: SimProjector | None = None,
    ) -> None:
        super().__init__("sim", renderer.rig.camera.size)
        self.renderer = renderer
        self.firmware = firmware
        self.latency_s = latency_s
        self.drop_every = drop_every
        self.disconnect_after = disconnect_after
        self.projector = projector
        self.frames_rendered = 0
        self.render_seconds = 0.0
        self._attempts = 0

    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        self._attempts += 1
        if self.disconnect_after is not None and self.frames_rendered >= self.disconnect_after:
            raise CameraError(f"camera {self.name} disconnected")
        if self.drop_every and self._attempts % self.drop_every == 0:
            time.sleep(timeout)
            raise CameraError(f"camera {self.name} delivered no frame within {timeout:.1f} s")
        now = time.monotonic()
        if not_before is not None and now - self.latency_s < not_before:
            # Wait for the pipeline to catch up rather than render frames that would be dropped.
            wait = not_before + self.latency_s - now
            if wait > timeout:
                time.sleep(timeout)
                raise CameraError(f"camera {self.name} delivered no fresh frame in {timeout:.1f} s")
            time.sleep(wait)
            now = time.monotonic()
        stamp = now - self.latency_s
        state = self.firmware.state_at(stamp)
        pattern = None if self.projector is None else self.projector.pattern_at(stamp)
        t0 = time.perf_counter()
        image = self.renderer.render(state.angle_deg, state.lasers, pattern=pattern)
        self.render_seconds += time.perf_counter() - t0
        self.frames_rendered += 1
        return image, stamp
