"""Measuring how late a camera's frame times are, with a laser the camera sees.

A webcam driver may stamp frames when they arrive rather than when they were
exposed, so a frame stamped after a change can still show the world before it
(Horus answers this with a fixed number of frames to throw away per OS).  Here
the lag is measured: a laser is switched at a known time, and for each switch
the frames are classified as changed or not.  A frame stamped ``r`` seconds
after the switch that does not show it proves the lag is at least ``r``; the
first frame that does show it bounds the lag from above.  The result is the
largest lower bound seen, or the median upper bound if that is larger, so that
"stamp - lag >= switch time" keeps only frames that show the switch.
"""

from __future__ import annotations

import logging
import statistics
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.devices.board import Board
from scanner.devices.camera import Camera
from scanner.errors import CameraError, DeviceError

log = logging.getLogger(__name__)

__all__ = ["LagMeasurement", "measure_camera_lag"]


@dataclass(frozen=True)
class LagMeasurement:
    """What :func:`measure_camera_lag` found.

    Attributes
    ----------
    lag_s : float
        Seconds to subtract from the camera's frame times (>= 0).
    stale_s : list of float
        For each switch, the latest frame time of a frame that did not yet show
        it, relative to the board's reply, s (NaN if none came).
    first_s : list of float
        For each switch, the frame time of the first frame that did, relative to
        the moment the command was sent, s.
    frame_period_s : float
        Median spacing of the frames seen, seconds.
    """

    lag_s: float
    stale_s: list[float]
    first_s: list[float]
    frame_period_s: float

    def summary(self) -> str:
        """One line for the terminal."""
        stale = [s for s in self.stale_s if np.isfinite(s)]
        worst = f"{max(stale) * 1e3:.0f} ms" if stale else "none"
        return (f"frame times lag the exposure by {self.lag_s * 1e3:.0f} ms "
                f"({len(self.first_s)} switches; latest stale frame {worst} after a switch, "
                f"first changed frame {statistics.median(self.first_s) * 1e3:.0f} ms median; "
                f"frames every {self.frame_period_s * 1e3:.0f} ms)")


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)


def measure_camera_lag(controller: Board, camera: Camera, laser: int = 0, *,
                       switches: int = 8, timeout_s: float = 3.0) -> LagMeasurement:
    """Measure the camera's timestamp lag by switching a laser.

    Parameters
    ----------
    controller : Board
        The board; ``laser`` must light something the camera sees (the table).
    camera : Camera
        Its ``timestamp_lag_s`` is ignored while measuring (set to 0) and restored.
    laser : int
        Firmware laser output to switch.
    switches : int
        On/off switches measured (alternating).
    timeout_s : float
        Deadline for each switch to show in the frames.

    Returns
    -------
    LagMeasurement

    Raises
    ------
    CameraError
        When the camera does not see the laser change (lens cap, laser not aimed
        at the table, too bright a room), or a switch never shows within
        ``timeout_s``.
    """
    # Switch times, frame times and deadlines are all on the camera's clock (real time
    # on hardware; the timed simulator's otherwise).
    clock = camera.clock
    saved = camera.timestamp_lag_s
    camera.timestamp_lag_s = 0.0
    try:
        controller.lasers_off()
        clock.sleep(0.5)
        off = _grey(camera.capture(timeout=timeout_s, not_before=clock.now()).image)
        controller.set_laser(laser, True)
        clock.sleep(0.5)
        on = _grey(camera.capture(timeout=timeout_s, not_before=clock.now()).image)
        diff = on - off
        threshold = max(20.0, 0.5 * float(np.percentile(diff, 99.9)))
        mask = diff > threshold
        if mask.sum() < 20:
            raise CameraError(f"camera {camera.name} does not see laser {laser} switch on "
                              f"(largest change {diff.max():.0f} grey levels): is the laser "
                              "aimed at the table, the lens cap off?")
        lo, hi = float(off[mask].mean()), float(on[mask].mean())
        state = True
        stale, first, stamps = [], [], []
        for _ in range(switches):
            state = not state
            target = hi if state else lo
            # The laser switches somewhere between sending the command and its reply: a
            # changed frame bounds the lag from above counted from before the command, a
            # stale one from below counted from after the reply, so the round trip (long
            # on a loaded machine) never makes the lag too small.
            before = clock.now()
            controller.set_laser(laser, state)
            t0 = clock.now()
            latest_stale = float("nan")
            while True:
                frame = camera.capture(timeout=timeout_s, not_before=before)
                stamps.append(frame.timestamp)
                level = float(_grey(frame.image)[mask].mean())
                # Changed = at least 85 % of the way to the new level (a frame exposed
                # across the switch is part-lit: it counts as not changed).
                if abs(level - target) <= 0.15 * (hi - lo):
                    first.append(frame.timestamp - before)
                    break
                latest_stale = max(frame.timestamp - t0, latest_stale) \
                    if np.isfinite(latest_stale) else frame.timestamp - t0
                if clock.now() - t0 > timeout_s:
                    raise CameraError(f"camera {camera.name} never showed laser {laser} "
                                      f"switching {'on' if state else 'off'} within "
                                      f"{timeout_s:.1f} s")
            stale.append(latest_stale)
            clock.sleep(0.05 + 0.1 * np.random.default_rng(len(first)).random())  # vary phase
        known = [s for s in stale if np.isfinite(s)]
        lag = max(max(known, default=0.0), min(first), 0.0)
        gaps = np.diff(np.sort(stamps))
        period = float(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else 0.0
        result = LagMeasurement(lag, stale, first, period)
        log.info("camera %s: %s", camera.name, result.summary())
        return result
    finally:
        camera.timestamp_lag_s = saved
        try:
            controller.lasers_off(quiet=True)
        except DeviceError:
            pass  # the caller's own error path reports a dead board
