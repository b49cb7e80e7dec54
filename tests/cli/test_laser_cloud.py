"""``triscan laser-cloud`` and ``triscan calibrate laser`` on a simulated third-party rig.

The folder is what a FabScan/Ciclop-style program leaves (:mod:`sim.thirdparty`):
a green laser, JPEG frames, one laser-on frame per step and no laser-off frames,
numbered without leading zeros; intrinsics as OpenCV YAML, the plane as
``a b c d``, the axis as a point and a direction.  Rendered once, 320x240, 24 steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scanner.cli.main import main
from scanner.io.ply import read_ply
from scanner.io.thirdparty import natural_key, parse_plane
from sim.thirdparty import render_thirdparty
from sim.truth import surface_distances
from tests.cliutil import assert_one_line_error, triscan

STEPS = 24


@pytest.fixture(scope="module")
def tp(tmp_path_factory):
    return render_thirdparty(tmp_path_factory.mktemp("thirdparty"), steps=STEPS, width=320,
                             height=240, board_photos=6, seed=1)


def run(capsys, *argv: str) -> tuple[int, str]:
    """``triscan ARGV`` in this process: exit status and stderr."""
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse's usage errors
        rc = int(exc.code)
    return rc, capsys.readouterr().err


def accuracy(tp, ply: Path) -> tuple[int, float, float, float]:
    """Points, RMS and median distance to the true surface (mm), share within 0.5 mm."""
    cloud = read_ply(ply)
    d = surface_distances(tp.obj, cloud.points)
    return len(d), float(np.sqrt(np.mean(d ** 2))), float(np.median(d)), float(np.mean(d < 0.5))


def third_party_args(tp) -> list[str]:
    f = tp.folder
    return ["--intrinsics", str(f / "intrinsics.yaml"), "--plane", (f / "plane.txt").read_text(),
            "--axis", (f / "axis.txt").read_text()]


def test_scan_from_third_party_calibration(tp, tmp_path) -> None:
    out = tmp_path / "cloud.ply"
    proc = triscan("laser-cloud", str(tp.folder), "--step", str(360 / STEPS), "--laser-colour",
                   "green", "--background", str(tp.folder / "background.jpg"),
                   *third_party_args(tp), "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"from {STEPS} of {STEPS} frames" in proc.stderr
    n, rms, median, within = accuracy(tp, out)
    # 320x240: a pixel covers ~0.9 mm of the vase; measured 2404 points, RMS 0.53 mm,
    # median 0.115 mm, 96 % within 0.5 mm.
    assert n > 2000
    assert median < 0.2 and within > 0.93 and rms < 1.0, (n, rms, median, within)
    cloud = read_ply(out)
    assert cloud.normals is not None
    assert set(np.unique(cloud.step)) == set(range(STEPS))
    # Colours from beside the stripe: the vase's, not the laser's green.
    assert np.median(cloud.colors[:, 1].astype(int) - cloud.colors[:, 0]) < 40


def test_scan_from_triscan_calibration_and_direction(tp, tmp_path, capsys) -> None:
    out = tmp_path / "c.ply"
    rc, err = run(capsys, "laser-cloud", str(tp.folder), "--step", str(360 / STEPS),
                  "--laser-colour", "green", "--calibration", str(tp.folder / "calibration.json"),
                  "--out", str(out))
    assert rc == 0, err
    n, rms, median, within = accuracy(tp, out)
    assert median < 0.2 and within > 0.9, (n, rms, median, within)
    # The wrong turning sense smears the views over each other.
    rc, err = run(capsys, "laser-cloud", str(tp.folder), "--step", str(360 / STEPS),
                  "--direction", "cw", "--laser-colour", "green",
                  "--calibration", str(tp.folder / "calibration.json"), "--out", str(out))
    assert rc == 0, err
    assert accuracy(tp, out)[2] > 1.0


def test_camera_frame_without_axis(tp, tmp_path, capsys) -> None:
    out = tmp_path / "one.ply"
    f = tp.folder
    rc, err = run(capsys, "laser-cloud", str(f), "--frames", "scan_1.jpg", "--step", "15",
                  "--laser-colour", "green", "--intrinsics", str(f / "intrinsics.yaml"),
                  "--plane", str(f / "plane.txt"), "--out", str(out))
    assert rc == 0, err
    assert "camera frame, unturned" in err
    cam = read_ply(out).points
    table = tp.rig.table_to_camera.inverse().apply(cam)
    on_vase = table[:, 2] > 1.0
    d = surface_distances(tp.obj, table[on_vase])
    assert on_vase.sum() > 50 and np.median(d) < 0.2


def test_calibrate_laser_from_board_photos(tp, tmp_path, capsys) -> None:
    plane_txt = tmp_path / "plane.txt"
    rc, err = run(capsys, "calibrate", "laser", str(tp.folder / "board"), "--board",
                  "chessboard:9x6:15mm", "--intrinsics", str(tp.folder / "intrinsics.yaml"),
                  "--laser-colour", "green", "--out", str(plane_txt))
    assert rc == 0, err
    assert "from 6 of 6 photos" in err
    fit, truth = parse_plane(str(plane_txt)), tp.plane
    angle = np.degrees(np.arccos(min(1.0, abs(float(fit.normal @ truth.normal)))))
    at = tp.rig.table_to_camera.apply(np.array([0.0, 0.0, 50.0]))[0]  # the object's middle
    foot = at - truth.signed_distance(at)[0] * truth.normal
    offset = abs(float(fit.signed_distance(foot)[0]))
    # Measured at 320x240: 0.36 degrees, 1.0 mm at the axis.
    assert angle < 1.0 and offset < 2.0, (angle, offset)
    # Into a calibration file (the rest from --camera), then scanned with it.
    cal_json = tmp_path / "cal.json"
    rc, err = run(capsys, "calibrate", "laser", str(tp.folder / "board"), "--camera",
                  str(tp.folder / "calibration.json"), "--laser-colour", "green",
                  "--name", "green", "--out", str(cal_json))
    assert rc == 0, err
    names = [las["name"] for las in json.loads(cal_json.read_text())["lasers"]]
    assert names == ["laser", "green"]
    out = tmp_path / "c.ply"
    rc, err = run(capsys, "laser-cloud", str(tp.folder), "--step", "15", "--laser-colour",
                  "green", "--calibration", str(cal_json), "--laser", "green", "--out", str(out))
    assert rc == 0, err
    n, rms, median, within = accuracy(tp, out)
    assert median < 0.5 and within > 0.6, (n, rms, median, within)


def test_natural_order() -> None:
    names = ["scan_10.jpg", "scan_2.jpg", "scan_1.jpg", "Scan_11.jpg"]
    assert sorted(names, key=natural_key) == ["scan_1.jpg", "scan_2.jpg", "scan_10.jpg",
                                              "Scan_11.jpg"]


def test_bad_inputs(tp, tmp_path, capsys) -> None:
    f = tp.folder
    good = ["--step", "15", "--laser-colour", "green", *third_party_args(tp),
            "--out", str(tmp_path / "x.ply")]
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "scan_1.jpg").write_bytes(b"not a jpeg")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("%YAML:1.0\nimage_width: 320\nimage_height: 240\n"
                        "distortion_coefficients: [0, 0, 0, 0, 0]\n")
    wrong_size = tmp_path / "big.yaml"
    wrong_size.write_text((f / "intrinsics.yaml").read_text().replace("320", "640"))
    cases = [
        (["laser-cloud", str(tmp_path / "nope"), *good], "does not exist"),
        (["laser-cloud", str(tmp_path / "broken"), *good], "cannot read frame"),
        (["laser-cloud", str(f), *good, "--intrinsics", str(bad_yaml)], "no camera matrix"),
        (["laser-cloud", str(f), *good, "--intrinsics", str(wrong_size)], "640x"),
        (["laser-cloud", str(f), *good, "--plane", "1 2 3"], "expected 4 numbers"),
        (["laser-cloud", str(f), *good, "--plane", "0 0 0 5"], "normal (a, b, c) is zero"),
        (["laser-cloud", str(f), *good, "--axis", "0 0 0 0 0 0"], "direction"),
        (["laser-cloud", str(f), *good, "--frames", "*.png"], "no frames matching"),
        (["laser-cloud", str(f), *good, "--background", str(tmp_path / "bg.jpg")],
         "does not exist"),
        (["laser-cloud", str(f), "--step", "15", "--plane", "1 0 0 5"], "needs the camera"),
        (["laser-cloud", str(f), *good, "--out", str(tmp_path / "x.txt")], "PLY"),
        (["calibrate", "laser", str(tmp_path / "nope"), "--intrinsics",
          str(f / "intrinsics.yaml")], "does not exist"),
        (["calibrate", "laser", str(f / "board"), "--intrinsics", str(f / "intrinsics.yaml"),
          "--out", str(tmp_path / "new.json")], "needs the rest of a calibration"),
    ]
    for argv, needle in cases:
        rc, err = run(capsys, *argv)
        assert rc == 1, (argv, err)
        lines = [ln for ln in err.splitlines() if ln.startswith("triscan: error:")]
        assert len(lines) == 1 and needle in lines[0], (argv, err)
    # A plane written "a x + b y + c z + d = 0" (d negated) puts the stripe behind the camera.
    flipped = parse_plane(str(f / "plane.txt"))
    n, d = flipped.normal, -flipped.distance
    rc, err = run(capsys, "laser-cloud", str(f), *good, "--plane", f"{n[0]} {n[1]} {n[2]} {d}")
    assert rc == 1 and "negate d" in err, err
    rc, err = run(capsys, "laser-cloud", str(f), *good[:-2], "--step", "-3")
    assert rc == 2 and "must be a number > 0" in err
    # As a user runs it: one line, no traceback.
    assert_one_line_error(triscan("laser-cloud", str(tmp_path / "broken"), *good, cwd=tmp_path),
                          "cannot read frame", "scan_1.jpg")
