"""Rotations, rigid transforms and angle conventions.

Everything here works in radians and millimetres on numpy arrays; functions accept a leading
batch dimension where the docstring says ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def rot_x(a: ArrayLike) -> Array:
    """Rotation about x by ``a`` rad, shape ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(a.shape + (3, 3))


def rot_y(a: ArrayLike) -> Array:
    """Rotation about y by ``a`` rad, shape ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def rot_z(a: ArrayLike) -> Array:
    """Rotation about z by ``a`` rad, shape ``(..., 3, 3)``."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(a.shape + (3, 3))


def skew(w: ArrayLike) -> Array:
    """Cross-product matrix ``[w]x`` of ``(..., 3)`` vectors."""
    w = np.asarray(w, dtype=float)
    z = np.zeros(w.shape[:-1])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([z, -zz, y, zz, z, -x, -y, x, z], axis=-1).reshape(w.shape[:-1] + (3, 3))


def exp_so3(w: ArrayLike) -> Array:
    """Rotation matrix of the rotation vector ``w`` (rad), Rodrigues, shape ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * k + b * (k @ k)


def log_so3(r: ArrayLike) -> Array:
    """Rotation vector (rad) of rotation matrices ``(..., 3, 3)``; full precision near 0 and pi."""
    r = np.asarray(r, dtype=float)
    v = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        axis=-1,
    )
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    sin2 = np.linalg.norm(v, axis=-1)  # 2 sin(theta)
    th = np.arctan2(sin2 / 2.0, cos)  # accurate at every angle, unlike arccos
    small = th < 1e-6
    scale = np.where(small, 0.5 + th**2 / 12.0, th / np.where(sin2 > 0, sin2, 1.0))
    out = v * scale[..., None]
    near_pi = th > np.pi - 1e-4
    if np.any(near_pi):
        # Axis from the symmetric part, (R + R^T) / 2 - cos I = (1 - cos) n n^T, signed by v.
        rp = r[near_pi]
        b = (rp + np.swapaxes(rp, -1, -2)) / 2.0 - np.eye(3) * cos[near_pi][..., None, None]
        diag = np.diagonal(b, axis1=-2, axis2=-1)
        idx = np.argmax(diag, axis=-1)
        col = np.take_along_axis(b, idx[:, None, None].repeat(3, axis=1), axis=2)[..., 0]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.sign(np.einsum("...i,...i->...", n, v[near_pi]))
        sign = np.where(sign == 0, 1.0, sign)
        out[near_pi] = n * (sign * th[near_pi])[..., None]
    return out


def angle_between(ra: ArrayLike, rb: ArrayLike) -> Array:
    """Angle (rad) of ``ra^T rb`` for rotation matrices ``(..., 3, 3)``."""
    rel = np.swapaxes(np.asarray(ra), -1, -2) @ np.asarray(rb)
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos)


def euler_xyz(r: ArrayLike) -> Array:
    """Angles ``(a, b, c)`` rad with ``R = Rx(a) Ry(b) Rz(c)``, shape ``(..., 3)``.

    Accurate up to and at gimbal lock (b = +-90 deg, where a is set to 0 and c takes the rest).
    """
    r = np.asarray(r, dtype=float)
    b = np.arctan2(r[..., 0, 2], np.hypot(r[..., 0, 0], r[..., 0, 1]))
    a = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
    ca, sa = np.cos(a), np.sin(a)
    c = np.arctan2(ca * r[..., 1, 0] + sa * r[..., 2, 0], ca * r[..., 1, 1] + sa * r[..., 2, 1])
    return np.stack([a, b, c], axis=-1)


def from_euler_xyz(e: ArrayLike) -> Array:
    """Inverse of :func:`euler_xyz`: ``Rx(a) Ry(b) Rz(c)``."""
    e = np.asarray(e, dtype=float)
    return rot_x(e[..., 0]) @ rot_y(e[..., 1]) @ rot_z(e[..., 2])


def rpy_matrix(rpy: ArrayLike) -> Array:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` from ``(roll, pitch, yaw)`` rad."""
    rpy = np.asarray(rpy, dtype=float)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def matrix_rpy(r: ArrayLike) -> Array:
    """``(roll, pitch, yaw)`` rad of ``R = Rz(yaw) Ry(pitch) Rx(roll)``; accurate at gimbal lock too
    (pitch = +-90 deg, where yaw is set to 0 and roll takes the rest)."""
    r = np.asarray(r, dtype=float)
    pitch = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 2, 1], r[..., 2, 2]))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    cy, sy = np.cos(yaw), np.sin(yaw)
    roll = np.arctan2(sy * r[..., 0, 2] - cy * r[..., 1, 2], cy * r[..., 1, 1] - sy * r[..., 0, 1])
    return np.stack([roll, pitch, yaw], axis=-1)


def transform(rotation: ArrayLike, translation: ArrayLike) -> Array:
    """Homogeneous 4x4 transforms from ``(..., 3, 3)`` rotations and ``(..., 3)`` vectors."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    t = np.zeros(shape + (4, 4))
    t[..., :3, :3] = rotation
    t[..., :3, 3] = translation
    t[..., 3, 3] = 1.0
    return t


def invert(t: ArrayLike) -> Array:
    """Inverse of rigid 4x4 transforms."""
    t = np.asarray(t, dtype=float)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    return transform(rt, -np.einsum("...ij,...j->...i", rt, t[..., :3, 3]))


def orthonormalize(r: ArrayLike) -> Array:
    """Nearest rotation matrix (polar decomposition, det +1)."""
    u, _, vt = np.linalg.svd(np.asarray(r, dtype=float))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def kabsch(src: ArrayLike, dst: ArrayLike) -> Array:
    """Rigid 4x4 transform T minimising ``sum |dst - T src|^2`` for ``(n, 3)`` point sets."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return transform(r, cd - r @ cs)
