"""Points from a recorded session, with the scan's settings or new ones, without hardware.

The scan loops build their clouds with the same per-step functions
(:func:`scanner.pipeline.laser_scan.laser_step_cloud`,
:func:`scanner.pipeline.structured_scan.structured_step_cloud`), so a session
re-processed with the settings it was scanned with gives exactly the scan's cloud,
and a resumed scan exactly an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import InputError
from scanner.io.calibration_file import Calibration
from scanner.io.session import Session
from scanner.models.cloud import PointCloud
from scanner.pipeline.laser_scan import ScanSettings, extract_laser_step, laser_step_cloud
from scanner.pipeline.plan import settings_from_dict
from scanner.pipeline.structured_scan import StructuredSettings, structured_step_cloud
from scanner.processing.laser import LineParams

__all__ = ["ReconstructOptions", "reconstruct", "reconstruct_session", "session_cloud"]


def session_cloud(session: Session, calibration: Calibration,
                  settings: ScanSettings | StructuredSettings, *, from_frames: bool = False,
                  progress: Callable[[int, int], None] | None = None) -> PointCloud:
    """The session's points, step by step in step order.

    Parameters
    ----------
    session : Session
        From :func:`scanner.io.session.read_session`.
    calibration : Calibration
        The session's own or another one (re-calibrated).
    settings : ScanSettings or StructuredSettings
        Working volume, lasers, gates; for a laser session with
        ``from_frames``, also the line extraction.
    from_frames : bool
        Laser sessions: extract the stripes again from the kept raw frames
        (needed when the line-extraction settings change).
    progress : callable or None
        ``progress(done, total)`` after each step.

    Raises
    ------
    InputError
        When ``from_frames`` is asked of a session without frames, or a laser
        the settings name was not recorded.
    """
    steps = sorted(session.records)
    parts = []
    if session.mode == "laser":
        assert isinstance(settings, ScanSettings)
        recorded = {k.split("/")[0] for r in session.records.values() for k in r if "/" in k}
        missing = [n for n in settings.lasers if n not in recorded]
        if steps and missing:
            raise InputError(f"session {session.folder} has no data for laser "
                             f"{', '.join(missing)} (it recorded {', '.join(sorted(recorded))})")
    for i, step in enumerate(steps):
        record = session.records[step]
        if session.mode == "laser":
            if from_frames:
                record = _reextract(session, step, record, settings)
            parts.append(laser_step_cloud(record, step, calibration, settings))
        else:
            assert isinstance(settings, StructuredSettings)
            parts.append(structured_step_cloud(record, step, calibration, settings))
        if progress is not None:
            progress(i + 1, len(steps))
    return PointCloud.concatenate(parts) if parts else PointCloud.empty()


def _reextract(session: Session, step: int, record: dict[str, np.ndarray],
               settings: ScanSettings) -> dict[str, np.ndarray]:
    off = session.frame(step, "off")
    colour = session.frame(step, "colour") if (
        session.folder / "frames" / f"step_{step:05d}_colour.png").exists() else None
    out = {"angle": record["angle"]}
    for name in settings.lasers:
        pixels, colors = extract_laser_step(session.frame(step, name), off, settings, colour)
        out[f"{name}/pixels"] = pixels
        out[f"{name}/colors"] = colors
    return out


def reconstruct(session_dir: str | Path, *, calibration: Calibration | str | Path | None = None,
                progress: Callable[[int, int], None] | None = None,
                **changes: Any) -> PointCloud:
    """A session's points again, without hardware, with another calibration or settings.

    Parameters
    ----------
    session_dir : str or Path
        The session directory.
    calibration : Calibration, str, Path or None
        Another calibration (a file or a loaded one); None: the one the scan used.
    progress : callable or None
        ``progress(done, total)`` after each step.
    **changes
        Scan settings to change, by field name (``lasers=("left",)``,
        ``min_z_mm=2.0``, ``max_gap_mm=...``); for laser sessions also the line
        extraction (``min_contrast``, ``max_width``: they need kept frames).

    Returns
    -------
    PointCloud
        Object-frame points, mm (no normals yet).

    Raises
    ------
    InputError
        For a setting that does not apply, or a line-extraction change of a
        session that kept no frames.
    """
    from scanner.io.session import read_session

    session = read_session(session_dir)
    if calibration is None:
        calibration = Calibration.load(session.calibration_path)
    elif not isinstance(calibration, Calibration):
        calibration = Calibration.load(calibration)
    return reconstruct_session(session, calibration, changes, progress)


def reconstruct_session(session: Session, calibration: Calibration, changes: dict[str, Any],
                        progress: Callable[[int, int], None] | None = None) -> PointCloud:
    """:func:`reconstruct` of a session already read, ``changes`` as a dict."""
    line_names = {f.name for f in dataclasses.fields(LineParams)}
    from_frames = any(k in line_names for k in changes)
    if from_frames and session.mode == "laser" and not session.info.get("keep_frames"):
        raise InputError(f"session {session.folder} kept no frames, so the stripes cannot be "
                         "extracted again (scan with --keep-frames); the other settings can "
                         "change")
    settings = settings_from_dict(session.mode, session.info["settings"], **changes)
    return session_cloud(session, calibration, settings, from_frames=from_frames,
                         progress=progress)


@dataclass(frozen=True)
class ReconstructOptions:
    """The settings ``triscan reconstruct`` (and ``triscan batch reconstruct``) may
    change; None (or False) keeps what the session was scanned with.

    Attributes
    ----------
    lasers : str or None
        Laser sessions: the lasers to use, e.g. ``"left"`` or ``"left,right"``.
    min_z_mm, max_radius_mm, max_height_mm : float or None
        The working volume: lowest point above the table, farthest from the axis,
        highest, mm.
    min_contrast : float or None
        Laser sessions with kept frames: the stripe's smallest peak, grey levels.
    max_width : float or None
        Laser sessions with kept frames: the widest stripe kept, px.
    translucent : bool
        Laser sessions with kept frames: correct the stripe centres for light
        scattered under a translucent surface.
    max_gap_mm : float or None
        Structured sessions: the ray gap gate, mm.
    max_error_px : float or None
        Structured sessions: the reprojection gate, px.
    stride : int or None
        Structured sessions: every N-th pixel.
    """

    lasers: str | None = None
    min_z_mm: float | None = None
    max_radius_mm: float | None = None
    max_height_mm: float | None = None
    min_contrast: float | None = None
    max_width: float | None = None
    translucent: bool = False
    max_gap_mm: float | None = None
    max_error_px: float | None = None
    stride: int | None = None

    def changes(self, mode: str, calibration: Calibration) -> dict[str, Any]:
        """The settings to change (see :func:`reconstruct`'s ``changes``) for a session of
        ``mode`` (``"laser"`` or ``"structured"``) reconstructed with ``calibration``.

        Raises
        ------
        InputError
            For an option of the other mode, or a laser the calibration lacks.
        """
        from scanner.pipeline.laser_scan import laser_names

        changes: dict[str, Any] = {k: getattr(self, k) for k in
                                   ("min_z_mm", "max_radius_mm", "max_height_mm")
                                   if getattr(self, k) is not None}
        line: dict[str, Any] = {k: getattr(self, k) for k in ("min_contrast", "max_width")
                                if getattr(self, k) is not None}
        if self.translucent:
            line["subsurface"] = True
        structured = {k: getattr(self, k) for k in ("max_gap_mm", "max_error_px", "stride")
                      if getattr(self, k) is not None}
        if mode == "laser":
            if structured:
                raise InputError("--max-gap, --max-error and --stride are for structured "
                                 "sessions")
            if self.lasers:
                changes["lasers"] = laser_names(self.lasers,
                                                [las.name for las in calibration.lasers])
            changes.update(line)
        else:
            if line or self.lasers:
                raise InputError("--lasers, --min-contrast, --max-width and --translucent are "
                                 "for laser sessions")
            changes.update(structured)
        return changes
