"""The projector interface every backend (a display window, the simulator) implements.

Public methods check and log; backends implement the small ``_show`` hook.
A pattern is on screen only after the projector's latency (display pipeline,
the projector's own frame buffer), so :meth:`Projector.show` returns the
``time.monotonic`` time from which it is; a capture passes that as
``not_before`` and never sees the previous pattern.
"""

from __future__ import annotations

import abc
import logging

import numpy as np

from scanner.devices.clock import MONOTONIC, Clock

# ProjectorError lives with the other typed errors; it is re-exported here, where
# projector code has always found it.
from scanner.errors import ProjectorError

log = logging.getLogger(__name__)

__all__ = ["Projector", "ProjectorError"]


class Projector(abc.ABC):
    """A projector that shows full-frame patterns.

    Parameters
    ----------
    name : str
        Human-readable name used in messages (display number, "sim").
    size : (int, int)
        Pattern ``(width, height)`` in projector pixels.
    latency_s : float
        Seconds from :meth:`show` until the pattern is on screen (measured for
        real hardware, see the backend).
    """

    #: The display the projector is (SDL index), or None when it is not a screen.
    display: int | None = None
    #: The clock :meth:`show` returns times on (the camera's: real time on hardware).
    clock: Clock = MONOTONIC

    def __init__(self, name: str, size: tuple[int, int], latency_s: float = 0.0) -> None:
        self.name = name
        self.size = (int(size[0]), int(size[1]))
        if latency_s < 0 or not np.isfinite(latency_s):
            raise ValueError(f"projector latency must be >= 0 s, got {latency_s}")
        self.latency_s = float(latency_s)
        self._closed = False
        self.shown = 0

    def show(self, image: np.ndarray) -> float:
        """Put ``image`` on screen.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 array
            The pattern, projector pixels (grey, or BGR).

        Returns
        -------
        float
            Time on :attr:`clock` (``time.monotonic`` on hardware) from which the
            pattern is on screen.

        Raises
        ------
        ProjectorError
            When closed, or for a pattern of the wrong size or type.
        """
        if self._closed:
            raise ProjectorError(f"projector {self.name} is closed")
        w, h = self.size
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.shape not in ((h, w), (h, w, 3)):
            raise ProjectorError(
                f"projector {self.name} shows {w}x{h} uint8 patterns, got {img.shape} {img.dtype}")
        self._show(img)
        self.shown += 1
        return self.clock.now() + self.latency_s

    def blank(self) -> float:
        """Show black (on every way out of a scan, like lasers off)."""
        w, h = self.size
        return self.show(np.zeros((h, w), np.uint8))

    def close(self) -> None:
        """Release the display; further patterns raise :class:`ProjectorError`."""
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> Projector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def _show(self, image: np.ndarray) -> None:
        """Display ``image`` (already checked); raise :class:`~scanner.errors.ProjectorGone`
        when the display is lost, :class:`ProjectorError` for another failure."""

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release backend resources."""
