"""Pose planning: where to measure, and in which order.

1. Candidates: random configurations within the joint limits whose whole sweep stays within the
   limits and keeps the reflector in the tracker's view (a cone about the reflector's axis).
2. Selection by an observability index of the identification Jacobian (raw-point rows, scaled
   columns): O1 (Borm and Menq: geometric mean of the singular values over sqrt(M)) by default,
   O3 (smallest singular value) or O4 (noise amplification, s_min^2 / s_max). Greedy D-optimal
   addition, then exchange passes that keep swapping while the index improves.
3. Ordering to cut motion time: nearest neighbour, then 2-opt on the exact (asymmetric) travel
   times of a per-joint trapezoidal profile, slowest joint governing.

Units: rad, mm, s (rad/s, rad/s^2 for speeds and accelerations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from metrology.frames import Array
from metrology.identify import ANGLE_SCALE_MM, candidate_mask, select_identifiable
from metrology.kinematics import forward, pose_jacobian
from metrology.robot import RobotModel, parameter_is_angle

INDICES = ("O1", "O3", "O4")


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
    while sum(len(f) for f in found) < count and drawn < max_draws:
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


def _blocks(model: RobotModel, configs: Array, spec: SweepSpec) -> tuple[Array, Array]:
    """Per-configuration raw-point Jacobian blocks (K, 3m, L) over the identifiable columns."""
    k, n = len(configs), model.n_joints
    q = sweep_joints(configs, spec).reshape(-1, n)
    _, jac = pose_jacobian(model.vector(), n, q)
    jac = jac[:, :3, :].reshape(k, 3 * spec.points, -1)
    scale = np.where(parameter_is_angle(n), ANGLE_SCALE_MM, 1.0)
    jac = jac / scale
    idx, _ = select_identifiable(jac.reshape(-1, jac.shape[-1]) * scale, n, candidate_mask(model))
    return jac[:, :, idx], idx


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


def select(model: RobotModel, pool: Array, count: int, spec: SweepSpec, index: str = "O1", passes: int = 3) -> Array:
    """Indices into ``pool`` of ``count`` configurations that maximise the observability index."""
    if count > len(pool):
        raise ValueError(f"cannot select {count} configurations from a pool of {len(pool)}")
    blocks, _ = _blocks(model, pool, spec)
    info = np.einsum("kri,krj->kij", blocks, blocks)  # (K, L, L)
    lsz = blocks.shape[-1]
    a = np.eye(lsz) * 1e-6 * np.trace(info.sum(0)) / lsz
    chosen: list[int] = []
    free = np.ones(len(pool), dtype=bool)
    for _ in range(count):
        ainv = np.linalg.inv(a)
        gain = np.linalg.slogdet(np.eye(blocks.shape[1]) + blocks @ ainv @ np.swapaxes(blocks, 1, 2))[1]
        gain[~free] = -np.inf
        best = int(np.argmax(gain))
        chosen.append(best)
        free[best] = False
        a = a + info[best]

    def score(sel: list[int]) -> float:
        sv = np.linalg.svd(blocks[sel].reshape(-1, lsz), compute_uv=False)
        return index_value(sv, len(sel), index)

    current = score(chosen)
    rng = np.random.default_rng(0)
    for _ in range(passes):
        improved = False
        for pos in rng.permutation(count):
            for cand in rng.choice(np.nonzero(free)[0], size=min(24, int(free.sum())), replace=False):
                trial = chosen.copy()
                trial[pos] = int(cand)
                s = score(trial)
                if s > current * (1 + 1e-9):
                    free[chosen[pos]], free[cand] = True, False
                    chosen, current, improved = trial, s, True
                    break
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
