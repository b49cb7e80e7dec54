"""Simulated time for the timed simulator: a clock that moves only when somebody waits.

The scan loop and the simulated devices share one :class:`SimClock`.  The
camera sleeps on it until a frame is delivered, the virtual firmware until a
move ends or a serial line has gone through; nothing else moves it, so the
clock's time at the end of a scan is the scan's device time exactly, however
long the host took to render the frames.
"""

from __future__ import annotations

import math
import threading

from scanner.devices.clock import Clock

__all__ = ["SimClock"]


class SimClock(Clock):
    """Simulated seconds that advance only by :meth:`sleep` and :meth:`sleep_until`.

    Parameters
    ----------
    start : float
        Time of the clock when created, seconds.

    Notes
    -----
    Meant for one thread that drives the devices (the scan loop, and the
    firmware's worker while the scan loop waits for its reply); any thread may
    read :meth:`now`.  Two threads sleeping at once would add their sleeps up:
    a scheduler with a worker thread lets only one thread wait on the clock.
    """

    simulated = True

    def __init__(self, start: float = 0.0) -> None:
        if not math.isfinite(start):
            raise ValueError(f"clock start must be finite, got {start}")
        self._t = float(start)
        self._lock = threading.Lock()
        self.slept_s = 0.0  # total time let pass, seconds (the device time of what ran)

    def now(self) -> float:
        """The simulated time, seconds."""
        with self._lock:
            return self._t

    def sleep(self, seconds: float) -> None:
        """Advance the clock by ``seconds`` (s; nothing for <= 0), at once in real time."""
        if not math.isfinite(seconds):
            raise ValueError(f"cannot sleep {seconds} s on a simulated clock")
        if seconds > 0.0:
            with self._lock:
                self._t += seconds
                self.slept_s += seconds

    def sleep_until(self, t: float) -> None:
        """Advance the clock to ``t`` (seconds) unless it is already later."""
        if not math.isfinite(t):
            raise ValueError(f"cannot sleep until {t} on a simulated clock")
        with self._lock:
            if t > self._t:
                self.slept_s += t - self._t
                self._t = float(t)

    def __repr__(self) -> str:
        return f"SimClock(now={self.now():.6f})"
