"""Laser stripe extraction: one sub-pixel stripe point per image row.

The scanner's laser plane contains (roughly) the vertical rotation axis, so in
the image the stripe runs from top to bottom and crosses every row at most once
(a second crossing is a reflection).  Everything here is a pure function of
the frames: arrays in, arrays out.

Conventions
-----------
* Frames are ``uint8`` (or ``uint16``) arrays, ``(H, W, 3)`` BGR or ``(H, W)``
  grayscale, as OpenCV delivers them.
* Pixels follow OpenCV: pixel centres at integer coordinates, ``u`` = column,
  ``v`` = row.
* Intensities ("levels") are 8-bit levels.  ``uint16`` frames are scaled by
  ``255 / 65535`` before any threshold is applied, which is the same as
  multiplying every threshold by 257; reported peaks stay in 8-bit levels.

Method of :func:`extract_line`
------------------------------
1. ``D = clip(weights . (on - off), 0)``: the laser-on minus laser-off
   difference, channels combined with ``LineParams.channel_weights``, float32.
2. A small Gaussian blur along the rows (``smooth_sigma``) gives a copy ``S``
   used only to *find* the peak and judge reflections; it is robust to single
   noisy pixels.  With numba, :mod:`scanner.processing.laser_kernels` evaluates
   ``S`` only where it can reach the row's maximum or the reflection bound
   (bit-identical to blurring the whole image, at a fraction of the cost).
3. Per row: ``j = argmax(S)`` (moved to the brightest neighbour in ``D``), then
   only a few columns around ``j`` are read from the unblurred ``D``: contrast
   test, half-maximum crossings (width test), and a reflection test (the row
   maximum of ``S`` outside the main peak).
4. Sub-pixel centre: weighted least-squares parabola through ``log D`` in
   ``j ± max(window, ceil(FWHM))`` (a Gaussian fit; exact, hence unbiased, for
   a Gaussian sampled at pixel centres), with weights ``D**2`` because
   ``var(log D) ~ noise**2 / D**2``, after removing the local pedestal (the
   lower shoulder level just outside the stripe).  Rows whose laser-on pixels
   are saturated use the midpoint of the two half-maximum crossings instead
   (the log of a flat top is no parabola).  A centre outside the fit window or
   outside the half-maximum crossings is a failed fit and the row is dropped.
5. Runs: consecutive rows whose centres join up (``min_run``, ``max_jump``);
   shorter runs are dropped.
6. Optionally (``subsurface``), translucent materials: the centre becomes the
   profile's centroid minus the mean of its exponential tail
   (:func:`scanner.processing.stripe_fit.subsurface_shift`).
7. Centres smoothed along the stripe within each run by a local linear fit
   (``along_sigma`` rows, ``edge_sigma`` where the two fits differ by more than
   ``edge_tolerance``): speckle moves each row's centre independently, the
   surface does not.

No step loops over rows in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.processing import laser_kernels
from scanner.processing.stripe_fit import (
    fit_rows,
    run_ids,
    smooth_along,
    subsurface_shift,
)

__all__ = [
    "LaserLine",
    "LineParams",
    "extract_line",
    "extract_line_baseline",
]

# 65535 / 255: a uint16 level per 8-bit level.
_U16_PER_U8 = 257.0


@dataclass(frozen=True, eq=False)
class LaserLine:
    """Stripe points found in one frame, one per image row at most.

    Attributes
    ----------
    rows : (M,) int64 array
        Image rows ``v`` that have a valid stripe point, increasing.
    cols : (M,) float64 array
        Sub-pixel column ``u`` of the stripe centre in each of those rows,
        pixels (OpenCV convention, pixel centres at integers).
    peak : (M,) float64 array
        Peak contrast of the stripe, 8-bit levels (of the weighted on - off
        difference for :func:`extract_line`, of the segmented channel for
        :func:`extract_line_baseline`).
    width : (M,) float64 array
        Apparent width, pixels: full width at half maximum for
        :func:`extract_line`, number of non-zero segmented pixels for the baseline.
    """

    rows: np.ndarray
    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray

    def __post_init__(self) -> None:
        rows = np.asarray(self.rows, dtype=np.int64)
        if rows.ndim != 1:
            raise ValueError(f"LaserLine.rows must be 1-D, got shape {rows.shape}")
        object.__setattr__(self, "rows", rows)
        for name in ("cols", "peak", "width"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != rows.shape:
                raise ValueError(
                    f"LaserLine.{name} must have shape {rows.shape} like rows, got {arr.shape}"
                )
            object.__setattr__(self, name, arr)

    @property
    def pixels(self) -> np.ndarray:
        """(M, 2) float64 array of stripe points ``(u, v)`` = (column, row), pixels."""
        return np.stack([self.cols, self.rows.astype(np.float64)], axis=1)

    def __len__(self) -> int:
        return int(self.rows.shape[0])


@dataclass(frozen=True)
class LineParams:
    """Tuning of :func:`extract_line`.

    Attributes
    ----------
    min_contrast : float
        Smallest accepted peak of the weighted on - off difference, 8-bit
        levels (uint16 frames are scaled to 8-bit levels first).
    window : int
        Half-width, pixels, of the sub-pixel fit: ``2 * window + 1`` samples
        around the peak pixel (more for wide stripes, see ``adaptive_window``).
        At least 1.
    max_width : float
        Rows whose stripe is wider than this (full width at half maximum,
        pixels) are rejected: diffuse reflections and blooming.
    secondary_ratio : float
        A row is rejected as ambiguous when, at more than the exclusion
        distance from the main peak, the smoothed difference rises above
        ``secondary_ratio`` times the main peak (usually a reflection).  In
        ``(0, 1]``; 1 disables the test.
    channel_weights : tuple of 3 float
        Weights of the B, G, R channel differences (ignored for grayscale
        frames).  The default suits a red laser.  Negative weights are allowed
        (e.g. ``(-0.5, -0.5, 1)`` to suppress white light); at least one must be
        positive.
    smooth_sigma : float
        Sigma, pixels, of the Gaussian blur along rows used to find the peak
        and to judge reflections (not for the fit).  0 disables it.
    min_separation : float
        Least exclusion distance, pixels, for the reflection test; the
        distance actually used is ``max(min_separation, FWHM)`` of the row,
        at most ``ceil(max_width / 2) + 1``.
    saturation_level : float or None
        Raw laser-on level (in the frame's own units) at or above which a pixel
        counts as saturated; ``None`` means the dtype's maximum (255 or 65535).
        Use e.g. 4095 for 12-bit data in uint16 frames.
    adaptive_window : bool
        Grow the fit half-width of a row to ``ceil(FWHM)`` when that exceeds
        ``window`` (capped at ``max_width / 2 + 1``).  With a fixed ±3 window a
        sigma = 3 px stripe is fitted on its top only, which costs ~40 % more
        noise; ``False`` keeps ``window`` exactly.
    fit_floor : float
        Samples below this fraction of the peak are left out of the fit, in
        ``[0, 0.5)``.
    min_run : int
        A stripe is a continuous line: points are kept only in runs of at
        least this many consecutive rows whose centres join up (see
        ``max_jump``).  This removes isolated noise peaks, which in dark,
        gamma-encoded regions reach 5 sigma somewhere in almost every frame.
        1 disables it.
    max_jump : float
        Two consecutive rows join up when their centres are at most
        ``max_jump`` plus their mean width apart, pixels: a stripe slanting
        across the rows (on a face seen edge-on, such as the top of a box)
        is wide in each row by about as much as it moves from row to row.
    along_sigma : float
        Smoothing of the centres along the stripe, rows of a frame
        ``along_reference_rows`` high (scaled with the frame's height, so it
        covers the same share of the view at any resolution): a local linear fit
        with Gaussian weights of this sigma through the centres of the same
        run (:func:`scanner.processing.stripe_fit.smooth_along`).  Laser
        speckle moves each row's centre independently; the surface does not.
        0 keeps one independent centre per row.
    edge_sigma : float
        The narrower fit, rows, used where the ``along_sigma`` fit departs
        from it by more than ``edge_tolerance``: edges and corners, which the
        wide fit would round off; at most ``along_sigma`` takes effect.
    edge_tolerance : float
        Pixels, scaled like ``along_sigma``; a departure
        below it is taken for noise (0.2 px is about 0.05 mm on the simulated
        rig, under the speckle noise of one point).
        Measured (bench/bench_extract.py, per-frame RMS point error): webcam
        matte vase 0.051 mm per row -> 0.041 (1.5 rows alone) -> 0.032 (3 / 1.5
        / 0.2); ideal star, sharp edges: 0.034 -> 0.030 -> 0.030, where 3 rows
        alone gives 0.042.
    along_reference_rows : float or None
        Frame height, rows, that ``along_sigma``, ``edge_sigma`` and
        ``edge_tolerance`` are given for (960: measured at 1280x960); a
        240-row frame's row spans four times the surface, so it gets a quarter
        of the smoothing (a full 3 rows there rounded the base of the vase off
        by 1.6 mm at 320x240).  None: rows of the frame itself.
    subsurface : bool
        Correct the shift of a translucent material: light scattered under
        the surface gives the stripe profile an exponential tail into the
        body, which moves its centre by the tail's mean ``tau``; with this
        on, each centre is the profile's centroid minus ``tau`` estimated
        from the third moment (the median of its run).  Measured on the
        simulator: translucent errors fall 4x (0.44 -> 0.11 mm), but on
        opaque materials the cube root of a small, noisy third moment is a
        false shift of 0.3-0.8 px (matte vase 0.04 -> 0.13 mm), and the
        profile's skewness does not tell the two apart: off by default.
    """

    min_contrast: float = 12.0
    window: int = 3
    max_width: float = 20.0
    secondary_ratio: float = 0.6
    channel_weights: tuple[float, float, float] = (0.0, 0.0, 1.0)
    smooth_sigma: float = 1.0
    min_separation: float = 5.0
    saturation_level: float | None = None
    adaptive_window: bool = True
    fit_floor: float = 0.1
    min_run: int = 3
    max_jump: float = 4.0
    along_sigma: float = 3.0
    edge_sigma: float = 1.5
    edge_tolerance: float = 0.2
    along_reference_rows: float | None = 960.0
    subsurface: bool = False

    def __post_init__(self) -> None:
        def finite(name: str, value: object) -> float:
            try:
                f = float(value)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                raise ValueError(f"LineParams.{name} must be a number, got {value!r}") from None
            if not math.isfinite(f):
                raise ValueError(f"LineParams.{name} must be finite, got {value!r}")
            return f

        if finite("min_contrast", self.min_contrast) < 0:
            raise ValueError(f"LineParams.min_contrast must be >= 0, got {self.min_contrast}")
        if isinstance(self.window, bool) or not isinstance(self.window, int | np.integer):
            raise ValueError(f"LineParams.window must be an int, got {self.window!r}")
        if self.window < 1:
            raise ValueError(f"LineParams.window must be >= 1, got {self.window}")
        if finite("max_width", self.max_width) <= 0:
            raise ValueError(f"LineParams.max_width must be > 0, got {self.max_width}")
        if not 0.0 < finite("secondary_ratio", self.secondary_ratio) <= 1.0:
            raise ValueError(
                f"LineParams.secondary_ratio must be in (0, 1], got {self.secondary_ratio}"
            )
        weights = tuple(self.channel_weights)
        if len(weights) != 3:
            raise ValueError(
                f"LineParams.channel_weights must be 3 numbers (B, G, R), got {weights!r}"
            )
        weights = tuple(finite("channel_weights", w) for w in weights)
        if max(weights) <= 0:
            raise ValueError(f"LineParams.channel_weights needs a positive weight, got {weights!r}")
        object.__setattr__(self, "channel_weights", weights)
        if finite("smooth_sigma", self.smooth_sigma) < 0:
            raise ValueError(f"LineParams.smooth_sigma must be >= 0, got {self.smooth_sigma}")
        if finite("min_separation", self.min_separation) < 0:
            raise ValueError(f"LineParams.min_separation must be >= 0, got {self.min_separation}")
        if not 0.0 <= finite("fit_floor", self.fit_floor) < 0.5:
            raise ValueError(f"LineParams.fit_floor must be in [0, 0.5), got {self.fit_floor}")
        if not isinstance(self.adaptive_window, bool | np.bool_):
            raise ValueError(
                f"LineParams.adaptive_window must be a bool, got {self.adaptive_window!r}"
            )
        if isinstance(self.min_run, bool) or not isinstance(self.min_run, int | np.integer) \
                or self.min_run < 1:
            raise ValueError(f"LineParams.min_run must be an int >= 1, got {self.min_run!r}")
        if finite("max_jump", self.max_jump) <= 0:
            raise ValueError(f"LineParams.max_jump must be > 0, got {self.max_jump}")
        if finite("along_sigma", self.along_sigma) < 0:
            raise ValueError(f"LineParams.along_sigma must be >= 0, got {self.along_sigma}")
        if self.along_reference_rows is not None and not (
                finite("along_reference_rows", self.along_reference_rows) > 0):
            raise ValueError("LineParams.along_reference_rows must be > 0 or None, got "
                             f"{self.along_reference_rows}")
        if finite("edge_sigma", self.edge_sigma) < 0:
            raise ValueError(f"LineParams.edge_sigma must be >= 0, got {self.edge_sigma}")
        if finite("edge_tolerance", self.edge_tolerance) < 0:
            raise ValueError(
                f"LineParams.edge_tolerance must be >= 0, got {self.edge_tolerance}"
            )
        if not isinstance(self.subsurface, bool | np.bool_):
            raise ValueError(f"LineParams.subsurface must be a bool, got {self.subsurface!r}")
        if self.saturation_level is not None and (
            finite("saturation_level", self.saturation_level) <= 0
        ):
            raise ValueError(
                f"LineParams.saturation_level must be > 0 or None, got {self.saturation_level}"
            )


_DEFAULT_PARAMS = LineParams()


def _check_frame(frame: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{name} frame must be uint8 or uint16, got {frame.dtype}")
    if not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
        raise ValueError(f"{name} frame must have shape (H, W) or (H, W, 3), got {frame.shape}")
    if frame.shape[0] < 1 or frame.shape[1] < 1:
        raise ValueError(f"{name} frame is empty: shape {frame.shape}")
    return frame


def _check_roi(
    roi: tuple[int, int, int, int] | None, width: int, height: int
) -> tuple[int, int, int, int]:
    if roi is None:
        return 0, 0, width, height
    try:
        x0, y0, x1, y1 = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise ValueError(f"roi must be (x0, y0, x1, y1) integers, got {roi!r}") from None
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(
            f"roi {(x0, y0, x1, y1)} must satisfy 0 <= x0 < x1 <= {width} and "
            f"0 <= y0 < y1 <= {height} (frame is {width}x{height})"
        )
    return x0, y0, x1, y1


def _empty_line() -> LaserLine:
    z = np.zeros(0)
    return LaserLine(np.zeros(0, np.int64), z, z, z)


def _difference(
    on: np.ndarray, off: np.ndarray | None, weights: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray | None]:
    """Weighted, clipped on - off difference, (h, w) C-contiguous, 8-bit levels.

    uint8 where that is exact (uint8 frames, one channel of weight 1: the saturating
    subtraction is ``clip(on - off, 0)``), float32 otherwise; with the 32-column block
    maxima when the compiled kernel made them on the way (else None).
    """
    scale = 1.0 / _U16_PER_U8 if on.dtype == np.uint16 else 1.0
    if on.ndim == 2:
        channels = [(None, scale)]
    else:
        channels = [(c, w * scale) for c, w in enumerate(weights) if w != 0.0]

    if len(channels) == 1 and channels[0][1] == 1.0 and on.dtype == np.uint8:
        # The default red laser: a quarter of float32's memory traffic and no clip pass.
        # Subtracting all three channels first is cheaper than extracting two.
        c = channels[0][0]
        if off is not None and c is not None and laser_kernels.AVAILABLE:
            return laser_kernels.channel_difference(on, off, c)  # one pass, same values
        d = on if off is None else cv2.subtract(on, off)
        return np.ascontiguousarray(d if c is None else cv2.extractChannel(d, c)), None
    if len(channels) == 1:
        c, w = channels[0]
        a = on if c is None else cv2.extractChannel(on, c)
        if off is None:
            d = a.astype(np.float32)
        else:
            b = off if c is None else cv2.extractChannel(off, c)
            # Signed difference straight into float32: no uint8 wrap-around, one pass.
            d = cv2.subtract(a, b, dtype=cv2.CV_32F)
        if w != 1.0:
            d *= np.float32(w)
    else:
        m = np.array([[weights[0], weights[1], weights[2]]], np.float32) * np.float32(scale)
        src = np.ascontiguousarray(on)
        if off is None:
            src = src.astype(np.float32)
        else:
            src = cv2.subtract(src, np.ascontiguousarray(off), dtype=cv2.CV_32F)
        d = cv2.transform(src, m)
    d = np.ascontiguousarray(d, dtype=np.float32).reshape(on.shape[:2])
    np.maximum(d, 0.0, out=d)
    return d, None


def _blur_kernel(sigma: float) -> np.ndarray:
    """(2r + 1,) float32 Gaussian of ``sigma`` pixels, r = ceil(3 sigma); [1] for sigma 0."""
    if sigma <= 0.0:
        return np.ones(1, np.float32)
    radius = max(1, math.ceil(3.0 * sigma))
    return cv2.getGaussianKernel(2 * radius + 1, sigma, cv2.CV_32F).ravel()


def extract_line(
    on: np.ndarray,
    off: np.ndarray | None = None,
    params: LineParams = _DEFAULT_PARAMS,
    *,
    roi: tuple[int, int, int, int] | None = None,
) -> LaserLine:
    """Find the laser stripe, one sub-pixel point per image row.

    Parameters
    ----------
    on : (H, W, 3) or (H, W) uint8 or uint16 array
        Frame with the laser on, BGR or grayscale.
    off : array like ``on``, optional
        Same view with the laser off; subtracting it removes ambient light and
        texture.  Without it the raw weighted ``on`` image is used.
    params : LineParams
        Thresholds and fit settings; thresholds are in 8-bit levels also for
        uint16 frames (which are scaled by 255/65535, i.e. thresholds x 257).
    roi : (x0, y0, x1, y1) ints, optional
        Search only columns ``x0 <= u < x1`` and rows ``y0 <= v < y1``.
        Returned coordinates are still those of the full frame.

    Returns
    -------
    LaserLine
        Rows with an accepted stripe point.  A row is dropped when its peak is
        below ``min_contrast``, its FWHM exceeds ``max_width`` or cannot be
        measured inside the search area, a second peak makes it ambiguous
        (see ``secondary_ratio``), or the sub-pixel fit fails or puts the centre
        outside the fit window or outside the half-maximum crossings.

    Raises
    ------
    ValueError
        If a frame is not uint8/uint16 of shape (H, W) or (H, W, 3), ``on`` and
        ``off`` differ in shape or dtype, or ``roi`` is outside the frame.
    """
    _check_frame(on, "on")
    if off is not None:
        _check_frame(off, "off")
        if off.shape != on.shape:
            raise ValueError(f"on and off frames differ in shape: {on.shape} vs {off.shape}")
        if off.dtype != on.dtype:
            raise ValueError(f"on and off frames differ in dtype: {on.dtype} vs {off.dtype}")
    if not isinstance(params, LineParams):
        raise ValueError(f"params must be a LineParams, got {type(params).__name__}")
    x0, y0, x1, y1 = _check_roi(roi, on.shape[1], on.shape[0])
    on = on[y0:y1, x0:x1]
    if off is not None:
        off = off[y0:y1, x0:x1]

    weights = params.channel_weights
    d, blocks = _difference(on, off, weights)
    h, w = d.shape
    r = np.arange(h)
    g = _blur_kernel(params.smooth_sigma)
    # The compiled kernels blur only where the blurred row can matter (laser_kernels).
    compiled = laser_kernels.AVAILABLE and d.dtype == np.uint8
    if compiled:
        j, peak_s, bmax = laser_kernels.row_peaks(d, g, math.ceil(params.min_contrast), blocks)
    else:
        s = cv2.sepFilter2D(d, cv2.CV_32F, g[:, None], np.ones((1, 1), np.float32),
                            borderType=cv2.BORDER_REPLICATE)
        j = s.argmax(axis=1)
        peak_s = s[r, j]
    # Centre on the brightest raw pixel beside the smoothed maximum, so the half-maximum
    # search starts from the top of the profile.
    nb = d[r[:, None], np.clip(j[:, None] + np.arange(-1, 2), 0, w - 1)]
    j = np.clip(j + nb.argmax(axis=1) - 1, 0, w - 1)
    # A row whose peak pixel is below the contrast threshold is dropped whatever follows,
    # so the per-row work below is done for the others only: image rows ri, and r
    # indexes them.
    ri = np.flatnonzero(d[r, j] >= params.min_contrast)
    j, peak_s = j[ri], peak_s[ri]
    r = np.arange(len(ri))

    # Columns around the peak pixel; the width search needs up to max_width/2 + 1 per side.
    half_w = max(math.ceil(params.max_width / 2.0) + 1, int(params.window))
    level = params.saturation_level
    if level is None:
        level = float(np.iinfo(on.dtype).max)
    # Width, saturation, pedestal and the sub-pixel fit of each row (stripe_fit.fit_rows).
    fit = laser_kernels.row_fits if compiled else fit_rows
    peak, width, offset, fit_ok = fit(d, on, ri, j, half_w, params.window,
                                      params.adaptive_window, weights, level, params.fit_floor)
    offs = np.arange(-half_w, half_w + 1)

    # Reflection test: blank the main peak's neighbourhood in s (our own scratch
    # copy) and look at what is left of the row.
    excl = np.minimum(
        np.maximum(params.min_separation, np.where(np.isfinite(width), width, 0.0)), half_w
    )
    pre_ok = (peak >= params.min_contrast) & (width <= params.max_width) & fit_ok
    if compiled:
        # Rows already rejected skip the test (bound +inf).
        full = np.full(h, np.inf)
        full[ri] = np.where(pre_ok, params.secondary_ratio * peak_s, np.inf)
        j_full = np.zeros(h, np.int64)
        j_full[ri] = j
        excl_full = np.zeros(h, np.int64)
        excl_full[ri] = np.floor(excl).astype(np.int64)
        secondary = laser_kernels.row_secondary(d, g, bmax, j_full, excl_full, full)[ri]
    else:
        zoffs = np.where(np.abs(offs)[None, :] <= excl[:, None], offs[None, :], 0)
        s[ri[:, None], np.clip(j[:, None] + zoffs, 0, w - 1)] = 0.0
        secondary = s[ri].max(axis=1)

    ok = pre_ok & (secondary <= params.secondary_ratio * peak_s)
    rows = ri[ok] + y0
    cols = j[ok] + offset[ok] + x0
    runs = run_ids(rows, cols, width[ok], params.max_jump)
    keep = np.bincount(runs)[runs] >= params.min_run if runs.size else np.ones(0, bool)
    rows, cols, width_k = rows[keep], cols[keep], width[ok][keep]
    if params.subsurface or params.along_sigma > 0.0:
        # Dropping short runs leaves the others whole, so their numbering still holds.
        runs = runs[keep]
    if params.subsurface and rows.size:
        sel = ri[np.flatnonzero(ok)[keep]]
        # Window on the fitted centre, not the peak pixel: a skewed profile's peak sits
        # on its steep side, and a window there would cut the tail off.
        c0 = np.clip(np.rint(cols - x0).astype(np.int64), 0, w - 1)
        tight = run_ids(rows, cols, np.zeros_like(cols), params.max_jump)
        mu, tau = subsurface_shift(d, sel, c0, width_k, tight, min_half=params.window)
        fixed = np.isfinite(mu)
        cols = np.where(fixed, c0 + mu - tau + x0, cols)
    if params.along_sigma > 0.0:
        # The lengths are rows of a 960-row frame: the same share of the view at any
        # resolution (a row of a 240-row frame spans 4 times the surface, and its
        # centre already averages 4 times the speckle grains).
        ref = params.along_reference_rows
        scale = 1.0 if ref is None else on.shape[0] / ref
        wide = smooth_along(rows, cols, runs, params.along_sigma * scale)
        narrow = smooth_along(rows, cols, runs,
                              min(params.edge_sigma, params.along_sigma) * scale)
        cols = np.where(np.abs(wide - narrow) > params.edge_tolerance * scale, narrow, wide)
    return LaserLine(
        rows=rows,
        cols=cols,
        peak=peak[ok][keep],
        width=width_k,
    )


# What Horus (bq/horus) does by default when scanning, paraphrased from
# src/horus/engine/algorithms/image_capture.py (capture_laser(s): with "remove
# background" on, a laser-off frame is taken and subtracted with cv2.subtract, i.e.
# saturating at 0, from each laser-on frame), src/horus/engine/algorithms/
# laser_segmentation.py (compute_2d_points: red channel, threshold-to-zero, box blur,
# threshold again, a window around each row's maximum, centre of mass per row with
# column weights 0..W-1, then the "SGF" refinement) and the scan defaults in
# src/horus/util/profile.py (remove background on, threshold 50, blur 2 = 5x5 box,
# window 8, refinement SGF).  Horus applies no undistortion by default either.
_HORUS_SGF_SIGMA = 2.0  # rows; fixed in Horus' segmented Gaussian filter


def _horus_sgf(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Horus' "segmented Gaussian filter" of stripe columns along the rows.

    Parameters
    ----------
    rows : (M,) int64 array
        Rows with a stripe point, increasing.
    cols : (M,) float64 array
        Their stripe columns, pixels.

    Returns
    -------
    (M,) float64 array
        ``cols`` smoothed with a Gaussian of sigma 2 rows (scipy's default
        reflecting border, truncated at 4 sigma) separately within each run of
        consecutive rows, pixels.
    """
    if cols.size < 2:
        return cols
    # Horus splits at rows without a point (zero row sum), so a gap in the stripe is
    # never smoothed across.
    from scipy.ndimage import gaussian_filter1d  # here: scipy.ndimage costs every command's start

    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    out = np.empty_like(cols)
    for a, b in zip(np.r_[0, breaks], np.r_[breaks, cols.size], strict=True):
        out[a:b] = gaussian_filter1d(cols[a:b], _HORUS_SGF_SIGMA)
    return out


def extract_line_baseline(
    on: np.ndarray,
    off: np.ndarray | None = None,
    *,
    threshold: float = 50.0,
    blur: int = 2,
    window: int | None = 8,
    refinement: str = "sgf",
    channel: int = 2,
) -> LaserLine:
    """Horus' laser line extraction with its scanning defaults, for the benchmarks.

    Steps, as Horus runs them: with ``off``, the saturating difference
    ``on - off`` (Horus' "remove background"); the laser channel; pixels at or
    below ``threshold`` set to 0; a ``(2 * blur + 1)`` square box blur and the
    threshold again; in each row everything farther than ``window`` columns
    from the row's maximum set to 0; the intensity-weighted centre of mass of
    each row; then (``refinement="sgf"``) the columns smoothed along the rows
    with a Gaussian of sigma 2 rows within each run of consecutive rows; the
    columns clipped to the image.  Arithmetic stays in the frame's integer type
    as in Horus (the blur rounds).  The results equal Horus' own steps; the
    code is vectorised (Horus loops over rows in Python for the window), so
    its speed is that of the method, not of Horus' program.

    Parameters
    ----------
    on : (H, W, 3) or (H, W) uint8 or uint16 array
        Frame with the laser on.
    off : array like ``on``, optional
        The same view with the laser off.  Without it the raw laser-on frame is
        segmented (Horus with "remove background" off).
    threshold : float
        Threshold-to-zero level, 8-bit levels (x 257 for uint16).  Horus' default 50.
    blur : int
        Box blur half-size, pixels: kernel ``2 * blur + 1``; 0 = none.  Horus' default 2.
    window : int or None
        Half-width, pixels, of the window kept around each row's maximum; None =
        no window.  Horus' default 8.
    refinement : {"sgf", "none"}
        Horus' segmented Gaussian filter along the rows (its scanning default),
        or the plain centre of mass per row.
    channel : int
        Channel of a 3-channel frame (2 = red in BGR; Horus takes R of its RGB
        frames); ignored for grayscale.

    Returns
    -------
    LaserLine
        Rows whose segmented image is not all 0; ``cols`` in pixels; ``peak`` the
        row's maximum of the segmented image (8-bit levels); ``width`` its count
        of non-zero pixels.

    Raises
    ------
    ValueError
        If a frame has the wrong shape or dtype, ``on`` and ``off`` differ, or a
        setting is out of range.
    """
    _check_frame(on, "on")
    if off is not None:
        _check_frame(off, "off")
        if off.shape != on.shape or off.dtype != on.dtype:
            raise ValueError(
                f"on and off frames differ: {on.shape} {on.dtype} vs {off.shape} {off.dtype}"
            )
    if on.ndim == 3 and channel not in (0, 1, 2):
        raise ValueError(f"channel must be 0, 1 or 2, got {channel!r}")
    if not (isinstance(threshold, int | float) and math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"threshold must be a finite number >= 0, got {threshold!r}")
    if isinstance(blur, bool) or not isinstance(blur, int | np.integer) or blur < 0:
        raise ValueError(f"blur must be an int >= 0, got {blur!r}")
    if window is not None and (
        isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 0
    ):
        raise ValueError(f"window must be an int >= 0 or None, got {window!r}")
    if refinement not in ("sgf", "none"):
        raise ValueError(f"refinement must be 'sgf' or 'none', got {refinement!r}")

    # Horus subtracts the whole colour frame; the saturating subtraction works per
    # channel, so taking the channel first gives the same image with a third of the work.
    img = on if on.ndim == 2 else cv2.extractChannel(on, channel)
    if off is not None:
        img = cv2.subtract(img, off if off.ndim == 2 else cv2.extractChannel(off, channel))
    scale = _U16_PER_U8 if on.dtype == np.uint16 else 1.0
    level = float(threshold) * scale
    img = cv2.threshold(img, level, 0, cv2.THRESH_TOZERO)[1]
    if blur > 0:
        img = cv2.blur(img, (2 * blur + 1, 2 * blur + 1))
        img = cv2.threshold(img, level, 0, cv2.THRESH_TOZERO)[1]
    h, w = img.shape
    if window is None:
        cols_of = np.broadcast_to(np.arange(w), (h, w))
        vals = img.astype(np.float64)
    else:
        # Only the window around each row's maximum is read, so nothing outside it needs
        # zeroing.  Horus builds the window in a Python loop over rows and, for a maximum
        # closer than `window` to the left edge, its negative slice start empties the
        # row; here the window is clipped at the edges instead (no effect away from them).
        cols_of = img.argmax(axis=1)[:, None] + np.arange(-window, window + 1)
        inside = (cols_of >= 0) & (cols_of < w)
        cols_of = np.clip(cols_of, 0, w - 1)
        vals = np.where(inside, img[np.arange(h)[:, None], cols_of], 0).astype(np.float64)
    mass = vals.sum(axis=1)
    rows = np.flatnonzero(mass > 0)
    vals = vals[rows]
    cols = (vals * cols_of[rows]).sum(axis=1) / mass[rows]
    if refinement == "sgf":
        cols = _horus_sgf(rows, cols)
    cols = np.clip(cols, 0.0, w - 1.0)
    return LaserLine(
        rows=rows,
        cols=cols,
        peak=vals.max(axis=1) / scale,
        width=np.count_nonzero(vals, axis=1),
    )
