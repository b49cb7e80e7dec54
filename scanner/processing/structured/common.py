"""What every structured-light pattern family shares: the result, the reasons, input checks.

Thresholds are in 8-bit levels; a ``uint16`` capture is read as 8-bit levels
times 257 (see :mod:`scanner.processing.structured`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from scanner.errors import InputError

__all__ = [
    "REASONS",
    "DecodeResult",
    "attribute_reasons",
    "check_black_ratio",
    "check_projector_size",
    "check_thresholds",
    "grey_planes",
    "parse_projector_size",
]

REASONS = ("shadow", "low_contrast", "ambiguous", "indirect", "unwrap", "out_of_range")
"""Invalid-pixel reasons, in the order a pixel is attributed to them (first that applies)."""

# 65535 / 255: a uint16 level per 8-bit level.
_U16_PER_U8 = 257.0


def check_projector_size(width: object, height: object, what: str) -> None:
    """Check a projector size given in pixels.

    Parameters
    ----------
    width, height : object
        Must be integers (not bools) from 2 to 32768.
    what : str
        What the size is of, to start the message (e.g. ``"projector"``).

    Raises
    ------
    InputError
        ``<what> width must be an integer, got ...`` or ``... must be 2 to
        32768 pixels, got ...``.
    """
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise InputError(f"{what} {name} must be an integer, got {v!r}")
        if not 2 <= int(v) <= 32768:
            raise InputError(f"{what} {name} must be 2 to 32768 pixels, got {v}")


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
    check_projector_size(*size, "projector")
    return size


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


def grey_planes(images: Sequence[np.ndarray], n_expected: int, what: str
                ) -> tuple[list[np.ndarray], float]:
    """Check a capture and turn it into grey planes of one dtype.

    Parameters
    ----------
    images : sequence of (H, W), (H, W, 1) or (H, W, 3|4) arrays
        uint8, uint16 or float; colour is BGR(A).
    n_expected : int
        Images the capture must have.
    what : str
        What a capture of the spec holds (``spec.describe_capture()``), for
        the message when the count is wrong.

    Returns
    -------
    planes : list of (H, W) arrays
        Grey, C-contiguous, all of the input's dtype (float64 becomes
        float32); no copy for contiguous grey input.
    scale : float
        Native units per 8-bit level: 257 for uint16, else 1.

    Raises
    ------
    InputError
        Wrong number of images, an unsupported dtype or shape, or images of
        different sizes or dtypes.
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


def attribute_reasons(flags: dict[str, np.ndarray], shape: tuple[int, ...]
                      ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The valid mask and disjoint reason masks: each invalid pixel under its first reason.

    Parameters
    ----------
    flags : dict of str to (H, W) bool arrays
        Pixels each reason of :data:`REASONS` applies to (overlapping); a
        reason missing from the dict applies nowhere.
    shape : (int, int)
        ``(H, W)``.

    Returns
    -------
    mask : (H, W) bool array
        Pixels no reason applies to.
    reasons : dict of str to (H, W) bool arrays
        One entry per name of :data:`REASONS`, in that order of precedence:
        disjoint, and with ``mask`` they cover the image.
    """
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


def check_thresholds(**values: float) -> None:
    """Check decoding thresholds given by name (8-bit levels).

    Raises
    ------
    InputError
        ``<name> must be a number of at least 0, got ...`` for the first that
        is not a finite number >= 0.
    """
    for name, v in values.items():
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
            raise InputError(f"{name} must be a number of at least 0, got {v!r}")


def check_black_ratio(b: float) -> None:
    """Check the projector's black-to-white ratio ``b`` (0 <= b < 1).

    Raises
    ------
    InputError
        ``black_ratio must be at least 0 and less than 1, got ...``.
    """
    if not (isinstance(b, (int, float, np.floating)) and 0.0 <= b < 1.0):
        raise InputError(f"black_ratio must be at least 0 and less than 1, got {b!r}")
