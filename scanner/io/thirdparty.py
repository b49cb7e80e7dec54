"""Calibration data of other programs' rigs: OpenCV YAML intrinsics, a plane as ``a b c d``,
a turntable axis as a point and a direction.

* :func:`read_opencv_intrinsics` reads an OpenCV FileStorage file (YAML, XML or
  JSON; what ``cv2.FileStorage`` writes, what :func:`scanner.io.calibration_file.
  export_opencv` writes, and ROS ``camera_info`` YAML with ``{rows, cols, data}``
  matrices).  Common key names are accepted (``camera_matrix``, ``K``,
  ``cameraMatrix``, ...).
* :func:`parse_plane` reads ``"a b c d"``: the plane ``a x + b y + c z = d``
  in the camera frame, mm (triscan's ``normal . p = distance``; a plane written
  ``a x + b y + c z + d = 0`` has the opposite sign of ``d``).
  :func:`format_plane` writes it back.
* :func:`list_frames` and :func:`read_frame`: a folder of frames in natural
  name order (``scan_2`` before ``scan_10``), each read as a colour image.
* :func:`parse_axis` reads ``"px py pz dx dy dz"`` and :func:`table_from_axis`
  makes the turntable frame of it (origin at the point, +z along the direction).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from scanner.errors import InputError
from scanner.processing.geometry import CameraModel, Plane, RigidTransform

__all__ = ["IMAGE_SUFFIXES", "format_plane", "list_frames", "natural_key", "parse_axis",
           "parse_numbers", "parse_plane", "read_frame", "read_opencv_intrinsics",
           "table_from_axis"]

#: File suffixes read as frames when no ``--frames`` pattern is given.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")

_MATRIX_KEYS = ("camera_matrix", "cameraMatrix", "CameraMatrix", "Camera_Matrix", "K",
                "intrinsic_matrix", "intrinsics", "intrinsic", "M", "mtx", "camera_intrinsics")
_DIST_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion",
              "Distortion_Coefficients", "dist_coeff", "D", "dist", "distortion_coeffs")
_SIZE_KEYS = (("image_width", "image_height"), ("width", "height"), ("imageWidth", "imageHeight"),
              ("img_width", "img_height"))
_SIZE_PAIR_KEYS = ("image_size", "imageSize", "resolution", "size")


def parse_numbers(text: str, count: int, what: str) -> np.ndarray:
    """``count`` finite numbers from ``text`` (spaces and/or commas between them).

    Raises
    ------
    InputError
        Naming ``what`` when there are not exactly ``count`` finite numbers.
    """
    parts = [p for p in re.split(r"[\s,;]+", str(text).strip()) if p]
    try:
        values = np.array([float(p) for p in parts], np.float64)
    except ValueError:
        raise InputError(f"{what}: expected {count} numbers, got {text!r}") from None
    if values.size != count:
        raise InputError(f"{what}: expected {count} numbers, got {values.size} in {text!r}")
    if not np.all(np.isfinite(values)):
        raise InputError(f"{what}: numbers must be finite, got {text!r}")
    return values


def parse_plane(text: str) -> Plane:
    """The plane ``a x + b y + c z = d`` (camera frame, mm) from ``"a b c d"`` or a file of it.

    Parameters
    ----------
    text : str
        Four numbers, or the path of a text file whose first non-comment line
        holds them (what ``triscan calibrate laser --out plane.txt`` writes).

    Returns
    -------
    Plane
        Unit normal ``(a, b, c) / |(a, b, c)|`` and distance ``d / |(a, b, c)|``, mm.

    Raises
    ------
    InputError
        If it is not 4 finite numbers or the normal is zero.
    """
    source = "--plane"
    path = Path(str(text))
    if not re.fullmatch(r"[\s,;0-9eE.+-]*", str(text)) and path.is_file():
        try:
            lines = [ln.split("#", 1)[0].strip() for ln in path.read_text().splitlines()]
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"--plane {path}: cannot read it ({exc})") from None
        lines = [ln for ln in lines if ln]
        if not lines:
            raise InputError(f"--plane {path}: the file holds no 'a b c d' line")
        text, source = lines[0], f"--plane {path}"
    values = parse_numbers(text, 4, f"{source} (a b c d: a x + b y + c z = d, mm)")
    if float(np.linalg.norm(values[:3])) < 1e-12:
        raise InputError(f"{source}: the normal (a, b, c) is zero")
    return Plane(values[:3], float(values[3]))


def format_plane(plane: Plane) -> str:
    """``"a b c d"`` (unit normal, mm) of a plane, as :func:`parse_plane` reads it."""
    n = plane.normal
    return f"{n[0]:.9f} {n[1]:.9f} {n[2]:.9f} {plane.distance:.6f}"


def parse_axis(text: str) -> tuple[np.ndarray, np.ndarray]:
    """A turntable axis from ``"px py pz dx dy dz"`` (camera frame, mm).

    Returns
    -------
    point : (3,) array
        A point of the axis, mm: where it meets the table top (heights are
        measured from it).
    direction : (3,) array
        Unit direction, up from the table (toward the object's top).

    Raises
    ------
    InputError
        If it is not 6 finite numbers or the direction is zero.
    """
    values = parse_numbers(text, 6, "--axis (px py pz dx dy dz, camera frame, mm)")
    norm = float(np.linalg.norm(values[3:]))
    if norm < 1e-12:
        raise InputError("--axis: the direction (dx, dy, dz) is zero")
    return values[:3], values[3:] / norm


def table_from_axis(point: np.ndarray, direction: np.ndarray) -> RigidTransform:
    """The turntable frame of an axis: turntable -> camera.

    Parameters
    ----------
    point : (3,) array
        Origin (the table-top centre), camera frame, mm.
    direction : (3,) array
        Turntable +z (up), camera frame.

    Returns
    -------
    RigidTransform
        ``p_cam = R p_table + t``; turntable x is the camera's x made
        perpendicular to the axis (camera y when the axis is along camera x).
    """
    z = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * (z @ ref)
    x /= np.linalg.norm(x)
    return RigidTransform(np.stack([x, np.cross(z, x), z], axis=1), np.asarray(point, np.float64))


def _matrix(node: object) -> np.ndarray | None:
    """A FileStorage node as a float array: an OpenCV matrix, a sequence, or ROS {data}."""
    if node is None or node.empty():  # type: ignore[attr-defined]
        return None
    if node.isMap():  # type: ignore[attr-defined]
        data = node.getNode("data")  # type: ignore[attr-defined]
        if data.empty():
            mat = node.mat()  # type: ignore[attr-defined]
            return None if mat is None else np.asarray(mat, np.float64)
        return _matrix(data)
    if node.isSeq():  # type: ignore[attr-defined]
        out = []
        for i in range(node.size()):  # type: ignore[attr-defined]
            sub = _matrix(node.at(i))  # type: ignore[attr-defined]
            if sub is None:
                return None
            out.append(sub.reshape(-1))
        return np.concatenate(out) if out else None
    if node.isReal() or node.isInt():  # type: ignore[attr-defined]
        return np.array([node.real()], np.float64)  # type: ignore[attr-defined]
    mat = node.mat()  # type: ignore[attr-defined]
    return None if mat is None else np.asarray(mat, np.float64)


def _first(fs: object, keys: tuple[str, ...]) -> tuple[str, object] | None:
    for key in keys:
        node = fs.getNode(key)  # type: ignore[attr-defined]
        if not node.empty():
            return key, node
    return None


def read_opencv_intrinsics(path: str | Path,
                           image_size: tuple[int, int] | None = None) -> CameraModel:
    """Camera intrinsics from an OpenCV FileStorage file (YAML, XML or JSON).

    Parameters
    ----------
    path : str or Path
        The file.  Keys: a 3x3 camera matrix (``camera_matrix``, ``K``,
        ``cameraMatrix``, ...), distortion coefficients (``distortion_coefficients``,
        ``D``, ``dist_coeffs``, ...; 4 or 5, or more when the rest are 0) and the
        image size (``image_width``/``image_height``, ``width``/``height`` or
        ``image_size: [w, h]``).
    image_size : (width, height), optional
        Image size in pixels when the file has none (e.g. the frames' size).

    Returns
    -------
    CameraModel
        Matrix in pixels, distortion ``(k1, k2, p1, p2, k3)``, size.

    Raises
    ------
    InputError
        One line naming the file and the missing or bad field.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"intrinsics file {path} does not exist")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a parse error comes as either
        cause = exc.__cause__ or exc.__context__ or exc
        msg = " ".join(str(getattr(cause, "err", None) or cause).split())
        raise InputError(f"intrinsics file {path} is not OpenCV FileStorage YAML/XML/JSON: "
                         f"{msg[:160]}") from None
    if not fs.isOpened():
        raise InputError(f"intrinsics file {path} cannot be read as OpenCV FileStorage")
    try:
        found = _first(fs, _MATRIX_KEYS)
        if found is None:
            raise InputError(f"intrinsics file {path}: no camera matrix (keys tried: "
                             f"{', '.join(_MATRIX_KEYS[:4])}, ...)")
        key, node = found
        m = _matrix(node)
        if m is None or m.size != 9 or not np.all(np.isfinite(m)):
            raise InputError(f"intrinsics file {path}: {key} must be 9 finite numbers (3x3)")
        m = m.reshape(3, 3)
        if not (m[0, 0] > 0 and m[1, 1] > 0 and np.allclose(m[2], [0, 0, 1]) and m[1, 0] == 0):
            raise InputError(f"intrinsics file {path}: {key} must be [[fx, s, cx], [0, fy, cy], "
                             "[0, 0, 1]] with fx, fy > 0")
        dist = np.zeros(5)
        found = _first(fs, _DIST_KEYS)
        if found is not None:
            dkey, dnode = found
            d = _matrix(dnode)
            if d is None or not np.all(np.isfinite(d)) or d.size < 4:
                raise InputError(f"intrinsics file {path}: {dkey} must be 4 or more finite "
                                 "numbers (k1 k2 p1 p2 [k3 ...])")
            d = d.reshape(-1)
            if d.size > 5 and np.any(d[5:] != 0):
                raise InputError(f"intrinsics file {path}: {dkey} has {d.size} coefficients; "
                                 "only k1 k2 p1 p2 k3 are supported (the rest must be 0)")
            dist[:min(5, d.size)] = d[:5]
        size = _size(fs, path)
    finally:
        fs.release()
    if size is None:
        if image_size is None:
            raise InputError(f"intrinsics file {path}: no image size (image_width and "
                             "image_height)")
        size = (int(image_size[0]), int(image_size[1]))
    return CameraModel(m, dist, size)


def _size(fs: object, path: Path) -> tuple[int, int] | None:
    for wk, hk in _SIZE_KEYS:
        wn, hn = fs.getNode(wk), fs.getNode(hk)  # type: ignore[attr-defined]
        if not wn.empty() and not hn.empty():
            w, h = wn.real(), hn.real()
            return _checked_size(w, h, f"{wk}/{hk}", path)
    found = _first(fs, _SIZE_PAIR_KEYS)
    if found is not None:
        key, node = found
        v = _matrix(node)
        if v is None or v.size != 2:
            raise InputError(f"intrinsics file {path}: {key} must be [width, height]")
        return _checked_size(v[0], v[1], key, path)
    return None


def _checked_size(w: float, h: float, key: str, path: Path) -> tuple[int, int]:
    if not (math.isfinite(w) and math.isfinite(h) and w >= 1 and h >= 1 and w == int(w)
            and h == int(h)):
        raise InputError(f"intrinsics file {path}: {key} must be positive whole pixels, "
                         f"got {w:g} x {h:g}")
    return int(w), int(h)


def natural_key(name: str) -> tuple:
    """Sort key comparing runs of digits as numbers: ``img2`` < ``img10``."""
    parts = re.split(r"(\d+)", name.lower())
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in parts)


def list_frames(folder: Path, pattern: str | None, exclude: tuple[Path, ...] = ()) -> list[Path]:
    """The frame files of ``folder`` in natural name order.

    Raises
    ------
    InputError
        If the folder does not exist or holds no matching image.
    """
    if not folder.exists():
        raise InputError(f"frame folder {folder} does not exist")
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder (give the folder of the frames)")
    skip = {p.resolve() for p in exclude}
    if pattern:
        files = [p for p in folder.glob(pattern) if p.is_file()]
    else:
        files = [p for p in folder.iterdir()
                 if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    files = [p for p in files if p.resolve() not in skip]
    if not files:
        what = f"matching {pattern!r}" if pattern else f"({', '.join(IMAGE_SUFFIXES[:4])}, ...)"
        raise InputError(f"no frames {what} in {folder}")
    return sorted(files, key=lambda p: natural_key(p.name))


def read_frame(path: Path) -> np.ndarray:
    """A colour frame (H, W, 3) uint8/uint16 BGR; :class:`InputError` naming the file if not."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read frame {path} as an image")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"frame {path} is not a colour image (shape {img.shape}); finding the "
                         "laser by its colour needs colour frames")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"frame {path} has {img.dtype} pixels (need 8 or 16 bits)")
    return img
