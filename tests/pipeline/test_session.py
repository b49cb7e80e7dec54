"""Scan sessions: nothing lost on SIGKILL, resume equals an uninterrupted scan, re-processing."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cliutil import assert_one_line_error, triscan
from sessionutil import assert_same_cloud, session_records

from scanner.io.mesh_files import read_mesh
from scanner.io.ply import read_ply
from scanner.io.session import SessionWriter, read_session

SMALL = ["--sim", "--resolution", "320x240", "--no-progress", "--seed", "3"]
STEPS = 36


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted session scan: the cloud every resumed scan must equal."""
    folder = tmp_path_factory.mktemp("ref")
    proc = triscan("scan", *SMALL, "--steps", str(STEPS), "--session", "s", "--out", "ref.ply",
                   cwd=folder)
    assert proc.returncode == 0, proc.stderr
    return folder


@pytest.mark.parametrize("kill_after", [1, 11, 29])
def test_sigkill_then_resume_gives_the_uninterrupted_cloud(reference: Path, tmp_path: Path,
                                                           kill_after: int) -> None:
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / ".config")}
    proc = subprocess.Popen([sys.executable, "-m", "scanner", "scan", *SMALL, "--steps",
                             str(STEPS), "--session", "s", "--out", "cut.ply"], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while session_records(tmp_path / "s") < kill_after:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the scan never got that far"
            time.sleep(0.005)
        # A moment later, so some runs die in the middle of writing a record.
        time.sleep(0.013 * kill_after % 0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done = len(read_session(tmp_path / "s").records)
    assert kill_after <= done < STEPS
    assert not (tmp_path / "cut.ply").exists()
    res = triscan("resume", "s", "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"{done} of {STEPS} steps on disk" in res.stderr
    assert_same_cloud(reference / "ref.ply", tmp_path / "cut.ply")


def test_a_record_cut_in_the_middle_loses_only_that_step(reference: Path, tmp_path: Path) -> None:
    import shutil

    shutil.copytree(reference / "s", tmp_path / "s")
    log = tmp_path / "s" / "steps.log"
    data = log.read_bytes()
    # Cut inside the 20th record: its header is whole, its payload is not.
    pos = 0
    for _ in range(19):
        pos += 16 + struct.unpack_from("<I", data, pos + 8)[0]
    log.write_bytes(data[:pos + 16 + 100])
    session = read_session(tmp_path / "s")
    assert sorted(session.records) == list(range(19))
    assert len(session.problems) == 1
    assert "steps.log: step 19 cut short at byte" in session.problems[0]
    # The readable part re-processes; resume re-scans the lost steps and matches.
    rec = triscan("reconstruct", "s", "--out", "part.ply", "--no-progress", cwd=tmp_path)
    assert rec.returncode == 0, rec.stderr
    assert "step 19 cut short" in rec.stderr and "from 19 of 36 steps" in rec.stderr
    res = triscan("resume", "s", "--out", "whole.ply", "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert_same_cloud(reference / "ref.ply", tmp_path / "whole.ply")


def test_damaged_bytes_are_named(tmp_path: Path) -> None:
    info = {"mode": "laser", "steps": 4, "settings": {"lasers": ["left"]}}
    with SessionWriter(tmp_path / "s", info, calibration_json="{}") as w:
        for k in range(3):
            w.record(k, {"angle": np.array(k * 90.0), "left/pixels": np.zeros((5, 2)),
                         "left/colors": np.zeros((5, 3), np.uint8)}, {})
    log = tmp_path / "s" / "steps.log"
    data = bytearray(log.read_bytes())
    second = 16 + struct.unpack_from("<I", data, 8)[0]
    data[second + 40] ^= 0xFF  # a flipped byte in step 1's payload
    log.write_bytes(bytes(data))
    session = read_session(tmp_path / "s")
    assert sorted(session.records) == [0]
    assert "step 1 at byte" in session.problems[0] and "checksum" in session.problems[0]
    log.write_bytes(b"garbage that is no record")
    assert "no record at byte 0" in read_session(tmp_path / "s").problems[0]


def test_reconstruct_with_the_scan_settings_is_the_scan(reference: Path, tmp_path: Path) -> None:
    proc = triscan("reconstruct", str(reference / "s"), "--out", "again.ply", "--no-progress",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert_same_cloud(reference / "ref.ply", tmp_path / "again.ply")


def test_a_scan_with_a_bad_calibration_is_repaired_by_reconstruct(reference: Path,
                                                                  tmp_path: Path) -> None:
    """Scanned with a laser plane 2 mm off; re-processed with the right one, no re-scan."""
    from sim.objects import load_object
    from sim.truth import surface_distances

    good = reference / "s" / "calibration.json"
    doc = json.loads(good.read_text())
    doc["lasers"][0]["distance"] += 2.0
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    proc = triscan("scan", *SMALL, "--steps", "8", "--calibration", "bad.json", "--session",
                   "s", "--out", "bad.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = triscan("reconstruct", "s", "--calibration", str(good), "--out", "fixed.ply",
                   "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    vase = load_object("vase")
    err = {}
    for name in ("bad", "fixed"):
        cloud = read_ply(tmp_path / f"{name}.ply")
        err[name] = float(np.median(surface_distances(vase, cloud.points)))
    assert err["bad"] > 0.5 and err["fixed"] < 0.15, err
    # The frames do not depend on the calibration: it is the scan a good calibration gives.
    proc = triscan("scan", *SMALL, "--steps", "8", "--calibration", str(good), "--out",
                   "good.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert_same_cloud(tmp_path / "good.ply", tmp_path / "fixed.ply")
    proc = triscan("reconstruct", "s", "--calibration", str(good), "--lasers", "right",
                   "--out", "right.ply", "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    n_right, n_both = len(read_ply(tmp_path / "right.ply")), len(read_ply(tmp_path / "fixed.ply"))
    assert 0.3 * n_both < n_right < 0.7 * n_both


def test_reconstruct_line_settings_need_the_frames(reference: Path, tmp_path: Path) -> None:
    proc = triscan("reconstruct", str(reference / "s"), "--min-contrast", "40",
                   "--out", "x.ply", cwd=tmp_path)
    assert_one_line_error(proc, "kept no frames", "--keep-frames")
    proc = triscan("scan", *SMALL, "--steps", "4", "--session", "f", "--keep-frames",
                   "--out", "f.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert len(list((tmp_path / "f" / "frames").glob("step_00003_*.png"))) == 3  # off, 2 lasers
    loose = triscan("reconstruct", "f", "--out", "same.ply", "--min-contrast", "6",
                    "--no-progress", cwd=tmp_path)
    strict = triscan("reconstruct", "f", "--out", "strict.ply", "--min-contrast", "120",
                     "--no-progress", cwd=tmp_path)
    assert loose.returncode == 0 and strict.returncode == 0, loose.stderr + strict.stderr
    assert len(read_ply(tmp_path / "strict.ply")) < 0.8 * len(read_ply(tmp_path / "same.ply"))


def test_session_mistakes_are_one_line(reference: Path, tmp_path: Path) -> None:
    proc = triscan("scan", *SMALL, "--steps", "2", "--session", str(reference / "s"),
                   cwd=tmp_path)
    assert_one_line_error(proc, "holds a session", "triscan resume")
    proc = triscan("scan", *SMALL, "--steps", "2", "--keep-frames", cwd=tmp_path)
    assert_one_line_error(proc, "--keep-frames", "--session")
    proc = triscan("resume", "nowhere", cwd=tmp_path)
    assert_one_line_error(proc, "session nowhere does not exist")
    (tmp_path / "empty").mkdir()
    proc = triscan("reconstruct", "empty", cwd=tmp_path)
    assert_one_line_error(proc, "no session.json")
    (tmp_path / "v9").mkdir()
    (tmp_path / "v9" / "session.json").write_text('{"format": "triscan-session", "version": 9}')
    proc = triscan("resume", "v9", cwd=tmp_path)
    assert_one_line_error(proc, "version 9 is not supported")
    proc = triscan("reconstruct", str(reference / "s"), "--stride", "2", cwd=tmp_path)
    assert_one_line_error(proc, "structured sessions")


def test_structured_session_resumes_and_reconstructs(tmp_path: Path) -> None:
    args = ["scan", *SMALL, "--mode", "structured", "--steps", "3", "--session", "s"]
    whole = triscan(*args, "--out", "whole.ply", cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    session = read_session(tmp_path / "s")
    assert session.mode == "structured" and sorted(session.records) == [0, 1, 2]
    assert session.records[0]["proj_x"].dtype == np.float32
    # Lose the last step as a crash would, then resume it.
    log = tmp_path / "s" / "steps.log"
    data = log.read_bytes()
    pos = 0
    for _ in range(2):
        pos += 16 + struct.unpack_from("<I", data, pos + 8)[0]
    log.write_bytes(data[:pos + 7])
    res = triscan("resume", "s", "--out", "resumed.ply", "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert_same_cloud(tmp_path / "whole.ply", tmp_path / "resumed.ply")
    rec = triscan("reconstruct", "s", "--stride", "2", "--out", "half.ply", "--no-progress",
                  cwd=tmp_path)
    assert rec.returncode == 0, rec.stderr
    n_half, n_whole = len(read_ply(tmp_path / "half.ply")), len(read_ply(tmp_path / "whole.ply"))
    assert 0.15 * n_whole < n_half < 0.35 * n_whole


def test_every_session_scan_writes_its_html_report(reference: Path) -> None:
    page = (reference / "s" / "report.html").read_text()
    assert page.count('class="bar') == STEPS  # one bar per step of the chart
    assert "triscan-data" in page and "data:image/png;base64," in page
    assert "http://" not in page and "https://" not in page


def test_a_board_that_hangs_stops_the_scan_and_resume_finishes_it(reference: Path,
                                                                 tmp_path: Path) -> None:
    proc = triscan("scan", *SMALL, "--steps", str(STEPS), "--session", "s", "--out", "h.ply",
                   "--timeout", "0.5", "--sim-faults", "stall_after=120", "--mesh", "h.stl",
                   "--mesh-depth", "6", cwd=tmp_path)
    assert proc.returncode == 1
    assert "scan stopped" in proc.stderr and "triscan resume s" in proc.stderr
    assert (tmp_path / "h.partial.ply").exists()
    # No mesh of a part of the object; resuming makes it.
    assert "no merge or mesh of an incomplete scan" in proc.stderr
    assert not (tmp_path / "h.stl").exists()
    done = len(read_session(tmp_path / "s").records)
    assert 0 < done < STEPS
    # Resumed from another folder: the files named at the start are still the ones written.
    (tmp_path / "elsewhere").mkdir()
    res = triscan("resume", str(tmp_path / "s"), "--no-progress", cwd=tmp_path / "elsewhere")
    assert res.returncode == 0, res.stderr
    assert_same_cloud(reference / "ref.ply", tmp_path / "h.ply")
    assert read_mesh(tmp_path / "h.stl").is_watertight()
    assert (tmp_path / "h.png").is_file() and not list((tmp_path / "elsewhere").iterdir())
    assert '"triangle_count"' in (tmp_path / "s" / "report.html").read_text()
