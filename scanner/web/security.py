"""Who may use the web UI: the token, its cookie, the websocket Origin, bounded bodies.

The server prints its URL with a token; the first request with ``?token=``
gets an HttpOnly, SameSite=Strict cookie, and every later request (pages,
API, websockets) must carry it (or ``Authorization: Bearer``).  A websocket
must also come from a page of this server (its ``Origin``), so another site
open in the same browser cannot drive the scanner.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import secrets
from collections.abc import Awaitable, Callable, MutableMapping
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit

__all__ = ["COOKIE", "MAX_BODY", "TokenGuard", "is_loopback", "new_token"]

COOKIE = "triscan_token"
#: Largest request body, bytes (every API body is a small JSON object).
MAX_BODY = 64 * 1024

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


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


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}


async def _json_reply(send: Send, status: int, error: str,
                      extra: list[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"error": error}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"cache-control", b"no-store"), *extra]})
    await send({"type": "http.response.body", "body": body})


class TokenGuard:
    """ASGI middleware: the token (query, cookie or bearer), the websocket Origin, and the
    size of request bodies.

    Parameters
    ----------
    app : ASGI app
    token : str
        The server's token.
    headers : dict or None
        Headers added to every HTTP response (the page's security policy).
    """

    def __init__(self, app: ASGIApp, token: str, *,
                 headers: dict[str, str] | None = None) -> None:
        self.app = app
        self.token = token
        self.headers = [(k.encode(), v.encode()) for k, v in (headers or {}).items()]

    def _ok(self, candidate: str | None) -> bool:
        return candidate is not None and hmac.compare_digest(candidate.encode(),
                                                             self.token.encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "http" and self.headers:
            send = self._with_headers(send)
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
            origin = headers.get("origin")
            host = headers.get("host", "")
            if not authorised or origin is None or urlsplit(origin).netloc != host:
                # Refused before the handshake: the client sees HTTP 403.
                await send({"type": "websocket.close", "code": 1008})
                return
            await self.app(scope, receive, send)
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
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            await _json_reply(send, 413, f"request body over {MAX_BODY // 1024} KiB")
            return
        received = 0

        async def bounded() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > MAX_BODY:
                    raise BodyTooLarge()
            return message

        try:
            await self.app(scope, bounded, send)
        except BodyTooLarge:
            await _json_reply(send, 413, f"request body over {MAX_BODY // 1024} KiB")


    def _with_headers(self, send: Send) -> Send:
        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = dict(message)
                message["headers"] = [*message.get("headers", []), *self.headers]
            await send(message)
        return sending


class BodyTooLarge(Exception):
    """A chunked body grew past :data:`MAX_BODY`."""
