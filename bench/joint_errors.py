"""Joint errors in identification (issue 12 items 5-6): geometric-only against joint-error-aware
calibration of a simulated HA-06 with realistic joints, over seeds.

Truth from tests/simdata.py (independent of metrology/): transmission error per joint (1x and 2x
eccentric terms, an integer gear-mesh order 3-12 and two intermediate-stage terms at NON-integer
orders 1.2-4.8 and 5-25; peak 0.005-0.01 deg on joints 1-3, 0.02-0.04 deg on the wrist), backlash
0.005-0.02 deg with hysteresis, 0.0005 deg non-repeatable, 0.0005 deg following error, 0.001 deg
encoder noise; 56 + 56 configurations (the calibration ones chosen by the planner's
metrology.planning.spread so that each joint's angles cover its range evenly, --design random for
uniform random ones; the validation ones are always uniform random), sweeps of 6 x 20 deg with the
unidirectional approach, the tracker 2-3 m away (5 um + 2.5 um/m). Validation error is against the
pose the true robot reaches at each validation configuration's read-back angles when approached from
the configured side.

Baselines in the same run: the geometric-only calibration of the same points (the paper's real
HA-06: 0.129 mm), and on ideal joints the geometric calibration (auto must not be worse there).
Goals (issue 12): validation mean <= 0.015 mm, max <= 0.04 mm; z-score std of the identified
transmission-error terms 0.9-1.1 (their truth: the true error projected onto the chosen harmonics).

Beside them, an oracle that is not an estimator: the same identification given the truth's own
orders (every term of the generator, the non-integer ones too), on the same points. It shows what
56 sweeps allow when nothing about the error's form has to be learnt from them.

    python bench/joint_errors.py [--seeds 20] [--ideal-seeds 5] [--design spread|random] [--no-oracle] [--check]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

import numpy as np
from _common import Goals

from studies import joint_error_case


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--ideal-seeds", type=int, default=5)
    ap.add_argument("--design", choices=("spread", "random"), default="spread", help="calibration configurations")
    ap.add_argument("--no-oracle", action="store_true", help="skip the fit given the truth's own orders")
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    rows, z, chosen, harm, oracle = [], [], Counter(), Counter(), []
    t_fit, t_geo, t_je, t_auto = [], [], [], []
    for s in range(200, 200 + args.seeds):
        case = joint_error_case(
            s, models=("geometric", "joint-errors", "auto"), oracle=not args.no_oracle, design=args.design
        )
        g, j, a = case["geometric"], case["joint-errors"], case["auto"]
        rows.append((g, j, a))
        if "oracle" in case:
            oracle.append(case["oracle"])
        z += list(j["z"])
        chosen[a["chosen"]] += 1
        for joint, hs in j.get("harmonics", {}).items():
            harm[joint] += len(hs)
        t_fit.append(case["fit_seconds"])
        t_geo.append(g["seconds"])
        t_je.append(j["seconds"])
        t_auto.append(a["seconds"])
        print(
            f"seed {s}: geometric {g['mean'] * 1000:6.1f} um (max {g['max'] * 1000:6.1f}), joint-errors "
            f"{j['mean'] * 1000:5.1f} um (max {j['max'] * 1000:5.1f}, {j['parameters']} parameters), auto -> "
            f"{a['chosen']} {a['mean'] * 1000:5.1f} um"
            + (f", oracle {oracle[-1]['mean'] * 1000:5.1f} um (max {oracle[-1]['max'] * 1000:5.1f})" if oracle else "")
            + "; harmonics "
            + " ".join(f"j{k}:{','.join(map(str, v))}" for k, v in sorted(j.get("harmonics", {}).items())),
            flush=True,
        )
    ideal = []
    for s in range(300, 300 + args.ideal_seeds):
        case = joint_error_case(s, models=("geometric", "joint-errors", "auto"), realistic=False, design=args.design)
        ideal.append((case["geometric"], case["joint-errors"], case["auto"]))
        print(
            f"ideal joints, seed {s}: geometric {case['geometric']['mean'] * 1000:5.2f} um, joint-errors "
            f"{case['joint-errors']['mean'] * 1000:5.2f} um, auto -> {case['auto']['chosen']} "
            f"{case['auto']['mean'] * 1000:5.2f} um",
            flush=True,
        )
    mean = {k: float(np.mean([r[i]["mean"] for r in rows])) for i, k in enumerate(("geo", "je", "auto"))}
    mx = {k: float(np.mean([r[i]["max"] for r in rows])) for i, k in enumerate(("geo", "je", "auto"))}
    worst = float(np.max([r[1]["max"] for r in rows]))
    z = np.array(z)
    goals = Goals()
    print(f"\ncalibration configurations: {args.design}")
    print(f"{args.seeds} seeds of realistic joints, validation error against the truth (means over seeds):")
    print(
        f"  geometric-only {mean['geo'] * 1000:.1f} um mean, max {mx['geo'] * 1000:.1f} um "
        f"(the paper's real HA-06: 129 um mean)"
    )
    print(
        f"  joint-error-aware {mean['je'] * 1000:.1f} um mean, max {mx['je'] * 1000:.1f} um "
        f"(worst seed's max {worst * 1000:.1f} um); x{mean['geo'] / mean['je']:.1f} lower mean than geometric"
    )
    print(f"  auto {mean['auto'] * 1000:.1f} um mean; chose {dict(chosen)}")
    if oracle:
        om, ox = float(np.mean([o["mean"] for o in oracle])), float(np.mean([o["max"] for o in oracle]))
        print(
            f"  oracle (not an estimator: the same identification given the truth's own orders) {om * 1000:.1f} um "
            f"mean, max {ox * 1000:.1f} um; joint-error-aware / oracle x{mean['je'] / om:.2f} (mean)"
        )
    print(
        "  harmonic pairs chosen per joint (total over seeds): "
        + ", ".join(f"joint {k}: {v}" for k, v in sorted(harm.items()))
    )
    print(goals.check("joint-errors validation mean, mm", mean["je"], "<= 0.015", mean["je"] <= 0.015))
    print(goals.check("joint-errors validation max, mm", mx["je"], "<= 0.04", mx["je"] <= 0.04))
    print(goals.check("z-score std of the transmission-error terms", float(z.std()), "0.9-1.1", 0.9 <= z.std() <= 1.1))
    print(f"  z-scores: {len(z)}, {np.mean(np.abs(z) < 1.96):.1%} within 1.96 sigma, mean {z.mean():+.2f}")
    if ideal:
        ig = float(np.mean([r[0]["mean"] for r in ideal]))
        ij = float(np.mean([r[1]["mean"] for r in ideal]))
        ia = float(np.mean([r[2]["mean"] for r in ideal]))
        print(
            f"\n{len(ideal)} seeds of ideal joints: geometric {ig * 1000:.2f} um, joint-errors {ij * 1000:.2f} um, "
            f"auto {ia * 1000:.2f} um (chose {dict(Counter(r[2]['chosen'] for r in ideal))})"
        )
        print(goals.check("auto / geometric on ideal joints, mean", ia / ig, "<= 1.05", ia <= 1.05 * ig))
    print(
        f"  time per case: arc fits of the 56 + 56 sweeps {np.median(t_fit):.2f} s; identification with the "
        f"statistics: geometric {np.median(t_geo):.2f} s, joint-errors {np.median(t_je):.2f} s "
        f"(x{np.median(t_je) / np.median(t_geo):.1f}), auto {np.median(t_auto):.2f} s"
    )
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
