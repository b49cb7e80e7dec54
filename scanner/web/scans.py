"""The scans the pages start: a new scan, a resume and a reconstruction, as jobs of the
:class:`~scanner.web.bench.Bench` (its scan half, kept apart to stay readable)."""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scanner.errors import InputError
from scanner.web.jobs import UiJob, points_chunk

if TYPE_CHECKING:
    from scanner.io.calibration_file import Calibration
    from scanner.pipeline.laser_scan import ScanResult
    from scanner.pipeline.scan_job import ScanFiles

__all__ = ["NAME_RE", "PAGE_POINTS", "ScanStarts"]

#: Points sent to the page over a whole scan (decimated per step): what a browser shows
#: smoothly and holds for a long session.
PAGE_POINTS = 200_000
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


class ScanStarts:
    """Scan, resume and reconstruct requests: a mixin of :class:`~scanner.web.bench.Bench`,
    whose rig, calibration, live view and job launcher (``_new_job``, ``_launch``) these
    methods use."""

    # -- scans ------------------------------------------------------------------------

    def _session_name(self, name: Any) -> str:
        if name in (None, ""):
            name = datetime.now().strftime("scan-%Y%m%d-%H%M%S")
            base, k = name, 1
            while (self.sessions_dir / name).exists():
                k += 1
                name = f"{base}-{k}"
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise InputError(f"session: {name!r} is not a session name (letters, digits, "
                             "'.', '_', '-'; at most 80)")
        if (self.sessions_dir / name).exists():
            raise InputError(f"session: {name} exists already in {self.sessions_dir}")
        return name

    def start_scan(self, body: dict[str, Any]) -> dict[str, Any]:
        """``POST /api/scan``: a scan of the rig, recorded as a session."""
        from scanner.pipeline.laser_scan import ScanSettings, laser_names
        from scanner.pipeline.models import MeshOptions, ModelSettings, ModelSteps
        from scanner.pipeline.plan import Outputs
        from scanner.pipeline.scan_job import ScanJob
        from scanner.pipeline.structured_scan import StructuredSettings

        known = {"mode", "steps", "lasers", "session", "keep_frames", "mesh"}
        unknown = set(body) - known
        if unknown:
            raise InputError(f"scan: unknown field {sorted(unknown)[0]!r}")
        self._idle("scan")
        cal = self.calibration
        if cal is None:
            raise InputError("no calibration: calibrate first (Calibrate tab)")
        mode = body.get("mode", "laser")
        if mode not in ("laser", "structured"):
            raise InputError(f"mode: laser or structured, got {mode!r}")
        steps = body.get("steps")
        if steps is None:
            steps = 200 if mode == "laser" else 12
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 10000:
            raise InputError(f"steps: a whole number 1 to 10000, got {steps!r}")
        keep = body.get("keep_frames", False)
        if not isinstance(keep, bool):
            raise InputError("keep_frames: true or false")
        name = self._session_name(body.get("session"))
        folder = self.sessions_dir / name
        mesh = body.get("mesh")
        models = ModelSettings()
        outputs = Outputs(folder / "scan.ply")
        if mesh:
            if not isinstance(mesh, dict):
                raise InputError("mesh: null or {method, format}")
            fmt = mesh.get("format", "stl")
            if fmt not in ("stl", "obj", "ply"):
                raise InputError(f"mesh.format: stl, obj or ply, got {fmt!r}")
            method = mesh.get("method", "poisson")
            if method not in ("poisson", "ball"):
                raise InputError(f"mesh.method: poisson or ball, got {method!r}")
            depth = mesh.get("depth", 9)
            if isinstance(depth, bool) or not isinstance(depth, int) or not 4 <= depth <= 12:
                raise InputError(f"mesh.depth: 4 to 12, got {depth!r}")
            models = ModelSettings(mesh=folder / f"scan.mesh.{fmt}",
                                   mesh_options=MeshOptions(method=method, depth=depth))
        if mode == "structured":
            if self.rig.projector is None:
                raise InputError("mode: structured needs a projector (this rig has none)")
            settings: Any = StructuredSettings(steps=steps)
        else:
            lasers = body.get("lasers") or [s.name for s in self.lasers]
            if not isinstance(lasers, list) or not all(isinstance(x, str) for x in lasers):
                raise InputError("lasers: a list of laser names")
            laser_ctl, texture = self.rig.camera_controls()
            settings = ScanSettings(
                steps=steps, lasers=laser_names(",".join(lasers),
                                                [las.name for las in cal.lasers]),
                line=self.live.settings.line,
                laser_controls={**laser_ctl, **self.user_controls}, texture_controls=texture)
        with self.device_lock:
            hook = (lambda step, angle, off, ons: self.live.job_frame(ons[0][1].image)) \
                if mode == "laser" else None
            job = ScanJob(self.rig, cal, settings, session=folder, keep_frames=keep,
                          models=models, outputs=outputs, frame_hook=hook)
        model_steps = ModelSteps(models, outputs.cloud)
        ui = self._new_job("scan", job, name)
        ui.total = steps
        self._launch(ui, lambda: self._scan_work(ui, job, cal, outputs, model_steps, folder))
        return ui.to_dict()

    def _scan_work(self, ui: UiJob, job: Any, cal: Calibration, outputs: Any,
                   models: Any, folder: Path) -> dict[str, Any]:
        from scanner.pipeline.scan_job import finish_scan

        result: ScanResult = job.run()
        files = finish_scan(result, cal, outputs, models=models, session_dir=folder,
                            say=lambda line: self._broadcast({"type": "warning",
                                                              "message": line}),
                            title=f"triscan scan {folder.name}")
        return self._scan_result(result.complete, result.stopped_by, files)

    def _scan_result(self, complete: bool, stopped_by: str | None,
                     files: ScanFiles) -> dict[str, Any]:
        mesh_path = None
        if files.mesh is not None:
            mesh_path = next(iter(sorted(files.cloud.parent.glob("*.mesh.*"))), None)
        return {"complete": complete, "stopped_by": stopped_by, "points": len(files.points),
                "files": {"cloud": self.file_url(files.cloud),
                          "preview": self.file_url(files.preview),
                          "report": self.file_url(files.report),
                          "mesh": self.file_url(mesh_path)},
                "problems": list(files.problems)}

    def _session_dir(self, name: str) -> Path:
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise InputError(f"session: {name!r} is not a session name")
        folder = self.sessions_dir / name
        if not (folder / "session.json").is_file():
            raise InputError(f"session: no session {name!r} in {self.sessions_dir}")
        return folder

    def resume(self, name: str) -> dict[str, Any]:
        """``POST /api/sessions/NAME/resume``: scan the steps the session lacks."""
        from scanner.pipeline.models import ModelSteps
        from scanner.pipeline.plan import Outputs
        from scanner.pipeline.scan_job import finish_scan, resume_session

        folder = self._session_dir(name)
        self._idle("resume")
        with self.device_lock:
            job = resume_session(folder, rig=self.rig)
        plan = job.plan
        outputs = plan.outputs or Outputs(folder / "scan.ply")
        models = ModelSteps(plan.models, outputs.cloud)
        ui = self._new_job("resume", job, name)
        ui.total = plan.settings.steps

        def work() -> dict[str, Any]:
            result = job.run()
            files = finish_scan(result, job.calibration, outputs, models=models,
                                session_dir=folder, title=f"triscan scan {name}",
                                say=lambda line: self._broadcast({"type": "warning",
                                                                  "message": line}))
            return self._scan_result(result.complete, result.stopped_by, files)

        self._launch(ui, work)
        return ui.to_dict()

    def reconstruct(self, name: str) -> dict[str, Any]:
        """``POST /api/sessions/NAME/reconstruct``: the session's points again (no devices)."""
        from scanner.io.calibration_file import Calibration
        from scanner.io.session import read_session
        from scanner.pipeline.models import ModelSettings, ModelSteps
        from scanner.pipeline.plan import Outputs
        from scanner.pipeline.reprocess import reconstruct
        from scanner.pipeline.scan_job import finish_scan

        folder = self._session_dir(name)
        session = read_session(folder, steps=False)
        ui = self._new_job("reconstruct", None, name)
        ui.total = session.steps
        out = Outputs(folder / "reconstructed.ply")

        def work() -> dict[str, Any]:
            cal = Calibration.load(session.calibration_path)

            def progress(done: int, total: int) -> None:
                ui.done, ui.total = done, total
                self._broadcast({"type": "progress", "done": done, "total": total,
                                 "elapsed_s": 0.0, "eta_s": None, "phase": "reconstruct"})

            cloud = reconstruct(folder, calibration=cal, progress=progress)
            files = finish_scan(cloud, cal, out, models=ModelSteps(ModelSettings(), out.cloud),
                                session_dir=folder, title=f"triscan reconstruct {name}",
                                report_path=out.cloud.with_suffix(".html"))
            idx = np.arange(len(cloud))
            if len(cloud) > PAGE_POINTS:
                idx = np.sort(np.random.default_rng(0).choice(len(cloud), PAGE_POINTS,
                                                              replace=False))
            chunk = points_chunk(0, cloud.points[idx], cloud.colors[idx])
            ui.points = len(cloud)
            with self._fanout:
                ui.chunks.append(chunk)
                self._broadcast(chunk)
            return self._scan_result(True, None, files)

        self.live.set_mode("busy", "reconstructing")
        self._launch(ui, work)
        return ui.to_dict()
