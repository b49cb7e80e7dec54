"""``triscan decode`` and ``triscan calibrate projector`` on the real captures in shared/."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from cliutil import assert_one_line_error, triscan

from sim.rig import default_rig

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata" / "procam-graycode"
# Skipped only off CI: under CI=true a missing capture makes the tests fail.
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
needs_real = pytest.mark.skipif(not REAL.is_dir() and not ON_CI,
                                reason=f"real captures not present at {REAL}")


@needs_real
def test_decode_a_real_capture(tmp_path: Path) -> None:
    proc = triscan("decode", str(REAL / "capture_0"), "--projector-size", "1024x768",
                   "--out", "maps.npz", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    maps = np.load(tmp_path / "maps.npz")
    px, py, mask = maps["proj_x"], maps["proj_y"], maps["mask"]
    assert px.shape == (1024, 1280) and px.dtype == np.float32 and mask.dtype == bool
    assert 0.5 < mask.mean() < 0.95
    assert np.isfinite(px[mask]).all() and np.isnan(px[~np.isfinite(px)]).all()
    assert px[mask].min() >= 0 and px[mask].max() <= 1023 and py[mask].max() <= 767
    assert (tmp_path / "maps.png").stat().st_size > 10000


@needs_real
def test_decode_errors(tmp_path: Path) -> None:
    assert_one_line_error(triscan("decode", "nowhere", "--projector-size", "1024x768",
                                  cwd=tmp_path), "nowhere")
    # A 1920x1080 projector needs 46 frames; the capture has 42.
    assert_one_line_error(triscan("decode", str(REAL / "capture_0"), "--projector-size",
                                  "1920x1080", cwd=tmp_path), "42")


@needs_real
def test_calibrate_projector_from_two_real_captures_needs_a_camera(tmp_path: Path) -> None:
    proc = triscan("calibrate", "projector", str(REAL / "capture_0"), str(REAL / "capture_1"),
                   "--board", "chessboard:9x7:75mm", "--projector-size", "1024x768",
                   "--out", "p.json", cwd=tmp_path)
    assert_one_line_error(proc, "found in 2 of 2 captures", "need 4", "--calibration")
    # Each capture's corners did get projector coordinates on the way.
    for name in ("capture_0", "capture_1"):
        assert f"{name}: " in proc.stderr and "63 of 63 corners" in proc.stderr


def test_structured_scan_from_the_command_line(tmp_path: Path) -> None:
    proc = triscan("scan", "--sim", "--mode", "structured", "--steps", "1", "--no-progress",
                   "--out", "sl.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "1024x768 projector" in proc.stderr
    doc = json.loads((tmp_path / "sl.calibration.json").read_text())
    assert doc["projector"]["image_size"] == [1024, 768]
    cloud = o3d.io.read_point_cloud(str(tmp_path / "sl.ply"))
    assert len(cloud.points) > 50000 and cloud.has_colors()


def test_structured_scan_needs_a_projector_in_the_calibration(tmp_path: Path) -> None:
    default_rig().calibration().save(tmp_path / "laser.json")
    proc = triscan("scan", "--sim", "--mode", "structured", "--steps", "1", "--no-progress",
                   "--calibration", "laser.json", "--out", "sl.ply", cwd=tmp_path)
    assert_one_line_error(proc, "no projector", "calibrate projector")


def test_hardware_structured_scan_names_a_missing_display(tmp_path: Path) -> None:
    from sim.rig import default_rig

    default_rig(width=320, height=240).calibration().save(tmp_path / "cal.json")
    proc = triscan("scan", "--port", "sim://", "--mode", "structured", "--display", "5",
                   "--calibration", "cal.json", cwd=tmp_path, env={"SDL_VIDEODRIVER": "dummy"})
    assert_one_line_error(proc, "--display 5")
    assert proc.stdout == ""  # no library banner


def test_live_projector_calibration_names_what_is_missing(tmp_path: Path) -> None:
    env = {"DISPLAY": "", "WAYLAND_DISPLAY": "", "SDL_VIDEODRIVER": ""}
    proc = triscan("calibrate", "projector", cwd=tmp_path, env=env)
    assert_one_line_error(proc, "no graphical session")
    proc = triscan("calibrate", "projector", "--display", "0", "--video", "/dev/video97",
                   cwd=tmp_path, env={"SDL_VIDEODRIVER": "dummy"})
    assert_one_line_error(proc, "camera /dev/video97: no such device")
