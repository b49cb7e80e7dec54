"""triscan: drive a triangulation 3D scanner (laser turntable or projector-camera) from Python.

This is the public API: the command line (:mod:`scanner.cli`), the tests, the
benchmarks and the web UI all go through these names.  A complete simulated
scan, recorded in a session and meshed::

    import scanner

    options = scanner.SimulatorOptions(width=640, height=480, noise=False)
    with scanner.open_rig(options) as rig:
        calibration = rig.exact_calibration()  # real rig: scanner.load_calibration(FILE)
        job = scanner.ScanJob(rig, calibration, scanner.ScanSettings(steps=60),
                              session="vase.session")
        job.subscribe(print)                    # StepDone, Stopped, Finished, ... events
        result = job.run()                      # or job.start() ... job.wait()
    files = scanner.finish_scan(result, calibration, scanner.Outputs("vase.ply"),
                                session_dir=job.session_dir)
    mesh, _ = scanner.mesh_cloud(files.points, scanner.MeshOptions(depth=8), say=print)
    scanner.write_mesh(mesh, "vase.stl")

(README.md, "Scripting triscan from Python", has the same with a listener and a
reconstruction; ``tests/test_api.py`` runs both.)

Where things are
----------------
Rigs
    :func:`open_rig` with :class:`SimulatorOptions` or :class:`HardwareOptions` gives a
    :class:`Rig` (board, camera, projector; a context manager that always leaves the
    lasers off and the projector blank).  Device contracts: :mod:`scanner.devices`.
Scans
    :class:`ScanJob` (laser :class:`ScanSettings` or :class:`StructuredSettings`), an
    observable :class:`Job`: :meth:`Job.subscribe`, :meth:`Job.pause`,
    :meth:`Job.resume`, :meth:`Job.stop` from any thread; events :class:`StepDone`,
    :class:`Progress`, :class:`Warned`, :class:`Stopped`, :class:`Finished`.
Sessions
    ``ScanJob(..., session=DIR)`` records every step as it completes;
    :func:`resume_session` continues one, :func:`reconstruct` re-processes one with
    other settings or calibration (:func:`reconstruct_files` also writes its files, as
    ``triscan reconstruct``), :func:`read_session` reads one; :class:`BatchJob` and
    :func:`batch_reconstruct` do many on a Dask cluster (``triscan batch``).
Files and models
    :func:`finish_scan` (cloud, preview, session report, merge, mesh),
    :func:`mesh_cloud`, :func:`register_and_join`, :func:`read_ply`/:func:`write_ply`,
    :func:`read_mesh`/:func:`write_mesh`, :func:`render_preview`,
    :func:`write_session_report`.
Devices
    The contracts every backend implements: :class:`Camera`, :class:`Projector`,
    :class:`Board` (what scans need of the turntable board; :class:`Controller` is
    the serial implementation every board and the simulator's firmware talk to).
Calibration
    :func:`load_calibration`, :func:`save_calibration` and :class:`Calibration` (the
    versioned file); the
    calibration routines, as jobs, are the :mod:`calibration` package.
Errors
    :class:`TriscanError` and its typed subclasses (:mod:`scanner.errors`).

Names are imported on first use, so ``import scanner`` stays fast (no OpenCV or
Open3D until they are needed).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from scanner.errors import (
    BadCalibrationFile,
    BadFile,
    CalibrationError,
    CameraBusy,
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraGone,
    CameraNotFound,
    CameraPermission,
    DeviceError,
    DeviceTimeout,
    DiskFull,
    FirmwareError,
    InputError,
    NotACaptureDevice,
    NoTriscanFirmware,
    PortBusy,
    PortError,
    PortGone,
    PortNotFound,
    PortPermission,
    ProjectorError,
    ProjectorGone,
    ProtocolError,
    StorageError,
    TriscanError,
    WrongBaud,
)

if TYPE_CHECKING:
    from scanner.devices.board import Board
    from scanner.devices.camera import Camera, Frame
    from scanner.devices.controller import Controller
    from scanner.devices.open import open_rig
    from scanner.devices.projector import Projector
    from scanner.devices.rig import (
        BoardPlacer,
        HardwareOptions,
        Rig,
        RigOptions,
        SimulatorOptions,
    )
    from scanner.io.calibration_file import (
        Calibration,
        LaserCalibration,
        ProjectorCalibration,
    )
    from scanner.io.mesh_files import read_mesh, write_mesh
    from scanner.io.ply import read_ply, write_ply
    from scanner.io.session import Session, SessionWriter, read_session
    from scanner.models.cloud import PointCloud, estimate_normals
    from scanner.models.mesh import Mesh
    from scanner.pipeline.batch import BatchJob, BatchOptions, BatchResult, batch_reconstruct
    from scanner.pipeline.job import (
        Event,
        Failed,
        Finished,
        Job,
        JobStopped,
        Paused,
        Progress,
        Resumed,
        Started,
        Stopped,
        Warned,
    )
    from scanner.pipeline.laser_scan import ScanResult, ScanSettings
    from scanner.pipeline.models import (
        MeshOptions,
        ModelSettings,
        ModelSteps,
        mesh_cloud,
        register_and_join,
    )
    from scanner.pipeline.plan import Outputs, ScanPlan
    from scanner.pipeline.reprocess import ReconstructOptions, reconstruct
    from scanner.pipeline.scan_job import (
        ScanFiles,
        ScanJob,
        StepDone,
        finish_scan,
        reconstruct_files,
        resume_session,
    )
    from scanner.pipeline.structured_scan import StructuredSettings
    from scanner.processing.laser import LineParams
    from scanner.report.preview import render_mesh_preview, render_preview
    from scanner.report.session_report import write_session_report

__version__ = "0.2.0"

#: Public name -> the module that defines it (imported on first use).
_LAZY = {
    **dict.fromkeys(("BoardPlacer", "HardwareOptions", "Rig", "RigOptions", "SimulatorOptions"),
                    "scanner.devices.rig"),
    "Board": "scanner.devices.board",
    **dict.fromkeys(("Camera", "Frame"), "scanner.devices.camera"),
    "Controller": "scanner.devices.controller",
    "Projector": "scanner.devices.projector",
    "open_rig": "scanner.devices.open",
    **dict.fromkeys(("Calibration", "LaserCalibration", "ProjectorCalibration"),
                    "scanner.io.calibration_file"),
    **dict.fromkeys(("read_mesh", "write_mesh"), "scanner.io.mesh_files"),
    **dict.fromkeys(("read_ply", "write_ply"), "scanner.io.ply"),
    **dict.fromkeys(("Session", "SessionWriter", "read_session"), "scanner.io.session"),
    **dict.fromkeys(("PointCloud", "estimate_normals"), "scanner.models.cloud"),
    "Mesh": "scanner.models.mesh",
    **dict.fromkeys(("Event", "Failed", "Finished", "Job", "JobStopped", "Paused", "Progress",
                     "Resumed", "Started", "Stopped", "Warned"), "scanner.pipeline.job"),
    **dict.fromkeys(("ScanResult", "ScanSettings"), "scanner.pipeline.laser_scan"),
    **dict.fromkeys(("MeshOptions", "ModelSettings", "ModelSteps", "mesh_cloud",
                     "register_and_join"), "scanner.pipeline.models"),
    **dict.fromkeys(("Outputs", "ScanPlan"), "scanner.pipeline.plan"),
    **dict.fromkeys(("BatchJob", "BatchOptions", "BatchResult", "batch_reconstruct"),
                    "scanner.pipeline.batch"),
    **dict.fromkeys(("ReconstructOptions", "reconstruct"), "scanner.pipeline.reprocess"),
    **dict.fromkeys(("ScanFiles", "ScanJob", "StepDone", "finish_scan", "reconstruct_files",
                     "resume_session"), "scanner.pipeline.scan_job"),
    "StructuredSettings": "scanner.pipeline.structured_scan",
    "LineParams": "scanner.processing.laser",
    **dict.fromkeys(("render_mesh_preview", "render_preview"), "scanner.report.preview"),
    "write_session_report": "scanner.report.session_report",
}

__all__ = ["BadCalibrationFile", "BadFile", "BatchJob", "BatchOptions", "BatchResult", "Board",
           "BoardPlacer", "Calibration", "CalibrationError", "Camera", "CameraBusy",
           "CameraControlMissing", "CameraError", "CameraFormatUnavailable", "CameraFrameTimeout",
           "CameraGone", "CameraNotFound", "CameraPermission", "Controller", "DeviceError",
           "DeviceTimeout", "DiskFull", "Event", "Failed", "Finished", "FirmwareError", "Frame",
           "HardwareOptions", "InputError", "Job", "JobStopped", "LaserCalibration", "LineParams",
           "Mesh", "MeshOptions", "ModelSettings", "ModelSteps", "NoTriscanFirmware",
           "NotACaptureDevice", "Outputs", "Paused", "PointCloud", "PortBusy", "PortError",
           "PortGone", "PortNotFound", "PortPermission", "Progress", "Projector",
           "ProjectorCalibration", "ProjectorError", "ProjectorGone", "ProtocolError",
           "ReconstructOptions", "Resumed", "Rig", "RigOptions", "ScanFiles", "ScanJob", "ScanPlan",
           "ScanResult", "ScanSettings", "Session", "SessionWriter", "SimulatorOptions", "Started",
           "StepDone", "Stopped", "StorageError", "StructuredSettings", "TriscanError", "Warned",
           "WrongBaud", "batch_reconstruct", "estimate_normals", "finish_scan", "load_calibration",
           "mesh_cloud", "open_rig", "read_mesh", "read_ply", "read_session", "reconstruct",
           "reconstruct_files", "register_and_join", "render_mesh_preview", "render_preview",
           "resume_session", "save_calibration", "write_mesh", "write_ply", "write_session_report"]


def load_calibration(path: Any) -> Calibration:
    """Read a calibration file (``triscan calibrate`` writes it).

    Parameters
    ----------
    path : str or Path

    Raises
    ------
    CalibrationError
        Naming the file and the first missing or wrong field.
    """
    from scanner.io.calibration_file import Calibration

    return Calibration.load(path)


def save_calibration(calibration: Calibration, path: Any) -> None:
    """Write a calibration file (atomically: a crash never leaves half a file).

    Parameters
    ----------
    calibration : Calibration
    path : str or Path

    Raises
    ------
    CalibrationError
        Naming the file when it cannot be written.
    """
    calibration.save(path)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'scanner' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # next time without the lookup
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
