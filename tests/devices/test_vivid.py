"""The camera contract on a real V4L2 driver: vivid, in a qemu guest (``tests/vivid/``).

This machine's kernel has no video devices, so one test boots a small guest with
Debian's kernel and the ``vivid`` virtual camera and runs
``tests/devices/test_camera_contract.py`` there with ``TRISCAN_V4L2_DEVICE=/dev/video0``, then
reads the guest's junit report: a ``v4l2`` test skipped inside the guest would otherwise
pass here unseen. Without qemu or a static busybox that test is skipped, except under CI
(``CI`` set), where ``./install.sh`` has installed them and their absence is a failure.

The other tests need no qemu: the scripts parse, the command reaches the guest's shell
word for word, and a build with a missing piece says which.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from vivid.guest import (
    BUILD_SH,
    GUEST_OUT,
    INIT,
    GuestResult,
    guest_script,
    missing,
    run_in_guest,
)

# Run inside the guest: the camera contract and the real-hardware commands on vivid.
# The contract ends by pressing vivid's Disconnect button, so it runs last.
GUEST_TESTS = ("tests/devices/test_hardware_path.py", "tests/devices/test_camera_contract.py")
GUEST_TIMEOUT_S = 600.0  # TCG on CI's two cores; a run takes well under a minute here


@dataclass
class JunitSummary:
    """Test names in a junit report, by outcome."""

    passed: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def read_junit(path: Path) -> JunitSummary:
    """Sort every ``testcase`` of the junit report at ``path`` by its outcome.

    Parameters
    ----------
    path : Path
        A report written by ``pytest --junitxml``.

    Returns
    -------
    JunitSummary
        ``classname::name`` of each test case under its outcome (xfail counts as skipped).
    """
    summary = JunitSummary()
    for case in ET.parse(path).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        tags = {child.tag for child in case}
        if "error" in tags:
            summary.errors.append(name)
        elif "failure" in tags:
            summary.failed.append(name)
        elif "skipped" in tags:
            summary.skipped.append(name)
        else:
            summary.passed.append(name)
    return summary


def _is_v4l2(name: str) -> bool:
    return "v4l2" in name.lower()


def check_contract_run(result: GuestResult, junit: Path) -> JunitSummary:
    """Assert that a guest run of the contract passed with its V4L2 tests really run.

    Parameters
    ----------
    result : GuestResult
        The guest run.
    junit : Path
        Where its junit report should be on the host.

    Returns
    -------
    JunitSummary
        The report, for more checks.
    """
    tail = "\n".join(result.output.splitlines()[-80:])
    assert junit.is_file(), f"the guest wrote no {junit.name} (exit {result.rc}):\n{tail}"
    summary = read_junit(junit)
    assert not summary.failed and not summary.errors, \
        f"in the guest, failed: {summary.failed}, errors: {summary.errors}\n{tail}"
    assert result.rc == 0, f"pytest in the guest exited {result.rc}:\n{tail}"
    skipped = [name for name in summary.skipped if _is_v4l2(name)]
    assert not skipped, f"V4L2 tests skipped in the guest (a silent pass): {skipped}\n{tail}"
    assert any(_is_v4l2(name) for name in summary.passed), \
        f"no test with 'v4l2' in its name passed in the guest: {summary.passed}\n{tail}"
    return summary


# --------------------------------------------------------------------------- no qemu needed


@pytest.mark.parametrize("script", [BUILD_SH, INIT], ids=["build.sh", "init"])
def test_scripts_parse(script: Path) -> None:
    proc = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_missing_is_a_reason_or_none() -> None:
    reason = missing()
    assert reason is None or (isinstance(reason, str) and reason)


def test_the_command_reaches_the_guest_shell_word_for_word(tmp_path: Path) -> None:
    words = ["a b", "'", '"$HOME"', "`id`", "line\nbreak", "", "*", "\\"]
    probe = ("import json, os, sys; print(json.dumps([sys.argv[1:], os.getcwd(), "
             "{k: os.environ[k] for k in ('HOME', 'PYTHONDONTWRITEBYTECODE', "
             "'TRISCAN_GUEST_OUT', 'X')}]))")
    script = guest_script([sys.executable, "-c", probe, *words], {"X": "it's $X"}, repo=tmp_path)
    proc = subprocess.run(["/bin/sh", "-c", script], capture_output=True, text=True,
                          env={"PATH": os.environ.get("PATH", "/usr/bin:/bin")})
    assert proc.returncode == 0, proc.stderr
    argv, cwd, env = json.loads(proc.stdout)
    assert argv == words
    assert Path(cwd) == tmp_path
    assert env == {"HOME": "/tmp", "PYTHONDONTWRITEBYTECODE": "1",
                   "TRISCAN_GUEST_OUT": GUEST_OUT, "X": "it's $X"}


def test_a_bad_variable_name_is_refused() -> None:
    with pytest.raises(ValueError, match="not a valid environment variable name"):
        guest_script(["true"], {"A B": "1"})
    with pytest.raises(ValueError, match="no command"):
        guest_script([])


def test_a_build_without_busybox_says_which_package(tmp_path: Path) -> None:
    for tool in ("cpio", "flock", "sha256sum"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed: build.sh stops at that first")
    proc = subprocess.run(["bash", str(BUILD_SH)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "TRISCAN_VIVID_CACHE": str(tmp_path / "cache"),
                               "TRISCAN_VIVID_BUSYBOX": str(tmp_path / "no-busybox")})
    assert proc.returncode == 1
    assert proc.stderr.splitlines() == [
        f"build.sh: {tmp_path / 'no-busybox'} is missing "
        "(apt-get install busybox-static; ./install.sh does)"]
    assert proc.stdout == ""


def _junit(path: Path, *cases: str) -> Path:
    path.write_text('<testsuites><testsuite name="pytest">' + "".join(cases)
                    + "</testsuite></testsuites>")
    return path


def test_junit_outcomes_are_told_apart(tmp_path: Path) -> None:
    report = _junit(tmp_path / "junit.xml",
                    '<testcase classname="t" name="test_a[v4l2]"/>',
                    '<testcase classname="t" name="test_b[v4l2]"><skipped/></testcase>',
                    '<testcase classname="t" name="test_c[sim]"><failure/></testcase>',
                    '<testcase classname="t" name="test_d"><error/></testcase>')
    assert read_junit(report) == JunitSummary(
        passed=["t::test_a[v4l2]"], failed=["t::test_c[sim]"], errors=["t::test_d"],
        skipped=["t::test_b[v4l2]"])


@pytest.mark.parametrize(("rc", "cases", "complaint"), [
    (1, ['<testcase classname="t" name="test_a[sim]"><failure/></testcase>'], "failed: "),
    (1, ['<testcase classname="t" name="test_a[v4l2]"/>'], "exited 1"),
    (0, ['<testcase classname="t" name="test_a[v4l2]"><skipped/></testcase>'], "skipped"),
    (0, ['<testcase classname="t" name="test_a[sim]"/>'], "no test with 'v4l2'"),
    (0, ['<testcase classname="t" name="test_a[v4l2]"/>'], None),
], ids=["failure", "exit-status", "v4l2-skipped", "no-v4l2", "good"])
def test_a_contract_run_passes_only_with_v4l2_tests_run(
        tmp_path: Path, rc: int, cases: list[str], complaint: str | None) -> None:
    report = _junit(tmp_path / "junit.xml", *cases)
    result = GuestResult(rc=rc, output="", seconds=0.0, out_dir=tmp_path)
    if complaint is None:
        check_contract_run(result, report)
        return
    with pytest.raises(AssertionError, match=complaint):
        check_contract_run(result, report)
    with pytest.raises(AssertionError, match=r"wrote no junit\.xml"):
        check_contract_run(result, tmp_path / "missing" / "junit.xml")

# --------------------------------------------------------------------------- the guest


@pytest.mark.slow
def test_camera_contract_passes_on_vivid_in_a_guest(tmp_path: Path) -> None:
    reason = missing()
    if reason is not None:
        if os.environ.get("CI") and not os.environ.get("TRISCAN_IN_GUEST"):
            pytest.fail(f"CI must run the vivid guest, but {reason}", pytrace=False)
        pytest.skip(f"the vivid guest cannot run here: {reason}")
    result = run_in_guest(
        # The simulated backends of the contract run on the host already; rendering them
        # under emulation would only cost minutes.
        # One process (-n 0): the project's addopts ask xdist for workers, which the
        # emulated guest brought up so slowly that CI's run hit the deadline.  Hypothesis's
        # plugin is not needed there and costs the emulated guest 12 s.
        [".venv/bin/python", "-m", "pytest", *GUEST_TESTS, "-k", "not sim", "-n", "0",
         "-p", "no:cacheprovider", "-p", "no:hypothesispytest", "-q",
         f"--junitxml={GUEST_OUT}/junit.xml"],
        # No JIT in the emulated guest: compiling there costs minutes and the guest tests
        # the V4L2 path, not the kernels (their fallback gives the same results).
        env={"TRISCAN_V4L2_DEVICE": "/dev/video0", "TRISCAN_JIT": "0"},
        out_dir=tmp_path / "guest",
        timeout_s=GUEST_TIMEOUT_S)
    check_contract_run(result, result.out_dir / "junit.xml")
