"""Serial lines through pyserial: device paths (``/dev/ttyUSB0``, ``COM3``) and pyserial URLs
(``socket://host:port`` for serial device servers, ``rfc2217://``, ``loop://`` ...).

pyserial blocks, so each open port gets two threads of its own and none from a shared pool:

- a reader thread that polls the port (every ``POLL_S``) and hands whatever arrives to the
  event loop, so bytes are never lost when an awaiting read is cancelled or times out;
- a one-worker executor for open and write (bounded by pyserial's ``write_timeout``).

Both end when the port is closed: ``close()`` waits for them, ``abort()`` lets them finish on
their own within one poll interval (plus pyserial's own close time: 0.3 s for ``socket://``).
"""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import serial

from drivers.transport.base import (
    ConnectFailed,
    StreamTransport,
    TransportClosed,
    TransportSettings,
    TransportTimeout,
)

POLL_S = 0.05


class _Link:
    """One open port and the two threads that serve it."""

    def __init__(self, port: serial.SerialBase, loop: asyncio.AbstractEventLoop, name: str) -> None:
        self.port = port
        self.loop = loop
        self.queue: asyncio.Queue[bytes | BaseException] = asyncio.Queue()
        self.stop = threading.Event()
        self.closed = False
        self.error: BaseException | None = None
        self.reader = threading.Thread(target=self._read_loop, name=f"arcpose-serial-rx {name}", daemon=True)

    def _post(self, item: bytes | BaseException) -> None:
        try:
            self.loop.call_soon_threadsafe(self.queue.put_nowait, item)
        except RuntimeError:  # the loop is closed: nobody is listening any more
            self.stop.set()

    def _read_loop(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    waiting = self.port.in_waiting
                    data = self.port.read(waiting if waiting > 0 else 1)
                except Exception as exc:  # SerialException, OSError, PortNotOpenError ...
                    if not self.stop.is_set():
                        self._post(exc)
                    return
                if data:
                    self._post(data)
        finally:
            try:
                self.port.close()
            except Exception:
                pass


class SerialTransport(StreamTransport):
    """A serial link. ``port_url`` is what pyserial's ``serial_for_url`` takes; ``options`` are
    passed to it as keywords (``baudrate``, ``bytesize``, ``parity``, ``stopbits``)."""

    def __init__(
        self,
        port_url: str,
        options: dict[str, Any] | None = None,
        settings: TransportSettings | None = None,
        name: str | None = None,
        url: str | None = None,
    ) -> None:
        super().__init__(url or port_url, settings, name)
        self.port_url = port_url
        self.options = dict(options or {})
        self._link: _Link | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._previous: _Link | None = None  # the last link closed, until its reader has ended

    @property
    def is_open(self) -> bool:
        return self._link is not None and not self._link.closed

    def _make_port(self) -> serial.SerialBase:
        port = serial.serial_for_url(
            self.port_url,
            do_not_open=True,
            timeout=POLL_S,
            write_timeout=self.settings.write_timeout_s,
            **self.options,
        )
        port.open()
        return port

    async def _open_link(self) -> None:
        # The reader of an aborted link may still be inside a read: let it end first, or it
        # could take the first bytes meant for the new link (same device).
        previous, self._previous = self._previous, None
        while previous is not None and previous.reader.is_alive():
            await asyncio.sleep(0.005)
        loop = asyncio.get_running_loop()
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"arcpose-serial-tx {self.name}")
        future = loop.run_in_executor(executor, self._make_port)
        try:
            port = await asyncio.shield(future)
        except asyncio.CancelledError:
            # Gave up (timeout): close the port if the open still succeeds later.
            future.add_done_callback(lambda f: f.cancelled() or f.exception() or f.result().close())
            executor.shutdown(wait=False)
            raise
        except (serial.SerialException, OSError, ValueError) as exc:
            executor.shutdown(wait=False)
            raise ConnectFailed(str(exc)) from exc
        self._executor = executor
        self._link = _Link(port, loop, self.name)
        self._link.reader.start()

    def _detach(self) -> tuple[_Link | None, ThreadPoolExecutor | None]:
        link, executor = self._link, self._executor
        self._link, self._executor = None, None
        if link is not None:
            link.closed = True
            link.stop.set()
            cancel = getattr(link.port, "cancel_read", None)
            if cancel is not None:
                try:
                    cancel()  # wakes a posix read at once
                except Exception:
                    pass
            self._previous = link
        return link, executor

    async def _close_link(self) -> None:
        link, executor = self._detach()
        if link is not None:
            await asyncio.get_running_loop().run_in_executor(executor, link.reader.join, 2.0)
        if executor is not None:
            executor.shutdown(wait=True)

    def _abort_link(self) -> None:
        _, executor = self._detach()
        if executor is not None:
            executor.shutdown(wait=False)

    async def _read_chunk(self) -> bytes:
        link = self._link
        if link is None:
            return b""
        item = await link.queue.get()
        if isinstance(item, BaseException):
            link.error = item
            return b""
        return item

    async def _write_bytes(self, data: bytes) -> None:
        link, executor = self._link, self._executor
        if link is None or executor is None:
            raise TransportClosed(f"{self.name}: not open")

        def write() -> None:
            link.port.write(data)
            link.port.flush()

        try:
            await asyncio.get_running_loop().run_in_executor(executor, write)
        except serial.SerialTimeoutException as exc:
            raise TransportTimeout(f"{self.name}: write timed out") from exc
        except Exception as exc:
            # SerialException or OSError; pyserial can also fail with TypeError or
            # AttributeError when the reader thread closes a broken port during the write.
            raise TransportClosed(f"{self.name}: link broken while writing: {exc!r}") from exc
