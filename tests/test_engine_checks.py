"""The engine's own safety checks, each at its own layer: plans built by hand (not through
``resolve``, which refuses out-of-limit targets first) and a sim robot that drifts while the
tracker measures. Widening the engine's joint-limit check, or disabling its "robot moved while
measuring" check, fails these tests (the rest of the suite never reaches either check)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re

import numpy as np
import pytest

from metrology import planning
from metrology.robot import builtin_model
from metrology.sweep import SweepTolerances
from service.sequencer.engine import Engine, JobState
from service.sequencer.plan import Plan, ResolvedPlan, SweepTask
from service.sequencer.sinks import MemorySink
from sim.cell import make_sim_cell

MODEL = builtin_model("ha06")
LIMITS_DEG = np.degrees(MODEL.limits)


def _visible_start() -> list[float]:
    """A configuration whose default sweep the sim tracker sees (seeded)."""
    cell = make_sim_cell("ha06", seed=4, connected=True)
    view = planning.View(cell.tracker_position_mm(), math.radians(20.0))
    q = planning.candidates(MODEL, 1, planning.SweepSpec(), view, np.random.default_rng(4))
    return [round(v, 6) for v in np.degrees(q[0])]


START = _visible_start()


class Recorder:
    """Wraps the robot's move call before the driver's own check: every target the engine lets
    through is recorded, even one the driver would refuse."""

    def __init__(self, robot) -> None:
        self.targets: list[tuple[float, ...]] = []
        self._move = robot.move_joints
        robot.move_joints = self.move

    async def move(self, target_deg, speed_deg_s, timeout_s):
        self.targets.append(tuple(target_deg))
        return await self._move(target_deg, speed_deg_s, timeout_s)


def _engine(targets_deg: list[list[float]], cell=None, **plan):
    cell = cell or make_sim_cell("ha06", seed=4, connected=True)
    p = Plan(configurations_deg=[targets_deg[0]], settle_s=0.0, retry_delay_s=0.0, **plan)
    task = SweepTask("calibration", "Q1-001", np.array(targets_deg, dtype=float))
    resolved = ResolvedPlan(p, MODEL, [task], {})  # by hand: resolve() would refuse first
    sink = MemorySink()
    return Engine(cell.robot, cell.tracker, resolved, sink, sleep=cell.clock.spend, identify=False), cell, sink


@pytest.mark.parametrize("joint", range(6))
@pytest.mark.parametrize("side", [0, 1])
def test_the_engine_refuses_a_target_just_past_a_limit_before_the_driver_sees_it(joint: int, side: int) -> None:
    bad = list(START)
    edge = LIMITS_DEG[joint][side]
    bad[joint] = edge + (0.5 if side else -0.5)  # half a degree past the limit
    eng, cell, sink = _engine([START, bad, START])
    recorder = Recorder(cell.robot)
    res = asyncio.run(eng.run())
    assert res.state == JobState.FAILED
    assert "outside its limits" in res.error and f"joint {joint + 1}" in res.error, res.error
    assert recorder.targets == [tuple(START)]  # the first point moved; the bad one never reached the robot
    assert cell.robot.move_count == 1


@pytest.mark.parametrize("joint", range(6))
def test_the_engine_lets_a_target_just_inside_a_limit_through(joint: int) -> None:
    near = list(START)
    near[joint] = LIMITS_DEG[joint][1] - 0.01
    eng, cell, sink = _engine([START, near])
    recorder = Recorder(cell.robot)
    asyncio.run(eng.run())
    # It reaches the robot (the tracker may not see it, and the sweep is tried again: no matter).
    assert recorder.targets[1] == pytest.approx(tuple(near))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_the_engine_refuses_non_finite_targets(bad: float) -> None:
    target = list(START)
    target[2] = bad
    eng, cell, sink = _engine([START, target])
    recorder = Recorder(cell.robot)
    res = asyncio.run(eng.run())
    assert res.state == JobState.FAILED and recorder.targets == [tuple(START)]


class Drift:
    """Makes the robot read back ``delta_deg`` on joint 2 on the read that follows each of the
    tracker's first ``times`` measurements: the robot moved while the tracker measured."""

    def __init__(self, cell, delta_deg: float, times: int) -> None:
        self.delta, self.left, self.armed = delta_deg, times, False
        robot, tracker = cell.robot, cell.tracker
        self._joints, self._measure = robot.joints, tracker.measure
        robot.joints, tracker.measure = self.joints, self.measure

    async def measure(self, timeout_s):
        m = await self._measure(timeout_s)
        if self.left > 0:
            self.left -= 1
            self.armed = True
        return m

    async def joints(self, timeout_s):
        q = list(await self._joints(timeout_s))
        if self.armed:
            self.armed = False
            q[1] += self.delta
        return tuple(q)


def _sweep(points: int = 4) -> list[list[float]]:
    return [[*START[:5], START[5] + 20.0 * k] for k in range(points)]


def test_a_point_measured_while_the_robot_moved_is_rejected_and_measured_again() -> None:
    eng, cell, sink = _engine(_sweep(), measure_retries=3)
    Drift(cell, delta_deg=10 * SweepTolerances.still_deg, times=2)
    res = asyncio.run(eng.run())
    assert res.state == JobState.SUCCEEDED, res.error
    rejected = [d for k, d in sink.events if k == "rejected_point"]
    assert [(d["sweep"], d["point"]) for d in rejected] == [("Q1-001", 0)] * 2, rejected
    assert all(re.fullmatch(r"robot moved 0\.\d{4} deg while measuring", d["reason"]) for d in rejected)
    assert res.counters["rejected_points"] == 2
    points = [d for k, d in sink.events if k == "point"]
    assert len(points) == 4
    # The recorded joints are the still reading, not the drifted one.
    assert all(abs(p["joints_deg"][1] - START[1]) < SweepTolerances.still_deg for p in points)


def test_a_robot_that_keeps_moving_while_measuring_fails_the_point_and_the_sweep_is_never_recorded() -> None:
    eng, cell, sink = _engine(_sweep(), measure_retries=2, sweep_retries=0)
    Drift(cell, delta_deg=10 * SweepTolerances.still_deg, times=10_000)
    res = asyncio.run(eng.run())
    assert not [d for k, d in sink.events if k == "point"]
    assert not [d for k, d in sink.events if k == "pose"]
    assert res.skipped == ["Q1-001"]
    assert sum(1 for k, _ in sink.events if k == "rejected_point") == 3  # 1 + measure_retries
    assert res.counters["rejected_points"] == 3
    said = " ".join(str(d) for _, d in sink.events)
    assert re.search(r"point 0 not measured after 3 tries \(robot moved 0\.\d{4} deg while measuring\)", said), said


def test_a_drift_within_the_tolerance_is_not_a_motion() -> None:
    eng, cell, sink = _engine(_sweep())
    Drift(cell, delta_deg=0.5 * SweepTolerances.still_deg, times=10_000)
    res = asyncio.run(eng.run())
    assert res.state == JobState.SUCCEEDED
    assert not [d for k, d in sink.events if k == "rejected_point"]


# -- the control paths, at the engine's own layer -------------------------------------------------


def _states(sink: MemorySink) -> list[tuple[str, str | None]]:
    return [(d["state"], d["reason"]) for k, d in sink.events if k == "state"]


def test_pause_resume_and_cancel_answer_and_refuse_with_the_reason() -> None:
    eng, cell, sink = _engine([START, START])
    assert eng.resume() is False and eng.refused == "it is queued, not paused"
    assert eng.pause() is True and eng.state == JobState.PAUSING
    assert eng.resume() is True and eng.state == JobState.RUNNING
    eng.phase = "identifying"
    assert eng.pause() is False
    assert eng.refused == "it is identifying, past its last motion (nothing moves); cancel it or wait"
    for phase, why in (
        ("storing", "its result is being stored (the robot no longer moves)"),
        ("ending", "it is ending (the robot is stopped)"),
    ):
        eng.phase = phase
        assert eng.cancel() is False and eng.refused == why and eng.state == JobState.RUNNING
    eng.phase = "measuring"
    assert eng.cancel() is True and eng.state == JobState.CANCELLING
    assert eng.cancel() is True  # asked again: acknowledged, and no second state change
    assert _states(sink) == [("pausing", None), ("running", None), ("cancelling", None)]
    eng.state = JobState.SUCCEEDED
    for control in (eng.pause, eng.cancel):
        assert control() is False
    assert eng.refused == "it has ended (succeeded)"
    eng.pause()
    assert eng.refused == "it is succeeded"


def test_a_resume_before_the_pause_took_effect_withdraws_it() -> None:
    eng, cell, sink = _engine([START, START])
    eng.pause()
    eng.resume()
    res = asyncio.run(asyncio.wait_for(eng.run(), 60))
    assert res.state == JobState.SUCCEEDED, res.error
    assert "paused" not in [s for s, _ in _states(sink)]


def test_a_pause_at_a_step_boundary_says_why_and_resumes() -> None:
    steps = []
    eng, cell, sink = _engine([START, START, START])

    def hook(step) -> None:
        steps.append((step, eng.current))
        if len(steps) == 2:
            eng.pause()

    eng.step_hook = hook

    async def scenario():
        run = asyncio.ensure_future(eng.run())
        for _ in range(2000):
            if eng.state == JobState.PAUSED:
                break
            await asyncio.sleep(0.001)
        assert eng.state == JobState.PAUSED
        eng.resume()
        return await asyncio.wait_for(run, 60)

    res = asyncio.run(scenario())
    assert res.state == JobState.SUCCEEDED, res.error
    assert ("paused", "paused by request") in _states(sink)
    assert all(current is step for step, current in steps)  # the step being announced is the current one


class _Stops:
    """A device to stop: records the timeout it was given, or fails."""

    def __init__(self, fail: bool = False) -> None:
        self.fail, self.timeouts = fail, []

    async def stop(self, timeout_s: float) -> None:
        self.timeouts.append(timeout_s)
        if self.fail:
            raise RuntimeError("stop refused")


class Brake(_Stops):
    pass


def test_stop_all_stops_every_device_with_its_timeout_and_reports_a_failure(caplog) -> None:
    cell = make_sim_cell("ha06", seed=4, connected=True)
    p = Plan(configurations_deg=[START], settle_s=0.0, retry_delay_s=0.0)
    resolved = ResolvedPlan(p, MODEL, [SweepTask("calibration", "Q1-001", np.array([START, START]))], {})
    failing, other = Brake(fail=True), _Stops()
    sink = MemorySink()
    eng = Engine(cell.robot, cell.tracker, resolved, sink, device_timeout_s=2.5, also_stop=(failing, other))
    asyncio.run(eng._stop_all())
    assert failing.timeouts == [2.5] and other.timeouts == [2.5]  # the failure spared none of the rest
    failed = [d for k, d in sink.events if k == "stop_failed"]
    assert failed == [{"device": "Brake", "error": "RuntimeError: stop refused"}]
    logged = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert logged == ["stop of Brake failed: stop refused"]


def test_a_beam_break_is_counted_and_reported_exactly_then_measured_again() -> None:
    eng, cell, sink = _engine([START, START, START])
    cell.tracker.inject_beam_break(2)  # the second point's first try
    cell.tracker.inject_beam_break(3)  # and its second
    res = asyncio.run(eng.run())
    assert res.state == JobState.SUCCEEDED, res.error
    assert res.counters["beam_breaks"] == 2 and res.counters["rejected_points"] == 0
    assert [d for k, d in sink.events if k == "beam_break"] == [
        {"sweep": "Q1-001", "point": 1, "attempt": 0, "error": "BeamBroken: beam broken at call 2"},
        {"sweep": "Q1-001", "point": 1, "attempt": 1, "error": "BeamBroken: beam broken at call 3"},
    ]


async def _until(pred, what: str, limit_s: float = 20.0) -> None:
    """Yield to the engine until ``pred()`` holds (a real-time bound: the sim's clock is simulated)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + limit_s
    while not pred():
        assert loop.time() < end, f"timed out waiting for {what}"
        await asyncio.sleep(0.001)


def test_each_protective_stop_pauses_with_its_reason_is_counted_and_restarts_the_sweep_on_resume() -> None:
    eng, cell, sink = _engine(_sweep(3))
    cell.robot.inject_protective_stop(2)  # the second move: the sweep's second point
    cell.robot.inject_protective_stop(5)  # after the restart (point 0 is move 3, point 1 move 4): point 2

    async def run() -> object:
        task = asyncio.ensure_future(eng.run())
        for n, move in enumerate((2, 5), start=1):
            await _until(lambda: eng.state == JobState.PAUSED, f"the pause after protective stop {n}")
            assert eng.reason == f"protective stop: protective stop during move {move}"
            assert eng.counters["protective_stops"] == n
            cell.robot.reset_protective_stop()
            assert eng.resume()
        return await task

    res = asyncio.run(run())
    assert res.state == JobState.SUCCEEDED, res.error
    assert res.counters["protective_stops"] == 2
    assert [d for k, d in sink.events if k == "protective_stop"] == [
        {"sweep": "Q1-001", "point": 1, "error": "protective stop during move 2"},
        {"sweep": "Q1-001", "point": 2, "error": "protective stop during move 5"},
    ]
    # The sweep starts again from its approach each time: its first point is measured in each pass.
    points = [(d["point"], d["pass"]) for k, d in sink.events if k == "point"]
    assert points == [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)], points


class NonFinite:
    """Makes the tracker's next ``times`` measurements NaN in x."""

    def __init__(self, cell, times: int) -> None:
        self.left = times
        self._measure = cell.tracker.measure
        cell.tracker.measure = self.measure

    async def measure(self, timeout_s):
        m = await self._measure(timeout_s)
        if self.left > 0:
            self.left -= 1
            m = dataclasses.replace(m, xyz_mm=(math.nan, *m.xyz_mm[1:]))
        return m


def test_a_non_finite_measurement_is_rejected_by_name_and_fails_the_point_after_the_retries() -> None:
    eng, cell, sink = _engine(_sweep(3), measure_retries=1, sweep_retries=0)
    NonFinite(cell, times=2)  # both tries of the first point
    res = asyncio.run(eng.run())
    assert res.skipped == ["Q1-001"]
    assert [d for k, d in sink.events if k == "rejected_point"] == [
        {"sweep": "Q1-001", "point": 0, "reason": "non-finite measurement"}
    ] * 2
    assert res.counters["rejected_points"] == 2
    said = [d["reason"] for k, d in sink.events if k == "skipped"]
    assert said and "point 0 not measured after 2 tries (non-finite measurement)" in said[0], said


def test_each_point_carries_what_the_instrument_said_besides_its_position() -> None:
    eng, cell, sink = _engine(_sweep(3))
    res = asyncio.run(eng.run())
    assert res.state == JobState.SUCCEEDED, res.error
    points = [d for k, d in sink.events if k == "point"]
    assert len(points) == 3
    for p in points:
        assert p["sigma_mm"] > 0 and math.isfinite(p["sigma_mm"]), p
