"""Measuring jobs: the request schema, and the cell runner that claims and runs them durably.

Every engine event is committed to the store before anyone is told of it (SSE readers are woken
only after the commit). After a crash the cell's active jobs become ``interrupted``; nothing
moves until an operator resumes one, which continues from its first unfinished configuration.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from metrology.calibration import Calibration
from metrology.sweep import Sweep
from service.background import in_background
from service.runner.devices import Cell
from service.runner.events import EventTail, Notifier, StoreSink
from service.runner.loop_thread import await_on, call_on, soon_on
from service.runner.request import tasks_from_json, tasks_to_json
from service.sequencer.engine import Engine, JobState
from service.sequencer.iso9283_engine import IsoEngine, RawVisit
from service.sequencer.iso9283_spec import Iso9283Request, is_iso
from service.sequencer.plan import Plan, ResolvedPlan, resolve
from service.store import Store

log = logging.getLogger(__name__)


def _sweeps_from_store(rows: list[dict[str, Any]]) -> dict[str, Sweep]:
    return {r["sweep"]: Sweep(r["sweep"], np.radians(np.array(r["joints_deg"])), np.array(r["xyz_mm"])) for r in rows}


class JobRunner:
    """Claims this cell's queued jobs one at a time and runs them on the cell's devices.

    What becomes of a job's data is left to a subclass (:class:`service.app.jobs.CellRunner`)."""

    def __init__(
        self,
        store: Store,
        cell: Cell,
        data_dir: Path,
        device_timeout_s: float = 5.0,
        metrics: Any = None,
        publisher: Any = None,
        tail: EventTail | None = None,
        notifier: Notifier | None = None,
    ) -> None:
        self.store, self.cell, self.data_dir = store, cell, Path(data_dir)
        self.device_timeout_s = device_timeout_s
        self.metrics = metrics
        self.publisher = publisher
        self._pending: tuple[str, dict[str, bool]] | None = None  # a claimed job still being planned
        # Cancels the store accepted ("cancelling") for jobs this runner does not hold yet: a claim
        # committed in its thread whose job has not reached ``_run``. Touched on the runner's loop.
        self._early: set[str] = set()
        self.notifier = notifier or Notifier()  # wakes event-stream readers on the loop it was made on
        self.tail = tail or EventTail()  # the running job's committed events, for event-stream readers
        self.current: tuple[str, Engine] | None = None
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self._claiming = False
        self.interrupted_at_start: list[str] = []

    async def start(self) -> None:
        self.interrupted_at_start = await asyncio.to_thread(self.store.mark_interrupted, self.cell.name)
        if self.interrupted_at_start:
            log.warning("jobs interrupted by the last shutdown: %s (resume them by hand)", self.interrupted_at_start)
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.create_task(self._run_loop(), name=f"cell-runner-{self.cell.name}")

    @property
    def closing(self) -> bool:
        return self._closing

    def wake(self) -> None:
        """Look for queued jobs now (safe from any thread)."""
        soon_on(self._loop, self._wake.set)

    async def shutdown(self) -> None:
        """Stop claiming; a running job is cancelled (the robot stops) and left interrupted.
        May be awaited from any loop: the work is done on the runner's."""
        self._closing = True
        self.notifier.notify_all()  # event streams notice and end
        await await_on(self._loop, self._cancel_task())

    async def _cancel_task(self) -> None:
        task = self._task
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    async def _run_loop(self) -> None:
        while not self._closing:
            self._claiming = True  # a claim committed in the thread is not held here until it returns
            try:
                job = await asyncio.to_thread(self.store.claim_next, self.cell.name)
            finally:
                self._claiming = False  # and ``_run`` holds a claimed job from its first step
            if job is None:
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), 1.0)
                except TimeoutError:
                    pass
                continue
            try:
                await self._run(job)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - a job's failure must not stop the cell
                if isinstance(exc, PlanningFailed):
                    log.warning("job %s: %s", job["id"], exc)
                    error = str(exc)
                else:
                    log.exception("job %s failed outside the engine", job["id"])
                    error = f"{type(exc).__name__}: {exc}"
                eid = await asyncio.to_thread(self.store.set_state, job["id"], "failed", error, error)
                self.notifier.notify(job["id"])
                if self.publisher is not None:
                    self.publisher.emit(job["id"], "state", {"state": "failed", "reason": error}, eid)

    def _resolve(self, job: dict[str, Any]) -> ResolvedPlan | Any:
        if is_iso(job["plan"]):  # an ISO 9283 test: its own plan and engine (:meth:`_run_iso`)
            return self.plan_iso(Iso9283Request.model_validate(job["plan"]))
        plan = Plan.model_validate(job["plan"])
        stored = self.store.job_tasks(job["id"])
        if stored:
            return ResolvedPlan(plan, plan.model(), tasks_from_json(stored), {})
        if plan.kind == "check" and plan.configurations_deg is None:
            plan = self.plan_check(plan)
        start = None
        resolved = resolve(plan, self.cell.tracker_at_mm, start)
        self.store.set_tasks(job["id"], tasks_to_json(resolved.tasks))
        return resolved

    async def _run(self, job: dict[str, Any]) -> None:
        job_id = job["id"]
        cancelled = job_id in self._early or job["state"] == "cancelling"
        self._early.discard(job_id)
        requests = {"cancel": cancelled, "pause": False}
        # From here until the engine exists, pause and cancel are taken as requests (the plan
        # resolves, the store is read): no moment in which this runner holds the job and refuses.
        self._pending = (job_id, requests)
        watch = asyncio.create_task(self._watch_store(job_id, requests))
        try:
            await self._run_claimed(job, requests)
        finally:
            watch.cancel()
            self._pending = None
            self._early.discard(job_id)

    async def _watch_store(self, job_id: str, requests: dict[str, bool], period_s: float = 0.5) -> None:
        """A cancel stored by another instance (the API of another process on the same database)
        reaches this runner's engine within ``period_s``."""
        while True:
            await asyncio.sleep(period_s)
            if await asyncio.to_thread(self.store.job_state, job_id) == "cancelling":
                self._cancel_held(job_id)

    async def _run_claimed(self, job: dict[str, Any], requests: dict[str, bool]) -> None:
        job_id = job["id"]
        resolving = asyncio.ensure_future(in_background(self._resolve, job))
        while not resolving.done() and not requests["cancel"]:
            await asyncio.wait({resolving}, timeout=0.05)
        if requests["cancel"]:  # cancelled while planning: the plan is abandoned (its thread ends by itself)
            resolving.add_done_callback(lambda f: f.cancelled() or f.exception())  # never "not retrieved"
            await asyncio.to_thread(self.store.set_state, job_id, "cancelled", reason="cancelled while planning")
            self.notifier.notify(job_id)
            return
        try:
            resolved = resolving.result()
        except Exception as exc:
            raise PlanningFailed(planning_failure(exc)) from exc
        if not isinstance(resolved, ResolvedPlan):
            await self._run_iso(job_id, resolved, requests)
            return
        completed = _sweeps_from_store(await asyncio.to_thread(self.store.completed_sweeps, job_id))
        passes = await asyncio.to_thread(self.store.last_passes, job_id)
        self.tail.begin(job_id, await asyncio.to_thread(self.store.last_event_id, job_id))
        sink = StoreSink(self.store, job_id, self.notifier, self.metrics, self.publisher, self.tail)

        async def save(cal: Calibration) -> None:
            await in_background(self.save_result, job_id, cal)

        async def save_check(sweeps: dict[str, list[Sweep]]) -> None:
            await in_background(self.save_check, job_id, resolved.plan, sweeps)

        check = resolved.plan.kind == "check"

        engine = Engine(
            self.cell.robot,
            self.cell.tracker,
            resolved,
            sink,
            sleep=self.cell.sleep,
            device_timeout_s=self.device_timeout_s,
            completed=completed,
            on_calibrated=save,
            on_measured=save_check if check else None,
            identify=not check,
            passes=passes,
        )
        await self._drive(job_id, engine, sink, requests)

    async def _drive(self, job_id: str, engine: Engine, sink: StoreSink, requests: dict[str, bool]) -> None:
        """Hold the job with its engine (pause and cancel go to it) while the engine runs."""
        engine.state = JobState.RUNNING  # claimed as running in the store
        sink.engine = engine
        self.current = (job_id, engine)
        self._pending = None
        if requests["cancel"]:
            engine.cancel()
        elif requests["pause"]:
            engine.pause()
        try:
            await engine.run()
        finally:
            self.current = None
            self.tail.end(job_id)
            self.notifier.notify(job_id)

    async def _run_iso(self, job_id: str, iso: Any, requests: dict[str, bool]) -> None:
        """An ISO 9283 test (``iso.plan``: an :class:`IsoPlan`), its events in the store like a calibration's, its
        report analysed and stored by the hooks before the job reports success. Not resumed after a crash: an
        interrupted test is measured again (its cycles are one sample)."""
        self.tail.begin(job_id, await asyncio.to_thread(self.store.last_event_id, job_id))
        sink = StoreSink(self.store, job_id, self.notifier, self.metrics, self.publisher, self.tail)

        async def save(report: dict[str, Any]) -> None:
            await in_background(self.save_iso, job_id, iso, report)

        sim = getattr(self.cell, "sim", None)
        engine = IsoEngine(
            self.cell.robot,
            self.cell.tracker,
            iso.plan,
            sink,
            sleep=self.cell.sleep,
            device_timeout_s=self.device_timeout_s,
            analyse=lambda raw: self.analyse_iso(iso, raw),
            on_report=save,
            **({} if sim is None else {"clock": lambda: sim.clock.now_s}),  # simulated seconds
        )
        await self._drive(job_id, engine, sink, requests)

    # -- what is done with a job's data (the application's use cases: :mod:`service.app.jobs`) ---------
    def plan_check(self, plan: Plan) -> Plan:
        """A check job's plan with its configurations chosen (the plan names none)."""
        raise NotImplementedError("this runner runs no check jobs")

    def save_result(self, job_id: str, cal: Calibration) -> None:
        """Store a calibration job's result (called in a worker thread)."""
        raise NotImplementedError

    def save_check(self, job_id: str, plan: Plan, sweeps: dict[str, list[Sweep]]) -> None:
        """Assess and store a check job's measured sweeps (called in a worker thread)."""
        raise NotImplementedError

    def plan_iso(self, req: Iso9283Request) -> Any:
        """An ISO 9283 request resolved on the cell: an object whose ``plan`` is the :class:`IsoPlan`."""
        raise NotImplementedError("this runner runs no ISO 9283 tests")

    def analyse_iso(self, iso: Any, raw: list[RawVisit]) -> dict[str, Any]:
        """The report of an ISO 9283 test from its raw visits (called in a worker thread)."""
        raise NotImplementedError

    def save_iso(self, job_id: str, iso: Any, report: dict[str, Any]) -> None:
        """Store an ISO 9283 test's report (called in a worker thread)."""
        raise NotImplementedError

    # -- control from the API ----------------------------------------------------------------
    @property
    def current_job(self) -> str | None:
        """The id of the job whose engine runs now, if any."""
        return self.current[0] if self.current is not None else None

    @property
    def holds_a_job(self) -> bool:
        """Whether a job is claimed here (running, or still being planned)."""
        return self.current is not None or self._pending is not None

    def engine_for(self, job_id: str) -> Engine | None:
        return self.current[1] if self.current is not None and self.current[0] == job_id else None

    def handles(self, job_id: str) -> bool:
        """Whether this runner holds the job (running, or claimed and still being planned)."""
        return self.engine_for(job_id) is not None or (self._pending is not None and self._pending[0] == job_id)

    async def control(self, job_id: str, action: str) -> tuple[bool, bool, str | None]:
        """:meth:`request`, from any loop (the API's): it is done on the runner's. A job that a claim
        in flight may be taking is asked again once the claim has returned (seconds, at most)."""
        deadline = time.monotonic() + CLAIM_WAIT_S
        while True:
            # whether a claim is in flight, read on the runner's loop in the same step as the request:
            # read afterwards, from this loop, a claim that returned meanwhile looked like no claim
            held, done, why, claiming = await call_on(
                self._loop, lambda: (*self.request(job_id, action), self._claiming)
            )
            if held or not claiming or time.monotonic() > deadline:
                return held, done, why
            await asyncio.sleep(0.005)

    def request(self, job_id: str, action: str) -> tuple[bool, bool, str | None]:
        """Pause, resume or cancel a job this runner holds; call on the runner's loop.
        Returns (held, done, why not): ``held`` False means this runner does not hold the job."""
        engine = self.engine_for(job_id)
        if engine is not None:
            done = {"pause": engine.pause, "resume": engine.resume, "cancel": engine.cancel}[action]()
            return True, done, None if done else engine.refused
        if self._pending is None or self._pending[0] != job_id:
            return False, False, None
        requests = self._pending[1]
        if requests["cancel"]:
            return True, action == "cancel", None if action == "cancel" else "it is cancelling"
        if action == "cancel":
            requests["cancel"] = True
            self.store.set_state(job_id, "cancelling", reason="cancelled by request", only_from=ACTIVE)
        elif action == "pause":
            if requests["pause"]:
                return True, False, "it is pausing already"
            requests["pause"] = True
            self.store.set_state(job_id, "pausing", reason="paused by request (while planning)", only_from=ACTIVE)
        else:
            if not requests["pause"]:
                return True, False, "it is not paused"
            requests["pause"] = False
            self.store.set_state(job_id, "running", reason="resumed by request (while planning)", only_from=ACTIVE)
        self.notifier.notify(job_id)
        return True, True, None

    def _cancel_held(self, job_id: str) -> None:
        """The store holds a cancel of ``job_id`` (state "cancelling"): make it so here (on the
        runner's loop). A job not reached by ``_run`` yet is remembered for it."""
        engine = self.engine_for(job_id)
        if engine is not None:
            if engine.state != JobState.CANCELLING:
                engine.cancel()
        elif self._pending is not None and self._pending[0] == job_id:
            self._pending[1]["cancel"] = True
        else:
            self._early.add(job_id)
            while len(self._early) > 1024:  # jobs cancelled on another cell's instance never come here
                self._early.pop()

    async def cancel(self, job_id: str, reason: str) -> tuple[str | None, str | None]:
        """Cancel a job from the API (any loop): (state after, None), or (None, why not).

        A cancel of a job that has not ended always wins. This runner's engine takes it if it
        holds the job; otherwise the store decides atomically against the claim (queued or
        interrupted: cancelled; claimed meanwhile: cancelling, and the runner that holds or is
        about to hold it stops it before its next motion)."""
        held, done, why = await self.control(job_id, "cancel")
        if held:
            return ("cancelling", None) if done else (None, why)
        state = await asyncio.to_thread(self.store.request_cancel, job_id, reason)
        if state is None:
            return None, "it has ended"
        if state == "cancelling":
            await call_on(self._loop, lambda: self._cancel_held(job_id))
        self.notifier.notify(job_id)
        return state, None


ACTIVE = ("running", "pausing", "paused")
CLAIM_WAIT_S = 5.0  # a control waits this long at most for a claim in flight to return


class PlanningFailed(Exception):
    """A claimed job's plan could not be resolved into sweeps (the reason is readable)."""


def planning_failure(exc: Exception) -> str:
    """A readable reason for a plan that did not resolve: the input error's own words, or what
    failed without a traceback's vocabulary."""
    from metrology.errors import InputError

    if isinstance(exc, InputError):
        return f"the plan cannot be measured: {exc}"
    return f"planning the configurations failed ({type(exc).__name__}: {exc})"
