"""Refinements of a laser stripe along its length, used by ``laser.extract_line``.

A stripe's per-row centres are noisy mostly through laser speckle, whose grains
are independent from one row to the next to a good degree; the surface under
the stripe is smooth over a few rows.  :func:`smooth_along` fits a local line
through the centres of neighbouring rows of the same run (a locally weighted
linear regression), which averages the speckle out but, unlike a plain moving
average, leaves a straight slanted stripe, also at the ends of a run,
unbiased.

:func:`subsurface_shift` estimates how far subsurface scattering (a translucent
material) pushes the light centroid into the body: the profile across the
stripe is then the beam's Gaussian convolved with an exponential tail, whose
mean ``tau`` is ``cbrt(m3 / 2)`` (``m3`` the third central moment).

Both work on arrays of accepted stripe points, never loop over image rows.
:func:`log_parabola_offset` is the sub-pixel Gaussian fit across the stripe
(moved here from ``laser.py``, which is near its size limit).
"""

from __future__ import annotations

import math

import numpy as np

from scanner.processing import laser_kernels

__all__ = ["fit_rows", "log_parabola_offset", "run_ids", "shoulder_pedestal", "smooth_along",
           "subsurface_shift"]


def run_ids(rows: np.ndarray, cols: np.ndarray, width: np.ndarray, max_jump: float) -> np.ndarray:
    """Run index of each stripe point: consecutive rows whose centres join up.

    Parameters
    ----------
    rows : (M,) int array
        Image rows, increasing.
    cols : (M,) float array
        Stripe centres, pixels.
    width : (M,) float array
        Stripe widths (FWHM), pixels.
    max_jump : float
        Two consecutive rows join when their centres are at most ``max_jump``
        plus their mean width apart, pixels (as :class:`LineParams` says).

    Returns
    -------
    (M,) int64 array
        0, 1, ... numbering the runs in row order.
    """
    if rows.size == 0:
        return np.zeros(0, np.int64)
    reach = max_jump + 0.5 * (width[1:] + width[:-1])
    linked = (np.diff(rows) == 1) & (np.abs(np.diff(cols)) <= reach)
    return np.concatenate([[0], np.cumsum(~linked)]).astype(np.int64)


def smooth_along(rows: np.ndarray, cols: np.ndarray, runs: np.ndarray,
                 sigma: float) -> np.ndarray:
    """Stripe centres smoothed along the stripe by a local linear fit within each run.

    Parameters
    ----------
    rows : (M,) int array
        Image rows, increasing.
    cols : (M,) float array
        Stripe centres, pixels.
    runs : (M,) int array
        Run index of each point (:func:`run_ids`); runs are never mixed.
    sigma : float
        Gaussian weight of the neighbours, rows (truncated at 3 sigma); 0
        returns ``cols`` unchanged.

    Returns
    -------
    (M,) float64 array
        Centres, pixels: the value at each row of the weighted least-squares
        line through the run's centres within ``3 sigma`` rows.
    """
    cols = np.asarray(cols, np.float64)
    if sigma <= 0.0 or cols.size < 2:
        return cols.copy()
    radius = max(1, math.ceil(3.0 * sigma))
    if laser_kernels.AVAILABLE:
        t = np.arange(-radius, radius + 1, dtype=np.float64)
        return laser_kernels.smooth_along(np.asarray(rows, np.int64), cols,
                                          np.asarray(runs, np.int64),
                                          np.exp(-0.5 * (t / sigma) ** 2), cols.mean())
    from scipy.ndimage import correlate1d  # here: scipy.ndimage costs every command's start

    # Lay the points out on one axis, runs separated by empty slots, so one
    # correlation serves every run without mixing them.
    pos = rows - rows[0] + runs * (2 * radius + 1)
    n = int(pos[-1]) + 1
    m = np.zeros(n)
    y = np.zeros(n)
    m[pos] = 1.0
    y[pos] = cols - cols.mean()  # centred: keeps the sums well conditioned
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    # S_k = sum m g t^k, T_k = sum m y g t^k, t = neighbour row - this row.
    s0 = correlate1d(m, g, mode="constant")[pos]
    s1 = correlate1d(m, g * t, mode="constant")[pos]
    s2 = correlate1d(m, g * t * t, mode="constant")[pos]
    t0 = correlate1d(y, g, mode="constant")[pos]
    t1 = correlate1d(y, g * t, mode="constant")[pos]
    det = s0 * s2 - s1 * s1
    # A run of one or two points has no usable line (det ~ 0): keep the weighted mean.
    ok = det > 1e-9 * s0 * s0
    with np.errstate(divide="ignore", invalid="ignore"):
        line = np.where(ok, (s2 * t0 - s1 * t1) / np.where(ok, det, 1.0), t0 / s0)
    return line + cols.mean()


def subsurface_shift(d: np.ndarray, rows: np.ndarray, peak_cols: np.ndarray,
                     width: np.ndarray, runs: np.ndarray, *, min_half: int = 3,
                     max_half: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Centroid of the stripe profile and the shift that subsurface scattering gives it.

    Parameters
    ----------
    d : (h, w) float array
        The on - off difference, levels.
    rows : (M,) int array
        Rows of ``d`` with a stripe point.
    peak_cols : (M,) int array
        Column of each row's peak pixel.
    width : (M,) float array
        FWHM of each row, pixels: the centroid window is ``1.5 * width`` either
        side (the tail must be inside it), clipped to ``[min_half, max_half]``.
    runs : (M,) int array
        Run index of each row (:func:`run_ids`): the shift is a property of
        the material and the geometry, so one value (the median) per run.
    min_half, max_half : int
        Bounds of the centroid window's half-width, pixels.

    Returns
    -------
    centroid : (M,) float64 array
        Intensity-weighted mean column offset from ``peak_cols``, pixels
        (NaN without signal), over the window, after removing the lower of
        the two levels just outside it.
    tau : (M,) float64 array
        Mean of the exponential tail, ``cbrt(m3 / 2)``, pixels, signed (positive:
        the tail runs toward larger columns); the median of its run.
    """
    w = d.shape[1]
    offs = np.arange(-max_half - 2, max_half + 3)
    half = np.clip(np.ceil(1.5 * np.nan_to_num(width)), min_half, max_half)
    cols = peak_cols[:, None] + offs
    inside = (cols >= 0) & (cols < w)
    v = np.where(inside, d[rows[:, None], np.clip(cols, 0, w - 1)], 0.0).astype(np.float64)
    a = np.abs(offs)[None, :]
    # Pedestal: the lower of the two 2-pixel shoulders just outside the window.
    shoulder = (a > half[:, None]) & (a <= half[:, None] + 2) & inside
    left, right = shoulder & (offs < 0), shoulder & (offs > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ped_l = np.where(left, v, 0.0).sum(axis=1) / left.sum(axis=1)
        ped_r = np.where(right, v, 0.0).sum(axis=1) / right.sum(axis=1)
    pedestal = np.nan_to_num(np.fmin(ped_l, ped_r))
    v = np.where((a <= half[:, None]) & inside, np.maximum(v - pedestal[:, None], 0.0), 0.0)
    m0 = v.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = (v @ offs.astype(np.float64)) / m0
        x = offs[None, :] - mu[:, None]
        m3 = (v * x**3).sum(axis=1) / m0
    tau = np.cbrt(np.nan_to_num(m3) / 2.0)
    if tau.size:
        # Median per run: sort by (run, tau) and take each run's middle element.
        order = np.lexsort((tau, runs))
        count = np.bincount(runs)
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        tau = tau[order][start + count // 2][runs]
    return mu, tau


def shoulder_pedestal(d: np.ndarray, rows: np.ndarray, peak_cols: np.ndarray,
                      width: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """Each stripe's pedestal: the lower of its two shoulder levels.

    The shoulders are the two pixels just outside each half-maximum crossing
    (where a Gaussian is below 1 % of its peak); the lower one, so that something
    bright on one side cannot eat into the stripe; at most half the peak.

    Parameters
    ----------
    d : (H, W) float array
        The stripe signal.
    rows, peak_cols : (N,) int arrays
        Each stripe's row and peak column, pixels.
    width : (N,) float array
        Half-maximum width, pixels (inf or NaN where unknown: shoulders at 1-2 px).
    peak : (N,) float array
        Peak level.

    Returns
    -------
    (N,) float array
        The pedestal, ``d``'s units (0 where no shoulder is inside the image).
    """
    w = d.shape[1]
    sh = np.ceil(np.nan_to_num(width, posinf=0.0, neginf=0.0)).astype(np.int64) + 1
    sh_cols = peak_cols[:, None] + np.stack([-sh - 1, -sh, sh, sh + 1], axis=1)
    sh_in = (sh_cols >= 0) & (sh_cols < w)
    sh_val = np.where(sh_in, d[rows[:, None], np.clip(sh_cols, 0, w - 1)], 0.0)
    n_l, n_r = sh_in[:, :2].sum(axis=1), sh_in[:, 2:].sum(axis=1)
    ped_l = np.where(n_l > 0, sh_val[:, :2].sum(axis=1) / np.maximum(n_l, 1), np.inf)
    ped_r = np.where(n_r > 0, sh_val[:, 2:].sum(axis=1) / np.maximum(n_r, 1), np.inf)
    ped = np.minimum(np.minimum(ped_l, ped_r), 0.5 * peak)
    return np.where(np.isfinite(ped), ped, 0.0)


def log_parabola_offset(v: np.ndarray, usable: np.ndarray, half: int) -> np.ndarray:
    """Sub-pixel offset of a Gaussian peak from weighted LSQ on log-intensities.

    Parameters
    ----------
    v : (n, 2 * half + 1) float64 array
        Difference samples (levels) at offsets ``-half .. half`` from the peak pixel.
    usable : (n, 2 * half + 1) bool array
        Samples allowed in the fit (positive, inside the image, not saturated).
    half : int
        Half-width of the sample rows (which samples are fitted is ``usable``).

    Returns
    -------
    (n,) float64 array
        Offset ``-b / 2c`` of the parabola's vertex, pixels; NaN where the fit is
        singular, not concave or has fewer than 3 samples.
    """
    x = np.arange(-half, half + 1, dtype=np.float64)
    safe = np.where(usable, v, 1.0)
    y = np.log(safe)
    # var(log v) ~ sigma_noise**2 / v**2, so weight by v**2: dim tail samples, whose
    # logarithm noise and background residue dominate, barely count.
    wt = np.where(usable, safe * safe, 0.0)
    xp = np.stack([np.ones_like(x), x, x * x, x**3, x**4])  # (5, k)
    s = wt @ xp.T  # (n, 5): sum w x^k
    t = (wt * y) @ xp[:3].T  # (n, 3): sum w y x^k
    s0, s1, s2, s3, s4 = s.T
    t0, t1, t2 = t.T
    # Cramer's rule on the 3x3 normal equations [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]].
    det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s2 * s3) + s2 * (s1 * s3 - s2 * s2)
    det_b = s0 * (t1 * s4 - s3 * t2) - t0 * (s1 * s4 - s2 * s3) + s2 * (s1 * t2 - t1 * s2)
    det_c = s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * (s1 * s3 - s2 * s2)
    n_ok = usable.sum(axis=1)
    scale = s0 * s2 * s4
    with np.errstate(divide="ignore", invalid="ignore"):
        good = (n_ok >= 3) & (np.abs(det) > 1e-12 * np.abs(scale)) & (det_c * det < 0)
        offset = np.where(good, -det_b / (2.0 * np.where(good, det_c, 1.0)), np.nan)
    return offset


def fit_rows(d: np.ndarray, on: np.ndarray, ri: np.ndarray, j: np.ndarray, half_w: int,
             window: int, adaptive: bool, weights: tuple[float, float, float], level: float,
             fit_floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Across-stripe measurements and sub-pixel fit of the rows of ``extract_line``.

    Parameters
    ----------
    d : (H, W) array
        The stripe signal (weighted on - off difference), 8-bit levels.
    on : (H, W) or (H, W, 3) array
        The laser-on frame (for its saturated pixels).
    ri, j : (N,) int arrays
        The rows to fit and their peak columns, pixels.
    half_w : int
        Half-width of the samples read around the peak (the width search), pixels.
    window : int
        Least half-width of the fit, pixels.
    adaptive : bool
        Grow the fit's half-width to the stripe's FWHM.
    weights : (3,) floats
        Channel weights; a positively weighted channel at ``level`` is saturated.
    level : float
        Saturation level of ``on``.
    fit_floor : float
        Samples below this share of the peak (above the pedestal) are not fitted.

    Returns
    -------
    peak : (N,) float64
        ``d`` at the peak column.
    width : (N,) float64
        Full width at half maximum, pixels (inf where not measurable).
    offset : (N,) float64
        Sub-pixel centre minus ``j``, pixels; the midpoint of the half-maximum
        crossings where the peak is saturated.
    fit_ok : (N,) bool
        The fit is finite, inside the fit window and between the crossings.
    """
    w = d.shape[1]
    r = np.arange(len(ri))
    offs = np.arange(-half_w, half_w + 1)
    cols = j[:, None] + offs
    inside = (cols >= 0) & (cols < w)
    cols_c = np.clip(cols, 0, w - 1)
    # NaN outside the frame: never "below half maximum", so a stripe cut by the edge
    # has no measurable width and is dropped rather than mis-measured.
    win = np.where(inside, d[ri[:, None], cols_c], np.float32(np.nan)).astype(np.float64)

    k = half_w  # index of the peak pixel in win
    peak = win[:, k]
    half = 0.5 * peak

    # Half-maximum crossings, linearly interpolated, as offsets from j.
    below = win < half[:, None]
    right = below[:, k + 1 :]
    m_r = right.argmax(axis=1)
    found_r = right[r, m_r]
    va, vb = win[r, k + m_r], win[r, np.minimum(k + m_r + 1, 2 * k)]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_right = m_r + (va - half) / (va - vb)
    left = below[:, k - 1 :: -1]
    m_l = left.argmax(axis=1)
    found_l = left[r, m_l]
    va, vb = win[r, k - m_l], win[r, np.maximum(k - m_l - 1, 0)]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_left = -m_l - (va - half) / (va - vb)
    found = found_r & found_l
    x_left = np.where(found, x_left, np.nan)
    x_right = np.where(found, x_right, np.nan)
    width = np.where(found, x_right - x_left, np.inf)

    # Fit half-width per row: at least `window`, grown to ±FWHM for wide stripes so
    # the fit sees the flanks (near the Cramer-Rao bound for sigma up to ~3 px).
    if adaptive:
        grow = np.ceil(np.nan_to_num(width, posinf=0.0, neginf=0.0))
        half_fit = np.clip(grow, window, half_w).astype(np.int64)
    else:
        half_fit = np.full(len(ri), window, np.int64)
    in_fit = np.abs(offs)[None, :] <= half_fit[:, None]

    # Saturated laser-on pixels are excluded from the log fit; a saturated peak uses
    # the midpoint of the half-maximum crossings (centre of the plateau) instead.
    sat = _saturated(on, ri[:, None], cols_c, weights, level) & inside
    sat_peak = sat[:, k - 1 : k + 2].any(axis=1)

    # The floor drops dim flank samples: their log is mostly noise and background
    # residue, and at the far ends of the window they have large leverage.  The
    # peak's direct neighbours always count, so a very narrow stripe still gets
    # a 3-point Gaussian fit (a lone hot pixel, with dark neighbours, gets none).
    # Local pedestal: a constant left under the stripe (ambient change between the
    # frames, no off frame, background residue) bends log D and biases the fit when
    # the window is off-centre (~0.05 px for a pedestal of 10 % of the peak).  Take
    # the lower of the two shoulder levels just outside the half-maximum crossings,
    # where a Gaussian is below 1 % of its peak; the lower one, so that something
    # bright on one side cannot eat into the stripe.
    pedestal = shoulder_pedestal(d, ri, j, width, peak)
    lifted = np.nan_to_num(win) - pedestal[:, None]

    bright = (lifted > fit_floor * peak[:, None]) | (np.abs(offs) <= 1)[None, :]
    usable = in_fit & inside & ~sat & bright & (lifted > 0.0)
    offset = log_parabola_offset(lifted, usable, half_w)
    mid = 0.5 * (x_left + x_right)
    offset = np.where(sat_peak, mid, offset)
    # Sanity clamp: a symmetric stripe's centre lies between its half-maximum
    # crossings and inside the fit window; anything else is a failed fit.
    with np.errstate(invalid="ignore"):
        fit_ok = (
            np.isfinite(offset)
            & (np.abs(offset) <= half_fit)
            & (offset >= x_left)
            & (offset <= x_right)
        )
    return peak, width, offset, fit_ok


def _saturated(
    on: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    weights: tuple[float, float, float],
    level: float,
) -> np.ndarray:
    """True where a positively weighted channel of ``on`` at (r, c) is at ``level``."""
    if on.ndim == 2:
        return on[r, c] >= level
    sat = np.zeros(np.broadcast_shapes(r.shape, c.shape), bool)
    for ch, w in enumerate(weights):
        if w > 0.0:
            sat |= on[r, c, ch] >= level
    return sat


