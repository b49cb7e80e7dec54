"""Projector-camera triangulation on exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.io.calibration_file import ProjectorCalibration
from scanner.processing.geometry import CameraModel, RigidTransform
from scanner.processing.procam import points_from_maps, triangulate_columns, triangulate_rays

CAMERA = CameraModel(np.array([[1400.0, 0, 640], [0, 1400.0, 512], [0, 0, 1]]),
                     np.array([-0.08, 0.12, 0.0005, -0.0003, -0.03]), (1280, 1024))
PROJ = ProjectorCalibration(
    CameraModel(np.array([[1500.0, 0, 512], [0, 1500.0, 690], [0, 0, 1]]),
                np.array([0.03, -0.05, 0.0002, 0.0001, 0.0]), (1024, 768)),
    # Projector 150 mm right of the camera, turned 12 degrees toward it.
    RigidTransform.look_at(np.array([150.0, 0.0, 0.0]), np.array([0.0, 0.0, 500.0]),
                           np.array([0.0, -1.0, 0.0])))


def _scene(n: int, rng: np.random.Generator) -> np.ndarray:
    """Points on a bumpy surface about 500 mm away, camera frame."""
    xy = rng.uniform(-80, 80, (n, 2))
    z = 500 + 20 * np.sin(xy[:, 0] / 25) * np.cos(xy[:, 1] / 30)
    return np.column_stack([xy, z])


def _observe(points: np.ndarray):
    cam = CAMERA.project(points)
    proj = PROJ.model.project(PROJ.camera_to_projector.apply(points))
    return cam, proj


def test_columns_only_recover_points_exactly() -> None:
    pts = _scene(2000, np.random.default_rng(1))
    cam, proj = _observe(pts)
    got = triangulate_columns(cam, proj[:, 0], CAMERA, PROJ)
    assert np.nanmax(np.linalg.norm(got - pts, axis=1)) < 1e-6


def test_rays_recover_points_and_gate_bad_decodes() -> None:
    rng = np.random.default_rng(2)
    pts = _scene(3000, rng)
    cam, proj = _observe(pts)
    exact = triangulate_rays(cam, proj, CAMERA, PROJ)
    assert exact.valid.all()
    assert np.max(np.linalg.norm(exact.points - pts, axis=1)) < 1e-6
    # Noise of 0.1 px in both devices: depth error about z^2 / (f b) * 0.14 px = 0.16 mm.
    noisy = triangulate_rays(cam + rng.normal(0, 0.1, cam.shape),
                             proj + rng.normal(0, 0.1, proj.shape), CAMERA, PROJ)
    err = np.linalg.norm(noisy.points - pts, axis=1)
    assert noisy.valid.mean() > 0.99
    assert np.sqrt(np.nanmean(err ** 2)) < 0.25
    # Optimal beats the plain midpoint.
    mid = triangulate_rays(cam + rng.normal(0, 0.1, cam.shape),
                           proj + rng.normal(0, 0.1, proj.shape), CAMERA, PROJ, iterations=0)
    err_mid = np.linalg.norm(mid.points - pts, axis=1)
    assert np.sqrt(np.nanmean(err ** 2)) <= np.sqrt(np.nanmean(err_mid ** 2)) * 1.05
    # A wrongly decoded row (a Gray-code bit flip: 64 px off) is dropped by the gate.
    bad = proj.copy()
    bad[:100, 1] += 64
    gated = triangulate_rays(cam, bad, CAMERA, PROJ)
    assert not gated.valid[:100].any() and gated.valid[100:].all()
    assert np.isnan(gated.points[:100]).all()


def test_points_from_maps_uses_only_masked_pixels() -> None:
    h, w = 40, 50
    v, u = np.mgrid[400:400 + h, 600:600 + w]
    pix = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    rays = CAMERA.pixel_to_ray(pix)
    pts = rays * (480.0 / rays[:, 2:3])  # a plane z = 480 mm
    proj = PROJ.model.project(PROJ.camera_to_projector.apply(pts))
    px = np.full((1024, 1280), np.nan, np.float32)
    py = np.full((1024, 1280), np.nan, np.float32)
    px[v, u] = proj[:, 0].reshape(h, w)
    py[v, u] = proj[:, 1].reshape(h, w)
    mask = np.isfinite(px)
    mask[400:410, 600:650] = False
    got_pix, got = points_from_maps(px, py, mask, CAMERA, PROJ)
    assert len(got) == mask.sum() and not ((got_pix[:, 1] < 410) & (got_pix[:, 0] < 650)).any()
    assert got[:, 2] == pytest.approx(480.0, abs=0.01)  # float32 maps: ~1e-4 px
    _, cols = points_from_maps(px, None, mask, CAMERA, PROJ)
    assert len(cols) == mask.sum() and cols[:, 2] == pytest.approx(480.0, abs=0.01)


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        triangulate_rays(np.zeros((3, 3)), np.zeros((3, 2)), CAMERA, PROJ)
    with pytest.raises(ValueError, match="projector columns"):
        triangulate_columns(np.zeros((3, 2)), np.zeros(2), CAMERA, PROJ)
