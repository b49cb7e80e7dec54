"""Scan sessions: everything a scan captured, on disk as it goes, to resume or re-process.

Layout of a session directory (format ``triscan-session``, version 2; version 1 is
still read)::

    session.json      what was scanned and how: mode, steps, the scan settings, the rig
                      (simulator options or the hardware's devices), the model steps and
                      outputs (:class:`scanner.pipeline.plan.ScanPlan`)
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

A full disk or an I/O error while a step is written stops the scan with one
line naming the steps kept (:class:`~scanner.errors.DiskFull`,
:class:`~scanner.errors.StorageError`): the record being appended is cut back
to the last complete one and that step's frames are removed, so the session
reads as if the step had never begun and ``triscan resume`` continues it once
there is room.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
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

from scanner.errors import BadFile, InputError, TriscanError
from scanner.io import atomic

log = logging.getLogger(__name__)

__all__ = ["FORMAT", "READS_VERSIONS", "VERSION", "Session", "SessionWriter", "read_session"]

FORMAT = "triscan-session"
VERSION = 2
#: Versions this triscan reads; version 1 kept the scan's command line instead of its
#: settings (:mod:`scanner.pipeline.plan` migrates it).
READS_VERSIONS = (1, 2)
_MAGIC = b"TSS1"
_HEADER = struct.Struct("<4sIII")
_MODES = ("laser", "structured")


def _atomic_write(path: Path, data: bytes) -> None:
    # The OSError itself: the writer says what failed in the session's own words.
    atomic.replace_file(path, data, durable=True)


# A folder the user may not write to (or named wrong) is the user's to fix, not the disk's.
_USER_PATH_ERRNOS = frozenset({errno.EACCES, errno.EPERM, errno.ENOENT, errno.ENOTDIR,
                               errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.ELOOP})
# What a failed session creation may have left, removed so the same --session can be retried.
_CREATED = ("steps.log", "session.json", "devices.json", "calibration.json")


def _reason(exc: OSError) -> str:
    """The operating system's text, in a sentence (``no space left on device``)."""
    text = exc.strerror or str(exc)
    return text[:1].lower() + text[1:]


def _kept(steps: set[int]) -> str:
    """``steps 0-17, 20-40 are kept``, ``step 3 is kept`` or ``no step is kept``."""
    if not steps:
        return "no step is kept"
    if len(steps) == 1:
        return f"step {next(iter(steps))} is kept"
    runs: list[list[int]] = []
    for k in sorted(steps):
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    text = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
    return f"steps {text} are kept"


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
        that the user may not write to.
    StorageError
        ``session DIR: REASON while creating it`` (or ``while resuming it``)
        when the disk fails: a :class:`~scanner.errors.DiskFull` for a full
        disk or quota.  A new session's files are removed again, so the same
        folder can be used once there is room.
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
            self._log = atomic.open_for_writing(self.folder / "steps.log", "ab")
            # Where the last complete record ends: a failed append is cut back to it.
            self._end = os.fstat(self._log.fileno()).st_size
        except OSError as exc:
            raise self._open_error(exc, resume) from exc
        # The OSError of a failed append that could not be cut back: later records would
        # follow the damaged one, where the reader never gets to them.
        self._stuck: OSError | None = None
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

    def _open_error(self, exc: OSError, resume: bool) -> TriscanError:
        """The one line for an ``OSError`` while the session is created or opened."""
        if exc.errno in _USER_PATH_ERRNOS:
            return InputError(f"session {self.folder}: cannot write it: {exc.strerror or exc}")
        if not resume:
            self._remove_created()
        when = "while resuming it" if resume else "while creating it"
        return atomic.storage_error(f"session {self.folder}: {_reason(exc)} {when}", exc,
                                    self.folder)

    def _remove_created(self) -> None:
        """Remove what a failed creation wrote, so ``--session`` with the same folder
        does not find it "not empty" once there is room; only when nothing else is there."""
        try:
            names = {n for n in os.listdir(self.folder) if not n.startswith(".tmp-")}
        except OSError:
            return
        if not names <= {*_CREATED, "frames"}:
            return
        for name in _CREATED:
            try:
                (self.folder / name).unlink(missing_ok=True)
            except OSError:
                pass
        try:
            (self.folder / "frames").rmdir()
        except OSError:
            pass

    def record(self, step: int, data: dict[str, np.ndarray],
               frames: dict[str, np.ndarray]) -> None:
        """Append one completed step and flush it to disk before returning.

        Frames are written first, so a step in ``steps.log`` always has its frames.

        Parameters
        ----------
        step : int
            The step's index, 0 to ``steps - 1``.
        data : dict of str to ndarray
            The step's arrays (see the module's description of ``steps.log``).
        frames : dict of str to ndarray
            Raw frames to keep as ``frames/step_NNNNN_NAME.png`` (empty for none).

        Raises
        ------
        DiskFull
            ``session DIR: no space left on device after step N; steps 0-17,
            20-40 are kept`` when the disk or the quota is full.
        StorageError
            The same line with the operating system's reason (``input/output
            error``) for any other failed write.  Either way the session is
            left as it was before this step: its record is cut back out of
            ``steps.log`` and its frames are removed, so resuming scans it again.
        """
        if step in self.done:
            raise ValueError(f"step {step} is already recorded in {self.folder}")
        written: list[Path] = []
        end = self._end
        try:
            if self._stuck is not None:
                raise self._stuck
            if frames:
                import cv2

                for name, image in frames.items():
                    path = self.folder / "frames" / f"step_{step:05d}_{name}.png"
                    ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    if not ok:
                        raise InputError(f"session {self.folder}: cannot encode frame "
                                         f"{path.name}")
                    # A frame is whole or absent (temporary file and rename), never cut short.
                    _atomic_write(path, png.tobytes())
                    written.append(path)
            payload = _npz_bytes(data, self._compress)
            header = _HEADER.pack(_MAGIC, step, len(payload), zlib.crc32(payload))
            self._append(header + payload)
        except BaseException as exc:
            if self._end > end:
                # The record is whole in steps.log (an interrupt after it was written):
                # the step is recorded, frames and all.
                self.done.add(step)
                raise
            # Frames of a step the log does not hold would pass for a recorded step's.
            self._remove(written)
            if isinstance(exc, OSError):
                raise atomic.storage_error(
                    f"session {self.folder}: {_reason(exc)} after step {step}; "
                    f"{_kept(self.done)}", exc, self.folder) from exc
            raise
        self.done.add(step)

    def _append(self, record: bytes) -> None:
        """Append a whole record to ``steps.log`` and ``fsync`` it, or leave the log as it was.

        An interrupt (Ctrl-C, SIGTERM) can land at any moment, also after the last byte
        was written: a record found whole is then kept (and flushed), never cut back.
        """
        try:
            atomic.write_all(self._log, record)
            os.fsync(self._log.fileno())
        except BaseException as exc:
            if not isinstance(exc, OSError) and self._whole(len(record)):
                self._end += len(record)
                with contextlib.suppress(OSError):
                    os.fsync(self._log.fileno())
                raise
            self._cut_back()
            raise
        self._end += len(record)

    def _whole(self, size: int) -> bool:
        """Whether ``steps.log`` holds a whole record of ``size`` bytes after the last one."""
        try:
            return os.fstat(self._log.fileno()).st_size == self._end + size
        except OSError:
            return False

    def _cut_back(self) -> None:
        """Cut ``steps.log`` back to its last complete record after a failed append."""
        try:
            self._log.truncate(self._end)
            os.fsync(self._log.fileno())
        except OSError as exc:
            # The reader stops at the cut record and resume cuts it off; until then no
            # record may follow it.
            log.warning("session %s: could not cut steps.log back to %d bytes: %s",
                        self.folder, self._end, _reason(exc))
            self._stuck = exc

    def _remove(self, paths: list[Path]) -> None:
        for path in paths:
            try:
                path.unlink(missing_ok=True)
            except OSError as exc:
                log.warning("session %s: could not remove %s of a step not recorded: %s",
                            self.folder, path.name, _reason(exc))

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
            raise BadFile(f"session {self.folder}: frame {path.name} is missing or damaged")
        return image


def read_session(folder: str | Path, *, steps: bool = True) -> Session:
    """Read a session: its description and every readable step.

    Parameters
    ----------
    folder : str or Path
        The session directory.
    steps : bool
        Read ``steps.log`` too; False reads only the description (``session.json``),
        which is all a caller needs that only looks at the plan.

    Returns
    -------
    Session
        ``info`` (``session.json``, version 1 or 2), ``records`` (step -> arrays, see
        the README's session format) and ``problems`` (what could not be read).

    Raises
    ------
    InputError
        When the folder, ``session.json`` or ``calibration.json`` is missing;
        :class:`~scanner.errors.BadFile` when ``session.json`` is invalid (naming the
        file and field).  A damaged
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
        raise BadFile(f"{path} is unreadable: {exc}") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise BadFile(f"{path}: not a triscan session (format {FORMAT!r} expected)")
    if info.get("version") not in READS_VERSIONS:
        raise BadFile(f"{path}: version {info.get('version')!r} is not supported "
                         f"(this triscan reads {', '.join(map(str, READS_VERSIONS))})")
    for key, kind in (("mode", str), ("steps", int), ("settings", dict)):
        if not isinstance(info.get(key), kind) or isinstance(info.get(key), bool):
            raise BadFile(f"{path}: field {key} is missing or not a {kind.__name__}")
    if info["mode"] not in _MODES:
        raise BadFile(f"{path}: mode {info['mode']!r} is not one of {', '.join(_MODES)}")
    if not (folder / "calibration.json").is_file():
        raise InputError(f"{where} has no calibration.json")
    session = Session(folder, info)
    if steps:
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
