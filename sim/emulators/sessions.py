"""The client sessions of an emulator's server, so that ``aclose()`` ends every one of them."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Coroutine, Iterator
from typing import Any


class Sessions:
    """An emulator's listening server (if any), its session tasks, and how to cut each link."""

    def __init__(self) -> None:
        self.server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()
        self._closers: set[Callable[[], None]] = set()

    async def listen(self, client: Callable[..., Coroutine[Any, Any, None]], host: str, port: int) -> tuple[str, int]:
        """Serve TCP on ``host``:``port`` (0: a free port) with ``client(reader, writer)`` per
        connection; the address it listens on."""
        self.server = await asyncio.start_server(client, host, port)
        return self.server.sockets[0].getsockname()[:2]

    @contextlib.contextmanager
    def session(self, close: Callable[[], None]) -> Iterator[None]:
        """Around the body of a session task: ``close`` cuts its link, at the end or on aclose()."""
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self._closers.add(close)
        try:
            yield
        finally:
            self._closers.discard(close)
            close()
            self._tasks.discard(task)

    def spawn(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task:
        """A session task that no server accepted (a serial line)."""
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def aclose(self) -> None:
        """Stop listening, cut every link, end every session task."""
        if self.server is not None:
            self.server.close()
        for close in list(self._closers):
            close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.server is not None:
            await self.server.wait_closed()
            self.server = None
