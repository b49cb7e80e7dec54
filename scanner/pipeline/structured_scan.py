"""The structured-light scan loop: one pattern sequence per table angle.

For each step: move the table, show each pattern and capture it (waiting for
the projector's latency through ``not_before``, never a fixed guess), decode
the sequence into projector coordinates per camera pixel, triangulate camera
rays against projector rays, turn the points into the object frame by the
table angle and colour them from the all-white frame.  The frames of one step
are dropped once it is decoded, so memory does not grow with the steps.

Every way out of the loop (done, Ctrl-C, a device error) blanks the projector
and returns the points captured so far, like the laser scan.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from scanner.devices.board import Board
from scanner.devices.camera import Camera
from scanner.devices.projector import Projector
from scanner.errors import CalibrationError, DeviceError, InputError
from scanner.io.calibration_file import Calibration
from scanner.models.cloud import PointCloud
from scanner.pipeline.laser_scan import (
    PACINGS,
    STEP_TRIES,
    ScanResult,
    StepControl,
    StepSink,
    StepTally,
    stop_reason,
)
from scanner.pipeline.pacing import PacedCapture, Shot, StepWorker, use_pacing
from scanner.processing.geometry import rotation_z
from scanner.processing.procam import consistent_mask, depth_edges, points_from_maps
from scanner.processing.structured import GrayCodeSpec, PhaseGraySpec, decode_gray, decode_phase
from scanner.processing.structured.common import DecodeResult
from scanner.processing.structured.incremental import (
    IncrementalGrayDecoder,
    IncrementalPhaseDecoder,
    capture_order,
)
from scanner.processing.triangulate import camera_to_object, sample_bilinear

log = logging.getLogger(__name__)

__all__ = ["StructuredSettings", "decode_step", "run_structured_scan", "structured_step_cloud"]

#: Marks projector points in ``PointCloud.laser`` (laser outputs are 0..3).
PROJECTOR_SOURCE = -1


@dataclass(frozen=True)
class StructuredSettings:
    """What to scan and how, with a projector.

    Parameters
    ----------
    steps : int
        Table positions over a full turn.
    start_deg : float
        Table angle of the first step, degrees.
    patterns : str
        ``"phase"``: Gray code plus 4-step phase shift on both axes (subpixel
        projector coordinates; the default), or ``"gray"``: Gray code alone
        (integer projector pixels, fewer frames).
    centred : bool
        Centred Gray code (for projector sizes that are not powers of two).
    min_z_mm, max_radius_mm, max_height_mm : float
        The working volume in the turntable frame, mm (the table top and
        whatever is off the table are dropped).
    max_gap_mm, max_error_px : float
        Triangulation gate: rays that miss by more, or reproject worse, are
        wrongly decoded pixels.
    stride : int
        Use every ``stride``-th camera pixel in each direction (1: all).
    capture_timeout_s : float
        Deadline for each frame, seconds.
    pacing : str
        ``"stream"``: each pattern shown as soon as the previous pattern's frame
        has ended its exposure and its frame chosen by exposure time (see
        :mod:`scanner.pipeline.pacing`), decoding in a worker while the table
        turns; ``"wait"``: each frame waited for until delivered; ``"auto"``:
        ``"stream"`` with a streaming camera, as :class:`~scanner.pipeline.laser_scan.ScanSettings`.
    """

    steps: int = 12
    start_deg: float = 0.0
    patterns: str = "phase"
    centred: bool = False
    # Higher than the laser scan's 0.5 mm: every view decodes some 10^5 table-top
    # pixels, so the table's own noise tail reaches past 0.5 mm.
    min_z_mm: float = 1.0
    max_radius_mm: float = 100.0
    max_height_mm: float = 300.0
    max_gap_mm: float = 0.5
    max_error_px: float = 1.5
    stride: int = 1
    capture_timeout_s: float = 5.0
    pacing: str = "auto"

    def __post_init__(self) -> None:
        if self.pacing not in PACINGS:
            raise InputError(f"pacing must be one of {', '.join(PACINGS)}, got {self.pacing!r}")
        if self.steps < 1:
            raise InputError(f"steps must be at least 1, got {self.steps}")
        if self.stride < 1:
            raise InputError(f"stride must be at least 1, got {self.stride}")
        if self.patterns not in ("phase", "gray"):
            raise InputError(f"patterns must be 'phase' or 'gray', got {self.patterns!r}")


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def run_structured_scan(
    controller: Board,
    camera: Camera,
    projector: Projector,
    calibration: Calibration,
    settings: StructuredSettings,
    *,
    progress: Callable[[int, int], None] | None = None,
    sink: StepSink | None = None,
    control: StepControl | None = None,
) -> ScanResult:
    """Scan a full turn with the projector.

    Parameters
    ----------
    controller : Board
        The turntable board.
    camera : Camera
        Its frame size must match the calibration.
    projector : Projector
        Its size must match the calibration's projector.
    calibration : Calibration
        Camera, turntable pose and projector.
    settings : StructuredSettings
    progress : callable or None
        Called as ``progress(steps_done, steps_total)`` after each step.
    sink : StepSink or None
        Receives each completed step's decoded maps (a session); steps in
        ``sink.done`` are skipped, so the same call resumes an interrupted scan.

    Returns
    -------
    ScanResult
        Always returned, also on Ctrl-C or a device error (``stopped_by`` says why).

    Raises
    ------
    CalibrationError
        If the calibration has no projector or does not fit the devices.
    """
    proj = calibration.projector
    if proj is None:
        raise CalibrationError("the calibration has no projector: calibrate one with "
                               "'triscan calibrate projector'")
    if tuple(camera.size) != calibration.camera.size:
        raise CalibrationError(
            f"calibration is for a {calibration.camera.width}x{calibration.camera.height} image "
            f"but camera {camera.name} delivers {camera.size[0]}x{camera.size[1]}")
    if tuple(projector.size) != proj.model.size:
        raise CalibrationError(
            f"calibration is for a {proj.model.width}x{proj.model.height} projector but "
            f"projector {projector.name} is {projector.size[0]}x{projector.size[1]}")
    w, h = projector.size
    spec: GrayCodeSpec | PhaseGraySpec = (
        PhaseGraySpec(w, h, centred=settings.centred) if settings.patterns == "phase"
        else GrayCodeSpec(w, h, centred=settings.centred))
    patterns = spec.patterns()
    white_index = spec.gray.white_index if isinstance(spec, PhaseGraySpec) else spec.white_index
    paced = use_pacing(settings.pacing, camera, controller)
    tally = StepTally(settings.steps, progress, control)
    seconds = tally.seconds
    stopped_by: str | None = None
    try:
        controller.lasers_off()
        todo = [k for k in range(settings.steps) if sink is None or k not in sink.done]
        tally.done = settings.steps - len(todo)

        def finish(step: int, angle: float, dec: DecodeResult, colour: np.ndarray | None,
                   frames: list[np.ndarray]) -> None:
            t0 = time.perf_counter()
            record = step_record(dec, colour, angle)
            step_cloud = structured_step_cloud(record, step, calibration, settings)
            if sink is not None:
                raw = {f"pattern_{k:02d}": f for k, f in enumerate(frames)} \
                    if sink.keep_frames else {}
                sink.record(step, record, raw)
            seconds["process"] += time.perf_counter() - t0
            tally.step_done(step, step_cloud)

        if paced:
            _paced_patterns(controller, camera, projector, spec, settings, todo, finish,
                            control, seconds, keep_frames=sink is not None and sink.keep_frames)
        else:
            for step in todo:
                if control is not None:
                    control.checkpoint()
                t0 = time.perf_counter()
                angle = controller.move_to(settings.start_deg + step * 360.0 / settings.steps)
                t1 = time.perf_counter()
                images = []
                for pattern in patterns:
                    on_screen = projector.show(pattern)
                    images.append(camera.capture(timeout=settings.capture_timeout_s,
                                                 not_before=on_screen).image)
                projector.blank()
                seconds["move"] += t1 - t0
                seconds["capture"] += time.perf_counter() - t1
                frames = [_grey(im) for im in images]
                colour = images[white_index] if white_index is not None else None
                t2 = time.perf_counter()
                dec = decode_phase(frames, spec) if isinstance(spec, PhaseGraySpec) else \
                    decode_gray(frames, spec)
                seconds["process"] += time.perf_counter() - t2
                finish(step, angle, dec, colour, frames)
    except BaseException as exc:
        # A session may hold a step the tally has not counted yet (interrupted between).
        done = max(tally.done, len(sink.done)) if sink is not None else tally.done
        stopped_by, error, by_user = stop_reason(exc, done, settings.steps)
    else:
        stopped_by, error, by_user = None, None, False
    finally:
        try:
            projector.blank()
        except DeviceError:
            log.warning("could not blank projector %s", projector.name)
        controller.lasers_off(quiet=True)
    parts = sorted(tally.parts, key=lambda c: int(c.step[0]) if len(c.step) else -1)
    cloud = PointCloud.concatenate(parts) if parts else PointCloud.empty()
    return ScanResult(cloud, tally.done, settings.steps, stopped_by, seconds, error, by_user)


#: ``finish(step, angle, decoded, colour frame or None, grey frames kept)``: a decoded step.
_Finish = Callable[[int, float, DecodeResult, "np.ndarray | None", list[np.ndarray]], None]


def _paced_patterns(controller: Board, camera: Camera, projector: Projector,
                    spec: GrayCodeSpec | PhaseGraySpec, settings: StructuredSettings,
                    todo: list[int], finish: _Finish, control: StepControl | None,
                    seconds: dict[str, float], *, keep_frames: bool) -> None:
    """The ``"stream"`` loop: patterns paced to the camera's frames and the projector's
    refresh (``show`` says when a pattern is on screen), frames assigned by exposure time.

    Each frame goes to the worker as soon as it is assigned, where an incremental
    decoder (:mod:`scanner.processing.structured.incremental`) does its share of the
    decoding, so a step's maps are ready a moment after its last frame, while the
    table turns to the next step.
    """
    patterns = spec.patterns()
    white_index = spec.gray.white_index if isinstance(spec, PhaseGraySpec) else spec.white_index
    exposure = camera.exposure_s
    shots = [Shot(f"pattern_{k:02d}", (lambda p=p: projector.show(p)), exposure)
             for k, p in enumerate(patterns)]
    index = {shot.name: k for k, shot in enumerate(shots)}
    # Shown in the order that leaves least decoding after the last frame.
    shots = [shots[k] for k in capture_order(spec)]
    decoders: dict[Hashable, tuple[Any, dict[int, np.ndarray]]] = {}

    def work(item: tuple[Any, ...]) -> None:
        kind, key = item[0], item[1]
        if kind == "frame":  # one frame: its share of the decoding
            k, image = item[2], item[3]
            if key not in decoders:
                decoders[key] = (IncrementalPhaseDecoder(spec) if isinstance(spec, PhaseGraySpec)
                                 else IncrementalGrayDecoder(spec), {})
            dec, kept = decoders[key]
            grey = _grey(image)
            t0 = time.perf_counter()
            dec.add(k, grey)
            seconds["process"] += time.perf_counter() - t0
            if k == white_index:
                kept[-1] = image  # the colour frame
            if keep_frames:
                kept[k] = grey
        else:  # the step's frames are all in
            dec, kept = decoders.pop(key)
            t0 = time.perf_counter()
            result = dec.result()
            seconds["process"] += time.perf_counter() - t0
            finish(key[0], item[2], result, kept.get(-1),
                   [kept[k] for k in range(len(patterns))] if keep_frames else [])

    # Frames of one step and a step's end wait at most: memory stays about two steps.
    worker: StepWorker[tuple[Any, ...]] = StepWorker(work, depth=len(patterns) + 2)
    # A missed pattern is taken again on the spot (complete() below), so the guards can be
    # tighter than for laser steps, whose misses cost a step taken again.
    capture = PacedCapture(camera, timeout_s=settings.capture_timeout_s, guard_sigmas=2.5,
                           on_frame=lambda key, name, frame: worker.put(
                               ("frame", key, index[name], frame.image)))
    clean = False
    try:
        t0 = time.perf_counter()
        capture.start()
        for step in todo:
            if control is not None:
                if getattr(control, "pause_requested", False):
                    projector.blank()
                    worker.drain()  # every step taken is recorded before the pause
                control.checkpoint()
            worker.check()
            t1 = time.perf_counter()
            angle = capture.move(controller, settings.start_deg + step * 360.0 / settings.steps)
            seconds["move"] += time.perf_counter() - t1
            capture.take((step, 0), shots)
            capture.complete((step, 0), shots, tries=STEP_TRIES)
            for key, _ in capture.finished():
                worker.put(("done", key, angle))
        seconds["capture"] += time.perf_counter() - t0 - seconds["move"]
        projector.blank()
        worker.close()
        clean = True
    finally:
        if not clean:
            try:
                projector.blank()
            except DeviceError:
                log.warning("could not blank projector %s", projector.name)
            try:
                worker.close()
            except BaseException as exc:  # the error that stopped the scan is the one to report
                log.warning("while stopping the scan: %s", exc)


def decode_step(frames: list[np.ndarray], colour: np.ndarray | None,
                spec: GrayCodeSpec | PhaseGraySpec, angle: float) -> dict[str, np.ndarray]:
    """Decode one step's frames: what a session keeps of it.

    Returns
    -------
    dict
        ``angle`` (degrees), ``proj_x``, ``proj_y`` ((H, W) float32 projector
        pixels, NaN where invalid), ``mask`` ((H, W) bool) and ``colour``
        ((H, W, 3) uint8 BGR from the white frame; absent if there was none).
    """
    dec = decode_phase(frames, spec) if isinstance(spec, PhaseGraySpec) else \
        decode_gray(frames, spec)
    return step_record(dec, colour, angle)


def step_record(dec: DecodeResult, colour: np.ndarray | None,
                angle: float) -> dict[str, np.ndarray]:
    """What a session keeps of one decoded step (see :func:`decode_step`)."""
    record = {"angle": np.array(angle), "proj_x": dec.proj_x.astype(np.float32),
              "proj_y": dec.proj_y.astype(np.float32), "mask": dec.mask}
    if colour is not None:
        record["colour"] = colour
    return record


def structured_step_cloud(record: dict[str, np.ndarray], step: int, calibration: Calibration,
                          settings: StructuredSettings) -> PointCloud:
    """Triangulate one recorded step (see :func:`decode_step`) into object-frame points."""
    angle = float(record["angle"])
    proj_x, proj_y = record["proj_x"], record["proj_y"]
    # Wrong periods along the epipolar line pass the ray gate: the neighbours catch them.
    mask = consistent_mask(proj_x, proj_y, record["mask"])
    if settings.stride > 1:
        keep = np.zeros_like(mask)
        keep[::settings.stride, ::settings.stride] = True
        mask = mask & keep
    pix, pts_cam = points_from_maps(proj_x, proj_y, mask, calibration.camera,
                                    calibration.projector, max_gap_mm=settings.max_gap_mm,
                                    max_error_px=settings.max_error_px)
    edge = depth_edges(pix, pts_cam, mask.shape)
    pix, pts_cam = pix[~edge], pts_cam[~edge]
    obj = camera_to_object(pts_cam, calibration.table_to_camera, angle)
    radius = np.hypot(obj[:, 0], obj[:, 1])
    ok = ((obj[:, 2] >= settings.min_z_mm) & (obj[:, 2] <= settings.max_height_mm)
          & (radius <= settings.max_radius_mm))
    pix, obj = pix[ok], obj[ok]
    colour = record.get("colour")
    if colour is not None and len(pix):
        bgr = sample_bilinear(colour, pix)
        colors = np.clip(np.rint(bgr[:, ::-1]), 0, 255).astype(np.uint8)
    else:
        colors = np.zeros((len(pix), 3), np.uint8)
    view = np.tile(rotation_z(-angle) @ calibration.camera_center_table, (len(obj), 1))
    return PointCloud(points=obj, colors=colors, normals=None, viewpoints=view,
                      laser=np.full(len(obj), PROJECTOR_SOURCE, np.int8),
                      step=np.full(len(obj), step, np.int32))
