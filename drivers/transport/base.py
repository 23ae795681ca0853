"""What every byte transport shares: settings, typed errors, framing, reconnect backoff, frame log.

A transport moves bytes and nothing else (the pymeasure split): it opens and closes a link,
writes bytes, and reads whole *frames*, where a driver-supplied :class:`Framer` says where a
frame ends. It knows no instrument command; those live in the drivers (``drivers/trackers``).
Because the transport buffers until the framer is satisfied, a frame that arrives one byte at a
time is returned exactly as one that arrives whole.

Every frame written or read is logged at DEBUG on the ``arcpose.transport`` logger, as text if
it is printable ASCII and as hex otherwise.

Errors (all :class:`drivers.errors.DeviceError`, so a caller that knows nothing of transports
still catches them)::

    TransportError
    +-- ConnectFailed       the link could not be opened (after the configured attempts)
    +-- TransportClosed     not open, or the peer closed / the link broke
    +-- FrameError          the peer sent bytes that cannot be a frame (garbage)
    +-- TransportTimeout    (also DeviceTimeout / TimeoutError): a read, write or connect ran out
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from drivers.errors import DeviceError, DeviceTimeout
from drivers.timeouts import with_timeout

log = logging.getLogger("arcpose.transport")


class TransportError(DeviceError):
    """A byte-transport failure."""


class ConnectFailed(TransportError):
    """The link could not be opened."""


class TransportClosed(TransportError):
    """The link is not open, or the peer closed it, or it broke."""


class FrameError(TransportError):
    """The peer sent bytes that cannot be a frame of the expected protocol."""


class TransportTimeout(TransportError, DeviceTimeout):
    """A transport operation did not finish in time."""


@dataclass(frozen=True)
class TransportSettings:
    """Connection settings shared by every transport (seconds, bytes).

    ``connect()`` tries ``connect_attempts`` times, each bounded by ``connect_timeout_s``, and
    sleeps between tries for a delay that doubles from ``backoff_initial_s`` up to
    ``backoff_max_s`` (see :func:`backoff_delays`). ``read_timeout_s`` and ``write_timeout_s``
    are the defaults when a call passes no timeout of its own.
    """

    connect_timeout_s: float = 3.0
    read_timeout_s: float = 5.0
    write_timeout_s: float = 2.0
    connect_attempts: int = 3
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    max_frame_bytes: int = 65536

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "read_timeout_s", "write_timeout_s", "backoff_max_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and above 0, got {v!r}")
        if not (math.isfinite(self.backoff_initial_s) and 0 <= self.backoff_initial_s <= self.backoff_max_s):
            raise ValueError("backoff_initial_s must be within [0, backoff_max_s]")
        if not (isinstance(self.connect_attempts, int) and self.connect_attempts >= 1):
            raise ValueError(f"connect_attempts must be an int >= 1, got {self.connect_attempts!r}")
        if not (isinstance(self.max_frame_bytes, int) and self.max_frame_bytes >= 16):
            raise ValueError(f"max_frame_bytes must be an int >= 16, got {self.max_frame_bytes!r}")


def backoff_delays(settings: TransportSettings) -> list[float]:
    """The sleeps between connect attempts: doubling from ``backoff_initial_s``, capped at
    ``backoff_max_s``; one fewer than ``connect_attempts``."""
    return [
        min(settings.backoff_initial_s * 2**k, settings.backoff_max_s) for k in range(settings.connect_attempts - 1)
    ]


class Framer(Protocol):
    def __call__(self, buffer: bytes) -> int | None:
        """The total length of the frame that starts ``buffer`` (it may exceed ``len(buffer)``),
        or ``None`` if more bytes are needed to tell. Raises :class:`FrameError` if the bytes
        cannot start a frame."""
        ...


def line_framer(terminator: bytes = b"\n", max_bytes: int = 4096) -> Framer:
    """Frames that end with ``terminator`` (included in the frame). A buffer of more than
    ``max_bytes`` without a terminator is garbage."""
    if not terminator:
        raise ValueError("terminator must not be empty")

    def frame_length(buffer: bytes) -> int | None:
        i = buffer.find(terminator)
        if i >= 0:
            return i + len(terminator)
        if len(buffer) > max_bytes:
            raise FrameError(f"no {terminator!r} within {max_bytes} bytes")
        return None

    return frame_length


def show(data: bytes, limit: int = 512) -> str:
    """``data`` for the frame log: quoted text if printable ASCII (CR, LF and tab allowed),
    otherwise hex bytes."""
    cut = data[:limit]
    more = f" ... (+{len(data) - limit} bytes)" if len(data) > limit else ""
    if all(32 <= b < 127 or b in (9, 10, 13) for b in cut):
        return repr(cut.decode("ascii")) + more
    return cut.hex(" ") + more


@runtime_checkable
class Transport(Protocol):
    """The interface drivers use. Build one with :func:`drivers.transport.open_transport`."""

    url: str
    settings: TransportSettings

    @property
    def is_open(self) -> bool: ...

    async def open(self) -> None:
        """One attempt to open the link, bounded by ``connect_timeout_s``."""
        ...

    async def connect(self) -> None:
        """Open the link, retrying with capped backoff; :class:`ConnectFailed` if all tries fail."""
        ...

    async def close(self) -> None:
        """Close the link and drop buffered bytes. Safe to call when closed."""
        ...

    def abort(self) -> None:
        """Close at once without waiting (for error paths and cancellation). Safe when closed."""
        ...

    async def write(self, data: bytes, timeout_s: float | None = None) -> None: ...

    async def read_frame(self, framer: Framer, timeout_s: float | None = None) -> bytes: ...


class StreamTransport(abc.ABC):
    """The shared half of the TCP and serial transports: buffering, framing, logging, timeouts
    and reconnect. Subclasses supply the link itself."""

    def __init__(self, url: str, settings: TransportSettings | None = None, name: str | None = None) -> None:
        self.url = url
        self.settings = settings or TransportSettings()
        self.name = name or url
        self._buffer = bytearray()

    # -- what a subclass provides ----------------------------------------------------------------

    @property
    @abc.abstractmethod
    def is_open(self) -> bool: ...

    @abc.abstractmethod
    async def _open_link(self) -> None:
        """Open once; raise ConnectFailed (or OSError) on failure."""

    @abc.abstractmethod
    async def _close_link(self) -> None: ...

    @abc.abstractmethod
    def _abort_link(self) -> None: ...

    @abc.abstractmethod
    async def _read_chunk(self) -> bytes:
        """At least one byte, or b"" when the link is closed or broken."""

    @abc.abstractmethod
    async def _write_bytes(self, data: bytes) -> None:
        """Write all of ``data``; raise TransportClosed or TransportTimeout."""

    # -- the interface ---------------------------------------------------------------------------

    async def open(self) -> None:
        if self.is_open:
            return
        self._buffer.clear()
        try:
            await with_timeout(
                self._open_link(), self.settings.connect_timeout_s, TransportTimeout, f"connect to {self.url}"
            )
        except (OSError, ConnectFailed) as exc:
            raise ConnectFailed(f"cannot open {self.url}: {exc}") from exc
        log.debug("%s open", self.name)

    async def connect(self) -> None:
        delays = backoff_delays(self.settings)
        last: Exception | None = None
        for attempt in range(self.settings.connect_attempts):
            try:
                await self.open()
                return
            except (ConnectFailed, TransportTimeout) as exc:
                last = exc
                log.debug("%s connect attempt %d failed: %s", self.name, attempt + 1, exc)
            if attempt < len(delays):
                await asyncio.sleep(delays[attempt])
        raise ConnectFailed(f"{last} ({self.settings.connect_attempts} attempts)") from last

    async def close(self) -> None:
        self._buffer.clear()
        if self.is_open:
            await self._close_link()
            log.debug("%s closed", self.name)

    def abort(self) -> None:
        self._buffer.clear()
        if self.is_open:
            self._abort_link()
            log.debug("%s aborted", self.name)

    async def write(self, data: bytes, timeout_s: float | None = None) -> None:
        if not self.is_open:
            raise TransportClosed(f"{self.name}: not open")
        log.debug("%s tx %s", self.name, show(data))
        try:
            await with_timeout(
                self._write_bytes(bytes(data)),
                timeout_s or self.settings.write_timeout_s,
                TransportTimeout,
                f"write to {self.name}",
            )
        except TransportClosed:
            self.abort()
            raise

    async def read_frame(self, framer: Framer, timeout_s: float | None = None) -> bytes:
        if not self.is_open:
            raise TransportClosed(f"{self.name}: not open")
        return await with_timeout(
            self._read_frame(framer),
            timeout_s or self.settings.read_timeout_s,
            TransportTimeout,
            f"read from {self.name}",
        )

    async def _read_frame(self, framer: Framer) -> bytes:
        while True:
            if self._buffer:
                try:
                    n = framer(bytes(self._buffer))
                except FrameError as exc:
                    log.debug("%s rx garbage %s", self.name, show(bytes(self._buffer)))
                    self._buffer.clear()
                    raise FrameError(f"{self.name}: {exc}") from None
                if n is not None:
                    if n <= 0 or n > self.settings.max_frame_bytes:
                        self._buffer.clear()
                        raise FrameError(f"{self.name}: frame length {n} outside 1..{self.settings.max_frame_bytes}")
                    if len(self._buffer) >= n:
                        frame = bytes(self._buffer[:n])
                        del self._buffer[:n]
                        log.debug("%s rx %s", self.name, show(frame))
                        return frame
            chunk = await self._read_chunk()
            if not chunk:
                pending = len(self._buffer)
                self.abort()
                raise TransportClosed(
                    f"{self.name}: peer closed the link" + (f" ({pending} bytes of a frame unread)" if pending else "")
                )
            self._buffer += chunk
