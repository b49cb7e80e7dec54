"""The compiled row kernels of extract_line give the same lines as blurring whole images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanner.processing import laser_kernels
from scanner.processing.laser import LineParams, extract_line

pytestmark = pytest.mark.skipif(not laser_kernels.AVAILABLE, reason="numba is not installed")


def scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A noisy 240x320 BGR pair: a stripe, a weaker reflection, texture, saturated rows."""
    rng = np.random.default_rng(seed)
    h, w = 240, 320
    x = np.arange(w, dtype=np.float64)
    v = np.arange(h)
    c = 150.0 + 30.0 * np.sin(v / 40.0)
    red = 180.0 * np.exp(-0.5 * ((x[None, :] - c[:, None]) / 1.6) ** 2)
    red[60:90] += 120.0 * np.exp(-0.5 * ((x[None, :] - c[60:90, None] - 40.0) / 2.0) ** 2)
    red[100:110] *= 3.0
    red[200:] = 0.0
    off = rng.uniform(0.0, 40.0, (h, w, 3))
    on = off.copy()
    on[..., 2] += red
    noisy = [np.clip(np.rint(a + rng.normal(0.0, 3.0, a.shape)), 0, 255).astype(np.uint8)
             for a in (on, off)]
    return noisy[0], noisy[1]


def blur_reference(d: np.ndarray, g: np.ndarray) -> np.ndarray:
    """OpenCV's row blur of a uint8 image, as extract_line's fallback computes it."""
    return cv2.sepFilter2D(d, cv2.CV_32F, g[:, None], np.ones((1, 1), np.float32),
                           borderType=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_row_peaks_equal_the_whole_image_argmax(seed: int) -> None:
    on, off = scene(seed)
    d = np.ascontiguousarray(cv2.subtract(on, off)[..., 2])
    g = cv2.getGaussianKernel(7, 1.0, cv2.CV_32F).ravel()
    s = blur_reference(d, g)
    j, peak, bmax = laser_kernels.row_peaks(d, g, 0)
    # OpenCV without fused multiply-adds (some CPUs) rounds differently: then 1e-5 apart.
    np.testing.assert_allclose(peak, s.max(axis=1), rtol=1e-5)
    exact = np.array_equal(peak, s.max(axis=1))
    if exact:
        np.testing.assert_array_equal(j, s.argmax(axis=1))
    excl = np.full(d.shape[0], 5, np.int64)
    sec = laser_kernels.row_secondary(d, g, bmax, j, excl, np.zeros(d.shape[0]))
    blank = s.copy()
    for i, c in enumerate(j):
        blank[i, max(c - 5, 0): c + 6] = 0.0
    np.testing.assert_allclose(sec, blank.max(axis=1), rtol=1e-5)


@pytest.mark.parametrize("params", [LineParams(), LineParams(smooth_sigma=0.0),
                                    LineParams(secondary_ratio=0.3, along_sigma=0.0),
                                    LineParams(smooth_sigma=2.0, min_contrast=0.0),
                                    LineParams(adaptive_window=False, window=4, fit_floor=0.2)])
@pytest.mark.parametrize("grey", [False, True])
def test_extract_line_is_the_same_without_the_kernels(params: LineParams, grey: bool,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = [scene(seed) for seed in range(3)]
    # A stripe cut by the frame's edge: rows whose width cannot be measured.
    pairs.append(tuple(np.ascontiguousarray(np.roll(a, -145, axis=1)) for a in pairs[0]))
    if grey:  # one channel: the per-row fit reads a 2-D frame for saturation
        pairs = [tuple(np.ascontiguousarray(a[..., 2]) for a in p) for p in pairs]
    fast = [extract_line(on, off, params) for on, off in pairs]
    monkeypatch.setattr(laser_kernels, "AVAILABLE", False)
    for (on, off), a in zip(pairs, fast, strict=True):
        b = extract_line(on, off, params)
        np.testing.assert_array_equal(a.rows, b.rows)
        np.testing.assert_allclose(a.cols, b.cols, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(a.peak, b.peak)
        np.testing.assert_allclose(a.width, b.width, rtol=0, atol=1e-12)


def test_channel_difference_and_smoothing_match_their_numpy_forms() -> None:
    import cv2

    from scanner.processing import stripe_fit

    rng = np.random.default_rng(11)
    on = rng.integers(0, 256, (37, 101, 3), dtype=np.uint8)
    off = rng.integers(0, 256, (37, 101, 3), dtype=np.uint8)
    for c in range(3):
        d, bmax = laser_kernels.channel_difference(on, off, c)
        np.testing.assert_array_equal(d, cv2.extractChannel(cv2.subtract(on, off), c))
        padded = np.pad(d, ((0, 0), (0, 128 - 101)))
        np.testing.assert_array_equal(bmax, padded.reshape(37, 4, 32).max(axis=2))
    rows = np.r_[np.arange(5, 60), np.arange(70, 72), np.arange(80, 130)]
    cols = 300 + np.cumsum(rng.normal(0, 0.3, rows.size))
    runs = stripe_fit.run_ids(rows, cols, np.zeros_like(cols), 2.0)
    fast = stripe_fit.smooth_along(rows, cols, runs, 2.5)
    try:
        laser_kernels.AVAILABLE = False
        slow = stripe_fit.smooth_along(rows, cols, runs, 2.5)
    finally:
        laser_kernels.AVAILABLE = True
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    assert np.abs(fast - cols).max() > 0.01  # it did smooth
