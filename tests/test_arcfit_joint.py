"""The joint-aware arc fit (metrology.arcfit_joint), the free-angle fit, and the sweep checks in
units of distance. Data come from the independent generator tests/simdata.py (real joints:
``realistic_joints`` / ``real_sweep``); truth is the generator's {E} at the true angles."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import simdata
from metrology.arcfit import fit_arcs
from metrology.arcfit_joint import fit_free_angle, fit_joint_aware, held_joint_directions
from metrology.calibration import fit_sweeps
from metrology.errors import InputError
from metrology.robot import builtin_model
from metrology.sweep import Sweep, SweepTolerances
from service import formats


def robot_sweeps(seed: int, count: int, scale: float = 1.0, unidirectional: bool = True):
    """Read-back and true last-joint angles (B, m) rad, points (B, m, 3) mm, true {E} (B, 4, 4), joints truth."""
    rng = np.random.default_rng(seed)
    robot = simdata.perturbed(simdata.ha06(), rng)
    joints = simdata.realistic_joints(rng, scale=scale)
    read, true, pts, poses, full = [], [], [], [], []
    for c in simdata.configurations(rng, count):
        s = simdata.real_sweep(robot, c, rng, joints, unidirectional=unidirectional)
        read.append(np.radians(s.read_deg[:, -1]))
        true.append(np.radians(s.true_deg[:, -1]))
        pts.append(s.xyz)
        poses.append(robot.fk(s.true_deg[0]))
        full.append(s)
    return np.array(read), np.array(true), np.array(pts), np.array(poses), joints, full


def pos_spin_rms(poses, position, rotation) -> tuple[float, float]:
    rt = np.swapaxes(poses[:, :3, :3], 1, 2)
    dp = np.einsum("bij,bj->bi", rt, position - poses[:, :3, 3])
    spin = Rotation.from_matrix(rt @ rotation).as_rotvec()[:, 2]
    return float(np.sqrt(np.mean(np.sum(dp**2, 1)))), float(np.sqrt(np.mean(spin**2)))


@pytest.fixture(scope="module")
def realistic():
    return [robot_sweeps(seed, 56) for seed in (11, 12)]


def test_on_realistic_joints_close_to_true_angles_and_better_than_the_paper(realistic):
    errs = {k: [] for k in ("joint", "true", "ml", "paper")}
    for read, true, pts, poses, _, _ in realistic:
        joint = fit_joint_aware(list(pts), list(read))
        for k, f in (
            ("joint", joint),
            ("true", fit_arcs(pts, true)),
            ("ml", fit_arcs(pts, read)),
            ("paper", fit_arcs(pts, read, "paper")),
        ):
            errs[k].append(pos_spin_rms(poses, f.position, f.rotation))
    rms = {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in errs.items()}
    # Shortened version of bench/pose_real_joints.py (goals 1.10 and 1.5 over 20 seeds there).
    assert rms["joint"][0] <= 1.15 * rms["true"][0]
    assert rms["joint"][1] <= 1.6 * rms["true"][1]
    assert rms["joint"][1] < 0.6 * rms["ml"][1] and rms["joint"][1] < 0.6 * rms["paper"][1]
    assert rms["joint"][0] <= 1.05 * rms["paper"][0]


def test_the_last_joints_map_is_recovered(realistic):
    read, _, pts, _, joints, _ = realistic[0]
    fit = fit_joint_aware(list(pts), list(read))
    assert fit.model.harmonics, "realistic wrist errors need a map"
    q = np.linspace(read.min(), read.max(), 400)
    grid = np.zeros((q.size, 6))
    grid[:, 5] = np.degrees(q)
    truth = joints.transmission_deg(grid)[:, 5]
    est = np.degrees(fit.model.error(q))
    # Only differences within a sweep are observable: compare without the constant.
    miss = (est - est.mean()) - (truth - truth.mean())
    assert np.sqrt(np.mean(miss**2)) < 0.3 * np.std(truth)


def test_reported_covariance_is_honest_on_realistic_joints(realistic):
    z = []
    for read, _, pts, poses, _, _ in realistic:
        fit = fit_joint_aware(list(pts), list(read))
        dp = fit.position - poses[:, :3, 3]
        dw = Rotation.from_matrix(fit.rotation @ np.swapaxes(poses[:, :3, :3], 1, 2)).as_rotvec()
        z.append(np.concatenate([dp, dw], 1) / np.sqrt(np.diagonal(fit.covariance, axis1=1, axis2=2)))
    std = np.concatenate(z).std(axis=0)
    assert np.all((std > 0.7) & (std < 1.3)), std


def z_scores(fit, poses) -> np.ndarray:
    dp = fit.position - poses[:, :3, 3]
    dw = Rotation.from_matrix(fit.rotation @ np.swapaxes(poses[:, :3, :3], 1, 2)).as_rotvec()
    return np.concatenate([dp, dw], 1) / np.sqrt(np.diagonal(fit.covariance, axis1=1, axis2=2))


def held_of(full) -> list[np.ndarray]:
    """The held joints' directions from the nominal HA-06 at the read-back joints (not the truth)."""
    return held_joint_directions(builtin_model("ha06"), [np.radians(s.read_deg) for s in full], [s.xyz for s in full])


def test_held_joint_directions_match_the_true_arm():
    """The nominal model, placed in {S} by the points, gives each point's displacement per radian of
    each held joint as the perturbed (true) arm does: central differences of the generator's FK."""
    rng = np.random.default_rng(3)
    robot = simdata.perturbed(simdata.ha06(), rng)
    joints, points, truth = [], [], []
    h = 1e-4
    for c in simdata.configurations(rng, 12):
        q, xyz = simdata.sweep_points(robot, c, rng, sigma_mm=0.0)
        t = np.zeros((len(q), 3, 5))
        for k in range(len(q)):
            for i in range(5):
                up, down = q[k].copy(), q[k].copy()
                up[i] += h
                down[i] -= h
                t[k, :, i] = (robot.fk(up)[:3, 3] - robot.fk(down)[:3, 3]) / math.radians(2 * h)
        joints.append(np.radians(q))
        points.append(xyz)
        truth.append(t)
    dirs = held_joint_directions(builtin_model("ha06"), joints, points)
    assert [d.shape for d in dirs] == [(6, 3, 5)] * 12
    worst = max(float(np.abs(d - t).max() / np.abs(t).max()) for d, t in zip(dirs, truth, strict=True))
    assert worst < 0.02, worst  # about 0.5 %: the model's millimetre and 0.1 deg errors


def test_the_held_joints_noise_covariance_is_that_of_their_errors():
    """The noise model of the held joints' term, against Monte Carlo: two reflectors on one motion,
    each point displaced by A_jk (u_k - u_1) with u ~ N(0, rho^2) per joint, plus unit noise."""
    from metrology.arcfit_joint import _groups, _jitter_whitener

    rng = np.random.default_rng(8)
    m, nj, rho = 6, 5, 0.02
    pts, ang, held = [], [], []
    for radius in (150.0, 90.0):
        _, a_deg, p = simdata.circle_sweep(rng, radius, sigma_mm=0.0)
        pts.append(p)
        ang.append(np.radians(a_deg - a_deg[0]))
        held.append(rng.normal(0.0, 40.0, (m, 3, nj)))
    ang[1] = ang[0]
    (g,) = _groups(pts, ang, np.ones(2), ["one", "one"], held)
    white, logdet = _jitter_whitener(g, rho)
    lower = np.linalg.inv(white[0])
    model = lower @ lower.T
    u = rng.normal(0.0, rho, (200_000, m, nj))
    du = u - u[:, :1]
    disp = np.stack([np.einsum("kcj,nkj->nkc", h, du) for h in held], axis=1)  # (N, reflector, m, 3)
    sample = disp.reshape(len(u), -1)
    empirical = np.cov(sample, rowvar=False) + np.eye(sample.shape[1])
    assert np.abs(model - empirical).max() < 0.03 * np.abs(model).max()
    assert logdet == pytest.approx(np.linalg.slogdet(model)[1])


def test_held_joints_jitter_is_estimated_and_the_covariance_follows(realistic):
    """With the held joints' directions, their non-repeatable error (the generator's 0.0005 deg of
    noise and 0.0005 deg of following error on joints 1-5) is found from the data, and the position
    covariance is no longer inflated by it: the isotropic noise model takes that jitter for noise
    of every point, though the truth ({E} at the first point) carries the first point's."""
    z_held, z_plain = [], []
    for read, _, pts, poses, joints, full in realistic:
        held = fit_joint_aware(list(pts), list(read), held=held_of(full))
        plain = fit_joint_aware(list(pts), list(read))
        truth = math.hypot(joints.noise_deg, joints.following_deg)
        assert 0.7 * truth < math.degrees(held.model.jitter) < 1.4 * truth
        assert held.model.sigma < plain.model.sigma  # the jitter is no longer counted as point noise
        assert held.model.to_dict()["held_joint_jitter_deg"] == pytest.approx(math.degrees(held.model.jitter))
        z_held.append(z_scores(held, poses))
        z_plain.append(z_scores(plain, poses))
    std_held, std_plain = np.concatenate(z_held).std(axis=0), np.concatenate(z_plain).std(axis=0)
    # Shortened version of bench/pose_real_joints.py (0.9-1.1 over 20 seeds there).
    assert np.all((std_held > 0.8) & (std_held < 1.25)), std_held
    assert np.mean(std_held[:3] ** 2) > np.mean(std_plain[:3] ** 2), (std_held, std_plain)


def test_ideal_joints_with_the_held_joints_term_stay_the_known_angle_fit():
    read, _, pts, poses, _, full = robot_sweeps(3, 40, scale=0.0)
    joint = fit_joint_aware(list(pts), list(read), held=held_of(full))
    ml = fit_arcs(pts, read)
    assert math.degrees(joint.model.jitter) < 0.0003  # against 0.0007 deg on the realistic arm
    assert np.abs(joint.position - ml.position).max() < 0.5 * 0.012
    cov_ratio = np.diagonal(joint.covariance, axis1=1, axis2=2) / np.diagonal(ml.covariance, axis1=1, axis2=2)
    assert 0.7 < np.median(cov_ratio) < 1.5


def test_ideal_joints_give_the_known_angle_fit():
    read, true, pts, poses, _, _ = robot_sweeps(3, 40, scale=0.0)
    joint = fit_joint_aware(list(pts), list(read))
    ml = fit_arcs(pts, read)
    sigma = 0.012
    assert np.abs(joint.position - ml.position).max() < 0.1 * sigma
    assert math.degrees(joint.model.tau) < 0.002  # noise-level, against 0.02-0.04 deg of real wrists
    cov_ratio = np.diagonal(joint.covariance, axis1=1, axis2=2) / np.diagonal(ml.covariance, axis1=1, axis2=2)
    assert 0.5 < np.median(cov_ratio) < 2.0


def test_free_angle_fit_ignores_wrong_angles():
    rng = np.random.default_rng(4)
    pose, ang, pts = simdata.circle_sweep(rng, 150.0, sigma_mm=0.0)
    wrong = np.radians(ang) + np.radians([0, 3, -2, 4, 1, -3])  # in order, but off by degrees
    free = fit_free_angle([pts], [wrong])
    assert free.rms[0] < 1e-6
    assert np.abs(free.position[0] - pose[:3, 3]).max() < 1e-6
    assert fit_arcs(pts, wrong).rms[0] > 1.0  # the known-angle fit cannot follow them


def test_fit_sweeps_given_a_robot_of_another_joint_count_names_the_sweep():
    _, _, _, _, _, full = robot_sweeps(5, 8)
    sweeps = [Sweep(f"S{i}", np.radians(s.read_deg)[:, 1:], s.xyz) for i, s in enumerate(full)]  # 5 joints
    with pytest.raises(
        InputError, match=r"sweeps\[0\] \(S0\).points\[0\].joints_deg: has 5 joints; robot 'ha06' has 6"
    ):
        fit_sweeps(sweeps, model=builtin_model("ha06"))
    assert fit_sweeps(sweeps).angle_model is not None  # without the model: the fit as before


def test_fit_sweeps_default_is_joint_and_poses_document_says_so():
    read, _, pts, _, _, full = robot_sweeps(5, 24)
    sweeps = [Sweep(f"S{i}", np.radians(s.read_deg), s.xyz) for i, s in enumerate(full)]
    fits = fit_sweeps(sweeps)
    assert fits.method == "joint" and fits.angle_model is not None
    doc = json.loads(json.dumps(formats.poses_to_dict(fits)))
    assert doc["fit"]["method"] == "joint" and doc["fit"]["angle_spread_deg"] >= 0
    assert set(doc["fit"]["last_joint_map"]) == {"harmonics", "cos_deg", "sin_deg", "sigma_cos_deg", "sigma_sin_deg"}
    assert math.isclose(fits.pooled_sigma(), doc["fit"]["pooled_sigma_mm"])
    assert fit_sweeps(sweeps, "ml").angle_model is None
    with pytest.raises(ValueError, match="unknown arc-fit method"):
        fit_sweeps(sweeps, "magic")


# --- sweep checks in distances --------------------------------------------------------------------


def small_radius_sweep(radius: float, error_deg: float):
    """A sweep whose 4th point lies ``error_deg`` off its read-back angle, at ``radius`` mm."""
    rng = np.random.default_rng(7)
    _, ang, _ = simdata.circle_sweep(rng, radius, sigma_mm=0.0)
    rot = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    true = np.radians(ang)
    true[3] += math.radians(error_deg)
    dq = true - true[0]
    pts = np.array([1000.0, 200.0, 300.0]) + np.stack([np.cos(dq), np.sin(dq), 0 * dq], 1) * radius @ rot.T
    pts = pts + rng.normal(0, 0.005, pts.shape)
    joints = np.zeros((len(ang), 6))
    joints[:, 5] = np.radians(ang)
    return Sweep("near-axis", joints, pts)


def test_a_reflector_near_the_axis_is_not_rejected_for_an_angle_inside_the_noise():
    sweep = small_radius_sweep(1.8, 1.17)  # 0.04 mm of arc: inside the noise
    fits = fit_sweeps([sweep], "ml")
    assert len(fits.warnings) == 1
    msg = fits.warnings[0]
    assert "1.8 mm from the joint axis" in msg and "spin" in msg and "would bring it under 0.005 deg" in msg
    need = float(msg.split("a radius of ")[1].split(" mm")[0])
    spin = float(msg.split("sigma of ")[1].split(" deg")[0])
    assert spin > 0.05  # sigma / r: a weak spin
    assert need == pytest.approx(1.8 * spin / 0.005, rel=0.02)  # the spin's 1/r scaling


def test_arc_check_is_a_distance_and_the_degree_setting_is_converted():
    sweep = small_radius_sweep(200.0, 0.5)  # 1.75 mm along the arc
    with pytest.raises(InputError, match=r"mm along the arc .*tolerance 1.349 mm"):  # 1 mm + 0.1 deg at 200 mm
        fit_sweeps([sweep], "ml")
    ok = fit_sweeps([sweep], "ml", tolerances=SweepTolerances(max_arc_error_mm=2.0))
    assert len(ok.ids) == 1
    with pytest.raises(InputError, match=r"0.25 deg at this radius"):
        fit_sweeps([sweep], "ml", tolerances=SweepTolerances(max_step_error_deg=0.25))  # 0.87 mm at 200 mm
    assert fit_sweeps([sweep], "ml", tolerances=SweepTolerances(max_step_error_deg=0.6)).ids == ["near-axis"]


def test_a_far_reflector_is_not_rejected_for_a_real_joints_angle_error():
    sweep = small_radius_sweep(2355.0, 0.035)  # 1.44 mm along the arc: a transmission error
    assert fit_sweeps([sweep], "ml").ids == ["near-axis"]
    with pytest.raises(InputError):  # 12 mm off: not a joint error (the circle check sees it first)
        fit_sweeps([small_radius_sweep(2355.0, 0.3)], "ml")


def test_a_sweep_of_more_than_a_revolution_is_accepted_when_unambiguous():
    rng = np.random.default_rng(9)
    pose, ang, pts = simdata.circle_sweep(rng, 150.0, points=24, step_deg=20.0, sigma_mm=0.005)  # 460 deg
    joints = np.zeros((24, 6))
    joints[:, 5] = np.radians(ang)
    fits = fit_sweeps([Sweep("long", joints, pts)], "ml")
    assert np.abs(fits.poses[0, :3, 3] - pose[:3, 3]).max() < 0.01
    bad = joints[::10].copy()  # steps of 200 deg: ambiguous
    with pytest.raises(InputError, match="half a turn or more"):
        fit_sweeps([Sweep("gappy", bad, pts[::10])], "ml")


def test_reflectors_on_one_motion_share_its_angle_errors():
    """Three reflectors on one joint motion see the same angle errors: fitted as one motion, the
    errors are found (residuals near the free-angle fit's); fitted apart, far less so."""
    rng = np.random.default_rng(21)
    axis = Rotation.from_euler("xyz", [20, -30, 50], degrees=True).as_matrix()
    q = np.radians(20.0 * np.arange(6))
    true = q + np.radians(rng.normal(0, 0.03, 6))  # one set of angle errors for all three
    pts, ang = [], []
    for r, h in ((150.0, 0.0), (220.0, 40.0), (90.0, -30.0)):
        a = true - true[0]
        local = np.stack([r * np.cos(a), r * np.sin(a), np.full(6, h)], 1)
        pts.append(np.array([1500.0, -300.0, 800.0]) + local @ axis.T + rng.normal(0, 0.005, (6, 3)))
        ang.append(q)
    tied = fit_joint_aware(pts, ang, motions=["m", "m", "m"])
    apart = fit_joint_aware(pts, ang)
    free = fit_free_angle(pts, ang)
    rms = {k: float(np.sqrt(np.mean(f.rms**2))) for k, f in (("tied", tied), ("apart", apart), ("free", free))}
    assert rms["tied"] < 1.5 * rms["free"]
    truth = np.degrees(true - q - (true - q)[0])
    corr = np.degrees(tied.angle_correction[0])
    assert np.allclose(tied.angle_correction[0], tied.angle_correction[1])
    miss_tied = np.abs(corr - truth).max()
    miss_apart = max(np.abs(np.degrees(c) - truth).max() for c in apart.angle_correction)
    assert miss_tied < 0.005 and miss_tied < miss_apart, (miss_tied, miss_apart)
