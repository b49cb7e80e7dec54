"""Scan sessions: everything a scan captured, on disk as it goes, to resume or re-process.

Layout of a session directory (format ``triscan-session``, version 1)::

    session.json      what was scanned and how: mode, steps, settings, the source
                      (simulator parameters or the hardware's port and camera)
    calibration.json  the calibration the scan used (re-processing may use another)
    devices.json      the device profile, for a hardware scan
    steps.log         one record per completed step, appended and flushed (fsync)
                      as the step completes
    frames/           with --keep-frames: step_NNNNN_NAME.png, the raw frames

``steps.log`` is a sequence of records, each a 16-byte header -- the magic
``b"TSS1"``, then little-endian uint32 step index, payload length and CRC-32 of
the payload -- followed by the payload, an ``.npz`` archive of the step's arrays:

* laser scans: ``angle`` (degrees, the table angle the board reported) and,
  per laser name, ``NAME/pixels`` ((N, 2) float64 stripe centres u, v in
  distorted image pixels) and ``NAME/colors`` ((N, 3) uint8 RGB);
* structured scans: ``angle``, ``proj_x`` and ``proj_y`` ((H, W) float32
  projector pixels, NaN where undecoded), ``mask`` ((H, W) bool) and
  ``colour`` ((H, W, 3) uint8 BGR, the white frame).

A crash or a pulled cable at any moment leaves every completed step readable:
a record cut short (the process killed while writing it) is reported with its
step and byte offset, and the records before it are used.
"""

from __future__ import annotations

import datetime
import io
import json
import logging
import os
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import InputError
from scanner.io.atomic import atomic_write

log = logging.getLogger(__name__)

__all__ = ["FORMAT", "VERSION", "Session", "SessionWriter", "read_session"]

FORMAT = "triscan-session"
VERSION = 1
_MAGIC = b"TSS1"
_HEADER = struct.Struct("<4sIII")
_MODES = ("laser", "structured")


def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write(path, data, "session file", durable=True)


def _npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **{k: np.asarray(v)
                                                           for k, v in arrays.items()})
    return buf.getvalue()


class SessionWriter:
    """Creates a session directory, or opens one to append to, and records steps.

    Parameters
    ----------
    folder : str or Path
        The session directory.  It must not exist yet or be empty (a new
        session), unless ``resume`` is True.
    info : dict or None
        ``session.json`` contents for a new session: ``mode`` (``"laser"`` or
        ``"structured"``), ``steps`` and ``settings`` at least; ``source`` and
        anything else is kept as given.  None with ``resume``.
    calibration_json : str or None
        The calibration file's text (new sessions).
    profile_json : str or None
        The device profile's text, if any.
    keep_frames : bool
        Also write each step's raw frames as PNG.
    resume : bool
        Append to an existing session (``triscan resume``).

    Raises
    ------
    InputError
        For a folder that already holds another session (or other files), or
        cannot be written.
    """

    def __init__(self, folder: str | Path, info: dict[str, Any] | None = None, *,
                 calibration_json: str | None = None, profile_json: str | None = None,
                 keep_frames: bool = False, resume: bool = False) -> None:
        self.folder = Path(folder)
        self.keep_frames = keep_frames
        try:
            if resume:
                self.session = read_session(self.folder)
                self.done: set[int] = set(self.session.records)
                self.keep_frames = bool(self.session.info.get("keep_frames", False))
                self._truncate_damaged_tail()
            else:
                if self.folder.exists() and any(self.folder.iterdir()):
                    what = ("holds a session: continue it with `triscan resume "
                            f"{self.folder}`" if (self.folder / "session.json").exists()
                            else "is not empty")
                    raise InputError(f"--session {self.folder} {what}")
                assert info is not None and calibration_json is not None
                if info.get("mode") not in _MODES:
                    raise ValueError(f"session mode must be one of {_MODES}")
                self.folder.mkdir(parents=True, exist_ok=True)
                doc = {"format": FORMAT, "version": VERSION,
                       "created": datetime.datetime.now(datetime.UTC).isoformat(
                           timespec="seconds"),
                       "keep_frames": keep_frames, **info}
                _atomic_write(self.folder / "calibration.json", calibration_json.encode())
                if profile_json is not None:
                    _atomic_write(self.folder / "devices.json", profile_json.encode())
                _atomic_write(self.folder / "session.json",
                              (json.dumps(doc, indent=2) + "\n").encode())
                (self.folder / "steps.log").touch()
                self.done = set()
            if self.keep_frames:
                (self.folder / "frames").mkdir(exist_ok=True)
            self._log = open(self.folder / "steps.log", "ab")
        except OSError as exc:
            raise InputError(f"session {self.folder}: cannot write it: "
                             f"{exc.strerror or exc}") from None
        self._compress = (info or self.session.info).get("mode") == "structured"

    def _truncate_damaged_tail(self) -> None:
        """Cut a record left half-written by a crash, so new records follow good ones."""
        end = self.session.good_bytes
        path = self.folder / "steps.log"
        if path.stat().st_size > end:
            log.warning("session %s: dropping %d damaged bytes at the end of steps.log",
                        self.folder, path.stat().st_size - end)
            with open(path, "r+b") as fh:
                fh.truncate(end)

    def record(self, step: int, data: dict[str, np.ndarray],
               frames: dict[str, np.ndarray]) -> None:
        """Append one completed step and flush it to disk before returning.

        Frames are written first, so a step in ``steps.log`` always has its frames.
        """
        if step in self.done:
            raise ValueError(f"step {step} is already recorded in {self.folder}")
        if frames:
            import cv2

            for name, image in frames.items():
                path = self.folder / "frames" / f"step_{step:05d}_{name}.png"
                ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    raise InputError(f"session {self.folder}: cannot encode frame {path.name}")
                _atomic_write(path, png.tobytes())
        payload = _npz_bytes(data, self._compress)
        header = _HEADER.pack(_MAGIC, step, len(payload), zlib.crc32(payload))
        self._log.write(header + payload)
        self._log.flush()
        os.fsync(self._log.fileno())
        self.done.add(step)

    def close(self) -> None:
        """Close ``steps.log`` (every record is already on disk)."""
        if not self._log.closed:
            self._log.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Session:
    """A session read back from disk.

    Attributes
    ----------
    folder : Path
    info : dict
        ``session.json``.
    records : dict of int to dict of str to ndarray
        The readable steps, by step index.
    problems : list of str
        What could not be read, each naming the file and the step.
    good_bytes : int
        Length of the readable part of ``steps.log``.
    """

    folder: Path
    info: dict[str, Any]
    records: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    good_bytes: int = 0

    @property
    def mode(self) -> str:
        """``"laser"`` or ``"structured"``."""
        return str(self.info["mode"])

    @property
    def steps(self) -> int:
        """Steps the scan was asked for."""
        return int(self.info["steps"])

    @property
    def calibration_path(self) -> Path:
        """The calibration the scan used."""
        return self.folder / "calibration.json"

    def frame(self, step: int, name: str) -> np.ndarray:
        """A kept raw frame (``off``, a laser name, ``colour``, ``pattern_NN``).

        Raises
        ------
        InputError
            If the session kept no frames, or this one is missing or unreadable.
        """
        import cv2

        path = self.folder / "frames" / f"step_{step:05d}_{name}.png"
        if not self.info.get("keep_frames"):
            raise InputError(f"session {self.folder} has no frames (scan with --keep-frames)")
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"session {self.folder}: frame {path.name} is missing or damaged")
        return image


def read_session(folder: str | Path) -> Session:
    """Read a session: its description and every readable step.

    Raises
    ------
    InputError
        When the folder, ``session.json`` or ``calibration.json`` is missing
        or ``session.json`` is invalid (naming the file and field).  A damaged
        ``steps.log`` is not an error: the readable steps are returned and
        :attr:`Session.problems` says what was lost.
    """
    folder = Path(folder)
    where = f"session {folder}"
    if not folder.is_dir():
        raise InputError(f"{where} does not exist")
    path = folder / "session.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{where} has no session.json: not a triscan session") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path} is unreadable: {exc}") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise InputError(f"{path}: not a triscan session (format {FORMAT!r} expected)")
    if info.get("version") != VERSION:
        raise InputError(f"{path}: version {info.get('version')!r} is not supported "
                         f"(this triscan reads {VERSION})")
    for key, kind in (("mode", str), ("steps", int), ("settings", dict)):
        if not isinstance(info.get(key), kind) or isinstance(info.get(key), bool):
            raise InputError(f"{path}: field {key} is missing or not a {kind.__name__}")
    if info["mode"] not in _MODES:
        raise InputError(f"{path}: mode {info['mode']!r} is not one of {', '.join(_MODES)}")
    if not (folder / "calibration.json").is_file():
        raise InputError(f"{where} has no calibration.json")
    session = Session(folder, info)
    _read_steps(session, folder / "steps.log")
    return session


def _read_steps(session: Session, path: Path) -> None:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        session.problems.append(f"{path.name} is missing: no steps recorded")
        return
    pos = 0
    while pos < len(data):
        if len(data) - pos < _HEADER.size:
            session.problems.append(f"{path.name}: a record cut short at byte {pos} "
                                    f"(of {len(data)}); the steps before it are used")
            break
        magic, step, length, crc = _HEADER.unpack_from(data, pos)
        if magic != _MAGIC:
            session.problems.append(f"{path.name}: no record at byte {pos} (damaged); "
                                    "the steps before it are used")
            break
        body = data[pos + _HEADER.size: pos + _HEADER.size + length]
        if len(body) < length:
            session.problems.append(f"{path.name}: step {step} cut short at byte {pos} "
                                    f"({len(body)} of {length} bytes); the steps before it "
                                    "are used")
            break
        if zlib.crc32(body) != crc:
            session.problems.append(f"{path.name}: step {step} at byte {pos} is damaged "
                                    "(checksum); the steps before it are used")
            break
        try:
            with np.load(io.BytesIO(body), allow_pickle=False) as npz:
                record = {k: npz[k] for k in npz.files}
        except (ValueError, OSError, KeyError) as exc:
            session.problems.append(f"{path.name}: step {step} at byte {pos} is unreadable "
                                    f"({exc}); the steps before it are used")
            break
        if step in session.records:
            session.problems.append(f"{path.name}: step {step} recorded twice; the first "
                                    "is used")
        elif step >= session.steps:
            session.problems.append(f"{path.name}: step {step} is beyond the scan's "
                                    f"{session.steps} steps; ignored")
        else:
            session.records[step] = record
        pos += _HEADER.size + length
        session.good_bytes = pos
