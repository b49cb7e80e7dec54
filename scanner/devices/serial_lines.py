"""The line layer of serial protocol 1 (``firmware/PROTOCOL.md``): framing, replies, the port.

Below :class:`scanner.devices.controller.Controller`, which gives commands their
meaning, this module knows only lines: how a command is framed
(``N<number> <command>*<checksum>``), which received lines are replies
(``ok [data]``, ``error: <reason>``) and which are comments or noise, and how a
pyserial port is opened and read with deadlines.  A failure of the port is a
typed :class:`~scanner.errors.PortError` here (not found, no permission, busy,
lost), so callers choose what to tell the user by type.

:class:`LineLink` can keep everything it reads while a board is being
identified, so that a board that never gives a protocol-1 reply is reported by
what it did say: another firmware's banner (:func:`other_firmware` names GRBL,
Marlin, ...) or bytes that form no line at all (a wrong baud rate).
"""

from __future__ import annotations

import errno
import logging
import os
import re
import termios
import time

import serial

from scanner.devices.locks import DeviceLock, busy_holder, guard_port
from scanner.devices.plugins import register_serial_url_handlers
from scanner.errors import (
    DeviceError,
    DeviceTimeout,
    FirmwareError,
    NoTriscanFirmware,
    PortBusy,
    PortError,
    PortGone,
    PortNotFound,
    PortPermission,
    WrongBaud,
)

__all__ = ["FRAME_OVERHEAD", "MAX_LINE", "MAX_LINE_NUMBER", "RX_LIMIT", "TRANSIT_ERRORS",
           "LineLink", "checksum", "expected_line", "format_number", "frame", "noise_bytes",
           "open_port", "open_reason", "other_firmware", "parse_fields", "parse_reply",
           "text_lines"]

log = logging.getLogger(__name__)

MAX_LINE = 64  # bytes per line without the newline (PROTOCOL.md)
MAX_LINE_NUMBER = 999_999_999
FRAME_OVERHEAD = len(f"N{MAX_LINE_NUMBER} ") + len("*255")
RX_LIMIT = 4096  # a longer run of bytes without a newline is noise
#: Reasons meaning the line reached the firmware damaged and was not executed: a resend is safe.
TRANSIT_ERRORS = frozenset({"checksum", "line too long"})
_HEARD_LIMIT = 4096  # bytes kept while listening; a banner is far shorter
# Bytes heard without one line of text that mean a wrong baud rate rather than a stray
# byte of a board powering up.
_GARBAGE_BYTES = 4

# Leftmost position from which the rest of the line is a whole reply.  Garbage
# before a reply on the same line is skipped because "ok" must be followed by a
# space or the end of the line.
_REPLY_RE = re.compile(r"(?:ok(?: (?P<data>.*))?|error: (?P<reason>.*))$")
_EXPECTED_RE = re.compile(r"line number expected (\d+)")

#: Words in what a board said -> the firmware that talks like that.
_OTHER_FIRMWARE = (("grbl", "GRBL"), ("marlin", "Marlin"), ("echo:", "Marlin"),
                   ("fabscan", "FabScanPi"), ("horus", "Horus"))


def checksum(text: str) -> int:
    """XOR of the bytes of ``text`` (ASCII), 0 to 255, as PROTOCOL.md section 2.3 defines it."""
    value = 0
    for byte in text.encode("ascii"):
        value ^= byte
    return value


def frame(cmd: str, number: int | None) -> str:
    """The line sent for ``cmd``: ``N<number> <cmd>*<checksum>\\n``, or ``cmd\\n`` unnumbered."""
    if number is None:
        return cmd + "\n"
    body = f"N{number} {cmd}"
    return f"{body}*{checksum(body)}\n"


def parse_reply(raw: bytes) -> tuple[bool, str] | None:
    """A received line as ``(True, data)`` for ``ok``, ``(False, reason)`` for ``error:``.

    Parameters
    ----------
    raw : bytes
        One line without its newline; noise before the reply is skipped.

    Returns
    -------
    tuple of (bool, str) or None
        None for a comment (``#`` first) or a line that holds no reply.
    """
    if raw.startswith(b"#"):  # comments start exactly at the start of a line
        return None
    text = "".join(c for c in raw.decode("latin-1") if " " <= c <= "~")
    match = _REPLY_RE.search(text)
    if match is None:
        return None
    if match.group("reason") is not None:
        return False, match.group("reason").strip()
    return True, (match.group("data") or "").strip()


def expected_line(reason: str) -> int | None:
    """The line number in ``line number expected N`` (the firmware lost count), else None."""
    match = _EXPECTED_RE.fullmatch(reason)
    return int(match.group(1)) if match else None


def format_number(value: float) -> str:
    """Decimal notation without exponent, as the firmware parses it (``1e-7`` -> ``"0"``)."""
    text = f"{value:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def parse_fields(data: str) -> dict[str, str]:
    """``key=value key=value`` reply data as a dict (tokens without ``=`` are left out)."""
    out: dict[str, str] = {}
    for token in data.split():
        key, sep, value = token.partition("=")
        if sep:
            out[key] = value
    return out


def text_lines(data: bytes, width: int = 60) -> list[str]:
    """The lines of text among bytes read from a port, each once, at most ``width`` characters.

    Comments (``#``) and runs of bytes that are not mostly printable (a wrong
    baud rate's garbage) are left out.
    """
    out: list[str] = []
    for raw in data.decode("latin-1").split("\n"):
        line = raw.strip("\r\0 \t")
        printable = sum(" " <= c <= "~" for c in line)
        if len(line) >= 2 and printable >= 0.9 * len(line) and not line.startswith("#") \
                and line[:width] not in out:
            out.append(line[:width])
    return out


def noise_bytes(data: bytes) -> int:
    """How many of ``data`` are neither whitespace nor NUL (the bytes that carried something)."""
    return len(data.translate(None, b" \t\r\n\0"))


def other_firmware(lines: list[str]) -> str | None:
    """The firmware (``"GRBL"``, ``"Marlin"``, ...) that says lines like these, or None."""
    text = " ".join(lines).lower()
    return next((name for key, name in _OTHER_FIRMWARE if key in text), None)


#: errno of a failed open -> the error class and a hint.
_OPEN_ERRORS: dict[int, tuple[type[PortError], str]] = {
    errno.ENOENT: (PortNotFound, "is the scanner plugged in and the port name right?"),
    errno.ENODEV: (PortNotFound, "is the scanner plugged in and the port name right?"),
    errno.ENXIO: (PortNotFound, "is the scanner plugged in and the port name right?"),
    errno.EACCES: (PortPermission, "on Linux, add your user to the 'dialout' group and log "
                                   "in again"),
    errno.EPERM: (PortPermission, "on Linux, add your user to the 'dialout' group and log "
                                  "in again"),
    errno.EBUSY: (PortBusy, "another program is using the port"),
    errno.EAGAIN: (PortBusy, "another program is using the port"),  # the exclusive lock
}


def open_reason(exc: BaseException) -> str:
    """A one-line reason why a port did not open, with a hint where one helps.

    Parameters
    ----------
    exc : BaseException
        What pyserial raised (its ``errno`` decides the hint).

    Returns
    -------
    str
        ``"Permission denied (on Linux, add your user to ...)"`` or the error's own words.
    """
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code in _OPEN_ERRORS:
        return f"{os.strerror(code)} ({_OPEN_ERRORS[code][1]})"
    return " ".join(str(exc).split()) or type(exc).__name__


def open_port(port: str, baudrate: int, timeout: float) -> serial.SerialBase:
    """Open a serial port or pyserial URL (``sim://``) for this process alone.

    A device is locked (:class:`~scanner.devices.locks.DeviceLock` and
    ``TIOCEXCL``) until the returned port's ``close()``.

    Parameters
    ----------
    port : str
        Device name (``/dev/ttyACM0``, ``COM3``) or URL.
    baudrate : int
        Bits per second.
    timeout : float
        Read timeout of the port, seconds.

    Returns
    -------
    serial.SerialBase
        The open port.

    Raises
    ------
    PortNotFound
        The port does not exist.
    PortPermission
        This user may not open it.
    PortBusy
        Another program (or another open in this process) holds it: the
        message is ``"<port> is in use by PID N (COMMAND)"``, or says that
        another program is using the port where the PID cannot be known.
    PortError
        Anything else (a bad URL, a baud rate the port refuses); every message
        is one line naming the port.
    """
    register_serial_url_handlers()  # plugin schemes such as sim://
    # A device node (a pty too) is taken with its lock file first, which names the PID of
    # a triscan already using it; URLs (sim://) are no devices and have nothing to lock.
    lock = DeviceLock(port, name=port, error=PortBusy) \
        if "://" not in port and os.path.exists(port) else None
    try:
        ser = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        if lock is not None:
            lock.release()
        code = getattr(exc, "errno", None)
        kind = _OPEN_ERRORS[code][0] if isinstance(code, int) and code in _OPEN_ERRORS \
            else PortError
        # Held by a program without triscan's lock file: named where /proc shows it.
        if kind is PortBusy and (holder := busy_holder(port)):
            raise PortBusy(f"{port} is in use by {holder}") from exc
        raise kind(f"cannot open serial port {port}: {open_reason(exc)}") from exc
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    if lock is not None:
        guard_port(ser, lock)
    return ser


class LineLink:
    """Numbered command lines to an open pyserial port and their replies, with deadlines.

    Parameters
    ----------
    ser : serial.SerialBase
        The open port; its ``timeout`` is changed while reading.
    name : str
        The port's name in messages.
    line_numbers : bool
        Number and checksum every line (else a lost reply is never resent).

    Attributes
    ----------
    answering : bool
        False after a command got no reply, until the board answers again.

    Notes
    -----
    Not thread-safe: the controller serialises exchanges.  Every failure of
    the port raises :class:`~scanner.errors.PortGone` naming it.
    """

    def __init__(self, ser: serial.SerialBase, name: str, *, line_numbers: bool = True) -> None:
        self.ser = ser
        self.name = name
        self.line_numbers = line_numbers
        self.answering = True
        self._number = 1  # of the next line sent
        self._rx = bytearray()
        self._heard = bytearray()
        self._listening = False
        #: Set when the firmware was seen to restart by itself (cleared by its reader).
        self.restarted = False

    # ------------------------------------------------------------------ what was heard

    def listen(self, on: bool = True) -> None:
        """Start (forgetting what was kept) or stop keeping every byte read."""
        if on:
            self._heard.clear()
        self._listening = on

    @property
    def heard(self) -> bytes:
        """The bytes read since :meth:`listen` (the first 4096)."""
        return bytes(self._heard)

    # ------------------------------------------------------------------ lines

    def write(self, data: bytes) -> None:
        """Send bytes; PortGone if the port fails."""
        try:
            self.ser.write(data)
        except (serial.SerialException, OSError, termios.error) as exc:
            raise self._lost(exc) from exc

    def discard_input(self) -> None:
        """Drop what has arrived and not been read (late replies of an earlier attempt)."""
        self._rx.clear()
        try:
            self.ser.reset_input_buffer()
        except (serial.SerialException, OSError, termios.error) as exc:
            raise self._lost(exc) from exc

    def read_line(self, deadline: float) -> bytes | None:
        """The next line without its newline, or None at ``deadline`` (``time.monotonic``)."""
        while True:
            newline = self._rx.find(b"\n")
            if newline >= 0:
                line = bytes(self._rx[:newline])
                del self._rx[: newline + 1]
                return line
            if len(self._rx) > RX_LIMIT:
                log.debug("%s: discarding %d bytes without newline", self.name, len(self._rx))
                self._rx.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                self.ser.timeout = remaining
                chunk = self.ser.read(max(1, min(self.ser.in_waiting, RX_LIMIT)))
            except (serial.SerialException, OSError, termios.error) as exc:
                raise self._lost(exc) from exc
            if self._listening and len(self._heard) < _HEARD_LIMIT:
                self._heard += chunk[:_HEARD_LIMIT - len(self._heard)]
            self._rx += chunk

    def read_reply(self, deadline: float) -> tuple[bool, str] | None:
        """Read lines until a reply, ``(True, data)`` or ``(False, reason)``; None at the end."""
        while True:
            raw = self.read_line(deadline)
            if raw is None:
                return None
            reply = parse_reply(raw)
            if reply is None:
                log.debug("%s < (ignored) %r", self.name, raw)
                continue
            log.debug("%s < %s", self.name, ("ok " if reply[0] else "error: ") + reply[1])
            return reply

    def chatter(self) -> list[str]:
        """Lines of text heard since :meth:`listen` that were neither replies nor comments."""
        return [ln for ln in text_lines(self.heard) if parse_reply(ln.encode("latin-1")) is None]

    # ------------------------------------------------------------------ exchanges

    def transact(self, cmd: str, timeout: float, retries: int) -> str:
        """Send one command and return the data of its ``ok`` reply, resending as allowed.

        Parameters
        ----------
        cmd : str
            The command, checked, without number or checksum.
        timeout : float
            Seconds to wait for the reply per attempt.
        retries : int
            Resends after a lost or damaged reply (none without line numbers).

        Returns
        -------
        str
            What follows ``ok``.

        Raises
        ------
        FirmwareError
            For an ``error:`` reply.
        DeviceTimeout
            When no reply comes after the resends.
        PortGone
            When the port fails.
        """
        if not self.line_numbers:
            retries = 0  # without numbers a resend could execute a command twice
        start = time.monotonic()
        number, framed = self._frame(cmd, timeout, retries)
        attempts = 0
        resynced = False
        while True:
            attempts += 1
            self.discard_input()
            log.debug("%s > %s", self.name, framed.rstrip())
            self.write(framed.encode("ascii"))
            reply = self.read_reply(time.monotonic() + timeout)
            if reply is None:
                if attempts <= retries:
                    log.info("no reply to %r from %s within %.2f s; sending it again",
                             cmd, self.name, timeout)
                    continue
                if number is not None:
                    self._number = number + 1  # it may have been executed; a mismatch resyncs
                self.answering = False
                times = "once" if attempts == 1 else f"{attempts} times"
                raise DeviceTimeout(cmd, self.name, time.monotonic() - start, f"sent {times}")
            self.answering = True
            ok, text = reply
            if ok:
                if number is not None:
                    self._number = number + 1
                return text
            if text in TRANSIT_ERRORS and attempts <= retries:
                log.info("%s received %r damaged (%s); sending it again", self.name, cmd, text)
                continue
            expected = expected_line(text)
            if expected is not None and number is not None and not resynced:
                # The firmware did not execute this line; it lost count.  Expecting line 1
                # after more were accepted: it restarted (reset, power dip), which the
                # caller must know (its position is 0 again).
                if expected == 1 and number > 1:
                    self.restarted = True
                log.warning("%s expected line %s but was sent line %d (did the board "
                            "restart?); restarting line numbers", self.name, expected, number)
                self.resync(timeout, retries)
                number, framed = self._frame(cmd, timeout, retries)
                resynced = True
                attempts = 0
                continue
            if number is not None and text not in TRANSIT_ERRORS and expected is None:
                self._number = number + 1  # the line was accepted, the command refused
            raise FirmwareError(cmd, self.name, text)

    def _frame(self, cmd: str, timeout: float, retries: int) -> tuple[int | None, str]:
        if not self.line_numbers:
            return None, frame(cmd, None)
        if self._number > MAX_LINE_NUMBER:
            self.resync(timeout, retries)
        return self._number, frame(cmd, self._number)

    def sync(self, timeout: float, retries: int) -> None:
        """Find the firmware's replies in the byte stream and restart line numbers.

        A board that resets when the port opens (Arduino auto-reset) may need
        a second or two; PING is repeated every half second meanwhile, for
        ``timeout * (retries + 1)`` seconds in all.

        Raises
        ------
        NoTriscanFirmware
            When lines of text came (while :meth:`listen`-ing) but no reply.
        WrongBaud
            When bytes came that form no line of text.
        DeviceTimeout
            When nothing came.
        """
        framed = frame("PING", 0 if self.line_numbers else None).encode()
        start = time.monotonic()
        deadline = start + timeout * (retries + 1)
        interval = min(timeout, 0.5)
        sent = 0
        last_error = ""
        self.discard_input()
        self.write(b"\n")  # ends any partial line left in the firmware's buffer
        while True:
            now = time.monotonic()
            if now >= deadline:
                detail = f"while connecting; sent {sent} times"
                if last_error:
                    detail += f"; last answer 'error: {last_error}'"
                raise self._not_answering(DeviceTimeout("PING", self.name, now - start, detail))
            log.debug("%s > %s", self.name, framed.decode().rstrip())
            self.write(framed)
            sent += 1
            attempt_end = min(deadline, now + interval)
            while (reply := self.read_reply(attempt_end)) is not None:
                ok, text = reply
                if ok:
                    break
                last_error = text  # maybe the answer to the partial line; keep reading
            if reply is not None:
                break
        if sent > 1:
            # a late answer to an earlier PING must not pass for the next reply
            drain_end = time.monotonic() + min(timeout, 0.1)
            while self.read_line(drain_end) is not None:
                pass
        self._number = 1

    def resync(self, timeout: float, retries: int) -> None:
        """Restart line numbers with ``N0 PING`` (DeviceTimeout if it is never answered)."""
        framed = frame("PING", 0).encode()
        start = time.monotonic()
        for _ in range(retries + 1):
            self.discard_input()
            log.debug("%s > %s", self.name, framed.decode().rstrip())
            self.write(framed)
            reply = self.read_reply(time.monotonic() + timeout)
            if reply is not None and reply[0]:
                self._number = 1
                return
        raise DeviceTimeout("PING", self.name, time.monotonic() - start,
                            "while restarting line numbers")

    def _not_answering(self, timeout: DeviceTimeout) -> DeviceError:
        """Why PING got no reply, by what the port said meanwhile: another firmware's lines,
        bytes that form no line (a wrong baud rate), or nothing (``timeout`` itself)."""
        heard = self.heard
        if lines := self.chatter():
            shown = ", ".join(repr(line) for line in lines[:2])
            return NoTriscanFirmware(f"device on {self.name} answered {shown} but never a "
                                     "protocol-1 reply", firmware=other_firmware(lines))
        if noise_bytes(heard) >= _GARBAGE_BYTES:
            baud = getattr(self.ser, "baudrate", None)
            at = f" at {baud} baud" if baud else ""
            return WrongBaud(f"{self.name} sent {len(heard)} bytes{at} but not one line of "
                             "text: the board talks at another baud rate")
        return timeout

    def _lost(self, exc: BaseException) -> PortGone:
        return PortGone(f"lost serial port {self.name}: {' '.join(str(exc).split())}")
