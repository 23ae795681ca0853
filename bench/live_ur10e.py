"""A live calibration job through ``arcpose serve`` with the UR and emScon drivers (issue 12).

A child process holds one simulated UR10e cell (``sim.cell.make_sim_cell``): the UR controller
emulator (RTDE, dashboard and script ports, driven by ur-rtde in the server's UR driver) and the
emScon tracker emulator measure the same sim arm. A real ``arcpose serve`` subprocess
(SQLite, loopback) runs a planned job of ``--configs`` + ``--validation`` sweeps (6 x 20 deg) on
it, with the unidirectional approach and ``model`` ``auto`` (the default).

The figure is the validation error against the truth: for each validation sweep, the calibrated
model's prediction (``POST /v1/models/{id}/predict`` at the read-back joints of its first point)
against the true position of that point as it was measured (the emulator's tracker records the
truth behind every measurement). Beside it, the job's own figure against the measured poses.

Runs, on the same seed and plan:

- ``ideal``: the arm with ideal joints (the baseline);
- ``realistic``: realistic joints (transmission error, backlash, noise: ``docs/joints.md``);
- ``realistic, geometric``: the same with ``model`` ``geometric`` (what a geometric model leaves);
- ``low`` (not run by default, a diagnostic): the same realistic joints without their transmission-error terms
  above 12 cycles per joint turn, which a joint seen at one angle per configuration cannot resolve.

Goals (issue 12): realistic, mean <= 0.020 mm and max <= 0.060 mm against the truth.

    python bench/live_ur10e.py [--configs 56] [--validation 20] [--seed 1] [--rtf 10] [--check]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import ROOT, Goals
from conftest_db import Server, write_config

HOST = "127.0.91.2"  # a loopback address of this bench's own: ur-rtde's ports are fixed
TOKEN = "live-bench-" + "k" * 24  # real devices need API tokens


def _cell_main(conn, host: str, robot: str, seed: int, joint_errors: str, rtf: float) -> None:
    """The child: one sim cell behind the UR and emScon emulators; answers ``truth`` requests."""
    import asyncio

    from sim.cell import make_sim_cell
    from sim.emulators.emscon import EmsconEmulator
    from sim.emulators.ur import URControllerEmulator

    errors: Any = joint_errors
    if joint_errors == "realistic-low":  # the same realistic joints without their terms above 12 cycles a turn
        from dataclasses import replace

        je = make_sim_cell(robot, seed=seed, joint_errors="realistic").robot.joint_errors
        errors = replace(je, amplitude_deg=np.where(je.orders > 12, 0.0, je.amplitude_deg))

    async def main() -> None:
        cell = make_sim_cell(robot, seed=seed, joint_errors=errors, real_time_factor=rtf, connected=True)
        ur = URControllerEmulator(host, robot=cell.robot)
        try:
            await ur.start()
            tracker = await EmsconEmulator(cell.tracker).start("127.0.0.1", 0)
        except OSError as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            return
        info = {
            "tracker_url": tracker.url,
            "tracker_at_mm": list(cell.tracker_position_mm()),
            "encoder_noise_deg": cell.robot.encoder_noise_deg,
        }
        conn.send(("ready", info))
        loop = asyncio.get_running_loop()
        done = asyncio.Event()

        def on_request() -> None:
            try:
                op, arg = conn.recv()
            except (EOFError, OSError):
                done.set()
                return
            if op == "truth":
                try:
                    conn.send(("ok", [list(t.xyz_mm) for t in cell.tracker.truth_of(arg)]))
                except KeyError as exc:
                    conn.send(("error", str(exc)))
            else:
                conn.send(("ok", None))
                done.set()

        loop.add_reader(conn.fileno(), on_request)
        try:
            await done.wait()
        finally:
            loop.remove_reader(conn.fileno())
            await tracker.aclose()
            await ur.stop()

    asyncio.run(main())


class Cell:
    """The emulator process: ``with Cell(...) as cell: cell.tracker_url, cell.truth(points)``."""

    def __init__(self, robot: str, seed: int, joint_errors: str, rtf: float) -> None:
        self.args = (HOST, robot, seed, joint_errors, rtf)

    def __enter__(self) -> Cell:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_cell_main, args=(child, *self.args), daemon=True)
        self.proc.start()
        child.close()
        if not self.conn.poll(60):
            self.__exit__()
            raise TimeoutError("the emulator process did not start in 60 s")
        status, info = self.conn.recv()
        if status != "ready":
            self.__exit__()
            raise OSError(f"the emulator process failed: {info}")
        self.tracker_url, self.tracker_at_mm = info["tracker_url"], info["tracker_at_mm"]
        self.encoder_noise_deg = float(info["encoder_noise_deg"])
        return self

    def truth(self, xyz_mm: list[list[float]]) -> np.ndarray:
        self.conn.send(("truth", xyz_mm))
        status, value = self.conn.recv()
        if status != "ok":
            raise RuntimeError(value)
        return np.array(value)

    def __exit__(self, *exc: object) -> None:
        try:
            self.conn.send(("shutdown", None))
            self.conn.poll(5)
        except OSError:
            pass
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


def unresolved_floor(robot: str, seed: int, order: float = 12.0, span_deg: float = 100.0) -> tuple[float, float]:
    """Mean and max (mm) of what the realistic cell's transmission-error terms above ``order`` cycles per joint
    revolution alone move the TCP, at 2,000 random joints within +-``span_deg`` (the same seeded cell as the
    child's: the sim's truth, as ``truth`` requests read it). Those terms (intermediate stages, gear mesh)
    repeat every few degrees: a joint seen at one angle per calibration configuration cannot resolve them."""
    from metrology.kinematics import forward
    from sim.cell import make_sim_cell

    cell = make_sim_cell(robot, seed=seed, joint_errors="realistic")
    je, model = cell.robot.joint_errors, cell.robot.true_model
    q = np.random.default_rng(0).uniform(-span_deg, span_deg, (2000, je.orders.shape[0]))
    high = np.where(je.orders > order, je.amplitude_deg, 0.0)
    e = np.sum(high[None] * np.sin(je.orders[None] * np.radians(q)[:, :, None] + je.phase_rad[None]), axis=2)
    d = np.linalg.norm(forward(model, np.radians(q + e))[:, :3, 3] - forward(model, np.radians(q))[:, :3, 3], axis=1)
    return float(d.mean()), float(d.max())


def run_job(
    workdir: Path, robot: str, seed: int, joint_errors: str, model: str, args: argparse.Namespace
) -> dict[str, Any]:
    """One job on a fresh cell and server; figures against the truth and against the measured poses."""
    workdir.mkdir(parents=True, exist_ok=True)
    with Cell(robot, seed, joint_errors, args.rtf) as cell:
        conf = {
            "cell": "live-1",
            "robot_model": robot,
            "database_url": f"sqlite:///{workdir / 'arcpose.db'}",
            "data_dir": str(workdir / "data"),
            "robot": {"driver": "ur", "host": HOST},
            "tracker": {"driver": "emscon", "url": cell.tracker_url, "at_mm": cell.tracker_at_mm},
        }
        env = {k: v for k, v in os.environ.items() if not k.startswith("ARCPOSE_")}
        env["ARCPOSE_TOKENS"] = json.dumps([{"name": "bench", "token": TOKEN, "scopes": ["read", "operate"]}])
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        srv = Server(workdir, write_config(workdir / "cell.toml", conf), conf["database_url"], env).start()
        try:
            with srv.client(timeout=60.0, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
                body = {
                    "robot": robot,
                    "configurations": {
                        "planned": {"count": args.configs, "seed": seed, "index": args.index, "pool": args.pool}
                    },
                    "validation": {"planned": {"count": args.validation, "seed": seed + 1}},
                    "settle_s": 0,
                    "speed_deg_s": args.speed,
                    "joint_noise_deg": cell.encoder_noise_deg,
                    "model": model,
                }
                t0 = time.monotonic()
                r = c.post("/v1/jobs", json=body)
                if r.status_code != 202:
                    raise RuntimeError(f"POST /v1/jobs: {r.status_code} {r.text}")
                jid = r.json()["id"]
                while True:
                    job = c.get(f"/v1/jobs/{jid}").json()
                    if job["state"] in ("succeeded", "failed", "cancelled", "interrupted"):
                        break
                    if time.monotonic() - t0 > args.timeout:
                        c.post(f"/v1/jobs/{jid}/cancel")
                        raise TimeoutError(f"the job did not end in {args.timeout} s (state {job['state']})")
                    time.sleep(0.5)
                wall = time.monotonic() - t0
                if job["state"] != "succeeded":
                    raise RuntimeError(f"job {jid} {job['state']}: {job.get('error')}\n{srv.log_tail()}")
                res = c.get(f"/v1/jobs/{jid}/result").json()
                poses = [p for p in c.get(f"/v1/jobs/{jid}/poses").json()["items"] if p["set"] == "validation"]
                pts, offset = [], 0
                while True:
                    page = c.get(f"/v1/jobs/{jid}/points", params={"limit": 5000, "offset": offset}).json()
                    pts += page["items"]
                    offset += len(page["items"])
                    if offset >= page["total"] or not page["items"]:
                        break
                first = {(p["sweep"], p["pass"]): p for p in pts if p["set"] == "validation" and p["point"] == 0}
                starts = [first[(p["sweep"], p["pass"])] for p in poses]
                joints = [s["joints_deg"] for s in starts]
                doc = {"format": "arcpose.joints/1", "robot": robot, "joints_deg": joints}
                pr = c.post(f"/v1/models/{res['model_id']}/predict", json=doc)
                if pr.status_code != 200:
                    raise RuntimeError(f"predict: {pr.status_code} {pr.text}")
                predicted = np.array([p["position_mm"] for p in pr.json()["poses"]])
        finally:
            srv.stop()
        truth = cell.truth([s["xyz_mm"] for s in starts])
    err = np.linalg.norm(predicted - truth, axis=1)
    report = res["report"]
    measured = report["statistics"]["validation"]["after"]["position_mm"]
    return {
        "mean": float(err.mean()),
        "max": float(err.max()),
        "n": len(err),
        "measured_mean": measured["mean"],
        "measured_max": measured["max"],
        "model": report.get("model", "?"),
        "chi2": report["identification"]["chi2_reduced"],
        "wall_s": wall,
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="ur10e")
    ap.add_argument("--configs", type=int, default=56)
    ap.add_argument("--validation", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--index", default="O1", help="the planner's criterion for the calibration set (default O1)")
    ap.add_argument("--pool", type=int, default=600, help="the planner's pool of candidates (default 600)")
    ap.add_argument("--rtf", type=float, default=10.0, help="simulated seconds per real second (default 10)")
    ap.add_argument("--speed", type=float, default=60.0, help="joint speed of the job, deg/s (default 60)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds a job may take (default 1800)")
    ap.add_argument("--runs", default="ideal,realistic,geometric", help="which runs (default all three)")
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    runs = {
        "ideal": ("ideal", "auto"),
        "realistic": ("realistic", "auto"),
        "geometric": ("realistic", "geometric"),
        "low": ("realistic-low", "auto"),  # a diagnostic: the realistic joints without their high orders
    }
    chosen = [r.strip() for r in args.runs.split(",") if r.strip()]
    print(
        f"bench/live_ur10e.py: {args.robot}, {args.configs} + {args.validation} sweeps of 6 x 20 deg through "
        f"arcpose serve (UR driver + emScon driver against emulators), seed {args.seed}, sim x{args.rtf:g}"
    )
    hi_mean, hi_max = unresolved_floor(args.robot, args.seed)
    print(
        f"  the cell's truth: its transmission-error terms above 12 cycles per joint turn alone move the TCP by "
        f"{hi_mean:.4f} mm mean, {hi_max:.4f} mm max (2,000 random joints within +-100 deg)",
        flush=True,
    )
    if not chosen:
        return 0
    out: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="arcpose-live-") as tmp:
        for name in chosen:
            joints, model = runs[name]
            label = f"{joints} joints, model {model}"
            try:
                f = run_job(Path(tmp) / name, args.robot, args.seed, joints, model, args)
            except (RuntimeError, TimeoutError) as exc:  # a device fault under load: say so, go on
                print(f"  {label:34} FAILED: {str(exc).splitlines()[0]}", flush=True)
                continue
            out[name] = f
            print(
                f"  {label:34} vs truth mean {f['mean']:.4f} mm  max {f['max']:.4f} mm  "
                f"(vs measured mean {f['measured_mean']:.4f}, max {f['measured_max']:.4f}; {f['n']} validation "
                f"sweeps; chose {f['model']}, reduced chi-square {f['chi2']:.2f}; {f['wall_s']:.0f} s)",
                flush=True,
            )
    goals = Goals()
    if "ideal" in out and "realistic" in out:
        print(f"  realistic/ideal mean {out['realistic']['mean'] / out['ideal']['mean']:.2f}")
    if "geometric" in out and "realistic" in out:
        print(f"  geometric/realistic mean {out['geometric']['mean'] / out['realistic']['mean']:.2f}")
    if "realistic" in chosen and "realistic" not in out:
        print(goals.check("realistic joints, the job ran", 0, "succeeded", False))
    if "realistic" in out:
        r = out["realistic"]
        print(goals.check("realistic joints, validation mean vs truth (mm)", r["mean"], "<= 0.020", r["mean"] <= 0.020))
        print(goals.check("realistic joints, validation max vs truth (mm)", r["max"], "<= 0.060", r["max"] <= 0.060))
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
