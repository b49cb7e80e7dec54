"""The projector interface and the pygame display backend, headless."""

from __future__ import annotations

import os

import numpy as np
import pytest

from scanner.devices.projector import Projector, ProjectorError
from scanner.errors import InputError


class _Recorder(Projector):
    def __init__(self) -> None:
        super().__init__("rec", (8, 6), latency_s=0.25)
        self.images: list[np.ndarray] = []

    def _show(self, image: np.ndarray) -> None:
        self.images.append(image)


def test_show_checks_patterns_and_reports_when_they_are_on_screen() -> None:
    import time

    p = _Recorder()
    before = time.monotonic()
    on = p.show(np.full((6, 8), 255, np.uint8))
    assert on >= before + 0.25
    with pytest.raises(ProjectorError, match="8x6 uint8"):
        p.show(np.zeros((6, 9), np.uint8))
    with pytest.raises(ProjectorError, match="8x6 uint8"):
        p.show(np.zeros((6, 8), np.float32))
    p.blank()
    assert not p.images[-1].any() and p.shown == 2
    p.close()
    with pytest.raises(ProjectorError, match="closed"):
        p.show(np.zeros((6, 8), np.uint8))


@pytest.fixture
def dummy_video(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    yield


def test_pygame_projector_shows_exact_pixels(dummy_video) -> None:
    import pygame

    from scanner.devices.projector_pygame import PygameProjector

    pygame.display.init()
    size = tuple(pygame.display.get_desktop_sizes()[0])
    pygame.display.quit()
    with PygameProjector(display=0) as proj:
        assert proj.size == size
        w, h = size
        pattern = ((np.arange(w)[None, :] // 7 + np.arange(h)[:, None] // 5) % 2 * 255)
        proj.show(pattern.astype(np.uint8))
        shown = proj.screen()
        assert shown.shape == (h, w, 3)
        np.testing.assert_array_equal(shown[:, :, 0], pattern)
        colour = np.zeros((h, w, 3), np.uint8)
        colour[:10, :20] = (255, 0, 0)  # BGR blue
        proj.show(colour)
        np.testing.assert_array_equal(proj.screen(), colour)
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"


def test_pygame_projector_refuses_a_missing_display_or_wrong_size(dummy_video) -> None:
    from scanner.devices.projector_pygame import PygameProjector

    with pytest.raises(InputError, match="--display 5: there are 1 displays"):
        PygameProjector(display=5)
    with pytest.raises(InputError, match="patterns must match its resolution"):
        PygameProjector(display=0, size=(123, 45))
