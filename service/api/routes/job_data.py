"""A job's data: raw points, fitted poses, its result and its report folder."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse, Response

from service.api.deps import Ctx, Reader
from service.api.encoded import encode
from service.api.problems import MAX_OFFSET, Problem, responses
from service.api.routes.jobs import stored_job
from service.api.schemas import (
    PointOut,
    PointPage,
    PoseList,
    PoseOut,
    ReportIndex,
    ResultOut,
)

router = APIRouter(prefix="/v1", tags=["jobs"])


@router.get("/jobs/{job_id}/points", response_model=PointPage, responses=responses(404))
async def points(
    job_id: str,
    ctx: Ctx,
    _: Reader,
    limit: int = Query(500, ge=1, le=5000),
    offset: int = Query(0, ge=0, le=MAX_OFFSET),
) -> Response:
    """Raw points as measured (every pass, including rejected ones), oldest first."""

    def build() -> bytes:
        items, total = ctx.store.points(job_id, limit, offset)
        if not total:
            stored_job(ctx, job_id, plan=False)  # a 404 for no such job (one query less for a job with points)
        return encode(PointPage(items=[PointOut(**p) for p in items], total=total, limit=limit, offset=offset))

    return await ctx.reads.answer(ctx.runner.tail, job_id, f"points {job_id} {limit} {offset}", build)


@router.get("/jobs/{job_id}/poses", response_model=PoseList, responses=responses(404))
async def poses(job_id: str, ctx: Ctx, _: Reader) -> Response:
    """Fitted {E} poses with their quality figures."""

    def build() -> bytes:
        items = ctx.store.poses(job_id)
        if not items:
            stored_job(ctx, job_id, plan=False)  # a 404 for no such job
        return encode(PoseList(items=[PoseOut(**p) for p in items]))

    return await ctx.reads.answer(ctx.runner.tail, job_id, f"poses {job_id}", build)


@router.get("/jobs/{job_id}/result", response_model=ResultOut, responses=responses(404))
def result(job_id: str, ctx: Ctx, _: Reader) -> ResultOut:
    """The calibrated model and the ``arcpose.report/1`` document."""
    stored_job(ctx, job_id, plan=False)
    r = ctx.store.result(job_id)
    if r is None:
        raise Problem(404, f"job {job_id!r} has no result (yet)")
    if "iso9283" in r["report"]:
        raise Problem(404, f"job {job_id!r} is an ISO 9283 test: its result is at /v1/jobs/{job_id}/iso9283")
    if "check" in r["report"]:
        stored = ctx.store.get_model(r["model_id"] or "")
        return ResultOut(
            job_id=job_id,
            model_id=r["model_id"],
            model=stored["model"] if stored else {},
            report={},
            check=r["report"]["check"],
        )
    return ResultOut(job_id=job_id, model_id=r["model_id"], model=r["report"]["model"], report=r["report"]["report"])


def _report_dir(ctx: Ctx, job_id: str) -> Path:
    return (Path(ctx.settings.data_dir) / "jobs" / job_id).resolve()


@router.get("/jobs/{job_id}/report", response_model=ReportIndex, responses=responses(404))
def report(job_id: str, ctx: Ctx, _: Reader) -> ReportIndex:
    """The files of the job's report folder: report.json, the calibrated model, plots."""
    stored_job(ctx, job_id, plan=False)
    folder = _report_dir(ctx, job_id)
    if not folder.is_dir():
        raise Problem(404, f"job {job_id!r} has no report (yet)")
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    return ReportIndex(job_id=job_id, files=files)


@router.get(
    "/jobs/{job_id}/report/{path:path}",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}, "application/json": {}}}, **responses(404)},
)
def report_file(job_id: str, path: str, ctx: Ctx, _: Reader) -> FileResponse:
    """One file of the report folder (e.g. ``report.json``, ``plots/position_abs_validation.png``)."""
    stored_job(ctx, job_id, plan=False)
    folder = _report_dir(ctx, job_id)
    if "\x00" in path or len(path) > 255:
        raise Problem(404, f"no report file {path[:100]!r}")
    target = (folder / path).resolve()
    if folder not in target.parents or not target.is_file():
        raise Problem(404, f"no report file {path!r}")
    return FileResponse(target)
