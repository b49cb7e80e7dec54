"""The calibration file: round trip and one clear error per kind of damage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scanner.errors import CalibrationError
from scanner.io.calibration_file import Calibration
from sim.rig import default_rig


@pytest.fixture
def cal_file(tmp_path: Path) -> Path:
    path = tmp_path / "calibration.json"
    default_rig().calibration().save(path)
    return path


def test_round_trip_is_exact(cal_file: Path) -> None:
    truth = default_rig().calibration()
    loaded = Calibration.load(cal_file)
    np.testing.assert_array_equal(loaded.camera.matrix, truth.camera.matrix)
    np.testing.assert_array_equal(loaded.camera.distortion, truth.camera.distortion)
    np.testing.assert_allclose(loaded.table_to_camera.matrix, truth.table_to_camera.matrix,
                               atol=1e-15)
    for a, b in zip(loaded.lasers, truth.lasers, strict=True):
        assert a.name == b.name and a.output == b.output
        np.testing.assert_allclose(a.plane.normal, b.plane.normal, atol=1e-15)
        assert a.plane.distance == pytest.approx(b.plane.distance, abs=1e-12)
    doc = json.loads(cal_file.read_text())
    assert doc["format"] == "triscan-calibration" and doc["version"] == 2 and doc["units"] == "mm"


def _damage(path: Path, edit) -> Path:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("camera"), r"camera: missing"),
        (lambda d: d["camera"].pop("distortion"), r"camera\.distortion: missing"),
        (lambda d: d["camera"].__setitem__("matrix", [[1, 0], [0, 1]]),
         r"camera\.matrix: must be shape \[3, 3\]"),
        (lambda d: d["lasers"][1].__setitem__("normal", [0, "x", 1]),
         r"lasers\[1\]\.normal: must contain only numbers"),
        (lambda d: d["lasers"][0].__setitem__("normal", [0, 0, 2]),
         r"lasers\[0\]\.normal: must be a unit vector"),
        (lambda d: d.__setitem__("version", 99), r"version: version 99 is not supported"),
        (lambda d: d.__setitem__("units", "inch"), r"units: expected one of 'mm'"),
        (lambda d: d["turntable"].__setitem__("rotation", np.diag([1, 1, -1]).tolist()),
         r"turntable\.rotation: is not a rotation matrix"),
        (lambda d: d.__setitem__("lasers", []), r"lasers: needs at least one laser"),
        (lambda d: d["lasers"][0].__setitem__("output", True), r"lasers\[0\]\.output: must be"),
    ],
)
def test_each_damage_is_named(cal_file: Path, edit, message: str) -> None:
    _damage(cal_file, edit)
    with pytest.raises(CalibrationError, match=message) as info:
        Calibration.load(cal_file)
    assert str(cal_file) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="does not exist"):
        Calibration.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match=r"not valid JSON \(line 1"):
        Calibration.load(bad)
    with pytest.raises(CalibrationError, match="cannot write"):
        default_rig().calibration().save(tmp_path / "no" / "dir" / "c.json")


def test_projector_block_round_trips_and_is_validated(tmp_path: Path) -> None:
    import dataclasses

    from scanner.io.calibration_file import ProjectorCalibration
    from scanner.processing.geometry import CameraModel, RigidTransform

    base = default_rig().calibration()
    model = CameraModel(np.array([[1500.0, 0, 512], [0, 1500.0, 690], [0, 0, 1]]),
                        np.array([0.03, -0.05, 0, 0, 0]), (1024, 768))
    pose = RigidTransform.look_at(np.array([140.0, 0, 10]), np.array([0, 0, 300.0]),
                                  np.array([0, -1.0, 0]))
    cal = dataclasses.replace(base, lasers=(), projector=ProjectorCalibration(model, pose, 0.12))
    path = tmp_path / "procam.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back.lasers == ()
    np.testing.assert_array_equal(back.projector.model.matrix, model.matrix)
    np.testing.assert_allclose(back.projector.camera_to_projector.matrix, pose.matrix, atol=1e-15)
    assert back.projector.reprojection_rms_px == 0.12 and back.projector.model.size == (1024, 768)
    doc = json.loads(path.read_text())
    doc["projector"]["rotation"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=r"projector\.rotation: is not a rotation"):
        Calibration.load(path)
    del doc["projector"]
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="needs at least one laser"):
        Calibration.load(path)
