"""Pose planning: where to measure, and in which order.

1. Candidates: random configurations within the joint limits whose whole sweep stays within the
   limits and keeps the reflector in the tracker's view (a cone about the reflector's axis).
2. Selection from the pool by a criterion on the identification Jacobian (raw-point rows, scaled
   columns, optionally whitened by the expected point and joint noise): an observability index,
   O1 (Borm and Menq: geometric mean of the singular values over sqrt(M), i.e. D-optimality) by
   default, O3 (smallest singular value) or O4 (noise amplification, s_min^2 / s_max); or I, the
   least mean predicted position variance over a sample of the feasible workspace. Greedy
   D-optimal addition, then exchange passes that swap each chosen configuration for the pool's
   best replacement while the criterion improves.
3. Ordering to cut motion time: nearest neighbour, then 2-opt on the exact (asymmetric) travel
   times of a per-joint trapezoidal profile, slowest joint governing.

Units: rad, mm, s (rad/s, rad/s^2 for speeds and accelerations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from metrology.frames import Array
from metrology.identify import ANGLE_SCALE_MM, candidate_mask, priority_order, select_identifiable
from metrology.kinematics import forward, pose_jacobian
from metrology.robot import RobotModel, parameter_is_angle, parameter_names

INDICES = ("O1", "O3", "O4")  # observability indices
_RANK_SAMPLE = 100  # configurations used to choose the identifiable columns
CRITERIA = (*INDICES, "I")  # what select() can maximise; "I": I-optimal (mean position variance)


@dataclass(frozen=True)
class SweepSpec:
    """A sweep of the last joint: ``points`` points, ``step`` rad apart (sign = direction)."""

    points: int = 6
    step: float = math.radians(20.0)

    def offsets(self) -> Array:
        return self.step * np.arange(self.points)


@dataclass(frozen=True)
class View:
    """Line of sight to a tracker at ``tracker_xyz`` (mm, robot base frame).

    The reflector faces along ``axis`` of {E} (default its z, the last joint's axis, so it keeps
    facing the tracker while the joint turns); it is seen while the tracker lies within
    ``half_angle`` rad of that axis and between ``min_range`` and ``max_range`` mm.
    """

    tracker_xyz: tuple[float, float, float]
    half_angle: float = math.radians(30.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    min_range: float = 500.0
    max_range: float = 20000.0


def sweep_joints(configs: Array, spec: SweepSpec) -> Array:
    """Joint vectors of every point of the sweeps at ``configs`` (K, n) -> (K, m, n)."""
    q = np.repeat(np.atleast_2d(configs)[:, None, :], spec.points, axis=1)
    q[..., -1] += spec.offsets()
    return q


def view_angle(poses: Array, tracker_xyz, axis=(0.0, 0.0, 1.0)) -> Array:
    """Angle (rad) between the reflector's axis (``axis`` in {E}) and the line to the tracker, for
    {E} poses (..., 4, 4) in the tracker's frame of reference; NaN where they coincide."""
    to_tracker = np.asarray(tracker_xyz, dtype=float) - poses[..., :3, 3]
    dist = np.linalg.norm(to_tracker, axis=-1)
    facing = poses[..., :3, :3] @ np.asarray(axis, dtype=float)
    facing = facing / np.linalg.norm(facing, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("...i,...i->...", facing, to_tracker) / dist
    return np.where(dist > 1e-9, np.arccos(np.clip(cos, -1.0, 1.0)), np.nan)


def in_view(poses: Array, view: View) -> Array:
    """Whether the reflector at each {E} pose (..., 4, 4) sees the tracker (same frame)."""
    dist = np.linalg.norm(np.asarray(view.tracker_xyz) - poses[..., :3, 3], axis=-1)
    angle = view_angle(poses, view.tracker_xyz, view.axis)
    return (angle <= view.half_angle) & (dist >= view.min_range) & (dist <= view.max_range)


def feasible(model: RobotModel, configs: Array, spec: SweepSpec, view: View | None) -> Array:
    """(K,) whether each configuration's whole sweep is within limits and in view."""
    q = sweep_joints(configs, spec)
    lim = model.limits
    ok = np.all((q >= lim[:, 0]) & (q <= lim[:, 1]), axis=(1, 2))
    if view is not None:
        k, m, n = q.shape
        poses = forward(model.with_base(np.zeros(6)), q.reshape(-1, n)).reshape(k, m, 4, 4)
        ok &= np.all(in_view(poses, view), axis=1)
    return ok


def spread_cost(configs: Array, lo: Array, hi: Array) -> Array:
    """How unevenly configurations (..., K, n) cover each joint's range [lo, hi] (n,): the sum over the
    joints of the squared gaps between the sorted angles, the range's ends included, in units of the
    range. (K + 1) gaps of 1/(K + 1) each, n / (K + 1) in all, is the least there is."""
    x = (np.asarray(configs, dtype=float) - lo) / np.maximum(hi - lo, 1e-12)
    x = np.sort(np.clip(x, 0.0, 1.0), axis=-2)
    pad = np.ones(x.shape[:-2] + (1, x.shape[-1]))
    gaps = np.diff(np.concatenate([0.0 * pad, x, pad], axis=-2), axis=-2)
    return np.sum(gaps**2, axis=(-2, -1))


def spread(pool: Array, count: int, rng: np.random.Generator, passes: int = 10) -> Array:
    """Indices into ``pool`` (feasible configurations, rad) of ``count`` of them whose angles cover every
    joint's range evenly (a Latin-hypercube-like design, :func:`spread_cost`), for models whose terms
    are functions of each joint's own angle (transmission errors): a joint held still through a sweep
    is seen at one angle per configuration, and evenly spread angles pin a periodic error of that joint
    down best between them (no wide gaps where it is unconstrained). Random start, then exchange
    passes: each chosen configuration in turn is swapped for the pool's best replacement while that
    lowers the cost (exact: the cost of every candidate is computed, gap by gap)."""
    pool = np.asarray(pool, dtype=float)
    if count > len(pool):
        raise ValueError(f"cannot select {count} configurations from a pool of {len(pool)}")
    lo, hi = pool.min(axis=0), pool.max(axis=0)
    x = (pool - lo) / np.maximum(hi - lo, 1e-12)  # (P, n) in units of each joint's range
    n = x.shape[1]
    chosen = rng.choice(len(pool), count, replace=False)
    is_free = np.ones(len(pool), dtype=bool)
    is_free[chosen] = False
    cols = np.arange(n)
    current = float(spread_cost(x[chosen], 0.0, 1.0))
    for _ in range(passes):
        improved = False
        for pos in range(count):
            rest = np.sort(x[np.delete(chosen, pos)], axis=0)
            edges = np.concatenate([np.zeros((1, n)), rest, np.ones((1, n))])  # (count + 1, n)
            gaps = np.diff(edges, axis=0)
            base = float(np.sum(gaps**2))
            free = np.nonzero(is_free)[0]
            k = np.stack([np.searchsorted(edges[:, j], x[free, j], side="right") for j in cols], axis=1)
            k = np.clip(k, 1, count)  # the gap (k - 1 .. k) each candidate's angle falls in
            left, right = edges[k - 1, cols], edges[k, cols]
            y = x[free]
            cost = base + np.sum((y - left) ** 2 + (right - y) ** 2 - (right - left) ** 2, axis=1)
            best = int(np.argmin(cost))
            if cost[best] < current - 1e-12:
                is_free[chosen[pos]], is_free[free[best]] = True, False
                chosen[pos] = free[best]
                current, improved = float(cost[best]), True
        if not improved:
            break
    return chosen


def candidates(
    model: RobotModel,
    count: int,
    spec: SweepSpec,
    view: View | None,
    rng: np.random.Generator,
    margin: float = math.radians(5.0),
    max_draws: int = 200_000,
) -> Array:
    """``count`` feasible random configurations (rad); raises if too few are found."""
    lim = model.limits
    lo, hi = lim[:, 0] + margin, lim[:, 1] - margin
    hi = hi.copy()
    hi[-1] -= max(spec.offsets().max(), 0.0)
    lo = lo.copy()
    lo[-1] -= min(spec.offsets().min(), 0.0)
    found: list[Array] = []
    drawn = 0
    while (have := sum(len(f) for f in found)) < count and drawn < max_draws:
        if drawn and _hopeless(have, drawn, count, max_draws):
            break
        batch = rng.uniform(lo, hi, (4096, model.n_joints))
        drawn += len(batch)
        found.append(batch[feasible(model, batch, spec, view)])
    pool = np.concatenate(found) if found else np.zeros((0, model.n_joints))
    if len(pool) < count:
        raise ValueError(
            f"only {len(pool)} of {count} configurations keep the reflector in view "
            f"after {drawn} draws; move the tracker or widen the view cone"
        )
    return pool[:count]


def _hopeless(found: int, drawn: int, count: int, max_draws: int) -> bool:
    """Whether even a generous upper bound on the feasible rate seen so far (about 99.9 %, Poisson)
    could not reach ``count`` within ``max_draws``: then stop drawing and say so at once."""
    upper_rate = (found + 3.0 * math.sqrt(found + 1.0) + 7.0) / drawn
    return upper_rate * max_draws < count


def _column_scale(n: int) -> Array:
    return np.where(parameter_is_angle(n), ANGLE_SCALE_MM, 1.0)


@dataclass(frozen=True)
class Noise:
    """What the planner may assume about the measurements, to weigh the candidates by.

    Per-axis point noise ``sigma_mm + sigma_mm_per_m * range`` (range in metres from
    ``tracker_xyz``, mm in the robot base frame; needed only with ``sigma_mm_per_m``), and
    read-back noise ``joint_sigma`` (rad) on every joint angle, which moves a point by
    ``J_q dq`` (the errors-in-variables weighting of :mod:`metrology.identify`).
    """

    sigma_mm: float = 0.01
    sigma_mm_per_m: float = 0.0
    joint_sigma: float = 0.0
    tracker_xyz: tuple[float, float, float] | None = None


def _blocks(model: RobotModel, configs: Array, spec: SweepSpec, noise: Noise | None = None) -> tuple[Array, Array]:
    """Per-configuration raw-point Jacobian blocks (K, 3m, L) over the identifiable columns (scaled),
    whitened by ``noise`` if given (else for unit isotropic noise)."""
    k, n = len(configs), model.n_joints
    q = sweep_joints(configs, spec).reshape(-1, n)
    t, jac = pose_jacobian(model.vector(), n, q)
    full = jac
    jac = jac[:, :3, :].reshape(k, 3 * spec.points, -1)
    scale = _column_scale(n)
    jac = jac / scale
    # Which parameters are identifiable is structural: a sample of the configurations tells.
    sample = jac[:: max(1, k // _RANK_SAMPLE)]
    idx, _ = select_identifiable(
        sample.reshape(-1, jac.shape[-1]) * scale, parameter_names(n), priority_order(n), candidate_mask(model)
    )
    blocks = jac[:, :, idx]
    if noise is None:
        return blocks, idx
    sigma = np.full(len(q), noise.sigma_mm, dtype=float)
    if noise.sigma_mm_per_m:
        if noise.tracker_xyz is None:
            raise ValueError("Noise.sigma_mm_per_m needs tracker_xyz")
        sigma += noise.sigma_mm_per_m * np.linalg.norm(t[:, :3, 3] - np.asarray(noise.tracker_xyz), axis=1) / 1000.0
    cov = sigma[:, None, None] ** 2 * np.eye(3)
    if noise.joint_sigma:
        jq = full[:, :3, [6 + 5 * i + 4 for i in range(n)]]  # d position / d q_i: the theta_i columns
        cov = cov + noise.joint_sigma**2 * jq @ np.swapaxes(jq, 1, 2)
    white = np.linalg.inv(np.linalg.cholesky(cov))  # (K m, 3, 3)
    pts = blocks.reshape(k * spec.points, 3, -1)
    return (white @ pts).reshape(blocks.shape), idx


def _position_weight(model: RobotModel, workspace: Array, idx: Array) -> Array:
    """W = mean of J^T J over ``workspace`` (position rows, scaled columns ``idx``): tr(W C) is the
    mean squared position error there for a parameter covariance C (scaled units)."""
    n = model.n_joints
    _, jac = pose_jacobian(model.vector(), n, np.atleast_2d(workspace))
    jp = jac[:, :3, idx] / _column_scale(n)[idx]
    return np.einsum("vri,vrj->ij", jp, jp) / len(jp)


def index_value(sv: Array, measurements: int, index: str = "O1") -> float:
    """Observability index from the singular values of the scaled Jacobian."""
    if index == "O1":
        return float(np.exp(np.mean(np.log(sv))) / math.sqrt(measurements))
    if index == "O3":
        return float(sv.min())
    if index == "O4":
        return float(sv.min() ** 2 / sv.max())
    raise ValueError(f"unknown observability index {index!r}; expected one of {INDICES}")


def observability(model: RobotModel, configs: Array, spec: SweepSpec, index: str = "O1") -> float:
    """Observability index of measuring sweeps at ``configs`` with ``model``."""
    blocks, _ = _blocks(model, configs, spec)
    sv = np.linalg.svd(blocks.reshape(-1, blocks.shape[-1]), compute_uv=False)
    return index_value(sv, len(configs), index)


def position_error_floor(
    model: RobotModel, configs: Array, spec: SweepSpec, workspace: Array, noise: Noise | None = None
) -> float:
    """RMS position error of {E}'s origin over ``workspace`` that calibrating from sweeps at
    ``configs`` leaves, linearised: sqrt(tr(W (J^T J)^-1)); mm with ``noise``, else per unit of an
    isotropic point noise."""
    blocks, idx = _blocks(model, configs, spec, noise)
    a = np.einsum("kri,krj->ij", blocks, blocks)
    w = _position_weight(model, workspace, idx)
    return float(math.sqrt(np.trace(w @ np.linalg.inv(a))))


class _Criterion:
    """A selection criterion on the information matrix A = sum of the chosen blocks' B^T B.

    ``score(a)`` is to be maximised. ``upper(a, x)`` bounds ``score(a + B_k^T B_k)`` from above for
    every candidate k cheaply (``x``: the blocks as (K r, L)), so an exchange step evaluates the exact
    score only for candidates whose bound beats the best found so far.
    """

    def __init__(self, index: str, w: Array | None) -> None:
        self.index, self.w = index, w

    def score(self, a: Array) -> Array:
        """Scores of one (L, L) or a stack (T, L, L) of information matrices."""
        if self.index == "O1":
            return _logdet(a)
        if self.index == "I":
            return -np.einsum("ij,...ji->...", self.w, np.linalg.inv(a))
        ev = np.linalg.eigvalsh(a)
        if self.index == "O3":
            return ev[..., 0]
        return ev[..., 0] / np.sqrt(ev[..., -1])  # O4 = s_min^2 / s_max = l_min / sqrt(l_max)

    def upper(self, a: Array, info: Array, x: Array, rows: int) -> Array:
        if self.index in ("O1", "I"):
            ai = np.linalg.inv(a)
            # O1: logdet(A + B^T B) - logdet(A) = logdet(I + G) <= r log(1 + tr(G) / r) (log is concave),
            #     G = B A^-1 B^T of rank r <= min(rows, L), tr(G) = tr(A^-1 B^T B).
            # I: tr(W A^-1) - tr(W (A + B^T B)^-1) = tr((I + G)^-1 H) <= tr(H) = tr(A^-1 W A^-1 B^T B).
            m = ai if self.index == "O1" else ai @ self.w @ ai
            tr = info.reshape(len(info), -1) @ m.ravel()
            if self.index == "O1":
                r = min(rows, len(a))
                tr = r * np.log1p(np.maximum(tr, 0.0) / r)
            return self.score(a) + tr
        # O3/O4: l_min(A + B^T B) <= l_min(V^T (A + B^T B) V) for the orthonormal V of A's two smallest
        # eigenvectors (Cauchy interlacing), in closed form for 2 x 2; l_max only grows.
        ev, vec = scipy.linalg.eigh(a, driver="evr", check_finite=False)
        p = x @ np.ascontiguousarray(vec[:, :2])
        p0, p1 = p[:, 0].reshape(-1, rows), p[:, 1].reshape(-1, rows)
        c00, c11 = (p0 * p0).sum(1) + ev[0], (p1 * p1).sum(1) + ev[1]
        c01 = (p0 * p1).sum(1)
        lmin = 0.5 * (c00 + c11) - np.sqrt(0.25 * (c00 - c11) ** 2 + c01**2)
        return lmin if self.index == "O3" else lmin / math.sqrt(ev[-1])


def _best_addition(
    crit: _Criterion, a: Array, info: Array, x: Array, rows: int, free: Array, floor: float, chunk: int = 8
) -> tuple[int, float]:
    """The free candidate whose addition to ``a`` scores highest, if it beats ``floor``; else (-1, floor)."""
    ub = crit.upper(a, info, x, rows)
    ub[~free] = -np.inf
    order = np.argsort(-ub)
    best, best_score = -1, floor
    for start in range(0, int(free.sum()), chunk):
        ks = order[start : start + chunk]
        if ub[ks[0]] <= best_score:
            break
        s = crit.score(a + info[ks])
        i = int(np.argmax(s))
        if s[i] > best_score:
            best, best_score = int(ks[i]), float(s[i])
    return best, best_score


def _logdet(a: Array) -> Array:
    return 2.0 * np.log(np.diagonal(np.linalg.cholesky(a), axis1=-2, axis2=-1)).sum(-1)


def _greedy_d(info: Array, count: int, a0: Array, chunk: int = 8) -> list[int]:
    """Greedy D-optimal addition from ``a0``, lazily: logdet of a sum of PSD matrices is submodular,
    so a candidate's gain at an earlier step bounds its gain now, and only the candidates whose old
    gain beats the best fresh one are evaluated again."""
    a = a0.copy()
    stale = _logdet(a + info) - _logdet(a)
    free = np.ones(len(info), dtype=bool)
    chosen: list[int] = []
    for _ in range(count):
        base = _logdet(a)
        bound = np.where(free, stale, -np.inf)
        while True:
            cand = np.argsort(-bound)[:chunk]
            cand = cand[np.isfinite(bound[cand])]
            fresh = _logdet(a + info[cand]) - base
            stale[cand] = bound[cand] = fresh
            i = int(np.argmax(fresh))
            others = bound.copy()
            others[cand] = -np.inf
            if fresh[i] >= others.max():
                break
        best = int(cand[i])
        chosen.append(best)
        free[best] = False
        a = a + info[best]
    return chosen


def select(
    model: RobotModel,
    pool: Array,
    count: int,
    spec: SweepSpec,
    index: str = "O1",
    passes: int = 5,
    workspace: Array | None = None,
    noise: Noise | None = None,
) -> Array:
    """Indices into ``pool`` of ``count`` configurations that maximise the criterion ``index``.

    ``index``: an observability index (``INDICES``: O1, the D-optimal design, by default; O3; O4), or
    ``"I"``, I-optimality: the least mean predicted position variance of {E}'s origin over
    ``workspace`` (configurations, rad; default the pool, a sample of the feasible workspace),
    i.e. tr(W A^-1) with W the mean of J^T J there. ``noise`` weighs every point by the noise it
    will carry (default: the same for all), so quieter configurations count for more.

    Greedy D-optimal addition, then up to ``passes`` exchange passes: each chosen configuration in
    turn is swapped for the pool's best replacement while the criterion improves (rank-3m updates;
    candidates are pruned by a cheap upper bound of the criterion, so the search is exact).
    """
    if index not in CRITERIA:
        raise ValueError(f"unknown selection criterion {index!r}; expected one of {CRITERIA}")
    if count > len(pool):
        raise ValueError(f"cannot select {count} configurations from a pool of {len(pool)}")
    blocks, idx = _blocks(model, pool, spec, noise)
    k, rows, lsz = blocks.shape
    x = blocks.reshape(-1, lsz)
    info = np.einsum("kri,krj->kij", blocks, blocks)  # (K, L, L)
    reg = np.eye(lsz) * 1e-9 * np.trace(info.mean(0)) / lsz
    chosen = _greedy_d(info, count, reg * 1e3)
    free = np.ones(k, dtype=bool)
    free[chosen] = False
    w = _position_weight(model, pool if workspace is None else workspace, idx) if index == "I" else None
    crit = _Criterion(index, w)
    for _ in range(passes):
        a = reg + info[chosen].sum(0)
        current = float(crit.score(a))
        improved = False
        for pos in range(count):
            j = chosen[pos]
            aj = a - info[j]
            tol = 1e-9 * abs(current) + 1e-12
            cand, s = _best_addition(crit, aj, info, x, rows, free, current + tol)
            if cand >= 0:
                free[j], free[cand] = True, False
                chosen[pos] = cand
                a, current, improved = aj + info[cand], s, True
        if not improved:
            break
    return np.array(chosen)


def travel_time(a: Array, b: Array, speed: Array, accel: Array) -> Array:
    """Time (s) to move from joint vectors ``a`` to ``b`` (broadcast), slowest joint governing."""
    dist = np.abs(np.asarray(b) - np.asarray(a))
    speed, accel = np.asarray(speed, dtype=float), np.asarray(accel, dtype=float)
    ramp = speed**2 / accel
    t = np.where(dist < ramp, 2.0 * np.sqrt(dist / accel), dist / speed + speed / accel)
    return t.max(axis=-1)


def _tour_time(cost: Array, order: Array, start_cost: Array) -> float:
    return float(start_cost[order[0]] + cost[order[:-1], order[1:]].sum())


def order(
    configs: Array, spec: SweepSpec, speed: Array, accel: Array, start: Array | None = None
) -> tuple[Array, float]:
    """Visiting order minimising total travel time between sweeps, and that time (s).

    Travel runs from the end of one sweep to the start of the next; ``start`` is the robot's
    joint vector before the first move (default: the first configuration).
    """
    k = len(configs)
    ends = configs.copy()
    ends[:, -1] += spec.offsets()[-1]
    cost = travel_time(ends[:, None, :], configs[None, :, :], speed, accel)
    s0 = configs[0] if start is None else np.asarray(start)
    start_cost = travel_time(s0[None, :], configs, speed, accel)
    # Nearest neighbour from the start.
    tour = [int(np.argmin(start_cost))]
    free = np.ones(k, dtype=bool)
    free[tour[0]] = False
    for _ in range(k - 1):
        c = np.where(free, cost[tour[-1]], np.inf)
        nxt = int(np.argmin(c))
        tour.append(nxt)
        free[nxt] = False
    t = np.array(tour)
    best = _tour_time(cost, t, start_cost)
    improved = True
    while improved:
        improved = False
        for i in range(k - 1):
            for j in range(i + 1, k):
                trial = t.copy()
                trial[i : j + 1] = trial[i : j + 1][::-1]
                tt = _tour_time(cost, trial, start_cost)
                if tt < best - 1e-9:
                    t, best, improved = trial, tt, True
    return t, best


def tour_time(configs: Array, spec: SweepSpec, speed: Array, accel: Array, start: Array | None = None) -> float:
    """Total travel time (s) visiting ``configs`` in the given order."""
    ends = configs.copy()
    ends[:, -1] += spec.offsets()[-1]
    s0 = configs[0] if start is None else np.asarray(start)
    first = travel_time(s0, configs[0], speed, accel)
    return float(first + travel_time(ends[:-1], configs[1:], speed, accel).sum())
