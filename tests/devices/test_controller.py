"""The host driver `scanner.devices.controller.Controller` against the virtual firmware.

Through ``sim://`` URLs and through an injected `VirtualSerial`, with faults:
garbage before replies, lost replies, a hung board, a pulled cable, a board
that restarts, a firmware of another protocol version.  Timeouts are small
so that every failure case ends in well under a second or two.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import re
import threading
import time
from collections.abc import Iterator

import pytest
import serial

from scanner.devices.controller import ArgumentError, Controller, FirmwareInfo
from scanner.devices.serial_lines import parse_reply
from scanner.errors import (
    BoardRestarted,
    DeviceTimeout,
    FirmwareError,
    InputError,
    NoTriscanFirmware,
    PortBusy,
    PortError,
    PortGone,
    PortNotFound,
    PortPermission,
    ProtocolError,
    WrongBaud,
)
from sim.firmware import VirtualFirmware
from sim.transport import VirtualSerial
from sim.urlhandler import register

FAST = {"timeout": 0.2, "move_timeout": 2.0, "retries": 2}


@pytest.fixture(autouse=True)
def _sim_urls() -> None:
    register()


@pytest.fixture
def board() -> Iterator[tuple[VirtualFirmware, VirtualSerial]]:
    fw = VirtualFirmware()
    port = VirtualSerial(fw, timeout=3.0)
    yield fw, port
    port.close()
    fw.close()


def firmware_of(ctl: Controller) -> VirtualFirmware:
    fw = ctl.transport.firmware
    assert isinstance(fw, VirtualFirmware)
    return fw


def test_connects_through_a_sim_url() -> None:
    with Controller("sim://?seed=1", **FAST) as ctl:
        assert ctl.info == FirmwareInfo("triscan-virtual", "0.1.0", 1, 2)
        assert ctl.identify() == ctl.info
        assert ctl.lasers == 2
        ctl.ping()
    assert not ctl.is_open
    assert not ctl.transport.is_open  # the controller opened it, so it closed it


def test_moves_return_quantised_positions() -> None:
    with Controller("sim://", **FAST) as ctl:
        assert ctl.move_to(10) == 10.0125  # 88.89 microsteps rounded to 89
        assert ctl.move_by(-20) == -10.0125
        assert ctl.move_to(5, wait=False) == 4.95  # the rounded target
        ctl.wait_moves()
        assert ctl.position() == 4.95
        assert ctl.move_by(0.06, wait=False) == 5.0625
        ctl.wait_moves(timeout=1.0)
        assert firmware_of(ctl).state_at().angle_deg == pytest.approx(5.0625)
        assert ctl.status() == {"pos": 5.0625, "moving": False, "motor": True,
                                "lasers": (False, False)}


def test_injected_transport_is_used_as_is(board: tuple[VirtualFirmware, VirtualSerial]) -> None:
    fw, port = board
    with Controller(port, **FAST) as ctl:
        assert ctl.port == "sim://"
        assert ctl.move_to(90) == 90.0
        assert fw.state_at().angle_deg == pytest.approx(90.0)
    assert port.is_open  # not ours to close
    assert port.timeout == 3.0  # restored


def test_lasers_on_and_off() -> None:
    with Controller("sim://", **FAST) as ctl:
        fw = firmware_of(ctl)
        ctl.set_laser(0, True)
        assert fw.state_at().lasers == (True, False)
        ctl.set_laser(1, True)
        assert ctl.status()["lasers"] == (True, True)
        ctl.set_laser(0, False)
        assert fw.state_at().lasers == (False, True)
        ctl.lasers_off()
        assert fw.state_at().lasers == (False, False)


def test_bad_arguments_are_refused_before_anything_is_sent() -> None:
    with Controller("sim://", **FAST) as ctl:
        fw = firmware_of(ctl)
        before = fw.lines_received
        bad_calls = [
            lambda: ctl.set_laser(2, True),
            lambda: ctl.set_laser(-1, True),
            lambda: ctl.set_laser(True, True),
            lambda: ctl.set_laser(0.5, True),  # type: ignore[arg-type]
            lambda: ctl.move_to(math.nan),
            lambda: ctl.move_to(math.inf),
            lambda: ctl.move_by("x"),  # type: ignore[arg-type]
            lambda: ctl.command("PING*16"),
            lambda: ctl.command("MOVE 1\nSTOP"),
            lambda: ctl.command("GET " + "a" * 60),
            lambda: ctl.command("  "),
            lambda: ctl.set_setting("speed", math.nan),
            lambda: ctl.set_setting("speed", "1 2"),
            lambda: ctl.get_setting("a b"),
            lambda: ctl.wait_moves(timeout=-1),
        ]
        for call in bad_calls:
            with pytest.raises(ValueError) as info:
                call()
            assert isinstance(info.value, InputError) and isinstance(info.value, ArgumentError)
        assert fw.lines_received == before


def test_laser_index_message_names_the_range() -> None:
    with Controller("sim://?lasers=3", **FAST) as ctl, \
            pytest.raises(ValueError, match=r"laser 3 does not exist.*3 lasers.*0 to 2"):
        ctl.set_laser(3, True)


def test_settings_round_trip_and_laser_count_follows() -> None:
    with Controller("sim://", **FAST) as ctl:
        ctl.set_setting("speed", 360.0)
        assert ctl.get_setting("speed") == "360"
        ctl.set_setting("watchdog_ms", 2500)
        assert ctl.get_setting("watchdog_ms") == "2500"
        with pytest.raises(FirmwareError) as info:
            ctl.set_setting("speed", -1)
        assert info.value.reason == "value out of range speed"
        with pytest.raises(FirmwareError, match="unknown setting foo"):
            ctl.get_setting("foo")
        ctl.set_setting("lasers", 3)
        assert ctl.lasers == 3
        ctl.set_laser(2, True)
        assert firmware_of(ctl).state_at().lasers == (False, False, True)


def test_reply_parsing_skips_noise_and_comments() -> None:
    parse = parse_reply
    assert parse(b"ok") == (True, "")
    assert parse(b"ok 12.5000\r") == (True, "12.5000")
    assert parse(b"\xff\x00\x93Zok 12.5000") == (True, "12.5000")
    assert parse(b"xyzokok pos=1") == (True, "pos=1")  # 'ok' glued to noise is not a reply
    assert parse(b"\x81okerror: bad number x") == (False, "bad number x")
    assert parse(b"error: unknown command LOOK") == (False, "unknown command LOOK")
    assert parse(b"\xfe\xfferror: checksum") == (False, "checksum")
    assert parse(b"# watchdog: lasers off, ok") is None
    assert parse(b"okay") is None
    assert parse(b"\xff\xfe") is None
    assert parse(b"") is None


def test_garbage_before_replies_is_ignored() -> None:
    with Controller("sim://?seed=5&garbage=1.0", **FAST) as ctl:
        assert firmware_of(ctl).garbage == 1.0
        assert ctl.info.lasers == 2
        assert ctl.move_to(10) == 10.0125
        assert ctl.move_by(10) == 20.025
        ctl.set_laser(1, True)
        assert ctl.status() == {"pos": 20.025, "moving": False, "motor": True,
                                "lasers": (False, True)}
        assert ctl.get_setting("steps_per_deg") == "8.888889"


def test_lost_reply_is_resent_and_executed_once(
        board: tuple[VirtualFirmware, VirtualSerial]) -> None:
    fw, port = board
    with Controller(port, timeout=0.2, move_timeout=2.0) as ctl:
        lines = fw.lines_received
        fw.drop_next = 1  # the reply to MOVEBY
        assert ctl.move_by(10) == 10.0125  # moved once, not twice
        assert fw.lines_received == lines + 4  # MOVEBY twice, WAIT, POS
        ctl.move_by(10, wait=False)
        fw.drop_next = 1  # the reply to WAIT
        t0 = time.monotonic()
        ctl.wait_moves()
        # The resend goes out when the move should be over (plus the reply timeout, about
        # 0.3 s in all), not after the whole move_timeout (2 s; room for a busy machine).
        assert time.monotonic() - t0 < 1.0
        assert ctl.position() == 20.025


def test_random_reply_loss_is_recovered() -> None:
    with Controller("sim://?seed=2&drop=0.3", timeout=0.1, move_timeout=0.3,
                    retries=6) as ctl:
        assert [ctl.move_by(d) for d in (10, 20, -30)] == [10.0125, 30.0375, 0.0]
        ctl.set_laser(0, True)
        assert firmware_of(ctl).state_at().lasers == (True, False)


def test_hung_board_gives_device_timeout_naming_command_port_and_time() -> None:
    url = "sim://?stall_after=8"  # PING, ID, two LASER, GET speed/accel, POS; then one more
    ctl = Controller(url, timeout=0.2, retries=1)
    ctl.ping()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as info:
        ctl.move_to(5)
    elapsed = time.monotonic() - t0
    message = str(info.value)
    assert "'MOVE 5'" in message and url in message
    assert re.search(r"after 0\.[3-5]\d s", message), message
    assert info.value.command == "MOVE 5" and info.value.port == url
    assert 0.35 < info.value.waited_s < 0.6
    assert elapsed < 1.5  # including the attempt to switch the lasers off
    t0 = time.monotonic()
    ctl.close()
    assert time.monotonic() - t0 < 1.0


def test_board_that_never_answers_fails_to_connect_in_bounded_time() -> None:
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"'PING' from sim://\?stall_after=0 after"):
        Controller("sim://?stall_after=0", timeout=0.2, retries=1)
    assert time.monotonic() - t0 < 1.5


def test_missing_port_gives_one_line_port_error() -> None:
    with pytest.raises(PortNotFound) as info:
        Controller("/dev/ttyDOESNOTEXIST", timeout=0.2)
    message = str(info.value)
    assert message.startswith("cannot open serial port /dev/ttyDOESNOTEXIST: ")
    assert "\n" not in message


def test_a_port_another_program_holds_is_port_busy() -> None:
    main, sub = os.openpty()
    try:
        path = os.ttyname(sub)
        held = serial.Serial(path, 115200, exclusive=True)  # as a serial monitor holds it
        try:
            with pytest.raises(PortBusy, match=f"cannot open serial port {path}: .*another "
                                               "program is using the port"):
                Controller(path, timeout=0.2)
        finally:
            held.close()
    finally:
        os.close(sub)
        os.close(main)


def test_a_port_without_permission_is_port_permission(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(port: str, **kwargs: object) -> serial.SerialBase:
        # What pyserial raises for a node outside the user's groups (root never sees it).
        raise serial.SerialException(errno.EACCES, f"could not open port {port}: [Errno 13] "
                                                   f"Permission denied: {port!r}")

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    with pytest.raises(PortPermission, match=r"/dev/ttyACM0: Permission denied .*'dialout' "
                                             "group") as info:
        Controller("/dev/ttyACM0", timeout=0.2)
    assert "\n" not in str(info.value)


def test_bad_sim_url_gives_port_error() -> None:
    with pytest.raises(PortError, match="unknown option 'frob'"):
        Controller("sim://?frob=1", timeout=0.2)


def test_lasers_go_off_when_a_command_fails() -> None:
    with Controller("sim://", **FAST) as ctl:
        fw = firmware_of(ctl)
        ctl.set_laser(0, True)
        ctl.set_laser(1, True)
        ctl.set_motor(False)
        with pytest.raises(FirmwareError) as info:
            ctl.move_to(10)
        assert info.value.reason == "motor disabled"
        assert "MOVE 10" in str(info.value)
        assert fw.state_at().lasers == (False, False)


def test_lasers_go_off_even_when_replies_are_lost(caplog: pytest.LogCaptureFixture) -> None:
    with Controller("sim://", timeout=0.1, retries=1) as ctl:
        fw = firmware_of(ctl)
        ctl.set_laser(1, True)
        fw.drop_reply = 1.0  # the board executes commands but every reply is lost
        with caplog.at_level(logging.WARNING, logger="scanner.devices.controller"), \
                pytest.raises(DeviceTimeout):
            ctl.position()
        assert fw.state_at().lasers == (False, False)
        assert "could not confirm lasers 0, 1 off" in caplog.text
        fw.drop_reply = 0.0


def test_close_switches_lasers_off() -> None:
    ctl = Controller("sim://", **FAST)
    fw = firmware_of(ctl)
    ctl.set_laser(1, True)
    ctl.close()
    ctl.close()  # twice is fine
    assert fw.state_at().lasers == (False, False)
    with pytest.raises(PortError, match="closed"):
        ctl.ping()


def test_emergency_stop(board: tuple[VirtualFirmware, VirtualSerial]) -> None:
    fw, port = board
    with Controller(port, **FAST) as ctl:
        ctl.set_laser(0, True)
        ctl.set_setting("speed", 10)
        ctl.move_to(90, wait=False)
        ctl.emergency_stop()
        state = ctl.status()
        assert state["moving"] is False and state["motor"] is False
        assert state["lasers"] == (False, False)
        assert 0 <= float(state["pos"]) < 90  # type: ignore[arg-type]
        with pytest.raises(FirmwareError, match="motor disabled"):
            ctl.move_to(1)
        ctl.set_motor(True)
        ctl.set_setting("speed", 720)
        assert ctl.move_to(1) == 1.0125
        # a WAIT cut short by STOP is an error for whoever waited
        ctl.set_setting("speed", 10)
        ctl.move_to(90, wait=False)

        def panic_button() -> None:  # another sender on the line, once WAIT is pending
            end = time.monotonic() + 2.0
            while not fw.waiting and time.monotonic() < end:
                time.sleep(0.001)
            fw.receive(b"STOP\n")

        threading.Thread(target=panic_button).start()
        with pytest.raises(FirmwareError, match="stopped"):
            ctl.wait_moves()
        assert fw.state_at().angle_deg < 90


def test_protocol_version_mismatch() -> None:
    fw = VirtualFirmware(protocol=2)
    port = VirtualSerial(fw, timeout=1.0)
    try:
        with pytest.raises(ProtocolError) as info:
            Controller(port, **FAST)
        message = str(info.value)
        assert "protocol 2" in message and "protocol 1" in message
    finally:
        port.close()
        fw.close()
    with pytest.raises(ProtocolError, match="protocol 7"):
        Controller("sim://?protocol=7", **FAST)


def test_pulled_cable_gives_port_gone(board: tuple[VirtualFirmware, VirtualSerial]) -> None:
    _, port = board
    ctl = Controller(port, **FAST)
    ctl.set_laser(0, True)
    port.disconnect()
    with pytest.raises(PortGone, match=r"lost serial port sim://") as info:
        ctl.ping()
    assert "\n" not in str(info.value)
    ctl.close()  # best effort, no exception


def test_board_restart_is_resynchronised(
        board: tuple[VirtualFirmware, VirtualSerial], caplog: pytest.LogCaptureFixture) -> None:
    fw, port = board
    with Controller(port, **FAST) as ctl:
        assert ctl.move_to(10) == 10.0125
        fw.restart()  # e.g. a brown-out: line numbers start again at 1
        # The position is 0 again: whoever moves the table must know (a scan stops).
        with pytest.raises(BoardRestarted, match=f"board on {re.escape(ctl.port)} restarted"):
            ctl.position()
        # Line numbers are in step again: the board is usable at once.
        assert ctl.position() == 0.0
        assert ctl.move_by(10) == 10.0125
        ctl.set_setting("speed", 100)
        ctl.command("SAVE")
        ctl.set_setting("speed", 50)
        assert ctl.reset() == ctl.info
        assert ctl.get_setting("speed") == "100"


def test_partial_line_and_banner_before_connecting(
        board: tuple[VirtualFirmware, VirtualSerial]) -> None:
    fw, port = board
    fw.restart()  # prints its banner
    port.write(b"MOV")  # a previous program died in the middle of a line
    with Controller(port, **FAST) as ctl:
        assert ctl.move_to(1) == 1.0125


def test_without_line_numbers() -> None:
    with Controller("sim://", line_numbers=False, **FAST) as ctl:
        assert ctl.move_to(10) == 10.0125
        ctl.set_laser(0, True)
        assert ctl.status()["lasers"] == (True, False)
        with pytest.raises(FirmwareError, match="unknown command FOO"):
            ctl.command("FOO")


def test_raw_command_returns_reply_data() -> None:
    with Controller("sim://", **FAST) as ctl:
        assert ctl.command("ID").startswith("name=triscan-virtual ")
        assert ctl.command("PING") == ""
        assert ctl.command("laser 0") == "0"


@pytest.mark.parametrize("kwargs", [{"timeout": 0}, {"move_timeout": -1}, {"retries": -1},
                                    {"timeout": math.nan}])
def test_bad_constructor_arguments(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        Controller("sim://", **kwargs)


# ------------------------------------------------------------------ not triscan's firmware


class _Talker(serial.SerialBase):
    """A port whose far end says ``banner`` once and ``reply`` to every line it is sent."""

    def __init__(self, banner: bytes, reply: bytes, baudrate: int = 115200) -> None:
        self._out = bytearray(banner)
        self._reply = reply
        super().__init__("talker://", baudrate=baudrate, timeout=0.1)

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self) -> None:
        pass

    @property
    def in_waiting(self) -> int:
        return len(self._out)

    def read(self, size: int = 1) -> bytes:
        if not self._out:
            time.sleep(min(self._timeout or 0.0, 0.02))
        data = bytes(self._out[:size])
        del self._out[:size]
        return data

    def write(self, data: bytes) -> int:
        self._out += self._reply * bytes(data).count(b"\n")
        return len(data)

    def reset_input_buffer(self) -> None:
        pass  # the banner must survive the controller's flush before its first PING


@pytest.mark.parametrize(("banner", "reply", "firmware", "said"), [
    (b"\r\nGrbl 1.1h ['$' for help]\r\n", b"error:20\r\n", "GRBL",
     "answered \"Grbl 1.1h ['$' for help]\", 'error:20' but never a protocol-1 reply"),
    (b"start\necho:Marlin 2.1.2\n", b'echo:Unknown command: "X"\nok\n', "Marlin",
     "no protocol version"),
    (b"FabScanPi ready\n", b"?\n", "FabScanPi", "never a protocol-1 reply"),
    (b"hello\n", b"what?\n", None, "answered 'hello', 'what?' but never"),
], ids=["grbl", "marlin", "fabscan", "unknown"])
def test_another_firmware_is_no_triscan_firmware_named_by_what_it_said(
        banner: bytes, reply: bytes, firmware: str | None, said: str) -> None:
    with pytest.raises(NoTriscanFirmware) as info:
        Controller(_Talker(banner, reply), timeout=0.1, retries=1)
    assert info.value.firmware == firmware
    assert said in str(info.value) and "talker://" in str(info.value)
    assert "\n" not in str(info.value)


def test_garbage_only_is_wrong_baud() -> None:
    noise = bytes([0xF8, 0x80, 0x00, 0xFE, 0x86, 0x98, 0xE0, 0x1C])  # 115200 bytes at 9600
    with pytest.raises(WrongBaud, match=r"talker:// sent \d+ bytes at 9600 baud but not one "
                                        "line of text") as info:
        Controller(_Talker(noise, noise[:4], baudrate=9600), timeout=0.1, retries=1)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, ProtocolError)


def test_silence_is_still_a_device_timeout() -> None:
    with pytest.raises(DeviceTimeout):
        Controller(_Talker(b"\0\r\n", b""), timeout=0.1, retries=1)
