"""The scan loop under faults: nothing captured is lost, lasers always end off."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.devices.camera import Camera
from scanner.devices.controller import Controller
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import create_rig
from sim.truth import surface_distances

SMALL = {"width": 320, "height": 240}


def lasers_all_off(rig) -> bool:
    return not any(rig.firmware.state_at().lasers)


class InterruptingCamera(Camera):
    """Wraps a camera; raises KeyboardInterrupt (Ctrl-C) on the n-th laser-on frame."""

    def __init__(self, inner: Camera, firmware, at: int) -> None:
        super().__init__(inner.name, inner.size)
        self.inner, self.firmware, self.at, self.lit = inner, firmware, at, 0

    def _capture(self, timeout, not_before):
        if any(self.firmware.state_at().lasers):
            self.lit += 1
            if self.lit == self.at:
                raise KeyboardInterrupt
        frame = self.inner.capture(timeout=timeout, not_before=not_before)
        return frame.image, frame.timestamp


def test_ctrl_c_with_a_laser_on_keeps_points_and_switches_lasers_off() -> None:
    rig = create_rig(seed=1, **SMALL)
    cam = InterruptingCamera(rig.camera, rig.firmware, at=7)
    with Controller(rig.port) as ctl:
        result = run_scan(ctl, cam, rig.ground_truth, ScanSettings(steps=10))
        assert lasers_all_off(rig)
    assert not result.complete and "interrupted" in result.stopped_by
    assert result.steps_done == 3  # the 7th laser frame is the first of step 4
    assert len(result.cloud) > 0 and result.cloud.step.max() == 2
    rig.close()


def test_camera_disconnect_ends_scan_cleanly() -> None:
    rig = create_rig(seed=2, **SMALL)
    rig.camera.disconnect_after = 8  # 3 frames a step: dies in step 3
    with Controller(rig.port) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=6))
        assert lasers_all_off(rig)
    assert result.steps_done == 2
    assert "camera sim disconnected" in result.stopped_by
    assert len(result.cloud) > 0
    rig.close()


def test_pulled_cable_keeps_points() -> None:
    rig = create_rig(seed=3, **SMALL)
    calls = {"n": 0}

    def progress(done, total):
        calls["n"] = done
        if done == 2:
            rig.port.disconnect()

    with Controller(rig.port, timeout=0.3) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=6),
                          progress=progress)
    assert result.steps_done == 2 and result.stopped_by
    assert "sim://" in result.stopped_by
    assert len(result.cloud) > 0
    rig.close()


def scan_points(seed: int, **faults) -> np.ndarray:
    rig = create_rig(seed=seed, **SMALL, **faults)
    with Controller(rig.port, timeout=0.5) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=6))
    rig.close()
    assert result.complete, result.stopped_by
    return result.cloud.points


def test_same_seed_same_cloud() -> None:
    a, b = scan_points(5), scan_points(5)
    np.testing.assert_array_equal(a, b)
    c = scan_points(6)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_lost_and_garbled_replies_do_not_change_the_scan() -> None:
    # Resends are answered from the board's memory, never executed twice: the table
    # ends where it should and the cloud is what a clean link gives.
    clean = scan_points(8)
    noisy = scan_points(8, drop_reply=0.1, garbage=0.1)
    np.testing.assert_array_equal(clean, noisy)


def test_camera_latency_never_yields_stale_frames() -> None:
    # A webcam that shows the world 80 ms late: frames from before each laser switch are
    # not used, so the stripe is always the right laser's and the scan stays accurate.
    rig = create_rig(object="cylinder", seed=4, latency_s=0.08)
    with Controller(rig.port) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=4))
    err = surface_distances(rig.obj, result.cloud.points)
    assert result.complete and len(err) > 1000
    assert np.sqrt(np.mean(err ** 2)) < 0.1
    rig.close()


def test_calibration_for_another_camera_is_refused_before_moving() -> None:
    from scanner.errors import CalibrationError

    rig = create_rig(seed=0, **SMALL)
    other = create_rig(seed=0, width=640, height=480)
    with Controller(rig.port) as ctl, pytest.raises(CalibrationError, match="320x240"):
        run_scan(ctl, rig.camera, other.ground_truth, ScanSettings(steps=2))
    assert rig.firmware.state_at().angle_deg == 0.0
    rig.close()
    other.close()
