"""The real C firmware running under simavr, as a board the host reaches through a pty.

``SimavrBoard`` builds (if needed) and starts the harness ``triscan-simavr`` on
the firmware's ``triscan.elf``, both built by :mod:`scanner.devices.firmware`
(in ``firmware/build`` of a checkout, else in the per-user cache).  The harness
bridges UART0 to a pseudo-terminal, which the host opens like ``/dev/ttyACM0``,
and reports every STEP pulse, DIR, ENABLE and laser pin change.  From those pin
events the board model knows where the table really is and which lasers are
really lit, so the simulated camera shows what the firmware did, not what it said.
"""

from __future__ import annotations

import bisect
import os
import queue
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from scanner.devices import firmware
from scanner.errors import DeviceError
from sim.firmware import FirmwareState

__all__ = ["CNC_SHIELD", "BoardPins", "SimavrBoard", "build_firmware", "firmware_dir"]


@dataclass(frozen=True)
class BoardPins:
    """Which MCU pins drive the stepper and lasers (see firmware/BOARD.md)."""

    step: str = "PD2"
    dir: str = "PD5"
    enable: str = "PB0"
    lasers: tuple[str, ...] = ("PB4", "PB5", "PC3", "PC2")

    def harness_args(self) -> list[str]:
        """Command-line options of the harness for this pin map."""
        args = ["--step", self.step, "--dir", self.dir, "--enable", self.enable]
        for pin in self.lasers:
            args += ["--laser", pin]
        return args


CNC_SHIELD = BoardPins()


def firmware_dir() -> Path:
    """The firmware sources (``firmware/`` of a checkout, or installed package data)."""
    return firmware.source_dir()


def build_firmware(*, quiet: bool = True) -> tuple[Path, Path]:
    """Build the firmware and the harness (``make``), returning ``(elf, harness)`` paths.

    Both are built on demand where :mod:`scanner.devices.firmware` puts them: the
    checkout's ``firmware/build``, or the per-user cache for an installed triscan.
    make is incremental, so a second call only checks the files' times.

    Parameters
    ----------
    quiet : bool
        If False, print make's output for the firmware.

    Returns
    -------
    (Path, Path)
        ``triscan.elf`` built for the CNC shield pin map, and ``triscan-simavr``.

    Raises
    ------
    InputError
        If the AVR toolchain or simavr is missing, or the build fails.
    """
    built = firmware.build("cnc_shield")
    harness = firmware.build_harness()
    if not quiet:
        print(built.log, end="")
    return built.elf, harness


class SimavrBoard:
    """The firmware in simavr: a pty to talk to and the pins' state to look at.

    Parameters
    ----------
    elf, harness : Path or None
        Firmware and harness binaries; None builds them with :func:`build_firmware`.
    steps_per_deg : float
        Mechanics of the simulated turntable: motor steps per table degree
        (200-step motor, 1/16 microstepping, direct drive).
    pins : BoardPins
        Pin map the firmware was built for.
    start_timeout : float
        Seconds to wait for the harness to report its pty.

    Attributes
    ----------
    port : str
        Path of the pseudo-terminal (give it to ``Controller``).
    """

    def __init__(
        self,
        elf: Path | None = None,
        harness: Path | None = None,
        *,
        steps_per_deg: float = 3200.0 / 360.0,
        pins: BoardPins = CNC_SHIELD,
        start_timeout: float = 10.0,
    ) -> None:
        if elf is None or harness is None:
            built_elf, built_harness = build_firmware()
            elf = elf or built_elf
            harness = harness or built_harness
        self.steps_per_deg = steps_per_deg
        self._lock = threading.Lock()
        self._tick = threading.Condition(self._lock)
        self.steps = 0  # net step count (+ = DIR high)
        self.pulses = 0  # every STEP pulse
        self.lasers = [False] * len(pins.lasers)
        self.enabled = False
        self.sim_us = 0.0
        self.last_step_us = -1e9
        self.step_gap_us = 0.0  # time between the last two ticks with steps
        self.laser_events: list[tuple[float, int, bool]] = []  # (sim us, laser, level)
        self._ticks = 0
        self._tick_wall: float | None = None  # time.monotonic() the last TICK was written
        # (wall time, steps, lasers) at each change, to answer state_at() for past times.
        self._history: deque[tuple[float, int, tuple[bool, ...]]] = deque(maxlen=50000)
        self._lines: queue.Queue[str] = queue.Queue()
        self._proc = subprocess.Popen(
            [str(harness), *pins.harness_args(), str(elf)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
            # uart_pty would open an xterm on the pty if this were set.
            env={k: v for k, v in os.environ.items() if k != "SIMAVR_UART_XTERM"},
        )
        # simavr's loader talks on stdout too ("Loaded ... .text"): skip to the pty line.
        first = ""
        for _ in range(50):
            first = self._proc.stdout.readline() if self._proc.stdout else ""
            if first.startswith("pty ") or not first:
                break
        if not first.startswith("pty "):
            err = self._proc.stderr.read() if self._proc.poll() is not None else ""
            self.close()
            raise DeviceError(f"simavr harness did not start: {first.strip() or err.strip()}")
        self.port = first.split(None, 1)[1].strip()
        self._reader = threading.Thread(target=self._read, name="simavr-pins", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + start_timeout
        with self._tick:
            while self._ticks == 0 and time.monotonic() < deadline:
                self._tick.wait(0.05)

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            parts = line.split()
            if len(parts) < 2:
                continue
            try:
                t = float(parts[0])
            except ValueError:
                continue
            kind = parts[1]
            with self._tick:
                self.sim_us = t
                if kind == "STEPS":
                    self.steps += int(parts[2])
                    self.pulses += int(parts[3])
                    self.step_gap_us = t - self.last_step_us
                    self.last_step_us = t
                elif kind == "LASER":
                    i, level = int(parts[2]), parts[3] == "1"
                    if i < len(self.lasers):
                        self.lasers[i] = level
                        self.laser_events.append((t, i, level))
                elif kind == "ENABLE":
                    self.enabled = parts[2] == "1"
                elif kind == "TICK":
                    self._ticks += 1
                    if len(parts) > 2:
                        self._tick_wall = float(parts[2]) / 1e6
                    self._tick.notify_all()
                if kind in ("STEPS", "LASER"):
                    self._history.append((time.monotonic(), self.steps, tuple(self.lasers)))
        with self._tick:
            self._ticks = -1  # the harness ended
            self._tick.notify_all()

    def _catch_up(self, timeout: float = 1.0) -> None:
        """Wait for a TICK written after now: every pin change made before now has then
        been read (a TICK merely read now may have been written before a reply the
        caller has just read, when this reader lags behind a busy machine)."""
        # (A TICK comes every 2 ms of simulated time, after that interval's STEPS line.)
        now = time.monotonic()
        with self._tick:
            start = self._ticks
            deadline = now + timeout

            def waiting() -> bool:
                if self._ticks < 0:
                    return False  # the harness ended
                if self._tick_wall is not None:
                    return self._tick_wall < now
                return self._ticks == start  # an older harness: the next TICK

            while waiting():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError("simavr harness stopped reporting (is it still running?)")
                self._tick.wait(left)

    def state_at(self, t: float | None = None) -> FirmwareState:
        """Table angle and lasers as the pins show them at ``time.monotonic()`` time ``t``."""
        now = time.monotonic()
        if t is None or t >= now - 1e-3:
            self._catch_up()
            with self._lock:
                steps, lasers = self.steps, tuple(self.lasers)
                # Moving while steps keep coming at their pace: at slow speeds a step
                # comes every 10 ms or more, so "a step in the last tick" is not enough.
                window = max(5000.0, min(1.5 * self.step_gap_us, 60000.0))
                moving = self.sim_us - self.last_step_us < window
                enabled = self.enabled
        else:
            with self._lock:
                hist = list(self._history)
                enabled = self.enabled
            k = bisect.bisect_right([h[0] for h in hist], t) - 1
            steps, lasers = (hist[k][1], hist[k][2]) if k >= 0 else (0, (False,) * 4)
            moving = False
        return FirmwareState(angle_deg=steps / self.steps_per_deg, lasers=lasers,
                             moving=moving, motor=enabled)

    @property
    def running(self) -> bool:
        """True while the harness process runs."""
        return self._proc.poll() is None

    def close(self) -> None:
        """Stop the simulator."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdout, self._proc.stderr):
            if stream:
                stream.close()

    def __enter__(self) -> SimavrBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
