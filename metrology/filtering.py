"""Program filtering: the target a controller must be given, with its own kinematics, so that the robot
reaches the pose the original target meant (mm, rad).

For each target (a flange pose in the controller's base frame):

1. the controller's solution of the *original* target with its own model (``controller``): on the given
   configuration branch, or (``near`` mode, UR's ``get_inverse_kin(x, qnear)``) the solution nearest the
   joints the robot stands at, following the program's order;
2. the calibrated model's solution on the same branch, by Newton from the controller's;
3. the filtered target: the controller model's forward kinematics of those joints, which the controller's
   own inverse kinematics maps back to them (checked: step 4);
4. a check that the controller, given the filtered target, takes those joints: on the branch, or (near
   mode) from the joints of the previous filtered target.

Both models are walked from their controller frames (:class:`metrology.robot.ControllerFrames`): the
calibrated model's base in {S} and its measuring tool {E} are not used. No file I/O here; joint limits
are checked by the caller with the drivers' target validation.

**Where the targets' frame is.** Measurements of the tool cannot tell a turn of the robot's base about axis 1
(or a shift along it) from a constant error of joint 1 (or of d1): ``base Rz(e) Rz(q1)`` is ``base Rz(q1 + e)``.
A calibration puts such a constant wherever its parameterisation puts it (arcpose drops theta1 and d1, so the
base takes it; a joint-error map with low orders over a limited span takes part of it), and the calibrated
controller base frame (:func:`controller_base`) can be turned about axis 1 by the joints' constant lag
(backlash on a one-sided approach, the mean of the transmission error over the calibrated span: thousandths of
a degree, 0.1 mm at 1 m). Its predictions in {S} are right whatever the split. So the targets' frame must be
registered in the same {S}: a user frame (fixture, workpiece) measured by the same tracker in the same set-up,
brought into the controller base through the calibrated model (:func:`registered_frame`). A frame known only
relative to the physical base (CAD, fiducials on the base) carries that turn as an error of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from metrology import controller_conf, ik
from metrology.errors import InputError
from metrology.frames import Array, invert, log_so3, rpy_matrix, transform
from metrology.robot import RobotModel

SINGULAR_DEG = 2.0


def frame_matrix(v: Array) -> Array:
    """4x4 of a 6-vector x, y, z (mm), roll, pitch, yaw (rad): ``Trans Rz(yaw) Ry(pitch) Rx(roll)``."""
    return transform(rpy_matrix(v[3:]), v[:3])


def controller_base(model: RobotModel) -> Array:
    """4x4 pose (mm) in {S} of the model's controller base frame: its base times ``controller.base``
    (:class:`InputError` naming the field when the model has none)."""
    c = model.controller
    if c is None or c.base is None:
        raise InputError(f"model {model.name!r}", "needs controller.base (where the controller's base frame lies)")
    return frame_matrix(model.base) @ frame_matrix(c.base)


def registered_frame(model: RobotModel, frame_s: Array) -> Array:
    """A frame measured in {S} (4x4 mm, or (N, 4, 4): a user frame, a fixture, TCP targets) expressed in the
    controller base frame of ``model`` as the calibrated model places it (see "Where the targets' frame is")."""
    return invert(controller_base(model)) @ np.asarray(frame_s, dtype=float)


def controller_chain(model: RobotModel, role: str) -> ik.Chain:
    """The chain of ``model`` from the controller's base frame to its flange; :class:`InputError` naming the
    missing ``controller.*`` field when the model does not say where they are."""
    c = model.controller
    missing = ["controller"] if c is None else c.missing()
    if missing:
        raise InputError(
            f"{role} model {model.name!r}",
            f"needs {', '.join(missing)} (where the controller's base frame, flange and joint zeros lie in the "
            "model) to filter programs; add the field to the arcpose.robot/1 file",
        )
    return ik.Chain(model, invert(frame_matrix(c.base)), frame_matrix(c.flange))


@dataclass(frozen=True)
class FilterResult:
    """Per target (N rows): joints in arcpose's convention (rad), poses 4x4 (mm) in the controller base."""

    controller_q: Array  # (N, n) the controller's own solution of the original target (NaN: it has none)
    filtered_q: Array  # (N, n) the calibrated model's solution = the joints of the filtered target
    filtered: Array  # (N, 4, 4) flange pose to give the controller
    iterations: Array  # (N,) Newton iterations of the calibrated solve
    residual_mm: Array  # (N,) the calibrated model's flange position residual
    residual_rad: Array  # (N,)
    correction_mm: Array  # (N,) |filtered - original| position
    correction_deg: Array  # (N,) rotation angle between them
    branch: Array | None  # (N, 3) signs at the filtered joints (controller model), or None
    singular_deg: Array | None  # (N, 3) shoulder, elbow, wrist angles from singularity (min of both models)
    reached: Array  # (N,) bool: the calibrated model reaches the target on the branch
    kept: Array  # (N,) bool: the controller maps the filtered target back to filtered_q


def _follow_turns(model: RobotModel, q: Array) -> None:
    """In place: each row's joints moved by whole turns nearest the row before (within the limits). A loop over
    Python floats (each row depends on the one before; numpy's per-element access costs more than the sums)."""
    lo = (model.limits[:, 0] - 1e-9).tolist()
    hi = (model.limits[:, 1] + 1e-9).tolist()
    two_pi = 2 * math.pi
    finite = np.isfinite(q).all(axis=1).tolist()
    rows = q.tolist()
    prev = None
    for k, row in enumerate(rows):
        if not finite[k]:
            continue
        if prev is not None:
            for j, x in enumerate(row):
                c = x + round((prev[j] - x) / two_pi) * two_pi
                for v in (c, c + two_pi, c - two_pi):
                    if lo[j] <= v <= hi[j]:
                        row[j] = v
                        break
            q[k] = row
        prev = row


def _near_sequence(
    model: RobotModel,
    sols: Array,
    start: Array,
    prev: Array | None = None,
    resets: Array | None = None,
    anyway: bool = False,
    until: Array | None = None,
) -> tuple[Array, Array]:
    """Follow the program: of the solutions (N, K, n) of each target, the one nearest the joints before it
    (within the limits). ``prev`` (N, n): those joints when known (verification; ``anyway``: where none is
    within the limits, the nearest anyway, as without ``prev``); else the previous choice (``start`` first),
    or ``resets[k]`` where a joint move put the robot there (finite rows). Returns the choices (N, n) and how
    much farther the next nearest solution lies (N,) rad (inf: none). ``until`` (N, n), without ``prev``: the
    choices of an earlier follow of the same solutions; the follow stops at the first row whose choice equals
    it (the rows after it would follow as before), and only the rows before it are returned."""
    n_t = len(sols)
    out = np.full((n_t, sols.shape[2]), np.nan)
    margin = np.full(n_t, np.inf)
    lo, hi = model.limits[:, 0] - 1e-6, model.limits[:, 1] + 1e-6
    two_pi = 2 * math.pi
    if prev is not None:
        w = sols + two_pi * np.round((prev[:, None] - sols) / two_pi)
        w = np.where(w > hi, w - two_pi, np.where(w < lo, w + two_pi, w))
        d = np.linalg.norm(w - prev[:, None], axis=2)
        d = np.where(np.isnan(d), np.inf, d)
        inside = np.all((w >= lo) & (w <= hi), axis=2)
        d = np.where(inside | (anyway & ~inside.any(axis=1, keepdims=True)), d, np.inf)
        best = d.argmin(axis=1)
        out = w[np.arange(n_t), best]
        ds = np.sort(d, axis=1)
        out[~np.isfinite(ds[:, 0])] = np.nan
        if ds.shape[1] > 1:
            with np.errstate(invalid="ignore"):  # inf - inf where no solution is within reach
                margin = ds[:, 1] - ds[:, 0]
        return out, np.where(np.isnan(margin), np.inf, margin)
    # a loop over Python floats (each choice depends on the one before; numpy's per-call cost on 8 x 6 numbers
    # is most of the time), the same arithmetic as the vectorised branch above
    lo_l, hi_l = lo.tolist(), hi.tolist()
    n = sols.shape[2]
    rows = sols.tolist()
    usable = (~np.isnan(sols).any(axis=2)).tolist()
    jumped = None if resets is None else np.isfinite(resets).all(axis=1).tolist()
    here = np.asarray(start, dtype=float).tolist()
    inf = math.inf
    for k in range(n_t):
        if jumped is not None and jumped[k]:
            here = resets[k].tolist()
        found = []  # (distance, inside the limits, joints) of each usable solution
        for c, ok in zip(rows[k], usable[k], strict=True):
            if not ok:
                continue
            w = [0.0] * n
            s2 = 0.0
            inside = True
            for j in range(n):
                x = c[j]
                v = x + two_pi * round((here[j] - x) / two_pi)  # the turn nearest the joints before
                if v > hi_l[j]:
                    v -= two_pi
                elif v < lo_l[j]:
                    v += two_pi
                if v < lo_l[j] or v > hi_l[j]:
                    inside = False
                e = v - here[j]
                s2 += e * e
                w[j] = v
            found.append((math.sqrt(s2), inside, w))
        if not found:
            continue
        # none within the limits: the nearest anyway, for the limit check to name
        any_inside = any(f[1] for f in found)
        dd = [f[0] if (f[1] or not any_inside) else inf for f in found]
        best = min(range(len(dd)), key=dd.__getitem__)
        second = min((d for i, d in enumerate(dd) if i != best), default=inf)
        margin[k] = second - dd[best] if second < inf else inf
        pick = found[best][2]
        if until is not None and until[k].tolist() == pick:
            return out[:k], margin[:k]
        out[k] = pick
        here = pick
    return out, margin


AMBIGUOUS = 4.0  # another start this near (in units of the chosen start's own error): choose from refined solutions


def _near_check(
    model: RobotModel,
    solver: ik.Solver,
    targets: Array,
    start: Array,
    prev: Array,
    anyway: bool = False,
    starts: Array | None = None,
    keep: bool = False,
) -> Array:
    """The controller's near-mode solutions (N, n) rad of targets whose preceding joints ``prev`` (N, n) are
    known, cheaply: the nearest of the closed-form starts (``starts``, else computed), refined once. Where that
    refinement fails, or another start lies almost as near (within ``AMBIGUOUS`` times the chosen start's
    error, ~0 for a model the closed form is exact for), the nearest of every refined solution, as
    :func:`_near_sequence` gives it (``anyway``: passed on). ``keep``: those rows of ``starts`` are replaced
    by the refined solutions in place (a later follow of the same targets then sees them)."""
    cand = solver.starts(targets) if starts is None else starts
    pick, margin = _near_sequence(model, cand, start, prev, anyway=anyway)
    sol = solver.refine(targets, pick, pick)
    q = np.where(sol.converged[:, None], sol.q, np.nan)
    err = np.linalg.norm(np.nan_to_num(q - pick, nan=np.inf), axis=1)
    bad = np.isfinite(pick).all(axis=1) & (~np.isfinite(err) | (margin <= AMBIGUOUS * err + 1e-9))
    bad |= np.isfinite(pick).all(axis=1) & _turn_ambiguous(model, cand, prev, pick, AMBIGUOUS * err + 1e-9)
    if bad.any():
        rows = np.flatnonzero(bad)
        every = solver.solutions(targets[rows])
        q[rows] = _near_sequence(model, every, start, prev[rows], anyway=anyway)[0]
        if keep and starts is not None:
            starts[rows] = every
    return q


def _turn_ambiguous(model: RobotModel, cand: Array, prev: Array, pick: Array, tol: Array) -> Array:
    """(N,) rows whose choice the starts' errors (up to ``tol`` (N,) rad a joint) could change through a whole
    turn: a joint of a start half a turn from the joints before (``prev``), where its refined angle may round to
    the other turn, or within ``tol`` of a limit, where it may be shifted by a turn, or not. A row is ambiguous
    when the choice ``pick`` has such a joint, or when another start with one could then come within ``tol``
    of it (nearer than the choice, or almost)."""
    lo = model.limits[:, 0] - 1e-6
    hi = model.limits[:, 1] + 1e-6
    two_pi = 2 * math.pi
    t = tol[:, None, None]
    p = prev[:, None]
    w0 = cand + two_pi * np.round((p - cand) / two_pi)  # (N, K, n): each joint's turn nearest prev
    other = w0 - two_pi * np.sign(w0 - p)  # the turn on the other side of prev
    # the values a joint may take once refined: its turn, the other one near half a turn; each shifted by a
    # turn when beyond a limit, both when within tol of it
    turns = [w0, np.where(np.abs(w0 - p) > math.pi - t, other, np.nan)]
    vals = []
    for v in turns:
        vals += [v, np.where(v > hi - t, v - two_pi, np.nan), np.where(v < lo + t, v + two_pi, np.nan)]
    reach = []
    for v in vals:
        ok = (v >= lo - t) & (v <= hi + t)
        reach.append(np.where(ok, v, np.nan))
    det = np.where(w0 > hi, w0 - two_pi, np.where(w0 < lo, w0 + two_pi, w0))  # what the follow took
    with np.errstate(invalid="ignore"):
        count = sum(((np.abs(v - det) > 1e-9) & np.isfinite(v)).astype(int) for v in reach)  # other values
        lower = np.fmin.reduce([np.abs(v - p) for v in reach])  # nearest value's distance, per joint
        lower = np.sqrt(np.sum(np.maximum(lower - t, 0.0) ** 2, axis=2))  # (N, K)
        d_det = np.linalg.norm(det - p, axis=2)
    lower = np.where(np.isnan(lower), np.inf, lower)
    d_det = np.where(np.isnan(d_det), np.inf, d_det)
    d_pick = np.linalg.norm(pick - prev, axis=1)
    mine = np.argmin(np.abs(d_det - d_pick[:, None]), axis=1)  # the start the choice came from
    rows = np.arange(len(cand))
    own = (count[rows, mine] > 0).any(axis=1)  # the choice itself may take another turn
    # a start with such a joint that could come near the choice (the margin to starts without one is checked
    # by the caller)
    rivals = (lower <= (d_pick + 2 * tol)[:, None]) & (count > 0).any(axis=2)
    rivals[rows, mine] = False
    return own | rivals.any(axis=1)


def _stood_at(q: Array, start: Array, resets: Array | None) -> Array:
    """(N, n): the joints the robot stands at before each target of a program whose chosen joints are ``q``
    (NaN rows: the target was skipped and the robot stayed), from ``start``, and ``resets`` rows (finite)
    where a joint move just before a target put it there."""
    prev = np.empty_like(q)
    here = np.asarray(start, dtype=float)
    for k in range(len(q)):
        if resets is not None and np.isfinite(resets[k]).all():
            here = resets[k]
        prev[k] = here
        if np.isfinite(q[k]).all():
            here = q[k]
    return prev


def _near_program(
    model: RobotModel, solver: ik.Solver, targets: Array, start: Array, resets: Array | None, fixes: int = 8
) -> Array:
    """The controller's near-mode solutions (N, n) rad of a program's targets in order: what
    :func:`_near_sequence` of every refined solution gives (``anyway``: the nearest also beyond the limits,
    for the limit check to name), without refining all of them. The order is followed on the closed-form
    starts and the choices refined; :func:`_near_check` then checks every choice from the refined one before
    it. The first one it changes is taken (exact: the ones before it are checked) and the order followed again
    from there, on the starts, only until it meets the earlier follow (each choice depends on the one before
    alone, so from there on nothing changes): those rows are refined and checked again, not the whole rest of
    the program. After ``fixes`` such changes, every solution of the rest is refined."""
    cand = solver.starts(targets)
    n_t = len(targets)
    known = resets is not None and bool(np.isfinite(resets[1:]).all()) if n_t > 1 else True
    if known:  # a joint move before every target: each target's preceding joints are known
        prev = _stood_at(np.full(cand.shape[::2], np.nan), start, resets)
        return _near_check(model, solver, targets, start, prev, True, cand)
    start = np.asarray(start, dtype=float)

    def refined(rows: slice, picks: Array) -> Array:
        sol = solver.refine(targets[rows], picks, picks)
        return np.where(sol.converged[:, None], sol.q, np.nan)

    def check(lo: int, hi: int, here: Array) -> Array:
        part = None if resets is None else resets[lo:hi]
        prev = _stood_at(q[lo:hi], here, part)
        return _near_check(model, solver, targets[lo:hi], here, prev, True, cand[lo:hi], keep=True)

    first = _near_sequence(model, cand, start, resets=resets)[0]  # the follow on the starts
    q = refined(slice(0, n_t), first)
    checked = check(0, n_t, start)
    k0 = 0  # rows before k0 are checked and final
    here = start  # where the robot stands before row k0
    for _ in range(fixes + 1):
        same = (np.isnan(checked[k0:]) == np.isnan(q[k0:])).all(axis=1)
        same &= (np.nan_to_num(np.abs(checked[k0:] - q[k0:])) < 1e-12).all(axis=1)
        if same.all():
            return q
        k = k0 + int(np.argmin(same))
        # where the robot stands before row k (the checked rows before it, a joint move just before it)
        before = _stood_at(q[k0 : k + 1], here, None if resets is None else resets[k0 : k + 1])[-1]
        q[k] = checked[k]
        here = q[k] if np.isfinite(q[k]).all() else before  # and after it
        k0 = k + 1
        if k0 == n_t:
            return q
        # follow again from row k0 until the choices meet the earlier follow's
        part = None if resets is None else resets[k0:]
        new = _near_sequence(model, cand[k0:], here, resets=part, until=first[k0:])[0]
        j = k0 + len(new)  # rows k0 .. j - 1 changed; from j on, the follow is as before
        if j > k0:
            first[k0:j] = new
            q[k0:j] = refined(slice(k0, j), new)
        # rows k0 .. j (row j: the joints before it changed) checked again from the new choices
        hi = min(j + 1, n_t)
        checked[k0:hi] = check(k0, hi, here)
    part = None if resets is None else resets[k0:]
    q[k0:] = _near_sequence(model, solver.solutions(targets[k0:]), here, resets=part, anyway=True)[0]
    return q


def filter_poses(
    calibrated: RobotModel,
    controller: RobotModel,
    targets: Array,
    *,
    branch: Array | None = None,
    start: Array | None = None,
    ref: Array | None = None,
    resets: Array | None = None,
    max_iter: int = 10,
) -> FilterResult:
    """Filter flange poses ``targets`` (N, 4, 4) given in the controller's base frame.

    ``branch`` (N, 3) signs: the configuration each target asks for (branch mode); else near mode from
    ``start`` (n,) rad, the joints the robot stands at before the first target. ``ref`` (N, n): in branch
    mode, joints near which whole turns are chosen (default: the previous target's, zero first).
    ``resets`` (N, n), near mode: where a joint move between targets leaves the robot (NaN rows: none).
    """
    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    n_t = len(targets)
    cc = controller_chain(controller, "controller")
    cal = controller_chain(calibrated, "calibrated")
    if controller.n_joints != calibrated.n_joints:
        raise InputError("controller model", "has a different number of joints than the calibrated model")
    n = controller.n_joints
    solver = ik.Solver(cc, max_iter=max_iter)
    csolver = ik.Solver(cal, max_iter=max_iter)
    if branch is not None:
        sol, found = csolver.on_branch(targets, branch, ref)
        if ref is None:  # whole turns nearest the previous target's joints
            _follow_turns(calibrated, sol.q)
        # the controller's own solution of the original targets (for the report): Newton from the corrected
        # joints, a few hundredths of a degree away, on the same branch
        good = np.isfinite(sol.q).all(axis=1)
        q_ctrl = np.full_like(sol.q, np.nan)
        if good.any():
            ctrl = ik.newton(cc, targets[good], sol.q[good], max_iter=max_iter)
            same = ctrl.converged & (ik.branch_code(ik.branch_of_frames(ctrl.frames)) == ik.branch_code(branch[good]))
            q_ctrl[np.flatnonzero(good)[same]] = ctrl.q[same]
    else:
        # the branch the controller takes for the original targets, in program order; the calibrated model's
        # solution on it by Newton from the controller's (its own nearest solution where the controller has none)
        start = np.zeros(n) if start is None else np.asarray(start, dtype=float)
        q_ctrl = _near_program(controller, solver, targets, start, resets)
        miss = ~np.isfinite(q_ctrl).all(axis=1)
        seed = q_ctrl.copy()
        if miss.any():
            prev = seed.copy()
            prev[0] = np.where(np.isfinite(prev[0]), prev[0], start)
            for k in range(1, n_t):
                if not np.isfinite(prev[k]).all():
                    prev[k] = prev[k - 1]
            before = np.vstack([start[None], prev[:-1]])
            seed[miss] = ik.nearest(calibrated, csolver.solutions(targets[miss]), before[miss], within_limits=False)
        sol = csolver.refine(targets, seed, seed)
        found = sol.converged.copy()
    ok = found & sol.converged
    q_cal = np.where(ok[:, None], sol.q, np.nan)
    b_cal = ik.branch_of_frames(np.nan_to_num(sol.frames)) if ik.has_branches(controller) else None
    filtered = np.full((n_t, 4, 4), np.nan)
    filtered[ok] = cc.pose(q_cal[ok])
    # the controller given the filtered targets
    kept = ok.copy()
    if ok.any():
        if branch is not None:
            back, found = solver.on_branch(filtered[ok], b_cal[ok], q_cal[ok])
            kept[ok] = found & (np.abs(back.q - q_cal[ok]).max(axis=1) < 1e-6)
        else:
            prev = np.vstack([np.asarray(start, dtype=float)[None], q_cal[:-1]])
            for k in range(n_t):
                if resets is not None and np.isfinite(resets[k]).all():
                    prev[k] = resets[k]  # a joint move just before
                elif k and not np.isfinite(prev[k]).all():
                    prev[k] = prev[k - 1]  # a refused target leaves the robot where the one before took it
            idx = np.flatnonzero(ok)
            q_back = _near_check(controller, solver, filtered[idx], start, prev[idx])
            kept[idx] = np.abs(np.nan_to_num(q_back, nan=np.inf) - q_cal[idx]).max(axis=1) < 1e-6
    return _result(controller, targets, q_ctrl, sol, ok, filtered, kept)


def _result(
    controller: RobotModel,
    targets: Array,
    q_ctrl: Array,
    sol: ik.Solution,
    ok: Array,
    filtered: Array,
    kept: Array,
) -> FilterResult:
    """The :class:`FilterResult` of a filter run: branches, singularity distances and correction sizes."""
    q_cal = np.where(ok[:, None], sol.q, np.nan)
    has_b = ik.has_branches(controller)
    sing = None
    b_cal = None
    if has_b:
        b_cal = ik.branch_of_frames(np.nan_to_num(sol.frames))
        s1 = ik.singularity_deg(controller, np.nan_to_num(q_cal))
        s2 = ik.singularity_of_frames(np.nan_to_num(sol.frames))
        sing = np.where(ok[:, None], np.minimum(s1, s2), np.nan)
    corr_mm = np.linalg.norm(filtered[:, :3, 3] - targets[:, :3, 3], axis=1)
    rel = filtered[:, :3, :3] @ np.swapaxes(targets[:, :3, :3], 1, 2)
    corr_deg = np.degrees(np.linalg.norm(log_so3(np.nan_to_num(rel)), axis=1))  # exact near 0, unlike arccos
    return FilterResult(
        controller_q=q_ctrl,
        filtered_q=q_cal,
        filtered=filtered,
        iterations=sol.iterations,
        residual_mm=np.linalg.norm(sol.residual[:, :3], axis=1),
        residual_rad=np.linalg.norm(sol.residual[:, 3:], axis=1),
        correction_mm=corr_mm,
        correction_deg=corr_deg,
        branch=b_cal,
        singular_deg=sing,
        reached=ok,
        kept=kept,
    )


def filter_configured(
    calibrated: RobotModel,
    controller: RobotModel,
    targets: Array,
    scheme: str,
    want: Array,
    check: Array,
    start: Array | None = None,
    resets: Array | None = None,
    max_iter: int = 10,
) -> tuple[FilterResult, Array]:
    """Filter flange poses ``targets`` (N, 4, 4, controller base) for a controller that picks solutions by
    configuration data (:mod:`metrology.controller_conf`: ``abb`` confdata, ``kuka`` Status and Turn).

    ``want`` (N, m): each target's configuration data; ``check`` (N,) bool: whether the controller holds the
    target to it (not with ABB's ``ConfL\\Off``, nor for KUKA's LIN and CIRC: there the controller takes the
    solution nearest the joints it stands at), in program order from ``start`` (n,) rad; ``resets`` (N, n):
    where a joint move between targets leaves the robot (NaN rows: none). Returns the result and the
    configuration data (N, m) of the filtered targets (the controller model's, at the corrected joints; -1
    rows where unsolved)."""
    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    want = np.atleast_2d(np.asarray(want, dtype=int))
    check = np.broadcast_to(np.asarray(check, dtype=bool), (len(targets),))
    conf = controller_conf.scheme(scheme)
    cc = controller_chain(controller, "controller")
    cal = controller_chain(calibrated, "calibrated")
    if controller.n_joints != calibrated.n_joints:
        raise InputError("controller model", "has a different number of joints than the calibrated model")
    n = controller.n_joints
    start = np.zeros(n) if start is None else np.asarray(start, dtype=float)
    solver = ik.Solver(cc, max_iter=max_iter)
    csolver = ik.Solver(cal, max_iter=max_iter)
    q_ctrl = controller_conf.select(cc, conf, solver.solutions(targets), want, check, start, resets)
    # the calibrated model's solution by Newton from the controller's (a few hundredths of a degree away)
    sol = csolver.refine(targets, q_ctrl)
    ok = sol.converged & np.isfinite(sol.q).all(axis=1)
    if ok.any():  # the same whole turns as the controller's solution
        sol.q[ok] = ik.wrap_near(calibrated, sol.q[ok], q_ctrl[ok])
    q_cal = np.where(ok[:, None], sol.q, np.nan)
    filtered = np.full((len(targets), 4, 4), np.nan)
    new_conf = np.full(want.shape, -1)
    kept = ok.copy()
    if ok.any():
        filtered[ok] = cc.pose(q_cal[ok])
        new_conf[ok] = conf(cc, q_cal[ok])
        # the controller given the filtered targets, with their configuration data, standing where the
        # previous filtered target took it
        prev = np.vstack([start[None], q_cal[:-1]])
        for k in range(len(prev)):
            if resets is not None and np.isfinite(resets[k]).all():
                prev[k] = resets[k]  # a joint move just before
            elif k and not np.isfinite(prev[k]).all():
                prev[k] = prev[k - 1]  # a refused target leaves the robot where the one before took it
        idx = np.flatnonzero(ok)
        ask = np.where(want == controller_conf.ANY, controller_conf.ANY, new_conf)  # what the target states
        back = controller_conf.select(cc, conf, solver.solutions(filtered[idx]), ask[idx], check[idx], start, prev[idx])
        kept[idx] = np.abs(np.nan_to_num(back, nan=np.inf) - q_cal[idx]).max(axis=1) < 1e-6
    return _result(controller, targets, q_ctrl, sol, ok, filtered, kept), new_conf


def tcp_residual(chain: ik.Chain, q: Array, targets_tcp: Array) -> Array:
    """(N, 6) pose error of the chain's tip at ``q`` against TCP targets (mm, rad)."""
    return ik.pose_error(targets_tcp, chain.pose(q))


__all__ = [
    "SINGULAR_DEG",
    "FilterResult",
    "controller_base",
    "controller_chain",
    "filter_configured",
    "filter_poses",
    "frame_matrix",
    "registered_frame",
]
