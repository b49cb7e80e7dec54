"""``triscan ui`` in a real browser: the live view's frame rate and latency, a scan's time with
the page watching, and the page's memory after a long scan.

The server is the one ``triscan ui --sim`` runs (``scanner.web.app.guarded`` on a
:class:`~scanner.web.bench.Bench`), served by uvicorn in a thread of this process on a
socket bound to 127.0.0.1:0; the browser is Debian's Chromium, headless, driven by
Playwright (the page's own code measures what it receives).  Simulator: noise on, the
'virtual' (Python) firmware, the projector present (``triscan ui --sim --projector``;
``--no-projector``: as plain ``triscan ui --sim``).

1. **Camera view.**  A page on the "Camera & devices" tab for ``--seconds`` (10) at
   ``--resolution`` (640x480) with the stripe overlay on, first with both lasers switched
   on from the page (``#laser-left``, ``#laser-right``: the live loop then captures a
   laser-off frame and one per laser, like a scan step), then with both off.  From
   ``window.triscanStats`` (measured in the page from the ``/ws/camera`` frames): frames
   drawn per second, and the latency of each frame (``Date.now()`` in the page when it is
   drawn minus the server's ``t_ms`` at capture; one machine, one clock), median and p95.
   Beside them, the server's own publish rate (frames it published per second, and the
   ``fps`` its frame headers carry).  Bar: at least 10 frames/s drawn, lasers on and off.
2. **A scan with the UI watching.**  Baseline: ``scanner.ScanJob(rig,
   rig.exact_calibration(), scanner.ScanSettings(steps=S), session=DIR).run()`` in this
   process on a fresh simulator rig.  UI: the same scan started from the page (the Scan tab:
   steps, session name, Start) on a fresh server (its own fresh rig: once a scan has
   blanked the projector, its black level lights the scene and the simulator renders that
   light into every later frame, which makes them dearer), the page showing the 3D view
   and the point count,
   and a second page watching the camera tab (``--no-watcher``: without).  The runs
   alternate, baseline first (``--runs`` of each, after a short warm-up scan); no page
   is open during a baseline run.  Both are timed by the job's own clock (the
   ``elapsed_s`` of its last progress event; for the UI the finished job's, read with
   ``GET /api/state``); the wall time from the click to ``#scan-result`` is shown too (it
   also covers writing the cloud, preview and report, which the baseline does not).  Bar:
   median UI / median baseline at most 1.10.  Beside it, less at the mercy of other
   load on the machine: the CPU seconds of this process up to the job's end in each run
   (for the UI by thread: the scan, the lasers' agreement worker, the server, the live
   view) and Chromium's.  Also: the scan's points against the page's
   ``#point-count`` (the points sent to the page: decimated to about 200 000 a scan).
3. **Memory of a long session.**  A page on the Scan tab through a ``--long-steps`` (400)
   scan on a fresh server: its JS heap (``performance.memory.usedJSHeapSize``, precise with
   ``--enable-precise-memory-info``, after ``window.gc()`` from ``--js-flags=--expose-gc``)
   before and after (and V8's count of typed arrays' backing stores, CDP
   ``Runtime.getHeapUsage``), the RSS of its renderer process (``/proc/PID/status``: the renderer
   that appeared when the page was opened), and the points it holds.
   ``performance.measureUserAgentSpecificMemory()`` needs a cross-origin isolated page,
   which the UI is not: it is reported as unavailable then.

Run: ``python bench/bench_ui.py [--seconds 10] [--resolution 640x480]
[--scan-resolution 1280x960] [--steps 60] [--runs 3] [--long-steps 400]
[--parts camera,scan,memory]``.  About 6 minutes on 2 idle cores (the scan comparison
about 3, the long scan about 2.5); exits 1 if a bar is missed.  Run it on an otherwise idle
machine: the alternation evens out slow drifts of load, not bursts (the fastest runs and
the CPU seconds are printed too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import shutil
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import uvicorn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import scanner
from scanner.pipeline.job import Failed, Finished, Progress
from scanner.web.app import guarded
from scanner.web.bench import Bench
from scanner.web.plugins import load_wizard

CHROMIUM = Path(os.environ.get("TRISCAN_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--disable-quic", "--enable-precise-memory-info",
                 "--js-flags=--expose-gc"]
VIEWPORT = {"width": 1400, "height": 900}
TOKEN = "bench-ui-token-0123456789abcdef"
FPS_BAR = 10.0
RATIO_BAR = 1.10
#: Seconds the server may take to start answering.
START_S = 60.0
#: Seconds a page may take to connect and draw its first camera frame.
READY_S = 45.0

STATS_JS = """() => { const s = window.triscanStats;
  return s ? {frames: s.frames, fps: s.fps, lat: s.latency_ms.slice(), seq: s.lastSeq} : null; }"""
#: Keep the last /ws/camera frame header the page saw (api.js is the page's own module
#: instance: the same URL, the same module).
HEADER_HOOK_JS = """async () => { const api = await import('/static/api.js');
  if (!window.__benchHook) { window.__benchHook = true;
    api.on('frame', (h) => { window.__benchHeader = h; }); }
  return true; }"""
HEAP_JS = """() => { if (typeof window.gc === 'function') window.gc();
  const m = performance.memory;
  return m ? {used: m.usedJSHeapSize, total: m.totalJSHeapSize, gc: typeof window.gc === 'function'}
           : null; }"""
UA_MEMORY_JS = """async () => {
  if (!self.crossOriginIsolated) return {error: 'the page is not cross-origin isolated'};
  if (typeof performance.measureUserAgentSpecificMemory !== 'function')
    return {error: 'performance.measureUserAgentSpecificMemory is missing'};
  try { const r = await performance.measureUserAgentSpecificMemory(); return {bytes: r.bytes}; }
  catch (e) { return {error: String(e)}; } }"""


# ------------------------------------------------------------------------------ helpers


def resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r}: give WxH, e.g. 640x480")
    return int(m.group(1)), int(m.group(2))


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95)) if xs else float("nan")


def sim_options(args: argparse.Namespace, size: tuple[int, int]) -> scanner.SimulatorOptions:
    """The simulator as ``triscan ui --sim`` opens it (noise on, virtual firmware)."""
    return scanner.SimulatorOptions(object=args.object, seed=args.seed, width=size[0],
                                    height=size[1], noise=True, firmware="virtual",
                                    projector=args.projector)


def wait_until(check: Callable[[], Any], timeout_s: float, what: str,
               poll_s: float = 0.05, sleep: Callable[[float], None] = time.sleep) -> Any:
    """Call ``check`` until it returns something truthy; that value.  Raises after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout_s:g} s (last value {value!r})")
        sleep(poll_s)


def wait_js(page: Any, expression: str, timeout_s: float, what: str,
            poll_s: float = 0.05) -> Any:
    """Poll ``page.evaluate(expression)`` until truthy (``wait_for_function`` compiles its
    predicate with eval, which the page's CSP forbids)."""
    return wait_until(lambda: page.evaluate(expression), timeout_s, what, poll_s,
                      sleep=lambda s: page.wait_for_timeout(s * 1000))


def descendants() -> dict[int, tuple[str, int]]:
    """This process's descendants: pid -> (command line, VmRSS bytes)."""
    parent: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            with contextlib.suppress(OSError, ValueError, IndexError):
                stat = Path(entry.path, "stat").read_text()
                parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    mine = {os.getpid()}
    grew = True
    while grew:
        more = {pid for pid, pp in parent.items() if pp in mine and pid not in mine}
        mine |= more
        grew = bool(more)
    mine.discard(os.getpid())
    out = {}
    for pid in mine:
        with contextlib.suppress(OSError):
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(
                errors="replace")
            rss = 0
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) * 1024
            out[pid] = (cmd, rss)
    return out


def chromium_processes(kind: str) -> dict[int, int]:
    """Chromium processes of this run of one ``--type`` (``renderer``, ``gpu-process``):
    pid -> RSS bytes."""
    return {pid: rss for pid, (cmd, rss) in descendants().items()
            if "chromium" in cmd and f"--type={kind}" in cmd}


def chromium_cpu() -> dict[int, float]:
    """CPU seconds (user + system) of each Chromium process of this run, by pid."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for pid, (cmd, _) in descendants().items():
        if "chromium" in cmd:
            with contextlib.suppress(OSError, ValueError, IndexError):
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[pid] = (int(fields[11]) + int(fields[12])) / tick
    return out


def thread_cpu() -> dict[str, float]:
    """CPU seconds of this process's live threads, summed by role."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for t in threading.enumerate():
        with contextlib.suppress(OSError, ValueError, IndexError, TypeError):
            fields = Path(f"/proc/self/task/{t.native_id}/stat").read_text() \
                .rsplit(")", 1)[1].split()
            name = t.name
            role = ("scan job" if name.startswith("triscan ui ") else
                    "live view" if name.startswith("triscan live") else
                    "agreement" if name.startswith("triscan agreement") else
                    "benchmark (Playwright)" if t is threading.main_thread() else
                    "server (event loop, workers)")
            out[role] = out.get(role, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


class CpuMeter:
    """CPU seconds spent between :meth:`start` and :meth:`stop` by this process (every
    thread: the scan, the server, the live view) and by Chromium (the processes alive at
    :meth:`stop`)."""

    def start(self) -> CpuMeter:
        t = os.times()
        self.own = t.user + t.system
        self._chromium = chromium_cpu()
        return self

    def stop(self) -> dict[str, float]:
        t = os.times()
        now = chromium_cpu()
        return {"cpu": t.user + t.system - self.own,
                "chromium_cpu": sum(v - self._chromium.get(pid, 0.0)
                                    for pid, v in now.items())}


def chunk_points(chunks: list[bytes]) -> int:
    """Points in the binary point messages (``PTS1``, step, n, ...)."""
    return sum(int(np.frombuffer(c, "<u4", 2, 4)[1]) for c in chunks)


def mb(n: float) -> str:
    return f"{n / 2**20:.1f} MB"


# ------------------------------------------------------------------------------- server


class UiServer:
    """``triscan ui --sim`` in this process: the Bench, uvicorn in a thread on 127.0.0.1:0."""

    def __init__(self, args: argparse.Namespace, size: tuple[int, int], root: Path) -> None:
        self.root = root
        sessions = root / "sessions"
        sessions.mkdir(parents=True, exist_ok=True)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        sock.listen(64)
        self.sock = sock
        self.port = sock.getsockname()[1]
        self.rig = scanner.open_rig(sim_options(args, size))
        # Open the board now: the simulator opens it lazily on first use, and the first
        # page's state (event loop) and the live view's thread can both get there first
        # and open it twice (two Controllers on one port; see the report of this bench).
        _ = self.rig.controller
        cal = self.rig.exact_calibration()
        cal_path = sessions / "simulator.calibration.json"
        cal.save(cal_path)
        self.bench = Bench(self.rig, cal, calibration_path=cal_path, sessions_dir=sessions,
                           profile_path=root / "devices.json", wizard=load_wizard())
        config = uvicorn.Config(guarded(self.bench, TOKEN), log_level="warning",
                                access_log=False, ws="auto", timeout_graceful_shutdown=5,
                                ws_max_size=64 * 1024)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]},
                                       name="bench uvicorn", daemon=True)
        self.thread.start()
        self.base = f"http://127.0.0.1:{self.port}"
        self.url = f"{self.base}/?token={TOKEN}"
        self.http = httpx.Client(base_url=self.base, timeout=30.0,
                                 headers={"Authorization": f"Bearer {TOKEN}"})
        wait_until(lambda: self.server.started or not self.thread.is_alive(), START_S,
                   "the UI server started")
        if not self.server.started:
            raise RuntimeError("the UI server did not start")

    def state(self) -> dict[str, Any]:
        resp = self.http.get("/api/state")
        resp.raise_for_status()
        return resp.json()

    def close(self) -> None:
        self.http.close()
        self.server.should_exit = True
        self.thread.join(timeout=30)
        self.bench.close()  # idempotent: the app's shutdown closed it
        self.sock.close()


@contextlib.contextmanager
def ui_server(args: argparse.Namespace, size: tuple[int, int], root: Path
              ) -> Iterator[UiServer]:
    server = UiServer(args, size, root)
    try:
        yield server
    finally:
        server.close()


# -------------------------------------------------------------------------------- pages


class Pages:
    """Browser contexts of one part; every console error and page error is kept."""

    def __init__(self, browser: Any) -> None:
        self.browser = browser
        self.contexts: list[Any] = []
        self.problems: list[str] = []

    def open(self, server: UiServer, tab: str) -> Any:
        """A fresh context's page on ``tab``, connected and drawing camera frames."""
        ctx = self.browser.new_context(viewport=VIEWPORT)
        ctx.set_default_timeout(30_000)
        self.contexts.append(ctx)
        page = ctx.new_page()
        page.on("console", lambda m: m.type == "error" and self.problems.append(
            f"console error: {m.text}"))
        page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        page.goto(f"{server.url}#{tab}")
        wait_js(page, "() => { const s = document.getElementById('control-status'); "
                      "return s && !/Connecting/.test(s.textContent) && window.triscanStats "
                      "&& window.triscanStats.frames > 0; }",
                READY_S, f"the page ({tab} tab) connected and drew a camera frame")
        return page

    def close(self) -> None:
        for ctx in self.contexts:
            with contextlib.suppress(Exception):
                ctx.close()
        self.contexts.clear()


# ---------------------------------------------------------------------- 1. camera view


def camera_window(page: Any, server: UiServer, seconds: float) -> dict[str, float]:
    """Frames the page draws in ``seconds``; their latencies; the server's publish rate."""
    live = server.bench.live
    first = page.evaluate(STATS_JS)
    seq0, t0 = live.seq, time.perf_counter()
    frames_before = first["frames"]
    latencies: list[float] = []
    header_fps: list[float] = []
    seen = frames_before
    end = t0 + seconds
    while True:
        page.wait_for_timeout(min(1.0, max(0.0, end - time.perf_counter())) * 1000)
        s = page.evaluate(STATS_JS)
        new = s["frames"] - seen
        if new > 0:
            latencies.extend(s["lat"][-new:])
        seen = s["frames"]
        header = page.evaluate("() => window.__benchHeader || null")
        if header and isinstance(header.get("fps"), int | float):
            header_fps.append(float(header["fps"]))
        if time.perf_counter() >= end:
            break
    wall = time.perf_counter() - t0
    return {"fps": (seen - frames_before) / wall, "frames": seen - frames_before,
            "lat_median": median(latencies), "lat_p95": p95(latencies),
            "lat_n": len(latencies), "server_fps": (live.seq - seq0) / wall,
            "header_fps": median(header_fps), "page_fps_last": float(s["fps"])}


def bench_camera(args: argparse.Namespace, browser: Any, root: Path) -> dict[str, Any]:
    w, h = args.resolution
    print(f"\n== 1. camera view: {w}x{h}, stripe overlay on, {args.seconds:g} s each ==",
          flush=True)
    pages = Pages(browser)
    out: dict[str, Any] = {}
    with ui_server(args, args.resolution, root / "camera") as server:
        try:
            page = pages.open(server, "live")
            page.evaluate(HEADER_HOOK_JS)
            if not page.is_checked("#overlay-stripes"):
                page.click("#overlay-stripes")
            wait_until(lambda: server.bench.live.settings.overlay.get("stripes"), 10,
                       "the stripe overlay on")
            page.wait_for_selector("#laser-left", state="attached", timeout=20_000)
            page.wait_for_selector("#laser-right", state="attached", timeout=20_000)
            for label, want in (("lasers on", True), ("lasers off", False)):
                for name in ("left", "right"):
                    if page.is_checked(f"#laser-{name}") != want:
                        page.click(f"#laser-{name}")
                wanted = {"left", "right"} if want else set()
                wait_until(lambda w=wanted: set(server.bench.live.settings.lasers_on) == w,
                           10, f"the server's live view with {label}")
                # Frames of the new setting only: let the pipeline settle for a second.
                target = page.evaluate(STATS_JS)["frames"] + 3
                wait_js(page, f"() => window.triscanStats.frames >= {target}", 20,
                        f"camera frames with {label}")
                page.wait_for_timeout(1000)
                r = camera_window(page, server, args.seconds)
                out[label] = r
                print(f"{label}: {r['fps']:.1f} frames/s drawn in the page ({r['frames']} "
                      f"frames); latency median {r['lat_median']:.0f} ms, p95 "
                      f"{r['lat_p95']:.0f} ms ({r['lat_n']} frames); server published "
                      f"{r['server_fps']:.1f} frames/s (header fps median "
                      f"{r['header_fps']:.1f}); page/server {r['fps'] / r['server_fps']:.2f}",
                      flush=True)
        finally:
            pages.close()
    out["problems"] = pages.problems
    return out


# ----------------------------------------------------------------------------- 2. scans


def baseline_scan(args: argparse.Namespace, steps: int, folder: Path) -> dict[str, float]:
    """``ScanJob.run()`` on a fresh simulator rig: the job's elapsed and the wall time."""
    rig = scanner.open_rig(sim_options(args, args.scan_resolution))
    try:
        job = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=steps),
                              session=folder)
        last: list[float] = [float("nan")]
        job.subscribe(lambda ev: isinstance(ev, Progress) and last.__setitem__(0,
                                                                            ev.elapsed_s))
        meter = CpuMeter().start()
        t0 = time.perf_counter()
        result = job.run()
        wall = time.perf_counter() - t0
        cpu = meter.stop()
    finally:
        rig.close()
    if not result.complete:
        raise RuntimeError(f"the baseline scan stopped: {result.stopped_by}")
    return {"elapsed": last[0], "wall": wall, "points": len(result.cloud.points), **cpu}


def ui_scan(server: UiServer, pages: Pages, steps: int, session: str, watcher: bool,
            timeout_s: float) -> tuple[dict[str, Any], Any]:
    """The scan started from the page's Scan tab; the page watching (and another page on the
    camera tab).  Returns the figures and the scan page (still open)."""
    page = pages.open(server, "scan")
    wait_js(page, "() => /You control/.test(document.getElementById('control-status')"
                  ".textContent) && document.querySelectorAll('input[name=scan-laser]')"
                  ".length >= 2 && !!document.querySelector('#scan-viewer canvas')",
            READY_S, "the scan tab ready (in control, lasers listed, the 3D view)")
    if watcher:
        pages.open(server, "live")
    page.click("a[data-page=scan]")
    page.fill("#scan-steps", str(steps))
    page.fill("#scan-session", session)
    bench = server.bench
    threads0 = thread_cpu()
    meter = CpuMeter().start()
    t0 = time.perf_counter()
    page.click("#scan-start")
    # The CPU spent up to the job's end (as the baseline's run()), not the writing of the
    # cloud, preview and report after it: read in the scan's thread as the job finishes.
    at_end: dict[str, Any] = {}

    def on_event(event: Any) -> None:
        if isinstance(event, Finished | Failed) and not at_end:
            at_end["times"], at_end["threads"] = os.times(), thread_cpu()

    job = wait_until(lambda: bench.job is not None and bench.job.session == session
                     and bench.job.job, 30, f"the UI scan {session} started", poll_s=0.02)
    job.subscribe(on_event)
    # Wait in Python (cheap: no traffic to the page) for the job, then for the page.
    wait_until(lambda: bench.job.finished, timeout_s, f"the UI scan {session} finished",
               poll_s=0.1)
    cpu = meter.stop()
    if at_end:  # else it ended before we subscribed: the whole window counts
        t = at_end["times"]
        cpu["cpu"] = t.user + t.system - meter.own
    threads1 = at_end.get("threads") or thread_cpu()
    by_role = {role: v - threads0.get(role, 0.0) for role, v in threads1.items()}
    by_role["scan job"] = cpu["cpu"] - sum(v for r, v in by_role.items() if r != "scan job")
    text = wait_js(page, "() => { const e = document.getElementById('scan-result'); "
                         "return e && /Complete|Stopped|Failed/.test(e.textContent) "
                         "&& e.textContent; }", 60, "#scan-result shown", poll_s=0.1)
    wall = time.perf_counter() - t0
    ui = bench.job
    expected = chunk_points(ui.chunks)
    # The page has every chunk the server sent (they come before `finished`).
    shown = wait_js(page, f"() => {{ const n = Number(document.getElementById('point-count')"
                          f".textContent); return n >= {expected} && n; }}", 30,
                    f"#point-count reaching {expected}")
    job = server.state()["job"]  # as the page would see it
    if not (job and job["session"] == session and job["state"] == "done"):
        raise RuntimeError(f"GET /api/state: not the finished scan {session}: {job}")
    if not (job["result"] and job["result"]["complete"]):
        raise RuntimeError(f"the UI scan did not complete: {text!r}, {job.get('error')}")
    return {"elapsed": float(job["elapsed_s"]), "wall": wall, "points": job["result"]["points"],
            "page_points": int(shown), "sent_points": expected, "result": text,
            "threads": by_role, **cpu}, page


def bench_scans(args: argparse.Namespace, browser: Any, root: Path) -> dict[str, Any]:
    w, h = args.scan_resolution
    print(f"\n== 2. scan time, UI watching vs not: {w}x{h}, {args.steps} steps, "
          f"{args.runs} runs each, alternating ==", flush=True)
    base_dir = root / "baseline"
    base_dir.mkdir(parents=True, exist_ok=True)
    warm = baseline_scan(args, 4, base_dir / "warmup")
    print(f"warm-up: 4-step baseline scan {warm['wall']:.1f} s", flush=True)
    pages = Pages(browser)
    base: list[dict[str, Any]] = []
    uis: list[dict[str, Any]] = []
    timeout = max(120.0, 10.0 * args.steps)
    for k in range(1, args.runs + 1):
        b = baseline_scan(args, args.steps, base_dir / f"run-{k}")
        base.append(b)
        print(f"run {k}: baseline  job {b['elapsed']:6.2f} s "
              f"({1000 * b['elapsed'] / args.steps:.0f} ms/step; run() wall "
              f"{b['wall']:.2f} s), {b['points']} points; CPU {b['cpu']:.1f} s", flush=True)
        # A fresh server (and rig) for each UI run, as the baseline's fresh rig: after a
        # scan's closing blank() the simulator renders the projector's black level into
        # every frame (about 1.7x the CPU a frame), so a rig that has scanned once is not
        # comparable with a fresh one.
        with ui_server(args, args.scan_resolution, root / f"ui-{k}") as server:
            try:
                u, _ = ui_scan(server, pages, args.steps, f"bench-ui-{k}", args.watcher,
                               timeout)
            finally:
                pages.close()  # no page open during the next baseline
        uis.append(u)
        print(f"run {k}: UI        job {u['elapsed']:6.2f} s "
              f"({1000 * u['elapsed'] / args.steps:.0f} ms/step; click to result "
              f"{u['wall']:.2f} s), {u['points']} points; page #point-count "
              f"{u['page_points']} (sent {u['sent_points']}); CPU {u['cpu']:.1f} s "
              f"(this process: scan, server, live view) + {u['chromium_cpu']:.1f} s "
              f"(Chromium)", flush=True)
        print("        this process by thread: " + ", ".join(
            f"{r} {v:.1f} s" for r, v in sorted(u["threads"].items(), key=lambda x: -x[1])),
              flush=True)
    b_med = median([r["elapsed"] for r in base])
    u_med = median([r["elapsed"] for r in uis])
    out = {"baseline": b_med, "ui": u_med, "ratio": u_med / b_med,
           "baseline_wall": median([r["wall"] for r in base]),
           "ui_wall": median([r["wall"] for r in uis]),
           "points": uis[-1]["points"], "baseline_points": base[-1]["points"],
           "page_points": uis[-1]["page_points"], "problems": pages.problems,
           "baseline_cpu": median([r["cpu"] for r in base]),
           "ui_cpu": median([r["cpu"] for r in uis]),
           "chromium_cpu": median([r["chromium_cpu"] for r in uis])}
    print(f"median job time: baseline {b_med:.2f} s, UI {u_med:.2f} s: ratio UI/baseline "
          f"{out['ratio']:.3f} (bar <= {RATIO_BAR:.2f}); click to result {out['ui_wall']:.2f} s "
          f"(baseline run() wall {out['baseline_wall']:.2f} s)", flush=True)
    b_min = min(r["elapsed"] for r in base)
    u_min = min(r["elapsed"] for r in uis)
    print(f"fastest runs (less exposed to other load): baseline {b_min:.2f} s, UI {u_min:.2f} s: "
          f"ratio {u_min / b_min:.3f}", flush=True)
    out["ratio_fastest"] = u_min / b_min
    print(f"median CPU: baseline {out['baseline_cpu']:.1f} s; UI {out['ui_cpu']:.1f} s in this "
          f"process (ratio {out['ui_cpu'] / out['baseline_cpu']:.3f}) + "
          f"{out['chromium_cpu']:.1f} s in Chromium", flush=True)
    return out


# ---------------------------------------------------------------------------- 3. memory


def bench_memory(args: argparse.Namespace, browser: Any, root: Path) -> dict[str, Any]:
    with ui_server(args, args.scan_resolution, root / "long") as server:
        return _memory(args, browser, server)


def _memory(args: argparse.Namespace, browser: Any, server: UiServer) -> dict[str, Any]:
    w, h = args.scan_resolution
    print(f"\n== 3. page memory over a long scan: {w}x{h}, {args.long_steps} steps ==",
          flush=True)
    pages = Pages(browser)
    try:
        before_pids = set(chromium_processes("renderer"))
        page = pages.open(server, "scan")
        wait_js(page, "() => !!document.querySelector('#scan-viewer canvas') && "
                      "document.querySelectorAll('input[name=scan-laser]').length >= 2",
                READY_S, "the scan tab ready")
        mine = set(chromium_processes("renderer")) - before_pids
        cdp = page.context.new_cdp_session(page)
        flat = page.evaluate("() => !!document.querySelector('#scan-viewer .viewer-note')")

        def heap() -> dict[str, Any]:
            got = page.evaluate(HEAP_JS)
            if got and not got["gc"]:
                cdp.send("HeapProfiler.collectGarbage")
                got = page.evaluate(HEAP_JS)
            with contextlib.suppress(Exception):  # typed arrays' memory, by V8's count
                got["backing"] = cdp.send("Runtime.getHeapUsage").get("backingStorageSize")
            return got

        def rss() -> int:
            procs = chromium_processes("renderer")
            return sum(v for pid, v in procs.items() if pid in mine) if mine & set(procs) \
                else max(procs.values(), default=0)

        page.wait_for_timeout(1000)
        heap0, rss0 = heap(), rss()
        gpu0 = sum(chromium_processes("gpu-process").values())
        ua = page.evaluate(UA_MEMORY_JS)
        page.fill("#scan-steps", str(args.long_steps))
        page.fill("#scan-session", "bench-ui-long")
        bench = server.bench
        limit = max(300.0, 10.0 * args.long_steps)
        halves = []
        meter = CpuMeter().start()
        t0 = time.perf_counter()
        page.click("#scan-start")
        # Chromium's CPU in each half of the scan: does drawing get dearer as points pile up?
        wait_until(lambda: bench.job is not None and bench.job.session == "bench-ui-long"
                   and (bench.job.finished or bench.job.done >= args.long_steps // 2),
                   limit, "the long scan half done", poll_s=0.2)
        halves.append(meter.stop())
        meter = CpuMeter().start()
        wait_until(lambda: bench.job.finished, limit, "the long scan finished", poll_s=0.2)
        halves.append(meter.stop())
        wall = time.perf_counter() - t0
        ui = bench.job
        if not (ui.result and ui.result.get("complete")):
            raise RuntimeError(f"the long scan did not complete: {ui.error}")
        expected = chunk_points(ui.chunks)
        held = wait_js(page, f"() => {{ const n = Number(document.getElementById("
                             f"'point-count').textContent); return n >= {expected} && n; }}",
                       60, f"#point-count reaching {expected}")
        wait_js(page, "() => /Complete/.test(document.getElementById('scan-result')"
                      ".textContent)", 60, "#scan-result shown")
        page.wait_for_timeout(1000)
        heap1, rss1 = heap(), rss()
        gpu1 = sum(chromium_processes("gpu-process").values())
    finally:
        pages.close()
    out = {"heap0": heap0["used"] if heap0 else float("nan"),
           "heap1": heap1["used"] if heap1 else float("nan"),
           "heap_total1": heap1["total"] if heap1 else float("nan"),
           "backing0": (heap0 or {}).get("backing"), "backing1": (heap1 or {}).get("backing"),
           "rss0": rss0, "rss1": rss1, "gpu0": gpu0, "gpu1": gpu1,
           "points": ui.result["points"], "page_points": int(held), "wall": wall,
           "elapsed": ui.elapsed_s, "renderer_known": bool(mine), "flat_view": flat,
           "ua_memory": ua, "problems": pages.problems, "cpu_halves": halves}
    print(f"scan: {out['points']} points in {out['elapsed']:.1f} s (job), page holds "
          f"{out['page_points']} points ({'2D fallback' if flat else '3D'} view)")
    print(f"JS heap used (after GC): {mb(out['heap0'])} before, {mb(out['heap1'])} after "
          f"(+{mb(out['heap1'] - out['heap0'])}; heap total {mb(out['heap_total1'])})")
    if out["backing0"] is not None and out["backing1"] is not None:
        print(f"  of which typed arrays' backing stores (CDP Runtime.getHeapUsage): "
              f"{mb(out['backing0'])} before, {mb(out['backing1'])} after")
    print(f"CPU in the first / second half of the scan: this process {halves[0]['cpu']:.1f} / "
          f"{halves[1]['cpu']:.1f} s, Chromium {halves[0]['chromium_cpu']:.1f} / "
          f"{halves[1]['chromium_cpu']:.1f} s")
    which = "the page's renderer" if mine else "the largest renderer"
    print(f"renderer RSS ({which}): {mb(rss0)} before, {mb(rss1)} after "
          f"(+{mb(rss1 - rss0)}); GPU process (software GL) {mb(gpu0)} -> {mb(gpu1)}")
    if "bytes" in ua:
        print(f"measureUserAgentSpecificMemory: {mb(ua['bytes'])} (before the scan)")
    else:
        print(f"measureUserAgentSpecificMemory: unavailable ({ua.get('error')})")
    return out


# ------------------------------------------------------------------------------ summary


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return f"{os.cpu_count()} CPUs ({cpu}), {platform.system()} {platform.release()}"


def summary(args: argparse.Namespace, results: dict[str, Any], load0: tuple[float, ...],
            browser_version: str) -> bool:
    ok = True
    rows: list[tuple[str, str, str, str]] = []
    cam = results.get("camera")
    if cam:
        w, h = args.resolution
        for label in ("lasers on", "lasers off"):
            r = cam[label]
            met = r["fps"] >= FPS_BAR
            ok &= met
            rows.append((f"camera view {w}x{h}, {label}: frames/s in the page",
                         f"{r['fps']:.1f} (server {r['server_fps']:.1f}, header "
                         f"{r['header_fps']:.1f})", f">= {FPS_BAR:g}",
                         "met" if met else "NOT met"))
            rows.append((f"camera view {w}x{h}, {label}: latency median / p95",
                         f"{r['lat_median']:.0f} / {r['lat_p95']:.0f} ms", "", ""))
    sc = results.get("scan")
    if sc:
        w, h = args.scan_resolution
        met = sc["ratio"] <= RATIO_BAR
        ok &= met
        rows.append((f"scan {w}x{h} {args.steps} steps: job time baseline / UI (medians "
                     f"of {args.runs})", f"{sc['baseline']:.2f} / {sc['ui']:.2f} s", "", ""))
        rows.append(("scan: ratio UI / baseline", f"{sc['ratio']:.3f}",
                     f"<= {RATIO_BAR:.2f}", "met" if met else "NOT met"))
        rows.append(("scan: ratio of the fastest runs", f"{sc['ratio_fastest']:.3f}", "", ""))
        rows.append(("scan: CPU baseline / UI (this process + Chromium)",
                     f"{sc['baseline_cpu']:.1f} / {sc['ui_cpu']:.1f} + "
                     f"{sc['chromium_cpu']:.1f} s", "", ""))
        rows.append(("scan: points found / sent to the page (#point-count)",
                     f"{sc['points']} / {sc['page_points']}", "", ""))
    mem = results.get("memory")
    if mem:
        w, h = args.scan_resolution
        rows.append((f"page after a {args.long_steps}-step {w}x{h} scan: JS heap used",
                     f"{mb(mem['heap0'])} -> {mb(mem['heap1'])}", "", ""))
        rows.append(("page: Chromium CPU, first / second half of the long scan",
                     f"{mem['cpu_halves'][0]['chromium_cpu']:.1f} / "
                     f"{mem['cpu_halves'][1]['chromium_cpu']:.1f} s", "", ""))
        rows.append(("page: renderer RSS", f"{mb(mem['rss0'])} -> {mb(mem['rss1'])}", "",
                     ""))
        rows.append(("page: points held (#point-count) / scan's points",
                     f"{mem['page_points']} / {mem['points']}", "", ""))
    print("\nsummary:")
    print("| figure | value | bar | |\n|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    load1 = os.getloadavg()
    print(f"\nmachine: {machine()}; load average {load0[0]:.2f} at the start, "
          f"{load1[0]:.2f} at the end (1 min)")
    print(f"browser: {browser_version} headless, software rendering (--disable-gpu)")
    print(f"simulator: object {args.object}, seed {args.seed}, noise on, 'virtual' firmware, "
          f"projector {'present' if args.projector else 'absent'}; server in this process "
          f"(uvicorn in a thread)")
    problems = [p for part in results.values() if isinstance(part, dict)
                for p in part.get("problems", [])]
    if problems:
        print("page problems seen:\n  " + "\n  ".join(dict.fromkeys(problems)))
    print("bars:", "met" if ok else "NOT met")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default="camera,scan,memory",
                        help="which parts to run (default camera,scan,memory)")
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="seconds of camera view measured per setting (default 10)")
    parser.add_argument("--resolution", type=resolution, default=(640, 480), metavar="WxH",
                        help="simulator camera for the camera-view part (default 640x480)")
    parser.add_argument("--scan-resolution", type=resolution, default=(1280, 960),
                        metavar="WxH", help="simulator camera for the scans (default 1280x960)")
    parser.add_argument("--steps", type=int, default=60, help="steps of each timed scan")
    parser.add_argument("--runs", type=int, default=3, help="baseline and UI runs each")
    parser.add_argument("--long-steps", type=int, default=400,
                        help="steps of the long scan of the memory part (default 400)")
    parser.add_argument("--no-watcher", dest="watcher", action="store_false",
                        help="no second page on the camera tab during the UI scans")
    parser.add_argument("--no-projector", dest="projector", action="store_false",
                        help="simulator without the projector (plain `triscan ui --sim`)")
    parser.add_argument("--object", default="vase", help="simulator object (default vase)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--json", type=Path, metavar="FILE",
                        help="also write the figures to FILE as JSON")
    parser.add_argument("--keep", action="store_true",
                        help="keep the sessions folder (printed) instead of deleting it")
    args = parser.parse_args()
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    unknown = parts - {"camera", "scan", "memory"}
    if unknown:
        parser.error(f"--parts: unknown {sorted(unknown)}")
    if not CHROMIUM.exists():
        parser.error(f"no Chromium at {CHROMIUM} (set TRISCAN_CHROMIUM)")
    from playwright.sync_api import sync_playwright

    load0 = os.getloadavg()
    print(f"bench_ui: {machine()}; load average {load0[0]:.2f} (1 min)", flush=True)
    root = Path(tempfile.mkdtemp(prefix="bench-ui-"))
    results: dict[str, Any] = {}
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            version = f"Chromium {browser.version}"
            try:
                if "camera" in parts:
                    results["camera"] = bench_camera(args, browser, root)
                if "scan" in parts:
                    results["scan"] = bench_scans(args, browser, root)
                if "memory" in parts:
                    results["memory"] = bench_memory(args, browser, root)
            finally:
                browser.close()
    finally:
        if args.keep:
            print(f"sessions kept in {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
    ok = summary(args, results, load0, version)
    if args.json:
        args.json.write_text(json.dumps(results, default=str, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
