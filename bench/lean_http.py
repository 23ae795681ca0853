"""A lean HTTP/1.1 GET client for the load benches: keep-alive connections over asyncio streams.

With httpx's async client the load generator's GETs took 0.87 of a core at about 160 GETs/s
(bench/load.py's CPU line, 2026-12-17): at 200 GETs/s on 2 cores the generator itself was the
bottleneck, and its own queue showed up as the servers' latency (the bare route's p99 near 3 s).
With this client they take about 0.1 of a core.
This client writes the request line and reads the status, the headers and a ``Content-Length``
body, nothing else; every route it is used on answers with one.
"""

from __future__ import annotations

import asyncio
import re
from urllib.parse import urlsplit

_LENGTH = re.compile(rb"\r\ncontent-length:[ \t]*(\d+)", re.IGNORECASE)


class HTTPError(Exception):
    """A connection that failed, timed out or answered something this client does not read."""


class LeanClient:
    """GETs to one server over at most ``connections`` keep-alive connections (s for ``timeout``)."""

    def __init__(self, base: str, connections: int = 4, timeout: float = 10.0) -> None:
        url = urlsplit(base)
        self.host, self.port = url.hostname or "127.0.0.1", url.port or 80
        self.timeout = timeout
        self._slots = asyncio.Semaphore(connections)
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self._head = f"HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n\r\n".encode()

    async def get(self, path: str) -> int:
        """The status of ``GET path``, its body read and dropped."""
        async with self._slots:
            conn = self._idle.pop() if self._idle else None
            try:
                try:
                    return await asyncio.wait_for(self._exchange(conn, path), self.timeout)
                except (ConnectionResetError, asyncio.IncompleteReadError) as exc:
                    if conn is None or getattr(exc, "partial", b"") != b"":
                        raise
                    # the server closed an idle keep-alive connection: once more on a new one, as
                    # HTTP clients do for a GET
                    return await asyncio.wait_for(self._exchange(None, path), self.timeout)
            except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ValueError) as exc:
                raise HTTPError(f"{type(exc).__name__}: {exc}") from None

    async def _exchange(self, conn, path: str) -> int:
        if conn is None:
            conn = await asyncio.open_connection(self.host, self.port)
        reader, writer = conn
        try:
            writer.write(b"GET " + path.encode() + b" " + self._head)
            head = await reader.readuntil(b"\r\n\r\n")
            m = _LENGTH.search(head)
            if m is None:
                raise ValueError("an answer without Content-Length")
            await reader.readexactly(int(m.group(1)))
        except BaseException:
            writer.close()
            raise
        if b"\r\nconnection: close" in head.lower():
            writer.close()
        else:
            self._idle.append(conn)
        return int(head[9:12])

    async def close(self) -> None:
        for _, writer in self._idle:
            writer.close()
        self._idle.clear()
