"""drivers.transport: URLs, backoff, framing, TCP and serial (pyserial) links over real sockets and
a pty, timeouts, typed errors, the frame log, and no leaked tasks or threads."""

from __future__ import annotations

import asyncio
import logging
import os
import time
import tty

import pytest
from conftest_tracker import ScriptedPeer, run

from drivers.errors import DeviceError, DeviceTimeout
from drivers.transport import (
    ConnectFailed,
    FrameError,
    Transport,
    TransportClosed,
    TransportSettings,
    TransportTimeout,
    backoff_delays,
    line_framer,
    open_transport,
    parse_url,
    show,
)
from drivers.transport.serialport import SerialTransport
from drivers.transport.tcp import TcpTransport

FAST = TransportSettings(connect_timeout_s=1.0, read_timeout_s=1.0, connect_attempts=2, backoff_initial_s=0.01)


def two_byte_length_framer(buf: bytes) -> int | None:
    """A toy binary framer: a length byte (total size), then the body; 0 is garbage."""
    if not buf:
        return None
    if buf[0] == 0:
        raise FrameError("zero length")
    return buf[0]


# -- URLs ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "url, kind, expect",
    [
        ("tcp://10.0.0.5:700", "tcp", {"host": "10.0.0.5", "port": 700}),
        ("tcp://[::1]:7000", "tcp", {"host": "::1", "port": 7000}),
        ("tcp://tracker.local", "tcp", {"host": "tracker.local", "port": 700}),  # default port
        ("socket://10.0.0.9:4001", "serial", {"port_url": "socket://10.0.0.9:4001", "options": {"baudrate": 9600}}),
        (
            "socket://10.0.0.9:4001?baudrate=115200&logging=debug",
            "serial",
            {"port_url": "socket://10.0.0.9:4001?logging=debug", "options": {"baudrate": 115200}},
        ),
        ("/dev/ttyUSB0?baudrate=115200", "serial", {"port_url": "/dev/ttyUSB0", "options": {"baudrate": 115200}}),
        (
            "/dev/ttyS1?baudrate=19200&parity=e&bytesize=7&stopbits=2",
            "serial",
            {"port_url": "/dev/ttyS1", "options": {"baudrate": 19200, "parity": "E", "bytesize": 7, "stopbits": 2}},
        ),
        ("COM3?baudrate=9600", "serial", {"port_url": "COM3", "options": {"baudrate": 9600}}),
        (
            "serial:///dev/ttyACM0?baudrate=57600",
            "serial",
            {"port_url": "/dev/ttyACM0", "options": {"baudrate": 57600}},
        ),
        ("rfc2217://server:2217", "serial", {"port_url": "rfc2217://server:2217"}),
        ("loop://", "serial", {"port_url": "loop://"}),
    ],
)
def test_parse_url(url, kind, expect):
    ep = parse_url(url, default_port=700)
    assert ep.kind == kind
    for k, v in expect.items():
        assert getattr(ep, k) == v


@pytest.mark.parametrize(
    "url, message",
    [
        ("", "empty"),
        ("http://x:1", "unknown scheme"),
        ("tcp://host", "no port"),
        ("tcp://host:99999", "bad port"),
        ("tcp://host:1?x=1", "only HOST:PORT"),
        ("socket://host", "HOST:PORT"),
        ("/dev/ttyUSB0?baud=9600", "unknown serial option"),
        ("/dev/ttyUSB0?baudrate=fast", "bad serial option"),
        ("/dev/ttyUSB0?parity=X", "bad serial option"),
        ("?baudrate=9600", "no serial device"),
    ],
)
def test_parse_url_rejects(url, message):
    with pytest.raises(ValueError, match=message):
        parse_url(url)


def test_open_transport_picks_the_link():
    assert isinstance(open_transport("tcp://127.0.0.1:1"), TcpTransport)
    t = open_transport("socket://127.0.0.1:1?baudrate=4800")
    assert isinstance(t, SerialTransport) and t.options == {"baudrate": 4800}
    assert isinstance(open_transport("/dev/null?baudrate=9600"), Transport)


def test_settings_and_backoff():
    s = TransportSettings(connect_attempts=6, backoff_initial_s=0.1, backoff_max_s=0.5)
    assert backoff_delays(s) == [0.1, 0.2, 0.4, 0.5, 0.5]
    assert backoff_delays(TransportSettings(connect_attempts=1)) == []
    for bad in (
        {"connect_timeout_s": 0},
        {"connect_attempts": 0},
        {"backoff_initial_s": 3.0},
        {"read_timeout_s": float("inf")},
    ):
        with pytest.raises(ValueError):
            TransportSettings(**bad)


def test_error_types():
    assert issubclass(TransportTimeout, DeviceTimeout) and issubclass(TransportTimeout, TimeoutError)
    for cls in (ConnectFailed, TransportClosed, FrameError):
        assert issubclass(cls, DeviceError)


def test_line_framer_and_show():
    f = line_framer(b"\r\n", max_bytes=8)
    assert f(b"ab") is None and f(b"ab\r\ncd") == 4
    with pytest.raises(FrameError):
        f(b"123456789")
    assert show(b"%R1Q,0:\r\n") == "'%R1Q,0:\\r\\n'"
    assert show(b"\x0c\x00\x00\x00") == "0c 00 00 00"


# -- TCP ------------------------------------------------------------------------------------------

FRAMES = [b"%R1P,0,1:0\r\n", b"%R1P,0,2:0,1.5,2.5,3.5\r\n", b"\r\n"]


@pytest.mark.parametrize("byte_at_a_time", [False, True])
def test_tcp_frames_whole_or_byte_at_a_time(byte_at_a_time):
    async def go():
        async with ScriptedPeer([(b"ping\n", b"".join(FRAMES))], byte_at_a_time=byte_at_a_time) as peer:
            t = open_transport(peer.url, settings=FAST)
            await t.connect()
            await t.write(b"ping\n")
            got = [await t.read_frame(line_framer(b"\n")) for _ in FRAMES]
            await t.close()
            await t.close()  # twice is fine
            assert not peer.mismatches
            return got

    assert run(go()) == FRAMES


def test_binary_frames_split_anywhere_parse_the_same():
    frames = [bytes([5, 1, 2, 3, 4]), bytes([2, 9]), bytes([3, 7, 7])]
    stream = b"".join(frames)

    async def read_all(chunks):
        async def serve(reader, writer):
            for c in chunks:
                writer.write(c)
                await writer.drain()
                await asyncio.sleep(0.001)
            await reader.read()
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        t = open_transport(f"tcp://127.0.0.1:{port}", settings=FAST)
        await t.connect()
        got = [await t.read_frame(two_byte_length_framer) for _ in frames]
        await t.close()
        server.close()
        await server.wait_closed()
        return got

    async def go():
        whole = await read_all([stream])
        single = await read_all([bytes([b]) for b in stream])
        odd = await read_all([stream[:1], stream[1:6], stream[6:7], stream[7:]])
        return whole, single, odd

    whole, single, odd = run(go())
    assert whole == single == odd == frames


def test_tcp_peer_close_is_typed_and_prompt():
    async def go():
        async with ScriptedPeer([(b"", b"%R1P,0,0:0\r\n%R1P,")], close_after=True) as peer:
            t = open_transport(peer.url, settings=FAST)
            await t.connect()
            assert await t.read_frame(line_framer()) == b"%R1P,0,0:0\r\n"
            t0 = time.monotonic()
            with pytest.raises(TransportClosed, match="peer closed.*unread"):
                await t.read_frame(line_framer(), 5.0)
            assert time.monotonic() - t0 < 1.0
            assert not t.is_open
            with pytest.raises(TransportClosed):
                await t.write(b"x")
            with pytest.raises(TransportClosed):
                await t.read_frame(line_framer())

    run(go())


def test_tcp_garbage_is_a_frame_error():
    async def go():
        async with ScriptedPeer([(b"", b"\x00\x01\x02" * 20)]) as peer:
            t = open_transport(peer.url, settings=FAST)
            await t.connect()
            with pytest.raises(FrameError):
                await t.read_frame(line_framer(b"\n", max_bytes=32))
            await t.close()
        async with ScriptedPeer([(b"", b"\x00\x05")]) as peer:
            t = open_transport(peer.url, settings=FAST)
            await t.connect()
            with pytest.raises(FrameError, match="zero length"):
                await t.read_frame(two_byte_length_framer)
            await t.close()

    run(go())


def test_tcp_read_timeout_keeps_the_bytes():
    """A read that times out is a TransportTimeout on time, and loses nothing: the frame that
    completes later is read whole."""

    async def go():
        async def serve(reader, writer):
            writer.write(b"%R1P,0,")
            await writer.drain()
            await asyncio.sleep(0.3)
            writer.write(b"0:0\r\n")
            await writer.drain()
            await reader.read()
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        t = open_transport(f"tcp://127.0.0.1:{server.sockets[0].getsockname()[1]}", settings=FAST)
        await t.connect()
        t0 = time.monotonic()
        with pytest.raises(TransportTimeout):
            await t.read_frame(line_framer(), 0.1)
        assert 0.09 < time.monotonic() - t0 < 0.5
        assert await t.read_frame(line_framer(), 2.0) == b"%R1P,0,0:0\r\n"
        await t.close()
        server.close()
        await server.wait_closed()

    run(go())


def test_connect_fails_typed_after_the_attempts():
    async def go():
        s = TransportSettings(connect_attempts=3, backoff_initial_s=0.05, backoff_max_s=0.08)
        t = open_transport("tcp://127.0.0.1:1", settings=s)  # nothing listens on port 1
        t0 = time.monotonic()
        with pytest.raises(ConnectFailed, match="3 attempts"):
            await t.connect()
        elapsed = time.monotonic() - t0
        assert 0.13 <= elapsed < 1.0  # slept 0.05 + 0.08 between the three attempts
        assert not t.is_open

    run(go())


def test_reconnect_with_backoff_finds_a_late_server():
    async def go():
        probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = probe.sockets[0].getsockname()[1]
        probe.close()
        await probe.wait_closed()
        servers = []

        async def start_late():
            await asyncio.sleep(0.25)

            async def serve(reader, writer):
                writer.write(b"hello\n")
                await writer.drain()
                await reader.read()
                writer.close()

            servers.append(await asyncio.start_server(serve, "127.0.0.1", port))

        s = TransportSettings(connect_attempts=8, backoff_initial_s=0.05, backoff_max_s=0.1)
        t = open_transport(f"tcp://127.0.0.1:{port}", settings=s)
        late = asyncio.create_task(start_late())
        await t.connect()
        assert await t.read_frame(line_framer()) == b"hello\n"
        await late
        await t.close()
        servers[0].close()
        await servers[0].wait_closed()

    run(go())


def test_frame_log_at_debug(caplog):
    async def go():
        async with ScriptedPeer([(b"%R1Q,0:\r\n", b"%R1P,0,0:0\r\n")]) as peer:
            t = open_transport(peer.url, settings=FAST, name="geocom-test")
            await t.connect()
            await t.write(b"%R1Q,0:\r\n")
            await t.read_frame(line_framer())
            await t.close()

    with caplog.at_level(logging.DEBUG, logger="arcpose.transport"):
        run(go())
    lines = [r.getMessage() for r in caplog.records if r.name == "arcpose.transport"]
    assert "geocom-test tx '%R1Q,0:\\r\\n'" in lines
    assert "geocom-test rx '%R1P,0,0:0\\r\\n'" in lines


# -- serial (pyserial) ---------------------------------------------------------------------------


@pytest.mark.parametrize("byte_at_a_time", [False, True])
def test_serial_over_socket_url(byte_at_a_time):
    """pyserial's socket:// (a serial device server) through the serial transport."""

    async def go():
        async with ScriptedPeer(
            [(b"ping\n", b"".join(FRAMES))], byte_at_a_time=byte_at_a_time, close_after=True
        ) as peer:
            t = open_transport(f"socket://127.0.0.1:{peer.port}?baudrate=115200", settings=FAST)
            await t.connect()
            await t.write(b"ping\n")
            got = [await t.read_frame(line_framer(b"\n")) for _ in FRAMES]
            with pytest.raises(TransportClosed):
                await t.read_frame(line_framer(), 2.0)
            await t.close()
            assert not peer.mismatches
            return got

    assert run(go()) == FRAMES


def test_serial_over_a_pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    async def go():
        t = open_transport(f"{path}?baudrate=115200", settings=FAST)
        await t.connect()
        await t.write(b"%R1Q,0:\r\n")
        got = b""
        while not got.endswith(b"\n"):
            got += await asyncio.to_thread(os.read, master, 64)
        for b in b"%R1P,0,0:0\r\n":  # one byte at a time
            os.write(master, bytes([b]))
            await asyncio.sleep(0.001)
        frame = await t.read_frame(line_framer())
        with pytest.raises(TransportTimeout):
            await t.read_frame(line_framer(), 0.1)
        await t.close()
        return got, frame

    try:
        got, frame = run(go())
    finally:
        os.close(master)
        os.close(slave)
    assert got == b"%R1Q,0:\r\n" and frame == b"%R1P,0,0:0\r\n"


def test_serial_open_failure_is_typed():
    async def go():
        t = open_transport("/dev/does-not-exist?baudrate=9600", settings=TransportSettings(connect_attempts=1))
        with pytest.raises(ConnectFailed, match="does-not-exist"):
            await t.connect()

    run(go())


def test_serial_loop_url_and_abort():
    async def go():
        t = open_transport("loop://", settings=FAST)
        await t.connect()
        await t.write(b"abc\n")
        assert await t.read_frame(line_framer()) == b"abc\n"
        t.abort()
        t.abort()
        assert not t.is_open
        await t.connect()  # reopens
        await t.close()

    run(go())
