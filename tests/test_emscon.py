"""Leica emScon: byte-exact packet tables, the driver against a scripted peer and against the
emulator over real sockets, every injected fault, and a real-hardware test behind --tracker-url.

Reference for every value below: Leica Geosystems, ``ES_C_API_Def.h``, emScon TPI/SDK V3.6 (the
public C API header; "the header"):
- ``enum ES_DataType``: ES_DT_Command 0, ES_DT_Error 1, ES_DT_SingleMeasResult 2,
  ES_DT_MultiMeasResult 3, ES_DT_NivelResult 6, ES_DT_ReflectorPosResult 7,
  ES_DT_SystemStatusChange 8, ES_DT_SingleMeasResult2 9;
- ``enum ES_Command``: ES_C_SetUnits 5, ES_C_SetCoordinateSystemType 26,
  ES_C_StartMeasurement 49, ES_C_StopMeasurement 52;
- ``enum ES_LengthUnit`` ES_LU_Millimeter 1, ``ES_AngleUnit`` ES_AU_Degree 1, ``ES_TemperatureUnit``
  ES_TU_Celsius 0, ``ES_PressureUnit`` ES_PU_Mbar 0, ``ES_HumidityUnit`` ES_HU_RH 0,
  ``ES_CoordinateSystemType`` ES_CS_RHR 0;
- ``enum ES_ResultStatus``: ES_RS_AllOK 0, ES_RS_WrongParameter 3, ES_RS_Unknown 36,
  ES_RS_MeasurementStatusNotReady 10004 (ES_API_ERROR_OFFSET 10000 + 4);
- ``enum ES_SystemStatusChange``: ES_SSC_MeasStatus_Busy 26;
- structs under ``#pragma pack(4)`` with a 4-byte ``long`` (the header is written for it; the
  ROS port of it redefines ``long`` as int32_t "because Leica assumes long is always 4 bytes"):
  PacketHeaderT 8 bytes, BasicCommandCT 12, BasicCommandRT / ErrorResponseT 16, SetUnitsCT 32,
  SetCoordinateSystemTypeCT 16, SystemStatusChangeT 12, ReflectorPosResultT 36, NivelResultT 40,
  SingleMeasResultT 156 (ReturnDataT 12 + measMode + bIsTryMode + 17 doubles),
  SingleMeasResult2T 204 (23 doubles).

The hex below was written by hand from those layouts (little-endian int32, IEEE-754 doubles:
1234.5 = 0x40934A0000000000, -250.25 = 0xC06F480000000000, 987.125 = 0x408ED90000000000,
2**-7 = 0x3F80000000000000, 0.013671875 = 0x3F8C000000000000, 20.5 = 0x4034800000000000,
1013.25 = 0x408FAA0000000000, 45.0 = 0x4046800000000000, 2.5 = 0x4004000000000000).
"""

from __future__ import annotations

import asyncio
import inspect
import math
import time

import numpy as np
import pytest
from conftest_tracker import ScriptedPeer, hardware_tracker, run

from drivers.errors import BeamBroken, MeasurementTimeout, NotReady, TrackerTimeout
from drivers.interfaces import Tracker, TrackerState
from drivers.trackers import TrackerCommandError, TrackerLinkLost, TrackerProtocolError, make_tracker
from drivers.trackers import emscon as es
from drivers.transport import FrameError, TransportSettings
from sim.cell import make_sim_cell
from sim.emulators import emscon as emu_mod

FAST = TransportSettings(connect_attempts=2, backoff_initial_s=0.01)


def hx(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", "").replace("\n", ""))


Z = "0000000000000000"  # 0.0
# -- requests (client -> server) --
SET_UNITS = hx("20000000 00000000 05000000 01000000 01000000 00000000 00000000 00000000")
SET_RHR = hx("10000000 00000000 1a000000 00000000")
START = hx("0c000000 00000000 31000000")
STOP = hx("0c000000 00000000 34000000")
# -- replies (server -> client) --
ANSWER_SET_UNITS = hx("10000000 00000000 05000000 00000000")
ANSWER_SET_RHR = hx("10000000 00000000 1a000000 00000000")
ANSWER_START = hx("10000000 00000000 31000000 00000000")
ANSWER_START_NOT_READY = hx("10000000 00000000 31000000 14270000")  # 10004
ANSWER_START_WRONG_PARAMETER = hx("10000000 00000000 31000000 03000000")
ERROR_START_UNKNOWN = hx("10000000 01000000 31000000 24000000")  # ErrorResponseT(49, 36)
STATUS_MEAS_BUSY = hx("0c000000 08000000 1a000000")
REFLECTOR_POS = hx("24000000 07000000 00000000" + Z + Z + Z)
NIVEL = hx("28000000 06000000 00000000 00000000" + Z + Z + "0000000000803440")
MULTI_MEAS_20 = hx("14000000 03000000 01000000 02000000 03000000")  # a type-3 packet, skipped by size
VALUES = "00000000004a9340 0000000000486fc0 0000000000d98e40"  # 1234.5, -250.25, 987.125
STD = "000000000000803f 000000000000803f 000000000000803f 0000000000008c3f"  # 2**-7 x3, total
ENV = "0000000000803440 0000000000aa8f40 0000000000804640"  # 20.5 C, 1013.25 mbar, 45 %RH
RESULT = hx("9c000000 02000000 00000000 00000000 00000000" + VALUES + STD + Z * 3 + STD + ENV)
RESULT2 = hx("cc000000 09000000 00000000 00000000 00000000" + VALUES + STD + Z * 6 + STD + Z * 3 + ENV)


def test_enum_values_match_the_header():
    assert [int(es.DataType[n]) for n in ("Command", "Error", "SingleMeasResult", "NivelResult")] == [0, 1, 2, 6]
    assert [int(es.DataType[n]) for n in ("ReflectorPosResult", "SystemStatusChange", "SingleMeasResult2")] == [7, 8, 9]
    assert (es.Command.SetUnits, es.Command.SetCoordinateSystemType, es.Command.StartMeasurement) == (5, 26, 49)
    assert (es.LengthUnit.Millimeter, es.AngleUnit.Degree, es.CoordinateSystemType.RHR) == (1, 1, 0)
    assert es.RESULT_STATUS[10004] == "ES_RS_MeasurementStatusNotReady" and es.RESULT_STATUS[36] == "ES_RS_Unknown"


def test_struct_sizes_match_the_header():
    sizes = [
        (es.HEADER, 8),
        (es.BASIC_COMMAND_CT, 12),
        (es.BASIC_COMMAND_RT, 16),
        (es.ERROR_RESPONSE, 16),
        (es.SET_UNITS_CT, 32),
        (es.SET_COORDINATE_SYSTEM_TYPE_CT, 16),
        (es.SYSTEM_STATUS_CHANGE, 12),
        (es.REFLECTOR_POS_RESULT, 36),
        (es.NIVEL_RESULT, 40),
        (es.SINGLE_MEAS_RESULT, 156),
        (es.SINGLE_MEAS_RESULT2, 204),
    ]
    assert [s.size for s, _ in sizes] == [n for _, n in sizes]
    assert len(RESULT) == 156 and len(RESULT2) == 204 and len(NIVEL) == 40 and len(REFLECTOR_POS) == 36


@pytest.mark.parametrize(
    "encoded, expected",
    [
        (es.encode_set_units(), SET_UNITS),
        (es.encode_set_coordinate_system_type(), SET_RHR),
        (es.encode_start_measurement(), START),
        (es.encode_command(es.Command.StopMeasurement), STOP),
    ],
    ids=["SetUnits(mm,deg,C,mbar,RH)", "SetCoordinateSystemType(RHR)", "StartMeasurement", "StopMeasurement"],
)
def test_request_bytes(encoded, expected):
    assert encoded == expected


MEAS = dict(
    status=0,
    meas_mode=0,
    try_mode=False,
    values=(1234.5, -250.25, 987.125),
    std=(0.0078125,) * 3,
    std_total=0.013671875,
    temperature=20.5,
    pressure=1013.25,
    humidity=45.0,
)


@pytest.mark.parametrize(
    "frame, packet",
    [
        (ANSWER_START, es.CommandAnswer(49, 0)),
        (ANSWER_START_NOT_READY, es.CommandAnswer(49, 10004)),
        (ERROR_START_UNKNOWN, es.ErrorPacket(49, 36)),
        (STATUS_MEAS_BUSY, es.StatusChange(26)),
        (RESULT, es.MeasResult(form=2, **MEAS)),
        (RESULT2, es.MeasResult(form=9, **MEAS)),
        (NIVEL, es.Skipped(6, 40)),
        (REFLECTOR_POS, es.Skipped(7, 36)),
        (MULTI_MEAS_20, es.Skipped(3, 20)),
    ],
    ids=["answer", "answer-not-ready", "error", "status-change", "result", "result2", "nivel", "refl-pos", "type3"],
)
def test_reply_bytes(frame, packet):
    assert es.frame_length(frame[:7]) is None
    assert es.frame_length(frame[:8]) == len(frame)
    assert es.decode(frame) == packet


@pytest.mark.parametrize(
    "head",
    [
        "ffffffff 00000000",  # size -1
        "08000000 00000000",  # smaller than any packet with a body
        "00000100 02000000",  # 65536 + ... too large
        "64000000 02000000",  # a SingleMeasResult of 100 bytes
        "0c000000 01000000",  # an ErrorResponseT of 12 bytes
        "0c000000 00000000",  # a command answer without a status
        "10000000 2c010000",  # type 300
        "deadbeef deadbeef",
    ],
)
def test_garbage_headers(head):
    with pytest.raises(FrameError):
        es.frame_length(hx(head))


def test_emulator_encodes_the_same_tables():
    """The emulator's own encoder (sim/emulators/emscon.py, written separately from the header)
    gives the same bytes, and it does not borrow the driver's codec."""
    assert emu_mod.command_answer(49) == ANSWER_START
    assert emu_mod.error_response(49, 36) == ERROR_START_UNKNOWN
    assert emu_mod.status_change(26) == STATUS_MEAS_BUSY
    assert emu_mod.reflector_position(0.0, 0.0, 0.0) == REFLECTOR_POS
    assert emu_mod.nivel_result(0.0, 0.0, 20.5) == NIVEL
    # the emulator sends dStdTotal = sigma * sqrt(3) and zero pointing errors
    r = emu_mod.single_result((1234.5, -250.25, 987.125), 0.0078125, 20.5, 1013.25, 45.0)
    assert r[:20] == RESULT[:20] and r[20:68] == RESULT[20:68] and r[-24:] == RESULT[-24:]
    source = inspect.getsource(emu_mod)
    assert "drivers.trackers" not in source and "drivers.transport" not in source


# -- the driver against a scripted peer (expected protocol) ----------------------------------------

SETUP = [(SET_UNITS, ANSWER_SET_UNITS), (SET_RHR, ANSWER_SET_RHR)]


@pytest.mark.parametrize("byte_at_a_time", [False, True])
@pytest.mark.parametrize("result", [RESULT, RESULT2], ids=["SingleMeasResult", "SingleMeasResult2"])
def test_driver_protocol(byte_at_a_time, result):
    """Connect sends SetUnits then SetCoordinateSystemType; a measurement sends StartMeasurement
    and reads through a status change, a reflector position, the answer and a nivel result to
    the result, whole or one byte at a time."""
    script = [*SETUP, (START, STATUS_MEAS_BUSY + REFLECTOR_POS + ANSWER_START + NIVEL + MULTI_MEAS_20 + result)]

    async def go():
        async with ScriptedPeer(script, byte_at_a_time=byte_at_a_time) as peer:
            t = es.EmsconTracker(peer.url, settings=FAST)
            assert t.state is TrackerState.DISCONNECTED
            await t.connect(5.0)
            assert t.state is TrackerState.READY
            m = await t.measure(5.0)
            await t.close(1.0)
            assert not peer.mismatches, peer.mismatches
            return m

    m = run(go())
    assert m.xyz_mm == (1234.5, -250.25, 987.125)
    assert m.sigma_mm == 0.0078125


def scripted(script, body, limit_s=10.0):
    async def go():
        async with ScriptedPeer(script) as peer:
            t = es.EmsconTracker(peer.url, settings=FAST)
            try:
                return await body(t, peer)
            finally:
                await t.close(1.0)
                assert not peer.mismatches, peer.mismatches

    return run(go(), limit_s)


def test_error_packet_fails_the_measurement_as_a_beam_break_and_keeps_the_link():
    script = [*SETUP, (START, ANSWER_START + ERROR_START_UNKNOWN), (START, ANSWER_START + RESULT)]

    async def body(t, peer):
        await t.connect(2.0)
        with pytest.raises(BeamBroken, match="ES_RS_Unknown"):
            await t.measure(2.0)
        assert t.state is TrackerState.BEAM_BROKEN
        assert t.last_error == es.ErrorPacket(49, 36)
        m = await t.measure(2.0)  # same connection: the peer would see SetUnits again otherwise
        assert t.state is TrackerState.READY
        return m

    assert scripted(script, body).xyz_mm == (1234.5, -250.25, 987.125)


def test_error_packet_while_idle_does_not_fail_the_next_measurement():
    script = [
        (SET_UNITS, ANSWER_SET_UNITS),
        (SET_RHR, ANSWER_SET_RHR + ERROR_START_UNKNOWN),
        (START, ANSWER_START + RESULT),
    ]

    async def body(t, peer):
        await t.connect(2.0)
        await asyncio.sleep(0.05)  # the idle error packet arrives
        m = await t.measure(2.0)
        assert t.last_error == es.ErrorPacket(49, 36)
        return m

    assert scripted(script, body).xyz_mm[0] == 1234.5


@pytest.mark.parametrize(
    "reply, error",
    [
        (ANSWER_START_NOT_READY, NotReady),
        (ANSWER_START_WRONG_PARAMETER, TrackerCommandError),
        (hx("10000000 01000000 31000000 14270000"), NotReady),  # error packet with a not-ready status
    ],
)
def test_status_codes_map_to_typed_errors(reply, error):
    async def body(t, peer):
        await t.connect(2.0)
        with pytest.raises(error) as info:
            await t.measure(2.0)
        assert not isinstance(info.value, TrackerLinkLost)
        assert t.transport.is_open  # the exchange ended in step
        if error is TrackerCommandError:
            assert info.value.code == 3 and info.value.code_name == "ES_RS_WrongParameter"

    scripted([*SETUP, (START, reply)], body)


def test_refused_set_units_fails_connect():
    async def body(t, peer):
        with pytest.raises(TrackerCommandError, match="ES_RS_NotImplemented"):
            await t.connect(2.0)
        assert t.state is TrackerState.DISCONNECTED

    scripted([(SET_UNITS, hx("10000000 00000000 05000000 02000000"))], body)


def test_silent_peer_times_out_typed():
    async def body(t, peer):
        t0 = time.monotonic()
        with pytest.raises(TrackerTimeout):
            await t.connect(0.3)
        assert time.monotonic() - t0 < 1.3

    scripted([(SET_UNITS, b"")], body)


# -- the driver against the emulator (real sockets) ----------------------------------------------


def sim_cell(seed=3):
    return make_sim_cell(seed=seed, connected=True, acceptance_half_angle_deg=180.0)


def truth(cell) -> np.ndarray:
    pose = cell.robot.target_pose()
    t = cell.tracker.base_in_sensor
    return t[:3, :3] @ pose[:3, 3] + t[:3, 3]


def with_emulator(body, limit_s=15.0, **options):
    async def go():
        cell = sim_cell()
        emu = await emu_mod.start(port=0, cell=cell, **options)
        t = make_tracker("emscon", emu.url, settings=FAST)
        try:
            return await body(t, emu, cell)
        finally:
            await t.close(1.0)
            await emu.aclose()

    return run(go(), limit_s)


@pytest.mark.parametrize("form", [2, 9])
def test_driver_against_emulator(form):
    async def body(t, emu, cell):
        assert isinstance(t, Tracker)
        await t.connect(2.0)
        points = [await t.measure(2.0) for _ in range(5)]
        return points, truth(cell), cell.tracker.sigma_at_mm(float(np.linalg.norm(truth(cell))))

    points, true, sigma = with_emulator(body, result_form=form, chatter=True)
    for m in points:
        # mm, not metres: the emulator starts in metres, so this also proves SetUnits took effect
        assert np.all(np.abs(np.array(m.xyz_mm) - true) < 6 * sigma)
        assert m.sigma_mm == pytest.approx(sigma)


@pytest.mark.parametrize(
    "fault, error",
    [
        ("drop", TrackerLinkLost),
        ("garbage", TrackerProtocolError),
        ("beam_break", BeamBroken),
        ("delay", MeasurementTimeout),
    ],
)
def test_injected_faults_give_typed_errors_in_time(fault, error):
    timeout_s = 0.5

    async def body(t, emu, cell):
        await t.connect(2.0)
        await t.measure(2.0)
        emu.faults.inject(fault, delay_s=3.0)
        t0 = time.monotonic()
        with pytest.raises(error):
            await t.measure(timeout_s)
        elapsed = time.monotonic() - t0
        m = await t.measure(5.0)  # recovers: reconnects if the link went down
        return elapsed, m, emu.connections

    elapsed, m, connections = with_emulator(body)
    assert elapsed < timeout_s + 1.0
    assert all(math.isfinite(v) for v in m.xyz_mm)
    assert connections == (1 if fault == "beam_break" else 2)


def test_sim_not_ready_and_unresponsive():
    async def body(t, emu, cell):
        await t.connect(2.0)
        cell.tracker.inject_not_ready(cell.tracker.measure_count + 1)
        with pytest.raises(NotReady):
            await t.measure(1.0)
        assert t.state is TrackerState.NOT_READY
        cell.tracker.inject_timeout(cell.tracker.measure_count + 1)  # the instrument never answers
        t0 = time.monotonic()
        with pytest.raises(MeasurementTimeout):
            await t.measure(0.3)
        assert time.monotonic() - t0 < 1.3
        await t.measure(2.0)

    with_emulator(body)


def test_not_connected_busy_and_close():
    async def body(t, emu, cell):
        with pytest.raises(NotReady, match="not connected"):
            await t.measure(1.0)
        await t.connect(2.0)
        emu.faults.inject("delay", delay_s=0.3)
        first = asyncio.create_task(t.measure(2.0))
        await asyncio.sleep(0.05)
        assert t.state is TrackerState.BUSY
        with pytest.raises(NotReady, match="busy"):
            await t.measure(1.0)
        await first
        await t.close(1.0)
        await t.close(1.0)
        assert t.state is TrackerState.DISCONNECTED
        with pytest.raises(NotReady):
            await t.measure(1.0)
        with pytest.raises(ValueError):
            await t.measure(0)

    with_emulator(body)


def test_cancelled_measurement_closes_the_link_and_the_next_one_reconnects():
    async def body(t, emu, cell):
        await t.connect(2.0)
        emu.faults.inject("delay", delay_s=0.5)
        task = asyncio.create_task(t.measure(5.0))
        await asyncio.sleep(0.1)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not t.transport.is_open
        await t.measure(2.0)
        return emu.connections

    assert with_emulator(body) == 2


def test_connect_to_nothing_is_link_lost():
    async def go():
        t = es.EmsconTracker("tcp://127.0.0.1:1", settings=FAST)
        with pytest.raises(TrackerLinkLost):
            await t.connect(2.0)
        assert t.state is TrackerState.DISCONNECTED
        await t.close(1.0)

    run(go())


# -- real hardware ---------------------------------------------------------------------------------


def test_real_emscon_tracker(request):
    url = hardware_tracker(request, "emscon")

    async def go():
        t = make_tracker("emscon", url)
        await t.connect(10.0)
        try:
            return await t.measure(30.0)
        finally:
            await t.close(5.0)

    m = run(go(), 60.0)
    assert all(math.isfinite(v) for v in m.xyz_mm)
