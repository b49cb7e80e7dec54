"""Drawing a board's printed face: the texels of chessboard and ChArUco patterns.

:meth:`calibration.board.BoardSpec.pattern_image` chooses the texel grid;
these functions give the colour of the board at each texel centre, in the
board frame of :mod:`calibration.board` (mm, x along the columns, y down the
rows), so edges are pixel-exact at any scale.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["MARKER_BORDER_BITS", "charuco_texels", "chessboard_texels"]

MARKER_BORDER_BITS = 1
"""Bits of black border around each ArUco marker's code (OpenCV's default)."""


def chessboard_texels(x: np.ndarray, y: np.ndarray, cols: int, rows: int,
                      square_mm: float) -> np.ndarray:
    """A chessboard of ``cols`` x ``rows`` inner corners sampled at a grid of points.

    Parameters
    ----------
    x : (W,) float array
        Board x of each texel column's centre, mm.
    y : (H,) float array
        Board y of each texel row's centre, mm.
    cols, rows : int
        Inner corners across and down.
    square_mm : float
        Square size, mm.

    Returns
    -------
    (H, W) uint8 array
        0 on black squares, 255 on white squares and outside the board.
    """
    s = square_mm
    j = np.floor(x / s).astype(np.int64) + 1  # square column index, 0 .. cols
    i = np.floor(y / s).astype(np.int64) + 1
    inside = ((i >= 0) & (i <= rows))[:, None] & ((j >= 0) & (j <= cols))[None, :]
    black = inside & ((i[:, None] + j[None, :]) % 2 == 0)
    return np.where(black, 0, 255).astype(np.uint8)


def charuco_texels(x: np.ndarray, y: np.ndarray, board: cv2.aruco.CharucoBoard, cols: int,
                   rows: int, square_mm: float, marker_mm: float) -> np.ndarray:
    """A ChArUco board (OpenCV's layout and frame) sampled at a grid of points.

    Parameters
    ----------
    x : (W,) float array
        Board x of each texel column's centre, mm.
    y : (H,) float array
        Board y of each texel row's centre, mm.
    board : cv2.aruco.CharucoBoard
        The OpenCV board of the spec: its markers, their ids and dictionary.
    cols, rows : int
        Squares across and down.
    square_mm, marker_mm : float
        Square and marker size (black border included), mm.

    Returns
    -------
    (H, W) uint8 array
        0 black, 255 white (white outside the board).
    """
    s = square_mm
    corners = np.asarray(board.getObjPoints(), np.float64)  # (M, 4, 3), y down
    ids = np.asarray(board.getIds()).ravel()
    dictionary = board.getDictionary()
    cells = dictionary.markerSize + 2 * MARKER_BORDER_BITS
    bits = np.stack(
        [
            dictionary.generateImageMarker(int(k), cells, borderBits=MARKER_BORDER_BITS)
            for k in ids
        ]
    )  # (M, cells, cells): one texel per bit, row 0 at the marker's top
    # Which marker sits in each square: derived from OpenCV's layout rather than
    # assumed, so the legacy/new pattern conventions cannot get out of step.
    owner = np.full((rows, cols), -1, np.int64)
    centres = corners.mean(axis=1)
    owner[(centres[:, 1] // s).astype(int), (centres[:, 0] // s).astype(int)] = np.arange(
        len(ids)
    )
    j = np.floor(x / s).astype(np.int64)
    i = np.floor(y / s).astype(np.int64)
    jj = np.clip(j, 0, cols - 1)
    ii = np.clip(i, 0, rows - 1)
    inside = ((i >= 0) & (i < rows))[:, None] & ((j >= 0) & (j < cols))[None, :]
    m = owner[ii[:, None], jj[None, :]]  # (H, W) marker index, -1 on black squares
    image = np.where(inside & (m >= 0), 255, 0).astype(np.uint8)
    image[~inside] = 255
    # Marker bit cells: position of each texel centre inside its square's marker.
    mk = np.maximum(m, 0)
    cell = marker_mm / cells
    u = np.floor((x[None, :] - corners[mk, 0, 0]) / cell).astype(np.int64)
    v = np.floor((y[:, None] - corners[mk, 0, 1]) / cell).astype(np.int64)
    on_marker = inside & (m >= 0) & (u >= 0) & (u < cells) & (v >= 0) & (v < cells)
    image[on_marker] = bits[mk[on_marker], v[on_marker], u[on_marker]]
    return image
