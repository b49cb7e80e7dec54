"""Calibration target boards: plain chessboards and ChArUco boards.

A board is described by a short spec string (see `BoardSpec.parse`)::

    chessboard:9x6:15mm             9 x 6 inner corners, 15 mm squares
    charuco:11x8:15mm:11mm          11 x 8 squares, 15 mm squares, 11 mm markers
    charuco:11x8:15mm:11mm:DICT_4X4_50

Board frame (shared by `BoardSpec.object_points`, `BoardSpec.extent_mm` and
`BoardSpec.pattern_image`, so that a simulator printing `pattern_image` and a
calibration using `BoardSpec.detect` agree on every corner id):

* x runs along the board's columns (to the right in the pattern image), y along
  its rows (down in the pattern image), z = x cross y points into the board,
  away from someone looking at the printed face.  All corners have z = 0.
* Chessboard: corner id ``k = r * cols + c`` is at ``(c * s, r * s, 0)``.  The
  board has ``(cols + 1) x (rows + 1)`` squares; square ``(i, j)`` covers
  ``x in [(j - 1) s, j s]``, ``y in [(i - 1) s, i s]`` and is black when ``i + j``
  is even, so the square diagonally outside corner 0 is black.
* ChArUco: OpenCV's own frame (checked by the tests against
  ``CharucoBoard.generateImage``): the origin is the outer corner of the
  top-left square, which is black; corner id ``k`` is at
  ``((k % (cols - 1) + 1) s, (k // (cols - 1) + 1) s, 0)``.

Where things are: the spec, its text form and geometry, and the entry points
`BoardSpec.detect` and `BoardSpec.pattern_image` are here; how corners are
measured in an image is `calibration.board_corners`, how the printed face is
drawn `calibration.board_drawing`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import cv2
import numpy as np

from calibration.board_corners import (
    chessboard_colour_score,
    homography_rms,
    refine_corners,
    signed_area,
    subpix_adaptive,
)
from calibration.board_drawing import charuco_texels, chessboard_texels
from scanner.errors import InputError

CHESSBOARD = "chessboard"
CHARUCO = "charuco"
DEFAULT_DICTIONARY = "DICT_5X5_100"

# Fewest ChArUco corners for a pose (and a homography with some redundancy).
MIN_CHARUCO_CORNERS = 6

# An image whose 99th percentile grey level is below this is too dark to use.
DARK_LEVEL = 60

# Bits of black border around each ArUco marker's code (OpenCV's default).

_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"
_CHESS_RE = re.compile(rf"chessboard:(\d+)x(\d+)(?::{_NUM}(?:mm)?)?", re.IGNORECASE)
_CHARUCO_RE = re.compile(
    rf"charuco:(\d+)x(\d+):{_NUM}(?:mm)?:{_NUM}(?:mm)?(?::(\w+))?", re.IGNORECASE
)
_CHESS_FORM = "chessboard:COLSxROWS[:SIZEmm]"
_CHARUCO_FORM = "charuco:COLSxROWS:SQUAREmm:MARKERmm[:DICT_NAME]"


def _fmt_mm(value: float) -> str:
    """Shortest text that reads back as exactly ``value`` (``15.0`` -> ``"15"``)."""
    try:
        text = repr(float(value))
    except (TypeError, ValueError):
        return repr(value)
    return text[:-2] if text.endswith(".0") else text


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: no meaningful ==
class Detection:
    """The corners of a board found in one image.

    Attributes
    ----------
    ids : numpy.ndarray
        (K,) int64 corner ids, indices into `BoardSpec.object_points`, ascending.
    image_points : numpy.ndarray
        (K, 2) float64 subpixel corner positions in pixels, as captured (with the
        lens distortion), OpenCV convention (the centre of pixel (0, 0) is (0, 0)).
    object_points : numpy.ndarray
        (K, 3) float64 board-frame positions of the same corners, mm
        (``spec.object_points()[ids]``).
    reason : str
        Why the detection is unusable, one line; empty when it is usable.
    required : int
        Fewest corners that make the detection usable: every corner for a
        chessboard, `MIN_CHARUCO_CORNERS` for a ChArUco board.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    reason: str = ""
    required: int = MIN_CHARUCO_CORNERS

    @property
    def ok(self) -> bool:
        """True when enough corners were found for a pose and nothing is wrong."""
        return not self.reason and len(self.ids) >= self.required


def _empty(reason: str, required: int) -> Detection:
    return Detection(
        ids=np.zeros(0, np.int64),
        image_points=np.zeros((0, 2), np.float64),
        object_points=np.zeros((0, 3), np.float64),
        reason=reason,
        required=required,
    )


@dataclasses.dataclass(frozen=True)
class BoardSpec:
    """A calibration board: its kind, layout and printed size.

    Attributes
    ----------
    kind : str
        ``"chessboard"`` or ``"charuco"``.
    cols, rows : int
        Chessboard: inner corners across and down.  ChArUco: squares across and down.
    square_mm : float
        Side of one square, mm.
    marker_mm : float
        ChArUco only: side of one ArUco marker (black border included), mm.
    dictionary : str
        ChArUco only: name of a predefined ``cv2.aruco`` dictionary.
    sized : bool
        False for a chessboard whose square size is not known: ``square_mm`` is
        then 1 and every length computed with the board is in its squares.
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = DEFAULT_DICTIONARY
    sized: bool = True

    def __post_init__(self) -> None:
        problem = _problem(*self._fields())
        if problem:
            raise InputError(f"board {self._canonical()!r}: {problem}")

    def _fields(self) -> tuple[str, int, int, float, float, str]:
        return (self.kind, self.cols, self.rows, self.square_mm, self.marker_mm, self.dictionary)

    # ------------------------------------------------------------------ text form

    @classmethod
    def parse(cls, text: str) -> BoardSpec:
        """Read a board spec string.

        Parameters
        ----------
        text : str
            ``chessboard:COLSxROWS:SIZEmm`` (inner corners, square size; without
            the size, a board of unknown size measured in its squares) or
            ``charuco:COLSxROWS:SQUAREmm:MARKERmm[:DICT_NAME]`` (squares, square
            size, marker size, ``cv2.aruco`` dictionary, default ``DICT_5X5_100``).
            Sizes are in mm; the ``mm`` suffix is optional.

        Returns
        -------
        BoardSpec

        Raises
        ------
        InputError
            If the text is not a valid spec; the message quotes it.
        """
        if not isinstance(text, str):
            raise InputError(f"board {text!r}: expected a spec string like {_CHESS_FORM}")
        spec = text.strip()
        kind = spec.split(":", 1)[0].lower()
        if kind == CHESSBOARD:
            m = _CHESS_RE.fullmatch(spec)
            if m is None:
                raise InputError(f"board {text!r}: expected {_CHESS_FORM}")
            if m[3] is None:
                board = cls._checked(text, CHESSBOARD, int(m[1]), int(m[2]), 1.0, 0.0,
                                     DEFAULT_DICTIONARY)
                return dataclasses.replace(board, sized=False)
            return cls._checked(
                text, CHESSBOARD, int(m[1]), int(m[2]), float(m[3]), 0.0, DEFAULT_DICTIONARY
            )
        if kind == CHARUCO:
            m = _CHARUCO_RE.fullmatch(spec)
            if m is None:
                raise InputError(f"board {text!r}: expected {_CHARUCO_FORM}")
            dictionary = (m[5] or DEFAULT_DICTIONARY).upper()
            return cls._checked(
                text, CHARUCO, int(m[1]), int(m[2]), float(m[3]), float(m[4]), dictionary
            )
        raise InputError(
            f"board {text!r}: unknown board kind {kind!r}, expected {_CHESS_FORM} "
            f"or {_CHARUCO_FORM}"
        )

    @classmethod
    def _checked(cls, text: str, *fields: object) -> BoardSpec:
        """Construct, but let a validation error quote the user's own text."""
        problem = _problem(*fields)  # type: ignore[arg-type]
        if problem:
            raise InputError(f"board {text!r}: {problem}")
        return cls(*fields)  # type: ignore[arg-type]

    @property
    def units(self) -> str:
        """Unit of the lengths measured with this board: ``"mm"`` or ``"board squares"``."""
        return "mm" if self.sized else "board squares"

    def _canonical(self) -> str:
        if not self.sized:
            return f"{self.kind}:{self.cols}x{self.rows}"
        size = f"{self.cols}x{self.rows}:{_fmt_mm(self.square_mm)}mm"
        if self.kind == CHARUCO:
            return f"{self.kind}:{size}:{_fmt_mm(self.marker_mm)}mm:{self.dictionary}"
        return f"{self.kind}:{size}"

    def __str__(self) -> str:
        """The canonical spec text; ``BoardSpec.parse(str(b)) == b``."""
        return self._canonical()

    # ------------------------------------------------------------------ geometry

    @property
    def symmetric(self) -> bool:
        """True when the board looks the same turned by 180° in its plane.

        Only a chessboard with ``cols + rows`` even is; for it `detect` returns
        the corners in OpenCV's order, which may be corner 0 or the last corner
        first, and the caller must resolve that flip (e.g. from the motion
        between views).
        """
        return self.kind == CHESSBOARD and (self.cols + self.rows) % 2 == 0

    @property
    def n_corners(self) -> int:
        """Number of corners (ids ``0 .. n_corners - 1``)."""
        if self.kind == CHESSBOARD:
            return self.cols * self.rows
        return (self.cols - 1) * (self.rows - 1)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(corner rows, corner cols)``: corner id ``k`` is at ``divmod(k, corner cols)``."""
        if self.kind == CHESSBOARD:
            return self.rows, self.cols
        return self.rows - 1, self.cols - 1

    def object_points(self) -> np.ndarray:
        """Board-frame positions of every corner.

        Returns
        -------
        numpy.ndarray
            (n_corners, 3) float64, mm; row ``k`` is corner id ``k``; z = 0.
        """
        if self.kind == CHARUCO:
            # OpenCV's frame is ours (y down in generateImage): no conversion needed.
            return _charuco(self)[0].getChessboardCorners().astype(np.float64)
        r, c = np.divmod(np.arange(self.n_corners), self.cols)
        s = self.square_mm
        return np.column_stack([c * s, r * s, np.zeros(self.n_corners)]).astype(np.float64)

    def extent_mm(self) -> tuple[float, float, float, float]:
        """The rectangle covered by the printed squares, board frame.

        Returns
        -------
        tuple of float
            ``(x0, y0, x1, y1)``, mm.
        """
        s = self.square_mm
        if self.kind == CHESSBOARD:
            return (-s, -s, self.cols * s, self.rows * s)
        return (0.0, 0.0, self.cols * s, self.rows * s)

    def pattern_image(
        self, px_per_mm: float, margin_mm: float = 0.0
    ) -> tuple[np.ndarray, tuple[float, float]]:
        """Render the printed board, for printing or as a simulator texture.

        Each texel takes the colour of the board at its centre, so edges are
        pixel-exact whatever the scale.

        Parameters
        ----------
        px_per_mm : float
            Texels per mm.
        margin_mm : float
            Width of the white margin around the squares, mm.

        Returns
        -------
        image : numpy.ndarray
            (H, W) uint8, 0 black, 255 white.
        origin : tuple of float
            ``(x_origin, y_origin)``, mm: the centre of texel (row i, col j) is at
            board ``x = x_origin + (j + 0.5) / px_per_mm``,
            ``y = y_origin + (i + 0.5) / px_per_mm``; ``x_origin = x0 - margin_mm``,
            ``y_origin = y0 - margin_mm`` with ``(x0, y0)`` from `extent_mm`.

        Raises
        ------
        InputError
            If ``px_per_mm`` is not positive or ``margin_mm`` is negative.
        """
        if not (math.isfinite(px_per_mm) and px_per_mm > 0):
            raise InputError(
                f"board {str(self)!r}: px_per_mm {px_per_mm!r} must be a positive number"
            )
        if not (math.isfinite(margin_mm) and margin_mm >= 0):
            raise InputError(f"board {str(self)!r}: margin_mm {margin_mm!r} must be >= 0 mm")
        x0, y0, x1, y1 = self.extent_mm()
        xo, yo = x0 - margin_mm, y0 - margin_mm
        # Tolerance so that an exact fit (e.g. 150 mm at 8 px/mm) is not one texel too big.
        width = math.ceil((x1 - x0 + 2 * margin_mm) * px_per_mm - 1e-6)
        height = math.ceil((y1 - y0 + 2 * margin_mm) * px_per_mm - 1e-6)
        x = xo + (np.arange(width) + 0.5) / px_per_mm
        y = yo + (np.arange(height) + 0.5) / px_per_mm
        if self.kind == CHESSBOARD:
            image = chessboard_texels(x, y, self.cols, self.rows, self.square_mm)
        else:
            image = charuco_texels(x, y, _charuco(self)[0], self.cols, self.rows,
                                   self.square_mm, self.marker_mm)
        return image, (float(xo), float(yo))

    # ------------------------------------------------------------------ detection

    def detect(self, image: np.ndarray) -> Detection:
        """Find the board's corners in a camera image.

        Never raises for an image in which the board cannot be found: the
        returned detection is then not `Detection.ok` and says why.

        Parameters
        ----------
        image : numpy.ndarray
            (H, W, 3) BGR or (H, W) grey, uint8.

        Returns
        -------
        Detection
            A chessboard gives every corner or none, in canonical id order (see
            `symmetric` for the one case where the order is ambiguous).  A ChArUco
            board gives the corners it can identify, ids ascending.

        Raises
        ------
        InputError
            If the image is not a uint8 grey or BGR array; the message names its
            shape and dtype.
        """
        grey = _to_grey(image)
        if self.kind == CHESSBOARD:
            det = self._detect_chessboard(grey)
        else:
            det = self._detect_charuco(grey)
        white = float(np.percentile(grey, 99))
        if len(det.ids) and not det.reason and white < DARK_LEVEL:
            # Found (ArUco thresholds adapt), but with the whites this dim the noise
            # share of each corner's contrast is several times that of a good exposure.
            det = dataclasses.replace(
                det,
                reason=f"image too dark (99th percentile level {white:.0f} of 255, need "
                f"{DARK_LEVEL}): board found but not measured reliably",
            )
        return det

    def _detect_chessboard(self, grey: np.ndarray) -> Detection:
        n = self.n_corners
        # Found with findChessboardCornersSB (EXHAUSTIVE: more robust, no cost when the
        # board is there), but its positions are not kept.  On supersampled synthetic
        # views like those of tests/calibration/test_board.py (random poses up to 40° tilt, squares
        # 15-45 px, blur sigma 0.6-2 px), measured corner error: SB alone 0.06-0.28 px
        # RMS (1.4 px max, worst for small or blurred squares); SB with ACCURACY
        # 0.04-0.24 px RMS (1.3 px max); findChessboardCorners or SB + cornerSubPix
        # with the window sized to the squares 0.017-0.029 px RMS (0.09 px max); that
        # followed by refine_corners, kept here, 0.011-0.025 px RMS (0.10 px max).
        # NORMALIZE_IMAGE is left out: it let SB "find" boards in images too dark to
        # measure, and with ACCURACY it tripled the error.
        found, corners = cv2.findChessboardCornersSB(
            grey, (self.cols, self.rows), flags=cv2.CALIB_CB_EXHAUSTIVE
        )
        if not found or corners is None or len(corners) != n:
            # SB misses some sharp, clean views that the classic detector finds (seen on
            # the simulator at 640x480); FAST_CHECK keeps images without a board cheap.
            found, corners = cv2.findChessboardCorners(
                grey, (self.cols, self.rows),
                flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_FAST_CHECK)
        if not found or corners is None or len(corners) != n:
            return _empty(
                f"no {self.cols}x{self.rows} chessboard found ({_exposure_hint(grey)})", n
            )
        pts = self._canonical_order(grey, corners.reshape(-1, 2).astype(np.float64))
        obj = self.object_points()
        pts = subpix_adaptive(grey, pts, self.grid_shape)
        pts = refine_corners(grey, obj[:, :2], pts, self.square_mm)
        return Detection(
            ids=np.arange(n, dtype=np.int64), image_points=pts, object_points=obj, required=n
        )

    def _canonical_order(self, grey: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Reorder a found chessboard grid so that index k is corner id k."""
        rows, cols = self.rows, self.cols
        obj = self.object_points()[:, :2]
        # Row-major with `cols` per row is what OpenCV documents; a column-major
        # grid is taken too, picking whichever a homography fits.
        candidates = [pts.reshape(rows, cols, 2), pts.reshape(cols, rows, 2).transpose(1, 0, 2)]
        grid = min(candidates, key=lambda g: homography_rms(obj, g.reshape(-1, 2)))
        # A camera sees the printed face unmirrored, so x cross y must keep the
        # texture's sign in the image (positive with y down); if not, flip columns.
        quad = grid[[0, 0, -1, -1], [0, -1, -1, 0]]
        if signed_area(quad) < 0:
            grid = grid[:, ::-1]
        pts = grid.reshape(-1, 2)
        if not self.symmetric and chessboard_colour_score(grey, obj, pts, rows, cols,
                                                          self.square_mm) < 0:
            pts = pts[::-1].copy()  # 180° in plane: OpenCV started from the last corner
        return np.ascontiguousarray(pts)

    def _detect_charuco(self, grey: np.ndarray) -> Detection:
        board, detector = _charuco(self)
        corners, ids, _, marker_ids = detector.detectBoard(grey)
        if ids is None or corners is None or len(ids) == 0:
            n_markers = 0 if marker_ids is None else len(marker_ids)
            if n_markers == 0:
                hint = _exposure_hint(grey)
            elif n_markers == 1:
                hint = "only 1 marker seen; a corner needs the markers beside it"
            else:
                # Markers but no corners: they are not placed as this spec says (size,
                # dictionary, or a board drawn with the pre-4.6 "legacy" layout).
                hint = (
                    f"{n_markers} markers seen but none beside a corner of this layout: "
                    f"is the spec right?"
                )
            return _empty(
                f"no {self.cols}x{self.rows} ChArUco corners found ({hint})", MIN_CHARUCO_CORNERS
            )
        ids = ids.ravel().astype(np.int64)
        pts = corners.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids, kind="stable")
        ids, pts = ids[order], pts[order]
        obj = self.object_points()[ids]
        # CharucoDetector already runs cornerSubPix, in a window small enough to miss
        # the markers; on synthetic views (as for the chessboard above) its corners
        # measured 0.05-0.15 px RMS, up to 1.8 px, worst when tilted.  Refining in a
        # window that follows the board and leaves out the markers measured
        # 0.013-0.022 px RMS (0.08 px max) on the same views.
        pts = refine_corners(
            grey,
            obj[:, :2],
            pts,
            self.square_mm,
            arm_mm=(self.square_mm - self.marker_mm) / 2,
            tau_px=2.0,
            rounds=2,
        )
        reason = ""
        if len(ids) < MIN_CHARUCO_CORNERS:
            plural = "s" if len(ids) > 1 else ""
            reason = f"only {len(ids)} ChArUco corner{plural} found (need {MIN_CHARUCO_CORNERS})"
        elif board.checkCharucoCornersCollinear(ids.astype(np.int32).reshape(-1, 1)):
            reason = f"the {len(ids)} ChArUco corners found are on one line (need a 2-D spread)"
        return Detection(
            ids=ids,
            image_points=pts,
            object_points=obj,
            reason=reason,
            required=MIN_CHARUCO_CORNERS,
        )


# ---------------------------------------------------------------------- helpers


def _problem(
    kind: str, cols: int, rows: int, square_mm: float, marker_mm: float, dictionary: str
) -> str:
    """What is wrong with a board description, as a phrase; empty when it is usable."""
    if kind not in (CHESSBOARD, CHARUCO):
        return f"unknown board kind {kind!r}, expected {CHESSBOARD!r} or {CHARUCO!r}"
    chess = kind == CHESSBOARD
    form = _CHESS_FORM if chess else _CHARUCO_FORM
    low = 3 if chess else 2
    what = "inner corners" if chess else "squares"
    for name, value in (("cols", cols), ("rows", rows)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            return f"{name} {value!r} must be an integer >= {low} ({what}); expected {form}"
    sizes = [("square size", square_mm)] + ([] if chess else [("marker size", marker_mm)])
    for name, value in sizes:
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float, np.floating, np.integer))
            or not (math.isfinite(value) and value > 0)
        ):
            return f"{name} {value!r} must be a finite number of mm > 0; expected {form}"
    if chess:
        if cols == rows:
            return (
                f"cols and rows are both {cols}, which is ambiguous by 90°; expected "
                f"different numbers of inner corners across and down"
            )
        if marker_mm != 0.0 or dictionary != DEFAULT_DICTIONARY:
            return f"a chessboard has no markers; expected {form}"
        return ""
    if marker_mm >= square_mm:
        return (
            f"marker size {_fmt_mm(marker_mm)} mm must be smaller than the square size "
            f"{_fmt_mm(square_mm)} mm"
        )
    size = _dictionary_size(dictionary)
    if size is None:
        return (
            f"unknown ArUco dictionary {dictionary!r}, expected a cv2.aruco name "
            f"like {DEFAULT_DICTIONARY}"
        )
    needed = cols * rows // 2
    if size < needed:
        return (
            f"dictionary {dictionary} has {size} markers but a {cols}x{rows} board needs "
            f"{needed}; expected a bigger dictionary such as DICT_5X5_1000"
        )
    return ""


@functools.lru_cache(maxsize=64)
def _dictionary_size(name: str) -> int | None:
    """Number of markers in a predefined cv2.aruco dictionary, None if unknown."""
    if not isinstance(name, str) or not name.startswith("DICT_"):
        return None
    code = getattr(cv2.aruco, name, None)
    if not isinstance(code, int):
        return None
    return int(cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0])


@functools.lru_cache(maxsize=16)
def _charuco_for(
    cols: int, rows: int, square_mm: float, marker_mm: float, dictionary: str
) -> tuple[cv2.aruco.CharucoBoard, cv2.aruco.CharucoDetector]:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.CharucoBoard((cols, rows), square_mm, marker_mm, d)
    charuco_params = cv2.aruco.CharucoParameters()
    # Recover markers the first pass missed (e.g. tilted or small) from the board layout.
    charuco_params.tryRefineMarkers = True
    detector = cv2.aruco.CharucoDetector(board, charuco_params)
    return board, detector


def _charuco(spec: BoardSpec) -> tuple[cv2.aruco.CharucoBoard, cv2.aruco.CharucoDetector]:
    """The OpenCV board and detector for a ChArUco spec, built once per spec."""
    return _charuco_for(spec.cols, spec.rows, spec.square_mm, spec.marker_mm, spec.dictionary)


def _to_grey(image: np.ndarray) -> np.ndarray:
    arr = np.asarray(image)
    shape_ok = arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in (1, 3))
    if arr.dtype != np.uint8 or not shape_ok or min(arr.shape[:2], default=0) < 1:
        raise InputError(
            f"image of shape {arr.shape} and dtype {arr.dtype}: expected (H, W) grey or "
            f"(H, W, 3) BGR uint8"
        )
    if arr.ndim == 3:
        arr = arr[..., 0] if arr.shape[2] == 1 else cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(arr)


def _exposure_hint(grey: np.ndarray) -> str:
    """Why a board might not be visible, judged from the grey levels, as a phrase."""
    median = int(np.median(grey))
    if np.percentile(grey, 99) < DARK_LEVEL:
        return f"image median level {median} of 255: too dark?"
    if np.mean(grey >= 250) > 0.5:
        return f"image median level {median} of 255: overexposed?"
    return "is the board fully in view and the spec right?"

