"""The REST service end to end on the simulated cell: every route and its response model, problem
errors, jobs from creation to result, input checks before anything is queued, SSE with replay,
the offline routes (on independently simulated data) and the metrics.

The module's ``done`` app runs one small planned job to success once; the tests that only read
share it. Tests that change state get an app of their own.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest_api import TERMINAL, running_app, small_job, wait_engine, wait_for, wait_idle
from prometheus_client.parser import text_string_to_metric_families
from pydantic import BaseModel

import simdata
from service.settings import load_settings

pytestmark = pytest.mark.anyio
PROBLEM = "application/problem+json"


# -- helpers -----------------------------------------------------------------------------------
def problem(r: httpx.Response, status: int, *where: str) -> dict[str, Any]:
    """Assert an RFC 9457 problem with ``status``; ``where`` strings must appear in its detail."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].split(";")[0] == PROBLEM, r.headers
    body = r.json()
    assert {"type", "title", "status", "detail"} <= set(body), body
    assert body["status"] == status and isinstance(body["title"], str) and body["title"]
    assert isinstance(body["detail"], str) and body["detail"]
    for w in where:
        assert w in body["detail"], (w, body)
    return body


def conforms(r: httpx.Response, model: type[BaseModel], status: int = 200) -> dict[str, Any]:
    """Assert a JSON answer that validates against ``model`` and holds exactly its fields."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/json", r.headers
    body = r.json()
    model.model_validate(body)
    fields = {f.alias or name for name, f in model.model_fields.items()}
    assert set(body) == fields, (model.__name__, set(body) ^ fields)
    return body


def response_model(spec: dict, method: str, path: str, status: int) -> type[BaseModel] | None:
    """The pydantic model a route declares for ``status`` in the OpenAPI document (None if none)."""
    from service.api import schemas
    from service.api.routes import exports, program_filter

    content = spec["paths"][path][method]["responses"][str(status)].get("content", {})
    ref = content.get("application/json", {}).get("schema", {}).get("$ref")
    if not ref:
        return None
    name = ref.rsplit("/", 1)[1]
    return getattr(schemas, name, None) or getattr(exports, name, None) or getattr(program_filter, name)


def parse_sse(text: str) -> list[dict[str, Any]]:
    """Events of a text/event-stream body: id (int), event, data (parsed JSON)."""
    events = []
    for block in text.split("\n\n"):
        lines = [ln for ln in block.split("\n") if ln and not ln.startswith(":")]
        if not lines:
            continue
        fields: dict[str, str] = {}
        for ln in lines:
            key, _, value = ln.partition(":")
            fields[key] = value[1:] if value.startswith(" ") else value
        events.append({"id": int(fields["id"]), "event": fields["event"], "data": json.loads(fields["data"])})
    return events


def nan_body(text: str) -> dict[str, Any]:
    return {"content": text.encode(), "headers": {"content-type": "application/json"}}


async def job_count(app) -> int:
    return app.state.ctx.store.count_jobs()


# -- the shared finished job -------------------------------------------------------------------
@pytest.fixture(scope="module")
async def done(tmp_path_factory):
    """(app, client, job) with one small planned job run to success on the sim."""
    tmp = tmp_path_factory.mktemp("api-done")
    with pytest.MonkeyPatch.context() as mp:
        for name in [n for n in os.environ if n.upper().startswith("ARCPOSE_")]:
            mp.delenv(name)
        settings = load_settings(
            None, database_url=f"sqlite:///{tmp / 'db.sqlite'}", data_dir=tmp / "data", worker="thread"
        )
    async with running_app(settings) as (app, client):
        r = await client.post("/v1/jobs", json=small_job(model="geometric"))
        assert r.status_code == 202, r.text
        job = await wait_for(client, r.json()["id"])
        assert job["state"] == "succeeded", job
        await wait_idle(app)
        yield app, client, job


# -- health and the cell -----------------------------------------------------------------------
async def test_health_ready_cell_and_robots(client, app):
    from service.api.schemas import CellOut, Health, Ready, RobotList

    assert conforms(await client.get("/v1/health"), Health) == {"status": "ok"}
    ready = conforms(await client.get("/v1/ready"), Ready)
    assert ready["ready"] and ready["database"]
    assert ready["robot"] == {"driver": "sim", "state": "ready"}
    cell = conforms(await client.get("/v1/cell"), CellOut)
    assert cell["name"] == "cell-1" and cell["current_job"] is None
    assert cell["model"]["format"] == "arcpose.robot/1" and cell["model"]["name"] == "ha06"
    assert len(cell["tracker_at_mm"]) == 3 and all(math.isfinite(v) for v in cell["tracker_at_mm"])
    robots = conforms(await client.get("/v1/robots"), RobotList)["items"]
    names = {r["name"]: r for r in robots}
    assert {"ha06", "puma560", "ur5e", "ur10e"} <= set(names)
    assert [r["name"] for r in robots if r["cell"]] == ["ha06"] and names["ha06"]["joints"] == 6
    doc = (await client.get("/v1/robots/puma560")).json()
    assert doc["format"] == "arcpose.robot/1" and len(doc["links"]) == 6 and len(doc["joint_limits_deg"]) == 6
    problem(await client.get("/v1/robots/nope"), 404, "nope")


async def test_ready_is_503_when_a_device_is_down(client, app):
    from service.api.schemas import Ready

    await app.state.ctx.cell.tracker.close(1.0)
    body = problem(await client.get("/v1/ready"), 503, "tracker is disconnected")
    Ready.model_validate(body)  # the readiness fields ride along as extension members
    assert body["ready"] is False and body["database"] is True and body["robot"]["state"] == "ready"


# -- every route answers with its response model ------------------------------------------------
CONTROLLER_AT_ARCPOSE_FRAMES = {
    "base": {"xyz_mm": [0, 0, 0], "rpy_deg": [0, 0, 0]},
    "flange": {"xyz_mm": [0, 0, 0], "rpy_deg": [0, 0, 0]},
    "joint_zero_deg": [0] * 6,
    "joint_sign": [1] * 6,
}


async def test_every_route_answers_with_its_response_model(done):
    """A call for every operation of the OpenAPI document (so a new route fails here until it is
    added), checked against the route's response model and its documented success status."""
    app, client, job = done
    jid, mid = job["id"], job["model_id"]
    sweeps = simdata.sweeps_document(simdata.ha06(), [[10, -20, 30, 40, 50, 0]], np.random.default_rng(1))
    calls: dict[tuple[str, str], dict[str, Any]] = {
        ("get", "/v1/health"): {},
        ("get", "/v1/ready"): {},
        ("get", "/v1/cell"): {},
        ("get", "/v1/robots"): {},
        ("get", "/v1/robots/{name}"): {"url": "/v1/robots/ha06"},
        # A longer job of its own, which the control calls below pause, resume and cancel.
        ("post", "/v1/jobs"): {
            "json": small_job(model="geometric", configurations={"planned": {"count": 30, "pool": 40}})
        },
        ("get", "/v1/jobs"): {"params": {"state": "succeeded"}},
        ("get", "/v1/jobs/{job_id}"): {"url": f"/v1/jobs/{jid}"},
        ("post", "/v1/jobs/{job_id}/pause"): {"url": "pause"},
        ("post", "/v1/jobs/{job_id}/resume"): {"url": "resume"},
        ("post", "/v1/jobs/{job_id}/cancel"): {"url": "cancel"},
        ("get", "/v1/jobs/{job_id}/points"): {"url": f"/v1/jobs/{jid}/points"},
        ("get", "/v1/jobs/{job_id}/poses"): {"url": f"/v1/jobs/{jid}/poses"},
        ("get", "/v1/jobs/{job_id}/result"): {"url": f"/v1/jobs/{jid}/result"},
        ("get", "/v1/jobs/{job_id}/report"): {"url": f"/v1/jobs/{jid}/report"},
        ("get", "/v1/jobs/{job_id}/report/{path}"): {"url": f"/v1/jobs/{jid}/report/report.json"},
        ("get", "/v1/jobs/{job_id}/events"): {"url": f"/v1/jobs/{jid}/events"},
        ("get", "/v1/audit"): {},
        ("get", "/v1/checks"): {},
        ("post", "/v1/fits"): {"json": sweeps},
        ("post", "/v1/calibrations"): {"url": "calibrate"},
        ("get", "/v1/models"): {},
        ("get", "/v1/models/{model_id}"): {"url": f"/v1/models/{mid}"},
        ("post", "/v1/models/{model_id}/predict"): {
            "url": f"/v1/models/{mid}/predict",
            "json": {"format": "arcpose.joints/1", "joints_deg": [[0, 10, 20, 30, 40, 50]]},
        },
        ("get", "/v1/models/{model_id}/export"): {"url": f"/v1/models/{mid}/export", "params": {"format": "urdf"}},
        ("post", "/v1/models/{model_id}/uncertainty"): {
            "url": f"/v1/models/{mid}/uncertainty",
            "json": {"format": "arcpose.joints/1", "joints_deg": [[0, 10, 20, 30, 40, 50]]},
        },
        ("get", "/v1/models/{model_id}/accuracy-map"): {"url": f"/v1/models/{mid}/accuracy-map"},
        ("post", "/v1/models/{model_id}/recompute"): {"url": f"/v1/models/{mid}/recompute"},
        ("post", "/v1/models/{model_id}/filter"): {
            "url": "filter",
            "json": {"filename": "p.script", "program": "def p():\n  movej([0, 0.2, 0.3, 0, 0.5, 0])\nend\n"},
        },
        ("get", "/v1/jobs/{job_id}/iso9283"): {"url": "iso9283"},
        ("get", "/metrics"): {},
    }
    spec = app.openapi()
    ops = {(m, p) for p, item in spec["paths"].items() for m in item}
    assert ops == set(calls), (
        f"routes without a call here: {ops - set(calls)}; calls without a route: {set(calls) - ops}"
    )
    control = None
    for (method, path), call in calls.items():
        call = dict(call)
        url = call.pop("url", path)
        if url in ("pause", "resume", "cancel"):
            await wait_engine(app, control)
            if url == "resume":
                await wait_for(client, control, states=("paused",))
            url = f"/v1/jobs/{control}/{url}"
        if url == "filter":  # filtering needs a model that says where the controller's frames lie
            rng = np.random.default_rng(3)
            truth = simdata.perturbed(simdata.ha06(), rng)
            robot = {**simdata.ha06().model_dict("ha06"), "controller": CONTROLLER_AT_ARCPOSE_FRAMES}
            doc = {**simdata.sweeps_document(truth, simdata.configurations(rng, 30), rng), "robot": robot}
            cal = await client.post("/v1/calibrations", json=doc)
            assert cal.status_code == 201, cal.text[:300]
            url = f"/v1/models/{cal.json()['model_id']}/filter"
            call["json"] = {**call["json"], "controller_model": robot}
        if url == "iso9283":  # an ISO 9283 test job of its own, once the control job has ended
            await wait_for(client, control)
            body = {"kind": "iso9283", "frame": "alignment", "cycles": 2, "vap": {"enabled": False}, "settle_s": 0}
            iso = await client.post("/v1/jobs", json=body)
            assert iso.status_code == 202, iso.text[:300]
            assert (await wait_for(client, iso.json()["id"]))["state"] == "succeeded"
            url = f"/v1/jobs/{iso.json()['id']}/iso9283"
        if url == "calibrate":
            rng = np.random.default_rng(2)
            truth = simdata.perturbed(simdata.ha06(), rng)
            url = "/v1/calibrations"
            call["json"] = simdata.sweeps_document(truth, simdata.configurations(rng, 30), rng)
        r = await client.request(method.upper(), url, **call)
        if (method, path) == ("post", "/v1/jobs"):
            control = r.json()["id"]
        success = [c for c in spec["paths"][path][method]["responses"] if c.startswith("2")]
        assert str(r.status_code) in success, (method, url, r.status_code, r.text[:300])
        model = response_model(spec, method, path, r.status_code)
        declared = spec["paths"][path][method]["responses"][str(r.status_code)].get("content", {})
        ctype = r.headers["content-type"].split(";")[0]
        assert ctype in declared, (method, path, ctype, list(declared))
        if model is not None:
            conforms(r, model, r.status_code)
    assert (await wait_for(client, control))["state"] == "cancelled"
    await wait_idle(app)


# -- errors are problems -----------------------------------------------------------------------
async def test_every_error_is_a_problem(api):
    async with api(max_body_bytes=4096) as (app, client):
        problem(await client.get("/v1/nothing"), 404)
        problem(await client.delete("/v1/jobs"), 405)
        for method, path, allow in (
            ("DELETE", "/v1/jobs", "GET, HEAD, POST"),
            ("GET", "/v1/fits", "POST"),  # not the dashboard's 404
            ("PUT", "/v1/jobs/x/cancel", "POST"),
            ("POST", "/v1/health", "GET, HEAD"),
        ):
            r = await client.request(method, path)
            problem(r, 405)
            assert r.headers["allow"] == allow, (method, path, r.headers.get("allow"))
        problem(await client.get("/v1/jobs", params={"offset": 2**63}), 422, "offset")
        problem(await client.get("/v1/jobs", params={"stat": "running"}), 422, "stat")
        problem(await client.get("/v1/jobs/none"), 404, "none")
        problem(await client.get("/v1/jobs", params={"limit": 0}), 422, "limit")
        problem(await client.get("/v1/jobs", params={"state": "sleeping"}), 422, "state")
        problem(await client.post("/v1/jobs", content=b"{", headers={"content-type": "application/json"}), 422)
        problem(await client.post("/v1/jobs", json={"robot": "ha06"}), 422, "configurations")
        problem(await client.post("/v1/jobs", json={**small_job(), "robot": "ur5e"}), 409, "ur5e")
        problem(await client.post("/v1/fits", content=b"x" * 5000), 413)
        problem(await client.get("/v1/cell", headers={"host": "evil.example"}), 400, "evil.example")
        problem(await client.get("/v1/models/none"), 404)
        problem(await client.post("/v1/models/none/predict", json={}), 404)
        problem(await client.get("/v1/jobs/none/events"), 404)
        problem(await client.post("/v1/jobs/none/cancel"), 404)
        for data in ("points", "poses", "result", "report"):
            problem(await client.get(f"/v1/jobs/none/{data}"), 404, "none")


# -- jobs --------------------------------------------------------------------------------------
async def test_planned_job_succeeds_with_progress_timestamps_and_a_stored_model(done):
    from service.api.schemas import JobOut, ModelOut

    app, client, job = done
    job = conforms(await client.get(f"/v1/jobs/{job['id']}"), JobOut)
    assert job["state"] == "succeeded" and job["error"] is None and job["robot"] == "ha06"
    assert job["created_by"] == "anonymous" and job["cell"] == "cell-1"
    assert job["progress"]["configuration"] == {"index": 11, "total": 11}
    assert job["progress"]["eta_s"] is None  # nothing left to wait for
    t = {k: job[k] for k in ("created_at", "started_at", "updated_at", "finished_at")}
    assert all(t.values()), t
    assert t["created_at"] <= t["started_at"] <= t["finished_at"] <= t["updated_at"], t
    model = conforms(await client.get(f"/v1/models/{job['model_id']}"), ModelOut)
    assert model["source"] == f"job:{job['id']}" and model["model"]["format"] == "arcpose.robot/1"
    assert set(model["statistics"]) == {"calibration", "validation"}


async def test_running_job_shows_progress_and_has_no_result_yet(api):
    async with api(sim={"real_time_factor": 20.0}) as (app, client):
        r = await client.post("/v1/jobs", json=small_job(model="geometric"))
        assert r.status_code == 202 and r.json()["state"] == "queued"
        jid = r.json()["id"]
        await wait_engine(app, jid)
        job = await wait_for(client, jid, states=("running",))
        while job["progress"]["point"] is None or job["progress"]["eta_s"] is None:
            await asyncio.sleep(0.05)
            job = (await client.get(f"/v1/jobs/{jid}")).json()
        p = job["progress"]
        assert p["configuration"]["total"] == 11 and 0 <= p["configuration"]["index"] < 11
        assert p["point"]["total"] == 4 and 0 <= p["point"]["index"] < 4
        assert p["sweep"].startswith("Q1-") and p["eta_s"] > 0
        assert job["started_at"] and job["finished_at"] is None
        cell = (await client.get("/v1/cell")).json()
        assert cell["current_job"] == jid
        problem(await client.get(f"/v1/jobs/{jid}/result"), 404, "no result")
        problem(await client.get(f"/v1/jobs/{jid}/report"), 404, "no report")
        problem(await client.get(f"/v1/jobs/{jid}/report/report.json"), 404)
        assert (await client.post(f"/v1/jobs/{jid}/cancel")).status_code == 200
        assert (await wait_for(client, jid))["state"] == "cancelled"


async def test_explicit_configurations_are_measured_where_asked(done, api):
    """Configurations read back from the planned job, sent as joints_deg: a new job measures them
    and fits the same poses (to the noise)."""
    _, client0, job0 = done
    points = (await client0.get(f"/v1/jobs/{job0['id']}/points", params={"limit": 5000})).json()["items"]
    firsts = {p["sweep"]: p["joints_deg"] for p in points if p["point"] == 0 and p["set"] == "calibration"}
    configs = [firsts[k] for k in sorted(firsts)]
    poses0 = {p["sweep"]: p for p in (await client0.get(f"/v1/jobs/{job0['id']}/poses")).json()["items"]}
    async with api() as (app, client):
        body = {**small_job(model="geometric"), "configurations": {"joints_deg": configs}}
        del body["validation"]
        r = await client.post("/v1/jobs", json=body)
        assert r.status_code == 202, r.text
        job = await wait_for(client, r.json()["id"])
        assert job["state"] == "succeeded", job
        assert job["progress"]["configuration"] == {"index": 8, "total": 8}
        poses = (await client.get(f"/v1/jobs/{job['id']}/poses")).json()["items"]
    assert len(poses) == len(configs) == 8
    for pose, (sid, q) in zip(poses, zip(sorted(firsts), configs, strict=True), strict=True):
        assert np.allclose(pose["joints_deg"], q, atol=0.01)
        # Same cell (seed), same configuration: the same pose to the tracker and encoder noise.
        assert np.allclose(pose["position_mm"], poses0[sid]["position_mm"], atol=0.1)
        assert np.allclose(pose["rotation"], poses0[sid]["rotation"], atol=1e-3)


async def test_a_job_being_planned_can_be_cancelled(api):
    async with api() as (app, client):
        body = small_job(configurations={"planned": {"count": 8, "pool": 6000}})
        jid = (await client.post("/v1/jobs", json=body)).json()["id"]
        await wait_for(client, jid, states=("running",))
        assert app.state.ctx.runner.engine_for(jid) is None  # still planning
        r = await client.post(f"/v1/jobs/{jid}/cancel")
        assert r.status_code == 200, r.text
        assert (await wait_for(client, jid))["state"] == "cancelled"


async def test_queued_job_reports_its_planned_totals(api):
    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        first = (await client.post("/v1/jobs", json=small_job())).json()["id"]
        await wait_engine(app, first)
        configs = [[0, 0, 0, 0, 0, 0]] * 8
        r = await client.post(
            "/v1/jobs",
            json={**small_job(), "configurations": {"joints_deg": configs}, "validation": {"planned": {"count": 4}}},
        )
        assert r.status_code == 202 and r.json()["state"] == "queued"
        assert r.json()["progress"]["configuration"] == {"index": 0, "total": 12}
        r2 = await client.post("/v1/jobs", json=small_job())
        assert r2.json()["progress"]["configuration"] == {"index": 0, "total": 11}
        for jid in (r2.json()["id"], r.json()["id"], first):
            await client.post(f"/v1/jobs/{jid}/cancel")


async def test_list_jobs_filters_by_state_and_paginates(api):
    from service.api.schemas import JobPage

    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        ids = []
        for seed in range(5):
            body = small_job()
            body["configurations"]["planned"]["seed"] = seed
            ids.append((await client.post("/v1/jobs", json=body)).json()["id"])
        await wait_engine(app, ids[0])
        for jid in ids[3:]:
            assert (await client.post(f"/v1/jobs/{jid}/cancel")).json()["state"] == "cancelled"
        page = conforms(await client.get("/v1/jobs"), JobPage)
        assert page["total"] == 5 and [j["id"] for j in page["items"]] == ids[::-1]  # newest first
        by_state = {}
        for state in ("queued", "running", "cancelled", "succeeded"):
            page = (await client.get("/v1/jobs", params={"state": state})).json()
            assert all(j["state"] == state for j in page["items"]) and page["total"] == len(page["items"])
            by_state[state] = {j["id"] for j in page["items"]}
        assert by_state == {"queued": set(ids[1:3]), "running": {ids[0]}, "cancelled": set(ids[3:]), "succeeded": set()}
        seen = []
        for offset in range(0, 5, 2):
            page = (await client.get("/v1/jobs", params={"limit": 2, "offset": offset})).json()
            assert page["limit"] == 2 and page["offset"] == offset and page["total"] == 5
            seen += [j["id"] for j in page["items"]]
        assert seen == ids[::-1]
        assert (await client.get("/v1/jobs", params={"offset": 10})).json()["items"] == []
        for jid in ids[2::-1]:  # the queued ones first, so none is claimed behind the running one
            await client.post(f"/v1/jobs/{jid}/cancel")


async def test_pause_resume_cancel_and_409_when_not_applicable(api):
    async with api(sim={"real_time_factor": 10.0}) as (app, client):
        jid = (await client.post("/v1/jobs", json=small_job())).json()["id"]
        behind = (await client.post("/v1/jobs", json=small_job(settle_s=0.1))).json()["id"]
        problem(await client.post(f"/v1/jobs/{behind}/pause"), 409, "queued")
        problem(await client.post(f"/v1/jobs/{behind}/resume"), 409, "queued")
        await wait_engine(app, jid)
        problem(await client.post(f"/v1/jobs/{jid}/resume"), 409, "running")

        r = await client.post(f"/v1/jobs/{jid}/pause")
        assert r.status_code == 200 and r.json()["state"] in ("pausing", "paused"), r.text
        paused = await wait_for(client, jid, states=("paused",))
        assert app.state.ctx.cell.robot.state.value == "ready"  # stopped, not moving
        problem(await client.post(f"/v1/jobs/{jid}/pause"), 409, "paused")
        n = (await client.get(f"/v1/jobs/{jid}/points")).json()["total"]
        await asyncio.sleep(0.3)
        assert (await client.get(f"/v1/jobs/{jid}/points")).json()["total"] == n  # nothing measured
        assert paused["finished_at"] is None

        r = await client.post(f"/v1/jobs/{jid}/resume")
        assert r.status_code == 200 and r.json()["state"] in ("paused", "running"), r.text  # the engine's next step
        await wait_for(client, jid, states=("running",))
        # The queued one behind it is cancelled while still queued.
        r = await client.post(f"/v1/jobs/{behind}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelled" and r.json()["finished_at"]
        r = await client.post(f"/v1/jobs/{jid}/cancel")
        assert r.status_code == 200 and r.json()["state"] in ("cancelling", "cancelled"), r.text
        job = await wait_for(client, jid)
        assert job["state"] == "cancelled" and job["finished_at"]
        for action in ("pause", "resume", "cancel"):
            problem(await client.post(f"/v1/jobs/{jid}/{action}"), 409, "cancelled")
        problem(await client.get(f"/v1/jobs/{jid}/result"), 404)
        actions = [(a["action"], a["job_id"]) for a in (await client.get("/v1/audit")).json()["items"]]
        assert actions[::-1] == [
            ("create", jid),
            ("create", behind),
            ("pause", jid),
            ("resume", jid),
            ("cancel", behind),
            ("cancel", jid),
        ]


async def test_control_touches_the_engine_only_from_its_own_loop(api, monkeypatch):
    """The engine runs on the cell's loop thread, the SSE notifier's waiters on the API's loop:
    asyncio objects touched from another thread (a sync route, the job's thread) can leave the
    store and the engine disagreeing (a job 'pausing' forever while the engine is paused) or a
    waiter that never wakes."""
    import threading

    from service.runner.events import Notifier
    from service.sequencer.engine import Engine

    threads: list[tuple[str, str]] = []
    for cls, name in (
        (Engine, "pause"),
        (Engine, "resume"),
        (Engine, "cancel"),
        (Notifier, "_notify"),
    ):
        original = getattr(cls, name)

        def spy(self, *a, __original=original, __name=name, **k):
            threads.append((__name, threading.current_thread().name))
            return __original(self, *a, **k)

        monkeypatch.setattr(cls, name, spy)
    api_thread = threading.current_thread().name
    async with api() as (app, client):
        cell_thread = f"cell-{app.state.ctx.settings.cell}"
        for _ in range(2):
            body = small_job(model="geometric", configurations={"planned": {"count": 20, "pool": 30}})
            jid = (await client.post("/v1/jobs", json=body)).json()["id"]
            await wait_engine(app, jid)
            assert (await client.post(f"/v1/jobs/{jid}/pause")).status_code == 200
            await wait_for(client, jid, states=("paused",), timeout_s=10)
            assert (await client.post(f"/v1/jobs/{jid}/resume")).status_code == 200
            assert (await client.post(f"/v1/jobs/{jid}/cancel")).status_code == 200
            assert (await wait_for(client, jid, timeout_s=10))["state"] == "cancelled"
    called = {name for name, _ in threads}
    assert {"pause", "resume", "cancel", "_notify"} <= called
    want = {"pause": cell_thread, "resume": cell_thread, "cancel": cell_thread, "_notify": api_thread}
    wrong = sorted({(n, t) for n, t in threads if t != want[n]})
    assert not wrong, wrong


# -- a job's data ------------------------------------------------------------------------------
async def test_points_are_paginated_in_measuring_order(done):
    from service.api.schemas import PointPage

    app, client, job = done
    base = f"/v1/jobs/{job['id']}/points"
    whole = conforms(await client.get(base, params={"limit": 5000}), PointPage)
    total = whole["total"]
    assert total >= 11 * 4 and len(whole["items"]) == total
    pages = []
    for offset in range(0, total, 7):
        page = conforms(await client.get(base, params={"limit": 7, "offset": offset}), PointPage)
        assert page["total"] == total and len(page["items"]) == min(7, total - offset)
        pages += page["items"]
    assert pages == whole["items"]
    ids = [p["id"] for p in pages]
    assert ids == sorted(ids) and len(set(ids)) == total
    for p in pages:
        assert len(p["joints_deg"]) == 6 and len(p["xyz_mm"]) == 3 and p["measured_at"]
        assert p["set"] in ("calibration", "validation") and 0 <= p["point"] < 4 and p["pass"] >= 1
    assert {p["sweep"] for p in pages} == {f"Q1-{i:03d}" for i in range(1, 9)} | {f"Q2-{i:03d}" for i in range(1, 4)}
    # Within a sweep the last joint steps by 20 deg and the others stay.
    s1 = [p for p in pages if p["sweep"] == "Q1-001" and p["pass"] == 1]
    q = np.array([p["joints_deg"] for p in s1])
    assert np.allclose(np.diff(q[:, 5]), 20, atol=0.01) and np.allclose(q[:, :5], q[0, :5], atol=0.01)
    problem(await client.get(base, params={"limit": 5001}), 422, "limit")
    problem(await client.get(base, params={"offset": -1}), 422, "offset")


async def test_poses_have_quality_figures(done):
    from service.api.schemas import PoseList

    app, client, job = done
    poses = conforms(await client.get(f"/v1/jobs/{job['id']}/poses"), PoseList)["items"]
    assert len(poses) == 11 and sorted(p["sweep"] for p in poses)[0] == "Q1-001"
    for p in poses:
        r = np.array(p["rotation"])
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
        assert 0 <= p["rms_mm"] < 0.05 and 0 <= p["plane_rms_mm"] < 0.05 and 0 <= p["circle_rms_mm"] < 0.05
        assert 100 < p["radius_mm"] < 400  # the tool's offset from the last axis is 200 mm nominal
    # The pose's origin is the target at the sweep's first point (DESIGN.md, {E}).
    points = (await client.get(f"/v1/jobs/{job['id']}/points", params={"limit": 5000})).json()["items"]
    first = {(p["sweep"], p["pass"]): p["xyz_mm"] for p in points if p["point"] == 0}
    for p in poses:
        assert np.allclose(p["position_mm"], first[(p["sweep"], p["pass"])], atol=0.05)


async def test_result_report_files_and_path_traversal(done):
    from service.api.schemas import ReportIndex, ResultOut

    app, client, job = done
    jid = job["id"]
    result = conforms(await client.get(f"/v1/jobs/{jid}/result"), ResultOut)
    assert result["model_id"] == job["model_id"] and result["model"]["format"] == "arcpose.robot/1"
    report = result["report"]
    assert report["format"] == "arcpose.report/1" and report["robot"] == "ha06"
    stats = report["statistics"]
    assert stats["calibration"]["after"]["n"] == 8 and stats["validation"]["after"]["n"] == 3
    after, before = (stats["validation"][k]["position_mm"]["mean"] for k in ("after", "before"))
    assert after < before
    assert report["parameters"] and all(
        {"name", "unit", "nominal", "calibrated", "sigma"} <= set(p) for p in report["parameters"]
    )

    files = conforms(await client.get(f"/v1/jobs/{jid}/report"), ReportIndex)["files"]
    assert "report.json" in files and "model_calibrated.json" in files
    # The job folder's accuracy map and provenance record, each a document of its format.
    amap = (await client.get(f"/v1/jobs/{jid}/report/accuracy_map.json")).json()
    assert amap["format"] == "arcpose.accuracy_map/1" and amap["points"], amap.keys()
    prov = (await client.get(f"/v1/jobs/{jid}/report/provenance.json")).json()
    assert prov["format"] == "arcpose.provenance/1" and len(prov["points"]) >= (8 + 3) * 4, prov.keys()
    assert prov["model_sha256"] and prov["used_passes"]
    pngs = [f for f in files if f.endswith(".png")]
    assert pngs and all(f.startswith("plots/") for f in pngs)
    r = await client.get(f"/v1/jobs/{jid}/report/report.json")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    assert r.json() == report
    r = await client.get(f"/v1/jobs/{jid}/report/{pngs[0]}")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG\r\n\x1a\n")

    folder = Path(app.state.ctx.settings.data_dir) / "jobs" / jid
    (folder / "escape.json").symlink_to(Path(app.state.ctx.settings.database_url.removeprefix("sqlite:///")))
    secret = Path(app.state.ctx.settings.data_dir) / "secret.txt"
    secret.write_text("not for you")
    try:
        for bad in (
            "../secret.txt",
            "..%2Fsecret.txt",
            "plots/../../secret.txt",
            "%2E%2E/secret.txt",
            "%2Fetc%2Fpasswd",
            "/etc/passwd",
            "escape.json",
            "plots",
            "nothing.png",
        ):
            r = await client.get(f"/v1/jobs/{jid}/report/{bad}")
            problem(r, 404)
            assert b"not for you" not in r.content
    finally:
        (folder / "escape.json").unlink()


# -- idempotency -------------------------------------------------------------------------------
async def test_idempotency_key_gives_the_same_job_and_refuses_another_body(api):
    async with api(sim={"real_time_factor": 5.0}) as (app, client):
        key = {"Idempotency-Key": "order-4711"}
        a = await client.post("/v1/jobs", json=small_job(), headers=key)
        b = await client.post("/v1/jobs", json=small_job(), headers=key)
        assert a.status_code == b.status_code == 202
        assert a.json()["id"] == b.json()["id"]
        assert await job_count(app) == 1
        other = small_job(settle_s=0.5)
        problem(await client.post("/v1/jobs", json=other, headers=key), 422, "order-4711")
        assert await job_count(app) == 1
        # Another key (or none) is another job.
        c = await client.post("/v1/jobs", json=small_job(), headers={"Idempotency-Key": "order-4712"})
        d = await client.post("/v1/jobs", json=small_job())
        assert len({a.json()["id"], c.json()["id"], d.json()["id"]}) == 3
        creates = [x for x in (await client.get("/v1/audit")).json()["items"] if x["action"] == "create"]
        assert len(creates) == 3
        for jid in (d.json()["id"], c.json()["id"], a.json()["id"]):  # queued ones first
            await client.post(f"/v1/jobs/{jid}/cancel")


# -- input checks before anything is queued ----------------------------------------------------
async def test_robot_other_than_the_cells_is_409(client, app):
    for robot in ("puma560", "ur5e", "HA06", ""):
        problem(await client.post("/v1/jobs", json={**small_job(), "robot": robot}), 409, "ha06")
    assert await job_count(app) == 0


NON_FINITE = [
    ('"configurations": {"joints_deg": [[0, 0, 0, 0, 0, NaN]]}', "configurations.joints_deg[0][5]"),
    ('"configurations": {"joints_deg": [[0, Infinity, 0, 0, 0, 0]]}', "configurations.joints_deg[0][1]"),
    ('"configurations": {"joints_deg": [[0, 0, 0, 0, 0, 1e400]]}', "configurations.joints_deg[0][5]"),
    (
        '"configurations": {"planned": {"count": 8}}, "validation": {"joints_deg": [[-Infinity, 0, 0, 0, 0, 0]]}',
        "validation.joints_deg[0][0]",
    ),
    ('"configurations": {"planned": {"count": 8}}, "settle_s": NaN', "settle_s"),
    ('"configurations": {"planned": {"count": 8}}, "speed_deg_s": Infinity', "speed_deg_s"),
    ('"configurations": {"planned": {"count": 8}}, "sweep": {"points": 6, "step_deg": NaN}', "sweep.step_deg"),
    ('"configurations": {"planned": {"count": 8}}, "tolerances": {"still_deg": Infinity}', "tolerances.still_deg"),
    ('"configurations": {"planned": {"count": 8}}, "joint_noise_deg": NaN', "joint_noise_deg"),
    # Fields the request does not have are refused by name, whatever they hold.
    ('"configurations": {"planned": {"count": 8}}, "note": {"tracker": [1, 2, NaN]}', "unknown field note"),
    ('"configurations": {"planned": {"count": 8}}, "at_mm": -Infinity', "unknown field at_mm"),
]


@pytest.mark.parametrize(("fields", "where"), NON_FINITE, ids=[w for _, w in NON_FINITE])
async def test_nan_and_inf_anywhere_in_a_job_are_422_before_queueing(client, app, fields, where):
    r = await client.post("/v1/jobs", **nan_body('{"robot": "ha06", ' + fields + "}"))
    body = problem(r, 422, where)
    assert await job_count(app) == 0, body
    assert (await client.get("/v1/jobs")).json()["total"] == 0


LIMITS = [
    # (configurations, sweep, field named, what the message says)
    ([[0, 0, 0, 0, 0, 0], [0, 151, 0, 0, 0, 0]], {}, "configurations.joints_deg[1][1]", "joint 2"),
    ([[171, 0, 0, 0, 0, 0]], {}, "configurations.joints_deg[0][0]", "joint 1"),
    (
        [[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 300]],
        {"points": 6, "step_deg": 20},
        "configurations.joints_deg[1]",
        "sweep",
    ),
    ([[0, 0, 0, 0, 0, -300]], {"points": 6, "step_deg": 20, "direction": -1}, "configurations.joints_deg[0]", "sweep"),
    ([[0, 0, 0, 0, 0, 0, 0]], {}, "configurations.joints_deg[0]", "6 joint angles"),
    ([[0, 0, 0, 0, 0, 0], [0, 0]], {}, "configurations.joints_deg[1]", "6 joint angles"),
]


@pytest.mark.parametrize(("configs", "sweep", "where", "says"), LIMITS, ids=[f"{w}-{s}" for _, _, w, s in LIMITS])
async def test_targets_outside_the_cells_limits_are_422_naming_the_field(client, app, configs, sweep, where, says):
    body = {**small_job(), "configurations": {"joints_deg": configs}, "sweep": sweep or {"points": 4, "step_deg": 20}}
    body.pop("validation")
    problem(await client.post("/v1/jobs", json=body), 422, where, says)
    # The same target in validation is named there.
    ok = [[0, 0, 0, 0, 0, 0]]
    body = {**body, "configurations": {"joints_deg": ok}, "validation": {"joints_deg": configs}}
    problem(await client.post("/v1/jobs", json=body), 422, where.replace("configurations", "validation"), says)
    assert await job_count(app) == 0


async def test_a_request_cannot_bring_its_own_model_or_limits(client, app):
    """Limits come from the cell: fields that look like a model or limits are refused by name."""
    from metrology.robot import model_to_dict

    wide = simdata.ha06().model_dict("ha06")
    wide["joint_limits_deg"] = [[-720, 720]] * 6
    smuggled = {
        "joint_limits_deg": wide["joint_limits_deg"],
        "limits": wide["joint_limits_deg"],
        "robot_model": wide,
        "model_doc": wide,
        "plan": {"robot": wide},
        "auto": {"count": 3},
    }
    # Fields the request does not have are refused, each named.
    body = {**small_job(), **smuggled}
    problem(await client.post("/v1/jobs", json=body), 422, "unknown fields", *sorted(smuggled))
    body = {**small_job(), "configurations": {"joints_deg": [[0, 0, 0, 0, 0, 0], [0, 160, 0, 0, 0, 0]]}}
    problem(await client.post("/v1/jobs", json=body), 422, "configurations.joints_deg[1][1]", "[-90.0, 150.0]")
    problem(await client.post("/v1/jobs", json={**small_job(), "robot": wide}), 422)
    assert await job_count(app) == 0
    # Accepted when within the cell's limits; the plan it runs carries the cell's model.
    r = await client.post("/v1/jobs", json=small_job())
    assert r.status_code == 202, r.text
    stored = app.state.ctx.store.get_job(r.json()["id"])["plan"]
    assert stored["robot"] == model_to_dict(app.state.ctx.cell.model)
    assert stored["robot"]["joint_limits_deg"][1] == [-90.0, 150.0]
    await client.post(f"/v1/jobs/{r.json()['id']}/cancel")


# -- server-sent events ------------------------------------------------------------------------
async def test_events_carry_ids_and_replay_exactly_what_was_missed(done):
    app, client, job = done
    url = f"/v1/jobs/{job['id']}/events"
    r = await client.get(url)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    events = parse_sse(r.text)  # the stream ended by itself: the job is over
    ids = [e["id"] for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    kinds = [e["event"] for e in events]
    states = [e["data"]["state"] for e in events if e["event"] == "state"]
    assert states[:2] == ["queued", "running"] and states[-1] == "succeeded"
    npoints = (await client.get(f"/v1/jobs/{job['id']}/points")).json()["total"]
    assert kinds.count("point") == npoints and kinds.count("pose") == 11
    for cut in (ids[0], ids[len(ids) // 2], ids[-2]):
        replay = parse_sse((await client.get(url, headers={"Last-Event-ID": str(cut)})).text)
        assert replay == [e for e in events if e["id"] > cut]
        assert parse_sse((await client.get(url, params={"after": cut})).text) == replay
    assert parse_sse((await client.get(url, headers={"Last-Event-ID": str(ids[-1])})).text) == []
    assert parse_sse((await client.get(url, headers={"Last-Event-ID": "0"})).text) == events
    problem(await client.get(url, headers={"Last-Event-ID": "yesterday"}), 422)


# -- offline -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def truth() -> simdata.Robot:
    return simdata.perturbed(simdata.ha06(), np.random.default_rng(11))


@pytest.fixture(scope="module")
def sweeps(truth) -> tuple[dict, dict]:
    rng = np.random.default_rng(12)
    cal = simdata.sweeps_document(truth, simdata.configurations(rng, 30), rng, prefix="Q1", sigma_mm=0.005)
    val = simdata.sweeps_document(truth, simdata.configurations(rng, 10), rng, prefix="Q2", sigma_mm=0.005)
    return cal, val


async def test_fits_turn_sweeps_into_poses(client, sweeps, truth):
    from service.api.schemas import PosesDoc

    cal, _ = sweeps
    for method in ("ml", "paper"):
        doc = conforms(await client.post("/v1/fits", json=cal, params={"method": method}), PosesDoc)
        assert doc["format"] == "arcpose.poses/1" and doc["method"] == method
        assert [p["id"] for p in doc["poses"]] == [s["id"] for s in cal["sweeps"]]
        for pose, sweep in zip(doc["poses"], cal["sweeps"], strict=True):
            t = truth.fk(sweep["points"][0]["joints_deg"])
            assert np.allclose(pose["position_mm"], t[:3, 3], atol=0.05)
            assert np.allclose(pose["rotation"], t[:3, :3], atol=2e-3)
            assert pose["covariance"] is None or np.array(pose["covariance"]).shape == (6, 6)
    # the same joint fit as a calibration's (no held joints' term): the dashboard checks Table 4 with it
    assert conforms(await client.post("/v1/fits", json=cal), PosesDoc)["fit"]["held_joint_jitter_deg"] == 0
    problem(await client.post("/v1/fits", json=cal, params={"method": "guess"}), 422, "method")


def _with(doc: dict, path: list, value) -> str:
    """JSON text of ``doc`` with the value at ``path`` replaced by a raw JSON token (e.g. NaN)."""
    d = json.loads(json.dumps(doc))
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = "__TOKEN__"
    return json.dumps(d).replace('"__TOKEN__"', value)


async def test_fits_refuse_a_bad_document_naming_the_field(client, sweeps):
    cal, _ = sweeps
    small = {**cal, "sweeps": cal["sweeps"][:2]}
    cases = [
        (["sweeps", 1, "points", 2, "xyz_mm", 1], "NaN", "sweeps[1] (Q1-002).points[2].xyz_mm[1]"),
        (["sweeps", 0, "points", 0, "joints_deg", 3], "Infinity", "sweeps[0] (Q1-001).points[0].joints_deg[3]"),
        (["sweeps", 0, "points"], "[]", "sweeps[0] (Q1-001).points"),
        (["sweeps", 0, "id"], "7", "sweeps[0].id"),
        (["format"], '"arcpose.poses/1"', "format"),
        (["sweeps"], "[]", "sweeps"),
    ]
    for path, token, where in cases:
        r = await client.post("/v1/fits", **nan_body(_with(small, path, token)))
        assert problem(r, 422, where)["where"] == where
    problem(await client.post("/v1/fits", json=[1, 2]), 422)


async def test_calibrations_store_models_that_predict_the_truth(client, sweeps, truth):
    from service.api.schemas import CalibrationOut, ModelOut, ModelPage, PosesDoc

    cal, val = sweeps
    out = conforms(await client.post("/v1/calibrations", json={**cal, "validation": val}), CalibrationOut, 201)
    assert out["model"]["format"] == "arcpose.robot/1" and out["model"]["name"] == "ha06"
    v = out["statistics"]["validation"]
    assert v["after"]["n"] == 10 and v["after"]["position_mm"]["mean"] < 0.05 < v["before"]["position_mm"]["mean"]
    assert out["report"]["format"] == "arcpose.report/1"
    stored = conforms(await client.get(f"/v1/models/{out['model_id']}"), ModelOut)
    assert stored["model"] == out["model"] and stored["source"] == "calibration"

    # Inline robot document, no validation.
    inline = simdata.ha06().model_dict("my-ha06")
    out2 = conforms(await client.post("/v1/calibrations", json={**cal, "robot": inline}), CalibrationOut, 201)
    assert out2["model"]["name"] == "my-ha06" and set(out2["statistics"]) == {"calibration"}
    page = conforms(await client.get("/v1/models"), ModelPage)
    assert page["total"] == 2 and {m["id"] for m in page["items"]} == {out["model_id"], out2["model_id"]}
    assert len((await client.get("/v1/models", params={"limit": 1, "offset": 1})).json()["items"]) == 1

    # The calibrated model predicts the true robot at new configurations.
    q = simdata.configurations(np.random.default_rng(13), 5)
    joints = {"format": "arcpose.joints/1", "joints_deg": q.tolist()}
    pred = conforms(await client.post(f"/v1/models/{out['model_id']}/predict", json=joints), PosesDoc)
    assert len(pred["poses"]) == 5
    for qi, p in zip(q, pred["poses"], strict=True):
        t = truth.fk(qi)
        assert np.allclose(p["position_mm"], t[:3, 3], atol=0.1)
        assert np.allclose(p["rotation"], t[:3, :3], atol=1e-4)
        assert "rms_mm" not in p or p["rms_mm"] is None


async def test_calibrations_and_predict_refuse_bad_input(client, sweeps):
    cal, val = sweeps
    problem(await client.post("/v1/calibrations", json={**cal, "robot": "r2d2"}), 422, "robot")
    bad_robot = simdata.ha06().model_dict("x")
    r = await client.post(
        "/v1/calibrations", **nan_body(_with({**cal, "robot": bad_robot}, ["robot", "links", 1, "a_mm"], "NaN"))
    )
    assert problem(r, 422, "robot.links[1].a_mm")["where"] == "robot.links[1].a_mm"
    r = await client.post(
        "/v1/calibrations",
        **nan_body(_with({**cal, "validation": val}, ["validation", "sweeps", 0, "points", 1, "xyz_mm", 0], "NaN")),
    )
    problem(r, 422, "validation.sweeps[0] (Q2-001).points[1].xyz_mm[0]")
    one_link = {
        "format": "arcpose.robot/1",
        "links": [{"alpha_deg": 0, "a_mm": 0, "d_mm": 0, "theta_deg": 0}],
        "tool": {"phi_deg": 0, "a_mm": 100, "d_mm": 0},
    }
    problem(await client.post("/v1/calibrations", json={**cal, "robot": one_link}), 422, "joints_deg", "has 1")
    mid = (await client.post("/v1/calibrations", json=cal)).json()["model_id"]
    url = f"/v1/models/{mid}/predict"
    problem(await client.post(url, json={"format": "arcpose.joints/1", "joints_deg": [[0, 0, 0, 0, 0]]}), 422, "joints")
    problem(
        await client.post(url, json={"format": "arcpose.joints/1", "joints_deg": [[0, 200, 0, 0, 0, 0]]}),
        422,
        "joint 2",
    )
    problem(
        await client.post(url, **nan_body('{"format": "arcpose.joints/1", "joints_deg": [[0, 0, NaN, 0, 0, 0]]}')),
        422,
        "joints_deg[0][2]",
    )
    problem(await client.post(url, json={"format": "arcpose.sweeps/1"}), 422, "format")


# -- metrics -----------------------------------------------------------------------------------
async def test_metrics_are_prometheus_text_with_arcpose_names(done):
    app, client, job = done
    await wait_idle(app)
    jobs = (await client.get("/v1/jobs")).json()["items"]
    npoints = sum([(await client.get(f"/v1/jobs/{j['id']}/points")).json()["total"] for j in jobs])
    nposes = sum([len((await client.get(f"/v1/jobs/{j['id']}/poses")).json()["items"]) for j in jobs])
    nsucceeded = sum(j["state"] == "succeeded" for j in jobs)
    r = await client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    families = {f.name: f for f in text_string_to_metric_families(r.text)}
    assert families and all(name.startswith("arcpose_") for name in families), sorted(families)
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in families.values() for s in f.samples}
    assert samples[("arcpose_points_measured_total", ())] == npoints
    assert samples[("arcpose_poses_fitted_total", ())] == nposes
    assert samples[("arcpose_jobs", (("state", "succeeded"),))] == nsucceeded >= 1
    assert samples[("arcpose_device_up", (("device", "robot"),))] == 1.0
    assert samples[("arcpose_job_state_changes_total", (("state", "succeeded"),))] == nsucceeded
    key = ("arcpose_http_requests_total", (("method", "GET"), ("route", "/v1/jobs/{job_id}/points"), ("status", "200")))
    assert samples[key] >= 1


def test_terminal_states_are_the_services():
    """The tests' notion of 'over' is the service's own."""
    from service.sequencer.engine import TERMINAL as ENGINE_TERMINAL

    assert set(TERMINAL) == {s.value for s in ENGINE_TERMINAL}


# -- a real uvicorn server ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def latencies(tmp_path_factory):
    """Latencies of GET /v1/jobs/{id} from ``arcpose serve`` (uvicorn in its own process, so the
    client shares no interpreter with it), polled while a 19-sweep job runs: (seconds, state,
    configuration index, total, whether it is measuring) per request. The sim runs 50 times
    faster than real time, so the engine waits on its devices as it would on real ones (the
    instant sim never waits)."""
    import time

    from conftest_api import serve_in_subprocess

    body = small_job(model="geometric", configurations={"planned": {"count": 16, "pool": 40}})
    out = []
    env = {"ARCPOSE_SIM__REAL_TIME_FACTOR": "50"}
    with serve_in_subprocess(tmp_path_factory.mktemp("api-live"), env) as url, httpx.Client(base_url=url) as c:
        jid = c.post("/v1/jobs", json=body).json()["id"]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            t0 = time.perf_counter()
            r = c.get(f"/v1/jobs/{jid}")
            dt = time.perf_counter() - t0
            assert r.status_code == 200, r.text
            j = r.json()
            conf = j["progress"]["configuration"]
            measuring = j["progress"]["point"] is not None and conf["index"] < conf["total"]
            out.append((dt, j["state"], conf["index"], conf["total"], measuring))
            if j["state"] in TERMINAL:
                break
            time.sleep(0.02)
    assert out[-1][1] == "succeeded", out[-1]
    return out


@pytest.mark.slow  # a timed test: bench/load.py and bench/attack.py measure latency; here under -m slow
def test_a_real_server_answers_within_100_ms_while_a_job_measures(latencies):
    """95 % of the answers within 100 ms (the rest allows for a loaded test machine), half within 50."""
    measuring = sorted(dt for dt, state, i, n, point in latencies if state == "running" and point)
    assert len(measuring) >= 20, f"only {len(measuring)} requests while measuring"
    p50, p95 = measuring[len(measuring) // 2], measuring[int(0.95 * (len(measuring) - 1))]
    ms = [round(v * 1000) for v in (p50, p95, measuring[-1])]
    assert p50 < 0.050 and p95 < 0.100, f"p50, p95, max while measuring: {ms} ms"


@pytest.mark.slow  # a timed test: bench/load.py and bench/attack.py measure latency; here under -m slow
def test_a_real_server_answers_within_100_ms_during_the_whole_job(latencies):
    """Identification runs in a worker thread, so the API keeps answering while it runs (99 % within
    100 ms: the rest allows for a loaded test machine, where the GIL is shared with numpy)."""
    running = sorted(dt for dt, state, *_ in latencies if state == "running")
    identifying = [round(dt * 1000) for dt, state, i, n, _ in latencies if state == "running" and i == n]
    p99 = running[int(0.99 * (len(running) - 1))]
    assert p99 < 0.100, f"p99 {round(p99 * 1000)} ms; while identifying: {identifying} ms"


async def test_live_events_reconnect_with_last_event_id_and_end_after_a_terminal_state(live_server):
    with live_server(sim={"real_time_factor": 10.0}) as url:
        async with httpx.AsyncClient(base_url=url, timeout=30) as c:
            jid = (await c.post("/v1/jobs", json=small_job())).json()["id"]
            stream_url = f"/v1/jobs/{jid}/events"

            async def read(headers: dict, stop_after: int | None = None) -> list[dict]:
                got, buf = [], ""
                async with c.stream("GET", stream_url, headers=headers) as r:
                    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
                    async for chunk in r.aiter_text():
                        buf += chunk
                        *blocks, buf = buf.split("\n\n")
                        got += parse_sse("\n\n".join(blocks) + "\n\n") if blocks else []
                        if stop_after is not None and len(got) >= stop_after:
                            return got  # hang up mid-job
                return got  # the server ended the stream

            first = await asyncio.wait_for(read({}, stop_after=12), 30)
            assert any(e["event"] == "point" for e in first)
            # Events go on while nobody listens; then cancel, so the job ends.
            await asyncio.sleep(0.3)

            async def cancel_later():
                await asyncio.sleep(0.5)
                assert (await c.post(f"/v1/jobs/{jid}/cancel")).status_code == 200

            task = asyncio.ensure_future(cancel_later())
            second = await asyncio.wait_for(read({"Last-Event-ID": str(first[-1]["id"])}), 30)
            await task
            assert (await c.get(f"/v1/jobs/{jid}")).json()["state"] == "cancelled"
            full = parse_sse((await c.get(stream_url, headers={"Last-Event-ID": "0"})).text)
    live = first + second
    assert second and second[0]["id"] > first[-1]["id"]
    assert live == full[: len(live)], "the reconnected stream must continue exactly where the first stopped"
    assert [e["event"] for e in full[len(live) :]] in ([], ["result"])  # only the run's summary may follow
    states = [e["data"]["state"] for e in live if e["event"] == "state"]
    assert states[-1] == "cancelled"


async def test_a_check_job_measures_against_a_stored_model_and_keeps_a_history(api):
    """Drift check as a job kind: a few sensitive configurations measured against a stored model,
    a verdict, and the cell's history of checks (GET /v1/checks). Ideal joints: a geometric model is
    then complete, so the robot is "still good" against its own calibration (with real joints a
    geometric model leaves about 0.1 mm, docs/joints.md)."""
    from service.api.schemas import CheckPage, ResultOut

    async with api(sim={"joints": "ideal"}) as (app, client):
        r = await client.post("/v1/jobs", json=small_job(model="geometric"))
        job = await wait_for(client, r.json()["id"])
        assert job["state"] == "succeeded", job
        mid = job["model_id"]
        bad = await client.post("/v1/jobs", json={**small_job(), "kind": "check", "model_id": "nope"})
        problem(bad, 422, "model_id")
        for _ in range(2):
            r = await client.post(
                "/v1/jobs",
                json={**small_job(), "kind": "check", "model_id": mid, "configurations": {"planned": {"count": 5}}},
            )
            assert r.status_code == 202, r.text
            check = await wait_for(client, r.json()["id"])
            assert check["state"] == "succeeded", check
        res = conforms(await client.get(f"/v1/jobs/{check['id']}/result"), ResultOut)
        assert res["check"]["verdict"] == "still-good" and res["check"]["summary"]["n"] == 5
        history = conforms(await client.get("/v1/checks"), CheckPage)["items"]
        assert len(history) == 2 and history[0]["job_id"] == check["id"]
        assert all(h["verdict"] == "still-good" and 0 < h["max_error_mm"] < 0.1 for h in history)
        await wait_idle(app)


async def test_the_cell_loop_thread_ends_with_the_app(api):
    """The devices and the runner live on a loop thread of the app's own: it runs a job while
    the app serves, and it is gone (and the robot disconnected) once the lifespan ends."""
    import threading

    def cell_threads() -> list[str]:
        return [t.name for t in threading.enumerate() if t.name.startswith("cell-")]

    before = cell_threads()
    async with api() as (app, client):
        ctx = app.state.ctx
        assert cell_threads() == [*before, f"cell-{ctx.settings.cell}"]
        jid = (await client.post("/v1/jobs", json=small_job())).json()["id"]
        assert (await wait_for(client, jid))["state"] == "succeeded"
        robot = ctx.cell.robot
    assert cell_threads() == before
    assert robot.state.value == "disconnected"


async def test_report_plots_off_keeps_every_document_and_writes_no_png(api):
    """``report_plots = false``: a calibration job's folder has its documents and no PNG (the
    shared finished job above, with the default, has both)."""
    async with api(report_plots=False) as (_, client):
        jid = (await client.post("/v1/jobs", json=small_job(model="geometric"))).json()["id"]
        assert (await wait_for(client, jid))["state"] == "succeeded"
        files = (await client.get(f"/v1/jobs/{jid}/report")).json()["files"]
        assert {"report.json", "model_calibrated.json", "accuracy_map.json", "provenance.json"} <= set(files)
        assert not [f for f in files if f.endswith(".png")], files
