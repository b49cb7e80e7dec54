"""The camera interface every backend (V4L2, simulator) implements.

Public methods check and log; backends implement small hooks (``_capture``,
``_controls``, ``_set_control``).  Two rules hold for every backend:

* **Fresh frames by timestamp.**  A frame's ``timestamp`` is the start of its
  exposure on the camera's :attr:`Camera.clock` (``time.monotonic`` on
  hardware; a simulated clock in the timed simulator).  :meth:`Camera.capture` drops every
  frame exposed before ``not_before`` (a laser, pattern or table change) and
  before the last control change, so no stale frame is ever used; a backend
  whose clock lags the true exposure start says so with ``timestamp_lag_s``
  (measured by ``triscan devices latency``), which is subtracted.
* **Controls by name, read back.**  :meth:`Camera.set_controls` takes V4L2
  control names (``exposure_time_absolute``, ``gain``, ...) or the short aliases
  in :data:`ALIASES`, checks each against the camera's range, switches off the
  automatic mode that would override a manual value, and reads every value back.
"""

from __future__ import annotations

import abc
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from scanner.devices.clock import MONOTONIC, Clock
from scanner.errors import (
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
)

log = logging.getLogger(__name__)

__all__ = ["ALIASES", "Camera", "Control", "FormatInfo", "Frame"]

#: Short names users type, and the V4L2 control each one means.
ALIASES: dict[str, str] = {
    "exposure": "exposure_time_absolute",
    "white_balance": "white_balance_temperature",
    "auto_white_balance": "white_balance_automatic",
    "autogain": "gain_automatic",
    "auto_gain": "gain_automatic",
    "focus": "focus_absolute",
    "autofocus": "focus_automatic_continuous",
}

#: A manual control, the automatic mode that overrides it, and that mode's "manual" value.
#: Setting the first switches the second to this value unless the same call sets it.
MANUAL_MODES: dict[str, tuple[str, int]] = {
    "exposure_time_absolute": ("auto_exposure", 1),  # V4L2_EXPOSURE_MANUAL
    "white_balance_temperature": ("white_balance_automatic", 0),
    "gain": ("gain_automatic", 0),
    "focus_absolute": ("focus_automatic_continuous", 0),
}


@dataclass(frozen=True)
class Frame:
    """One captured image.

    Parameters
    ----------
    image : (H, W, 3) uint8 array
        BGR pixels.
    timestamp : float
        Start of exposure, seconds on the camera's clock (``time.monotonic`` on hardware).
    index : int
        Sequence number of the frame from this camera.
    """

    image: np.ndarray
    timestamp: float
    index: int


@dataclass(frozen=True)
class Control:
    """One camera control as the camera describes it.

    Attributes
    ----------
    name : str
        V4L2-style name (``exposure_time_absolute``, ``gain``).
    kind : str
        ``"integer"``, ``"boolean"``, ``"menu"``, ``"button"`` or ``"other"``.
    minimum, maximum, step, default : int
        Range and default, in the control's own units (exposure: 100 µs).
    value : int or None
        Current value (None for write-only controls and buttons).
    menu : dict
        Menu value -> label, for menu controls.
    writable : bool
        False for read-only, disabled or grabbed controls.
    inactive : bool
        True while an automatic mode overrides it.
    """

    name: str
    kind: str
    minimum: int
    maximum: int
    step: int
    default: int
    value: int | None
    menu: dict[int, str] = field(default_factory=dict)
    writable: bool = True
    inactive: bool = False

    def describe(self) -> str:
        """One line: name, value and range (``gain = 0 (0..255, default 0)``)."""
        if self.kind == "menu":
            opts = ", ".join(f"{k} {v}" for k, v in self.menu.items())
            rng = f"menu: {opts}"
        elif self.kind == "boolean":
            rng = "0 or 1"
        elif self.kind == "button":
            return f"{self.name} (button)"
        else:
            rng = f"{self.minimum}..{self.maximum}" + (f" step {self.step}" if self.step > 1
                                                      else "")
        flags = "" if self.writable else ", read-only"
        flags += ", inactive" if self.inactive else ""
        return f"{self.name} = {self.value} ({rng}, default {self.default}{flags})"


@dataclass(frozen=True)
class FormatInfo:
    """A pixel format a camera offers and the frame sizes it offers it at.

    Attributes
    ----------
    fourcc : str
        ``MJPG``, ``YUYV``, ``GREY``, ...
    description : str
        The driver's words for it.
    sizes : list of (int, int)
        ``(width, height)`` pixels, largest first; for a camera with stepwise
        sizes, its largest and smallest.
    compressed : bool
        True for JPEG-like formats.
    """

    fourcc: str
    description: str
    sizes: list[tuple[int, int]]
    compressed: bool = False


class Camera(abc.ABC):
    """A camera that delivers BGR frames of a fixed size.

    Parameters
    ----------
    name : str
        Human-readable name used in error messages (device path, "sim").
    size : (int, int)
        Frame ``(width, height)`` in pixels.
    timestamp_lag_s : float
        Seconds by which the backend's frame times are later than the true
        start of exposure (a driver that stamps frames when they arrive);
        subtracted from every timestamp.  Measured by ``triscan devices latency``.
    clock : Clock or None
        The clock frame times, ``not_before`` and capture deadlines are on;
        None: :data:`~scanner.devices.clock.MONOTONIC` (real time, what V4L2 stamps on).
    """

    #: The clock the frame times are on (a class default, so a backend that skips
    #: ``__init__`` is on real time too).
    clock: Clock = MONOTONIC
    #: The device's own name (V4L2's card, "HD Pro Webcam C920"); empty when it has none.
    card: str = ""
    #: The pixel format delivered (``"MJPG"``, ``"YUYV"``, ...), or ``"auto"``.
    pixel_format: str = "auto"
    #: True for a camera that exposes frames on its own frame clock whether or not they
    #: are read (V4L2 streaming); False for one that makes a frame when asked.  A scan
    #: paces its lasers and table to a streaming camera's frames
    #: (:mod:`scanner.pipeline.pacing`).
    streaming: bool = False

    def __init__(self, name: str, size: tuple[int, int], *, timestamp_lag_s: float = 0.0,
                 clock: Clock | None = None) -> None:
        self.name = name
        if clock is not None:
            self.clock = clock
        self.size = (int(size[0]), int(size[1]))
        if not math.isfinite(timestamp_lag_s) or not 0.0 <= timestamp_lag_s <= 10.0:
            raise ValueError(f"timestamp lag must be 0 to 10 s, got {timestamp_lag_s}")
        self.timestamp_lag_s = float(timestamp_lag_s)
        self._count = 0
        self._closed = False
        self._settled_after = -math.inf  # frames exposed before the last control change

    # ------------------------------------------------------------------ frames

    def capture(self, *, timeout: float = 5.0, not_before: float | None = None) -> Frame:
        """Capture one fresh frame.

        Parameters
        ----------
        timeout : float
            Seconds (on :attr:`clock`) to wait for a frame before raising
            :class:`CameraFrameTimeout`.
        not_before : float or None
            A time on :attr:`clock`; frames whose exposure started earlier are
            stale (they may predate a laser or table change) and are dropped.
            Frames exposed before the last :meth:`set_controls` are dropped too.

        Returns
        -------
        Frame

        Raises
        ------
        CameraFrameTimeout
            When no fresh frame comes within ``timeout`` (naming the camera and
            the time waited).
        CameraFormatUnavailable
            For a frame of the wrong size or type.
        CameraGone
            When the camera disconnected (raised by the backend).
        CameraError
            When closed.
        """
        if self._closed:
            raise CameraError(f"camera {self.name} is closed")
        start = self.clock.now()
        frame, dropped = self._next_frame(start + timeout, not_before)
        if frame is None:
            stale = f" ({dropped} stale frames dropped)" if dropped else ""
            raise CameraFrameTimeout(f"camera {self.name} delivered no fresh frame within "
                                     f"{self.clock.now() - start:.1f} s{stale}")
        return frame

    def read(self, until: float, *, not_before: float | None = None) -> Frame | None:
        """The next frame the camera delivers before ``until``, or None.

        For schedulers that keep a streaming camera's queue drained and choose
        frames by their exposure times (:mod:`scanner.pipeline.pacing`):
        unlike :meth:`capture`, running out of time is not an error.

        Parameters
        ----------
        until : float
            A time on :attr:`clock`; waits at most until then (not at all if it
            has passed: only a frame already delivered is returned).
        not_before : float or None
            Frames exposed earlier are dropped unread.  Unlike :meth:`capture`,
            frames exposed before the last :meth:`set_controls` are not dropped:
            the caller knows when it changed what and assigns frames by time.

        Returns
        -------
        Frame or None

        Raises
        ------
        CameraFormatUnavailable, CameraGone, CameraError
            As :meth:`capture`.
        """
        if self._closed:
            raise CameraError(f"camera {self.name} is closed")
        return self._next_frame(until, -math.inf if not_before is None else not_before,
                                settled=False, quiet=True)[0]

    def _next_frame(self, deadline: float, not_before: float | None, *,
                    settled: bool = True, quiet: bool = False) -> tuple[Frame | None, int]:
        """The next fresh frame delivered by ``deadline`` (on :attr:`clock`), or None; and
        how many stale frames were dropped on the way.  ``settled``: also drop frames
        exposed before the last control change; ``quiet``: None when the backend times
        out (else its :class:`CameraFrameTimeout` is raised, naming the camera)."""
        after = self._settled_after if settled else -math.inf
        wanted = after if not_before is None else max(not_before, after)
        hint = None if wanted == -math.inf else wanted + self.timestamp_lag_s
        clock = self.clock
        dropped = 0
        while True:
            remaining = deadline - clock.now()
            if remaining <= 0.0 and not quiet:
                return None, dropped
            try:
                image, raw_stamp = self._capture(max(0.0, remaining), hint)
            except CameraFrameTimeout:
                if not quiet:
                    raise
                return None, dropped
            stamp = raw_stamp - self.timestamp_lag_s
            if hint is not None and stamp < wanted:
                dropped += 1
                log.debug("dropping stale frame from %s (%.3f s early)", self.name,
                          wanted - stamp)
                continue
            break
        w, h = self.size
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise CameraFormatUnavailable(
                f"camera {self.name} delivered a {image.shape} {image.dtype} frame, "
                f"expected ({h}, {w}, 3) uint8", size=self.size)
        self._count += 1
        return Frame(image, stamp, self._count - 1), dropped

    # ---------------------------------------------------------------- controls

    def controls(self) -> dict[str, Control]:
        """The camera's controls by name, with current values.

        Raises
        ------
        CameraError
            When closed or disconnected.
        """
        if self._closed:
            raise CameraError(f"camera {self.name} is closed")
        return self._controls()

    def set_controls(self, values: Mapping[str, int | bool | str]) -> dict[str, int]:
        """Set controls by name and read them back.

        Parameters
        ----------
        values : mapping
            Control name (or alias, see :data:`ALIASES`) -> value: an integer in
            the control's units, a bool, or a menu label (``"manual"``).

        Returns
        -------
        dict
            Name -> the value read back, for every control set (including an
            automatic mode switched off to let a manual value stick).

        Raises
        ------
        CameraControlMissing
            For a control the camera lacks (listing the ones it has), a value
            out of range, a read-only control, or a value the camera refused or
            did not keep.
        CameraError
            When closed.
        """
        if self._closed:
            raise CameraError(f"camera {self.name} is closed")
        if not values:
            return {}
        have = self._controls()
        plan: dict[str, int] = {}
        for key, raw in values.items():
            name = ALIASES.get(key, key)
            ctl = have.get(name)
            if ctl is None:
                known = ", ".join(sorted(have)) or "none"
                raise CameraControlMissing(f"camera {self.name} has no control {key!r} "
                                           f"(it has: {known})")
            plan[name] = self._check_value(ctl, raw)
        # Automatic modes go first, switched off where a manual value would be overridden.
        order: dict[str, int] = {}
        for name in plan:
            mode = MANUAL_MODES.get(name)
            if mode and mode[0] in have and mode[0] not in plan \
                    and have[mode[0]].value != mode[1] and have[mode[0]].writable:
                log.info("camera %s: switching %s to %d so that %s is kept",
                         self.name, mode[0], mode[1], name)
                order[mode[0]] = mode[1]
        autos = {m for m, _ in MANUAL_MODES.values()}
        order.update({k: v for k, v in plan.items() if k in autos})
        order.update({k: v for k, v in plan.items() if k not in autos})
        for name, value in order.items():
            log.debug("camera %s: %s = %d", self.name, name, value)
            self._set_control(name, value)
        self._settled_after = self.clock.now()
        after = self._controls()
        got = {name: after[name].value for name in order}
        for name, value in order.items():
            if have[name].kind != "button" and got[name] != value:
                raise CameraControlMissing(f"camera {self.name} kept {name} at {got[name]} "
                                           f"after {value} was asked")
        return {k: int(v) for k, v in got.items() if v is not None}

    def _check_value(self, ctl: Control, raw: int | bool | str) -> int:
        """``raw`` as the integer ``ctl`` takes, or CameraControlMissing saying what is allowed."""
        if not ctl.writable:
            raise CameraControlMissing(f"camera {self.name}: control {ctl.name} is read-only")
        if ctl.kind == "button":
            return 1  # pressing it; a button has no range or value
        if isinstance(raw, str):
            label = raw.strip().lower()
            hits = [k for k, v in ctl.menu.items() if label == v.lower()] or \
                   [k for k, v in ctl.menu.items() if label in v.lower()]
            if len(hits) == 1:
                return hits[0]
            try:
                raw = int(label, 0)
            except ValueError:
                opts = ", ".join(f"{k} ({v})" for k, v in ctl.menu.items()) or "an integer"
                raise CameraControlMissing(f"camera {self.name}: {ctl.name} cannot be {raw!r} "
                                           f"(it takes {opts})") from None
        value = int(raw)
        if ctl.kind == "menu":
            if value not in ctl.menu:
                opts = ", ".join(f"{k} ({v})" for k, v in ctl.menu.items())
                raise CameraControlMissing(f"camera {self.name}: {ctl.name} cannot be {value} "
                                           f"(it takes {opts})")
        elif not ctl.minimum <= value <= ctl.maximum or (
                ctl.step > 1 and (value - ctl.minimum) % ctl.step):
            step = f" in steps of {ctl.step}" if ctl.step > 1 else ""
            raise CameraControlMissing(f"camera {self.name}: {ctl.name} must be {ctl.minimum} "
                                       f"to {ctl.maximum}{step}, got {value}")
        return value

    @property
    def exposure_s(self) -> float | None:
        """Exposure time of one frame, seconds, where the camera says (None if unknown)."""
        return self._exposure_s()

    @property
    def frame_period_s(self) -> float | None:
        """Time between exposure starts, s, as the camera is set (1 / frame rate); None
        if unknown."""
        return self._frame_period_s()

    def formats(self) -> list[FormatInfo]:
        """Pixel formats and sizes the camera offers (default: the one it delivers)."""
        return [FormatInfo("BGR3", "BGR 8-bit", [self.size])]

    # ---------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Release the camera; further captures raise :class:`CameraError`."""
        if not self._closed:
            self._closed = True
            self._close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------- hooks

    @abc.abstractmethod
    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        """Return ``(image, exposure_start)`` or raise :class:`CameraFrameTimeout` after
        ``timeout`` s (:class:`CameraGone` when the camera is lost).

        ``exposure_start`` is on the backend's own clock (before ``timestamp_lag_s``
        is subtracted).  ``not_before`` is a hint on that clock: a backend may
        skip or drain frames exposed before it; :meth:`capture` drops any that
        still come back.
        """

    def _controls(self) -> dict[str, Control]:
        """The backend's controls (default: none)."""
        return {}

    def _set_control(self, name: str, value: int) -> None:
        """Set one control (already checked); CameraControlMissing if the camera refuses."""
        raise CameraControlMissing(f"camera {self.name} has no controls")

    def _exposure_s(self) -> float | None:
        """Exposure time in seconds, or None (default)."""
        return None

    def _frame_period_s(self) -> float | None:
        """Frame period in seconds, or None (default)."""
        return None

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release backend resources."""
