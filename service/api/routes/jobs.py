"""Measuring jobs: queue, list, inspect, control, their data, and a live event stream."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse

from metrology import planning
from metrology.robot import check_joints, model_to_dict
from service.api.deps import Admin, Ctx, Operator, Reader
from service.api.problems import Problem
from service.api.schemas import (
    AuditEntry,
    AuditPage,
    JobOut,
    JobPage,
    PointOut,
    PointPage,
    PoseList,
    PoseOut,
    Progress,
    ReportIndex,
    ResultOut,
)
from service.jobs import JobRequest
from service.sequencer.engine import TERMINAL, JobState
from service.store import IdempotencyConflict

router = APIRouter(prefix="/v1", tags=["jobs"])


def job_out(job: dict[str, Any]) -> JobOut:
    p = job.get("progress") or {}
    total = int(p.get("total") or len(job["plan"].get("configurations_deg") or []) or 0)
    point = None
    if p.get("point") is not None:
        point = {"index": int(p["point"]), "total": int(p.get("points_per_sweep") or 0)}
    eta = p.get("eta_s")
    progress = Progress(
        configuration={"index": int(p.get("done") or 0), "total": total},
        point=point,
        sweep=p.get("sweep"),
        eta_s=eta if eta is not None and math.isfinite(eta) else None,
    )
    return JobOut(progress=progress, **{k: job[k] for k in JobOut.model_fields if k != "progress"})


def _job(ctx: Ctx, job_id: str) -> dict[str, Any]:
    job = ctx.store.get_job(job_id)
    if job is None:
        raise Problem(404, f"no job {job_id!r}")
    return job


def _check_targets(ctx: Ctx, req: JobRequest) -> None:
    """Explicit targets against the cell's joint limits (never the request's), sweep included."""
    model = ctx.cell.model
    spec = req.sweep.spec()
    for name, conf in (("configurations", req.configurations), ("validation", req.validation)):
        if conf is None or conf.joints_deg is None:
            continue
        q = np.radians(np.array(conf.joints_deg, dtype=float))
        if q.ndim != 2 or q.shape[1] != model.n_joints:
            raise Problem(422, f"{name}.joints_deg: each row needs {model.n_joints} joint angles")
        check_joints(model, planning.sweep_joints(q, spec).reshape(-1, model.n_joints), f"{name}.joints_deg")


@router.post("/jobs", response_model=JobOut, status_code=202, responses={409: {}, 422: {}})
def create_job(
    req: JobRequest,
    ctx: Ctx,
    who: Operator,
    idempotency_key: str | None = Header(None, alias="Idempotency-Key", max_length=200),
) -> JobOut:
    """Queue a measuring job on this cell. The same Idempotency-Key and body give the same job."""
    if req.robot != ctx.cell.model.name:
        raise Problem(409, f"this cell's robot is {ctx.cell.model.name!r}, not {req.robot!r}")
    _check_targets(ctx, req)
    plan = req.plan(model_to_dict(ctx.cell.model))
    try:
        job, created = ctx.store.create_job(
            ctx.cell.name, req.robot, plan.model_dump(mode="json"), who, req.body_hash(), idempotency_key
        )
    except IdempotencyConflict as exc:
        raise Problem(422, str(exc), "Idempotency key reused") from None
    if created:
        ctx.store.audit(who, "create", job["id"], {"idempotency_key": idempotency_key})
        ctx.runner.wake()
    return job_out(job)


@router.get("/jobs", response_model=JobPage)
def list_jobs(
    ctx: Ctx,
    _: Reader,
    state: JobState | None = Query(None),
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0),
) -> JobPage:
    """Jobs, newest first, optionally of one state."""
    items, total = ctx.store.list_jobs(state=state.value if state else None, limit=limit, offset=offset)
    return JobPage(items=[job_out(j) for j in items], total=total, limit=limit, offset=offset)


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: str, ctx: Ctx, _: Reader) -> JobOut:
    """State, progress (configuration and point out of their totals, ETA) and timestamps."""
    return job_out(_job(ctx, job_id))


def _control(ctx: Ctx, job_id: str, who: str, action: str) -> JobOut:
    job = _job(ctx, job_id)
    engine = ctx.runner.engine_for(job_id)
    ok = False
    if engine is not None:
        ok = {"pause": engine.pause, "resume": engine.resume, "cancel": engine.cancel}[action]()
    elif action == "cancel" and job["state"] == "queued":
        ok = ctx.store.set_state(job_id, "cancelled", reason=f"cancelled by {who}", only_from=["queued"]) is not None
    elif action == "resume" and job["state"] == "interrupted":
        ok = ctx.store.requeue_interrupted(job_id)
        ctx.runner.wake()
    if not ok:
        where = (
            ""
            if engine is not None or job["state"] in {s.value for s in TERMINAL} or job["state"] == "queued"
            else " (it runs on another instance)"
        )
        raise Problem(409, f"cannot {action} a job that is {job['state']}{where}")
    ctx.store.audit(who, action, job_id, {"from_state": job["state"]})
    ctx.runner.notifier.notify(job_id)
    return job_out(_job(ctx, job_id))


@router.post("/jobs/{job_id}/pause", response_model=JobOut, responses={409: {}})
def pause(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Pause at the next step boundary (the robot is stopped there)."""
    return _control(ctx, job_id, who, "pause")


@router.post("/jobs/{job_id}/resume", response_model=JobOut, responses={409: {}})
def resume(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Resume a paused job, or requeue an interrupted one from its first unfinished configuration."""
    return _control(ctx, job_id, who, "resume")


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses={409: {}})
def cancel(job_id: str, ctx: Ctx, who: Operator) -> JobOut:
    """Stop the robot and end the job."""
    return _control(ctx, job_id, who, "cancel")


@router.get("/jobs/{job_id}/points", response_model=PointPage)
def points(
    job_id: str, ctx: Ctx, _: Reader, limit: int = Query(500, ge=1, le=5000), offset: int = Query(0, ge=0)
) -> PointPage:
    """Raw points as measured (every pass, including rejected ones), oldest first."""
    _job(ctx, job_id)
    items, total = ctx.store.points(job_id, limit, offset)
    return PointPage(items=[PointOut(**p) for p in items], total=total, limit=limit, offset=offset)


@router.get("/jobs/{job_id}/poses", response_model=PoseList)
def poses(job_id: str, ctx: Ctx, _: Reader) -> PoseList:
    """Fitted {E} poses with their quality figures."""
    _job(ctx, job_id)
    return PoseList(items=[PoseOut(**p) for p in ctx.store.poses(job_id)])


@router.get("/jobs/{job_id}/result", response_model=ResultOut, responses={404: {}})
def result(job_id: str, ctx: Ctx, _: Reader) -> ResultOut:
    """The calibrated model and the ``arcpose.report/1`` document."""
    _job(ctx, job_id)
    r = ctx.store.result(job_id)
    if r is None:
        raise Problem(404, f"job {job_id!r} has no result (yet)")
    return ResultOut(job_id=job_id, model_id=r["model_id"], model=r["report"]["model"], report=r["report"]["report"])


def _report_dir(ctx: Ctx, job_id: str) -> Path:
    return (Path(ctx.settings.data_dir) / "jobs" / job_id).resolve()


@router.get("/jobs/{job_id}/report", response_model=ReportIndex)
def report(job_id: str, ctx: Ctx, _: Reader) -> ReportIndex:
    """The files of the job's report folder: report.json, the calibrated model, plots."""
    _job(ctx, job_id)
    folder = _report_dir(ctx, job_id)
    if not folder.is_dir():
        raise Problem(404, f"job {job_id!r} has no report (yet)")
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    return ReportIndex(job_id=job_id, files=files)


@router.get(
    "/jobs/{job_id}/report/{path:path}",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}, "application/json": {}}}},
)
def report_file(job_id: str, path: str, ctx: Ctx, _: Reader) -> FileResponse:
    """One file of the report folder (e.g. ``report.json``, ``plots/position_abs_validation.png``)."""
    _job(ctx, job_id)
    folder = _report_dir(ctx, job_id)
    target = (folder / path).resolve()
    if folder not in target.parents or not target.is_file():
        raise Problem(404, f"no report file {path!r}")
    return FileResponse(target)


def _sse(event: dict[str, Any]) -> str:
    return f"id: {event['id']}\nevent: {event['kind']}\ndata: {json.dumps(event['data'], allow_nan=False)}\n\n"


@router.get(
    "/jobs/{job_id}/events", response_class=StreamingResponse, responses={200: {"content": {"text/event-stream": {}}}}
)
async def events(
    job_id: str,
    request: Request,
    ctx: Ctx,
    _: Reader,
    last_event_id: int | None = Header(None, alias="Last-Event-ID", ge=0),
    after: int | None = Query(None, ge=0, description="replay events after this id"),
):
    """Server-Sent Events: state changes, points, poses and progress. Each event's id is the store's;
    reconnecting with ``Last-Event-ID`` replays what was missed. Ends when the job is over."""
    await run_in_threadpool(_job, ctx, job_id)
    start = last_event_id if last_event_id is not None else (after or 0)

    async def stream():
        last = start
        idle = 0.0
        while True:
            batch = await run_in_threadpool(ctx.store.events, job_id, last, 500)
            for ev in batch:
                yield _sse(ev)
                last = ev["id"]
            if batch:
                idle = 0.0
                continue
            job = await run_in_threadpool(ctx.store.get_job, job_id)
            if job is None or job["state"] in {s.value for s in TERMINAL}:
                final = await run_in_threadpool(ctx.store.events, job_id, last, 500)
                for ev in final:
                    yield _sse(ev)
                return
            if await request.is_disconnected():
                return
            await ctx.runner.notifier.wait(job_id, 1.0)
            idle += 1.0
            if idle >= 15.0:
                idle = 0.0
                yield ": keep-alive\n\n"

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


@router.get("/audit", response_model=AuditPage)
def audit(ctx: Ctx, _: Admin, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0)) -> AuditPage:
    """The append-only audit log of motion jobs: who created, paused, resumed or cancelled what."""
    return AuditPage(items=[AuditEntry(**a) for a in ctx.store.audit_log(limit, offset)])
