"""The laser-turntable scan loop.

For each step: move the table (and read back where it really is), capture a
laser-off frame, then one frame per laser with only that laser on; extract
the stripe, triangulate it against that laser's plane, turn it into the object
frame by the table angle and take its colour from the laser-off frame.  Only
points are kept, never images, so memory does not grow with the frame count.

Every way out of the loop (done, Ctrl-C, a device error) switches the lasers
off and returns the points captured so far.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from scanner.devices.board import Board
from scanner.devices.camera import Camera, Frame
from scanner.errors import (
    CalibrationError,
    CameraError,
    DeviceError,
    InputError,
    StorageError,
    TriscanError,
)
from scanner.io.calibration_file import Calibration, LaserCalibration
from scanner.models.cloud import PointCloud
from scanner.pipeline.job import JobStopped
from scanner.pipeline.pacing import PacedCapture, Shot, StepWorker, use_pacing
from scanner.processing.geometry import rotation_z
from scanner.processing.laser import LineParams, extract_line
from scanner.processing.triangulate import camera_to_object, sample_bilinear, triangulate_laser

log = logging.getLogger(__name__)

#: The ways a scan can pace its captures (see :class:`ScanSettings`).
PACINGS = ("auto", "stream", "wait")
#: Tries of one step before a paced scan gives up on it (lost frames).
STEP_TRIES = 5

__all__ = ["FrameHook", "ScanResult", "ScanSettings", "StepControl", "StepSink",
           "extract_laser_step", "laser_step_cloud", "laser_step_points", "process_laser_frame",
           "run_scan", "stop_reason"]


@dataclass(frozen=True)
class ScanSettings:
    """What to scan and how.

    Parameters
    ----------
    steps : int
        Table positions over a full turn (360 / steps degrees apart).
    lasers : tuple of str
        Names (from the calibration) of the lasers to use, in capture order.
    line : LineParams
        Stripe extraction parameters.
    start_deg : float
        Table angle of the first step, degrees.
    min_z_mm : float
        Points lower than this above the table top are dropped (the table itself).
    max_radius_mm : float
        Points farther than this from the axis are dropped (off the table).
    max_height_mm : float
        Points higher than this above the table are dropped.
    capture_timeout_s : float
        Deadline for each frame.
    laser_controls : dict
        Camera controls (name -> value) for the laser-on and laser-off frames
        (short exposure: a thin, unsaturated stripe).
    texture_controls : dict
        Camera controls for the colour frame (longer exposure); when given, each
        step captures a separate colour frame with them, else the laser-off
        frame gives the colour.
    pacing : str
        ``"stream"``: switches and moves timed to the camera's frame clock,
        frames chosen by exposure time, processing in a worker beside the
        capture (:mod:`scanner.pipeline.pacing`); ``"wait"``: each frame waited
        for until delivered before the next switch, processing in between;
        ``"auto"`` (default): ``"stream"`` when the camera streams (V4L2, the
        timed simulator) and the board moves without blocking, else ``"wait"``.
    """

    steps: int = 200
    lasers: tuple[str, ...] = ("left", "right")
    line: LineParams = field(default_factory=LineParams)
    start_deg: float = 0.0
    min_z_mm: float = 0.5
    max_radius_mm: float = 100.0
    max_height_mm: float = 300.0
    capture_timeout_s: float = 5.0
    laser_controls: dict[str, int | bool | str] = field(default_factory=dict)
    texture_controls: dict[str, int | bool | str] = field(default_factory=dict)
    pacing: str = "auto"

    def __post_init__(self) -> None:
        if self.pacing not in PACINGS:
            raise InputError(f"pacing must be one of {', '.join(PACINGS)}, got {self.pacing!r}")
        if self.steps < 1:
            raise InputError(f"steps must be at least 1, got {self.steps}")
        if not self.lasers:
            raise InputError("at least one laser must be chosen")
        if len(set(self.lasers)) != len(self.lasers):
            raise InputError(f"laser listed twice in {','.join(self.lasers)}")


@dataclass
class ScanResult:
    """Points and figures of a scan, complete or not.

    Attributes
    ----------
    cloud : PointCloud
        Object-frame points (mm) with colours, viewpoints, laser and step.
    steps_done, steps_total : int
        Completed steps and requested steps.
    stopped_by : str or None
        Why the scan ended early (one line), or None if it completed.
    seconds : dict of str to float
        Wall time spent moving, capturing and processing.
    error : TriscanError or None
        What stopped it, when something failed (a device, the disk); its type
        tells a front end what to suggest.
    by_user : bool
        True when the user stopped it (stop, Ctrl-C).
    """

    cloud: PointCloud
    steps_done: int
    steps_total: int
    stopped_by: str | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    error: TriscanError | None = None
    by_user: bool = False

    @property
    def complete(self) -> bool:
        """True when every step was scanned."""
        return self.stopped_by is None and self.steps_done == self.steps_total


def extract_laser_step(on: np.ndarray, off: np.ndarray, settings: ScanSettings,
                       colour: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The stripe of one laser-on / laser-off pair, with its colours: what a session keeps.

    Parameters
    ----------
    on, off : (H, W, 3) uint8 arrays
        BGR frames with the laser on and all lasers off, same table angle.
    settings : ScanSettings
        Its ``line`` parameters are used.
    colour : (H, W, 3) uint8 array or None
        BGR colour frame (texture settings); None: ``off``.

    Returns
    -------
    pixels : (N, 2) float64 array
        Sub-pixel stripe centres ``(u, v)``, pixels (distorted image coordinates).
    colors : (N, 3) uint8 array
        RGB colour at each centre.
    """
    line = extract_line(on, off, settings.line)
    if len(line) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3), np.uint8)
    pixels = line.pixels
    bgr = sample_bilinear(off if colour is None else colour, pixels)
    return pixels, np.clip(np.rint(bgr[:, ::-1]), 0, 255).astype(np.uint8)


def laser_step_points(pixels: np.ndarray, colors: np.ndarray, calibration: Calibration,
                      laser: LaserCalibration, angle_deg: float,
                      settings: ScanSettings) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate one laser's stripe pixels into object-frame points inside the working volume.

    Parameters
    ----------
    pixels : (N, 2) float array
        Stripe centres ``(u, v)``, pixels, as :func:`extract_laser_step` gives.
    colors : (N, 3) uint8 array
        Their RGB colours.
    calibration : Calibration
        Camera, turntable pose and laser planes.
    laser : LaserCalibration
        The laser that was on.
    angle_deg : float
        Table angle of the frames, degrees.
    settings : ScanSettings
        The working volume.

    Returns
    -------
    points : (M, 3) float64 array
        Object-frame points, millimetres (M <= N).
    colors : (M, 3) uint8 array
    """
    if len(pixels) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    cam_pts = triangulate_laser(np.asarray(pixels, np.float64), calibration.camera, laser.plane)
    obj = camera_to_object(cam_pts, calibration.table_to_camera, angle_deg)
    radius = np.hypot(obj[:, 0], obj[:, 1])
    keep = (
        np.isfinite(obj).all(axis=1)
        & (obj[:, 2] >= settings.min_z_mm)
        & (obj[:, 2] <= settings.max_height_mm)
        & (radius <= settings.max_radius_mm)
    )
    return obj[keep], colors[keep]


def process_laser_frame(
    on: np.ndarray,
    off: np.ndarray,
    calibration: Calibration,
    laser: LaserCalibration,
    angle_deg: float,
    settings: ScanSettings,
    colour: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Turn one laser-on / laser-off frame pair into object-frame points.

    :func:`extract_laser_step` then :func:`laser_step_points`.

    Returns
    -------
    points : (N, 3) float64 array
        Object-frame points, millimetres.
    colors : (N, 3) uint8 array
        RGB colour of each point from the colour (else laser-off) frame.
    """
    pixels, colors = extract_laser_step(on, off, settings, colour)
    return laser_step_points(pixels, colors, calibration, laser, angle_deg, settings)


def laser_step_cloud(record: dict[str, np.ndarray], step: int, calibration: Calibration,
                     settings: ScanSettings) -> PointCloud:
    """The points of one recorded step (see :data:`StepSink`), for the chosen lasers.

    ``record`` holds ``angle`` and, per laser name, ``NAME/pixels`` and
    ``NAME/colors``; lasers of ``settings`` missing from it give no points.
    """
    angle = float(record["angle"])
    centre = calibration.camera_center_table
    parts = []
    for name in settings.lasers:
        if f"{name}/pixels" not in record:
            continue
        las = calibration.laser(name)
        pts, cols = laser_step_points(record[f"{name}/pixels"], record[f"{name}/colors"],
                                      calibration, las, angle, settings)
        # The camera centre as seen from the object at this angle orients normals later.
        view = np.tile(rotation_z(-angle) @ centre, (len(pts), 1))
        parts.append(PointCloud(points=pts, colors=cols, normals=None, viewpoints=view,
                                laser=np.full(len(pts), las.output, np.int8),
                                step=np.full(len(pts), step, np.int32)))
    return PointCloud.concatenate(parts) if parts else PointCloud.empty()


#: ``frame_hook(step, angle_deg, off_frame, [(laser, on_frame), ...])``: a step's frames.
FrameHook = Callable[[int, float, Frame, list[tuple[LaserCalibration, Frame]]], None]


class StepControl(Protocol):
    """What a scan loop reports to and takes orders from (a :class:`~scanner.pipeline.job.Job`).

    ``checkpoint()`` is called before each step: it waits while the job is
    paused and raises :class:`~scanner.pipeline.job.JobStopped` to stop it.
    ``step_done(step, cloud, done, total)`` is called after each completed
    step with that step's points.
    """

    def checkpoint(self) -> None:
        """Wait while paused; raise :class:`~scanner.pipeline.job.JobStopped` to stop."""
        ...

    def step_done(self, step: int, cloud: PointCloud, done: int, total: int) -> None:
        """Step ``step`` is done, with its object-frame points (mm); ``done`` of ``total``."""
        ...


class StepSink(Protocol):
    """Where a scan puts each completed step (a session on disk).

    ``done`` lists the steps already recorded (a resumed scan skips them);
    ``record(step, data, frames)`` is called once per completed step with its
    extracted data (arrays by name) and, if ``keep_frames``, its raw frames.
    """

    done: set[int]
    keep_frames: bool

    def record(self, step: int, data: dict[str, np.ndarray],
               frames: dict[str, np.ndarray]) -> None:
        """Keep step ``step``: its extracted ``data`` and (if kept) raw ``frames``, by name;
        on disk before it returns."""
        ...


def run_scan(
    controller: Board,
    camera: Camera,
    calibration: Calibration,
    settings: ScanSettings,
    *,
    progress: Callable[[int, int], None] | None = None,
    frame_hook: FrameHook | None = None,
    sink: StepSink | None = None,
    control: StepControl | None = None,
) -> ScanResult:
    """Scan a full turn.

    Parameters
    ----------
    controller : Board
        The turntable and laser board.
    camera : Camera
        The camera; its frame size must match the calibration.
    calibration : Calibration
        Camera, turntable pose, laser planes.
    settings : ScanSettings
        Steps, lasers, extraction, working volume.
    progress : callable or None
        Called as ``progress(steps_done, steps_total)`` after each step.
    frame_hook : callable or None
        Called as ``frame_hook(step, angle_deg, off_frame, [(laser, on_frame), ...])``
        with each step's frames before they are dropped (saving raw frames, benchmarks).
    sink : StepSink or None
        Receives each completed step (a session); steps in ``sink.done`` are
        skipped, so the same call resumes an interrupted scan.
    control : StepControl or None
        Pauses and stops the scan between steps and hears of each one (a job).

    Returns
    -------
    ScanResult
        Always returned, also when a device fails, the session's disk is full,
        the job is stopped or the user presses Ctrl-C:
        ``stopped_by`` then says why and the cloud holds every completed step.

    Raises
    ------
    CalibrationError
        If the calibration does not fit the camera or lacks a chosen laser
        (checked before anything moves).
    """
    if tuple(camera.size) != calibration.camera.size:
        raise CalibrationError(
            f"calibration is for a {calibration.camera.width}x{calibration.camera.height} image "
            f"but camera {camera.name} delivers {camera.size[0]}x{camera.size[1]}"
        )
    lasers = [calibration.laser(name) for name in settings.lasers]
    paced = use_pacing(settings.pacing, camera, controller)
    tally = StepTally(settings.steps, progress, control)
    seconds = tally.seconds
    stopped_by: str | None = None
    try:
        controller.lasers_off()
        if settings.laser_controls:
            camera.set_controls(settings.laser_controls)
        todo = [k for k in range(settings.steps) if sink is None or k not in sink.done]
        tally.done = settings.steps - len(todo)

        def finish(step: int, angle: float, off: Frame, frames: list[Frame],
                   colour: Frame | None) -> None:
            t0 = time.perf_counter()
            if frame_hook is not None:
                frame_hook(step, angle, off, list(zip(lasers, frames, strict=True)))
            record: dict[str, np.ndarray] = {"angle": np.array(angle)}
            image = None if colour is None else colour.image
            for las, on in zip(lasers, frames, strict=True):
                pixels, cols = extract_laser_step(on.image, off.image, settings, image)
                record[f"{las.name}/pixels"] = pixels
                record[f"{las.name}/colors"] = cols
            step_cloud = laser_step_cloud(record, step, calibration, settings)
            if sink is not None:
                raw = {"off": off.image, **{las.name: f.image for las, f in
                                            zip(lasers, frames, strict=True)}}
                if image is not None:
                    raw["colour"] = image
                sink.record(step, record, raw if sink.keep_frames else {})
            seconds["process"] += time.perf_counter() - t0
            tally.step_done(step, step_cloud)

        if paced:
            _paced_steps(controller, camera, lasers, settings, todo, finish, tally, control)
        else:
            _waited_steps(controller, camera, lasers, settings, todo, finish, control, seconds)
    except BaseException as exc:
        # A session may hold a step the tally has not counted yet (interrupted between).
        done = max(tally.done, len(sink.done)) if sink is not None else tally.done
        stopped_by, error, by_user = stop_reason(exc, done, settings.steps)
    else:
        stopped_by, error, by_user = None, None, False
    finally:
        controller.lasers_off(quiet=True)
    if stopped_by:
        log.info("scan stopped: %s", stopped_by)
    parts = sorted(tally.parts, key=lambda c: int(c.step[0]) if len(c.step) else -1)
    cloud = PointCloud.concatenate(parts) if parts else PointCloud.empty()
    return ScanResult(cloud, tally.done, settings.steps, stopped_by, seconds, error, by_user)


class StepTally:
    """Completed steps of a scan, reported as they complete (from either thread)."""

    def __init__(self, total: int, progress: Callable[[int, int], None] | None,
                 control: StepControl | None) -> None:
        self.total = total
        self.done = 0
        self.parts: list[PointCloud] = []
        self.seconds = {"move": 0.0, "capture": 0.0, "process": 0.0}
        self._progress = progress
        self._control = control

    def step_done(self, step: int, cloud: PointCloud) -> None:
        self.parts.append(cloud)
        self.done += 1
        if self._progress is not None:
            self._progress(self.done, self.total)
        if self._control is not None:
            self._control.step_done(step, cloud, self.done, self.total)


#: ``finish(step, angle, off, [on frame per laser], colour frame or None)``: a step's frames.
_Finish = Callable[[int, float, Frame, list[Frame], Frame | None], None]


def _waited_steps(controller: Board, camera: Camera, lasers: list[LaserCalibration],
                  settings: ScanSettings, todo: list[int], finish: _Finish,
                  control: StepControl | None, seconds: dict[str, float]) -> None:
    """The ``"wait"`` loop: each frame waited for until delivered, processing in between."""
    texture = dict(settings.texture_controls)
    # Freshness times are on the camera's clock (real time on hardware, simulated time in
    # the timed simulator); perf_counter below only measures this host's own work.
    clock = camera.clock
    laser_values = {k: c.value for k, c in camera.controls().items()} if texture else {}
    for step in todo:
        if control is not None:
            control.checkpoint()
        t0 = time.perf_counter()
        angle = controller.move_to(settings.start_deg + step * 360.0 / settings.steps)
        t1 = time.perf_counter()
        colour = None
        if texture:
            # set_controls makes frames exposed before the change stale, like a move does.
            changed = camera.set_controls(texture)  # with any automatic mode it switched
            colour = camera.capture(timeout=settings.capture_timeout_s, not_before=clock.now())
            camera.set_controls({k: laser_values[k] for k in changed
                                 if laser_values.get(k) is not None})
        # Frames exposed before the table stopped may show it moving: never use them.
        off = camera.capture(timeout=settings.capture_timeout_s, not_before=clock.now())
        frames = []
        for las in lasers:
            controller.set_laser(las.output, True)
            switched = clock.now()
            try:
                frames.append(camera.capture(timeout=settings.capture_timeout_s,
                                             not_before=switched))
            finally:
                controller.set_laser(las.output, False)
        seconds["move"] += t1 - t0
        seconds["capture"] += time.perf_counter() - t1
        finish(step, angle, off, frames, colour)


def _paced_steps(controller: Board, camera: Camera, lasers: list[LaserCalibration],
                 settings: ScanSettings, todo: list[int], finish: _Finish,
                 tally: StepTally, control: StepControl | None) -> None:
    """The ``"stream"`` loop (see :mod:`scanner.pipeline.pacing`).

    Each step's shots (colour frame, laser-off frame, one per laser) are timed
    to the frame clock; the order alternates from step to step, so the state
    at the end of one step is the first of the next and needs no switch.  Done
    steps go to a worker that extracts and records them while the table turns;
    a step with a shot that got no fresh frame (a dropped frame) is taken again
    as soon as that is known (its frames come a latency later, during the next
    move), the table coming back to it from the step before.
    """
    clock = camera.clock
    texture = dict(settings.texture_controls)
    exposure = camera.exposure_s
    restore: dict[str, int | bool | str] = {}
    texture_exposure = None
    if texture:
        laser_values = {k: c.value for k, c in camera.controls().items()}
        changed = camera.set_controls(texture)
        texture_exposure = camera.exposure_s
        restore = {k: laser_values[k] for k in changed if laser_values.get(k) is not None}
        camera.set_controls(restore)
    outputs: set[int] = set()  # lasers_off() ran: every output is off
    mode = ["laser"]

    def state(on: frozenset[int], colour: bool) -> Callable[[], float]:
        def apply() -> float:
            want = "texture" if colour else "laser"
            if want != mode[0]:
                camera.set_controls(texture if colour else restore)
                mode[0] = want
            for i in sorted(outputs - on):
                controller.set_laser(i, False)
                outputs.discard(i)
            for i in sorted(on - outputs):
                controller.set_laser(i, True)
                outputs.add(i)
            return clock.now()
        return apply

    shots = ([Shot("colour", state(frozenset(), True), texture_exposure)] if texture else []) \
        + [Shot("off", state(frozenset(), False), exposure)] \
        + [Shot(las.name, state(frozenset({las.output}), False), exposure) for las in lasers]
    capture = PacedCapture(camera, timeout_s=settings.capture_timeout_s)

    def work(item: tuple[int, float, dict[str, Frame]]) -> None:
        step, angle, frames = item
        finish(step, angle, frames["off"], [frames[las.name] for las in lasers],
               frames.get("colour"))

    worker: StepWorker[tuple[int, float, dict[str, Frame]]] = StepWorker(work)
    clean = False
    try:
        t0 = time.perf_counter()
        capture.start()
        queue = collections.deque((step, 0) for step in todo)
        angles: dict[tuple[int, int], float] = {}
        position = -math.inf
        index = 0
        misses = {"count": 0, "patient": False}

        def hand_over() -> None:
            for key, frames in capture.finished():
                worker.put((key[0], angles.pop(key), frames))
            for key in capture.failed():
                angles.pop(key)
                step, attempt = key
                if attempt + 1 >= STEP_TRIES:
                    raise CameraError(f"camera {camera.name}: no fresh frame for step {step} in "
                                      f"{STEP_TRIES} tries (frames lost, or a frame clock the "
                                      "camera does not keep)")
                log.info("step %d: a frame was lost; taking it again", step)
                queue.appendleft((step, attempt + 1))  # at once, while the table is near
                misses["count"] += 1
                if not misses["patient"] and misses["count"] > max(3, 0.1 * index):
                    misses["patient"] = True
                    log.warning("camera %s misses its frame clock (%d of %d steps): waiting "
                                "for each frame from now on", camera.name, misses["count"],
                                index)

        while queue or angles:
            if queue and control is not None and getattr(control, "pause_requested", False):
                capture.flush()
                state(frozenset(), False)()  # no laser left on while paused
                hand_over()
                worker.drain()  # every step taken is recorded before the pause
                control.checkpoint()  # waits while paused
                continue
            if queue:
                step, attempt = queue.popleft()
                if control is not None:
                    control.checkpoint()
                worker.check()
                nominal = settings.start_deg + step * 360.0 / settings.steps
                # A step taken again is approached in the scan's direction, a turn on.
                t1 = time.perf_counter()
                if attempt and position > nominal - 1e-9:
                    # Taken again after the table went on: back to the step before, then
                    # forward onto it, so that every step is approached the same way
                    # (backlash).
                    capture.move(controller, nominal - 360.0 / settings.steps)
                position = capture.move(controller, nominal)
                tally.seconds["move"] += time.perf_counter() - t1
                angles[(step, attempt)] = position
                # Taken a third time, or on a camera that misses its frame clock: each shot is
                # held until its frame is delivered (slower, but it cannot miss).
                capture.take((step, attempt), shots if index % 2 == 0 else shots[::-1],
                             hold=attempt > 1 or misses["patient"])
                index += 1
            else:
                capture.flush()
            hand_over()
        tally.seconds["capture"] += time.perf_counter() - t0 - tally.seconds["move"]
        controller.lasers_off()
        if mode[0] == "texture":
            camera.set_controls(restore)  # the camera is left as the scan found it
        worker.close()
        clean = True
    finally:
        if not clean:
            controller.lasers_off(quiet=True)  # lasers off before the last steps are recorded
            if mode[0] == "texture":
                try:
                    camera.set_controls(restore)
                except DeviceError as exc:
                    log.warning("could not set the camera back to the laser controls: %s", exc)
            try:
                worker.close()
            except BaseException as exc:  # the error that stopped the scan is the one to report
                log.warning("while stopping the scan: %s", exc)


def stop_reason(exc: BaseException, done: int,
                total: int) -> tuple[str, TriscanError | None, bool]:
    """Why a scan loop ended early, as ``(stopped_by, error, by_user)``; re-raises what
    is not a reason to stop cleanly (a bug).

    A stopped job, Ctrl-C, a failed device and a failed session write end the
    scan with what was captured so far; the message of a failed session write
    already says which steps are kept.
    """
    if isinstance(exc, JobStopped):
        return f"{exc.reason} after {done} of {total} steps", None, True
    if isinstance(exc, KeyboardInterrupt):
        return f"interrupted by the user after {done} of {total} steps", None, True
    if isinstance(exc, DeviceError):
        return f"{exc} (after {done} of {total} steps)", exc, False
    if isinstance(exc, StorageError):
        return str(exc), exc, False
    raise exc


def laser_names(text: str, available: Sequence[str]) -> tuple[str, ...]:
    """Parse ``--lasers left,right`` against the calibration's laser names.

    Raises
    ------
    InputError
        Naming an unknown laser.
    """
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    for n in names:
        if n not in available:
            raise InputError(f"unknown laser {n!r} in --lasers (calibration has: "
                             f"{', '.join(available)})")
    if not names:
        raise InputError("--lasers names no laser")
    return names
