"""Universal Robots (CB3 and e-Series) through ur-rtde 1.6.5, behind :class:`drivers.interfaces.Robot`.

``URRobot(URSettings(host="192.168.0.10"))``. ur-rtde's ``RTDEControlInterface`` moves the robot
(``moveJ`` asynchronous, ``stopJ``) and ``RTDEReceiveInterface`` reads the actual joints and the
safety status bits. ur-rtde's calls block and hold the GIL, so they run in a worker process
(:mod:`drivers.robots._ur_worker`) and this class only exchanges JSON lines with it: the event
loop never waits on ur-rtde.

Safety:

- Every target and speed goes through :func:`validate_target` / :func:`validate_speed` against
  :attr:`URSettings.joint_limits_deg` before anything is sent.
- The controller-side RTDE watchdog is set (``setWatchdog(watchdog_hz)``, action "stop"): if
  arcpose dies, or its worker, the controller stops the program and the robot within
  ``1 / watchdog_hz`` seconds. The worker kicks it; it also stops the robot by itself when this
  process falls silent during a move for ``parent_timeout_s``.
- A protective stop or an emergency stop in the safety status bits fails the move with
  :class:`ProtectiveStop` / :class:`EmergencyStop`.
- On timeout or cancellation of a move the driver commands ``stopJ`` first; if that cannot be
  delivered it kills the worker, and the watchdog stops the robot.
- A lost link (sockets closed, no RTDE data for ``stale_s``, the control script stopped, the
  worker died) fails the call with :class:`Disconnected`; during a move the state becomes
  UNVERIFIED after the next ``connect()``, until ``joints()`` is read.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivers import errors
from drivers.errors import Disconnected, MotionRejected, RobotError, RobotTimeout
from drivers.interfaces import RobotState
from drivers.safety import validate_limits, validate_speed, validate_target
from drivers.timeouts import check_timeout, with_timeout

log = logging.getLogger(__name__)

UR_JOINT_LIMITS_DEG = ((-360.0, 360.0),) * 6  # the controller's range on every joint of a CB3 / e-Series arm
STOP_GRACE_S = 0.5  # how long a stop after a timeout or cancellation may take before the worker dies
POLL_S = 0.05  # state polls (and heartbeats to the worker) during a move
GRACE_S = 0.02  # before calling the worker stuck: time for replies already in the pipe to be read


@dataclass(frozen=True)
class URSettings:
    """Connection settings of a UR controller (all units deg, deg/s, deg/s², s, Hz).

    ``host``: the controller's address (ur-rtde uses the fixed ports 29999, 30003, 30004).
    ``rtde_frequency_hz``: RTDE data rate asked for (125 suits CB3 and e-Series).
    ``watchdog_hz``: minimum input rate the controller's RTDE watchdog expects; 0 disables it.
    ``joint_limits_deg``: the limits targets are checked against before they are sent (give the
    robot model's, or the cell's, when they are tighter than the controller's ±360°).
    ``max_speed_deg_s``: the fastest joint speed accepted (ur-rtde's own ceiling is 180 deg/s).
    ``acceleration_deg_s2``: moveJ's acceleration of the leading joint.
    ``stop_accel_deg_s2``: stopJ's deceleration (keep a stop shorter than 1/watchdog_hz).
    ``in_position_deg``: largest per-joint difference between target and read-back for "done".
    ``stale_s``: RTDE data older than this means the link is lost.
    ``parent_timeout_s``: the worker stops a move when it hears nothing for this long.
    ``answer_s``: a query (joints, state) the worker has not answered in this long means ur-rtde
    is stuck in a call on a stalled link: the link counts as lost (``Disconnected``).
    ``flags``: ur-rtde ``RTDEControlInterface`` flags (default FLAG_UPLOAD_SCRIPT).
    """

    host: str
    rtde_frequency_hz: float = 125.0
    watchdog_hz: float = 2.0
    joint_limits_deg: tuple[tuple[float, float], ...] = UR_JOINT_LIMITS_DEG
    max_speed_deg_s: float = 180.0
    acceleration_deg_s2: float = 80.0
    stop_accel_deg_s2: float = 230.0
    in_position_deg: float = 0.05
    stale_s: float = 0.5
    parent_timeout_s: float = 1.0
    answer_s: float = 1.0
    flags: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_limits_deg", validate_limits(self.joint_limits_deg))
        if len(self.joint_limits_deg) != 6:
            raise ValueError("a UR robot has 6 joints")
        for name in (
            "rtde_frequency_hz",
            "max_speed_deg_s",
            "acceleration_deg_s2",
            "stop_accel_deg_s2",
            "stale_s",
            "parent_timeout_s",
            "answer_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and above 0, got {v}")
        if not (math.isfinite(self.watchdog_hz) and self.watchdog_hz >= 0):
            raise ValueError(f"watchdog_hz must be finite and >= 0, got {self.watchdog_hz}")


class _Worker:
    """The worker process and the request/reply plumbing over its pipes."""

    def __init__(self) -> None:
        self.proc: asyncio.subprocess.Process | None = None
        self._pending: dict[int, asyncio.Future] = {}
        self._next = 0
        self._tasks: list[asyncio.Task] = []
        self.last_heard = 0.0  # loop time (s) of the worker's last line: it answers every ping

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.returncode is None and not self._eof

    async def start(self) -> None:
        self._eof = False
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "drivers.robots._ur_worker",
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        self.last_heard = asyncio.get_running_loop().time()
        self._tasks = [asyncio.create_task(self._read()), asyncio.create_task(self._read_stderr())]

    async def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        try:
            loop = asyncio.get_running_loop()
            while line := await self.proc.stdout.readline():
                self.last_heard = loop.time()
                log.debug("ur worker <- %s", line.decode(errors="replace").rstrip())
                try:
                    msg = json.loads(line)
                except ValueError:
                    log.warning("ur worker: unreadable reply %r", line[:200])
                    continue
                fut = self._pending.get(msg.get("id"))
                if fut is not None and not fut.done():
                    fut.set_result(msg)
        finally:
            self._eof = True
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(Disconnected("the UR worker process exited"))

    async def _read_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        while line := await self.proc.stderr.readline():
            log.debug("ur-rtde: %s", line.decode(errors="replace").rstrip())

    async def call(self, op: str, **kw: Any) -> Any:
        if not self.alive:
            raise Disconnected("the UR worker process is not running")
        assert self.proc is not None and self.proc.stdin is not None
        self._next += 1
        rid = self._next
        fut = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        line = json.dumps({"id": rid, "op": op, **kw})
        log.debug("ur worker -> %s", line)
        try:
            self.proc.stdin.write(line.encode() + b"\n")
            await self.proc.stdin.drain()
            msg = await fut
        except (ConnectionError, BrokenPipeError) as exc:
            raise Disconnected("the UR worker process is gone") from exc
        finally:
            self._pending.pop(rid, None)
        if msg.get("ok"):
            return msg.get("result")
        raise _WorkerError(msg)

    def send_nowait(self, op: str) -> None:
        """A message whose answer nobody waits for (a heartbeat: the worker answers "pong")."""
        if self.alive and self.proc is not None and self.proc.stdin is not None:
            self._next += 1
            with contextlib.suppress(Exception):
                self.proc.stdin.write(json.dumps({"id": self._next, "op": op}).encode() + b"\n")

    async def kill(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
            await proc.wait()
        await self._reap()

    async def wait_exit(self, timeout_s: float) -> None:
        """Wait for the worker to leave by itself; kill it when the time is up."""
        proc = self.proc
        if proc is not None:
            try:
                async with asyncio.timeout(timeout_s):
                    await proc.wait()
            except TimeoutError:
                pass
        await self.kill()

    async def _reap(self) -> None:
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            if not t.done():
                t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t


class _WorkerError(Exception):
    def __init__(self, msg: dict[str, Any]) -> None:
        super().__init__(msg.get("message", "error"))
        self.kind = str(msg.get("error", "RobotError"))
        self.fatal = bool(msg.get("fatal", False))

    def typed(self) -> RobotError:
        cls = getattr(errors, self.kind, RobotError)
        if not (isinstance(cls, type) and issubclass(cls, RobotError)):
            cls = RobotError
        return cls(str(self))


class URRobot:
    """A UR controller through ur-rtde, implementing :class:`drivers.interfaces.Robot`."""

    def __init__(self, settings: URSettings | str) -> None:
        self.settings = URSettings(settings) if isinstance(settings, str) else settings
        self._worker: _Worker | None = None
        self._state = RobotState.DISCONNECTED
        self._unverified = False  # a move was cut off by a lost link
        self._joints: tuple[float, ...] | None = None

    # -- protocol properties -------------------------------------------------------------------

    @property
    def state(self) -> RobotState:
        return self._state

    @property
    def n_joints(self) -> int:
        return 6

    @property
    def joint_limits_deg(self) -> tuple[tuple[float, float], ...]:
        return self.settings.joint_limits_deg

    @property
    def last_joints_deg(self) -> tuple[float, ...] | None:
        """The joints seen in the last reply from the controller (no I/O)."""
        return self._joints

    # -- the protocol ----------------------------------------------------------------------------

    async def connect(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        try:
            await with_timeout(self._connect(), timeout_s, RobotTimeout, f"UR connect to {self.settings.host}")
        except BaseException:
            await self._drop_worker()
            raise

    async def _connect(self) -> None:
        await self._drop_worker()
        self._worker = _Worker()
        await self._worker.start()
        s = self.settings
        result = await self._rpc(
            "connect",
            host=s.host,
            frequency_hz=s.rtde_frequency_hz,
            watchdog_hz=s.watchdog_hz,
            flags=s.flags,
            stop_accel_deg_s2=s.stop_accel_deg_s2,
            in_position_deg=s.in_position_deg,
            stale_s=s.stale_s,
            parent_timeout_s=s.parent_timeout_s,
        )
        self._apply_state(result)

    async def close(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        worker, self._worker = self._worker, None
        self._state = RobotState.DISCONNECTED
        if worker is None:
            return
        try:
            if worker.alive:
                with contextlib.suppress(RobotError, TimeoutError):
                    async with asyncio.timeout(max(0.0, timeout_s - 0.2)):
                        await worker.call("close")
        finally:
            await worker.wait_exit(0.2)

    async def joints(self, timeout_s: float) -> tuple[float, ...]:
        check_timeout(timeout_s)
        q = await self._query("joints", timeout_s, "UR joints")
        self._joints = tuple(float(v) for v in q)
        if self._unverified:
            self._unverified = False
            self._state = RobotState.READY
        return self._joints

    async def move_joints(self, target_deg: Sequence[float], speed_deg_s: float, timeout_s: float) -> None:
        check_timeout(timeout_s)
        target = validate_target(target_deg, self.settings.joint_limits_deg)
        speed = validate_speed(speed_deg_s, self.settings.max_speed_deg_s)
        if self._worker is None:
            self._require_can_move()
        try:
            await with_timeout(self._checked_move(target, speed), timeout_s, RobotTimeout, "UR move_joints")
        except (RobotTimeout, asyncio.CancelledError):
            if self._state is RobotState.MOVING:
                await self._stop_after_abort()
            raise

    async def stop(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        if self._worker is None or not self._worker.alive:
            return  # nothing can be moving on our behalf: no worker, no motion commands
        await with_timeout(self._rpc("stop"), timeout_s, RobotTimeout, "UR stop")
        if self._state is RobotState.MOVING:
            self._state = RobotState.READY

    # -- internals -------------------------------------------------------------------------------

    def _require_can_move(self) -> None:
        state = self._state
        if state is RobotState.DISCONNECTED:
            raise Disconnected("robot is not connected")
        if state is RobotState.ESTOP:
            raise errors.EmergencyStop("emergency stop is active")
        if state is RobotState.PROTECTIVE_STOP:
            raise errors.ProtectiveStop("protective stop is active; reset it first")
        if state is RobotState.UNVERIFIED:
            raise MotionRejected("position unverified after a lost connection: read joints() first")
        if state is RobotState.MOVING:
            raise MotionRejected("already moving")

    async def _checked_move(self, target: tuple[float, ...], speed: float) -> None:
        if self._state in (RobotState.PROTECTIVE_STOP, RobotState.ESTOP):
            await self.refresh(10.0)  # reset on the pendant since? (bounded by the caller's timeout)
        self._require_can_move()
        await self._move(target, speed)

    async def _move(self, target: tuple[float, ...], speed: float) -> None:
        worker = self._worker  # _rpc may drop it (and set None) while the move is still unwinding
        assert worker is not None
        self._state = RobotState.MOVING
        move = asyncio.ensure_future(
            self._rpc(
                "move", target_deg=list(target), speed_deg_s=speed, accel_deg_s2=self.settings.acceleration_deg_s2
            )
        )
        loop = asyncio.get_running_loop()
        try:
            while True:
                done, _ = await asyncio.wait([move], timeout=POLL_S)
                if done:
                    break
                worker.send_nowait("ping")  # heartbeat: the worker stops the robot without it
                if loop.time() - worker.last_heard > self.settings.answer_s + POLL_S:
                    await asyncio.sleep(GRACE_S)  # a pong this loop had not read yet (it was busy)
                quiet = loop.time() - worker.last_heard
                if quiet > self.settings.answer_s + POLL_S:
                    # No pong: ur-rtde is stuck in a call on a stalled link. Killing the worker
                    # stops the watchdog kicks, and the controller's watchdog stops the robot.
                    self._unverified = True
                    await self._drop_worker()
                    raise Disconnected(f"UR move: the worker did not answer for {quiet:.2f} s (a stalled RTDE link)")
            q = move.result()
        except BaseException:
            if not move.done():
                move.cancel()
                with contextlib.suppress(BaseException):
                    await move
            raise
        self._joints = tuple(float(v) for v in q)
        self._state = RobotState.READY

    async def _stop_after_abort(self) -> None:
        """The move timed out or was cancelled: stop the robot, or make the watchdog do it."""
        try:
            async with asyncio.timeout(STOP_GRACE_S):
                await self._rpc("stop")
            self._state = RobotState.READY
        except (RobotError, TimeoutError) as exc:
            log.warning("UR stop after an aborted move failed (%s); killing the worker", exc)
            self._unverified = True
            await self._drop_worker()

    async def _query(self, op: str, timeout_s: float, what: str) -> Any:
        """A query the worker answers in milliseconds, unless ur-rtde is stuck in a call (it blocks
        on a stalled RTDE link, e.g. kicking the watchdog): past ``answer_s`` the link counts as
        lost and the worker is killed. The caller's own ``timeout_s`` (RobotTimeout) comes first
        when it is shorter."""
        answer_s = self.settings.answer_s
        if timeout_s <= answer_s:
            return await with_timeout(self._rpc(op), timeout_s, RobotTimeout, what)
        rpc = asyncio.ensure_future(self._rpc(op))
        try:
            if not (await asyncio.wait({rpc}, timeout=answer_s))[0]:
                await asyncio.sleep(GRACE_S)  # an answer this loop had not read yet (it was busy)
            if rpc.done():
                return rpc.result()
        finally:
            if not rpc.done():
                rpc.cancel()
                with contextlib.suppress(BaseException):
                    await rpc
        if self._state is RobotState.MOVING:
            self._unverified = True
        await self._drop_worker()
        raise Disconnected(f"{what}: the UR worker did not answer for {answer_s:g} s (a stalled RTDE link)")

    async def _rpc(self, op: str, **kw: Any) -> Any:
        if self._worker is None:
            raise Disconnected("robot is not connected")
        try:
            return await self._worker.call(op, **kw)
        except _WorkerError as exc:
            err = exc.typed()
            if exc.fatal:
                if self._state is RobotState.MOVING:
                    self._unverified = True
                await self._drop_worker()
            elif isinstance(err, errors.ProtectiveStop):
                self._state = RobotState.PROTECTIVE_STOP
            elif isinstance(err, errors.EmergencyStop):
                self._state = RobotState.ESTOP
            elif self._state is RobotState.MOVING:
                self._state = RobotState.READY
            raise err from None
        except Disconnected:
            if self._state is RobotState.MOVING:
                self._unverified = True
            await self._drop_worker()
            raise

    async def _drop_worker(self) -> None:
        worker, self._worker = self._worker, None
        self._state = RobotState.DISCONNECTED
        if worker is not None:
            await worker.kill()

    def _apply_state(self, result: dict[str, Any]) -> None:
        self._joints = tuple(float(v) for v in result["joints_deg"])
        safety = result.get("safety")
        if safety == "estop":
            self._state = RobotState.ESTOP
        elif safety == "protective_stop":
            self._state = RobotState.PROTECTIVE_STOP
        elif self._unverified:
            self._state = RobotState.UNVERIFIED
        else:
            self._state = RobotState.READY

    async def refresh(self, timeout_s: float) -> RobotState:
        """Read the controller's state now (safety bits, joints) and return it."""
        check_timeout(timeout_s)
        result = await self._query("state", timeout_s, "UR state")
        if self._state is not RobotState.MOVING:
            self._apply_state(result)
        return self._state

    def __repr__(self) -> str:
        return f"URRobot({self.settings.host!r}, state={self._state.value})"
