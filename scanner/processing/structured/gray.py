"""Gray-code patterns and their decoding into projector column and row maps.

Robust bit classification (:func:`decode_gray` with ``robust=True``)
--------------------------------------------------------------------
Light reaching a camera pixel is split, after Nayar et al. and as used by
Moreno & Taubin, into *direct* light (from the pixel's own projector ray) and
*global* light (inter-reflections, subsurface scattering, defocus).  Under
patterns whose stripes are narrow compared to how global light spreads, half
of the scene is lit whatever the stripe phase, so over those patterns a pixel's
brightest and darkest values are ``L_max = L_d + (1 + b) L_g / 2`` and
``L_min = b L_d + (1 + b) L_g / 2``, with ``b`` the projector's black-to-white
ratio.  Hence ``L_d = (L_max - L_min) / (1 - b)`` and
``L_g = 2 (L_min - b L_max) / (1 - b**2)``.  Ambient light (and the camera's
dark level), which the model has no term for, is removed first: with the white
and black captures ``W = A + L_d + L_g`` and ``B = A + b (L_d + L_g)``, so the
ambient level is ``A = (B - b W) / (1 - b)``.

Each bit's pattern ``p`` and inverse ``q`` are one lit and one unlit value of
the pixel.  Their difference is ``(1 - b) L_d`` plus the difference of the
global light the two patterns send, which is at most ``(1 - b) L_g``.  So:

* where ``L_d > L_g`` the sign of ``p - q`` decides the bit;
* elsewhere the bit is decided only if the brighter value exceeds anything an
  unlit pixel can show (``A + b L_d + L_g``) or the darker one is below
  anything a lit pixel can show (``A + L_d + b L_g``), each by the contrast
  threshold; otherwise the bit is undecidable and the pixel is invalid
  (reason ``"indirect"``).

Whatever the mode, a bit with ``|p - q| < contrast_threshold`` is ambiguous.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.processing.structured import gray_kernels
from scanner.processing.structured.common import (
    REASONS,
    DecodeResult,
    attribute_reasons,
    check_black_ratio,
    check_projector_size,
    check_thresholds,
    grey_planes,
)
from scanner.processing.structured.sequence import FlatBlock, GrayBlock, PatternSequence

__all__ = [
    "AxisBits",
    "AxisCode",
    "GrayCodeSpec",
    "LightModel",
    "assemble_gray",
    "decode_axis",
    "decode_gray",
    "light_from_extremes",
    "light_model",
    "outside",
    "separation_images",
]


def _bits_for(size: int) -> int:
    """Bits to give ``size`` codes distinct values: ceil(log2(size)), exactly, in integers."""
    return (size - 1).bit_length()


@dataclass(frozen=True)
class GrayCodeSpec:
    """A Gray-code sequence for a projector of ``width`` x ``height`` pixels.

    Parameters
    ----------
    width, height : int
        Projector size, pixels.
    centred : bool
        If True, code value ``offset + c`` is projected on column ``c`` (rows
        alike), with ``offset = (2**bits - size) // 2``: for a size that is not
        a power of two the code range sits in the middle of the ``2**bits``
        codes, so stripe boundaries are symmetric about the projector centre
        and the coarse bits' stripes are nearly equal.  A capture must be
        decoded with the ``centred`` it was projected with.  If False, the
        patterns are exactly OpenCV's ``GrayCodePattern``.
    """

    width: int
    height: int
    centred: bool = False

    def __post_init__(self) -> None:
        check_projector_size(self.width, self.height, "projector")

    @property
    def col_bits(self) -> int:
        """Number of column bits, ``ceil(log2(width))``."""
        return _bits_for(self.width)

    @property
    def row_bits(self) -> int:
        """Number of row bits, ``ceil(log2(height))``."""
        return _bits_for(self.height)

    @property
    def col_offset(self) -> int:
        """Code value of column 0 (0 unless ``centred``)."""
        return (2**self.col_bits - self.width) // 2 if self.centred else 0

    @property
    def row_offset(self) -> int:
        """Code value of row 0 (0 unless ``centred``)."""
        return (2**self.row_bits - self.height) // 2 if self.centred else 0

    @property
    def n_images(self) -> int:
        """Images in a capture: each bit's pattern and inverse, white, black."""
        return 2 * (self.col_bits + self.row_bits) + 2

    @property
    def white_index(self) -> int:
        """Index of the all-white image in the capture order."""
        return self.n_images - 2

    @property
    def black_index(self) -> int:
        """Index of the all-black image in the capture order."""
        return self.n_images - 1

    def describe_capture(self) -> str:
        """What a capture of this spec holds, e.g. for an error message."""
        n = self.col_bits + self.row_bits
        kind = "centred Gray-code" if self.centred else "Gray-code"
        return (f"a {self.width}x{self.height} {kind} capture has {self.n_images} "
                f"({n} patterns, their inverses, white, black)")

    def sequence(self) -> PatternSequence:
        """This capture as a :class:`~scanner.processing.structured.sequence.PatternSequence`.

        The one definition of triscan's Gray-code output: columns then rows, each
        bit followed by its inverse, white, black.
        """
        return PatternSequence(
            "triscan-graycode" if self.centred else "opencv-graycode", (self.width, self.height),
            (GrayBlock("x", bits=self.col_bits, offset=self.col_offset),
             GrayBlock("y", bits=self.row_bits, offset=self.row_offset),
             FlatBlock("white"), FlatBlock("black")))

    def stripes(self) -> tuple[np.ndarray, np.ndarray]:
        """The bit planes as 1-D arrays, most significant bit first.

        Returns
        -------
        cols : (col_bits, width) bool array
            ``cols[k, x]``: projector column ``x`` is lit in column pattern ``k``.
        rows : (row_bits, height) bool array
            The same for the rows.
        """
        seq = self.sequence()
        return seq.gray_planes(0), seq.gray_planes(1)

    def patterns(self) -> list[np.ndarray]:
        """The images to project, in capture order.

        Returns
        -------
        list of (height, width) uint8 arrays
            ``n_images`` images with values 0 and 255.
        """
        return self.sequence().patterns()


@dataclass
class LightModel:
    """Per-pixel light model of a Gray-code capture, native units (see the module notes).

    Made by :func:`light_model`; used by :func:`decode_axis` and by the
    families that carry a Gray code (:mod:`scanner.processing.structured.phase`).
    """

    white_minus_black: np.ndarray  # (H, W) float32
    ambient: np.ndarray            # (H, W) float32, A
    direct: np.ndarray             # (H, W) float32, L_d
    global_light: np.ndarray       # (H, W) float32, L_g
    shadow: np.ndarray             # (H, W) bool
    low: np.ndarray                # (H, W) bool: too little direct light
    # Pixels where global light may beat direct light (L_d <= L_g) and that are not
    # invalid already: only these need the value tests, bit by bit.
    doubtful: np.ndarray           # (M,) flat indices
    sure_hi: np.ndarray            # (M,) float32: a value above this is certainly lit
    sure_lo: np.ndarray            # (M,) float32: a value below this is certainly unlit


def separation_images(spec: GrayCodeSpec, levels: tuple[int, int]) -> list[int]:
    """Capture indices of the pattern images used for the direct/global estimate."""
    lo, hi = levels
    idx: list[int] = []
    for start, bits in ((0, spec.col_bits), (2 * spec.col_bits, spec.row_bits)):
        for level in range(lo, hi):  # level 0 is the finest bit
            if level < bits:
                k = bits - 1 - level
                idx += [start + 2 * k, start + 2 * k + 1]
    if not idx:  # a tiny projector: use whatever it has
        idx = list(range(2 * (spec.col_bits + spec.row_bits)))
    return idx


def light_model(planes: list[np.ndarray], spec: GrayCodeSpec, black_ratio: float,
                levels: tuple[int, int], threshold: float, shadow_threshold: float,
                robust: bool) -> LightModel:
    """Direct and global light, shadows and the pixels that need the value tests.

    Parameters
    ----------
    planes : list of (H, W) arrays
        The Gray-code part of a capture, in ``spec`` order (from
        :func:`~scanner.processing.structured.common.grey_planes`).
    spec : GrayCodeSpec
    black_ratio : float
        The projector's black-to-white ratio ``b``, 0 <= b < 1.
    levels : (int, int)
        Bit levels ``[start, stop)`` whose patterns estimate direct and
        global light, counted from the finest (0).
    threshold, shadow_threshold : float
        Contrast and shadow thresholds in native units (8-bit levels times
        the ``scale`` of ``grey_planes``).
    robust : bool
        False: no ``low`` pixels and no value tests (sign-only decoding).

    Returns
    -------
    LightModel
        (H, W) float32 maps, native units.
    """
    idx = separation_images(spec, levels)
    lmax = planes[idx[0]].copy()
    lmin = planes[idx[0]].copy()
    for i in idx[1:]:
        np.maximum(lmax, planes[i], out=lmax)
        np.minimum(lmin, planes[i], out=lmin)
    return light_from_extremes(planes[spec.white_index], planes[spec.black_index], lmax, lmin,
                               black_ratio, threshold, shadow_threshold, robust)


def light_from_extremes(white: np.ndarray, black: np.ndarray, lmax: np.ndarray,
                        lmin: np.ndarray, black_ratio: float, threshold: float,
                        shadow_threshold: float, robust: bool) -> LightModel:
    """:func:`light_model` from the white and black planes and the separation extremes.

    Parameters
    ----------
    white, black : (H, W) arrays
        The all-white and all-black captures, grey planes.
    lmax, lmin : (H, W) arrays
        Per-pixel maximum and minimum over the patterns of
        :func:`separation_images` (``lmax`` and ``lmin`` are not modified).
    black_ratio, threshold, shadow_threshold, robust
        As for :func:`light_model`.

    Returns
    -------
    LightModel
        (H, W) float32 maps, native units.
    """
    # In-place arithmetic throughout: fresh full-image temporaries cost more than the sums.
    white = white.astype(np.float32)
    black = black.astype(np.float32)
    b = float(black_ratio)
    if b:
        ambient = white * np.float32(-b)
        ambient += black
        ambient *= np.float32(1.0 / (1.0 - b))
    else:
        ambient = black
    hi = lmax.astype(np.float32)
    hi -= ambient
    np.maximum(hi, 0.0, out=hi)
    glob = lmin.astype(np.float32)
    glob -= ambient
    np.maximum(glob, 0.0, out=glob)
    direct = np.subtract(hi, glob)
    if b:
        direct *= np.float32(1.0 / (1.0 - b))
        hi *= np.float32(b)
        glob -= hi
        np.maximum(glob, 0.0, out=glob)
    glob *= np.float32(2.0 / (1.0 - b * b))
    wb = np.subtract(white, black, out=white)
    shadow = wb < shadow_threshold
    if robust:
        low = direct < threshold / (1.0 - b)
        doubtful = np.flatnonzero(~(shadow | low) & (direct <= glob))
    else:
        low = np.zeros_like(shadow)
        doubtful = np.zeros(0, np.intp)
    d, g, a = direct.ravel()[doubtful], glob.ravel()[doubtful], ambient.ravel()[doubtful]
    return LightModel(
        white_minus_black=wb, ambient=ambient, direct=direct, global_light=glob,
        shadow=shadow, low=low, doubtful=doubtful,
        sure_hi=a + b * d + g + threshold,
        sure_lo=a + d + b * g - threshold,
    )


@dataclass
class AxisCode:
    """The decoded bits of one axis (columns or rows), from :func:`decode_axis`."""

    code: np.ndarray        # (H, W) uint16 or int64, binary value of the bits used
    ambiguous: np.ndarray   # (H, W) bool
    indirect: np.ndarray    # (H, W) bool
    margin: np.ndarray      # (H, W) smallest |p - q|, native dtype and units


def decode_axis(planes: list[np.ndarray], start: int, n_bits: int, threshold: float,
                light: LightModel | None) -> AxisCode:
    """Decode the ``n_bits`` most significant Gray-code bits of one axis.

    Parameters
    ----------
    planes : list of (H, W) arrays
        Grey planes of one dtype; bit ``k``'s pattern is ``planes[start + 2k]``
        and its inverse ``planes[start + 2k + 1]``, most significant first.
    start : int
        Index of the axis's first pattern.
    n_bits : int
        Bits to decode (fewer than the axis has: the coarse code only).
    threshold : float
        Native units: a bit whose pattern and inverse differ by less is ambiguous.
    light : LightModel or None
        With doubtful pixels, each bit there is also tested against the
        light model (``indirect`` where no test decides); None: sign only.

    Returns
    -------
    AxisCode
        ``code`` is the binary value of the ``n_bits`` bits (uint16 up to 16
        bits, else int64).
    """
    bits = AxisBits(planes[0].shape, planes[0].dtype, n_bits)
    for k in range(n_bits):
        bits.add(planes[start + 2 * k], planes[start + 2 * k + 1])
    return bits.finish(threshold, light)


class AxisBits:
    """The bits of one axis added one pattern pair at a time (:func:`decode_axis`'s loop).

    Parameters
    ----------
    shape : (int, int)
        ``(H, W)`` of the planes.
    dtype : numpy dtype
        The planes' dtype.
    n_bits : int
        Bits that will be added, most significant first.
    """

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype, n_bits: int) -> None:
        self.n_bits = n_bits
        self.code = np.zeros(shape, np.uint16 if n_bits <= 16 else np.int64)
        self._binary = np.zeros(shape, bool)
        self._gt = np.empty(shape, bool)
        top = np.iinfo(dtype).max if dtype.kind == "u" else np.inf
        self.margin = np.full(shape, top, dtype)
        self._diff = np.empty(shape, dtype)
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, p: np.ndarray, q: np.ndarray) -> None:
        """Add the next bit: its pattern ``p`` and inverse ``q``, (H, W) planes."""
        if len(self.pairs) >= self.n_bits:
            raise ValueError(f"all {self.n_bits} bits were added already")
        np.greater(p, q, out=self._gt)
        # Gray to binary: each binary bit is the XOR of the Gray bits down to it.
        np.bitwise_xor(self._binary, self._gt, out=self._binary)
        np.add(self.code, self.code, out=self.code)
        np.add(self.code, self._binary.view(np.uint8), out=self.code, casting="unsafe")
        cv2.absdiff(p, q, dst=self._diff)
        np.minimum(self.margin, self._diff, out=self.margin)
        self.pairs.append((p, q))

    def finish(self, threshold: float, light: LightModel | None) -> AxisCode:
        """The :class:`AxisCode` of the bits added (see :func:`decode_axis`); repeatable."""
        shape = self.code.shape
        indirect = np.zeros(shape, bool)
        if light is not None and light.doubtful.size > 0:
            undecided = np.zeros(light.doubtful.size, bool)
            for p, q in self.pairs:
                ps, qs = p.ravel()[light.doubtful], q.ravel()[light.doubtful]
                sure = np.maximum(ps, qs) >= light.sure_hi
                sure |= np.minimum(ps, qs) <= light.sure_lo
                undecided |= ~sure
            indirect.ravel()[light.doubtful[undecided]] = True
        return AxisCode(self.code, self.margin < threshold, indirect, self.margin)


def decode_gray(
    images: Sequence[np.ndarray],
    spec: GrayCodeSpec,
    *,
    shadow_threshold: float = 4.0,
    contrast_threshold: float = 2.0,
    robust: bool = True,
    black_ratio: float = 0.0,
    separation_levels: tuple[int, int] = (1, 5),
) -> DecodeResult:
    """Decode a Gray-code capture into projector column and row maps.

    Parameters
    ----------
    images : sequence of ``spec.n_images`` (H, W) or (H, W, 3) arrays
        The capture, in the order of ``spec.patterns()``; uint8 or uint16.
    spec : GrayCodeSpec
        What was projected.
    shadow_threshold : float
        8-bit levels; white - black below this is a shadow.  OpenCV's "black
        threshold" ``T`` (it keeps white - black > T) is ``T + 1`` here.
    contrast_threshold : float
        8-bit levels; a bit whose pattern and inverse differ by less is
        ambiguous (OpenCV's "white threshold", default 5 there).  With
        ``robust``, also the least direct light ``(1 - b) L_d`` a pixel needs,
        and the margin of the value tests of the robust classification.  The
        defaults (4 and 2) suit an 8-bit camera with about 1 level of noise:
        on the real board captures in ``shared/realdata`` a threshold of 2
        leaves 0.01 % of board pixels more than 1.5 px off a smooth fit, 1
        leaves up to 1.8 %; raise it for a noisier camera.
    robust : bool
        Classify bits with the direct/global light model (module notes);
        False decides each bit by the sign of pattern - inverse alone, as
        OpenCV does.
    black_ratio : float
        ``b``: the projector's black level over its white level, 0 to < 1.
    separation_levels : (int, int)
        Gray-code bit levels ``[start, stop)`` used to estimate direct and
        global light, counted from the finest (0).  The default skips the
        finest level, which a camera often cannot resolve, and uses stripes 4
        to 32 projector pixels wide, on both axes.

    Returns
    -------
    DecodeResult
        Integer-valued ``proj_x``, ``proj_y``.

    Raises
    ------
    InputError
        Wrong number of images, images of different sizes or dtypes, a bad
        parameter.
    """
    planes, scale = grey_planes(images, spec.n_images, spec.describe_capture())
    check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold)
    check_black_ratio(black_ratio)
    t = float(contrast_threshold) * scale
    # The compiled passes hold a code in 16 bits (projectors up to 65536 pixels).
    if gray_kernels.AVAILABLE and planes[0].dtype.kind == "u" \
            and max(spec.col_bits, spec.row_bits) <= 16:
        return _decode_compiled(planes, spec, t, float(shadow_threshold) * scale, robust,
                                float(black_ratio), separation_levels, scale)
    light = light_model(planes, spec, black_ratio, separation_levels, t,
                         float(shadow_threshold) * scale, robust)
    ax = decode_axis(planes, 0, spec.col_bits, t, light)
    ay = decode_axis(planes, 2 * spec.col_bits, spec.row_bits, t, light)
    return assemble_gray(spec, light, ax, ay, t, scale, black_ratio)


def assemble_gray(spec: GrayCodeSpec, light: LightModel, ax: AxisCode, ay: AxisCode,
                  threshold: float, scale: float, black_ratio: float) -> DecodeResult:
    """:func:`decode_gray`'s result from the light model and both axes' codes.

    ``threshold`` is the contrast threshold in native units, ``scale`` the native
    units per 8-bit level (:func:`~scanner.processing.structured.common.grey_planes`);
    ``light``'s direct and global maps are scaled to 8-bit levels in place.
    """
    t = threshold
    bad_x = outside(ax.code, spec.col_offset, spec.width)
    bad_y = outside(ay.code, spec.row_offset, spec.height)
    flags = {
        "shadow": light.shadow,
        "low_contrast": light.low,
        "ambiguous": ax.ambiguous | ay.ambiguous,
        "indirect": ax.indirect | ay.indirect,
        "out_of_range": bad_x | bad_y,
    }
    mask, reasons = attribute_reasons(flags, light.shadow.shape)
    common = light.shadow | light.low
    proj = []
    for a, bad, offset in ((ax, bad_x, spec.col_offset), (ay, bad_y, spec.row_offset)):
        v = a.code.astype(np.float32)
        if offset:
            v -= offset
        v[common | a.ambiguous | a.indirect | bad] = np.nan
        proj.append(v)

    conf = np.minimum(ax.margin, ay.margin).astype(np.float32)
    full = np.maximum(light.direct, max(t, 1e-6) / (1.0 - black_ratio))
    full *= np.float32(1.0 - black_ratio)
    conf /= full
    np.minimum(conf, 1.0, out=conf)
    conf[~mask] = 0.0
    if scale != 1.0:
        light.direct /= np.float32(scale)
        light.global_light /= np.float32(scale)
    return DecodeResult(
        proj_x=proj[0], proj_y=proj[1], mask=mask, confidence=conf, invalid_reasons=reasons,
        projector_size=(spec.width, spec.height),
        direct=light.direct, global_light=light.global_light,
    )


def _decode_compiled(planes: list[np.ndarray], spec: GrayCodeSpec, t: float,
                     shadow_t: float, robust: bool, b: float, levels: tuple[int, int],
                     scale: float) -> DecodeResult:
    """:func:`decode_gray` of integer planes in one compiled pass (identical maps)."""
    shape, n = planes[0].shape, planes[0].size
    # Written in full by the passes, so never zeroed first; reasons only where set.
    maps = [np.empty(n, np.float32) for _ in range(5)]
    mask = np.empty(n, bool)
    reasons = np.zeros((len(REASONS), n), bool)
    cb, rb = spec.col_bits, spec.row_bits
    pats_x = gray_kernels.plane_list(planes[:2 * cb])
    pats_y = gray_kernels.plane_list(planes[2 * cb:2 * (cb + rb)])
    sep = gray_kernels.plane_list([planes[i] for i in separation_images(spec, levels)])
    px, py, conf, direct, glob = maps
    gray_kernels.decode(pats_x, pats_y, sep, planes[spec.white_index].ravel(),
                        planes[spec.black_index].ravel(), t, spec.col_offset, spec.width,
                        spec.row_offset, spec.height, b, shadow_t, robust, px, py, mask, conf,
                        direct, glob, reasons, scale)
    return DecodeResult(
        proj_x=px.reshape(shape), proj_y=py.reshape(shape), mask=mask.reshape(shape),
        confidence=conf.reshape(shape),
        invalid_reasons={name: reasons[k].reshape(shape) for k, name in enumerate(REASONS)},
        projector_size=(spec.width, spec.height), direct=direct.reshape(shape),
        global_light=glob.reshape(shape))


def outside(code: np.ndarray, offset: int, size: int) -> np.ndarray:
    """Codes whose index ``code - offset`` is outside ``[0, size)``."""
    out = code >= offset + size
    if offset:
        out |= code < offset
    return out
