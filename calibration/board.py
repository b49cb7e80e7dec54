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
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import cv2
import numpy as np

from scanner.errors import InputError

CHESSBOARD = "chessboard"
CHARUCO = "charuco"
DEFAULT_DICTIONARY = "DICT_5X5_100"

# Fewest ChArUco corners for a pose (and a homography with some redundancy).
MIN_CHARUCO_CORNERS = 6

# An image whose 99th percentile grey level is below this is too dark to use.
DARK_LEVEL = 60

# Bits of black border around each ArUco marker's code (OpenCV's default).
_MARKER_BORDER_BITS = 1

_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"
_CHESS_RE = re.compile(rf"chessboard:(\d+)x(\d+):{_NUM}(?:mm)?", re.IGNORECASE)
_CHARUCO_RE = re.compile(
    rf"charuco:(\d+)x(\d+):{_NUM}(?:mm)?:{_NUM}(?:mm)?(?::(\w+))?", re.IGNORECASE
)
_CHESS_FORM = "chessboard:COLSxROWS:SIZEmm"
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
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = DEFAULT_DICTIONARY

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
            ``chessboard:COLSxROWS:SIZEmm`` (inner corners, square size) or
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

    def _canonical(self) -> str:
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
            image = self._chessboard_texels(x, y)
        else:
            image = self._charuco_texels(x, y)
        return image, (float(xo), float(yo))

    def _chessboard_texels(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = self.square_mm
        j = np.floor(x / s).astype(np.int64) + 1  # square column index, 0 .. cols
        i = np.floor(y / s).astype(np.int64) + 1
        inside = ((i >= 0) & (i <= self.rows))[:, None] & ((j >= 0) & (j <= self.cols))[None, :]
        black = inside & ((i[:, None] + j[None, :]) % 2 == 0)
        return np.where(black, 0, 255).astype(np.uint8)

    def _charuco_texels(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        board, _ = _charuco(self)
        s = self.square_mm
        corners = np.asarray(board.getObjPoints(), np.float64)  # (M, 4, 3), y down
        ids = np.asarray(board.getIds()).ravel()
        dictionary = board.getDictionary()
        cells = dictionary.markerSize + 2 * _MARKER_BORDER_BITS
        bits = np.stack(
            [
                dictionary.generateImageMarker(int(k), cells, borderBits=_MARKER_BORDER_BITS)
                for k in ids
            ]
        )  # (M, cells, cells): one texel per bit, row 0 at the marker's top
        # Which marker sits in each square: derived from OpenCV's layout rather than
        # assumed, so the legacy/new pattern conventions cannot get out of step.
        owner = np.full((self.rows, self.cols), -1, np.int64)
        centres = corners.mean(axis=1)
        owner[(centres[:, 1] // s).astype(int), (centres[:, 0] // s).astype(int)] = np.arange(
            len(ids)
        )
        j = np.floor(x / s).astype(np.int64)
        i = np.floor(y / s).astype(np.int64)
        jj = np.clip(j, 0, self.cols - 1)
        ii = np.clip(i, 0, self.rows - 1)
        inside = ((i >= 0) & (i < self.rows))[:, None] & ((j >= 0) & (j < self.cols))[None, :]
        m = owner[ii[:, None], jj[None, :]]  # (H, W) marker index, -1 on black squares
        image = np.where(inside & (m >= 0), 255, 0).astype(np.uint8)
        image[~inside] = 255
        # Marker bit cells: position of each texel centre inside its square's marker.
        mk = np.maximum(m, 0)
        cell = self.marker_mm / cells
        u = np.floor((x[None, :] - corners[mk, 0, 0]) / cell).astype(np.int64)
        v = np.floor((y[:, None] - corners[mk, 0, 1]) / cell).astype(np.int64)
        on_marker = inside & (m >= 0) & (u >= 0) & (u < cells) & (v >= 0) & (v < cells)
        image[on_marker] = bits[mk[on_marker], v[on_marker], u[on_marker]]
        return image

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
        # views like those of tests/test_board.py (random poses up to 40° tilt, squares
        # 15-45 px, blur sigma 0.6-2 px), measured corner error: SB alone 0.06-0.28 px
        # RMS (1.4 px max, worst for small or blurred squares); SB with ACCURACY
        # 0.04-0.24 px RMS (1.3 px max); findChessboardCorners or SB + cornerSubPix
        # with the window sized to the squares 0.017-0.029 px RMS (0.09 px max); that
        # followed by _refine_corners, kept here, 0.011-0.025 px RMS (0.10 px max).
        # NORMALIZE_IMAGE is left out: it let SB "find" boards in images too dark to
        # measure, and with ACCURACY it tripled the error.
        found, corners = cv2.findChessboardCornersSB(
            grey, (self.cols, self.rows), flags=cv2.CALIB_CB_EXHAUSTIVE
        )
        if not found or corners is None or len(corners) != n:
            return _empty(
                f"no {self.cols}x{self.rows} chessboard found ({_exposure_hint(grey)})", n
            )
        pts = self._canonical_order(grey, corners.reshape(-1, 2).astype(np.float64))
        obj = self.object_points()
        pts = _subpix_adaptive(grey, pts, self.grid_shape)
        pts = _refine_corners(grey, obj[:, :2], pts, self.square_mm)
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
        grid = min(candidates, key=lambda g: _homography_rms(obj, g.reshape(-1, 2)))
        # A camera sees the printed face unmirrored, so x cross y must keep the
        # texture's sign in the image (positive with y down); if not, flip columns.
        quad = grid[[0, 0, -1, -1], [0, -1, -1, 0]]
        if _signed_area(quad) < 0:
            grid = grid[:, ::-1]
        pts = grid.reshape(-1, 2)
        if not self.symmetric and self._colour_score(grey, pts) < 0:
            pts = pts[::-1].copy()  # 180° in plane: OpenCV started from the last corner
        return np.ascontiguousarray(pts)

    def _colour_score(self, grey: np.ndarray, pts: np.ndarray) -> float:
        """Agreement of the image with the colours this labelling predicts.

        Positive when the squares that should be black are darker than those that
        should be white.  Every visible square votes, sampled at 3 x 3 points in
        its middle half through the object-to-image homography.
        """
        H, _ = cv2.findHomography(self.object_points()[:, :2], pts, 0)
        if H is None:
            return 0.0
        s = self.square_mm
        i, j = np.mgrid[0 : self.rows + 1, 0 : self.cols + 1]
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
        pts = _refine_corners(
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


def _homography_rms(obj: np.ndarray, img: np.ndarray) -> float:
    """RMS residual, pixels, of the least-squares homography from obj (N, 2) to img (N, 2)."""
    H, _ = cv2.findHomography(obj, img, 0)
    if H is None:
        return math.inf
    proj = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))


def _signed_area(quad: np.ndarray) -> float:
    """Shoelace area of a (4, 2) polygon; positive when clockwise on screen (y down)."""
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


def _subpix_adaptive(grey: np.ndarray, pts: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """cornerSubPix with a half-window of half the local corner spacing.

    A fixed window either wastes precision on big squares or, on small ones, reaches
    the next corner's edges and drags the corner by pixels.  Half the spacing keeps
    even the window's diagonal (0.71 spacing) clear of them.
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


def _refine_corners(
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
