"""Liveness, readiness, the cell and its robot models."""

from __future__ import annotations

import functools

from fastapi import APIRouter, Request, Response

from drivers.interfaces import RobotState, TrackerState
from metrology.robot import builtin_models, model_to_dict
from service.api.deps import Ctx, Reader
from service.api.encoded import encoded
from service.api.problems import Problem, problem_response, responses
from service.api.schemas import CellOut, DeviceOut, Health, Ready, RobotList, RobotSummary

router = APIRouter(prefix="/v1", tags=["cell"])


@router.get("/health", response_model=Health)
async def health() -> Health:
    """Liveness: the process answers. Needs no token."""
    return Health()


@router.get("/ready", response_model=Ready, responses=responses(503))
def ready(request: Request, ctx: Ctx, _: Reader):
    """Readiness: the database answers and both devices are connected and not faulted. When not
    ready, a 503 problem that names what is down and carries the same fields."""
    try:
        db = ctx.store.ping()
    except Exception:  # noqa: BLE001 - not ready is the answer
        db = False
    d = ctx.cell.describe()
    robot_ok = ctx.cell.robot.state in (RobotState.READY, RobotState.MOVING)
    tracker_ok = ctx.cell.tracker.state not in (TrackerState.DISCONNECTED, TrackerState.NOT_READY)
    body = Ready(
        ready=db and robot_ok and tracker_ok,
        database=db,
        robot=DeviceOut(**d["robot"]),
        tracker=DeviceOut(**d["tracker"]),
    )
    if body.ready:
        return body
    down = [name for name, ok in (("database", db), ("robot", robot_ok), ("tracker", tracker_ok)) if not ok]
    states = {"robot": d["robot"]["state"], "tracker": d["tracker"]["state"], "database": "unreachable"}
    detail = "not ready: " + ", ".join(f"{n} is {states[n]}" for n in down)
    if "worker" in d:  # the cell's worker process is not answering, or has ended
        detail += f" ({d['worker']})"
    return problem_response(request, 503, detail, **body.model_dump())


@router.get("/cell", response_model=CellOut)
async def cell(ctx: Ctx, _: Reader) -> Response:
    """The devices and their states, the robot model and the current job."""
    # on the event loop: the states are in memory (no thread hop)
    d = ctx.cell.describe()
    current = ctx.runner.current_job
    out = CellOut(
        name=d["name"],
        robot=DeviceOut(**d["robot"]),
        tracker=DeviceOut(**d["tracker"]),
        tracker_at_mm=d["tracker_at_mm"],
        model=model_to_dict(ctx.cell.model),
        current_job=current,
    )
    return encoded(out)


def _robots(ctx: Ctx) -> dict:
    models = dict(builtin_models())
    models[ctx.cell.model.name] = ctx.cell.model
    return models


@functools.cache
def _builtin_joints() -> tuple[tuple[str, int], ...]:
    """Each built-in model's name and joint count (they never change; building them takes a ms)."""
    return tuple((name, m.n_joints) for name, m in builtin_models().items())


@router.get("/robots", response_model=RobotList)
async def robots(ctx: Ctx, _: Reader) -> Response:
    """The built-in robot models and the cell's own."""
    own = ctx.cell.model
    joints = dict(_builtin_joints()) | {own.name: own.n_joints}
    return encoded(
        RobotList(items=[RobotSummary(name=k, joints=n, cell=k == own.name) for k, n in sorted(joints.items())])
    )


@router.get("/robots/{name}", response_model=dict, responses=responses(404))
def robot(name: str, ctx: Ctx, _: Reader) -> dict:
    """One robot model as an ``arcpose.robot/1`` document."""
    models = _robots(ctx)
    if name not in models:
        raise Problem(404, f"no robot model {name!r}")
    return model_to_dict(models[name])
