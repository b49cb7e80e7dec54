"""The printable board: exact scale, detectable, and a clear error when it does not fit."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.printout import write_board
from scanner.errors import InputError


@pytest.mark.parametrize("text", ["chessboard:9x6:15mm", "charuco:11x8:15mm:11mm"])
def test_png_is_detected_at_its_printed_scale(tmp_path: Path, text: str) -> None:
    spec = BoardSpec.parse(text)
    w_mm, h_mm = write_board(spec, tmp_path / "b.png")
    assert h_mm < w_mm
    img = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    ppm = 600 / 25.4
    assert img.shape[1] == pytest.approx(w_mm * ppm, abs=1)
    small = cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    det = spec.detect(small)
    assert det.ok, det.reason
    # Neighbouring corners are one square apart at 600/4 dpi.
    pts = det.image_points.reshape(-1, 2)
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    step = np.median(gaps[gaps < 2 * np.median(gaps)])
    assert step == pytest.approx(spec.square_mm * ppm / 4, rel=0.01)
    assert b"pHYs" in (tmp_path / "b.png").read_bytes()  # resolution recorded for printing


def test_pdf_page_is_the_paper_size(tmp_path: Path) -> None:
    write_board(BoardSpec.parse("chessboard:9x6:15mm"), tmp_path / "b.pdf")
    data = (tmp_path / "b.pdf").read_bytes()
    box = re.search(rb"/MediaBox \[ *0 0 ([\d.]+) ([\d.]+) *\]", data)
    assert box is not None
    w_pt, h_pt = float(box.group(1)), float(box.group(2))
    assert (w_pt, h_pt) == pytest.approx((297 / 25.4 * 72, 210 / 25.4 * 72), abs=0.5)


def test_too_large_or_wrong_names(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="too large for a4"):
        write_board(BoardSpec.parse("chessboard:20x14:20mm"), tmp_path / "b.pdf")
    with pytest.raises(InputError, match=r"\.pdf or \.png"):
        write_board(BoardSpec.parse("chessboard:9x6:15mm"), tmp_path / "b.jpg")
    with pytest.raises(InputError, match="--page"):
        write_board(BoardSpec.parse("chessboard:9x6:15mm"), tmp_path / "b.pdf", page="b5")
