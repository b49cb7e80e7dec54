"""Long operations as jobs you can observe: started, watched, paused, resumed and stopped.

A :class:`Job` runs its work in the caller's thread (:meth:`Job.run`) or in a
thread of its own (:meth:`Job.start`, then :meth:`Job.wait`).  While it runs
it emits :class:`Event` objects to every listener (:meth:`Job.subscribe`):
the command line's progress bar and the web UI are two such listeners.
Another thread may call :meth:`Job.pause`, :meth:`Job.resume` and
:meth:`Job.stop`; the work honours them at its next checkpoint (between
scan steps, between calibration views), so a device is never left half-way
through a command.

Listeners are called in the job's thread, in order; a listener that raises
stops the job with that error (it is not swallowed).  A front end with its
own event loop hands events over to it (``loop.call_soon_threadsafe``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)

__all__ = ["Event", "Failed", "Finished", "Job", "JobStopped", "Paused", "Progress", "Resumed",
           "Started", "Stopped", "Warned"]

R = TypeVar("R")


@dataclass(frozen=True)
class Event:
    """Base class of what a job tells its listeners."""


@dataclass(frozen=True)
class Started(Event):
    """The job began: ``total`` units of work, ``done`` of them already done (a resume)."""

    total: int
    done: int = 0


@dataclass(frozen=True)
class Progress(Event):
    """``done`` of ``total`` units finished; ``eta_s`` the estimated seconds left (None
    until one unit has been timed); ``phase`` names the part of the work."""

    done: int
    total: int
    elapsed_s: float
    eta_s: float | None
    phase: str = ""


@dataclass(frozen=True)
class Warned(Event):
    """Something the user should know; the job goes on."""

    message: str


@dataclass(frozen=True)
class Paused(Event):
    """The job is paused at a checkpoint (devices idle, lasers off)."""


@dataclass(frozen=True)
class Resumed(Event):
    """The job goes on after a pause."""


@dataclass(frozen=True)
class Stopped(Event):
    """The work ended early: ``reason`` is one line; ``by_user`` when asked to (stop,
    Ctrl-C), else ``error`` is what stopped it (a device or a full disk)."""

    reason: str
    by_user: bool
    error: BaseException | None = None


@dataclass(frozen=True)
class Finished(Event):
    """The job ended (complete or stopped) with ``result``."""

    result: Any


@dataclass(frozen=True)
class Failed(Event):
    """The job could not run: ``error`` was raised before or outside its steps (a wrong
    calibration for this camera, a missing file)."""

    error: BaseException


class JobStopped(Exception):
    """Raised at a checkpoint when :meth:`Job.stop` was called; the work catches it and
    ends cleanly (lasers off, what was done kept)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class Job(Generic[R]):
    """Base class of observable long operations; subclasses implement :meth:`execute`.

    ``execute`` calls :meth:`checkpoint` between units of work and
    :meth:`emit` (or :meth:`progress`) to report.  States: ``"ready"``,
    ``"running"``, ``"paused"``, ``"stopping"``, ``"done"``.
    """

    name = "job"

    def __init__(self) -> None:
        self._listeners: list[Callable[[Event], None]] = []
        self._lock = threading.Lock()
        self._running = threading.Event()  # cleared while paused
        self._running.set()
        self._stop_reason: str | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._result: R | None = None
        self._error: BaseException | None = None
        self._state = "ready"
        self._t0: float | None = None

    # -- observing ---------------------------------------------------------------------

    def subscribe(self, listener: Callable[[Event], None]) -> Callable[[], None]:
        """Call ``listener(event)`` for every event from now on; returns a function that
        unsubscribes it."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def emit(self, event: Event) -> None:
        """Give ``event`` to every listener, in the order they subscribed."""
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            listener(event)

    def warn(self, message: str) -> None:
        """Emit a :class:`Warned` event (logged at INFO: the listeners show it)."""
        log.info("%s", message)
        self.emit(Warned(message))

    def timing(self, done: int, total: int, *, first: int = 0) -> tuple[float, float | None]:
        """Seconds since the job started, and the estimated seconds left after ``done`` of
        ``total`` units (from the units done in this run; ``first`` were done before it
        started, e.g. on resume); None until one unit is done."""
        elapsed = 0.0 if self._t0 is None else time.monotonic() - self._t0
        ran = done - first
        return elapsed, (elapsed / ran * (total - done) if ran > 0 else None)

    def progress(self, done: int, total: int, *, first: int = 0, phase: str = "") -> None:
        """Emit :class:`Progress` with :meth:`timing`'s estimate."""
        elapsed, eta = self.timing(done, total, first=first)
        self.emit(Progress(done, total, elapsed, eta, phase))

    @property
    def state(self) -> str:
        """``"ready"``, ``"running"``, ``"paused"``, ``"stopping"`` or ``"done"``."""
        return self._state

    # -- control (from any thread) -----------------------------------------------------

    def pause(self) -> None:
        """Pause at the next checkpoint (the devices wait, lasers off)."""
        if self._state in ("running", "ready"):
            self._running.clear()

    def resume(self) -> None:
        """Go on after :meth:`pause`."""
        self._running.set()

    def stop(self, reason: str = "stopped by the user") -> None:
        """Stop at the next checkpoint (also while paused); what was done is kept."""
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._state != "done":
            self._state = "stopping"
        self._running.set()

    @property
    def pause_requested(self) -> bool:
        """True from :meth:`pause` until :meth:`resume` (the work may not have paused yet)."""
        return not self._running.is_set()

    @property
    def stop_requested(self) -> str | None:
        """The reason given to :meth:`stop`, or None."""
        return self._stop_reason

    def checkpoint(self) -> None:
        """Called by the work between units: waits while paused; raises
        :class:`JobStopped` when a stop was asked for."""
        if self._stop_reason is not None:
            raise JobStopped(self._stop_reason)
        if not self._running.is_set():
            self._state = "paused"
            self.emit(Paused())
            # Short waits, so that a stop while paused is seen at once.
            while not self._running.wait(0.05):
                pass
            if self._stop_reason is not None:
                raise JobStopped(self._stop_reason)
            self._state = "running"
            self.emit(Resumed())

    # -- running -----------------------------------------------------------------------

    def execute(self) -> R:
        """The work itself (subclasses)."""
        raise NotImplementedError

    def _main(self) -> None:
        self._state = "stopping" if self._stop_reason else "running"
        self._t0 = time.monotonic()
        try:
            self._result = self.execute()
            self.emit(Finished(self._result))
        except BaseException as exc:  # handed to wait(), in whatever thread waits
            self._error = exc
            try:
                self.emit(Failed(exc))
            except BaseException as listener_exc:  # the first error is what matters
                log.error("listener failed on Failed event: %s", listener_exc)
        finally:
            self._state = "done"
            self._done.set()

    def run(self) -> R:
        """Run in this thread until done; returns the result or raises what stopped it."""
        if self._thread is not None or self._done.is_set():
            raise RuntimeError(f"{self.name} was already started")
        self._main()
        return self.wait()

    def start(self) -> Job[R]:
        """Run in a new thread; :meth:`wait` for the result."""
        if self._thread is not None or self._done.is_set():
            raise RuntimeError(f"{self.name} was already started")
        self._thread = threading.Thread(target=self._main, name=f"triscan {self.name}",
                                        daemon=True)
        self._thread.start()
        return self

    @property
    def done(self) -> bool:
        """True once the job has ended."""
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> R:
        """The result, once the job has ended.

        Raises
        ------
        TimeoutError
            When ``timeout`` seconds pass first.
        BaseException
            Whatever stopped the job from running (re-raised here).
        """
        if not self._done.wait(timeout):
            raise TimeoutError(f"{self.name} still running after {timeout} s")
        if self._error is not None:
            raise self._error
        return self._result  # type: ignore[return-value]
