"""What a calibration run is: a plan (data, validated by pydantic) and its resolution into sweeps.

Interface units: degrees, degrees per second, millimetres, seconds.

**Unidirectional approach.** Every sweep's first point is approached with each joint coming from one
fixed side over its last ``sweep.pre_travel_deg`` (2 deg by default): the robot first moves to an
approach point, each joint ``pre_travel_deg`` short of its target on its side, then to the first
point. Joints 1..n-1 come moving in + (from below) unless ``sweep.approach`` says otherwise; the last
joint comes moving in the sweep's direction, so the sweep continues the approach. Backlash then
sits on the same side at every point of every sweep, calibration, validation and drift check
alike: a constant offset that calibration absorbs. So a calibrated model predicts the pose the robot
reaches when each joint comes from its configured side (docs/joints.md). The side is fixed per
joint for the whole plan, never flipped per configuration: a configuration whose approach point
leaves the joint limits is refused at planning, and the planner only proposes configurations that
leave room for it. The approach moves are planned (``SweepTask.approach_deg``), shown in the plan
and counted in the motion time estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, field_validator

from metrology import planning
from metrology.errors import InputError
from metrology.robot import RobotModel, builtin_model, check_joints, model_from_dict
from metrology.sweep import SweepTolerances

PRE_TRAVEL_DEG = 2.0


class SweepPlan(BaseModel):
    """Points per sweep and the step between them; direction +1 turns the last joint positively.

    ``pre_travel_deg``: the unidirectional approach (see the module docstring); 0 moves straight to the
    first point. ``approach``: the side each joint but the last comes from, +1 moving in + (from
    below), -1 moving in -; default all +1. The last joint always comes moving in ``direction``."""

    model_config = ConfigDict(extra="forbid")
    points: int = Field(6, ge=3, le=72)
    step_deg: float = Field(20.0, gt=0.0, le=120.0)
    direction: Literal[1, -1] = 1
    pre_travel_deg: float = Field(PRE_TRAVEL_DEG, ge=0.0, le=30.0)
    approach: list[Literal[1, -1]] | None = Field(None, min_length=1, max_length=12)

    def spec(self) -> planning.SweepSpec:
        return planning.SweepSpec(self.points, math.radians(self.step_deg) * self.direction)

    def approach_signs(self, n: int) -> np.ndarray:
        """(n,) the direction (+1/-1) each joint moves over its last ``pre_travel_deg`` into a sweep."""
        if self.approach is not None and len(self.approach) != n - 1:
            raise InputError("sweep.approach", f"needs {n - 1} signs (joints 1..{n - 1}), got {len(self.approach)}")
        signs = np.ones(n) if self.approach is None else np.array([*self.approach, 1], dtype=float)
        signs[-1] = self.direction
        return signs

    def approach_points(self, configs_rad: np.ndarray) -> np.ndarray | None:
        """(K, n) rad: where each approach starts, ``pre_travel_deg`` short of the configuration on each
        joint's side; None without a pre-travel."""
        if self.pre_travel_deg <= 0:
            return None
        q = np.atleast_2d(np.asarray(configs_rad, dtype=float))
        return q - self.approach_signs(q.shape[1]) * math.radians(self.pre_travel_deg)


class AutoPlan(BaseModel):
    """Ask the planner for configurations instead of listing them."""

    model_config = ConfigDict(extra="forbid")
    count: int = Field(56, ge=3, le=2000)
    validation_count: int = Field(56, ge=0, le=2000)
    pool: int = Field(600, ge=10, le=20000)
    # I: I-optimal, the mean predicted position variance; spread: each joint's angles cover its range evenly
    # (metrology.planning.spread), for the joint-error model, whose terms are functions of each joint's angle
    index: Literal["O1", "O3", "O4", "I", "spread"] = "O1"
    seed: int = 0
    tracker_at_mm: tuple[float, float, float] | None = None  # robot base frame; None: ask the cell
    half_angle_deg: float = Field(30.0, gt=0.0, le=90.0)  # the reflector's acceptance half-angle
    view_margin_deg: float = Field(5.0, ge=0.0, le=45.0)  # planned inside it, for the model's errors
    order: bool = True


class TolerancePlan(BaseModel):
    """Sweep checks; see metrology.sweep.SweepTolerances for what each bounds."""

    model_config = ConfigDict(extra="forbid")
    still_deg: float = Field(SweepTolerances.still_deg, gt=0)
    min_step_deg: float = Field(SweepTolerances.min_step_deg, gt=0)
    max_plane_rms_mm: float = Field(SweepTolerances.max_plane_rms_mm, gt=0)
    max_circle_rms_mm: float = Field(SweepTolerances.max_circle_rms_mm, gt=0)
    max_arc_error_mm: float = Field(SweepTolerances.max_arc_error_mm, gt=0)
    joint_error_deg: float = Field(SweepTolerances.joint_error_deg, ge=0)
    max_step_error_deg: float | None = Field(
        SweepTolerances.max_step_error_deg,
        gt=0,
        description="deprecated: the along-arc check as an angle, converted at each sweep's radius; "
        "replaces max_arc_error_mm when set",
    )
    spin_sigma_deg: float = Field(SweepTolerances.spin_sigma_deg, gt=0)

    def tolerances(self) -> SweepTolerances:
        return SweepTolerances(**self.model_dump())


class Plan(BaseModel):
    """A calibration run. Give ``configurations_deg`` (and ``validation_deg``) or ``auto``."""

    model_config = ConfigDict(extra="forbid")
    robot: str | dict[str, Any] = "ha06"
    # Strict numbers: "10" or true are refused, never turned into an angle the robot moves to.
    configurations_deg: list[list[StrictFloat | StrictInt]] | None = None
    validation_deg: list[list[StrictFloat | StrictInt]] | None = None
    auto: AutoPlan | None = None
    sweep: SweepPlan = SweepPlan()
    settle_s: float = Field(0.2, ge=0.0, le=60.0)
    speed_deg_s: float = Field(30.0, gt=0.0, le=360.0)
    measure_retries: int = Field(3, ge=0, le=20)
    sweep_retries: int = Field(2, ge=0, le=10)
    retry_delay_s: float = Field(0.2, ge=0.0, le=10.0)
    move_timeout_s: float = Field(120.0, gt=0.0)
    measure_timeout_s: float = Field(10.0, gt=0.0)
    tolerances: TolerancePlan = TolerancePlan()
    identification: Literal["points", "poses"] = "points"
    joint_noise_deg: float = Field(0.0, ge=0.0, le=1.0)  # read-back noise of the joint angles
    kinematic_model: Literal["geometric", "compliant", "joint-errors", "compliant+joint-errors", "auto"] = "auto"
    kind: Literal["calibration", "check"] = "calibration"  # check: measure against a stored model
    check_model_id: str | None = None
    check_threshold_mm: float = Field(0.1, gt=0.0, le=100.0)
    check_count: int = Field(8, ge=3, le=200)  # configurations a check plans when none are given

    @field_validator("configurations_deg", "validation_deg")
    @classmethod
    def _finite(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None:
            for i, row in enumerate(v):
                if not all(math.isfinite(x) for x in row):
                    raise ValueError(f"row {i} holds a non-finite angle")
        return v

    def model(self) -> RobotModel:
        if isinstance(self.robot, str):
            return builtin_model(self.robot)
        return model_from_dict(self.robot)


@dataclass(frozen=True)
class SweepTask:
    """One sweep to measure: which set it belongs to, its id, the target of every point (deg) and the
    approach point moved to before the first (deg; None: straight to the first point)."""

    set: Literal["calibration", "validation"]
    id: str
    targets_deg: np.ndarray  # (m, n)
    approach_deg: np.ndarray | None = None  # (n,)


@dataclass(frozen=True)
class ResolvedPlan:
    plan: Plan
    model: RobotModel
    tasks: list[SweepTask]
    planning_report: dict[str, Any]


def _tasks(
    kind: Literal["calibration", "validation"], prefix: str, configs_rad: np.ndarray, sweep: SweepPlan
) -> list[SweepTask]:
    q = np.degrees(planning.sweep_joints(configs_rad, sweep.spec()))
    pre = sweep.approach_points(configs_rad) if len(configs_rad) else None
    return [
        SweepTask(kind, f"{prefix}-{i + 1:03d}", q[i], None if pre is None else np.degrees(pre[i]))
        for i in range(len(q))
    ]


def check_approach(model: RobotModel, configs_rad: np.ndarray, sweep: SweepPlan, field: str) -> None:
    """Refuse configurations whose approach point leaves the joint limits (InputError naming the row,
    the joint and the side); the side is fixed per joint for the whole plan."""
    pre = sweep.approach_points(configs_rad)
    if pre is None or not len(pre):
        return
    lim = model.limits
    signs = sweep.approach_signs(model.n_joints)
    for i, row in enumerate(pre):
        bad = np.flatnonzero(~((row >= lim[:, 0] - 1e-12) & (row <= lim[:, 1] + 1e-12)))
        if bad.size:
            j = int(bad[0])
            side = "below" if signs[j] > 0 else "above"
            raise InputError(
                f"{field}[{i}]",
                f"joint {j + 1} at {math.degrees(configs_rad[i][j]):.3f} deg leaves no room for its "
                f"{sweep.pre_travel_deg:g} deg approach from {side} (limits "
                f"{math.degrees(lim[j, 0]):g}..{math.degrees(lim[j, 1]):g} deg): move the configuration, "
                f"or set sweep.approach for joint {j + 1} (the side holds for the whole plan)",
            )


def approach_time_s(
    configs_rad: np.ndarray, sweep: SweepPlan, speed: np.ndarray, accel: np.ndarray, start: np.ndarray | None = None
) -> float:
    """Extra motion time (s) the approach moves add to visiting ``configs_rad`` in order: from each
    sweep's start (the previous sweep's end) via the approach point, against straight there."""
    pre = sweep.approach_points(configs_rad)
    if pre is None or not len(configs_rad):
        return 0.0
    spec = sweep.spec()
    ends = configs_rad.copy()
    ends[:, -1] += spec.offsets()[-1]
    prev = np.concatenate([(configs_rad[:1] if start is None else np.atleast_2d(start)), ends[:-1]])
    via = planning.travel_time(prev, pre, speed, accel) + planning.travel_time(pre, configs_rad, speed, accel)
    return float(np.sum(via - planning.travel_time(prev, configs_rad, speed, accel)))


def resolve(
    plan: Plan, tracker_at_mm: tuple[float, float, float] | None = None, start_deg: np.ndarray | None = None
) -> ResolvedPlan:
    """Turn a plan into concrete sweeps, checking every target against the joint limits first.

    ``tracker_at_mm`` (robot base frame) is the cell's own knowledge of the tracker, used when
    the plan's auto request does not give one.
    """
    model = plan.model()
    spec = plan.sweep.spec()
    plan.sweep.approach_signs(model.n_joints)  # the approach sides fit the robot
    report: dict[str, Any] = {}
    explicit_val = plan.validation_deg is not None
    val = np.radians(np.array(plan.validation_deg or [], dtype=float)).reshape(-1, model.n_joints)
    if plan.configurations_deg is not None:
        cal = np.radians(np.array(plan.configurations_deg, dtype=float)).reshape(-1, model.n_joints)
        if plan.auto is not None and plan.auto.validation_count and not explicit_val:
            val = random_configurations(
                model, plan.auto, spec, tracker_at_mm, plan.auto.validation_count, plan.sweep.pre_travel_deg
            )
    elif plan.auto is not None:
        cal, planned_val, report = auto_configurations(
            model, plan.auto, spec, tracker_at_mm, start_deg, plan.speed_deg_s, plan.sweep
        )
        if not explicit_val:
            val = planned_val
    else:
        raise InputError("plan", "give configurations_deg or auto")
    for name, configs in (("configurations_deg", cal), ("validation_deg", val)):
        if len(configs):
            check_joints(model, planning.sweep_joints(configs, spec).reshape(-1, model.n_joints), name)
            check_approach(model, configs, plan.sweep, name)
    tasks = _tasks("calibration", "Q1", cal, plan.sweep) + _tasks("validation", "Q2", val, plan.sweep)
    return ResolvedPlan(plan, model, tasks, report)


def margin_rad(pre_travel_deg: float) -> float:
    """The planner's margin from the joint limits: its usual 5 deg, or room for the approach."""
    return math.radians(max(5.0, pre_travel_deg + 1.0))


def _view(auto: AutoPlan, tracker_at_mm: tuple[float, float, float] | None) -> planning.View:
    at = auto.tracker_at_mm or tracker_at_mm
    if at is None:
        raise InputError("auto.tracker_at_mm", "the tracker's position is needed for line of sight")
    half = max(auto.half_angle_deg - auto.view_margin_deg, 1.0)
    return planning.View(tuple(float(v) for v in at), math.radians(half))


def random_configurations(
    model: RobotModel,
    auto: AutoPlan,
    spec: planning.SweepSpec,
    tracker_at_mm: tuple[float, float, float] | None,
    count: int,
    pre_travel_deg: float = PRE_TRAVEL_DEG,
) -> np.ndarray:
    """``count`` random feasible configurations (rad), e.g. a validation set, with room for the approach."""
    rng = np.random.default_rng([auto.seed, 1])
    return planning.candidates(model, count, spec, _view(auto, tracker_at_mm), rng, margin_rad(pre_travel_deg))


def auto_configurations(
    model: RobotModel,
    auto: AutoPlan,
    spec: planning.SweepSpec,
    tracker_at_mm: tuple[float, float, float] | None,
    start_deg: np.ndarray | None,
    speed_deg_s: float,
    sweep: SweepPlan | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Planned calibration configurations and random validation ones (rad), with a report. The motion
    times count the approach moves of ``sweep`` (default: the default sweep's, in ``spec``'s direction)."""
    if sweep is None:
        sweep = SweepPlan(direction=1 if spec.step >= 0 else -1)
    rng = np.random.default_rng(auto.seed)
    view = _view(auto, tracker_at_mm)
    pool = planning.candidates(
        model, auto.pool + auto.validation_count, spec, view, rng, margin_rad(sweep.pre_travel_deg)
    )
    pool, val = pool[: auto.pool], pool[auto.pool :]
    if auto.index == "spread":
        sel = planning.spread(pool, auto.count, np.random.default_rng([auto.seed, 2]))
    else:
        sel = planning.select(model, pool, auto.count, spec, auto.index)
    shown = auto.index if auto.index in planning.INDICES else "O1"  # the index reported
    cal = pool[sel]
    random_index = [
        planning.observability(model, pool[rng.choice(len(pool), auto.count, replace=False)], spec, shown)
        for _ in range(20)
    ]
    speed = np.full(model.n_joints, math.radians(speed_deg_s))
    accel = speed * 2.0
    start = None if start_deg is None else np.radians(start_deg)

    def tour(c: np.ndarray) -> float:
        return planning.tour_time(c, spec, speed, accel, start) + approach_time_s(c, sweep, speed, accel, start)

    given = tour(cal)
    if auto.order:
        perm, _ = planning.order(cal, spec, speed, accel, start)
        cal = cal[perm]
        planned = tour(cal)
    else:
        planned = given
    shuffled = [tour(cal[rng.permutation(len(cal))]) for _ in range(20)]
    report = {
        "criterion": auto.index,
        "index": shown,
        "index_planned": planning.observability(model, cal, spec, shown),
        "index_random_mean": float(np.mean(random_index)),
        "motion_time_planned_s": planned,
        "motion_time_selected_order_s": given,
        "motion_time_random_order_mean_s": float(np.mean(shuffled)),
        "approach_time_s": approach_time_s(cal, sweep, speed, accel, start),  # included in the times above
        "pre_travel_deg": sweep.pre_travel_deg,
        "approach_signs": [int(v) for v in sweep.approach_signs(model.n_joints)],
    }
    return cal, val, report
