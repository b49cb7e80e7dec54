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
