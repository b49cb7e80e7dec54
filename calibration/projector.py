"""Projector calibration for a projector-camera rig, from boards seen by both.

`calibrate_projector` fits the projector's intrinsics and its pose relative to
the (already calibrated) camera from the board corners in both devices' pixels;
the projector's corners come from structured light, through
`calibration.projector_corners.corner_projector_points`.

Conventions are those of `scanner.processing.geometry`: pixels of both devices with
centres at integer ``(u, v)`` (``u`` the column), board points in millimetres
on the plane ``z = 0``, and rigid transforms mapping ``p_dst = R @ p_src + t``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.linalg import rq

from calibration.uncertainty import distortion_std_px, parameter_covariance
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, RigidTransform

__all__ = ["ProjectorCalibrationResult", "calibrate_projector"]


_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_N_DIST = 5  # k1 k2 p1 p2 k3
# Floor on the per-axis corner noise used to weight the devices, pixels, so that
# exact synthetic corners do not give one device an unbounded weight.
_MIN_SIGMA_PX = 0.01


@dataclass(frozen=True)
class ProjectorCalibrationResult:
    """The outcome of `calibrate_projector`.

    Attributes
    ----------
    projector : CameraModel
        Projector intrinsic matrix (pixels), distortion ``(k1, k2, p1, p2, k3)``
        and size ``(width, height)`` of its image, pixels.
    camera_to_projector : RigidTransform
        ``p_proj = R @ p_cam + t``, millimetres.
    rms_camera_px, rms_projector_px : float
        Reprojection RMS (of the 2-D distance) over every corner used, in the
        camera and in the projector, pixels.
    view_rms_camera_px, view_rms_projector_px : (V,) float arrays
        The same per view given; NaN for views not used.
    views_used : (V,) bool array
        Views that took part in the final fit.
    rejected : tuple of str
        One line per view not used, saying why.
    board_poses : tuple of (RigidTransform or None)
        Board-to-camera pose of each view (None for views not used), mm.
    corners_used : (V,) int array
        Corners of each view with both camera and projector points.
    parameter_std : dict of str to float
        Standard deviation of each shared parameter of the joint fit, from its
        Jacobian: ``fx fy cx cy`` (pixels), ``k1 k2 p1 p2`` (and ``k3`` when
        free; unitless), ``distortion_px`` (the distortion's effect at the image
        corners, pixels), ``rotation_deg`` (RMS angle of the camera-to-projector
        rotation) and ``translation`` (RMS over its axes, the board's units).
    intrinsics_rms_px : float
        Projector RMS of OpenCV's projector-alone fit (board poses free in the
        projector), pixels: much below ``rms_projector_px`` hints at bad camera
        intrinsics or a moved rig.  NaN when that fit could not run (OpenCV
        refuses a principal point outside the image, which full lens shift
        gives); the joint fit does not need it.
    """

    projector: CameraModel
    camera_to_projector: RigidTransform
    rms_camera_px: float
    rms_projector_px: float
    view_rms_camera_px: np.ndarray
    view_rms_projector_px: np.ndarray
    views_used: np.ndarray
    rejected: tuple[str, ...]
    board_poses: tuple[RigidTransform | None, ...]
    corners_used: np.ndarray
    intrinsics_rms_px: float
    parameter_std: dict[str, float] = field(default_factory=dict)

    @property
    def baseline_mm(self) -> float:
        """Distance between the camera and projector centres, mm."""
        return float(np.linalg.norm(self.camera_to_projector.translation))


def _view_arrays(
    obj: np.ndarray, cam: np.ndarray, proj: np.ndarray, index: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    o = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(cam, dtype=np.float64).reshape(-1, 2)
    p = np.asarray(proj, dtype=np.float64).reshape(-1, 2)
    if not (len(o) == len(c) == len(p)):
        raise ValueError(
            f"view {index}: {len(o)} object points, {len(c)} camera points and "
            f"{len(p)} projector points (must match)"
        )
    if np.any(np.abs(o[:, 2]) > 1e-6):
        raise ValueError(f"object_points[{index}] must lie on the board plane z = 0")
    return o, c, p


def _rt(rvec: np.ndarray, tvec: np.ndarray) -> RigidTransform:
    return RigidTransform(cv2.Rodrigues(np.asarray(rvec, np.float64))[0], np.ravel(tvec))


def _rvec(rotation: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rotation, np.float64))[0].ravel()


def _mean_transform(transforms: list[RigidTransform]) -> RigidTransform:
    """Chordal mean of rotations (projected back onto SO(3)), median of translations."""
    m = np.sum([t.rotation for t in transforms], axis=0)
    u, _, vt = np.linalg.svd(m)
    r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return RigidTransform(r, np.median([t.translation for t in transforms], axis=0))


def _project(points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, k: np.ndarray,
             dist: np.ndarray) -> np.ndarray:
    out, _ = cv2.projectPoints(points, rvec, tvec, k, dist)
    return out.reshape(-1, 2)


class _Joint:
    """Parameter packing and residuals of the joint camera + projector fit.

    Parameters: projector ``fx fy cx cy`` and free distortion terms, the
    camera-to-projector pose (Rodrigues vector, translation), then per view the
    board-to-camera pose.  Residuals, per view: camera then projector
    reprojection, pixels, each device's multiplied by its weight.
    """

    def __init__(
        self,
        camera: CameraModel,
        views: list[tuple[np.ndarray, ...]],
        fix_k3: bool,
        weights: tuple[float, float] = (1.0, 1.0),
    ):
        self.camera = camera
        self.views = views
        self.n_dist = 4 if fix_k3 else 5
        self.n_shared = 4 + self.n_dist + 6
        self.row_weights = np.concatenate(
            [np.repeat(weights, 2 * len(v[0])) for v in views]
        )

    def pack(self, k: np.ndarray, dist: np.ndarray, c2p: RigidTransform,
             poses: list[RigidTransform]) -> np.ndarray:
        parts = [
            np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]),
            dist[: self.n_dist],
            _rvec(c2p.rotation),
            c2p.translation,
        ]
        for pose in poses:
            parts += [_rvec(pose.rotation), pose.translation]
        return np.concatenate(parts)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        fx, fy, cx, cy = x[:4]
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.zeros(_N_DIST)
        dist[: self.n_dist] = x[4 : 4 + self.n_dist]
        c2p = x[4 + self.n_dist : self.n_shared]
        poses = x[self.n_shared :].reshape(-1, 6)
        return k, dist, c2p, poses

    def errors(self, x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per view, the camera and projector residual vectors (K_i, 2), pixels."""
        k, dist, c2p, poses = self.unpack(x)
        r_cp, t_cp = c2p[:3], c2p[3:]
        out = []
        for (obj, cam, proj), pose in zip(self.views, poses, strict=True):
            r_b, t_b = pose[:3], pose[3:]
            e_cam = _project(obj, r_b, t_b, self.camera.matrix, self.camera.distortion) - cam
            r_p, t_p = cv2.composeRT(r_b, t_b, r_cp, t_cp)[:2]
            e_proj = _project(obj, r_p, t_p, k, dist) - proj
            out.append((e_cam, e_proj))
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        r = np.concatenate([np.concatenate([a.ravel(), b.ravel()]) for a, b in self.errors(x)])
        return r * self.row_weights

    def jacobian_blocks(self, x: np.ndarray) -> list[np.ndarray]:
        """Per view, the Jacobian (4 K_i, S + 6) of its (weighted) residual rows.

        Columns: the S shared parameters, then the view's own board pose; every
        other column of the full Jacobian is zero in these rows.  From OpenCV's
        projection and composition derivatives.
        """
        k, dist, c2p, poses = self.unpack(x)
        r_cp, t_cp = c2p[:3], c2p[3:]
        i_pose = 4 + self.n_dist  # first column of the camera-to-projector pose
        own = self.n_shared  # first column of the view's pose
        blocks = []
        row = 0
        for (obj, _, _), pose in zip(self.views, poses, strict=True):
            n = 2 * len(obj)
            b = np.zeros((2 * n, self.n_shared + 6))
            r_b, t_b = pose[:3], pose[3:]
            _, jc = cv2.projectPoints(obj, r_b, t_b, self.camera.matrix, self.camera.distortion)
            b[:n, own:] = jc[:, :6]
            r_p, t_p, dr_dr1, dr_dt1, dr_dr2, dr_dt2, dt_dr1, dt_dt1, dt_dr2, dt_dt2 = (
                cv2.composeRT(r_b, t_b, r_cp, t_cp)
            )
            _, jp = cv2.projectPoints(obj, r_p, t_p, k, dist)
            j_r, j_t = jp[:, 0:3], jp[:, 3:6]
            b[n:, 0:4] = jp[:, 6:10]  # fx fy cx cy
            b[n:, 4:i_pose] = jp[:, 10 : 10 + self.n_dist]
            b[n:, i_pose : i_pose + 3] = j_r @ dr_dr2 + j_t @ dt_dr2
            b[n:, i_pose + 3 : own] = j_r @ dr_dt2 + j_t @ dt_dt2
            b[n:, own : own + 3] = j_r @ dr_dr1 + j_t @ dt_dr1
            b[n:, own + 3 :] = j_r @ dr_dt1 + j_t @ dt_dt1
            blocks.append(b * self.row_weights[row : row + 2 * n, None])
            row += 2 * n
        return blocks

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """The full Jacobian (R, P) of `residuals`, dense."""
        blocks = self.jacobian_blocks(x)
        jac = np.zeros((sum(len(b) for b in blocks), self.n_shared + 6 * len(blocks)))
        row = 0
        for i, b in enumerate(blocks):
            col = self.n_shared + 6 * i
            jac[row : row + len(b), : self.n_shared] = b[:, : self.n_shared]
            jac[row : row + len(b), col : col + 6] = b[:, self.n_shared :]
            row += len(b)
        return jac

    def normal_equations(
        self, x: np.ndarray, r: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``J^T W J`` (P, P) and ``J^T W r`` (P,) for residuals ``r`` and row weights ``w``.

        Assembled view by view from `jacobian_blocks`: each view touches only
        the shared parameters and its own pose, so the products stay small
        (a dense product of the full Jacobian costs far more, and under BLAS
        thread contention on a busy machine, 100 times more).
        """
        s = self.n_shared
        n_par = s + 6 * len(self.views)
        a = np.zeros((n_par, n_par))
        g = np.zeros(n_par)
        row = 0
        for i, b in enumerate(self.jacobian_blocks(x)):
            rows = slice(row, row + len(b))
            bw = b * w[rows, None]
            ab = b.T @ bw
            gb = bw.T @ r[rows]
            idx = np.r_[0:s, s + 6 * i : s + 6 * i + 6]
            a[np.ix_(idx, idx)] += ab
            g[idx] += gb
            row += len(b)
        return a, g


def _huber_cost(r: np.ndarray, delta: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= delta, 0.5 * r * r, delta * a - 0.5 * delta * delta)))


def _huber_lm(
    fun: Callable[[np.ndarray], np.ndarray],
    normal: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    x0: np.ndarray,
    delta: float,
    *,
    max_iter: int = 100,
    rtol: float = 1e-12,
) -> np.ndarray:
    """Minimise the Huber cost of ``fun(x)`` by Levenberg-Marquardt on IRLS normal equations.

    ``normal(x, r, w)`` gives ``J^T W J`` and ``J^T W r`` at ``x`` for residuals
    ``r`` and row weights ``w``.  Our own small solver rather than
    ``scipy.optimize.least_squares``, whose SVD of the full (R, P) Jacobian
    took 100 times longer under BLAS thread contention on a busy machine; these
    normal equations have under 100 unknowns.
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    r = fun(x)
    cost = _huber_cost(r, delta)
    lam = 1e-3
    for _ in range(max_iter):
        a_abs = np.abs(r)
        w = np.where(a_abs <= delta, 1.0, delta / np.maximum(a_abs, 1e-300))
        a, g = normal(x, r, w)
        diag = np.maximum(np.diag(a), 1e-12)  # Marquardt scaling: parameters in any units
        while True:
            try:
                step = np.linalg.solve(a + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                x_new = x + step
                r_new = fun(x_new)
                cost_new = _huber_cost(r_new, delta) if np.all(np.isfinite(r_new)) else np.inf
                if cost_new <= cost:
                    break
            lam *= 10.0
            if lam > 1e12:
                return x  # no step lowers the cost: at the minimum to rounding
        gain = cost - cost_new
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        if gain <= rtol * max(cost, 1e-300) or np.max(np.abs(step) * np.sqrt(diag)) < 1e-10:
            break
    return x


def _fit_joint(
    camera: CameraModel,
    views: list[tuple[np.ndarray, ...]],
    k: np.ndarray,
    dist: np.ndarray,
    c2p: RigidTransform,
    poses: list[RigidTransform],
    fix_k3: bool,
    size: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, RigidTransform, list[RigidTransform], list,
           dict[str, float]]:
    """Joint least squares from a start; returns the fit and its per-view errors.

    Two passes: the first in pixels of both devices, the second with each
    device's residuals divided by its per-axis RMS in the first, which is
    maximum likelihood when the corner noise differs between the devices (it
    does: detected camera corners are several times more precise than
    projector points from decoded maps).
    """
    x = _Joint(camera, views, fix_k3).pack(k, dist, c2p, poses)
    # Huber beyond 1 px, then beyond 4 sigma: plain least squares for the corner
    # noise, while a stray corner (a bad decode) pulls on the fit only linearly.
    weights, f_scale = (1.0, 1.0), 1.0
    for _ in range(2):
        joint = _Joint(camera, views, fix_k3, weights)
        x = _huber_lm(joint.residuals, joint.normal_equations, x, f_scale)
        errors = joint.errors(x)
        sigma = [
            max(_rms(np.concatenate([e[d] for e in errors])) / np.sqrt(2.0), _MIN_SIGMA_PX)
            for d in (0, 1)
        ]
        weights, f_scale = (1.0 / sigma[0], 1.0 / sigma[1]), 4.0
    k, dist, c2p_x, pose_x = joint.unpack(x)
    c2p = _rt(c2p_x[:3], c2p_x[3:])
    poses = [_rt(p[:3], p[3:]) for p in pose_x]
    return k, dist, c2p, poses, errors, _shared_std(joint, x, k, size)


def _shared_std(joint: _Joint, x: np.ndarray, k: np.ndarray,
                size: tuple[int, int]) -> dict[str, float]:
    """σ of the shared parameters of a converged joint fit (residuals in units of each
    device's corner noise, so ``s²`` ~ 1 and the covariance is in parameter units)."""
    cov = parameter_covariance(joint.jacobian(x), joint.residuals(x))
    sd = np.sqrt(np.diag(cov))
    names = ["fx", "fy", "cx", "cy", *("k1", "k2", "p1", "p2", "k3")[: joint.n_dist]]
    out = {n: float(sd[i]) for i, n in enumerate(names)}
    i = 4 + joint.n_dist
    dist_cov = np.zeros((_N_DIST, _N_DIST))
    dist_cov[: joint.n_dist, : joint.n_dist] = cov[4:i, 4:i]
    out["distortion_px"] = float(distortion_std_px(k, size, dist_cov))
    out["rotation_deg"] = float(np.degrees(np.sqrt(np.trace(cov[i : i + 3, i : i + 3]))))
    out["translation"] = float(np.sqrt(np.trace(cov[i + 3 : i + 6, i + 3 : i + 6]) / 3.0))
    return out


def _dlt(points: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, RigidTransform] | None:
    """Pinhole ``K`` (3, 3) and pose from 3-D points (N, 3) mm and their pixels (N, 2).

    The direct linear transform, on Hartley-normalised coordinates.  It needs
    no guess of the principal point, which a projector's lens shift puts far
    from the image centre.  None for a degenerate set.
    """
    c3, c2 = points.mean(axis=0), pixels.mean(axis=0)
    s3 = np.sqrt(3.0) / np.mean(np.linalg.norm(points - c3, axis=1))
    s2 = np.sqrt(2.0) / np.mean(np.linalg.norm(pixels - c2, axis=1))
    x3 = np.column_stack([(points - c3) * s3, np.ones(len(points))])
    x2 = (pixels - c2) * s2
    a = np.zeros((2 * len(points), 12))
    a[0::2, 0:4] = x3
    a[0::2, 8:12] = -x2[:, :1] * x3
    a[1::2, 4:8] = x3
    a[1::2, 8:12] = -x2[:, 1:] * x3
    p = np.linalg.svd(a, full_matrices=False)[2][-1].reshape(3, 4)
    t3 = np.diag([s3, s3, s3, 1.0])
    t3[:3, 3] = -s3 * c3
    t2 = np.array([[s2, 0.0, -s2 * c2[0]], [0.0, s2, -s2 * c2[1]], [0.0, 0.0, 1.0]])
    p = np.linalg.inv(t2) @ p @ t3
    if np.linalg.det(p[:, :3]) < 0:
        p = -p  # the sign that puts the points in front
    k, r = rq(p[:, :3])
    flip = np.diag(np.sign(np.diag(k)))  # RQ leaves the signs free: make K's diagonal positive
    k, r = k @ flip, flip @ r
    if not (np.all(np.isfinite(k)) and k[2, 2] > 0 and np.linalg.det(r) > 0):
        return None
    t = np.linalg.solve(k, p[:, 3])
    k = k / k[2, 2]
    k[0, 1] = 0.0  # no skew in the model
    return k, RigidTransform(r, t)


def _camera_pose(camera: CameraModel, obj: np.ndarray, img: np.ndarray) -> RigidTransform | None:
    """Board-to-camera pose of one view of the planar board; None if none is found.

    IPPE, then SQPnP if IPPE gives up, rather than OpenCV's default iterative
    solver: on a weak view (most corners on one row) that one can return a pose
    with the board behind the camera.
    """
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        try:
            ok, rv, tv = cv2.solvePnP(obj, img, camera.matrix, camera.distortion, flags=flag)
        except cv2.error:
            continue
        if ok and np.all(np.isfinite(rv)) and np.all(np.isfinite(tv)):
            return _rt(rv, tv)
    return None


def _initial_guess(
    camera: CameraModel,
    views: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    cam_poses: list[RigidTransform],
    size: tuple[int, int],
    fix_k3: bool,
) -> tuple[np.ndarray, np.ndarray, RigidTransform, float]:
    """Projector matrix, distortion and camera-to-projector pose to start the joint
    fit from, and the projector-alone RMS (px; NaN if OpenCV's fit failed).

    Board poses come from the camera, which is calibrated, so every corner is a
    3-D point in the camera frame and all views together are one non-planar
    target for the projector: a DLT gives a first projector model without
    assuming where its principal point is.  The projector is then calibrated
    alone from its own views of the board (``cv2.calibrateCamera``, started from
    the DLT).  The joint fit starts from whichever of the two explains the data
    better: with few or weak views the projector-alone fit can go astray.
    """
    pts = np.concatenate([pose.apply(v[0]) for pose, v in zip(cam_poses, views, strict=True)])
    spread = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if spread[2] < 1e-2 * spread[0]:
        raise CalibrationError(
            "projector: all board views lie in one plane (move and tilt the board between views)"
        )
    dlt = _dlt(pts, np.concatenate([v[2] for v in views]))
    if dlt is None:
        raise CalibrationError("projector: no projector model fits the corners (check the maps)")
    k_dlt, c2p_dlt = dlt
    candidates = [(k_dlt, np.zeros(_N_DIST), c2p_dlt)]

    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (cv2.CALIB_FIX_K3 if fix_k3 else 0)
    rms0 = float("nan")
    try:
        _, k, dist, rvecs, tvecs = cv2.calibrateCamera(
            [v[0].astype(np.float32) for v in views],
            [v[2].astype(np.float32) for v in views],
            size, k_dlt.copy(), np.zeros(_N_DIST), flags=flags, criteria=_CRITERIA,
        )
    except cv2.error:
        pass  # the DLT start remains
    else:
        dist = np.asarray(dist, np.float64).ravel()[:_N_DIST]
        rms0 = _rms(
            np.concatenate(
                [
                    _project(v[0], r, t, k, dist) - v[2]
                    for v, r, t in zip(views, rvecs, tvecs, strict=True)
                ]
            )
        )
        proj_poses = [_rt(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
        c2p = _mean_transform(
            [pp @ cp.inverse() for pp, cp in zip(proj_poses, cam_poses, strict=True)]
        )
        if np.all(np.isfinite(k)) and np.all(np.isfinite(dist)) and k[0, 0] > 0 and k[1, 1] > 0:
            candidates.append((np.asarray(k, np.float64), dist, c2p))
    joint = _Joint(camera, views, fix_k3)

    def cost(c: tuple[np.ndarray, np.ndarray, RigidTransform]) -> float:
        r = joint.residuals(joint.pack(c[0], c[1], c[2], cam_poses))
        return float(np.sum(r * r)) if np.all(np.isfinite(r)) else float("inf")

    k, dist, c2p = min(candidates, key=cost)
    return k, dist, c2p, rms0


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if len(e) else float("nan")


def calibrate_projector(
    camera: CameraModel,
    object_points: Sequence[np.ndarray],
    camera_points: Sequence[np.ndarray],
    projector_points: Sequence[np.ndarray],
    projector_size: tuple[int, int],
    *,
    fix_k3: bool = True,
    min_views: int = 4,
    min_corners: int = 8,
    max_view_rms_px: float = 1.0,
) -> ProjectorCalibrationResult:
    """Fit a projector's intrinsics and its pose relative to a calibrated camera.

    1. Each view's board pose is found in the camera (which is calibrated), so
       the corners of all views form one 3-D target in the camera frame; a DLT
       on it gives a first projector model with no assumption about the
       principal point (projectors are built with lens shift: it is usually far
       above or below the image centre).
    2. The projector alone is calibrated like a camera from the board as it
       "sees" it (``cv2.calibrateCamera`` on the projector points, started from
       the DLT, principal point free).
    3. A joint least squares refines, over all views, each board pose, the
       projector intrinsics and distortion and the camera-to-projector pose,
       minimising the reprojection error in both devices, with the camera's
       intrinsics held fixed; each device's residuals are weighted by its own
       corner noise (estimated from a first, unweighted pass), and a Huber
       loss limits the pull of stray corners.

    The worst view is dropped and the fit repeated while any view's RMS, in
    either device, exceeds ``max_view_rms_px``.

    Parameters
    ----------
    camera : CameraModel
        The calibrated camera (held fixed; its skew, if any, is ignored, as
        OpenCV's projection ignores it).
    object_points : sequence of V arrays, each (K_i, 3)
        Board corners, mm, on ``z = 0``.  Per view, so a symmetric board whose
        corner order flips between views is fine: within a view the camera and
        projector points share the labelling.
    camera_points : sequence of V arrays, each (K_i, 2)
        The corners in the camera image, camera pixels.
    projector_points : sequence of V arrays, each (K_i, 2)
        The corners in projector pixels (e.g. the ``points`` of a
        `calibration.projector_corners.CornerProjection`); NaN rows, corners
        not found, are left out.
    projector_size : (int, int)
        Projector image ``(width, height)``, pixels.
    fix_k3 : bool
        Hold the projector's ``k3`` at 0 (projector lenses distort little, and
        the board rarely reaches the projector's image corners).
    min_views : int
        Fewest usable views (at least 4).
    min_corners : int
        Fewest corners with a projector point a view needs to be used.
    max_view_rms_px : float
        Views are dropped, worst first, while their RMS exceeds this, pixels.

    Returns
    -------
    ProjectorCalibrationResult

    Raises
    ------
    CalibrationError
        Too few usable views (the message counts them and says what a view
        needs), or a fit that fails or leaves too few views within
        ``max_view_rms_px``.
    ValueError
        Inputs of inconsistent lengths or shapes.
    """
    n_views = len(object_points)
    if not (len(camera_points) == len(projector_points) == n_views):
        raise ValueError(
            f"got {n_views} object, {len(camera_points)} camera and {len(projector_points)} "
            f"projector point sets (must match)"
        )
    if min_views < 4:
        raise ValueError(f"min_views must be at least 4, got {min_views}")
    size = (int(projector_size[0]), int(projector_size[1]))
    if size[0] <= 0 or size[1] <= 0:
        raise ValueError(f"projector size must be positive, got {projector_size}")

    views: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = []
    cam_poses: list[RigidTransform | None] = []
    reasons: dict[int, str] = {}
    corners_used = np.zeros(n_views, dtype=np.int64)
    for i in range(n_views):
        o, c, p = _view_arrays(object_points[i], camera_points[i], projector_points[i], i)
        keep = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(p), axis=1)
        o, c, p = o[keep], c[keep], p[keep]
        corners_used[i] = len(o)
        if len(o) < min_corners:
            reasons[i] = f"view {i}: {len(o)} corners with projector points (need {min_corners})"
            views.append(None)
            cam_poses.append(None)
            continue
        s = np.linalg.svd(o[:, :2] - o[:, :2].mean(axis=0), compute_uv=False)
        if s[1] <= 1e-3 * s[0]:
            reasons[i] = f"view {i}: corners with projector points all on one board line"
            views.append(None)
            cam_poses.append(None)
            continue
        pose = _camera_pose(camera, o, c)
        cam_rms = _rms(camera.project(pose.apply(o)) - c) if pose is not None else np.nan
        if not cam_rms <= max_view_rms_px:
            # NaN: no pose, or one with corners behind the camera.
            fit = f"fits with RMS {cam_rms:.2f} px" if np.isfinite(cam_rms) else "not found"
            reasons[i] = f"view {i}: board pose in the camera {fit} (max {max_view_rms_px:.2f} px)"
            views.append(None)
            cam_poses.append(None)
            continue
        views.append((o, c, p))
        cam_poses.append(pose)
    used = np.array([v is not None for v in views])

    def too_few() -> CalibrationError:
        why = "; ".join(reasons[i] for i in sorted(reasons))
        return CalibrationError(
            f"projector: only {int(used.sum())} of {n_views} views usable (need {min_views}); "
            f"{why}"
        )

    if used.sum() < min_views:
        raise too_few()

    while True:
        idx = np.flatnonzero(used)
        vs = [v for i, v in enumerate(views) if used[i] and v is not None]
        ps = [p for i, p in enumerate(cam_poses) if used[i] and p is not None]
        k, dist, c2p0, rms0 = _initial_guess(camera, vs, ps, size, fix_k3)
        k, dist, c2p, poses, errors, std = _fit_joint(camera, vs, k, dist, c2p0, ps, fix_k3,
                                                     size)
        view_cam = np.array([_rms(e[0]) for e in errors])
        view_proj = np.array([_rms(e[1]) for e in errors])
        worst_each = np.maximum(view_cam, view_proj)
        worst = int(np.argmax(worst_each))
        if worst_each[worst] <= max_view_rms_px:
            break
        n = int(idx[worst])
        reasons[n] = (
            f"view {n}: reprojection RMS {view_cam[worst]:.2f} px in the camera, "
            f"{view_proj[worst]:.2f} px in the projector (max {max_view_rms_px:.2f} px)"
        )
        used[n] = False
        if used.sum() < min_views:
            raise too_few()

    if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0 and np.all(np.isfinite(dist))):
        raise CalibrationError("projector: joint fit gave no finite projector model")
    full_cam = np.full(n_views, np.nan)
    full_proj = np.full(n_views, np.nan)
    full_cam[idx] = view_cam
    full_proj[idx] = view_proj
    board_poses: list[RigidTransform | None] = [None] * n_views
    for i, pose in zip(idx, poses, strict=True):
        board_poses[i] = pose
    return ProjectorCalibrationResult(
        projector=CameraModel(k, dist, size),
        camera_to_projector=c2p,
        rms_camera_px=_rms(np.concatenate([e[0] for e in errors])),
        rms_projector_px=_rms(np.concatenate([e[1] for e in errors])),
        view_rms_camera_px=full_cam,
        view_rms_projector_px=full_proj,
        views_used=used,
        rejected=tuple(reasons[i] for i in sorted(reasons)),
        board_poses=tuple(board_poses),
        corners_used=corners_used,
        intrinsics_rms_px=rms0,
        parameter_std=std,
    )
