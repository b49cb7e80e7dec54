"""Protocol tests: ``firmware/PROTOCOL.md`` as (sent, reply) tables run against VirtualFirmware.

Each scenario is a list of steps run on a fresh firmware through a
`VirtualSerial`.  A step is a ``(sent, expected)`` pair, or a tuple of lines
sent at once with the tuple of replies expected (pipelining during ``WAIT``),
or an action on the clock or the firmware.  A final test checks that the
tables together use every command the firmware implements and provoke every
error reason the protocol lists.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import serial

from sim.firmware import VirtualFirmware
from sim.transport import VirtualSerial
from sim.urlhandler import register
from sim.urlhandler.protocol_sim import parse_url

PROTOCOL_MD = Path(__file__).resolve().parents[1] / "firmware" / "PROTOCOL.md"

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


Expected = str | re.Pattern[str] | None  # None: no reply at all


@dataclass(frozen=True)
class Advance:
    """Move the fake clock on."""

    seconds: float


@dataclass(frozen=True)
class Check:
    """Assert something about the firmware's state."""

    what: str
    predicate: Callable[[VirtualFirmware], bool]


@dataclass(frozen=True)
class Until:
    """Wait (real time, bounded) until a condition holds."""

    what: str
    predicate: Callable[[VirtualFirmware], bool]


@dataclass(frozen=True)
class Send:
    """Send a line without reading its reply (it is read by a later `Reply`)."""

    line: str


@dataclass(frozen=True)
class Reply:
    """Read one reply sent for an earlier `Send`."""

    expected: Expected


@dataclass(frozen=True)
class Do:
    """Change the firmware (fault knobs)."""

    what: str
    action: Callable[[VirtualFirmware], None]


Step = (tuple[str, Expected] | tuple[tuple[str, ...], tuple[Expected, ...]]
        | Advance | Check | Until | Send | Reply | Do)

NO_REPLY_WAIT_S = 0.15


def read_reply(port: VirtualSerial, timeout: float) -> str | None:
    """The next line that is not a comment, without its newline; None on timeout."""
    port.timeout = timeout
    while True:
        raw = port.readline()
        if not raw.endswith(b"\n"):
            return None
        if not raw.startswith(b"#"):
            return raw[:-1].decode("latin-1")


def check_reply(sent: str, got: str | None, expected: Expected) -> None:
    if expected is None:
        assert got is None, f"{sent!r}: expected no reply, got {got!r}"
    elif isinstance(expected, re.Pattern):
        assert got is not None and expected.fullmatch(got), \
            f"{sent!r}: got {got!r}, expected /{expected.pattern}/"
    else:
        assert got == expected, f"{sent!r}: got {got!r}, expected {expected!r}"


def expect_protocol(steps: list[Step], *, clock: FakeClock | None = None) -> VirtualFirmware:
    """Run a scenario on a fresh firmware; return the firmware (closed) for further checks."""
    fw = VirtualFirmware(clock=clock) if clock is not None else VirtualFirmware()
    port = VirtualSerial(fw, timeout=2.0)
    try:
        for step in steps:
            if isinstance(step, Advance):
                assert clock is not None
                clock.advance(step.seconds)
            elif isinstance(step, Check):
                assert step.predicate(fw), f"check failed: {step.what}"
            elif isinstance(step, Until):
                end = time.monotonic() + 2.0
                while not step.predicate(fw):
                    assert time.monotonic() < end, f"timed out waiting until {step.what}"
                    time.sleep(0.002)
            elif isinstance(step, Do):
                step.action(fw)
            elif isinstance(step, Send):
                port.write(step.line.encode("latin-1") + b"\n")
            elif isinstance(step, Reply):
                wait = NO_REPLY_WAIT_S if step.expected is None else 5.0
                check_reply("(earlier line)", read_reply(port, wait), step.expected)
            else:
                sent, expected = step
                lines = sent if isinstance(sent, tuple) else (sent,)
                replies = expected if isinstance(sent, tuple) else (expected,)
                port.write(b"".join(line.encode("latin-1") + b"\n" for line in lines))
                for exp in replies:
                    wait = NO_REPLY_WAIT_S if exp is None else 5.0
                    check_reply(" / ".join(lines), read_reply(port, wait), exp)
    finally:
        port.close()
        fw.close()
    return fw


def status(pos: str, moving: int, motor: int, lasers: str) -> str:
    return f"ok pos={pos} moving={moving} motor={motor} lasers={lasers}"


# --------------------------------------------------------------------------- scenarios

COMMANDS: list[Step] = [
    ("PING", "ok"),
    ("ping", "ok"),
    (" \tPiNg  ", "ok"),
    ("PI\rNG\r", "ok"),  # CRs are ignored anywhere
    ("PING 1", "error: too many arguments"),
    ("", None),
    ("  \t ", None),
    ("ID", "ok name=triscan-virtual version=0.1.0 protocol=1 lasers=2"),
    ("id x", "error: too many arguments"),
    ("FOO", "error: unknown command FOO"),
    ("ABCDEFGHIJKLMNOPQRSTUVWXYZ", "error: unknown command ABCDEFGHIJKLMNOP"),
    ("\xffPING", "error: unknown command ?PING"),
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
    ("MOTOR 2", "error: bad number 2"),
    ("MOTOR on", "error: bad number on"),
    ("MOTOR", "error: missing argument"),
    ("MOTOR 1 1", "error: too many arguments"),
    ("MOTOR 1", "ok"),
    # lasers
    ("LASER 0 1", "ok"),
    ("LASER 0", "ok 1"),
    ("LASER 1", "ok 0"),
    ("STATUS", status("0.0000", 0, 1, "10")),
    ("LASER 1 1", "ok"),
    ("STATUS", status("0.0000", 0, 1, "11")),
    ("laser 0 0", "ok"),
    ("STATUS", status("0.0000", 0, 1, "01")),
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
    ("MOVE 90", "ok 90.0000"),
    ("STATUS", re.compile(r"ok pos=\d+\.\d{4} moving=1 motor=1 lasers=11")),
    ("STOP", "ok"),
    ("STATUS", re.compile(r"ok pos=\d+\.\d{4} moving=0 motor=0 lasers=00")),
    Check("the table stopped short of 90 degrees",
          lambda fw: (s := fw.state_at()).angle_deg < 90 and not s.moving),
    ("LASER 0", "ok 0"),
    ("STOP 1", "error: too many arguments"),
    ("MOVE 0", "error: motor disabled"),
    ("MOTOR 1", "ok"),
    ("MOVE 0", "ok 0.0000"),
    ("SET speed 720", "ok"),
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
    ("SET accel 0", "error: value out of range accel"),
    ("SET steps_per_deg 0", "error: value out of range steps_per_deg"),
    ("SET watchdog_ms -1", "error: value out of range watchdog_ms"),
    ("SET watchdog_ms 1.5", "error: bad number 1.5"),
    ("SET lasers 0", "error: value out of range lasers"),
    ("SET lasers 5", "error: value out of range lasers"),
    ("SET Speed 360.5", "ok"),
    ("GET speed", "ok 360.5"),
    ("SET lasers 3", "ok"),
    ("ID", "ok name=triscan-virtual version=0.1.0 protocol=1 lasers=3"),
    ("LASER 2 1", "ok"),
    ("STATUS", status("0.0000", 0, 1, "001")),
    ("SET lasers 2", "ok"),
    ("LASER 2", "error: laser index out of range"),
    ("SET lasers 3", "ok"),
    ("LASER 2", "ok 0"),  # lowering the count switched output 2 off
    ("SET lasers 2", "ok"),
    # SAVE and RESET: settings survive a reset only when saved
    ("SET speed 360", "ok"),
    ("SAVE", "ok"),
    ("SAVE 1", "error: too many arguments"),
    ("SET speed 100", "ok"),
    ("MOVE 10", "ok 10.0125"),
    ("WAIT", "ok"),
    ("LASER 1 1", "ok"),
    ("RESET", "ok"),
    ("GET speed", "ok 360"),
    ("STATUS", status("0.0000", 0, 1, "00")),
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

FRAMING: list[Step] = [
    ("PING*16", "ok"),
    ("PING*16  ", "ok"),
    (cs("ping"), "ok"),
    ("PING*17", "error: checksum"),
    ("PING*", "error: checksum"),
    ("PING*abc", "error: checksum"),
    ("PING*0016", "error: checksum"),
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
    Do("lose the next reply", lambda fw: setattr(fw, "drop_next", 1)),
    (cs("N4 MOVEBY 10"), None),
    (cs("N4 MOVEBY 10"), "ok 30.0375"),
    (cs("N5 WAIT"), "ok"),
    (cs("N6 POS"), "ok 30.0375"),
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
    ((cs("N6 WAIT"), cs("N7 STOP")), ("error: stopped", "ok")),
    (cs("N7 STOP"), "ok"),
    Check("stopped between 20 and 90 degrees, lasers and motor off",
          lambda fw: (s := fw.state_at()).moving is False and 20 < s.angle_deg < 90
          and s.lasers == (False, False) and s.motor is False),
    ("MOTOR 1", "ok"),
    (("WAIT", "STOP"), ("ok", "ok")),  # nothing to wait for
]

# With a fake clock: motion and the watchdog follow it, not real time.
WATCHDOG: list[Step] = [
    ("SET watchdog_ms 500", "ok"),
    ("LASER 0 1", "ok"),
    ("LASER 1 1", "ok"),
    Advance(0.4),
    ("LASER 0", "ok 1"),  # any line restarts the watchdog
    Advance(0.4),
    Check("lasers still on 0.4 s after the last line", lambda fw: fw.state_at().lasers
          == (True, True)),
    Advance(0.2),
    Check("lasers off 0.6 s after the last line", lambda fw: fw.state_at().lasers
          == (False, False)),
    ("LASER 0", "ok 0"),
    ("LASER 1", "ok 0"),
    ("SET watchdog_ms 0", "ok"),
    ("LASER 0 1", "ok"),
    Advance(3600),
    ("LASER 0", "ok 1"),  # 0 disables it
    ("SET watchdog_ms 500", "ok"),
    # the watchdog leaves motion alone
    ("MOVE 90", "ok 90.0000"),
    Advance(0.05),
    Check("moving", lambda fw: fw.state_at().moving),
    Advance(5),
    Check("move done, lasers off", lambda fw: (s := fw.state_at()).angle_deg
          == pytest.approx(90) and not s.moving and s.lasers == (False, False)),
    ("POS", "ok 90.0000"),
    # it is suspended during WAIT and restarts when WAIT answers
    ("SET speed 10", "ok"),
    ("LASER 0 1", "ok"),
    ("MOVE 0", "ok 0.0000"),
    Send("WAIT"),
    Until("WAIT is pending", lambda fw: fw.waiting),
    Advance(2),
    Check("lasers on during a long WAIT", lambda fw: fw.state_at().lasers == (True, False)),
    Advance(10),
    Reply("ok"),
    Check("lasers on right after WAIT", lambda fw: fw.state_at().lasers == (True, False)),
    Advance(0.6),
    Check("lasers off 0.6 s after WAIT", lambda fw: fw.state_at().lasers == (False, False)),
]

STALL: list[Step] = [
    Do("hang after 2 more lines", lambda fw: setattr(fw, "stall_after", 2)),
    ("PING", "ok"),
    ("PING", "ok"),
    ("PING", None),
    (cs("N1 PING"), None),
]

SCENARIOS: dict[str, tuple[list[Step], bool]] = {  # name -> (steps, fake clock)
    "commands": (COMMANDS, False),
    "framing": (FRAMING, False),
    "resend": (RESEND, False),
    "waiting": (WAITING, False),
    "watchdog": (WATCHDOG, True),
    "stall": (STALL, False),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_protocol_scenario(name: str) -> None:
    steps, fake = SCENARIOS[name]
    expect_protocol(steps, clock=FakeClock() if fake else None)


def _exchanges() -> Iterator[tuple[str, Expected]]:
    for steps, _ in SCENARIOS.values():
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


def test_tables_cover_every_command_and_error_reason() -> None:
    keywords = {_keyword(line) for line, _ in _exchanges()}
    missing = set(VirtualFirmware.COMMANDS) - keywords
    assert not missing, f"commands without a protocol test: {sorted(missing)}"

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


# --------------------------------------------------------------------------- motion profile


def _moving_firmware() -> tuple[VirtualFirmware, VirtualSerial, FakeClock]:
    clock = FakeClock(0.0)
    fw = VirtualFirmware(clock=clock)
    return fw, VirtualSerial(fw, timeout=2.0), clock


def _send(port: VirtualSerial, line: str) -> str | None:
    port.write(line.encode() + b"\n")
    return read_reply(port, 2.0)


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


# --------------------------------------------------------------------------- transport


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
