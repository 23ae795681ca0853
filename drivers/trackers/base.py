"""What the wire-protocol tracker drivers share: the Tracker-protocol plumbing around a transport.

A subclass supplies ``_setup()`` (run after every (re)connect) and ``_measure()``; this class
gives it the rest:

- ``connect``, ``close`` and ``measure`` bounded by :func:`drivers.timeouts.with_timeout`, raising
  :class:`TrackerTimeout` / :class:`MeasurementTimeout`;
- transport errors turned into tracker ones (:mod:`drivers.trackers.errors`);
- after ``connect()``, a link that drops is reopened (capped backoff) by the next call;
- a measurement that ends in a timeout, a cancellation, garbage or a broken link closes the link,
  because the byte stream may be mid-frame; one that ends in a beam break or an instrument status
  keeps it, because the exchange finished in step;
- a second ``measure()`` while one is running raises :class:`NotReady` at once.
"""

from __future__ import annotations

import logging
import time

from drivers.errors import BeamBroken, MeasurementTimeout, NotReady, TrackerTimeout
from drivers.interfaces import Measurement, TrackerState
from drivers.timeouts import check_timeout, with_timeout
from drivers.trackers.errors import TrackerCommandError, TrackerLinkLost, TrackerProtocolError
from drivers.transport import (
    ConnectFailed,
    FrameError,
    Framer,
    Transport,
    TransportClosed,
    TransportTimeout,
)

log = logging.getLogger("arcpose.trackers")

# After these the exchange ended in step, so the link stays open.
_IN_STEP = (BeamBroken, TrackerCommandError)


class LinkedTracker:
    """Base of :class:`~drivers.trackers.emscon.EmsconTracker` and
    :class:`~drivers.trackers.geocom.GeoComTracker`."""

    protocol = "tracker"

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.url = transport.url
        self._wanted = False  # between connect() and close()
        self._busy = False
        self._state = TrackerState.READY
        self._deadline = 0.0

    # -- Tracker protocol ------------------------------------------------------------------------

    @property
    def state(self) -> TrackerState:
        if not self._wanted or not self.transport.is_open:
            return TrackerState.DISCONNECTED
        if self._busy:
            return TrackerState.BUSY
        return self._state

    async def connect(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        self._wanted = True
        self._deadline = time.monotonic() + timeout_s
        try:
            await with_timeout(self._ensure_link(), timeout_s, TrackerTimeout, f"{self.protocol} connect")
        except BaseException:
            self.transport.abort()
            raise

    async def close(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        self._wanted = False
        try:
            await with_timeout(self.transport.close(), timeout_s, TrackerTimeout, f"{self.protocol} close")
        except BaseException:
            self.transport.abort()
            raise

    async def measure(self, timeout_s: float) -> Measurement:
        check_timeout(timeout_s)
        if not self._wanted:
            raise NotReady(f"{self.protocol} tracker at {self.url} is not connected (call connect() first)")
        if self._busy:
            raise NotReady(f"{self.protocol} tracker at {self.url} is busy with another measurement")
        self._busy = True
        self._deadline = time.monotonic() + timeout_s
        try:
            return await with_timeout(
                self._measure_linked(timeout_s), timeout_s, MeasurementTimeout, f"{self.protocol} measure"
            )
        except _IN_STEP:
            raise
        except NotReady as exc:
            if isinstance(exc, TrackerLinkLost):
                self.transport.abort()
            raise
        except BaseException:
            self.transport.abort()  # timeout, cancellation, garbage: the stream may be mid-frame
            raise
        finally:
            self._busy = False

    # -- for subclasses --------------------------------------------------------------------------

    def remaining_s(self, margin_s: float = 1.0) -> float:
        """Seconds left in the current call plus ``margin_s``: a per-read bound that the outer
        ``with_timeout`` always beats, so the caller sees the call's own typed timeout."""
        return max(self._deadline - time.monotonic(), 0.0) + margin_s

    async def send(self, data: bytes) -> None:
        try:
            await self.transport.write(data, self.remaining_s())
        except (TransportClosed, ConnectFailed) as exc:
            raise TrackerLinkLost(f"{self.protocol} at {self.url}: {exc}") from exc
        except TransportTimeout as exc:
            raise MeasurementTimeout(f"{self.protocol} at {self.url}: {exc}") from exc

    async def receive(self, framer: Framer, timeout_s: float | None = None) -> bytes:
        try:
            return await self.transport.read_frame(framer, timeout_s or self.remaining_s())
        except (TransportClosed, ConnectFailed) as exc:
            raise TrackerLinkLost(f"{self.protocol} at {self.url}: {exc}") from exc
        except FrameError as exc:
            raise TrackerProtocolError(f"{self.protocol} at {self.url}: {exc}") from exc

    framer: Framer  # how the protocol's frames are delimited (set by each subclass)

    async def _setup(self) -> None:
        """Protocol set-up after the link opens (units, a ping ...)."""

    async def _measure(self) -> Measurement:
        raise NotImplementedError

    def _stale(self, frame: bytes) -> None:
        """A frame that was already waiting when a measurement started (see ``_drain``)."""
        log.debug("%s at %s: stale frame before the measurement: %r", self.protocol, self.url, frame)

    # -- internals -------------------------------------------------------------------------------

    async def _ensure_link(self) -> None:
        if self.transport.is_open:
            return
        try:
            await self.transport.connect()
        except (ConnectFailed, TransportClosed) as exc:
            raise TrackerLinkLost(f"{self.protocol} at {self.url}: {exc}") from exc
        try:
            await self._setup()
        except BaseException:
            self.transport.abort()
            raise
        self._state = TrackerState.READY
        log.info("%s tracker at %s connected", self.protocol, self.url)

    async def _drain(self) -> None:
        """Consume what has already arrived, without waiting: an unsolicited packet from before
        this measurement must not be taken as part of it, and a link that the peer closed while
        idle is noticed (and reopened) before the measurement starts."""
        while self.transport.is_open:
            try:
                frame = await self.transport.read_frame(self.framer, 0.002)
            except TransportTimeout:
                return
            except TransportClosed:
                return
            except FrameError as exc:
                raise TrackerProtocolError(f"{self.protocol} at {self.url}: {exc}") from exc
            self._stale(frame)

    async def _measure_linked(self, timeout_s: float) -> Measurement:
        await self._ensure_link()
        await self._drain()
        await self._ensure_link()
        try:
            m = await self._measure()
        except BeamBroken:
            self._state = TrackerState.BEAM_BROKEN
            raise
        except TrackerLinkLost:
            raise
        except NotReady:
            self._state = TrackerState.NOT_READY
            raise
        self._state = TrackerState.READY
        return m

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r}, state={self.state.value})"
