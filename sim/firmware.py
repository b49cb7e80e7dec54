"""A Python implementation of the turntable firmware's serial protocol.

`VirtualFirmware` speaks protocol 1 exactly as ``firmware/PROTOCOL.md``
describes it, so the host driver (`scanner.devices.controller.Controller`) can be
developed and tested without a board.  It also simulates the motion of the
table in real time (trapezoidal velocity profile, quantised to microsteps),
the laser outputs and the laser watchdog, so that a simulated camera in the
same process can ask where the table is at any instant (`VirtualFirmware.state_at`).

Bytes reach it through `VirtualFirmware.receive` and replies leave through the
callback given to `VirtualFirmware.attach`; `sim.transport.VirtualSerial`
wraps both ends in a pyserial port.  Lines are processed on a worker thread,
so ``WAIT`` blocks the firmware, not the writer.

Fault injection (for testing host recovery) is controlled by attributes that
may be changed at any time: `drop_reply`, `garbage`, `stall_after` and
`drop_next`.

Where things are: the text of the protocol (framing, tokens, settings and
their ranges) is `sim.protocol`; the table's motion profiles `sim.motion`;
this module is the board itself, its state and its commands.
"""

from __future__ import annotations

import collections
import logging
import random
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from scanner.devices.clock import Clock
from sim.motion import MotionProfile, plan_move, round_half_away
from sim.protocol import (
    MAX_LASERS,
    SETTINGS,
    CommandError,
    Frame,
    LineAssembler,
    echo,
    format_setting,
    nargs,
    parse_bool,
    parse_float,
    parse_frame,
    parse_int,
)

__all__ = ["DEFAULT_SETTINGS", "FirmwareState", "VirtualFirmware"]

log = logging.getLogger(__name__)

NAME = "triscan-virtual"
VERSION = "0.1.0"
PROTOCOL = 1
MAX_TARGET_STEPS = 2**24  # float32 on the AVR still prints positions exactly below this

DEFAULT_SETTINGS: dict[str, float | int] = {
    "steps_per_deg": 3200 / 360,  # 200-step motor, 1/16 microstepping, direct drive
    "speed": 720.0,
    "accel": 7200.0,
    "watchdog_ms": 10_000,
    "lasers": 2,
}


@dataclass(frozen=True)
class FirmwareState:
    """What the hardware is doing at one instant.

    Attributes
    ----------
    angle_deg : float
        Table angle in degrees (counterclockwise seen from above), following
        the motion profile; equals the ``POS`` reply whenever the table is at rest.
    lasers : tuple of bool
        Output state of each configured laser, laser 0 first.
    moving : bool
        True while a move is in progress.
    motor : bool
        True while the stepper driver is enabled.
    """

    angle_deg: float
    lasers: tuple[bool, ...]
    moving: bool
    motor: bool


class VirtualFirmware:
    """A simulated turntable board speaking protocol 1 (``firmware/PROTOCOL.md``).

    Parameters
    ----------
    lasers : int, optional
        Number of configured lasers (the ``lasers`` setting's factory value), 1 to 4.
    seed : int or None, optional
        Seed of the random generator used by the fault knobs; None for a random seed.
    drop_reply : float, optional
        Probability that a reply line is never sent.
    garbage : float, optional
        Probability that 1 to 8 random bytes (any value but newline) are sent
        on the same line just before a reply.
    stall_after : int or None, optional
        After this many non-blank lines the firmware hangs: it reads and
        ignores everything and never replies (motion and watchdog go on).
    clock : callable or Clock, optional
        Time source in seconds; motion, the watchdog and `state_at` use it.
        Pass a fake clock to make tests independent of real time.  A
        :class:`~scanner.devices.clock.Clock` (the timed simulator's
        ``SimClock``) is also slept on: ``WAIT`` lets the move's time pass on it
        and each line takes ``serial_delay_s`` there, so the host's exchanges
        take their device time on that clock.
    protocol : int, optional
        Protocol version reported by ``ID`` (to test a host's version check).
    serial_delay_s : float, optional
        With a :class:`~scanner.devices.clock.Clock`: seconds a line takes on the
        wire, each way (a command acts this long after it was sent, its reply
        arrives this long after that).
    factory : mapping, optional
        Factory settings replacing :data:`DEFAULT_SETTINGS` ones (``speed``,
        ``accel``, ...), as a board flashed with other defaults.

    Attributes
    ----------
    drop_reply, garbage, stall_after : float, float, int or None
        The fault knobs above; they may be changed at any time.
    drop_next : int
        Number of upcoming replies to drop unconditionally (deterministic faults).
    COMMANDS : tuple of str
        Every command keyword the firmware implements.
    ERROR_REASONS : tuple of str
        Every error reason the firmware can send, without its variable part.
    """

    NAME = NAME
    VERSION = VERSION
    COMMANDS: tuple[str, ...] = ()  # filled in below the class from the handler table
    ERROR_REASONS: tuple[str, ...] = (
        "unknown command",
        "missing command",
        "bad number",
        "missing argument",
        "too many arguments",
        "laser index out of range",
        "motor disabled",
        "moving",
        "stopped",
        "unknown setting",
        "value out of range",
        "checksum",
        "line too long",
        "line number without checksum",
        "line number expected",
    )

    def __init__(
        self,
        *,
        lasers: int = 2,
        seed: int | None = 0,
        drop_reply: float = 0.0,
        garbage: float = 0.0,
        stall_after: int | None = None,
        clock: Callable[[], float] | Clock = time.monotonic,
        protocol: int = PROTOCOL,
        serial_delay_s: float = 0.0,
        factory: Mapping[str, float | int] | None = None,
    ) -> None:
        if not isinstance(lasers, int) or not 1 <= lasers <= MAX_LASERS:
            raise ValueError(f"lasers must be an integer from 1 to {MAX_LASERS}, got {lasers!r}")
        for knob, value in (("drop_reply", drop_reply), ("garbage", garbage)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{knob} is a probability from 0 to 1, got {value!r}")
        if stall_after is not None and stall_after < 0:
            raise ValueError(f"stall_after must be >= 0 or None, got {stall_after!r}")
        self.drop_reply = drop_reply
        self.garbage = garbage
        self.stall_after = stall_after
        if not 0.0 <= serial_delay_s <= 1.0:
            raise ValueError(f"serial_delay_s must be 0 to 1 s, got {serial_delay_s!r}")
        unknown = set(factory or {}) - set(DEFAULT_SETTINGS)
        if unknown:
            raise ValueError(f"unknown factory setting {sorted(unknown)[0]!r}")
        self.drop_next = 0
        # A Clock is slept on (time passes by waiting on it); a plain callable is only read.
        self._sleeper: Clock | None = clock if isinstance(clock, Clock) else None
        self._clock: Callable[[], float] = clock.now if isinstance(clock, Clock) else clock
        self.serial_delay_s = float(serial_delay_s)
        self._rng = random.Random(seed)
        self._protocol = protocol

        # _lock guards the machine state (read by state_at from other threads);
        # _input guards the received bytes and the closed flag.
        self._lock = threading.RLock()
        self._input = threading.Condition()
        self._rx = bytearray()
        self._closed = False
        self._output: Callable[[bytes], None] | None = None
        self._eeprom: dict[str, float | int] = dict(DEFAULT_SETTINGS, **dict(factory or {}))
        self._eeprom["lasers"] = lasers
        self._lines = 0
        self._held: list[object] = []  # lines received during WAIT, processed after it
        self._restart_pending = False
        self._assembler = LineAssembler()
        #: What the hardware did, in order: ``(kind, start, end, value)`` with kind
        #: ``"lasers"`` (value: every output after the switch), ``"move"`` (end: when the
        #: table stops; value: target, degrees), ``"halt"`` or ``"reset"``; times in
        #: seconds on the firmware's clock.  The freshness tests check frames against it.
        self.events: collections.deque[tuple[str, float, float, object]] = \
            collections.deque(maxlen=200_000)
        self._restart()
        self._thread = threading.Thread(target=self._run, name="VirtualFirmware", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ public API

    def attach(self, output: Callable[[bytes], None]) -> None:
        """Send every byte the firmware outputs to ``output`` (replaces any previous one).

        The callback is called from the firmware's worker thread, one whole
        line per call.
        """
        self._output = output

    def detach(self) -> None:
        """Stop sending output; what the firmware sends meanwhile is lost, as on a bare wire."""
        self._output = None

    def receive(self, data: bytes) -> None:
        """Queue bytes sent by the host; they are processed on the worker thread."""
        with self._input:
            if self._closed:
                return
            self._rx += data
            self._input.notify_all()

    def state_at(self, t: float | None = None) -> FirmwareState:
        """Return the state of the hardware at time ``t`` (thread-safe).

        Parameters
        ----------
        t : float or None, optional
            Time in seconds on the firmware's clock; None means now.  The
            current motion plan is evaluated at ``t``; times before the last
            command are not reconstructed from history.

        Returns
        -------
        FirmwareState
            Angle, lasers, motion and motor state at ``t``.
        """
        with self._lock:
            if t is None:
                t = self._clock()
            steps, _ = self._profile.at(t)
            count = int(self._settings["lasers"])
            lasers = tuple(self._laser_on[:count])
            for changed, previous in reversed(self._laser_log):
                if t >= changed:
                    break
                lasers = previous[:count]  # a frame exposed before a switch shows the old state
            deadline = self._watchdog_deadline()
            if deadline is not None and t >= deadline:
                lasers = (False,) * count
            return FirmwareState(
                angle_deg=steps / self._spd(),
                lasers=lasers,
                moving=t < self._profile.end,
                motor=self._motor,
            )

    @property
    def settings(self) -> dict[str, float | int]:
        """A copy of the settings in use (not necessarily saved)."""
        with self._lock:
            return dict(self._settings)

    @property
    def waiting(self) -> bool:
        """True while a ``WAIT`` is pending (the laser watchdog is then suspended)."""
        return self._waiting

    @property
    def lines_received(self) -> int:
        """Number of non-blank lines received since construction (resets excluded)."""
        return self._lines

    def restart(self) -> None:
        """Simulate a reset of the board (``RESET``, the reset button or a brown-out).

        Settings are reloaded from the saved ones, lasers go off, the position
        becomes 0 and line numbers restart.  Safe to call from any thread.
        """
        self._restart()

    def close(self) -> None:
        """Stop the worker thread; `state_at` keeps working afterwards."""
        with self._input:
            self._closed = True
            self._input.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def __enter__(self) -> VirtualFirmware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def _restart(self) -> None:
        with self._lock:
            now = self._clock()
            self.events.append(("reset", now, now, None))
            self._settings = dict(self._eeprom)
            self._laser_on = [False] * MAX_LASERS
            # (time of a laser switch, outputs before it): what state_at(t) shows for past t
            self._laser_log: collections.deque[tuple[float, tuple[bool, ...]]] = \
                collections.deque(maxlen=64)
            self._motor = True
            self._profile = MotionProfile.rest(now, 0)
            self._last_n = 0
            self._last_reply: str | None = None
            self._last_activity = now
            self._waiting = False
        with self._input:  # a reset loses the partly received line
            self._assembler.reset()
        self._comment(f"{NAME} {VERSION} protocol {self._protocol}")

    def _spd(self) -> float:
        return float(self._settings["steps_per_deg"])

    def _format_pos(self, steps: float) -> str:
        text = f"{round_half_away(steps) / self._spd():.4f}"
        return "0.0000" if float(text) == 0.0 else text  # never "-0.0000"

    def _watchdog_deadline(self) -> float | None:
        ms = int(self._settings["watchdog_ms"])
        if ms == 0 or self._waiting:  # suspended while the host waits for WAIT's reply
            return None
        return self._last_activity + ms / 1000.0

    def _expire_watchdog(self, now: float) -> bool:
        """Switch the lasers off if the watchdog ran out; True if it just did."""
        with self._lock:
            deadline = self._watchdog_deadline()
            if deadline is None or now < deadline or not any(self._laser_on):
                return False
            self._laser_on = [False] * MAX_LASERS
            self.events.append(("lasers", deadline, deadline, tuple(self._laser_on)))
            return True

    def _halt(self, now: float) -> None:
        steps, _ = self._profile.at(now)
        self._profile = MotionProfile.rest(now, round_half_away(steps))
        self.events.append(("halt", now, now, steps / self._spd()))

    def _emergency_stop(self, now: float) -> None:
        with self._lock:
            self._halt(now)
            self._laser_on = [False] * MAX_LASERS
            self._motor = False

    # ------------------------------------------------------------------ output

    def _send(self, data: bytes) -> None:
        output = self._output
        if output is not None:
            output(data)

    def _comment(self, text: str) -> None:
        self._send(f"# {text}\n".encode("ascii"))

    def _on_the_wire(self) -> None:
        """Let one line's time on the serial line pass on a sleeping clock."""
        if self._sleeper is not None and self.serial_delay_s > 0.0:
            self._sleeper.sleep(self.serial_delay_s)

    def _reply(self, text: str) -> None:
        self._on_the_wire()
        if self.drop_next > 0:
            self.drop_next -= 1
            log.debug("dropping reply %r (drop_next)", text)
            return
        if self.drop_reply > 0.0 and self._rng.random() < self.drop_reply:
            log.debug("dropping reply %r", text)
            return
        data = text.encode("ascii") + b"\n"
        if self.garbage > 0.0 and self._rng.random() < self.garbage:
            # 0..254 shifted past 10 gives every byte value except the newline
            junk = bytes(b + (b >= 10) for b in (self._rng.randrange(255)
                                                  for _ in range(self._rng.randint(1, 8))))
            data = junk + data
        self._send(data)

    # ------------------------------------------------------------------ input

    def _next_event(self, timeout: float) -> object | None:
        """Return the next complete line (bytes) or `TOO_LONG`, or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        with self._input:
            while True:
                for i, byte in enumerate(self._rx):
                    event = self._assembler.feed(byte)
                    if event is not None:
                        del self._rx[: i + 1]
                        return event
                self._rx.clear()
                remaining = deadline - time.monotonic()
                if self._closed or remaining <= 0.0:
                    return None
                self._input.wait(remaining)

    def _count(self, event: object) -> bool:
        """Count a received line; False if it must be ignored (blank, or the board hangs)."""
        if isinstance(event, bytes) and not event.strip(b" \t"):
            return False
        self._lines += 1
        if self.stall_after is not None and self._lines > self.stall_after:
            log.debug("stalled: ignoring line %d", self._lines)
            return False
        return True

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        while not self._closed:
            if self._held:
                event = self._held.pop(0)  # already counted when it arrived
            else:
                event = self._next_event(0.05)
                if event is None:
                    if self._expire_watchdog(self._clock()):
                        self._comment("watchdog: lasers off")
                    continue
                if not self._count(event):
                    continue
            try:
                self._handle(event)
            except Exception:  # a bug here must not kill the board silently
                log.exception("virtual firmware failed on %r", event)

    def _handle(self, event: object) -> None:
        self._on_the_wire()  # the command acts once its line has arrived
        now = self._clock()
        if self._expire_watchdog(now):
            self._comment("watchdog: lasers off")
        frame = parse_frame(event)
        if frame.error is not None:
            if frame.from_host:
                with self._lock:
                    self._last_activity = now
            self._reply(f"error: {frame.error}")
            return
        with self._lock:
            self._last_activity = now
        n = frame.number
        if n is not None and n != 0:
            if n == self._last_n:  # resend after a lost reply: answer again, never re-execute
                if self._last_reply is not None:
                    self._reply(self._last_reply)
                return
            if n != self._last_n + 1:
                self._reply(f"error: line number expected {self._last_n + 1}")
                return
        if n is not None:
            self._last_n = n
            self._last_reply = None  # pending: a resend arriving during WAIT is discarded
        before = tuple(self._laser_on)
        reply = self._execute(frame, now)
        if tuple(self._laser_on) != before:
            with self._lock:  # the outputs switched while the command ran, before its reply
                t = self._clock()
                self._laser_log.append((t, before))
                self.events.append(("lasers", t, t, tuple(self._laser_on)))
        if self._restart_pending:
            self._restart_pending = False
            self._reply(reply)
            self._restart()
            return
        if n is not None:
            self._last_reply = reply
        self._reply(reply)

    def _execute(self, frame: Frame, now: float) -> str:
        if frame.keyword is None:
            return "error: missing command"
        handler = _HANDLERS.get(frame.keyword.upper())
        if handler is None:
            return f"error: unknown command {echo(frame.keyword)}"
        try:
            return handler(self, frame.args, now)
        except CommandError as exc:
            return f"error: {exc}"

    # ------------------------------------------------------------------ commands

    def _cmd_ping(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        return "ok"

    def _cmd_id(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        return (f"ok name={NAME} version={VERSION} protocol={self._protocol} "
                f"lasers={self._settings['lasers']}")

    def _start_move(self, deg: float, relative: bool, now: float) -> str:
        with self._lock:
            if not self._motor:
                raise CommandError("motor disabled")
            spd = self._spd()
            # relative moves count from where the table will stop, so MOVEBYs sent
            # during a move add up exactly
            base = self._profile.target if relative else 0
            target = round_half_away(base + deg * spd)
            if abs(target) > MAX_TARGET_STEPS:
                raise CommandError("value out of range target")
            p, v = self._profile.at(now)
            vmax = float(self._settings["speed"]) * spd
            amax = float(self._settings["accel"]) * spd
            self._profile = MotionProfile(now, p, v, target, plan_move(p, v, target, vmax, amax))
            self.events.append(("move", now, self._profile.end, target / spd))
            return f"ok {self._format_pos(target)}"

    def _cmd_move(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 1, 1)
        return self._start_move(parse_float(args[0]), False, now)

    def _cmd_moveby(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 1, 1)
        return self._start_move(parse_float(args[0]), True, now)

    def _cmd_wait(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        with self._lock:
            self._waiting = True
        stopped = False
        try:
            while not self._closed:
                with self._lock:
                    end = self._profile.end
                now = self._clock()
                remaining = end - now
                if remaining <= 0.0:
                    break
                # poll in small real-time slices so a fake clock may be advanced meanwhile
                slice_s = min(remaining, 0.01)
                if self._sleeper is not None:
                    # Time passes by sleeping on the clock (simulated: at once), in slices
                    # so that a STOP sent meanwhile is still seen.
                    self._sleeper.sleep_until(min(end, now + 0.01))
                    if self._held:
                        continue
                    event = self._next_event(0.0)
                elif self._held:  # like the C firmware, look at one line only
                    with self._input:
                        self._input.wait(slice_s)
                    continue
                else:
                    event = self._next_event(slice_s)
                if event is None or not self._count(event):
                    continue
                verdict = self._examine_during_wait(event)
                if verdict == "discard":
                    continue
                self._held.append(event)
                if verdict == "stop":
                    stopped = True
                    break
        finally:
            with self._lock:
                self._waiting = False
                self._last_activity = self._clock()
        return "error: stopped" if stopped else "ok"

    def _examine_during_wait(self, event: object) -> str:
        """Decide about a line that arrives during WAIT: 'stop', 'discard' or 'hold'."""
        frame = parse_frame(event)
        if frame.error is not None:
            return "hold"
        n = frame.number
        if n is not None and n != 0 and n == self._last_n and self._last_reply is None:
            log.debug("discarding resend of the pending WAIT")
            return "discard"
        acceptable = n is None or n == 0 or n == self._last_n + 1
        if acceptable and frame.keyword is not None and frame.keyword.upper() == "STOP" \
                and not frame.args:
            self._emergency_stop(self._clock())
            return "stop"
        return "hold"

    def _cmd_pos(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        with self._lock:
            steps, _ = self._profile.at(now)
            return f"ok {self._format_pos(steps)}"

    def _cmd_zero(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        with self._lock:
            if now < self._profile.end:
                raise CommandError("moving")
            self._profile = MotionProfile.rest(now, 0)
        return "ok"

    def _cmd_motor(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 1, 1)
        enable = parse_bool(args[0])
        with self._lock:
            if not enable:
                self._halt(now)  # a disabled driver ignores step pulses
            self._motor = enable
        return "ok"

    def _cmd_laser(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 1, 2)
        index = parse_int(args[0])
        on = parse_bool(args[1]) if len(args) == 2 else None
        with self._lock:
            if not 0 <= index < int(self._settings["lasers"]):
                raise CommandError("laser index out of range")
            if on is None:
                return f"ok {int(self._laser_on[index])}"
            self._laser_on[index] = on
        return "ok"

    def _cmd_stop(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        self._emergency_stop(now)
        return "ok"

    def _cmd_status(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        with self._lock:
            steps, _ = self._profile.at(now)
            bits = "".join(str(int(on)) for on in self._laser_on[: int(self._settings["lasers"])])
            return (f"ok pos={self._format_pos(steps)} moving={int(now < self._profile.end)} "
                    f"motor={int(self._motor)} lasers={bits}")

    def _setting_key(self, token: str) -> str:
        key = token.lower()
        if key not in SETTINGS:
            raise CommandError(f"unknown setting {echo(token)}")
        return key

    def _cmd_set(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 2, 2)
        key = self._setting_key(args[0])
        spec = SETTINGS[key]
        value: float | int = (parse_int(args[1]) if spec.kind is int
                              else parse_float(args[1]))
        too_low = value <= spec.low if spec.low_open else value < spec.low
        if too_low or value > spec.high:
            raise CommandError(f"value out of range {key}")
        with self._lock:
            if key == "steps_per_deg" and now < self._profile.end:
                raise CommandError("moving")
            self._settings[key] = value
            if key == "lasers":
                for i in range(int(value), MAX_LASERS):
                    self._laser_on[i] = False
        return "ok"

    def _cmd_get(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 1, 1)
        key = self._setting_key(args[0])
        with self._lock:
            return f"ok {format_setting(self._settings[key])}"

    def _cmd_save(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        with self._lock:
            self._eeprom = dict(self._settings)
        return "ok"

    def _cmd_reset(self, args: tuple[str, ...], now: float) -> str:
        nargs(args, 0, 0)
        self._restart_pending = True  # restart after the reply has gone out
        return "ok"


_HANDLERS: dict[str, Callable[[VirtualFirmware, tuple[str, ...], float], str]] = {
    "PING": VirtualFirmware._cmd_ping,
    "ID": VirtualFirmware._cmd_id,
    "MOVE": VirtualFirmware._cmd_move,
    "MOVEBY": VirtualFirmware._cmd_moveby,
    "WAIT": VirtualFirmware._cmd_wait,
    "POS": VirtualFirmware._cmd_pos,
    "ZERO": VirtualFirmware._cmd_zero,
    "MOTOR": VirtualFirmware._cmd_motor,
    "LASER": VirtualFirmware._cmd_laser,
    "STOP": VirtualFirmware._cmd_stop,
    "STATUS": VirtualFirmware._cmd_status,
    "SET": VirtualFirmware._cmd_set,
    "GET": VirtualFirmware._cmd_get,
    "SAVE": VirtualFirmware._cmd_save,
    "RESET": VirtualFirmware._cmd_reset,
}
VirtualFirmware.COMMANDS = tuple(_HANDLERS)
