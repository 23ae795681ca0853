"""Measuring jobs: queue, list, inspect and control (their data: job_data; their events: job_events)."""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar

import numpy as np
from fastapi import APIRouter, Header, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import Discriminator, RootModel, Tag

from metrology import planning
from metrology.errors import InputError
from metrology.robot import check_joints, model_to_dict
from service.api.body import JsonBody, request_body
from service.api.deps import Ctx, Operator, Reader
from service.api.encoded import encode, encoded
from service.api.problems import MAX_OFFSET, Problem, responses
from service.api.schemas import (
    JobOut,
    JobPage,
    Progress,
)
from service.runner.request import JobRequest
from service.sequencer.engine import MIN_CALIBRATION_SWEEPS, TERMINAL, JobState
from service.sequencer.iso9283_spec import Iso9283Request
from service.sequencer.plan import check_approach
from service.store import IdempotencyConflict

router = APIRouter(prefix="/v1", tags=["jobs"])


def _body_kind(v: Any) -> str:
    kind = v.get("kind") if isinstance(v, dict) else getattr(v, "kind", None)
    return "iso9283" if kind == "iso9283" else "sequencer"


class JobBody(
    RootModel[
        Annotated[
            Annotated[JobRequest, Tag("sequencer")] | Annotated[Iso9283Request, Tag("iso9283")],
            Discriminator(_body_kind),
        ]
    ]
):
    """A calibration or a drift check (``kind`` calibration or check, the default calibration), or an ISO 9283
    pose test (``kind`` iso9283)."""

    LOC_TAGS: ClassVar[tuple[str, ...]] = ("sequencer", "iso9283")  # not part of an error's field path


def _planned_total(plan: dict[str, Any]) -> int:
    """Sweeps a plan will measure, before the runner has resolved it (calibration and validation)."""
    auto = plan.get("auto") or {}
    cal, val = plan.get("configurations_deg"), plan.get("validation_deg")
    n = len(cal) if cal is not None else int(auto.get("count") or 0)
    return n + (len(val) if val is not None else int(auto.get("validation_count") or 0))


def job_out(job: dict[str, Any]) -> JobOut:
    p = job.get("progress") or {}
    total = int(p.get("total") or _planned_total(job["plan"]))
    point = None
    if p.get("point") is not None:
        point = {"index": int(p["point"]), "total": int(p.get("points_per_sweep") or 0)}
    eta = p.get("eta_s")
    over = job["state"] in {s.value for s in TERMINAL}
    progress = Progress(
        configuration={"index": int(p.get("done") or 0), "total": total},
        point=point,
        sweep=p.get("sweep"),
        eta_s=eta if eta is not None and math.isfinite(eta) and not over else None,
    )
    return JobOut(progress=progress, **{k: job[k] for k in JobOut.model_fields if k != "progress"})


def stored_job(ctx: Ctx, job_id: str, plan: bool = True) -> dict[str, Any]:
    job = ctx.store.get_job(job_id, plan=plan)
    if job is None:
        raise Problem(404, f"no job {job_id!r}")
    return job


def _needs_plan(job: dict[str, Any]) -> bool:
    """Whether JobOut of a job read without its plan needs the plan after all: its progress has
    no total yet (the runner has not resolved it)."""
    return job["plan"] is None and not (job.get("progress") or {}).get("total")


def _check_plan(ctx: Ctx, req: JobRequest) -> None:
    """What the runner would otherwise find only while planning: a sweep that cannot fit in the
    last joint's range, planned configurations without a known tracker position, a check
    planning more configurations than a check takes."""
    model = ctx.cell.model
    lo, hi = np.degrees(model.limits[-1])
    span = (req.sweep.points - 1) * req.sweep.step_deg
    if span > hi - lo:
        raise InputError(
            "sweep",
            f"{req.sweep.points} points x {req.sweep.step_deg:g} deg turn the last joint {span:g} deg, "
            f"more than its range of {hi - lo:g} deg ({lo:g} to {hi:g})",
        )
    planned = [c.planned for c in (req.configurations, req.validation) if c is not None and c.planned is not None]
    if planned and req.kind != "check" and ctx.cell.tracker_at_mm is None:
        raise InputError(
            "configurations.planned", "this cell does not know where its tracker is (tracker.at_mm): list joints_deg"
        )
    if req.kind == "check" and req.configurations.planned is not None and req.configurations.planned.count > 200:
        raise InputError("configurations.planned.count", "a check plans at most 200 configurations")


def _check_targets(ctx: Ctx, req: JobRequest) -> None:
    """Explicit targets against the cell's joint limits (never the request's), each sweep included:
    the error names the configuration row whose own angles or sweep leave the limits."""
    model = ctx.cell.model
    n = model.n_joints
    spec = req.sweep.spec()
    for name, conf in (("configurations", req.configurations), ("validation", req.validation)):
        if conf is None or conf.joints_deg is None:
            continue
        field = f"{name}.joints_deg"
        for i, row in enumerate(conf.joints_deg):
            if len(row) != n:
                raise InputError(f"{field}[{i}]", f"needs {n} joint angles (the cell's {model.name}), got {len(row)}")
        q = np.radians(np.array(conf.joints_deg, dtype=float))
        check_joints(model, q, field)
        for i, sweep in enumerate(planning.sweep_joints(q, spec)):
            try:
                check_joints(model, sweep, "sweep")
            except InputError as exc:
                point = exc.where.removeprefix("sweep[").split("]")[0]
                raise InputError(
                    f"{field}[{i}]",
                    f"its sweep ({spec.points} x {req.sweep.step_deg:g} deg) reaches point {point} where {exc.message}",
                ) from None
        check_approach(model, q, req.sweep, field)


# The engine, the runner's wake-up and the SSE notifier are asyncio objects of the event loop:
# they are touched only from the loop (async routes), never from the threadpool that runs sync
# routes (an asyncio.Event set from another thread may never wake its waiter). Blocking store
# work goes to the threadpool.
@router.post(
    "/jobs", response_model=JobOut, status_code=202, responses=responses(409), openapi_extra=request_body(JobBody)
)
async def create_job(
    ctx: Ctx,
    who: Operator,
    body: Annotated[JobBody, JsonBody(JobBody)],
    idempotency_key: str | None = Header(None, alias="Idempotency-Key", min_length=1, max_length=200),
) -> JobOut:
    """Queue a measuring job on this cell. The same Idempotency-Key and body from the same caller
    on the same cell give the same job.

    Refused with 422 beyond what the schema says: targets (each sweep's points included) outside
    the cell's joint limits, a sweep longer than the last joint's range, fewer calibration sweeps
    than a calibration needs, a check without a stored model; for an ISO 9283 test, a pose, approach point or
    sweep outside the joint limits or the tracker's view (the pose named), a stored model it needs and lacks.
    409: another robot than the cell's."""
    req = body.root
    create = _create_iso_job if isinstance(req, Iso9283Request) else _create_job
    job, created = await run_in_threadpool(create, ctx, req, who, idempotency_key)
    if created:
        ctx.runner.wake()
        if ctx.publisher is not None:
            ctx.publisher.emit(job["id"], "state", {"state": "queued"})
    return job_out(job)


def _create_iso_job(
    ctx: Ctx, req: Iso9283Request, who: str, idempotency_key: str | None
) -> tuple[dict[str, Any], bool]:
    from service.app import iso9283_jobs

    if req.robot != ctx.cell.model.name:
        raise Problem(409, f"this cell's robot is {ctx.cell.model.name!r}, not {req.robot!r}")
    try:
        return iso9283_jobs.create_job(ctx.store, ctx.cell, req, who, idempotency_key)
    except IdempotencyConflict as exc:
        raise Problem(422, str(exc), "Idempotency key reused") from None


def _create_job(ctx: Ctx, req: JobRequest, who: str, idempotency_key: str | None) -> tuple[dict[str, Any], bool]:
    if req.robot != ctx.cell.model.name:  # (the name is not echoed: it reaches logs and headers)
        raise Problem(409, f"this cell's robot is {ctx.cell.model.name!r}, not {req.robot!r}")
    _check_plan(ctx, req)
    _check_targets(ctx, req)
    count = req.configurations.planned.count if req.configurations.planned else len(req.configurations.joints_deg)
    if req.kind == "check":
        if not req.model_id or ctx.store.get_model(req.model_id) is None:
            raise Problem(422, f"model_id: a check needs a stored model, {req.model_id!r} is none", where="model_id")
    elif count < MIN_CALIBRATION_SWEEPS:
        raise Problem(
            422,
            f"configurations: {count} calibration sweeps; a calibration needs at least {MIN_CALIBRATION_SWEEPS}",
            where="configurations",
        )
    plan = req.plan(model_to_dict(ctx.cell.model))
    try:
        job, created = ctx.store.create_job(
            ctx.cell.name, req.robot, plan.model_dump(mode="json"), who, req.body_hash(), idempotency_key
        )
    except IdempotencyConflict as exc:
        raise Problem(422, str(exc), "Idempotency key reused") from None
    if created:
        ctx.store.audit(who, "create", job["id"], {"idempotency_key": idempotency_key})
    return job, created


@router.get("/jobs", response_model=JobPage)
def list_jobs(
    ctx: Ctx,
    _: Reader,
    state: JobState | None = Query(None),
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0, le=MAX_OFFSET),
) -> Response:
    """Jobs, newest first, optionally of one state."""
    query = {"state": state.value if state else None, "limit": limit, "offset": offset}
    items, total = ctx.store.list_jobs(**query, plan=False)
    if any(_needs_plan(j) for j in items):  # queued jobs on the page: read it once more, with plans
        items, total = ctx.store.list_jobs(**query)
    return encoded(JobPage(items=[job_out(j) for j in items], total=total, limit=limit, offset=offset))


@router.get("/jobs/{job_id}", response_model=JobOut, responses=responses(404))
async def get_job(job_id: str, ctx: Ctx, _: Reader) -> Response:
    """State, progress (configuration and point out of their totals, ETA) and timestamps."""

    def build() -> bytes:
        job = stored_job(ctx, job_id, plan=False)
        return encode(job_out(stored_job(ctx, job_id) if _needs_plan(job) else job))

    return await ctx.reads.answer(ctx.runner.tail, job_id, f"job {job_id}", build)


async def _control(ctx: Ctx, job_id: str, who: str, action: str) -> JobOut:
    job = await run_in_threadpool(stored_job, ctx, job_id, False)
    if action == "cancel":
        state, why = await ctx.runner.cancel(job_id, f"cancelled by {who}")
        ok = state is not None
    else:
        held, ok, why = await ctx.runner.control(job_id, action)
        if not held:
            ok, why = await _control_unheld(ctx, job_id, action)
    if not ok:
        now = await run_in_threadpool(ctx.store.job_state, job_id) or job["state"]
        raise Problem(409, f"cannot {action} a job that is {now}" + (f": {why}" if why else ""))
    await run_in_threadpool(ctx.store.audit, who, action, job_id, {"from_state": job["state"]})
    ctx.runner.notifier.notify(job_id)
    out = await run_in_threadpool(stored_job, ctx, job_id, False)
    if ctx.publisher is not None and out["state"] in ("cancelled", "queued"):  # no engine told of it
        ctx.publisher.emit(job_id, "state", {"state": out["state"]})
    return job_out(await run_in_threadpool(stored_job, ctx, job_id) if _needs_plan(out) else out)


async def _control_unheld(ctx: Ctx, job_id: str, action: str) -> tuple[bool, str | None]:
    """Pause or resume of a job this cell's runner does not hold: only an interrupted job can be
    resumed (requeued); anything else is refused with the reason."""
    state = await run_in_threadpool(ctx.store.job_state, job_id)
    if action == "resume" and state == "interrupted":
        ok = await run_in_threadpool(ctx.store.requeue_interrupted, job_id)
        ctx.runner.wake()
        return ok, None if ok else "it changed meanwhile"
    if state == "queued":
        return False, f"it has not started (cancel it, or {action} it once it runs)"
    if state in {s.value for s in TERMINAL}:
        return False, "it has ended" if state != "interrupted" else "resume or cancel an interrupted job"
    cell = await run_in_threadpool(lambda: (ctx.store.get_job(job_id, plan=False) or {}).get("cell"))
    if cell != ctx.cell.name:
        return False, f"it runs on cell {cell!r}: {action} it through that cell's service"
    return False, "it is being started by the runner; try again"


@router.post("/jobs/{job_id}/pause", response_model=JobOut, responses=responses(404, 409))
async def pause(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Pause at the next step boundary (the robot is stopped there)."""
    return await _control(ctx, job_id, who, "pause")


@router.post("/jobs/{job_id}/resume", response_model=JobOut, responses=responses(404, 409))
async def resume(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Resume a paused job, or requeue an interrupted one from its first unfinished configuration."""
    return await _control(ctx, job_id, who, "resume")


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses=responses(404, 409))
async def cancel(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Stop the robot and end the job."""
    return await _control(ctx, job_id, who, "cancel")
