"""Point clouds from captures of any pattern sequence: synthetic rigs with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.errors import CalibrationError, InputError
from scanner.io.calibration_file import Calibration, ProjectorCalibration
from scanner.pipeline.capture_cloud import capture_cloud
from scanner.processing.geometry import CameraModel, RigidTransform
from scanner.processing.structured.sequence import (
    FlatBlock,
    GrayBlock,
    PatternSequence,
    PhaseBlock,
    load_sequence,
)

CAM = (320, 240)
PROJ = (800, 600)


def _rig(units: str = "mm") -> Calibration:
    """A camera and a projector 150 mm to its right, toed in 20 degrees, both distorted."""
    cam = CameraModel(np.array([[420.0, 0, 161.0], [0, 421.0, 118.0], [0, 0, 1]]),
                      np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0]), CAM)
    pro = CameraModel(np.array([[1200.0, 0, 405.0], [0, 1200.0, 310.0], [0, 0, 1]]),
                      np.array([0.03, -0.01, 0.0, 0.0, 0.0]), PROJ)
    a = np.deg2rad(20.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    c2p = RigidTransform(rot, -rot @ np.array([150.0, 0.0, 0.0]))
    return Calibration(camera=cam, table_to_camera=RigidTransform(np.eye(3), np.zeros(3)),
                       lasers=(), projector=ProjectorCalibration(pro, c2p), units=units)


def _scene(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """A tilted plane and a sphere cap in front of it: each camera pixel's point, (H, W, 3)."""
    w, h = CAM
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = cal.camera.pixel_to_ray(np.stack([u.ravel(), v.ravel()], axis=1))
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    t_plane = (n @ np.array([0.0, 0.0, 400.0])) / (rays @ n)
    pts = rays * t_plane[:, None]
    # Sphere of radius 40 mm at (0, 0, 370): nearer than the plane where the ray hits it.
    c, r = np.array([0.0, 0.0, 370.0]), 40.0
    b = rays @ c
    disc = b ** 2 - (c @ c - r ** 2)
    hit = disc > 0
    t_sph = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
    near = t_sph < t_plane
    pts[near] = rays[near] * t_sph[near, None]
    return pts.reshape(h, w, 3), near.reshape(h, w)


def _capture(cal: Calibration, seq: PatternSequence, rng: np.random.Generator) -> list:
    """What the camera sees: each pattern, interpolated where the projector lights each pixel."""
    import cv2

    pts, _ = _scene(cal)
    proj = cal.projector
    q = proj.model.project(proj.camera_to_projector.apply(pts.reshape(-1, 3)))
    inside = (q[:, 0] > 0) & (q[:, 0] < PROJ[0] - 1) & (q[:, 1] > 0) & (q[:, 1] < PROJ[1] - 1)
    mx = q[:, 0].reshape(CAM[1], CAM[0]).astype(np.float32)
    my = q[:, 1].reshape(CAM[1], CAM[0]).astype(np.float32)
    frames = []
    for pattern in seq.patterns():
        grey = pattern if pattern.ndim == 2 else pattern.mean(axis=2)
        p = cv2.remap(grey.astype(np.float32), mx, my, cv2.INTER_LINEAR).ravel()
        img = np.where(inside, 15.0 + 0.8 * p, 15.0) + rng.normal(0.0, 1.0, len(p))
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(CAM[1], CAM[0]))
    return frames


def _errors(cal: Calibration, result) -> np.ndarray:
    """Distance in the projector between each point and its truth, projector pixels (along
    x: the only axis a column code measures)."""
    truth, _ = _scene(cal)
    u, v = result.pixels.T.astype(int)
    proj = cal.projector
    got = proj.model.project(proj.camera_to_projector.apply(result.cloud.points))
    want = proj.model.project(proj.camera_to_projector.apply(truth[v, u]))
    return np.abs(got[:, 0] - want[:, 0])


@pytest.mark.parametrize("name, tolerance_px", [("opencv-graycode", 0.6),
                                                ("slstudio-gray", 1.1),
                                                ("slstudio-calibration", 0.25)])
def test_cloud_of_each_sequence_kind_matches_the_scene(name: str, tolerance_px: float) -> None:
    cal = _rig()
    seq = load_sequence(name, PROJ)
    res = capture_cloud(_capture(cal, seq, np.random.default_rng(1)), seq, cal)
    err = _errors(cal, res)
    # The projector lights most of the view; shadows of the sphere and the edges go.
    assert res.lit > 0.5 * CAM[0] * CAM[1]
    assert len(err) > 0.6 * res.lit
    assert res.axes == ("x" if name == "slstudio-gray" else "xy")
    # Gray codes quantise to a cell (1 or 2 projector pixels); phase noise here: sigma
    # ~0.065 px (3 steps, 1 level of noise on 100 of modulation, 50-px periods).
    assert np.median(err) < tolerance_px / 2
    assert np.mean(err < tolerance_px) > 0.97
    assert res.cloud.colors.shape == (len(err), 3)


def test_phase_sequence_from_a_file_in_board_squares() -> None:
    cal = _rig(units="board squares")
    seq = PatternSequence("mine", PROJ, (
        PhaseBlock("x", steps=4, period_px=20.0), PhaseBlock("x", steps=4, period_px=PROJ[0]),
        GrayBlock("y", inverse=True), FlatBlock("white"), FlatBlock("black")))
    res = capture_cloud(_capture(cal, seq, np.random.default_rng(2)), seq, cal)
    assert res.units == "board squares"
    err = _errors(cal, res)
    assert len(err) > 0.6 * res.lit
    assert np.median(err) < 0.05


def test_cloud_refuses_mismatched_inputs() -> None:
    cal = _rig()
    seq = load_sequence("opencv-graycode", PROJ)
    frames = _capture(cal, seq, np.random.default_rng(3))
    with pytest.raises(InputError, match="frames for sequence"):
        capture_cloud(frames[:-1], seq, cal)
    with pytest.raises(CalibrationError, match="projector is 800x600"):
        capture_cloud(frames[: load_sequence("opencv-graycode", (1024, 600)).n_frames],
                      load_sequence("opencv-graycode", (1024, 600)), cal)
    with pytest.raises(CalibrationError, match="has no projector"):
        import dataclasses

        capture_cloud(frames, seq, dataclasses.replace(cal, projector=None))
