"""Gray-code and phase-shift decoding as the frames arrive.

:func:`~scanner.processing.structured.gray.decode_gray` waits for the whole
capture.  :class:`IncrementalGrayDecoder` does the per-bit work (the code, the
contrast margin) and the running extremes of the light model as each frame
comes in, so that after the last frame only what needs the white and black
captures is left: the light model, the value tests of the doubtful pixels and
the result maps.  The result is identical to ``decode_gray`` on the same frames.

Frames may come in any order; a bit is added once its pattern, its inverse and
all more significant bits of its axis are in.  The decoder keeps references to
the frames it is given (as ``decode_gray`` does), so the caller must not write
into them before :meth:`IncrementalGrayDecoder.result`.
"""

from __future__ import annotations

import numpy as np

from scanner.errors import InputError
from scanner.processing.structured import gray_kernels
from scanner.processing.structured.common import (
    REASONS,
    DecodeResult,
    check_black_ratio,
    check_thresholds,
    grey_planes,
)
from scanner.processing.structured.gray import (
    AxisBits,
    AxisCode,
    GrayCodeSpec,
    LightModel,
    assemble_gray,
    light_from_extremes,
    light_model,
    outside,
    separation_images,
)
from scanner.processing.structured.phase import (
    FringeSums,
    PhaseGraySpec,
    assemble_phase,
    gray_axis,
    phase_axis,
)

__all__ = ["IncrementalGrayDecoder", "IncrementalPhaseDecoder"]


def _frame_plane(planes: dict[int, np.ndarray], n: int, index: int,
                 image: np.ndarray) -> tuple[int, np.ndarray, float]:
    """Check frame ``index`` of an ``n``-frame capture against those already taken;
    ``(index, grey plane, scale)`` (see ``grey_planes``).

    Raises
    ------
    InputError
        An index out of range or given twice, or a frame unlike the first.
    """
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or not 0 <= index < n:
        raise InputError(f"frame index must be an integer 0 to {n - 1}, got {index!r}")
    index = int(index)
    if index in planes:
        raise InputError(f"frame {index} was added already")
    (plane,), scale = grey_planes([image], 1, "one frame")
    if planes:
        first = next(iter(planes.values()))
        if plane.shape != first.shape:
            raise InputError(f"frame {index} is {plane.shape[1]}x{plane.shape[0]} but the "
                             f"first frame is {first.shape[1]}x{first.shape[0]}")
        if plane.dtype != first.dtype:
            raise InputError(f"frame {index} is {plane.dtype} but the first frame is "
                             f"{first.dtype}")
    return index, plane, scale


class IncrementalGrayDecoder:
    """Decode a Gray-code capture frame by frame; ``result()`` equals ``decode_gray``'s.

    Parameters
    ----------
    spec : GrayCodeSpec
        What is projected; frames are indexed in the order of ``spec.patterns()``.
    shadow_threshold, contrast_threshold, robust, black_ratio, separation_levels
        As for :func:`~scanner.processing.structured.gray.decode_gray`.

    Raises
    ------
    InputError
        A bad parameter.
    """

    def __init__(self, spec: GrayCodeSpec, *, shadow_threshold: float = 4.0,
                 contrast_threshold: float = 2.0, robust: bool = True,
                 black_ratio: float = 0.0,
                 separation_levels: tuple[int, int] = (1, 5)) -> None:
        check_thresholds(shadow_threshold=shadow_threshold,
                         contrast_threshold=contrast_threshold)
        check_black_ratio(black_ratio)
        self.spec = spec
        self._shadow_threshold = float(shadow_threshold)
        self._contrast_threshold = float(contrast_threshold)
        self._robust = bool(robust)
        self._black_ratio = float(black_ratio)
        self._separation = set(separation_images(spec, separation_levels))
        self._planes: dict[int, np.ndarray] = {}
        self._lmax: np.ndarray | None = None
        self._lmin: np.ndarray | None = None
        self._axes: list[AxisBits] = []
        self._scale = 1.0
        self._compiled = False
        self._flags: np.ndarray | None = None
        self._outputs: tuple[list[np.ndarray], np.ndarray, np.ndarray] | None = None
        # First pattern index and bit count of each axis.
        self._layout = ((0, spec.col_bits), (2 * spec.col_bits, spec.row_bits))

    @property
    def missing(self) -> list[int]:
        """Indices of the frames not added yet."""
        return [i for i in range(self.spec.n_images) if i not in self._planes]

    def add(self, index: int, image: np.ndarray) -> None:
        """Take frame ``index`` of the capture and do the work it allows.

        Parameters
        ----------
        index : int
            Position of the frame in ``spec.patterns()``, 0 to ``n_images - 1``.
        image : (H, W), (H, W, 1) or (H, W, 3|4) array
            uint8, uint16 or float, as for ``decode_gray``; every frame of one
            capture of one size and dtype.

        Raises
        ------
        InputError
            An index out of range or given twice, or a frame unlike the first.
        """
        first = not self._planes
        index, plane, scale = _frame_plane(self._planes, self.spec.n_images, index, image)
        if first:
            self._scale = scale
            self._axes = [AxisBits(plane.shape, plane.dtype, bits) for _, bits in self._layout]
            # Integer frames go through the compiled finish, which needs each axis's
            # smallest max(p, q) and largest min(p, q) over its bits.
            self._compiled = gray_kernels.AVAILABLE and plane.dtype.kind == "u"
            top = np.iinfo(plane.dtype).max if self._compiled else 0
            self._extremes = [(np.full(plane.shape, top, plane.dtype),
                               np.zeros(plane.shape, plane.dtype)) for _ in self._layout]
            # Fresh result maps cost a page fault per 4 KiB on first write, more than the
            # whole compiled pass: take them now, while the frames come in.
            self._outputs = gray_kernels.result_buffers(plane.size) if self._compiled else None
        self._planes[index] = plane
        if index in self._separation:
            if self._lmax is None:
                self._lmax, self._lmin = plane.copy(), plane.copy()
            else:
                np.maximum(self._lmax, plane, out=self._lmax)
                np.minimum(self._lmin, plane, out=self._lmin)
        for (start, bits), axis in zip(self._layout, self._axes, strict=True):
            # Bits go in most significant first (the Gray-to-binary chain needs them so).
            while len(axis.pairs) < bits:
                k = start + 2 * len(axis.pairs)
                if k not in self._planes or k + 1 not in self._planes:
                    break
                p, q = self._planes[k], self._planes[k + 1]
                axis.add(p, q)
                if self._compiled:
                    lo, hi = self._extremes[self._axes.index(axis)]
                    np.minimum(lo, np.maximum(p, q), out=lo)
                    np.maximum(hi, np.minimum(p, q), out=hi)
        if self._compiled and self._flags is None \
                and all(len(a.pairs) == bits for a, (_, bits) in zip(self._axes, self._layout,
                                                                        strict=True)):
            self._prepare(self._contrast_threshold * self._scale)

    def result(self) -> DecodeResult:
        """The decoded maps, as :func:`~scanner.processing.structured.gray.decode_gray`.

        Returns
        -------
        DecodeResult
            Integer-valued ``proj_x``, ``proj_y``; identical to ``decode_gray``'s.

        Raises
        ------
        InputError
            Frames are missing.
        """
        missing = self.missing
        if missing:
            raise InputError(f"frames {missing} of {self.spec.n_images} are missing; "
                             f"{self.spec.describe_capture()}")
        spec, scale = self.spec, self._scale
        t = self._contrast_threshold * scale
        if self._compiled:
            return self._compiled_result(t)
        assert self._lmax is not None and self._lmin is not None
        light = light_from_extremes(self._planes[spec.white_index],
                                    self._planes[spec.black_index], self._lmax, self._lmin,
                                    self._black_ratio, t, self._shadow_threshold * scale,
                                    self._robust)
        ax, ay = (axis.finish(t, light) for axis in self._axes)
        return assemble_gray(spec, light, ax, ay, t, scale, self._black_ratio)

    def _prepare(self, t: float) -> None:
        """What the result needs of the codes alone, once both axes are complete."""
        spec = self.spec
        if self._outputs is None:
            self._outputs = gray_kernels.result_buffers(self._axes[0].code.size)
        (px, py, conf, _, _), _, _ = self._outputs
        flags = np.zeros(self._axes[0].code.shape, np.uint8)
        for axis, v, (offset, size) in zip(self._axes, (px, py),
                                           ((spec.col_offset, spec.width),
                                            (spec.row_offset, spec.height)), strict=True):
            v = v.reshape(axis.code.shape)
            np.copyto(v, axis.code, casting="unsafe")
            if offset:
                v -= offset
            amb = axis.margin < t
            bad = outside(axis.code, offset, size)
            v[amb | bad] = np.nan
            flags |= amb
            flags |= bad.view(np.uint8) << 1
        np.copyto(conf.reshape(flags.shape), np.minimum(*(a.margin for a in self._axes)),
                  casting="unsafe")
        self._flags = flags

    def _compiled_result(self, t: float) -> DecodeResult:
        """:meth:`result` in one compiled pass over the pixels (integer frames)."""
        spec, planes = self.spec, self._planes
        shape = planes[0].shape
        if self._flags is None:
            self._prepare(t)
        assert self._outputs is not None and self._flags is not None
        maps, mask, reasons = self._outputs
        flags = self._flags
        self._outputs = self._flags = None  # the result owns the maps
        (sx, bx), (sy, by) = self._extremes
        pats = [gray_kernels.plane_list([planes[i] for i in range(start, start + 2 * bits)])
                for start, bits in self._layout]
        assert self._lmax is not None and self._lmin is not None
        gray_kernels.finish(
            planes[spec.white_index].ravel(), planes[spec.black_index].ravel(),
            self._lmax.ravel(), self._lmin.ravel(), flags.ravel(), sx.ravel(), bx.ravel(),
            sy.ravel(), by.ravel(), pats[0], pats[1], self._black_ratio, t,
            self._shadow_threshold * self._scale, self._robust, *maps[:2], mask, *maps[2:],
            reasons, self._scale)
        px, py, conf, direct, glob = (a.reshape(shape) for a in maps)
        return DecodeResult(
            proj_x=px, proj_y=py, mask=mask.reshape(shape), confidence=conf,
            invalid_reasons={name: reasons[k].reshape(shape) for k, name in enumerate(REASONS)},
            projector_size=(spec.width, spec.height), direct=direct, global_light=glob)


class IncrementalPhaseDecoder:
    """Decode a Gray-code + phase-shift capture frame by frame; ``result()`` equals
    :func:`~scanner.processing.structured.phase.decode_phase`'s.

    The light model and the coarse codes are worked out as soon as the Gray-code
    frames are in (they come first in ``spec.patterns()``), each axis's fringe
    sums grow as its fringes come, and an axis is unwrapped once its last fringe
    is in: after the capture's last frame only that axis and the assembly are
    left.

    Parameters
    ----------
    spec : PhaseGraySpec
        What is projected; frames are indexed in the order of ``spec.patterns()``.
    shadow_threshold, contrast_threshold, min_modulation, robust, black_ratio, separation_levels
        As for :func:`~scanner.processing.structured.phase.decode_phase`.

    Raises
    ------
    InputError
        A bad parameter.
    """

    def __init__(self, spec: PhaseGraySpec, *, shadow_threshold: float = 4.0,
                 contrast_threshold: float = 2.0, min_modulation: float = 3.0,
                 robust: bool = True, black_ratio: float = 0.0,
                 separation_levels: tuple[int, int] = (1, 5)) -> None:
        check_thresholds(shadow_threshold=shadow_threshold,
                         contrast_threshold=contrast_threshold, min_modulation=min_modulation)
        check_black_ratio(black_ratio)
        self.spec = spec
        self._shadow = float(shadow_threshold)
        self._contrast = float(contrast_threshold)
        self._min_modulation = float(min_modulation)
        self._robust = bool(robust)
        self._black_ratio = float(black_ratio)
        self._levels = separation_levels
        self._planes: dict[int, np.ndarray] = {}
        self._scale = 1.0
        self._light: LightModel | None = None
        self._codes: list[AxisCode] = []
        self._sums: list[FringeSums] = []
        self._axes: list[dict[str, np.ndarray] | None] = [None, None]

    @property
    def missing(self) -> list[int]:
        """Indices of the frames not added yet."""
        return [i for i in range(self.spec.n_images) if i not in self._planes]

    def add(self, index: int, image: np.ndarray) -> None:
        """Take frame ``index`` of the capture and do the work it allows.

        Raises
        ------
        InputError
            An index out of range or given twice, or a frame unlike the first.
        """
        first = not self._planes
        index, plane, scale = _frame_plane(self._planes, self.spec.n_images, index, image)
        if first:
            self._scale = scale
            self._sums = [FringeSums(plane.shape, self.spec.steps) for _ in range(2)]
        self._planes[index] = plane
        self._advance()

    def _advance(self) -> None:
        spec, g = self.spec, self.spec.gray
        planes, scale = self._planes, self._scale
        t = self._contrast * scale
        if self._light is None and all(i in planes for i in range(g.n_images)):
            gray = [planes[i] for i in range(g.n_images)]
            self._light = light_model(gray, g, self._black_ratio, self._levels, t,
                                      self._shadow * scale, self._robust)
            self._codes = [gray_axis(gray, spec, axis, t, self._light) for axis in (0, 1)]
        for axis, sums in enumerate(self._sums):
            first = g.n_images + axis * spec.steps
            # Fringes are summed in shift order, as wrapped_phase does (same rounding).
            while sums.added < spec.steps and first + sums.added in planes:
                sums.add(planes[first + sums.added])
            if sums.added == spec.steps and self._light is not None \
                    and self._axes[axis] is None:
                self._axes[axis] = phase_axis(spec, axis, self._codes[axis], sums.phase(),
                                              self._light, scale, self._min_modulation)

    def result(self) -> DecodeResult:
        """The decoded maps, identical to ``decode_phase``'s on the same frames.

        Raises
        ------
        InputError
            Frames are missing.
        """
        missing = self.missing
        if missing:
            raise InputError(f"frames {missing} of {self.spec.n_images} are missing; "
                             f"{self.spec.describe_capture()}")
        assert self._light is not None and self._axes[0] is not None \
            and self._axes[1] is not None
        return assemble_phase(self.spec, [self._axes[0], self._axes[1]], self._light,
                              self._scale)
