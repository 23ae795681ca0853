"""Which harmonics of each joint's transmission error a data set supports, chosen on held-out sweeps.

Nothing about the error's form is assumed beyond smoothness in the joint's own angle: every joint
gets candidate orders 1, 1.5, 2, ... cycles per revolution (half orders because an intermediate gear
stage need not turn a whole number of times per joint turn, and over a calibrated range of less than
a turn they also follow other non-integer terms), up to the highest order its angles can pin down:
one per 6 distinct angles the joint was seen at, or, where they are evenly spread, any order whose
period spans ``GAP_SAMPLES`` times the widest gap between them (an error that turns faster is free
to do anything within that gap), at most ``max_order``. Evenly spread angles
(:func:`metrology.planning.spread`) thus allow higher orders than random ones. A greedy forward
selection adds, one at a time, the harmonic (a cos and sin pair) that most lowers the prediction
error of sweeps held out of the fit, in ``folds``-fold cross-validation grouped by sweep. It stops
when the best addition lowers the held-out error by less than ``gain`` times the held-out residual
variance (a useless pair raises it by about 2 of them; the best of some hundreds of useless
candidates can still lower it by a few, hence 8).

The grid is a discretisation, not a claim about the error: over a calibrated range of less than a
turn, a term between two grid orders is followed by neither well. So before each addition the
``TOP_K`` best grid candidates are each moved off the grid, by up to one grid step, to where the same
grouped held-out error is least (a search in steps of 0.05), and the best of them, refined, is what
the gain test judges and what is added; once the selection stops, ``REFINE_PASSES`` coordinate-search
passes refine every chosen order again with the others in place. Since the orders are then
estimated from the data, :func:`metrology.identify.identify` (``free_orders``) takes the order of each
well-determined term as a free parameter in its jackknife covariance, so the sigmas include it.

The problem is linearised at the fit without joint errors (geometric or compliant): the error terms
are small angle offsets, so the Jacobian there is exact to first order. Every trial is then a
solve of normal equations assembled once (fold by fold), which keeps the search to milliseconds.
Units: rad; harmonics in cycles per revolution of the joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from metrology.frames import Array
from metrology.identify import Identification, PointSet, PoseSet, _residuals, _whitening, extra_terms
from metrology.joint_errors import MAX_HARMONIC, JointErrorTerms

MAX_ORDER = 32  # a ceiling: the spacing of each joint's angles sets its own (see _max_orders)
FOLDS = 20  # more folds: each trial fit sees 95 % of the sweeps, nearer to the final fit than 80 % (5 folds)
GAIN = 8.0
ORDER_STEP = 0.5  # candidate orders on a half-integer grid: gear stages need not turn whole times per joint turn
SAMPLES_PER_PAIR = 6  # up to order distinct angles / 6 is always tried (too few angles for any more: see below)
FEWEST_PER_PAIR = 2  # beyond it, at least this many distinct angles per order,
GAP_SAMPLES = 3.0  # and a period that spans this many times the widest gap between the joint's angles


@dataclass
class OrderChoice:
    """The chosen harmonics per joint (1-based) and how the held-out error went as they were added."""

    harmonics: dict[int, tuple[int, ...]]
    steps: list[dict] = field(default_factory=list)  # per addition: joint, harmonic, held-out SSE
    start_sse: float = float("nan")
    held_out_variance: float = float("nan")  # mean squared whitened held-out residual of the choice

    candidates: dict[int, int] = field(default_factory=dict)  # highest order tried per joint
    refined: list[dict] = field(default_factory=list)  # per chosen pair: joint, order after refinement

    def to_dict(self) -> dict:
        return {
            "harmonics": {str(j): list(h) for j, h in self.harmonics.items()},
            "max_order_tried": {str(j): h for j, h in self.candidates.items()},
            "held_out_sse_start": self.start_sse,
            "held_out_variance": self.held_out_variance,
            "additions": self.steps,
            "refined": self.refined,
        }


def candidate_orders(highest: int) -> list[float]:
    """Candidate orders 1, 1.5, 2, ... ``highest`` (cycles per joint revolution)."""
    return [1 + ORDER_STEP * k for k in range(int(round((highest - 1) / ORDER_STEP)) + 1)]


def _max_orders(joints: Array, max_order: int) -> dict[int, int]:
    """Highest candidate order of each joint (angles in rad): distinct angles // ``SAMPLES_PER_PAIR``, or
    higher where the angles are evenly spread: up to distinct // ``FEWEST_PER_PAIR`` as long as the
    period spans ``GAP_SAMPLES`` times the widest gap between them. At most ``max_order``."""
    out = {}
    for j in range(joints.shape[1]):
        distinct = np.unique(np.round(joints[:, j], 4))
        gap = float(np.max(np.diff(distinct))) if distinct.size > 1 else math.inf
        by_gap = min(2.0 * math.pi / (GAP_SAMPLES * gap) if gap > 0 else math.inf, distinct.size // FEWEST_PER_PAIR)
        out[j + 1] = int(min(max_order, MAX_HARMONIC, max(distinct.size // SAMPLES_PER_PAIR, by_gap)))
    return out


def choose_harmonics(
    base: Identification,
    data: PoseSet | PointSet,
    groups: Array,
    max_order: int = MAX_ORDER,
    folds: int = FOLDS,
    gain: float = GAIN,
    joints: tuple[int, ...] | None = None,
    refine: bool = True,
) -> OrderChoice:
    """Greedy forward selection of harmonics on held-out sweeps, linearised at ``base`` (an
    identification of the same data without joint errors). ``groups`` gives each observation's
    sweep (a pose per sweep, or each point's sweep)."""
    n = base.nominal.n_joints
    orders = _max_orders(data.joints, max_order)
    if joints is not None:
        orders = {j: h for j, h in orders.items() if j in joints}
    orders = {j: h for j, h in orders.items() if h >= 1}
    cand = JointErrorTerms({j: candidate_orders(h) for j, h in orders.items()}, n)
    if not len(cand):
        return OrderChoice({}, candidates=orders)
    p = np.concatenate([base.vector, np.zeros(len(cand))])
    extra = extra_terms(base.terms, cand, data.joints)
    white = _whitening(p, n, data)
    r, jac = _residuals(p, n, data, white, extra)
    n_fixed = len(p) - len(cand)
    cols_fixed = [int(i) for i in base.index]
    rows = 6 if isinstance(data, PoseSet) else 3
    row_group = np.repeat(np.asarray(groups), rows)
    fold_of = np.unique(row_group, return_inverse=True)[1] % folds
    # the pair (cos h, sin h) of joint j: columns n_fixed + position in cand's order
    pairs: dict[tuple[int, float], list[int]] = {}
    k = n_fixed
    for j, hs in cand.harmonics.items():
        for i, h in enumerate(hs):
            pairs[(j, h)] = [k + i, k + len(hs) + i]
        k += 2 * len(hs)
    keys = list(pairs)
    used = cols_fixed + [c for k in keys for c in pairs[k]]
    a = jac[:, used]
    a = a / np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    masks = [fold_of == f for f in range(folds) if (fold_of == f).any()]
    folds_data = [(a[m].T @ a[m], a[m].T @ r[m], float(r[m] @ r[m])) for m in masks]
    g_all = sum(g for g, *_ in folds_data)
    b_all = sum(b for _, b, _ in folds_data)

    def replace_pair(k: int, pair: Array) -> None:
        """Put the (unnormalised) columns ``pair`` in place of candidate pair ``k`` (a refined order)."""
        nonlocal g_all, b_all
        c = cand[k]
        a[:, c] = pair / np.maximum(np.linalg.norm(pair, axis=0), 1e-300)
        for m, (g, b, _) in zip(masks, folds_data, strict=True):
            g[:, c] = a[m].T @ a[m][:, c]
            g[c, :] = g[:, c].T
            b[c] = a[m][:, c].T @ r[m]
        g_all = sum(g for g, *_ in folds_data)
        b_all = sum(b for _, b, _ in folds_data)

    n_rows = r.size
    fixed = list(range(len(cols_fixed)))
    cand = np.arange(len(cols_fixed), len(used)).reshape(-1, 2)  # (K, 2) positions of each pair

    def sse_of(cols: list[int]) -> tuple[float, Array]:
        """Held-out SSE of the model with columns ``cols``, and of it plus each candidate pair (K,)."""
        ix = np.array(cols)
        total, trial = 0.0, np.zeros(len(cand))
        for g, b, c in folds_data:
            gt, bt = g_all - g, b_all - b
            m = np.linalg.inv(gt[np.ix_(ix, ix)] + 1e-12 * np.eye(ix.size))
            d = m @ bt[ix]
            gcc = g[np.ix_(ix, ix)]
            total += c - 2.0 * d @ b[ix] + d @ gcc @ d
            u = gt[ix][:, cand]  # (k, K, 2)
            mu = np.einsum("kl,lia->kia", m, u)
            s = gt[cand[:, :, None], cand[:, None, :]] - np.einsum("kia,kib->iab", u, mu) + 1e-12 * np.eye(2)
            rr = bt[cand] - np.einsum("kia,k->ia", u, d)
            dc = np.linalg.solve(s, rr[..., None])[..., 0]  # (K, 2)
            dk = d[None] - np.einsum("kia,ia->ik", mu, dc)  # (K, k)
            trial += (
                c
                - 2.0 * (dk @ b[ix] + np.einsum("ia,ia->i", dc, b[cand]))
                + np.einsum("ik,kl,il->i", dk, gcc, dk)
                + 2.0 * np.einsum("ik,kia,ia->i", dk, g[ix][:, cand], dc)
                + np.einsum("ia,iab,ib->i", dc, g[cand[:, :, None], cand[:, None, :]], dc)
            )
        return float(total), trial

    cols = list(fixed)
    sse, trial = sse_of(cols)
    out = OrderChoice({}, start_sse=sse, candidates=orders)
    chosen: list[int] = []
    chosen_keys: list[tuple[int, float]] = []
    qrow = np.repeat(data.joints, rows, axis=0)
    theta = {j: jac[:, 6 + 5 * (j - 1) + 4] for j in orders}
    while len(chosen) < len(keys):
        trial[chosen] = np.inf
        if refine:
            best_sse, best, best_key = np.inf, -1, None
            for i in np.argsort(trial)[:TOP_K]:
                if not np.isfinite(trial[i]):
                    continue
                ks, ss = _refine_orders(
                    chosen_keys + [keys[i]],
                    r,
                    jac[:, cols_fixed],
                    theta,
                    qrow,
                    fold_of,
                    folds,
                    which=[len(chosen_keys)],
                )
                if ss < best_sse:
                    best_sse, best, best_key = ss, int(i), ks[-1]
            if best < 0 or not sse - best_sse >= gain * sse / n_rows:
                break
            replace_pair(best, _pair_columns(theta, qrow, *best_key))
            key = best_key
        else:
            best = int(np.argmin(trial))
            if not sse - trial[best] >= gain * sse / n_rows:
                break
            key = keys[best]
        chosen.append(best)
        chosen_keys.append(key)
        cols += list(cand[best])
        sse, trial = sse_of(cols)
        out.steps.append({"joint": key[0], "harmonic": key[1], "held_out_sse": sse})
    if refine and chosen_keys:
        for _ in range(REFINE_PASSES):
            chosen_keys, sse = _refine_orders(chosen_keys, r, jac[:, cols_fixed], theta, qrow, fold_of, folds)
        out.refined = [{"joint": j, "harmonic": h} for j, h in chosen_keys]
    out.held_out_variance = sse / n_rows
    harm: dict[int, list[int]] = {}
    for j, h in chosen_keys:
        harm.setdefault(j, []).append(h)
    out.harmonics = {j: tuple(sorted(h)) for j, h in sorted(harm.items())}
    return out


REFINE_HALF_WIDTH = 0.5  # each chosen order moves by up to this much (the candidate grid's step)
REFINE_STEP = 0.05
TOP_K = 3  # grid candidates refined before each addition: the best of them, refined, is added
REFINE_PASSES = 2  # coordinate-search passes over all chosen orders
REFINE_SEPARATION = 0.25  # two orders of one joint stay at least this far apart
MIN_ORDER = 1.0  # lowest order: slower terms are, over less than a turn, a near-constant the theta offset holds


def _pair_columns(theta: dict[int, Array], qrow: Array, j: int, h: float) -> Array:
    """The (rows, 2) Jacobian columns of joint ``j``'s cos and sin terms of order ``h``."""
    arg = h * qrow[:, j - 1]
    return np.column_stack([theta[j] * np.cos(arg), theta[j] * np.sin(arg)])


def _refine_orders(
    keys: list[tuple[int, float]],
    r: Array,
    fixed: Array,
    theta: dict[int, Array],
    qrow: Array,
    fold_of: Array,
    folds: int,
    which: list[int] | None = None,
) -> tuple[list[tuple[int, float]], float]:
    """Move each chosen order off the candidate grid to where the held-out error is least.

    The grid is a discretisation, not a claim about the error: an intermediate gear stage turns a
    non-integer number of times per joint turn, and over a range of less than a turn a term between two
    grid orders is followed by neither. Coordinate search, one order at a time, within
    ``REFINE_HALF_WIDTH`` of where it was chosen, by the same grouped cross-validation."""

    def column_pair(j: int, h: float) -> Array:
        return _pair_columns(theta, qrow, j, h)

    keys = list(keys)
    cols = [column_pair(j, h) for j, h in keys]

    def unit(x: Array) -> Array:
        return x / np.maximum(np.linalg.norm(x, axis=0), 1e-300)

    # rows sorted by fold, so that each fold is a contiguous slice (a view, not a copy)
    order = np.argsort(fold_of, kind="stable")
    fold, r_s = fold_of[order], r[order]
    edges = np.r_[np.flatnonzero(np.r_[True, fold[1:] != fold[:-1]]), fold.size]
    slices = [slice(edges[i], edges[i + 1]) for i in range(edges.size - 1)]

    def scorer(k: int):
        """Held-out SSE with pair ``k`` replaced by a trial pair: the rest solved once per fold, the
        trial pair added by block elimination (a 2 x 2 Schur complement per fold)."""
        x0 = unit(np.concatenate([fixed] + [c for i, c in enumerate(cols) if i != k], axis=1))[order]
        g0, b0 = x0.T @ x0, x0.T @ r_s
        gf = np.stack([x0[sl].T @ x0[sl] for sl in slices])
        bf = np.stack([x0[sl].T @ r_s[sl] for sl in slices])
        mf = np.linalg.inv(g0[None] - gf + 1e-12 * np.eye(x0.shape[1]))
        df = np.einsum("fkl,fl->fk", mf, b0[None] - bf)
        ef = [r_s[sl] - x0[sl] @ d for sl, d in zip(slices, df, strict=True)]

        def sse(pair: Array) -> float:
            p = unit(pair)[order]
            u = (x0.T @ p)[None] - np.stack([x0[sl].T @ p[sl] for sl in slices])  # (F, k, 2)
            pp = (p.T @ p)[None] - np.stack([p[sl].T @ p[sl] for sl in slices])
            pr = (p.T @ r_s)[None] - np.stack([p[sl].T @ r_s[sl] for sl in slices])
            mu = mf @ u
            sc = pp - np.swapaxes(u, 1, 2) @ mu + 1e-12 * np.eye(2)
            rr = pr - np.einsum("fka,fk->fa", u, df)
            dc = np.linalg.solve(sc, rr[..., None])[..., 0]  # (F, 2)
            total = 0.0
            for i, sl in enumerate(slices):
                e = ef[i] - (p[sl] - x0[sl] @ mu[i]) @ dc[i]
                total += float(e @ e)
            return total

        return sse

    best = scorer(0)(cols[0])
    offsets = np.arange(-REFINE_HALF_WIDTH, REFINE_HALF_WIDTH + 1e-9, REFINE_STEP)
    for k, (j, h0) in enumerate(keys):
        if which is not None and k not in which:
            continue
        sse_with = scorer(k)
        others = [h for i, (jj, h) in enumerate(keys) if jj == j and i != k]
        for h in h0 + offsets:
            if h < MIN_ORDER or abs(h - h0) < 1e-9 or any(abs(h - o) < REFINE_SEPARATION for o in others):
                continue
            pair = column_pair(j, h)
            sse = sse_with(pair)
            if sse < best:
                best, keys[k], cols[k] = sse, (j, round(float(h), 4)), pair
    return keys, best
