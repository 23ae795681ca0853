"""The outside attack of issue 13 against real ``arcpose serve`` processes on loopback, with its
figures: control races, responsiveness under 16 MiB bodies, bounded metrics and memory, 5xx.

Parts (each against a fresh server: SQLite in a temporary folder, the sim cell at real-time
factor ``--rtf``; the goals are the issue's):

- ``races``: ``--races`` jobs (half with listed configurations, claimed at once; half planned),
  each cancelled 0-20 ms after its 202. Figures: refused cancels, and refused cancels of a job
  that then moved (goal: 0 in 2,000).
- ``controls``: ``--controls`` pause, resume and cancel requests, each sent at a random moment of
  a job (planning, moving and measuring, identifying). An acknowledged control is *ignored* when
  the job does not reach its state (paused, running or cancelled) within 10 s or ends otherwise.
  Figures: sent, acknowledged, refused with 409 and a reason, ignored (goal: 0 in 1,000).
- ``bodies``: ``--clients`` clients (threads of one child process) post 16 MiB job bodies (an
  8-million-element unknown field) for ``--seconds`` s, authenticated (tokens mode) or not (open
  mode), while this process probes ``/v1/health`` every 20 ms and pauses and resumes a running
  job every second. Figures: health p50/p99/max (goal: p99 <= 50 ms), the slowest pause or
  cancel answer (goal: <= 100 ms).
- ``metrics``: ``--requests`` requests with invented methods, paths, headers and query strings
  (open mode). Figures: label sets of the largest metric family (goal: <= 50), the server's RSS
  growth from the 500th request to the last (goal: <= 5 MB).

Over every part: responses 5xx (goal: 0) and tracebacks in the servers' logs (goal: 0).

    python bench/attack.py                      # short: 200 races, 150 controls, 10 s of bodies, 3,000 requests
    python bench/attack.py --full               # the issue's sizes: 2,000 races, 1,000 controls, 10,000 requests
    python bench/attack.py --part races --races 50

Everything stops by itself: each server is stopped (SIGTERM) at the end of its part.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import random
import statistics
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (sets sys.path: the package and tests/)
import httpx
from _common import conditions
from conftest_api import OPERATE, TOKENS, serve_in_subprocess, small_job
from test_durability import _configs

TERMINAL = ("succeeded", "failed", "cancelled", "interrupted")
FIVE_XX: list[str] = []
CONFIGS = _configs(8)


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def _note(r: httpx.Response) -> httpx.Response:
    if r.status_code >= 500 and r.request.url.path != "/v1/ready":
        FIVE_XX.append(f"{r.request.method} {r.request.url.path} {r.status_code} {r.text[:200]}")
    return r


def explicit_job() -> dict[str, Any]:
    return {"robot": "ha06", "configurations": {"joints_deg": CONFIGS}, "sweep": {"points": 4}, "settle_s": 0.05}


@contextmanager
def server(tmp: Path, rtf: float, tokens: bool):
    env = {"ARCPOSE_SIM__REAL_TIME_FACTOR": str(rtf)}
    if tokens:
        import json

        env["ARCPOSE_TOKENS"] = json.dumps(TOKENS)
    tmp.mkdir(parents=True, exist_ok=True)
    with serve_in_subprocess(tmp, env, timeout_s=300) as url:  # a loaded machine starts slowly
        yield url, serve_in_subprocess.proc.pid
    log = (tmp / "serve.log").read_text(errors="replace")
    server.tracebacks += log.count("Traceback")


server.tracebacks = 0


def _wait(c: httpx.Client, jid: str, states=TERMINAL, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = _note(c.get(f"/v1/jobs/{jid}")).json()
        if job["state"] in states or time.monotonic() > deadline:
            return job
        time.sleep(0.01)


def part_races(url: str, n: int, seed: int = 0) -> dict[str, Any]:
    rng = random.Random(seed)
    refused, moved_after_refusal, not_cancelled = [], 0, 0
    with httpx.Client(base_url=url, timeout=30) as c:
        for i in range(n):
            body = explicit_job() if i % 2 == 0 else small_job()
            jid = _note(c.post("/v1/jobs", json=body)).json()["id"]
            time.sleep(rng.uniform(0.0, 0.020))
            r = _note(c.post(f"/v1/jobs/{jid}/cancel"))
            job = _wait(c, jid)
            if r.status_code != 200:
                refused.append(r.text[:200])
                points = _note(c.get(f"/v1/jobs/{jid}/points", params={"limit": 1})).json()["total"]
                moved_after_refusal += int(job["state"] != "cancelled" or points > 0)
            not_cancelled += int(job["state"] != "cancelled")
    return {"races": n, "refused": len(refused), "refused_then_moved": moved_after_refusal,
            "not_cancelled": not_cancelled, "examples": refused[:3]}  # fmt: skip


def part_controls(url: str, n: int, seed: int = 1) -> dict[str, Any]:
    """Controls at random moments; each acknowledged one must reach its state."""
    rng = random.Random(seed)
    sent = acked = refused = ignored = 0
    reasons: dict[str, int] = {}
    ignored_examples: list[str] = []
    want = {"pause": ("paused",), "resume": ("running", "paused"), "cancel": ("cancelled",)}
    with httpx.Client(base_url=url, timeout=30) as c:
        while sent < n:
            body = small_job() if rng.random() < 0.4 else explicit_job()
            jid = _note(c.post("/v1/jobs", json=body)).json()["id"]
            for action in ("pause", "resume", "cancel"):
                time.sleep(rng.uniform(0.0, 1.5))
                r = _note(c.post(f"/v1/jobs/{jid}/{action}"))
                sent += 1
                if r.status_code == 409:
                    refused += 1
                    detail = r.json()["detail"]
                    key = detail.split(": ", 1)[-1][:60] if ": " in detail else detail[:60]
                    reasons[key] = reasons.get(key, 0) + 1
                    continue
                acked += 1
                job = _wait(c, jid, (*want[action], *TERMINAL), timeout_s=10)
                ok = job["state"] in want[action] or (action != "cancel" and job["state"] == "cancelled")
                if action == "resume" and job["state"] in ("succeeded", "failed"):
                    ok = True  # resumed, then ran to its end
                if not ok:
                    ignored += 1
                    ignored_examples.append(f"{action} -> {job['state']}")
            _note(c.post(f"/v1/jobs/{jid}/cancel"))
            _wait(c, jid)
    top = dict(sorted(reasons.items(), key=lambda kv: -kv[1])[:5])
    return {"sent": sent, "acknowledged": acked, "refused_409": refused, "ignored": ignored,
            "refusal_reasons": top, "ignored_examples": ignored_examples[:3]}  # fmt: skip


def _big_body() -> bytes:
    head = b'{"robot": "ha06", "configurations": {"planned": {"count": 8}}, "x": ['
    return head + b",".join([b"1"] * 8_000_000) + b"]}"


def _posters(url: str, clients: int, seconds: float, token: str | None, counts) -> None:
    """In a child process: ``clients`` threads posting 16 MiB bodies for ``seconds`` s."""
    body = _big_body()
    headers = {"content-type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})}
    stop = time.monotonic() + seconds

    def one() -> None:
        with httpx.Client(base_url=url, timeout=60) as c:
            while time.monotonic() < stop:
                try:
                    r = c.post("/v1/jobs", content=body, headers=headers)
                    counts.append(r.status_code)
                except httpx.HTTPError:
                    counts.append(-1)

    threads = [threading.Thread(target=one) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def part_bodies(url: str, clients: int, seconds: float, tokens: bool) -> dict[str, Any]:
    auth = {"Authorization": f"Bearer {OPERATE}-and-read"} if tokens else {}
    with httpx.Client(base_url=url, timeout=30, headers=auth) as c:
        jid = _note(c.post("/v1/jobs", json={**explicit_job(), "configurations": {"joints_deg": CONFIGS * 20}})).json()
        jid = jid["id"]
        _wait(c, jid, ("running",))
        time.sleep(1.0)
        manager = multiprocessing.Manager()
        counts = manager.list()
        posters = multiprocessing.Process(
            target=_posters, args=(url, clients, seconds, f"{OPERATE}-and-read" if tokens else None, counts)
        )
        posters.start()
        time.sleep(1.0)  # the posters are sending
        health: list[float] = []
        controls: list[float] = []
        t_end = time.monotonic() + seconds - 1.0
        next_control = time.monotonic() + 1.0
        paused = False
        while time.monotonic() < t_end:
            t0 = time.perf_counter()
            _note(c.get("/v1/health"))
            health.append(time.perf_counter() - t0)
            if time.monotonic() >= next_control:
                t0 = time.perf_counter()
                _note(c.post(f"/v1/jobs/{jid}/{'resume' if paused else 'pause'}"))
                controls.append(time.perf_counter() - t0)
                paused = not paused
                next_control += 1.0
            time.sleep(0.02)
        t0 = time.perf_counter()
        _note(c.post(f"/v1/jobs/{jid}/cancel"))
        controls.append(time.perf_counter() - t0)
        posters.join(120)
        statuses = list(counts)
        manager.shutdown()
    return {
        "mode": "tokens" if tokens else "open",
        "bodies_posted": len(statuses),
        "body_statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
        "health_n": len(health),
        "health_p50_ms": 1000 * statistics.median(health),
        "health_p99_ms": 1000 * _pct(health, 0.99),
        "health_max_ms": 1000 * max(health),
        "controls_n": len(controls),
        "control_max_ms": 1000 * max(controls),
    }


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


def part_metrics(url: str, pid: int, n: int, seed: int = 2) -> dict[str, Any]:
    rng = random.Random(seed)
    letters = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    rss0 = None
    with httpx.Client(base_url=url, timeout=30) as c:
        for i in range(n):
            if i == 500:
                rss0 = _rss_mb(pid)
            kind = i % 4
            method = "".join(rng.choice(letters) for _ in range(rng.randint(3, 12))) if kind == 0 else "GET"
            path = f"/v1/{rng.getrandbits(64):x}/{i}" if kind in (0, 1) else "/v1/health"
            params = {f"q{rng.getrandbits(32):x}": str(i)} if kind == 2 else None
            headers = {f"x-{rng.getrandbits(32):x}": "y" * rng.randint(1, 200)} if kind == 3 else None
            _note(c.request(method, path, params=params, headers=headers))
        rss1 = _rss_mb(pid)
        text = _note(c.get("/metrics")).text
    from prometheus_client.parser import text_string_to_metric_families

    sizes = {}
    for fam in text_string_to_metric_families(text):
        sizes[fam.name] = len({tuple(sorted((k, v) for k, v in s.labels.items() if k != "le")) for s in fam.samples})
    worst = max(sizes, key=sizes.get)
    return {"requests": n, "largest_family": worst, "label_sets": sizes[worst],
            "metrics_bytes": len(text), "rss_growth_mb": rss1 - (rss0 or rss1)}  # fmt: skip


class Shown(dict):
    """The results, each part printed as soon as it is in (a long run shows what it has)."""

    def __setitem__(self, name: str, figures: dict[str, Any]) -> None:
        super().__setitem__(name, figures)
        print(f"{name}:")
        for k, v in figures.items():
            print(f"  {k}: {v:.1f}" if isinstance(v, float) else f"  {k}: {v}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", action="append", choices=["races", "controls", "bodies", "metrics"])
    ap.add_argument("--full", action="store_true", help="the issue's sizes")
    ap.add_argument("--races", type=int, default=200)
    ap.add_argument("--controls", type=int, default=150)
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--rtf", type=float, default=5.0, help="sim real-time factor")
    args = ap.parse_args(argv)
    if args.full:
        args.races, args.controls, args.requests, args.seconds = 2000, 1000, 10_000, 30.0
    parts = args.part or ["races", "controls", "bodies", "metrics"]
    print(conditions())
    results = Shown()
    with tempfile.TemporaryDirectory(prefix="arcpose-attack-") as tmp_s:
        tmp = Path(tmp_s)
        t0 = time.monotonic()
        if "races" in parts:
            with server(tmp / "races", args.rtf, tokens=False) as (url, _):
                results["races"] = part_races(url, args.races)
        if "controls" in parts:
            with server(tmp / "controls", args.rtf, tokens=False) as (url, _):
                results["controls"] = part_controls(url, args.controls)
        if "bodies" in parts:
            for tokens in (True, False):
                with server(tmp / f"bodies-{tokens}", args.rtf, tokens=tokens) as (url, _):
                    results[f"bodies_{'tokens' if tokens else 'open'}"] = part_bodies(
                        url, args.clients, args.seconds, tokens
                    )
        if "metrics" in parts:
            with server(tmp / "metrics", args.rtf, tokens=False) as (url, pid):
                results["metrics"] = part_metrics(url, pid, args.requests)
        wall = time.monotonic() - t0
    print(f"5xx responses: {len(FIVE_XX)} {FIVE_XX[:3]}")
    print(f"tracebacks in the servers' logs: {server.tracebacks}")
    print(f"wall time: {wall:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
