"""The service's own ASGI middleware, outermost first as ``create_app`` stacks them: the strict
``Host`` check; authentication before a body is read, under its size limit and read timeout;
request metrics; HEAD on GET routes."""

from __future__ import annotations

import asyncio
import ipaddress
import re
import time

from fastapi import Request
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocketClose

from service.api import problems
from service.api.body import INLINE_BYTES
from service.api.problems import Problem
from service.api.security import identify
from service.integrations.metrics import Metrics
from service.settings import Settings

LARGE_AT_ONCE = 2  # bodies over INLINE_BYTES read and handled at a time (the rest wait unread)


class BodyLimit:
    """Authenticate, then read the request body under a size limit and a read timeout.

    - With tokens configured, a request carrying a body (or declaring one) is refused with 401
      before any of its body is read unless it carries a known token: no one without a token can
      make the service read, parse or walk 16 MiB.
    - A body larger than ``limit`` bytes, declared or streamed (chunked), is a 413.
    - A body whose next part does not arrive within ``timeout_s`` is a 408 (a stalled client
      does not hold a connection and its buffer for ever).

    The body is read here, before the app sees any of it, and handed on whole: a limit enforced
    while the app reads would surface as the app's own parse error instead of a 413.

    At most ``LARGE_AT_ONCE`` bodies larger than ``INLINE_BYTES`` (or of unknown size) are read and
    handled at a time; the others wait unread, held back by TCP's own flow control, so ten clients
    posting 16 MiB cost the event loop and the memory of two, not ten (the parser takes them one at
    a time anyway)."""

    def __init__(self, app: ASGIApp, limit: int, timeout_s: float, settings: Settings) -> None:
        self.app, self.limit, self.timeout_s, self.settings = app, limit, timeout_s, settings
        self._large = asyncio.Semaphore(LARGE_AT_ONCE)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        has_body = (declared is not None and declared != b"0") or b"transfer-encoding" in headers
        if has_body and self.settings.tokens:
            try:
                known = identify(self.settings, Request(scope)) is not None
            except Problem:
                known = False
            if not known:
                await self._reject(scope, receive, send, 401, "a request with a body needs a valid token")
                return
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(scope, receive, send, 413, f"the request body is over {self.limit} bytes")
            return
        small = declared is not None and declared.isdigit() and int(declared) <= INLINE_BYTES
        if has_body and not small:
            async with self._large:
                await self._read_and_run(scope, receive, send)
        else:
            await self._read_and_run(scope, receive, send)

    async def _read_and_run(self, scope: Scope, receive: Receive, send: Send) -> None:
        messages: list[Message] = []
        seen = 0
        while True:
            try:
                msg = await asyncio.wait_for(receive(), self.timeout_s)
            except TimeoutError:
                await self._reject(
                    scope, receive, send, 408, f"the request body stalled for {self.timeout_s:g} s", close=True
                )
                return
            messages.append(msg)
            if msg["type"] != "http.request":
                break  # the client went away; let the app see it
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                await self._reject(scope, receive, send, 413, f"the request body is over {self.limit} bytes")
                return
            if not msg.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _reject(
        self, scope: Scope, receive: Receive, send: Send, status: int, detail: str, close: bool = False
    ) -> None:
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else {}
        if close:
            headers["Connection"] = "close"
        resp = problems.problem_response(Request(scope, receive), status, detail, headers=headers or None)
        await resp(scope, receive, send)


class Head:
    """HEAD on every GET route (RFC 9110): the GET's status and headers, without its body. A
    stream (the event stream) is told the client left once its headers are sent."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return
        done = asyncio.Event()

        async def sending(msg: Message) -> None:
            if done.is_set():
                return
            if msg["type"] == "http.response.start":
                await send(msg)
            elif msg["type"] == "http.response.body":
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                done.set()

        async def receiving() -> Message:
            if done.is_set():
                return {"type": "http.disconnect"}
            receiver = asyncio.ensure_future(receive())
            waiter = asyncio.ensure_future(done.wait())
            await asyncio.wait({receiver, waiter}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            if receiver.done():
                return receiver.result()
            receiver.cancel()
            return {"type": "http.disconnect"}

        await self.app({**scope, "method": "GET"}, receiving, sending)


class Measure:
    """Count requests by method, route and status, and observe their latency (s)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500  # what the server answers if the app raises before it starts a response

        async def sending(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, sending)
        finally:
            self.metrics.request(scope["method"], getattr(scope.get("route"), "path", None), status, t0)


_HOST = re.compile(
    r"^(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<name>[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?))(?::(?P<port>[0-9]{1,5}))?$"
)


def _host_of(header: str) -> str | None:
    """The host of a ``Host`` header (RFC 9110 / 3986: a name or IPv4 address, or an IPv6 literal
    in brackets, each with an optional port 0-65535), without the port and brackets; None if the
    header is not exactly that (``[::1]evil.com``, ``127.0.0.1:evil``, a second colon)."""
    m = _HOST.match(header)
    if m is None or (m["port"] is not None and int(m["port"]) > 65535):
        return None
    if m["v6"] is not None:
        try:
            return str(ipaddress.IPv6Address(m["v6"]))
        except ValueError:
            return None
    return m["name"].lower()


class TrustedHost:
    """Starlette's TrustedHost check (exact names, ``*.domain`` wildcards, ``*`` for any), answering
    a foreign ``Host`` with a problem+json 400 like every other error."""

    def __init__(self, app: ASGIApp, allowed_hosts: list[str]) -> None:
        self.app, self.allowed = app, list(allowed_hosts)

    def _ok(self, host: str) -> bool:
        for pattern in self.allowed:
            if pattern == "*" or host == pattern or (pattern.startswith("*.") and host.endswith(pattern[1:])):
                return True
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        raw = Headers(scope=scope).get("host", "")
        host = _host_of(raw)
        if host is not None and self._ok(host):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await WebSocketClose(code=1008)(scope, receive, send)
            return
        resp = problems.problem_response(
            Request(scope, receive), 400, f"Host {raw[:100]!r} is not one this service answers to (trusted_hosts)"
        )
        await resp(scope, receive, send)
