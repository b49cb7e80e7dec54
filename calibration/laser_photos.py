"""A laser plane from photographs of the board with the stripe on it (single frames).

For rigs that give no laser-off frame: each photograph shows the printed board
somewhere in the laser's fan, the stripe across it.  Per photograph the board's
corners give its pose (:func:`calibration.turntable.solve_board_pose`, from the
camera intrinsics); the stripe is found by its colour
(:func:`scanner.processing.laser_colour.extract_line_colour`) inside the
board's quadrilateral only (the rest of the frame is masked: a stripe on the
table or the wall is another plane); its pixels are intersected with the board
plane (:func:`calibration.laser_plane.board_points`, kept inside the printed
pattern, half a square in from its edge).  The points of every photograph are
then fitted with one plane (:func:`calibration.laser_plane.fit_plane`: RANSAC,
then least squares on the inliers).

Uncertainty: the pose of each photograph's board, not the stripe noise, is the
main error, and it is shared by all the points of that photograph; so the
standard deviations of the plane come from a jackknife over the photographs
(each left out in turn, the other photographs' inliers refitted by least
squares), which, unlike the scatter of the points, counts the pose errors.

The plane is ``normal . p = distance`` in the camera frame, mm, its normal
turned so that ``distance >= 0`` (the camera centre is on the plane's negative
side).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.board import BoardSpec
from calibration.laser_plane import PlaneFit, board_points, fit_plane
from calibration.turntable import solve_board_pose
from scanner.errors import CalibrationError
from scanner.processing.geometry import CameraModel, Plane
from scanner.processing.laser_colour import ColourParams, extract_line_colour

__all__ = ["LaserPhotoFit", "PhotoResult", "fit_laser_photos", "photo_points"]


@dataclass(frozen=True)
class PhotoResult:
    """One photograph's part in the fit.

    Attributes
    ----------
    name : str
        Its name (file name).
    points : (N, 3) array
        Stripe points on the board, camera frame, mm (empty when rejected).
    reason : str
        Why it was not used; empty when it was.
    """

    name: str
    points: np.ndarray
    reason: str = ""

    @property
    def used(self) -> bool:
        """True when the photograph gave points."""
        return not self.reason


@dataclass(frozen=True)
class LaserPhotoFit:
    """A laser plane fitted to board photographs.

    Attributes
    ----------
    plane : Plane
        ``normal . p = distance``, camera frame, mm, ``distance >= 0``.
    rms_mm : float
        RMS distance of the inliers from the plane, mm.
    points : int
        Inlier points used in the final fit.
    outliers : int
        Points left out by the robust fit.
    photos : tuple of PhotoResult
        Every photograph, used or not (with the reason).
    normal_std_deg : float
        Jackknife standard deviation of the normal's direction, degrees (NaN
        with fewer than 3 photographs used).
    distance_std_mm : float
        Jackknife standard deviation of ``distance``, mm (NaN likewise).
    param_std : (4,) array
        Jackknife standard deviation of ``(a, b, c, d)`` = ``(normal, distance)``.
    """

    plane: Plane
    rms_mm: float
    points: int
    outliers: int
    photos: tuple[PhotoResult, ...]
    normal_std_deg: float = float("nan")
    distance_std_mm: float = float("nan")
    param_std: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))

    @property
    def used(self) -> list[str]:
        """Names of the photographs that gave points."""
        return [p.name for p in self.photos if p.used]

    @property
    def rejected(self) -> list[tuple[str, str]]:
        """``(name, reason)`` of the photographs left out."""
        return [(p.name, p.reason) for p in self.photos if not p.used]


def _pattern_quad(spec: BoardSpec, camera: CameraModel, pose) -> np.ndarray:
    """The printed pattern's outline (4, 2) in the image, pixels (distorted)."""
    x0, y0, x1, y1 = spec.extent_mm()
    corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    return camera.project(pose.apply(corners))


def photo_points(image: np.ndarray, spec: BoardSpec, camera: CameraModel, colour: str,
                 params: ColourParams | None = None, name: str = "photo") -> PhotoResult:
    """The stripe points of one board photograph, on the board, camera frame.

    Parameters
    ----------
    image : (H, W, 3) uint8 or uint16 array
        BGR photograph, stripe on.
    spec : BoardSpec
        The printed board.
    camera : CameraModel
        Intrinsics (the photograph's size).
    colour : {"red", "green", "blue"}
        The laser's colour.
    params : ColourParams or None
        Stripe extraction settings (default: :class:`ColourParams`).
    name : str
        For the messages.

    Returns
    -------
    PhotoResult
        Points (N, 3) mm, or a reason.
    """
    if image.shape[1] != camera.width or image.shape[0] != camera.height:
        return PhotoResult(name, np.zeros((0, 3)),
                           f"{image.shape[1]}x{image.shape[0]}, the intrinsics are for "
                           f"{camera.width}x{camera.height}")
    det = spec.detect(image)
    if not det.ok:
        why = det.reason or "too few corners"
        return PhotoResult(name, np.zeros((0, 3)), f"board not found: {why}")
    try:
        pose = solve_board_pose(camera, det.image_points, det.object_points)
    except CalibrationError as exc:
        return PhotoResult(name, np.zeros((0, 3)), str(exc))
    quad = _pattern_quad(spec, camera, pose)
    if not np.all(np.isfinite(quad)):
        return PhotoResult(name, np.zeros((0, 3)), "the board's outline is not in front of the "
                                                   "camera")
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.rint(quad).astype(np.int32), 1)
    masked = np.where(mask[..., None] > 0, image, 0).astype(image.dtype)
    line = extract_line_colour(masked, colour, None, params or ColourParams())
    if len(line) == 0:
        return PhotoResult(name, np.zeros((0, 3)), f"no stripe on the board: {line.reason}")
    # Half a square in from the pattern's edge: the stripe's profile is cut there.
    x0, y0, x1, y1 = spec.extent_mm()
    inset = 0.5 * spec.square_mm
    pts, _ = board_points(line.pixels, camera, pose, (x0 + inset, y0 + inset, x1 - inset,
                                                      y1 - inset))
    if len(pts) < 10:
        return PhotoResult(name, np.zeros((0, 3)), f"only {len(pts)} stripe points on the "
                                                   "printed pattern")
    return PhotoResult(name, pts)


def _oriented(plane: Plane) -> Plane:
    """The same plane with ``distance >= 0``."""
    return plane if plane.distance >= 0 else Plane(-plane.normal, -plane.distance)


def _jackknife(groups: list[np.ndarray],
               plane: Plane) -> tuple[float, float, np.ndarray]:
    """Std of the normal (degrees), the distance (mm) and (a, b, c, d): leave one photo out."""
    if len(groups) < 3:
        return float("nan"), float("nan"), np.full(4, np.nan)
    params = []
    for i in range(len(groups)):
        pts = np.concatenate(groups[:i] + groups[i + 1:])
        centre = pts.mean(axis=0)
        _, s, vt = np.linalg.svd(pts - centre, full_matrices=False)
        if s[1] < 1e-6 * max(s[0], 1e-12):
            return float("nan"), float("nan"), np.full(4, np.nan)  # the rest lie on one line
        n = vt[2] if vt[2] @ plane.normal >= 0 else -vt[2]
        params.append(np.r_[n, n @ centre])
    p = np.asarray(params)
    k = len(p)
    # Jackknife variance: (k - 1) / k times the sum of squares about the mean.
    var = (k - 1) / k * ((p - p.mean(axis=0)) ** 2).sum(axis=0)
    mean_n = p[:, :3].mean(axis=0)
    mean_n /= np.linalg.norm(mean_n)
    ang = np.arccos(np.clip(p[:, :3] @ mean_n, -1.0, 1.0))
    ang_std = np.degrees(np.sqrt((k - 1) / k * (ang ** 2).sum()))
    return float(ang_std), float(np.sqrt(var[3])), np.sqrt(var)


def fit_laser_photos(photos: Sequence[tuple[str, np.ndarray]], spec: BoardSpec,
                     camera: CameraModel, colour: str, *, params: ColourParams | None = None,
                     threshold_mm: float = 1.0, seed: int = 0) -> LaserPhotoFit:
    """Fit a laser plane to board photographs with the stripe on.

    Parameters
    ----------
    photos : sequence of (name, image)
        The photographs, (H, W, 3) BGR uint8 or uint16 each.
    spec : BoardSpec
        The printed board.
    camera : CameraModel
        Intrinsics and distortion.
    colour : {"red", "green", "blue"}
        The laser's colour.
    params : ColourParams or None
        Stripe extraction settings.
    threshold_mm : float
        RANSAC inlier distance, mm.
    seed : int
        Seed of RANSAC.

    Returns
    -------
    LaserPhotoFit

    Raises
    ------
    CalibrationError
        When fewer than 2 photographs give points, or the points fix no plane
        (the message says which photographs failed and why).
    """
    results = [photo_points(img, spec, camera, colour, params, name) for name, img in photos]
    used = [r for r in results if r.used]
    if len(used) < 2:
        bad = [f"{r.name}: {r.reason}" for r in results if not r.used]
        why = "; ".join(bad[:2]) + (f"; and {len(bad) - 2} more" if len(bad) > 2 else "")
        raise CalibrationError(f"a laser plane needs at least 2 board photographs with the stripe "
                               f"on the board; {len(used)} of {len(results)} usable ({why})")
    pts = np.concatenate([r.points for r in used])
    rng = np.random.default_rng(seed)
    fit: PlaneFit = fit_plane(pts, threshold_mm=threshold_mm, rng=rng)
    if not fit.ok:
        raise CalibrationError(f"laser plane from {len(used)} photographs: {fit.reason} (turn "
                               "or move the board between photographs)")
    plane = _oriented(fit.plane)
    # The inliers of each photograph, for the bootstrap over photographs.
    groups, start = [], 0
    for r in used:
        sel = fit.inliers[start:start + len(r.points)]
        start += len(r.points)
        if sel.any():
            groups.append(r.points[sel])
    ang, dist, pstd = _jackknife(groups, plane)
    n_in = int(fit.inliers.sum())
    return LaserPhotoFit(plane, fit.rms_mm, n_in, int(len(pts) - n_in), tuple(results),
                         ang, dist, pstd)
