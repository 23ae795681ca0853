"""Version-1 JSON files (DESIGN.md): read with one-line errors, write atomically.

Readers turn dictionaries into metrology objects and raise :class:`metrology.errors.InputError`
naming the sweep, point and field; :func:`read_json` and :class:`FileInputError` add the file.
Interfaces use mm and degrees; conversion to rad happens here.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from metrology.errors import InputError
from metrology.frames import Array, euler_xyz
from metrology.kinematics import forward
from metrology.robot import (
    RobotModel,
    builtin_model,
    builtin_models,
    model_from_dict,
    model_to_dict,
    numbers,
    parameter_names,
)
from metrology.sweep import Sweep
from service.errors import FileInputError

if TYPE_CHECKING:
    from metrology.calibration import Calibration, PoseFits

SWEEPS = "arcpose.sweeps/1"
POSES = "arcpose.poses/1"
JOINTS = "arcpose.joints/1"
REPORT = "arcpose.report/1"


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; NaN and Infinity literals are kept so the readers can name them."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileInputError(path, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FileInputError(path, "", f"cannot read: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileInputError(path, f"line {exc.lineno} column {exc.colno}", f"invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise FileInputError(path, "", "invalid JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal of thousands of digits
        raise FileInputError(path, "", f"invalid JSON: {exc}"[:200]) from None


def load(path: str | Path, parse):
    """Read ``path`` and apply ``parse``; InputError becomes FileInputError with the file name."""
    data = read_json(path)
    try:
        return parse(data)
    except InputError as exc:
        raise FileInputError(path, exc.where, exc.message) from None


def write_text(path: str | Path, text: str, newline: str | None = None) -> None:
    """Write text atomically (temporary file, then rename), so no partial file is ever left; the file
    gets the mode the umask gives a new file. ``newline=""`` keeps the text's own line endings."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (:func:`write_text`); NaN and infinities are refused."""
    write_text(path, json.dumps(obj, indent=1, allow_nan=False) + "\n")


def _format(d: Any, expected: str) -> None:
    if not isinstance(d, dict):
        raise InputError("", "the file must hold a JSON object")
    if d.get("format") != expected:
        raise InputError("format", f"expected {expected!r}, got {d.get('format')!r}")


def sweeps_from_dict(d: Any) -> tuple[str | None, list[Sweep]]:
    """Robot name and sweeps of an ``arcpose.sweeps/1`` document."""
    _format(d, SWEEPS)
    items = d.get("sweeps")
    if not isinstance(items, list) or not items:
        raise InputError("sweeps", "missing field or empty list")
    out: list[Sweep] = []
    seen: set[str] = set()
    for i, s in enumerate(items):
        if not isinstance(s, dict):
            raise InputError(f"sweeps[{i}]", "must be an object")
        sid = s.get("id")
        if not isinstance(sid, str) or not sid:
            raise InputError(f"sweeps[{i}].id", "missing field or not a string")
        if sid in seen:
            raise InputError(f"sweeps[{i}] ({sid}).id", "duplicate sweep id")
        seen.add(sid)
        lab = f"sweeps[{i}] ({sid})"
        pts = s.get("points")
        if not isinstance(pts, list):
            raise InputError(f"{lab}.points", "missing field or not a list")
        if len(pts) < 3:
            raise InputError(f"{lab}.points", f"has {len(pts)} points; a sweep needs at least 3")
        joints, xyz = [], []
        for k, p in enumerate(pts):
            if not isinstance(p, dict):
                raise InputError(f"{lab}.points[{k}]", "must be an object")
            for key in ("joints_deg", "xyz_mm"):
                if key not in p:
                    raise InputError(f"{lab}.points[{k}].{key}", "missing field")
            q = p["joints_deg"]
            if not isinstance(q, list) or len(q) < 2:
                raise InputError(f"{lab}.points[{k}].joints_deg", "must be a list of at least 2 numbers")
            joints.append(numbers(q, len(joints[0]) if joints else len(q), f"{lab}.points[{k}].joints_deg"))
            xyz.append(numbers(p["xyz_mm"], 3, f"{lab}.points[{k}].xyz_mm"))
        out.append(Sweep(sid, np.radians(np.array(joints)), np.array(xyz)))
    robot = d.get("robot")
    return (robot if isinstance(robot, str) else None), out


def sweeps_to_dict(sweeps: list[Sweep], robot: str | None = None) -> dict[str, Any]:
    return {
        "format": SWEEPS,
        "robot": robot,
        "sweeps": [
            {
                "id": s.id,
                "points": [
                    {"joints_deg": [float(v) for v in np.degrees(q)], "xyz_mm": [float(v) for v in p]}
                    for q, p in zip(s.joints, s.xyz, strict=True)
                ],
            }
            for s in sweeps
        ],
    }


def joints_from_dict(d: Any) -> Array:
    """Joint vectors (N, n) in rad of an ``arcpose.joints/1`` document."""
    _format(d, JOINTS)
    rows = d.get("joints_deg")
    if not isinstance(rows, list) or not rows:
        raise InputError("joints_deg", "missing field or empty list")
    width = len(rows[0]) if isinstance(rows[0], list) else 0
    return np.radians(np.array([numbers(r, width or 1, f"joints_deg[{i}]") for i, r in enumerate(rows)]))


def joints_to_dict(q: Array) -> dict[str, Any]:
    return {"format": JOINTS, "joints_deg": [[round(float(v), 6) for v in row] for row in np.degrees(q)]}


def robot_from_arg(arg: str) -> RobotModel:
    """A built-in model by name, or an ``arcpose.robot/1`` file."""
    if arg in builtin_models():
        return builtin_model(arg)
    if not Path(arg).exists():
        raise FileInputError(arg, "", f"no such file, and not a built-in robot ({', '.join(builtin_models())})")
    return load(arg, model_from_dict)


def _pose_entry(pose: Array, joints: Array, sid: str | None) -> dict[str, Any]:
    entry: dict[str, Any] = {"id": sid} if sid is not None else {}
    entry.update(
        {
            "joints_deg": [float(v) for v in np.degrees(joints)],
            "position_mm": [float(v) for v in pose[:3, 3]],
            "rotation": [[float(v) for v in row] for row in pose[:3, :3]],
            "euler_xyz_deg": [float(v) for v in np.degrees(euler_xyz(pose[:3, :3]))],
        }
    )
    return entry


def poses_to_dict(fits: PoseFits, sigma: float | None = None) -> dict[str, Any]:
    """The ``arcpose.poses/1`` document of fitted sweeps, with fit quality and covariance."""
    cov = fits.covariance(sigma) if fits.cov_unit is not None else None
    poses = []
    for i, sid in enumerate(fits.ids):
        e = _pose_entry(fits.poses[i], fits.joints[i], sid)
        e.update(
            {
                "radius_mm": float(fits.radius[i]),
                "rms_mm": float(fits.rms[i]),
                "plane_rms_mm": float(fits.plane_rms[i]),
                "circle_rms_mm": float(fits.circle_rms[i]),
                "step_error_deg": [float(v) for v in np.degrees(fits.step_error[i])],
                "covariance": [[float(v) for v in row] for row in cov[i]] if cov is not None else None,
            }
        )
        poses.append(e)
    doc: dict[str, Any] = {"format": POSES, "method": fits.method, "poses": poses}
    if fits.angle_model is not None:
        doc["fit"] = fits.angle_model.to_dict()  # optional: old readers ignore it
    if fits.warnings:
        doc["warnings"] = list(fits.warnings)
    return doc


def predicted_poses_to_dict(model: RobotModel, joints: Array) -> dict[str, Any]:
    """The ``arcpose.poses/1`` document of model poses at ``joints`` (no fit-quality fields)."""
    t = forward(model, joints)
    return {"format": POSES, "poses": [_pose_entry(t[i], joints[i], None) for i in range(len(t))]}


def report_dict(cal: Calibration) -> dict[str, Any]:
    """The ``arcpose.report/1`` document of a calibration."""
    from metrology.joint_error_report import joint_error_report
    from metrology.uncertainty import ParameterCovariance

    res = cal.identification
    params = []
    for k, name in enumerate(res.names):
        conv = math.degrees if res.parameter_is_angle[k] else float
        params.append(
            {
                "name": name,
                "unit": res.units[k] if res.units else ("deg" if res.parameter_is_angle[k] else "mm"),
                "nominal": conv(float(res.nominal_values[k])),
                "calibrated": conv(float(res.values[k])),
                "sigma": conv(float(res.sigma[k])),
            }
        )
    return {
        "format": REPORT,
        "robot": res.nominal.name,
        "model": cal.model_kind,
        "identification": {
            "mode": cal.mode,
            "sigma_mm": cal.sigma_mm,
            "chi2_reduced": res.chi2_reduced,
            "iterations": res.iterations,
            "parameters_all": parameter_names(res.nominal.n_joints)
            + (res.terms.names if res.terms else [])
            + (res.error_terms.names if res.error_terms else []),
            "model_selection": cal.selection,
        },
        "statistics": cal.statistics,
        "parameters": params,
        "dropped": [{"name": d.name, "reason": d.reason} for d in res.dropped],
        "condition_number": res.condition_number,
        "covariance": ParameterCovariance.from_identification(res).to_dict(res.nominal.n_joints),
        **({"joint_errors": joint_error_report(cal.after, cal.sweeps)} if cal.sweeps else {}),
    }


def calibrated_model_dict(cal: Calibration) -> dict[str, Any]:
    return model_to_dict(cal.after)
