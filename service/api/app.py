"""``create_app(settings)``: the FastAPI app, with a lifespan that owns the devices, the runner and
the database. Nothing is created at import time."""

from __future__ import annotations

import gc
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import anyio.to_thread
import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles

from service import __version__
from service.api import problems
from service.api.body import shutdown_parser
from service.api.deps import Context, Reader
from service.api.middleware import BodyLimit, Head, Measure, TrustedHost
from service.api.read_cache import ReadCache, WriteFence
from service.api.routes import (
    audit,
    checks,
    exports,
    health,
    iso9283,
    job_data,
    job_events,
    jobs,
    offline,
    program_filter,
)
from service.app.cell import running_cell
from service.integrations.metrics import Metrics
from service.runner.loop_thread import LoopThread
from service.settings import Settings, check_safe
from service.store import Store

VERSION = __version__


def create_app(settings: Settings, worker_pid: int | None = None) -> FastAPI:
    """The app for one cell. Refuses unsafe settings (real devices or a public address without tokens).

    With ``settings.worker == "process"`` the app is a client of the cell's worker process (forked by
    ``arcpose serve``, whose pid is ``worker_pid``; ``None``: a worker left running, attached to)."""
    check_safe(settings)
    metrics = Metrics()
    reads = ReadCache()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.api_threads or os.cpu_count() or 2
        store = Store(settings.database_url)
        cell = _remote_cell if settings.worker == "process" else _cell_in_process
        try:
            async with cell(app, settings, store, metrics, worker_pid, reads):
                # Everything built so far (the app, its schemas, the models, the cell) lives as long
                # as the service: out of the collector's reach, a full collection no longer walks it
                # and stalls every request for a tenth of a second under load (bench/load.py).
                gc.freeze()
                yield
        finally:
            store.close()
            shutdown_parser()

    app = FastAPI(
        title="arcpose",
        version=VERSION,
        lifespan=lifespan,
        dependencies=[Depends(problems.known_query)],
        description="Full-pose robot calibration with the circle-point method. Units: mm and degrees.",
        docs_url=None,  # served below, behind the read scope, with assets from the package
        redoc_url=None,
        openapi_url=None,
    )
    problems.install(app)
    app.state.openapi_exact = lambda doc: exact_document(doc, settings)
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(job_data.router)
    app.include_router(job_events.router)
    app.include_router(checks.router)
    app.include_router(audit.router)
    app.include_router(offline.router)
    app.include_router(exports.router)
    app.include_router(program_filter.router)
    app.include_router(iso9283.router)

    @app.get("/metrics", response_class=PlainTextResponse, tags=["metrics"])
    def prometheus(request: Request, _: Reader) -> Response:
        """Prometheus metrics, prefixed ``arcpose_``."""
        ctx: Context = request.app.state.ctx
        for state, count in _job_counts(ctx).items():
            metrics.jobs.labels(state).set(count)
        for name, dev in (("robot", ctx.cell.robot), ("tracker", ctx.cell.tracker)):
            metrics.up.labels(name).set(1.0 if dev.state.value in ("ready", "moving", "busy") else 0.0)
        return Response(metrics.render(), media_type="text/plain; version=0.0.4")

    # The API's documents: the spec, Swagger UI and ReDoc, each behind the read scope when tokens
    # are set; their scripts and styles come from the package (service/web/vendor), never a CDN.
    @app.get("/openapi.json", include_in_schema=False)
    def spec(_: Reader) -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False)
    def swagger(_: Reader) -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title="arcpose API",
            swagger_js_url="/vendor/swagger-ui-bundle.js",
            swagger_css_url="/vendor/swagger-ui.css",
            swagger_favicon_url="/vendor/swagger-ui-favicon-32x32.png",
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc(_: Reader) -> HTMLResponse:
        return get_redoc_html(
            openapi_url="/openapi.json",
            title="arcpose API",
            redoc_js_url="/vendor/redoc.standalone.js",
            redoc_favicon_url="/vendor/swagger-ui-favicon-32x32.png",
            with_google_fonts=False,
        )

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
    app.add_middleware(WriteFence, cache=reads)
    app.add_middleware(Head)
    app.add_middleware(Measure, metrics=metrics)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes, timeout_s=settings.body_timeout_s, settings=settings)
    app.add_middleware(TrustedHost, allowed_hosts=settings.trusted_hosts)
    return app


@asynccontextmanager
async def _cell_in_process(
    app: FastAPI, settings: Settings, store: Store, metrics: Metrics, worker_pid: int | None, reads: ReadCache
) -> AsyncIterator[None]:
    """The devices and the runner on a loop thread of this process."""
    cell_loop = LoopThread(f"cell-{settings.cell}")  # the devices and the jobs live there
    cell_loop.start()
    try:
        async with running_cell(settings, store, metrics, on_loop=cell_loop.run) as (cell, runner, publisher):
            app.state.ctx = Context(settings, store, cell, runner, metrics, publisher, reads)
            yield
    finally:
        cell_loop.stop()


@asynccontextmanager
async def _remote_cell(
    app: FastAPI, settings: Settings, store: Store, metrics: Metrics, worker_pid: int | None, reads: ReadCache
) -> AsyncIterator[None]:
    """The devices and the runner in the cell's worker process; the app attaches to it."""
    from service.worker.client import RemotePublisher, RemoteRunner

    runner = RemoteRunner(settings, store, metrics, worker_pid)
    await runner.start()
    publisher = RemotePublisher(runner) if settings.mqtt is not None else None
    app.state.ctx = Context(settings, store, runner.cell, runner, metrics, publisher, reads)
    try:
        yield
    finally:
        await runner.shutdown()


def exact_document(doc: dict, settings: Settings) -> None:
    """Make the OpenAPI document say what this instance does: no security requirement when it
    runs open (no tokens: loopback with the simulated cell), and the cell's own robot and joint
    limits in the job request (one instance serves one cell)."""
    if not settings.tokens:
        doc.get("components", {}).pop("securitySchemes", None)
        for item in doc.get("paths", {}).values():
            for op in item.values():
                op.pop("security", None)
    from service import formats

    try:
        model = formats.robot_from_arg(settings.robot_model)
    except Exception:  # noqa: BLE001 - the lifespan reports a bad model; the document stays general
        return
    schemas = doc.get("components", {}).get("schemas", {})
    limits = [tuple(float(v) for v in row) for row in np.degrees(model.limits)]
    row = {
        "type": "array",
        "minItems": len(limits),
        "maxItems": len(limits),
        "prefixItems": [{"type": "number", "minimum": lo, "maximum": hi} for lo, hi in limits],
        "items": False,
        "description": "one angle per joint (deg), within the cell's joint limits",
    }
    conf = schemas.get("Configurations", {}).get("properties", {})
    if "joints_deg" in conf:
        for choice in conf["joints_deg"].get("anyOf", []):
            if choice.get("type") == "array":
                choice["items"] = row
    job = schemas.get("JobRequest", {}).get("properties", {})
    if "robot" in job:
        job["robot"] = {**job["robot"], "enum": [model.name]}


def _job_counts(ctx: Context) -> dict[str, int]:
    from service.sequencer.engine import JobState

    return {s.value: ctx.store.list_jobs(state=s.value, limit=1)[1] for s in JobState}
