"""The public API (``import scanner``): the README's script, jobs controlled from another
thread, and version-1 sessions (written by triscan 0.1.0) resumed and reconstructed."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import scanner

README = Path(__file__).resolve().parents[1] / "README.md"
V1 = Path(__file__).resolve().parent / "data" / "session_v1"


def readme_script() -> str:
    """The first python block under "Scripting triscan from Python"."""
    text = README.read_text()
    section = text[text.index("## Scripting triscan from Python"):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README: no python block in the scripting section"
    return match.group(1)


def test_readme_script_runs_as_written(tmp_path: Path) -> None:
    script = tmp_path / "script.py"
    script.write_text(readme_script())
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    cloud = scanner.read_ply(tmp_path / "vase.ply")
    assert len(cloud) > 5000
    mesh = scanner.read_mesh(tmp_path / "vase.stl")
    assert len(mesh) > 1000
    session = scanner.read_session(tmp_path / "vase.session")
    assert sorted(session.records) == list(range(60))
    assert (tmp_path / "vase.session" / "report.html").is_file()
    # The listener printed from StepDone events (every 20th step).
    assert proc.stdout.count(" points, ") >= 3, proc.stdout
    assert re.search(r"\d+ points, \d+ triangles", proc.stdout)
    # `reconstruct` with one laser and a higher floor gives fewer points.
    left = re.search(r"left laser alone, 2 mm above the table: (\d+) points", proc.stdout)
    assert left and 0 < int(left.group(1)) < len(cloud), proc.stdout


def _sim(**kw) -> scanner.SimulatorOptions:
    return scanner.SimulatorOptions(width=160, height=120, noise=False, **kw)


@pytest.mark.parametrize("timing", [None, "webcam30"])
def test_job_pauses_resumes_and_stops_from_another_thread(tmp_path: Path,
                                                          timing: str | None) -> None:
    # Untimed: the wait-for-each-frame loop; webcam30: the paced loop with its worker.
    events: list[scanner.Event] = []
    third, paused, resumed = threading.Event(), threading.Event(), threading.Event()

    def listen(event: scanner.Event) -> None:
        events.append(event)
        if isinstance(event, scanner.StepDone) and event.done == 3:
            third.set()
        if isinstance(event, scanner.Paused):
            paused.set()
        if isinstance(event, scanner.Resumed):
            resumed.set()

    def steps_done() -> int:
        return sum(isinstance(e, scanner.StepDone) for e in events)

    with scanner.open_rig(_sim(timing=timing)) as rig:
        job = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=40),
                              session=tmp_path / "s")
        job.subscribe(listen)
        job.start()
        assert third.wait(60)
        job.pause()
        assert paused.wait(30)
        assert job.state == "paused"
        seen = steps_done()
        print(f"[{timing}] paused after {seen} steps")
        threading.Event().wait(0.5)  # nothing moves while paused
        assert steps_done() == seen
        assert not any(rig.firmware.state_at().lasers)
        job.resume()
        assert resumed.wait(30)
        # Three more steps after the pause.  Counted from the pause, not by step number:
        # the paced loop's worker may finish steps captured before the pause took hold
        # (then a stop right after resume() would rightly stop the job still paused).
        deadline = time.monotonic() + 60
        while steps_done() < seen + 3:
            assert time.monotonic() < deadline, "no three steps within 60 s of resume()"
            time.sleep(0.01)
        job.stop()
        result = job.wait(60)
        assert not any(rig.firmware.state_at().lasers)
    assert result.by_user and not result.complete
    assert result.stopped_by.startswith("stopped by the user after")
    assert 6 <= result.steps_done < 40
    kinds = [type(e).__name__ for e in events]
    assert kinds[0] == "Started" and kinds[-1] == "Finished"
    assert "Paused" in kinds and "Resumed" in kinds and "Stopped" in kinds
    stopped = next(e for e in events if isinstance(e, scanner.Stopped))
    assert stopped.by_user and stopped.error is None
    steps = [e.step for e in events if isinstance(e, scanner.StepDone)]
    # A paced step with a lost frame is taken again at once, so it may come one late.
    assert sorted(steps) == list(range(result.steps_done))
    assert all(e.eta_s is not None and e.eta_s >= 0 for e in events
               if isinstance(e, scanner.StepDone))

    # The session has every step done; resuming it gives the uninterrupted scan.
    assert sorted(scanner.read_session(tmp_path / "s").records) == sorted(steps)
    job = scanner.resume_session(tmp_path / "s")
    assert job.steps_before == len(steps)
    resumed = job.run()
    assert resumed.complete
    with scanner.open_rig(_sim(timing=timing)) as rig:
        whole = scanner.ScanJob(rig, rig.exact_calibration(),
                                scanner.ScanSettings(steps=40)).run()
    assert np.array_equal(resumed.cloud.points, whole.cloud.points)
    assert np.array_equal(resumed.cloud.colors, whole.cloud.colors)


def test_a_failing_job_hands_its_error_to_wait() -> None:
    with scanner.open_rig(_sim()) as rig:
        cal = rig.exact_calibration()
    with scanner.open_rig(scanner.SimulatorOptions(width=320, height=240, noise=False)) as rig:
        with pytest.raises(scanner.CalibrationError, match="160x120"):
            scanner.ScanJob(rig, cal, scanner.ScanSettings(steps=4))


def test_stop_before_start_scans_nothing_and_leaves_lasers_off() -> None:
    with scanner.open_rig(_sim()) as rig:
        job = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=10))
        job.stop("stopped by the test")
        result = job.run()
        assert not any(rig.firmware.state_at().lasers)
    assert result.steps_done == 0 and result.stopped_by.startswith("stopped by the test")


def test_rig_context_leaves_lasers_off_after_an_error() -> None:
    with pytest.raises(RuntimeError), scanner.open_rig(_sim()) as rig:
        rig.controller.set_laser(0, True)
        assert any(rig.firmware.state_at().lasers)
        raise RuntimeError("something went wrong in a script")
    assert not any(rig.firmware.state_at().lasers)


def test_rig_options_round_trip_through_the_session_record() -> None:
    from scanner.devices.rig import rig_options_from_dict

    sim = _sim(faults={"stall_after": 7, "stamp_lag_s": 0.05}, camera_lag_s=0.05)
    assert rig_options_from_dict(sim.to_dict()) == sim
    assert sim.without_board_faults().faults == {"stamp_lag_s": 0.05}
    hw = scanner.HardwareOptions(profile=Path("/tmp/p.json"), port="/dev/ttyACM0", display=1)
    assert rig_options_from_dict(hw.to_dict()) == hw
    with pytest.raises(scanner.InputError, match="unknown fault"):
        scanner.SimulatorOptions(faults={"melt": 1.0})


def _same_points(got: np.ndarray, want: np.ndarray) -> None:
    """The same points as a cloud stored by the released code: the same pixels and steps,
    to rounding (the stored file was written with other numpy/OpenCV builds, whose SIMD
    paths differ in the last bits: 3e-14 mm seen).  Bit-exact resume within one build is
    tests/pipeline/test_session.py's."""
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_v1_session_is_migrated_to_a_plan(tmp_path: Path) -> None:
    session = scanner.read_session(V1 / "laser_v1")
    assert session.info["version"] == 1
    plan = scanner.ScanPlan.from_session(session)
    assert plan.mode == "laser" and plan.settings.steps == 12
    assert plan.rig == scanner.SimulatorOptions(width=200, height=150,
                                                faults={"stall_after": 40}, timeout_s=0.3)
    assert plan.models.mesh is None and plan.models.merge_with == ()
    assert plan.outputs is not None and plan.outputs.cloud.name == "full.ply"


def test_v1_session_resumes_to_the_uninterrupted_scan(tmp_path: Path) -> None:
    from cliutil import triscan

    shutil.copytree(V1 / "laser_v1", tmp_path / "laser_v1")
    proc = triscan("resume", "laser_v1", "--out", "resumed.ply", "--no-progress",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "4 of 12 steps on disk, 8 to scan" in proc.stderr
    got = scanner.read_ply(tmp_path / "resumed.ply")
    want = scanner.read_ply(V1 / "laser_v1_uninterrupted.ply")
    _same_points(got.points, want.points)
    assert np.array_equal(got.colors, want.colors)
    # It stays a version-1 session that keeps reading (the new steps appended).
    assert sorted(scanner.read_session(tmp_path / "laser_v1").records) == list(range(12))


def test_v1_structured_session_reconstructs_to_its_scan(tmp_path: Path) -> None:
    cloud = scanner.reconstruct(V1 / "structured_v1")
    want = scanner.read_ply(V1 / "structured_v1_scan.ply")
    _same_points(cloud.points, want.points)
    fewer = scanner.reconstruct(V1 / "structured_v1", stride=2)
    assert 0 < len(fewer) < len(cloud) / 2
    with pytest.raises(scanner.InputError, match="does not apply"):
        scanner.reconstruct(V1 / "structured_v1", lasers=("left",))


def test_bad_files_are_told_apart_by_type(tmp_path: Path) -> None:
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(scanner.BadCalibrationFile, match="not valid JSON"):
        scanner.load_calibration(tmp_path / "c.json")
    with pytest.raises(scanner.CalibrationError) as missing:
        scanner.load_calibration(tmp_path / "absent.json")
    assert not isinstance(missing.value, scanner.BadFile)
    (tmp_path / "x.ply").write_bytes(b"not a ply at all")
    with pytest.raises(scanner.BadFile, match=r"x\.ply"):
        scanner.read_ply(tmp_path / "x.ply")
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.json").write_text('{"format": "triscan-session", "version": 9}')
    with pytest.raises(scanner.BadFile, match="version 9"):
        scanner.read_session(tmp_path / "s")


def test_calibration_package_example_runs_as_written(tmp_path: Path) -> None:
    """The example in ``calibration``'s docstring (its public API), as a script."""
    import calibration

    doc = calibration.__doc__ or ""
    block = doc[doc.index("    import calibration"):doc.index("On hardware")]
    script = tmp_path / "calibrate.py"
    script.write_text("\n".join(line[4:] for line in block.splitlines()) + "\n")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ViewResult" in proc.stdout and "Finished" in proc.stdout
    cal = scanner.load_calibration(tmp_path / "calibration.json")
    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        truth = rig.exact_calibration()
    fx, fx_true = cal.camera.matrix[0, 0], truth.camera.matrix[0, 0]
    assert abs(fx - fx_true) < 0.01 * fx_true
    assert {las.name for las in cal.lasers} == {las.name for las in truth.lasers}
    assert (tmp_path / "calibration.png").stat().st_size > 10_000


def test_v1_laser_session_reconstructs_its_steps_with_other_settings(tmp_path: Path) -> None:
    shutil.copytree(V1 / "laser_v1", tmp_path / "laser_v1")
    same = scanner.reconstruct(tmp_path / "laser_v1")
    want = scanner.read_ply(V1 / "laser_v1_uninterrupted.ply")
    recorded = np.isin(want.step, sorted(scanner.read_session(tmp_path / "laser_v1").records))
    _same_points(same.points, want.points[recorded])
    left = scanner.reconstruct(tmp_path / "laser_v1", lasers=("left",), min_z_mm=20.0)
    assert 0 < len(left) < len(same) and left.points[:, 2].min() >= 20.0
    assert set(np.unique(left.laser).tolist()) == {0}


def test_a_setting_this_triscan_does_not_know_is_named_not_dropped(tmp_path: Path) -> None:
    import json

    shutil.copytree(V1 / "structured_v1", tmp_path / "s")
    doc = json.loads((tmp_path / "s" / "session.json").read_text())
    doc["settings"]["focus_stacking"] = True
    (tmp_path / "s" / "session.json").write_text(json.dumps(doc))
    with pytest.raises(scanner.InputError, match="focus_stacking"):
        scanner.reconstruct(tmp_path / "s")


def test_every_rig_gives_the_board_contract() -> None:
    for firmware in ("virtual", "simavr"):
        with scanner.open_rig(_sim(firmware=firmware)) as rig:
            assert isinstance(rig.controller, scanner.Board)
            assert rig.controller.move_to(90.0) == pytest.approx(90.0, abs=0.1)
