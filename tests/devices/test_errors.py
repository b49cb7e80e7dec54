"""Typed errors: what a program must tell apart is a class, and ``doctor`` picks its fix by it.

Every message here is written so that it does *not* contain the words the fix used
to be chosen by ("busy", "permission", "no such device", ...): only the type can
lead ``doctor`` to the right fix.
"""

from __future__ import annotations

import errno
from typing import Any

import pytest
import serial

from scanner.devices import doctor
from scanner.devices.discovery import SerialPortInfo
from scanner.devices.profile import CameraProfile, DeviceProfile
from scanner.devices.serial_lines import open_port
from scanner.errors import (
    CameraBusy,
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraGone,
    CameraNotFound,
    CameraPermission,
    DeviceError,
    DeviceTimeout,
    NotACaptureDevice,
    NoTriscanFirmware,
    PortBusy,
    PortError,
    PortGone,
    PortNotFound,
    PortPermission,
    ProjectorError,
    ProjectorGone,
    ProtocolError,
    TriscanError,
    WrongBaud,
)

NODE = "/dev/video0"
CAM = DeviceProfile(camera=CameraProfile(NODE, latency_s=0.1))
UNO = SerialPortInfo("/dev/ttyACM0", "Arduino Uno", 0x2341, 0x0043, "Arduino")
NEUTRAL = f"camera {NODE}: something went wrong"  # names the device, says nothing of the kind


@pytest.mark.parametrize(("cls", "parent"), [
    (CameraNotFound, CameraError), (CameraPermission, CameraError), (CameraBusy, CameraError),
    (CameraGone, CameraError), (CameraFormatUnavailable, CameraError),
    (CameraControlMissing, CameraError), (CameraFrameTimeout, CameraError),
    (NotACaptureDevice, CameraError), (PortNotFound, PortError), (PortPermission, PortError),
    (PortBusy, PortError), (PortGone, PortError), (NoTriscanFirmware, ProtocolError),
    (WrongBaud, ProtocolError), (ProjectorGone, ProjectorError), (ProjectorError, DeviceError),
])
def test_each_kind_is_caught_by_its_family(cls: type[Exception], parent: type[Exception]) -> None:
    assert issubclass(cls, parent) and issubclass(cls, DeviceError)
    assert issubclass(cls, TriscanError)  # the command line prints it as one line


def test_the_projector_module_still_exports_projector_error() -> None:
    from scanner.devices.projector import ProjectorError as Exported

    assert Exported is ProjectorError


# ---------------------------------------------------------------------- camera


def _camera_finding(error: Exception) -> doctor.Finding:
    def opener(path: str, **kwargs: Any) -> Any:
        raise error

    found = doctor.check_profile_camera(profile=CAM, opener=opener)
    assert not found[0].ok and found[0].message == str(error)
    return found[0]


@pytest.mark.parametrize(("error", "fix"), [
    (CameraNotFound(NEUTRAL), "run 'triscan devices' to find the camera, then 'triscan devices "
                              "set --video /dev/videoN'"),
    (CameraBusy(NEUTRAL), f"close the program using it ('fuser -v {NODE}' shows which)"),
    (CameraPermission(NEUTRAL), "run 'sudo usermod -aG video $USER', then log out and back in"),
    (CameraControlMissing(NEUTRAL), f"'triscan devices show {NODE}' lists the controls and "
                                    "their ranges; set valid ones with 'triscan devices set "
                                    f"--video {NODE} --control NAME=VALUE'"),
    (CameraFrameTimeout(NEUTRAL), "plug the camera into a USB port directly (not a hub) and "
                                  "close other programs streaming from it; if it still sends "
                                  "nothing, pick a smaller size with 'triscan devices set "
                                  f"--video {NODE} --size WxH'"),
    (NotACaptureDevice(NEUTRAL), "run 'triscan devices' to find the capture node, then "
                                 "'triscan devices set --video /dev/videoN'"),
    (CameraGone(NEUTRAL), "unplug and replug the camera, then run 'triscan doctor' again"),
], ids=["not-found", "busy", "permission", "control", "timeout", "not-capture", "gone"])
def test_doctor_picks_the_camera_fix_by_type(error: CameraError, fix: str) -> None:
    assert _camera_finding(error).fix == fix


def test_a_busy_camera_whose_message_does_not_say_busy_gets_the_busy_fix() -> None:
    f = _camera_finding(CameraBusy(f"camera {NODE}: the driver said EBUSY-like things"))
    assert f"fuser -v {NODE}" in f.fix


def test_the_words_of_a_plain_camera_error_choose_nothing() -> None:
    """Text that once chose a fix does not any more: an untyped error gets the generic fix."""
    for words in ("is in use by another program", "permission denied", "no such device",
                  "has no control 'gain'", "delivered no fresh frame", "does not offer MJPG"):
        f = _camera_finding(CameraError(f"camera {NODE} {words}"))
        assert f.fix == "unplug and replug the camera, then run 'triscan doctor' again", words


@pytest.mark.parametrize(("error", "expect"), [
    # The asked format is there at other sizes: keep it, take the first other size.
    (CameraFormatUnavailable(NEUTRAL, pixel_format="YUYV", size=(800, 600),
                             offered={"YUYV": [(800, 600), (640, 480)]}), "YUYV --size 640x480"),
    # Not offered: the first format triscan decodes that the camera has.
    (CameraFormatUnavailable(NEUTRAL, pixel_format="MJPG", offered={"H264": [(1920, 1080)],
                                                                    "NV12": [(640, 480)]}),
     "NV12 --size WxH"),
    # Offered but not decodable.
    (CameraFormatUnavailable(NEUTRAL, pixel_format="H264", offered={"H264": [(1920, 1080)],
                                                                    "GREY": [(640, 480)]}),
     "GREY --size WxH"),
    # Nothing known about what it offers (damaged frames, a frame of the wrong size).
    (CameraFormatUnavailable(NEUTRAL, pixel_format="MJPG", size=(640, 480)), "F --size WxH"),
], ids=["other-size", "not-offered", "not-decodable", "unknown"])
def test_the_format_fix_comes_from_the_errors_attributes(error: CameraFormatUnavailable,
                                                         expect: str) -> None:
    f = _camera_finding(error)
    assert f.fix == (f"pick one it offers: 'triscan devices show {NODE}', then 'triscan "
                     f"devices set --video {NODE} --format {expect}'")


# ---------------------------------------------------------------------- serial


def _serial_finding(error: Exception) -> doctor.Finding:
    def identify(port: str, baud: int) -> str:
        raise error

    (f,) = doctor.check_serial([UNO], open_port=lambda p: None, identify=identify)
    assert not f.ok
    return f


FLASH = "flash the triscan firmware: 'triscan firmware flash --port /dev/ttyACM0'"


@pytest.mark.parametrize(("error", "message", "fix"), [
    (NoTriscanFirmware("device on /dev/ttyACM0 said 'start'", firmware="Marlin"),
     "another firmware answers, Marlin (3D-printer firmware): device on /dev/ttyACM0 said "
     "'start'", FLASH),
    (NoTriscanFirmware("device on /dev/ttyACM0 said 'hello'", firmware="Klipper"),
     "another firmware answers, Klipper: device on /dev/ttyACM0 said 'hello'", FLASH),
    (NoTriscanFirmware("device on /dev/ttyACM0 said 'hello'"),
     "wrong firmware: device on /dev/ttyACM0 said 'hello'", FLASH),
    # Words of another firmware in an untyped error name nothing.
    (ProtocolError("device on /dev/ttyACM0: grbl marlin echo:"),
     "wrong firmware: device on /dev/ttyACM0: grbl marlin echo:", FLASH),
    (WrongBaud("/dev/ttyACM0 sent 9 bytes"), "/dev/ttyACM0 sent 9 bytes",
     "flash the triscan firmware, which talks at 115200 baud: 'triscan firmware flash --port "
     "/dev/ttyACM0'"),
    (DeviceTimeout("ID", "/dev/ttyACM0", 2.0),
     "no reply to ID in 2 s: no triscan firmware (or it is still booting)", FLASH),
    (PortBusy("/dev/ttyACM0: taken"), "held by another program",
     "close the program using it (serial monitor, Horus, ModemManager: 'sudo systemctl stop "
     "ModemManager')"),
    (PortPermission("/dev/ttyACM0: refused"), "permission denied",
     "add yourself to group dialout (see above)"),
    (PortGone("/dev/ttyACM0: went away"), "/dev/ttyACM0: went away",
     "unplug and replug the board, then run 'triscan doctor' again"),
], ids=["marlin", "unknown-name", "unnamed", "untyped", "wrong-baud", "timeout", "busy",
        "permission", "gone"])
def test_doctor_picks_the_serial_fix_by_type(error: Exception, message: str, fix: str) -> None:
    f = _serial_finding(error)
    assert (f.message, f.fix) == (message, fix)


def test_a_port_busy_on_opening_whose_message_does_not_say_busy() -> None:
    def held(port: str) -> None:
        raise PortBusy(f"cannot open serial port {port}: resource temporarily unavailable")

    (f,) = doctor.check_serial([UNO], open_port=held,
                               identify=lambda p, b: pytest.fail("must not identify"))
    assert f.message == "held by another program" and "ModemManager" in f.fix


@pytest.mark.parametrize(("code", "cls"), [
    (errno.ENOENT, PortNotFound), (errno.ENODEV, PortNotFound), (errno.EACCES, PortPermission),
    (errno.EPERM, PortPermission), (errno.EBUSY, PortBusy), (errno.EAGAIN, PortBusy),
    (errno.EIO, PortError),
])
def test_opening_a_port_raises_by_errno(monkeypatch: pytest.MonkeyPatch, code: int,
                                        cls: type[PortError]) -> None:
    def fail(port: str, **kwargs: object) -> serial.SerialBase:
        raise serial.SerialException(code, f"could not open port {port}: [Errno {code}]")

    monkeypatch.setattr(serial, "serial_for_url", fail)
    with pytest.raises(PortError) as info:
        open_port("/dev/ttyACM7", 115200, 0.1)
    assert type(info.value) is cls
    message = str(info.value)
    assert message.startswith("cannot open serial port /dev/ttyACM7: ") and "\n" not in message
