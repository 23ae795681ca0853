"""``arcpose export`` and ``arcpose check`` (the use cases are :mod:`service.app.reports` and
:mod:`service.app.drift`).

- ``arcpose export MODEL.json --to urdf|ur-kinematics|dh-csv|joint-correction|accuracy-map``:
  the calibrated model in another program's format. ``--report`` (an ``arcpose.report/1``)
  supplies nominal values, sigmas and the parameter covariance.
- ``arcpose check MODEL.json``: a drift check, on the simulated cell by default or on the devices
  of ``--config``; exit status 0 (``still-good``) and 3 (``recalibrate``) say the verdict to a
  scheduler.

Interface units: mm and degrees.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from metrology.errors import InputError
from service.app.choices import DEFAULT_THRESHOLD_MM, FORMATS
from service.errors import FileInputError, UsageError

if TYPE_CHECKING:
    from metrology.robot import RobotModel
    from metrology.uncertainty import ParameterCovariance

EXIT_RECALIBRATE = 3


def _sim_cell(args: argparse.Namespace, model: RobotModel):
    from metrology.robot import builtin_models
    from service.cli.demo import parse_noise
    from sim.cell import make_sim_cell

    robot = args.robot or (model.name if model.name in builtin_models() else None)
    if robot is None:
        raise UsageError(f"model {model.name!r} is not a built-in robot: give --robot for the simulated cell")
    noise = parse_noise(args.noise) if args.noise else (0.005, 0.0025)
    joints = "ideal" if getattr(args, "ideal_joints", False) else "realistic"
    cell = make_sim_cell(robot, seed=args.seed, noise_mm=noise, connected=True, joint_errors=joints)
    if args.drift:
        cell = make_sim_cell(
            robot,
            seed=args.seed,
            noise_mm=noise,
            connected=True,
            true_model=drifted(cell.robot.true_model, args.drift),
            joint_errors=joints,
        )
    return cell


def drifted(model: RobotModel, text: str) -> RobotModel:
    """``model`` with parameters moved: ``"a2=0.5,theta3=0.01"`` (mm or degrees)."""
    from metrology.robot import parameter_is_angle, parameter_names

    names = parameter_names(model.n_joints)
    ang = parameter_is_angle(model.n_joints)
    p = model.vector().copy()
    for item in text.split(","):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in names[6:]:
            raise UsageError(f"--drift: {name!r} is not a link or tool parameter")
        try:
            v = float(value)
        except ValueError:
            raise UsageError(f"--drift: {item!r} must be NAME=VALUE") from None
        k = names.index(name)
        p[k] += math.radians(v) if ang[k] else v
    return model.with_vector(p)


async def _check_async(args: argparse.Namespace, model: RobotModel, cov: ParameterCovariance | None) -> dict:
    from metrology import planning
    from service.app.drift import check_configurations, run_check, tracker_in_base_mm
    from service.cli.demo import parse_sweep

    try:
        points, step = parse_sweep(args.sweep)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    spec = planning.SweepSpec(points, math.radians(step))
    if args.config:
        from service.runner.devices import build_cell
        from service.settings import load_settings

        settings = load_settings(args.config)
        cell = build_cell(settings)
        await cell.connect(settings.device_timeout_s)
        robot, tracker, sleep, name = cell.robot, cell.tracker, cell.sleep, settings.cell
        at = cell.tracker_at_mm or tracker_in_base_mm(model)
        closer = cell
    else:
        sim = _sim_cell(args, model)
        robot, tracker, sleep, name = sim.robot, sim.tracker, sim.clock.spend, f"sim-{args.seed}"
        at = sim.tracker_position_mm()
        closer = sim
    try:
        configs = check_configurations(model, args.configs, spec, at, seed=args.plan_seed, pool=args.pool)
        doc = await run_check(model, robot, tracker, configs, points, step, args.threshold_mm, cov, sleep=sleep)
    finally:
        await closer.close(5.0)
    doc["cell"] = name
    return doc


def cmd_check(args: argparse.Namespace) -> int:
    import asyncio

    from service import formats
    from service.app.reports import report_covariance

    model = formats.robot_from_arg(args.model)
    report = formats.read_json(args.report) if args.report else None
    try:
        cov = report_covariance(report, model.n_joints)
    except InputError as exc:
        raise FileInputError(args.report, exc.where, exc.message) from None
    if not (args.threshold_mm > 0 and math.isfinite(args.threshold_mm)):
        raise UsageError("--threshold-mm must be a positive number of mm")
    if args.configs < 3:
        raise UsageError("--configs must be at least 3")
    try:
        doc = asyncio.run(_check_async(args, model, cov))
    except (RuntimeError, ValueError, InputError) as exc:
        raise UsageError(str(exc).splitlines()[0]) from None
    s = doc["summary"]
    print(
        f"arcpose check: {model.name} on {doc['cell']}, {s['n']} poses: "
        f"position error {1000 * s['position_mm']['rms']:.1f} um RMS, "
        f"{1000 * s['position_mm']['max']:.1f} um max (base registered again; stored base: "
        f"{1000 * s['stored_base_position_mm']['max']:.1f} um max, moved {s['base_shift_mm']:.3f} mm); "
        f"{s['inside_bound']}/{s['n']} inside the predicted 95 % bound ({s['bound_includes']})"
    )
    print(f"verdict: {doc['verdict']} (threshold {1000 * args.threshold_mm:.0f} um)")
    if args.output:
        formats.write_json(args.output, doc)
        print(f"wrote {args.output}")
    return 0 if doc["verdict"] == "still-good" else EXIT_RECALIBRATE


def cmd_export(args: argparse.Namespace) -> int:
    from service import formats
    from service.app.reports import accuracy_map_png, export_text
    from service.formats import load

    model = formats.robot_from_arg(args.model)
    report = formats.read_json(args.report) if args.report else None
    joints = None
    if args.points:
        from metrology.robot import check_joints

        joints = load(args.points, formats.joints_from_dict)
        try:
            check_joints(model, joints, "joints_deg")
        except InputError as exc:
            raise FileInputError(args.points, exc.where, exc.message) from None
    nominal = formats.robot_from_arg(args.nominal) if args.nominal else None
    if args.grid < 1 or args.grid > 8:
        raise UsageError("--grid must be 1..8 values per joint")
    try:
        text, _ = export_text(model, args.to, report, nominal, joints, args.grid, args.frame, source=str(args.model))
    except InputError as exc:
        path = args.report if exc.where.startswith(("parameters", "covariance")) and args.report else args.model
        raise FileInputError(path, exc.where, exc.message) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.to in ("urdf", "ur-kinematics") and model.joint_errors is not None:
        print(
            f"arcpose export: note: {args.to} cannot hold the joint-error maps; wrote the geometry only "
            "(the joint-correction export includes them)",
            file=sys.stderr,
        )
    if args.output:
        formats.write_text(args.output, text)
        if args.to == "accuracy-map":
            accuracy_map_png(json.loads(text), Path(args.output).with_suffix(".png"))
        print(f"wrote {args.output} ({args.to})")
    else:
        sys.stdout.write(text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``export`` and ``check`` to the ``arcpose`` command's subparsers."""
    e = sub.add_parser("export", help="the calibrated model as URDF, UR kinematics YAML, a DH table or joint offsets")
    e.add_argument("model", help="arcpose.robot/1 file (or a built-in robot name)")
    e.add_argument("--to", required=True, choices=FORMATS, help="output format")
    e.add_argument("-o", "--output", help="file to write (default: standard output)")
    e.add_argument("--report", help="arcpose.report/1 of the calibration: nominal, sigma, covariance")
    e.add_argument("--points", help="joint-correction: configurations (arcpose.joints/1) instead of a grid")
    e.add_argument("--grid", type=int, default=4, help="joint-correction: grid values per joint (default 4)")
    e.add_argument("--nominal", help="joint-correction: the nominal model (default: the built-in of the same name)")
    e.add_argument(
        "--frame",
        choices=("fitted", "base"),
        default="fitted",
        help="joint-correction: nominal targets in the best-fit frame (default) or the calibrated base frame",
    )
    e.set_defaults(func=cmd_export)

    c = sub.add_parser("check", help="drift check: measure a few sensitive poses against a stored calibration")
    c.add_argument("model", help="the stored calibration (arcpose.robot/1)")
    c.add_argument("--report", help="its arcpose.report/1, for the predicted bound (parameter covariance)")
    c.add_argument("--config", help="cell config (TOML) of real devices; default: the simulated cell")
    c.add_argument("--robot", help="simulated cell: built-in robot (default: the model's name)")
    c.add_argument("--seed", type=int, default=0, help="simulated cell: seed (default 0)")
    c.add_argument("--noise", help="simulated cell: tracker noise MM or MM+MM_PER_M")
    c.add_argument("--drift", help="simulated cell: move true parameters, e.g. a2=0.5,theta3=0.01 (mm, deg)")
    c.add_argument("--ideal-joints", action="store_true", help="simulated cell: ideal joints (default: realistic)")
    c.add_argument("--configs", type=int, default=8, help="configurations to measure (default 8)")
    c.add_argument("--pool", type=int, default=300, help="feasible candidates to choose from (default 300)")
    c.add_argument("--plan-seed", type=int, default=0, help="seed of the candidate pool")
    c.add_argument("--sweep", default="6x20", help="points x step in deg (default 6x20)")
    c.add_argument(
        "--threshold-mm",
        type=float,
        default=DEFAULT_THRESHOLD_MM,
        help=f"largest position error still good, mm (default {DEFAULT_THRESHOLD_MM})",
    )
    c.add_argument("-o", "--output", help="write the result (arcpose.check/1)")
    c.set_defaults(func=cmd_check)
