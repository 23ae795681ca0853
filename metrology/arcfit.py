"""Pose of {E} from one sweep of the last joint: the circle-point method.

Two estimators share one result type:

- ``"ml"`` (default): maximum likelihood under isotropic Gaussian point noise, using the joint
  angles read back for each point. Model (7 parameters: origin P, rotation R, radius r)::

      p_k = P + r R [cos(dq_k) - 1, sin(dq_k), 0]^T,   dq_k = q_k - q_1

  so P is the fitted first point, R's x axis points from the centre to it and R's z axis is the
  joint axis (right-hand rule with increasing q). The model is linear in (P, r x_E, r y_E), so the
  optimum is found exactly, without iterating: eliminating P leaves an orthogonal Procrustes
  problem (see :func:`_ml_solve`). The pose covariance comes from the block structure of J^T J.
  Degenerate sweeps (a joint that does not move, points that span no plane) come out as NaN.
- ``"paper"``: the seed paper's closed form (sec. 2.1-2.3), with the printed typos corrected.

Everything is batched over sweeps with the same number of points; units are mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from metrology.frames import Array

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


def _inv3_sym(a: Array) -> Array:
    """Inverses of symmetric (B, 3, 3) matrices by the adjugate."""
    a00, a01, a02 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2]
    a11, a12, a22 = a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    out = np.stack([c00, c01, c02, c01, c11, c12, c02, c12, c22], axis=-1).reshape(-1, 3, 3)
    return out / det[:, None, None]


def _circle_basis(dq: Array) -> tuple[Array, Array]:
    """(cos dq - 1, sin dq), the first accurate for small steps too."""
    return -2.0 * np.sin(0.5 * dq) ** 2, np.sin(dq)


def _ml_solve(points: Array, dq: Array) -> tuple[Array, Array, Array]:
    """The exact maximum-likelihood arc for known angles, in closed form: (P, R, r).

    The model p_k = P + a cx_k + b cy_k, with (cx, cy) = (cos dq_k - 1, sin dq_k) and
    (a; b) = r W, W's rows orthonormal (the x and y axes of R), is linear in (P, a, b).
    Minimising over P gives P = mean(p) - a mean(cx) - b mean(cy) and leaves, with centred
    (cx~, cy~) and their 2x2 scatter S,

        sum |p~_k - a cx~_k - b cy~_k|^2 = const - 2 r <W, M> + r^2 tr(W^T S W),

    where M = [sum cx~_k p_k; sum cy~_k p_k] (2x3). As W W^T = I, tr(W^T S W) = tr S, so this is
    an orthogonal Procrustes problem: W is the polar factor of M and r = (s1 + s2) / tr S with
    s1, s2 the singular values of M. The optimum is global, and unique when M has rank 2, so no
    iteration is needed: Levenberg-Marquardt from the linear solve converges to the same point.
    """
    cx0, cy0 = _circle_basis(dq)
    mx, my = cx0.mean(1), cy0.mean(1)
    cx, cy = cx0 - mx[:, None], cy0 - my[:, None]
    ref = points[:, 0, :]
    rel = points - ref[:, None, :]  # relative to the first point, for conditioning
    m0 = np.einsum("bk,bki->bi", cx, rel)  # rows of M
    m1 = np.einsum("bk,bki->bi", cy, rel)
    # Polar factor W = (M M^T)^(-1/2) M, from sqrt(A) = (A + sqrt(det A) I) / t of a 2x2 SPD A,
    # t = sqrt(tr A + 2 sqrt(det A)) = s1 + s2.
    p00 = np.einsum("bi,bi->b", m0, m0)
    p01 = np.einsum("bi,bi->b", m0, m1)
    p11 = np.einsum("bi,bi->b", m1, m1)
    scatter = np.einsum("bk,bk->b", cx, cx) + np.einsum("bk,bk->b", cy, cy)
    det = p00 * p11 - p01 * p01
    # Degenerate sweeps (the joint does not move, or the points span no plane) come out NaN.
    bad = ~(scatter > 1e-24) | ~(det > 1e-14 * (p00 + p11) ** 2)
    det = np.where(bad, np.nan, det)
    sdet = np.sqrt(det)
    t = np.sqrt(p00 + p11 + 2.0 * sdet)
    q00, q11 = p00 + sdet, p11 + sdet
    f = (t / (q00 * q11 - p01 * p01))[:, None]
    u = f * (q11[:, None] * m0 - p01[:, None] * m1)
    v = f * (q00[:, None] * m1 - p01[:, None] * m0)
    radius = t / scatter
    position = ref + rel.mean(1) - radius[:, None] * (mx[:, None] * u + my[:, None] * v)
    return position, np.stack([u, v, np.cross(u, v)], axis=-1), radius


def _pose_cov_unit(dq: Array, rotation: Array, radius: Array) -> Array:
    """The 6x6 pose covariance for unit noise, marginal over r, from the structure of J^T J.

    In {E}'s own axes the point Jacobian is L_k = [I, -[r c_k]x, c_k] with c_k = (cos dq_k - 1,
    sin dq_k, 0), and the rotation-radius block of J^T J vanishes (c_k x c_k = 0). Eliminating r
    leaves two independent 3x3 blocks: in-plane (x, y, rotation about z) and out-of-plane
    (z, rotation about x, y). Rotated to {S} as blockdiag(R, R) C blockdiag(R, R)^T.
    """
    bsz, m = dq.shape
    cx, cy = _circle_basis(dq)
    sx, sy = cx.sum(1), cy.sum(1)
    sxx, sxy, syy = (cx * cx).sum(1), (cx * cy).sum(1), (cy * cy).sum(1)
    tt = sxx + syy
    r = radius
    ina = np.empty((bsz, 3, 3))  # (Px, Py, theta_z)
    ina[:, 0, 0] = m - sx * sx / tt
    ina[:, 0, 1] = ina[:, 1, 0] = -sx * sy / tt
    ina[:, 1, 1] = m - sy * sy / tt
    ina[:, 0, 2] = ina[:, 2, 0] = -r * sy
    ina[:, 1, 2] = ina[:, 2, 1] = r * sx
    ina[:, 2, 2] = r * r * tt
    out = np.empty((bsz, 3, 3))  # (Pz, theta_x, theta_y)
    out[:, 0, 0] = m
    out[:, 0, 1] = out[:, 1, 0] = r * sy
    out[:, 0, 2] = out[:, 2, 0] = -r * sx
    out[:, 1, 1] = r * r * syy
    out[:, 1, 2] = out[:, 2, 1] = -r * r * sxy
    out[:, 2, 2] = r * r * sxx
    ci, co = _inv3_sym(ina), _inv3_sym(out)
    local = np.zeros((bsz, 6, 6))
    pi, po = [0, 1, 5], [2, 3, 4]
    local[:, np.array(pi)[:, None], np.array(pi)[None, :]] = ci
    local[:, np.array(po)[:, None], np.array(po)[None, :]] = co
    rb = np.zeros((bsz, 6, 6))
    rb[:, :3, :3] = rotation
    rb[:, 3:, 3:] = rotation
    return rb @ local @ np.swapaxes(rb, 1, 2)


def _fit_ml(points: Array, dq: Array, sigma: float | None) -> ArcFits:
    bsz, m, _ = points.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        return _fit_ml_checked(points, dq, sigma)


def _fit_ml_checked(points: Array, dq: Array, sigma: float | None) -> ArcFits:
    bsz, m, _ = points.shape
    position, rotation, radius = _ml_solve(points, dq)
    centre = position - radius[:, None] * rotation[..., 0]
    rc = radius[:, None, None] * np.stack(_circle_basis(dq), axis=-1)  # (B, m, 2)
    res = points - position[:, None, :] - np.einsum("bkj,bij->bki", rc, rotation[..., :2])
    ssr = np.einsum("bki,bki->b", res, res)
    cov_unit = _pose_cov_unit(dq, rotation, radius)
    dof = 3 * m - 7
    sig = np.sqrt(ssr / dof) if sigma is None else np.full(bsz, float(sigma))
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


def fit_arcs(points: np.ndarray, angles: np.ndarray, method: str = "ml", sigma: float | None = None) -> ArcFits:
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
