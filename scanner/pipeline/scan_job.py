"""A scan as a job: started, observed, paused, resumed and stopped; resumed from a session;
and the files it leaves (cloud, preview, report, merged cloud, mesh).

::

    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        job = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=60),
                              session="vase.session")
        job.subscribe(print)          # StepDone, Stopped, Finished ... events
        result = job.run()            # or job.start(); ...; job.wait()

Every way out of a scan (done, stop, Ctrl-C, a device error, a full disk)
leaves the lasers off and the projector blank and returns the points so far.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.devices.open import open_rig
from scanner.devices.rig import HardwareOptions, Rig, SimulatorOptions
from scanner.errors import CalibrationError, InputError, StorageError
from scanner.io.calibration_file import Calibration
from scanner.io.session import SessionWriter, read_session
from scanner.models.cloud import PointCloud
from scanner.pipeline.job import Job, Progress, Started, Stopped
from scanner.pipeline.laser_scan import FrameHook, ScanResult, ScanSettings, run_scan
from scanner.pipeline.models import ModelSettings, ModelSteps
from scanner.pipeline.plan import Outputs, ScanPlan
from scanner.pipeline.reprocess import ReconstructOptions, reconstruct_session, session_cloud
from scanner.pipeline.structured_scan import StructuredSettings, run_structured_scan

if TYPE_CHECKING:
    from scanner.models.mesh import Mesh

log = logging.getLogger(__name__)

__all__ = ["ScanFiles", "ScanJob", "StepDone", "finish_scan", "reconstruct_files", "resume_session"]


@dataclass(frozen=True, kw_only=True)
class StepDone(Progress):
    """One scan step is captured (and on disk, with a session): a :class:`Progress` event
    (``done`` counts the steps of a resumed session recorded before, too) with the step.

    Attributes
    ----------
    step : int
        The table step (0-based).
    cloud : PointCloud
        That step's object-frame points, mm.
    """

    step: int
    cloud: PointCloud


class ScanJob(Job[ScanResult]):
    """A laser or structured-light scan of a full turn, as an observable job.

    Parameters
    ----------
    rig : Rig
        An open rig (:func:`~scanner.devices.open.open_rig`).
    calibration : Calibration
        Camera, turntable and lasers (and projector for a structured scan).
    settings : ScanSettings or StructuredSettings
        The scan; its type picks laser or structured light.
    session : str, Path, SessionWriter or None
        Record every step in this session directory as it completes (it must
        be new or empty), or append to an open session; None: no session.
    keep_frames : bool
        With a new session: keep the raw frames too (re-extraction later).
    models, outputs : ModelSettings, Outputs or None
        Recorded in the session, so that :func:`resume_session` can finish
        what the scan was for; the job itself writes no files but the session.
    close_rig : bool
        Close the rig when the job ends (a rig the job's maker opened for it).
    frame_hook : callable or None
        Laser scans: called with each step's frames before they are dropped
        (see :func:`~scanner.pipeline.laser_scan.run_scan`; benchmarks, raw captures).

    Raises
    ------
    CalibrationError
        When the calibration does not fit the camera or lacks the projector.
    InputError
        For a session folder that is not new or empty.
    """

    name = "scan"

    def __init__(self, rig: Rig, calibration: Calibration,
                 settings: ScanSettings | StructuredSettings, *,
                 session: str | Path | SessionWriter | None = None, keep_frames: bool = False,
                 models: ModelSettings | None = None, outputs: Outputs | None = None,
                 close_rig: bool = False, frame_hook: FrameHook | None = None) -> None:
        super().__init__()
        self.rig = rig
        self.calibration = calibration
        self.plan = ScanPlan(settings, rig.options, models or ModelSettings(), outputs)
        self._close_rig = close_rig
        self._frame_hook = frame_hook
        if frame_hook is not None and isinstance(settings, StructuredSettings):
            raise InputError("frame_hook is for laser scans")
        if isinstance(settings, StructuredSettings):
            if rig.projector is None:
                raise InputError("a structured-light scan needs a rig with a projector")
            if calibration.projector is None:
                raise CalibrationError("the calibration has no projector: run `triscan "
                                       "calibrate projector` first")
        if tuple(rig.camera.size) != calibration.camera.size:
            raise CalibrationError(
                f"calibration is for a {calibration.camera.width}x{calibration.camera.height} "
                f"image but camera {rig.camera.name} delivers "
                f"{rig.camera.size[0]}x{rig.camera.size[1]}")
        if isinstance(session, str | Path):
            info = self.plan.to_session_info()
            profile = rig.profile_file
            profile_json = profile.read_text() if profile is not None and profile.is_file() \
                else None
            session = SessionWriter(session, info, calibration_json=calibration.to_json(),
                                    profile_json=profile_json, keep_frames=keep_frames)
        elif keep_frames and session is None:
            raise InputError("keep_frames keeps the frames in a session: give a session")
        self.session = session
        self._first = 0 if session is None else len(session.done)

    @property
    def session_dir(self) -> Path | None:
        """The session directory, or None."""
        return None if self.session is None else self.session.folder

    @property
    def steps_before(self) -> int:
        """Steps already on disk when the job began (a resumed session)."""
        return self._first

    # StepControl: what the scan loops call.
    def step_done(self, step: int, cloud: PointCloud, done: int, total: int) -> None:
        """Emit :class:`StepDone` (called by the scan loop)."""
        elapsed, eta = self.timing(done, total, first=self._first)
        self.emit(StepDone(done, total, elapsed, eta, "scan", step=step, cloud=cloud))

    def execute(self) -> ScanResult:
        """Run the scan (see :func:`~scanner.pipeline.laser_scan.run_scan`)."""
        settings = self.plan.settings
        try:
            self.emit(Started(settings.steps, self._first))
            rig = self.rig
            for note in rig.notes():
                self.warn(note)
            if isinstance(settings, StructuredSettings):
                result = run_structured_scan(rig.controller, rig.camera, rig.projector,
                                             self.calibration, settings, sink=self.session,
                                             control=self)
            else:
                result = run_scan(rig.controller, rig.camera, self.calibration, settings,
                                  sink=self.session, control=self,
                                  frame_hook=self._frame_hook)
            if self._first and self.session is not None:
                # Resumed: the cloud of the whole scan is every recorded step's.
                whole = session_cloud(read_session(self.session.folder), self.calibration,
                                      settings)
                result = replace(result, cloud=whole)
            if result.stopped_by:
                self.emit(Stopped(result.stopped_by, result.by_user, result.error))
            return result
        finally:
            try:
                if self.session is not None:
                    self.session.close()
            finally:
                if self._close_rig:
                    self.rig.close()
                else:
                    self.rig.safe_state()


def resume_session(session_dir: str | Path, *, rig: Rig | None = None,
                   outputs: Outputs | None = None) -> ScanJob:
    """A job that scans the steps a session lacks (``triscan resume``).

    Parameters
    ----------
    session_dir : str or Path
        The session; a damaged tail (a step cut short) is cut off first.
    rig : Rig or None
        The rig to scan with; None opens the one the session recorded (the
        simulator's board faults are dropped: the cable is back).  The job then
        closes it when done.
    outputs : Outputs or None
        Other files than the session recorded.

    Returns
    -------
    ScanJob
        With ``plan`` the session's plan; its result's cloud is the whole scan's.

    Raises
    ------
    InputError
        For a folder that is not a readable session.
    """
    writer = SessionWriter(session_dir, resume=True)
    try:
        plan = ScanPlan.from_session(writer.session)
        if outputs is not None:
            plan = replace(plan, outputs=outputs)
        calibration = Calibration.load(writer.session.calibration_path)
        own = rig is None
        if rig is None:
            options = plan.rig
            if isinstance(options, SimulatorOptions):
                options = options.without_board_faults()
            elif isinstance(options, HardwareOptions):
                kept = Path(session_dir) / "devices.json"
                if kept.is_file():
                    options = replace(options, profile=kept)
            rig = open_rig(options)
        try:
            job = ScanJob(rig, calibration, plan.settings, session=writer, models=plan.models,
                          outputs=plan.outputs, close_rig=own)
        except BaseException:
            if own:
                rig.close()
            raise
        job.plan = plan
        return job
    except BaseException:
        writer.close()
        raise


@dataclass
class ScanFiles:
    """What :func:`finish_scan` wrote.

    Attributes
    ----------
    cloud : Path
        The point cloud (``NAME.partial.ply`` for an incomplete scan).
    preview : Path
    report : Path or None
        The session's HTML report.
    points : PointCloud
        The cloud written, with normals.
    mesh : Mesh or None
    merged : PointCloud or None
        The cloud joined with the other poses.
    problems : list of str
        Files that could not be written because the disk that stopped the scan
        is full (the session keeps the steps).
    """

    cloud: Path
    preview: Path
    report: Path | None
    points: PointCloud
    mesh: Mesh | None = None
    merged: PointCloud | None = None
    problems: list[str] = field(default_factory=list)


def finish_scan(result: ScanResult | PointCloud, calibration: Calibration, outputs: Outputs, *,
                models: ModelSteps | None = None, session_dir: Path | None = None,
                say: Callable[[str], None] = lambda line: None,
                title: str | None = None,
                written: Callable[[ScanFiles], None] | None = None,
                report_path: Path | None = None) -> ScanFiles:
    """Write a scan's cloud (partial if it stopped), preview and session report, then the
    merged cloud and mesh asked for (only of a complete scan).

    Parameters
    ----------
    result : ScanResult or PointCloud
        From :meth:`ScanJob.run`; or a complete cloud, e.g. from :func:`reconstruct`
        (``triscan reconstruct`` writes its files with this function too).
    calibration : Calibration
        The scan's (for the report's figures).
    outputs : Outputs
        Where the cloud and preview go.
    models : ModelSteps or None
        Merge and mesh (made and checked before the scan).
    session_dir : Path or None
        The scan's session: its HTML report is written there.
    say : callable
        Takes each line worth telling the user.
    title : str or None
        The report's title.
    written : callable or None
        Called with the files once the cloud, preview and report are written,
        before the models are made (a front end says so first).
    report_path : Path or None
        Where the session's HTML report goes (default ``session_dir/report.html``).
    """
    from scanner.io.ply import write_ply
    from scanner.models.cloud import estimate_normals
    from scanner.report.preview import render_preview
    from scanner.report.session_report import write_session_report

    if isinstance(result, PointCloud):
        result = ScanResult(result, 1, 1)  # a whole cloud, as a complete scan's
    cloud = estimate_normals(result.cloud)
    target = outputs.cloud if result.complete else outputs.cloud.with_suffix(".partial.ply")
    preview = outputs.preview_path
    files = ScanFiles(target, preview, None, cloud)
    disk_failed = isinstance(result.error, StorageError)
    page = report_path or (None if session_dir is None else session_dir / "report.html")

    def attempt(what: str, write: Callable[[], object]) -> None:
        # The disk that stopped the scan may have no room for these either: then the
        # session's steps are what is kept, and the failure is the scan's stop line.
        try:
            write()
        except StorageError as exc:
            if not disk_failed:
                raise
            files.problems.append(f"{what} not written: {exc}")
            say(f"note: {what} not written: {exc}")

    attempt("point cloud", lambda: write_ply(cloud, target))
    attempt("preview", lambda: render_preview(cloud, preview))

    def report(mesh: Mesh | None = None, shown: PointCloud | None = None) -> None:
        if session_dir is None:
            return

        def write() -> None:
            files.report = write_session_report(
                session_dir, page, cloud, calibration, preview,
                title=title or f"triscan scan {session_dir}", mesh=mesh, shown=shown)

        attempt("session report", write)

    report()  # now, so that a failed merge or mesh still leaves the cloud's report
    if written is not None:
        written(files)
    if result.complete and models is not None:
        mesh, model_cloud = models.run(cloud, outputs.cloud, say)
        files.mesh = mesh
        if model_cloud is not cloud:
            files.merged = model_cloud
        if mesh is not None or model_cloud is not cloud:
            report(mesh, model_cloud)
    elif models is not None and (models.merge_paths or models.mesh_path):
        say("note: no merge or mesh of an incomplete scan (" + (
            f"`triscan resume {session_dir}` finishes the scan and then makes them)"
            if session_dir is not None else "scan again, with --session to be able to resume)"))
    return files


def reconstruct_files(session_dir: str | Path, outputs: Outputs, *,
                      options: ReconstructOptions | None = None,
                      calibration: Calibration | str | Path | None = None,
                      models: ModelSteps | None = None, report_path: Path | None = None,
                      say: Callable[[str], None] = lambda line: None,
                      progress: Callable[[int, int], None] | None = None,
                      written: Callable[[ScanFiles], None] | None = None) -> ScanFiles:
    """What ``triscan reconstruct`` does: a session's points again, written with their
    preview, report and the models asked for.

    Parameters
    ----------
    session_dir : str or Path
        The session directory.
    outputs : Outputs
        Where the cloud and preview go.
    options : ReconstructOptions or None
        The settings to change (None: none).
    calibration : Calibration, str, Path or None
        Another calibration; None: the one the scan used.
    models : ModelSteps or None
        The mesh (and merge) to make of the cloud.
    report_path : Path or None
        The HTML report (default: the cloud's path with ``.html``).
    say : callable
        Takes each line worth telling the user (notes on a damaged session).
    progress : callable or None
        ``progress(done, total)`` after each step.
    written : callable or None
        Called with the files once cloud, preview and report are written.

    Returns
    -------
    ScanFiles
        What was written; ``points`` the cloud (with normals), ``mesh`` the mesh.

    Raises
    ------
    InputError, BadFile, StorageError
        For a damaged session or calibration, an option that does not apply, a file
        that cannot be written.
    """
    session = read_session(session_dir)
    for problem in session.problems:
        say(f"note: {problem}")
    if calibration is None:
        calibration = Calibration.load(session.calibration_path)
    elif not isinstance(calibration, Calibration):
        calibration = Calibration.load(calibration)
    changes = (options or ReconstructOptions()).changes(session.mode, calibration)
    cloud = reconstruct_session(session, calibration, changes, progress)
    return finish_scan(cloud, calibration, outputs, models=models, session_dir=session.folder,
                       say=say, written=written, title=f"triscan reconstruct {session_dir}",
                       report_path=report_path or outputs.cloud.with_suffix(".html"))
