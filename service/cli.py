"""The ``arcpose`` command line: offline ``fit``, ``calibrate`` and ``predict`` from files.

Bad input exits with status 2 and one line naming the file, the sweep or point and the field;
nothing is written then. Every output is computed first and written atomically afterwards.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from metrology.calibration import DEFAULT_MODE, calibrate, fit_sweeps
from metrology.errors import InputError
from metrology.robot import check_joints
from service import formats
from service.formats import FileInputError, load

EXIT_INPUT = 2
EXAMPLES = Path(__file__).parent / "examples"


class UsageError(Exception):
    """A command-line problem that is not a file's fault."""


def _sweeps(path: str) -> tuple[str | None, list]:
    return load(path, formats.sweeps_from_dict)


def _in_file(path: str, fn, *args):
    """Run ``fn`` and attribute any InputError to ``path``."""
    try:
        return fn(*args)
    except InputError as exc:
        raise FileInputError(path, exc.where, exc.message) from None


def _emit(obj: Any, out: str | None) -> None:
    if out:
        formats.write_json(out, obj)
    else:
        json.dump(obj, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")


def cmd_fit(args: argparse.Namespace) -> int:
    _, sweeps = _sweeps(args.sweeps)
    fits = _in_file(args.sweeps, fit_sweeps, sweeps, args.method, args.sigma)
    _emit(formats.poses_to_dict(fits, args.sigma), args.output)
    if args.output:
        print(
            f"fitted {len(fits.ids)} sweeps ({args.method}); pooled point noise "
            f"{fits.pooled_sigma() * 1000:.2f} um; wrote {args.output}"
        )
    return 0


def _stats_table(stats: dict[str, Any]) -> str:
    sets = [k for k in ("calibration", "validation") if k in stats]
    head = "".join(f"{k + ' (n=' + str(stats[k]['before']['n']) + ')':>26}" for k in sets)
    sub = "".join(f"{'before':>13}{'after':>13}" for _ in sets)
    rows = [f"{'':24}{head}", f"{'':24}{sub}"]

    def line(label: str, get) -> str:
        cells = "".join(f"{get(stats[k]['before']):13.5f}{get(stats[k]['after']):13.5f}" for k in sets)
        return f"{label:24}{cells}"

    for q in ("mean", "std", "max"):
        rows.append(line(f"position {q} [mm]", lambda s, q=q: s["position_mm"][q]))
    for ax in "xyz":
        for q in ("mean", "std", "max"):
            rows.append(line(f"euler {ax} {q} [deg]", lambda s, ax=ax, q=q: s["euler_deg"][ax][q]))
    for q in ("mean", "max"):
        rows.append(line(f"angle {q} [deg]", lambda s, q=q: s["angle_deg"][q]))
    return "\n".join(rows)


def _param_table(report: dict[str, Any]) -> str:
    rows = [f"{'parameter':14}{'unit':>5}{'nominal':>14}{'calibrated':>14}{'change':>12}{'sigma':>11}"]
    for p in report["parameters"]:
        rows.append(
            f"{p['name']:14}{p['unit']:>5}{p['nominal']:14.5f}{p['calibrated']:14.5f}"
            f"{p['calibrated'] - p['nominal']:+12.5f}{p['sigma']:11.5f}"
        )
    return "\n".join(rows)


def cmd_calibrate(args: argparse.Namespace) -> int:
    model = formats.robot_from_arg(args.robot)
    _, sweeps = _sweeps(args.sweeps)
    validation = _sweeps(args.validate)[1] if args.validate else None
    try:
        cal = calibrate(model, sweeps, validation, mode=args.mode, sigma=args.sigma)
    except InputError as exc:
        path = args.validate if exc.where.startswith("validation") else args.sweeps
        where = exc.where.replace("validation", "sweeps", 1)
        raise FileInputError(path, where, exc.message) from None
    report = formats.report_dict(cal)
    res = cal.identification
    print(
        f"arcpose calibrate: robot {model.name}, {len(sweeps)} sweeps"
        + (f" + {len(validation)} validation" if validation else "")
        + f", identification from {cal.mode}, point noise {cal.sigma_mm * 1000:.2f} um"
    )
    print(
        f"{len(res.names)} identifiable parameters, condition number {res.condition_number:.1f}, "
        f"reduced chi-square {res.chi2_reduced:.3f}, {res.iterations} iterations"
    )
    print("dropped: " + "; ".join(f"{d.name} ({d.reason})" for d in res.dropped))
    print()
    print(_stats_table(cal.statistics))
    if args.verbose:
        print()
        print(_param_table(report))
    if args.output:
        formats.write_json(args.output, formats.calibrated_model_dict(cal))
        print(f"\nwrote calibrated model {args.output}")
    if args.report:
        formats.write_json(args.report, report)
        print(f"wrote report {args.report}")
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    model = formats.robot_from_arg(args.model)
    q = load(args.joints, formats.joints_from_dict)
    _in_file(args.joints, check_joints, model, q, "joints_deg")
    _emit(formats.predicted_poses_to_dict(model, q), args.output)
    return 0


def cmd_example(args: argparse.Namespace) -> int:
    out = Path(args.out)
    for src in sorted(EXAMPLES.glob("*.json")):
        formats.write_json(out / src.name, json.loads(src.read_text(encoding="utf-8")))
        print(f"wrote {out / src.name}")
    print(
        f"try: arcpose calibrate {out / 'ha06_sweeps.json'} --robot ha06 "
        f"--validate {out / 'ha06_validation.json'}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="arcpose", description="Full-pose robot calibration (circle-point method)."
    )
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit {E} poses to sweeps (arcpose.sweeps/1 -> arcpose.poses/1)")
    f.add_argument("sweeps", help="sweeps file")
    f.add_argument("-o", "--output", help="poses file to write (default: standard output)")
    f.add_argument("--method", choices=("ml", "paper"), default="ml", help="arc-fit estimator (default ml)")
    f.add_argument("--sigma", type=float, help="point noise per axis in mm (default: from residuals)")
    f.set_defaults(func=cmd_fit)

    c = sub.add_parser("calibrate", help="identify a robot's kinematic parameters from sweeps")
    c.add_argument("sweeps", help="calibration sweeps file")
    c.add_argument("--robot", required=True, help="built-in robot name or arcpose.robot/1 file")
    c.add_argument("-o", "--output", help="write the calibrated model (arcpose.robot/1)")
    c.add_argument("--report", help="write the report (arcpose.report/1)")
    c.add_argument("--validate", help="validation sweeps file (poses not used for fitting)")
    c.add_argument(
        "--mode",
        choices=("points", "poses"),
        default=DEFAULT_MODE,
        help=f"identify from raw points or from fitted poses (default {DEFAULT_MODE})",
    )
    c.add_argument("--sigma", type=float, help="point noise per axis in mm (default: pooled from residuals)")
    c.add_argument("-v", "--verbose", action="store_true", help="also print every parameter")
    c.set_defaults(func=cmd_calibrate)

    r = sub.add_parser("predict", help="poses of {E} in {S} from a model at given joints")
    r.add_argument("model", help="built-in robot name or arcpose.robot/1 file")
    r.add_argument("joints", help="joints file (arcpose.joints/1)")
    r.add_argument("-o", "--output", help="poses file to write (default: standard output)")
    r.set_defaults(func=cmd_predict)

    e = sub.add_parser("example", help="write the shipped example files (simulated HA-06 sweeps)")
    e.add_argument("-o", "--out", default="arcpose-example", help="folder to write (default arcpose-example)")
    e.set_defaults(func=cmd_example)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "sigma", None) is not None and not (np.isfinite(args.sigma) and args.sigma > 0):
        print("arcpose: error: --sigma must be a positive number of mm", file=sys.stderr)
        return EXIT_INPUT
    try:
        return args.func(args)
    except FileInputError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except UsageError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
