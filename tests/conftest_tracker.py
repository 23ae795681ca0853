"""Test support for the transports, tracker drivers and emulators.

As a pytest plugin (``pytest_plugins = ["conftest_tracker"]`` in ``tests/conftest.py``) it adds
the real-hardware options::

    --tracker-url URL       run the real-hardware tracker tests against this instrument
    --tracker-driver NAME   its driver (default emscon)

Without them (or before the plugin is registered) those tests are skipped. The helpers below
are imported by the test modules directly:

- :func:`run`: ``asyncio.run`` with a time limit, failing if the coroutine leaves tasks or
  threads behind;
- :class:`ScriptedPeer`: a loopback TCP peer that expects exact request bytes and answers with
  exact reply bytes (pymeasure's ``expected_protocol``, over a real socket), whole or one byte at
  a time.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import pytest


def pytest_addoption(parser):
    group = parser.getgroup("arcpose hardware")
    group.addoption("--tracker-url", default=None, help="URL of a real tracker for the hardware tests")
    group.addoption("--tracker-driver", default="emscon", help="driver of --tracker-url (default emscon)")


def hardware_tracker(request, driver: str) -> str:
    """The ``--tracker-url`` to test ``driver`` against, or skip."""
    url = request.config.getoption("--tracker-url", default=None)
    if not url:
        pytest.skip("real-hardware test: give --tracker-url (and --tracker-driver)")
    if request.config.getoption("--tracker-driver", default="emscon") != driver:
        pytest.skip(f"--tracker-driver is not {driver}")
    return url


def run(coro, limit_s: float = 10.0):
    """Run ``coro`` with a hard time limit; fail if tasks, threads or child processes outlive it
    (the one leak-checking runner of the device tests, in robot_options)."""
    from robot_options import run as run_checked

    return run_checked(coro, limit_s)


class ScriptedPeer:
    """A TCP server on 127.0.0.1 that plays ``script``: for each ``(expected, reply)`` it reads
    ``len(expected)`` bytes, records a mismatch if they differ, and writes ``reply``.

    ``byte_at_a_time`` writes each reply one byte per write, with a drain and a short sleep in
    between, so the client really receives it in pieces. After the script it waits for the
    client to close (or, with ``close_after``, closes itself).
    """

    def __init__(self, script: Sequence[tuple[bytes, bytes]], *, byte_at_a_time: bool = False, close_after=False):
        self.script = list(script)
        self.byte_at_a_time = byte_at_a_time
        self.close_after = close_after
        self.mismatches: list[str] = []
        self.received: list[bytes] = []
        self.port = 0
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()

    @property
    def url(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    async def __aenter__(self) -> ScriptedPeer:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc) -> None:
        self._server.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._tasks.add(asyncio.current_task())
        try:
            for expected, reply in self.script:
                got = await reader.readexactly(len(expected)) if expected else b""
                self.received.append(got)
                if got != expected:
                    self.mismatches.append(f"expected {expected!r}, got {got!r}")
                if self.byte_at_a_time:
                    for b in reply:
                        writer.write(bytes([b]))
                        await writer.drain()
                        await asyncio.sleep(0.0005)
                else:
                    writer.write(reply)
                    await writer.drain()
            if not self.close_after:
                await reader.read()  # until the client closes
        except (asyncio.IncompleteReadError, ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.transport.abort()
            self._tasks.discard(asyncio.current_task())
