"""``triscan calibrate projector`` from SLStudio's phase-shift poses, and ``triscan cloud``
on the board and the skull of the same rig (real captures in ../shared/realdata/slstudio)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from cliutil import assert_one_line_error, triscan

from calibration.board import BoardSpec
from calibration.board_check import board_flatness
from scanner.io.calibration_file import Calibration
from scanner.io.capture import read_capture
from scanner.pipeline.capture_cloud import capture_cloud
from scanner.processing.structured.sequence import load_sequence
from scanner.processing.structured.texture import texture_image

SL = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata" / "slstudio"
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
POSES = [SL / "calibration" / f"calseq{i}" for i in range(1, 5)]
BOARD = "chessboard:13x9"  # 9 x 13 inner corners, square size not recorded

# SLStudio's own calibration of this rig reports these reprojection errors (px).
SLSTUDIO_CAMERA_PX, SLSTUDIO_PROJECTOR_PX, SLSTUDIO_STEREO_PX = 0.282, 0.463, 0.422


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    if not SL.is_dir():
        if ON_CI:
            pytest.fail(f"real captures missing at {SL}")
        pytest.skip(f"real captures not present at {SL}")
    tmp = tmp_path_factory.mktemp("slstudio")
    proc = triscan("calibrate", "projector", *map(str, POSES), "--sequence",
                   "slstudio-calibration", "--board", BOARD, "--out", "cal.json", cwd=tmp,
                   timeout=600)
    assert proc.returncode == 0, proc.stderr
    return tmp / "cal.json", proc.stderr


def test_phase_shift_calibration_beats_slstudio(calibrated: tuple[Path, str]) -> None:
    path, stderr = calibrated
    cal = Calibration.load(path)
    q = cal.quality
    assert cal.units == "board squares" and "board squares" in stderr
    assert q["reprojection_rms_px"] < SLSTUDIO_CAMERA_PX
    assert q["projector_rms_px"] < SLSTUDIO_PROJECTOR_PX
    assert q["stereo_rms_px"] < SLSTUDIO_STEREO_PX
    assert q["projector_views_used"] == 4
    assert "117 of 117 corners" in stderr
    # The projector sits beside the camera looking the same way (a rigid rig): its
    # optical axis within 30 degrees of the camera's, its focal length a real lens'.
    rot = cal.projector.camera_to_projector.rotation
    assert np.degrees(np.arccos(np.clip(rot[2, 2], -1, 1))) < 30
    assert 1000 < cal.projector.model.matrix[0, 0] < 6000
    doc = json.loads(path.read_text())
    assert doc["units"] == "board squares" and doc["board"]["spec"] == BOARD


@pytest.mark.parametrize("pose", [0, 2])
def test_reconstructed_board_is_flat(calibrated: tuple[Path, str], pose: int) -> None:
    cal = Calibration.load(calibrated[0])
    seq = load_sequence("slstudio-calibration")
    images = read_capture(POSES[pose], seq)
    det = BoardSpec.parse(BOARD).detect(texture_image(images, seq))
    assert det.ok, det.reason
    res = capture_cloud(images, seq, cal, stride=4)
    flat = board_flatness(res.pixels, res.cloud.points, det.image_points, det.object_points)
    assert flat.n_points > 8000
    # Measured 0.10-0.16 % of the corner grid's diagonal over the four poses.
    assert flat.relative < 0.0025, flat


def test_skull_cloud(calibrated: tuple[Path, str], tmp_path: Path) -> None:
    proc = triscan("cloud", str(SL / "skull_gray"), "--sequence", "slstudio-gray",
                   "--calibration", str(calibrated[0]), "--out", "skull.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "board squares" in proc.stderr
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "skull.ply")).points)
    # Measured 234 723 points: 52 % of the lit pixels (the Gray code has no inverses).
    assert len(pts) > 200_000
    # One compact object, nearer than the boards were: its depth spans a few squares.
    lo, hi = np.percentile(pts[:, 2], [1, 99])
    assert 0 < lo and hi - lo < 10
    extent = np.percentile(pts, 99, axis=0) - np.percentile(pts, 1, axis=0)
    assert (extent[:2] > 5).all() and (extent[:2] < 30).all()


def test_cloud_errors(calibrated: tuple[Path, str], tmp_path: Path) -> None:
    assert_one_line_error(triscan("cloud", str(SL / "skull_gray"), "--sequence", "kamino410",
                                  "--calibration", str(calibrated[0]), cwd=tmp_path),
                          "32 frames")
    assert_one_line_error(triscan("cloud", str(SL / "skull_gray"), "--sequence",
                                  "slstudio-gray", "--calibration", "missing.json",
                                  cwd=tmp_path), "missing.json")
