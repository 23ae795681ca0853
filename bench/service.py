"""Latency and resident memory of the REST service, against a bare FastAPI app on the same uvicorn.

Everything runs on loopback on this machine, as subprocesses that this script starts and stops:

- the service: ``arcpose serve`` on the sim cell (SQLite in a temporary folder, WAL with
  ``synchronous=FULL``), ``--log-level warning``;
- the baseline: a bare FastAPI app (``--bare PORT``, below) served by the same uvicorn with the
  same log level: one trivial ``GET /v1/jobs/{id}`` returning a constant document, and an SSE
  route that broadcasts timestamped events to every subscriber from an in-memory queue.

Figures, each printed with the baseline's and as a ratio of it:

- ``GET /v1/jobs/{id}`` at a steady request rate (open loop: latency counts from the scheduled
  send time, so a stall delays every request behind it), p50 and p99; on an idle service (the
  cell holds a paused job) and while a job measures;
- SSE fan-out: ``--clients`` clients follow one job's events; for every point, the time from its
  commit (the point's ``measured_at``, taken just before the commit) to its receipt at each
  client, p50 and p99. The baseline publishes as many events at the same mean interval;
- the service's resident memory (VmRSS; peak VmHWM) idle (goal < 200 MB), during a
  112-configuration job (56 + 56 planned, instant sim; goal < 300 MB), and after 1,000 stored
  jobs, then 1,000 more (created, read and cancelled through the API while the cell is held
  by a paused job): the second thousand must not add memory (goal < 5 MB: no retained state).

    python bench/service.py [--rate 50] [--seconds 10] [--clients 50] [--check]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (sets sys.path)
from _common import ROOT, Goals

IDLE_GOAL_MB = 200.0
JOB_GOAL_MB = 300.0
GROWTH_GOAL_MB = 5.0
RTF = 20.0  # the latency runs' sim: a point about every 60 ms


# -- processes ------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process, MB."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = float(value.split()[0]) / 1024.0
    return fields["VmRSS"], fields["VmHWM"]


class Proc:
    def __init__(self, name: str, cmd: list[str], port: int, cwd: Path, env: dict[str, str] | None = None):
        self.name, self.port = name, port
        self.log = (cwd / f"{name}.log").open("w")
        self.p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{port}"

    def wait_up(self, path: str, timeout_s: float = 60.0) -> Proc:
        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.p.returncode}; see {self.log.name}")
            try:
                if httpx.get(self.url + path, timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"{self.name} did not answer {path} in {timeout_s} s")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self.log.close()


def start_service(work: Path, name: str, rtf: float | None) -> Proc:
    work.mkdir(parents=True, exist_ok=True)
    sim = f"real_time_factor = {rtf}\n" if rtf else ""
    (work / "cell.toml").write_text(
        f'cell = "bench"\ndatabase_url = "sqlite:///{work / "arcpose.sqlite"}"\ndata_dir = "{work / "data"}"\n'
        f"[sim]\nseed = 0\n{sim}"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCPOSE_")}
    env["PYTHONPATH"] = str(ROOT)
    port = free_port()
    script = Path(sys.executable).with_name("arcpose")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "service.cli"]
    cmd += ["serve", "--config", str(work / "cell.toml"), "--port", str(port), "--log-level", "warning"]
    return Proc(name, cmd, port, work, env).wait_up("/v1/health")


def start_bare(work: Path) -> Proc:
    port = free_port()
    return Proc("bare", [sys.executable, __file__, "--bare", str(port)], port, work).wait_up("/v1/health")


# -- the baseline app ----------------------------------------------------------------------------


def bare_app():
    from fastapi import FastAPI
    from fastapi.responses import StreamingResponse

    app = FastAPI()
    subscribers: set[asyncio.Queue] = set()
    doc = {"id": "0" * 36, "state": "running", "progress": {"configuration": {"index": 3, "total": 10}}}

    @app.get("/v1/health")
    def health() -> dict:
        return {"status": "ok"}

    @app.get("/v1/jobs/{job_id}")
    def job(job_id: str) -> dict:
        return doc

    @app.get("/events")
    async def events():
        q: asyncio.Queue = asyncio.Queue()
        subscribers.add(q)

        async def stream():
            try:
                yield ": subscribed\n\n"
                while True:
                    data = await q.get()
                    if data is None:
                        return
                    yield f"id: {data['seq']}\nevent: point\ndata: {json.dumps(data)}\n\n"
            finally:
                subscribers.discard(q)

        return StreamingResponse(stream(), media_type="text/event-stream")

    @app.post("/publish")
    async def publish(n: int, interval_s: float) -> dict:
        async def run() -> None:
            t0 = time.monotonic()
            for k in range(n):
                await asyncio.sleep(max(0.0, t0 + k * interval_s - time.monotonic()))
                for q in list(subscribers):
                    q.put_nowait({"seq": k + 1, "t": time.time()})
            for q in list(subscribers):
                q.put_nowait(None)

        asyncio.get_running_loop().create_task(run())
        return {"subscribers": len(subscribers)}

    return app


def serve_bare(port: int) -> None:
    import uvicorn

    uvicorn.run(bare_app(), host="127.0.0.1", port=port, log_level="warning", timeout_graceful_shutdown=10)


# -- load -----------------------------------------------------------------------------------------


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    if not v:
        return math.nan
    return v[min(len(v) - 1, max(0, math.ceil(q / 100.0 * len(v)) - 1))]


async def steady_gets(url: str, path: str, rate: float, seconds: float) -> tuple[list[float], int]:
    """Open-loop GETs at ``rate`` per second; latency from each request's scheduled time (s)."""
    import httpx

    n = int(rate * seconds)
    lat: list[float] = []
    errors = 0
    async with httpx.AsyncClient(base_url=url, limits=httpx.Limits(max_connections=64), timeout=30.0) as client:
        for _ in range(20):  # warm the connections and the route
            await client.get(path)

        async def one(at: float) -> None:
            nonlocal errors
            try:
                r = await client.get(path)
                if r.status_code != 200:
                    errors += 1
            except httpx.HTTPError:
                errors += 1
                return
            lat.append(time.perf_counter() - at)

        t0 = time.perf_counter() + 0.05
        tasks = []
        for k in range(n):
            at = t0 + k / rate
            await asyncio.sleep(max(0.0, at - time.perf_counter()))
            tasks.append(asyncio.create_task(one(at)))
        await asyncio.gather(*tasks)
    return lat, errors


async def follow(url: str, path: str, clients: int, ready: asyncio.Event, timeout_s: float) -> list[list[tuple]]:
    """``clients`` SSE readers of ``path``: for each, (receipt time, event data) of every point."""
    import httpx

    got: list[list[tuple]] = [[] for _ in range(clients)]
    connected = 0

    async def reader(k: int, client: httpx.AsyncClient) -> None:
        nonlocal connected
        async with client.stream("GET", path) as resp:
            connected += 1
            if connected == clients:
                ready.set()
            kind = None
            async for line in resp.aiter_lines():
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind == "point":
                    got[k].append((time.time(), json.loads(line[6:])))

    limits = httpx.Limits(max_connections=clients + 4)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=httpx.Timeout(timeout_s)) as client:
        await asyncio.wait_for(asyncio.gather(*(reader(k, client) for k in range(clients))), timeout_s)
    return got


# -- the service's scenarios -----------------------------------------------------------------------


def configs(count: int) -> list[list[float]]:
    """Configurations the service's seed-0 sim tracker sees (as tests/test_durability.py)."""
    import numpy as np

    from metrology import planning
    from metrology.robot import builtin_model
    from sim.cell import make_sim_cell

    at = make_sim_cell("ha06", seed=0).tracker_position_mm()
    view = planning.View(at, math.radians(20.0))
    q = planning.candidates(builtin_model("ha06"), count, planning.SweepSpec(), view, np.random.default_rng(0))
    return np.degrees(q).tolist()


def job_body(n: int) -> dict[str, Any]:
    return {"robot": "ha06", "configurations": {"joints_deg": configs(n)}, "settle_s": 0.05}


def wait_state(c, job_id: str, states: set[str], timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/v1/jobs/{job_id}").json()
        if j["state"] in states:
            return j
        time.sleep(0.05)
    raise RuntimeError(f"job {job_id} not in {states} after {timeout_s} s")


def hold_cell(c) -> str:
    """A job that runs and is then paused: it holds the cell (one active job per cell), so the
    jobs queued after it stay queued until it is cancelled."""
    job_id = c.post("/v1/jobs", json=job_body(10)).json()["id"]
    wait_state(c, job_id, {"running"}, 30)
    for _ in range(100):  # claimed as running a moment before its engine exists: 409 until then
        r = c.post(f"/v1/jobs/{job_id}/pause")
        if r.status_code != 409:
            break
        time.sleep(0.05)
    assert r.status_code == 200, r.text
    wait_state(c, job_id, {"paused"}, 30)
    return job_id


def epoch(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


def service_latency(svc: Proc, args) -> dict[str, Any]:
    import httpx

    out: dict[str, Any] = {}
    with httpx.Client(base_url=svc.url, timeout=30.0) as c:
        blocker = hold_cell(c)
        out["get_idle"] = asyncio.run(steady_gets(svc.url, f"/v1/jobs/{blocker}", args.rate, args.seconds))

        # SSE fan-out: the job is queued behind the paused one while the clients connect
        job_id = c.post("/v1/jobs", json=job_body(args.configs)).json()["id"]

        async def fan_out():
            ready = asyncio.Event()
            task = asyncio.create_task(follow(svc.url, f"/v1/jobs/{job_id}/events", args.clients, ready, 300))
            await asyncio.wait_for(ready.wait(), 60)
            await asyncio.sleep(0.5)
            await asyncio.to_thread(c.post, f"/v1/jobs/{blocker}/cancel")
            return await task

        got = asyncio.run(fan_out())
        final = wait_state(c, job_id, {"succeeded", "failed", "cancelled"}, 120)
        points = c.get(f"/v1/jobs/{job_id}/points", params={"limit": 5000}).json()["items"]
        committed = {(p["sweep"], p["pass"], p["point"], p["attempt"]): epoch(p["measured_at"]) for p in points}
        lat = [t - committed[(d["sweep"], d["pass"], d["point"], d["attempt"])] for per in got for t, d in per]
        times = sorted(committed.values())
        out["sse"] = lat
        out["sse_points"] = len(points)
        out["sse_complete"] = all(len(per) == len(points) for per in got)
        out["sse_interval_s"] = (times[-1] - times[0]) / max(1, len(times) - 1)
        out["sse_job"] = final["state"]

        # GET while a job measures (one long enough to outlast the run)
        job_id = c.post("/v1/jobs", json=job_body(3 * args.configs)).json()["id"]
        wait_state(c, job_id, {"running"}, 30)
        out["get_busy"] = asyncio.run(steady_gets(svc.url, f"/v1/jobs/{job_id}", args.rate, args.seconds))
        out["get_busy_state"] = c.get(f"/v1/jobs/{job_id}").json()["state"]
        wait_state(c, job_id, {"succeeded", "failed", "cancelled"}, 120)
    return out


def stored_jobs(svc: Proc, batches: int, per_batch: int) -> list[float]:
    """RSS (MB) before and after each batch of jobs created, read and cancelled through the API."""
    import httpx

    rss = []
    body = job_body(10)
    with httpx.Client(base_url=svc.url, timeout=30.0) as c:
        blocker = hold_cell(c)
        for k in range(20):  # warm every route used below
            j = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": f"warm-{k}"}).json()
            c.get(f"/v1/jobs/{j['id']}")
            c.post(f"/v1/jobs/{j['id']}/cancel")
        rss.append(rss_mb(svc.p.pid)[0])
        for b in range(batches):

            async def batch(b: int = b) -> None:
                sem = asyncio.Semaphore(8)
                async with httpx.AsyncClient(base_url=svc.url, timeout=60.0) as ac:

                    async def one(k: int) -> None:
                        async with sem:
                            r = await ac.post("/v1/jobs", json=body, headers={"Idempotency-Key": f"b{b}-{k}"})
                            job_id = r.json()["id"]
                            await ac.get(f"/v1/jobs/{job_id}")
                            await ac.get(f"/v1/jobs/{job_id}/points")
                            await ac.post(f"/v1/jobs/{job_id}/cancel")

                    await asyncio.gather(*(one(k) for k in range(per_batch)))
                    await ac.get("/v1/jobs", params={"limit": 500})
                    await ac.get("/metrics")

            asyncio.run(batch())
            rss.append(rss_mb(svc.p.pid)[0])
        c.post(f"/v1/jobs/{blocker}/cancel")
        total = c.get("/v1/jobs", params={"limit": 1}).json()["total"]
    print(f"  stored jobs: {total}")
    return rss


def big_job(svc: Proc) -> dict[str, float]:
    import httpx

    idle, _ = rss_mb(svc.p.pid)
    body = {
        "robot": "ha06",
        "configurations": {"planned": {"count": 56}},
        "sweep": {"points": 6, "step_deg": 20},
        "validation": {"planned": {"count": 56}},
    }
    peak_sampled = idle
    with httpx.Client(base_url=svc.url, timeout=30.0) as c:
        t0 = time.perf_counter()
        job_id = c.post("/v1/jobs", json=body).json()["id"]
        state = "queued"
        while state in ("queued", "running"):
            peak_sampled = max(peak_sampled, rss_mb(svc.p.pid)[0])
            time.sleep(0.05)
            state = c.get(f"/v1/jobs/{job_id}").json()["state"]
            if time.perf_counter() - t0 > 600:
                raise RuntimeError("the 112-configuration job took over 600 s")
        job = c.get(f"/v1/jobs/{job_id}").json()
        points = c.get(f"/v1/jobs/{job_id}/points", params={"limit": 1}).json()["total"]
    after, hwm = rss_mb(svc.p.pid)
    return {
        "idle": idle,
        "peak": max(peak_sampled, hwm),
        "after": after,
        "seconds": time.perf_counter() - t0,
        "state": job["state"],
        "sweeps": job["progress"]["configuration"]["total"],
        "points": points,
    }


def bare_latency(bare: Proc, args, n_events: int, interval_s: float) -> dict[str, Any]:
    import httpx

    out: dict[str, Any] = {"get": asyncio.run(steady_gets(bare.url, "/v1/jobs/x", args.rate, args.seconds))}

    async def fan_out():
        ready = asyncio.Event()
        task = asyncio.create_task(follow(bare.url, "/events", args.clients, ready, 300))
        await asyncio.wait_for(ready.wait(), 60)
        await asyncio.sleep(0.5)
        async with httpx.AsyncClient(base_url=bare.url) as c:
            await c.post("/publish", params={"n": n_events, "interval_s": interval_s})
        return await task

    got = asyncio.run(fan_out())
    out["sse"] = [t - d["t"] for per in got for t, d in per]
    out["sse_complete"] = all(len(per) == n_events for per in got)
    return out


# -- report ---------------------------------------------------------------------------------------


def ms(v: float) -> str:
    return f"{v * 1e3:.2f} ms"


def ratio_lines(label: str, service: list[float], bare: list[float]) -> None:
    for q in (50, 99):
        s, b = pct(service, q), pct(bare, q)
        print(f"  {label} p{q}: {ms(s)} vs bare {ms(b)}: x{s / b:.2f}")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=50.0, help="GET requests per second (default 50)")
    p.add_argument("--seconds", type=float, default=10.0, help="length of each steady GET run (default 10)")
    p.add_argument("--clients", type=int, default=50, help="SSE clients (default 50)")
    p.add_argument("--configs", type=int, default=10, help="configurations of the latency jobs (default 10)")
    p.add_argument("--jobs", type=int, default=1000, help="jobs per stored-jobs batch (default 1000)")
    p.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    p.add_argument("--bare", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.bare:
        serve_bare(args.bare)
        return 0

    goals = Goals()
    print(
        f"arcpose service bench: {os.cpu_count()} CPUs, loopback, GET at {args.rate:g}/s for {args.seconds:g} s, "
        f"{args.clients} SSE clients, sim at x{RTF:g} real time, SQLite (WAL, synchronous=FULL)"
    )
    with tempfile.TemporaryDirectory(prefix="arcpose-bench-") as tmp:
        work = Path(tmp)
        procs: list[Proc] = []
        try:
            svc = start_service(work / "latency", "service", RTF)
            procs.append(svc)
            idle_fresh, _ = rss_mb(svc.p.pid)
            s = service_latency(svc, args)
            growth = stored_jobs(svc, 2, args.jobs)
            svc.stop()

            bare = start_bare(work)
            procs.append(bare)
            b = bare_latency(bare, args, s["sse_points"], s["sse_interval_s"])
            bare_rss, _ = rss_mb(bare.p.pid)
            bare.stop()

            mem_svc = start_service(work / "memory", "service-instant", None)
            procs.append(mem_svc)
            time.sleep(1.0)
            big = big_job(mem_svc)
            mem_svc.stop()
        finally:
            for pr in procs:
                pr.stop()

    get_idle, err_idle = s["get_idle"]
    get_busy, err_busy = s["get_busy"]
    get_bare, err_bare = b["get"]
    print(
        f"GET /v1/jobs/{{id}} at {args.rate:g}/s ({len(get_idle)} requests per run; "
        f"errors {err_idle}/{err_busy}/{err_bare})"
    )
    ratio_lines("idle service", get_idle, get_bare)
    ratio_lines(f"during a job ({s['get_busy_state']} at the end)", get_busy, get_bare)
    print(
        f"SSE fan-out, {args.clients} clients x {s['sse_points']} points, one every {ms(s['sse_interval_s'])} "
        f"(job {s['sse_job']}; every client got every point: service {s['sse_complete']}, bare {b['sse_complete']})"
    )
    ratio_lines("commit to receipt", s["sse"], b["sse"])
    print("resident memory (no goals in issue 4 for latency; these are its memory goals)")
    print("  " + goals.check("idle RSS, MB", idle_fresh, f"< {IDLE_GOAL_MB:g}", idle_fresh < IDLE_GOAL_MB))
    print(f"  bare app idle RSS {bare_rss:.0f} MB: service x{idle_fresh / bare_rss:.2f}")
    print(
        f"  112-configuration job ({big['sweeps']} sweeps, {big['points']} points, {big['state']}, "
        f"{big['seconds']:.0f} s, instant sim): idle {big['idle']:.0f} MB, after {big['after']:.0f} MB"
    )
    print("  " + goals.check("peak RSS during it, MB", big["peak"], f"< {JOB_GOAL_MB:g}", big["peak"] < JOB_GOAL_MB))
    print(
        f"  RSS with 0 / {args.jobs} / {2 * args.jobs} more stored jobs: "
        + " / ".join(f"{v:.1f}" for v in growth)
        + " MB"
    )
    second = growth[2] - growth[1]
    print(
        "  "
        + goals.check(
            f"growth over the second {args.jobs}, MB", second, f"< {GROWTH_GOAL_MB:g}", second < GROWTH_GOAL_MB
        )
    )
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
