"""LiveServer: the live view's web server (aiohttp), in its own thread with its own event loop.

It serves the page and its static files and, on ``/events``, a server-sent event stream per open page: every
`tick_s` seconds the page's cursor reads the hub's news (launch.live.hub) and, when there is any, sends it as
one JSON event. A page that reads slowly only holds up its own stream (its next news is read after its last
write went), so the run never waits for a browser. With a token (secure mode, or a host other than loopback)
every request must carry ``?token=...``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import secrets
import socket
import threading
from importlib import resources
from typing import Any

from aiohttp import web

from launch.live.hub import Cursor, LiveHub, is_loopback

log = logging.getLogger("falconet.live")

STATIC = ("index.html", "live.js", "live.css")
KEEPALIVE_S = 15.0  # seconds without news after which an event stream gets a comment line
_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}


class LiveServer:
    """Serve `hub` on host:port (port 0: a free one) until `close()`.

    Args:
        hub: what the pages show.
        host, port: where to listen. A host other than loopback needs to be given explicitly (the caller's
            --live HOST:PORT) and always gets a token.
        secure: require a token in the URL also on loopback.
        tick_s: seconds between two looks at the hub for each open page.
    """

    def __init__(self, hub: LiveHub, host: str = "127.0.0.1", port: int = 0, secure: bool = False, tick_s: float = 1.0):
        self.hub, self.tick_s = hub, float(tick_s)
        self.token = secrets.token_urlsafe(18) if secure or not is_loopback(host) else None
        self._files = {name: (resources.files("launch.live") / "static" / name).read_bytes() for name in STATIC}
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise ValueError(f"--live: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._sock.listen(16)
        self.host, self.port = host, int(self._sock.getsockname()[1])
        self._loop = asyncio.new_event_loop()
        self._stopping: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="falconet-live", daemon=True)
        self._thread.start()
        if not self._ready.wait(30.0):
            raise RuntimeError(f"the live view's server on {host}:{self.port} did not start")

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def close(self) -> None:
        """Stop serving (open event streams end) and join the server thread."""
        if self._thread.is_alive() and self._stopping is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
            self._thread.join(10.0)

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the server thread

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stopping = asyncio.Event()
        app = web.Application(middlewares=[self._check_token])
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/events", self._events)
        app.router.add_get("/state", self._state)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=0.5)
        await runner.setup()
        await web.SockSite(runner, self._sock).start()
        self._ready.set()
        await self._stopping.wait()
        await runner.cleanup()

    @web.middleware
    async def _check_token(self, request: web.Request, handler: Any) -> web.StreamResponse:
        if self.token is not None and not hmac.compare_digest(request.query.get("token", ""), self.token):
            return web.Response(status=403, text="forbidden: this live view needs ?token=... (printed at start)")
        return await handler(request)

    async def _index(self, request: web.Request) -> web.Response:
        return self._file("index.html")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in self._files:
            raise web.HTTPNotFound()
        return self._file(name)

    def _file(self, name: str) -> web.Response:
        suffix = name[name.rfind(".") :]
        return web.Response(body=self._files[name], content_type=_TYPES[suffix], headers={"Cache-Control": "no-cache"})

    async def _state(self, request: web.Request) -> web.Response:
        """Everything the hub holds, as one JSON object (what a new page's first event carries)."""
        return web.json_response(self.hub.news(Cursor()) or {})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        response = web.StreamResponse(
            headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
        )
        await response.prepare(request)
        cursor = Cursor()
        self.hub.readers += 1
        assert self._stopping is not None
        quiet = 0.0  # seconds since the last write
        try:
            while not self._stopping.is_set():
                news = self.hub.news(cursor)
                if news is not None:
                    await response.write(b"data: " + json.dumps(news, separators=(",", ":")).encode() + b"\n\n")
                    quiet = 0.0
                elif quiet >= KEEPALIVE_S:  # a comment line: keeps proxies from closing, finds closed pages
                    await response.write(b":\n\n")
                    quiet = 0.0
                quiet += self.tick_s
                try:
                    await asyncio.wait_for(self._stopping.wait(), self.tick_s)
                except asyncio.TimeoutError:
                    pass
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.hub.readers -= 1
        return response
