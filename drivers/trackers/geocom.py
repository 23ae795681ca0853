"""Leica GeoCOM: the ASCII RPC protocol of the TPS/TS/TM total stations and MS multi-stations,
over a serial line or TCP.

Source: Leica Geosystems, *GeoCOM Reference Manual*, TPS1200/TS30/TM30 version 1.50 ("the
manual"); the TPS1100 edition has the same ASCII protocol. What this module relies on:

- Chapter 2, "ASCII protocol" (pp. 7-8). Request ``[<LF>]%R1Q,<RPC>[,<TrId>]:[<P0>][,<P1>,...]<Term>``; reply
  ``%R1P,<RC_COM>[,<TrId>]:<RC>[,<P0>,<P1>,...]<Term>``; the terminator is CR LF by default; a
  leading LF clears the instrument's receive buffer; the reply echoes the transaction ID (0 if
  the request had none); ``RC_COM`` is the communication return code and ``RC`` the RPC's.
- ``COM_NullProc`` (RPC 0): no parameters, checks the link. Sent (after an LF) on every connect.
- ``TMC_DoMeasure`` (RPC 2008): ``Command[long],Mode[long]``; starts a distance measurement whose
  result stays in the instrument until the next one or ``TMC_CLEAR``. Sent with
  ``TMC_DEF_DIST`` (1) and ``TMC_AUTO_INC`` (1) by default (``TMC_MEASURE_PRG`` and
  ``TMC_INCLINE_PRG`` of §17.3).
- ``TMC_GetSimpleCoord`` (RPC 2116, §17.8.6): ``WaitTime[long],eProg[long]``; returns
  ``RC,dCoordE,dCoordN,dCoordH`` in metres; without a valid distance after ``WaitTime`` ms the
  coordinates are 0 and RC is an error. The driver maps x = E, y = N, z = H, times 1000 (mm).
- Return codes (appendix "RPC return codes"), as the driver treats them:

  ====================================================  ======================================
  0 GRC_OK                                              the point
  1283 TMC_NO_FULL_CORRECTION, 1284 TMC_ACCURACY_GUAR.  the point, with a warning (``last_warning``)
  1285 TMC_ANGLE_OK, 1288, 1289 (angles only), 1292     BeamBroken: no distance, no point
  TMC_DIST_ERROR, 1294 TMC_SIGNAL_ERROR, 772, 775 EDM,
  8710 AUT_NO_TARGET
  13 SYSBUSY, 1293 TMC_BUSY, 12, 16, 18, 21, 22, 25,    NotReady
  786 EDM_BUSY, RC_COM 3108/3109 (asleep/off)
  6 GRC_TIME_OUT                                        MeasurementTimeout
  anything else                                         TrackerCommandError (``code``)
  ====================================================  ======================================

The driver numbers its requests with transaction IDs 1..7 in turn and discards any reply whose
ID is not the one awaited: a late reply to a request that timed out cannot be taken for the next
one. GeoCOM gives no per-point uncertainty with these RPCs, so ``sigma_mm`` is the ``sigma_mm``
option (None by default). ``timestamp_s`` is the host's monotonic clock at the reply.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.errors import BeamBroken, MeasurementTimeout, NotReady
from drivers.interfaces import Measurement
from drivers.trackers.base import LinkedTracker
from drivers.trackers.errors import TrackerCommandError, TrackerProtocolError
from drivers.transport import FrameError, Transport, TransportSettings, line_framer, open_transport

log = logging.getLogger("arcpose.trackers.geocom")

DEFAULT_BAUDRATE = 19200
TERMINATOR = b"\r\n"

RPC_COM_NULLPROC = 0
RPC_TMC_DO_MEASURE = 2008
RPC_TMC_GET_SIMPLE_COORD = 2116

# TMC_MEASURE_PRG
TMC_STOP = 0
TMC_DEF_DIST = 1
TMC_CLEAR = 3
TMC_SIGNAL = 4
TMC_DO_MEASURE = 6
TMC_RTRK_DIST = 8
TMC_RED_TRK_DIST = 10
TMC_FREQUENCY = 11
# TMC_INCLINE_PRG
TMC_MEA_INC = 0
TMC_AUTO_INC = 1
TMC_PLANE_INC = 2

RETURN_CODES = {
    0: "GRC_OK",
    1: "GRC_UNDEFINED",
    2: "GRC_IVPARAM",
    3: "GRC_IVRESULT",
    4: "GRC_FATAL",
    5: "GRC_NOT_IMPL",
    6: "GRC_TIME_OUT",
    7: "GRC_SET_INCOMPL",
    8: "GRC_ABORT",
    9: "GRC_NOMEMORY",
    10: "GRC_NOTINIT",
    12: "GRC_SHUT_DOWN",
    13: "GRC_SYSBUSY",
    14: "GRC_HWFAILURE",
    16: "GRC_LOW_POWER",
    18: "GRC_BATT_EMPTY",
    21: "GRC_OUT_OF_TEMP",
    22: "GRC_INSTRUMENT_TILT",
    25: "GRC_SLEEP_MODE",
    26: "GRC_NOTOK",
    772: "GRC_EDM_SIGN_LOW_ERR",
    775: "GRC_EDM_TIMEOUT",
    786: "GRC_EDM_BUSY",
    1283: "GRC_TMC_NO_FULL_CORRECTION",
    1284: "GRC_TMC_ACCURACY_GUARANTEE",
    1285: "GRC_TMC_ANGLE_OK",
    1288: "GRC_TMC_ANGLE_NOT_FULL_CORR",
    1289: "GRC_TMC_ANGLE_NO_ACC_GUARANTY",
    1290: "GRC_TMC_ANGLE_ERROR",
    1291: "GRC_TMC_DIST_PPM",
    1292: "GRC_TMC_DIST_ERROR",
    1293: "GRC_TMC_BUSY",
    1294: "GRC_TMC_SIGNAL_ERROR",
    3077: "GRC_COM_TIMEDOUT",
    3078: "GRC_COM_WRONG_FORMAT",
    3080: "GRC_COM_CANT_DECODE_REQ",
    3081: "GRC_COM_PROC_UNAVAIL",
    3093: "GRC_COM_TR_ID_MISMATCH",
    3108: "GRC_COM_SRVR_IS_SLEEPING",
    3109: "GRC_COM_SRVR_IS_OFF",
    8710: "GRC_AUT_NO_TARGET",
}
WARNING_CODES = frozenset({1283, 1284})
NO_POINT_CODES = frozenset({772, 775, 1285, 1288, 1289, 1292, 1294, 8710})
NOT_READY_CODES = frozenset({12, 13, 16, 18, 21, 22, 25, 786, 1293, 3108, 3109})
TIMEOUT_CODES = frozenset({6})


def code_name(code: int) -> str:
    return RETURN_CODES.get(code, f"RC {code}")


# -- codec -----------------------------------------------------------------------------------------


def _param(p: object) -> str:
    if isinstance(p, bool):
        return "1" if p else "0"
    if isinstance(p, int):
        return str(p)
    if isinstance(p, float):
        if not math.isfinite(p):
            raise ValueError(f"GeoCOM parameter must be finite, got {p}")
        return repr(p)
    if isinstance(p, str):
        return '"' + p.replace('"', "") + '"'
    raise TypeError(f"unsupported GeoCOM parameter {p!r}")


def encode_request(rpc: int, params: Sequence[object] = (), trid: int | None = None, *, clear: bool = False) -> bytes:
    """``[<LF>]%R1Q,<RPC>[,<TrId>]:<P0>,<P1>...<CR><LF>``; ``clear`` adds the leading LF."""
    if not 0 <= rpc <= 65535:
        raise ValueError(f"RPC number {rpc} outside 0..65535")
    head = f"%R1Q,{rpc}" + (f",{trid}" if trid is not None else "")
    text = head + ":" + ",".join(_param(p) for p in params)
    return (b"\n" if clear else b"") + text.encode("ascii") + TERMINATOR


_REPLY = re.compile(rb"^%R1P,(\d+)(?:,(\d+))?:(\d+)?((?:,[^,\r\n]*)*)$")


@dataclass(frozen=True)
class Reply:
    com_rc: int
    trid: int
    rc: int
    values: tuple[str, ...]


def decode_reply(line: bytes) -> Reply:
    """One reply line (with or without its terminator); :class:`FrameError` if it is not one."""
    text = line.rstrip(b"\r\n")
    m = _REPLY.match(text)
    if m is None:
        raise FrameError(f"not a GeoCOM reply: {text[:80]!r}")
    try:
        com_rc, trid, rc = int(m.group(1)), int(m.group(2) or 0), int(m.group(3) or 0)
    except ValueError:  # a number of thousands of digits
        raise FrameError(f"not a GeoCOM reply (number out of range): {text[:80]!r}") from None
    if m.group(3) is None and com_rc == 0:
        raise FrameError(f"GeoCOM reply without a return code: {text[:80]!r}")
    values = tuple(v.decode("ascii", "replace") for v in m.group(4).split(b",")[1:]) if m.group(4) else ()
    return Reply(com_rc, trid, rc, values)


frame_length = line_framer(b"\n", max_bytes=1024)


# -- the driver ------------------------------------------------------------------------------------


class GeoComTracker(LinkedTracker):
    """A Leica total station or multi-station over GeoCOM, implementing
    :class:`drivers.interfaces.Tracker`.

    ``url``: a serial device (``/dev/ttyUSB0?baudrate=115200``; 19200 baud when not given),
    ``socket://HOST:PORT`` (a serial device server) or ``tcp://HOST:PORT``.

    Options: ``wait_ms``, the ``WaitTime`` of TMC_GetSimpleCoord (at most half the measure
    timeout is used); ``inclination`` (``TMC_INCLINE_PRG``) and ``program``
    (``TMC_MEASURE_PRG``); ``sigma_mm``, a nominal per-axis sigma to report with every point.
    """

    protocol = "geocom"
    framer = staticmethod(frame_length)

    def __init__(
        self,
        url: str,
        *,
        wait_ms: int = 3000,
        inclination: int = TMC_AUTO_INC,
        program: int = TMC_DEF_DIST,
        sigma_mm: float | None = None,
        settings: TransportSettings | None = None,
        transport: Transport | None = None,
    ):
        super().__init__(
            transport or open_transport(url, default_baudrate=DEFAULT_BAUDRATE, settings=settings, name="geocom")
        )
        if not (isinstance(wait_ms, int) and wait_ms >= 0):
            raise ValueError(f"wait_ms must be an int >= 0, got {wait_ms!r}")
        if sigma_mm is not None and not (math.isfinite(sigma_mm) and sigma_mm > 0):
            raise ValueError(f"sigma_mm must be None or finite and above 0, got {sigma_mm!r}")
        self.wait_ms = wait_ms
        self.inclination = int(inclination)
        self.program = int(program)
        self.sigma_mm = sigma_mm
        self.last_warning: tuple[int, str] | None = None  # (RC, name) of the last point's warning
        self._trid = 0
        self._clear_next = True
        self._timeout_s = 0.0

    def _next_trid(self) -> int:
        self._trid = self._trid % 7 + 1
        return self._trid

    async def rpc(self, rpc: int, params: Sequence[object] = ()) -> Reply:
        """Send one request and return its reply (RC not checked; RC_COM is)."""
        trid = self._next_trid()
        await self.send(encode_request(rpc, params, trid, clear=self._clear_next))
        self._clear_next = False
        while True:
            line = await self.receive(frame_length)
            if not line.strip():
                continue
            try:
                reply = decode_reply(line)
            except FrameError as exc:
                raise TrackerProtocolError(f"geocom at {self.url}: {exc}") from exc
            if reply.trid != trid:
                log.debug("geocom at %s: discarded reply for transaction %d (awaiting %d)", self.url, reply.trid, trid)
                continue
            if reply.com_rc != 0:
                raise self._error(rpc, reply.com_rc, "RC_COM")
            return reply

    def _error(self, rpc: int, code: int, field: str = "RC") -> Exception:
        what = f"geocom at {self.url}: RPC {rpc} returned {field} {code} {code_name(code)}"
        if code in NO_POINT_CODES:
            return BeamBroken(what)
        if code in NOT_READY_CODES:
            return NotReady(what)
        if code in TIMEOUT_CODES:
            return MeasurementTimeout(what)
        if field == "RC_COM":
            return TrackerProtocolError(what)
        return TrackerCommandError(what, code, code_name(code))

    def _stale(self, frame: bytes) -> None:
        log.debug("geocom at %s: stale line before the measurement: %r", self.url, frame)

    async def _setup(self) -> None:
        self._clear_next = True
        reply = await self.rpc(RPC_COM_NULLPROC)
        if reply.rc != 0:
            raise self._error(RPC_COM_NULLPROC, reply.rc)

    async def measure(self, timeout_s: float) -> Measurement:
        self._timeout_s = timeout_s
        return await super().measure(timeout_s)

    async def _measure(self) -> Measurement:
        self.last_warning = None
        reply = await self.rpc(RPC_TMC_DO_MEASURE, (self.program, self.inclination))
        if reply.rc != 0 and reply.rc not in WARNING_CODES:
            raise self._error(RPC_TMC_DO_MEASURE, reply.rc)
        wait_ms = min(self.wait_ms, int(self._timeout_s * 500))
        reply = await self.rpc(RPC_TMC_GET_SIMPLE_COORD, (wait_ms, self.inclination))
        if reply.rc in WARNING_CODES:
            self.last_warning = (reply.rc, code_name(reply.rc))
            log.warning("geocom at %s: point measured with %s (%d)", self.url, code_name(reply.rc), reply.rc)
        elif reply.rc != 0:
            raise self._error(RPC_TMC_GET_SIMPLE_COORD, reply.rc)
        if len(reply.values) != 3:
            raise TrackerProtocolError(
                f"geocom at {self.url}: TMC_GetSimpleCoord gave {len(reply.values)} values, not 3"
            )
        try:
            e, n, h = (float(v) for v in reply.values)
        except ValueError as exc:
            raise TrackerProtocolError(f"geocom at {self.url}: bad coordinates {reply.values}") from exc
        if not all(math.isfinite(v) for v in (e, n, h)):
            raise TrackerProtocolError(f"geocom at {self.url}: non-finite coordinates {reply.values}")
        return Measurement(
            xyz_mm=(e * 1000.0, n * 1000.0, h * 1000.0), timestamp_s=time.monotonic(), sigma_mm=self.sigma_mm
        )
