"""The worker process: the cell's devices and its job runner, on an event loop of their own, with
a control socket for the API (and for a local ``arcpose worker`` command).

The API and the job no longer share an interpreter: HTTP load cannot slow the job, nor the job's
identification the API. An API that crashes leaves the job measuring; the API started next
attaches to the same worker. The worker stops the robot and leaves its job ``interrupted`` on
SIGTERM, SIGINT or a ``shutdown`` request, and ends by itself when it has had no job and no API
for :data:`IDLE_EXIT_S`.

Messages (JSON lines, :mod:`service.worker.protocol`), each request answered on its connection:
``subscribe`` (then the stream of tail, notify, metric and status messages), ``wake``, ``cancel``,
``control``, ``publish``, ``status``, ``stop`` (cancel the running job: the robot stops) and
``shutdown``.
"""

from __future__ import annotations

import asyncio
import ctypes
import gc
import logging
import os
import signal
import time
from typing import Any

from service.app.cell import running_cell
from service.app.jobs import CellRunner
from service.runner.devices import Cell
from service.runner.events import EventTail, Notifier
from service.runner.loop_thread import soon_on
from service.settings import Settings
from service.store import Store
from service.worker import protocol

log = logging.getLogger("arcpose.worker")

IDLE_EXIT_S = 5.0  # no job and no API attached this long: the worker closes the devices and ends
FIRST_ATTACH_S = 120.0  # how long a new worker waits for its first API
QUEUE_MAX = 10_000  # messages waiting for one API; a slower one is dropped (it reattaches)
STATUS_PERIOD_S = 0.2


class Bus:
    """The worker's messages to every attached API, in order; safe to call from any thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.queues: set[asyncio.Queue[dict[str, Any] | None]] = set()

    def send(self, msg: dict[str, Any]) -> None:
        soon_on(self.loop, lambda: self._put(msg))

    def _put(self, msg: dict[str, Any]) -> None:
        for q in list(self.queues):
            if q.qsize() >= QUEUE_MAX:  # that API is not reading: end its stream (it reattaches)
                self.queues.discard(q)
                q.put_nowait(None)  # the one place kept for the end
            else:
                q.put_nowait(msg)


class BusTail(EventTail):
    """The runner's event tail, each change also sent to the APIs (which keep a copy)."""

    def __init__(self, bus: Bus) -> None:
        super().__init__()
        self.bus = bus

    def begin(self, job_id: str, base: int) -> None:
        super().begin(job_id, base)
        self.bus.send({"op": "begin", "job": job_id, "base": base})

    def add(self, job_id: str, event: dict[str, Any]) -> None:
        super().add(job_id, event)
        self.bus.send({"op": "add", "job": job_id, "event": event})

    def end(self, job_id: str) -> None:
        super().end(job_id)
        self.bus.send({"op": "end", "job": job_id})


class BusNotifier(Notifier):
    def __init__(self, bus: Bus) -> None:
        super().__init__()
        self.bus = bus

    def notify(self, job_id: str) -> None:
        super().notify(job_id)
        self.bus.send({"op": "notify", "job": job_id})


class BusMetrics:
    """The runner's metric events, counted by the API's Prometheus registry."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus

    def event(self, kind: str, data: dict[str, Any]) -> None:
        self.bus.send({"op": "metric", "kind": kind, "state": data.get("state") if kind == "state" else None})


class Worker:
    def __init__(self, settings: Settings, store: Store, cell: Cell, runner: CellRunner, bus: Bus) -> None:
        self.settings, self.store, self.cell, self.runner, self.bus = settings, store, cell, runner, bus
        self.stopping = asyncio.Event()
        self.attached = 0
        self.last_seen = time.monotonic()
        self.ever_attached = False
        self.connections: dict[asyncio.Task, asyncio.StreamWriter] = {}

    def status(self) -> dict[str, Any]:
        return {
            "pid": os.getpid(),
            "cell": self.cell.describe(),
            "current": self.runner.current_job,
            "closing": self.runner.closing,
        }

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.connections[task] = writer
        try:
            while True:
                msg = await protocol.receive(reader)
                if msg is None:
                    return
                if msg.get("op") == "subscribe":
                    await self._stream(reader, writer)
                    return
                await protocol.send(writer, await self.answer(msg))
        except (OSError, ValueError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as exc:
            log.warning("a worker connection ended: %s", exc)
        finally:
            self.connections.pop(task, None)
            writer.close()

    async def hang_up(self) -> None:
        """End every connection: each handler sees the end of its stream and returns."""
        for writer in list(self.connections.values()):
            writer.close()
        await asyncio.gather(*self.connections, return_exceptions=True)

    async def answer(self, msg: dict[str, Any]) -> dict[str, Any]:
        op, job = msg.get("op"), msg.get("job")
        if op == "status":
            return {"ok": True, "status": self.status()}
        if op == "wake":
            self.runner.wake()
            return {"ok": True}
        if op in ("cancel", "control", "publish") and not isinstance(job, str):
            return {"ok": False, "error": f"{op} needs a job id"}
        if op == "cancel":
            state, why = await self.runner.cancel(job, str(msg.get("reason") or "cancelled"))
            return {"ok": True, "state": state, "why": why}
        if op == "control":
            action = msg.get("action")
            if action not in ("pause", "resume", "cancel"):
                return {"ok": False, "error": f"unknown action {action!r}"}
            held, done, why = await self.runner.control(job, action)
            return {"ok": True, "held": held, "done": done, "why": why}
        if op == "publish":
            if self.runner.publisher is not None:
                self.runner.publisher.emit(job, str(msg.get("kind")), dict(msg.get("data") or {}))
            return {"ok": True}
        if op == "stop":
            return await self._stop_job(str(msg.get("reason") or "stopped by the local arcpose command"))
        if op == "shutdown":
            self.stopping.set()
            return {"ok": True}
        return {"ok": False, "error": f"unknown op {op!r}"}

    async def _stop_job(self, reason: str) -> dict[str, Any]:
        """Cancel the running job (the engine stops the robot) and stop the robot in any case."""
        job = self.runner.current_job
        state = why = None
        if job is not None:
            state, why = await self.runner.cancel(job, reason)
            deadline = time.monotonic() + self.settings.device_timeout_s
            while self.runner.current_job == job and time.monotonic() < deadline:
                await asyncio.sleep(0.02)  # the engine stops the robot and ends the job as cancelled
        try:
            await self.cell.robot.stop(self.settings.device_timeout_s)
            stopped, error = True, None
        except Exception as exc:  # noqa: BLE001 - reported to the operator who asked
            stopped, error = False, f"{type(exc).__name__}: {exc}"
        return {"ok": stopped, "job": job, "state": state, "why": why, "robot_stopped": stopped, "error": error}

    async def _stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """The subscription: a snapshot, then every message of the bus until either side ends."""
        queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(QUEUE_MAX + 1)
        tails = self.runner.tail.positions()  # taken with the queue registered in the same step: no gap
        self.bus.queues.add(queue)
        self.attached += 1
        self.ever_attached = True
        hello = {
            "op": "hello",
            "status": self.status(),
            "tails": tails,
            "interrupted_at_start": self.runner.interrupted_at_start,
        }
        gone = asyncio.ensure_future(reader.read())  # the API closes or dies: EOF
        try:
            await protocol.send(writer, hello)
            while True:
                get = asyncio.ensure_future(queue.get())
                done, _ = await asyncio.wait({get, gone}, return_when=asyncio.FIRST_COMPLETED)
                if gone in done:
                    get.cancel()
                    return
                msg = get.result()
                if msg is None:
                    return
                await protocol.send(writer, msg)
        finally:
            gone.cancel()
            self.bus.queues.discard(queue)
            self.attached -= 1
            self.last_seen = time.monotonic()

    async def watch(self) -> None:
        """Status to the APIs when it changes; the end of an idle worker that no API uses."""
        last: dict[str, Any] | None = None
        started = time.monotonic()
        while not self.stopping.is_set():
            await asyncio.sleep(STATUS_PERIOD_S)
            now = self.status()
            if now != last:
                self.bus.send({"op": "status", "status": now})
                last = now
            busy = self.runner.current_job is not None or self.runner.holds_a_job
            if self.attached or busy:
                self.last_seen = time.monotonic()
                continue
            waited = time.monotonic() - (self.last_seen if self.ever_attached else started)
            if waited > (IDLE_EXIT_S if self.ever_attached else FIRST_ATTACH_S):
                log.info("no job and no API for %.0f s: the worker ends", waited)
                self.stopping.set()


async def serve(settings: Settings) -> int:
    """Run the worker of ``settings``' cell until it is told to stop; the exit status."""
    paths = protocol.paths_for(settings.data_dir, settings.cell)
    loop = asyncio.get_running_loop()
    bus = Bus(loop)
    store = Store(settings.database_url)
    tail, notifier = BusTail(bus), BusNotifier(bus)
    try:
        async with running_cell(settings, store, BusMetrics(bus), tail=tail, notifier=notifier) as (cell, runner, _):
            worker = Worker(settings, store, cell, runner, bus)
            gc.freeze()  # what lives as long as the worker, out of full collections (as in the API's app)
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, worker.stopping.set)
            protocol.prepare_socket_dir(paths.socket)
            paths.socket.unlink(missing_ok=True)
            server = await asyncio.start_unix_server(worker.handle, paths.socket, limit=protocol.MAX_LINE)
            try:
                os.chmod(paths.socket, 0o600)
                log.info("worker %d of cell %r listening on %s", os.getpid(), settings.cell, paths.socket)
                watch = asyncio.ensure_future(worker.watch())
                await worker.stopping.wait()
                watch.cancel()
            finally:  # the runner stops next (running_cell): the robot stops, the job is left interrupted
                server.close()
                paths.socket.unlink(missing_ok=True)
        await worker.hang_up()  # after the runner: the APIs have seen the job's last events
        return 0
    finally:
        store.close()


def set_priority(nice: int) -> int:
    """Give this process the nice value ``nice`` if the system allows it; the value it has after."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except PermissionError:
        log.warning("the worker may not take nice %d (needs CAP_SYS_NICE): it keeps the API's", nice)
    return os.getpriority(os.PRIO_PROCESS, 0)


WORKER_NAME = b"arcpose-worker"  # its name in ps -o comm, top and pgrep (the API's stays "arcpose")


def name_process(name: bytes) -> None:
    """Name the calling thread, the process's main one here, for ps and top (Linux ``prctl``; at
    most 15 bytes). Elsewhere, or if refused, the process keeps its name."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, ctypes.c_char_p(name[:15]), 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def fork_worker(settings: Settings) -> int | None:
    """Fork the cell's worker unless a live one holds the lock: the child's pid, or ``None`` (the
    API attaches to the worker that runs). Call before any thread starts (``arcpose serve`` does)."""
    paths = protocol.paths_for(settings.data_dir, settings.cell)
    fd = protocol.take_lock(paths.lock)
    if fd is None:
        return None
    pid = os.fork()
    if pid == 0:  # the worker: it keeps the lock's descriptor until it ends
        code = 1
        try:
            name_process(WORKER_NAME)
            logging.basicConfig(level=logging.INFO, format="worker %(process)d %(levelname)s %(name)s: %(message)s")
            set_priority(settings.worker_nice)
            code = asyncio.run(serve(settings))
        except BaseException:  # noqa: BLE001 - reported; the exit status says it failed
            log.exception("the worker failed")
        finally:
            os._exit(code)
    os.close(fd)
    return pid
