"""Joint-error maps (issue 12 items 5 and 6): in the model file, in every pose the model computes, in
identification with the geometry, in the report, the plot and the exports; bad maps refused.

Truth from tests/simdata.py (realistic joints with gear-mesh terms at non-integer orders) only.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from metrology.chain import forward_vector
from metrology.errors import InputError
from metrology.joint_error_report import joint_error_report
from metrology.joint_errors import JointErrorMap, JointErrors, JointErrorTerms
from metrology.kinematics import actual_angles, forward
from metrology.robot import builtin_model, model_from_dict, model_to_dict
from service.console import main
from studies import joint_error_case

MAPS = JointErrors(
    (
        JointErrorMap(2, (1, 3), np.radians([0.01, -0.004, 0.002, 0.006])),
        JointErrorMap(6, (2,), np.radians([0.03, -0.02]), np.diag(np.radians([0.001, 0.002]) ** 2)),
    )
)


def _model():
    return builtin_model("ha06").with_joint_errors(MAPS)


def test_forward_walks_the_chain_at_read_back_plus_error():
    model = _model()
    q = np.radians([[10.0, -20.0, 35.0, 50.0, -40.0, 120.0], [0.0, 45.0, -30.0, 0.0, 20.0, -90.0]])
    e = MAPS.offsets(q)
    assert e[:, [0, 2, 3, 4]].max() == 0 and np.abs(e[:, 5]).min() > 0
    want = forward_vector(model.vector(), 6, q + e)
    assert np.allclose(forward(model, q), want, atol=1e-12)
    assert np.allclose(actual_angles(model, q), q + e)
    assert np.abs(forward(model.geometry(), q)[:, :3, 3] - want[:, :3, 3]).max() > 0.01


def test_model_file_round_trip_and_old_files_stay_valid():
    d = model_to_dict(_model())
    back = model_from_dict(json.loads(json.dumps(d)))
    for a, b in zip(back.joint_errors.maps, MAPS.maps, strict=True):
        assert a.joint == b.joint and a.harmonics == b.harmonics and np.allclose(a.coeffs, b.coeffs)
    assert np.allclose(back.joint_errors.maps[1].coeff_sigma, np.radians([0.001, 0.002]))
    plain = model_to_dict(builtin_model("ha06"))
    assert "joint_errors" not in plain and model_from_dict(plain).joint_errors is None


J0 = "joint_errors.joints[0]"
BAD = [
    ({"joints": {}}, "joint_errors.joints"),
    ({"joints": [{"joint": 7, "harmonics": [1], "cos_deg": [0], "sin_deg": [0]}]}, f"{J0}.joint"),
    ({"joints": [{"joint": 2, "harmonics": [], "cos_deg": [], "sin_deg": []}]}, f"{J0}.harmonics"),
    (
        {"joints": [{"joint": 2, "harmonics": [-1], "cos_deg": [0], "sin_deg": [0]}]},
        f"{J0}.harmonics",
    ),
    (
        {"joints": [{"joint": 2, "harmonics": [1, 2], "cos_deg": [0], "sin_deg": [0, 0]}]},
        f"{J0}.cos_deg",
    ),
    ({"joints": [{"joint": 2, "harmonics": [1], "cos_deg": [0]}]}, f"{J0}.sin_deg"),
    (
        {"joints": [{"joint": 2, "harmonics": [1], "cos_deg": ["x"], "sin_deg": [0]}]},
        f"{J0}.cos_deg[0]",
    ),
    (
        {"joints": [{"joint": 2, "harmonics": [1], "cos_deg": [0], "sin_deg": [0]}] * 2},
        "joint_errors.joints[1].joint",
    ),
]


@pytest.mark.parametrize(("section", "field"), BAD)
def test_a_bad_map_exits_2_naming_the_field_and_writes_nothing(tmp_path, capsys, section, field):
    d = model_to_dict(builtin_model("ha06"))
    d["joint_errors"] = section
    path = tmp_path / "model.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError) as exc:
        model_from_dict(d)
    assert exc.value.where.startswith(field)
    joints = tmp_path / "joints.json"
    joints.write_text(json.dumps({"format": "arcpose.joints/1", "joints_deg": [[0, 10, 20, 0, 30, 0]]}))
    out = tmp_path / "poses.json"
    assert main(["predict", str(path), str(joints), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and str(path) in err[0]
    assert not out.exists()


def test_nan_in_a_map_is_refused():
    d = model_to_dict(_model())
    d["joint_errors"]["joints"][0]["cos_deg"][1] = float("nan")
    with pytest.raises(InputError, match="finite"):
        model_from_dict(json.loads(json.dumps(d, allow_nan=True)))


def test_predict_uses_the_maps(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(model_to_dict(_model())))
    joints = tmp_path / "joints.json"
    q = [[10.0, -20.0, 35.0, 50.0, -40.0, 120.0]]
    joints.write_text(json.dumps({"format": "arcpose.joints/1", "joints_deg": q}))
    out = tmp_path / "poses.json"
    assert main(["predict", str(path), str(joints), "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    got = np.array(doc["poses"][0]["position_mm"])
    assert np.allclose(got, forward(_model(), np.radians(q))[0, :3, 3], atol=1e-9)


def test_exports_say_what_they_cannot_hold(tmp_path, capsys):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(model_to_dict(_model())))
    out = tmp_path / "robot.urdf"
    assert main(["export", str(path), "--to", "urdf", "-o", str(out)]) == 0
    assert "joint errors not representable" in out.read_text()
    assert "joint-error maps" in capsys.readouterr().err
    jc = tmp_path / "jc.json"
    assert main(["export", str(path), "--to", "joint-correction", "--grid", "2", "--frame", "base", "-o", str(jc)]) == 0
    doc = json.loads(jc.read_text())
    assert doc["includes"]["joint_errors"] is True
    # The corrected joints put the model with maps where the nominal puts the nominal joints: the
    # offsets hold the maps (joint 6's error at that angle), not only the geometry.
    rigid = tmp_path / "rigid.json"
    rigid.write_text(json.dumps(model_to_dict(_model().geometry())))
    jr = tmp_path / "jr.json"
    assert (
        main(["export", str(rigid), "--to", "joint-correction", "--grid", "2", "--frame", "base", "-o", str(jr)]) == 0
    )
    off = np.array([r["offset_deg"] for r in doc["rows"]])
    off_rigid = np.array([r["offset_deg"] for r in json.loads(jr.read_text())["rows"]])
    q6 = np.radians([r["joints_deg"][5] for r in doc["rows"]])
    e6 = np.degrees(MAPS.maps[1].error(q6))
    assert np.allclose(off[:, 5] - off_rigid[:, 5], -e6, atol=1e-4)  # e6 is 0.02-0.035 deg here


def test_terms_basis_matches_the_maps():
    terms = JointErrorTerms({6: [1, 2.5], 2: [3]}, 6)
    assert terms.names == ["e2_cos3", "e2_sin3", "e6_cos1", "e6_cos2.5", "e6_sin1", "e6_sin2.5"]
    values = np.radians([0.002, -0.001, 0.01, 0.003, -0.02, 0.004])
    q = np.random.default_rng(1).uniform(-3, 3, (20, 6))
    offsets = terms.errors(values).offsets(q)
    direct = np.zeros_like(q)
    np.add.at(direct.T, terms.joint_index, (terms.basis(q) * values).T)
    assert np.allclose(offsets, direct)


@pytest.fixture(scope="module")
def real_case():
    return joint_error_case(3, models=("geometric", "joint-errors"))


def test_joint_error_model_calibrates_real_joints_far_better(real_case):
    """Shortened bench/joint_errors.py: one seed of realistic joints (the bench: 20 seeds)."""
    g, j = real_case["geometric"], real_case["joint-errors"]
    assert g["mean"] > 0.05  # geometric-only cannot express the joint errors
    assert j["mean"] < g["mean"] / 2.5 and j["max"] < g["max"] / 2.0
    assert j["chosen"] == "joint-errors" and 6 in j["harmonics"]
    # The orders are refined off the candidate grid of half orders (metrology.joint_error_orders).
    refined = j["calibration"].selection["joint_error_orders"]["refined"]
    assert len(refined) == sum(len(h) for h in j["harmonics"].values())
    assert all(r["harmonic"] >= 1 for r in refined) and any(2 * r["harmonic"] % 1 for r in refined)
    z = j["z"]
    assert z.size >= 10 and 0.5 < z.std() < 2.0


def test_report_plot_and_measured_steps(real_case, tmp_path):
    from service.formats import report_dict
    from service.plots import joint_error_plot

    cal = real_case["joint-errors"]["calibration"]
    report = json.loads(json.dumps(report_dict(cal), allow_nan=False))
    block = report["joint_errors"]
    assert [j["joint"] for j in block["joints"]] == [1, 2, 3, 4, 5, 6]
    last = block["joints"][-1]
    assert last["harmonics"] and last["curve"]["sigma_deg"] is not None
    assert max(last["curve"]["sigma_deg"]) > 0
    steps = block["measured"]
    assert len(steps["q_deg"]) == 56 * 6
    # The sweeps' own steps agree with the identified curve far better than with no curve at all.
    measured = np.radians(steps["error_deg"])
    assert math.radians(steps["rms_from_curve_deg"]) < 0.6 * np.sqrt(np.mean(measured**2))
    assert last["backlash"]["backlash_deg"] is None  # unidirectional approach: nothing to see
    assert {p["name"] for p in report["parameters"]} >= {f"e6_cos{h}" for h in last["harmonics"]}
    png = joint_error_plot(block, tmp_path / "joint_errors.png")
    assert png.stat().st_size > 10_000


def test_report_without_maps_still_shows_the_measured_steps(real_case):
    cal = real_case["geometric"]["calibration"]
    block = joint_error_report(cal.after, cal.sweeps)
    assert all(j["harmonics"] == [] and j["curve"]["sigma_deg"] is None for j in block["joints"])
    assert len(block["measured"]["q_deg"]) == 56 * 6


def test_backlash_is_estimated_when_first_points_come_from_the_other_side():
    """Without the unidirectional approach most first points are reached against the sweep: the report
    estimates the last joint's lost motion with a sigma that covers the truth (on 56 sweeps of this sim the
    estimate is too noisy to call 0.005-0.02 deg seen; the sigma says so)."""
    case = joint_error_case(5, models=("joint-errors",), unidirectional=False, design="random")
    cal = case["joint-errors"]["calibration"]
    got = joint_error_report(cal.after, cal.sweeps)["joints"][-1]["backlash"]
    true = case["truth"].backlash_deg[-1]
    assert got["sweeps_other_side"] >= 3 and got["sigma_deg"] > 0
    assert abs(got["estimate_deg"] - true) < 3 * got["sigma_deg"]


def test_bad_map_in_a_copy_does_not_touch_the_original():
    d = model_to_dict(_model())
    bad = copy.deepcopy(d)
    bad["joint_errors"]["joints"][0]["harmonics"] = [1, 1]
    with pytest.raises(InputError, match="distinct"):
        model_from_dict(bad)
    assert model_from_dict(d).joint_errors is not None


def test_highest_order_tried_follows_the_spacing_of_the_angles():
    """metrology.joint_error_orders: a joint seen at 56 evenly spread angles over 160 deg can pin down
    faster errors (period >= 3 widest gaps of 2.9 deg: up to order 41; 2 angles per pair: 28) than the
    count rule alone gives (56 // 6 = 9), which stays the floor: a 36 deg hole keeps 9 (the gap rule: 3),
    and 8 evenly spread angles get 4 (8 // 2) where the count rule would give 1."""
    from metrology.joint_error_orders import MAX_ORDER, _max_orders

    even = np.linspace(-80.0, 80.0, 56)
    holed = np.concatenate([np.linspace(-80.0, -18.0, 28), np.linspace(18.0, 80.0, 28)])
    q = np.radians(np.column_stack([even, holed, even[:8].repeat(7)]))
    orders = _max_orders(q, MAX_ORDER)
    assert orders[1] == 28
    assert orders[2] == 9
    assert orders[3] == 4


def test_refinement_moves_a_chosen_order_off_the_grid_towards_the_error():
    """metrology.joint_error_orders: a term at order 2.3 chosen on the half-order grid as 2.5 is moved
    to where grouped cross-validation puts it (within a step of 0.05), not left on the grid; a second
    order of the same joint keeps its distance."""
    from metrology.joint_error_orders import REFINE_SEPARATION, _refine_orders

    rng = np.random.default_rng(4)
    q = rng.uniform(-1.4, 1.4, 300)
    qrow = np.column_stack([q, np.zeros_like(q)])
    r = 0.8 * np.cos(2.3 * q) - 0.5 * np.sin(2.3 * q) + 0.3 * np.sin(6.0 * q) + 0.02 * rng.normal(size=q.size)
    fixed = np.ones((q.size, 1))
    fold_of = np.arange(q.size) % 5
    keys, sse = _refine_orders([(1, 2.5), (1, 6.0)], r, fixed, {1: np.ones_like(q)}, qrow, fold_of, 5)
    assert abs(keys[0][1] - 2.3) <= 0.051 and abs(keys[1][1] - 6.0) <= 0.051
    assert abs(keys[0][1] - keys[1][1]) >= REFINE_SEPARATION
    assert sse < 2.0 * 0.02**2 * q.size  # down to the noise
