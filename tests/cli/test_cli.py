"""The command line as a user meets it: real subprocesses, exit codes, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from cliutil import assert_one_line_error, triscan

SMALL = ["--resolution", "320x240", "--steps", "4", "--no-progress"]


def test_sim_scan_writes_cloud_preview_and_calibration(tmp_path: Path) -> None:
    proc = triscan("scan", "--sim", *SMALL, "--out", "small.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    cloud = o3d.io.read_point_cloud(str(tmp_path / "small.ply"))
    assert len(cloud.points) > 200
    assert cloud.has_colors() and cloud.has_normals()
    assert (tmp_path / "small.png").stat().st_size > 1000
    doc = json.loads((tmp_path / "small.calibration.json").read_text())
    assert doc["camera"]["image_size"] == [320, 240]
    # Points are in the turntable frame: above the table, around the axis.
    pts = np.asarray(cloud.points)
    assert pts[:, 2].min() >= 0.4 and np.hypot(pts[:, 0], pts[:, 1]).max() < 100


def test_unknown_object_file(tmp_path: Path) -> None:
    proc = triscan("scan", "--sim", *SMALL, "--object", "missing.stl", cwd=tmp_path)
    assert_one_line_error(proc, "missing.stl", "does not exist")
    proc = triscan("scan", "--sim", *SMALL, "--object", "teapot", cwd=tmp_path)
    assert_one_line_error(proc, "teapot", "built-in")


def test_not_a_mesh(tmp_path: Path) -> None:
    (tmp_path / "junk.stl").write_bytes(b"this is not a mesh")
    proc = triscan("scan", "--sim", *SMALL, "--object", "junk.stl", cwd=tmp_path)
    assert_one_line_error(proc, "junk.stl")


def test_unreadable_calibration(tmp_path: Path) -> None:
    (tmp_path / "cal.json").write_text('{"format": "triscan-calibration", "version": 1}')
    proc = triscan("scan", "--sim", *SMALL, "--calibration", "cal.json", cwd=tmp_path)
    assert_one_line_error(proc, "cal.json", "units")
    proc = triscan("scan", "--sim", *SMALL, "--calibration", "nope.json", cwd=tmp_path)
    assert_one_line_error(proc, "nope.json", "does not exist")


def test_calibration_for_another_camera(tmp_path: Path) -> None:
    proc = triscan("scan", "--sim", *SMALL, "--out", "a.ply", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = triscan("scan", "--sim", "--resolution", "640x480", "--steps", "2", "--no-progress",
                   "--calibration", "a.calibration.json", cwd=tmp_path)
    assert_one_line_error(proc, "320x240", "640x480")


def _calibration(tmp_path: Path) -> str:
    from sim.backend import create_rig

    rig = create_rig(width=320, height=240)
    try:
        rig.ground_truth.save(tmp_path / "cal.json")
    finally:
        rig.close()
    return "cal.json"


def test_port_that_does_not_exist(tmp_path: Path) -> None:
    cal = _calibration(tmp_path)
    proc = triscan("scan", "--port", "/dev/ttyDOESNOTEXIST", "--calibration", cal, cwd=tmp_path)
    assert_one_line_error(proc, "/dev/ttyDOESNOTEXIST")


def test_real_scan_needs_a_calibration_board_and_camera(tmp_path: Path) -> None:
    proc = triscan("scan", "--port", "/dev/ttyACM0", cwd=tmp_path)
    assert_one_line_error(proc, "--calibration FILE is needed")
    cal = _calibration(tmp_path)
    proc = triscan("scan", "--calibration", cal, cwd=tmp_path)
    assert_one_line_error(proc, "no scanner board named", "--port", "devices set")
    # The board answers (the virtual firmware behind its URL); the camera is named nowhere.
    proc = triscan("scan", "--calibration", cal, "--port", "sim://", cwd=tmp_path)
    assert_one_line_error(proc, "no camera named", "--video")
    proc = triscan("scan", "--calibration", cal, "--port", "sim://", "--video", "/dev/video97",
                   cwd=tmp_path)
    assert_one_line_error(proc, "camera /dev/video97: no such device")
    proc = triscan("scan", "--sim", "--video", "/dev/video0", cwd=tmp_path)
    assert_one_line_error(proc, "cannot be combined with --sim")


def test_reply_that_never_comes_keeps_the_points(tmp_path: Path) -> None:
    # The board hangs after 20 lines: the scan stops with a named timeout, and the steps
    # already scanned are written.
    proc = triscan("scan", "--sim", "--resolution", "320x240", "--steps", "10",
                   "--no-progress", "--sim-faults", "stall_after=20", "--timeout", "0.3",
                   "--out", "s.ply", cwd=tmp_path, timeout=60)
    assert_one_line_error(proc, "no reply to", "sim://", "s")
    partial = tmp_path / "s.partial.ply"
    assert partial.exists()
    assert len(o3d.io.read_point_cloud(str(partial)).points) > 0
    assert not (tmp_path / "s.ply").exists()


def test_bad_arguments_are_usage_errors(tmp_path: Path) -> None:
    proc = triscan("scan", "--sim", "--steps", "0", cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    proc = triscan("scan", "--sim", *SMALL, "--lasers", "left,middle", cwd=tmp_path)
    assert_one_line_error(proc, "middle")
    proc = triscan("scan", "--sim", *SMALL, "--sim-faults", "bogus=1", cwd=tmp_path)
    assert_one_line_error(proc, "bogus")


@pytest.mark.parametrize("name", ["cube", "star"])
def test_other_builtins_scan(tmp_path: Path, name: str) -> None:
    proc = triscan("scan", "--sim", *SMALL, "--object", name, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


def test_ctrl_c_writes_points_so_far(tmp_path: Path) -> None:
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "scanner", "scan", "--sim", "--resolution", "320x240",
         "--steps", "2000", "--no-progress", "--out", "c.ply", "--session", "s"],
        cwd=tmp_path, stderr=subprocess.PIPE, text=True,
    )
    assert proc.stderr is not None
    # Interrupt once a step is recorded: a fixed sleep raced a loaded machine (CI
    # once interrupted before the first step was done and found an empty cloud).
    steps_log = tmp_path / "s" / "steps.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if steps_log.exists() and steps_log.stat().st_size > 0:  # a step is recorded
            break
        time.sleep(0.1)
    assert proc.poll() is None, "the scan ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=30) == 130
    assert "Traceback" not in rest
    assert "interrupted by the user" in rest
    cloud = o3d.io.read_point_cloud(str(tmp_path / "c.partial.ply"))
    assert len(cloud.points) > 0
