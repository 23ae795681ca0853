"""The outside attack of issue 13, kept as a suite: each class of finding, with the status the
service must answer and the behaviour behind it.

- Motion safety and job control: create-then-cancel races (``N_RACES`` here, 2,000 under
  ``-m slow`` and in ``bench/attack.py``), pause/resume/cancel at each phase of a job (planning,
  moving and measuring, identifying), interrupted jobs cancellable, plans refused before 202.
- Unhandled errors: NUL in a report file name, deep nesting, event ids past 2^63 are 4xx.
- Resources: unknown fields refused by name, metric label sets bounded, a stalled body 408,
  no body read before authentication, stored string sizes.
- Isolation: idempotency keys per cell and caller, empty keys, Content-Disposition encoding,
  strict Host parsing, the docs behind the read scope with assets from the package, HEAD.
- Tokens: truncated, prefix and extended tokens are unknown tokens.
"""

from __future__ import annotations

import asyncio
import random
import socket
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import httpx
import pytest
from conftest_api import (
    ADMIN,
    OPERATE,
    READ,
    TOKENS,
    bearer,
    running_app,
    serve_in_subprocess,
    small_job,
    wait_engine,
    wait_for,
)
from prometheus_client.parser import text_string_to_metric_families
from test_durability import _configs

from service.sequencer.engine import Engine
from service.store import Store

pytestmark = pytest.mark.anyio
N_RACES = 30  # create-then-cancel races in the default suite (2,000 under -m slow)
CONFIGS = _configs(8)


def explicit_job(**extra: Any) -> dict[str, Any]:
    """A job with listed configurations: claimed and started at once (no planning)."""
    return {"robot": "ha06", "configurations": {"joints_deg": CONFIGS}, "sweep": {"points": 4}, "settle_s": 0, **extra}


def problem(r: httpx.Response, status: int, *says: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].split(";")[0] == "application/problem+json", r.headers
    body = r.json()
    for s in says:
        assert s in body["detail"], (s, body)
    return body


# -- motion safety and job control -------------------------------------------------------------
async def races(client: httpx.AsyncClient, n: int, seed: int = 0) -> list[dict[str, Any]]:
    """``n`` jobs, each cancelled 0-20 ms after its 202; the cancel's answer and the job's end."""
    rng = random.Random(seed)
    out = []
    for i in range(n):
        body = explicit_job() if i % 2 == 0 else small_job()  # started at once, or planned first
        r = await client.post("/v1/jobs", json=body)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        await asyncio.sleep(rng.uniform(0.0, 0.020))
        c = await client.post(f"/v1/jobs/{jid}/cancel")
        end = await wait_for(client, jid, timeout_s=60)
        out.append({"id": jid, "status": c.status_code, "answer": c.text, "state": end["state"]})
    return out


@pytest.mark.parametrize(
    "n", [pytest.param(N_RACES, id="short"), pytest.param(2000, marks=pytest.mark.slow, id="full")]
)
async def test_a_cancel_sent_right_after_create_always_wins(api, n: int) -> None:
    async with api(sim={"real_time_factor": 1.0}) as (app, client):
        robot = app.state.ctx.cell.robot
        results = await races(client, n)
        refused = [r for r in results if r["status"] != 200]
        assert not refused, refused[:3]
        assert {r["state"] for r in results} == {"cancelled"}, [r for r in results if r["state"] != "cancelled"][:3]
        moves = robot.move_count
    # The moves that happened were each the first of a job, cancelled within its first motion.
    assert moves <= n


async def _events(client: httpx.AsyncClient, jid: str) -> list[tuple[str, dict]]:
    r = await client.get(f"/v1/jobs/{jid}/events")
    out = []
    for block in r.text.split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line and not line.startswith(":"))
        if "event" in lines:
            import json

            out.append((lines["event"], json.loads(lines["data"])))
    return out


async def test_pause_while_planning_is_a_state_and_an_event_and_is_honoured(api) -> None:
    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        runner = app.state.ctx.runner
        resolve, planning, paused = runner._resolve, threading.Event(), threading.Event()

        def slow_resolve(job):  # the real planning, held until the pause is sent
            planning.set()
            paused.wait(30)
            return resolve(job)

        runner._resolve = slow_resolve
        jid = (await client.post("/v1/jobs", json=small_job())).json()["id"]
        await wait_for(client, jid, states=("running",))
        await asyncio.to_thread(planning.wait, 30)
        assert runner.engine_for(jid) is None  # still planning
        r = await client.post(f"/v1/jobs/{jid}/pause")
        paused.set()
        assert r.status_code == 200 and r.json()["state"] == "pausing", r.text
        await wait_for(client, jid, states=("paused",), timeout_s=120)
        assert app.state.ctx.cell.robot.move_count == 0  # paused before its first motion
        assert (await client.post(f"/v1/jobs/{jid}/cancel")).status_code == 200
        assert (await wait_for(client, jid))["state"] == "cancelled"
        states = [d["state"] for k, d in await _events(client, jid) if k == "state"]
        assert states[:3] == ["queued", "running", "pausing"] and states[-1] == "cancelled", states


async def test_a_pause_between_the_claims_commit_and_its_return_is_honoured(api) -> None:
    """The store says "running" as soon as the claim commits, before the runner's thread returns it:
    a pause in that window waits for the claim and is taken (it was refused with "try again")."""
    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        store = app.state.ctx.store
        claim = store.claim_next

        def slow_claim(cell: str):
            job = claim(cell)
            if job is not None:
                time.sleep(0.5)  # committed, not yet returned to the runner
            return job

        store.claim_next = slow_claim
        jid = (await client.post("/v1/jobs", json=small_job())).json()["id"]
        await wait_for(client, jid, states=("running",))
        r = await client.post(f"/v1/jobs/{jid}/pause")
        assert r.status_code == 200 and r.json()["state"] == "pausing", r.text
        await wait_for(client, jid, states=("paused",), timeout_s=120)
        assert app.state.ctx.cell.robot.move_count == 0
        assert (await client.post(f"/v1/jobs/{jid}/cancel")).status_code == 200
        assert (await wait_for(client, jid))["state"] == "cancelled"


async def test_pause_and_resume_while_moving_are_honoured(api) -> None:
    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        jid = (await client.post("/v1/jobs", json=explicit_job())).json()["id"]
        await wait_engine(app, jid)
        r = await client.post(f"/v1/jobs/{jid}/pause")
        assert r.status_code == 200 and r.json()["state"] == "pausing", r.text
        await wait_for(client, jid, states=("paused",))
        n = app.state.ctx.cell.robot.move_count
        await asyncio.sleep(0.3)
        assert app.state.ctx.cell.robot.move_count == n  # no motion while paused
        assert (await client.post(f"/v1/jobs/{jid}/resume")).status_code == 200
        await wait_for(client, jid, states=("running",))
        assert (await client.post(f"/v1/jobs/{jid}/cancel")).status_code == 200
        assert (await wait_for(client, jid))["state"] == "cancelled"


async def test_while_identifying_a_pause_is_refused_with_the_reason_and_a_cancel_is_honoured(api, monkeypatch) -> None:
    original = Engine._identify

    def slow(self, sweeps):
        time.sleep(1.0)  # a long identification (it runs in a worker thread)
        return original(self, sweeps)

    monkeypatch.setattr(Engine, "_identify", slow)
    async with api() as (app, client):
        jid = (await client.post("/v1/jobs", json=explicit_job(model="geometric"))).json()["id"]
        await wait_engine(app, jid)
        engine = app.state.ctx.runner.engine_for(jid)
        deadline = time.monotonic() + 60
        while engine.phase != "identifying":
            assert time.monotonic() < deadline, engine.phase
            await asyncio.sleep(0.01)
        problem(await client.post(f"/v1/jobs/{jid}/pause"), 409, "identifying")
        r = await client.post(f"/v1/jobs/{jid}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelling", r.text
        job = await wait_for(client, jid)
        assert job["state"] == "cancelled" and job["model_id"] is None
        problem(await client.get(f"/v1/jobs/{jid}/result"), 404)


async def test_an_interrupted_job_can_be_cancelled_without_moving(api_settings) -> None:
    settings = api_settings()
    store = Store(settings.database_url)
    job, _ = store.create_job(settings.cell, "ha06", {"configurations_deg": CONFIGS}, "test", "h")
    store.claim_next(settings.cell)  # it was running when the service died
    store.close()
    async with running_app(settings) as (app, client):
        assert (await client.get(f"/v1/jobs/{job['id']}")).json()["state"] == "interrupted"
        r = await client.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
        assert app.state.ctx.cell.robot.move_count == 0
        problem(await client.post(f"/v1/jobs/{job['id']}/resume"), 409, "cancelled")


@pytest.mark.parametrize(
    ("change", "where"),
    [
        ({"configurations": {"planned": {"count": 8, "seed": -1}}}, "seed"),
        ({"sweep": {"points": 72, "step_deg": 120}}, "sweep"),
        ({"sweep": {"points": 40, "step_deg": 20}}, "range"),
        ({"configurations": {"planned": {"count": 8, "pool": 30, "extra": 1}}}, "unknown field"),
        ({"kind": "check", "model_id": "x" * 37}, "model_id"),
    ],
)
async def test_plans_that_cannot_run_are_refused_before_202(client, app, change, where) -> None:
    problem(await client.post("/v1/jobs", json={**small_job(), **change}), 422, where)
    assert app.state.ctx.store.count_jobs() == 0


# -- unhandled errors: 4xx, never a 5xx ---------------------------------------------------------
async def test_hostile_values_are_4xx_problems(client, app) -> None:
    jid = (await client.post("/v1/jobs", json=explicit_job())).json()["id"]
    problem(await client.get(f"/v1/jobs/{jid}/report/a%00b"), 404)
    deep = '{"robot": "ha06", "configurations": {"planned": {"count": 8}}, "x": ' + "[" * 900 + "]" * 900 + "}"
    problem(await client.post("/v1/jobs", content=deep, headers={"content-type": "application/json"}), 422)
    problem(await client.post("/v1/fits", content=deep, headers={"content-type": "application/json"}), 422)
    for big in (2**63, 2**64 + 5):
        problem(await client.get(f"/v1/jobs/{jid}/events", headers={"Last-Event-ID": str(big)}), 422)
        problem(await client.get(f"/v1/jobs/{jid}/events", params={"after": big}), 422)
    await client.post(f"/v1/jobs/{jid}/cancel")
    await wait_for(client, jid)  # over: the stream below ends at once instead of with the job
    r = await client.get(f"/v1/jobs/{jid}/events", params={"after": 2**63 - 1}, timeout=30)
    assert r.status_code == 200
    problem(await client.post("/v1/jobs", content=b"{", headers={"content-type": "application/json"}), 422)
    problem(await client.post("/v1/jobs", content=b"robot=ha06", headers={"content-type": "text/plain"}), 415)


async def test_unknown_fields_are_refused_naming_them(client, app) -> None:
    r = await client.post("/v1/jobs", json={**small_job(), "colour": "red", "zz": [1] * 1000})
    problem(r, 422, "unknown fields colour, zz")
    assert app.state.ctx.store.count_jobs() == 0


async def test_stored_names_longer_than_their_column_or_with_control_characters_are_refused(client) -> None:
    doc = simdata_calibration_doc()
    for name, says in (("n" * 5000, "at most 64"), ("a\r\nSet-Cookie: x=1", "control characters")):
        robot = {**doc["robot"], "name": name}
        problem(await client.post("/v1/calibrations", json={**doc, "robot": robot}), 422, says)


def simdata_calibration_doc() -> dict[str, Any]:
    """An arcpose.sweeps/1 document of 10 sweeps simulated by tests/simdata.py, with the inline
    robot model they were simulated with."""
    import numpy as np

    import simdata

    truth = simdata.ha06()
    rng = np.random.default_rng(3)
    doc = simdata.sweeps_document(truth, simdata.configurations(rng, 10), rng, prefix="Q1", sigma_mm=0.005)
    return {**doc, "robot": truth.model_dict("ha06")}


# -- resources ----------------------------------------------------------------------------------
async def test_metric_label_sets_stay_bounded_under_invented_methods_paths_and_statuses(client) -> None:
    rng = random.Random(1)
    for i in range(300):
        method = "".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ") for _ in range(8))
        await client.request(method, f"/v1/nope-{i}?q={i}", headers={f"x-{i}": str(i)})
        await client.get(f"/v1/invented/{i}/{rng.random()}")
    text = (await client.get("/metrics")).text
    for family in text_string_to_metric_families(text):
        labels = {tuple(sorted(s.labels.items())) for s in family.samples if not s.name.endswith(("_bucket",))}
        assert len(labels) <= 50, (family.name, len(labels))


def _raw(url: str, data: bytes, wait_s: float = 5.0) -> tuple[bytes, float]:
    """Send ``data`` on a raw socket to ``url``'s server; its first answer and how long it took."""
    host, port = url.removeprefix("http://").split(":")
    t0 = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=wait_s) as s:
        s.sendall(data)
        answer = b""
        try:
            while b"\r\n\r\n" not in answer:
                chunk = s.recv(4096)
                if not chunk:
                    break
                answer += chunk
        except TimeoutError:
            pass
    return answer, time.monotonic() - t0


def test_a_stalled_body_is_a_408_within_the_read_timeout(live_server) -> None:
    with live_server(body_timeout_s=0.5) as url:
        head = (
            b"POST /v1/fits HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: 1000\r\n\r\n"
        )
        answer, took = _raw(url, head + b'{"format": ')
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert took < 3.0, took


def test_no_body_is_read_before_the_token_is_checked(live_server) -> None:
    with live_server(tokens=TOKENS) as url:
        # 16 MiB declared, none of it sent: the 401 comes at once, without waiting for the body.
        head = (
            b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: 16000000\r\n\r\n"
        )
        answer, took = _raw(url, head)
        assert answer.startswith(b"HTTP/1.1 401"), answer[:200]
        assert took < 2.0
        answer, _ = _raw(url, head.replace(b"\r\n\r\n", f"\r\nAuthorization: Bearer {READ}x\r\n\r\n".encode()))
        assert answer.startswith(b"HTTP/1.1 401"), answer[:200]


def test_large_bodies_are_read_two_at_a_time_while_small_requests_pass(live_server) -> None:
    """Two stalled 2 MiB bodies hold both large-body slots: a third large body waits unread until
    the read timeout frees one (408), while health and small bodies answer at once."""
    size = 2 << 20
    head = b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"
    with live_server(body_timeout_s=1.5) as url:
        host, port = url.removeprefix("http://").split(":")
        body = b'{"robot": "ha06", "x": "' + b"y" * (size - 26) + b'"}'
        answer, took = _raw(url, head % len(body) + body, wait_s=10)  # the parser process is started
        assert answer.startswith(b"HTTP/1.1 422"), answer[:200]
        stalled = [socket.create_connection((host, int(port)), timeout=10) for _ in range(2)]
        try:
            for s in stalled:
                s.sendall(head % size + b'{"robot": ')
            t_stalled = time.monotonic()
            time.sleep(0.3)  # both are being read (and stall)
            t0 = time.monotonic()
            with httpx.Client(base_url=url, timeout=10) as c:
                small = c.get("/v1/health")
                small_s = time.monotonic() - t0
                answer, took = _raw(url, head % len(body) + body, wait_s=10)
            assert small.status_code == 200 and small_s < 1.0, small_s
            assert answer.startswith(b"HTTP/1.1 422"), answer[:200]
            # it waited for a slot: the stalled bodies' 408, 1.5 s after their last byte (however long the
            # health request took on a loaded machine)
            waited = time.monotonic() - t_stalled
            assert waited > 1.2, (waited, took)
            for s in stalled:
                assert s.recv(4096).startswith(b"HTTP/1.1 408")
        finally:
            for s in stalled:
                s.close()


def _children(pid: int) -> set[int]:
    """The live child processes of ``pid`` (from /proc)."""
    out = set()
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:
            continue
        if fields.get("PPid", "").strip() == str(pid) and fields.get("State", "").strip()[:1] != "Z":
            out.add(int(status.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:\t", 1)[1][:1]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.parametrize("stop", ["SIGTERM", "SIGKILL"])
def test_the_body_parser_process_ends_with_the_server(tmp_path: Path, stop: str) -> None:
    """A large body starts the parser process; it ends when the server stops, even when the
    server is killed and cannot stop it."""
    import signal

    with serve_in_subprocess(tmp_path) as url:
        server = serve_in_subprocess.proc
        before = _children(server.pid)
        raw = b'{"robot": "ha06", "x": "' + b"y" * (2 << 20) + b'"}'
        r = httpx.post(f"{url}/v1/jobs", content=raw, headers={"content-type": "application/json"}, timeout=30)
        assert r.status_code == 422, r.text
        parsers = _children(server.pid) - before
        assert len(parsers) >= 1, "no parser process was started"
        server.send_signal(getattr(signal, stop))
        server.wait(30)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in parsers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in parsers), f"the parser outlived the server ({stop})"


async def test_a_large_body_is_parsed_in_a_lower_priority_process_and_its_unknown_field_named() -> None:
    """Above ``INLINE_BYTES`` the parse runs in the parser process, niced below the API's process
    (the interpreter lock and the CPU stay with pause, cancel and health); its refusal still names
    the unknown field."""
    import os

    from service.api import body as bodies
    from service.api.routes.jobs import JobBody

    raw = b'{"robot": "ha06", "configurations": {"planned": {"count": 8}}, "x": [' + b",".join([b"1"] * 700_000) + b"]}"
    assert len(raw) > bodies.INLINE_BYTES
    ok, errors = await bodies.parse_off_loop(bodies._target(JobBody), raw)
    assert not ok and any(loc == ("x",) for loc, _, _ in errors), errors
    pool = bodies._process_pool()
    child, own = await asyncio.wrap_future(pool.submit(os.nice, 0)), os.nice(0)
    assert child > own or own == 19, (child, own)  # strictly lower priority (19 is the floor)


# -- isolation ----------------------------------------------------------------------------------
async def test_idempotency_keys_are_per_caller_and_per_cell_and_never_empty(api_settings) -> None:
    one = api_settings(tokens=TOKENS)
    other = api_settings(tokens=TOKENS, cell="cell-2", database_url=one.database_url)
    key = {"Idempotency-Key": "order-42"}
    async with running_app(one) as (app1, c1), running_app(other) as (app2, c2):
        a = await c1.post("/v1/jobs", json=small_job(), headers={**bearer(OPERATE), **key})
        again = await c1.post("/v1/jobs", json=small_job(), headers={**bearer(OPERATE), **key})
        assert a.status_code == again.status_code == 202 and a.json()["id"] == again.json()["id"]
        by_other_caller = await c1.post("/v1/jobs", json=small_job(), headers={**bearer(ADMIN), **key})
        assert by_other_caller.status_code == 202 and by_other_caller.json()["id"] != a.json()["id"]
        on_other_cell = await c2.post("/v1/jobs", json=small_job(), headers={**bearer(OPERATE), **key})
        assert on_other_cell.status_code == 202
        assert on_other_cell.json()["id"] != a.json()["id"] and on_other_cell.json()["cell"] == "cell-2"
        r = await c1.post("/v1/jobs", json=small_job(), headers={**bearer(OPERATE), "Idempotency-Key": ""})
        problem(r, 422, "Idempotency-Key")
        for c, jid in ((c1, a.json()["id"]), (c1, by_other_caller.json()["id"]), (c2, on_other_cell.json()["id"])):
            await c.post(f"/v1/jobs/{jid}/cancel", headers=bearer(OPERATE))


async def test_content_disposition_is_encoded_for_any_stored_name(client, app) -> None:
    from service.api.routes.exports import attachment

    name = 'cell "7" Größe; ü'
    value = attachment(f"{name}-1234.urdf")
    assert "\r" not in value and "\n" not in value
    fallback = value.split('filename="', 1)[1].split('"', 1)[0]
    assert fallback.isascii() and '"' not in fallback and ";" not in fallback
    assert unquote(value.split("filename*=UTF-8''", 1)[1]) == f"{name}-1234.urdf"
    # Through the route: a stored model whose name holds a quote and non-ASCII.
    from metrology.robot import builtin_model, model_to_dict

    doc = model_to_dict(builtin_model("ha06"))
    mid = app.state.ctx.store.add_model({**doc, "name": name}, "test")
    r = await client.get(f"/v1/models/{mid}/export", params={"format": "dh-csv"})
    assert r.status_code == 200, r.text
    header = r.headers["content-disposition"]
    assert header.startswith('attachment; filename="') and header.count('"') == 2
    assert unquote(header.split("filename*=UTF-8''", 1)[1]) == f"{name}-{mid[:8]}.csv"


@pytest.mark.parametrize(
    "host", ["[::1]evil.com", "127.0.0.1:evil", "127.0.0.1:1:2", "evil.com@127.0.0.1", "127.0.0.1:99999", "[zz]"]
)
async def test_malformed_host_headers_are_refused(client, host: str) -> None:
    problem(await client.get("/v1/health", headers={"Host": host}), 400)


@pytest.mark.parametrize("host", ["127.0.0.1:8000", "[::1]:8000", "localhost", "LOCALHOST:1"])
async def test_well_formed_trusted_hosts_pass(client, host: str) -> None:
    assert (await client.get("/v1/health", headers={"Host": host})).status_code == 200


async def test_docs_and_spec_need_the_read_scope_and_load_nothing_from_outside(api) -> None:
    async with api(tokens=TOKENS) as (app, client):
        for path in ("/docs", "/redoc", "/openapi.json"):
            problem(await client.get(path), 401)
            assert (await client.get(path, headers=bearer(READ))).status_code == 200
        for path in ("/docs", "/redoc"):
            html = (await client.get(path, headers=bearer(READ))).text
            assert "https://" not in html and "http://" not in html, html
            for src in ("/vendor/swagger-ui-bundle.js", "/vendor/swagger-ui.css", "/vendor/redoc.standalone.js"):
                if src in html:
                    assert (await client.get(src)).status_code == 200
        assert "/vendor/swagger-ui-bundle.js" in (await client.get("/docs", headers=bearer(READ))).text
        vendor = Path(__file__).resolve().parents[1] / "service" / "web" / "vendor"
        for licence in ("swagger-ui-LICENSE.txt", "redoc-LICENSE.txt"):
            assert (vendor / licence).stat().st_size > 500


async def test_head_answers_every_get_route_without_a_body(client, app) -> None:
    jid = (await client.post("/v1/jobs", json=explicit_job())).json()["id"]
    for path in ("/v1/health", "/v1/jobs", f"/v1/jobs/{jid}", "/metrics", "/"):
        get, head = await client.get(path), await client.head(path)
        assert head.status_code == get.status_code == 200, (path, head.status_code)
        assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"]
    head = await client.head(f"/v1/jobs/{jid}/events", timeout=10)  # a stream: headers only, and done
    assert head.status_code == 200 and head.content == b""
    r = await client.head("/v1/jobs/nope")
    assert r.status_code == 404 and r.content == b""
    await client.post(f"/v1/jobs/{jid}/cancel")


# -- tokens -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "token",
    [READ[:-1], READ[:1], READ[:8], READ + "x", READ + " " + READ, "x" + READ, READ.upper(), "", " "],
    ids=["truncated", "first-char", "prefix", "extended", "doubled", "prefixed", "case", "empty", "blank"],
)
async def test_a_token_that_is_not_exactly_one_is_refused(api, token: str) -> None:
    async with api(tokens=TOKENS) as (app, client):
        r = await client.get("/v1/jobs", headers={"Authorization": f"Bearer {token}"})
        problem(r, 401, "unknown token" if token else "Bearer")
        assert (await client.get("/v1/jobs", headers=bearer(READ))).status_code == 200


async def test_each_refusal_of_a_token_says_exactly_why_and_challenges(api) -> None:
    """The exact 401 details and the Bearer challenge (mutation testing: a message or header lost)."""
    cases = [
        ({}, "this route needs a token with the 'read' scope"),
        ({"Authorization": f"Basic {READ}"}, "use 'Authorization: Bearer <token>'"),
        ({"Authorization": "Bearer not-a-token-of-this-cell"}, "unknown token"),
    ]
    async with api(tokens=TOKENS) as (app, client):
        for headers, detail in cases:
            r = await client.get("/v1/jobs", headers=headers)
            assert r.status_code == 401 and r.json()["detail"] == detail, (headers, r.text)
            assert r.headers["www-authenticate"] == "Bearer"


async def test_without_tokens_the_caller_is_anonymous(api) -> None:
    async with api() as (app, client):
        r = await client.post("/v1/jobs", json=explicit_job())
        assert r.status_code == 202, r.text
        assert r.json()["created_by"] == "anonymous"
        await client.post(f"/v1/jobs/{r.json()['id']}/cancel")


@pytest.mark.parametrize("scheme", ["Basic", "Token", "Bearerx", ""])
async def test_a_known_token_under_another_scheme_is_refused(api, scheme: str) -> None:
    async with api(tokens=TOKENS) as (app, client):
        problem(await client.get("/v1/jobs", headers={"Authorization": f"{scheme} {READ}"}), 401, "Bearer")
