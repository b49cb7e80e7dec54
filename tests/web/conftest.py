"""Fixtures of the real-browser tests of ``triscan ui``: the server, the browser, the pages.

``UiServer`` runs ``python -m scanner ui --sim`` in a subprocess as a user does, reads the
URL it prints and stops it with SIGINT (the Ctrl-C path: lasers off, devices closed, exit
130).  The browser is Debian's Chromium driven by Playwright (its own browser download
cannot work offline; ``TRISCAN_CHROMIUM`` names another binary).  Without Playwright or
Chromium the tests are skipped, except under ``CI=true``, where they fail: nothing may be
skipped there.

Every page is opened through ``pages``, which records what it does: every request (page and
context, websockets included), failed requests, error responses, console errors and page
errors; ``Traffic.assert_clean`` then says that everything stayed on the server's own
origin and nothing went wrong.  (The tests' own helpers, for waiting on the page, are in
``test_browser.py``: a conftest is not a module to import from.)
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import httpx
import pytest

from scanner.cli.common import EXIT_INTERRUPTED

if TYPE_CHECKING:
    from playwright.sync_api import Browser, BrowserContext, Page

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
CHROMIUM = Path(os.environ.get("TRISCAN_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--disable-quic"]
TOKEN = "browser-tests-token-0123456789"
VIEWPORT = {"width": 1400, "height": 900}
RESOLUTION = "640x480"
#: Seconds the server may take to print its URL (it opens and renders the simulator first).
START_S = 60.0
#: Seconds it may take to stop after SIGINT (it stops a running job at its next step).
STOP_S = 30.0


def unavailable(reason: str) -> None:
    """Skip, or under CI fail: the browser tests must run there."""
    if ON_CI:
        pytest.fail(f"{reason}; under CI=true the browser tests are not skipped", pytrace=False)
    pytest.skip(reason)


# --------------------------------------------------------------------------- the server


class UiServer:
    """``triscan ui --sim`` in a subprocess.

    Parameters
    ----------
    root : Path
        A fresh folder: the sessions (``root/sessions``), the server's config folder
        (``XDG_CONFIG_HOME``, which "save to device profile" writes) and its stderr.
    host : str
        ``--host``.
    """

    def __init__(self, root: Path, *, host: str = "127.0.0.1", token: str = TOKEN) -> None:
        self.root = root
        self.resolution = RESOLUTION
        self.host = host
        self.token = token
        self.sessions = root / "sessions"
        self.stderr_path = root / "stderr.txt"
        root.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "XDG_CONFIG_HOME": str(root / "config"), "PYTHONUNBUFFERED": "1"}
        self._stderr = self.stderr_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "scanner", "ui", "--sim", "--resolution", RESOLUTION,
             "--port", "0", "--sessions", str(self.sessions), "--token", token,
             "--host", host],
            cwd=root, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=self._stderr, text=True)
        self.stdout: list[str] = []
        lines: queue.Queue[str | None] = queue.Queue()

        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                self.stdout.append(line)
                lines.put(line)
            lines.put(None)

        self._reader = threading.Thread(target=read, name="triscan ui stdout", daemon=True)
        self._reader.start()
        try:
            first = lines.get(timeout=START_S)
        except queue.Empty:
            self._kill()
            raise AssertionError(f"triscan ui printed no URL within {START_S:g} s; "
                                 f"stderr:\n{self.stderr()}") from None
        if first is None:
            self._kill()
            raise AssertionError(f"triscan ui exited ({self.proc.returncode}) before printing "
                                 f"its URL; stderr:\n{self.stderr()}")
        self.url = first.strip()
        parts = urlsplit(self.url)
        assert parts.scheme == "http" and parts.query == f"token={token}", self.url
        assert parts.hostname == "127.0.0.1", f"the printed URL is not local: {self.url}"
        self.port = int(parts.port or 0)
        self.base = f"http://127.0.0.1:{self.port}"
        self.http = httpx.Client(base_url=self.base, timeout=30.0,
                                 headers={"Authorization": f"Bearer {token}"})

    def stderr(self) -> str:
        """What the server wrote to stderr so far."""
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def get(self, path: str) -> Any:
        """GET a JSON answer with the bearer token; fails on an error status."""
        resp = self.http.get(path)
        assert resp.status_code == 200, f"GET {path}: {resp.status_code} {resp.text}"
        return resp.json()

    def state(self) -> dict[str, Any]:
        """``GET /api/state``."""
        return self.get("/api/state")

    def wait_state(self, check: Callable[[dict[str, Any]], Any], timeout_s: float,
                   what: str) -> dict[str, Any]:
        """Poll ``/api/state`` until ``check(state)`` is true; the state that passed."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = self.state()
            if check(state):
                return state
            if time.monotonic() > deadline:
                raise AssertionError(f"{what}: not within {timeout_s:g} s; the last state's "
                                     f"job: {state.get('job')}, live: {state.get('live')}")
            time.sleep(0.1)

    def stop(self) -> None:
        """SIGINT (Ctrl-C): it must stop within STOP_S, lasers off and devices closed,
        exiting 130 as every triscan command stopped by Ctrl-C does."""
        self.http.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=STOP_S)
            except subprocess.TimeoutExpired:
                self._kill()
                raise AssertionError(f"triscan ui did not stop within {STOP_S:g} s of "
                                     f"SIGINT; stderr:\n{self.stderr()}") from None
        self._reader.join(timeout=5)
        self._stderr.close()
        err = self.stderr_path.read_text(errors="replace")
        assert self.proc.returncode == EXIT_INTERRUPTED, \
            f"triscan ui exited {self.proc.returncode} after SIGINT; stderr:\n{err}"
        assert "Traceback" not in err, err
        assert "triscan ui: stopped; lasers off, devices closed" in err, err

    def _kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        with contextlib.suppress(Exception):
            self._stderr.close()


@pytest.fixture(scope="session")
def _chromium_present() -> None:
    if importlib.util.find_spec("playwright") is None:
        unavailable("playwright is not installed (pip install -e '.[test]')")
    if shutil.which(str(CHROMIUM)) is None:
        unavailable(f"no Chromium at {CHROMIUM} (apt install chromium; ./install.sh does)")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, _chromium_present: None
           ) -> Iterator[UiServer]:
    """One ``triscan ui --sim`` on 127.0.0.1 for the tests of a module."""
    ui = UiServer(tmp_path_factory.mktemp("ui"))
    try:
        yield ui
    finally:
        ui.stop()


@pytest.fixture
def make_server(tmp_path: Path, _chromium_present: None) -> Iterator[Callable[..., UiServer]]:
    """A factory of servers of their own (keyword ``host``), stopped after the test."""
    made: list[UiServer] = []

    def make(host: str = "127.0.0.1") -> UiServer:
        made.append(UiServer(tmp_path / f"ui{len(made)}", host=host))
        return made[-1]

    yield make
    for ui in made:
        ui.stop()


# -------------------------------------------------------------------------- the browser


@pytest.fixture(scope="session")
def browser(_chromium_present: None) -> Iterator[Browser]:
    """Debian's Chromium, headless, for the whole session."""
    from playwright.sync_api import Error, sync_playwright

    pw = sync_playwright().start()
    try:
        try:
            chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        except Error as exc:
            pytest.fail(f"Chromium at {CHROMIUM} does not start under Playwright: {exc}",
                        pytrace=False)
        yield chromium
        chromium.close()
    finally:
        pw.stop()


@dataclass
class Traffic:
    """What the pages of one browser context did.

    Attributes
    ----------
    origin : str
        ``host:port`` every request must go to.
    requests, websockets : list of str
        Every URL requested (pages and context) and every websocket opened.
    problems : list of str
        Failed requests, error responses, console errors and page errors.
    """

    origin: str
    requests: list[str] = field(default_factory=list)
    websockets: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    responses: list[tuple[int, str]] = field(default_factory=list)

    def watch_context(self, ctx: BrowserContext) -> None:
        ctx.on("request", lambda r: self.requests.append(r.url))
        ctx.on("requestfailed", lambda r: self.problems.append(
            f"request failed: {r.method} {r.url}: {r.failure}"))
        ctx.on("response", self._response)
        ctx.on("page", self.watch_page)

    def watch_page(self, page: Page) -> None:
        page.on("request", lambda r: self.requests.append(r.url))
        page.on("websocket", self._websocket)
        page.on("requestfailed", lambda r: self.problems.append(
            f"request failed: {r.method} {r.url}: {r.failure}"))
        page.on("console", lambda m: m.type == "error" and self.problems.append(
            f"console error: {m.text} (at {m.location.get('url')})"))
        page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))

    def _websocket(self, ws: Any) -> None:
        self.websockets.append(ws.url)
        ws.on("socketerror", lambda e: self.problems.append(f"websocket {ws.url}: {e}"))

    def _response(self, resp: Any) -> None:
        self.responses.append((resp.status, resp.url))
        if resp.status >= 400:
            self.problems.append(f"HTTP {resp.status} for {resp.request.method} {resp.url}")

    def foreign(self) -> list[str]:
        """Requested URLs that leave the server's origin (data: and blob: stay)."""
        out = []
        for url in [*self.requests, *self.websockets]:
            parts = urlsplit(url)
            if parts.scheme in ("data", "blob"):
                continue
            if parts.scheme not in ("http", "ws") or parts.netloc != self.origin:
                out.append(url)
        return out

    def assert_clean(self, allow: Callable[[str], bool] = lambda p: False) -> None:
        """Nothing left the origin, and nothing failed (except problems ``allow`` says)."""
        foreign = sorted(set(self.foreign()))
        assert not foreign, f"requests leaving {self.origin}: {foreign}"
        problems = [p for p in dict.fromkeys(self.problems) if not allow(p)]
        assert not problems, "the page had problems:\n" + "\n".join(problems)


class Pages:
    """Opens browser contexts and pages (1400x900), each with its `Traffic`; closes them."""

    def __init__(self, browser: Browser) -> None:
        self.browser = browser
        self.contexts: list[BrowserContext] = []

    def context(self, origin: str) -> tuple[BrowserContext, Traffic]:
        """A fresh context (no cookies) whose requests must go to ``origin``."""
        ctx = self.browser.new_context(viewport=VIEWPORT, accept_downloads=True)
        ctx.set_default_timeout(30_000)
        traffic = Traffic(origin)
        traffic.watch_context(ctx)
        self.contexts.append(ctx)
        return ctx, traffic

    def open(self, server: UiServer, hash_: str = "") -> tuple[Page, Traffic]:
        """A page of ``server`` opened with the URL it printed (with the token), in a fresh
        context."""
        ctx, traffic = self.context(f"127.0.0.1:{server.port}")
        page = ctx.new_page()
        page.goto(server.url + hash_)
        return page, traffic

    def close(self) -> None:
        for ctx in self.contexts:
            with contextlib.suppress(Exception):
                ctx.close()
        self.contexts.clear()


@pytest.fixture
def pages(browser: Browser) -> Iterator[Pages]:
    """Pages of this test; closed after it."""
    made = Pages(browser)
    try:
        yield made
    finally:
        made.close()
