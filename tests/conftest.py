"""Shared fixtures: one serial-protocol board fixture over every firmware backend.

``board`` is parametrised over the backends that speak ``firmware/PROTOCOL.md``:

``virtual``
    a fresh `sim.firmware.VirtualFirmware` behind a `sim.transport.VirtualSerial`
    for every test;
``simavr``
    the real C firmware (``firmware/build/triscan.elf``) in the simavr harness,
    one process for the whole session, brought back to a known state before
    each test with ``STOP``, ``RESET`` and a ``PING`` sync (starting the
    simulator takes about a second);
``hardware``
    a real board on the port given with ``--hardware PORT``; without that
    option these tests are deselected.

The simavr backend is skipped only when the AVR toolchain or the simavr
headers are missing; if they are there and the firmware does not build, its
tests fail.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial
from toolcheck import simavr_missing

from scanner.errors import DeviceError, InputError
from sim.firmware import FirmwareState, VirtualFirmware
from sim.simavr import SimavrBoard, build_firmware
from sim.transport import VirtualSerial

BACKENDS = ("virtual", "simavr", "hardware")
SETTING_KEYS = ("steps_per_deg", "speed", "accel", "watchdog_ms", "lasers")


def pytest_configure(config: pytest.Config) -> None:
    # A test run started in the background of a script (``pytest &``) inherits an ignored
    # SIGINT, and so would every triscan it starts: the Ctrl-C tests would see a command
    # that cannot be interrupted.  The tests stand for a user at a terminal.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", metavar="PORT", default=None,
                     help="also run the protocol contract tests on a real board at PORT "
                          "(e.g. /dev/ttyACM0); they switch lasers and turn the table")
    parser.addoption("--hardware-camera", metavar="DEVICE", default=None,
                     help="also run the camera contract and the real-camera tests (MJPG, "
                          "exposure, white balance) on the V4L2 camera at DEVICE (/dev/video0)")
    parser.addoption("--hardware-display", metavar="N", default=None, type=int,
                     help="also run the projector contract on the real display N (SDL index); "
                          "it flashes patterns there")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # Deselect rather than skip: without a board (or a V4L2 device) these tests do not
    # exist for this run; the V4L2 ones run inside the vivid guest (tests/devices/test_vivid.py).
    board = bool(config.getoption("hardware"))
    display = config.getoption("hardware_display") is not None
    v4l2 = bool(config.getoption("hardware_camera") or os.environ.get("TRISCAN_V4L2_DEVICE"))
    keep, drop = [], []
    for item in items:
        callspec = getattr(item, "callspec", None)
        params = callspec.params if callspec is not None else {}
        if (not board and params.get("board") == "hardware") \
                or (not display and params.get("projector") == "hardware") \
                or (not v4l2 and item.get_closest_marker("v4l2") is not None):
            drop.append(item)
        else:
            keep.append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
    # Longest files first, so that xdist's workers (one file at a time) finish together
    # instead of one starting the vivid guest near the end while the other sits idle.
    rank = {name: k for k, name in enumerate(LONG_POLES)}
    keep.sort(key=lambda item: rank.get(Path(str(item.path)).relative_to(
        config.rootpath).as_posix(), len(rank)))
    items[:] = keep


#: The files that take longest (``--durations``, two workers, seconds), longest first.
LONG_POLES = (
    "tests/devices/test_vivid.py",  # 240-370: qemu guest
    "tests/calibration/test_calibration_sim.py",  # 200
    "tests/pipeline/test_session.py",  # 140
    "tests/cli/test_calibrate_cli.py",  # 130
    "tests/pipeline/test_batch.py",  # 120
    "tests/web/test_browser.py",  # 110
)


# --------------------------------------------------------------------------- boards


class ProtocolBoard:
    """A firmware at the other end of an open serial port, with raw line helpers.

    Parameters
    ----------
    kind : str
        ``"virtual"``, ``"simavr"`` or ``"hardware"``.
    port : serial.SerialBase
        The open port.

    Attributes
    ----------
    kind : str
        The backend.
    serial : serial.SerialBase
        The open port; tests may write to it and read from it directly.
    """

    def __init__(self, kind: str, port: serial.SerialBase) -> None:
        self.kind = kind
        self.serial = port

    # ----------------------------------------------------------- raw lines

    def write(self, data: bytes) -> None:
        """Write raw bytes and wait until they have left."""
        self.serial.write(data)
        self.serial.flush()

    def send(self, line: str) -> None:
        """Send ``line`` (latin-1, so any byte can be written) followed by LF."""
        self.write(line.encode("latin-1") + b"\n")

    def read_line(self, timeout: float) -> bytes | None:
        """The next whole line received, LF included; None if none comes within ``timeout``."""
        self.serial.timeout = timeout
        raw = self.serial.readline()
        return raw if raw.endswith(b"\n") else None

    def read_reply(self, timeout: float = 5.0) -> str | None:
        """The next line that is not a comment, without its line end; None on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            raw = self.read_line(max(0.0, deadline - time.monotonic()))
            if raw is None:
                return None
            if not raw.startswith(b"#"):
                return raw.rstrip(b"\n").removesuffix(b"\r").decode("latin-1")

    def exchange(self, line: str, timeout: float = 5.0) -> str | None:
        """Send one line and return its reply (None if no reply comes)."""
        self.send(line)
        return self.read_reply(timeout)

    def drain(self, quiet: float = 0.1) -> list[bytes]:
        """Read until nothing arrives for ``quiet`` seconds; return the lines read."""
        lines = []
        while (raw := self.read_line(quiet)) is not None:
            lines.append(raw)
        return lines

    # ----------------------------------------------------------- state and time

    def state(self) -> FirmwareState | None:
        """What the outputs do now, or None where the backend cannot observe them."""
        return None

    def clock(self) -> float:
        """Seconds on the firmware's clock (only differences are meaningful)."""
        return time.monotonic()

    def elapse(self, seconds: float) -> None:
        """Let ``seconds`` pass on the firmware's clock."""
        time.sleep(seconds)

    # ----------------------------------------------------------- synchronising

    def sync(self, timeout: float = 5.0) -> None:
        """End any partial line and repeat ``PING`` until it is answered ``ok``."""
        self.serial.reset_input_buffer()
        self.write(b"\n")
        deadline = time.monotonic() + timeout
        while True:
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.kind}: no answer to PING within {timeout} s")
            self.write(b"PING\n")
            reply = self.read_reply(0.25)
            while reply is not None and reply != "ok":
                reply = self.read_reply(0.25)  # e.g. the error for a partial line
            if reply == "ok":
                break
        self.drain(0.05)  # late answers to earlier PINGs

    def restart(self) -> None:
        """Bring the board to its state after power-up (settings as they were saved)."""
        self.write(b"\nSTOP\n")  # STOP also ends a WAIT left pending by an earlier test
        self.drain(0.05)
        self.send("RESET")
        deadline = time.monotonic() + 5.0
        while (reply := self.read_reply(max(0.0, deadline - time.monotonic()))) != "ok":
            if reply is None:
                raise AssertionError(f"{self.kind}: no 'ok' for RESET")
        self.sync()

    def close(self) -> None:
        """Close the port."""
        self.serial.close()


class VirtualBoard(ProtocolBoard):
    """A fresh `VirtualFirmware` through a `VirtualSerial`.

    Parameters
    ----------
    clock : callable or None, optional
        Fake clock for the firmware (with an ``advance(seconds)`` method); None
        for real time.
    """

    def __init__(self, clock: Callable[[], float] | None = None) -> None:
        self.firmware = VirtualFirmware(clock=clock) if clock else VirtualFirmware()
        self._fake_clock = clock
        super().__init__("virtual", VirtualSerial(self.firmware, timeout=2.0))

    def state(self) -> FirmwareState:
        return self.firmware.state_at()

    def clock(self) -> float:
        return self._fake_clock() if self._fake_clock else time.monotonic()

    def elapse(self, seconds: float) -> None:
        advance = getattr(self._fake_clock, "advance", None)
        if advance is not None:
            advance(seconds)
        else:
            time.sleep(seconds)

    def close(self) -> None:
        super().close()
        self.firmware.close()


class SimavrProtocolBoard(ProtocolBoard):
    """The C firmware in simavr through its pty; the pins give the real state.

    Time is the simulated time of the MCU: simavr runs faster or slower than
    the wall clock depending on how much the firmware sleeps, and only the
    simulated time is what the firmware's timers see.

    Parameters
    ----------
    sim : SimavrBoard
        The running simulator.
    """

    def __init__(self, sim: SimavrBoard) -> None:
        self.sim = sim
        self._origin = 0  # pin step count at the last RESET, where the firmware's position is 0
        super().__init__("simavr", serial.Serial(sim.port, 115200, timeout=2.0))

    def state(self) -> FirmwareState:
        """The pins' state; the angle counts from the last `restart` (``ZERO`` is not seen)."""
        self._check_running()
        state = self.sim.state_at()
        return dataclasses.replace(state, angle_deg=state.angle_deg
                                   - self._origin / self.sim.steps_per_deg)

    def restart(self) -> None:
        super().restart()
        self._check_running()
        self.sim.state_at()  # read every pin change made so far
        self._origin = self.sim.steps

    def clock(self) -> float:
        self._check_running()
        return self.sim.sim_us / 1e6

    def elapse(self, seconds: float) -> None:
        target = self.clock() + seconds
        wall_end = time.monotonic() + 20.0 * seconds + 5.0
        while self.clock() < target:
            assert time.monotonic() < wall_end, "simavr's simulated time does not advance"
            time.sleep(0.001)

    def _check_running(self) -> None:
        assert self.sim.running, "the simavr harness has stopped (did the firmware crash?)"

    def close(self) -> None:
        """Close the port and stop the simulator."""
        super().close()
        self.sim.close()


class HardwareBoard(ProtocolBoard):
    """A real board on a serial port (opening it may reset an Uno: sync waits)."""

    def __init__(self, port: str) -> None:
        super().__init__("hardware", serial.Serial(port, 115200, timeout=2.0))


def _read_settings(board: ProtocolBoard) -> dict[str, str]:
    return {key: str(board.exchange(f"GET {key}")) for key in SETTING_KEYS}


def _restore(board: ProtocolBoard, saved: dict[str, str]) -> None:
    """Restart the board and make its saved settings those in ``saved`` again."""
    board.restart()
    if _read_settings(board) == saved:
        return
    # A test changed the saved settings (SAVE): write the first ones back.
    for key, reply in saved.items():
        assert reply.startswith("ok "), f"GET {key} gave {reply!r} at the start"
        assert board.exchange(f"SET {key} {reply[3:]}") == "ok"
    assert board.exchange("SAVE") == "ok"
    board.restart()


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def simavr_binaries() -> tuple[Path, Path]:
    """``(elf, harness)``, built once per session; skip only if the toolchain is missing."""
    reason = simavr_missing()
    if reason is not None:
        pytest.skip(f"simavr backend not available: {reason}")
    try:
        return build_firmware()
    except InputError as exc:  # the toolchain is there, so this is a real failure
        pytest.fail(f"the firmware does not build: {exc}", pytrace=False)


class _Session:
    """A board kept for the whole session, started again if a test left it dead.

    Parameters
    ----------
    start : callable
        Opens (and for simavr, starts) the board.
    sync_timeout : float
        Seconds to wait for the first ``PING`` answer after opening.
    """

    def __init__(self, start: Callable[[], ProtocolBoard], sync_timeout: float = 5.0) -> None:
        self._start = start
        self._sync_timeout = sync_timeout
        self._link: ProtocolBoard | None = None
        self._saved: dict[str, str] | None = None

    def _open(self) -> ProtocolBoard:
        link = self._start()
        try:
            link.sync(self._sync_timeout)
            if self._saved is None:  # the settings at the start are the ones to keep
                self._saved = _read_settings(link)
        except BaseException:
            link.close()
            raise
        self._link = link
        return link

    def fresh(self) -> ProtocolBoard:
        """The board, restarted, with the settings saved as at the start."""
        link = self._link or self._open()
        try:
            assert self._saved is not None
            _restore(link, self._saved)
        except (AssertionError, serial.SerialException, DeviceError) as exc:
            # An earlier test hung or crashed the firmware (and failed): start over.
            warnings.warn(f"{link.kind} board unresponsive after the previous test ({exc}); "
                          "opened it again", stacklevel=1)
            self.close()
            link = self._open()
            _restore(link, self._saved)
        return link

    def close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None


@pytest.fixture(scope="session")
def _simavr_session(simavr_binaries: tuple[Path, Path]) -> Iterator[_Session]:
    elf, harness = simavr_binaries
    session = _Session(lambda: SimavrProtocolBoard(SimavrBoard(elf, harness)))
    yield session
    session.close()


@pytest.fixture(scope="session")
def _hardware_session(request: pytest.FixtureRequest) -> Iterator[_Session]:
    port = request.config.getoption("hardware")
    # opening the port resets an Uno: its bootloader may hold it for 1.5 s
    session = _Session(lambda: HardwareBoard(port), sync_timeout=10.0)
    yield session
    session.close()


@pytest.fixture
def make_virtual_board() -> Iterator[Callable[..., VirtualBoard]]:
    """A factory of `VirtualBoard` (keyword ``clock`` for a fake clock), closed after the test."""
    made: list[VirtualBoard] = []

    def make(clock: Callable[[], float] | None = None) -> VirtualBoard:
        made.append(VirtualBoard(clock))
        return made[-1]

    yield make
    for virtual in made:
        virtual.close()


@pytest.fixture(params=BACKENDS)
def board(request: pytest.FixtureRequest) -> Iterator[ProtocolBoard]:
    """A board speaking protocol 1 in its state after power-up, on each backend."""
    if request.param == "virtual":
        virtual = VirtualBoard()
        try:
            yield virtual
        finally:
            virtual.close()
        return
    session: _Session = request.getfixturevalue(f"_{request.param}_session")
    yield session.fresh()
