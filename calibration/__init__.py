"""triscan's calibration routines: camera, turntable axis, laser planes and projector.

This is the calibration package's public API; ``triscan calibrate``
(:mod:`calibration.cli`) and the web UI go through these names.  A complete
calibration of the simulator, as a job::

    import calibration
    import scanner

    board = calibration.BoardSpec.parse("chessboard:9x6:15mm")
    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        placer = rig.board_placer(board, views=8)       # the simulator places the board
        settings = calibration.CalibrationSettings(board, placer.origin_height_mm, views=8)
        job = calibration.CalibrationJob(rig, settings, placer=placer)
        job.subscribe(print)          # ViewResult, TableViewResult, Finished ... events
        outcome = job.run()           # or job.start() ... job.wait()
    outcome.calibration.save("calibration.json")
    calibration.write_report(outcome.report, "calibration.png")

On hardware leave ``placer`` out: the job emits a :class:`PlaceBoard` event
for every placement and waits until the front end calls its
:meth:`~PlaceBoard.placed`.

Where things are
----------------
Jobs
    :class:`CalibrationJob` (laser turntable) and :class:`ProjectorCalibrationJob`
    (projector), observable :class:`~scanner.pipeline.job.Job` objects; their events
    :class:`PlaceBoard`, :class:`ViewResult`, :class:`TableViewResult`,
    :class:`ProcamViewResult`; results :class:`CalibrationOutcome` and
    :class:`ProjectorOutcome` (:mod:`calibration.jobs`).
Settings and boards
    :class:`CalibrationSettings`, :func:`parse_lasers`, :func:`default_angles`;
    :class:`BoardSpec` (chessboard or ChArUco) and its :class:`Detection`;
    :func:`write_board` prints one.
The routines' steps
    :func:`capture`, :func:`solve`, :func:`solve_camera`, :class:`Observations`,
    :class:`TableView`, :class:`ImageStore` and :func:`observe_folder` (re-run on saved
    frames), :class:`PromptPlacer` (a person at the terminal)
    (:mod:`calibration.routine`); :func:`capture_procam`, :func:`observe_capture`,
    :func:`observe_folders`, :func:`solve_procam`, :class:`ProcamView`
    (:mod:`calibration.procam_routine`).
Reports
    :func:`write_report` and :class:`ReportData` (:mod:`calibration.report`).

Names are imported on first use, so ``import calibration`` stays fast (no
OpenCV until it is needed).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from calibration.board import BoardSpec, Detection
    from calibration.jobs import (
        CalibrationJob,
        PlaceBoard,
        ProcamViewResult,
        ProjectorCalibrationJob,
        ProjectorOutcome,
        TableViewResult,
        ViewResult,
    )
    from calibration.printout import write_board
    from calibration.procam_routine import (
        ProcamView,
        capture_procam,
        observe_capture,
        observe_folders,
        solve_procam,
    )
    from calibration.report import ReportData, write_report
    from calibration.routine import (
        CalibrationOutcome,
        CalibrationSettings,
        ImageStore,
        Observations,
        PromptPlacer,
        TableView,
        capture,
        default_angles,
        observe_folder,
        parse_lasers,
        solve,
        solve_camera,
    )

#: Public name -> the module that defines it (imported on first use).
_LAZY = {
    **dict.fromkeys(("BoardSpec", "Detection"), "calibration.board"),
    **dict.fromkeys(("CalibrationJob", "PlaceBoard", "ProcamViewResult",
                     "ProjectorCalibrationJob", "ProjectorOutcome", "TableViewResult",
                     "ViewResult"), "calibration.jobs"),
    "write_board": "calibration.printout",
    **dict.fromkeys(("ProcamView", "capture_procam", "observe_capture", "observe_folders",
                     "solve_procam"), "calibration.procam_routine"),
    **dict.fromkeys(("ReportData", "write_report"), "calibration.report"),
    **dict.fromkeys(("CalibrationOutcome", "CalibrationSettings", "ImageStore", "Observations",
                     "PromptPlacer", "TableView", "capture", "default_angles", "observe_folder",
                     "parse_lasers", "solve", "solve_camera"), "calibration.routine"),
}

__all__ = ["BoardSpec", "CalibrationJob", "CalibrationOutcome", "CalibrationSettings",
           "Detection", "ImageStore", "Observations", "PlaceBoard", "ProcamView",
           "ProcamViewResult", "ProjectorCalibrationJob", "ProjectorOutcome", "PromptPlacer",
           "ReportData", "TableView", "TableViewResult", "ViewResult", "capture",
           "capture_procam", "default_angles", "observe_capture", "observe_folder",
           "observe_folders", "parse_lasers", "solve", "solve_camera", "solve_procam",
           "write_board", "write_report"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # next time without the lookup
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
