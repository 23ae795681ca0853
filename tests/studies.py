"""Simulation studies shared by the tests (short) and bench/ (long): data from tests/simdata.py only."""

from __future__ import annotations

import math
import time

import numpy as np

import simdata
from metrology import planning
from metrology.calibration import calibrate, compliance_terms, fit_sweeps, point_set
from metrology.identify import identify
from metrology.joint_errors import JointErrorTerms
from metrology.kinematics import forward
from metrology.robot import builtin_model
from metrology.sweep import Sweep

TRUE_C = {2: 1.2e-6, 3: 2.0e-6, 5: 6.0e-6}  # rad/N m: moves the HA-06 tool by about 0.2-0.5 mm
ENCODER_DEG = 0.001


def _sigma(distance_mm: np.ndarray) -> np.ndarray:
    return 0.005 + 0.0025 * distance_mm / 1000.0  # 5 um + 2.5 um/m


def _sweeps(truth, configs, c, rng, prefix):
    out = []
    for k, q0 in enumerate(configs):
        joints = np.repeat(np.asarray(q0, dtype=float)[None], 6, axis=0)
        joints[:, -1] += 20.0 * np.arange(6)
        fk = (lambda q: simdata.compliant_fk(truth, q, c)) if c else truth.fk
        xyz = np.array([fk(q)[:3, 3] for q in joints])
        xyz = xyz + rng.normal(size=xyz.shape) * _sigma(np.linalg.norm(xyz, axis=1))[:, None]
        read = joints + rng.normal(0.0, ENCODER_DEG, joints.shape)
        out.append(Sweep(f"{prefix}-{k + 1:03d}", np.radians(read), xyz))
    return out


def compliance_case(
    seed: int,
    compliant: bool = True,
    models=("geometric", "compliant"),
    catalogue_error: float = 0.0,
    form: str | None = None,
    configs: int = 56,
) -> dict:
    """One seeded HA-06 case: mean and max validation error against the truth of each model, and
    the identified compliances with their sigma."""
    rng = np.random.default_rng(seed)
    truth = simdata.perturbed(simdata.ha06(), rng)
    c = {j: v * (1 + 0.2 * rng.uniform(-1, 1)) for j, v in TRUE_C.items()} if compliant else {}
    cal_cfg, val_cfg = simdata.configurations(rng, configs), simdata.configurations(rng, configs)
    noise = np.random.default_rng(seed + 10_000)  # the same noise with and without compliance
    sweeps, validation = _sweeps(truth, cal_cfg, c, noise, "Q1"), _sweeps(truth, val_cfg, c, noise, "Q2")
    nominal = builtin_model("ha06")
    if catalogue_error:
        factors = 1 + catalogue_error * rng.choice([-1.0, 1.0], len(nominal.dynamics.masses) + 1)
        nominal = nominal.__class__(**{**nominal.__dict__, "dynamics": nominal.dynamics.with_scale(factors)})
    fk = (lambda q: simdata.compliant_fk(truth, q, c)) if c else truth.fk
    true_p = np.array([fk(q)[:3, 3] for q in val_cfg])
    out: dict = {"true_c": c}
    for kind in models:
        terms = compliance_terms(nominal, form=form) if kind != "geometric" else None
        t0 = time.perf_counter()
        cal = calibrate(
            nominal, sweeps, validation, joint_sigma=math.radians(ENCODER_DEG), model=kind, compliance=terms
        )
        seconds = time.perf_counter() - t0
        err = np.linalg.norm(forward(cal.after, np.radians(val_cfg))[:, :3, 3] - true_p, axis=1)
        res = cal.identification
        entry = {"mean": float(err.mean()), "max": float(err.max()), "chosen": cal.model_kind, "seconds": seconds}
        if res.terms is not None and res.terms.form == "catalogue":
            k = [res.names.index(f"c{j}") for j in TRUE_C]
            entry["c"], entry["sigma"] = res.values[k], res.sigma[k]
        out[kind] = entry
    return out


def _real_sweeps(doc: dict) -> list[Sweep]:
    return [
        Sweep(s["id"], np.radians([p["joints_deg"] for p in s["points"]]), np.array([p["xyz_mm"] for p in s["points"]]))
        for s in doc["sweeps"]
    ]


def _true_coefficients(jt, q_deg: np.ndarray, joint: int, harmonics) -> np.ndarray:
    """The truth's transmission error of ``joint`` projected (least squares over the angles the
    calibration saw it at, with a free constant: the theta offset) onto the model's basis, rad."""
    q = np.radians(q_deg)
    full = np.zeros((q.size, jt.n))
    full[:, joint - 1] = q_deg
    e = np.radians(jt.transmission_deg(full)[:, joint - 1])
    h = np.asarray(harmonics, dtype=float)
    basis = np.column_stack([np.cos(np.outer(q, h)), np.sin(np.outer(q, h)), np.ones(q.size)])
    return np.linalg.lstsq(basis, e, rcond=None)[0][:-1]


def joint_error_case(
    seed: int,
    models=("geometric", "joint-errors"),
    configs: int = 56,
    validation: int = 56,
    realistic: bool = True,
    unidirectional: bool = True,
    oracle: bool = False,
    design: str = "spread",
) -> dict:
    """One seeded HA-06 with realistic joints (tests/simdata.py: transmission error with gear-mesh terms at
    non-integer orders, backlash, noise), 56 + 56 sweeps of 6 x 20 deg, tracker 2-3 m away (5 um + 2.5 um/m).

    Per model: mean and max validation position error against the truth -- the pose the true robot
    reaches at each validation configuration's read-back angles when approached from the configured side
    (transmission error and backlash included; the non-repeatable noise of that one visit is not) -- and,
    for joint-error models, z-scores of the identified coefficients against the truth projected onto the
    chosen harmonics. ``oracle``: also the fit given the truth's own orders (:func:`_oracle`).

    ``design``: how the calibration configurations are chosen. ``"random"``: uniform within +-80 deg on
    every joint (simdata.configurations, as the validation ones always are); ``"spread"``: the planner's
    :func:`metrology.planning.spread` picks them from 8,000 such random candidates so that each joint's
    angles cover its range evenly. The truth, the noise and the validation set are the same draws
    either way."""
    rng = np.random.default_rng(seed)
    truth = simdata.perturbed(simdata.ha06(), rng)
    jt = simdata.realistic_joints(rng, scale=1.0 if realistic else 0.0)
    rec_c: list = []
    rec_v: list = []
    kw = {"joints": jt, "unidirectional": unidirectional, "sigma_mm": 0.005, "sigma_mm_per_m": 0.0025}
    cal_cfg = simdata.configurations(rng, configs)  # drawn either way: the draws after it stay the same
    if design == "spread":
        pool = simdata.configurations(np.random.default_rng([seed, 7]), max(8000, configs))
        cal_cfg = pool[planning.spread(np.radians(pool), configs, np.random.default_rng([seed, 8]))]
    elif design != "random":
        raise ValueError(f"unknown design {design!r}")
    cal_doc = simdata.sweeps_document(truth, cal_cfg, rng, prefix="C", record=rec_c, **kw)
    val_doc = simdata.sweeps_document(
        truth, simdata.configurations(rng, validation), rng, prefix="V", record=rec_v, **kw
    )
    q_val = np.array([r.read_deg[0] for r in rec_v])
    side = jt.backlash_offset_deg(np.ones(jt.n))[0]  # every joint arrives moving in +
    true_p = np.array([truth.fk(q + jt.transmission_deg(q)[0] + side)[:3, 3] for q in q_val])
    sweeps, vsweeps = _real_sweeps(cal_doc), _real_sweeps(val_doc)
    q_cal = np.concatenate([r.read_deg for r in rec_c])
    t0 = time.perf_counter()
    fitted = (fit_sweeps(sweeps), fit_sweeps(vsweeps, where="validation"))
    out: dict = {"truth": jt, "fit_seconds": time.perf_counter() - t0}
    for kind in models:
        t0 = time.perf_counter()
        cal = calibrate(
            builtin_model("ha06"), sweeps, vsweeps, joint_sigma=math.radians(ENCODER_DEG), model=kind, fitted=fitted
        )
        seconds = time.perf_counter() - t0
        err = np.linalg.norm(forward(cal.after, np.radians(q_val))[:, :3, 3] - true_p, axis=1)
        entry = {
            "mean": float(err.mean()),
            "max": float(err.max()),
            "chosen": cal.model_kind,
            "seconds": seconds,
            "calibration": cal,
        }
        z = []
        res = cal.identification
        if cal.after.joint_errors is not None:
            for m in cal.after.joint_errors.maps:
                sig = np.sqrt(np.diag(m.cov))
                want = _true_coefficients(jt, q_cal[:, m.joint - 1], m.joint, m.harmonics)
                ok = sig > 0  # a term the identifiability analysis dropped has no sigma
                z += list(((m.coeffs - want) / np.where(ok, sig, 1.0))[ok])
            entry["harmonics"] = {m.joint: m.harmonics for m in cal.after.joint_errors.maps}
        entry["z"] = np.array(z)
        entry["parameters"] = len(res.names)
        out[kind] = entry
    if oracle:
        out["oracle"] = _oracle(jt, sweeps, fitted[0], q_val, true_p)
    return out


def _oracle(jt, sweeps: list[Sweep], fits, q_val: np.ndarray, true_p: np.ndarray) -> dict:
    """Not an estimator: the joint-error identification given the truth's own orders (every term of the
    generator's transmission error, non-integer ones included), on the same points. What the data allow
    when nothing about the form has to be learnt; mean and max validation error (mm) as above."""
    harmonics = {j + 1: tuple(float(f) for f in np.unique(np.round(jt.freq[j], 9))) for j in range(jt.n)}
    nominal = builtin_model("ha06")
    data = point_set(sweeps, fits.pooled_sigma(), math.radians(ENCODER_DEG))
    res = identify(nominal.geometry(), data, joint_errors=JointErrorTerms(harmonics, nominal.n_joints))
    err = np.linalg.norm(forward(res.model, np.radians(q_val))[:, :3, 3] - true_p, axis=1)
    return {"mean": float(err.mean()), "max": float(err.max())}
