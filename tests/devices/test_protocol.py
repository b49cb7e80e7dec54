"""Protocol tests: ``firmware/PROTOCOL.md`` as (sent, reply) tables, run on every firmware.

The contract scenarios run through the ``board`` fixture (``tests/conftest.py``)
against each backend: the Python reference `VirtualFirmware`, the C firmware
under simavr and, with ``--hardware PORT``, a real board.  Each starts from a
board in its power-up state.  A step is a ``(sent, expected)`` pair, or a tuple
of lines sent at once with the tuple of replies expected (pipelining during
``WAIT``), or an action: let time pass on the firmware's clock, check what the
outputs do, synchronise after ``RESET``.  A test checks that the contract
tables together use every command the firmware implements and provoke every
error reason the protocol lists.

Scenarios and tests that need VirtualFirmware internals (a fake clock, fault
knobs such as ``drop_next`` or ``stall_after``, the transport class) are in
the sections marked "VirtualFirmware only" and never take ``board``.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import serial

from sim.firmware import DEFAULT_SETTINGS, FirmwareState, VirtualFirmware
from sim.transport import VirtualSerial
from sim.urlhandler import register
from sim.urlhandler.protocol_sim import parse_url

if TYPE_CHECKING:  # the classes come through fixtures; conftest is not imported at run time
    from conftest import ProtocolBoard, VirtualBoard

PROTOCOL_MD = Path(__file__).resolve().parents[2] / "firmware" / "PROTOCOL.md"

# The error reasons the protocol promises (PROTOCOL.md section 8), variable parts left off.
SPEC_REASONS = (
    "unknown command", "missing command", "bad number", "missing argument",
    "too many arguments", "laser index out of range", "motor disabled", "moving",
    "stopped", "unknown setting", "value out of range", "checksum", "line too long",
    "line number without checksum", "line number expected",
)


def cs(body: str) -> str:
    """``body`` with its checksum appended."""
    value = 0
    for byte in body.encode("latin-1"):
        value ^= byte
    return f"{body}*{value}"


class FakeClock:
    """A clock that only moves when told to (thread-safe enough for floats)."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@dataclass(frozen=True)
class PerBoard:
    """An expected reply that depends on the backend (identity, factory defaults)."""

    what: str
    resolve: Callable[[ProtocolBoard], str | re.Pattern[str]]


Expected = str | re.Pattern[str] | PerBoard | None  # None: no reply at all


@dataclass(frozen=True)
class Elapse:
    """Let time pass on the firmware's clock (a fake clock is advanced)."""

    seconds: float


@dataclass(frozen=True)
class Check:
    """Assert something about the outputs (skipped where the backend cannot see them)."""

    what: str
    predicate: Callable[[FirmwareState], bool]


@dataclass(frozen=True)
class Send:
    """Send a line without reading its reply (it is read by a later `Reply`)."""

    line: str


@dataclass(frozen=True)
class Reply:
    """Read one reply sent for an earlier `Send`."""

    expected: Expected


@dataclass(frozen=True)
class Comment:
    """Read the next line and expect it to be exactly this comment."""

    text: str


@dataclass(frozen=True)
class Sync:
    """Synchronise after ``RESET``: lone LF, then ``PING`` until answered."""


@dataclass(frozen=True)
class Until:
    """VirtualFirmware only: wait (real time, bounded) until a condition holds."""

    what: str
    predicate: Callable[[VirtualFirmware], bool]


@dataclass(frozen=True)
class Do:
    """VirtualFirmware only: change the firmware (fault knobs)."""

    what: str
    action: Callable[[VirtualFirmware], None]


Step = (tuple[str, Expected] | tuple[tuple[str, ...], tuple[Expected, ...]]
        | Elapse | Check | Send | Reply | Comment | Sync | Until | Do)

NO_REPLY_WAIT_S = 0.15


def check_reply(board: ProtocolBoard, sent: str, got: str | None,
                expected: Expected) -> str | None:
    """Why ``got`` is not the ``expected`` reply to ``sent``; None if it is."""
    if isinstance(expected, PerBoard):
        expected = expected.resolve(board)
    where = f"[{board.kind}] sent {sent!r}"
    if expected is None:
        return None if got is None else f"{where}: expected no reply, got {got!r}"
    if isinstance(expected, re.Pattern):
        if got is not None and expected.fullmatch(got):
            return None
        return f"{where}: got {got!r}, expected /{expected.pattern}/"
    return None if got == expected else f"{where}: got {got!r}, expected {expected!r}"


def run_steps(board: ProtocolBoard, steps: list[Step]) -> None:
    """Run a scenario on ``board``; fail with every wrong reply and failed check.

    A wrong reply does not stop the scenario (the exchange stays in step, and
    one run then lists every difference); a missing reply does, since later
    replies could no longer be matched to their lines.
    """
    failures: list[str] = []

    def expect(sent: str, got: str | None, expected: Expected) -> None:
        problem = check_reply(board, sent, got, expected)
        if problem is not None:
            failures.append(problem)
            if got is None:
                pytest.fail("\n".join(failures), pytrace=False)

    last = "(start)"
    for step in steps:
        if isinstance(step, Elapse):
            board.elapse(step.seconds)
        elif isinstance(step, Check):
            state = board.state()
            if state is not None and not step.predicate(state):
                failures.append(f"[{board.kind}] after {last!r}: check failed: {step.what} "
                                f"({state})")
        elif isinstance(step, Sync):
            board.sync()
        elif isinstance(step, Comment):
            raw = board.read_line(2.0)
            got = None if raw is None else raw.rstrip(b"\n").removesuffix(b"\r").decode("latin-1")
            if got != step.text:
                failures.append(f"[{board.kind}] after {last!r}: got {got!r}, "
                                f"expected the comment {step.text!r}")
        elif isinstance(step, Until | Do):
            firmware = getattr(board, "firmware", None)
            assert isinstance(firmware, VirtualFirmware), f"{step} needs the VirtualFirmware"
            if isinstance(step, Do):
                step.action(firmware)
                continue
            end = time.monotonic() + 2.0
            while not step.predicate(firmware):
                assert time.monotonic() < end, f"timed out waiting until {step.what}"
                time.sleep(0.002)
        elif isinstance(step, Send):
            board.send(step.line)
            last = step.line
        elif isinstance(step, Reply):
            wait = NO_REPLY_WAIT_S if step.expected is None else 5.0
            expect(f"{last} (earlier line)", board.read_reply(wait), step.expected)
        else:
            sent, expected = step
            lines = sent if isinstance(sent, tuple) else (sent,)
            replies = expected if isinstance(sent, tuple) else (expected,)
            board.write(b"".join(line.encode("latin-1") + b"\n" for line in lines))
            last = " / ".join(lines)
            for exp in replies:
                wait = NO_REPLY_WAIT_S if exp is None else 5.0
                expect(last, board.read_reply(wait), exp)
    if failures:
        pytest.fail("\n".join(failures), pytrace=False)


def status(pos: str, moving: int, motor: int, lasers: str) -> str:
    return f"ok pos={pos} moving={moving} motor={motor} lasers={lasers}"


def _id_reply(lasers: int) -> PerBoard:
    def resolve(board: ProtocolBoard) -> str | re.Pattern[str]:
        if board.kind == "virtual":
            return (f"ok name={VirtualFirmware.NAME} version={VirtualFirmware.VERSION} "
                    f"protocol=1 lasers={lasers}")
        # PROTOCOL.md: name=triscan, version major.minor.patch; later fields are allowed
        return re.compile(rf"ok name=triscan version=\d+\.\d+\.\d+ protocol=1 lasers={lasers}"
                          r"(?: \S+=\S*)*")
    return PerBoard(f"ID with lasers={lasers}", resolve)


def _factory(key: str) -> PerBoard:
    """The factory value of a setting; the C firmware may choose its own speed and accel."""
    def resolve(board: ProtocolBoard) -> str | re.Pattern[str]:
        if board.kind == "virtual":
            return f"ok {DEFAULT_SETTINGS[key]:g}"
        return re.compile(r"ok (?:0|[1-9]\d*)(?:\.\d{0,5}[1-9])?")  # section 7's format
    return PerBoard(f"factory {key}", resolve)


def _stopped(state: FirmwareState, low: float, high: float) -> bool:
    return (not state.moving and low < state.angle_deg < high and not any(state.lasers)
            and not state.motor)


# --------------------------------------------------------------------------- contract scenarios

COMMANDS: list[Step] = [
    ("PING", "ok"),
    ("ping", "ok"),
    (" \tPiNg  ", "ok"),
    ("PI\rNG\r", "ok"),  # CRs are ignored anywhere
    ("PING 1", "error: too many arguments"),
    ("", None),
    ("  \t ", None),
    ("ID", _id_reply(2)),
    ("id x", "error: too many arguments"),
    ("FOO", "error: unknown command FOO"),
    ("ABCDEFGHIJKLMNOPQRSTUVWXYZ", "error: unknown command ABCDEFGHIJKLMNOP"),
    ("\xffPING", "error: unknown command ?PING"),
    ("\x01B\x7fC", "error: unknown command ?B?C"),
    # moves: targets are rounded to whole microsteps (3200/360 per degree)
    ("POS", "ok 0.0000"),
    ("POS 1", "error: too many arguments"),
    ("MOVE 10", "ok 10.0125"),
    ("WAIT", "ok"),
    ("POS", "ok 10.0125"),
    ("MOVEBY -20", "ok -10.0125"),
    ("WAIT", "ok"),
    ("WAIT 1", "error: too many arguments"),
    ("POS", "ok -10.0125"),
    ("MOVE 0.05", "ok 0.0000"),
    ("MOVE 0.06", "ok 0.1125"),
    ("MOVE -0.06", "ok -0.1125"),
    ("MOVE -0.05", "ok 0.0000"),  # never -0.0000
    ("MOVE +.5", "ok 0.4500"),
    ("MOVE 5.", "ok 4.9500"),
    ("WAIT", "ok"),
    ("POS", "ok 4.9500"),
    ("MOVE", "error: missing argument"),
    ("MOVE 1 2", "error: too many arguments"),
    ("MOVE abc", "error: bad number abc"),
    ("MOVE nan", "error: bad number nan"),
    ("MOVE inf", "error: bad number inf"),
    ("MOVE 1e3", "error: bad number 1e3"),
    ("MOVE 1,5", "error: bad number 1,5"),
    ("MOVE .", "error: bad number ."),
    ("MOVE -", "error: bad number -"),
    ("MOVE 2000000", "error: value out of range target"),
    ("MOVEBY", "error: missing argument"),
    ("MOVEBY x", "error: bad number x"),
    ("MOVEBY 2000000", "error: value out of range target"),
    ("STATUS", status("4.9500", 0, 1, "00")),
    ("STATUS x", "error: too many arguments"),
    ("ZERO", "ok"),
    ("POS", "ok 0.0000"),
    ("ZERO 1", "error: too many arguments"),
    # motor
    ("MOTOR 0", "ok"),
    ("MOVE 5", "error: motor disabled"),
    ("MOVEBY 5", "error: motor disabled"),
    ("STATUS", status("0.0000", 0, 0, "00")),
    Check("driver disabled", lambda s: not s.motor),
    ("MOTOR 2", "error: bad number 2"),
    ("MOTOR on", "error: bad number on"),
    ("MOTOR", "error: missing argument"),
    ("MOTOR 1 1", "error: too many arguments"),
    ("MOTOR 1", "ok"),
    Check("driver enabled", lambda s: s.motor),
    # lasers
    ("LASER 0 1", "ok"),
    ("LASER 0", "ok 1"),
    ("LASER 1", "ok 0"),
    ("STATUS", status("0.0000", 0, 1, "10")),
    Check("laser 0 on", lambda s: s.lasers[:2] == (True, False)),
    ("LASER 1 1", "ok"),
    ("STATUS", status("0.0000", 0, 1, "11")),
    ("laser 0 0", "ok"),
    ("STATUS", status("0.0000", 0, 1, "01")),
    Check("laser 1 on", lambda s: s.lasers[:2] == (False, True)),
    ("LASER 2 1", "error: laser index out of range"),
    ("LASER 2", "error: laser index out of range"),
    ("LASER -1 0", "error: laser index out of range"),
    ("LASER 0.5 1", "error: bad number 0.5"),
    ("LASER 0 2", "error: bad number 2"),
    ("LASER", "error: missing argument"),
    ("LASER 0 1 1", "error: too many arguments"),
    # emergency stop: motion halts where it is, lasers off, motor disabled
    ("LASER 0 1", "ok"),
    ("SET speed 90", "ok"),
    ("SET accel 900", "ok"),
    ("MOVE 90", "ok 90.0000"),
    ("STATUS", re.compile(r"ok pos=\d+\.\d{4} moving=1 motor=1 lasers=11")),
    ("STOP", "ok"),
    # stopped short of 90 degrees (the position is relative to the ZERO above)
    ("STATUS", re.compile(r"ok pos=[1-8]?\d\.\d{4} moving=0 motor=0 lasers=00")),
    Elapse(0.02),  # the pins show "moving" for a few ms after the last step
    Check("the table stopped, lasers off, motor off", lambda s: _stopped(s, -1e9, 1e9)),
    ("LASER 0", "ok 0"),
    ("STOP 1", "error: too many arguments"),
    ("MOVE 0", "error: motor disabled"),
    ("MOTOR 1", "ok"),
    ("SET speed 720", "ok"),
    ("SET accel 7200", "ok"),
    ("MOVE 0", "ok 0.0000"),
    ("WAIT", "ok"),
    # settings
    ("GET steps_per_deg", "ok 8.888889"),
    ("GET speed", "ok 720"),
    ("GET accel", "ok 7200"),
    ("GET watchdog_ms", "ok 10000"),
    ("GET lasers", "ok 2"),
    ("get SPEED", "ok 720"),
    ("GET", "error: missing argument"),
    ("GET a b", "error: too many arguments"),
    ("GET foo", "error: unknown setting foo"),
    ("GET " + "a" * 60, "error: unknown setting aaaaaaaaaaaaaaaa"),  # 64 bytes; echo cut
    ("SET", "error: missing argument"),
    ("SET speed", "error: missing argument"),
    ("SET speed 1 2", "error: too many arguments"),
    ("SET foo 1", "error: unknown setting foo"),
    ("SET speed abc", "error: bad number abc"),
    ("SET speed 0", "error: value out of range speed"),
    ("SET speed -5", "error: value out of range speed"),
    ("SET speed 36001", "error: value out of range speed"),
    ("SET accel 0", "error: value out of range accel"),
    ("SET accel 1000001", "error: value out of range accel"),
    ("SET steps_per_deg 0", "error: value out of range steps_per_deg"),
    ("SET steps_per_deg 10001", "error: value out of range steps_per_deg"),
    ("SET watchdog_ms -1", "error: value out of range watchdog_ms"),
    ("SET watchdog_ms 3600001", "error: value out of range watchdog_ms"),
    ("SET watchdog_ms 1.5", "error: bad number 1.5"),
    ("SET lasers 0", "error: value out of range lasers"),
    ("SET lasers 5", "error: value out of range lasers"),
    ("SET Speed 360.5", "ok"),
    ("GET speed", "ok 360.5"),
    ("SET lasers 3", "ok"),
    ("ID", _id_reply(3)),
    ("LASER 2 1", "ok"),
    ("STATUS", status("0.0000", 0, 1, "001")),
    Check("laser 2 on", lambda s: s.lasers[:3] == (False, False, True)),
    ("SET lasers 2", "ok"),
    Check("lowering the count switched output 2 off", lambda s: not any(s.lasers)),
    ("LASER 2", "error: laser index out of range"),
    ("SET lasers 3", "ok"),
    ("LASER 2", "ok 0"),
    ("SET lasers 2", "ok"),
    # SAVE and RESET: settings survive a reset only when saved
    ("SET speed 360", "ok"),
    ("SAVE", "ok"),
    ("SAVE 1", "error: too many arguments"),
    ("SET speed 100", "ok"),
    ("MOVE 10", "ok 10.0125"),
    ("WAIT", "ok"),
    ("LASER 1 1", "ok"),
    ("MOTOR 0", "ok"),
    ("RESET", "ok"),
    Sync(),
    ("GET speed", "ok 360"),
    ("STATUS", status("0.0000", 0, 1, "00")),
    Check("reset: lasers off, motor on", lambda s: s.motor and not any(s.lasers)),
    ("RESET 1", "error: too many arguments"),
    # quantisation with another resolution; halves round away from zero
    ("SET steps_per_deg 10", "ok"),
    ("MOVE 0.25", "ok 0.3000"),
    ("MOVE -0.25", "ok -0.3000"),
    ("MOVE 0.24", "ok 0.2000"),
    ("WAIT", "ok"),
    ("POS", "ok 0.2000"),
    ("SET steps_per_deg 5", "ok"),
    ("POS", "ok 0.4000"),  # the step count is kept
]

FACTORY: list[Step] = [
    ("GET speed", _factory("speed")),
    ("GET accel", _factory("accel")),
    ("GET steps_per_deg", "ok 8.888889"),
    ("GET watchdog_ms", "ok 10000"),
    ("GET lasers", "ok 2"),
    ("STATUS", status("0.0000", 0, 1, "00")),
]

FRAMING: list[Step] = [
    ("PING*16", "ok"),
    ("PING*16  ", "ok"),
    (cs("ping"), "ok"),
    ("PING*17", "error: checksum"),
    ("PING*", "error: checksum"),
    ("PING*abc", "error: checksum"),
    ("PING*0016", "error: checksum"),
    ("PI\rNG*16", "ok"),  # ignored CRs are not part of the checksum
    ("*0", "error: missing command"),
    # line numbers
    ("N1 PING", "error: line number without checksum"),
    (cs("N1 PING"), "ok"),
    (cs("n2 ping"), "ok"),
    (cs("N4 PING"), "error: line number expected 3"),
    (cs("N3 PING"), "ok"),
    (cs("N3 PING"), "ok"),  # resend
    (cs("N1 PING"), "error: line number expected 4"),
    ("PING", "ok"),  # unnumbered lines leave the sequence alone
    (cs("N4 LASER 0 1"), "ok"),
    (cs("N4 LASER 0 1"), "ok"),
    (cs("N5"), "error: missing command"),
    (cs("N6 FOO"), "error: unknown command FOO"),
    (cs("N6 FOO"), "error: unknown command FOO"),  # a resend gets the same error
    (cs("N1234567890 PING"), "error: bad number N1234567890"),
    (cs("N0 PING"), "ok"),  # N0 restarts the sequence
    (cs("N0 PING"), "ok"),
    (cs("N1 POS"), "ok 0.0000"),
    (cs("N2 RESET"), "ok"),
    Sync(),
    (cs("N2 RESET"), "error: line number expected 1"),  # numbering restarted
    # line length: 64 bytes are fine, 65 are not, and nothing overflows
    ("PING " + "x" * 59, "error: too many arguments"),
    ("PING " + "x" * 60, "error: line too long"),
    ("X" * 500, "error: line too long"),
    ("PING" + "\r" * 100, "ok"),
    ("PING", "ok"),
]

RESEND: list[Step] = [
    (cs("N1 MOVEBY 10"), "ok 10.0125"),
    (cs("N1 MOVEBY 10"), "ok 10.0125"),  # not executed again
    ("WAIT", "ok"),
    ("POS", "ok 10.0125"),
    (cs("N2 MOVEBY 10"), "ok 20.0250"),
    (cs("N2 MOVEBY 10"), "ok 20.0250"),
    ("WAIT", "ok"),
    ("POS", "ok 20.0250"),
    (cs("N3 MOVE x"), "error: bad number x"),
    (cs("N3 MOVE x"), "error: bad number x"),
    (cs("N4 LASER 5 1"), "error: laser index out of range"),
    (cs("N4 LASER 5 1"), "error: laser index out of range"),
    (cs("N5 POS"), "ok 20.0250"),
]

WAITING: list[Step] = [
    # a line sent during WAIT is answered after it
    ("MOVE 10", "ok 10.0125"),
    (("WAIT", "POS"), ("ok", "ok 10.0125")),
    # a resend of the pending WAIT is dropped: one reply when the move ends
    (cs("N1 MOVE 20"), "ok 20.0250"),
    ((cs("N2 WAIT"), cs("N2 WAIT")), ("ok", None)),
    (cs("N2 WAIT"), "ok"),
    # STOP is honoured during WAIT
    (cs("N3 SET speed 10"), "ok"),
    (cs("N4 MOVE 90"), "ok 90.0000"),
    (cs("N5 LASER 1 1"), "ok"),
    ("ZERO", "error: moving"),
    ("SET steps_per_deg 10", "error: moving"),
    Check("moving, laser 1 on", lambda s: s.moving and s.lasers[:2] == (False, True)),
    ((cs("N6 WAIT"), cs("N7 STOP")), ("error: stopped", "ok")),
    (cs("N7 STOP"), "ok"),
    Elapse(0.02),
    Check("stopped between 20 and 90 degrees, lasers and motor off",
          lambda s: _stopped(s, 20, 90)),
    ("MOTOR 1", "ok"),
    (("WAIT", "STOP"), ("ok", "ok")),  # nothing to wait for
]

# Real time on the firmware's clock, with small values: the watchdog switches the lasers
# off, lines restart it, blank lines do not, 0 disables it and WAIT suspends it.  simavr's
# clock runs on while this process waits for a core, so each step that must come *before*
# a deadline has at least 0.18 s to spare (a busy test machine has stalled it 0.1 s).
WATCHDOG: list[Step] = [
    ("SET watchdog_ms 300", "ok"),
    ("LASER 0 1", "ok"),
    ("LASER 1 1", "ok"),
    Elapse(0.12),
    ("LASER 0", "ok 1"),
    Elapse(0.12),
    ("LASER 1", "ok 1"),
    Elapse(0.12),
    ("LASER 0", "ok 1"),  # 0.36 s after switching on, 0.12 s after the last line
    Check("lasers on while lines come", lambda s: s.lasers[:2] == (True, True)),
    Elapse(0.5),
    Check("lasers off after 300 ms without a line", lambda s: not any(s.lasers)),
    Comment("# watchdog: lasers off"),
    ("LASER 0", "ok 0"),
    ("LASER 1", "ok 0"),
    # blank lines are no activity
    ("LASER 0 1", "ok"),
    Send(""),
    Elapse(0.12),
    Send(" \t"),
    Elapse(0.3),
    Check("lasers off despite blank lines", lambda s: not any(s.lasers)),
    Comment("# watchdog: lasers off"),
    ("LASER 0", "ok 0"),
    # 0 disables it
    ("SET watchdog_ms 0", "ok"),
    ("LASER 0 1", "ok"),
    Elapse(0.5),
    ("LASER 0", "ok 1"),
    # it leaves motion alone, is suspended during WAIT and restarts when WAIT answers
    ("SET watchdog_ms 300", "ok"),
    ("SET speed 45", "ok"),
    ("SET accel 900", "ok"),
    ("MOVE 45", "ok 45.0000"),  # 1.05 s: 0.05 s accelerating, 0.95 s at 45 deg/s, 0.05 s braking
    Send("WAIT"),
    Elapse(0.45),
    Check("lasers on during a WAIT longer than watchdog_ms",
          lambda s: s.moving and s.lasers[:2] == (True, False)),
    Reply("ok"),
    ("LASER 0", "ok 1"),
    ("POS", "ok 45.0000"),
    Elapse(0.45),
    Check("lasers off 0.45 s after WAIT", lambda s: not any(s.lasers)),
    Comment("# watchdog: lasers off"),
    ("LASER 0", "ok 0"),
    # ... and a move goes on to its end when the watchdog runs out
    ("LASER 0 1", "ok"),
    ("MOVE 0", "ok 0.0000"),
    Elapse(0.45),
    Check("still moving, lasers off", lambda s: s.moving and not any(s.lasers)),
    Comment("# watchdog: lasers off"),
    Elapse(0.8),
    ("POS", "ok 0.0000"),
]

CONTRACT: dict[str, list[Step]] = {
    "commands": COMMANDS,
    "factory": FACTORY,
    "framing": FRAMING,
    "resend": RESEND,
    "waiting": WAITING,
    "watchdog": WATCHDOG,
}


@pytest.mark.parametrize("name", list(CONTRACT))
def test_contract(board: ProtocolBoard, name: str) -> None:
    run_steps(board, CONTRACT[name])


def test_wait_lasts_as_long_as_the_move(board: ProtocolBoard) -> None:
    # 45 degrees at 90 deg/s and 900 deg/s²: 0.1 + 0.4 + 0.1 s
    for line in ("SET speed 90", "SET accel 900"):
        assert board.exchange(line) == "ok"
    assert board.exchange("MOVE 45") == "ok 45.0000"
    start = board.clock()
    assert board.exchange("WAIT") == "ok"
    took = board.clock() - start
    assert 0.5 < took < 0.8, f"[{board.kind}] WAIT took {took:.3f} s, the move 0.6 s"
    start = board.clock()
    assert board.exchange("WAIT") == "ok"
    assert board.clock() - start < 0.05, f"[{board.kind}] WAIT at rest was not immediate"


def test_retarget_during_a_move(board: ProtocolBoard) -> None:
    for line in ("SET speed 90", "SET accel 900"):
        assert board.exchange(line) == "ok"
    assert board.exchange("MOVE 90") == "ok 90.0000"
    board.elapse(0.3)
    assert board.exchange("MOVE -10") == "ok -10.0125"
    # MOVEBY counts from the new target: -89 + 44.44 steps, rounded to -45
    assert board.exchange("MOVEBY 5") == "ok -5.0625"
    assert board.exchange("WAIT") == "ok"
    assert board.exchange("POS") == "ok -5.0625"
    state = board.state()
    if state is not None:
        assert round(state.angle_deg * 3200 / 360) == -45, f"[{board.kind}] {state}"


# --------------------------------------------------------------------------- coverage


def _exchanges() -> Iterator[tuple[str, Expected]]:
    for steps in CONTRACT.values():
        for step in steps:
            if isinstance(step, tuple):
                sent, expected = step
                lines = sent if isinstance(sent, tuple) else (sent,)
                replies = expected if isinstance(sent, tuple) else (expected,)
                for line in lines:
                    yield line, None
                for reply in replies:
                    yield "", reply
            elif isinstance(step, Send):
                yield step.line, None
            elif isinstance(step, Reply):
                yield "", step.expected


def _keyword(line: str) -> str | None:
    tokens = line.split("*", 1)[0].replace("\r", "").split()
    if tokens and re.fullmatch(r"[Nn]\d+", tokens[0]):
        tokens = tokens[1:]
    return tokens[0].upper() if tokens else None


def test_contract_tables_cover_every_command_and_error_reason() -> None:
    keywords = {_keyword(line) for line, _ in _exchanges()}
    missing = set(VirtualFirmware.COMMANDS) - keywords
    assert not missing, f"commands without a contract test: {sorted(missing)}"

    reasons = [r[len("error: "):] for _, r in _exchanges()
               if isinstance(r, str) and r.startswith("error: ")]
    for reason in set(SPEC_REASONS) | set(VirtualFirmware.ERROR_REASONS):
        assert any(r == reason or r.startswith(reason + " ") for r in reasons), \
            f"error reason {reason!r} is never provoked"
    assert set(VirtualFirmware.ERROR_REASONS) == set(SPEC_REASONS)


def test_protocol_md_lists_every_command_and_reason() -> None:
    text = PROTOCOL_MD.read_text(encoding="utf-8")
    for keyword in VirtualFirmware.COMMANDS:
        assert f"| `{keyword}" in text, f"PROTOCOL.md's command table lacks {keyword}"
    for reason in SPEC_REASONS:
        assert f"| `{reason}" in text, f"PROTOCOL.md does not list error reason {reason!r}"


def test_protocol_md_example_checksums_are_right() -> None:
    text = PROTOCOL_MD.read_text(encoding="utf-8")
    examples = re.findall(r"(N\d+(?: [^*`\n]*)?)\*(\d+)", text)
    assert len(examples) >= 10
    for body, checksum in examples:
        assert cs(body) == f"{body}*{checksum}", f"wrong checksum in PROTOCOL.md: {body}*{checksum}"


# --------------------------------------------------------------------------- VirtualFirmware only
# These need the simulator's internals: a fake clock, fault knobs, the transport class.

RESEND_LOST: list[Step] = [
    (cs("N1 MOVEBY 10"), "ok 10.0125"),
    Do("lose the next reply", lambda fw: setattr(fw, "drop_next", 1)),
    (cs("N2 MOVEBY 10"), None),
    (cs("N2 MOVEBY 10"), "ok 20.0250"),
    (cs("N3 WAIT"), "ok"),
    (cs("N4 POS"), "ok 20.0250"),
]

# With a fake clock: motion and the watchdog follow it, not real time.
FAKE_CLOCK_WATCHDOG: list[Step] = [
    ("SET watchdog_ms 500", "ok"),
    ("LASER 0 1", "ok"),
    ("LASER 1 1", "ok"),
    Elapse(0.4),
    ("LASER 0", "ok 1"),  # any line restarts the watchdog
    Elapse(0.4),
    Check("lasers still on 0.4 s after the last line", lambda s: s.lasers == (True, True)),
    Elapse(0.2),
    Check("lasers off 0.6 s after the last line", lambda s: s.lasers == (False, False)),
    ("LASER 0", "ok 0"),
    ("LASER 1", "ok 0"),
    ("SET watchdog_ms 0", "ok"),
    ("LASER 0 1", "ok"),
    Elapse(3600),
    ("LASER 0", "ok 1"),  # 0 disables it
    ("SET watchdog_ms 500", "ok"),
    # the watchdog leaves motion alone
    ("MOVE 90", "ok 90.0000"),
    Elapse(0.05),
    Check("moving", lambda s: s.moving),
    Elapse(5),
    Check("move done, lasers off", lambda s: s.angle_deg == pytest.approx(90)
          and not s.moving and s.lasers == (False, False)),
    ("POS", "ok 90.0000"),
    # it is suspended during WAIT and restarts when WAIT answers
    ("SET speed 10", "ok"),
    ("LASER 0 1", "ok"),
    ("MOVE 0", "ok 0.0000"),
    Send("WAIT"),
    Until("WAIT is pending", lambda fw: fw.waiting),
    Elapse(2),
    Check("lasers on during a long WAIT", lambda s: s.lasers == (True, False)),
    Elapse(10),
    Reply("ok"),
    Check("lasers on right after WAIT", lambda s: s.lasers == (True, False)),
    Elapse(0.6),
    Check("lasers off 0.6 s after WAIT", lambda s: s.lasers == (False, False)),
]

STALL: list[Step] = [
    Do("hang after 2 more lines", lambda fw: setattr(fw, "stall_after", 2)),
    ("PING", "ok"),
    ("PING", "ok"),
    ("PING", None),
    (cs("N1 PING"), None),
]

VIRTUAL_ONLY: dict[str, tuple[list[Step], bool]] = {  # name -> (steps, fake clock)
    "resend_lost": (RESEND_LOST, False),
    "watchdog_fake_clock": (FAKE_CLOCK_WATCHDOG, True),
    "stall": (STALL, False),
}


@pytest.mark.parametrize("name", list(VIRTUAL_ONLY))
def test_virtual_only_scenario(
        name: str, make_virtual_board: Callable[..., VirtualBoard]) -> None:
    steps, fake = VIRTUAL_ONLY[name]
    run_steps(make_virtual_board(clock=FakeClock() if fake else None), steps)


# --------------------------------------------------------------------------- VirtualFirmware only:
# motion profile (fake clock)


def _moving_firmware() -> tuple[VirtualFirmware, VirtualSerial, FakeClock]:
    clock = FakeClock(0.0)
    fw = VirtualFirmware(clock=clock)
    return fw, VirtualSerial(fw, timeout=2.0), clock


def _send(port: VirtualSerial, line: str) -> str | None:
    port.write(line.encode() + b"\n")
    port.timeout = 2.0
    raw = port.readline()
    return raw[:-1].decode() if raw.endswith(b"\n") else None


def test_motion_follows_a_trapezoidal_profile() -> None:
    fw, port, clock = _moving_firmware()
    try:
        # 720 deg/s, 7200 deg/s²: 0.1 s and 36 degrees to reach speed, 18 degrees cruising
        assert _send(port, "MOVE 90") == "ok 90.0000"
        expected = {0.0: 0.0, 0.05: 9.0, 0.1: 36.0, 0.1125: 45.0, 0.125: 54.0,
                    0.175: 81.0, 0.2251: 90.0, 1.0: 90.0}
        for t, angle in expected.items():
            assert fw.state_at(t).angle_deg == pytest.approx(angle, abs=1e-6), t
        assert fw.state_at(0.2).moving and not fw.state_at(0.2251).moving
        clock.advance(0.05)
        assert _send(port, "POS") == f"ok {round(9.0 * 3200 / 360) / (3200 / 360):.4f}"
    finally:
        port.close()
        fw.close()


def test_retarget_brakes_then_returns_smoothly() -> None:
    fw, port, clock = _moving_firmware()
    try:
        assert _send(port, "MOVE 90") == "ok 90.0000"
        clock.advance(0.05)  # at 9 degrees, 360 deg/s
        assert _send(port, "MOVE 0") == "ok 0.0000"
        times = [0.05 + i * 0.001 for i in range(400)]
        angles = [fw.state_at(t).angle_deg for t in times]
        assert max(angles) == pytest.approx(18.0, abs=1e-3)  # braking takes another 9 degrees
        assert angles[-1] == 0.0
        assert max(abs(b - a) for a, b in itertools.pairwise(angles)) < 0.8
    finally:
        port.close()
        fw.close()


def test_lowering_speed_during_a_move_slows_down_without_reversing() -> None:
    fw, port, clock = _moving_firmware()
    try:
        assert _send(port, "MOVE 360") == "ok 360.0000"
        clock.advance(0.3)  # cruising at 720 deg/s
        assert _send(port, "SET speed 100") == "ok"
        assert _send(port, "MOVE 360") == "ok 360.0000"
        times = [0.3 + i * 0.01 for i in range(400)]
        angles = [fw.state_at(t).angle_deg for t in times]
        assert all(b >= a - 1e-9 for a, b in itertools.pairwise(angles))
        assert angles[-1] == pytest.approx(360.0)
        end = next(t for t in times if not fw.state_at(t).moving)
        assert 1.7 < end < 2.0  # 180 degrees left, mostly at 100 deg/s
    finally:
        port.close()
        fw.close()


def test_garbage_comes_before_a_reply_on_the_same_line() -> None:
    fw = VirtualFirmware(garbage=1.0, seed=4)
    port = VirtualSerial(fw, timeout=2.0)
    try:
        lines = []
        for _ in range(20):
            port.write(b"PING\n")
            lines.append(port.readline())
        assert all(raw.endswith(b"ok\n") and len(raw) > 3 for raw in lines)
        assert any(b > 0x7E for raw in lines for b in raw)  # some of it is not even ASCII
    finally:
        port.close()
        fw.close()


# --------------------------------------------------------------------------- VirtualFirmware only:
# transport (VirtualSerial, sim:// URLs)


@pytest.fixture
def port() -> Iterator[VirtualSerial]:
    fw = VirtualFirmware()
    p = VirtualSerial(fw, timeout=0.1)
    yield p
    p.close()
    fw.close()


def test_read_honours_timeout_and_returns_short(port: VirtualSerial) -> None:
    t0 = time.monotonic()
    assert port.read(10) == b""
    assert 0.08 < time.monotonic() - t0 < 0.5
    port.write(b"PING\n")
    t0 = time.monotonic()
    assert port.read(100) == b"ok\n"  # short: the time ran out
    assert time.monotonic() - t0 >= 0.08
    port.timeout = 0
    assert port.read(1) == b""


def test_readline_in_waiting_and_reset(port: VirtualSerial) -> None:
    port.timeout = 1.0
    port.write(b"ID\n")
    assert port.readline().startswith(b"ok name=triscan-virtual")
    port.write(b"PING\n")
    end = time.monotonic() + 1.0
    while port.in_waiting < 3 and time.monotonic() < end:
        time.sleep(0.001)
    assert port.in_waiting == 3
    port.reset_input_buffer()
    assert port.in_waiting == 0
    port.reset_output_buffer()
    assert port.out_waiting == 0


def test_blocking_read_waits_for_all_bytes(port: VirtualSerial) -> None:
    port.timeout = None

    def later() -> None:
        time.sleep(0.05)
        port.write(b"PING\nPING\n")

    threading.Thread(target=later).start()
    assert port.read(6) == b"ok\nok\n"


def test_closed_or_unplugged_port_raises(port: VirtualSerial) -> None:
    port.close()
    assert not port.is_open
    with pytest.raises(serial.SerialException):
        port.write(b"PING\n")
    with pytest.raises(serial.SerialException):
        port.read(1)
    port.open()
    port.disconnect()
    with pytest.raises(serial.SerialException):
        port.write(b"PING\n")
    with pytest.raises(serial.SerialException):
        port.read(1)


def test_sim_url_creates_a_firmware_with_the_knobs() -> None:
    register()
    p = serial.serial_for_url("sim://?lasers=2&seed=1&drop=0.1&garbage=0.1&stall_after=5",
                              timeout=1)
    try:
        fw = p.firmware
        assert isinstance(fw, VirtualFirmware)
        assert (fw.drop_reply, fw.garbage, fw.stall_after) == (0.1, 0.1, 5)
        assert p.port.startswith("sim://") and p.timeout == 1
    finally:
        p.close()
    assert parse_url("sim://board1?lasers=4&seed=none&protocol=2") == {
        "lasers": 4, "seed": None, "protocol": 2}


@pytest.mark.parametrize("url, words", [
    ("sim://?foo=1", ["unknown option 'foo'", "known options"]),
    ("sim://?drop=x", ["bad value 'x'", "'drop'"]),
    ("sim://?drop=2", ["'drop'", "probability"]),
    ("sim://?seed=1&seed=2", ["'seed' given twice"]),
    ("sim://?lasers=7", ["lasers"]),
    ("sim://x/y", ["path"]),
])
def test_sim_url_rejects_bad_options(url: str, words: list[str]) -> None:
    register()
    with pytest.raises(ValueError) as info:
        serial.serial_for_url(url)
    for word in words:
        assert word in str(info.value)
