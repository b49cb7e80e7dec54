"""The web UI's ASGI app: the page, its assets, the JSON API and the two websockets.

See ``API.md`` beside this module for every route and message.  Handlers are
thin: they parse and check the request, call the :class:`~scanner.web.bench.Bench`
in a worker thread (devices block) and answer JSON; every failure is a JSON
``{"error": ...}`` line with a 4xx/5xx status, never a traceback page.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import logging
import re
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from scanner.errors import InputError, TriscanError
from scanner.web.bench import Bench, ControlError
from scanner.web.scans import NAME_RE
from scanner.web.security import OutsideError, RateLimiter, TokenGuard, contained

log = logging.getLogger(__name__)

__all__ = ["STATIC", "create_app"]

STATIC = Path(__file__).with_name("static")
CLIENT_HEADER = "x-triscan-client"


def _csp() -> str:
    """The page's Content-Security-Policy: its own assets only, and the one inline script
    (the import map) by its hash."""
    hashes = []
    index = STATIC / "index.html"
    if index.is_file():
        for body in re.findall(r"<script[^>]*>(.*?)</script>", index.read_text(), re.S):
            if body.strip():
                digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
                hashes.append(f"'sha256-{digest}'")
    return ("default-src 'self'; script-src 'self' " + " ".join(hashes)
            + "; img-src 'self' blob: data:; connect-src 'self'; style-src 'self'; "
              "object-src 'none'; base-uri 'none'; frame-ancestors 'none'")


def error(status: int, message: str) -> JSONResponse:
    """The one form every error takes."""
    return JSONResponse({"error": message}, status_code=status,
                        headers={"cache-control": "no-store"})


async def _body(request: Request) -> dict[str, Any]:
    raw = await request.body()
    if not raw.strip():
        return {}
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"request body is not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise InputError("request body must be a JSON object")
    return doc


def create_app(bench: Bench) -> Starlette:
    """The app serving ``bench`` (its token guard is added by :func:`guarded`).

    Parameters
    ----------
    bench : Bench
        The rig and its state; started with the app's event loop at startup and
        closed at shutdown (lasers off).
    """
    def control(handler: Callable[[Request, dict[str, Any]], Any]) -> Callable:
        """A POST that changes something: the page must hold the control lock."""
        async def endpoint(request: Request) -> Response:
            body = await _body(request)
            bench.check_control(request.headers.get(CLIENT_HEADER))
            result = await asyncio.to_thread(handler, request, body)
            return JSONResponse(result)
        return endpoint

    def read(handler: Callable[[], Any]) -> Callable:
        async def endpoint(request: Request) -> Response:
            return JSONResponse(await asyncio.to_thread(handler))
        return endpoint

    async def index(request: Request) -> Response:
        page = STATIC / "index.html"
        if not page.is_file():
            return error(500, "the UI's page is missing from this installation")
        return FileResponse(page, headers={"cache-control": "no-store"})

    async def files(request: Request) -> Response:
        rel = request.path_params["path"]
        target = contained(bench.sessions_dir, rel)
        if not target.is_file():
            return error(404, f"{rel}: no such file in the sessions folder")
        return FileResponse(target)

    def number(body: dict[str, Any], key: str) -> float | None:
        value = body.get(key)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"{key}: a number of degrees, got {value!r}")
        return float(value)

    def session(name: Any) -> Any:
        """A session name from a request, checked before the bench uses it: one line
        (``$`` of NAME_RE also takes a trailing newline) and no link out of the folder."""
        if isinstance(name, str):
            if not NAME_RE.fullmatch(name):
                raise InputError(f"session: {name!r} is not a session name (letters, "
                                 "digits, '.', '_', '-'; at most 80)")
            contained(bench.sessions_dir, name, "session")
        return name

    def scan(body: dict[str, Any]) -> Any:
        if body.get("session") not in (None, ""):
            session(body["session"])
        return bench.start_scan(body)

    async def take_control(request: Request) -> Response:
        await _body(request)
        return JSONResponse(bench.take_control(request.headers.get(CLIENT_HEADER, "")))

    routes = [
        Route("/", index),
        Route("/api/state", read(bench.state)),
        Route("/api/camera/controls", read(lambda: {"controls": bench.controls()})),
        Route("/api/camera/controls", control(lambda r, b: bench.set_controls(b.get("values"))),
              methods=["POST"]),
        Route("/api/lasers", control(lambda r, b: bench.set_laser(b.get("name"), b.get("on"))),
              methods=["POST"]),
        Route("/api/table", control(lambda r, b: bench.move_table(number(b, "by_deg"),
                                                                  number(b, "to_deg"))),
              methods=["POST"]),
        Route("/api/live", control(lambda r, b: bench.set_live(b)), methods=["POST"]),
        Route("/api/profile", control(lambda r, b: bench.save_profile()), methods=["POST"]),
        Route("/api/control", take_control, methods=["POST"]),
        Route("/api/scan", control(lambda r, b: scan(b)), methods=["POST"]),
        Route("/api/job/{action:str}",
              control(lambda r, b: bench.job_action(r.path_params["action"])),
              methods=["POST"]),
        Route("/api/calibrate", control(lambda r, b: bench.start_calibration(b)),
              methods=["POST"]),
        Route("/api/calibrate/capture", control(lambda r, b: bench.capture()),
              methods=["POST"]),
        Route("/api/sessions", read(lambda: {"sessions": bench.sessions()})),
        Route("/api/sessions/{name:str}/resume",
              control(lambda r, b: bench.resume(session(r.path_params["name"]))),
              methods=["POST"]),
        Route("/api/sessions/{name:str}/reconstruct",
              control(lambda r, b: bench.reconstruct(session(r.path_params["name"]))),
              methods=["POST"]),
        Route("/files/{path:path}", files),
        WebSocketRoute("/ws/events", lambda ws: _events(bench, ws)),
        WebSocketRoute("/ws/camera", lambda ws: _camera(bench, ws)),
        Mount("/static", StaticFiles(directory=STATIC, check_dir=False), name="static"),
    ]

    async def triscan_error(request: Request, exc: Exception) -> Response:
        status = 409 if isinstance(exc, ControlError) else 403 if isinstance(
            exc, OutsideError) else 400
        return error(status, str(exc))

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        words = {404: f"{request.url.path}: no such page or API",
                 405: f"{request.method} {request.url.path}: method not allowed"}
        return error(exc.status_code, words.get(exc.status_code, str(exc.detail)))

    async def crash(request: Request, exc: Exception) -> Response:
        log.exception("%s %s failed", request.method, request.url.path)
        return error(500, f"internal error: {type(exc).__name__}: {exc}")

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        bench.start(asyncio.get_running_loop())
        try:
            yield
        finally:
            await asyncio.to_thread(bench.close)

    app = Starlette(routes=routes, lifespan=lifespan, exception_handlers={
        TriscanError: triscan_error, HTTPException: http_error, Exception: crash})

    return app


def guarded(bench: Bench, token: str, *, limiter: RateLimiter | None = None) -> TokenGuard:
    """The app behind its token guard, with the page's security headers: what the server
    runs.

    Parameters
    ----------
    bench : Bench
    token : str
    limiter : RateLimiter or None
        Requests per client address (default: the limits of :mod:`scanner.web.security`).
    """
    headers = {"content-security-policy": _csp(), "x-content-type-options": "nosniff",
               "referrer-policy": "no-referrer", "x-frame-options": "DENY"}
    return TokenGuard(create_app(bench), token, headers=headers, limiter=limiter)


async def _pump(ws: WebSocket, queue: asyncio.Queue[str | bytes]) -> None:
    while True:
        message = await queue.get()
        if isinstance(message, bytes):
            await ws.send_bytes(message)
        else:
            await ws.send_text(message)


async def _drain(ws: WebSocket, on_text: Callable[[str], None] | None = None) -> None:
    """Read until the page goes away."""
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            return
        text = message.get("text")
        if text is not None and on_text is not None:
            on_text(text)


async def _events(bench: Bench, ws: WebSocket) -> None:
    await ws.accept()
    try:
        cid, queue, first = bench.connect()
    except TriscanError as exc:
        await ws.send_text(json.dumps({"type": "failed", "error": str(exc)}))
        await ws.close(1011)
        return
    try:
        for message in first:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)
        tasks = [asyncio.create_task(_pump(ws, queue)), asyncio.create_task(_drain(ws))]
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in done:
            exc = task.exception()
            if exc is not None and not isinstance(exc, WebSocketDisconnect | RuntimeError):
                log.warning("events websocket: %s", exc)
    except WebSocketDisconnect:
        pass
    finally:
        bench.disconnect(cid)


async def _camera(bench: Bench, ws: WebSocket) -> None:
    await ws.accept()
    live = bench.live
    wake = asyncio.Event()
    credits = 2  # frames in flight: a slow page gets fewer frames, never a backlog

    def on_text(text: str) -> None:
        nonlocal credits
        if text == "next":
            credits = min(credits + 1, 2)
            wake.set()

    bench.camera_waiters.add(wake)
    live.viewers += 1
    reader = asyncio.create_task(_drain(ws, on_text))
    try:
        # The frame in store is sent at once only if it is recent (a live view paused for
        # want of watchers keeps an old one); else the next one captured goes first.
        sent = -1 if time.time() - live.frame_time < 2.0 else live.seq
        wake.set()
        while not reader.done():
            waiter = asyncio.create_task(wake.wait())
            await asyncio.wait([waiter, reader], return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            wake.clear()
            frame, seq = live.frame, live.seq
            if frame is not None and seq != sent and credits > 0:
                await ws.send_bytes(frame)
                sent = seq
                credits -= 1
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        live.viewers -= 1
        bench.camera_waiters.discard(wake)
