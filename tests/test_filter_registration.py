"""The targets' frame registered through the calibrated model: a constant joint-1 error that the calibration put
into the base (the tool cannot tell them apart) costs nothing when the targets' frame is measured in {S} by the
same tracker, and is the whole error when the frame is the true controller base."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from metrology import filtering, ik
from metrology.frames import matrix_rpy, rot_z
from metrology.robot import ControllerFrames, builtin_model, model_to_dict
from service.console import main

TURN = math.radians(0.01)  # the constant joint-1 error: 0.17 mm at 1 m


def _robots():
    """(controller, truth, calibrated): a UR10e with controller frames that are not the identity (base turned
    and lowered, flange turned); the truth a little off the nominal with a joint-1 zero error ``TURN``; the
    calibrated model the truth with that error moved into its base (theta1 nominal, the base turned about axis 1):
    the same poses in {S} at every joint vector."""
    rng = np.random.default_rng(7)
    nom = builtin_model("ur10e")
    frames = ControllerFrames(
        base=np.array([0.0, 0.0, -180.7, 0.0, 0.0, math.pi]),
        flange=np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]),
        joint_zero=np.zeros(6),
        joint_sign=np.ones(6),
    )
    ctrl = replace(nom, controller=frames)
    links = nom.links + rng.normal(0.0, 1.0, nom.links.shape) * np.array([2e-4, 0.05, 2e-4, 0.05, 2e-4])
    links[0, 4] = nom.links[0, 4] + TURN
    truth = replace(ctrl, links=links, base=np.array([1800.0, -900.0, 350.0, 0.2, -0.1, 2.4]))
    cal_links = links.copy()
    cal_links[0, 4] = nom.links[0, 4]
    b = filtering.frame_matrix(truth.base)
    b[:3, :3] = b[:3, :3] @ rot_z(TURN)  # axis 1 is the base's z (alpha0 = a0 = beta0 = 0)
    cal = replace(truth, links=cal_links, base=np.concatenate([b[:3, 3], matrix_rpy(b[:3, :3])]))
    return ctrl, truth, cal


def _in_s(model, q):
    """Flange poses (N, 4, 4) in {S} at joints (N, 6) rad."""
    return ik.Chain(model, filtering.frame_matrix(model.base), filtering.frame_matrix(model.controller.flange)).pose(q)


@pytest.mark.parametrize("frame", ["registered", "true base"])
def test_registered_targets_reach_the_intended_pose(frame):
    ctrl, truth, cal = _robots()
    rng = np.random.default_rng(2)
    q = rng.uniform(-2.0, 2.0, (60, 6))
    q = q[(ik.singularity_deg(ctrl, q) > 5.0).all(axis=1)]
    np.testing.assert_allclose(_in_s(cal, q), _in_s(truth, q), atol=1e-5)  # the tool cannot see the split
    intended = _in_s(truth, q)  # flange poses in {S} that the program means
    if frame == "registered":
        targets = filtering.registered_frame(cal, intended)
    else:
        targets = np.linalg.inv(filtering.controller_base(truth)) @ intended
    res = filtering.filter_poses(cal, ctrl, targets, start=q[0], resets=q + 0.02)
    assert res.reached.all() and res.kept.all()
    err = np.linalg.norm(_in_s(truth, res.filtered_q)[:, :3, 3] - intended[:, :3, 3], axis=1)
    if frame == "registered":
        assert err.max() < 1e-4
    else:  # the turn the calibration gave the base, at the targets' distance from axis 1
        reach = np.linalg.norm(targets[:, :2, 3], axis=1)
        np.testing.assert_allclose(err, TURN * reach, rtol=0.05)


def test_cli_tracker_frame_is_the_frame_registered_through_the_model(tmp_path, capsys):
    """``--tracker-frame``: a frame measured in {S} filters a list as ``--frame`` with that frame brought into
    the controller base through the calibrated model (its base far from the tracker), and prints the value."""
    ctrl, truth, cal = _robots()
    model = tmp_path / "cal.json"
    model.write_text(json.dumps(model_to_dict(cal)))
    q = np.array([[0.3, -1.2, 1.4, -1.6, -1.4, 0.4], [0.1, -1.0, 1.2, -1.9, -1.6, 0.2]])
    frame_s = filtering.frame_matrix(np.array([1600.0, -700.0, 420.0, 0.1, 0.05, 2.2]))
    flange_s = _in_s(truth, q)
    local = np.linalg.inv(frame_s) @ flange_s  # the targets in the measured frame
    rows = ["id,x_mm,y_mm,z_mm,qw,qx,qy,qz"]
    for k, t in enumerate(local):
        w, x, y, z = _quaternion(t[:3, :3])
        rows.append(f"P{k},{t[0, 3]:.6f},{t[1, 3]:.6f},{t[2, 3]:.6f},{w:.9f},{x:.9f},{y:.9f},{z:.9f}")
    prog = tmp_path / "t.csv"
    prog.write_text("\n".join(rows) + "\n")
    ctrl_file = tmp_path / "ctrl.json"
    ctrl_file.write_text(json.dumps(model_to_dict(ctrl)))
    six = ",".join(f"{v:.9f}" for v in [1600.0, -700.0, 420.0, *np.degrees([0.1, 0.05, 2.2])])
    out = tmp_path / "out.csv"
    args = ["filter", str(model), str(prog), "-o", str(out), "--controller-model", str(ctrl_file)]
    assert main([*args, f"--tracker-frame={six}", "--start-joints-deg", "0,-60,70,-100,-80,20"]) == 0
    err = capsys.readouterr().err
    reg = filtering.registered_frame(cal, filtering.frame_matrix(np.r_[1600.0, -700.0, 420.0, 0.1, 0.05, 2.2]))
    shown = [float(v) for v in err.split("in the controller base ")[1].split(" ")[0].split(",")]
    np.testing.assert_allclose(shown[:3], reg[:3, 3], atol=1e-4)
    by_hand = ",".join(f"{v:.9f}" for v in [*reg[:3, 3], *np.degrees(matrix_rpy(reg[:3, :3]))])
    out2 = tmp_path / "out2.csv"
    args2 = ["filter", str(model), str(prog), "-o", str(out2), "--controller-model", str(ctrl_file)]
    assert main([*args2, f"--frame={by_hand}", "--start-joints-deg", "0,-60,70,-100,-80,20"]) == 0
    a, b = out.read_text().splitlines(), out2.read_text().splitlines()
    for la, lb in zip(a[1:], b[1:], strict=True):
        np.testing.assert_allclose(
            [float(v) for v in la.split(",")[1:]], [float(v) for v in lb.split(",")[1:]], atol=2e-4
        )


def _quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """w, x, y, z of a rotation matrix (w >= 0)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)
