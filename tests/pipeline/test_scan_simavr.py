"""A whole simulated scan driven by the real C firmware running in simavr."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scanner.devices.controller import Controller
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import create_rig
from sim.truth import surface_distances

pytestmark = pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="AVR toolchain or simavr not installed (./install.sh installs them)",
)


def test_full_turn_with_the_real_firmware() -> None:
    rig = create_rig(object="vase", seed=2, width=640, height=480, firmware="simavr")
    try:
        with Controller(rig.port, timeout=2.0) as ctl:
            assert ctl.info.name != "triscan-virtual"  # really the C firmware
            result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=24))
            final = ctl.position()
        assert result.complete, result.stopped_by
        # The pins agree with the firmware: every step pulse of a full turn was seen.
        board = rig.firmware
        assert board.steps == round(final * board.steps_per_deg)
        assert final == pytest.approx(345.0, abs=0.1)
        assert not any(board.lasers)
        err = surface_distances(rig.obj, result.cloud.points)
        assert len(err) > 24 * 2 * 150
        assert np.sqrt(np.mean(err ** 2)) <= 0.10
        assert np.percentile(err, 95) <= 0.25
    finally:
        rig.close()


def test_cli_scan_with_simavr(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "scanner", "scan", "--sim", "--firmware", "simavr",
         "--resolution", "320x240", "--steps", "6", "--no-progress"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "real firmware under simavr" in proc.stderr
    assert (tmp_path / "scan.ply").stat().st_size > 1000
