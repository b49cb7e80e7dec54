"""``triscan ui`` in a real browser: the page, its live view, scans, calibration, access.

Each test drives the page as a person does (clicks, form fields) in headless Chromium
against ``triscan ui --sim --resolution 640x480`` in a subprocess, and checks what the
page shows against what the server and the files on disk say.  Every page's traffic is
recorded: nothing may leave the server's origin, fail, or log a console error.
"""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from conftest import (
    ON_CI,
    RESOLUTION,
    Pages,
    UiServer,
    frames,
    non_loopback_ipv4,
    screenshot,
    wait_frames,
    wait_js,
)

import scanner

if TYPE_CHECKING:
    from playwright.sync_api import Page

#: Pixels of the camera view that are strongly red (R above both G and B by 60): the
#: simulator's red laser lines and the stripe overlay; none on the laser-off view.
RED_PIXELS_JS = """() => {
  const c = document.getElementById(%r);
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) if (d[i] - Math.max(d[i + 1], d[i + 2]) > 60) n++;
  return n;
}"""
#: A lit laser shows at least this many red pixels more than the dark view (about 900
#: with the stripe overlay, 65 without, at 640x480; 0 with the lasers off).
LASER_PIXELS = 40
SCAN_TIMEOUT_S = 120.0


def red_pixels(page: Page, canvas: str = "camera-view") -> int:
    return int(page.evaluate(RED_PIXELS_JS % canvas))


def text(page: Page, selector: str) -> str:
    return page.locator(selector).inner_text()


def wait_text(page: Page, selector: str, pattern: str, timeout_s: float) -> str:
    """Wait until the element's text matches the regular expression; its text."""
    js = (f"() => {{ const e = document.querySelector({selector!r}); "
          f"return e && new RegExp({pattern!r}).test(e.textContent) ? [e.textContent] : null; }}")
    return str(wait_js(page, js, timeout_s, f"{selector} matching /{pattern}/")[0])


def point_count(page: Page) -> int:
    return int(text(page, "#point-count"))


def wait_laser_view(page: Page, lit: bool, baseline: int, timeout_s: float = 20.0) -> int:
    """Wait for camera frames showing a laser lit (or dark again); the red pixel count."""
    wait_frames(page, 2, timeout_s)
    cmp = f"> {baseline + LASER_PIXELS}" if lit else f"< {baseline + LASER_PIXELS}"
    count = RED_PIXELS_JS % "camera-view"
    js = f"() => {{ const n = ({count})(); return n {cmp} ? [n] : null; }}"
    seen = wait_js(page, js, timeout_s,
                   f"a camera frame with the laser {'on' if lit else 'off'} (red pixels {cmp})")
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
    page, traffic = pages.open(server)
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
    page, traffic = pages.open(server)
    wait_frames(page, 3)
    dark = red_pixels(page)
    assert server.state()["live"]["lasers_on"] == []

    page.check("#laser-left")
    lit = wait_laser_view(page, True, dark)
    assert server.state()["live"]["lasers_on"] == ["left"]
    assert page.is_checked("#laser-left") and not page.is_checked("#laser-right")
    screenshot(page, "live")

    page.uncheck("#laser-left")
    back = wait_laser_view(page, False, dark)
    assert server.state()["live"]["lasers_on"] == []
    assert lit > dark + LASER_PIXELS > back
    traffic.assert_clean()


# ---------------------------------------------------------------------------- scans


def test_scan_from_the_page_grows_and_equals_the_cli(server: UiServer, pages: Pages,
                                                      tmp_path: Path) -> None:
    steps = 12
    cli_ply = tmp_path / "cli.ply"
    cli = subprocess.Popen(
        [sys.executable, "-m", "scanner", "scan", "--sim", "--resolution", RESOLUTION,
         "--steps", str(steps), "--out", str(cli_ply), "--no-progress"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config")})
    try:
        page, traffic = pages.open(server)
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
    page, traffic = pages.open(server)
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
    assert text(page, "#job-status") == "idle"

    # The lasers are really off: the live view is back, dark; each laser lights it.
    page.click("a[data-page=live]")
    wait_text(page, "#camera-busy", r"^$", 30)
    wait_frames(page, 4)
    dark = red_pixels(page)
    for laser in ("left", "right"):
        assert not page.is_checked(f"#laser-{laser}")
        page.check(f"#laser-{laser}")
        wait_laser_view(page, True, dark)
        page.uncheck(f"#laser-{laser}")
        wait_laser_view(page, False, dark)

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
    assert page.evaluate("() => location.hash") == "#scan"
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
    page, traffic = pages.open(server)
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
    first, traffic = pages.open(server)
    wait_text(first, "#control-status", r"^You control the scanner$", 30)
    second = first.context.new_page()
    second.goto(f"{server.base}/")
    wait_text(second, "#control-status", r"^Watching", 30)
    assert second.is_visible("#take-control") and not first.is_visible("#take-control")
    # The watcher's controls are disabled; a POST it makes anyway is refused.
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
    traffic.assert_clean(allow=lambda p: "409" in p)
    assert sum("409" in p for p in traffic.problems) >= 1


# ----------------------------------------------------------------------- calibration


def test_calibration_wizard_makes_a_calibration_file(make_server, pages: Pages,
                                                      tmp_path: Path) -> None:
    server = make_server()  # its own: the wizard's calibration replaces the simulator's
    page, traffic = pages.open(server, "#calibrate")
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
