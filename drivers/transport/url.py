"""Device URLs, and the transport each one needs.

======================================  ===========================================================
``tcp://HOST:PORT``                     TCP through asyncio streams (the port may be left out when
                                        the driver has a default, e.g. emScon's 700)
``socket://HOST:PORT``                  a serial line behind a serial-to-Ethernet device server,
                                        through pyserial's ``socket://`` handler
``/dev/ttyUSB0?baudrate=115200``        a local serial device (``COM3?baudrate=9600`` on Windows);
``serial:///dev/ttyUSB0?baudrate=...``  the same, spelled as a URL
``rfc2217://``, ``loop://``, ...        any other pyserial URL, passed through
======================================  ===========================================================

Serial query options: ``baudrate``, ``bytesize`` (5-8), ``parity`` (N, E, O, M, S) and
``stopbits`` (1, 1.5, 2). Other query options of a pyserial URL (``?logging=debug``) are left for
pyserial; on a plain device path they are an error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit

from drivers.transport.base import Transport, TransportSettings

PYSERIAL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep", "cp2110")
_PARITY = {"N": "N", "E": "E", "O": "O", "M": "M", "S": "S"}


@dataclass(frozen=True)
class Endpoint:
    """A parsed device URL. ``kind`` is "tcp" (``host``, ``port``) or "serial" (``port_url`` for
    pyserial, and its ``options``)."""

    url: str
    kind: str
    host: str | None = None
    port: int | None = None
    port_url: str | None = None
    options: dict[str, Any] = field(default_factory=dict)


def _serial_options(pairs: list[tuple[str, str]], default_baudrate: int | None) -> tuple[dict[str, Any], list]:
    options: dict[str, Any] = {}
    rest = []
    for key, value in pairs:
        k = key.lower()
        try:
            if k == "baudrate":
                options["baudrate"] = int(value)
                if options["baudrate"] <= 0:
                    raise ValueError
            elif k == "bytesize":
                options["bytesize"] = int(value)
                if options["bytesize"] not in (5, 6, 7, 8):
                    raise ValueError
            elif k == "parity":
                options["parity"] = _PARITY[value.upper()]
            elif k == "stopbits":
                options["stopbits"] = {"1": 1, "1.5": 1.5, "2": 2}[value]
            else:
                rest.append((key, value))
        except (ValueError, KeyError):
            raise ValueError(f"bad serial option {key}={value!r}") from None
    if "baudrate" not in options and default_baudrate is not None:
        options["baudrate"] = default_baudrate
    return options, rest


def parse_url(url: str, *, default_port: int | None = None, default_baudrate: int | None = 9600) -> Endpoint:
    """Parse a device URL (see the module doc); ``ValueError`` with a one-line reason if it is
    not one."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError("empty device URL")
    url = url.strip()
    scheme, sep, _ = url.partition("://")
    scheme = scheme.lower() if sep else ""
    if scheme == "tcp":
        parts = urlsplit(url)
        if parts.query or parts.path not in ("", "/"):
            raise ValueError(f"{url}: a tcp:// URL takes only HOST:PORT")
        try:
            port = parts.port
        except ValueError:
            raise ValueError(f"{url}: bad port") from None
        if not parts.hostname:
            raise ValueError(f"{url}: no host")
        if port is None:
            if default_port is None:
                raise ValueError(f"{url}: no port (tcp://HOST:PORT)")
            port = default_port
        return Endpoint(url, "tcp", host=parts.hostname, port=port)
    if scheme in PYSERIAL_SCHEMES:
        base, _, query = url.partition("?")
        options, rest = _serial_options(parse_qsl(query, keep_blank_values=True), default_baudrate)
        if scheme == "socket":
            parts = urlsplit(base)
            try:
                port = parts.port
            except ValueError:
                raise ValueError(f"{url}: bad port") from None
            if not parts.hostname or port is None:
                raise ValueError(f"{url}: socket:// needs HOST:PORT")
        port_url = base + ("?" + urlencode(rest) if rest else "")
        return Endpoint(url, "serial", port_url=port_url, options=options)
    if scheme == "serial":
        url_rest = url[len("serial://") :]
    elif scheme:
        raise ValueError(f"{url}: unknown scheme {scheme}:// (tcp://, socket://, a serial device, or a pyserial URL)")
    else:
        url_rest = url
    device, _, query = url_rest.partition("?")
    if not device:
        raise ValueError(f"{url}: no serial device")
    options, rest = _serial_options(parse_qsl(query, keep_blank_values=True), default_baudrate)
    if rest:
        raise ValueError(f"{url}: unknown serial option(s) {', '.join(k for k, _ in rest)}")
    return Endpoint(url, "serial", port_url=device, options=options)


def open_transport(
    url: str,
    *,
    default_port: int | None = None,
    default_baudrate: int | None = 9600,
    settings: TransportSettings | None = None,
    name: str | None = None,
) -> Transport:
    """The (not yet opened) transport for ``url``."""
    ep = parse_url(url, default_port=default_port, default_baudrate=default_baudrate)
    if ep.kind == "tcp":
        from drivers.transport.tcp import TcpTransport

        return TcpTransport(ep.host, ep.port, settings, name)
    from drivers.transport.serialport import SerialTransport

    return SerialTransport(ep.port_url, ep.options, settings, name, url=url)
