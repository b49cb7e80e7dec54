"""Compiled (numba) per-pixel passes of Gray-code decoding, identical to the numpy path.

:func:`~scanner.processing.structured.gray.decode_gray` in numpy makes a dozen
full-image temporaries per bit and as many for the light model; here
:func:`decode` goes block by block (2048 pixels): it reads every pattern once
(the Gray-to-binary chain, the margins, the separation extremes), then the
white and black captures (the light model, the value tests of doubtful pixels,
the result maps), with every intermediate block-sized.  The loops are written
for the compiler's vectoriser: selects instead of branches, the planes' narrow
integer types kept (numba's ``min``, ``max`` and arithmetic would widen them to
64 bits), few arrays per loop.
:class:`~scanner.processing.structured.incremental.IncrementalGrayDecoder`
instead adds each bit as it comes (:func:`add_pair`) and assembles the maps in
one pass after the last frame (:func:`assemble`).

The float32 arithmetic is numpy's, operation by operation in the same order
(float32 operands give float32 operations; the few float64 constants are
rounded to float32 first, as numpy does with Python floats), so the maps are
bit-identical.  Integer (uint8, uint16) planes only; without numba,
:data:`AVAILABLE` is False and the numpy path runs.
"""

from __future__ import annotations

import numpy as np

from scanner.processing.jit import njit
from scanner.processing.structured.common import REASONS

__all__ = ["AVAILABLE", "add_pair", "assemble", "binary", "decode", "plane_list",
           "result_buffers"]

#: Whether the compiled passes can be used.
AVAILABLE = njit is not None


# Pixels per block: _codes goes plane by plane over a block, so that each tuple item
# is fetched once per block (numba copies a whole tuple to index it at run time) and the
# per-pixel state stays in the L1 cache.
_BLOCK = 2048


def _codes(pats_x, pats_y, sep, t, off_x, size_x, off_y, size_y, lmax, lmin, flags,
           gmin_x, gmax_x, gmin_y, gmax_y, proj_x, proj_y, conf, start, stop, base):
    # Pixels start .. stop - 1; lmax, lmin, flags and the extremes hold pixel i at i - base.
    top = np.iinfo(lmax.dtype).max
    code = np.empty(_BLOCK, np.uint16)  # up to 16 bits (decode_gray checks)
    binary = np.empty(_BLOCK, np.bool_)
    margin = np.empty(_BLOCK, lmax.dtype)
    for c0 in range(start, stop, _BLOCK):
        c1 = min(c0 + _BLOCK, stop)
        m, b0, b1 = c1 - c0, c0 - base, c1 - base
        # Block views indexed from 0: simple loops the compiler vectorises.
        bmax, bmin, bfl, bconf = lmax[b0:b1], lmin[b0:b1], flags[b0:b1], conf[c0:c1]
        first = sep[0][c0:c1]
        for k in range(m):
            bmax[k] = bmin[k] = first[k]
        for s in range(1, len(sep)):
            plane = sep[s][c0:c1]
            for k in range(m):  # selects, not min/max: no promotion (see _axis_codes)
                v = plane[k]
                bmax[k] = v if v > bmax[k] else bmax[k]
                bmin[k] = v if v < bmin[k] else bmin[k]
        for k in range(m):
            bfl[k] = 0
            bconf[k] = top
        _axis_codes(pats_x, c0, m, t, off_x, size_x, code, binary, margin, gmin_x[b0:b1],
                    gmax_x[b0:b1], proj_x, bfl, bconf)
        _axis_codes(pats_y, c0, m, t, off_y, size_y, code, binary, margin, gmin_y[b0:b1],
                    gmax_y[b0:b1], proj_y, bfl, bconf)


def _axis_codes(pats, c0, m, t, off, size, code, binary, margin, lo, hi, proj_all,
                bfl, bconf):
    # One axis of one block of _codes (a function of its own: the two axes' tuples may
    # differ in length, hence in type); lo, hi are the block's views of the extremes.
    f32 = np.float32
    nan = f32(np.nan)
    top = np.iinfo(lo.dtype).max
    one, zero = code.dtype.type(1), code.dtype.type(0)
    proj = proj_all[c0:c0 + m]
    for k in range(m):
        code[k] = 0
        binary[k] = False
        margin[k] = top
        lo[k] = top
        hi[k] = 0
    for j in range(len(pats) // 2):
        pp, qq = pats[2 * j][c0:c0 + m], pats[2 * j + 1][c0:c0 + m]
        # Selects and the planes' own narrow types (no promotion to int64 as min, max
        # and arithmetic on numba integers do): the compiler packs 16 or 32 pixels
        # per vector, 2.7 times faster.
        for k in range(m):
            p, q = pp[k], qq[k]
            gt = p > q
            big = p if gt else q
            small = q if gt else p
            b = binary[k] ^ gt  # Gray to binary: XOR of the bits down to it
            binary[k] = b
            code[k] = (code[k] << one) | (one if b else zero)
            d = margin.dtype.type(big - small)  # no wrap (big >= small); the narrow type
            margin[k] = d if d < margin[k] else margin[k]
            lo[k] = big if big < lo[k] else lo[k]
            hi[k] = small if small > hi[k] else hi[k]
    end, below, foff = off + size, off != 0, f32(off)
    for k in range(m):  # branch-free ('|', '&', selects): vectorised
        c = code[k]
        amb = margin[k] < t
        bad = (c >= end) | (below & (c < off))
        proj[k] = nan if amb | bad else f32(c) - foff
        bfl[k] |= (1 if amb else 0) | (2 if bad else 0)
        mg = f32(margin[k])
        bconf[k] = mg if mg < bconf[k] else bconf[k]


def _finish(white, black, lmax, lmin, flags, gmin_x, gmax_x, gmin_y, gmax_y,
            pats_x, pats_y, b, t, shadow_t, robust, proj_x, proj_y, mask, conf,
            direct_o, glob_o, reasons, scale, start, stop, base):
    # decode_gray's float32 arithmetic pixel by pixel, in the same order (float32
    # operands give float32 operations; a float64 one is rounded at once, which is
    # exactly float32's result).  On entry proj_x, proj_y hold the codes (NaN where
    # ambiguous or out of range), conf the smaller margin, flags 1 ambiguous, 2 out of range.
    f32 = np.float32
    fb, neg_b = f32(b), f32(-b)
    inv_1b, two_g = f32(1.0 / (1.0 - b)), f32(2.0 / (1.0 - b * b))
    t32, sh32, low32 = f32(t), f32(shadow_t), f32(t / (1.0 - b))
    full0, one_b, sc = f32(max(t, 1e-6) / (1.0 - b)), f32(1.0 - b), f32(scale)
    zero, one, nan = f32(0.0), f32(1.0), f32(np.nan)
    nx, ny = len(pats_x) // 2, len(pats_y) // 2
    # Per block: the light model and the assembly in branch-free loops over block views
    # (few arrays each: the compiler then vectorises them); between them the value tests,
    # pixel by pixel, of the few doubtful pixels the extremes over the bits do not settle.
    # State per pixel: 1 shadow, 2 low contrast, 4 / 8 test the column / row bits,
    # 16 / 32 a test failed.
    state = np.empty(_BLOCK, np.uint8)
    sure_hi, sure_lo = np.empty(_BLOCK, np.float32), np.empty(_BLOCK, np.float32)
    direct, glob = np.empty(_BLOCK, np.float32), np.empty(_BLOCK, np.float32)
    for c0 in range(start, stop, _BLOCK):
        c1 = min(c0 + _BLOCK, stop)
        m, b0, b1 = c1 - c0, c0 - base, c1 - base
        wh, bl, hi_, lo_ = white[c0:c1], black[c0:c1], lmax[b0:b1], lmin[b0:b1]
        ax, bx, ay, by = gmin_x[b0:b1], gmax_x[b0:b1], gmin_y[b0:b1], gmax_y[b0:b1]
        for k in range(m):
            w, kk = f32(wh[k]), f32(bl[k])
            # With b = 0 the black-ratio terms are exact no-ops (x * -0 + k = k, x * 1 = x,
            # g - 0 = g): computed anyway, so that the loop has no branch.
            a = f32(f32(w * neg_b) + kk) * inv_1b
            hi = max(f32(hi_[k]) - a, zero)
            g = max(f32(lo_[k]) - a, zero)
            d = (hi - g) * inv_1b
            g = max(g - hi * fb, zero) * two_g
            shadow = (w - kk) < sh32
            low = robust & (d < low32)
            doubt = robust & ~(shadow | low) & (d <= g)
            s_hi = a + fb * d + g + t32
            s_lo = a + d + fb * g - t32
            # An integer compares with a float32 exactly in float32 (below 2**24).
            test_x = doubt & (f32(ax[k]) < s_hi) & (f32(bx[k]) > s_lo)
            test_y = doubt & (f32(ay[k]) < s_hi) & (f32(by[k]) > s_lo)
            state[k] = ((1 if shadow else 0) | (2 if low else 0) | (4 if test_x else 0)
                        | (8 if test_y else 0))
            sure_hi[k], sure_lo[k], direct[k], glob[k] = s_hi, s_lo, d, g
        for k in range(m):
            st = state[k]
            if st & 12 == 0:
                continue
            i, s_hi, s_lo = c0 + k, sure_hi[k], sure_lo[k]
            # The finest bits are the most often undecided: they go first.
            if st & 4:
                for j in range(nx - 1, -1, -1):
                    p, q = pats_x[2 * j][i], pats_x[2 * j + 1][i]
                    if max(p, q) < s_hi and min(p, q) > s_lo:
                        st |= 16
                        break
            if st & 8:
                for j in range(ny - 1, -1, -1):
                    p, q = pats_y[2 * j][i], pats_y[2 * j + 1][i]
                    if max(p, q) < s_hi and min(p, q) > s_lo:
                        st |= 32
                        break
            state[k] = st
        fl, mk = flags[b0:b1], mask[c0:c1]
        r0, r1, r2 = reasons[0, c0:c1], reasons[1, c0:c1], reasons[2, c0:c1]
        r3, r5 = reasons[3, c0:c1], reasons[5, c0:c1]
        for k in range(m):
            st, f = state[k], fl[k]
            shadow, low, ind = (st & 1) != 0, (st & 2) != 0, (st & 48) != 0
            amb, bad = (f & 1) != 0, (f & 2) != 0
            common = shadow | low
            # REASONS order: shadow, low_contrast, ambiguous, indirect, unwrap, out_of_range.
            r0[k], r1[k], r2[k] = shadow, ~shadow & low, ~common & amb
            r3[k], r5[k] = ~(common | amb) & ind, ~(common | amb | ind) & bad
            mk[k] = ~(common | amb | ind | bad)
        px, py, cf = proj_x[c0:c1], proj_y[c0:c1], conf[c0:c1]
        for k in range(m):
            st = state[k]
            px[k] = nan if (st & 19) != 0 else px[k]  # shadow, low or a column test failed
            py[k] = nan if (st & 35) != 0 else py[k]
            cf[k] = min(cf[k] / (max(direct[k], full0) * one_b), one) if mk[k] else zero
        do, go = direct_o[c0:c1], glob_o[c0:c1]
        for k in range(m):
            do[k], go[k] = direct[k] / sc, glob[k] / sc  # x / 1 = x


def _decode(pats_x, pats_y, sep, white, black, t, off_x, size_x, off_y, size_y, b, shadow_t,
            robust, proj_x, proj_y, mask, conf, direct_o, glob_o, reasons, scale):
    # _codes then _finish, block by block: the intermediates stay block-sized, in cache,
    # and are never allocated (nor their pages faulted) at the image's size.
    dtype = white.dtype
    lmax, lmin = np.empty(_BLOCK, dtype), np.empty(_BLOCK, dtype)
    gmin_x, gmax_x = np.empty(_BLOCK, dtype), np.empty(_BLOCK, dtype)
    gmin_y, gmax_y = np.empty(_BLOCK, dtype), np.empty(_BLOCK, dtype)
    flags = np.empty(_BLOCK, np.uint8)
    n = white.shape[0]
    for c0 in range(0, n, _BLOCK):
        c1 = min(c0 + _BLOCK, n)
        _codes(pats_x, pats_y, sep, t, off_x, size_x, off_y, size_y, lmax, lmin, flags,
               gmin_x, gmax_x, gmin_y, gmax_y, proj_x, proj_y, conf, c0, c1, c0)
        _finish(white, black, lmax, lmin, flags, gmin_x, gmax_x, gmin_y, gmax_y, pats_x,
                pats_y, b, t, shadow_t, robust, proj_x, proj_y, mask, conf, direct_o, glob_o,
                reasons, scale, c0, c1, c0)


def _binary(gray):
    # Gray to binary: each bit the XOR of the Gray bits down to it (a prefix XOR).
    c = np.int64(gray)
    s = 1
    while s < 32:
        c ^= c >> s
        s += s
    return c


def _add_pair(p, q, bit, gray, margin):
    # One bit of one axis in any order: its Gray bit set in place, the margin lowered.
    zero = gray.dtype.type(0)
    for i in range(p.shape[0]):  # selects in the narrow types: vectorised (see _axis_codes)
        a, b = p[i], q[i]
        gt = a > b
        gray[i] |= bit if gt else zero
        d = margin.dtype.type((a - b) if gt else (b - a))
        margin[i] = d if d < margin[i] else margin[i]


def _assemble(gray_x, gray_y, margin_x, margin_y, shadow, low, direct, indirect, t,
              off_x, size_x, off_y, size_y, b, proj_x, proj_y, mask, conf, reasons):
    # assemble_gray's arithmetic pixel by pixel, in the same order (see _finish).  No
    # branches ('&', '|' and selects, not 'and', 'or', 'if'), so that the loop vectorises.
    f32 = np.float32
    nan, zero, one = f32(np.nan), f32(0.0), f32(1.0)
    full0, one_b = f32(max(t, 1e-6) / (1.0 - b)), f32(1.0 - b)
    fx, fy = f32(off_x), f32(off_y)
    end_x, end_y, below_x, below_y = off_x + size_x, off_y + size_y, off_x != 0, off_y != 0
    for i in range(gray_x.shape[0]):
        cx, cy = _binary(gray_x[i]), _binary(gray_y[i])
        amb_x, amb_y = margin_x[i] < t, margin_y[i] < t
        bad_x = (cx >= end_x) | (below_x & (cx < off_x))
        bad_y = (cy >= end_y) | (below_y & (cy < off_y))
        ind_x, ind_y = (indirect[i] & 1) != 0, (indirect[i] & 2) != 0
        r0 = shadow[i]
        common = r0 | low[i]
        proj_x[i] = nan if common | amb_x | ind_x | bad_x else f32(cx) - fx
        proj_y[i] = nan if common | amb_y | ind_y | bad_y else f32(cy) - fy
        # REASONS order: shadow, low_contrast, ambiguous, indirect, unwrap, out_of_range.
        amb, ind = amb_x | amb_y, ind_x | ind_y
        r1 = ~r0 & low[i]
        r2 = ~common & amb
        r3 = ~(common | amb) & ind
        r5 = ~(common | amb | ind) & (bad_x | bad_y)
        ok = ~(common | amb | ind | bad_x | bad_y)
        reasons[0, i], reasons[1, i], reasons[2, i] = r0, r1, r2
        reasons[3, i], reasons[4, i], reasons[5, i] = r3, False, r5
        mask[i] = ok
        c = f32(min(margin_x[i], margin_y[i]))
        conf[i] = min(c / (max(direct[i], full0) * one_b), one) if ok else zero


if njit is not None:
    _codes = njit(cache=True, nogil=True, error_model="numpy")(_codes)
    _axis_codes = njit(cache=True, nogil=True, error_model="numpy")(_axis_codes)
    _finish = njit(cache=True, nogil=True, error_model="numpy")(_finish)
    _decode = njit(cache=True, nogil=True, error_model="numpy")(_decode)
    _binary = njit(cache=True, nogil=True, inline="always")(_binary)
    _add_pair = njit(cache=True, nogil=True, error_model="numpy")(_add_pair)
    _assemble = njit(cache=True, nogil=True, error_model="numpy")(_assemble)

#: The binary value of a Gray code (an integer), compiled where numba is (for other kernels).
binary = _binary


def plane_list(planes: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """The planes flattened, as the tuple the compiled passes take (no copies).

    A tuple, not a numba typed list: its items are read without reference counting,
    which per pixel costs 50 times the decoding (one compilation per tuple length,
    cached on disk).
    """
    return tuple(p.ravel() for p in planes)


def result_buffers(n: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Written-to (so mapped) output arrays of :func:`decode` and :func:`assemble` for ``n`` pixels.

    Returns
    -------
    maps : list of 5 (n,) float32 arrays
        For proj_x, proj_y, confidence, direct and global light.
    mask : (n,) bool array
    reasons : (len(REASONS), n) bool array, all False
    """
    maps = [np.empty(n, np.float32) for _ in range(5)]
    for m in maps:
        m.fill(0.0)
    mask = np.empty(n, bool)
    mask.fill(False)
    reasons = np.empty((len(REASONS), n), bool)
    reasons.fill(False)
    return maps, mask, reasons


def decode(pats_x, pats_y, sep, white: np.ndarray, black: np.ndarray, t: float,
           off_x: int, size_x: int, off_y: int, size_y: int, b: float, shadow_t: float,
           robust: bool, proj_x: np.ndarray, proj_y: np.ndarray, mask: np.ndarray,
           conf: np.ndarray, direct: np.ndarray, glob: np.ndarray, reasons: np.ndarray,
           scale: float) -> None:
    """decode_gray's maps of integer planes in one compiled pass; arrays (n,) but ``reasons``.

    Parameters
    ----------
    pats_x, pats_y : tuples of (n,) planes (:func:`plane_list`)
        Each axis's pattern and inverse, most significant bit first (at most 16 bits).
    sep : tuple of (n,) planes
        The patterns of the light model's separation levels.
    white, black : (n,) planes
        The all-white and all-black captures.
    t, shadow_t : float
        Contrast and shadow thresholds, native units.
    off_x, size_x, off_y, size_y : int
        Code of projector column / row 0 and the projector's width / height.
    b : float
        Black ratio.
    robust : bool
        The value tests of the doubtful pixels (False: sign only).
    proj_x, proj_y, conf : float32
        Out: projector column and row (NaN where invalid), confidence.
    mask : bool
        Out: valid pixels.
    direct, glob : float32
        Out: direct and global light, 8-bit levels.
    reasons : (len(REASONS), n) bool, all False on entry
        Out: each invalid pixel under its first reason.
    scale : float
        Native units per 8-bit level.
    """
    _decode(pats_x, pats_y, sep, white, black, float(t), off_x, size_x, off_y, size_y,
            float(b), float(shadow_t), bool(robust), proj_x, proj_y, mask, conf, direct, glob,
            reasons, float(scale))


def add_pair(p: np.ndarray, q: np.ndarray, bit: int, gray: np.ndarray,
             margin: np.ndarray) -> None:
    """Add one bit of one axis, in any order of the bits; all arrays (n,), in place.

    Parameters
    ----------
    p, q : (n,) planes
        The bit's pattern and inverse.
    bit : int
        The bit's value in the axis's Gray code, ``2**(n_bits - 1 - k)`` for the
        ``k``-th most significant bit.
    gray : (n,) uint16 or uint32
        The Gray code so far; the bit is set where ``p > q``.
    margin : (n,) planes' dtype
        Smallest ``|p - q|`` so far, lowered in place.
    """
    _add_pair(p, q, gray.dtype.type(bit), gray, margin)


def assemble(gray_x: np.ndarray, gray_y: np.ndarray, margin_x: np.ndarray,
             margin_y: np.ndarray, shadow: np.ndarray, low: np.ndarray, direct: np.ndarray,
             indirect: np.ndarray, t: float, off_x: int, size_x: int, off_y: int,
             size_y: int, b: float, proj_x: np.ndarray, proj_y: np.ndarray, mask: np.ndarray,
             conf: np.ndarray, reasons: np.ndarray) -> None:
    """:func:`~scanner.processing.structured.gray.assemble_gray`'s maps in one pass.

    Parameters
    ----------
    gray_x, gray_y : (n,) uint16 or uint32
        Each axis's Gray code (from :func:`add_pair`).
    margin_x, margin_y : (n,) planes' dtype
        Each axis's smallest ``|p - q|``.
    shadow, low : (n,) bool
        The light model's shadow and low-contrast pixels.
    direct : (n,) float32
        Direct light, native units.
    indirect : (n,) uint8
        1: the column bits' value tests failed, 2: the row bits'.
    t, b : float
        Contrast threshold (native units) and black ratio.
    off_x, size_x, off_y, size_y : int
        Code of projector column / row 0 and the projector's width / height.
    proj_x, proj_y, conf : (n,) float32
        Out: projector column and row (NaN where invalid), confidence.
    mask : (n,) bool
        Out: valid pixels.
    reasons : (len(REASONS), n) bool
        Out: each invalid pixel under its first reason.
    """
    _assemble(gray_x, gray_y, margin_x, margin_y, shadow, low, direct, indirect, float(t),
              off_x, size_x, off_y, size_y, float(b), proj_x, proj_y, mask, conf, reasons)
