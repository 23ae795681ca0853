"""TCP through asyncio streams."""

from __future__ import annotations

import asyncio
import socket

from drivers.errors import DeviceTimeout
from drivers.timeouts import with_timeout
from drivers.transport.base import ConnectFailed, StreamTransport, TransportClosed, TransportSettings


class TcpTransport(StreamTransport):
    """A TCP client link to ``host:port`` (Nagle off: the protocols here are request/reply)."""

    def __init__(
        self, host: str, port: int, settings: TransportSettings | None = None, name: str | None = None
    ) -> None:
        super().__init__(f"tcp://{host}:{port}", settings, name)
        self.host = host
        self.port = int(port)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    @property
    def is_open(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def _open_link(self) -> None:
        try:
            reader, writer = await asyncio.open_connection(self.host, self.port)
        except OSError as exc:
            raise ConnectFailed(exc.strerror or str(exc)) from exc
        sock = writer.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
        self._reader, self._writer = reader, writer

    async def _close_link(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is None:
            return
        writer.close()
        try:
            await with_timeout(writer.wait_closed(), 1.0, DeviceTimeout, "tcp close")
        except (OSError, DeviceTimeout):
            writer.transport.abort()

    def _abort_link(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.transport.abort()

    async def _read_chunk(self) -> bytes:
        reader = self._reader
        if reader is None:
            return b""
        try:
            return await reader.read(65536)
        except (ConnectionError, OSError):
            return b""

    async def _write_bytes(self, data: bytes) -> None:
        writer = self._writer
        if writer is None:
            raise TransportClosed(f"{self.name}: not open")
        try:
            writer.write(data)
            await writer.drain()
        except (ConnectionError, OSError) as exc:
            raise TransportClosed(f"{self.name}: link broken while writing: {exc}") from exc
