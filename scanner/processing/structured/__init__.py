"""Structured light for projector-camera rigs: pattern families and their decoding.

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

Where things are
----------------
``common``
    What every pattern family shares: :class:`DecodeResult`, the invalid-pixel
    :data:`REASONS`, turning a capture into grey planes, parameter checks.
``gray``
    Gray code: :class:`GrayCodeSpec`, :func:`decode_gray`, and the
    direct/global light model and bit decoding the other families reuse.
``phase``
    Phase shift: :class:`PhaseShiftSpec`, :class:`PhaseGraySpec`,
    :func:`wrapped_phase`, :func:`decode_phase`.
``gamma``
    Projector gamma of phase-shift fringes: :func:`estimate_gamma_phase`,
    :func:`estimate_gamma_flats`, :func:`refine_gamma`, :func:`compensate_phase`
    and the ripple it leaves, :func:`measure_ripple` (used by
    ``generic.decode_sequence``'s ``gamma``).

A new pattern family goes in a module of its own here: a frozen spec
dataclass (``n_images``, ``describe_capture()``, ``patterns()``) and a
``decode_<family>(images, spec, ...) -> DecodeResult``, built from the helpers
of ``common`` (and ``gray``, if it carries a Gray code), then re-exported
below.  Reading capture folders and writing the decoded maps is
:mod:`scanner.io.capture`.
"""

from __future__ import annotations

from scanner.processing.structured.common import (
    REASONS,
    DecodeResult,
    check_projector_size,
    parse_projector_size,
)
from scanner.processing.structured.gamma import (
    GammaEstimate,
    RippleMeasure,
    compensate_phase,
    estimate_gamma_flats,
    estimate_gamma_phase,
    measure_ripple,
    refine_gamma,
)
from scanner.processing.structured.gray import GrayCodeSpec, decode_gray
from scanner.processing.structured.phase import (
    PhaseGraySpec,
    PhaseShiftSpec,
    decode_phase,
    wrapped_phase,
)

__all__ = [
    "REASONS",
    "DecodeResult",
    "GammaEstimate",
    "GrayCodeSpec",
    "PhaseGraySpec",
    "PhaseShiftSpec",
    "RippleMeasure",
    "check_projector_size",
    "compensate_phase",
    "decode_gray",
    "decode_phase",
    "estimate_gamma_flats",
    "estimate_gamma_phase",
    "measure_ripple",
    "parse_projector_size",
    "refine_gamma",
    "wrapped_phase",
]
