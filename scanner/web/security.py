"""Who may use the web UI, and how much: the token, its cookie, the websocket Origin,
bounded bodies, bounded request rates and paths that stay in the sessions folder.

The server prints its URL with a token; the first request with ``?token=``
gets an HttpOnly, SameSite=Strict cookie, and every later request (pages,
API, websockets) must carry it (or ``Authorization: Bearer``), from this
machine or from another one alike.  A websocket must also come from a page of
this server (its ``Origin``), so another site open in the same browser cannot
drive the scanner.  A client that floods the server is answered 429 (per client
address) or 503 (too many requests at once) before any work is done for it, so
a running scan, which has its own thread, is not held up.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import secrets
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, MutableMapping
from http.cookies import SimpleCookie
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import parse_qsl, urlencode

from scanner.errors import InputError

__all__ = ["COOKIE", "FLOOD_BURST", "FLOOD_RATE", "MAX_BODY", "MAX_IN_FLIGHT", "MAX_SOCKETS",
           "OutsideError", "RateLimiter", "TokenGuard", "contained", "is_loopback",
           "new_token"]

COOKIE = "triscan_token"
#: Largest request body, bytes (every API body is a small JSON object).
MAX_BODY = 64 * 1024
#: Requests one client address may send in a burst, then per second.  A page loads about
#: twenty files and then sends a few requests a second; a script looping on the API is
#: slowed to this rate instead of taking the server's threads from the page and the scan.
FLOOD_BURST = 120
FLOOD_RATE = 60.0
#: HTTP requests being answered at once, all clients together: each may hold one of the
#: few worker threads, so more are refused at once (503) rather than queued without end.
MAX_IN_FLIGHT = 32
#: Websockets open at once (a page holds two; each has a queue the server fills).
MAX_SOCKETS = 32

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class OutsideError(InputError):
    """A path or session name that would leave the sessions folder (HTTP 403)."""


def new_token() -> str:
    """A fresh random token (URL-safe)."""
    return secrets.token_urlsafe(24)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def contained(root: Path, rel: str, what: str = "path") -> Path:
    """``root / rel`` with every link resolved, if it stays inside ``root``.

    Parameters
    ----------
    root : Path
        The folder (the sessions folder); itself may be a link.
    rel : str
        A relative path from a request (already URL-decoded).
    what : str
        How the message names ``rel`` ("path", "session").

    Returns
    -------
    Path
        The resolved path (it need not exist).

    Raises
    ------
    OutsideError
        For a NUL byte, an absolute path, a ``..`` part, a link loop, or a link that
        leads out of ``root``; the message says which.
    """
    if "\x00" in rel:
        raise OutsideError(f"{what} {rel!r}: has a NUL byte")
    parts = PurePosixPath(rel)
    if parts.is_absolute() or ".." in parts.parts:
        raise OutsideError(f"{what} {rel!r}: outside the sessions folder (an absolute path "
                           "or '..')")
    base = root.resolve()
    try:
        target = (base / rel).resolve()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a link loop (Python < 3.13)
        raise OutsideError(f"{what} {rel!r}: a broken link in the sessions folder "
                           f"({type(exc).__name__})") from None
    if not target.is_relative_to(base):
        raise OutsideError(f"{what} {rel!r}: a link out of the sessions folder")
    return target


class RateLimiter:
    """A token bucket per client address: ``burst`` requests at once, then ``rate`` a
    second.

    Parameters
    ----------
    burst : int
    rate : float
        Requests a second a bucket refills by.
    clock : callable
        Seconds, monotonic (tests pass their own).
    clients : int
        Buckets kept (the least recently used go first, so the table stays bounded).
    """

    def __init__(self, burst: int = FLOOD_BURST, rate: float = FLOOD_RATE, *,
                 clock: Callable[[], float] = time.monotonic, clients: int = 4096) -> None:
        self.burst = burst
        self.rate = rate
        self.clock = clock
        self.clients = clients
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def take(self, who: str) -> float:
        """One request of ``who``: 0.0 if allowed, else the seconds until one would be."""
        now = self.clock()
        level, then = self._buckets.pop(who, (float(self.burst), now))
        level = min(float(self.burst), level + (now - then) * self.rate)
        wait = 0.0
        if level >= 1.0:
            level -= 1.0
        else:
            wait = (1.0 - level) / self.rate
        self._buckets[who] = (level, now)
        while len(self._buckets) > self.clients:
            self._buckets.popitem(last=False)
        return wait


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}


def _error_body(error: str) -> bytes:
    return json.dumps({"error": error}).encode()


async def _json_reply(send: Send, status: int, error: str,
                      extra: list[tuple[bytes, bytes]] = ()) -> None:
    body = _error_body(error)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"cache-control", b"no-store"), *extra]})
    await send({"type": "http.response.body", "body": body})


async def _refuse_websocket(scope: Scope, send: Send, status: int, error: str) -> None:
    """Refuse the handshake: with a JSON body where the server can send one, else a bare
    close (the client sees HTTP 403)."""
    if "websocket.http.response" in scope.get("extensions", {}):
        body = _error_body(error)
        await send({"type": "websocket.http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "websocket.http.response.body", "body": body})
        return
    await send({"type": "websocket.close", "code": 1008})


class TokenGuard:
    """ASGI middleware: request rates, the token (query, cookie or bearer), the websocket
    Origin, requests at once, websockets open and the size of request bodies.

    Parameters
    ----------
    app : ASGI app
    token : str
        The server's token.
    headers : dict or None
        Headers added to every HTTP response (the page's security policy).
    limiter : RateLimiter or None
        Requests per client address (default: :data:`FLOOD_BURST`, :data:`FLOOD_RATE`).
    max_in_flight, max_sockets : int
        HTTP requests answered at once, websockets open at once.
    """

    def __init__(self, app: ASGIApp, token: str, *,
                 headers: dict[str, str] | None = None, limiter: RateLimiter | None = None,
                 max_in_flight: int = MAX_IN_FLIGHT, max_sockets: int = MAX_SOCKETS) -> None:
        self.app = app
        self.token = token
        self.headers = [(k.encode(), v.encode()) for k, v in (headers or {}).items()]
        self.limiter = limiter or RateLimiter()
        self.max_in_flight = max_in_flight
        self.max_sockets = max_sockets
        #: HTTP requests being answered and websockets open now (the event loop's alone).
        self.in_flight = 0
        self.sockets = 0

    def _ok(self, candidate: str | None) -> bool:
        return candidate is not None and hmac.compare_digest(candidate.encode(),
                                                             self.token.encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "http" and self.headers:
            send = self._with_headers(send)
        who = (scope.get("client") or ("unknown",))[0]
        wait = self.limiter.take(who)
        if wait > 0:
            # Before the token is even looked at: a flood costs the server next to nothing.
            message = (f"too many requests from {who}: at most {self.limiter.rate:g} a "
                       f"second (bursts of {self.limiter.burst}); retry in {wait:.1f} s")
            if scope["type"] == "websocket":
                await _refuse_websocket(scope, send, 429, message)
            else:
                await _json_reply(send, 429, message,
                                  [(b"retry-after", str(math.ceil(wait)).encode())])
            return
        headers = _headers(scope)
        query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1")))
        cookie = SimpleCookie()
        try:
            cookie.load(headers.get("cookie", ""))
        except Exception:  # a malformed cookie header is no token, not a crash
            cookie = SimpleCookie()
        from_cookie = cookie[COOKIE].value if COOKIE in cookie else None
        auth = headers.get("authorization", "")
        bearer = auth[7:] if auth.lower().startswith("bearer ") else None
        from_query = query.get("token")
        authorised = self._ok(from_cookie) or self._ok(bearer) or self._ok(from_query)

        if scope["type"] == "websocket":
            await self._websocket(scope, receive, send, headers, authorised)
            return

        if not authorised:
            await _json_reply(send, 401, "this triscan UI needs its token: open the URL "
                                         "`triscan ui` printed (with ?token=...)")
            return
        if self._ok(from_query) and scope["method"] == "GET" and not self._ok(from_cookie):
            # Into the cookie, and out of the address bar (and the browser's history).
            rest = urlencode([(k, v) for k, v in parse_qsl(
                scope.get("query_string", b"").decode("latin-1")) if k != "token"])
            where = scope["path"] + (f"?{rest}" if rest else "")
            value = (f"{COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/")
            await send({"type": "http.response.start", "status": 303,
                        "headers": [(b"location", where.encode()),
                                    (b"set-cookie", value.encode()),
                                    (b"cache-control", b"no-store"),
                                    (b"content-length", b"0")]})
            await send({"type": "http.response.body", "body": b""})
            return
        if self.in_flight >= self.max_in_flight:
            await _json_reply(send, 503, f"server busy: {self.in_flight} requests being "
                                         "answered already; retry in a second",
                              [(b"retry-after", b"1")])
            return
        self.in_flight += 1
        try:
            body = await self._read_body(headers, receive, send)
            if body is None:
                return
            replayed = False

            async def replay() -> Message:
                # The body read here once, then the server's own messages (a disconnect).
                nonlocal replayed
                if replayed:
                    return await receive()
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}

            await self.app(scope, replay, send)
        finally:
            self.in_flight -= 1

    async def _websocket(self, scope: Scope, receive: Receive, send: Send,
                         headers: dict[str, str], authorised: bool) -> None:
        origin = headers.get("origin")
        host = headers.get("host", "")
        scheme = "https" if scope.get("scheme") == "wss" else "http"
        if not authorised:
            await _refuse_websocket(scope, send, 403, "this triscan UI needs its token: "
                                    "open the URL `triscan ui` printed (with ?token=...)")
            return
        if not host or origin is None or origin.lower() != f"{scheme}://{host}".lower():
            await _refuse_websocket(scope, send, 403, f"websocket from origin {origin!r}: "
                                    "only this server's own pages may connect")
            return
        if self.sockets >= self.max_sockets:
            await _refuse_websocket(scope, send, 503, f"server busy: {self.sockets} "
                                    "websockets open already (close some tabs)")
            return
        self.sockets += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.sockets -= 1

    async def _read_body(self, headers: dict[str, str], receive: Receive,
                         send: Send) -> bytes | None:
        """The whole body, at most :data:`MAX_BODY` bytes; None when it was refused (413
        sent) or the client went away.  Read here, before the app runs, so an oversized
        body is never in memory whole and the app's own error handlers never see it."""
        too_large = f"request body over {MAX_BODY // 1024} KiB"
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            await _json_reply(send, 413, too_large)  # refused unread
            return None
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > MAX_BODY:
                await _json_reply(send, 413, too_large)
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    def _with_headers(self, send: Send) -> Send:
        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = dict(message)
                message["headers"] = [*message.get("headers", []), *self.headers]
            await send(message)
        return sending
