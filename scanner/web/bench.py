"""The web UI's state: one open rig, the live view, the job running, the pages watching.

A :class:`Bench` is what the HTTP and websocket handlers talk to.  It runs
every job in a thread of its own (a scan, a resume, a reconstruction, a
calibration) and turns the job's events into page messages; a page that
connects later (a reload, a second tab) is sent the state and the job's
points so far.  One page holds the control lock; the others watch.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scanner.errors import CalibrationError, InputError, TriscanError
from scanner.pipeline.job import (
    Event,
    Job,
    JobStopped,
    Paused,
    Progress,
    Resumed,
    Stopped,
    Warned,
)
from scanner.pipeline.scan_job import StepDone
from scanner.web.jobs import ControlError, UiJob, list_sessions, points_chunk
from scanner.web.live import LaserSpec, LiveView
from scanner.web.overlay import LASER_COLOURS, hex_colour, volume_outline
from scanner.web.scans import PAGE_POINTS, ScanStarts

if TYPE_CHECKING:
    from scanner.devices.rig import Rig
    from scanner.io.calibration_file import Calibration
    from scanner.models.cloud import PointCloud
    from scanner.web.plugins import BoardSeen, Wizard

log = logging.getLogger(__name__)

__all__ = ["Bench", "ControlError", "UiJob"]

#: Longest wait for a board placement, seconds.
PLACEMENT_TIMEOUT_S = 1800.0


class Bench(ScanStarts):
    """The rig, the live view, the job and the pages.

    Parameters
    ----------
    rig : Rig
        Open; closed by :meth:`close`.
    calibration : Calibration or None
        The calibration scans use (None: calibrate first).
    calibration_path : Path or None
        Where it was read from.
    sessions_dir : Path
        Sessions, calibrations and every file the pages may download.
    profile_path : Path
        The device profile "save to device profile" writes.
    wizard : Wizard or None
        The calibration wizard's back end (``triscan.ui`` entry point).
    """

    def __init__(self, rig: Rig, calibration: Calibration | None, *,
                 calibration_path: Path | None, sessions_dir: Path, profile_path: Path,
                 wizard: Wizard | None = None) -> None:
        self.rig = rig
        self.calibration = calibration
        self.calibration_path = calibration_path
        self.sessions_dir = Path(sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        self.profile_path = Path(profile_path)
        self.wizard = wizard
        self.device_lock = threading.RLock()
        self._fanout = threading.Lock()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: dict[str, asyncio.Queue[str | bytes]] = {}
        self.camera_waiters: set[asyncio.Event] = set()
        self.holder: str | None = None
        self._ids = itertools.count(1)
        self._job_ids = itertools.count(1)
        self.job: UiJob | None = None
        self.table_deg = 0.0
        self.user_controls: dict[str, int] = {}
        self._placement: threading.Event | None = None
        self._auto_capture = False
        self._agreement = ThreadPoolExecutor(1, thread_name_prefix="triscan agreement")
        self._agreement_busy = False
        names = [(las.name, las.output) for las in calibration.lasers] if calibration \
            else [("left", 0), ("right", 1)]
        self.lasers = [LaserSpec(n, o, LASER_COLOURS[i % len(LASER_COLOURS)])
                       for i, (n, o) in enumerate(names)]
        if rig.has_board:
            rig.controller.identify()  # opened now, not by two threads at once later
        self.live = LiveView(rig, self.lasers, self.device_lock, self._frame_ready)
        self._update_volume()
        self._closed = False

    # -- lifetime ---------------------------------------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start the live view; page messages go through ``loop``."""
        self.loop = loop
        self.live.start()

    def close(self, reason: str = "the UI server was stopped") -> None:
        """Stop the job (its session stays on disk), then lasers off and the rig closed."""
        if self._closed:
            return
        self._closed = True
        ui = self.job
        if ui is not None and not ui.finished and ui.job is not None:
            ui.job.stop(reason)
            if self._placement is not None:
                self._placement.set()
            if ui.thread is not None:
                ui.thread.join(timeout=60)
        self.live.close()
        self._agreement.shutdown(wait=False, cancel_futures=True)
        self.rig.close()

    # -- pages ------------------------------------------------------------------------

    def connect(self) -> tuple[str, asyncio.Queue[str | bytes], list[str | bytes]]:
        """A new page (in the event loop): its client id, its message queue and what it is
        sent first (hello, state, the job's points so far), none of it twice."""
        cid = f"c{next(self._ids)}"
        queue: asyncio.Queue[str | bytes] = asyncio.Queue()
        with self._fanout:  # a step's points go either into `first` or into the queue
            self.clients[cid] = queue
            try:
                first = self.welcome(cid)
            except BaseException:
                del self.clients[cid]
                raise
            if self.holder is None:
                self.holder = cid
                self._broadcast({"type": "control", "holder": cid})
        return cid, queue, first

    def disconnect(self, cid: str) -> None:
        """A page went away: its lock is free."""
        self.clients.pop(cid, None)
        if self.holder == cid:
            self.holder = next(iter(self.clients), None)
            self._broadcast({"type": "control", "holder": self.holder})

    def check_control(self, cid: str | None) -> None:
        """Raise :class:`ControlError` unless page ``cid`` holds (or now takes) the lock."""
        if not cid:
            raise ControlError("header X-Triscan-Client is missing: open the page to "
                               "control the scanner")
        if self.holder is None or self.holder not in self.clients:
            self.holder = cid
            self._broadcast({"type": "control", "holder": cid})
        if self.holder != cid:
            raise ControlError("another tab controls the scanner; press 'Take control' to "
                               "take over")

    def take_control(self, cid: str) -> dict[str, Any]:
        """Page ``cid`` takes the lock over."""
        if cid not in self.clients:
            raise ControlError(f"client {cid!r} is not connected")
        self.holder = cid
        self._broadcast({"type": "control", "holder": cid})
        return {"holder": cid}

    def _send(self, queue: asyncio.Queue[str | bytes], message: str | bytes) -> None:
        queue.put_nowait(message)

    def _broadcast(self, message: dict[str, Any] | bytes) -> None:
        """Send to every page (from any thread)."""
        data = message if isinstance(message, bytes) else json.dumps(message)
        loop = self.loop
        if loop is None:
            return
        for queue in list(self.clients.values()):
            loop.call_soon_threadsafe(self._send, queue, data)

    def welcome(self, cid: str) -> list[str | bytes]:
        """What a new page is sent first: hello, state, the job's points so far."""
        out: list[str | bytes] = [json.dumps({"type": "hello", "client": cid}),
                                  json.dumps({"type": "state", **self.state()})]
        ui = self.job
        if ui is not None:
            out.append(json.dumps({"type": "points_reset"}))
            out.extend(list(ui.chunks))
        return out

    def _frame_ready(self) -> None:
        loop = self.loop
        if loop is None:
            return
        for ev in list(self.camera_waiters):
            loop.call_soon_threadsafe(ev.set)

    # -- state ------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The ``State`` JSON of API.md."""
        from scanner import __version__

        rig = self.rig
        cal = self.calibration
        return {
            "rig": {"describe": rig.describe(), "kind": rig.kind,
                    "camera": {"name": rig.camera.name, "size": list(rig.camera.size)},
                    "lasers": [{"name": s.name, "color": hex_colour(s.colour)}
                               for s in self.lasers],
                    "has_board": rig.has_board, "has_projector": rig.projector is not None,
                    "notes": rig.notes()},
            "calibration": {"path": None if self.calibration_path is None
                            else str(self.calibration_path),
                            "url": self.file_url(self.calibration_path),
                            "source": cal.source if cal else None,
                            "lasers": [las.name for las in cal.lasers] if cal else [],
                            "has_projector": bool(cal and cal.projector is not None)},
            "live": self.live_state(),
            "lasers_lit": self._lasers_lit(),
            "job": None if self.job is None else self.job.to_dict(),
            "control": {"holder": self.holder},
            "sessions_dir": str(self.sessions_dir),
            "version": __version__,
        }

    def _board_status(self, what: str) -> dict[str, Any] | None:
        """The board's STATUS (``pos``, ``lasers``), or None for a rig without a board, a
        board that cannot say, or one that is gone (logged, naming ``what`` is unknown)."""
        if not self.rig.has_board:
            return None
        try:
            with self.device_lock:
                status = getattr(self.rig.controller, "status", None)
                return None if status is None else status()
        except TriscanError as exc:  # a board gone: the page still gets its state
            log.warning("%s unknown: %s", what, exc)
            return None

    def _lasers_lit(self) -> list[str] | None:
        """The lasers the board itself says are on, while no job runs; None during a job or
        for a board that cannot say."""
        ui = self.job
        status = None if ui is not None and not ui.finished else self._board_status(
            "laser state")
        if status is None:
            return None
        lit = status.get("lasers", ())
        return [spec.name for spec in self.lasers
                if spec.output < len(lit) and lit[spec.output]]

    def _read_table(self) -> None:
        """The table angle from the board's STATUS, where it says."""
        pos = (self._board_status("table angle") or {}).get("pos")
        if isinstance(pos, float) and np.isfinite(pos):
            self.table_deg = pos

    def live_state(self) -> dict[str, Any]:
        """The ``Live`` JSON of API.md."""
        s = self.live.settings
        return {"lasers_on": list(s.lasers_on), "overlay": dict(s.overlay),
                "line": {"min_contrast": s.line.min_contrast, "max_width": s.line.max_width},
                "board": s.board, "table_deg": round(self.table_deg, 3)}

    def file_url(self, path: Path | None) -> str | None:
        """``/files/...`` of a file under the sessions folder, else None."""
        if path is None:
            return None
        try:
            rel = Path(path).resolve().relative_to(self.sessions_dir.resolve())
        except ValueError:
            return None
        return "/files/" + rel.as_posix()

    def _update_volume(self) -> None:
        from scanner.pipeline.laser_scan import ScanSettings

        s = ScanSettings()
        self.live.volume = [] if self.calibration is None else volume_outline(
            self.calibration, s.max_radius_mm, s.max_height_mm)

    # -- devices ----------------------------------------------------------------------

    def _idle(self, what: str) -> None:
        ui = self.job
        if ui is not None and not ui.finished:
            raise ControlError(f"{what}: a {ui.kind} is running (stop it first)")

    def controls(self) -> list[dict[str, Any]]:
        """The camera's controls as the ``Control`` JSON of API.md."""
        with self.device_lock:
            have = self.rig.camera.controls()
        return [{"name": c.name, "kind": c.kind, "minimum": c.minimum, "maximum": c.maximum,
                 "step": c.step, "default": c.default, "value": c.value,
                 "menu": {str(k): v for k, v in c.menu.items()}, "writable": c.writable,
                 "inactive": c.inactive} for c in have.values()]

    def set_controls(self, values: dict[str, Any]) -> dict[str, Any]:
        """Set camera controls (kept for the next scans); read back."""
        if not isinstance(values, dict) or not values:
            raise InputError("values: give {name: value, ...}")
        for name, value in values.items():
            if isinstance(value, bool) or not isinstance(value, int | float | str):
                raise InputError(f"values.{name}: a number or a menu label, got {value!r}")
        self._idle("camera controls")
        clean = {k: (int(v) if isinstance(v, float) else v) for k, v in values.items()}
        with self.device_lock:
            got = self.rig.camera.set_controls(clean)
            self.live.scene_changed()
        self.user_controls.update(got)
        controls = self.controls()
        self._broadcast({"type": "camera_controls", "controls": controls})
        return {"values": got, "controls": controls}

    def set_laser(self, name: str, on: bool) -> dict[str, Any]:
        """Switch a laser of the live view on or off."""
        if name not in [s.name for s in self.lasers]:
            raise InputError(f"name: no laser {name!r} (lasers: "
                             f"{', '.join(s.name for s in self.lasers)})")
        if not isinstance(on, bool):
            raise InputError("on: true or false")
        self._idle("lasers")
        if not self.rig.has_board:
            raise InputError("this rig has no board, so no lasers")
        s = self.live.settings
        with self.device_lock:
            s.lasers_on = [x.name for x in self.lasers
                           if (x.name in s.lasers_on and x.name != name) or (x.name == name
                                                                             and on)]
        self._broadcast({"type": "live", **self.live_state()})
        return {"lasers_on": list(s.lasers_on)}

    def move_table(self, by_deg: float | None, to_deg: float | None) -> dict[str, Any]:
        """Jog the turntable (by) or move it to an angle (to), degrees."""
        if (by_deg is None) == (to_deg is None):
            raise InputError("give by_deg or to_deg")
        target = self.table_deg + by_deg if by_deg is not None else to_deg
        if not isinstance(target, int | float) or not -3600 <= target <= 3600:
            raise InputError(f"table angle {target!r} out of range")
        self._idle("table")
        with self.device_lock:
            self.table_deg = float(self.rig.controller.move_to(float(target)))
            self.live.scene_changed()
        self._broadcast({"type": "live", **self.live_state()})
        return {"table_deg": self.table_deg}

    def set_live(self, body: dict[str, Any]) -> dict[str, Any]:
        """Overlay switches, the stripe extraction and the calibration board of the view."""
        s = self.live.settings
        unknown = set(body) - {"overlay", "line", "board"}
        if unknown:
            raise InputError(f"live: unknown field {sorted(unknown)[0]!r}")
        overlay = body.get("overlay") or {}
        for key, value in overlay.items():
            if key not in s.overlay or not isinstance(value, bool):
                raise InputError(f"overlay.{key}: one of {', '.join(s.overlay)}, true/false")
        line = body.get("line") or {}
        changes = {}
        for key, value in line.items():
            if key not in ("min_contrast", "max_width") or isinstance(value, bool) or \
                    not isinstance(value, int | float) or not 0 < value <= 255:
                raise InputError(f"line.{key}: min_contrast or max_width, a number in (0, 255]")
            changes[key] = float(value)
        detector = None
        if "board" in body or (overlay.get("board") and self.live.detector is None):
            if self.wizard is None:
                raise InputError("board: the calibration wizard is not installed")
            detector = self.wizard.detector(str(body.get("board", s.board)))
        with self.device_lock:
            s.overlay.update(overlay)
            if changes:
                self.live.set_line(**changes)
            if detector is not None:
                s.board = str(body.get("board", s.board))
                self.live.detector = detector
        state = self.live_state()
        self._broadcast({"type": "live", **state})
        return state

    def save_profile(self) -> dict[str, Any]:
        """Save the camera's writable control values to the device profile (the laser and
        pattern frames' ``controls``; the rest of the profile is kept)."""
        from dataclasses import replace

        from scanner.devices.profile import CameraProfile, DeviceProfile

        self._idle("device profile")
        profile = DeviceProfile.load(self.profile_path) if self.profile_path.is_file() \
            else DeviceProfile()
        camera = self.rig.camera
        with self.device_lock:
            have = camera.controls()
        values = {n: int(c.value) for n, c in have.items()
                  if c.writable and not c.inactive and c.value is not None
                  and c.kind in ("integer", "boolean", "menu")}
        cam = profile.camera
        if cam is None:
            cam = CameraProfile(path=camera.name, card=camera.card, size=tuple(camera.size),
                                controls=values)
        else:
            cam = replace(cam, controls={**cam.controls, **values})
        replace(profile, camera=cam).save(self.profile_path)
        return {"path": str(self.profile_path), "controls": values}

    # -- jobs -------------------------------------------------------------------------

    def _new_job(self, kind: str, job: Job[Any] | None, session: str | None) -> UiJob:
        self._idle(f"a new {kind}")
        ui = UiJob(next(self._job_ids), kind, job, session)
        self.job = ui
        self.live.settings.lasers_on = []  # the job leaves them off; so does the page
        self._broadcast({"type": "points_reset"})
        if job is not None:
            job.subscribe(lambda event: self._on_event(ui, event))
        return ui

    def _launch(self, ui: UiJob, work: Callable[[], dict[str, Any] | None]) -> None:
        def target() -> None:
            try:
                ui.result = work()
            except JobStopped as exc:
                ui.error = f"stopped: {exc.reason}"
            except TriscanError as exc:
                ui.error = str(exc)
            except Exception as exc:  # shown to the page, and logged with its traceback
                log.exception("%s failed", ui.kind)
                ui.error = f"{ui.kind} failed: {type(exc).__name__}: {exc}"
            finally:
                try:
                    self._read_table()  # where the job left it
                    self.live.set_mode("free")
                finally:
                    ui.finished = True
                    ui.waiting = None
                    if ui.result and isinstance(ui.result.get("points"), int):
                        ui.points = ui.result["points"]  # a resume's whole cloud, too
                    self._broadcast({"type": "finished", "job": ui.to_dict()})
                    if ui.error:
                        self._broadcast({"type": "failed", "error": ui.error})
                    try:  # a new calibration, the table where the job left it
                        self._broadcast({"type": "state", **self.state()})
                    except TriscanError as exc:
                        log.warning("state after %s: %s", ui.kind, exc)

        self.live.set_mode("busy", f"{ui.kind} running")
        ui.thread = threading.Thread(target=target, name=f"triscan ui {ui.kind}", daemon=True)
        ui.thread.start()
        self._broadcast({"type": "job", **ui.to_dict()})

    def _on_event(self, ui: UiJob, event: Event) -> None:
        """A job's event (in the job's thread): cheap work only, the rest is the pages'."""
        if isinstance(event, StepDone):
            self._on_step(ui, event)
        if isinstance(event, Progress):
            ui.done, ui.total = event.done, event.total
            ui.elapsed_s, ui.eta_s = event.elapsed_s, event.eta_s
            self._broadcast({"type": "progress", "done": event.done, "total": event.total,
                             "elapsed_s": event.elapsed_s, "eta_s": event.eta_s,
                             "phase": event.phase})
            if ui.wizard_run is not None:
                view = ui.wizard_run.message(event)
                if view is not None:
                    self._broadcast(view)
        elif isinstance(event, Warned):
            self._broadcast({"type": "warning", "message": event.message})
        elif isinstance(event, Paused | Resumed):
            self._broadcast({"type": "job", **ui.to_dict()})
        elif isinstance(event, Stopped):
            self._broadcast({"type": "warning", "message": f"stopped: {event.reason}"})

    def _on_step(self, ui: UiJob, event: StepDone) -> None:
        cloud = event.cloud
        ui.clouds.append(cloud)
        n = len(cloud)
        ui.points += n
        keep = max(1, PAGE_POINTS // max(1, event.total))
        idx = np.arange(n)
        if n > keep:
            idx = np.sort(np.random.default_rng(event.step).choice(n, keep, replace=False))
        chunk = points_chunk(event.step, cloud.points[idx], cloud.colors[idx])
        with self._fanout:
            ui.chunks.append(chunk)
            self._broadcast(chunk)
        per_laser: dict[str, int] = {}
        if n:
            lasers, counts = np.unique(cloud.laser, return_counts=True)
            names = {i: s.name for i, s in enumerate(self.lasers)}
            per_laser = {names.get(int(k), str(int(k))): int(c)
                         for k, c in zip(lasers, counts, strict=True)}
        self._broadcast({"type": "step", "step": event.step, "done": event.done,
                         "total": event.total, "points": n, "total_points": ui.points,
                         "per_laser": per_laser, "agreement": None})
        # Halfway and at the end: the figure costs ~1 s of CPU per 60 000 points, which a
        # CPU-bound scan (the simulator's) would otherwise lose.
        half = max(1, event.total // 2)
        if (event.done == half or event.done == event.total) and len(self.lasers) > 1 \
                and not self._agreement_busy:
            self._agreement_busy = True
            clouds = list(ui.clouds)
            self._agreement.submit(self._send_agreement, ui, event.done, clouds)

    def _send_agreement(self, ui: UiJob, done: int, clouds: list[PointCloud]) -> None:
        """The lasers' agreement over the steps so far (a worker thread, not the scan's)."""
        from scanner.models.cloud import PointCloud
        from scanner.models.lasers import merge_lasers

        try:
            with contextlib.suppress(OSError):  # the scan's threads go first (Linux: per thread)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
            whole = PointCloud.concatenate(clouds)
            _, agreement = merge_lasers(whole)
            figures = {"rms_mm": None if np.isnan(agreement.rms_mm) else agreement.rms_mm,
                       "p95_mm": None if np.isnan(agreement.p95_mm) else agreement.p95_mm,
                       "overlap": agreement.overlap, "summary": agreement.summary()}
            ui.agreement = figures
            self._broadcast({"type": "step", "step": None, "done": done, "total": ui.total,
                             "points": 0, "total_points": ui.points, "per_laser": {},
                             "agreement": figures})
        except Exception as exc:  # a figure for the page; never the scan's failure
            log.warning("laser agreement: %s", exc)
        finally:
            self._agreement_busy = False

    def job_action(self, action: str) -> dict[str, Any]:
        """``pause``, ``resume`` or ``stop`` the running job."""
        ui = self.job
        if ui is None or ui.finished or ui.job is None:
            raise InputError(f"{action}: no job is running")
        if action == "pause":
            ui.job.pause()
        elif action == "resume":
            ui.job.resume()
        elif action == "stop":
            ui.job.stop("stopped from the page")
            if self._placement is not None:
                self._placement.set()
        else:
            raise InputError(f"unknown job action {action!r}")
        self._broadcast({"type": "job", **ui.to_dict()})
        return ui.to_dict()

    def sessions(self) -> list[dict[str, Any]]:
        """The sessions in the sessions folder, newest first (``Session`` JSON)."""
        running = self.job.session if self.job is not None and not self.job.finished else None
        return list_sessions(self.sessions_dir, running, self.file_url)

    # -- calibration ------------------------------------------------------------------

    def start_calibration(self, body: dict[str, Any]) -> dict[str, Any]:
        """``POST /api/calibrate``: the wizard's job, the board placed from the page."""
        if self.wizard is None:
            raise InputError("calibration: the calibration wizard (calibration package) is "
                             "not installed")
        self._idle("calibration")
        auto = body.get("auto_capture", True)
        if not isinstance(auto, bool):
            raise InputError("auto_capture: true or false")
        board = body.get("board") or self.live.settings.board
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out_dir = self.sessions_dir / "calibrations" / f"{body.get('kind', 'laser')}-{stamp}"
        detector = self.wizard.detector(str(board))
        with self.device_lock:
            run = self.wizard.start(self.rig, {**body, "board": str(board)},
                                    base=self.calibration,
                                    wait_for_board=self._wait_for_board, out_dir=out_dir)
        kind = "projector-calibration" if body.get("kind") == "projector" else "calibration"
        ui = self._new_job(kind, run.job, None)
        ui.wizard_run = run
        self._auto_capture = auto
        self.live.settings.board = str(board)
        self.live.settings.overlay["board"] = True
        self.live.detector = detector

        def work() -> dict[str, Any] | None:
            outcome = run.job.run()
            if outcome is None:
                return {"checks": [], "passed": False, "file": None, "report": None,
                        "notes": [f"stopped: {run.job.stop_requested}"]}
            res = run.finish(outcome)
            if res.calibration is not None and res.file is not None:
                self.calibration = res.calibration
                self.calibration_path = res.file
                self._update_volume()
            return {"checks": res.checks, "passed": res.passed,
                    "file": self.file_url(res.file), "report": self.file_url(res.report),
                    "notes": list(res.notes)}

        self._launch(ui, work)
        return ui.to_dict()

    def _wait_for_board(self, what: str, index: int, total: int, hint: str,
                        text: str) -> None:
        """The wizard's placement: wait for Capture (or a still board, with auto-capture)."""
        ui = self.job
        assert ui is not None and ui.job is not None
        job = ui.job
        answered = threading.Event()
        self._placement = answered
        ui.waiting = {"what": what, "index": index, "total": total, "hint": hint,
                      "text": text}

        def on_board(seen: BoardSeen, still: bool) -> None:
            if self._auto_capture and still and seen.found:
                answered.set()

        self.live.on_board = on_board
        self.live.set_mode("placement")
        self._broadcast({"type": "place_board", **ui.waiting})
        self._broadcast({"type": "job", **ui.to_dict()})
        deadline = time.monotonic() + PLACEMENT_TIMEOUT_S
        try:
            while not answered.wait(0.05):
                if job.stop_requested:
                    break
                if time.monotonic() > deadline:
                    raise CalibrationError(f"nobody placed the board within "
                                           f"{PLACEMENT_TIMEOUT_S:g} s")
            if job.stop_requested:
                raise JobStopped(job.stop_requested)
        finally:
            self.live.on_board = None
            self._placement = None
            ui.waiting = None
            self.live.set_mode("busy", f"{ui.kind}: capturing")
            self._broadcast({"type": "job", **ui.to_dict()})

    def capture(self) -> dict[str, Any]:
        """``POST /api/calibrate/capture``: the board is in place."""
        ui = self.job
        if ui is None or ui.finished or self._placement is None:
            raise InputError("capture: no calibration view is waiting for the board")
        self._placement.set()
        return ui.to_dict()
