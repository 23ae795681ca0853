"""Is the calibrated HA-06 as accurate as its reported uncertainty says? A 20-seed study.

For each seed, tests/simdata.py makes a 'true' HA-06 (errors of about 1 mm and 0.1 deg, the
tracker 2-3 m away at an arbitrary orientation), 56 calibration and 56 validation configurations,
and one 6 x 20 deg sweep per calibration configuration (sigma 0.01 mm). The arcs are fitted
(``ml``) and the parameters identified with ``metrology.identify`` in both modes:

- "poses": the fitted {E} poses, covariance = cov_unit * s^2 with s^2 = sum(ssr) / (dof * B);
- "points": every raw point, sigma = s.

Figures, pooled over the seeds, for each mode side by side:

- validation error: mean |p_model - p_true| of {E}'s origin at the validation configurations;
- noise floor: mean over the validation configurations of the RMS position error predicted by
  propagating the parameter covariance (``predicted_position_rms``); the baseline of the ratio
  error / floor (goal <= 1.2);
- z-scores of the identified parameters against the truth (error / reported sigma): their std
  (goal 0.9-1.1) and the fraction within 1.96 (goal 95 +- 2 %);
- which mode is more accurate: the ratio of their mean validation errors.

    python bench/uncertainty.py [--seeds N] [--check]
"""

from __future__ import annotations

import argparse
import sys
import time

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals

import simdata
from metrology.arcfit import fit_arcs
from metrology.frames import angle_between, transform
from metrology.identify import PointSet, PoseSet, identify, predicted_position_rms
from metrology.kinematics import forward
from metrology.robot import builtin_model, parameter_is_angle, parameter_names

MODES = ("poses", "points")
N_CAL = N_VAL = 56


def truth_vector(robot: simdata.Robot) -> np.ndarray:
    """The simdata robot in metrology.robot.parameter_names order (mm, rad)."""
    base = list(robot.base_xyz) + list(np.radians(robot.base_rpy))
    links = []
    for lk in robot.links:
        links += [
            np.radians(lk["alpha"]),
            lk["a"],
            np.radians(lk.get("beta", 0.0)),
            lk["d"],
            np.radians(lk.get("theta", 0.0)),
        ]
    tool = [np.radians(robot.tool["phi"]), robot.tool["a"], robot.tool["d"]]
    return np.array(base + links + tool, dtype=float)


def wrap(d: np.ndarray, is_angle: np.ndarray) -> np.ndarray:
    return np.where(is_angle, np.angle(np.exp(1j * d)), d)


def one_seed(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    nominal = builtin_model("ha06")
    true = simdata.perturbed(simdata.ha06(), rng)
    cal_cfg = simdata.configurations(rng, N_CAL)
    val_cfg = simdata.configurations(rng, N_VAL)
    sweeps = [simdata.sweep_points(true, c, rng) for c in cal_cfg]
    joints = np.radians(np.stack([j for j, _ in sweeps]))  # (B, m, n)
    xyz = np.stack([p for _, p in sweeps])  # (B, m, 3)
    fits = fit_arcs(xyz, joints[:, :, -1], "ml")
    b = len(fits)
    s = float(np.sqrt(fits.ssr.sum() / (fits.dof * b)))
    data = {
        "poses": PoseSet(joints[:, 0, :], transform(fits.rotation, fits.position), fits.cov_unit * s**2),
        "points": PointSet(joints.reshape(-1, joints.shape[-1]), xyz.reshape(-1, 3), s),
    }
    truth = truth_vector(true)
    is_angle = parameter_is_angle(nominal.n_joints)
    t_val = np.stack([true.fk(c) for c in val_cfg])
    q_val = np.radians(val_cfg)
    out = {"sigma": s}
    for mode in MODES:
        t0 = time.perf_counter()
        res = identify(nominal, data[mode])
        elapsed = time.perf_counter() - t0
        z = wrap(res.values - truth[res.index], is_angle[res.index]) / res.sigma
        dropped = np.setdiff1d(np.arange(truth.size), res.index)
        # A dropped parameter must hold its true value, or the z-scores compare unlike things.
        moved = [parameter_names(nominal.n_joints)[k] for k in dropped if abs(truth[k] - nominal.vector()[k]) > 1e-12]
        t_fit = forward(res.model, q_val)
        err = np.linalg.norm(t_fit[:, :3, 3] - t_val[:, :3, 3], axis=1)
        pred = predicted_position_rms(res, q_val)
        out[mode] = {
            "z": z,
            "names": res.names,
            "err_mean": err.mean(),
            "err_rms": np.sqrt(np.mean(err**2)),
            "angle_mean": np.degrees(angle_between(t_fit[:, :3, :3], t_val[:, :3, :3])).mean(),
            "floor": pred.mean(),
            "floor_rms": np.sqrt(np.mean(pred**2)),
            "chi2": res.chi2_reduced,
            "moved_dropped": moved,
            "n_params": len(res.names),
            "seconds": elapsed,
        }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    t0 = time.perf_counter()
    runs = [one_seed(s) for s in seeds]
    print(
        f"HA-06, {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), {N_CAL} calibration + {N_VAL} validation "
        f"configurations, 6 x 20 deg sweeps, sigma 0.01 mm; {time.perf_counter() - t0:.1f} s"
    )
    print(f"pooled point noise estimate: mean {np.mean([r['sigma'] for r in runs]) * 1e3:.2f} um")
    goals = Goals()
    rows: dict[str, dict[str, float]] = {}
    for mode in MODES:
        rs = [r[mode] for r in runs]
        z = np.concatenate([r["z"] for r in rs])
        ratio = np.array([r["err_mean"] / r["floor"] for r in rs])
        rows[mode] = {
            "parameters": rs[0]["n_params"],
            "validation error mean [um]": 1e3 * np.mean([r["err_mean"] for r in rs]),
            "validation error RMS [um]": 1e3 * np.sqrt(np.mean([r["err_rms"] ** 2 for r in rs])),
            "noise floor (mean predicted RMS) [um]": 1e3 * np.mean([r["floor"] for r in rs]),
            "error mean / floor, pooled": np.mean([r["err_mean"] for r in rs]) / np.mean([r["floor"] for r in rs]),
            "error mean / floor, worst seed": ratio.max(),
            "error RMS / predicted RMS, pooled": np.sqrt(
                np.mean([r["err_rms"] ** 2 for r in rs]) / np.mean([r["floor_rms"] ** 2 for r in rs])
            ),
            "validation angle error mean [mdeg]": 1e3 * np.mean([r["angle_mean"] for r in rs]),
            "z-score std": z.std(),
            "z-score mean": z.mean(),
            "fraction |z| <= 1.96 [%]": 100 * np.mean(np.abs(z) <= 1.96),
            "reduced chi-square, mean": np.mean([r["chi2"] for r in rs]),
            "identify time, mean [ms]": 1e3 * np.mean([r["seconds"] for r in rs]),
            "z-scores pooled": z.size,
        }
        moved = sorted({n for r in rs for n in r["moved_dropped"]})
        if moved:
            print(f"WARNING ({mode}): dropped parameters that the truth perturbs: {', '.join(moved)}")
    width = max(len(k) for k in rows["poses"])
    print(f"{'':{width}}  {'poses':>10}  {'points':>10}")
    for k in rows["poses"]:
        print(f"{k:{width}}  {rows['poses'][k]:10.4g}  {rows['points'][k]:10.4g}")
    for mode in MODES:
        r = rows[mode]
        ratio = r["error mean / floor, pooled"]
        print(goals.check(f"{mode}: validation error / noise floor", ratio, "<= 1.2", ratio <= 1.2))
        sd = r["z-score std"]
        print(goals.check(f"{mode}: z-score std", sd, "0.9-1.1", 0.9 <= sd <= 1.1))
        fr = r["fraction |z| <= 1.96 [%]"]
        print(goals.check(f"{mode}: % of |z| <= 1.96", fr, "95 +- 2", abs(fr - 95) <= 2))
    acc = rows["points"]["validation error mean [um]"] / rows["poses"]["validation error mean [um]"]
    better = "points" if acc < 1 else "poses"
    print(f"mean validation error, points / poses: {acc:.3f}  ->  '{better}' is more accurate")
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
