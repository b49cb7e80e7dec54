"""Camera frame-time lag: measured with a laser, stored in the profile, used by the scan.

The simulator's ``stamp_lag_s`` fault is a driver that stamps frames on arrival:
a frame stamped after a laser switch can still show the world before it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cliutil import assert_one_line_error, triscan

from scanner.devices.controller import Controller
from scanner.devices.latency import measure_camera_lag
from scanner.errors import CameraError
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import SimRig, create_rig

LAG = 0.15


@pytest.fixture
def lagging() -> Iterator[SimRig]:
    rig = create_rig(width=320, height=240, noise=False, stamp_lag_s=LAG)
    yield rig
    rig.close()


def test_lag_is_measured_within_a_few_milliseconds(lagging: SimRig) -> None:
    with Controller(lagging.port) as c:
        c.identify()
        m = measure_camera_lag(c, lagging.camera, 0)
        assert not any(c.status()["lasers"])  # left off after measuring
    assert LAG - 0.005 <= m.lag_s <= LAG + 0.02, m.summary()
    assert max(s for s in m.stale_s if np.isfinite(s)) > LAG - 0.05  # stale frames were seen
    assert lagging.camera.timestamp_lag_s == 0.0  # restored


def test_lag_is_measured_on_the_timed_simulator_clock() -> None:
    # Frames on a 30 frames/s clock, 100 ms late, stamped 40 ms after their exposure.
    rig = create_rig(width=160, height=120, noise=False, stamp_lag_s=0.04, timing="webcam30")
    with rig:
        t0 = rig.clock.now()
        m = measure_camera_lag(rig.controller, rig.camera, 0)
        assert rig.clock.now() - t0 > 1.0  # simulated seconds passed, not real ones
    assert 0.04 - 0.005 <= m.lag_s <= 0.04 + 1 / 30 + 0.005, m.summary()
    assert m.frame_period_s == pytest.approx(1 / 30, rel=0.05)


def test_an_honest_camera_measures_no_lag() -> None:
    rig = create_rig(width=320, height=240, noise=False)
    try:
        with Controller(rig.port) as c:
            c.identify()
            m = measure_camera_lag(c, rig.camera, 0)
    finally:
        rig.close()
    assert m.lag_s < 0.01, m.summary()
    assert not any(np.isfinite(s) for s in m.stale_s)


def test_a_laser_the_camera_cannot_see_is_named(lagging: SimRig) -> None:
    from sim.camera import SimCamera
    from sim.firmware import VirtualFirmware

    # The camera looks at a scene whose laser is not the one being switched.
    elsewhere = SimCamera(lagging.renderer, VirtualFirmware(lasers=2))
    with Controller(lagging.port) as c:
        c.identify()
        with pytest.raises(CameraError, match="does not see laser 0 switch on"):
            measure_camera_lag(c, elsewhere, 0)


def _scan(rig: SimRig) -> tuple[int, float]:
    """Points of a 6-step scan, and the share of them more than 0.5 mm off the true surface."""
    from sim.truth import surface_distances

    with Controller(rig.port) as c:
        c.identify()
        result = run_scan(c, rig.camera, rig.ground_truth, ScanSettings(steps=6))
    assert result.complete
    if len(result.cloud) == 0:
        return 0, 0.0
    far = surface_distances(rig.obj, result.cloud.points) > 0.5
    return len(result.cloud), float(far.mean())


def test_uncorrected_lag_loses_the_stripes_and_the_measured_lag_brings_them_back(
        lagging: SimRig) -> None:
    stale, stale_wrong = _scan(lagging)
    with Controller(lagging.port) as c:
        c.identify()
        lagging.camera.timestamp_lag_s = measure_camera_lag(c, lagging.camera, 0).lag_s
    fresh, fresh_wrong = _scan(lagging)
    assert fresh > 1000 and fresh_wrong < 0.01
    # Stale laser-on frames show no stripe, or the other laser's stripe triangulated with
    # this laser's plane: few points, and most of them wrong.
    assert stale < 0.35 * fresh, (stale, fresh)
    assert stale_wrong > 0.5, stale_wrong


def test_texture_settings_colour_the_points_and_laser_settings_find_them() -> None:
    rig = create_rig(width=320, height=240, noise=False)
    try:
        with Controller(rig.port) as c:
            c.identify()
            plain = run_scan(c, rig.camera, rig.ground_truth, ScanSettings(steps=4))
            bright = run_scan(c, rig.camera, rig.ground_truth, ScanSettings(
                steps=4, laser_controls={"brightness": 0}, texture_controls={"brightness": 40}))
        assert rig.camera.controls()["brightness"].value == 0  # back to the laser settings
    finally:
        rig.close()
    assert abs(len(bright.cloud) - len(plain.cloud)) < 0.02 * len(plain.cloud)
    gain = bright.cloud.colors.astype(float).mean() - plain.cloud.colors.astype(float).mean()
    assert 25 < gain < 45, gain


def test_cli_measures_stores_and_scans_with_the_lag(tmp_path: Path) -> None:
    proc = triscan("devices", "latency", "--sim", "--sim-faults", f"stamp_lag={LAG}",
                   "--profile", "devices.json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "frame times lag the exposure by 1" in proc.stdout
    lag = json.loads((tmp_path / "devices.json").read_text())["camera"]["latency_s"]
    assert LAG - 0.005 <= lag <= LAG + 0.02
    small = ["--resolution", "320x240", "--steps", "6", "--no-progress", "--no-noise",
             "--sim-faults", f"stamp_lag={LAG}"]
    counts = {}
    for name, extra in (("stale", []), ("fresh", ["--profile", "devices.json"])):
        proc = triscan("scan", "--sim", *small, *extra, "--out", f"{name}.ply", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        counts[name] = int(proc.stderr.split(" points from")[0].split()[-1])
    assert counts["fresh"] > 1000 and counts["stale"] < 0.35 * counts["fresh"], counts


def test_cli_latency_needs_a_board_and_names_the_profile(tmp_path: Path) -> None:
    proc = triscan("devices", "latency", cwd=tmp_path)
    assert_one_line_error(proc, "no scanner board named")
    (tmp_path / "bad.json").write_text("{}")
    proc = triscan("devices", "latency", "--profile", "bad.json", cwd=tmp_path)
    assert_one_line_error(proc, "bad.json", "not a triscan device profile")
