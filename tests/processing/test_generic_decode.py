"""Decoding any pattern sequence: synthetic captures with known truth, and the real captures."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from scanner.errors import InputError
from scanner.processing.structured.generic import decode_sequence
from scanner.processing.structured.gray import GrayCodeSpec, decode_gray
from scanner.processing.structured.sequence import (
    FlatBlock,
    GrayBlock,
    PatternSequence,
    PhaseBlock,
    load_sequence,
)

REALDATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata"
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _seen(seq: PatternSequence, seed: int = 0, noise: float = 1.0) -> list[np.ndarray]:
    """A camera that sees the projector pixel for pixel: ambient, gain, noise, 8 bits."""
    rng = np.random.default_rng(seed)
    out = []
    for p in seq.patterns():
        img = 20.0 + 0.75 * p.astype(np.float64) + rng.normal(0.0, noise, p.shape)
        out.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return out


def _truth(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def test_gray_code_with_inverses_decodes_every_pixel_exactly() -> None:
    seq = load_sequence("opencv-graycode", (256, 128))
    res = decode_sequence(_seen(seq), seq)
    x, y = _truth(seq.projector)
    assert res.mask.all()
    np.testing.assert_array_equal(res.proj_x, x)
    np.testing.assert_array_equal(res.proj_y, y)


def test_two_frequency_phase_shift_unwraps_temporally() -> None:
    # SLStudio's calibration order: 16 periods then one, on both axes.
    seq = load_sequence("slstudio-calibration", (456, 285))
    res = decode_sequence(_seen(seq), seq)
    x, y = _truth(seq.projector)
    assert res.mask.mean() > 0.99
    m = res.mask
    assert np.sqrt(np.mean((res.proj_x[m] - x[m]) ** 2)) < 0.1
    assert np.sqrt(np.mean((res.proj_y[m] - y[m]) ** 2)) < 0.1


def test_gray_code_guides_the_phase() -> None:
    # kamino410's order: two phase frequencies and a coarse Gray code of half-step cells.
    w, h, step = 480, 270, 60
    third = (-120.0, 0.0, 120.0)
    seq = PatternSequence("k", (w, h), (
        PhaseBlock("x", 3, step / 3, third), PhaseBlock("x", 3, step / 2, third),
        PhaseBlock("y", 3, step / 3, third), PhaseBlock("y", 3, step / 2, third),
        GrayBlock("x", cell_px=step // 2), GrayBlock("y", cell_px=step // 2),
        FlatBlock("white"), FlatBlock("black")))
    res = decode_sequence(_seen(seq, seed=3), seq)
    x, y = _truth(seq.projector)
    m = res.mask
    assert m.mean() > 0.98
    assert np.sqrt(np.mean((res.proj_x[m] - x[m]) ** 2)) < 0.1
    assert np.sqrt(np.mean((res.proj_y[m] - y[m]) ** 2)) < 0.1
    # Without the Gray code a single-frequency phase cannot be unwrapped: said so.
    alone = PatternSequence("p", (w, h), (PhaseBlock("x", 3, step / 3, third),))
    bad = decode_sequence(_seen(alone), alone)
    assert not bad.mask.any() and bad.invalid_reasons["unwrap"].mean() > 0.9


def test_gray_without_inverses_one_axis_coarse_cells() -> None:
    seq = load_sequence("slstudio-gray", (300, 40))
    res = decode_sequence(_seen(seq), seq)
    x, _ = _truth(seq.projector)
    assert res.mask.mean() > 0.99
    np.testing.assert_array_equal(res.proj_x[res.mask], (x // 2 * 2 + 0.5)[res.mask])
    assert np.isnan(res.proj_y).all()
    dark = [np.zeros_like(f) for f in _seen(seq)]
    assert decode_sequence(dark, seq).invalid_reasons["shadow"].all()
    with pytest.raises(InputError, match="12 frames"):
        decode_sequence(_seen(seq)[:5], seq)


def _real(folder: str, pattern: str) -> list[np.ndarray]:
    where = REALDATA / folder
    if not where.is_dir():
        if ON_CI:
            pytest.fail(f"real data missing: {where}")
        pytest.skip(f"real data missing: {where}")
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(where.glob(pattern))]


def test_real_opencv_capture_agrees_with_the_gray_decoder() -> None:
    images = _real("procam-graycode/capture_0", "graycode_*.png")
    generic = decode_sequence(images, load_sequence("opencv-graycode", (1024, 768)))
    own = decode_gray(images, GrayCodeSpec(1024, 768))
    both = generic.mask & own.mask
    assert both.sum() > 0.3 * own.mask.sum()
    agree = (generic.proj_x[both] == own.proj_x[both]) & (generic.proj_y[both] == own.proj_y[both])
    assert agree.mean() > 0.97


def _monotonic_share(proj: np.ndarray, mask: np.ndarray, axis: int) -> float:
    d = np.diff(np.where(mask, proj, np.nan), axis=axis)
    d = d[np.isfinite(d) & (d != 0)]  # a projector column spans several camera pixels
    return float(max((d > 0).mean(), (d < 0).mean()))


def test_real_skull_and_slstudio_board_decode_to_smooth_maps() -> None:
    skull = _real("slstudio/skull_gray", "*.png")
    res = decode_sequence(skull, load_sequence("slstudio-gray"))
    lit = ~res.invalid_reasons["shadow"]
    assert res.mask.sum() > 0.5 * lit.sum()  # measured: 59 % of the lit pixels (the skull)
    # Columns of the projector run one way across the camera image.
    assert _monotonic_share(res.proj_x, res.mask, axis=1) > 0.7
    board = _real("slstudio/calibration/calseq1", "frameSeq_*.png")
    cal = decode_sequence(board, load_sequence("slstudio-calibration"))
    assert cal.mask.mean() > 0.4  # measured 0.55
    for proj, axis in ((cal.proj_x, 1), (cal.proj_y, 0)):  # measured 0.92, 0.96
        assert _monotonic_share(proj, cal.mask, axis) > 0.85


def test_real_kamino410_capture_unwraps_with_its_gray_code() -> None:
    # Its shifts are added to the phase: with the preset's signs the phase rises along x
    # and wraps at the Gray cells' edges (with the other signs 56 % failed to unwrap).
    images = _real("phaseshift/object1", "pat*.png")
    res = decode_sequence(images, load_sequence("kamino410"))
    assert res.mask.mean() > 0.4  # measured 0.55 (25 % shadow, 17 % low contrast)
    assert res.invalid_reasons["unwrap"].mean() < 0.05  # measured 0.016
    assert _monotonic_share(res.proj_x, res.mask, 1) > 0.85  # measured 0.94
    assert _monotonic_share(res.proj_y, res.mask, 0) > 0.85  # measured 0.97


def test_decode_command_takes_a_sequence(tmp_path: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from cliutil import assert_one_line_error, triscan

    skull = REALDATA / "slstudio" / "skull_gray"
    if not skull.is_dir():
        if ON_CI:
            pytest.fail(f"real data missing: {skull}")
        pytest.skip(f"real data missing: {skull}")
    proc = triscan("decode", str(skull), "--sequence", "slstudio-gray", "--out", "s.npz",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    maps = np.load(tmp_path / "s.npz")
    assert np.isfinite(maps["proj_x"]).mean() > 0.1 and (tmp_path / "s.png").is_file()
    assert "shadow" in proc.stderr + proc.stdout
    (tmp_path / "seq.json").write_text(json.dumps(load_sequence("slstudio-gray").to_dict()))
    again = triscan("decode", str(skull), "--sequence", "seq.json", "--out", "t.npz",
                    cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert np.array_equal(np.load(tmp_path / "t.npz")["proj_x"], maps["proj_x"], equal_nan=True)
    assert_one_line_error(triscan("decode", str(skull), "--sequence", "opencv-graycode",
                                  cwd=tmp_path), "holds 12 images", "42 frames")
    assert_one_line_error(triscan("decode", str(skull), "--sequence", "zebra", cwd=tmp_path),
                          "no such preset")
    assert_one_line_error(triscan("decode", str(skull), cwd=tmp_path), "--projector-size")
