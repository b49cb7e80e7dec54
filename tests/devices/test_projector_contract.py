"""The projector contract: every :class:`scanner.devices.projector.Projector` backend behaves alike.

After python-microscope's ``testsuite/test_devices.py``: :class:`TestProjectorContract`
is written against the interface only and runs on every backend through the
``projector`` fixture:

``sim``
    :class:`sim.projector.SimProjector`, read back with ``pattern_at``;
``pygame``
    :class:`scanner.devices.projector_pygame.PygameProjector` headless
    (``SDL_VIDEODRIVER=dummy``), read back from the window surface;
``hardware``
    a ``PygameProjector`` on the real display given with ``--hardware-display N``
    (SDL display index; it flashes patterns there); deselected without it.

``measure_latency`` is not repeated here: ``tests/pipeline/test_structured_sim.py``
(``test_projector_latency_is_measured_not_guessed``) measures it on a sim rig.
"""

from __future__ import annotations

import itertools
import math
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from scanner.devices.projector import Projector, ProjectorError
from scanner.errors import DeviceError, ProjectorGone
from scanner.processing.geometry import CameraModel
from sim.projector import ProjectorSpec, SimProjector, default_projector
from sim.rig import default_rig

LATENCY_S = 0.05  # the host latency every contract projector is made with
SIM_SIZE = (320, 240)  # the dummy SDL display is fixed at 1024x768, which pygame must match
BACKENDS = ("sim", "pygame", "hardware")  # conftest.py deselects hardware without the option


# --------------------------------------------------------------------------- backends


@dataclass
class Backend:
    """A projector under test and how to see what it shows.

    Attributes
    ----------
    kind : str
        ``"sim"``, ``"pygame"`` or ``"hardware"``.
    device : Projector
        Open, made with ``latency_s=LATENCY_S``; closed after the test.
    make : callable
        ``make(latency_s)`` constructs another of the kind (for constructor
        checks; a pygame one would share, and on close end, ``device``'s window).
    read : callable
        ``read(t)``: the pattern on screen at ``time.monotonic`` time ``t``
        as the backend stores it, or None before the first one.
    unplug : callable
        ``unplug()`` takes the display away behind the projector's back.
    """

    kind: str
    device: Projector
    make: Callable[[float], Projector]
    read: Callable[[float], np.ndarray | None]
    unplug: Callable[[], None]

    def screen(self, t: float | None = None) -> np.ndarray | None:
        """What is on screen at ``t`` (default: once a pattern shown now is), (H, W, 3) BGR."""
        image = self.read(time.monotonic() + LATENCY_S if t is None else t)
        if image is None or image.ndim == 3:
            return image
        return np.repeat(image[:, :, None], 3, axis=2)  # grey is equal channels


def _sim_spec() -> ProjectorSpec:
    """A small sim projector beside the default camera (the contract needs no real optics)."""
    w, h = SIM_SIZE
    matrix = np.array([[470.0, 0.0, w / 2], [0.0, 470.0, 0.9 * h], [0.0, 0.0, 1.0]])
    model = CameraModel(matrix, np.zeros(5), SIM_SIZE)
    return default_projector(default_rig(width=320, height=240).table_to_camera, model=model)


def _sim_backend() -> Backend:
    spec = _sim_spec()

    def make(latency_s: float) -> SimProjector:
        return SimProjector(spec, latency_s=latency_s)

    device = make(LATENCY_S)
    return Backend("sim", device, make, device.pattern_at, device.disconnect)


def _pygame_backend(kind: str, display: int) -> Backend:
    from scanner.devices.projector_pygame import PygameProjector

    def make(latency_s: float) -> PygameProjector:
        return PygameProjector(display=display, latency_s=latency_s)

    device = make(LATENCY_S)
    import pygame

    # The window holds only its current pattern, there from the flip on; SDL shut down
    # under it is what a display that went away looks like.
    return Backend(kind, device, make, lambda t: device.screen(), pygame.display.quit)


@pytest.fixture(params=BACKENDS)
def projector(request: pytest.FixtureRequest,
              monkeypatch: pytest.MonkeyPatch) -> Iterator[Backend]:
    """An open projector of each backend, with its read-back; closed afterwards."""
    if request.param == "sim":
        backend = _sim_backend()
    elif request.param == "pygame":
        monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
        monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        backend = _pygame_backend("pygame", 0)
    else:
        backend = _pygame_backend("hardware", int(request.config.getoption("hardware_display")))
    try:
        yield backend
    finally:
        backend.device.close()


# --------------------------------------------------------------------------- patterns


def _noise_of(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Random uint8 array of ``shape``, the same for the same seed."""
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _noise(p: Projector, channels: int = 0, seed: int = 0) -> np.ndarray:
    """Random uint8 pattern of ``p``'s size, (H, W) or (H, W, channels)."""
    w, h = p.size
    return _noise_of((h, w) if channels == 0 else (h, w, channels), seed)


def stripe_patterns(size: tuple[int, int], count: int = 50) -> list[np.ndarray]:
    """``count`` Gray-code stripe patterns: column then row bits with inverses, grey, then BGR."""
    w, h = size
    grey: list[np.ndarray] = []
    for n, across in ((w, True), (h, False)):
        code = np.arange(n) ^ (np.arange(n) >> 1)
        for b in range(max(1, (n - 1).bit_length())):
            line = ((code >> b) & 1).astype(np.uint8) * 255
            img = np.broadcast_to(line[None, :] if across else line[:, None], (h, w))
            grey += [img, 255 - img]  # a read-only, strided view, and a plain array
    out: list[np.ndarray] = []
    for k in range(count):
        g = grey[k % len(grey)]
        out.append(g if k < len(grey) else np.dstack([g, grey[(k + 1) % len(grey)], 255 - g]))
    return out


def _refused(name: str, size: tuple[int, int]) -> str:
    """Pattern of a refusal message naming the projector and the size it shows."""
    return rf"projector {re.escape(name)}\b.*\b{size[0]}x{size[1]}\b"


BAD_PATTERNS: dict[str, Callable[[int, int], np.ndarray]] = {
    "one-column-too-wide": lambda w, h: np.zeros((h, w + 1), np.uint8),
    "one-row-too-short": lambda w, h: np.zeros((h - 1, w), np.uint8),
    "width-and-height-swapped": lambda w, h: np.zeros((w, h), np.uint8),
    "float32": lambda w, h: np.full((h, w), 0.5, np.float32),
    "float64-bgr": lambda w, h: np.ones((h, w, 3), np.float64),
    "uint16": lambda w, h: np.full((h, w), 200, np.uint16),
    "int8": lambda w, h: np.full((h, w), 100, np.int8),
    "bool": lambda w, h: np.ones((h, w), bool),
    "1-d": lambda w, h: np.zeros(h * w, np.uint8),
    "4-d": lambda w, h: np.zeros((h, w, 3, 1), np.uint8),
    "bgra": lambda w, h: np.full((h, w, 4), 200, np.uint8),
    "one-channel": lambda w, h: np.full((h, w, 1), 200, np.uint8),
    "two-channels": lambda w, h: np.full((h, w, 2), 200, np.uint8),
}


# --------------------------------------------------------------------------- the contract


class TestProjectorContract:
    """What every projector backend must do, checked on the screen it lights."""

    def test_describes_itself(self, projector: Backend) -> None:
        """``name`` is a non-empty str, ``size`` two positive ints, latency as made, none shown."""
        p = projector.device
        assert isinstance(p, Projector)
        assert isinstance(p.name, str) and p.name
        w, h = p.size
        assert type(w) is int and type(h) is int and w > 0 and h > 0
        if projector.kind == "sim":
            assert p.size == SIM_SIZE
        assert p.latency_s == LATENCY_S and p.shown == 0

    def test_grey_pattern_is_shown_exactly(self, projector: Backend) -> None:
        """A (H, W) pattern is on screen pixel for pixel as equal B, G, R, from call + latency."""
        p = projector.device
        pattern = _noise(p)
        called = time.monotonic()
        on = p.show(pattern)
        assert on >= called + p.latency_s
        assert on <= time.monotonic() + p.latency_s
        np.testing.assert_array_equal(projector.screen(on), np.dstack([pattern] * 3))
        assert p.shown == 1

    def test_bgr_pattern_is_shown_exactly(self, projector: Backend) -> None:
        """A (H, W, 3) pattern is on screen pixel for pixel, channels in BGR order."""
        p = projector.device
        pattern = _noise(p, 3, seed=1)
        w, h = p.size
        pattern[: h // 2, : w // 2] = (255, 0, 0)  # pure blue, in case the order is swapped
        called = time.monotonic()
        on = p.show(pattern)
        assert on >= called + p.latency_s
        np.testing.assert_array_equal(projector.screen(on), pattern)
        assert p.shown == 1

    def test_pattern_is_copied_and_views_are_accepted(self, projector: Backend) -> None:
        """The screen keeps the shown pixels when the caller reuses its buffer; strided,
        Fortran-ordered and read-only arrays show as their values."""
        p = projector.device
        w, h = p.size
        big = _noise_of((2 * h, 2 * w, 3), seed=2)
        view = big[::2, 1::2]  # strided
        expect = view.copy()
        on = p.show(view)
        big[:] = 7  # the caller reuses its buffer
        np.testing.assert_array_equal(projector.screen(on), expect)
        fortran = np.asfortranarray(_noise(p, seed=3))
        fortran.flags.writeable = False
        on = p.show(fortran)
        np.testing.assert_array_equal(projector.screen(on), np.dstack([fortran] * 3))
        assert p.shown == 2

    @pytest.mark.parametrize("bad", list(BAD_PATTERNS), ids=list(BAD_PATTERNS))
    def test_bad_pattern_is_refused_and_screen_unchanged(self, projector: Backend,
                                                         bad: str) -> None:
        """A pattern of the wrong size, dtype, ndim or channel count raises ProjectorError
        naming the projector and its WxH; the previous pattern stays, ``shown`` unchanged."""
        p = projector.device
        w, h = p.size
        before = _noise(p, seed=4)
        on = p.show(before)
        with pytest.raises(ProjectorError, match=_refused(p.name, p.size)):
            p.show(BAD_PATTERNS[bad](w, h))
        assert p.shown == 1
        np.testing.assert_array_equal(projector.screen(), np.dstack([before] * 3))
        np.testing.assert_array_equal(projector.screen(on), np.dstack([before] * 3))

    def test_blank_shows_black(self, projector: Backend) -> None:
        """blank() puts all black on screen from call + latency and counts as a pattern."""
        p = projector.device
        w, h = p.size
        p.show(np.full((h, w, 3), 255, np.uint8))
        called = time.monotonic()
        on = p.blank()
        assert on >= called + p.latency_s
        screen = projector.screen(on)
        assert screen is not None and screen.shape == (h, w, 3) and not screen.any()
        assert p.shown == 2

    def test_closed_projector_refuses_patterns(self, projector: Backend) -> None:
        """After close(), show() and blank() raise ProjectorError naming the projector;
        closing again is harmless."""
        p = projector.device
        p.show(_noise(p))
        p.close()
        closed = rf"projector {re.escape(p.name)} is closed"
        with pytest.raises(ProjectorError, match=closed):
            p.show(_noise(p))
        with pytest.raises(ProjectorError, match=closed):
            p.blank()
        p.close()
        assert p.shown == 1

    def test_a_display_that_goes_away_is_projector_gone(self, projector: Backend) -> None:
        """A display lost while in use raises ProjectorGone (a ProjectorError, a DeviceError)
        naming the projector, in one line; close() after it does not raise."""
        p = projector.device
        p.show(_noise(p))
        projector.unplug()
        with pytest.raises(ProjectorGone, match=rf"projector {re.escape(p.name)}\b") as info:
            p.show(_noise(p, seed=1))
        assert isinstance(info.value, ProjectorError) and isinstance(info.value, DeviceError)
        assert "\n" not in str(info.value)
        assert p.shown == 1
        p.close()

    def test_context_manager_closes(self, projector: Backend) -> None:
        """``with`` gives the projector itself and closes it on the way out, even on error."""
        p = projector.device
        with pytest.raises(RuntimeError, match="inside"), p as entered:
            assert entered is p
            on = p.show(_noise(p))
            np.testing.assert_array_equal(projector.screen(on), np.dstack([_noise(p)] * 3))
            raise RuntimeError("inside")
        with pytest.raises(ProjectorError, match="is closed"):
            p.blank()

    @pytest.mark.parametrize("latency", [-0.01, -math.inf, math.nan, math.inf])
    def test_bad_latency_is_refused(self, projector: Backend, latency: float) -> None:
        """A negative, NaN or infinite latency is a ValueError at construction (from the
        base class); the projector already open keeps working."""
        with pytest.raises(ValueError, match=r"projector latency must be >= 0 s, got"):
            projector.make(latency)
        p = projector.device
        pattern = _noise(p, seed=5)
        np.testing.assert_array_equal(projector.screen(p.show(pattern)),
                                      np.dstack([pattern] * 3))

    def test_many_stripe_patterns_each_shown_exactly(self, projector: Backend) -> None:
        """50 Gray-code stripe patterns (grey, then BGR) each read back exactly when shown."""
        p = projector.device
        patterns = stripe_patterns(p.size)
        assert len(patterns) == 50
        assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(patterns))
        last = -math.inf
        for k, pattern in enumerate(patterns):
            called = time.monotonic()
            on = p.show(pattern)
            assert on >= called + p.latency_s and on > last, k
            last = on
            expect = pattern if pattern.ndim == 3 else np.dstack([pattern] * 3)
            np.testing.assert_array_equal(projector.screen(on), expect, err_msg=f"pattern {k}")
        assert p.shown == 50


# --------------------------------------------------------------------------- sim only


def test_sim_history_gives_each_pattern_at_its_on_screen_time() -> None:
    """The sim's time-stamped history: after 50 shows, ``pattern_at`` gives pattern k at the
    time show() returned for it, and pattern k - 1 (None for the first) until k's latency
    has passed."""
    backend = _sim_backend()
    p = backend.device
    assert isinstance(p, SimProjector)
    patterns = stripe_patterns(p.size)
    called, on = [], []
    for pattern in patterns:
        called.append(time.monotonic())
        on.append(p.show(pattern))
        time.sleep(0.001)  # margins between the on-screen times
    for k, pattern in enumerate(patterns):
        np.testing.assert_array_equal(p.pattern_at(on[k]), pattern, err_msg=f"pattern {k}")
        stale = p.pattern_at(called[k] + p.latency_s - 0.0005)
        if k == 0:
            assert stale is None
        else:
            np.testing.assert_array_equal(stale, patterns[k - 1], err_msg=f"before {k}")
    np.testing.assert_array_equal(p.pattern_at(on[-1] + 1.0), patterns[-1])
    p.close()
    assert p.pattern_at() is None  # the history goes with the display
