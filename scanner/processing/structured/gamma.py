"""Projector gamma in phase-shift captures: estimating it, undoing it, measuring its ripple.

A projector (or a pattern written through the wrong gamma) that shows
``v ** gamma`` instead of ``v`` turns each N-step fringe
``0.5 + 0.5 cos(phi - d_k)`` into ``c_k ** gamma`` with
``c_k = (1 + cos(phi - d_k)) / 2``.  The camera sees
``I_k = A + B c_k ** gamma`` (ambient ``A``, gain ``B`` per pixel).  The N-step
phase ``psi = atan2(sum I_k sin d_k, sum I_k cos d_k)`` of such frames is then
not ``phi`` but ``psi = F(phi)``, a function of ``phi`` alone (``A`` and ``B``
drop out for equally spaced shifts), and ``F(phi) - phi`` is periodic in
``phi`` with ``2 pi / N``: a ripple of N times the fringe frequency across the
decoded map.

This module works on that model, with arrays in and arrays out:

* :func:`phase_response` -- ``F`` tabulated for a gamma and the shifts;
* :func:`compensate_phase` -- ``F`` inverted by table look-up: wrapped phase in,
  corrected wrapped phase out (the same as linearising the frames by
  ``v -> v ** (1 / gamma)`` and decoding again, without needing ``A`` and ``B``);
* :func:`estimate_gamma_flats` -- gamma fitted to the fringe intensities
  normalised by the white and black frames, ``(I_k - black) / (white - black)``,
  against the phase decoded from the frames linearised by the candidate gamma;
* :func:`estimate_gamma_phase` -- gamma from the wrapped phases alone (no flat
  frames needed): over many fringe periods the true phase is evenly spread over
  ``[0, 2 pi / N)``, while the distorted one bunches where ``F`` is flat; the
  estimate is the gamma whose inverse ``F`` makes the phase histogram flattest;
* :func:`refine_gamma` -- a gamma corrected by the ripple it leaves: the
  residuals of smooth parts of a map decoded with it against a local fit,
  explained by a change of gamma;
* :func:`measure_ripple` -- the ripple left in a decoded coordinate map: the
  residual of a local quadratic fit over every smooth valid pixel, its RMS and
  its amplitude at N times the fringe frequency, in projector pixels and radians.

Estimates come back as a :class:`GammaEstimate`, which says why when it has no
gamma (too few pixels, a flat criterion, the fit at the edge of its range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "GAMMA_RANGE",
    "GammaEstimate",
    "RippleMeasure",
    "compensate_phase",
    "compensate_phase_map",
    "estimate_gamma_flats",
    "estimate_gamma_phase",
    "measure_ripple",
    "peak_phase_error",
    "phase_response",
    "refine_by_contrast",
    "refine_gamma",
    "ripple_residuals",
]

#: Gammas the estimators search, (low, high).
GAMMA_RANGE = (0.2, 5.0)
_TABLE = 4096  # samples of F over one turn
_MIN_PIXELS = 2000


@dataclass(frozen=True)
class GammaEstimate:
    """A fitted gamma, or why there is none.

    Attributes
    ----------
    gamma : float or None
        The exponent of the displayed intensity (1: sinusoidal fringes); None
        when the estimate failed (see ``reason``).
    method : str
        ``"flats"`` (intensities against white and black), ``"phase"`` (the
        phase histogram) or ``"given"``.
    pixels : int
        Samples the fit used.
    score : float
        The fit's criterion at ``gamma``: RMS intensity residual (fraction of
        white - black) for ``"flats"``, RMS departure of the phase histogram
        from flat (fraction of its mean) for ``"phase"``; NaN for ``"given"``.
    reason : str
        Empty when ``gamma`` is set; else what went wrong.
    by_contrast : tuple of (float, float)
        Where the effective gamma varies with the fringe contrast (light
        scattered inside a material blurs the fringes, and blurred fringes are
        less distorted): ``(contrast, gamma)`` nodes, contrast increasing, of a
        piecewise-linear gamma per pixel (held constant beyond the ends); empty:
        ``gamma`` everywhere.  Contrast: fringe modulation over white - black (or
        over the frames' range), averaged over a ripple-sized window.
    """

    gamma: float | None
    method: str
    pixels: int = 0
    score: float = math.nan
    reason: str = ""
    by_contrast: tuple[tuple[float, float], ...] = ()

    @property
    def ok(self) -> bool:
        """Whether there is a gamma."""
        return self.gamma is not None

    def describe(self) -> str:
        """One phrase for messages, e.g. ``"gamma 2.21 (flats, 50000 px)"``."""
        if self.gamma is None:
            return f"gamma not estimated ({self.reason})"
        if self.method == "given":
            return f"gamma {self.gamma:.3g} (given)"
        text = f"gamma {self.gamma:.3f} ({self.method}, {self.pixels} px"
        if self.by_contrast:
            gs = [g for _, g in self.by_contrast]
            text += f"; {min(gs):.2f}-{max(gs):.2f} by fringe contrast"
        return text + ")"


@dataclass(frozen=True)
class RippleMeasure:
    """Ripple of a decoded coordinate map on its smooth valid pixels.

    Attributes
    ----------
    rms_px : float
        RMS residual of the local quadratic fit, projector pixels (ripple and noise).
    harmonic_px : float
        Amplitude of the residual's component at ``steps`` times the fringe
        frequency (``a cos(N psi) + b sin(N psi)``, ``psi = 2 pi u / period``),
        projector pixels: the ripple alone.
    rms_rad, harmonic_rad : float
        The same as fringe phase, radians (``2 pi / period`` per pixel).
    pixels : int
        Pixels measured (smooth and valid, outliers dropped).
    window : int
        Side of the square fitting window, camera pixels.
    reason : str
        Empty when measured; else why not (then the numbers are NaN).
    """

    rms_px: float
    harmonic_px: float
    rms_rad: float
    harmonic_rad: float
    pixels: int
    window: int
    reason: str = ""

    def describe(self) -> str:
        """E.g. ``"ripple 0.210 px (0.0198 rad) at 3x, RMS 0.25 px"``."""
        if self.reason:
            return f"ripple not measured ({self.reason})"
        return (f"ripple {self.harmonic_px:.3f} px ({self.harmonic_rad:.4f} rad), "
                f"RMS {self.rms_px:.3f} px ({self.rms_rad:.4f} rad) on {self.pixels} px")


def _offsets(offsets_rad: np.ndarray) -> np.ndarray:
    off = np.asarray(offsets_rad, np.float64).reshape(-1)
    if off.size < 3 or not np.isfinite(off).all():
        raise ValueError(f"need at least 3 finite phase offsets, got {off.size}")
    return off


def _check_gamma(gamma: float) -> float:
    g = float(gamma)
    if not (math.isfinite(g) and 0.05 <= g <= 20.0):
        raise ValueError(f"gamma must be 0.05-20, got {gamma!r}")
    return g


def _fold(offsets_rad: np.ndarray) -> int:
    """N when the offsets are N equally spaced shifts (in any order), else 1."""
    off = np.sort(np.mod(_offsets(offsets_rad), 2.0 * np.pi))
    n = off.size
    gaps = np.diff(np.concatenate([off, off[:1] + 2.0 * np.pi]))
    return n if np.allclose(gaps, 2.0 * np.pi / n, atol=1e-6) else 1


def phase_response(gamma: float, offsets_rad: np.ndarray,
                   samples: int = _TABLE) -> tuple[np.ndarray, np.ndarray]:
    """The decoded phase of fringes shown through ``gamma``, tabulated.

    Parameters
    ----------
    gamma : float
        Display exponent (1: the identity).
    offsets_rad : (N,) array
        Phase shifts ``d_k`` of the frames, radians (frames ``cos(phi - d_k)``).
    samples : int
        Table length over one turn.

    Returns
    -------
    phi : (samples,) float64 array
        True phase, ``[0, 2 pi)`` evenly spaced, radians.
    psi : (samples,) float64 array
        Decoded phase ``F(phi)``, unwrapped so that ``psi - phi`` is continuous
        and ``psi[0]`` lies in ``(-pi, pi]``, radians.
    """
    g = _check_gamma(gamma)
    off = _offsets(offsets_rad)
    phi = np.arange(samples, dtype=np.float64) * (2.0 * np.pi / samples)
    frames = ((1.0 + np.cos(phi[None, :] - off[:, None])) * 0.5) ** g
    s = np.sin(off) @ frames
    c = np.cos(off) @ frames
    psi = np.unwrap(np.arctan2(s, c))
    return phi, psi


def peak_phase_error(gamma: float, offsets_rad: np.ndarray) -> float:
    """Largest ``|F(phi) - phi|`` (radians) that ``gamma`` causes, beyond a constant offset."""
    phi, psi = phase_response(gamma, offsets_rad, 1024)
    err = psi - phi
    return float(np.max(np.abs(err - np.mean(err))))


def compensate_phase(psi: np.ndarray, gamma: float, offsets_rad: np.ndarray) -> np.ndarray:
    """Wrapped phase of frames shown through ``gamma`` -> the phase of sinusoidal ones.

    Parameters
    ----------
    psi : array of any shape
        Decoded wrapped phase, radians (any range; NaN stays NaN).
    gamma : float
        Display exponent of the capture (1: returned wrapped to ``[0, 2 pi)``).
    offsets_rad : (N,) array
        The block's phase shifts, radians.

    Returns
    -------
    array of the shape of ``psi``, float32 for float32 ``psi``, else float64
        ``F^-1(psi)`` in ``[0, 2 pi)``, radians.

    Raises
    ------
    ValueError
        For a gamma out of 0.05-20, fewer than 3 offsets, or a gamma so strong
        that ``F`` is not monotonic (the phase cannot be recovered).
    """
    psi = np.asarray(psi)
    # float32 phases (whole images) stay float32: 1e-6 rad is far below any fringe noise.
    dtype = np.float32 if psi.dtype == np.float32 else np.float64
    two_pi = dtype(2.0 * np.pi)
    if float(gamma) == 1.0:
        return np.mod(psi.astype(dtype), two_pi)
    inverse = _inverse_table(float(gamma), tuple(float(v) for v in _offsets(offsets_rad)))
    n = inverse.size - 1
    inverse = inverse.astype(dtype)
    # The table is F^-1 at n even steps of psi over one turn from psi = 0.
    t = np.mod(psi.astype(dtype), two_pi) * dtype(n / (2.0 * np.pi))
    finite = np.isfinite(t)
    if not finite.all():
        t = np.where(finite, t, dtype(0.0))
    i = np.minimum(t.astype(np.int32), n - 1)
    f = t - i.astype(dtype)
    lo = inverse[i]
    out = np.mod(lo + (inverse[i + 1] - lo) * f, two_pi)
    return out if finite.all() else np.where(finite, out, dtype(np.nan))


_INVERSES: dict[tuple[float, tuple[float, ...]], np.ndarray] = {}


def _inverse_table(gamma: float, offsets: tuple[float, ...]) -> np.ndarray:
    """(n + 1,) ``F^-1`` at ``psi = 2 pi k / n``, unwrapped (cached: a gamma search reuses it)."""
    key = (gamma, offsets)
    table = _INVERSES.get(key)
    if table is not None:
        return table
    phi, psi = phase_response(gamma, np.asarray(offsets))
    if np.any(np.diff(psi) <= 0):
        raise ValueError(f"gamma {gamma:.3g} folds the phase over (not invertible)")
    two_pi = 2.0 * np.pi
    # F maps one turn onto one turn; extend it a turn either side and sample its inverse.
    xs = np.concatenate([psi - two_pi, psi, psi + two_pi])
    ys = np.concatenate([phi - two_pi, phi, phi + two_pi])
    grid = np.linspace(0.0, two_pi, _TABLE + 1)
    table = np.interp(grid, xs, ys)
    if len(_INVERSES) > 512:
        _INVERSES.clear()
    _INVERSES[key] = table
    return table


def _search(score, lo: float, hi: float) -> tuple[float, float, bool]:
    """Minimise ``score(gamma)`` on a log grid, then by golden section; (gamma, score, at edge)."""
    grid = np.exp(np.linspace(math.log(lo), math.log(hi), 29))
    values = np.array([score(g) for g in grid])
    if not np.isfinite(values).any():
        return math.nan, math.nan, True
    i = int(np.nanargmin(values))
    edge = i in (0, grid.size - 1)
    a = math.log(grid[max(i - 1, 0)])
    b = math.log(grid[min(i + 1, grid.size - 1)])
    r = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = b - r * (b - a), a + r * (b - a)
    f1, f2 = score(math.exp(x1)), score(math.exp(x2))
    for _ in range(24):
        if f1 <= f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - r * (b - a)
            f1 = score(math.exp(x1))
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + r * (b - a)
            f2 = score(math.exp(x2))
    x = 0.5 * (a + b)
    return math.exp(x), float(score(math.exp(x))), edge


def estimate_gamma_flats(normalised: list[np.ndarray], offsets_rad: list[np.ndarray], *,
                         gamma_range: tuple[float, float] = GAMMA_RANGE) -> GammaEstimate:
    """Fit the display gamma to fringe intensities normalised by white and black frames.

    For a candidate gamma each pixel's frames are linearised
    (``n -> n ** (1 / gamma)``), its phase ``phi`` decoded from them, and the
    frames predicted as ``((1 + cos(phi - d_k)) / 2) ** gamma``; the estimate
    minimises the RMS difference over all blocks' pixels.

    Parameters
    ----------
    normalised : list of (N_b, M_b) arrays
        Per phase block, its ``N_b`` frames at ``M_b`` pixels as
        ``(I - black) / (white - black)`` (about 0-1; clipped to 0-1 here).
    offsets_rad : list of (N_b,) arrays
        Each block's phase shifts, radians.
    gamma_range : (float, float)
        Gammas searched.

    Returns
    -------
    GammaEstimate
        ``method="flats"``; no gamma if fewer than 2000 pixels are given, or
        the best fit lies at the edge of ``gamma_range``.

    Raises
    ------
    ValueError
        For blocks and offsets that do not match.
    """
    if len(normalised) != len(offsets_rad) or not normalised:
        raise ValueError("need one offsets array per block, and at least one block")
    blocks = []
    for n, off in zip(normalised, offsets_rad, strict=True):
        off = _offsets(off)
        n = np.asarray(n, np.float64)
        if n.ndim != 2 or n.shape[0] != off.size:
            raise ValueError(f"a block's frames must be ({off.size}, M), got {n.shape}")
        blocks.append((np.clip(n, 0.0, 1.0), off))
    pixels = sum(n.shape[1] for n, _ in blocks)
    if pixels < _MIN_PIXELS:
        return GammaEstimate(None, "flats", pixels, reason=f"only {pixels} lit fringe pixels")

    def score(g: float) -> float:
        total, count = 0.0, 0
        for n, off in blocks:
            lin = n ** (1.0 / g)
            phi = np.arctan2(np.sin(off) @ lin, np.cos(off) @ lin)
            pred = ((1.0 + np.cos(phi[None, :] - off[:, None])) * 0.5) ** g
            total += float(np.sum((pred - n) ** 2))
            count += n.size
        return math.sqrt(total / count)

    g, s, edge = _search(score, *gamma_range)
    if edge or not math.isfinite(g):
        return GammaEstimate(None, "flats", pixels, s,
                             reason=f"best fit at the edge of {gamma_range[0]}-{gamma_range[1]}")
    return GammaEstimate(g, "flats", pixels, s)


def estimate_gamma_phase(psi: list[np.ndarray], offsets_rad: list[np.ndarray], *,
                         gamma_range: tuple[float, float] = GAMMA_RANGE,
                         bins: int = 64) -> GammaEstimate:
    """Fit the display gamma to the spread of decoded wrapped phases (no flat frames).

    A map that spans many fringe periods samples the true phase evenly; the
    estimate is the gamma whose :func:`compensate_phase` makes the histogram of
    the corrected phase (folded to ``[0, 2 pi / N)`` for N equally spaced
    shifts) flattest.  The assumption fails for maps of few periods, which is
    why callers pass only fine blocks.

    Parameters
    ----------
    psi : list of (M_b,) arrays
        Per phase block, the wrapped phases of its lit pixels, radians.
    offsets_rad : list of (N_b,) arrays
        Each block's phase shifts, radians.
    gamma_range : (float, float)
        Gammas searched.
    bins : int
        Histogram bins over the folded turn.

    Returns
    -------
    GammaEstimate
        ``method="phase"``; no gamma with fewer than 2000 samples, or a best fit
        at the edge of ``gamma_range``.

    Raises
    ------
    ValueError
        For blocks and offsets that do not match.
    """
    if len(psi) != len(offsets_rad) or not psi:
        raise ValueError("need one offsets array per block, and at least one block")
    blocks = [(np.asarray(p, np.float64).reshape(-1), _offsets(o))
              for p, o in zip(psi, offsets_rad, strict=True)]
    pixels = sum(p.size for p, _ in blocks)
    if pixels < _MIN_PIXELS:
        return GammaEstimate(None, "phase", pixels, reason=f"only {pixels} lit fringe pixels")
    nb = max(8, min(bins, pixels // 200))
    # Fine histograms of the phase: each candidate gamma moves their bins, not the samples.
    fine = 2048
    centres = (np.arange(fine) + 0.5) * (2.0 * np.pi / fine)
    hists = [(np.bincount((np.mod(p, 2.0 * np.pi) * (fine / (2.0 * np.pi))).astype(np.int64)
                          .clip(0, fine - 1), minlength=fine).astype(np.float64), off)
             for p, off in blocks]

    def score(g: float) -> float:
        total, count = 0.0, 0
        for counts, off in hists:
            try:
                phi = compensate_phase(centres, g, off)
            except ValueError:
                return math.nan
            fold = 2.0 * np.pi / _fold(off)
            idx = (np.mod(phi, fold) * (nb / fold)).astype(np.int64).clip(0, nb - 1)
            h = np.bincount(idx, weights=counts, minlength=nb)
            total += float(np.sum((h / h.mean() - 1.0) ** 2))
            count += nb
        return math.sqrt(total / count)

    g, s, edge = _search(score, *gamma_range)
    if edge or not math.isfinite(g):
        return GammaEstimate(None, "phase", pixels, s,
                             reason=f"best fit at the edge of {gamma_range[0]}-{gamma_range[1]}")
    return GammaEstimate(g, "phase", pixels, s)


def _local_fit_centre(values: np.ndarray, weight: np.ndarray, half: int, ys: np.ndarray,
                      xs: np.ndarray) -> np.ndarray:
    """(M,) values at pixels ``(ys, xs)`` of a weighted local quadratic fit in a square window."""
    d = np.arange(-half, half + 1, dtype=np.float64) / half
    powers = [d ** k for k in range(5)]
    terms = [(a, b) for a in range(3) for b in range(3 - a)]  # x^a y^b, a + b <= 2

    def window_sum(img: np.ndarray, a: int, b: int) -> np.ndarray:
        out = cv2.sepFilter2D(img, cv2.CV_64F, powers[a], powers[b],
                              borderType=cv2.BORDER_CONSTANT)
        return out[ys, xs]

    mom = {(a, b): window_sum(weight, a, b) for a in range(5) for b in range(5 - a)}
    wv = weight * values
    rhs = np.stack([window_sum(wv, a, b) for a, b in terms], -1)
    mats = np.stack([np.stack([mom[(a1 + a2, b1 + b2)] for a2, b2 in terms], -1)
                     for a1, b1 in terms], -2)
    beta = np.linalg.solve(mats + 1e-9 * np.eye(len(terms)), rhs[..., None])[..., 0]
    return beta[:, 0]


def refine_gamma(residual_px: list[np.ndarray], psi: list[np.ndarray],
                 offsets_rad: list[np.ndarray], period_px: list[float], gamma0: float, *,
                 gamma_range: tuple[float, float] = GAMMA_RANGE) -> GammaEstimate:
    """Correct a gamma by the ripple it leaves in smooth parts of the decoded map.

    The residual ``r`` of a map decoded with ``gamma0`` against its local fit
    (:func:`ripple_residuals`) is, where the surface is smooth, the phase error
    left plus noise.  Decoding with another gamma ``g`` instead changes each
    pixel by ``(F_g^-1(psi) - F_gamma0^-1(psi)) period / 2 pi``; the estimate is
    the ``g`` that makes those changes cancel the residuals best (least squares,
    a constant allowed per block).  The local fit absorbs a little of the ripple,
    so a second pass (decode with the result, measure, refine) comes closer.

    Parameters
    ----------
    residual_px : list of (M_b,) arrays
        Per block, residuals at smooth pixels, projector pixels.
    psi : list of (M_b,) arrays
        The block's raw wrapped phase (frames as captured) at those pixels, radians.
    offsets_rad : list of (N_b,) arrays
        The block's phase shifts, radians.
    period_px : list of float
        The block's period, projector pixels.
    gamma0 : float
        The gamma the map was decoded with.
    gamma_range : (float, float)
        Gammas searched.

    Returns
    -------
    GammaEstimate
        ``method="ripple"``, ``score`` the RMS residual left (projector pixels);
        no gamma with fewer than 2000 samples or a best fit at the range's edge.

    Raises
    ------
    ValueError
        For lists or arrays that do not match.
    """
    n = len(residual_px)
    if not (n and len(psi) == n and len(offsets_rad) == n and len(period_px) == n):
        raise ValueError("need one residual, phase, offsets and period per block")
    fine = 1024
    centres = (np.arange(fine) + 0.5) * (2.0 * np.pi / fine)
    blocks = []
    pixels, sum_r2 = 0, 0.0
    for r, p, o, per in zip(residual_px, psi, offsets_rad, period_px, strict=True):
        r = np.asarray(r, np.float64).reshape(-1)
        p = np.asarray(p, np.float64).reshape(-1)
        if r.shape != p.shape:
            raise ValueError(f"residuals {r.shape} and phases {p.shape} differ")
        off = _offsets(o)
        # Per phase bin: count and sum of residuals (the score needs no more).
        idx = (np.mod(p, 2.0 * np.pi) * (fine / (2.0 * np.pi))).astype(np.int64).clip(0, fine - 1)
        n = np.bincount(idx, minlength=fine).astype(np.float64)
        sr = np.bincount(idx, weights=r, minlength=fine)
        blocks.append((n, sr, off, float(per), compensate_phase(centres, gamma0, off)))
        pixels += r.size
        sum_r2 += float(np.sum((r - r.mean()) ** 2))
    if pixels < _MIN_PIXELS:
        return GammaEstimate(None, "ripple", pixels, reason=f"only {pixels} smooth pixels")

    def score(g: float) -> float:
        total = sum_r2
        for n, sr, off, per, base in blocks:
            try:
                d = compensate_phase(centres, g, off) - base
            except ValueError:
                return math.nan
            d = (np.mod(d + np.pi, 2.0 * np.pi) - np.pi) * (per / (2.0 * np.pi))
            count = n.sum()
            # sum (r + d - mean)^2 = sum (r - r_mean)^2 + sum over bins of the cross terms.
            mean_r = sr.sum() / count
            mean_d = float(n @ d) / count
            total += 2.0 * float(d @ sr) - 2.0 * count * mean_r * mean_d
            total += float(n @ (d * d)) - count * mean_d ** 2
        return math.sqrt(max(total, 0.0) / pixels)

    g, s, edge = _search(score, *gamma_range)
    if edge or not math.isfinite(g):
        return GammaEstimate(None, "ripple", pixels, s,
                             reason=f"best fit at the edge of {gamma_range[0]}-{gamma_range[1]}")
    return GammaEstimate(g, "ripple", pixels, s)


def compensate_phase_map(psi: np.ndarray, contrast: np.ndarray,
                         nodes: tuple[tuple[float, float], ...],
                         offsets_rad: np.ndarray) -> np.ndarray:
    """:func:`compensate_phase` with a gamma per pixel, piecewise linear in a contrast.

    Parameters
    ----------
    psi : array
        Decoded wrapped phase, radians.
    contrast : array of the shape of ``psi``
        Each pixel's fringe contrast (see :attr:`GammaEstimate.by_contrast`).
    nodes : tuple of (float, float)
        ``(contrast, gamma)``, contrast increasing (at least one node).
    offsets_rad : (N,) array
        The block's phase shifts, radians.

    Returns
    -------
    array of the shape of ``psi``
        The phase compensated by each pixel's gamma (blended between the two
        nearest nodes' compensations), ``[0, 2 pi)``, radians; float32 for
        float32 ``psi``.

    Raises
    ------
    ValueError
        For shapes that differ, no nodes, or a node's gamma as in :func:`compensate_phase`.
    """
    psi = np.asarray(psi)
    contrast = np.asarray(contrast)
    if psi.shape != contrast.shape or not nodes:
        raise ValueError(f"psi {psi.shape} and contrast {contrast.shape} must match, and "
                         "nodes be given")
    if len(nodes) == 1:
        return compensate_phase(psi, nodes[0][1], offsets_rad)
    xs = np.array([c for c, _ in nodes], np.float64)
    pos = np.interp(np.nan_to_num(contrast.astype(np.float64)), xs, np.arange(xs.size))
    first = compensate_phase(psi, nodes[0][1], offsets_rad)
    dtype = first.dtype
    two_pi = dtype.type(2.0 * np.pi)
    half = dtype.type(np.pi)
    acc = np.zeros(psi.shape, dtype)
    for k in range(1, len(nodes)):
        # The weight of node k: a hat function over the node positions.
        w = np.clip(1.0 - np.abs(pos - k), 0.0, 1.0).astype(dtype)
        d = compensate_phase(psi, nodes[k][1], offsets_rad) - first
        acc += w * (np.mod(d + half, two_pi) - half)
    return np.mod(first + acc, two_pi)


def refine_by_contrast(residual_px: list[np.ndarray], psi: list[np.ndarray],
                       contrast: list[np.ndarray], offsets_rad: list[np.ndarray],
                       period_px: list[float], gamma0: float, estimate: GammaEstimate, *,
                       classes: int = 4,
                       min_gain: float = 0.05, min_pixels: int = 5000) -> GammaEstimate:
    """Let the gamma vary with the fringe contrast where one gamma does not fit all pixels.

    The smooth pixels are split into ``classes`` contrast quantiles and
    :func:`refine_gamma` fits each from ``estimate.gamma``; the per-contrast
    gamma is kept only when it lowers the residual sum of squares by
    ``min_gain`` (a share) or more.

    Parameters
    ----------
    residual_px, psi, offsets_rad, period_px, gamma0
        As for :func:`refine_gamma` (the residuals of a map decoded with ``gamma0``).
    contrast : list of (M_b,) arrays
        Each sample's fringe contrast.
    estimate : GammaEstimate
        The single gamma :func:`refine_gamma` found from these residuals
        (``gamma`` set, ``score`` its RMS residual).
    classes : int
        Contrast classes.
    min_gain : float
        Least share of the residual sum of squares the classes must remove.
    min_pixels : int
        Least samples per class.

    Returns
    -------
    GammaEstimate
        ``estimate`` with ``by_contrast`` set, ``score`` the classes' RMS; or
        ``estimate`` unchanged.
    """
    if estimate.gamma is None or not math.isfinite(estimate.score):
        return estimate
    c_all = np.concatenate([np.asarray(c, np.float64).reshape(-1) for c in contrast])
    if c_all.size < classes * min_pixels or classes < 2:
        return estimate
    edges = np.quantile(c_all, np.linspace(0.0, 1.0, classes + 1))
    nodes, sse, count = [], 0.0, 0
    for k in range(classes):
        hi_edge = edges[k + 1] if k < classes - 1 else np.inf
        picks = [(np.asarray(c) >= edges[k]) & (np.asarray(c) < hi_edge) for c in contrast]
        if sum(int(p.sum()) for p in picks) < min_pixels:
            return estimate
        est = refine_gamma([np.asarray(r)[p] for r, p in zip(residual_px, picks, strict=True)],
                           [np.asarray(q)[p] for q, p in zip(psi, picks, strict=True)],
                           offsets_rad, period_px, gamma0)
        if est.gamma is None:
            return estimate
        nodes.append((float(np.median(c_all[(c_all >= edges[k]) & (c_all < hi_edge)])),
                      est.gamma))
        sse += est.score ** 2 * est.pixels
        count += est.pixels
    if sse > (1.0 - min_gain) * estimate.score ** 2 * count:
        return estimate
    return GammaEstimate(estimate.gamma, estimate.method, estimate.pixels,
                         math.sqrt(sse / count), by_contrast=tuple(nodes))


class _NotMeasured(ValueError):
    def __init__(self, why: str, pixels: int = 0, window: int = 0) -> None:
        super().__init__(why)
        self.pixels = pixels
        self.window = window


def ripple_residuals(coord: np.ndarray, mask: np.ndarray, period_px: float, steps: int, *,
                     window: int | None = None, min_share: float = 0.95,
                     max_pixels: int = 200_000, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Residuals of a local quadratic fit of a coordinate map at its smooth valid pixels.

    See :func:`measure_ripple` for the parameters.

    Returns
    -------
    ys, xs : (M,) int arrays
        The pixels measured (outliers dropped).
    resid : (M,) float64 array
        Coordinate minus the local fit there, projector pixels.
    window : int
        Window side used, camera pixels.

    Raises
    ------
    ValueError
        For arrays of different shapes, or a period or steps out of range.
    """
    coord = np.asarray(coord, np.float64)
    mask = np.asarray(mask, bool)
    if coord.ndim != 2 or coord.shape != mask.shape:
        raise ValueError(f"coord and mask must be the same (H, W), got {coord.shape}, "
                         f"{mask.shape}")
    if not (period_px >= 2.0 and steps >= 3):
        raise ValueError(f"period_px >= 2 and steps >= 3 needed, got {period_px}, {steps}")
    valid = mask & np.isfinite(coord)
    if window is None:
        g = np.hypot(np.diff(coord, axis=1)[:-1, :], np.diff(coord, axis=0)[:, :-1])
        g = g[np.isfinite(g) & (g < 0.25 * period_px)]
        if g.size < _MIN_PIXELS:
            raise _NotMeasured("too few valid neighbours")
        ripple_cam = (period_px / steps) / max(float(np.median(g)), 1e-6)
        window = max(15, round(2.5 * ripple_cam))
    step = max(1, int(window) // 15)  # 6+ samples a ripple period, far less work
    if step > 1:
        half = max(2, (int(window) // step) // 2)
        ys, xs, r, w = ripple_residuals(np.where(valid, coord, np.nan)[::step, ::step],
                                        valid[::step, ::step], period_px, steps,
                                        window=2 * half + 1, min_share=min_share,
                                        max_pixels=max_pixels, seed=seed)
        return ys * step, xs * step, r, w * step
    half = max(2, int(window) // 2)
    window = 2 * half + 1
    weight = valid.astype(np.float64)
    # Fit relative to a smooth offset, so the window sums stay well conditioned.
    base = float(np.median(coord[valid])) if valid.any() else 0.0
    values = np.where(valid, coord - base, 0.0)
    share = cv2.boxFilter(weight, cv2.CV_64F, (window, window), normalize=True,
                          borderType=cv2.BORDER_CONSTANT)
    pick = valid & (share >= min_share)
    ys, xs = np.nonzero(pick)
    if ys.size < _MIN_PIXELS:
        raise _NotMeasured(f"only {ys.size} smooth valid pixels", int(ys.size), window)
    if ys.size > max_pixels:
        keep = np.random.default_rng(seed).choice(ys.size, max_pixels, replace=False)
        ys, xs = ys[keep], xs[keep]
    resid = values[ys, xs] - _local_fit_centre(values, weight, half, ys, xs)
    med = np.median(resid)
    mad = 1.4826 * np.median(np.abs(resid - med))
    ok = np.abs(resid - med) <= 6.0 * max(mad, 1e-6)
    if np.count_nonzero(ok) < _MIN_PIXELS:
        raise _NotMeasured("too many outliers", int(np.count_nonzero(ok)), window)
    return ys[ok], xs[ok], resid[ok], window


def measure_ripple(coord: np.ndarray, mask: np.ndarray, period_px: float, steps: int, *,
                   window: int | None = None, min_share: float = 0.95,
                   max_pixels: int = 200_000, seed: int = 0) -> RippleMeasure:
    """Ripple of a decoded projector-coordinate map on all its smooth valid pixels.

    Each pixel whose square window is at least ``min_share`` valid is compared
    with a least-squares quadratic in the window's camera coordinates; the
    residuals beyond six robust standard deviations (edges, wrong periods) are
    dropped.  The rest give the RMS and, regressed on ``cos(N psi)`` and
    ``sin(N psi)`` with ``psi = 2 pi u / period_px``, the ripple amplitude.

    Parameters
    ----------
    coord : (H, W) array
        Projector coordinate (column or row), projector pixels; NaN where invalid.
    mask : (H, W) bool array
        Valid pixels.
    period_px : float
        Period of the finest fringe that made ``coord``, projector pixels.
    steps : int
        Its number of phase steps N (the ripple is at N times the fringe frequency).
    window : int or None
        Window side, camera pixels (odd); None: 2.5 ripple periods at the map's
        median gradient, at least 15.  A window of 30+ pixels is measured on
        every ``window // 15``-th pixel (6+ per ripple period), for speed.
    min_share : float
        Least share of valid pixels in a measured pixel's window.
    max_pixels : int
        At most this many pixels are measured (an even random sample).
    seed : int
        Of that sample.

    Returns
    -------
    RippleMeasure
        NaN numbers and a ``reason`` when too few pixels are smooth and valid.

    Raises
    ------
    ValueError
        For arrays of different shapes, or a period or steps out of range.
    """
    try:
        ys, xs, r, window = ripple_residuals(coord, mask, period_px, steps, window=window,
                                             min_share=min_share, max_pixels=max_pixels,
                                             seed=seed)
    except _NotMeasured as exc:
        return RippleMeasure(*(4 * [math.nan]), exc.pixels, exc.window, str(exc))
    r = r - np.mean(r)
    psi = 2.0 * np.pi * np.asarray(coord, np.float64)[ys, xs] / period_px
    basis = np.stack([np.cos(steps * psi), np.sin(steps * psi), np.ones_like(psi)], -1)
    coef = np.linalg.lstsq(basis, r, rcond=None)[0]
    rms = float(np.sqrt(np.mean(r ** 2)))
    amp = float(np.hypot(coef[0], coef[1]))
    to_rad = 2.0 * np.pi / period_px
    return RippleMeasure(rms, amp, rms * to_rad, amp * to_rad, int(r.size), window)
