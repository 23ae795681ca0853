"""Kinematic identification from full poses or raw sweep points (paper sec. 4, done better).

1. Register the base: a rigid fit of nominal-model features to the measurements, so a tracker
   metres away and turned by any angle needs no hint.
2. Choose the identifiable parameters from the whitened, column-scaled Jacobian by a greedy
   rank-revealing Gram-Schmidt in a fixed priority order (base, tool, links from the base out);
   every dropped parameter is reported with the kept ones it is a combination of.
3. Solve by Levenberg-Marquardt, weighted by the pose covariances (or the point noise).
4. Report values, standard deviations (scaled by the reduced chi-square, the a-posteriori variance
   factor) and the condition number.

Units: mm and rad throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from metrology.chain import forward_vector, pose_jacobian
from metrology.compliance import ComplianceTerms
from metrology.frames import Array, kabsch, log_so3, matrix_rpy
from metrology.joint_errors import JointErrorTerms
from metrology.robot import RobotModel, parameter_is_angle, parameter_names

ANGLE_SCALE_MM = 1000.0  # 1 mrad is weighed like 1 mm when scaling columns for the rank test
MODES = ("points", "poses")
FREE_ORDER_SNR = 6.0  # a term's order counts as estimated (free_orders) when its amplitude is this many sigma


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
    units: list[str] = field(default_factory=list)  # per identified parameter: mm, deg, rad/Nm, lumped
    terms: ComplianceTerms | None = None  # the compliance parameters identified with the geometry
    vector: Array | None = None  # every parameter: geometric, compliance, joint errors (mm, rad)
    error_terms: JointErrorTerms | None = None  # the transmission-error coefficients identified with them

    def extra(self, joints: Array) -> _Extra | None:
        """The non-geometric columns of this identification at reported ``joints`` (rad)."""
        return extra_terms(self.terms, self.error_terms, joints)


def _whiteners(cov: Array) -> Array:
    """Inverse Cholesky factors L^-1 of (N, 6, 6) covariances, so r_w = L^-1 r."""
    return np.linalg.inv(np.linalg.cholesky(cov))


class _Extra:
    """Columns beyond the geometry (compliance, then joint errors): the actual angle of joint
    ``joint_index[k]`` is the reported one plus ``sum_k p_k basis[:, k]``."""

    def __init__(self, basis: Array, joint_index: Array) -> None:
        self.basis, self.joint_index = basis, joint_index


def extra_terms(
    compliance: ComplianceTerms | None, joint_errors: JointErrorTerms | None, joints: Array
) -> _Extra | None:
    """The combined :class:`_Extra` of compliance and joint-error terms at reported ``joints``, or None."""
    parts = [t for t in (compliance, joint_errors) if t is not None and len(t)]
    if not parts:
        return None
    return _Extra(
        np.concatenate([t.basis(joints) for t in parts], axis=1),
        np.concatenate([np.asarray(t.joint_index, dtype=int) for t in parts]),
    )


def _geometric_size(n: int) -> int:
    return 6 + 5 * n + 3


def _model_jacobian(p_all: Array, n: int, joints: Array, extra: _Extra | None) -> tuple[Array, Array]:
    """Poses and d pose / d (geometric parameters, compliance parameters) at reported ``joints``."""
    g = _geometric_size(n)
    p, pc = p_all[:g], p_all[g:]
    q = joints
    if extra is not None and pc.size:
        q = joints.copy()
        for k, j in enumerate(extra.joint_index):
            q[:, j] += extra.basis[:, k] * pc[k]
    t, jac = pose_jacobian(p, n, q)
    if extra is not None:
        cols = jac[:, :, 6 + 5 * extra.joint_index + 4] * extra.basis[:, None, :]
        jac = np.concatenate([jac, cols], axis=2)
    return t, jac


def _residuals(
    p: Array, n: int, data: PoseSet | PointSet, white: Array | None, extra: _Extra | None = None
) -> tuple[Array, Array]:
    """Whitened residuals and Jacobian (rows: 6 per pose or 3 per point)."""
    t, jac = _model_jacobian(p, n, data.joints, extra)
    if isinstance(data, PoseSet):
        r = np.concatenate(
            [data.poses[:, :3, 3] - t[:, :3, 3], log_so3(data.poses[:, :3, :3] @ np.swapaxes(t[:, :3, :3], 1, 2))],
            axis=1,
        )
    else:
        r = data.xyz - t[:, :3, 3]
        jac = jac[:, :3, :]
        if white is None:
            return (r / data.sigma).ravel(), (jac / data.sigma).reshape(-1, jac.shape[-1])
    rw = np.einsum("nij,nj->ni", white, r).ravel()
    return rw, np.einsum("nij,njk->nik", white, jac).reshape(-1, jac.shape[-1])


def _whitening(p: Array, n: int, data: PoseSet | PointSet) -> Array | None:
    """Per-observation inverse Cholesky factors, or None for plain isotropic point noise."""
    if isinstance(data, PoseSet) and data.joint_sigma <= 0:
        return _whiteners(data.covariance)
    if isinstance(data, PointSet) and data.joint_sigma <= 0:
        return None
    _, jac = pose_jacobian(p[: _geometric_size(n)], n, data.joints)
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
    jac_w: Array, names: list[str], priority: Array, candidates: Array, tol: float = 1e-6
) -> tuple[Array, list[Dropped]]:
    """Indices kept (sorted) and the dropped ones with reasons, from a whitened Jacobian.

    Greedy Gram-Schmidt on unit-norm columns in ``priority`` order: a column is kept when more than
    ``tol`` of it lies outside the span of those kept before it.
    """
    norms = np.linalg.norm(jac_w, axis=0)
    basis: list[Array] = []
    kept: list[int] = []
    dropped: list[Dropped] = []
    for j in priority:
        if not candidates[j]:
            continue
        if norms[j] == 0:
            dropped.append(Dropped(names[j], "does not affect the measurements"))
            continue
        c = jac_w[:, j] / norms[j]
        r = c
        for _ in range(2):  # twice is enough (Kahan-Parlett)
            for b in basis:
                r = r - (b @ r) * b
        if np.linalg.norm(r) > tol:
            basis.append(r / np.linalg.norm(r))
            kept.append(j)
            continue
        cols = jac_w[:, kept] / norms[kept]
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
    compliance: ComplianceTerms | None = None,
    joint_errors: JointErrorTerms | None = None,
    groups: Array | None = None,
    free_orders: bool = False,
) -> Identification:
    """Identify the kinematic parameters of ``nominal`` from poses or raw points, and the joint
    compliance terms and the joints' transmission-error coefficients too when given, in one solve.

    The base in ``nominal`` is ignored: it is registered from the data first (on the rigid chain).
    ``groups`` (the sweep of each pose or point): when given, the covariance is the
    leave-one-sweep-out jackknife (:func:`_jackknife_covariance`) instead of the model-based one,
    so that an error the model cannot follow and that a sweep's points share (such as the part
    of a joint's transmission error beyond the identified harmonics, constant over a last-joint
    sweep) shows in the sigmas.
    ``free_orders``: the orders of the transmission-error terms were estimated from these data too
    (:func:`metrology.joint_error_orders.choose_harmonics` moves them off its grid), so the jackknife
    covariance takes each well-determined term's order as one more free parameter (its derivative
    column), and the coefficients' sigmas include what the order's uncertainty does to them.
    """
    n = nominal.n_joints
    g = _geometric_size(n)
    names = parameter_names(n)
    units = ["deg" if a else "mm" for a in parameter_is_angle(n)]
    candidates = candidate_mask(nominal)
    priority = priority_order(n)
    rigid = nominal.geometry()
    p = rigid.with_base(register_base(rigid, data)).vector()
    extra = extra_terms(compliance, joint_errors, data.joints)
    nc = len(compliance) if compliance is not None else 0
    ne = len(joint_errors) if joint_errors is not None else 0
    for t in (compliance, joint_errors):
        if t is not None:
            names += t.names
            units += t.units
    candidates = np.concatenate([candidates, np.ones(nc + ne, dtype=bool)])
    priority = np.concatenate([priority, g + np.arange(nc + ne)])
    p = np.concatenate([p, np.zeros(nc + ne)])
    p0 = p.copy()
    white = _whitening(p, n, data)
    r, jac = _residuals(p, n, data, white, extra)
    idx, dropped = select_identifiable(jac, names, priority, candidates, rank_tol)
    scale = 1.0 / np.linalg.norm(jac[:, idx], axis=0)  # Jacobi scaling
    cost = r @ r
    lam = 1e-6
    it = 0
    while it < max_iter:
        it += 1
        js = jac[:, idx] * scale
        a = js.T @ js
        step = np.linalg.solve(a + lam * np.diag(np.diag(a)), js.T @ r) * scale
        trial = p.copy()
        trial[idx] += step
        r_t, jac_t = _residuals(trial, n, data, white, extra)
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
    sv = np.linalg.svd(js / np.linalg.norm(js, axis=0), compute_uv=False)
    dof = r.size - idx.size
    chi2 = float(cost / dof) if dof > 0 else float("nan")
    cov = None
    if groups is not None:
        row_group = np.repeat(np.asarray(groups), r.size // len(groups))
        cov = _jackknife_covariance(js, r, row_group)
        if cov is not None and joint_errors is not None and free_orders:
            oc = _order_columns(p, n, data, white, extra, joint_errors, g + nc)
            sig_full = np.zeros(len(p))
            sig_full[idx] = np.sqrt(np.diag(cov)) * scale
            amp, k = [], g + nc
            for hs in joint_errors.harmonics.values():
                for i in range(len(hs)):
                    a2 = p[k + i] ** 2 + p[k + len(hs) + i] ** 2
                    s2 = sig_full[k + i] ** 2 + sig_full[k + len(hs) + i] ** 2
                    amp.append(a2 > FREE_ORDER_SNR**2 * s2 if s2 > 0 else False)
                k += 2 * len(hs)
            amp = np.array(amp, dtype=bool)
            if amp.any():
                c2 = _jackknife_covariance(np.concatenate([js, oc[:, amp]], axis=1), r, row_group)
                if c2 is not None:
                    cov = c2[: js.shape[1], : js.shape[1]]
    if cov is not None:
        cov = cov * np.outer(scale, scale)
    else:
        # Scaled by the a-posteriori variance factor (the reduced chi-square): honest both when the noise
        # was over-estimated (e.g. the pooled sigma also holds encoder noise) and when the model misfits.
        cov = np.linalg.inv(js.T @ js) * np.outer(scale, scale) * (chi2 if np.isfinite(chi2) and dof >= 10 else 1.0)
    sigma = np.sqrt(np.diag(cov))
    model = rigid.with_vector(p[:g])
    full_cov = np.zeros((len(p), len(p)))
    full_cov[np.ix_(idx, idx)] = cov
    if compliance is not None:
        sig = np.sqrt(np.diag(full_cov)[g : g + nc])
        model = model.with_compliance(compliance.compliance(p[g : g + nc].copy(), sig))
        if compliance.form == "catalogue" and model.dynamics is None:
            model = replace(model, dynamics=compliance.dynamics)
    if joint_errors is not None:
        e = slice(g + nc, g + nc + ne)
        model = model.with_joint_errors(joint_errors.errors(p[e].copy(), full_cov[e, e]))
    is_angle = np.concatenate([parameter_is_angle(n), np.zeros(nc, dtype=bool), np.ones(ne, dtype=bool)])
    return Identification(
        nominal=nominal,
        model=model,
        names=[names[k] for k in idx],
        index=idx,
        nominal_values=p0[idx],
        values=p[idx],
        sigma=sigma,
        covariance=cov,
        dropped=dropped,
        condition_number=float(sv[0] / sv[-1]),
        chi2_reduced=chi2,
        dof=dof,
        iterations=it,
        mode="poses" if isinstance(data, PoseSet) else "points",
        parameter_is_angle=is_angle[idx],
        units=[units[k] for k in idx],
        terms=compliance,
        vector=p,
        error_terms=joint_errors,
    )


def _order_columns(
    p: Array, n: int, data: PoseSet | PointSet, white: Array | None, extra: _Extra, terms: JointErrorTerms, start: int
) -> Array:
    """Unit-norm whitened Jacobian columns of each transmission-error term's order (frequency) at ``p``:
    d/dh of ``c cos(h q) + s sin(h q)`` times the joint's own column. ``start``: the terms' first index in p."""
    _, jac = _residuals(p, n, data, white, extra)
    rows = jac.shape[0] // data.joints.shape[0]
    cols, k = [], start
    for j, hs in terms.harmonics.items():
        q = np.repeat(data.joints[:, j - 1], rows)
        th = jac[:, 6 + 5 * (j - 1) + 4]
        for i, h in enumerate(hs):
            c, s_ = p[k + i], p[k + len(hs) + i]
            col = th * q * (-c * np.sin(h * q) + s_ * np.cos(h * q))
            cols.append(col / max(np.linalg.norm(col), 1e-300))
        k += 2 * len(hs)
    return np.column_stack(cols)


def _jackknife_covariance(jac: Array, r: Array, row_group: Array) -> Array | None:
    """Leave-one-group-out jackknife covariance of a least-squares solution, linearised at it:
    each group's removal moves the solution by ``(A - A_g)^-1 (b - b_g)`` (``A = J^T J``,
    ``b = J^T r``); the covariance is ``(G - 1) / G`` times the scatter of those moves. Robust to
    errors correlated within a group, which the model-based ``A^-1`` ignores. None when a group
    holds all the information about some parameter (its removal leaves A - A_g singular)."""
    a, b = jac.T @ jac, jac.T @ r
    labels = np.unique(row_group)
    moves = np.empty((labels.size, jac.shape[1]))
    for k, g in enumerate(labels):
        m = row_group == g
        jg = jac[m]
        try:
            moves[k] = np.linalg.solve(a - jg.T @ jg, b - jg.T @ r[m])
        except np.linalg.LinAlgError:
            return None
    d = moves - moves.mean(axis=0)
    return (labels.size - 1) / labels.size * (d.T @ d)


def fit_base_only(nominal: RobotModel, data: PoseSet | PointSet, max_iter: int = 30) -> RobotModel:
    """The nominal model with only its base fitted: the 'before calibration' model."""
    n = nominal.n_joints
    rigid = nominal.geometry()
    p = rigid.with_base(register_base(rigid, data)).vector()
    white = _whitening(p, n, data)
    idx = np.arange(6)
    scale = _column_scale(n)[idx]
    for _ in range(max_iter):
        r, jac = _residuals(p, n, data, white)
        step, *_ = np.linalg.lstsq(jac[:, idx] / scale, r, rcond=None)
        p[idx] += step / scale
        if np.max(np.abs(step)) < 1e-10:
            break
    return rigid.with_vector(p)


def predicted_position_rms(result: Identification, joints: Array) -> Array:
    """RMS position error (mm) that the parameter covariance alone predicts at each configuration."""
    joints = np.atleast_2d(joints)
    n = result.model.n_joints
    extra = result.extra(joints)
    p = result.vector if result.vector is not None else result.model.vector()
    _, jac = _model_jacobian(p, n, joints, extra)
    jp = jac[:, :3, result.index]
    return np.sqrt(np.einsum("nij,jk,nik->n", jp, result.covariance, jp))
