"""Measuring board corners in an image: subpixel refinement and chessboard labelling.

The functions work on plain arrays (a grey uint8 image, corner positions in
pixels, board positions in mm), so they know nothing of board specs:
:meth:`calibration.board.BoardSpec.detect` finds a board with OpenCV and then
measures its corners here.  Pixels follow OpenCV (the centre of pixel (0, 0)
is (0, 0)); board positions are in the board frame of :mod:`calibration.board`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["chessboard_colour_score", "homography_rms", "refine_corners", "signed_area",
           "subpix_adaptive"]

def chessboard_colour_score(grey: np.ndarray, obj: np.ndarray, pts: np.ndarray, rows: int,
                            cols: int, square_mm: float) -> float:
    """Agreement of the image with the square colours a labelling of the corners predicts.

    Every visible square votes, sampled at 3 x 3 points in its middle half
    through the object-to-image homography; the square diagonally outside
    corner 0 is black (the chessboard frame of :mod:`calibration.board`).

    Parameters
    ----------
    grey : (H, W) uint8 array
    obj : (rows * cols, 2) float array
        Board positions of the inner corners, mm, corner id order.
    pts : (rows * cols, 2) float array
        The corners in the image, pixels, in the labelling to score.
    rows, cols : int
        Inner corners down and across.
    square_mm : float
        Square size, mm.

    Returns
    -------
    float
        Positive when the squares that should be black are darker than those
        that should be white (the labelling is right), negative when it is
        turned by 180 degrees; 0 when no square is visible or no homography fits.
    """
    H, _ = cv2.findHomography(obj, pts, 0)
    if H is None:
        return 0.0
    s = square_mm
    i, j = np.mgrid[0 : rows + 1, 0 : cols + 1]
    off = np.array([-0.25, 0.0, 0.25]) * s
    ox, oy = np.meshgrid(off, off)
    bx = ((j - 0.5) * s)[..., None] + ox.ravel()  # (rows+1, cols+1, 9) mm
    by = ((i - 0.5) * s)[..., None] + oy.ravel()
    board = np.stack([bx, by], axis=-1).reshape(-1, 1, 2)
    img = cv2.perspectiveTransform(board, H).reshape((*bx.shape, 2)).astype(np.float32)
    h, w = grey.shape
    u, v = img[..., 0], img[..., 1]
    visible = ((u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).all(axis=-1)
    level = cv2.remap(
        grey,
        np.ascontiguousarray(u.reshape(1, -1)),
        np.ascontiguousarray(v.reshape(1, -1)),
        cv2.INTER_LINEAR,
    )
    level = level.reshape(u.shape).astype(np.float64).mean(axis=-1)
    if not visible.any():
        return 0.0
    sign = np.where((i + j) % 2 == 0, -1.0, 1.0)  # black expected -> -1
    centred = level[visible] - level[visible].mean()
    return float((centred * sign[visible]).sum())


def homography_rms(obj: np.ndarray, img: np.ndarray) -> float:
    """How well one homography maps board points onto image points.

    Parameters
    ----------
    obj : (N, 2) float array
        Board positions, mm.
    img : (N, 2) float array
        Image positions, pixels.

    Returns
    -------
    float
        RMS residual of the least-squares homography, pixels; ``inf`` when
        none fits.
    """
    H, _ = cv2.findHomography(obj, img, 0)
    if H is None:
        return math.inf
    proj = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))


def signed_area(quad: np.ndarray) -> float:
    """Signed area of a quadrilateral (the shoelace formula).

    Parameters
    ----------
    quad : (4, 2) float array
        Corners in order, pixels.

    Returns
    -------
    float
        Square pixels; positive when the corners run clockwise on screen (y down).
    """
    x, y = quad[:, 0], quad[:, 1]
    return float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _neighbour_spacing(pts: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """(N,) distance in pixels from each grid corner to its nearest grid neighbour."""
    g = pts.reshape(*grid_shape, 2)
    d = np.full(grid_shape, np.inf)
    dx = np.linalg.norm(np.diff(g, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(g, axis=0), axis=2)
    d[:, :-1] = np.minimum(d[:, :-1], dx)
    d[:, 1:] = np.minimum(d[:, 1:], dx)
    d[:-1] = np.minimum(d[:-1], dy)
    d[1:] = np.minimum(d[1:], dy)
    return d.ravel()


def subpix_adaptive(grey: np.ndarray, pts: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """cornerSubPix with a half-window of half the local corner spacing.

    A fixed window either wastes precision on big squares or, on small ones, reaches
    the next corner's edges and drags the corner by pixels.  Half the spacing keeps
    even the window's diagonal (0.71 spacing) clear of them.

    Parameters
    ----------
    grey : (H, W) uint8 array
    pts : (N, 2) float array
        First estimates of a full grid of corners, pixels, row-major.
    grid_shape : (int, int)
        ``(rows, cols)`` of the grid, ``rows * cols == N``.

    Returns
    -------
    (N, 2) float64 array
        Refined corners, pixels; a corner that moved by more than a quarter
        of its spacing (its window caught a foreign edge) keeps its estimate.
    """
    spacing = _neighbour_spacing(pts, grid_shape)
    half = np.clip((0.5 * spacing).astype(int), 2, 25)
    start = pts.astype(np.float32).reshape(-1, 1, 2)
    out = start.copy()
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for w in np.unique(half):
        sel = half == w
        out[sel] = cv2.cornerSubPix(grey, start[sel].copy(), (int(w), int(w)), (-1, -1), criteria)
    out = out.reshape(-1, 2).astype(np.float64)
    # A corner that ran off (a window on a foreign edge) keeps its first estimate.
    moved = np.linalg.norm(out - pts, axis=1) > 0.25 * spacing
    out[moved] = pts[moved]
    return out


class _Gradients:
    """Image gradients (grey levels per pixel) after a Gaussian pre-blur, made on demand.

    Sobel gradients of sharp edges are undersampled: cornerSubPix-style solutions
    then lean towards or away from pixel centres by up to 0.04 px depending on the
    corner's sub-pixel phase.  A pre-blur of about 1 px removes most of that (measured
    RMS 0.040 -> 0.023 px on a frontal chessboard view) but also spreads the ChArUco
    markers' edges towards the corner, so the blur used is chosen per corner.
    """

    LEVELS = (0.0, 0.5, 1.0)  # pre-blur sigmas, pixels

    def __init__(self, grey: np.ndarray) -> None:
        self._grey = grey.astype(np.float32)
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.shape = grey.shape

    def at(self, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """(gx, gy), each (H, W) float32, for the largest level not above ``sigma``."""
        level = max(lv for lv in self.LEVELS if lv <= max(sigma, 0.0))
        if level not in self._cache:
            f = cv2.GaussianBlur(self._grey, (0, 0), level) if level else self._grey
            self._cache[level] = (
                cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
                cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3) / 8.0,
            )
        return self._cache[level]


def _local_homography(obj: np.ndarray, pts: np.ndarray, k: int, square: float) -> np.ndarray | None:
    """Homography from board mm relative to corner k to pixels, fitted to its neighbours.

    Local (corners within one square, else two) so that lens distortion barely matters.
    """
    for radius in (1.01 * square, 2.01 * square):
        near = np.abs(obj - obj[k]).max(axis=1) <= radius
        if near.sum() >= 5:  # one more than the minimum, to stay off degenerate fits
            H, _ = cv2.findHomography(obj[near] - obj[k], pts[near], 0)
            if H is not None and abs(H[2, 2]) > 1e-12:
                return H / H[2, 2]
    return None


def refine_corners(
    grey: np.ndarray,
    obj: np.ndarray,
    pts: np.ndarray,
    square_mm: float,
    arm_mm: float | None = None,
    tau_px: float | None = None,
    rounds: int = 1,
) -> np.ndarray:
    """Refine X-corners with the cornerSubPix condition in a window that follows the board.

    At the true corner p every edge pixel q through it has its gradient g orthogonal to
    q - p, so p solves ``sum w g g^T (q - p) = 0``.  Unlike cornerSubPix, the window
    here is a square of the board (not of the image) around the corner, mapped through
    a local homography, so a tilted board uses all of its corner's edges and none of
    its neighbours'.  For ChArUco, ``arm_mm`` keeps only the cross of strips along the
    corner's two edges (the markers lie outside them) and ``tau_px`` down-weights
    pixels whose gradient does not point at the corner (marker edges blurred into the
    strips).

    Parameters
    ----------
    grey : numpy.ndarray
        (H, W) uint8 image.
    obj : numpy.ndarray
        (N, 2) board positions of the corners, mm.
    pts : numpy.ndarray
        (N, 2) first estimates of the corners, pixels.
    square_mm : float
        Square size, mm.
    arm_mm : float, optional
        Half-width of the strips along the edges, mm; None uses the whole window.
    tau_px : float, optional
        Scale, pixels, of the down-weighting of off-corner gradients; None for none.
    rounds : int
        Times to refine, each with homographies fitted to the last round's corners.

    Returns
    -------
    numpy.ndarray
        (N, 2) refined corners, pixels.  A corner that cannot be refined (too few
        neighbours, strips too thin, a degenerate or far-off solution) keeps its estimate.
    """
    grads = _Gradients(grey)
    for _ in range(rounds):
        pts = np.array(
            [_refine_one(grads, obj, pts, k, square_mm, arm_mm, tau_px) for k in range(len(pts))]
        ).reshape(-1, 2)
    return pts


# Window limits, pixels.  The window's edges stay _WINDOW_CLEARANCE_PX clear of the
# neighbouring corners' edges (their blur); ChArUco strips stay _STRIP_CLEARANCE_PX
# clear of the markers; and the window reaches at most _WINDOW_MAX_PX from the corner,
# because lens distortion bends the edges: with k1 = -0.3 a 0.8-square window on big
# squares measured 0.05 px RMS, capped at 20 px 0.01-0.018 px (and no worse without
# distortion).
_WINDOW_CLEARANCE_PX = 4.0
_STRIP_CLEARANCE_PX = 1.0
_WINDOW_MAX_PX = 20.0


def _refine_one(
    grads: _Gradients,
    obj: np.ndarray,
    pts: np.ndarray,
    k: int,
    square: float,
    arm_mm: float | None,
    tau_px: float | None,
) -> np.ndarray:
    start = pts[k]
    H = _local_homography(obj, pts, k, square)
    if H is None:
        return start
    # Jacobian d(pixel)/d(mm) at the corner; its smaller singular value is the scale
    # along the most foreshortened direction, px/mm.
    w0 = H[:, 2]
    J = (H[:2, :2] * w0[2] - np.outer(w0[:2], H[2, :2])) / w0[2] ** 2
    scale = float(np.linalg.svd(J, compute_uv=False)[-1])
    if not scale > 0:
        return start
    half = min(0.8 * square, square - _WINDOW_CLEARANCE_PX / scale, _WINDOW_MAX_PX / scale)
    arm = math.inf
    if arm_mm is not None:
        # Keep the strips clear of the markers, but no thinner than 1 px; down-weighting
        # (tau_px) must then reject the marker edges' blur.
        arm = max(arm_mm - _STRIP_CLEARANCE_PX / scale, min(arm_mm, 1.0 / scale))
    if half * scale < 2.0 or arm * scale < 0.75:
        return start  # too small in the image to improve on the estimate
    box = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    box_px = cv2.perspectiveTransform(box.reshape(-1, 1, 2), H).reshape(-1, 2)
    h, w = grads.shape
    if arm_mm is None:
        gx, gy = grads.at(1.0)
    else:
        # Pre-blur only where the gap between square edge and marker leaves room
        # for it: none below 2 px, 1 px from 4 px up (measured best of a few rules).
        gx, gy = grads.at(min(1.0, (arm_mm * scale - 2.0) / 2.0))
    u0, v0 = np.maximum(np.floor(box_px.min(axis=0)).astype(int), 1)
    u1, v1 = np.minimum(np.ceil(box_px.max(axis=0)).astype(int), [w - 2, h - 2])
    if u1 - u0 < 2 or v1 - v0 < 2:
        return start
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    q = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
    b = cv2.perspectiveTransform(q.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
    ax, ay = np.abs(b[:, 0]), np.abs(b[:, 1])
    keep = (ax < half) & (ay < half) & (np.minimum(ax, ay) < arm)
    if keep.sum() < 8:
        return start
    # A taper to zero at the window's edge, so pixels entering or leaving it as the
    # estimate moves do not make the solution jump.
    weight = ((1 - (ax / half) ** 2) * (1 - (ay / half) ** 2))[keep]
    q = q[keep]
    g1 = gx[vv, uu].ravel()[keep].astype(np.float64)
    g2 = gy[vv, uu].ravel()[keep].astype(np.float64)
    norm = np.hypot(g1, g2) + 1e-9
    p = start.copy()
    for _ in range(3 if tau_px else 1):
        wt = weight
        if tau_px:
            off = (g1 * (q[:, 0] - p[0]) + g2 * (q[:, 1] - p[1])) / norm  # px off the corner
            wt = weight * np.exp(-((off / tau_px) ** 2))
        a11, a12, a22 = (wt * g1 * g1).sum(), (wt * g1 * g2).sum(), (wt * g2 * g2).sum()
        A = np.array([[a11, a12], [a12, a22]])
        if not np.isfinite(A).all() or np.linalg.cond(A) > 1e4:
            return start  # edges in one direction only: the corner is not pinned down
        rhs = np.array(
            [
                (wt * (g1 * g1 * q[:, 0] + g1 * g2 * q[:, 1])).sum(),
                (wt * (g1 * g2 * q[:, 0] + g2 * g2 * q[:, 1])).sum(),
            ]
        )
        p = np.linalg.solve(A, rhs)
    # Further than a strip's width (ChArUco) or a quarter square away is not a refinement.
    limit = 0.25 * square * scale if arm_mm is None else max(1.0, arm * scale)
    return p if np.hypot(*(p - start)) <= limit else start
