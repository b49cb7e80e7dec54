"""Gray-code and phase-shift decoding as the frames arrive.

:func:`~scanner.processing.structured.gray.decode_gray` and
:func:`~scanner.processing.structured.phase.decode_phase` wait for the whole
capture.  :class:`IncrementalGrayDecoder` and :class:`IncrementalPhaseDecoder`
do each frame's share of the work as it comes: the bits of the codes and their
margins, the light model as soon as the white, black and separation frames
are in, the value tests of the doubtful pixels against it, the fringes' phase.
The results are identical to ``decode_gray`` / ``decode_phase`` on the same
frames, in any order of the frames.

What is left after the last frame depends on which frame that is.  A scan
projects the patterns in :func:`capture_order`: the frames the light model
needs first, one Gray-code pair last, so that after the last frame only that
bit and one compiled pass over the pixels are left (unwrapping that axis too,
for phase shift): the maps are ready a few milliseconds after the last frame.

The decoders keep references to the frames they are given (as ``decode_gray``
does), so the caller must not write into them before ``result()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scanner.errors import InputError
from scanner.processing.structured import gray_kernels, phase_kernels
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
    separation_images,
)
from scanner.processing.structured.phase import (
    FringeSums,
    PhaseGraySpec,
    assemble_phase,
    gray_axis,
    phase_axis,
)

__all__ = ["IncrementalGrayDecoder", "IncrementalPhaseDecoder", "capture_order"]


def capture_order(spec: GrayCodeSpec | PhaseGraySpec,
                  separation_levels: tuple[int, int] = (1, 5)) -> list[int]:
    """The order to project a capture in so that its maps are ready soonest.

    White, black and the separation patterns first (the light model needs
    them), then the other patterns, phase-shift fringes last but for one
    Gray-code pair of the rows, which the decoding uses and the light model
    does not: after the last frame, only that bit and one pass are left.

    Parameters
    ----------
    spec : GrayCodeSpec or PhaseGraySpec
    separation_levels : (int, int)
        As given to the decoder.

    Returns
    -------
    list of int
        A permutation of ``range(spec.n_images)``: indices into ``spec.patterns()``.
    """
    g = spec.gray if isinstance(spec, PhaseGraySpec) else spec
    sep = separation_images(g, separation_levels)
    used = g.row_bits - (spec.coarse_drop if isinstance(spec, PhaseGraySpec) else 0)
    start = 2 * g.col_bits
    # The finest row bit the decoding uses that the light model does not.
    last = next(([start + 2 * k, start + 2 * k + 1] for k in range(used - 1, -1, -1)
                 if start + 2 * k not in sep), [])
    head = [g.white_index, g.black_index, *sep]
    order = head + [i for i in range(2 * (g.col_bits + g.row_bits))
                    if i not in head and i not in last]
    order += list(range(g.n_images, spec.n_images)) + last
    return order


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


class _Light:
    """The light model of a Gray code, worked out once its frames are in.

    ``model`` is :func:`~scanner.processing.structured.gray.light_model`'s
    result on the same frames, or None while frames are missing.
    """

    def __init__(self, spec: GrayCodeSpec, levels: tuple[int, int], black_ratio: float,
                 t: float, shadow_t: float, robust: bool) -> None:
        self._spec = spec
        self._sep = set(separation_images(spec, levels))
        self._args = (black_ratio, t, shadow_t, robust)
        self._seen = 0
        self._lmax: np.ndarray | None = None
        self._lmin: np.ndarray | None = None
        self.model: LightModel | None = None

    def add(self, index: int, planes: dict[int, np.ndarray]) -> bool:
        """Take frame ``index`` (already in ``planes``); True when the model is new."""
        plane = planes[index]
        if index in self._sep:
            self._seen += 1
            if self._lmax is None:
                self._lmax, self._lmin = plane.copy(), plane.copy()
            else:
                np.maximum(self._lmax, plane, out=self._lmax)
                np.minimum(self._lmin, plane, out=self._lmin)
        spec = self._spec
        if self.model is not None or self._seen < len(self._sep) \
                or spec.white_index not in planes or spec.black_index not in planes:
            return False
        assert self._lmax is not None and self._lmin is not None
        self.model = light_from_extremes(planes[spec.white_index], planes[spec.black_index],
                                         self._lmax, self._lmin, *self._args)
        self._lmax = self._lmin = None
        return True


class _AxisGray:
    """One axis's Gray code built bit by bit in any order (compiled, integer planes).

    Parameters
    ----------
    start : int
        Capture index of the axis's first pattern.
    n_bits : int
        Its most significant bits that are decoded.
    plane : (H, W) array
        A frame of the capture (its size and dtype).
    """

    def __init__(self, start: int, n_bits: int, plane: np.ndarray) -> None:
        self.start, self.n_bits = start, n_bits
        self.gray = np.zeros(plane.size, np.uint16 if n_bits <= 16 else np.uint32)
        self.margin = np.full(plane.size, np.iinfo(plane.dtype).max, plane.dtype)
        self._pairs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._undecided: np.ndarray | None = None

    @property
    def complete(self) -> bool:
        """Whether all its bits are in."""
        return len(self._pairs) == self.n_bits

    def add(self, index: int, planes: dict[int, np.ndarray], light: LightModel | None) -> None:
        """Add the bit of frame ``index`` if it is one of this axis's and both halves are in."""
        k = (index - self.start) // 2
        if not 0 <= k < self.n_bits or k in self._pairs:
            return
        i = self.start + 2 * k
        if i not in planes or i + 1 not in planes:
            return
        p, q = planes[i].ravel(), planes[i + 1].ravel()
        gray_kernels.add_pair(p, q, 1 << (self.n_bits - 1 - k), self.gray, self.margin)
        self._pairs[k] = (p, q)
        if light is not None:
            self._test(p, q, light)

    def light_known(self, light: LightModel) -> None:
        """Run the value tests of the bits already in, now that the light model is known."""
        for p, q in self._pairs.values():
            self._test(p, q, light)

    def _test(self, p: np.ndarray, q: np.ndarray, light: LightModel) -> None:
        # AxisBits.finish's value tests, bit by bit: only the doubtful pixels.
        if self._undecided is None:
            self._undecided = np.zeros(light.doubtful.size, bool)
        if light.doubtful.size == 0:
            return
        ps, qs = p[light.doubtful], q[light.doubtful]
        sure = np.maximum(ps, qs) >= light.sure_hi
        sure |= np.minimum(ps, qs) <= light.sure_lo
        self._undecided |= ~sure

    def indirect(self, light: LightModel) -> np.ndarray:
        """Flat indices of the pixels no value test decides on this axis."""
        if self._undecided is None or light.doubtful.size == 0:
            return np.zeros(0, np.intp)
        return light.doubtful[self._undecided]

    def axis_code(self, shape: tuple[int, ...], t: float, light: LightModel) -> AxisCode:
        """The :class:`AxisCode` that ``decode_axis`` gives on the same bits."""
        code = self.gray.astype(np.uint16 if self.n_bits <= 16 else np.int64)
        shift = 1
        while shift < self.n_bits:
            code ^= code >> shift
            shift *= 2
        indirect = np.zeros(self.gray.size, bool)
        indirect[self.indirect(light)] = True
        margin = self.margin.reshape(shape)
        return AxisCode(code.reshape(shape), margin < t, indirect.reshape(shape), margin)


def _reasons_dict(reasons: np.ndarray, shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    return {name: reasons[k].reshape(shape) for k, name in enumerate(REASONS)}


class IncrementalGrayDecoder:
    """Decode a Gray-code capture frame by frame; ``result()`` equals ``decode_gray``'s.

    Parameters
    ----------
    spec : GrayCodeSpec
        What is projected; frames are indexed in the order of ``spec.patterns()``
        and may come in any order (:func:`capture_order` is the quickest).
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
        self._levels = separation_levels
        self._planes: dict[int, np.ndarray] = {}
        self._scale = 1.0
        self._light: _Light | None = None
        self._compiled = False
        self._codes: list[_AxisGray] = []   # compiled path
        self._bits: list[AxisBits] = []     # numpy path: bits most significant first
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
            self._start(plane, scale)
        self._planes[index] = plane
        assert self._light is not None
        new_light = self._light.add(index, self._planes)
        light = self._light.model
        if not self._compiled:
            for (start, bits), axis in zip(self._layout, self._bits, strict=True):
                # Bits go in most significant first (the Gray-to-binary chain needs them so).
                while len(axis.pairs) < bits:
                    k = start + 2 * len(axis.pairs)
                    if k not in self._planes or k + 1 not in self._planes:
                        break
                    axis.add(self._planes[k], self._planes[k + 1])
            return
        for axis in self._codes:
            axis.add(index, self._planes, None if new_light else light)
            if new_light:
                assert light is not None
                axis.light_known(light)
        if new_light and self._outputs is not None:
            assert light is not None
            # assemble_gray's in-place scaling of the light maps, into the result's own.
            direct, glob = self._outputs[0][3:]
            np.copyto(direct, light.direct.ravel())
            np.copyto(glob, light.global_light.ravel())
            if self._scale != 1.0:
                direct /= np.float32(self._scale)
                glob /= np.float32(self._scale)

    def _start(self, plane: np.ndarray, scale: float) -> None:
        self._scale = scale
        self._light = _Light(self.spec, self._levels, self._black_ratio,
                             self._contrast_threshold * scale,
                             self._shadow_threshold * scale, self._robust)
        # Integer frames take the compiled path; its result maps are written once now,
        # while the frames come in (a fresh map costs a page fault per 4 KiB on first
        # write, more than the whole last pass).
        self._compiled = gray_kernels.AVAILABLE and plane.dtype.kind == "u"
        if self._compiled:
            self._codes = [_AxisGray(start, bits, plane) for start, bits in self._layout]
            self._outputs = gray_kernels.result_buffers(plane.size)
        else:
            self._bits = [AxisBits(plane.shape, plane.dtype, bits) for _, bits in self._layout]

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
        assert self._light is not None and self._light.model is not None
        spec, scale, light = self.spec, self._scale, self._light.model
        t = self._contrast_threshold * scale
        if not self._compiled:
            ax, ay = (axis.finish(t, light) for axis in self._bits)
            # assemble_gray scales the light maps in place: give it its own.
            own = LightModel(**{**vars(light), "direct": light.direct.copy(),
                                "global_light": light.global_light.copy()})
            return assemble_gray(spec, own, ax, ay, t, scale, self._black_ratio)
        shape = self._planes[0].shape
        cx, cy = self._codes
        indirect = np.zeros(cx.gray.size, np.uint8)
        indirect[cx.indirect(light)] |= 1
        indirect[cy.indirect(light)] |= 2
        if self._outputs is None:  # result() again: maps of its own
            self._outputs = gray_kernels.result_buffers(cx.gray.size)
            direct, glob = self._outputs[0][3:]
            np.divide(light.direct.ravel(), np.float32(scale), out=direct)
            np.divide(light.global_light.ravel(), np.float32(scale), out=glob)
        maps, mask, reasons = self._outputs
        self._outputs = None  # the result owns the maps
        px, py, conf, direct, glob = maps
        gray_kernels.assemble(cx.gray, cy.gray, cx.margin, cy.margin, light.shadow.ravel(),
                              light.low.ravel(), light.direct.ravel(), indirect, t,
                              spec.col_offset, spec.width, spec.row_offset, spec.height,
                              self._black_ratio, px, py, mask, conf, reasons)
        return DecodeResult(
            proj_x=px.reshape(shape), proj_y=py.reshape(shape), mask=mask.reshape(shape),
            confidence=conf.reshape(shape), invalid_reasons=_reasons_dict(reasons, shape),
            projector_size=(spec.width, spec.height), direct=direct.reshape(shape),
            global_light=glob.reshape(shape))


class IncrementalPhaseDecoder:
    """Decode a Gray-code + phase-shift capture frame by frame; ``result()`` equals
    :func:`~scanner.processing.structured.phase.decode_phase`'s.

    The light model is worked out as soon as its Gray-code frames are in, each
    axis's fringe sums grow as its fringes come, and an axis is unwrapped once its
    code and its fringes are in.  When the last frames missing are one axis's
    Gray-code pairs (as in :func:`capture_order`), everything else is prepared
    before they come and that axis is unwrapped in one compiled pass at the end.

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
        self._light: _Light | None = None
        self._compiled = False
        self._codes: list[_AxisGray] = []
        self._sums: list[FringeSums] = []
        self._wrapped: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = [None, None]
        self._axes: list[dict[str, np.ndarray] | None] = [None, None]
        self._last: dict[str, Any] | None = None  # the prepared last axis
        self._outputs: dict[str, np.ndarray] | None = None
        self._given = False  # whether a result owns the prepared maps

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
        spec, g = self.spec, self.spec.gray
        if first:
            self._scale = scale
            self._light = _Light(g, self._levels, self._black_ratio, self._contrast * scale,
                                 self._shadow * scale, self._robust)
            self._sums = [FringeSums(plane.shape, spec.steps) for _ in range(2)]
            self._compiled = phase_kernels.AVAILABLE and plane.dtype.kind == "u"
            if self._compiled:
                used = max(g.col_bits - spec.coarse_drop, 0), max(g.row_bits - spec.coarse_drop, 0)
                self._codes = [_AxisGray(0, used[0], plane),
                               _AxisGray(2 * g.col_bits, used[1], plane)]
        self._planes[index] = plane
        assert self._light is not None
        new_light = index < g.n_images and self._light.add(index, self._planes)
        for axis in self._codes:
            axis.add(index, self._planes, None if new_light else self._light.model)
            if new_light:
                assert self._light.model is not None
                axis.light_known(self._light.model)
        self._advance()

    def _advance(self) -> None:
        spec, planes = self.spec, self._planes
        light = self._light.model if self._light is not None else None
        t = self._contrast * self._scale
        for axis, sums in enumerate(self._sums):
            first = spec.gray.n_images + axis * spec.steps
            # Fringes are summed in shift order, as wrapped_phase does (same rounding).
            while sums.added < spec.steps and first + sums.added in planes:
                sums.add(planes[first + sums.added])
            if sums.added == spec.steps and self._wrapped[axis] is None:
                self._wrapped[axis] = sums.phase()
        if light is None:
            return
        for axis in (0, 1):
            wrapped = self._wrapped[axis]
            if self._axes[axis] is not None or wrapped is None \
                    or (self._last is not None and self._last["axis"] == axis):
                continue
            if self._compiled:
                if not self._codes[axis].complete:
                    continue
                code = self._codes[axis].axis_code(planes[spec.gray.black_index].shape, t, light)
            elif any(i not in planes for i in range(spec.gray.n_images)):
                continue
            else:
                gray = [planes[i] for i in range(spec.gray.n_images)]
                code = gray_axis(gray, spec, axis, t, light)
            self._axes[axis] = phase_axis(spec, axis, code, wrapped, light, self._scale,
                                          self._min_modulation)
        if self._compiled and self._last is None:
            self._prepare_last(light)

    def _prepare_last(self, light: LightModel) -> None:
        """All but one axis's Gray-code bits in: everything else of the result, now."""
        waiting = [a for a in (0, 1) if self._axes[a] is None]
        if len(waiting) != 1 or self._wrapped[waiting[0]] is None:
            return
        axis = waiting[0]
        other = self._axes[1 - axis]
        assert other is not None
        f = phase_kernels.FLAGS
        wrapped = self._wrapped[axis]
        assert wrapped is not None
        _, mod, off = wrapped
        scale = self._scale
        # phase_axis's modulation test and confidence of the last axis: no code needed.
        low = mod / scale < float(self._min_modulation)
        visible = off - light.ambient
        conf = np.clip(mod / np.maximum(visible, 1e-6), 0.0, 1.0)
        flags = np.zeros(light.shadow.shape, np.uint8)
        for name, a in (("shadow", light.shadow), ("low_direct", light.low),
                        ("low", other["low"]), ("ambiguous", other["ambiguous"]),
                        ("indirect", other["indirect"]), ("unwrap", other["unwrap"]),
                        ("range", other["range"])):
            flags[a] |= f[name]
        proj_other = np.where(flags == 0, other["x"], np.float32(np.nan)).astype(np.float32)
        flags[low] |= f["low_last"]
        self._last = {
            "axis": axis, "flags": flags.ravel(),
            "conf_known": np.minimum(other["conf"], conf).ravel(), "proj_other": proj_other,
            "direct": (light.direct / scale).astype(np.float32),
            "global": (light.global_light / scale).astype(np.float32),
        }
        self._outputs = _last_buffers(flags.size)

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
        assert self._light is not None and self._light.model is not None
        light = self._light.model
        if self._last is None:
            assert self._axes[0] is not None and self._axes[1] is not None
            return assemble_phase(self.spec, [self._axes[0], self._axes[1]], light,
                                  self._scale)
        return self._unwrap_last(light)

    def _unwrap_last(self, light: LightModel) -> DecodeResult:
        spec, g, last = self.spec, self.spec.gray, self._last
        assert last is not None
        axis = int(last["axis"])
        code = self._codes[axis]
        wrapped = self._wrapped[axis]
        assert wrapped is not None
        indirect = np.zeros(code.gray.size, np.uint8)
        indirect[code.indirect(light)] = 1
        offset, size = (g.col_offset, g.width) if axis == 0 else (g.row_offset, g.height)
        out = self._outputs or _last_buffers(code.gray.size)
        self._outputs = None  # the result owns the maps
        phase_kernels.unwrap_last(
            code.gray, code.margin, indirect, wrapped[0].ravel(), last["flags"],
            last["conf_known"], t=self._contrast * self._scale, drop=spec.coarse_drop,
            offset=offset, period=spec.period_px, size=size, proj=out["proj"],
            mask=out["mask"], conf=out["conf"], reasons=out["reasons"])
        shape = light.shadow.shape
        # The first result owns the prepared maps, a later one gets copies.
        mine = [last[k].copy() if self._given else last[k] for k in
                ("proj_other", "direct", "global")]
        self._given = True
        projs = [mine[0], out["proj"].reshape(shape)]
        if axis == 0:
            projs.reverse()
        return DecodeResult(
            proj_x=projs[0], proj_y=projs[1], mask=out["mask"].reshape(shape),
            confidence=out["conf"].reshape(shape),
            invalid_reasons=_reasons_dict(out["reasons"], shape),
            projector_size=(g.width, g.height), direct=mine[1], global_light=mine[2])


def _last_buffers(n: int) -> dict[str, np.ndarray]:
    """Written-to (so mapped) outputs of :func:`phase_kernels.unwrap_last` for ``n`` pixels:
    a fresh map costs a page fault per 4 KiB on first write, more than the pass."""
    out = {"proj": np.empty(n, np.float32), "conf": np.empty(n, np.float32),
           "mask": np.empty(n, bool), "reasons": np.empty((len(REASONS), n), bool)}
    for a in out.values():
        a.fill(0)  # np.zeros would map its pages lazily, on first write
    return out
