"""Predicted uncertainty: the norm quantile, propagation against sampling, and honesty on the sim.

The honesty test is the shortened version of ``bench/uncertainty_honesty.py`` (6 seeds instead
of 20, fewer configurations). The poses of one seed share one parameter error, so coverage
varies a lot from seed to seed (about +-8 % at 56 poses); the bench's 200-seed run gives
95.4 % (position) and 94.2 % (rotation). With 6 seeds the standard error of the pooled figure is
about 4 %, hence the wide window here; the sharp check of the propagation itself is
``test_propagation_matches_sampled_parameter_errors``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

import simdata
from metrology.calibration import calibrate
from metrology.errors import InputError
from metrology.frames import angle_between
from metrology.kinematics import forward, forward_vector
from metrology.robot import builtin_model
from metrology.sweep import Sweep
from metrology.uncertainty import (
    ParameterCovariance,
    accuracy_map,
    joint_noise_covariance,
    norm_quantile,
    predict,
    workspace_sample,
)


def sim_calibration(seed: int, n_cal: int = 40, n_val: int = 40):
    rng = np.random.default_rng(seed)
    true = simdata.perturbed(simdata.ha06(), rng)

    def sweeps(prefix: str, count: int) -> list[Sweep]:
        out = []
        for k, c in enumerate(simdata.configurations(rng, count)):
            j, p = simdata.sweep_points(true, c, rng)
            out.append(Sweep(f"{prefix}-{k}", np.radians(j), p))
        return out

    return true, calibrate(builtin_model("ha06"), sweeps("Q1", n_cal), sweeps("Q2", n_val))


@pytest.fixture(scope="module")
def calibrated():
    return sim_calibration(3)


# -- the bound on |x| ------------------------------------------------------------------------------
def test_norm_quantile_is_exact_for_isotropic_and_rank_one():
    s = 0.2
    iso = norm_quantile(np.eye(3) * s**2)
    assert iso == pytest.approx(s * math.sqrt(chi2.ppf(0.95, 3)), rel=1e-12)
    one = norm_quantile(np.diag([s**2, 0.0, 0.0]))
    assert one == pytest.approx(1.959963984540054 * s, rel=1e-9)
    assert norm_quantile(np.zeros((3, 3))) == 0.0
    assert norm_quantile(np.eye(3), 0.5) < norm_quantile(np.eye(3), 0.99)
    with pytest.raises(ValueError):
        norm_quantile(np.eye(3), 1.0)


def test_norm_quantile_against_monte_carlo():
    rng = np.random.default_rng(0)
    covs = []
    for _ in range(12):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.01, 1.0, 3)
        covs.append(a @ a.T)
    covs.append(np.diag([1.0, 1.0, 1e-6]))
    covs.append(np.diag([1.0, 1e-3, 1e-3]))
    bounds = norm_quantile(np.array(covs))
    for c, b in zip(covs, bounds, strict=True):
        x = rng.standard_normal((200_000, 3)) @ np.linalg.cholesky(c + 1e-15 * np.eye(3)).T
        inside = np.mean(np.linalg.norm(x, axis=1) <= b)
        assert abs(inside - 0.95) < 0.003  # MC standard error 0.0005; approximation < 0.2 %


# -- propagation -----------------------------------------------------------------------------------
def test_propagation_matches_sampled_parameter_errors(calibrated):
    """Draw parameter errors from C, push them through the *nonlinear* chain: 95 % inside."""
    _, cal = calibrated
    cov = ParameterCovariance.from_identification(cal.identification)
    model = cal.after
    q = workspace_sample(model, 12, seed=4)
    u = predict(model, cov, q)
    rng = np.random.default_rng(1)
    draws = rng.multivariate_normal(np.zeros(len(cov.index)), cov.covariance, 3000)
    p0 = model.vector()
    t0 = forward(model, q)
    inside_p, inside_r = [], []
    for d in draws:
        p = p0.copy()
        p[cov.index] += d
        t = forward_vector(p, model.n_joints, q)
        inside_p.append(np.linalg.norm(t[:, :3, 3] - t0[:, :3, 3], axis=1) <= u.position_bound_mm)
        inside_r.append(angle_between(t[:, :3, :3], t0[:, :3, :3]) <= u.rotation_bound_rad)
    # Each configuration's 3000 draws are independent: binomial standard error 0.4 %.
    per_config_p = np.mean(inside_p, axis=0)
    per_config_r = np.mean(inside_r, axis=0)
    assert np.all(np.abs(per_config_p - 0.95) < 0.02), per_config_p
    assert np.all(np.abs(per_config_r - 0.95) < 0.02), per_config_r
    assert np.mean(per_config_p) == pytest.approx(0.95, abs=0.006)
    # 1-sigma figures are consistent with the covariance.
    assert np.allclose(u.position_rms_mm**2, (u.position_sigma_mm**2).sum(axis=1))
    assert np.all(u.position_bound_mm > u.position_rms_mm)


def test_extra_covariance_adds_and_joint_noise():
    model = builtin_model("ha06")
    n = len(model.vector())
    cov = ParameterCovariance(np.arange(n), np.eye(n) * 1e-6, tuple(str(i) for i in range(n)))
    q = workspace_sample(model, 5, seed=2)
    base = predict(model, cov, q)
    noise = joint_noise_covariance(model, q, math.radians(0.01))
    more = predict(model, cov, q, extra=noise)
    assert np.all(more.position_bound_mm > base.position_bound_mm)
    assert np.allclose(more.covariance, base.covariance + noise)
    iso = predict(model, cov, q, extra=np.diag([1.0, 1.0, 1.0, 0, 0, 0]))
    assert np.all(iso.position_bound_mm > math.sqrt(chi2.ppf(0.95, 3)))


# -- honesty on simulated data (shortened bench/uncertainty_honesty.py) ---------------------------
def test_predicted_95_bound_is_honest_on_simulated_calibrations():
    inside_true_p, inside_true_r, inside_meas, inside_wrong = [], [], [], []
    for seed in range(6):
        true, cal = sim_calibration(seed)
        cov = ParameterCovariance.from_identification(cal.identification)
        vf = cal.validation_fits
        q = vf.joints
        t_true = np.stack([true.fk(np.degrees(c)) for c in q])
        truth = predict(cal.after, cov, q)
        measured = predict(cal.after, cov, q, extra=vf.covariance(cal.sigma_mm))
        t = truth.poses
        err_true = np.linalg.norm(t[:, :3, 3] - t_true[:, :3, 3], axis=1)
        err_meas = np.linalg.norm(t[:, :3, 3] - vf.poses[:, :3, 3], axis=1)
        inside_true_p.append(err_true <= truth.position_bound_mm)
        inside_true_r.append(angle_between(t[:, :3, :3], t_true[:, :3, :3]) <= truth.rotation_bound_rad)
        inside_meas.append(err_meas <= measured.position_bound_mm)
        inside_wrong.append(err_meas <= truth.position_bound_mm)
    frac = {
        k: 100 * np.mean(np.concatenate(v))
        for k, v in (
            ("true_p", inside_true_p),
            ("true_r", inside_true_r),
            ("meas", inside_meas),
            ("wrong", inside_wrong),
        )
    }
    assert 85.0 <= frac["true_p"] <= 99.5, frac
    assert 85.0 <= frac["true_r"] <= 99.5, frac
    assert 88.0 <= frac["meas"] <= 99.0, frac
    # Against measured poses, a bound without the measurement's own covariance is far too tight.
    assert frac["wrong"] < 40.0, frac


# -- files -----------------------------------------------------------------------------------------
def test_covariance_dict_round_trip_and_errors(calibrated):
    _, cal = calibrated
    cov = ParameterCovariance.from_identification(cal.identification)
    d = cov.to_dict(6)
    assert d["units"][d["names"].index("theta2")] == "deg"
    k = d["names"].index("a2")
    assert d["covariance"][k][k] == pytest.approx(cal.identification.sigma[k] ** 2)
    back = ParameterCovariance.from_dict(d, 6)
    assert np.allclose(back.covariance, cov.covariance, rtol=1e-12, atol=0)
    assert np.array_equal(back.index, cov.index)
    with pytest.raises(InputError, match="names"):
        ParameterCovariance.from_dict({**d, "names": d["names"][:-1] + ["bogus"]}, 6)
    with pytest.raises(InputError, match="covariance"):
        ParameterCovariance.from_dict({**d, "covariance": d["covariance"][:-1]}, 6)
    bad = [row[:] for row in d["covariance"]]
    bad[0][1] += 1.0
    with pytest.raises(InputError, match="symmetric"):
        ParameterCovariance.from_dict({**d, "covariance": bad}, 6)
    with pytest.raises(InputError):
        ParameterCovariance.from_dict(None, 6)


def test_accuracy_map_document(calibrated):
    _, cal = calibrated
    cov = ParameterCovariance.from_identification(cal.identification)
    doc = accuracy_map(cal.after, cov, count=200, seed=1)
    assert doc["format"] == "arcpose.accuracy_map/1" and doc["summary"]["n"] == 200
    pts = doc["points"]
    assert len(pts) == 200 and {"position_base_mm", "position_bound_mm", "rotation_bound_deg"} <= set(pts[0])
    b = np.array([p["position_bound_mm"] for p in pts])
    assert doc["summary"]["position_bound_mm"]["max"] == pytest.approx(b.max())
    # Four times the covariance: twice the bound.
    big = ParameterCovariance(cov.index, cov.covariance * 4, cov.names)
    doc4 = accuracy_map(cal.after, big, count=200, seed=1)
    assert doc4["summary"]["position_bound_mm"]["mean"] == pytest.approx(
        2 * doc["summary"]["position_bound_mm"]["mean"], rel=1e-9
    )
