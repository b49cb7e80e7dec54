"""Projector calibration: corner projector points from decoded maps, and the joint fit.

Synthetic rigs have a known camera, projector and board poses: decoded maps are
rendered by intersecting camera rays with the board plane and projecting the
points into the projector, so every corner's true projector point is known.
The real captures (a Gray-code sequence of a flat board, no ground truth) are
decoded here by a small decoder of the test's own, so that these tests do not
depend on the project's decoder.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.projector import calibrate_projector
from calibration.projector_corners import CornerProjection, corner_projector_points
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, Plane, RigidTransform, intersect_rays_plane

CAMERA = CameraModel(
    np.array([[1400.0, 0.0, 636.5], [0.0, 1400.0, 515.2], [0.0, 0.0, 1.0]]),
    np.array([-0.06, 0.09, 0.0004, -0.0003, 0.0]),
    (1280, 1024),
)
PROJ_SIZE = (1024, 768)
PROJ_K = np.array([[1600.0, 0.0, 512.0], [0.0, 1602.0, 700.0], [0.0, 0.0, 1.0]])
PROJECTOR = CameraModel(PROJ_K, np.array([0.03, -0.05, 0.0003, -0.0002, 0.0]), PROJ_SIZE)
SQUARE_MM = 20.0
COLS, ROWS = 9, 7
BOARD = np.array([(c * SQUARE_MM, r * SQUARE_MM, 0.0) for r in range(ROWS) for c in range(COLS)])
BOARD_CENTRE = BOARD.mean(axis=0)
SCENE_CENTRE = np.array([0.0, 0.0, 550.0])

REAL_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata" / "procam-graycode"


def rotation(ax_deg: float, ay_deg: float, az_deg: float) -> np.ndarray:
    """Rotation (3, 3): about x, then y, then z (degrees)."""
    ax, ay, az = np.deg2rad([ax_deg, ay_deg, az_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def camera_to_projector(k: np.ndarray = PROJ_K) -> RigidTransform:
    """A projector 181 mm right of the camera, aimed so the scene centre is mid-image.

    With the principal point at row 700 (lens shift) the optical axis must pass
    below the scene centre: the look-at rotation is tilted about x so that the
    centre projects to pixel row 384.
    """
    eye = np.array([180.0, -20.0, 10.0])
    look = RigidTransform.look_at(eye, SCENE_CENTRE, np.array([0.0, -1.0, 0.0]))
    tilt = np.arctan((k[1, 2] - PROJ_SIZE[1] / 2) / k[1, 1])
    r = rotation(np.rad2deg(tilt), 0.0, 0.0) @ look.rotation
    return RigidTransform(r, -r @ eye)


C2P = camera_to_projector()

# Board poses: (projector pixel the board centre is seen at, its depth in the
# projector frame in mm, tilt about x, tilt about y, roll in degrees).  Spread over the
# projector image and tilted both ways, so that the principal point (and with it
# the rotation between the devices) is well determined.
POSES = (
    ((330, 250), 470, 30, 25, 5),
    ((700, 250), 500, -32, 25, -10),
    ((330, 520), 540, -30, -30, 15),
    ((700, 520), 520, 32, -28, -5),
    ((512, 384), 640, 12, 35, 90),
    ((400, 384), 680, -15, -35, 80),
    ((620, 300), 600, 35, 8, -85),
    ((512, 480), 560, -35, -10, 175),
)


def board_pose(
    target_px: tuple[float, float], depth_mm: float, ax: float, ay: float, az: float
) -> RigidTransform:
    """Board-to-camera pose with the board centre on the projector ray through ``target_px``."""
    ray = np.append(PROJECTOR.normalize(np.array([target_px]))[0], 1.0)
    centre = C2P.inverse().apply(ray * depth_mm)[0]
    r = rotation(ax, ay, az)
    return RigidTransform(r, centre - r @ BOARD_CENTRE)


def inside(px: np.ndarray, size: tuple[int, int], margin: float = 5.0) -> bool:
    w, h = size
    return bool(
        np.all(np.isfinite(px))
        and np.all((px[:, 0] > margin) & (px[:, 0] < w - 1 - margin))
        and np.all((px[:, 1] > margin) & (px[:, 1] < h - 1 - margin))
    )


@pytest.fixture(scope="module")
def rig() -> list[tuple[RigidTransform, np.ndarray, np.ndarray]]:
    """Per pose: board-to-camera pose, exact camera corners (K, 2), projector corners (K, 2)."""
    out = []
    for p in POSES:
        pose = board_pose(*p)
        pts = pose.apply(BOARD)
        assert 400 < pose.apply(BOARD_CENTRE)[0, 2] < 700
        cam = CAMERA.project(pts)
        proj = PROJECTOR.project(C2P.apply(pts))
        assert inside(cam, CAMERA.size) and inside(proj, PROJ_SIZE), f"pose {p} not in view"
        out.append((pose, cam, proj))
    return out


def render_maps(
    pose: RigidTransform, cam: np.ndarray, rng: np.random.Generator, *, quantise: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Decoded maps (H, W) of one board pose as a Gray-code decoder would give them.

    Exact projector coordinates of the board point each camera pixel sees,
    rounded to integers if ``quantise``; black squares and everything off the
    sheet (1 square of white margin) invalid; half the pixels within 0.4 mm of
    a square edge wrong by up to ±40 px, and 2 % of the rest replaced with
    random projector pixels.
    """
    w, h = CAMERA.size
    proj_x = np.full((h, w), np.nan, np.float32)
    proj_y = np.full((h, w), np.nan, np.float32)
    pad = 80
    u0, v0 = np.maximum(np.floor(cam.min(axis=0)) - pad, 0).astype(int)
    u1, v1 = np.minimum(np.ceil(cam.max(axis=0)) + pad, [w - 1, h - 1]).astype(int)
    vv, uu = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
    pix = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
    plane = Plane(pose.rotation[:, 2], float(pose.rotation[:, 2] @ pose.translation))
    pts = intersect_rays_plane(np.zeros(3), CAMERA.pixel_to_ray(pix), plane)
    board_xy = pose.inverse().apply(pts)[:, :2]
    q = PROJECTOR.project(C2P.apply(pts))
    if quantise:
        q = np.floor(q + 0.5)
    s = SQUARE_MM
    i = np.floor(board_xy[:, 1] / s).astype(int) + 1  # square row 0 .. ROWS
    j = np.floor(board_xy[:, 0] / s).astype(int) + 1
    x, y = board_xy[:, 0], board_xy[:, 1]
    on_sheet = (x > -2 * s) & (x < (COLS + 1) * s) & (y > -2 * s) & (y < (ROWS + 1) * s)
    in_squares = (i >= 0) & (i <= ROWS) & (j >= 0) & (j <= COLS)
    black = in_squares & ((i + j) % 2 == 0)
    valid = on_sheet & ~black
    edge_mm = np.minimum(np.abs(x / s - np.round(x / s)), np.abs(y / s - np.round(y / s))) * s
    at_edge = valid & in_squares & (edge_mm < 0.4) & (rng.random(len(x)) < 0.5)
    q[at_edge] += rng.integers(-40, 41, size=(int(at_edge.sum()), 2))
    stray = valid & ~at_edge & (rng.random(len(x)) < 0.02)
    q[stray] = rng.uniform([0, 0], PROJ_SIZE, size=(int(stray.sum()), 2))
    q[~valid] = np.nan
    proj_x[vv, uu] = q[:, 0].reshape(vv.shape)
    proj_y[vv, uu] = q[:, 1].reshape(vv.shape)
    return proj_x, proj_y


# --------------------------------------------------------------------------- corners


def exact_projector_points(pose: RigidTransform, corners: np.ndarray) -> np.ndarray:
    """True projector pixels (K, 2) of the board points seen at camera pixels ``corners``."""
    plane = Plane(pose.rotation[:, 2], float(pose.rotation[:, 2] @ pose.translation))
    pts = intersect_rays_plane(np.zeros(3), CAMERA.pixel_to_ray(corners), plane)
    return PROJECTOR.project(C2P.apply(pts))


@pytest.mark.parametrize("view", [0, 3, 4, 5])
def test_corner_points_from_quantised_maps_with_outliers(rig, view: int) -> None:
    pose, cam, proj = rig[view]
    rng = np.random.default_rng(10 + view)
    proj_x, proj_y = render_maps(pose, cam, rng)
    found = corner_projector_points(proj_x, proj_y, cam)
    assert isinstance(found, CornerProjection)
    assert found.ok.all(), found.reasons
    assert found.reasons == ()
    err = np.linalg.norm(found.points - proj, axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    print(
        f"view {view}: corner projector points RMS {rms:.4f} px, max {err.max():.4f} px; "
        f"fit residual median {np.median(found.residual_px):.3f} px"
    )
    assert err.max() < 0.1
    assert rms < 0.04
    # Inliers are the quantised samples: residual close to the 0.41 px of rounding.
    assert np.all((found.residual_px > 0.3) & (found.residual_px < 0.5))
    assert np.all(found.n_samples >= 40)

    # Corners as a detector gives them (~0.02 px off): the point is the map's value
    # at the corner given, so it is compared with the truth there.
    noisy = cam + rng.normal(0, 0.02, cam.shape)
    found = corner_projector_points(proj_x, proj_y, noisy)
    err = np.linalg.norm(found.points - exact_projector_points(pose, noisy), axis=1)
    print(f"view {view}, corners 0.02 px off: max {err.max():.4f} px")
    assert found.ok.all() and err.max() < 0.1


def test_corner_points_from_continuous_maps_are_exact(rig) -> None:
    pose, cam, proj = rig[1]
    rng = np.random.default_rng(5)
    proj_x, proj_y = render_maps(pose, cam, rng, quantise=False)
    found = corner_projector_points(proj_x, proj_y, cam)
    err = np.linalg.norm(found.points - proj, axis=1)
    print(f"continuous maps: RMS {np.sqrt(np.mean(err**2)):.5f} px, max {err.max():.5f} px")
    assert found.ok.all()
    assert err.max() < 0.01  # only the quadratic's model error is left


def test_corner_points_fail_with_reasons(rig) -> None:
    pose, cam, proj = rig[0]
    proj_x, proj_y = render_maps(pose, cam, np.random.default_rng(3))
    # Corner 10: nothing decoded around it.  Corner 40: only its left side decoded,
    # so its value would be an extrapolation.
    for arr in (proj_x, proj_y):
        u, v = np.round(cam[10]).astype(int)
        arr[v - 60 : v + 61, u - 60 : u + 61] = np.nan
        u, v = np.round(cam[40]).astype(int)
        arr[v - 60 : v + 61, u - 2 : u + 61] = np.nan
    found = corner_projector_points(proj_x, proj_y, cam)
    reasons = {int(re.match(r"corner (\d+): ", r)[1]): r for r in found.reasons}
    assert len(reasons) == len(found.reasons) == int((~found.ok).sum())
    assert not found.ok[10] and not found.ok[40]
    assert np.isnan(found.points[~found.ok]).all()
    assert re.fullmatch(r"corner 10: only 0 decoded pixels within [\d.]+ px \(need 40\)",
                        reasons[10]), reasons[10]
    assert reasons[40].startswith("corner 40: decoded pixels on one side only"), reasons[40]
    # Corners whose windows the damage does not reach are found as before.
    spacing = np.median(np.linalg.norm(np.diff(cam.reshape(ROWS, COLS, 2), axis=1), axis=2))
    far = np.all(np.linalg.norm(cam[:, None] - cam[None, [10, 40]], axis=2) > 2.5 * spacing,
                 axis=1)
    assert far.sum() >= 20 and found.ok[far].all()
    assert np.linalg.norm(found.points[far] - proj[far], axis=1).max() < 0.1


def test_corner_points_check_shapes() -> None:
    maps = np.zeros((10, 12))
    with pytest.raises(ValueError, match="one shape"):
        corner_projector_points(maps, np.zeros((10, 11)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        corner_projector_points(maps, maps, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="window_px"):
        corner_projector_points(maps, maps, np.zeros((1, 2)))


# --------------------------------------------------------------------------- calibration


def noisy_views(
    rig, rng: np.random.Generator, cam_noise: float = 0.02, proj_noise: float = 0.07
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    objs, cams, projs = [], [], []
    for _, cam, proj in rig:
        objs.append(BOARD.copy())
        cams.append(cam + rng.normal(0, cam_noise, cam.shape))
        projs.append(proj + rng.normal(0, proj_noise, proj.shape))
    return objs, cams, projs


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_against_truth(result, noise_px: float, max_rotation_deg: float = 0.05) -> None:
    k = result.projector.matrix
    rel_f = np.abs(k[[0, 1], [0, 1]] / PROJ_K[[0, 1], [0, 1]] - 1)
    dc = k[:2, 2] - PROJ_K[:2, 2]
    t_err = np.linalg.norm(result.camera_to_projector.translation - C2P.translation)
    t_rel = t_err / np.linalg.norm(C2P.translation)
    r_err = rotation_error_deg(result.camera_to_projector.rotation, C2P.rotation)
    print(
        f"fx, fy off by {100 * rel_f[0]:.3f} %, {100 * rel_f[1]:.3f} %; principal point off by "
        f"({dc[0]:.2f}, {dc[1]:.2f}) px; translation off by {t_err:.3f} mm "
        f"({100 * t_rel:.3f} %), rotation by {r_err:.4f}°; RMS camera "
        f"{result.rms_camera_px:.3f} px, projector {result.rms_projector_px:.3f} px "
        f"(stage one {result.intrinsics_rms_px:.3f} px)"
    )
    assert np.all(rel_f < 0.003)
    assert np.all(np.abs(dc) < 3.0)
    assert t_rel < 0.002
    assert r_err < max_rotation_deg
    # 2-D RMS of Gaussian noise is sqrt(2) sigma; the fit absorbs a little of it.
    assert 0.9 * np.sqrt(2) * noise_px < result.rms_projector_px < 1.15 * np.sqrt(2) * noise_px
    assert result.projector.size == PROJ_SIZE
    assert result.projector.distortion[4] == 0.0  # k3 held
    assert abs(result.intrinsics_rms_px - result.rms_projector_px) < 0.02


def test_calibrate_projector_recovers_the_rig(rig) -> None:
    rng = np.random.default_rng(42)
    objs, cams, projs = noisy_views(rig, rng)
    # Two views labelled from the other end, as a 180°-symmetric board may come out:
    # each view is consistent in itself, so the fit must not care.
    for v in (2, 5):
        objs[v] = objs[v][::-1].copy()
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    check_against_truth(result, 0.07)
    assert result.views_used.all() and result.rejected == ()
    assert 0.9 * np.sqrt(2) * 0.02 < result.rms_camera_px < 1.2 * np.sqrt(2) * 0.07
    assert result.view_rms_projector_px.shape == (len(POSES),)
    assert np.all(result.corners_used == len(BOARD))
    assert abs(result.baseline_mm - np.linalg.norm(C2P.translation)) < 0.5
    # The fitted board poses are the true ones (up to the relabelled views' 180° turn).
    pose0 = result.board_poses[0]
    assert np.linalg.norm(pose0.translation - rig[0][0].translation) < 1.0
    assert rotation_error_deg(pose0.rotation, rig[0][0].rotation) < 0.1


def test_calibrate_projector_drops_bad_views_and_missing_corners(rig) -> None:
    rng = np.random.default_rng(7)
    objs, cams, projs = noisy_views(rig, rng)
    projs[1] = projs[1] + rng.normal(0, 3.0, projs[1].shape)  # a bad decode throughout
    projs[3][::3] = np.nan  # a third of the corners not found
    projs[6][5:] = np.nan  # too few corners left to use
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    assert result.views_used.tolist() == [True, False, True, True, True, True, False, True]
    assert result.corners_used[3] == len(BOARD) - 21 and result.corners_used[6] == 5
    assert result.rejected[0].startswith("view 1: reprojection RMS"), result.rejected
    assert result.rejected[1] == "view 6: 5 corners with projector points (need 8)"
    assert np.isnan(result.view_rms_projector_px[[1, 6]]).all()
    assert result.board_poses[1] is None
    # Exactly the fit of the good views alone: the bad ones left no trace.
    good = [0, 2, 3, 4, 5, 7]
    alone = calibrate_projector(
        CAMERA, [objs[i] for i in good], [cams[i] for i in good], [projs[i] for i in good],
        PROJ_SIZE,
    )
    assert alone.views_used.all()
    np.testing.assert_allclose(result.projector.matrix, alone.projector.matrix, rtol=1e-9)
    np.testing.assert_allclose(
        result.camera_to_projector.matrix, alone.camera_to_projector.matrix, atol=1e-7
    )
    # Six views pin the rotation down a little less well than eight.
    check_against_truth(result, 0.07, max_rotation_deg=0.08)


def test_calibrate_projector_rejects_views_the_camera_cannot_explain(rig) -> None:
    # Camera corners matched to the wrong board points (a mislabelled detection):
    # no board pose fits them, so the view is left out before any projector fit.
    rng = np.random.default_rng(9)
    objs, cams, projs = noisy_views(rig[:6], rng)
    cams[2] = cams[2][rng.permutation(len(BOARD))]
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    assert result.views_used.tolist() == [True, True, False, True, True, True]
    assert len(result.rejected) == 1
    assert re.fullmatch(
        r"view 2: board pose in the camera (fits with RMS [\d.]+ px|not found) "
        r"\(max 1\.00 px\)",
        result.rejected[0],
    ), result.rejected[0]
    assert result.rms_projector_px < 1.15 * np.sqrt(2) * 0.07


def test_calibrate_projector_with_k3_free(rig) -> None:
    objs, cams, projs = noisy_views(rig, np.random.default_rng(3))
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE, fix_k3=False)
    assert result.projector.distortion[4] != 0.0
    k = result.projector.matrix
    assert np.all(np.abs(k[[0, 1], [0, 1]] / PROJ_K[[0, 1], [0, 1]] - 1) < 0.003)
    assert np.all(np.abs(k[:2, 2] - PROJ_K[:2, 2]) < 3.0)
    assert rotation_error_deg(result.camera_to_projector.rotation, C2P.rotation) < 0.05
    assert result.rms_projector_px < 1.15 * np.sqrt(2) * 0.07


def test_calibrate_projector_principal_point_below_the_image(rig) -> None:
    # Full lens shift: the optical axis meets the image plane below the image.
    # OpenCV refuses such a principal point as a guess, so its projector-alone fit
    # cannot run; the DLT start and the joint fit do not need it.
    k_true = PROJ_K.copy()
    k_true[1, 2] = 820.0
    projector = CameraModel(k_true, PROJECTOR.distortion, PROJ_SIZE)
    c2p = camera_to_projector(k_true)
    rng = np.random.default_rng(4)
    objs, cams, projs = [], [], []
    for pose, cam, _ in rig:
        proj = projector.project(c2p.apply(pose.apply(BOARD)))
        if inside(proj, PROJ_SIZE):
            objs.append(BOARD)
            cams.append(cam + rng.normal(0, 0.02, cam.shape))
            projs.append(proj + rng.normal(0, 0.07, proj.shape))
    assert len(objs) >= 6
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    assert np.isnan(result.intrinsics_rms_px)
    k = result.projector.matrix
    print(f"principal point {k[0, 2]:.2f}, {k[1, 2]:.2f} px (true 512, 820)")
    assert np.all(np.abs(k[[0, 1], [0, 1]] / k_true[[0, 1], [0, 1]] - 1) < 0.003)
    assert np.all(np.abs(k[:2, 2] - k_true[:2, 2]) < 3.0)
    assert rotation_error_deg(result.camera_to_projector.rotation, c2p.rotation) < 0.05
    t_err = np.linalg.norm(result.camera_to_projector.translation - c2p.translation)
    assert t_err < 0.002 * np.linalg.norm(c2p.translation)


def test_calibrate_projector_from_rendered_maps(rig) -> None:
    # The whole path: quantised maps with outliers -> corner projector points -> fit.
    rng = np.random.default_rng(11)
    objs, cams, projs = [], [], []
    for pose, cam, _ in rig:
        corners = cam + rng.normal(0, 0.02, cam.shape)
        found = corner_projector_points(*render_maps(pose, cam, rng), corners)
        objs.append(BOARD)
        cams.append(corners)
        projs.append(found.points)
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    assert result.views_used.all()
    k = result.projector.matrix
    rel_f = np.abs(k[[0, 1], [0, 1]] / PROJ_K[[0, 1], [0, 1]] - 1)
    dc = k[:2, 2] - PROJ_K[:2, 2]
    t_err = np.linalg.norm(result.camera_to_projector.translation - C2P.translation)
    r_err = rotation_error_deg(result.camera_to_projector.rotation, C2P.rotation)
    print(
        f"from maps: fx, fy off by {100 * rel_f[0]:.3f} %, {100 * rel_f[1]:.3f} %; principal "
        f"point by ({dc[0]:.2f}, {dc[1]:.2f}) px; translation by {t_err:.3f} mm, rotation by "
        f"{r_err:.4f}°; RMS camera {result.rms_camera_px:.3f} px, projector "
        f"{result.rms_projector_px:.3f} px"
    )
    assert np.all(rel_f < 0.003)
    assert np.all(np.abs(dc) < 3.0)
    assert t_err < 0.002 * np.linalg.norm(C2P.translation)
    assert r_err < 0.05
    assert result.rms_projector_px < 0.1


def test_calibrate_projector_too_few_views(rig) -> None:
    rng = np.random.default_rng(1)
    objs, cams, projs = noisy_views(rig[:5], rng)
    projs[0][:] = np.nan
    projs[4][5:] = np.nan
    with pytest.raises(CalibrationError) as info:
        calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    msg = str(info.value)
    print(msg)
    assert msg == (
        "projector: only 3 of 5 views usable (need 4); "
        "view 0: 0 corners with projector points (need 8); "
        "view 4: 5 corners with projector points (need 8)"
    )
    with pytest.raises(CalibrationError, match=r"^projector: only 3 of 3 views usable \(need 4\)"):
        calibrate_projector(CAMERA, objs[1:4], cams[1:4], projs[1:4], PROJ_SIZE)


def test_calibrate_projector_weak_view_still_works(rig) -> None:
    # Four views, one with only its first row and one more corner: OpenCV's
    # projector-alone fit goes astray on such a set; the DLT start does not.
    rng = np.random.default_rng(1)
    objs, cams, projs = noisy_views(rig[:4], rng)
    projs[3][10:] = np.nan
    result = calibrate_projector(CAMERA, objs, cams, projs, PROJ_SIZE)
    assert result.views_used.all()
    assert np.all(np.abs(result.projector.matrix[:2, 2] - PROJ_K[:2, 2]) < 5.0)
    assert rotation_error_deg(result.camera_to_projector.rotation, C2P.rotation) < 0.2


def test_calibrate_projector_checks_inputs(rig) -> None:
    objs, cams, projs = noisy_views(rig[:4], np.random.default_rng(0))
    with pytest.raises(ValueError, match="must match"):
        calibrate_projector(CAMERA, objs, cams, projs[:3], PROJ_SIZE)
    with pytest.raises(ValueError, match="view 2"):
        calibrate_projector(CAMERA, objs, [*cams[:2], cams[2][:5], *cams[3:]], projs, PROJ_SIZE)


# --------------------------------------------------------------------------- real data


def decode_gray(images: list[np.ndarray], bits_x: int = 10, bits_y: int = 10,
                min_contrast: int = 5, min_lit: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Decode OpenCV GrayCodePattern captures: (pattern, inverse) per bit, MSB first.

    ``images`` holds ``2 * (bits_x + bits_y)`` pattern images, then white, then
    black.  A pixel is valid where white - black >= ``min_lit`` (not in shadow)
    and every bit's pattern and inverse differ by ``min_contrast`` grey levels.
    """
    stack = np.asarray(images[: 2 * (bits_x + bits_y)], dtype=np.int16)
    white, black = (np.asarray(i, dtype=np.int16) for i in images[-2:])
    pos, neg = stack[0::2], stack[1::2]
    bits = pos > neg
    valid = (white - black >= min_lit) & np.all(np.abs(pos - neg) >= min_contrast, axis=0)

    def to_binary(gray_bits: np.ndarray) -> np.ndarray:
        value = np.zeros(gray_bits.shape[1:], np.int32)
        bit = np.zeros(gray_bits.shape[1:], bool)
        for g in gray_bits:  # binary bit = XOR of the Gray bits above and at it
            bit = bit ^ g
            value = (value << 1) | bit
        return value

    proj_x = to_binary(bits[:bits_x]).astype(np.float32)
    proj_y = to_binary(bits[bits_x:]).astype(np.float32)
    proj_x[~valid] = np.nan
    proj_y[~valid] = np.nan
    return proj_x, proj_y


def test_gray_decoder_of_this_test_inverts_opencv_patterns() -> None:
    _, patterns = cv2.structured_light.GrayCodePattern.create(*PROJ_SIZE).generate()
    w, h = PROJ_SIZE
    white, black = np.full((h, w), 255, np.uint8), np.zeros((h, w), np.uint8)
    proj_x, proj_y = decode_gray([*patterns, white, black])
    v, u = np.mgrid[0:h, 0:w]
    assert np.array_equal(proj_x, u) and np.array_equal(proj_y, v)


@pytest.mark.parametrize("capture", ["capture_0", "capture_1"])
def test_real_graycode_corners(capture: str) -> None:
    folder = REAL_DATA / capture
    if not folder.is_dir():
        pytest.skip(f"real captures not present at {folder.resolve()}")
    images = [cv2.imread(str(folder / f"graycode_{i:02d}.png"), cv2.IMREAD_GRAYSCALE)
              for i in range(42)]
    assert all(i is not None and i.shape == (1024, 1280) for i in images)
    proj_x, proj_y = decode_gray(images)
    print(f"{capture}: {100 * np.isfinite(proj_x).mean():.0f} % of camera pixels decoded")
    det = BoardSpec.parse("chessboard:9x7:75mm").detect(images[40])
    assert det.ok, det.reason
    found = corner_projector_points(proj_x, proj_y, det.image_points)
    assert found.ok.all(), found.reasons
    print(
        f"{capture}: local fit residual {found.residual_px.min():.3f}-"
        f"{found.residual_px.max():.3f} px (median {np.median(found.residual_px):.3f}), "
        f"samples {found.n_samples.min()}-{found.n_samples.max()}"
    )
    assert np.all(found.residual_px < 0.6)
    # A flat board and a nearly pinhole projector: a homography fits the projector points.
    obj = det.object_points[:, :2]
    h, _ = cv2.findHomography(obj, found.points, 0)
    fitted = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), h).reshape(-1, 2)
    err = np.linalg.norm(fitted - found.points, axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"{capture}: board-to-projector homography RMS {rms:.3f} px, max {err.max():.3f} px")
    assert rms < 0.5
    assert inside(found.points, PROJ_SIZE, margin=0.0)
