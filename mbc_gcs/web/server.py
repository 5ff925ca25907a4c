"""The browser view's server: a Starlette app served by uvicorn inside the caller's event loop.

- :class:`SnapshotHub`: builds a snapshot at the view's rate while a page is connected (none
  otherwise) and hands every client the latest one: a slow client skips snapshots, it never gets
  a backlog, and the flight never waits for a client.
- :class:`WebView`: the app (the page, plotly.min.js from the plotly package, the scene, the
  snapshots over a WebSocket, the replay timeline, the optional land-all) and its uvicorn server.
  On a loopback address requests must name this machine in their Host header (no DNS
  rebinding); on any other address every request must carry the random token of the printed URL.
  The land-all endpoint exists only with ``control``; it needs the page's control token in a
  header (a cross-site form cannot send one) and calls ``control()``, which is what Ctrl-C does.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import secrets
import socket
import time
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from .scene import is_loopback, to_json

__all__ = ("MAX_CLIENTS", "SnapshotHub", "WebError", "WebView", "plotly_js", "serve_until_stopped")

log = logging.getLogger("mbc_gcs").getChild("web")

MAX_CLIENTS = 16
"""Open pages at most; one more is refused (each costs a send per snapshot)."""
SEND_TIMEOUT_S = 10.0
"""A client that takes longer than this to take one snapshot is closed."""


class WebError(Exception):
    """The view cannot be served (the address is taken, no plotly.min.js)."""


def plotly_js() -> Path:
    """plotly.min.js as the plotly Python package ships it."""
    try:
        import plotly
    except ImportError:
        raise WebError("the web view needs the plotly package (pip install plotly)") from None
    path = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise WebError(f"the plotly package has no {path}: reinstall plotly")
    return path


class SnapshotHub:
    """Latest-only fan-out of snapshots built by ``build()`` at ``rate_hz`` while anyone listens."""

    def __init__(self, build: Callable[[], dict[str, Any]], rate_hz: float = 10.0) -> None:
        self.build = build
        self.period_s = 1.0 / rate_hz
        self.seq = 0
        self.text = ""
        self.clients = 0
        self.clients_max = 0
        self.built = 0
        self.build_s = 0.0
        """Time spent building and encoding snapshots [s]: the view's cost to the flight's loop."""
        self._changed = asyncio.Condition()
        self._closed = False
        self._wake = asyncio.Event()

    def snapshot(self) -> str:
        """Build, encode and publish one snapshot now; returns its JSON text."""
        t0 = time.perf_counter()
        self.text = to_json(self.build())
        self.build_s += time.perf_counter() - t0
        self.built += 1
        self.seq += 1
        return self.text

    async def run(self) -> None:
        """Build at the view's rate while a client is connected; idle otherwise."""
        while not self._closed:
            if not self.clients:
                self._wake.clear()
                await self._wake.wait()
                continue
            try:
                self.snapshot()
            except Exception:  # noqa: BLE001 - a view bug must not end the flight; said once per kind
                log.exception("web view: building a snapshot failed")
                await asyncio.sleep(1.0)
                continue
            async with self._changed:
                self._changed.notify_all()
            await asyncio.sleep(self.period_s)

    @contextlib.contextmanager
    def client(self) -> Iterator[None]:
        self.clients += 1
        self.clients_max = max(self.clients_max, self.clients)
        self._wake.set()
        try:
            yield
        finally:
            self.clients -= 1

    async def next(self, seen: int) -> tuple[int, str] | None:
        """The latest snapshot newer than ``seen`` (waits for one); None once closed."""
        async with self._changed:
            await self._changed.wait_for(lambda: self.seq > seen or self._closed)
        return None if self._closed else (self.seq, self.text)

    async def close(self) -> None:
        self._closed = True
        self._wake.set()
        async with self._changed:
            self._changed.notify_all()


def _static(name: str) -> str:
    return resources.files("mbc_gcs.web").joinpath("static", name).read_text(encoding="utf-8")


class _Guard:
    """ASGI middleware: the Host check on loopback, the token elsewhere (HTTP and WebSocket)."""

    def __init__(self, app: ASGIApp, view: WebView) -> None:
        self.app, self.view = app, view

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        why = self.view.refuse(scope)
        if why is None:
            await self.app(scope, receive, send)
        elif scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": why})
        else:
            await PlainTextResponse(why, status_code=403)(scope, receive, send)


class _Server:
    """uvicorn's server without its signal handlers: the caller (``fly``) keeps Ctrl-C."""

    def __init__(self, app: ASGIApp, sock: socket.socket) -> None:
        import uvicorn

        class Quiet(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self) -> Iterator[None]:
                yield

        cfg = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", timeout_graceful_shutdown=2,
                             ws_ping_interval=None)
        self.server = Quiet(cfg)
        self.sock = sock
        self.task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self.task = asyncio.create_task(self.server.serve(sockets=[self.sock]), name="web-view")

    async def started(self) -> None:
        while not self.server.started:
            if self.task is not None and self.task.done():
                self.task.result()
                raise WebError("the web view's server stopped at start")
            await asyncio.sleep(0.01)

    async def stop(self) -> None:
        self.server.should_exit = True
        if self.task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                try:
                    await asyncio.wait_for(self.task, 5.0)
                except TimeoutError:
                    self.task.cancel()
                    await asyncio.gather(self.task, return_exceptions=True)
        self.sock.close()


class WebView:
    """The page over a flight (``hub``) or over a log (``timeline``), on ``host``:``port``."""

    def __init__(self, scene: dict[str, Any], host: str, port: int, *, hub: SnapshotHub | None = None,
                 timeline: dict[str, Any] | None = None, control: Callable[[], str] | None = None) -> None:
        self.scene = {**scene, "control": control is not None}
        self.host, self.port = host, port
        self.hub, self.timeline, self.control = hub, timeline, control
        self.loopback = is_loopback(host)
        self.token = None if self.loopback else secrets.token_urlsafe(18)
        self.control_token = secrets.token_urlsafe(18)
        self.refused = 0
        self.land_all_calls = 0
        self._plotly = plotly_js()
        self._hub_task: asyncio.Task[None] | None = None
        self._server: _Server | None = None
        routes = [
            Route("/", self._index), Route("/static/plotly.min.js", self._plotly_js), Route("/static/{name}", self._asset),
            Route("/api/scene", self._scene), Route("/api/snapshot", self._snapshot), Route("/api/timeline", self._timeline),
            Route("/api/land-all", self._land_all, methods=["POST"]), WebSocketRoute("/ws", self._ws),
        ]
        self.app = _Guard(Starlette(routes=routes), self)

    def stats(self) -> dict[str, Any]:
        """What the view did (summary.json's ``web``): snapshots built and their cost, pages, refusals."""
        hub = self.hub
        out: dict[str, Any] = {"url": self.url.split("?")[0], "token": self.token is not None, "control": self.control is not None,
                               "refused": self.refused, "land_all": self.land_all_calls}
        if hub is not None:
            out.update(snapshots=hub.built, snapshot_ms_mean=round(1000.0 * hub.build_s / hub.built, 3) if hub.built else None,
                       snapshot_s_total=round(hub.build_s, 3), pages_max=hub.clients_max)
        return out

    # -- the address ---------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """What to open (with the token when it is needed)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        if host in ("0.0.0.0", "[::]"):
            host = socket.gethostname()
        return f"http://{host}:{self.port}/" + ("" if self.token is None else f"?token={self.token}")

    def refuse(self, scope: Scope) -> str | None:
        """Why a request is refused, or None."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        if self.token is None:
            name = headers.get("host", "")
            name = name[1:name.find("]")] if name.startswith("[") else name.rpartition(":")[0] or name
            if not is_loopback(name):
                self.refused += 1
                return "this view answers only requests for this machine (127.0.0.1, localhost)"
            return None
        query = scope.get("query_string", b"").decode("latin-1")
        given = headers.get("x-mbc-token", "")
        for part in query.split("&"):
            if part.startswith("token="):
                given = part[6:]
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            self.refused += 1
            return "a token is needed: open the URL mbc-gcs printed (it ends in ?token=...)"
        return None

    # -- serving ---------------------------------------------------------------------------------
    async def start(self) -> str:
        """Bind, start serving in this event loop; returns the URL (the bound port when 0 was asked).

        Raises:
            WebError: the address cannot be bound.
        """
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, self.port))
            sock.listen(64)
            sock.setblocking(False)
        except (OSError, OverflowError) as e:
            sock.close()
            why = getattr(e, "strerror", None) or str(e)
            raise WebError(f"--web {self.host}:{self.port}: cannot listen there ({why})") from None
        self.port = sock.getsockname()[1]
        if self.hub is not None:
            self._hub_task = asyncio.create_task(self.hub.run(), name="web-snapshots")
        self._server = _Server(self.app, sock)
        self._server.start()
        await self._server.started()
        return self.url

    async def stop(self) -> None:
        if self.hub is not None:
            await self.hub.close()
        if self._server is not None:
            await self._server.stop()
            self._server = None
        if self._hub_task is not None:
            self._hub_task.cancel()
            await asyncio.gather(self._hub_task, return_exceptions=True)
            self._hub_task = None

    # -- the routes ------------------------------------------------------------------------------
    def _q(self) -> str:
        return "" if self.token is None else f"?token={self.token}"

    async def _index(self, request: Request) -> Response:
        config = {"token": self.token, "control_token": self.control_token if self.control else None, "kind": self.scene["kind"]}
        blob = json.dumps(config).replace("</", "<\\/")
        html = (_static("index.html").replace("{{CONFIG}}", blob).replace("{{Q}}", self._q())
                .replace("{{TITLE}}", str(self.scene.get("mission", "mbc-gcs")).replace("<", "&lt;")))
        return HTMLResponse(html, headers={"Cache-Control": "no-store",
                                           "Content-Security-Policy": "default-src 'self'; script-src 'self' 'unsafe-inline' "
                                           "'unsafe-eval'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
                                           "connect-src 'self' ws: wss:; worker-src blob:"})

    async def _plotly_js(self, request: Request) -> Response:
        return FileResponse(self._plotly, media_type="text/javascript", headers={"Cache-Control": "max-age=3600"})

    async def _asset(self, request: Request) -> Response:
        name = request.path_params["name"]
        types = {"app.js": "text/javascript", "style.css": "text/css"}
        if name not in types:
            return PlainTextResponse("not found", status_code=404)
        return Response(_static(name), media_type=types[name], headers={"Cache-Control": "no-store"})

    async def _scene(self, request: Request) -> Response:
        return JSONResponse(self.scene)

    async def _snapshot(self, request: Request) -> Response:
        if self.hub is None:
            return PlainTextResponse("a replay has no live snapshot: see /api/timeline", status_code=404)
        text = self.hub.text or self.hub.snapshot()
        return Response(text, media_type="application/json")

    async def _timeline(self, request: Request) -> Response:
        if self.timeline is None:
            return PlainTextResponse("a live flight has no timeline: see /ws", status_code=404)
        return JSONResponse(self.timeline)

    async def _land_all(self, request: Request) -> Response:
        if self.control is None:
            return PlainTextResponse("the land-all button is off: start mbc-gcs fly with --web-control", status_code=403)
        given = request.headers.get("x-mbc-control", "")
        if not hmac.compare_digest(given.encode(), self.control_token.encode()):
            return PlainTextResponse("no control token", status_code=403)
        self.land_all_calls += 1
        return JSONResponse({"ok": True, "text": self.control()})

    async def _ws(self, ws: WebSocket) -> None:
        if self.hub is None or self.hub.clients >= MAX_CLIENTS:
            await ws.close(code=1013)
            return
        await ws.accept()
        hub = self.hub
        seen = 0
        with hub.client():
            reader = asyncio.create_task(self._drain(ws))
            try:
                while not reader.done():
                    nxt = asyncio.create_task(hub.next(seen))
                    await asyncio.wait({nxt, reader}, return_when=asyncio.FIRST_COMPLETED)
                    if not nxt.done():
                        nxt.cancel()
                        await asyncio.gather(nxt, return_exceptions=True)
                        break
                    got = nxt.result()
                    if got is None:
                        break
                    seen, text = got
                    await asyncio.wait_for(ws.send_text(text), SEND_TIMEOUT_S)
            except (WebSocketDisconnect, TimeoutError, RuntimeError, OSError):
                pass
            finally:
                reader.cancel()
                await asyncio.gather(reader, return_exceptions=True)
                with contextlib.suppress(Exception):
                    await ws.close()

    async def _drain(self, ws: WebSocket) -> None:
        """Read (and ignore) what a page sends: the view is read-only; ends when it goes."""
        with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return


async def serve_until_stopped(view: WebView, say: Callable[[str], Any]) -> None:
    """Serve ``view`` until Ctrl-C or SIGTERM (``replay --web``).

    Raises:
        WebError: the address cannot be served.
    """
    import signal

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    try:
        url = await view.start()
        say(f"web view: {url}  (Ctrl-C stops it)")
        if view.token is not None:
            say("web view: not on the loopback, so every request must carry the token in that URL")
        await stop.wait()
    finally:
        await view.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
