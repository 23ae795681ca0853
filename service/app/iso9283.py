"""From the raw visits of an ISO 9283 test to its characteristics (report ``arcpose.iso9283/1``).

Units at this interface: mm, µm where the name says so, degrees. The tracker-to-base relation is the stored
calibration's base (with its covariance when the report carries one) or the alignment step's best fit; an
alignment absorbs the base's translation and rotation, i.e. the rigid part of the pose accuracy over the
alignment points, so AP from an aligned run is the non-rigid remainder (the report says so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from metrology import iso9283_stats as st
from metrology.arcfit_joint import fit_free_angle, fit_joint_aware
from metrology.export import base_transform
from metrology.frames import Array, euler_xyz, invert, kabsch, rot_y, rot_z
from metrology.robot import RobotModel
from service.sequencer.iso9283_engine import RawVisit
from service.sequencer.iso9283_plan import IsoPlan

FORMAT = "arcpose.iso9283/1"
UM = 1000.0


@dataclass(frozen=True)
class Frame:
    """The robot base in {S} (4x4) with the covariance (6x6: translation mm, rotation rad, base frame) of the
    error it carries, and where it came from."""

    base_in_sensor: Array
    covariance: Array | None
    source: str
    info: dict[str, Any]


def calibration_frame(model: RobotModel, base_covariance_rpy: Array | None = None) -> Frame:
    """The calibrated model's base; ``base_covariance_rpy`` (6x6 over x, y, z, roll, pitch, yaw of
    :attr:`RobotModel.base`, mm and rad) is carried into the base frame when given."""
    t = base_transform(model)
    cov = None
    if base_covariance_rpy is not None:
        roll, pitch, yaw = (float(v) for v in model.base[3:])
        # rotation vector in {S} per (roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll)
        jw = np.column_stack([rot_z(yaw) @ rot_y(pitch) @ [1.0, 0, 0], rot_z(yaw) @ [0, 1.0, 0], [0, 0, 1.0]])
        j = np.zeros((6, 6))
        r = t[:3, :3]
        j[:3, :3] = r.T
        j[3:, 3:] = r.T @ jw
        cov = j @ np.asarray(base_covariance_rpy, dtype=float) @ j.T
    return Frame(t, cov, "calibration", {"model": model.name})


def alignment_frame(plan: IsoPlan, raw: list[RawVisit]) -> Frame:
    """The best fit (Kabsch) of the alignment visits' measured points to their commanded positions; its RMS,
    and the covariance of the fit from the tracker's noise model (its mean sigma over the points)."""
    rows = [r for r in raw if r.visit.kind == "align"]
    if len(rows) < 3:
        raise ValueError(f"the alignment needs at least 3 measured points, got {len(rows)}")
    cmd = np.array([plan.commanded[r.visit.pose][:3, 3] for r in rows])
    meas = np.array([r.xyz_mm[0] for r in rows])
    sigma_mm = float(np.mean(_sigma(plan.request, meas)))
    t = kabsch(cmd, meas)
    res = meas - (cmd @ t[:3, :3].T + t[:3, 3])
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    centred = cmd - cmd.mean(axis=0)
    inertia = np.eye(3) * np.sum(centred**2) - centred.T @ centred
    cov = np.zeros((6, 6))
    cov[3:, 3:] = sigma_mm**2 * np.linalg.inv(inertia)
    # translation at the base origin: the centroid's sigma^2 / N plus the rotation's lever arm
    c = cmd.mean(axis=0)
    cx = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    cov[:3, :3] = sigma_mm**2 / len(rows) * np.eye(3) + cx @ cov[3:, 3:] @ cx.T
    cov[:3, 3:] = cx @ cov[3:, 3:]
    cov[3:, :3] = cov[:3, 3:].T
    info = {
        "points": len(rows),
        "rms_mm": rms,
        "absorbs": "the base's translation (3) and rotation (3): the rigid part of the pose accuracy over the "
        "alignment points (P1..P5 and the cube's corners); AP reported is the remainder",
        "residuals_mm": {r.visit.pose: [float(v) for v in e] for r, e in zip(rows, res, strict=True)},
    }
    return Frame(t, cov, "alignment", info)


def _sigma(req, xyz: Array) -> Array:
    """The per-axis noise sigma of a measured point (mm): the tracker's model at its distance, over sqrt(samples)
    for the mean of ``samples`` readings."""
    one = req.noise.sigma_mm + req.noise.sigma_mm_per_m * np.linalg.norm(xyz, axis=-1) / 1000.0
    return one / np.sqrt(req.samples)


def attained_poses(plan: IsoPlan, raw: list[RawVisit]) -> tuple[list[RawVisit], Array, Array | None, Array, dict]:
    """The measured visits, their attained poses in {S}: positions (N, 3), rotations (N, 3, 3) in full-pose mode,
    covariances (N, 6, 6) in {S} (rotation rows zero in position mode), and what the fit found."""
    rows = [r for r in raw if r.visit.kind in ("pose", "vap")]
    req = plan.request
    if req.mode == "position":
        pos = np.array([r.xyz_mm[0] for r in rows]).reshape(-1, 3)
        cov = np.zeros((len(rows), 6, 6))
        s2 = _sigma(req, pos) ** 2
        for i in range(3):
            cov[:, i, i] = s2
        return rows, pos, None, cov, {}
    # One fit per kind of visit: the cycles' poses are approached from one side, the multi-directional ones from
    # several, so their first points sit on the other side of the last joint's backlash at times; each batch
    # estimates its own spreads (and map).
    pos = np.zeros((len(rows), 3))
    rot = np.zeros((len(rows), 3, 3))
    cov = np.zeros((len(rows), 6, 6))
    info: dict[str, Any] = {"fit": {}}
    for kind in ("pose", "vap"):
        idx = [i for i, r in enumerate(rows) if r.visit.kind == kind]
        if not idx:
            continue
        pts = [rows[i].xyz_mm for i in idx]
        ang = [np.radians(rows[i].joints_deg[:, -1]) for i in idx]
        sig = [float(np.mean(_sigma(req, p))) for p in pts]
        if req.fit == "free-angle":
            fit = fit_free_angle(pts, ang)
        else:
            fit = fit_joint_aware(pts, ang, sigma=sig, seed=req.seed)
        # the position is the reflector's measured point there (its noise: the tracker's model); the fit gives the
        # orientation (its covariance: the fit's)
        pos[idx], rot[idx] = np.array([p[0] for p in pts]), fit.rotation
        c = np.zeros((len(idx), 6, 6))
        c[:, 3:, 3:] = fit.covariance[:, 3:, 3:]
        s2 = _sigma(req, pos[idx]) ** 2
        for i in range(3):
            c[:, i, i] = s2
        cov[idx] = c
        info["fit"][kind] = {**fit.model.to_dict(), "rms_mm_median": float(np.median(fit.rms))}
    return rows, pos, rot, cov, info


def _to_base(frame: Frame, pos: Array, rot: Array | None, cov: Array) -> tuple[Array, Array | None, Array]:
    inv = invert(frame.base_in_sensor)
    r = inv[:3, :3]
    p = pos @ r.T + inv[:3, 3]
    rb = None if rot is None else r @ rot
    big = np.zeros((6, 6))
    big[:3, :3] = r
    big[3:, 3:] = r
    return p, rb, big @ cov @ big.T


def _table(est: dict[str, st.Estimate]) -> dict[str, dict[str, float | None]]:
    """mm characteristics in µm (``_um``), radian ones in degrees (``_deg``)."""
    out = {}
    for k, e in est.items():
        linear = k.endswith(("_p", "_l", "_x", "_y", "_z"))
        out[f"{k}_um" if linear else f"{k}_deg"] = e.as_dict(UM if linear else 180.0 / math.pi)
    return out


def analyse(plan: IsoPlan, raw: list[RawVisit], frame: Frame | None) -> dict[str, Any]:
    """The report of a test: the standard's characteristics per pose with their expanded uncertainties."""
    req = plan.request
    if req.frame == "alignment":
        frame = alignment_frame(plan, raw)
    if frame is None:
        raise ValueError("no tracker-to-base relation: give a stored calibration or use the alignment step")
    rows, pos_s, rot_s, cov_s, fit_info = attained_poses(plan, raw)
    pos, rot, cov = _to_base(frame, pos_s, rot_s, cov_s)
    if rot is None:
        for i in range(3, 6):
            cov[:, i, i] = 0.0
    rng = np.random.default_rng(req.seed)
    kinds = np.array([r.visit.kind for r in rows])
    names = np.array([r.visit.pose for r in rows])
    cycles = np.array([r.visit.cycle for r in rows])
    dirs = np.array([-1 if r.visit.direction is None else r.visit.direction for r in rows])

    def sample(mask: Array, pose: str) -> st.PoseSample:
        c = plan.commanded[pose]
        dev = st.deviations(c, pos[mask], None if rot is None else rot[mask])
        return st.PoseSample(c, dev, cov[mask])

    poses: dict[str, Any] = {}
    attained: dict[str, Any] = {}
    for name in ("P1", "P2", "P3", "P4", "P5"):
        mask = (kinds == "pose") & (names == name)
        if mask.sum() < 2:
            continue
        s = sample(mask, name)
        poses[name] = _table(st.estimate(lambda d: st.pose_characteristics(d[0]), [s], frame.covariance, rng))
        poses[name]["n"] = int(mask.sum())
        attained[name] = {
            "deviation_mm": s.dev[:, :3].tolist(),
            "deviation_deg": None if rot is None else np.degrees(s.dev[:, 3:]).tolist(),
        }
    vap: dict[str, Any] = {}
    for name in dict.fromkeys(names[kinds == "vap"].tolist()):
        groups = [
            ((kinds == "vap") & (names == name) & (dirs == d))
            for d in sorted(set(dirs[(kinds == "vap") & (names == name)]))
        ]
        groups = [g for g in groups if g.sum() >= 2]
        if len(groups) < 2:
            continue
        samples = [sample(g, name) for g in groups]
        vap[name] = _table(st.estimate(st.vap_characteristics, samples, frame.covariance, rng))
        vap[name]["directions"] = [list(d) for d in req.vap.directions]
    distance = None
    a, b = req.distance
    ma, mb = (kinds == "pose") & (names == a), (kinds == "pose") & (names == b)
    common = sorted(set(cycles[ma]) & set(cycles[mb]))
    if a != b and len(common) >= 2:
        ia = ma & np.isin(cycles, common)
        ib = mb & np.isin(cycles, common)
        sa, sb = sample(ia, a), sample(ib, b)

        def dist(d: list[Array]) -> dict[str, Array]:
            return st.distance_characteristics(d[0], d[1], sa.commanded, sb.commanded)

        distance = {"between": [a, b], **_table(st.estimate(dist, [sa, sb], frame.covariance, rng))}
    cube = plan.cube
    return {
        "format": FORMAT,
        "standard": "ISO 9283:1998 (clauses as cited in the code; not checked against the standard's text)",
        "mode": req.mode,
        "targets": req.targets,
        "model": plan.model.name,
        "cube": {
            "centre_mm": list(cube.centre_mm),
            "size_mm": cube.size_mm,
            "plane": req.plane,
            "auto": req.cube == "auto",
        },
        "orientation_euler_xyz_deg": [float(v) for v in np.degrees(euler_xyz(plan.rotation))],
        "commanded": {
            k: {"position_mm": v[:3, 3].tolist(), "euler_xyz_deg": np.degrees(euler_xyz(v[:3, :3])).tolist()}
            for k, v in plan.commanded.items()
            if k.startswith("P")
        },
        "cycles": req.cycles,
        "conditions": {
            "speed_deg_s": req.speed_deg_s,
            "speed_percent_of_rated": req.speed_percent_of_rated,
            "payload_kg": req.payload_kg,
            "payload_percent_of_rated": req.payload_percent_of_rated,
            "settle_s": req.settle_s,
        },
        "frame": {"source": frame.source, **frame.info},
        "noise": {**req.noise.model_dump(), "samples": req.samples},
        "poses": poses,
        "vap": vap,
        "distance": distance,
        "attained": attained,
        "fit": fit_info,
        "plan": plan.info,
        "orientation_convention": "a, b, c: rotations about the base's X, Y, Z from the commanded to the attained "
        "orientation (rotation vector of R_att R_cmd^T); equal to xyz Euler angle differences to first order when "
        "the commanded a = b = 0",
    }
