"""The daemon's HTTP side (aiohttp): status page, server-sent events, JSON API, /metrics.

Read-only: only GET/HEAD routes exist (anything else: 405); commands stay with the PLC.

===============================  =============================================================
``/``                            the status page (plain HTML, inline SVG, one small script)
``/static/<file>``               its script and style sheet (package data, no CDN)
``/api/status``                  the status snapshot (schema ``pivotd.status/1``)
``/api/events``                  server-sent events: ``status`` (snapshot), ``state``,
                                 ``progress``, ``result`` (schema ``pivotd.result/1``)
``/api/results?tool=N``          the tool's results (oldest first), last and last good
``/api/reports``                 the newest report folders
``/api/reports/<id>``            a report's summary.json (id: the folder name)
``/api/reports/<id>/files/<f>``  one PNG of a report folder
``/api/image/<x|y>.png``         the running (or last) job's newest overlay of that view
``/metrics``                     Prometheus text exposition (pivotd.web.metrics)
===============================  =============================================================

``http.allow`` is checked per request against the peer address (403 otherwise); with
``http.tls`` the listener speaks HTTPS (TLS 1.2+, client certificates when ``client_ca``).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import math
import re
import ssl
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from pivotd.web.executor import web_executor
from pivotd.web.hub import StatusHub
from pivotd.web.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from pivotd.web.metrics import Metrics
from pivotd.web.statediagram import state_diagram_svg

log = logging.getLogger("pivotd.web")

#: SSE: a comment line this often keeps proxies and the browser from timing out (s)
SSE_KEEPALIVE_S = 15.0
#: events kept per SSE client when it reads slower than they come; then it gets a fresh status
SSE_QUEUE = 256
STATIC_FILES = {"app.js": "application/javascript", "style.css": "text/css",
                "favicon.svg": "image/svg+xml"}
REPORT_FILE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}\.png")
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
                               "style-src 'self'; script-src 'self'; frame-ancestors 'none'",
}


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def _clean(value: Any) -> Any:
    """NaN/inf -> None, recursively (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def dumps(value: Any) -> str:
    return json.dumps(_clean(value), default=_json_default, allow_nan=False,
                      separators=(",", ":"))


def _json(value: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(value), status=status, content_type="application/json",
                        headers={"Cache-Control": "no-store"})


def _error(status: int, message: str) -> web.Response:
    return _json({"error": message, "status": status}, status)


class AllowList:
    """Peer addresses accepted (single addresses or networks); empty: everyone."""

    def __init__(self, entries: Iterable[str]) -> None:
        self.networks = [ipaddress.ip_network(e, strict=False) for e in entries]

    def permits(self, host: str | None) -> bool:
        if not self.networks:
            return True
        if not host:
            return False
        try:
            address = ipaddress.ip_address(host.split("%")[0])
        except ValueError:
            return False
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
            address = address.ipv4_mapped
        return any(address in n for n in self.networks)


def server_ssl_context(cert: Path, key: Path, client_ca: Path | None) -> ssl.SSLContext:
    """TLS 1.2+ server context; with ``client_ca`` a client certificate is required."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.load_cert_chain(str(cert), str(key))
    if client_ca is not None:
        context.verify_mode = ssl.CERT_REQUIRED
        context.load_verify_locations(str(client_ca))
    return context


def _static(name: str) -> bytes:
    return resources.files("pivotd.web").joinpath("static", name).read_bytes()


class StatusServer:
    """The aiohttp application and its listener. ``port`` 0 binds a free port."""

    def __init__(self, hub: StatusHub, metrics: Metrics, *, host: str = "127.0.0.1",
                 port: int = 8020, allow: Iterable[str] = (),
                 ssl_context: ssl.SSLContext | None = None) -> None:
        self.hub = hub
        self.metrics = metrics
        self.host = host
        self.requested_port = port
        self.allow = AllowList(allow)
        self.ssl_context = ssl_context
        self.port: int | None = None
        self._runner: web.AppRunner | None = None
        self._closing = asyncio.Event()
        self._png_cache: dict[tuple[str, str], bytes] = {}
        self._pool: Any = None
        self._pool_failed = False
        self._page = _static("index.html").decode().replace(
            "<!--STATE_DIAGRAM-->", state_diagram_svg())
        self.app = self._make_app()

    @property
    def url(self) -> str:
        scheme = "https" if self.ssl_context else "http"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{scheme}://{host}:{self.port}/"

    def _make_app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        get = app.router.add_get
        get("/", self.page)
        get("/static/{name}", self.static)
        get("/favicon.ico", self.favicon)  # browsers ask for it whatever the page links
        get("/api/status", self.status)
        get("/api/events", self.events)
        get("/api/results", self.results)
        get("/api/reports", self.reports)
        get("/api/reports/{id}", self.report)
        get("/api/reports/{id}/files/{name}", self.report_file)
        get("/api/image/{view}", self.image)
        get("/metrics", self.metrics_page)
        return app

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        if not self.allow.permits(request.remote):
            log.warning("http: refused %s (not in http.allow)", request.remote)
            return _error(403, "forbidden: address not in http.allow")
        try:
            response = await handler(request)
        except web.HTTPException as exc:
            if exc.status >= 400:
                response = _error(exc.status, exc.reason)
                if exc.status == 405:
                    response.headers["Allow"] = "GET, HEAD"
            else:
                raise
        if not response.prepared:
            response.headers.update(SECURITY_HEADERS)
        return response

    # --- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind and serve (OSError when the address cannot be bound)."""
        self._runner = web.AppRunner(self.app, access_log=None, shutdown_timeout=1.0,
                                     handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.requested_port,
                           ssl_context=self.ssl_context, reuse_address=True)
        try:
            await site.start()
        except BaseException:
            await self._runner.cleanup()
            self._runner = None
            raise
        sockets = getattr(site._server, "sockets", None) or []
        self.port = sockets[0].getsockname()[1] if sockets else self.requested_port
        log.info("status page on %s", self.url)

    async def stop(self) -> None:
        self._closing.set()
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        if self._pool is not None:
            pool, self._pool = self._pool, None
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: pool.shutdown(wait=True, cancel_futures=True))

    async def _render(self, image: Any) -> bytes:
        """An overlay as PNG, drawn in a separate low-priority process: drawing holds the
        GIL for tens of ms per image, which would delay the PLC answers of this process's
        event loop (a thread below the loop's priority still takes the GIL from it). If the
        process cannot be started, the low-priority thread does it."""
        loop = asyncio.get_running_loop()
        if self._pool is None and not self._pool_failed:
            try:
                from pivotd.processes import spawn_pool

                self._pool = spawn_pool(1)  # spawned, nice +10, exits with the daemon
            except (OSError, ValueError) as exc:
                log.warning("overlay renderer process not started (%s); using a thread", exc)
                self._pool_failed = True
        if self._pool is not None:
            try:
                return await loop.run_in_executor(self._pool, _render_png, image)
            except Exception as exc:  # BrokenProcessPool, pickling: fall back to the thread
                if self._closing.is_set():
                    raise
                log.warning("overlay renderer process failed (%r); using a thread", exc)
                self._pool_failed = True
                self._pool = None
        return await loop.run_in_executor(web_executor(), _render_png, image)

    # --- handlers --------------------------------------------------------------------------
    async def page(self, request: web.Request) -> web.Response:
        return web.Response(text=self._page, content_type="text/html", charset="utf-8",
                            headers={"Cache-Control": "no-store"})

    async def static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound(reason="no such file")
        return web.Response(body=_static(name), content_type=STATIC_FILES[name],
                            headers={"Cache-Control": "no-cache"})

    async def favicon(self, request: web.Request) -> web.Response:
        return web.Response(body=_static("favicon.svg"), content_type="image/svg+xml",
                            headers={"Cache-Control": "max-age=86400"})

    async def status(self, request: web.Request) -> web.Response:
        return _json(self.hub.snapshot())

    async def metrics_page(self, request: web.Request) -> web.Response:
        body = self.metrics.generate()
        return web.Response(body=body, headers={"Content-Type": METRICS_CONTENT_TYPE})

    async def results(self, request: web.Request) -> web.Response:
        raw = request.query.get("tool")
        if raw is None:
            tools = self.hub.tools()
        else:
            if not re.fullmatch(r"[0-9]{1,5}", raw) or not 1 <= int(raw) <= 65535:
                return _error(400, f"tool: {raw!r} is not a tool id 1..65535")
            tools = [int(raw)]
            if tools[0] not in self.hub.tools():
                return _error(404, f"tool {raw}: no such tool and no results")
        # summaries are JSON-clean already (result_summary); each tool's part is cached
        parts = [await self.hub.results_json_async(t) for t in tools]
        body = b'{"tools":[' + b",".join(parts) + b"]}"
        return web.Response(body=body, content_type="application/json",
                            headers={"Cache-Control": "no-store"})

    async def reports(self, request: web.Request) -> web.Response:
        base = self.hub.report_dir
        try:
            names = sorted((p.name for p in base.iterdir()
                            if self.hub.report_path(p.name) is not None), reverse=True)
        except OSError:
            names = []
        return _json({"reports": names[:100]})

    def _report_folder(self, request: web.Request) -> Path:
        folder = self.hub.report_path(request.match_info["id"])
        if folder is None:
            raise web.HTTPNotFound(reason="no such report")
        return folder

    async def report(self, request: web.Request) -> web.Response:
        folder = self._report_folder(request)
        try:
            text = (folder / "summary.json").read_text()
        except OSError:
            raise web.HTTPNotFound(reason="report has no summary.json") from None
        return web.Response(text=text, content_type="application/json",
                            headers={"Cache-Control": "no-store"})

    async def report_file(self, request: web.Request) -> web.Response:
        folder = self._report_folder(request)
        name = request.match_info["name"]
        path = folder / name
        if not REPORT_FILE.fullmatch(name) or path.resolve().parent != folder \
                or not path.is_file():
            raise web.HTTPNotFound(reason="no such file in the report")
        return web.Response(body=path.read_bytes(), content_type="image/png",
                            headers={"Cache-Control": "max-age=3600"})

    async def image(self, request: web.Request) -> web.Response:
        view = request.match_info["view"].removesuffix(".png")
        if view not in ("x", "y"):
            raise web.HTTPNotFound(reason="view must be x or y")
        live = self.hub.live_images()
        if live is None:
            info = self.hub.image_info()
            if info is None:
                raise web.HTTPNotFound(reason="no image yet")
            raise web.HTTPFound(info[view])
        key, pair = live
        png = self._png_cache.get((key, view))
        if png is None:
            png = await self._render(pair[view])
            self._png_cache = {k: v for k, v in self._png_cache.items() if k[0] == key}
            self._png_cache[(key, view)] = png
        return web.Response(body=png, content_type="image/png",
                            headers={"Cache-Control": "no-store"})

    async def events(self, request: web.Request) -> web.StreamResponse:
        """Server-sent events: a ``status`` event at once, then every hub event."""
        queue: asyncio.Queue[tuple[str, Any]] = asyncio.Queue(SSE_QUEUE)

        def listener(kind: str, payload: dict[str, Any]) -> None:
            try:
                queue.put_nowait((kind, payload))
            except asyncio.QueueFull:  # a slow reader: drop, then resync with a status
                with contextlib.suppress(asyncio.QueueEmpty):
                    while True:
                        queue.get_nowait()
                queue.put_nowait(("status", self.hub.snapshot()))

        response = web.StreamResponse(headers={
            "Content-Type": "text/event-stream", "Cache-Control": "no-store",
            "X-Accel-Buffering": "no", **SECURITY_HEADERS})
        await response.prepare(request)
        self.hub.add_listener(listener)
        closing = asyncio.ensure_future(self._closing.wait())
        try:
            await response.write(_sse("status", self.hub.snapshot(), retry_ms=2000))
            while not self._closing.is_set():
                getter = asyncio.ensure_future(queue.get())
                done, _ = await asyncio.wait({getter, closing}, timeout=SSE_KEEPALIVE_S,
                                             return_when=asyncio.FIRST_COMPLETED)
                if getter not in done:
                    getter.cancel()
                    if not self._closing.is_set():
                        await response.write(b": keepalive\n\n")
                    continue
                kind, payload = getter.result()
                await response.write(_sse(kind, payload))
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            closing.cancel()
            self.hub.remove_listener(listener)
        return response


def _sse(kind: str, payload: Any, retry_ms: int | None = None) -> bytes:
    head = f"retry: {retry_ms}\n" if retry_ms else ""
    return f"{head}event: {kind}\ndata: {dumps(payload)}\n\n".encode()


def _render_png(image: Any) -> bytes:
    """An overlay (drawn as in the report folder) or a plain array, as PNG bytes."""
    import cv2
    import numpy as np

    from pivotd.daemon.reports import draw_overlay
    from pivotd.procedure.overlay import OverlayImage

    picture = draw_overlay(image) if isinstance(image, OverlayImage) else np.asarray(image)
    ok, buf = cv2.imencode(".png", picture, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
