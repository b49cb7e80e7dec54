"""Camera intrinsics from synthetic board views with a known camera.

Views are made with `CameraModel.project`, not ``cv2.projectPoints``, so the
recovered camera also checks that our projection convention is OpenCV's.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from calibration.intrinsics import (
    IntrinsicsResult,
    calibrate_camera,
    coverage_grid,
    coverage_hint,
    view_errors,
)
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, RigidTransform

SIZE = (1280, 960)
K_TRUE = np.array([[1350.0, 0.0, 646.5], [0.0, 1350.0, 476.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.09, 0.14, 0.0006, -0.0004, -0.05])
CAMERA = CameraModel(K_TRUE, DIST_TRUE, SIZE)
NOISE_PX = 0.05
# 9 x 6 inner corners, 15 mm squares, (c * 15, r * 15, 0).
BOARD = np.array([(c * 15.0, r * 15.0, 0.0) for r in range(6) for c in range(9)])
BOARD_CENTRE = BOARD.mean(axis=0)
# Tilt signs (about x, about y) cycled over the views so the tilts balance.
SIGNS = ((1, 1), (1, -1), (-1, -1), (-1, 1))


def rotation(ax_deg: float, ay_deg: float, az_deg: float) -> np.ndarray:
    """Rotation (3, 3): tilt about x, then about y, then roll about z (degrees)."""
    ax, ay, az = np.deg2rad([ax_deg, ay_deg, az_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def board_view(
    rng: np.random.Generator,
    target_px: tuple[float, float],
    depth_mm: float,
    rot: np.ndarray,
    noise_px: float = NOISE_PX,
) -> tuple[np.ndarray, np.ndarray, RigidTransform]:
    """One view: the board centre on the ray through ``target_px`` at ``depth_mm``.

    Returns the noisy corners inside the image (K, 2) px, their board points
    (K, 3) mm and the true board-to-camera pose.
    """
    ray = np.append(CAMERA.normalize(np.array([target_px]))[0], 1.0)
    pose = RigidTransform(rot, ray * depth_mm - rot @ BOARD_CENTRE)
    px = CAMERA.project(pose.apply(BOARD))
    px = px + rng.normal(0.0, noise_px, px.shape)
    w, h = SIZE
    keep = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
    return px[keep], BOARD[keep], pose


def make_views(seed: int, n: int = 20):
    """``n`` tilted views whose boards together reach every part of the image.

    The first 20 put the board centre on a 5 x 4 grid spanning the image, so
    boards near the image corners run partly out of view (those corners are
    where distortion is largest); depths 200-300 mm, two views at 400-450 mm;
    tilts 10-40 degrees about both axes, roll +-30.
    """
    rng = np.random.default_rng(seed)
    us = np.linspace(150, SIZE[0] - 1 - 150, 5)
    vs = np.linspace(120, SIZE[1] - 1 - 120, 4)
    targets = [(u, v) for v in vs for u in us][:n]
    images, objects, poses = [], [], []
    for i, target in enumerate(targets):
        # Near boards fill more of the image and pin the distortion down better.
        depth = rng.uniform(400, 450) if i in (7, 12) else rng.uniform(200, 300)
        tilt = rng.uniform(10, 40, 2) * np.array(SIGNS[(i + i // 5) % 4])
        rot = rotation(tilt[0], tilt[1], rng.uniform(-30, 30))
        img, obj, pose = board_view(rng, target, depth, rot)
        images.append(img)
        objects.append(obj)
        poses.append(pose)
    return images, objects, poses


SEED = 0


@pytest.fixture(scope="module")
def views():
    return make_views(SEED)


@pytest.fixture(scope="module")
def result(views) -> IntrinsicsResult:
    images, objects, _ = views
    return calibrate_camera(images, objects, SIZE)


def expected_rms_px(n_corners: int, n_views: int) -> float:
    """RMS of the 2-D residual for per-axis noise NOISE_PX, less the fitted parameters' share."""
    dof = 2 * n_corners - (9 + 6 * n_views)
    return NOISE_PX * np.sqrt(dof / n_corners)


def assert_accurate(
    res: IntrinsicsResult,
    images: list[np.ndarray],
    label: str,
    *,
    f_pct: float = 0.05,
    c_px: float = 0.5,
    lens_px: float = 0.25,
) -> None:
    """fx, fy within ``f_pct`` % of truth, cx, cy within ``c_px`` px, lens within ``lens_px``."""
    m = res.camera.matrix
    fx_err = 100 * (m[0, 0] / K_TRUE[0, 0] - 1)
    fy_err = 100 * (m[1, 1] / K_TRUE[1, 1] - 1)
    cx_err, cy_err = m[0, 2] - K_TRUE[0, 2], m[1, 2] - K_TRUE[1, 2]
    print(
        f"\n{label}: fx {m[0, 0]:.3f} ({fx_err:+.4f} %, std {res.std_fx_px:.3f} px), "
        f"fy {m[1, 1]:.3f} ({fy_err:+.4f} %, std {res.std_fy_px:.3f} px), "
        f"cx {m[0, 2]:.3f} ({cx_err:+.3f} px, std {res.std_cx_px:.3f}), "
        f"cy {m[1, 2]:.3f} ({cy_err:+.3f} px, std {res.std_cy_px:.3f}), "
        f"rms {res.rms_px:.4f} px, distortion {np.round(res.camera.distortion, 4)}"
    )
    assert abs(fx_err) < f_pct and abs(fy_err) < f_pct
    # The principal point trades off against the tangential terms p1, p2, so
    # its std is ~0.35 px with 20 full views: the 0.5 px bound holds for these
    # seeded data sets (and for about 70 % of seeds); the 4-sigma bounds, with
    # OpenCV's std, are the ones that hold for any seed.
    assert abs(cx_err) < c_px and abs(cy_err) < c_px
    assert abs(cx_err) < 4 * res.std_cx_px and abs(cy_err) < 4 * res.std_cy_px
    assert abs(m[0, 0] - K_TRUE[0, 0]) < 4 * res.std_fx_px
    assert abs(m[1, 1] - K_TRUE[1, 1]) < 4 * res.std_fy_px
    # The distortion: every pixel where corners were seen (out to the image
    # corners, for the full views) maps to within ``lens_px`` of where the true
    # camera puts it, once the shift and scale that the errors in c and f
    # (checked above) give are taken out.  (0.25 px holds over 30 seeds; with a
    # distortion convention differing from OpenCV's it would be pixels.)
    uv = np.concatenate([img for img, use in zip(images, res.used, strict=True) if use])
    rays = np.column_stack([CAMERA.normalize(uv), np.ones(len(uv))])
    moved = res.camera.project(rays) - uv
    left = []
    for axis in (0, 1):
        a = np.column_stack([uv[:, axis], np.ones(len(uv))])
        coef = np.linalg.lstsq(a, moved[:, axis], rcond=None)[0]
        left.append(moved[:, axis] - a @ coef)
    worst = float(np.abs(left).max())
    print(f"{label}: distortion off by at most {worst:.3f} px")
    assert worst < lens_px


def test_recovers_known_camera(views, result):
    images, _, true_poses = views
    assert_accurate(result, images, "clean views")
    assert result.used.all() and result.rejected == ()
    n = sum(len(i) for i in images)
    assert result.rms_px == pytest.approx(expected_rms_px(n, len(images)), rel=0.1)
    assert np.all(result.view_rms_px < 3 * NOISE_PX)
    # Boards near the image corners are only partly in view, as intended.
    assert min(len(i) for i in images) < len(BOARD)
    assert result.coverage.shape == (3, 4) and result.coverage.min() > 0
    assert result.coverage_hint == ""
    assert result.coverage.sum() == n
    for pose, true in zip(result.poses, true_poses, strict=True):
        assert pose is not None
        assert np.abs(pose.translation - true.translation).max() < 0.5  # mm
        angle = np.arccos(np.clip((np.trace(pose.rotation.T @ true.rotation) - 1) / 2, -1, 1))
        assert np.degrees(angle) < 0.1


def test_rms_is_our_projection(views, result):
    images, objects, _ = views
    errors = view_errors(result.camera, images, objects, result.poses)
    assert [e.shape for e in errors] == [(len(i),) for i in images]
    all_e = np.concatenate(errors)
    assert result.rms_px == pytest.approx(float(np.sqrt(np.mean(all_e**2))), rel=1e-9)
    per_view = [float(np.sqrt(np.mean(e**2))) for e in errors]
    np.testing.assert_allclose(result.view_rms_px, per_view, rtol=1e-9)


def test_view_errors_with_true_camera_and_missing_pose(views):
    images, objects, true_poses = views
    poses = [*true_poses[:3], None]
    errors = view_errors(CAMERA, images[:4], objects[:4], poses)
    assert len(errors) == 4
    # Distance error of 2-D Gaussian noise: RMS sqrt(2) * sigma.
    rms = np.sqrt(np.mean(np.concatenate(errors[:3]) ** 2))
    assert rms == pytest.approx(NOISE_PX * np.sqrt(2), rel=0.2)
    assert errors[3].shape == (len(images[3]),) and np.isnan(errors[3]).all()


def test_corrupted_views_are_rejected(views):
    images, objects, _ = views
    rng = np.random.default_rng(SEED + 1)
    bad = list(images)
    bad[3] = bad[3][rng.permutation(len(bad[3]))]  # corners in the wrong order
    bad[11] = bad[11] + rng.normal(0.0, 3.0, bad[11].shape)  # a blurred, badly detected frame
    res = calibrate_camera(bad, objects, SIZE)
    print("\nrejected:", res.rejected)
    assert not res.used[3] and not res.used[11]
    assert res.used.sum() == len(images) - 2
    assert res.poses[3] is None and res.poses[11] is None
    assert len(res.rejected) == 2
    assert res.rejected[0].startswith("view 3: reprojection")
    assert res.rejected[1].startswith("view 11: reprojection RMS")
    assert re.search(r"RMS \d\.\d\d px \(median 0\.\d\d px\)$", res.rejected[1])
    # Measured against the final camera, the noisy view is off by its noise.
    assert res.view_rms_px[11] == pytest.approx(3.0 * np.sqrt(2), rel=0.3)
    assert res.view_rms_px[3] > 10
    assert_accurate(res, bad, "two corrupted views")
    assert res.rms_px < 1.2 * NOISE_PX * np.sqrt(2)


def test_too_few_views_raises(views):
    images, objects, _ = views
    with pytest.raises(CalibrationError, match=r"at least 4 views .* got 3") as err:
        calibrate_camera(images[:3], objects[:3], SIZE)
    assert "\n" not in str(err.value)


def test_too_few_usable_views_says_why(views):
    images, objects, _ = views
    imgs = [*images[:3], images[5][:4]]
    objs = [*objects[:3], objects[5][:4]]
    with pytest.raises(CalibrationError, match=r"got 3; not used: view 3: only 4 corners"):
        calibrate_camera(imgs, objs, SIZE)


def test_too_few_after_rejection_says_why(views):
    images, objects, _ = views
    # Three good views and one whose corners are 5 px off: rejecting it leaves 3.
    wobble = 5.0 * np.sin(np.arange(len(images[6])))[:, None]
    imgs = [*images[:3], images[6] + wobble]
    with pytest.raises(CalibrationError, match=r"got 3; not used: view 3: reprojection RMS"):
        calibrate_camera(imgs, [*objects[:3], objects[6]], SIZE)


def test_frontal_parallel_views_raise():
    rng = np.random.default_rng(SEED + 2)
    images, objects = [], []
    for target in rng.uniform([250, 200], [1030, 760], (16, 2)):
        img, obj, _ = board_view(rng, tuple(target), rng.uniform(200, 450), np.eye(3))
        images.append(img)
        objects.append(obj)
    with pytest.raises(CalibrationError, match="tilt the board more"):
        calibrate_camera(images, objects, SIZE)


def test_coverage_hint_names_empty_right_half():
    rng = np.random.default_rng(SEED + 3)
    images, objects = [], []
    for i, target in enumerate([(u, v) for v in (150, 480, 810) for u in (120, 330, 540)] * 2):
        tilt = rng.uniform(15, 40, 2) * np.array(SIGNS[i % 4])
        img, obj, _ = board_view(rng, target, rng.uniform(200, 300), rotation(*tilt, 0.0))
        left = img[:, 0] < 600  # the board only ever seen in the left half
        images.append(img[left])
        objects.append(obj[left])
    res = calibrate_camera(images, objects, SIZE)
    assert res.coverage[:, :2].min() > 0 and res.coverage[:, 2:].max() == 0
    assert res.coverage_hint == (
        "no corners yet in: top-centre-right, top-right, middle-centre-right, middle-right, "
        "bottom-centre-right, bottom-right (hold the board there)"
    )


def test_partial_views():
    """Views that each show only part of the board, as a ChArUco board partly out of view."""
    images, objects, _ = make_views(SEED + 4)
    rng = np.random.default_rng(SEED + 5)
    part_img, part_obj = [], []
    for img, obj in zip(images, objects, strict=True):
        # A random 7 x 5 block of the 9 x 6 corners, then a few missed at random.
        c0, r0 = rng.integers(0, 3), rng.integers(0, 2)
        cols = obj[:, 0] / 15.0
        rows = obj[:, 1] / 15.0
        keep = (cols >= c0) & (cols < c0 + 7) & (rows >= r0) & (rows < r0 + 5)
        keep &= rng.random(len(obj)) > 0.1
        part_img.append(img[keep])
        part_obj.append(obj[keep])
    # One view with too few corners left: recorded as unusable, not fatal.
    part_img.append(images[0][:5])
    part_obj.append(objects[0][:5])
    res = calibrate_camera(part_img, part_obj, SIZE)
    print("\ncorners per view:", [len(i) for i in part_img])
    n = len(part_img) - 1
    assert res.used[:n].all() and not res.used[n]
    assert np.isnan(res.view_rms_px[n]) and res.poses[n] is None
    assert res.rejected == (f"view {n}: only 5 corners (need at least 6)",)
    # About 25 corners a view instead of 45 leaves f, c and the distortion about
    # 1.6 times less certain (std ~0.03 % and ~0.6 px), hence the wider bounds.
    assert_accurate(res, part_img, "partial views", f_pct=0.1, c_px=1.0, lens_px=0.4)


def test_fix_k3(views):
    images, objects, _ = views
    res = calibrate_camera(images, objects, SIZE, fix_k3=True)
    assert res.camera.distortion[4] == 0.0
    # The true lens has k3 = -0.05, so holding it at 0 costs a little accuracy in the corners.
    assert res.rms_px < 2 * NOISE_PX * np.sqrt(2)


def test_coverage_grid_counts_cells():
    pts = np.array([[0.0, 0.0], [1279.0, 959.0], [639.0, 479.0], [640.0, 480.0], [-3.0, 10.0]])
    cov = coverage_grid([pts, pts[:1].reshape(1, 1, 2)], SIZE)
    expected = np.zeros((3, 4), dtype=int)
    expected[0, 0] = 2  # (0, 0) twice
    expected[2, 3] = 1
    expected[1, 1] = 1  # (639, 479): the last pixel left of the centre line
    expected[1, 2] = 1
    np.testing.assert_array_equal(cov, expected)  # (-3, 10) is outside the image


def test_coverage_hint_names():
    assert coverage_hint(np.ones((3, 4), dtype=int)) == ""
    cov = np.ones((3, 4), dtype=int)
    cov[0, 0] = cov[2, 3] = 0
    assert coverage_hint(cov) == "no corners yet in: top-left, bottom-right (hold the board there)"
    cov3 = np.ones((2, 3), dtype=int)
    cov3[1, 1] = 0
    assert coverage_hint(cov3) == "no corners yet in: bottom-centre (hold the board there)"
    cov5 = np.ones((4, 5), dtype=int)
    cov5[3, 4] = 0
    assert coverage_hint(cov5) == "no corners yet in: row 4 column 5 (hold the board there)"


def test_bad_shapes_raise_value_error(views):
    images, objects, _ = views
    with pytest.raises(ValueError, match="image point sets"):
        calibrate_camera(images, objects[:-1], SIZE)
    with pytest.raises(ValueError, match="board plane"):
        calibrate_camera(images, [o + np.array([0.0, 0.0, 1.0]) for o in objects], SIZE)
