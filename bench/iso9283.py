"""ISO 9283 pose test in the sim against the sim's own truth (the poses the arm really attained).

For each seed: a sim cell with realistic joints whose errors sit on identifiable parameters only (link-1 errors
cannot be told from the base's placement, so no tracker can refer AP to the arm's own base frame through them);
a 30-configuration calibration gives the tracker-to-base relation and the calibrated model; then the test as
delivered (controller's kinematics) in position and full-pose mode, and after calibration (calibrated model).
Every characteristic is compared with the same characteristic computed by tests/simdata.py's independent
formulas from the true attained poses. Orientation figures: the report's free-angle fit against the joint-aware
fit of the same sweeps and the baseline, the known-angle arc fit (the paper's maximum-likelihood fit).

    PYTHONPATH=. python bench/iso9283.py [--seeds 3] [--cycles 30]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from metrology.arcfit import fit_arcs  # noqa: E402
from service.app.iso9283 import _to_base, analyse, attained_poses  # noqa: E402
from service.app.iso9283_run import (  # noqa: E402
    base_covariance,
    calibrate_cell,
    cube_configurations,
    frame_of,
    plan_test,
    run_test,
)
from service.sequencer.iso9283_spec import Iso9283Request  # noqa: E402
from sim.cell import make_sim_cell  # noqa: E402
from tests import simdata  # noqa: E402

IDENTIFIABLE = [f"alpha{i}" for i in range(1, 6)] + [f"a{i}" for i in range(1, 6)]
IDENTIFIABLE += ["d2", "d4", "d5", "theta2", "theta3", "theta4", "theta5", "beta2", "tool_phi", "tool_a", "tool_d"]


def truth_of(plan, true_poses):
    """Characteristics of the true attained poses (robot base frame) by tests/simdata.py (mm, deg)."""
    out = {}
    by = {}
    for v in plan.visits:
        if v.id in true_poses:
            by.setdefault((v.kind, v.pose, v.direction), []).append((v.cycle, true_poses[v.id]))
    for name in ("P1", "P2", "P3", "P4", "P5"):
        rows = by.get(("pose", name, None), [])
        out[name] = simdata.iso_pose_truth(plan.commanded[name], np.array([p for _, p in rows]))
    vap = {}
    for name in plan.request.vap.poses:
        groups = [
            np.array([p for _, p in by.get(("vap", name, d), [])]) for d in range(len(plan.request.vap.directions))
        ]
        vap[name] = simdata.iso_vap_truth(plan.commanded[name], groups)
    a, b = plan.request.distance
    ra, rb = dict(by[("pose", a, None)]), dict(by[("pose", b, None)])
    common = sorted(set(ra) & set(rb))
    dist = simdata.iso_distance_truth(
        plan.commanded[a], plan.commanded[b], np.array([ra[c] for c in common]), np.array([rb[c] for c in common])
    )
    return out, vap, dist


def compare(report, truth):
    """Rows (key, reported, truth, U) in µm / deg."""
    poses, vap, dist = truth
    rows = []
    for name, t in poses.items():
        for k, v in t.items():
            unit = "um" if k in ("AP_p", "RP_l") else "deg"
            got = report["poses"][name][f"{k}_{unit}"]
            rows.append((f"{name} {k}", got["value"], v * (1000 if unit == "um" else 1), got["U"]))
    for name, t in vap.items():
        for k, v in t.items():
            unit = "um" if k == "vAP_p" else "deg"
            got = report["vap"][name][f"{k}_{unit}"]
            rows.append((f"{name} {k}", got["value"], v * (1000 if unit == "um" else 1), got["U"]))
    for k, v in dist.items():
        got = report["distance"][f"{k}_um"]
        rows.append((f"{k}", got["value"], v * 1000, got["U"]))
    return [r for r in rows if r[1] is not None]


async def one_seed(seed: int, cycles: int, modes=("position", "full-pose"), samples: int = 1, at_cube: bool = False):
    cell = make_sim_cell("ha06", seed=seed, connected=True, perturb=IDENTIFIABLE)
    at = cell.tracker_position_mm()
    t0 = time.perf_counter()
    # --calibrate-at-cube: the test cube's P1..P5 and corners (on the nominal model) measured for the calibration too
    extra = cube_configurations(cell.nominal_model, at, seed=seed) if at_cube else None
    cal = await calibrate_cell(
        cell.robot, cell.tracker, cell.nominal_model, at, count=30, seed=seed, sleep=cell.clock.spend, extra_deg=extra
    )
    cal_s = time.perf_counter() - t0
    val_err_um = 1000 * cal.statistics["validation"]["after"]["position_mm"]["mean"]
    val_max_um = 1000 * cal.statistics["validation"]["after"]["position_mm"]["max"]
    cov = base_covariance(cal.identification)
    out = {"seed": seed, "calibration_s": cal_s, "validation_mean_um": val_err_um, "validation_max_um": val_max_um}
    d = np.linalg.inv(cell.base_in_sensor) @ frame_of(Iso9283Request(), cal.after, None).base_in_sensor
    out["base_err_um"] = 1000 * float(np.linalg.norm(d[:3, 3]))
    out["base_err_deg"] = math.degrees(float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    for targets in ("controller", "calibrated"):
        for mode in modes:
            if targets == "calibrated" and mode == "full-pose":
                continue
            req = Iso9283Request(mode=mode, targets=targets, cycles=cycles, seed=seed, samples=samples)
            plan = plan_test(req, cell.nominal_model, cal.after, at)
            frame = frame_of(req, cal.after, cov)
            true_poses = {}

            in_frame = {}  # the true poses in the measurement's own base frame (the calibrated base)
            noise = {}  # the tracker's own error of the attained pose's point (measured - true), that frame
            inv = np.linalg.inv(frame.base_in_sensor)

            def record(v, true_poses=true_poses, in_frame=in_frame, noise=noise, inv=inv):
                true_poses[v.id] = cell.robot.target_pose()
                in_frame[v.id] = inv @ cell.true_pose_now()
                last = list(cell.tracker.truth)[-samples:]  # the readings just taken and averaged: the pose's point
                t = last[-1]
                noise[v.id] = (
                    inv[:3, :3] @ np.mean([r.measured_mm - r.xyz_mm for r in last], axis=0),
                    cell.tracker.sigma_at_mm(np.linalg.norm(t.xyz_mm)) / math.sqrt(samples),
                )

            moves0, n_meas0 = cell.robot.sim_time_s, cell.tracker.measure_count
            t1 = time.perf_counter()
            engine, res = await run_test(
                cell.robot,
                cell.tracker,
                plan,
                frame,
                sleep=cell.clock.spend,
                clock=lambda: cell.clock.now_s,
                on_attained=record,
            )
            wall = time.perf_counter() - t1
            assert res.report is not None, res.error
            measures = cell.tracker.measure_count - n_meas0
            # settle once per point, the tracker's time per reading (samples readings a point)
            budget = (
                (cell.robot.sim_time_s - moves0) + req.settle_s * measures / samples + cell.tracker.latency_s * measures
            )
            rows = compare(res.report, truth_of(plan, true_poses))
            rows_frame = compare(res.report, truth_of(plan, in_frame))
            ap_noise = noise_part_of_ap(plan, res.report, in_frame, noise)
            key = f"{targets}/{mode}"
            out[key] = {
                "rows": rows,
                "rows_frame": rows_frame,
                "ap_noise": ap_noise,
                "robot_s": res.robot_time_s,
                "budget_s": budget,
                "wall_s": wall,
                "report": res.report,
            }
            if mode == "full-pose":
                out[key]["baseline"] = baseline_orientation(plan, res.raw, frame, in_frame)
                joint = dataclasses.replace(plan, request=req.model_copy(update={"fit": "joint-aware"}))
                rows_j = compare(analyse(joint, res.raw, frame), truth_of(plan, in_frame))
                out[key]["joint_aware"] = [
                    (abs(g - w), abs(g - w) <= u) for n, g, w, u in rows_j if n.split()[-1] in ("AP_a", "AP_b", "AP_c")
                ]
    return out


def noise_part_of_ap(plan, report, in_frame, noise):
    """Per pose (µm): |AP_p - truth| split into what the tracker's own noise makes of the barycentre (the AP_p of
    the true positions plus the mean noise, less theirs) and the rest (the estimator's own); and the barycentre's
    noise sigma per axis (sigma / sqrt(n))."""
    out = {}
    for name in ("P1", "P2", "P3", "P4", "P5"):
        ids = [v.id for v in plan.visits if v.kind == "pose" and v.pose == name and v.id in noise]
        cmd = plan.commanded[name][:3, 3]
        bary = np.array([in_frame[i][:3, 3] for i in ids]).mean(axis=0) - cmd
        e = np.array([noise[i][0] for i in ids]).mean(axis=0)
        by_noise = 1000 * (np.linalg.norm(bary + e) - np.linalg.norm(bary))
        err = report["poses"][name]["AP_p_um"]["value"] - 1000 * np.linalg.norm(bary)
        sigma = 1000 * float(np.mean([noise[i][1] for i in ids])) / math.sqrt(len(ids))
        out[name] = (err, by_noise, err - by_noise, sigma)
    return out


def baseline_orientation(plan, raw, frame, in_frame):
    """|AP_a,b,c error| (deg) of the known-angle fit of the same sweeps, per pose."""
    rows, *_ = attained_poses(plan, raw)
    rows = [r for r in rows if r.visit.kind == "pose"]
    pts = np.array([r.xyz_mm for r in rows])
    ang = np.array([np.radians(r.joints_deg[:, -1]) for r in rows])
    fit = fit_arcs(pts, ang, "ml")
    pos, rot, _ = _to_base(frame, fit.position, fit.rotation, np.zeros((len(rows), 6, 6)))
    errs = []
    for name in ("P1", "P2", "P3", "P4", "P5"):
        idx = [i for i, r in enumerate(rows) if r.visit.pose == name]
        cmd = plan.commanded[name]
        meas = np.tile(np.eye(4), (len(idx), 1, 1))
        meas[:, :3, :3], meas[:, :3, 3] = rot[idx], pos[idx]
        m = simdata.iso_pose_truth(cmd, meas)
        t = simdata.iso_pose_truth(cmd, np.array([in_frame[rows[i].visit.id] for i in idx]))
        errs += [abs(m[k] - t[k]) for k in ("AP_a", "AP_b", "AP_c")]
    return errs


def goals(worst, hits, our_err, ratios, cost, after_ok, ap_noise=(), after_rows=()) -> None:
    """One ok / MISSED line per goal of issue 16."""
    m = "measured frame"
    ap_p = max(v for k, v in worst.items() if k.startswith(m) and k.endswith(" AP_p"))
    ap_sim = max(v for k, v in worst.items() if k.startswith("sim base") and k.endswith(" AP_p"))
    pooled = [h for k, v in hits.items() if k.startswith(m) for h in v]
    rp = [h for k, v in hits.items() if k.startswith(m) and k.endswith((" RP", " vAP")) for h in v]

    def line(name: str, value: str, goal: str, ok: bool) -> None:
        print(f"  {name}: {value} (goal {goal}) {'ok' if ok else 'MISSED'}")

    print("goals:")
    line("worst |AP_p - truth|, the report's base frame", f"{ap_p:.2f} um", "<= 5 um", ap_p <= 5.0)
    if ap_noise:
        own = max(abs(r[2]) for r in ap_noise)
        worst_row = max(ap_noise, key=lambda r: abs(r[0]))
        # the barycentre's noise along AP is about N(0, sigma): the chance that no pose's exceeds 5 µm
        p_all = float(np.prod([math.erf(5.0 / (r[3] * math.sqrt(2.0))) for r in ap_noise]))
        print(
            f"    of which the tracker's noise on the barycentre: worst pose {worst_row[1]:+.2f} um of "
            f"{worst_row[0]:+.2f} um ({abs(worst_row[1]) / worst_row[3]:.1f} sigma of the mean, sigma "
            f"{worst_row[3]:.2f} um); the estimator's own at most {own:.3f} um; chance that the noise alone keeps "
            f"all {len(ap_noise)} poses within 5 um: {100 * p_all:.0f} %"
        )
    line("worst |AP_p - truth|, the sim's own base frame", f"{ap_sim:.1f} um", "<= 5 um", ap_sim <= 5.0)
    if our_err:
        line("worst |AP_a,b,c - truth|, full-pose", f"{max(our_err):.5f} deg", "<= 0.003 deg", max(our_err) <= 0.003)
    line("RP and vAP within U", f"{100 * np.mean(rp):.1f} % of {len(rp)}", "93-97 %", 93 <= 100 * np.mean(rp) <= 97)
    cov = 100 * np.mean(pooled)
    line("coverage of U, every characteristic", f"{cov:.1f} % of {len(pooled)}", "93-97 %", 93 <= cov <= 97)
    line("position mode robot time / motion+settle+measure", f"{max(ratios):.3f} (worst)", "<= 1.1", max(ratios) <= 1.1)
    print(f"  full-pose robot time / position robot time: {np.mean(cost):.2f} (mean; stated, no goal)")
    line(
        "after calibration, AP_p within 2x the validation mean error",
        f"{sum(after_ok)} of {len(after_ok)} seeds",
        "all",
        all(after_ok),
    )
    for seed, ap, mean, top in after_rows:
        if ap > 2 * mean:  # what the calibrated model itself does there: its validation's own worst
            print(
                f"    seed {seed}: worst AP_p {ap:.1f} um = {ap / mean:.2f}x the validation mean {mean:.1f} um; "
                f"the validation's own worst {top:.1f} um ({top / mean:.2f}x)"
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--samples", type=int, default=1, help="tracker readings averaged per measured point")
    ap.add_argument(
        "--calibrate-at-cube", action="store_true", help="the test cube's 13 configurations in the calibration too"
    )
    args = ap.parse_args()
    print(
        f"bench/iso9283.py: {args.seeds} seeds, {args.cycles} cycles, {args.samples} reading(s) per point, "
        f"calibration {'30 planned + the cube' + chr(39) + 's 13' if args.calibrate_at_cube else '30 planned'}"
    )
    hits: dict[str, list[bool]] = {}
    worst: dict[str, float] = {}
    base_err, our_err, joint_err = [], [], []
    after_ok: list[bool] = []
    ratios: list[float] = []
    ap_noise: list[tuple[float, float, float, float]] = []
    after_rows: list[tuple[int, float, float, float]] = []
    cost: list[float] = []
    keys = ("controller/position", "controller/full-pose", "calibrated/position")
    for seed in range(args.seeds):
        r = asyncio.run(one_seed(seed, args.cycles, samples=args.samples, at_cube=args.calibrate_at_cube))
        print(
            f"seed {seed}: calibration {r['calibration_s']:.1f} s wall, validation mean error "
            f"{r['validation_mean_um']:.1f} um; calibrated base vs the sim's: {r['base_err_um']:.1f} um, "
            f"{r['base_err_deg']:.4f} deg"
        )
        for key in keys:
            d = r[key]
            print(
                f"  {key}: robot time {d['robot_s']:.0f} s (sim), motion+settle+measure {d['budget_s']:.0f} s, "
                f"ratio {d['robot_s'] / d['budget_s']:.3f} (the engine's own count: "
                f"{d['report']['time']['robot_over_motion_settle_measure']:.3f}); {d['wall_s']:.1f} s wall"
            )
            for frame, rows in (("sim base", d["rows"]), ("measured frame", d["rows_frame"])):
                for name, got, want, u in rows:
                    comp = name.split()[-1]
                    kind = comp.split("_")[0]
                    err = abs(got - want)
                    hits.setdefault(f"{frame}: {key} {kind}", []).append(err <= u)
                    worst[f"{frame}: {key} {comp}"] = max(worst.get(f"{frame}: {key} {comp}", 0.0), err)
                    if frame == "measured frame" and key == "controller/full-pose" and comp in ("AP_a", "AP_b", "AP_c"):
                        our_err.append(err)
            ap_noise += list(d["ap_noise"].values())
            ap_p = [g for n, g, _, _ in d["rows"] if n.split()[-1] == "AP_p"]
            print(f"    AP_p reported {min(ap_p):.1f}..{max(ap_p):.1f} um")
        base_err += r["controller/full-pose"]["baseline"]
        joint_err += r["controller/full-pose"]["joint_aware"]
        fp, pp = r["controller/full-pose"], r["controller/position"]
        print(f"  full-pose robot time / position robot time: {fp['robot_s'] / pp['robot_s']:.2f}")
        cost.append(fp["robot_s"] / pp["robot_s"])
        ratios += [r[k]["robot_s"] / r[k]["budget_s"] for k in keys if "position" in k]
        cal_ap = max(g for n, g, _, _ in r["calibrated/position"]["rows"] if n.split()[-1] == "AP_p")
        aps = [g for n, g, _, _ in r["calibrated/position"]["rows"] if n.split()[-1] == "AP_p"]
        within = sum(a <= 2 * r["validation_mean_um"] for a in aps)
        after_ok.append(within == len(aps))
        after_rows.append((seed, cal_ap, r["validation_mean_um"], r["validation_max_um"]))
        print(
            f"  after calibration: worst AP_p {cal_ap:.1f} um = {cal_ap / r['validation_mean_um']:.2f}x the validation "
            f"mean error ({r['validation_mean_um']:.1f} um; max {r['validation_max_um']:.1f} um); "
            f"{within} of {len(aps)} poses within 2x the mean"
        )
    print(
        f"\nafter calibration, every pose's AP_p within 2x the validation mean error: "
        f"{sum(after_ok)} of {len(after_ok)} seeds"
    )
    print("worst |reported - truth| over seeds (um or deg):")
    for k in sorted(worst):
        if k.split()[-1] in ("AP_p", "AP_a", "AP_b", "AP_c"):
            print(f"  {k}: {worst[k]:.4f}")
    print("coverage of U (k=2) by kind:")
    for k in sorted(hits):
        print(f"  {k}: {np.mean(hits[k]) * 100:.1f} % of {len(hits[k])}")
    goals(worst, hits, our_err, ratios, cost, after_ok, ap_noise, after_rows)
    if our_err and base_err:
        je = [e for e, _ in joint_err]
        print(
            f"orientation AP_a/b/c |error| (measured frame, deg), n = {len(our_err)}:\n"
            f"  free-angle fit (the report's): median {np.median(our_err):.5f}, max {max(our_err):.5f}\n"
            f"  joint-aware fit: median {np.median(je):.5f}, max {max(je):.5f}, within its U "
            f"{100 * np.mean([h for _, h in joint_err]):.1f} %\n"
            f"  known-angle fit (baseline): median {np.median(base_err):.5f}, max {max(base_err):.5f}; "
            f"baseline / free-angle median: {np.median(base_err) / max(np.median(our_err), 1e-12):.2f}x"
        )


if __name__ == "__main__":
    main()
