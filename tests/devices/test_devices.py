"""Device discovery: cameras by V4L2 ioctl, serial boards by USB id, displays by SDL."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from scanner.devices import discovery as devices


def test_querycap_struct_is_decoded() -> None:
    caps = devices.V4L2_CAP_VIDEO_CAPTURE | devices.V4L2_CAP_DEVICE_CAPS
    buf = devices._QUERYCAP.pack(b"uvcvideo", b"HD Pro Webcam C920", b"usb-0000:00:14.0-1",
                                 0x060800, caps, devices.V4L2_CAP_VIDEO_CAPTURE, 0, 0, 0)
    assert devices.parse_querycap(buf) == ("uvcvideo", "HD Pro Webcam C920",
                                           "usb-0000:00:14.0-1", devices.V4L2_CAP_VIDEO_CAPTURE)
    # The ioctl number of _IOR('V', 0, struct v4l2_capability) from linux/videodev2.h.
    assert devices.VIDIOC_QUERYCAP == 0x80685600


def test_no_cameras_where_there_are_none(tmp_path: Path) -> None:
    (tmp_path / "video0").write_bytes(b"")  # not a device: the ioctl fails, it is skipped
    assert devices.list_cameras(str(tmp_path / "video*")) == []


def test_serial_boards_are_recognised(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = [
        SimpleNamespace(device="/dev/ttyS0", description="n/a", vid=None, pid=None),
        SimpleNamespace(device="/dev/ttyUSB0", description="USB Serial", vid=0x1A86, pid=0x7523),
        SimpleNamespace(device="/dev/ttyACM0", description="Arduino Uno", vid=0x2341, pid=0x0043),
        SimpleNamespace(device="/dev/ttyACM1", description="Pico", vid=0x2E8A, pid=0x000A),
    ]
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: fake)
    ports = devices.list_serial_ports()
    assert [p.device for p in ports] == ["/dev/ttyACM0", "/dev/ttyACM1", "/dev/ttyUSB0"]
    assert [p.kind for p in ports] == ["Arduino", "", "CH340 (Arduino clone)"]
    assert ports[0].usb_id == "2341:0043"
    assert len(devices.list_serial_ports(include_legacy=True)) == 4


def test_displays_are_reported_honestly(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    shown, why = devices.list_displays()
    assert shown == [] and "no graphical session" in why
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    shown, why = devices.list_displays()
    assert len(shown) == 1 and "dummy" in why


def test_devices_command_says_what_is_missing(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "scanner", "devices"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    for section in ("cameras (V4L2):", "serial ports:", "displays"):
        assert section in proc.stdout
    if not devices.list_cameras():
        assert "none found" in proc.stdout.split("serial ports:")[0]
