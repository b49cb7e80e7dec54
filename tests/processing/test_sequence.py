"""Pattern sequences as data: the generator against OpenCV and the real captures' frame counts."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from scanner.errors import InputError
from scanner.processing.structured.gray import GrayCodeSpec
from scanner.processing.structured.sequence import (
    PRESETS,
    FlatBlock,
    GrayBlock,
    PatternSequence,
    PhaseBlock,
    load_sequence,
)

REALDATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata"
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _opencv(width: int, height: int) -> list[np.ndarray]:
    ok, pats = cv2.structured_light.GrayCodePattern.create(width, height).generate()
    assert ok
    return list(pats)


def test_opencv_preset_is_opencvs_gray_code_and_triscans_own() -> None:
    seq = load_sequence("opencv-graycode", (1024, 768))
    pats = seq.patterns()
    assert seq.n_frames == len(pats) == 42
    for mine, theirs in zip(pats[:40], _opencv(1024, 768), strict=True):
        np.testing.assert_array_equal(mine, theirs)
    assert pats[40].min() == 255 and pats[41].max() == 0
    # triscan's own projector output (GrayCodeSpec) is the same sequence.
    for mine, own in zip(pats, GrayCodeSpec(1024, 768).patterns(), strict=True):
        np.testing.assert_array_equal(mine, own)
    roles = seq.roles()
    assert roles[0].describe() == "Gray x bit 0" and roles[1].describe() == "Gray x bit 0 inverse"
    assert roles[20].axis == "y" and roles[40].kind == "white" and roles[41].kind == "black"


def test_coarse_gray_cells_are_opencvs_code_scaled_up() -> None:
    # kamino410's capture: GrayCodePattern.create(20, 11) shown with 100-pixel cells.
    seq = load_sequence("kamino410")
    frames = seq.frames_of(4) + seq.frames_of(5)
    assert frames == list(range(12, 30))
    pats = seq.patterns()
    for k, small in zip(frames, _opencv(20, 11), strict=True):
        big = np.kron(small, np.ones((100, 100), np.uint8))[:1080, :1920]
        np.testing.assert_array_equal(pats[k], big)


def test_phase_frames_give_back_the_projector_coordinate() -> None:
    block = PhaseBlock("x", 4, 37.5, (0.0, 90.0, 180.0, 270.0))
    seq = PatternSequence("t", (300, 20), (block,))
    frames = np.stack([p[0].astype(np.float64) for p in seq.patterns()])
    off = block.offsets_rad()[:, None]
    # I_k = A + B cos(phi - d_k): phi = atan2(sum I sin d, sum I cos d).
    phi = np.arctan2((frames * np.sin(off)).sum(0), (frames * np.cos(off)).sum(0))
    u = np.arange(300)
    err = np.angle(np.exp(1j * (phi - 2 * np.pi * u / 37.5)))
    assert np.abs(err).max() < 0.01  # 8-bit rounding only
    # Through a gamma the fringes are no longer sinusoids (the phaseshift capture's problem).
    # (3 steps: the second harmonic that gamma adds aliases onto the first.)
    three = PhaseBlock("x", 3, 37.5, gamma=2.2)
    warped = PatternSequence("g", (300, 20), (three,))
    wf = np.stack([p[0].astype(np.float64) for p in warped.patterns()])
    o3 = three.offsets_rad()[:, None]
    phi2 = np.arctan2((wf * np.sin(o3)).sum(0), (wf * np.cos(o3)).sum(0))
    assert np.abs(np.angle(np.exp(1j * (phi2 - 2 * np.pi * u / 37.5)))).max() > 0.1


@pytest.mark.parametrize(("preset", "folder", "pattern"), [
    ("opencv-graycode", "procam-graycode/capture_0", "graycode_*.png"),
    ("slstudio-calibration", "slstudio/calibration/calseq1", "frameSeq_*.png"),
    ("slstudio-gray", "slstudio/skull_gray", "*.png"),
    ("kamino410", "phaseshift/object1", "pat*.png"),
])
def test_presets_match_the_real_captures(preset: str, folder: str, pattern: str) -> None:
    where = REALDATA / folder
    if not where.is_dir():
        if ON_CI:
            pytest.fail(f"real data missing: {where}")
        pytest.skip(f"real data missing: {where}")
    files = sorted(where.glob(pattern))
    assert load_sequence(preset).n_frames == len(files)


def test_json_round_trip_and_clear_errors(tmp_path: Path) -> None:
    seq = PatternSequence("mine", (640, 480), (
        GrayBlock("y", inverse=False, cell_px=4), PhaseBlock("x", 3, 40.0),
        FlatBlock("flat", colour=(0, 0, 255)), FlatBlock("black")))
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(seq.to_dict()))
    again = load_sequence(path)
    assert again == seq and again.n_frames == 7 + 3 + 2
    assert again.patterns()[10].shape == (480, 640, 3)
    for name in PRESETS:
        preset = load_sequence(name)
        assert PatternSequence.from_dict(preset.to_dict()) == preset

    def bad(doc: object, *needles: str) -> None:
        path.write_text(json.dumps(doc))
        with pytest.raises(InputError) as exc:
            load_sequence(path)
        for needle in needles:
            assert needle in str(exc.value), str(exc.value)

    good = seq.to_dict()
    bad({"frames": []}, "not a triscan pattern sequence")
    bad({**good, "version": 7}, "version 7")
    bad({**good, "frames": [{"kind": "zebra"}]}, "frames[0]", "kind")
    bad({**good, "frames": [{"kind": "phase", "axis": "x", "steps": 2, "period_px": 8}]},
        "at least 3 steps")
    bad({**good, "frames": [{"kind": "gray", "axis": "z"}]}, "axis must be x or y")
    bad({**good, "frames": [{"kind": "gray", "axis": "x", "bits": 3}]}, "cannot number")
    bad({**good, "frames": [{"kind": "gray", "axis": "x", "colour": 3}]}, "unknown field")
    bad({**good, "frames": [{"kind": "phase", "axis": "x", "steps": "3", "period_px": 8}]},
        "steps must be int")
    del good["projector"]
    bad(good, "'projector' is missing")
    with pytest.raises(InputError, match="no such preset"):
        load_sequence(tmp_path / "absent.json")
