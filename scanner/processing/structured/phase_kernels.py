"""Compiled (numba) last pass of Gray-code + phase-shift decoding, identical to numpy.

:class:`~scanner.processing.structured.incremental.IncrementalPhaseDecoder`
works out everything but one axis's Gray code before the capture's last frame;
:func:`unwrap_last` then unwraps that axis and assembles the result maps pixel
by pixel, with the float32 arithmetic of
:func:`~scanner.processing.structured.phase.phase_axis` and
:func:`~scanner.processing.structured.phase.assemble_phase` operation by
operation (float32 operands, Python floats rounded to float32 as numpy does,
float64 only where numpy compares an integer with a Python float), so the maps
are bit-identical.  Without numba, :data:`AVAILABLE` is False.
"""

from __future__ import annotations

import numpy as np

from scanner.processing.jit import njit
from scanner.processing.structured.gray_kernels import binary

__all__ = ["AVAILABLE", "FLAGS", "unwrap_last"]

#: Whether the compiled pass can be used.
AVAILABLE = njit is not None

#: Bits of the ``flags`` of :func:`unwrap_last`: what is known before the last frame
#: (the light model, the other axis, the last axis's own modulation test).
FLAGS = {"shadow": 1, "low_direct": 2, "low": 4, "ambiguous": 8, "indirect": 16,
         "unwrap": 32, "range": 64, "low_last": 128}


def _unwrap_last(gray, margin, indirect, phase, flags, conf_known, t, mult, half_block,
                 offset, period, to_frac, tol, size, proj, mask, conf, reasons):
    f32 = np.float32
    nan, zero = f32(np.nan), f32(0.0)
    mult, half_block, offset = f32(mult), f32(half_block), f32(offset)
    period, to_frac, tol = f32(period), f32(to_frac), f32(tol)
    lo_edge, hi_edge = f32(-0.5), f32(size - 0.5)
    # No branches ('&', '|' and selects, not 'and', 'or', 'if'): the loop vectorises.
    for i in range(gray.shape[0]):
        coarse = f32(binary(gray[i])) * mult + half_block - offset
        frac = phase[i] * to_frac
        x = frac + period * np.rint((coarse - frac) / period)
        amb = margin[i] < t
        ind = indirect[i] != 0
        unwrap = abs(x - coarse) > tol
        out = (x < lo_edge) | (x >= hi_edge)
        fl = flags[i]
        shadow, low_direct, low = (fl & 1) != 0, (fl & 2) != 0, (fl & 128) != 0
        proj[i] = nan if shadow | low_direct | low | amb | ind | unwrap | out else x
        # REASONS order: shadow, low_contrast, ambiguous, indirect, unwrap, out_of_range.
        f1 = low_direct | low | ((fl & 4) != 0)
        f2 = amb | ((fl & 8) != 0)
        f3 = ind | ((fl & 16) != 0)
        f4 = unwrap | ((fl & 32) != 0)
        f5 = out | ((fl & 64) != 0)
        r1 = ~shadow & f1
        above = shadow | f1
        r2 = ~above & f2
        above |= f2
        r3 = ~above & f3
        above |= f3
        r4 = ~above & f4
        above |= f4
        r5 = ~above & f5
        ok = ~(above | f5)
        reasons[0, i], reasons[1, i], reasons[2, i] = shadow, r1, r2
        reasons[3, i], reasons[4, i], reasons[5, i] = r3, r4, r5
        mask[i] = ok
        conf[i] = conf_known[i] if ok else zero


if njit is not None:
    _unwrap_last = njit(cache=True, nogil=True, error_model="numpy")(_unwrap_last)


def unwrap_last(gray: np.ndarray, margin: np.ndarray, indirect: np.ndarray,
                phase: np.ndarray, flags: np.ndarray, conf_known: np.ndarray, *, t: float,
                drop: int, offset: int, period: float, size: int, proj: np.ndarray,
                mask: np.ndarray, conf: np.ndarray, reasons: np.ndarray) -> None:
    """Unwrap the last axis and assemble the maps; all arrays (n,) but ``reasons``.

    Parameters
    ----------
    gray : (n,) uint16 or uint32
        The axis's coarse Gray code (its bits but the ``drop`` finest).
    margin : (n,) planes' dtype
        The smallest ``|p - q|`` over those bits.
    indirect : (n,) bool or uint8
        Pixels whose value tests failed on this axis.
    phase : (n,) float32
        The axis's wrapped phase, radians.
    flags : (n,) uint8
        Bits of :data:`FLAGS`: the light model, the other axis, this axis's
        modulation test.
    conf_known : (n,) float32
        The smaller of the two axes' confidences (neither needs the code).
    t : float
        Contrast threshold, native units.
    drop, offset, period, size
        The spec's coarse drop, the Gray code's offset and size on this axis,
        the fringe period (projector pixels).
    proj, conf : (n,) float32
        Out: this axis's projector coordinate (NaN where invalid), confidence.
    mask : (n,) bool
        Out: valid pixels.
    reasons : (len(REASONS), n) bool
        Out: each invalid pixel under its first reason.
    """
    p = float(period)
    _unwrap_last(gray, margin, indirect, phase, flags, conf_known, float(t), float(2**drop),
                 (2**drop - 1) / 2.0, float(offset), p, p / (2.0 * np.pi),
                 2.0 ** (drop - 1) + p / 8.0, float(size), proj, mask, conf, reasons)
