"""Scans paced to a streaming camera's frames: the camera never waits for the host.

A webcam exposes frames back to back on its own frame clock and delivers each
one a pipeline latency later (often 100-200 ms, several frames).  Waiting for a
frame to be *delivered* before the next laser switch, as a simple loop does,
costs that latency on every frame.  Here the switches are timed against the
frame clock instead:

* :class:`FrameClock` learns where exposures start (period and phase) from the
  timestamps of the frames read, which are exposure starts (the camera
  subtracts its measured ``timestamp_lag_s``, see ``triscan devices latency``).
* :class:`PacedCapture` applies each :class:`Shot` (a device state: lasers,
  a pattern, camera controls) as soon as the previous shot's frame has ended
  its exposure, predicts the first frame that starts after the new state holds,
  and waits only for that exposure to end, while it keeps reading the frames
  delivered meanwhile.  Frames are assigned to shots **by their exposure
  interval**, never by prediction: a frame is used for a shot only if its
  exposure began after the shot's state held and ended before the next change
  was sent (the freshness rule); a shot whose frame was lost or mispredicted is
  reported, and its step is shot again.
* :class:`StepWorker` processes and records steps in a thread beside the
  capture, through a bounded queue (memory stays flat; a slow disk slows the
  scan instead of filling memory), so the table turns while the previous step
  is processed.

Everything runs on the camera's :class:`~scanner.devices.clock.Clock` from one
thread (the worker never waits on it), so the timed simulator measures a paced
scan's device time exactly.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from scanner.devices.board import Board
from scanner.devices.camera import Camera, Frame
from scanner.errors import CameraError, CameraFrameTimeout, InputError

log = logging.getLogger(__name__)

__all__ = ["FrameClock", "PacedCapture", "Shot", "StepWorker", "can_pace", "use_pacing"]

T = TypeVar("T")


def can_pace(camera: Camera, board: object) -> bool:
    """True when a scan can be paced: a streaming camera and a board that moves without
    blocking (``move_to(..., wait=False)`` and ``wait_moves``)."""
    return bool(getattr(camera, "streaming", False)) and callable(getattr(board, "wait_moves",
                                                                         None))


def use_pacing(pacing: str, camera: Camera, board: object) -> bool:
    """Whether a scan with ``pacing`` (``"auto"``, ``"stream"`` or ``"wait"``) is paced.

    Raises
    ------
    InputError
        For ``"stream"`` where :func:`can_pace` says no.
    """
    paced = can_pace(camera, board)
    if pacing == "stream" and not paced:
        raise InputError(f"pacing 'stream' needs a streaming camera and a board that moves "
                         f"without blocking; camera {camera.name} or board "
                         f"{getattr(board, 'port', '?')} is not (use pacing 'wait')")
    return paced and pacing != "wait"


class FrameClock:
    """Where a camera's exposures start: ``t = phase + k * period`` (s, on its clock).

    Parameters
    ----------
    period_s : float or None
        The frame period the camera says it runs at (1 / frame rate), s; None:
        learned from the frame times.
    window : int
        Frame times kept for the fit.

    Notes
    -----
    Frames may be missing (dropped, or skipped unread), so each time is placed
    on the grid by rounding, and period and phase are a least-squares line
    through the recent times.  The residual spread (jitter) sets the guard
    times of :class:`PacedCapture`.
    """

    def __init__(self, period_s: float | None = None, *, window: int = 48) -> None:
        if period_s is not None and not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"frame period must be > 0 s, got {period_s}")
        self._nominal = period_s
        self._stamps: collections.deque[float] = collections.deque(maxlen=window)
        self.period_s: float | None = period_s
        self.phase_s: float | None = None  # the start of the latest frame seen, fitted
        self.jitter_s = 0.0
        self.fitted = False  # True once enough frames gave period, phase and jitter

    @property
    def ready(self) -> bool:
        """True once the period and phase are known."""
        return self.period_s is not None and self.phase_s is not None

    def observe(self, stamp: float) -> None:
        """Add the exposure start of a frame read, s (frames in any order)."""
        if not math.isfinite(stamp):
            return
        self._stamps.append(float(stamp))
        t = np.array(sorted(self._stamps))
        if self.period_s is None:  # no period told: a first guess from the spacing
            gaps = np.diff(t)
            gaps = gaps[gaps > 1e-6]
            if len(gaps) < 2:
                self.phase_s = float(t[-1])
                return
            self.period_s = float(np.median(gaps[gaps < 1.5 * np.min(gaps)]))
        period = self.period_s
        last = t[-1]
        k = np.rint((t - last) / period)
        self.phase_s = float(last)
        if len(t) >= 4 and np.ptp(k) >= 3:
            slope, icept = np.polyfit(k, t, 1)
            if abs(slope - period) < 0.05 * period:  # a bad fit must not derail the grid
                self.period_s = float(slope)
                self.phase_s = float(icept)
                resid = t - (icept + slope * k)
                n = len(t)
                # Spread of a new frame about the fitted grid: its own jitter plus the
                # line's uncertainty where it is used (at the newest frame, the fit's end).
                sigma = float(np.sqrt(np.sum(resid ** 2) / (n - 2)))
                lever = (k[-1] - k.mean()) ** 2 / max(float(np.sum((k - k.mean()) ** 2)), 1e-12)
                self.jitter_s = sigma * math.sqrt(1.0 + 1.0 / n + lever)
                self.fitted = n >= 8

    def next_start(self, after: float) -> float:
        """The first exposure start at or after ``after`` (s) on the grid.

        Raises
        ------
        RuntimeError
            Before the clock is :attr:`ready`.
        """
        if self.period_s is None or self.phase_s is None:
            raise RuntimeError("frame clock not learned yet")
        k = math.ceil((after - self.phase_s) / self.period_s - 1e-9)
        return self.phase_s + k * self.period_s


@dataclass(frozen=True)
class Shot:
    """One frame a step needs and the device state it must show.

    Attributes
    ----------
    name : str
        What the frame is (``"off"``, a laser's name, ``"pattern_03"``).
    apply : callable
        Puts the devices in that state (switches lasers, shows a pattern, sets
        controls) and returns the time, on the camera's clock, from which the
        state holds (a board's acknowledgement, the projector's next refresh).
    exposure_s : float or None
        Exposure time of the frame, s; None: one frame period (the most it can be).
    """

    name: str
    apply: Callable[[], float]
    exposure_s: float | None = None


@dataclass
class _Slot:
    key: Hashable
    name: str
    held_from: float  # the state holds from here ...
    exposure_s: float
    held_to: float = math.inf  # ... until here (inf: still holding)
    frame: Frame | None = None
    missed: bool = False

    @property
    def resolved(self) -> bool:
        return self.frame is not None or self.missed


class PacedCapture:
    """Shots timed to a streaming camera's frames, frames assigned by exposure interval.

    Parameters
    ----------
    camera : Camera
        A streaming camera (``camera.streaming``); its clock is the one used.
    timeout_s : float
        A shot whose frame has not come this long after its state ended raises
        :class:`~scanner.errors.CameraFrameTimeout` (the camera stopped).
    min_guard_s : float
        Least margin kept between a state change and an exposure edge, s; the
        guard grows with the measured jitter (``guard_sigmas`` sigma), and is an
        eighth of a frame until the jitter is measured.
    guard_sigmas : float
        The guard in standard deviations of a frame's start about the predicted
        grid: 4 where a missed frame costs a step taken again, less where
        :meth:`complete` takes a missed shot again on the spot.
    on_frame : callable or None
        Called as ``on_frame(key, name, frame)`` as soon as a shot has its frame
        (a frame once assigned is final), e.g. to decode frames as they come.

    Attributes
    ----------
    frame_clock : FrameClock
        The camera's frame grid as learned.
    frames_read : int
        Frames read and considered (stale ones are dropped unread).
    """

    def __init__(self, camera: Camera, *, timeout_s: float = 5.0,
                 min_guard_s: float = 0.002, guard_sigmas: float = 4.0,
                 on_frame: Callable[[Hashable, str, Frame], None] | None = None) -> None:
        self.camera = camera
        self.clock = camera.clock
        self.timeout_s = float(timeout_s)
        self.min_guard_s = float(min_guard_s)
        self.guard_sigmas = float(guard_sigmas)
        self.on_frame = on_frame
        self.frame_clock = FrameClock(camera.frame_period_s)
        self.frames_read = 0
        self._slots: list[_Slot] = []
        self._still_since = -math.inf

    # ------------------------------------------------------------------ timing

    @property
    def guard_s(self) -> float:
        """Margin around exposure edges, s: 4x the jitter, at least ``min_guard_s``, at most
        a quarter frame."""
        period = self.frame_clock.period_s or 0.0
        if not period:
            return self.min_guard_s
        if not self.frame_clock.fitted:
            return 0.125 * period  # jitter not measured yet: an eighth of a frame
        return min(max(self.min_guard_s, self.guard_sigmas * self.frame_clock.jitter_s),
                   0.25 * period)

    def start(self) -> None:
        """Learn the frame clock from the first frames (a few frame periods).

        Raises
        ------
        CameraFrameTimeout
            When the camera delivers too few frames within ``timeout_s``.
        """
        deadline = self.clock.now() + self.timeout_s
        seen = 0
        while not self.frame_clock.ready or seen < 3:
            frame = self.camera.read(deadline)
            if frame is None:
                raise CameraFrameTimeout(f"camera {self.camera.name} delivered {seen} frames "
                                         f"in {self.timeout_s:.1f} s (a scan needs a stream)")
            self.frame_clock.observe(frame.timestamp)
            seen += 1

    # ------------------------------------------------------------------ actions

    def _close_open(self) -> None:
        """A state change is about to be sent: the open shot's state ends now."""
        now = self.clock.now()
        for slot in self._slots:
            if slot.held_to == math.inf:
                slot.held_to = now

    def take(self, key: Hashable, shots: Sequence[Shot], *, hold: bool = False) -> None:
        """Apply each shot's state in turn, each after the previous shot's frame has ended
        its exposure; returns after the last shot's exposure (its frame comes later).

        Parameters
        ----------
        key : hashable
            Groups the shots (a step); :meth:`finished` and :meth:`failed` return it.
        shots : sequence of Shot
        hold : bool
            Hold each state until a frame exposed in it has been *delivered* (no
            prediction: a frame latency per shot, but it cannot miss); for a step
            taken again, and for cameras that do not keep their frame clock.

        Raises
        ------
        CameraFrameTimeout
            With ``hold``, when no frame comes within ``timeout_s``.
        """
        period = self.frame_clock.period_s or 0.0
        for shot in shots:
            self._close_open()
            held = max(float(shot.apply()), self._still_since)
            exposure = period if shot.exposure_s is None else min(float(shot.exposure_s),
                                                                  max(period, 1e-9))
            slot = _Slot(key, shot.name, held, exposure)
            self._slots.append(slot)
            if hold:
                deadline = self.clock.now() + self.timeout_s
                while slot.frame is None:
                    if self.clock.now() >= deadline:
                        raise CameraFrameTimeout(
                            f"camera {self.camera.name} delivered no fresh frame for "
                            f"{shot.name} of step {key} within {self.timeout_s:.1f} s")
                    self.pump(min(deadline, self.clock.now() + (period or 0.01)))
                continue
            guard = self.guard_s
            start = self.frame_clock.next_start(held + guard)
            log.debug("%s %s: held from %.4f s, frame predicted at %.4f s (guard %.4f s)",
                      key, shot.name, held, start, guard)
            self.pump(start + exposure + guard)

    def move(self, board: Board, deg: float) -> float:
        """Turn the table to ``deg`` degrees, reading frames while it turns.

        Returns
        -------
        float
            The angle the board rounded the target to (where the table stands), degrees.
        """
        self._close_open()
        t0 = self.clock.now()
        target = float(board.move_to(deg, wait=False))
        expected = getattr(board, "last_move_s", None)
        if expected:
            self.pump(t0 + float(expected))
        board.wait_moves()
        self._still_since = self.clock.now()
        return target

    def still(self) -> None:
        """Frames from now on may be used (the table stands still since now)."""
        self._close_open()
        self._still_since = self.clock.now()

    # ------------------------------------------------------------------ frames

    def _wanted_from(self, until: float) -> float:
        # Frames exposed before the oldest shot still waiting are not wanted; with none
        # waiting, no frame delivered by ``until`` is (a new shot's state can only begin
        # after this read returns), so they go back to the driver unread.
        open_slots = [s.held_from for s in self._slots if not s.resolved]
        return min(open_slots) if open_slots else until

    def pump(self, until: float) -> None:
        """Read every frame delivered until ``until`` (s on the clock) and assign it.

        Raises
        ------
        CameraFrameTimeout
            When a shot's frame is ``timeout_s`` overdue.
        """
        while True:
            frame = self.camera.read(until, not_before=self._wanted_from(until))
            if frame is None:
                break
            self.frames_read += 1
            self.frame_clock.observe(frame.timestamp)
            self._assign(frame)
        self._check_overdue()

    def _assign(self, frame: Frame) -> None:
        start = frame.timestamp
        for slot in self._slots:
            if slot.resolved:
                continue
            if start < slot.held_from:
                return  # before this state held (and every later one): not wanted
            if start + slot.exposure_s <= slot.held_to:
                slot.frame = frame
                if self.on_frame is not None:
                    self.on_frame(slot.key, slot.name, frame)
                return
            # Exposed across the change, or after it: no later frame fits this shot.
            slot.missed = True
            log.debug("no fresh frame for %s %s (frame at %.4f s, state %.4f-%.4f s)",
                      slot.key, slot.name, start, slot.held_from, slot.held_to)

    def _check_overdue(self) -> None:
        now = self.clock.now()
        for slot in self._slots:
            if not slot.resolved and slot.held_to + self.timeout_s < now:
                raise CameraFrameTimeout(
                    f"camera {self.camera.name} delivered no frame for {slot.name} of step "
                    f"{slot.key} within {self.timeout_s:.1f} s")

    def complete(self, key: Hashable, shots: Sequence[Shot], *, tries: int = 3) -> None:
        """Wait until every shot of ``key`` has its frame, taking missed ones again at once
        (held until delivered), before anything moves.

        For steps with many shots (pattern sequences): one frame latency a step buys
        retakes of single shots instead of whole steps.

        Raises
        ------
        CameraError
            When a shot still has no fresh frame after ``tries`` takes.
        CameraFrameTimeout
            When the camera stops delivering.
        """
        by_name = {shot.name: shot for shot in shots}
        for _ in range(tries):
            self._close_open()
            mine = [s for s in self._slots if s.key == key]
            while any(not s.resolved for s in mine):
                self.pump(self.clock.now() + (self.frame_clock.period_s or 0.01))
            missed = [s for s in mine if s.missed]
            if not missed:
                return
            log.debug("step %s: taking %d shots again", key, len(missed))
            self._slots = [s for s in self._slots if not (s.key == key and s.missed)]
            self.take(key, [by_name[s.name] for s in missed], hold=True)
        raise CameraError(f"camera {self.camera.name}: no fresh frame for step {key} in "
                          f"{tries} tries")

    def flush(self) -> None:
        """End the open shot and read until every shot has its frame or is missed.

        Raises
        ------
        CameraFrameTimeout
            When the camera stops delivering (``timeout_s``).
        """
        self._close_open()
        while any(not s.resolved for s in self._slots):
            period = self.frame_clock.period_s or 0.01
            self.pump(self.clock.now() + period)

    def finished(self) -> list[tuple[Hashable, dict[str, Frame]]]:
        """Groups whose every shot has its frame, ``(key, {name: frame})``, in the order
        they were taken; they are forgotten here."""
        return self._pop(lambda slots: all(s.frame is not None for s in slots))

    def failed(self) -> list[Hashable]:
        """Keys of groups with a shot that got no fresh frame (to be taken again); they are
        forgotten here."""
        return [key for key, _ in self._pop(lambda slots: any(s.missed for s in slots)
                                            and all(s.resolved for s in slots))]

    def _pop(self, pick: Callable[[list[_Slot]], bool]) -> list[tuple[Hashable, dict[str, Frame]]]:
        groups: dict[Hashable, list[_Slot]] = {}
        for slot in self._slots:
            groups.setdefault(slot.key, []).append(slot)
        out = []
        for key, slots in groups.items():
            if slots[-1].held_to == math.inf:
                continue  # still being taken
            if pick(slots):
                out.append((key, {s.name: s.frame for s in slots if s.frame is not None}))
                self._slots = [s for s in self._slots if s.key != key]
        return out


class StepWorker(Generic[T]):
    """Processes items in a thread beside the capture, through a bounded queue.

    Parameters
    ----------
    work : callable
        Called as ``work(item)`` for each item, in order, in the worker thread.
    depth : int
        Items waiting at most; :meth:`put` blocks beyond (memory stays flat).

    Notes
    -----
    An exception in ``work`` stops the worker; the next :meth:`put` or
    :meth:`close` raises it in the caller's thread.
    """

    def __init__(self, work: Callable[[T], Any], *, depth: int = 3,
                 name: str = "triscan-steps") -> None:
        if depth < 1:
            raise ValueError(f"depth must be at least 1, got {depth}")
        self._work = work
        self._queue: queue.Queue[tuple[bool, Any]] = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self.done = 0
        self.most_waiting = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            stop, item = self._queue.get()
            try:
                if stop:
                    return
                if self._error is not None:
                    continue  # failed: drain without working, so put() never blocks forever
                self._work(item)
                self.done += 1
            except BaseException as exc:  # handed to the capture thread by check()
                self._error = exc
            finally:
                self._queue.task_done()

    def drain(self) -> None:
        """Wait until every queued item is done (before a pause, say); raises the worker's
        error."""
        self._queue.join()
        self.check()

    def check(self) -> None:
        """Raise the worker's exception, if it failed."""
        if self._error is not None:
            raise self._error

    def put(self, item: T) -> None:
        """Queue ``item`` (blocks while ``depth`` items wait); raises the worker's error."""
        self.check()
        while True:
            try:
                self._queue.put((False, item), timeout=0.1)
                break
            except queue.Full:
                self.check()
        self.most_waiting = max(self.most_waiting, self._queue.qsize())

    def close(self) -> None:
        """Finish the queued items, stop the thread and raise its error if it failed."""
        if self._thread.is_alive():
            self._queue.put((True, None))
            self._thread.join()
        self.check()
