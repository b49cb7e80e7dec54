"""The jobs and sessions as the pages see them: the ``Job`` and ``Session`` JSON of API.md
and the binary point messages."""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scanner.errors import TriscanError

if TYPE_CHECKING:
    from scanner.models.cloud import PointCloud
    from scanner.pipeline.job import Job
    from scanner.web.plugins import WizardRun

__all__ = ["ControlError", "UiJob", "list_sessions", "points_chunk"]


class ControlError(TriscanError):
    """A page that does not hold the control lock asked for a change (HTTP 409)."""


@dataclass
class UiJob:
    """A job as the pages see it (the ``Job`` JSON of API.md)."""

    id: int
    kind: str
    job: Job[Any] | None
    session: str | None = None
    done: int = 0
    total: int = 0
    elapsed_s: float = 0.0
    eta_s: float | None = None
    points: int = 0
    waiting: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    finished: bool = False
    chunks: list[bytes] = field(default_factory=list)
    clouds: list[PointCloud] = field(default_factory=list)
    thread: threading.Thread | None = None
    #: The lasers' agreement over the steps so far (the ``step`` message's figures).
    agreement: dict[str, Any] | None = None
    #: The calibration wizard's run, for a calibration job.
    wizard_run: WizardRun | None = None

    @property
    def state(self) -> str:
        if self.finished:
            return "done"
        return self.job.state if self.job is not None else "running"

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "state": self.state, "done": self.done,
                "total": self.total, "elapsed_s": round(self.elapsed_s, 2),
                "eta_s": None if self.eta_s is None else round(self.eta_s, 1),
                "session": self.session, "points": self.points, "waiting": self.waiting,
                "result": self.result, "error": self.error}


def points_chunk(step: int, points: np.ndarray, colors: np.ndarray) -> bytes:
    """The binary point message of API.md."""
    n = len(points)
    body = (b"PTS1" + struct.pack("<II", step, n)
            + np.ascontiguousarray(points, "<f4").tobytes()
            + np.ascontiguousarray(colors, np.uint8).tobytes())
    return body + b"\0" * (-len(body) % 4)


def list_sessions(sessions_dir: Path, running: str | None,
                  file_url: Callable[[Path | None], str | None]) -> list[dict[str, Any]]:
    """The sessions in ``sessions_dir``, newest first.

    Parameters
    ----------
    sessions_dir : Path
    running : str or None
        The session a job is recording now.
    file_url : callable
        A file's ``/files/...`` address (None outside the folder).
    """
    from scanner.io.session import read_session

    def mtime(path: Path) -> float:
        # Not following links: a dangling link or a link loop is no session, not an error.
        return path.stat(follow_symlinks=False).st_mtime

    out = []
    for folder in sorted(sessions_dir.iterdir(), key=mtime, reverse=True):
        try:
            if folder.is_symlink() and not folder.resolve(strict=True).is_relative_to(
                    sessions_dir.resolve()):
                continue  # a link out of the folder is not served (security.contained)
            if not (folder / "session.json").is_file():
                continue
        except (OSError, RuntimeError):  # a dangling link or a link loop: no session
            continue
        try:
            session = read_session(folder)
        except TriscanError as exc:
            out.append({"name": folder.name, "error": str(exc), "running": False,
                        "files": {}})
            continue
        done = len(session.records)

        def url(name: str, folder: Path = folder) -> str | None:
            path = folder / name
            return file_url(path) if path.is_file() else None

        mesh = next(iter(sorted(folder.glob("scan.mesh.*"))), None)
        out.append({"name": folder.name, "mode": session.mode, "steps_done": done,
                    "steps_total": session.steps, "complete": done >= session.steps,
                    "created": session.info.get("created"),
                    "running": folder.name == running,
                    "files": {"report": url("report.html"),
                              "cloud": url("scan.ply") or url("scan.partial.ply"),
                              "preview": url("scan.png"),
                              "mesh": file_url(mesh)}})
    return out
