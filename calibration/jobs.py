"""The calibration routines as observable jobs: a result per view, board placements as events.

A :class:`CalibrationJob` (camera intrinsics, turntable axis and laser planes)
and a :class:`ProjectorCalibrationJob` (the projector) are
:class:`~scanner.pipeline.job.Job` objects like a scan: run them in this
thread (:meth:`~scanner.pipeline.job.Job.run`) or in their own
(:meth:`~scanner.pipeline.job.Job.start`), observe them, pause, resume and
stop them from any thread.  Each view captured is an event
(:class:`ViewResult`, :class:`TableViewResult`, :class:`ProcamViewResult`:
:class:`~scanner.pipeline.job.Progress` events with what the view gave).

Someone must move the board between views.  The simulator does it itself
(``rig.board_placer``); on hardware the job emits :class:`PlaceBoard` and
waits, in short polls so that pause and stop still work, until a front end
calls :meth:`PlaceBoard.placed`: the command line after the user pressed
Enter, a web UI after a click.  ::

    board = calibration.BoardSpec.parse("chessboard:9x6:15mm")
    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        placer = rig.board_placer(board, views=8)      # the simulated person
        settings = calibration.CalibrationSettings(board, placer.origin_height_mm, views=8)
        job = calibration.CalibrationJob(rig, settings, placer=placer)
        job.subscribe(print)          # ViewResult, TableViewResult, Finished ... events
        outcome = job.run()
    outcome.calibration.save("calibration.json")

A job that is stopped ends with a :class:`~scanner.pipeline.job.Stopped` event
and the result None (lasers off, projector blank; frames already written to
an :class:`~calibration.routine.ImageStore` stay there).  The rig's notes
(``rig.notes()``) are for the front end to show before it starts a job.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from calibration.board import BoardSpec, Detection
from calibration.procam_routine import ProcamView, capture_procam, solve_procam
from calibration.projector import ProjectorCalibrationResult
from calibration.routine import (
    BoardPlacer,
    CalibrationOutcome,
    CalibrationSettings,
    ImageStore,
    Observations,
    TableView,
    capture,
    hold_view_text,
    solve,
    stand_on_table_text,
)
from scanner.devices.rig import Rig
from scanner.errors import CalibrationError, InputError
from scanner.io.calibration_file import Calibration
from scanner.pipeline.job import Event, Job, JobStopped, Progress, Started, Stopped
from scanner.processing.geometry import CameraModel
from scanner.processing.structured import GrayCodeSpec

__all__ = ["HAND_HELD", "TABLE", "CalibrationJob", "PlaceBoard", "ProcamViewResult",
           "ProjectorCalibrationJob", "ProjectorOutcome", "TableViewResult", "ViewResult"]

#: :attr:`PlaceBoard.what` for a view with the board held up to the camera.
HAND_HELD = "hand-held"
#: :attr:`PlaceBoard.what` for the board standing on the turntable.
TABLE = "table"

#: How often a job waiting for a placement looks for a pause or a stop, seconds.
POLL_S = 0.05
#: How long a job waits for a board placement by default, seconds (a person may be slow,
#: but a front end that never answers must not hold the scanner for ever).
PLACEMENT_TIMEOUT_S = 1800.0

R = TypeVar("R")
T = TypeVar("T")


@dataclass(frozen=True, eq=False)
class PlaceBoard(Event):
    """Put the board where the routine needs it, then call :meth:`placed` (from any thread).

    Attributes
    ----------
    what : str
        :data:`HAND_HELD`: hold the board up to the camera, still, for view
        ``index`` of ``total``; :data:`TABLE`: stand it on the turntable facing the
        camera (index 0 of 1).
    index, total : int
        The placement (0-based) and how many of this kind there are.
    hint : str
        Which part of the image still lacks corners; empty for none.
    text : str
        The whole instruction for a person, as the terminal words it.
    """

    what: str
    index: int
    total: int
    hint: str
    text: str
    _answer: threading.Event = field(default_factory=threading.Event, init=False,
                                     repr=False)

    def placed(self) -> None:
        """Say that the board is in place and still: the job captures the view."""
        self._answer.set()

    @property
    def answered(self) -> bool:
        """True once :meth:`placed` was called."""
        return self._answer.is_set()


class BoardFound:
    """What a view's board detection says, for every per-view result event."""

    detection: Detection

    @property
    def found(self) -> bool:
        """True when the board was found."""
        return self.detection.ok

    @property
    def reason(self) -> str:
        """Why the board was not found; empty when it was."""
        return self.detection.reason

    @property
    def corners(self) -> np.ndarray:
        """(K, 2) corner positions found, pixels."""
        return self.detection.image_points


@dataclass(frozen=True, kw_only=True)
class ViewResult(Progress, BoardFound):
    """A hand-held view is captured: a :class:`~scanner.pipeline.job.Progress` event
    (``done`` of ``total`` units of the whole job, phase ``"camera"``) with what it gave.

    Attributes
    ----------
    index : int
        The view, 0-based.
    detection : Detection
        The board corners found in it, or why none were.
    """

    index: int
    detection: Detection


@dataclass(frozen=True, kw_only=True)
class TableViewResult(Progress, BoardFound):
    """A table angle is captured: a :class:`~scanner.pipeline.job.Progress` event (phase
    ``"table"``) with the board corners and each laser's stripe.

    Attributes
    ----------
    index : int
        The angle's place in :attr:`CalibrationSettings.angles_deg`, 0-based.
    view : TableView
        What the angle gave.
    """

    index: int
    view: TableView

    @property
    def angle_deg(self) -> float:
        """Table angle, as the firmware reported it, degrees."""
        return self.view.angle_deg

    @property
    def detection(self) -> Detection:
        """The board corners found in the view, or why none were."""
        return self.view.detection

    @property
    def stripes(self) -> dict[str, np.ndarray]:
        """Per laser: (N, 2) stripe centres on an even background, pixels."""
        return self.view.stripes


@dataclass(frozen=True, kw_only=True)
class ProcamViewResult(Progress, BoardFound):
    """A pose of the board under the patterns is captured: a
    :class:`~scanner.pipeline.job.Progress` event (phase ``"projector"``) with what it gave.

    Attributes
    ----------
    index : int
        The pose, 0-based.
    view : ProcamView
        Corners in the all-white frame and their projector coordinates.
    """

    index: int
    view: ProcamView

    @property
    def detection(self) -> Detection:
        """The board corners found in the view, or why none were."""
        return self.view.detection

    @property
    def decoded_fraction(self) -> float:
        """Share of the camera's pixels the patterns decoded validly."""
        return self.view.decoded_fraction


@dataclass
class ProjectorOutcome:
    """A solved projector calibration with what it came from.

    Attributes
    ----------
    calibration : Calibration
        With the projector; ready to save.
    result : ProjectorCalibrationResult
        The projector fit.
    notes : list of str
        Lines worth telling the user.
    views : list of ProcamView
        Every pose captured.
    """

    calibration: Calibration
    result: ProjectorCalibrationResult
    notes: list[str]
    views: list[ProcamView]


class _JobPlacer:
    """The board placer a job hands to the capture: a checkpoint before every placement,
    then the rig's own placer (the simulator) or a :class:`PlaceBoard` event."""

    def __init__(self, job: _PlacingJob, inner: BoardPlacer | None,
                 origin_height_mm: float) -> None:
        self._job = job
        self._inner = inner
        self._origin_height_mm = origin_height_mm

    def hold_view(self, index: int, total: int, hint: str = "") -> None:
        self._job.checkpoint()
        if self._inner is not None:
            self._inner.hold_view(index, total, hint)
        else:
            self._job._await_placement(PlaceBoard(HAND_HELD, index, total, hint,
                                                  hold_view_text(index, total, hint)))

    def stand_on_table(self) -> None:
        self._job.checkpoint()
        if self._inner is not None:
            self._inner.stand_on_table()
        else:
            self._job._await_placement(PlaceBoard(TABLE, 0, 1, "",
                                                  stand_on_table_text(self._origin_height_mm)))


class _PlacingJob(Job[R]):
    """What the calibration jobs share: who places the board, per-view events, the ending."""

    def __init__(self, rig: Rig, placer: BoardPlacer | None, placement_timeout_s: float | None,
                 close_rig: bool) -> None:
        super().__init__()
        if placement_timeout_s is not None and not placement_timeout_s > 0:
            raise InputError(f"placement timeout {placement_timeout_s} s must be > 0")
        self.rig = rig
        self.placement_timeout_s = placement_timeout_s
        self._placer = placer
        self._close_rig = close_rig

    def _board_placer(self, origin_height_mm: float, board: BoardSpec, views: int,
                      for_projector: bool) -> _JobPlacer:
        inner = self._placer
        if inner is None:
            inner = self.rig.board_placer(board, views=views, for_projector=for_projector)
        return _JobPlacer(self, inner, origin_height_mm)

    def _await_placement(self, event: PlaceBoard) -> None:
        """Emit ``event`` and wait until a front end answers it (pause and stop still work).

        Raises
        ------
        CalibrationError
            When nobody listens, or nobody answers within :attr:`placement_timeout_s`.
        JobStopped
            When the job is stopped while it waits.
        """
        where = (f"view {event.index + 1}/{event.total}" if event.what == HAND_HELD
                 else "the turntable")
        if not self._listeners:
            # Nobody could ever answer: say so now rather than wait.
            raise CalibrationError(f"{self.name}: the board must be placed for {where} but "
                                   "nothing listens for PlaceBoard events (and the rig has no "
                                   "board placer)")
        self.emit(event)
        waited = 0.0
        while not event.answered:
            self.checkpoint()  # a pause waits in here, not counted as waiting for the board
            t = time.monotonic()
            if event._answer.wait(POLL_S):
                break
            waited += time.monotonic() - t
            if self.placement_timeout_s is not None and waited >= self.placement_timeout_s:
                raise CalibrationError(f"{self.name}: nobody placed the board for {where} "
                                       f"within {self.placement_timeout_s:g} s")
        self.checkpoint()  # a stop asked for while the board was being placed

    def _capture_stopped(self, work: Callable[[], T]) -> T | None:
        """Run ``work``; a stop ends it with a :class:`Stopped` event and None."""
        try:
            return work()
        except JobStopped as stop:
            self.emit(Stopped(stop.reason, by_user=True))
            return None

    def _finish(self) -> None:
        if self._close_rig:
            self.rig.close()
        else:
            self.rig.safe_state()


class CalibrationJob(_PlacingJob[CalibrationOutcome | None]):
    """The laser turntable calibration as a job: camera intrinsics from hand-held views
    (unless a camera is given), then the turntable axis and the laser planes.

    Parameters
    ----------
    rig : Rig
        An open rig with a board (turntable and lasers).
    settings : CalibrationSettings
        Board, origin height, lasers, views, table angles and limits.
    camera : CameraModel or None
        Known intrinsics: no hand-held views; None to calibrate the camera too.
    store : ImageStore or None
        Also write every frame there (to re-run offline).
    placer : BoardPlacer or None
        Who places the board; None: the rig's own (the simulator's), and on
        hardware, where it has none, :class:`PlaceBoard` events.
    placement_timeout_s : float or None
        Longest wait for one answered :class:`PlaceBoard`, seconds (time paused
        not counted); None to wait as long as it takes.
    close_rig : bool
        Close the rig when the job ends.

    Notes
    -----
    Events, in order: :class:`~scanner.pipeline.job.Started` (``total`` = hand-held
    views + table angles); per hand-held view a :class:`PlaceBoard` (hardware) and
    a :class:`ViewResult`; a :class:`PlaceBoard` for the table (hardware); per table
    angle a :class:`TableViewResult`; then :class:`~scanner.pipeline.job.Finished`
    with the :class:`~calibration.routine.CalibrationOutcome` (or
    :class:`~scanner.pipeline.job.Failed` with the
    :class:`~scanner.errors.CalibrationError` that says which step failed).
    """

    name = "calibration"

    def __init__(self, rig: Rig, settings: CalibrationSettings, *,
                 camera: CameraModel | None = None, store: ImageStore | None = None,
                 placer: BoardPlacer | None = None,
                 placement_timeout_s: float | None = PLACEMENT_TIMEOUT_S,
                 close_rig: bool = False) -> None:
        super().__init__(rig, placer, placement_timeout_s, close_rig)
        if not rig.has_board:
            raise InputError("the laser calibration needs a rig with a turntable board")
        if camera is not None and tuple(camera.size) != tuple(rig.camera.size):
            # Before the capture, not after it as solve() would.
            raise CalibrationError(
                f"camera calibration is for {camera.width}x{camera.height} but the frames "
                f"are {rig.camera.size[0]}x{rig.camera.size[1]}")
        self.settings = settings
        self.camera = camera
        self.store = store
        #: What was captured, once the capture is complete (None before, or when stopped).
        self.observations: Observations | None = None

    @property
    def total(self) -> int:
        """Units of work: hand-held views (none with a known camera) plus table angles."""
        return (0 if self.camera is not None else self.settings.views) \
            + len(self.settings.angles_deg)

    def execute(self) -> CalibrationOutcome | None:
        """Capture (see :func:`~calibration.routine.capture`), then solve
        (:func:`~calibration.routine.solve`)."""
        settings = self.settings
        total = self.total
        views = total - len(settings.angles_deg)
        try:
            self.emit(Started(total))
            placer = self._board_placer(settings.origin_height_mm, settings.board,
                                        settings.views, for_projector=False)

            def view_done(k: int, detection: Detection) -> None:
                elapsed, eta = self.timing(k + 1, total)
                self.emit(ViewResult(k + 1, total, elapsed, eta, "camera", index=k,
                                     detection=detection))

            def table_done(k: int, view: TableView) -> None:
                elapsed, eta = self.timing(views + k + 1, total)
                self.emit(TableViewResult(views + k + 1, total, elapsed, eta, "table",
                                          index=k, view=view))
                self.checkpoint()  # between angles: lasers off, the board standing

            obs = self._capture_stopped(lambda: capture(
                self.rig.controller, self.rig.camera, placer, settings,
                intrinsics=self.camera is None, store=self.store, view_done=view_done,
                table_done=table_done))
            if obs is None:
                return None
            self.observations = obs
            return solve(obs, settings, camera=self.camera)
        finally:
            self._finish()


class ProjectorCalibrationJob(_PlacingJob[ProjectorOutcome | None]):
    """The projector calibration as a job: the Gray-code patterns on the board in several
    poses, then the projector's intrinsics and pose (and the camera's, without ``base``).

    Parameters
    ----------
    rig : Rig
        An open rig with a projector (a board is not needed).
    board : BoardSpec
        The printed board.
    views : int
        Poses of the board.
    spec : GrayCodeSpec or None
        The patterns; None: Gray code of the projector's size.
    base : Calibration or None
        A calibration of the same rig whose camera and turntable (and lasers) are
        kept; None to calibrate the camera from the all-white frames.
    store : Path or None
        Also write each pose's frames to ``store/capture_K/`` (to re-run offline).
    timeout_s : float
        Deadline for each frame, seconds.
    placer, placement_timeout_s, close_rig
        As for :class:`CalibrationJob`.

    Notes
    -----
    Events, in order: :class:`~scanner.pipeline.job.Started` (``total`` = poses);
    per pose a :class:`PlaceBoard` (hardware) and a :class:`ProcamViewResult`; then
    :class:`~scanner.pipeline.job.Finished` with a :class:`ProjectorOutcome`.
    """

    name = "projector calibration"

    def __init__(self, rig: Rig, board: BoardSpec, *, views: int = 8,
                 spec: GrayCodeSpec | None = None, base: Calibration | None = None,
                 store: Path | None = None, timeout_s: float = 5.0,
                 placer: BoardPlacer | None = None,
                 placement_timeout_s: float | None = PLACEMENT_TIMEOUT_S,
                 close_rig: bool = False) -> None:
        super().__init__(rig, placer, placement_timeout_s, close_rig)
        projector = rig.projector
        if projector is None:
            raise InputError("the projector calibration needs a rig with a projector")
        if views < 1:
            raise InputError(f"projector calibration: {views} poses (need at least 1)")
        self.board = board
        self.views = views
        self.spec = spec if spec is not None else GrayCodeSpec(*projector.size)
        self.base = base
        self.store = store
        self.timeout_s = timeout_s

    def execute(self) -> ProjectorOutcome | None:
        """Capture (see :func:`~calibration.procam_routine.capture_procam`), then solve
        (:func:`~calibration.procam_routine.solve_procam`)."""
        total = self.views
        rig = self.rig
        projector = rig.projector
        assert projector is not None  # checked when the job was made
        try:
            self.emit(Started(total))
            placer = self._board_placer(0.0, self.board, total, for_projector=True)

            def view_done(k: int, view: ProcamView) -> None:
                elapsed, eta = self.timing(k + 1, total)
                self.emit(ProcamViewResult(k + 1, total, elapsed, eta, "projector", index=k,
                                           view=view))

            views = self._capture_stopped(lambda: capture_procam(
                rig.camera, projector, placer, self.spec, self.board, total, store=self.store,
                timeout_s=self.timeout_s, view_done=view_done))
            if views is None:
                return None
            cal, result, notes = solve_procam(views, self.board,
                                              (self.spec.width, self.spec.height),
                                              tuple(rig.camera.size), base=self.base)
            return ProjectorOutcome(cal, result, notes, views)
        finally:
            self._finish()
