"""Crash safety: kill -9 a real ``arcpose serve`` at random moments of a simulated job, restart it,
and check what survived.

One job (``--configs`` sweeps of 6 points on the sim cell, with a real-time factor and a settle
time, so that it takes seconds of wall time) runs through a real server subprocess with the sim
robot instrumented (the probe of ``tests/conftest_db.py``). It is killed with SIGKILL ``--kills``
times, at a moment drawn (seeded) uniformly from ``[0, --window]`` s after its first new point of
each run; after each kill the server is restarted on the same database and these are checked:

- every point acknowledged before the kill (received in an SSE event, or listed in a reply of
  ``GET /v1/jobs/{id}/points``, both polled all along) is in the store afterwards;
- the job is ``interrupted``;
- the restarted server sends no motion command: its sim robot connects and does nothing else for
  ``--quiet`` s, and the store gains no point meanwhile;
- then an operator resumes it (``POST /v1/jobs/{id}/resume``), and the next run starts.

After the last kill the job is resumed to the end; its calibration is compared with that of an
uninterrupted run of the same job on a fresh database: every identified parameter must agree
within ``--sigmas`` of the two runs' combined standard uncertainty.

    python bench/crash.py [--db sqlite|postgresql|both] [--kills 30] [--seed 0] [--check]

PostgreSQL is ``ARCPOSE_TEST_PG_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``);
the bench makes a database of its own and drops it at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (sets sys.path: the package and tests/)
from _common import ROOT
from conftest_db import PG_ADMIN_URL, Server, write_config
from test_durability import EventReader, _all_points, _body, _configs, _key

TERMINAL = ("succeeded", "failed", "cancelled", "interrupted")


# -- servers and databases ------------------------------------------------------------------------


def make_server(workdir: Path, database_url: str, rtf: float, probe: bool = True, worker: str = "process") -> Server:
    """What the ``server`` fixture of conftest_db builds, outside pytest (not started); ``worker``: where the
    cell's devices and jobs run ("process": the default worker process, "thread": the API's process)."""
    workdir.mkdir(parents=True, exist_ok=True)
    conf = {
        "cell": "cell-1",
        "database_url": database_url,
        "data_dir": str(workdir / "data"),
        "worker": worker,
        "sim": {"seed": 0, "real_time_factor": float(rtf)},
    }
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCPOSE_")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    srv = Server(workdir, write_config(workdir / "cell.toml", conf), database_url, env)
    if probe:
        srv.probe = workdir / "robot-probe.jsonl"
        srv.env["ARCPOSE_TEST_PROBE"] = str(srv.probe)
    return srv


class PgDatabase:
    """A database of its own on the PostgreSQL server, dropped on exit."""

    def __init__(self, admin_url: str = PG_ADMIN_URL) -> None:
        from sqlalchemy import create_engine

        self.name = f"arcpose_bench_{uuid.uuid4().hex[:10]}"
        self.admin = create_engine(admin_url, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
        self.admin_url = admin_url

    def __enter__(self):
        from sqlalchemy import text
        from sqlalchemy.engine import make_url

        with self.admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{self.name}"'))
        self.base = make_url(self.admin_url).set(database=self.name)
        return self

    def schema_url(self) -> str:
        """A fresh schema of its own in the database, as the URL's search_path."""
        from sqlalchemy import create_engine, text

        schema = f"s_{uuid.uuid4().hex[:10]}"
        url = self.base.render_as_string(hide_password=False)
        eng = create_engine(url, isolation_level="AUTOCOMMIT")
        with eng.connect() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
        eng.dispose()
        return self.base.update_query_dict({"options": f"-csearch_path={schema}"}).render_as_string(hide_password=False)

    def __exit__(self, *exc) -> None:
        from sqlalchemy import text

        with self.admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)'))
        self.admin.dispose()


# -- acknowledgement ----------------------------------------------------------------------------


class PointPoller(threading.Thread):
    """Polls ``GET /v1/jobs/{id}/points`` until told to stop (or the server dies): every point in
    a reply is acknowledged."""

    def __init__(self, url: str, job_id: str, every_s: float = 0.1) -> None:
        super().__init__(daemon=True)
        self.url, self.job_id, self.every_s = url, job_id, every_s
        self.acked: set[tuple] = set()
        self.halt = threading.Event()

    def run(self) -> None:
        import httpx

        with httpx.Client(base_url=self.url, timeout=5.0) as c:
            while not self.halt.is_set():
                try:
                    r = c.get(f"/v1/jobs/{self.job_id}/points", params={"limit": 5000})
                except httpx.HTTPError:
                    return  # killed under us
                if r.status_code == 200:
                    self.acked.update(_key(p) for p in r.json()["items"])
                self.halt.wait(self.every_s)


def _wait(predicate, timeout_s: float, what: str, every_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(every_s)


def _wait_done(c, job_id: str, timeout_s: float) -> dict:
    return _wait(
        lambda: (j := c.get(f"/v1/jobs/{job_id}").json())["state"] in TERMINAL and j,
        timeout_s,
        f"job {job_id} to end",
        0.1,
    )


# -- the calibration of a finished job ----------------------------------------------------------


def calibration_of(c, job_id: str) -> dict[str, tuple[float, float]]:
    """Identified parameter name -> (value, standard uncertainty) from the job's result."""
    r = c.get(f"/v1/jobs/{job_id}/result")
    r.raise_for_status()
    return parameters(r.json())


def parameters(result: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """The report's parameter table: name -> (calibrated value, sigma), with the chosen model."""
    rep = result["report"]
    out = {p["name"]: (float(p["calibrated"]), float(p["sigma"])) for p in rep["parameters"]}
    out["_model"] = (hash(rep.get("model")), 0.0)
    return out


def compare(a: dict[str, tuple[float, float]], b: dict[str, tuple[float, float]]) -> tuple[float, str]:
    """The largest |a - b| / sqrt(sa^2 + sb^2) over the parameters, and its name."""
    if a.get("_model") != b.get("_model") or set(a) != set(b):
        return math.inf, f"different models or parameters: {sorted(set(a) ^ set(b))}"
    worst, where = 0.0, ""
    for name in a:
        if name.startswith("_"):
            continue
        (va, sa), (vb, sb) = a[name], b[name]
        s = math.hypot(sa, sb)
        z = abs(va - vb) / s if s > 0 else (0.0 if va == vb else math.inf)
        if z > worst:
            worst, where = z, name
    return worst, where


# -- one run ---------------------------------------------------------------------------------------


def _job(configs: list[list[float]]) -> dict[str, Any]:
    """The job of both runs, with its kinematic model fixed: the automatic choice may pick other
    joint-error orders on the resumed run's points (which hold extra passes of the interrupted
    sweeps), and then the parameter sets compared below differ although no point was lost."""
    return {**_body(configs), "model": "geometric"}


def reference_run(workdir: Path, database_url: str, configs: list[list[float]], rtf: float) -> dict:
    srv = make_server(workdir, database_url, rtf, probe=False).start()
    try:
        with srv.client() as c:
            r = c.post("/v1/jobs", json=_job(configs))
            r.raise_for_status()
            job_id = r.json()["id"]
            t0 = time.monotonic()
            job = _wait_done(c, job_id, 300)
            assert job["state"] == "succeeded", job
            return {"seconds": time.monotonic() - t0, "params": calibration_of(c, job_id)}
    finally:
        srv.stop()


def crash_run(
    workdir: Path,
    database_url: str,
    configs: list[list[float]],
    kills: int,
    seed: int,
    rtf: float,
    window_s: float,
    quiet_s: float,
    log=print,
) -> dict[str, Any]:
    """Kill -9 the server ``kills`` times during one job; raise AssertionError on the first
    broken promise. Returns the figures."""
    rng = random.Random(seed)
    srv = make_server(workdir, database_url, rtf).start()
    figures: dict[str, Any] = {"kills": 0, "acked": 0, "lost": 0, "moves_on_restart": 0, "not_interrupted": 0}
    restart_s: list[float] = []
    all_acked: set[tuple] = set()
    try:
        with srv.client() as c:
            r = c.post("/v1/jobs", json=_job(configs))
            r.raise_for_status()
            job_id = r.json()["id"]
        last_event = 0
        while figures["kills"] < kills:
            delay = rng.uniform(0.0, window_s)
            started = threading.Event()
            box: dict[str, float] = {}

            def on_event(ev: dict, started=started, box=box) -> None:
                if ev.get("kind") == "point" and not started.is_set():
                    box["t"] = time.monotonic()
                    started.set()

            reader = EventReader(srv.url, job_id, on_event, after=last_event)
            poller = PointPoller(srv.url, job_id)
            reader.start()
            poller.start()
            if not started.wait(60):
                raise AssertionError(f"no point after a resume in 60 s:\n{srv.log_tail()}")
            time.sleep(max(0.0, box["t"] + delay - time.monotonic()))
            with srv.client() as c:  # did it end before the kill? (then there is nothing to kill)
                state = c.get(f"/v1/jobs/{job_id}").json()["state"]
            if state in TERMINAL:
                raise AssertionError(f"the job ended ({state}) before kill {figures['kills'] + 1}: give more --configs")
            old_pid = srv.pid
            srv.kill()
            figures["kills"] += 1
            reader.join(10)
            poller.halt.set()
            poller.join(10)
            acked = {_key(e["data"]) for e in reader.of("point")} | poller.acked
            if reader.events:
                last_event = max(last_event, max(e["id"] for e in reader.events))

            t0 = time.monotonic()
            srv.start()
            restart_s.append(time.monotonic() - t0)
            with srv.client() as c:
                job = c.get(f"/v1/jobs/{job_id}").json()
                if job["state"] != "interrupted":
                    figures["not_interrupted"] += 1
                    raise AssertionError(f"kill {figures['kills']}: the job is {job['state']}, not interrupted")
                stored = _all_points(c, job_id)
                keys = Counter(_key(p) for p in stored)
                lost = [k for k in acked if keys[k] == 0]
                all_acked |= acked
                figures["acked"] = len(all_acked)
                figures["lost"] += len(lost)
                if lost:
                    raise AssertionError(f"kill {figures['kills']}: {len(lost)} acknowledged points lost")
                time.sleep(quiet_s)
                rows = srv.probe_rows(srv.pid)
                moves = [r for r in rows if r["kind"] != "connect"]
                figures["moves_on_restart"] += len(moves)
                if moves or [r["kind"] for r in rows] != ["connect"]:
                    raise AssertionError(f"kill {figures['kills']}: the robot was commanded on restart: {rows}")
                if len(_all_points(c, job_id)) != len(stored):
                    raise AssertionError(f"kill {figures['kills']}: points were stored after the restart")
                assert srv.pid != old_pid
                log(
                    f"  kill {figures['kills']:2d} at +{delay:.2f} s: {len(stored)} points stored, "
                    f"{len(acked)} acknowledged before the kill, 0 lost; interrupted; robot still"
                )
                r = c.post(f"/v1/jobs/{job_id}/resume")
                if r.status_code != 200:
                    raise AssertionError(f"resume: {r.status_code} {r.text}")
        with srv.client() as c:
            t0 = time.monotonic()
            final = _wait_done(c, job_id, 300)
            if final["state"] != "succeeded":
                raise AssertionError(f"the resumed job ended {final['state']}: {final['error']}")
            points = _all_points(c, job_id)
            dupes = [k for k, n in Counter((p["sweep"], p["pass"], p["point"]) for p in points).items() if n > 1]
            if dupes:
                raise AssertionError(f"(sweep, pass, point) stored twice: {dupes[:5]}")
            poses = c.get(f"/v1/jobs/{job_id}/poses").json()["items"]
            if len({p["sweep"] for p in poses}) != len(configs) or len(poses) != len(configs):
                raise AssertionError(f"{len(poses)} poses for {len(configs)} configurations")
            figures["points_stored"] = len(points)
            figures["final_s"] = time.monotonic() - t0
            figures["params"] = calibration_of(c, job_id)
        figures["restart_s_max"] = max(restart_s) if restart_s else 0.0
        figures["restart_s_mean"] = sum(restart_s) / len(restart_s) if restart_s else 0.0
        return figures
    except BaseException:
        log(srv.log_tail(30))
        raise
    finally:
        if srv.alive():
            try:
                os.killpg(srv.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            srv.proc.wait(10)  # type: ignore[union-attr]


def run_backend(
    name: str,
    url_factory,
    workdir: Path,
    kills: int,
    seed: int,
    configs_n: int,
    rtf: float,
    window_s: float,
    quiet_s: float,
    sigmas: float,
    log=print,
) -> dict[str, Any]:
    configs = _configs(configs_n)
    log(f"{name}: reference run ({configs_n} configurations x 6 points, sim x{rtf:g}, settle 0.05 s)")
    ref = reference_run(workdir / "reference", url_factory(), configs, rtf)
    log(f"{name}: {kills} kills, seed {seed}")
    fig = crash_run(workdir / "crash", url_factory(), configs, kills, seed, rtf, window_s, quiet_s, log)
    z, where = compare(ref["params"], fig["params"])
    fig["max_z"], fig["max_z_param"], fig["n_params"] = z, where, len(ref["params"]) - 1
    fig["reference_s"] = ref["seconds"]
    fig["within_noise"] = z <= sigmas
    del fig["params"]
    if not fig["within_noise"]:
        raise AssertionError(f"{name}: the resumed calibration differs from the uninterrupted one by {z:.2f} sigma")
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", choices=["sqlite", "postgresql", "both"], default="both")
    ap.add_argument("--kills", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--configs", type=int, default=None, help="configurations of the job (default 2 per kill + 10, at least 40)"
    )
    ap.add_argument("--rtf", type=float, default=40.0, help="sim real-time factor (default 40)")
    ap.add_argument("--window", type=float, default=1.0, help="kill within this many s of a run's first point")
    ap.add_argument("--quiet", type=float, default=1.0, help="s to watch the restarted robot for motion")
    ap.add_argument("--sigmas", type=float, default=4.0, help="calibrations agree within this many sigma")
    ap.add_argument("--check", action="store_true", help="exit 1 on a broken promise (default: print it)")
    args = ap.parse_args(argv)
    if args.configs is None:  # an estimate, not measured: up to a configuration per kill, and its redo
        args.configs = max(40, 2 * args.kills + 10)
    backends = ["sqlite", "postgresql"] if args.db == "both" else [args.db]
    results: dict[str, Any] = {}
    failed = False
    with tempfile.TemporaryDirectory(prefix="arcpose-crash-") as tmp:
        for name in backends:
            t0 = time.monotonic()
            try:
                if name == "sqlite":
                    counter = iter(range(100))
                    results[name] = run_backend(
                        name,
                        lambda counter=counter: f"sqlite:///{Path(tmp) / f'sqlite-{next(counter)}.db'}",
                        Path(tmp) / name,
                        args.kills,
                        args.seed,
                        args.configs,
                        args.rtf,
                        args.window,
                        args.quiet,
                        args.sigmas,
                    )
                else:
                    with PgDatabase() as pg:
                        results[name] = run_backend(
                            name,
                            pg.schema_url,
                            Path(tmp) / name,
                            args.kills,
                            args.seed,
                            args.configs,
                            args.rtf,
                            args.window,
                            args.quiet,
                            args.sigmas,
                        )
                results[name]["wall_s"] = time.monotonic() - t0
            except AssertionError as exc:
                failed = True
                results[name] = {"error": str(exc)}
                print(f"{name}: FAILED: {exc}")
    print()
    print(f"{'backend':<11} {'kills':>5} {'acked':>6} {'lost':>4} {'moves':>5} {'interr.':>7} {'max z':>6}  wall")
    for name, f in results.items():
        if "error" in f:
            print(f"{name:<11} FAILED: {f['error']}")
            continue
        print(
            f"{name:<11} {f['kills']:>5} {f['acked']:>6} {f['lost']:>4} {f['moves_on_restart']:>5} "
            f"{f['kills'] - f['not_interrupted']:>4}/{f['kills']:<2} {f['max_z']:>6.2f}  {f['wall_s']:.0f} s"
            f"  (worst parameter {f['max_z_param']} of {f['n_params']}; restart {f['restart_s_mean']:.2f} s mean,"
            f" {f['restart_s_max']:.2f} s max; uninterrupted job {f['reference_s']:.1f} s)"
        )
    print(json.dumps({"crash": results}, default=str))
    return 1 if (failed and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
