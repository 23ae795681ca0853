"""Pose fits on real joints: the default joint-aware fit against the same fit given the true angles.

Per seed, the independent generator ``tests/simdata.py`` builds a perturbed HA-06 with realistic
joints (``realistic_joints``: transmission error with integer and non-integer orders, backlash with
hysteresis, non-repeatable noise), a tracker 2-3 m away (sigma = 5 um + 2.5 um/m) and 112
configurations (6 x 20 deg sweeps). The truth of each sweep is the generator's {E} pose at the
joints' true angles of its first point. Fitted with:

- ``true angles``: the known-angle ML fit given the true last-joint angles (the baseline);
- ``joint``: the default joint-aware fit, from the read-back angles of all the sweeps together, given
  the held joints' directions (see below);
- ``joint w/o held``: the same without them (what ``fit_sweeps`` runs, which has no robot model);
- ``ml``: the known-angle fit of the read-back angles;
- ``paper``: the seed paper's estimator;
- ``free``: the free-angle circle fit.

Errors are in the true {E}'s axes: origin (um) and spin, the rotation about z of {E} (mdeg). Goals
(issue 12): joint / true angles <= 1.10 (position RMS) and <= 1.5 (spin RMS); joint not worse than
paper in either, also on data taken without a unidirectional approach (the first point of a sweep
may sit on the other side of the backlash); z-scores of the reported covariance (per component,
{S} axes) with std 0.9-1.1; and, as the real-sweep check, the joint fit's residual RMS <= 1.6x that
of the free-angle fit of the same points. The joint fit is given each point's displacement per
radian of the joints held still, from the nominal HA-06 at the read-back joints
(``held_joint_directions``), so that their non-repeatable errors are a noise term of their own.
Last, the same cell with ideal joints: the joint fit against the known-angle fit (at the bound
there), goal <= 1.1 in position and spin.

With ``--jitter-models N`` it also fits N seeds of the cell with the held joints' non-repeatable
errors drawn otherwise than the generator draws them (per joint, ``JITTER_MODELS``), with and
without the held joints' term, and prints the z-score std of each (no goal: a robustness study).

    python bench/pose_real_joints.py [--seeds 20] [--sweeps 112] [--jitter-models 5] [--check]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals
from scipy.spatial.transform import Rotation

import simdata
from metrology.arcfit import fit_arcs
from metrology.arcfit_joint import fit_free_angle, fit_joint_aware, held_joint_directions
from metrology.robot import builtin_model

METHODS = ("true angles", "joint", "joint w/o held", "ml", "paper", "free")
NOMINAL = builtin_model("ha06")
JITTER_DEG = 0.0007  # per joint, std, where the generator draws 0.0005 of noise and 0.0005 of following error
JITTER_MODELS = {  # per-joint multiples of JITTER_DEG on joints 1-5
    "joints 1-3 x3": (3, 3, 3, 1, 1),
    "wrist x3": (1, 1, 1, 3, 3),
    "all x3": (3, 3, 3, 3, 3),
    "joint 1 only": (1, 0, 0, 0, 0),
    "none": (0, 0, 0, 0, 0),
}


def jitter_data(seed: int, count: int, scales) -> tuple:
    """The cell of :func:`seed_data` (unidirectional) with the generator's held-joint jitter off and
    jitter of ``scales`` x JITTER_DEG on joints 1-5 instead, remeasured with the generator's noise."""
    rng = np.random.default_rng(1000 + seed)
    robot = simdata.perturbed(simdata.ha06(), rng)
    joints = dataclasses.replace(simdata.realistic_joints(rng), noise_deg=0.0, following_deg=0.0)
    sd = JITTER_DEG * np.asarray(scales, dtype=float)
    read, pts, poses, full = [], [], [], []
    for c in simdata.configurations(rng, count):
        s = simdata.real_sweep(robot, c, rng, joints)
        true = s.true_deg.copy()
        true[:, :5] += rng.normal(0.0, 1.0, (len(true), 5)) * sd
        xyz = np.array([robot.fk(q)[:3, 3] for q in true])
        pts.append(xyz + rng.normal(0.0, simdata.tracker_sigma(xyz)[:, None], xyz.shape))
        read.append(np.radians(s.read_deg[:, -1]))
        poses.append(robot.fk(true[0]))
        full.append(np.radians(s.read_deg))
    return np.array(read), np.array(pts), np.array(poses), full


def jitter_study(seeds: int, count: int) -> None:
    print(f"\nheld joints' jitter drawn otherwise ({seeds} seeds x {count} sweeps, unidirectional; z-score std x..rz)")
    for name, scales in JITTER_MODELS.items():
        z_held, z_plain = [], []
        for seed in range(seeds):
            read, pts, poses, full = jitter_data(seed, count, scales)
            held = fit_joint_aware(list(pts), list(read), held=held_joint_directions(NOMINAL, full, list(pts)))
            plain = fit_joint_aware(list(pts), list(read))
            z_held.append(z_scores(poses, held.position, held.rotation, held.covariance))
            z_plain.append(z_scores(poses, plain.position, plain.rotation, plain.covariance))
        zh, zp = np.concatenate(z_held).std(axis=0), np.concatenate(z_plain).std(axis=0)
        print(
            f"{name:14} with the term: "
            + ", ".join(f"{v:.3f}" for v in zh)
            + "; without: "
            + ", ".join(f"{v:.3f}" for v in zp)
        )


def seed_data(seed: int, count: int, unidirectional: bool, scale: float = 1.0):
    """Read-back and true last-joint angles (B, m) rad, points (B, m, 3) mm, true {E} poses (B, 4, 4),
    read-back joints (B, m, n) rad."""
    rng = np.random.default_rng(1000 + seed)
    robot = simdata.perturbed(simdata.ha06(), rng)
    joints = simdata.realistic_joints(rng, scale=scale)
    configs = simdata.configurations(rng, count)
    read, true, pts, poses, full = [], [], [], [], []
    previous = None
    for c in configs:
        s = simdata.real_sweep(robot, c, rng, joints, unidirectional=unidirectional, previous_deg=previous)
        previous = s.read_deg[-1]
        read.append(np.radians(s.read_deg[:, -1]))
        true.append(np.radians(s.true_deg[:, -1]))
        pts.append(s.xyz)
        poses.append(robot.fk(s.true_deg[0]))
        full.append(np.radians(s.read_deg))
    return np.array(read), np.array(true), np.array(pts), np.array(poses), np.array(full)


def errors_in_e(poses: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin error (B, 3) mm and rotation vector error (B, 3) rad, in the true {E}'s axes."""
    rt = np.swapaxes(poses[:, :3, :3], 1, 2)
    dp = np.einsum("bij,bj->bi", rt, position - poses[:, :3, 3])
    return dp, Rotation.from_matrix(rt @ rotation).as_rotvec()


def z_scores(poses: np.ndarray, position: np.ndarray, rotation: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(B, 6) errors over reported sigma, {S} axes: x, y, z, then rotation about x, y, z."""
    dp = position - poses[:, :3, 3]
    dw = Rotation.from_matrix(rotation @ np.swapaxes(poses[:, :3, :3], 1, 2)).as_rotvec()
    return np.concatenate([dp, dw], axis=1) / np.sqrt(np.diagonal(cov, axis1=1, axis2=2))


def run(seeds: int, count: int, unidirectional: bool, scale: float = 1.0) -> dict:
    out: dict = {k: {"dp": [], "dw": []} for k in METHODS}
    z, z_plain, resid, t_joint, jitter = [], [], {"joint": [], "free": []}, [], []
    for seed in range(seeds):
        read, true, pts, poses, full = seed_data(seed, count, unidirectional, scale)
        t0 = time.perf_counter()
        # The held joints' directions from the nominal model at the read-back joints (not the truth).
        held = held_joint_directions(NOMINAL, list(full), list(pts))
        joint = fit_joint_aware(list(pts), list(read), held=held)
        t_joint.append(time.perf_counter() - t0)
        jitter.append(np.degrees(joint.model.jitter))
        free = fit_free_angle(list(pts), list(read))
        plain = fit_joint_aware(list(pts), list(read))
        fits = {
            "true angles": fit_arcs(pts, true, "ml"),
            "joint": joint,
            "joint w/o held": plain,
            "ml": fit_arcs(pts, read, "ml"),
            "paper": fit_arcs(pts, read, "paper"),
            "free": free,
        }
        for k, f in fits.items():
            dp, dw = errors_in_e(poses, f.position, f.rotation)
            out[k]["dp"].append(dp)
            out[k]["dw"].append(dw)
        z.append(z_scores(poses, joint.position, joint.rotation, joint.covariance))
        z_plain.append(z_scores(poses, plain.position, plain.rotation, plain.covariance))
        resid["joint"].append(joint.ssr)
        resid["free"].append(free.ssr)
    res = {}
    for k, v in out.items():
        dp, dw = np.concatenate(v["dp"]), np.concatenate(v["dw"])
        res[k] = {"pos": float(np.sqrt(np.mean(np.sum(dp**2, 1)))), "spin": float(np.sqrt(np.mean(dw[:, 2] ** 2)))}
    res["z"] = np.concatenate(z)
    res["z_plain"] = np.concatenate(z_plain)
    m = pts.shape[1]
    res["resid_ratio"] = float(
        np.sqrt(np.concatenate(resid["joint"]).sum() / np.concatenate(resid["free"]).sum())
    )  # same points, same count: RMS ratio
    res["points"] = m
    res["time"] = float(np.median(t_joint))
    res["jitter"] = (min(jitter), max(jitter))
    return res


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--sweeps", type=int, default=112, help="sweeps per seed, fitted together")
    ap.add_argument("--jitter-models", type=int, default=0, help="seeds of the robustness study (0: skip it)")
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    goals = Goals()
    for uni in (True, False):
        res = run(args.seeds, args.sweeps, uni)
        label = "unidirectional approach" if uni else "no unidirectional approach"
        base = res["true angles"]
        print(
            f"\n{label}: {args.seeds} seeds x {args.sweeps} sweeps (6 x 20 deg), realistic joints, "
            f"tracker 2-3 m, sigma 5 um + 2.5 um/m; joint fit median {res['time'] * 1e3:.0f} ms per seed"
        )
        print(f"{'':14}{'position um':>13}{'x true':>8}{'spin mdeg':>11}{'x true':>8}")
        for k in METHODS:
            r = res[k]
            print(
                f"{k:14}{r['pos'] * 1e3:13.2f}{r['pos'] / base['pos']:8.3f}"
                f"{np.degrees(r['spin']) * 1e3:11.3f}{r['spin'] / base['spin']:8.3f}"
            )
        j, p = res["joint"], res["paper"]
        zs = res["z"].std(axis=0)
        print("z-score std per component (x, y, z, rx, ry, rz of {S}): " + ", ".join(f"{v:.3f}" for v in zs))
        zp = res["z_plain"].std(axis=0)
        print("  the same, joint w/o held (no held-joint term): " + ", ".join(f"{v:.3f}" for v in zp))
        lo, hi = res["jitter"]
        print(f"held joints' jitter found: {lo:.5f}-{hi:.5f} deg over the seeds")
        print(
            f"residual RMS joint / free-angle (same points): {res['resid_ratio']:.3f} "
            f"(a known-angle model's extra dof alone: {np.sqrt((3 * 6 - 7) / (2 * 6 - 6)):.3f})"
        )
        tag = "" if uni else " (no unidirectional approach)"
        if uni:
            r_pos, r_spin = j["pos"] / base["pos"], j["spin"] / base["spin"]
            print(goals.check("joint / true angles, position RMS", r_pos, "<= 1.10", r_pos <= 1.10))
            print(goals.check("joint / true angles, spin RMS", r_spin, "<= 1.5", r_spin <= 1.5))
            worst = float(zs[np.argmax(np.abs(zs - 1.0))])
            print(goals.check("z-score std, worst component", worst, "0.9-1.1", bool(np.all(np.abs(zs - 1.0) <= 0.1))))
            ratio = res["resid_ratio"]
            print(goals.check("residual RMS joint / free-angle", ratio, "<= 1.6", ratio <= 1.6))
        print(goals.check(f"joint / paper, position RMS{tag}", j["pos"] / p["pos"], "<= 1", j["pos"] <= p["pos"]))
        print(goals.check(f"joint / paper, spin RMS{tag}", j["spin"] / p["spin"], "<= 1", j["spin"] <= p["spin"]))
    # The same cell with ideal joints: the known-angle fit of the read-back angles is then at the
    # Cramer-Rao bound, and the joint fit with its held joints' term must stay there.
    res = run(args.seeds, args.sweeps, True, scale=0.0)
    base = res["true angles"]
    print(f"\nideal joints: {args.seeds} seeds x {args.sweeps} sweeps, same cell (the known-angle fit is at the bound)")
    print(f"{'':14}{'position um':>13}{'x true':>8}{'spin mdeg':>11}{'x true':>8}")
    for k in ("true angles", "joint", "joint w/o held"):
        r = res[k]
        print(
            f"{k:14}{r['pos'] * 1e3:13.2f}{r['pos'] / base['pos']:8.3f}"
            f"{np.degrees(r['spin']) * 1e3:11.3f}{r['spin'] / base['spin']:8.3f}"
        )
    zs = res["z"].std(axis=0)
    print("z-score std per component (x, y, z, rx, ry, rz of {S}): " + ", ".join(f"{v:.3f}" for v in zs))
    lo, hi = res["jitter"]
    print(f"held joints' jitter found: {lo:.5f}-{hi:.5f} deg over the seeds")
    r_pos, r_spin = res["joint"]["pos"] / base["pos"], res["joint"]["spin"] / base["spin"]
    print(goals.check("ideal joints: joint / known-angle, position RMS", r_pos, "<= 1.1", r_pos <= 1.1))
    print(goals.check("ideal joints: joint / known-angle, spin RMS", r_spin, "<= 1.1", r_spin <= 1.1))
    if args.jitter_models:
        jitter_study(args.jitter_models, args.sweeps)
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
