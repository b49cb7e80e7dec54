"""Damaged web UI requests: every route of the app with random path parameters,
queries, headers and bodies (random JSON, JSON with odd values, random bytes),
with and without the token.  Each answer is a client error with a one-line JSON
``error`` or a success, never a server error (5xx) or a dropped connection, and
whatever a request starts stops again when asked."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fuzzkit import ODD_VALUES, count
from hypothesis import given
from hypothesis import strategies as st
from starlette.routing import Route
from starlette.testclient import TestClient

import scanner
from scanner.web.app import guarded
from scanner.web.bench import Bench
from scanner.web.plugins import load_wizard
from scanner.web.security import RateLimiter

TOKEN = "fuzz-token-0123456789abcdef"

JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                              st.floats(allow_nan=False, allow_infinity=False),
                              st.text(max_size=12)),
                    lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=12)
#: Bodies that look like the API's own, with odd values in them.
KNOWN_KEYS = ["mode", "steps", "lasers", "session", "keep_frames", "mesh", "name", "on",
              "by_deg", "to_deg", "values", "overlay", "line", "board", "kind", "views",
              "origin_height_mm", "auto_capture"]
API_LIKE = st.dictionaries(st.sampled_from(KNOWN_KEYS), st.one_of(ODD_VALUES, JSON),
                           max_size=5)


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Bench, TestClient]]:
    root = tmp_path_factory.mktemp("webfuzz")
    rig = scanner.open_rig(scanner.SimulatorOptions(width=160, height=120))
    bench = Bench(rig, rig.exact_calibration(), calibration_path=None,
                  sessions_dir=root / "sessions", profile_path=root / "devices.json",
                  wizard=load_wizard())
    bench.sessions_dir.mkdir(parents=True, exist_ok=True)
    # No rate limit here: thousands of requests from one client are the point.
    asgi = guarded(bench, TOKEN, limiter=RateLimiter(burst=10**9, rate=10**9))
    # One client for the module: its start-up (the app's lifespan) runs once.
    with TestClient(asgi, raise_server_exceptions=False) as client:
        yield asgi, bench, client
    rig.release()


def _routes(asgi: Any) -> list[tuple[str, str]]:
    """(method, path template) of every HTTP route of the app behind the guard."""
    out = []
    for route in asgi.app.routes:
        if isinstance(route, Route):
            for method in sorted(route.methods or {"GET"}):
                if method != "HEAD":
                    out.append((method, route.path))
    assert out, "no routes found"
    return out


def _fill(template: str, draw: st.DrawFn) -> str:
    """A path template with each ``{param}`` replaced by random (URL-quoted) text."""
    from urllib.parse import quote

    return re.sub(r"\{[^}]+\}", lambda _: quote(draw(st.text(max_size=20)) or "x", safe=""),
                  template)


@given(data=st.data())
def test_random_requests_get_client_errors_never_server_errors(
        app: tuple[Any, Bench, TestClient], data: st.DataObject) -> None:
    asgi, bench, client = app
    method, template = data.draw(st.sampled_from(_routes(asgi)))
    path = _fill(template, data.draw)
    if data.draw(st.booleans()):
        path += "?" + data.draw(st.text(alphabet="abc=&%;0123456789", max_size=20))
    headers = {"origin": "http://testserver"}
    if data.draw(st.integers(0, 4)):  # mostly with the token, as the page sends it
        headers["authorization"] = f"Bearer {TOKEN}"
    body_kind = data.draw(st.sampled_from(["none", "json", "api", "bytes"]))
    content: bytes | None = None
    if body_kind == "json":
        content = json.dumps(data.draw(JSON)).encode()
    elif body_kind == "api":
        content = json.dumps(data.draw(API_LIKE), allow_nan=True).encode()
    elif body_kind == "bytes":
        content = data.draw(st.binary(max_size=200))
    if content is not None:
        headers["content-type"] = data.draw(st.sampled_from(
            ["application/json", "text/plain", "application/octet-stream"]))
    count("web requests")
    response = client.request(method, path, content=content, headers=headers)
    status = response.status_code
    assert status < 500, f"{method} {path} {content!r}: {status} {response.text[:200]}"
    if status >= 400 and response.headers.get("content-type", "").startswith(
            "application/json"):
        error = response.json().get("error")
        assert isinstance(error, str) and "\n" not in error, response.text
    # Whatever a request started is stopped, so the next case starts from rest.
    client.post("/api/job/stop", content=b"{}",
                headers={"authorization": f"Bearer {TOKEN}", "origin": "http://testserver",
                         "content-type": "application/json"})
    deadline = time.monotonic() + 60.0
    while bench.job is not None and not bench.job.finished:
        assert time.monotonic() < deadline, "a job started by the fuzz did not stop"
        time.sleep(0.05)

def test_the_fuzz_reaches_every_route(app: tuple[Any, Bench, TestClient]) -> None:
    asgi = app[0]
    paths = {p for _, p in _routes(asgi)}
    # The routes come from the app, so a new one is fuzzed the day it is added.
    assert {"/api/state", "/api/scan", "/api/sessions"} <= paths, paths
