"""Program filtering in the simulation: 1,000 random reachable targets per robot, run as the original and as the
filtered program on the true robot, through the controller's own inverse kinematics (issue 15).

Per robot (ha06; ur10e, whose controller applies its own factory calibration; ``arm6``, a robot read from a
model file, with controller frames that are not the identity: its base turned and raised, a joint zero offset
and a reversed joint):

- truth from the independent generator (tests/simdata.py): a perturbed robot (about 1 mm, 0.1 deg), the tracker
  2-3 m away, realistic joints (transmission error, backlash, noise; ``--ideal`` for ideal joints);
- a calibration (6 x 20 deg sweeps, unidirectional approach) with ``model="joint-errors"`` (``geometric`` with
  ideal joints) and the encoders' noise (0.001 deg, a datasheet figure, as a job's ``joint_noise_deg``) weighed:
  the calibrated model. Its configurations are chosen as the planner's joint-error design does
  (``metrology.planning.spread``: each joint's angles spread evenly over its range, from 4,000 random ones within
  the span; ``--design random`` for random ones): 56 for ha06 and arm6, 112 for the UR (``--configs``), whose
  controller already applies a factory calibration, so that the filtered program must beat an unfiltered one off
  by only 0.4-0.6 mm, and 56 configurations leave a prediction error of 0.02-0.03 mm on this arm (see
  bench/README.md); 56 random validation sweeps. The calibration draws from a stream of its own: the truth, the
  factory calibration and the targets are the same whatever its design;
- targets: the true TCP poses at random joints within the calibrated workspace (the calibration configurations'
  span, +-80 deg, +-100 deg for the UR) and farther than 2.5 deg from singular, with their configuration
  branch, given in the controller's base frame as the cell knows it: the targets' frame measured in {S} by the
  same tracker and brought into the controller base through the calibrated model
  (``metrology.filtering.registered_frame``). The tool cannot place the true controller base's turn about axis 1
  (a constant joint-1 error, here the backlash of the one-sided approach and the transmission error's mean over
  the span, looks the same), so the calibrated base carries that turn; the figures of targets in the true
  controller base are printed beside (``--true-base``: the goals on them). A UR has no flags, so its
  targets are one program run in order, each branch the nearest solution to the joints before it (qnear), each
  target after a joint move to its own joints off by up to 5 deg (an approach ``movej``: without it the
  nearest solutions of random consecutive targets wander to joints up to +-360 deg, outside the calibrated
  workspace, where the model's joint-error maps extrapolate; ``--no-approach`` runs them so);
- the controller: the nominal model (ha06, arm6) or a factory calibration (ur10e: the truth with about
  0.1 mm / 0.01 deg left, and no joint-error map);
- reached: the controller's IK of each (original or filtered) target gives commanded joints; the true joints add
  the transmission error, the backlash of a random approach side and noise; the true FK gives the TCP pose.

Figures: mean/max position error of the unfiltered and filtered programs against the intended pose, the
calibrated model's own prediction error at the same commanded joints, IK convergence (< 1 um, < 1 urad,
<= 10 iterations), the branch kept (the controller's IK of the filtered target returns the corrected joints),
and the speed of filtering against the controller model's forward kinematics of the same targets in the same
run (median of repeats).

    python bench/filter.py [--targets N] [--seed S] [--ideal] [--repeats K] [--robots ha06,ur10e,arm6]
        [--no-approach] [--true-base] [--design spread|random] [--configs N] [--check]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals, median_time

import simdata
from metrology import ik, planning
from metrology.calibration import calibrate
from metrology.filtering import controller_chain, filter_poses, frame_matrix, registered_frame
from metrology.frames import log_so3
from metrology.kinematics import forward
from metrology.robot import ControllerFrames, builtin_model, model_from_dict, model_to_dict
from metrology.sweep import Sweep

TCP = simdata.rz(15.0) @ np.array([[1, 0, 0, 20.0], [0, 1, 0, 0], [0, 0, 1, 180.0], [0, 0, 0, 1]])
ARM6 = {
    "format": "arcpose.robot/1",
    "name": "arm6",
    "links": [
        {"alpha_deg": 0, "a_mm": 0, "d_mm": 420},
        {"alpha_deg": -90, "a_mm": 150, "d_mm": 0},
        {"alpha_deg": 0, "a_mm": 700, "d_mm": 0},
        {"alpha_deg": -90, "a_mm": 110, "d_mm": 720},
        {"alpha_deg": 90, "a_mm": 0, "d_mm": 0},
        {"alpha_deg": -90, "a_mm": 0, "d_mm": 90},
    ],
    "tool": {"phi_deg": 0, "a_mm": 180, "d_mm": 80},
    "joint_limits_deg": [[-170, 170], [-100, 140], [-150, 160], [-190, 190], [-125, 125], [-360, 360]],
    "controller": {
        "base": {"xyz_mm": [0, 0, -420], "rpy_deg": [0, 0, 180]},
        "flange": {"xyz_mm": [0, 0, 0], "rpy_deg": [0, 0, 90]},
        "joint_zero_deg": [0, -90, 0, 0, 0, 0],
        "joint_sign": [1, 1, -1, 1, 1, 1],
    },
}


# The calibration's design (see the module docstring): configurations per robot, the pool the planner's
# spread design picks them from, and the encoders' noise the identification weighs (a datasheet figure, as
# a job's ``joint_noise_deg``)
CAL_CONFIGS = {"ur10e": 112}
POOL = 4000
ENCODER_NOISE_DEG = 0.001

FRAMES = {
    "registered": "registered in {S} through the calibrated model (measured by the same tracker)",
    "true base": "the true controller base (its turn about axis 1 not observable from the tool)",
}


def nominal(name: str):
    if name == "arm6":
        return model_from_dict(ARM6)
    m = builtin_model(name)
    return m if m.controller is not None else replace(m, controller=ControllerFrames.identity(m.n_joints))


def sweeps_of(doc: dict) -> list[Sweep]:
    out = []
    for s in doc["sweeps"]:
        q = np.radians([p["joints_deg"] for p in s["points"]])
        out.append(Sweep(s["id"], q, np.array([p["xyz_mm"] for p in s["points"]], dtype=float)))
    return out


def flange_of(robot: simdata.Robot) -> np.ndarray:
    """{E} -> flange (last link) of a generator robot: the inverse of its tool."""
    t = robot.tool
    return np.linalg.inv(simdata.rz(t["phi"]) @ simdata.tx(t["a"]) @ simdata.tz(t["d"]))


def true_tcp(robot: simdata.Robot, q_deg: np.ndarray, flange: np.ndarray) -> np.ndarray:
    """(N, 4, 4) TCP poses in {S} of the true robot at true joint angles (deg); ``flange``: the controller's
    flange in the last link."""
    inv_tool = flange_of(robot)
    return np.array([robot.fk(q) @ inv_tool @ flange @ TCP for q in q_deg])


def run(
    name: str,
    n_targets: int,
    seed: int,
    ideal: bool,
    repeats: int,
    approach: bool = True,
    true_base: bool = False,
    design: str = "spread",
    n_cal: int | None = None,
) -> dict:
    rng = np.random.default_rng(seed)
    nom = nominal(name)
    truth = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(nom)), rng)
    joints = simdata.JointTruth.ideal_joints(6) if ideal else simdata.realistic_joints(rng)
    span = 80.0 if name != "ur10e" else 100.0
    lim = np.degrees(nom.limits)

    # the calibration's own stream: the factory calibration, the targets and the runs below draw from ``rng``
    # alone, so they are the same whatever the calibration's design (count, spread or random)
    rng_cal = np.random.default_rng([seed, 1])

    def configs(count: int) -> np.ndarray:
        c = simdata.configurations(rng_cal, count * 3, span_deg=span)
        room = np.r_[np.full(5, 5.0), 105.0]  # the last joint sweeps 100 deg
        c = c[np.all((c > lim[:, 0] + 5) & (c < lim[:, 1] - room), axis=1)]
        return c[:count]

    n_cal = n_cal or CAL_CONFIGS.get(name, 56)
    kw = {} if ideal else {"joints": joints, "sigma_mm_per_m": 0.0025}
    t0 = time.perf_counter()
    if design == "spread":  # the planner's design for joint-error maps, from a pool of random configurations
        pool = configs(POOL)
        cal_cfg = pool[planning.spread(np.radians(pool), n_cal, np.random.default_rng([seed, 8]))]
    else:
        cal_cfg = configs(n_cal)
    cal_doc = simdata.sweeps_document(truth, cal_cfg, rng_cal, name=name, prefix="C", sigma_mm=0.005, **kw)
    val_doc = simdata.sweeps_document(truth, configs(56), rng_cal, name=name, prefix="V", sigma_mm=0.005, **kw)
    result = calibrate(
        nom,
        sweeps_of(cal_doc),
        sweeps_of(val_doc),
        model="geometric" if ideal else "joint-errors",
        joint_sigma=0.0 if ideal else np.radians(ENCODER_NOISE_DEG),
    )
    cal = result.after
    if cal.controller is None:
        cal = replace(cal, controller=nom.controller)
    t_cal = time.perf_counter() - t0

    # the controller's own kinematics
    if name == "ur10e":
        t0_robot = simdata.Robot(truth.links, truth.tool)  # the truth in its own base frame
        factory = simdata.perturbed(t0_robot, rng, mm=0.1, deg=0.01, far=False)
        ctrl = replace(
            model_from_dict(factory.model_dict(name)),
            tool=np.zeros(3),
            joint_limits=nom.joint_limits,
            controller=nom.controller,
        )
    else:
        ctrl = nom

    # targets: true TCP poses at random true joints, in the controller's base frame of the true robot
    q_lim = np.clip(lim, -span, span)  # the workspace the calibration sampled
    q = rng.uniform(q_lim[:, 0], q_lim[:, 1], (n_targets * 6, 6))
    q = q[(ik.singularity_deg(nom, np.radians(q)) > 2.5).all(axis=1)][: n_targets * 2]
    base_ctrl = truth.base() @ frame_matrix(nom.controller.base)  # the controller's base frame in {S}
    flange_ctrl = frame_matrix(nom.controller.flange)
    intended_s = true_tcp(truth, q, flange_ctrl)
    # the targets' frame: registered in {S} through the calibrated model (a user frame measured by the same
    # tracker), or the true controller base (which no measurement of the tool can place about axis 1)
    inv_tcp = np.linalg.inv(TCP)
    frames = {"registered": registered_frame(cal, intended_s) @ inv_tcp}
    frames["true base"] = np.linalg.inv(base_ctrl) @ intended_s @ inv_tcp
    main_frame = "true base" if true_base else "registered"
    flange_t = frames[main_frame]
    near = name == "ur10e"
    cc = controller_chain(ctrl, "controller")
    csolver = ik.Solver(cc)
    if near:
        branch = None
        start = np.radians(q[0])
    else:
        branch = ik.branch(nom, np.radians(q))

    resets = None

    def controller_ik(flange: np.ndarray, prev0: np.ndarray | None = None) -> np.ndarray:
        """What the controller commands for flange targets (its IK on the branch, or nearest in program order,
        after each approach move where there is one)."""
        if not near:
            sol, found = csolver.on_branch(flange, branch)
            return np.where(found[:, None], sol.q, np.nan)
        sols = csolver.solutions(flange)
        out = np.full((len(flange), 6), np.nan)
        qp = start.copy()
        for k in range(len(flange)):
            if resets is not None:
                qp = resets[k]
            pick = ik.nearest(ctrl, sols[k : k + 1], (qp if prev0 is None else prev0[k])[None])[0]
            if np.isfinite(pick).all():
                out[k] = pick
                qp = pick
        return out

    q_unf = controller_ik(flange_t)
    # keep the targets the controller itself reaches on its branch (the unfiltered program must run)
    keep = np.isfinite(q_unf).all(axis=1)
    idx = np.flatnonzero(keep)[:n_targets]
    q, intended_s, flange_t = q[idx], intended_s[idx], flange_t[idx]
    frames = {k: v[idx] for k, v in frames.items()}
    if branch is not None:
        branch = branch[idx]
    if near:
        start = np.radians(q[0])
        if approach:
            resets = np.radians(q + rng.uniform(-5.0, 5.0, q.shape))

    def reached(qc: np.ndarray, sides: str) -> np.ndarray:
        """True TCP poses in {S} when the robot is commanded to ``qc`` (rad): each joint arriving from the
        calibration's side (``"fixed"``, +, as the sequencer's unidirectional approach) or from a random one."""
        sign = np.ones(qc.shape) if sides == "fixed" else rng.choice([-1.0, 1.0], qc.shape)
        return true_tcp(truth, joints.true_angles(np.degrees(qc), sign, rng), flange_ctrl)

    def program(flange: np.ndarray):
        """The unfiltered and the filtered program of flange targets run on the true robot: the filter's
        result, the commanded joints of the filtered program, which targets ran, and the figures per side."""
        q_u = controller_ik(flange)
        r = filter_poses(cal, ctrl, flange, branch=branch, start=start if near else None, resets=resets)
        prev = np.vstack([start[None], r.filtered_q[:-1]]) if near else None
        if resets is not None:
            prev = resets
        q_f = controller_ik(r.filtered, prev)
        ran = r.reached & r.kept & np.isfinite(q_f).all(axis=1) & np.isfinite(q_u).all(axis=1)
        # the calibrated model's own prediction at the commanded joints (its base in {S}, flange, TCP)
        cal_s = forward(replace(cal, tool=np.zeros(3)), q_f[ran]) @ frame_matrix(cal.controller.flange) @ TCP
        figs = {}
        # the floor: what the truth's non-repeatable joint noise alone moves the TCP at those joints (no model can
        # predict it; a draw of its own, the figures' stream untouched)
        noisy = joints.true_angles(np.degrees(q_f[ran]), np.ones(q_f[ran].shape), np.random.default_rng([seed, 2]))
        quiet = replace(joints, noise_deg=0.0)
        still = quiet.true_angles(np.degrees(q_f[ran]), np.ones(q_f[ran].shape), np.random.default_rng(0))
        floor = np.linalg.norm(
            true_tcp(truth, noisy, flange_ctrl)[:, :3, 3] - true_tcp(truth, still, flange_ctrl)[:, :3, 3], axis=1
        )
        figs["floor"] = floor
        for sides in ("fixed", "random"):
            r_unf = reached(q_u[ran], sides)
            r_f = reached(q_f[ran], sides)
            figs[sides] = (
                np.linalg.norm(r_unf[:, :3, 3] - intended_s[ran, :3, 3], axis=1),
                np.linalg.norm(r_f[:, :3, 3] - intended_s[ran, :3, 3], axis=1),
                np.linalg.norm(cal_s[:, :3, 3] - r_f[:, :3, 3], axis=1),
            )
        return r, q_f, ran, figs

    res, q_filt, good, figures = program(flange_t)
    other = "registered" if true_base else "true base"
    figures_other = program(frames[other])[3]["fixed"]
    # IK convergence at the TCP and branch
    conv = (res.residual_mm < 1e-3) & (res.residual_rad < 1e-6) & (res.iterations <= 10)
    turn = (q_filt - res.filtered_q + np.pi) % (2 * np.pi) - np.pi  # a whole turn of a joint is the same pose
    same = np.abs(turn).max(axis=1) < 1e-6
    # speed: the whole filter against the controller model's FK of the same targets
    q_nan = np.nan_to_num(res.filtered_q)
    t_fk, _ = median_time(lambda: forward(ctrl, q_nan), repeats)
    t_f, _ = median_time(
        lambda: filter_poses(cal, ctrl, flange_t, branch=branch, start=start if near else None, resets=resets),
        repeats,
        0,
    )
    # diagnostics: the calibrated controller base frame against the true one (a turn about axis 1 is what a
    # constant joint-1 error looks like to a tracker), and commanded joints outside the calibrated span
    d = np.linalg.inv(base_ctrl) @ frame_matrix(cal.base) @ frame_matrix(cal.controller.base)
    base_turn = np.degrees(log_so3(d[:3, :3]))
    outside = (np.degrees(np.abs(q_filt[good])) > span + 1e-6).any(axis=1)
    # joint 1's constant lag (truth) and what of its error the calibrated map leaves, over the calibrated span
    qd = np.linspace(-span, span, 161)
    q1 = np.c_[qd, np.zeros((len(qd), 5))]
    lag1 = float(joints.backlash_offset_deg(np.ones((1, 6)))[0, 0])
    true_e1 = joints.transmission_deg(q1)[:, 0] + lag1
    maps = [m for m in (cal.joint_errors.maps if cal.joint_errors is not None else ()) if m.joint == 1]
    map_e1 = np.degrees(maps[0].error(np.radians(qd))) if maps else np.zeros_like(qd)
    e_pred = figures["fixed"][2]
    return {
        "frame": main_frame,
        "other": (other, figures_other),
        "base_turn_deg": base_turn,
        "base_shift_mm": d[:3, 3],
        "lag1_deg": lag1,
        "left1_deg": float((true_e1 - map_e1).mean()),
        "orders1": maps[0].harmonics if maps else (),
        "outside": int(outside.sum()),
        "pred_inside": float(e_pred[~outside].mean()) if (~outside).any() else float("nan"),
        "pred_outside": float(e_pred[outside].mean()) if outside.any() else float("nan"),
        "span": span,
        "design": design,
        "n_cal": n_cal,
        "name": name,
        "n": len(flange_t),
        "good": int(good.sum()),
        "reached": int(res.reached.sum()),
        "kept": int(res.kept.sum()),
        "figures": figures,
        "conv": float(conv.mean()),
        "its_max": int(res.iterations.max()),
        "branch_kept": float((res.kept & same).mean()),
        "t_fk": t_fk,
        "t_filter": t_f,
        "t_cal": t_cal,
        "model": result.model_kind,
        "val_after": result.statistics["validation"]["after"]["position_mm"]["mean"],
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ideal", action="store_true", help="ideal joints (default: realistic)")
    ap.add_argument("--robots", default="ha06,ur10e,arm6")
    ap.add_argument("--no-approach", action="store_true", help="UR: no approach move before each target")
    ap.add_argument("--true-base", action="store_true", help="goals on targets in the true controller base")
    ap.add_argument(
        "--design", choices=("spread", "random"), default="spread", help="calibration configurations (default spread)"
    )
    ap.add_argument("--configs", type=int, default=None, help="calibration configurations (default 56, ur10e 112)")
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    goals = Goals()
    joints = "ideal" if args.ideal else "realistic"
    print(f"bench/filter.py: {args.targets} targets per robot, seed {args.seed}, {joints} joints")
    for name in args.robots.split(","):
        r = run(
            name,
            args.targets,
            args.seed,
            args.ideal,
            args.repeats,
            not args.no_approach,
            args.true_base,
            args.design,
            args.configs,
        )
        print(
            f"\n{name}: {r['n']} targets, {r['reached']} reached by the calibrated model, {r['kept']} kept, "
            f"{r['good']} run; calibration ({r['model']}, {r['n_cal']} {r['design']} + 56 random configurations) "
            f"{r['t_cal']:.1f} s, validation mean {r['val_after']:.4f} mm"
        )
        t = r["base_turn_deg"]
        print(
            f"  calibrated controller base against the true one: turned {t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f} deg "
            f"(x y z), shifted {np.linalg.norm(r['base_shift_mm']):.4f} mm"
        )
        orders = ", ".join(f"{h:g}" for h in r["orders1"]) or "none"
        print(
            f"  joint 1: lag of the truth on the calibration's approach side {r['lag1_deg']:+.4f} deg; its error map "
            f"(orders {orders}) leaves of the truth over +-{r['span']:g} deg a mean of {r['left1_deg']:+.4f} deg"
        )
        print(
            f"  commanded joints beyond +-{r['span']:g} deg (the calibrated span): {r['outside']} of {r['good']} "
            f"targets; prediction there {r['pred_outside']:.4f} mm, inside {r['pred_inside']:.4f} mm"
        )
        print(f"  targets' frame: {FRAMES[r['frame']]} (the goals below)")
        for sides, label in (("random", "joints from random sides"), ("fixed", "joints from the calibration's side")):
            eu, ef, ep = r["figures"][sides]
            print(f"  {label}:")
            print(f"    unfiltered  mean {eu.mean():8.4f} mm  max {eu.max():8.4f} mm")
            print(f"    filtered    mean {ef.mean():8.4f} mm  max {ef.max():8.4f} mm")
            print(f"    prediction  mean {ep.mean():8.4f} mm  max {ep.max():8.4f} mm  (calibrated model vs truth)")
            fl = r["figures"]["floor"]
            if sides == "fixed" and fl.mean() > 0:
                print(
                    f"    of it the joints' non-repeatable noise alone: mean {fl.mean():.4f} mm (unfiltered/that "
                    f"{eu.mean() / fl.mean():.3g}: what no model can beat)"
                )
            print(
                f"    unfiltered/filtered {eu.mean() / ef.mean():.3g}, filtered/prediction {ef.mean() / ep.mean():.3g}"
                f" (unfiltered/prediction {eu.mean() / ep.mean():.3g}: what unfiltered/filtered can reach at most)"
            )
        other, (ou, of, op) = r["other"]
        print(f"  targets' frame: {FRAMES[other]}, joints from the calibration's side:")
        print(
            f"    unfiltered mean {ou.mean():.4f} mm, filtered mean {of.mean():.4f} mm, prediction mean "
            f"{op.mean():.4f} mm: unfiltered/filtered {ou.mean() / of.mean():.3g}, filtered/prediction "
            f"{of.mean() / op.mean():.3g}"
        )
        eu, ef, ep = r["figures"]["fixed"]
        print("  goals, on joints from the calibration's side:")
        print(
            "  "
            + goals.check(f"{name} unfiltered/filtered", eu.mean() / ef.mean(), ">= 20", eu.mean() / ef.mean() >= 20)
        )
        print(
            "  "
            + goals.check(f"{name} filtered/prediction", ef.mean() / ep.mean(), "<= 1.2", ef.mean() / ep.mean() <= 1.2)
        )
        print(
            "  "
            + goals.check(f"{name} IK converged (<1 um, <1 urad, <=10 its)", r["conv"] * 100, "100 %", r["conv"] == 1.0)
        )
        print(f"  IK iterations max {r['its_max']}")
        print("  " + goals.check(f"{name} branch kept", r["branch_kept"] * 100, "100 %", r["branch_kept"] == 1.0))
        ratio = r["t_filter"] / r["t_fk"]
        print(
            f"  speed: filter {r['t_filter'] * 1e3:.1f} ms, controller FK {r['t_fk'] * 1e3:.2f} ms for the same "
            f"{r['n']} targets"
        )
        print("  " + goals.check(f"{name} filter time / FK time", ratio, "<= 50", ratio <= 50))
        sys.stdout.flush()
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
