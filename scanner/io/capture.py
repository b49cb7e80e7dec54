"""Capture folders and decoded maps on disk: reading a structured-light capture, saving maps.

Decoding itself is :mod:`scanner.processing.structured`; these functions add
the files around it.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import cv2
import numpy as np

from scanner.errors import BadFile, InputError
from scanner.io.atomic import atomic_write
from scanner.processing.structured import DecodeResult, GrayCodeSpec, PhaseGraySpec, decode_gray
from scanner.processing.structured.sequence import PatternSequence

__all__ = ["IMAGE_SUFFIXES", "decode_folder", "read_capture", "write_maps"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
"""Suffixes (any case) of the image files :func:`read_capture` reads."""

def _natural_key(path: Path) -> list[object]:
    # "img_2" before "img_10": numbers compare as numbers.
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def read_capture(folder: str | os.PathLike[str],
                 spec: GrayCodeSpec | PhaseGraySpec | PatternSequence,
                 *, pattern: str = "*") -> list[np.ndarray]:
    """Read a capture folder's images in name order.

    Files ending ``.png``, ``.tif``, ``.tiff``, ``.jpg`` or ``.jpeg`` (any case)
    are read, sorted by name with numbers compared as numbers
    (``img_2`` before ``img_10``); other files are ignored.

    Parameters
    ----------
    folder : path
    spec : GrayCodeSpec, PhaseGraySpec or PatternSequence
        Gives the number of images expected.
    pattern : str
        Only files whose names match this glob (e.g. ``"pat*.png"``, when the
        folder also holds other pictures).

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
    files = sorted((f for f in folder.glob(pattern)
                    if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()), key=_natural_key)
    if len(files) != spec.n_images:
        raise InputError(f"capture folder {folder} holds {len(files)} images; "
                         f"{spec.describe_capture()}")
    images: list[np.ndarray] = []
    first: np.ndarray | None = None
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise BadFile(f"cannot read image {f}")
        if img.dtype not in (np.uint8, np.uint16):
            raise BadFile(f"image {f} has {img.dtype} pixels; expected 8 or 16 bit")
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if first is None:
            first = img
        elif img.shape[:2] != first.shape[:2]:
            raise BadFile(f"image {f} is {img.shape[1]}x{img.shape[0]} but {files[0].name} "
                             f"is {first.shape[1]}x{first.shape[0]}")
        elif img.dtype != first.dtype:
            raise BadFile(f"image {f} is {img.dtype} but {files[0].name} is {first.dtype}")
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


def decode_folder(folder: str | os.PathLike[str], projector_size: tuple[int, int] | None, *,
                  centred: bool = False, out: str | os.PathLike[str] | None = None,
                  sequence: PatternSequence | None = None, pattern: str = "*"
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
    sequence : PatternSequence or None
        Any other pattern sequence (then ``projector_size`` and ``centred`` are
        not used): decoded by :func:`~scanner.processing.structured.generic.decode_sequence`.
    pattern : str
        Glob of the frames' file names in the folder.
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
    if sequence is not None:
        from scanner.processing.structured.generic import decode_sequence

        result = decode_sequence(read_capture(folder, sequence, pattern=pattern), sequence)
    else:
        try:
            width, height = projector_size  # type: ignore[misc]
        except (TypeError, ValueError):
            raise InputError(f"projector size must be (width, height), got "
                             f"{projector_size!r}") from None
        spec = GrayCodeSpec(width, height, centred=centred)
        result = decode_gray(read_capture(folder, spec, pattern=pattern), spec)
    if out is not None:
        out = Path(out)
        write_maps(result, out, out.with_suffix(".png"))
    return result
