"""Fault injection: every TCP driver behind :mod:`faultproxy`, every proxy fault, and whole jobs
through the API over the wire with faults in the tracker and the robot links.

For each driver and fault: the typed error (``drivers.errors``) comes within the call's timeout
+ 1 s, no call hangs (each is guarded by ``asyncio.wait_for(timeout + 2)``), no task, thread or
file descriptor outlives the scenario, and latency below the timeout and single-byte slicing still
succeed. Through the service: a truncated tracker reply stores no point, a beam break is measured
again and the job goes on, a protective stop pauses the job until an ``operate`` token resumes it
(audited), and a link lost mid-move leaves the robot ``unverified`` until it is read back.

Run: ``.venv/bin/pytest tests/test_faults.py -q`` (figures: add ``-s``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
from collections import Counter

import needs
import pytest
import robot_options
from conftest_api import ADMIN, OPERATE, READ, TOKENS, bearer, small_job, wait_for
from faultproxy import FaultProxy

from drivers.errors import Disconnected, MeasurementTimeout, MotionRejected, RobotTimeout
from drivers.interfaces import RobotState
from drivers.robots.modbus import ModbusRobot, ModbusSettings
from drivers.trackers import TrackerLinkLost, make_tracker
from drivers.transport import TransportSettings
from sim.cell import make_sim_cell
from sim.emulators import geocom as geocom_mod
from sim.emulators.emscon import EmsconEmulator
from sim.emulators.modbus import ModbusRobotEmulator

FAST = TransportSettings(connect_attempts=2, backoff_initial_s=0.01, connect_timeout_s=1.0)
FIGURES: list[tuple[str, str, float, float, str]] = []  # driver, fault, elapsed, timeout, outcome


@pytest.fixture(scope="module", autouse=True)
def _summary():
    """With ``-s``: the worst time-to-error against the timeout, per driver."""
    yield
    worst: dict[str, tuple[float, float, str]] = {}
    for driver, fault, elapsed, timeout_s, outcome in FIGURES:
        if outcome != "ok" and (driver not in worst or elapsed - timeout_s > worst[driver][0] - worst[driver][1]):
            worst[driver] = (elapsed, timeout_s, fault)
    print(f"\nFAULTS: {len(FIGURES)} injected; errors {sum(f[-1] != 'ok' for f in FIGURES)}")
    for driver, (elapsed, timeout_s, fault) in sorted(worst.items()):
        print(f"WORST {driver}: {elapsed:.3f} s to the typed error ({fault}), timeout {timeout_s} s")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_checked(make_coro, limit_s: float = 20.0):
    """Run a scenario in a fresh event loop; fail if a task, thread, child process or fd outlives it."""
    return robot_options.run(make_coro(), limit_s, check_fds=True)


# -- the drivers, each behind a proxy ---------------------------------------------------------------


def _sim_cell():
    return make_sim_cell(seed=3, connected=True, acceptance_half_angle_deg=180.0)


class EmsconRig:
    name = "emscon"
    timeout_s = 0.5
    cut_at = 16 + 40  # inside the result packet, after the 16-byte command answer
    errors = {"timeout": (MeasurementTimeout,), "link": (TrackerLinkLost,)}

    async def start(self):
        self.cell = _sim_cell()
        self.emu = await EmsconEmulator(self.cell.tracker).start("127.0.0.1", 0)
        return self.emu.port

    async def connect(self, proxy: FaultProxy):
        self.dev = make_tracker(self.name, proxy.url, settings=FAST)
        await self.dev.connect(2.0)

    async def call(self):
        return await self.dev.measure(self.timeout_s)

    async def recover(self):
        m = await self.dev.measure(5.0)
        assert all(math.isfinite(v) for v in m.xyz_mm)

    async def stop(self):
        await self.dev.close(1.0)
        await self.emu.aclose()


class GeocomRig(EmsconRig):
    name = "geocom"
    cut_at = 12  # inside the reply line

    async def start(self):
        self.cell = _sim_cell()
        self.emu = await geocom_mod.start(port=0, cell=self.cell)
        return self.emu.port


class ModbusRig:
    name = "modbus"
    timeout_s = 1.0  # joints(timeout_s); each request is bounded by request_timeout_s = 0.5
    cut_at = 5  # inside the MBAP header of a reply
    # An unanswered request is Disconnected by design (see drivers/robots/modbus.py)
    errors = {"timeout": (Disconnected, RobotTimeout), "link": (Disconnected,)}

    async def start(self):
        self.emu = ModbusRobotEmulator("127.0.0.1", _free_port(), real_time_factor=10.0)
        await self.emu.start()
        return self.emu.port

    async def connect(self, proxy: FaultProxy):
        self.dev = ModbusRobot(ModbusSettings("127.0.0.1", proxy.port, request_timeout_s=0.5))
        await self.dev.connect(2.0)

    async def call(self):
        q = await self.dev.joints(self.timeout_s)
        assert len(q) == 6 and all(math.isfinite(v) for v in q)
        return q

    async def recover(self):
        if self.dev.state is RobotState.DISCONNECTED:
            await self.dev.connect(2.0)
        await self.call()
        assert self.dev.state is RobotState.READY

    async def stop(self):
        await self.dev.close(2.0)
        await self.emu.stop()


RIGS = {"emscon": EmsconRig, "geocom": GeocomRig, "modbus": ModbusRig}

# fault name -> (how to set the proxy, expected outcome: None = success, else an error kind)
FAULTS = {
    "latency_below_timeout": (lambda p, r: (p.up.set(latency_s=0.05), p.down.set(latency_s=0.1)), None),
    "single_bytes": (lambda p, r: (p.up.set(slice_bytes=1), p.down.set(slice_bytes=1)), None),
    "bandwidth_4kBps": (lambda p, r: p.down.set(bandwidth_bps=4000), None),
    "latency_over_timeout": (lambda p, r: p.down.set(latency_s=3.0), "timeout"),
    "bandwidth_10Bps": (lambda p, r: p.down.set(bandwidth_bps=10), "timeout"),
    "reset_mid_frame": (lambda p, r: p.down.set(cut_after=r.cut_at, cut="reset"), "link"),
    "slow_close": (lambda p, r: p.down.set(cut_after=r.cut_at, cut="slow_close", slow_close_s=0.2), "link"),
    "truncate_then_close": (lambda p, r: p.down.set(cut_after=r.cut_at, cut="close"), "link"),
    "truncate_then_stall": (lambda p, r: p.down.set(cut_after=r.cut_at, cut="stall"), "timeout"),
}


def fault_matrix(rows: list[str], faults: list[str], default: set[str] | None = None) -> list:
    """Every (row, fault) pair as pytest params. The default suite runs a diagonal that gives each
    fault once, on rows taken in turn, so every row sees each kind of outcome; the full matrix runs
    with ``-m slow``. ``default``: the faults kept in the default suite (None: all)."""
    params = []
    kept = [f for f in faults if default is None or f in default]
    for row in rows:
        for fault in faults:
            diagonal = fault in kept and rows[kept.index(fault) % len(rows)] == row
            marks = () if diagonal else (pytest.mark.slow,)
            params.append(pytest.param(row, fault, id=f"{row}-{fault}", marks=marks))
    return params


@pytest.mark.parametrize(("driver", "fault"), fault_matrix(list(RIGS), list(FAULTS)))
def test_proxy_fault_gives_typed_error_in_time_or_succeeds(driver, fault):
    rig = RIGS[driver]()
    setup, expect = FAULTS[fault]

    async def scenario():
        port = await rig.start()
        proxy = await FaultProxy("127.0.0.1", port, lifetime_s=30).start()
        try:
            await rig.connect(proxy)
            await rig.call()  # a clean call first
            setup(proxy, rig)
            t0 = time.monotonic()
            try:
                value = await asyncio.wait_for(rig.call(), rig.timeout_s + 2.0)  # the no-hang guard
                outcome = None
            except TimeoutError as exc:
                if isinstance(exc, rig.errors["timeout"]):
                    value, outcome = None, exc
                else:
                    raise AssertionError(f"{driver} call hung past its timeout under {fault}") from exc
            except Exception as exc:  # noqa: BLE001 - checked below
                value, outcome = None, exc
            elapsed = time.monotonic() - t0
            proxy.clear()
            await asyncio.wait_for(rig.recover(), 8.0)  # the link comes back once the fault is gone
            return value, outcome, elapsed
        finally:
            with contextlib.suppress(Exception):
                await rig.stop()
            await proxy.aclose()

    value, outcome, elapsed = run_checked(scenario)
    FIGURES.append((driver, fault, elapsed, rig.timeout_s, type(outcome).__name__ if outcome else "ok"))
    print(f"FAULT {driver:7s} {fault:22s} {elapsed:6.3f} s (timeout {rig.timeout_s} s) -> {FIGURES[-1][-1]}")
    if expect is None:
        assert outcome is None, f"{fault} must not fail a {driver} call: {outcome!r}"
        assert value is not None
    else:
        assert outcome is not None, f"{fault} gave a value: {value!r}"
        assert isinstance(outcome, rig.errors[expect]), f"{fault}: {type(outcome).__mro__} not {rig.errors[expect]}"
        assert value is None  # nothing comes out of a truncated or cut reply
    assert elapsed < rig.timeout_s + 1.0


async def _cut_mid_move(emu, proxy, robot) -> float:
    """Start a 2 s move, pull the cable 0.2 s in; the seconds until the move call raised."""
    await robot.connect(2.0)
    move = asyncio.create_task(robot.move_joints([60, 0, 0, 0, 0, 0], 30, 3.0))
    while robot.state is not RobotState.MOVING:
        await asyncio.sleep(0.01)
    await asyncio.sleep(0.2)
    proxy.drop_all(rst=True)  # the cable is pulled mid-move
    t0 = time.monotonic()
    with pytest.raises(Disconnected):
        await asyncio.wait_for(move, 3.0 + 2.0)
    return time.monotonic() - t0


def _modbus_behind_proxy(body):
    async def scenario():
        emu = ModbusRobotEmulator("127.0.0.1", _free_port(), real_time_factor=1.0)
        await emu.start()
        proxy = await FaultProxy("127.0.0.1", emu.port, lifetime_s=30).start()
        robot = ModbusRobot(ModbusSettings("127.0.0.1", proxy.port, request_timeout_s=0.5))
        try:
            return await body(emu, proxy, robot)
        finally:
            await robot.close(2.0)
            await proxy.aclose()
            await emu.stop()

    return run_checked(scenario)


def test_modbus_link_lost_mid_move_leaves_the_robot_unverified_until_read_back():
    async def body(emu, proxy, robot):
        elapsed = await _cut_mid_move(emu, proxy, robot)
        assert robot.state is RobotState.DISCONNECTED
        await robot.connect(2.0)
        assert robot.state is RobotState.UNVERIFIED
        moves = len(emu.stats["moves"])
        with pytest.raises(MotionRejected, match="unverified"):
            await robot.move_joints([0] * 6, 30, 3.0)
        assert len(emu.stats["moves"]) == moves  # refused before the wire
        q = await robot.joints(1.0)  # read back
        assert robot.state is RobotState.READY and 0 < q[0] < 60
        return elapsed

    elapsed = _modbus_behind_proxy(body)
    FIGURES.append(("modbus", "reset_mid_move", elapsed, 3.0, "Disconnected"))
    assert elapsed < 3.0 + 1.0


def test_modbus_read_back_after_a_cut_move_does_not_report_ready_while_the_robot_still_moves():
    async def body(emu, proxy, robot):
        await _cut_mid_move(emu, proxy, robot)
        await robot.connect(2.0)
        await robot.joints(1.0)
        if robot.state is RobotState.READY:
            assert emu.robot.state is not RobotState.MOVING, "READY while the controller still moves"
        await robot.move_joints([0] * 6, 90, 5.0)  # and the next move works

    _modbus_behind_proxy(body)


# -- UR: ur-rtde in a worker process, against the controller emulator in a process of its own ------------

UR_PORTS = (29999, 30003, 30004)  # fixed in ur-rtde: one proxy per port, on a loopback address of its own
UR_FAULTS = {
    "latency_below_timeout": (lambda p: p.down.set(latency_s=0.02), None),
    "single_bytes": (lambda p: p.down.set(slice_bytes=1, slice_gap_s=0.0), None),
    "reset_mid_frame": (lambda p: p.down.set(cut_after=100, cut="reset"), "error"),
    "truncate_then_stall": (lambda p: p.down.set(cut_after=100, cut="stall"), "error"),
    "truncate_then_close": (lambda p: p.down.set(cut_after=100, cut="close"), "error"),
    "slow_close": (lambda p: p.down.set(cut_after=100, cut="slow_close", slow_close_s=0.2), "error"),
    "bandwidth_10Bps": (lambda p: p.down.set(bandwidth_bps=10), "error"),
}


@pytest.fixture(scope="module")
def ur_emulator():
    needs.module("rtde_control", reason="ur-rtde==1.6.5 is not installed")
    from robot_options import loopback_host

    from sim.emulators.ur import URControllerProcess

    with URControllerProcess(loopback_host(), real_time_factor=4.0) as emu:
        yield emu


async def _ur_fault(emu, setup, after_s: float = 0.7):
    from robot_options import loopback_host

    from drivers.robots.ur import URRobot, URSettings

    front = loopback_host()
    proxies = [await FaultProxy(emu.host, p, host=front, port=p, lifetime_s=30).start() for p in UR_PORTS]
    robot = URRobot(URSettings(front))
    try:
        await robot.connect(10.0)
        await robot.joints(2.0)
        setup(proxies[2])  # the RTDE stream (30004), controller to driver
        await asyncio.sleep(after_s)  # past stale_s (0.5 s): the driver must not serve old data as new
        t0 = time.monotonic()
        try:
            value, outcome = await asyncio.wait_for(robot.joints(2.0), 2.0 + 2.0), None
        except TimeoutError as exc:
            if not isinstance(exc, RobotTimeout):
                raise AssertionError("UR joints() hung past its timeout") from exc
            value, outcome = None, exc
        except Exception as exc:  # noqa: BLE001 - checked by the caller
            value, outcome = None, exc
        elapsed, state = time.monotonic() - t0, robot.state
        for p in proxies:
            p.clear()
        await robot.connect(10.0)
        assert len(await robot.joints(2.0)) == 6  # back once the fault is gone
        return value, outcome, elapsed, state
    finally:
        await robot.close(3.0)
        for p in proxies:
            await p.aclose()


@pytest.mark.parametrize(
    ("row", "fault"), fault_matrix(["ur"], list(UR_FAULTS), {"single_bytes", "reset_mid_frame", "truncate_then_stall"})
)
def test_ur_proxy_fault_gives_typed_error_in_time_or_succeeds(ur_emulator, row, fault):
    import multiprocessing

    setup, expect = UR_FAULTS[fault]
    children = {p.pid for p in multiprocessing.active_children()}
    value, outcome, elapsed, state = run_checked(lambda: _ur_fault(ur_emulator, setup), limit_s=40.0)
    assert {p.pid for p in multiprocessing.active_children()} <= children  # the worker process is gone
    FIGURES.append(("ur", fault, elapsed, 2.0, type(outcome).__name__ if outcome else "ok"))
    print(f"FAULT ur      {fault:22s} {elapsed:6.3f} s (timeout 2.0 s) -> {FIGURES[-1][-1]}")
    if expect is None:
        assert outcome is None and value is not None, outcome
    else:
        from drivers.errors import DeviceError

        # Disconnected (no RTDE data for stale_s, or the sockets closed), or RobotTimeout when
        # ur-rtde itself blocks while it reconnects; never the last joints served as new: no data
        # came for longer than stale_s (see docs/reliability.md, "Fault injection", bug 4).
        assert isinstance(outcome, DeviceError), f"joints() answered {value} from a stalled stream"
        assert state is RobotState.DISCONNECTED, state  # not "ready" with a wedged worker behind it
    assert elapsed < 2.0 + 1.0


@pytest.mark.parametrize("fault", ["reset_mid_frame", "truncate_then_stall"])
def test_ur_proxy_fault_during_a_move_is_a_lost_link_and_leaves_the_position_unverified(ur_emulator, fault):
    """The RTDE stream breaks while the robot moves: the move ends with a typed error within a
    second or two (not at its own 20 s timeout), the driver is disconnected, and after the
    reconnect it refuses to move until the position is read back."""
    from robot_options import loopback_host

    from drivers.errors import DeviceError, MotionRejected
    from drivers.robots.ur import URRobot, URSettings

    setup, _ = UR_FAULTS[fault]

    async def scenario():
        front = loopback_host()
        proxies = [await FaultProxy(ur_emulator.host, p, host=front, port=p, lifetime_s=30).start() for p in UR_PORTS]
        robot = URRobot(URSettings(front))
        try:
            await robot.connect(10.0)
            start = await robot.joints(2.0)
            target = [start[0] - 300 if start[0] > 0 else start[0] + 300, *start[1:]]
            move = asyncio.create_task(robot.move_joints(target, 10, 20.0))  # 30 s of motion (7.5 s here)
            await asyncio.sleep(0.3)
            assert robot.state is RobotState.MOVING
            setup(proxies[2])
            t0 = time.monotonic()
            with pytest.raises(DeviceError) as err:
                await move
            elapsed, state = time.monotonic() - t0, robot.state
            for p in proxies:
                p.clear()
            await robot.connect(10.0)
            after = robot.state
            with pytest.raises(MotionRejected, match="unverified"):
                await robot.move_joints(start, 30, 5.0)
            await robot.joints(2.0)
            return err.value, elapsed, state, after, robot.state
        finally:
            await robot.close(3.0)
            for p in proxies:
                await p.aclose()

    error, elapsed, state, after, verified = run_checked(scenario, limit_s=60.0)
    FIGURES.append(("ur", f"{fault}_mid_move", elapsed, 20.0, type(error).__name__))
    print(f"FAULT ur      {fault + ' mid-move':22s} {elapsed:6.3f} s (move timeout 20 s) -> {type(error).__name__}")
    assert elapsed < URSettings(loopback_host()).answer_s + 1.0
    assert state is RobotState.DISCONNECTED
    assert after is RobotState.UNVERIFIED
    assert verified is RobotState.READY


@pytest.mark.parametrize(("port", "fault"), fault_matrix([29999, 30003], ["reset", "stall", "latency"]))
def test_ur_fault_on_the_dashboard_or_script_port_at_connect(ur_emulator, port, fault):
    """ur-rtde talks to the dashboard (29999) and script (30003) ports while it connects: a fault
    there gives a typed error within the connect timeout + 1 s, or a connection that works."""
    from robot_options import loopback_host

    from drivers.errors import DeviceError
    from drivers.robots.ur import URRobot, URSettings

    setting = {
        "reset": {"cut_after": 10, "cut": "reset"},
        "stall": {"cut_after": 10, "cut": "stall"},
        "latency": {"latency_s": 0.05},
    }[fault]

    async def scenario():
        front = loopback_host()
        proxies = [await FaultProxy(ur_emulator.host, p, host=front, port=p, lifetime_s=30).start() for p in UR_PORTS]
        proxies[UR_PORTS.index(port)].down.set(**setting)
        robot = URRobot(URSettings(front))
        t0 = time.monotonic()
        try:
            try:
                await robot.connect(5.0)
            except DeviceError as exc:
                return exc, time.monotonic() - t0, robot.state
            start = await robot.joints(2.0)
            await robot.move_joints([start[0] + 5, *start[1:]], 30, 5.0)  # and it moves
            return None, time.monotonic() - t0, robot.state
        finally:
            await robot.close(3.0)
            for p in proxies:
                await p.aclose()

    error, elapsed, state = run_checked(scenario, limit_s=30.0)
    print(f"FAULT ur      {port} {fault:8s} at connect {elapsed:6.3f} s -> {type(error).__name__ if error else 'ok'}")
    if error is None:
        assert state is RobotState.READY
    else:
        assert state is RobotState.DISCONNECTED
        assert elapsed < 5.0 + 1.0


def test_proxy_is_loopback_only_and_stops_by_itself():
    with pytest.raises(ValueError, match="loopback"):
        FaultProxy("192.0.2.1", 700)
    with pytest.raises(ValueError, match="loopback"):
        FaultProxy("127.0.0.1", 700, host="0.0.0.0")

    async def scenario():
        proxy = await FaultProxy("127.0.0.1", _free_port(), lifetime_s=0.2).start()
        await asyncio.sleep(0.4)
        with pytest.raises(OSError):
            await asyncio.open_connection("127.0.0.1", proxy.port)

    run_checked(scenario)


# -- whole jobs through the API, over the wire, behind proxies ------------------------------------------


@contextlib.asynccontextmanager
async def wired(api, seed: int = 11):
    """A sim cell behind the Modbus and emScon emulators, each behind a fault proxy, and the app on it."""
    cell = make_sim_cell("ha06", seed=seed, connected=True)
    robot_emu = ModbusRobotEmulator("127.0.0.1", _free_port(), robot=cell.robot)
    await robot_emu.start()
    tracker_emu = await EmsconEmulator(cell.tracker).start("127.0.0.1", 0)
    rproxy = await FaultProxy("127.0.0.1", robot_emu.port, lifetime_s=80).start()
    tproxy = await FaultProxy("127.0.0.1", tracker_emu.port, lifetime_s=80).start()
    settings = {
        "robot": {"driver": "modbus", "host": "127.0.0.1", "port": rproxy.port},
        "tracker": {"driver": "emscon", "url": tproxy.url, "at_mm": list(cell.tracker_position_mm())},
        "tokens": TOKENS,
    }
    try:
        async with api(**settings) as (app, client):
            ns = type("Wired", (), {})()
            ns.__dict__.update(cell=cell, robot_emu=robot_emu, tracker_emu=tracker_emu, rproxy=rproxy, tproxy=tproxy)
            ns.app, ns.client = app, client
            yield ns
    finally:
        await tproxy.aclose()
        await rproxy.aclose()
        await tracker_emu.aclose()
        await robot_emu.stop()


async def _until(pred, timeout_s: float = 30.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.001)


def _stored(w, job_id: str) -> int:
    return w.app.state.ctx.store.points(job_id, 1, 0)[1]


async def _points(w, job_id: str) -> list[dict]:
    r = await w.client.get(f"/v1/jobs/{job_id}/points", params={"limit": 5000}, headers=bearer(READ))
    assert r.status_code == 200, r.text
    return r.json()["items"]


def _events(w, job_id: str, kind: str) -> list[dict]:
    return [e for e in w.app.state.ctx.store.events(job_id, 0, 100000) if e["kind"] == kind]


async def _post(w, body=None) -> str:
    r = await w.client.post("/v1/jobs", json=body or small_job(), headers=bearer(OPERATE))
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _no_duplicates(points: list[dict]) -> None:
    keys = Counter((p["set"], p["sweep"], p["point"], p["pass"]) for p in points)
    assert max(keys.values()) == 1, [k for k, n in keys.items() if n > 1]
    for p in points:
        assert all(math.isfinite(v) for v in p["xyz_mm"]) and abs(sum(p["xyz_mm"])) > 0


@pytest.mark.anyio
async def test_job_goes_on_after_a_beam_break_and_a_truncated_tracker_reply_stores_nothing(api):
    async with wired(api) as w:
        job_id = await _post(w)
        await _until(lambda: _stored(w, job_id) >= 6, what="6 points")
        w.tracker_emu.faults.inject("beam_break")
        await _until(lambda: _events(w, job_id, "beam_break"), what="the beam break")
        n = _stored(w, job_id)
        await _until(lambda: _stored(w, job_id) >= n + 4, what="4 more points")
        measured_before = w.cell.tracker.measure_count
        w.tproxy.down.set(cut_after=16 + 40, cut="close", cut_times=1)  # the next result, cut mid-packet
        await _until(lambda: w.tproxy.down.cuts >= 1, what="the truncation")
        job = await wait_for(w.client, job_id, timeout_s=60, headers=bearer(READ))
        assert job["state"] == "succeeded", (job["state"], job.get("reason"), job.get("error"))
        points = await _points(w, job_id)
        breaks = _events(w, job_id, "beam_break")
    assert measured_before > 0
    kinds = [b["data"]["error"].split(":")[0] for b in breaks]
    assert "BeamBroken" in kinds and "TrackerLinkLost" in kinds, kinds
    _no_duplicates(points)
    # the measurement whose reply was cut was measured again: one point for it, not two
    cut = next(b["data"] for b in breaks if b["data"]["error"].startswith("TrackerLinkLost"))
    same = [p for p in points if p["sweep"] == cut["sweep"] and p["point"] == cut["point"]]
    assert len(same) == len({p["pass"] for p in same}) >= 1
    assert len(points) == 11 * 4  # every sweep complete, nothing extra


async def _garble_a_reply(w) -> tuple[dict, list[dict], list[dict]]:
    job_id = await _post(w)
    await _until(lambda: _stored(w, job_id) >= 6, what="6 points")
    n = _stored(w, job_id)
    w.tracker_emu.faults.inject("garbage")  # the next StartMeasurement is answered with garbage
    job = await wait_for(w.client, job_id, timeout_s=60, headers=bearer(READ))
    return job, await _points(w, job_id), w.app.state.ctx.store.events(job_id, 0, 100000), n


@pytest.mark.anyio
async def test_a_garbled_tracker_reply_stores_nothing_is_measured_again_and_the_job_goes_on(api):
    async with wired(api) as w:
        job, points, events, n = await _garble_a_reply(w)
    _no_duplicates(points)
    # the garbled reply was not stored: every measurement has one point (the good re-measure), and
    # the retry shows in the events as a typed tracker error
    assert job["state"] == "succeeded", (job["state"], job.get("reason"), job.get("error"))
    assert any("TrackerProtocolError" in str(e) for e in events), "no retry event for the garbled reply"


async def _protective_stop(w) -> tuple[str, int]:
    """Post a job, protective-stop the robot mid-move; the job id and the move count at the pause."""
    job_id = await _post(w)
    await _until(lambda: _stored(w, job_id) >= 4, what="4 points")
    w.cell.robot.inject_fault(w.cell.robot.move_count + 2, "protective_stop", 0.5)
    job = await wait_for(w.client, job_id, states=("paused", "failed", "succeeded"), headers=bearer(READ))
    assert job["state"] == "paused", job
    return job_id, w.cell.robot.move_count


@pytest.mark.anyio
async def test_protective_stop_pauses_with_no_motion_until_an_operator_resumes_and_the_audit_records_it(api):
    async with wired(api) as w:
        job_id, moves = await _protective_stop(w)
        points = _stored(w, job_id)
        await asyncio.sleep(0.8)
        assert w.cell.robot.move_count == moves and _stored(w, job_id) == points  # no further motion
        assert w.robot_emu.stats["moves"] and len(w.robot_emu.stats["moves"]) == moves
        r = await w.client.post(f"/v1/jobs/{job_id}/resume", headers=bearer(READ))
        assert r.status_code == 403, r.text
        audit = (await w.client.get("/v1/audit", headers=bearer(ADMIN))).json()["items"]
        assert not [a for a in audit if a["action"] == "resume"]  # a refused resume is no resume
        w.robot_emu.inject("reset")  # the operator clears the stop at the pendant
        r = await w.client.post(f"/v1/jobs/{job_id}/resume", headers=bearer(OPERATE))
        assert r.status_code == 200, r.text
        audit = (await w.client.get("/v1/audit", headers=bearer(ADMIN))).json()["items"]
        stops = _events(w, job_id, "protective_stop")
        await w.client.post(f"/v1/jobs/{job_id}/cancel", headers=bearer(OPERATE))
        await wait_for(w.client, job_id, headers=bearer(READ))
    resumes = [a for a in audit if a["action"] == "resume" and a["job_id"] == job_id]
    assert len(resumes) == 1 and resumes[0]["actor"] == "operator", audit
    assert len(stops) == 1


@pytest.mark.anyio
async def test_a_resumed_job_goes_on_after_the_protective_stop_is_reset(api):
    async with wired(api) as w:
        job_id, moves = await _protective_stop(w)
        w.robot_emu.inject("reset")
        r = await w.client.post(f"/v1/jobs/{job_id}/resume", headers=bearer(OPERATE))
        assert r.status_code == 200, r.text
        await asyncio.sleep(0.5)
        job = await wait_for(w.client, job_id, states=("paused", "succeeded", "failed"), headers=bearer(READ))
        reason = _events(w, job_id, "state")[-1]["data"]["reason"]
        if job["state"] == "paused":
            await w.client.post(f"/v1/jobs/{job_id}/cancel", headers=bearer(OPERATE))
            await wait_for(w.client, job_id, headers=bearer(READ))
    assert job["state"] == "succeeded", (job["state"], reason, w.robot_emu.get("fault"))


@pytest.mark.anyio
async def test_link_lost_mid_move_leaves_the_robot_unverified_until_read_back(api):
    async with wired(api) as w:
        driver = w.app.state.ctx.cell.robot
        job_id = await _post(w)
        await _until(lambda: _stored(w, job_id) >= 4, what="4 points")
        await _until(lambda: driver.state is RobotState.MOVING, what="a move")
        w.rproxy.drop_all(rst=True)
        t0 = time.monotonic()
        job = await wait_for(w.client, job_id, states=("paused", "failed", "interrupted"), headers=bearer(READ))
        elapsed = time.monotonic() - t0
        cell_down = (await w.client.get("/v1/cell", headers=bearer(READ))).json()
        moves = w.cell.robot.move_count
        await driver.connect(2.0)  # the link is back
        cell_back = (await w.client.get("/v1/cell", headers=bearer(READ))).json()
        with pytest.raises(MotionRejected):
            await driver.move_joints([0] * 6, 30, 3.0)
        assert w.cell.robot.move_count == moves
        second = await _post(w)  # a new job reads the robot back before it moves
        # real-time moves: back from where the link dropped, the approach move, then the first point
        await _until(lambda: _stored(w, second) >= 1, timeout_s=60.0, what="a point of the second job")
        cell_read = (await w.client.get("/v1/cell", headers=bearer(READ))).json()
        await w.client.post(f"/v1/jobs/{second}/cancel", headers=bearer(OPERATE))
        await wait_for(w.client, second, headers=bearer(READ))
    FIGURES.append(("service", "reset_mid_move", elapsed, 1.0, job["state"]))  # request_timeout_s 1.0
    assert job["state"] == "failed" and "Disconnected" in str(job), job
    assert cell_down["robot"]["state"] == "disconnected", cell_down
    assert cell_back["robot"]["state"] == "unverified", cell_back
    assert cell_read["robot"]["state"] in ("ready", "moving"), cell_read
