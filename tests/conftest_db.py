"""Database and server fixtures for the store, durability and service tests (a pytest plugin).

Load it from ``tests/conftest.py`` with ``pytest_plugins = ["conftest_db"]``.

- ``store_url``: a fresh, empty database URL, parametrized over ``sqlite`` (a file in the test's
  temporary directory) and ``postgresql`` (a schema of its own in a database made for this run).
- ``pg_url``: the same, PostgreSQL only.
- ``server``: a factory that starts ``arcpose serve`` as a real subprocess on a free loopback
  port, with a config file and (by default) a temporary SQLite database; it waits for
  ``/v1/health`` and kills the process on teardown.

PostgreSQL is ``ARCPOSE_TEST_PG_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``);
each run creates its own database ``arcpose_test_<random>`` through it and drops it at the end,
so parallel runs never share tables. When PostgreSQL does not answer, its tests are skipped with
the reason, except in CI (``CI`` set), where they fail: CI must run them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

PG_ADMIN_URL = os.environ.get("ARCPOSE_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
BACKENDS = ("sqlite", "postgresql")
REPO = Path(__file__).resolve().parents[1]


# -- PostgreSQL ---------------------------------------------------------------------------------


def _pg_unavailable(reason: str) -> None:
    msg = f"PostgreSQL at {PG_ADMIN_URL} is not usable: {reason}"
    if os.environ.get("CI"):
        pytest.fail(f"{msg} (CI is set, so PostgreSQL tests must run)", pytrace=False)
    pytest.skip(f"{msg}; set ARCPOSE_TEST_PG_URL or start PostgreSQL to run these tests")


def _with_database(url: str, database: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).set(database=database).render_as_string(hide_password=False)


@pytest.fixture(scope="session")
def pg_database() -> Iterator[str]:
    """A database of this run's own (``arcpose_test_<random>``), dropped at the end of the session."""
    from sqlalchemy import create_engine, text

    name = f"arcpose_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # noqa: BLE001 - any failure to get a database is "not usable"
        admin.dispose()
        _pg_unavailable(f"{type(exc).__name__}: {str(exc).splitlines()[0]}")
    try:
        yield _with_database(PG_ADMIN_URL, name)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def pg_url(pg_database: str) -> str:
    """An empty schema of this test's own in the run's database, as the URL's search_path."""
    from sqlalchemy import create_engine, text

    schema = f"t_{uuid.uuid4().hex[:12]}"
    eng = create_engine(pg_database, isolation_level="AUTOCOMMIT")
    with eng.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    eng.dispose()
    from sqlalchemy.engine import make_url

    url = make_url(pg_database).update_query_dict({"options": f"-csearch_path={schema}"})
    return url.render_as_string(hide_password=False)


# -- either backend -----------------------------------------------------------------------------


@pytest.fixture(params=BACKENDS)
def store_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh, empty database: SQLite in a temporary file, or a new PostgreSQL schema."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'arcpose.sqlite'}"
    return request.getfixturevalue("pg_url")


# Both backends, PostgreSQL only with ``-m slow``: for long tests whose subject is not the database.
PG_SLOW = pytest.mark.parametrize(
    "store_url", ["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)], indirect=True
)
# The same, the other way round: for the two kill -9 tests, each of which runs in the default suite
# on one backend (test_durability on PostgreSQL, test_crash_short on SQLite) and on both with -m slow.
SQLITE_SLOW = pytest.mark.parametrize(
    "store_url", [pytest.param("sqlite", marks=pytest.mark.slow), "postgresql"], indirect=True
)


def backend(url: str) -> str:
    return "postgresql" if url.startswith("postgresql") else "sqlite"


# -- a real server in a subprocess ------------------------------------------------------------

# Runs ``arcpose serve`` in this interpreter with the sim robot instrumented: every connect,
# move start, move end and stop is appended (line-buffered, so it survives kill -9) to the file
# named by ARCPOSE_TEST_PROBE, with the robot's true joint angles at that moment. The API has no
# view of the sim robot's position, and tests must see whether (and where) it moved.
PROBE = r"""
import json, os, sys, time
from sim.robot import SimRobot

_log = open(os.environ["ARCPOSE_TEST_PROBE"], "a", buffering=1, encoding="utf-8")


def _rec(kind, robot, **kw):
    # "pid" is the service's process group (the API and the cell's worker process it forked).
    row = {"t": time.time(), "pid": os.getpgrp(), "kind": kind, "joints_deg": list(robot.actual_joints_deg), **kw}
    _log.write(json.dumps(row) + "\n")


_connect, _move, _stop = SimRobot.connect, SimRobot.move_joints, SimRobot.stop


async def connect(self, timeout_s):
    await _connect(self, timeout_s)
    _rec("connect", self)


async def move_joints(self, target_deg, speed_deg_s, timeout_s):
    _rec("move", self, target_deg=[float(v) for v in target_deg])
    try:
        await _move(self, target_deg, speed_deg_s, timeout_s)
    finally:
        _rec("moved", self)


async def stop(self, timeout_s):
    await _stop(self, timeout_s)
    _rec("stop", self)


SimRobot.connect, SimRobot.move_joints, SimRobot.stop = connect, move_joints, stop
from service.console import main

sys.exit(main(sys.argv[1:]))
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def write_config(path: Path, settings: dict[str, Any]) -> Path:
    """A cell config: top-level keys first, then one table per nested dict (``sim``, ``tracker``...)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in settings.items() if not isinstance(v, dict)]
    for table, values in settings.items():
        if isinstance(values, dict):
            lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _arcpose_command() -> list[str]:
    script = Path(sys.executable).with_name("arcpose")
    if script.is_file():
        return [str(script)]
    found = shutil.which("arcpose")
    return [found] if found else [sys.executable, "-m", "service.console"]


@dataclass
class Server:
    """One ``arcpose serve`` subprocess, restartable on the same config (and so the same database)."""

    workdir: Path
    config: Path
    database_url: str
    env: dict[str, str]
    probe: Path | None = None
    proc: subprocess.Popen | None = None
    port: int = 0
    starts: int = 0
    groups: list[int] = field(default_factory=list)  # the process group of each start (API and worker)
    log: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log = self.workdir / "server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kw.pop("timeout", 10.0), **kw)

    def start(self, timeout_s: float = 60.0) -> Server:
        """Start (or restart) on a new free port and wait until ``/v1/health`` answers."""
        assert self.proc is None or self.proc.poll() is not None, "the server is still running"
        self.port = free_port()
        self.starts += 1
        args = ["serve", "--config", str(self.config), "--port", str(self.port), "--log-level", "info"]
        cmd = [sys.executable, "-c", PROBE, *args] if self.probe else [*_arcpose_command(), *args]
        with self.log.open("a", encoding="utf-8") as out:
            out.write(f"\n--- start {self.starts}: {' '.join(args)}\n")
            out.flush()
            self.proc = subprocess.Popen(
                cmd, cwd=self.workdir, env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        self.groups.append(self.proc.pid)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"arcpose serve exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"arcpose serve did not answer /v1/health in {timeout_s} s:\n{self.log_tail()}")
            time.sleep(0.05)

    def send(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def kill(self) -> int:
        """kill -9 of the service (the API and the cell's worker: its process group), and reap it."""
        assert self.proc is not None
        self.kill_group()
        return self.proc.wait(10)

    def kill_group(self, pgid: int | None = None) -> None:
        """SIGKILL to process group ``pgid`` (default: the latest start's)."""
        try:
            os.killpg(self.groups[-1] if pgid is None else pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def worker_pid(self, timeout_s: float = 10.0) -> int:
        """The pid of the cell's worker process of the latest start (a child of the API)."""
        deadline = time.monotonic() + timeout_s
        while True:
            kids = Path(f"/proc/{self.pid}/task/{self.pid}/children").read_text().split()
            if kids:
                return int(kids[0])
            if time.monotonic() > deadline:
                raise AssertionError("the server has no worker process")
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        """Send ``sig`` and wait for the exit; kill -9 if it takes longer than ``timeout_s``."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill_group()
                self.proc.wait(10)
                raise
        return self.proc.returncode

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def probe_rows(self, pid: int | None = None) -> list[dict[str, Any]]:
        """What the instrumented sim robot did (all starts, or only process ``pid``)."""
        if self.probe is None or not self.probe.exists():
            return []
        rows = [json.loads(line) for line in self.probe.read_text(encoding="utf-8").splitlines() if line.strip()]
        return [r for r in rows if pid is None or r["pid"] == pid]

    def log_tail(self, lines: int = 40) -> str:
        return "\n".join(self.log.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])


@pytest.fixture
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Factory: ``server(database_url=None, real_time_factor=None, probe=False, env=None, start=True,
    **settings)`` -> a started :class:`Server`. ``settings`` go into the TOML config (nested dicts
    become tables, e.g. ``sim={"seed": 3}``); ``env`` adds environment variables (the caller's
    ``ARCPOSE_*`` variables are not inherited). Every server is killed on teardown."""
    started: list[Server] = []

    def make(
        database_url: str | None = None,
        real_time_factor: float | None = None,
        probe: bool = False,
        env: dict[str, str] | None = None,
        start: bool = True,
        **settings: Any,
    ) -> Server:
        work = tmp_path_factory.mktemp("server")
        db = database_url or f"sqlite:///{work / 'arcpose.sqlite'}"
        sim = {"seed": 0, **settings.pop("sim", {})}
        if real_time_factor is not None:
            sim["real_time_factor"] = float(real_time_factor)
        conf = {"cell": "cell-1", "database_url": db, "data_dir": str(work / "data"), "report_plots": False}
        conf |= {**settings, "sim": sim}  # report_plots=True where a test asks for the PNGs
        base_env = {k: v for k, v in os.environ.items() if not k.startswith("ARCPOSE_")}
        base_env["PYTHONPATH"] = os.pathsep.join([str(REPO), base_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        base_env["PYTHONUNBUFFERED"] = "1"
        srv = Server(work, write_config(work / "cell.toml", conf), db, {**base_env, **(env or {})})
        if probe:
            srv.probe = work / "robot-probe.jsonl"
            srv.env["ARCPOSE_TEST_PROBE"] = str(srv.probe)
        started.append(srv)
        return srv.start() if start else srv

    yield make
    for srv in started:  # every start's group: a worker may outlive its API (an API-only kill)
        for pgid in srv.groups:
            srv.kill_group(pgid)
        if srv.proc is not None:
            srv.proc.wait(10)
