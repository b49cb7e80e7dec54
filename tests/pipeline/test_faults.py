"""Fault matrix: a fault at each stage of a scan and a calibration not covered elsewhere.

Covered elsewhere (not repeated): camera unplugged (test_scan_faults,
test_calibration_faults), frames stop in a paced scan (test_pacing), serial cable
pulled with the virtual firmware (test_scan_faults), board hangs (test_session),
watchdog (test_firmware_simavr), disk full (test_session_storage), SIGKILL
(test_session).  Here: the real firmware under simavr reset or unplugged mid-scan,
the session directory deleted mid-scan, SIGTERM mid-scan, and a calibration whose
camera stops delivering frames.  Each stops with one line naming what failed,
keeps what was captured and leaves the lasers off (the pins under simavr, the
virtual firmware's state in the simulator).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from cliutil import triscan
from sessionutil import assert_same_cloud, session_records
from toolcheck import simavr_missing

from scanner.devices.controller import Controller
from scanner.errors import CameraFrameTimeout
from scanner.io.ply import read_ply
from scanner.io.session import read_session
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import SimRig, create_rig
from sim.firmware import VirtualFirmware
from sim.simavr import SimavrBoard

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
SMALL = ["--sim", "--resolution", "320x240", "--no-progress", "--seed", "3"]
STEPS = 12


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("triscan: error:")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted session scan of STEPS steps."""
    folder = tmp_path_factory.mktemp("ref")
    proc = triscan("scan", *SMALL, "--steps", str(STEPS), "--session", "s", "--out", "ref.ply",
                   cwd=folder)
    assert proc.returncode == 0, proc.stderr
    return folder


@pytest.fixture
def simavr_rig(simavr_binaries: tuple[Path, Path]) -> Iterator[SimRig]:
    """A small rig on the real C firmware under simavr."""
    rig = create_rig(seed=3, width=320, height=240, firmware="simavr")
    try:
        yield rig
    finally:
        rig.close()


@pytest.fixture(autouse=True)
def _ci_needs_simavr(request: pytest.FixtureRequest) -> None:
    """Under CI a missing AVR toolchain fails the simavr cases instead of skipping them."""
    if "simavr_rig" in request.fixturenames and ON_CI and (why := simavr_missing()):
        pytest.fail(f"CI must run the simavr fault cases: {why}", pytrace=False)


def _pins_off(board: SimavrBoard) -> bool:
    """Every laser pin low, and the last pin event of each laser a fall."""
    last: dict[int, bool] = {}
    for _, laser, level in board.laser_events:
        last[laser] = level
    return not any(board.lasers) and not any(last.values())


def _wait(cond, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)


# --------------------------------------------------------------------------- simavr


def test_board_reset_mid_scan_under_simavr_stops_with_lasers_off(simavr_rig: SimRig) -> None:
    board = simavr_rig.firmware
    assert isinstance(board, SimavrBoard)
    reset_sent = threading.Event()

    def reset_during_the_next_move() -> None:
        # A second opener of the pty (the tests run as root, TIOCEXCL does not stop it):
        # RESET arrives while WAIT is pending and runs as the move ends: a banner mid-scan.
        _wait(lambda: board.state_at().moving, "the table to move", 10.0)
        with serial.Serial(board.port, 115200, timeout=1.0) as other:
            other.write(b"RESET\n")
        reset_sent.set()

    def progress(done: int, total: int) -> None:
        if done == 3:
            threading.Thread(target=reset_during_the_next_move, daemon=True).start()

    with Controller(simavr_rig.port, timeout=1.0) as ctl:
        result = run_scan(ctl, simavr_rig.camera, simavr_rig.ground_truth,
                          ScanSettings(steps=8), progress=progress)
        assert reset_sent.wait(10.0)
    assert _pins_off(board)
    assert not result.complete and result.stopped_by, "a reset board must stop the scan"
    assert board.port in result.stopped_by, result.stopped_by
    assert 3 <= result.steps_done < 8 and len(result.cloud) > 0
    assert result.cloud.step.max() == result.steps_done - 1


def test_virtual_board_reset_mid_move_stops_the_scan() -> None:
    rig = create_rig(seed=3, width=320, height=240)
    fw = rig.firmware
    assert isinstance(fw, VirtualFirmware)

    def reset_mid_move() -> None:
        _wait(lambda: fw.state_at().moving, "the table to move", 10.0)
        fw.restart()  # the reset button, a brown-out: banner, position 0, lasers off

    def progress(done: int, total: int) -> None:
        if done == 3:
            threading.Thread(target=reset_mid_move, daemon=True).start()

    try:
        with Controller(rig.port, timeout=0.5) as ctl:
            result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=8),
                              progress=progress)
        assert _lasers_off(fw)
        assert not result.complete and "sim://" in (result.stopped_by or "")
        assert result.steps_done == 3
    finally:
        rig.close()


def test_serial_cable_pulled_mid_scan_under_simavr(simavr_rig: SimRig) -> None:
    board = simavr_rig.firmware
    assert isinstance(board, SimavrBoard)
    lit_before: list[bool] = []

    def progress(done: int, total: int) -> None:
        if done == 3:
            lit_before.append(any(board.state_at().lasers))
            board.close()  # the USB cable pulled: the board and its pty are gone

    with Controller(simavr_rig.port, timeout=0.5) as ctl:
        t0 = time.monotonic()
        result = run_scan(ctl, simavr_rig.camera, simavr_rig.ground_truth,
                          ScanSettings(steps=8), progress=progress)
        elapsed = time.monotonic() - t0
    assert lit_before == [False]  # between steps the pins were low: unplugged with lasers off
    assert not board.running and _pins_off(board)
    assert not result.complete and board.port in result.stopped_by, result.stopped_by
    assert "after 3 of 8 steps" in result.stopped_by
    assert result.steps_done == 3 and result.cloud.step.max() == 2
    assert elapsed < 30


# --------------------------------------------------------------------------- virtual firmware


def _spy_firmwares(monkeypatch: pytest.MonkeyPatch) -> list[VirtualFirmware]:
    made: list[VirtualFirmware] = []
    real_init = VirtualFirmware.__init__

    def spy(self: VirtualFirmware, *args: object, **kwargs: object) -> None:
        real_init(self, *args, **kwargs)
        made.append(self)

    monkeypatch.setattr(VirtualFirmware, "__init__", spy)
    return made


def _lasers_off(fw: VirtualFirmware) -> bool:
    return not any(fw.state_at().lasers)


def test_session_directory_deleted_mid_scan(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from scanner.cli.main import main

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / ".config"))
    monkeypatch.chdir(tmp_path)
    firmwares = _spy_firmwares(monkeypatch)
    session = tmp_path / "s"
    deleted = threading.Event()

    def delete_after_two_steps() -> None:
        _wait(lambda: session_records(session) >= 2, "two steps on disk", 60.0)
        shutil.rmtree(session)
        deleted.set()

    threading.Thread(target=delete_after_two_steps, daemon=True).start()
    rc = main(["scan", *SMALL, "--steps", str(STEPS), "--session", "s", "--out", "d.ply"])
    err = capsys.readouterr().err
    assert deleted.is_set()
    assert rc != 0 and "Traceback" not in err
    errors = _error_lines(err)
    assert len(errors) == 1, err
    assert "s" in errors[0] and ("session" in errors[0] or "steps.log" in errors[0]), errors[0]
    assert len(firmwares) == 1 and _lasers_off(firmwares[0])
    # The scan goes on into the unlinked steps.log and notices at the end: nothing is lost.
    assert "session s does not exist" in errors[0], errors[0]
    assert len(read_ply(tmp_path / "d.ply")) > 1000


def test_sigterm_mid_scan_ends_in_one_line_and_leaves_the_session_resumable(
        reference: Path, tmp_path: Path) -> None:
    proc, done = _sigterm_scan(tmp_path)
    assert proc.returncode in (1, 130, 143), proc.returncode
    errors = _error_lines(proc.stderr)
    assert len(errors) == 1 and "triscan resume s" in errors[0], proc.stderr
    assert 2 <= done < STEPS


def test_sigterm_mid_scan_then_resume_gives_the_uninterrupted_cloud(reference: Path,
                                                                   tmp_path: Path) -> None:
    proc, done = _sigterm_scan(tmp_path)
    assert "Traceback" not in proc.stderr
    assert 2 <= done < STEPS
    assert not (tmp_path / "cut.ply").exists()
    res = triscan("resume", "s", "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"{done} of {STEPS} steps on disk" in res.stderr
    assert_same_cloud(reference / "ref.ply", tmp_path / "cut.ply")


def _sigterm_scan(tmp_path: Path) -> tuple[subprocess.CompletedProcess, int]:
    """A session scan sent SIGTERM after two steps; the process and the steps on disk."""
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / ".config")}
    proc = subprocess.Popen([sys.executable, "-m", "scanner", "scan", *SMALL, "--steps",
                             str(STEPS), "--session", "s", "--out", "cut.ply"], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait(lambda: session_records(tmp_path / "s") >= 2 or proc.poll() is not None,
              "two steps on disk", 120.0)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    done = len(read_session(tmp_path / "s").records)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", stderr), done


def test_calibration_whose_camera_stops_delivering_frames(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import calibration.cli as calibration_cli
    from scanner.cli.main import main

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / ".config"))
    monkeypatch.chdir(tmp_path)
    firmwares = _spy_firmwares(monkeypatch)
    real_open = calibration_cli.open_rig
    delivered: list[int] = []

    def open_rig_whose_camera_stops(options):
        rig = real_open(options)
        camera = rig.camera
        inner = camera._capture

        def capture(timeout: float, not_before: float | None):
            # 8 hand-held views, then the table angles: frames stop during the angles.
            if len(delivered) >= 8 + 3 * 2 + 1:
                raise CameraFrameTimeout(f"camera {camera.name} delivered no frame within "
                                         f"{timeout:.1f} s")
            delivered.append(1)
            return inner(timeout, not_before)

        camera._capture = capture
        return rig

    monkeypatch.setattr(calibration_cli, "open_rig", open_rig_whose_camera_stops)
    rc = main(["calibrate", "--sim", "--resolution", "640x480", "--views", "8",
               "--angles=-40:40:10", "--no-progress", "--out", "cal.json"])
    err = capsys.readouterr().err
    assert rc != 0 and "Traceback" not in err
    errors = _error_lines(err)
    assert len(errors) == 1, err
    assert "camera sim" in errors[0] and "no frame" in errors[0], errors[0]
    assert len(delivered) == 15
    assert len(firmwares) == 1 and _lasers_off(firmwares[0])
    assert not list(tmp_path.glob("cal*.json")), list(tmp_path.iterdir())


def test_an_interrupt_turned_into_another_error_is_still_the_interrupt(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # Open3D's import turns a KeyboardInterrupt into "ImportError: initialization failed"
    # (found by bench_faults: a SIGTERM during start-up ended in a traceback).
    import argparse

    import scanner.cli.main as cli_main

    def command(args: argparse.Namespace) -> int:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None
        return 0

    def parser() -> argparse.ArgumentParser:
        p = argparse.ArgumentParser()
        p.add_argument("-v", "--verbose", action="count", default=0)
        p.set_defaults(func=command)
        return p

    monkeypatch.setattr(cli_main, "build_parser", parser)
    before = signal.getsignal(signal.SIGTERM)
    assert cli_main.main([]) == 130
    assert capsys.readouterr().err == "triscan: interrupted\n"
    assert signal.getsignal(signal.SIGTERM) is before  # handlers put back


def test_sigterm_after_the_command_returned_ends_with_its_status(tmp_path: Path) -> None:
    # Python's teardown after a scan (Open3D's) took up to a second, and a SIGTERM then
    # killed the process (status -15) although everything was written.
    code = ("import atexit, os, signal, time\n"
            "import scanner.cli.main as m\n"
            "def slow_teardown():\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(20)\n"
            "def command():\n"
            "    atexit.register(slow_teardown)\n"
            "    return 7\n"
            "m.main = command\n"
            "m.console()\n")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 7, proc.stderr  # the command's status, not -15
    assert "Traceback" not in proc.stderr and time.monotonic() - t0 < 15
