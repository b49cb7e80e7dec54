"""The calibration wizard of ``triscan ui``: its back end (the ``triscan.ui`` entry point).

:class:`Wizard` implements :class:`scanner.web.plugins.Wizard`: a fast board detector
for the live view, and :meth:`Wizard.start`, which checks a ``POST /api/calibrate`` body
and makes the calibration job (:class:`~calibration.jobs.CalibrationJob` for the laser
turntable, :class:`~calibration.jobs.ProjectorCalibrationJob` for the projector).  The
job gets a board placer of this module's: the simulator's own placer moves the
simulated board first (on hardware there is none), then the UI's ``wait_for_board``
shows the live detection until the person (or the auto-capture) says the board is in
place.  So the simulator and the hardware go through the same pages.

The :class:`CalibrationRun` that :meth:`Wizard.start` returns turns each per-view event
into the page's ``view_result`` message (with the corner coverage so far) and, once the
job has solved, writes the calibration file and the report PNG and judges every
figure against a stated limit (see the ``*_LIMIT_*`` constants for where each comes from).
"""

from __future__ import annotations

import io
import math
import textwrap
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from calibration.board import DARK_LEVEL, BoardSpec, Detection
from calibration.intrinsics import coverage_grid
from calibration.jobs import (
    HAND_HELD,
    TABLE,
    CalibrationJob,
    ProcamViewResult,
    ProjectorCalibrationJob,
    ProjectorOutcome,
    TableViewResult,
    ViewResult,
)
from calibration.report import write_png, write_report
from calibration.routine import (
    CalibrationOutcome,
    CalibrationSettings,
    default_angles,
    hold_view_text,
    parse_lasers,
    stand_on_table_text,
)
from scanner.errors import CalibrationError, InputError
from scanner.web.plugins import BoardSeen, WaitForBoard, WizardResult

if TYPE_CHECKING:
    from scanner.devices.rig import BoardPlacer, Rig
    from scanner.io.calibration_file import Calibration
    from scanner.pipeline.job import Event, Job

__all__ = ["CalibrationRun", "LiveDetector", "Wizard", "WizardPlacer", "laser_checks",
           "projector_checks", "render_projector_report"]

#: The fields of a ``POST /api/calibrate`` body.
FIELDS = ("kind", "views", "board", "origin_height_mm", "auto_capture")
KINDS = ("laser", "projector")
DEFAULT_BOARD = "chessboard:9x6:15mm"
DEFAULT_VIEWS = 8
MAX_VIEWS = 64
#: Fewest views a calibration can be solved from: the camera intrinsics need the board in
#: 4 hand-held views (calibration.routine.solve_camera) and calibrate_projector needs 4
#: poses (its min_views); asking for fewer could only fail after the capture.
MIN_VIEWS = 4
#: The page's coverage grid: cells across and down.
COVERAGE_GRID = (8, 6)
#: Most corners one view_result carries (evenly thinned beyond that).
MAX_CORNERS_SENT = 200
#: The live detector looks at frames whose longer side is larger than this downscaled to it
#: (1280x960 -> 800x600): about 2.5x faster, and squares of a board held up are large.
LIVE_MAX_SIDE = 800

# The limits each figure is judged against.
#: Camera reprojection RMS, px: the README ("Print and calibrate") says to look for a
#: reprojection error under 0.5 px; the solve itself refuses a fit above
#: CalibrationSettings.max_reprojection_px (1 px).  Used for the camera's reprojection
#: in the projector calibration too.
CAMERA_RMS_LIMIT_PX = 0.5
#: Laser plane residual RMS, mm: the README says "plane residuals well under 0.1 mm on a
#: good set-up"; the solve refuses above CalibrationSettings.max_plane_rms_mm (0.25 mm).
PLANE_RMS_LIMIT_MM = 0.1
#: Share of a laser's stripe points off its plane: calibration.routine.solve notes a laser
#: with more than 30 % of its points off the plane ("reflections?").
OUTLIER_LIMIT = 0.3
#: Projector reprojection RMS, px: calibrate_projector drops a pose whose RMS in either
#: device exceeds its max_view_rms_px (1 px), so a fit above that is not a good one.
PROJECTOR_RMS_LIMIT_PX = 1.0
#: Smallest triangulation angle between camera and projector rays at the board, degrees:
#: no limit in the code; this module's rule of thumb (depth error grows as 1/tan of the
#: angle: at 5 degrees one projector pixel already spans about 11 pixels of depth).
MIN_TRIANGULATION_DEG = 5.0
# The turntable axis residual is judged against CalibrationSettings.max_axis_residual_px
# (1 px), the limit the solve applies.


class Wizard:
    """The calibration wizard's back end (``calibration.web:Wizard``, no arguments)."""

    def detector(self, board: str) -> Callable[[np.ndarray], BoardSeen]:
        """A board detector for live frames.

        Parameters
        ----------
        board : str
            Board spec, e.g. ``chessboard:9x6:15mm``.

        Returns
        -------
        callable
            ``frame -> BoardSeen`` for (H, W, 3) BGR or (H, W) grey uint8 frames; never
            raises (a frame that is not an image is a board not found, saying why).

        Raises
        ------
        InputError
            For a board spec that does not parse (naming it).
        """
        return LiveDetector(BoardSpec.parse(board))

    def start(self, rig: Rig, request: Mapping[str, Any], *, base: Calibration | None,
              wait_for_board: WaitForBoard, out_dir: Path) -> CalibrationRun:
        """Check a ``POST /api/calibrate`` body and make the job (not started).

        Parameters
        ----------
        rig : Rig
            The open rig.
        request : mapping
            ``kind`` (``"laser"``, the default, or ``"projector"``), ``views`` (4-64,
            default 8), ``board`` (default ``chessboard:9x6:15mm``), ``origin_height_mm``
            (None: the simulator's own; needed on hardware for the laser kind),
            ``auto_capture`` (ignored: the UI's business).
        base : Calibration or None
            The calibration in use: its lasers name the lasers calibrated; the projector
            calibration keeps its camera, turntable and lasers (None: the camera is
            calibrated from the white frames too).
        wait_for_board : WaitForBoard
            Called for every board placement, after the simulator moved its board.
        out_dir : Path
            Where :meth:`CalibrationRun.finish` writes (created).

        Returns
        -------
        CalibrationRun

        Raises
        ------
        InputError
            Naming the field that is wrong or what the rig lacks.
        """
        if not isinstance(request, Mapping):
            raise InputError("calibrate: the request must be a JSON object")
        for key in request:
            if key not in FIELDS:
                raise InputError(f"{key}: unknown field (known: {', '.join(FIELDS)})")
        kind = request.get("kind")
        kind = "laser" if kind is None else kind  # null or missing: the default, as for all
        if kind not in KINDS:
            raise InputError(f"kind: {kind!r} is not 'laser' or 'projector'")
        views = request.get("views")
        views = _views(DEFAULT_VIEWS if views is None else views)
        board = request.get("board")
        # BoardSpec.parse's InputError names the board ("board 'x': ...").
        spec = BoardSpec.parse(DEFAULT_BOARD if board is None else board)
        height = _height(request.get("origin_height_mm"))
        if kind == "laser" and not rig.has_board:
            raise InputError("kind: the laser calibration needs a rig with a turntable board, "
                             "and this one has none")
        if kind == "projector" and rig.projector is None:
            raise InputError("kind: the projector calibration needs a rig with a projector, "
                             "and this one has none")
        size = (int(rig.camera.size[0]), int(rig.camera.size[1]))
        if kind == "projector" and base is not None and tuple(base.camera.size) != size:
            raise InputError(f"kind: the calibration in use is for a {base.camera.width}x"
                             f"{base.camera.height} camera but the camera gives {size[0]}x"
                             f"{size[1]}: calibrate the laser kind first")
        # The simulator's person, who moves its board; None on hardware.
        inner = rig.board_placer(spec, views=views, for_projector=kind == "projector")
        if kind == "laser" and height is None:
            if inner is None:
                raise InputError("origin_height_mm: measure the height of the board's lowest "
                                 "corner row above the table when it stands there (mm)")
            height = float(inner.origin_height_mm)  # type: ignore[attr-defined]
        try:
            out_dir = Path(out_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create {out_dir}: {exc.strerror or exc}") from None
        if kind == "projector":
            placer = WizardPlacer(inner, wait_for_board, 0.0)
            job: Job[Any] = ProjectorCalibrationJob(rig, spec, views=views, base=base,
                                                    placer=placer)
            return CalibrationRun(kind, job, spec, size, out_dir)
        assert height is not None
        if base is not None and base.lasers:
            lasers = parse_lasers(",".join(f"{las.name}:{las.output}" for las in base.lasers))
        else:
            lasers = parse_lasers("left,right")
        settings = CalibrationSettings(spec, height, lasers, angles_deg=default_angles(),
                                       views=views)
        placer = WizardPlacer(inner, wait_for_board, height)
        job = CalibrationJob(rig, settings, placer=placer)
        return CalibrationRun(kind, job, spec, size, out_dir, settings=settings)


def _views(value: Any) -> int:
    """The ``views`` field, checked."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_VIEWS:
        raise InputError(f"views: {value!r} is not a whole number from 1 to {MAX_VIEWS}")
    if value < MIN_VIEWS:
        raise InputError(f"views: {value} is too few; a calibration needs at least "
                         f"{MIN_VIEWS} views of the board")
    return value


def _height(value: Any) -> float | None:
    """The ``origin_height_mm`` field, checked (None stays None)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not 0 < value < 500:
        raise InputError(f"origin_height_mm: {value!r} is not a height from 0 to 500 mm")
    return float(value)


class WizardPlacer:
    """The board placer the wizard's jobs get: the simulator's placer moves its board
    (none on hardware), then the UI waits until the board is in place and still.

    Parameters
    ----------
    inner : BoardPlacer or None
        The rig's own placer (``rig.board_placer``), None on hardware.
    wait_for_board : WaitForBoard
        The UI's wait; it raises JobStopped for a stop, CalibrationError for a timeout.
    origin_height_mm : float
        Said in the table instruction.
    """

    def __init__(self, inner: BoardPlacer | None, wait_for_board: WaitForBoard,
                 origin_height_mm: float) -> None:
        self.inner = inner
        self.wait_for_board = wait_for_board
        self.origin_height_mm = origin_height_mm

    def hold_view(self, index: int, total: int, hint: str = "") -> None:
        """Have the board held up for one view and wait until it is in place.

        Parameters
        ----------
        index, total : int
            The view (0-based) and how many there are.
        hint : str
            Which part of the image still lacks corners; empty for none.
        """
        if self.inner is not None:
            self.inner.hold_view(index, total, hint)
        self.wait_for_board(HAND_HELD, index, total, hint, hold_view_text(index, total, hint))

    def stand_on_table(self) -> None:
        """Have the board stood on the turntable, facing the camera, and wait for it."""
        if self.inner is not None:
            self.inner.stand_on_table()
        self.wait_for_board(TABLE, 0, 1, "", stand_on_table_text(self.origin_height_mm))


class LiveDetector:
    """``frame -> BoardSeen`` for the live view, fast enough for every frame.

    A frame larger than :data:`LIVE_MAX_SIDE` is searched downscaled, and the corners
    scaled back.  Where that misses a board that is there (a chessboard the quick
    classic detector sees, or some ChArUco corners), the full frame is searched as the
    calibration's own capture will be.  The reasons are the detection's own words.

    Parameters
    ----------
    spec : BoardSpec
        The board.
    """

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec

    def __call__(self, frame: np.ndarray) -> BoardSeen:
        """Find the board in one live frame.

        Parameters
        ----------
        frame : (H, W, 3) BGR or (H, W) grey uint8 array

        Returns
        -------
        BoardSeen
            Found or not, why not in the detection's words, the corners in the frame's
            pixels (partial ChArUco corners too).
        """
        arr = np.asarray(frame)
        if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or min(arr.shape[:2], default=0) < 8:
            return BoardSeen(False, f"not an image: shape {arr.shape}, dtype {arr.dtype}")
        if arr.ndim == 3:
            if arr.shape[2] != 3:
                return BoardSeen(False, f"not a BGR image: shape {arr.shape}")
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
        h, w = arr.shape
        scale = max(h, w) / LIVE_MAX_SIDE
        if scale <= 1.0:
            return _seen(self.spec.detect(arr), 1.0, 1.0)
        size = (max(1, round(w / scale)), max(1, round(h / scale)))
        small = cv2.resize(arr, size, interpolation=cv2.INTER_AREA)
        det = self.spec.detect(small)
        if not det.ok and len(det.ids) < det.required and not _too_dark(small) \
                and self._board_there(small, det):
            return _seen(self.spec.detect(arr), 1.0, 1.0)
        return _seen(det, w / size[0], h / size[1])

    def _board_there(self, small: np.ndarray, det: Detection) -> bool:
        """Whether a board the downscaled detection missed is likely there after all."""
        if self.spec.kind != "chessboard":
            return len(det.ids) > 0  # some ChArUco corners: the rest may be too small
        flags = (cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                 | cv2.CALIB_CB_FAST_CHECK)
        found, _ = cv2.findChessboardCorners(small, (self.spec.cols, self.spec.rows),
                                             flags=flags)
        return bool(found)


def _too_dark(grey: np.ndarray) -> bool:
    """Whether the detection would call ``grey`` too dark (judged on every 4th pixel)."""
    return float(np.percentile(grey[::4, ::4], 99)) < DARK_LEVEL


def _seen(det: Detection, fx: float, fy: float) -> BoardSeen:
    """A detection (in an image scaled by ``1/fx, 1/fy``) as full-frame BoardSeen."""
    pts = np.asarray(det.image_points, np.float64).reshape(-1, 2)
    if fx != 1.0 or fy != 1.0:  # pixel centres at integers: scale about -0.5
        pts = (pts + 0.5) * np.array([fx, fy]) - 0.5
    return BoardSeen(det.ok, "" if det.ok else det.reason, pts)


class CalibrationRun:
    """One calibration started from the page: the job, its messages and its ending.

    Parameters
    ----------
    kind : str
        ``"laser"`` or ``"projector"``.
    job : Job
        The calibration job (not started).
    board : BoardSpec
        The board.
    image_size : (int, int)
        Camera ``(width, height)``, pixels.
    out_dir : Path
        Where the files go.
    settings : CalibrationSettings or None
        The laser calibration's settings (None for the projector).
    """

    def __init__(self, kind: str, job: Job[Any], board: BoardSpec, image_size: tuple[int, int],
                 out_dir: Path, *, settings: CalibrationSettings | None = None) -> None:
        self.kind = kind
        self.job = job
        self.board = board
        self.image_size = image_size
        self.out_dir = out_dir
        self.settings = settings
        self._lock = threading.Lock()
        self._found: dict[int, np.ndarray] = {}  # corners of the views found, by index

    def message(self, event: Event) -> dict[str, Any] | None:
        """The page's ``view_result`` message for a per-view event, None for others.

        Parameters
        ----------
        event : Event
            A job event.

        Returns
        -------
        dict or None
            ``{"type": "view_result", "phase", "index", "done", "total", "found",
            "reason", "corners", "coverage", ("angle_deg" | "decoded_fraction")}``.
        """
        if not isinstance(event, (ViewResult, TableViewResult, ProcamViewResult)):
            return None
        corners = np.asarray(event.corners, np.float64).reshape(-1, 2)
        with self._lock:
            if not isinstance(event, TableViewResult) and event.found:
                self._found[event.index] = corners  # by index: a repeat counts once
            counts = coverage_grid(list(self._found.values()), self.image_size,
                                   grid=COVERAGE_GRID)
        if len(corners) > MAX_CORNERS_SENT:
            corners = corners[np.linspace(0, len(corners) - 1, MAX_CORNERS_SENT).astype(int)]
        msg: dict[str, Any] = {
            "type": "view_result", "phase": event.phase, "index": int(event.index),
            "done": int(event.done), "total": int(event.total), "found": bool(event.found),
            "reason": event.reason,
            "corners": [[round(float(u), 1), round(float(v), 1)] for u, v in corners
                        if math.isfinite(u) and math.isfinite(v)],
            "coverage": {"cols": COVERAGE_GRID[0], "rows": COVERAGE_GRID[1],
                         "counts": [int(c) for c in counts.ravel()]},
        }
        if isinstance(event, TableViewResult):
            msg["angle_deg"] = round(float(event.angle_deg), 3)
        elif isinstance(event, ProcamViewResult):
            msg["decoded_fraction"] = round(float(event.decoded_fraction), 4)
        return msg

    def finish(self, outcome: Any) -> WizardResult:
        """Write ``calibration.json`` and the report PNG and judge every figure.

        Parameters
        ----------
        outcome : CalibrationOutcome or ProjectorOutcome
            The job's result (not None).

        Returns
        -------
        WizardResult

        Raises
        ------
        TriscanError
            When the files cannot be written (or there is no outcome).
        """
        if outcome is None:
            raise CalibrationError(f"{self.job.name}: no result to save (stopped?)")
        file = self.out_dir / "calibration.json"
        if isinstance(outcome, CalibrationOutcome):
            assert self.settings is not None
            report = self.out_dir / "calibration.png"
            outcome.calibration.save(file)
            write_report(outcome.report, report)
            checks = laser_checks(outcome, self.settings)
        elif isinstance(outcome, ProjectorOutcome):
            report = self.out_dir / "projector.png"
            outcome.calibration.save(file)
            checks = projector_checks(outcome)
            write_png(render_projector_report(outcome, self.image_size, checks), report,
                      "projector report")
        else:
            raise CalibrationError(f"{self.job.name}: unexpected result {type(outcome).__name__}")
        return WizardResult(calibration=outcome.calibration, checks=checks,
                            passed=all(c["pass"] for c in checks), file=file, report=report,
                            notes=list(outcome.notes))


# ------------------------------------------------------------------------------ checks


def _check(name: str, value: float, unit: str, limit: float, words: str, *,
           at_least: bool = False, fmt: str = ".3f", why: str = "") -> dict[str, Any]:
    """One figure judged: below ``limit`` (or at least it, with ``at_least``); ``words``
    follow the value, ``why`` the limit."""
    finite = math.isfinite(value)
    ok = finite and (value >= limit if at_least else value <= limit)
    bound = "at least " if at_least else ""
    verdict = "good" if ok else ("too low" if at_least else "too high") if finite else "n/a"
    shown = f"{value:{fmt}} {unit}" if finite else "n/a"
    return {"name": name, "value": round(value, 4) if finite else None, "unit": unit,
            "limit": limit, "pass": ok,
            "words": f"{shown}{words}: {verdict} (limit {bound}{limit:g} {unit}{why})"}


def laser_checks(outcome: CalibrationOutcome,
                 settings: CalibrationSettings) -> list[dict[str, Any]]:
    """The laser calibration's figures, each judged against its limit.

    Parameters
    ----------
    outcome : CalibrationOutcome
    settings : CalibrationSettings
        The settings it was solved with (the axis limit).

    Returns
    -------
    list of dict
        Camera reprojection, turntable axis, and per laser its plane residual and
        outlier share (see :class:`scanner.web.plugins.WizardResult`).
    """
    checks = []
    intr = outcome.intrinsics
    if intr is not None:
        n = int(np.sum(intr.used))
        checks.append(_check("camera reprojection", float(intr.rms_px), "px",
                             CAMERA_RMS_LIMIT_PX, f" RMS over {n} views"))
    fit = outcome.turntable
    checks.append(_check("turntable axis", float(fit.residual_px), "px",
                         settings.max_axis_residual_px,
                         f" RMS ({fit.residual_mm:.3f} mm) over {len(fit.angles_deg)} angles"))
    for name, pf in outcome.planes.items():
        checks.append(_check(f"laser {name} plane", float(pf.rms_mm), "mm", PLANE_RMS_LIMIT_MM,
                             f" RMS over {int(np.sum(pf.inliers))} points", fmt=".3f"))
        checks.append(_check(f"laser {name} outliers", 100 * float(pf.outlier_fraction), "%",
                             100 * OUTLIER_LIMIT, " of the stripe points off the plane",
                             fmt=".1f"))
    return checks


def _board_distance_mm(outcome: ProjectorOutcome) -> float:
    """Median distance of the board from the camera over the poses used, mm."""
    d = [float(np.linalg.norm(p.translation)) for p in outcome.result.board_poses
         if p is not None]
    return float(np.median(d)) if d else math.nan


def projector_checks(outcome: ProjectorOutcome) -> list[dict[str, Any]]:
    """The projector calibration's figures, each judged against its limit.

    Parameters
    ----------
    outcome : ProjectorOutcome

    Returns
    -------
    list of dict
        Projector reprojection, camera reprojection and the camera-projector baseline.
    """
    res = outcome.result
    n = int(np.sum(res.views_used))
    corners = int(np.sum(np.asarray(res.corners_used)[np.asarray(res.views_used, bool)]))
    over = f" RMS over {n} poses ({corners} corners)"
    checks = [
        _check("projector reprojection", float(res.rms_projector_px), "px",
               PROJECTOR_RMS_LIMIT_PX, over),
        _check("camera reprojection", float(res.rms_camera_px), "px", CAMERA_RMS_LIMIT_PX,
               over),
    ]
    distance = _board_distance_mm(outcome)
    baseline = float(res.baseline_mm)
    limit = distance * math.tan(math.radians(MIN_TRIANGULATION_DEG))
    if math.isfinite(limit):
        angle = math.degrees(math.atan2(baseline, distance))
        check = _check("baseline", baseline, "mm", round(limit, 1),
                       f" between camera and projector, {angle:.1f}° at the board's "
                       f"{distance:.0f} mm", at_least=True, fmt=".1f",
                       why=f", {MIN_TRIANGULATION_DEG:g}°")
    else:
        check = _check("baseline", baseline, "mm", math.nan, " (no board pose to judge by)",
                       at_least=True, fmt=".1f")
        check["limit"] = None
    checks.append(check)
    return checks


# ------------------------------------------------------------------ projector report

_FS = 11


def render_projector_report(outcome: ProjectorOutcome, image_size: tuple[int, int],
                            checks: list[dict[str, Any]]) -> bytes:
    """The projector calibration's one-page report (1400 x 1000 px PNG).

    Panels: per pose the decoded share and the corners with projector coordinates;
    per pose the reprojection RMS in projector and camera; where the corners fell in
    the projector's image; the figures, checks and notes.

    Parameters
    ----------
    outcome : ProjectorOutcome
    image_size : (int, int)
        Camera ``(width, height)``, pixels.
    checks : list of dict
        As :func:`projector_checks` gives them.

    Returns
    -------
    bytes
        The PNG file's contents.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    res = outcome.result
    views = outcome.views
    fig = Figure(figsize=(14.0, 10.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle("triscan projector calibration", fontsize=16, fontweight="bold")
    grid = fig.add_gridspec(2, 2)
    x = np.arange(len(views))

    ax = fig.add_subplot(grid[0, 0])
    decoded = [100 * v.decoded_fraction for v in views]
    ax.bar(x, decoded, color="tab:blue", width=0.7)
    for k, v in enumerate(views):
        if not v.detection.ok:
            label = "board not found"
        else:
            got = 0 if v.projection is None else int(np.sum(v.projection.ok))
            label = f"{got}/{len(v.detection.ids)} corners"
        ax.text(k, decoded[k] + 1, label, ha="center", va="bottom", fontsize=9, rotation=90)
    ax.set_ylim(0, 130)
    ax.set_title("Decoded share of the camera's pixels, per pose", fontsize=13)
    ax.set_xlabel("pose", fontsize=_FS)
    ax.set_ylabel("decoded [%]", fontsize=_FS)
    ax.set_xticks(x)
    ax.grid(True, axis="y", alpha=0.3)

    ax = fig.add_subplot(grid[0, 1])
    pr = np.asarray(res.view_rms_projector_px, np.float64)
    cr = np.asarray(res.view_rms_camera_px, np.float64)
    xs = np.arange(len(pr))
    ax.bar(xs - 0.18, np.nan_to_num(pr), width=0.36, color="tab:purple", label="projector")
    ax.bar(xs + 0.18, np.nan_to_num(cr), width=0.36, color="tab:green", label="camera")
    for k in np.flatnonzero(~np.isfinite(pr)):
        ax.text(k, 0.01, "not used", ha="center", va="bottom", rotation=90, fontsize=9)
    ax.axhline(PROJECTOR_RMS_LIMIT_PX, color="tab:purple", ls="--", lw=1,
               label=f"projector limit {PROJECTOR_RMS_LIMIT_PX:g} px")
    ax.axhline(CAMERA_RMS_LIMIT_PX, color="tab:green", ls="--", lw=1,
               label=f"camera limit {CAMERA_RMS_LIMIT_PX:g} px")
    ax.set_title(f"Reprojection RMS per pose (projector {res.rms_projector_px:.3f} px, "
                 f"camera {res.rms_camera_px:.3f} px)", fontsize=13)
    ax.set_xlabel("pose", fontsize=_FS)
    ax.set_ylabel("RMS [px]", fontsize=_FS)
    ax.set_xticks(xs)
    ax.legend(fontsize=10, loc="upper right")
    ax.grid(True, axis="y", alpha=0.3)

    ax = fig.add_subplot(grid[1, 0])
    pw, ph = res.projector.size
    for k, v in enumerate(views):
        if v.projection is None:
            continue
        p = np.asarray(v.projection.points)[np.asarray(v.projection.ok, bool)]
        ax.plot(p[:, 0], p[:, 1], ".", ms=5, label=f"pose {k}")
    ax.plot([0, pw, pw, 0, 0], [0, 0, ph, ph, 0], "k-", lw=1.5)
    ax.set_xlim(-0.03 * pw, 1.03 * pw)
    ax.set_ylim(1.03 * ph, -0.03 * ph)  # y down, as in the projector's image
    ax.set_aspect("equal")
    ax.set_title(f"Corners in the projector's {pw}x{ph} image", fontsize=13)
    ax.set_xlabel("x [projector px]", fontsize=_FS)
    ax.set_ylabel("y [projector px]", fontsize=_FS)
    if len(views) <= 16:
        ax.legend(fontsize=9, loc="upper right", ncols=2)

    ax = fig.add_subplot(grid[1, 1])
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("Summary and notes", fontsize=13)
    k = res.projector.matrix
    lines = [f"projector fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} px,",
             f"  centre ({k[0, 2]:.1f}, {k[1, 2]:.1f})",
             f"camera {image_size[0]}x{image_size[1]}", ""]
    for c in checks:
        lines += textwrap.wrap(f"{'PASS' if c['pass'] else 'FAIL'} {c['name']}: {c['words']}",
                               width=60, subsequent_indent="  ")
    lines.append("")
    for note in outcome.notes:
        lines += textwrap.wrap(note, width=60, subsequent_indent="  ")
    if len(lines) > 36:
        lines = [*lines[:35], f"... ({len(lines) - 35} more lines)"]
    ax.text(0.03, 0.97, "\n".join(lines), transform=ax.transAxes, ha="left", va="top",
            fontsize=10, family="monospace", linespacing=1.35)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()
