"""What limits a joint-error-aware calibration's prediction on a robot with realistic joints (issue 15's UR10e):
the calibration's design against the floor of the joints' non-repeatable noise, over seeds.

Truth from tests/simdata.py: a perturbed robot (about 1 mm, 0.1 deg), the tracker 2-3 m away (5 um + 2.5 um/m),
realistic joints (transmission error, backlash, 0.0005 deg non-repeatable, 0.0005 deg following error, 0.001 deg
encoder noise). A calibration of ``--configs`` sweeps (6 x 20 deg, unidirectional approach; ``--design spread``:
``metrology.planning.spread`` from 4,000 random configurations within +-``--span`` deg, or ``random``) plus 56
random validation sweeps, ``model="joint-errors"``, the encoders' noise weighed (``--joint-noise``, deg; 0: not).
The figure: the calibrated model's position prediction at 1,000 random joints within the span against the true
robot there (each joint from the calibration's side), mean over seeds; beside it the same against the truth
without its non-repeatable noise (the model's own error) and that noise's own effect (the floor no model beats).

``--without J``: the study with joint J's transmission error and backlash removed from the truth (what that
joint contributes); ``--samples K``: K tracker readings averaged per point (the noise over sqrt(K));
``--no-joint-noise``: the truth's encoder, following and non-repeatable noise off.

    python bench/calibration_design.py [--robot ur10e] [--seeds 5] [--configs 56] [--design spread|random]
        [--span 100] [--joint-noise 0.001] [--samples 1] [--without J] [--no-joint-noise]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import _common  # noqa: F401  (sets sys.path)
import numpy as np

import simdata
from metrology import planning
from metrology.calibration import calibrate
from metrology.kinematics import forward
from metrology.robot import builtin_model, model_to_dict
from metrology.sweep import Sweep


def sweeps_of(doc: dict) -> list[Sweep]:
    return [
        Sweep(
            s["id"],
            np.radians([p["joints_deg"] for p in s["points"]]),
            np.array([p["xyz_mm"] for p in s["points"]], dtype=float),
        )
        for s in doc["sweeps"]
    ]


def case(args: argparse.Namespace, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    nom = builtin_model(args.robot)
    truth = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(nom)), rng)
    joints = simdata.realistic_joints(rng)
    if args.without:
        amp, bl = joints.amp_deg.copy(), joints.backlash_deg.copy()
        amp[args.without - 1], bl[args.without - 1] = 0.0, 0.0
        joints = replace(joints, amp_deg=amp, backlash_deg=bl)
    if args.no_joint_noise:
        joints = replace(joints, noise_deg=0.0, encoder_deg=0.0, following_deg=0.0)
    lim = np.degrees(nom.limits)
    room = np.r_[np.full(5, 5.0), 105.0]  # the last joint sweeps 100 deg

    def configs(r: np.random.Generator, count: int) -> np.ndarray:
        c = simdata.configurations(r, count * 3, span_deg=args.span)
        return c[np.all((c > lim[:, 0] + 5) & (c < lim[:, 1] - room), axis=1)][:count]

    rng_cal = np.random.default_rng([seed, 1])
    if args.design == "spread":
        pool = configs(rng_cal, 4000)
        cal_cfg = pool[planning.spread(np.radians(pool), args.configs, np.random.default_rng([seed, 8]))]
    else:
        cal_cfg = configs(rng_cal, args.configs)
    k = np.sqrt(args.samples)
    kw = {"joints": joints, "sigma_mm_per_m": 0.0025 / k}
    cal_doc = simdata.sweeps_document(truth, cal_cfg, rng_cal, name=args.robot, prefix="C", sigma_mm=0.005 / k, **kw)
    val_doc = simdata.sweeps_document(
        truth, configs(rng_cal, 56), rng_cal, name=args.robot, prefix="V", sigma_mm=0.005 / k, **kw
    )
    res = calibrate(
        nom, sweeps_of(cal_doc), sweeps_of(val_doc), model="joint-errors", joint_sigma=np.radians(args.joint_noise)
    )
    trng = np.random.default_rng([seed, 2])
    q = trng.uniform(-args.span, args.span, (1000, 6))
    side = np.ones(q.shape)
    p_true = np.array([truth.fk(x)[:3, 3] for x in joints.true_angles(q, side, trng)])
    still = replace(joints, noise_deg=0.0).true_angles(q, side, trng)
    p_still = np.array([truth.fk(x)[:3, 3] for x in still])
    p_cal = forward(res.after, np.radians(q))[:, :3, 3]
    return {
        "error": float(np.linalg.norm(p_cal - p_true, axis=1).mean()),
        "model": float(np.linalg.norm(p_cal - p_still, axis=1).mean()),
        "floor": float(np.linalg.norm(p_true - p_still, axis=1).mean()),
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="ur10e")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--configs", type=int, default=56)
    ap.add_argument("--design", choices=("spread", "random"), default="spread")
    ap.add_argument("--span", type=float, default=100.0)
    ap.add_argument("--joint-noise", type=float, default=0.001, help="encoders' noise weighed, deg (0: not)")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--without", type=int, default=0, help="joint (1-based) whose errors the truth leaves out")
    ap.add_argument("--no-joint-noise", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for seed in range(1, args.seeds + 1):
        r = case(args, seed)
        rows.append(r)
        print(
            f"seed {seed}: prediction {r['error'] * 1000:5.1f} um, model's own {r['model'] * 1000:5.1f} um, "
            f"floor {r['floor'] * 1000:5.1f} um",
            flush=True,
        )
    m = {k: 1000 * float(np.mean([r[k] for r in rows])) for k in rows[0]}
    print(
        f"{args.robot}, {args.configs} {args.design} configurations (+-{args.span:g} deg), encoders' noise "
        f"{args.joint_noise:g} deg weighed, samples {args.samples}"
        + (f", without joint {args.without}'s errors" if args.without else "")
        + (", no joint noise" if args.no_joint_noise else "")
        + f": prediction {m['error']:.1f} um mean over {len(rows)} seeds (model's own {m['model']:.1f} um, "
        f"floor {m['floor']:.1f} um)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
