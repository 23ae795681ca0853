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

import math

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
    """Run the chain for joint vectors ``q`` (N, n), one elementary transform at a time; optionally record
    (kind, axis, origin) of each (the identification Jacobian's columns), and the frame of every link and of
    {E} into ``frames``. Poses alone take :func:`walk_fixed`, several times faster."""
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


def fixed_transforms(p: Array, n: int) -> tuple[Array, list[Array], Array]:
    """The parts of the chain that do not move, from a parameter vector: the base ``Trans Rz Ry Rx`` (4x4),
    each link's ``F_i = Rx(alpha) Tx(a) Ry(beta) Tz(d) Rz(theta)`` (link i = ``F_i Rz(q_i)``) and the tool
    ``Rz(phi) Tx(a) Tz(d)`` (4x4, mm)."""
    p = np.asarray(p, dtype=float)
    base = transform(rot_z(p[5]) @ rot_y(p[4]) @ rot_x(p[3]), p[:3])
    fixed = [link_fixed_transform(p[6 + 5 * i : 11 + 5 * i]) for i in range(n)]
    phi, ta, td = (float(v) for v in p[6 + 5 * n :])
    cp, sp = math.cos(phi), math.sin(phi)
    tool = np.array([[cp, -sp, 0.0, cp * ta], [sp, cp, 0.0, sp * ta], [0.0, 0.0, 1.0, td], [0.0, 0.0, 0.0, 1.0]])
    return base, fixed, tool


def walk_fixed(base: Array, fixed: list[Array], q: Array, out: Array | None = None) -> Array:
    """Rigid link frames 1..n (N, n, 4, 4) at joint angles ``q`` (N, n) rad, from the base (4x4) and the links'
    fixed transforms (:func:`fixed_transforms`): one (3N, 4) x (4, 4) product and one turn about z per link, a
    few array operations per link, where the elementary walk (:func:`_walk`) takes five batched 3x3 products and
    copies. The same chain as :func:`_walk`, to rounding (1e-12 mm and rad). ``out``: an (N, >= n, 4, 4) array
    to fill."""
    n = len(fixed)
    if out is None:
        out = np.empty((len(q), n, 4, 4))
    c, s = np.cos(q), np.sin(q)
    out[:, :n, 3] = (0.0, 0.0, 0.0, 1.0)
    a = np.broadcast_to(base[:3] @ fixed[0], (len(q), 3, 4))
    for i in range(n):
        if i:  # rows x, y, z of the previous frame times F_i, as one (3N, 4) x (4, 4) product
            a = (np.ascontiguousarray(out[:, i - 1, :3]).reshape(-1, 4) @ fixed[i]).reshape(-1, 3, 4)
        x, y = a[:, :, 0], a[:, :, 1]
        ci, si = c[:, i, None], s[:, i, None]
        out[:, i, :3, 0] = ci * x + si * y
        out[:, i, :3, 1] = ci * y - si * x
        out[:, i, :3, 2:] = a[:, :, 2:]
    return out


def link_frames(p: Array, n: int, q: Array) -> Array:
    """Frames of links 1..n and of {E}, (N, n + 1, 4, 4), from a parameter vector (rigid chain)."""
    q = np.asarray(np.atleast_2d(q), dtype=float)
    base, fixed, tool = fixed_transforms(p, n)
    out = np.empty((len(q), n + 1, 4, 4))
    walk_fixed(base, fixed, q, out)
    out[:, n] = _times(out[:, n - 1], tool)
    return out


def forward_vector(p: Array, n: int, q: Array) -> Array:
    """Poses of {E} in {S}, (N, 4, 4), from a parameter vector (see :meth:`RobotModel.vector`) at actual angles."""
    q = np.asarray(np.atleast_2d(q), dtype=float)
    base, fixed, tool = fixed_transforms(p, n)
    return _times(walk_fixed(base, fixed, q)[:, -1], tool)


def _times(frames: Array, t: Array) -> Array:
    """(N, 4, 4) frames times one 4x4 transform, as one (4N, 4) x (4, 4) product."""
    return (np.ascontiguousarray(frames).reshape(-1, 4) @ t).reshape(-1, 4, 4)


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
    """F_i = Rx(alpha) Tx(a) Ry(beta) Tz(d) Rz(theta) of one row of :attr:`RobotModel.links` (4x4, mm), written
    out (scalar products: a walk of the chain builds one per link)."""
    alpha, a, beta, d, theta = (float(v) for v in link)
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    ct, st = math.cos(theta), math.sin(theta)
    # Rx(alpha) Ry(beta), its columns
    r0 = (cb, sa * sb, -ca * sb)
    r1 = (0.0, ca, sa)
    r2 = (sb, -sa * cb, ca * cb)
    return np.array(
        [
            [r0[k] * ct + r1[k] * st, r1[k] * ct - r0[k] * st, r2[k], (a if k == 0 else 0.0) + d * r2[k]]
            for k in range(3)
        ]
        + [[0.0, 0.0, 0.0, 1.0]]
    )
