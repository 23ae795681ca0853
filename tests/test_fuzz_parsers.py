"""Hostile input: Hypothesis fuzzing of the emScon and GeoCOM parsers (issue 6, "Hostile input").

Arbitrary bytes, valid frames with mutated bytes, truncated frames and huge size fields go through
the framers (``frame_length``) and decoders (``emscon.decode``, ``geocom.decode_reply``). They
must return a packet/reply or ``None`` (need more bytes), or raise ``FrameError`` (the transport's
typed error for garbage) or an error of ``drivers.errors`` / ``drivers.trackers.errors``.

``ARCPOSE_FUZZ=1`` switches to the ``fuzz`` profile (``ARCPOSE_FUZZ_EXAMPLES`` each, default 2000).
"""

from __future__ import annotations

import math
import os
import struct

import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from drivers.errors import DeviceError
from drivers.trackers import emscon, geocom
from drivers.transport import FrameError

hsettings.register_profile(
    "fuzz",
    deadline=None,
    max_examples=int(os.environ.get("ARCPOSE_FUZZ_EXAMPLES", "2000")),
    suppress_health_check=list(HealthCheck),
)
FUZZ = os.environ.get("ARCPOSE_FUZZ") == "1"
fuzz = hsettings(hsettings.get_profile("fuzz")) if FUZZ else hsettings(suppress_health_check=list(HealthCheck))

TYPED = (FrameError, DeviceError)

# -- emScon ----------------------------------------------------------------------------------------


def _meas(form: int) -> bytes:
    s = emscon.SINGLE_MEAS_RESULT if form == 2 else emscon.SINGLE_MEAS_RESULT2
    n = 17 if form == 2 else 23
    return s.pack(s.size, form, 0, 0, 0, *[float(i) for i in range(n)])


EMSCON_FRAMES = [
    emscon.BASIC_COMMAND_RT.pack(16, emscon.DataType.Command, emscon.Command.StartMeasurement, 0),
    emscon.BASIC_COMMAND_RT.pack(16, emscon.DataType.Command, emscon.Command.SetUnits, 3) + b"",
    emscon.BASIC_COMMAND_RT.pack(24, emscon.DataType.Command, 7, 0)[:16] + b"\x00" * 8,
    emscon.ERROR_RESPONSE.pack(16, emscon.DataType.Error, emscon.Command.StartMeasurement, 10009),
    emscon.SYSTEM_STATUS_CHANGE.pack(12, emscon.DataType.SystemStatusChange, 999),
    emscon.NIVEL_RESULT.pack(emscon.NIVEL_RESULT.size, emscon.DataType.NivelResult, 0, 0, 1.0, 2.0, 3.0),
    emscon.REFLECTOR_POS_RESULT.pack(emscon.REFLECTOR_POS_RESULT.size, emscon.DataType.ReflectorPosResult, 0, 1, 2, 3),
    _meas(2),
    _meas(9),
    struct.pack("<ii", 20, 200) + b"\x00" * 12,  # unknown type, skipped by its size
]
SIZES = st.sampled_from([0, 1, 7, 8, 11, 12, 15, 16, 2**15, 65536, 65537, 2**31 - 1, -1, -(2**31)])


@st.composite
def emscon_mutated(draw) -> bytes:
    frame = bytearray(draw(st.sampled_from(EMSCON_FRAMES)))
    kind = draw(st.sampled_from(["flip", "size", "type", "truncate", "extend", "doubles"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(frame) - 1))
            frame[i] = draw(st.integers(0, 255))
    elif kind == "size":
        struct.pack_into("<i", frame, 0, draw(st.one_of(SIZES, st.integers(-(2**31), 2**31 - 1))))
    elif kind == "type":
        struct.pack_into("<i", frame, 4, draw(st.one_of(st.integers(-5, 300), st.integers(-(2**31), 2**31 - 1))))
    elif kind == "truncate":
        frame = frame[: draw(st.integers(0, len(frame)))]
    elif kind == "extend":
        frame += draw(st.binary(min_size=1, max_size=64))
    elif kind == "doubles" and len(frame) >= 28:
        off = draw(st.integers(20, len(frame) - 8))
        struct.pack_into("<d", frame, off, draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0])))
    return bytes(frame)


def _emscon(data: bytes) -> None:
    try:
        n = emscon.frame_length(data)
    except TYPED:
        n = None
    else:
        assert n is None or emscon.MIN_PACKET <= n <= emscon.MAX_PACKET
    try:
        p = emscon.decode(data)
    except TYPED:
        return
    assert n == len(data)
    assert isinstance(
        p, (emscon.CommandAnswer, emscon.ErrorPacket, emscon.StatusChange, emscon.MeasResult, emscon.Skipped)
    )
    assert isinstance(emscon.describe(p), str)


def _emscon_stream(data: bytes) -> None:
    """Frame a byte stream as the transport does, decoding each whole frame."""
    buf = data
    while buf:
        try:
            n = emscon.frame_length(buf)
        except TYPED:
            return
        if n is None or n > len(buf):
            return
        _emscon(buf[:n])
        buf = buf[n:]


def test_valid_emscon_frames_decode():
    for f in EMSCON_FRAMES:
        assert emscon.frame_length(f) == len(f)
        emscon.decode(f)


@fuzz
@given(st.binary(max_size=300))
def test_emscon_arbitrary_bytes(data):
    _emscon(data)
    _emscon_stream(data)


@fuzz
@given(emscon_mutated())
def test_emscon_mutated_frames(data):
    _emscon(data)


@fuzz
@given(st.lists(st.one_of(st.sampled_from(EMSCON_FRAMES), emscon_mutated()), min_size=1, max_size=6))
def test_emscon_streams(frames):
    _emscon_stream(b"".join(frames))


@fuzz
@given(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1), st.binary(max_size=64))
def test_emscon_any_header(size, dtype, tail):
    _emscon(struct.pack("<ii", size, dtype) + tail)


# -- GeoCOM ----------------------------------------------------------------------------------------

GEOCOM_LINES = [
    b"%R1P,0,0:0\r\n",
    b"%R1P,0,7:0,1.234,-5.678,0.9\r\n",
    b"%R1P,0:1285\r\n",
    b"%R1P,3108:\r\n",
    b'%R1P,0,1:0,"text",,1e308\r\n',
]


@st.composite
def geocom_mutated(draw) -> bytes:
    line = bytearray(draw(st.sampled_from(GEOCOM_LINES)))
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "digits"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            line[draw(st.integers(0, len(line) - 1))] = draw(st.integers(0, 255))
    elif kind == "truncate":
        line = line[: draw(st.integers(0, len(line)))]
    elif kind == "insert":
        i = draw(st.integers(0, len(line)))
        line[i:i] = draw(st.sampled_from([b",", b":", b"%R1P,", b"\r", b"\n", b"\x00", b"\xff", "é".encode(), b"nan"]))
    else:
        # a long run of digits for a return code or a value (bounded by the 1024-byte framer)
        i = draw(st.integers(0, len(line)))
        line[i:i] = b"9" * draw(st.integers(1, 1000))
    return bytes(line)


def _geocom(line: bytes) -> None:
    try:
        r = geocom.decode_reply(line)
    except TYPED:
        return
    assert isinstance(r, geocom.Reply)
    assert all(isinstance(v, int) and v >= 0 for v in (r.com_rc, r.trid, r.rc))
    assert all(isinstance(v, str) for v in r.values)
    assert isinstance(geocom.code_name(r.rc), str)


def _geocom_stream(data: bytes) -> None:
    buf = data
    while buf:
        try:
            n = geocom.frame_length(buf)
        except TYPED:
            return
        if n is None:
            return
        _geocom(buf[:n])
        buf = buf[n:]


def test_valid_geocom_replies_decode():
    assert geocom.decode_reply(GEOCOM_LINES[1]).values == ("1.234", "-5.678", "0.9")


@fuzz
@given(st.binary(max_size=300))
def test_geocom_arbitrary_bytes(data):
    _geocom(data)
    _geocom_stream(data)


@fuzz
@given(geocom_mutated())
def test_geocom_mutated_lines(line):
    _geocom(line)


@fuzz
@given(st.lists(st.one_of(st.sampled_from(GEOCOM_LINES), geocom_mutated(), st.binary(max_size=40)), max_size=6))
def test_geocom_streams(parts):
    _geocom_stream(b"".join(parts))


@fuzz
@given(st.text(max_size=80))
def test_geocom_text(text):
    _geocom(("%R1P," + text).encode("utf-8", "surrogatepass"))


def test_bug_geocom_return_code_digit_limit():
    with pytest.raises(FrameError):
        geocom.decode_reply(b"%R1P,0,0:" + b"9" * 5000 + b"\r\n")
