"""The body of ``POST /v1/jobs`` and the plan it becomes; a job's sweep tasks as stored (JSON)."""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

from service.sequencer.plan import AutoPlan, Plan, SweepPlan, SweepTask, TolerancePlan


class PlannedSet(BaseModel):
    model_config = ConfigDict(extra="forbid")
    count: int = Field(ge=3, le=2000)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    index: Literal["O1", "O3", "O4", "I", "spread"] = "O1"
    pool: int = Field(600, ge=10, le=20000)


class Configurations(BaseModel):
    """Either ``planned`` (the planner chooses) or ``joints_deg`` (first point of each sweep)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    planned: PlannedSet | None = None
    joints_deg: list[list[StrictFloat | StrictInt]] | None = Field(None, min_length=1, max_length=2000)

    @model_validator(mode="after")
    def _one(self) -> Configurations:
        if (self.planned is None) == (self.joints_deg is None):
            raise ValueError("give exactly one of planned or joints_deg")
        return self


class JobRequest(BaseModel):
    """The body of ``POST /v1/jobs``. Any other field is refused (422, naming it)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    robot: str = Field(max_length=64, description="the cell's robot model name (any other is refused with 409)")
    configurations: Configurations
    validation: Configurations | None = None
    sweep: SweepPlan = SweepPlan()
    settle_s: float = Field(0.2, ge=0.0, le=60.0)
    speed_deg_s: float = Field(30.0, gt=0.0, le=360.0)
    measure_retries: int = Field(3, ge=0, le=20)
    sweep_retries: int = Field(2, ge=0, le=10)
    tolerances: TolerancePlan = TolerancePlan()
    identification: Literal["points", "poses"] = "points"
    joint_noise_deg: float = Field(0.0, ge=0.0, le=1.0)
    model: Literal["geometric", "compliant", "joint-errors", "compliant+joint-errors", "auto"] = "auto"
    kind: Literal["calibration", "check"] = "calibration"  # check: a drift check against a stored model
    model_id: str | None = Field(None, min_length=1, max_length=36)  # the stored model a check measures against
    threshold_mm: float = Field(0.1, gt=0.0, le=100.0)  # a check's verdict: worst pose error to still be good

    @model_validator(mode="after")
    def _finite(self) -> JobRequest:
        """NaN and infinities in the nested plans (their models allow them) are refused too."""
        for name in ("sweep", "tolerances"):
            for key, v in getattr(self, name).model_dump().items():
                if isinstance(v, float) and not math.isfinite(v):
                    raise ValueError(f"{name}.{key} must be a finite number (NaN and infinity are not allowed)")
        return self

    def body_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()

    def plan(self, model_dict: dict[str, Any]) -> Plan:
        """The sequencer plan, with the cell's own robot model (limits always come from the cell)."""
        cal, val = self.configurations, self.validation
        auto = None
        planned = cal.planned or (val.planned if val is not None else None)
        if self.kind == "check":  # the runner plans a check's configurations for sensitivity
            planned = None
        if planned is not None:
            auto = AutoPlan(
                count=cal.planned.count if cal.planned else 3,
                validation_count=val.planned.count if val is not None and val.planned else 0,
                seed=planned.seed,
                index=planned.index,
                pool=max(planned.pool, planned.count),
            )
        return Plan(
            robot=model_dict,
            configurations_deg=cal.joints_deg,
            auto=auto,
            validation_deg=val.joints_deg if val is not None else None,
            sweep=self.sweep,
            settle_s=self.settle_s,
            speed_deg_s=self.speed_deg_s,
            measure_retries=self.measure_retries,
            sweep_retries=self.sweep_retries,
            tolerances=self.tolerances,
            identification=self.identification,
            joint_noise_deg=self.joint_noise_deg,
            kinematic_model=self.model,
            kind=self.kind,
            check_model_id=self.model_id,
            check_threshold_mm=self.threshold_mm,
            check_count=cal.planned.count if cal.planned and self.kind == "check" else 8,
        )


def tasks_to_json(tasks: list[SweepTask]) -> list[dict[str, Any]]:
    return [
        {
            "set": t.set,
            "id": t.id,
            "targets_deg": t.targets_deg.tolist(),
            "approach_deg": None if t.approach_deg is None else t.approach_deg.tolist(),
        }
        for t in tasks
    ]


def tasks_from_json(rows: list[dict[str, Any]]) -> list[SweepTask]:
    """Stored tasks; rows stored before the approach existed have none (they move straight in)."""
    return [
        SweepTask(
            r["set"],
            r["id"],
            np.array(r["targets_deg"], dtype=float),
            None if r.get("approach_deg") is None else np.array(r["approach_deg"], dtype=float),
        )
        for r in rows
    ]
