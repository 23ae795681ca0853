"""Inverse kinematics (metrology/ik.py, ik_analytic.py): closed-form starts, Newton on calibrated models,
branches and singularity distances against hand-computed configurations, UR's qnear semantics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import simdata
from metrology import ik, ik_analytic
from metrology.errors import InputError
from metrology.filtering import controller_chain
from metrology.robot import ControllerFrames, builtin_model, model_from_dict, model_to_dict


def _random_q(model, rng, count, margin_deg=3.0):
    lim = np.clip(model.limits, -math.pi, math.pi)
    q = rng.uniform(lim[:, 0] * 0.95, lim[:, 1] * 0.95, (count, model.n_joints))
    return q[(ik.singularity_deg(model, q) > margin_deg).all(axis=1)]


def _perturbed(name, seed, mm=1.0, deg=0.1):
    nom = builtin_model(name)
    true = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(nom)), np.random.default_rng(seed), mm, deg)
    return replace(model_from_dict(true.model_dict(name)), joint_limits=nom.joint_limits), true


@pytest.mark.parametrize(
    ("name", "kind"), [("ha06", "spherical"), ("puma560", "spherical"), ("ur5e", "ur"), ("ur10e", "ur")]
)
def test_closed_form_starts_contain_the_generating_joints(name, kind):
    m = builtin_model(name)
    assert ik_analytic.layout(m) == kind
    q = _random_q(m, np.random.default_rng(1), 300)
    chain = ik.Chain(m)
    cand = ik_analytic.starts(m, chain.pose(q))
    d = np.abs((cand - q[:, None] + math.pi) % (2 * math.pi) - math.pi).max(axis=2)
    assert np.nanmin(d, axis=1).max() < 1e-9
    sols = ik.Solver(chain).solutions(chain.pose(q))  # refined: every one a solution
    flat = sols.reshape(-1, 6)
    ok = ~np.isnan(flat).any(axis=1)
    err = ik.pose_error(np.repeat(chain.pose(q), 8, axis=0)[ok], chain.pose(flat[ok]))
    assert np.abs(err[:, :3]).max() < 1e-6 and np.abs(err[:, 3:]).max() < 1e-9
    assert ok.reshape(-1, 8).sum(axis=1).min() >= 2


def test_no_layout_for_other_arms():
    m = builtin_model("ha06")
    seven = replace(m, links=np.vstack([m.links, [[0.3, 10, 0, 50, 0]]]), joint_limits=np.vstack([m.limits, [[-3, 3]]]))
    assert ik_analytic.layout(seven) is None and not ik.has_branches(seven)
    skew = replace(m, links=m.links.copy())
    skew.links[2, 0] = math.radians(20)  # axes 2 and 3 no longer parallel
    assert ik_analytic.layout(skew) is None and not ik.has_branches(skew)
    # still solved by Newton from a nearby start (the atlas fallback for the nearest solution)
    q = np.radians([[10, 20, 30, 40, 50, 60]])
    chain = ik.Chain(skew)
    s = ik.Solver(chain, atlas=512).near(chain.pose(q), q + 0.05)
    assert s.converged.all() and np.abs(s.q - q).max() < 1e-7


@pytest.mark.parametrize("name", ["ha06", "ur10e"])
def test_newton_on_a_calibrated_model_converges_on_the_branch(name):
    """< 1 um and < 1 urad in <= 10 iterations from the nominal solution, for targets the calibrated robot
    reaches, farther than 2 deg from singular (the targets come from the independent generator's FK)."""
    cal, true = _perturbed(name, 11)
    nom = builtin_model(name)
    rng = np.random.default_rng(2)
    q_true = _random_q(nom, rng, 400)
    base_inv = np.linalg.inv(true.base())
    targets = np.array([base_inv @ true.fk(np.degrees(q)) for q in q_true])  # {E} in the robot base
    chain = ik.Chain(replace(cal, base=np.zeros(6)), tip=np.eye(4))
    # {E} = last link frame x tool: put the tool into the tip
    from metrology.export import tool_transform

    chain = ik.Chain(cal, tip=tool_transform(cal))
    solver = ik.Solver(chain)
    sol, found = solver.on_branch(targets, ik.branch(cal, q_true), ref=q_true)
    assert found.all()
    assert (sol.error_mm < 1e-3).all() and (sol.error_rad < 1e-6).all()
    assert sol.iterations.max() <= 10
    assert np.abs(sol.q - q_true).max() < 1e-6  # the same joints the truth was given


def test_hand_computed_singularities_ha06():
    """HA-06 (Table 3): the forearm point in frame 3 is (a3, -d4) = (130, -620) mm, so the arm is stretched
    (axes 2, 3 and the wrist centre in one plane) at q3 = atan2(620, 130) = 78.158 deg; the wrist lines up at
    q5 = 0; the wrist centre is over axis 1 when it lies on the base z axis."""
    m = builtin_model("ha06")
    q3s = math.degrees(math.atan2(620.0, 130.0))
    q = np.radians([[10, 20, q3s, 30, 40, 50], [10, 20, q3s + 5, 30, 40, 50], [10, 20, 30, 30, 7, 50]])
    s = ik.singularity_deg(m, q)
    assert s[0, 1] < 1e-6
    assert s[1, 1] == pytest.approx(5.0, abs=1e-6)
    assert s[2, 2] == pytest.approx(7.0, abs=1e-9)
    b = ik.branch(m, q)
    assert b[0, 1] != ik.branch(m, np.radians([[10, 20, q3s - 5, 30, 40, 50]]))[0, 1]


def test_wrist_flip_is_the_other_wrist_branch():
    m = builtin_model("ha06")
    q = np.radians([[20, 30, 10, 40, 35, -60]])
    flip = q + np.radians([[0, 0, 0, 180, 0, 180]])
    flip[0, 4] = -q[0, 4]
    chain = ik.Chain(m)
    assert np.abs(chain.pose(q) - chain.pose(flip)).max() < 1e-9
    assert ik.branch(m, q)[0, 2] == -ik.branch(m, flip)[0, 2]
    assert (ik.branch(m, q)[0, :2] == ik.branch(m, flip)[0, :2]).all()


def test_near_is_the_nearest_of_all_solutions():
    """UR's get_inverse_kin(x, qnear): of all solutions (every turn within +-360 deg), the nearest."""
    m = builtin_model("ur10e")
    rng = np.random.default_rng(4)
    q = _random_q(m, rng, 60)
    chain = ik.Chain(m)
    t = chain.pose(q)
    qnear = rng.uniform(-math.pi, math.pi, q.shape)
    s = ik.Solver(chain).near(t, qnear)
    assert s.converged.all()
    cand = ik.Solver(chain).solutions(t)
    turns = 2 * math.pi * np.array(np.meshgrid(*[[-1, 0, 1]] * 6)).reshape(6, -1).T  # (729, 6)
    for k in range(len(q)):
        best = np.inf
        for c in cand[k]:
            if np.isnan(c).any():
                continue
            v = c + turns
            v = v[np.all(np.abs(v) <= 2 * math.pi, axis=1)]
            best = min(best, float(np.linalg.norm(v - qnear[k], axis=1).min()))
        assert np.linalg.norm(s.q[k] - qnear[k]) == pytest.approx(best, abs=1e-7)


def test_controller_frames_round_trip_and_missing_fields():
    ur = builtin_model("ur10e")
    d = model_to_dict(ur)
    assert d["controller"]["joint_sign"] == [1] * 6
    c = ControllerFrames(
        np.array([1, 2, 3, 0.1, 0.2, 0.3]), np.zeros(6), np.radians([0, -90, 0, -90, 0, 0]), -np.ones(6)
    )
    back = model_from_dict(model_to_dict(replace(ur, controller=c))).controller
    assert np.allclose(back.base, c.base) and np.allclose(back.joint_zero, c.joint_zero)
    assert np.allclose(back.to_controller(back.from_controller(np.ones(6))), np.ones(6))
    assert "controller" not in model_to_dict(builtin_model("ha06"))
    with pytest.raises(InputError, match="controller"):
        controller_chain(builtin_model("ha06"), "calibrated")
    d.pop("controller")
    d["controller"] = {"base": {"xyz_mm": [0, 0, 0]}, "joint_sign": [1] * 6}
    with pytest.raises(InputError, match=r"controller\.flange, controller\.joint_zero_deg"):
        controller_chain(model_from_dict(d), "calibrated")
    d["controller"]["joint_sign"] = [1, 1, 2, 1, 1, 1]
    with pytest.raises(InputError, match="joint_sign"):
        model_from_dict(d)


def test_a_calibration_keeps_the_controller_frames():
    from metrology.calibration import calibrate
    from metrology.sweep import Sweep

    frames = ControllerFrames(np.array([0, 0, -360.0, 0, 0, math.pi]), np.zeros(6), np.zeros(6), np.ones(6))
    nom = replace(builtin_model("ha06"), controller=frames)
    rng = np.random.default_rng(5)
    true = simdata.perturbed(simdata.ha06(), rng)
    doc = simdata.sweeps_document(true, simdata.configurations(rng, 30), rng)
    sweeps = [
        Sweep(s["id"], np.radians([p["joints_deg"] for p in s["points"]]), np.array([p["xyz_mm"] for p in s["points"]]))
        for s in doc["sweeps"]
    ]
    after = calibrate(nom, sweeps).after
    assert after.controller is frames
    assert model_to_dict(after)["controller"]["base"]["xyz_mm"] == [0.0, 0.0, -360.0]


def test_filtering_uses_the_models_joint_error_maps():
    """A calibrated model with transmission-error maps: the filtered joints put the TCP on the target through
    the same forward kinematics (maps applied), and without the maps the answer would differ by the map."""
    from metrology.filtering import filter_poses
    from metrology.joint_errors import JointErrorMap, JointErrors

    nom = builtin_model("ur10e")
    maps = JointErrors(
        (
            JointErrorMap(2, (1, 2), np.radians([0.008, -0.004, 0.003, 0.002])),
            JointErrorMap(5, (1, 3), np.radians([0.03, 0.01, -0.02, 0.005])),
        )
    )
    cal = replace(nom, joint_errors=maps)
    q = _random_q(nom, np.random.default_rng(8), 100)
    chain = controller_chain(nom, "c")
    targets = chain.pose(q)
    res = filter_poses(cal, nom, targets, branch=ik.branch(nom, q))
    assert res.reached.all() and res.kept.all() and res.iterations.max() <= 10
    err = ik.pose_error(targets, controller_chain(cal, "c").pose(res.filtered_q))
    assert np.abs(err[:, :3]).max() < 1e-6 and np.abs(err[:, 3:]).max() < 1e-9
    # the correction is the map: the joints differ from the nominal ones by about -e(q) (whole turns aside)
    d = res.filtered_q - q + maps.offsets(q)
    assert np.abs((d + math.pi) % (2 * math.pi) - math.pi).max() < 1e-5
