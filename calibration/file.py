"""The versioned calibration file.

One JSON document holds everything the scanner needs to turn pixels into
millimetres: camera intrinsics, the camera's pose relative to the turntable,
and each laser's plane.  It holds no user preferences (those live elsewhere),
only calibration and its quality figures.

Format (version 1)::

    {
      "format": "triscan-calibration",
      "version": 1,
      "units": "mm",
      "created": "2026-12-13T20:00:00+00:00",
      "source": "simulator ground truth",
      "device": {"firmware": "...", "camera": "..."},
      "camera": {
        "image_size": [1280, 960],
        "matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
        "distortion": [k1, k2, p1, p2, k3],
        "reprojection_rms_px": null
      },
      "turntable": {
        "rotation": [[...], [...], [...]],
        "translation": [tx, ty, tz],
        "axis_residual_mm": null
      },
      "lasers": [
        {"name": "left", "output": 0, "normal": [nx, ny, nz], "distance": d,
         "residual_mm": null}
      ]
    }

``turntable.rotation``/``translation`` map turntable-frame points to the camera
frame (``p_cam = R p_table + t``).  Laser planes are given in the camera frame
(``normal . p_cam = distance``), since lasers are fixed to the camera rig.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CalibrationError
from scanner.geometry import CameraModel, Plane, RigidTransform

FORMAT_NAME = "triscan-calibration"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class LaserCalibration:
    """One line laser.

    Parameters
    ----------
    name : str
        ``"left"`` or ``"right"`` (or any label).
    output : int
        Firmware laser output index that switches this laser.
    plane : Plane
        The laser plane in the camera frame, millimetres.
    residual_mm : float or None
        RMS distance of calibration points from the fitted plane, if measured.
    """

    name: str
    output: int
    plane: Plane
    residual_mm: float | None = None


@dataclass(frozen=True)
class Calibration:
    """Everything needed to triangulate: camera, turntable pose, laser planes.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics and distortion.
    table_to_camera : RigidTransform
        Maps turntable-frame points (mm) to the camera frame.
    lasers : tuple of LaserCalibration
        Calibrated lasers.
    source : str
        Where the calibration came from (routine, simulator ground truth).
    created : str
        ISO-8601 time of creation.
    device : dict
        Identity of the devices calibrated (firmware, camera).
    quality : dict
        Further quality figures (reprojection RMS, axis residual).
    """

    camera: CameraModel
    table_to_camera: RigidTransform
    lasers: tuple[LaserCalibration, ...]
    source: str = "unknown"
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    device: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)

    def laser(self, name: str) -> LaserCalibration:
        """The laser called ``name``; :class:`CalibrationError` if there is none."""
        for las in self.lasers:
            if las.name == name:
                return las
        names = ", ".join(las.name for las in self.lasers) or "none"
        raise CalibrationError(f"calibration has no laser named {name!r} (it has: {names})")

    @property
    def camera_center_table(self) -> np.ndarray:
        """The camera centre (3,) in the turntable frame at angle 0, mm."""
        return self.table_to_camera.inverse().translation

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready document (see module docstring)."""
        cam = self.camera
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "units": "mm",
            "created": self.created,
            "source": self.source,
            "device": dict(self.device),
            "camera": {
                "image_size": [cam.width, cam.height],
                "matrix": cam.matrix.tolist(),
                "distortion": cam.distortion.tolist(),
                "reprojection_rms_px": self.quality.get("reprojection_rms_px"),
            },
            "turntable": {
                "rotation": self.table_to_camera.rotation.tolist(),
                "translation": self.table_to_camera.translation.tolist(),
                "axis_residual_mm": self.quality.get("axis_residual_mm"),
            },
            "lasers": [
                {
                    "name": las.name,
                    "output": las.output,
                    "normal": las.plane.normal.tolist(),
                    "distance": las.plane.distance,
                    "residual_mm": las.residual_mm,
                }
                for las in self.lasers
            ],
        }

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON; :class:`CalibrationError` if it cannot be written."""
        path = Path(path)
        try:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
            tmp.replace(path)  # atomic: a crash never leaves half a calibration file
        except OSError as exc:
            raise CalibrationError(f"cannot write calibration file {path}: {exc.strerror}") from exc

    @classmethod
    def from_dict(cls, doc: Any, origin: str = "calibration") -> Calibration:
        """Validate and parse a calibration document.

        Raises
        ------
        CalibrationError
            Naming ``origin`` and the first field that is missing or wrong.
        """
        v = _Validator(origin)
        v.require(isinstance(doc, dict), "", "top level must be a JSON object")
        fmt = v.get(doc, "format", str)
        v.require(fmt == FORMAT_NAME, "format", f"expected {FORMAT_NAME!r}, found {fmt!r}")
        version = v.get(doc, "version", int)
        v.require(
            version == FORMAT_VERSION,
            "version",
            f"version {version} is not supported (this triscan reads version {FORMAT_VERSION})",
        )
        units = v.get(doc, "units", str)
        v.require(units == "mm", "units", f"expected 'mm', found {units!r}")
        cam_doc = v.get(doc, "camera", dict)
        size = v.numbers(cam_doc, "image_size", (2,), "camera.")
        v.require(all(s > 0 and s == int(s) for s in size), "camera.image_size",
                  "must be two positive integers")
        matrix = v.numbers(cam_doc, "matrix", (3, 3), "camera.")
        v.require(matrix[0, 0] > 0 and matrix[1, 1] > 0, "camera.matrix",
                  "focal lengths must be positive")
        v.require(np.allclose(matrix[2], [0, 0, 1]) and matrix[1, 0] == 0, "camera.matrix",
                  "must be upper triangular with last row [0, 0, 1]")
        dist = v.numbers(cam_doc, "distortion", (5,), "camera.")
        camera = CameraModel(matrix, dist, (int(size[0]), int(size[1])))
        tt_doc = v.get(doc, "turntable", dict)
        rot = v.numbers(tt_doc, "rotation", (3, 3), "turntable.")
        v.require(
            np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) and np.linalg.det(rot) > 0,
            "turntable.rotation",
            "is not a rotation matrix",
        )
        trans = v.numbers(tt_doc, "translation", (3,), "turntable.")
        lasers_doc = v.get(doc, "lasers", list)
        v.require(len(lasers_doc) > 0, "lasers", "needs at least one laser")
        lasers = []
        for i, ld in enumerate(lasers_doc):
            pre = f"lasers[{i}]."
            v.require(isinstance(ld, dict), f"lasers[{i}]", "must be an object")
            name = v.get(ld, "name", str, pre)
            output = v.get(ld, "output", int, pre)
            v.require(0 <= output <= 3, pre + "output", f"must be 0..3, found {output}")
            normal = v.numbers(ld, "normal", (3,), pre)
            v.require(abs(np.linalg.norm(normal) - 1.0) < 1e-3, pre + "normal",
                      "must be a unit vector")
            distance = float(v.numbers(ld, "distance", (), pre))
            residual = ld.get("residual_mm")
            lasers.append(LaserCalibration(name, output, Plane(normal, distance), residual))
        names = [las.name for las in lasers]
        v.require(len(set(names)) == len(names), "lasers", f"duplicate laser names {names}")
        quality = {
            "reprojection_rms_px": cam_doc.get("reprojection_rms_px"),
            "axis_residual_mm": tt_doc.get("axis_residual_mm"),
        }
        return cls(
            camera=camera,
            table_to_camera=RigidTransform(rot, trans),
            lasers=tuple(lasers),
            source=str(doc.get("source", "unknown")),
            created=str(doc.get("created", "")),
            device=dict(doc.get("device", {}) or {}),
            quality=quality,
        )

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read and validate a calibration file.

        Raises
        ------
        CalibrationError
            If the file is missing, unreadable, not JSON, or has a missing or wrong field.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"cannot read calibration file {path}: {exc}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(
                f"calibration file {path} is not valid JSON (line {exc.lineno}: {exc.msg})"
            ) from None
        return cls.from_dict(doc, origin=f"calibration file {path}")


class _Validator:
    """Collects the context for one-line messages about a calibration document."""

    def __init__(self, origin: str) -> None:
        self.origin = origin

    def fail(self, where: str, why: str) -> None:
        at = f": {where}" if where else ""
        raise CalibrationError(f"{self.origin}{at}: {why}")

    def require(self, ok: bool, where: str, why: str) -> None:
        if not ok:
            self.fail(where, why)

    def get(self, doc: dict, key: str, kind: type, prefix: str = "") -> Any:
        if key not in doc:
            self.fail(prefix + key, "missing")
        value = doc[key]
        if kind is int and isinstance(value, bool):
            self.fail(prefix + key, "must be an integer")
        if not isinstance(value, kind):
            self.fail(prefix + key, f"must be {kind.__name__}, found {type(value).__name__}")
        return value

    def numbers(self, doc: dict, key: str, shape: tuple[int, ...], prefix: str = "") -> np.ndarray:
        if key not in doc:
            self.fail(prefix + key, "missing")
        try:
            arr = np.asarray(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(prefix + key, "must contain only numbers")
        if arr.shape != shape:
            want = "a number" if shape == () else f"shape {list(shape)}"
            self.fail(prefix + key, f"must be {want}, found shape {list(arr.shape)}")
        if not all(math.isfinite(x) for x in arr.reshape(-1)):
            self.fail(prefix + key, "contains a non-finite number")
        return arr
