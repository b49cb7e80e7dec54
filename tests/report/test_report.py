"""The calibration report PNG: it is written, looks like a picture, and survives bad data."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.report import ReportData, render_report, write_report
from scanner.errors import InputError


def _rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _plausible(seed: int = 0) -> ReportData:
    """A calibration's worth of synthetic figures, some views rejected, two lasers."""
    rng = np.random.default_rng(seed)
    W, H = 1280, 960
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 35.0
    grid -= grid.mean(axis=0)
    corners = [grid + rng.uniform([200, 150], [1080, 810]) + rng.normal(0, 0.5, grid.shape)
               for _ in range(15)]
    corners[4] = corners[4].reshape(-1, 1, 2)  # OpenCV's (K, 1, 2) is accepted too
    rms = rng.uniform(0.15, 0.45, 15)
    rms[2], rms[9], rms[12] = 3.1, np.nan, 25.0
    used = np.isfinite(rms) & (rms < 1.0)
    R = _rot_x(115.0)  # table -> camera: table 320 mm ahead, below the camera, tilted
    t = np.array([0.0, 120.0, 320.0])
    angles = np.arange(0.0, 360.0, 20.0)
    b = np.array([40.0, -25.0, 5.0])
    model = np.array([R @ (_rot_z(a) @ b) + t for a in angles])
    observed = model + rng.normal(0, 0.3, model.shape)
    return ReportData(
        image_size=(W, H),
        corners=corners,
        view_rms_px=rms,
        view_used=used,
        rms_px=float(np.sqrt(np.mean(rms[used] ** 2))),
        coverage_hint="no corners yet in: top-left",
        laser_residuals_mm={"left": rng.normal(0, 0.05, 3000), "right": rng.normal(0, 0.08, 2000)},
        laser_rms_mm={"left": 0.05, "right": 0.08},
        laser_outlier_fraction={"left": 0.01, "right": 0.05},
        axis_point_mm=t,
        axis_direction=R[:, 2],
        board_origins_mm=observed,
        board_model_origins_mm=model,
        angles_deg=angles,
        axis_residual_mm=float(np.sqrt(np.mean(np.sum((observed - model) ** 2, axis=1)))),
        notes=["fx 1420.3 fy 1419.8 px", "WARNING: view 12 rejected (RMS 25 px) " * 4],
    )


def _empty() -> ReportData:
    return ReportData(
        image_size=(640, 480),
        corners=[],
        view_rms_px=np.zeros(0),
        view_used=np.zeros(0, dtype=bool),
        rms_px=math.nan,
        coverage_hint="",
        laser_residuals_mm={},
        laser_rms_mm={},
        laser_outlier_fraction={},
        axis_point_mm=np.full(3, np.nan),
        axis_direction=np.zeros(3),
        board_origins_mm=np.zeros((0, 3)),
        board_model_origins_mm=np.zeros((0, 3)),
        angles_deg=np.zeros(0),
        axis_residual_mm=math.nan,
    )


def _read_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"cv2 cannot read {path}"
    h, w = img.shape[:2]
    assert abs(w - 1600) <= 50 and abs(h - 1100) <= 50, (w, h)
    return img


def _colour_count(img: np.ndarray) -> int:
    """Distinct colours after quantising each channel to 16 levels."""
    q = (img // 16).reshape(-1, 3).astype(np.int32)
    return len(np.unique(q[:, 0] * 256 + q[:, 1] * 16 + q[:, 2]))


def test_plausible_report_is_a_colourful_png(tmp_path: Path) -> None:
    path = tmp_path / "report.png"
    write_report(_plausible(), path)
    img = _read_png(path)
    assert _colour_count(img) > 200  # heat map, bars, histograms, angle colours
    assert float(img.std()) > 20.0
    non_white = np.any(img < 240, axis=2).mean()
    assert 0.05 < non_white < 0.9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.png"]  # no temp file left


def test_report_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "report.png"
    path.write_bytes(b"old")
    write_report(_plausible(1), str(path))
    _read_png(path)
    assert sorted(os.listdir(tmp_path)) == ["report.png"]


def test_empty_data_still_writes_a_picture(tmp_path: Path) -> None:
    path = tmp_path / "empty.png"
    write_report(_empty(), path)
    img = _read_png(path)
    assert np.any(img < 128)  # titles and "no data" text were drawn


@pytest.mark.parametrize(
    "change",
    [
        {  # NaNs and mismatched lengths everywhere
            "view_rms_px": np.full(4, np.nan),
            "view_used": np.array([True]),
            "corners": [np.full((5, 2), np.nan), np.zeros((0, 2))],
            "laser_residuals_mm": {"left": np.zeros(0), "right": np.full(3, 0.1)},
            "laser_rms_mm": {},
            "laser_outlier_fraction": {"left": math.nan},
            "board_origins_mm": np.full((3, 3), np.nan),
            "angles_deg": np.zeros(0),
            "notes": ["x" * 400] + [f"line {i}" for i in range(100)],
        },
        {  # nothing measured, no axis
            "image_size": (0, 0),
            "board_origins_mm": np.zeros((0, 3)),
            "board_model_origins_mm": np.zeros((0, 3)),
            "axis_direction": np.array([np.nan, 0.0, 1.0]),
            "rms_px": math.inf,
        },
        {  # camera on the axis, direction not unit length
            "axis_point_mm": np.zeros(3),
            "axis_direction": np.array([0.0, 0.0, 2.0]),
        },
    ],
    ids=["nans", "nothing", "camera-on-axis"],
)
def test_degenerate_data_still_renders(change: dict) -> None:
    png = render_report(dataclasses.replace(_plausible(), **change))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (1100, 1600)


def test_unwritable_path_raises_input_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "no-such-folder" / "report.png"
    with pytest.raises(InputError, match="cannot write calibration report") as info:
        write_report(_empty(), path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)
    assert not path.parent.exists()


def test_path_that_is_a_folder_raises_input_error(tmp_path: Path) -> None:
    folder = tmp_path / "taken"
    folder.mkdir()
    with pytest.raises(InputError, match="taken"):
        write_report(_empty(), folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # temp file cleaned up
