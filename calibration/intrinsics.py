"""Camera intrinsics from views of a planar calibration board.

Pure numerics: the caller detects the board (chessboard, ChArUco, ...) and
passes, per view, the corner pixels and the matching board points.  This
module fits the OpenCV pinhole model with five distortion coefficients
``(k1, k2, p1, p2, k3)`` with ``cv2.calibrateCameraExtended``, rejects views
that do not fit (a misdetected board, a blurred frame), refuses degenerate
sets of views, and reports where in the image corners are still missing.

Every result carries the standard deviation of each intrinsic (OpenCV's, from
the residuals; the focal lengths' also from a profile of the error, which sees
the degeneracies a pseudo-inverse hides), how far the lens distortion is
uncertain at the image corners (from the intrinsics' covariance with the
poses eliminated), and warnings in words when the views leave a parameter
uncertain (:func:`calibration.uncertainty.conditioning_warnings`).

Conventions are those of `scanner.processing.geometry`: pixels with centres at integer
``(u, v)``, board points in millimetres on the board plane ``z = 0``, and poses
mapping board coordinates to camera coordinates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.uncertainty import conditioning_warnings, covariance_from_normal, distortion_std_px
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, RigidTransform

__all__ = [
    "DISTORTION_NAMES",
    "MIN_CORNERS",
    "IntrinsicsResult",
    "calibrate_camera",
    "coverage_grid",
    "coverage_hint",
    "view_errors",
]

DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
"""Names of the distortion coefficients, in OpenCV's order."""

MIN_CORNERS = 6
"""Fewest corners a view needs to take part in the fit (a pose has 6 unknowns)."""

# The degeneracy test: focal lengths are refitted with the focal length held
# this fraction away from the optimum, and the rise in squared error gives the
# focal length's uncertainty.  Refused above _MAX_FOCAL_REL_STD.
_FOCAL_STEP = 0.03
_MAX_FOCAL_REL_STD = 0.01
# Corner noise assumed at least this (px), so that noise-free synthetic data
# cannot make a tiny rise in error look significant.
_NOISE_FLOOR_PX = 0.01
_TILT_ADVICE = "views too similar: tilt the board more (±30°) between views"

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)

_ROW_NAMES = {1: ("",), 2: ("top", "bottom"), 3: ("top", "middle", "bottom")}
_COL_NAMES = {
    1: ("",),
    2: ("left", "right"),
    3: ("left", "centre", "right"),
    4: ("left", "centre-left", "centre-right", "right"),
}


@dataclass(frozen=True)
class IntrinsicsResult:
    """The outcome of `calibrate_camera`.

    Attributes
    ----------
    camera : CameraModel
        Fitted intrinsic matrix (pixels) and distortion ``(k1, k2, p1, p2, k3)``.
    rms_px : float
        Reprojection RMS over every corner of the views used, pixels (the RMS of
        the 2-D distance, so about ``sqrt(2)`` times the per-axis corner noise).
    view_rms_px : (V,) float array
        Per-view reprojection RMS, pixels, for every view given.  Views used are
        measured with their fitted pose; rejected views with the pose that best
        fits them under the final camera (inf if no pose puts all their corners
        in front of it); NaN for views that could not be used at all (too few
        corners, all on one line).
    used : (V,) bool array
        True for the views kept in the final fit.
    rejected : tuple of str
        One line per view not used, e.g.
        ``"view 7: reprojection RMS 2.31 px (median 0.08 px)"``; views are
        numbered from 0 in the order given.
    poses : tuple of (RigidTransform or None), length V
        Board-to-camera pose (mm) per view; None for views not used.
    std_fx_px, std_fy_px, std_cx_px, std_cy_px : float
        Standard deviations of ``fx, fy, cx, cy`` (pixels) as estimated by
        ``cv2.calibrateCameraExtended`` from the residuals; for ``fx, fy`` the
        larger of that and the profile of the error (see `calibrate_camera`).
    coverage : (gy, gx) int array
        Corners of the views used that fall in each cell of a grid laid over the
        image; row 0 is the top of the image.
    coverage_hint : str
        ``""`` when every cell has corners, else a line naming the empty cells.
    std_distortion : (5,) float array
        Standard deviations of ``(k1, k2, p1, p2, k3)`` (unitless; 0 for a
        coefficient held fixed).
    distortion_std_px : float
        σ of the displacement the distortion gives at the image corners, pixels
        (the coefficients are strongly correlated; this is what they pin down).
    covariance : (9, 9) float array
        Covariance of ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` with the views'
        poses eliminated, px² / unitless (``inf`` for undetermined parameters).
    warnings : tuple of str
        One line per parameter the views leave uncertain, saying what to do,
        e.g. ``"fx is uncertain by 0.8 % (σ 5.1 px): the views do not pin the
        focal length down; add views tilted 30-45° toward the corners"``.
    """

    camera: CameraModel
    rms_px: float
    view_rms_px: np.ndarray
    used: np.ndarray
    rejected: tuple[str, ...]
    poses: tuple[RigidTransform | None, ...]
    std_fx_px: float
    std_fy_px: float
    std_cx_px: float
    std_cy_px: float
    coverage: np.ndarray
    coverage_hint: str
    std_distortion: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    distortion_std_px: float = float("nan")
    covariance: np.ndarray = field(default_factory=lambda: np.full((9, 9), np.nan))
    warnings: tuple[str, ...] = ()

    def std_quality(self) -> dict[str, float]:
        """The standard deviations as calibration-file quality keys.

        Returns
        -------
        dict of str to float
            ``std_fx_px, std_fy_px, std_cx_px, std_cy_px`` (pixels),
            ``std_k1, std_k2, std_p1, std_p2, std_k3`` (unitless) and
            ``std_distortion_px`` (pixels at the image corners).
        """
        out = {"std_fx_px": self.std_fx_px, "std_fy_px": self.std_fy_px,
               "std_cx_px": self.std_cx_px, "std_cy_px": self.std_cy_px}
        out |= {f"std_{n}": float(s) for n, s in zip(DISTORTION_NAMES, self.std_distortion,
                                                     strict=True)}
        out["std_distortion_px"] = self.distortion_std_px
        return out


@dataclass(frozen=True)
class _Fit:
    camera: CameraModel
    poses: list[RigidTransform]
    std_intrinsics: np.ndarray  # (>= 4,) fx fy cx cy k1 ..., pixels / unitless
    sse_px2: float  # sum of squared residuals, px^2
    n_corners: int


def _as_view(
    image_points: np.ndarray, object_points: np.ndarray, index: int
) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(image_points, dtype=np.float64)
    obj = np.asarray(object_points, dtype=np.float64)
    # Accept OpenCV's (K, 1, 2) / (K, 1, 3) layout as detectors return it.
    if img.ndim == 3 and img.shape[1] == 1:
        img = img[:, 0]
    if obj.ndim == 3 and obj.shape[1] == 1:
        obj = obj[:, 0]
    if img.size == 0:
        img = img.reshape(0, 2)
    if obj.size == 0:
        obj = obj.reshape(0, 3)
    if img.ndim != 2 or img.shape[1] != 2:
        raise ValueError(f"image_points[{index}] must have shape (K, 2), got {img.shape}")
    if obj.ndim != 2 or obj.shape[1] != 3:
        raise ValueError(f"object_points[{index}] must have shape (K, 3), got {obj.shape}")
    if img.shape[0] != obj.shape[0]:
        raise ValueError(
            f"view {index} has {img.shape[0]} image points but {obj.shape[0]} object points"
        )
    if np.any(np.abs(obj[:, 2]) > 1e-6):
        raise ValueError(f"object_points[{index}] must lie on the board plane z = 0")
    return img, obj


def _unusable_reason(img: np.ndarray, obj: np.ndarray, index: int) -> str | None:
    k = img.shape[0]
    if k < MIN_CORNERS:
        return f"view {index}: only {k} corners (need at least {MIN_CORNERS})"
    if not (np.all(np.isfinite(img)) and np.all(np.isfinite(obj))):
        return f"view {index}: corners with non-finite coordinates"
    # Corners on one board line give no homography, and OpenCV's init fails on them.
    xy = obj[:, :2] - obj[:, :2].mean(axis=0)
    s = np.linalg.svd(xy, compute_uv=False)
    if s[1] <= 1e-3 * s[0]:
        return f"view {index}: corners all on one line of the board"
    return None


def _calibrate(
    images: list[np.ndarray],
    objects: list[np.ndarray],
    image_size: tuple[int, int],
    flags: int,
    matrix: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
) -> _Fit:
    obj_cv = [o.reshape(-1, 1, 3) for o in objects]
    img_cv = [i.reshape(-1, 1, 2) for i in images]
    k0 = None if matrix is None else matrix.copy()
    d0 = None if distortion is None else distortion.reshape(1, 5).copy()
    try:
        _, m, d, rvecs, tvecs, std_in, _, _ = cv2.calibrateCameraExtended(
            obj_cv, img_cv, image_size, k0, d0, flags=flags, criteria=_CRITERIA
        )
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown error"
        raise CalibrationError(f"camera calibration failed in OpenCV: {msg}") from exc
    m = np.asarray(m, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64).reshape(-1)[:5]
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(d))) or m[0, 0] <= 0 or m[1, 1] <= 0:
        raise CalibrationError(f"camera calibration failed: {_TILT_ADVICE} (no finite solution)")
    camera = CameraModel(m, d, image_size)
    poses = [
        RigidTransform(cv2.Rodrigues(r)[0], np.asarray(t, dtype=np.float64).reshape(3))
        for r, t in zip(rvecs, tvecs, strict=True)
    ]
    errors = view_errors(camera, images, objects, poses)
    sse = float(sum(np.sum(e * e) for e in errors))
    return _Fit(
        camera,
        poses,
        np.asarray(std_in, dtype=np.float64).reshape(-1),
        sse,
        sum(len(e) for e in errors),
    )


def _focal_rel_std(
    fit: _Fit,
    images: list[np.ndarray],
    objects: list[np.ndarray],
    image_size: tuple[int, int],
    flags: int,
) -> float:
    """Relative uncertainty of the focal length from a profile of the error.

    OpenCV's standard deviations come from a pseudo-inverse of the normal
    matrix, which silently drops an exactly unobservable direction: for
    frontal, parallel views it reports a focal length good to 0.1 % when any
    focal length fits equally well.  Refitting with the focal length held off
    the optimum measures that directly.
    """
    a = 1.0 + _FOCAL_STEP
    m = fit.camera.matrix.copy()
    m[0, 0] *= a
    m[1, 1] *= a
    # Start the distortion where the scale ambiguity of parallel views puts it
    # (k1 ~ f^2, k2 ~ f^4, k3 ~ f^6, p ~ f), so a degenerate set refits at once.
    k1, k2, p1, p2, k3 = fit.camera.distortion
    d = np.array([k1 * a**2, k2 * a**4, p1 * a, p2 * a, k3 * a**6])
    held = flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH
    try:
        alt = _calibrate(images, objects, image_size, held, m, d)
    except CalibrationError:
        return float("inf")
    n_params = 9 + 6 * len(images)
    dof = max(2 * fit.n_corners - n_params, 1)
    sigma2 = max(fit.sse_px2 / dof, _NOISE_FLOOR_PX**2)
    rise = (alt.sse_px2 - fit.sse_px2) / sigma2  # chi-square rise for a shift of _FOCAL_STEP
    if rise <= 1e-12:
        return float("inf")
    return _FOCAL_STEP / float(np.sqrt(rise))


def _check_conditioning(
    fit: _Fit,
    images: list[np.ndarray],
    objects: list[np.ndarray],
    image_size: tuple[int, int],
    flags: int,
) -> float:
    """The focal lengths' relative σ (OpenCV's or the profile's, the larger); raises above 1 %."""
    f = fit.camera.matrix[[0, 1], [0, 1]]
    std_f = fit.std_intrinsics[:2]
    rel_cv = float(np.max(std_f / f)) if np.all(np.isfinite(std_f)) else float("inf")
    rel = max(rel_cv, _focal_rel_std(fit, images, objects, image_size, flags))
    if rel > _MAX_FOCAL_REL_STD:
        how = "not determined" if not np.isfinite(rel) else f"uncertain by {100 * rel:.1f} %"
        raise CalibrationError(f"camera calibration failed: {_TILT_ADVICE} (focal length {how})")
    return rel


def _intrinsics_covariance(fit: _Fit, objects: list[np.ndarray], fix_k3: bool) -> np.ndarray:
    """Covariance (9, 9) of ``fx fy cx cy k1 k2 p1 p2 k3``, the poses eliminated.

    The Schur complement of the pose blocks in ``JᵀJ`` is the inverse of the
    intrinsics' marginal covariance; each view's Jacobian comes from
    ``cv2.projectPoints`` (columns: rvec, tvec, fx fy, cx cy, distortion).
    """
    n_in = 8 if fix_k3 else 9
    normal = np.zeros((n_in, n_in))
    for obj, pose in zip(objects, fit.poses, strict=True):
        rvec = cv2.Rodrigues(pose.rotation)[0]
        _, jac = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, pose.translation.reshape(3, 1),
                                   fit.camera.matrix, fit.camera.distortion)
        jp, ji = jac[:, :6], jac[:, 6:6 + n_in]
        b = ji.T @ jp
        normal += ji.T @ ji - b @ np.linalg.solve(jp.T @ jp, b.T)
    dof = max(2 * fit.n_corners - n_in - 6 * len(objects), 1)
    cov = np.zeros((9, 9))
    cov[:n_in, :n_in] = covariance_from_normal(normal, fit.sse_px2 / dof)
    return cov


def _pnp_rms(camera: CameraModel, img: np.ndarray, obj: np.ndarray) -> float:
    """RMS (px) of one view under ``camera`` with its best pose; inf if it fits none."""
    try:
        ok, rvec, tvec = cv2.solvePnP(
            obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), camera.matrix, camera.distortion
        )
    except cv2.error:
        return float("inf")
    if not ok:
        return float("inf")
    pose = RigidTransform(cv2.Rodrigues(rvec)[0], np.asarray(tvec, dtype=np.float64).reshape(3))
    e = view_errors(camera, [img], [obj], [pose])[0]
    rms = float(np.sqrt(np.mean(e * e)))
    return rms if np.isfinite(rms) else float("inf")


def _too_few(min_views: int, n_used: int, reasons: dict[int, str]) -> CalibrationError:
    msg = f"camera calibration needs at least {min_views} views with the board found, got {n_used}"
    if reasons:
        msg += "; not used: " + "; ".join(reasons[i] for i in sorted(reasons))
    return CalibrationError(msg)


def calibrate_camera(
    image_points: Sequence[np.ndarray],
    object_points: Sequence[np.ndarray],
    image_size: tuple[int, int],
    *,
    max_view_rms_px: float = 1.0,
    outlier_factor: float = 4.0,
    min_views: int = 4,
    fix_k3: bool = False,
    grid: tuple[int, int] = (4, 3),
) -> IntrinsicsResult:
    """Fit camera intrinsics to views of a planar board, rejecting views that do not fit.

    Parameters
    ----------
    image_points : sequence of V arrays, each (K_i, 2)
        Detected corners of view ``i``, pixels (``(K_i, 1, 2)`` is accepted too).
        Views may show any subset of the board's corners.
    object_points : sequence of V arrays, each (K_i, 3)
        The same corners on the board, millimetres, with ``z = 0``.
    image_size : (int, int)
        Image ``(width, height)``, pixels.
    max_view_rms_px : float
        A view is never rejected while its RMS is at most this, pixels.
    outlier_factor : float
        A view is rejected when its RMS exceeds
        ``max(max_view_rms_px, outlier_factor * median view RMS)``.
    min_views : int
        Fewest views the final fit may use.
    fix_k3 : bool
        Hold ``k3`` at 0 (for lenses with little distortion, or too few views
        reaching the image corners to pin down the sixth-order term).
    grid : (int, int)
        ``(gx, gy)`` cells of the coverage grid across and down the image.

    Returns
    -------
    IntrinsicsResult

    Raises
    ------
    CalibrationError
        Fewer than ``min_views`` views are usable (the message says why the
        others were not), the views are too alike to determine the focal length
        (frontal or parallel boards), or OpenCV fails.
    ValueError
        Inputs of the wrong shape, or board points off the plane ``z = 0``.

    Notes
    -----
    Views with fewer than `MIN_CORNERS` corners, or all corners on one board
    line, are left out from the start.  The outlier loop then drops only the
    worst view per refit, so that one bad view, which drags the fit and raises
    everyone's error, cannot take good views down with it.
    """
    if len(image_points) != len(object_points):
        raise ValueError(
            f"got {len(image_points)} image point sets but {len(object_points)} object point sets"
        )
    if min_views < 1:
        raise ValueError(f"min_views must be at least 1, got {min_views}")
    if not (max_view_rms_px > 0 and outlier_factor > 0):
        raise ValueError("max_view_rms_px and outlier_factor must be positive")
    size = (int(image_size[0]), int(image_size[1]))
    if size[0] <= 0 or size[1] <= 0:
        raise ValueError(f"image size must be positive, got {image_size}")

    views = [
        _as_view(i, o, n) for n, (i, o) in enumerate(zip(image_points, object_points, strict=True))
    ]
    n_views = len(views)
    reasons: dict[int, str] = {}
    unusable = np.zeros(n_views, dtype=bool)
    for n, (img, obj) in enumerate(views):
        why = _unusable_reason(img, obj, n)
        if why is not None:
            reasons[n] = why
            unusable[n] = True
    used = ~unusable
    if used.sum() < min_views:
        raise _too_few(min_views, int(used.sum()), reasons)

    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    while True:
        idx = np.flatnonzero(used)
        images = [views[n][0] for n in idx]
        objects = [views[n][1] for n in idx]
        fit = _calibrate(images, objects, size, flags)
        errors = view_errors(fit.camera, images, objects, fit.poses)
        rms = np.array([np.sqrt(np.mean(e * e)) for e in errors])
        # NaN: the fit put some of the view's corners behind the camera (e.g. shuffled corners).
        rank = np.where(np.isfinite(rms), rms, np.inf)
        median = float(np.median(rank))
        if not np.isfinite(median):
            raise CalibrationError(
                "camera calibration failed: most views do not fit any camera "
                "(check the corner order the board detector returns)"
            )
        worst = int(np.argmax(rank))
        if rank[worst] <= max(max_view_rms_px, outlier_factor * median):
            break
        n = int(idx[worst])
        what = f"RMS {rms[worst]:.2f} px" if np.isfinite(rms[worst]) else "error not finite"
        reasons[n] = f"view {n}: reprojection {what} (median {median:.2f} px)"
        used[n] = False
        if used.sum() < min_views:
            raise _too_few(min_views, int(used.sum()), reasons)

    focal_rel = _check_conditioning(fit, images, objects, size, flags)

    view_rms = np.full(n_views, np.nan)
    view_rms[idx] = rms
    poses: list[RigidTransform | None] = [None] * n_views
    for n, pose in zip(idx, fit.poses, strict=True):
        poses[n] = pose
    for n in np.flatnonzero(~used & ~unusable):
        view_rms[n] = _pnp_rms(fit.camera, *views[n])

    coverage = coverage_grid(images, size, grid)
    std = np.zeros(9)
    std[:min(9, fit.std_intrinsics.size)] = fit.std_intrinsics[:9]
    # The profile sees a focal length a pseudo-inverse would call well determined.
    std[:2] = np.maximum(std[:2], focal_rel * fit.camera.matrix[[0, 1], [0, 1]])
    cov = _intrinsics_covariance(fit, objects, fix_k3)
    lens_px = distortion_std_px(fit.camera.matrix, size, cov[4:, 4:])
    warnings = conditioning_warnings(
        fit.camera.matrix, size,
        {"fx": std[0], "fy": std[1], "cx": std[2], "cy": std[3], "distortion_px": lens_px})
    return IntrinsicsResult(
        camera=fit.camera,
        rms_px=float(np.sqrt(fit.sse_px2 / max(fit.n_corners, 1))),
        view_rms_px=view_rms,
        used=used,
        rejected=tuple(reasons[n] for n in sorted(reasons)),
        poses=tuple(poses),
        std_fx_px=float(std[0]),
        std_fy_px=float(std[1]),
        std_cx_px=float(std[2]),
        std_cy_px=float(std[3]),
        coverage=coverage,
        coverage_hint=coverage_hint(coverage),
        std_distortion=std[4:9].copy(),
        distortion_std_px=lens_px,
        covariance=cov,
        warnings=tuple(warnings),
    )


def view_errors(
    camera: CameraModel,
    image_points: Sequence[np.ndarray],
    object_points: Sequence[np.ndarray],
    poses: Sequence[RigidTransform | None],
) -> list[np.ndarray]:
    """Per-corner reprojection errors of each view.

    Parameters
    ----------
    camera : CameraModel
        The camera to project with.
    image_points : sequence of V arrays, each (K_i, 2)
        Measured corners, pixels.
    object_points : sequence of V arrays, each (K_i, 3)
        Board points, millimetres.
    poses : sequence of V (RigidTransform or None)
        Board-to-camera pose of each view.

    Returns
    -------
    list of V arrays, each (K_i,)
        Distance between measured and projected corner, pixels; all NaN for a
        view whose pose is None.
    """
    if not (len(image_points) == len(object_points) == len(poses)):
        raise ValueError("image_points, object_points and poses must have the same length")
    out = []
    for n, (img, obj, pose) in enumerate(zip(image_points, object_points, poses, strict=True)):
        img, obj = _as_view(img, obj, n)
        if pose is None:
            out.append(np.full(img.shape[0], np.nan))
            continue
        projected = camera.project(pose.apply(obj)) if len(obj) else np.zeros((0, 2))
        out.append(np.linalg.norm(projected - img, axis=1))
    return out


def coverage_grid(
    image_points: Sequence[np.ndarray], image_size: tuple[int, int], grid: tuple[int, int] = (4, 3)
) -> np.ndarray:
    """Count corners in each cell of a grid laid over the image.

    Parameters
    ----------
    image_points : sequence of arrays, each (K_i, 2)
        Corner pixels of each view (``(K_i, 1, 2)`` is accepted too).
    image_size : (int, int)
        Image ``(width, height)``, pixels.
    grid : (int, int)
        ``(gx, gy)`` cells across and down.

    Returns
    -------
    (gy, gx) int array
        Corner counts; row 0 is the top of the image, column 0 its left.
        Corners outside the image are not counted.
    """
    gx, gy = (int(g) for g in grid)
    if gx < 1 or gy < 1:
        raise ValueError(f"grid must have at least one cell each way, got {grid}")
    w, h = (float(s) for s in image_size)
    counts = np.zeros((gy, gx), dtype=np.int64)
    for pts in image_points:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        # The image spans [-0.5, size - 0.5] with pixel centres at integers.
        u, v = p[:, 0] + 0.5, p[:, 1] + 0.5
        inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        col = np.minimum((u[inside] / w * gx).astype(np.int64), gx - 1)
        row = np.minimum((v[inside] / h * gy).astype(np.int64), gy - 1)
        np.add.at(counts, (row, col), 1)
    return counts


def _cell_name(row: int, col: int, gy: int, gx: int) -> str:
    r = _ROW_NAMES[gy][row] if gy in _ROW_NAMES else f"row {row + 1}"
    c = _COL_NAMES[gx][col] if gx in _COL_NAMES else f"column {col + 1}"
    parts = [s for s in (r, c) if s]
    if not parts:
        return "the image"
    # "top-left" for named cells; "row 4 left" once a number is involved.
    named = gy in _ROW_NAMES and gx in _COL_NAMES
    return ("-" if named else " ").join(parts)


def coverage_hint(coverage: np.ndarray) -> str:
    """A line telling the user where the image still lacks corners.

    Parameters
    ----------
    coverage : (gy, gx) int array
        Counts from `coverage_grid`.

    Returns
    -------
    str
        ``""`` when every cell has a corner, else e.g.
        ``"no corners yet in: top-left, bottom-right (hold the board there)"``.
        Rows are named top/middle/bottom and columns
        left/centre-left/centre-right/right for the default 4 x 3 grid (other
        sizes up to 3 rows and 4 columns get similar names, larger ones numbers).
    """
    cov = np.asarray(coverage)
    if cov.ndim != 2:
        raise ValueError(f"coverage must be a (gy, gx) array, got shape {cov.shape}")
    gy, gx = cov.shape
    empty = [_cell_name(r, c, gy, gx) for r in range(gy) for c in range(gx) if cov[r, c] <= 0]
    if not empty:
        return ""
    return f"no corners yet in: {', '.join(empty)} (hold the board there)"
