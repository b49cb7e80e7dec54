"""Exclusive use of a device: one triscan (or other program) per serial port or camera.

Two programs on one serial port interleave their command lines; two on one
camera fight over its format.  :class:`DeviceLock` is the guard: a lock file
named after the device's real path (so ``/dev/serial/by-id/...`` and
``/dev/ttyACM0`` share one), held with ``flock`` for as long as the device is
open.  The ``flock`` decides who has the device; the PID written into the file
only names the holder in the message the loser gets ("``/dev/ttyACM0`` is in use
by PID 4242 (triscan scan ...)").  The kernel drops a ``flock`` when its
process ends, however it ends, so a file left by a dead process is simply taken
over.

Serial ports are guarded twice: besides the lock file, :func:`exclusive_tty`
sets ``TIOCEXCL`` on the open port, so that programs that know nothing of
triscan's lock files (a serial monitor) cannot open it either.

Lock files live in ``$TRISCAN_LOCK_DIR`` if set, else the first writable of
``/run/lock``, ``/var/lock`` and the temporary folder: folders every user
shares, unlike ``$XDG_RUNTIME_DIR``, so two users of one port see each other.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Self
from urllib.parse import quote

from scanner.errors import DeviceError

try:
    import fcntl
    import termios
except ImportError:  # pragma: no cover - Windows: the OS opens a COM port for one program only
    fcntl = None  # type: ignore[assignment]
    termios = None  # type: ignore[assignment]

__all__ = ["LOCK_DIR_ENV", "DeviceLock", "busy_holder", "exclusive_tty", "guard_port",
           "holder_of", "lock_dir", "lock_path", "release_exclusive_tty", "users_of"]

#: Environment variable naming the folder of the lock files (tests, unusual systems).
LOCK_DIR_ENV = "TRISCAN_LOCK_DIR"
_SHARED_DIRS = ("/run/lock", "/var/lock")
_READ_WAIT_S = 0.2  # how long a loser waits for the winner to write its PID
_ATTEMPTS = 20  # of taking a file that its holder unlinks meanwhile
_COMMAND_CHARS = 60

# Lock files this process holds, by path: opened by ``shared=True`` locks.
_held: dict[str, tuple[int, int]] = {}  # path -> (fd, count)
_held_lock = threading.Lock()


def lock_dir() -> Path:
    """The folder of the lock files (see the module's description)."""
    if env := os.environ.get(LOCK_DIR_ENV):
        return Path(env)
    for folder in _SHARED_DIRS:
        if os.path.isdir(folder) and os.access(folder, os.W_OK | os.X_OK):
            return Path(folder)
    return Path(tempfile.gettempdir())


def lock_path(device: str | os.PathLike[str]) -> Path:
    """The lock file of ``device``, named after its real path (symlinks resolved)."""
    real = os.path.realpath(device)
    name = quote(real.lstrip("/"), safe="")
    if len(name) > 200:  # file names end at 255 bytes
        name = hashlib.sha256(real.encode()).hexdigest()
    return lock_dir() / f"triscan.{name}.lock"


def _command(pid: int | str = "self") -> str:
    """A process's command line, shortened for a message ("" where it cannot be read)."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        args = [a.encode() for a in sys.argv] if pid == "self" else []
    args = [a.decode(errors="replace") for a in args if a]
    if not args:
        return ""
    # One line whatever the arguments hold (``python -c`` code has newlines).
    text = " ".join(" ".join([os.path.basename(args[0]), *args[1:]]).split())
    return text if len(text) <= _COMMAND_CHARS else text[:_COMMAND_CHARS - 3] + "..."


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _parse(text: str) -> tuple[int, str] | None:
    first, _, rest = text.partition("\n")
    if not first.strip().isdigit():
        return None
    return int(first), rest.strip()


def holder_of(path: str | os.PathLike[str]) -> str:
    """Who holds the lock file ``path``: ``"PID 4242 (triscan scan)"`` or ``"another program"``.

    A holder may have won the ``flock`` an instant ago and not yet written its
    PID, so an empty file is read again for up to 0.2 s.
    """
    deadline = time.monotonic() + _READ_WAIT_S
    while True:
        try:
            found = _parse(Path(path).read_text(errors="replace"))
        except OSError:
            found = None
        if found is not None and _alive(found[0]):
            pid, command = found
            command = _command(pid) or command
            return f"PID {pid} ({command})" if command else f"PID {pid}"
        if time.monotonic() >= deadline:
            # A dead PID while the flock is held: a child that inherited the lock.
            return "another program"
        time.sleep(0.02)


def users_of(device: str | os.PathLike[str]) -> list[int]:
    """PIDs of other processes that have ``device`` open (as ``fuser`` finds them).

    Only processes whose ``/proc/PID/fd`` this user may read are found; empty
    where there is no ``/proc``.
    """
    real = os.path.realpath(device)
    found = []
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return []
    for pid in pids:
        if pid == os.getpid():
            continue
        try:
            with os.scandir(f"/proc/{pid}/fd") as fds:
                if any(_link(fd.path) == real for fd in fds):
                    found.append(pid)
        except OSError:  # gone meanwhile, or another user's
            continue
    return found


def _link(path: str) -> str | None:
    try:
        return os.readlink(path)
    except OSError:  # the descriptor was closed meanwhile
        return None


def busy_holder(device: str | os.PathLike[str]) -> str | None:
    """Who else has ``device`` open, ``"PID 4242 (minicom)"``; None where none is found."""
    for pid in users_of(device):
        command = _command(pid)
        return f"PID {pid} ({command})" if command else f"PID {pid}"
    return None


class DeviceLock:
    """The lock file of one device, held until :meth:`release` (or the end of the process).

    Parameters
    ----------
    device : str or os.PathLike
        The device node (``/dev/ttyACM0``, ``/dev/video0``; any path works).
    name : str
        The device in the message of ``error``, e.g. ``"/dev/ttyACM0"`` or
        ``"camera /dev/video0"``.
    error : type of DeviceError
        Raised (with ``"<name> is in use by PID N (COMMAND)"``) when another
        holds the lock.
    shared : bool, optional
        Let other locks of this process share it (counted; the file is
        released with the last).  For devices that allow several opens and
        decide themselves within one process (V4L2 refuses a second stream).

    Raises
    ------
    DeviceError
        ``error``, when another process (or, without ``shared``, another open
        of this process) holds the device.

    Notes
    -----
    Without ``fcntl`` (Windows) the lock does nothing: the OS itself gives a
    COM port to one program only.  A lock file that cannot be created (no
    writable folder) is logged nowhere and guards nothing: the device's own
    exclusivity still applies.
    """

    def __init__(self, device: str | os.PathLike[str], *, name: str,
                 error: type[DeviceError] = DeviceError, shared: bool = False) -> None:
        self._fd: int | None = None
        self.path = str(lock_path(device))
        self.name = name
        self._shared = shared
        if fcntl is None:
            return
        if shared:
            with _held_lock:
                if self.path in _held:
                    fd, count = _held[self.path]
                    _held[self.path] = (fd, count + 1)
                    self._fd = fd
                    return
                self._fd = self._take(error)
                if self._fd is not None:
                    _held[self.path] = (self._fd, 1)
        else:
            self._fd = self._take(error)

    @property
    def held(self) -> bool:
        """True until :meth:`release` (False where no lock file could be made)."""
        return self._fd is not None

    def _take(self, error: type[DeviceError]) -> int | None:
        for _ in range(_ATTEMPTS):
            fd = self._open()
            if fd is None:
                return None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    return None  # a file system without locks: guard nothing
                raise error(f"{self.name} is in use by {holder_of(self.path)}") from None
            # The holder before us unlinks the file on release: if ours is no longer the
            # file at the path, a newcomer may lock the new one, so start again.
            try:
                if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                    self._write(fd)
                    return fd
            except OSError:
                pass
            os.close(fd)
        return None

    def _open(self) -> int | None:
        # O_NOFOLLOW: in a shared folder a symlink planted by another user must not make
        # this process truncate a file of its own.
        flags = os.O_CLOEXEC | os.O_NOFOLLOW
        try:
            return os.open(self.path, flags | os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:  # another user's file: lockable, if not writable
            with contextlib.suppress(OSError):
                return os.open(self.path, flags | os.O_RDONLY)
        except OSError:
            pass
        return None

    @staticmethod
    def _write(fd: int) -> None:
        with contextlib.suppress(OSError):  # a read-only file: the holder stays unnamed
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n{_command()}\n".encode(), 0)

    def release(self) -> None:
        """Give the device free (again: nothing)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._shared:
            with _held_lock:
                _, count = _held.get(self.path, (fd, 1))
                if count > 1:
                    _held[self.path] = (fd, count - 1)
                    return
                _held.pop(self.path, None)
        # Unlinked while still locked, so that no newcomer locks a file about to go.
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        with contextlib.suppress(OSError):
            os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # at interpreter exit; the kernel frees the flock anyway
            pass

    def __repr__(self) -> str:
        return f"<DeviceLock {self.path} {'held' if self.held else 'released'}>"


def exclusive_tty(fd: int) -> None:
    """Refuse every further open of the terminal ``fd`` (``TIOCEXCL``) until released.

    Root may still open it; a descriptor that is no terminal is left alone.
    """
    if termios is not None:
        with contextlib.suppress(OSError):
            fcntl.ioctl(fd, termios.TIOCEXCL)


def release_exclusive_tty(fd: int) -> None:
    """Undo :func:`exclusive_tty` before closing: a pty's other end (simavr) keeps the
    terminal open, and with it the flag, after this process closes its end."""
    if termios is not None:
        with contextlib.suppress(OSError):
            fcntl.ioctl(fd, termios.TIOCNXCL)


def guard_port(port: object, lock: DeviceLock) -> None:
    """Make an open pyserial port exclusive until its ``close()``, which also releases ``lock``.

    Parameters
    ----------
    port : serial.Serial
        Just opened; on POSIX its ``fd`` gets ``TIOCEXCL``.
    lock : DeviceLock
        The port's lock file, released by ``port.close()`` (also when closing fails).

    Notes
    -----
    ``close`` is replaced on the instance, so ``with port:``, an explicit
    ``close()`` and the port's finaliser all release the lock.  A port opened
    again with ``port.open()`` after that is not guarded.
    """
    fd = getattr(port, "fd", None)
    if isinstance(fd, int):
        exclusive_tty(fd)
    close = port.close  # type: ignore[attr-defined]

    def close_and_release() -> None:
        try:
            fd = getattr(port, "fd", None)
            if isinstance(fd, int):
                release_exclusive_tty(fd)
            close()
        finally:
            lock.release()

    port.close = close_and_release  # type: ignore[attr-defined]
