"""Closed-form starts for the inverse kinematics of the two common 6R layouts (mm, rad).

Both are read from a model's fixed transforms ``F_i`` (link i = ``F_i Rz(q_i)``, see
:mod:`metrology.export`), with the small deviations of a calibrated model (beta, a few hundredths of a
degree on alpha) ignored; :func:`metrology.ik.newton` then refines each start on the exact model.

- ``spherical``: axes 2 and 3 parallel, axes 4, 5, 6 meeting in the wrist centre (HA-06, PUMA 560).
- ``ur``: axes 2, 3 and 4 parallel, 5 perpendicular to 4, and 6 to 5 (Universal Robots).

:func:`starts` gives the up to 8 solutions (N, 8, 6), NaN where a branch cannot reach the target;
:func:`layout` names a model's layout, or None.
"""

from __future__ import annotations

import math

import numpy as np

from metrology.chain import link_fixed_transform
from metrology.frames import Array, rot_z
from metrology.robot import RobotModel

PAR = math.cos(math.radians(1.0))  # axes within 1 deg count as parallel
REACH_SLACK = 0.02  # relative (cos) slack of the idealised elbow triangle
ELBOW_NUDGE = math.radians(3.0)
SHOULDER_SLACK_MM = 10.0
MEET_MM = 10.0  # wrist axes within 10 mm count as meeting (a calibrated model is off by a few mm)


def _fixed(link: Array) -> Array:
    """F_i without its theta (angles below are theta_i + q_i; theta is removed at the end)."""
    return link_fixed_transform(np.array([link[0], link[1], link[2], link[3], 0.0]))


def _frames0(model: RobotModel) -> list[Array]:
    out, t = [], np.eye(4)
    for row in model.links:
        t = t @ _fixed(row)
        out.append(t)
    return out


_GEOMETRY: dict[bytes, tuple[str | None, list[Array], list[Array]]] = {}


def _geometry(model: RobotModel) -> tuple[str | None, list[Array], list[Array]]:
    """The layout, the fixed transforms F_i (theta removed) and their products at q = 0 of a model's links,
    cached per link table (a program's many small solves would otherwise build them again each call)."""
    key = np.ascontiguousarray(model.links, dtype=float).tobytes()
    got = _GEOMETRY.get(key)
    if got is None:
        f = [_fixed(row) for row in model.links]
        fr0 = _frames0(model)
        got = (_layout(model, fr0), f, fr0)
        if len(_GEOMETRY) >= 64:
            _GEOMETRY.clear()
        _GEOMETRY[key] = got
    return got


def layout(model: RobotModel) -> str | None:
    """``"spherical"``, ``"ur"`` or None (see the module docstring)."""
    return _geometry(model)[0] if model.n_joints == 6 else None


def _layout(model: RobotModel, fr: list[Array]) -> str | None:
    if model.n_joints != 6:
        return None
    z = [f[:3, 2] for f in fr]
    o = [f[:3, 3] for f in fr]
    if abs(z[1] @ z[2]) < PAR:
        return None
    if abs(z[2] @ z[3]) >= PAR and abs(z[3] @ z[4]) < 0.02 and abs(z[4] @ z[5]) < 0.02:
        return "ur"
    if np.linalg.norm(o[3] - o[4]) < MEET_MM and abs(z[3] @ z[4]) < 0.02 and abs(z[4] @ z[5]) < 0.02:
        # o6 must lie on axis 6 through the wrist centre: F_6's translation along its own z only
        f6 = _fixed(model.links[5])
        t6 = f6[:3, 3]
        if np.linalg.norm(t6 - (t6 @ f6[:3, 2]) * f6[:3, 2]) < MEET_MM:
            return "spherical"
    return None


def _ang(v: Array) -> Array:
    return np.arctan2(v[..., 1], v[..., 0])


def starts(model: RobotModel, targets: Array) -> Array:
    """Up to 8 joint vectors (N, 8, 6) rad putting the last link frame at ``targets`` (N, 4, 4, in the
    model's base frame: the model's base in {S} and its tool are not used); NaN rows where a branch misses."""
    kind = layout(model)
    if kind is None:
        raise ValueError(f"robot {model.name!r} has no closed-form layout")
    _, f, fr0 = _geometry(model)
    t = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    n_t = len(t)
    theta = model.links[:, 4]
    out = np.full((n_t, 8, 6), np.nan)
    r06 = t[:, :3, :3]
    z6 = r06[:, :, 2]
    # the last link frame from frame 5: F_6 Rz(q6); F_6 = (R6, t6) with t6 along the axis of joint 6
    r6f, t6 = f[5][:3, :3], f[5][:3, 3]
    d6 = float(t6 @ r6f[:, 2])
    o5 = t[:, :3, 3] - d6 * z6  # point on axis 5 where F_6 starts
    # frame 1 before Rz(q1): F_1; axis 1 through its origin along its z
    f1 = f[0]
    p1 = (o5 - f1[:3, 3]) @ f1[:3, :3]  # o5 in F_1 coordinates
    # offset of o5 along frame 1's y (after Rz(q1)): constant; read at q = 0
    c = float((np.linalg.inv(fr0[0]) @ np.r_[fr0[4][:3, 3], 1.0])[1])
    rho = np.hypot(p1[:, 0], p1[:, 1])
    phi = _ang(p1)
    s = c / np.maximum(rho, 1e-12)
    bad1 = np.abs(c) > rho + SHOULDER_SLACK_MM
    s = np.where(np.abs(s) > 1.0, np.sign(s) * math.cos(ELBOW_NUDGE), s)  # idealised miss: start beside it
    q1s = [phi - np.arcsin(s), phi - math.pi + np.arcsin(s)]  # q1' (with theta1); y1 = c in both
    for i1, q1p in enumerate(q1s):
        r1 = f1[:3, :3] @ rot_z(q1p)  # frame 1 rotation in base, (N, 3, 3)
        o1 = f1[:3, 3]
        r2m = r1 @ f[1][:3, :3]  # frame 2 before Rz(q2)
        o2 = o1 + np.einsum("nij,j->ni", r1, f[1][:3, 3])
        if kind == "spherical":
            # planar: wrist centre o5 (= o4) in frame 2- coordinates; the forearm's point in frame 3
            elbows = _planar(np.einsum("nji,nj->ni", r2m, o5 - o2), f[2], f[3][:3, 3])
            for i2, (q2p, q3p) in enumerate(elbows):
                r3 = r2m @ rot_z(q2p) @ f[2][:3, :3] @ rot_z(q3p)
                m = np.swapaxes(r3 @ f[3][:3, :3], 1, 2) @ r06  # = Rz(q4') R5 Rz(q5') R6 Rz(q6')
                for i3, (q4p, q5p, q6p) in enumerate(_wrist(m, f[4][:3, :3], f[5][:3, :3])):
                    q = np.stack([q1p, q2p, q3p, q4p, q5p, q6p], axis=1) - theta
                    out[:, i1 * 4 + i2 * 2 + i3] = q
        else:
            z2 = r2m[:, :, 2]
            for i3, (q5p, q6p) in enumerate(_ur_wrist(z2, r06, f[4][:3, :3], f[5][:3, :3])):
                r4 = r06 @ np.swapaxes(f[4][:3, :3] @ rot_z(q5p) @ f[5][:3, :3] @ rot_z(q6p), 1, 2)
                z5 = (r4 @ f[4][:3, :3])[:, :, 2]
                o4 = o5 - float(f[4][:3, 3] @ f[4][:3, 2]) * z5
                m = np.swapaxes(r2m, 1, 2) @ r4  # ~ Rz(q2') R3 Rz(q3') R4 Rz(q4')
                q234 = _ang(m[:, :, 0])
                elbows = _planar(np.einsum("nji,nj->ni", r2m, o4 - o2), f[2], f[3][:3, 3])
                for i2, (q2p, q3p) in enumerate(elbows):
                    q4p = q234 - q2p - q3p
                    q = np.stack([q1p, q2p, q3p, q4p, q5p, q6p], axis=1) - theta
                    out[:, i1 * 4 + i2 * 2 + i3] = q
        out[bad1, i1 * 4 : i1 * 4 + 4] = np.nan
    return (out + math.pi) % (2 * math.pi) - math.pi


def _planar(p2: Array, f3: Array, p3: Array) -> list[tuple[Array, Array]]:
    """Angles (q2', q3') placing a point fixed in frame 3 (``p3``) at ``p2`` (N, 3) in frame 2- coordinates:
    frame 3 = Rz(q2') F_3 Rz(q3'), both rotations about the (parallel) z axes; xy parts only, F_3's small
    rotation ignored. Both elbow solutions; NaN where the point is out of reach."""
    tvec = f3[:3, 3][:2]
    pv = p3[:2]
    lt, lp = np.linalg.norm(tvec), np.linalg.norm(pv)
    cosv = (p2[:, 0] ** 2 + p2[:, 1] ** 2 - lt**2 - lp**2) / (2 * lt * lp)
    # the idealised arm may miss a point the real one (a few mm longer) reaches near the stretched or folded
    # pose: start such points ELBOW_NUDGE on the branch's side and let Newton on the exact model settle them
    bad = np.abs(cosv) > 1.0 + REACH_SLACK
    base = math.atan2(tvec[1], tvec[0]) - math.atan2(pv[1], pv[0])
    out = []
    for sgn in (1.0, -1.0):
        ang = np.arccos(np.clip(cosv, -1, 1))
        ang = np.where(
            ang < ELBOW_NUDGE, ELBOW_NUDGE, np.where(ang > math.pi - ELBOW_NUDGE, math.pi - ELBOW_NUDGE, ang)
        )
        ang = np.where(np.abs(cosv) > 1.0, ang, np.arccos(np.clip(cosv, -1, 1)))
        q3p = base + sgn * ang
        c, s = np.cos(q3p), np.sin(q3p)
        x2 = tvec[0] + c * pv[0] - s * pv[1]
        y2 = tvec[1] + s * pv[0] + c * pv[1]
        q2p = np.where(bad, np.nan, _ang(p2) - np.arctan2(y2, x2))
        out.append((q2p, q3p))
    return out


def _alpha(r: Array) -> float:
    """The Rx angle of a fixed rotation Rx(alpha) Rz(theta) (beta ignored)."""
    return math.atan2(-r[1, 2], r[2, 2])


def _row_solutions(row: Array, r5: Array, r6: Array) -> list[tuple[Array, Array, Array, float, float]]:
    """From the row ``z^T Rx(a4) Rz(q5') Rx(a5) Rz(q6')`` (N, 3): both (q5', q6'), with sin/cos helpers."""
    a4, a5 = _alpha(r5), _alpha(r6)
    s4, s5, c4, c5 = math.sin(a4), math.sin(a5), math.cos(a4), math.cos(a5)
    cq5 = np.clip((c4 * c5 - row[:, 2]) / (s4 * s5), -1.0, 1.0)
    out = []
    for sgn in (1.0, -1.0):
        sq5 = sgn * np.sqrt(1.0 - cq5**2)
        # row = [x c6 + y s6, -x s6 + y c6, .] with x = s4 sq5, y = s4 c5 cq5 + c4 s5
        q6 = np.arctan2(-row[:, 1], row[:, 0]) + np.arctan2(s4 * c5 * cq5 + c4 * s5, s4 * sq5)
        out.append((np.arctan2(sq5, cq5), q6, cq5, s4, s5))
    return out


def _wrist(m: Array, r5: Array, r6: Array) -> list[tuple[Array, Array, Array]]:
    """Both solutions of ``m = Rz(q4') Rx(a4) Rz(q5') Rx(a5) Rz(q6')`` (a4, a5 near +-90 deg)."""
    a4, a5 = _alpha(r5), _alpha(r6)
    s4, s5, c4, c5 = math.sin(a4), math.sin(a5), math.cos(a4), math.cos(a5)
    out = []
    for q5, q6, _c, _s4, _s5 in _row_solutions(m[:, 2, :], r5, r6):
        # M z = Rz(q4') [s5 sq5, -c4 s5 cq5 - s4 c5, .]
        vx = s5 * np.sin(q5)
        vy = -c4 * s5 * np.cos(q5) - s4 * c5
        out.append((_ang(m[:, :, 2]) - np.arctan2(vy, vx), q5, q6))
    return out


def _ur_wrist(z4: Array, r06: Array, r5: Array, r6: Array) -> list[tuple[Array, Array]]:
    """Both (q5', q6') of a UR wrist from axis 4 (N, 3) and the last link's rotation (N, 3, 3):
    ``z4^T R06 = z^T Rx(a4) Rz(q5') Rx(a5) Rz(q6')``."""
    row = np.einsum("ni,nij->nj", z4, r06)
    return [(q5, q6) for q5, q6, *_ in _row_solutions(row, r5, r6)]


__all__ = ["layout", "starts"]
