"""The server's CPU per request, route by route, against the bare baseline of issue 14.

Why ``bench/load.py`` saturates: at 200 GETs/s the service's CPU per request decides whether one
interpreter keeps up. This bench starts a real ``arcpose serve`` (SQLite, the sim cell at real-time
factor 20) with a job measuring, and the bare baseline of ``bench/load.py`` (FastAPI, one route
reading one row by primary key from SQLite) serving the same job document. One client sends
GETs back to back for ``--seconds`` s per route; the server's CPU time (user + system, from
``/proc``) over the requests answered is the figure, less the job's own CPU (measured with no
requests, just before). The ratio is against the bare baseline's
``GET /v1/jobs/{id}``.

    python bench/api_cost.py [--seconds 3] [--worker process|thread]

Everything stops by itself: both servers are stopped at the end.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (sets sys.path: the package and tests/)
import httpx
from _common import conditions
from conftest_api import serve_in_subprocess
from load import bare_server, cpu_s
from test_durability import _body, _configs


def background(pid: int, seconds: float) -> float:
    """The server's CPU use with no requests (CPU-s per s): the job's own."""
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return (cpu_s(pid) - c0) / (time.monotonic() - t0)


def cost_ms(c: httpx.Client, pid: int, paths: list[str], seconds: float, idle: float = 0.0) -> tuple[float, int]:
    """Server CPU per answered request (ms) over ``seconds`` of back-to-back GETs of ``paths`` in turn,
    less ``idle`` CPU-s per s (the job's own use)."""
    for p in paths:
        c.get(p).raise_for_status()  # warm
    c0, n, t0 = cpu_s(pid), 0, time.monotonic()
    while time.monotonic() < t0 + seconds:
        c.get(paths[n % len(paths)]).raise_for_status()
        n += 1
    return 1000 * (cpu_s(pid) - c0 - idle * (time.monotonic() - t0)) / n, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="per route")
    ap.add_argument(
        "--worker", choices=("process", "thread"), default="process", help="where the cell's devices and jobs run"
    )
    args = ap.parse_args(argv)
    print(conditions())
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "svc").mkdir()
        env = {"ARCPOSE_SIM__REAL_TIME_FACTOR": "20", "ARCPOSE_WORKER": args.worker}
        with serve_in_subprocess(tmp / "svc", env) as url, httpx.Client(base_url=url, timeout=30) as c:
            pid = serve_in_subprocess.proc.pid
            jid = c.post("/v1/jobs", json=_body(_configs(200))).json()["id"]
            deadline = time.monotonic() + 60
            while c.get(f"/v1/jobs/{jid}/points", params={"limit": 1}).json()["total"] < 20:
                if time.monotonic() > deadline:
                    raise SystemExit("the job measured no points")
                time.sleep(0.2)
            doc = c.get(f"/v1/jobs/{jid}").json()
            paths = [
                f"/v1/jobs/{jid}",
                "/v1/jobs?limit=20",
                f"/v1/jobs/{jid}/points?limit=50",
                "/v1/cell",
                f"/v1/jobs/{jid}/poses",
                "/v1/health",
                "/v1/robots",
            ]
            with bare_server(tmp, doc) as (bare_url, bare_pid), httpx.Client(base_url=bare_url, timeout=30) as b:
                bare, bare_n = cost_ms(b, bare_pid, [f"/v1/jobs/{jid}"], args.seconds)
                bare_health, _ = cost_ms(b, bare_pid, ["/v1/health"], args.seconds)
            print(f"bare baseline: GET /v1/jobs/{{id}} {bare:.2f} ms CPU per request ({bare_n} requests); "
                  f"GET /v1/health {bare_health:.2f} ms")  # fmt: skip
            idle = background(pid, args.seconds)
            rows = [(p.replace(jid, "{id}"), *cost_ms(c, pid, [p], args.seconds, idle)) for p in paths]
            mixed, mixed_n = cost_ms(c, pid, paths, args.seconds, idle)
            c.post(f"/v1/jobs/{jid}/cancel")
    print(f"service, a job measuring in the same process (its own CPU, {100 * idle:.0f} % of a core, taken off):")
    for path, ms, n in rows:
        print(f"  GET {path:32s} {ms:6.2f} ms CPU per request  x{ms / bare:4.1f} the bare route  ({n} requests)")
    mix = "the mix of bench/load.py"
    print(f"  {mix:36s} {mixed:6.2f} ms CPU per request  x{mixed / bare:4.1f}  ({mixed_n} requests)")
    print(f"  at 200 requests/s the mix needs {mixed * 200 / 1000:.2f} CPU-seconds per second of one interpreter "
          f"(the bare route: {bare * 200 / 1000:.2f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
