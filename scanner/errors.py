"""The exceptions triscan raises.

Every exception's ``str()`` is one line a user can act on: it names the thing
that is wrong (port, file, frame, command).  The command-line interface prints
that line and exits non-zero; it never shows a traceback for these.
"""

from __future__ import annotations


class TriscanError(Exception):
    """Base class of every error triscan raises on purpose.

    Raised directly only for a user mistake that fits no subclass.
    """


class InputError(TriscanError):
    """Raised when a file or option given by the user is missing, unreadable or invalid.

    Examples: an object mesh that does not exist or has no triangles, a step
    count of zero, an unknown laser name.
    """


class CalibrationError(TriscanError):
    """Raised when a calibration file is missing, unreadable, of an unknown
    version, or has a missing or wrong field (the message names the file and
    the field), and when a calibration cannot be done: the board not found in
    enough views, a laser not seen, a fit whose residual is too large (the
    message names the step and says why)."""


class DeviceError(TriscanError):
    """Base class of failures of the scanner's hardware (or its simulator)."""


class PortError(DeviceError):
    """Raised when a serial port cannot be opened (absent, busy, no permission)
    or is lost while in use (cable pulled)."""


class DeviceTimeout(DeviceError):
    """Raised when a device does not answer within its deadline.

    The message names the command, the port and the time waited.  A short
    read is treated as this error, never returned as data.
    """

    def __init__(self, command: str, port: str, waited_s: float, detail: str = "") -> None:
        self.command = command
        self.port = port
        self.waited_s = waited_s
        extra = f" ({detail})" if detail else ""
        super().__init__(
            f"no reply to {command!r} from {port} after {waited_s:.2f} s{extra}"
        )


class FirmwareError(DeviceError):
    """Raised when the firmware answers a command with ``error: <reason>``."""

    def __init__(self, command: str, port: str, reason: str) -> None:
        self.command = command
        self.port = port
        self.reason = reason
        super().__init__(f"firmware on {port} rejected {command!r}: {reason}")


class ProtocolError(DeviceError):
    """Raised when a device answers something the protocol does not allow, or
    identifies as a firmware or protocol version this host does not support."""


class CameraError(DeviceError):
    """Raised when a camera cannot be opened, delivers no frame within its
    deadline, delivers a frame of the wrong size, or is disconnected."""


# Camera failures a program tells apart (doctor and the UI choose the fix by type).


class CameraNotFound(CameraError):
    """Raised when the camera node does not exist (unplugged, wrong ``--video``)."""


class CameraPermission(CameraError):
    """Raised when the camera node exists but may not be opened (not in the ``video`` group)."""


class CameraBusy(CameraError):
    """Raised when another program holds the camera."""


class CameraGone(CameraError):
    """Raised when the camera disappears while in use (cable pulled, driver reset)."""


class CameraFormatUnavailable(CameraError):
    """Raised when the camera cannot deliver the pixel format or frame size asked for
    (the message names both and what the camera offers).

    ``pixel_format`` and ``size`` are what was asked (None where nothing in
    particular was); ``offered`` maps each FourCC the camera offers to its
    ``(width, height)`` sizes, largest first (None where the camera was not asked).
    """

    def __init__(self, message: str, *, pixel_format: str | None = None,
                 size: tuple[int, int] | None = None,
                 offered: dict[str, list[tuple[int, int]]] | None = None) -> None:
        self.pixel_format = pixel_format
        self.size = size
        self.offered = offered
        super().__init__(message)


class CameraControlMissing(CameraError):
    """Raised when a camera control does not exist on the camera, or a value is outside
    its range (the message lists what the camera has)."""


class CameraFrameTimeout(CameraError):
    """Raised when no fresh frame arrives within the deadline."""


# Serial board failures a program tells apart.


class PortNotFound(PortError):
    """Raised when the serial port does not exist (board unplugged, wrong ``--port``)."""


class PortPermission(PortError):
    """Raised when the serial port may not be opened (not in the ``dialout`` group)."""


class PortBusy(PortError):
    """Raised when another program holds the serial port (ModemManager, a serial monitor)."""


class PortGone(PortError):
    """Raised when the serial port is lost while in use (cable pulled)."""


class BoardRestarted(DeviceError):
    """Raised when the board restarted by itself while in use (reset button, power dip,
    watchdog): its position is 0 again, so the table's angle is lost."""


class NoTriscanFirmware(ProtocolError):
    """Raised when something answers on the port but not triscan's firmware (GRBL from
    Horus, Marlin, another sketch); ``firmware`` names it when it could be recognised."""

    def __init__(self, message: str, firmware: str | None = None) -> None:
        self.firmware = firmware
        super().__init__(message)


class WrongBaud(ProtocolError):
    """Raised when the port answers only with bytes that fit no line at this baud rate
    (the board runs at another one)."""


# Files.


class BadFile(InputError):
    """Raised when a file exists but is not what it should be: unreadable, of another
    format, of an unknown version, or damaged; the message names the file and, where
    one is to blame, the field or byte."""


class StorageError(TriscanError):
    """Raised when writing to disk fails (full disk, I/O error, read-only filesystem).

    ``path`` is what was being written; ``errno`` the operating system's error number.
    """

    def __init__(self, message: str, path: object = None, errno: int | None = None) -> None:
        self.path = path
        self.errno = errno
        super().__init__(message)


class DiskFull(StorageError):
    """Raised when the disk (or quota) is full while writing."""




class NotACaptureDevice(CameraError):
    """Raised when the node opens but is not a video capture device triscan can stream
    from (a metadata node, ``/dev/null``, a device without memory-mapped streaming)."""


class ProjectorError(DeviceError):
    """Raised when a projector cannot show a pattern (display gone, window closed), or is
    given a pattern of the wrong size or type (the message names the projector)."""


class ProjectorGone(ProjectorError):
    """Raised when the projector's display disappears while in use (cable pulled, the
    window closed by the desktop)."""


class BadCalibrationFile(CalibrationError, BadFile):
    """Raised when a calibration file exists but is unreadable, not JSON, of an unknown
    version or has a missing or wrong field (the message names the file and the field)."""
