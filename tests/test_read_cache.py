"""The running job's kept answers (service/api/read_cache.py): never older than the job's last
event, a write through the API, or MAX_AGE_S; and through the API, a job's routes answer what the
store holds."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest
from conftest_api import small_job, wait_engine, wait_for
from fastapi import FastAPI

from service.api.read_cache import ReadCache, WriteFence
from service.runner.events import EventTail

pytestmark = pytest.mark.anyio


class Builds:
    """A build function that counts its calls and answers the current value."""

    def __init__(self) -> None:
        self.calls, self.value = 0, b"0"

    def __call__(self) -> bytes:
        self.calls += 1
        return self.value


async def test_kept_until_the_next_event_of_the_job():
    cache, tail, build = ReadCache(), EventTail(), Builds()
    tail.begin("j", 10)
    assert (await cache.answer(tail, "j", "k", build)).body == b"0"
    build.value = b"1"  # the store changed, but no event yet: the kept answer is served
    assert (await cache.answer(tail, "j", "k", build)).body == b"0" and build.calls == 1
    tail.add("j", {"id": 11, "kind": "point", "data": {}})
    assert (await cache.answer(tail, "j", "k", build)).body == b"1" and build.calls == 2
    tail.add("other", {"id": 12, "kind": "point", "data": {}})  # another job's event: not this one's
    assert (await cache.answer(tail, "j", "k", build)).body == b"1" and build.calls == 2


async def test_a_write_and_the_age_limit_end_a_kept_answer():
    cache, tail, build = ReadCache(), EventTail(), Builds()
    tail.begin("j", 0)
    await cache.answer(tail, "j", "k", build)
    cache.write_seen()
    await cache.answer(tail, "j", "k", build)
    assert build.calls == 2
    cache.MAX_AGE_S = 0.05
    await asyncio.sleep(0.06)
    await cache.answer(tail, "j", "k", build)
    assert build.calls == 3


async def test_a_job_not_running_here_is_never_kept():
    cache, tail, build = ReadCache(), EventTail(), Builds()
    for _ in range(3):
        await cache.answer(tail, "j", "k", build)
    tail.begin("j", 0)
    tail.end("j")
    await cache.answer(tail, "j", "k", build)
    assert build.calls == 4


def test_an_answer_read_across_a_write_is_not_kept():
    cache, tail = ReadCache(), EventTail()
    tail.begin("j", 0)
    version = cache.version(tail, "j")
    assert version is not None
    cache.write_seen()  # a write began while the answer was being read
    cache.put("k", version, b"old", time.monotonic())
    assert cache.get("k", version) is None and cache.get("k", cache.version(tail, "j")) is None


async def test_a_write_through_the_app_is_read_back_at_once():
    """WriteFence at its own layer: a POST that changes what a route shows, with no event of the
    job, is read back by the next GET."""
    cache, tail, build = ReadCache(), EventTail(), Builds()
    tail.begin("j", 0)
    app = FastAPI()

    @app.get("/value")
    async def read():
        return await cache.answer(tail, "j", "value", build)

    @app.post("/value")
    async def write(value: str):
        build.value = value.encode()
        return {}

    transport = httpx.ASGITransport(WriteFence(app, cache))
    async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
        assert (await client.get("/value")).content == b"0"
        assert (await client.get("/value")).content == b"0" and build.calls == 1  # kept
        await client.post("/value", params={"value": "7"})
        assert (await client.get("/value")).content == b"7"


async def test_a_running_job_reads_back_what_the_store_holds(api):
    """Through the app: while a job runs, its points page and job document follow the store; a
    pause written through the API is read back at once; once paused, every route answers exactly
    the store's state."""
    async with api() as (app, client):
        jid = (await client.post("/v1/jobs", json=small_job(settle_s=0.02))).json()["id"]
        await wait_engine(app, jid)
        store = app.state.ctx.store
        seen = []
        deadline = time.monotonic() + 30
        while len(set(seen)) < 3:  # the total moves on: no answer kept past the job's events
            seen.append((await client.get(f"/v1/jobs/{jid}/points", params={"limit": 1})).json()["total"])
            assert time.monotonic() < deadline, f"the points total stayed at {seen[-1]}"
            await asyncio.sleep(0.01)
        r = await client.post(f"/v1/jobs/{jid}/pause")
        assert r.status_code == 200, r.text
        assert (await client.get(f"/v1/jobs/{jid}")).json()["state"] in ("pausing", "paused")
        await wait_for(client, jid, states=("paused",))
        await asyncio.sleep(0.1)
        for _ in range(3):  # asked again and again: kept answers, equal to the store's
            job = (await client.get(f"/v1/jobs/{jid}")).json()
            assert job["state"] == "paused" and job["updated_at"] == store.get_job(jid, plan=False)["updated_at"]
            page = (await client.get(f"/v1/jobs/{jid}/points", params={"limit": 1})).json()
            assert page["total"] == store.points(jid, 1, 0)[1]
            assert (await client.get(f"/v1/jobs/{jid}/poses")).json()["items"] == store.poses(jid)
        await client.post(f"/v1/jobs/{jid}/cancel")
        await wait_for(client, jid)


def test_many_distinct_pages_stay_within_the_memory_budget():
    """A client asking for thousands of distinct pages (limit and offset are part of the key)
    cannot make the cache hold more than MAX_BYTES or MAX_ENTRIES."""
    cache, tail = ReadCache(), EventTail()
    tail.begin("j", 0)
    version = cache.version(tail, "j")
    page = b"x" * (cache.MAX_BYTES // 100)
    for k in range(2000):
        cache.put(f"points j 5000 {k}", version, page, time.monotonic())
        assert cache.kept_bytes <= cache.MAX_BYTES and len(cache._entries) <= cache.MAX_ENTRIES
    assert cache.get("points j 5000 1999", version) == page  # the newest is kept
    cache.put("huge", version, b"x" * cache.MAX_BYTES, time.monotonic())
    assert cache.get("huge", version) is None
