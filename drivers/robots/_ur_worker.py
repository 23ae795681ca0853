"""The UR worker process: the only place that calls ur-rtde.

ur-rtde's calls block and hold the GIL (a constructor or ``disconnect()`` stalls every other
Python thread for up to a second), so :class:`drivers.robots.ur.URRobot` runs them here, in a
process of their own, and talks to it over a pipe: one JSON object per line on stdin
(requests) and on a duplicate of the original stdout (replies). ur-rtde's own ``std::cout``
chatter is sent to stderr, which the parent logs.

Requests ``{"id": n, "op": ..., ...}``; replies ``{"id": n, "ok": true, "result": ...}`` or
``{"id": n, "ok": false, "error": "<drivers.errors class name>", "message": ..., "fatal": bool}``.
``fatal`` means the link is gone: the parent kills this process and reconnects from scratch.

Ops: ``connect`` (host, frequency_hz, watchdog_hz, flags), ``state``, ``joints``, ``move``
(target_deg, speed_deg_s, accel_deg_s2; the reply comes when the move ends), ``stop``,
``close``. Between requests the worker kicks the controller-side watchdog, watches the safety
bits, the link (connected, data timestamps advancing) and the move in progress. While a move is
in progress the parent must send something at least every ``parent_timeout_s``; if it falls
silent (it died, or its event loop hung), the worker stops the robot.

Units on the pipe are degrees; ur-rtde takes radians.
"""

from __future__ import annotations

import json
import math
import os
import select
import sys
import time
from typing import Any

# safety_status_bits (RTDE guide): 2 protective stop, 5 system e-stop, 6 robot e-stop, 7 e-stop
PSTOP_BITS = 1 << 2
ESTOP_BITS = (1 << 5) | (1 << 6) | (1 << 7)
RECEIVE_VARIABLES = ["timestamp", "actual_q", "safety_status_bits", "robot_mode", "safety_mode"]


class _Fail(Exception):
    def __init__(self, kind: str, message: str, fatal: bool = False) -> None:
        super().__init__(message)
        self.kind = kind
        self.fatal = fatal


class Worker:
    def __init__(self, out) -> None:
        self.out = out
        self.ctrl: Any = None
        self.recv: Any = None
        self.opts: dict[str, Any] = {}
        self.move: dict[str, Any] | None = None
        self.last_msg = time.monotonic()
        self.last_kick = 0.0
        self.last_ts: float | None = None
        self.last_ts_change = time.monotonic()
        self.running = True

    # -- pipe --------------------------------------------------------------------------------------

    def reply(self, rid: Any, result: Any = None) -> None:
        self.out.write(json.dumps({"id": rid, "ok": True, "result": result}) + "\n")
        self.out.flush()

    def fail(self, rid: Any, exc: _Fail) -> None:
        msg = {"id": rid, "ok": False, "error": exc.kind, "message": str(exc), "fatal": exc.fatal}
        self.out.write(json.dumps(msg) + "\n")
        self.out.flush()

    def run(self) -> None:
        buf = b""
        fd = sys.stdin.fileno()
        while self.running:
            ready, _, _ = select.select([fd], [], [], 0.005)
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:  # the parent is gone: stop the robot and leave
                    self.shutdown()
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if line.strip():
                        self.last_msg = time.monotonic()
                        req = json.loads(line)
                        if req.get("op") == "ping":  # the parent's heartbeat: "I am not stuck"
                            self.reply(req.get("id"), "pong")
                        else:
                            self.handle(req)
                        if not self.running:
                            return
            self.tick()

    def handle(self, req: dict[str, Any]) -> None:
        rid = req.get("id")
        op = req.get("op")
        try:
            fn = getattr(self, f"op_{op}", None)
            if fn is None:
                raise _Fail("RobotError", f"unknown op {op!r}")
            result = fn(rid, req)
            if result is not _PENDING:
                self.reply(rid, result)
        except _Fail as exc:
            self.fail(rid, exc)
        except Exception as exc:  # ur-rtde raises RuntimeError and friends
            self.fail(rid, _Fail("Disconnected", f"{type(exc).__name__}: {exc}", fatal=True))

    # -- link health ---------------------------------------------------------------------------------

    def safety(self) -> str:
        bits = int(self.recv.getSafetyStatusBits())
        if bits & ESTOP_BITS:
            return "estop"
        if bits & PSTOP_BITS:
            return "protective_stop"
        return "normal"

    def link_problem(self) -> str | None:
        if self.ctrl is None or self.recv is None:
            return "not connected"
        if not self.ctrl.isConnected() or not self.recv.isConnected():
            return "the RTDE connection to the controller was lost"
        self.track_data()
        quiet = time.monotonic() - self.last_ts_change
        if quiet > self.opts.get("stale_s", 0.5):
            return f"no RTDE data from the controller for {quiet:.2f} s"
        return None

    def track_data(self) -> None:
        """Note when the RTDE timestamp last changed. Called every tick (5 ms), not only on a
        request: looked at only then, the first look after a stall would see a change (the data
        from before the stall) and take stale joints for fresh."""
        ts = float(self.recv.getTimestamp())
        if ts != self.last_ts:
            self.last_ts, self.last_ts_change = ts, time.monotonic()

    def require_link(self) -> None:
        problem = self.link_problem()
        if problem is not None:
            raise _Fail("Disconnected", problem, fatal=True)

    def joints_deg(self) -> list[float]:
        q = [math.degrees(v) for v in self.recv.getActualQ()]
        if len(q) != 6 or not all(math.isfinite(v) and abs(v) < 1e4 for v in q):
            raise _Fail("Disconnected", f"implausible joint angles from the controller: {q}", fatal=True)
        return q

    def status_key(self) -> tuple[int, int, bool]:
        s = self.ctrl.getAsyncOperationProgressEx()
        return int(s.operationId()), int(s.changeCount()), bool(s.isAsyncOperationRunning())

    # -- ops -----------------------------------------------------------------------------------------

    def op_connect(self, rid: Any, req: dict[str, Any]) -> Any:
        try:
            import rtde_control
            import rtde_receive
        except ImportError as exc:
            raise _Fail("RobotError", f"ur-rtde is not installed ({exc}); pip install ur-rtde==1.6.5") from exc
        self.opts = req
        host, freq = req["host"], float(req["frequency_hz"])
        flags = int(req.get("flags", 1))
        try:
            self.ctrl = rtde_control.RTDEControlInterface(host, freq, flags)
            self.recv = rtde_receive.RTDEReceiveInterface(host, freq, RECEIVE_VARIABLES)
        except Exception as exc:
            raise _Fail("Disconnected", f"cannot connect to the UR controller at {host}: {exc}", fatal=True) from exc
        self.arm_watchdog()
        self.last_ts, self.last_ts_change = None, time.monotonic()
        return self.op_state(rid, req)

    def arm_watchdog(self) -> None:
        hz = float(self.opts.get("watchdog_hz", 0.0))
        if hz > 0 and not self.ctrl.setWatchdog(hz):
            raise _Fail("Disconnected", "the controller did not accept the RTDE watchdog", fatal=True)
        self.last_kick = time.monotonic()

    def op_state(self, rid: Any, req: dict[str, Any]) -> Any:
        self.require_link()
        return {"joints_deg": self.joints_deg(), "safety": self.safety(), "moving": self.move is not None}

    def op_joints(self, rid: Any, req: dict[str, Any]) -> Any:
        self.require_link()
        return self.joints_deg()

    def op_move(self, rid: Any, req: dict[str, Any]) -> Any:
        self.require_link()
        if self.move is not None:
            raise _Fail("MotionRejected", "already moving")
        self.check_safety()
        if not self.ctrl.isProgramRunning():
            raise _Fail("Disconnected", "the ur-rtde control script is not running on the controller", fatal=True)
        self.arm_watchdog()  # ur-rtde re-uploads its script after its own reconnects, unarmed
        target = [float(v) for v in req["target_deg"]]
        q = [math.radians(v) for v in target]
        before = self.status_key()
        ok = self.ctrl.moveJ(q, math.radians(req["speed_deg_s"]), math.radians(req["accel_deg_s2"]), True)
        if not ok:
            self.check_safety()
            self.require_link()
            if not self.ctrl.isProgramRunning():
                raise _Fail("Disconnected", "the ur-rtde control script stopped", fatal=True)
            raise _Fail("MotionRejected", "the controller did not accept the move")
        self.move = {"id": rid, "target": target, "before": before[:2], "stop": None, "t0": time.monotonic()}
        return _PENDING

    def check_safety(self) -> None:
        s = self.safety()
        if s == "estop":
            raise _Fail("EmergencyStop", "emergency stop (safety status bits)")
        if s == "protective_stop":
            raise _Fail("ProtectiveStop", "protective stop (safety status bits)")

    def op_stop(self, rid: Any, req: dict[str, Any]) -> Any:
        self.require_link()
        self.ctrl.stopJ(math.radians(float(self.opts.get("stop_accel_deg_s2", 230.0))), False)
        if self.move is not None:
            self.move["stop"] = True
            self.finish_move()
        return None

    def op_close(self, rid: Any, req: dict[str, Any]) -> Any:
        self.shutdown()
        return None

    def shutdown(self) -> None:
        """Stop the robot and the control script, best effort, and leave without ur-rtde's
        ``disconnect()`` (it sleeps for half a second)."""
        self.running = False
        if self.ctrl is not None and self.ctrl.isConnected():
            try:
                if self.move is not None:
                    self.ctrl.stopJ(math.radians(float(self.opts.get("stop_accel_deg_s2", 230.0))), False)
                self.ctrl.stopScript()
            except Exception:
                pass
        if self.move is not None:
            self.fail(self.move["id"], _Fail("MotionStopped", "the connection was closed during the move"))
            self.move = None

    # -- between requests ----------------------------------------------------------------------------

    def tick(self) -> None:
        if self.ctrl is None:
            return
        now = time.monotonic()
        hz = float(self.opts.get("watchdog_hz", 0.0))
        try:
            if hz > 0 and now - self.last_kick > 1.0 / (4.0 * hz) and self.ctrl.isConnected():
                self.ctrl.kickWatchdog()
                self.last_kick = now
            if self.recv is not None:
                self.track_data()
            if self.move is not None:
                self.finish_move()
        except Exception as exc:
            if self.move is not None:
                mid, self.move = self.move["id"], None
                self.fail(mid, _Fail("Disconnected", f"{type(exc).__name__}: {exc}", fatal=True))

    def finish_move(self) -> None:
        """Answer the move request if it has ended, one way or another."""
        move = self.move
        assert move is not None
        try:
            problem = self.link_problem()
            if problem is not None:
                raise _Fail("Disconnected", problem + " during the move", fatal=True)
            if time.monotonic() - self.last_msg > float(self.opts.get("parent_timeout_s", 1.0)):
                self.ctrl.stopJ(math.radians(float(self.opts.get("stop_accel_deg_s2", 230.0))), False)
                raise _Fail("RobotTimeout", "arcpose fell silent during the move; the robot was stopped")
            self.check_safety()
            op, changes, running = self.status_key()
            if running or (op, changes) == tuple(move["before"]):
                if not self.ctrl.isProgramRunning():
                    raise _Fail("Disconnected", "the ur-rtde control script stopped during the move", fatal=True)
                return
            q = self.joints_deg()
            err = max(abs(a - b) for a, b in zip(q, move["target"], strict=True))
            if err <= float(self.opts.get("in_position_deg", 0.05)):
                self.move = None
                self.reply(move["id"], q)
                return
            if move["stop"]:
                raise _Fail("MotionStopped", "stop() ended the move")
            # The receive stream may lag the control stream by a package or two: give the joints
            # and the safety bits a moment to arrive before calling it a halt.
            first = move.setdefault("short_since", time.monotonic())
            if time.monotonic() - first < float(self.opts.get("settle_grace_s", 0.25)):
                return
            raise _Fail(
                "Disconnected",
                f"the controller halted the move {err:.3f} deg from its target (program stopped or restarted)",
                fatal=True,
            )
        except _Fail as exc:
            self.move = None
            self.fail(move["id"], exc)


_PENDING = object()


def main() -> None:
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # ur-rtde writes to std::cout; keep it off the reply pipe
    worker = Worker(out)  # kept alive to the end: ur-rtde's destructors disconnect and sleep 0.5 s each
    worker.run()
    out.flush()
    sys.stderr.flush()
    os._exit(0)  # leave without running those destructors


if __name__ == "__main__":
    main()
