"""Running an ISO 9283 test on a robot and a tracker: the plan on the model that gives the targets, the engine,
the analysis; and, for the sim, a quick calibration to take the tracker-to-base relation and the calibrated
model from."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from drivers.interfaces import Robot, Tracker
from metrology.calibration import Calibration
from metrology.errors import InputError
from metrology.robot import RobotModel
from service.app.iso9283 import Frame, analyse, calibration_frame
from service.sequencer.iso9283_engine import IsoEngine, IsoRunResult
from service.sequencer.iso9283_plan import IsoPlan, Visit, resolve
from service.sequencer.iso9283_spec import Iso9283Request
from service.sequencer.sinks import Sink


def base_covariance(cal_identification: Any) -> np.ndarray | None:
    """The 6x6 covariance of the base (x, y, z, roll, pitch, yaw; mm, rad) of an identification, when all six
    were identified."""
    idx = list(np.asarray(cal_identification.index))
    if not all(k in idx for k in range(6)):
        return None
    pick = [idx.index(k) for k in range(6)]
    return np.asarray(cal_identification.covariance)[np.ix_(pick, pick)]


def target_model(req: Iso9283Request, controller: RobotModel, calibrated: RobotModel | None) -> RobotModel:
    """The model whose inverse kinematics gives the joint targets: the controller's (as delivered) or the
    calibrated one (after calibration)."""
    if req.targets == "calibrated":
        if calibrated is None:
            raise InputError("targets", "'calibrated' needs a stored calibrated model (model_id)")
        return calibrated
    return controller


def frame_of(req: Iso9283Request, calibrated: RobotModel | None, base_cov: np.ndarray | None) -> Frame | None:
    """The tracker-to-base relation: the calibration's (None for an alignment, made from the run itself).

    After calibration (``targets: calibrated``) the commanded poses are in the calibrated model's own base frame,
    the one this relation is: AP is the attained pose against the model's in {S}, mapped by that same frame, and
    the frame's error against the arm's mechanical base cancels; so its covariance does not enter U. As delivered,
    the poses are in the controller's frame, which the calibrated base estimates: its covariance does."""
    if req.frame == "alignment":
        return None
    if calibrated is None:
        raise InputError("frame", "'calibration' needs a stored calibrated model (model_id); or use 'alignment'")
    if req.targets == "calibrated":
        f = calibration_frame(calibrated, None)
        return dataclasses.replace(f, info={**f.info, "covariance": "none: the commanded poses are in this frame"})
    return calibration_frame(calibrated, base_cov)


def plan_test(
    req: Iso9283Request,
    controller: RobotModel,
    calibrated: RobotModel | None,
    tracker_at_mm: tuple[float, float, float] | None,
) -> IsoPlan:
    """Resolve the test, every target validated (nothing moves yet)."""
    if calibrated is not None and tracker_at_mm is None and req.tracker_at_mm is None:
        from metrology.export import base_transform
        from metrology.frames import invert

        tracker_at_mm = tuple(float(v) for v in invert(base_transform(calibrated))[:3, 3])
    return resolve(req, target_model(req, controller, calibrated), tracker_at_mm)


async def run_test(
    robot: Robot,
    tracker: Tracker,
    plan: IsoPlan,
    frame: Frame | None,
    *,
    sink: Sink | None = None,
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    clock: Callable[[], float] = time.monotonic,
    on_attained: Callable[[Visit], None] | None = None,
    on_report: Callable[[dict[str, Any]], Awaitable[None]] | None = None,
    device_timeout_s: float = 5.0,
) -> tuple[IsoEngine, IsoRunResult]:
    engine = IsoEngine(
        robot,
        tracker,
        plan,
        sink,
        sleep=sleep,
        device_timeout_s=device_timeout_s,
        analyse=lambda raw: analyse(plan, raw, frame),
        on_report=on_report,
        on_attained=on_attained,
        clock=clock,
    )
    return engine, await engine.run()


async def calibrate_cell(
    robot: Robot,
    tracker: Tracker,
    model: RobotModel,
    tracker_at_mm,
    *,
    count: int = 30,
    seed: int = 0,
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    extra_deg: np.ndarray | None = None,
) -> Calibration:
    """A calibration of the cell (``count`` planned configurations, 8 for validation) by the sequencer.
    ``extra_deg`` (m, n): configurations measured for the calibration besides the planned ones (the test cube's,
    :func:`cube_configurations`), validated as any plan's."""
    from metrology.robot import model_to_dict
    from service.sequencer.engine import Engine, JobState
    from service.sequencer.plan import AutoPlan, Plan
    from service.sequencer.plan import resolve as resolve_plan

    plan = Plan(
        robot=model_to_dict(model),
        auto=AutoPlan(count=count, validation_count=8, seed=seed, tracker_at_mm=tuple(tracker_at_mm)),
    )
    resolved = resolve_plan(plan)
    if extra_deg is not None and len(extra_deg):
        cal = [t.targets_deg[0].tolist() for t in resolved.tasks if t.set == "calibration"]
        val = [t.targets_deg[0].tolist() for t in resolved.tasks if t.set == "validation"]
        both = Plan(
            robot=model_to_dict(model),
            configurations_deg=cal + np.asarray(extra_deg, dtype=float).tolist(),
            validation_deg=val,
        )
        resolved = resolve_plan(both)
    result = await Engine(robot, tracker, resolved, sleep=sleep).run()
    if result.state != JobState.SUCCEEDED or result.calibration is None:
        raise RuntimeError(f"the calibration failed: {result.error}")
    return result.calibration


def cube_configurations(model: RobotModel, tracker_at_mm, seed: int = 0, **request: Any) -> np.ndarray:
    """The joints (13, n) deg of the test cube's P1..P5 and its eight corners on ``model`` (the request's cube,
    ``auto`` by default, and its orientation), to calibrate where the test will measure."""
    req = Iso9283Request(**{**request, "frame": "alignment", "cycles": 2, "seed": seed, "vap": {"enabled": False}})
    plan = resolve(req, model, tracker_at_mm)
    return np.array([v.target_deg for v in plan.visits if v.kind == "align"], dtype=float)
