"""A job's events: committed to the store by the engine's sink, then readers are woken (the
notifier) and the running job's tail is kept in memory for event-stream readers."""

from __future__ import annotations

import asyncio
import bisect
import json
import logging
import threading
import weakref
from collections import OrderedDict
from typing import Any

from service.runner.loop_thread import soon_on
from service.sequencer.engine import Engine
from service.store import Store
from service.store.store import TERMINAL_STATES

log = logging.getLogger(__name__)


class Notifier:
    """Wakes SSE readers of a job after its events are committed.

    Level-triggered per reader: a notification that comes while a reader is not waiting (it is
    reading the store) is not lost; that reader's next ``wait`` returns at once. A reader is the
    task that calls ``wait``, or whoever passes ``since=version(job_id)`` taken before reading.
    Safe to call ``notify`` from any thread.
    """

    MAX_JOBS = 4096  # versions kept for the most recently notified jobs (no growth with the job count)

    def __init__(self) -> None:
        self._waiters: dict[str, set[asyncio.Event]] = {}
        self._versions: OrderedDict[str, int] = OrderedDict()
        self._seen: weakref.WeakKeyDictionary[asyncio.Task, tuple[str, int]] = weakref.WeakKeyDictionary()
        try:  # the readers' loop (the API's); notify() from the job's thread is handed to it
            self._loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            self._loop = None

    def version(self, job_id: str) -> int:
        return self._versions.get(job_id, 0)

    def notify(self, job_id: str) -> None:
        soon_on(self._loop, lambda: self._notify(job_id))

    def notify_all(self) -> None:
        """Wake every waiting reader (the service is stopping)."""
        for job_id in list(self._waiters):
            self.notify(job_id)

    def _notify(self, job_id: str) -> None:
        self._versions[job_id] = self._versions.pop(job_id, 0) + 1
        while len(self._versions) > self.MAX_JOBS:
            self._versions.popitem(last=False)
        for ev in self._waiters.pop(job_id, set()):
            ev.set()

    async def wait(self, job_id: str, timeout_s: float, since: int | None = None) -> bool:
        """Until the next notification of ``job_id`` or ``timeout_s``; at once if one came since
        ``since`` (default: since this task's previous wait on the job returned). False if it
        timed out."""
        self._loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        if since is None and task is not None:
            last = self._seen.get(task)
            since = last[1] if last is not None and last[0] == job_id else None
        try:
            if since is not None and self.version(job_id) > since:
                return True
            ev = asyncio.Event()
            self._waiters.setdefault(job_id, set()).add(ev)
            try:
                async with asyncio.timeout(timeout_s):  # no task per wait (wait_for makes one)
                    await ev.wait()
                return True
            except TimeoutError:
                return False
            finally:
                waiters = self._waiters.get(job_id)
                if waiters is not None:
                    waiters.discard(ev)
                    if not waiters:
                        del self._waiters[job_id]
        finally:
            if task is not None:
                self._seen[task] = (job_id, self.version(job_id))


def sse_wire(event: dict[str, Any]) -> bytes:
    """One committed event as event-stream readers receive it (Server-Sent Events, UTF-8)."""
    data = json.dumps(event["data"], allow_nan=False)
    return f"id: {event['id']}\nevent: {event['kind']}\ndata: {data}\n\n".encode()


class EventTail:
    """The committed events of the jobs running here, kept in memory in their wire form
    (:func:`sse_wire`), so that event-stream readers (50 dashboards, say) need no store query and
    no encoding per event and reader.

    ``begin(job, base)`` starts a job's tail at its newest stored event id ``base``: every later
    event of that job passes through this runner's sink after its commit and is appended, encoded
    once. Only the bytes are kept, not the event's objects: 20,000 kept events would otherwise be
    some hundred thousand objects for every full garbage collection to walk, a pause of the
    API's event loop that grows with the job. A reader asks :meth:`wire_after` for the events
    past its last id; ``None`` means "ask the store" (the job is not running here, the reader is
    behind ``base``, or the tail dropped what it needs).
    """

    MAX = 20_000  # events kept per job; older ones are read from the store

    def __init__(self) -> None:
        self._tails: dict[str, tuple[int, list[int], list[bytes]]] = {}  # per job: base id, ids, wire forms
        self._dropped: dict[str, int] = {}
        self._lock = threading.Lock()  # the job's thread adds, the readers' loop reads

    def begin(self, job_id: str, base: int) -> None:
        with self._lock:
            self._tails[job_id] = (base, [], [])
            self._dropped[job_id] = base

    def add(self, job_id: str, event: dict[str, Any]) -> None:
        if job_id not in self._tails:
            return
        try:
            wire = sse_wire(event)  # outside the lock: readers need not wait for the encoding
        except (TypeError, ValueError) as exc:  # a value JSON cannot hold: never the job's problem
            log.error("event %s of job %s has no wire form (%s): readers read the store", event.get("id"), job_id, exc)
            self.end(job_id)
            return
        with self._lock:
            tail = self._tails.get(job_id)
            if tail is None:
                return
            _, ids, wires = tail
            ids.append(event["id"])
            wires.append(wire)
            if len(ids) > self.MAX:
                cut = len(ids) // 2
                self._dropped[job_id] = ids[cut - 1]
                del ids[:cut], wires[:cut]

    def end(self, job_id: str) -> None:
        with self._lock:
            self._tails.pop(job_id, None)
            self._dropped.pop(job_id, None)

    def positions(self) -> dict[str, int]:
        """Each job's tail and the id of its newest event (its base if it has none yet)."""
        with self._lock:
            return {job: (ids[-1] if ids else base) for job, (base, ids, _) in self._tails.items()}

    def active(self, job_id: str) -> bool:
        return job_id in self._tails

    def position(self, job_id: str) -> int | None:
        """The id of the job's newest event here (its base if none yet); None if it has no tail."""
        with self._lock:
            tail = self._tails.get(job_id)
            if tail is None:
                return None
            base, ids, _ = tail
            return ids[-1] if ids else base

    def wire_after(self, job_id: str, last: int) -> tuple[bytes, int] | None:
        """The events past ``last`` in their wire form, joined, and the newest one's id (``last`` if
        none); None to ask the store (see the class)."""
        with self._lock:
            tail = self._tails.get(job_id)
            if tail is None or last < self._dropped[job_id]:
                return None
            _, ids, wires = tail
            start = bisect.bisect_right(ids, last)
            return b"".join(wires[start:]), (ids[-1] if start < len(ids) else last)


class StoreSink:
    """Engine events into the store (committed), then a wake-up for readers."""

    def __init__(
        self,
        store: Store,
        job_id: str,
        notifier: Notifier,
        metrics: Any = None,
        publisher: Any = None,
        tail: EventTail | None = None,
    ) -> None:
        self.store, self.job_id, self.notifier, self.metrics = store, job_id, notifier, metrics
        self.tail = tail
        self.publisher = publisher  # MQTT, for cell scheduling (service.mqtt)
        self.engine: Engine | None = None
        self.last_event_id = 0

    def emit(self, kind: str, data: dict[str, Any]) -> None:
        progress = self.engine.progress() if self.engine is not None else None
        if progress is not None and kind == "checkpoint":
            progress["done"] = data["done"]  # the sweep just finished counts
        if progress is not None and kind == "skipped":
            progress["done"] += 1  # a skipped sweep is finished too
        stored = data
        if kind == "state":
            error = data.get("reason") if data["state"] in ("failed", "interrupted") else None
            # A state on the way never overwrites a cancel the store already holds ("cancelling",
            # from the API): only the terminal state may follow it.
            only = None if data["state"] in TERMINAL_STATES else ("running", "pausing", "paused")
            eid = self.store.set_state(
                self.job_id, data["state"], error=error, reason=data.get("reason"), only_from=only
            )
            stored = {"state": data["state"], "reason": data.get("reason"), "error": error}  # as the store has it
        else:
            eid = self.store.record(
                self.job_id, kind, data, progress if kind in ("point", "checkpoint", "skipped") else None
            )
        if self.metrics is not None:
            self.metrics.event(kind, data)
        if eid is not None:
            self.last_event_id = eid
            if self.tail is not None:
                self.tail.add(self.job_id, {"id": eid, "kind": kind, "data": stored, "at": None})
        self.notifier.notify(self.job_id)
        if self.publisher is not None and (eid is not None or kind != "state"):
            self.publisher.emit(self.job_id, kind, {**data, "progress": progress} if progress else data, eid)
