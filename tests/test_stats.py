"""metrology.stats: Table-4 statistics, checked on poses with hand-computed offsets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from metrology.stats import pose_errors, table4


def poses(rotations=None, positions=None, n=None):
    n = n or len(rotations if rotations is not None else positions)
    t = np.tile(np.eye(4), (n, 1, 1))
    if rotations is not None:
        t[:, :3, :3] = rotations
    if positions is not None:
        t[:, :3, 3] = positions
    return t


def euler(angles_deg):
    """Rx(a) Ry(b) Rz(c) by scipy (intrinsic XYZ)."""
    return Rotation.from_euler("XYZ", angles_deg, degrees=True).as_matrix()


def summary(values):
    """Mean, population std and max of the absolute values, by hand."""
    v = [abs(x) for x in values]
    mean = sum(v) / len(v)
    return {"mean": mean, "std": math.sqrt(sum((x - mean) ** 2 for x in v) / len(v)), "max": max(v)}


def test_position_offsets():
    offsets = [(3.0, 4.0, 0.0), (0.0, 0.0, -2.0), (1.0, 2.0, 2.0)]  # norms 5, 2, 3
    b = poses(positions=np.array([[100.0, -200.0, 300.0]] * 3))
    a = b.copy()
    a[:, :3, 3] += offsets
    s = table4(a, b)
    assert s["n"] == 3
    assert s["position_mm"] == pytest.approx(summary([5, 2, 3]))
    assert s["position_mm"]["mean"] == pytest.approx(10 / 3)
    for axis in "xyz":
        assert s["euler_deg"][axis] == pytest.approx({"mean": 0, "std": 0, "max": 0}, abs=1e-12)
    assert s["angle_deg"] == pytest.approx({"mean": 0, "std": 0, "max": 0}, abs=1e-5)
    e = pose_errors(a, b)
    np.testing.assert_allclose(e["xyz_mm"], offsets, atol=1e-12)  # a - b, signed
    np.testing.assert_allclose(e["position_mm"], [5, 2, 3])


def test_rotation_offsets_about_x():
    alphas = [0.1, -0.3, 0.2]  # deg
    a = poses(rotations=euler([[x, 0, 0] for x in alphas]))
    b = poses(n=3)
    s = table4(a, b)
    assert s["euler_deg"]["x"] == pytest.approx(summary(alphas))
    assert s["euler_deg"]["x"]["mean"] == pytest.approx(0.2)
    assert s["euler_deg"]["x"]["max"] == pytest.approx(0.3)
    assert s["euler_deg"]["y"]["max"] == pytest.approx(0.0, abs=1e-12)
    assert s["euler_deg"]["z"]["max"] == pytest.approx(0.0, abs=1e-12)
    assert s["angle_deg"] == pytest.approx(summary(alphas), abs=1e-6)
    assert s["position_mm"]["max"] == 0.0
    np.testing.assert_allclose(pose_errors(a, b)["euler_deg"][:, 0], alphas, atol=1e-12)


def test_euler_offsets_on_a_general_orientation():
    # a and b share a general orientation; a differs by known xyz Euler angle offsets.
    base = np.array([20.0, -35.0, 60.0])
    offsets = np.array([[0.01, -0.02, 0.03], [-0.05, 0.0, 0.01], [0.02, 0.04, -0.06], [0.0, 0.0, 0.0]])
    a = poses(rotations=euler(base + offsets))
    b = poses(rotations=euler(np.tile(base, (4, 1))))
    s = table4(a, b)
    for i, axis in enumerate("xyz"):
        assert s["euler_deg"][axis] == pytest.approx(summary(offsets[:, i]), abs=1e-9)
    np.testing.assert_allclose(pose_errors(a, b)["euler_deg"], offsets, atol=1e-9)
    # The angle of R_a^T R_b is the size of the relative rotation, not a sum of Euler offsets.
    expected = (Rotation.from_matrix(a[:, :3, :3]).inv() * Rotation.from_matrix(b[:, :3, :3])).magnitude()
    np.testing.assert_allclose(pose_errors(a, b)["angle_deg"], np.degrees(expected), atol=1e-6)


def test_euler_differences_wrap_at_180():
    a = poses(rotations=euler([[0, 0, 179.0], [-179.5, 0, 0]]))
    b = poses(rotations=euler([[0, 0, -179.0], [179.5, 0, 0]]))
    e = pose_errors(a, b)
    np.testing.assert_allclose(e["euler_deg"][:, 2], [-2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(e["euler_deg"][:, 0], [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(e["angle_deg"], [2.0, 1.0], atol=1e-6)
    s = table4(a, b)
    assert s["euler_deg"]["z"] == pytest.approx(summary([2.0, 0.0]))
    assert s["angle_deg"]["max"] == pytest.approx(2.0, abs=1e-6)


def test_identical_poses_and_report_shape():
    rng = np.random.default_rng(0)
    a = poses(rotations=Rotation.random(5, random_state=0).as_matrix(), positions=rng.normal(size=(5, 3)))
    s = table4(a, a.copy())
    assert s["n"] == 5
    assert set(s) == {"n", "position_mm", "euler_deg", "angle_deg"}
    assert set(s["euler_deg"]) == {"x", "y", "z"}
    for block in (s["position_mm"], s["angle_deg"], *s["euler_deg"].values()):
        assert set(block) == {"mean", "std", "max"}
        assert block["max"] == pytest.approx(0.0, abs=1e-5)
    json.dumps(s)  # plain floats and ints, ready for arcpose.report/1
