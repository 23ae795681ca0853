"""Load: mixed GET traffic and SSE subscribers against a real server while a sim job measures;
and two instances claiming 200 queued jobs of 4 cells on one PostgreSQL.

Part 1 (loopback only; the server is an ``arcpose serve`` subprocess on the sim cell, SQLite in a
temporary folder, sim real-time factor ``--rtf``, settle 0.05 s):

- loaded: a long job runs while ``--clients`` clients send ``--rate`` requests/s in all (open
  loop: each client keeps its own schedule, a latency counts from the scheduled send time) of
  mixed GETs (job, job list, points page, poses, cell, health, robots), and ``--sse`` clients
  follow the job's event stream, for ``--seconds`` s. Figures: requests, errors (a non-200 or a
  transport error; an SSE stream that ends early), p50/p99/max latency, SSE events received,
  and the job's pace (goal: within 10 %; issue 14: within 1.05x in each of ``--runs`` runs);
- unloaded: then the same job (the same configurations in the same order) runs alone until it
  has passed the sweeps that the loaded one measured inside the load window. The pace is paired:
  the loaded job's time from the first point of each of those sweeps to the first point of the
  next (its points and the move on) summed, over the same sum for the unloaded run; printed as
  each run's time per point over those sweeps. (Different sweeps take different moves, so a
  window over other sweeps would compare different work.)
- the bare baseline (issue 14): a FastAPI app on the same uvicorn whose one route reads one row by
  primary key from SQLite (the loaded run's job document), at the same offered rate from as many
  clients, for as long; the service's ``GET /v1/jobs/{id}`` p99 over the baseline's (goal: 3x).

- identification under load (issue 14; skipped with ``--no-identify``): a job of 112
  configurations (sim real-time factor 200) is measured to its last two, then ``--rate`` GETs/s
  of ``GET /v1/jobs/{id}`` run through its identification; the p99 of the requests scheduled
  while it identified, over the last run's bare baseline p99 (goal: 3x).

Part 2 (PostgreSQL; skipped with ``--no-pg``): 200 queued jobs round robin over 4 cells, two
claimer processes (each its own Store, as two service instances) race ``claim_next`` over the
cells until none is queued (the claimer of ``tests/test_store.py``). Figures: claims per
process, double claims, lost jobs (goal: 0 and 0).

    python bench/load.py [--seconds 60] [--rate 200] [--clients 20] [--sse 50] [--runs 1]
        [--worker process|thread] [--no-pg] [--check]

Everything stops by itself: the server is killed at the end, the claimers exit when no job is
queued.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (sets sys.path: the package and tests/)
import httpx
from _common import ROOT
from crash import PgDatabase, make_server
from lean_http import HTTPError as LeanHTTPError
from lean_http import LeanClient
from test_durability import _body, _configs

RTF = 20.0
POINTS = 6
TIMING_GOAL = 0.10
PACE_GOAL = 1.05  # issue 14: the job's time per point under load within 1.05x of the unloaded run
API_GOAL = 3.0  # issue 14: GET /v1/jobs/{id} p99 within 3x the bare baseline's
IDENT_CONFIGS = 112  # issue 14: a job of this size identifies while the API is loaded
IDENT_RTF = 200.0  # its sim's real-time factor (to reach the identification soon)
MIN_POINT_S = 0.05  # s, the least a point can take (its settle time): sizes the loaded job
IDENT_LOAD_S = 180.0  # s of load at most: identification at nice 10 yields the CPU to the API (30 s was too short)


def cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (s)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """This process's user + system CPU time so far (s): the load generator's."""
    t = os.times()
    return t.user + t.system


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def _t(p: dict[str, Any]) -> float:
    return datetime.fromisoformat(p["measured_at"]).timestamp()


def per_point_s(points: list[dict[str, Any]], since: float | None = None, until: float | None = None) -> dict:
    """Mean interval between consecutive points (moves between sweeps included), and the median
    within a sweep, over the points measured in ``[since, until]`` (epoch s)."""
    ts = sorted(_t(p) for p in points if (since is None or _t(p) >= since) and (until is None or _t(p) <= until))
    if len(ts) < 2:
        raise AssertionError(f"only {len(ts)} points in the window")
    by_sweep: dict[tuple, list[float]] = {}
    for p in points:
        if (since is None or _t(p) >= since) and (until is None or _t(p) <= until):
            by_sweep.setdefault((p["sweep"], p["pass"]), []).append(_t(p))
    within = [b - a for v in by_sweep.values() for a, b in zip(sorted(v), sorted(v)[1:], strict=False)]
    return {"n": len(ts), "mean_s": (ts[-1] - ts[0]) / (len(ts) - 1), "in_sweep_median_s": statistics.median(within)}


def sweep_steps(points: list[dict[str, Any]]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """Per pair of consecutive sweeps ``(s, next)`` in the order they were measured: the time of
    ``s``'s first point (epoch s), the time from it to ``next``'s first point (s; ``s``'s points and
    the move to ``next``), and ``s``'s point count."""
    first: dict[str, float] = {}
    count: Counter[str] = Counter()
    for p in points:
        t = _t(p)
        first[p["sweep"]] = min(first.get(p["sweep"], t), t)
        count[p["sweep"]] += 1
    order = sorted(first, key=first.__getitem__)
    return {(a, b): (first[a], first[b] - first[a], count[a]) for a, b in zip(order, order[1:], strict=False)}


def paired_pace(loaded: list[dict[str, Any]], unloaded: list[dict[str, Any]], window: tuple[float, float]) -> dict:
    """The loaded job's time over the sweeps it measured wholly inside ``window`` (epoch s), against
    the unloaded run's time over the same sweeps and moves (the same configurations in the same
    order): their ratio, and each run's time per point over them (s)."""
    lo, un = sweep_steps(loaded), sweep_steps(unloaded)
    keys = [k for k, (t0, d, _) in lo.items() if window[0] <= t0 and t0 + d <= window[1] and k in un]
    if len(keys) < 2:
        raise AssertionError(f"only {len(keys)} sweeps measured in both runs within the window")
    n = sum(lo[k][2] for k in keys)
    t_lo, t_un = sum(lo[k][1] for k in keys), sum(un[k][1] for k in keys)
    return {"sweeps": len(keys), "points": n, "loaded_s": t_lo / n, "unloaded_s": t_un / n, "ratio": t_lo / t_un}


def _points(c: httpx.Client, job_id: str) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    while True:
        page = c.get(f"/v1/jobs/{job_id}/points", params={"limit": 5000, "offset": len(out)}).json()
        out += page["items"]
        if len(out) >= page["total"] or not page["items"]:
            return out


def _start_job(c: httpx.Client, configs: int) -> str:
    r = c.post("/v1/jobs", json=_body(_configs(configs)))
    r.raise_for_status()
    job_id = r.json()["id"]
    deadline = time.monotonic() + 60
    while c.get(f"/v1/jobs/{job_id}/points", params={"limit": 1}).json()["total"] < 2:
        if time.monotonic() > deadline:
            raise AssertionError("the job measured nothing in 60 s")
        time.sleep(0.05)
    return job_id


def _run_until(c: httpx.Client, configs: int, sweeps: int, timeout_s: float) -> str:
    """A job of ``configs`` configurations, alone, until ``sweeps`` of them are done; then cancelled."""
    job_id = _start_job(c, configs)
    deadline = time.monotonic() + timeout_s
    while c.get(f"/v1/jobs/{job_id}").json()["progress"]["configuration"]["index"] < sweeps:
        if time.monotonic() > deadline:
            raise AssertionError(f"the unloaded job did not reach {sweeps} sweeps in {timeout_s:.0f} s")
        time.sleep(0.2)
    _cancel(c, job_id)
    return job_id


def _cancel(c: httpx.Client, job_id: str) -> None:
    c.post(f"/v1/jobs/{job_id}/cancel")
    deadline = time.monotonic() + 30
    while c.get(f"/v1/jobs/{job_id}").json()["state"] not in ("cancelled", "succeeded", "failed", "interrupted"):
        if time.monotonic() > deadline:
            raise AssertionError("the job did not end after cancel")
        time.sleep(0.05)


# -- the load ---------------------------------------------------------------------------------------


async def _client(
    base: str,
    paths: list[str],
    rate: float,
    seconds: float,
    offset: float,
    out: dict,
    stop: asyncio.Event | None = None,
) -> None:
    """Open-loop GETs of ``paths`` in turn at ``rate`` per s for ``seconds`` (or until ``stop``)."""
    interval = 1.0 / rate
    c = LeanClient(base, connections=4, timeout=10.0)
    try:
        t0 = time.perf_counter() + offset
        k = 0
        pending: set[asyncio.Task] = set()

        async def one(path: str, scheduled: float) -> None:
            try:
                status = await c.get(path)
                if status != 200:
                    out["errors"].append(f"{path}: {status}")
            except LeanHTTPError as exc:
                out["errors"].append(f"{path}: {exc}")
                return
            dt = time.perf_counter() - scheduled
            out["latency"].append(dt)
            out["by_path"].setdefault(path, []).append(dt)
            out.setdefault("timed", []).append((scheduled, dt))

        while True:
            scheduled = t0 + k * interval
            if scheduled - (t0 - offset) > seconds or (stop is not None and stop.is_set()):
                break
            delay = scheduled - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            task = asyncio.create_task(one(paths[k % len(paths)], scheduled))
            pending.add(task)
            task.add_done_callback(pending.discard)
            out["sent"] += 1
            k += 1
        if pending:
            await asyncio.gather(*pending)
    finally:
        await c.close()


@contextmanager
def _frozen_heap() -> Iterator[None]:
    """The load generator's own heap frozen while it times requests (for the service's run and the
    baseline's alike): a full collection of this process's objects (the bench's modules, clients,
    results) would pause its loop, and that pause would count as the servers' latency."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


async def _subscriber(base: str, job_id: str, stop: asyncio.Event, out: dict) -> None:
    try:
        async with httpx.AsyncClient(base_url=base, timeout=httpx.Timeout(30.0, connect=5.0)) as c:
            async with c.stream("GET", f"/v1/jobs/{job_id}/events") as resp:
                if resp.status_code != 200:
                    out["sse_errors"].append(f"status {resp.status_code}")
                    return
                out["sse_connected"] += 1
                async for line in resp.aiter_lines():
                    if line.startswith("event: "):
                        out["sse_events"] += 1
                    if stop.is_set():
                        return
        if not stop.is_set():
            out["sse_errors"].append("the stream ended before the load did")
    except httpx.HTTPError as exc:
        if not stop.is_set():
            out["sse_errors"].append(f"{type(exc).__name__}: {exc}")


def _readers(base: str, job_id: str, sse: int, connected, stop, results) -> None:
    """A process of its own for the ``sse`` event-stream readers (parsing 50 streams took the
    readers 0.11-0.14 of a core in this bench's CPU line; in the GETs' loop it would delay them): connects
    them, sets ``connected``, reads until ``stop``, and puts its counts on ``results``."""

    async def run() -> None:
        out: dict[str, Any] = {"sse_events": 0, "sse_connected": 0, "sse_errors": []}
        done = asyncio.Event()
        subs = [asyncio.create_task(_subscriber(base, job_id, done, out)) for _ in range(sse)]
        deadline = time.monotonic() + 15
        while out["sse_connected"] + len(out["sse_errors"]) < sse and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        connected.set()
        while not stop.is_set():
            await asyncio.sleep(0.05)
        done.set()
        await asyncio.sleep(0.3)
        for t in subs:
            t.cancel()
        await asyncio.gather(*subs, return_exceptions=True)
        out["cpu_s"] = _own_cpu_s()
        results.put(out)

    asyncio.run(run())


async def _load(base: str, job_id: str, rate: float, clients: int, seconds: float) -> dict:
    """The timed GETs: ``rate`` per s in all from ``clients`` open-loop clients for ``seconds``."""
    out: dict[str, Any] = {"sent": 0, "latency": [], "by_path": {}, "errors": []}
    paths = [
        f"/v1/jobs/{job_id}",
        "/v1/jobs?limit=20",
        f"/v1/jobs/{job_id}/points?limit=50",
        "/v1/cell",
        f"/v1/jobs/{job_id}/poses",
        "/v1/health",
        "/v1/robots",
    ]
    per = rate / clients
    t_start = time.time()
    await asyncio.gather(
        *(
            _client(base, paths[k % len(paths) :] + paths[: k % len(paths)], per, seconds, k / rate, out)
            for k in range(clients)
        )
    )
    t_end = time.time()
    out["window"] = (t_start, t_end)
    return out


def part_load(
    tmp: Path, seconds: float, rate: float, clients: int, sse: int, rtf: float, worker: str = "process"
) -> dict[str, Any]:
    srv = make_server(tmp / "server", f"sqlite:///{tmp / 'load.sqlite'}", rtf, probe=False, worker=worker)
    srv.start()
    try:
        # loaded: a job long enough to outlast the load even at MIN_POINT_S a point (a settle time)
        configs = min(2000, math.ceil((seconds + 10.0) / (POINTS * MIN_POINT_S)) + 4)
        with srv.client() as c:
            job = _start_job(c, configs)
        mp = multiprocessing.get_context("fork")  # before this process runs an event loop
        connected, stop, results = mp.Event(), mp.Event(), mp.Queue()
        readers = mp.Process(target=_readers, args=(srv.url, job, sse, connected, stop, results), daemon=True)
        readers.start()
        connected.wait(20)
        pids = {"api": srv.pid} | ({"worker": srv.worker_pid()} if worker == "process" else {})
        pids["SSE readers"] = readers.pid
        cpu0 = {k: cpu_s(v) for k, v in pids.items()} | {"GET clients": _own_cpu_s()}
        with _frozen_heap():
            out = asyncio.run(_load(srv.url, job, rate, clients, seconds))
        cpu1 = {k: cpu_s(v) for k, v in pids.items()} | {"GET clients": _own_cpu_s()}
        stop.set()
        out |= results.get(timeout=30)
        readers.join(10)
        span = out["window"][1] - out["window"][0]
        cpu = {k: (cpu1[k] - cpu0[k]) / span for k in cpu0}
        with srv.client() as c:
            state = c.get(f"/v1/jobs/{job}").json()["state"]
            _cancel(c, job)
            loaded_points = _points(c, job)
            loaded = per_point_s(loaded_points, *out["window"])
            # unloaded: the same configurations in the same order, alone, past the sweeps the load saw
            steps = sweep_steps(loaded_points)
            inside = [i for i, (t0, d, _) in enumerate(steps.values()) if t0 + d <= out["window"][1]]
            twin = _run_until(c, configs, (inside[-1] if inside else 0) + 3, 3 * seconds + 60.0)
            twin_points = _points(c, twin)
            unloaded = per_point_s(twin_points)
            pace = paired_pace(loaded_points, twin_points, out["window"])
        lat = out["latency"]
        job_lat = out["by_path"].get(f"/v1/jobs/{job}", [])
        with srv.client() as c:
            job_doc = c.get(f"/v1/jobs/{job}").json()
        return {
            "job_id": job,
            "job_doc": job_doc,
            "job_route_answered": len(job_lat),
            "job_route_p50_ms": 1000 * _pct(job_lat, 0.50),
            "job_route_p99_ms": 1000 * _pct(job_lat, 0.99),
            "seconds": out["window"][1] - out["window"][0],
            "requests": out["sent"],
            "answered": len(lat),
            "rate": len(lat) / (out["window"][1] - out["window"][0]),
            "errors": len(out["errors"]),
            "error_examples": out["errors"][:5],
            "p50_ms": 1000 * _pct(lat, 0.50),
            "p99_ms": 1000 * _pct(lat, 0.99),
            "max_ms": 1000 * max(lat) if lat else math.nan,
            "sse_connected": out["sse_connected"],
            "sse_events": out["sse_events"],
            "sse_errors": len(out["sse_errors"]),
            "sse_error_examples": out["sse_errors"][:5],
            "job_state_during_load": state,
            "unloaded_per_point_s": pace["unloaded_s"],
            "loaded_per_point_s": pace["loaded_s"],
            "unloaded_in_sweep_s": unloaded["in_sweep_median_s"],
            "loaded_in_sweep_s": loaded["in_sweep_median_s"],
            "timing_ratio": pace["ratio"],
            "paired_sweeps": pace["sweeps"],
            "points_loaded": pace["points"],
            "cpu": cpu,
            "p99_ms_by_route": {
                path.replace(job, "{id}"): 1000 * _pct(v, 0.99) for path, v in sorted(out["by_path"].items())
            },
        }
    finally:
        srv.stop()


# -- identification under load (issue 14) ------------------------------------------------------------


async def _load_through_identification(base: str, job_id: str, rate: float, clients: int) -> dict[str, Any]:
    """``GET /v1/jobs/{id}`` at ``rate`` while a job ends its last sweeps and identifies; the
    window in which it identified (perf_counter s: all configurations done, still running)."""
    out: dict[str, Any] = {"sent": 0, "latency": [], "by_path": {}, "errors": []}
    window: dict[str, float] = {}
    path = f"/v1/jobs/{job_id}"
    over = asyncio.Event()

    async def watch() -> None:
        async with httpx.AsyncClient(base_url=base, timeout=10.0) as c:
            t_end = time.perf_counter() + IDENT_LOAD_S
            while time.perf_counter() < t_end:
                j = (await c.get(path)).json()
                cfg, now = j["progress"]["configuration"], time.perf_counter()
                if j["state"] == "running" and cfg["index"] >= cfg["total"]:
                    window.setdefault("start", now)
                elif j["state"] not in ("queued", "running"):
                    window.setdefault("end", now)
                    window["state"] = j["state"]  # type: ignore[assignment]
                    await asyncio.sleep(1.0)  # the load goes on a moment past the end
                    over.set()
                    return
                await asyncio.sleep(0.02)

    await asyncio.gather(
        watch(), *(_client(base, [path], rate / clients, IDENT_LOAD_S, k / rate, out, over) for k in range(clients))
    )
    out["window"] = window
    return out


def part_identify(tmp: Path, rate: float, clients: int, worker: str = "process") -> dict[str, Any]:
    """A job of ``IDENT_CONFIGS`` configurations (sim real-time factor ``IDENT_RTF``) measured to its
    last two, then ``rate`` GETs/s of it through its identification; the latency of the requests
    scheduled while it identified."""
    srv = make_server(tmp / "identify", f"sqlite:///{tmp / 'identify.sqlite'}", IDENT_RTF, probe=False, worker=worker)
    srv.start()
    try:
        with srv.client() as c:
            job = _start_job(c, IDENT_CONFIGS)
            deadline = time.monotonic() + 900
            while True:
                j = c.get(f"/v1/jobs/{job}").json()
                cfg = j["progress"]["configuration"]
                if j["state"] not in ("queued", "running"):
                    raise SystemExit(f"the {IDENT_CONFIGS}-configuration job ended {j['state']} before the load")
                if cfg["index"] >= cfg["total"] - 2:
                    break
                if time.monotonic() > deadline:
                    raise SystemExit(f"the {IDENT_CONFIGS}-configuration job did not get to its last sweeps")
                time.sleep(0.05)
        with _frozen_heap():
            out = asyncio.run(_load_through_identification(srv.url, job, rate, clients))
    finally:
        srv.stop()
    w = out["window"]
    if "start" not in w or "end" not in w:
        raise SystemExit(f"no identification seen within {IDENT_LOAD_S:g} s of load: {w}")
    during = [dt for t, dt in out.get("timed", []) if w["start"] <= t <= w["end"]]
    return {
        "configurations": IDENT_CONFIGS,
        "state": w.get("state"),
        "identify_s": w["end"] - w["start"],
        "answered_during": len(during),
        "errors": len(out["errors"]),
        "p50_ms": 1000 * _pct(during, 0.50),
        "p99_ms": 1000 * _pct(during, 0.99),
    }


# -- the bare baseline -------------------------------------------------------------------------------


def bare_app(db: str):
    """FastAPI with one route that reads one row by primary key from SQLite (the service's kind of
    database), in the thread pool as the service's plain routes are: the baseline of issue 14."""
    import sqlite3
    import threading

    from fastapi import FastAPI, HTTPException

    app = FastAPI()
    local = threading.local()

    @app.get("/v1/health")
    def health() -> dict:
        return {"status": "ok"}

    @app.get("/v1/jobs/{job_id}")
    def job(job_id: str) -> dict:
        conn = getattr(local, "conn", None)
        if conn is None:
            conn = local.conn = sqlite3.connect(db)
        row = conn.execute("SELECT doc FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise HTTPException(404)
        return json.loads(row[0])

    return app


def serve_bare(port: int, db: str) -> None:
    import uvicorn

    uvicorn.run(bare_app(db), host="127.0.0.1", port=port, log_level="warning")


@contextmanager
def bare_server(tmp: Path, job_doc: dict) -> Iterator[tuple[str, int]]:
    """The bare baseline app in a child process, serving ``job_doc`` from its own SQLite; (its URL,
    its pid). Stopped on exit."""
    import socket
    import sqlite3

    db = tmp / "bare.sqlite"
    with sqlite3.connect(db) as conn:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("CREATE TABLE jobs (id TEXT PRIMARY KEY, doc TEXT NOT NULL)")
        conn.execute("INSERT INTO jobs VALUES (?, ?)", (job_doc["id"], json.dumps(job_doc)))
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = (tmp / "bare.log").open("w")
    code = (
        f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'bench')!r}]; "
        "import load; load.serve_bare(int(sys.argv[1]), sys.argv[2])"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(port), str(db)], stdout=log, stderr=log)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/v1/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit(f"the bare baseline did not start (see {tmp / 'bare.log'})")
            time.sleep(0.1)
        yield base, proc.pid
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()


def part_baseline(tmp: Path, job_doc: dict, seconds: float, rate: float, clients: int) -> dict[str, Any]:
    """The same offered rate of ``GET /v1/jobs/{id}`` against the bare app serving the same document."""
    with bare_server(tmp, job_doc) as (base, _pid):
        out: dict[str, Any] = {"sent": 0, "latency": [], "by_path": {}, "errors": []}
        path = f"/v1/jobs/{job_doc['id']}"

        async def load() -> None:
            per = rate / clients
            await asyncio.gather(*(_client(base, [path], per, seconds, k / rate, out) for k in range(clients)))

        t0 = time.time()
        with _frozen_heap():
            asyncio.run(load())
        lat = out["latency"]
        return {
            "requests": out["sent"],
            "answered": len(lat),
            "rate": len(lat) / (time.time() - t0),
            "errors": len(out["errors"]),
            "p50_ms": 1000 * _pct(lat, 0.50),
            "p99_ms": 1000 * _pct(lat, 0.99),
        }


# -- two instances on one PostgreSQL ----------------------------------------------------------------


def part_claims(url: str, n: int = 200, processes: int = 2) -> dict[str, Any]:
    from test_store import _CLAIMER, CELLS, _queue

    from service.store import Store

    store = Store(url)
    try:
        _queue(store, n, CELLS)
        t0 = time.monotonic()
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", _CLAIMER, url, ",".join(CELLS), str(k)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for k in range(processes)
        ]
        claims: list[tuple] = []
        per: dict[str, int] = {}
        failures = []
        for k, p in enumerate(procs):
            out, err = p.communicate(timeout=300)
            if p.returncode != 0:
                failures.append(err[-500:])
            rows = [json.loads(line) for line in out.splitlines()]
            per[f"instance{k}"] = len(rows)
            claims += rows
        ids = [c[0] for c in claims]
        queued = store.list_jobs(state="queued", limit=1)[1]
        succeeded = store.list_jobs(state="succeeded", limit=1)[1]
        # one active job per cell at a time, by the claimers' own clocks (one machine: monotonic)
        overlaps = 0
        by_cell: dict[str, list[tuple[float, float]]] = {}
        for _, cell, t_claimed, t_finishing in claims:
            by_cell.setdefault(cell, []).append((t_claimed, t_finishing))
        for spans in by_cell.values():
            spans.sort()
            overlaps += sum(1 for (_, end), (begin, _) in zip(spans, spans[1:], strict=False) if end > begin)
        return {
            "jobs": n,
            "cells": len(CELLS),
            "instances": processes,
            "claims": per,
            "double_claims": len(ids) - len(set(ids)),
            "lost": n - len(set(ids)),
            "still_queued": queued,
            "succeeded": succeeded,
            "cell_overlaps": overlaps,
            "seconds": time.monotonic() - t0,
            "failures": failures,
        }
    finally:
        store.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=200.0, help="requests/s in all")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--sse", type=int, default=50, help="SSE subscribers")
    ap.add_argument("--rtf", type=float, default=RTF, help="sim real-time factor")
    ap.add_argument(
        "--worker",
        choices=("process", "thread"),
        default="process",
        help="where the server runs the cell's devices and jobs (default: its worker process)",
    )
    ap.add_argument("--no-pg", action="store_true", help="leave out the two-instance PostgreSQL part")
    ap.add_argument("--no-identify", action="store_true", help="leave out the identification under load")
    ap.add_argument("--runs", type=int, default=1, help="loaded runs (each with its own unloaded baseline)")
    ap.add_argument("--check", action="store_true", help="exit 1 when a goal is missed")
    args = ap.parse_args(argv)
    ok = True
    results: dict[str, Any] = {"runs": []}
    for run in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="arcpose-load-") as tmp:
            f = part_load(Path(tmp), args.seconds, args.rate, args.clients, args.sse, args.rtf, args.worker)
            b = part_baseline(Path(tmp), f.pop("job_doc"), args.seconds, args.rate, args.clients)
        results["runs"].append({"load": f, "baseline": b})
        print(f"run {run + 1} of {args.runs}:")
        ok &= _report_run(f, b, args)
    ratios = [r["load"]["timing_ratio"] for r in results["runs"]]
    p99s = [r["load"]["job_route_p99_ms"] / r["baseline"]["p99_ms"] for r in results["runs"]]
    pace_ok = all(r <= PACE_GOAL for r in ratios)
    api_ok = all(r <= API_GOAL for r in p99s)
    print(
        f"issue 14: job pace loaded/unloaded per run {', '.join(f'x{r:.3f}' for r in ratios)} "
        f"(goal <= x{PACE_GOAL} in each): {'met' if pace_ok else 'MISSED'}"
    )
    print(
        f"          GET /v1/jobs/{{id}} p99 / bare baseline p99 per run {', '.join(f'{r:.1f}x' for r in p99s)} "
        f"(goal <= {API_GOAL:g}x in each): {'met' if api_ok else 'MISSED'}"
    )
    ident_ok = True
    if not args.no_identify:
        with tempfile.TemporaryDirectory(prefix="arcpose-load-") as tmp:
            g = results["identify"] = part_identify(Path(tmp), args.rate, args.clients, args.worker)
        base_p99 = results["runs"][-1]["baseline"]["p99_ms"]
        ratio = g["p99_ms"] / base_p99
        ident_ok = ratio <= API_GOAL and g["errors"] == 0 and g["state"] == "succeeded"
        print(
            f"          identification of a {g['configurations']}-configuration job ({g['identify_s']:.1f} s, "
            f"ended {g['state']}) under {args.rate:g} GETs/s: {g['answered_during']} answered while it identified, "
            f"{g['errors']} errors, p50 {g['p50_ms']:.1f} ms, p99 {g['p99_ms']:.1f} ms = {ratio:.1f}x the last run's "
            f"bare baseline p99 (goal <= {API_GOAL:g}x): {'met' if ident_ok else 'MISSED'}"
        )
    ok &= pace_ok and api_ok and ident_ok
    if not args.no_pg:
        with PgDatabase() as pg:
            g = results["claims"] = part_claims(pg.schema_url())
        print(
            f"claims: {g['jobs']} queued jobs over {g['cells']} cells, {g['instances']} instances on one PostgreSQL: "
            f"claims {g['claims']}, {g['double_claims']} double claims, {g['lost']} lost, "
            f"{g['cell_overlaps']} overlaps in a cell, {g['still_queued']} still queued ({g['seconds']:.1f} s)"
        )
        good = g["double_claims"] == 0 and g["lost"] == 0 and g["cell_overlaps"] == 0 and not g["failures"]
        print(f"      goal: 0 double claims, 0 lost: {'met' if good else 'MISSED'}")
        ok &= good
    print(json.dumps(results, default=str))
    return 1 if (args.check and not ok) else 0


def _report_run(f: dict[str, Any], b: dict[str, Any], args: argparse.Namespace) -> bool:
    print(
        f"load: {f['requests']} GETs in {f['seconds']:.1f} s ({f['rate']:.0f}/s answered) from {args.clients} clients, "
        f"{f['errors']} errors; latency p50 {f['p50_ms']:.1f} ms, p99 {f['p99_ms']:.1f} ms, max {f['max_ms']:.0f} ms"
    )
    print(
        f"      {f['sse_connected']}/{args.sse} SSE subscribers, {f['sse_events']} events received, "
        f"{f['sse_errors']} stream errors"
    )
    print(
        f"      job time per point over the same {f['paired_sweeps']} sweeps and moves: "
        f"{1000 * f['unloaded_per_point_s']:.1f} ms unloaded, {1000 * f['loaded_per_point_s']:.1f} ms loaded "
        f"(x{f['timing_ratio']:.3f}; within a sweep, median {1000 * f['unloaded_in_sweep_s']:.1f} -> "
        f"{1000 * f['loaded_in_sweep_s']:.1f} ms), {f['points_loaded']} points under load"
    )
    print("      p99 by route: " + ", ".join(f"{k} {v:.0f} ms" for k, v in f["p99_ms_by_route"].items()))
    if f["errors"]:
        print(f"      errors, for example: {'; '.join(f['error_examples'][:3])}")
    print(
        "      CPU while loaded (cores): "
        + ", ".join(f"{k} {v:.2f}" for k, v in f["cpu"].items())
        + f" of {os.cpu_count()}"
    )
    print(
        f"      GET /v1/jobs/{{id}}: {f['job_route_answered']} answered, p50 {f['job_route_p50_ms']:.1f} ms, "
        f"p99 {f['job_route_p99_ms']:.1f} ms; bare baseline (one row by key from SQLite, same uvicorn, "
        f"{b['answered']} answered at {b['rate']:.0f}/s, {b['errors']} errors): p50 {b['p50_ms']:.1f} ms, "
        f"p99 {b['p99_ms']:.1f} ms -> p99 {f['job_route_p99_ms'] / b['p99_ms']:.1f}x the baseline"
    )
    good = f["errors"] == 0 and f["sse_errors"] == 0 and abs(f["timing_ratio"] - 1) <= TIMING_GOAL
    print(f"      goal: 0 errors, job timing within {TIMING_GOAL:.0%}: {'met' if good else 'MISSED'}")
    return good


if __name__ == "__main__":
    sys.exit(main())
