"""The web UI's defences, through a real server on every interface (uvicorn on 0.0.0.0,
in a thread, on the simulator) and, for the limits, through the guard itself:

- no route answers a client without the token, from another machine (the machine's own
  non-loopback address) or from this one; the routes are read from the app, so a new
  route is covered the day it is added;
- a websocket from another origin is refused even with the token;
- no path or session name leaves the sessions folder (``..``, absolute paths,
  ``%2e%2e``, links out, link loops, NUL bytes);
- an oversized body is refused (413) unread, and a flood of requests is bounded (429 per
  client, 503 past the requests answered at once) while a scan started through the API
  finishes with the same points as an undisturbed one.

``test_http_api.py`` has the basics (a missing token, a foreign Origin, a 100 KiB body,
``/files`` with ``..``); this file covers every route and the cases around them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from starlette.routing import Mount, Route, WebSocketRoute
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

import scanner
from scanner.web.app import STATIC, guarded
from scanner.web.bench import Bench
from scanner.web.plugins import load_wizard
from scanner.web.security import (
    FLOOD_BURST,
    FLOOD_RATE,
    MAX_BODY,
    MAX_IN_FLIGHT,
    MAX_SOCKETS,
    RateLimiter,
    TokenGuard,
)

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
TOKEN = "security-token-0123456789abcdef"
BEARER = {"authorization": f"Bearer {TOKEN}"}
#: Steps of the scans of the flood test (320x240: a few seconds each).
SCAN_STEPS = 6


def non_loopback_address() -> str | None:
    """An IPv4 address of this machine that is not loopback (the route out's source;
    connecting a UDP socket sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.254", 9))
            address = probe.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") or address == "0.0.0.0" else address


@dataclass
class Served:
    """The guarded app of a simulated rig, served by uvicorn on 0.0.0.0."""

    guard: TokenGuard
    bench: Bench
    root: Path
    port: int
    #: Where a non-local client reaches it (this machine's non-loopback address).
    remote: str | None

    def url(self, host: str = "127.0.0.1") -> str:
        return f"http://{host}:{self.port}"

    def client(self, source: str = "127.0.0.1", host: str = "127.0.0.1",
               **headers: str) -> httpx.Client:
        """An HTTP client from ``source`` (any 127.x.y.z is this machine: a client
        address of its own, so a rate limit of one test does not reach another)."""
        transport = httpx.HTTPTransport(local_address=source)
        return httpx.Client(base_url=self.url(host), transport=transport, timeout=30.0,
                            headers=headers)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    root = tmp_path_factory.mktemp("security")
    rig = scanner.open_rig(scanner.SimulatorOptions(width=320, height=240))
    bench = Bench(rig, rig.exact_calibration(), calibration_path=None,
                  sessions_dir=root / "sessions", profile_path=root / "devices.json",
                  wizard=load_wizard())
    bench.sessions_dir.mkdir(parents=True, exist_ok=True)
    guard = guarded(bench, TOKEN)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("0.0.0.0", 0))
    # Listening already: requests wait in the backlog until the server runs, no polling.
    sock.listen(128)
    config = uvicorn.Config(guard, log_level="warning", access_log=False, ws="auto",
                            ws_max_size=64 * 1024, timeout_graceful_shutdown=5)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]},
                              name="uvicorn", daemon=True)
    thread.start()
    board = rig.controller
    try:
        yield Served(guard, bench, root, sock.getsockname()[1], non_loopback_address())
    finally:
        server.should_exit = True
        thread.join(timeout=60)
        sock.close()
    assert not thread.is_alive(), "the server did not stop"
    assert not board.is_open  # the app's shutdown closed the rig


def remote(served: Served) -> str:
    """This machine's non-loopback address; skipped without one, failed under CI."""
    if served.remote is None:
        reason = "this machine has no non-loopback IPv4 address to test a non-local client"
        if ON_CI:
            pytest.fail(f"{reason}; under CI=true nothing is skipped", pytrace=False)
        pytest.skip(reason)
    return served.remote


def raw_request(port: int, target: str, *, method: str = "GET", host: str = "127.0.0.1",
                source: str = "127.0.0.1", headers: dict[str, str] | None = None,
                body: bytes = b"") -> tuple[int, dict[str, str], bytes]:
    """One HTTP/1.1 request with ``target`` sent byte for byte (httpx would normalise
    ``..`` and ``%2e%2e`` away): (status, headers, body)."""
    with socket.create_connection((host, port), timeout=30,
                                  source_address=(source, 0)) as s:
        lines = [f"{method} {target} HTTP/1.1", f"Host: {host}:{port}", "Connection: close",
                 f"Content-Length: {len(body)}",
                 *(f"{k}: {v}" for k, v in (headers or {}).items())]
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return parse_response(data)


def parse_response(data: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, rest = data.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode("latin-1").split("\r\n")
    found = {k.strip().lower(): v.strip()
             for k, v in (line.split(":", 1) for line in header_lines)}
    return int(status_line.split()[1]), found, rest


@contextlib.contextmanager
def events(served: Served) -> Iterator[tuple[ClientConnection, str]]:
    """A page's event websocket (with the token and its own Origin); (it, client id)."""
    with connect(f"ws://127.0.0.1:{served.port}/ws/events", origin=served.url(),
                 additional_headers=BEARER, open_timeout=30) as ws:
        hello = json.loads(ws.recv(timeout=30))
        assert hello["type"] == "hello"
        yield ws, hello["client"]


def wait_finished(ws: ClientConnection, timeout_s: float = 60.0) -> dict[str, Any]:
    """The ``finished`` message's job."""
    deadline = time.monotonic() + timeout_s
    while True:
        message = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(message, str):
            doc = json.loads(message)
            if doc["type"] == "finished":
                return doc["job"]
            assert doc["type"] != "failed", doc


def refused_websocket(served: Served, path: str, *, origin: str | None,
                      headers: dict[str, str] | None = None, query: str = "") -> Any:
    """Open ``path``; it must be refused in the handshake.  The refusal's response."""
    with pytest.raises(InvalidStatus) as refused, connect(
            f"ws://127.0.0.1:{served.port}{path}{query}", origin=origin,
            additional_headers=headers or {}, open_timeout=30):
        pass
    return refused.value.response


# -- every route needs the token ------------------------------------------------------

SAMPLE = {"str": "x", "path": "x/y.txt", "int": "1", "float": "1.0", "uuid":
          "00000000-0000-0000-0000-000000000000"}


def http_routes(served: Served) -> list[tuple[str, str]]:
    """(method, path) of every HTTP route of the app, path parameters filled in, and one
    file under every mount; fails on a kind of route it does not know."""
    out: list[tuple[str, str]] = []
    for route in served.guard.app.routes:
        if isinstance(route, Route):
            path = route.path_format
            for name in route.param_convertors:
                kind = re.search(rf"{{{name}(?::(\w+))?}}", route.path)
                assert kind is not None, route.path
                path = path.replace(f"{{{name}}}", SAMPLE[kind.group(1) or "str"])
            out += [(m, path) for m in sorted(route.methods or ["GET"])]
        elif isinstance(route, Mount):
            first = sorted(p.name for p in STATIC.iterdir() if p.is_file())[0]
            out += [("GET", f"{route.path}/{first}"), ("GET", f"{route.path}/")]
        elif not isinstance(route, WebSocketRoute):
            pytest.fail(f"route {route!r}: a kind this test does not know; add it here")
    return out


def websocket_routes(served: Served) -> list[str]:
    return [r.path for r in served.guard.app.routes if isinstance(r, WebSocketRoute)]


def test_routes_are_found(served: Served) -> None:
    """The enumeration itself: every route of API.md is in it (so the tests below cannot
    pass by finding nothing)."""
    paths = {p for _, p in http_routes(served)}
    assert {"/", "/api/state", "/api/scan", "/api/sessions/x/resume", "/files/x/y.txt",
            "/api/job/x"} <= paths
    assert ("POST", "/api/lasers") in http_routes(served)
    assert set(websocket_routes(served)) == {"/ws/events", "/ws/camera"}
    api = (Path(scanner.__file__).parent / "web" / "API.md").read_text()
    documented = set(re.findall(r"(?:GET|POST) `(/[^`]*)`", api))
    regexes = [r.path_regex for r in served.guard.app.routes if isinstance(r, Route)]
    for path in documented:
        example = re.sub(r"{\w+}", "x", path)
        assert any(rx.match(example) for rx in regexes), f"{path} (API.md): not a route"


@pytest.mark.parametrize("where", ["non-local", "loopback"])
def test_every_route_refuses_a_client_without_the_token(served: Served, where: str) -> None:
    host = remote(served) if where == "non-local" else "127.0.0.1"
    source = host if where == "non-local" else "127.0.0.2"
    bench = served.bench
    before = (bench.live_state(), bench.job, bench.holder)
    wrong = "x" * len(TOKEN)
    variants: list[dict[str, str]] = [
        {"authorization": f"Bearer {wrong}"}, {"cookie": f"triscan_token={wrong}"},
        {"authorization": f"Basic {TOKEN}"}, {"cookie": "triscan_token"}]
    with served.client(source, host) as client:
        seen = []
        for method, path in http_routes(served):
            body = b'{"on": true, "name": "left", "by_deg": 90}' if method == "POST" else b""
            r = client.request(method, path, content=body,
                               headers={"x-triscan-client": "c1",
                                        "content-type": "application/json"})
            assert r.status_code == 401, f"{method} {path} from {where}: {r.status_code}"
            if method != "HEAD":
                assert "token" in r.json()["error"], f"{method} {path}"
            seen.append(path)
        for path in sorted(set(seen)):
            for i, headers in enumerate(variants):
                query = f"?token={wrong}" if i == 0 else ""
                r = client.request("OPTIONS" if i == 3 else "GET", path + query,
                                   headers=headers)
                assert r.status_code == 401, f"{path} {headers} from {where}"
        # A client from there with the token is served: the token, not the address, lets
        # a client in (--host 0.0.0.0 is for using the UI from another machine).
        assert client.get("/api/state", headers=BEARER).status_code == 200
    for path in websocket_routes(served):
        for headers, query in [({}, ""), ({"authorization": f"Bearer {wrong}"}, ""),
                               ({}, f"?token={wrong}")]:
            with pytest.raises(InvalidStatus) as refused, connect(
                    f"ws://{host}:{served.port}{path}{query}", origin=f"http://{host}:"
                    f"{served.port}", additional_headers=headers, open_timeout=30):
                pass
            response = refused.value.response
            assert response.status_code == 403, path
            assert "token" in json.loads(response.body)["error"]
    # Nothing the refused requests asked for was done.
    assert (bench.live_state(), bench.job, bench.holder) == before
    assert not (served.root / "devices.json").exists()


# -- websockets from another origin ---------------------------------------------------


def test_cross_origin_websocket_is_refused_even_with_the_token(served: Served) -> None:
    own = served.url()
    port = served.port
    foreign = ["http://evil.example", f"http://127.0.0.1:{port + 1}",
               f"https://127.0.0.1:{port}", f"http://127.0.0.1:{port}.evil.example",
               f"http://evil.example@127.0.0.1:{port}", "null", "file://", None]
    for path in websocket_routes(served):
        for origin in foreign:
            response = refused_websocket(served, path, origin=origin, headers=BEARER)
            assert response.status_code == 403, (path, origin)
            assert "origin" in json.loads(response.body)["error"], (path, origin)
        # The token by query or cookie does not make another origin acceptable either.
        for headers, query in [({}, f"?token={TOKEN}"),
                               ({"cookie": f"triscan_token={TOKEN}"}, "")]:
            response = refused_websocket(served, path, origin="http://evil.example",
                                         headers=headers, query=query)
            assert response.status_code == 403
        with connect(f"ws://127.0.0.1:{port}{path}", origin=own,
                     additional_headers=BEARER, open_timeout=30) as ws:
            # The page's own origin with the token is let in (both routes send at once).
            assert ws.recv(timeout=30)


# -- paths ----------------------------------------------------------------------------


@pytest.fixture
def traps(served: Served) -> Iterator[dict[str, Path]]:
    """Files and links around the sessions folder (removed after the test: a link loop in
    the folder breaks ``GET /api/sessions``, see ``test_sessions_list_survives_links``)."""
    root, sessions = served.root, served.bench.sessions_dir
    secret = root / "secret.txt"
    secret.write_text("SECRET outside the sessions folder")
    (sessions / "inside.txt").write_text("fine")
    (sessions / "alias.txt").symlink_to(sessions / "inside.txt")  # a link inside: served
    (sessions / "out.txt").symlink_to(secret)
    (sessions / "outdir").symlink_to(root)
    (sessions / "loop").symlink_to("loop")
    outside = root / "elsewhere"
    outside.mkdir()
    (outside / "session.json").write_text("{}")
    (sessions / "linked").symlink_to(outside)  # a "session" that is a link out
    (sessions / "dangling").symlink_to(root / "not-yet")
    yield {"secret": secret, "outside": outside}
    for name in ("inside.txt", "alias.txt", "out.txt", "outdir", "loop", "linked",
                 "dangling"):
        (sessions / name).unlink()
    (outside / "session.json").unlink()
    outside.rmdir()
    secret.unlink()


FILES_ESCAPES = [
    "/files/../secret.txt", "/files/../../etc/passwd", "/files/..%2fsecret.txt",
    "/files/%2e%2e/secret.txt", "/files/%2E%2E%2Fsecret.txt", "/files/.%2e/secret.txt",
    "/files/x/../../secret.txt", "/files//etc/passwd", "/files/%2fetc%2fpasswd",
    "/files/out.txt", "/files/outdir/secret.txt",
    "/files/loop", "/files/loop/x", "/files/a%00b", "/files/inside.txt%00.png",
    "/files/%00", "/files/..%5csecret.txt", "/files/%252e%252e/secret.txt",
    "/static/../security.py", "/static/%2e%2e/security.py", "/static/..%2fsecurity.py",
    "/static/%2e%2e/%2e%2e/web/security.py",
]


def test_files_never_leave_the_sessions_folder(served: Served, traps: dict[str, Path]
                                               ) -> None:
    secret = traps["secret"]
    for target in [*FILES_ESCAPES, f"/files/{secret}", f"/files/{secret.as_posix()[1:]}"]:
        status, _, body = raw_request(served.port, target, source="127.0.0.3",
                                      headers=BEARER)
        assert status in (400, 403, 404), f"{target}: {status} {body[:200]!r}"
        assert b"SECRET" not in body and b"root:" not in body and b"TokenGuard" not in body
        assert "error" in json.loads(body), target  # JSON, never a traceback page
    # What the server found wrong, said: these are refused as escapes, not as missing.
    for target, words in [("/files/out.txt", "link out"), ("/files/loop", "broken link"),
                          ("/files/a%00b", "NUL"), ("/files/outdir/secret.txt", "link out"),
                          (f"/files/{secret}", "absolute")]:
        status, _, body = raw_request(served.port, target, source="127.0.0.3",
                                      headers=BEARER)
        assert status == 403 and words in json.loads(body)["error"], (target, body)
    for target in ("/files/inside.txt", "/files/alias.txt"):
        status, _, body = raw_request(served.port, target, source="127.0.0.3",
                                      headers=BEARER)
        assert (status, body) == (200, b"fine"), target


def test_session_names_never_leave_the_sessions_folder(served: Served,
                                                       traps: dict[str, Path]) -> None:
    bench = served.bench
    before = sorted(p.name for p in served.root.iterdir())
    with events(served) as (_ws, cid):
        h = {**BEARER, "x-triscan-client": cid}
        names = ["..", ".", "%2e%2e", ".%2e", "..%2f..%2fetc", "%2Ftmp", "%00", "a%00b",
                 "linked", "dangling", "loop", "a%0a", "%2e%2e%5c%2e%2e"]
        for action in ("resume", "reconstruct"):
            for name in names:
                status, _, body = raw_request(served.port, f"/api/sessions/{name}/{action}",
                                              method="POST", source="127.0.0.3", headers=h)
                assert status in (400, 403, 404), f"{action} {name}: {status} {body!r}"
                assert "error" in json.loads(body)
            for name, status in [("linked", 403), ("loop", 403)]:
                r = httpx.post(f"{served.url()}/api/sessions/{name}/{action}", headers=h)
                assert r.status_code == status and "sessions folder" in r.json()["error"]
        with served.client("127.0.0.3", **h) as client:
            for name in ["../x", "/tmp/x", str(traps["outside"]), "a\x00b", "nl\n", "a/b",
                         "linked", "dangling", "loop", "..", " x"]:
                r = client.post("/api/scan", json={"steps": 2, "session": name})
                assert r.status_code in (400, 403), f"{name!r}: {r.text}"
                assert "session" in r.json()["error"], name
            for name in ("dangling", "linked"):
                r = client.post("/api/scan", json={"steps": 2, "session": name})
                assert r.status_code == 403 and "link out" in r.json()["error"]
    assert bench.job is None  # not one of them started anything
    assert sorted(p.name for p in served.root.iterdir()) == before
    assert sorted(p.name for p in traps["outside"].iterdir()) == ["session.json"]
    assert not (served.root / "not-yet").exists()


# -- bodies ---------------------------------------------------------------------------


def test_an_oversized_body_is_refused_unread(served: Served) -> None:
    with events(served) as (_ws, cid):
        h = f"Authorization: Bearer {TOKEN}\r\nX-Triscan-Client: {cid}\r\n"
        # A gigabyte announced: answered before a byte of it is sent.
        with socket.create_connection(("127.0.0.1", served.port), timeout=30) as s:
            s.sendall(f"POST /api/lasers HTTP/1.1\r\nHost: 127.0.0.1\r\n{h}"
                      f"Content-Length: {1 << 30}\r\n\r\n".encode())
            status, _, body = read_response(s)
        assert status == 413 and "64 KiB" in json.loads(body)["error"]
        # Chunked, no length: refused once past 64 KiB, long before all of it is sent.
        limit = 64 << 20
        with socket.create_connection(("127.0.0.1", served.port), timeout=30) as s:
            s.sendall(f"POST /api/lasers HTTP/1.1\r\nHost: 127.0.0.1\r\n{h}"
                      "Transfer-Encoding: chunked\r\n\r\n".encode())
            chunk = b"4000\r\n" + b"x" * 0x4000 + b"\r\n"
            sent = 0
            with contextlib.suppress(ConnectionError):
                while sent < limit and not select.select([s], [], [], 0)[0]:
                    s.sendall(chunk)
                    sent += 0x4000
            status, _, body = read_response(s)
        assert status == 413 and "64 KiB" in json.loads(body)["error"]
        assert sent < limit // 4, f"{sent} bytes sent before the server answered"
        # The server goes on as before.
        r = httpx.post(f"{served.url()}/api/lasers", json={"name": "left", "on": False},
                       headers={**BEARER, "x-triscan-client": cid})
        assert r.status_code == 200, r.text


def read_response(s: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """One response, read to the end of its body: the server may keep the connection
    (draining the body it refused), so not to EOF."""
    data = b""
    with contextlib.suppress(ConnectionError):
        while b"\r\n\r\n" not in data or len(data.partition(b"\r\n\r\n")[2]) < int(
                parse_response(data)[1].get("content-length", 0)):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return parse_response(data)


# -- the guard's limits, on an app of its own -----------------------------------------


class Hold:
    """A stand-in app whose requests wait for ``release``; ``entered`` is set once
    ``expect`` of them are inside."""

    def __init__(self, expect: int) -> None:
        self.expect = expect
        self.inside = 0
        self.entered = asyncio.Event()
        self.release = asyncio.Event()
        self.bodies: list[bytes] = []

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            self.bodies.append((await receive())["body"])
        self.inside += 1
        if self.inside >= self.expect:
            self.entered.set()
        await self.release.wait()
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1000})
            return
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})


def http_scope(client: str = "203.0.113.9", method: str = "GET",
               headers: list[tuple[bytes, bytes]] = ()) -> dict[str, Any]:
    return {"type": "http", "method": method, "path": "/api/state", "query_string": b"",
            "client": (client, 5000), "headers": [(b"authorization",
                                                  f"Bearer {TOKEN}".encode()), *headers]}


async def call(guard: TokenGuard, scope: dict[str, Any],
               chunks: Iterator[bytes] | None = None) -> tuple[int, dict[str, str], bytes, int]:
    """Run one request through ``guard``: (status, headers, body, body chunks it pulled)."""
    chunks = chunks if chunks is not None else iter(())
    sent: list[dict[str, Any]] = []
    pulled = 0

    ended = False

    async def receive() -> dict[str, Any]:
        nonlocal pulled, ended
        chunk = next(chunks, None)
        if chunk is None:
            if ended:
                await asyncio.Event().wait()  # a client that stays: no disconnect
            ended = True
            pulled += 1
            return {"type": "http.request", "body": b"", "more_body": False}
        pulled += 1
        return {"type": "http.request", "body": chunk, "more_body": True}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await guard(scope, receive, send)
    start = next(m for m in sent if m["type"].endswith("response.start"))
    body = b"".join(m.get("body", b"") for m in sent if m["type"].endswith("response.body"))
    return (start["status"], {k.decode(): v.decode() for k, v in start["headers"]}, body,
            pulled)


def test_a_streamed_body_is_not_read_past_the_limit() -> None:
    app = Hold(1)
    app.release.set()
    guard = TokenGuard(app, TOKEN)
    endless = iter(lambda: b"x" * 4096, None)  # a client that would send for ever
    status, _, body, pulled = asyncio.run(call(guard, http_scope(method="POST"), endless))
    assert status == 413 and json.loads(body)["error"] == "request body over 64 KiB"
    assert pulled == MAX_BODY // 4096 + 1  # read up to the limit, then not a chunk more
    assert app.bodies == []  # the app never saw it
    # A body at the limit passes whole, in one message.
    status, _, _, _ = asyncio.run(call(guard, http_scope(method="POST"),
                                       iter([b"y" * (MAX_BODY - 1), b"y"])))
    assert status == 200 and app.bodies == [b"y" * MAX_BODY]


def test_a_flood_from_one_client_is_rate_limited_and_others_are_not() -> None:
    now = [1000.0]
    app = Hold(1)
    app.release.set()
    guard = TokenGuard(app, TOKEN, limiter=RateLimiter(clock=lambda: now[0]))

    async def flood() -> None:
        statuses = [(await call(guard, http_scope("198.51.100.1")))[0]
                    for _ in range(FLOOD_BURST + 50)]
        assert statuses == [200] * FLOOD_BURST + [429] * 50
        status, headers, body, _ = await call(guard, http_scope("198.51.100.1"))
        error = json.loads(body)["error"]
        assert status == 429 and "too many requests from 198.51.100.1" in error
        assert int(headers["retry-after"]) >= 1
        # Another client is served meanwhile.
        assert (await call(guard, http_scope("198.51.100.2")))[0] == 200
        # A second later the flooding client has FLOOD_RATE requests again, not more.
        now[0] += 1.0
        again = [(await call(guard, http_scope("198.51.100.1")))[0]
                 for _ in range(int(FLOOD_RATE) + 5)]
        assert again.count(200) == int(FLOOD_RATE)

    asyncio.run(flood())
    # Refused before anything else: the app saw the allowed requests only.
    assert len(app.bodies) == FLOOD_BURST + 1 + int(FLOOD_RATE)


def test_requests_and_websockets_at_once_are_bounded() -> None:
    async def run() -> None:
        app = Hold(MAX_IN_FLIGHT)
        guard = TokenGuard(app, TOKEN)
        held = [asyncio.create_task(call(guard, http_scope(f"198.51.100.{i}")))
                for i in range(MAX_IN_FLIGHT)]
        await asyncio.wait_for(app.entered.wait(), 10)
        status, headers, body, _ = await call(guard, http_scope("198.51.100.200"))
        assert status == 503 and "server busy" in json.loads(body)["error"]
        assert headers["retry-after"] == "1"
        app.release.set()
        assert [r[0] for r in await asyncio.gather(*held)] == [200] * MAX_IN_FLIGHT
        assert (await call(guard, http_scope("198.51.100.200")))[0] == 200
        assert guard.in_flight == 0

        sockets = Hold(MAX_SOCKETS)
        guard = TokenGuard(sockets, TOKEN)
        ws = {"type": "websocket", "path": "/ws/events", "query_string": b"",
              "scheme": "ws", "extensions": {"websocket.http.response": {}},
              "headers": [(b"host", b"127.0.0.1:8000"),
                          (b"origin", b"http://127.0.0.1:8000"),
                          (b"authorization", f"Bearer {TOKEN}".encode())]}
        opened = [asyncio.create_task(call_ws(guard, {**ws, "client": (f"10.0.0.{i}", 1)}))
                  for i in range(MAX_SOCKETS)]
        await asyncio.wait_for(sockets.entered.wait(), 10)
        refused = await call_ws(guard, {**ws, "client": ("10.0.1.1", 1)})
        assert refused["status"] == 503 and "websockets open" in refused["error"]
        sockets.release.set()
        await asyncio.gather(*opened)
        assert guard.sockets == 0

    asyncio.run(run())


async def call_ws(guard: TokenGuard, scope: dict[str, Any]) -> dict[str, Any]:
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "websocket.connect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await guard(scope, receive, send)
    if sent and sent[0]["type"] == "websocket.http.response.start":
        return {"status": sent[0]["status"], "error": json.loads(sent[1]["body"])["error"]}
    return {"status": None, "messages": sent}


# -- a flood while a scan runs --------------------------------------------------------

#: Another process that floods the server (its own interpreter, so the flood is not held
#: back by the server's): requests from 127.0.0.9 on 6 connections at once, mixed, until
#: told "stop" on stdin and a 429 was seen (or 30 s more); "report" prints the counts.
FLOODER = r"""
import collections, json, sys, threading, time
import httpx
base, token, big = sys.argv[1], sys.argv[2], int(sys.argv[3])
auth = {"authorization": "Bearer " + token}
foreign = {**auth, "x-triscan-client": "c999"}
plan = [("GET", "/api/state", auth, None), ("GET", "/", {}, None),
        ("GET", "/api/camera/controls", {}, None),
        ("POST", "/api/job/stop", foreign, b"{}"),
        ("POST", "/api/scan", foreign, b" " * big),
        ("GET", "/api/sessions", auth, None), ("POST", "/api/lasers", {}, b"{}"),
        ("GET", "/files/undisturbed/scan.ply", auth, None)]
counts, lock, stop = collections.Counter(), threading.Lock(), threading.Event()

def work(k):
    transport = httpx.HTTPTransport(local_address="127.0.0.9")
    with httpx.Client(base_url=base, timeout=30, transport=transport) as client:
        i = k
        while not (stop.is_set() and counts[429]):
            method, path, headers, body = plan[i % len(plan)]
            i += 1
            status = client.request(method, path, headers=headers, content=body).status_code
            with lock:
                counts[status] += 1

threads = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(6)]
for t in threads:
    t.start()
for line in sys.stdin:
    if line.strip() == "report":
        with lock:
            print(json.dumps(counts), flush=True)
    else:
        break
stop.set()
end = time.monotonic() + 30
for t in threads:
    t.join(timeout=max(0.0, end - time.monotonic()))
print(json.dumps(counts), flush=True)
"""


def test_a_flood_does_not_disturb_a_running_scan(served: Served) -> None:
    with events(served) as (ws, cid):
        page = {**BEARER, "x-triscan-client": cid}
        r = httpx.post(f"{served.url()}/api/scan", headers=page, timeout=30,
                       json={"steps": SCAN_STEPS, "session": "undisturbed"})
        assert r.status_code == 200, r.text
        reference = wait_finished(ws)
        assert reference["result"]["complete"] and reference["points"] > 500

        r = httpx.post(f"{served.url()}/api/scan", headers=page, timeout=30,
                       json={"steps": SCAN_STEPS, "session": "flooded"})
        assert r.status_code == 200, r.text
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOODER, served.url(), TOKEN, str(MAX_BODY + 1)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            # Meanwhile another client is answered at once.
            start = time.monotonic()
            with served.client("127.0.0.10") as other:
                assert other.get("/api/state", headers=BEARER).status_code == 200
            assert time.monotonic() - start < 5.0
            flooded = wait_finished(ws)
            assert flooder.stdin is not None and flooder.stdout is not None
            flooder.stdin.write("report\n")
            flooder.stdin.flush()
            during = sum(json.loads(flooder.stdout.readline()).values())
            out, err = flooder.communicate("stop\n", timeout=60)
        finally:
            if flooder.poll() is None:
                flooder.kill()
                flooder.wait()
    assert flooder.returncode == 0, err
    statuses = {int(k): v for k, v in json.loads(out.splitlines()[-1]).items()}
    assert during > 50, f"only {during} requests during the scan: no flood"
    assert set(statuses) <= {200, 401, 409, 413, 429, 503}, statuses  # never a 5xx crash
    assert statuses.get(429, 0) > 0, statuses  # bounded: the client was slowed down
    assert flooded["error"] is None and flooded["result"]["complete"], flooded
    assert flooded["done"] == SCAN_STEPS
    assert flooded["points"] == reference["points"]
    assert served.guard.in_flight == 0


def test_sessions_list_survives_links(served: Served) -> None:
    link = served.bench.sessions_dir / "gone"
    link.symlink_to(served.root / "gone-target")
    try:
        r = httpx.get(f"{served.url()}/api/sessions", headers=BEARER, timeout=30)
    finally:
        link.unlink()
    assert r.status_code == 200, r.text
