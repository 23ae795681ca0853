"""Leica emScon: the binary TCP protocol of the LTD500/600/800 and AT901 laser trackers.

Source: Leica Geosystems, ``ES_C_API_Def.h`` (emScon TPI/SDK V3.6, the public C API header),
referred to below as "the header". What this module relies on:

- Every packet starts with ``PacketHeaderT {long lPacketSize; enum ES_DataType type;}``, where
  ``lPacketSize`` counts the whole packet. The server is Windows/ARM-32, so ``long`` and enums are
  4-byte little-endian, and the header packs structs to 4 bytes (``#pragma pack(4)``); doubles
  are IEEE 754, little-endian.
- ``ES_DataType``: command 0, error 1, single measurement result 2, nivel (level) result 6,
  reflector position 7, system status change 8, single measurement result 2nd form 9. Types 3-5
  and 10-11 (multi-point, probe and 6-DoF results) are skipped by their size, as is any other
  type that is not garbage.
- A command goes out as ``BasicCommandCT`` (+ its parameters) and is answered by
  ``BasicCommandRT {header; command; status}`` (+ results); ``status`` is an ``ES_ResultStatus``,
  0 = ``ES_RS_AllOK``.
- ``ErrorResponseT {header; command; status}`` (type 1) is sent unsolicited, e.g. when the beam
  breaks ("called on unsolicited error, e.g. beam break", in Leica's sample client).
- ``SingleMeasResultT``: ``ReturnDataT {header; status}``, ``measMode``, ``bIsTryMode``, then 17
  doubles: dVal1-3, dStd1-3, dStdTotal, dPointingError1-3, dAprioriStd1-3, dAprioriStdTotal,
  dTemperature, dPressure, dHumidity (156 bytes). ``SingleMeasResult2T`` has 23 doubles: dVal1-3,
  dStd1-3, dStdTotal, dCovar12/13/23, dPointingErrorH/V/D, dAprioriStd1-3, dAprioriStdTotal,
  dAprioriCovar12/13/23, dTemperature, dPressure, dHumidity (204 bytes).

On every (re)connect the driver sends ``ES_C_SetUnits`` (millimetre, degree, Celsius, mbar, %RH)
and ``ES_C_SetCoordinateSystemType(ES_CS_RHR)``, so that dVal1-3 are x, y, z in mm in the
tracker's right-handed Cartesian frame {S}. A measurement is ``ES_C_StartMeasurement``, its
command answer, then the result. An error packet that arrives during a measurement fails it as
:class:`BeamBroken` (or :class:`NotReady` for the "not ready" statuses below); one that arrives
while idle is logged and only recorded in ``last_error``.

``sigma_mm`` is the RMS of dStd1-3 (per axis, mm). ``timestamp_s`` is the host's monotonic
clock at the result's arrival: the result carries no time of its own.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from enum import IntEnum

from drivers.errors import BeamBroken, NotReady
from drivers.interfaces import Measurement, TrackerState
from drivers.trackers.base import LinkedTracker
from drivers.trackers.errors import TrackerCommandError, TrackerProtocolError
from drivers.transport import FrameError, Transport, TransportSettings, open_transport

log = logging.getLogger("arcpose.trackers.emscon")

DEFAULT_PORT = 700
MAX_PACKET = 65536  # generous: the largest answers (reflector lists) are far smaller


class DataType(IntEnum):
    """``enum ES_DataType`` of the header."""

    Command = 0
    Error = 1
    SingleMeasResult = 2
    MultiMeasResult = 3
    StationaryProbeMeasResult = 4
    ContinuousProbeMeasResult = 5
    NivelResult = 6
    ReflectorPosResult = 7
    SystemStatusChange = 8
    SingleMeasResult2 = 9
    MultiMeasResult2 = 10
    ProbePosResult = 11
    Unknown = 99


class Command(IntEnum):
    """The ``enum ES_Command`` values this driver (and its emulator) use."""

    ExitApplication = 0
    GetSystemStatus = 1
    SetUnits = 5
    Initialize = 7
    SetCoordinateSystemType = 26
    StartMeasurement = 49
    StopMeasurement = 52
    Unknown = 64


class LengthUnit(IntEnum):
    Meter = 0
    Millimeter = 1
    Micron = 2
    Foot = 3
    Yard = 4
    Inch = 5


class AngleUnit(IntEnum):
    Radian = 0
    Degree = 1
    Gon = 2


class TemperatureUnit(IntEnum):
    Celsius = 0
    Fahrenheit = 1


class PressureUnit(IntEnum):
    Mbar = 0
    HPascal = 1
    KPascal = 2
    MmHg = 3
    Psi = 4
    InH2O = 5
    InHg = 6


class HumidityUnit(IntEnum):
    RH = 0


class CoordinateSystemType(IntEnum):
    RHR = 0  # right-handed rectangular: Cartesian x, y, z
    LHRX = 1
    LHRY = 2
    LHRZ = 3
    CCW = 4
    CCC = 5
    SCW = 6
    SCC = 7


class SystemStatusChange(IntEnum):
    """The ``enum ES_SystemStatusChange`` values the driver acts on or names in its log."""

    UnitsChanged = 6
    CoordinateSystemTypeChanged = 12
    MeasStatus_NotReady = 25
    MeasStatus_Busy = 26
    MeasStatus_Ready = 27
    SensorDetected = 850
    SensorDisconnected = 851
    TPConnectionClosing = 997
    ServerClosing = 998
    ServerStarted = 999


# enum ES_ResultStatus: the codes the driver names (all others are reported by number).
RESULT_STATUS = {
    0: "ES_RS_AllOK",
    1: "ES_RS_ServerBusy",
    2: "ES_RS_NotImplemented",
    3: "ES_RS_WrongParameter",
    23: "ES_RS_WrongCurrentReflector",
    26: "ES_RS_NoTPFound",
    28: "ES_RS_NoLastMeasuredPoint",
    35: "ES_RS_UsageConflict",
    36: "ES_RS_Unknown",
    38: "ES_RS_NoTrackerConnected",
    39: "ES_RS_TrackerNotInitialized",
    40: "ES_RS_ModuleNotStarted",
    41: "ES_RS_ModuleTimedOut",
    10004: "ES_RS_MeasurementStatusNotReady",
    10005: "ES_RS_ADMStartUpBusy",
    10009: "ES_RS_NoStationaryResult",
    10010: "ES_RS_SensorNotLeveled",
    10012: "ES_RS_SensorNotWarmedUp",
    10013: "ES_RS_SensorNotStable",
    10014: "ES_RS_SystemNotReadyForMeasurement",
    10015: "ES_RS_CommunicationWithSensorFailed",
}
# The instrument cannot measure now (busy, warming up, not initialised ...): NotReady.
NOT_READY_STATUSES = frozenset({1, 26, 38, 39, 40, 41, 10004, 10005, 10010, 10012, 10013, 10014, 10015})
# No point was measured (the reflector was not there): BeamBroken.
NO_POINT_STATUSES = frozenset({10009})


def status_name(code: int) -> str:
    return RESULT_STATUS.get(code, f"status {code}")


# -- packet layouts (little-endian, 4-byte packing) -------------------------------------------------

HEADER = struct.Struct("<ii")  # PacketHeaderT
BASIC_COMMAND_CT = struct.Struct("<iii")  # header, command
SET_UNITS_CT = struct.Struct("<iii5i")  # header, command, SystemUnitsDataT (5 enums)
SET_COORDINATE_SYSTEM_TYPE_CT = struct.Struct("<iiii")  # header, command, coordSysType
BASIC_COMMAND_RT = struct.Struct("<iiii")  # header, command, status
ERROR_RESPONSE = struct.Struct("<iiii")  # ErrorResponseT: header, command, status
SYSTEM_STATUS_CHANGE = struct.Struct("<iii")  # header, systemStatusChange
SINGLE_MEAS_RESULT = struct.Struct("<iiiii17d")  # ReturnDataT, measMode, bIsTryMode, 17 doubles
SINGLE_MEAS_RESULT2 = struct.Struct("<iiiii23d")  # ReturnDataT, measMode, bIsTryMode, 23 doubles
NIVEL_RESULT = struct.Struct("<iiii3d")  # ReturnDataT, nivelStatus, 3 doubles
REFLECTOR_POS_RESULT = struct.Struct("<iii3d")  # ReturnDataT, 3 doubles

# Types whose size is fixed by the header; a packet of such a type with another size is garbage.
FIXED_SIZES = {
    DataType.Error: ERROR_RESPONSE.size,
    DataType.SingleMeasResult: SINGLE_MEAS_RESULT.size,
    DataType.NivelResult: NIVEL_RESULT.size,
    DataType.ReflectorPosResult: REFLECTOR_POS_RESULT.size,
    DataType.SystemStatusChange: SYSTEM_STATUS_CHANGE.size,
    DataType.SingleMeasResult2: SINGLE_MEAS_RESULT2.size,
}
MIN_PACKET = 12  # the smallest packet with a body (BasicCommandCT, SystemStatusChangeT)


def frame_length(buffer: bytes) -> int | None:
    """The framer for :meth:`Transport.read_frame`: the packet size once the header is in,
    after checking that the header can be an emScon packet at all."""
    if len(buffer) < HEADER.size:
        return None
    size, dtype = HEADER.unpack_from(buffer)
    if not MIN_PACKET <= size <= MAX_PACKET:
        raise FrameError(f"emScon packet size {size} outside {MIN_PACKET}..{MAX_PACKET}")
    if not 0 <= dtype <= 255:
        raise FrameError(f"emScon packet type {dtype} is not an ES_DataType")
    fixed = FIXED_SIZES.get(dtype)
    if fixed is not None and size != fixed:
        raise FrameError(f"emScon {DataType(dtype).name} packet of {size} bytes (must be {fixed})")
    if dtype == DataType.Command and size < BASIC_COMMAND_RT.size:
        raise FrameError(f"emScon command answer of {size} bytes (at least {BASIC_COMMAND_RT.size})")
    return size


# -- encoding (client -> server) -------------------------------------------------------------------


def encode_command(command: int) -> bytes:
    """A command without parameters (``BasicCommandCT``)."""
    return BASIC_COMMAND_CT.pack(BASIC_COMMAND_CT.size, DataType.Command, command)


def encode_set_units(
    length: int = LengthUnit.Millimeter,
    angle: int = AngleUnit.Degree,
    temperature: int = TemperatureUnit.Celsius,
    pressure: int = PressureUnit.Mbar,
    humidity: int = HumidityUnit.RH,
) -> bytes:
    """``SetUnitsCT`` (default: mm, degrees, Celsius, mbar, %RH)."""
    return SET_UNITS_CT.pack(
        SET_UNITS_CT.size, DataType.Command, Command.SetUnits, length, angle, temperature, pressure, humidity
    )


def encode_set_coordinate_system_type(cs: int = CoordinateSystemType.RHR) -> bytes:
    return SET_COORDINATE_SYSTEM_TYPE_CT.pack(
        SET_COORDINATE_SYSTEM_TYPE_CT.size, DataType.Command, Command.SetCoordinateSystemType, cs
    )


def encode_start_measurement() -> bytes:
    return encode_command(Command.StartMeasurement)


# -- decoding (server -> client) -------------------------------------------------------------------


@dataclass(frozen=True)
class CommandAnswer:
    command: int
    status: int
    payload: bytes = b""  # the command's results after the status (unused here)


@dataclass(frozen=True)
class ErrorPacket:
    command: int
    status: int


@dataclass(frozen=True)
class StatusChange:
    code: int


@dataclass(frozen=True)
class MeasResult:
    """A ``SingleMeasResultT`` (``form`` 2) or ``SingleMeasResult2T`` (``form`` 9)."""

    form: int
    status: int
    meas_mode: int
    try_mode: bool
    values: tuple[float, float, float]
    std: tuple[float, float, float]
    std_total: float
    temperature: float
    pressure: float
    humidity: float


@dataclass(frozen=True)
class Skipped:
    """A packet of a type this driver does not use (nivel, reflector position, probe ...)."""

    dtype: int
    size: int


Packet = CommandAnswer | ErrorPacket | StatusChange | MeasResult | Skipped


def decode(frame: bytes) -> Packet:
    """One whole packet (as framed by :func:`frame_length`)."""
    n = frame_length(frame)
    if n != len(frame):
        raise FrameError(f"emScon packet of {len(frame)} bytes, header says {n}")
    _, dtype = HEADER.unpack_from(frame)
    if dtype == DataType.Command:
        _, _, command, status = BASIC_COMMAND_RT.unpack_from(frame)
        return CommandAnswer(command, status, frame[BASIC_COMMAND_RT.size :])
    if dtype == DataType.Error:
        _, _, command, status = ERROR_RESPONSE.unpack(frame)
        return ErrorPacket(command, status)
    if dtype == DataType.SystemStatusChange:
        return StatusChange(SYSTEM_STATUS_CHANGE.unpack(frame)[2])
    if dtype == DataType.SingleMeasResult:
        f = SINGLE_MEAS_RESULT.unpack(frame)
        d = f[5:]
        return MeasResult(2, f[2], f[3], bool(f[4]), d[0:3], d[3:6], d[6], d[14], d[15], d[16])
    if dtype == DataType.SingleMeasResult2:
        f = SINGLE_MEAS_RESULT2.unpack(frame)
        d = f[5:]
        return MeasResult(9, f[2], f[3], bool(f[4]), d[0:3], d[3:6], d[6], d[20], d[21], d[22])
    return Skipped(dtype, len(frame))


def describe(p: Packet) -> str:
    if isinstance(p, Skipped):
        try:
            return f"{DataType(p.dtype).name} packet ({p.size} bytes), skipped"
        except ValueError:
            return f"packet of unknown type {p.dtype} ({p.size} bytes), skipped"
    return repr(p)


# -- the driver ------------------------------------------------------------------------------------


class EmsconTracker(LinkedTracker):
    """A Leica tracker behind an emScon server, implementing :class:`drivers.interfaces.Tracker`.

    ``url`` is ``tcp://HOST[:PORT]`` (port 700 by default). ``settings`` tunes the transport
    (connect attempts, backoff); ``transport`` replaces it altogether (tests, tunnels).
    """

    protocol = "emscon"
    framer = staticmethod(frame_length)

    def __init__(self, url: str, *, settings: TransportSettings | None = None, transport: Transport | None = None):
        super().__init__(transport or open_transport(url, default_port=DEFAULT_PORT, settings=settings, name="emscon"))
        self.last_error: ErrorPacket | None = None  # the last error packet, solicited or not

    async def _next(self) -> Packet:
        frame = await self.receive(frame_length)
        try:
            p = decode(frame)
        except FrameError as exc:
            raise TrackerProtocolError(f"emscon at {self.url}: {exc}") from exc
        if isinstance(p, StatusChange):
            self._on_status_change(p.code)
        elif isinstance(p, Skipped):
            log.debug("%s", describe(p))
        elif isinstance(p, ErrorPacket):
            self.last_error = p
        return p

    def _on_status_change(self, code: int) -> None:
        if code == SystemStatusChange.MeasStatus_NotReady:
            self._state = TrackerState.NOT_READY
        elif code == SystemStatusChange.MeasStatus_Ready:
            self._state = TrackerState.READY
        try:
            name = SystemStatusChange(code).name
        except ValueError:
            name = str(code)
        log.info("emscon at %s: system status change %s", self.url, name)

    def _command_error(self, command: int, status: int) -> Exception:
        what = f"emscon at {self.url}: command {command} answered {status_name(status)} ({status})"
        if status in NOT_READY_STATUSES:
            return NotReady(what)
        if status in NO_POINT_STATUSES:
            return BeamBroken(what)
        return TrackerCommandError(what, status, status_name(status))

    def _error_packet(self, p: ErrorPacket) -> Exception:
        what = f"emscon at {self.url}: error packet {status_name(p.status)} ({p.status}) for command {p.command}"
        if p.status in NOT_READY_STATUSES:
            return NotReady(what)
        return BeamBroken(what)

    def _stale(self, frame: bytes) -> None:
        try:
            p = decode(frame)
        except FrameError as exc:
            raise TrackerProtocolError(f"emscon at {self.url}: {exc}") from exc
        if isinstance(p, ErrorPacket):
            self.last_error = p
            log.warning("emscon at %s: error packet while idle: %s (%d)", self.url, status_name(p.status), p.status)
        elif isinstance(p, StatusChange):
            self._on_status_change(p.code)
        else:
            log.debug("emscon at %s: stale %s", self.url, describe(p))

    async def _command(self, packet: bytes, command: int) -> CommandAnswer:
        await self.send(packet)
        while True:
            p = await self._next()
            if isinstance(p, CommandAnswer) and p.command == command:
                if p.status != 0:
                    raise self._command_error(command, p.status)
                return p
            if isinstance(p, ErrorPacket):
                raise self._command_error(command, p.status)
            log.debug("emscon at %s: while waiting for command %d: %s", self.url, command, describe(p))

    async def _setup(self) -> None:
        await self._command(encode_set_units(), Command.SetUnits)
        await self._command(
            encode_set_coordinate_system_type(CoordinateSystemType.RHR), Command.SetCoordinateSystemType
        )

    async def _measure(self) -> Measurement:
        await self.send(encode_start_measurement())
        while True:
            p = await self._next()
            if isinstance(p, CommandAnswer):
                if p.command == Command.StartMeasurement and p.status != 0:
                    raise self._command_error(p.command, p.status)
                continue  # the answer (or a stale one): the result follows
            if isinstance(p, ErrorPacket):
                raise self._error_packet(p)
            if isinstance(p, MeasResult):
                return self._measurement(p)

    def _measurement(self, r: MeasResult) -> Measurement:
        if r.status != 0:
            raise self._command_error(Command.StartMeasurement, r.status)
        if not all(math.isfinite(v) for v in r.values):
            raise TrackerProtocolError(f"emscon at {self.url}: non-finite coordinates {r.values}")
        sigma = None
        if all(math.isfinite(s) and s >= 0 for s in r.std) and any(s > 0 for s in r.std):
            sigma = math.sqrt(sum(s * s for s in r.std) / 3.0)
        if r.try_mode:
            log.warning("emscon at %s: result is flagged as try mode", self.url)
        x, y, z = (float(v) for v in r.values)
        return Measurement(xyz_mm=(x, y, z), timestamp_s=time.monotonic(), sigma_mm=sigma)
