"""A job's live event stream (Server-Sent Events), served from the runner's tail while it runs."""

from __future__ import annotations

from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from service.api.deps import Ctx, Reader
from service.api.problems import responses
from service.api.routes.jobs import stored_job
from service.runner.events import sse_wire
from service.sequencer.engine import TERMINAL

router = APIRouter(prefix="/v1", tags=["jobs"])
MAX_EVENT_ID = 2**63 - 1  # event ids are the store's 64-bit integers


@router.get(
    "/jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, **responses(404)},
)
async def events(
    job_id: str,
    request: Request,
    ctx: Ctx,
    _: Reader,
    last_event_id: int | None = Header(None, alias="Last-Event-ID", ge=0, le=MAX_EVENT_ID),
    after: int | None = Query(None, ge=0, le=MAX_EVENT_ID, description="replay events after this id"),
):
    """Server-Sent Events: state changes, points, poses and progress. Each event's id is the store's;
    reconnecting with ``Last-Event-ID`` replays what was missed. Ends when the job is over."""
    await run_in_threadpool(stored_job, ctx, job_id, False)
    start = last_event_id if last_event_id is not None else (after or 0)

    async def stream():
        last = start
        idle = 0.0
        tail, notifier = ctx.runner.tail, ctx.runner.notifier
        while True:
            # A job running here is served from memory: each event was encoded once, as it came,
            # and what came since a reader's last wake-up is sent as one chunk. The store answers for the
            # rest: replay from far back, or a job that is not running here.
            live = tail.wire_after(job_id, last)
            if live is not None:
                chunk, last = live
            else:
                batch = await run_in_threadpool(ctx.store.events, job_id, last, 500)
                chunk = b"".join(sse_wire(ev) for ev in batch)
                last = batch[-1]["id"] if batch else last
            if chunk:
                idle = 0.0
                yield chunk
                continue
            if live is None or not tail.active(job_id):
                job = await run_in_threadpool(ctx.store.get_job, job_id)
                if job is None or job["state"] in {s.value for s in TERMINAL}:
                    final = await run_in_threadpool(ctx.store.events, job_id, last, 500)
                    if final:
                        yield b"".join(sse_wire(ev) for ev in final)
                    return
            if ctx.runner.closing:
                return  # the service is stopping
            if not await notifier.wait(job_id, 1.0):  # a quiet second: did the reader leave?
                if await request.is_disconnected():
                    return
                idle += 1.0
                if idle >= 15.0:
                    idle = 0.0
                    yield b": keep-alive\n\n"

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )
