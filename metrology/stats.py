"""Table-4 statistics of pose errors (paper Eq. 14-17, as DESIGN.md defines them).

Position error is |p_a - p_b| (mm); orientation error is the difference of the xyz Euler angles
per axis, wrapped to (-180, 180] deg; the angle of R_a^T R_b is given beside it. Each is reported
as mean, std and max of the absolute values. Output units are mm and degrees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from metrology.frames import Array, angle_between, euler_xyz


def _summary(v: Array) -> dict[str, float]:
    v = np.abs(np.asarray(v, dtype=float))
    return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}


def pose_errors(a: Array, b: Array) -> dict[str, Array]:
    """Per-pose errors between two stacks of 4x4 poses: position (mm), Euler and angle (deg)."""
    dpos = a[:, :3, 3] - b[:, :3, 3]
    de = euler_xyz(a[:, :3, :3]) - euler_xyz(b[:, :3, :3])
    de = np.degrees(np.angle(np.exp(1j * de)))
    return {
        "xyz_mm": dpos,
        "position_mm": np.linalg.norm(dpos, axis=1),
        "euler_deg": de,
        "angle_deg": np.degrees(angle_between(a[:, :3, :3], b[:, :3, :3])),
    }


def table4(a: Array, b: Array) -> dict[str, Any]:
    """The ``S`` block of ``arcpose.report/1``: n, position, Euler x/y/z and angle summaries."""
    e = pose_errors(a, b)
    return {
        "n": int(a.shape[0]),
        "position_mm": _summary(e["position_mm"]),
        "euler_deg": {k: _summary(e["euler_deg"][:, i]) for i, k in enumerate("xyz")},
        "angle_deg": _summary(e["angle_deg"]),
    }
