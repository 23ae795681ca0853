"""The seed paper's Tables 1-2 (PUMA 560, 30 configurations, 6 x 20 deg, sigma 0.01 mm), reproduced.

The paper measures {E} with its estimator (``fit_arcs(..., method="paper")``) at g = 30 random
PUMA configurations and compares it with {E'}, the forward kinematics at the sweep's first point:
Table 1 the mean and standard deviation (1/g, Eq. 14-15) of the x, y, z origin errors, Table 2
the same of the xyz Euler angle errors (Eq. 16-17), in {S}.

Here the truth is an independent FK (tests/simdata.py: scipy rotations, plain 4x4 products) of the
PUMA rows of ``metrology.robot.builtin_model("puma560")`` (Craig's modified DH; the reflector
120 mm off the last axis and 80 mm along it), checked against metrology's own FK of the built-in
model; {S} is the robot base. Configurations are uniform within the built-in joint limits (the
paper does not give its own), the noise isotropic Gaussian, sigma 0.01 mm per axis. Euler angles
are scipy's intrinsic "XYZ" (R = Rx(a) Ry(b) Rz(c)), differences wrapped to +-180 deg.

One table of 30 configurations is a small sample (the paper's means are a standard error or two
from zero, and an Euler std depends on how close the configurations come to b = +-90 deg), so
``--trials`` tables are drawn: the first is printed beside the paper's numbers as ratios, then
the median over all tables of each std, its ratio to the paper's, and where the paper's value falls
in our distribution. The baseline is the paper's printed numbers. Goals: every std of the paper
lies within the 5-95 % range of our tables for its estimator (a reproduction), and the ``ml``
estimator's pooled origin and Euler RMS are below the paper estimator's.

What does not reproduce, and why it may not: the paper gives neither its configurations, nor
its sensor frame, nor its reflector's offset. Origin errors depend on none of them and agree. The
Euler std of b falls with the offset (it is the plane normal's tilt): the default 120 mm gives
about 1.6x the paper's, ``--arm 200`` (the HA-06 tool of the paper's Eq. 21) about 1x. Those of a
and g grow without bound near b = +-90 deg (gimbal lock), so they measure how near the paper's
orientations came to it more than the estimator.

    python bench/paper_tables.py [--trials N] [--seed S] [--arm MM] [--check]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals
from scipy.spatial.transform import Rotation

import simdata
from metrology.arcfit import fit_arcs
from metrology.kinematics import forward
from metrology.robot import RobotModel, builtin_model

G = 30
SIGMA_MM = 0.01
POINTS, STEP_DEG = 6, 20.0
# Tables 1 and 2 of the paper: (mean, std) of dx, dy, dz in mm and of d alpha, d beta, d gamma in deg.
TABLE1_MEAN = np.array([0.0024074, 0.0012843, 0.0036070])
TABLE1_STD = np.array([0.0088443, 0.0117850, 0.0086101])
TABLE2_MEAN = np.array([0.0074211, -3.315e-5, 0.0063015])
TABLE2_STD = np.array([0.0319170, 0.005819, 0.0345080])
POS_NAMES = ("dx mm", "dy mm", "dz mm")
ANG_NAMES = ("d alpha deg", "d beta deg", "d gamma deg")


def puma_model(arm_mm: float) -> RobotModel:
    """The built-in PUMA 560 with the reflector ``arm_mm`` off the last axis (tool a)."""
    model = builtin_model("puma560")
    return replace(model, tool=np.array([model.tool[0], arm_mm, model.tool[2]]))


def puma_truth(arm_mm: float = 120.0) -> simdata.Robot:
    """The built-in PUMA 560 as an independent simdata robot (deg, mm)."""
    model = puma_model(arm_mm)
    links = [
        {"alpha": math.degrees(al), "a": a, "beta": math.degrees(be), "d": d, "theta": math.degrees(th)}
        for al, a, be, d, th in model.links
    ]
    tool = {"phi": math.degrees(model.tool[0]), "a": float(model.tool[1]), "d": float(model.tool[2])}
    robot = simdata.Robot(links, tool)
    expected = [(0, 0, 0), (-90, 0, 0), (0, 431.8, 149.09), (-90, 20.32, 433.07), (90, 0, 0), (-90, 0, 0)]
    got = [(round(lk["alpha"], 9), lk["a"], lk["d"]) for lk in links]
    if got != [tuple(float(v) for v in row) for row in expected] or (tool["phi"], tool["d"]) != (0, 80):
        raise SystemExit(f"builtin puma560 is not the model of this bench: {got}, tool {tool}")
    return robot


def configurations(rng: np.random.Generator, count: int) -> np.ndarray:
    """Uniform within the built-in joint limits, the last joint leaving room for the sweep (deg)."""
    lim = np.degrees(builtin_model("puma560").limits)
    hi = lim[:, 1].copy()
    hi[-1] -= STEP_DEG * (POINTS - 1)
    return rng.uniform(lim[:, 0], hi, (count, len(lim)))


def euler_deg(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_euler("XYZ", degrees=True)


def tables(trials: int, seed: int, arm_mm: float) -> tuple[dict[str, np.ndarray], float]:
    """Per method: errors (trials, G, 6) of the origin (mm) and Euler angles (deg); FK cross-check (mm)."""
    robot = puma_truth(arm_mm)
    rng = np.random.default_rng(seed)
    configs = configurations(rng, trials * G)
    pts, ang, truth = [], [], []
    for c in configs:
        joints, xyz = simdata.sweep_points(robot, c, rng, points=POINTS, step_deg=STEP_DEG, sigma_mm=SIGMA_MM)
        pts.append(xyz)
        ang.append(np.radians(joints[:, -1]))
        truth.append(robot.fk(joints[0]))
    truth_t = np.array(truth)
    ours = forward(puma_model(arm_mm), np.radians(configs[: 10 * G]))
    fk_gap = float(np.abs(ours[:, :3, 3] - truth_t[: 10 * G, :3, 3]).max())
    errors = {}
    for method in ("paper", "ml"):
        fit = fit_arcs(np.array(pts), np.array(ang), method=method)
        dpos = fit.position - truth_t[:, :3, 3]
        deul = euler_deg(fit.rotation) - euler_deg(truth_t[:, :3, :3])
        deul = (deul + 180.0) % 360.0 - 180.0
        errors[method] = np.concatenate([dpos, deul], axis=1).reshape(trials, G, 6)
    return errors, fk_gap


def print_first_table(errors: np.ndarray, method: str) -> None:
    first = errors[0]
    mean, std = first.mean(0), first.std(0)  # Eq. 14-17: 1/g
    se = std / math.sqrt(G)
    paper_mean = np.concatenate([TABLE1_MEAN, TABLE2_MEAN])
    paper_std = np.concatenate([TABLE1_STD, TABLE2_STD])
    print(f"\n{method}: first table of {G} configurations beside the paper's (ratio = ours / paper)")
    print(f"  {'':12} {'mean':>11} {'paper':>11} {'z':>6} {'paper z':>8} {'std':>11} {'paper':>11} {'ratio':>6}")
    for i, name in enumerate(POS_NAMES + ANG_NAMES):
        print(
            f"  {name:12} {mean[i]:11.3e} {paper_mean[i]:11.3e} {mean[i] / se[i]:6.2f} "
            f"{paper_mean[i] / (paper_std[i] / math.sqrt(G)):8.2f} {std[i]:11.3e} {paper_std[i]:11.3e} "
            f"{std[i] / paper_std[i]:6.2f}"
        )


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="tables of 30 configurations")
    ap.add_argument("--seed", type=int, default=30)
    ap.add_argument("--arm", type=float, default=120.0, help="reflector offset from the last axis, mm (tool a)")
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    errors, fk_gap = tables(args.trials, args.seed, args.arm)
    print(
        f"PUMA 560, reflector {args.arm:g} mm off the last axis, {args.trials} tables of {G} random "
        f"configurations (built-in joint limits), {POINTS} x {STEP_DEG:g} deg sweeps, sigma {SIGMA_MM} mm; "
        f"truth: tests/simdata.py FK, which agrees with metrology's FK of the built-in model to {fk_gap:.1e} mm"
    )
    paper_std = np.concatenate([TABLE1_STD, TABLE2_STD])
    goals = Goals()
    for method in ("paper", "ml"):
        print_first_table(errors[method], method)
        stds = errors[method].std(axis=1)  # (trials, 6)
        means = errors[method].mean(axis=1)
        med = np.median(stds, axis=0)
        lo, hi = np.percentile(stds, [5, 95], axis=0)
        rank = (stds < paper_std).mean(axis=0)
        zmean = np.abs(means / (stds / math.sqrt(G)))
        print(f"{method}: over {args.trials} tables (ratios to the paper's std)")
        print(f"  {'':12} {'median std':>11} {'ratio':>6} {'5 %':>7} {'95 %':>7} {'paper at':>9} {'|z| mean':>9}")
        for i, name in enumerate(POS_NAMES + ANG_NAMES):
            print(
                f"  {name:12} {med[i]:11.3e} {med[i] / paper_std[i]:6.2f} {lo[i] / paper_std[i]:7.2f} "
                f"{hi[i] / paper_std[i]:7.2f} {100 * rank[i]:8.0f}% {np.median(zmean[:, i]):9.2f}"
            )
        if method == "paper":
            inside = (paper_std >= lo) & (paper_std <= hi)
            for i, name in enumerate(POS_NAMES + ANG_NAMES):
                ratio = paper_std[i] / med[i]
                print(
                    goals.check(
                        f"paper's std of {name} / our median (inside our 5-95 % range?)",
                        ratio,
                        f"{lo[i] / med[i]:.2f}-{hi[i] / med[i]:.2f}",
                        bool(inside[i]),
                    )
                )
    rms = {m: np.sqrt((errors[m] ** 2).reshape(-1, 6).mean(0)) for m in errors}
    pos = math.sqrt((rms["ml"][:3] ** 2).sum() / (rms["paper"][:3] ** 2).sum())
    ang = math.sqrt((rms["ml"][3:] ** 2).sum() / (rms["paper"][3:] ** 2).sum())
    print(f"\nml / paper, pooled RMS: origin {pos:.3f}, Euler angles {ang:.3f}")
    print(goals.check("ml / paper origin RMS", pos, "< 1", pos < 1.0))
    print(goals.check("ml / paper Euler RMS", ang, "< 1", ang < 1.0))
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
