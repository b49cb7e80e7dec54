"""Structured light for projector-camera rigs: Gray-code and phase-shift patterns, decoding.

Decoding turns a captured pattern sequence into two maps over the camera image:
for every camera pixel, the projector column and row whose light it sees.
Triangulating those correspondences with the calibrated camera and projector
gives the surface.

Conventions
-----------
* Projector and camera coordinates follow OpenCV: pixel centres at integers,
  ``x`` (``u``) = column, ``y`` (``v``) = row.  A decoded column ``c`` is the
  ray through the centre of projector column ``c``, the same integer that
  OpenCV's ``GrayCodePattern.getProjPixel`` returns.  Continuous (phase-shift)
  coordinates use the same convention: projector pixel ``j`` covers
  ``[j - 0.5, j + 0.5)``.
* Captured images are ``uint8`` or ``uint16`` (or float, taken as 8-bit levels),
  ``(H, W)`` grey or ``(H, W, 3|4)`` BGR(A); colour is turned to grey with
  OpenCV's BGR weights.  Every threshold is in 8-bit levels; a ``uint16`` image
  is read as 8-bit levels times 257, so an 8-bit capture scaled by 257 decodes
  exactly like the 8-bit one.
* Nothing loops over pixels in Python: each pattern image is one vectorised pass.

Capture orders
--------------
:class:`GrayCodeSpec` (``n_images = 2 * (col_bits + row_bits) + 2``)
    for each column bit, most significant first: the pattern, then its inverse;
    then the row bits the same way; then all-white, then all-black.  With
    ``centred=False`` the patterns are exactly OpenCV's
    ``cv2.structured_light.GrayCodePattern.create(w, h).generate()`` followed
    by white and black.
:class:`PhaseGraySpec` (``n_images = gray.n_images + 2 * steps``)
    the whole Gray-code sequence above, then the ``steps`` column fringes
    (shift 0, 1, ... of ``2 pi / steps``), then the ``steps`` row fringes.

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

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from scanner.errors import InputError
from scanner.io.atomic import atomic_write

__all__ = [
    "REASONS",
    "DecodeResult",
    "GrayCodeSpec",
    "PhaseGraySpec",
    "PhaseShiftSpec",
    "decode_folder",
    "decode_gray",
    "decode_phase",
    "parse_projector_size",
    "read_capture",
    "wrapped_phase",
    "write_maps",
]

# Invalid-pixel reasons, in the order a pixel is attributed to them (first that applies).
REASONS = ("shadow", "low_contrast", "ambiguous", "indirect", "unwrap", "out_of_range")

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")

# 65535 / 255: a uint16 level per 8-bit level.
_U16_PER_U8 = 257.0


# --------------------------------------------------------------------------- patterns


def _bits_for(size: int) -> int:
    """Bits to give ``size`` codes distinct values: ceil(log2(size)), exactly, in integers."""
    return (size - 1).bit_length()


def _gray(values: np.ndarray) -> np.ndarray:
    return values ^ (values >> 1)


def _check_size(width: object, height: object, what: str) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise InputError(f"{what} {name} must be an integer, got {v!r}")
        if not 2 <= int(v) <= 32768:
            raise InputError(f"{what} {name} must be 2 to 32768 pixels, got {v}")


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
        _check_size(self.width, self.height, "projector")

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

    def stripes(self) -> tuple[np.ndarray, np.ndarray]:
        """The bit planes as 1-D arrays, most significant bit first.

        Returns
        -------
        cols : (col_bits, width) bool array
            ``cols[k, x]``: projector column ``x`` is lit in column pattern ``k``.
        rows : (row_bits, height) bool array
            The same for the rows.
        """
        gx = _gray(np.arange(self.width, dtype=np.int64) + self.col_offset)
        gy = _gray(np.arange(self.height, dtype=np.int64) + self.row_offset)
        kx = np.arange(self.col_bits - 1, -1, -1)[:, None]
        ky = np.arange(self.row_bits - 1, -1, -1)[:, None]
        return ((gx[None, :] >> kx) & 1).astype(bool), ((gy[None, :] >> ky) & 1).astype(bool)

    def patterns(self) -> list[np.ndarray]:
        """The images to project, in capture order.

        Returns
        -------
        list of (height, width) uint8 arrays
            ``n_images`` images with values 0 and 255.
        """
        cols, rows = self.stripes()
        shape = (self.height, self.width)
        out: list[np.ndarray] = []
        for line in cols:
            lit = np.broadcast_to(line[None, :], shape)
            out.append(np.where(lit, 255, 0).astype(np.uint8))
            out.append(np.where(lit, 0, 255).astype(np.uint8))
        for line in rows:
            lit = np.broadcast_to(line[:, None], shape)
            out.append(np.where(lit, 255, 0).astype(np.uint8))
            out.append(np.where(lit, 0, 255).astype(np.uint8))
        out.append(np.full(shape, 255, np.uint8))
        out.append(np.zeros(shape, np.uint8))
        return out


@dataclass(frozen=True)
class PhaseShiftSpec:
    """N-step sinusoidal fringes along one projector axis.

    Image ``n`` (``n = 0 .. steps - 1``) shows, at projector pixel index ``j``
    (column for ``axis="x"``, row for ``axis="y"``),
    ``round(255 * (1 + cos(2 pi j / period_px - 2 pi n / steps)) / 2)``.
    The phase ``2 pi j / period_px`` is thus zero at the centre of pixel 0.

    Parameters
    ----------
    width, height : int
        Projector size, pixels.
    steps : int
        Number of phase shifts, at least 3.
    period_px : float
        Fringe period, projector pixels; more than 2 (the sampling limit).
    axis : {"x", "y"}
        ``"x"``: fringes vary along columns and encode ``x``; ``"y"``: rows.
    """

    width: int
    height: int
    steps: int = 4
    period_px: float = 16.0
    axis: str = "x"

    def __post_init__(self) -> None:
        _check_size(self.width, self.height, "projector")
        if isinstance(self.steps, bool) or not isinstance(self.steps, (int, np.integer)) \
                or self.steps < 3:
            raise InputError(f"phase-shift steps must be an integer of at least 3, "
                             f"got {self.steps!r}")
        if not (isinstance(self.period_px, (int, float, np.floating)) and
                math.isfinite(self.period_px) and self.period_px > 2.0):
            raise InputError(f"fringe period must be more than 2 projector pixels, "
                             f"got {self.period_px!r}")
        if self.axis not in ("x", "y"):
            raise InputError(f"fringe axis must be 'x' or 'y', got {self.axis!r}")

    @property
    def n_images(self) -> int:
        """Images in a capture: one per phase shift."""
        return int(self.steps)

    @property
    def size(self) -> int:
        """Projector pixels along the coded axis."""
        return self.width if self.axis == "x" else self.height

    def shifts(self) -> np.ndarray:
        """(steps,) float64 array: the phase shift of each image, radians."""
        return 2.0 * np.pi * np.arange(self.steps) / self.steps

    def patterns(self) -> list[np.ndarray]:
        """The images to project, in capture order.

        Returns
        -------
        list of (height, width) uint8 arrays
        """
        j = np.arange(self.size, dtype=np.float64)
        shape = (self.height, self.width)
        out = []
        for delta in self.shifts():
            line = np.round(127.5 * (1.0 + np.cos(2.0 * np.pi * j / self.period_px - delta)))
            line = line.astype(np.uint8)
            img = line[None, :] if self.axis == "x" else line[:, None]
            out.append(np.ascontiguousarray(np.broadcast_to(img, shape)))
        return out


@dataclass(frozen=True)
class PhaseGraySpec:
    """Gray code plus phase-shift fringes on both axes: subpixel projector coordinates.

    The fringes give the position within a period; the Gray code's coarse bits
    (those no finer than about a quarter period) give which period.

    Parameters
    ----------
    width, height : int
        Projector size, pixels.
    steps : int
        Phase shifts per axis, at least 3.
    period_px : float
        Fringe period, projector pixels, for both axes.
    centred : bool
        Passed to the Gray code (see :class:`GrayCodeSpec`).

    Notes
    -----
    Capture order: ``gray.patterns()`` (column pairs, row pairs, white,
    black), then ``fringes_x.patterns()``, then ``fringes_y.patterns()``.
    """

    width: int
    height: int
    steps: int = 4
    period_px: float = 16.0
    centred: bool = False
    gray: GrayCodeSpec = field(init=False, repr=False)
    fringes_x: PhaseShiftSpec = field(init=False, repr=False)
    fringes_y: PhaseShiftSpec = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gray", GrayCodeSpec(self.width, self.height, self.centred))
        object.__setattr__(self, "fringes_x", PhaseShiftSpec(
            self.width, self.height, self.steps, self.period_px, "x"))
        object.__setattr__(self, "fringes_y", PhaseShiftSpec(
            self.width, self.height, self.steps, self.period_px, "y"))

    @property
    def n_images(self) -> int:
        """Images in a capture."""
        return self.gray.n_images + 2 * int(self.steps)

    @property
    def coarse_drop(self) -> int:
        """Finest Gray-code bits the unwrapping ignores: the largest ``k`` with
        ``2**k <= period_px / 4``, so a period index is off by at most an
        eighth of a period before any blur, and the bits that blur first are
        not needed."""
        return max(0, math.floor(math.log2(self.period_px / 4.0)))

    def describe_capture(self) -> str:
        """What a capture of this spec holds, e.g. for an error message."""
        return (f"a {self.width}x{self.height} Gray-code + {self.steps}-step phase-shift capture "
                f"has {self.n_images} ({self.gray.n_images} Gray-code images, "
                f"{self.steps} column fringes, {self.steps} row fringes)")

    def patterns(self) -> list[np.ndarray]:
        """The images to project, in capture order (see the class notes).

        Returns
        -------
        list of (height, width) uint8 arrays
        """
        return self.gray.patterns() + self.fringes_x.patterns() + self.fringes_y.patterns()


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class DecodeResult:
    """Camera-to-projector correspondence maps of one capture.

    Attributes
    ----------
    proj_x, proj_y : (H, W) float32 arrays
        Projector column and row seen by each camera pixel, projector pixels
        (pixel centres at integers); NaN where that axis did not decode.  Each
        axis is valid on its own (a column-only triangulation may use
        ``proj_x`` where ``proj_y`` is NaN).
    mask : (H, W) bool array
        Both axes valid.
    confidence : (H, W) float32 array
        0 to 1, 0 where ``mask`` is False.  Gray code: the smallest pattern /
        inverse difference over all bits divided by the pixel's direct light
        ``(1 - b) L_d`` (1: every bit as clear as the direct light allows).
        Phase shift: fringe modulation over the ambient-free offset (fringe
        visibility), the smaller of the two axes.
    invalid_reasons : dict of str to (H, W) bool array
        For each name of :data:`REASONS`, the pixels not in ``mask`` for that
        reason.  Each invalid pixel is counted under the first reason that
        applies, so the masks are disjoint and, with ``mask``, cover the image.
        ``shadow``: white - black below the shadow threshold; ``low_contrast``:
        too little direct light (or fringe modulation); ``ambiguous``: a bit's
        pattern and inverse too close; ``indirect``: a bit undecidable because
        global light dominates; ``unwrap``: fringe phase and Gray code disagree;
        ``out_of_range``: decoded index outside the projector.
    projector_size : (int, int)
        Projector ``(width, height)``, pixels.
    direct, global_light : (H, W) float32 arrays
        Estimated direct and global light, 8-bit levels.
    """

    proj_x: np.ndarray
    proj_y: np.ndarray
    mask: np.ndarray
    confidence: np.ndarray
    invalid_reasons: dict[str, np.ndarray]
    projector_size: tuple[int, int]
    direct: np.ndarray
    global_light: np.ndarray

    @property
    def counts(self) -> dict[str, int]:
        """Pixel counts: ``total``, ``valid`` and one per reason; they add up to ``total``."""
        out = {"total": int(self.mask.size), "valid": int(np.count_nonzero(self.mask))}
        for name in REASONS:
            out[name] = int(np.count_nonzero(self.invalid_reasons[name]))
        return out

    def summary(self) -> str:
        """One line, e.g. ``"812345 of 1310720 pixels decoded (62.0 %); shadow 40.1 %, ..."``."""
        c = self.counts
        total = max(c["total"], 1)
        parts = [f"{name.replace('_', ' ')} {100.0 * c[name] / total:.1f} %"
                 for name in REASONS if c[name]]
        head = f"{c['valid']} of {c['total']} pixels decoded ({100.0 * c['valid'] / total:.1f} %)"
        return head + ("; " + ", ".join(parts) if parts else "")


# --------------------------------------------------------------------------- decoding helpers


def _grey_planes(images: Sequence[np.ndarray], n_expected: int, what: str
                 ) -> tuple[list[np.ndarray], float]:
    """Check a capture and turn it into grey planes of one dtype.

    Returns the planes (native dtype, no copy for grey input) and the number
    of native units per 8-bit level.
    """
    if len(images) != n_expected:
        raise InputError(f"got {len(images)} images; {what}")
    planes: list[np.ndarray] = []
    shape = dtype = None
    for i, img in enumerate(images):
        a = np.asarray(img)
        if a.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
            raise InputError(f"image {i} has dtype {a.dtype}; expected uint8, uint16 or float")
        if a.dtype == np.float64:  # OpenCV's colour conversion takes float32, not float64
            a = a.astype(np.float32)
        if a.ndim == 3 and a.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            a = cv2.cvtColor(np.ascontiguousarray(a), code)
        elif a.ndim == 3 and a.shape[2] == 1:
            a = a[:, :, 0]
        elif a.ndim != 2:
            raise InputError(f"image {i} has shape {a.shape}; expected (H, W) grey or "
                             f"(H, W, 3) BGR")
        if shape is None:
            shape, dtype = a.shape, a.dtype
        elif a.shape != shape:
            raise InputError(f"image {i} is {a.shape[1]}x{a.shape[0]} but image 0 is "
                             f"{shape[1]}x{shape[0]}")
        elif a.dtype != dtype:
            raise InputError(f"image {i} is {a.dtype} but image 0 is {dtype}")
        planes.append(a)
    # Flat indexing of the doubtful pixels needs contiguous planes (a no-op for OpenCV images).
    planes = [np.ascontiguousarray(p) for p in planes]
    scale = _U16_PER_U8 if dtype == np.uint16 else 1.0
    return planes, scale


@dataclass
class _Light:
    """Per-pixel light model, native units (see the module notes)."""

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


def _separation_pairs(spec: GrayCodeSpec, levels: tuple[int, int]) -> list[int]:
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


def _light_model(planes: list[np.ndarray], spec: GrayCodeSpec, black_ratio: float,
                 levels: tuple[int, int], threshold: float, shadow_threshold: float,
                 robust: bool) -> _Light:
    """Direct and global light, shadows and the pixels that need the value tests.

    ``threshold`` and ``shadow_threshold`` are in native units.
    """
    # In-place arithmetic throughout: fresh full-image temporaries cost more than the sums.
    white = planes[spec.white_index].astype(np.float32)
    black = planes[spec.black_index].astype(np.float32)
    idx = _separation_pairs(spec, levels)
    lmax = planes[idx[0]].copy()
    lmin = planes[idx[0]].copy()
    for i in idx[1:]:
        np.maximum(lmax, planes[i], out=lmax)
        np.minimum(lmin, planes[i], out=lmin)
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
    return _Light(
        white_minus_black=wb, ambient=ambient, direct=direct, global_light=glob,
        shadow=shadow, low=low, doubtful=doubtful,
        sure_hi=a + b * d + g + threshold,
        sure_lo=a + d + b * g - threshold,
    )


@dataclass
class _Axis:
    code: np.ndarray        # (H, W) uint16 or int64, binary value of the bits used
    ambiguous: np.ndarray   # (H, W) bool
    indirect: np.ndarray    # (H, W) bool
    margin: np.ndarray      # (H, W) smallest |p - q|, native dtype and units


def _decode_axis(planes: list[np.ndarray], start: int, n_bits: int, threshold: float,
                 light: _Light | None) -> _Axis:
    """Decode the ``n_bits`` most significant bits of one axis (pairs from ``start``)."""
    shape = planes[0].shape
    code = np.zeros(shape, np.uint16 if n_bits <= 16 else np.int64)
    binary = np.zeros(shape, bool)
    gt = np.empty(shape, bool)
    dtype = planes[0].dtype
    top = np.iinfo(dtype).max if dtype.kind == "u" else np.inf
    margin = np.full(shape, top, dtype)
    diff = np.empty(shape, dtype)
    tests = light is not None and light.doubtful.size > 0
    undecided = np.zeros(light.doubtful.size if tests else 0, bool)
    for k in range(n_bits):
        p, q = planes[start + 2 * k], planes[start + 2 * k + 1]
        np.greater(p, q, out=gt)
        # Gray to binary: each binary bit is the XOR of the Gray bits down to it.
        np.bitwise_xor(binary, gt, out=binary)
        np.add(code, code, out=code)
        np.add(code, binary.view(np.uint8), out=code, casting="unsafe")
        cv2.absdiff(p, q, dst=diff)
        np.minimum(margin, diff, out=margin)
        if tests:
            ps, qs = p.ravel()[light.doubtful], q.ravel()[light.doubtful]
            sure = np.maximum(ps, qs) >= light.sure_hi
            sure |= np.minimum(ps, qs) <= light.sure_lo
            undecided |= ~sure
    indirect = np.zeros(shape, bool)
    if tests:
        indirect.ravel()[light.doubtful[undecided]] = True
    return _Axis(code, margin < threshold, indirect, margin)


def _attribute(flags: dict[str, np.ndarray], shape: tuple[int, ...]
               ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Disjoint reason masks (first applicable reason wins) and the valid mask."""
    taken = np.zeros(shape, bool)
    reasons: dict[str, np.ndarray] = {}
    for name in REASONS:
        f = flags.get(name)
        if f is None:
            reasons[name] = np.zeros(shape, bool)
            continue
        reasons[name] = f & ~taken
        taken |= f
    return ~taken, reasons


def _check_thresholds(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
            raise InputError(f"{name} must be a number of at least 0, got {v!r}")


def _check_black_ratio(b: float) -> None:
    if not (isinstance(b, (int, float, np.floating)) and 0.0 <= b < 1.0):
        raise InputError(f"black_ratio must be at least 0 and less than 1, got {b!r}")


# --------------------------------------------------------------------------- Gray code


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
    planes, scale = _grey_planes(images, spec.n_images, spec.describe_capture())
    _check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold)
    _check_black_ratio(black_ratio)
    t = float(contrast_threshold) * scale
    light = _light_model(planes, spec, black_ratio, separation_levels, t,
                         float(shadow_threshold) * scale, robust)
    ax = _decode_axis(planes, 0, spec.col_bits, t, light)
    ay = _decode_axis(planes, 2 * spec.col_bits, spec.row_bits, t, light)
    bad_x = _outside(ax.code, spec.col_offset, spec.width)
    bad_y = _outside(ay.code, spec.row_offset, spec.height)
    flags = {
        "shadow": light.shadow,
        "low_contrast": light.low,
        "ambiguous": ax.ambiguous | ay.ambiguous,
        "indirect": ax.indirect | ay.indirect,
        "out_of_range": bad_x | bad_y,
    }
    mask, reasons = _attribute(flags, light.shadow.shape)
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


def _outside(code: np.ndarray, offset: int, size: int) -> np.ndarray:
    """Codes whose index ``code - offset`` is outside ``[0, size)``."""
    out = code >= offset + size
    if offset:
        out |= code < offset
    return out


# --------------------------------------------------------------------------- phase shift


def wrapped_phase(fringes: Sequence[np.ndarray], steps: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wrapped phase, modulation and offset of N-step phase-shifted images.

    Image ``n`` is modelled as ``I_n = A + B cos(phi - 2 pi n / N)``; then
    ``phi = atan2(sum I_n sin d_n, sum I_n cos d_n)``, ``B = 2/N |(...)|``,
    ``A = mean I_n``.

    Parameters
    ----------
    fringes : sequence of N (H, W) arrays
        Grey images, any numeric dtype, N >= 3.
    steps : int, optional
        N; defaults to ``len(fringes)``.

    Returns
    -------
    phase : (H, W) float32 array
        Radians in ``[0, 2 pi)``.
    modulation, offset : (H, W) float32 arrays
        ``B`` and ``A`` in the images' units.
    """
    n = len(fringes) if steps is None else int(steps)
    if n < 3 or len(fringes) != n:
        raise InputError(f"phase shifting needs N >= 3 images, got {len(fringes)} for N = {n}")
    s = np.zeros(np.shape(fringes[0]), np.float32)
    c = np.zeros_like(s)
    a = np.zeros_like(s)
    for k, img in enumerate(fringes):
        f = np.asarray(img, np.float32)
        delta = 2.0 * np.pi * k / n
        s += np.float32(math.sin(delta)) * f
        c += np.float32(math.cos(delta)) * f
        a += f
    phase = np.arctan2(s, c)
    phase = np.where(phase < 0, phase + np.float32(2.0 * np.pi), phase).astype(np.float32)
    # Rounding can land exactly on 2 pi; keep the documented half-open range.
    phase[phase >= np.float32(2.0 * np.pi)] = 0.0
    mod = (2.0 / n) * np.hypot(s, c)
    return phase, mod.astype(np.float32), (a / n).astype(np.float32)


def decode_phase(
    images: Sequence[np.ndarray],
    spec: PhaseGraySpec,
    *,
    shadow_threshold: float = 4.0,
    contrast_threshold: float = 2.0,
    min_modulation: float = 3.0,
    robust: bool = True,
    black_ratio: float = 0.0,
    separation_levels: tuple[int, int] = (1, 5),
) -> DecodeResult:
    """Decode a Gray-code + phase-shift capture into subpixel projector coordinates.

    For each axis: the fringes give the wrapped phase, hence the position
    ``f`` within a period, ``0 <= f < period_px``; the Gray code's coarse bits
    (all but ``spec.coarse_drop`` finest) give a coarse coordinate ``g``
    (the centre of the decoded block, error at most ``2**(coarse_drop - 1)``
    pixels); the result is ``f + period_px * round((g - f) / period_px)``, the
    position with that phase nearest to ``g``.  Rounding, not a period index
    taken from the code, is what makes period boundaries safe: an error of the
    coarse code of up to half a period moves nothing.  A result more than
    ``2**(coarse_drop - 1) + period_px / 8`` from ``g`` is flagged ``unwrap``.

    Parameters
    ----------
    images : sequence of ``spec.n_images`` arrays
        The capture in the order of ``spec.patterns()``.
    spec : PhaseGraySpec
    shadow_threshold, contrast_threshold, robust, black_ratio, separation_levels
        As for :func:`decode_gray`, applied to the Gray-code part.
    min_modulation : float
        8-bit levels; fringe amplitude ``B`` below this is ``low_contrast``.

    Returns
    -------
    DecodeResult
        Continuous ``proj_x``, ``proj_y`` in projector pixels (pixel centres
        at integers); valid values lie in ``[-0.5, size - 0.5)``.
    """
    planes, scale = _grey_planes(images, spec.n_images, spec.describe_capture())
    _check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold,
                      min_modulation=min_modulation)
    _check_black_ratio(black_ratio)
    g = spec.gray
    t = float(contrast_threshold) * scale
    light = _light_model(planes[:g.n_images], g, black_ratio, separation_levels, t,
                         float(shadow_threshold) * scale, robust)
    shadow, low_direct = light.shadow, light.low

    p = float(spec.period_px)
    drop = spec.coarse_drop
    half_block = (2**drop - 1) / 2.0
    # Largest honest |x - coarse| (half a block; half a pixel when no bit is dropped),
    # plus an eighth of a period for blur.
    tol = 2.0 ** (drop - 1) + p / 8.0
    axes = []
    for start, bits, offset, size, fringe in (
            (0, g.col_bits, g.col_offset, g.width, 0),
            (2 * g.col_bits, g.row_bits, g.row_offset, g.height, 1)):
        n_use = max(bits - drop, 0)
        ax = _decode_axis(planes, start, n_use, t, light)
        coarse = ax.code.astype(np.float32) * 2**drop + half_block - offset
        first = g.n_images + fringe * spec.steps
        phase, mod, off = wrapped_phase(planes[first:first + spec.steps])
        frac = phase * np.float32(p / (2.0 * np.pi))
        x = frac + np.float32(p) * np.round((coarse - frac) / np.float32(p))
        mod_levels = mod / scale
        visible = off - light.ambient
        conf = np.clip(mod / np.maximum(visible, 1e-6), 0.0, 1.0)
        axes.append({
            "x": x.astype(np.float32), "conf": conf,
            "low": mod_levels < float(min_modulation),
            "ambiguous": ax.ambiguous, "indirect": ax.indirect,
            "unwrap": np.abs(x - coarse) > tol,
            "range": (x < -0.5) | (x >= size - 0.5),
        })
    ax_, ay_ = axes
    flags = {
        "shadow": shadow,
        "low_contrast": low_direct | ax_["low"] | ay_["low"],
        "ambiguous": ax_["ambiguous"] | ay_["ambiguous"],
        "indirect": ax_["indirect"] | ay_["indirect"],
        "unwrap": ax_["unwrap"] | ay_["unwrap"],
        "out_of_range": ax_["range"] | ay_["range"],
    }
    mask, reasons = _attribute(flags, shadow.shape)
    out = []
    for a in axes:
        ok = ~(shadow | low_direct | a["low"] | a["ambiguous"] | a["indirect"] | a["unwrap"]
               | a["range"])
        out.append(np.where(ok, a["x"], np.float32(np.nan)).astype(np.float32))
    conf = np.where(mask, np.minimum(ax_["conf"], ay_["conf"]), 0.0).astype(np.float32)
    return DecodeResult(
        proj_x=out[0], proj_y=out[1], mask=mask, confidence=conf, invalid_reasons=reasons,
        projector_size=(g.width, g.height),
        direct=(light.direct / scale).astype(np.float32),
        global_light=(light.global_light / scale).astype(np.float32),
    )


# --------------------------------------------------------------------------- files


def _natural_key(path: Path) -> list[object]:
    # "img_2" before "img_10": numbers compare as numbers.
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def read_capture(folder: str | os.PathLike[str], spec: GrayCodeSpec | PhaseGraySpec
                 ) -> list[np.ndarray]:
    """Read a capture folder's images in name order.

    Files ending ``.png``, ``.tif``, ``.tiff``, ``.jpg`` or ``.jpeg`` (any case)
    are read, sorted by name with numbers compared as numbers
    (``img_2`` before ``img_10``); other files are ignored.

    Parameters
    ----------
    folder : path
    spec : GrayCodeSpec or PhaseGraySpec
        Gives the number of images expected.

    Returns
    -------
    list of (H, W) or (H, W, 3) uint8 / uint16 arrays
        As stored (grey stays grey, colour is BGR).

    Raises
    ------
    InputError
        The folder is missing or not a folder, holds the wrong number of
        images, or an image is unreadable, of another size or bit depth.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"capture folder {folder} does not exist")
    if not folder.is_dir():
        raise InputError(f"capture folder {folder} is not a folder")
    files = sorted((f for f in folder.iterdir()
                    if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()), key=_natural_key)
    if len(files) != spec.n_images:
        raise InputError(f"capture folder {folder} holds {len(files)} images; "
                         f"{spec.describe_capture()}")
    images: list[np.ndarray] = []
    first: np.ndarray | None = None
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot read image {f}")
        if img.dtype not in (np.uint8, np.uint16):
            raise InputError(f"image {f} has {img.dtype} pixels; expected 8 or 16 bit")
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if first is None:
            first = img
        elif img.shape[:2] != first.shape[:2]:
            raise InputError(f"image {f} is {img.shape[1]}x{img.shape[0]} but {files[0].name} "
                             f"is {first.shape[1]}x{first.shape[0]}")
        elif img.dtype != first.dtype:
            raise InputError(f"image {f} is {img.dtype} but {files[0].name} is {first.dtype}")
        images.append(img)
    return images


def _colour_map(values: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 BGR: a colour per projector coordinate, black where NaN."""
    ok = np.isfinite(values)
    level = np.zeros(values.shape, np.uint8)
    level[ok] = np.clip(np.round(values[ok] * (255.0 / max(size - 1, 1))), 0, 255)
    img = cv2.applyColorMap(level, cv2.COLORMAP_TURBO)
    img[~ok] = 0
    return img


def write_maps(result: DecodeResult, path_npz: str | os.PathLike[str],
               path_png: str | os.PathLike[str]) -> None:
    """Save decoded maps: data for programs and a picture for people.

    Parameters
    ----------
    result : DecodeResult
    path_npz : path
        NumPy archive with ``proj_x``, ``proj_y`` ((H, W) float32, projector
        pixels, NaN where invalid), ``mask`` ((H, W) bool), ``confidence``
        ((H, W) float32) and ``projector_size`` ((2,) int: width, height).
    path_png : path
        ``proj_x`` (left) and ``proj_y`` (right) side by side as colour maps
        (turbo: blue at 0, red at the projector's far edge), invalid black.

    Both files are written to a temporary file beside the target and renamed,
    so a reader never sees half a file.

    Raises
    ------
    InputError
        A file cannot be written (missing directory, no permission).
    """
    import io

    buf = io.BytesIO()
    np.savez_compressed(
        buf, proj_x=result.proj_x.astype(np.float32), proj_y=result.proj_y.astype(np.float32),
        mask=result.mask.astype(bool), confidence=result.confidence.astype(np.float32),
        projector_size=np.asarray(result.projector_size, np.int64))
    w, h = result.projector_size
    picture = np.hstack([_colour_map(result.proj_x, w), _colour_map(result.proj_y, h)])
    ok, png = cv2.imencode(".png", picture)
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
        raise InputError(f"cannot encode the map picture for {path_png}")
    atomic_write(Path(path_npz), buf.getvalue(), "decoded maps")
    atomic_write(Path(path_png), png.tobytes(), "map picture")


def parse_projector_size(text: str) -> tuple[int, int]:
    """``"1024x768"`` -> ``(1024, 768)``; for a ``--projector-size WxH`` option.

    Raises
    ------
    InputError
        ``projector size '...' is not WIDTHxHEIGHT (e.g. 1024x768)`` or a size
        out of range.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if m is None:
        raise InputError(f"projector size {text!r} is not WIDTHxHEIGHT (e.g. 1024x768)")
    size = int(m.group(1)), int(m.group(2))
    _check_size(*size, "projector")
    return size


def decode_folder(folder: str | os.PathLike[str], projector_size: tuple[int, int], *,
                  centred: bool = False, out: str | os.PathLike[str] | None = None
                  ) -> DecodeResult:
    """Read and decode a Gray-code capture folder; optionally save the maps.

    Parameters
    ----------
    folder : path
        Capture folder (see :func:`read_capture`).
    projector_size : (int, int)
        Projector ``(width, height)``, pixels.
    centred : bool
        Whether the capture used centred codes (see :class:`GrayCodeSpec`).
    out : path, optional
        Where to write the ``.npz`` maps; the picture goes beside it with the
        suffix ``.png`` (``maps.npz`` -> ``maps.png``).

    Returns
    -------
    DecodeResult

    Raises
    ------
    InputError
        A bad folder, capture or projector size, or an unwritable output.
    """
    try:
        width, height = projector_size
    except (TypeError, ValueError):
        raise InputError(f"projector size must be (width, height), got {projector_size!r}"
                         ) from None
    spec = GrayCodeSpec(width, height, centred=centred)
    result = decode_gray(read_capture(folder, spec), spec)
    if out is not None:
        out = Path(out)
        write_maps(result, out, out.with_suffix(".png"))
    return result
