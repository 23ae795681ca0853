"""The engine: runs a resolved plan step by step on a robot and a tracker, with declared states.

Safety rules it keeps:

- Every motion target, the approach points included, is checked against the joint limits (and
  NaN/inf) before it reaches the driver; the driver checks again.
- Each sweep starts with its approach move (the plan's unidirectional approach, see
  :mod:`service.sequencer.plan`), also after a protective stop, since the sweep restarts from its
  first point.
- The robot is stopped on every exit path (success, failure, cancel); each device's stop is
  tried even if another's raises.
- A protective stop pauses the run; nothing moves again until ``resume()`` is called and the
  robot reports READY. The interrupted sweep is measured again from its first point.
- A point is recorded only if the tracker measured it and the robot did not move while it did;
  a sweep is used only if it passes the sweep checks (other joints still, last joint moving,
  plane/circle RMS and step angles within tolerance); otherwise it is measured again, up to
  ``sweep_retries`` times, and then skipped, never recorded as good.
- Nothing is re-run automatically after a crash: a run that died is ``interrupted`` and stays so.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, TypeVar

from drivers.interfaces import (
    DeviceError,
    Robot,
    RobotState,
    Tracker,
)
from metrology.calibration import MIN_CALIBRATION_SWEEPS, Calibration, calibrate
from metrology.errors import InputError
from metrology.sweep import Sweep
from service.background import in_background
from service.sequencer.measuring import SweepMeasuring
from service.sequencer.plan import ResolvedPlan, SweepTask
from service.sequencer.sinks import MemorySink, Sink
from service.sequencer.states import (
    TERMINAL,
    Cancelled,
    JobState,
    NotReadyError,
    Restart,
    RunResult,
    Stoppable,
    SweepFailed,
)
from service.sequencer.steps import Step

log = logging.getLogger(__name__)


T = TypeVar("T")


class Engine(SweepMeasuring):
    """Runs one resolved plan. ``sleep`` spends settle and retry time (default: real time)."""

    def __init__(
        self,
        robot: Robot,
        tracker: Tracker,
        resolved: ResolvedPlan,
        sink: Sink | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        device_timeout_s: float = 5.0,
        step_hook: Callable[[Step], None] | None = None,
        identify: bool = True,
        also_stop: Sequence[Stoppable] = (),
        completed: Mapping[str, Sweep] | None = None,
        on_calibrated: Callable[[Calibration], Awaitable[None]] | None = None,
        on_measured: Callable[[dict[str, list[Sweep]]], Awaitable[None]] | None = None,
        passes: Mapping[str, int] | None = None,
    ) -> None:
        self.robot, self.tracker, self.resolved = robot, tracker, resolved
        self.plan = resolved.plan
        self.sink: Sink = sink if sink is not None else MemorySink()
        self._sleep = sleep
        self.device_timeout_s = device_timeout_s
        self.step_hook = step_hook
        self.identify = identify
        self.stoppables: tuple[Stoppable, ...] = (robot, *also_stop)
        self.on_calibrated = on_calibrated  # stores the result before the run reports success
        self.on_measured = on_measured  # without identification: e.g. a drift check's assessment
        self.completed = dict(completed or {})  # sweeps measured by an earlier, interrupted run
        # The last pass of each sweep that an earlier run started: this run's passes count on from
        # there, so (sweep, pass) always names one measurement of a sweep, across restarts.
        self._passes: dict[str, int] = dict(passes or {})
        self._t0: float | None = None
        self._measured_here = 0
        self._last_extras: dict[str, float] = {}
        self.state = JobState.QUEUED
        self.reason: str | None = None
        self.current: Step | None = None
        self.done = 0
        self.total = len(resolved.tasks)
        self.counters = {
            "points": 0,
            "beam_breaks": 0,
            "rejected_points": 0,
            "rejected_sweeps": 0,
            "protective_stops": 0,
        }
        self._pause_requested = False
        # What the run is doing: "measuring" (the robot may move), "identifying" (nothing moves;
        # a cancel is honoured when the fit returns), "storing" (the result is being written),
        # "ending" (stopping the devices on the way to a terminal state).
        self.phase = "measuring"
        self.refused: str | None = None  # why the last pause, resume or cancel was refused
        self._resume = asyncio.Event()
        self._cancel = asyncio.Event()
        self._limits = resolved.model.limits

    # -- control -----------------------------------------------------------------------------
    def _refuse(self, why: str) -> bool:
        self.refused = why
        return False

    def pause(self) -> bool:
        """Ask the run to pause at the next step boundary. False (``refused`` says why) if it cannot
        pause now: not running, or past its last motion (identifying or storing the result)."""
        if self.state not in (JobState.RUNNING, JobState.QUEUED):
            return self._refuse(f"it is {self.state.value}")
        if self.phase != "measuring":
            return self._refuse(f"it is {self.phase}, past its last motion (nothing moves); cancel it or wait")
        self._pause_requested = True
        self._set(JobState.PAUSING)
        return True

    def resume(self) -> bool:
        """Continue a paused run (after a protective stop: once the robot is READY again)."""
        if self.state not in (JobState.PAUSED, JobState.PAUSING):
            return self._refuse(f"it is {self.state.value}, not paused")
        self._pause_requested = False
        self._resume.set()
        self._set(JobState.RUNNING)  # at once; the engine pauses again if the robot is not ready
        return True

    def cancel(self) -> bool:
        """Stop the robot and end the run as soon as possible: before its next motion, or, while
        identifying, when the fit returns (its result is then discarded). Refused once the run
        stores its result or has ended."""
        if self.state in TERMINAL:
            return self._refuse(f"it has ended ({self.state.value})")
        if self.phase == "storing":
            return self._refuse("its result is being stored (the robot no longer moves)")
        if self.phase == "ending":
            return self._refuse("it is ending (the robot is stopped)")
        self._cancel.set()
        if self.state != JobState.CANCELLING:
            self._set(JobState.CANCELLING)
        return True

    # -- running -----------------------------------------------------------------------------
    def _set(self, state: JobState, reason: str | None = None) -> None:
        self.state = state
        self.reason = reason
        self.sink.emit("state", {"state": state.value, "reason": reason, "done": self.done, "total": self.total})

    async def run(self) -> RunResult:
        sweeps: dict[str, list[Sweep]] = {"calibration": [], "validation": []}
        skipped: list[str] = []

        async def measure_and_identify() -> Calibration | None:
            calibration = None
            for task in self.resolved.tasks:
                if task.id in self.completed:
                    sweeps[task.set].append(self.completed[task.id])
                    self.done += 1
                    continue
                sweep = await self._run_task(task)
                self._measured_here += 1
                if sweep is None:
                    skipped.append(task.id)
                else:
                    sweeps[task.set].append(sweep)
                self.done += 1
            # Past the last motion (no await since the last step boundary): a pause has nothing
            # left to stop, and is refused from here on.
            self.phase = "identifying" if self.identify else "storing"
            await self._stop_all()
            if self._cancel.is_set():
                raise Cancelled
            if self.identify:
                # In a low-priority thread (service/background.py): identification takes seconds
                # (35.8 s in bench/load.py under load), and the loop goes on serving the stop path and the API.
                calibration = await in_background(self._identify, sweeps)
            if self._cancel.is_set():  # a cancel during identification: the result is discarded
                raise Cancelled
            self.phase = "storing"
            if calibration is not None and self.on_calibrated is not None:
                await self.on_calibrated(calibration)
            elif not self.identify and self.on_measured is not None:
                await self.on_measured(sweeps)
            return calibration

        calibration, error = await self._run_guarded(measure_and_identify, skipped)
        return RunResult(self.state, sweeps, skipped, calibration, error, dict(self.counters))

    async def _run_guarded(self, body: Callable[[], Awaitable[T]], skipped: list[str]) -> tuple[T | None, str | None]:
        """Run ``body`` (a job's motions and what follows them) under the job's outcome rules, for
        every kind of job: the robot is verified first and stopped on every way out; a cancel ends
        ``cancelled``, a device, input or sweep error ``failed``, the service's shutdown
        ``interrupted`` (re-raised, never re-run); the result event precedes the terminal state.
        Returns (what ``body`` returned or None, the error text or None); ``skipped`` goes into the
        result event as it stands when the job ends."""
        value: T | None = None
        error = None
        final, reason = JobState.SUCCEEDED, None
        if self.state == JobState.QUEUED:
            self._set(JobState.RUNNING)
        try:
            await self._verify_robot()
            self._t0 = time.monotonic()
            value = await body()
        except Cancelled:
            final, reason = JobState.CANCELLED, "cancelled by request"
        except (DeviceError, InputError, SweepFailed, ValueError) as exc:
            error = f"{type(exc).__name__}: {exc}"
            final, reason = JobState.FAILED, error
        except asyncio.CancelledError:
            # The task running us was cancelled: the service is shutting down mid-job. The robot
            # is stopped below; the job is left interrupted, for an operator to resume.
            error = "the service stopped during the job"
            final, reason = JobState.INTERRUPTED, error
            raise
        except BaseException as exc:
            error = f"{type(exc).__name__}: {exc}"
            final, reason = JobState.FAILED, error
            raise
        finally:
            self.phase = "ending"  # no motion from here: controls are refused, not left unhonoured
            await self._stop_all()
            # The result comes before the terminal state, so a stream that ends there has it.
            self.sink.emit(
                "result", {"state": final.value, "skipped": skipped, "error": error, "counters": self.counters}
            )
            self._set(final, reason)
        return value, error

    def _identify(self, sweeps: dict[str, list[Sweep]]) -> Calibration:
        cal = sweeps["calibration"]
        if len(cal) < MIN_CALIBRATION_SWEEPS:
            raise SweepFailed(
                f"only {len(cal)} usable calibration sweeps; at least {MIN_CALIBRATION_SWEEPS} are needed"
            )
        return calibrate(
            self.resolved.model,
            cal,
            sweeps["validation"] or None,
            mode=self.plan.identification,
            tolerances=self.plan.tolerances.tolerances(),
            joint_sigma=math.radians(self.plan.joint_noise_deg),
            model=self.plan.kinematic_model,
        )

    async def _stop_all(self) -> None:
        """Stop the robot and every other device given, each on its own: one failing (raising or
        timing out) does not spare the rest."""
        for dev in self.stoppables:
            try:
                await dev.stop(self.device_timeout_s)
            except Exception as exc:  # noqa: BLE001 - keep stopping the others
                log.error("stop of %s failed: %s", type(dev).__name__, exc)
                self.sink.emit("stop_failed", {"device": type(dev).__name__, "error": f"{type(exc).__name__}: {exc}"})

    async def _verify_robot(self) -> None:
        # A link lost since the last job is opened again (never a move: only the connection).
        for dev in (self.robot, self.tracker):
            if dev.state.value == "disconnected":
                await dev.connect(self.device_timeout_s)
        if self.robot.state in (RobotState.UNVERIFIED, RobotState.PROTECTIVE_STOP, RobotState.ESTOP):
            await self.robot.joints(self.device_timeout_s)  # reads back the position and the state
        if self.robot.state != RobotState.READY:
            raise NotReadyError(f"robot is {self.robot.state.value}, not ready")

    async def _gate(self, step: Step) -> None:
        """Step boundary: honour cancel and pause requests, then announce the step."""
        if self._cancel.is_set():
            raise Cancelled
        if self._pause_requested:
            await self._wait_paused("paused by request")
        self.current = step
        if self.step_hook is not None:
            self.step_hook(step)

    async def _wait_paused(self, reason: str) -> None:
        await self._stop_all()
        self._resume.clear()
        self._set(JobState.PAUSED, reason)
        while True:
            waiter = asyncio.ensure_future(self._resume.wait())
            canceller = asyncio.ensure_future(self._cancel.wait())
            await asyncio.wait({waiter, canceller}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            canceller.cancel()
            if self._cancel.is_set():
                raise Cancelled
            self._resume.clear()
            if self.robot.state != RobotState.READY:
                try:  # a read refreshes what drivers learn only by asking (a reset protective stop)
                    await self.robot.joints(self.device_timeout_s)
                except DeviceError as exc:
                    log.warning("reading the robot back after resume failed: %s", exc)
            if self.robot.state == RobotState.READY:
                break
            self._set(JobState.PAUSED, f"robot is {self.robot.state.value}: reset it, then resume")
        self._pause_requested = False
        if self.state != JobState.RUNNING:
            self._set(JobState.RUNNING)

    async def _run_task(self, task: SweepTask) -> Sweep | None:
        attempts = 0
        while True:
            try:
                return await self._measure_sweep(task, attempts)
            except Restart:
                continue  # a protective stop: not the sweep's fault, not counted
            except SweepFailed as exc:
                attempts += 1
                self.counters["rejected_sweeps"] += 1
                self.sink.emit("rejected", {"sweep": task.id, "set": task.set, "attempt": attempts, "reason": str(exc)})
                if attempts > self.plan.sweep_retries:
                    self.sink.emit("skipped", {"sweep": task.id, "set": task.set, "reason": str(exc)})
                    return None

    def progress(self) -> dict[str, Any]:
        """Sweeps done out of the total, the current sweep and point, and an ETA (s, wall time)."""
        step = self.current
        points = self.plan.sweep.points
        eta = None
        if self._t0 is not None and self._measured_here:
            per = (time.monotonic() - self._t0) / self._measured_here
            eta = per * (self.total - self.done)
        return {
            "done": self.done,
            "total": self.total,
            "sweep": step.sweep_id if step else None,
            "point": step.point if step else None,
            "points_per_sweep": points,
            "eta_s": eta,
        }
