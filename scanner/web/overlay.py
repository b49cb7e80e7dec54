"""What the live camera view draws over the picture: stripes, saturation, working volume,
the calibration board.  Pure functions on arrays; the live loop calls them per frame."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from scanner.io.calibration_file import Calibration
    from scanner.web.plugins import BoardSeen

__all__ = ["LASER_COLOURS", "draw_overlay", "encode_jpeg", "hex_colour", "saturated_mask",
           "volume_outline"]

#: Overlay colours of the lasers in order (BGR): red, green, blue, orange.  Real lasers
#: are often all red; the overlay tells them apart.
LASER_COLOURS: tuple[tuple[int, int, int], ...] = ((48, 59, 255), (89, 199, 52),
                                                   (255, 132, 10), (10, 159, 255))
SATURATED_BGR = (255, 0, 255)
VOLUME_BGR = (255, 255, 0)


def hex_colour(bgr: Sequence[int]) -> str:
    """``#rrggbb`` of a BGR colour (for the page)."""
    b, g, r = (int(c) for c in bgr)
    return f"#{r:02x}{g:02x}{b:02x}"


def saturated_mask(image: np.ndarray, level: int = 255) -> np.ndarray:
    """Pixels where any channel reaches ``level``.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8 array
    level : int
        8-bit level counted as saturated.

    Returns
    -------
    (H, W) bool array
    """
    if image.ndim == 3:
        b, g, r = cv2.split(image)  # cv2's max is ~8x numpy's max over the channel axis
        return cv2.max(cv2.max(b, g), r) >= level
    return image >= level


def volume_outline(calibration: Calibration, radius_mm: float, height_mm: float, *,
                   n: int = 96) -> list[np.ndarray]:
    """The working volume (a cylinder on the table) as image polylines.

    Parameters
    ----------
    calibration : Calibration
        Camera model and turntable pose.
    radius_mm, height_mm : float
        The cylinder: points farther from the axis or higher are dropped by a scan.
    n : int
        Points per circle.

    Returns
    -------
    list of (M, 2) float arrays
        Pixel polylines: the table disc's rim, the top rim and the two silhouette
        edges; parts behind the camera are left out.
    """
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    rims = []
    for z in (0.0, height_mm):
        rims.append(np.column_stack([radius_mm * np.cos(a), radius_mm * np.sin(a),
                                     np.full_like(a, z)]))
    # Vertical edges at the rim points farthest left and right as the camera sees them.
    cam = calibration.camera_center_table
    side = np.arctan2(cam[1], cam[0]) + np.pi / 2
    edges = [np.array([[radius_mm * np.cos(s), radius_mm * np.sin(s), 0.0],
                       [radius_mm * np.cos(s), radius_mm * np.sin(s), height_mm]])
             for s in (side, side + np.pi)]
    lines = []
    for pts in [*rims, *edges]:
        in_cam = calibration.table_to_camera.apply(pts)
        if np.any(in_cam[:, 2] <= 1.0):
            continue
        lines.append(calibration.camera.project(in_cam))
    return lines


def draw_overlay(image: np.ndarray, *,
                 stripes: Mapping[str, tuple[np.ndarray, tuple]] | None = None,
                 saturated: np.ndarray | None = None,
                 volume: Sequence[np.ndarray] = (),
                 board: BoardSeen | None = None) -> np.ndarray:
    """The picture with the overlays drawn in (a copy).

    Parameters
    ----------
    image : (H, W, 3) uint8 array
        BGR frame.
    stripes : mapping
        Laser name -> ((N, 2) stripe centres, pixels; BGR colour).
    saturated : (H, W) bool array or None
        Saturated pixels, painted magenta.
    volume : sequence of (M, 2) arrays
        Working-volume polylines, pixels.
    board : BoardSeen or None
        Board corners (green when found, orange when partial) or the reason as text.

    Returns
    -------
    (H, W, 3) uint8 array
    """
    out = image.copy()
    if saturated is not None and saturated.any():
        out[saturated] = SATURATED_BGR
    for line in volume:
        pts = np.round(line).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, VOLUME_BGR, 1, cv2.LINE_AA)
    h, w = out.shape[:2]
    for pixels, colour in (stripes or {}).values():
        if len(pixels) == 0:
            continue
        uv = np.round(pixels).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        uv = uv[ok]
        # Two pixels wide, so that a stripe centre shows at 640 px and above.
        out[uv[:, 1], uv[:, 0]] = colour
        out[uv[:, 1], np.minimum(uv[:, 0] + 1, w - 1)] = colour
    if board is not None:
        colour = (0, 200, 0) if board.found else (0, 140, 255)
        for u, v in np.asarray(board.corners, float).reshape(-1, 2):
            cv2.circle(out, (round(u), round(v)), 3, colour, 1, cv2.LINE_AA)
        if board.found and len(board.corners) > 1:
            pts = np.round(board.corners).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [pts], False, colour, 1, cv2.LINE_AA)
        text = "board found" if board.found else f"board not found: {board.reason}"
        scale = max(0.5, w / 1280)
        cv2.putText(out, text, (10, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (10, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    colour, 1, cv2.LINE_AA)
    return out


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """JPEG bytes of a BGR frame."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # cv2 fails only for an empty or odd image
        raise ValueError(f"cannot encode a {image.shape} frame as JPEG")
    return buf.tobytes()
