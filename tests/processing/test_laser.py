"""Tests of scanner.processing.laser on synthetic frames with known stripe centres."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanner.processing.laser import LaserLine, LineParams, extract_line, extract_line_baseline
from scanner.processing.stripe_fit import run_ids, smooth_along

H, W = 240, 320


def stripe_centres(rng: np.random.Generator, h: int = H, w: int = W) -> np.ndarray:
    """(h,) slanted, curved stripe centres, a continuous surface's, at a random sub-pixel phase.

    The slope (0.12 px/row) sweeps every sub-pixel phase along the stripe.  No
    per-row jitter: no surface does that, and ``extract_line`` smooths along the
    stripe (``LineParams.along_sigma``); :data:`PER_ROW` turns that off.
    """
    v = np.arange(h)
    return 0.4 * w + 0.12 * v + 6.0 * np.sin(v / 30.0) + rng.uniform(-0.5, 0.5)


def jittered_centres(rng: np.random.Generator, h: int = H, w: int = W) -> np.ndarray:
    """(h,) stripe centres with an independent random sub-pixel part per row."""
    return np.round(stripe_centres(rng, h, w)) + rng.uniform(-0.5, 0.5, h)


#: One independent centre per row: the cross-section fit alone.
PER_ROW = LineParams(along_sigma=0.0)
# The synthetic frames stand for rows of a high-resolution camera (per-row noise as there):
# the along-stripe lengths in their own rows, not scaled down for a 240-row frame.
UNSCALED = LineParams(along_reference_rows=None)


def gaussian_rows(centres: np.ndarray, sigma: float, amp: float, w: int = W) -> np.ndarray:
    """(h, w) float64 Gaussian profiles sampled at pixel centres; NaN centre = no laser."""
    x = np.arange(w, dtype=np.float64)
    c = np.nan_to_num(centres, nan=-1e6)
    return amp * np.exp(-0.5 * ((x[None, :] - c[:, None]) / sigma) ** 2)


def make_pair(
    *,
    sigma: float = 1.5,
    amp: float = 150.0,
    read_noise: float = 0.0,
    texture: float = 0.0,
    gaps: tuple[slice, ...] = (),
    seed: int = 0,
    extra: np.ndarray | None = None,
    full_scale: float = 255.0,
    dtype: type = np.uint8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A BGR laser-on / laser-off pair and the true centres (NaN where the laser is absent).

    The background is a smooth ambient level plus optional speckle ``texture``
    (levels) that is the same in both frames; noise is read noise plus shot noise.
    """
    rng = np.random.default_rng(seed)
    centres = stripe_centres(rng)
    for g in gaps:
        centres[g] = np.nan
    background = 8.0 + 4.0 * np.sin(np.arange(W) / 40.0)[None, :] + np.zeros((H, 1))
    if texture:
        background = background + texture * rng.random((H, W))
    laser = gaussian_rows(centres, sigma, amp)
    if extra is not None:
        laser = laser + extra
    k = full_scale / 255.0

    def shoot(img: np.ndarray) -> np.ndarray:
        if read_noise:
            # Shot noise ~ sqrt(signal) (gain 1 level/electron-ish) plus read noise.
            img = img + rng.normal(0.0, 1.0, img.shape) * np.sqrt(read_noise**2 + 0.05 * img)
        return np.clip(np.rint(img * k), 0, full_scale).astype(dtype)

    bgr_off = np.stack([background * 0.9, background * 1.1, background], axis=-1)
    bgr_on = bgr_off.copy()
    bgr_on[..., 2] += laser
    bgr_on[..., 1] += 0.05 * laser  # a little laser light leaks into green
    return shoot(bgr_on), shoot(bgr_off), centres


def errors(line: LaserLine, centres: np.ndarray) -> np.ndarray:
    return line.cols - centres[line.rows]


@pytest.mark.parametrize("sigma", [0.8, 1.0, 1.5, 2.0, 2.5, 3.0])
def test_noise_free_subpixel_error(sigma: float) -> None:
    on, off, centres = make_pair(sigma=sigma, amp=200.0, seed=int(sigma * 10))
    line = extract_line(on, off, PER_ROW)
    assert len(line) == H
    np.testing.assert_array_equal(line.rows, np.arange(H))
    assert np.max(np.abs(errors(line, centres))) < 0.02
    # Smoothed along the stripe: the curvature (6 px over 30 rows) costs < 0.04 px.
    assert np.max(np.abs(errors(extract_line(on, off), centres))) < 0.04
    fwhm = 2.0 * np.sqrt(2.0 * np.log(2.0)) * sigma
    assert np.median(line.width) == pytest.approx(fwhm, rel=0.15)
    assert np.median(line.peak) == pytest.approx(200.0, rel=0.1)


@pytest.mark.parametrize("sigma", [0.8, 1.5, 3.0])
def test_gaussian_fit_unbiased_without_quantisation(sigma: float) -> None:
    # 16-bit frames make quantisation negligible, so what is left is the method's bias.
    on, off, centres = make_pair(
        sigma=sigma, amp=200.0, full_scale=65535.0, dtype=np.uint16, seed=3
    )
    line = extract_line(on, off, PER_ROW)
    assert len(line) == H
    err = errors(line, centres)
    assert np.max(np.abs(err)) < 2e-3
    assert abs(np.mean(err)) < 5e-4


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
def test_noisy_frames_beat_centre_of_mass(sigma: float) -> None:
    on, off, centres = make_pair(sigma=sigma, amp=120.0, read_noise=2.0, texture=20.0, seed=7)
    line = extract_line(on, off, UNSCALED)
    assert len(line) >= 0.95 * H
    rms = np.sqrt(np.mean(errors(line, centres) ** 2))
    assert rms < 0.1

    for base_off in (None, off):  # Horus with and without its background removal
        base = extract_line_baseline(on, base_off, threshold=50.0)
        base_rms = np.sqrt(np.mean(errors(base, centres) ** 2))
        assert rms < 0.5 * base_rms


def test_rows_without_laser_are_not_returned() -> None:
    gaps = (slice(0, 30), slice(100, 140), slice(230, H))
    on, off, centres = make_pair(read_noise=2.5, texture=60.0, gaps=gaps, seed=11)
    line = extract_line(on, off)
    absent = np.isnan(centres)
    assert not absent[line.rows].any()
    assert len(line) >= 0.95 * np.count_nonzero(~absent)
    assert np.sqrt(np.mean(errors(line, centres) ** 2)) < 0.1


def test_laser_off_everywhere_gives_empty_line() -> None:
    on, off, _ = make_pair(read_noise=3.0, texture=80.0, gaps=(slice(0, H),), seed=5)
    line = extract_line(on, off)
    assert len(line) == 0
    assert line.pixels.shape == (0, 2)


def test_weak_laser_below_min_contrast_is_rejected() -> None:
    on, off, _ = make_pair(amp=8.0)
    assert len(extract_line(on, off)) == 0
    assert len(extract_line(on, off, LineParams(min_contrast=5.0))) == H


def test_secondary_reflection_rejects_the_row() -> None:
    rng = np.random.default_rng(2)
    centres = stripe_centres(rng)
    refl = np.full(H, np.nan)
    strong = np.arange(40, 60)  # reflection weaker than the laser but above 0.6 of it
    brighter = np.arange(120, 130)  # reflection brighter than the laser
    weak = np.arange(180, 200)  # faint reflection: harmless
    refl[strong] = centres[strong] + 45.0
    refl[brighter] = centres[brighter] - 60.0
    refl[weak] = centres[weak] + 45.0
    amp = np.zeros(H)
    amp[strong], amp[brighter], amp[weak] = 0.8, 1.3, 0.3
    extra = gaussian_rows(refl, 2.0, 150.0) * amp[:, None]
    on, off, truth = make_pair(extra=extra, read_noise=1.0, seed=2)
    np.testing.assert_allclose(truth, centres)

    line = extract_line(on, off)
    got = set(line.rows.tolist())
    assert got.isdisjoint(strong.tolist())
    assert got.isdisjoint(brighter.tolist())
    assert set(weak.tolist()) <= got
    # Whatever is reported is the laser, never the reflection.
    assert np.max(np.abs(errors(line, centres))) < 0.3


def test_narrow_stripe_and_hot_pixels() -> None:
    on, off, centres = make_pair(sigma=0.5, amp=200.0, seed=17)
    line = extract_line(on, off, PER_ROW)
    assert len(line) == H
    assert np.max(np.abs(errors(line, centres))) < 0.02

    # A lone hot pixel with dark neighbours is no stripe.
    on, off, _ = make_pair(gaps=(slice(0, H),), seed=18)
    on[::10, 33, 2] = 200
    assert len(extract_line(on, off)) == 0


def test_too_wide_blob_is_rejected() -> None:
    on, off, _ = make_pair(sigma=12.0, amp=150.0)  # FWHM 28 px > max_width 20
    assert len(extract_line(on, off)) == 0
    assert len(extract_line(on, off, LineParams(max_width=40.0))) == H


@pytest.mark.parametrize("texture", [0.0, 30.0])
def test_saturated_plateau_gives_plateau_centre(texture: float) -> None:
    # Peak of 1500 levels clipped at 255: a flat top some 5 px wide.
    on, off, centres = make_pair(sigma=1.5, amp=1500.0, texture=texture, seed=4)
    assert (on[..., 2] == 255).sum(axis=1).min() >= 4
    line = extract_line(on, off)
    assert len(line) == H
    assert np.max(np.abs(errors(line, centres))) < 0.1


def test_saturated_flat_top_profile() -> None:
    # A flat-topped (super-Gaussian) stripe, saturated: the log fit would fail.
    rng = np.random.default_rng(9)
    c = stripe_centres(rng)
    x = np.arange(W)
    prof = 400.0 * np.exp(-(((x[None, :] - c[:, None]) / 3.0) ** 4))
    on = np.clip(np.rint(prof + 10.0), 0, 255).astype(np.uint8)
    line = extract_line(on)
    assert len(line) == H
    assert np.max(np.abs(line.cols - c[line.rows])) < 0.1


def test_saturation_level_for_12_bit_data_in_uint16() -> None:
    on, off, centres = make_pair(amp=1500.0, full_scale=4095.0, dtype=np.uint16, seed=6)
    line = extract_line(on, off, LineParams(saturation_level=4095))
    assert len(line) == H
    assert np.max(np.abs(errors(line, centres))) < 0.1


def test_uint16_frames_scale_the_contrast_threshold() -> None:
    on, off, centres = make_pair(amp=150.0, full_scale=65535.0, dtype=np.uint16, seed=8)
    line = extract_line(on, off, PER_ROW)
    assert len(line) == H
    assert np.median(line.peak) == pytest.approx(150.0, rel=0.05)  # still 8-bit levels
    assert np.max(np.abs(errors(line, centres))) < 0.01

    weak_on, weak_off, _ = make_pair(amp=8.0, full_scale=65535.0, dtype=np.uint16)
    assert len(extract_line(weak_on, weak_off)) == 0  # 8 levels < 12: threshold was scaled


def test_grayscale_and_no_off_frame() -> None:
    on, off, centres = make_pair(seed=12)
    gray_line = extract_line(on[..., 2], off[..., 2])
    np.testing.assert_allclose(gray_line.cols, extract_line(on, off).cols)
    line = extract_line(on)  # the smooth background is no stripe
    assert len(line) == H
    assert np.max(np.abs(errors(line, centres))) < 0.05


@pytest.mark.parametrize("sigma", [1.0, 3.0])
def test_pedestal_under_the_stripe_does_not_bias(sigma: float) -> None:
    # No off frame and a background of 15 % of the peak: the log of (Gaussian +
    # constant) is no parabola, so without pedestal removal the fit is biased.
    rng = np.random.default_rng(19)
    c = stripe_centres(rng)
    on = gaussian_rows(c, sigma, 100.0) + 15.0
    line = extract_line(np.rint(on * 257.0).astype(np.uint16), params=PER_ROW)
    assert len(line) == H
    assert np.max(np.abs(line.cols - c[line.rows])) < 5e-3


def test_channel_weights_select_the_laser_colour() -> None:
    on, off, centres = make_pair(seed=13)
    green_on = on[..., [0, 2, 1]]  # stripe now in the green channel
    green_off = off[..., [0, 2, 1]]
    assert len(extract_line(green_on, green_off)) == 0
    line = extract_line(green_on, green_off, LineParams(channel_weights=(0.0, 1.0, 0.0)))
    assert len(line) == H
    mixed = extract_line(on, off, LineParams(channel_weights=(-0.5, 0.2, 1.0)))
    assert len(mixed) == H
    assert np.max(np.abs(errors(mixed, centres))) < 0.05


def test_roi_limits_search_and_keeps_frame_coordinates() -> None:
    on, off, centres = make_pair(seed=14)
    roi = (60, 50, 260, 180)
    line = extract_line(on, off, PER_ROW, roi=roi)
    np.testing.assert_array_equal(line.rows, np.arange(50, 180))
    assert np.max(np.abs(errors(line, centres))) < 0.02
    # An roi beside the stripe finds nothing.
    assert len(extract_line(on, off, roi=(0, 0, 60, H))) == 0


def test_stripe_at_the_image_edge_does_not_crash() -> None:
    on, off, _ = make_pair(seed=15)
    line = extract_line(np.ascontiguousarray(on[:, 120:]), np.ascontiguousarray(off[:, 120:]))
    assert np.all((line.cols >= 0) & (line.cols <= W - 121))


def test_laser_line_container() -> None:
    line = LaserLine(rows=[3, 5], cols=[10.25, 11.5], peak=[100, 90], width=[3.0, 3.2])
    assert len(line) == 2
    np.testing.assert_allclose(line.pixels, [[10.25, 3.0], [11.5, 5.0]])
    assert line.rows.dtype == np.int64 and line.cols.dtype == np.float64
    with pytest.raises(ValueError, match="cols"):
        LaserLine(rows=[1, 2], cols=[1.0], peak=[1.0, 1.0], width=[1.0, 1.0])


def test_baseline_centre_of_mass() -> None:
    on, _, centres = make_pair(gaps=(slice(0, 20),), seed=16)
    # Blur, window and SGF off: the plain per-row centre of mass of the thresholded image.
    line = extract_line_baseline(on, blur=0, window=None, refinement="none")
    np.testing.assert_array_equal(line.rows, np.arange(20, H))
    assert np.sqrt(np.mean(errors(line, centres) ** 2)) < 0.2
    with pytest.raises(ValueError, match="channel"):
        extract_line_baseline(on, channel=3)


def smooth_pair(
    texture: float, seed: int = 0, sigma: float = 1.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Laser-on / laser-off BGR pair of a smooth stripe (a continuous surface, as Horus'
    row-averaging blur and SGF assume) on a textured background, and its true centres."""
    rng = np.random.default_rng(seed)
    v = np.arange(H)
    centres = 0.4 * W + 0.12 * v + 6.0 * np.sin(v / 30.0)
    # Low-frequency albedo patches (which a 5x5 box blur does not average away).
    blobs = cv2.GaussianBlur(rng.random((H, W)), (0, 0), 6.0)
    blobs = (blobs - blobs.min()) / (blobs.max() - blobs.min())
    background = 10.0 + texture * blobs

    def shoot(img: np.ndarray) -> np.ndarray:
        img = img + rng.normal(0.0, 1.5, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    off = np.stack([background, background, background], axis=-1)
    on = off.copy()
    on[..., 2] += gaussian_rows(centres, sigma, 150.0)
    return shoot(on), shoot(off), centres


def test_baseline_horus_defaults_with_background_removal() -> None:
    # Texture up to 70 levels: above Horus' threshold of 50 in the raw frame.
    on, off, centres = smooth_pair(texture=60.0, seed=2)
    line = extract_line_baseline(on, off)
    np.testing.assert_array_equal(line.rows, np.arange(H))
    rms = np.sqrt(np.mean(errors(line, centres) ** 2))
    assert rms < 0.15
    assert np.all(line.width <= 2 * 8 + 1)  # the window
    # Without the laser-off frame the texture above threshold inside the window pulls
    # the centre of mass off the stripe.
    raw = extract_line_baseline(on)
    assert np.sqrt(np.mean(errors(raw, centres) ** 2)) > 2 * rms
    # triscan's extraction on the same pair is better still.
    ours = extract_line(on, off)
    assert np.sqrt(np.mean(errors(ours, centres) ** 2)) < 0.5 * rms


def test_baseline_background_removal_drops_rows_without_laser() -> None:
    on, off, _ = smooth_pair(texture=80.0, seed=3)
    on[100:140] = off[100:140]  # the laser is occluded in these rows
    raw = extract_line_baseline(on)
    assert np.isin(np.arange(100, 140), raw.rows).all()  # texture taken for the laser
    line = extract_line_baseline(on, off)
    assert not np.isin(np.arange(100, 140), line.rows).any()


def test_baseline_window_ignores_a_far_reflection() -> None:
    on, off, centres = smooth_pair(texture=0.0, seed=4)
    # Dimmer than the stripe at its peak but with more light in all.
    reflection = gaussian_rows(centres + 30.0, 3.0, 90.0)
    on[..., 2] = np.clip(on[..., 2] + np.rint(reflection), 0, 255).astype(np.uint8)
    kw = {"refinement": "none"}
    near = extract_line_baseline(on, off, **kw)
    assert np.sqrt(np.mean(errors(near, centres) ** 2)) < 0.25
    wide = extract_line_baseline(on, off, window=None, **kw)
    assert np.mean(errors(wide, centres)) > 5.0  # pulled towards the reflection


def test_baseline_sgf_smooths_within_runs_only() -> None:
    # Two runs of rows at constant but different columns, split by rows without laser:
    # smoothing across the gap would blend them.
    centres = np.full(H, np.nan)
    centres[10:100] = 100.0
    centres[110:200] = 200.0
    img = np.clip(np.rint(gaussian_rows(centres, 1.5, 200.0)), 0, 255).astype(np.uint8)
    line = extract_line_baseline(img)
    # The 5x5 box blur spreads each run by up to 2 rows; the gap stays.
    assert set(range(10, 100)) | set(range(110, 200)) <= set(line.rows)
    assert set(line.rows) <= set(range(8, 102)) | set(range(108, 202))
    np.testing.assert_allclose(line.cols, np.where(line.rows < 105, 100.0, 200.0), atol=1e-3)
    # Noise along the rows is smoothed: SGF lowers the row-to-row scatter.
    on, off, centres = smooth_pair(texture=0.0, seed=5, sigma=1.0)
    plain = errors(extract_line_baseline(on, off, refinement="none"), centres)
    sgf = errors(extract_line_baseline(on, off), centres)
    assert np.std(np.diff(sgf)) < 0.5 * np.std(np.diff(plain))


def test_baseline_uint16_matches_uint8() -> None:
    on8, off8, _ = smooth_pair(texture=60.0, seed=6)
    on16, off16 = on8.astype(np.uint16) * 257, off8.astype(np.uint16) * 257
    # No blur: Horus' box blur rounds to the frame's integer levels, which differ.
    a = extract_line_baseline(on8, off8, blur=0)
    b = extract_line_baseline(on16, off16, blur=0)
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_allclose(a.cols, b.cols, atol=1e-4)
    np.testing.assert_allclose(a.peak, b.peak)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"threshold": -1.0}, "threshold"),
        ({"threshold": float("nan")}, "threshold"),
        ({"blur": -1}, "blur"),
        ({"blur": 1.5}, "blur"),
        ({"window": -2}, "window"),
        ({"refinement": "ransac"}, "refinement"),
        ({"off": np.zeros((10, 12, 3), np.uint8)}, "differ"),
        ({"off": np.zeros((10, 10, 3), np.uint16)}, "differ"),
    ],
)
def test_baseline_bad_settings_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        extract_line_baseline(np.zeros((10, 10, 3), np.uint8), **kwargs)


@pytest.mark.parametrize(
    ("on", "off", "match"),
    [
        (np.zeros((10, 10, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), "shape"),
        (np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.uint8), "shape"),
        (np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 3), np.uint16), "dtype"),
        (np.zeros((10, 10, 3), np.float32), None, "uint8 or uint16"),
        (np.zeros((10, 10, 4), np.uint8), None, r"\(H, W\) or \(H, W, 3\)"),
        (np.zeros((10,), np.uint8), None, r"\(H, W\) or \(H, W, 3\)"),
        ([[0, 1], [2, 3]], None, "numpy array"),
    ],
)
def test_bad_frames_raise(on: object, off: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        extract_line(on, off)  # type: ignore[arg-type]


@pytest.mark.parametrize("roi", [(0, 0, 0, 10), (5, 0, 3, 10), (0, 0, 11, 10), (-1, 0, 5, 5)])
def test_bad_roi_raises(roi: tuple[int, int, int, int]) -> None:
    with pytest.raises(ValueError, match="roi"):
        extract_line(np.zeros((10, 10), np.uint8), roi=roi)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"min_contrast": -1.0},
        {"window": 0},
        {"window": 2.5},
        {"max_width": 0.0},
        {"secondary_ratio": 0.0},
        {"secondary_ratio": 1.5},
        {"channel_weights": (0.0, 0.0, 0.0)},
        {"channel_weights": (1.0, 0.0)},
        {"channel_weights": (0.0, float("nan"), 1.0)},
        {"smooth_sigma": -0.5},
        {"min_separation": -1.0},
        {"saturation_level": 0.0},
        {"fit_floor": 0.5},
        {"min_contrast": float("inf")},
        {"along_sigma": -1.0},
        {"along_sigma": float("nan")},
        {"subsurface": 1},
        {"edge_sigma": -1.0},
        {"edge_tolerance": -0.1},
    ],
)
def test_bad_params_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="LineParams"):
        LineParams(**kwargs)


def test_isolated_noise_peaks_are_not_stripe_points() -> None:
    # Dark frame, strong isolated spikes (as gamma-amplified noise gives) in a few rows,
    # and a real stripe in rows 100..199: only the stripe survives.
    on = np.zeros((240, 320, 3), np.uint8)
    off = np.zeros_like(on)
    cols = np.arange(320)
    for row in range(100, 200):
        on[row, :, 2] = np.clip(120 * np.exp(-0.5 * ((cols - 150.3) / 1.5) ** 2), 0, 255)
    for row, col in [(10, 40), (30, 280), (60, 200), (220, 10)]:
        on[row, col - 1:col + 2, 2] = [20, 40, 20]
    line = extract_line(on, off)
    assert set(line.rows.tolist()) == set(range(100, 200))
    # With the run filter off the spikes come through: the test above can fail.
    loose = extract_line(on, off, LineParams(min_run=1))
    assert {10, 30, 60, 220} <= set(loose.rows.tolist())


def test_run_filter_splits_at_jumps() -> None:
    on = np.zeros((60, 200), np.uint8)
    cols = np.arange(200)
    for row in range(0, 60):
        centre = 50.0 if row % 2 == 0 else 150.0  # alternating: no coherent run
        on[row] = np.clip(100 * np.exp(-0.5 * ((cols - centre) / 1.5) ** 2), 0, 255)
    assert len(extract_line(on, np.zeros_like(on))) == 0


def test_smoothing_along_the_stripe_averages_speckle_out() -> None:
    # Speckle moves each row's centre independently (here +-0.3 px RMS) while the
    # surface is smooth: the fit along the stripe must take most of that out.
    rng = np.random.default_rng(23)
    truth = stripe_centres(rng)
    seen = truth + rng.normal(0.0, 0.3, H)
    on = np.rint(gaussian_rows(seen, 1.5, 150.0) + 5.0).astype(np.uint8)
    off = np.full_like(on, 5)
    per_row = extract_line(on, off, PER_ROW)
    smooth = extract_line(on, off, UNSCALED)
    assert len(smooth) == len(per_row) == H
    rms_row = np.sqrt(np.mean((per_row.cols - truth) ** 2))
    rms_smooth = np.sqrt(np.mean((smooth.cols - truth) ** 2))
    assert rms_row == pytest.approx(0.3, rel=0.2)
    assert rms_smooth < 0.6 * rms_row


def test_smoothing_scales_with_the_frame_height() -> None:
    # Rows of a 240-row frame span 4x the view of a 960-row frame's: a quarter of the smoothing.
    rng = np.random.default_rng(29)
    seen = stripe_centres(rng) + rng.normal(0.0, 0.3, H)
    on = np.rint(gaussian_rows(seen, 1.5, 150.0) + 5.0).astype(np.uint8)
    off = np.full_like(on, 5)
    scaled = extract_line(on, off)
    quarter = extract_line(on, off, LineParams(along_sigma=0.75, edge_sigma=0.375,
                                               edge_tolerance=0.05, along_reference_rows=None))
    np.testing.assert_allclose(scaled.cols, quarter.cols, atol=1e-9)
    assert np.abs(scaled.cols - extract_line(on, off, UNSCALED).cols).max() > 0.05
    with pytest.raises(ValueError, match="along_reference_rows"):
        LineParams(along_reference_rows=0.0)


def test_smooth_along_keeps_lines_and_runs_apart() -> None:
    # A straight slanted line stays exact up to the ends of its run (a local line,
    # not a moving average), and a second run 30 px over is not pulled toward it.
    rows = np.r_[np.arange(0, 40), np.arange(40, 60)]
    cols = np.r_[100.0 + 0.7 * np.arange(40), 130.0 + 0.7 * np.arange(40, 60)]
    runs = run_ids(rows, cols, np.full(rows.size, 3.0), 4.0)
    np.testing.assert_array_equal(runs, np.r_[np.zeros(40), np.ones(20)])
    out = smooth_along(rows, cols, runs, 2.0)
    np.testing.assert_allclose(out, cols, atol=1e-9)
    np.testing.assert_array_equal(smooth_along(rows, cols, runs, 0.0), cols)
    noisy = cols + np.where(np.arange(rows.size) % 2 == 0, 0.2, -0.2)
    assert np.max(np.abs(smooth_along(rows, noisy, runs, 2.0) - cols)) < 0.12


def exgauss_rows(centres: np.ndarray, sigma: float, tau: float, amp: float) -> np.ndarray:
    """(H, W) Gaussian profiles convolved with an exponential tail of mean ``tau`` px (> 0:
    toward larger columns), as subsurface scattering makes them; peak about ``amp``."""
    x = np.arange(W, dtype=np.float64)
    t = np.arange(0.0, 8.0 * abs(tau), 0.05)
    k = np.exp(-t / abs(tau))
    k /= k.sum()
    prof = np.zeros((centres.size, W))
    for shift, weight in zip(np.sign(tau) * t, k, strict=True):
        prof += weight * np.exp(-0.5 * ((x[None, :] - centres[:, None] - shift) / sigma) ** 2)
    return amp * prof / prof.max(axis=1, keepdims=True)


@pytest.mark.parametrize("tau", [1.2, -1.2])
def test_subsurface_correction_finds_the_entry_point(tau: float) -> None:
    # A translucent profile: its centre is tau px into the body; the moment
    # correction puts it back on the surface, on either side.
    truth = stripe_centres(np.random.default_rng(5))
    on = np.rint(exgauss_rows(truth, 2.0, tau, 180.0) * 257.0).astype(np.uint16)
    off = np.zeros_like(on)
    plain = extract_line(on, off)
    fixed = extract_line(on, off, LineParams(subsurface=True))
    assert len(fixed) == len(plain) == H
    assert abs(np.median(plain.cols - truth) - tau) < 0.5 * abs(tau)
    assert np.max(np.abs(fixed.cols - truth)) < 0.15


def test_edges_keep_the_narrow_fit() -> None:
    # A corner (the stripe turns by 1.5 px/row) is rounded off by the wide fit;
    # there the narrow one takes over, while straight parts get the wide one.
    rows = np.arange(80)
    cols = 100.0 + np.where(rows < 40, 0.0, 1.5 * (rows - 40))
    on = np.rint(gaussian_rows(cols, 1.5, 150.0, w=W)[:80] * 257.0).astype(np.uint16)
    truth = cols
    line = extract_line(on, np.zeros_like(on),
                        LineParams(max_jump=6.0, along_reference_rows=None))
    wide_only = extract_line(on, np.zeros_like(on),
                             LineParams(max_jump=6.0, edge_tolerance=1e3,
                                        along_reference_rows=None))
    assert len(line) == len(wide_only) == 80
    near = np.abs(rows - 40) <= 3
    assert np.max(np.abs(wide_only.cols - truth)[near]) > 0.5
    assert np.max(np.abs(line.cols - truth)[near]) < 0.5 * np.max(
        np.abs(wide_only.cols - truth)[near])
