"""The calibration routine when things go wrong mid-way: lasers off, frames kept."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.routine import (
    CalibrationSettings,
    ImageStore,
    PromptPlacer,
    capture,
    observe_folder,
    parse_lasers,
)
from scanner.devices.controller import Controller
from scanner.errors import CameraError, InputError
from sim.backend import create_rig

SPEC = BoardSpec.parse("chessboard:9x6:15mm")


def _settings(placer) -> CalibrationSettings:
    return CalibrationSettings(SPEC, placer.origin_height_mm, views=6,
                               angles_deg=tuple(float(a) for a in np.arange(-40, 41, 10)))


def test_camera_lost_mid_calibration_leaves_lasers_off_and_frames_saved(tmp_path: Path) -> None:
    rig = create_rig(width=640, height=480, seed=2)
    try:
        placer = rig.board_placer(SPEC, views=6)
        settings = _settings(placer)
        # 6 hand-held views, then 3 frames per angle: it fails during the fourth angle.
        rig.camera.disconnect_after = 6 + 3 * 3 + 1
        store = ImageStore(tmp_path / "imgs", settings, rig.camera.size)
        with Controller(rig.port) as controller, pytest.raises(CameraError, match="disconnected"):
            capture(controller, rig.camera, placer, settings, store=store)
        assert not any(rig.firmware.state_at().lasers)
    finally:
        rig.close()
    manifest = json.loads((tmp_path / "imgs/manifest.json").read_text())
    assert len(manifest["views"]) == 6 and len(manifest["table"]) == 3
    # What was captured can be read back (too few angles to solve, but nothing lost).
    obs, _ = observe_folder(tmp_path / "imgs")
    assert len(obs.views) == 6 and all(v.ok for v in obs.views)
    # The angles the board reported: whole microsteps (0.1125 degrees).
    assert [t.angle_deg for t in obs.table] == pytest.approx([-40.0, -30.0, -20.0], abs=0.06)


def test_image_store_refuses_to_overwrite(tmp_path: Path) -> None:
    settings = CalibrationSettings(SPEC, 20.0)
    ImageStore(tmp_path, settings, (640, 480)).add_view(0, np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(InputError, match="already holds a calibration"):
        ImageStore(tmp_path, settings, (640, 480))


def test_prompt_placer_asks_and_stops_when_input_closes() -> None:
    out = io.StringIO()
    placer = PromptPlacer(23.0, io.StringIO("\n\n"), out)
    placer.hold_view(0, 16, "no corners yet in: top-left")
    placer.stand_on_table()
    assert "view 1/16" in out.getvalue() and "top-left" in out.getvalue()
    assert "23 mm above the table" in out.getvalue()
    with pytest.raises(InputError, match="cancelled"):
        placer.hold_view(1, 16, "")


def test_parse_lasers() -> None:
    assert parse_lasers("left,right") == (("left", 0), ("right", 1))
    assert parse_lasers("right:1") == (("right", 1),)
    for bad in ("", "left:9", "left,left", "left:x"):
        with pytest.raises(InputError):
            parse_lasers(bad)
