"""A full disk or an I/O error while a session writes.

The scan stops with one line naming the steps kept, every recorded step stays
readable, and ``triscan resume`` continues once there is room.  The full disk
is a real one: a small tmpfs mounted for the test (this needs root; CI runs as
root and fails here if it cannot mount).  I/O errors a disk does not give on
demand (EIO, EROFS) come from the file layer's seam,
:func:`scanner.io.atomic.open_for_writing`.
"""

from __future__ import annotations

import errno
import os
import re
import struct
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from scanner.errors import DeviceError, DiskFull, InputError, StorageError
from scanner.io import atomic
from scanner.io.session import SessionWriter, read_session

PAGE = 4096
INFO = {"mode": "laser", "steps": 12, "settings": {"lasers": ["left"]}}


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """An empty 1 MiB tmpfs of the test's own."""
    on_ci = os.environ.get("CI", "").lower() in ("1", "true", "yes")
    if os.geteuid() != 0 and not on_ci:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"cannot mount a tmpfs at {mnt}: {proc.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _free(mnt: Path) -> int:
    st = os.statvfs(mnt)
    return st.f_bavail * st.f_frsize


def _fill(mnt: Path, leave: int) -> Path:
    """A file that leaves between ``leave`` and ``leave + PAGE`` bytes free on ``mnt``."""
    filler = mnt / "filler"
    size = (_free(mnt) - leave) // PAGE * PAGE
    assert size > 0
    with open(filler, "wb") as f:
        f.write(b"\0" * size)
    assert leave <= _free(mnt) < leave + PAGE
    return filler


def _step(k: int) -> dict[str, np.ndarray]:
    """A laser step's record, about 23 kB in steps.log (laser records are not compressed)."""
    rng = np.random.default_rng(k)
    return {"angle": np.array(k * 30.0), "left/pixels": rng.random((1200, 2)),
            "left/colors": rng.integers(0, 256, (1200, 3), dtype=np.uint8)}


def _record_bytes(k: int) -> int:
    """Bytes step ``k``'s record takes in steps.log."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **_step(k))
    return 16 + len(buf.getvalue())


def _frames(k: int) -> dict[str, np.ndarray]:
    """Three noise frames, about 30 kB each as PNG (noise does not compress)."""
    rng = np.random.default_rng(100 + k)
    return {name: rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)
            for name in ("off", "left", "right")}


def _log_steps(folder: Path) -> list[int]:
    """Steps of the complete records in steps.log, in order (headers only)."""
    data, pos, steps = (folder / "steps.log").read_bytes(), 0, []
    while len(data) - pos >= 16:
        _, step, length, _ = struct.unpack_from("<4sIII", data, pos)
        if len(data) - pos - 16 < length:
            break
        steps.append(step)
        pos += 16 + length
    return steps


def _assert_steps_are(folder: Path, steps: list[int]) -> None:
    """The session reads back exactly ``steps``, each as written, with nothing to report."""
    session = read_session(folder)
    assert session.problems == []
    assert sorted(session.records) == steps
    for k in steps:
        for key, value in _step(k).items():
            assert np.array_equal(session.records[k][key], value)
    assert (folder / "steps.log").stat().st_size == sum(_record_bytes(k) for k in steps)


def test_a_full_disk_stops_with_one_line_and_every_recorded_step_reads(
        small_disk: Path) -> None:
    folder = small_disk / "s"
    writer = SessionWriter(folder, INFO, calibration_json="{}")
    filler = _fill(small_disk, leave=int(3.5 * _record_bytes(0)))
    for k in range(3):
        writer.record(k, _step(k), {})
    with pytest.raises(DiskFull) as info:
        writer.record(3, _step(3), {})
    message = f"session {folder}: no space left on device after step 3; steps 0-2 are kept"
    assert str(info.value) == message
    assert info.value.errno == errno.ENOSPC and not isinstance(info.value, DeviceError)
    # The record that did not fit was cut back out: the log is whole, no "cut short".
    _assert_steps_are(folder, [0, 1, 2])
    # Still full: the same answer, and still nothing half-written.
    with pytest.raises(DiskFull, match="after step 3; steps 0-2 are kept"):
        writer.record(3, _step(3), {})
    _assert_steps_are(folder, [0, 1, 2])
    writer.close()

    filler.unlink()
    with SessionWriter(folder, resume=True) as again:
        assert again.done == {0, 1, 2} and again.session.problems == []
        for k in range(3, 12):
            again.record(k, _step(k), {})
    _assert_steps_are(folder, list(range(12)))


def test_frames_of_a_step_that_did_not_fit_are_removed(small_disk: Path) -> None:
    folder = small_disk / "s"
    writer = SessionWriter(folder, INFO, calibration_json="{}", keep_frames=True)
    # Room for about two and a half steps of three frames and a record.
    _fill(small_disk, leave=250_000)
    failed = None
    for k in range(12):
        try:
            writer.record(k, _step(k), _frames(k))
        except DiskFull as exc:
            failed, message = k, str(exc)
            break
    writer.close()
    assert failed is not None and failed >= 2, "the disk never filled up"
    kept = f"steps 0-{failed - 1} are kept" if failed > 1 else "step 0 is kept"
    assert message == f"session {folder}: no space left on device after step {failed}; {kept}"
    _assert_steps_are(folder, list(range(failed)))
    # Every kept step has all its frames, whole; the failed one has none, and no temporary
    # file is left behind.
    names = sorted(p.name for p in (folder / "frames").iterdir())
    assert names == sorted(f"step_{k:05d}_{n}.png" for k in range(failed)
                           for n in ("off", "left", "right"))
    session = read_session(folder)
    for k in range(failed):
        for name, image in _frames(k).items():
            assert np.array_equal(session.frame(k, name), image)


def test_a_full_disk_while_creating_the_session_leaves_the_folder_empty(
        small_disk: Path) -> None:
    folder = small_disk / "s"
    folder.mkdir()
    filler = _fill(small_disk, leave=0)
    with pytest.raises(DiskFull) as info:
        SessionWriter(folder, INFO, calibration_json="{}" + " " * 10_000)
    assert str(info.value) == f"session {folder}: no space left on device while creating it"
    assert os.listdir(folder) == []
    filler.unlink()
    with SessionWriter(folder, INFO, calibration_json="{}") as writer:  # not "not empty"
        writer.record(0, _step(0), {})
    _assert_steps_are(folder, [0])


def test_a_file_that_does_not_fit_is_disk_full_naming_it(small_disk: Path) -> None:
    path = small_disk / "cloud.ply"
    with pytest.raises(DiskFull) as info:
        atomic.atomic_write(path, b"x" * 2_000_000, "point cloud")
    assert str(info.value) == f"cannot write point cloud to {path}: No space left on device"
    assert os.listdir(small_disk) == []  # no temporary file left
    with pytest.raises(InputError, match="does not exist"):  # still the user's mistake
        atomic.atomic_write(small_disk / "no" / "cloud.ply", b"x", "point cloud")


class FaultyFile:
    """An unbuffered file whose writes fail once ``budget`` bytes are written."""

    def __init__(self, inner, faults: dict) -> None:
        self.inner, self.faults = inner, faults

    def write(self, data) -> int:
        budget = self.faults.get("budget")
        if budget is not None:
            if budget <= 0:
                code = self.faults.get("errno", errno.EIO)
                raise OSError(code, os.strerror(code), self.inner.name)
            data = memoryview(data)[:budget]
        n = self.inner.write(data)
        if budget is not None:
            self.faults["budget"] = budget - n
        return n

    def truncate(self, size: int) -> int:
        if self.faults.get("truncate_fails"):
            raise OSError(errno.EIO, os.strerror(errno.EIO), self.inner.name)
        return self.inner.truncate(size)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def __enter__(self) -> FaultyFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.inner.close()


@pytest.fixture
def faults(monkeypatch: pytest.MonkeyPatch) -> dict:
    """Faults of the files opened for writing whose name passes ``faults["which"]``
    (``budget``: bytes that still go through; ``errno``; ``truncate_fails``)."""
    state: dict = {"which": lambda path: False}
    real = atomic.open_for_writing

    def opener(path, mode="wb"):
        f = real(path, mode)
        return FaultyFile(f, state) if state["which"](Path(path)) else f

    monkeypatch.setattr(atomic, "open_for_writing", opener)
    return state


def test_an_io_error_in_the_middle_of_a_record_leaves_the_log_whole(
        tmp_path: Path, faults: dict) -> None:
    folder = tmp_path / "s"
    faults["which"] = lambda path: path.name == "steps.log"
    writer = SessionWriter(folder, INFO, calibration_json="{}")
    for k in (0, 1, 2, 5, 6):  # steps 3 and 4 are still to scan
        writer.record(k, _step(k), {})
    faults["budget"] = 5000  # the header and part of the payload reach the disk
    with pytest.raises(StorageError) as info:
        writer.record(7, _step(7), {})
    assert not isinstance(info.value, DiskFull) and info.value.errno == errno.EIO
    assert str(info.value) == (f"session {folder}: input/output error after step 7; "
                               "steps 0-2, 5-6 are kept")
    _assert_steps_are(folder, [0, 1, 2, 5, 6])
    # The error passes (a loose cable pushed back): the same writer goes on.
    faults.pop("budget")
    writer.record(7, _step(7), {})
    writer.close()
    _assert_steps_are(folder, [0, 1, 2, 5, 6, 7])
    with SessionWriter(folder, resume=True) as again:
        for k in (3, 4, *range(8, 12)):
            again.record(k, _step(k), {})
    _assert_steps_are(folder, list(range(12)))
    assert _log_steps(folder) == [0, 1, 2, 5, 6, 7, 3, 4, 8, 9, 10, 11]


def test_a_record_that_cannot_be_cut_back_is_dropped_on_resume(
        tmp_path: Path, faults: dict) -> None:
    folder = tmp_path / "s"
    faults["which"] = lambda path: path.name == "steps.log"
    writer = SessionWriter(folder, INFO, calibration_json="{}")
    for k in range(3):
        writer.record(k, _step(k), {})
    faults.update(budget=5000, truncate_fails=True)
    with pytest.raises(StorageError, match="input/output error after step 3; steps 0-2 are"):
        writer.record(3, _step(3), {})
    size = (folder / "steps.log").stat().st_size
    assert size == sum(_record_bytes(k) for k in range(3)) + 5000
    # Nothing may follow the cut record, where the reader would never get to it.
    faults.pop("budget")
    with pytest.raises(StorageError, match="after step 4; steps 0-2 are kept"):
        writer.record(4, _step(4), {})
    assert (folder / "steps.log").stat().st_size == size
    writer.close()
    session = read_session(folder)
    assert sorted(session.records) == [0, 1, 2]
    assert len(session.problems) == 1 and "step 3 cut short" in session.problems[0]

    faults.pop("truncate_fails")
    with SessionWriter(folder, resume=True) as again:
        assert again.done == {0, 1, 2}
        for k in range(3, 12):
            again.record(k, _step(k), {})
    _assert_steps_are(folder, list(range(12)))


def test_a_frame_that_cannot_be_written_takes_the_step_with_it(
        tmp_path: Path, faults: dict) -> None:
    folder = tmp_path / "s"
    opened = []

    def second_frame_of_step_2(path: Path) -> bool:
        if path.parent.name != "frames":
            return False
        opened.append(path)
        return len(opened) == 2 * 3 + 2

    faults.update(which=second_frame_of_step_2, budget=1000, errno=errno.EROFS)
    with SessionWriter(folder, INFO, calibration_json="{}", keep_frames=True) as writer:
        for k in range(2):
            writer.record(k, _step(k), _frames(k))
        with pytest.raises(StorageError) as info:
            writer.record(2, _step(2), _frames(2))
    assert str(info.value) == (f"session {folder}: read-only file system after step 2; "
                               "steps 0-1 are kept")
    _assert_steps_are(folder, [0, 1])
    names = sorted(p.name for p in (folder / "frames").iterdir())
    assert len(names) == 6 and not any(re.match(r"step_00002|\.tmp-", n) for n in names)


SCAN = ["scan", "--sim", "--steps", "12", "--resolution", "160x120", "--no-noise",
        "--no-progress", "--seed", "3"]


def _pages(nbytes: int) -> int:
    return -(-nbytes // PAGE) * PAGE


def test_a_scan_that_fills_the_disk_stops_in_one_line_and_resume_finishes_it(
        small_disk: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from scanner.cli.main import main
    from scanner.io.ply import read_ply
    from sim.firmware import VirtualFirmware

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / ".config"))
    monkeypatch.chdir(tmp_path)
    assert main([*SCAN, "--session", "ref", "--out", "ref.ply"]) == 0
    capsys.readouterr()

    # Room for the session's files and five and a half steps: the sixth does not fit.
    ref = tmp_path / "ref"
    log_bytes = (ref / "steps.log").read_bytes()
    sizes, pos = [], 0
    while pos < len(log_bytes):
        sizes.append(16 + struct.unpack_from("<I", log_bytes, pos + 8)[0])
        pos += sizes[-1]
    files = sum(_pages((ref / n).stat().st_size) for n in ("calibration.json", "session.json"))
    filler = _fill(small_disk, leave=files + sum(sizes[:5]) + sizes[5] // 2)

    firmwares: list[VirtualFirmware] = []
    real_init = VirtualFirmware.__init__

    def spy_init(self, *args, **kwargs) -> None:
        real_init(self, *args, **kwargs)
        firmwares.append(self)

    lit_at_close: list[bool] = []
    real_close = SessionWriter.close

    def spy_close(self) -> None:  # right after the scan loop: before the laser watchdog
        lit_at_close.append(any(any(fw.state_at().lasers) for fw in firmwares))
        real_close(self)

    monkeypatch.setattr(VirtualFirmware, "__init__", spy_init)
    monkeypatch.setattr(SessionWriter, "close", spy_close)
    folder = small_disk / "s"
    status = main([*SCAN, "--session", str(folder), "--out", "cut.ply"])
    err = capsys.readouterr().err
    assert status == 1, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("triscan: error:")]
    assert len(errors) == 1, err
    found = re.search(r"no space left on device after step (\d+);", errors[0])
    assert found, errors[0]
    n = int(found.group(1))
    assert 3 <= n <= 7, errors[0]
    assert (f"session {folder}: no space left on device after step {n}; steps 0-{n - 1} "
            "are kept") in errors[0]
    assert firmwares and lit_at_close and not any(lit_at_close)
    assert not any(any(fw.state_at().lasers) for fw in firmwares)
    session = read_session(folder)
    assert sorted(session.records) == list(range(n)) and session.problems == []

    filler.unlink()
    assert main(["resume", str(folder), "--no-progress"]) == 0, capsys.readouterr().err
    a, b = read_ply(tmp_path / "ref.ply"), read_ply(tmp_path / "cut.ply")
    assert len(a) > 500 and len(a) == len(b)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.colors, b.colors)


def test_an_interrupt_after_a_record_was_written_keeps_it(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C or SIGTERM landing while a whole record is being flushed: the step is kept
    (it was cut back out of steps.log once, losing a step the disk held)."""
    folder = tmp_path / "s"
    writer = SessionWriter(folder, INFO, calibration_json="{}")
    writer.record(0, _step(0), {})
    real_fsync = os.fsync

    def interrupted(fd: int) -> None:
        real_fsync(fd)
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.record(1, _step(1), {})
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert writer.done == {0, 1}
    writer.close()
    assert sorted(read_session(folder).records) == [0, 1]
    assert _log_steps(folder) == [0, 1]
