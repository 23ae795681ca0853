"""The cell's worker process (``worker = "process"``, what ``arcpose serve`` runs): the API is its
client, so an API crash leaves the job measuring, a worker crash is reported by the API with the
job left interrupted, and a local ``arcpose worker`` command reaches the stop path without the API.

Each test runs a real ``arcpose serve`` (``server`` of ``conftest_db``) with the instrumented sim
robot (``probe=True``) and kills or signals single processes of it.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_durability import POINTS, RTF, EventReader, _body, _configs, _wait_for

from service.worker import protocol

CONFIGS = 12


def _start_job(srv, configs: int = CONFIGS) -> str:
    with srv.client() as c:
        job_id = c.post("/v1/jobs", json=_body(_configs(configs))).json()["id"]
        _wait_for(lambda: c.get(f"/v1/jobs/{job_id}/points", params={"limit": 1}).json()["total"] >= 4, 30, "points")
    return job_id


def _job(srv, job_id: str) -> dict:
    with srv.client() as c:
        return c.get(f"/v1/jobs/{job_id}").json()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (killed, not yet reaped by its parent) is not alive
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _children(pid: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def test_an_api_crash_leaves_the_job_measuring_and_the_next_api_attaches(server) -> None:
    srv = server(real_time_factor=RTF, probe=True)
    worker = srv.worker_pid()
    job_id = _start_job(srv)
    srv.proc.kill()  # kill -9 of the API alone
    srv.proc.wait(10)
    time.sleep(0.5)
    assert _alive(worker), "the worker died with the API"
    srv.start()  # a new API: it attaches to the same worker, which goes on measuring
    assert _children(srv.pid) == [], "the new API forked a second worker"
    reader = EventReader(srv.url, job_id)
    reader.start()
    reader.join(60)
    job = _job(srv, job_id)
    assert job["state"] == "succeeded", job
    with srv.client() as c:
        assert c.get(f"/v1/jobs/{job_id}/points", params={"limit": 1}).json()["total"] == CONFIGS * POINTS
    kinds = [e["kind"] for e in reader.events]
    assert kinds[-1] == "state" and reader.events[-1]["data"]["state"] == "succeeded"
    assert len({e["id"] for e in reader.events}) == len(reader.events), "an event came twice"
    moves = [r for r in srv.probe_rows() if r["kind"] == "move"]
    assert {r["pid"] for r in moves} == {srv.groups[0]}, "something but the first worker moved the robot"


def test_an_api_crash_leaves_no_worker_behind_when_no_api_comes_back(server) -> None:
    """With no job and no API attached, the worker closes the devices and ends by itself."""
    srv = server(real_time_factor=RTF)
    worker = srv.worker_pid()
    srv.proc.kill()
    srv.proc.wait(10)
    _wait_for(lambda: not _alive(worker), 20, "the idle worker to end")


def test_a_worker_crash_is_reported_and_its_job_left_interrupted_with_nothing_moving(server) -> None:
    srv = server(real_time_factor=RTF, probe=True)
    worker = srv.worker_pid()
    job_id = _start_job(srv)
    os.kill(worker, signal.SIGKILL)
    t_kill = time.time()
    _wait_for(lambda: _job(srv, job_id)["state"] == "interrupted", 20, "the job to be interrupted")
    with srv.client() as c:
        ready = c.get("/v1/ready")
        assert ready.status_code == 503 and "robot is disconnected" in ready.json()["detail"]
        assert "the worker process has ended" in ready.json()["detail"]
        cell = c.get("/v1/cell").json()
        assert cell["robot"]["state"] == "disconnected" and cell["current_job"] is None
        assert c.get("/v1/health").status_code == 200  # the API itself stays up
        # a queued job can still be cancelled: the store decides without the worker
        queued = c.post("/v1/jobs", json=_body(_configs(CONFIGS))).json()["id"]
        r = c.post(f"/v1/jobs/{queued}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
    time.sleep(1.0)
    assert [r for r in srv.probe_rows() if r["t"] > t_kill] == [], "the robot moved after the worker died"
    assert srv.alive()


def test_the_local_command_stops_the_job_without_the_api(server) -> None:
    srv = server(real_time_factor=RTF, probe=True)
    job_id = _start_job(srv, configs=30)
    srv.proc.kill()  # the API is gone; the job measures on
    srv.proc.wait(10)
    t_cmd = time.time()
    cmd = [sys.executable, "-m", "service.console", "worker", "stop", "--config", str(srv.config)]
    out = subprocess.run(cmd, cwd=srv.workdir, env=srv.env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert '"robot_stopped": true' in out.stdout
    time.sleep(1.0)
    rows = [r for r in srv.probe_rows() if r["t"] > t_cmd]
    stops = [r for r in rows if r["kind"] == "stop"]
    assert stops, "no stop reached the robot"
    assert [r for r in rows if r["kind"] == "move" and r["t"] > stops[0]["t"]] == [], "it moved after the stop"
    srv.start()
    assert _job(srv, job_id)["state"] == "cancelled"


def test_the_socket_is_private_and_a_hostile_local_client_cannot_break_the_worker(server) -> None:
    srv = server(real_time_factor=RTF)
    paths = protocol.paths_for(srv.workdir / "data", "cell-1")
    assert stat.S_IMODE(paths.socket.stat().st_mode) == 0o600
    assert stat.S_IMODE(paths.lock.stat().st_mode) == 0o600

    async def attack() -> list[dict]:
        replies = []
        for line in (b"not json\n", b"[1, 2]\n", b"\xff\xfe\n", b'{"op": "format c:"}\n', b'{"op": "cancel"}\n'):
            reader, writer = await asyncio.open_unix_connection(paths.socket)
            writer.write(line)
            await writer.drain()
            got = await asyncio.wait_for(reader.readline(), 5)
            if got:
                replies.append(json.loads(got))
            writer.close()
        reader, writer = await asyncio.open_unix_connection(paths.socket)  # a line longer than the limit
        try:
            writer.write(b"{" + b" " * (protocol.MAX_LINE + 10))
            await writer.drain()
        except ConnectionError:
            pass  # it hung up while we were still writing
        assert await asyncio.wait_for(reader.read(), 10) == b""  # it hangs up
        writer.close()
        return replies

    replies = asyncio.run(attack())
    assert replies == [
        {"ok": False, "error": "unknown op 'format c:'"},
        {"ok": False, "error": "cancel needs a job id"},
    ]
    status = asyncio.run(protocol.request(paths.socket, {"op": "status"}))
    assert status["ok"] and status["status"]["cell"]["robot"]["state"] == "ready"
    with srv.client() as c:
        assert c.get("/v1/ready").status_code == 200


def test_the_worker_takes_its_priority_over_the_api_and_a_name_of_its_own(server) -> None:
    srv = server(real_time_factor=RTF, worker_nice=-3)
    worker = srv.worker_pid()
    api_nice = os.getpriority(os.PRIO_PROCESS, srv.pid)
    allowed = os.geteuid() == 0
    assert os.getpriority(os.PRIO_PROCESS, worker) == (-3 if allowed else api_nice)
    assert api_nice == 0
    # and operators can tell the two apart in ps and top
    assert Path(f"/proc/{worker}/comm").read_text().strip() == "arcpose-worker"
    assert Path(f"/proc/{srv.pid}/comm").read_text().strip() != "arcpose-worker"


def test_a_long_data_folder_puts_the_socket_in_a_private_folder(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    paths = protocol.paths_for(deep, "cell-1")
    assert len(os.fsencode(paths.socket)) <= protocol.SOCKET_PATH_MAX
    assert paths.socket.parent.name == f"arcpose-{os.getuid()}"
    assert paths.lock.parent == deep.resolve()
    protocol.prepare_socket_dir(paths.socket)
    assert stat.S_IMODE(paths.socket.parent.stat().st_mode) == 0o700
    short = protocol.paths_for(tmp_path, "cell-1")
    assert short.socket == tmp_path.resolve() / "worker-cell-1.sock"


def test_an_app_in_process_mode_without_a_worker_says_so(api_settings) -> None:
    from service.api.app import create_app

    app = create_app(api_settings(worker="process"))

    async def start() -> None:
        async with app.router.lifespan_context(app):
            pass

    with pytest.raises(protocol.WorkerUnavailable, match="`arcpose serve` starts one"):
        asyncio.run(asyncio.wait_for(start(), 30))
