"""Inverse kinematics on the modified-DH model: damped Newton, configuration branches, singularity distance.

A :class:`Chain` is a robot model seen from a frame of the user's choice to a tip of the user's choice:
``pose(q) = forward(model with base = ``frame`` and no tool, q) @ tip`` (mm, rad), so the targets of a
program (given in the controller's base or a user frame, for a TCP) are solved directly. The forward
kinematics is :func:`metrology.kinematics.forward`, the one every other part of arcpose uses: a model
that carries joint compliance or joint-error maps is solved with them applied. The Newton step uses the
rigid chain's geometric Jacobian (columns ``[z_i x (p - o_i); z_i]``), which such small corrections barely
change, so convergence stays fast.

**Branches** (6R arms whose axes 2 and 3 are parallel: spherical wrists like the HA-06 or PUMA, and the
UR family) are the signs of the three factors that vanish at the singular configurations:

- shoulder ``(z1 x (o5 - o1)) . z2``: the wrist point ``o5`` (on axis 5) in front of (+) or behind (-)
  axis 1, measured across the arm's plane; zero when the wrist point is over the shoulder;
- elbow ``((o3 - o2) x (o4 - o3)) . z2``: the forearm turned one way (+) or the other (-) from the
  stretched/folded line; zero when axes 2, 3 and the wrist point are in one plane;
- wrist ``(z4 x z6) . z5``: zero when axes 4 and 6 line up.

:func:`singularity_deg` gives each as an angle (deg): for the wrist the angle between axes 4 and 6 from
parallel, for the elbow the angle between the upper arm and the forearm (projected across axis 2) from a
line, for the shoulder the angle seen from axis 2 between the wrist point and the shoulder singularity.

A robot that is not such a 6R arm has no branch (``None``): it is solved from the nearest start
(``qnear``) only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache

import numpy as np

from metrology import ik_analytic
from metrology.chain import link_fixed_transform
from metrology.frames import Array, invert, log_so3, matrix_rpy, rpy_matrix, transform
from metrology.kinematics import actual_angles, forward, link_frames
from metrology.robot import RobotModel

W_ROT = 1000.0  # mm per rad: rotation residuals count like positions at 1 m
BRANCHES = ("shoulder", "elbow", "wrist")
TOL_MM = 1e-7
TOL_RAD = 1e-10
HALVINGS = 4
_SLOT_MAPS: dict[bytes, Array | None] = {}  # Solver's closed-form slot -> branch maps, by geometry


@dataclass(frozen=True)
class Chain:
    """``model`` walked from ``frame`` (4x4: the model's base frame in the frame targets are given in) to
    ``tip`` (4x4: the TCP in the last link's frame). The model's own base in {S} and tool {E} are not used."""

    model: RobotModel
    frame: Array = field(default_factory=lambda: np.eye(4))
    tip: Array = field(default_factory=lambda: np.eye(4))

    @cached_property
    def _bare(self) -> RobotModel:
        base = np.concatenate([self.frame[:3, 3], matrix_rpy(self.frame[:3, :3])])
        return replace(self.model, base=base, tool=np.zeros(3))

    @property
    def n(self) -> int:
        return self.model.n_joints

    @cached_property
    def _corrected(self) -> bool:
        """Whether forward() differs from the rigid chain (joint compliance or joint-error maps)."""
        return any(getattr(self.model, k, None) is not None for k in ("compliance", "joint_errors"))

    def pose(self, q: Array) -> Array:
        """Tip poses (N, 4, 4) in the chain's frame for joints (N, n) rad."""
        return forward(self._bare, np.atleast_2d(q)) @ self.tip

    def frames(self, q: Array) -> Array:
        """Rigid link frames 1..n (N, n, 4, 4) in the chain's frame (no joint corrections)."""
        return link_frames(self._bare.vector(), self.n, np.atleast_2d(q))[:, :-1]

    @cached_property
    def _fixed(self) -> tuple[Array, list[Array]]:
        """The model's base frame in the chain's frame and each link's fixed transform ``F_i`` (with its
        theta; link i = ``F_i Rz(q_i)``), 4x4 mm."""
        b = self._bare.base
        return transform(rpy_matrix(b[3:]), b[:3]), [link_fixed_transform(row) for row in self.model.links]

    def _link_frames(self, qa: Array) -> Array:
        """Rigid link frames 1..n (N, n, 4, 4) at actual angles ``qa`` (N, n) rad: the same chain as
        :func:`metrology.chain.link_frames`, walked as one fixed 4x4 product and one turn about z per link
        (a few array operations per link: this is the inner loop of every Newton step)."""
        base, fixed = self._fixed
        out = np.empty((len(qa), self.n, 4, 4))
        c, s = np.cos(qa), np.sin(qa)
        out[:, :, 3] = (0.0, 0.0, 0.0, 1.0)
        a = np.broadcast_to(base[:3] @ fixed[0], (len(qa), 3, 4))
        for i in range(self.n):
            if i:  # rows x, y, z of the previous frame times F_i, as one (3N, 4) x (4, 4) product
                a = (np.ascontiguousarray(out[:, i - 1, :3]).reshape(-1, 4) @ fixed[i]).reshape(-1, 3, 4)
            x, y = a[:, :, 0], a[:, :, 1]
            ci, si = c[:, i, None], s[:, i, None]
            out[:, i, :3, 0] = ci * x + si * y
            out[:, i, :3, 1] = ci * y - si * x
            out[:, i, :3, 2:] = a[:, :, 2:]
        return out

    def pose_and_jacobian(self, q: Array) -> tuple[Array, Array, Array]:
        """Tip poses (N, 4, 4), the joint Jacobian (N, 6, n): position (mm/rad) then rotation rows, and the
        rigid link frames (N, n, 4, 4)."""
        q = np.atleast_2d(q)
        # the chain at the joints' actual angles (compliance, joint-error maps), as forward() walks it; the
        # corrections' own small derivative is left out of the Jacobian
        qa = actual_angles(self._bare, q) if self._corrected else q
        f = self._link_frames(np.asarray(qa, dtype=float))
        t = f[:, -1] @ self.tip
        z = f[:, :, :3, 2]
        o = f[:, :, :3, 3]
        jac = np.empty((len(q), 6, self.n))
        r = t[:, None, :3, 3] - o
        # z x r, component by component (np.cross costs more than the rest of the Jacobian)
        jac[:, 0] = z[..., 1] * r[..., 2] - z[..., 2] * r[..., 1]
        jac[:, 1] = z[..., 2] * r[..., 0] - z[..., 0] * r[..., 2]
        jac[:, 2] = z[..., 0] * r[..., 1] - z[..., 1] * r[..., 0]
        jac[:, 3:] = np.swapaxes(z, 1, 2)
        return t, jac, f


def pose_error(target: Array, t: Array) -> Array:
    """(N, 6): position (mm) and rotation vector (rad, in the chain's frame) from ``t`` to ``target``."""
    rot = log_so3(target[..., :3, :3] @ np.swapaxes(t[..., :3, :3], -1, -2))
    return np.concatenate([target[..., :3, 3] - t[..., :3, 3], rot], axis=-1)


@dataclass(frozen=True)
class Solution:
    """Joints (N, n) rad, Newton iterations (N,), converged flags, final residual (N, 6: mm, rad), and the
    rigid link frames at ``q`` (N, n, 4, 4; NaN where there is no solution)."""

    q: Array
    iterations: Array
    converged: Array
    residual: Array
    frames: Array | None = None

    @property
    def error_mm(self) -> Array:
        return np.linalg.norm(self.residual[:, :3], axis=1)

    @property
    def error_rad(self) -> Array:
        return np.linalg.norm(self.residual[:, 3:], axis=1)


def newton(
    chain: Chain,
    targets: Array,
    start: Array,
    max_iter: int = 10,
    tol_mm: float = TOL_MM,
    tol_rad: float = TOL_RAD,
    max_step: float = 0.3,
) -> Solution:
    """Joints putting the tip at ``targets`` (N, 4, 4), by damped Gauss-Newton from ``start`` (N, n) rad.

    Rotation rows weigh 1000 mm/rad. A step is a damped least-squares solve (bounded near a singularity,
    and for other than six joints), no joint moves more than ``max_step`` rad, and a step that raises the
    residual is halved (up to 4 times; a row that still gains nothing stops there, at a local minimum:
    an unreachable target). Converged: within ``tol_mm`` and ``tol_rad``.
    """
    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    q = np.array(np.broadcast_to(start, (len(targets), chain.n)), dtype=float)
    w = np.array([1.0, 1.0, 1.0, W_ROT, W_ROT, W_ROT])
    its = np.zeros(len(q), dtype=int)
    t, jac, fr = chain.pose_and_jacobian(q)
    r = pose_error(targets, t)

    def done(res: Array) -> Array:
        return (np.linalg.norm(res[:, :3], axis=1) <= tol_mm) & (np.linalg.norm(res[:, 3:], axis=1) <= tol_rad)

    alive = np.ones(len(q), bool)  # rows still worth iterating (a row whose halved steps no longer help stops)
    for _ in range(max_iter):
        idx = np.flatnonzero(~done(r) & alive)
        if not idx.size:
            break
        jw = jac[idx] * w[None, :, None]
        rw = r[idx] * w
        jt = np.swapaxes(jw, 1, 2)
        a = jt @ jw
        lam = 1e-12 * np.trace(a, axis1=1, axis2=2)[:, None, None]
        dq = np.linalg.solve(a + lam * np.eye(chain.n), (jt @ rw[..., None]))[..., 0]
        dq *= np.minimum(1.0, max_step / np.maximum(np.abs(dq).max(axis=1, keepdims=True), 1e-300))
        cost = np.linalg.norm(rw, axis=1)
        todo = np.arange(len(idx))
        # fancy indexing copies: these are the rows' own arrays
        q_new, t_new, j_new, r_new, f_new = q[idx], t[idx], jac[idx], r[idx], fr[idx]
        for _halving in range(HALVINGS + 1):
            qt = q[idx[todo]] + dq[todo]
            tt, jj, ff = chain.pose_and_jacobian(qt)
            rt = pose_error(targets[idx[todo]], tt)
            ok = np.linalg.norm(rt * w, axis=1) <= cost[todo] * (1 + 1e-12)
            keep = todo[ok]
            q_new[keep], t_new[keep], j_new[keep], r_new[keep], f_new[keep] = qt[ok], tt[ok], jj[ok], rt[ok], ff[ok]
            todo = todo[~ok]
            if not todo.size:
                break
            dq[todo] *= 0.5
        alive[idx[todo]] = False  # no step along the Newton direction lowers the residual: a local minimum
        q[idx], t[idx], jac[idx], r[idx], fr[idx] = q_new, t_new, j_new, r_new, f_new
        its[idx] += 1
    return Solution(q, its, done(r), r, fr)


# -- branches and singularities ---------------------------------------------------------------------------
def has_branches(model: RobotModel) -> bool:
    """A 6R arm whose axes 2 and 3 are parallel (the arms whose branches this module names)."""
    return model.n_joints == 6 and _parallel_23(model.links.tobytes())


@lru_cache(maxsize=64)
def _parallel_23(links: bytes) -> bool:
    rows = np.frombuffer(links).reshape(6, 5)
    f = link_frames(np.concatenate([np.zeros(6), rows.ravel(), np.zeros(3)]), 6, np.zeros((1, 6)))[0]
    return abs(float(f[1, :3, 2] @ f[2, :3, 2])) > math.cos(math.radians(1.0))


def _factors(frames: Array) -> tuple[Array, Array, Array, Array]:
    """Shoulder, elbow and wrist factors (N,) and the three singularity angles (N, 3) rad."""
    z = frames[:, :, :3, 2]
    o = frames[:, :, :3, 3]
    z1, z2, z4, z5, z6 = z[:, 0], z[:, 1], z[:, 3], z[:, 4], z[:, 5]
    o1, o2, o3, o4, o5 = o[:, 0], o[:, 1], o[:, 2], o[:, 3], o[:, 4]
    dot = np.einsum
    shoulder = dot("ni,ni->n", np.cross(z1, o5 - o1), z2)
    upper = o3 - o2
    fore = o4 - o3
    upper_p = upper - dot("ni,ni->n", upper, z2)[:, None] * z2
    fore_p = fore - dot("ni,ni->n", fore, z2)[:, None] * z2
    elbow = dot("ni,ni->n", np.cross(upper_p, fore_p), z2)
    wrist = dot("ni,ni->n", np.cross(z4, z6), z5)
    reach = np.linalg.norm(o5 - o2, axis=1)
    ang = np.stack(
        [
            np.arcsin(np.clip(np.abs(shoulder) / np.maximum(reach, 1e-9), 0, 1)),
            np.arcsin(
                np.clip(
                    np.abs(elbow) / np.maximum(np.linalg.norm(upper_p, axis=1) * np.linalg.norm(fore_p, axis=1), 1e-9),
                    0,
                    1,
                )
            ),
            np.arcsin(np.clip(np.abs(wrist), 0, 1)),
        ],
        axis=1,
    )
    return shoulder, elbow, wrist, ang


def branch(model: RobotModel, q: Array) -> Array | None:
    """Signs (N, 3) of the shoulder, elbow and wrist factors at joints (N, 6) rad (+1 where a factor is 0),
    or None for a robot without named branches (see the module docstring)."""
    if not has_branches(model):
        return None
    return branch_of_frames(link_frames(replace(model, base=np.zeros(6)).vector(), 6, np.atleast_2d(q))[:, :-1])


def branch_of_frames(frames: Array) -> Array:
    """:func:`branch` from link frames (N, 6, 4, 4) in any one frame."""
    s, e, w, _ = _factors(frames)
    return np.where(np.stack([s, e, w], axis=1) < 0, -1, 1)


def singularity_of_frames(frames: Array) -> Array:
    """:func:`singularity_deg` from link frames (N, 6, 4, 4) in any one frame."""
    return np.degrees(_factors(frames)[3])


def singularity_deg(model: RobotModel, q: Array) -> Array | None:
    """Angles (N, 3) deg from the shoulder, elbow and wrist singularities at joints (N, 6) rad, or None."""
    if not has_branches(model):
        return None
    return singularity_of_frames(link_frames(replace(model, base=np.zeros(6)).vector(), 6, np.atleast_2d(q))[:, :-1])


def branch_code(signs: Array) -> Array:
    """An integer 0..7 per row of branch signs (bit 0 shoulder, 1 elbow, 2 wrist; bit set = negative)."""
    s = np.atleast_2d(signs)
    return ((s[:, 0] < 0) * 1 + (s[:, 1] < 0) * 2 + (s[:, 2] < 0) * 4).astype(int)


def wrap_near(model: RobotModel, q: Array, ref: Array) -> Array:
    """Each joint moved by whole turns to the value nearest ``ref`` that stays within the joint limits."""
    q = np.atleast_2d(q).copy()
    ref = np.broadcast_to(ref, q.shape)
    lim = model.limits
    k = np.round((ref - q) / (2 * math.pi))
    cand = q + k * 2 * math.pi
    for shift in (0.0, 1.0, -1.0):  # nearest first; fall back to a neighbouring turn inside the limits
        c = cand + shift * 2 * math.pi
        inside = (c >= lim[:, 0] - 1e-9) & (c <= lim[:, 1] + 1e-9)
        use = inside & ~np.isnan(q)
        q = np.where(use, c, q)
        cand = np.where(use, np.nan, cand)
    return q


def nearest(model: RobotModel, sols: Array, ref: Array, within_limits: bool = True) -> Array:
    """Of solutions (N, K, n), each wrapped by whole turns nearest ``ref`` (N, n), the nearest within the joint
    limits (or anywhere, with ``within_limits=False``) (N, n); NaN rows where none is."""
    n_t, k, n = sols.shape
    w = wrap_near(model, sols.reshape(-1, n), np.repeat(ref, k, axis=0)).reshape(sols.shape)
    lim = model.limits
    inside = np.all((w >= lim[:, 0] - 1e-6) & (w <= lim[:, 1] + 1e-6), axis=2) | (not within_limits)
    d = np.linalg.norm(w - ref[:, None], axis=2)
    d = np.where(np.isnan(d) | ~inside, np.inf, d)
    best = d.argmin(axis=1)
    out = w[np.arange(n_t), best]
    out[~np.isfinite(d.min(axis=1))] = np.nan
    return out


# -- solving with a controller's semantics ------------------------------------------------------------------
class Solver:
    """IK of one chain with the semantics controllers use: the solution on a named branch, or the solution
    nearest a joint vector (UR's ``get_inverse_kin(x, qnear)``).

    Starts: the closed-form solutions of :mod:`metrology.ik_analytic` where the robot has such a layout
    (exact for a nominal model; a calibrated model's few hundredths of a degree are refined by Newton), else
    the nearest entries of an atlas of ``atlas`` seeded random configurations, indexed by tip pose.
    """

    def __init__(self, chain: Chain, max_iter: int = 10, atlas: int = 4096, seed: int = 0) -> None:
        self.chain = chain
        self.max_iter = max_iter
        self.layout = ik_analytic.layout(chain.model)
        self.branched = has_branches(chain.model)
        self._trees: dict[int, tuple[object, Array]] = {}
        self._slot_codes: Array | None = None
        if self.layout is not None and self.branched:
            self._slot_codes = self._slot_map(seed)
        elif self.layout is None:
            from scipy.spatial import cKDTree

            lim = np.clip(chain.model.limits, -math.pi, math.pi)
            self.atlas_q = np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], (atlas, chain.n))
            feats = _features(chain.pose(self.atlas_q))
            codes = branch_code(branch(chain.model, self.atlas_q)) if self.branched else np.zeros(atlas, int)
            for c in np.unique(codes):
                sel = np.flatnonzero(codes == c)
                self._trees[int(c)] = (cKDTree(feats[sel]), sel)

    def _slot_map(self, seed: int) -> Array | None:
        """Which branch each closed-form slot lands on, when that is the same everywhere (it is for a fixed
        geometry; checked on seeded samples of the rigid chain, and every answer is verified anyway); cached
        per geometry, frame, tip and limits."""
        m = self.chain.model
        key = b"".join(
            np.ascontiguousarray(a, dtype=float).tobytes()
            for a in (m.vector(), m.limits, self.chain.frame, self.chain.tip, [seed])
        )
        if key in _SLOT_MAPS:
            return _SLOT_MAPS[key]
        rigid = replace(self.chain, model=replace(m, compliance=None, joint_errors=None))
        lim = np.clip(m.limits, -math.pi, math.pi)
        qs = np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], (64, self.chain.n))
        qs = qs[(singularity_deg(m, qs) > 2.0).all(axis=1)]
        cand = self.starts(rigid.pose(qs))
        codes = np.full(cand.shape[:2], -1)
        ok = ~np.isnan(cand).any(axis=2)
        codes[ok] = branch_code(branch(m, cand[ok]))
        slot = [np.unique(codes[ok[:, k], k]) for k in range(cand.shape[1])]
        out = None
        if all(len(u) == 1 for u in slot) and len({int(u[0]) for u in slot}) == len(slot):
            out = np.array([int(u[0]) for u in slot])
        if len(_SLOT_MAPS) >= 64:
            _SLOT_MAPS.clear()
        _SLOT_MAPS[key] = out
        return out

    def starts(self, targets: Array) -> Array:
        """Unrefined starts (N, K, n) rad, NaN rows where a branch misses: K = 8 closed-form solutions, or the
        nearest atlas entry of each branch present in the atlas."""
        targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
        if self.layout is not None:
            last = invert(self.chain.frame) @ targets @ invert(self.chain.tip)
            return ik_analytic.starts(self.chain.model, last)
        cols = []
        for c in sorted(self._trees):
            tree, sel = self._trees[c]
            _, idx = tree.query(_features(targets), k=1)
            cols.append(self.atlas_q[sel[np.asarray(idx)]])
        return np.stack(cols, axis=1)

    def refine(self, targets: Array, start: Array, ref: Array | None = None) -> Solution:
        """Newton from ``start`` (rows with NaN are left unconverged), joints wrapped by turns nearest ``ref``."""
        targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
        start = np.atleast_2d(start)
        good = ~np.isnan(start).any(axis=1)
        q = np.full(start.shape, np.nan)
        its = np.zeros(len(start), int)
        conv = np.zeros(len(start), bool)
        res = np.full((len(start), 6), np.inf)
        frames = np.full((len(start), self.chain.n, 4, 4), np.nan)
        if good.any():
            s = newton(self.chain, targets[good], start[good], max_iter=self.max_iter)
            q[good], its[good], conv[good], res[good], frames[good] = (
                s.q,
                s.iterations,
                s.converged,
                s.residual,
                s.frames,
            )
        if ref is not None:  # whole turns change no frame
            q = wrap_near(self.chain.model, q, np.broadcast_to(ref, q.shape))
        return Solution(q, its, conv, res, frames)

    def on_branch(self, targets: Array, signs: Array, ref: Array | None = None) -> tuple[Solution, Array]:
        """Solutions on the branch signs (N, 3), wrapped by whole turns nearest ``ref`` (N, n) rad (default
        zero); returns them and a flag per target: converged on the requested branch."""
        if not self.branched:
            raise ValueError(f"robot {self.chain.model.name!r} has no named configuration branches")
        targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
        want = branch_code(np.broadcast_to(signs, (len(targets), 3)))
        cand = self.starts(targets)
        ref = np.zeros(self.chain.n) if ref is None else ref
        if self._slot_codes is not None:
            slot = np.argmax(self._slot_codes[None, :] == want[:, None], axis=1)
            sol = self.refine(targets, cand[np.arange(len(cand)), slot], ref)
            found = self._verify(sol, want)
            # a converged solution on another branch: that slot did not land where the map says; search all
            redo = np.flatnonzero(sol.converged & ~found)
            if redo.size:
                sub, sub_found = self._on_branch_all(
                    targets[redo], cand[redo], want[redo], np.broadcast_to(ref, sol.q.shape)[redo]
                )
                sol.q[redo], sol.iterations[redo], sol.converged[redo], sol.residual[redo] = (
                    sub.q,
                    sub.iterations,
                    sub.converged,
                    sub.residual,
                )
                found[redo] = sub_found
            return sol, found
        return self._on_branch_all(targets, cand, want, ref)

    def _on_branch_all(self, targets: Array, cand: Array, want: Array, ref: Array) -> tuple[Solution, Array]:
        flat = cand.reshape(-1, self.chain.n)
        codes = np.full(len(flat), -1)
        okf = ~np.isnan(flat).any(axis=1)
        codes[okf] = branch_code(branch(self.chain.model, flat[okf]))
        codes = codes.reshape(cand.shape[:2])
        match = codes == want[:, None]
        pick = np.where(match.any(axis=1), match.argmax(axis=1), 0)
        start = np.where(match.any(axis=1)[:, None], cand[np.arange(len(cand)), pick], np.nan)
        sol = self.refine(targets, start, ref)
        return sol, self._verify(sol, want)

    def _verify(self, sol: Solution, want: Array) -> Array:
        found = sol.converged & np.all(np.isfinite(sol.q), axis=1)
        found[found] = branch_code(branch_of_frames(sol.frames[found])) == want[found]
        return found

    def solutions(self, targets: Array) -> Array:
        """Every solution (N, K, n) rad found from the starts, refined on the exact model (NaN: none)."""
        targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
        cand = self.starts(targets)
        n_t, k = cand.shape[:2]
        s = self.refine(np.repeat(targets, k, axis=0), cand.reshape(-1, self.chain.n))
        q = np.where(s.converged[:, None], s.q, np.nan)
        return q.reshape(n_t, k, self.chain.n)

    def near(self, targets: Array, qnear: Array) -> Solution:
        """The solution nearest ``qnear`` (N, n) rad in joint space, whole turns included and within the joint
        limits: of every solution found (closed-form starts refined; with no closed form, the atlas starts
        and ``qnear`` itself refined)."""
        targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
        qnear = np.array(np.broadcast_to(qnear, (len(targets), self.chain.n)), dtype=float)
        if self.layout is None:  # atlas starts are not solutions: refine each, with qnear itself, then choose
            return self._near_refined(targets, qnear)
        sols = self.solutions(targets)
        pick = nearest(self.chain.model, sols, qnear)
        return self.refine(targets, pick, qnear)

    def _near_refined(self, targets: Array, qnear: Array) -> Solution:
        starts = [qnear] + [c for c in np.moveaxis(self.starts(targets), 1, 0)]
        best: Solution | None = None
        dist = np.full(len(targets), np.inf)
        for s0 in starts:
            s = self.refine(targets, s0, qnear)
            d = np.where(s.converged, np.linalg.norm(s.q - qnear, axis=1), np.inf)
            if best is None:
                best, dist = s, d
                continue
            take = d < dist
            for name in ("q", "iterations", "converged", "residual", "frames"):
                getattr(best, name)[take] = getattr(s, name)[take]
            dist = np.minimum(d, dist)
        return best


def _features(t: Array, arm_mm: float = 200.0) -> Array:
    """A pose as 9 numbers (mm): origin and the tips of 200 mm x and z arrows, for nearest-pose lookups."""
    o = t[:, :3, 3]
    return np.concatenate([o, o + arm_mm * t[:, :3, 0], o + arm_mm * t[:, :3, 2]], axis=1)


def chain_of(model: RobotModel, frame: Array | None = None, tip: Array | None = None) -> Chain:
    """A :class:`Chain` (identity frame and tip by default)."""
    return Chain(model, np.eye(4) if frame is None else frame, np.eye(4) if tip is None else tip)


__all__ = [
    "BRANCHES",
    "Chain",
    "Solution",
    "Solver",
    "branch",
    "branch_code",
    "chain_of",
    "has_branches",
    "newton",
    "pose_error",
    "singularity_deg",
    "wrap_near",
]
