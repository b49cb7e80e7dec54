"""Protocol 1 of the turntable firmware, as text: framing, tokens, settings and limits.

What ``firmware/PROTOCOL.md`` specifies about the lines themselves, apart from
what the board then does with them (`sim.firmware.VirtualFirmware`): how bytes
become lines (`LineAssembler`), how a line is checked and split into a line
number, a keyword and arguments (`parse_frame`), how arguments are read, how
settings are checked and printed, and how tokens are echoed in replies.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ECHO_MAX",
    "MAX_LASERS",
    "MAX_LINE",
    "MAX_LINE_NUMBER",
    "SETTINGS",
    "TOO_LONG",
    "CommandError",
    "Frame",
    "LineAssembler",
    "SettingSpec",
    "checksum",
    "echo",
    "format_setting",
    "nargs",
    "parse_bool",
    "parse_float",
    "parse_frame",
    "parse_int",
]

MAX_LINE = 64
"""Bytes per line, excluding the newline (and ignored CRs)."""
MAX_LASERS = 4
"""Most laser outputs a board drives."""
MAX_LINE_NUMBER = 999_999_999
"""Largest line number (nine digits)."""
ECHO_MAX = 16
"""Echoed tokens are truncated to this many characters, so every reply fits the
firmware's reply buffer."""


@dataclass(frozen=True)
class SettingSpec:
    """The type and range of one setting (``SET``/``GET``).

    Attributes
    ----------
    kind : type
        ``int`` or ``float``.
    low, high : float
        Range; ``high`` is inclusive.
    low_open : bool
        True: the value must be ``> low``; False: ``>= low``.
    """

    kind: type
    low: float
    high: float
    low_open: bool


SETTINGS: dict[str, SettingSpec] = {
    "steps_per_deg": SettingSpec(float, 0.0, 10_000.0, True),
    "speed": SettingSpec(float, 0.0, 36_000.0, True),
    "accel": SettingSpec(float, 0.0, 1_000_000.0, True),
    "watchdog_ms": SettingSpec(int, 0, 3_600_000, False),
    "lasers": SettingSpec(int, 1, MAX_LASERS, False),
}
"""Every setting by its (lower-case) name."""

_FLOAT_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)")
_INT_RE = re.compile(r"[+-]?\d{1,9}")
_LINE_NUMBER_RE = re.compile(r"[Nn](\d+)")
_CHECKSUM_RE = re.compile(r"\d{1,3}")
_SEPARATOR_RE = re.compile(r"[ \t]+")

TOO_LONG = object()
"""Line-assembler event: the line overflowed `MAX_LINE` (and was discarded)."""


class CommandError(Exception):
    """A command-level error; its argument is the reason sent after ``error: ``."""


@dataclass(frozen=True)
class Frame:
    """A line after the framing checks (length, checksum, line number syntax).

    Attributes
    ----------
    number : int or None
        The line number (``N<digits>``), or None without one.
    keyword : str or None
        The command as sent (any case), or None for a line with none.
    args : tuple of str
        The command's arguments.
    error : str or None
        A framing error: the line is answered ``error: <error>`` and not executed.
    from_host : bool
        False where the line is probably noise (bad checksum, overlong): it
        does not feed the laser watchdog.
    """

    number: int | None = None
    keyword: str | None = None
    args: tuple[str, ...] = ()
    error: str | None = None
    from_host: bool = True


class LineAssembler:
    """Bytes to lines, as the firmware's receive loop does: CRs ignored, overlong lines dropped.

    A line longer than `MAX_LINE` bytes is discarded up to its newline and
    reported as `TOO_LONG`, so the buffer never overflows.
    """

    def __init__(self) -> None:
        self._line = bytearray()
        self._overflow = False

    def reset(self) -> None:
        """Forget a partly received line (a board reset loses it)."""
        self._line = bytearray()
        self._overflow = False

    def feed(self, byte: int) -> object | None:
        """Take one byte.

        Parameters
        ----------
        byte : int
            0 to 255.

        Returns
        -------
        bytes, TOO_LONG or None
            The complete line (without its newline) when ``byte`` ends one,
            `TOO_LONG` when the line that ended was too long, else None.
        """
        if byte == 0x0D:  # CR is ignored everywhere
            return None
        if byte == 0x0A:
            event: object = TOO_LONG if self._overflow else bytes(self._line)
            self._line.clear()
            self._overflow = False
            return event
        if self._overflow:
            return None
        if len(self._line) >= MAX_LINE:
            self._overflow = True  # discard up to the newline; never overflow the buffer
            self._line.clear()
            return None
        self._line.append(byte)
        return None


def parse_frame(event: object) -> Frame:
    """Check a received line's framing and split it into number, keyword and arguments.

    Parameters
    ----------
    event : bytes or TOO_LONG
        What `LineAssembler.feed` returned.

    Returns
    -------
    Frame
        With ``error`` set for an overlong line, a bad checksum (``*<n>``,
        the XOR of the bytes before the ``*``), a line number without a
        checksum, or a line number of more than nine digits.
    """
    if event is TOO_LONG:
        return Frame(error="line too long", from_host=False)
    assert isinstance(event, bytes)
    text = event.decode("latin-1").rstrip(" \t")
    star = text.find("*")
    if star >= 0:
        digits = text[star + 1:]
        if not _CHECKSUM_RE.fullmatch(digits) or int(digits) != checksum(event[:star]):
            return Frame(error="checksum", from_host=False)
        body = text[:star]
    else:
        body = text
    tokens = [t for t in _SEPARATOR_RE.split(body) if t]
    number = None
    if tokens and (m := _LINE_NUMBER_RE.fullmatch(tokens[0])):
        if star < 0:
            return Frame(error="line number without checksum")
        if len(m.group(1)) > 9:
            return Frame(error=f"bad number {echo(tokens[0])}")
        number = int(m.group(1))
        tokens = tokens[1:]
    if not tokens:
        return Frame(number=number)
    return Frame(number=number, keyword=tokens[0], args=tuple(tokens[1:]))


def echo(token: str) -> str:
    """A token made safe to echo in a reply: printable ASCII, at most `ECHO_MAX` chars."""
    return "".join(c if " " < c <= "~" else "?" for c in token[:ECHO_MAX])


def checksum(data: bytes) -> int:
    """The XOR of every byte of ``data`` (0 to 255), as the ``*<n>`` suffix carries it."""
    value = 0
    for byte in data:
        value ^= byte
    return value


def parse_float(token: str) -> float:
    """A decimal argument (no exponent, no inf/nan); CommandError ``bad number`` otherwise."""
    if not _FLOAT_RE.fullmatch(token):
        raise CommandError(f"bad number {echo(token)}")
    return float(token)


def parse_int(token: str) -> int:
    """An integer argument of at most nine digits; CommandError ``bad number`` otherwise."""
    if not _INT_RE.fullmatch(token):
        raise CommandError(f"bad number {echo(token)}")
    return int(token)


def parse_bool(token: str) -> bool:
    """``0`` or ``1``; CommandError ``bad number`` otherwise."""
    if token not in ("0", "1"):
        raise CommandError(f"bad number {echo(token)}")
    return token == "1"


def nargs(args: tuple[str, ...], low: int, high: int) -> None:
    """Check a command's argument count: CommandError ``missing argument`` or
    ``too many arguments`` outside ``[low, high]``."""
    if len(args) < low:
        raise CommandError("missing argument")
    if len(args) > high:
        raise CommandError("too many arguments")


def format_setting(value: float | int) -> str:
    """A setting as ``GET`` prints it: integers as they are, floats with up to six
    decimals and no trailing zeros."""
    if isinstance(value, int):
        return str(value)
    return f"{value:.6f}".rstrip("0").rstrip(".")
