"""The cell at work: its devices connected, its MQTT publisher and its job runner started, and all
of them stopped again at the end (in the API's process or in the cell's worker process)."""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, TypeVar

from service import __version__
from service.app.jobs import CellRunner
from service.runner.devices import Cell, build_cell
from service.runner.events import EventTail, Notifier
from service.settings import Settings
from service.store import Store

T = TypeVar("T")


async def _here(coro: Awaitable[T]) -> T:
    return await coro


@asynccontextmanager
async def running_cell(
    settings: Settings,
    store: Store,
    metrics: Any,
    on_loop: Callable[[Awaitable[Any]], Awaitable[Any]] = _here,
    tail: EventTail | None = None,
    notifier: Notifier | None = None,
) -> AsyncIterator[tuple[Cell, CellRunner, Any]]:
    """(cell, runner, MQTT publisher or None). The devices and the runner live on the loop that
    ``on_loop`` runs a coroutine on (default: the caller's). On exit the runner stops first (a
    running job is cancelled: the robot stops, the job is left interrupted), then MQTT, then the
    devices close."""
    cell = build_cell(settings)
    await on_loop(cell.connect(settings.device_timeout_s))
    publisher = None
    try:
        if settings.mqtt is not None:
            from service.integrations.mqtt import MqttPublisher

            publisher = MqttPublisher(settings.mqtt, settings.cell, __version__)
            await publisher.start()
        runner = CellRunner(
            store,
            cell,
            settings.data_dir,
            settings.device_timeout_s,
            metrics,
            publisher,
            tail=tail,
            notifier=notifier,
            plots=settings.report_plots,
        )
        await on_loop(runner.start())
        if publisher is not None:
            reason = "the service stopped during the job"
            for job_id in runner.interrupted_at_start:
                publisher.emit(job_id, "state", {"state": "interrupted", "reason": reason})
        try:
            yield cell, runner, publisher
        finally:
            await runner.shutdown()
    finally:
        if publisher is not None:
            await publisher.stop()
        await on_loop(cell.close(settings.device_timeout_s))
