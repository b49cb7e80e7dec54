"""A real projector: a borderless full-screen window on one display (pygame-ce / SDL2).

The projector is an ordinary display of the computer.  Each pattern is blitted
to a full-screen window on it and the buffers are flipped; the time until the
projector's light really changes (compositor, scaler, the projector's own frame
buffer) is measured with the camera by :func:`measure_latency`, not guessed.

Tested headless with ``SDL_VIDEODRIVER=dummy``, reading the window back.
"""

from __future__ import annotations

import logging
import os
import statistics
import time

import numpy as np

from scanner.devices.camera import Camera
from scanner.devices.projector import Projector, ProjectorError
from scanner.errors import InputError, ProjectorGone

log = logging.getLogger(__name__)

__all__ = ["PygameProjector", "measure_latency"]


class PygameProjector(Projector):
    """Patterns in a borderless full-screen window on display ``display``.

    Parameters
    ----------
    display : int
        SDL display index (0 is the primary; a projector is usually 1).
    size : (int, int) or None
        Pattern size; default the display's own resolution.  A pattern must
        match the display's resolution exactly (no scaling blurs stripes).
    latency_s : float
        From :func:`measure_latency`.

    Raises
    ------
    InputError
        For a display that does not exist or a size that is not its resolution.
    """

    def __init__(self, display: int = 1, size: tuple[int, int] | None = None,
                 latency_s: float = 0.0) -> None:
        if not latency_s >= 0.0 or latency_s == float("inf"):  # before the display is taken
            raise ValueError(f"projector latency must be >= 0 s, got {latency_s}")
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                or os.environ.get("SDL_VIDEODRIVER")):
            # SDL would print its own complaint and then fail; say what is wrong instead.
            raise InputError(f"--display {display}: no graphical session (DISPLAY and "
                             "WAYLAND_DISPLAY are not set); the projector window needs the "
                             "desktop the projector is a screen of")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # before the import prints it
        try:
            import pygame
        except ImportError:
            raise InputError("the projector needs pygame-ce: pip install pygame-ce") from None
        pygame.display.init()
        sizes = pygame.display.get_desktop_sizes()
        if not 0 <= display < len(sizes):
            pygame.display.quit()
            raise InputError(f"--display {display}: there are {len(sizes)} displays "
                             f"(0 to {len(sizes) - 1})")
        native = tuple(sizes[display])
        size = tuple(size) if size is not None else native
        if size != native:
            pygame.display.quit()
            raise InputError(f"--display {display} is {native[0]}x{native[1]}, not "
                             f"{size[0]}x{size[1]}: patterns must match its resolution")
        super().__init__(f"display {display}", size, latency_s)
        self.display = display
        self._pg = pygame
        flags = pygame.NOFRAME | (pygame.FULLSCREEN if os.environ.get("SDL_VIDEODRIVER")
                                  != "dummy" else 0)
        self._screen = pygame.display.set_mode(size, flags, display=display)
        pygame.mouse.set_visible(False)

    def _show(self, image: np.ndarray) -> None:
        pg = self._pg
        rgb = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image[:, :, ::-1]
        try:
            pg.event.pump()  # keep the window alive; a closed display is an error, not a hang
            # surfarray is (x, y): transpose from the image's (row, column).
            pg.surfarray.blit_array(self._screen, np.ascontiguousarray(rgb.transpose(1, 0, 2)))
            pg.display.flip()
        except pg.error as exc:
            # SDL fails a blit or flip only when the display or its window is gone.
            raise ProjectorGone(f"projector {self.name}: {' '.join(str(exc).split())}") from None

    def screen(self) -> np.ndarray:
        """What the window shows now, (H, W, 3) uint8 BGR (for tests and checks)."""
        rgb = self._pg.surfarray.array3d(self._screen).transpose(1, 0, 2)
        return np.ascontiguousarray(rgb[:, :, ::-1])

    def _close(self) -> None:
        self._pg.display.quit()


def measure_latency(projector: Projector, camera: Camera, *, trials: int = 5,
                    timeout_s: float = 3.0) -> float:
    """Seconds from :meth:`Projector.show` until the camera sees the new pattern.

    Alternates black and white full frames and, for each switch, captures until
    the image's mean crosses halfway between the black and white levels; the
    latency is the exposure start of that first frame minus the time ``show``
    was called.  The projector's ``latency_s`` is ignored during the
    measurement (set to 0) and restored afterwards.

    Parameters
    ----------
    projector : Projector
    camera : Camera
        Looking at what the projector lights.
    trials : int
        Switches measured; the median is returned.
    timeout_s : float
        Deadline for each switch.

    Returns
    -------
    float
        Median latency, seconds (upper-bounded by one camera frame's resolution).

    Raises
    ------
    ProjectorError
        When the camera never sees the projector change (wrong display, lens cap).
    """
    w, h = projector.size
    black = np.zeros((h, w), np.uint8)
    white = np.full((h, w), 255, np.uint8)
    saved = projector.latency_s
    projector.latency_s = 0.0
    try:
        projector.show(black)
        time.sleep(0.3)
        lo = float(camera.capture(timeout=timeout_s).image.mean())
        projector.show(white)
        time.sleep(0.3)
        hi = float(camera.capture(timeout=timeout_s).image.mean())
        if hi - lo < 8.0:
            raise ProjectorError(
                f"camera {camera.name} does not see projector {projector.name} change "
                f"(mean level {lo:.0f} black, {hi:.0f} white): is it pointed at the scene?")
        mid = 0.5 * (lo + hi)
        delays = []
        for k in range(trials):
            target, pattern = (black, lambda m: m < mid) if k % 2 == 0 else \
                (white, lambda m: m > mid)
            t0 = time.monotonic()
            projector.show(target)
            while True:
                frame = camera.capture(timeout=timeout_s, not_before=t0)
                if pattern(float(frame.image.mean())):
                    delays.append(frame.timestamp - t0)
                    break
                if time.monotonic() - t0 > timeout_s:
                    raise ProjectorError(f"projector {projector.name} did not change within "
                                         f"{timeout_s:.1f} s")
        return float(statistics.median(delays))
    finally:
        projector.latency_s = saved
