"""The rigid kinematic chain from a parameter vector: forward kinematics of every link and the
analytic identification Jacobian (mm, rad), and the fixed transform of one link
(:func:`link_fixed_transform`, which :mod:`metrology.export` and :mod:`metrology.ik_analytic` share).

The Jacobian columns follow paper Eq. 24, generalised to every elementary transform of the
chain: a rotation about axis w through point o moves {E} by ``[w x (p_E - o); w]`` and a
translation along w by ``[w; 0]``. Rows are position (mm) then rotation about the axes of {S}
(rad), the order used for pose covariances. Joint angles here are the joints' actual angles;
:mod:`metrology.kinematics` maps reported angles to actual ones first.
"""

from __future__ import annotations

import numpy as np

from metrology.frames import Array, rot_x, rot_y, rot_z, transform


def _step(frames: Array, rot: Array | None = None, axis: int = 0, dist: Array | None = None) -> Array:
    """Right-multiply batched frames by a rotation matrix or a translation along ``axis``."""
    out = frames.copy()
    if rot is not None:
        out[..., :3, :3] = frames[..., :3, :3] @ rot
    else:
        out[..., :3, 3] = frames[..., :3, 3] + frames[..., :3, axis] * dist[..., None]
    return out


def _walk(p: Array, n: int, q: Array, record: bool, frames: list[Array] | None = None):
    """Run the chain for joint vectors ``q`` (N, n); optionally record (kind, axis, origin) of each
    elementary transform, and the frame of every link and of {E} into ``frames``."""
    npts = q.shape[0]
    f = np.zeros((npts, 4, 4))
    f[:, 3, 3] = 1.0
    f[:, :3, 3] = p[:3]
    f[:, :3, :3] = np.eye(3)
    steps: list[tuple[str, Array, Array]] = []

    def rot(kind: int, angle: Array) -> None:
        nonlocal f
        if record:
            steps.append(("r", f[:, :3, kind].copy(), f[:, :3, 3].copy()))
        f = _step(f, rot=(rot_x, rot_y, rot_z)[kind](angle))

    def tra(kind: int, dist: Array) -> None:
        nonlocal f
        if record:
            steps.append(("t", f[:, :3, kind].copy(), f[:, :3, 3].copy()))
        f = _step(f, axis=kind, dist=dist)

    # Base: Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll); record in vector order x y z roll pitch yaw.
    if record:
        for k in range(3):
            steps.append(("t", np.tile(np.eye(3)[k], (npts, 1)), f[:, :3, 3].copy()))
    base_steps: list[tuple[str, Array, Array]] = []
    for kind, angle in ((2, p[5]), (1, p[4]), (0, p[3])):
        if record:
            base_steps.append(("r", f[:, :3, kind].copy(), f[:, :3, 3].copy()))
        f = _step(f, rot=(rot_x, rot_y, rot_z)[kind](np.full(npts, angle)))
    steps += base_steps[::-1]
    for i in range(n):
        alpha, a, beta, d, theta = p[6 + 5 * i : 11 + 5 * i]
        rot(0, np.full(npts, alpha))
        tra(0, np.full(npts, a))
        rot(1, np.full(npts, beta))
        tra(2, np.full(npts, d))
        rot(2, theta + q[:, i])
        if frames is not None:
            frames.append(f)
    phi, ta, td = p[6 + 5 * n :]
    rot(2, np.full(npts, phi))
    tra(0, np.full(npts, ta))
    tra(2, np.full(npts, td))
    if frames is not None:
        frames.append(f)
    return f, steps


def link_frames(p: Array, n: int, q: Array) -> Array:
    """Frames of links 1..n and of {E}, (N, n + 1, 4, 4), from a parameter vector (rigid chain)."""
    frames: list[Array] = []
    _walk(np.asarray(p, dtype=float), n, np.atleast_2d(q), record=False, frames=frames)
    return np.stack(frames, axis=1)


def forward_vector(p: Array, n: int, q: Array) -> Array:
    """Poses of {E} in {S}, (N, 4, 4), from a parameter vector (see :meth:`RobotModel.vector`) at actual angles."""
    return _walk(np.asarray(p, dtype=float), n, np.atleast_2d(q), record=False)[0]


def pose_jacobian(p: Array, n: int, q: Array) -> tuple[Array, Array]:
    """Poses (N, 4, 4) and d(pose)/d(parameter vector), (N, 6, len(p))."""
    f, steps = _walk(np.asarray(p, dtype=float), n, np.atleast_2d(q), record=True)
    pe = f[:, :3, 3]
    jac = np.zeros((f.shape[0], 6, len(steps)))
    for j, (kind, w, o) in enumerate(steps):
        if kind == "t":
            jac[:, :3, j] = w
        else:
            jac[:, :3, j] = np.cross(w, pe - o)
            jac[:, 3:, j] = w
    return f, jac


def link_fixed_transform(link: Array) -> Array:
    """F_i = Rx(alpha) Tx(a) Ry(beta) Tz(d) Rz(theta) of one row of :attr:`RobotModel.links` (4x4, mm)."""
    alpha, a, beta, d, theta = (float(v) for v in link)
    r_ab = rot_x(alpha) @ rot_y(beta)
    p = rot_x(alpha) @ np.array([a, 0.0, 0.0]) + r_ab @ np.array([0.0, 0.0, d])
    return transform(r_ab @ rot_z(theta), p)
