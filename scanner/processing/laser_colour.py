"""Laser stripe extraction from one laser-on frame, by the laser's colour.

Third-party rigs (FabScan, Ciclop data sets, a green line laser on a webcam)
often record one frame per table step with the laser on and no laser-off frame.
:func:`extract_line_colour` finds the stripe in such a frame from its colour
alone, optionally helped by one frame of the empty scene, and returns the same
:class:`~scanner.processing.laser.LaserLine` as
:func:`~scanner.processing.laser.extract_line`, so the rest of the pipeline
(triangulation, clouds) does not care which one found it.

Conventions are those of :mod:`scanner.processing.laser`: BGR frames, uint8 or
uint16 (scaled to 8-bit levels), ``u`` = column, ``v`` = row, pixel centres at
integers.

Method
------
1. Colour contrast ``C = I_laser - max(I_other1, I_other2)`` (e.g. ``G -
   max(R, B)`` for a green laser): a white, grey or black surface under room
   light has ``C ~ 0`` whatever its brightness, the laser's light raises only
   its own channel.  Where the laser channel is saturated the stripe's core may
   be clipped to white in all channels (``C = 0`` there); such pixels take the
   largest contrast within the stripe width beside them (the coloured halo that
   a clipped laser core always has, which a white room-light highlight lacks).
2. With a ``background`` frame of the empty scene (laser on or off), its own
   positive contrast is subtracted: static coloured things (a green LED, a
   stripe on the back wall in a laser-on background) vanish.
3. A white top-hat along the rows (the signal minus its morphological opening
   with a line ``2 * max_width + 1`` pixels long) removes everything wider
   than a stripe: coloured objects, colour casts of room light, gradients.
4. Per row: the noise of that signal is estimated robustly (median and MAD of
   the row, floored by half the frame's median MAD), a peak must exceed
   ``median + noise_k * MAD`` and ``min_contrast``, and the laser channel's
   own narrow peak must not be dwarfed by the other channels' (``dominance``:
   a stripe of another colour, whose JPEG chroma rings beside it).  No threshold is an
   absolute level tuned to one camera: a weak green stripe 15 levels over a
   white surface and a red one 200 levels over a dark one pass the same test.
5. The sub-pixel centre is fitted to the top-hat of the *laser channel* itself
   (with ``fit_channel``), not to ``C``: in a JPEG frame the three channels
   share the full-resolution luma, and ``C`` cancels it, leaving only the
   chroma, which 4:2:0 / 4:2:2 encoders store at half resolution.  The fit is
   a weighted least-squares Gaussian (a parabola through the log of the
   profile, weights ``D**2``) after removing the local pedestal; a saturated
   peak uses the midpoint of its half-maximum crossings.
6. Rows are rejected as :func:`~scanner.processing.laser.extract_line` does:
   too wide (diffuse reflection, blooming), a second peak above
   ``secondary_ratio`` of the main one (a reflection or a stray stripe), a
   failed fit; then only runs of ``min_run`` rows whose centres join up are
   kept (:func:`~scanner.processing.stripe_fit.run_ids`) and the centres are
   smoothed along the stripe (:func:`~scanner.processing.stripe_fit.smooth_along`).

No step loops over rows in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.processing.laser import LaserLine
from scanner.processing.stripe_fit import run_ids, shoulder_pedestal, smooth_along

__all__ = ["COLOURS", "ColourLine", "ColourParams", "extract_line_colour", "laser_contrast"]

#: Laser colours and their channel index in a BGR frame.
COLOURS = {"blue": 0, "green": 1, "red": 2}

_U16_PER_U8 = 257.0  # uint16 levels per 8-bit level


@dataclass(frozen=True, eq=False)
class ColourLine(LaserLine):
    """A :class:`~scanner.processing.laser.LaserLine` that also says how it was found.

    Attributes
    ----------
    noise : float
        The frame's median per-row noise (MAD) of the contrast signal, 8-bit levels.
    reason : str
        Empty when rows were found; otherwise one line saying why none were
        (nothing above the noise, every row ambiguous, ...).
    rejected : dict
        Rows dropped per cause: ``"weak"``, ``"other colour"``, ``"wide"``, ``"ambiguous"``,
        ``"fit"``, ``"short run"``.
    """

    noise: float = float("nan")
    reason: str = ""
    rejected: dict | None = None


@dataclass(frozen=True)
class ColourParams:
    """Tuning of :func:`extract_line_colour` (levels are 8-bit levels, lengths pixels).

    Attributes
    ----------
    min_contrast : float
        Absolute floor of the accepted peak of the contrast signal, levels.
    noise_k : float
        A row's peak must exceed its median by ``noise_k`` times its robust
        noise (MAD): the adaptive threshold.
    window : int
        Least half-width of the sub-pixel fit (grown to the FWHM), >= 1.
    max_width : float
        Widest accepted stripe (FWHM); also sets the top-hat length.
    secondary_ratio : float
        A row is ambiguous when the smoothed signal, away from the main peak,
        exceeds this fraction of it; in ``(0, 1]`` (1 disables the test).
    smooth_sigma : float
        Gaussian sigma along the rows of the signal used to find the peak (not
        for the fit); 0 disables it.
    detect_rows_sigma : float
        Gaussian sigma, rows, across the rows of that signal (detection only):
        the stripe continues from row to row, the noise does not.  0 disables it.
    min_separation : float
        Least exclusion distance around the main peak for the ambiguity test.
    saturation_level : float or None
        Raw level at or above which the laser channel counts as saturated;
        None: the dtype's maximum.
    fit_floor : float
        Samples under this fraction of the peak are left out of the fit, ``[0, 0.5)``.
    dominance : float
        The laser channel's narrow peak (its top-hat) must be at least this
        fraction of the other channels' there: else the stripe is another
        colour's (whose JPEG chroma rings into this colour's contrast beside it).
    both_peaks : bool
        Detect on the smaller of the two top-hats, of the contrast and of the
        laser channel: a stripe is a narrow peak of both, the edge of a
        coloured patch only of the contrast.
    fit_channel : bool
        Fit the centre on the laser channel's top-hat (full resolution in a
        JPEG frame) rather than on the colour contrast.
    min_run, max_jump : int, float
        Runs of consecutive rows whose centres join up (as in
        :class:`~scanner.processing.laser.LineParams`); shorter runs are dropped.
    along_sigma, edge_sigma, edge_tolerance, along_reference_rows : float
        Smoothing of the centres along the stripe, as in
        :class:`~scanner.processing.laser.LineParams` (rows of a frame
        ``along_reference_rows`` high; 0 disables it).
    """

    min_contrast: float = 4.0
    noise_k: float = 6.0
    window: int = 3
    max_width: float = 20.0
    secondary_ratio: float = 0.6
    smooth_sigma: float = 1.0
    detect_rows_sigma: float = 1.0
    min_separation: float = 5.0
    saturation_level: float | None = None
    fit_floor: float = 0.1
    dominance: float = 0.7
    both_peaks: bool = True
    fit_channel: bool = True
    min_run: int = 5
    max_jump: float = 4.0
    along_sigma: float = 3.0
    edge_sigma: float = 1.5
    edge_tolerance: float = 0.2
    along_reference_rows: float | None = 960.0

    def __post_init__(self) -> None:
        def number(name: str, lo: float, lo_ok: bool = True) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) \
                    or not math.isfinite(float(value)) \
                    or (float(value) < lo if lo_ok else float(value) <= lo):
                rel = ">=" if lo_ok else ">"
                raise ValueError(f"ColourParams.{name} must be a finite number {rel} {lo}, "
                                 f"got {value!r}")

        for name in ("min_contrast", "smooth_sigma", "detect_rows_sigma", "min_separation",
                     "fit_floor",
                     "along_sigma", "edge_sigma", "edge_tolerance"):
            number(name, 0.0)
        for name in ("noise_k", "max_width", "max_jump", "dominance"):
            number(name, 0.0, lo_ok=False)
        if not 0.0 < float(self.secondary_ratio) <= 1.0:
            raise ValueError(f"ColourParams.secondary_ratio must be in (0, 1], "
                             f"got {self.secondary_ratio!r}")
        if self.fit_floor >= 0.5:
            raise ValueError(f"ColourParams.fit_floor must be < 0.5, got {self.fit_floor}")
        for name in ("window", "min_run"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"ColourParams.{name} must be an int >= 1, got {value!r}")
        if self.saturation_level is not None:
            number("saturation_level", 0.0, lo_ok=False)
        if self.along_reference_rows is not None:
            number("along_reference_rows", 0.0, lo_ok=False)


_DEFAULT = ColourParams()


def _check_colour_frame(frame: object, name: str) -> np.ndarray:
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{name} frame must be uint8 or uint16, got {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"{name} frame must be a colour image of shape (H, W, 3) (BGR), "
                         f"got {frame.shape}: colour extraction needs the three channels")
    if frame.shape[0] < 1 or frame.shape[1] < 3:
        raise ValueError(f"{name} frame is too small: shape {frame.shape}")
    return frame


def _levels(frame: np.ndarray) -> np.ndarray:
    """The frame as float32 8-bit levels (uint16 scaled by 255 / 65535)."""
    f = frame.astype(np.float32)
    if frame.dtype == np.uint16:
        f *= np.float32(1.0 / _U16_PER_U8)
    return f


def laser_contrast(frame: np.ndarray, colour: str) -> np.ndarray:
    """Colour contrast of a laser colour: its channel minus the larger other channel.

    Parameters
    ----------
    frame : (H, W, 3) uint8 or uint16 array
        BGR frame.
    colour : {"red", "green", "blue"}
        The laser's colour.

    Returns
    -------
    (H, W) float32 array
        ``I_c - max(I_o1, I_o2)``, 8-bit levels, signed (negative where another
        colour dominates).

    Raises
    ------
    ValueError
        For a frame that is not (H, W, 3) uint8/uint16 or an unknown colour.
    """
    _check_colour_frame(frame, "laser")
    ch = _channel(colour)
    f = _levels(frame)
    others = [f[..., k] for k in range(3) if k != ch]
    return f[..., ch] - np.maximum(others[0], others[1])


def _channel(colour: str) -> int:
    if colour not in COLOURS:
        raise ValueError(f"laser colour must be one of {', '.join(COLOURS)}, got {colour!r}")
    return COLOURS[colour]


def _row_blur(a: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0.0:
        return a.copy()
    radius = max(1, math.ceil(3.0 * sigma))
    kx = cv2.getGaussianKernel(2 * radius + 1, sigma, cv2.CV_32F)
    return cv2.sepFilter2D(a, cv2.CV_32F, kx, np.ones((1, 1), np.float32),
                           borderType=cv2.BORDER_REPLICATE)


def _tophat(a: np.ndarray, length: int) -> np.ndarray:
    """``a`` minus its opening by a horizontal line ``length`` px long: only narrow peaks stay."""
    kernel = np.ones((1, length), np.uint8)
    return cv2.morphologyEx(np.ascontiguousarray(a, np.float32), cv2.MORPH_TOPHAT, kernel,
                            borderType=cv2.BORDER_REPLICATE)


def _gauss_offset(v: np.ndarray, usable: np.ndarray, half: int) -> np.ndarray:
    """Vertex offset, pixels, of a weighted LSQ parabola through ``log v`` (NaN if none).

    ``v`` (n, 2 half + 1) holds samples at offsets ``-half .. half``; weights are
    ``v**2`` (``var(log v) ~ noise**2 / v**2``) where ``usable``, else 0.
    """
    x = np.arange(-half, half + 1, dtype=np.float64)
    safe = np.where(usable, v, 1.0)
    wt = np.where(usable, safe * safe, 0.0)
    vander = np.stack([np.ones_like(x), x, x * x])  # (3, k)
    # Normal equations per row, solved together: A (n, 3, 3), b (n, 3).
    a = np.einsum("nk,ik,jk->nij", wt, vander, vander)
    b = np.einsum("nk,ik,nk->ni", wt, vander, np.log(safe))
    n_ok = usable.sum(axis=1)
    det = np.linalg.det(a)
    scale = np.abs(a[:, 0, 0] * a[:, 1, 1] * a[:, 2, 2]) + 1e-300
    good = (n_ok >= 3) & (np.abs(det) > 1e-12 * scale)
    coef = np.full((len(v), 3), np.nan)
    if good.any():
        coef[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(coef[:, 2] < 0, -coef[:, 1] / (2.0 * coef[:, 2]), np.nan)
    return off


def _crossings(win: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Left and right half-maximum crossings (offsets from index ``k``), NaN if not inside."""
    n = len(win)
    r = np.arange(n)
    half = 0.5 * win[:, k]
    below = win < half[:, None]  # NaN (outside the frame) is never below: no crossing there
    right = below[:, k + 1:]
    m_r = right.argmax(axis=1)
    va, vb = win[r, k + m_r], win[r, np.minimum(k + m_r + 1, 2 * k)]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_r = np.where(right[r, m_r], m_r + (va - half) / (va - vb), np.nan)
    left = below[:, k - 1::-1]
    m_l = left.argmax(axis=1)
    va, vb = win[r, k - m_l], win[r, np.maximum(k - m_l - 1, 0)]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_l = np.where(left[r, m_l], -m_l - (va - half) / (va - vb), np.nan)
    return x_l, x_r


def _empty(noise: float, reason: str, rejected: dict | None = None) -> ColourLine:
    z = np.zeros(0)
    return ColourLine(np.zeros(0, np.int64), z, z, z, noise=noise, reason=reason,
                      rejected=rejected or {})


def extract_line_colour(
    frame: np.ndarray,
    colour: str = "red",
    background: np.ndarray | None = None,
    params: ColourParams = _DEFAULT,
) -> ColourLine:
    """Find a laser stripe in one laser-on frame by its colour, one sub-pixel point per row.

    Parameters
    ----------
    frame : (H, W, 3) uint8 or uint16 array
        BGR frame with the laser on (no laser-off frame needed).
    colour : {"red", "green", "blue"}
        The laser's colour.
    background : array like ``frame``, optional
        The empty scene (no object), laser on or off: its static coloured
        features are subtracted from the contrast signal.
    params : ColourParams
        Thresholds and fit settings (see the module docstring).

    Returns
    -------
    ColourLine
        A :class:`~scanner.processing.laser.LaserLine` (rows, sub-pixel columns
        in pixels, peak contrast in 8-bit levels, FWHM in pixels), with the
        frame's ``noise`` level, rows ``rejected`` per cause and, when no row
        is kept, a ``reason``.

    Raises
    ------
    ValueError
        If a frame is not (H, W, 3) uint8/uint16, the background differs from
        the frame in shape or dtype, or the colour is unknown.
    """
    _check_colour_frame(frame, "laser")
    ch = _channel(colour)
    if not isinstance(params, ColourParams):
        raise ValueError(f"params must be a ColourParams, got {type(params).__name__}")
    if background is not None:
        _check_colour_frame(background, "background")
        if background.shape != frame.shape or background.dtype != frame.dtype:
            raise ValueError(f"background frame {background.shape} {background.dtype} differs "
                             f"from the laser frame {frame.shape} {frame.dtype}")
    f = _levels(frame)
    h, w = f.shape[:2]
    lc = f[..., ch]
    other = np.maximum(*(f[..., k] for k in range(3) if k != ch))
    contrast = lc - other
    half_w = max(math.ceil(params.max_width / 2.0) + 1, params.window)
    level = params.saturation_level
    level = float(np.iinfo(frame.dtype).max) if level is None else float(level)
    sat_raw = frame[..., ch] >= level
    if sat_raw.any():
        # A clipped laser core is white (C ~ 0) inside a coloured halo: give it the
        # halo's contrast; a white highlight of room light has no halo and stays dark.
        halo = cv2.dilate(np.maximum(contrast, 0.0), np.ones((1, 2 * half_w + 1), np.uint8))
        contrast = np.where(sat_raw, np.maximum(contrast, halo), contrast)
    if background is not None:
        contrast = contrast - np.maximum(laser_contrast(background, colour), 0.0)
    length = 2 * math.ceil(params.max_width) + 1
    d_det = _tophat(contrast, length)
    t_lc = _tophat(lc, length)
    if params.both_peaks:
        # A stripe is a narrow peak of the contrast *and* of the laser channel itself; the
        # edge of a coloured patch is a narrow contrast peak but a step in the channel.
        s = _row_blur(np.minimum(d_det, t_lc), params.smooth_sigma)
    else:
        s = _row_blur(d_det, params.smooth_sigma)
    if params.detect_rows_sigma > 0.0 and h > 1:
        # The stripe is continuous down the image, the noise is not: a short blur across
        # rows (detection only; the fit stays per row) lifts a weak stripe out of it.
        s = cv2.GaussianBlur(s, (1, 2 * math.ceil(2.5 * params.detect_rows_sigma) + 1), 0,
                             sigmaY=params.detect_rows_sigma, borderType=cv2.BORDER_REPLICATE)

    # Per-row noise: median and MAD of the smoothed signal (the stripe is a few pixels
    # of hundreds, so it does not move them), floored by half the frame's median MAD.
    med = np.median(s, axis=1)
    mad = 1.4826 * np.median(np.abs(s - med[:, None]), axis=1)
    frame_mad = float(np.median(mad))
    noise = np.maximum(mad, max(0.5 * frame_mad, 0.25))
    r = np.arange(h)
    j = s.argmax(axis=1)
    peak_s = s[r, j] - med
    d = t_lc if params.fit_channel else d_det
    nb = d[r[:, None], np.clip(j[:, None] + np.arange(-1, 2), 0, w - 1)]
    j = np.clip(j + nb.argmax(axis=1) - 1, 0, w - 1)

    offs = np.arange(-half_w, half_w + 1)
    cols = j[:, None] + offs
    inside = (cols >= 0) & (cols < w)
    cols_c = np.clip(cols, 0, w - 1)
    win = np.where(inside, d[r[:, None], cols_c], np.nan).astype(np.float64)
    k = half_w
    peak = win[:, k]
    x_l, x_r = _crossings(win, k)
    found = np.isfinite(x_l) & np.isfinite(x_r)
    width = np.where(found, x_r - x_l, np.inf)
    wfin = np.nan_to_num(width, posinf=0.0)
    half_fit = np.clip(np.ceil(wfin), params.window, half_w).astype(np.int64)
    in_fit = np.abs(offs)[None, :] <= half_fit[:, None]
    sat = sat_raw[r[:, None], cols_c] & inside
    sat_peak = sat[:, k - 1:k + 2].any(axis=1)
    # Pedestal: the lower of the two shoulders just outside the half-maximum crossings.
    ped = shoulder_pedestal(d, r, j, width, peak)
    lifted = np.nan_to_num(win) - ped[:, None]
    bright = (lifted > params.fit_floor * peak[:, None]) | (np.abs(offs) <= 1)[None, :]
    usable = in_fit & inside & ~sat & bright & (lifted > 0.0)
    offset = _gauss_offset(lifted, usable, half_w)
    offset = np.where(sat_peak, 0.5 * (x_l + x_r), offset)
    with np.errstate(invalid="ignore"):
        fit_ok = (np.isfinite(offset) & (np.abs(offset) <= half_fit)
                  & (offset >= x_l) & (offset <= x_r))

    # Ambiguity: blank the main peak in the smoothed detection signal, look at the rest.
    excl = np.minimum(np.maximum(params.min_separation, wfin), half_w)
    zoffs = np.where(np.abs(offs)[None, :] <= excl[:, None], offs[None, :], 0)
    s[r[:, None], np.clip(j[:, None] + zoffs, 0, w - 1)] = -np.inf
    secondary = s.max(axis=1) - med

    # Another colour's stripe: ringing of a JPEG frame's chroma beside a strong stripe of
    # another colour looks like this colour's contrast; the other channels' own narrow peak
    # there (their top-hat) then towers over the laser channel's.
    t_other = _tophat(other, length)
    near = np.clip(j[:, None] + np.arange(-2, 3), 0, w - 1)
    own = t_lc[r, j] >= params.dominance * t_other[r[:, None], near].max(axis=1)
    strong = (peak_s >= params.noise_k * noise) & (peak_s >= params.min_contrast)
    narrow = width <= params.max_width
    alone = secondary <= params.secondary_ratio * peak_s
    ok = strong & own & narrow & alone & fit_ok
    rejected = {"weak": int((~strong).sum()), "other colour": int((strong & ~own).sum()),
                "wide": int((strong & own & ~narrow).sum()),
                "ambiguous": int((strong & own & narrow & ~alone).sum()),
                "fit": int((strong & own & narrow & alone & ~fit_ok).sum())}
    if not ok.any():
        return _empty(frame_mad, _why_none(h, rejected, colour, params, frame_mad), rejected)
    rows = r[ok]
    cols_f = j[ok] + offset[ok]
    runs = run_ids(rows, cols_f, width[ok], params.max_jump)
    keep = np.bincount(runs)[runs] >= params.min_run
    rejected["short run"] = int((~keep).sum())
    if not keep.any():
        return _empty(frame_mad, f"the {int(ok.sum())} stripe rows found are in runs shorter "
                      f"than {params.min_run} rows (noise, not a line)", rejected)
    rows, cols_f, runs = rows[keep], cols_f[keep], runs[keep]
    if params.along_sigma > 0.0:
        ref = params.along_reference_rows
        scale = 1.0 if ref is None else h / ref
        wide = smooth_along(rows, cols_f, runs, params.along_sigma * scale)
        narrow_fit = smooth_along(rows, cols_f, runs,
                                  min(params.edge_sigma, params.along_sigma) * scale)
        cols_f = np.where(np.abs(wide - narrow_fit) > params.edge_tolerance * scale,
                          narrow_fit, wide)
    return ColourLine(rows, cols_f, peak_s[ok][keep], width[ok][keep], noise=frame_mad,
                      reason="", rejected=rejected)


def _why_none(h: int, rejected: dict, colour: str, params: ColourParams, noise: float) -> str:
    """One line: why no row of an ``h``-row frame kept a stripe point."""
    if rejected["weak"] == h:
        return (f"no {colour} stripe above the noise in any row (needs {params.noise_k:g} x "
                f"noise {noise:.2f} levels and {params.min_contrast:g} levels): is the laser "
                f"{colour}, on, and in view?")
    parts = [f"{n} {what}" for what, n in rejected.items() if n]
    return f"no stripe row kept of {h}: " + ", ".join(parts)
