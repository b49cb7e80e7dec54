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

from collections.abc import Sequence

import numpy as np

from scanner.errors import InputError
from scanner.processing.structured.common import (
    DecodeResult,
    attribute_reasons,
    check_thresholds,
    grey_planes,
)
from scanner.processing.structured.sequence import GrayBlock, PatternSequence, PhaseBlock

__all__ = ["decode_sequence"]


def _inverse_gray(code: np.ndarray, bits: int) -> np.ndarray:
    """Binary value of Gray codes (int64 array)."""
    value = code.copy()
    shift = 1
    while shift < bits:
        value ^= value >> shift
        shift <<= 1
    return value


def decode_sequence(images: Sequence[np.ndarray], sequence: PatternSequence, *,
                    shadow_threshold: float = 10.0, contrast_threshold: float = 4.0,
                    min_modulation: float = 4.0, max_unwrap: float = 0.35) -> DecodeResult:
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

    Returns
    -------
    DecodeResult
        ``proj_x``, ``proj_y`` in projector pixels (centres at integers).

    Raises
    ------
    InputError
        For a wrong number of frames, bad images or thresholds.
    """
    check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold,
                     min_modulation=min_modulation)
    planes, scale = grey_planes(images, sequence.n_frames,
                                f"sequence {sequence.name!r} has {sequence.n_frames} frames")
    grey = [np.asarray(p, np.float32) / np.float32(scale) for p in planes]
    shape = grey[0].shape
    roles = sequence.roles()
    whites = [grey[k] for k, r in enumerate(roles) if r.kind == "white"]
    blacks = [grey[k] for k, r in enumerate(roles) if r.kind == "black"]
    stack = np.stack(grey)
    hi = whites[0] if whites else stack.max(axis=0)
    lo = blacks[0] if blacks else stack.min(axis=0)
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
            off = b.offsets_rad()
            frames = [grey[k] for k in sequence.frames_of(i)]
            s = sum(f * np.float32(np.sin(d)) for f, d in zip(frames, off, strict=True))
            c = sum(f * np.float32(np.cos(d)) for f, d in zip(frames, off, strict=True))
            modulation = (2.0 / b.steps) * np.hypot(s, c)
            offset = sum(frames) / np.float32(b.steps)
            flags["low_contrast"] |= modulation < min_modulation
            confidence = np.minimum(confidence, np.clip(modulation / np.maximum(offset, 1e-3),
                                                        0, 1))
            frac = np.mod(np.arctan2(s, c), 2.0 * np.pi) / (2.0 * np.pi)  # [0, 1)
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
