"""The device profile: round trip, kept apart from calibration, one clear error per fault."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scanner.devices.profile import (
    CameraProfile,
    DeviceProfile,
    ProjectorProfile,
    SerialProfile,
    default_profile_path,
)
from scanner.errors import InputError


def _profile() -> DeviceProfile:
    return DeviceProfile(
        CameraProfile("/dev/video0", "HD Pro Webcam C920", "MJPG", (1280, 960), 2,
                      {"exposure_time_absolute": 150, "gain": 0},
                      {"exposure_time_absolute": 300}, 0.12),
        SerialProfile("/dev/ttyACM0"), ProjectorProfile(1, 0.08))


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "devices.json"
    _profile().save(path)
    assert DeviceProfile.load(path) == _profile()
    DeviceProfile().save(path)  # every part optional
    assert DeviceProfile.load(path) == DeviceProfile()


def test_default_path_follows_xdg(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    assert default_profile_path() == tmp_path / "triscan" / "devices.json"


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda d: d["camera"].pop("path"), "camera.path: missing"),
    (lambda d: d["camera"].__setitem__("size", [1280]), "camera.size"),
    (lambda d: d["camera"].__setitem__("pixel_format", "JPEG2"), "camera.pixel_format"),
    (lambda d: d["camera"]["controls"].__setitem__("gain", "high"), "camera.controls.gain"),
    (lambda d: d["camera"].__setitem__("latency_s", -1), "camera.latency_s"),
    (lambda d: d["serial"].__setitem__("baudrate", "fast"), "serial.baudrate"),
    (lambda d: d["projector"].__setitem__("display", -2), "projector.display"),
    (lambda d: d.__setitem__("version", 7), "version"),
    (lambda d: d.__setitem__("format", "triscan-calibration"), "not a triscan device profile"),
])
def test_bad_fields_give_one_line_errors(tmp_path: Path, edit, needle: str) -> None:
    path = tmp_path / "devices.json"
    doc = _profile().to_dict()
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as info:
        DeviceProfile.load(path)
    assert needle in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_and_broken_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        DeviceProfile.load(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        DeviceProfile.load(tmp_path / "bad.json")
