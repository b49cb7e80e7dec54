"""How flat a reconstructed calibration board is: a check of a calibration on its own data.

A board is flat, so the points triangulated on it should lie on a plane; their
spread about the best plane measures the whole chain (decoding, the
calibration, triangulation) without any reference geometry.  As a fraction of
the board's size it reads the same in millimetres and in board squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Flatness", "board_flatness"]


@dataclass(frozen=True)
class Flatness:
    """Points of the board against their best-fitting plane.

    Attributes
    ----------
    rms : float
        RMS distance from the plane, in the points' units.
    p95 : float
        95th percentile of the distance.
    board_size : float
        Diagonal of the board's corner grid, in the points' units.
    n_points : int
        Points inside the board's corners.
    normal : (3,) array
        Unit normal of the plane.
    """

    rms: float
    p95: float
    board_size: float
    n_points: int
    normal: np.ndarray

    @property
    def relative(self) -> float:
        """``rms / board_size``."""
        return self.rms / self.board_size if self.board_size > 0 else float("nan")


def board_flatness(pixels: np.ndarray, points: np.ndarray, corners_px: np.ndarray,
                   corners_board: np.ndarray, *, margin: float = 0.0) -> Flatness:
    """Fit a plane to the points seen inside the board's outer corners.

    Parameters
    ----------
    pixels : (N, 2) array
        Camera pixel ``(u, v)`` of each point.
    points : (N, 3) array
        The triangulated points.
    corners_px : (K, 2) array
        The board's corners in the camera image, camera pixels.
    corners_board : (K, 3) array
        The same corners on the board (``z = 0``), in the points' units: gives
        the board's size.
    margin : float
        Shrink the corners' convex hull by this many camera pixels (0: the hull).

    Returns
    -------
    Flatness

    Raises
    ------
    ValueError
        On wrong shapes or fewer than 3 points inside the board.
    """
    pixels = np.asarray(pixels, np.float64)
    points = np.asarray(points, np.float64)
    corners_px = np.asarray(corners_px, np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2 or points.shape != (len(pixels), 3):
        raise ValueError(f"pixels (N, 2) and points (N, 3) expected, got {pixels.shape} and "
                         f"{points.shape}")
    if corners_px.ndim != 2 or corners_px.shape[1] != 2 or len(corners_px) < 3:
        raise ValueError(f"corners_px must be (K >= 3, 2), got {corners_px.shape}")
    hull = cv2.convexHull(corners_px.astype(np.float32)).reshape(-1, 2)
    w = int(max(pixels[:, 0].max(initial=0), hull[:, 0].max())) + 2
    h = int(max(pixels[:, 1].max(initial=0), hull[:, 1].max())) + 2
    region = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(region, np.rint(hull).astype(np.int32), 1)
    if margin > 0:
        size = 2 * int(np.ceil(margin)) + 1
        region = cv2.erode(region, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    iu = np.clip(np.rint(pixels[:, 0]).astype(int), 0, w - 1)
    iv = np.clip(np.rint(pixels[:, 1]).astype(int), 0, h - 1)
    inside = region[iv, iu] > 0
    p = points[inside]
    if len(p) < 3:
        raise ValueError(f"only {len(p)} points inside the board's corners")
    centre = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - centre, full_matrices=False)
    normal = vt[2]
    d = np.abs((p - centre) @ normal)
    cb = np.asarray(corners_board, np.float64)
    size = float(np.linalg.norm(cb.max(axis=0) - cb.min(axis=0)))
    return Flatness(float(np.sqrt(np.mean(d ** 2))), float(np.percentile(d, 95)), size,
                    len(p), normal)

