"""Turntable-axis and laser-plane fits on synthetic data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.laser_plane import board_points, fit_plane, uniform_background
from calibration.turntable import fit_turntable
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, Plane, RigidTransform, rotation_z

CAMERA = CameraModel(np.array([[1350.0, 0.0, 646.5], [0.0, 1350.0, 476.0], [0.0, 0.0, 1.0]]),
                     np.array([-0.09, 0.14, 0.0006, -0.0004, -0.05]), (1280, 960))
GRID = np.array([[c * 15.0, r * 15.0, 0.0] for r in range(6) for c in range(9)])


def _table_to_camera() -> RigidTransform:
    return RigidTransform.look_at(np.array([3.0, -300.0, 112.0]), np.array([0.0, 0.0, 50.0]),
                                  np.array([0.02, 0.0, 1.0]))


def _standing_board(height: float) -> RigidTransform:
    # Board x = table x, board y down = table -z, printed face 20 mm in front of the axis.
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return RigidTransform(rot, np.array([-60.0, -20.0, height + 75.0]))


def _views(angles, noise_px: float, rng: np.random.Generator, height: float = 23.0):
    tc = _table_to_camera()
    board = _standing_board(height)
    images = []
    for a in angles:
        pose = tc @ RigidTransform(rotation_z(a), np.zeros(3)) @ board
        px = CAMERA.project(pose.apply(GRID))
        images.append(px + rng.normal(0.0, noise_px, px.shape))
    return tc, images


def test_turntable_fit_recovers_axis_and_frame() -> None:
    rng = np.random.default_rng(4)
    angles = np.arange(-60.0, 61.0, 5.0)
    tc, images = _views(angles, 0.05, rng)
    fit = fit_turntable(CAMERA, images, [GRID] * len(angles), angles, origin_height_mm=23.0)
    true_axis = tc.rotation[:, 2]
    angle = np.degrees(np.arccos(min(1.0, fit.axis_direction @ true_axis)))
    assert angle < 0.02
    # The fitted origin is on the true axis, at the table top.
    origin_in_truth = tc.inverse().apply(fit.axis_point[None])[0]
    assert np.hypot(origin_in_truth[0], origin_in_truth[1]) < 0.05
    assert abs(origin_in_truth[2]) < 0.05
    # Gauge: the camera centre on the fitted frame's -y axis.
    eye = fit.table_to_camera.inverse().translation
    assert abs(eye[0]) < 0.05 and eye[1] < -250.0
    assert fit.residual_px == pytest.approx(0.05 * np.sqrt(2), rel=0.3)
    # The model predicts each view's board pose.
    for a, img in zip(angles, images, strict=True):
        pred = CAMERA.project(fit.board_to_camera(a).apply(GRID))
        assert np.sqrt(np.mean(np.sum((pred - img) ** 2, axis=1))) < 0.2


def test_turntable_fit_undoes_flipped_corner_order() -> None:
    rng = np.random.default_rng(5)
    angles = np.arange(-40.0, 41.0, 10.0)
    tc, images = _views(angles, 0.03, rng)
    # A symmetric board's detector may start the grid at the other end in some views.
    images = [img[::-1] if k % 3 == 1 else img for k, img in enumerate(images)]
    centre = (GRID[:, 0].mean(), GRID[:, 1].mean())
    fit = fit_turntable(CAMERA, images, [GRID] * len(angles), angles, 23.0,
                        flip_centre_mm=centre)
    assert fit.residual_px < 0.1
    assert np.degrees(np.arccos(min(1.0, fit.axis_direction @ tc.rotation[:, 2]))) < 0.05


def test_turntable_fit_refuses_too_little_rotation() -> None:
    rng = np.random.default_rng(6)
    angles = np.array([0.0, 5.0, 10.0])
    _, images = _views(angles, 0.05, rng)
    with pytest.raises(CalibrationError, match=r"only 10\.0° of table rotation"):
        fit_turntable(CAMERA, images, [GRID] * 3, angles, 23.0)
    with pytest.raises(CalibrationError, match="3 or more angles"):
        fit_turntable(CAMERA, images[:2], [GRID] * 2, angles[:2], 23.0)


def test_fit_plane_ignores_outliers() -> None:
    rng = np.random.default_rng(7)
    plane = Plane.from_point_normal(np.array([10.0, 5.0, 300.0]), np.array([0.8, 0.1, -0.3]))
    u = np.cross(plane.normal, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(plane.normal, u)
    s, t = rng.uniform(-50, 50, (2, 2000))
    pts = plane.normal * plane.distance + s[:, None] * u + t[:, None] * v
    pts += plane.normal * rng.normal(0.0, 0.01, 2000)[:, None]
    pts[:300] += rng.uniform(-20, 20, (300, 3))  # stray points: reflections, board edge
    fit = fit_plane(pts, rng=np.random.default_rng(1))
    assert fit.ok
    n = fit.plane.normal * np.sign(fit.plane.normal @ plane.normal)
    assert np.degrees(np.arccos(min(1.0, n @ plane.normal))) < 0.01
    assert abs(fit.plane.signed_distance(plane.normal * plane.distance)[()]) < 0.005
    assert fit.rms_mm == pytest.approx(0.01, rel=0.2)
    assert 0.12 < fit.outlier_fraction < 0.2
    assert not fit.inliers[:300].mean() > 0.05


def test_fit_plane_reports_points_on_a_line() -> None:
    rng = np.random.default_rng(8)
    t = rng.uniform(-40, 40, 500)
    line = np.stack([t, 0.5 * t, 200 + 0.2 * t], axis=1) + rng.normal(0, 0.01, (500, 3))
    fit = fit_plane(line, rng=rng)
    assert not fit.ok and "line" in fit.reason
    few = fit_plane(line[:10])
    assert not few.ok and "only 10 points" in few.reason


def test_board_points_lie_on_the_board_and_inside_it() -> None:
    pose = RigidTransform.look_at(np.array([20.0, -10.0, -280.0]), np.array([60.0, 40.0, 0.0]),
                                  np.array([0.0, -1.0, 0.0]))
    inside = np.array([[10.0, 10.0, 0.0], [100.0, 60.0, 0.0]])
    outside = np.array([[-30.0, 10.0, 0.0], [200.0, 40.0, 0.0]])
    px = CAMERA.project(pose.apply(np.concatenate([inside, outside])))
    pts, keep = board_points(px, CAMERA, pose, (0.0, 0.0, 135.0, 90.0))
    assert keep.tolist() == [True, True, False, False]
    np.testing.assert_allclose(pose.inverse().apply(pts), inside, atol=1e-6)


def test_uniform_background_rejects_stripes_on_edges() -> None:
    img = np.full((20, 100), 200.0)
    img[:, 50:] = 20.0  # a dark square right of column 50
    pix = np.array([[30.0, 5.0], [48.0, 5.0], [75.0, 5.0], [2.0, 5.0]])
    assert uniform_background(img, pix, half_width_px=6).tolist() == [True, False, True, False]
