"""A robot controller over Modbus TCP (pymodbus 3.16), driven by a register-map TOML file.

``ModbusRobot(ModbusSettings(host, port=502, map_path="cell/robot-map.toml"))``. The map (see the
shipped, documented ``drivers/robots/maps/example.toml``) gives every field's table, address,
device id, type (int16, uint16, int32, uint32, float32), word order, scale and offset, and the
command handshake: write the targets, set the trigger, wait for the acknowledge and for
in-position, read the actual joints, clear the trigger, each with its timeout; plus a heartbeat
register the driver keeps changing while it is connected.

Layers, bottom up: :class:`Field` and the codec (:func:`encode_value`, :func:`decode_value`,
pure functions on 16-bit words), :class:`RegisterMap` (the TOML file), :class:`ModbusRobot`
(the handshake, on pymodbus's ``AsyncModbusTcpClient``). Every request has the settings'
``request_timeout_s``; a lost link or an unanswered request is :class:`Disconnected`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.errors import (
    Disconnected,
    EmergencyStop,
    MotionRejected,
    MotionStopped,
    ProtectiveStop,
    RobotError,
    RobotTimeout,
)
from drivers.interfaces import RobotState
from drivers.safety import validate_limits, validate_speed, validate_target
from drivers.timeouts import check_timeout, with_timeout

log = logging.getLogger(__name__)

MAP_FORMAT = "arcpose.modbus-map/1"
EXAMPLE_MAP = Path(__file__).parent / "maps" / "example.toml"
TABLES = ("holding", "input", "coil", "discrete")
WRITABLE = ("holding", "coil")
TYPES = {"int16": (1, ">h"), "uint16": (1, ">H"), "int32": (2, ">i"), "uint32": (2, ">I"), "float32": (2, ">f")}
FIELD_NAMES = ("target", "speed", "trigger", "ack", "in_position", "actual", "stop", "fault", "heartbeat")
REQUIRED = ("target", "speed", "trigger", "ack", "in_position", "actual")
FAULT_ERRORS = {"protective_stop": ProtectiveStop, "estop": EmergencyStop}


class MapError(ValueError):
    """The register map is not valid; the message names the file and the field."""


# -- fields and the codec -------------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One value (or, with ``count`` > 1, one per joint) in the controller's Modbus tables."""

    table: str
    address: int
    device_id: int = 1
    type: str = "uint16"
    word_order: str = "big"
    scale: float = 1.0
    offset: float = 0.0
    count: int = 1
    stride: int = 0

    @property
    def is_bit(self) -> bool:
        return self.table in ("coil", "discrete")

    @property
    def words(self) -> int:
        return 1 if self.is_bit else TYPES[self.type][0]

    def addresses(self) -> list[int]:
        step = self.stride or self.words
        return [self.address + k * step for k in range(self.count)]

    def span(self) -> tuple[int, int]:
        """First address and number of words (or bits) covering all ``count`` values."""
        addrs = self.addresses()
        return addrs[0], addrs[-1] + self.words - addrs[0]


def encode_value(f: Field, value: float) -> list[int]:
    """The register words (or ``[0|1]`` for a bit) for an engineering value."""
    if f.is_bit:
        return [1 if value else 0]
    raw = (float(value) - f.offset) / f.scale
    n, fmt = TYPES[f.type]
    if f.type != "float32":
        raw = round(raw)
        lo, hi = {"int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-(2**31), 2**31 - 1)}.get(
            f.type, (0, 2**32 - 1)
        )
        if not lo <= raw <= hi:
            raise MotionRejected(f"value {value} does not fit the {f.type} register at {f.table} {f.address}")
    data = struct.pack(fmt, raw)
    words = [int.from_bytes(data[i : i + 2], "big") for i in range(0, 2 * n, 2)]
    return words[::-1] if (n == 2 and f.word_order == "little") else words


def decode_value(f: Field, words: Sequence[int]) -> float:
    """The engineering value of one field's words (or bit)."""
    if f.is_bit:
        return 1.0 if words[0] else 0.0
    n, fmt = TYPES[f.type]
    w = list(words[:n])
    if n == 2 and f.word_order == "little":
        w = w[::-1]
    (raw,) = struct.unpack(fmt, b"".join(int(x).to_bytes(2, "big") for x in w))
    return raw * f.scale + f.offset


# -- the map ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Handshake:
    ack_timeout_s: float = 1.0
    clear_timeout_s: float = 1.0
    poll_s: float = 0.02
    heartbeat_period_s: float = 0.2
    heartbeat_timeout_s: float = 1.0
    in_position_deg: float = 0.05


@dataclass(frozen=True)
class RegisterMap:
    name: str
    joints: int
    fields: Mapping[str, Field]
    handshake: Handshake = field(default_factory=Handshake)
    faults: Mapping[int, str] = field(default_factory=dict)
    joint_limits_deg: tuple[tuple[float, float], ...] | None = None
    max_speed_deg_s: float | None = None

    def get(self, name: str) -> Field | None:
        return self.fields.get(name)

    def __getitem__(self, name: str) -> Field:
        return self.fields[name]


def load_map(source: str | Path | Mapping[str, Any] = EXAMPLE_MAP) -> RegisterMap:
    """Read and check a register map (a TOML file, or its parsed dictionary); :class:`MapError`
    naming the file and the field for anything malformed."""
    where = "register map" if isinstance(source, Mapping) else str(source)
    if isinstance(source, Mapping):
        doc = dict(source)
    else:
        try:
            doc = tomllib.loads(Path(source).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise MapError(f"{where}: {exc}") from None
    try:
        return _check_map(doc, where)
    except MapError:
        raise
    except (TypeError, AttributeError, ValueError, OverflowError, KeyError) as exc:
        # A section of the wrong shape (a number where a table belongs, a list where a string does).
        raise MapError(f"{where}: malformed map: {type(exc).__name__}: {exc}"[:300]) from None


def _check_map(doc: dict[str, Any], where: str) -> RegisterMap:
    def bad(msg: str) -> MapError:
        return MapError(f"{where}: {msg}")

    if doc.get("format") != MAP_FORMAT:
        raise bad(f"format must be {MAP_FORMAT!r}, got {doc.get('format')!r}")
    joints = doc.get("joints")
    if not isinstance(joints, int) or not 1 <= joints <= 12:
        raise bad(f"joints must be an integer 1..12, got {joints!r}")
    defaults = doc.get("defaults", {})
    raw_fields = doc.get("fields", {})
    unknown = sorted(set(raw_fields) - set(FIELD_NAMES))
    if unknown:
        raise bad(f"unknown fields {unknown}; known: {', '.join(FIELD_NAMES)}")
    fields: dict[str, Field] = {}
    for name in FIELD_NAMES:
        if name not in raw_fields:
            if name in REQUIRED:
                raise bad(f"fields.{name} is missing")
            continue
        spec = {**defaults, **raw_fields[name]}
        fields[name] = _field(spec, name, joints, bad)
    hs_doc = doc.get("handshake", {})
    try:
        handshake = Handshake(**{k: float(v) for k, v in hs_doc.items()})
    except TypeError as exc:
        raise bad(f"handshake: {exc}") from None
    for k, v in vars(handshake).items():
        if not (math.isfinite(v) and v > 0):
            raise bad(f"handshake.{k} must be finite and above 0, got {v}")
    faults = {}
    for code, kind in doc.get("faults", {}).items():
        try:
            faults[int(code)] = str(kind)
        except ValueError:
            raise bad(f"faults: code {code!r} is not an integer") from None
    limits = doc.get("joint_limits_deg")
    if limits is not None:
        try:
            limits = validate_limits(limits)
        except (ValueError, TypeError) as exc:
            raise bad(f"joint_limits_deg: {exc}") from None
        if len(limits) != joints:
            raise bad(f"joint_limits_deg has {len(limits)} entries, joints is {joints}")
    max_speed = doc.get("max_speed_deg_s")
    if max_speed is not None and not (isinstance(max_speed, (int, float)) and max_speed > 0):
        raise bad(f"max_speed_deg_s must be above 0, got {max_speed!r}")
    return RegisterMap(str(doc.get("name", "")), joints, fields, handshake, faults, limits, max_speed)


def _field(spec: dict[str, Any], name: str, joints: int, bad) -> Field:
    table = spec.get("table")
    if table not in TABLES:
        raise bad(f"fields.{name}.table must be one of {TABLES}, got {table!r}")
    per_joint = name in ("target", "actual")
    count = spec.get("count", joints if per_joint else 1)
    if per_joint and count != joints:
        raise bad(f"fields.{name}.count must be {joints} (one per joint), got {count!r}")
    if not per_joint and count != 1:
        raise bad(f"fields.{name}.count must be 1, got {count!r}")
    typ = "bool" if table in ("coil", "discrete") else spec.get("type", "uint16")
    if typ != "bool" and typ not in TYPES:
        raise bad(f"fields.{name}.type must be one of {sorted(TYPES)}, got {typ!r}")
    if name in ("trigger", "ack", "in_position", "stop") and typ not in ("bool", "uint16", "int16"):
        raise bad(f"fields.{name} is a flag: a coil, a discrete input or a 16-bit register")
    if name in ("target", "speed", "trigger", "stop", "heartbeat") and table not in WRITABLE:
        raise bad(f"fields.{name} is written by arcpose: its table must be holding or coil")
    word_order = spec.get("word_order", "big")
    if word_order not in ("big", "little"):
        raise bad(f"fields.{name}.word_order must be 'big' or 'little', got {word_order!r}")
    try:
        address = int(spec["address"])
        device_id = int(spec.get("device_id", 1))
        scale = float(spec.get("scale", 1.0))
        offset = float(spec.get("offset", 0.0))
        stride = int(spec.get("stride", 0))
    except KeyError:
        raise bad(f"fields.{name}.address is missing") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise bad(f"fields.{name}: {exc}") from None
    if stride < 0:
        raise bad(f"fields.{name}.stride must not be negative, got {stride}")
    if not 0 <= address <= 65535:
        raise bad(f"fields.{name}.address must be 0..65535, got {address}")
    if not 0 <= device_id <= 255:
        raise bad(f"fields.{name}.device_id must be 0..255, got {device_id}")
    if not (math.isfinite(scale) and scale != 0 and math.isfinite(offset)):
        raise bad(f"fields.{name}: scale must be finite and non-zero, offset finite")
    f = Field(table, address, device_id, typ if typ != "bool" else "uint16", word_order, scale, offset, count, stride)
    if count > 1 and 0 < stride < f.words:
        raise bad(f"fields.{name}.stride {stride} is smaller than the {f.words} words of a {typ}")
    if f.addresses()[-1] + f.words - 1 > 65535:
        raise bad(f"fields.{name} runs past address 65535")
    return f


# -- the driver -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModbusSettings:
    """Connection settings. ``map`` is a :class:`RegisterMap`, a path to a TOML map, or ``None``
    for the shipped example. ``joint_limits_deg`` overrides the map's (one of them is needed)."""

    host: str
    port: int = 502
    map: RegisterMap | str | Path | None = None
    request_timeout_s: float = 1.0
    joint_limits_deg: tuple[tuple[float, float], ...] | None = None
    max_speed_deg_s: float | None = None

    def register_map(self) -> RegisterMap:
        if isinstance(self.map, RegisterMap):
            return self.map
        return load_map(EXAMPLE_MAP if self.map is None else self.map)


class ModbusRobot:
    """A joint-space robot controller behind a Modbus TCP register map."""

    def __init__(self, settings: ModbusSettings) -> None:
        self.settings = settings
        self.map = settings.register_map()
        limits = settings.joint_limits_deg or self.map.joint_limits_deg
        if limits is None:
            raise ValueError("joint limits are needed: in the register map (joint_limits_deg) or the settings")
        self._limits = validate_limits(limits)
        if len(self._limits) != self.map.joints:
            raise ValueError(f"{len(self._limits)} joint limits for a {self.map.joints}-joint map")
        self._max_speed = settings.max_speed_deg_s or self.map.max_speed_deg_s
        self._client: Any = None
        self._io = asyncio.Lock()
        self._state = RobotState.DISCONNECTED
        self._unverified = False
        self._heartbeat: asyncio.Task | None = None
        self._beat = 0
        self._stop_requested = False

    @property
    def state(self) -> RobotState:
        return self._state

    @property
    def n_joints(self) -> int:
        return self.map.joints

    @property
    def joint_limits_deg(self) -> tuple[tuple[float, float], ...]:
        return self._limits

    # -- requests ----------------------------------------------------------------------------------

    async def _request(self, what: str, coro_fn, *args, **kw) -> Any:
        client = self._client
        if client is None:
            raise Disconnected("robot is not connected")
        from pymodbus.exceptions import ModbusException

        try:
            async with self._io:
                async with asyncio.timeout(self.settings.request_timeout_s):
                    resp = await coro_fn(*args, **kw)
        except TimeoutError:
            await self._lost(f"{what}: no answer within {self.settings.request_timeout_s:g} s")
        except (ModbusException, ConnectionError, OSError) as exc:
            await self._lost(f"{what}: {type(exc).__name__}: {exc}")
        if resp.isError():
            raise RobotError(f"{what}: the controller answered with Modbus exception {resp}")
        return resp

    async def _lost(self, message: str):
        if self._state is RobotState.MOVING:
            self._unverified = True
        await self._teardown()
        raise Disconnected(message)

    async def read(self, name: str) -> list[float]:
        """The field's values (one per joint for ``target``/``actual``)."""
        f = self.map[name]
        c = self._client
        if c is None:
            raise Disconnected("robot is not connected")
        first, n = f.span()
        fn = {
            "holding": c.read_holding_registers,
            "input": c.read_input_registers,
            "coil": c.read_coils,
            "discrete": c.read_discrete_inputs,
        }[f.table]
        resp = await self._request(f"read {name}", fn, first, count=n, device_id=f.device_id)
        data = [int(b) for b in resp.bits[:n]] if f.is_bit else list(resp.registers)
        if len(data) < n:
            await self._lost(f"read {name}: short reply ({len(data)} of {n})")
        return [decode_value(f, data[a - first : a - first + f.words]) for a in f.addresses()]

    async def write(self, name: str, values: Sequence[float]) -> None:
        f = self.map[name]
        c = self._client
        if c is None:
            raise Disconnected("robot is not connected")
        if f.is_bit:
            for a, v in zip(f.addresses(), values, strict=True):
                await self._request(f"write {name}", c.write_coil, a, bool(v), device_id=f.device_id)
            return
        first, n = f.span()
        words = [0] * n
        for a, v in zip(f.addresses(), values, strict=True):
            words[a - first : a - first + f.words] = encode_value(f, v)
        if f.stride > f.words:  # gaps between values: write each value on its own, not the gaps
            for a, v in zip(f.addresses(), values, strict=True):
                await self._request(f"write {name}", c.write_registers, a, encode_value(f, v), device_id=f.device_id)
            return
        await self._request(f"write {name}", c.write_registers, first, words, device_id=f.device_id)

    async def _flag(self, name: str) -> bool:
        return (await self.read(name))[0] != 0

    # -- protocol ----------------------------------------------------------------------------------

    async def connect(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        try:
            await with_timeout(self._connect(), timeout_s, RobotTimeout, "Modbus connect")
        except BaseException:
            await self._teardown()
            raise

    async def _connect(self) -> None:
        from pymodbus.client import AsyncModbusTcpClient

        await self._teardown()
        client = AsyncModbusTcpClient(
            self.settings.host,
            port=self.settings.port,
            timeout=self.settings.request_timeout_s,
            retries=0,
            reconnect_delay=0,
        )
        self._client = client
        if not await client.connect():
            await self._teardown()
            raise Disconnected(f"cannot connect to {self.settings.host}:{self.settings.port}")
        if self.map.get("heartbeat") is not None:
            self._beat = (self._beat + 1) % 65536
            await self.write("heartbeat", [self._beat])
            self._heartbeat = asyncio.create_task(self._heartbeat_loop())
        self._state = RobotState.UNVERIFIED if self._unverified else RobotState.READY
        with contextlib.suppress(ProtectiveStop, EmergencyStop, RobotError):
            await self._check_fault(update_state=True)  # connected, in whatever state it is in

    async def close(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        if self._client is not None and self._state is RobotState.MOVING:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(min(timeout_s, 1.0)):
                    await self._stop()
        await self._teardown()

    async def joints(self, timeout_s: float) -> tuple[float, ...]:
        check_timeout(timeout_s)
        q = await with_timeout(self.read("actual"), timeout_s, RobotTimeout, "Modbus joints")
        self._check_joints(q)
        if self._state in (RobotState.PROTECTIVE_STOP, RobotState.ESTOP):
            # Only a read of the fault register learns that the operator reset the controller.
            with contextlib.suppress(RobotError):
                await with_timeout(self._check_fault(update_state=True), timeout_s, RobotTimeout, "Modbus fault")
        if self._state is RobotState.UNVERIFIED:
            q = await with_timeout(self._verify(q), timeout_s, RobotTimeout, "Modbus read-back")
            self._unverified = False
            self._state = RobotState.READY
        return tuple(q)

    async def _verify(self, q: list[float]) -> list[float]:
        """After a link lost mid-move: a move whose handshake is still open (trigger set, not in
        position) runs on with nobody watching, so stop it; then read until the joints stand
        still (two reads ``poll_s`` apart within ``in_position_deg``). The joints then (deg)."""
        hs = self.map.handshake
        if await self._flag("trigger") and not await self._flag("in_position"):
            log.warning("Modbus: the move cut off with the link is still running; stopping it")
            await self._stop()
            self._stop_requested = False
        while True:
            await asyncio.sleep(hs.poll_s)
            again = await self.read("actual")
            self._check_joints(again)
            if max(abs(a - b) for a, b in zip(q, again, strict=True)) <= hs.in_position_deg:
                return again
            q = again

    async def move_joints(self, target_deg: Sequence[float], speed_deg_s: float, timeout_s: float) -> None:
        check_timeout(timeout_s)
        target = validate_target(target_deg, self._limits)
        speed = validate_speed(speed_deg_s, self._max_speed)
        if self._client is None:
            raise Disconnected("robot is not connected")
        try:
            await with_timeout(self._move(target, speed), timeout_s, RobotTimeout, "Modbus move_joints")
        except (RobotTimeout, asyncio.CancelledError):
            if self._state is RobotState.MOVING:
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(0.5):
                        await self._stop()
                if self._state is RobotState.MOVING:
                    self._state = RobotState.READY
            raise

    async def stop(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        if self._client is None:
            return
        await with_timeout(self._stop(), timeout_s, RobotTimeout, "Modbus stop")

    # -- internals ---------------------------------------------------------------------------------

    async def _check_fault(self, update_state: bool = False) -> None:
        if self.map.get("fault") is None:
            return
        code = int((await self.read("fault"))[0])
        kind = self.map.faults.get(code, f"fault code {code}") if code else None
        if update_state:
            if kind == "protective_stop":
                self._state = RobotState.PROTECTIVE_STOP
            elif kind == "estop":
                self._state = RobotState.ESTOP
            elif self._state in (RobotState.PROTECTIVE_STOP, RobotState.ESTOP):
                self._state = RobotState.READY
        if kind is not None:
            cls = FAULT_ERRORS.get(kind, RobotError)
            raise cls(f"the controller reports {kind} (fault register {code})")

    def _check_joints(self, q: Sequence[float]) -> None:
        if not all(math.isfinite(v) for v in q):
            raise Disconnected(f"implausible joint angles from the controller: {list(q)}")

    async def _move(self, target: tuple[float, ...], speed: float) -> None:
        state = self._state
        if state is RobotState.UNVERIFIED:
            raise MotionRejected("position unverified after a lost connection: read joints() first")
        if state is RobotState.MOVING:
            raise MotionRejected("already moving")
        await self._check_fault(update_state=True)
        hs = self.map.handshake
        if await self._flag("trigger"):  # a previous handshake was left half-done
            await self.write("trigger", [0])
            await self._wait_flag("ack", False, hs.clear_timeout_s, "acknowledge to clear")
        await self.write("target", target)
        await self.write("speed", [speed])
        self._stop_requested = False
        self._state = RobotState.MOVING
        await self.write("trigger", [1])
        await self._wait_flag("ack", True, hs.ack_timeout_s, "acknowledge")
        while not await self._flag("in_position"):
            await self._check_fault(update_state=True)
            if self._stop_requested:
                break
            await asyncio.sleep(hs.poll_s)
        q = await self.read("actual")
        self._check_joints(q)
        await self.write("trigger", [0])
        await self._wait_flag("ack", False, hs.clear_timeout_s, "acknowledge to clear")
        self._state = RobotState.READY
        if self._stop_requested:
            raise MotionStopped("stop() ended the move")
        err = max(abs(a - b) for a, b in zip(q, target, strict=True))
        if err > hs.in_position_deg:
            raise RobotError(f"the controller reported in-position {err:.3f} deg away from the target")

    async def _wait_flag(self, name: str, value: bool, timeout_s: float, what: str) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while await self._flag(name) != value:
            if loop.time() > deadline:
                raise RobotTimeout(f"no {what} from the controller within {timeout_s:g} s")
            await asyncio.sleep(self.map.handshake.poll_s)

    async def _stop(self) -> None:
        self._stop_requested = True
        if self.map.get("stop") is not None:
            await self.write("stop", [1])
            await asyncio.sleep(self.map.handshake.poll_s)
            await self.write("stop", [0])
        else:
            await self.write("trigger", [0])

    async def _heartbeat_loop(self) -> None:
        period = self.map.handshake.heartbeat_period_s
        while True:
            await asyncio.sleep(period)
            self._beat = (self._beat + 1) % 65536
            try:
                await self.write("heartbeat", [self._beat])
            except Disconnected:
                return
            except RobotError as exc:
                log.warning("Modbus heartbeat: %s", exc)

    async def _teardown(self) -> None:
        hb, self._heartbeat = self._heartbeat, None
        if hb is not None and hb is not asyncio.current_task():
            hb.cancel()
            with contextlib.suppress(BaseException):
                await hb
        client, self._client = self._client, None
        if client is not None:
            client.close()
        self._state = RobotState.DISCONNECTED

    def __repr__(self) -> str:
        return (
            f"ModbusRobot({self.settings.host}:{self.settings.port}, map={self.map.name!r}, state={self._state.value})"
        )
