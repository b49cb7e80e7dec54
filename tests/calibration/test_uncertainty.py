"""Calibration uncertainty: the reported σ against the spread of repeated noisy fits.

Small synthetic problems (corners projected with a known camera, points on a
known plane), each refitted over a few dozen noise draws with everything else
fixed: the σ a fit reports must match the spread of its estimates about the
truth within a factor 1.5.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration.intrinsics import calibrate_camera
from calibration.laser_plane import fit_plane
from calibration.propagation import fit_std_quality, perturbed_camera
from calibration.report import plus_minus, uncertainty_lines
from calibration.turntable import fit_turntable
from calibration.uncertainty import (
    conditioning_warnings,
    fit_warnings,
    parameter_covariance,
    parameter_std,
)
from scanner.errors import BadCalibrationFile
from scanner.io.calibration_file import Calibration, LaserCalibration
from scanner.processing.geometry import CameraModel, Plane, RigidTransform, rotation_z

SIZE = (1280, 960)
CAMERA = CameraModel(np.array([[1350.0, 0.0, 646.5], [0.0, 1350.0, 476.0], [0.0, 0.0, 1.0]]),
                     np.array([-0.09, 0.14, 0.0006, -0.0004, -0.05]), SIZE)
BOARD = np.array([(c * 15.0, r * 15.0, 0.0) for r in range(6) for c in range(9)])
SIGNS = ((1, 1), (1, -1), (-1, -1), (-1, 1))
TRIALS = 25


def _agrees(reported: float, spread: float, factor: float = 1.5) -> bool:
    return spread / factor < reported < spread * factor


def _rotation(ax_deg: float, ay_deg: float, az_deg: float) -> np.ndarray:
    ax, ay, az = np.deg2rad([ax_deg, ay_deg, az_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _poses(seed: int, n: int, tilt_deg: tuple[float, float]) -> list[RigidTransform]:
    """``n`` board poses spread over the image, tilted ``tilt_deg`` about both axes."""
    rng = np.random.default_rng(seed)
    centre = BOARD.mean(axis=0)
    out = []
    for i in range(n):
        target = np.array([[640 + rng.uniform(-450, 450), 480 + rng.uniform(-330, 330)]])
        tilt = rng.uniform(*tilt_deg, 2) * np.array(SIGNS[i % 4])
        rot = _rotation(tilt[0], tilt[1], rng.uniform(-30, 30))
        ray = np.append(CAMERA.normalize(target)[0], 1.0)
        out.append(RigidTransform(rot, ray * rng.uniform(250, 350) - rot @ centre))
    return out


def _corners(poses: list[RigidTransform], rng: np.random.Generator, noise_px: float):
    images, objects = [], []
    for pose in poses:
        px = CAMERA.project(pose.apply(BOARD)) + rng.normal(0.0, noise_px, (len(BOARD), 2))
        keep = np.all((px >= 0) & (px <= np.array(SIZE) - 1), axis=1)
        images.append(px[keep])
        objects.append(BOARD[keep])
    return images, objects


def test_parameter_std_of_a_line_and_an_undetermined_parameter() -> None:
    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 1.0, 200)
    j = np.column_stack([x, np.ones_like(x)])
    y = 2.0 * x + 1.0 + rng.normal(0.0, 0.1, x.size)
    coef = np.linalg.lstsq(j, y, rcond=None)[0]
    r = j @ coef - y
    s2 = r @ r / (x.size - 2)
    np.testing.assert_allclose(parameter_std(j, r), np.sqrt(np.diag(s2 * np.linalg.inv(j.T @ j))))
    # A third column equal to the second: the offset is not determined, the slope still is.
    std = parameter_std(np.column_stack([j, np.ones_like(x)]), r)
    assert np.isfinite(std[0]) and np.isinf(std[1]) and np.isinf(std[2])
    assert np.all(np.isinf(parameter_covariance(j[:2], r[:2])))  # no degrees of freedom


def test_intrinsics_std_matches_monte_carlo_spread() -> None:
    poses = _poses(0, 12, (20.0, 40.0))
    fits = [calibrate_camera(*_corners(poses, np.random.default_rng(100 + k), 0.1), SIZE)
            for k in range(TRIALS)]
    truth = np.array([1350.0, 1350.0, 646.5, 476.0, *CAMERA.distortion])
    est = np.array([[*f.camera.matrix[[0, 1, 0, 1], [0, 1, 2, 2]], *f.camera.distortion]
                    for f in fits])
    spread = np.sqrt(np.mean((est - truth) ** 2, axis=0))
    for i, name in enumerate(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")):
        key = f"std_{name}_px" if i < 4 else f"std_{name}"
        reported = np.mean([f.std_quality()[key] for f in fits])
        print(f"{name}: σ {reported:.4g}, spread {spread[i]:.4g}")
        assert _agrees(reported, spread[i]), name
    # The covariance with the poses eliminated is OpenCV's, and the good set warns of nothing.
    f = fits[0]
    np.testing.assert_allclose(np.sqrt(np.diag(f.covariance))[2:], [
        f.std_cx_px, f.std_cy_px, *f.std_distortion], rtol=1e-3)
    assert 0 < f.distortion_std_px < 1.0
    assert all(not f.warnings for f in fits)


def test_weak_views_warn_in_words() -> None:
    # Four boards tilted only 4-8°: the focal length is uncertain by ~0.8 % (refused above 1 %).
    intr = calibrate_camera(*_corners(_poses(1, 4, (4.0, 8.0)), np.random.default_rng(1), 0.1),
                            SIZE)
    assert intr.std_fx_px / intr.camera.matrix[0, 0] > 0.003
    text = " | ".join(intr.warnings)
    print(text)
    assert "fx and fy are uncertain by" in text and "(σ " in text
    assert "do not pin the focal length down; add views tilted 30-45° toward the corners" in text


def test_conditioning_and_fit_warnings() -> None:
    k = CAMERA.matrix
    assert conditioning_warnings(k, SIZE, {"fx": 1.0, "fy": 1.0, "cx": 1.0, "cy": 1.0,
                                           "distortion_px": 0.2}) == []
    lines = conditioning_warnings(k, SIZE, {"fx": 10.8, "fy": 1.0, "cx": 5.0, "cy": np.inf,
                                            "distortion_px": 3.0}, what="projector")
    assert lines[0].startswith("fx is uncertain by 0.8 % (σ 11 px): the projector views")
    assert "cx is uncertain by 0.39 % of the image width (σ 5 px)" in lines[1]
    assert "tilted 30-45° left and right" in lines[1]
    assert lines[2].startswith("cy is not determined") and "up and down" in lines[2]
    assert "lens distortion is uncertain by 3 px at the image corners" in lines[3]
    assert fit_warnings((0.01, 0.02), {"left": (0.01, 0.01)}) == []
    lines = fit_warnings((0.2, 0.02), {"left": (0.01, 0.5)})
    assert lines[0].startswith("turntable: the axis is uncertain (direction σ 0.2°")
    assert lines[1].startswith("laser left: the plane is uncertain") and "0.5 mm" in lines[1]


def _turntable_views():
    table = RigidTransform.look_at(np.array([3.0, -300.0, 112.0]), np.array([0.0, 0.0, 50.0]),
                                   np.array([0.02, 0.0, 1.0]))
    board = RigidTransform(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
                           np.array([-60.0, -20.0, 98.0]))
    angles = np.arange(-60.0, 61.0, 10.0)
    clean = [CAMERA.project((table @ RigidTransform(rotation_z(a), np.zeros(3)) @ board)
                            .apply(BOARD)) for a in angles]
    return table, angles, clean


def _axis_errors(fit, table: RigidTransform) -> tuple[float, float]:
    cos = min(1.0, float(fit.axis_direction @ table.rotation[:, 2]))
    origin = table.inverse().apply(fit.axis_point[None])[0]
    return float(np.degrees(np.arccos(cos))), float(np.hypot(origin[0], origin[1]))


def test_turntable_std_matches_monte_carlo_spread() -> None:
    table, angles, clean = _turntable_views()
    deg, mm, std_deg, std_mm = [], [], [], []
    for k in range(TRIALS):
        rng = np.random.default_rng(k)
        images = [c + rng.normal(0.0, 0.3, c.shape) for c in clean]
        fit = fit_turntable(CAMERA, images, [BOARD] * len(angles), angles, 23.0)
        d, m = _axis_errors(fit, table)
        deg.append(d)
        mm.append(m)
        std_deg.append(fit.std_axis_direction_deg)
        std_mm.append(fit.std_axis_point_mm)
    rms_deg, rms_mm = np.sqrt(np.mean(np.square(deg))), np.sqrt(np.mean(np.square(mm)))
    print(f"axis: σ {np.mean(std_deg):.4f}° vs {rms_deg:.4f}°, "
          f"σ {np.mean(std_mm):.4f} mm vs {rms_mm:.4f} mm")
    assert _agrees(np.mean(std_deg), rms_deg)
    assert _agrees(np.mean(std_mm), rms_mm)


def test_camera_uncertainty_carried_into_the_axis_matches_monte_carlo() -> None:
    # Exact corners, a camera known only to σ 1 px in f and c and 0.002 in k1: the axis's
    # spread over cameras drawn from that covariance is the carried σ.
    table, angles, clean = _turntable_views()
    cov = np.diag([1.0, 1.0, 1.0, 1.0, 2e-3**2, 0.0, 0.0, 0.0, 0.0])

    def refit(camera: CameraModel):
        return fit_turntable(camera, clean, [BOARD] * len(angles), angles, 23.0), {}

    std = fit_std_quality(refit(CAMERA)[0], {}, camera=CAMERA, camera_covariance=cov,
                          refit=refit)
    rng = np.random.default_rng(3)
    errors = np.array([_axis_errors(refit(perturbed_camera(CAMERA, d))[0], table)
                       for d in rng.multivariate_normal(np.zeros(9), cov, TRIALS)])
    rms = np.sqrt(np.mean(errors ** 2, axis=0))
    print(f"carried: σ {std['std_axis_direction_deg']:.4f}° vs {rms[0]:.4f}°, "
          f"σ {std['std_axis_point_mm']:.4f} mm vs {rms[1]:.4f} mm")
    assert _agrees(std["std_axis_direction_deg"], rms[0])
    assert _agrees(std["std_axis_point_mm"], rms[1])


def test_plane_std_matches_monte_carlo_spread() -> None:
    rng = np.random.default_rng(1)
    normal = np.array([0.8, 0.1, -0.5]) / np.linalg.norm([0.8, 0.1, -0.5])
    e1 = np.cross(normal, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    deg, dist, std_deg, std_mm = [], [], [], []
    for _ in range(100):
        uv = rng.uniform(-30.0, 30.0, (400, 2)) * [1.0, 0.5]
        p = (150.0 * normal + uv[:, :1] * e1 + uv[:, 1:] * e2
             + rng.normal(0.0, 0.05, (400, 1)) * normal)
        fit = fit_plane(p, rng=rng)
        sign = np.sign(fit.plane.normal @ normal)
        deg.append(np.degrees(np.arccos(min(1.0, sign * fit.plane.normal @ normal))))
        dist.append(sign * fit.plane.distance - 150.0)
        std_deg.append(fit.std_normal_deg)
        std_mm.append(fit.std_distance_mm)
    assert _agrees(np.mean(std_deg), np.sqrt(np.mean(np.square(deg))))
    assert _agrees(np.mean(std_mm), np.sqrt(np.mean(np.square(dist))))


def _calibration(quality: dict) -> Calibration:
    table = RigidTransform.look_at(np.array([0.0, -300.0, 100.0]), np.zeros(3),
                                   np.array([0.0, 0.0, 1.0]))
    laser = LaserCalibration("left", 0, Plane(np.array([0.9, 0.0, -0.4359]) / 0.98463, 120.0))
    return Calibration(CAMERA, table, (laser,), quality=quality)


def test_calibration_file_round_trips_the_uncertainties(tmp_path) -> None:
    quality = {"reprojection_rms_px": 0.1, "std_fx_px": 0.26, "std_k3": 0.0105,
               "std_distortion_px": 0.13, "std_axis_direction_deg": 0.002,
               "std_axis_point_mm": 0.015, "std_laser_left_normal_deg": 0.02,
               "std_laser_left_distance_mm": 0.003, "std_cy_px": float("inf")}
    path = tmp_path / "c.json"
    _calibration(quality).save(path)
    back = Calibration.load(path)
    assert back.uncertainty == {**{k: v for k, v in quality.items() if k.startswith("std_")},
                                "std_cy_px": None}  # undetermined: null in the file
    doc = _calibration({"std_fx_px": -1.0}).to_dict()
    with pytest.raises(BadCalibrationFile, match=r"quality.std_fx_px: a standard deviation"):
        Calibration.from_dict(doc)


def test_uncertainty_text() -> None:
    assert plus_minus(0.8123, "px") == " ± 0.81 px"
    assert plus_minus(0.0021, "°") == " ± 0.0021°"
    assert plus_minus(None) == "" and plus_minus(float("nan")) == ""
    assert plus_minus(float("inf")) == " ± ? (not determined)"
    lines = uncertainty_lines(CAMERA, {"std_fx_px": 0.8, "std_k1": 0.001,
                                       "std_distortion_px": 0.12,
                                       "std_axis_direction_deg": 0.002,
                                       "std_laser_left_normal_deg": 0.02,
                                       "std_laser_left_distance_mm": 0.03}, ["left"])
    assert lines[0] == "camera: fx 1350.00 ± 0.8, fy 1350.00, cx 646.50, cy 476.00 px"
    assert lines[1].startswith("distortion: k1 -0.09 ± 0.001, k2 0.14, ")
    assert lines[1].endswith("; ± 0.12 px at the image corners")
    assert lines[2] == "turntable axis: direction ± 0.002°, centre"
    assert lines[3] == "laser left plane: normal ± 0.02°, distance ± 0.03 mm"
