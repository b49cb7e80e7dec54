"""A point cloud from one structured-light capture of any pattern sequence.

For captures made with other tools (SLStudio, kamino410's phase shifting,
OpenCV's Gray code) or saved by triscan: the frames and a
:class:`~scanner.processing.structured.sequence.PatternSequence` that says what
each shows are decoded (:func:`~scanner.processing.structured.generic.decode_sequence`),
the decoded pixels checked against their neighbours, and triangulated against
the calibrated projector: camera ray with projector ray where the sequence codes
both axes, with the projector column's surface where it codes columns only
(:func:`~scanner.processing.procam.points_from_maps`).  Points are in the camera
frame, in the calibration's units (mm, or board squares for a board of unknown
size); colours come from the capture's plain image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scanner.errors import CalibrationError, InputError
from scanner.io.calibration_file import Calibration
from scanner.models.cloud import PointCloud
from scanner.pipeline.structured_scan import PROJECTOR_SOURCE
from scanner.processing.procam import consistent_mask, depth_edges, points_from_maps
from scanner.processing.structured.common import DecodeResult
from scanner.processing.structured.generic import decode_sequence
from scanner.processing.structured.sequence import GrayBlock, PatternSequence, PhaseBlock
from scanner.processing.structured.texture import texture_image
from scanner.processing.triangulate import sample_bilinear

__all__ = ["CaptureCloud", "capture_cloud"]

# A depth jump within a 3x3 neighbourhood larger than this share of the depth is a
# silhouette's mixed pixel (3 mm at 300 mm, as for triscan's own scans); relative, so
# that it holds in board squares too.
_EDGE_JUMP = 0.01


@dataclass(frozen=True)
class CaptureCloud:
    """What :func:`capture_cloud` made of a capture.

    Attributes
    ----------
    cloud : PointCloud
        The points, camera frame, in ``units``; colour from the plain image.
    pixels : (N, 2) float array
        Camera pixel ``(u, v)`` of each point.
    decode : DecodeResult
        The decoded maps (with the per-pixel reasons).
    lit : int
        Camera pixels not in shadow.
    decoded : int
        Pixels decoded validly.
    consistent : int
        Of those, pixels that agree with their neighbours.
    units : str
        Of the points: the calibration's.
    axes : str
        ``"xy"`` (ray-ray triangulation) or ``"x"`` (columns only).
    """

    cloud: PointCloud
    pixels: np.ndarray
    decode: DecodeResult
    lit: int
    decoded: int
    consistent: int
    units: str
    axes: str

    def summary(self) -> str:
        """One line: how many pixels became points and why the others did not."""
        n = len(self.cloud.points)
        return (f"{n} points ({100.0 * n / max(self.lit, 1):.1f} % of {self.lit} lit pixels; "
                f"{self.decoded} decoded, {self.consistent} consistent with their neighbours; "
                f"{'rays of both axes' if self.axes == 'xy' else 'projector columns'}), "
                f"camera frame, {self.units}")


def capture_cloud(images: Sequence[np.ndarray], sequence: PatternSequence,
                  calibration: Calibration, *, stride: int = 1,
                  consistency_px: float = 1.5, max_error_px: float = 2.0,
                  **decode_options: float) -> CaptureCloud:
    """Decode a capture and triangulate it with a calibrated projector.

    Parameters
    ----------
    images : sequence of (H, W) or (H, W, 3) arrays
        The capture, ``sequence.n_frames`` frames in order.
    sequence : PatternSequence
        What each frame shows (its projector size must be the calibration's).
    calibration : Calibration
        With a projector, for the camera that took ``images``.
    stride : int
        Keep every ``stride``-th pixel in each direction (a lighter cloud).
    consistency_px : float
        Largest difference of a pixel's projector coordinates from their 5x5
        median, projector pixels (wrong periods and Gray bits).
    max_error_px : float
        Largest reprojection error of a ray-ray point in either device, pixels.
    **decode_options
        Passed to :func:`~scanner.processing.structured.generic.decode_sequence`
        (thresholds).

    Returns
    -------
    CaptureCloud

    Raises
    ------
    CalibrationError
        The calibration has no projector, or camera or projector sizes differ
        from the capture's.
    InputError
        The capture does not fit the sequence.
    """
    if calibration.projector is None:
        raise CalibrationError("the calibration has no projector: calibrate it with "
                               "'triscan calibrate projector'")
    if stride < 1:
        raise InputError(f"stride must be at least 1, got {stride}")
    if len(images) != sequence.n_frames:
        raise InputError(f"{len(images)} frames for sequence {sequence.name!r}, which has "
                         f"{sequence.n_frames}")
    h, w = np.asarray(images[0]).shape[:2]
    cam = calibration.camera
    if (cam.width, cam.height) != (w, h):
        raise CalibrationError(f"the calibration is for a {cam.width}x{cam.height} camera but "
                               f"the frames are {w}x{h}")
    proj = calibration.projector.model
    if (proj.width, proj.height) != tuple(sequence.projector):
        raise CalibrationError(
            f"the calibration's projector is {proj.width}x{proj.height} but sequence "
            f"{sequence.name!r} is for {sequence.projector[0]}x{sequence.projector[1]}")
    dec = decode_sequence(images, sequence, **decode_options)
    has_y = bool(np.isfinite(dec.proj_y).any())
    proj_y = dec.proj_y if has_y else None
    # An axis coded by a Gray code alone is quantised to its cells: neighbours differ by
    # whole cells, so the tolerance must span one.
    tol = consistency_px + max(_quantum(sequence, "x"), _quantum(sequence, "y"))
    mask = consistent_mask(dec.proj_x, proj_y, dec.mask, tolerance_px=tol)
    consistent = int(mask.sum())
    if stride > 1:
        grid = np.zeros_like(mask)
        grid[::stride, ::stride] = True
        mask &= grid
    # The ray gate in length units is left open (the units may be board squares);
    # the reprojection gate, in pixels, does the work.
    pix, pts = points_from_maps(dec.proj_x, proj_y, mask, cam, calibration.projector,
                                max_gap_mm=np.inf, max_error_px=max_error_px)
    if len(pts):
        jump = _EDGE_JUMP * float(np.median(pts[:, 2]))
        edge = depth_edges(pix, pts, mask.shape, max_jump_mm=jump)
        front = pts[:, 2] > 0
        pix, pts = pix[~edge & front], pts[~edge & front]
    plain = texture_image(images, sequence, stretch=False)
    if plain.ndim == 2:
        plain = np.repeat(plain[:, :, None], 3, axis=2)
    colours = (np.clip(np.rint(sample_bilinear(plain, pix)[:, ::-1]), 0, 255).astype(np.uint8)
               if len(pix) else np.zeros((0, 3), np.uint8))
    cloud = PointCloud(points=pts, colors=colours, normals=None,
                       viewpoints=np.zeros_like(pts),
                       laser=np.full(len(pts), PROJECTOR_SOURCE, np.int8),
                       step=np.zeros(len(pts), np.int32))
    lit = int(dec.mask.size - dec.invalid_reasons["shadow"].sum())
    return CaptureCloud(cloud, pix, dec, lit, int(dec.mask.sum()), consistent,
                        calibration.units, "xy" if has_y else "x")


def _quantum(sequence: PatternSequence, axis: str) -> float:
    """Step of an axis's decoded coordinate when only a Gray code codes it, projector px
    (0 when a phase block makes it continuous, or the axis is not coded)."""
    blocks = [b for b in sequence.frames if getattr(b, "axis", None) == axis]
    if any(isinstance(b, PhaseBlock) for b in blocks):
        return 0.0
    cells = [b.cell_px for b in blocks if isinstance(b, GrayBlock)]
    return float(min(cells)) if cells else 0.0
