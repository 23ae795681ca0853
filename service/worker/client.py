"""The API's side of the worker: the cell and the runner as the routes see them, served by the
cell's worker process over its socket (:mod:`service.worker.process`).

The routes use :class:`RemoteRunner` and :class:`RemoteCell` as they use the in-process
:class:`~service.app.jobs.CellRunner` and :class:`~service.runner.devices.Cell`: the same event
tail and notifier (kept here from the worker's messages), the same controls (a request each).
When the worker goes away, the API says so (devices ``disconnected``, ``/v1/ready`` 503); if it
died, its active jobs become ``interrupted`` here, and nothing is restarted.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import time
from typing import Any

from drivers.interfaces import RobotState, TrackerState
from metrology.robot import RobotModel
from service.runner.events import EventTail, Notifier
from service.settings import Settings
from service.store import Store
from service.worker import protocol
from service.worker.protocol import WorkerUnavailable

log = logging.getLogger("arcpose.api")

STOP_WAIT_S = 20.0  # how long a shutdown waits for the worker to stop the robot and end


class DeviceView:
    """A device of the worker's cell as the API sees it: its last reported state."""

    def __init__(self, state: RobotState | TrackerState) -> None:
        self.state = state


class RemoteCell:
    """The cell's name, model and devices' states, from the worker's latest status."""

    def __init__(self, settings: Settings, model: RobotModel) -> None:
        self.name, self.model = settings.cell, model
        self.status: dict[str, Any] | None = None
        self.down: str | None = "the worker has not reported yet"

    def _state(self, device: str) -> str:
        if self.down is not None or self.status is None:
            return "disconnected"
        return str(self.status["cell"][device]["state"])

    @property
    def robot(self) -> DeviceView:
        return DeviceView(RobotState(self._state("robot")))

    @property
    def tracker(self) -> DeviceView:
        return DeviceView(TrackerState(self._state("tracker")))

    @property
    def tracker_at_mm(self) -> tuple[float, float, float] | None:
        at = (self.status or {}).get("cell", {}).get("tracker_at_mm")
        return tuple(float(v) for v in at) if at else None  # type: ignore[return-value]

    def describe(self) -> dict[str, Any]:
        cell = (self.status or {}).get("cell") or {}
        return {
            "name": self.name,
            "robot": {"driver": cell.get("robot", {}).get("driver", "?"), "state": self._state("robot")},
            "tracker": {"driver": cell.get("tracker", {}).get("driver", "?"), "state": self._state("tracker")},
            "tracker_at_mm": list(self.tracker_at_mm) if self.tracker_at_mm else None,
            **({"worker": self.down} if self.down else {}),
        }


class RemotePublisher:
    """MQTT messages the API originates (a job queued, cancelled before it ran), sent by the worker's publisher."""

    def __init__(self, runner: RemoteRunner) -> None:
        self.runner = runner

    def emit(self, job_id: str, kind: str, data: dict[str, Any], event_id: int | None = None) -> None:
        self.runner.fire({"op": "publish", "job": job_id, "kind": kind, "data": data})


class RemoteRunner:
    """The runner's face for the routes: tail, notifier, current job, controls, shutdown."""

    def __init__(self, settings: Settings, store: Store, metrics: Any, child_pid: int | None) -> None:
        self.settings, self.store, self.metrics, self.child_pid = settings, store, metrics, child_pid
        self.paths = protocol.paths_for(settings.data_dir, settings.cell)
        self.cell = RemoteCell(settings, _model(settings))
        self.tail = EventTail()
        self.notifier = Notifier()
        self.closing = False
        self.interrupted_at_start: list[str] = []
        self._follow: asyncio.Task | None = None
        self._fired: set[asyncio.Task] = set()

    @property
    def current_job(self) -> str | None:
        return None if self.cell.down or self.cell.status is None else self.cell.status.get("current")

    async def start(self, timeout_s: float = 60.0) -> None:
        """Attach to the worker (started by ``arcpose serve``, or left running by an API that died)."""
        self.notifier = Notifier()  # the readers' loop is this one
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                first = await self._subscribe()
                break
            except WorkerUnavailable:
                if self.child_pid and self._child_exited():
                    raise WorkerUnavailable(
                        f"the cell's worker (pid {self.child_pid}) ended before it answered: its error is in the log"
                    ) from None
                if (not self.child_pid and not protocol.worker_alive(self.paths.lock)) or time.monotonic() > deadline:
                    raise WorkerUnavailable(
                        f"no worker answers for cell {self.settings.cell!r} at {self.paths.socket}; "
                        '`arcpose serve` starts one (or set worker = "thread")'
                    ) from None
                await asyncio.sleep(0.05)
        self.interrupted_at_start = list(first.get("interrupted_at_start") or [])
        self._follow = asyncio.ensure_future(self._run())

    async def _subscribe(self) -> dict[str, Any]:
        reader, writer = await protocol.open_connection(self.paths.socket)
        try:
            await protocol.send(writer, {"op": "subscribe"})
            hello = await asyncio.wait_for(protocol.receive(reader), 10.0)
        except (OSError, TimeoutError, ValueError) as exc:
            writer.close()
            raise WorkerUnavailable(f"the worker did not greet: {exc}") from None
        if hello is None or hello.get("op") != "hello":
            writer.close()
            raise WorkerUnavailable("the worker did not greet")
        for job_id, last in (hello.get("tails") or {}).items():
            self.tail.begin(job_id, int(last))
        self.cell.status, self.cell.down = hello["status"], None
        self._stream = (reader, writer)
        return hello

    async def _run(self) -> None:
        """Apply the worker's messages until it goes; then reattach, or report it dead."""
        while not self.closing:
            reader, writer = self._stream
            try:
                while (msg := await protocol.receive(reader)) is not None:
                    self._apply(msg)
            except (OSError, ValueError, asyncio.LimitOverrunError) as exc:
                log.warning("the worker's stream broke: %s", exc)
            finally:
                writer.close()
            if self.closing:
                return
            self.cell.down = "the worker is not answering"
            self.notifier.notify_all()
            if not protocol.worker_alive(self.paths.lock):
                await self._dead()
                return
            with contextlib.suppress(WorkerUnavailable):
                await asyncio.sleep(0.2)
                await self._subscribe()

    def _apply(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        if op == "add":
            self.tail.add(msg["job"], msg["event"])
        elif op == "notify":
            self.notifier.notify(msg["job"])
        elif op == "begin":
            self.tail.begin(msg["job"], int(msg["base"]))
        elif op == "end":
            self.tail.end(msg["job"])
        elif op == "status":
            self.cell.status = msg["status"]
        elif op == "metric" and self.metrics is not None:
            self.metrics.event(msg["kind"], {"state": msg.get("state")})

    async def _dead(self) -> None:
        """The worker died (its lock is free): its jobs are interrupted; nothing is restarted."""
        self.cell.down = "the worker process has ended; restart the service (nothing resumes by itself)"
        for job_id in list(self.tail.positions()):
            self.tail.end(job_id)
        ids = await asyncio.to_thread(self.store.mark_interrupted, self.settings.cell)
        log.error("the cell's worker died; interrupted: %s", ids or "no job")
        for job_id in ids:
            self.notifier.notify(job_id)
        self.notifier.notify_all()

    # -- requests ----------------------------------------------------------------------------------
    async def ask(self, msg: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
        reply = await protocol.request(self.paths.socket, msg, timeout_s)
        if not reply.get("ok", False) and "error" in reply:
            raise WorkerUnavailable(f"the worker refused {msg.get('op')}: {reply['error']}")
        return reply

    def fire(self, msg: dict[str, Any]) -> None:
        """A request whose answer nobody waits for (a wake-up, an MQTT message)."""

        async def go() -> None:
            try:
                await self.ask(msg)
            except WorkerUnavailable as exc:
                log.warning("%s", exc)

        task = asyncio.ensure_future(go())
        self._fired.add(task)
        task.add_done_callback(self._fired.discard)

    def wake(self) -> None:
        self.fire({"op": "wake"})

    async def control(self, job_id: str, action: str) -> tuple[bool, bool, str | None]:
        try:
            r = await self.ask({"op": "control", "job": job_id, "action": action})
        except WorkerUnavailable:
            return False, False, None  # not held here: the store answers (resume of an interrupted job)
        return bool(r["held"]), bool(r["done"]), r.get("why")

    async def cancel(self, job_id: str, reason: str) -> tuple[str | None, str | None]:
        try:
            r = await self.ask({"op": "cancel", "job": job_id, "reason": reason})
            return r.get("state"), r.get("why")
        except WorkerUnavailable:  # the store decides; a worker that comes back honours "cancelling"
            state = await asyncio.to_thread(self.store.request_cancel, job_id, reason)
            self.notifier.notify(job_id)
            return (None, "it has ended") if state is None else (state, None)

    async def shutdown(self) -> None:
        """The service stops: the worker stops the robot, leaves its job interrupted and ends."""
        if self.closing:
            return
        self.closing = True
        self.notifier.notify_all()
        with contextlib.suppress(WorkerUnavailable):
            await self.ask({"op": "shutdown"})
        deadline = time.monotonic() + STOP_WAIT_S
        while self._worker_running() and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        if self._worker_running() and self.child_pid is not None:
            log.error(
                "the worker did not end in %.0f s: killed (the controller's watchdog stops the robot)",
                STOP_WAIT_S,
            )
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.child_pid, signal.SIGKILL)
            self._child_exited(wait=True)
        if self._follow is not None:
            self._follow.cancel()

    def _worker_running(self) -> bool:
        if self.child_pid is not None:
            return not self._child_exited()
        return protocol.worker_alive(self.paths.lock)

    def _child_exited(self, wait: bool = False) -> bool:
        if self.child_pid is None:
            return False
        try:
            pid, _ = os.waitpid(self.child_pid, 0 if wait else os.WNOHANG)
        except ChildProcessError:
            return True
        return pid != 0


def _model(settings: Settings) -> RobotModel:
    from service import formats

    return formats.robot_from_arg(settings.robot_model)
