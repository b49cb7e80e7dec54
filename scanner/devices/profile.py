"""The device profile: which camera, port and display a scanner uses, and how.

Kept apart from the calibration file: a profile says which devices and
settings (format, size, exposure and other controls, for the texture frame and
for laser/pattern frames, and the measured latencies); a calibration says what
the geometry is.  Re-plugging a webcam changes the profile, not the
calibration.

Format (version 1)::

    {
      "format": "triscan-devices", "version": 1,
      "camera": {"path": "/dev/video0", "card": "HD Pro Webcam C920",
                 "pixel_format": "MJPG", "size": [1280, 960], "buffers": 2,
                 "controls": {"exposure_time_absolute": 150, "gain": 0},
                 "texture_controls": {"exposure_time_absolute": 300},
                 "latency_s": 0.12},
      "serial": {"port": "/dev/ttyACM0", "baudrate": 115200},
      "projector": {"display": 1, "latency_s": 0.08}
    }
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scanner.errors import InputError

__all__ = ["CameraProfile", "DeviceProfile", "ProjectorProfile", "SerialProfile",
           "default_profile_path"]

FORMAT_NAME = "triscan-devices"
FORMAT_VERSION = 1


def default_profile_path() -> Path:
    """``$XDG_CONFIG_HOME/triscan/devices.json`` (``~/.config/triscan/devices.json``)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "triscan" / "devices.json"


@dataclass(frozen=True)
class CameraProfile:
    """The camera and its settings.

    Attributes
    ----------
    path : str
        Device node (``/dev/video0``).
    card : str
        The kernel's name for it, to notice a different camera on the same node.
    pixel_format : str
        ``MJPG``, ``YUYV`` or another FourCC, or ``auto`` (MJPG where offered).
    size : (int, int)
        Frame ``(width, height)``, pixels.
    buffers : int
        Driver buffers (few: less latency).
    controls : dict
        V4L2 control name -> value for laser and pattern frames.
    texture_controls : dict
        Overrides for the texture (colour) frame.
    latency_s : float or None
        How much the camera's frame times lag the true exposure start, seconds,
        measured by ``triscan devices latency``; None until measured.
    """

    path: str
    card: str = ""
    pixel_format: str = "MJPG"
    size: tuple[int, int] = (1280, 960)
    buffers: int = 2
    controls: dict[str, int] = field(default_factory=dict)
    texture_controls: dict[str, int] = field(default_factory=dict)
    latency_s: float | None = None


@dataclass(frozen=True)
class SerialProfile:
    """The scanner board's port (``/dev/ttyACM0``) and baud rate."""

    port: str
    baudrate: int = 115200


@dataclass(frozen=True)
class ProjectorProfile:
    """The projector's display index and measured latency (s, None until measured)."""

    display: int = 1
    latency_s: float | None = None


@dataclass(frozen=True)
class DeviceProfile:
    """Which devices, and their settings; any part may be absent."""

    camera: CameraProfile | None = None
    serial: SerialProfile | None = None
    projector: ProjectorProfile | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready document."""
        doc: dict[str, Any] = {"format": FORMAT_NAME, "version": FORMAT_VERSION}
        if self.camera:
            c = self.camera
            doc["camera"] = {"path": c.path, "card": c.card, "pixel_format": c.pixel_format,
                             "size": list(c.size), "buffers": c.buffers,
                             "controls": dict(c.controls),
                             "texture_controls": dict(c.texture_controls),
                             "latency_s": c.latency_s}
        if self.serial:
            doc["serial"] = {"port": self.serial.port, "baudrate": self.serial.baudrate}
        if self.projector:
            doc["projector"] = {"display": self.projector.display,
                                "latency_s": self.projector.latency_s}
        return doc

    def save(self, path: str | Path) -> None:
        """Write atomically; InputError naming the file if it cannot be written."""
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
            os.replace(tmp, path)
        except OSError as exc:
            raise InputError(f"cannot write device profile {path}: {exc.strerror}") from None

    @classmethod
    def load(cls, path: str | Path) -> DeviceProfile:
        """Read and validate a profile.

        Raises
        ------
        InputError
            Naming the file and the first missing or wrong field.
        """
        path = Path(path)
        where = f"device profile {path}"
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{where} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read {where}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{where} is not valid JSON (line {exc.lineno}: {exc.msg})") \
                from None
        return cls.from_dict(doc, where)

    @classmethod
    def from_dict(cls, doc: Any, where: str = "device profile") -> DeviceProfile:
        """Validate a profile document (InputError naming the field)."""

        def fail(key: str, why: str) -> None:
            raise InputError(f"{where}: {key}: {why}")

        def get(d: dict, key: str, kind: type | tuple[type, ...], prefix: str,
                default: Any = ...) -> Any:
            if key not in d:
                if default is ...:
                    fail(prefix + key, "missing")
                return default
            v = d[key]
            if (isinstance(v, bool) and kind is not bool) or not isinstance(v, kind):
                fail(prefix + key, f"must be {getattr(kind, '__name__', kind)}")
            return v

        if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
            raise InputError(f"{where}: not a triscan device profile (format "
                             f"{FORMAT_NAME!r} expected)")
        if doc.get("version") != FORMAT_VERSION:
            fail("version", f"{doc.get('version')!r} is not supported (this triscan reads 1)")

        def latency(d: dict, prefix: str) -> float | None:
            v = get(d, "latency_s", (int, float, type(None)), prefix, None)
            if v is not None and not (math.isfinite(v) and 0 <= v < 10):
                fail(prefix + "latency_s", "must be 0 to 10 seconds or null")
            return v

        camera = serial = projector = None
        if doc.get("camera") is not None:
            c = get(doc, "camera", dict, "")
            size = get(c, "size", list, "camera.", [1280, 960])
            if len(size) != 2 or not all(isinstance(s, int) and s > 0 for s in size):
                fail("camera.size", "must be [width, height] in pixels")
            fmt = get(c, "pixel_format", str, "camera.", "MJPG")
            if len(fmt) != 4:
                fail("camera.pixel_format", f"must be a FourCC like MJPG or YUYV, got {fmt!r}")
            controls = {}
            for key in ("controls", "texture_controls"):
                ctl = get(c, key, dict, "camera.", {})
                for name, value in ctl.items():
                    if isinstance(value, bool) or not isinstance(value, int):
                        fail(f"camera.{key}.{name}", "must be an integer")
                controls[key] = dict(ctl)
            buffers = get(c, "buffers", int, "camera.", 2)
            if not 2 <= buffers <= 32:
                fail("camera.buffers", "must be 2 to 32")
            camera = CameraProfile(get(c, "path", str, "camera."), get(c, "card", str,
                                                                          "camera.", ""),
                                   fmt, (size[0], size[1]), buffers, controls["controls"],
                                   controls["texture_controls"], latency(c, "camera."))
        if doc.get("serial") is not None:
            s = get(doc, "serial", dict, "")
            baud = get(s, "baudrate", int, "serial.", 115200)
            if baud <= 0:
                fail("serial.baudrate", "must be positive")
            serial = SerialProfile(get(s, "port", str, "serial."), baud)
        if doc.get("projector") is not None:
            p = get(doc, "projector", dict, "")
            display = get(p, "display", int, "projector.", 1)
            if display < 0:
                fail("projector.display", "must be 0 or more")
            projector = ProjectorProfile(display, latency(p, "projector."))
        return cls(camera, serial, projector)
