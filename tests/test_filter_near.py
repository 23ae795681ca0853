"""Near-mode filtering (UR's ``get_inverse_kin(x, qnear)``, the program followed in order) solved cheaply: the
same choices as refining every closed-form solution, from far fewer Newton solves; and the IK chain's fast walk
against the shared forward kinematics."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from metrology import filtering, ik
from metrology.kinematics import link_frames
from metrology.robot import builtin_model


def _factory_ur(seed: int = 3):
    """A UR10e as its controller knows it after a factory calibration (a few 0.01 mm / 0.001 deg off the
    published DH, so the closed form is no longer exact), and random reachable flange targets."""
    rng = np.random.default_rng(seed)
    nom = builtin_model("ur10e")
    scale = np.array([2e-4, 0.05, 2e-4, 0.05, 2e-4])  # rad, mm, rad, mm, rad
    ctrl = replace(nom, links=nom.links + rng.normal(0.0, 1.0, nom.links.shape) * scale)
    return ctrl, rng


def _program(ctrl, rng, n: int):
    chain = filtering.controller_chain(ctrl, "controller")
    q = rng.uniform(-2.5, 2.5, (n, 6))
    return chain, chain.pose(q), q


@pytest.mark.parametrize("resets", ["none", "some", "all"])
def test_near_program_chooses_what_every_refined_solution_gives(resets):
    """In program order, from the start joints and the joint moves between targets: the choice of
    :func:`filtering._near_program` equals the nearest of every refined solution (the exact rule), row by row."""
    ctrl, rng = _factory_ur()
    chain, targets, q = _program(ctrl, rng, 120)
    start = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    jump = None
    if resets != "none":
        jump = q + rng.uniform(-0.1, 0.1, q.shape)
        if resets == "some":
            jump[rng.random(len(q)) < 0.5] = np.nan
    solver = ik.Solver(chain)
    exact = filtering._near_sequence(ctrl, solver.solutions(targets), start, resets=jump)[0]
    fast = filtering._near_program(ctrl, solver, targets, start, jump)
    assert np.isfinite(exact).all()
    np.testing.assert_allclose(fast, exact, atol=1e-9)


@pytest.mark.parametrize("seed", [3, 5])
def test_near_program_without_joint_moves_follows_long_programs_exactly(seed):
    """Without a joint move between targets a changed choice is followed again only until it meets the earlier
    follow (from there each choice would be the same): still the exact rule's choices on a 400-target program
    whose checks change several choices (seed 5: five)."""
    ctrl, rng = _factory_ur(seed)
    chain, targets, _ = _program(ctrl, rng, 400)
    start = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    solver = ik.Solver(chain)
    exact = filtering._near_sequence(ctrl, solver.solutions(targets), start)[0]
    fast = filtering._near_program(ctrl, solver, targets, start, None)
    np.testing.assert_allclose(fast, exact, atol=1e-9)


@pytest.mark.parametrize("seed", [6, 22])
def test_near_program_keeps_the_exact_turn_at_half_turns_and_limits(seed):
    """Targets over whole turns (joints to +-180 deg, joint limits +-360 deg) without joint moves: a start's joint
    half a turn from the joints before, or within its error of a limit, takes another turn once refined (seed 6:
    joint 4 at 180 deg from the one before; seed 22: joint 6 at -360 deg). Those rows are refined in full: the
    exact rule's choices (both-NaN rows: no solution either way)."""
    ctrl, rng = _factory_ur(seed)
    chain = filtering.controller_chain(ctrl, "controller")
    targets = chain.pose(rng.uniform(-np.pi, np.pi, (300, 6)))
    start = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    solver = ik.Solver(chain)
    exact = filtering._near_sequence(ctrl, solver.solutions(targets), start, anyway=True)[0]
    fast = filtering._near_program(ctrl, solver, targets, start, None)
    assert (np.isnan(fast) == np.isnan(exact)).all()
    np.testing.assert_allclose(np.nan_to_num(fast), np.nan_to_num(exact), atol=1e-9)


def test_near_sequence_until_stops_where_the_follow_meets_an_earlier_one():
    """``until``: the follow stops at the first row whose choice equals the earlier follow's, returning only the
    rows before it; a follow that never meets it returns every row."""
    ctrl, rng = _factory_ur()
    chain, targets, _ = _program(ctrl, rng, 30)
    cand = ik.Solver(chain).starts(targets)
    start = np.zeros(6)
    full = filtering._near_sequence(ctrl, cand, start)[0]
    other = full.copy()
    other[:5] += 0.5  # an earlier follow that differs on its first five rows only
    part = filtering._near_sequence(ctrl, cand, start, until=other)[0]
    assert len(part) == 5
    np.testing.assert_array_equal(part, full[:5])
    assert len(filtering._near_sequence(ctrl, cand, start, until=full + 0.5)[0]) == len(full)


@pytest.mark.parametrize("approach", [True, False])
def test_near_mode_filter_refines_about_one_solution_per_target(monkeypatch, approach):
    """The filter's Newton work in near mode: a few solves per target (the controller's choice of the
    original and its check, the calibrated model's, the check of the filtered one), not one per closed-form
    solution (8); with or without a joint move before each target (without, each choice depends on the one
    before: a changed choice is followed again from there, not checked round after round)."""
    ctrl, rng = _factory_ur()
    cal = replace(ctrl, links=ctrl.links + rng.normal(0.0, 1e-3, ctrl.links.shape))
    _, targets, q = _program(ctrl, rng, 200)
    resets = q + 0.05 if approach else None
    rows = []
    newton = ik.newton

    def counting(chain, tg, start, **kw):
        rows.append(len(tg))
        return newton(chain, tg, start, **kw)

    monkeypatch.setattr(ik, "newton", counting)
    res = filtering.filter_poses(cal, ctrl, targets, start=q[0], resets=resets)
    assert res.kept.mean() > 0.95
    assert sum(rows) <= 5 * len(targets)  # every solution refined: >= 8 per target for the original alone


def test_chain_walk_is_the_shared_forward_kinematics():
    """:meth:`ik.Chain.pose_and_jacobian` walks the chain its own way: the same frames as
    :func:`metrology.kinematics.link_frames` (a turned, shifted frame; a calibrated-looking model), and the
    Jacobian's position rows are the pose's derivative."""
    ctrl, rng = _factory_ur()
    model = replace(ctrl, links=ctrl.links + rng.normal(0.0, 1e-2, ctrl.links.shape))
    frame = filtering.frame_matrix(np.array([100.0, -40.0, 25.0, 0.3, -1.1, 2.0]))
    chain = ik.Chain(model, frame, np.eye(4))
    q = rng.uniform(-3.0, 3.0, (50, 6))
    t, jac, f = chain.pose_and_jacobian(q)
    ref = link_frames(chain._bare.vector(), 6, q)
    np.testing.assert_allclose(f, ref[:, :-1], atol=1e-9)
    np.testing.assert_allclose(t, ref[:, -1], atol=1e-9)
    eps = 1e-6
    for k in range(6):
        dq = q.copy()
        dq[:, k] += eps
        num = (chain.pose_and_jacobian(dq)[0][:, :3, 3] - t[:, :3, 3]) / eps
        np.testing.assert_allclose(jac[:, :3, k], num, atol=1e-3)


def test_follow_turns_is_the_nearest_turn_within_the_limits_row_by_row():
    """Branch mode's whole turns (``_follow_turns``, a loop over Python floats) against the rule written with numpy
    per element: each joint moved by whole turns nearest the previous finite row's, the first inside the limits of
    that, +1 and -1 turn; rows with a NaN skipped and left alone. Identical to the last bit."""
    import math

    model = builtin_model("ha06")
    rng = np.random.default_rng(3)
    q = rng.uniform(-9.0, 9.0, (300, 6))
    q[rng.random(300) < 0.1, 2] = np.nan
    want = q.copy()
    prev = None
    for row in want:
        if not np.isfinite(row).all():
            continue
        if prev is not None:
            for j in range(6):
                c = row[j] + np.round((prev[j] - row[j]) / (2 * math.pi)) * 2 * math.pi
                for v in (c, c + 2 * math.pi, c - 2 * math.pi):
                    if model.limits[j, 0] - 1e-9 <= v <= model.limits[j, 1] + 1e-9:
                        row[j] = v
                        break
        prev = row
    got = q.copy()
    filtering._follow_turns(model, got)
    np.testing.assert_array_equal(got, want)
    assert (got != q)[np.isfinite(q).all(axis=1)].any() and np.array_equal(np.isnan(got), np.isnan(q))
