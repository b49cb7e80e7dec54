"""Differential soak: the C firmware under simavr against the virtual firmware.

The same seeded stream of random lines (valid commands with random and boundary
arguments, invalid arguments, unknown commands, over-long, partial and blank
lines, random bytes, numbered lines and their faults, short and long moves) goes
to the C firmware (``firmware/build/triscan.elf`` in the simavr harness, through
its pty) and to `sim.firmware.VirtualFirmware`, and every reply of one is
compared with the reply of the other.  The virtual firmware runs on simavr's
simulated clock (`SimavrClock`), so a move takes the same simulated time on
both and ``WAIT`` ends together.

What legitimately differs is normalised before comparing (see `normalise`);
everything else must be identical.  Besides the replies the soak counts them:
each line that is not blank gets exactly one reply (PROTOCOL.md section 3), so
a missing or extra reply is counted as lost or duplicated, and a banner comment
that no ``RESET`` explains is a reset of the board (the AVR's 2 s watchdog,
which must never fire, least of all during a long ``WAIT``).

``bench/bench_firmware_soak.py`` runs the same `Soak` for 100 000 commands.
Fails rather than skips under ``CI=true`` when simavr is missing.
"""

from __future__ import annotations

import math
import os
import queue
import re
import shutil
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import serial

from scanner.devices.clock import Clock
from sim.firmware import VirtualFirmware
from sim.simavr import SimavrBoard, build_firmware

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
MAX_LINE = 64  # PROTOCOL.md 2
MAX_TARGET = 2**24  # PROTOCOL.md 5, microsteps
STEP_CAP = 20000.0  # C firmware: STEP_TICK_HZ, its highest step rate (motion.h)
SHORT_WATCHDOG_MS = 5000  # below this the laser watchdog may fire between two lines
REPLY_S = 3.0  # deadline for an ordinary reply, wall seconds
AVR_WDT_S = 2.5  # simulated seconds a long WAIT lasts: longer than the AVR's 2 s watchdog
BANNER_RE = re.compile(rb"# \S+ \S+ protocol \d+")
REPLY_RE = re.compile(r"ok(?: [!-~][ -~]*)?|error: [!-~][ -~]*")
NOT_ACCEPTED = ("error: line too long", "error: checksum", "error: line number without",
                "error: line number expected", "error: bad number N")
KEYS = ("steps_per_deg", "speed", "accel", "watchdog_ms", "lasers")


class SimavrClock(Clock):
    """simavr's simulated time, so the virtual firmware runs as fast as the AVR.

    Parameters
    ----------
    board : SimavrBoard
        The harness whose TICK reports give the time (every 2 ms simulated).
    """

    simulated = True

    def __init__(self, board: SimavrBoard) -> None:
        self._board = board

    def now(self) -> float:
        """Simulated seconds since the harness started."""
        return self._board.sim_us / 1e6

    def sleep(self, seconds: float) -> None:
        """Wait until ``seconds`` of simulated time passed (at most 30 s wall + 3x)."""
        end = self.now() + max(0.0, seconds)
        wall_end = time.monotonic() + 3 * seconds + 30.0
        while self.now() < end and time.monotonic() < wall_end and self._board.running:
            time.sleep(0.001)


@dataclass
class Unit:
    """Bytes written at once, and how to count their replies.

    Attributes
    ----------
    kind : str
        Which mix entry made it (for the per-kind counts).
    data : bytes
        What is written to both firmwares.
    expect : int or None
        Replies expected; None counts them from the framing (`LineModel`).
    timeout : float
        Wall seconds to wait for each reply.
    hold_s : float
        Simulated seconds to let pass after writing, before reading (long WAIT).
    """

    kind: str
    data: bytes
    expect: int | None = None
    timeout: float = REPLY_S
    hold_s: float = 0.0


class LineModel:
    """The framing of PROTOCOL.md section 2, to count replies independently of both firmwares."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.over = False

    def feed(self, data: bytes) -> list[bytes | None]:
        """Complete lines in ``data`` that get a reply (None: an over-long one)."""
        out: list[bytes | None] = []
        for b in data:
            if b == 0x0D:
                continue  # CRs are ignored everywhere
            if b == 0x0A:
                if self.over:
                    out.append(None)
                elif bytes(self.buf).strip(b" \t"):
                    out.append(bytes(self.buf))
                self.buf.clear()
                self.over = False
            elif len(self.buf) >= MAX_LINE:
                self.over = True
            else:
                self.buf.append(b)
        return out


def keyword(line: bytes | None) -> tuple[str, tuple[str, ...]]:
    """``(KEYWORD, args)`` of a line, without its number and checksum."""
    if line is None:
        return "", ()
    text = line.decode("latin-1").split("*", 1)[0]
    tokens = text.replace("\t", " ").split()
    if tokens and re.fullmatch(r"[Nn]\d+", tokens[0]):
        tokens = tokens[1:]
    return (tokens[0].upper(), tuple(tokens[1:])) if tokens else ("", ())


def cs(body: str) -> str:
    """``body*<xor>``: a line with its checksum (PROTOCOL.md 2.3)."""
    value = 0
    for byte in body.encode("latin-1"):
        value ^= byte
    return f"{body}*{value}"


@dataclass
class State:
    """What the harness knows of both boards, to generate and to normalise."""

    moving: bool = False  # a move may be running (not ended by WAIT, STOP, MOTOR 0, RESET)
    est_end: float = 0.0  # simulated time by which the C firmware's move surely ended
    short_watchdog: bool = False
    last_n: int = 0
    settings: dict[str, float | int] = field(default_factory=dict)
    remaining_virtual: float = 0.0  # simulated seconds the virtual move still runs
    target: float = 0.0  # microsteps: where the virtual firmware's table stops
    # (line, moving, short_watchdog) of the last accepted numbered line, whose reply a
    # resend replays; `resend` is it while the reply being compared is such a replay
    remembered: tuple[bytes | None, bool, bool] | None = None
    resend: tuple[bytes | None, bool, bool] | None = None


def normalise(line: bytes | None, reply: str, st: State) -> str:
    """A reply with what may legitimately differ between the two firmwares masked.

    * ``ID``: ``name`` and ``version`` (PROTOCOL.md 4, ``ID``: the simulator
      reports ``triscan-virtual 0.1.0``).
    * ``POS`` and ``STATUS`` ``pos``/``moving`` while a move may be running:
      the position at an instant depends on when each board read the line,
      and the C firmware caps its step rate (PROTOCOL.md 5: "changes timing,
      never positions").  Targets (``MOVE``/``MOVEBY`` replies) are not masked.
    * ``LASER <i>`` and ``STATUS`` ``lasers`` while ``watchdog_ms`` is below
      `SHORT_WATCHDOG_MS`: the watchdog then may fire between two lines on one
      board and not on the other (PROTOCOL.md 6 counts real milliseconds).
    """
    kw, args = keyword(line)
    moving, short = st.moving, st.short_watchdog
    if st.resend is not None:  # a replayed reply: masked as it was when first sent
        (kw, args), moving, short = keyword(st.resend[0]), st.resend[1], st.resend[2]
    if kw == "ID" and reply.startswith("ok "):
        reply = re.sub(r"\b(name|version)=\S+", r"\1=*", reply)
    if moving:
        if kw == "POS" and reply.startswith("ok "):
            reply = "ok <pos>"
        if kw == "STATUS":
            reply = re.sub(r"\b(pos|moving)=\S+", r"\1=*", reply)
    if short:
        if kw == "LASER" and len(args) == 1 and reply in ("ok 0", "ok 1"):
            reply = "ok <laser>"
        if kw == "STATUS":
            reply = re.sub(r"\blasers=\S+", "lasers=*", reply)
    return reply


# --------------------------------------------------------------------------- generator


def move_time(steps: float, settings: dict[str, float | int]) -> float:
    """Simulated seconds the C firmware needs for a move of ``steps`` from rest (an estimate)."""
    spd = float(settings["steps_per_deg"])
    v = min(float(settings["speed"]) * spd, STEP_CAP)
    a = float(settings["accel"]) * spd
    if a * 2**32 / STEP_CAP**2 < 4.0 or v * 2**32 / STEP_CAP < 4.0:
        return math.inf  # below the firmware's fixed-point resolution: may never end
    steps = abs(steps)
    if steps <= v * v / a:
        return 2.0 * math.sqrt(steps / a)
    return steps / v + v / a


class Generator:
    """The seeded random mix: one call, one or a few `Unit`.

    Parameters
    ----------
    seed : int
        Seed of the `numpy.random.Generator`; the same seed gives the same stream
        for the same replies.
    long_wait : float
        Weight of the long ``WAIT`` + ``STOP`` scenario (each costs `AVR_WDT_S`).
    """

    MIX: ClassVar[dict[str, float]] = {
        "valid": 40, "move": 10, "wait": 5, "invalid": 12, "unknown": 5,
        "numbered": 12, "overlong": 3, "partial": 3, "random": 3, "blank": 2}

    def __init__(self, seed: int, long_wait: float = 0.3) -> None:
        self.rng = np.random.default_rng(seed)
        mix = dict(self.MIX, long_wait=long_wait)
        self.kinds = list(mix)
        w = np.array(list(mix.values()), dtype=float)
        self.p = w / w.sum()

    def pick(self, seq: list[str] | tuple[str, ...]) -> str:
        """One element of ``seq``."""
        return seq[int(self.rng.integers(len(seq)))]

    def chance(self, p: float) -> bool:
        """True with probability ``p``."""
        return bool(self.rng.random() < p)

    def number(self, low: float, high: float, decimals: int = 4) -> str:
        """A random decimal in ``[low, high]``, written with 0 to ``decimals`` decimals."""
        x = float(self.rng.uniform(low, high))
        d = int(self.rng.integers(decimals + 1))
        text = f"{x:.{d}f}"
        return text if self.chance(0.9) else self.pick(["+", ""]) + text.lstrip("-")

    def dress(self, line: str) -> bytes:
        """Legal variations of a line: case, blanks, tabs, CRLF (PROTOCOL.md 2)."""
        if self.chance(0.2):
            line = line.lower() if self.chance(0.5) else line.title()
        if self.chance(0.1):
            line = self.pick([" ", "\t", "  "]) + line + self.pick([" ", "\t", ""])
        if self.chance(0.1):
            line = line.replace(" ", self.pick(["  ", "\t", " \t "]))
        end = "\r\n" if self.chance(0.1) else "\n"
        return (line + end).encode("latin-1")

    def setting_value(self, key: str) -> str:
        """A valid or boundary value for ``key`` (section 7)."""
        if key == "steps_per_deg":
            return self.pick(["8.888889", "1", "10000", "0.5", "16", self.number(0.5, 100)])
        if key == "speed":
            return self.pick(["720", "36000", "0.5", "1", self.number(1, 36000)])
        if key == "accel":
            return self.pick(["7200", "1000000", "10", self.number(10, 1e6, 2)])
        if key == "watchdog_ms":
            return self.pick(["0", "1", "3600000", "10000", "60000", "+250",
                              str(int(self.rng.integers(0, 3600001)))])
        return str(int(self.rng.integers(1, 5)))

    def valid(self, st: State) -> str:
        """A valid command with random and boundary arguments."""
        lasers = int(st.settings.get("lasers", 2))
        cmd = self.pick(["PING", "ID", "POS", "STATUS", "GET", "SET", "LASER?", "LASER",
                         "LASER", "MOTOR", "ZERO", "STOP", "SAVE", "RESET"])
        if cmd in ("SAVE", "RESET") and not self.chance(0.05):
            cmd = "PING"
        if cmd == "ZERO" and st.moving and st.remaining_virtual < 5.0:
            cmd = "POS"  # ZERO's "moving" depends on timing near a move's end
        if cmd == "GET":
            return f"GET {self.pick(KEYS)}"
        if cmd == "SET":
            key = self.pick(KEYS)
            if key == "steps_per_deg" and st.moving and st.remaining_virtual < 5.0:
                key = "speed"
            return f"SET {key} {self.setting_value(key)}"
        if cmd == "LASER?":
            return f"LASER {int(self.rng.integers(lasers))}"
        if cmd == "LASER":
            return f"LASER {int(self.rng.integers(lasers))} {int(self.rng.integers(2))}"
        if cmd == "MOTOR":
            return f"MOTOR {int(self.chance(0.7))}"
        return cmd

    def move(self, st: State, now: float) -> str:
        """A short, long or range-boundary ``MOVE``/``MOVEBY``; updates ``st.est_end``."""
        spd = float(st.settings["steps_per_deg"])
        how = self.pick(["short", "short", "short", "long", "edge"])
        if how == "short" and st.est_end < math.inf:  # from rest, or a short retarget
            steps = float(self.rng.uniform(-1, 1)) * 2000
            while abs(steps) > 0.5 and move_time(steps, st.settings) > 0.4:
                steps /= 4.0
            if self.chance(0.1):
                steps = self.pick(["0", "0.5", "-0.5", "1", "-1.5"])  # type: ignore[assignment]
            deg = float(steps) / spd
            start = max(now, st.est_end) if st.moving else now
            st.est_end = start + move_time(float(steps), st.settings) * 1.5 + 0.05
            if self.chance(0.5):
                return f"MOVEBY {deg:.4f}"
            return f"MOVE {(st.target + float(steps)) / spd:.4f}"  # as short, from the target
        st.est_end = math.inf
        if how == "edge":  # |target| around 2**24 microsteps (section 5)
            steps = MAX_TARGET + self.pick([-1, 0, 0, 1, 2, -2])  # type: ignore[operator]
            return f"MOVE {self.pick(['', '-'])}{steps / spd:.4f}"
        deg = float(self.rng.uniform(3e5, MAX_TARGET)) / spd * self.pick([-1, 1])  # type: ignore[operator]
        return f"MOVE {deg:.2f}" if self.chance(0.5) else f"MOVEBY {deg / 2:.2f}"

    def invalid(self, st: State) -> str:
        """A known command with wrong arguments."""
        bad = self.pick(["x", "1e3", "inf", "nan", "0x10", "1,5", "--1", "+", "-", ".", "1.2.3",
                         "1234567890", "\xb9", "5.", ".25", "2", "-0", "+1", "1.0", "9" * 20])
        c = self.pick(["MOVE", "MOVEBY", "MOTOR", "LASER", "LASER2", "SET", "SETR", "GET",
                       "PING", "ID", "POS", "STATUS", "STOP", "ZERO", "SAVE", "WAIT", "RESET"])
        if c in ("MOVE", "MOVEBY"):
            return f"{c} {bad}" if self.chance(0.7) else c
        if c == "MOTOR":
            return f"MOTOR {bad}" if self.chance(0.8) else "MOTOR 1 1"
        if c == "LASER":
            return self.pick([f"LASER {bad}", f"LASER {bad} 1", "LASER 4", "LASER -1",
                              f"LASER {int(st.settings.get('lasers', 2))} 0", "LASER",
                              "LASER 0 1 1", f"LASER 0 {bad}"])
        if c == "LASER2":
            return "LASER 0 0 0"
        if c == "SET":
            key = self.pick(KEYS)
            wrong = {"steps_per_deg": ["0", "-1", "10000.01", "0.0"], "speed": ["0", "36000.5"],
                     "accel": ["0", "1000001"], "watchdog_ms": ["-1", "3600001", "1.5"],
                     "lasers": ["0", "5", "1.0"]}[key]
            return f"SET {key} {self.pick([*wrong, bad])}"
        if c == "SETR":
            return self.pick(["SET", "SET speed", "SET bogus 1", "SET speed 1 2",
                              "SET SPEED\t720"])
        if c == "GET":
            return self.pick(["GET", "GET nope", "GET speed 1", "GET " + "k" * 30])
        if c == "WAIT":
            return "WAIT 1"
        return f"{c} {bad}"

    def unknown(self) -> bytes:
        """A keyword that is no command, maybe with unprintable bytes (echoed as ``?``)."""
        n = int(self.rng.integers(1, 24))
        word = bytes(self.rng.integers(0x21, 0x7F, n).astype(np.uint8))
        word = word.replace(b"*", b"+").replace(b"N", b"n")
        if self.chance(0.3):
            word += bytes(self.rng.integers(0x80, 0x100, 3).astype(np.uint8))
        return word + self.pick([b"", b" 1", b" a b"]) + b"\n"

    def numbered(self, st: State) -> bytes:
        """A numbered, checksummed line, or one of its faults (PROTOCOL.md 2.3, 2.4)."""
        cmd = self.valid(st) if self.chance(0.8) else self.invalid(st)
        r = self.rng.random()
        if r < 0.65:
            return (cs(f"N{st.last_n + 1} {cmd}") + "\n").encode()
        if r < 0.73 and st.last_n > 0:
            return (cs(f"N{st.last_n} {cmd}") + "\n").encode()  # a resend (its reply is replayed)
        if r < 0.78:
            return (cs("N0 PING") + "\n").encode()
        if r < 0.83:
            return f"N{st.last_n + 1} {cmd}\n".encode()  # no checksum
        if r < 0.88:
            good = cs(f"N{st.last_n + 1} {cmd}")
            body, value = good.rsplit("*", 1)
            return f"{body}*{self.pick([str((int(value) + 1) % 256), '256', 'x', '1234', ''])}\n" \
                .encode()
        if r < 0.93:
            return (cs(f"N{st.last_n + int(self.rng.integers(2, 1000))} {cmd}") + "\n").encode()
        if r < 0.96:
            return (cs(f"N{'1' * 10} PING") + "\n").encode()
        return (cs(f"N{st.last_n + 1}") + "\n").encode()  # no command

    def next(self, st: State, now: float) -> list[Unit]:
        """The next command (or scenario) of the stream."""
        kind = self.kinds[int(self.rng.choice(len(self.kinds), p=self.p))]
        if kind == "valid":
            return [Unit(kind, self.dress(self.valid(st)))]
        if kind == "move":
            return [Unit(kind, self.dress(self.move(st, now)))]
        if kind in ("wait", "long_wait"):
            if st.moving and st.est_end - now < 2.0:
                line = cs(f"N{st.last_n + 1} WAIT") if self.chance(0.3) else "WAIT"
                wait = max(10.0, 3.0 * (st.est_end - now))
                return [Unit("wait", (line + "\n").encode(), timeout=wait)]
            if kind == "long_wait" and st.moving and st.remaining_virtual > 30.0:
                units = [Unit(kind, b"WAIT\n", expect=0, hold_s=AVR_WDT_S)]
                if self.chance(0.5):  # a numbered WAIT and its resend, discarded (section 4)
                    line = (cs(f"N{st.last_n + 1} WAIT") + "\n").encode()
                    units = [Unit(kind, line, expect=0, hold_s=AVR_WDT_S / 2),
                             Unit(kind, line, expect=0, hold_s=AVR_WDT_S / 2)]
                return [*units, Unit(kind, b"STOP\n", expect=2)]
            if st.moving:  # a long move: end it otherwise
                return [Unit("valid", self.dress("STOP" if self.chance(0.7) else "MOTOR 0"))]
            return [Unit("valid", self.dress("PING"))]
        if kind == "invalid":
            return [Unit(kind, self.dress(self.invalid(st)))]
        if kind == "unknown":
            return [Unit(kind, self.unknown())]
        if kind == "numbered":
            return [Unit(kind, self.numbered(st))]
        if kind == "overlong":
            n = int(self.pick([65, 66, 64, 63, int(self.rng.integers(65, 240))]))  # type: ignore[arg-type]
            line = ("MOVE 10 " + "x" * n)[:n] if self.chance(0.5) else " " * n
            return [Unit(kind, line.encode() + b"\n")]
        if kind == "partial":  # no LF: the next line completes it
            return [Unit(kind, self.pick(["PI", "MOVE", "N", "LASER 0", "   ", "ZZ"]).encode())]
        if kind == "random":
            n = int(self.rng.integers(1, 200))
            return [Unit(kind, bytes(self.rng.integers(0, 256, n).astype(np.uint8)))]
        return [Unit(kind, self.pick([b"\n", b"  \n", b"\t\r\n", b"\r\n", b" \t \n"]))]


# --------------------------------------------------------------------------- the two boards


class _Lines:
    """Lines from one firmware, split into replies and comments, read with deadlines."""

    def __init__(self) -> None:
        self.q: queue.Queue[bytes] = queue.Queue()
        self._part = bytearray()
        self.banners = 0
        self.comments = 0

    def feed(self, data: bytes) -> None:
        self._part += data
        while (i := self._part.find(b"\n")) >= 0:
            line = bytes(self._part[:i]).rstrip(b"\r")
            del self._part[:i + 1]
            if line.startswith(b"#"):  # comments are never replies (section 3)
                self.comments += 1
                self.banners += bool(BANNER_RE.fullmatch(line))
            else:
                self.q.put(line)

    def get(self, timeout: float) -> str | None:
        try:
            return self.q.get(timeout=timeout).decode("latin-1")
        except queue.Empty:
            return None

    def extra(self) -> list[str]:
        out = []
        while True:
            try:
                out.append(self.q.get_nowait().decode("latin-1"))
            except queue.Empty:
                return out


@dataclass
class SoakResult:
    """Figures of one soak run."""

    commands: int = 0
    kinds: Counter[str] = field(default_factory=Counter)
    replies: int = 0
    differences: list[str] = field(default_factory=list)
    lost: int = 0
    extra: int = 0
    malformed: list[str] = field(default_factory=list)
    resets: int = 0  # banners no RESET explains (either board)
    resyncs: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    first: list[str] = field(default_factory=list)  # the history before the first fault

    def bad(self) -> int:  # differences, lost, extra and malformed replies, resets
        return len(self.differences) + self.lost + self.extra + self.resets + len(self.malformed)

    def rate(self) -> float:
        """Commands per wall second."""
        return self.commands / self.wall_s if self.wall_s > 0 else 0.0


class Soak:
    """The C firmware under simavr and a virtual firmware, fed the same bytes.

    Parameters
    ----------
    board : SimavrBoard
        A freshly started harness (factory settings, EEPROM empty).
    stop_at_first : bool
        End `run` at the first fault; ``result.first`` keeps the 30 units before it.
    """

    def __init__(self, board: SimavrBoard, *, stop_at_first: bool = False) -> None:
        self.board = board
        self.stop_at_first = stop_at_first
        self.history: deque[str] = deque(maxlen=30)
        self.port = serial.Serial(board.port, 115200, timeout=0.05)
        self.c = _Lines()
        self.v = _Lines()
        self.vfw = VirtualFirmware(clock=SimavrClock(board), seed=0)
        self.vfw.attach(self.v.feed)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="soak-pty", daemon=True)
        self._reader.start()
        self.model = LineModel()
        self.st = State()
        self.resets_sent = 0
        self._needs_zero = False
        self.result = SoakResult()
        self.log: list[str] = []

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.port.read(max(1, self.port.in_waiting))
            except (serial.SerialException, OSError, TypeError):
                return
            if data:
                self.c.feed(data)

    def close(self) -> None:
        """Stop the reader and the virtual firmware (the board belongs to the caller)."""
        self._stop.set()
        self._reader.join(timeout=2.0)
        self.port.close()
        self.vfw.close()

    def start(self) -> None:
        """End any partial line and check both answer ``PING``."""
        self.port.write(b"\n")
        time.sleep(0.3)
        self.c.extra()
        self.c.banners = self.v.banners = 0
        for lines in (self.c, self.v):
            lines.extra()
        self.send(Unit("sync", b"PING\n"))
        assert not self.result.differences and not self.result.lost, self.log

    def _hold(self, sim_s: float) -> None:
        """Let ``sim_s`` simulated seconds pass (deadline: 10x in wall time, plus 5 s)."""
        end = self.board.sim_us + sim_s * 1e6
        wall_end = time.monotonic() + 10 * sim_s + 5.0
        while self.board.sim_us < end and time.monotonic() < wall_end:
            time.sleep(0.005)

    def send(self, unit: Unit) -> None:
        """Write one unit to both, read its replies from both and compare them."""
        r = self.result
        bad = r.bad()
        lines = self.model.feed(unit.data)
        expect = len(lines) if unit.expect is None else unit.expect
        # both boards get the bytes at the same instant; the pty in chunks simavr keeps up with
        for i in range(0, len(unit.data), 256):
            self.port.write(unit.data[i:i + 256])
        self.vfw.receive(unit.data)
        r.commands += 1
        r.kinds[unit.kind] += 1
        if unit.hold_s:
            self._hold(unit.hold_s)
        if unit.data.endswith(b"STOP\n") and unit.expect == 2:
            lines = [b"WAIT", b"STOP"]  # the pending WAIT's reply, then STOP's own
        for k in range(expect):
            line = lines[k] if k < len(lines) else None
            m = re.match(rb"\s*[Nn](\d+)", line or b"")
            is_resend = m is not None and b"*" in (line or b"") \
                and 0 < int(m.group(1)) == self.st.last_n
            self.st.resend = self.st.remembered if is_resend else None
            c, v = self.c.get(unit.timeout), self.v.get(unit.timeout)
            self.history.append(f"  {r.commands:6d} {unit.kind:9s} {unit.data!r}: c={c!r} v={v!r}")
            if c is None or v is None:
                r.lost += 1
                self.log.append(f"lost reply to {unit.data!r}: c={c!r} v={v!r}")
                self._drain()
                break
            r.replies += 1
            if len(c) > 80 or not REPLY_RE.fullmatch(c):
                r.malformed.append(f"{unit.data!r} -> {c!r}")
            if normalise(line, c, self.st) != normalise(line, v, self.st):
                r.differences.append(f"{unit.data!r} (line {line!r}): c={c!r} virtual={v!r}")
            self._track(unit, line, v)
        for side in (self.c, self.v):
            extra = side.extra()
            if extra:
                r.extra += len(extra)
                self.log.append(f"extra replies after {unit.data!r}: {extra!r}")
        if expect == 0:
            self.history.append(f"  {r.commands:6d} {unit.kind:9s} {unit.data!r} (no reply)")
        self._check_resets()
        if r.bad() > bad and not r.first:
            r.first = [*self.history, *r.differences[-1:], *self.log[-3:]]
        self._resync()

    def _drain(self) -> None:
        """After a missing reply: wait until both are quiet and drop what came late."""
        self._hold(0.5)
        for side in (self.c, self.v):
            late = side.extra()
            self.result.extra += len(late)
            if late:
                self.log.append(f"late replies: {late!r}")

    def _track(self, unit: Unit, line: bytes | None, reply: str) -> None:
        """Follow motion, numbering and resets from a line and the virtual's reply."""
        st = self.st
        self._track_line(unit, line, reply)
        if not st.moving:
            st.est_end = 0.0

    def _track_line(self, unit: Unit, line: bytes | None, reply: str) -> None:
        st = self.st
        kw, args = keyword(line)
        ok = reply.startswith("ok")
        if line is not None and re.match(rb"\s*[Nn]\d+", line) and b"*" in line \
                and not reply.startswith(NOT_ACCEPTED):
            m = re.match(rb"\s*[Nn](\d+)", line)
            assert m is not None
            if st.resend is None:
                st.last_n = int(m.group(1))
                st.remembered = (line, st.moving, st.short_watchdog)
        if st.resend is not None:
            return  # a resend is answered again, never executed again (PROTOCOL.md 2.4)
        if kw in ("MOVE", "MOVEBY") and ok:
            st.moving = True
            if unit.kind != "move":
                st.est_end = math.inf  # a move nobody planned (random bytes, partial lines)
        elif (kw == "STOP" and ok and not args) or (kw == "MOTOR" and args == ("0",) and ok):
            if st.moving:
                self._needs_zero = True  # halted mid-move: where depends on timing
            st.moving = False
        elif kw == "WAIT" and reply == "ok":
            st.moving = False
        elif kw == "RESET" and ok and not args:
            st.moving = False
            st.last_n = 0
            self.resets_sent += 1
            self._needs_zero = False

    def _check_resets(self) -> None:
        unexpected = max(self.c.banners, self.v.banners) - self.resets_sent
        if unexpected > self.result.resets:
            self.log.append(f"banner without RESET: c={self.c.banners} v={self.v.banners} "
                            f"resets sent {self.resets_sent}")
            self.result.resets = unexpected

    def _resync(self) -> None:
        """Undo what timing made differ: positions after a halt, lasers after a short watchdog."""
        st = self.st
        settings = self.vfw.settings
        st.settings = settings
        short = 0 < int(settings["watchdog_ms"]) < SHORT_WATCHDOG_MS
        if st.short_watchdog and not short:
            st.short_watchdog = False
            self.result.resyncs += 1
            self.send(Unit("resync", b"STOP\n"))  # lasers off on both
        st.short_watchdog = short
        if self._needs_zero and not st.moving:
            self._needs_zero = False
            self.result.resyncs += 1
            self.send(Unit("resync", b"ZERO\n"))
        st.remaining_virtual = self._virtual_remaining()
        st.target = float(self.vfw._profile.target)

    def _virtual_remaining(self) -> float:
        """Simulated seconds until the virtual firmware's table stops (from its event log)."""
        for kind, _start, end, _value in reversed(self.vfw.events):
            if kind == "move":
                return max(0.0, end - self.board.sim_us / 1e6)
            if kind in ("halt", "reset"):
                return 0.0
        return 0.0

    def run(self, commands: int, seed: int, *, long_wait: float = 0.3) -> SoakResult:
        """Send ``commands`` commands of the seeded mix and compare every reply."""
        gen = Generator(seed, long_wait=long_wait)
        t0, s0 = time.monotonic(), self.board.sim_us
        while self.result.commands < commands:
            if self.stop_at_first and self.result.first:
                break
            if not self.board.running:
                self.result.lost += 1
                self.log.append("the simavr harness stopped")
                break
            now = self.board.sim_us / 1e6
            self.st.settings = self.vfw.settings
            units = gen.next(self.st, now)
            if units[0].kind in ("wait", "long_wait") and (self.model.buf or self.model.over):
                self.send(Unit("flush", b"\n"))  # WAIT must not complete a partial line
                if not self.st.moving:
                    continue
            for unit in units:
                self.send(unit)
        self.send(Unit("flush", b"\n"))  # ends a partial line left at the end
        self._drain()
        self.result.wall_s = time.monotonic() - t0
        self.result.sim_s = (self.board.sim_us - s0) / 1e6
        return self.result


# --------------------------------------------------------------------------- tests


def simavr_missing() -> str | None:
    """Why simavr cannot run here (the test of ``tests/conftest.py``), or None."""
    if shutil.which("avr-gcc") is None:
        return "avr-gcc is not installed (apt install gcc-avr avr-libc; ./install.sh does)"
    if not Path("/usr/include/simavr").is_dir():
        return "/usr/include/simavr is missing (apt install libsimavr-dev; ./install.sh does)"
    return None


@pytest.fixture(scope="module")
def binaries() -> tuple[Path, Path]:
    """``(elf, harness)``; a skip without simavr, but a failure under CI."""
    reason = simavr_missing()
    if reason is not None:
        if ON_CI:
            pytest.fail(f"CI must run the firmware soak, but simavr is missing: {reason}")
        pytest.skip(f"simavr backend not available: {reason}")
    return build_firmware()


@pytest.fixture
def soak(binaries: tuple[Path, Path]) -> Iterator[Soak]:
    """A fresh simavr board (empty EEPROM) and a virtual firmware, synchronised."""
    with SimavrBoard(*binaries) as board:
        s = Soak(board)
        try:
            s.start()
            yield s
        finally:
            s.close()


def test_soak_fixed_seed(soak: Soak) -> None:
    r = soak.run(1200, seed=20240601, long_wait=1.0)
    detail = "\n".join(r.differences[:20] + soak.log[:20])
    assert r.commands >= 1200
    assert r.kinds["move"] > 50 and r.kinds["wait"] >= 3 and r.kinds["long_wait"] >= 3, r.kinds
    assert r.replies > 900, r.replies
    assert r.differences == [], detail
    assert (r.lost, r.extra) == (0, 0), detail
    assert r.resets == 0, detail
    assert r.malformed == [], r.malformed


def test_long_wait_survives_the_avr_watchdog(soak: Soak) -> None:
    # A move of about 800 s; WAIT for 2.5 simulated s (the AVR's watchdog is 2 s), STOP.
    soak.send(Unit("move", b"MOVE 100000\n"))
    soak.send(Unit("long_wait", b"WAIT\n", expect=0, hold_s=AVR_WDT_S))
    assert soak.c.q.empty(), "WAIT answered during a long move"
    soak.send(Unit("long_wait", b"STOP\n", expect=2))
    r = soak.result
    assert (r.lost, r.extra, r.resets, r.differences) == (0, 0, 0, []), soak.log
    assert r.replies == 5 and r.resyncs == 1  # PING, MOVE, "error: stopped", STOP, ZERO


def test_soak_detects_a_difference(soak: Soak) -> None:
    # The comparison can fail: a reply the virtual firmware never sends is a difference.
    soak.vfw.drop_next = 1
    soak.send(Unit("valid", b"PING\n", timeout=0.5))
    assert soak.result.lost == 1
    soak.send(Unit("valid", b"STATUS\n"))
    assert soak.result.differences == [] and soak.result.lost == 1
    soak.vfw.receive(b"SET speed 1\n")  # only the virtual firmware changes
    soak.v.get(REPLY_S)
    soak.send(Unit("valid", b"GET speed\n"))
    assert len(soak.result.differences) == 1, soak.result.differences


def test_resent_stop_is_not_executed(soak: Soak) -> None:
    soak.send(Unit("numbered", (cs("N1 PING") + "\n").encode()))
    soak.send(Unit("move", b"MOVE 100000\n"))
    soak.send(Unit("numbered", (cs("N1 STOP") + "\n").encode()))
    assert soak.st.moving and soak.result.resyncs == 0
    soak.send(Unit("valid", b"STOP\n"))
    assert (soak.result.lost, soak.result.differences) == (0, []), soak.log


def test_braking_behind_a_retarget_keeps_answering(soak: Soak) -> None:
    # C firmware: 64-bit arithmetic in the step interrupt starved the main loop (70 s braking)
    for line in (b"SET steps_per_deg 1", b"MOVE -16777214", b"STATUS", b"SET accel 10",
                 b"MOVE 16777216", b"STATUS", b"PING", b"POS", b"STOP"):
        soak.send(Unit("valid", line + b"\n", timeout=1.0))
    assert (soak.result.lost, soak.result.extra, soak.result.differences) == (0, 0, []), soak.log
