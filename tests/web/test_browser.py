"""``triscan ui`` in a real browser: the page, its live view, scans, calibration, access.

Each test drives the page as a person does (clicks, form fields) in headless Chromium
against ``triscan ui --sim --resolution 640x480`` in a subprocess (``conftest.py``), and
checks what the page shows against what the server and the files on disk say.  Every
page's traffic is recorded: nothing may leave the server's origin, fail, or log a console
error.  With ``TRISCAN_SCREENSHOTS=tests/web/screenshots`` the tests rewrite the README's
screenshots; otherwise they go to a temporary folder, so a test run leaves the checkout alone.
"""

from __future__ import annotations

import contextlib
import fcntl
import ipaddress
import itertools
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pytest

import scanner

if TYPE_CHECKING:
    from conftest import Pages, Traffic, UiServer
    from playwright.sync_api import Page

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
SCREENSHOTS = Path(os.environ.get("TRISCAN_SCREENSHOTS")
                   or Path(tempfile.gettempdir()) / f"triscan-screenshots-{os.getuid()}")

#: Keep the camera view's picture now (``window.triscanTestDark``): the view to compare to.
KEEP_VIEW_JS = """() => {
  const c = document.getElementById('camera-view');
  window.triscanTestDark = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  return window.triscanTestDark.length;
}"""
#: Pixels of the camera view that differ from the kept picture by more than 60 grey levels
#: in a channel: the simulator's laser lines and the stripe overlay drawn over them.
CHANGED_PIXELS_JS = """() => {
  const c = document.getElementById('camera-view');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const k = window.triscanTestDark;
  if (!k || k.length !== d.length) return -1;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (Math.abs(d[i] - k[i]) > 60 || Math.abs(d[i + 1] - k[i + 1]) > 60
        || Math.abs(d[i + 2] - k[i + 2]) > 60) n++;
  }
  return n;
}"""
#: A lit laser changes at least this many pixels of the 640x480 view (several hundred with
#: the stripe overlay); camera noise and JPEG changes none by 60 grey levels.
LASER_PIXELS = 40
SCAN_TIMEOUT_S = 120.0


# --------------------------------------------------------------------------- helpers


def wait_js(page: Page, expression: str, timeout_s: float, what: str) -> Any:
    """Evaluate ``expression`` (a JS function source, ``() => ...``) until it is truthy.

    Playwright's ``wait_for_function`` compiles its predicate with ``eval``, which the
    page's Content-Security-Policy forbids (rightly); ``page.evaluate`` is not subject to
    it, so this polls that, every 50 ms, until the deadline.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s (last value {value!r})")
        page.wait_for_timeout(50)


def frames(page: Page) -> int:
    """Camera frames the page has drawn."""
    return int(page.evaluate("() => window.triscanStats ? window.triscanStats.frames : 0"))


def wait_frames(page: Page, more: int, timeout_s: float = 30.0) -> int:
    """Wait until the page has drawn ``more`` new camera frames; the new count."""
    target = frames(page) + more
    return int(wait_js(page, f"() => window.triscanStats.frames >= {target} && "
                             "window.triscanStats.frames", timeout_s,
                       f"{more} new camera frames"))


def wait_ready(page: Page, timeout_s: float = 30.0) -> None:
    """The page knows its client id and the rig, and has drawn a camera frame."""
    wait_js(page, "() => { const s = document.getElementById('control-status'); "
                  "return s && !/Connecting/.test(s.textContent) && "
                  "document.getElementById('rig-describe').textContent.includes('simulated') "
                  "&& window.triscanStats && window.triscanStats.frames > 0; }",
            timeout_s, "the page connected and showed a camera frame")


def screenshot(page: Page, name: str) -> Path:
    """Write ``SCREENSHOTS/NAME.png`` of the page scrolled to its top (the README shows
    them) and check it is a picture of the page's size."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.evaluate("() => window.scrollTo(0, 0)")
    page.screenshot(path=str(path))
    shot = cv2.imread(str(path))
    size = page.viewport_size
    assert shot is not None and size is not None, path
    assert shot.shape[:2] == (size["height"], size["width"]), path
    return path


def open_page(pages: Pages, server: UiServer, hash_: str = "") -> tuple[Page, Traffic]:
    """A fresh context's page opened with the server's printed URL, ready."""
    page, traffic = pages.open(server, hash_)
    wait_ready(page)
    return page, traffic


def non_loopback_ipv4() -> str | None:
    """An IPv4 address of this machine that is not loopback (from the interfaces), or None."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _, name in socket.if_nameindex():
            try:  # SIOCGIFADDR
                packed = fcntl.ioctl(probe.fileno(), 0x8915,
                                     struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue
            address = socket.inet_ntoa(packed[20:24])
            if not ipaddress.ip_address(address).is_loopback:
                return address
    finally:
        probe.close()
    with contextlib.suppress(OSError):
        address = socket.gethostbyname(socket.gethostname())
        if not ipaddress.ip_address(address).is_loopback:
            return address
    return None


def keep_dark_view(page: Page) -> int:
    """Keep the camera view now, after fresh frames, as the laser-off picture; the number
    of its pixels that change when kept again at once (camera noise: must be few)."""
    wait_frames(page, 3)
    page.evaluate(KEEP_VIEW_JS)
    wait_frames(page, 3)
    return changed_pixels(page)


def changed_pixels(page: Page) -> int:
    return int(page.evaluate(CHANGED_PIXELS_JS))


def text(page: Page, selector: str) -> str:
    return page.locator(selector).inner_text()


def wait_text(page: Page, selector: str, pattern: str, timeout_s: float) -> str:
    """Wait until the element's text matches the regular expression; its text."""
    js = (f"() => {{ const e = document.querySelector({selector!r}); "
          f"return e && new RegExp({pattern!r}).test(e.textContent) ? [e.textContent] : null; }}")
    return str(wait_js(page, js, timeout_s, f"{selector} matching /{pattern}/")[0])


def point_count(page: Page) -> int:
    return int(text(page, "#point-count"))


def wait_laser_view(page: Page, lit: bool, timeout_s: float = 20.0) -> int:
    """Wait for camera frames that show a laser lit (or none, as the kept dark view); the
    number of pixels changed from the dark view."""
    wait_frames(page, 2, timeout_s)
    cmp = f"> {LASER_PIXELS}" if lit else f"< {LASER_PIXELS}"
    js = f"() => {{ const n = ({CHANGED_PIXELS_JS})(); return n >= 0 && n {cmp} ? [n] : null; }}"
    seen = wait_js(page, js, timeout_s, f"a camera frame with {'a' if lit else 'no'} laser "
                                        f"lit (pixels changed from the dark view {cmp})")
    return int(seen[0])


def start_scan(page: Page, steps: int, session: str) -> None:
    """Fill the Scan tab's form and press Start."""
    page.click("a[data-page=scan]")
    page.fill("#scan-steps", str(steps))
    page.fill("#scan-session", session)
    page.click("#scan-start")


def frame_settled(page: Page) -> None:
    """Two animation frames: the 3D view has drawn what it was given."""
    page.evaluate("() => new Promise((r) => requestAnimationFrame(() => "
                  "requestAnimationFrame(r)))")


# --------------------------------------------------------------------------- loading


def test_page_loads_everything_from_the_server_itself(server: UiServer, pages: Pages) -> None:
    page, traffic = open_page(pages, server)
    # The token went into a cookie and out of the address bar.
    assert page.url == f"{server.base}/", page.url
    assert text(page, "#control-status") == "You control the scanner"
    assert "simulated scanner: 640x480 camera" in text(page, "#rig-describe")
    assert text(page, "#job-status") == "idle"
    # Every part of the page came up: the lasers, the camera's controls, the 3D viewer
    # (three.js from the vendored copy), the live view drawing frames.
    page.wait_for_selector("#laser-left", state="attached")
    page.wait_for_selector("#laser-right", state="attached")
    page.wait_for_selector("#camera-controls input[data-control]", state="attached")
    page.wait_for_selector("#scan-viewer canvas", state="attached")
    wait_frames(page, 5)
    wait_text(page, "#camera-fps", r"fps", 10)
    paths = {u.split("?")[0].removeprefix(server.base) for u in traffic.requests}
    for needed in ("/static/app.js", "/static/vendor/three/three.module.js",
                   "/static/style.css", "/api/camera/controls"):
        assert needed in paths, f"{needed} was not requested: {sorted(paths)}"
    sockets = {u.removeprefix(f"ws://127.0.0.1:{server.port}") for u in traffic.websockets}
    assert sockets == {"/ws/events", "/ws/camera"}, traffic.websockets
    traffic.assert_clean()


# ------------------------------------------------------------------------ live view


def test_camera_image_changes_when_a_laser_is_toggled(server: UiServer, pages: Pages) -> None:
    page, traffic = open_page(pages, server)
    assert server.state()["live"]["lasers_on"] == []
    noise = keep_dark_view(page)
    assert noise < LASER_PIXELS, f"{noise} pixels changed between laser-off frames"

    page.check("#laser-left")
    lit = wait_laser_view(page, True)
    assert server.state()["live"]["lasers_on"] == ["left"]
    assert page.is_checked("#laser-left") and not page.is_checked("#laser-right")
    screenshot(page, "live")

    page.uncheck("#laser-left")
    back = wait_laser_view(page, False)
    assert server.state()["live"]["lasers_on"] == []
    assert lit > LASER_PIXELS > back
    traffic.assert_clean()


# ---------------------------------------------------------------------------- scans


def test_scan_from_the_page_grows_and_equals_the_cli(server: UiServer, pages: Pages,
                                                      tmp_path: Path) -> None:
    steps = 12
    cli_ply = tmp_path / "cli.ply"
    cli = subprocess.Popen(
        [sys.executable, "-m", "scanner", "scan", "--sim", "--resolution", server.resolution,
         "--steps", str(steps), "--out", str(cli_ply), "--no-progress"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config")})
    try:
        page, traffic = open_page(pages, server)
        start_scan(page, steps, "ui-scan")
        wait_text(page, "#job-status", r"^scan running", 30)
        seen = [point_count(page)]
        while True:
            state = server.state()["job"]
            n = point_count(page)
            if n != seen[-1]:
                seen.append(n)
            if state["state"] == "done":
                break
            page.wait_for_timeout(30)
        grew = [b for a, b in itertools.pairwise(seen) if b > a]
        assert len(grew) >= 2 and seen == sorted(seen), \
            f"#point-count while scanning: {seen}"

        link = page.wait_for_selector("#scan-downloads a.download[data-kind=cloud]",
                                      timeout=SCAN_TIMEOUT_S * 1000)
        assert link is not None
        assert re.match(r"Complete with \d+ points", text(page, "#scan-result"))
        job = server.state()["job"]
        assert job["result"]["complete"] is True and job["done"] == steps
        with page.expect_download() as download:
            link.click()
        ui_ply = tmp_path / "ui.ply"
        download.value.save_as(ui_ply)
        assert download.value.suggested_filename == "scan.ply"
        frame_settled(page)
        screenshot(page, "scan")
        traffic.assert_clean()
    finally:
        _, err = cli.communicate(timeout=SCAN_TIMEOUT_S)
    assert cli.returncode == 0, err
    ours, theirs = scanner.read_ply(ui_ply), scanner.read_ply(cli_ply)
    assert len(ours) == len(theirs) > 1000
    assert len(ours) == job["result"]["points"]
    assert np.abs(ours.points - theirs.points).max() <= 1e-6
    assert int(text(page, "#scan-total-points")) >= len(ours)


def test_stop_mid_scan_leaves_lasers_off_and_a_resumable_session(
        server: UiServer, pages: Pages) -> None:
    steps, name = 40, "ui-stop"
    page, traffic = open_page(pages, server)
    start_scan(page, steps, name)
    wait_text(page, "#job-status", r"^scan running", 30)
    server.wait_state(lambda s: s["job"]["done"] >= 3, 60, "three steps done")
    page.click("#scan-stop")
    wait_text(page, "#scan-result", r"^Stopped", 60)
    state = server.state()
    job = state["job"]
    assert job["state"] == "done" and job["session"] == name, job
    assert job["result"]["complete"] is False, job
    assert 3 <= job["done"] < steps, job
    assert state["live"]["lasers_on"] == [], state["live"]
    assert state["lasers_lit"] == [], "the board's STATUS says a laser is on"
    assert text(page, "#job-status") == "idle"

    # The lasers are really off: the live view is back, dark; each laser lights it.
    page.click("a[data-page=live]")
    wait_text(page, "#camera-busy", r"^$", 30)
    noise = keep_dark_view(page)
    assert noise < LASER_PIXELS, f"{noise} pixels changed between frames with no laser on"
    for laser in ("left", "right"):
        assert not page.is_checked(f"#laser-{laser}")
        page.check(f"#laser-{laser}")
        wait_laser_view(page, True)
        page.uncheck(f"#laser-{laser}")
        wait_laser_view(page, False)

    # The session on disk, read without the server: fewer steps than asked, resumable.
    folder = server.sessions / name
    session = scanner.read_session(folder)
    assert session.steps == steps
    assert 3 <= len(session.records) < steps
    resume = scanner.resume_session(folder)
    try:
        assert resume.steps_before == len(session.records)
        assert resume.plan.settings.steps == steps
    finally:
        resume.session.close()
        resume.rig.close()

    # ... and the Sessions tab resumes it to the end.
    page.click("a[data-page=sessions]")
    row = page.wait_for_selector(f"#sessions-table tr.session[data-name={name}]")
    assert row is not None
    assert row.query_selector("button.resume") is not None
    row.query_selector("button.resume").click()
    wait_text(page, "#job-status", r"^resume running", 30)
    # The page turns to the Scan tab when the resume request answers, which can come
    # after the websocket has already said the job runs.
    wait_js(page, "() => location.hash === '#scan'", 10, "the Scan tab after Resume")
    page.wait_for_selector("#scan-downloads a.download[data-kind=cloud]",
                           timeout=SCAN_TIMEOUT_S * 1000)
    job = server.state()["job"]
    assert job["kind"] == "resume" and job["result"]["complete"] is True, job
    assert len(scanner.read_session(folder).records) == steps
    page.click("a[data-page=sessions]")
    page.click("#sessions-refresh")
    page.wait_for_selector(f"#sessions-table tr.session.complete[data-name={name}]")
    screenshot(page, "sessions")
    traffic.assert_clean()


def test_reload_during_a_scan_picks_up_the_job(server: UiServer, pages: Pages) -> None:
    steps, name = 40, "ui-reload"
    page, traffic = open_page(pages, server)
    watcher = page.context.new_page()
    watcher.goto(f"{server.base}/#scan")
    wait_text(watcher, "#control-status", r"^Watching", 30)
    start_scan(page, steps, name)
    server.wait_state(lambda s: s["job"]["points"] > 0 and s["job"]["done"] >= 2, 60,
                      "two steps with points")
    wait_js(page, "() => Number(document.getElementById('point-count').textContent) > 0",
            30, "points shown before the reload")

    page.reload()
    wait_text(page, "#job-status", r"^scan running", 30)
    wait_js(page, "() => Number(document.getElementById('point-count').textContent) > 0",
            30, "points shown again after the reload")
    job = server.state()["job"]
    assert job["state"] == "running" and job["done"] < steps, \
        f"the scan ended before the reloaded page could pick it up: {job}"
    assert re.match(r"\d+/40 steps", text(page, "#scan-eta"))

    for tab in (page, watcher):
        tab.wait_for_selector("#scan-downloads a.download[data-kind=cloud]",
                              timeout=SCAN_TIMEOUT_S * 1000)
    job = server.state()["job"]
    assert job["result"]["complete"] is True and job["done"] == steps, job
    # The reloaded page shows every point once: as many as the tab that never reloaded.
    assert point_count(page) == point_count(watcher) > 0
    assert text(page, "#scan-total-points") == text(watcher, "#scan-total-points") \
        == str(job["points"])
    traffic.assert_clean()


# ---------------------------------------------------------------------- control lock


def test_second_tab_watches_until_it_takes_control(server: UiServer, pages: Pages) -> None:
    first, traffic = open_page(pages, server)
    wait_text(first, "#control-status", r"^You control the scanner$", 30)
    second = first.context.new_page()
    second.goto(f"{server.base}/")
    wait_text(second, "#control-status", r"^Watching", 30)
    assert second.is_visible("#take-control") and not first.is_visible("#take-control")
    # The watcher's controls are disabled (so clicking its laser toggle sends nothing); a
    # POST it makes anyway, through the page's own api.js as the toggle does, is refused
    # and the banner says why.
    assert second.is_disabled("#laser-left") and first.is_enabled("#laser-left")
    status = second.evaluate("""async () => {
        const api = await import('/static/api.js');
        try { await api.post('/api/lasers', {name: 'left', on: true}); return 0; }
        catch (err) { return err.status; }
    }""")
    assert status == 409
    assert second.is_visible("#error-banner")
    assert "another tab controls the scanner" in text(second, "#error-banner")
    assert server.state()["live"]["lasers_on"] == []

    second.click("#take-control")
    wait_text(second, "#control-status", r"^You control the scanner$", 30)
    wait_text(first, "#control-status", r"^Watching", 30)
    assert first.is_disabled("#laser-left") and second.is_enabled("#laser-left")
    second.check("#laser-left")
    server.wait_state(lambda s: s["live"]["lasers_on"] == ["left"], 10, "left laser on")
    wait_js(first, "() => document.getElementById('laser-left').checked", 10,
            "the watcher shows the laser on")
    second.uncheck("#laser-left")
    server.wait_state(lambda s: s["live"]["lasers_on"] == [], 10, "left laser off")
    refused = [url for status, url in traffic.responses if status == 409]
    assert refused == [f"{server.base}/api/lasers"], traffic.responses
    traffic.assert_clean(allow=lambda p: "409" in p and "/api/lasers" in p)


# ----------------------------------------------------------------------- calibration


def test_calibration_wizard_makes_a_calibration_file(make_server, pages: Pages,
                                                      tmp_path: Path) -> None:
    server = make_server()  # its own: the wizard's calibration replaces the simulator's
    page, traffic = open_page(pages, server, "#calibrate")
    page.fill("#cal-views", "4")
    page.check("#cal-auto")
    page.click("#cal-start")
    wait_text(page, "#job-status", r"^calibration running", 30)
    wait_text(page, "#cal-passed", r"^Calibration (passed|failed)$", 300)
    checks = page.locator("#cal-results tr.check")
    assert checks.count() >= 3
    failed = page.locator("#cal-results tr.check.fail").all_inner_texts()
    assert text(page, "#cal-passed") == "Calibration passed", failed
    assert not failed
    assert page.locator("#cal-views-list li.view-result.pass").count() >= 4
    wait_js(page, "() => { const i = document.getElementById('cal-report'); "
                  "return i.complete && i.naturalWidth > 0; }", 30, "the report picture")

    href = page.get_attribute("a#cal-file", "href")
    assert href and href.startswith("/files/calibrations/"), href
    with page.expect_download() as download:
        page.click("a#cal-file")
    got = tmp_path / "downloaded.calibration.json"
    download.value.save_as(got)
    on_disk = server.sessions / href.removeprefix("/files/")
    assert got.read_bytes() == on_disk.read_bytes()
    cal = scanner.load_calibration(on_disk)
    assert tuple(cal.camera.size) == (640, 480)
    assert [las.name for las in cal.lasers] == ["left", "right"]
    state = server.state()
    assert state["calibration"]["url"] == href and state["job"]["result"]["passed"] is True
    screenshot(page, "calibrate")
    traffic.assert_clean()


# --------------------------------------------------------------------------- access


def test_without_the_token_a_network_client_is_refused(make_server, pages: Pages) -> None:
    import websockets.sync.client as ws_client
    from websockets.exceptions import InvalidStatus

    address = non_loopback_ipv4()
    if address is None:
        if ON_CI:
            pytest.fail("this machine has no IPv4 address but loopback: under CI=true the "
                        "network access test must run", pytrace=False)
        pytest.skip("this machine has no IPv4 address but loopback")
    server = make_server(host="0.0.0.0")
    origin = f"{address}:{server.port}"
    ctx, traffic = pages.context(origin)
    page = ctx.new_page()

    resp = page.goto(f"http://{origin}/")
    assert resp is not None and resp.status == 401
    assert "needs its token" in page.locator("body").inner_text()
    assert page.locator("#rig-describe").count() == 0
    assert [u for u in traffic.requests if "/static/" in u or "/api/" in u] == []
    assert traffic.websockets == []
    for headers in ({}, {"Cookie": "triscan_token=wrong-token-0123456789"}):
        with pytest.raises(InvalidStatus) as refused:
            ws_client.connect(f"ws://{origin}/ws/events", origin=f"http://{origin}",
                              additional_headers=headers, open_timeout=10).close()
        assert refused.value.response.status_code == 403
    with ws_client.connect(f"ws://{origin}/ws/events", origin=f"http://{origin}",
                           additional_headers={"Cookie": f"triscan_token={server.token}"},
                           open_timeout=10) as events:
        assert '"hello"' in events.recv(timeout=10)  # the refusal was the token's
    traffic.assert_clean(allow=lambda p: "401" in p)
    traffic.problems.clear()

    resp = page.goto(f"http://{origin}/?token={server.token}")
    assert resp is not None and resp.status == 200
    assert page.url == f"http://{origin}/", "the token is still in the address bar"
    wait_text(page, "#control-status", r"^You control the scanner$", 30)
    wait_frames(page, 3)
    assert "token" not in page.evaluate("() => document.cookie")
    cookie = next(c for c in ctx.cookies() if c["name"] == "triscan_token")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    assert {u.split("/ws/")[1] for u in traffic.websockets} == {"events", "camera"}
    assert frames(page) >= 3
    traffic.assert_clean()
