"""The web UI's HTTP and websocket API through the ASGI test client, on the simulator:
the token and its cookie, the websocket Origin, bounded bodies, no path traversal, JSON
errors, the control lock, the live view, scans (stop, resume, reconstruct) and the
device profile."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from starlette.testclient import TestClient

import scanner
from scanner.web.app import guarded
from scanner.web.bench import Bench
from scanner.web.plugins import load_wizard

TOKEN = "test-token-0123456789abcdef"
ORIGIN = {"origin": "http://testserver"}
AUTH = {"authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def ui(tmp_path_factory: pytest.TempPathFactory):
    """One simulated rig behind the app, for the whole module (640x480)."""
    root = tmp_path_factory.mktemp("ui")
    rig = scanner.open_rig(scanner.SimulatorOptions(width=640, height=480, projector=True))
    bench = Bench(rig, rig.exact_calibration(), calibration_path=None,
                  sessions_dir=root / "sessions", profile_path=root / "devices.json",
                  wizard=load_wizard())
    with TestClient(guarded(bench, TOKEN)) as client:
        client.headers.update(AUTH)
        board = bench.rig.controller
        yield client, bench, root
    # The app's shutdown closed the rig: lasers off, board and camera closed.
    assert not board.is_open and bench.rig.camera.closed


def events(client: TestClient):
    """A page's event websocket; returns (ws, client id) after hello and state."""
    ctx = client.websocket_connect("/ws/events", headers=ORIGIN)
    ws = ctx.__enter__()
    hello = json.loads(ws.receive_text())
    assert hello["type"] == "hello"
    state = json.loads(ws.receive_text())
    assert state["type"] == "state"
    return ctx, ws, hello["client"]


def wait_for(ws, kind: str, *, limit: int = 5000) -> tuple[dict, list[bytes], list[dict]]:
    """Messages until one of type ``kind``: (it, binary chunks, other messages)."""
    chunks, seen = [], []
    for _ in range(limit):
        message = ws.receive()
        if message.get("bytes") is not None:
            chunks.append(message["bytes"])
            continue
        doc = json.loads(message["text"])
        if doc["type"] == kind:
            return doc, chunks, seen
        seen.append(doc)
    raise AssertionError(f"no {kind} message in {limit} messages")


def decode_chunk(data: bytes) -> tuple[int, np.ndarray, np.ndarray]:
    assert data[:4] == b"PTS1" and len(data) % 4 == 0
    step, n = struct.unpack("<II", data[4:12])
    xyz = np.frombuffer(data, "<f4", 3 * n, 12).reshape(n, 3)
    rgb = np.frombuffer(data, np.uint8, 3 * n, 12 + 12 * n).reshape(n, 3)
    return step, xyz, rgb


def camera_frames(client: TestClient, count: int) -> list[tuple[dict, bytes]]:
    out = []
    with client.websocket_connect("/ws/camera", headers=ORIGIN) as cam:
        for _ in range(count):
            data = cam.receive_bytes()
            cam.send_text("next")
            n = struct.unpack("<I", data[:4])[0]
            out.append((json.loads(data[4:4 + n]), data[4 + n:]))
    return out


# -- access -------------------------------------------------------------------------------


def test_no_token_no_access(ui) -> None:
    client, _, _ = ui
    for path in ("/", "/api/state", "/static/app.js", "/files/x"):
        r = client.get(path, headers={"authorization": ""})
        assert r.status_code == 401, path
        assert "token" in r.json()["error"]
    r = client.get("/api/state", headers={"authorization": "Bearer wrong-token-xxxxxxxx"})
    assert r.status_code == 401


def test_token_becomes_an_http_only_cookie(ui) -> None:
    client, _, _ = ui
    fresh = TestClient(client.app)
    r = fresh.get(f"/?token={TOKEN}&tab=scan", follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == "/?tab=scan"  # out of the address bar
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    page = fresh.get("/")  # the cookie alone now
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-frame-options"] == "DENY"


def test_websocket_needs_token_and_own_origin(ui) -> None:
    client, _, _ = ui
    bare = TestClient(client.app)
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect), bare.websocket_connect("/ws/events",
                                                                    headers=ORIGIN):
        pass
    for origin in ({"origin": "http://evil.example"}, {}):
        with pytest.raises(WebSocketDisconnect), client.websocket_connect(
                "/ws/events", headers=origin):
            pass


def test_bad_requests_are_json_errors(ui) -> None:
    client, _, _root = ui
    ctx, _ws, cid = events(client)
    try:
        h = {"x-triscan-client": cid}
        r = client.post("/api/lasers", content=b"x" * (100 * 1024), headers=h)
        assert r.status_code == 413 and "64" in r.json()["error"]
        r = client.post("/api/lasers", content=b"{not json", headers=h)
        assert r.status_code == 400 and "JSON" in r.json()["error"]
        r = client.post("/api/lasers", json={"name": "middle", "on": True}, headers=h)
        assert r.status_code == 400 and "middle" in r.json()["error"]
        assert client.get("/api/nothing").status_code == 404
        assert "error" in client.get("/api/nothing").json()
        r = client.get("/api/scan")
        assert r.status_code == 405 and "error" in r.json()
        r = client.post("/api/scan", json={"steps": 0}, headers=h)
        assert r.status_code == 400 and r.json()["error"].startswith("steps")
        r = client.post("/api/scan", json={"stepz": 3}, headers=h)
        assert r.status_code == 400 and "stepz" in r.json()["error"]
        r = client.post("/api/scan", json={"session": "../escape"}, headers=h)
        assert r.status_code == 400 and "session" in r.json()["error"]
        r = client.post("/api/camera/controls", json={"values": {"gain": 10 ** 6}}, headers=h)
        assert r.status_code == 400 and "gain" in r.json()["error"]
    finally:
        ctx.__exit__(None, None, None)


def test_files_only_from_the_sessions_folder(ui) -> None:
    client, bench, root = ui
    secret = root / "secret.txt"
    secret.write_text("not for the page")
    inside = bench.sessions_dir / "note.txt"
    inside.write_text("fine")
    assert client.get("/files/note.txt").text == "fine"
    for path in ("/files/%2e%2e/secret.txt", "/files/..%2fsecret.txt",
                 f"/files/{secret}", "/files/%2Fetc%2Fpasswd"):
        r = client.get(path)
        assert r.status_code in (403, 404), path
        assert "not for the page" not in r.text and "root:" not in r.text


# -- the lock -----------------------------------------------------------------------------


def test_one_tab_controls_the_others_watch(ui) -> None:
    client, bench, _ = ui
    a_ctx, _a, first = events(client)
    b_ctx, _b, second = events(client)
    try:
        assert bench.holder == first
        r = client.post("/api/live", json={"overlay": {"volume": True}},
                        headers={"x-triscan-client": second})
        assert r.status_code == 409 and "another tab" in r.json()["error"]
        assert client.post("/api/live", json={}).status_code == 409  # no client header
        r = client.post("/api/control", headers={"x-triscan-client": second})
        assert r.json() == {"holder": second}
        r = client.post("/api/live", json={"overlay": {"volume": True}},
                        headers={"x-triscan-client": first})
        assert r.status_code == 409
    finally:
        b_ctx.__exit__(None, None, None)
        a_ctx.__exit__(None, None, None)
    assert bench.holder is None  # both pages gone: the lock is free


# -- live view ----------------------------------------------------------------------------


def test_live_view_overlays_follow_lasers_and_threshold(ui) -> None:
    client, _bench, _ = ui
    ctx, _ws, cid = events(client)
    h = {"x-triscan-client": cid}
    try:
        assert client.post("/api/table", json={"to_deg": 0}, headers=h).json() == {
            "table_deg": 0.0}
        dark = camera_frames(client, 3)[-1]
        assert dark[0]["stripes"] == {} and dark[1][:2] == b"\xff\xd8"  # a JPEG
        client.post("/api/lasers", json={"name": "left", "on": True}, headers=h)
        assert client.get("/api/state").json()["live"]["lasers_on"] == ["left"]
        lit = camera_frames(client, 4)[-1]
        assert lit[0]["stripes"]["left"] > 100  # rows of the vase with a stripe centre
        assert lit[0]["size"] == [640, 480]
        client.post("/api/live", json={"line": {"min_contrast": 250}}, headers=h)
        strict = camera_frames(client, 4)[-1]
        assert strict[0]["stripes"]["left"] < lit[0]["stripes"]["left"] / 2
        client.post("/api/live", json={"line": {"min_contrast": 12}}, headers=h)
        client.post("/api/lasers", json={"name": "left", "on": False}, headers=h)
        # The board itself says the laser is off again once the live view switched it.
        deadline = time.monotonic() + 5
        while client.get("/api/state").json()["lasers_lit"] != []:
            assert time.monotonic() < deadline
            camera_frames(client, 1)
    finally:
        ctx.__exit__(None, None, None)


def test_camera_controls_have_ranges_and_read_back(ui) -> None:
    client, bench, _root = ui
    ctx, _ws, cid = events(client)
    h = {"x-triscan-client": cid}
    try:
        controls = {c["name"]: c for c in client.get("/api/camera/controls").json()["controls"]}
        gain = controls["gain"]
        assert gain["kind"] == "integer" and gain["maximum"] > gain["minimum"]
        r = client.post("/api/camera/controls", json={"values": {"gain": 7}}, headers=h)
        assert r.json()["values"]["gain"] == 7
        assert {c["name"]: c["value"] for c in r.json()["controls"]}["gain"] == 7
        saved = client.post("/api/profile", headers=h).json()
        doc = json.loads(Path(saved["path"]).read_text())
        assert doc["camera"]["controls"]["gain"] == 7
        client.post("/api/camera/controls", json={"values": {"gain": 0}}, headers=h)
        bench.user_controls.clear()  # the scans below use the defaults, like the CLI's
    finally:
        ctx.__exit__(None, None, None)


# -- scans --------------------------------------------------------------------------------


def test_scan_from_the_api_equals_the_library_scan(ui) -> None:
    client, bench, _ = ui
    ctx, ws, cid = events(client)
    try:
        r = client.post("/api/scan", json={"steps": 12, "session": "api-scan"},
                        headers={"x-triscan-client": cid})
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "running"
        done, chunks, seen = wait_for(ws, "finished")
        job = done["job"]
        assert job["result"]["complete"] and job["error"] is None
        steps = [m for m in seen if m["type"] == "step" and m["step"] is not None]
        assert [m["done"] for m in steps] == list(range(1, 13))
        assert all(set(m["per_laser"]) <= {"left", "right"} for m in steps)
        assert any(m["type"] == "progress" and m["eta_s"] is not None for m in seen)
        got = sum(len(decode_chunk(c)[1]) for c in chunks)
        assert got == job["points"] == steps[-1]["total_points"]  # all: under the cap
        cloud = scanner.read_ply(bench.sessions_dir / "api-scan" / "scan.ply")
        for kind in ("cloud", "preview", "report"):
            assert client.get(job["result"]["files"][kind]).status_code == 200
    finally:
        ctx.__exit__(None, None, None)
    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        ref = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=12)).run()
    assert len(cloud) == len(ref.cloud)
    np.testing.assert_allclose(np.sort(cloud.points, axis=0), np.sort(ref.cloud.points, axis=0),
                               atol=1e-4)


def test_stop_leaves_lasers_off_and_a_session_to_resume(ui) -> None:
    client, bench, _ = ui
    ctx, ws, cid = events(client)
    h = {"x-triscan-client": cid}
    try:
        client.post("/api/scan", json={"steps": 40, "session": "stopped"}, headers=h)
        wait_for(ws, "step")
        wait_for(ws, "step")
        r = client.post("/api/job/stop", headers=h)
        assert r.status_code == 200
        done, _, _ = wait_for(ws, "finished")
        result = done["job"]["result"]
        assert not result["complete"] and "stopped" in result["stopped_by"]
        state = client.get("/api/state").json()
        assert state["lasers_lit"] == [] and state["live"]["lasers_on"] == []
        assert bench.rig.controller.status()["lasers"] == (False, False)
        session = scanner.read_session(bench.sessions_dir / "stopped")
        kept = len(session.records)
        assert 2 <= kept < 40
        assert client.get(result["files"]["cloud"]).status_code == 200  # scan.partial.ply
        listed = {s["name"]: s for s in client.get("/api/sessions").json()["sessions"]}
        assert listed["stopped"]["steps_done"] == kept and not listed["stopped"]["complete"]
        # Resume it from the page: the same session, now complete.
        r = client.post("/api/sessions/stopped/resume", headers=h)
        assert r.status_code == 200, r.text
        done, chunks, _ = wait_for(ws, "finished")
        assert done["job"]["result"]["complete"], done
        assert len(scanner.read_session(bench.sessions_dir / "stopped").records) == 40
        # And reconstruct it without the devices.
        r = client.post("/api/sessions/stopped/reconstruct", headers=h)
        done, chunks, _ = wait_for(ws, "finished")
        assert done["job"]["result"]["complete"] and chunks
        assert (bench.sessions_dir / "stopped" / "reconstructed.ply").is_file()
        r = client.post("/api/sessions/nothing/resume", headers=h)
        assert r.status_code == 400 and "nothing" in r.json()["error"]
    finally:
        ctx.__exit__(None, None, None)


def test_a_reloaded_page_gets_the_job_and_its_points_again(ui) -> None:
    client, bench, _ = ui
    ctx, ws, cid = events(client)
    try:
        client.post("/api/scan", json={"steps": 16, "session": "reload"},
                    headers={"x-triscan-client": cid})
        wait_for(ws, "step")
        wait_for(ws, "step")
    finally:
        ctx.__exit__(None, None, None)  # the page goes away; the scan goes on
    assert bench.job is not None and not bench.job.finished
    with client.websocket_connect("/ws/events", headers=ORIGIN) as again:
        assert json.loads(again.receive_text())["type"] == "hello"
        state = json.loads(again.receive_text())
        assert state["job"]["session"] == "reload"
        assert json.loads(again.receive_text())["type"] == "points_reset"
        done, chunks, _ = wait_for(again, "finished")
        steps = {decode_chunk(c)[0] for c in chunks}
        assert steps == set(range(16))  # replayed and new ones, none twice
        assert len(chunks) == 16
    assert done["job"]["result"]["complete"]


def test_pause_holds_the_scan_and_structured_light_scans_too(ui) -> None:
    client, bench, _ = ui
    ctx, ws, cid = events(client)
    h = {"x-triscan-client": cid}
    try:
        client.post("/api/scan", json={"steps": 30, "session": "paused"}, headers=h)
        wait_for(ws, "step")
        assert client.post("/api/job/pause", headers=h).status_code == 200
        deadline = time.monotonic() + 20
        while client.get("/api/state").json()["job"]["state"] != "paused":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        held = client.get("/api/state").json()["job"]["done"]
        time.sleep(1.0)
        assert client.get("/api/state").json()["job"]["done"] == held  # nothing scanned
        assert bench.rig.controller.status()["lasers"] == (False, False)  # idle: lasers off
        client.post("/api/job/resume", headers=h)
        done, _, _ = wait_for(ws, "finished")
        assert done["job"]["result"]["complete"]
        r = client.post("/api/scan", json={"mode": "structured", "steps": 2,
                                           "session": "structured"}, headers=h)
        assert r.status_code == 200, r.text
        done, chunks, _ = wait_for(ws, "finished")
        assert done["job"]["result"]["complete"] and done["job"]["points"] > 1000
        assert sum(len(decode_chunk(c)[1]) for c in chunks) == done["job"]["points"]
        r = client.post("/api/job/stop", headers=h)
        assert r.status_code == 400 and "no job" in r.json()["error"]
    finally:
        ctx.__exit__(None, None, None)
