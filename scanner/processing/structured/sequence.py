"""Pattern sequences as data: what each frame of a structured-light capture shows.

A :class:`PatternSequence` lists a capture's frames in order as blocks:

* :class:`GrayBlock`: a Gray code of projector columns (``axis="x"``) or rows
  (``"y"``): ``bits`` bit planes, most significant first (or last), each
  optionally followed by its inverse; each code spans ``cell_px`` projector
  pixels (a coarser code than one per pixel) and code ``offset + k`` lights
  cell ``k``;
* :class:`PhaseBlock`: an N-step phase shift along an axis: frame ``k`` shows
  ``0.5 + 0.5 cos(2 pi u / period_px - offset_k)`` at projector coordinate
  ``u`` (pixel centres at integers), optionally written through a gamma;
* :class:`FlatBlock`: one uniform frame (white, black, a grey level or a colour).

The same description generates the patterns (:meth:`PatternSequence.patterns`)
and tells a decoder which frame is which (:meth:`PatternSequence.roles`).  A
sequence is stored as JSON (:meth:`PatternSequence.to_dict`,
:func:`load_sequence`)::

    {"format": "triscan-pattern-sequence", "version": 1, "name": "mine",
     "projector": [1024, 768],
     "frames": [{"kind": "gray", "axis": "x", "inverse": true},
                {"kind": "phase", "axis": "x", "steps": 4, "period_px": 32},
                {"kind": "white"}, {"kind": "black"}]}

Presets (:data:`PRESETS`, by name in :func:`load_sequence`) describe the
captures of other tools: OpenCV's ``GrayCodePattern``, SLStudio's Gray code,
2x3 phase shift and calibration sequence, and kamino410/phase-shifting's order.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import InputError

__all__ = ["FORMAT", "PRESETS", "FlatBlock", "FrameRole", "GrayBlock", "PatternSequence",
           "PhaseBlock", "load_sequence"]

FORMAT = "triscan-pattern-sequence"
_AXES = ("x", "y")


def _gray(values: np.ndarray) -> np.ndarray:
    return values ^ (values >> 1)


@dataclass(frozen=True)
class GrayBlock:
    """A Gray code along one projector axis.

    Parameters
    ----------
    axis : str
        ``"x"`` (columns: vertical stripes) or ``"y"`` (rows).
    bits : int or None
        Bit planes; None: enough for every cell, ``ceil(log2(cells))``.
    inverse : bool
        Each bit plane is followed by its inverse.
    cell_px : int
        Projector pixels per code (1: one code per column or row).
    offset : int
        Code of the first cell.
    msb_first : bool
        The most significant bit plane comes first.
    """

    axis: str
    bits: int | None = None
    inverse: bool = True
    cell_px: int = 1
    offset: int = 0
    msb_first: bool = True
    kind: str = field(default="gray", init=False)

    def n_bits(self, size: int) -> int:
        """Bit planes for a projector axis of ``size`` pixels."""
        if self.bits is not None:
            return self.bits
        cells = -(-size // self.cell_px)
        return max(1, (cells + self.offset - 1).bit_length())

    def n_frames(self, size: int) -> int:
        """Frames of this block for an axis of ``size`` pixels."""
        return self.n_bits(size) * (2 if self.inverse else 1)


@dataclass(frozen=True)
class PhaseBlock:
    """An N-step phase shift along one projector axis.

    Parameters
    ----------
    axis : str
        ``"x"`` or ``"y"``.
    steps : int
        Frames (at least 3).
    period_px : float
        Fringe period, projector pixels.
    offsets_deg : sequence of float or None
        Phase offset of each frame, degrees; None: ``360 k / steps``.
    gamma : float
        Values are written as ``255 * v ** gamma`` (1: linear; a capture made
        through a display's gamma has non-sinusoidal fringes).
    """

    axis: str
    steps: int
    period_px: float
    offsets_deg: tuple[float, ...] | None = None
    gamma: float = 1.0
    kind: str = field(default="phase", init=False)

    def offsets_rad(self) -> np.ndarray:
        """(steps,) phase offsets, radians."""
        if self.offsets_deg is None:
            return 2.0 * np.pi * np.arange(self.steps) / self.steps
        return np.deg2rad(np.asarray(self.offsets_deg, np.float64))

    def n_frames(self, size: int) -> int:
        """Frames of this block (``steps``)."""
        return self.steps


@dataclass(frozen=True)
class FlatBlock:
    """One uniform frame.

    Parameters
    ----------
    kind : str
        ``"white"``, ``"black"`` or ``"flat"`` (``level`` or ``colour``).
    level : int
        Grey level 0-255 of a ``"flat"`` frame.
    colour : (int, int, int) or None
        BGR colour of a ``"flat"`` frame (overrides ``level``).
    """

    kind: str
    level: int = 255
    colour: tuple[int, int, int] | None = None

    def n_frames(self, size: int) -> int:
        """Frames of this block (1)."""
        return 1

    @property
    def value(self) -> int | tuple[int, int, int]:
        """The frame's grey level or BGR colour."""
        if self.kind == "white":
            return 255
        if self.kind == "black":
            return 0
        return self.colour if self.colour is not None else self.level


Block = GrayBlock | PhaseBlock | FlatBlock


@dataclass(frozen=True)
class FrameRole:
    """What one frame of a capture is.

    Attributes
    ----------
    block : int
        Index of its block in :attr:`PatternSequence.frames`.
    kind : str
        ``"gray"``, ``"phase"``, ``"white"``, ``"black"`` or ``"flat"``.
    axis : str or None
        ``"x"`` or ``"y"`` for codes and fringes.
    index : int
        Gray: the bit plane (0 = first shown); phase: the step; else 0.
    inverse : bool
        A Gray bit plane's inverse.
    """

    block: int
    kind: str
    axis: str | None
    index: int
    inverse: bool = False

    def describe(self) -> str:
        """E.g. ``"Gray x bit 3 inverse"``, for messages."""
        if self.kind == "gray":
            return f"Gray {self.axis} bit {self.index}" + (" inverse" if self.inverse else "")
        if self.kind == "phase":
            return f"phase {self.axis} step {self.index}"
        return self.kind


@dataclass(frozen=True)
class PatternSequence:
    """A capture's frames in order (see the module docstring).

    Parameters
    ----------
    name : str
        For messages and reports.
    projector : (int, int)
        Projector (pattern) size ``(width, height)``, pixels.
    frames : tuple of blocks
        :class:`GrayBlock`, :class:`PhaseBlock` and :class:`FlatBlock`, in order.

    Raises
    ------
    InputError
        For a size, axis, count or value out of range, naming the block.
    """

    name: str
    projector: tuple[int, int]
    frames: tuple[Block, ...]

    def __post_init__(self) -> None:
        w, h = self.projector
        if not (isinstance(w, int) and isinstance(h, int) and 1 <= w <= 16384
                and 1 <= h <= 16384):
            raise InputError(f"sequence {self.name!r}: projector size {self.projector} must be "
                             "two integers 1-16384")
        if not self.frames:
            raise InputError(f"sequence {self.name!r}: no frames")
        for i, b in enumerate(self.frames):
            where = f"sequence {self.name!r}: frames[{i}] ({b.kind})"
            if isinstance(b, GrayBlock | PhaseBlock) and b.axis not in _AXES:
                raise InputError(f"{where}: axis must be x or y, got {b.axis!r}")
            if isinstance(b, GrayBlock):
                if b.cell_px < 1 or b.offset < 0 or (b.bits is not None and not 1 <= b.bits <= 16):
                    raise InputError(f"{where}: cell_px >= 1, offset >= 0 and bits 1-16 needed")
                size = w if b.axis == "x" else h
                if b.bits is not None and 2 ** b.bits < -(-size // b.cell_px) + b.offset:
                    raise InputError(f"{where}: {b.bits} bits cannot number "
                                     f"{-(-size // b.cell_px)} cells of {b.cell_px} px")
            elif isinstance(b, PhaseBlock):
                if b.steps < 3:
                    raise InputError(f"{where}: a phase shift needs at least 3 steps")
                if not (math.isfinite(b.period_px) and b.period_px >= 2.0):
                    raise InputError(f"{where}: period_px must be >= 2, got {b.period_px}")
                if b.offsets_deg is not None and len(b.offsets_deg) != b.steps:
                    raise InputError(f"{where}: {len(b.offsets_deg)} offsets for {b.steps} steps")
                if not (math.isfinite(b.gamma) and 0.1 <= b.gamma <= 10.0):
                    raise InputError(f"{where}: gamma must be in 0.1-10, got {b.gamma}")
            elif b.kind not in ("white", "black", "flat"):
                raise InputError(f"{where}: unknown frame kind")
            elif not 0 <= b.level <= 255 or (
                    b.colour is not None and (len(b.colour) != 3
                                              or not all(0 <= c <= 255 for c in b.colour))):
                raise InputError(f"{where}: levels must be 0-255")

    def _size(self, block: Block) -> int:
        axis = getattr(block, "axis", "x")
        return self.projector[0] if axis == "x" else self.projector[1]

    @property
    def n_frames(self) -> int:
        """Frames in a capture of this sequence."""
        return sum(b.n_frames(self._size(b)) for b in self.frames)

    @property
    def n_images(self) -> int:
        """The same as :attr:`n_frames` (the name capture readers use)."""
        return self.n_frames

    def describe_capture(self) -> str:
        """What a capture of this sequence holds, for messages."""
        return (f"sequence {self.name!r} ({self.projector[0]}x{self.projector[1]}) has "
                f"{self.n_frames} frames")

    def roles(self) -> list[FrameRole]:
        """What each frame is, in capture order (``n_frames`` entries)."""
        out: list[FrameRole] = []
        for i, b in enumerate(self.frames):
            if isinstance(b, GrayBlock):
                for bit in range(b.n_bits(self._size(b))):
                    out.append(FrameRole(i, "gray", b.axis, bit))
                    if b.inverse:
                        out.append(FrameRole(i, "gray", b.axis, bit, inverse=True))
            elif isinstance(b, PhaseBlock):
                out.extend(FrameRole(i, "phase", b.axis, k) for k in range(b.steps))
            else:
                out.append(FrameRole(i, b.kind, None, 0))
        return out

    def frames_of(self, block: int) -> list[int]:
        """Capture indices of the frames of block ``block``."""
        return [k for k, r in enumerate(self.roles()) if r.block == block]

    def gray_planes(self, block: int) -> np.ndarray:
        """The bit planes of a Gray block as 1-D arrays, in the order they are shown.

        Returns
        -------
        (bits, size) bool array
            ``planes[k, u]``: projector column (or row) ``u`` is lit in plane ``k``.
        """
        b = self.frames[block]
        if not isinstance(b, GrayBlock):
            raise ValueError(f"frames[{block}] is not a Gray block")
        size = self._size(b)
        n = b.n_bits(size)
        code = _gray(np.arange(size, dtype=np.int64) // b.cell_px + b.offset)
        shifts = np.arange(n - 1, -1, -1) if b.msb_first else np.arange(n)
        return ((code[None, :] >> shifts[:, None]) & 1).astype(bool)

    def patterns(self) -> list[np.ndarray]:
        """The images to project, in capture order.

        Returns
        -------
        list of (height, width) uint8 arrays (``(height, width, 3)`` for colour frames)
        """
        w, h = self.projector
        shape = (h, w)
        out: list[np.ndarray] = []
        for i, b in enumerate(self.frames):
            if isinstance(b, GrayBlock):
                for plane in self.gray_planes(i):
                    lit = plane[None, :] if b.axis == "x" else plane[:, None]
                    lit = np.broadcast_to(lit, shape)
                    out.append(np.where(lit, 255, 0).astype(np.uint8))
                    if b.inverse:
                        out.append(np.where(lit, 0, 255).astype(np.uint8))
            elif isinstance(b, PhaseBlock):
                u = np.arange(self._size(b), dtype=np.float64)
                for off in b.offsets_rad():
                    v = (0.5 + 0.5 * np.cos(2.0 * np.pi * u / b.period_px - off)) ** b.gamma
                    line = np.rint(255.0 * v).astype(np.uint8)
                    lit = line[None, :] if b.axis == "x" else line[:, None]
                    out.append(np.ascontiguousarray(np.broadcast_to(lit, shape)))
            else:
                value = b.value
                if isinstance(value, tuple):
                    out.append(np.broadcast_to(np.array(value, np.uint8), (h, w, 3)).copy())
                else:
                    out.append(np.full(shape, value, np.uint8))
        return out

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (see the module docstring)."""
        frames = []
        for b in self.frames:
            if isinstance(b, GrayBlock):
                d: dict[str, Any] = {"kind": "gray", "axis": b.axis, "inverse": b.inverse,
                                     "cell_px": b.cell_px, "offset": b.offset,
                                     "msb_first": b.msb_first}
                if b.bits is not None:
                    d["bits"] = b.bits
            elif isinstance(b, PhaseBlock):
                d = {"kind": "phase", "axis": b.axis, "steps": b.steps,
                     "period_px": b.period_px, "gamma": b.gamma}
                if b.offsets_deg is not None:
                    d["offsets_deg"] = list(b.offsets_deg)
            else:
                d = {"kind": b.kind}
                if b.kind == "flat":
                    d["level"] = b.level
                    if b.colour is not None:
                        d["colour"] = list(b.colour)
            frames.append(d)
        return {"format": FORMAT, "version": 1, "name": self.name,
                "projector": list(self.projector), "frames": frames}

    @classmethod
    def from_dict(cls, doc: Any, *, source: str = "sequence") -> PatternSequence:
        """Read the JSON form.

        Raises
        ------
        InputError
            Naming ``source`` and the field that is missing or wrong.
        """
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputError(f"{source}: not a triscan pattern sequence (\"format\": "
                             f"\"{FORMAT}\" missing)")
        if doc.get("version") != 1:
            raise InputError(f"{source}: unsupported sequence version {doc.get('version')!r}")
        try:
            size = doc["projector"]
            if not (isinstance(size, list) and len(size) == 2):
                raise InputError(f"{source}: projector must be [width, height]")
            frames = doc["frames"]
            if not isinstance(frames, list) or not frames:
                raise InputError(f"{source}: frames must be a non-empty list of blocks")
            blocks: list[Block] = []
            for i, f in enumerate(frames):
                blocks.append(_block_from_dict(f, f"{source}: frames[{i}]"))
            return cls(str(doc.get("name", Path(source).stem)), (size[0], size[1]),
                       tuple(blocks))
        except KeyError as exc:
            raise InputError(f"{source}: field {exc.args[0]!r} is missing") from None
        except InputError as exc:
            if str(exc).startswith(source):
                raise
            raise InputError(f"{source}: {exc}") from None


_FIELDS: dict[str, tuple[type, tuple[str, ...]]] = {
    "gray": (GrayBlock, ("axis", "bits", "inverse", "cell_px", "offset", "msb_first")),
    "phase": (PhaseBlock, ("axis", "steps", "period_px", "offsets_deg", "gamma")),
    "white": (FlatBlock, ("kind",)),
    "black": (FlatBlock, ("kind",)),
    "flat": (FlatBlock, ("kind", "level", "colour")),
}
_TYPES = {"axis": str, "bits": int, "inverse": bool, "cell_px": int, "offset": int,
          "msb_first": bool, "steps": int, "period_px": float, "gamma": float, "level": int}


def _block_from_dict(f: Any, where: str) -> Block:
    if not isinstance(f, dict) or not isinstance(f.get("kind"), str) \
            or f["kind"] not in _FIELDS:
        raise InputError(f"{where}: \"kind\" must be one of {', '.join(_FIELDS)}")
    cls, names = _FIELDS[f["kind"]]
    unknown = sorted(set(f) - set(names) - {"kind"})
    if unknown:
        raise InputError(f"{where}: unknown field {unknown[0]!r}")
    kwargs: dict[str, Any] = {}
    for name in names:
        if name not in f:
            continue
        value = f[name]
        want = _TYPES.get(name)
        if name in ("offsets_deg", "colour"):
            if not (isinstance(value, list) and all(isinstance(x, int | float)
                                                    and not isinstance(x, bool)
                                                    and math.isfinite(x) for x in value)):
                raise InputError(f"{where}: {name} must be a list of finite numbers")
            value = tuple(float(x) for x in value) if name == "offsets_deg" else \
                tuple(int(x) for x in value)
        elif want is float:
            if not isinstance(value, int | float) or isinstance(value, bool) \
                    or not math.isfinite(value):
                raise InputError(f"{where}: {name} must be a finite number, got {value!r}")
            value = float(value)
        elif want is not None and not (isinstance(value, want)
                                       and not (want is int and isinstance(value, bool))):
            raise InputError(f"{where}: {name} must be {want.__name__}, got {value!r}")
        kwargs[name] = value
    if (cls is GrayBlock and "axis" not in kwargs) or (
            cls is PhaseBlock and not {"axis", "steps", "period_px"} <= set(kwargs)):
        need = "axis" if cls is GrayBlock else "axis, steps and period_px"
        raise InputError(f"{where}: {need} needed")
    return cls(**kwargs)


def _opencv_graycode(size: tuple[int, int]) -> PatternSequence:
    return PatternSequence("opencv-graycode", size, (
        GrayBlock("x"), GrayBlock("y"), FlatBlock("white"), FlatBlock("black")))


def _slstudio_gray(size: tuple[int, int]) -> PatternSequence:
    # White, black, then the top ten bits of an 11-bit column code (2-column cells).
    return PatternSequence("slstudio-gray", size, (
        FlatBlock("white"), FlatBlock("black"),
        GrayBlock("x", bits=10, inverse=False, cell_px=2)))


def _slstudio_2x3(size: tuple[int, int]) -> PatternSequence:
    w, _ = size
    return PatternSequence("slstudio-2x3", size, (
        PhaseBlock("x", 3, w / 16.0, (0.0, 120.0, 240.0)),
        PhaseBlock("x", 3, float(w), (0.0, 120.0, 240.0))))


def _slstudio_calibration(size: tuple[int, int]) -> PatternSequence:
    w, h = size
    third = (0.0, 120.0, 240.0)
    return PatternSequence("slstudio-calibration", size, (
        PhaseBlock("x", 3, w / 16.0, third), PhaseBlock("x", 3, float(w), third),
        PhaseBlock("y", 3, h / 16.0, third), PhaseBlock("y", 3, float(h), third)))


def _kamino410(size: tuple[int, int], step: int = 200) -> PatternSequence:
    # Its shifts are -120, 0, +120 degrees added to the phase (cos(phi + d)); in this
    # module's cos(phi - d) they are the opposite (measured on the real capture: with
    # them the phase rises along x and wraps at the Gray cells' edges).
    third = (120.0, 0.0, -120.0)
    cell = step // 2
    return PatternSequence("kamino410", size, (
        PhaseBlock("x", 3, step / 3.0, third), PhaseBlock("x", 3, step / 2.0, third),
        PhaseBlock("y", 3, step / 3.0, third), PhaseBlock("y", 3, step / 2.0, third),
        GrayBlock("x", cell_px=cell), GrayBlock("y", cell_px=cell),
        FlatBlock("white"), FlatBlock("black")))


#: Built-in sequences: name -> (factory of a projector size, the size of the tool's own rig).
PRESETS: dict[str, tuple[Callable[[tuple[int, int]], PatternSequence], tuple[int, int]]] = {
    "opencv-graycode": (_opencv_graycode, (1024, 768)),
    "slstudio-gray": (_slstudio_gray, (1824, 1140)),
    "slstudio-2x3": (_slstudio_2x3, (1824, 1140)),
    "slstudio-calibration": (_slstudio_calibration, (1824, 1140)),
    "kamino410": (_kamino410, (1920, 1080)),
}


def load_sequence(name_or_path: str | Path,
                  projector: Sequence[int] | None = None) -> PatternSequence:
    """A preset by name (for a ``projector`` size, default the tool's own) or a JSON file.

    Raises
    ------
    InputError
        For an unknown name, an unreadable file or a bad description (named).
    """
    text = str(name_or_path)
    if text in PRESETS:
        factory, default = PRESETS[text]
        size = tuple(int(v) for v in projector) if projector is not None else default
        return factory((size[0], size[1]))
    path = Path(name_or_path)
    if not path.is_file():
        raise InputError(f"sequence {text!r}: no such preset ({', '.join(PRESETS)}) or file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read the sequence ({exc})") from None
    return PatternSequence.from_dict(doc, source=str(path))
