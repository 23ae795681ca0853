"""Before and after calibration, on the sim with realistic joints: AP_p drops from millimetres to the calibrated
model's level; RP stays within its expanded uncertainty (calibration cannot change repeatability)."""

from __future__ import annotations

import asyncio

import pytest

from service.app.iso9283_report import comparison
from service.app.iso9283_run import (
    base_covariance,
    calibrate_cell,
    cube_configurations,
    frame_of,
    plan_test,
    run_test,
)
from service.sequencer.iso9283_spec import Iso9283Request
from sim.cell import make_sim_cell

IDENTIFIABLE = [f"alpha{i}" for i in range(1, 6)] + [f"a{i}" for i in range(1, 6)]
IDENTIFIABLE += ["d2", "d4", "d5", "theta2", "theta3", "theta4", "theta5", "beta2", "tool_phi", "tool_a", "tool_d"]


def _runs(cell, calibrated, cov, cycles: int, seed: int = 0):
    reports = {}
    body = {"cycles": cycles, "vap": {"enabled": False}, "seed": seed}
    for targets in ("controller", "calibrated"):
        req = Iso9283Request(targets=targets, **body)
        plan = plan_test(req, cell.nominal_model, calibrated, cell.tracker_position_mm())
        _, res = asyncio.run(
            run_test(cell.robot, cell.tracker, plan, frame_of(req, calibrated, cov), sleep=cell.clock.spend)
        )
        assert res.report is not None, res.error
        reports[targets] = res.report
        cube = res.report["cube"]  # the same cube and orientation after calibration
        body["cube"] = {"centre_mm": cube["centre_mm"], "size_mm": cube["size_mm"]}
        body["orientation_euler_xyz_deg"] = res.report["orientation_euler_xyz_deg"]
    return comparison(reports["controller"], reports["calibrated"])


def _assert(cmp, limit_um: float):
    for name, row in cmp["poses"].items():
        before, after = row["AP_p_um"]["before"]["value"], row["AP_p_um"]["after"]["value"]
        assert before > 1000.0, (name, before)  # as delivered: millimetres
        assert after <= limit_um, (name, after, limit_um)
        b, a = row["RP_l_um"]["before"], row["RP_l_um"]["after"]
        assert abs(a["value"] - b["value"]) <= a["U"] + b["U"], (name, a, b)


def test_targets_through_a_perfect_model_short():
    """The sim's true geometry as the 'calibrated' model (no calibration run: fast): what remains is the joints'."""
    cell = make_sim_cell("ha06", seed=4, connected=True, perturb=IDENTIFIABLE)
    truth = cell.true_model.with_compliance(None)
    _assert(_runs(cell, truth, None, 6), 300.0)


@pytest.mark.slow
def test_after_calibration_ap_is_within_twice_the_validation_error():
    cell = make_sim_cell("ha06", seed=5, connected=True, perturb=IDENTIFIABLE)
    cal = asyncio.run(
        calibrate_cell(
            cell.robot,
            cell.tracker,
            cell.nominal_model,
            cell.tracker_position_mm(),
            count=30,
            seed=5,
            sleep=cell.clock.spend,
        )
    )
    val_um = 1000.0 * cal.statistics["validation"]["after"]["position_mm"]["mean"]
    _assert(_runs(cell, cal.after, base_covariance(cal.identification), 30), 2.0 * val_um)


def test_cube_configurations_are_the_test_poses_and_the_corners():
    """The joints that put the nominal model's tool at P1..P5 and the cube's eight corners, in the test's
    orientation: the configurations a calibration adds to measure where the test will."""
    import numpy as np

    from metrology.kinematics import forward
    from service.sequencer.iso9283_plan import resolve

    cell = make_sim_cell("ha06", seed=9)
    cube = {"centre_mm": [-509.0, 989.0, 422.0], "size_mm": 380.0}  # seed 9's auto cube, a little smaller: no search
    q = cube_configurations(cell.nominal_model, cell.tracker_position_mm(), seed=9, cube=cube)
    plan = resolve(
        Iso9283Request(seed=9, frame="alignment", cycles=2, cube=cube), cell.nominal_model, cell.tracker_position_mm()
    )
    names = [*(f"P{i}" for i in range(1, 6)), *(f"C{i}" for i in range(1, 9))]
    assert q.shape == (13, 6)
    np.testing.assert_allclose(
        forward(cell.nominal_model.with_base(np.zeros(6)), np.radians(q))[:, :3, 3],
        [plan.commanded[n][:3, 3] for n in names],
        atol=1e-3,
    )


@pytest.mark.slow
@pytest.mark.parametrize("at_cube", [True, pytest.param(False, marks=pytest.mark.xfail(strict=True))])
def test_calibrated_at_the_cube_ap_is_within_twice_the_validation_error(at_cube):
    """Seed 9 of bench/iso9283.py: its test cube lies far (in joint space) from the 30 planned configurations, where
    the calibrated model errs up to 3x its validation mean. With the cube's 13 configurations measured for the
    calibration too, every pose's AP_p is within 2x (the planned calibration alone: strict xfail)."""
    cell = make_sim_cell("ha06", seed=9, connected=True, perturb=IDENTIFIABLE)
    at = cell.tracker_position_mm()
    extra = cube_configurations(cell.nominal_model, at, seed=9) if at_cube else None
    cal = asyncio.run(
        calibrate_cell(
            cell.robot, cell.tracker, cell.nominal_model, at, count=30, seed=9, sleep=cell.clock.spend, extra_deg=extra
        )
    )
    assert len(cal.sweeps) == 30 + (13 if at_cube else 0)
    val_um = 1000.0 * cal.statistics["validation"]["after"]["position_mm"]["mean"]
    _assert(_runs(cell, cal.after, base_covariance(cal.identification), 10, seed=9), 2.0 * val_um)
