"""``create_app(settings)``: the FastAPI app, with a lifespan that owns the devices, the runner and
the database. Nothing is created at import time."""

from __future__ import annotations

import os
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import anyio.to_thread
from fastapi import Depends, FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocketClose

from service.api import problems
from service.api.deps import Context, Reader
from service.api.routes import exports, health, jobs, offline
from service.devices import build_cell
from service.jobs import CellRunner
from service.loop_thread import LoopThread
from service.metrics import Metrics
from service.settings import Settings, check_safe
from service.store import Store

VERSION = "0.1.0"


class BodyLimit:
    """Answer 413 to a request body larger than ``limit`` bytes, declared or streamed (chunked).

    The body is read here, before the app sees any of it, and handed on whole: a limit enforced
    while the app reads would surface as the app's own parse error instead of a 413."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(scope, receive, send)
            return
        messages: list[Message] = []
        seen = 0
        while True:
            msg = await receive()
            messages.append(msg)
            if msg["type"] != "http.request":
                break  # the client went away; let the app see it
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                await self._reject(scope, receive, send)
                return
            if not msg.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        req = Request(scope, receive)
        resp = problems.problem_response(req, 413, f"the request body is over {self.limit} bytes")
        await resp(scope, receive, send)


class Measure:
    """Count requests by method, route and status, and observe their latency (s)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500  # what the server answers if the app raises before it starts a response

        async def sending(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, sending)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], path, str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)


def _host_of(header: str) -> str:
    """The host of a ``Host`` header, without the port; IPv6 literals lose their brackets."""
    if header.startswith("["):
        return header[1 : header.find("]")] if "]" in header else header
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


class TrustedHost:
    """Starlette's TrustedHost check (exact names, ``*.domain`` wildcards, ``*`` for any), answering
    a foreign ``Host`` with a problem+json 400 like every other error."""

    def __init__(self, app: ASGIApp, allowed_hosts: list[str]) -> None:
        self.app, self.allowed = app, list(allowed_hosts)

    def _ok(self, host: str) -> bool:
        for pattern in self.allowed:
            if pattern == "*" or host == pattern or (pattern.startswith("*.") and host.endswith(pattern[1:])):
                return True
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = _host_of(Headers(scope=scope).get("host", ""))
        if self._ok(host):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await WebSocketClose(code=1008)(scope, receive, send)
            return
        resp = problems.problem_response(
            Request(scope, receive), 400, f"Host {host!r} is not one this service answers to (trusted_hosts)"
        )
        await resp(scope, receive, send)


def create_app(settings: Settings) -> FastAPI:
    """The app for one cell. Refuses unsafe settings (real devices or a public address without tokens)."""
    check_safe(settings)
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.api_threads or os.cpu_count() or 2
        store = Store(settings.database_url)
        cell = build_cell(settings)
        cell_loop = LoopThread(f"cell-{settings.cell}")  # the devices and the jobs live there
        cell_loop.start()
        try:
            await cell_loop.run(cell.connect(settings.device_timeout_s))
            publisher = None
            if settings.mqtt is not None:
                from service.mqtt import MqttPublisher

                publisher = MqttPublisher(settings.mqtt, settings.cell, VERSION)
                await publisher.start()
            runner = CellRunner(store, cell, settings.data_dir, settings.device_timeout_s, metrics, publisher)
            app.state.ctx = Context(settings, store, cell, runner, metrics, publisher)
            await cell_loop.run(runner.start())
            if publisher is not None:
                for job_id in runner.interrupted_at_start:
                    publisher.emit(
                        job_id, "state", {"state": "interrupted", "reason": "the service stopped during the job"}
                    )
            try:
                yield
            finally:
                await runner.shutdown()
                await cell_loop.run(cell.close(settings.device_timeout_s))
                if publisher is not None:
                    await publisher.stop()
        finally:
            cell_loop.stop()
            store.close()

    app = FastAPI(
        title="arcpose",
        version=VERSION,
        lifespan=lifespan,
        dependencies=[Depends(problems.known_query)],
        description="Full-pose robot calibration with the circle-point method. Units: mm and degrees.",
    )
    problems.install(app)
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(offline.router)
    app.include_router(exports.router)

    @app.get("/metrics", response_class=PlainTextResponse, tags=["metrics"])
    def prometheus(request: Request, _: Reader) -> Response:
        """Prometheus metrics, prefixed ``arcpose_``."""
        ctx: Context = request.app.state.ctx
        for state, count in _job_counts(ctx).items():
            metrics.jobs.labels(state).set(count)
        for name, dev in (("robot", ctx.cell.robot), ("tracker", ctx.cell.tracker)):
            metrics.up.labels(name).set(1.0 if dev.state.value in ("ready", "moving", "busy") else 0.0)
        return Response(metrics.render(), media_type="text/plain; version=0.0.4")

    # The dashboard: static files shipped in the package, mounted last so /v1 and /metrics win.
    web = Path(__file__).resolve().parents[1] / "web"
    if (web / "index.html").is_file():
        app.mount("/", StaticFiles(directory=web, html=True), name="dashboard")

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "Last-Event-ID"],
        )
    app.add_middleware(Measure, metrics=metrics)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(TrustedHost, allowed_hosts=settings.trusted_hosts)
    return app


def _job_counts(ctx: Context) -> dict[str, int]:
    from service.sequencer.engine import JobState

    return {s.value: ctx.store.list_jobs(state=s.value, limit=1)[1] for s in JobState}
