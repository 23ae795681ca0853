"""``POST /v1/models/{id}/filter``: a program's targets rewritten for the calibrated robot (see
:mod:`service.app.filtering`; the same use case as ``arcpose filter``).

The body names the program's language through a file name (``.script``, ``.json``, ``.csv``, ``.mod``/``.prg``
for ABB RAPID, ``.src`` for KUKA KRL; another extension: the language the text shows) and carries its text; a
KRL program's ``.dat`` and ``$config.dat`` come in ``companions``, and every rewritten file comes back in
``files``. A malformed program is a 422 whose detail is ``file:line:column: expected ...``; a model without controller
frames a 422 naming the field. Refused targets are not an error of the request: the answer is 200 with
``program`` null and the refusals in the report. Taught programs must not be filtered (see the report's
``warning``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from metrology.errors import InputError
from metrology.filtering import registered_frame
from metrology.frames import matrix_rpy
from metrology.robot import builtin_model, builtin_models, model_from_dict
from service.api.body import JsonBody, request_body
from service.api.deps import Ctx, Reader
from service.api.problems import Problem, responses
from service.api.routes.exports import _stored
from service.app import filtering
from service.programs import LANGUAGES, ProgramError, language_of
from service.programs.base import frame_from

router = APIRouter(prefix="/v1", tags=["filter"])


class FrameIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    xyz_mm: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3)
    rpy_deg: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3)


class FilterIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    filename: str = Field(
        description="the program's name; its extension picks the reader", min_length=1, max_length=200
    )
    program: str = Field(description="the program's text", max_length=5_000_000)
    companions: dict[str, Annotated[str, Field(max_length=5_000_000)]] = Field(
        default_factory=dict,
        max_length=8,
        description="the program's other files by name: a KRL .src's .dat and $config.dat (TOOL_DATA, BASE_DATA)",
    )
    controller_model: str | dict[str, Any] | None = Field(
        None,
        description="the controller's own kinematics: a built-in name or an arcpose.robot/1 object; "
        "default the nominal built-in of the model's name",
    )
    to: Literal["cartesian", "joints"] = "cartesian"
    tcp: FrameIn | None = Field(None, description="the TCP in the flange (replaces the program's)")
    frames: dict[str, FrameIn] = Field(default_factory=dict, description="user frames by name ('' for a CSV list)")
    tracker_frames: dict[str, FrameIn] = Field(
        default_factory=dict,
        description="user frames measured in the calibration's tracker frame {S}, by name: brought into the "
        "controller base through the calibrated model (as `arcpose filter --tracker-frame`); the answer's "
        "registered_frames gives the value each must hold in the controller",
    )
    start_joints_deg: list[float] | None = None
    skip_computed: bool = False
    skip_unreachable: bool = False
    joint_targets: Literal["keep", "nominal"] = "keep"


class FilterOut(BaseModel):
    program: str | None = Field(description="the filtered program; null when targets were refused")
    files: dict[str, str] | None = Field(
        None, description="every file of the program rewritten, by name (KRL: the .src and its .dat); null when refused"
    )
    report: dict[str, Any] = Field(description="arcpose.filter_report/1")
    registered_frames: dict[str, FrameIn] = Field(
        default_factory=dict, description="each tracker frame in the controller base (mm, deg roll-pitch-yaw)"
    )


def _frame(f: FrameIn) -> np.ndarray:
    vals = f.xyz_mm + f.rpy_deg
    if not all(np.isfinite(vals)):
        raise InputError("frame", "numbers must be finite")
    return frame_from(f.xyz_mm, f.rpy_deg)


def _rpy_deg(f: np.ndarray) -> list[float]:
    return np.degrees(matrix_rpy(f[:3, :3])).tolist()


@router.post(
    "/models/{model_id}/filter",
    response_model=FilterOut,
    responses=responses(404, 422),
    openapi_extra=request_body(FilterIn),
)
async def filter_program(
    model_id: str, ctx: Ctx, _: Reader, body: Annotated[FilterIn, JsonBody(FilterIn)]
) -> dict:  # the token is checked before the body is read, and the body is parsed off the event loop
    """Filter an offline-programmed robot program (URScript, ABB RAPID, KUKA KRL, arcpose.targets/1, CSV)
    with a stored model.

    Refused with 422 although the body is schema-valid: a program whose language neither its file
    name's extension nor its text names, a program that does not parse in it (with file:line:column),
    and a model or controller model that does not say where the controller's frames lie."""
    try:
        language_of(body.filename, body.program)
    except ProgramError:
        raise Problem(
            422,
            f"filename must end in one of {', '.join(sorted(LANGUAGES))}, or the program be one of those languages",
            "Unknown program type",
        ) from None

    def work() -> dict:
        _, model, _ = _stored(ctx, model_id)
        cm = body.controller_model
        if cm is None:
            if model.name not in builtin_models():
                raise InputError("controller_model", f"model {model.name!r} is not a built-in: give the controller's")
            ctrl = builtin_model(model.name)
        elif isinstance(cm, str):
            if cm not in builtin_models():
                raise InputError("controller_model", f"unknown built-in robot {cm!r}")
            ctrl = builtin_model(cm)
        else:
            ctrl = model_from_dict(cm)
        start = None
        if body.start_joints_deg is not None:
            start = np.radians(body.start_joints_deg)
            if len(start) != ctrl.n_joints or not np.isfinite(start).all():
                raise InputError("start_joints_deg", f"expected {ctrl.n_joints} finite joint angles")
        frames = {k: _frame(v) for k, v in body.frames.items()}
        registered = {}
        for name, f in body.tracker_frames.items():
            if name in frames:
                raise InputError("tracker_frames", f"frame {name!r} is given in frames too")
            frames[name] = registered_frame(model, _frame(f))
            registered[name] = {"xyz_mm": frames[name][:3, 3].tolist(), "rpy_deg": _rpy_deg(frames[name])}
        opt = filtering.Options(
            to=body.to,
            tcp=_frame(body.tcp) if body.tcp is not None else None,
            frames=frames,
            start_joints=start,
            skip_computed=body.skip_computed,
            skip_unreachable=body.skip_unreachable,
            joint_targets=body.joint_targets,
            companions=dict(body.companions),
        )
        try:
            out = filtering.filter_program(model, ctrl, body.filename, body.program, opt)
        except ProgramError as exc:
            raise Problem(422, str(exc), "Malformed program") from None
        return {"program": out.text, "files": out.files, "report": out.report(), "registered_frames": registered}

    return await run_in_threadpool(work)
