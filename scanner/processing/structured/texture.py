"""The plain picture of the scene inside a structured-light capture.

Board corners are found, and points coloured, on an image of the scene as the
camera sees it under uniform light.  A capture with a white frame has one; a
phase-shift-only capture (SLStudio's calibration codec) has none, but the mean
of one N-step block is the same picture: over a full set of equally spaced
shifts the cosines cancel and ``mean_k I_k = A``, the fringes' offset, which is
the scene under half the projector's white.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scanner.processing.structured.sequence import FlatBlock, PatternSequence, PhaseBlock

__all__ = ["texture_image"]


def _uniform_shifts(block: PhaseBlock) -> bool:
    """Whether the block's offsets are ``N`` equal steps over a full turn (the cosines cancel)."""
    d = np.sort(np.mod(block.offsets_rad(), 2.0 * np.pi))
    steps = np.diff(np.concatenate([d, d[:1] + 2.0 * np.pi]))
    return bool(len(d) >= 3 and np.allclose(steps, 2.0 * np.pi / len(d), atol=1e-6))


def texture_image(images: Sequence[np.ndarray], sequence: PatternSequence, *,
                  stretch: bool = True) -> np.ndarray:
    """The scene under uniform light, from a capture of ``sequence``.

    The white frame when the sequence has one; otherwise the mean of the frames
    of the first phase block whose shifts are equally spaced over a full turn.

    Parameters
    ----------
    images : sequence of (H, W) or (H, W, 3) arrays
        The capture, ``sequence.n_frames`` frames in order.
    sequence : PatternSequence
        What each frame shows.
    stretch : bool
        Scale to 8 bits so that the 99.5th percentile is 255 (a mean of fringes is
        half as bright as a white frame, and corner detectors want contrast);
        False keeps the camera's levels.

    Returns
    -------
    (H, W) or (H, W, 3) uint8 array

    Raises
    ------
    ValueError
        If the number of images is wrong or the sequence has neither a white
        frame nor a complete phase block.
    """
    if len(images) != sequence.n_frames:
        raise ValueError(f"{len(images)} images for a sequence of {sequence.n_frames} frames")
    frames: list[int] | None = None
    for i, block in enumerate(sequence.frames):
        if isinstance(block, FlatBlock) and block.kind == "white":
            frames = sequence.frames_of(i)
            break
    if frames is None:
        for i, block in enumerate(sequence.frames):
            if isinstance(block, PhaseBlock) and _uniform_shifts(block):
                frames = sequence.frames_of(i)
                break
    if frames is None:
        raise ValueError(f"sequence {sequence.name!r} has no white frame and no phase block "
                         "with equally spaced shifts: no plain image of the scene")
    first = np.asarray(images[frames[0]])
    if len(frames) == 1 and not stretch and first.dtype == np.uint8:
        return first.copy()
    mean = np.mean([np.asarray(images[f], np.float32) for f in frames], axis=0)
    if first.dtype == np.uint16:
        mean /= 257.0
    if stretch:
        top = float(np.percentile(mean, 99.5))
        mean *= 255.0 / max(top, 1.0)
    return np.clip(np.rint(mean), 0, 255).astype(np.uint8)
