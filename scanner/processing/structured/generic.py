"""Decoding any :class:`~scanner.processing.structured.sequence.PatternSequence`.

Per projector axis that the sequence codes:

1. **Gray code** (if the axis has a Gray block): each bit from its pattern
   against its inverse, or -- without inverses -- against the midpoint of the
   white and black frames; the code gives a cell and the cell's centre a
   coarse coordinate (``ambiguous`` where a bit is too close to call).
2. **Phase** (each phase block): the wrapped phase of the N-step shift,
   ``phi = atan2(sum I_k sin d_k, sum I_k cos d_k)`` for frames
   ``I_k = A + B cos(phi - d_k)``, and its modulation ``B`` (``low_contrast``
   below the threshold).
   **Projector gamma** (``gamma``): fringes shown through a gamma are not
   sinusoids and their phase ripples at N times the fringe frequency
   (:mod:`~scanner.processing.structured.gamma`).  By default the gamma is
   estimated from the capture -- from the spread of the fine blocks' wrapped
   phases (or, without a block of 4+ periods, from the fringes against the
   white and black frames), then corrected once by the ripple it leaves in the
   smooth parts of the decoded maps (one decode more), with a gamma per
   fringe-contrast class where that fits the ripple clearly better (fringes
   blurred by light scattered inside a material are less distorted) -- and
   each block's phase is mapped through the inverse of the distortion it
   causes.  A gamma
   that moves the phase by less than 2 mrad is left alone, so a sinusoidal
   capture decodes as without compensation.
3. **Unwrapping**, coarse to fine: the coarse coordinate comes from the Gray
   code or from a phase block whose period spans the whole axis (absolute);
   each finer phase block then picks its period number ``k`` so that
   ``(k + phi / 2 pi) P`` is nearest the coarser estimate (temporal,
   multi-frequency unwrapping).  A fine coordinate more than
   ``max_unwrap`` periods from the estimate is ``unwrap``: the two disagree.
   Without a coarse cue a phase block alone cannot be unwrapped (``unwrap``).

The result is a :class:`~scanner.processing.structured.common.DecodeResult`;
an axis the sequence does not code is NaN, and ``mask`` then needs only the
coded axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from scanner.errors import InputError
from scanner.processing.structured.common import (
    DecodeResult,
    attribute_reasons,
    check_thresholds,
    grey_planes,
)
from scanner.processing.structured.gamma import (
    GammaEstimate,
    compensate_phase,
    compensate_phase_map,
    estimate_gamma_flats,
    estimate_gamma_phase,
    peak_phase_error,
    refine_by_contrast,
    refine_gamma,
    ripple_residuals,
)
from scanner.processing.structured.sequence import GrayBlock, PatternSequence, PhaseBlock

__all__ = ["decode_sequence", "decode_sequence_gamma", "estimate_sequence_gamma"]

#: A phase block must span this many periods of the projector for the phase-spread estimate.
_MIN_PERIODS = 4
#: Least peak phase error (radians) of a gamma worth compensating.
_MIN_ERROR = 2e-3


def _inverse_gray(code: np.ndarray, bits: int) -> np.ndarray:
    """Binary value of Gray codes (int64 array)."""
    value = code.copy()
    shift = 1
    while shift < bits:
        value ^= value >> shift
        shift <<= 1
    return value


def _grey_frames(images: Sequence[np.ndarray], sequence: PatternSequence
                 ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The frames as float32 8-bit levels, and the white and black (or max and min) frames."""
    planes, scale = grey_planes(images, sequence.n_frames,
                                f"sequence {sequence.name!r} has {sequence.n_frames} frames")
    grey = [np.asarray(p, np.float32) / np.float32(scale) for p in planes]
    roles = sequence.roles()
    whites = [grey[k] for k, r in enumerate(roles) if r.kind == "white"]
    blacks = [grey[k] for k, r in enumerate(roles) if r.kind == "black"]
    if whites and blacks:
        return grey, whites[0], blacks[0]
    stack = np.stack(grey)
    return (grey, whites[0] if whites else stack.max(axis=0),
            blacks[0] if blacks else stack.min(axis=0))


def _gamma_samples(grey: list[np.ndarray], hi: np.ndarray, lo: np.ndarray,
                   sequence: PatternSequence, shadow_threshold: float, min_modulation: float,
                   max_samples: int) -> list[tuple[PhaseBlock, np.ndarray, np.ndarray,
                                                   np.ndarray]]:
    """Per phase block: (block, offsets, wrapped phase, normalised frames) at lit pixels."""
    lit = (hi - lo) >= shadow_threshold
    out = []
    rng = np.random.default_rng(0)
    for i, b in enumerate(sequence.frames):
        if not isinstance(b, PhaseBlock):
            continue
        off = b.offsets_rad()
        frames = np.stack([grey[k] for k in sequence.frames_of(i)])
        s = np.tensordot(np.sin(off).astype(np.float32), frames, 1)
        c = np.tensordot(np.cos(off).astype(np.float32), frames, 1)
        good = lit & ((2.0 / b.steps) * np.hypot(s, c) >= min_modulation)
        ys, xs = np.nonzero(good)
        if ys.size > max_samples:
            keep = np.sort(rng.choice(ys.size, max_samples, replace=False))
            ys, xs = ys[keep], xs[keep]
        psi = np.arctan2(s[ys, xs], c[ys, xs]).astype(np.float64)
        span = np.maximum(hi[ys, xs] - lo[ys, xs], 1e-3)
        norm = (frames[:, ys, xs] - lo[ys, xs]) / span
        out.append((b, off, psi, norm.astype(np.float64)))
    return out


def estimate_sequence_gamma(images: Sequence[np.ndarray], sequence: PatternSequence, *,
                            method: str = "auto", shadow_threshold: float = 10.0,
                            min_modulation: float = 4.0,
                            max_samples: int = 50_000) -> GammaEstimate:
    """The display gamma of a capture of ``sequence``, from its phase blocks.

    Parameters
    ----------
    images : sequence of (H, W) or (H, W, 3) arrays
        The capture, as for :func:`decode_sequence`.
    sequence : PatternSequence
        What each frame shows; it needs a phase block.
    method : str
        ``"phase"``: the spread of the wrapped phases
        (:func:`~scanner.processing.structured.gamma.estimate_gamma_phase`), on the
        blocks of at least 4 periods across the projector; ``"flats"``: the
        intensities against the white and black frames
        (:func:`~scanner.processing.structured.gamma.estimate_gamma_flats`);
        ``"auto"``: ``"phase"``, or ``"flats"`` where no block is fine enough.
    shadow_threshold, min_modulation : float
        Pixels used: lit and with fringes, as in :func:`decode_sequence`, 8-bit levels.
    max_samples : int
        At most this many pixels per block (an even random sample).

    Returns
    -------
    GammaEstimate
        No gamma, with the reason, for a sequence without phase blocks (or,
        for ``"flats"``, without white and black frames) or too few lit pixels.

    Raises
    ------
    InputError
        For a wrong number of frames, bad images or an unknown method.
    """
    if method not in ("auto", "phase", "flats"):
        raise InputError(f"gamma estimation method must be auto, phase or flats, got "
                         f"{method!r}")
    grey, hi, lo = _grey_frames(images, sequence)
    return _estimate(grey, hi, lo, sequence, method, shadow_threshold, min_modulation,
                     max_samples)


def _estimate(grey: list[np.ndarray], hi: np.ndarray, lo: np.ndarray,
              sequence: PatternSequence, method: str, shadow_threshold: float,
              min_modulation: float, max_samples: int) -> GammaEstimate:
    samples = _gamma_samples(grey, hi, lo, sequence, shadow_threshold, min_modulation,
                             max_samples)
    if not samples:
        return GammaEstimate(None, method, reason="the sequence has no phase block")
    kinds = {r.kind for r in sequence.roles()}
    fine = [(b, off, psi) for b, off, psi, _ in samples
            if (sequence.projector[0] if b.axis == "x" else sequence.projector[1])
            >= _MIN_PERIODS * b.period_px]
    if method == "phase" or (method == "auto" and fine):
        if not fine:
            return GammaEstimate(None, "phase", reason=f"no phase block of {_MIN_PERIODS}+ "
                                                       "periods across the projector")
        return estimate_gamma_phase([p for _, _, p in fine], [o for _, o, _ in fine])
    if not {"white", "black"} <= kinds:
        return GammaEstimate(None, "flats", reason="the sequence has no white and black frames")
    return estimate_gamma_flats([n for *_, n in samples], [o for _, o, _, _ in samples])


def _resolve_gamma(gamma: float | str | None, grey: list[np.ndarray], hi: np.ndarray,
                   lo: np.ndarray, sequence: PatternSequence, shadow_threshold: float,
                   min_modulation: float) -> GammaEstimate:
    """The first gamma (``gamma`` None: none, and why) for ``decode_sequence``."""
    if gamma is None or (isinstance(gamma, str) and gamma == "none"):
        return GammaEstimate(None, "none", reason="off")
    blocks = [b for b in sequence.frames if isinstance(b, PhaseBlock)]
    if isinstance(gamma, str):
        if gamma not in ("auto", "phase", "flats"):
            raise InputError(f"gamma must be auto, phase, flats, none or a number, got "
                             f"{gamma!r}")
        if not blocks:
            return GammaEstimate(None, gamma, reason="the sequence has no phase block")
        est = _estimate(grey, hi, lo, sequence, gamma, shadow_threshold, min_modulation,
                        50_000)
        if est.gamma is None:
            return est
    else:
        value = float(gamma)
        if not (math.isfinite(value) and 0.1 <= value <= 10.0):
            raise InputError(f"gamma must be 0.1-10, got {gamma!r}")
        est = GammaEstimate(value, "given")
    return est


def decode_sequence(images: Sequence[np.ndarray], sequence: PatternSequence, *,
                    shadow_threshold: float = 10.0, contrast_threshold: float = 4.0,
                    min_modulation: float = 4.0, max_unwrap: float = 0.35,
                    gamma: float | str | None = "auto") -> DecodeResult:
    """Camera-to-projector maps of a capture of ``sequence``.

    Parameters
    ----------
    images : sequence of (H, W) or (H, W, 3) arrays
        The capture, ``sequence.n_frames`` frames in order (uint8, uint16 or float).
    sequence : PatternSequence
        What each frame shows.
    shadow_threshold : float
        Least white - black (or, without flat frames, the frames' range), 8-bit
        levels, of a lit pixel.
    contrast_threshold : float
        Least |pattern - inverse| (without inverses: twice |pattern - midpoint|)
        of a Gray bit, 8-bit levels.
    min_modulation : float
        Least fringe amplitude ``B``, 8-bit levels.
    max_unwrap : float
        Largest distance, in periods of the finer block, between an unwrapped
        coordinate and the coarser estimate before the pixel is ``unwrap``.
    gamma : float, str or None
        Gamma of the phase blocks' fringes as captured: the exponent of the
        light seen against the sinusoid meant (the patterns' own
        ``PhaseBlock.gamma`` times the display's): ``"auto"`` estimates it
        (see the module docstring) and compensates it where it matters;
        ``"phase"`` or ``"flats"``: that first estimate, then the same; a
        number 0.1-10: that gamma; None or ``"none"``: no compensation.
        Sequences without phase blocks ignore it.

    Returns
    -------
    DecodeResult
        ``proj_x``, ``proj_y`` in projector pixels (centres at integers).

    Raises
    ------
    InputError
        For a wrong number of frames, bad images, thresholds or ``gamma``.
    """
    return decode_sequence_gamma(images, sequence, shadow_threshold=shadow_threshold,
                                 contrast_threshold=contrast_threshold,
                                 min_modulation=min_modulation, max_unwrap=max_unwrap,
                                 gamma=gamma)[0]


def decode_sequence_gamma(images: Sequence[np.ndarray], sequence: PatternSequence, *,
                          shadow_threshold: float = 10.0, contrast_threshold: float = 4.0,
                          min_modulation: float = 4.0, max_unwrap: float = 0.35,
                          gamma: float | str | None = "auto", refine: int = 1,
                          by_contrast: bool = True) -> tuple[DecodeResult, GammaEstimate]:
    """:func:`decode_sequence`, and the display gamma it compensated.

    Parameters
    ----------
    images, sequence, shadow_threshold, contrast_threshold, min_modulation, max_unwrap, gamma
        As for :func:`decode_sequence`.
    refine : int
        With an estimated gamma: passes of :func:`~scanner.processing.structured.gamma.\
refine_gamma` (each one decode more) after the first estimate.
    by_contrast : bool
        Let the refined gamma vary with the fringe contrast
        (:func:`~scanner.processing.structured.gamma.refine_by_contrast`) where
        that lowers the ripple residuals by 5 % or more.

    Returns
    -------
    DecodeResult
        The maps.
    GammaEstimate
        The gamma compensated (``method`` ``"given"``, ``"phase"``, ``"flats"`` or,
        refined, ``"ripple"``); ``gamma`` None where nothing was compensated, with
        the reason (``"off"``, no phase block, an estimate that failed, or one too
        close to 1 to matter, whose value ``score`` then holds).

    Raises
    ------
    InputError
        For a wrong number of frames, bad images, thresholds or ``gamma``.
    """
    check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold,
                     min_modulation=min_modulation)
    grey, hi, lo = _grey_frames(images, sequence)
    est = _resolve_gamma(gamma, grey, hi, lo, sequence, shadow_threshold, min_modulation)
    args = (grey, hi, lo, sequence, shadow_threshold, contrast_threshold, min_modulation,
            max_unwrap)
    if est.gamma is None or est.method == "given":
        if est.gamma is not None and _negligible(est.gamma, sequence):
            return _decode(*args, None), GammaEstimate(
                None, "given", reason=f"gamma {est.gamma:.3f} too close to 1 to matter")
        return _decode(*args, est.gamma), est
    if _negligible(est.gamma, sequence):
        # The first estimates can miss a small distortion (4+ steps): the ripple decides.
        est = GammaEstimate(1.0, est.method, est.pixels, est.score)
    contrast = None
    for _ in range(max(0, int(refine))):
        gamma0 = est.gamma
        better, samples = _refine(_decode(*args, gamma0), grey, sequence, gamma0)
        if better.gamma is None:
            break
        if by_contrast and samples is not None:
            contrast = _contrast(grey, hi, lo, sequence, samples[-1])
            better = refine_by_contrast(
                samples[0], samples[1], [contrast[ys, xs] for ys, xs in samples[4]],
                samples[2], samples[3], gamma0, better)
        converged = abs(math.log(better.gamma / gamma0)) < 1e-3 and not better.by_contrast
        est = better
        if converged:
            break
    assert est.gamma is not None
    if not est.by_contrast and _negligible(est.gamma, sequence):
        return _decode(*args, None), GammaEstimate(
            None, est.method, est.pixels, est.gamma,
            reason=f"gamma {est.gamma:.3f} too close to 1 to matter")
    if est.by_contrast:
        return _decode(*args, est.gamma, (contrast, est.by_contrast)), est
    return _decode(*args, est.gamma), est


def _phase_sums(grey: list[np.ndarray], sequence: PatternSequence,
                block: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """A phase block's frames and ``sum I_k sin d_k``, ``sum I_k cos d_k`` ((H, W) float32)."""
    b = sequence.frames[block]
    assert isinstance(b, PhaseBlock)
    frames = [grey[k] for k in sequence.frames_of(block)]
    off = b.offsets_rad()
    s = sum(f * np.float32(np.sin(d)) for f, d in zip(frames, off, strict=True))
    c = sum(f * np.float32(np.cos(d)) for f, d in zip(frames, off, strict=True))
    return frames, s, c


def _contrast(grey: list[np.ndarray], hi: np.ndarray, lo: np.ndarray,
              sequence: PatternSequence, window: int) -> np.ndarray:
    """(H, W) float32 fringe contrast: mean modulation of the phase blocks over white - black,
    each averaged over a ``window``-sided square (so that it does not ripple with the phase)."""
    total = np.zeros(grey[0].shape, np.float32)
    blocks = [i for i, b in enumerate(sequence.frames) if isinstance(b, PhaseBlock)]
    for i in blocks:
        b = sequence.frames[i]
        assert isinstance(b, PhaseBlock)
        _, s, c = _phase_sums(grey, sequence, i)
        total += np.float32(2.0 / b.steps) * np.hypot(s, c)
    k = (max(3, int(window)) // 2) * 2 + 1
    mod = cv2.boxFilter(total / np.float32(len(blocks)), -1, (k, k))
    span = cv2.boxFilter(np.maximum(hi - lo, np.float32(1e-3)), -1, (k, k))
    return (mod / span).astype(np.float32)


def _negligible(gamma: float, sequence: PatternSequence) -> bool:
    """Whether ``gamma`` moves no phase block's phase by ``_MIN_ERROR`` or more."""
    return all(peak_phase_error(gamma, b.offsets_rad()) < _MIN_ERROR
               for b in sequence.frames if isinstance(b, PhaseBlock))


def _refine(result: DecodeResult, grey: list[np.ndarray], sequence: PatternSequence,
            gamma0: float) -> tuple[GammaEstimate, tuple | None]:
    """A better gamma from the ripple of the maps decoded with ``gamma0`` (finest blocks);
    and its samples (residuals, phases, offsets, periods, pixels, largest window)."""
    res, psis, offs, periods, where, windows = [], [], [], [], [], []
    for axis, coord in (("x", result.proj_x), ("y", result.proj_y)):
        blocks = [i for i, b in enumerate(sequence.frames)
                  if isinstance(b, PhaseBlock) and b.axis == axis]
        if not blocks or not np.isfinite(coord).any():
            continue
        i = min(blocks, key=lambda k: sequence.frames[k].period_px)
        b = sequence.frames[i]
        assert isinstance(b, PhaseBlock)
        try:
            ys, xs, r, window = ripple_residuals(coord, result.mask, b.period_px, b.steps,
                                                 max_pixels=50_000)
        except ValueError:
            continue
        if ys.size == 0:
            continue
        off = b.offsets_rad()
        frames = np.stack([grey[k][ys, xs] for k in sequence.frames_of(i)]).astype(np.float64)
        res.append(r)
        psis.append(np.arctan2(np.sin(off) @ frames, np.cos(off) @ frames))
        offs.append(off)
        periods.append(b.period_px)
        where.append((ys, xs))
        windows.append(window)
    if not res:
        return GammaEstimate(None, "ripple", reason="no smooth part of the maps to measure"), None
    return (refine_gamma(res, psis, offs, periods, gamma0),
            (res, psis, offs, periods, where, max(windows)))


def _decode(grey: list[np.ndarray], hi: np.ndarray, lo: np.ndarray, sequence: PatternSequence,
            shadow_threshold: float, contrast_threshold: float, min_modulation: float,
            max_unwrap: float, display_gamma: float | None,
            by_contrast: tuple[np.ndarray, tuple[tuple[float, float], ...]] | None = None
            ) -> DecodeResult:
    """The maps of a capture in 8-bit levels, the phase compensated for ``display_gamma``
    (or per pixel: ``(contrast map, nodes)``, see :func:`compensate_phase_map`)."""
    shape = grey[0].shape
    flags: dict[str, np.ndarray] = {name: np.zeros(shape, bool) for name in (
        "shadow", "low_contrast", "ambiguous", "unwrap", "out_of_range")}
    flags["shadow"] |= (hi - lo) < shadow_threshold
    mid = 0.5 * (hi + lo)
    confidence = np.ones(shape, np.float32)
    coords: dict[str, np.ndarray] = {}
    for axis in ("x", "y"):
        size = sequence.projector[0] if axis == "x" else sequence.projector[1]
        blocks = [i for i, b in enumerate(sequence.frames)
                  if isinstance(b, GrayBlock | PhaseBlock) and b.axis == axis]
        if not blocks:
            continue
        est: np.ndarray | None = None
        est_slack = 0.0  # how far off the estimate may be by construction (a Gray cell)
        for i in blocks:
            b = sequence.frames[i]
            if not isinstance(b, GrayBlock):
                continue
            frames = sequence.frames_of(i)
            n = b.n_bits(size)
            code = np.zeros(shape, np.int64)
            weakest = np.full(shape, np.inf, np.float32)
            for bit in range(n):
                if b.inverse:
                    diff = grey[frames[2 * bit]] - grey[frames[2 * bit + 1]]
                else:
                    diff = 2.0 * (grey[frames[bit]] - mid)
                weight = (n - 1 - bit) if b.msb_first else bit
                code |= (diff > 0).astype(np.int64) << weight
                weakest = np.minimum(weakest, np.abs(diff))
            flags["ambiguous"] |= weakest < contrast_threshold
            confidence = np.minimum(confidence, np.clip(weakest / np.maximum(hi - lo, 1e-3),
                                                        0, 1))
            cell = _inverse_gray(code, n) - b.offset
            cells = -(-size // b.cell_px)
            flags["out_of_range"] |= (cell < 0) | (cell >= cells)
            est = (cell * b.cell_px + 0.5 * (b.cell_px - 1)).astype(np.float64)
            est_slack = 0.5 * b.cell_px
            break  # one Gray code per axis gives the coarse coordinate
        phases = sorted((i for i in blocks if isinstance(sequence.frames[i], PhaseBlock)),
                        key=lambda i: -sequence.frames[i].period_px)
        for i in phases:
            b = sequence.frames[i]
            assert isinstance(b, PhaseBlock)
            frames, s, c = _phase_sums(grey, sequence, i)
            off = b.offsets_rad()
            modulation = (2.0 / b.steps) * np.hypot(s, c)
            offset = sum(frames) / np.float32(b.steps)
            flags["low_contrast"] |= modulation < min_modulation
            confidence = np.minimum(confidence, np.clip(modulation / np.maximum(offset, 1e-3),
                                                        0, 1))
            if by_contrast is not None:
                frac = (compensate_phase_map(np.arctan2(s, c), by_contrast[0], by_contrast[1],
                                             off) / (2.0 * np.pi)).astype(np.float32)
            elif display_gamma is None:
                frac = np.mod(np.arctan2(s, c), 2.0 * np.pi) / (2.0 * np.pi)  # [0, 1)
            else:
                frac = (compensate_phase(np.arctan2(s, c), display_gamma, off)
                        / (2.0 * np.pi)).astype(np.float32)
            period = b.period_px
            if est is None:
                if period >= size:
                    est = frac.astype(np.float64) * period
                    continue
                flags["unwrap"] |= True  # no coarse cue for this axis
                est = frac.astype(np.float64) * period
                continue
            k = np.rint((est - frac * period) / period)
            fine = (k + frac) * period
            # A fine coordinate further from the estimate than its noise (or its Gray
            # cell) allows means the two cues disagree.
            flags["unwrap"] |= np.abs(fine - est) > max(max_unwrap * period, est_slack)
            est = fine
            est_slack = 0.0
        assert est is not None
        flags["out_of_range"] |= (est < -0.5) | (est > size - 0.5)
        coords[axis] = est
    mask, reasons = attribute_reasons(flags, shape)
    if not coords:
        raise InputError(f"sequence {sequence.name!r} codes neither axis")
    proj = {}
    for axis in ("x", "y"):
        if axis in coords:
            proj[axis] = np.where(mask, coords[axis], np.nan).astype(np.float32)
        else:
            proj[axis] = np.full(shape, np.nan, np.float32)
    return DecodeResult(proj_x=proj["x"], proj_y=proj["y"], mask=mask,
                        confidence=np.where(mask, confidence, 0).astype(np.float32),
                        invalid_reasons=reasons, projector_size=sequence.projector,
                        direct=(hi - lo).astype(np.float32),
                        global_light=np.zeros(shape, np.float32))
