"""Leica GeoCOM: byte-exact request/reply tables, the driver against a scripted peer (TCP and
pyserial socket://), against the emulator over TCP and over a pty, every injected fault, and a
real-hardware test behind --tracker-url.

Reference: Leica Geosystems, *GeoCOM Reference Manual*, TPS1200/TS30/TM30, version 1.50:
- chapter 2, "ASCII protocol" (pp. 7-8): request ``[<LF>]%R1Q,<RPC>[,<TrId>]:[<P0>][,<P1>,...]<Term>``, reply
  ``%R1P,<RC_COM>[,<TrId>]:<RC>[,<P0>,<P1>,...]<Term>``, terminator CR LF, the reply's TrId is
  the request's (0 if it had none); the manual's example reply to CSV_GetDateTime (5008) is
  ``%R1P,0,0:0,1996,'07','19','10','13','2f'``;
- COM_NullProc is RPC 0; TMC_DoMeasure is RPC 2008 (``Command[long],Mode[long]``, reply ``RC``);
  TMC_GetSimpleCoord is RPC 2116 (§17.8.6, ``WaitTime[long],eProg[long]``, reply
  ``RC,dCoordE,dCoordN,dCoordH`` in metres, zeros and an error RC without a valid distance);
- §17.3: TMC_MEASURE_PRG TMC_DEF_DIST = 1, TMC_CLEAR = 3; TMC_INCLINE_PRG TMC_MEA_INC = 0,
  TMC_AUTO_INC = 1, TMC_PLANE_INC = 2;
- appendix, return codes: GRC_OK 0, GRC_TIME_OUT 6, GRC_SYSBUSY 13,
  GRC_TMC_NO_FULL_CORRECTION 1283 and GRC_TMC_ACCURACY_GUARANTEE 1284 (warnings: the result is
  there), GRC_TMC_ANGLE_OK 1285 (angles only), GRC_TMC_ANGLE_ERROR 1290, GRC_TMC_DIST_ERROR 1292
  (no distance: "no aim"), GRC_TMC_BUSY 1293, GRC_COM_CANT_DECODE_REQ 3080,
  GRC_COM_PROC_UNAVAIL 3081.
The coordinate values in the tables are from a logged TS16 session of ``%R1Q,2116:300,1``.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import time

import numpy as np
import pytest
from conftest_tracker import ScriptedPeer, hardware_tracker, run

from drivers.errors import BeamBroken, MeasurementTimeout, NotReady
from drivers.interfaces import Tracker, TrackerState
from drivers.trackers import TrackerCommandError, TrackerLinkLost, TrackerProtocolError, make_tracker
from drivers.trackers import geocom as gc
from drivers.transport import FrameError, TransportSettings
from sim.cell import make_sim_cell
from sim.emulators import geocom as emu_mod

FAST = TransportSettings(connect_attempts=2, backoff_initial_s=0.01)

NULLPROC = b"\n%R1Q,0,1:\r\n"  # leading LF clears the instrument's buffer (chapter 2)
DO_MEASURE = b"%R1Q,2008,2:1,1\r\n"  # TMC_DEF_DIST, TMC_AUTO_INC
GET_COORD = b"%R1Q,2116,3:3000,1\r\n"  # WaitTime 3000 ms, TMC_AUTO_INC
COORD = b"3.235880297852099,2.869479796171803,0.261194858393121"
COORD_MM = (3235.880297852099, 2869.479796171803, 261.194858393121)


@pytest.mark.parametrize(
    "args, expected",
    [
        ((0, (), 1), b"%R1Q,0,1:\r\n"),
        ((0, ()), b"%R1Q,0:\r\n"),
        ((2008, (1, 1), 2), b"%R1Q,2008,2:1,1\r\n"),
        ((2116, (300, 1)), b"%R1Q,2116:300,1\r\n"),
        ((2116, (3000, gc.TMC_AUTO_INC), 3), b"%R1Q,2116,3:3000,1\r\n"),
        ((2008, (gc.TMC_CLEAR, gc.TMC_MEA_INC), 7), b"%R1Q,2008,7:3,0\r\n"),
    ],
)
def test_request_bytes(args, expected):
    assert gc.encode_request(*args) == expected
    assert gc.encode_request(*args, clear=True) == b"\n" + expected


@pytest.mark.parametrize(
    "line, reply",
    [
        (b"%R1P,0,0:0\r\n", gc.Reply(0, 0, 0, ())),
        (b"%R1P,0,3:0," + COORD + b"\r\n", gc.Reply(0, 3, 0, tuple(COORD.decode().split(",")))),
        (b"%R1P,0,0:1284,1.5,2.5,0.25\r\n", gc.Reply(0, 0, 1284, ("1.5", "2.5", "0.25"))),
        (b"%R1P,0,0:1292,0,0,0\r\n", gc.Reply(0, 0, 1292, ("0", "0", "0"))),
        (
            b"%R1P,0,0:0,1996,'07','19','10','13','2f'",
            gc.Reply(0, 0, 0, ("1996", "'07'", "'19'", "'10'", "'13'", "'2f'")),
        ),
        (b"%R1P,3080,0:\r\n", gc.Reply(3080, 0, 0, ())),
        (b"%R1P,0:0\r\n", gc.Reply(0, 0, 0, ())),  # no TrId in the reply
    ],
)
def test_reply_bytes(line, reply):
    assert gc.decode_reply(line) == reply


@pytest.mark.parametrize("line", [b"hello\r\n", b"%R1P,x,0:0\r\n", b"%R1Q,0:\r\n", b"%R1P,0,0:\r\n", b"\xff\x00\r\n"])
def test_garbage_replies(line):
    with pytest.raises(FrameError):
        gc.decode_reply(line)


def test_return_codes_match_the_manual():
    names = {0: "GRC_OK", 1283: "GRC_TMC_NO_FULL_CORRECTION", 1284: "GRC_TMC_ACCURACY_GUARANTEE"}
    names |= {1285: "GRC_TMC_ANGLE_OK", 1292: "GRC_TMC_DIST_ERROR", 1293: "GRC_TMC_BUSY", 3081: "GRC_COM_PROC_UNAVAIL"}
    assert {k: gc.RETURN_CODES[k] for k in names} == names
    assert gc.WARNING_CODES == {1283, 1284}
    assert 1292 in gc.NO_POINT_CODES and 1293 in gc.NOT_READY_CODES
    assert (gc.RPC_COM_NULLPROC, gc.RPC_TMC_DO_MEASURE, gc.RPC_TMC_GET_SIMPLE_COORD) == (0, 2008, 2116)


def test_emulator_encodes_the_same_tables():
    """The emulator (sim/emulators/geocom.py) encodes replies on its own, to the same bytes."""
    e, n, h = (float(v) for v in COORD.split(b","))
    assert emu_mod.GeocomEmulator._reply(3, 0, e, n, h) == b"%R1P,0,3:0," + COORD + b"\r\n"
    assert emu_mod.GeocomEmulator._reply(0, 0) == b"%R1P,0,0:0\r\n"
    source = inspect.getsource(emu_mod)
    assert "drivers.trackers" not in source and "drivers.transport" not in source


# -- the driver against a scripted peer -----------------------------------------------------------

SCRIPT = [
    (NULLPROC, b"%R1P,0,1:0\r\n"),
    (DO_MEASURE, b"%R1P,0,2:0\r\n"),
    (GET_COORD, b"%R1P,0,3:0," + COORD + b"\r\n"),
]


@pytest.mark.parametrize("byte_at_a_time", [False, True])
@pytest.mark.parametrize("scheme", ["tcp", "socket"])
def test_driver_protocol(byte_at_a_time, scheme):
    """NullProc on connect, then DoMeasure and GetSimpleCoord; E, N, H in m become x, y, z in mm.
    Over TCP and over pyserial's socket:// (a serial device server), whole or byte by byte."""

    async def go():
        async with ScriptedPeer(SCRIPT, byte_at_a_time=byte_at_a_time) as peer:
            t = gc.GeoComTracker(f"{scheme}://127.0.0.1:{peer.port}", settings=FAST)
            await t.connect(5.0)
            m = await t.measure(10.0)
            await t.close(1.0)
            assert not peer.mismatches, peer.mismatches
            return m, t.last_warning

    m, warning = run(go())
    assert m.xyz_mm == pytest.approx(COORD_MM, rel=1e-15)
    assert m.sigma_mm is None and warning is None


def scripted(script, body, **options):
    async def go():
        async with ScriptedPeer(script) as peer:
            t = gc.GeoComTracker(peer.url, settings=FAST, **options)
            try:
                return await body(t, peer)
            finally:
                await t.close(1.0)
                assert not peer.mismatches, peer.mismatches

    return run(go())


def test_stale_replies_are_discarded_by_transaction_id():
    late = b"%R1P,0,7:0,9,9,9\r\n"  # a reply to an earlier request that timed out
    script = [SCRIPT[0], SCRIPT[1], (GET_COORD, late + b"\r\n" + b"%R1P,0,3:0," + COORD + b"\r\n")]

    async def body(t, peer):
        await t.connect(2.0)
        return await t.measure(10.0)

    assert scripted(script, body).xyz_mm == pytest.approx(COORD_MM, rel=1e-15)


@pytest.mark.parametrize("rc", [1283, 1284])
def test_warning_codes_still_give_the_point(rc):
    script = [SCRIPT[0], SCRIPT[1], (GET_COORD, f"%R1P,0,3:{rc},".encode() + COORD + b"\r\n")]

    async def body(t, peer):
        await t.connect(2.0)
        m = await t.measure(10.0)
        return m, t.last_warning

    m, warning = scripted(script, body)
    assert m.xyz_mm == pytest.approx(COORD_MM, rel=1e-15)
    assert warning == (rc, gc.RETURN_CODES[rc])


@pytest.mark.parametrize(
    "reply, error",
    [
        (b"%R1P,0,3:1292,0,0,0\r\n", BeamBroken),  # TMC_DIST_ERROR
        (b"%R1P,0,3:1285,0,0,0\r\n", BeamBroken),  # TMC_ANGLE_OK: no distance
        (b"%R1P,0,3:1293,0,0,0\r\n", NotReady),  # TMC_BUSY
        (b"%R1P,0,3:6,0,0,0\r\n", MeasurementTimeout),  # GRC_TIME_OUT
        (b"%R1P,0,3:1290,0,0,0\r\n", TrackerCommandError),  # TMC_ANGLE_ERROR
        (b"%R1P,3080,3:\r\n", TrackerProtocolError),  # RC_COM: the request was not understood
        (b"%R1P,0,3:0,1.0,2.0\r\n", TrackerProtocolError),  # two values, not three
        (b"%R1P,0,3:0,1.0,nan,2.0\r\n", TrackerProtocolError),
    ],
)
def test_return_codes_map_to_typed_errors(reply, error):
    async def body(t, peer):
        await t.connect(2.0)
        t0 = time.monotonic()
        with pytest.raises(error) as info:
            await t.measure(10.0)
        assert time.monotonic() - t0 < 1.0
        if error is TrackerCommandError:
            assert info.value.code == 1290
        if error in (BeamBroken, NotReady, TrackerCommandError):
            assert t.transport.is_open  # in step: the link stays

    scripted([SCRIPT[0], SCRIPT[1], (GET_COORD, reply)], body)


def test_do_measure_errors_and_wait_time_follow_the_timeout():
    script = [
        SCRIPT[0],
        (DO_MEASURE, b"%R1P,0,2:13\r\n"),  # GRC_SYSBUSY
        (b"%R1Q,2008,3:1,1\r\n", b"%R1P,0,3:0\r\n"),
        (b"%R1Q,2116,4:500,1\r\n", b"%R1P,0,4:0," + COORD + b"\r\n"),  # half of a 1 s timeout
    ]

    async def body(t, peer):
        await t.connect(2.0)
        with pytest.raises(NotReady):
            await t.measure(10.0)
        assert t.state is TrackerState.NOT_READY
        return await t.measure(1.0)

    assert scripted(script, body).xyz_mm == pytest.approx(COORD_MM, rel=1e-15)


def test_garbage_reply_closes_the_link():
    async def body(t, peer):
        await t.connect(2.0)
        with pytest.raises(TrackerProtocolError):
            await t.measure(5.0)
        assert not t.transport.is_open

    scripted([SCRIPT[0], (DO_MEASURE, b"\x15garbage\r\n")], body)


def test_bad_options():
    for kw in ({"wait_ms": -1}, {"sigma_mm": 0.0}, {"sigma_mm": float("nan")}):
        with pytest.raises(ValueError):
            gc.GeoComTracker("tcp://127.0.0.1:1", **kw)


# -- the emulator on its own: requests as the manual writes them ----------------------------------


def test_emulator_answers_manual_requests():
    async def go():
        emu = await emu_mod.start(port=0)
        reader, writer = await asyncio.open_connection(emu.host, emu.port)
        replies = []
        for req in (
            b"\n%R1Q,0:\r\n",
            b"%R1Q,2116:300,1\r\n",  # no distance measured yet
            b"%R1Q,2008:1,1\r\n",
            b"%R1Q,2008,5:99,1\r\n",  # no such measurement program
            b"%R1Q,9999,6:\r\n",
            b"hello\r\n",
        ):
            writer.write(req)
            await writer.drain()
            replies.append(await reader.readline())
        writer.close()
        await writer.wait_closed()
        await emu.aclose()
        return replies

    replies = run(go())
    assert replies == [
        b"%R1P,0,0:0\r\n",
        b"%R1P,0,0:1285,0.0,0.0,0.0\r\n",
        b"%R1P,0,0:0\r\n",
        b"%R1P,0,5:2\r\n",
        b"%R1P,3081,6:0\r\n",
        b"%R1P,3080,0:0\r\n",
    ]


# -- the driver against the emulator: TCP, socket:// and a pty ------------------------------------


def sim_cell(seed=5):
    return make_sim_cell(seed=seed, connected=True, acceptance_half_angle_deg=180.0)


def truth(cell) -> np.ndarray:
    pose = cell.robot.target_pose()
    t = cell.tracker.base_in_sensor
    return t[:3, :3] @ pose[:3, 3] + t[:3, 3]


def url_of(emu, link: str) -> str:
    return {
        "tcp": emu.url,
        "socket": f"socket://{emu.host}:{emu.port}?baudrate=115200",
        "pty": f"{emu.pty_path}?baudrate=115200",
    }[link]


def with_emulator(link, body, limit_s=15.0, **options):
    async def go():
        cell = sim_cell()
        emu = await emu_mod.start(port=0, cell=cell, pty=(link == "pty"), **options)
        t = make_tracker("geocom", url_of(emu, link), settings=FAST)
        try:
            return await body(t, emu, cell)
        finally:
            await t.close(1.0)
            await emu.aclose()

    return run(go(), limit_s)


@pytest.mark.parametrize("link", ["tcp", "socket", "pty"])
def test_driver_against_emulator(link):
    async def body(t, emu, cell):
        assert isinstance(t, Tracker)
        await t.connect(2.0)
        points = [await t.measure(2.0) for _ in range(4)]
        return points, truth(cell), cell.tracker.sigma_at_mm(float(np.linalg.norm(truth(cell)))), emu.requests

    points, true, sigma, requests = with_emulator(link, body)
    for m in points:
        assert np.all(np.abs(np.array(m.xyz_mm) - true) < 6 * sigma)
    assert requests[:3] == [b"%R1Q,0,1:", b"%R1Q,2008,2:1,1", b"%R1Q,2116,3:1000,1"]


def test_emulator_warning_code():
    async def body(t, emu, cell):
        await t.connect(2.0)
        m = await t.measure(2.0)
        return m, t.last_warning

    m, warning = with_emulator("tcp", body, warn=1284)
    assert all(math.isfinite(v) for v in m.xyz_mm) and warning == (1284, "GRC_TMC_ACCURACY_GUARANTEE")


FAULTS = [
    ("drop", TrackerLinkLost),
    ("garbage", TrackerProtocolError),
    ("beam_break", BeamBroken),
    ("delay", MeasurementTimeout),
]


@pytest.mark.parametrize("link", ["tcp", "pty"])
@pytest.mark.parametrize("fault, error", FAULTS, ids=[f for f, _ in FAULTS])
def test_injected_faults_give_typed_errors_in_time(link, fault, error):
    timeout_s = 0.5

    async def body(t, emu, cell):
        await t.connect(2.0)
        await t.measure(2.0)
        emu.faults.inject(fault, delay_s=1.0)
        t0 = time.monotonic()
        with pytest.raises(error):
            await t.measure(timeout_s)
        elapsed = time.monotonic() - t0
        if link == "pty" and fault == "drop":
            return elapsed, None  # the pty is gone, as a pulled cable
        return elapsed, await t.measure(5.0)  # recovers (after the late reply, on a pty)

    elapsed, m = with_emulator(link, body)
    assert elapsed < timeout_s + 1.0
    assert m is None or all(math.isfinite(v) for v in m.xyz_mm)


def test_not_connected_and_close():
    async def body(t, emu, cell):
        with pytest.raises(NotReady, match="not connected"):
            await t.measure(1.0)
        await t.connect(2.0)
        assert t.state is TrackerState.READY
        await t.close(1.0)
        await t.close(1.0)
        assert t.state is TrackerState.DISCONNECTED

    with_emulator("tcp", body)


# -- real hardware ---------------------------------------------------------------------------------


def test_real_geocom_instrument(request):
    url = hardware_tracker(request, "geocom")

    async def go():
        t = make_tracker("geocom", url)
        await t.connect(10.0)
        try:
            return await t.measure(30.0)
        finally:
            await t.close(5.0)

    m = run(go(), 60.0)
    assert all(math.isfinite(v) for v in m.xyz_mm)
