"""The ``arcpose`` command line: offline ``fit``, ``calibrate`` and ``predict`` from files.

Bad input exits with status 2 and one line naming the file, the sweep or point and the field;
nothing is written then. Every output is computed first and written atomically afterwards.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from metrology.errors import InputError
from metrology.options import DEFAULT_FIT, DEFAULT_MODE, FIT_METHODS, MODELS
from service.errors import FileInputError, UsageError

EXIT_INPUT = 2
EXAMPLES = Path(__file__).parent.parent / "examples"


def _sweeps(path: str) -> tuple[str | None, list]:
    from service import formats
    from service.formats import load

    return load(path, formats.sweeps_from_dict)


def _in_file(path: str, fn, *args):
    """Run ``fn`` and attribute any InputError to ``path``."""
    try:
        return fn(*args)
    except InputError as exc:
        raise FileInputError(path, exc.where, exc.message) from None


def _emit(obj: Any, out: str | None) -> None:
    from service import formats

    if out:
        formats.write_json(out, obj)
    else:
        json.dump(obj, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")


def cmd_fit(args: argparse.Namespace) -> int:
    from metrology.calibration import fit_sweeps
    from service import formats

    _, sweeps = _sweeps(args.sweeps)
    model = formats.robot_from_arg(args.robot) if args.robot else None
    fits = _in_file(args.sweeps, fit_sweeps, sweeps, args.method, args.sigma, None, "sweeps", model)
    for warning in fits.warnings:
        print(f"warning: {args.sweeps}: {warning}", file=sys.stderr)
    _emit(formats.poses_to_dict(fits, args.sigma), args.output)
    if args.output:
        print(
            f"fitted {len(fits.ids)} sweeps ({args.method}); pooled point noise "
            f"{fits.pooled_sigma() * 1000:.2f} um; wrote {args.output}"
        )
    return 0


def _joint_list(text: str) -> tuple[int, ...]:
    try:
        joints = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--compliant-joints must be joint numbers like 2,3,5, got {text!r}") from None
    return joints


def cmd_calibrate(args: argparse.Namespace) -> int:
    from metrology.calibration import calibrate, compliance_terms
    from service import formats, tables

    model = formats.robot_from_arg(args.robot)
    _, sweeps = _sweeps(args.sweeps)
    validation = _sweeps(args.validate)[1] if args.validate else None
    terms = None
    if "compliant" in args.model or args.model == "auto":
        try:
            terms = compliance_terms(
                model.with_compliance(None), _joint_list(args.compliant_joints), args.compliance_form
            )
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        cal = calibrate(
            model,
            sweeps,
            validation,
            mode=args.mode,
            sigma=args.sigma,
            joint_sigma=math.radians(args.joint_noise),
            model=args.model,
            compliance=terms,
        )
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
        f"{cal.model_kind} model: {len(res.names)} identifiable parameters, condition number "
        f"{res.condition_number:.1f}, reduced chi-square {res.chi2_reduced:.3f}, {res.iterations} iterations"
    )
    sel = cal.selection
    if sel.get("requested") == "auto":
        e = {k: float("nan") if v is None else v for k, v in sel["mean_error_mm"].items()}
        print(
            f"model selection ({sel['by']}): "
            + ", ".join(f"{k} {v:.4f} mm" for k, v in e.items())
            + f" -> {sel['chosen']}"
        )
    if "joint_error_orders" in sel:
        h = sel["joint_error_orders"]["harmonics"]
        print(
            "joint-error harmonics (chosen on held-out sweeps): "
            + ("; ".join(f"joint {j}: {', '.join(map(str, v))}" for j, v in h.items()) or "none supported by the data")
        )
    print("dropped: " + "; ".join(f"{d.name} ({d.reason})" for d in res.dropped))
    print()
    print(tables.statistics_table(cal.statistics))
    if args.verbose:
        print()
        print(tables.parameter_table(report))
    if args.output:
        formats.write_json(args.output, formats.calibrated_model_dict(cal))
        print(f"\nwrote calibrated model {args.output}")
    if args.report:
        formats.write_json(args.report, report)
        print(f"wrote report {args.report}")
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from metrology.robot import check_joints
    from service import formats
    from service.app import reports
    from service.formats import load

    model = formats.robot_from_arg(args.model)
    q = load(args.joints, formats.joints_from_dict)
    _in_file(args.joints, check_joints, model, q, "joints_deg")
    if not args.uncertainty:
        _emit(formats.predicted_poses_to_dict(model, q), args.output)
        return 0
    if not args.report:
        raise UsageError("--uncertainty needs --report REPORT.json (the calibration's parameter covariance)")
    report = formats.read_json(args.report)
    try:
        cov = reports.report_covariance(report, model.n_joints)
    except InputError as exc:
        raise FileInputError(args.report, exc.where, exc.message) from None
    if cov is None:
        raise FileInputError(args.report, "covariance", "missing field: the report carries no parameter covariance")
    _emit(reports.predicted_poses_with_uncertainty(model, cov, q, level=args.level), args.output)
    return 0


def _tracker_at(text: str) -> tuple[float, float, float]:
    import numpy as np

    try:
        xyz = tuple(float(v) for v in text.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3 or not all(np.isfinite(xyz)):
        raise UsageError(f"--tracker-at must be X,Y,Z in mm (robot base frame), got {text!r}")
    return xyz  # type: ignore[return-value]


def cmd_plan(args: argparse.Namespace) -> int:
    from service import formats
    from service.cli.demo import parse_sweep
    from service.sequencer.plan import AutoPlan, SweepPlan, auto_configurations

    model = formats.robot_from_arg(args.robot)
    try:
        points, step = parse_sweep(args.sweep)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    at = _tracker_at(args.tracker_at)
    auto = AutoPlan(
        count=args.count,
        validation_count=0,
        pool=max(args.pool, args.count),
        index=args.index,
        seed=args.seed,
        tracker_at_mm=at,
        half_angle_deg=args.half_angle,
    )
    try:
        configs, _, rep = auto_configurations(
            model, auto, SweepPlan(points=points, step_deg=step).spec(), at, None, args.speed
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    formats.write_json(args.output, formats.joints_to_dict(configs))
    print(
        f"planned {len(configs)} configurations for {model.name}, sweeps of {points} x {step:g} deg, tracker at {at} mm"
    )
    print(
        f"observability {rep['index']}: {rep['index_planned']:.4f} planned vs "
        f"{rep['index_random_mean']:.4f} for random sets (x{rep['index_planned'] / rep['index_random_mean']:.2f})"
    )
    print(
        f"motion time: {rep['motion_time_planned_s']:.0f} s planned order vs "
        f"{rep['motion_time_random_order_mean_s']:.0f} s random order at {args.speed:g} deg/s"
    )
    print(f"wrote {args.output}")
    return 0


def cmd_example(args: argparse.Namespace) -> int:
    from service import formats

    out = Path(args.out)
    for src in sorted(EXAMPLES.glob("*.json")):
        formats.write_json(out / src.name, json.loads(src.read_text(encoding="utf-8")))
        print(f"wrote {out / src.name}")
    print(f"try: arcpose calibrate {out / 'ha06_sweeps.json'} --robot ha06 --validate {out / 'ha06_validation.json'}")
    return 0


def register_files(sub: argparse._SubParsersAction) -> None:
    """Add ``fit``, ``calibrate`` and ``predict`` (offline, from files)."""
    f = sub.add_parser("fit", help="fit {E} poses to sweeps (arcpose.sweeps/1 -> arcpose.poses/1)")
    f.add_argument("sweeps", help="sweeps file")
    f.add_argument("-o", "--output", help="poses file to write (default: standard output)")
    f.add_argument(
        "--method",
        choices=FIT_METHODS,
        default=DEFAULT_FIT,
        help="arc-fit estimator: joint (default; estimates the last joint's angle errors from all sweeps), "
        "ml (known angles: read-back angles exact), free (free-angle circle), paper (the seed paper's)",
    )
    f.add_argument("--sigma", type=float, help="point noise per axis in mm (default: from residuals)")
    f.add_argument(
        "--robot",
        help="built-in robot name or arcpose.robot/1 file: the joint fit then also models the held joints' "
        "non-repeatable errors (an honest pose covariance on real joints; calibrate's own fit does not)",
    )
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
    c.add_argument(
        "--joint-noise",
        type=float,
        default=0.0,
        metavar="DEG",
        help="read-back noise of the joint angles, deg (default 0); weighs the points for it",
    )
    c.add_argument(
        "--model",
        choices=MODELS,
        default="auto",
        help="geometric; compliant (plus joint compliance under gravity); joint-errors (plus each joint's "
        "transmission error, harmonics chosen on held-out sweeps); compliant+joint-errors (both); or auto "
        "(default): a richer model only if it predicts held-out poses at least 5%% better",
    )
    c.add_argument("--compliant-joints", default="2,3,5", help="compliant joints, 1-based (default 2,3,5)")
    c.add_argument(
        "--compliance-form",
        choices=("catalogue", "lumped"),
        help="catalogue (masses from the model file; default when it has them) or lumped (mass-free)",
    )
    c.add_argument("-v", "--verbose", action="store_true", help="also print every parameter")
    c.set_defaults(func=cmd_calibrate)

    r = sub.add_parser("predict", help="poses of {E} in {S} from a model at given joints")
    r.add_argument("model", help="built-in robot name or arcpose.robot/1 file")
    r.add_argument("joints", help="joints file (arcpose.joints/1)")
    r.add_argument("-o", "--output", help="poses file to write (default: standard output)")
    r.add_argument(
        "--uncertainty", action="store_true", help="add each pose's predicted 1-sigma and bound (needs --report)"
    )
    r.add_argument("--report", help="the calibration's report (arcpose.report/1), for its parameter covariance")
    r.add_argument("--level", type=float, default=0.95, help="confidence of the bound (default 0.95)")
    r.set_defaults(func=cmd_predict)


def register_plan(sub: argparse._SubParsersAction) -> None:
    """Add ``plan``."""
    pl = sub.add_parser("plan", help="plan calibration configurations for a real cell (arcpose.joints/1)")
    pl.add_argument("--robot", required=True, help="built-in robot name or arcpose.robot/1 file")
    pl.add_argument("--count", type=int, default=56, help="configurations to plan (default 56)")
    pl.add_argument("--tracker-at", required=True, help="tracker position X,Y,Z in the robot base frame, mm")
    pl.add_argument("-o", "--output", required=True, help="joints file to write")
    pl.add_argument("--sweep", default="6x20", help="points x step in deg (default 6x20)")
    pl.add_argument(
        "--index",
        choices=("O1", "O3", "O4", "I", "spread"),
        default="O1",
        help="selection criterion: observability index O1 (default), O3, O4, I (I-optimal: the "
        "mean predicted position variance over the workspace), or spread (each joint's angles cover its "
        "range evenly, for the joint-error model)",
    )
    pl.add_argument("--pool", type=int, default=600, help="random candidates to choose from (default 600)")
    pl.add_argument("--half-angle", type=float, default=30.0, help="reflector acceptance half-angle, deg")
    pl.add_argument("--speed", type=float, default=30.0, help="joint speed for the motion-time order, deg/s")
    pl.add_argument("--seed", type=int, default=0, help="seed of the candidate pool")
    pl.set_defaults(func=cmd_plan)


def register_example(sub: argparse._SubParsersAction) -> None:
    """Add ``example``."""
    e = sub.add_parser("example", help="write the shipped example files (simulated HA-06 sweeps)")
    e.add_argument("-o", "--out", default="arcpose-example", help="folder to write (default arcpose-example)")
    e.set_defaults(func=cmd_example)
