"""The camera interface every backend (V4L2, simulator) implements.

Public methods check and log; backends implement the small ``_capture`` hook.
"""

from __future__ import annotations

import abc
import logging
import time
from dataclasses import dataclass

import numpy as np

from scanner.errors import CameraError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """One captured image.

    Parameters
    ----------
    image : (H, W, 3) uint8 array
        BGR pixels.
    timestamp : float
        Start of exposure, seconds on the ``time.monotonic`` clock.
    index : int
        Sequence number of the frame from this camera.
    """

    image: np.ndarray
    timestamp: float
    index: int


class Camera(abc.ABC):
    """A camera that delivers BGR frames of a fixed size.

    Parameters
    ----------
    name : str
        Human-readable name used in error messages (device path, "sim").
    size : (int, int)
        Frame ``(width, height)`` in pixels.
    """

    def __init__(self, name: str, size: tuple[int, int]) -> None:
        self.name = name
        self.size = (int(size[0]), int(size[1]))
        self._count = 0
        self._closed = False

    def capture(self, *, timeout: float = 5.0, not_before: float | None = None) -> Frame:
        """Capture one frame.

        Parameters
        ----------
        timeout : float
            Seconds to wait for a frame before raising :class:`CameraError`.
        not_before : float or None
            A ``time.monotonic`` time; frames whose exposure started earlier are
            stale (they may predate a laser or table change) and are dropped.

        Returns
        -------
        Frame
        """
        if self._closed:
            raise CameraError(f"camera {self.name} is closed")
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CameraError(
                    f"camera {self.name} delivered no fresh frame within {timeout:.1f} s"
                )
            image, stamp = self._capture(remaining, not_before)
            if not_before is not None and stamp < not_before:
                log.debug("dropping stale frame from %s (%.3f s early)", self.name,
                          not_before - stamp)
                continue
            break
        w, h = self.size
        if image.shape != (h, w, 3) or image.dtype != np.uint8:
            raise CameraError(
                f"camera {self.name} delivered a {image.shape} {image.dtype} frame, "
                f"expected ({h}, {w}, 3) uint8"
            )
        self._count += 1
        return Frame(image, stamp, self._count - 1)

    def close(self) -> None:
        """Release the camera; further captures raise :class:`CameraError`."""
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        """Return ``(image, exposure_start)`` or raise :class:`CameraError` after ``timeout`` s.

        ``not_before`` is a hint: a backend may skip or drain frames exposed
        before it; :meth:`capture` drops any that still come back.
        """

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release backend resources."""
