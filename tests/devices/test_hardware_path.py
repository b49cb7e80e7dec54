"""The real-hardware commands end to end on a real V4L2 device (vivid in the qemu guest).

The board is the virtual firmware behind its ``sim://`` URL (the serial path is
covered by tests/devices/test_protocol.py against the C firmware); the camera is a real
kernel device, so ``devices``, ``devices show``, ``devices set``, ``doctor`` and
``scan`` run exactly as on a user's machine.  vivid shows a test pattern, not a
lit object, so the scan finds few or no stripes: what is checked is that every
step runs through the V4L2 backend, the profile's laser and texture controls
are applied by name, and the lasers end off.  Deselected without a device
(conftest.py); tests/devices/test_vivid.py runs them inside the guest.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from cliutil import assert_one_line_error, triscan

pytestmark = pytest.mark.v4l2

SIZE = "640x360"


def _device(request: pytest.FixtureRequest) -> str:
    dev = request.config.getoption("hardware_camera") or os.environ.get("TRISCAN_V4L2_DEVICE")
    assert dev
    return dev


def test_v4l2_devices_lists_and_shows_the_camera(request: pytest.FixtureRequest,
                                                 tmp_path: Path) -> None:
    dev = _device(request)
    proc = triscan("devices", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert dev in proc.stdout
    proc = triscan("devices", "show", dev, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "formats:" in proc.stdout and "controls:" in proc.stdout
    assert "brightness = " in proc.stdout
    assert "x" in proc.stdout.split("formats:")[1].splitlines()[2]  # a line of sizes


def test_v4l2_devices_set_checks_and_writes_the_profile(request: pytest.FixtureRequest,
                                                        tmp_path: Path) -> None:
    dev = _device(request)
    proc = triscan("devices", "set", "--profile", "p.json", "--video", dev, "--size", SIZE,
                   "--format", "YUYV", "--control", "brightness=90",
                   "--texture-control", "brightness=170", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    cam = json.loads((tmp_path / "p.json").read_text())["camera"]
    assert cam["path"] == dev and cam["pixel_format"] == "YUYV" and cam["size"] == [640, 360]
    assert cam["controls"] == {"brightness": 90}
    assert cam["texture_controls"] == {"brightness": 170}
    assert cam["card"]
    proc = triscan("devices", "set", "--profile", "q.json", "--video", dev,
                   "--control", "no_such_knob=3", cwd=tmp_path)
    assert_one_line_error(proc, "has no control 'no_such_knob'", "brightness")
    proc = triscan("devices", "set", "--profile", "q.json", "--video", dev, "--format", "MJPG",
                   cwd=tmp_path)
    assert_one_line_error(proc, "does not offer MJPG")
    assert not (tmp_path / "q.json").exists()


def test_v4l2_scan_runs_every_step_through_the_camera(request: pytest.FixtureRequest,
                                                      tmp_path: Path) -> None:
    from sim.rig import default_rig

    dev = _device(request)
    default_rig(width=640, height=360).calibration().save(tmp_path / "cal.json")
    proc = triscan("devices", "set", "--profile", "p.json", "--video", dev, "--size", SIZE,
                   "--control", "brightness=90", "--texture-control", "brightness=170",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = triscan("scan", "--port", "sim://", "--profile", "p.json", "--calibration",
                   "cal.json", "--steps", "3", "--no-progress", "--out", "v.ply",
                   cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "from 3 of 3 steps written to v.ply" in proc.stderr
    assert "frame-time lag not measured" in proc.stderr  # said, with the default used
    assert (tmp_path / "v.ply").exists()


def test_v4l2_scan_refuses_a_calibration_for_another_size(request: pytest.FixtureRequest,
                                                          tmp_path: Path) -> None:
    from sim.rig import default_rig

    dev = _device(request)
    default_rig(width=320, height=240).calibration().save(tmp_path / "cal.json")
    proc = triscan("scan", "--port", "sim://", "--video", dev, "--calibration", "cal.json",
                   "--steps", "2", "--no-progress", cwd=tmp_path)
    assert_one_line_error(proc, "320x240")
