"""Geometry round trips against OpenCV and against exact constructions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanner.processing.geometry import (
    CameraModel,
    Plane,
    RigidTransform,
    intersect_rays_plane,
    rotation_z,
    undistort_normalized,
)
from scanner.processing.triangulate import camera_to_object, sample_bilinear, triangulate_laser

K = np.array([[1350.0, 0.0, 646.5], [0.0, 1350.0, 476.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.09, 0.14, 0.0006, -0.0004, -0.05])


@pytest.fixture
def camera() -> CameraModel:
    return CameraModel(K, DIST, (1280, 960))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_project_matches_opencv(camera: CameraModel) -> None:
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-100, 100, 500), rng.uniform(-80, 80, 500),
                           rng.uniform(200, 400, 500)])
    ours = camera.project(pts)
    theirs, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)


def test_pixel_to_ray_round_trip_whole_image(camera: CameraModel) -> None:
    # Every pixel, corners included, where fixed-point undistortion is weakest.
    u, v = np.meshgrid(np.linspace(0, 1279, 81), np.linspace(0, 959, 61))
    pix = np.column_stack([u.ravel(), v.ravel()])
    rays = camera.pixel_to_ray(pix)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back = camera.project(rays * 300.0)
    assert np.abs(back - pix).max() < 1e-6


def test_undistort_beats_opencv_default_in_corners(camera: CameraModel) -> None:
    corner = np.array([[0.0, 0.0], [1279.0, 959.0]])
    ours = camera.project(camera.pixel_to_ray(corner))
    ocv = cv2.undistortPoints(corner.reshape(-1, 1, 2), K, DIST).reshape(-1, 2)
    ocv_back = camera.project(np.column_stack([ocv, np.ones(2)]))
    assert np.abs(ours - corner).max() < 1e-6
    assert np.abs(ocv_back - corner).max() > np.abs(ours - corner).max()


def test_undistort_without_distortion_is_identity() -> None:
    xy = np.random.default_rng(0).normal(size=(10, 2)) * 0.3
    np.testing.assert_array_equal(undistort_normalized(xy, np.zeros(5)), xy)


def test_rigid_transform_round_trip_and_composition() -> None:
    rng = np.random.default_rng(2)
    a = RigidTransform(random_rotation(rng), rng.normal(size=3) * 50)
    b = RigidTransform(random_rotation(rng), rng.normal(size=3) * 50)
    p = rng.normal(size=(20, 3)) * 100
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-9)
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-9)
    np.testing.assert_allclose(RigidTransform.from_matrix(a.matrix).rotation, a.rotation)
    with pytest.raises(ValueError, match="orthonormal"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]))


def test_look_at_puts_target_on_axis_and_up_up() -> None:
    eye = np.array([0.0, -300.0, 110.0])
    target = np.array([0.0, 0.0, 48.0])
    pose = RigidTransform.look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    t = pose.apply(target)[0]
    assert abs(t[0]) < 1e-9 and abs(t[1]) < 1e-9 and t[2] > 0
    above = pose.apply(target + np.array([0, 0, 10]))[0]
    assert above[1] < 0  # world up is image up (camera -y)
    right = pose.apply(target + np.array([10, 0, 0]))[0]
    assert right[0] > 0  # seen from -y, world +x is image right


def test_ray_plane_intersection_exact() -> None:
    plane = Plane.from_point_normal(np.array([0.0, 0.0, 250.0]), np.array([0.2, -0.1, 1.0]))
    rng = np.random.default_rng(3)
    dirs = np.column_stack([rng.normal(size=(50, 2)) * 0.2, np.ones(50)])
    hits = intersect_rays_plane(np.zeros(3), dirs, plane)
    np.testing.assert_allclose(plane.signed_distance(hits), 0.0, atol=1e-9)
    # Parallel and behind rays are misses, not garbage.
    miss = intersect_rays_plane(np.zeros(3), np.array([[1.0, 2.0, 0.0], [0.0, 0.0, -1.0]]),
                                Plane(np.array([0.0, 0.0, 1.0]), 250.0))
    assert np.isnan(miss).all()


def test_plane_transform_keeps_points_on_plane() -> None:
    rng = np.random.default_rng(4)
    tr = RigidTransform(random_rotation(rng), rng.normal(size=3) * 30)
    plane = Plane(rng.normal(size=3), 12.0)
    # Points on the plane: project random points onto it.
    p = rng.normal(size=(30, 3)) * 50
    p -= plane.signed_distance(p)[:, None] * plane.normal
    moved = plane.transformed(tr)
    np.testing.assert_allclose(moved.signed_distance(tr.apply(p)), 0.0, atol=1e-9)


def test_rotation_z_is_counterclockwise_from_above() -> None:
    np.testing.assert_allclose(rotation_z(90.0) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_triangulation_recovers_points_in_object_frame(camera: CameraModel) -> None:
    # A laser plane, a table pose, points on the plane at some table angle: pixels
    # made by projection must triangulate back to the object-frame points exactly.
    rng = np.random.default_rng(5)
    table_to_cam = RigidTransform.look_at(np.array([0.0, -300.0, 110.0]),
                                          np.array([0.0, 0.0, 48.0]), np.array([0.0, 0.0, 1.0]))
    plane_table = Plane.from_point_normal(np.array([1.0, 0.5, 0.0]), np.array([0.86, -0.5, 0.01]))
    angle = 37.5
    # Points in the laser plane (turntable frame at angle), then their object-frame position.
    basis = np.linalg.svd(plane_table.normal[None])[2][1:]
    pts_table = (plane_table.normal * plane_table.distance
                 + rng.uniform(-40, 40, (100, 2)) @ basis + [0, 0, 0])
    pts_table[:, 2] = np.abs(pts_table[:, 2])
    pts_table -= plane_table.signed_distance(pts_table)[:, None] * plane_table.normal
    obj_truth = pts_table @ rotation_z(-angle).T
    pix = camera.project(table_to_cam.apply(pts_table))
    cam_pts = triangulate_laser(pix, camera, plane_table.transformed(table_to_cam))
    obj = camera_to_object(cam_pts, table_to_cam, angle)
    np.testing.assert_allclose(obj, obj_truth, atol=1e-6)


def test_shapes_are_checked(camera: CameraModel) -> None:
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        camera.pixel_to_ray(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="distortion"):
        CameraModel(K, np.zeros(4), (1280, 960))


def test_sample_bilinear() -> None:
    img = np.arange(20, dtype=np.uint8).reshape(4, 5)
    vals = sample_bilinear(img, np.array([[1.5, 2.0], [0.0, 0.0], [3.25, 1.5]]))
    np.testing.assert_allclose(vals, [11.5, 0.0, 10.75])
