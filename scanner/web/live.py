"""The live camera picture of the web UI: captured in a thread of its own, overlays drawn in,
published as JPEG to whoever watches.

Three modes, set by the bench: ``"free"`` (no job: the loop owns the camera
and the lasers as the page toggles them), ``"placement"`` (a calibration job
waits for the board: plain frames with the board detection, lasers untouched)
and ``"busy"`` (a job is capturing: the loop never touches a device and shows
the job's own frames, if it hands any over).

With the stripe overlay on, the loop captures a laser-off frame and then one
frame per laser switched on alone, like a scan step, so that each laser's
stripe is found against the same background subtraction the scan uses and is
drawn in its own colour; the page is shown the laser frames.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from scanner.errors import TriscanError
from scanner.processing.laser import LineParams, extract_line
from scanner.web.overlay import draw_overlay, encode_jpeg, saturated_mask

if TYPE_CHECKING:
    from scanner.devices.rig import Rig
    from scanner.web.plugins import BoardSeen

log = logging.getLogger(__name__)

__all__ = ["LaserSpec", "LiveSettings", "LiveView"]

#: Seconds a board must stay put (corners within STILL_PX) before it counts as still.
STILL_S = 0.7
STILL_PX = 1.0
#: Highest rate of the live view, frames/s (a camera's; the simulator could go faster).
MAX_FPS = 30.0
#: Seconds a laser-off frame of the stripe overlay is reused (the background of the
#: laser frames); a table move or a control change takes a new one.
OFF_REFRESH_S = 1.0
#: Largest rate at which a job's frames are shown while it scans (frames/s): encoding
#: costs the scan's CPU.
BUSY_FPS = 2.0
#: Width the job's frames are shrunk to before they are encoded, pixels.
BUSY_WIDTH = 640


@dataclass(frozen=True)
class LaserSpec:
    """A laser as the live view knows it: name, firmware output, overlay colour (BGR)."""

    name: str
    output: int
    colour: tuple[int, int, int]


@dataclass
class LiveSettings:
    """What the page chose for the live view."""

    lasers_on: list[str] = field(default_factory=list)
    overlay: dict[str, bool] = field(default_factory=lambda: {
        "stripes": True, "saturation": True, "volume": True, "board": False})
    line: LineParams = field(default_factory=LineParams)
    board: str = "chessboard:9x6:15mm"


class LiveView:
    """The capture loop and the latest published frame.

    Parameters
    ----------
    rig : Rig
        The open rig (camera and board).
    lasers : list of LaserSpec
    device_lock : threading.RLock
        Held around every device command the loop makes; the bench takes it to
        change the mode safely.
    notify : callable
        Called (in the loop's thread) after each published frame.
    """

    def __init__(self, rig: Rig, lasers: list[LaserSpec], device_lock: threading.RLock,
                 notify: Callable[[], None]) -> None:
        self.rig = rig
        self.lasers = lasers
        self.settings = LiveSettings()
        self.device_lock = device_lock
        self._notify = notify
        self.mode = "free"
        self.busy_reason: str | None = None
        self.volume: list[np.ndarray] = []
        self.detector: Callable[[np.ndarray], BoardSeen] | None = None
        #: Called with each BoardSeen while a placement waits (auto-capture).
        self.on_board: Callable[[BoardSeen, bool], None] | None = None
        self.viewers = 0
        self.frame: bytes | None = None  # the latest message for /ws/camera
        self.frame_time = 0.0  # its time.time()
        self.seq = 0
        self._physical: frozenset[str] | None = None  # lasers on as last commanded
        self._off: tuple[np.ndarray, float] | None = None  # laser-off frame, monotonic time
        self._job_frame: tuple[np.ndarray, float] | None = None
        self._job_seq = 0
        self._shown_job_seq = 0
        self._stamps: list[float] = []
        self._stripes: dict[str, np.ndarray] = {}
        self._still_since: float | None = None
        self._last_corners: np.ndarray | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="triscan live view",
                                        daemon=True)
        self.error: str | None = None

    # -- control --------------------------------------------------------------------

    def start(self) -> None:
        """Start the loop."""
        self._thread.start()

    def close(self) -> None:
        """Stop the loop (waits for the frame in hand)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def set_mode(self, mode: str, reason: str | None = None) -> None:
        """``"free"``, ``"placement"`` or ``"busy"``; returns once the loop is out of any
        device command."""
        with self.device_lock:
            self.mode = mode
            self.busy_reason = reason
            self._physical = None  # a job switched the lasers: command them again
            self._off = None
            self._stripes = {}
            self._still_since = None
            self._last_corners = None

    def scene_changed(self) -> None:
        """The table moved or a camera control changed: the kept laser-off frame is old."""
        self._off = None

    def job_frame(self, image: np.ndarray) -> None:
        """A frame a job captured (shown while busy; the job's thread only stores it)."""
        self._job_frame = (image, time.time())
        self._job_seq += 1

    def set_line(self, **changes: float) -> LineParams:
        """Change the stripe extraction of the overlay (``min_contrast``, ``max_width``)."""
        self.settings.line = replace(self.settings.line, **changes)
        return self.settings.line

    # -- the loop -------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._stop.is_set():
            watching = self.viewers > 0 or (self.mode == "placement"
                                            and self.on_board is not None)
            if not watching:
                if self.mode == "free" and self._physical:
                    # Nobody sees the lasers: they go off until a page watches again.
                    try:
                        with self.device_lock:
                            self._switch(frozenset())
                    except TriscanError as exc:
                        log.warning("live view: lasers off: %s", exc)
                time.sleep(0.05)
                continue
            try:
                if self.mode == "busy":
                    self._show_job_frame()
                    time.sleep(0.02)
                    continue
                t0 = time.monotonic()
                with self.device_lock:
                    if self.mode == "placement":
                        self._placement_frame()
                    elif self.mode == "free":
                        self._free_frames()
                self.error = None
                # A camera gives ~30 frames/s; the simulator would give more, for nobody.
                time.sleep(max(0.0, 1.0 / MAX_FPS - (time.monotonic() - t0)))
            except TriscanError as exc:
                # A camera that stalls or a board that is gone: say so on the picture's
                # header and try again shortly (the page shows it; a job reports its own).
                if self.error != str(exc):
                    log.warning("live view: %s", exc)
                self.error = str(exc)
                self._publish(None, {"error": str(exc)})
                time.sleep(0.5)

    def _capture(self, not_before: float | None = None) -> np.ndarray:
        return self.rig.camera.capture(timeout=2.0, not_before=not_before).image

    def _switch(self, on: frozenset[str]) -> float | None:
        """Command the lasers to ``on``; the time after which frames show it, or None if
        nothing changed."""
        if self._physical == on:
            return None
        board = self.rig.controller
        for spec in self.lasers:
            board.set_laser(spec.output, spec.name in on)
        self._physical = on
        return self.rig.camera.clock.now()  # the time frames are stamped on

    def _free_frames(self) -> None:
        s = self.settings
        wanted = [spec for spec in self.lasers if spec.name in s.lasers_on]
        if s.overlay.get("board") and self.detector is not None:
            # Before (and between) calibrations: the board as the routine would see it.
            t = self._switch(frozenset(spec.name for spec in wanted))
            image = self._capture(t)
            seen = self.detector(image)
            self._still(seen)
            self._stripes = {}
            self._publish(image, {}, board=seen)
            return
        if not (s.overlay.get("stripes") and wanted):
            t = self._switch(frozenset(spec.name for spec in wanted))
            image = self._capture(t)
            self._stripes = {}
            self._publish(image, {})
            return
        # A scan step in small: the lasers off, then each on alone.  The laser-off frame
        # is kept a while (the scene is still), so that one laser costs one fresh frame.
        now = time.monotonic()
        if self._off is None or now - self._off[1] > OFF_REFRESH_S:
            t = self._switch(frozenset())
            self._off = (self._capture(t), now)
        off = self._off[0]
        for spec in wanted:
            if self._stop.is_set() or self.mode != "free":
                return
            t = self._switch(frozenset([spec.name]))
            on = self._capture(t)
            self._stripes[spec.name] = extract_line(on, off, s.line).pixels
            self._publish(on, {})
        for name in list(self._stripes):
            if name not in s.lasers_on:
                del self._stripes[name]

    def _placement_frame(self) -> None:
        image = self._capture()
        seen = None
        if self.detector is not None:
            seen = self.detector(image)
            still = self._still(seen)
            if self.on_board is not None:
                self.on_board(seen, still)
        self._publish(image, {}, board=seen)

    def _still(self, seen: BoardSeen) -> bool:
        now = time.monotonic()
        corners = np.asarray(seen.corners, float)
        prev = self._last_corners
        self._last_corners = corners if seen.found else None
        if not seen.found or prev is None or prev.shape != corners.shape or \
                float(np.max(np.abs(prev - corners))) > STILL_PX:
            self._still_since = now if seen.found else None
            return False
        if self._still_since is None:
            self._still_since = now
        return now - self._still_since >= STILL_S

    def _show_job_frame(self) -> None:
        got = self._job_frame
        if got is None or self._job_seq == self._shown_job_seq:
            return
        if self._stamps and time.time() - self._stamps[-1] < 1.0 / BUSY_FPS:
            return
        self._shown_job_seq = self._job_seq
        image = got[0]
        if image.shape[1] > BUSY_WIDTH:  # a glimpse of the scan, not its full frames
            f = BUSY_WIDTH / image.shape[1]
            image = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        self._publish(image, {}, plain=True)

    # -- publishing -----------------------------------------------------------------

    def _publish(self, image: np.ndarray | None, extra: dict[str, Any], *,
                 board: BoardSeen | None = None, plain: bool = False) -> None:
        now = time.time()
        self._stamps = [t for t in self._stamps if now - t < 2.0] + [now]
        fps = (len(self._stamps) - 1) / (self._stamps[-1] - self._stamps[0]) \
            if len(self._stamps) > 2 else 0.0
        header: dict[str, Any] = {
            "seq": self.seq + 1, "t_ms": now * 1000.0, "fps": round(fps, 2),
            "size": list(self.rig.camera.size) if image is None else [image.shape[1],
                                                                      image.shape[0]],
            "busy": self.busy_reason,
            "stripes": {k: len(v) for k, v in self._stripes.items()},
            "saturated": 0, "board": None, "error": None, **extra}
        jpeg = b""
        if image is not None:
            ov = self.settings.overlay
            sat = saturated_mask(image) if ov.get("saturation") and not plain else None
            if sat is not None:
                header["saturated"] = int(sat.sum())
            colours = {spec.name: spec.colour for spec in self.lasers}
            stripes = {} if plain or not ov.get("stripes") else {
                k: (v, colours[k]) for k, v in self._stripes.items() if k in colours}
            drawn = draw_overlay(image, stripes=stripes, saturated=sat,
                                 volume=self.volume if ov.get("volume") and not plain else (),
                                 board=board)
            jpeg = encode_jpeg(drawn)
            if board is not None:
                header["board"] = {"found": board.found, "reason": board.reason,
                                   "corners": len(board.corners),
                                   "still": self._still_since is not None and
                                   time.monotonic() - self._still_since >= STILL_S}
        head = json.dumps(header).encode()
        self.frame = struct.pack("<I", len(head)) + head + jpeg
        self.frame_time = now
        self.seq += 1
        self._notify()
