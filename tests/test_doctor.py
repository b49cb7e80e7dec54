"""``triscan doctor``: each check finds its problem and says the fix in one sentence."""

from __future__ import annotations

import grp
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from scanner import doctor
from scanner.devices import SerialPortInfo
from scanner.errors import DeviceTimeout

UNO = SerialPortInfo("/dev/ttyACM0", "Arduino Uno", 0x2341, 0x0043, "Arduino")


def test_groups_missing_and_present() -> None:
    gid = grp.getgrnam("dialout").gr_gid
    missing = doctor.check_groups(("dialout",), uid=1000, member_gids=[])
    assert not missing[0].ok and "usermod -aG dialout" in missing[0].fix
    present = doctor.check_groups(("dialout",), uid=1000, member_gids=[gid])
    assert present[0].ok


def test_no_camera_says_so() -> None:
    found = doctor.check_camera([])
    assert not found[0].ok and found[0].fix


@pytest.mark.parametrize(("why", "needle"), [("busy", "close the program"),
                                             ("permission", "dialout")])
def test_a_port_that_cannot_be_opened(why: str, needle: str) -> None:
    (f,) = doctor.check_serial([UNO], open_port=lambda p: why,
                               identify=lambda p: pytest.fail("must not identify"))
    assert not f.ok and needle in f.fix


def test_a_board_without_triscan_firmware() -> None:
    def silent(port: str) -> str:
        raise DeviceTimeout("ID", port, 2.0)

    (f,) = doctor.check_serial([UNO], open_port=lambda p: "", identify=silent)
    assert not f.ok and "triscan firmware flash --port /dev/ttyACM0" in f.fix
    assert "ID" in f.message


@pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="AVR toolchain or simavr not installed (./install.sh installs them)")
def test_the_real_firmware_is_identified_through_its_port() -> None:
    from sim.simavr import SimavrBoard

    board = SimavrBoard()
    try:
        port = SerialPortInfo(board.port, "simavr pty", None, None, "")
        (f,) = doctor.check_serial([port])
    finally:
        board.close()
    assert f.ok, f
    assert "protocol 1" in f.message


def test_doctor_command_reports_and_exits_nonzero_on_problems(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "scanner", "doctor"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert "Traceback" not in proc.stderr
    problems = proc.stdout.count("FIX ")
    assert proc.returncode == (1 if problems else 0)
    assert ("problem" in proc.stdout.splitlines()[-1]) == bool(problems)
