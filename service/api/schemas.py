"""Response models: one family per resource."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class DeviceOut(BaseModel):
    driver: str
    state: str


class Ready(BaseModel):
    ready: bool
    database: bool
    robot: DeviceOut
    tracker: DeviceOut


class CellOut(BaseModel):
    name: str
    robot: DeviceOut
    tracker: DeviceOut
    tracker_at_mm: list[float] | None
    model: dict[str, Any] = Field(description="the cell's robot model, arcpose.robot/1")
    current_job: str | None


class RobotSummary(BaseModel):
    name: str
    joints: int
    cell: bool = Field(description="whether this is the cell's robot")


class RobotList(BaseModel):
    items: list[RobotSummary]


class Counter(BaseModel):
    index: int
    total: int


class Progress(BaseModel):
    configuration: Counter
    point: Counter | None = None
    sweep: str | None = None
    eta_s: float | None = None


class JobOut(BaseModel):
    id: str
    cell: str
    robot: str
    state: str
    progress: Progress
    error: str | None
    created_by: str
    created_at: str
    updated_at: str
    started_at: str | None
    finished_at: str | None
    model_id: str | None


class JobPage(BaseModel):
    items: list[JobOut]
    total: int
    limit: int
    offset: int


class PointOut(BaseModel):
    id: int
    set: str
    sweep: str
    point: int
    pass_: int = Field(alias="pass")
    attempt: int
    joints_deg: list[float]
    xyz_mm: list[float]
    measured_at: str | None

    model_config = {"populate_by_name": True}


class PointPage(BaseModel):
    items: list[PointOut]
    total: int
    limit: int
    offset: int


class PoseOut(BaseModel):
    sweep: str
    set: str
    pass_: int = Field(alias="pass")
    joints_deg: list[float]
    position_mm: list[float]
    rotation: list[list[float]]
    radius_mm: float
    rms_mm: float
    plane_rms_mm: float
    circle_rms_mm: float

    model_config = {"populate_by_name": True}


class PoseList(BaseModel):
    items: list[PoseOut]


class ResultOut(BaseModel):
    job_id: str
    model_id: str | None
    model: dict[str, Any] = Field(description="the calibrated model, arcpose.robot/1 (a check: the model checked)")
    report: dict[str, Any] = Field(description="arcpose.report/1 (empty for a check)")
    check: dict[str, Any] | None = Field(None, description="a check job's arcpose.check/1 document")


class ReportIndex(BaseModel):
    job_id: str
    files: list[str]


class ModelOut(BaseModel):
    id: str
    name: str
    source: str
    created_at: str | None
    model: dict[str, Any]
    statistics: dict[str, Any] | None


class ModelPage(BaseModel):
    items: list[ModelOut]
    total: int
    limit: int
    offset: int


class CalibrationOut(BaseModel):
    model_id: str
    model: dict[str, Any]
    statistics: dict[str, Any]
    report: dict[str, Any]


class PoseDoc(BaseModel):
    id: str | None = None
    joints_deg: list[float]
    position_mm: list[float]
    rotation: list[list[float]]
    euler_xyz_deg: list[float]
    radius_mm: float | None = None
    rms_mm: float | None = None
    plane_rms_mm: float | None = None
    circle_rms_mm: float | None = None
    step_error_deg: list[float] | None = None
    covariance: list[list[float]] | None = None


class LastJointMap(BaseModel):
    harmonics: list[int]
    cos_deg: list[float]
    sin_deg: list[float]
    sigma_cos_deg: list[float]
    sigma_sin_deg: list[float]


class FitModel(BaseModel):
    """What the joint-aware fit used: the last joint's error map and the angle spreads it found."""

    method: Literal["joint"]
    angle_spread_deg: float
    first_point_spread_deg: float
    last_joint_map: LastJointMap
    pooled_sigma_mm: float | None = None
    held_joint_jitter_deg: float | None = None  # the held joints' non-repeatable error (deg), when modelled


class PosesDoc(BaseModel):
    format: Literal["arcpose.poses/1"]
    method: str | None = None
    poses: list[PoseDoc]
    fit: FitModel | None = None
    warnings: list[str] | None = None


class AuditEntry(BaseModel):
    id: int
    at: str | None
    actor: str
    action: str
    job_id: str | None
    detail: dict[str, Any]


class AuditPage(BaseModel):
    items: list[AuditEntry]


class CheckOut(BaseModel):
    job_id: str
    cell: str
    model_id: str | None
    checked_at: str | None
    verdict: str
    threshold_mm: float
    max_error_mm: float
    rms_error_mm: float
    check: dict[str, Any] = Field(description="the arcpose.check/1 document")


class CheckPage(BaseModel):
    items: list[CheckOut]


class Iso9283Out(BaseModel):
    job_id: str
    report: dict[str, Any] = Field(
        description="arcpose.iso9283/1: per pose AP_p_um, AP_a_deg..., RP_l_um, RP_a_deg... (each value, U with "
        "k = 2, noise: the measurement noise's own contribution), vap, distance, frame, conditions, attained "
        "deviations, and the before/after comparison when the job named an earlier one"
    )
    table: str = Field(description="the standard's result table, as text")
