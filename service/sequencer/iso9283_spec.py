"""The body of an ``iso9283`` job (``POST /v1/jobs`` with ``"kind": "iso9283"``, and ``arcpose iso9283``).

Interface units: mm, degrees, degrees per second, seconds. Clauses: see :mod:`metrology.iso9283`.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

from metrology import iso9283

Vec3 = tuple[StrictFloat | StrictInt, StrictFloat | StrictInt, StrictFloat | StrictInt]
KIND = "iso9283"


def is_iso(plan: object) -> bool:
    """Whether a stored job plan is an iso9283 request."""
    return isinstance(plan, dict) and plan.get("kind") == KIND


class GivenCube(BaseModel):
    """A test cube given by its centre (controller's base frame) and edge."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    centre_mm: Vec3
    size_mm: float = Field(gt=0.0, le=5000.0)


class VapSpec(BaseModel):
    """The multi-directional test (clause 7.3): each of ``poses`` approached from each direction (unit vectors in
    the base frame: the direction of motion into the pose), ``approach_mm`` from an approach point."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    poses: list[Literal["P1", "P2", "P3", "P4", "P5"]] = Field(
        default_factory=lambda: list(iso9283.VAP_POSES), min_length=1, max_length=5
    )
    directions: list[Vec3] = Field(
        default_factory=lambda: [tuple(d) for d in iso9283.VAP_DIRECTIONS], min_length=2, max_length=6
    )
    approach_mm: float = Field(50.0, gt=0.0, le=500.0)

    @model_validator(mode="after")
    def _unit(self) -> VapSpec:
        for i, d in enumerate(self.directions):
            if math.hypot(*d) < 1e-9:
                raise ValueError(f"vap.directions[{i}] is the zero vector")
        return self


class SweepSpec(BaseModel):
    """The full-pose mode's sweep of the last joint, starting at the attained pose. The default spans 180 deg:
    a calibration's 100 deg arc tilts its plane by about 0.005 deg per sweep under 8 um of noise, too much for
    orientation figures of a few thousandths of a degree."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    points: int = Field(7, ge=3, le=36)
    step_deg: float = Field(30.0, gt=0.0, le=60.0)
    direction: Literal[1, -1] = 1


class NoiseSpec(BaseModel):
    """The tracker's noise model: per-axis sigma = sigma_mm + sigma_mm_per_m x distance (m)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sigma_mm: float = Field(0.005, gt=0.0, le=1.0)
    sigma_mm_per_m: float = Field(0.0025, ge=0.0, le=1.0)

    def at(self, distance_mm: float) -> float:
        return self.sigma_mm + self.sigma_mm_per_m * distance_mm / 1000.0


class Iso9283Request(BaseModel):
    """An ISO 9283 pose test. Any other field is refused (422, naming it)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["iso9283"] = "iso9283"
    robot: str = Field("ha06", max_length=64, description="the cell's robot model name (any other is refused)")
    cube: Literal["auto"] | GivenCube = Field(
        "auto", description="'auto': the largest cube within the joint limits and the tracker's view (clause 6.8.1)"
    )
    plane: Literal["x-", "x+", "y-", "y+"] = Field(
        "x-", description="the diagonal plane: through the cube's bottom edge on this side and the opposite top edge"
    )
    orientation_euler_xyz_deg: Vec3 | None = Field(
        None,
        description="the tool orientation of every test pose, R = Rx(a) Ry(b) Rz(c); default: facing the tracker at P1",
    )
    mode: Literal["position", "full-pose"] = "position"
    cycles: int = Field(iso9283.CYCLES, ge=2, le=100, description="30 in the standard (clause 7.2)")
    vap: VapSpec = VapSpec()
    distance: tuple[Literal["P1", "P2", "P3", "P4", "P5"], Literal["P1", "P2", "P3", "P4", "P5"]] = (
        iso9283.DISTANCE_PAIR
    )
    sweep: SweepSpec = SweepSpec()
    approach: Literal["joint", "cycle"] = Field(
        "joint",
        description="how each pose of the cycles is approached (unidirectionally, clause 7.2.3): 'joint', from a "
        "point pre_travel_deg short of it on each joint's side (joints 1..n-1 moving in +, the last in the sweep's "
        "direction), as calibration sweeps are; 'cycle', straight from the pose before it in the cycle",
    )
    pre_travel_deg: float = Field(2.0, gt=0.0, le=30.0)
    fit: Literal["free-angle", "joint-aware"] = Field(
        "free-angle",
        description="full-pose mode's arc fit: 'free-angle', the limit of the joint-aware fit where every point's "
        "angle is free (unbiased whatever the last joint's angle errors); 'joint-aware', the fit of the joint "
        "error maps and spreads (biased here: every cycle repeats a pose's sweep at the same angles, so the "
        "repeatable error no map of order <= 8 holds is the same in every cycle; see bench/iso9283.py)",
    )
    targets: Literal["controller", "calibrated"] = Field(
        "controller",
        description="joint targets through the controller's kinematics ('as delivered') or the calibrated model "
        "(the joints the filtered targets make the controller take)",
    )
    frame: Literal["calibration", "alignment"] = Field(
        "calibration",
        description="the tracker-to-base relation: the stored calibration's base, or an alignment step (a best "
        "fit of measured to commanded positions at the test poses and the cube's corners)",
    )
    model_id: str | None = Field(None, min_length=1, max_length=36, description="the stored calibrated model")
    speed_deg_s: float = Field(30.0, gt=0.0, le=360.0, description="joint speed sent with every move")
    speed_percent_of_rated: float = Field(100.0, gt=0.0, le=100.0, description="recorded: the standard tests at 100 %")
    payload_kg: float | None = Field(None, ge=0.0, le=2000.0, description="recorded: the mass carried")
    payload_percent_of_rated: float = Field(
        100.0, ge=0.0, le=100.0, description="recorded: the standard tests at 100 %"
    )
    settle_s: float = Field(0.2, ge=0.0, le=60.0)
    samples: int = Field(
        1,
        ge=1,
        le=50,
        description="tracker readings averaged per measured point, the robot still (a stationary measurement, as a "
        "tracker's averaging mode takes one): each reading costs the tracker's own time, and the point's noise "
        "sigma in the analysis is the model's over sqrt(samples), for readings whose noise is independent",
    )
    measure_retries: int = Field(3, ge=0, le=20)
    noise: NoiseSpec = NoiseSpec()
    reference_joints_deg: list[StrictFloat | StrictInt] | None = Field(
        None, min_length=1, max_length=12, description="the IK solution nearest these joints is used at P1"
    )
    tracker_at_mm: Vec3 | None = Field(None, description="the tracker in the base frame, for the view checks")
    seed: int = Field(0, ge=0, le=2**32 - 1)
    before_job_id: str | None = Field(
        None, min_length=1, max_length=36, description="an earlier iso9283 job: its report is compared with this one's"
    )

    def body_hash(self) -> str:
        import hashlib
        import json

        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()
