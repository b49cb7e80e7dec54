"""What a scan is, as versioned settings: the record a session keeps and resume replays.

A :class:`ScanPlan` holds the scan settings (steps, lasers, extraction,
working volume: :class:`~scanner.pipeline.laser_scan.ScanSettings` or
:class:`~scanner.pipeline.structured_scan.StructuredSettings`), the rig
(:class:`~scanner.devices.rig.SimulatorOptions` or
:class:`~scanner.devices.rig.HardwareOptions`), what to make of the cloud
afterwards (:class:`~scanner.pipeline.models.ModelSettings`) and where the
files go (:class:`Outputs`).  Session format version 2 stores exactly these;
version 1 stored the scan's command line, and :meth:`ScanPlan.from_session`
migrates it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.devices.rig import (
    HardwareOptions,
    RigOptions,
    SimulatorOptions,
    parse_sim_faults,
    rig_options_from_dict,
)
from scanner.errors import InputError
from scanner.io.session import Session
from scanner.pipeline.laser_scan import ScanSettings
from scanner.pipeline.models import MeshOptions, ModelSettings
from scanner.pipeline.structured_scan import StructuredSettings
from scanner.processing.laser import LineParams

__all__ = ["Outputs", "ScanPlan", "json_ready", "settings_from_dict", "settings_to_dict"]


def json_ready(value: Any) -> Any:
    """Tuples to lists, numpy scalars to Python numbers, paths to strings, recursively."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def settings_to_dict(settings: ScanSettings | StructuredSettings) -> dict[str, Any]:
    """JSON-ready settings (nested dataclasses become dicts, tuples lists)."""
    return json_ready(dataclasses.asdict(settings))


def settings_from_dict(mode: str, doc: Mapping[str, Any],
                       **changes: Any) -> ScanSettings | StructuredSettings:
    """Rebuild a session's scan settings, with ``changes`` applied.

    Parameters
    ----------
    mode : str
        ``"laser"`` or ``"structured"``.
    doc : mapping
        As :func:`settings_to_dict` wrote it.
    **changes
        Settings to replace, by field name; for laser scans also the
        :class:`~scanner.processing.laser.LineParams` fields (``min_contrast``, ...).

    Raises
    ------
    InputError
        For a change that does not apply to this mode, or a recorded setting this
        triscan does not know (named: a setting is never dropped without a word).
    """
    cls = ScanSettings if mode == "laser" else StructuredSettings
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(doc) - names)
    if unknown:
        raise InputError(f"settings: unknown {mode} scan setting {unknown[0]!r}")
    kwargs = dict(doc)
    if cls is ScanSettings:
        line = dict(kwargs.get("line", {}))
        line_names = {f.name for f in dataclasses.fields(LineParams)}
        unknown = sorted(set(line) - line_names)
        if unknown:
            raise InputError(f"settings: unknown line extraction setting {unknown[0]!r}")
        if line and "along_sigma" not in line:
            # Recorded before the smoothing along the stripe existed: its steps were
            # extracted one centre per row, and a resumed scan must go on the same way.
            line["along_sigma"] = 0.0
        for k in list(changes):
            if k in line_names:
                line[k] = changes.pop(k)
        if "channel_weights" in line:
            line["channel_weights"] = tuple(line["channel_weights"])
        kwargs["line"] = LineParams(**{k: v for k, v in line.items() if k in line_names})
        kwargs["lasers"] = tuple(kwargs.get("lasers", ()))
        for key in ("laser_controls", "texture_controls"):
            kwargs[key] = dict(kwargs.get(key, {}))
    for k, v in changes.items():
        if k not in names:
            raise InputError(f"setting {k!r} does not apply to a {mode} session")
        kwargs[k] = v
    return cls(**kwargs)


@dataclass(frozen=True)
class Outputs:
    """Where a scan's files go.

    Attributes
    ----------
    cloud : Path
        The point cloud (``.ply``); an incomplete scan writes ``NAME.partial.ply``.
    preview : Path or None
        The preview picture (default: ``cloud`` with ``.png``).
    """

    cloud: Path
    preview: Path | None = None

    def __post_init__(self) -> None:
        # Scripts pass strings; the paths are Paths from here on.
        object.__setattr__(self, "cloud", Path(self.cloud))
        if self.preview is not None:
            object.__setattr__(self, "preview", Path(self.preview))

    @property
    def preview_path(self) -> Path:
        """The preview picture's path."""
        return self.preview or self.cloud.with_suffix(".png")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, absolute (a resume from another folder writes the same files)."""
        return {"cloud": str(self.cloud.resolve()),
                "preview": str(self.preview_path.resolve())}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Outputs:
        """Inverse of :meth:`to_dict`."""
        return cls(Path(doc["cloud"]), None if doc.get("preview") is None
                   else Path(doc["preview"]))


@dataclass(frozen=True)
class ScanPlan:
    """Everything that defines a scan, as data.

    Attributes
    ----------
    settings : ScanSettings or StructuredSettings
        The scan itself; its type gives the mode.
    rig : SimulatorOptions or HardwareOptions
        The scanner it runs on.
    models : ModelSettings
        Merge and mesh after a complete scan.
    outputs : Outputs or None
        Where the files go (None: the caller writes nothing).
    """

    settings: ScanSettings | StructuredSettings
    rig: RigOptions = field(default_factory=SimulatorOptions)
    models: ModelSettings = field(default_factory=ModelSettings)
    outputs: Outputs | None = None

    @property
    def mode(self) -> str:
        """``"laser"`` or ``"structured"``."""
        return "structured" if isinstance(self.settings, StructuredSettings) else "laser"

    def to_session_info(self) -> dict[str, Any]:
        """The ``session.json`` fields of this plan (format version 2)."""
        return {"mode": self.mode, "steps": self.settings.steps,
                "settings": settings_to_dict(self.settings),
                "source": self.rig.kind, "rig": json_ready(self.rig.to_dict()),
                "models": self.models.to_dict(),
                "outputs": None if self.outputs is None else self.outputs.to_dict()}

    @classmethod
    def from_session(cls, session: Session) -> ScanPlan:
        """The plan a session was scanned with (a version 1 session is migrated).

        Raises
        ------
        InputError
            Naming ``session.json`` and the field that cannot be read.
        """
        info = session.info
        where = f"{session.folder / 'session.json'}"
        try:
            settings = settings_from_dict(session.mode, info["settings"])
            if info.get("version") == 1:
                return _from_v1(session, settings)
            outputs = info.get("outputs")
            return cls(settings, rig_options_from_dict(info["rig"]),
                       ModelSettings.from_dict(info.get("models") or {}),
                       None if outputs is None else Outputs.from_dict(outputs))
        except KeyError as exc:
            raise InputError(f"{where}: field {exc.args[0]} is missing") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None


def _from_v1(session: Session, settings: ScanSettings | StructuredSettings) -> ScanPlan:
    """Version 1 kept the ``triscan scan`` arguments (``"args"``): read the rig, models and
    outputs from them."""
    args = dict(session.info.get("args") or {})
    if not args:
        raise InputError("version 1 session without its scan arguments (\"args\")")
    timeout = float(args.get("timeout", 2.0))
    profile = session.folder / "devices.json"
    if args.get("sim"):
        width, height = args.get("resolution") or (1280, 960)
        lag = None
        if profile.is_file():
            # A v1 simulator scan read the lag of `devices latency --sim` from its profile.
            cam = (json.loads(profile.read_text()).get("camera") or {})
            if cam.get("path") == "sim" and cam.get("latency_s") is not None:
                lag = float(cam["latency_s"])
        rig: RigOptions = SimulatorOptions(
            object=args.get("object", "vase"), pose=args.get("sim_pose", "") or "",
            seed=int(args.get("seed", 0)), width=int(width), height=int(height),
            noise=not args.get("no_noise", False), firmware=args.get("firmware", "virtual"),
            projector=session.mode == "structured",
            faults=parse_sim_faults(args.get("sim_faults", "") or ""), camera_lag_s=lag,
            timeout_s=timeout)
    else:
        rig = HardwareOptions(profile=profile if profile.is_file() else None,
                              port=args.get("port"), video=args.get("video"),
                              display=args.get("display"),
                              projector=session.mode == "structured", timeout_s=timeout)
    d = MeshOptions()
    models = ModelSettings(
        merge_with=tuple(Path(p) for p in args.get("merge_with") or ()),
        mesh=None if args.get("mesh") is None else Path(args["mesh"]),
        mesh_options=MeshOptions(method=args.get("mesh_method", d.method),
                                 depth=args.get("mesh_depth", d.depth),
                                 trim=args.get("mesh_trim", d.trim),
                                 voxel_mm=args.get("mesh_voxel", d.voxel_mm),
                                 clean=not args.get("mesh_no_clean", False),
                                 keep_base=args.get("mesh_keep_base", False)))
    out = session.info.get("out") or args.get("out")
    outputs = None if out is None else Outputs(
        Path(out), None if args.get("preview") is None else Path(args["preview"]))
    return ScanPlan(settings, rig, models, outputs)
