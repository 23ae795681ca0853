"""Reports and exports: what a report carries (covariance, parameter tables), the calibrated model in
other programs' formats (:mod:`metrology.export`), the accuracy map and predictions with uncertainty.

Units: mm and degrees at the interfaces (mm and rad inside the tables' vectors, as named).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from metrology import export
from metrology.calibration import Calibration
from metrology.errors import InputError
from metrology.robot import (
    RobotModel,
    builtin_model,
    builtin_models,
    parameter_is_angle,
    parameter_names,
)
from metrology.uncertainty import ParameterCovariance, accuracy_map, predict
from service import formats
from service.app.choices import FORMATS
from service.app.provenance import arcpose_version


def covariance_dict(cal: Calibration) -> dict[str, Any]:
    """The ``covariance`` block for ``arcpose.report/1`` (mm and degrees), from a calibration."""
    res = cal.identification
    return ParameterCovariance.from_identification(res).to_dict(res.nominal.n_joints)


def report_covariance(report: dict[str, Any] | None, n: int, where: str = "covariance") -> ParameterCovariance | None:
    """The parameter covariance of a report, or None if it carries none."""
    if not report or report.get("covariance") is None:
        return None
    return ParameterCovariance.from_dict(report["covariance"], n, where)


def report_tables(report: dict[str, Any] | None, model: RobotModel) -> tuple[np.ndarray | None, dict, dict]:
    """Nominal vector (mm, rad), sigmas by name (mm, rad) and dropped reasons, from a report.

    Without a report the nominal is the built-in model of the same name, if there is one with as
    many joints; parameters the report does not list were held at their nominal values.
    """
    names = parameter_names(model.n_joints)
    ang = parameter_is_angle(model.n_joints)
    nominal = None
    if report is None:
        if model.name in builtin_models() and builtin_model(model.name).n_joints == model.n_joints:
            nominal = builtin_model(model.name).vector()
            nominal[:6] = np.nan
        return (None if nominal is None else nominal), {}, {}
    nominal = model.vector().copy()
    sigma: dict[str, float] = {}
    for i, p in enumerate(report.get("parameters") or []):
        if not isinstance(p, dict) or not isinstance(p.get("name"), str):
            raise InputError(f"parameters[{i}]", "must be an object with a name")
        if p["name"] not in names:
            continue  # not a DH parameter (e.g. a compliance term): not part of this table
        k = names.index(p["name"])
        conv = math.radians if ang[k] else float
        if p.get("nominal") is not None:
            nominal[k] = conv(float(p["nominal"]))
        if p.get("sigma") is not None:
            sigma[p["name"]] = conv(float(p["sigma"]))
    dropped = {d["name"]: d.get("reason", "") for d in report.get("dropped") or [] if isinstance(d, dict)}
    return nominal, sigma, dropped


def _nan_to_none(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    for r in rows:
        for k in ("nominal", "delta"):
            if isinstance(r[k], float) and not math.isfinite(r[k]):
                r[k] = None
    return rows


# -- exports ---------------------------------------------------------------------------------------
def export_text(
    model: RobotModel,
    fmt: str,
    report: dict[str, Any] | None = None,
    nominal: RobotModel | None = None,
    joints: np.ndarray | None = None,
    grid: int = 4,
    frame: str = "fitted",
    source: str | None = None,
) -> tuple[str, str]:
    """(text, media type) of ``model`` in ``fmt``. Raises InputError / ValueError on bad input."""
    stamp = f"arcpose {arcpose_version()} export of model {model.name!r}" + (f" ({source})" if source else "")
    if fmt in ("urdf", "ur-kinematics"):
        lost = [k for k, v in (("joint compliance", model.compliance), ("joint errors", model.joint_errors)) if v]
        if lost:
            stamp += f"; {' and '.join(lost)} not representable here: geometry only"
            if model.joint_errors is not None:
                stamp += " (use the joint-correction export, which includes the joint-error maps)"
    if fmt == "urdf":
        return export.urdf(model, comment=stamp), "application/xml"
    if fmt == "ur-kinematics":
        return export.ur_kinematics_yaml(model, comment=stamp), "application/yaml"
    if fmt == "dh-csv":
        nom, sigma, dropped = report_tables(report, model)
        return export.dh_csv(_nan_to_none(export.dh_rows(model, nom, sigma, dropped))), "text/csv"
    if fmt == "joint-correction":
        if nominal is None:
            if model.name not in builtin_models():
                raise InputError("nominal", f"no built-in nominal model named {model.name!r}: give one")
            nominal = builtin_model(model.name)
        q = export.joint_grid(nominal, grid) if joints is None else joints
        doc = export.joint_correction_dict(export.joint_corrections(model, nominal, q, frame))
        doc["source"] = stamp
        doc["includes"] = {"joint_errors": model.joint_errors is not None, "compliance": model.compliance is not None}
        return json.dumps(doc, indent=1, allow_nan=False) + "\n", "application/json"
    if fmt == "accuracy-map":
        cov = report_covariance(report, model.n_joints)
        if cov is None:
            raise InputError("covariance", "the accuracy map needs a report with the parameter covariance")
        doc = accuracy_map(model, cov, joints)
        doc["source"] = stamp
        return json.dumps(doc, indent=1, allow_nan=False) + "\n", "application/json"
    raise ValueError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")


def accuracy_map_png(doc: dict[str, Any], path: str | Path) -> None:
    """A heat map of the 95 % position bound over the workspace: top and side views (base frame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.array([pt["position_base_mm"] for pt in doc["points"]])
    b = np.array([pt["position_bound_mm"] for pt in doc["points"]]) * 1000.0
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    for ax, (i, j, name) in zip(axes, ((0, 1, "top view (x, y)"), (0, 2, "side view (x, z)")), strict=True):
        sc = ax.scatter(p[:, i], p[:, j], c=b, s=14, cmap="viridis")
        ax.set_xlabel("xyz"[i] + " in robot base [mm]")
        ax.set_ylabel("xyz"[j] + " in robot base [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
    fig.colorbar(sc, ax=axes, label=f"{100 * doc['level']:.0f} % position bound [um]")
    s = doc["summary"]["position_bound_mm"]
    fig.suptitle(
        f"{doc['robot']}: predicted accuracy over {doc['summary']['n']} configurations "
        f"(median {1000 * s['median']:.1f} um, max {1000 * s['max']:.1f} um)"
    )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_accuracy_map(
    cal: Calibration, folder: str | Path, count: int = 500, seed: int = 0, png: bool = True
) -> dict[str, Any]:
    """``accuracy_map.json`` and (``png``) ``plots/accuracy_map.png`` in a report folder; returns the document."""
    cov = ParameterCovariance.from_identification(cal.identification)
    doc = accuracy_map(cal.after, cov, count=count, seed=seed)
    formats.write_json(Path(folder) / "accuracy_map.json", doc)
    if png:
        accuracy_map_png(doc, Path(folder) / "plots" / "accuracy_map.png")
    return doc


def predicted_poses_with_uncertainty(
    model: RobotModel, cov: ParameterCovariance, joints: np.ndarray, level: float = 0.95
) -> dict[str, Any]:
    """``arcpose.poses/1`` of predictions, each pose with an ``uncertainty`` block and covariance."""
    from metrology.uncertainty import uncertainty_dict

    doc = formats.predicted_poses_to_dict(model, joints)
    u = predict(model, cov, joints, level=level)
    for pose, e, c in zip(doc["poses"], uncertainty_dict(u), u.covariance, strict=True):
        pose["uncertainty"] = e
        pose["covariance"] = [[float(v) for v in row] for row in c]
    return doc
