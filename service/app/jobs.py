"""Calibrate a job's data: what the cell runner does with a measured job.

A calibration job's result (report, calibrated model, poses, plots, accuracy map and provenance)
is written to its folder and stored with a new model; a check job's configurations are chosen
for sensitivity and its sweeps are judged against the stored model (:mod:`service.app.drift`).
Units: mm and degrees in every file.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from metrology.calibration import Calibration
from metrology.robot import RobotModel, model_from_dict, model_to_dict
from metrology.sweep import Sweep
from service import formats
from service.app import drift, provenance, reports
from service.runner.runner import JobRunner
from service.sequencer.plan import Plan


class CellRunner(JobRunner):
    """The cell's job runner, with the use cases that turn a job's measurements into results.
    ``plots``: write the report folder's PNG plots (the ``report_plots`` setting)."""

    def __init__(self, *args: Any, plots: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.plots = plots

    def plan_check(self, plan: Plan) -> Plan:
        model = self._check_model(plan)
        at = self.cell.tracker_at_mm or drift.tracker_in_base_mm(model)
        q = drift.check_configurations(model, plan.check_count, plan.sweep.spec(), at, 0)
        return plan.model_copy(update={"configurations_deg": np.degrees(q).tolist()})

    def _check_model(self, plan: Plan) -> RobotModel:
        stored = self.store.get_model(plan.check_model_id or "")
        if stored is None:
            raise ValueError(f"the check's model {plan.check_model_id!r} is not stored")
        return model_from_dict(stored["model"])

    def save_check(self, job_id: str, plan: Plan, sweeps: dict[str, list[Sweep]]) -> None:
        stored: dict[str, Any] = self.store.get_model(plan.check_model_id or "")
        model = model_from_dict(stored["model"])
        cov = reports.report_covariance((stored.get("statistics") or {}), model.n_joints)
        doc = drift.assess(
            model, sweeps["calibration"], plan.check_threshold_mm, cov, tolerances=plan.tolerances.tolerances()
        )
        doc.update({"cell": self.cell.name, "model_id": plan.check_model_id, "job_id": job_id})
        formats.write_json(self.data_dir / "jobs" / job_id / "check.json", doc)
        self.store.save_result(job_id, {"check": doc}, plan.check_model_id)

    def save_result(self, job_id: str, cal: Calibration) -> None:
        from service.plots import error_plots, joint_error_plot

        report = formats.report_dict(cal)
        model = model_to_dict(cal.after)
        model_id = self.store.add_model(model, source=f"job:{job_id}", statistics=cal.statistics)
        folder = self.data_dir / "jobs" / job_id
        formats.write_json(folder / "report.json", report)
        formats.write_json(folder / "model_calibrated.json", model)
        formats.write_json(folder / "poses_calibration.json", formats.poses_to_dict(cal.fits, cal.sigma_mm))
        if cal.validation_fits is not None:
            formats.write_json(
                folder / "poses_validation.json", formats.poses_to_dict(cal.validation_fits, cal.sigma_mm)
            )
        if self.plots:
            error_plots(cal.before, cal.after, cal.fits, cal.validation_fits, folder / "plots")
            if "joint_errors" in report:
                joint_error_plot(report["joint_errors"], folder / "plots" / "joint_errors.png")
        reports.write_accuracy_map(cal, folder, png=self.plots)
        formats.write_json(
            folder / "provenance.json", provenance.provenance_from_store(self.store, job_id, model, self.cell)
        )
        self.store.save_result(job_id, {"report": report, "model": model}, model_id)

    # -- ISO 9283 tests (service.app.iso9283_jobs) --------------------------------------------------
    def plan_iso(self, req):
        from service.app import iso9283_jobs

        return iso9283_jobs.resolve_job(self.store, self.cell, req)

    def analyse_iso(self, iso, raw):
        from service.app.iso9283 import analyse

        return analyse(iso.plan, raw, iso.frame)

    def save_iso(self, job_id: str, iso, report: dict[str, Any]) -> None:
        from service.app import iso9283_jobs

        iso9283_jobs.save(self, job_id, iso, report)
