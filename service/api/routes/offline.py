"""Offline work, no hardware: fits, calibrations, stored models and predictions."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool

from metrology.calibration import DEFAULT_FIT, FIT_METHODS, calibrate, fit_sweeps
from metrology.errors import InputError
from metrology.robot import RobotModel, builtin_model, check_joints, model_from_dict
from service import formats
from service.api.body import AnyJson, request_body
from service.api.deps import Ctx, Reader
from service.api.documents import CalibrationDocument, SweepsDocument
from service.api.problems import MAX_OFFSET, Problem, responses
from service.api.schemas import CalibrationOut, ModelOut, ModelPage, PosesDoc

router = APIRouter(prefix="/v1", tags=["offline"])


def _robot(value: Any) -> RobotModel:
    if isinstance(value, str):
        try:
            return builtin_model(value)
        except KeyError as exc:
            raise InputError("robot", str(exc).strip('"')) from None
    if isinstance(value, dict):
        try:
            return model_from_dict(value)
        except InputError as exc:  # name the field as it sits in the request body
            raise InputError(f"robot.{exc.where}" if exc.where else "robot", exc.message) from None
    raise InputError("robot", "must be a built-in name or an arcpose.robot/1 document")


SWEEPS_DOC = "arcpose.sweeps/1"
CALIBRATION_DOC = (
    "arcpose.sweeps/1, with robot a built-in name or an inline arcpose.robot/1 document, "
    "and an optional validation sweeps document"
)


def _fits(doc: dict[str, Any], method: str) -> dict:
    _, sweeps = formats.sweeps_from_dict(doc)
    return formats.poses_to_dict(fit_sweeps(sweeps, method))


@router.post("/fits", response_model=PosesDoc, openapi_extra=request_body(SweepsDocument, SWEEPS_DOC))
async def fits(
    ctx: Ctx,
    _: Reader,
    doc: AnyJson,
    method: str = Query(DEFAULT_FIT, pattern="^(" + "|".join(FIT_METHODS) + ")$"),
) -> dict:
    """Fit {E} poses to sweeps: ``arcpose.sweeps/1`` in, ``arcpose.poses/1`` out. Refused (422)
    beyond the schema: sweep ids that repeat, points of one sweep with different joint counts, points
    that do not lie on a circle, sweeps failing the sweep checks."""
    return await run_in_threadpool(_fits, doc, method)  # the document is walked off the event loop


def _calibrate(ctx: Ctx, doc: dict[str, Any]) -> CalibrationOut:
    model = _robot(doc.get("robot"))
    _, sweeps = formats.sweeps_from_dict({**doc, "robot": None})
    validation = None
    if doc.get("validation") is not None:
        try:
            _, validation = formats.sweeps_from_dict(doc["validation"])
        except InputError as exc:
            raise InputError(f"validation.{exc.where}", exc.message) from None
    cal = calibrate(model, sweeps, validation)
    report = formats.report_dict(cal)
    model_doc = formats.calibrated_model_dict(cal)
    model_id = ctx.store.add_model(model_doc, "calibration", cal.statistics)
    return CalibrationOut(model_id=model_id, model=model_doc, statistics=cal.statistics, report=report)


@router.post(
    "/calibrations",
    response_model=CalibrationOut,
    status_code=201,
    openapi_extra=request_body(CalibrationDocument, CALIBRATION_DOC),
)
async def calibrations(ctx: Ctx, _: Reader, doc: AnyJson) -> CalibrationOut:
    """Calibrate from sweeps; the calibrated model is stored. Refused (422) beyond the schema:
    sweep ids that repeat, points of one sweep with different joint counts, a joint count other than
    the robot's, an inline robot document that is not a valid arcpose.robot/1, sweeps whose points do
    not lie on a circle or fail the sweep checks, too few usable sweeps."""
    return await run_in_threadpool(_calibrate, ctx, doc)


@router.get("/models", response_model=ModelPage)
def models(
    ctx: Ctx, _: Reader, limit: int = Query(50, ge=1, le=500), offset: int = Query(0, ge=0, le=MAX_OFFSET)
) -> ModelPage:
    """Stored (calibrated) models, newest first."""
    items, total = ctx.store.list_models(limit, offset)
    return ModelPage(items=[ModelOut(**m) for m in items], total=total, limit=limit, offset=offset)


def _model(ctx: Ctx, model_id: str) -> dict:
    m = ctx.store.get_model(model_id)
    if m is None:
        raise Problem(404, f"no model {model_id!r}")
    return m


@router.get("/models/{model_id}", response_model=ModelOut, responses=responses(404))
def model(model_id: str, ctx: Ctx, _: Reader) -> ModelOut:
    return ModelOut(**_model(ctx, model_id))


@router.post(
    "/models/{model_id}/predict",
    response_model=PosesDoc,
    responses=responses(404),
    openapi_extra=request_body(None, "arcpose.joints/1"),
)
async def predict(model_id: str, ctx: Ctx, _: Reader, doc: AnyJson) -> dict:
    """Poses of {E} in {S} predicted by a stored model: ``arcpose.joints/1`` in, ``arcpose.poses/1`` out."""

    def work() -> dict:
        m = model_from_dict(_model(ctx, model_id)["model"])
        q = formats.joints_from_dict(doc)
        check_joints(m, q, "joints_deg")
        return formats.predicted_poses_to_dict(m, q)

    return await run_in_threadpool(work)
