"""Host-side driver of the turntable board (serial protocol 1, ``firmware/PROTOCOL.md``).

`Controller` opens (or is given) a serial port, synchronises with the
firmware, checks its protocol version and then offers one method per thing
the board does: move the table, switch lasers, read settings.  Every command
line is numbered and checksummed, so a command whose reply is lost can be
sent again without being executed twice; a lost reply costs one ``timeout``.

Laser safety: whenever a command fails, the controller tries to switch every
laser off before the error reaches the caller, and `Controller.close` does so
too.  The firmware's own watchdog covers a host that dies.
"""

from __future__ import annotations

import errno
import logging
import math
import operator
import os
import re
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import serial

from scanner.devices.plugins import register_serial_url_handlers
from scanner.errors import (
    DeviceError,
    DeviceTimeout,
    FirmwareError,
    InputError,
    PortError,
    ProtocolError,
)

__all__ = ["SUPPORTED_PROTOCOL", "ArgumentError", "Controller", "FirmwareInfo"]

log = logging.getLogger(__name__)

SUPPORTED_PROTOCOL = 1
MAX_LINE = 64  # bytes per line without the newline (PROTOCOL.md)
MAX_LASERS = 4
_MAX_LINE_NUMBER = 999_999_999
_FRAME_OVERHEAD = len(f"N{_MAX_LINE_NUMBER} ") + len("*255")
_MAX_ANGLE = 1e9  # far beyond the firmware's range, but keeps lines short
_RX_LIMIT = 4096  # a longer run of bytes without a newline is noise

# Leftmost position from which the rest of the line is a whole reply.  Garbage
# before a reply on the same line is skipped because "ok" must be followed by a
# space or the end of the line.
_REPLY_RE = re.compile(r"(?:ok(?: (?P<data>.*))?|error: (?P<reason>.*))$")
_EXPECTED_RE = re.compile(r"line number expected (\d+)")
_TOKEN_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_VALUE_RE = re.compile(r"[!-)+-~]+")  # printable, no space and no '*'
# The line reached the firmware damaged and was not executed: sending it again is safe.
_TRANSIT_ERRORS = frozenset({"checksum", "line too long"})


class ArgumentError(InputError, ValueError):
    """Raised before anything is sent when a method gets an invalid argument.

    It is both a `ValueError` (for programs) and an `InputError` (so that the
    command-line interface reports it as one line).
    """


# Commands after which the table's target is no longer the last MOVE's.
_FORGETS_TARGET = frozenset({"STOP", "ZERO", "RESET", "SET", "MOTOR"})


@dataclass(frozen=True)
class FirmwareInfo:
    """What the firmware says about itself in reply to ``ID``.

    Attributes
    ----------
    name : str
        Firmware name, e.g. ``triscan-virtual``.
    version : str
        Firmware version, ``x.y.z``.
    protocol : int
        Serial protocol version.
    lasers : int
        Number of configured laser outputs.
    """

    name: str
    version: str
    protocol: int
    lasers: int


def _checksum(text: str) -> int:
    value = 0
    for byte in text.encode("ascii"):
        value ^= byte
    return value


def _format_number(value: float) -> str:
    """Decimal notation without exponent, as the firmware parses it."""
    text = f"{value:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def _finite(value: float, what: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ArgumentError(f"{what} must be a number of degrees, got {value!r}") from None
    if not math.isfinite(number) or abs(number) > _MAX_ANGLE:
        raise ArgumentError(f"{what} must be a finite number of degrees, got {value!r}")
    return number


def _fields(data: str) -> dict[str, str]:
    """Parse ``key=value key=value`` reply data."""
    out: dict[str, str] = {}
    for token in data.split():
        key, sep, value = token.partition("=")
        if sep:
            out[key] = value
    return out


def _open_reason(exc: BaseException) -> str:
    """A one-line reason why a port did not open, with a hint where one helps."""
    code = getattr(exc, "errno", None)
    hints = {
        errno.ENOENT: "is the scanner plugged in and the port name right?",
        errno.ENODEV: "is the scanner plugged in and the port name right?",
        errno.ENXIO: "is the scanner plugged in and the port name right?",
        errno.EACCES: "on Linux, add your user to the 'dialout' group and log in again",
        errno.EPERM: "on Linux, add your user to the 'dialout' group and log in again",
        errno.EBUSY: "another program is using the port",
        errno.EAGAIN: "another program is using the port",
    }
    if isinstance(code, int) and code in hints:
        return f"{os.strerror(code)} ({hints[code]})"
    return " ".join(str(exc).split()) or type(exc).__name__


class Controller:
    """Driver of a turntable scanner board.

    Parameters
    ----------
    port : str or serial.SerialBase
        Device name or pyserial URL (``/dev/ttyACM0``, ``COM3``, ``sim://``),
        opened here and closed by `close`; or an open port object, used as
        is and left open by `close`.
    baudrate : int, optional
        Baud rate when the controller opens the port.
    timeout : float, optional
        Seconds to wait for the reply to an ordinary command, per attempt.
    move_timeout : float, optional
        Seconds to wait for a move to finish (`wait_moves`), per attempt.
    retries : int, optional
        How many times a command is sent again when its reply does not come
        (only with line numbers, which make that safe).
    line_numbers : bool, optional
        Number and checksum every line.  Turn off only for a minimal
        firmware; without numbers a lost reply is not retried.

    Raises
    ------
    PortError
        If the port cannot be opened.
    DeviceTimeout
        If the board does not answer ``PING`` within ``timeout * (retries + 1)`` s.
    ProtocolError
        If the firmware speaks another protocol version.

    Notes
    -----
    Methods may be called from several threads; exchanges are serialised.
    On connecting, every laser is switched off.
    """

    def __init__(
        self,
        port: str | serial.SerialBase,
        *,
        baudrate: int = 115200,
        timeout: float = 1.0,
        move_timeout: float = 120.0,
        retries: int = 2,
        line_numbers: bool = True,
    ) -> None:
        for name, value in (("timeout", timeout), ("move_timeout", move_timeout)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ArgumentError(f"{name} must be a positive number of seconds, got {value!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ArgumentError(f"retries must be an integer >= 0, got {retries!r}")
        self.timeout = float(timeout)
        self.move_timeout = float(move_timeout)
        self.retries = retries
        self.line_numbers = line_numbers
        self._lock = threading.RLock()
        self._rx = bytearray()
        self._next = 1
        self._in_safety = False
        self._answering = True  # False after a timeout, until the board answers again
        self._closed = False
        self._info: FirmwareInfo | None = None
        # For deadlines of WAIT: the last target and when the move to it should end.
        self._motion: tuple[float, float] | None = None  # (speed deg/s, accel deg/s^2)
        self._target: float | None = None
        self._move_end: float | None = None

        if isinstance(port, str):
            self.port = port
            self._ser = self._open(port, baudrate)
            self._owns_port = True
        elif isinstance(port, serial.SerialBase):
            self.port = str(getattr(port, "port", None) or getattr(port, "name", None) or port)
            if not port.is_open:
                raise PortError(f"serial port {self.port} is not open")
            self._ser = port
            self._owns_port = False
        else:
            raise TypeError(f"port must be a port name or a serial.SerialBase, got {port!r}")
        self._saved_timeout = self._ser.timeout
        try:
            self._sync()
            self.identify()
            self.lasers_off()
            self._read_motion()
        except BaseException:
            self._release_port()
            self._closed = True
            raise

    def _open(self, port: str, baudrate: int) -> serial.SerialBase:
        register_serial_url_handlers()  # plugin schemes such as sim://
        try:
            return serial.serial_for_url(port, baudrate=baudrate, timeout=self.timeout,
                                         exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(f"cannot open serial port {port}: {_open_reason(exc)}") from exc

    # ------------------------------------------------------------------ properties

    @property
    def info(self) -> FirmwareInfo:
        """The firmware's answer to ``ID`` (read when connecting)."""
        assert self._info is not None
        return self._info

    @property
    def lasers(self) -> int:
        """Number of configured laser outputs (from ``ID``)."""
        return self._info.lasers if self._info is not None else 0

    @property
    def transport(self) -> serial.SerialBase:
        """The pyserial port the controller talks through."""
        return self._ser

    @property
    def is_open(self) -> bool:
        """True until `close` is called."""
        return not self._closed

    # ------------------------------------------------------------------ low level

    def command(self, line: str, *, timeout: float | None = None) -> str:
        """Send one command line and return the data of its ``ok`` reply.

        Parameters
        ----------
        line : str
            The command without line number or checksum, e.g. ``"MOVE 90"``.
        timeout : float or None, optional
            Seconds to wait for the reply per attempt; None uses ``timeout``.

        Returns
        -------
        str
            What follows ``ok`` in the reply; empty for a bare ``ok``.

        Raises
        ------
        ArgumentError
            If the line is empty, too long or has characters the protocol forbids.
        FirmwareError
            If the firmware answers ``error: <reason>``.
        DeviceTimeout
            If no reply comes after ``retries`` resends.
        PortError
            If the port fails (cable pulled) or the controller is closed.

        Notes
        -----
        If it raises a device error, every laser has been switched off
        (best effort) before it returns.
        """
        cmd = self._check_line(line)
        wait = self.timeout if timeout is None else timeout
        if not (math.isfinite(wait) and wait > 0):
            raise ArgumentError(f"timeout must be a positive number of seconds, got {timeout!r}")
        if cmd.split()[0].upper() in _FORGETS_TARGET:
            self._target = self._move_end = None  # position no longer follows from our moves
        with self._lock:
            self._check_open()
            try:
                return self._transact(cmd, wait)
            except DeviceError:
                self._safety_off()
                raise

    def _check_line(self, line: str) -> str:
        cmd = line.strip() if isinstance(line, str) else ""
        limit = MAX_LINE - _FRAME_OVERHEAD if self.line_numbers else MAX_LINE
        if not cmd:
            raise ArgumentError(f"empty command line {line!r}")
        if any(not " " <= c <= "~" for c in cmd) or "*" in cmd:
            raise ArgumentError(f"command {line!r} has characters the protocol does not allow")
        if len(cmd) > limit:
            raise ArgumentError(f"command {cmd!r} is longer than {limit} characters")
        return cmd

    def _check_open(self) -> None:
        if self._closed:
            raise PortError(f"the controller of {self.port} is closed")

    def _frame(self, cmd: str) -> tuple[int | None, str]:
        if not self.line_numbers:
            return None, cmd + "\n"
        if self._next > _MAX_LINE_NUMBER:
            self._resync()
        number = self._next
        body = f"N{number} {cmd}"
        return number, f"{body}*{_checksum(body)}\n"

    def _transact(self, cmd: str, timeout: float, retries: int | None = None) -> str:
        """One command exchange with resends; no laser safety (callers add it)."""
        retries = self.retries if retries is None else retries
        if not self.line_numbers:
            retries = 0  # without numbers a resend could execute a command twice
        start = time.monotonic()
        number, framed = self._frame(cmd)
        attempts = 0
        resynced = False
        while True:
            attempts += 1
            self._discard_input()
            log.debug("%s > %s", self.port, framed.rstrip())
            self._write(framed.encode("ascii"))
            reply = self._read_reply(time.monotonic() + timeout)
            if reply is None:
                if attempts <= retries:
                    log.info("no reply to %r from %s within %.2f s; sending it again",
                             cmd, self.port, timeout)
                    continue
                if number is not None:
                    self._next = number + 1  # it may have been executed; a mismatch resyncs
                self._answering = False
                times = "once" if attempts == 1 else f"{attempts} times"
                raise DeviceTimeout(cmd, self.port, time.monotonic() - start, f"sent {times}")
            self._answering = True
            ok, text = reply
            if ok:
                if number is not None:
                    self._next = number + 1
                return text
            if text in _TRANSIT_ERRORS and attempts <= retries:
                log.info("%s received %r damaged (%s); sending it again", self.port, cmd, text)
                continue
            expected = _EXPECTED_RE.fullmatch(text)
            if expected and number is not None and not resynced:
                # The firmware did not execute this line; it lost count (restarted?).
                log.warning("%s expected line %s but was sent line %d (did the board "
                            "restart?); restarting line numbers", self.port,
                            expected.group(1), number)
                self._resync()
                number, framed = self._frame(cmd)
                resynced = True
                attempts = 0
                continue
            if number is not None and text not in _TRANSIT_ERRORS and not expected:
                self._next = number + 1  # the line was accepted, the command refused
            raise FirmwareError(cmd, self.port, text)

    def _sync(self) -> None:
        """Find the firmware's replies in the byte stream and restart line numbers.

        A board that resets when the port opens (Arduino auto-reset) may need
        a second or two; PING is repeated every half second meanwhile.
        """
        body = "N0 PING" if self.line_numbers else "PING"
        framed = (f"{body}*{_checksum(body)}\n" if self.line_numbers else "PING\n").encode()
        start = time.monotonic()
        deadline = start + self.timeout * (self.retries + 1)
        interval = min(self.timeout, 0.5)
        sent = 0
        last_error = ""
        self._discard_input()
        self._write(b"\n")  # ends any partial line left in the firmware's buffer
        while True:
            now = time.monotonic()
            if now >= deadline:
                detail = f"while connecting; sent {sent} times"
                if last_error:
                    detail += f"; last answer 'error: {last_error}'"
                raise DeviceTimeout("PING", self.port, now - start, detail)
            log.debug("%s > %s", self.port, framed.decode().rstrip())
            self._write(framed)
            sent += 1
            attempt_end = min(deadline, now + interval)
            while (reply := self._read_reply(attempt_end)) is not None:
                ok, text = reply
                if ok:
                    break
                last_error = text  # maybe the answer to the partial line; keep reading
            if reply is not None:
                break
        if sent > 1:
            # a late answer to an earlier PING must not pass for the next reply
            drain_end = time.monotonic() + min(self.timeout, 0.1)
            while self._read_line(drain_end) is not None:
                pass
        self._next = 1

    def _resync(self) -> None:
        body = "N0 PING"
        framed = f"{body}*{_checksum(body)}\n".encode()
        start = time.monotonic()
        for _ in range(self.retries + 1):
            self._discard_input()
            log.debug("%s > %s", self.port, body)
            self._write(framed)
            reply = self._read_reply(time.monotonic() + self.timeout)
            if reply is not None and reply[0]:
                self._next = 1
                return
        raise DeviceTimeout("PING", self.port, time.monotonic() - start,
                            "while restarting line numbers")

    def _read_reply(self, deadline: float) -> tuple[bool, str] | None:
        """Read lines until a reply (ok, data) or (False, reason); None at the deadline."""
        while True:
            raw = self._read_line(deadline)
            if raw is None:
                return None
            reply = self._parse_reply(raw)
            if reply is None:
                log.debug("%s < (ignored) %r", self.port, raw)
                continue
            log.debug("%s < %s", self.port, ("ok " if reply[0] else "error: ") + reply[1])
            return reply

    @staticmethod
    def _parse_reply(raw: bytes) -> tuple[bool, str] | None:
        if raw.startswith(b"#"):  # comments start exactly at the start of a line
            return None
        text = "".join(c for c in raw.decode("latin-1") if " " <= c <= "~")
        match = _REPLY_RE.search(text)
        if match is None:
            return None
        if match.group("reason") is not None:
            return False, match.group("reason").strip()
        return True, (match.group("data") or "").strip()

    def _read_line(self, deadline: float) -> bytes | None:
        while True:
            newline = self._rx.find(b"\n")
            if newline >= 0:
                line = bytes(self._rx[:newline])
                del self._rx[: newline + 1]
                return line
            if len(self._rx) > _RX_LIMIT:
                log.debug("%s: discarding %d bytes without newline", self.port, len(self._rx))
                self._rx.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                self._ser.timeout = remaining
                chunk = self._ser.read(max(1, min(self._ser.in_waiting, _RX_LIMIT)))
            except (serial.SerialException, OSError) as exc:
                raise PortError(f"lost serial port {self.port}: {exc}") from exc
            self._rx += chunk

    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise PortError(f"lost serial port {self.port}: {exc}") from exc

    def _discard_input(self) -> None:
        # Late replies of earlier attempts must not be taken for this one's.
        self._rx.clear()
        try:
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise PortError(f"lost serial port {self.port}: {exc}") from exc

    def _safety_off(self) -> None:
        """After a failed command: lasers off, best effort, never raising."""
        if self._in_safety or self._closed or self._info is None:
            return
        self.lasers_off(quiet=True)

    def _parse_error(self, cmd: str, data: str) -> ProtocolError:
        self._safety_off()
        return ProtocolError(f"unexpected reply to {cmd!r} from {self.port}: {data!r}")

    def _float_reply(self, cmd: str, data: str) -> float:
        try:
            value = float(data)
        except ValueError:
            raise self._parse_error(cmd, data) from None
        if not math.isfinite(value):
            raise self._parse_error(cmd, data)
        return value

    # ------------------------------------------------------------------ commands

    def identify(self) -> FirmwareInfo:
        """Ask the firmware who it is and check that it speaks protocol 1.

        Returns
        -------
        FirmwareInfo
            Name, version, protocol and number of lasers.

        Raises
        ------
        ProtocolError
            If the reply lacks the fields or names another protocol version.
        """
        data = self.command("ID")
        fields = _fields(data)
        try:
            protocol = int(fields["protocol"])
        except (KeyError, ValueError):
            raise ProtocolError(
                f"device on {self.port} answered ID with {data!r}, which has no protocol "
                "version; is it a triscan firmware?") from None
        if protocol != SUPPORTED_PROTOCOL:
            newer = "triscan" if protocol > SUPPORTED_PROTOCOL else "the firmware"
            raise ProtocolError(
                f"firmware on {self.port} speaks protocol {protocol}, but this triscan "
                f"supports protocol {SUPPORTED_PROTOCOL} only; update {newer}")
        try:
            lasers = int(fields["lasers"])
            if not 1 <= lasers <= MAX_LASERS:
                raise ValueError(lasers)
        except (KeyError, ValueError):
            raise ProtocolError(f"firmware on {self.port} reports no valid laser count "
                                f"in {data!r}") from None
        info = FirmwareInfo(fields.get("name", "?"), fields.get("version", "?"), protocol, lasers)
        self._info = info
        return info

    def ping(self) -> None:
        """Check that the board answers (``PING``)."""
        self.command("PING")

    def move_to(self, deg: float, *, wait: bool = True) -> float:
        """Turn the table to an absolute angle.

        Parameters
        ----------
        deg : float
            Target angle in degrees, counterclockwise seen from above.
        wait : bool, optional
            Wait until the move has finished.

        Returns
        -------
        float
            With ``wait``, the position read back after the move (degrees,
            quantised to whole microsteps).  Without, the target the firmware
            rounded ``deg`` to.
        """
        return self._move("MOVE", _finite(deg, "deg"), wait)

    def move_by(self, deg: float, *, wait: bool = True) -> float:
        """Turn the table by a relative angle.

        Parameters
        ----------
        deg : float
            Degrees to turn, counterclockwise seen from above; counted from
            the target of the move in progress, if any.
        wait : bool, optional
            Wait until the move has finished.

        Returns
        -------
        float
            With ``wait``, the position read back after the move (degrees);
            without, the new absolute target as rounded by the firmware.
        """
        return self._move("MOVEBY", _finite(deg, "deg"), wait)

    def _move(self, keyword: str, value: float, wait: bool) -> float:
        """Send ``MOVE``/``MOVEBY``, note when it should end, optionally wait and read POS."""
        start = self._target if self._target is not None else self.position()
        target = self._float_reply(keyword, self.command(f"{keyword} {_format_number(value)}"))
        self._expect_move(start, target)
        if not wait:
            return target
        self.wait_moves()
        return self.position()

    def _read_motion(self) -> None:
        """Read speed, acceleration and position, which give each move's expected duration."""
        self._motion = (float(self.get_setting("speed")), float(self.get_setting("accel")))
        self._target = self.position()

    def _expect_move(self, start: float, target: float) -> None:
        """Note when a move from ``start`` to ``target`` (degrees) should be over."""
        if self._motion is None:
            self._read_motion()
        assert self._motion is not None
        speed, accel = self._motion
        dist = abs(target - start)
        # Trapezoidal profile from rest to rest (a triangle when it never reaches speed).
        if dist >= speed * speed / accel:
            duration = dist / speed + speed / accel
        else:
            duration = 2.0 * math.sqrt(dist / accel)
        self._move_end = time.monotonic() + duration
        self._target = target

    def wait_moves(self, timeout: float | None = None) -> None:
        """Wait until the table stands still (``WAIT``).

        Parameters
        ----------
        timeout : float or None, optional
            Seconds to wait per attempt.  None waits for the expected end of
            the last move (from its distance and the board's speed and
            acceleration) plus the reply timeout, at most ``move_timeout``;
            so a lost reply costs about one move, not ``move_timeout``.

        Raises
        ------
        FirmwareError
            With reason ``stopped`` if an emergency stop ended the move.
        DeviceTimeout
            If the move does not end in time.
        """
        if timeout is None:
            timeout = self.move_timeout
            if self._move_end is not None:
                left = max(0.0, self._move_end - time.monotonic())
                timeout = min(self.move_timeout, 1.2 * left + self.timeout)
        self.command("WAIT", timeout=timeout)

    def position(self) -> float:
        """Return the table's current angle in degrees (``POS``), quantised to microsteps."""
        return self._float_reply("POS", self.command("POS"))

    def _laser_index(self, index: int) -> int:
        if isinstance(index, bool):
            raise ArgumentError(f"laser index must be an integer, got {index!r}")
        try:
            value = operator.index(index)
        except TypeError:
            raise ArgumentError(f"laser index must be an integer, got {index!r}") from None
        if not 0 <= value < self.lasers:
            raise ArgumentError(f"laser {value} does not exist: the board on {self.port} has "
                                f"{self.lasers} lasers, numbered 0 to {self.lasers - 1}")
        return value

    def set_laser(self, index: int, on: bool) -> None:
        """Switch one laser output on or off.

        Parameters
        ----------
        index : int
            Laser output, 0 to ``lasers - 1``.
        on : bool
            True to switch it on.
        """
        i = self._laser_index(index)
        self.command(f"LASER {i} {1 if on else 0}")

    def lasers_off(self, *, quiet: bool = False) -> None:
        """Switch every configured laser off.

        Every laser is tried even if switching another one fails.

        Parameters
        ----------
        quiet : bool, optional
            Never raise; log failures instead (for error handling paths).

        Raises
        ------
        DeviceError
            Without ``quiet``, the first failure, after all lasers were tried.
        """
        with self._lock:
            if self._closed:
                if quiet:
                    return
                self._check_open()
            was_in_safety = self._in_safety
            self._in_safety = True  # a failure here must not start another lasers_off
            errors: list[Exception] = []
            # a board that just timed out gets one attempt per laser, so that giving
            # up on a hung board takes seconds, not a minute
            retries = self.retries if self._answering else 0
            # The off lines are written whatever happens; waiting long for the replies of a
            # board that stopped answering only delays the user.
            timeout = self.timeout if self._answering else min(self.timeout, 0.25)
            failed: list[int] = []
            try:
                for i in range(self.lasers):
                    try:
                        self._transact(f"LASER {i} 0", timeout, retries)
                    except Exception as exc:
                        if not quiet and not isinstance(exc, DeviceError):
                            raise
                        errors.append(exc)
                        failed.append(i)
                        if isinstance(exc, DeviceTimeout):
                            retries = 0
                            timeout = min(self.timeout, 0.25)
            finally:
                self._in_safety = was_in_safety
            if errors:
                log.warning("could not confirm laser%s %s off on %s: %s",
                            "s" if len(failed) > 1 else "", ", ".join(map(str, failed)),
                            self.port, errors[0])
            if errors and not quiet:
                raise errors[0]

    def set_motor(self, enabled: bool) -> None:
        """Enable or disable the stepper driver (``MOTOR``); disabling halts a move."""
        self.command(f"MOTOR {1 if enabled else 0}")

    def emergency_stop(self) -> None:
        """Stop at once (``STOP``): motion halts, lasers go off, the motor is disabled.

        Call `set_motor` with True before moving again.
        """
        self.command("STOP")

    def get_setting(self, key: str) -> str:
        """Return a firmware setting as the firmware prints it (``GET``).

        Parameters
        ----------
        key : str
            Setting name: ``steps_per_deg``, ``speed`` (deg/s), ``accel``
            (deg/s²), ``watchdog_ms`` (milliseconds) or ``lasers``.
        """
        return self.command(f"GET {self._check_key(key)}")

    def set_setting(self, key: str, value: float | int | bool | str) -> None:
        """Change a firmware setting until the next reset (``SET``).

        Parameters
        ----------
        key : str
            Setting name, see `get_setting`.
        value : float, int, bool or str
            New value; numbers are sent in plain decimal notation.

        Notes
        -----
        The change is lost at reset unless ``command("SAVE")`` stores it.
        """
        name = self._check_key(key)
        if isinstance(value, bool):
            text = "1" if value else "0"
        elif isinstance(value, int):
            text = str(value)
        elif isinstance(value, float):
            if not math.isfinite(value):
                raise ArgumentError(f"setting {name} must be finite, got {value!r}")
            text = _format_number(value)
        elif isinstance(value, str) and _VALUE_RE.fullmatch(value):
            text = value
        else:
            raise ArgumentError(f"invalid value {value!r} for setting {name}")
        self.command(f"SET {name} {text}")
        if name.lower() in ("speed", "accel"):
            self._motion = None
        if name.lower() == "lasers":
            self.identify()  # the laser count bounds set_laser and lasers_off

    @staticmethod
    def _check_key(key: str) -> str:
        if not isinstance(key, str) or not _TOKEN_RE.fullmatch(key):
            raise ArgumentError(f"invalid setting name {key!r}")
        return key

    def status(self) -> dict[str, object]:
        """Return the board's state (``STATUS``).

        Returns
        -------
        dict
            ``pos`` (float, degrees), ``moving`` (bool), ``motor`` (bool) and
            ``lasers`` (tuple of bool, laser 0 first); fields the firmware adds
            beyond these are kept as strings.
        """
        data = self.command("STATUS")
        fields: dict[str, object] = dict(_fields(data))
        try:
            fields["pos"] = float(str(fields["pos"]))
            fields["moving"] = {"0": False, "1": True}[str(fields["moving"])]
            fields["motor"] = {"0": False, "1": True}[str(fields["motor"])]
            bits = str(fields["lasers"])
            if set(bits) - {"0", "1"}:
                raise ValueError(bits)
            fields["lasers"] = tuple(b == "1" for b in bits)
        except (KeyError, ValueError):
            raise self._parse_error("STATUS", data) from None
        return fields

    def reset(self) -> FirmwareInfo:
        """Restart the firmware (``RESET``): saved settings, lasers off, position 0.

        Returns
        -------
        FirmwareInfo
            The restarted firmware's identity.
        """
        with self._lock:
            self.command("RESET")
            try:
                self._sync()
            except DeviceError:
                self._safety_off()
                raise
            return self.identify()

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Switch the lasers off (best effort) and close the port if the controller opened it.

        Calling it again does nothing.
        """
        with self._lock:
            if self._closed:
                return
            try:
                self.lasers_off(quiet=True)
            finally:
                self._closed = True
                self._release_port()

    def _release_port(self) -> None:
        try:
            if self._owns_port:
                self._ser.close()
            elif self._ser.is_open:
                self._ser.timeout = self._saved_timeout
        except Exception:  # closing must not hide the error that led here
            log.debug("error while releasing %s", self.port, exc_info=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<Controller {self.port} {state}>"
