"""Random kill points: a session scan killed at any moment resumes to the same cloud.

Runs one uninterrupted small simulated session scan (``triscan scan --sim``,
320x240, 12 steps), then ``--kills`` times: the same scan as a subprocess,
killed at a moment drawn uniformly over the uninterrupted scan's wall time
(seeded; start-up and the final writing included), alternately with SIGKILL
and SIGTERM.  Then ``triscan resume`` on the session, and the resumed cloud is
compared with the uninterrupted one point for point and colour for colour.
After SIGTERM the process must have exited with one ``triscan: error:`` line
and left the session resumable.  A kill that comes after the scan finished
counts as "finished first" (the cloud must still equal).

    python bench/bench_faults.py --kills 50 --seed 1
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanner.io.ply import read_ply

SMALL = ["--sim", "--resolution", "320x240", "--no-progress", "--seed", "3"]
STEPS = 12


@dataclass
class Case:
    """What one kill point gave."""

    n: int
    sig: str
    at_s: float
    outcome: str  # "equal", "DIFFERENT", "LOST", "finished first"
    term_ok: bool | None  # after SIGTERM: one error line and exit != -15; None for SIGKILL
    wall_s: float
    note: str = ""


def _env(folder: Path) -> dict[str, str]:
    return {**os.environ, "XDG_CONFIG_HOME": str(folder / ".config")}


def _scan_args() -> list[str]:
    return [sys.executable, "-m", "scanner", "scan", *SMALL, "--steps", str(STEPS),
            "--session", "s", "--out", "cut.ply"]


def same_cloud(a: Path, b: Path) -> str:
    """``""`` when the two PLY clouds are equal point for point and colour for colour,
    else what differs."""
    ca, cb = read_ply(a), read_ply(b)
    if len(ca) != len(cb):
        return f"{len(cb)} points, not {len(ca)}"
    if not np.array_equal(ca.points, cb.points):
        return "points differ"
    if not np.array_equal(ca.colors, cb.colors):
        return "colours differ"
    return ""


def reference(folder: Path) -> tuple[Path, float]:
    """The uninterrupted scan's cloud and its wall time (process start to exit), s."""
    t0 = time.monotonic()
    proc = subprocess.run(_scan_args(), cwd=folder, env=_env(folder), capture_output=True,
                          text=True, timeout=300)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"the reference scan failed:\n{proc.stderr}")
    return folder / "cut.ply", wall


def run_case(n: int, sig: signal.Signals, at_s: float, ref: Path, folder: Path) -> Case:
    """Scan, kill at ``at_s`` seconds after the start, resume, compare."""
    t0 = time.monotonic()
    proc = subprocess.Popen(_scan_args(), cwd=folder, env=_env(folder),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        proc.wait(timeout=at_s)
        finished = True
    except subprocess.TimeoutExpired:
        finished = False
        proc.send_signal(sig)
    try:
        _, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, stderr = proc.communicate(timeout=10)
        stderr += "\n(did not exit within 60 s of the signal)"
    name = sig.name
    term_ok: bool | None = None
    # One line either way: a scan stopped mid-way says what it kept ("triscan: error:
    # ..."), a command interrupted before its work began says "triscan: interrupted".
    errors = [ln for ln in stderr.splitlines()
              if ln.startswith("triscan: error:") or ln == "triscan: interrupted"]
    note = ""
    if sig == signal.SIGTERM and not finished and proc.returncode == 0:
        finished = True  # the signal came as the process was ending, its work done
    if sig == signal.SIGTERM and not finished:
        term_ok = (proc.returncode not in (0, -signal.SIGTERM) and len(errors) == 1
                   and "Traceback" not in stderr)
        if not term_ok:
            last = (stderr.strip().splitlines() or ["(nothing on stderr)"])[-1]
            note = f"exit {proc.returncode}: {last[:120]}"
        if proc.returncode == -signal.SIGTERM and not (folder / "s").exists():
            # Still starting Python (imports) when the signal came: nothing was open yet,
            # so the default action (the process ends) loses nothing; not a mid-scan case.
            term_ok = None
            note = "SIGTERM during Python's start-up, nothing open yet"
    if finished and proc.returncode == 0:
        outcome = "finished first"
        diff = same_cloud(ref, folder / "cut.ply")
    elif not (folder / "s" / "session.json").exists():
        # Killed before the session existed: a plain rerun is what the user does.
        (folder / "s").exists() and shutil.rmtree(folder / "s")
        redo = subprocess.run(_scan_args(), cwd=folder, env=_env(folder), capture_output=True,
                              text=True, timeout=300)
        note = (f"{note}; " if note else "") + "killed before the session was made; " \
            "scanned again"
        diff = same_cloud(ref, folder / "cut.ply") if redo.returncode == 0 else "rescan failed"
        outcome = "equal" if not diff else "DIFFERENT"
    else:
        res = subprocess.run([sys.executable, "-m", "scanner", "resume", "s", "--no-progress"],
                             cwd=folder, env=_env(folder), capture_output=True, text=True,
                             timeout=300)
        if res.returncode != 0:
            diff = "resume failed: " + (res.stderr.strip().splitlines() or ["?"])[-1]
            outcome = "LOST"
        else:
            diff = same_cloud(ref, folder / "cut.ply")
            outcome = "equal" if not diff else "DIFFERENT"
        for line in res.stderr.splitlines():
            if "steps on disk" in line:
                note = line.split(": ", 1)[-1]
        if sig == signal.SIGTERM and term_ok is not None and res.returncode != 0:
            term_ok = False
    if diff and outcome == "finished first":
        outcome = "DIFFERENT"
    if diff:
        note = f"{note}; {diff}" if note else diff
    return Case(n, name, at_s, outcome, term_ok, time.monotonic() - t0, note)


def main(argv: list[str] | None = None) -> int:
    """Run the kill points; exit status 1 if any resumed cloud differs or data was lost."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--kills", type=int, default=50, help="kill points (default: 50)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the kill moments")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="bench_faults_") as tmp:
        root = Path(tmp)
        (root / "ref").mkdir()
        ref, wall = reference(root / "ref")
        print(f"uninterrupted scan: {STEPS} steps, {len(read_ply(ref))} points, "
              f"{wall:.1f} s wall (kill moments drawn uniformly over 0..{wall:.1f} s)")
        cases: list[Case] = []
        for n in range(args.kills):
            sig = signal.SIGKILL if n % 2 == 0 else signal.SIGTERM
            at = rng.uniform(0.0, wall)
            folder = root / f"case{n:03d}"
            folder.mkdir()
            case = run_case(n, sig, at, ref, folder)
            cases.append(case)
            term = "" if case.term_ok is None else (" clean exit" if case.term_ok
                                                    else " NOT a clean exit")
            print(f"case {n:3d} {case.sig:7s} at {case.at_s:5.2f} s: {case.outcome}{term} "
                  f"({case.wall_s:.1f} s) {case.note}", flush=True)
            shutil.rmtree(folder, ignore_errors=True)
    for sig in ("SIGKILL", "SIGTERM"):
        mine = [c for c in cases if c.sig == sig]
        print(f"{sig}: {len(mine)} kills, "
              f"{sum(c.outcome == 'equal' for c in mine)} resumed equal, "
              f"{sum(c.outcome == 'finished first' for c in mine)} finished before the kill")
    terms = [c for c in cases if c.term_ok is not None]
    different = sum(c.outcome == "DIFFERENT" for c in cases)
    lost = sum(c.outcome == "LOST" for c in cases)
    walls = [c.wall_s for c in cases]
    print(f"resumed results equal: {sum(c.outcome in ('equal', 'finished first') for c in cases)}"
          f" of {len(cases)}; differences: {different}; data lost: {lost}")
    print(f"SIGTERM mid-scan: {sum(bool(c.term_ok) for c in terms)} of {len(terms)} clean exits "
          "with one error line")
    if walls:
        print(f"wall time per case: mean {np.mean(walls):.1f} s, max {max(walls):.1f} s, "
              f"total {sum(walls):.0f} s")
    return 1 if different or lost else 0


if __name__ == "__main__":
    sys.exit(main())
