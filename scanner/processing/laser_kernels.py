"""Compiled row kernels of :func:`scanner.processing.laser.extract_line` (numba).

``extract_line`` needs three things of the difference image blurred along the
rows, ``S``: each row's argmax, the maximum itself, and the largest value left
outside an exclusion zone around the peak (the reflection test).  Blurring the
whole image costs more than all the rest of the extraction, yet ``S`` matters
only near bright pixels.  Since the kernel ``g`` is non-negative,
``S(c) <= sum(g) * max(D[c - r .. c + r])``: columns with no pixel of ``D``
within ``r`` above ``bound / sum(g)`` cannot reach ``bound``, so the kernels
evaluate ``S`` only at the others (a few dozen per row).

``S`` is evaluated exactly as OpenCV's ``sepFilter2D`` computes it for a
``uint8`` image (a chain of fused multiply-adds over the taps, left to
right, replicated border), emulated in float64, where each step is exact
for uint8 data, and rounded once to float32 per tap: the results are
bit-identical to blurring the whole image.

Without numba, :data:`AVAILABLE` is False and ``extract_line`` blurs the
whole image with OpenCV.
"""

from __future__ import annotations

import math

import numpy as np

from scanner.processing.jit import njit

__all__ = ["AVAILABLE", "channel_difference", "row_fits", "row_peaks", "row_secondary",
           "smooth_along"]

#: Whether the compiled kernels can be used.
AVAILABLE = njit is not None

# Columns per block whose maximum is kept, so that a row scan skips dark blocks.
_BLOCK = 32
# Relative slack on the bound, far above float32 rounding of a 2r + 1 tap sum (~1e-6).
_SLACK = 1.0 + 1e-5


def _blur_at(row: np.ndarray, c: int, g: np.ndarray, r: int, w: int) -> np.float32:
    # OpenCV's FMA chain: acc = fl32(acc + g[t] * x); exact in float64 for uint8 x.
    acc = np.float32(0.0)
    for t in range(2 * r + 1):
        cc = min(max(c + t - r, 0), w - 1)
        acc = np.float32(np.float64(acc) + np.float64(g[t]) * np.float64(row[cc]))
    return acc


def _block_max(row: np.ndarray, c0: int, c1: int) -> int:
    m = 0
    for c in range(c0, c1):  # an integer max: vectorised by the compiler
        m = max(m, int(row[c]))
    return m


def _best_outside(row: np.ndarray, bmax: np.ndarray, thr: int, lo: int, hi: int,
                  g: np.ndarray, r: int, w: int) -> tuple[np.float32, int]:
    # Largest blurred value (first of equal ones) over the columns within r of a pixel
    # >= thr, except those in [lo, hi]; only blocks whose maximum reaches thr are read.
    best = np.float32(-1.0)
    bj = 0
    last = -1
    for b in range(bmax.shape[0]):
        if bmax[b] < thr:
            continue
        for c in range(b * _BLOCK, min((b + 1) * _BLOCK, w)):
            if row[c] >= thr:
                for cc in range(max(c - r, last + 1), min(c + r, w - 1) + 1):
                    last = cc
                    if lo <= cc <= hi:
                        continue
                    v = _blur_at(row, cc, g, r, w)
                    if v > best:  # strict: the first of equal maxima, as argmax
                        best = v
                        bj = cc
    return best, bj


def _gsum(g: np.ndarray) -> float:
    total = 0.0
    for t in range(g.shape[0]):
        total += np.float64(g[t])
    return total * _SLACK


def _row_peaks(d: np.ndarray, g: np.ndarray, floor: int, bmax: np.ndarray, filled: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h, w = d.shape
    r = (g.shape[0] - 1) // 2
    gsum = _gsum(g)
    nb = (w + _BLOCK - 1) // _BLOCK
    j = np.zeros(h, np.int64)
    peak = np.zeros(h, np.float32)
    for i in range(h):
        row = d[i]
        m = 0
        for b in range(nb):
            if not filled:
                bmax[i, b] = _block_max(row, b * _BLOCK, min((b + 1) * _BLOCK, w))
            m = max(m, bmax[i, b])
        if m < floor:
            continue  # no pixel reaches the contrast threshold: the row is dropped anyway
        cm = 0
        for b in range(nb):
            if bmax[i, b] == m:
                cm = b * _BLOCK
                while row[cm] != m:
                    cm += 1
                break
        # S at the brightest pixel is a lower bound on the row's maximum of S.
        thr = math.ceil(np.float64(_blur_at(row, cm, g, r, w)) / gsum)
        best, bj = _best_outside(row, bmax[i], max(thr, 0), 0, -1, g, r, w)
        j[i] = bj
        peak[i] = best
    return j, peak, bmax


def _row_secondary(d: np.ndarray, g: np.ndarray, bmax: np.ndarray, j: np.ndarray,
                   excl: np.ndarray, bound: np.ndarray) -> np.ndarray:
    h, w = d.shape
    r = (g.shape[0] - 1) // 2
    gsum = _gsum(g)
    out = np.zeros(h, np.float32)
    for i in range(h):
        if not bound[i] <= 255.0 * gsum:
            continue  # out of reach (or a row already rejected: +inf)
        thr = math.ceil(bound[i] / gsum)
        best, _ = _best_outside(d[i], bmax[i], max(thr, 0), j[i] - excl[i], j[i] + excl[i],
                                g, r, w)
        out[i] = max(best, np.float32(0.0))  # the blanked zone counts as 0
    return out


def _channel_difference(on: np.ndarray, off: np.ndarray, c: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    h, w = on.shape[0], on.shape[1]
    nb = (w + _BLOCK - 1) // _BLOCK
    out = np.empty((h, w), np.uint8)
    bmax = np.zeros((h, nb), np.int64)
    for i in range(h):
        ro = out[i]
        for k in range(w):
            a = on[i, k, c]
            b = off[i, k, c]
            ro[k] = a - b if a > b else 0  # cv2.subtract's saturation at 0
        for bb in range(nb):  # the row is in cache: its block maxima cost little now
            m = np.uint8(0)
            for k in range(bb * _BLOCK, min((bb + 1) * _BLOCK, w)):
                m = max(m, ro[k])
            bmax[i, bb] = m
    return out, bmax


def _smooth_along(rows: np.ndarray, cols: np.ndarray, runs: np.ndarray, g: np.ndarray,
                  mean: float) -> np.ndarray:
    n = rows.shape[0]
    r = (g.shape[0] - 1) // 2
    out = np.empty(n)
    for i in range(n):
        s0 = s1 = s2 = t0 = t1 = 0.0
        lo = i
        while lo > 0 and runs[lo - 1] == runs[i] and rows[i] - rows[lo - 1] <= r:
            lo -= 1
        k = lo
        while k < n and runs[k] == runs[i] and rows[k] - rows[i] <= r:
            t = rows[k] - rows[i]
            wt = g[t + r]
            y = cols[k] - mean
            s0 += wt
            s1 += wt * t
            s2 += wt * t * t
            t0 += wt * y
            t1 += wt * y * t
            k += 1
        det = s0 * s2 - s1 * s1
        if det > 1e-9 * s0 * s0:
            out[i] = (s2 * t0 - s1 * t1) / det + mean
        else:
            out[i] = t0 / s0 + mean
    return out



def _row_fits(d, on, ri, j, half_w, window, adaptive, sat_ch, level, fit_floor):
    # stripe_fit.fit_rows row by row, in float64 as there; only the sums of the
    # log-parabola fit are added in another order than numpy's matrix products.
    n, w = ri.shape[0], d.shape[1]
    k = half_w
    size = 2 * k + 1
    nan, inf = np.nan, np.inf
    peak_o, width_o = np.empty(n), np.empty(n)
    offset_o, ok_o = np.empty(n), np.zeros(n, np.bool_)
    win = np.empty(size)
    for m in range(n):
        row, jj = ri[m], j[m]
        for t in range(size):
            c = jj - k + t
            win[t] = np.float64(d[row, c]) if 0 <= c < w else nan
        peak = win[k]
        half = 0.5 * peak
        # Half-maximum crossings (NaN is never below half), as offsets from jj.
        m_r = 0
        while m_r < k and not win[k + 1 + m_r] < half:
            m_r += 1
        found_r = m_r < k
        if not found_r:
            m_r = 0
        m_l = 0
        while m_l < k and not win[k - 1 - m_l] < half:
            m_l += 1
        found_l = m_l < k
        if not found_l:
            m_l = 0
        x_left = x_right = nan
        width = inf
        if found_r and found_l:
            va, vb = win[k + m_r], win[min(k + m_r + 1, 2 * k)]
            x_right = m_r + (va - half) / (va - vb)
            va, vb = win[k - m_l], win[max(k - m_l - 1, 0)]
            x_left = -m_l - (va - half) / (va - vb)
            width = x_right - x_left
        finite = width if math.isfinite(width) else 0.0
        half_fit = min(max(math.ceil(finite), window), half_w) if adaptive else window
        # Pedestal: the lower shoulder, 1-2 px outside the crossings (shoulder_pedestal).
        sh = math.ceil(finite) + 1
        ped = inf
        for side in (-1, 1):
            total, count = 0.0, 0
            for dist in (sh, sh + 1):
                c = jj + side * dist
                if 0 <= c < w:
                    total += np.float64(d[row, c])
                    count += 1
            if count > 0:
                ped = min(ped, total / count)
        ped = min(ped, 0.5 * peak)
        if not math.isfinite(ped):
            ped = 0.0
        # The log-parabola fit over the usable samples (log_parabola_offset).
        s0 = s1 = s2 = s3 = s4 = t0 = t1 = t2 = 0.0
        n_ok = 0
        sat_peak = False
        for t in range(size):
            c = jj - k + t
            inside = 0 <= c < w
            sat = False
            if inside:
                for ch in range(sat_ch.shape[0]):
                    if sat_ch[ch] and on[row, c, ch] >= level:
                        sat = True
            if sat and k - 1 <= t <= k + 1:
                sat_peak = True
            lifted = (win[t] if inside else 0.0) - ped
            x = np.float64(t - k)
            bright = lifted > fit_floor * peak or abs(t - k) <= 1
            if abs(t - k) <= half_fit and inside and not sat and bright and lifted > 0.0:
                wt = lifted * lifted
                y = math.log(lifted)
                s0 += wt
                s1 += wt * x
                s2 += wt * (x * x)
                s3 += wt * (x * x * x)
                s4 += wt * (x * x * x * x)
                t0 += wt * y
                t1 += (wt * y) * x
                t2 += (wt * y) * (x * x)
                n_ok += 1
        det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s2 * s3) + s2 * (s1 * s3 - s2 * s2)
        det_b = s0 * (t1 * s4 - s3 * t2) - t0 * (s1 * s4 - s2 * s3) + s2 * (s1 * t2 - t1 * s2)
        det_c = s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * (s1 * s3 - s2 * s2)
        good = n_ok >= 3 and abs(det) > 1e-12 * abs(s0 * s2 * s4) and det_c * det < 0
        offset = -det_b / (2.0 * det_c) if good else nan
        if sat_peak:
            offset = 0.5 * (x_left + x_right)
        peak_o[m], width_o[m], offset_o[m] = peak, width, offset
        ok_o[m] = (math.isfinite(offset) and abs(offset) <= half_fit
                   and offset >= x_left and offset <= x_right)
    return peak_o, width_o, offset_o, ok_o

if njit is not None:
    _row_fits = njit(cache=True, nogil=True, error_model="numpy")(_row_fits)
    _smooth_along = njit(cache=True, nogil=True)(_smooth_along)
    _channel_difference = njit(cache=True, nogil=True)(_channel_difference)
    _blur_at = njit(cache=True, nogil=True, inline="always")(_blur_at)
    _block_max = njit(cache=True, nogil=True, inline="always")(_block_max)
    _best_outside = njit(cache=True, nogil=True)(_best_outside)
    _gsum = njit(cache=True, nogil=True)(_gsum)
    _row_peaks = njit(cache=True, nogil=True)(_row_peaks)
    _row_secondary = njit(cache=True, nogil=True)(_row_secondary)


def channel_difference(on: np.ndarray, off: np.ndarray, channel: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """``clip(on[..., channel] - off[..., channel], 0)`` of two uint8 BGR frames in one pass,
    with the block maxima :func:`row_peaks` needs.

    Parameters
    ----------
    on, off : (h, w, 3) uint8 arrays
        Laser-on and laser-off frames.
    channel : int
        0, 1 or 2 (BGR).

    Returns
    -------
    d : (h, w) uint8 array, C-contiguous
        Equal to ``cv2.extractChannel(cv2.subtract(on, off), channel)``, reading each
        frame once.
    bmax : (h, ceil(w / 32)) int64 array
        Maximum of each 32-column block of ``d`` (pass to :func:`row_peaks`).
    """
    return _channel_difference(on, off, int(channel))


def smooth_along(rows: np.ndarray, cols: np.ndarray, runs: np.ndarray, g: np.ndarray,
                 mean: float) -> np.ndarray:
    """The local weighted line fit of :func:`scanner.processing.stripe_fit.smooth_along`,
    point by point (the same values to rounding).

    Parameters
    ----------
    rows : (M,) int64 array
        Image rows, increasing; consecutive within a run.
    cols : (M,) float64 array
        Stripe centres, pixels.
    runs : (M,) int64 array
        Run index of each point.
    g : (2r + 1,) float64 array
        Weights of the neighbours at row offsets ``-r .. r``.
    mean : float
        Subtracted from ``cols`` in the sums (conditioning), added back.

    Returns
    -------
    (M,) float64 array
    """
    return _smooth_along(rows, cols, runs, g, float(mean))


def row_peaks(d: np.ndarray, g: np.ndarray, floor: int, bmax: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Argmax and maximum of each row of ``d`` blurred along the rows by ``g``.

    Parameters
    ----------
    d : (h, w) uint8 array, C-contiguous
        The clipped on - off difference, 8-bit levels.
    g : (2r + 1,) float32 array
        Non-negative blur kernel (OpenCV's Gaussian kernel), replicated border.
    floor : int
        Rows whose brightest pixel is below this (8-bit levels) are skipped:
        ``j`` 0 and ``peak`` 0 there.
    bmax : (h, ceil(w / 32)) int64 array or None
        The block maxima of ``d`` when already known (:func:`channel_difference`).

    Returns
    -------
    j : (h,) int64 array
        Column of each row's maximum of the blurred row, the first of equal ones.
    peak : (h,) float32 array
        That maximum, 8-bit levels.
    bmax : (h, ceil(w / 32)) int64 array
        Maximum of each 32-column block, for :func:`row_secondary`.
    """
    h, w = d.shape
    if bmax is None:
        return _row_peaks(d, g, int(floor), np.zeros((h, (w + _BLOCK - 1) // _BLOCK), np.int64),
                          False)
    return _row_peaks(d, g, int(floor), bmax, True)


def row_secondary(d: np.ndarray, g: np.ndarray, bmax: np.ndarray, j: np.ndarray,
                  excl: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Largest blurred value of each row outside ``[j - excl, j + excl]``, where it matters.

    Parameters
    ----------
    d : (h, w) uint8 array, C-contiguous
        The clipped on - off difference, 8-bit levels.
    g : (2r + 1,) float32 array
        The blur kernel of :func:`row_peaks`.
    bmax : (h, nb) int64 array
        Block maxima from :func:`row_peaks`.
    j : (h,) int64 array
        Centre column of each row's exclusion zone.
    excl : (h,) int64 array
        Half-width of the zone, pixels (the zone counts as 0).
    bound : (h,) float64 array
        The value each row is tested against, 8-bit levels; +inf skips a row.

    Returns
    -------
    (h,) float32 array
        The row's largest blurred value outside the zone (at least 0), exact
        wherever it is at or above ``bound``; below ``bound`` it may be
        smaller than the true value (columns that cannot reach ``bound`` are
        not evaluated).
    """
    return _row_secondary(d, g, bmax, j, excl, bound)


def row_fits(d: np.ndarray, on: np.ndarray, ri: np.ndarray, j: np.ndarray, half_w: int,
             window: int, adaptive: bool, weights: tuple[float, float, float], level: float,
             fit_floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`scanner.processing.stripe_fit.fit_rows` row by row (the same values to
    rounding: the fit's sums are added in another order).

    Parameters and returns as for ``fit_rows``; ``d`` is the uint8 stripe signal.
    """
    on3 = on[:, :, None] if on.ndim == 2 else on
    sat_ch = np.array([True] if on.ndim == 2 else [wt > 0.0 for wt in weights])
    return _row_fits(d, on3, np.ascontiguousarray(ri, np.int64),
                     np.ascontiguousarray(j, np.int64), int(half_w), int(window),
                     bool(adaptive), sat_ch, float(level), float(fit_floor))
