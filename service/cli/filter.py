"""``arcpose filter MODEL.json PROGRAM``: rewrite an offline program's targets for the calibrated robot.

    arcpose filter MODEL.json PROGRAM [-o OUT] [--report REPORT.json] [--controller-model M]
        [--tcp X,Y,Z,ROLL,PITCH,YAW] [--frame [NAME=]X,Y,Z,ROLL,PITCH,YAW]
        [--tracker-frame [NAME=]X,Y,Z,ROLL,PITCH,YAW] [--start-joints-deg A,B,..]
        [--config-dat $config.dat]
        [--to cartesian|joints] [--skip-computed] [--skip-unreachable] [--joint-targets keep|nominal]

PROGRAM: ``.json`` (arcpose.targets/1), ``.csv`` (target list), ``.script`` (URScript), ``.mod``/``.modx``/``.prg``
(ABB RAPID) or ``.src`` (KUKA KRL: its ``.dat`` and ``$config.dat`` are read from beside it, ``--config-dat``
names another; ``-o OUT.src`` writes ``OUT.dat`` beside). ``--tcp``,
``--frame`` (in the controller base) and ``--tracker-frame`` (measured in the calibration's {S}) are in mm and degrees
(roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll)). ``--controller-model``:
the kinematics the controller itself uses: a built-in name, an arcpose.robot/1 file, or (for Universal Robots,
whose controllers apply their own factory calibration) the robot's calibration in the layout of the
``ur-kinematics`` export (``.yaml``). Default: the nominal built-in of the model's name.

Exit status: 0 written; 1 refused (unreachable, joint limits, near a singularity, a branch the controller
would not keep, or targets computed at run time; nothing written, each listed with file:line); 2 bad input
(a malformed program: file:line:column and what was expected; a model without controller frames).

Wired into ``arcpose`` with ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from metrology.errors import InputError
from service.errors import FileInputError

if TYPE_CHECKING:
    import numpy as np

    from metrology.robot import RobotModel

EXIT_REFUSED = 1
EXIT_INPUT = 2
HELP = """Rewrite the targets of an offline-programmed robot program (generated from CAD or from the nominal
model) so that the controller, with its own kinematics, puts the tool where each target meant.

WARNING: do not filter taught programs. Targets taught on the robot are already right: the controller returns
to the joints it recorded, and filtering them would move the tool away from where it was taught."""


def _six(text: str, what: str) -> np.ndarray:
    import numpy as np

    from metrology.frames import rpy_matrix, transform

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(what, f"expected six comma-separated numbers, got {text!r}") from None
    if len(v) != 6 or not all(math.isfinite(x) for x in v):
        raise InputError(what, f"expected six finite numbers x,y,z (mm),roll,pitch,yaw (deg), got {text!r}")
    return transform(rpy_matrix(np.radians(v[3:])), v[:3])


def _registered(model: RobotModel, name: str, frame_s: np.ndarray) -> np.ndarray:
    """A user frame measured in {S} in the controller base of the calibrated model; printed, for the
    controller's own definition of the frame must hold the same value."""
    import numpy as np

    from metrology.filtering import registered_frame
    from metrology.frames import matrix_rpy

    f = registered_frame(model, frame_s)
    v = np.concatenate([f[:3, 3], np.degrees(matrix_rpy(f[:3, :3]))])
    print(
        f"--tracker-frame {name or '(the list frame)'}: in the controller base {','.join(f'{x:.4f}' for x in v)} "
        "(x,y,z mm, roll,pitch,yaw deg; the controller's frame must hold this value)",
        file=sys.stderr,
    )
    return f


def controller_model(arg: str | None, model: RobotModel) -> RobotModel:
    """The controller's kinematics: a UR calibration YAML, a model file or built-in name, or the nominal built-in
    of the calibrated model's name."""
    from metrology.robot import builtin_model, builtin_models
    from service.formats import robot_from_arg

    if arg is None:
        if model.name not in builtin_models():
            raise InputError(
                "--controller-model",
                f"model {model.name!r} is not a built-in robot: name the controller's kinematics (a built-in, an "
                "arcpose.robot/1 file or a UR calibration .yaml)",
            )
        return builtin_model(model.name)
    if arg.lower().endswith((".yaml", ".yml")):
        return ur_calibration(arg)
    return robot_from_arg(arg)


def ur_calibration(path: str) -> RobotModel:
    """A UR robot's own calibration (``kinematics:`` with shoulder .. wrist_3 x y z roll pitch yaw, m and rad)."""
    import numpy as np
    import yaml

    from metrology import export

    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileInputError(path, "", "no such file") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise FileInputError(path, "", f"cannot read a YAML calibration: {str(exc).splitlines()[0]}") from None
    try:
        fixed = export.ur_fixed_transforms(doc)
    except (KeyError, TypeError, ValueError) as exc:
        raise FileInputError(path, "kinematics", f"expected the ur-kinematics layout ({exc})") from None
    if not all(np.isfinite(f).all() for f in fixed):
        raise FileInputError(path, "kinematics", "numbers must be finite")
    try:
        return export.model_from_fixed_transforms(fixed, f"controller ({Path(path).name})")
    except ValueError as exc:
        raise FileInputError(path, "kinematics", str(exc)) from None


def cmd_filter(args: argparse.Namespace) -> int:
    import numpy as np

    from metrology.robot import model_from_dict
    from service.app import filtering
    from service.formats import load, write_json, write_text
    from service.programs import ProgramError

    try:
        model = load(args.model, model_from_dict)
        ctrl = controller_model(args.controller_model, model)
        frames = {}
        for f in args.frame or []:
            name, _, vals = f.rpartition("=")
            frames[name] = _six(vals, "--frame")
        for f in args.tracker_frame or []:
            name, _, vals = f.rpartition("=")
            if name in frames:
                raise InputError("--tracker-frame", f"frame {name!r} is given twice")
            frames[name] = _registered(model, name, _six(vals, "--tracker-frame"))
        start = None
        if args.start_joints_deg:
            start = np.radians([float(x) for x in args.start_joints_deg.split(",")])
            if len(start) != ctrl.n_joints or not np.isfinite(start).all():
                raise InputError("--start-joints-deg", f"expected {ctrl.n_joints} finite joint angles")
        opt = filtering.Options(
            to=args.to,
            tcp=_six(args.tcp, "--tcp") if args.tcp else None,
            frames=frames,
            start_joints=start,
            skip_computed=args.skip_computed,
            skip_unreachable=args.skip_unreachable,
            joint_targets=args.joint_targets,
        )
        if args.program.lower().endswith(".dat"):  # a KRL .dat: its .src holds the motions
            src = next(
                (
                    f
                    for f in Path(args.program).parent.glob("*")
                    if f.name.lower() == Path(args.program).stem.lower() + ".src"
                ),
                None,
            )
            if src is None:
                raise InputError(args.program, "a KRL .dat is filtered with its .src: give the .src as PROGRAM")
            args.program = str(src)
        text = _read_text(args.program)
        opt.companions = companions(args.program, args.config_dat)
        if opt.companions and not args.output:
            raise InputError("-o", "a KRL program is a .src with its .dat: give -o OUT.src (OUT.dat is written beside)")
        out = filtering.filter_program(model, ctrl, args.program, text, opt)
    except ProgramError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except InputError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    report = out.report()
    for r in out.rows:
        if "correction_mm" in r or r.get("status") == "refused":
            corr = f"{r['correction_mm']:8.3f} mm {r['correction_deg']:7.4f} deg" if "correction_mm" in r else " " * 24
            br = ",".join(f"{k[0]}{'+' if v > 0 else '-'}" for k, v in r.get("branch", {}).items())
            print(
                f"{args.program}:{r['line']}: {r['instruction']:8s} {r['label'][:24]:24s} {r['status']:9s} {corr} "
                f"its {r.get('iterations', 0):2d} {br} {r.get('reason', '')}".rstrip(),
                file=sys.stderr,
            )
        if r.get("configuration_changed"):
            c = r["configuration"]
            print(
                f"{args.program}:{r['line']}: {r['label']}: configuration data {c['given']} -> {c['reached']} "
                "(the corrected joints changed it; written)",
                file=sys.stderr,
            )
    for c in out.changes:
        print(f"changed: {c}", file=sys.stderr)
    for c in out.computed:
        print(f"{args.program}:{c['line']}: not filtered: {c['text']} ({c['reason']})", file=sys.stderr)
    if args.report:
        write_json(args.report, report)
    s = out.summary
    if out.text is None:
        for r in out.refused:
            print(f"refused: {r}", file=sys.stderr)
        print(f"arcpose: refused: {len(out.refused)} target(s) cannot be filtered; nothing written", file=sys.stderr)
        return EXIT_REFUSED
    written = [args.output] if args.output else []
    if args.output:
        outputs = _outputs(args.program, args.output, out.files or {args.program: out.text}, opt)
        for name, body in outputs.items():
            write_text(name, body, newline="")
        written = list(outputs)
    else:
        sys.stdout.write(out.text)
    print(
        f"filtered {s['filtered']} of {s['targets']} targets (mean correction {s['correction_mm_mean']:.3f} mm, "
        f"max {s['correction_mm_max']:.3f} mm); {s['unchanged']} unchanged, {s['joint_targets_kept']} joint "
        f"targets kept, {s['refused']} left out" + (f"; wrote {', '.join(written)}" if written else ""),
        file=sys.stderr,
    )
    return 0


def _read_text(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise FileInputError(path, "", "no such file") from None
    except UnicodeDecodeError:
        try:
            return Path(path).read_text(encoding="latin-1")  # KUKA and ABB tools often write Latin-1
        except OSError as exc:
            raise FileInputError(path, "", f"cannot read: {exc}") from None
    except OSError as exc:
        raise FileInputError(path, "", f"cannot read: {exc}") from None


def companions(program: str, config_dat: str | None = None) -> dict[str, str]:
    """The other files of a KRL ``.src``: its ``.dat`` (same name, any case) and ``$config.dat`` (beside it, or
    ``config_dat``), text by path; empty for other languages."""
    p = Path(program)
    if p.suffix.lower() != ".src":
        if config_dat:
            raise InputError("--config-dat", "only a KRL .src program reads $config.dat")
        return {}
    out: dict[str, str] = {}
    folder = p.parent if str(p.parent) else Path(".")
    names = {f.name.lower(): f for f in folder.iterdir()} if folder.is_dir() else {}
    dat = names.get(p.stem.lower() + ".dat")
    if dat is not None:
        out[str(dat)] = _read_text(str(dat))
    cfg = Path(config_dat) if config_dat else names.get("$config.dat")
    if cfg is not None:
        out[str(cfg)] = _read_text(str(cfg))
    return out


def _outputs(program: str, output: str, files: dict[str, str], opt) -> dict[str, str]:
    """Where each rewritten file goes: the program to ``output``, its ``.dat`` beside it with the same name,
    other changed files (``$config.dat``) under their own name beside it; never over an input file."""
    out_p, prog_p = Path(output), Path(program)
    result = {output: files[program]}
    for name, body in files.items():
        if name == program:
            continue
        src = Path(name)
        if src.stem.lower() == prog_p.stem.lower() and src.suffix.lower() == ".dat":
            target = out_p.with_suffix(src.suffix)
        elif body != opt.companions.get(name):
            target = out_p.parent / src.name
        else:
            continue
        if target.resolve() in {Path(n).resolve() for n in [program, *files]}:
            raise InputError("-o", f"writing {target} would overwrite an input file: choose another output name")
        result[str(target)] = body
    return result


def register(subparsers) -> None:
    """Add ``filter`` to an argparse sub-parser set."""
    f = subparsers.add_parser(
        "filter",
        help="rewrite an offline program's targets for the calibrated robot (not for taught programs)",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("model", help="calibrated model (arcpose.robot/1)")
    f.add_argument(
        "program",
        help="program: .json (arcpose.targets/1), .csv, .script (URScript), .mod/.modx/.prg (ABB RAPID) or .src "
        "(KUKA KRL, with its .dat and $config.dat beside it)",
    )
    f.add_argument("-o", "--output", help="filtered program to write (default: standard output)")
    f.add_argument("--report", help="write the per-target report (arcpose.filter_report/1)")
    f.add_argument(
        "--controller-model",
        help="the controller's own kinematics: built-in name, arcpose.robot/1 file, or a UR calibration .yaml "
        "(ur-kinematics layout; UR controllers apply their factory calibration). Default: the nominal built-in",
    )
    f.add_argument("--tcp", help="TCP in the flange, x,y,z mm and roll,pitch,yaw deg (replaces the program's)")
    f.add_argument(
        "--frame",
        action="append",
        help="user frame the targets are given in, [NAME=]x,y,z,roll,pitch,yaw (mm, deg); NAME for URScript "
        "pose_trans(NAME, ...) frames, RAPID work objects not declared in the module, KRL's BASE_DATA[n]; "
        "repeatable",
    )
    f.add_argument(
        "--tracker-frame",
        action="append",
        help="a user frame measured in the tracker frame {S} of the calibration, [NAME=]x,y,z,roll,pitch,yaw (mm, "
        "deg), brought into the controller base through the calibrated model (which the tool cannot place about "
        "axis 1 on its own: see the README); the value is printed for the controller's frame; repeatable",
    )
    f.add_argument("--config-dat", help="KRL: the $config.dat holding TOOL_DATA and BASE_DATA (default: beside)")
    f.add_argument("--start-joints-deg", help="joints the robot stands at before the program (UR: picks the branch)")
    f.add_argument("--to", choices=("cartesian", "joints"), default="cartesian", help="write poses (default) or joints")
    f.add_argument("--skip-computed", action="store_true", help="write the program with run-time targets unfiltered")
    f.add_argument(
        "--skip-unreachable", action="store_true", help="write the program with refused targets left as they were"
    )
    f.add_argument(
        "--joint-targets",
        choices=("keep", "nominal"),
        default="keep",
        help="joint targets: keep (default), or nominal: they were computed from the nominal model, filter them",
    )
    f.set_defaults(func=cmd_filter)
