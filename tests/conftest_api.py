"""pytest plugin for the REST service tests: the app on the simulated cell, clients on it, and a
real uvicorn server on a free loopback port.

Every app gets its own SQLite database and data folder under ``tmp_path``; no ``ARCPOSE_*``
variable of the caller's environment leaks in. The sim cell is the real device here (instant
clock unless a test asks for ``sim={"real_time_factor": ...}``).

Fixtures:
- ``api_settings(**overrides)``: a factory of Settings for a fresh database and data folder;
- ``app``: an app whose lifespan is running (devices connected, runner started);
- ``client``: an ``httpx.AsyncClient`` on ``app`` through ``httpx.ASGITransport``;
- ``api``: an async context manager factory, ``async with api(**overrides) as (app, client)``;
- ``live_server``: a factory of a real uvicorn server in a thread, ``with live_server(**o) as url``.

Job bodies: ``small_job()`` is a planned job that succeeds on the sim in about two seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from service.api.app import create_app
from service.settings import Settings, load_settings

TERMINAL = ("succeeded", "failed", "cancelled", "interrupted")
READ, OPERATE, ADMIN = "read-token-0123456789", "operate-token-0123456789", "admin-token-0123456789"
TOKENS = [
    {"name": "reader", "token": READ, "scopes": ["read"]},
    {"name": "operator", "token": OPERATE, "scopes": ["operate"]},
    {"name": "ops", "token": OPERATE + "-and-read", "scopes": ["read", "operate"]},
    {"name": "root", "token": ADMIN, "scopes": ["admin"]},
]


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def small_job(**extra: Any) -> dict[str, Any]:
    """A planned job the sim finishes quickly: 8 calibration + 3 validation sweeps of 4 points."""
    body: dict[str, Any] = {
        "robot": "ha06",
        "configurations": {"planned": {"count": 8, "pool": 30}},
        "validation": {"planned": {"count": 3, "pool": 30}},
        "sweep": {"points": 4, "step_deg": 20},
        "settle_s": 0,
    }
    body.update(extra)
    return body


async def wait_for(client: httpx.AsyncClient, job_id: str, states=TERMINAL, timeout_s: float = 60.0, **kw) -> dict:
    """Poll the job until its state is one of ``states``; its last JobOut."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = await client.get(f"/v1/jobs/{job_id}", **kw)
        assert r.status_code == 200, r.text
        job = r.json()
        if job["state"] in states:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['state']} after {timeout_s} s, not in {states}")
        await asyncio.sleep(0.02)


async def wait_engine(app: FastAPI, job_id: str, timeout_s: float = 30.0) -> None:
    """Until the cell's runner has an engine for the job. A claimed job is ``running`` in the store
    while the runner still resolves its plan, and cannot be paused or cancelled until then (see
    test_api.py::test_a_job_being_planned_can_be_cancelled)."""
    deadline = time.monotonic() + timeout_s
    while app.state.ctx.runner.engine_for(job_id) is None:
        if time.monotonic() > deadline:
            raise AssertionError(f"no engine for job {job_id}")
        await asyncio.sleep(0.01)


async def wait_idle(app: FastAPI, timeout_s: float = 30.0) -> None:
    """Until the cell's runner holds no job (its last events are committed)."""
    deadline = time.monotonic() + timeout_s
    while app.state.ctx.runner.current is not None:
        if time.monotonic() > deadline:
            raise AssertionError("the runner is still busy")
        await asyncio.sleep(0.02)


@pytest.fixture(scope="session")
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def clean_env(monkeypatch) -> None:
    for name in list(os.environ):
        if name.upper().startswith("ARCPOSE_"):
            monkeypatch.delenv(name)


@pytest.fixture
def api_settings(tmp_path: Path, clean_env) -> Callable[..., Settings]:
    counter = iter(range(1_000_000))

    def make(**overrides: Any) -> Settings:
        k = next(counter)
        base = {
            "database_url": f"sqlite:///{tmp_path / f'arcpose-{k}.sqlite'}",
            "data_dir": tmp_path / f"data-{k}",
            "worker": "thread",  # the app embedded here: its devices on a thread (no fork)
            "report_plots": False,  # PNGs only where a test asks for them: report_plots=True
        }
        return load_settings(None, **{**base, **overrides})

    return make


@contextlib.asynccontextmanager
async def running_app(settings: Settings) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver", timeout=60) as client:
            yield app, client


@pytest.fixture
def api(api_settings):
    """``async with api(**settings_overrides) as (app, client): ...``"""

    def make(**overrides: Any):
        return running_app(api_settings(**overrides))

    return make


@pytest.fixture
async def app_client(api) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    async with api() as pair:
        yield pair


@pytest.fixture
def app(app_client) -> FastAPI:
    return app_client[0]


@pytest.fixture
def client(app_client) -> httpx.AsyncClient:
    return app_client[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve_in_thread(settings: Settings) -> Iterator[str]:
    """A real uvicorn server for ``settings`` on a free loopback port, in a thread; its URL."""
    app = create_app(settings)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
        assert not thread.is_alive(), "uvicorn did not stop"


@contextlib.contextmanager
def serve_in_subprocess(tmp: Path, env: dict[str, str] | None = None, timeout_s: float = 60.0) -> Iterator[str]:
    """``arcpose serve`` in a child process on a free loopback port, with the database and data
    folder under ``tmp`` and ``ARCPOSE_*`` overrides in ``env``; its URL. Stopped with SIGTERM
    (SIGKILL if it does not stop). ``proc`` of the yielded URL's server is ``serve_in_subprocess.proc``."""
    import subprocess
    import sys

    port = free_port()
    clean = {k: v for k, v in os.environ.items() if not k.upper().startswith("ARCPOSE_")}
    child_env = {
        **clean,
        "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
        "ARCPOSE_DATABASE_URL": f"sqlite:///{tmp / 'arcpose.sqlite'}",
        "ARCPOSE_DATA_DIR": str(tmp / "data"),
        "ARCPOSE_REPORT_PLOTS": "false",  # PNGs only where a test asks for them
        **(env or {}),
    }
    log = open(tmp / "serve.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.console", "serve", "--port", str(port), "--log-level", "warning"],
        cwd=tmp,
        env=child_env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its group: the API and the cell's worker
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"arcpose serve exited {proc.returncode}: {(tmp / 'serve.log').read_text()}")
            try:
                if httpx.get(f"{url}/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("arcpose serve did not answer")
            time.sleep(0.05)
        serve_in_subprocess.proc = proc
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        log.close()


@pytest.fixture
def live_server(api_settings):
    """``with live_server(**settings_overrides) as base_url: ...``"""

    def make(**overrides: Any):
        return serve_in_thread(api_settings(**overrides))

    return make
