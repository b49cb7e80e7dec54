"""Projector calibration: a board in several poses, photographed under the Gray-code patterns.

Per pose (a *capture*: one folder of frames in the order of
:meth:`scanner.processing.structured.GrayCodeSpec.patterns`, the all-white frame second to
last): decode the patterns into projector coordinates per camera pixel, find
the board corners in the all-white frame, and give each corner projector
coordinates by a robust local fit of the decoded maps around it
(:func:`calibration.projector_corners.corner_projector_points`).  Then the projector's
intrinsics and its pose relative to the camera
(:func:`calibration.projector.calibrate_projector`).  The camera comes from an
earlier calibration (``--calibration``, which also gives the turntable) or from
the all-white frames themselves.

:class:`calibration.jobs.ProjectorCalibrationJob` runs capture and solve as an
observable job.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardSpec, Detection
from calibration.intrinsics import calibrate_camera
from calibration.projector import ProjectorCalibrationResult, calibrate_projector
from calibration.projector_corners import CornerProjection, corner_projector_points
from calibration.routine import BoardPlacer
from calibration.uncertainty import conditioning_warnings
from scanner.devices.camera import Camera
from scanner.devices.projector import Projector
from scanner.errors import CalibrationError, DeviceError, InputError
from scanner.io.calibration_file import Calibration, ProjectorCalibration
from scanner.io.capture import read_capture
from scanner.processing.geometry import RigidTransform
from scanner.processing.structured import GrayCodeSpec, decode_gray
from scanner.processing.structured.generic import decode_sequence
from scanner.processing.structured.sequence import PatternSequence
from scanner.processing.structured.texture import texture_image

log = logging.getLogger(__name__)

# Units of the projector σ keys in the calibration file's quality.
_STD_UNITS = {"fx": "_px", "fy": "_px", "cx": "_px", "cy": "_px", "distortion_px": "",
              "rotation_deg": ""}

__all__ = ["ProcamView", "capture_procam", "observe_capture", "solve_procam"]


@dataclass(frozen=True)
class ProcamView:
    """What one pose of the board gave.

    Attributes
    ----------
    name : str
        The capture (folder name).
    detection : Detection
        Board corners in the all-white frame, camera pixels.
    projection : CornerProjection or None
        Projector coordinates of those corners (None when the board was not found).
    decoded_fraction : float
        Share of the camera's pixels decoded validly.
    image_size : (int, int)
        Camera ``(width, height)`` of the frames, pixels.
    """

    name: str
    detection: Detection
    projection: CornerProjection | None
    decoded_fraction: float
    image_size: tuple[int, int] = (0, 0)


def observe_capture(images: Sequence[np.ndarray], spec: GrayCodeSpec | PatternSequence,
                    board: BoardSpec, name: str = "capture") -> ProcamView:
    """Decode one capture and give its board corners projector coordinates.

    Parameters
    ----------
    images : sequence of (H, W) or (H, W, 3) arrays
        The frames, in pattern order: triscan's Gray code (white second to last,
        black last) for a :class:`GrayCodeSpec`, or any :class:`PatternSequence`
        (Gray code, phase shift or both; the corners are then found on its white
        frame, or without one on the mean of a phase block).
    spec : GrayCodeSpec or PatternSequence
        The patterns shown.
    board : BoardSpec
    name : str
        For messages.
    """
    if isinstance(spec, PatternSequence):
        dec = decode_sequence(images, spec)
        white = texture_image(images, spec)
    else:
        dec = decode_gray(images, spec)
        white = images[-2]
        if white.dtype != np.uint8:  # 16-bit captures: the detector wants 8 bits
            white = cv2.convertScaleAbs(white, alpha=255.0 / max(float(white.max()), 1.0))
    det = board.detect(white)
    proj = None
    if det.ok:
        proj = corner_projector_points(dec.proj_x, dec.proj_y, det.image_points)
    h, w = np.asarray(images[0]).shape[:2]
    return ProcamView(name, det, proj, float(dec.mask.mean()), (int(w), int(h)))


def capture_procam(
    camera: Camera,
    projector: Projector,
    placer: BoardPlacer,
    spec: GrayCodeSpec,
    board: BoardSpec,
    views: int,
    *,
    store: Path | None = None,
    timeout_s: float = 5.0,
    progress: Callable[[int, int], None] | None = None,
    view_done: Callable[[int, ProcamView], None] | None = None,
) -> list[ProcamView]:
    """Show the patterns on the board in ``views`` poses and observe each.

    Parameters
    ----------
    camera, projector : the devices.
    placer : BoardPlacer
        Holds the board (a person, or the simulator).
    spec : GrayCodeSpec
        Patterns; their size is the projector's.
    board : BoardSpec
    views : int
        Poses.
    store : Path or None
        Also write each pose's frames to ``store/capture_K/graycode_NN.png``
        (the layout ``triscan calibrate projector DIR...`` reads).
    timeout_s : float
        Deadline for each frame.
    progress : callable or None
        ``progress(done, total)`` after each pose.
    view_done : callable or None
        ``view_done(index, view)`` after each pose (0-based), the projector blank.

    Notes
    -----
    The projector is blanked on every way out.
    """
    patterns = spec.patterns()
    out = []
    try:
        for k in range(views):
            placer.hold_view(k, views, "")
            frames = []
            for pattern in patterns:
                on = projector.show(pattern)
                frames.append(camera.capture(timeout=timeout_s, not_before=on).image)
            projector.blank()
            grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
            if store is not None:
                folder = store / f"capture_{k}"
                folder.mkdir(parents=True, exist_ok=True)
                for n, img in enumerate(grey):
                    if not cv2.imwrite(str(folder / f"graycode_{n:02d}.png"), img,
                                       [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                        raise InputError(f"cannot write calibration image in {folder}")
            out.append(observe_capture(grey, spec, board, f"capture_{k}"))
            if view_done is not None:
                view_done(k, out[-1])
            if progress is not None:
                progress(k + 1, views)
    finally:
        try:
            projector.blank()
        except DeviceError:
            log.warning("could not blank projector %s", projector.name)
    return out


def observe_folders(folders: Sequence[str | Path], spec: GrayCodeSpec | PatternSequence,
                    board: BoardSpec, *, pattern: str = "*") -> list[ProcamView]:
    """:func:`observe_capture` for each capture folder.

    Parameters
    ----------
    folders : sequence of str or Path
        Capture folders, frames in ``spec``'s order.
    spec : GrayCodeSpec or PatternSequence
        The patterns (and the projector size).
    board : BoardSpec
        The printed board.
    pattern : str
        Only the files matching this glob (e.g. ``"frameSeq_*.png"``).

    Returns
    -------
    list of ProcamView
        One per folder, named after it.

    Raises
    ------
    InputError
        Naming a folder that is missing or holds the wrong frames.
    """
    views = []
    for folder in folders:
        images = read_capture(folder, spec, pattern=pattern)
        views.append(observe_capture(images, spec, board, Path(folder).name))
    return views


def solve_procam(
    views: Sequence[ProcamView],
    board: BoardSpec,
    projector_size: tuple[int, int],
    image_size: tuple[int, int],
    *,
    base: Calibration | None = None,
) -> tuple[Calibration, ProjectorCalibrationResult, list[str]]:
    """Calibrate the projector (and the camera, without ``base``).

    Parameters
    ----------
    views : sequence of ProcamView
    board : BoardSpec
    projector_size : (int, int)
        Projector ``(width, height)``, pixels.
    image_size : (int, int)
        Camera ``(width, height)``, pixels.
    base : Calibration or None
        A calibration of the same rig whose camera and turntable are kept (its
        lasers too); None to calibrate the camera from the all-white frames
        (then the turntable frame is the camera frame).

    Returns
    -------
    calibration : Calibration
        With the projector.
    result : ProjectorCalibrationResult
    notes : list of str

    Raises
    ------
    CalibrationError
        Naming the step that failed and why.
    """
    notes: list[str] = []
    if base is not None and not board.sized:
        raise CalibrationError(
            f"board {board} has no square size, but --calibration's lengths are in "
            f"{base.units}: give the board's square size (chessboard:COLSxROWS:SIZEmm)")
    found = [v for v in views if v.detection.ok]
    if len(found) < len(views):
        missing = ", ".join(v.name for v in views if not v.detection.ok)
        notes.append(f"board not found in {missing}")
    if base is None:
        if len(found) < 4:
            raise CalibrationError(
                f"camera: board {board} found in {len(found)} of {len(views)} captures (need 4 "
                "to calibrate the camera; or give --calibration with a calibrated camera)")
        intr = calibrate_camera([v.detection.image_points for v in found],
                                [v.detection.object_points for v in found], image_size)
        camera = intr.camera
        camera_rms: float | None = intr.rms_px
        notes.append(f"camera calibrated from the board's plain frames: {intr.rms_px:.3f} px "
                     f"RMS over {int(intr.used.sum())} views")
        notes += [f"camera: {w}" for w in intr.warnings]
        camera_std = intr.std_quality()
    else:
        camera = base.camera
        camera_rms = None
        camera_std = {}
        if tuple(camera.size) != tuple(image_size):
            raise CalibrationError(
                f"--calibration is for a {camera.width}x{camera.height} camera but the captures "
                f"are {image_size[0]}x{image_size[1]}")
    objs, cams, projs = [], [], []
    for v in found:
        ok = v.projection.ok
        lost = int((~ok).sum())
        if lost:
            notes.append(f"{v.name}: {lost} of {len(ok)} corners without projector coordinates")
        objs.append(v.detection.object_points[ok])
        cams.append(v.detection.image_points[ok])
        projs.append(v.projection.points[ok])
    result = calibrate_projector(camera, objs, cams, projs, projector_size)
    notes += list(result.rejected)
    std = result.parameter_std
    notes += [f"projector: {w}" for w in conditioning_warnings(
        result.projector.matrix, projector_size, std, what="projector")]
    proj = ProjectorCalibration(result.projector, result.camera_to_projector,
                                result.rms_projector_px)
    # Stereo: both devices' corners together, as stereoCalibrate reports it.
    stereo = float(np.sqrt((result.rms_camera_px ** 2 + result.rms_projector_px ** 2) / 2.0))
    quality = {"projector_rms_px": result.rms_projector_px,
               "projector_camera_rms_px": result.rms_camera_px,
               "stereo_rms_px": stereo,
               "projector_views_used": int(np.sum(result.views_used)),
               **camera_std,
               # Standard deviations of the projector's parameters (the joint fit's).
               **{f"std_projector_{n}{_STD_UNITS.get(n, '')}": v for n, v in std.items()}}
    created = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if base is None:
        cal = Calibration(camera=camera, table_to_camera=RigidTransform(np.eye(3), np.zeros(3)),
                          lasers=(), source="triscan calibrate projector",
                          device={"camera": "from captures"}, quality=quality,
                          board={"spec": str(board), "origin_height_mm": 0.0}, projector=proj,
                          units=board.units)
        if camera_rms is not None:
            cal.quality["reprojection_rms_px"] = camera_rms
        notes.append("no turntable calibration given: points are in the camera frame")
        if not board.sized:
            notes.append(f"board {board} has no square size: lengths (the baseline, the "
                         "points) are in board squares")
    else:
        cal = dataclasses.replace(base, projector=proj, quality={**base.quality, **quality},
                                  created=created,
                                  source=f"{base.source} + triscan calibrate projector")
    return cal, result, notes
