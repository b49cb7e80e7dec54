"""Tests of calibration.laser_photos: a laser plane from board photographs, stripe on."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.laser_photos import fit_laser_photos, photo_points
from scanner.errors import CalibrationError
from scanner.processing.geometry import Plane
from sim.thirdparty import render_thirdparty, thirdparty_rig

BOARD = "chessboard:9x6:15mm"


def plane_errors(fit: Plane, truth: Plane, at: np.ndarray) -> tuple[float, float]:
    """Angle between the normals (degrees) and the planes' distance at point ``at`` (mm)."""
    cos = abs(float(fit.normal @ truth.normal))
    foot = at - truth.signed_distance(at)[0] * truth.normal  # ``at`` moved onto the true plane
    return float(np.degrees(np.arccos(min(cos, 1.0)))), float(abs(fit.signed_distance(foot)[0]))


@pytest.fixture(scope="module")
def red_photos(tmp_path_factory):
    """Six 320x240 board photographs with a red stripe, and the set."""
    rig = thirdparty_rig(width=320, height=240, colour=np.array([1.0, 0.03, 0.02]),
                         wavelength_nm=650.0, power_scale=0.5)
    folder = tmp_path_factory.mktemp("red_photos")
    tp = render_thirdparty(folder, steps=0, width=320, height=240, background=False,
                           board_photos=6, board=BOARD, rig=rig)
    return tp, [(p.name, cv2.imread(str(p))) for p in tp.board_photos]


def test_red_plane_from_photos(red_photos) -> None:
    tp, photos = red_photos
    fit = fit_laser_photos(photos, BoardSpec.parse(BOARD), tp.rig.camera, "red")
    assert len(fit.used) == 6 and not fit.rejected
    assert fit.plane.distance >= 0
    axis = tp.rig.table_to_camera.apply(np.array([0.0, 0.0, 50.0]))[0]
    angle, offset = plane_errors(fit.plane, tp.plane, axis)
    assert angle < 1.0 and offset < 1.0, (angle, offset)
    assert fit.rms_mm < 0.6
    assert fit.points > 200
    # The jackknife spread is of the order of the error itself, not 100x off.
    assert 0.02 < fit.normal_std_deg < 5.0
    assert np.isfinite(fit.param_std).all()


def test_photos_rejected_with_reasons(red_photos) -> None:
    tp, photos = red_photos
    spec = BoardSpec.parse(BOARD)
    blank = np.full_like(photos[0][1], 40)
    small = cv2.resize(photos[0][1], (160, 120))
    fit = fit_laser_photos([*photos[:3], ("blank.png", blank), ("small.png", small)], spec,
                           tp.rig.camera, "red")
    reasons = dict(fit.rejected)
    assert "board not found" in reasons["blank.png"]
    assert "intrinsics are for 320x240" in reasons["small.png"]
    assert len(fit.used) == 3
    # Outside the board's outline nothing counts: a photo cropped to the table has none.
    table = photos[0][1].copy()
    table[:150] = 40
    res = photo_points(table, spec, tp.rig.camera, "red", name="table.png")
    assert not res.used and "board not found" in res.reason


def test_too_few_photos(red_photos) -> None:
    tp, photos = red_photos
    with pytest.raises(CalibrationError, match="at least 2 board photographs"):
        fit_laser_photos(photos[:1], BoardSpec.parse(BOARD), tp.rig.camera, "red")
