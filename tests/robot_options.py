"""Test support for the robot drivers and their emulators.

As a pytest plugin (``pytest_plugins = ["robot_options"]`` in ``tests/conftest.py``) it adds the
real-hardware options::

    --robot-host HOST       run the real-hardware robot tests against this controller
    --robot-driver NAME     its driver: ur (default) or modbus
    --robot-port PORT       modbus port (default 502)
    --robot-map MAP.toml    modbus register map (default: the shipped example)

Without them (or before the plugin is registered) those tests are skipped; they only read the
joints, never move. The helpers below are imported by the test modules directly:

- :func:`run`: ``asyncio.run`` with a time limit, failing if the coroutine leaves tasks, threads
  or child processes behind;
- :func:`loopback_host`: a fresh loopback address per UR emulator (127.0.0.2, 127.0.0.3, ...;
  ur-rtde's ports are fixed, so parallel emulators need addresses of their own).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import itertools
import multiprocessing
import os
import threading
import time

import pytest


def pytest_addoption(parser):
    group = parser.getgroup("arcpose robot hardware")
    group.addoption("--robot-host", default=None, help="address of a real robot controller for the hardware tests")
    group.addoption("--robot-driver", default="ur", help="driver of --robot-host: ur (default) or modbus")
    group.addoption("--robot-port", type=int, default=None, help="modbus port of --robot-host (default 502)")
    group.addoption("--robot-map", default=None, help="modbus register map of --robot-host")


def hardware_robot(request, driver: str) -> dict:
    """The ``--robot-*`` options for ``driver``, or skip."""
    host = request.config.getoption("--robot-host", default=None)
    if not host:
        pytest.skip("real-hardware test: give --robot-host (and --robot-driver)")
    if request.config.getoption("--robot-driver", default="ur") != driver:
        pytest.skip(f"--robot-driver is not {driver}")
    return {
        "host": host,
        "port": request.config.getoption("--robot-port", default=None),
        "map": request.config.getoption("--robot-map", default=None),
    }


_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
_block = int(_worker[2:]) if _worker[2:].isdigit() else 0
_hosts = itertools.count(2)


def loopback_host() -> str:
    """127.0.B.N with B the xdist worker and N counting up from 2 (wrapping before 255)."""
    n = next(_hosts)
    return f"127.0.{_block + (n - 2) // 250}.{2 + (n - 2) % 250}"


def _children() -> set[int]:
    try:
        with open(f"/proc/{os.getpid()}/task/{os.getpid()}/children") as f:
            return {int(p) for p in f.read().split()}
    except OSError:
        return set()


def _fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def run(coro, limit_s: float = 15.0, check_fds: bool = False):
    """Run ``coro`` with a hard time limit; fail if tasks, threads or child processes (and, with
    ``check_fds``, file descriptors) outlive it."""
    if check_fds:
        gc.collect()
    threads_before = set(threading.enumerate())
    children_before = _children() | {p.pid for p in multiprocessing.active_children()}
    fds_before = _fds() if check_fds else set()

    async def main():
        async with asyncio.timeout(limit_s):
            result = await coro
        me = asyncio.current_task()
        deadline = time.monotonic() + 1.0
        while (
            left := {t for t in asyncio.all_tasks() if t is not me and not t.done()}
        ) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert not left, f"tasks left behind: {left}"
        return result

    result = asyncio.run(main())
    deadline = time.monotonic() + 2.0
    while (extra := set(threading.enumerate()) - threads_before) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not extra, f"threads left behind: {extra}"
    while (procs := _children() - children_before) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not procs, f"child processes left behind: {procs}"
    while check_fds:
        gc.collect()
        fds = _fds() - fds_before
        if not fds:
            break
        if time.monotonic() > deadline:
            links = {}
            for fd in fds:
                with contextlib.suppress(OSError):
                    links[fd] = os.readlink(f"/proc/self/fd/{fd}")
            raise AssertionError(f"file descriptors left behind: {links}")
        time.sleep(0.02)
    return result
