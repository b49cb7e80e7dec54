"""``triscan calibrate`` as a user meets it: small simulated runs, saved images, clear errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from cliutil import assert_one_line_error, triscan

from sim.rig import default_rig

# Small but complete: 640x480, 8 hand-held views, 9 table angles.
SMALL = ["--sim", "--resolution", "640x480", "--views", "8", "--angles=-40:40:10",
         "--no-progress"]


def test_calibrate_save_images_rerun_from_them_and_scan(tmp_path: Path) -> None:
    proc = triscan("calibrate", *SMALL, "--save-images", "imgs", "--opencv", "camera.yaml",
                   "--out", "cal.json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for name in ("cal.json", "cal.png", "camera.yaml", "imgs/manifest.json"):
        assert (tmp_path / name).stat().st_size > 100, name
    manifest = json.loads((tmp_path / "imgs/manifest.json").read_text())
    assert len(manifest["views"]) == 8 and len(manifest["table"]) == 9
    first = json.loads((tmp_path / "cal.json").read_text())
    assert first["version"] == 2 and first["board"]["spec"] == "chessboard:9x6:15mm"
    assert first["quality"]["reprojection_rms_px"] < 0.2
    # Every figure with its σ, in the file and in what the command prints.
    q = first["quality"]
    assert 0 < q["std_fx_px"] < 1 and 0 < q["std_k1"] and 0 < q["std_axis_direction_deg"] < 0.05
    assert 0 < q["std_laser_left_normal_deg"] < 0.05 and 0 < q["std_laser_right_distance_mm"]
    assert re.search(r"camera: fx [\d.]+ ± [\d.]+, fy", proc.stderr), proc.stderr
    assert re.search(r"turntable: .* direction ± [\d.]+°, centre ± [\d.]+ mm", proc.stderr)
    assert re.search(r"laser left: plane residual .*; normal ± [\d.]+°, distance ± [\d.]+ mm",
                     proc.stderr)

    again = triscan("calibrate", "--from", "imgs", "--out", "again.json", "--no-progress",
                    cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    second = json.loads((tmp_path / "again.json").read_text())
    # The same frames give the same calibration, offline.
    np.testing.assert_allclose(second["camera"]["matrix"], first["camera"]["matrix"],
                               rtol=1e-9)
    for a, b in zip(first["lasers"], second["lasers"], strict=True):
        np.testing.assert_allclose(a["normal"], b["normal"], atol=1e-9)

    # A plain folder of board pictures (no manifest) gives the camera intrinsics alone.
    plain = tmp_path / "plain"
    plain.mkdir()
    for f in sorted((tmp_path / "imgs").glob("view_*.png")):
        (plain / f.name).write_bytes(f.read_bytes())
    camera_only = triscan("calibrate", "--from", "plain", "--out", "plain.json", cwd=tmp_path)
    assert camera_only.returncode == 0, camera_only.stderr
    assert re.search(r"camera: fx [\d.]+ ± [\d.]+", camera_only.stderr), camera_only.stderr
    assert "at the image corners" in camera_only.stderr
    assert not (tmp_path / "plain.json").exists()
    fs = cv2.FileStorage(str(tmp_path / "plain.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), first["camera"]["matrix"],
                               rtol=1e-9)
    fs.release()

    # Reusing the camera skips the hand-held views.
    reuse = triscan("calibrate", *SMALL, "--camera", "cal.json", "--out", "reuse.json",
                    cwd=tmp_path)
    assert reuse.returncode == 0, reuse.stderr
    third = json.loads((tmp_path / "reuse.json").read_text())
    assert third["camera"]["matrix"] == first["camera"]["matrix"]
    assert third["quality"]["reprojection_rms_px"] is None

    scan = triscan("scan", "--sim", "--resolution", "640x480", "--steps", "4", "--no-progress",
                   "--calibration", "cal.json", "--out", "s.ply", cwd=tmp_path)
    assert scan.returncode == 0, scan.stderr


def test_calibrate_with_a_charuco_board_partly_out_of_view(tmp_path: Path) -> None:
    proc = triscan("calibrate", *SMALL, "--board", "charuco:11x8:15mm:11mm", "--out", "c.json",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "c.json").read_text())
    truth = default_rig(width=640, height=480).calibration()
    k = np.array(doc["camera"]["matrix"])
    assert abs(k[0, 0] / truth.camera.matrix[0, 0] - 1) < 0.005
    assert np.abs(k[:2, 2] - truth.camera.matrix[:2, 2]).max() < 1.5
    for las in doc["lasers"]:
        true_normal = truth.laser(las["name"]).plane.normal
        cos = abs(np.dot(las["normal"], true_normal))
        assert np.degrees(np.arccos(min(cos, 1.0))) < 0.2, las["name"]


@pytest.mark.parametrize(("args", "needles"), [
    (["--board", "chessboard:9x"], ["board 'chessboard:9x'"]),
    (["--board", "charuco:5x4:20mm:25mm"], ["charuco:5x4:20mm:25mm", "marker"]),
    (["--sim-light", "0.01"], ["found in 0 of 8", "too dark"]),
    (["--sim-board", "chessboard:8x6:15mm"], ["board chessboard:9x6:15mm found in 0 of 8"]),
    (["--sim-laser-turn", "16"], ["laser left", "where the laser line crosses it"]),
    (["--sim-laser-turn", "25"], ["laser left", "not seen at any of 9 table angles"]),
    (["--angles=10:0:5"], ["--angles"]),
])
def test_calibrate_errors_are_one_line(tmp_path: Path, args: list[str],
                                       needles: list[str]) -> None:
    proc = triscan("calibrate", *SMALL, *args, "--out", "c.json", cwd=tmp_path)
    if "--angles" in needles:  # an argparse usage error
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert "--angles" in proc.stderr
        return
    assert_one_line_error(proc, *needles)
    assert not (tmp_path / "c.json").exists()


def test_calibrate_from_a_folder_without_manifest(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    proc = triscan("calibrate", "--from", "empty", cwd=tmp_path)
    assert_one_line_error(proc, "--from empty", "manifest.json")


def test_calibrate_hardware_needs_a_board_and_a_camera(tmp_path: Path) -> None:
    proc = triscan("calibrate", cwd=tmp_path)
    assert_one_line_error(proc, "--origin-height MM is needed")
    proc = triscan("calibrate", "--origin-height", "20", cwd=tmp_path)
    assert_one_line_error(proc, "no scanner board named", "--port")
    proc = triscan("calibrate", "--origin-height", "20", "--port", "sim://", "--video",
                   "/dev/video97", cwd=tmp_path)
    assert_one_line_error(proc, "camera /dev/video97: no such device")


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda d: d["lasers"][0].pop("normal"), "lasers[0].normal: missing"),
    (lambda d: d["camera"].__setitem__("matrix", [[1, 0], [0, 1]]), "camera.matrix"),
    (lambda d: d["turntable"].pop("rotation"), "turntable.rotation: missing"),
    (lambda d: d.__setitem__("version", 9), "version 9 is not supported"),
    (lambda d: d["quality"].__setitem__("axis_residual_px", "small"),
     "quality.axis_residual_px"),
])
def test_scan_with_a_broken_calibration_file(tmp_path: Path, edit, needle: str) -> None:
    path = tmp_path / "bad.json"
    default_rig(width=320, height=240).calibration().save(path)
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    proc = triscan("scan", "--sim", "--resolution", "320x240", "--steps", "2", "--no-progress",
                   "--calibration", "bad.json", "--out", "s.ply", cwd=tmp_path)
    assert_one_line_error(proc, "bad.json", needle)
