"""The whole offline calibration: sweeps -> poses -> identification -> Table-4 statistics.

``fit_sweeps`` checks and fits every sweep (batched by point count). ``calibrate`` registers the
base, identifies the parameters from raw points (default) or from the fitted poses, and
computes before/after statistics on the calibration set and an optional validation set.
"Before" is the nominal model with only its base fitted (so a tracker anywhere compares fairly);
both are computed against the measured poses. Units: mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metrology.arcfit import fit_arcs
from metrology.arcfit_joint import AngleModel, fit_free_angle, fit_joint_aware, held_joint_directions
from metrology.compliance import DEFAULT_JOINTS, ComplianceTerms
from metrology.errors import InputError
from metrology.frames import Array, transform
from metrology.identify import Identification, PointSet, PoseSet, fit_base_only, identify
from metrology.joint_error_orders import choose_harmonics
from metrology.joint_errors import JointErrorTerms
from metrology.kinematics import forward
from metrology.options import DEFAULT_FIT, DEFAULT_MODE, FIT_METHODS, KINDS, MODELS
from metrology.robot import Dynamics, RobotModel
from metrology.stats import table4
from metrology.sweep import Sweep, SweepTolerances, check_fit, check_motion, radius_warning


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
    angle_model: AngleModel | None = None  # what the joint-aware fit found (method "joint")
    noise_mm: float | None = None  # point noise the joint-aware or free-angle fit estimated
    warnings: list[str] = field(default_factory=list)  # sweeps that are usable but weak

    def pooled_sigma(self) -> float:
        """Point noise (mm): the joint-aware fit's estimate, else pooled over all sweeps' residuals."""
        if self.noise_mm is not None:
            return self.noise_mm
        return float(np.sqrt(self.ssr.sum() / self.dof.sum()))

    def covariance(self, sigma: float | None = None) -> Array:
        if self.cov_unit is None:
            raise ValueError("the paper method gives no pose covariance")
        s = self.pooled_sigma() if sigma is None else sigma
        return self.cov_unit * s**2


def fit_sweeps(
    sweeps: list[Sweep],
    method: str = DEFAULT_FIT,
    sigma: float | None = None,
    tolerances: SweepTolerances | None = None,
    where: str = "sweeps",
    model: RobotModel | None = None,
) -> PoseFits:
    """Check every sweep, then fit it. Raises :class:`InputError` naming the first bad one.

    ``method``: ``"joint"`` (default) the joint-aware fit of :mod:`metrology.arcfit_joint`, which
    estimates the last joint's angle errors from all the sweeps together; ``"ml"`` the known-angle
    maximum-likelihood fit (read-back angles exact); ``"free"`` the free-angle circle fit;
    ``"paper"`` the seed paper's estimator. The checks always use the known-angle fit.
    ``model``: the nominal model of the robot that measured the sweeps; given it, the joint fit
    also models the held joints' non-repeatable errors (their directions from the model, one
    spread estimated from the data), which makes the poses' covariance honest on real joints.
    """
    if method not in FIT_METHODS:
        raise ValueError(f"unknown arc-fit method {method!r}; expected one of {FIT_METHODS}")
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
    warnings: list[str] = []
    by_m: dict[int, list[int]] = {}
    for i, s in enumerate(sweeps):
        by_m.setdefault(s.xyz.shape[0], []).append(i)
    for idx in by_m.values():
        pts = np.stack([sweeps[i].xyz for i in idx])
        ang = np.stack([sweeps[i].joints[:, -1] for i in idx])
        ml = fit_arcs(pts, ang, "ml", sigma)
        for k, i in enumerate(idx):
            check_fit(ml, k, tol, label[i])
        fit = fit_arcs(pts, ang, method, sigma) if method == "paper" else ml
        for k, i in enumerate(idx):
            fields["pos"][i], fields["rot"][i] = fit.position[k], fit.rotation[k]
            fields["cov"][i] = ml.cov_unit[k]
            fields["sig"][i], fields["rad"][i], fields["rms"][i] = fit.sigma[k], fit.radius[k], fit.rms[k]
            fields["plane"][i], fields["circle"][i] = fit.plane_rms[k], fit.circle_rms[k]
            fields["steps"][i], fields["ssr"][i], fields["dof"][i] = fit.step_error[k], ml.ssr[k], ml.dof
    angle_model = None
    noise = None
    if method in ("joint", "free"):
        pts_l = [s.xyz for s in sweeps]
        ang_l = [s.joints[:, -1] for s in sweeps]
        # Sweeps with identical read-back joints are one motion seen by several reflectors.
        motions = [s.joints.tobytes() for s in sweeps]
        if method == "joint":
            held = None
            if model is not None:
                for i, s in enumerate(sweeps):
                    if s.joints.shape[1] != model.n_joints:
                        raise InputError(
                            f"{label[i]}.points[0].joints_deg",
                            f"has {s.joints.shape[1]} joints; robot {model.name!r} has {model.n_joints}",
                        )
                held = held_joint_directions(model, [s.joints for s in sweeps], pts_l)
            jf = fit_joint_aware(pts_l, ang_l, sigma, motions=motions, held=held)
        else:
            jf = fit_free_angle(pts_l, ang_l)
        angle_model = jf.model if method == "joint" else None
        noise = jf.model.sigma
        for i in range(n):
            fields["pos"][i], fields["rot"][i], fields["rad"][i] = jf.position[i], jf.rotation[i], jf.radius[i]
            fields["cov"][i], fields["sig"][i], fields["rms"][i] = jf.cov_unit[i], jf.sigma[i], jf.rms[i]
            fields["ssr"][i] = jf.ssr[i]
    for i in range(n):
        warn = radius_warning(fields["rad"][i], fields["cov"][i], fields["rot"][i], fields["sig"][i], tol, label[i])
        if warn:
            warnings.append(warn)
    return PoseFits(
        ids=[s.id for s in sweeps],
        joints=np.stack([s.configuration for s in sweeps]),
        poses=transform(np.stack(fields["rot"]), np.stack(fields["pos"])),
        cov_unit=np.stack(fields["cov"]) if method != "paper" else None,
        sigma=np.array(fields["sig"], dtype=float),
        radius=np.array(fields["rad"]),
        rms=np.array(fields["rms"]),
        plane_rms=np.array(fields["plane"]),
        circle_rms=np.array(fields["circle"]),
        step_error=fields["steps"],
        ssr=np.array(fields["ssr"]),
        dof=np.array(fields["dof"]),
        method=method,
        angle_model=angle_model,
        noise_mm=noise,
        warnings=warnings,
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
    selection: dict[str, Any] = field(default_factory=dict)  # which model "auto" kept, and why
    sweeps: list[Sweep] = field(default_factory=list)  # the calibration sweeps (read-back angles, points)

    @property
    def model_kind(self) -> str:
        return model_kind(self.after)


def model_kind(model: RobotModel) -> str:
    """The ``--model`` name of a calibrated model: what it holds beyond the geometry."""
    parts = [k for k, v in (("compliant", model.compliance), ("joint-errors", model.joint_errors)) if v is not None]
    return "+".join(parts) or "geometric"


def point_set(sweeps: list[Sweep], sigma: float, joint_sigma: float = 0.0) -> PointSet:
    """All points of ``sweeps`` as one set (mm; ``joint_sigma`` rad of read-back noise)."""
    joints = np.concatenate([s.joints for s in sweeps])
    return PointSet(joints, np.concatenate([s.xyz for s in sweeps]), sigma, joint_sigma)


def statistics(model: RobotModel, fits: PoseFits) -> dict[str, Any]:
    return table4(forward(model, fits.joints), fits.poses)


MIN_CALIBRATION_SWEEPS = 8  # fewer cannot pin down the 27-odd parameters of a 6-axis arm
AUTO_GAIN = 0.95  # auto keeps a richer model only if it predicts at least 5 % better
CV_FOLDS = 5


def _data(fits: PoseFits, sweeps: list[Sweep], mode: str, sigma: float, joint_sigma: float) -> PoseSet | PointSet:
    if mode == "poses":
        return PoseSet(fits.joints, fits.poses, fits.covariance(sigma), joint_sigma)
    return point_set(sweeps, sigma, joint_sigma)


def _subset(fits: PoseFits, keep: np.ndarray) -> PoseFits:
    k = np.nonzero(keep)[0]
    return PoseFits(
        ids=[fits.ids[i] for i in k],
        joints=fits.joints[k],
        poses=fits.poses[k],
        cov_unit=None if fits.cov_unit is None else fits.cov_unit[k],
        sigma=fits.sigma[k],
        radius=fits.radius[k],
        rms=fits.rms[k],
        plane_rms=fits.plane_rms[k],
        circle_rms=fits.circle_rms[k],
        step_error=[fits.step_error[i] for i in k],
        ssr=fits.ssr[k],
        dof=fits.dof[k],
        method=fits.method,
        angle_model=fits.angle_model,
        noise_mm=fits.noise_mm,
    )


def _held_out_errors(model: RobotModel, fits: PoseFits) -> np.ndarray:
    """Position errors (mm) of a model against measured poses it was not fitted to."""
    return np.linalg.norm(forward(model, fits.joints)[:, :3, 3] - fits.poses[:, :3, 3], axis=1)


def _helps(e_simple: np.ndarray, e_rich: np.ndarray) -> bool:
    """The richer model predicts held-out poses better, beyond chance: at least 5 % lower mean
    error, and lower squared errors pose by pose by more than two standard errors."""
    if len(e_simple) == 0:
        return False  # nothing held out to judge by: keep the simpler model
    d = e_simple**2 - e_rich**2
    significant = d.mean() > 2.0 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else False
    return bool(e_rich.mean() < AUTO_GAIN * e_simple.mean() and significant)


def _groups(sweeps: list[Sweep], mode: str) -> np.ndarray:
    """The sweep of each observation of :func:`_data`: one pose per sweep, or each point's sweep."""
    if mode == "poses":
        return np.arange(len(sweeps))
    return np.repeat(np.arange(len(sweeps)), [s.joints.shape[0] for s in sweeps])


def _fit_kinds(
    kinds: tuple[str, ...],
    rigid: RobotModel,
    data: PoseSet | PointSet,
    groups: np.ndarray,
    terms: ComplianceTerms | None,
) -> dict[str, tuple[Identification, dict[str, Any] | None]]:
    """Identify every model of ``kinds`` on the same data; joint-error models get their harmonics
    chosen on held-out sweeps first (:func:`choose_harmonics`), linearised at the fit without them."""
    bases: dict[bool, Identification] = {}
    out: dict[str, tuple[Identification, dict[str, Any] | None]] = {}
    for kind in kinds:
        comp = terms if "compliant" in kind else None
        key = comp is not None
        if key not in bases:
            bases[key] = identify(rigid, data, compliance=comp)
        if "joint-errors" not in kind:
            out[kind] = (bases[key], None)
            continue
        choice = choose_harmonics(bases[key], data, groups)
        result = bases[key]
        if choice.harmonics:
            terms_je = JointErrorTerms(choice.harmonics, rigid.n_joints)
            # Honest sigma: the part of a transmission error the harmonics cannot follow is shared by the
            # points of a sweep (joints 1..n-1 stand still), which a per-point noise model does not see. The
            # covariance is the leave-one-sweep-out jackknife.
            result = identify(rigid, data, compliance=comp, joint_errors=terms_je, groups=groups, free_orders=True)
        out[kind] = (result, choice.to_dict())
    return out


def compliance_terms(
    nominal: RobotModel,
    joints: tuple[int, ...] = DEFAULT_JOINTS,
    form: str | None = None,
    dynamics: Dynamics | None = None,
) -> ComplianceTerms:
    """Catalogue form when masses are known (in the model or given), else mass-free."""
    dyn = dynamics if dynamics is not None else nominal.dynamics
    return ComplianceTerms(nominal, form or ("catalogue" if dyn is not None else "lumped"), joints, dyn)


def calibrate(
    nominal: RobotModel,
    sweeps: list[Sweep],
    validation: list[Sweep] | None = None,
    mode: str = DEFAULT_MODE,
    sigma: float | None = None,
    tolerances: SweepTolerances | None = None,
    joint_sigma: float = 0.0,
    model: str = "geometric",
    compliance: ComplianceTerms | None = None,
    fit_method: str = DEFAULT_FIT,
    fitted: tuple[PoseFits, PoseFits | None] | None = None,
) -> Calibration:
    """Identify ``nominal``'s parameters from ``sweeps``; validate on ``validation`` if given.

    ``mode``: ``"points"`` fits the model straight to every measured point (the default: it
    measures more accurate, see bench/uncertainty.py); ``"poses"`` to the fitted {E} poses,
    weighted by their covariances. ``sigma`` (mm) fixes the point noise instead of pooling it;
    ``joint_sigma`` (rad) is the read-back noise of the joint angles (weighed in both modes).
    ``model``: ``"geometric"``, ``"compliant"`` (geometry plus joint compliance under gravity,
    ``compliance`` or :func:`compliance_terms` of the nominal model), ``"joint-errors"`` (geometry
    plus each joint's transmission error, harmonics chosen on held-out sweeps),
    ``"compliant+joint-errors"`` (all three in one solve), or ``"auto"``: fit all four and keep a
    richer one only if it predicts the validation set (or, without one, held-out sweeps in 5-fold
    cross-validation) at least 5 % better than the best simpler one, beyond chance (paired test).
    ``fit_method``: the arc fit of the poses (see :func:`fit_sweeps`). ``fitted``: the arc fits of
    ``sweeps`` and ``validation`` already made by :func:`fit_sweeps` (to compare models on the same
    fits without fitting twice).
    """
    if mode not in ("points", "poses"):
        raise ValueError(f"unknown identification mode {mode!r}")
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {MODELS}")
    if len(sweeps) < MIN_CALIBRATION_SWEEPS:
        raise InputError("sweeps", f"has {len(sweeps)} sweeps; a calibration needs at least {MIN_CALIBRATION_SWEEPS}")
    n = nominal.n_joints
    for name, group in (("sweeps", sweeps), ("validation", validation or [])):
        for i, s in enumerate(group):
            if s.joints.shape[1] != n:
                raise InputError(
                    f"{name}[{i}] ({s.id}).points[0].joints_deg",
                    f"has {s.joints.shape[1]} joints; robot {nominal.name!r} has {n}",
                )
    if fitted is not None:
        fits, vfits = fitted
    else:
        # Without the model: the points' identification takes the pooled noise as each point's sigma,
        # and its point model has no term for the held joints' jitter, so that noise must include it.
        fits = fit_sweeps(sweeps, fit_method, sigma, tolerances)
        vfits = fit_sweeps(validation, fit_method, sigma, tolerances, "validation") if validation else None
    s = fits.pooled_sigma() if sigma is None else sigma
    rigid = nominal.geometry()
    pose_data = PoseSet(fits.joints, fits.poses, fits.covariance(s), joint_sigma)
    data = _data(fits, sweeps, mode, s, joint_sigma)
    terms = None
    if "compliant" in model or model == "auto":
        terms = compliance if compliance is not None else compliance_terms(rigid)
    kinds = KINDS if model == "auto" else (model,)
    fitted = _fit_kinds(kinds, rigid, data, _groups(sweeps, mode), terms)
    selection: dict[str, Any] = {"requested": model}
    if model == "auto":
        if vfits is not None:
            errors = {k: _held_out_errors(r.model, vfits) for k, (r, _) in fitted.items()}
            how = "validation"
        else:
            errors = _cross_validate(rigid, sweeps, fits, mode, s, joint_sigma, terms)
            how = f"{CV_FOLDS}-fold cross-validation"
        chosen = KINDS[0]
        for kind in KINDS[1:]:
            if _helps(errors[chosen], errors[kind]):
                chosen = kind
        selection.update(
            {
                "chosen": chosen,
                "by": how,
                "mean_error_mm": {k: float(e.mean()) if len(e) else None for k, e in errors.items()},
            }
        )
    else:
        chosen = model
        selection["chosen"] = model
    result, orders = fitted[chosen]
    if orders is not None:
        selection["joint_error_orders"] = orders
    before = fit_base_only(rigid, pose_data)
    stats: dict[str, Any] = {
        "calibration": {"before": statistics(before, fits), "after": statistics(result.model, fits)}
    }
    if vfits is not None:
        stats["validation"] = {"before": statistics(before, vfits), "after": statistics(result.model, vfits)}
    return Calibration(result, before, result.model, fits, vfits, stats, s, mode, selection, list(sweeps))


def _cross_validate(
    rigid: RobotModel,
    sweeps: list[Sweep],
    fits: PoseFits,
    mode: str,
    sigma: float,
    joint_sigma: float,
    terms: ComplianceTerms | None,
) -> dict[str, np.ndarray]:
    """Held-out position errors (mm) of every model of :data:`KINDS` over the folds (joint-error
    harmonics chosen within each fold's training sweeps)."""
    folds = np.arange(len(sweeps)) % CV_FOLDS
    errors: dict[str, list[np.ndarray]] = {k: [] for k in KINDS}
    for f in range(CV_FOLDS):
        train = folds != f
        if train.sum() < 8 or (~train).sum() == 0:
            continue
        sub = [s for s, k in zip(sweeps, train, strict=True) if k]
        data = _data(_subset(fits, train), sub, mode, sigma, joint_sigma)
        held = _subset(fits, ~train)
        for kind, (res, _) in _fit_kinds(KINDS, rigid, data, _groups(sub, mode), terms).items():
            errors[kind].append(_held_out_errors(res.model, held))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in errors.items()}
