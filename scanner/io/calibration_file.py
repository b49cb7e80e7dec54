"""The versioned calibration file.

One JSON document holds everything the scanner needs to turn pixels into
millimetres: camera intrinsics, the camera's pose relative to the turntable,
and each laser's plane.  It holds no user preferences (those live elsewhere),
only calibration and its quality figures.

Format (version 2; version 1, without ``board`` and ``quality``, is still read)::

    {
      "format": "triscan-calibration",
      "version": 2,
      "units": "mm",
      "created": "2026-12-13T20:00:00+00:00",
      "source": "triscan calibrate",
      "device": {"firmware": "...", "camera": "..."},
      "board": {"spec": "chessboard:9x6:15mm", "origin_height_mm": 23.0},
      "quality": {"reprojection_rms_px": 0.05, "axis_residual_px": 0.04, ...},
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
      ],
      "projector": {
        "image_size": [1024, 768], "matrix": [[...], ...], "distortion": [...],
        "rotation": [[...], ...], "translation": [tx, ty, tz],
        "reprojection_rms_px": 0.1
      }
    }

``projector`` (optional; a structured-light rig) maps camera-frame points to
the projector frame (``p_proj = R p_cam + t``); ``lasers`` may then be empty.

``units`` is ``"mm"``, or ``"board squares"`` for a calibration from a board whose
square size was not known (``--board chessboard:13x9``): lengths (translations,
plane distances, the points triangulated with it) are then in squares of that board.

``quality`` holds flat numbers (or null), one per key: the fit figures
(``reprojection_rms_px``, ``axis_residual_px``, ``axis_residual_mm``,
``views_used``, ``table_views_used``, ...) and the standard deviations of the
calibrated parameters, every one under a key starting ``std_`` (null: not
determined), which must not be negative:

* camera: ``std_fx_px``, ``std_fy_px``, ``std_cx_px``, ``std_cy_px`` (pixels),
  ``std_k1``, ``std_k2``, ``std_p1``, ``std_p2``, ``std_k3`` (unitless) and
  ``std_distortion_px`` (the distortion's σ at the image corners, pixels);
* turntable: ``std_axis_direction_deg`` (RMS angle of the axis direction) and
  ``std_axis_point_mm`` (RMS of the table-top centre across the axis);
* each laser NAME: ``std_laser_NAME_normal_deg`` (RMS angle of the normal) and
  ``std_laser_NAME_distance_mm``.
* projector (``triscan calibrate projector``, its joint fit):
  ``std_projector_fx_px`` ... ``std_projector_cy_px``, ``std_projector_k1`` ...
  ``std_projector_p2``, ``std_projector_distortion_px``,
  ``std_projector_rotation_deg`` and ``std_projector_translation`` (the
  camera-to-projector pose: RMS angle, and RMS over the axes in the file's
  units); also ``stereo_rms_px``, both devices' corners together.

Each is a first-order estimate from the fits' residuals; the axis and plane
ones include the camera's uncertainty carried through them (not when the camera
came from an earlier calibration).  Files written before these keys existed
load without them.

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

from scanner.errors import BadCalibrationFile, CalibrationError
from scanner.processing.geometry import CameraModel, Plane, RigidTransform

FORMAT_NAME = "triscan-calibration"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
#: Units a calibration file may be in: millimetres, or squares of a board of unknown size.
UNITS = ("mm", "board squares")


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
class ProjectorCalibration:
    """A projector of a structured-light rig.

    Parameters
    ----------
    model : CameraModel
        Projector intrinsics and distortion (an inverse camera), size in
        projector pixels.
    camera_to_projector : RigidTransform
        Maps camera-frame points (mm) to the projector frame.
    reprojection_rms_px : float or None
        Projector-side reprojection RMS of its calibration, projector pixels.
    """

    model: CameraModel
    camera_to_projector: RigidTransform
    reprojection_rms_px: float | None = None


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
        Quality figures (reprojection RMS, axis residual...) and standard
        deviations (``std_`` keys, see module docstring), numbers or None.
    board : dict
        The board used (``spec``, ``origin_height_mm``); empty when none was.
    projector : ProjectorCalibration or None
        The projector of a structured-light rig.
    units : str
        Unit of every length: ``"mm"``, or ``"board squares"`` (see module docstring).
    """

    camera: CameraModel
    table_to_camera: RigidTransform
    lasers: tuple[LaserCalibration, ...]
    source: str = "unknown"
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    device: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)
    board: dict[str, Any] = field(default_factory=dict)
    projector: ProjectorCalibration | None = None
    units: str = "mm"

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise CalibrationError(f"calibration units must be one of {', '.join(UNITS)}, "
                                   f"not {self.units!r}")

    def laser(self, name: str) -> LaserCalibration:
        """The laser called ``name``; :class:`CalibrationError` if there is none."""
        for las in self.lasers:
            if las.name == name:
                return las
        names = ", ".join(las.name for las in self.lasers) or "none"
        raise CalibrationError(f"calibration has no laser named {name!r} (it has: {names})")

    @property
    def uncertainty(self) -> dict[str, float | None]:
        """The standard deviations among the quality figures (the ``std_`` keys)."""
        return {k: v for k, v in self.quality.items() if k.startswith("std_")}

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
            "units": self.units,
            "created": self.created,
            "source": self.source,
            "device": dict(self.device),
            "board": dict(self.board) or None,
            "quality": {k: _plain(v) for k, v in self.quality.items()},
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
        } | ({} if self.projector is None else {"projector": _projector_doc(self.projector)})

    def to_json(self) -> str:
        """The calibration file's text (JSON)."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON; :class:`CalibrationError` if it cannot be written."""
        path = Path(path)
        try:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(self.to_json())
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
            version in READ_VERSIONS,
            "version",
            f"version {version} is not supported (this triscan reads versions "
            f"{', '.join(map(str, READ_VERSIONS))})",
        )
        units = v.get(doc, "units", str)
        v.require(units in UNITS, "units",
                  f"expected one of {', '.join(map(repr, UNITS))}, found {units!r}")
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
            bool(np.abs(rot).max() <= 1.0 + 1e-6)  # also keeps rot @ rot.T from overflowing
            and np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) and np.linalg.det(rot) > 0,
            "turntable.rotation",
            "is not a rotation matrix",
        )
        trans = v.numbers(tt_doc, "translation", (3,), "turntable.")
        lasers_doc = v.get(doc, "lasers", list)
        projector = None
        if doc.get("projector") is not None:
            pd = v.get(doc, "projector", dict)
            psize = v.numbers(pd, "image_size", (2,), "projector.")
            v.require(all(s > 0 and s == int(s) for s in psize), "projector.image_size",
                      "must be two positive integers")
            pmat = v.numbers(pd, "matrix", (3, 3), "projector.")
            v.require(pmat[0, 0] > 0 and pmat[1, 1] > 0 and np.allclose(pmat[2], [0, 0, 1]),
                      "projector.matrix", "must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], f > 0")
            pdist = v.numbers(pd, "distortion", (5,), "projector.")
            prot = v.numbers(pd, "rotation", (3, 3), "projector.")
            v.require(bool(np.abs(prot).max() <= 1.0 + 1e-6)
                      and np.allclose(prot @ prot.T, np.eye(3), atol=1e-6)
                      and np.linalg.det(prot) > 0,
                      "projector.rotation", "is not a rotation matrix")
            ptrans = v.numbers(pd, "translation", (3,), "projector.")
            prms = v.optional_number(pd, "reprojection_rms_px", "projector.")
            projector = ProjectorCalibration(
                CameraModel(pmat, pdist, (int(psize[0]), int(psize[1]))),
                RigidTransform(prot, ptrans), prms)
        v.require(len(lasers_doc) > 0 or projector is not None, "lasers",
                  "needs at least one laser (or a projector)")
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
            residual = v.optional_number(ld, "residual_mm", pre)
            lasers.append(LaserCalibration(name, output, Plane(normal, distance), residual))
        names = [las.name for las in lasers]
        v.require(len(set(names)) == len(names), "lasers", f"duplicate laser names {names}")
        quality: dict[str, Any] = {
            "reprojection_rms_px": v.optional_number(cam_doc, "reprojection_rms_px", "camera."),
            "axis_residual_mm": v.optional_number(tt_doc, "axis_residual_mm", "turntable."),
        }
        board: dict[str, Any] = {}
        if version >= 2:
            q = doc.get("quality", {})
            v.require(isinstance(q, dict), "quality", "must be an object")
            for key, value in q.items():
                v.require(value is None or (isinstance(value, int | float)
                                            and not isinstance(value, bool)
                                            and math.isfinite(value)),
                          f"quality.{key}", "must be a finite number or null")
                v.require(not (key.startswith("std_") and value is not None and value < 0),
                          f"quality.{key}", f"a standard deviation cannot be negative, "
                          f"found {value}")
            quality.update(q)
            b = doc.get("board")
            if b is not None:
                v.require(isinstance(b, dict), "board", "must be an object or null")
                v.get(b, "spec", str, "board.")
                height = float(v.numbers(b, "origin_height_mm", (), "board."))
                board = {"spec": b["spec"], "origin_height_mm": height}
        device = doc.get("device") or {}
        v.require(isinstance(device, dict), "device", "must be an object or null")
        for key, value in device.items():  # names of the devices used: text
            v.require(isinstance(value, str), f"device.{key}", "must be a string")
        for key in ("source", "created"):
            v.require(isinstance(doc.get(key, ""), str), key, "must be a string")
        return cls(
            camera=camera,
            table_to_camera=RigidTransform(rot, trans),
            lasers=tuple(lasers),
            source=str(doc.get("source", "unknown")),
            created=str(doc.get("created", "")),
            device=dict(device),
            quality=quality,
            board=board,
            projector=projector,
            units=units,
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
            raise BadCalibrationFile(f"cannot read calibration file {path}: {exc}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BadCalibrationFile(
                f"calibration file {path} is not valid JSON (line {exc.lineno}: {exc.msg})"
            ) from None
        return cls.from_dict(doc, origin=f"calibration file {path}")


    def export_opencv(self, path: str | Path) -> None:
        """Write the camera intrinsics as OpenCV FileStorage YAML (or XML/JSON by suffix).

        Keys: ``image_width``, ``image_height``, ``camera_matrix``,
        ``distortion_coefficients`` (k1 k2 p1 p2 k3), ``reprojection_rms_px``,
        and the turntable pose ``table_rotation``/``table_translation`` (mm).

        Raises
        ------
        CalibrationError
            If the file cannot be written.
        """
        export_opencv(self.camera, path, self.quality.get("reprojection_rms_px"),
                      self.table_to_camera)


def export_opencv(camera: CameraModel, path: str | Path, reprojection_rms_px: float | None = None,
                  table_to_camera: RigidTransform | None = None) -> None:
    """Write camera intrinsics (and the turntable pose, if given) as OpenCV FileStorage.

    See :meth:`Calibration.export_opencv` for the keys.

    Raises
    ------
    CalibrationError
        If the file cannot be written.
    """
    import cv2

    path = Path(path)
    if not path.parent.is_dir():
        raise CalibrationError(f"cannot write {path}: folder {path.parent} does not exist")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    except cv2.error as exc:
        raise CalibrationError(f"cannot write {path}: {exc.err}") from None
    if not fs.isOpened():
        raise CalibrationError(f"cannot write {path}")
    try:
        fs.write("image_width", camera.width)
        fs.write("image_height", camera.height)
        fs.write("camera_matrix", camera.matrix)
        fs.write("distortion_coefficients", camera.distortion.reshape(1, 5))
        if reprojection_rms_px is not None:
            fs.write("reprojection_rms_px", float(reprojection_rms_px))
        if table_to_camera is not None:
            fs.write("table_rotation", table_to_camera.rotation)
            fs.write("table_translation", table_to_camera.translation.reshape(3, 1))
    finally:
        fs.release()


def _projector_doc(p: ProjectorCalibration) -> dict[str, Any]:
    return {
        "image_size": [p.model.width, p.model.height],
        "matrix": p.model.matrix.tolist(),
        "distortion": p.model.distortion.tolist(),
        "rotation": p.camera_to_projector.rotation.tolist(),
        "translation": p.camera_to_projector.translation.tolist(),
        "reprojection_rms_px": _plain(p.reprojection_rms_px),
    }


def _plain(value: Any) -> Any:
    """A JSON-ready number (numpy scalars to Python; NaN to null)."""
    if value is None:
        return None
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class _Validator:
    """Collects the context for one-line messages about a calibration document."""

    def __init__(self, origin: str) -> None:
        self.origin = origin

    def fail(self, where: str, why: str) -> None:
        at = f": {where}" if where else ""
        raise BadCalibrationFile(f"{self.origin}{at}: {why}")

    def require(self, ok: bool, where: str, why: str) -> None:
        if not ok:
            self.fail(where, why)

    def optional_number(self, doc: dict, key: str, prefix: str = "") -> float | None:
        """``doc[key]``: a finite number, or None when absent or null."""
        value = doc.get(key)
        self.require(value is None or (isinstance(value, int | float)
                                       and not isinstance(value, bool)
                                       and math.isfinite(value)),
                     prefix + key, "must be a finite number or null")
        return None if value is None else float(value)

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
