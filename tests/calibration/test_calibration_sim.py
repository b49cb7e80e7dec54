"""The whole calibration routine on the rendered simulator, against its ground truth.

One full-size run (1280x960, noise on, 16 hand-held views, 25 table angles)
is shared by the tests; its result must match the true camera, laser planes
and turntable axis, and a scan made with it must be as good as one made with
the exact calibration.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.report import write_report
from calibration.routine import CalibrationSettings, capture, solve
from scanner.devices.controller import Controller
from scanner.io.calibration_file import Calibration
from scanner.models.cloud import PointCloud
from scanner.pipeline.laser_scan import ScanSettings, laser_step_cloud, run_scan
from sim.backend import create_rig
from sim.truth import evaluate, laser_agreement


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))


@pytest.fixture(scope="module")
def calibrated():
    rig = create_rig(seed=11)
    spec = BoardSpec.parse("chessboard:9x6:15mm")
    placer = rig.board_placer(spec)
    settings = CalibrationSettings(spec, placer.origin_height_mm)
    try:
        with Controller(rig.port) as controller:
            obs = capture(controller, rig.camera, placer, settings)
        lasers_after = list(rig.firmware.state_at().lasers)
        outcome = solve(obs, settings)
        yield rig.ground_truth, outcome, lasers_after
    finally:
        rig.close()


def test_camera_intrinsics_match_truth(calibrated) -> None:
    truth, outcome, _ = calibrated
    k, k0 = outcome.calibration.camera.matrix, truth.camera.matrix
    assert abs(k[0, 0] / k0[0, 0] - 1) < 0.002
    assert abs(k[1, 1] / k0[1, 1] - 1) < 0.002
    assert abs(k[0, 2] - k0[0, 2]) < 1.0
    assert abs(k[1, 2] - k0[1, 2]) < 1.0
    # Distortion: compare where it matters, the pixel displacement over the image.
    grid = np.stack(np.meshgrid(np.linspace(100, 1180, 12), np.linspace(80, 880, 9)),
                    -1).reshape(-1, 2)
    rays = truth.camera.pixel_to_ray(grid)
    reproj = outcome.calibration.camera.project(rays * 300.0)
    assert np.max(np.linalg.norm(reproj - grid, axis=1)) < 0.5
    assert outcome.intrinsics.rms_px < 0.1
    assert outcome.intrinsics.used.all()


def test_laser_planes_match_truth(calibrated) -> None:
    truth, outcome, _ = calibrated
    for las in outcome.calibration.lasers:
        true_plane = truth.laser(las.name).plane
        sign = np.sign(las.plane.normal @ true_plane.normal)
        assert _angle_deg(las.plane.normal, true_plane.normal) < 0.05, las.name
        assert abs(sign * las.plane.distance - true_plane.distance) < 0.05, las.name
        assert las.residual_mm < 0.05


def test_turntable_axis_matches_truth(calibrated) -> None:
    truth, outcome, _ = calibrated
    cal = outcome.calibration
    assert _angle_deg(cal.table_to_camera.rotation[:, 2], truth.table_to_camera.rotation[:, 2]) \
        < 0.05
    # The calibrated origin, in the true turntable frame: on the axis, at the table top.
    origin = truth.table_to_camera.inverse().apply(cal.table_to_camera.translation[None])[0]
    assert np.hypot(origin[0], origin[1]) < 0.1
    assert abs(origin[2]) < 0.1
    assert outcome.turntable.residual_px < 0.2


def test_lasers_are_off_after_calibration(calibrated) -> None:
    _, _, lasers_after = calibrated
    assert not any(lasers_after)


ARC_STEPS = 80


def test_scan_with_the_calibrated_file(calibrated, tmp_path) -> None:
    _, outcome, _ = calibrated
    path = tmp_path / "calibration.json"
    outcome.calibration.save(path)

    class Steps:  # keeps each step's stripe pixels, to triangulate with both files
        # A 144-degree arc of a 200-step scan (the others count as done, as on a resume):
        # full density, where the left/right agreement needs it, in 40 % of the time; the
        # whole turn is bench/bench_calibration.py's.
        done: set[int] = set(range(ARC_STEPS, 200))  # noqa: RUF012 - one scan
        keep_frames = False
        records: dict[int, dict] = {}  # noqa: RUF012

        def record(self, step, data, frames) -> None:
            self.records[step] = data

    rig = create_rig(object="vase", seed=12)
    settings = ScanSettings(steps=200)
    steps = Steps()
    try:
        with Controller(rig.port) as controller:
            run_scan(controller, rig.camera, rig.ground_truth, settings, sink=steps)
        results = {}
        # The same frames, triangulated with the true and the calibrated geometry.
        for name, cal in (("truth", rig.ground_truth), ("calibrated", Calibration.load(path))):
            cloud = PointCloud.concatenate([laser_step_cloud(rec, k, cal, settings)
                                            for k, rec in sorted(steps.records.items())])
            results[name] = (evaluate(rig.rig, rig.obj, cloud.points), laser_agreement(cloud))
    finally:
        rig.close()
    assert sorted(steps.records) == list(range(ARC_STEPS))
    truth_acc, (truth_agree, _) = results["truth"]
    acc, (agree_rms, overlap) = results["calibrated"]
    print(f"truth: {truth_acc.summary()}; left/right {truth_agree:.4f} mm\n"
          f"calibrated: {acc.summary()}; left/right {agree_rms:.4f} mm over "
          f"{100 * overlap:.0f} %")
    assert acc.rms_mm <= 1.5 * truth_acc.rms_mm
    assert acc.rms_mm <= 0.15 and acc.p95_mm <= 0.25
    assert acc.coverage >= 0.98 * truth_acc.coverage  # nothing lost to the calibrated planes
    assert agree_rms < 0.1 and overlap > 0.5


def test_calibration_file_keeps_board_and_quality(calibrated, tmp_path) -> None:
    _, outcome, _ = calibrated
    path = tmp_path / "c.json"
    outcome.calibration.save(path)
    doc = json.loads(path.read_text())
    assert doc["board"] == {"spec": "chessboard:9x6:15mm",
                            "origin_height_mm": pytest.approx(23.0, abs=0.01)}
    assert doc["quality"]["axis_residual_px"] == pytest.approx(outcome.turntable.residual_px)
    back = Calibration.load(path)
    assert back.board["spec"] == "chessboard:9x6:15mm"
    np.testing.assert_allclose(back.camera.matrix, outcome.calibration.camera.matrix)
    yaml = tmp_path / "camera.yaml"
    outcome.calibration.export_opencv(yaml)
    fs = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), back.camera.matrix)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(),
                               back.camera.distortion)
    assert int(fs.getNode("image_width").real()) == 1280
    fs.release()


def test_report_is_written(calibrated, tmp_path) -> None:
    _, outcome, _ = calibrated
    path = tmp_path / "report.png"
    write_report(outcome.report, path)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[1] > 1000
