"""``triscan ui`` as a user runs it: the URL it prints, Ctrl-C in the middle of a scan (the
job stops at a step, the session stays resumable, the process exits 130), and the errors
of a bad command line (one line, no traceback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.sync.client import connect

import scanner

TOKEN = "process-token-0123456789"


def triscan(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "XDG_CONFIG_HOME": str(kw.pop("config"))}
    return subprocess.Popen([sys.executable, "-m", "scanner", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def read_url(proc: subprocess.Popen, deadline_s: float = 60) -> str:
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if sel.select(timeout=0.5):
            line = proc.stdout.readline()
            if line.startswith("http://"):
                return line.strip()
            if not line and proc.poll() is not None:
                break
    proc.kill()
    raise AssertionError(f"triscan ui printed no URL: {proc.stderr.read()}")


def test_ctrl_c_mid_scan_keeps_the_session(tmp_path: Path) -> None:
    sessions = tmp_path / "sessions"
    proc = triscan("ui", "--sim", "--projector", "--resolution", "320x240", "--port", "0",
                   "--sessions", str(sessions), "--token", TOKEN, config=tmp_path)
    try:
        url = read_url(proc)
        parts = urlsplit(url)
        assert parts.hostname == "127.0.0.1" and parts.query == f"token={TOKEN}"
        base = f"http://{parts.netloc}"
        state = httpx.get(f"{base}/api/state", headers={"authorization": f"Bearer {TOKEN}"},
                          timeout=30).json()
        assert state["rig"]["has_projector"] and state["calibration"]["has_projector"]
        with connect(f"ws://{parts.netloc}/ws/events?token={TOKEN}",
                     origin=base, open_timeout=10) as ws:
            cid = json.loads(ws.recv(timeout=10))["client"]
            r = httpx.post(f"{base}/api/scan", json={"steps": 60, "session": "cut"},
                           headers={"authorization": f"Bearer {TOKEN}",
                                    "x-triscan-client": cid}, timeout=30)
            assert r.status_code == 200, r.text
            steps = 0
            while steps < 3:
                message = ws.recv(timeout=30)
                if isinstance(message, str) and json.loads(message)["type"] == "step":
                    steps += 1
            proc.send_signal(signal.SIGINT)  # Ctrl-C
            _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err  # as for any command stopped by Ctrl-C
    assert "Traceback" not in err
    assert "lasers off" in err
    kept = len(scanner.read_session(sessions / "cut").records)
    assert 3 <= kept < 60
    job = scanner.resume_session(sessions / "cut")  # resumable: opens its own simulator
    result = job.run()
    assert result.complete and job.steps_before == kept


@pytest.mark.parametrize(("args", "words"), [
    (["--port", "70000"], "--port 70000"),
    (["--sessions", "/etc/passwd"], "--sessions /etc/passwd"),
    (["--token", "short"], "--token"),
    (["--calibration", "/nonexistent.json"], "/nonexistent.json"),
    (["--sim-faults", "drop=x"], "--sim-faults"),
    (["--serial", "/dev/ttyUSB9"], "--serial"),
])
def test_bad_options_are_one_line_errors(tmp_path: Path, args: list[str], words: str) -> None:
    proc = triscan("ui", "--sim", "--resolution", "320x240", "--port", "0", *args,
                   config=tmp_path)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert words in err and "Traceback" not in err
    assert not out


def test_projector_belongs_to_the_simulator(tmp_path: Path) -> None:
    proc = triscan("ui", "--projector", "--port", "0", config=tmp_path)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "--projector" in err and "Traceback" not in err


def test_port_in_use_is_named(tmp_path: Path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        proc = triscan("ui", "--sim", "--resolution", "320x240", "--port", str(port),
                       config=tmp_path)
        _out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and f"--port {port}" in err and "Traceback" not in err
