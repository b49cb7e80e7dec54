"""Phase-shift fringes, alone or with a Gray code, and their decoding to subpixel coordinates."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from scanner.errors import InputError
from scanner.processing.structured.common import (
    DecodeResult,
    attribute_reasons,
    check_black_ratio,
    check_projector_size,
    check_thresholds,
    grey_planes,
)
from scanner.processing.structured.gray import (
    AxisCode,
    GrayCodeSpec,
    LightModel,
    decode_axis,
    light_model,
)

__all__ = ["FringeSums", "PhaseGraySpec", "PhaseShiftSpec", "assemble_phase", "decode_phase",
           "gray_axis", "phase_axis", "wrapped_phase"]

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
        check_projector_size(self.width, self.height, "projector")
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
    sums = FringeSums(np.shape(fringes[0]), n)
    for img in fringes:
        sums.add(img)
    return sums.phase()


class FringeSums:
    """The running sums of :func:`wrapped_phase`, fringe by fringe (in shift order).

    Parameters
    ----------
    shape : (int, int)
        ``(H, W)`` of the images.
    steps : int
        N, the phase shifts.
    """

    def __init__(self, shape: tuple[int, ...], steps: int) -> None:
        self.steps = int(steps)
        self.added = 0
        self._s = np.zeros(shape, np.float32)
        self._c = np.zeros_like(self._s)
        self._a = np.zeros_like(self._s)

    def add(self, image: np.ndarray) -> None:
        """Add the next fringe image (shift ``added``)."""
        f = np.asarray(image, np.float32)
        delta = 2.0 * np.pi * self.added / self.steps
        self._s += np.float32(math.sin(delta)) * f
        self._c += np.float32(math.cos(delta)) * f
        self._a += f
        self.added += 1

    def phase(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wrapped phase, modulation and offset (see :func:`wrapped_phase`)."""
        s, c, a, n = self._s, self._c, self._a, self.steps
        return _phase_of(s, c, a, n)


def _phase_of(s: np.ndarray, c: np.ndarray, a: np.ndarray, n: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    planes, scale = grey_planes(images, spec.n_images, spec.describe_capture())
    check_thresholds(shadow_threshold=shadow_threshold, contrast_threshold=contrast_threshold,
                      min_modulation=min_modulation)
    check_black_ratio(black_ratio)
    g = spec.gray
    t = float(contrast_threshold) * scale
    light = light_model(planes[:g.n_images], g, black_ratio, separation_levels, t,
                         float(shadow_threshold) * scale, robust)
    axes = []
    for axis in (0, 1):
        ax = gray_axis(planes, spec, axis, t, light)
        first = g.n_images + axis * spec.steps
        wrapped = wrapped_phase(planes[first:first + spec.steps])
        axes.append(phase_axis(spec, axis, ax, wrapped, light, scale, min_modulation))
    return assemble_phase(spec, axes, light, scale)


def gray_axis(planes: Sequence[np.ndarray], spec: PhaseGraySpec, axis: int, t: float,
              light: LightModel) -> AxisCode:
    """The coarse Gray code of one axis (0: columns, 1: rows) of a phase capture."""
    g = spec.gray
    start, bits = (0, g.col_bits) if axis == 0 else (2 * g.col_bits, g.row_bits)
    return decode_axis(list(planes), start, max(bits - spec.coarse_drop, 0), t, light)


def phase_axis(spec: PhaseGraySpec, axis: int, ax: AxisCode,
               wrapped: tuple[np.ndarray, np.ndarray, np.ndarray], light: LightModel,
               scale: float, min_modulation: float) -> dict[str, np.ndarray]:
    """One axis of :func:`decode_phase`: the unwrapped coordinate and its flags."""
    g = spec.gray
    offset, size = (g.col_offset, g.width) if axis == 0 else (g.row_offset, g.height)
    p = float(spec.period_px)
    drop = spec.coarse_drop
    half_block = (2**drop - 1) / 2.0
    # Largest honest |x - coarse| (half a block; half a pixel when no bit is dropped),
    # plus an eighth of a period for blur.
    tol = 2.0 ** (drop - 1) + p / 8.0
    coarse = ax.code.astype(np.float32) * 2**drop + half_block - offset
    phase, mod, off = wrapped
    frac = phase * np.float32(p / (2.0 * np.pi))
    x = frac + np.float32(p) * np.round((coarse - frac) / np.float32(p))
    mod_levels = mod / scale
    visible = off - light.ambient
    conf = np.clip(mod / np.maximum(visible, 1e-6), 0.0, 1.0)
    return {
        "x": x.astype(np.float32), "conf": conf,
        "low": mod_levels < float(min_modulation),
        "ambiguous": ax.ambiguous, "indirect": ax.indirect,
        "unwrap": np.abs(x - coarse) > tol,
        "range": (x < -0.5) | (x >= size - 0.5),
    }


def assemble_phase(spec: PhaseGraySpec, axes: list[dict[str, np.ndarray]], light: LightModel,
                   scale: float) -> DecodeResult:
    """The :class:`DecodeResult` of :func:`decode_phase` from its two :func:`phase_axis`."""
    g = spec.gray
    shadow, low_direct = light.shadow, light.low
    ax_, ay_ = axes
    flags = {
        "shadow": shadow,
        "low_contrast": low_direct | ax_["low"] | ay_["low"],
        "ambiguous": ax_["ambiguous"] | ay_["ambiguous"],
        "indirect": ax_["indirect"] | ay_["indirect"],
        "unwrap": ax_["unwrap"] | ay_["unwrap"],
        "out_of_range": ax_["range"] | ay_["range"],
    }
    mask, reasons = attribute_reasons(flags, shadow.shape)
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
