"""A small asyncio TCP fault proxy for tests: put it between a driver and its emulator.

::

    async with FaultProxy("127.0.0.1", emu.port) as proxy:   # listens on 127.0.0.1:<free port>
        driver = make_tracker("emscon", proxy.url)
        proxy.down.set(latency_s=0.2)                      # replies 200 ms late
        proxy.down.set(slice_bytes=1)                      # replies one byte per TCP segment
        proxy.down.set(bandwidth_bps=50)                   # replies at 50 bytes/s
        proxy.down.set(cut_after=20, cut="reset")          # RST both sides after 20 more bytes
        proxy.down.set(cut_after=20, cut="close")          # truncate: FIN after 20 more bytes
        proxy.down.set(cut_after=20, cut="stall")          # truncate: swallow everything after 20
        proxy.down.set(cut_after=0, cut="slow_close", slow_close_s=0.3)  # silence, then FIN
        proxy.down.set(cut_after=56, cut="close", cut_times=1)  # truncate the next reply only
        proxy.clear()                                      # a clean link again

``up`` is the client-to-server direction (requests), ``down`` server-to-client (replies). Each
direction's settings are read at every chunk, so they can be changed while bytes flow; ``set()``
restarts the ``cut_after`` byte count. A cut applies to the connection that reaches it (every
open one, and later ones until ``clear()``).

Safety: the proxy listens and connects on loopback addresses only (it refuses anything else), and
it stops by itself after ``lifetime_s`` (default 120 s) so a forgotten proxy cannot outlive a test
run. ``aclose()`` aborts every connection and awaits every task it started.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import socket
import struct
import time
from dataclasses import dataclass, field

CUTS = ("reset", "close", "stall", "slow_close")


def _loopback(host: str) -> str:
    if host == "localhost":
        return "127.0.0.1"
    if not ipaddress.ip_address(host).is_loopback:
        raise ValueError(f"the fault proxy works on loopback only, not {host!r}")
    return host


@dataclass
class Direction:
    """The faults of one direction. Change them with :meth:`set` (or attribute by attribute)."""

    name: str
    latency_s: float = 0.0  # every chunk waits this long before it is forwarded
    bandwidth_bps: float | None = None  # bytes per second, None = unlimited
    slice_bytes: int | None = None  # forward in pieces of this many bytes, each its own segment
    slice_gap_s: float = 0.001  # the pause between pieces (so they are separate TCP segments)
    cut_after: int | None = None  # after this many more bytes: the cut below
    cut: str = "close"  # reset (RST) | close (FIN, i.e. truncate) | stall (swallow) | slow_close
    slow_close_s: float = 0.5  # slow_close: silent this long, then FIN
    cut_times: int | None = None  # the cut disarms itself after firing this often (None: until clear)
    passed: int = 0  # bytes forwarded since the last set()
    forwarded_total: int = 0
    cuts: int = 0  # how many times the cut fired
    cut_at: list[float] = field(default_factory=list)  # monotonic times of the cuts
    _left: int | None = None

    def set(self, **kw) -> Direction:
        for k, v in kw.items():
            if not hasattr(self, k) or k in ("name", "passed", "forwarded_total", "cuts", "cut_at", "_left"):
                raise AttributeError(f"no fault setting {k!r}")
            setattr(self, k, v)
        if self.cut not in CUTS:
            raise ValueError(f"cut must be one of {CUTS}, not {self.cut!r}")
        self.passed = 0
        self._left = self.cut_times
        return self

    def clear(self) -> None:
        self.set(latency_s=0.0, bandwidth_bps=None, slice_bytes=None, cut_after=None, cut="close", cut_times=None)


class _Conn:
    def __init__(self, client: asyncio.StreamWriter, server: asyncio.StreamWriter) -> None:
        self.client = client
        self.server = server
        self.stalled: set[str] = set()
        self.tasks: set[asyncio.Task] = set()
        self.done = False

    def abort(self, rst: bool = False) -> None:
        self.done = True
        for w in (self.client, self.server):
            if rst:
                sock = w.get_extra_info("socket")
                if sock is not None:
                    with contextlib.suppress(OSError):
                        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            w.transport.abort()


class FaultProxy:
    """``FaultProxy(upstream_host, upstream_port)``; ``await start()`` or ``async with``. For a driver
    with fixed ports (UR: 29999, 30003, 30004) run one proxy per port on another loopback address."""

    def __init__(
        self,
        upstream_host: str,
        upstream_port: int,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        lifetime_s: float = 120.0,
    ) -> None:
        self.upstream = (_loopback(upstream_host), int(upstream_port))
        self.host = _loopback(host)
        self.port = int(port)  # 0: a free port (for drivers with fixed ports, give one on another 127.x)
        self.lifetime_s = lifetime_s
        self.up = Direction("up")
        self.down = Direction("down")
        self.connections = 0
        self.refuse = False  # True: accept and drop at once (as a crashed peer)
        self._server: asyncio.AbstractServer | None = None
        self._conns: set[_Conn] = set()
        self._tasks: set[asyncio.Task] = set()
        self._watchdog: asyncio.Task | None = None

    @property
    def url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def clear(self) -> None:
        self.up.clear()
        self.down.clear()
        self.refuse = False

    async def start(self) -> FaultProxy:
        self._server = await asyncio.start_server(self._accept, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._watchdog = asyncio.create_task(self._expire(), name=f"faultproxy-{self.port}-watchdog")
        return self

    async def __aenter__(self) -> FaultProxy:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    def drop_all(self, rst: bool = True) -> None:
        """Break every open connection now (RST by default)."""
        for c in list(self._conns):
            c.abort(rst=rst)

    async def aclose(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        self.drop_all(rst=False)
        me = asyncio.current_task()
        tasks = [t for t in self._tasks if t is not me]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._watchdog is not None and self._watchdog is not me:
            self._watchdog.cancel()
            await asyncio.gather(self._watchdog, return_exceptions=True)
        self._watchdog = None
        if server is not None:
            await server.wait_closed()

    async def _expire(self) -> None:
        await asyncio.sleep(self.lifetime_s)
        self._watchdog = None
        await self.aclose()

    def _spawn(self, coro, conn: _Conn | None = None) -> asyncio.Task:
        t = asyncio.create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        if conn is not None:
            conn.tasks.add(t)
            t.add_done_callback(conn.tasks.discard)
        return t

    async def _accept(self, creader: asyncio.StreamReader, cwriter: asyncio.StreamWriter) -> None:
        self.connections += 1
        if self.refuse or self._server is None:
            cwriter.transport.abort()
            return
        try:
            sreader, swriter = await asyncio.wait_for(asyncio.open_connection(*self.upstream), 2.0)
        except (OSError, TimeoutError):
            cwriter.transport.abort()
            return
        conn = _Conn(cwriter, swriter)
        self._conns.add(conn)
        task = asyncio.current_task()
        self._tasks.add(task)
        try:
            up = self._spawn(self._pump(creader, swriter, self.up, conn), conn)
            down = self._spawn(self._pump(sreader, cwriter, self.down, conn), conn)
            await asyncio.wait({up, down}, return_when=asyncio.FIRST_COMPLETED)
            # one side ended (EOF forwarded): give the other a moment to finish, then close all
            await asyncio.wait({up, down}, timeout=1.0)
        except asyncio.CancelledError:
            pass
        finally:
            for t in list(conn.tasks):
                t.cancel()
            await asyncio.gather(*conn.tasks, return_exceptions=True)
            conn.abort()
            self._conns.discard(conn)
            self._tasks.discard(task)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, d: Direction, c: _Conn) -> None:
        try:
            while not c.done:
                data = await reader.read(65536)
                if not data:
                    if d.name not in c.stalled and d.cut == "slow_close" and d.cut_after is not None:
                        await asyncio.sleep(d.slow_close_s)
                    with contextlib.suppress(OSError, RuntimeError):
                        writer.write_eof()
                    return
                if d.latency_s > 0:
                    await asyncio.sleep(d.latency_s)
                if d.name in c.stalled:
                    continue  # a stalled direction swallows what comes
                if d.cut_after is not None and d.passed + len(data) >= d.cut_after:
                    keep = max(d.cut_after - d.passed, 0)
                    await self._send(writer, data[:keep], d)
                    await self._cut(d, c)
                    continue
                await self._send(writer, data, d)
        except (ConnectionError, OSError):
            c.abort()

    async def _send(self, writer: asyncio.StreamWriter, data: bytes, d: Direction) -> None:
        if not data:
            return
        step = d.slice_bytes or len(data)
        if d.bandwidth_bps:
            step = min(step, max(1, int(d.bandwidth_bps * 0.02)))  # pieces of about 20 ms
        for i in range(0, len(data), step):
            piece = data[i : i + step]
            if d.bandwidth_bps:
                await asyncio.sleep(len(piece) / d.bandwidth_bps)  # the piece's time on the wire
            elif d.slice_bytes and i:
                await asyncio.sleep(d.slice_gap_s)
            writer.write(piece)
            await writer.drain()
            d.passed += len(piece)
            d.forwarded_total += len(piece)

    async def _cut(self, d: Direction, c: _Conn) -> None:
        d.cuts += 1
        d.cut_at.append(time.monotonic())
        if d._left is not None:
            d._left -= 1
            if d._left <= 0:
                d.cut_after = None  # one-shot: later bytes and connections pass untouched
        if d.cut == "reset":
            c.abort(rst=True)
        elif d.cut == "close":
            c.abort()
        elif d.cut == "stall":
            c.stalled.add(d.name)
        else:  # slow_close: go silent, then close politely
            c.stalled.add(d.name)
            await asyncio.sleep(d.slow_close_s)
            c.abort()
