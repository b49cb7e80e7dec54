"""``triscan doctor``: each check finds its problem and says the fix in one sentence."""

from __future__ import annotations

import glob
import grp
import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from cliutil import triscan

from scanner.devices import doctor
from scanner.devices.discovery import KNOWN_BOARDS, SerialPortInfo
from scanner.devices.profile import CameraProfile, DeviceProfile, SerialProfile
from scanner.errors import (
    CameraBusy,
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraGone,
    CameraNotFound,
    CameraPermission,
    DeviceTimeout,
    NoTriscanFirmware,
    PortBusy,
    PortGone,
    PortNotFound,
    PortPermission,
    WrongBaud,
)

UNO = SerialPortInfo("/dev/ttyACM0", "Arduino Uno", 0x2341, 0x0043, "Arduino")
CH340 = SerialPortInfo("/dev/ttyUSB0", "USB2.0-Serial", 0x1A86, 0x7523, "CH340 (Arduino clone)")
SIM = SerialPortInfo("sim://", "virtual firmware", None, None, "")
MM_RULE = 'SUBSYSTEM=="tty", ATTRS{idVendor}=="2341", ENV{ID_MM_DEVICE_IGNORE}="1"\n'


def test_groups_missing_and_present() -> None:
    gid = grp.getgrnam("dialout").gr_gid
    missing = doctor.check_groups(("dialout",), uid=1000, member_gids=[])
    assert not missing[0].ok and "usermod -aG dialout" in missing[0].fix
    present = doctor.check_groups(("dialout",), uid=1000, member_gids=[gid])
    assert present[0].ok


def test_no_camera_says_so() -> None:
    found = doctor.check_camera([])
    assert not found[0].ok and found[0].fix


# ---------------------------------------------------------------------- udev


def test_udev_rule_present(tmp_path: Path) -> None:
    (tmp_path / "99-arduino.rules").write_text("# mine\n" + MM_RULE)
    (f,) = doctor.check_udev([UNO], rules_dirs=[tmp_path])
    assert f.ok and "99-arduino.rules" in f.message and not f.fix


def test_udev_rule_missing_says_how_to_install_the_shipped_one(tmp_path: Path) -> None:
    (tmp_path / "50-other.rules").write_text('SUBSYSTEM=="tty", GROUP="dialout"\n')
    (f,) = doctor.check_udev([UNO], rules_dirs=[tmp_path, tmp_path / "absent"])
    assert not f.ok and "ModemManager" in f.message and "2341:0043" in f.message
    src = re.search(r"sudo cp (\S+) /etc/udev/rules\.d/", f.fix)
    assert src and Path(src.group(1)) == doctor.RULES_FILE and doctor.RULES_FILE.is_file()
    assert "udevadm control --reload && sudo udevadm trigger" in f.fix
    assert f.fix.count(". ") == 0  # one sentence


@pytest.mark.parametrize(("rule", "covers"), [
    (MM_RULE, True),
    ('ATTRS{idVendor}=="1a86|2341", ENV{ID_MM_DEVICE_IGNORE}:="1"', True),
    ('ATTRS{idVendor}=="2341", ATTRS{idProduct}=="00[0-9][0-9]", ENV{ID_MM_DEVICE_IGNORE}="1"',
     True),
    ('SUBSYSTEM=="tty", ATTRS{idVendor}=="2341", \\\n    ENV{ID_MM_DEVICE_IGNORE}="1"', True),
    ('ATTRS{idVendor}=="2341", ATTRS{idProduct}=="0042", ENV{ID_MM_DEVICE_IGNORE}="1"', False),
    ('ATTRS{idVendor}=="1a86", ENV{ID_MM_DEVICE_IGNORE}="1"', False),
    ('ATTRS{idVendor}!="2341", ENV{ID_MM_DEVICE_IGNORE}="1"', False),
    ('ATTRS{idVendor}=="2341", ENV{ID_MM_DEVICE_IGNORE}="0"', False),
    ('ATTRS{idVendor}=="2341", MODE="0660", GROUP="dialout"', False),
    ("# " + MM_RULE, False),
])
def test_which_rules_keep_modemmanager_off(tmp_path: Path, rule: str, covers: bool) -> None:
    (tmp_path / "60-x.rules").write_text(rule + "\n")
    (f,) = doctor.check_udev([UNO], rules_dirs=[tmp_path])
    assert f.ok is covers, rule


def test_a_rules_file_in_etc_hides_the_same_name_in_lib(tmp_path: Path) -> None:
    etc, lib = tmp_path / "etc", tmp_path / "lib"
    etc.mkdir()
    lib.mkdir()
    (lib / "99-triscan.rules").write_text(MM_RULE)
    assert doctor.check_udev([UNO], rules_dirs=[etc, lib])[0].ok
    (etc / "99-triscan.rules").write_text("")  # masked, as with a link to /dev/null
    assert not doctor.check_udev([UNO], rules_dirs=[etc, lib])[0].ok


def test_udev_has_nothing_to_say_without_a_scanner_board(tmp_path: Path) -> None:
    unknown = SerialPortInfo("/dev/ttyUSB3", "GPS", 0x1546, 0x01A7, "")
    assert doctor.check_udev([], rules_dirs=[tmp_path]) == []
    assert doctor.check_udev([unknown], rules_dirs=[tmp_path]) == []


def test_the_shipped_rules_file_covers_every_known_board() -> None:
    rules = [ln for ln in doctor.RULES_FILE.read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert doctor.RULES_FILE.read_text().startswith("# udev rules for triscan")
    key = re.compile(r'([A-Z_]+)(?:\{(\w+)\})?(==|=)"([^"]*)"')
    vendors = set()
    for rule in rules:
        keys = {(k, a): (op, v) for k, a, op, v in key.findall(rule)}
        assert len(key.findall(rule)) == len(rule.split(", ")), rule  # nothing unparsed
        assert keys[("SUBSYSTEM", "")] == ("==", "tty"), rule
        assert keys[("MODE", "")] == ("=", "0660") and keys[("GROUP", "")] == ("=", "dialout")
        assert keys[("ENV", "ID_MM_DEVICE_IGNORE")] == ("=", "1"), rule
        op, vid = keys[("ATTRS", "idVendor")]
        assert op == "==" and re.fullmatch(r"[0-9a-f]{4}", vid), rule
        vendors.add(int(vid, 16))
    assert vendors == {vid for vid, _ in KNOWN_BOARDS}
    for (vid, pid), kind in KNOWN_BOARDS.items():
        board = SerialPortInfo("/dev/ttyACM9", kind, vid, 0x0001 if pid is None else pid, kind)
        (f,) = doctor.check_udev([board], rules_dirs=[doctor.RULES_FILE.parent])
        assert f.ok, (kind, f)


# ---------------------------------------------------------------------- serial


def _free(port: str) -> None:
    """An ``open_port`` for a port that opens."""


@pytest.mark.parametrize(("error", "message", "needle"), [
    (PortBusy, "held by another program", "close the program"),
    (PortPermission, "permission denied", "dialout"),
    (PortNotFound, "cannot open serial port /dev/ttyACM0: gone", "unplug and replug the board"),
])
def test_a_port_that_cannot_be_opened(error: type[Exception], message: str,
                                      needle: str) -> None:
    def refuse(port: str) -> None:
        raise error(f"cannot open serial port {port}: gone")

    (f,) = doctor.check_serial([UNO], open_port=refuse,
                               identify=lambda p, b: pytest.fail("must not identify"))
    assert not f.ok and f.message == message and needle in f.fix


def test_the_default_open_port_raises_by_type(monkeypatch: pytest.MonkeyPatch) -> None:
    main, sub = os.openpty()
    try:
        path = os.ttyname(sub)
        doctor._open_exclusive(path)  # free: opens and closes
        import serial

        held = serial.Serial(path, 115200, exclusive=True)
        try:
            (f,) = doctor.check_serial([SerialPortInfo(path, "pty", None, None, "")],
                                       identify=lambda p, b: pytest.fail("must not identify"))
        finally:
            held.close()
    finally:
        os.close(sub)
        os.close(main)
    assert not f.ok and f.message == "held by another program" and "ModemManager" in f.fix
    with pytest.raises(PortNotFound):
        doctor._open_exclusive("/dev/ttyDOESNOTEXIST")


def test_a_board_without_triscan_firmware() -> None:
    def silent(port: str, baud: int) -> str:
        raise DeviceTimeout("ID", port, 2.0)

    (f,) = doctor.check_serial([UNO], open_port=_free, identify=silent)
    assert not f.ok and "triscan firmware flash --port /dev/ttyACM0" in f.fix
    assert "ID" in f.message
    assert "no reply to ID in 2 s: no triscan firmware (or it is still booting)" in f.message


def test_a_wrong_baud_in_the_profile_is_told_from_a_wrong_firmware() -> None:
    tried = []

    def only_115200(port: str, baud: int) -> str:
        tried.append(baud)
        if baud != 115200:
            raise DeviceTimeout("PING", port, 2.0, "while connecting; sent 4 times")
        return "triscan 1.0.0, protocol 1"

    profile = DeviceProfile(serial=SerialProfile("/dev/ttyACM0", 9600))
    (f,) = doctor.check_serial([UNO], profile=profile, open_port=_free,
                               identify=only_115200)
    assert tried == [9600, 115200]
    assert not f.ok and "9600 baud is wrong" in f.message and "answers at 115200" in f.message
    assert f.fix == "triscan devices set --port /dev/ttyACM0 --baud 115200"


def test_the_profiles_baud_is_used_for_its_port() -> None:
    tried = []

    def at(port: str, baud: int) -> str:
        tried.append((port, baud))
        return "triscan 1.0.0, protocol 1"

    profile = DeviceProfile(serial=SerialProfile("/dev/ttyUSB0", 57600))
    ok = doctor.check_serial([UNO, CH340], profile=profile, open_port=_free, identify=at)
    assert all(f.ok for f in ok)
    assert tried == [("/dev/ttyACM0", 115200), ("/dev/ttyUSB0", 57600)]
    assert "57600 baud" in ok[1].message


def test_wrong_baud_and_no_firmware_at_115200_either() -> None:
    def never(port: str, baud: int) -> str:
        raise DeviceTimeout("PING", port, 2.0)

    profile = DeviceProfile(serial=SerialProfile("/dev/ttyACM0", 9600))
    (f,) = doctor.check_serial([UNO], profile=profile, open_port=_free, identify=never)
    assert not f.ok and "no triscan firmware" in f.message and "9600" in f.message
    assert "triscan firmware flash --port /dev/ttyACM0" in f.fix


def test_another_firmware_is_named() -> None:
    def grbl(port: str, baud: int) -> str:
        raise NoTriscanFirmware(f"device on {port} answered \"Grbl 1.1h ['$' for help]\", "
                                "'error:20' but never a protocol-1 reply", firmware="GRBL")

    (f,) = doctor.check_serial([UNO], open_port=_free, identify=grbl)
    assert not f.ok and "GRBL" in f.message and "Grbl 1.1h" in f.message
    assert f.fix == "flash the triscan firmware: 'triscan firmware flash --port /dev/ttyACM0'"


def test_garbage_at_the_firmwares_baud_rate_is_another_baud_rate() -> None:
    def garbage(port: str, baud: int) -> str:
        raise WrongBaud(f"{port} sent 40 bytes at {baud} baud but not one line of text: the "
                        "board talks at another baud rate")

    (f,) = doctor.check_serial([UNO], open_port=_free, identify=garbage)
    assert not f.ok and f.message.startswith("/dev/ttyACM0 sent 40 bytes at 115200 baud")
    assert f.fix == ("flash the triscan firmware, which talks at 115200 baud: 'triscan "
                     "firmware flash --port /dev/ttyACM0'")


def test_a_firmware_of_another_protocol_version_through_sim() -> None:
    port = SerialPortInfo("sim://?protocol=2", "virtual firmware", None, None, "")
    (f,) = doctor.check_serial([port])
    assert not f.ok and "wrong firmware" in f.message and "protocol 2" in f.message
    assert "triscan firmware flash --port sim://?protocol=2" in f.fix


def test_a_board_that_never_answers_through_sim(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(doctor, "SERIAL_TIMEOUT_S", 0.3)
    port = SerialPortInfo("sim://?stall_after=0", "virtual firmware", None, None, "")
    (f,) = doctor.check_serial([port])
    assert not f.ok and f.message.startswith("no reply to PING in 0.3 s: no triscan firmware")


def test_the_virtual_firmware_is_identified() -> None:
    (f,) = doctor.check_serial([SIM], open_port=lambda p: pytest.fail("URLs are not opened"))
    assert f.ok, f
    assert "protocol 1" in f.message


def test_a_url_port_in_the_profile_is_checked() -> None:
    profile = DeviceProfile(serial=SerialProfile("sim://"))
    (f,) = doctor.check_serial([], profile=profile)
    assert f.ok and f.check == "serial sim://"


def test_a_profile_port_that_is_not_plugged_in() -> None:
    profile = DeviceProfile(serial=SerialProfile("/dev/ttyACM3"))
    found = doctor.check_serial([UNO], profile=profile, open_port=_free,
                                identify=lambda p, b: "triscan 1.0.0, protocol 1")
    assert [f.ok for f in found] == [False, True]
    assert "/dev/ttyACM3" in found[0].message and "not plugged in" in found[0].message
    assert found[0].fix == "save the board's port: 'triscan devices set --port /dev/ttyACM0'"
    (none,) = doctor.check_serial([], profile=profile)
    assert not none.ok and "/dev/ttyACM3" in none.message


def test_a_port_lost_while_identifying_is_not_called_a_firmware_problem() -> None:
    def lost(port: str, baud: int) -> str:
        raise PortGone(f"lost serial port {port}: device reports readiness but returned no data")

    (f,) = doctor.check_serial([UNO], open_port=_free, identify=lost)
    assert not f.ok and "lost serial port" in f.message and "replug" in f.fix


@pytest.fixture
def other_firmware() -> Iterator[Any]:
    """``start(banner, reply) -> pty path``: a pty whose far end plays another firmware.

    As on an Uno, opening the port resets the board, so the banner comes after the
    first bytes; every line sent gets ``reply``.
    """
    stops: list[Any] = []

    def start(banner: bytes, reply: bytes) -> str:
        main, sub = os.openpty()
        stop = threading.Event()

        def answer() -> None:
            buf, booted = b"", False
            while not stop.is_set():
                try:
                    buf += os.read(main, 256)
                except OSError:
                    return
                if not booted:
                    os.write(main, banner)
                    booted = True
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if line.strip():
                        os.write(main, reply)

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        stops.append((stop, main, sub, thread))
        return os.ttyname(sub)

    yield start
    for stop, main, sub, thread in stops:
        stop.set()
        os.close(sub)
        os.close(main)
        thread.join(timeout=2)


def test_grbl_is_named_by_what_it_said(other_firmware: Any,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    path = other_firmware(b"\r\nGrbl 1.1h ['$' for help]\r\n", b"error:20\r\n")
    monkeypatch.setattr(doctor, "SERIAL_TIMEOUT_S", 0.5)  # the default identify's deadline
    (f,) = doctor.check_serial([SerialPortInfo(path, "pty", None, None, "")],
                               open_port=_free)
    assert not f.ok and f.message.startswith("another firmware answers, GRBL"), f
    assert "answered \"Grbl 1.1h ['$' for help]\", 'error:20' but never a protocol-1 reply" \
        in f.message
    assert f"triscan firmware flash --port {path}" in f.fix


def test_marlin_is_named_by_what_it_said(other_firmware: Any) -> None:
    path = other_firmware(b"start\necho:Marlin 2.1.2\n",
                          b'echo:Unknown command: "X"\nok\n')
    (f,) = doctor.check_serial([SerialPortInfo(path, "pty", None, None, "")],
                               open_port=_free, identify=lambda p, b: doctor._identify(
                                   p, b, timeout_s=0.5))
    assert not f.ok and f.message.startswith("another firmware answers, Marlin"), f
    assert "no protocol version" in f.message and "'echo:Marlin 2.1.2'" in f.message


@pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="AVR toolchain or simavr not installed (./install.sh installs them)")
def test_the_real_firmware_is_identified_through_its_port() -> None:
    from sim.simavr import SimavrBoard

    board = SimavrBoard()
    try:
        port = SerialPortInfo(board.port, "simavr pty", None, None, "")
        (f,) = doctor.check_serial([port])
    finally:
        board.close()
    assert f.ok, f
    assert "protocol 1" in f.message


# ---------------------------------------------------------------------- profile camera

CAM = CameraProfile("/dev/video0", "HD Pro Webcam C920", "MJPG", (1280, 960), 2,
                    {"exposure_time_absolute": 150}, {}, 0.12)


class FakeCamera:
    """Just what the doctor uses of a V4L2Camera."""

    def __init__(self, card: str = "HD Pro Webcam C920", *,
                 capture_error: CameraError | None = None,
                 size: tuple[int, int] = (1280, 960)) -> None:
        self.card, self.pixel_format, self.size = card, "MJPG", size
        self.capture_error = capture_error
        self.timeouts: list[float] = []
        self.controls: list[dict[str, int | bool | str]] = []
        self.closed = False

    def capture(self, *, timeout: float = 5.0) -> Any:
        self.timeouts.append(timeout)
        if self.capture_error is not None:
            raise self.capture_error
        return SimpleNamespace(image=np.zeros((self.size[1], self.size[0], 3), np.uint8))

    def set_controls(self, values: Mapping[str, int | bool | str]) -> dict[str, int]:
        self.controls.append(dict(values))
        return {k: int(v) for k, v in values.items()}

    def close(self) -> None:
        self.closed = True


def _raising(error: Exception) -> Any:
    def opener(path: str, **kwargs: Any) -> FakeCamera:
        raise error

    return opener


def test_the_profile_camera_opens_as_the_profile_asks_and_delivers_a_frame() -> None:
    cam = FakeCamera()
    calls = []

    def opener(path: str, **kwargs: Any) -> FakeCamera:
        calls.append((path, kwargs))
        return cam

    profile = DeviceProfile(camera=CAM)
    found = doctor.check_profile_camera(profile=profile, opener=opener)
    assert [f.ok for f in found] == [True, True], found
    assert calls == [("/dev/video0", {"pixel_format": "MJPG", "size": (1280, 960),
                                      "buffers": 2,
                                      "controls": {"exposure_time_absolute": 150}})]
    assert cam.timeouts == [3.0] and cam.closed
    assert "HD Pro Webcam C920: MJPG 1280x960" in found[0].message
    assert "0.120 s (measured)" in found[1].message


NODE = "/dev/video0"


@pytest.mark.parametrize(("error", "in_fix"), [
    (CameraNotFound(f"camera {NODE}: no such device (is it plugged in? `triscan devices` lists "
                    "the cameras)"), "triscan devices set --video /dev/videoN"),
    (CameraBusy(f"camera {NODE} is in use by another program (close it; `fuser -v {NODE}` "
                "shows which)"), f"fuser -v {NODE}"),
    (CameraPermission(f"camera {NODE}: permission denied (add yourself to the video group: "
                      "sudo usermod -aG video $USER, then log in again)"), "usermod -aG video"),
    (CameraFormatUnavailable(
        f"camera {NODE} delivers YUYV 640x480 when asked for MJPG 1280x960 (it lists MJPG at "
        "1280x720, 640x480)", pixel_format="MJPG", size=(1280, 960),
        offered={"MJPG": [(1280, 720), (640, 480)], "YUYV": [(640, 480)]}),
     f"triscan devices set --video {NODE} --format MJPG --size 1280x720"),
    (CameraFormatUnavailable(f"camera {NODE} does not offer MJPG (it offers H264, GREY, YUYV)",
                             pixel_format="MJPG", offered={"H264": [(1920, 1080)],
                                                           "GREY": [(640, 480)],
                                                           "YUYV": [(640, 480)]}),
     f"triscan devices set --video {NODE} --format YUYV --size WxH"),
    (CameraControlMissing(f"camera {NODE} has no control 'gain' (it has: brightness, contrast)"),
     f"triscan devices show {NODE}' lists the controls"),
    (CameraControlMissing(f"camera {NODE} refused exposure_time_absolute = 150: an automatic "
                          "mode overrides it"), f"triscan devices show {NODE}' lists the controls"),
    (CameraControlMissing(f"camera {NODE}: exposure_time_absolute must be 3 to 2047, got 5000"),
     f"triscan devices show {NODE}' lists the controls"),
    (CameraError(f"camera {NODE} cannot be opened: Input/output error"), "replug the camera"),
    (CameraGone(f"camera {NODE} disconnected"), "replug the camera"),
], ids=["not-found", "busy", "permission", "size", "format", "no-control", "refused",
        "out-of-range", "other", "gone"])
def test_each_profile_camera_failure_has_its_fix(error: CameraError, in_fix: str) -> None:
    found = doctor.check_profile_camera(profile=DeviceProfile(camera=CAM),
                                        opener=_raising(error))
    assert not found[0].ok and found[0].message == str(error)
    assert in_fix in found[0].fix, found[0].fix
    assert found[0].fix.count(". ") == 0  # one sentence
    assert found[-1].ok  # the lag was measured, whatever the camera does now


def test_long_lists_in_camera_errors_are_shortened() -> None:
    offered = {f"F{i:03d}": [(640, 480)] for i in range(80)} | {"GREY": [(640, 480)]}
    (f, _lag) = doctor.check_profile_camera(
        profile=DeviceProfile(camera=CAM),
        opener=_raising(CameraFormatUnavailable(
            f"camera {NODE} does not offer MJPG (it offers {', '.join(offered)})",
            pixel_format="MJPG", offered=offered)))
    assert f.message == (f"camera {NODE} does not offer MJPG (it offers F000, F001, F002, F003, "
                         "F004, F005, F006, F007, ... 73 more)")
    assert "--format GREY" in f.fix  # chosen from the whole list


def test_a_profile_camera_that_sends_no_frame() -> None:
    cam = FakeCamera(capture_error=CameraFrameTimeout(f"camera {NODE} delivered no frame "
                                                      "within 3.0 s"))
    (f, _lag) = doctor.check_profile_camera(profile=DeviceProfile(camera=CAM),
                                           opener=lambda path, **kw: cam)
    assert not f.ok and "no frame within 3.0 s" in f.message
    assert "not a hub" in f.fix and cam.closed


def test_another_camera_on_the_profiles_node_is_a_warning() -> None:
    cam = FakeCamera(card="USB2.0 PC CAMERA")
    found = doctor.check_profile_camera(profile=DeviceProfile(camera=CAM),
                                        opener=lambda path, **kw: cam)
    assert [f.ok for f in found] == [True, False, True]
    assert "'USB2.0 PC CAMERA'" in found[1].message and "'HD Pro Webcam C920'" in found[1].message
    assert "recalibrate" in found[1].fix and "triscan devices set --video" in found[1].fix


def test_texture_controls_are_tried_too() -> None:
    cam = FakeCamera()
    profile = DeviceProfile(camera=CameraProfile(NODE, texture_controls={"gain": 4},
                                                 latency_s=0.1))
    assert all(f.ok for f in doctor.check_profile_camera(profile=profile,
                                                         opener=lambda p, **kw: cam))
    assert cam.controls == [{"gain": 4}]


def test_an_unmeasured_lag_is_reported() -> None:
    profile = DeviceProfile(camera=CameraProfile(NODE, latency_s=None))
    found = doctor.check_profile_camera(profile=profile, opener=lambda p, **kw: FakeCamera())
    assert found[0].ok
    assert not found[-1].ok and "not measured" in found[-1].message
    assert "0.10 s" in found[-1].message and "triscan devices latency" in found[-1].fix


def test_no_device_profile_is_not_an_error(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    (f,) = doctor.check_profile_camera(opener=lambda p, **kw: pytest.fail("nothing to open"))
    assert f.ok and "no device profile yet" in f.message and "triscan devices set" in f.message


def test_a_profile_without_camera_and_a_broken_profile(tmp_path: Path) -> None:
    path = tmp_path / "devices.json"
    DeviceProfile(serial=SerialProfile("/dev/ttyACM0")).save(path)
    (f,) = doctor.check_profile_camera(path)
    assert f.ok and "names no camera" in f.message
    path.write_text("{")
    (f,) = doctor.check_profile_camera(path)
    assert not f.ok and str(path) in f.message and "triscan devices set" in f.fix
    (f,) = doctor.check_profile_camera(tmp_path / "absent.json")
    assert not f.ok and "does not exist" in f.message


# ---------------------------------------------------------------------- all together


def test_run_checks_keeps_the_order_a_user_fixes_things(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    profile = tmp_path / "devices.json"
    DeviceProfile(camera=CameraProfile(NODE), serial=SerialProfile("sim://")).save(profile)
    monkeypatch.setattr(doctor, "list_serial_ports", lambda: [UNO])
    seen: dict[str, Any] = {}

    def stub(name: str) -> Any:
        def check(*args: Any, **kwargs: Any) -> list[doctor.Finding]:
            seen[name] = (args, kwargs)
            return [doctor.Finding(name, True, "")]

        return check

    for name in ("check_groups", "check_udev", "check_camera", "check_profile_camera",
                 "check_serial"):
        monkeypatch.setattr(doctor, name, stub(name))
    found = doctor.run_checks(profile)
    assert [f.check for f in found] == ["check_groups", "check_udev", "check_camera",
                                        "check_profile_camera", "check_serial"]
    assert seen["check_udev"][0] == ([UNO],) and seen["check_serial"][0] == ([UNO],)
    assert seen["check_serial"][1]["profile"].serial.port == "sim://"
    assert seen["check_profile_camera"][1]["profile"].camera.path == NODE


def test_run_checks_reports_a_broken_profile_once(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(doctor, "list_serial_ports", lambda: [])
    bad = tmp_path / "devices.json"
    bad.write_text("[]")
    found = doctor.run_checks(bad)
    assert sum(f.check == "device profile" for f in found) == 1
    assert any(f.check == "serial" and not f.ok for f in found)


def test_doctor_command_reports_and_exits_nonzero_on_problems(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "scanner", "doctor"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert "Traceback" not in proc.stderr
    problems = proc.stdout.count("FIX ")
    assert proc.returncode == (1 if problems else 0)
    assert ("problem" in proc.stdout.splitlines()[-1]) == bool(problems)


@pytest.mark.skipif(bool(glob.glob("/dev/video*")), reason="this machine has a camera")
def test_doctor_without_camera_or_board_exits_1(tmp_path: Path) -> None:
    proc = triscan("doctor", cwd=tmp_path, timeout=60)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "FIX  camera: no camera found" in proc.stdout
    assert "ok   device profile: no device profile yet" in proc.stdout
    assert proc.stdout.splitlines()[-1].endswith("found")
