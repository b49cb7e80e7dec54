"""Tests of scanner.processing.laser_colour on synthetic single laser-on frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanner.processing.laser import LaserLine
from scanner.processing.laser_colour import (
    ColourLine,
    ColourParams,
    extract_line_colour,
    laser_contrast,
)

H, W = 240, 320
CHANNEL = {"blue": 0, "green": 1, "red": 2}
PER_ROW = ColourParams(along_sigma=0.0)


def centres(seed: int) -> np.ndarray:
    """(H,) slanted, curved stripe centres at a random sub-pixel phase, pixels."""
    v = np.arange(H)
    phase = np.random.default_rng(seed).uniform(-0.5, 0.5)
    return 0.4 * W + 0.12 * v + 6.0 * np.sin(v / 30.0) + phase


def frame(colour: str = "green", *, amp: float = 40.0, bg=(170, 170, 170), sigma: float = 1.5,
          noise: float = 2.0, jpeg: int | None = None, seed: int = 0,
          crosstalk: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """A BGR laser-on frame (uint8) and its true centres.

    ``bg`` is the surface's BGR level, ``amp`` the laser's rise of its own
    channel (levels; ``crosstalk`` of it leaks into the others), clipped at 255
    as a sensor clips.
    """
    rng = np.random.default_rng(seed)
    c = centres(seed)
    x = np.arange(W)
    prof = amp * np.exp(-0.5 * ((x[None, :] - c[:, None]) / sigma) ** 2)
    img = np.zeros((H, W, 3)) + np.asarray(bg, np.float64)
    ch = CHANNEL[colour]
    for k in range(3):
        img[..., k] += prof if k == ch else crosstalk * prof
    img += rng.normal(0.0, noise, img.shape)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if jpeg is not None:
        _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img, c


def rms(line: LaserLine, c: np.ndarray) -> float:
    return float(np.sqrt(np.mean((line.cols - c[line.rows]) ** 2)))


@pytest.mark.parametrize("colour", ["red", "green", "blue"])
def test_each_colour_on_white(colour: str) -> None:
    img, c = frame(colour, amp=60.0)
    line = extract_line_colour(img, colour, params=PER_ROW)
    assert isinstance(line, ColourLine) and isinstance(line, LaserLine)
    assert len(line) == H and line.reason == ""
    assert rms(line, c) < 0.08
    assert np.median(line.width) == pytest.approx(2.355 * 1.5, rel=0.2)
    # Another colour's extractor sees no stripe of its own colour there.
    other = "red" if colour != "red" else "green"
    none = extract_line_colour(img, other)
    assert len(none) < 0.05 * H


@pytest.mark.parametrize("amp", [15.0, 30.0, 60.0])
def test_weak_green_on_white_jpeg(amp: float) -> None:
    # Real green-laser frames: 15-60 levels over a white surface, JPEG 4:2:0.
    img, c = frame("green", amp=amp, bg=(190, 190, 190), jpeg=85, seed=int(amp))
    line = extract_line_colour(img, "green")
    assert len(line) > 0.9 * H
    assert rms(line, c) < (0.35 if amp < 20 else 0.2)


def test_fit_on_the_laser_channel_beats_the_chroma_in_jpeg() -> None:
    # G - max(R, B) cancels the full-resolution luma of a JPEG frame: only the
    # subsampled chroma is left.  The centre is fitted on the laser channel.
    errs = {True: [], False: []}
    for seed in range(3):
        img, c = frame("green", amp=40.0, jpeg=85, seed=seed)
        for fit in errs:
            line = extract_line_colour(img, "green", params=ColourParams(fit_channel=fit,
                                                                         along_sigma=0.0))
            errs[fit].append(rms(line, c))
    assert np.median(errs[True]) < 0.6 * np.median(errs[False])


@pytest.mark.parametrize("bg", [(40, 170, 40), (40, 40, 170), (170, 40, 40), (30, 30, 30)],
                         ids=["green-object", "red-object", "blue-object", "black"])
def test_coloured_and_dark_surfaces(bg) -> None:
    img, c = frame("green", amp=50.0, bg=bg, seed=3)
    line = extract_line_colour(img, "green")
    assert len(line) > 0.95 * H
    assert rms(line, c) < 0.1


def test_half_green_half_white_object_and_room_light_gradient() -> None:
    img, c = frame("green", amp=40.0, seed=4)
    f = img.astype(np.float64)
    f[:, : W // 3, 1] += 60.0  # a green patch left of the stripe (a wide structure)
    f *= np.linspace(0.6, 1.2, W)[None, :, None]  # uneven room light
    img = np.clip(f, 0, 255).astype(np.uint8)
    line = extract_line_colour(img, "green")
    assert len(line) > 0.95 * H
    assert rms(line, c) < 0.12


def test_saturated_white_core() -> None:
    # A strong laser clips all three channels to 255 in the core; only its halo is green.
    img, c = frame("green", amp=900.0, bg=(60, 60, 60), sigma=2.0, crosstalk=0.35, seed=5)
    assert (img[H // 2, round(c[H // 2])] == 255).all()
    line = extract_line_colour(img, "green", params=PER_ROW)
    assert len(line) == H
    assert rms(line, c) < 0.15


def test_white_highlight_without_halo_is_not_a_stripe() -> None:
    img, c = frame("green", amp=40.0, seed=6)
    img[:, 250:254] = 255  # a specular highlight of room light: white, no green halo
    line = extract_line_colour(img, "green")
    assert len(line) > 0.95 * H
    assert rms(line, c) < 0.1


def test_stray_reflection_rows_are_rejected() -> None:
    img, c = frame("green", amp=50.0, bg=(100, 100, 100), seed=7)
    f = img.astype(np.int32)
    f[100:140, 250:254, 1] += 45  # a reflection as bright as the stripe in 40 rows
    img = np.clip(f, 0, 255).astype(np.uint8)
    line = extract_line_colour(img, "green")
    assert line.rejected["ambiguous"] >= 35
    assert not np.isin(np.arange(105, 135), line.rows).any()
    assert rms(line, c) < 0.1  # never the reflection's column


def test_background_frame_removes_a_static_stray_stripe() -> None:
    img, c = frame("green", amp=50.0, bg=(100, 100, 100), seed=8)
    f = img.astype(np.int32)
    f[:, 250:254, 1] += 45  # a laser line on the back wall, in every row
    img = np.clip(f, 0, 255).astype(np.uint8)
    assert len(extract_line_colour(img, "green")) < 0.05 * H  # every row ambiguous
    empty = np.full_like(img, 100)
    empty[:, 250:254, 1] = img[:, 250:254, 1]  # the empty scene, laser on: the wall line only
    line = extract_line_colour(img, "green", background=empty)
    assert len(line) > 0.95 * H
    assert rms(line, c) < 0.1


def test_no_stripe_says_why() -> None:
    img, _ = frame("green", amp=0.0, seed=9)
    line = extract_line_colour(img, "green")
    assert len(line) == 0
    assert "no green stripe above the noise" in line.reason
    assert line.noise > 0


def test_isolated_noise_spikes_are_not_a_line() -> None:
    rng = np.random.default_rng(10)
    img, _ = frame("green", amp=0.0, seed=10)
    rows = rng.choice(H, 30, replace=False)
    img[rows, rng.integers(0, W, 30), 1] = 255  # hot pixels, no two in consecutive rows
    assert len(extract_line_colour(img, "green")) == 0


def test_uint16_frames_match_uint8() -> None:
    img, _ = frame("red", amp=60.0, seed=11)
    a = extract_line_colour(img, "red")
    b = extract_line_colour(img.astype(np.uint16) * 257, "red")
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_allclose(a.cols, b.cols, atol=1e-3)


def test_contrast_signal() -> None:
    img = np.zeros((2, 4, 3), np.uint8)
    img[0, 0] = (10, 200, 50)  # BGR
    np.testing.assert_allclose(laser_contrast(img, "green")[0, 0], 150.0)
    np.testing.assert_allclose(laser_contrast(img, "red")[0, 0], -150.0)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((10, 10), np.uint8), "colour image"),
    (np.zeros((10, 10, 3), np.float32), "uint8 or uint16"),
    ([[1, 2, 3]], "numpy array"),
])
def test_bad_frames(bad, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        extract_line_colour(bad, "green")


def test_bad_arguments() -> None:
    img, _ = frame("green")
    with pytest.raises(ValueError, match="laser colour"):
        extract_line_colour(img, "yellow")
    with pytest.raises(ValueError, match="background"):
        extract_line_colour(img, "green", background=img[:10])
    with pytest.raises(ValueError, match="secondary_ratio"):
        ColourParams(secondary_ratio=0.0)
    with pytest.raises(ValueError, match="min_run"):
        ColourParams(min_run=0)
    with pytest.raises(ValueError, match="noise_k"):
        ColourParams(noise_k=float("nan"))
