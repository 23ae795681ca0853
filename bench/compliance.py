"""Joint compliance under gravity (issue 9): geometric-only against compliance-aware on the same
simulated HA-06 data (compliance moving the tool 0.2-0.7 mm, 0.001 deg encoder noise, 5 um + 2.5 um/m
tracker noise 2-3 m away, 56 + 56 configurations, 6 x 20 deg), over seeds.

Baselines: the rigid floor (the same robot and noise with compliance off, calibrated geometrically)
and the geometric-only calibration of the compliant robot. Also: honesty of the identified c_i
(z-scores), a catalogue 30 % off, the mass-free form, auto on rigid data, and calibration time.

    .venv/bin/python bench/compliance.py [--seeds 20] [--check]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from _common import Goals

from studies import compliance_case


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    seeds = range(100, 100 + args.seeds)
    rows, z = [], []
    t_geo, t_comp = [], []
    for s in seeds:
        case = compliance_case(s, models=("geometric", "compliant"))
        t_geo.append(case["geometric"]["seconds"])
        t_comp.append(case["compliant"]["seconds"])
        rigid = compliance_case(s, compliant=False, models=("geometric", "auto"))
        off = compliance_case(s, catalogue_error=0.3, models=("compliant",))
        z += list((case["compliant"]["c"] - np.array(list(case["true_c"].values()))) / case["compliant"]["sigma"])
        rows.append((case["geometric"], case["compliant"], rigid["geometric"], rigid["auto"], off["compliant"]))
        g, c, f = case["geometric"], case["compliant"], rigid["geometric"]
        print(
            f"seed {s}: geometric {g['mean'] * 1000:6.1f} um (max {g['max'] * 1000:6.1f}), compliant "
            f"{c['mean'] * 1000:5.2f} um (max {c['max'] * 1000:5.2f}), rigid floor {f['mean'] * 1000:5.2f} um"
        )
    lumped = [compliance_case(s, form="lumped", models=("compliant",))["compliant"] for s in list(seeds)[:5]]
    mean = {k: np.mean([r[i]["mean"] for r in rows]) for i, k in enumerate(("geo", "comp", "floor", "auto", "off"))}
    mx = {k: np.mean([r[i]["max"] for r in rows]) for i, k in enumerate(("geo", "comp", "floor", "auto", "off"))}
    z = np.array(z)
    goals = Goals()
    print(f"\n{args.seeds} seeds, validation error against the truth (means over seeds):")
    print(
        f"  geometric-only {mean['geo'] * 1000:.1f} um mean (the paper's real HA-06: 129 um), "
        f"max {mx['geo'] * 1000:.1f} um"
    )
    print(
        f"  compliance-aware {mean['comp'] * 1000:.2f} um, max {mx['comp'] * 1000:.2f} um; "
        f"rigid floor {mean['floor'] * 1000:.2f} um"
    )
    print(
        goals.check(
            "compliant / rigid floor, mean",
            mean["comp"] / mean["floor"],
            "<= 1.25",
            mean["comp"] <= 1.25 * mean["floor"],
        )
    )
    print(
        goals.check("geometric / compliant, mean", mean["geo"] / mean["comp"], ">= 5", mean["geo"] >= 5 * mean["comp"])
    )
    print(goals.check("geometric / compliant, max", mx["geo"] / mx["comp"], ">= 4", mx["geo"] >= 4 * mx["comp"]))
    print(goals.check("z-score std of c_i", float(z.std()), "0.9-1.1", 0.9 <= z.std() <= 1.1))
    print(f"  z-scores: {len(z)}, {np.mean(np.abs(z) < 1.96):.1%} within 1.96 sigma")
    print(
        goals.check(
            "auto / geometric on rigid data",
            mean["auto"] / mean["floor"],
            "<= 1.05",
            mean["auto"] <= 1.05 * mean["floor"],
        )
    )
    print(
        goals.check(
            "catalogue 30 % off / exact catalogue",
            mean["off"] / mean["comp"],
            "<= 1.25",
            mean["off"] <= 1.25 * mean["comp"],
        )
    )
    lm = np.mean([r["mean"] for r in lumped])
    print(f"  mass-free form (5 seeds): {lm * 1000:.2f} um mean, x{lm / mean['floor']:.2f} the rigid floor")
    print(
        f"  calibration time, geometric {np.median(t_geo):.2f} s, compliant {np.median(t_comp):.2f} s per case "
        f"(x{np.median(t_comp) / np.median(t_geo):.2f}), 56 + 56 sweeps, fits and statistics included"
    )
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
