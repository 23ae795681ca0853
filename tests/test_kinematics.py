"""metrology.kinematics: forward kinematics and the analytic identification Jacobian."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import simdata
from metrology.kinematics import forward, forward_vector, pose_jacobian
from metrology.robot import builtin_model, builtin_models

BUILTINS = sorted(builtin_models())


def _load(vectors_dir, name):
    return json.loads((vectors_dir / name).read_text())


def _check_vector_file(doc, model):
    q = np.radians([c["joints_deg"] for c in doc["cases"]])
    t = forward(model, q)
    assert t.shape == (len(doc["cases"]), 4, 4)
    np.testing.assert_allclose(t[:, :3, 3], [c["position_mm"] for c in doc["cases"]], rtol=0, atol=1e-6)
    np.testing.assert_allclose(t[:, :3, :3], [c["rotation"] for c in doc["cases"]], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(t[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(q), 4)))


def test_ha06_fk_vectors(vectors_dir):
    doc = _load(vectors_dir, "ha06_fk.json")
    assert doc["robot"] == "ha06"
    _check_vector_file(doc, builtin_model("ha06"))


def test_ha06_fk_base_vectors(vectors_dir):
    doc = _load(vectors_dir, "ha06_fk_base.json")
    base = doc["base"]
    model = builtin_model("ha06").with_base(np.r_[base["xyz_mm"], np.radians(base["rpy_deg"])])
    _check_vector_file(doc, model)


def _random_sim_robot(rng: np.random.Generator, nominal: simdata.Robot) -> simdata.Robot:
    """Every parameter perturbed, beta included, and a base far away at any orientation."""
    links = []
    for lk in nominal.links:
        links.append(
            {
                "alpha": lk["alpha"] + rng.normal() * 2,
                "a": lk["a"] + rng.normal() * 5,
                "beta": rng.normal() * 2,
                "d": lk["d"] + rng.normal() * 5,
                "theta": rng.normal() * 2,
            }
        )
    tool = {k: v + rng.normal() * (2 if k == "phi" else 5) for k, v in nominal.tool.items()}
    return simdata.Robot(
        links, tool, tuple(rng.uniform(-3000, 3000, 3)), tuple(rng.uniform(-180, 180, 3) * [1, 0.5, 1])
    )


@pytest.mark.parametrize("seed", range(5))
def test_forward_matches_independent_fk_at_random_parameters(seed, to_vector):
    # simdata writes the chain again with scipy; any convention slip (beta, base order, tool) shows.
    rng = np.random.default_rng(seed)
    sim = _random_sim_robot(rng, simdata.ha06())
    q = rng.uniform(-180, 180, (20, 6))
    expected = np.array([sim.fk(qi) for qi in q])
    got = forward_vector(to_vector(sim), 6, np.radians(q))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)


def test_forward_accepts_one_joint_vector():
    model = builtin_model("puma560")
    q = np.radians([10.0, -20.0, 30.0, 40.0, -50.0, 60.0])
    one = forward(model, q)
    assert one.shape == (1, 4, 4)
    np.testing.assert_allclose(one[0], forward(model, q[None])[0])
    np.testing.assert_allclose(one, forward_vector(model.vector(), 6, q[None]))


def _rot_fd(t_plus: np.ndarray, t_minus: np.ndarray, h: float) -> np.ndarray:
    """Rotation rate about the axes of {S}: log(R+ R-^T) / 2h, with scipy's log."""
    rel = t_plus[:, :3, :3] @ np.swapaxes(t_minus[:, :3, :3], 1, 2)
    return Rotation.from_matrix(rel).as_rotvec() / (2 * h)


@pytest.mark.parametrize("name", BUILTINS)
def test_pose_jacobian_matches_central_differences(name):
    rng = np.random.default_rng(100 + BUILTINS.index(name))
    m = builtin_model(name)
    n = m.n_joints
    p = m.vector().copy()
    # Random parameters: far base at any orientation, all link parameters (beta too) off nominal.
    p[:3] = rng.uniform(-3000, 3000, 3)
    p[3:6] = rng.uniform(-np.pi, np.pi, 3) * [1, 0.5, 1]
    for i in range(n):
        p[6 + 5 * i : 11 + 5 * i] += rng.normal(size=5) * [0.05, 5, 0.05, 5, 0.05]
    p[-3:] += rng.normal(size=3) * [0.05, 5, 5]
    q = rng.uniform(-np.pi, np.pi, (12, n))

    poses, jac = pose_jacobian(p, n, q)
    assert jac.shape == (12, 6, p.size)
    np.testing.assert_allclose(poses, forward_vector(p, n, q), atol=1e-12)

    fd = np.empty_like(jac)
    for j in range(p.size):
        h = 1e-6
        dp = np.zeros_like(p)
        dp[j] = h
        tp, tm = forward_vector(p + dp, n, q), forward_vector(p - dp, n, q)
        fd[:, :3, j] = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * h)
        fd[:, 3:, j] = _rot_fd(tp, tm, h)
    # mm/rad columns reach ~3000; rounding of 1e-6 steps on ~3000 mm positions is ~1e-6.
    np.testing.assert_allclose(jac[:, :3], fd[:, :3], rtol=0, atol=2e-5)
    np.testing.assert_allclose(jac[:, 3:], fd[:, 3:], rtol=0, atol=1e-8)
    assert np.abs(jac).max() > 100.0  # the comparison is not vacuous


def test_pose_jacobian_structure_of_translations():
    # A translation parameter moves {E} without turning it: zero rotation rows.
    m = builtin_model("ha06")
    _, jac = pose_jacobian(m.vector(), 6, np.radians([[10, 20, -30, 40, 50, 60]]))
    translations = [0, 1, 2] + [6 + 5 * i + k for i in range(6) for k in (1, 3)] + [6 + 30 + 1, 6 + 30 + 2]
    np.testing.assert_array_equal(jac[0, 3:, translations], 0.0)
    np.testing.assert_allclose(jac[0, :3, :3], np.eye(3))


def test_the_vendored_vectors_are_the_shared_ones():
    """tests/vectors/ is a copy of ../shared/vectors for clones without it; they must not drift."""
    from conftest import SHARED_VECTORS

    local = Path(__file__).resolve().parent / "vectors"
    if not SHARED_VECTORS.is_dir():
        pytest.skip("../shared/vectors is not beside this checkout; the vendored copy is used")
    for f in sorted(SHARED_VECTORS.glob("*.json")):
        assert (local / f.name).read_bytes() == f.read_bytes(), f"tests/vectors/{f.name} differs from {f}"
