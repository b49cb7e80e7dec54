"""The turntable axis from a board standing on the table, seen at several table angles.

The model is one rigid chain for every view: board -> turntable (fixed, the
board stands on the table) -> rotation by the commanded table angle about the
turntable's z axis -> camera.  Its ten free parameters (axis direction and
position, and where the board stands) are fitted to every corner of every view
at once by minimising reprojection error in pixels, so no single corner's
circle or single view decides the axis.

Gauge: the turntable frame's origin is put on the table top (from the height of
the board's lowest corner row above the table, which the user measures) and
its -y axis toward the camera, so that the frame is the same for every
calibration of the same rig.

Uncertainty: the covariance of the ten parameters, ``s² (JᵀJ)⁻¹`` from the
fit's Jacobian and residuals (:func:`calibration.uncertainty.parameter_covariance`),
is carried through the gauge to the axis direction (RMS angle, degrees) and
to the table-top centre across the axis (RMS, mm).  Both are conditional on
the camera intrinsics, which the fit holds fixed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.uncertainty import parameter_covariance, tangent_angle_std_deg
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, RigidTransform, rotation_z

__all__ = ["TurntableFit", "fit_turntable", "solve_board_pose"]


def solve_board_pose(camera: CameraModel, image_points: np.ndarray,
                     object_points: np.ndarray) -> RigidTransform:
    """Pose of a planar board from its corners (IPPE, then Levenberg-Marquardt).

    Parameters
    ----------
    camera : CameraModel
        Calibrated intrinsics and distortion.
    image_points : (K, 2) array
        Detected corners, pixels (distorted, as captured).
    object_points : (K, 3) array
        The same corners in the board frame, mm (z = 0).

    Returns
    -------
    RigidTransform
        Board frame -> camera frame.

    Raises
    ------
    CalibrationError
        With fewer than 4 corners or when OpenCV finds no pose.
    """
    img = np.asarray(image_points, np.float64).reshape(-1, 2)
    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    if len(img) < 4 or len(img) != len(obj):
        raise CalibrationError(f"a board pose needs at least 4 corners, got {len(img)}")
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.matrix, camera.distortion,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("no board pose fits the detected corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.matrix, camera.distortion, rvec, tvec)
    return RigidTransform(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


@dataclass(frozen=True)
class TurntableFit:
    """The fitted turntable.

    Attributes
    ----------
    table_to_camera : RigidTransform
        Turntable frame -> camera frame (origin at the table-top centre, z up
        the axis, -y toward the camera).
    board_to_table : RigidTransform
        Where the board stood: board frame -> turntable frame at table angle 0.
    residual_px : float
        RMS reprojection error of the joint model over all corners, pixels.
    residual_mm : float
        RMS distance between the corners as each view's own board pose puts
        them and as the axis model puts them, mm.
    view_residual_px : (A,) array
        RMS reprojection error per view, pixels.
    observed_poses : tuple of RigidTransform
        Each view's own board -> camera pose (solvePnP).
    angles_deg : (A,) array
        Table angle of each view, degrees.
    warnings : tuple of str
        Things that are odd but not fatal.
    std_axis_direction_deg : float
        RMS angle between the fitted and the true axis direction that the
        corner noise explains, degrees (``sqrt`` of the trace of the
        direction's covariance; given the camera).
    std_axis_point_mm : float
        RMS distance, across the axis, between the fitted and the true
        table-top centre that the corner noise explains, mm.
    """

    table_to_camera: RigidTransform
    board_to_table: RigidTransform
    residual_px: float
    residual_mm: float
    view_residual_px: np.ndarray
    observed_poses: tuple[RigidTransform, ...]
    angles_deg: np.ndarray
    warnings: tuple[str, ...] = field(default=())
    std_axis_direction_deg: float = float("nan")
    std_axis_point_mm: float = float("nan")

    def board_to_camera(self, angle_deg: float) -> RigidTransform:
        """The board -> camera pose the model predicts at a table angle (degrees)."""
        return self.table_to_camera @ RigidTransform(rotation_z(angle_deg), np.zeros(3)) \
            @ self.board_to_table

    @property
    def axis_direction(self) -> np.ndarray:
        """Unit axis direction (turntable +z), camera frame, (3,)."""
        return self.table_to_camera.rotation[:, 2].copy()

    @property
    def axis_point(self) -> np.ndarray:
        """The table-top centre (3,), camera frame, mm."""
        return self.table_to_camera.translation.copy()


def _frame(axis: np.ndarray, point: np.ndarray) -> RigidTransform:
    """Turntable frame with z = ``axis`` through ``point``; x from the camera's x axis."""
    z = axis / np.linalg.norm(axis)
    x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    return RigidTransform(np.stack([x, np.cross(z, x), z], axis=1), point)


def _tangent_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def fit_turntable(
    camera: CameraModel,
    image_points: Sequence[np.ndarray],
    object_points: Sequence[np.ndarray],
    angles_deg: np.ndarray,
    origin_height_mm: float,
    *,
    flip_centre_mm: tuple[float, float] | None = None,
) -> TurntableFit:
    """Fit the turntable axis to board views at known table angles.

    Parameters
    ----------
    camera : CameraModel
        Calibrated camera.
    image_points : sequence of (K_i, 2) arrays
        Board corners found in each view, pixels.
    object_points : sequence of (K_i, 3) arrays
        The same corners in the board frame, mm.
    angles_deg : (A,) array
        Table angle of each view (as the firmware reports it), degrees.
    origin_height_mm : float
        Height of the board's lowest corner row above the table top, mm.
    flip_centre_mm : (float, float) or None
        For a 180°-symmetric chessboard, the centre of its corner grid in the
        board frame: views whose corner order came out rotated by 180° (their
        board y axis opposite the others') are turned back about it.

    Returns
    -------
    TurntableFit

    Raises
    ------
    CalibrationError
        With fewer than 3 views, less than 20° of rotation, or a fit that fails.
    """
    angles = np.asarray(angles_deg, np.float64).reshape(-1)
    n = len(angles)
    if len(image_points) != n or len(object_points) != n:
        raise CalibrationError(
            f"turntable fit: {len(image_points)} views of corners for {n} angles")
    if n < 3:
        raise CalibrationError(f"the turntable axis needs the board at 3 or more angles, got {n}")
    if np.ptp(angles) < 20.0:
        raise CalibrationError(
            f"the board was seen over only {np.ptp(angles):.1f}° of table rotation (need 20°)")
    imgs = [np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]
    objs = [np.asarray(p, np.float64).reshape(-1, 3) for p in object_points]
    poses = [solve_board_pose(camera, i, o) for i, o in zip(imgs, objs, strict=True)]
    ref = int(np.argmin(np.abs(angles - np.median(angles))))
    if flip_centre_mm is not None:
        cx, cy = flip_centre_mm
        for k in range(n):
            if poses[k].rotation[:, 1] @ poses[ref].rotation[:, 1] < 0:
                objs[k] = np.column_stack([2 * cx - objs[k][:, 0], 2 * cy - objs[k][:, 1],
                                           objs[k][:, 2]])
                poses[k] = solve_board_pose(camera, imgs[k], objs[k])

    # Initial axis from the relative rotations: log(R_k R_ref^T) = axis * (angle_k - angle_ref).
    r_ref = poses[ref].rotation
    num = np.zeros(3)
    rows, rhs = [], []
    for k in range(n):
        d = np.deg2rad(angles[k] - angles[ref])
        if k == ref:
            continue
        rel = poses[k].rotation @ r_ref.T
        num += Rotation.from_matrix(rel).as_rotvec() * d
        rows.append(np.eye(3) - rel)
        rhs.append(poses[k].translation - rel @ poses[ref].translation)
    if np.linalg.norm(num) < 1e-9:
        raise CalibrationError("the board did not turn with the table (all views the same pose)")
    a0 = num / np.linalg.norm(num)
    c0 = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    c0 = c0 - a0 * (c0 @ a0) + a0 * (poses[ref].translation @ a0)
    t0 = _frame(a0, c0)
    b0 = RigidTransform(rotation_z(-angles[ref]), np.zeros(3)) @ t0.inverse() @ poses[ref]
    u, v = _tangent_basis(a0)
    counts = np.array([len(i) for i in imgs])
    all_obj = np.concatenate(objs)
    all_img = np.concatenate(imgs)
    view_of = np.repeat(np.arange(n), counts)
    rz = np.stack([rotation_z(a) for a in angles])

    def unpack(x: np.ndarray) -> tuple[RigidTransform, RigidTransform]:
        axis = a0 + x[0] * u + x[1] * v
        table = _frame(axis, c0 + x[2] * u + x[3] * v)
        board = RigidTransform(Rotation.from_rotvec(x[4:7]).as_matrix(), x[7:10])
        return table, board

    def model_points(x: np.ndarray) -> np.ndarray:
        table, board = unpack(x)
        p_table = board.apply(all_obj)
        p_turned = np.einsum("nij,nj->ni", rz[view_of], p_table)
        return table.apply(p_turned)

    def residuals(x: np.ndarray) -> np.ndarray:
        return (camera.project(model_points(x)) - all_img).reshape(-1)

    x0 = np.concatenate([np.zeros(4), Rotation.from_matrix(b0.rotation).as_rotvec(),
                         b0.translation])
    sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f"turntable axis fit did not converge ({sol.message})")
    table, board = unpack(sol.x)
    err = np.linalg.norm(sol.fun.reshape(-1, 2), axis=1)
    view_rms = np.array([np.sqrt(np.mean(err[view_of == k] ** 2)) for k in range(n)])

    # Gauge: origin on the table top, -y toward the camera.
    def gauge(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        table, board = unpack(x)
        z = table.rotation[:, 2]
        corner_z = board.apply(all_obj)[:, 2]
        return z, table.translation + z * (corner_z.min() - origin_height_mm)

    z, origin = gauge(sol.x)
    std_dir, std_point = _axis_std(gauge, sol.x, parameter_covariance(sol.jac, sol.fun))
    to_camera = -origin - z * (-origin @ z)
    warnings = []
    if np.linalg.norm(to_camera) < 1e-6:
        raise CalibrationError("the camera looks straight down the turntable axis: "
                               "the table frame's y axis is undefined")
    y = -to_camera / np.linalg.norm(to_camera)
    x = np.cross(y, z)
    final = RigidTransform(np.stack([x, y, z], axis=1), origin)
    board_final = final.inverse() @ table @ board
    if z @ np.array([0.0, 1.0, 0.0]) > 0:
        warnings.append("the fitted axis points down the image: positive table angles turn "
                        "the table clockwise seen from above (motor direction reversed?)")
    fit = TurntableFit(final, board_final, float(np.sqrt(np.mean(err ** 2))), 0.0, view_rms,
                       tuple(poses), angles, tuple(warnings))
    model = [fit.board_to_camera(a).apply(o) for a, o in zip(angles, objs, strict=True)]
    seen = [p.apply(o) for p, o in zip(poses, objs, strict=True)]
    d = np.linalg.norm(np.concatenate(model) - np.concatenate(seen), axis=1)
    return TurntableFit(final, board_final, fit.residual_px, float(np.sqrt(np.mean(d ** 2))),
                        view_rms, tuple(poses), angles, tuple(warnings), std_dir, std_point)


def _axis_std(gauge: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], x: np.ndarray,
              cov: np.ndarray) -> tuple[float, float]:
    """σ of the axis direction (RMS angle, degrees) and of the table-top centre across the
    axis (RMS, mm), from the parameters' covariance through the gauge (central differences)."""
    if not np.all(np.isfinite(cov)):
        return float("inf"), float("inf")
    z, _ = gauge(x)
    grads = []
    for k in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[k]))
        dx = np.zeros(len(x))
        dx[k] = h
        (zp, op), (zm, om) = gauge(x + dx), gauge(x - dx)
        grads.append(np.concatenate([zp - zm, op - om]) / (2 * h))
    g = np.array(grads).T  # (6, 10): d(z, origin)/dx
    out = g @ cov @ g.T
    across = np.eye(3) - np.outer(z, z)
    point = across @ out[3:, 3:] @ across
    return tangent_angle_std_deg(out[:3, :3]), float(np.sqrt(max(np.trace(point), 0.0)))
