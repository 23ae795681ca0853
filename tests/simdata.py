"""Independent simulated measurement data for tests and benchmarks.

Deliberately shares no code with the package under test: forward kinematics is written here
again with scipy's Rotation and plain 4x4 products, so a convention error in ``metrology``
cannot cancel itself out. Units: mm and degrees at this module's interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# The paper's identifiable parameters for a 6R arm with a 6-dof base: everything but the
# link-1 parameters (absorbed by the base), d3 (parallel axes 2-3), d6 (= tool d) and
# theta6 (= tool phi). Errors are injected only here so the truth is unambiguous.
PERTURBED = (
    [("alpha", i) for i in range(1, 6)]
    + [("a", i) for i in range(1, 6)]
    + [
        ("d", 1),
        ("d", 3),
        ("d", 4),
        ("theta", 1),
        ("theta", 2),
        ("theta", 3),
        ("theta", 4),
    ]
)


def _h(rot: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    if rot is not None:
        m[:3, :3] = rot
    m[:3, 3] = t
    return m


def rx(deg: float) -> np.ndarray:
    return _h(Rotation.from_euler("x", deg, degrees=True).as_matrix())


def ry(deg: float) -> np.ndarray:
    return _h(Rotation.from_euler("y", deg, degrees=True).as_matrix())


def rz(deg: float) -> np.ndarray:
    return _h(Rotation.from_euler("z", deg, degrees=True).as_matrix())


def tx(mm: float) -> np.ndarray:
    return _h(t=(mm, 0, 0))


def tz(mm: float) -> np.ndarray:
    return _h(t=(0, 0, mm))


@dataclass
class Robot:
    """A robot as plain numbers: links as dicts of alpha/a/beta/d/theta (deg, mm)."""

    links: list[dict]
    tool: dict  # phi (deg), a, d (mm)
    base_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw deg

    def base(self) -> np.ndarray:
        r = Rotation.from_euler("ZYX", self.base_rpy[::-1], degrees=True).as_matrix()
        return _h(r, self.base_xyz)

    def fk(self, joints_deg) -> np.ndarray:
        """4x4 pose of {E} in {S} for one joint vector (deg)."""
        t = self.base()
        for link, q in zip(self.links, joints_deg, strict=True):
            t = t @ rx(link["alpha"]) @ tx(link["a"]) @ ry(link.get("beta", 0.0)) @ tz(link["d"])
            t = t @ rz(link.get("theta", 0.0) + q)
        return t @ rz(self.tool["phi"]) @ tx(self.tool["a"]) @ tz(self.tool["d"])

    @classmethod
    def from_model_dict(cls, d: dict) -> Robot:
        """A Robot from an arcpose.robot/1 dictionary (read here independently of the package)."""
        links = [
            {
                "alpha": lk["alpha_deg"],
                "a": lk["a_mm"],
                "beta": lk.get("beta_deg", 0.0),
                "d": lk["d_mm"],
                "theta": lk.get("theta_deg", 0.0),
            }
            for lk in d["links"]
        ]
        t = d["tool"]
        b = d.get("base", {"xyz_mm": [0, 0, 0], "rpy_deg": [0, 0, 0]})
        return cls(
            links, {"phi": t["phi_deg"], "a": t["a_mm"], "d": t["d_mm"]}, tuple(b["xyz_mm"]), tuple(b["rpy_deg"])
        )

    def model_dict(self, name: str = "robot") -> dict:
        """The arcpose.robot/1 dictionary of this robot."""
        return {
            "format": "arcpose.robot/1",
            "name": name,
            "base": {"xyz_mm": list(self.base_xyz), "rpy_deg": list(self.base_rpy)},
            "links": [
                {
                    "alpha_deg": lk["alpha"],
                    "a_mm": lk["a"],
                    "beta_deg": lk.get("beta", 0.0),
                    "d_mm": lk["d"],
                    "theta_deg": lk.get("theta", 0.0),
                }
                for lk in self.links
            ],
            "tool": {"phi_deg": self.tool["phi"], "a_mm": self.tool["a"], "d_mm": self.tool["d"]},
            "joint_limits_deg": [[-170, 170]] * len(self.links),
        }


def ha06() -> Robot:
    """Seed paper Table 3, mm and deg."""
    rows = [(0, 0, 360), (90, 200, 0), (0, 560, 0), (90, 130, 620), (-90, 0, 0), (90, 0, 100)]
    return Robot(
        [{"alpha": a, "a": b, "d": c, "beta": 0.0, "theta": 0.0} for a, b, c in rows],
        {"phi": 0.0, "a": 200.0, "d": 100.0},
    )


def perturbed(nominal: Robot, rng: np.random.Generator, mm: float = 1.0, deg: float = 0.1, far: bool = True) -> Robot:
    """A 'true' robot: Gaussian errors of about ``mm`` and ``deg`` on identifiable parameters,
    beta of link 3, the tool; and the tracker 2-3 m away at an arbitrary orientation."""
    links = [dict(lk) for lk in nominal.links]
    for key, i in PERTURBED:
        links[i][key] += rng.normal() * (deg if key in ("alpha", "theta") else mm)
    links[2]["beta"] += rng.normal() * deg
    tool = {
        "phi": nominal.tool["phi"] + rng.normal() * deg,
        "a": nominal.tool["a"] + rng.normal() * mm,
        "d": nominal.tool["d"] + rng.normal() * mm,
    }
    if far:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        xyz = tuple(direction * rng.uniform(2000, 3000))
        rpy = tuple(rng.uniform(-180, 180, 3) * np.array([1.0, 0.5, 1.0]))
    else:
        xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    return Robot(links, tool, xyz, rpy)


def configurations(rng: np.random.Generator, count: int, n: int = 6, span_deg: float = 80.0) -> np.ndarray:
    """Random joint configurations (deg), uniform within +-span on every joint."""
    return rng.uniform(-span_deg, span_deg, (count, n))


def sweep_points(
    robot: Robot,
    config_deg,
    rng: np.random.Generator,
    points: int = 6,
    step_deg: float = 20.0,
    sigma_mm: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Joints (m, n) deg and noisy target positions (m, 3) mm of one sweep of the last joint."""
    joints = np.repeat(np.asarray(config_deg, dtype=float)[None], points, axis=0)
    joints[:, -1] += step_deg * np.arange(points)
    xyz = np.array([robot.fk(q)[:3, 3] for q in joints]) + rng.normal(0.0, sigma_mm, (points, 3))
    return joints, xyz


def sweeps_document(
    robot: Robot, configs_deg, rng: np.random.Generator, name: str = "ha06", prefix: str = "Q", **kw
) -> dict:
    """An arcpose.sweeps/1 dictionary of sweeps at the given configurations."""
    sweeps = []
    for k, c in enumerate(configs_deg):
        joints, xyz = sweep_points(robot, c, rng, **kw)
        sweeps.append(
            {
                "id": f"{prefix}-{k + 1:03d}",
                "points": [
                    {"joints_deg": [round(float(v), 6) for v in j], "xyz_mm": [round(float(v), 6) for v in p]}
                    for j, p in zip(joints, xyz, strict=True)
                ],
            }
        )
    return {"format": "arcpose.sweeps/1", "robot": name, "sweeps": sweeps}


def circle_sweep(
    rng: np.random.Generator,
    radius_mm: float,
    points: int = 6,
    step_deg: float = 20.0,
    sigma_mm: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bare arc about a random axis: true {E} pose (4x4), angles (deg) and noisy points (mm)."""
    r = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    centre = rng.uniform(-2000, 2000, 3)
    q0 = rng.uniform(-180, 180)
    ang = q0 + step_deg * np.arange(points)
    dq = np.radians(ang - q0)
    local = np.stack([radius_mm * np.cos(dq), radius_mm * np.sin(dq), np.zeros(points)], axis=1)
    pts = centre + local @ r.T + rng.normal(0.0, sigma_mm, (points, 3))
    pose = _h(r, centre + radius_mm * r[:, 0])
    return pose, ang, pts


# --- gravity compliance, written independently of metrology.compliance ---------------------------

# The same catalogue masses as the built-in ha06 (kg; centres of mass in mm in each link's frame,
# the payload's in {E}), restated here so the generator does not read them from the package.
HA06_MASSES = [22.0, 14.0, 9.0, 3.5, 2.5, 0.8]
HA06_COMS = [[0, 0, -120], [280, 0, 0], [90, -220, 0], [0, 0, -60], [0, -30, 0], [0, 0, 40]]
HA06_PAYLOAD = (4.0, [-120.0, 0.0, -50.0])
G = np.array([0.0, 0.0, -9.80665])


def link_frames(robot: Robot, joints_deg) -> list[np.ndarray]:
    """Frames of links 1..n and of {E} in the robot base frame (base = identity)."""
    t = np.eye(4)
    out = []
    for link, q in zip(robot.links, joints_deg, strict=True):
        t = t @ rx(link["alpha"]) @ tx(link["a"]) @ ry(link.get("beta", 0.0)) @ tz(link["d"])
        t = t @ rz(link.get("theta", 0.0) + q)
        out.append(t)
    out.append(t @ rz(robot.tool["phi"]) @ tx(robot.tool["a"]) @ tz(robot.tool["d"]))
    return out


def gravity_torque(
    robot: Robot, joints_deg, joint: int, masses=HA06_MASSES, coms=HA06_COMS, payload=HA06_PAYLOAD
) -> float:
    """Gravity torque (N m) on ``joint`` (1-based): z_i . sum_j (r_j - o_i) x m_j g."""
    frames = link_frames(robot, joints_deg)
    bodies = [(m, f @ np.r_[c, 1.0]) for m, c, f in zip(masses, coms, frames[:-1], strict=True)]
    bodies.append((payload[0], frames[-1] @ np.r_[payload[1], 1.0]))
    o, z = frames[joint - 1][:3, 3], frames[joint - 1][:3, 2]
    torque = np.zeros(3)
    for j, (m, r) in enumerate(bodies, start=1):
        if j >= joint:
            torque += np.cross((r[:3] - o) * 1e-3, m * G)
    return float(z @ torque)


def compliant_fk(robot: Robot, joints_deg, c: dict[int, float], **masses) -> np.ndarray:
    """Pose of {E} when joints wind up by c_i tau_i (rad/N m) at the reported angles."""
    q = np.array(joints_deg, dtype=float)
    for j, cj in c.items():
        q[j - 1] += np.degrees(cj * gravity_torque(robot, joints_deg, j, **masses))
    return robot.fk(q)
