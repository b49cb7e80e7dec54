"""The clock that devices and scan loops read: real time by default, injectable.

Every freshness rule of a scan is a comparison of times: a frame is used only
if its exposure started after the last laser switch, table move or setting
change.  Those times, the frame timestamps and every deadline of a capture are
read from one :class:`Clock`, so a simulator can run the whole scan on
simulated time (``sim.clock.SimClock``: time passes only when somebody waits)
and the device time of a scan is then measured exactly, whatever the host's
rendering speed.  Hardware always uses :data:`MONOTONIC`, the
``time.monotonic`` clock that V4L2 frame timestamps are on.

A scheduler written against :class:`Clock` (``now``, ``sleep``,
``sleep_until``) runs unchanged on both.
"""

from __future__ import annotations

import abc
import math
import time

__all__ = ["MONOTONIC", "Clock", "MonotonicClock"]


class Clock(abc.ABC):
    """A source of time in seconds, and a way to let time pass.

    Only differences of :meth:`now` are meaningful.  Implementations must allow
    :meth:`now` from any thread.
    """

    #: True for a clock whose time passes only when somebody sleeps on it.
    simulated: bool = False

    @abc.abstractmethod
    def now(self) -> float:
        """The current time, seconds."""

    @abc.abstractmethod
    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` (>= 0, s) pass; a negative value counts as 0."""

    def sleep_until(self, t: float) -> None:
        """Let time pass until :meth:`now` is at least ``t`` (seconds on this clock)."""
        left = t - self.now()
        if left > 0.0:
            self.sleep(left)


class MonotonicClock(Clock):
    """Real time: ``time.monotonic`` and ``time.sleep`` (the default everywhere).

    ``time.monotonic`` is the clock V4L2 stamps frames on (``CLOCK_MONOTONIC``),
    so hardware timestamps and the host's own times compare directly.
    """

    def now(self) -> float:
        """``time.monotonic()``, seconds."""
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """``time.sleep(seconds)``; nothing for a negative or non-finite value."""
        if seconds > 0.0 and math.isfinite(seconds):
            time.sleep(seconds)

    def sleep_until(self, t: float) -> None:
        """Sleep until ``time.monotonic() >= t`` (sleeps again after an early wake-up)."""
        while True:
            left = t - time.monotonic()
            if left <= 0.0 or not math.isfinite(left):
                return
            time.sleep(left)

    def __repr__(self) -> str:
        return "MonotonicClock()"


#: The real-time clock devices use unless given another.
MONOTONIC: Clock = MonotonicClock()
