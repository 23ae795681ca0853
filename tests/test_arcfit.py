"""metrology.arcfit: the circle-point pose of {E} from one sweep of the last joint.

Noise-free arcs are built here from the model of DESIGN.md ({E} at the first point, x from the
centre towards it, z the joint axis by the right-hand rule); noisy sweeps and robots come from
tests/simdata.py. Nothing is generated with the package under test.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

import simdata
from metrology.arcfit import fit_arcs
from metrology.frames import euler_xyz

# --- strategies and an exact arc ---------------------------------------------------------------

rotations = (
    arrays(float, 4, elements=st.floats(-1, 1, allow_nan=False))
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: Rotation.from_quat(q / np.linalg.norm(q)).as_matrix())
)
centres = arrays(float, 3, elements=st.floats(-3000, 3000, allow_nan=False))
radii = st.floats(10, 2000)


@st.composite
def sweep_angles(draw, monotone: bool = False):
    """m in 3..12 joint angles (rad): uneven gaps of 3-40 deg, at most 330 deg end to end so that
    no two coincide modulo a turn; in any order (negative and back-and-forth steps), or
    monotone up or down."""
    m = draw(st.integers(3, 12))
    gaps = np.array(draw(st.lists(st.floats(3, 40), min_size=m - 1, max_size=m - 1)))
    if gaps.sum() > 330:
        gaps *= 330 / gaps.sum()
    cum = np.concatenate([[0.0], np.cumsum(gaps)])
    if monotone:
        cum = cum * draw(st.sampled_from([1.0, -1.0]))
    else:
        cum = cum[list(draw(st.permutations(range(m))))]
    return np.radians(cum) + draw(st.floats(-np.pi, np.pi))


def exact_arc(rot, centre, radius, q):
    """Points of a target at ``radius`` from the axis z of ``rot`` through ``centre``, turning
    counter-clockwise about z as q grows; {E} at the first point."""
    dq = q - q[0]
    local = np.stack([np.cos(dq), np.sin(dq), np.zeros_like(dq)], axis=1) * radius
    pts = centre + local @ rot.T
    return pts, pts[0].copy()


def rotation_error(r_est, r_true):
    """Rotation vectors of R_est R_true^T (about {S} axes), scipy's log."""
    return Rotation.from_matrix(r_est @ np.swapaxes(r_true, -1, -2)).as_rotvec()


# --- test vectors ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def arc_vectors(vectors_dir):
    doc = json.loads((vectors_dir / "arc_fit.json").read_text())
    cases = doc["cases"]
    pts = np.array([[p["xyz_mm"] for p in c["points"]] for c in cases])
    ang = np.radians([[p["joints_deg"][-1] for p in c["points"]] for c in cases])
    return cases, pts, ang


def test_arc_vectors_ml(arc_vectors):
    cases, pts, ang = arc_vectors
    fit = fit_arcs(pts, ang, method="ml")
    assert fit.method == "ml"
    np.testing.assert_allclose(fit.position, [c["ml"]["position_mm"] for c in cases], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fit.rotation, [c["ml"]["rotation"] for c in cases], rtol=0, atol=1e-8)


def test_arc_vectors_paper(arc_vectors):
    cases, pts, ang = arc_vectors
    fit = fit_arcs(pts, ang, method="paper")
    assert fit.method == "paper"
    np.testing.assert_allclose(fit.position, [c["paper"]["position_mm"] for c in cases], rtol=0, atol=1e-3)
    ref = np.array([c["paper"]["rotation"] for c in cases])
    assert np.linalg.norm(rotation_error(fit.rotation, ref), axis=1).max() < 1e-5
    np.testing.assert_allclose(fit.rotation, ref, rtol=0, atol=1e-5)


def test_default_method_is_ml(arc_vectors):
    _, pts, ang = arc_vectors
    np.testing.assert_array_equal(fit_arcs(pts, ang).position, fit_arcs(pts, ang, method="ml").position)


# --- exact arcs --------------------------------------------------------------------------------


def _check_exact(fit, rot, pos, centre, radius, pos_tol, rot_tol):
    scale = 1.0 + np.abs(centre).max() + radius
    np.testing.assert_allclose(fit.position[0], pos, rtol=0, atol=pos_tol * scale)
    np.testing.assert_allclose(fit.rotation[0], rot, rtol=0, atol=rot_tol)
    np.testing.assert_allclose(fit.centre[0], centre, rtol=0, atol=pos_tol * scale)
    assert fit.radius[0] == pytest.approx(radius, rel=pos_tol * 10, abs=pos_tol * scale)
    assert fit.plane_rms[0] < pos_tol * scale
    assert fit.circle_rms[0] < pos_tol * scale
    assert np.abs(fit.step_error[0]).max() < rot_tol


@given(rotations, centres, radii, sweep_angles())
def test_ml_recovers_an_exact_arc(rot, centre, radius, q):
    pts, pos = exact_arc(rot, centre, radius, q)
    fit = fit_arcs(pts, q)
    assert len(fit) == 1 and fit.step_error.shape == (1, len(q) - 1)
    _check_exact(fit, rot, pos, centre, radius, pos_tol=1e-9, rot_tol=1e-8)
    assert fit.rms[0] < 1e-6
    assert fit.dof == 3 * len(q) - 7


@given(rotations, centres, radii, sweep_angles(monotone=True))
def test_paper_recovers_an_exact_arc(rot, centre, radius, q):
    # The printed typos (Eq. 3 numerator, Eq. 12 y-bar, the missing 1/m of sigma_wx, sigma_wy)
    # each move the centre of an exact circle; corrected, the closed form is exact.
    pts, pos = exact_arc(rot, centre, radius, q)
    fit = fit_arcs(pts, q, method="paper")
    _check_exact(fit, rot, pos, centre, radius, pos_tol=1e-9, rot_tol=1e-8)
    np.testing.assert_array_equal(fit.position[0], pts[0])  # Eq. 13: the raw first point


@pytest.mark.parametrize("method", ["ml", "paper"])
@given(rot=rotations, centre=centres, radius=radii, q=sweep_angles(monotone=True))
def test_right_hand_rule(method, rot, centre, radius, q):
    # Increasing joint angles turn the target counter-clockwise about z; the same points read
    # with the angles running the other way have the opposite axis, and the same origin and x.
    pts, _ = exact_arc(rot, centre, radius, q)
    fwd = fit_arcs(pts, q, method=method)
    rev = fit_arcs(pts, -q, method=method)
    assert fwd.rotation[0, :, 2] @ rot[:, 2] == pytest.approx(1.0, abs=1e-9)
    assert rev.rotation[0, :, 2] @ rot[:, 2] == pytest.approx(-1.0, abs=1e-9)
    np.testing.assert_allclose(rev.rotation[0, :, 0], fwd.rotation[0, :, 0], atol=1e-6)
    np.testing.assert_allclose(rev.position, fwd.position, atol=1e-6)
    for f in (fwd, rev):
        assert np.linalg.det(f.rotation[0]) == pytest.approx(1.0, abs=1e-9)


@given(
    st.lists(st.floats(-80, 80), min_size=5, max_size=5),
    st.lists(st.floats(-170, 170), min_size=3, max_size=12, unique_by=lambda a: round(a / 3)),
)
def test_sweep_on_a_robot_at_arbitrary_angles(config, last):
    # m >= 3 points at whatever angles the joint reports: {E} equals the robot's FK at the
    # first point (simdata's own FK of Table 3; tool a = 200 mm).
    robot = simdata.ha06()
    joints = np.array([[*config, a] for a in last])
    pts = np.array([robot.fk(j)[:3, 3] for j in joints])
    truth = robot.fk(joints[0])
    fit = fit_arcs(pts, np.radians(joints[:, -1]))
    np.testing.assert_allclose(fit.position[0], truth[:3, 3], atol=1e-6)
    np.testing.assert_allclose(fit.rotation[0], truth[:3, :3], atol=1e-8)
    assert fit.radius[0] == pytest.approx(200.0, abs=1e-6)


def test_batches_do_not_mix():
    rng = np.random.default_rng(5)
    sweeps = [simdata.circle_sweep(rng, rng.uniform(50, 500)) for _ in range(7)]
    pts = np.array([s[2] for s in sweeps])
    ang = np.radians([s[1] for s in sweeps])
    for method in ("ml", "paper"):
        batch = fit_arcs(pts, ang, method=method)
        for k in range(7):
            one = fit_arcs(pts[k], ang[k], method=method)
            np.testing.assert_allclose(batch.position[k], one.position[0], atol=1e-9)
            np.testing.assert_allclose(batch.rotation[k], one.rotation[0], atol=1e-12)


def test_degenerate_sweeps_are_nan_and_do_not_spoil_the_batch():
    rng = np.random.default_rng(6)
    pose, ang, good = simdata.circle_sweep(rng, 150.0, sigma_mm=0.0)
    q = np.radians(ang)
    still = good.copy()  # the joint did not move: every angle the same
    line = good[0] + np.outer(np.arange(6.0), [1.0, 2.0, 3.0])  # points on a line
    fit = fit_arcs(np.stack([still, good, line]), np.stack([np.full(6, q[0]), q, q]))
    assert np.all(np.isnan(fit.position[[0, 2]]))
    assert np.all(np.isnan(fit.rotation[[0, 2]]))
    np.testing.assert_allclose(fit.position[1], pose[:3, 3], atol=1e-9)
    np.testing.assert_allclose(fit.rotation[1], pose[:3, :3], atol=1e-12)


def test_bad_input():
    pts = np.zeros((2, 6, 3))
    with pytest.raises(ValueError, match="at least 3"):
        fit_arcs(np.zeros((1, 2, 3)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="points must be"):
        fit_arcs(pts, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="points must be"):
        fit_arcs(np.zeros((2, 6, 2)), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="unknown arc-fit method"):
        fit_arcs(*simdata.circle_sweep(np.random.default_rng(0), 100)[2:0:-1], method="kasa")


def test_sigma_and_covariance_fields():
    rng = np.random.default_rng(9)
    _, ang, pts = simdata.circle_sweep(rng, 150.0, points=7, step_deg=15.0, sigma_mm=0.02)
    q = np.radians(ang)
    est = fit_arcs(pts, q)
    assert est.dof == 14
    assert est.sigma[0] == pytest.approx(np.sqrt(est.ssr[0] / est.dof))
    np.testing.assert_allclose(est.covariance, est.cov_unit * est.sigma[0] ** 2)
    given_sigma = fit_arcs(pts, q, sigma=0.01)
    assert given_sigma.sigma[0] == 0.01
    np.testing.assert_allclose(given_sigma.covariance, given_sigma.cov_unit * 1e-4)
    np.testing.assert_allclose(given_sigma.position, est.position)
    cov = est.covariance[0]
    np.testing.assert_allclose(cov, cov.T, atol=1e-18)
    assert np.linalg.eigvalsh(cov).min() > 0
    paper = fit_arcs(pts, q, method="paper")
    assert paper.cov_unit is None and paper.covariance is None


def test_quality_figures_on_noisy_and_bent_sweeps():
    rng = np.random.default_rng(10)
    pose, ang, pts = simdata.circle_sweep(rng, 120.0, sigma_mm=0.01)
    q = np.radians(ang)
    fit = fit_arcs(pts, q)
    assert 0.001 < fit.rms[0] < 0.03
    assert fit.plane_rms[0] < 0.03 and fit.circle_rms[0] < 0.03
    assert np.abs(fit.step_error[0]).max() < 1e-3  # ~sigma / r
    # A point pushed 1 mm off the plane and one whose angle was misread by 1 deg.
    bent = pts.copy()
    bent[3] += 1.0 * pose[:3, 2]
    assert fit_arcs(bent, q).plane_rms[0] > 0.1
    misread = q.copy()
    misread[4] += np.radians(1.0)
    steps = fit_arcs(pts, misread).step_error[0]
    assert np.abs(steps).max() > np.radians(0.5)


# --- accuracy against the Cramer-Rao bound (issue 2, "What it must reach" 1) -------------------

SIGMA = 0.01


def _model_points(theta, r0, dq):
    """Known-angle model, 7 parameters: origin P, rotation vector w (about {S}, applied on the
    left of r0) and radius r:  p_k = P + r exp(w) r0 [cos dq_k - 1, sin dq_k, 0].
    Batched: theta (B, 7), r0 (B, 3, 3), dq (m,) -> (B, m, 3)."""
    c = np.stack([np.cos(dq) - 1, np.sin(dq), np.zeros_like(dq)], axis=1)
    r = Rotation.from_rotvec(theta[:, 3:6]).as_matrix() @ r0
    return theta[:, None, :3] + theta[:, None, 6:7] * np.einsum("bij,kj->bki", r, c)


def crb(r0, p0, radius, dq, sigma=SIGMA):
    """Cramer-Rao bounds (B, 6, 6) of (P, w) for the known-angle model: inv(J^T J)[:6, :6]
    sigma^2, with J by central differences of the model above (not arcfit's Jacobian)."""
    theta = np.concatenate([p0, np.zeros((len(p0), 3)), radius[:, None]], axis=1)
    jac = np.empty((len(p0), 3 * len(dq), 7))
    for j in range(7):
        h = np.zeros((len(p0), 7))
        h[:, j] = 1e-6 * (radius if j == 6 else 1.0)
        diff = _model_points(theta + h, r0, dq) - _model_points(theta - h, r0, dq)
        jac[:, :, j] = diff.reshape(len(p0), -1) / (2 * h[:, j : j + 1])
    return np.linalg.inv(np.einsum("bki,bkj->bij", jac, jac))[:, :6, :6] * sigma**2


def monte_carlo(seed, count, points=6, step_deg=20.0):
    rng = np.random.default_rng(seed)
    poses, angles, pts, radius = [], [], [], []
    for _ in range(count):
        r = rng.uniform(100, 200)
        pose, ang, p = simdata.circle_sweep(rng, r, points=points, step_deg=step_deg, sigma_mm=SIGMA)
        poses.append(pose)
        angles.append(ang)
        pts.append(p)
        radius.append(r)
    return np.array(poses), np.radians(angles), np.array(pts), np.array(radius)


def accuracy(seed, count, points=6, step_deg=20.0):
    poses, q, pts, radius = monte_carlo(seed, count, points, step_deg)
    dq = q[0] - q[0, 0]
    bounds = crb(poses[:, :3, :3], poses[:, :3, 3], radius, dq)
    out = {"bound": bounds, "poses": poses}
    for method in ("ml", "paper"):
        fit = fit_arcs(pts, q, method=method)
        dp = fit.position - poses[:, :3, 3]
        w = rotation_error(fit.rotation, poses[:, :3, :3])
        w_e = Rotation.from_matrix(np.swapaxes(poses[:, :3, :3], 1, 2) @ fit.rotation).as_rotvec()
        out[method] = {
            "fit": fit,
            "err": np.concatenate([dp, w], axis=1),
            "pos_rms": np.sqrt(np.mean(np.sum(dp**2, axis=1))),
            "rot_rms": np.sqrt(np.mean(np.sum(w**2, axis=1))),
            "rot_z_e_rms": np.sqrt(np.mean(w_e[:, 2] ** 2)),
        }
    out["crb_pos"] = np.sqrt(np.mean(np.trace(bounds[:, :3, :3], axis1=1, axis2=2)))
    out["crb_rot"] = np.sqrt(np.mean(np.trace(bounds[:, 3:, 3:], axis1=1, axis2=2)))
    out["pts"], out["q"] = pts, q
    return out


@pytest.fixture(scope="module")
def mc():
    return accuracy(seed=2024, count=4000)


def test_ml_reaches_the_cramer_rao_bound(mc):
    ml = mc["ml"]
    pos_ratio = ml["pos_rms"] / mc["crb_pos"]
    rot_ratio = ml["rot_rms"] / mc["crb_rot"]
    print(
        f"\n  ml vs CRB over 4000 sweeps 6x20 deg, r 100-200 mm, sigma {SIGMA} mm: "
        f"position {ml['pos_rms']:.5f} / {mc['crb_pos']:.5f} mm = {pos_ratio:.3f}, "
        f"rotation {ml['rot_rms'] * 1e6:.1f} / {mc['crb_rot'] * 1e6:.1f} urad = {rot_ratio:.3f}"
    )
    assert 0.9 <= pos_ratio <= 1.1
    assert 0.9 <= rot_ratio <= 1.1


def test_ml_beats_the_paper(mc):
    ml, paper = mc["ml"], mc["paper"]
    origin = paper["pos_rms"] / ml["pos_rms"]
    rot_z = paper["rot_z_e_rms"] / ml["rot_z_e_rms"]
    print(
        f"\n  paper / ml: origin RMS {paper['pos_rms']:.5f} / {ml['pos_rms']:.5f} mm = {origin:.2f}x, "
        f"rotation about z of {{E}} {paper['rot_z_e_rms'] * 1e6:.1f} / {ml['rot_z_e_rms'] * 1e6:.1f} urad "
        f"= {rot_z:.2f}x"
    )
    assert ml["pos_rms"] <= 0.8 * paper["pos_rms"]  # at least 20 % better
    assert rot_z >= 2.5


def test_reported_covariance_is_honest(mc):
    ml = mc["ml"]
    fit, err = ml["fit"], ml["err"]
    cov = fit.covariance  # sigma estimated from each sweep's residuals
    pos = np.mean(np.trace(cov[:, :3, :3], axis1=1, axis2=2)) / np.mean(np.sum(err[:, :3] ** 2, axis=1))
    rot = np.mean(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2)) / np.mean(np.sum(err[:, 3:] ** 2, axis=1))
    # With the true sigma given, the normalised squared error is chi-square with 6 dof.
    known = fit_arcs(mc["pts"], mc["q"], sigma=SIGMA)
    nees = np.einsum("bi,bij,bj->b", err, np.linalg.inv(known.covariance), err)
    # And the covariance itself is the bound computed here from the model (at the estimate).
    rel = np.abs(known.covariance - mc["bound"]).max(axis=(1, 2)) / np.abs(mc["bound"]).max(axis=(1, 2))
    print(
        f"\n  reported / empirical trace: position {pos:.3f}, rotation {rot:.3f}; "
        f"mean NEES {nees.mean():.2f} (6 expected); max rel. diff to CRB {rel.max():.1e}"
    )
    assert 0.9 <= pos <= 1.1
    assert 0.9 <= rot <= 1.1
    assert nees.mean() == pytest.approx(6.0, rel=0.1)
    assert rel.max() < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("points,step_deg", [(6, 20.0), (7, 15.0), (3, 40.0), (12, 10.0)])
def test_cramer_rao_many_seeds(points, step_deg):
    for seed in range(5):
        res = accuracy(seed=seed, count=20000, points=points, step_deg=step_deg)
        ml = res["ml"]
        pos, rot = ml["pos_rms"] / res["crb_pos"], ml["rot_rms"] / res["crb_rot"]
        print(f"\n  {points}x{step_deg:g} deg seed {seed}: ml/CRB position {pos:.3f}, rotation {rot:.3f}")
        assert 0.95 <= pos <= 1.05
        assert 0.95 <= rot <= 1.05
        if (points, step_deg) == (6, 20.0):
            assert ml["pos_rms"] <= 0.8 * res["paper"]["pos_rms"]
            assert res["paper"]["rot_z_e_rms"] >= 2.5 * ml["rot_z_e_rms"]


# --- the paper's Tables 1-2 on the PUMA --------------------------------------------------------

PUMA_ROWS = [(0, 0, 0), (-90, 0, 0), (0, 431.8, 149.09), (-90, 20.32, 433.07), (90, 0, 0), (-90, 0, 0)]
TABLE1_STD_MM = np.array([0.0088443, 0.0117850, 0.0086101])
TABLE2_STD_DEG = np.array([0.0319170, 0.005819, 0.0345080])


def puma() -> simdata.Robot:
    """PUMA 560, Craig's modified DH, reflector 120 mm off the last axis (an independent FK)."""
    links = [{"alpha": a, "a": b, "d": c, "beta": 0.0, "theta": 0.0} for a, b, c in PUMA_ROWS]
    return simdata.Robot(links, {"phi": 0.0, "a": 120.0, "d": 80.0})


def paper_tables(seed, configs=30):
    rng = np.random.default_rng(seed)
    robot = puma()
    pts, ang, truth = [], [], []
    for c in simdata.configurations(rng, configs):
        joints, xyz = simdata.sweep_points(robot, c, rng, points=6, step_deg=20.0, sigma_mm=SIGMA)
        pts.append(xyz)
        ang.append(np.radians(joints[:, -1]))
        truth.append(robot.fk(joints[0]))
    truth = np.array(truth)
    fit = fit_arcs(np.array(pts), np.array(ang), method="paper")
    dpos = fit.position - truth[:, :3, 3]
    de = np.degrees(euler_xyz(fit.rotation) - euler_xyz(truth[:, :3, :3]))
    de = (de + 180.0) % 360.0 - 180.0
    return dpos.std(axis=0), de.std(axis=0)  # Eq. 15 and 17 use 1/g


@pytest.mark.parametrize("seed", [0, 1])
def test_paper_method_reproduces_tables_1_and_2_on_the_puma(seed):
    pos_std, euler_std = paper_tables(seed)
    print(
        f"\n  PUMA, 30 configs, paper method (seed {seed}): position std {np.round(pos_std, 4)} mm "
        f"(Table 1: {TABLE1_STD_MM.round(4)}), Euler std {np.round(euler_std, 4)} deg "
        f"(Table 2: {TABLE2_STD_DEG.round(4)})"
    )
    assert np.all((pos_std > 0.3 * TABLE1_STD_MM) & (pos_std < 3 * TABLE1_STD_MM))
    assert np.all((euler_std > 0.3 * TABLE2_STD_DEG) & (euler_std < 3 * TABLE2_STD_DEG))
