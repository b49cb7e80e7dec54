"""Host-side driver of the turntable board (serial protocol 1, ``firmware/PROTOCOL.md``).

`Controller` opens (or is given) a serial port, synchronises with the
firmware, checks its protocol version and then offers one method per thing
the board does: move the table, switch lasers, read settings.  Every command
line is numbered and checksummed, so a command whose reply is lost can be
sent again without being executed twice; a lost reply costs one ``timeout``.

The lines themselves (framing, checksums, line numbers, resends, finding the
replies among noise) are `scanner.devices.serial_lines`'s; this module gives
commands their meaning.

Laser safety: whenever a command fails, the controller tries to switch every
laser off before the error reaches the caller, and `Controller.close` does so
too.  The firmware's own watchdog covers a host that dies.
"""

from __future__ import annotations

import logging
import math
import operator
import re
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import serial

from scanner.devices.serial_lines import (
    FRAME_OVERHEAD,
    MAX_LINE,
    LineLink,
    format_number,
    open_port,
    other_firmware,
    parse_fields,
)
from scanner.errors import (
    BoardRestarted,
    DeviceError,
    DeviceTimeout,
    FirmwareError,
    InputError,
    NoTriscanFirmware,
    PortError,
    ProtocolError,
)

__all__ = ["MAX_LINE", "SUPPORTED_PROTOCOL", "ArgumentError", "Controller", "FirmwareInfo"]

log = logging.getLogger(__name__)

SUPPORTED_PROTOCOL = 1
MAX_LASERS = 4
_MAX_ANGLE = 1e9  # far beyond the firmware's range, but keeps lines short
_TOKEN_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_VALUE_RE = re.compile(r"[!-)+-~]+")  # printable, no space and no '*'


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


def _finite(value: float, what: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ArgumentError(f"{what} must be a number of degrees, got {value!r}") from None
    if not math.isfinite(number) or abs(number) > _MAX_ANGLE:
        raise ArgumentError(f"{what} must be a finite number of degrees, got {value!r}")
    return number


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
    PortNotFound, PortPermission, PortBusy
        If the port does not exist, may not be opened, or another program holds it.
    PortError
        If the port cannot be opened for another reason (the message says which).
    DeviceTimeout
        If nothing at all answers ``PING`` within ``timeout * (retries + 1)`` s.
    NoTriscanFirmware
        If something answers, but not triscan's firmware (GRBL, Marlin, ...):
        ``firmware`` names it where it could be recognised.
    WrongBaud
        If the port delivers only bytes that form no line (another baud rate).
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
        self._in_safety = False
        self._closed = False
        self._info: FirmwareInfo | None = None
        # For deadlines of WAIT: the last target and when the move to it should end.
        self._motion: tuple[float, float] | None = None  # (speed deg/s, accel deg/s^2)
        self._target: float | None = None
        self._move_end: float | None = None
        #: Expected duration of the last move sent, s (from its distance, speed and accel).
        self.last_move_s: float | None = None

        if isinstance(port, str):
            self.port = port
            self._ser = open_port(port, baudrate, self.timeout)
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
        self._link = LineLink(self._ser, self.port, line_numbers=line_numbers)
        try:
            self._link.listen()  # what a board that is not triscan's says names it
            self._sync()
            self.identify()
            self._link.listen(False)
            self.lasers_off()
            self._read_motion()
        except BaseException:
            self._release_port()
            self._closed = True
            raise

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
        PortGone
            If the port fails (cable pulled).
        PortError
            If the controller is closed.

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
                data = self._transact(cmd, wait)
                if self._link.restarted:
                    self._link.restarted = False
                    self._target = self._move_end = None
                    raise BoardRestarted(
                        f"the board on {self.port} restarted by itself (reset button, power "
                        "dip or watchdog): its position is 0 again, so the table's angle is "
                        "lost; check the table and resume")
                return data
            except DeviceError:
                self._safety_off()
                raise

    def _check_line(self, line: str) -> str:
        cmd = line.strip() if isinstance(line, str) else ""
        limit = MAX_LINE - FRAME_OVERHEAD if self.line_numbers else MAX_LINE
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

    def _transact(self, cmd: str, timeout: float, retries: int | None = None) -> str:
        """One command exchange with resends; no laser safety (callers add it)."""
        return self._link.transact(cmd, timeout, self.retries if retries is None else retries)

    def _sync(self) -> None:
        """Find the firmware's replies and restart line numbers (PING for the whole deadline)."""
        self._link.sync(self.timeout, self.retries)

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
        NoTriscanFirmware
            If the reply has no protocol version or ID is refused: another
            firmware answers (the message adds what else it said while connecting).
        ProtocolError
            If the reply names another protocol version or no valid laser count.
        """
        try:
            data = self.command("ID")
        except FirmwareError as exc:  # every triscan firmware knows ID
            raise self._not_triscan(f"device on {self.port} refused ID ({exc.reason}); is it "
                                    "a triscan firmware?", exc.reason) from exc
        fields = parse_fields(data)
        try:
            protocol = int(fields["protocol"])
        except (KeyError, ValueError):
            raise self._not_triscan(f"device on {self.port} answered ID with {data!r}, which "
                                    "has no protocol version; is it a triscan firmware?",
                                    data) from None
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

    def _not_triscan(self, message: str, reply: str) -> NoTriscanFirmware:
        # Marlin answers "ok" around its own "echo:..." lines: those name it.
        chatter = self._link.chatter()
        also = f" (it also said {', '.join(repr(ln) for ln in chatter[:3])})" if chatter else ""
        return NoTriscanFirmware(message + also, firmware=other_firmware([reply, *chatter]))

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
        target = self._float_reply(keyword, self.command(f"{keyword} {format_number(value)}"))
        self._expect_move(start, target)
        if not wait:
            return target
        self.wait_moves()
        return self.position()

    def _read_motion(self) -> None:
        """Read speed, acceleration and position, which give each move's expected duration."""
        speed, accel = (self._float_reply(f"GET {key}", self.get_setting(key))
                        for key in ("speed", "accel"))
        if speed <= 0 or accel <= 0:  # a damaged reply: durations would be infinite
            raise self._parse_error("GET speed/accel", f"{speed} / {accel}")
        self._motion = (speed, accel)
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
        self.last_move_s = duration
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
            answering = self._link.answering
            retries = self.retries if answering else 0
            # The off lines are written whatever happens; waiting long for the replies of a
            # board that stopped answering only delays the user.
            timeout = self.timeout if answering else min(self.timeout, 0.25)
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
            text = format_number(value)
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
        fields: dict[str, object] = dict(parse_fields(data))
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
            self._link.listen()
            try:
                self._sync()
                return self.identify()
            except DeviceError:
                self._safety_off()
                raise
            finally:
                self._link.listen(False)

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
