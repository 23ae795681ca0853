"""Is the predicted 95 % bound honest? Coverage of validation errors over 20 seeds.

For each seed, tests/simdata.py makes a 'true' HA-06 (errors of about 1 mm and 0.1 deg, the
tracker 2-3 m away at an arbitrary orientation), 56 calibration and 56 validation configurations
(uniform within +-80 deg) and one 6 x 20 deg sweep at each (sigma 0.01 mm). ``calibrate`` fits
the arcs and identifies from the raw points, exactly as ``arcpose calibrate`` does. Then, at each
validation configuration, ``metrology.uncertainty.predict`` gives the 95 % bound on the length of
the position error and on the rotation angle, and we count how often the error lies inside:

- against the truth: error |p_model - p_true|; the bound is the parameter covariance alone
  (J C J^T), since the truth has no measurement noise. This is the goal: 93-97 %.
- against the measured validation poses (what a real cell can check): the error also holds the
  validation pose's own fit noise, so the bound adds its covariance. Shown beside it, with the
  parameter-only bound too, to show why the measurement's share must be included.

The baseline of every fraction is the nominal 95 %; the per-seed spread shows how much of the
pooled figure is luck (all poses of one seed share one parameter error, so one seed's poses are
in or out together: 20 seeds pin the pooled figure down to about +-2.4 %, one standard error).
Measured here: seeds 0-19 give 92.1 % (position vs truth, se 2.4), 96.2 % (rotation), 93.2 %
(position vs measured); ``--seeds 200 --first-seed 1000`` gives 95.1 % (se 0.4), 93.9 % (se 1.0)
and 94.8 % (se 0.2), and 6.8 % for the wrong, parameter-only bound against measured poses.

    python bench/uncertainty_honesty.py [--seeds N] [--first-seed S] [--check]
"""

from __future__ import annotations

import argparse
import sys
import time

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals

import simdata
from metrology.calibration import calibrate
from metrology.frames import angle_between
from metrology.kinematics import forward
from metrology.robot import builtin_model
from metrology.sweep import Sweep
from metrology.uncertainty import ParameterCovariance, predict

N_CAL = N_VAL = 56


def one_seed(seed: int, n_cal: int = N_CAL, n_val: int = N_VAL) -> dict[str, np.ndarray]:
    """Errors and bounds at the validation configurations of one seed (mm, rad)."""
    rng = np.random.default_rng(seed)
    nominal = builtin_model("ha06")
    true = simdata.perturbed(simdata.ha06(), rng)

    def sweeps(prefix: str, count: int) -> list[Sweep]:
        out = []
        for k, c in enumerate(simdata.configurations(rng, count)):
            j, p = simdata.sweep_points(true, c, rng)
            out.append(Sweep(f"{prefix}-{k:03d}", np.radians(j), p))
        return out

    cal_sweeps, val_sweeps = sweeps("Q1", n_cal), sweeps("Q2", n_val)
    cal = calibrate(nominal, cal_sweeps, val_sweeps)
    cov = ParameterCovariance.from_identification(cal.identification)
    vf = cal.validation_fits
    q = vf.joints
    t_true = np.stack([true.fk(np.degrees(c)) for c in q])
    truth = predict(cal.after, cov, q)
    measured = predict(cal.after, cov, q, extra=vf.covariance(cal.sigma_mm))
    t_fit = truth.poses
    return {
        "err_true_mm": np.linalg.norm(t_fit[:, :3, 3] - t_true[:, :3, 3], axis=1),
        "rot_true_rad": angle_between(t_fit[:, :3, :3], t_true[:, :3, :3]),
        "err_meas_mm": np.linalg.norm(t_fit[:, :3, 3] - vf.poses[:, :3, 3], axis=1),
        "rot_meas_rad": angle_between(t_fit[:, :3, :3], vf.poses[:, :3, :3]),
        "bound_param_mm": truth.position_bound_mm,
        "bound_param_rad": truth.rotation_bound_rad,
        "bound_meas_mm": measured.position_bound_mm,
        "bound_meas_rad": measured.rotation_bound_rad,
        "check_fk": np.abs(forward(cal.after, q) - t_fit).max(),
    }


def coverage(runs: list[dict[str, np.ndarray]], err: str, bound: str) -> tuple[float, np.ndarray]:
    """Pooled fraction (%) of errors inside their bounds, and the per-seed fractions."""
    per = np.array([100.0 * np.mean(r[err] <= r[bound]) for r in runs])
    pooled = 100.0 * np.mean(np.concatenate([r[err] <= r[bound] for r in runs]))
    return float(pooled), per


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    t0 = time.perf_counter()
    runs = [one_seed(s) for s in seeds]
    print(
        f"HA-06, {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), {N_CAL} calibration + {N_VAL} validation "
        f"configurations, 6 x 20 deg sweeps, sigma 0.01 mm; {time.perf_counter() - t0:.1f} s"
    )
    rows = [
        ("position vs truth, bound J C J^T", "err_true_mm", "bound_param_mm"),
        ("rotation vs truth, bound J C J^T", "rot_true_rad", "bound_param_rad"),
        ("position vs measured, bound J C J^T + pose cov", "err_meas_mm", "bound_meas_mm"),
        ("rotation vs measured, bound J C J^T + pose cov", "rot_meas_rad", "bound_meas_rad"),
        ("position vs measured, bound J C J^T only (wrong)", "err_meas_mm", "bound_param_mm"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"{'inside the predicted 95 % bound':{width}}  pooled %  /95 %  +-se %  seeds min-max %")
    results = {}
    for label, err, bound in rows:
        pooled, per = coverage(runs, err, bound)
        se = per.std(ddof=1) / np.sqrt(len(per)) if len(per) > 1 else float("nan")
        results[label] = pooled
        print(f"{label:{width}}  {pooled:8.2f}  {pooled / 95:5.3f}  {se:6.2f}  {per.min():5.1f}-{per.max():5.1f}")
    print(
        "(se: standard error of the pooled figure from the seed-to-seed spread; the poses of one seed\n"
        " share one parameter error, so they are far from independent)"
    )
    mean_err = np.mean(np.concatenate([r["err_true_mm"] for r in runs]))
    mean_bound = np.mean(np.concatenate([r["bound_param_mm"] for r in runs]))
    print(f"mean true position error {mean_err * 1e3:.2f} um, mean 95 % bound {mean_bound * 1e3:.2f} um")
    goals = Goals()
    for label in rows[:2]:
        v = results[label[0]]
        print(goals.check(label[0], v, "93-97 %", 93.0 <= v <= 97.0))
    v = results[rows[2][0]]
    print(goals.check(rows[2][0], v, "93-97 %", 93.0 <= v <= 97.0))
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
