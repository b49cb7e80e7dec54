"""Structured light on the simulator: calibration and scans against ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.procam_routine import capture_procam, solve_procam
from scanner.devices.controller import Controller
from scanner.devices.projector_pygame import measure_latency
from scanner.io.calibration_file import ProjectorCalibration
from scanner.pipeline.structured_scan import StructuredSettings, run_structured_scan
from scanner.processing.structured import GrayCodeSpec
from sim.backend import create_rig
from sim.truth import evaluate


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def test_projector_calibration_matches_truth(tmp_path) -> None:
    # A 640x480 camera: a third of the time, and still well inside every bound (seeds 5, 21
    # and 33: focal length within 3.4e-4, translation 3.1e-4, rotation 0.03 deg, 0.057 px).
    rig = create_rig(seed=21, projector=True, width=640, height=480)
    try:
        board = BoardSpec.parse("chessboard:9x6:15mm")
        placer = rig.board_placer(board, views=6, for_projector=True)
        spec = GrayCodeSpec(*rig.projector.size)
        views = capture_procam(rig.camera, rig.projector, placer, spec, board, 6,
                               store=tmp_path)
        assert rig.projector.pattern_at() is not None and not rig.projector.pattern_at().any()
        cal, result, _ = solve_procam(views, board, rig.projector.size, rig.camera.size)
        true_model, true_pose = rig.rig.projector_truth()
    finally:
        rig.close()
    assert all(v.projection is not None and v.projection.ok.all() for v in views)
    k, k0 = result.projector.matrix, true_model.matrix
    assert abs(k[0, 0] / k0[0, 0] - 1) < 0.005 and abs(k[1, 1] / k0[1, 1] - 1) < 0.005
    assert np.abs(k[:2, 2] - k0[:2, 2]).max() < 3.0
    t, t0 = result.camera_to_projector.translation, true_pose.translation
    assert np.linalg.norm(t - t0) / np.linalg.norm(t0) < 0.002
    assert _angle_deg(result.camera_to_projector.rotation @ true_pose.rotation.T) < 0.05
    assert cal.projector is not None and result.rms_projector_px < 0.2
    # The frames were kept in the layout 'triscan calibrate projector DIR...' reads.
    assert len(list((tmp_path / "capture_0").glob("graycode_*.png"))) == spec.n_images


@pytest.mark.parametrize("patterns", ["phase", "gray"])
def test_structured_scan_with_exact_calibration(patterns: str) -> None:
    rig = create_rig(object="vase", seed=22, projector=True)
    try:
        model, cam_to_proj = rig.rig.projector_truth()
        cal = dataclasses.replace(rig.ground_truth,
                                  projector=ProjectorCalibration(model, cam_to_proj, 0.0))
        with Controller(rig.port) as controller:
            res = run_structured_scan(controller, rig.camera, rig.projector, cal,
                                      StructuredSettings(steps=2, patterns=patterns, stride=2))
        assert res.complete
        assert not rig.projector.pattern_at().any()  # blanked at the end
        acc = evaluate(rig.rig, rig.obj, res.cloud.points)
    finally:
        rig.close()
    print(patterns, acc.summary())
    assert acc.points > 50000
    # Gray code alone quantises to whole projector pixels; phase shift is subpixel.
    assert acc.rms_mm < (0.05 if patterns == "phase" else 0.15)
    assert acc.max_mm < 2.0


def test_projector_latency_is_measured_not_guessed() -> None:
    rig = create_rig(width=320, height=240, seed=23, projector=True, projector_latency_s=0.15)
    try:
        rig.projector.latency_s = 0.0  # the host's guess is wrong; the light is 0.15 s late
        latency = measure_latency(rig.projector, rig.camera, trials=3)
        assert rig.projector.latency_s == 0.0  # restored: the caller decides what to keep
    finally:
        rig.close()
    assert 0.12 < latency < 0.25
