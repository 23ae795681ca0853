"""Byte transports for the device drivers: TCP (asyncio streams) and serial (pyserial).

Build one from a device URL with :func:`open_transport`; see :mod:`drivers.transport.url` for
the URL forms and :mod:`drivers.transport.base` for the interface, settings and errors.
"""

from drivers.transport.base import (
    ConnectFailed,
    FrameError,
    Framer,
    StreamTransport,
    Transport,
    TransportClosed,
    TransportError,
    TransportSettings,
    TransportTimeout,
    backoff_delays,
    line_framer,
    show,
)
from drivers.transport.url import Endpoint, open_transport, parse_url

__all__ = [
    "ConnectFailed",
    "Endpoint",
    "FrameError",
    "Framer",
    "StreamTransport",
    "Transport",
    "TransportClosed",
    "TransportError",
    "TransportSettings",
    "TransportTimeout",
    "backoff_delays",
    "line_framer",
    "open_transport",
    "parse_url",
    "show",
]
