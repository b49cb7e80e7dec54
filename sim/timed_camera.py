"""The timed simulated camera: frames on a frame clock, delivered late, on simulated time.

:class:`TimedCamera` is a :class:`sim.camera.SimCamera` whose frames come as a
streaming webcam's do (see :mod:`sim.timing`): the sensor exposes frame ``k``
from ``start(k)`` to ``start(k) + exposure`` whether or not anybody reads it;
the frame reaches the driver ``latency`` later, into one of a few buffers, and
waits there until the host reads it (a frame that finds no free buffer is
lost, as with V4L2).  A capture reads the queued frames in order, skipping
stale ones without rendering them, and otherwise sleeps on the shared
:class:`~sim.clock.SimClock` until the next frame is delivered.  Only frames
that are returned are rendered, at the state of the scene at their exposure
start, so rendering time never reaches the clock.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from scanner.devices.clock import Clock
from scanner.errors import CameraFrameTimeout
from sim.camera import BoardState, SimCamera
from sim.projector import SimProjector
from sim.render import Renderer
from sim.timing import TimingModel

__all__ = ["FrameTiming", "TimedCamera"]

_KEEP = 10_000  # frames whose start and loss stay known (5 minutes at 30 frames/s)


@dataclass(frozen=True)
class FrameTiming:
    """When one frame returned by a capture was exposed, delivered and read (s, on the clock).

    Attributes
    ----------
    sequence : int
        The sensor's frame number (V4L2's ``sequence``): a dropped frame leaves a gap.
    start, end : float
        Exposure start (the frame's timestamp, before any ``stamp_lag_s``) and end.
    delivered : float
        When it reached the driver's queue (``end + latency``).
    read : float
        When the host's capture returned it (later than ``delivered`` if it waited queued).
    """

    sequence: int
    start: float
    end: float
    delivered: float
    read: float


class TimedCamera(SimCamera):
    """A simulated camera on a frame clock (see the module docstring and :mod:`sim.timing`).

    Parameters
    ----------
    renderer : Renderer
        Renders the scene.
    firmware : BoardState
        The board whose state at each exposure start the frames show (on ``clock``).
    clock : Clock
        The shared clock (a :class:`~sim.clock.SimClock`); captures sleep on it.
    timing : TimingModel
        Frame rate, exposure, latency, jitter, drops, buffers.
    seed : int
        Seed of the jitter and of the dropped frames.
    extra_latency_s : float
        Added to ``timing.latency_s`` (the ``latency_s`` fault of the simulator), s.
    stamp_lag_s : float
        Fault: frame times this much later than the exposure start, s.
    timestamp_lag_s : float
        The host's correction (see :class:`scanner.devices.camera.Camera`), s.
    disconnect_after : int or None
        After this many frames the camera is gone.
    projector : SimProjector or None
        The projector whose pattern the frames show.

    Attributes
    ----------
    timings : deque of FrameTiming
        The most recent frames returned, oldest first.
    lost : int
        Frames lost on the way (``drop_rate``) so far.
    overflowed : int
        Frames lost because every driver buffer was full.
    """

    streaming = True

    def __init__(
        self,
        renderer: Renderer,
        firmware: BoardState,
        clock: Clock,
        timing: TimingModel,
        *,
        seed: int = 0,
        extra_latency_s: float = 0.0,
        stamp_lag_s: float = 0.0,
        timestamp_lag_s: float = 0.0,
        disconnect_after: int | None = None,
        projector: SimProjector | None = None,
    ) -> None:
        super().__init__(renderer, firmware, latency_s=timing.latency_s + extra_latency_s,
                         stamp_lag_s=stamp_lag_s, timestamp_lag_s=timestamp_lag_s,
                         disconnect_after=disconnect_after, projector=projector)
        self.clock = clock
        self.timing = timing
        self.opened = clock.now()  # the stream starts when the camera is opened
        self.timings: collections.deque[FrameTiming] = collections.deque(maxlen=10_000)
        self.lost = 0
        self.overflowed = 0
        self._rng = np.random.default_rng(seed)
        # Per frame (jitter s, lost?), drawn in frame order so a seed always gives the same.
        self._drawn: dict[int, tuple[float, bool]] = {}
        self._next_draw = 0
        self._next = 0  # first frame not yet delivered to the driver
        # Frames in the driver's buffers: (k, exposure start, exposure end, delivered).
        self._queue: collections.deque[tuple[int, float, float, float]] = collections.deque()
        # (time of a control change, the values before it): frames show the controls of
        # their exposure start, however late they are read.
        self._control_log: collections.deque[tuple[float, dict[str, int]]] = \
            collections.deque(maxlen=64)

    # ------------------------------------------------------------------ frame clock

    @property
    def frame_exposure_s(self) -> float:
        """Exposure of the frames now, s: the model's, else the exposure control's, at most
        one frame period."""
        exposure = self.timing.exposure_s
        if exposure is None:
            exposure = super()._exposure_s() or self.timing.period_s
        return min(float(exposure), self.timing.period_s)

    def _exposure_s(self) -> float | None:
        return self.frame_exposure_s  # what the camera really does, as a driver reports it

    def _draw(self, k: int) -> tuple[float, bool]:
        while self._next_draw <= k:
            jitter = 0.0
            if self.timing.jitter_s > 0.0:
                quarter = self.timing.period_s / 4.0
                jitter = float(np.clip(self._rng.normal(0.0, self.timing.jitter_s),
                                       -quarter, quarter))
            lost = bool(self.timing.drop_rate > 0.0 and self._rng.random() < self.timing.drop_rate)
            self._drawn[self._next_draw] = (jitter, lost)
            self._next_draw += 1
        return self._drawn[k]

    def frame_start(self, k: int) -> float:
        """Exposure start of sensor frame ``k`` (>= 0, one of the last 10000 delivered or
        later), seconds on the clock."""
        jitter, _ = self._draw(k)
        return self.opened + self.timing.phase_s + k * self.timing.period_s + jitter

    def frame_lost(self, k: int) -> bool:
        """True when sensor frame ``k`` is lost on the way (never delivered)."""
        return self._draw(k)[1]

    def frame_delivery(self, k: int) -> float:
        """When sensor frame ``k`` reaches the driver (exposure end + latency), s on the clock."""
        return self.frame_start(k) + self.frame_exposure_s + self.latency_s

    def _deliver_until(self, t: float) -> None:
        """Put every frame delivered up to ``t`` into the driver's queue (or lose it)."""
        while True:
            k = self._next
            delivered = self.frame_delivery(k)
            if delivered > t:
                return
            if self.frame_lost(k):
                self.lost += 1
            elif len(self._queue) >= self.timing.buffers:
                self.overflowed += 1  # no free buffer: the driver drops the new frame
            else:
                start = self.frame_start(k)
                self._queue.append((k, start, delivered - self.latency_s, delivered))
            self._next += 1
            self._drawn.pop(k - _KEEP, None)  # keep the table small

    def _next_delivery(self) -> float:
        """When the next frame that will reach the driver arrives, s on the clock."""
        k = self._next
        while self.frame_lost(k):
            k += 1
        return self.frame_delivery(k)

    # ------------------------------------------------------------------ capture

    def discard(self, count: int, *, timeout: float = 5.0) -> None:
        """Read and throw away the next ``count`` frames without rendering them.

        What a host that reads frames it does not decode (a fixed "flush") gets
        in device time, at no rendering cost.

        Raises
        ------
        CameraFrameTimeout
            When no frame comes within ``timeout`` s on the clock.
        """
        for _ in range(count):
            deadline = self.clock.now() + timeout
            while True:
                self._deliver_until(self.clock.now())
                if self._queue:
                    self._queue.popleft()
                    break
                arrives = self._next_delivery()
                if arrives > deadline:
                    self.clock.sleep_until(deadline)
                    raise CameraFrameTimeout(f"camera {self.name} delivered no frame within "
                                             f"{timeout:.1f} s")
                self.clock.sleep_until(arrives)

    def _frame_period_s(self) -> float | None:
        return self.timing.period_s

    def _set_control(self, name: str, value: int) -> None:
        before = dict(self._values)
        super()._set_control(name, value)
        self._control_log.append((self.clock.now(), before))

    def render_at(self, exposed: float) -> np.ndarray:
        """Render the scene as it was at ``exposed`` (s), with the controls set then."""
        now_values = self._values
        values = now_values
        for changed, before in reversed(self._control_log):
            if exposed >= changed:
                break
            values = before  # exposed before this change: the values before it
        self._values = values
        try:
            return super().render_at(exposed)
        finally:
            self._values = now_values

    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        self._attempts += 1
        self._check_connected()
        clock = self.clock
        deadline = clock.now() + timeout
        while True:
            self._deliver_until(clock.now())
            while self._queue:
                k, start, end, delivered = self._queue.popleft()
                stamp = start + self.stamp_lag_s
                if not_before is not None and stamp < not_before:
                    continue  # stale: straight back to the driver, never rendered
                image = self.render_at(start)
                self.timings.append(FrameTiming(k, start, end, delivered, clock.now()))
                return image, stamp
            arrives = self._next_delivery()
            if arrives > deadline or not math.isfinite(arrives):
                clock.sleep_until(deadline)
                raise CameraFrameTimeout(f"camera {self.name} delivered no fresh frame within "
                                         f"{timeout:.1f} s")
            clock.sleep_until(arrives)
