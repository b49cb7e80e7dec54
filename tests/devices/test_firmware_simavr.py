"""Robustness of the real C firmware under simavr, checked at the pins.

The firmware (``firmware/build/triscan.elf``) runs in the simavr harness; the
tests talk to it through the harness's pty with pyserial or `Controller`, as a
host talks to ``/dev/ttyACM0``, and look at what the MCU's pins did
(`SimavrBoard.steps`, ``.pulses``, ``.lasers``, ``.enabled``,
``.laser_events``).  Times are simulated MCU time, which is what the
firmware's timers count.  Skipped only where the AVR toolchain or simavr is
missing (see ``tests/conftest.py``); a firmware that does not build fails.
"""

from __future__ import annotations

import random
import re
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from scanner.devices.controller import Controller
from sim.simavr import SimavrBoard

SPD = 3200 / 360  # microsteps per degree, the factory steps_per_deg
REPLY_RE = re.compile(r"ok(?: [!-~][ -~]*)?|error: [!-~][ -~]*")
MAX_REPLY = 80  # PROTOCOL.md section 3
RX_BUFFER = 64  # bytes the Uno's receive buffer holds (section 3.1)


class _Simulator:
    """The module's simulator, started again when a test left the firmware dead."""

    def __init__(self, elf: Path, harness: Path) -> None:
        self._elf, self._harness = elf, harness
        self.board: SimavrBoard | None = None

    def get(self) -> SimavrBoard:
        if self.board is None or not self.board.running:
            self.close()
            self.board = SimavrBoard(self._elf, self._harness, steps_per_deg=SPD)
        return self.board

    def close(self) -> None:
        if self.board is not None:
            self.board.close()
            self.board = None


@pytest.fixture(scope="module")
def _simulator(simavr_binaries: tuple[Path, Path]) -> Iterator[_Simulator]:
    simulator = _Simulator(*simavr_binaries)
    yield simulator
    simulator.close()


def _open_fresh(board: SimavrBoard) -> serial.Serial:
    """A port to the firmware just after ``RESET``; AssertionError if it does not answer."""
    p = serial.Serial(board.port, 115200, timeout=2.0)
    try:
        p.write(b"\nSTOP\n")  # ends a partial line and any pending WAIT
        drain(p)
        assert ask(p, "RESET") == "ok", "no 'ok' for RESET"
        sync(p)
    except BaseException:
        p.close()
        raise
    return p


@pytest.fixture
def sim(_simulator: _Simulator) -> SimavrBoard:
    """The simulator, with a firmware that answers (a new one if the last test hung it)."""
    board = _simulator.get()
    try:
        _open_fresh(board).close()
    except (AssertionError, serial.SerialException) as exc:
        warnings.warn(f"firmware unresponsive after the previous test ({exc}); "
                      "started a new simulator", stacklevel=1)
        _simulator.close()
        board = _simulator.get()
    return board


@pytest.fixture
def port(sim: SimavrBoard) -> Iterator[serial.Serial]:
    """An open port to a freshly reset firmware."""
    p = _open_fresh(sim)
    try:
        yield p
    finally:
        p.close()
    assert sim.running, "the simavr harness stopped (did the firmware crash?)"


# --------------------------------------------------------------------------- helpers


def read_reply(p: serial.Serial, timeout: float = 3.0) -> str | None:
    """The next non-comment line without its line end, None on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        p.timeout = max(0.0, deadline - time.monotonic())
        raw = p.readline()
        if not raw.endswith(b"\n"):
            return None
        if not raw.startswith(b"#"):
            return raw.rstrip(b"\n").removesuffix(b"\r").decode("latin-1")


def ask(p: serial.Serial, line: str | bytes, timeout: float = 3.0) -> str | None:
    """Send one line, return its reply."""
    data = line if isinstance(line, bytes) else line.encode("latin-1")
    p.write(data + b"\n")
    return read_reply(p, timeout)


def drain(p: serial.Serial, quiet: float = 0.1) -> list[bytes]:
    """Read lines until ``quiet`` seconds pass without one."""
    lines = []
    p.timeout = quiet
    while (raw := p.readline()).endswith(b"\n"):
        lines.append(raw)
    return lines


def sync(p: serial.Serial) -> None:
    """PING until answered, then drop late answers (after RESET the board restarts)."""
    p.reset_input_buffer()
    p.write(b"\n")
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        p.write(b"PING\n")
        reply = read_reply(p, 0.25)
        while reply is not None and reply != "ok":
            reply = read_reply(p, 0.25)
        if reply == "ok":
            drain(p, 0.05)
            return
    raise AssertionError("the firmware does not answer PING")


def cs(body: str) -> str:
    value = 0
    for byte in body.encode("latin-1"):
        value ^= byte
    return f"{body}*{value}"


def pins(sim: SimavrBoard) -> tuple[int, int, tuple[bool, ...], bool]:
    """``(steps, pulses, lasers, enabled)`` once every pin change made so far has been read."""
    sim.state_at()  # waits for the harness's next tick
    return sim.steps, sim.pulses, tuple(sim.lasers), sim.enabled


def elapse(sim: SimavrBoard, seconds: float) -> None:
    """Wait until ``seconds`` of simulated time have passed."""
    end = sim.sim_us + seconds * 1e6
    wall_end = time.monotonic() + 20 * seconds + 5
    while sim.sim_us < end:
        assert time.monotonic() < wall_end, "simulated time does not advance"
        time.sleep(0.001)


def write_paced(p: serial.Serial, sim: SimavrBoard, data: bytes) -> None:
    """Write ``data`` no faster than the UART takes it.

    simavr's pty bridge (uart_pty, a 512-byte FIFO) stalls for good when much more
    than 512 bytes are written at once, whatever the firmware does; a real UART
    would take them at 86.8 us a byte anyway.
    """
    for i in range(0, len(data), 256):
        p.write(data[i:i + 256])
        elapse(sim, 256 * 86.8e-6 * 1.5)


def assert_well_formed(reply: str | None, sent: object) -> None:
    assert reply is not None, f"no reply to {sent!r}"
    assert len(reply) <= MAX_REPLY, f"reply to {sent!r} longer than {MAX_REPLY} bytes: {reply!r}"
    assert REPLY_RE.fullmatch(reply), f"malformed reply to {sent!r}: {reply!r}"


# --------------------------------------------------------------------------- line noise


@pytest.mark.parametrize("length", [1, 10, 63, 64, 65, 200, 1000])
def test_garbage_then_newline_then_ping(sim: SimavrBoard, port: serial.Serial,
                                        length: int) -> None:
    rng = random.Random(length)
    # any byte but LF, and surely a NUL and a 0xFF in it
    junk = bytearray(rng.choice([b for b in range(256) if b != 0x0A]) for _ in range(length))
    junk[0], junk[-1] = 0x00, 0xFF
    write_paced(port, sim, bytes(junk) + b"\n")
    port.write(b"PING\n")
    replies = [r for raw in drain(port, 0.3) if not raw.startswith(b"#")
               for r in [raw.rstrip(b"\n").removesuffix(b"\r").decode("latin-1")]]
    assert replies, "no reply at all"
    assert replies[-1] == "ok", f"PING after {length} bytes of noise: {replies!r}"
    assert len(replies) <= 2, f"more than one reply to one noisy line: {replies!r}"
    for reply in replies[:-1]:
        assert_well_formed(reply, bytes(junk))
        assert reply.startswith("error: "), f"noise was executed: {reply!r}"
    if len(junk) - junk.count(0x0D) > 64:  # ignored CRs do not count towards the length
        assert replies[:-1] == ["error: line too long"], replies
    assert ask(port, "PING") == "ok"
    assert ask(port, "STATUS") == "ok pos=0.0000 moving=0 motor=1 lasers=00"


def test_noise_is_echoed_printable_and_short(port: serial.Serial) -> None:
    assert ask(port, b"\x00\xff\x7f\x1bPING") == "error: unknown command ????PING"
    assert ask(port, b"MOVE \x00" + b"\xfe" * 20) == "error: bad number ????????????????"
    assert ask(port, b"GET sp\x00eed") == "error: unknown setting sp?eed"
    assert ask(port, "PING") == "ok"


@pytest.mark.parametrize("length", [65, 200])
def test_over_long_line_then_next_line_fine(port: serial.Serial, length: int) -> None:
    line = ("MOVE 10 " + "x" * length)[:length]
    assert ask(port, line) == "error: line too long"
    assert ask(port, "POS") == "ok 0.0000"  # the long MOVE was not executed
    assert ask(port, "PING " + "y" * 59) == "error: too many arguments"  # 64 bytes: fine
    assert ask(port, "PING") == "ok"


# --------------------------------------------------------------------------- many lines


def test_2000_commands_in_a_row(sim: SimavrBoard, port: serial.Serial) -> None:
    laser = [False, False]
    n = 0
    for i in range(2000):
        kind = i % 5
        if kind == 0:
            line, want = "PING", "ok"
        elif kind == 1:
            line, want = "POS", "ok 0.0000"
        elif kind == 2:
            j = (i // 5) % 2
            laser[j] = not laser[j]
            line, want = f"LASER {j} {int(laser[j])}", "ok"
        elif kind == 3:
            j = (i // 10) % 2
            line, want = f"LASER {j}", f"ok {int(laser[j])}"
        else:  # numbered and checksummed, so the sequence is checked too
            n += 1
            line, want = cs(f"N{n} PING"), "ok"
        got = ask(port, line)
        assert got == want, f"command {i}: {line!r} got {got!r}, expected {want!r}"
    bits = "".join(str(int(on)) for on in laser)
    assert ask(port, "STATUS") == f"ok pos=0.0000 moving=0 motor=1 lasers={bits}"
    assert pins(sim)[2][:2] == tuple(laser)


def test_burst_that_fits_the_receive_buffer(port: serial.Serial) -> None:
    # PROTOCOL.md 3.1: one line at a time, the Uno's receive buffer holds 64 bytes.
    # A burst within those 64 bytes must come back complete and in order.
    exchanges = [("PING", "ok"), ("LASER 0 1", "ok"), ("POS", "ok 0.0000"),
                 ("LASER 0", "ok 1"), ("GET lasers", "ok 2"), ("ID", None),
                 ("LASER 0 0", "ok"), ("LASER 1", "ok 0")]
    burst = b"".join(line.encode() + b"\n" for line, _ in exchanges)
    assert len(burst) <= RX_BUFFER
    port.write(burst)
    for line, want in exchanges:
        got = read_reply(port)
        assert_well_formed(got, line)
        if want is not None:
            assert got == want, f"{line!r} in a burst: got {got!r}, expected {want!r}"
    assert drain(port, 0.1) == []


def test_50_pings_at_once(port: serial.Serial) -> None:
    # Beyond the contract (section 3.1 promises nothing about pipelining): 250 bytes at
    # once.  Each reply ("ok") is shorter than its line, so a firmware that answers at
    # once keeps up with the incoming bytes and never overruns its receive buffer.
    port.write(b"PING\n" * 50)
    replies = [read_reply(port) for _ in range(50)]
    assert replies == ["ok"] * 50
    assert drain(port, 0.1) == []


def test_numbered_lines_in_bursts_of_64_bytes(port: serial.Serial) -> None:
    lines = [cs(f"N{n} PING") for n in range(1, 51)]
    replies: list[str | None] = []
    while lines:
        chunk: list[str] = []
        while lines and sum(len(x) + 1 for x in chunk) + len(lines[0]) + 1 <= RX_BUFFER:
            chunk.append(lines.pop(0))
        port.write(b"".join(x.encode() + b"\n" for x in chunk))
        replies += [read_reply(port) for _ in chunk]
    assert replies == ["ok"] * 50
    assert ask(port, cs("N51 POS")) == "ok 0.0000"


# --------------------------------------------------------------------------- the host's port


def test_closing_and_reopening_the_port_keeps_the_state(sim: SimavrBoard,
                                                        port: serial.Serial) -> None:
    port.close()  # only one reader on the pty at a time
    with Controller(sim.port, timeout=1.0, move_timeout=10.0) as ctl:
        assert ctl.info.protocol == 1
        assert ctl.move_to(30) == 30.0375
        ctl.set_setting("speed", 123.5)
        ctl.set_laser(1, True)
    steps = pins(sim)[0]
    with Controller(sim.port, timeout=1.0, move_timeout=10.0) as ctl:
        assert ctl.position() == 30.0375
        assert ctl.get_setting("speed") == "123.5"
        assert ctl.status()["lasers"] == (False, False)  # connecting switches them off
        assert ctl.move_by(-30) == 0.0
    after = pins(sim)
    assert after[0] - steps == -267
    assert not any(after[2])
    port.open()  # for the fixture's teardown


# --------------------------------------------------------------------------- laser watchdog


def test_watchdog_switches_the_laser_pins_off(sim: SimavrBoard, port: serial.Serial) -> None:
    assert ask(port, "SET watchdog_ms 300") == "ok"
    events = len(sim.laser_events)
    assert ask(port, "LASER 0 1") == "ok"
    assert ask(port, "LASER 1 1") == "ok"
    assert pins(sim)[2][:2] == (True, True)
    elapse(sim, 0.6)
    assert pins(sim)[2] == (False,) * 4
    new = sim.laser_events[events:]
    rises = {i: t for t, i, level in new if level}
    falls = {i: t for t, i, level in new if not level}
    assert set(rises) == set(falls) == {0, 1}, new
    # 300 ms after the last line (LASER 1 1)
    for i in (0, 1):
        assert 0.28 < (falls[i] - rises[1]) / 1e6 < 0.36, new
    port.timeout = 1.0
    assert port.readline().removesuffix(b"\n").removesuffix(b"\r") == b"# watchdog: lasers off"
    assert ask(port, "LASER 0") == "ok 0"


def test_watchdog_spares_lasers_during_wait(sim: SimavrBoard, port: serial.Serial) -> None:
    for line in ("SET watchdog_ms 300", "SET speed 90", "SET accel 900", "LASER 0 1"):
        assert ask(port, line) == "ok"
    assert ask(port, "MOVE 90") == "ok 90.0000"  # 1.1 s
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    assert pins(sim)[2][0], "laser switched off during WAIT"
    elapse(sim, 0.45)
    assert not pins(sim)[2][0], "laser still on 0.45 s after WAIT"


# --------------------------------------------------------------------------- motion at the pins


def test_step_pulses_follow_moves(sim: SimavrBoard, port: serial.Serial) -> None:
    steps0, pulses0, _, enabled = pins(sim)
    assert enabled
    assert ask(port, "MOVE 90") == "ok 90.0000"
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    steps, pulses, _, _ = pins(sim)
    assert (steps - steps0, pulses - pulses0) == (800, 800)  # + is DIR high
    assert ask(port, "MOVE 0") == "ok 0.0000"
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    steps, pulses, _, _ = pins(sim)
    assert (steps - steps0, pulses - pulses0) == (0, 1600)
    assert ask(port, "MOVEBY -45") == "ok -45.0000"
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    steps, pulses, _, _ = pins(sim)
    assert (steps - steps0, pulses - pulses0) == (-400, 2000)  # every pulse with DIR low
    assert ask(port, "MOVE 10") == "ok 10.0125"
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    assert pins(sim)[0] - steps0 == 89
    assert ask(port, "POS") == "ok 10.0125"


def test_retarget_and_moveby_during_a_move_at_the_pins(sim: SimavrBoard,
                                                       port: serial.Serial) -> None:
    steps0 = pins(sim)[0]
    for line in ("SET speed 90", "SET accel 900"):
        assert ask(port, line) == "ok"
    assert ask(port, "MOVE 90") == "ok 90.0000"
    elapse(sim, 0.3)
    assert ask(port, "MOVE -10") == "ok -10.0125"
    assert ask(port, "MOVEBY 5") == "ok -5.0625"
    assert ask(port, "WAIT", timeout=5.0) == "ok"
    assert pins(sim)[0] - steps0 == -45
    assert ask(port, "POS") == "ok -5.0625"


@pytest.mark.parametrize("how", ["STOP", "MOTOR 0"])
def test_stop_mid_move_stops_the_pulses(sim: SimavrBoard, port: serial.Serial,
                                        how: str) -> None:
    steps0 = pins(sim)[0]
    for line in ("SET speed 90", "SET accel 900", "LASER 0 1"):
        assert ask(port, line) == "ok"
    assert ask(port, "MOVE 90") == "ok 90.0000"
    elapse(sim, 0.3)
    assert ask(port, how) == "ok"
    steps, pulses, lasers, enabled = pins(sim)
    assert 0 < steps - steps0 < 800
    elapse(sim, 0.2)
    later = pins(sim)
    assert later[:2] == (steps, pulses), f"pulses went on after {how}"
    assert not enabled
    assert lasers[0] is (how == "MOTOR 0")  # MOTOR 0 leaves the lasers alone
    pos = ask(port, "POS")
    assert pos == f"ok {(steps - steps0) / SPD:.4f}", "POS differs from the pulses sent"
    assert ask(port, "STATUS") == (f"ok pos={(steps - steps0) / SPD:.4f} moving=0 motor=0 "
                                   f"lasers={int(lasers[0])}0")


def test_laser_pins_follow_laser_commands(sim: SimavrBoard, port: serial.Serial) -> None:
    assert ask(port, "SET lasers 4") == "ok"
    for i in range(4):
        assert ask(port, f"LASER {i} 1") == "ok"
        assert pins(sim)[2] == tuple(j == i for j in range(4)), f"LASER {i} 1"
        assert ask(port, f"LASER {i} 0") == "ok"
        assert pins(sim)[2] == (False,) * 4, f"LASER {i} 0"
    for i in range(4):
        assert ask(port, f"LASER {i} 1") == "ok"
    assert pins(sim)[2] == (True,) * 4
    assert ask(port, "SET lasers 2") == "ok"
    assert pins(sim)[2] == (True, True, False, False)  # unconfigured outputs go off
    assert ask(port, "STOP") == "ok"
    assert pins(sim)[2] == (False,) * 4


def test_enable_pin_follows_motor(sim: SimavrBoard, port: serial.Serial) -> None:
    assert pins(sim)[3], "driver not enabled after reset"
    assert ask(port, "MOTOR 0") == "ok"
    assert not pins(sim)[3]
    assert ask(port, "MOVE 10") == "error: motor disabled"
    assert ask(port, "MOTOR 1") == "ok"
    assert pins(sim)[3]
    assert ask(port, "STOP") == "ok"
    assert not pins(sim)[3]
    assert ask(port, "RESET") == "ok"
    sync(port)
    assert pins(sim)[3], "driver not enabled after RESET"


def test_reset_sends_a_banner_comment_at_most(port: serial.Serial) -> None:
    port.write(b"RESET\n")
    lines = drain(port, 0.5)
    replies = [raw for raw in lines if not raw.startswith(b"#")]
    assert [r.rstrip(b"\r\n") for r in replies] == [b"ok"], lines
    for raw in lines:
        text = raw.decode("latin-1")
        if raw.startswith(b"#"):  # section 3: comments never look like a reply
            assert "error:" not in text and not re.search(r"\bok\b", text), raw
    sync(port)
