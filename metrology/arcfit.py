"""Pose of {E} from one sweep of the last joint: the circle-point method.

Two estimators share one result type:

- ``"ml"`` (default): maximum likelihood under isotropic Gaussian point noise, using the joint
  angles read back for each point. Model (7 parameters: origin P, rotation R, radius r)::

      p_k = P + r R [cos(dq_k) - 1, sin(dq_k), 0]^T,   dq_k = q_k - q_1

  so P is the fitted first point, R's x axis points from the centre to it and R's z axis is the
  joint axis (right-hand rule with increasing q). Started from an exact linear solve and refined
  by Gauss-Newton with a Levenberg-Marquardt safeguard.
- ``"paper"``: the seed paper's closed form (sec. 2.1-2.3), with the printed typos corrected.

Everything is batched over sweeps with the same number of points; units are mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from metrology.frames import Array, exp_so3, orthonormalize, skew

METHODS = ("ml", "paper")


@dataclass(frozen=True)
class ArcFits:
    """Fitted {E} poses of a batch of B sweeps of m points (mm, rad).

    ``cov_unit`` is the 6x6 pose covariance for unit point noise (x, y, z in mm, then rotation
    about the axes of {S} in rad), marginal over the radius; ``covariance`` scales it by
    ``sigma**2``. Both are ``None`` for the paper's estimator.
    """

    method: str
    position: Array  # (B, 3) origin of {E}
    rotation: Array  # (B, 3, 3) {E} in {S}
    centre: Array  # (B, 3) circle centre, on the joint axis
    radius: Array  # (B,)
    sigma: Array  # (B,) point noise used for the covariance: given or from residuals
    ssr: Array  # (B,) sum of squared residuals, mm^2
    dof: int  # 3m - 7
    rms: Array  # (B,) RMS 3-D residual per point
    plane_rms: Array  # (B,) RMS distance of the points from the fitted plane
    circle_rms: Array  # (B,) RMS radial deviation within the plane
    step_error: Array  # (B, m-1) fitted minus read-back angle of points 2..m from point 1
    cov_unit: Array | None
    covariance: Array | None

    def __len__(self) -> int:
        return self.position.shape[0]


def _unit(v: Array) -> Array:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angles_in_plane(points: Array, centre: Array, rotation: Array) -> tuple[Array, Array, Array]:
    """In-plane angle (rad), in-plane radius and out-of-plane offset of each point."""
    w = np.einsum("bki,bij->bkj", points - centre[:, None, :], rotation)
    return np.arctan2(w[..., 1], w[..., 0]), np.hypot(w[..., 0], w[..., 1]), w[..., 2]


def _quality(points: Array, dq: Array, centre: Array, rotation: Array, radius: Array):
    phi, rho, h = _angles_in_plane(points, centre, rotation)
    steps = np.angle(np.exp(1j * (phi[:, 1:] - phi[:, :1]))) - np.angle(np.exp(1j * dq[:, 1:]))
    steps = np.angle(np.exp(1j * steps))
    plane = np.sqrt(np.mean(h**2, axis=1))
    circle = np.sqrt(np.mean((rho - radius[:, None]) ** 2, axis=1))
    return plane, circle, steps


def _linear_start(points: Array, dq: Array) -> tuple[Array, Array, Array]:
    """Exact least squares of p = C + A cos(dq) + B sin(dq), then the nearest circle."""
    design = np.stack([np.ones_like(dq), np.cos(dq), np.sin(dq)], axis=-1)  # (B, m, 3)
    coef = np.linalg.solve(
        np.einsum("bki,bkj->bij", design, design), np.einsum("bki,bkj->bij", design, points)
    )
    c, a, b = coef[:, 0], coef[:, 1], coef[:, 2]
    r0 = 0.5 * (np.linalg.norm(a, axis=-1) + np.linalg.norm(b, axis=-1))
    # [a, b, a x b / r0] ~ r [u, v, n]; its polar factor is the nearest rotation.
    rot = orthonormalize(np.stack([a, b, np.cross(a, b) / r0[:, None]], axis=-1))
    radius = 0.5 * (np.einsum("bi,bi->b", rot[..., 0], a) + np.einsum("bi,bi->b", rot[..., 1], b))
    return c + radius[:, None] * rot[..., 0], rot, radius


def _model(position: Array, rotation: Array, radius: Array, dq: Array) -> tuple[Array, Array]:
    local = np.stack([np.cos(dq) - 1.0, np.sin(dq), np.zeros_like(dq)], axis=-1)  # (B, m, 3)
    rc = np.einsum("bij,bkj->bki", rotation, local)  # R c_k
    return position[:, None, :] + radius[:, None, None] * rc, rc


def _jacobian(rc: Array, radius: Array) -> Array:
    """d model / d(P, rotation about {S} axes, r), shape (B, m, 3, 7)."""
    b, m, _ = rc.shape
    jac = np.empty((b, m, 3, 7))
    jac[..., :3] = np.eye(3)
    jac[..., 3:6] = -skew(radius[:, None, None] * rc)
    jac[..., 6] = rc
    return jac


def _fit_ml(points: Array, dq: Array, sigma: float | None, max_iter: int = 20) -> ArcFits:
    bsz, m, _ = points.shape
    position, rotation, radius = _linear_start(points, dq)
    lam = np.full(bsz, 1e-9)
    model, rc = _model(position, rotation, radius, dq)
    res = points - model
    ssr = np.einsum("bki,bki->b", res, res)
    active = np.ones(bsz, dtype=bool)
    for _ in range(max_iter):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        jac = _jacobian(rc[idx], radius[idx]).reshape(idx.size, 3 * m, 7)
        jtj = np.einsum("bki,bkj->bij", jac, jac)
        jtr = np.einsum("bki,bk->bi", jac, res[idx].reshape(idx.size, 3 * m))
        damp = jtj + (lam[idx, None, None] * np.eye(7)) * np.diagonal(jtj, axis1=1, axis2=2)[:, None, :]
        step = np.linalg.solve(damp, jtr[..., None])[..., 0]
        new_pos = position[idx] + step[:, :3]
        new_rot = exp_so3(step[:, 3:6]) @ rotation[idx]
        new_rad = radius[idx] + step[:, 6]
        new_model, new_rc = _model(new_pos, new_rot, new_rad, dq[idx])
        new_res = points[idx] - new_model
        new_ssr = np.einsum("bki,bki->b", new_res, new_res)
        better = new_ssr <= ssr[idx] * (1.0 + 1e-12) + 1e-24
        good = idx[better]
        position[good], rotation[good], radius[good] = new_pos[better], new_rot[better], new_rad[better]
        model[good], rc[good], res[good], ssr[good] = (
            new_model[better],
            new_rc[better],
            new_res[better],
            new_ssr[better],
        )
        lam[good] = np.maximum(lam[good] / 10.0, 1e-12)
        lam[idx[~better]] *= 100.0
        size = np.abs(step[:, :3]).max(axis=1) + np.abs(step[:, 3:6]).max(axis=1) * np.abs(new_rad)
        done = better & (size < 1e-10 * (1.0 + np.abs(new_rad)))
        active[idx[done]] = False
        active[idx[lam[idx] > 1e6]] = False
    jac = _jacobian(rc, radius).reshape(bsz, 3 * m, 7)
    inv = np.linalg.inv(np.einsum("bki,bkj->bij", jac, jac))
    cov_unit = inv[:, :6, :6]
    dof = 3 * m - 7
    sig = np.sqrt(ssr / dof) if sigma is None else np.full(bsz, float(sigma))
    centre = position - radius[:, None] * rotation[..., 0]
    plane, circle, steps = _quality(points, dq, centre, rotation, radius)
    return ArcFits(
        method="ml",
        position=position,
        rotation=rotation,
        centre=centre,
        radius=radius,
        sigma=sig,
        ssr=ssr,
        dof=dof,
        rms=np.sqrt(ssr / m),
        plane_rms=plane,
        circle_rms=circle,
        step_error=steps,
        cov_unit=cov_unit,
        covariance=cov_unit * (sig**2)[:, None, None],
    )


def _moments(a: Array, b: Array) -> Array:
    """Paper Eq. 5-6: (1/m) sum (a - mean a)(b - mean b) along the point axis."""
    return np.mean((a - a.mean(axis=1, keepdims=True)) * (b - b.mean(axis=1, keepdims=True)), axis=1)


def _fit_paper(points: Array, dq: Array) -> ArcFits:
    bsz, m, _ = points.shape
    p1, pm = points[:, 0], points[:, -1]
    chord = _unit(p1 - pm)
    off = points - pm[:, None, :]
    perp = off - np.einsum("bki,bi->bk", off, chord)[..., None] * chord[:, None, :]
    mid = np.argmax(np.linalg.norm(perp, axis=-1), axis=1)
    pmid = points[np.arange(bsz), mid]
    # Sec. 2.1: frame O1 x1 y1 z1 through the three farthest points, x1 along P_m -> P_1.
    z1 = _unit(np.cross(pmid - p1, pm - p1))
    frame = np.stack([chord, np.cross(z1, chord), z1], axis=-1)
    loc = np.einsum("bki,bij->bkj", points - p1[:, None, :], frame)
    x, y, z = loc[..., 0], loc[..., 1], loc[..., 2]
    sxx, syy, sxy = _moments(x, x), _moments(y, y), _moments(x, y)
    szx, szy = _moments(z, x), _moments(z, y)
    det = sxx * syy - sxy**2
    e = (szx * syy - szy * sxy) / det  # Eq. 3, corrected numerator
    f = (sxx * szy - sxy * szx) / det
    g = z.mean(1) - e * x.mean(1) - f * y.mean(1)
    # Sec. 2.2: Kasa circle w = x^2 + y^2 = A x + B y + C (Eq. 8-12, with 1/m and y-bar).
    w = x**2 + y**2
    swx, swy = _moments(w, x), _moments(w, y)
    a = (swx * syy - swy * sxy) / det
    b = (sxx * swy - sxy * swx) / det
    c = w.mean(1) - a * x.mean(1) - b * y.mean(1)
    xc, yc = a / 2.0, b / 2.0
    radius = np.sqrt(c + xc**2 + yc**2)
    zc = e * xc + f * yc + g
    centre = p1 + np.einsum("bij,bj->bi", frame, np.stack([xc, yc, zc], axis=-1))
    normal = np.einsum("bij,bj->bi", frame, _unit(np.stack([-e, -f, np.ones_like(e)], axis=-1)))
    normal *= _turn_sign(points, centre, normal, dq)[:, None]
    # Sec. 2.3: z_E = n, x_E = O->P1, y_E = z_E x x_E, origin = raw P1 (Eq. 13).
    xe = _unit(p1 - centre)
    ye = _unit(np.cross(normal, xe))
    rotation = np.stack([np.cross(ye, normal), ye, normal], axis=-1)
    plane, circle, steps = _quality(points, dq, centre, rotation, radius)
    res = np.sqrt(plane**2 + circle**2)
    nan = np.full(bsz, np.nan)
    return ArcFits(
        method="paper",
        position=p1.copy(),
        rotation=rotation,
        centre=centre,
        radius=radius,
        sigma=nan,
        ssr=res**2 * m,
        dof=3 * m - 7,
        rms=res,
        plane_rms=plane,
        circle_rms=circle,
        step_error=steps,
        cov_unit=None,
        covariance=None,
    )


def _turn_sign(points: Array, centre: Array, normal: Array, dq: Array) -> Array:
    """+1 where the points turn counter-clockwise about ``normal`` as the joint angle grows."""
    rel = points - centre[:, None, :]
    turn = np.einsum("bi,bi->b", np.cross(rel[:, :-1], rel[:, 1:]).sum(axis=1), normal)
    return np.where(turn * np.sign(dq[:, -1]) >= 0, 1.0, -1.0)


def fit_arcs(
    points: np.ndarray, angles: np.ndarray, method: str = "ml", sigma: float | None = None
) -> ArcFits:
    """Fit a batch of sweeps.

    ``points``: (B, m, 3) or (m, 3) target positions in {S}, mm. ``angles``: (B, m) or (m,)
    last-joint angles read back for each point, rad. ``sigma``: point noise per axis in mm, or
    ``None`` to estimate it from the residuals. Requires m >= 3.
    """
    pts = np.asarray(points, dtype=float)
    q = np.asarray(angles, dtype=float)
    if pts.ndim == 2:
        pts, q = pts[None], q[None]
    if pts.ndim != 3 or pts.shape[-1] != 3 or q.shape != pts.shape[:2]:
        raise ValueError(f"points must be (B, m, 3) and angles (B, m); got {pts.shape}, {q.shape}")
    if pts.shape[1] < 3:
        raise ValueError(f"a sweep needs at least 3 points, got {pts.shape[1]}")
    dq = q - q[:, :1]
    if method == "ml":
        return _fit_ml(pts, dq, sigma)
    if method == "paper":
        return _fit_paper(pts, dq)
    raise ValueError(f"unknown arc-fit method {method!r}; expected one of {METHODS}")
