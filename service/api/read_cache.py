"""The encoded answers of a running job's hot read routes, kept until the job changes.

Fifty dashboards watching one job ask for the same job, points page and pose list many times
between two of its events. While the job runs in this cell, everything those routes show changes
only with an event, and every event of the job passes through the runner's tail (after its
commit). So an answer is kept under the tail's position at the moment its query began, and
served again to any request that sees the same position:

- a later event moves the position: the next request queries the store again;
- the position is read *before* the query, so a kept answer is never older than its position;
- a request that writes (any method but GET and HEAD) through this API moves a fence, at its
  start and at its end (:class:`WriteFence`): what a client wrote, it reads back at once;
- an answer is kept ``MAX_AGE_S`` at most, whatever the position: a change that no event
  announces (another instance on the same database, say) shows within that time;
- a job that is not running here is never kept: every request queries the store.

Only routes of the job's own data use it (the job, its points, its poses): the job list and the
cell also change with other instances' work and are cheap anyway.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from service.runner.events import EventTail

READS = frozenset({"GET", "HEAD"})


class ReadCache:
    """Encoded JSON answers by route key, each under the (fence, tail position) it was read at."""

    MAX_AGE_S = 1.0  # s, the longest an answer is served again
    MAX_ENTRIES = 512
    MAX_BYTES = 32 * 1024 * 1024  # all kept answers together (a 5,000-point page: about 1 MB, not measured)

    def __init__(self) -> None:
        self._entries: dict[str, tuple[tuple[int, int], float, bytes]] = {}
        self._bytes = 0
        self._fence = 0
        self._lock = threading.Lock()  # answers are built in the thread pool

    @property
    def kept_bytes(self) -> int:
        """The size of every answer kept now (bytes)."""
        return self._bytes

    def write_seen(self) -> None:
        """A request that may write began or ended: nothing kept before it is served again."""
        with self._lock:
            self._fence += 1
            self._entries.clear()
            self._bytes = 0

    def version(self, tail: EventTail, job_id: str) -> tuple[int, int] | None:
        """What an answer about ``job_id`` read now is kept under; None when it is not to be kept
        (the job is not running here)."""
        position = tail.position(job_id)
        return None if position is None else (self._fence, position)

    def get(self, key: str, version: tuple[int, int]) -> bytes | None:
        entry = self._entries.get(key)
        if entry is None or entry[0] != version or time.monotonic() - entry[1] > self.MAX_AGE_S:
            return None
        return entry[2]

    def put(self, key: str, version: tuple[int, int], body: bytes, read_at: float) -> None:
        if len(body) > self.MAX_BYTES // 4:
            return  # a huge answer is not worth a quarter of the budget
        with self._lock:
            if version[0] != self._fence:
                return  # a write came in while this was read
            old = self._entries.pop(key, None)
            self._bytes -= len(old[2]) if old else 0
            if len(self._entries) >= self.MAX_ENTRIES or self._bytes + len(body) > self.MAX_BYTES:
                self._entries.clear()  # many distinct pages asked for: start afresh
                self._bytes = 0
            self._entries[key] = (version, read_at, body)
            self._bytes += len(body)

    async def answer(self, tail: EventTail, job_id: str, key: str, build: Callable[[], bytes]) -> Response:
        """The JSON answer for ``key``: kept, or built by ``build`` in the thread pool (its
        exceptions, a 404 say, pass through and nothing is kept)."""
        version = self.version(tail, job_id)
        body = self.get(key, version) if version is not None else None
        if body is None:
            read_at = time.monotonic()
            body = await run_in_threadpool(build)
            if version is not None:
                self.put(key, version, body, read_at)
        return Response(body, media_type="application/json")


class WriteFence:
    """Moves the read cache's fence at the start and the end of every request that may write."""

    def __init__(self, app: ASGIApp, cache: ReadCache) -> None:
        self.app, self.cache = app, cache

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in READS:
            await self.app(scope, receive, send)
            return
        self.cache.write_seen()
        try:
            await self.app(scope, receive, send)
        finally:
            self.cache.write_seen()
