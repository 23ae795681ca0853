"""metrology.frames: rotations, conventions and rigid transforms.

Conventions are checked against scipy's Rotation (an independent implementation); round trips
and invariants are property tests.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from metrology import frames as fr

angle = st.floats(-np.pi, np.pi, allow_nan=False)
finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = arrays(float, 3, elements=finite)
unit_quat = (
    arrays(float, 4, elements=st.floats(-1, 1, allow_nan=False))
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: q / np.linalg.norm(q))
)
rotations = unit_quat.map(lambda q: Rotation.from_quat(q).as_matrix())


def rotvec(max_angle: float):
    """Rotation vectors with a uniformly drawn angle up to ``max_angle`` about any axis."""
    axis = arrays(float, 3, elements=st.floats(-1, 1, allow_nan=False)).filter(lambda a: np.linalg.norm(a) > 1e-3)
    return st.tuples(axis, st.floats(0.0, max_angle)).map(lambda t: t[0] / np.linalg.norm(t[0]) * t[1])


def rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def assert_rotation(r: np.ndarray, tol: float = 1e-12) -> None:
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=tol)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=tol)


# --- elementary rotations and conventions (against scipy) -------------------------------------


@given(angle)
def test_elementary_rotations_match_scipy(a):
    for f, ax in ((fr.rot_x, "x"), (fr.rot_y, "y"), (fr.rot_z, "z")):
        np.testing.assert_allclose(f(a), Rotation.from_euler(ax, a).as_matrix(), atol=1e-15)


def test_elementary_rotations_batch_shape():
    a = np.linspace(-3, 3, 12).reshape(3, 4)
    for f in (fr.rot_x, fr.rot_y, fr.rot_z):
        out = f(a)
        assert out.shape == (3, 4, 3, 3)
        np.testing.assert_allclose(out[2, 1], f(a[2, 1]))


@given(vec3, vec3)
def test_skew_is_the_cross_product(w, v):
    np.testing.assert_allclose(fr.skew(w) @ v, np.cross(w, v), atol=1e-9)
    np.testing.assert_allclose(fr.skew(w), -fr.skew(w).T)


@given(rotvec(np.pi))
def test_exp_so3_matches_scipy(w):
    np.testing.assert_allclose(fr.exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)


@given(rotvec(np.pi - 1e-9))
def test_log_exp_round_trip(w):
    np.testing.assert_allclose(fr.log_so3(fr.exp_so3(w)), w, atol=1e-8)


@given(st.one_of(rotvec(1e-5), rotvec(np.pi), st.just(np.zeros(3))))
def test_log_exp_round_trip_small_angles_precise(w):
    # Tiny rotations (the pose residuals of a converged fit) must keep full relative precision.
    assume(np.linalg.norm(w) < 1e-5)
    np.testing.assert_allclose(fr.log_so3(fr.exp_so3(w)), w, rtol=1e-9, atol=1e-20)


@given(rotations)
def test_exp_log_round_trip(r):
    w = fr.log_so3(r)
    assert np.linalg.norm(w) <= np.pi + 1e-12
    np.testing.assert_allclose(fr.exp_so3(w), r, atol=1e-12)


@given(rotvec(1e-3), st.sampled_from([0, 1, 2]))
def test_log_near_pi(dw, axis):
    # Rotations at and near pi: the axis must come out right even though sin(theta) ~ 0.
    w = np.zeros(3)
    w[axis] = np.pi
    r = fr.exp_so3(w) @ fr.exp_so3(dw)
    back = fr.log_so3(r)
    np.testing.assert_allclose(fr.exp_so3(back), r, atol=1e-12)
    batch = fr.log_so3(np.stack([r, np.eye(3), r]))
    np.testing.assert_allclose(batch[0], back, atol=1e-12)
    np.testing.assert_allclose(batch[1], 0.0, atol=1e-15)


def test_log_near_pi_keeps_full_precision():
    errors = []
    for d in (1.01e-4, 1.5e-4, 5e-4):
        for axis in range(3):
            w = np.zeros(3)
            w[axis] = np.pi - d
            r = Rotation.from_rotvec(w).as_matrix()
            errors.append(np.abs(fr.log_so3(r) - w).max())
    assert max(errors) < 1e-11, f"log_so3 error near pi: {max(errors):.2e} rad"


def test_log_of_exact_half_turns():
    for r in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        w = fr.log_so3(r)
        assert np.linalg.norm(w) == pytest.approx(np.pi)
        np.testing.assert_allclose(fr.exp_so3(w), r, atol=1e-12)


@given(rotations, rotations)
def test_angle_between(ra, rb):
    # arccos of the trace resolves angles only to a few 1e-8 rad near 0 and pi (a few ulps
    # of cos): far below any measurement, so the tolerance allows it.
    expected = Rotation.from_matrix(ra.T @ rb).magnitude()
    assert fr.angle_between(ra, rb) == pytest.approx(expected, abs=1e-7)


@given(rotations, rotvec(np.pi))
def test_angle_between_known_angle(r, w):
    assume(np.linalg.norm(w) > 1e-3)
    assert fr.angle_between(r, r @ fr.exp_so3(w)) == pytest.approx(np.linalg.norm(w), abs=1e-7)


# --- Euler xyz and rpy ------------------------------------------------------------------------


@given(angle, angle, angle)
def test_from_euler_xyz_is_rx_ry_rz(a, b, c):
    # Intrinsic X-Y-Z in scipy = Rx(a) Ry(b) Rz(c).
    expected = Rotation.from_euler("XYZ", [a, b, c]).as_matrix()
    np.testing.assert_allclose(fr.from_euler_xyz([a, b, c]), expected, atol=1e-14)


@given(angle, st.floats(-np.pi / 2 + 1e-4, np.pi / 2 - 1e-4), angle)
def test_euler_xyz_round_trip_angles(a, b, c):
    np.testing.assert_allclose(fr.euler_xyz(fr.from_euler_xyz([a, b, c])), [a, b, c], atol=1e-10)


@given(rotations)
def test_euler_xyz_round_trip_matrix(r):
    # Away from gimbal lock; at it and near it see the gimbal-lock tests below.
    assume(np.hypot(r[1, 2], r[2, 2]) > 1e-6)
    e = fr.euler_xyz(r)
    assert -np.pi / 2 <= e[1] <= np.pi / 2
    np.testing.assert_allclose(fr.from_euler_xyz(e), r, atol=1e-9)


def _near_lock(to_matrix, eps_list=(3e-12, 1e-11, 1e-10, 1e-9)):
    """Worst round-trip error of rotations with the middle angle within eps of +-90 deg."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for eps in eps_list:
        for _ in range(50):
            a, c = rng.uniform(-np.pi, np.pi, 2)
            worst = max(worst, to_matrix(a, rng.choice([-1.0, 1.0]) * (np.pi / 2 - eps), c))
    return worst


def test_euler_xyz_round_trip_near_gimbal_lock():
    def err(a, b, c):
        r = Rotation.from_euler("XYZ", [a, b, c]).as_matrix()
        return np.abs(fr.from_euler_xyz(fr.euler_xyz(r)) - r).max()

    assert _near_lock(err) < 1e-12


GIMBAL_LOCKED = [
    # Proper rotations with b = +-90 deg and exact zeros, as nominal poses at round joint angles
    # produce them (e.g. the tool axis along x of {S}).
    np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]),
    np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
]


@pytest.mark.parametrize("r", GIMBAL_LOCKED, ids=["cyclic", "flip", "neg"])
def test_euler_xyz_at_exact_gimbal_lock(r):
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(fr.from_euler_xyz(fr.euler_xyz(r)), r, atol=1e-12)


@given(angle, angle, angle)
def test_rpy_matrix_is_rz_ry_rx(roll, pitch, yaw):
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()  # intrinsic Z-Y-X
    np.testing.assert_allclose(fr.rpy_matrix([roll, pitch, yaw]), expected, atol=1e-14)


@given(angle, st.floats(-np.pi / 2 + 1e-4, np.pi / 2 - 1e-4), angle)
def test_rpy_round_trip_angles(roll, pitch, yaw):
    np.testing.assert_allclose(fr.matrix_rpy(fr.rpy_matrix([roll, pitch, yaw])), [roll, pitch, yaw], atol=1e-10)


@given(rotations)
def test_rpy_round_trip_matrix(r):
    assume(np.hypot(r[2, 1], r[2, 2]) > 1e-6)  # gimbal lock: the tests below
    np.testing.assert_allclose(fr.rpy_matrix(fr.matrix_rpy(r)), r, atol=1e-9)


def test_matrix_rpy_round_trip_near_gimbal_lock():
    def err(roll, pitch, yaw):
        r = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        return np.abs(fr.rpy_matrix(fr.matrix_rpy(r)) - r).max()

    assert _near_lock(err) < 1e-12


def test_matrix_rpy_at_exact_gimbal_lock():
    r = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # pitch = -90 deg
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(fr.rpy_matrix(fr.matrix_rpy(r)), r, atol=1e-12)


def test_euler_and_rpy_batched():
    rs = Rotation.random(20, random_state=3).as_matrix().reshape(4, 5, 3, 3)
    np.testing.assert_allclose(fr.from_euler_xyz(fr.euler_xyz(rs)), rs, atol=1e-10)
    np.testing.assert_allclose(fr.rpy_matrix(fr.matrix_rpy(rs)), rs, atol=1e-10)
    assert fr.euler_xyz(rs).shape == (4, 5, 3)


# --- rigid transforms -------------------------------------------------------------------------


@given(rotations, vec3)
def test_transform_and_invert(r, t):
    m = fr.transform(r, t)
    np.testing.assert_array_equal(m, rigid(r, t))
    inv = fr.invert(m)
    np.testing.assert_allclose(inv @ m, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(m @ inv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(fr.invert(inv), m, atol=1e-12)
    np.testing.assert_allclose(inv, np.linalg.inv(m), atol=1e-9)


def test_invert_batched():
    rs = Rotation.random(6, random_state=4).as_matrix()
    ts = np.random.default_rng(4).normal(size=(6, 3)) * 1000
    m = fr.transform(rs, ts)
    np.testing.assert_allclose(fr.invert(m) @ m, np.broadcast_to(np.eye(4), (6, 4, 4)), atol=1e-12)


@given(rotations, arrays(float, (3, 3), elements=st.floats(-1e-3, 1e-3)))
def test_orthonormalize_nearby_matrix(r, noise):
    out = fr.orthonormalize(r + noise)
    assert_rotation(out)
    assert fr.angle_between(out, r) < 1e-2
    np.testing.assert_allclose(fr.orthonormalize(r), r, atol=1e-12)


def test_orthonormalize_never_returns_a_reflection():
    out = fr.orthonormalize(np.diag([1.0, 1.0, -0.9]))
    assert_rotation(out)


@given(
    rotations,
    arrays(float, 3, elements=st.floats(-3000, 3000)),
    arrays(float, (8, 3), elements=st.floats(-1000, 1000)),
    st.integers(3, 8),
)
def test_kabsch_recovers_a_rigid_transform(r, t, src, n):
    src = src[:n]
    # Points must not be (nearly) collinear for the rotation to be determined.
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(sv[1] > 1.0)
    dst = src @ r.T + t
    est = fr.kabsch(src, dst)
    assert_rotation(est[:3, :3])
    np.testing.assert_allclose(est[:3, :3], r, atol=1e-8)
    np.testing.assert_allclose(est[:3, 3], t, atol=1e-5)
    np.testing.assert_allclose(est[3], [0, 0, 0, 1])


def test_kabsch_planar_points_give_a_proper_rotation():
    rng = np.random.default_rng(7)
    src = np.c_[rng.normal(size=(10, 2)) * 100, np.zeros(10)]
    r = Rotation.random(random_state=7).as_matrix()
    dst = src @ r.T + [10.0, 20.0, 30.0]
    est = fr.kabsch(src, dst)
    assert_rotation(est[:3, :3])
    np.testing.assert_allclose(est[:3, :3], r, atol=1e-10)
