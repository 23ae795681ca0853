"""The engine of an ISO 9283 test: the sequencer's engine (its states, pause, cancel, stop paths, move path with
its joint-limit and NaN validation, and its measurement with the robot-still check) walking the test's visits
instead of calibration sweeps.

A protective stop pauses the run as in a calibration; the interrupted visit is made again from its approach
(and counted), since the approach is what the standard prescribes. A visit whose point is not measured after
the retries is left out of the analysis (the report counts it). Nothing is re-run after a crash.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.interfaces import Robot, Tracker
from metrology.robot import RobotModel
from service.background import in_background
from service.sequencer.engine import Engine
from service.sequencer.iso9283_plan import IsoPlan, Visit
from service.sequencer.plan import Plan, ResolvedPlan
from service.sequencer.sinks import Sink
from service.sequencer.states import Cancelled, JobState, Restart, SweepFailed
from service.sequencer.steps import Step


@dataclass
class RawVisit:
    """What one visit measured: read-back joints (m, n) deg and points (m, 3) mm in {S}; m = 1 in position mode."""

    visit: Visit
    joints_deg: np.ndarray
    xyz_mm: np.ndarray


@dataclass
class IsoRunResult:
    state: JobState
    raw: list[RawVisit]
    missed: list[str]
    report: dict[str, Any] | None
    error: str | None
    counters: dict[str, int] = field(default_factory=dict)
    robot_time_s: float | None = None  # simulated or wall seconds the measuring took


def _sequencer_plan(plan: IsoPlan) -> ResolvedPlan:
    """The sequencer settings the engine's move and measure paths read."""
    r = plan.request
    seq = Plan(
        robot=plan.model.name,
        configurations_deg=[],
        speed_deg_s=r.speed_deg_s,
        settle_s=r.settle_s,
        measure_retries=r.measure_retries,
    )
    return ResolvedPlan(seq, plan.model, [], {})


class IsoEngine(Engine):
    """Runs the visits of an :class:`IsoPlan`; ``analyse`` (in a thread) turns the raw visits into the report,
    ``on_report`` stores it before the run reports success. ``on_attained(visit)`` is called while the robot
    stands at each attained pose (the sim's truth is read there)."""

    def __init__(
        self,
        robot: Robot,
        tracker: Tracker,
        plan: IsoPlan,
        sink: Sink | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        device_timeout_s: float = 5.0,
        analyse: Callable[[list[RawVisit]], dict[str, Any]] | None = None,
        on_report: Callable[[dict[str, Any]], Awaitable[None]] | None = None,
        on_attained: Callable[[Visit], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(robot, tracker, _sequencer_plan(plan), sink, sleep, device_timeout_s, identify=False)
        self.iso = plan
        self.total = len(plan.visits)
        self.analyse = analyse
        self.on_report = on_report
        self.on_attained = on_attained
        self.clock = clock
        self.counters.update({"missed_visits": 0, "repeated_visits": 0})
        self._repeats: dict[str, int] = {}
        self.times = {"motion_s": 0.0, "settle_s": 0.0, "measure_s": 0.0}  # by the clock given

    @property
    def model(self) -> RobotModel:
        return self.iso.model

    def progress(self) -> dict[str, Any]:
        out = super().progress()
        out["points_per_sweep"] = self.iso.request.sweep.points if self.iso.request.mode == "full-pose" else 1
        return out

    async def run(self) -> IsoRunResult:  # type: ignore[override]
        raw: list[RawVisit] = []
        missed: list[str] = []
        t0 = self.clock()
        robot_time = None

        async def measure_and_analyse() -> dict[str, Any] | None:
            nonlocal robot_time
            report = None
            for visit in self.iso.visits:
                got = await self._run_visit(visit)
                if got is not None:
                    raw.append(got)
                else:
                    missed.append(visit.id)
                self.done += 1
                self._measured_here += 1
            robot_time = self.clock() - t0
            self.phase = "identifying" if self.analyse is not None else "storing"
            await self._stop_all()
            if self._cancel.is_set():
                raise Cancelled
            if self.analyse is not None:
                report = await in_background(self.analyse, raw)
                report.setdefault("counters", {}).update(self.counters)
                report["missed_visits"] = missed
                needed = sum(self.times.values())
                report["time"] = {
                    "robot_s": robot_time,
                    **self.times,
                    "robot_over_motion_settle_measure": robot_time / needed if needed > 0 else None,
                }
            if self._cancel.is_set():
                raise Cancelled
            self.phase = "storing"
            if report is not None and self.on_report is not None:
                await self.on_report(report)
            return report

        report, error = await self._run_guarded(measure_and_analyse, missed)
        return IsoRunResult(self.state, raw, missed, report, error, dict(self.counters), robot_time)

    async def _run_visit(self, visit: Visit) -> RawVisit | None:
        while True:
            try:
                return await self._visit(visit)
            except Restart:
                self.counters["repeated_visits"] += 1  # a protective stop: again from the approach
                self._repeats[visit.id] = self._repeats.get(visit.id, 0) + 1
            except SweepFailed as exc:
                self.counters["missed_visits"] += 1
                self.sink.emit("skipped", {"sweep": visit.id, "set": visit.kind, "reason": str(exc)})
                return None

    async def _timed(self, what: str, work: Awaitable[Any]) -> Any:
        t = self.clock()
        try:
            return await work
        finally:
            self.times[what] += self.clock() - t

    async def _step(self, step: Step) -> None:
        await self._gate(step)
        await self._timed("motion_s", self._move(step))

    async def _measure_mean(self, step: Step) -> tuple[tuple[float, ...], tuple[float, float, float]]:
        """The point as the mean of the request's ``samples`` readings, each through the sequencer's measurement
        (its robot-still check and retries), with the read-back joints' mean."""
        got = [await self._measure(step) for _ in range(self.iso.request.samples)]
        if len(got) == 1:
            return got[0]
        q = tuple(float(v) for v in np.mean([g[0] for g in got], axis=0))
        p = tuple(float(v) for v in np.mean([g[1] for g in got], axis=0))
        return q, p  # type: ignore[return-value]

    async def _visit(self, visit: Visit) -> RawVisit | None:
        if visit.approach_deg is not None:
            await self._step(Step("approach", visit.id, 0, visit.approach_deg))
        await self._step(Step("move", visit.id, 0, visit.target_deg))
        if not visit.measured:
            return None
        points = [visit.target_deg] if visit.sweep_deg is None else [tuple(map(float, r)) for r in visit.sweep_deg]
        joints, xyz = [], []
        for k, target in enumerate(points):
            if k:
                await self._step(Step("move", visit.id, k, target))
            step = Step("settle", visit.id, k, seconds=self.plan.settle_s)
            await self._gate(step)
            await self._timed("settle_s", self._sleep(step.seconds))
            step = Step("measure", visit.id, k)
            await self._gate(step)
            q, p = await self._timed("measure_s", self._measure_mean(step))
            if k == 0 and self.on_attained is not None:
                self.on_attained(visit)
            joints.append(q)
            xyz.append(p)
            self.counters["points"] += 1
            self.sink.emit(
                "point",
                {
                    "sweep": visit.id,
                    "set": visit.kind,
                    "point": k,
                    "pose": visit.pose,
                    "cycle": visit.cycle,
                    "pass": 1 + self._repeats.get(visit.id, 0),
                    "attempt": 0,
                    "joints_deg": list(q),
                    "xyz_mm": list(p),
                    **self._last_extras,
                },
            )
        if len(points) > 1:  # back to the attained pose before the next one
            await self._step(Step("move", visit.id, len(points), visit.target_deg))
        self.sink.emit("checkpoint", {"sweep": visit.id, "done": self.done + 1, "total": self.total})
        return RawVisit(visit, np.array(joints, dtype=float), np.array(xyz, dtype=float))
