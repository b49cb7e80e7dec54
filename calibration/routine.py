"""The guided calibration routine: capture, then solve.

Capture (needs the scanner):

1. *Camera intrinsics*: someone holds the board up to the camera in a series
   of poses (a person prompted on the terminal, or the simulator's placer); the
   board is found in each laser-off frame.
2. *Turntable and lasers*: the board stands on the table; at each table angle
   a laser-off frame (board corners) and one frame per laser (its stripe).

Only features are kept (corners, stripe pixels), so memory does not grow with
the frames; with an :class:`ImageStore` every frame is also written to a folder
with a manifest, and :func:`observe_folder` reads such a folder back, so the
whole solve can be re-run offline (``triscan calibrate --from DIR``).

Solve (pure): intrinsics (:mod:`calibration.intrinsics`), the turntable axis
from every corner of every table view (:mod:`calibration.turntable`), then
each laser plane from its stripe points on the board
(:mod:`calibration.laser_plane`).  Each fit's standard deviations go into the
calibration's ``quality`` (the ``std_`` keys of
:mod:`scanner.io.calibration_file`), and a warning in words into the notes
when the views leave a parameter uncertain.  Every failure is a
:class:`~scanner.errors.CalibrationError` with one line that says which step
failed and why.

:class:`calibration.jobs.CalibrationJob` runs capture and solve as an
observable job (an event per view; board placements as events a front end
answers).
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

import cv2
import numpy as np

from calibration.board import BoardSpec, Detection
from calibration.intrinsics import IntrinsicsResult, calibrate_camera, coverage_grid, coverage_hint
from calibration.laser_plane import PlaneFit, board_points, fit_plane, uniform_background
from calibration.propagation import fit_std_quality
from calibration.report import ReportData, uncertainty_lines
from calibration.turntable import TurntableFit, fit_turntable
from calibration.uncertainty import fit_warnings
from scanner.devices.board import Board
from scanner.devices.camera import Camera
from scanner.errors import CalibrationError, InputError
from scanner.io.calibration_file import Calibration, LaserCalibration
from scanner.processing.geometry import CameraModel, Plane
from scanner.processing.laser import LineParams, extract_line

log = logging.getLogger(__name__)

__all__ = [
    "BoardPlacer", "CalibrationOutcome", "CalibrationSettings", "ImageStore", "Observations",
    "PromptPlacer", "TableView", "capture", "hold_view_text", "observe_folder",
    "observe_table_view", "parse_lasers", "solve", "solve_camera", "stand_on_table_text",
]

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "triscan-calibration-images"


def default_angles() -> tuple[float, ...]:
    """Table angles of the turntable phase: -60 to +60 degrees in 5-degree steps."""
    return tuple(float(a) for a in np.arange(-60.0, 60.1, 5.0))


@dataclass(frozen=True)
class CalibrationSettings:
    """What the routine does and what it accepts.

    Parameters
    ----------
    board : BoardSpec
        The printed board.
    origin_height_mm : float
        Height of the board's lowest row of corners above the table top when the
        board stands on the table, mm (measure it with a ruler).
    lasers : tuple of (str, int)
        Laser names and their firmware outputs.
    angles_deg : tuple of float
        Table angles of the turntable phase, degrees.
    views : int
        Hand-held views for the camera intrinsics.
    line : LineParams
        Stripe extraction.
    capture_timeout_s : float
        Deadline for each frame, seconds.
    min_table_views : int
        Table angles at which the board must be found.
    max_reprojection_px : float
        Largest acceptable intrinsics reprojection RMS, pixels.
    max_axis_residual_px : float
        Largest acceptable RMS reprojection of the turntable model, pixels.
    max_plane_rms_mm : float
        Largest acceptable RMS laser-plane residual, mm.
    min_laser_points : int
        Stripe points on the board needed per laser.
    """

    board: BoardSpec
    origin_height_mm: float
    lasers: tuple[tuple[str, int], ...] = (("left", 0), ("right", 1))
    angles_deg: tuple[float, ...] = field(default_factory=default_angles)
    views: int = 16
    line: LineParams = field(default_factory=LineParams)
    capture_timeout_s: float = 5.0
    min_table_views: int = 8
    max_reprojection_px: float = 1.0
    max_axis_residual_px: float = 1.0
    max_plane_rms_mm: float = 0.25
    min_laser_points: int = 200

    def __post_init__(self) -> None:
        if not np.isfinite(self.origin_height_mm) or not 0 <= self.origin_height_mm < 500:
            raise InputError(f"origin height {self.origin_height_mm} mm: expected 0 to 500 mm")
        if len(self.angles_deg) < 3:
            raise InputError("the turntable phase needs at least 3 table angles")
        names = [n for n, _ in self.lasers]
        if len(set(names)) != len(names):
            raise InputError(f"laser listed twice in {','.join(names)}")


def parse_lasers(text: str) -> tuple[tuple[str, int], ...]:
    """Parse ``left,right`` or ``left:0,right:1`` into (name, output) pairs.

    Without ``:N`` a laser's output is its position in the list.

    Returns
    -------
    tuple of (str, int)
        ``(name, firmware output)`` per laser, in the order given.

    Raises
    ------
    InputError
        For an empty list, a bad output number or a name given twice.
    """
    out = []
    for k, item in enumerate(p.strip() for p in text.split(",")):
        if not item:
            continue
        name, _, num = item.partition(":")
        try:
            output = int(num) if num else k
        except ValueError:
            raise InputError(f"--lasers {text!r}: output of {name!r} must be 0..3") from None
        if not 0 <= output <= 3 or not name:
            raise InputError(f"--lasers {text!r}: expected NAME or NAME:OUTPUT with OUTPUT 0..3")
        out.append((name, output))
    if not out:
        raise InputError("--lasers names no laser")
    if len({n for n, _ in out}) != len(out):
        raise InputError(f"--lasers {text!r}: a laser is named twice")
    return tuple(out)


class BoardPlacer(Protocol):
    """Whoever moves the board for the routine: a person, or the simulator."""

    def hold_view(self, index: int, total: int, hint: str) -> None:
        """Hold the board up to the camera for view ``index`` of ``total``; return when still."""

    def stand_on_table(self) -> None:
        """Stand the board on the table facing the camera; return when it is there."""


def hold_view_text(index: int, total: int, hint: str) -> str:
    """What a person is asked for hand-held view ``index`` (0-based) of ``total``.

    Parameters
    ----------
    index, total : int
        The view, and how many there are.
    hint : str
        Which part of the image still lacks corners; empty for none.
    """
    extra = f" {hint}." if hint else ""
    return (f"view {index + 1}/{total}: hold the board still, tilted 20-40° from the last "
            f"pose, whole pattern in view.{extra}")


def stand_on_table_text(origin_height_mm: float) -> str:
    """What a person is asked before the turntable phase.

    Parameters
    ----------
    origin_height_mm : float
        Height of the board's lowest corner row above the table, mm (as measured).
    """
    return ("stand the board on the turntable facing the camera, about 2 cm in front of the "
            f"centre, lowest corner row {origin_height_mm:g} mm above the table")


class PromptPlacer:
    """A person at the terminal, prompted for each board placement.

    Parameters
    ----------
    origin_height_mm : float
        Shown in the table prompt, so the person places the board as measured.
    stream_in, stream_out : text streams
        Where the answers come from and the prompts go (stdin, stderr).
    """

    def __init__(self, origin_height_mm: float, stream_in: IO[str] | None = None,
                 stream_out: IO[str] | None = None) -> None:
        self.origin_height_mm = origin_height_mm
        self._in = stream_in or sys.stdin
        self._out = stream_out or sys.stderr

    def _ask(self, text: str) -> None:
        self._out.write(text + " [Enter] ")
        self._out.flush()
        if not self._in.readline():
            raise InputError("calibration cancelled (input closed)")

    def hold_view(self, index: int, total: int, hint: str) -> None:
        """Ask for the next hand-held pose, with the coverage hint."""
        self._ask(hold_view_text(index, total, hint))

    def stand_on_table(self) -> None:
        """Ask for the board to be stood on the table."""
        self._ask(stand_on_table_text(self.origin_height_mm))


class ImageStore:
    """Writes every calibration frame to a folder, with a manifest to re-run from.

    Parameters
    ----------
    folder : Path
        Created if missing; must not already hold a manifest (no silent overwrite).
    settings : CalibrationSettings
        Recorded in the manifest.
    """

    def __init__(self, folder: str | Path, settings: CalibrationSettings,
                 image_size: tuple[int, int], device: dict | None = None) -> None:
        self.folder = Path(folder)
        if (self.folder / MANIFEST).exists():
            raise InputError(f"--save-images {self.folder}: already holds a calibration; "
                             "choose an empty folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--save-images {self.folder}: {exc.strerror}") from None
        self.doc: dict = {
            "format": MANIFEST_FORMAT, "version": 1, "board": str(settings.board),
            "origin_height_mm": settings.origin_height_mm, "image_size": list(image_size),
            "lasers": [{"name": n, "output": o} for n, o in settings.lasers],
            "device": device or {}, "views": [], "table": [],
        }

    def _write(self, name: str, image: np.ndarray) -> str:
        path = self.folder / name
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise InputError(f"cannot write calibration image {path}")
        return name

    def add_view(self, index: int, image: np.ndarray) -> None:
        """Save hand-held view ``index``."""
        self.doc["views"].append({"file": self._write(f"view_{index:03d}.png", image)})
        self._flush()

    def add_table(self, index: int, angle_deg: float, off: np.ndarray,
                  ons: dict[str, np.ndarray]) -> None:
        """Save the frames of table angle ``index``."""
        entry = {"angle_deg": angle_deg, "off": self._write(f"table_{index:03d}_off.png", off),
                 "lasers": {n: self._write(f"table_{index:03d}_{n}.png", img)
                            for n, img in ons.items()}}
        self.doc["table"].append(entry)
        self._flush()

    def _flush(self) -> None:
        # Rewritten after every frame, atomically: a crash keeps what was captured.
        tmp = self.folder / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(self.doc, indent=1) + "\n")
        os.replace(tmp, self.folder / MANIFEST)


@dataclass(frozen=True)
class TableView:
    """What one table angle gave.

    Attributes
    ----------
    angle_deg : float
        Table angle (as the firmware reports it), degrees.
    detection : Detection
        Board corners in the laser-off frame.
    stripes : dict of str to (N, 2) array
        Per laser: stripe centres (pixels) where the background is even.
    raw_stripes : dict of str to (M, 2) array
        Per laser: every stripe centre found, before the background test.
    """

    angle_deg: float
    detection: Detection
    stripes: dict[str, np.ndarray]
    raw_stripes: dict[str, np.ndarray]

    @property
    def raw_counts(self) -> dict[str, int]:
        """Per laser: stripe rows found before the background test."""
        return {n: len(p) for n, p in self.raw_stripes.items()}


@dataclass
class Observations:
    """Everything the solve needs, from a live capture or a folder.

    Attributes
    ----------
    image_size : (int, int)
        Frame ``(width, height)``, pixels.
    views : list of Detection
        Hand-held views (empty when the camera comes from elsewhere).
    table : list of TableView
        Turntable views.
    device : dict
        Identity of firmware and camera.
    """

    image_size: tuple[int, int]
    views: list[Detection] = field(default_factory=list)
    table: list[TableView] = field(default_factory=list)
    device: dict = field(default_factory=dict)


def observe_table_view(angle_deg: float, off: np.ndarray, ons: dict[str, np.ndarray],
                       settings: CalibrationSettings) -> TableView:
    """Features of one table angle: corners in ``off``, each laser's stripe in ``ons``.

    Parameters
    ----------
    angle_deg : float
        Table angle, degrees.
    off : (H, W, 3) uint8 array
        Laser-off frame, BGR.
    ons : dict of str to (H, W, 3) uint8 array
        Frame with only that laser on, per laser name.
    settings : CalibrationSettings
    """
    detection = settings.board.detect(off)
    weights = np.asarray(settings.line.channel_weights, np.float32)
    background = off.astype(np.float32) @ weights
    stripes, raw = {}, {}
    for name, on in ons.items():
        line = extract_line(on, off, settings.line)
        pix = line.pixels
        raw[name] = pix
        stripes[name] = pix[uniform_background(background, pix)]
    return TableView(float(angle_deg), detection, stripes, raw)


def capture(
    controller: Board,
    camera: Camera,
    placer: BoardPlacer,
    settings: CalibrationSettings,
    *,
    intrinsics: bool = True,
    store: ImageStore | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    view_done: Callable[[int, Detection], None] | None = None,
    table_done: Callable[[int, TableView], None] | None = None,
) -> Observations:
    """Run the capture phases on the scanner.

    Parameters
    ----------
    controller : Board
        Turntable and lasers.
    camera : Camera
    placer : BoardPlacer
        Moves the board (a person or the simulator).
    settings : CalibrationSettings
    intrinsics : bool
        Capture the hand-held views (False when the camera is calibrated already).
    store : ImageStore or None
        Also write every frame to a folder.
    progress : callable or None
        Called as ``progress(phase, done, total)``.
    view_done : callable or None
        Called as ``view_done(index, detection)`` after each hand-held view (0-based).
    table_done : callable or None
        Called as ``table_done(index, view)`` after each table angle, lasers off; an
        exception it raises (a job's stop) ends the capture there.

    Returns
    -------
    Observations

    Notes
    -----
    Lasers are off on every way out, including Ctrl-C and device errors.
    """
    obs = Observations(tuple(camera.size), device={"camera": camera.name})
    info = controller.identify()
    obs.device["firmware"] = f"{info.name} {info.version}"
    timeout = settings.capture_timeout_s
    try:
        controller.lasers_off()
        if intrinsics:
            found: list[np.ndarray] = []
            for k in range(settings.views):
                hint = coverage_hint(coverage_grid(found, camera.size)) if found else ""
                placer.hold_view(k, settings.views, hint)
                frame = camera.capture(timeout=timeout, not_before=time.monotonic())
                det = settings.board.detect(frame.image)
                obs.views.append(det)
                if det.ok:
                    found.append(det.image_points)
                else:
                    log.warning("view %d: %s", k + 1, det.reason)
                if store is not None:
                    store.add_view(k, frame.image)
                if view_done is not None:
                    view_done(k, det)
                if progress is not None:
                    progress("camera", k + 1, settings.views)
            if len(found) < 4:
                # No point turning the table for a calibration that cannot be solved.
                raise CalibrationError(
                    f"camera: board {settings.board} found in {len(found)} of {settings.views} "
                    f"hand-held views (need 4): {_reasons(obs.views)}")
        placer.stand_on_table()
        lasers = settings.lasers
        for k, target in enumerate(settings.angles_deg):
            angle = controller.move_to(target)
            off = camera.capture(timeout=timeout, not_before=time.monotonic())
            ons = {}
            for name, output in lasers:
                controller.set_laser(output, True)
                switched = time.monotonic()
                try:
                    ons[name] = camera.capture(timeout=timeout, not_before=switched).image
                finally:
                    controller.set_laser(output, False)
            if store is not None:
                store.add_table(k, angle, off.image, ons)
            obs.table.append(observe_table_view(angle, off.image, ons, settings))
            if table_done is not None:
                table_done(k, obs.table[-1])
            if progress is not None:
                progress("table", k + 1, len(settings.angles_deg))
        controller.move_to(0.0)
    finally:
        controller.lasers_off(quiet=True)
    return obs


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"calibration image {path} is missing or not an image")
    return image


def observe_folder(folder: str | Path, settings: CalibrationSettings | None = None,
                   ) -> tuple[Observations, CalibrationSettings]:
    """Read a folder written by :class:`ImageStore` and extract its features.

    A folder without a manifest is taken as hand-held views only: every image
    in it (PNG, JPEG, BMP, TIFF, in name order), for the camera intrinsics.

    Parameters
    ----------
    folder : path
        The folder with ``manifest.json`` and the frames, or just images.
    settings : CalibrationSettings or None
        Overrides; by default the board, origin height and lasers of the manifest.

    Returns
    -------
    (Observations, CalibrationSettings)

    Raises
    ------
    InputError
        For a missing folder or manifest, a bad manifest or a missing image.
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise InputError(f"--from {folder}: no such folder")
    if not path.is_file():
        return _observe_plain_folder(folder, settings)
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"format is {doc.get('format')!r}, not {MANIFEST_FORMAT!r}")
        board = BoardSpec.parse(doc["board"])
        size = (int(doc["image_size"][0]), int(doc["image_size"][1]))
        lasers = tuple((str(d["name"]), int(d["output"])) for d in doc["lasers"])
        views = [str(v["file"]) for v in doc["views"]]
        table = [(float(t["angle_deg"]), str(t["off"]),
                  {str(n): str(f) for n, f in t["lasers"].items()}) for t in doc["table"]]
        height = float(doc["origin_height_mm"])
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"--from {folder}: bad {MANIFEST}: {exc}") from None
    if settings is None:
        angles = tuple(a for a, _, _ in table)
        settings = CalibrationSettings(board, height, lasers,
                                       angles_deg=angles if len(angles) >= 3 else default_angles(),
                                       views=len(views))
    obs = Observations(size, device=dict(doc.get("device") or {}))
    for name in views:
        obs.views.append(settings.board.detect(_read_image(folder / name)))
    for angle, off_name, on_names in table:
        off = _read_image(folder / off_name)
        ons = {n: _read_image(folder / f) for n, f in on_names.items()
               if n in {name for name, _ in settings.lasers}}
        obs.table.append(observe_table_view(angle, off, ons, settings))
    return obs, settings


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _observe_plain_folder(folder: Path, settings: CalibrationSettings | None,
                          ) -> tuple[Observations, CalibrationSettings]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"--from {folder}: no {MANIFEST} and no images there")
    if settings is None:
        settings = CalibrationSettings(BoardSpec.parse("chessboard:9x6:15mm"), 0.0,
                                       views=len(files))
    obs: Observations | None = None
    for f in files:
        image = _read_image(f)
        size = (image.shape[1], image.shape[0])
        if obs is None:
            obs = Observations(size, device={"camera": f"images in {folder}"})
        elif size != obs.image_size:
            raise InputError(f"calibration image {f} is {size[0]}x{size[1]}, the others "
                             f"{obs.image_size[0]}x{obs.image_size[1]}")
        obs.views.append(settings.board.detect(image))
    assert obs is not None
    return obs, settings


def solve_camera(obs: Observations, settings: CalibrationSettings) -> IntrinsicsResult:
    """Camera intrinsics from the hand-held views.

    Parameters
    ----------
    obs : Observations
        What :func:`capture` or :func:`observe_folder` gave.
    settings : CalibrationSettings

    Returns
    -------
    IntrinsicsResult
        Camera model, reprojection RMS (px), the views used and a coverage hint.

    Raises
    ------
    CalibrationError
        When the board is found in too few views or the fit is poor.
    """
    board = settings.board
    good = [d for d in obs.views if d.ok]
    if len(good) < 4:
        why = _reasons(obs.views) or "no views captured"
        raise CalibrationError(
            f"camera: board {board} found in {len(good)} of {len(obs.views)} hand-held "
            f"views (need 4): {why}")
    # All views, found or not, so that view numbers in messages are capture order.
    intr = calibrate_camera([d.image_points for d in obs.views],
                            [d.object_points for d in obs.views], obs.image_size)
    if intr.rms_px > settings.max_reprojection_px:
        raise CalibrationError(
            f"camera: reprojection RMS {intr.rms_px:.2f} px exceeds "
            f"{settings.max_reprojection_px:g} px (blurred or moving board?)")
    return intr


@dataclass
class CalibrationOutcome:
    """A solved calibration with everything behind it.

    Attributes
    ----------
    calibration : Calibration
        Ready to save.
    intrinsics : IntrinsicsResult or None
        None when the camera came from an earlier calibration.
    turntable : TurntableFit
    planes : dict of str to PlaneFit
    report : ReportData
        For :func:`calibration.report.write_report`.
    notes : list of str
        Lines worth telling the user (warnings, figures).
    """

    calibration: Calibration
    intrinsics: IntrinsicsResult | None
    turntable: TurntableFit
    planes: dict[str, PlaneFit]
    report: ReportData
    notes: list[str]


def _reasons(detections: Sequence[Detection]) -> str:
    """The distinct reasons views failed, each once (alike up to numbers), with counts."""
    first: dict[str, str] = {}
    counts: dict[str, int] = {}
    for d in detections:
        if not d.ok:
            key = re.sub(r"\d+", "#", d.reason)
            first.setdefault(key, d.reason)
            counts[key] = counts.get(key, 0) + 1
    return "; ".join(f"{first[k]} ({n} views)" if n > 1 else first[k] for k, n in counts.items())


def solve(obs: Observations, settings: CalibrationSettings, *,
          camera: CameraModel | None = None, rng: np.random.Generator | None = None,
          ) -> CalibrationOutcome:
    """Calibrate from observations.

    Parameters
    ----------
    obs : Observations
    settings : CalibrationSettings
    camera : CameraModel or None
        Known intrinsics; None to calibrate them from ``obs.views``.
    rng : numpy.random.Generator or None
        RANSAC samples.

    Returns
    -------
    CalibrationOutcome

    Raises
    ------
    CalibrationError
        One line naming the step that failed and why.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    board = settings.board
    notes: list[str] = []
    intr: IntrinsicsResult | None = None
    if camera is None:
        intr = solve_camera(obs, settings)
        camera = intr.camera
        good = [d for d in obs.views if d.ok]
        if len(good) < len(obs.views):
            notes.append(f"camera: board not found in {len(obs.views) - len(good)} of "
                         f"{len(obs.views)} views: {_reasons(obs.views)}")
        notes += [f"camera: {r}" for r in intr.rejected if "corners" not in r]
        notes += [f"camera: {w}" for w in intr.warnings]
        if intr.coverage_hint:
            notes.append(f"camera: {intr.coverage_hint}")
    elif tuple(camera.size) != tuple(obs.image_size):
        raise CalibrationError(f"camera calibration is for {camera.width}x{camera.height} but "
                               f"the frames are {obs.image_size[0]}x{obs.image_size[1]}")

    seen = [v for v in obs.table if v.detection.ok]
    if len(seen) < settings.min_table_views:
        why = _reasons([v.detection for v in obs.table]) or "no table views captured"
        raise CalibrationError(
            f"turntable: board {board} found at {len(seen)} of {len(obs.table)} table angles "
            f"(need {settings.min_table_views}): {why}")
    missed = len(obs.table) - len(seen)
    if missed:
        notes.append(f"turntable: board not found at {missed} of {len(obs.table)} angles")
    flip = None
    if board.symmetric:
        obj = board.object_points()
        flip = (float(obj[:, 0].mean()), float(obj[:, 1].mean()))
    angles = np.array([v.angle_deg for v in seen])
    fit = fit_turntable(camera, [v.detection.image_points for v in seen],
                        [v.detection.object_points for v in seen], angles,
                        settings.origin_height_mm, flip_centre_mm=flip)
    notes += [f"turntable: {w}" for w in fit.warnings]
    if fit.residual_px > settings.max_axis_residual_px:
        raise CalibrationError(
            f"turntable: the board's motion is not a rotation about one axis (RMS "
            f"{fit.residual_px:.2f} px > {settings.max_axis_residual_px:g} px): did the board "
            "slip, or the table miss steps?")

    x0, y0, x1, y1 = board.extent_mm()
    region = (x0 + 1.0, y0 + 1.0, x1 - 1.0, y1 - 1.0)
    planes: dict[str, PlaneFit] = {}
    lasers: list[LaserCalibration] = []
    def laser_points(name: str, camera: CameraModel, fit: TurntableFit) -> np.ndarray:
        parts = [board_points(v.stripes[name], camera, fit.board_to_camera(v.angle_deg),
                              region)[0] for v in seen if len(v.stripes.get(name, ()))]
        return np.concatenate(parts) if parts else np.zeros((0, 3))

    for name, output in settings.lasers:
        raw = sum(view.raw_counts.get(name, 0) for view in seen)
        points = laser_points(name, camera, fit)
        if len(points) < settings.min_laser_points:
            if raw == 0:
                raise CalibrationError(
                    f"laser {name} (output {output}): not seen at any of {len(seen)} table "
                    "angles (is it connected and switched by that output?)")
            raise CalibrationError(
                f"laser {name} (output {output}): only {len(points)} stripe points on the board "
                f"over {len(seen)} angles (need {settings.min_laser_points}): the board must "
                "stand where the laser line crosses it")
        pf = fit_plane(points, rng=rng)
        if not pf.ok:
            raise CalibrationError(f"laser {name} (output {output}): plane fit failed: "
                                   f"{pf.reason}")
        if pf.rms_mm > settings.max_plane_rms_mm:
            raise CalibrationError(
                f"laser {name} (output {output}): plane residual {pf.rms_mm:.3f} mm RMS exceeds "
                f"{settings.max_plane_rms_mm:g} mm (a curved line: lens or laser optics?)")
        if pf.outlier_fraction > 0.3:
            notes.append(f"laser {name}: {100 * pf.outlier_fraction:.0f} % of stripe points "
                         "off the plane (reflections?)")
        planes[name] = pf
        plane = pf.plane
        if plane.distance < 0:  # one sign for every calibration: the camera on the -normal side
            plane = Plane(-plane.normal, -plane.distance)
        lasers.append(LaserCalibration(name, output, plane, pf.rms_mm))

    def refit(cam: CameraModel) -> tuple[TurntableFit, dict[str, np.ndarray]]:
        f = fit_turntable(cam, [v.detection.image_points for v in seen],
                          [v.detection.object_points for v in seen], angles,
                          settings.origin_height_mm, flip_centre_mm=flip)
        return f, {n: laser_points(n, cam, f) for n in planes}

    # The camera's uncertainty carried into the axis and planes (refitted under moved cameras).
    std = fit_std_quality(fit, planes, camera=camera, refit=refit,
                          camera_covariance=None if intr is None else intr.covariance)
    notes += fit_warnings((std["std_axis_direction_deg"], std["std_axis_point_mm"]),
                          {n: (std[f"std_laser_{n}_normal_deg"],
                               std[f"std_laser_{n}_distance_mm"]) for n in planes})
    quality = {
        "reprojection_rms_px": None if intr is None else intr.rms_px,
        "axis_residual_mm": fit.residual_mm,
        "axis_residual_px": fit.residual_px,
        "views_used": None if intr is None else int(intr.used.sum()),
        "table_views_used": len(seen),
        # Standard deviations (calibration file: "std_" keys).
        **({} if intr is None else intr.std_quality()),
        **std,
    }
    cal = Calibration(camera=camera, table_to_camera=fit.table_to_camera, lasers=tuple(lasers),
                      source="triscan calibrate", device=dict(obs.device), quality=quality,
                      board={"spec": str(board), "origin_height_mm": settings.origin_height_mm})
    report = _report_data(obs, intr, fit, planes, camera, notes,
                          uncertainty_lines(camera, quality, list(planes)))
    return CalibrationOutcome(cal, intr, fit, planes, report, notes)


def _report_data(obs: Observations, intr: IntrinsicsResult | None, fit: TurntableFit,
                 planes: dict[str, PlaneFit], camera: CameraModel, notes: list[str],
                 figures: list[str]) -> ReportData:
    if intr is not None:
        view_rms, used, rms, hint = intr.view_rms_px, intr.used, intr.rms_px, intr.coverage_hint
    else:
        view_rms, used, rms, hint = np.zeros(0), np.zeros(0, bool), float("nan"), ""
    origins = np.array([p.translation for p in fit.observed_poses])
    model = np.array([fit.board_to_camera(a).translation for a in fit.angles_deg])
    lines = [*figures, f"axis model RMS {fit.residual_px:.3f} px", *notes]
    return ReportData(
        image_size=tuple(obs.image_size), corners=[d.image_points for d in obs.views],
        view_rms_px=np.asarray(view_rms), view_used=np.asarray(used), rms_px=float(rms),
        coverage_hint=hint,
        laser_residuals_mm={n: pf.residuals_mm[pf.inliers] for n, pf in planes.items()},
        laser_rms_mm={n: pf.rms_mm for n, pf in planes.items()},
        laser_outlier_fraction={n: pf.outlier_fraction for n, pf in planes.items()},
        axis_point_mm=fit.axis_point, axis_direction=fit.axis_direction,
        board_origins_mm=origins, board_model_origins_mm=model, angles_deg=fit.angles_deg,
        axis_residual_mm=fit.residual_mm, notes=lines,
    )
