"""The ISO 9283 test on the sim cell: validation before motion, the run, and its figures against the truth of the
arm's attained poses (characteristics by tests/simdata.py's independent formulas)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

import simdata
from metrology.errors import InputError
from service.app.iso9283_run import frame_of, run_test
from service.sequencer.iso9283_plan import resolve
from service.sequencer.iso9283_spec import Iso9283Request
from sim.cell import make_sim_cell


def test_a_cube_out_of_reach_is_refused_naming_the_pose():
    cell = make_sim_cell("ha06", seed=1)
    req = Iso9283Request(cube={"centre_mm": [2500.0, 0.0, 400.0], "size_mm": 300.0}, cycles=2)
    with pytest.raises(InputError, match=r"^P\d"):
        resolve(req, cell.nominal_model, cell.tracker_position_mm())
    assert cell.robot.move_count == 0


def test_aligned_position_run_against_the_truth():
    cell = make_sim_cell("ha06", seed=2, connected=True)
    req = Iso9283Request(frame="alignment", cycles=3, vap={"poses": ["P1"]})
    plan = resolve(req, cell.nominal_model, cell.tracker_position_mm())
    truth_s = {}

    def record(v):
        truth_s[v.id] = cell.true_pose_now()

    engine, res = asyncio.run(
        run_test(cell.robot, cell.tracker, plan, None, sleep=cell.clock.spend, on_attained=record)
    )
    assert res.state.value == "succeeded", res.error
    rep = res.report
    assert rep["frame"]["source"] == "alignment" and rep["frame"]["rms_mm"] > 0.05  # the robot's own errors
    inv = np.linalg.inv(np.array(_aligned(rep, plan, res)))
    for name in ("P1", "P3"):
        att = np.array([inv @ truth_s[v.id] for v in plan.visits if v.kind == "pose" and v.pose == name])
        want = simdata.iso_pose_truth(plan.commanded[name], att)
        got = rep["poses"][name]
        assert abs(got["AP_p_um"]["value"] - 1000 * want["AP_p"]) <= max(got["AP_p_um"]["U"], 5.0)
        assert got["AP_a_deg"]["value"] is None  # position mode measures no orientation
    assert set(rep["vap"]) == {"P1"} and rep["distance"]["between"] == ["P2", "P4"]
    assert len(res.raw) == len([v for v in plan.visits if v.measured])


def _aligned(rep, plan, res):
    from service.app.iso9283 import alignment_frame

    return alignment_frame(plan, res.raw).base_in_sensor


def test_the_command_on_the_sim(tmp_path, capsys):
    from service.console import main

    out = tmp_path / "iso"
    code = main(["iso9283", "--sim", "--seed", "3", "--cycles", "2", "--frame", "alignment", "-o", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "AP_p [um]" in printed and "alignment: 13 points" in printed and "robot time" in printed
    assert (out / "iso9283.json").is_file() and (out / "plots" / "iso9283_P1.png").is_file()
    again = main(
        [
            "iso9283",
            "--sim",
            "--seed",
            "3",
            "--cycles",
            "2",
            "--frame",
            "alignment",
            "-o",
            str(tmp_path / "b"),
            "--before",
            str(out / "iso9283.json"),
        ]
    )
    assert again == 0 and (tmp_path / "b" / "plots" / "iso9283_before_after.png").is_file()


def test_the_command_refuses_bad_input(tmp_path, capsys):
    from service.console import main

    assert main(["iso9283", "--sim", "--cycles", "1", "-o", str(tmp_path)]) == 2
    assert "cycles" in capsys.readouterr().err
    assert main(["iso9283", "--sim", "--frame", "calibration", "-o", str(tmp_path)]) == 2  # no calibrated model
    assert "calibrated model" in capsys.readouterr().err


def test_after_calibration_the_base_covariance_stays_out_of_u():
    """Commanded in the calibrated model's own base frame, AP does not depend on that frame's error against the
    arm's base: its covariance is not the run's (as delivered it is: the controller's frame is the arm's)."""
    cell = make_sim_cell("ha06", seed=1)
    model = cell.true_model
    cov = np.diag([0.01**2] * 3 + [1e-5**2] * 3)
    after = frame_of(Iso9283Request(targets="calibrated"), model, cov)
    before = frame_of(Iso9283Request(targets="controller"), model, cov)
    assert after.covariance is None and "covariance" in after.info
    assert before.covariance is not None
    np.testing.assert_allclose(after.base_in_sensor, before.base_in_sensor)


def test_samples_average_the_tracker_readings_of_each_point():
    """``samples``: each measured point is the mean of that many readings (each its own measurement, the robot
    still), and the analysis takes the model's noise over sqrt(samples) for it."""
    from service.app.iso9283 import _sigma

    cell = make_sim_cell("ha06", seed=2, connected=True)
    req = Iso9283Request(frame="alignment", cycles=2, samples=4, vap={"enabled": False})
    plan = resolve(req, cell.nominal_model, cell.tracker_position_mm())
    n0 = cell.tracker.measure_count
    engine, res = asyncio.run(
        run_test(cell.robot, cell.tracker, plan, None, sleep=cell.clock.spend, clock=lambda: cell.clock.now_s)
    )
    assert res.state.value == "succeeded", res.error
    points = sum(len(r.xyz_mm) for r in res.raw)
    assert cell.tracker.measure_count - n0 == 4 * points
    readings = np.array([t.measured_mm for t in list(cell.tracker.truth)[-4 * points :]]).reshape(points, 4, 3)
    np.testing.assert_allclose(np.concatenate([r.xyz_mm for r in res.raw]), readings.mean(axis=1), atol=1e-9)
    assert engine.times["measure_s"] >= 4 * points * cell.tracker.latency_s - 1e-9
    xyz = np.array([[2000.0, 500.0, 300.0]])
    np.testing.assert_allclose(_sigma(req, xyz), _sigma(Iso9283Request(), xyz) / 2)
    assert res.report["noise"]["samples"] == 4
