"""The whole offline calibration: sweeps -> poses -> identification -> Table-4 statistics.

``fit_sweeps`` checks and fits every sweep (batched by point count). ``calibrate`` registers the
base, identifies the parameters from raw points (default) or from the fitted poses, and
computes before/after statistics on the calibration set and an optional validation set.
"Before" is the nominal model with only its base fitted (so a tracker anywhere compares fairly);
both are computed against the measured poses. Units: mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology.arcfit import fit_arcs
from metrology.errors import InputError
from metrology.frames import Array, transform
from metrology.identify import Identification, PointSet, PoseSet, fit_base_only, identify
from metrology.kinematics import forward
from metrology.robot import RobotModel
from metrology.stats import table4
from metrology.sweep import Sweep, SweepTolerances, check_fit, check_motion

DEFAULT_MODE = "points"


@dataclass(frozen=True)
class PoseFits:
    """Fitted {E} pose of each sweep, in sweep order (mm, rad)."""

    ids: list[str]
    joints: Array  # (N, n) configuration: first point of each sweep
    poses: Array  # (N, 4, 4)
    cov_unit: Array | None  # (N, 6, 6) for unit point noise; None for the paper method
    sigma: Array  # (N,) per-sweep noise estimate (or given)
    radius: Array
    rms: Array
    plane_rms: Array
    circle_rms: Array
    step_error: list[Array]
    ssr: Array
    dof: Array
    method: str

    def pooled_sigma(self) -> float:
        """Point noise (mm) pooled over all sweeps' residuals."""
        return float(np.sqrt(self.ssr.sum() / self.dof.sum()))

    def covariance(self, sigma: float | None = None) -> Array:
        if self.cov_unit is None:
            raise ValueError("the paper method gives no pose covariance")
        s = self.pooled_sigma() if sigma is None else sigma
        return self.cov_unit * s**2


def fit_sweeps(
    sweeps: list[Sweep],
    method: str = "ml",
    sigma: float | None = None,
    tolerances: SweepTolerances | None = None,
    where: str = "sweeps",
) -> PoseFits:
    """Check every sweep, then fit it. Raises :class:`InputError` naming the first bad one."""
    tol = tolerances or SweepTolerances()
    if not sweeps:
        raise InputError(where, "no sweeps")
    label = [f"{where}[{i}] ({s.id})" for i, s in enumerate(sweeps)]
    for s, lab in zip(sweeps, label, strict=True):
        check_motion(s, tol, lab)
    n = len(sweeps)
    fields: dict[str, list[Any]] = {
        k: [None] * n for k in ("pos", "rot", "cov", "sig", "rad", "rms", "plane", "circle", "steps", "ssr", "dof")
    }
    by_m: dict[int, list[int]] = {}
    for i, s in enumerate(sweeps):
        by_m.setdefault(s.xyz.shape[0], []).append(i)
    for idx in by_m.values():
        pts = np.stack([sweeps[i].xyz for i in idx])
        ang = np.stack([sweeps[i].joints[:, -1] for i in idx])
        ml = fit_arcs(pts, ang, "ml", sigma)
        for k, i in enumerate(idx):
            check_fit(ml, k, tol, label[i])
        fit = ml if method == "ml" else fit_arcs(pts, ang, method, sigma)
        for k, i in enumerate(idx):
            fields["pos"][i], fields["rot"][i] = fit.position[k], fit.rotation[k]
            fields["cov"][i] = ml.cov_unit[k]
            fields["sig"][i], fields["rad"][i], fields["rms"][i] = fit.sigma[k], fit.radius[k], fit.rms[k]
            fields["plane"][i], fields["circle"][i] = fit.plane_rms[k], fit.circle_rms[k]
            fields["steps"][i], fields["ssr"][i], fields["dof"][i] = fit.step_error[k], ml.ssr[k], ml.dof
    return PoseFits(
        ids=[s.id for s in sweeps],
        joints=np.stack([s.configuration for s in sweeps]),
        poses=transform(np.stack(fields["rot"]), np.stack(fields["pos"])),
        cov_unit=np.stack(fields["cov"]) if method == "ml" else None,
        sigma=np.array(fields["sig"], dtype=float),
        radius=np.array(fields["rad"]),
        rms=np.array(fields["rms"]),
        plane_rms=np.array(fields["plane"]),
        circle_rms=np.array(fields["circle"]),
        step_error=fields["steps"],
        ssr=np.array(fields["ssr"]),
        dof=np.array(fields["dof"]),
        method=method,
    )


@dataclass
class Calibration:
    """Everything a calibration produced; ``statistics`` is the report's block (mm, deg)."""

    identification: Identification
    before: RobotModel
    after: RobotModel
    fits: PoseFits
    validation_fits: PoseFits | None
    statistics: dict[str, Any]
    sigma_mm: float
    mode: str


def point_set(sweeps: list[Sweep], sigma: float, joint_sigma: float = 0.0) -> PointSet:
    """All points of ``sweeps`` as one set (mm; ``joint_sigma`` rad of read-back noise)."""
    joints = np.concatenate([s.joints for s in sweeps])
    return PointSet(joints, np.concatenate([s.xyz for s in sweeps]), sigma, joint_sigma)


def statistics(model: RobotModel, fits: PoseFits) -> dict[str, Any]:
    return table4(forward(model, fits.joints), fits.poses)


def calibrate(
    nominal: RobotModel,
    sweeps: list[Sweep],
    validation: list[Sweep] | None = None,
    mode: str = DEFAULT_MODE,
    sigma: float | None = None,
    tolerances: SweepTolerances | None = None,
    joint_sigma: float = 0.0,
) -> Calibration:
    """Identify ``nominal``'s parameters from ``sweeps``; validate on ``validation`` if given.

    ``mode``: ``"points"`` fits the model straight to every measured point (the default: it
    measures more accurate, see bench/uncertainty.py); ``"poses"`` to the fitted {E} poses,
    weighted by their covariances. ``sigma`` (mm) fixes the point noise instead of pooling it;
    ``joint_sigma`` (rad) is the read-back noise of the joint angles (raw-point mode weighs it).
    """
    if mode not in ("points", "poses"):
        raise ValueError(f"unknown identification mode {mode!r}")
    n = nominal.n_joints
    for name, group in (("sweeps", sweeps), ("validation", validation or [])):
        for i, s in enumerate(group):
            if s.joints.shape[1] != n:
                raise InputError(
                    f"{name}[{i}] ({s.id}).points[0].joints_deg",
                    f"has {s.joints.shape[1]} joints; robot {nominal.name!r} has {n}",
                )
    fits = fit_sweeps(sweeps, "ml", sigma, tolerances)
    vfits = fit_sweeps(validation, "ml", sigma, tolerances, "validation") if validation else None
    s = fits.pooled_sigma() if sigma is None else sigma
    pose_data = PoseSet(fits.joints, fits.poses, fits.covariance(s), joint_sigma)
    data = pose_data if mode == "poses" else point_set(sweeps, s, joint_sigma)
    result = identify(nominal, data)
    before = fit_base_only(nominal, pose_data)
    stats: dict[str, Any] = {
        "calibration": {"before": statistics(before, fits), "after": statistics(result.model, fits)}
    }
    if vfits is not None:
        stats["validation"] = {"before": statistics(before, vfits), "after": statistics(result.model, vfits)}
    return Calibration(result, before, result.model, fits, vfits, stats, s, mode)
