"""The joint-aware arc fit: {E} poses of many sweeps whose read-back angles are not exact.

A real last joint turns by the read-back angle plus its transmission error (a repeatable function
of its own angle), plus a little non-repeatable error, and its first point may sit on the other
side of the backlash. The model of sweep b, point k (mm, rad)::

    p_k = P + r R [cos a_k - 1, sin a_k, 0]^T + noise(sigma),
    a_k = (q_k - q_1) + (e(q_k) - e(q_1)) + d_k,      d_1 = 0

- ``e`` is the last joint's transmission error, a Fourier series in its own angle
  (:func:`metrology.joint_errors.harmonic_basis`), shared by all sweeps of the batch: they sample
  it densely, so it is estimated jointly with every pose (a Schur-complement Gauss-Newton).
- ``d_k = u_k - u_1`` are the angle errors the map does not explain: each point's own u_k with
  spread ``tau``, the first point's with spread ``tau_first`` (backlash when the sweep was not
  approached from its own direction).
- ``sigma`` is the point noise: given, or one pooled value estimated with the rest.
- optionally, the joints held still move too: each by its own non-repeatable error at each point
  (spread ``rho``, one value for all of them, pooled over the batch), which displaces point k by
  ``A_k (u_k - u_1)``, ``A_k`` the point's displacement per radian of each held joint (from a
  nominal model: :func:`held_joint_directions`). The first point's errors are in the truth ({E} is
  the pose there), so all other points carry them: a correlated, anisotropic noise term that an
  isotropic noise model would take for noise of every point, inflating the origin's covariance.

Everything is decided from the data: ``tau``, ``tau_first`` (``rho``, and ``sigma``) maximise the
restricted (Laplace) likelihood (``rho`` is told from ``sigma`` by its directions, which differ
from point to point and from sweep to sweep); the map's order is the one that best predicts
held-out sweeps (k-fold cross-validation over sweeps, scored by their marginal likelihood). With
ideal joints this finds tau ~ 0 (rho ~ 0) and no map, which is the known-angle maximum-likelihood
fit (at the Cramér-Rao bound); with unexplained angle errors large, the points' angles become free
(a free-angle circle fit). The pose covariance is the inverse Hessian of the model it used,
marginal over the radius, the angle errors and the map, under its noise model (with the held
joints' term, the whitened one).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from metrology.arcfit import fit_arcs
from metrology.chain import link_frames
from metrology.frames import Array, exp_so3, skew
from metrology.joint_errors import harmonic_basis
from metrology.minimize_1d import bounded_minimum
from metrology.robot import RobotModel

TAU_MIN, TAU_MAX = 1e-7, 0.05  # rad: the search range of the angle spreads
JITTER_MIN, JITTER_MAX = 1e-8, 1e-3  # rad: the search range of the held joints' jitter spread
NOISE_GUESS_MM = 0.01  # a tracker's noise, only to place the spread search's range when it is pooled
MAX_ORDER = 8  # highest Fourier order tried for the last joint's map
MIN_SWEEPS_FOR_MAP = 8  # fewer sweeps than this sample a map too thinly: no map
FOLDS = 5
PATIENCE = 2  # map orders tried past the best one before the search stops
FIRST_ORDER = 4  # map order of the first spread estimate, before the order is chosen
GRID_STEP = 2.2  # log-spacing of the coarse grid of the spread search (a factor 9)
NEAR_LOG = 2.0  # the second spread search stays within e^2 of the first
STEP_TOL = 1e-8  # Gauss-Newton stops when no step (rad, mm, map rad; origin in m) exceeds this
MAX_ITERS = 60  # Gauss-Newton iterations at most of a full solve (it stops when the steps vanish)
SEARCH_ITERS = 4  # Gauss-Newton iterations at most per likelihood evaluation of the spread search
CV_ITERS = 3  # Gauss-Newton iterations of each cross-validation fit (from the known-angle start)


@dataclass(frozen=True)
class AngleModel:
    """What the joint-aware fit found about the last joint (rad; ``sigma`` mm)."""

    harmonics: tuple[int, ...]
    coeffs: Array  # (2H,) map coefficients, cos then sin
    coeff_cov: Array  # (2H, 2H)
    tau: float  # spread of each point's unexplained angle error
    tau_first: float  # spread of the first point's (backlash side)
    sigma: float | None  # pooled point noise when estimated, else None (given)
    scores: dict[int, float] = field(default_factory=dict)  # held-out score per map order
    jitter: float = 0.0  # rad: spread of the held joints' non-repeatable angle errors (0: not modelled)

    def to_dict(self) -> dict[str, Any]:
        """The ``fit`` block of ``arcpose.poses/1`` (degrees, mm)."""
        h = len(self.harmonics)
        deg = np.degrees(self.coeffs)
        sd = np.degrees(np.sqrt(np.maximum(np.diag(self.coeff_cov), 0.0))) if h else np.zeros(0)
        out: dict[str, Any] = {
            "method": "joint",
            "angle_spread_deg": math.degrees(self.tau),
            "first_point_spread_deg": math.degrees(self.tau_first),
            "last_joint_map": {
                "harmonics": list(self.harmonics),
                "cos_deg": [float(v) for v in deg[:h]],
                "sin_deg": [float(v) for v in deg[h:]],
                "sigma_cos_deg": [float(v) for v in sd[:h]],
                "sigma_sin_deg": [float(v) for v in sd[h:]],
            },
        }
        if self.sigma is not None:
            out["pooled_sigma_mm"] = self.sigma
        out["held_joint_jitter_deg"] = math.degrees(self.jitter)
        return out

    def error(self, q: Array) -> Array:
        """The map e(q) (rad) at last-joint angles q (rad)."""
        if not self.harmonics:
            return np.zeros_like(np.asarray(q, dtype=float))
        return harmonic_basis(q, self.harmonics) @ self.coeffs


@dataclass
class _Group:
    """G motions of the last joint, each seen by k reflectors (one sweep each) at m points, with
    their current estimates (noise in units of ``w``: 1 when pooled). The reflectors of a motion
    share its angle errors ``d``; each has its own pose and radius."""

    uid: Array  # (G,) motion numbers
    idx: Array  # (G, k) sweep indices into the batch
    pts: Array  # (G, k, m, 3)
    dq: Array  # (G, m) read-back angles from point 1
    q: Array  # (G, m) read-back angles
    w: Array  # (G, k) noise per sweep
    pos: Array  # (G, k, 3)
    rot: Array  # (G, k, 3, 3)
    rad: Array  # (G, k)
    d: Array  # (G, m - 1)
    held: Array  # (G, k, m, 3, J) mm/rad: each point's displacement per radian of each held joint (J may be 0)

    @property
    def m(self) -> int:
        return self.pts.shape[2]

    @property
    def k(self) -> int:
        return self.pts.shape[1]

    @property
    def n_local(self) -> int:
        """Unknowns of one motion: 7 per reflector (P, rotation, r), then m - 1 angle errors."""
        return 7 * self.k + self.m - 1

    def d_full(self) -> Array:
        """(G, m) angle errors of every point, d_1 = 0."""
        return np.concatenate([np.zeros((self.d.shape[0], 1)), self.d], axis=1)


def _groups(
    points: Sequence[Array],
    angles: Sequence[Array],
    w: Array,
    motions: Sequence | None,
    held: Sequence[Array] | None = None,
) -> list[_Group]:
    """Sweeps gathered into motions (same key: the same joint motion seen by several reflectors),
    and motions into groups of equal reflector and point counts."""
    keys = list(range(len(points))) if motions is None else list(motions)
    by_key: dict[Any, list[int]] = {}
    for i, key in enumerate(keys):
        by_key.setdefault(key, []).append(i)
    by_shape: dict[tuple[int, int], list[list[int]]] = {}
    for members in by_key.values():
        by_shape.setdefault((len(members), len(points[members[0]])), []).append(members)
    out = []
    uid = 0
    for (k, m), units in by_shape.items():
        idx = np.array(units)
        pts = np.stack([[np.asarray(points[i], float) for i in u] for u in units])
        q = np.stack([np.asarray(angles[u[0]], float) for u in units])
        ml = fit_arcs(pts.reshape(-1, m, 3), np.repeat(q, k, axis=0), "ml")
        g = len(units)
        if held is None:
            hj = np.zeros((g, k, m, 3, 0))
        else:
            hj = np.stack([[np.asarray(held[i], float).reshape(m, 3, -1) for i in u] for u in units])
        out.append(
            _Group(
                np.arange(uid, uid + g),
                idx,
                pts,
                q - q[:, :1],
                q,
                w[idx],
                ml.position.reshape(g, k, 3),
                ml.rotation.reshape(g, k, 3, 3),
                ml.radius.reshape(g, k),
                np.zeros((g, m - 1)),
                hj,
            )
        )
        uid += g
    return out


def _prior_precision(m: int, tau: float, tau1: float) -> tuple[Array, float]:
    """Precision of d = (d_2..d_m) and log det of its covariance tau^2 I + tau1^2 11^T."""
    k = m - 1
    t2, t12 = tau * tau, tau1 * tau1
    prec = (np.eye(k) - (t12 / (t2 + k * t12)) * np.ones((k, k))) / t2
    logdet = (k - 1) * math.log(t2) + math.log(t2 + k * t12)
    return prec, logdet


def _jitter_whitener(g: _Group, rho: float) -> tuple[Array | None, float]:
    """The point-noise whitening of each motion when the held joints jitter, and the log det of the
    noise covariance (in units of ``w``^2, over every motion).

    Besides its own noise, point k is displaced by A_k (u_k - u_1): u_k, the held joints'
    non-repeatable angle errors at point k, spread ``rho`` (rad, each joint); A_k = ``g.held``, the
    point's displacement per radian of each held joint. The first point's errors are in the truth
    ({E} is the pose at the first point), so every other point carries them; the reflectors of one
    motion share them. The noise covariance of a motion's 3km coordinates (in units of their w) is
    I + rho^2 D, D_(jk)(j'l) = A_jk A_j'l^T (1 + [k = l]) / (w_j w_j') for k, l > 1, zero on the first
    point. Returns (G, 3km, 3km) inverse Cholesky factors (None without jitter) and the log det."""
    nj = g.held.shape[-1]
    if rho <= 0.0 or nj == 0:
        return None, 0.0
    gsz, k, m = g.pts.shape[:3]
    a = g.held / g.w[:, :, None, None, None]
    a[:, :, 0] = 0.0
    flat = a.reshape(gsz, 3 * k * m, nj)
    d = flat @ np.swapaxes(flat, 1, 2)  # the first point's share, common to the others
    for i in range(1, m):  # each point's own share, common to the reflectors of its motion
        ai = a[:, :, i].reshape(gsz, 3 * k, nj)
        own = ai @ np.swapaxes(ai, 1, 2)
        rows = (np.arange(k)[:, None] * 3 * m + 3 * i + np.arange(3)[None]).ravel()
        d[:, rows[:, None], rows[None, :]] += own
    cov = np.eye(3 * k * m) + rho * rho * d
    chol = np.linalg.cholesky(cov)
    logdet = 2.0 * float(np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum())
    return np.linalg.inv(chol), logdet


def _linearise(g: _Group, basis: Array | None, coeffs: Array, white: Array | None = None):
    """Whitened residuals (G, 3km), Jacobians in the local unknowns (G, 3km, 7k + m - 1) and in the map.

    ``white``: (G, 3km, 3km) point-noise whitening of :func:`_jitter_whitener` (None: independent points)."""
    ang = g.dq + g.d_full()
    if basis is not None:
        e = basis @ coeffs  # (G, m)
        ang = ang + e - e[:, :1]
    c, s = np.cos(ang), np.sin(ang)
    v = np.stack([c - 1.0, s, np.zeros_like(c)], axis=-1)  # (G, m, 3)
    t = np.stack([-s, c, np.zeros_like(c)], axis=-1)
    rt_ = np.swapaxes(g.rot, 2, 3)  # (G, k, 3, 3)
    rv = v[:, None] @ rt_  # R v: (G, k, m, 3)
    rt = (t[:, None] @ rt_) * g.rad[:, :, None, None]  # d f / d a_i
    f = g.pos[:, :, None, :] + g.rad[:, :, None, None] * rv
    w4 = g.w[:, :, None, None]
    res = (g.pts - f) / w4
    gsz, k, m = g.pts.shape[:3]
    nl = g.n_local
    jac = np.zeros((gsz, k, m, 3, nl))
    for j in range(k):
        jac[:, j, :, :, 7 * j : 7 * j + 3] = np.eye(3)
        jac[:, j, :, :, 7 * j + 3 : 7 * j + 6] = -skew(g.rad[:, j, None, None] * rv[:, j])
        jac[:, j, :, :, 7 * j + 6] = rv[:, j]
    for i in range(1, m):
        jac[:, :, i, :, 7 * k + i - 1] = rt[:, :, i]
    jac /= w4[..., None]
    if white is not None:
        res = (white @ res.reshape(gsz, 3 * k * m, 1)).reshape(res.shape)
        jac = (white @ jac.reshape(gsz, 3 * k * m, nl)).reshape(jac.shape)
    jc = None
    if basis is not None:
        db = basis - basis[:, :1]  # (G, m, 2H)
        jc = rt[..., None] * db[:, None, :, None, :] / w4[..., None]
        if white is not None:
            jc = (white @ jc.reshape(gsz, 3 * k * m, -1)).reshape(jc.shape)
        jc = jc.reshape(gsz, 3 * k * m, -1)
    return res.reshape(gsz, 3 * k * m), jac.reshape(gsz, 3 * k * m, nl), jc


@dataclass
class _State:
    chi2: float
    logdet_h: float
    logdet_c: float
    n_res: int
    n_local: int
    coeffs: Array
    coeff_cov_unit: Array | None  # S^-1


def _solve(
    groups: list[_Group],
    harmonics: tuple[int, ...],
    coeffs: Array,
    tau: float,
    tau1: float,
    rho: float = 0.0,
    fit_map: bool = True,
    iters: int = MAX_ITERS,
) -> _State:
    """Gauss-Newton over every motion's (P, rotation, r per reflector; d) and the shared map;
    updates ``groups``. ``rho``: the held joints' jitter spread (rad, or rad per unit of the noise
    when pooled), see :func:`_jitter_whitener`."""
    nc = 2 * len(harmonics)
    bases = [harmonic_basis(g.q, harmonics) if nc else None for g in groups]
    whites = [_jitter_whitener(g, rho) for g in groups]
    logdet_n = sum(ld for _, ld in whites)
    coeffs = coeffs.copy()
    for it in range(iters + 1):
        chi2 = logdet_h = 0.0
        logdet_c = logdet_n
        s_mat = np.zeros((nc, nc))
        s_rhs = np.zeros(nc)
        parts = []
        for g, basis, (white, _) in zip(groups, bases, whites, strict=True):
            res, jac, jc = _linearise(g, basis, coeffs, white)
            prec, ldc = _prior_precision(g.m, tau, tau1)
            nl, a0 = g.n_local, 7 * g.k
            jt = np.swapaxes(jac, 1, 2)
            h = jt @ jac
            h[:, a0:, a0:] += prec
            grad = (jt @ res[..., None])[..., 0]
            pd = g.d @ prec
            grad[:, a0:] -= pd
            chi2 += float((res * res).sum() + (pd * g.d).sum())
            _, ld = np.linalg.slogdet(h)
            logdet_h += float(ld.sum())
            logdet_c += ldc * len(g.uid)
            hinv = np.linalg.inv(h)
            hbc = None
            if jc is not None and fit_map:
                hbc = jt @ jc
                hinv_hbc = hinv @ hbc
                jc2 = jc.reshape(-1, nc)
                s_mat += jc2.T @ jc2 - hbc.reshape(-1, nc).T @ hinv_hbc.reshape(-1, nc)
                s_rhs += jc2.T @ res.reshape(-1) - hinv_hbc.reshape(-1, nc).T @ grad.reshape(-1)
            parts.append((g, hinv, grad, hbc, nl))
        s_inv = None
        dc = np.zeros(nc)
        if nc and fit_map:
            sign, ld = np.linalg.slogdet(s_mat)
            logdet_h += float(ld)
            s_inv = np.linalg.inv(s_mat)
            dc = s_inv @ s_rhs
        if it == iters:
            break
        step = float(np.abs(dc).max(initial=0.0))
        for g, hinv, grad, hbc, _ in parts:
            rhs = grad if hbc is None else grad - hbc @ dc
            dy = (hinv @ rhs[..., None])[..., 0]
            a0 = 7 * g.k
            dx = dy[:, :a0].reshape(-1, g.k, 7)
            g.pos = g.pos + dx[..., 0:3]
            g.rot = exp_so3(dx[..., 3:6]) @ g.rot
            g.rad = g.rad + dx[..., 6]
            g.d = g.d + dy[:, a0:]
            step = max(step, float(np.abs(dx[..., :3]).max() / 1e3), float(np.abs(dx[..., 3:]).max()))
            if g.m > 1:
                step = max(step, float(np.abs(dy[:, a0:]).max()))
        coeffs = coeffs + dc
        if step < STEP_TOL:
            iters = it + 1  # one more pass to evaluate at the final point
    n_res = sum(3 * g.pts.shape[0] * g.k * g.m for g in groups)
    n_local = sum(7 * g.pts.shape[0] * g.k for g in groups)
    return _State(chi2, logdet_h, logdet_c, n_res, n_local, coeffs, s_inv)


def _neg_loglik(st: _State, nc: int, pooled: bool, log_w2: float) -> float:
    """Minus the restricted (Laplace) log-likelihood; ``log_w2`` = sum of 3 m log sigma_b^2 (given sigma)."""
    if pooled:
        dof = st.n_res - st.n_local - nc
        s2 = st.chi2 / dof
        return 0.5 * (dof * (math.log(s2) + 1.0) + st.logdet_c + st.logdet_h)
    return 0.5 * (st.chi2 + log_w2 + st.logdet_c + st.logdet_h)


def _select_spreads(
    groups: list[_Group],
    harmonics: tuple[int, ...],
    pooled: bool,
    log_w2: float,
    scale: float,
    near: tuple[float, float, float] | None = None,
) -> tuple[float, float, float, _State]:
    """tau and tau_first and the held joints' jitter rho (rad; all per unit of the noise when
    pooled) maximising the restricted likelihood, by alternating 1-D searches over the whole range,
    or within a factor e^2 of the three ``near`` (earlier estimates)."""
    nc = 2 * len(harmonics)
    coeffs = np.zeros(nc)
    ranges = {
        "tau": (math.log(TAU_MIN * scale), math.log(TAU_MAX * scale)),
        "rho": (math.log(JITTER_MIN * scale), math.log(JITTER_MAX * scale)),
    }
    cache: dict[tuple[float, float, float], float] = {}

    def cost(tau: float, tau1: float, rho: float) -> float:
        key = (round(tau, 15), round(tau1, 15), round(rho, 15))
        if key not in cache:
            st = _solve(groups, harmonics, coeffs, tau, tau1, rho, iters=SEARCH_ITERS)
            cache[key] = _neg_loglik(st, nc, pooled, log_w2)
        return cache[key]

    def search(f, kind: str, around: float | None) -> float:
        # The likelihood can have two valleys (angle errors as noise, or as angle errors): a coarse
        # grid first, from small spreads up (each fit starts from the last), then a local search.
        # Within the narrow range of a second search the grid is three points.
        lo, hi = ranges[kind]
        if around is not None:
            c = math.log(around)
            lo, hi = max(lo, c - NEAR_LOG), min(hi, c + NEAR_LOG)
        step = GRID_STEP if around is None else (hi - lo) / 2
        grid = np.linspace(lo, hi, max(3, int(math.ceil((hi - lo) / step)) + 1))
        best = int(np.argmin([f(x) for x in grid]))
        a, b = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
        return math.exp(bounded_minimum(f, a, b, xatol=0.3))

    jitter = any(g.held.shape[-1] for g in groups)  # without the held joints' directions: no such term
    if near is None:  # a first estimate: one spread for all points, then the jitter
        rho = JITTER_MIN * scale if jitter else 0.0
        tau = tau1 = search(lambda x: cost(math.exp(x), math.exp(x), rho), "tau", None)
        if jitter:
            rho = search(lambda x: cost(tau, tau1, math.exp(x)), "rho", None)
    else:  # refined: the first point's spread, then the others', then the jitter
        tau, tau1, rho = near
        tau1 = search(lambda x: cost(tau, math.exp(x), rho), "tau", tau1)
        tau = search(lambda x: cost(math.exp(x), tau1, rho), "tau", tau)
        if jitter:
            rho = search(lambda x: cost(tau, tau1, math.exp(x)), "rho", rho)
    st = _solve(groups, harmonics, coeffs, tau, tau1, rho)
    return tau, tau1, rho, st


@dataclass
class _Fold:
    """One cross-validation fold: its training and held-out sweeps, warm-started order to order."""

    train: list[_Group]
    held: list[_Group]
    coeffs: Array


def _folds(groups: list[_Group], fold: Array) -> list[_Fold]:
    out = []
    for f in range(FOLDS):
        test = np.flatnonzero(fold == f)
        train = [t for t in (_subset(g, ~np.isin(g.uid, test)) for g in groups) if len(t.uid)]
        held = [h for h in (_subset(g, np.isin(g.uid, test)) for g in groups) if len(h.uid)]
        out.append(_Fold(train, held, np.zeros(0)))
    return out


def _heldout_score(fold: _Fold, harmonics: tuple[int, ...], tau: float, tau1: float, rho: float, pooled: bool) -> float:
    """Marginal log-likelihood of the fold's held-out sweeps when the map is fitted on its others.

    The fits start from the previous (lower) order's, so that each order costs few iterations."""
    nc = 2 * len(harmonics)
    start = np.zeros(nc)
    h_prev = len(fold.coeffs) // 2
    if h_prev:  # cos and sin blocks of the lower order, padded with zeros
        start[:h_prev], start[nc // 2 : nc // 2 + h_prev] = fold.coeffs[:h_prev], fold.coeffs[h_prev:]
    if nc:
        st = _solve(fold.train, harmonics, start, tau, tau1, rho, iters=CV_ITERS)
        fold.coeffs = st.coeffs
    else:
        st = _solve(fold.train, harmonics, start, tau, tau1, rho, fit_map=False, iters=CV_ITERS)
    sigma2 = st.chi2 / (st.n_res - st.n_local - nc) if pooled else 1.0
    ht = _solve(fold.held, harmonics, st.coeffs, tau, tau1, rho, fit_map=False, iters=CV_ITERS)
    k = ht.n_res - ht.n_local  # the angle errors' scale cancels between their prior and the Hessian
    return -0.5 * (ht.chi2 / sigma2 + k * math.log(sigma2) + ht.logdet_c + ht.logdet_h)


def _subset(g: _Group, keep: Array) -> _Group:
    return _Group(*(getattr(g, f.name)[keep] for f in fields(_Group)))


def _orders(n_motions: int, n_diffs: int, max_order: int) -> list[int]:
    if n_motions < MIN_SWEEPS_FOR_MAP:
        return [0]
    top = min(max_order, n_diffs // 20)
    return list(range(0, top + 1))


@dataclass(frozen=True)
class JointArcFit:
    """Per-sweep results in batch order, as lists (sweeps may differ in point count), and the model."""

    position: Array  # (B, 3) mm
    rotation: Array  # (B, 3, 3)
    radius: Array  # (B,) mm
    covariance: Array  # (B, 6, 6): mm, rad (rotation about the axes of {S})
    sigma: Array  # (B,) point noise used, mm
    ssr: Array  # (B,) sum of squared point residuals, mm^2
    rms: Array  # (B,) mm
    angle_correction: list[Array]  # fitted minus read-back angle of each point from point 1, rad
    model: AngleModel

    @property
    def cov_unit(self) -> Array:
        return self.covariance / (self.sigma**2)[:, None, None]


def fit_joint_aware(
    points: Sequence[Array],
    angles: Sequence[Array],
    sigma: float | Sequence[float] | None = None,
    max_order: int = MAX_ORDER,
    seed: int = 0,
    motions: Sequence | None = None,
    held: Sequence[Array] | None = None,
) -> JointArcFit:
    """Fit every sweep of a batch jointly (see the module docstring).

    ``points``: B arrays (m_b, 3) mm in {S}; ``angles``: B arrays (m_b,) read-back last-joint
    angles, rad. ``sigma``: point noise per axis (mm), one value or one per sweep, or None to
    estimate one pooled value. ``motions``: one hashable key per sweep; sweeps with the same key
    are one motion of the joint seen by several reflectors, and share its angle errors (None:
    every sweep is its own motion). ``held``: B arrays (m_b, 3, J) mm/rad, each point's
    displacement per radian of each joint held still (:func:`held_joint_directions`); with them the
    held joints' non-repeatable errors are a noise term of their own, one spread pooled over the
    batch (None: no such term). Sweeps must already have passed the motion checks.
    """
    nb = len(points)
    pooled = sigma is None
    w = np.ones(nb) if pooled else np.broadcast_to(np.asarray(sigma, dtype=float), (nb,)).copy()
    groups = _groups(points, angles, w, motions, held)
    log_w2 = float(sum(3 * len(p) * math.log(w[i] ** 2) for i, p in enumerate(points)))
    # Spreads in units of the noise when pooled (the fit depends on their ratio only).
    tau_scale = 1.0 / NOISE_GUESS_MM if pooled else 1.0
    n_motions = sum(len(g.uid) for g in groups)
    n_diffs = sum(len(g.uid) * (g.m - 1) for g in groups)
    orders = _orders(n_motions, n_diffs, max_order)
    scores: dict[int, float] = {}
    first = tuple(range(1, min(FIRST_ORDER, max(orders)) + 1))
    tau, tau1, rho, _ = _select_spreads(groups, first, pooled, log_w2, tau_scale)
    if len(orders) > 1:
        rng = np.random.default_rng(seed)
        folds = _folds(groups, rng.permutation(n_motions) % FOLDS)
        for order in orders:
            harm = tuple(range(1, order + 1))
            scores[order] = sum(_heldout_score(f, harm, tau, tau1, rho, pooled) for f in folds)
            if order - max(scores, key=lambda k: scores[k]) >= PATIENCE:
                break  # the held-out score has stopped improving
        order = max(scores, key=lambda k: scores[k])
    else:
        order = orders[0]
    harm = tuple(range(1, order + 1))
    tau, tau1, rho, st = _select_spreads(groups, harm, pooled, log_w2, tau_scale, near=(tau, tau1, rho))
    nc = 2 * len(harm)
    s2 = st.chi2 / (st.n_res - st.n_local - nc) if pooled else 1.0
    sig_pooled = math.sqrt(s2) if pooled else None
    return _collect(groups, st, harm, tau, tau1, s2, sig_pooled, w, scores, nb, rho)


def _collect(groups, st, harm, tau, tau1, s2, sig_pooled, w, scores, nb, rho=0.0) -> JointArcFit:
    nc = 2 * len(harm)
    pos = np.zeros((nb, 3))
    rot = np.zeros((nb, 3, 3))
    rad = np.zeros(nb)
    cov = np.zeros((nb, 6, 6))
    ssr = np.zeros(nb)
    corr: list[Array] = [np.zeros(0)] * nb
    coeffs = st.coeffs
    s_inv = st.coeff_cov_unit
    for g in groups:
        basis = harmonic_basis(g.q, harm) if nc else None
        white, _ = _jitter_whitener(g, rho)
        _, jac, jc = _linearise(g, basis, coeffs, white)
        res, _, _ = _linearise(g, basis, coeffs)  # the points' own residuals, not whitened
        prec, _ = _prior_precision(g.m, tau, tau1)
        a0 = 7 * g.k
        jt = np.swapaxes(jac, 1, 2)
        h = jt @ jac
        h[:, a0:, a0:] += prec
        hinv = np.linalg.inv(h)
        if jc is not None and s_inv is not None:
            hbc = jt @ jc
            a = hinv @ hbc
            hinv = hinv + a @ s_inv @ np.swapaxes(a, 1, 2)
        ang = g.d_full()
        if basis is not None:
            e = basis @ coeffs
            ang = ang + e - e[:, :1]
        r = res.reshape(len(g.uid), g.k, g.m, 3) * g.w[:, :, None, None]
        for u in range(len(g.uid)):
            for j, i in enumerate(g.idx[u]):
                sl = slice(7 * j, 7 * j + 6)
                pos[i], rot[i], rad[i] = g.pos[u, j], g.rot[u, j], g.rad[u, j]
                cov[i] = hinv[u, sl, sl] * s2
                ssr[i] = float((r[u, j] ** 2).sum())
                corr[i] = ang[u]
    sigma = np.full(nb, math.sqrt(s2)) if sig_pooled is not None else w.copy()
    m_pts = np.array([len(c) for c in corr])
    model = AngleModel(
        harm,
        coeffs.copy(),
        (s_inv * s2) if s_inv is not None else np.zeros((0, 0)),
        tau * (math.sqrt(s2) if sig_pooled is not None else 1.0),
        tau1 * (math.sqrt(s2) if sig_pooled is not None else 1.0),
        sig_pooled,
        scores,
        rho * (math.sqrt(s2) if sig_pooled is not None else 1.0),
    )
    return JointArcFit(pos, rot, rad, cov, sigma, ssr, np.sqrt(ssr / m_pts), corr, model)


FREE_TAU = 1e4  # rad: an angle spread this wide leaves every point's angle free


def fit_free_angle(points: Sequence[Array], angles: Sequence[Array]) -> JointArcFit:
    """The free-angle circle fit (orthogonal distance to a circle in 3-D): the read-back angles only
    start the fit and order the points; each point's angle is its own parameter. Noise pooled."""
    nb = len(points)
    groups = _groups(points, angles, np.ones(nb), None)
    st = _solve(groups, (), np.zeros(0), FREE_TAU, FREE_TAU)
    dof = st.n_res - st.n_local - sum((g.m - 1) * len(g.uid) for g in groups)
    s2 = st.chi2 / dof
    return _collect(groups, st, (), FREE_TAU, FREE_TAU, s2, math.sqrt(s2), np.ones(nb), {}, nb)


def held_joint_directions(model: RobotModel, joints: Sequence[Array], points: Sequence[Array]) -> list[Array]:
    """Each point's displacement per radian of each joint held still during its sweep (all but the
    last), in {S}: z_i x (p - o_i), mm/rad, (m_b, 3, n - 1) per sweep.

    The axes z_i and their points o_i come from the nominal ``model`` at the read-back ``joints``
    (B arrays (m_b, n), rad), placed in {S} by the rigid transform that best maps the model's {E}
    origins onto the measured ``points`` (B arrays (m_b, 3), mm); p is the measured point. The
    directions only weight a noise term, so the model's millimetre errors do not matter."""
    n = model.n_joints
    q = np.concatenate([np.atleast_2d(np.asarray(j, float)) for j in joints])
    pts = np.concatenate([np.asarray(p, float) for p in points])
    frames = link_frames(model.vector(), n, q)  # (N, n + 1, 4, 4), base frame
    tip = frames[:, n, :3, 3]
    # Kabsch: {S} = R base + t, from the model's tool points to the measured points.
    cb, cs = tip.mean(0), pts.mean(0)
    u, _, vt = np.linalg.svd((tip - cb).T @ (pts - cs))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rot = vt.T @ fix @ u.T
    axes = frames[:, : n - 1, :3, 2] @ rot.T  # (N, n - 1, 3)
    origins = (frames[:, : n - 1, :3, 3] - cb) @ rot.T + cs
    dirs = np.cross(axes, pts[:, None, :] - origins)  # (N, n - 1, 3)
    dirs = np.swapaxes(dirs, 1, 2)
    out, at = [], 0
    for p in points:
        m = len(p)
        out.append(dirs[at : at + m])
        at += m
    return out
