"""Points from a recorded session, with the scan's settings or new ones, without hardware.

The scan loops build their clouds with the same per-step functions
(:func:`scanner.pipeline.laser_scan.laser_step_cloud`,
:func:`scanner.pipeline.structured_scan.structured_step_cloud`), so a session
re-processed with the settings it was scanned with gives exactly the scan's cloud,
and a resumed scan exactly an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from scanner.errors import InputError
from scanner.io.calibration_file import Calibration
from scanner.io.session import Session
from scanner.models.cloud import PointCloud
from scanner.pipeline.laser_scan import ScanSettings, extract_laser_step, laser_step_cloud
from scanner.pipeline.structured_scan import StructuredSettings, structured_step_cloud
from scanner.processing.laser import LineParams

__all__ = ["session_cloud", "settings_from_dict", "settings_to_dict"]


def settings_to_dict(settings: ScanSettings | StructuredSettings) -> dict[str, Any]:
    """JSON-ready settings (nested dataclasses become dicts, tuples lists)."""
    return json_ready(dataclasses.asdict(settings))


def json_ready(value: Any) -> Any:
    """Tuples to lists, numpy scalars to Python numbers, recursively."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def settings_from_dict(mode: str, doc: Mapping[str, Any],
                       **changes: Any) -> ScanSettings | StructuredSettings:
    """Rebuild a session's settings, with ``changes`` applied (unknown names: InputError)."""
    cls = ScanSettings if mode == "laser" else StructuredSettings
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {k: v for k, v in doc.items() if k in names}
    if cls is ScanSettings:
        line = dict(kwargs.get("line", {}))
        line_names = {f.name for f in dataclasses.fields(LineParams)}
        for k in list(changes):
            if k in line_names:
                line[k] = changes.pop(k)
        kwargs["line"] = LineParams(**{k: v for k, v in line.items() if k in line_names})
        kwargs["lasers"] = tuple(kwargs.get("lasers", ()))
        for key in ("laser_controls", "texture_controls"):
            kwargs[key] = dict(kwargs.get(key, {}))
    for k, v in changes.items():
        if k not in names:
            raise InputError(f"setting {k!r} does not apply to a {mode} session")
        kwargs[k] = v
    return cls(**kwargs)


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
