"""Exclusive devices: a serial port or camera that triscan has open is refused to a second
opener with a one-line message naming the holder's PID (``scanner.devices.locks``)."""

from __future__ import annotations

import fcntl
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from scanner.devices import locks
from scanner.devices.serial_lines import open_port
from scanner.devices.v4l2 import V4L2Camera
from scanner.errors import CameraBusy, NotACaptureDevice, PortBusy, PortError
from tests.cliutil import assert_one_line_error, triscan

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="ptys, /proc and flock of Linux")

_TIOCGEXCL = 0x80045440  # Linux: is TIOCEXCL set on this terminal?
_HOLD = """
import sys
from scanner.devices.{module} import {name}
held = {call}
print("held", flush=True)
sys.stdin.readline()
"""


@pytest.fixture(autouse=True)
def lock_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Lock files in a folder of this test's own (children get it by the environment)."""
    folder = tmp_path / "locks"
    folder.mkdir()
    monkeypatch.setenv(locks.LOCK_DIR_ENV, str(folder))
    return folder


@pytest.fixture
def pty() -> Iterator[tuple[str, int]]:
    """A pseudo-terminal's device path and its other end kept open (as simavr keeps it)."""
    main, sub = os.openpty()
    try:
        yield os.ttyname(sub), sub
    finally:
        os.close(sub)
        os.close(main)


def _exclusive_flag(fd: int) -> int:
    return int.from_bytes(fcntl.ioctl(fd, _TIOCGEXCL, bytes(4)), sys.byteorder)


def _hold(module: str, name: str, call: str) -> subprocess.Popen[str]:
    """A second process that opens a device, says ``held`` and keeps it until stdin ends."""
    code = _HOLD.format(module=module, name=name, call=call)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[2])
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    if not ready or proc.stdout.readline().strip() != "held":
        proc.kill()
        _, err = proc.communicate(timeout=10)
        pytest.fail(f"the holding process did not start: {err}")
    return proc


def _end(proc: subprocess.Popen[str]) -> None:
    proc.kill()
    proc.communicate(timeout=10)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait(timeout=10)
    return proc.pid


# --------------------------------------------------------------------------- serial ports


def test_a_second_open_in_this_process_names_this_pid(pty: tuple[str, int]) -> None:
    path, _ = pty
    with open_port(path, 115200, 0.1):
        with pytest.raises(PortBusy) as info:
            open_port(path, 115200, 0.1)
    message = str(info.value)
    assert message.startswith(f"{path} is in use by PID {os.getpid()} (")
    assert message.endswith(")") and "\n" not in message


def test_a_second_process_is_named_until_it_ends(pty: tuple[str, int],
                                                 lock_folder: Path) -> None:
    path, _ = pty
    holder = _hold("serial_lines", "open_port", f"open_port({path!r}, 115200, 0.1)")
    try:
        with pytest.raises(PortBusy) as info:
            open_port(path, 115200, 0.1)
        assert str(info.value).startswith(f"{path} is in use by PID {holder.pid} (python")
        assert "\n" not in str(info.value)
    finally:
        _end(holder)  # SIGKILL: no close, the kernel drops the flock; the file stays
    (stale,) = lock_folder.iterdir()
    assert stale.read_text().startswith(f"{holder.pid}\n")
    with open_port(path, 115200, 0.1):
        assert stale.read_text().startswith(f"{os.getpid()}\n")


def test_a_stale_lock_file_of_a_dead_pid_is_taken_over(pty: tuple[str, int]) -> None:
    path, _ = pty
    file = locks.lock_path(path)
    dead = _dead_pid()
    file.write_text(f"{dead}\ntriscan scan\n")
    port = open_port(path, 115200, 0.1)
    try:
        assert file.read_text().split("\n")[0] == str(os.getpid())
    finally:
        port.close()
    assert not file.exists()
    assert locks.holder_of(file) == "another program"  # no file, or a dead PID, names no one


def test_close_releases_the_port_and_its_exclusive_flag(pty: tuple[str, int]) -> None:
    path, sub = pty
    port = open_port(path, 115200, 0.1)
    assert _exclusive_flag(sub) == 1  # TIOCEXCL: programs without lock files are kept off
    assert locks.lock_path(path).exists()
    port.close()
    assert _exclusive_flag(sub) == 0  # the pty stays open on simavr's side: the flag must go
    assert not locks.lock_path(path).exists()
    port.close()  # again: nothing
    with open_port(path, 115200, 0.1) as again:
        assert again.is_open
    with open_port(path, 115200, 0.1):  # `with` released it too
        pass


def test_a_failed_open_releases_the_lock(pty: tuple[str, int]) -> None:
    path, _ = pty
    with pytest.raises(PortError, match=f"cannot open serial port {path}"):
        open_port(path, -5, 0.1)  # pyserial refuses the baud rate after the lock was taken
    assert not locks.lock_path(path).exists()
    open_port(path, 115200, 0.1).close()


def test_a_symlink_to_the_port_shares_its_lock(pty: tuple[str, int], tmp_path: Path) -> None:
    path, _ = pty
    link = tmp_path / "ttyACM-by-id"
    link.symlink_to(path)
    with open_port(path, 115200, 0.1), pytest.raises(PortBusy, match=f"^{link} is in use by PID"):
        open_port(str(link), 115200, 0.1)


def test_two_ptys_do_not_collide(pty: tuple[str, int]) -> None:
    path, _ = pty
    main, sub = os.openpty()
    try:
        with open_port(path, 115200, 0.1), open_port(os.ttyname(sub), 115200, 0.1) as other:
            assert other.is_open
    finally:
        os.close(sub)
        os.close(main)


def test_a_program_without_lock_files_is_named_by_its_open_port(pty: tuple[str, int]) -> None:
    path, _ = pty
    holder = _hold("serial_lines", "serial",
                   f"__import__('serial').Serial({path!r}, 115200, exclusive=True)")
    try:
        with pytest.raises(PortBusy) as info:
            open_port(path, 115200, 0.1)
    finally:
        _end(holder)
    assert str(info.value).startswith(f"{path} is in use by PID {holder.pid} (python")


def test_sim_urls_lock_nothing(lock_folder: Path) -> None:
    with open_port("sim://", 115200, 0.1) as a, open_port("sim://", 115200, 0.1) as b:
        assert a.is_open and b.is_open
        assert not isinstance(a, serial.Serial)  # the simulator's port, not a device
    assert list(lock_folder.iterdir()) == []


def test_the_cli_reports_a_busy_port_in_one_line(pty: tuple[str, int], tmp_path: Path) -> None:
    path, _ = pty
    with open_port(path, 115200, 0.1):
        proc = triscan("devices", "set", "--port", path, "--profile", "devices.json",
                       cwd=tmp_path, timeout=60)
    assert proc.returncode == 1
    assert_one_line_error(proc, f"{path} is in use by PID {os.getpid()} (")
    assert not (tmp_path / "devices.json").exists()


# --------------------------------------------------------------------------- cameras


def test_a_camera_held_by_another_process_names_it(tmp_path: Path) -> None:
    node = tmp_path / "video0"  # stands in for /dev/video0: the lock file is all that counts
    node.write_bytes(b"")
    holder = _hold("locks", "DeviceLock", f"DeviceLock({str(node)!r}, name='camera')")
    try:
        with pytest.raises(CameraBusy) as info:
            V4L2Camera(node)
        assert str(info.value) == f"camera {node} is in use by PID {holder.pid} (" \
            + locks._command(holder.pid) + ")"
    finally:
        _end(holder)
    with pytest.raises(NotACaptureDevice):  # free now: opened, and refused as no V4L2 node
        V4L2Camera(node)
    assert not locks.lock_path(node).exists()  # that error path released the lock


def test_camera_locks_are_shared_within_a_process(tmp_path: Path) -> None:
    node = tmp_path / "video1"
    node.write_bytes(b"")
    first = locks.DeviceLock(node, name=f"camera {node}", error=CameraBusy, shared=True)
    second = locks.DeviceLock(node, name=f"camera {node}", error=CameraBusy, shared=True)
    with pytest.raises(CameraBusy, match=f"PID {os.getpid()}"):  # an unshared lock is kept off
        locks.DeviceLock(node, name=f"camera {node}", error=CameraBusy)
    first.release()
    assert second.held and locks.lock_path(node).exists()  # the file goes with the last
    with pytest.raises(CameraBusy):
        locks.DeviceLock(node, name=f"camera {node}", error=CameraBusy)
    second.release()
    with locks.DeviceLock(node, name=f"camera {node}", error=CameraBusy) as third:
        assert third.held


def test_the_holders_pid_is_awaited_briefly(tmp_path: Path) -> None:
    # The winner writes its PID just after taking the flock; an empty file names no one
    # after the short wait, which is bounded.
    file = tmp_path / "empty.lock"
    file.write_text("")
    start = time.monotonic()
    assert locks.holder_of(file) == "another program"
    assert time.monotonic() - start < 1.0


def test_a_busy_port_held_in_this_process_without_lock_file_keeps_the_plain_message(
        pty: tuple[str, int]) -> None:
    path, _ = pty
    held = serial.Serial(path, 115200, exclusive=True)  # flock on the port, no lock file
    try:
        with pytest.raises(PortBusy, match="another program is using the port") as info:
            open_port(path, 115200, 0.1)
    finally:
        held.close()
    assert "PID" not in str(info.value)  # this process is not another program to name
    assert not locks.lock_path(path).exists()
