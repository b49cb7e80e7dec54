"""Tests of calibration.board: spec strings, the board frame, and corner accuracy.

Accuracy is measured on synthetic camera views with known ground truth: the
board's own `pattern_image` is warped by a known homography (from a pinhole
camera looking at the board) into a 1280 x 960 image, supersampled 4 x 4 and
box-filtered down (antialiasing), blurred (sigma 0.6 px) and given noise
(sigma 2 grey levels).  The expected corner of id k is the homography applied
to ``object_points()[k]``, so a wrong id shows up as an error of a whole square.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import cv2
import numpy as np
import pytest

from calibration.board import MIN_CHARUCO_CORNERS, BoardSpec, Detection
from scanner.errors import InputError

CHESS = "chessboard:9x6:15mm"
CHARUCO = "charuco:11x8:15mm:11mm"
IMAGE_SIZE = (1280, 960)  # (width, height), pixels
FOCAL_PX = 1000.0
TEXTURE_PX_PER_MM = 8.0
SUPERSAMPLE = 4

# Bounds on the corner error, pixels: about twice the worst figures the tests print
# (measured: RMS 0.004-0.027 px, max 0.012-0.045 px over the POSES views; distorted
# and half-in-view views within the same ranges).
RMS_BOUND_PX = 0.05
MAX_BOUND_PX = 0.09


# ---------------------------------------------------------------------- synthetic views


def camera_homography(
    spec: BoardSpec,
    tilt_x: float = 0.0,
    tilt_y: float = 0.0,
    roll: float = 0.0,
    distance: float = 350.0,
    shift_px: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """(3, 3) homography from board mm (x, y, 1) to pixels of a pinhole camera.

    The camera looks at the board's centre from ``distance`` mm; the board is
    turned by ``roll`` degrees about its normal, then tilted about the camera's x
    and y axes.  ``shift_px`` moves the principal point (slides the view).
    """
    x0, y0, x1, y1 = spec.extent_mm()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    R = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(roll)]))[0]
    R = cv2.Rodrigues(np.array([math.radians(tilt_x), 0.0, 0.0]))[0] @ R
    R = cv2.Rodrigues(np.array([0.0, math.radians(tilt_y), 0.0]))[0] @ R
    t = np.array([0.0, 0.0, distance]) - R @ centre
    w, h = IMAGE_SIZE
    K = np.array(
        [
            [FOCAL_PX, 0.0, (w - 1) / 2 + shift_px[0]],
            [0.0, FOCAL_PX, (h - 1) / 2 + shift_px[1]],
            [0.0, 0.0, 1.0],
        ]
    )
    H = K @ np.column_stack([R[:, 0], R[:, 1], t])
    return H / H[2, 2]


def texture_matrix(origin: tuple[float, float], px_per_mm: float) -> np.ndarray:
    """(3, 3) map from board mm to texel coordinates (OpenCV: texel centres at integers).

    From the `pattern_image` contract: texel (i, j) has its centre at board
    ``x = x_origin + (j + 0.5) / px_per_mm``, so ``j = (x - x_origin) px_per_mm - 0.5``.
    """
    xo, yo = origin
    return np.array(
        [
            [px_per_mm, 0.0, -xo * px_per_mm - 0.5],
            [0.0, px_per_mm, -yo * px_per_mm - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def render(
    spec: BoardSpec,
    H: np.ndarray,
    *,
    levels: tuple[float, float] = (0.0, 255.0),
    background: float = 90.0,
    blur_px: float = 0.6,
    noise: float = 2.0,
    seed: int = 0,
) -> np.ndarray:
    """(960, 1280) uint8 camera view of the printed board (10 mm white margin)."""
    texture, origin = spec.pattern_image(TEXTURE_PX_PER_MM, margin_mm=10.0)
    lo, hi = levels
    texture = lo + texture.astype(np.float32) * np.float32((hi - lo) / 255.0)
    S = SUPERSAMPLE
    # Camera pixel u covers [u - 1/2, u + 1/2]; its S sub-pixels have centres at
    # u + (k + 1/2) / S - 1/2, i.e. sub-pixel coordinate S u + (S - 1) / 2.
    to_fine = np.array([[S, 0.0, (S - 1) / 2], [0.0, S, (S - 1) / 2], [0.0, 0.0, 1.0]])
    M = to_fine @ H @ np.linalg.inv(texture_matrix(origin, TEXTURE_PX_PER_MM))
    w, h = IMAGE_SIZE
    fine = cv2.warpPerspective(
        texture,
        M,
        (w * S, h * S),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=lo + background * (hi - lo) / 255.0,
    )
    image = cv2.resize(fine, IMAGE_SIZE, interpolation=cv2.INTER_AREA)  # exact S x S means
    image = cv2.GaussianBlur(image, (0, 0), blur_px)
    image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def true_corners(spec: BoardSpec, H: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(K, 2) pixels where the corners ``ids`` really are in a view rendered with H."""
    obj = spec.object_points()[ids, :2]
    return cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)


def corner_errors(spec: BoardSpec, H: np.ndarray, det: Detection) -> np.ndarray:
    """(K,) distance, pixels, of each detected corner from the truth for its id."""
    return np.linalg.norm(det.image_points - true_corners(spec, H, det.ids), axis=1)


POSES = {
    "frontal": {},
    "tilt_x+40": {"tilt_x": 40.0},
    "tilt_y-40": {"tilt_y": -40.0},
    "roll180": {"roll": 180.0},
    "roll90_tilt_x-30": {"roll": 90.0, "tilt_x": -30.0},
    "roll200_tilt_y+35": {"roll": 200.0, "tilt_y": 35.0},
}


@functools.cache
def view(text: str, pose: str) -> tuple[BoardSpec, np.ndarray, np.ndarray]:
    """(spec, homography, image) of one board in one of POSES, rendered once."""
    spec = BoardSpec.parse(text)
    distance = 350.0 if spec.kind == "chessboard" else 300.0
    H = camera_homography(spec, distance=distance, **POSES[pose])
    return spec, H, render(spec, H, seed=len(pose))


# ---------------------------------------------------------------------- spec strings


@pytest.mark.parametrize(
    ("text", "canonical"),
    [
        ("chessboard:9x6:15mm", "chessboard:9x6:15mm"),
        ("chessboard:9x6:15", "chessboard:9x6:15mm"),
        ("chessboard:7x10:12.5mm", "chessboard:7x10:12.5mm"),
        (" Chessboard:9X6:24.25MM ", "chessboard:9x6:24.25mm"),
        ("charuco:11x8:15mm:11mm", "charuco:11x8:15mm:11mm:DICT_5X5_100"),
        ("charuco:11x8:15:11.5:DICT_4X4_50", "charuco:11x8:15mm:11.5mm:DICT_4X4_50"),
        ("charuco:5x7:30mm:22mm:dict_aruco_original", "charuco:5x7:30mm:22mm:DICT_ARUCO_ORIGINAL"),
    ],
)
def test_parse_and_str_round_trip(text: str, canonical: str) -> None:
    spec = BoardSpec.parse(text)
    assert str(spec) == canonical
    assert BoardSpec.parse(str(spec)) == spec
    assert BoardSpec.parse(canonical) == spec


def test_parse_fields() -> None:
    spec = BoardSpec.parse("charuco:11x8:15mm:11mm:DICT_4X4_50")
    assert (spec.kind, spec.cols, spec.rows) == ("charuco", 11, 8)
    assert (spec.square_mm, spec.marker_mm, spec.dictionary) == (15.0, 11.0, "DICT_4X4_50")
    assert BoardSpec.parse(CHARUCO).dictionary == "DICT_5X5_100"
    chess = BoardSpec.parse("chessboard:9x6:12.5mm")
    assert chess == BoardSpec("chessboard", 9, 6, 12.5)


@pytest.mark.parametrize(
    "text",
    [
        "chessboard:9x",
        "chessboard:9x6:",
        "chessboard:9x6:15cm",
        "chessboard:9x6:-15mm",
        "chessboard:9x6:0mm",
        "chessboard:9x6:infmm",
        "chessboard:9.5x6:15mm",
        "chessboard:2x6:15mm",
        "chessboard:6x6:15mm",
        "chessboard:9x6:15mm:11mm",
        "charuco:11x8:15mm",
        "charuco:1x8:15mm:11mm",
        "charuco:11x8:15mm:15mm",
        "charuco:11x8:15mm:20mm",
        "charuco:11x8:15mm:0mm",
        "charuco:11x8:15mm:11mm:DICT_NOPE",
        "charuco:11x8:15mm:11mm:getPredefinedDictionary",
        "charuco:11x8:15mm:11mm:DICT_4X4_",
        "charuco:12x10:15mm:11mm:DICT_4X4_50",
        "circles:4x11:20mm",
        "",
    ],
)
def test_bad_spec_is_one_line_input_error_quoting_it(text: str) -> None:
    with pytest.raises(InputError) as info:
        BoardSpec.parse(text)
    message = str(info.value)
    assert repr(text) in message
    assert "\n" not in message
    assert "expected" in message or "must" in message


def test_board_of_unknown_size_measures_in_squares() -> None:
    board = BoardSpec.parse("chessboard:13x9")
    assert not board.sized and board.square_mm == 1.0 and board.units == "board squares"
    assert str(board) == "chessboard:13x9" and BoardSpec.parse(str(board)) == board
    assert BoardSpec.parse("chessboard:13x9:1mm") != board
    assert BoardSpec.parse("chessboard:13x9:1mm").units == "mm"
    np.testing.assert_allclose(board.object_points()[1] - board.object_points()[0],
                               [1.0, 0.0, 0.0])


def test_direct_construction_is_validated() -> None:
    with pytest.raises(InputError, match="ambiguous"):
        BoardSpec("chessboard", 7, 7, 20.0)
    with pytest.raises(InputError, match="marker size"):
        BoardSpec("charuco", 5, 4, 20.0, 25.0)
    with pytest.raises(InputError, match="DICT_FOO"):
        BoardSpec("charuco", 5, 4, 20.0, 14.0, "DICT_FOO")


def test_symmetric_and_counts() -> None:
    assert not BoardSpec.parse(CHESS).symmetric  # 9 + 6 odd: corner 0 is identifiable
    assert BoardSpec.parse("chessboard:9x7:15mm").symmetric
    assert not BoardSpec.parse(CHARUCO).symmetric
    assert BoardSpec.parse(CHESS).n_corners == 54
    assert BoardSpec.parse(CHARUCO).n_corners == 70


# ---------------------------------------------------------------------- board frame


def test_chessboard_object_points_and_extent() -> None:
    spec = BoardSpec.parse(CHESS)
    obj = spec.object_points()
    assert obj.shape == (54, 3) and obj.dtype == np.float64
    for k in (0, 1, 8, 9, 53):
        r, c = divmod(k, 9)
        np.testing.assert_array_equal(obj[k], [c * 15.0, r * 15.0, 0.0])
    assert spec.extent_mm() == (-15.0, -15.0, 135.0, 90.0)


def test_charuco_object_points_and_extent() -> None:
    spec = BoardSpec.parse(CHARUCO)
    obj = spec.object_points()
    assert obj.shape == (70, 3) and obj.dtype == np.float64
    k = np.arange(70)
    expected = np.column_stack([(k % 10 + 1) * 15.0, (k // 10 + 1) * 15.0, np.zeros(70)])
    np.testing.assert_allclose(obj, expected, atol=1e-5)
    assert spec.extent_mm() == (0.0, 0.0, 165.0, 120.0)


def level_at(image: np.ndarray, origin: tuple[float, float], ppm: float, x: float, y: float) -> int:
    """Grey level of the texel whose area holds board point (x, y) mm."""
    return int(image[int((y - origin[1]) * ppm), int((x - origin[0]) * ppm)])


def test_chessboard_pattern_colours_and_size() -> None:
    spec = BoardSpec.parse(CHESS)
    s, ppm, margin = 15.0, 8.0, 5.0
    image, origin = spec.pattern_image(ppm, margin)
    assert image.dtype == np.uint8 and set(np.unique(image)) == {0, 255}
    assert image.shape == ((7 * s + 2 * margin) * ppm, (10 * s + 2 * margin) * ppm)
    assert origin == (-s - margin, -s - margin)
    # Square (i, j) covers x in [(j - 1) s, j s], y in [(i - 1) s, i s] and is black
    # when i + j is even: square (0, 0), diagonally outside corner 0, is black, and
    # square (rows, cols) = (6, 9), outside the last corner, is white (6 + 9 odd).
    centre = functools.partial(level_at, image, origin, ppm)
    assert centre(-s / 2, -s / 2) == 0
    assert centre(8 * s + s / 2, 5 * s + s / 2) == 255
    for i in range(7):
        for j in range(10):
            expected = 0 if (i + j) % 2 == 0 else 255
            assert centre((j - 0.5) * s, (i - 0.5) * s) == expected, (i, j)
    # The margin is white all round.
    m = int(margin * ppm)
    assert image[:m].min() == 255 and image[-m:].min() == 255
    assert image[:, :m].min() == 255 and image[:, -m:].min() == 255


@pytest.mark.parametrize("ppm", [8.0, 7.3])
def test_chessboard_pattern_edges_are_texel_exact(ppm: float) -> None:
    """Every texel has the colour of the board at its centre (any scale)."""
    spec = BoardSpec.parse("chessboard:4x3:10mm")
    image, (xo, yo) = spec.pattern_image(ppm, margin_mm=3.0)
    h, w = image.shape
    x = xo + (np.arange(w) + 0.5) / ppm
    y = yo + (np.arange(h) + 0.5) / ppm
    X, Y = np.meshgrid(x, y)
    on_board = (X >= -10) & (X < 40) & (Y >= -10) & (Y < 30)
    black = on_board & ((np.floor(X / 10) + np.floor(Y / 10)) % 2 == 0)
    np.testing.assert_array_equal(image, np.where(black, 0, 255))
    assert x[-1] + 0.5 / ppm >= 40 + 3.0 - 1e-9 and y[-1] + 0.5 / ppm >= 30 + 3.0 - 1e-9


@pytest.mark.parametrize(
    ("text", "ppm"),
    [
        ("charuco:11x8:15mm:11mm", 7.0),
        ("charuco:5x4:20mm:14mm:DICT_4X4_50", 6.0),
        ("charuco:7x6:20mm:14mm", 8.0),
    ],
)
def test_charuco_pattern_equals_opencv_generate_image(text: str, ppm: float) -> None:
    """Where OpenCV can draw it exactly (whole texels per marker bit), ours is identical."""
    spec = BoardSpec.parse(text)
    image, origin = spec.pattern_image(ppm, margin_mm=2.0)
    assert origin == (-2.0, -2.0)
    m = int(2.0 * ppm)
    board = cv2.aruco.CharucoBoard(
        (spec.cols, spec.rows),
        spec.square_mm,
        spec.marker_mm,
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary)),
    )
    size = (round(spec.cols * spec.square_mm * ppm), round(spec.rows * spec.square_mm * ppm))
    reference = board.generateImage(size, marginSize=0, borderBits=1)
    np.testing.assert_array_equal(image[m:-m, m:-m], reference)
    assert image[:m].min() == 255 and image[:, -m:].min() == 255


@pytest.mark.parametrize("text", [CHESS, CHARUCO, "charuco:5x4:20mm:14mm:DICT_4X4_50"])
def test_corners_detected_in_own_pattern_image_sit_on_object_points(text: str) -> None:
    """The board frame of object_points() is the one pattern_image() draws (y down)."""
    spec = BoardSpec.parse(text)
    ppm = 6.0
    image, origin = spec.pattern_image(ppm, margin_mm=12.0)
    det = spec.detect(cv2.GaussianBlur(image, (0, 0), 0.8))
    assert det.ok, det.reason
    assert len(det.ids) == spec.n_corners
    expected = cv2.perspectiveTransform(
        det.object_points[:, None, :2], texture_matrix(origin, ppm)
    ).reshape(-1, 2)
    err = np.linalg.norm(det.image_points - expected, axis=1)
    print(f"{text}: corners in own pattern image off by max {err.max():.4f} px")
    assert err.max() < 0.05


@pytest.mark.parametrize(("ppm", "margin"), [(0.0, 0.0), (-1.0, 0.0), (math.nan, 0.0), (5, -1)])
def test_pattern_image_rejects_bad_scale(ppm: float, margin: float) -> None:
    with pytest.raises(InputError):
        BoardSpec.parse(CHESS).pattern_image(ppm, margin)


# ---------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("pose", list(POSES))
@pytest.mark.parametrize("text", [CHESS, CHARUCO])
def test_accuracy_against_ground_truth(text: str, pose: str) -> None:
    spec, H, image = view(text, pose)
    det = spec.detect(image)
    assert det.ok, det.reason
    assert det.reason == ""
    # The whole board is in view: every corner, each with its own id.
    np.testing.assert_array_equal(det.ids, np.arange(spec.n_corners))
    assert det.image_points.shape == (spec.n_corners, 2)
    assert det.image_points.dtype == np.float64 and det.ids.dtype == np.int64
    np.testing.assert_array_equal(det.object_points, spec.object_points()[det.ids])
    err = corner_errors(spec, H, det)
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"{text} {pose}: corner error rms {rms:.4f} px, max {err.max():.4f} px")
    assert rms < RMS_BOUND_PX
    assert err.max() < MAX_BOUND_PX


@pytest.mark.parametrize("roll", [90.0, 270.0])
def test_tall_chessboard_turned_keeps_its_ids(roll: float) -> None:
    spec = BoardSpec.parse("chessboard:6x9:15mm")  # fewer columns than rows
    H = camera_homography(spec, roll=roll, tilt_x=25.0, distance=380.0)
    det = spec.detect(render(spec, H, seed=int(roll)))
    assert det.ok, det.reason
    assert corner_errors(spec, H, det).max() < MAX_BOUND_PX


@pytest.mark.parametrize(
    "scramble",
    [
        lambda g: g[::-1, ::-1],  # started from the last corner
        lambda g: g[:, ::-1],  # mirrored
        lambda g: g[::-1, :],  # mirrored the other way
        lambda g: g.transpose(1, 0, 2),  # column-major
        lambda g: g.transpose(1, 0, 2)[::-1],  # column-major from another corner
    ],
)
def test_canonical_order_undoes_any_grid_order(
    scramble: Callable[[np.ndarray], np.ndarray],
) -> None:
    """Orders OpenCV has not been seen to return here, but could: all are undone."""
    spec, H, image = view(CHESS, "tilt_y-40")
    truth = true_corners(spec, H, np.arange(spec.n_corners))
    scrambled = np.ascontiguousarray(scramble(truth.reshape(6, 9, 2))).reshape(-1, 2)
    np.testing.assert_array_equal(spec._canonical_order(image, scrambled), truth)


def test_bgr_input_gives_the_same_corners() -> None:
    spec, _, image = view(CHESS, "tilt_x+40")
    grey = spec.detect(image)
    bgr = spec.detect(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    np.testing.assert_allclose(bgr.image_points, grey.image_points, atol=1e-9)


def test_symmetric_chessboard_returns_one_of_the_two_orders() -> None:
    spec = BoardSpec.parse("chessboard:9x7:15mm")
    H = camera_homography(spec, roll=180.0, tilt_y=20.0)
    det = spec.detect(render(spec, H, seed=4))
    assert det.ok, det.reason
    truth = true_corners(spec, H, det.ids)
    err = min(np.abs(det.image_points - truth).max(), np.abs(det.image_points[::-1] - truth).max())
    assert err < MAX_BOUND_PX


def camera_matrix() -> np.ndarray:
    w, h = IMAGE_SIZE
    return np.array([[FOCAL_PX, 0.0, (w - 1) / 2], [0.0, FOCAL_PX, (h - 1) / 2], [0.0, 0.0, 1.0]])


@functools.cache
def undistorted_subpixels(k1: float, k2: float) -> np.ndarray:
    """(960 S, 1280 S, 2) float32: where each sub-pixel of a distorted view looks, in
    the undistorted view's pixels.  Computed per pixel, interpolated for sub-pixels
    (the map is smooth)."""
    w, h = IMAGE_SIZE
    K = camera_matrix()
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    grid = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    dist = np.array([k1, k2, 0.0, 0.0, 0.0])
    und = cv2.undistortPoints(grid, K, dist, P=K, criteria=criteria).reshape(h, w, 2)
    S = SUPERSAMPLE
    su, sv = np.meshgrid((np.arange(w * S) + 0.5) / S - 0.5, (np.arange(h * S) + 0.5) / S - 0.5)
    return cv2.remap(
        und.astype(np.float32),
        su.astype(np.float32),
        sv.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def render_distorted(spec: BoardSpec, H: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """Like `render`, through a lens with radial distortion (k1, k2)."""
    und = undistorted_subpixels(k1, k2)
    texture, origin = spec.pattern_image(TEXTURE_PX_PER_MM, margin_mm=10.0)
    to_texture = texture_matrix(origin, TEXTURE_PX_PER_MM) @ np.linalg.inv(H)
    tex = cv2.perspectiveTransform(und.reshape(-1, 1, 2).astype(np.float64), to_texture)
    tex = tex.reshape(und.shape).astype(np.float32)
    fine = cv2.remap(
        texture.astype(np.float32),
        tex[..., 0],
        tex[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=90.0,
    )
    image = cv2.resize(fine, IMAGE_SIZE, interpolation=cv2.INTER_AREA)
    image = cv2.GaussianBlur(image, (0, 0), 0.6)
    image = image + np.random.default_rng(7).normal(0.0, 2.0, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("text", [CHESS, CHARUCO])
def test_distorted_view_is_still_accurate(text: str) -> None:
    """Lens distortion bends the edges; the refinement works in small local frames."""
    spec = BoardSpec.parse(text)
    k1, k2 = -0.25, 0.08  # a wide-angle webcam: 8 % barrel at the image's corners
    H = camera_homography(spec, distance=220.0, tilt_y=25.0, roll=15.0)
    det = spec.detect(render_distorted(spec, H, k1, k2))
    assert det.ok, det.reason
    K = camera_matrix()
    rays = cv2.undistortPoints(true_corners(spec, H, det.ids).reshape(-1, 1, 2), K, None)
    truth, _ = cv2.projectPoints(
        np.column_stack([rays.reshape(-1, 2), np.ones(len(det.ids))]),
        np.zeros(3),
        np.zeros(3),
        K,
        np.array([k1, k2, 0.0, 0.0, 0.0]),
    )
    err = np.linalg.norm(det.image_points - truth.reshape(-1, 2), axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"{text} distorted (k1 {k1}, k2 {k2}): rms {rms:.4f} px, max {err.max():.4f} px")
    assert rms < RMS_BOUND_PX
    assert err.max() < MAX_BOUND_PX


def test_charuco_half_out_of_view_gives_the_visible_corners() -> None:
    spec = BoardSpec.parse(CHARUCO)
    # Board's centre slid to the image's right edge: its right half is outside.
    H = camera_homography(spec, distance=300.0, tilt_x=20.0, shift_px=(640.0, 0.0))
    image = render(spec, H, seed=5)
    det = spec.detect(image)
    assert det.ok, det.reason
    truth = true_corners(spec, H, np.arange(spec.n_corners))
    inside = (truth[:, 0] > 10) & (truth[:, 0] < IMAGE_SIZE[0] - 10)
    assert 20 <= len(det.ids) < spec.n_corners
    assert set(det.ids) <= set(np.flatnonzero(truth[:, 0] < IMAGE_SIZE[0]))
    assert len(det.ids) >= 0.8 * inside.sum()
    err = corner_errors(spec, H, det)
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"{CHARUCO} half in view: {len(det.ids)} corners, rms {rms:.4f} px, max {err.max():.4f}")
    assert err.max() < MAX_BOUND_PX


def test_charuco_few_corners_is_not_ok_and_says_how_many() -> None:
    spec = BoardSpec.parse(CHARUCO)
    # Only a corner of the board in view.
    H = camera_homography(spec, distance=300.0, shift_px=(760.0, 560.0))
    det = spec.detect(render(spec, H, seed=6))
    assert 0 < len(det.ids) < MIN_CHARUCO_CORNERS
    assert not det.ok
    plural = "s" if len(det.ids) > 1 else ""
    assert (
        det.reason
        == f"only {len(det.ids)} ChArUco corner{plural} found (need {MIN_CHARUCO_CORNERS})"
    )
    assert len(det.image_points) == len(det.object_points) == len(det.ids)


# ---------------------------------------------------------------------- failures


@pytest.mark.parametrize("text", [CHESS, CHARUCO])
def test_too_dark_image_is_not_ok_and_says_dark(text: str) -> None:
    spec = BoardSpec.parse(text)
    H = camera_homography(spec, distance=350.0, tilt_x=20.0)
    det = spec.detect(render(spec, H, levels=(0.0, 20.0), noise=1.0))
    assert not det.ok
    assert "dark" in det.reason and "\n" not in det.reason
    # The chessboard detector gives up; ArUco's adaptive thresholds still find the
    # markers, and those corners come back, flagged.
    assert len(det.image_points) == len(det.object_points) == len(det.ids)


@pytest.mark.parametrize("text", [CHESS, CHARUCO])
@pytest.mark.parametrize(("level", "word"), [(128, "in view"), (255, "overexposed"), (3, "dark")])
def test_blank_image_is_not_ok_with_a_reason(text: str, level: int, word: str) -> None:
    spec = BoardSpec.parse(text)
    det = spec.detect(np.full((480, 640), level, np.uint8))
    assert not det.ok
    assert word in det.reason and "\n" not in det.reason


def test_wrong_chessboard_spec_is_not_ok() -> None:
    _, _, image = view(CHESS, "frontal")
    det = BoardSpec.parse("chessboard:8x6:15mm").detect(image)
    assert not det.ok
    assert det.reason.startswith("no 8x6 chessboard found")


def test_wrong_charuco_dictionary_is_not_ok() -> None:
    _, _, image = view(CHARUCO, "frontal")
    det = BoardSpec.parse("charuco:11x8:15mm:11mm:DICT_4X4_100").detect(image)
    assert not det.ok and det.reason


def test_wrong_charuco_layout_is_not_ok() -> None:
    _, _, image = view(CHARUCO, "frontal")
    det = BoardSpec.parse("charuco:10x8:15mm:11mm").detect(image)
    assert not det.ok
    assert "markers seen" in det.reason


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((48, 64), np.uint16),
        np.zeros((48, 64), np.float32),
        np.zeros((48, 64, 4), np.uint8),
        np.zeros((48, 64, 3, 1), np.uint8),
        np.zeros(64, np.uint8),
        np.zeros((0, 64), np.uint8),
    ],
)
def test_bad_image_raises_input_error_naming_the_shape(image: np.ndarray) -> None:
    with pytest.raises(InputError) as info:
        BoardSpec.parse(CHESS).detect(image)
    assert str(image.shape) in str(info.value)
