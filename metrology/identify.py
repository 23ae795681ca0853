"""Kinematic identification from full poses or raw sweep points (paper sec. 4, done better).

1. Register the base: a rigid fit of nominal-model features to the measurements, so a tracker
   metres away and turned by any angle needs no hint.
2. Choose the identifiable parameters from the whitened, column-scaled Jacobian by a greedy
   rank-revealing Gram-Schmidt in a fixed priority order (base, tool, links from the base out);
   every dropped parameter is reported with the kept ones it is a combination of.
3. Solve by Levenberg-Marquardt, weighted by the pose covariances (or the point noise).
4. Report values, standard deviations (scaled up by the reduced chi-square when the fit is worse
   than the noise explains) and the condition number.

Units: mm and rad throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from metrology.frames import Array, kabsch, log_so3, matrix_rpy
from metrology.kinematics import forward_vector, pose_jacobian
from metrology.robot import RobotModel, parameter_is_angle, parameter_names

ANGLE_SCALE_MM = 1000.0  # 1 mrad is weighed like 1 mm when scaling columns for the rank test
MODES = ("points", "poses")


@dataclass(frozen=True)
class PoseSet:
    """Measured {E} poses: configurations (N, n) rad, poses (N, 4, 4), covariances (N, 6, 6)."""

    joints: Array
    poses: Array
    covariance: Array
    joint_sigma: float = 0.0  # rad, read-back noise of the configuration's joints


@dataclass(frozen=True)
class PointSet:
    """Raw sweep points: joints (M, n) rad for each point, positions (M, 3) mm, noise sigma mm.

    ``joint_sigma`` (rad) is the noise of the read-back joint angles; when above zero each point
    is weighted by ``sigma^2 I + joint_sigma^2 Jq Jq^T`` (errors in variables, linearised; poses
    likewise add ``joint_sigma^2 Jq Jq^T`` to their covariance).
    """

    joints: Array
    xyz: Array
    sigma: float
    joint_sigma: float = 0.0


@dataclass(frozen=True)
class Dropped:
    name: str
    reason: str


@dataclass
class Identification:
    """The outcome of :func:`identify`. ``covariance`` is over ``names`` (mm, rad)."""

    nominal: RobotModel
    model: RobotModel
    names: list[str]
    index: Array
    nominal_values: Array  # the given model's values; the base is the registered one
    values: Array
    sigma: Array
    covariance: Array
    dropped: list[Dropped]
    condition_number: float
    chi2_reduced: float
    dof: int
    iterations: int
    mode: str
    parameter_is_angle: Array = field(default_factory=lambda: np.zeros(0, dtype=bool))


def _whiteners(cov: Array) -> Array:
    """Inverse Cholesky factors L^-1 of (N, 6, 6) covariances, so r_w = L^-1 r."""
    return np.linalg.inv(np.linalg.cholesky(cov))


def _pose_residuals(p: Array, n: int, data: PoseSet, white: Array) -> tuple[Array, Array]:
    t, jac = pose_jacobian(p, n, data.joints)
    r = np.concatenate(
        [
            data.poses[:, :3, 3] - t[:, :3, 3],
            log_so3(data.poses[:, :3, :3] @ np.swapaxes(t[:, :3, :3], 1, 2)),
        ],
        axis=1,
    )
    rw = np.einsum("nij,nj->ni", white, r).ravel()
    jw = np.einsum("nij,njk->nik", white, jac).reshape(-1, len(p))
    return rw, jw


def _point_residuals(p: Array, n: int, data: PointSet, white: Array | None) -> tuple[Array, Array]:
    t, jac = pose_jacobian(p, n, data.joints)
    r = data.xyz - t[:, :3, 3]
    if white is None:
        return (r / data.sigma).ravel(), (jac[:, :3, :] / data.sigma).reshape(-1, len(p))
    rw = np.einsum("nij,nj->ni", white, r).ravel()
    return rw, np.einsum("nij,njk->nik", white, jac[:, :3, :]).reshape(-1, len(p))


def _residuals(p: Array, n: int, data: PoseSet | PointSet, white: Array | None) -> tuple[Array, Array]:
    if isinstance(data, PoseSet):
        return _pose_residuals(p, n, data, white)
    return _point_residuals(p, n, data, white)


def _whitening(p: Array, n: int, data: PoseSet | PointSet) -> Array | None:
    """Per-observation inverse Cholesky factors, or None for plain isotropic point noise."""
    if isinstance(data, PoseSet) and data.joint_sigma <= 0:
        return _whiteners(data.covariance)
    if isinstance(data, PointSet) and data.joint_sigma <= 0:
        return None
    _, jac = pose_jacobian(p, n, data.joints)
    rows = 6 if isinstance(data, PoseSet) else 3
    jq = jac[:, :rows, [6 + 5 * i + 4 for i in range(n)]]  # d pose / d q_i = the theta_i columns
    eiv = data.joint_sigma**2 * np.einsum("nij,nkj->nik", jq, jq)
    base = data.covariance if isinstance(data, PoseSet) else data.sigma**2 * np.eye(3)
    return _whiteners(base + eiv)


def _features(t: Array, arm_mm: float = 100.0) -> Array:
    """Origins and points ``arm_mm`` along x and z of each frame, (3 N, 3): orientation-aware."""
    o = t[:, :3, 3]
    return np.concatenate([o, o + arm_mm * t[:, :3, 0], o + arm_mm * t[:, :3, 2]])


def register_base(model: RobotModel, data: PoseSet | PointSet) -> Array:
    """Base (x, y, z, roll, pitch, yaw) of the nominal model that best matches the data."""
    p0 = model.with_base(np.zeros(6)).vector()
    t = forward_vector(p0, model.n_joints, data.joints)
    if isinstance(data, PoseSet):
        tb = kabsch(_features(t), _features(data.poses))
    else:
        tb = kabsch(t[:, :3, 3], data.xyz)
    return np.concatenate([tb[:3, 3], matrix_rpy(tb[:3, :3])])


def candidate_mask(model: RobotModel) -> Array:
    """Parameters worth estimating: all but beta where consecutive nominal axes are not parallel."""
    n = model.n_joints
    mask = np.ones(6 + 5 * n + 3, dtype=bool)
    for i in range(n):
        parallel = i > 0 and abs(np.sin(model.links[i, 0])) < 1e-6
        mask[6 + 5 * i + 2] = parallel
    return mask


def priority_order(n: int) -> Array:
    """Order in which parameters claim rank: base, tool, then links from the base outwards."""
    base = list(range(6))
    tool = list(range(6 + 5 * n, 9 + 5 * n))
    links = list(range(6, 6 + 5 * n))
    return np.array(base + tool + links)


def _column_scale(n: int) -> Array:
    return np.where(parameter_is_angle(n), ANGLE_SCALE_MM, 1.0)


def select_identifiable(
    jac_w: Array, n: int, candidates: Array, tol: float = 1e-6
) -> tuple[Array, list[Dropped]]:
    """Indices kept (sorted) and the dropped ones with reasons, from a whitened Jacobian."""
    names = parameter_names(n)
    scaled = jac_w * (1.0 / _column_scale(n))
    norms = np.linalg.norm(scaled, axis=0)
    basis: list[Array] = []
    kept: list[int] = []
    dropped: list[Dropped] = []
    for j in priority_order(n):
        if not candidates[j]:
            continue
        if norms[j] == 0:
            dropped.append(Dropped(names[j], "does not affect the measurements"))
            continue
        c = scaled[:, j] / norms[j]
        r = c - sum((b @ c) * b for b in basis) if basis else c
        r = r - sum((b @ r) * b for b in basis) if basis else r
        if np.linalg.norm(r) > tol:
            basis.append(r / np.linalg.norm(r))
            kept.append(j)
            continue
        cols = scaled[:, kept] / norms[kept]
        coef, *_ = np.linalg.lstsq(cols, c, rcond=None)
        big = np.argsort(-np.abs(coef))
        partners = [names[kept[k]] for k in big if abs(coef[k]) > 0.05 * np.abs(coef).max()][:6]
        dropped.append(Dropped(names[j], "redundant with " + ", ".join(partners)))
    return np.array(sorted(kept)), dropped


def identify(
    nominal: RobotModel,
    data: PoseSet | PointSet,
    max_iter: int = 50,
    rank_tol: float = 1e-6,
) -> Identification:
    """Identify the kinematic parameters of ``nominal`` from poses or raw points.

    The base in ``nominal`` is ignored: it is registered from the data first.
    """
    n = nominal.n_joints
    p = nominal.with_base(register_base(nominal, data)).vector()
    p0 = p.copy()
    white = _whitening(p, n, data)
    r, jac = _residuals(p, n, data, white)
    idx, dropped = select_identifiable(jac, n, candidate_mask(nominal), rank_tol)
    scale = _column_scale(n)[idx]
    cost = r @ r
    lam = 1e-6
    it = 0
    while it < max_iter:
        it += 1
        js = jac[:, idx] * scale
        a = js.T @ js
        g = js.T @ r
        step = np.linalg.solve(a + lam * np.diag(np.diag(a)), g) * scale
        trial = p.copy()
        trial[idx] += step
        r_t, jac_t = _residuals(trial, n, data, white)
        cost_t = r_t @ r_t
        if cost_t <= cost:
            done = cost - cost_t <= 1e-10 * max(cost, 1.0)
            p, r, jac, cost = trial, r_t, jac_t, cost_t
            lam = max(lam / 10.0, 1e-12)
            if done or np.max(np.abs(step / scale)) < 1e-12:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    js = jac[:, idx] * scale
    # Condition number of the whitened Jacobian with unit-norm columns (Jacobi scaling).
    sv = np.linalg.svd(js / np.linalg.norm(js, axis=0), compute_uv=False)
    dof = r.size - idx.size
    chi2 = float(cost / dof) if dof > 0 else float("nan")
    cov_s = np.linalg.inv(js.T @ js) * max(1.0, chi2 if np.isfinite(chi2) else 1.0)
    cov = cov_s * np.outer(scale, scale)
    names = parameter_names(n)
    return Identification(
        nominal=nominal,
        model=nominal.with_vector(p),
        names=[names[k] for k in idx],
        index=idx,
        nominal_values=p0[idx],
        values=p[idx],
        sigma=np.sqrt(np.diag(cov)),
        covariance=cov,
        dropped=dropped,
        condition_number=float(sv[0] / sv[-1]),
        chi2_reduced=chi2,
        dof=dof,
        iterations=it,
        mode="poses" if isinstance(data, PoseSet) else "points",
        parameter_is_angle=parameter_is_angle(n)[idx],
    )


def fit_base_only(nominal: RobotModel, data: PoseSet | PointSet, max_iter: int = 30) -> RobotModel:
    """The nominal model with only its base fitted: the 'before calibration' model."""
    n = nominal.n_joints
    p = nominal.with_base(register_base(nominal, data)).vector()
    white = _whitening(p, n, data)
    idx = np.arange(6)
    scale = _column_scale(n)[idx]
    for _ in range(max_iter):
        r, jac = _residuals(p, n, data, white)
        step, *_ = np.linalg.lstsq(jac[:, idx] * scale, r, rcond=None)
        p[idx] += step * scale
        if np.max(np.abs(step)) < 1e-10:
            break
    return nominal.with_vector(p)


def predicted_position_rms(result: Identification, joints: Array) -> Array:
    """RMS position error (mm) that the parameter covariance alone predicts at each configuration."""
    _, jac = pose_jacobian(result.model.vector(), result.model.n_joints, joints)
    jp = jac[:, :3, result.index]
    return np.sqrt(np.einsum("nij,jk,nik->n", jp, result.covariance, jp))
