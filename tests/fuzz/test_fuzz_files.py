"""Damaged documents a user feeds triscan: calibration files (old versions too),
device profiles, pattern-sequence files, sessions (``session.json`` and
``steps.log``) and capture folders."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from fuzzkit import (
    assert_cli_refused,
    count,
    dumps,
    mutated,
    mutated_json,
    refused_or_valid,
    run_cli,
)
from hypothesis import given
from hypothesis import strategies as st

from scanner.devices.profile import DeviceProfile
from scanner.io.calibration_file import Calibration
from scanner.io.capture import decode_folder
from scanner.io.session import read_session
from scanner.processing.structured import GrayCodeSpec
from scanner.processing.structured.sequence import PatternSequence, load_sequence

DATA = Path(__file__).resolve().parents[1] / "data" / "session_v1"
SESSIONS = ("laser_v1", "structured_v1")

PROFILE = {"format": "triscan-devices", "version": 1,
           "camera": {"path": "/dev/video0", "card": "HD Webcam", "pixel_format": "MJPG",
                      "size": [1280, 960], "buffers": 4,
                      "controls": {"exposure_time_absolute": 100},
                      "texture_controls": {"exposure_time_absolute": 300}, "latency_s": 0.1},
           "serial": {"port": "/dev/ttyUSB0", "baudrate": 115200},
           "projector": {"display": 1, "latency_s": 0.05}}


def _damaged_text(data: st.DataObject, doc: object) -> bytes:
    """A document damaged as JSON (odd values, missing or extra fields) or as bytes."""
    if data.draw(st.booleans()):
        return dumps(data.draw(mutated_json(doc))).encode()
    return data.draw(mutated(json.dumps(doc, indent=1).encode()))


def _finite_numbers(doc: object, where: str = "") -> None:
    """Every number of an accepted document is finite (NaN must never get through)."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            _finite_numbers(v, f"{where}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            _finite_numbers(v, f"{where}[{i}]")
    elif isinstance(doc, float):
        assert np.isfinite(doc), f"{where} = {doc} was accepted"


@given(data=st.data())
def test_damaged_calibration_is_loaded_or_refused_naming_the_file(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    name = data.draw(st.sampled_from(SESSIONS))
    doc = json.loads((DATA / name / "calibration.json").read_text())
    if data.draw(st.integers(0, 9)) == 0:  # an old or future version
        doc["version"] = data.draw(st.sampled_from([0, 1, 2, 3, 99, "1", None]))
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    path.write_bytes(_damaged_text(data, doc))
    count("calibration")

    def valid(cal: Calibration) -> None:
        _finite_numbers(cal.to_dict())

    refused_or_valid(lambda: Calibration.load(path), str(path), valid)


@given(data=st.data())
def test_damaged_device_profile_is_loaded_or_refused_naming_the_file(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("prof") / "devices.json"
    path.write_bytes(_damaged_text(data, PROFILE))
    count("device profile")

    def valid(profile: DeviceProfile) -> None:
        _finite_numbers(profile.to_dict())

    refused_or_valid(lambda: DeviceProfile.load(path), str(path), valid)


@given(data=st.data())
def test_damaged_pattern_sequence_is_loaded_or_refused_naming_the_file(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    preset = data.draw(st.sampled_from(["opencv-graycode", "slstudio-gray", "slstudio-2x3"]))
    try:
        doc = load_sequence(preset).to_dict()
    except Exception as exc:  # a preset that does not exist is the test's mistake
        raise AssertionError(f"preset {preset}: {exc}") from exc
    path = tmp_path_factory.mktemp("seq") / "sequence.json"
    path.write_bytes(_damaged_text(data, doc))
    count("pattern sequence")

    def valid(seq: PatternSequence) -> None:
        assert seq.n_images > 0
        _finite_numbers(seq.to_dict())

    refused_or_valid(lambda: load_sequence(path), str(path), valid)


def _steps_damage(data: st.DataObject, raw: bytes) -> bytes:
    """``steps.log`` truncated, bit-flipped, or with records duplicated or swapped."""
    kind = data.draw(st.sampled_from(["bytes", "duplicate", "swap"]))
    if kind == "bytes":
        return data.draw(mutated(raw))
    cut = sorted(data.draw(st.lists(st.integers(0, len(raw)), min_size=2, max_size=2)))
    a, b = raw[:cut[0]], raw[cut[0]:cut[1]]
    return a + b + b + raw[cut[1]:] if kind == "duplicate" else b + a + raw[cut[1]:]


@given(data=st.data())
def test_damaged_session_is_read_or_refused_naming_the_folder(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    name = data.draw(st.sampled_from(SESSIONS))
    folder = tmp_path_factory.mktemp("ses") / name
    shutil.copytree(DATA / name, folder)
    target = data.draw(st.sampled_from(["session.json", "steps.log", "calibration.json"]))
    if target == "steps.log":
        (folder / target).write_bytes(_steps_damage(data, (folder / target).read_bytes()))
    else:
        (folder / target).write_bytes(
            _damaged_text(data, json.loads((folder / target).read_text())))
    count("session")

    def valid(session: object) -> None:
        for step, record in session.records.items():  # type: ignore[attr-defined]
            assert isinstance(step, int)
            assert all(isinstance(v, np.ndarray) for v in record.values())

    refused_or_valid(lambda: read_session(folder), str(folder), valid)


@pytest.mark.parametrize("name", SESSIONS)
@pytest.mark.parametrize("seed", range(3))
def test_triscan_reconstruct_of_a_damaged_session_fails_in_one_line_or_works(
        tmp_path: Path, name: str, seed: int) -> None:
    """The whole command on a few damaged sessions: a result or one line, never a
    partly written cloud."""
    folder = tmp_path / name
    shutil.copytree(DATA / name, folder)
    rng = np.random.default_rng(seed)
    target = folder / ("session.json", "calibration.json", "steps.log")[seed]
    raw = bytearray(target.read_bytes())
    for at in rng.integers(0, len(raw), 3):  # three flipped bits
        raw[at] ^= 1 << int(rng.integers(0, 8))
    target.write_bytes(bytes(raw))
    out = tmp_path / "cloud.ply"
    code, err = run_cli("reconstruct", str(folder), "--out", str(out), "--no-progress")
    count("triscan reconstruct")
    if code == 0:
        assert out.is_file() and "triscan: error" not in err
    else:
        assert_cli_refused(code, err, "", (out,))


def _capture(folder: Path, spec: GrayCodeSpec, rng: np.random.Generator) -> list[Path]:
    """A small real-looking capture: the patterns seen by a 40x32 camera."""
    v, u = np.mgrid[0:32, 0:40]
    x, y = np.clip(u * spec.width // 40, 0, spec.width - 1), v * spec.height // 32
    paths = []
    for k, pat in enumerate(spec.patterns()):
        img = np.clip(20 + 0.8 * pat[y, x] + rng.normal(0, 2, x.shape), 0, 255)
        paths.append(folder / f"img_{k:02d}.png")
        cv2.imwrite(str(paths[-1]), img.astype(np.uint8))
    return paths


@given(data=st.data())
def test_damaged_capture_folder_is_decoded_or_refused_naming_it(
        tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    spec = GrayCodeSpec(16, 8)
    folder = tmp_path_factory.mktemp("cap")
    paths = _capture(folder, spec, np.random.default_rng(0))
    for _ in range(data.draw(st.integers(1, 3))):
        victim = data.draw(st.sampled_from(paths))
        if not victim.exists():
            continue
        kind = data.draw(st.sampled_from(["missing", "bytes", "size", "16-bit", "colour",
                                          "jpeg", "extra"]))
        img = cv2.imread(str(victim), cv2.IMREAD_UNCHANGED)
        if img is None and kind in ("size", "16-bit", "colour", "jpeg"):
            continue  # damaged already: nothing to re-encode
        if kind == "missing":
            victim.unlink()
        elif kind == "bytes":
            victim.write_bytes(data.draw(mutated(victim.read_bytes())))
        elif kind == "size":
            cv2.imwrite(str(victim), cv2.resize(img, (data.draw(st.integers(1, 64)),
                                                      data.draw(st.integers(1, 64)))))
        elif kind == "16-bit":
            cv2.imwrite(str(victim), img.astype(np.uint16) * 257)
        elif kind == "colour" and img is not None and img.ndim == 2:
            cv2.imwrite(str(victim), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        elif kind == "jpeg":
            victim.unlink()
            jpg = victim.with_suffix(".jpg")
            ok, buf = cv2.imencode(".jpg", img)
            assert ok
            jpg.write_bytes(data.draw(mutated(buf.tobytes())) if data.draw(st.booleans())
                            else buf.tobytes())
        else:
            (folder / "img_99.png").write_bytes(data.draw(st.binary(max_size=64)))
    count("capture folder")
    out = folder / "maps.npz"

    def valid(result: object) -> None:
        assert out.is_file()

    refused_or_valid(lambda: decode_folder(folder, (spec.width, spec.height), out=out),
                     str(folder), valid)
