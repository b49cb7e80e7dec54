"""Tests of scanner.processing.structured: patterns, Gray-code and phase-shift decoding, files.

Synthetic scenes project the patterns through a known smooth camera-to-projector
warp (supersampled, blurred, with ambient and global light, noise), so the true
projector coordinate of every camera pixel is known.  The real captures in
``../shared/realdata/procam-graycode`` are compared with OpenCV's decoder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from scanner.errors import InputError
from scanner.io.capture import decode_folder, read_capture, write_maps
from scanner.processing.structured import (
    REASONS,
    DecodeResult,
    GrayCodeSpec,
    PhaseGraySpec,
    PhaseShiftSpec,
    decode_gray,
    decode_phase,
    parse_projector_size,
    wrapped_phase,
)

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata" / "procam-graycode"

# Synthetic rig: projector and camera sizes (neither a power of two), supersampling.
PW, PH = 320, 240
CW, CH = 400, 300
SS = 3
GAIN = 200.0      # 8-bit levels of a white patch of albedo 1
AMBIENT = 6.0     # levels, room light and camera dark level
BLACK_RATIO = 0.01

# Special regions of the synthetic camera image: (v0, v1, u0, u1).
SHADOW = (20, 60, 20, 90)      # no projector light at all (outside its reach)
DARK_GLOBAL = (20, 60, 150, 220)  # no direct light, but global light from the scene
DIM = (200, 270, 30, 130)      # albedo 0.08
WALL = (150, 250, 350, 395)    # weak direct light, strong light bounced off projector's left


def warp(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True projector (x, y) seen at camera (u, v); pixel centres at integers, both sides."""
    x = 10.0 + 0.72 * u + 6.0 * np.sin(2 * np.pi * v / 300.0) + 2e-4 * (u - 200.0) ** 2
    y = 8.0 + 0.72 * v + 5.0 * np.sin(2 * np.pi * u / 400.0)
    return x, y


def region(r: tuple[int, int, int, int]) -> np.ndarray:
    m = np.zeros((CH, CW), bool)
    m[r[0]:r[1], r[2]:r[3]] = True
    return m


def truth() -> tuple[np.ndarray, np.ndarray]:
    """(CH, CW) true projector x and y at camera pixel centres."""
    v, u = np.mgrid[0:CH, 0:CW].astype(np.float64)
    return warp(u, v)


def render(patterns: list[np.ndarray], *, noise: float = 1.0, blur: float = 0.7,
           special: bool = True, seed: int = 0) -> list[np.ndarray]:
    """Camera images (CH, CW) uint8 of the scene under each projector pattern."""
    rng = np.random.default_rng(seed)
    # Rendered with a margin, blurred, then cropped: the blur sees the scene beyond the
    # image edge, as a real camera does, instead of a mirrored copy.
    pad = 8
    off = (np.arange(SS) + 0.5) / SS - 0.5
    vs = (np.arange(-pad, CH + pad)[:, None] + off[None, :]).ravel()
    us = (np.arange(-pad, CW + pad)[:, None] + off[None, :]).ravel()
    x, y = warp(us[None, :], vs[:, None])
    # Projector pixel j covers [j - 0.5, j + 0.5): nearest pixel, like a real projector.
    jx = np.floor(x + 0.5).astype(np.intp)
    jy = np.floor(y + 0.5).astype(np.intp)
    inside = (jx >= 0) & (jx < PW) & (jy >= 0) & (jy < PH)
    jx, jy = np.clip(jx, 0, PW - 1), np.clip(jy, 0, PH - 1)

    albedo = np.ones((CH, CW))
    glob_gain = 5.0 + 20.0 * np.linspace(0.0, 1.0, CW)[None, :] * np.ones((CH, 1))
    wall_gain = np.zeros((CH, CW))
    direct_on = np.ones((CH, CW))
    if special:
        albedo[region(DIM)] = 0.08
        albedo[region(WALL)] = 0.25
        wall_gain[region(WALL)] = 80.0
        direct_on[region(SHADOW) | region(DARK_GLOBAL)] = 0.0
        glob_gain[region(SHADOW)] = 0.0
    out = []
    for pat in patterns:
        lit = BLACK_RATIO + (1 - BLACK_RATIO) * pat.astype(np.float64) / 255.0
        e = np.where(inside, lit[jy, jx], 0.0)
        e = e.reshape(CH + 2 * pad, SS, CW + 2 * pad, SS).mean(axis=(1, 3))
        e = cv2.GaussianBlur(e, (0, 0), blur) if blur > 0 else e
        e = e[pad:-pad, pad:-pad]
        img = AMBIENT + GAIN * albedo * direct_on * e
        img += glob_gain * lit.mean()               # global light from the whole scene
        img += wall_gain * lit[:, : PW // 3].mean()  # light bounced off the projector's left
        img += rng.normal(0.0, noise, img.shape)
        out.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="module")
def gray_scene() -> tuple[GrayCodeSpec, list[np.ndarray]]:
    spec = GrayCodeSpec(PW, PH)
    return spec, render(spec.patterns())


# --------------------------------------------------------------------------- patterns


@pytest.mark.parametrize("size", [(1024, 768), (800, 600), (1280, 720), (37, 5)])
def test_patterns_identical_to_opencv(size: tuple[int, int]) -> None:
    w, h = size
    spec = GrayCodeSpec(w, h)
    ok, ref = cv2.structured_light.GrayCodePattern.create(w, h).generate()
    assert ok
    pats = spec.patterns()
    assert spec.n_images == len(ref) + 2 == len(pats)
    assert spec.col_bits + spec.row_bits == len(ref) // 2
    for i, (a, b) in enumerate(zip(ref, pats[:-2], strict=True)):
        assert a.shape == b.shape == (h, w) and b.dtype == np.uint8
        assert np.array_equal(a, b), f"pattern {i} of {w}x{h} differs from OpenCV's"
    assert (pats[-2] == 255).all() and (pats[-1] == 0).all()


def test_centred_codes_are_symmetric() -> None:
    spec = GrayCodeSpec(800, 600, centred=True)
    assert (spec.col_offset, spec.row_offset) == (112, 212)
    cols, rows = spec.stripes()
    for lines in (cols, rows):
        # Reflected Gray code on a centred range: the MSB flips under the mirror,
        # every other bit is mirror-symmetric, so stripe boundaries are symmetric.
        assert np.array_equal(lines[0], ~lines[0][::-1])
        assert np.array_equal(lines[1:], lines[1:, ::-1])
    plain = GrayCodeSpec(800, 600).stripes()[0]
    assert not np.array_equal(plain[1:], plain[1:, ::-1])


@pytest.mark.parametrize("centred", [False, True])
@pytest.mark.parametrize("size", [(1024, 768), (800, 600), (37, 5)])
def test_patterns_round_trip(size: tuple[int, int], centred: bool) -> None:
    spec = GrayCodeSpec(*size, centred=centred)
    res = decode_gray(spec.patterns(), spec)
    yy, xx = np.mgrid[0:size[1], 0:size[0]]
    assert res.mask.all()
    assert np.array_equal(res.proj_x, xx) and np.array_equal(res.proj_y, yy)
    assert res.proj_x.dtype == np.float32 and res.confidence.min() == pytest.approx(1.0)


def test_decoding_with_wrong_centring_is_out_of_range() -> None:
    spec = GrayCodeSpec(800, 600, centred=True)
    res = decode_gray(spec.patterns(), GrayCodeSpec(800, 600))
    # Columns decode shifted by the offset; those pushed past the edge are flagged.
    assert res.invalid_reasons["out_of_range"].any()
    assert np.nanmax(res.proj_x) < 800


# --------------------------------------------------------------------------- Gray decoding


def test_gray_synthetic_scene(gray_scene: tuple[GrayCodeSpec, list[np.ndarray]]) -> None:
    spec, imgs = gray_scene
    res = decode_gray(imgs, spec, black_ratio=BLACK_RATIO)
    tx, ty = truth()
    special = region(SHADOW) | region(DARK_GLOBAL) | region(DIM) | region(WALL)
    normal = ~special
    ok = res.mask & normal
    print(f"\nsynthetic Gray: {res.summary()}")
    assert ok.sum() >= 0.8 * normal.sum()
    for got, want in ((res.proj_x, tx), (res.proj_y, ty)):
        err = np.abs(got[ok] - want[ok])
        assert err.max() <= 1.0  # a pixel straddling a stripe edge may take either column
        # Pixel-centre convention: the decoded integer is the nearest projector pixel centre.
        assert np.mean(got[ok] == np.round(want[ok])) >= 0.97
    # Each axis stands on its own; the mask is where both are valid.
    assert np.array_equal(res.mask, np.isfinite(res.proj_x) & np.isfinite(res.proj_y))
    assert np.all(res.confidence[~res.mask] == 0)
    assert (res.confidence[res.mask] > 0).all() and (res.confidence <= 1).all()

    # No projector light at all: shadow.  Global light but no direct light: never decoded.
    assert res.invalid_reasons["shadow"][region(SHADOW)].mean() >= 0.99
    assert not res.mask[region(DARK_GLOBAL)].any()
    dim = res.mask & region(DIM)
    assert dim.sum() >= 0.3 * region(DIM).sum()
    assert np.abs(res.proj_x[dim] - tx[dim]).max() <= 1.0

    # Disjoint reasons that, with the valid pixels, cover the image.
    c = res.counts
    assert c["valid"] + sum(c[r] for r in REASONS) == c["total"] == CH * CW
    stack = np.stack([res.invalid_reasons[r] for r in REASONS] + [res.mask])
    assert (stack.sum(axis=0) == 1).all()


def test_robust_classification_rejects_indirect_light(
        gray_scene: tuple[GrayCodeSpec, list[np.ndarray]]) -> None:
    spec, imgs = gray_scene
    tx, _ = truth()
    wall = region(WALL)
    naive = decode_gray(imgs, spec, robust=False)
    robust = decode_gray(imgs, spec, black_ratio=BLACK_RATIO)

    def wrong(res: DecodeResult) -> float:
        ok = res.mask & wall
        return float(np.mean(np.abs(res.proj_x[ok] - tx[ok]) > 1.0)) if ok.any() else 0.0

    print(f"\nwall: sign-only decodes {np.mean(naive.mask[wall]):.0%} of it, "
          f"{wrong(naive):.0%} wrong; robust decodes {np.mean(robust.mask[wall]):.0%}, "
          f"{wrong(robust):.1%} wrong")
    # The scene really fools the sign test there (the bounced light beats the direct light) ...
    assert wrong(naive) >= 0.5
    # ... and the robust classification refuses those bits instead of guessing.
    assert wrong(robust) <= 0.01
    assert robust.invalid_reasons["indirect"][wall].mean() >= 0.5
    g = robust.global_light[wall].mean()
    d = robust.direct[wall].mean()
    assert g > d > 0


def test_sixteen_bit_and_bgr_match_eight_bit(
        gray_scene: tuple[GrayCodeSpec, list[np.ndarray]]) -> None:
    spec, imgs = gray_scene
    ref = decode_gray(imgs, spec)
    for other in ([im.astype(np.uint16) * 257 for im in imgs],
                  [cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) for im in imgs]):
        res = decode_gray(other, spec)
        assert np.array_equal(res.mask, ref.mask)
        assert np.array_equal(res.proj_x, ref.proj_x, equal_nan=True)
        assert np.array_equal(res.proj_y, ref.proj_y, equal_nan=True)
        np.testing.assert_allclose(res.confidence, ref.confidence, atol=1e-5)
        for r in REASONS:
            assert np.array_equal(res.invalid_reasons[r], ref.invalid_reasons[r]), r


def test_thresholds_act(gray_scene: tuple[GrayCodeSpec, list[np.ndarray]]) -> None:
    spec, imgs = gray_scene
    low = decode_gray(imgs, spec, contrast_threshold=1.0)
    high = decode_gray(imgs, spec, contrast_threshold=10.0)
    assert high.counts["valid"] < low.counts["valid"]
    assert high.counts["ambiguous"] > low.counts["ambiguous"]
    dark = decode_gray(imgs, spec, shadow_threshold=30.0)
    assert dark.counts["shadow"] > decode_gray(imgs, spec).counts["shadow"]


def test_decode_rejects_bad_input() -> None:
    spec = GrayCodeSpec(16, 8)
    pats = spec.patterns()
    with pytest.raises(InputError, match=r"got 15 images; a 16x8 Gray-code capture has 16"):
        decode_gray(pats[:-1], spec)
    bad = [*pats[:-1], np.zeros((10, 10), np.uint8)]
    with pytest.raises(InputError, match=r"image 15 is 10x10 but image 0 is 16x8"):
        decode_gray(bad, spec)
    with pytest.raises(InputError, match="contrast_threshold"):
        decode_gray(pats, spec, contrast_threshold=-1)
    with pytest.raises(InputError, match="projector width"):
        GrayCodeSpec(1, 32)


# --------------------------------------------------------------------------- phase shift


@pytest.mark.parametrize(("steps", "period", "centred"),
                         [(3, 16.0, False), (4, 16.0, False), (6, 12.5, False), (4, 32.0, True),
                          (4, 16.0, True), (5, 64.0, False)])
def test_phase_patterns_round_trip(steps: int, period: float, centred: bool) -> None:
    spec = PhaseGraySpec(200, 120, steps=steps, period_px=period, centred=centred)
    pats = spec.patterns()
    assert len(pats) == spec.n_images == spec.gray.n_images + 2 * steps
    res = decode_phase(pats, spec)
    yy, xx = np.mgrid[0:120, 0:200]
    assert res.mask.all()
    # 8-bit fringes quantise the phase; every pixel, period boundaries included, is close.
    assert np.abs(res.proj_x - xx).max() < 0.05
    assert np.abs(res.proj_y - yy).max() < 0.05


@pytest.mark.parametrize("shift", [3, 10])
def test_phase_unwrapping_survives_a_shifted_code(shift: int) -> None:
    """Gray code off by some columns (blur, a period boundary): right period or flagged."""
    spec = PhaseGraySpec(200, 120, steps=4, period_px=16.0)
    pats = spec.patterns()
    n_col = 2 * spec.gray.col_bits
    # Column patterns shifted right by `shift` projector pixels: each code is read `shift` late.
    pats[:n_col] = [np.roll(p, shift, axis=1) for p in pats[:n_col]]
    res = decode_phase(pats, spec)
    xx = np.mgrid[0:120, 0:200][1][:, shift:]
    got, ok = res.proj_x[:, shift:], res.mask[:, shift:]
    assert np.all(np.abs(got[ok] - xx[ok]) < 0.05)  # never a wrong period
    if shift < 16 / 4:
        assert ok.mean() >= 0.6
    else:  # past a quarter period every pixel is flagged rather than guessed
        assert not ok.any() and res.invalid_reasons["unwrap"][:, shift:].all()


def test_wrapped_phase_formula() -> None:
    phi = np.linspace(0, 2 * np.pi, 50, endpoint=False).reshape(5, 10)
    for n in (3, 4, 7):
        imgs = [40.0 + 25.0 * np.cos(phi - 2 * np.pi * k / n) for k in range(n)]
        ph, mod, off = wrapped_phase(imgs)
        dphi = np.angle(np.exp(1j * (ph - phi)))
        assert np.abs(dphi).max() < 1e-5
        np.testing.assert_allclose(mod, 25.0, rtol=1e-5)
        np.testing.assert_allclose(off, 40.0, rtol=1e-5)
    with pytest.raises(InputError):
        wrapped_phase(imgs[:2])


def test_phase_shift_subpixel_accuracy() -> None:
    spec = PhaseGraySpec(PW, PH, steps=4, period_px=16.0)
    # Blur of 1 camera px (0.7 projector px): a projector slightly out of focus, whose
    # pixel grid no longer shows (in focus, the phase steps from pixel to pixel).
    imgs = render(spec.patterns(), noise=0.5, blur=1.0, special=False, seed=3)
    res = decode_phase(imgs, spec)
    tx, ty = truth()
    ok = res.mask
    assert ok.mean() >= 0.95
    ex, ey = res.proj_x[ok] - tx[ok], res.proj_y[ok] - ty[ok]
    rms_x, rms_y = np.sqrt(np.mean(ex**2)), np.sqrt(np.mean(ey**2))
    gray = decode_gray(imgs[:spec.gray.n_images], spec.gray)
    g = gray.mask
    rms_g = np.sqrt(np.mean((gray.proj_x[g] - tx[g]) ** 2))
    print(f"\nphase shift RMS error: x {rms_x:.4f} px, y {rms_y:.4f} px "
          f"(max {np.abs(ex).max():.3f}, {np.abs(ey).max():.3f}); Gray code alone {rms_g:.3f} px")
    assert rms_x < 0.05 and rms_y < 0.05
    assert np.abs(ex).max() < 0.3 and np.abs(ey).max() < 0.3  # no period jumps
    assert rms_x < rms_g / 4


def test_phase_spec_validation() -> None:
    with pytest.raises(InputError, match="at least 3"):
        PhaseShiftSpec(64, 32, steps=2)
    with pytest.raises(InputError, match="period"):
        PhaseShiftSpec(64, 32, period_px=2.0)
    with pytest.raises(InputError, match="axis"):
        PhaseShiftSpec(64, 32, axis="z")
    fr = PhaseShiftSpec(64, 32, steps=4, period_px=8.0, axis="y").patterns()
    assert len(fr) == 4 and fr[0].shape == (32, 64)
    assert np.array_equal(fr[0][:, 0], fr[0][:, 63])  # rows coded: constant along a row
    assert fr[0][0, 0] == 255 and fr[2][0, 0] == 0   # phase 0 at pixel 0, shift pi is dark


# --------------------------------------------------------------------------- files


def _write(folder: Path, images: list[np.ndarray], ext: str = ".png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(images):
        assert cv2.imwrite(str(folder / f"img_{i}{ext}"), im)


def test_read_capture_and_decode_folder(tmp_path: Path) -> None:
    spec = GrayCodeSpec(48, 20, centred=True)
    pats = spec.patterns()
    _write(tmp_path / "cap", pats)  # img_2 sorts before img_10: natural order
    (tmp_path / "cap" / "notes.txt").write_text("ignored")
    imgs = read_capture(tmp_path / "cap", spec)
    assert all(np.array_equal(a, b) for a, b in zip(imgs, pats, strict=True))
    out = tmp_path / "maps.npz"
    res = decode_folder(tmp_path / "cap", (48, 20), centred=True, out=out)
    assert res.mask.all()
    with np.load(out) as z:
        assert z["proj_x"].dtype == np.float32 and z["mask"].dtype == bool
        assert np.array_equal(z["proj_x"], res.proj_x) and np.array_equal(z["mask"], res.mask)
        assert tuple(z["projector_size"]) == (48, 20)
    png = cv2.imread(str(tmp_path / "maps.png"))
    assert png.shape == (20, 96, 3)
    assert not list(tmp_path.glob(".tmp-*"))


def test_write_maps_marks_invalid_black(tmp_path: Path,
                                        gray_scene: tuple[GrayCodeSpec, list[np.ndarray]]
                                        ) -> None:
    spec, imgs = gray_scene
    res = decode_gray(imgs, spec)
    write_maps(res, tmp_path / "m.npz", tmp_path / "m.png")
    png = cv2.imread(str(tmp_path / "m.png"))
    left, right = png[:, :CW], png[:, CW:]
    assert (left[~np.isfinite(res.proj_x)] == 0).all()
    assert (right[~np.isfinite(res.proj_y)] == 0).all()
    assert (left[np.isfinite(res.proj_x)].max(axis=1) > 0).all()
    with pytest.raises(InputError, match="does not exist"):
        write_maps(res, tmp_path / "nowhere" / "m.npz", tmp_path / "m.png")


def test_parse_projector_size() -> None:
    assert parse_projector_size("1024x768") == (1024, 768)
    assert parse_projector_size(" 800 X 600 ") == (800, 600)
    with pytest.raises(InputError, match=r"projector size '1024' is not WIDTHxHEIGHT"):
        parse_projector_size("1024")
    with pytest.raises(InputError, match="projector height must be 2 to 32768"):
        parse_projector_size("1024x1")


def test_read_capture_errors(tmp_path: Path) -> None:
    spec = GrayCodeSpec(16, 8)
    pats = spec.patterns()
    with pytest.raises(InputError, match=r"capture folder .*missing does not exist"):
        read_capture(tmp_path / "missing", spec)
    _write(tmp_path / "short", pats[:-1])
    with pytest.raises(InputError) as ei:
        read_capture(tmp_path / "short", spec)
    msg = str(ei.value)
    assert "\n" not in msg and "short holds 15 images" in msg
    assert "a 16x8 Gray-code capture has 16 (7 patterns, their inverses, white, black)" in msg
    _write(tmp_path / "mixed", [*pats[:-1], np.zeros((16, 16), np.uint8)])
    with pytest.raises(InputError, match=r"img_15.png is 16x16 but img_0.png is 16x8"):
        read_capture(tmp_path / "mixed", spec)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        read_capture(tmp_path / "afile", spec)
    with pytest.raises(InputError, match=r"holds 16 images; a 16x8 Gray-code \+ 4-step"):
        read_capture(tmp_path / "mixed", PhaseGraySpec(16, 8, period_px=4.0))


# --------------------------------------------------------------------------- real captures

OPENCV_WHITE = 5   # OpenCV's default: a bit needs |pattern - inverse| >= 5 levels
OPENCV_BLACK = 10  # lowered from the default 40: the board's black squares have white-black ~10
STEP = 4           # OpenCV is decoded on every 4th pixel in x and y (per-pixel calls are slow)


@dataclass(frozen=True)
class RealCapture:
    name: str
    images: list[np.ndarray]
    result: DecodeResult   # ours, default settings
    board: np.ndarray      # (H, W) bool: inside the convex hull of the board's corners
    cv_valid: np.ndarray   # OpenCV on the STEP grid: valid, x, y
    cv_x: np.ndarray
    cv_y: np.ndarray


def opencv_decode(imgs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's decode on the STEP grid: valid mask and (x, y), like its own decode() uses it."""
    gcp = cv2.structured_light.GrayCodePattern.create(1024, 768)
    gcp.setWhiteThreshold(OPENCV_WHITE)
    gcp.setBlackThreshold(OPENCV_BLACK)
    pats = imgs[:40]
    h, w = imgs[0].shape
    vs, us = np.arange(0, h, STEP), np.arange(0, w, STEP)
    valid = np.zeros((len(vs), len(us)), bool)
    xy = np.zeros((len(vs), len(us), 2), np.int64)
    for i, v in enumerate(vs):
        for j, u in enumerate(us):
            err, p = gcp.getProjPixel(pats, int(u), int(v))
            valid[i, j] = not err
            xy[i, j] = p
    # OpenCV's decode() also drops shadows: white - black must exceed the black threshold.
    wb = imgs[40].astype(np.int32) - imgs[41].astype(np.int32)
    valid &= (wb > OPENCV_BLACK)[::STEP, ::STEP]
    return valid, xy[..., 0], xy[..., 1]


@pytest.fixture(scope="module", params=["capture_0", "capture_1"])
def real_capture(request: pytest.FixtureRequest) -> RealCapture:
    folder = REAL / request.param
    if not folder.is_dir():
        pytest.skip(f"real Gray-code captures not found at {folder.resolve()}")
    spec = GrayCodeSpec(1024, 768)
    imgs = read_capture(folder, spec)
    res = decode_gray(imgs, spec)
    white = imgs[spec.white_index]
    found, corners = cv2.findChessboardCorners(white, (9, 7))
    assert found, f"board not found in {folder}"
    hull = cv2.convexHull(corners.reshape(-1, 2)).astype(np.int32)
    board = np.zeros(white.shape, np.uint8)
    cv2.fillConvexPoly(board, hull, 1)
    return RealCapture(request.param, imgs, res, board.astype(bool), *opencv_decode(imgs))


def test_real_capture_agrees_with_opencv(real_capture: RealCapture) -> None:
    rc, res = real_capture, real_capture.result
    ours = res.mask[::STEP, ::STEP]
    sub_board = rc.board[::STEP, ::STEP]
    both = ours & rc.cv_valid
    same = (res.proj_x[::STEP, ::STEP] == rc.cv_x) & (res.proj_y[::STEP, ::STEP] == rc.cv_y)
    agree = same[both].mean()
    n_ours, n_cv = int((ours & sub_board).sum()), int((rc.cv_valid & sub_board).sum())
    print(f"\n{rc.name}: {res.summary()}\n  on every {STEP}th pixel: both valid {both.sum()}, "
          f"agree {100 * agree:.2f} %; on the board ours {n_ours}, OpenCV {n_cv} "
          f"(white {OPENCV_WHITE}, black {OPENCV_BLACK})")
    assert both.sum() > 1000
    assert agree >= 0.99
    assert n_ours >= n_cv


def test_real_capture_reproduces_opencv_with_its_thresholds(real_capture: RealCapture) -> None:
    """Sign-only decoding with OpenCV's thresholds is OpenCV's decoder, pixel for pixel."""
    rc = real_capture
    spec = GrayCodeSpec(1024, 768)
    # OpenCV keeps white - black > 10, i.e. >= 11 on integer levels.
    kw = {"contrast_threshold": OPENCV_WHITE, "shadow_threshold": OPENCV_BLACK + 1}
    same = decode_gray(rc.images, spec, robust=False, **kw)
    sub = (slice(None, None, STEP), slice(None, None, STEP))
    assert np.array_equal(same.mask[sub], rc.cv_valid)
    ok = rc.cv_valid
    assert np.array_equal(same.proj_x[sub][ok], rc.cv_x[ok])
    assert np.array_equal(same.proj_y[sub][ok], rc.cv_y[ok])
    robust = decode_gray(rc.images, spec, **kw)
    n_cv = int((rc.cv_valid & rc.board[sub]).sum())
    n_rob = int((robust.mask[sub] & rc.board[sub]).sum())
    print(f"\n{rc.name}, OpenCV's thresholds, on the board: OpenCV {n_cv}, ours robust {n_rob}")
    # The robust tests only ever refuse bits; they never overturn the sign.
    assert not (robust.mask & ~same.mask).any()
    assert n_rob >= 0.97 * n_cv


def test_real_capture_board_is_smooth(real_capture: RealCapture) -> None:
    """The board is flat: its decoded map is a smooth function of the camera pixel."""
    res, board = real_capture.result, real_capture.board
    ok = res.mask & board
    v, u = np.nonzero(ok)
    assert len(u) >= 0.3 * board.sum()
    a, b = u / 640.0 - 1.0, v / 512.0 - 1.0
    # A cubic in (u, v) absorbs the perspective and the lens distortion over the board.
    feats = np.stack([a**i * b**j for i in range(4) for j in range(4 - i)], axis=1)
    target = np.stack([res.proj_x[ok], res.proj_y[ok]], axis=1).astype(np.float64)
    keep = np.ones(len(u), bool)
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(feats[keep], target[keep], rcond=None)
        resid = np.abs(feats @ coef - target).max(axis=1)
        keep = resid < 3.0
    far = np.mean(resid > 1.5)
    print(f"\n{real_capture.name}: {len(u)} board pixels decoded; {100 * far:.3f} % more than "
          f"1.5 px off a smooth fit, RMS {np.sqrt(np.mean(resid[keep] ** 2)):.2f} px")
    assert far <= 0.005
