"""The page's HTTP + websocket server: an asyncio `websockets` server in a thread of its own.

It serves the static page files, `/config.json` and the downloads (the study's CSV, `/study.csv`) (plain HTTP
through `process_request`), and the websocket `/ws`: each text message from a page is checked by
`core.parse_command`; a valid command (or the reason a message was refused) goes to the service's worker
through a thread-safe queue, and the worker's answers come back through `loop.call_soon_threadsafe`
(`broadcast`, `send`). The server knows nothing of Zenoh. Access: the Host header (loopback names only when
bound to loopback), the Origin of websockets (the page's own, or one allowed by flag) and the operator token
(`?token=`) are checked at the handshake. An admitted page's arrival and departure are told to `on_page(page,
connected)` at once, on the server's thread (the service holds the page's operator liveliness token meanwhile:
a closed page holds the robot); a page that stops answering pings (a tablet off the network) goes within
SILENT_PAGE_S.
"""

from __future__ import annotations

import asyncio
import email.utils
import http
import itertools
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from services.gui import core

log = logging.getLogger("intap.gui.web")

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: the files served, by URL path: (file in STATIC_DIR, content type); nothing else is
PAGES: dict[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
    "/common.js": ("common.js", "text/javascript; charset=utf-8"),
    # the study mode (thesis chapter 5): the protocol's steps and forms
    "/study": ("study.html", "text/html; charset=utf-8"),
    "/study.js": ("study.js", "text/javascript; charset=utf-8"),
}
#: nothing is fetched from anywhere but this server; no framing by other pages
SECURITY_HEADERS = (
    ("Content-Security-Policy", "default-src 'self'; connect-src 'self'; img-src 'self' data:; "
                                "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    ("Referrer-Policy", "no-referrer"),
    ("Cache-Control", "no-store"),
)
MAX_CLIENTS = 32
#: seconds between pings to each page, the longest wait for its pong, and for its answer to the closing
#: handshake: a page silently gone (network lost, tablet asleep) is dropped after at most their sum, which ends
#: its operator token; the browser answers pings itself, whatever its page's script is doing
PING_INTERVAL_S = 1.0
PING_TIMEOUT_S = 3.0
CLOSE_TIMEOUT_S = 1.0
#: the longest a silent page stays connected (and an operator)
SILENT_PAGE_S = PING_INTERVAL_S + PING_TIMEOUT_S + CLOSE_TIMEOUT_S


@dataclass(frozen=True)
class WebSettings:
    """Where and to whom the page is served; each field has a flag of `intap gui`."""

    host: str = "127.0.0.1"  # address to bind (--host)
    port: int = 8080  # TCP port, 0 for any free one (--port)
    token: str | None = None  # operator token (--token or INTAP_GUI_TOKEN); required off loopback
    allowed_origins: frozenset[str] = frozenset()  # extra websocket origins accepted (--allow-origin)

    def check(self) -> None:
        """Refuse a setting that would expose the robot: off loopback a token is required."""
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be 0..65535, got {self.port}")
        if not core.is_loopback(self.host) and not self.token:
            raise ValueError(f"the page would be reachable from other machines on {self.host}: give an "
                             "operator token with --token or INTAP_GUI_TOKEN")
        if self.token is not None and len(self.token) < 8:
            raise ValueError("the operator token must have at least 8 characters")


@dataclass(frozen=True)
class Inbound:
    """What the worker gets from a page: a checked command, or the reason a message was refused."""

    client: int
    command: core.Command | None
    error: str | None = None
    req: int | None = None  # of a refused message, where it could be read
    op: str | None = None


def close_cause(ws: ServerConnection) -> str:
    """Why a page's websocket ended, in words: who closed it, its code and reason (1001: the page went away;
    1011 "keepalive ping timeout": it stopped answering pings; 1006: the link broke without a closing frame)."""
    sent, rcvd = ws.protocol.close_sent, ws.protocol.close_rcvd
    if rcvd is not None and (sent is None or ws.protocol.close_rcvd_then_sent):
        return f"closed by the page ({rcvd.code} {rcvd.reason!r})".replace(" ''", "")
    if sent is not None:
        return f"closed by this server ({sent.code} {sent.reason!r})".replace(" ''", "")
    return "the connection broke without a closing handshake (1006)"


def _response(status: http.HTTPStatus, body: bytes, content_type: str,
              extra: tuple[tuple[str, str], ...] = ()) -> Response:
    headers = Headers([("Date", email.utils.formatdate(usegmt=True)), ("Connection", "close"),
                       ("Content-Length", str(len(body))), ("Content-Type", content_type),
                       *SECURITY_HEADERS, *extra])
    return Response(status.value, status.phrase, headers, body)


class WebServer:
    """The server thread; `start()` binds (raising OSError if it cannot), `stop()` closes everything."""

    def __init__(self, settings: WebSettings, inbox: queue.Queue[Inbound], config: dict[str, Any],
                 on_page: Callable[[int, bool], None] | None = None,
                 downloads: dict[str, tuple[str, Callable[[], str]]] | None = None) -> None:
        settings.check()
        #: URL path -> (file name, text made when asked): CSV exports, behind the operator token like the page's
        #: websocket (they hold what people entered)
        self.downloads = dict(downloads or {})
        self.settings = settings
        self.inbox = inbox
        self.on_page = on_page
        self._files = {path: ((STATIC_DIR / name).read_bytes(), ctype)
                       for path, (name, ctype) in PAGES.items()}
        self._files["/config.json"] = (json.dumps(config).encode(), "application/json")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._clients: dict[int, ServerConnection] = {}
        self._ids = itertools.count(1)
        self.busy = 0  # page messages not taken because the worker's queue was full (each was told so)
        self._latest: str | None = None  # the last broadcast, sent to pages as they connect
        self._bound = threading.Event()
        self._closing: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.port = settings.port

    @property
    def url(self) -> str:
        host = self.settings.host
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"

    @property
    def clients(self) -> int:
        return len(self._clients)

    # ---- thread side ----------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> None:
        self._thread = threading.Thread(target=self._run, name="gui-web", daemon=True)
        self._thread.start()
        if not self._bound.wait(timeout):
            raise OSError(f"the page server did not start within {timeout:g} s")
        if self._error is not None:
            raise OSError(f"cannot serve the page on {self.settings.host}:{self.settings.port}: "
                          f"{self._error}") from None

    def stop(self) -> None:
        if self._loop is not None and self._closing is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._closing.set)
        if self._thread is not None:
            self._thread.join(10)

    def broadcast(self, msg: dict[str, Any]) -> None:
        """Send `msg` to every page (and to those that connect later, if it is the state)."""
        text = json.dumps(msg)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._broadcast, text, msg.get("type") == "state")

    def send(self, client: int, msg: dict[str, Any]) -> None:
        """Send `msg` to one page (a reply)."""
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._send, client, json.dumps(msg))

    # ---- loop side ------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as e:  # a bind error: reported to start()
            self._error = e
            self._bound.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._closing = asyncio.Event()
        s = self.settings
        async with serve(self._handle, s.host, s.port, process_request=self._process_request,
                         max_size=core.MAX_MESSAGE_BYTES, max_queue=16, ping_interval=PING_INTERVAL_S,
                         ping_timeout=PING_TIMEOUT_S, close_timeout=CLOSE_TIMEOUT_S, server_header=None) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            log.info("page served at %s", self.url)
            self._bound.set()
            await self._closing.wait()
            server.close()
            await server.wait_closed()

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        repeated = [h for h in ("Host", "Origin") if len(request.headers.get_all(h)) > 1]
        if repeated:  # which one would be checked is ambiguous: neither is
            log.warning("refused a request with more than one %s header", repeated[0])
            return _response(http.HTTPStatus.BAD_REQUEST, f"refused: more than one {repeated[0]} header\n".encode(),
                             "text/plain")
        host = request.headers.get("Host")
        why = core.check_host(host, core.is_loopback(self.settings.host))
        if why is not None:
            log.warning("refused a request: %s", why)
            return _response(http.HTTPStatus.FORBIDDEN, f"refused: {why}\n".encode(), "text/plain")
        token = parse_qs(url.query).get("token", [None])[0]
        if url.path == "/auth":  # lets the page tell a wrong token from a network failure
            ok = core.check_token(self.settings.token, token)
            status = http.HTTPStatus.NO_CONTENT if ok else http.HTTPStatus.UNAUTHORIZED
            return _response(status, b"", "text/plain")
        if url.path in self.downloads:
            if not core.check_token(self.settings.token, token):
                return _response(http.HTTPStatus.UNAUTHORIZED, b"operator token needed\n", "text/plain")
            name, make = self.downloads[url.path]
            try:
                body = make().encode("utf-8")
            except OSError as e:
                log.warning("cannot make %s: %s", url.path, e)
                return _response(http.HTTPStatus.INTERNAL_SERVER_ERROR, f"cannot read the results: {e}\n".encode(),
                                 "text/plain")
            return _response(http.HTTPStatus.OK, body, "text/csv; charset=utf-8",
                             (("Content-Disposition", f'attachment; filename="{name}"'),))
        if url.path == "/favicon.ico":
            return _response(http.HTTPStatus.NO_CONTENT, b"", "text/plain")
        if url.path != "/ws":
            page = self._files.get(url.path)
            if page is None:
                return _response(http.HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
            return _response(http.HTTPStatus.OK, *page)
        why = core.check_origin(request.headers.get("Origin"), host, self.settings.allowed_origins)
        if why is not None:
            log.warning("refused a websocket: %s", why)
            return _response(http.HTTPStatus.FORBIDDEN, f"refused: {why}\n".encode(), "text/plain")
        if not core.check_token(self.settings.token, token):
            log.warning("refused a websocket: wrong or missing operator token")
            return _response(http.HTTPStatus.UNAUTHORIZED, b"operator token needed\n", "text/plain")
        if len(self._clients) >= MAX_CLIENTS:
            return _response(http.HTTPStatus.SERVICE_UNAVAILABLE, b"too many pages open\n", "text/plain")
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        client = next(self._ids)
        self._clients[client] = ws
        self._tell(client, True)  # before any of its commands reaches the worker
        try:
            if self._latest is not None:
                await ws.send(self._latest)
            async for text in ws:
                try:
                    item = Inbound(client, core.parse_command(text))
                except core.CommandError as e:
                    item = Inbound(client, None, str(e), e.req, e.op)
                try:
                    self.inbox.put_nowait(item)
                except queue.Full:  # the worker is behind: this message is not taken, and the page is told which
                    self.busy += 1
                    req, op = (item.command.req, item.command.op) if item.command else (item.req, item.op)
                    busy = {"type": "error", "message": "The page server is busy: this request was not taken. "
                                                        "Try again in a moment.", "busy": True}
                    await ws.send(json.dumps({**busy, **({"req": req} if req is not None else {}),
                                              **({"op": op} if op is not None else {})}))
        except ConnectionClosed:
            pass
        finally:
            self._clients.pop(client, None)
            log.info("page %d disconnected: %s", client, close_cause(ws))
            self._tell(client, False)

    def _tell(self, client: int, connected: bool) -> None:
        if self.on_page is None:
            return
        try:
            self.on_page(client, connected)
        except Exception:  # the service's side failed (its session closing at shutdown): the page is served on
            log.exception("on_page(%d, %s) failed", client, connected)

    def _broadcast(self, text: str, is_state: bool) -> None:
        if is_state:
            self._latest = text
        for ws in list(self._clients.values()):
            asyncio.ensure_future(self._safe_send(ws, text))

    def _send(self, client: int, text: str) -> None:
        ws = self._clients.get(client)
        if ws is not None:
            asyncio.ensure_future(self._safe_send(ws, text))

    @staticmethod
    async def _safe_send(ws: ServerConnection, text: str) -> None:
        try:
            await ws.send(text)
        except ConnectionClosed:
            pass


def parse_origins(values: Iterable[str]) -> frozenset[str]:
    """`--allow-origin` values as origins (`scheme://host[:port]`, no path); ValueError on a bad one."""
    out = set()
    for v in values:
        u = urlsplit(v)
        if u.scheme not in ("http", "https") or not u.netloc or u.path not in ("", "/") or u.query:
            raise ValueError(f"--allow-origin expects scheme://host[:port], got {v!r}")
        out.add(f"{u.scheme}://{u.netloc}")
    return frozenset(out)
